"""tether-sim: the MuJoCo robot gateway (ALOHA bimanual ViperX, UR5e) for local testing.

MUJOCO_GL must be chosen before mujoco is first imported: EGL renders headless (no X server).
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
