"""Action-expert (DiT) configuration and presets."""

from __future__ import annotations

from dataclasses import dataclass

from tether_vlm.configs import ConfigError, preset


@dataclass(frozen=True)
class ExpertConfig:
    name: str
    depth: int                 # N blocks
    hidden: int                # D_act
    heads: int
    d_vlm: int                 # width of the VLM features it cross-attends to
    ffn_hidden: int            # SwiGLU inner width
    chunk_len: int = 32        # H actions per chunk (about 1.07 s at 30 Hz)
    head_dim: int = 64
    cape_dims: int = 32        # per head: camera-pose rotary (CaPE) part ...
    n_query_tokens: int = 8    # learnable query tokens (outputs dropped)
    token_dim: int = 40        # per-end-effector token: 29 arm dims + 11 reserved
    max_ee: int = 2
    rope_theta: float = 100.0  # temporal RoPE base; chunk indices are < 100
    # Metres -> CaPE units: keeps the non-orthogonal 4x4 pose blocks well scaled.
    cape_translation_scale: float = 1.0
    # Model the joint slots as (action - observed state) in normalised units, not absolute;
    # the chunk in and out of `sampling.sample` stays absolute canonical (docs/training.md,
    # "Relative joint targets": an absolute target makes the net copy the state through to
    # every output to a fraction of a percent of the joint range, and it fell short).
    relative_joints: bool = False
    # False: the state token carries no proprioception (zeros), so the chunk has to come from
    # the images and the instruction. Relative joint targets still start from the state.
    # (docs/training.md, "Results": with 8 scenes, the state alone told the net which
    # demonstration it was in, and the first chunk, where every scene's state is the same,
    # stayed poor.)
    state_input: bool = True
    # Also read the VLM's target (VlmFeatures.target: the named object's base-frame x, y and
    # yaw features) as seen from each arm's reference camera: the horizontal offset in that
    # camera's axes, the axes ee actions are deltas in (tether_expert.model.target). Added to
    # the arm's state token. False in every checkpoint before it.
    target_input: bool = False
    # Model each arm's ee translation relative to the target while its gripper is open
    # (tether_expert.anchor: a fixed shift of the normalised chunk, added back in sampling).
    # Needs target_input, so that the expert knows the shift it is modelled under.
    anchor_target: bool = False
    # While a gripper is closed, model that arm's translation from the base frame's origin
    # (its horizontal position in the base frame; tether_expert.anchor): a carry to a fixed
    # place then ends at one value in every scene. No input needed.
    anchor_carry: bool = False
    # Anchored arms (the two flags above) also have their height modelled from the base
    # frame's origin: the hand's z, not its z displacement, so a descent to the table and a
    # lift to the carry height end at one value in every scene (tether_expert.anchor).
    anchor_height: bool = False
    # "left" / "right": on a dual-arm robot, the arm of that side receives a hand-off and is
    # never anchored at the target: it works in the carry frame (tether_expert.anchor). ALOHA's
    # transfer: "left". "" = every open arm reaches.
    anchor_receiver: str = ""
    # A reaching arm's rotation is also modelled from the turn that squares its hand to the
    # target's yaw (tether_expert.anchor): a reach ends at no turn left in every scene, and the
    # served yaw enters the chunk exactly. With anchor_carry, a carrying arm's from the turn
    # back to yaw 0. Needs anchor_target.
    anchor_yaw: bool = False

    def __post_init__(self) -> None:
        if self.anchor_target and not self.target_input:
            raise ConfigError("anchor_target models actions relative to the target input: "
                              "it needs target_input")
        if self.anchor_height and not (self.anchor_target or self.anchor_carry):
            raise ConfigError("anchor_height anchors the height of anchored arms: it needs "
                              "anchor_target or anchor_carry")
        if self.anchor_receiver not in ("", "left", "right"):
            raise ConfigError(f"anchor_receiver {self.anchor_receiver!r}: expected '', 'left' "
                              f"or 'right'")
        if self.anchor_receiver and not self.anchor_target:
            raise ConfigError("anchor_receiver keeps one arm out of anchor_target's anchoring: "
                              "it needs anchor_target")
        if self.anchor_yaw and not self.anchor_target:
            raise ConfigError("anchor_yaw turns a reaching arm by the target's yaw: it needs "
                              "anchor_target")
        if self.heads * self.head_dim != self.hidden:
            raise ConfigError(f"heads*head_dim = {self.heads * self.head_dim} != hidden {self.hidden}")
        rope = self.head_dim - self.cape_dims
        if self.cape_dims % 4 or rope % 2 or rope < 0:
            raise ConfigError("cape_dims must be a multiple of 4 and leave an even RoPE part")
        if self.token_dim < 29:
            raise ConfigError("token_dim must hold an arm block (29 dims)")

    @property
    def rope_dims(self) -> int:
        return self.head_dim - self.cape_dims


EXPERT_PRESETS: dict[str, ExpertConfig] = {
    "tiny": ExpertConfig(name="tiny", depth=4, hidden=128, heads=2, d_vlm=128, ffn_hidden=384),
    "full": ExpertConfig(name="full", depth=10, hidden=768, heads=12, d_vlm=2560, ffn_hidden=2048,
                         n_query_tokens=16),
}


def expert_preset(name: str) -> ExpertConfig:
    return preset(EXPERT_PRESETS, name, "expert")
