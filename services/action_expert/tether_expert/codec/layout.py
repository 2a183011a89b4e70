"""The canonical 80-dim state/action layout (MODEL.md section 2), as named offsets.

Two 29-dim arm blocks (arm 0 at 0, arm 1 at 29), then 22 shared reserved dims. Within a block:
joints 0-6, end-effector position 7-9, rotation 10-15 (6D in the state; a rotation vector in the
first three of these slots in an action), parallel gripper 16, dexterous hand 17-28.
"""

from __future__ import annotations

import numpy as np

CANONICAL_DIM = 80
ARM_BLOCK_DIM = 29
MAX_ARMS = 2
ARM_OFFSETS = (0, ARM_BLOCK_DIM)  # arm_index -> first dim of its block
SHARED_OFFSET = MAX_ARMS * ARM_BLOCK_DIM  # 58: reserved shared dims (mobile base, ...)

MAX_ARM_JOINTS = 7
JOINTS = slice(0, 7)
EE_POS = slice(7, 10)
EE_ROT6D = slice(10, 16)  # state
EE_ROTVEC = slice(10, 13)  # action: first 3 of the 6 rotation slots
GRIPPER = 16
HAND = slice(17, 29)


def block(arm_index: int, local: slice | int) -> slice | int:
    """Absolute canonical index/slice of an in-block offset for arm `arm_index`."""
    base = ARM_OFFSETS[arm_index]
    if isinstance(local, slice):
        return slice(base + local.start, base + local.stop)
    return base + local


def empty_mask() -> np.ndarray:
    return np.zeros(CANONICAL_DIM, dtype=bool)
