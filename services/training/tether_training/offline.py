"""Offline fit of a checkpoint on recorded episodes (`tether eval-offline`).

Closed-loop evaluation (`evaluate.py`) answers "does it succeed", in about 35 s of simulated
time per episode. This answers "how close are the served chunks to what the demonstrator did",
in seconds, on recorded observations: every `every`-th observation step of each episode goes
through the serving path (`VlmEncoder.encode` with the deployment prompt, then
`sampling.sample` with the checkpoint's flow steps, `draws` noise seeds), and the chunk is
compared with the recorded command trajectory of the same instant. Two baselines put the
numbers in scale: "hold still" (the observed state repeated), which a policy that has learned
nothing about motion scores, and the chunk in native units through forward kinematics:

- joint error: mean |served - recorded| over the valid steps and the joint-mode action dims
  (normalised by nothing: rad for revolute joints, m for the grippers' prismatic joints);
- gripper position error: mean distance between FK(served waypoint) and FK(recorded waypoint)
  per arm and valid step, in cm. A 5 cm cube in an 8 cm gripper needs about 1.5 cm. Also over
  the chunk's head only (`executed_steps`, the eval's execution horizon): the part that runs
  before the next chunk takes over. Also per arm (block order; ALOHA: left, right), where one
  arm's miss is otherwise averaged with another that stands still (session 24, ALOHA before
  the first close: the waiting left arm 0.2 cm against its hold-still 0.0, the reaching right
  arm 5.0 against 5.0, a reach no better than standing still).

Observations are grouped by phase, because the failure modes differ: `start` (the episode's
first observation: the only cue for where to go is the image), `reach` (later observations
before the first gripper close, while the target still rests where the reset put it) and
`rest` (after it; recordings without object poses have only `start` and `rest`).

The prompt is the deployment one: the recorded instruction, embodiment, fps and the first
camera's view direction, and speed 0, since the smoother sends none.
"""

from __future__ import annotations

import logging
import statistics
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

log = logging.getLogger("tether.training.offline")

PHASES = ("start", "reach", "rest")


@dataclass(frozen=True)
class OfflineConfig:
    checkpoint: Path
    episodes: tuple[str, ...]       # MCAP globs
    every: int = 30                 # policy steps between evaluated observations
    max_episodes: int = 0           # the first N of each recording file; 0 = all
    draws: int = 3                  # noise seeds per observation
    num_steps: int = 0              # flow (Euler) steps; 0 = the checkpoint's
    executed_steps: int = 10        # the chunk's head that runs before the next one takes over
    threads: int = 2

    def __post_init__(self) -> None:
        if not self.episodes:
            raise ValueError("episodes: at least one MCAP glob is required")
        if self.every < 1 or self.draws < 1 or self.max_episodes < 0 or self.num_steps < 0 \
                or self.executed_steps < 1:
            raise ValueError("every >= 1, draws >= 1, max_episodes >= 0, num_steps >= 0 and "
                             "executed_steps >= 1 required")
        if self.threads < 1:
            raise ValueError("threads >= 1 required")


@dataclass(frozen=True)
class FrameResult:
    task: str
    platform: str
    episode: int
    step: int
    phase: str
    joint_err: float          # served chunk vs recorded, mean abs over valid steps and dims
    hold_joint_err: float     # the observed state held vs recorded
    ee_err_m: float           # mean gripper-position distance, served vs recorded
    hold_ee_err_m: float
    head_ee_err_m: float      # the same over the chunk's first `executed_steps` steps
    hold_head_ee_err_m: float
    spread: float             # std over the noise draws, mean over steps and dims
    arm_ee_err_m: tuple[float, ...] = ()        # ee_err_m per arm block
    arm_hold_ee_err_m: tuple[float, ...] = ()   # hold_ee_err_m per arm block


def phase_of(step_index: int, target_valid: bool) -> str:
    """`start` for an episode's first observation, `reach` before the first grasp, else `rest`."""
    return "start" if step_index == 0 else ("reach" if target_valid else "rest")


def _ee_positions(codec, q_native: np.ndarray) -> np.ndarray:
    """[H, N_arm, 3] gripper positions of a native joint trajectory [H, n]."""
    return np.stack([np.stack([t[:3, 3] for t in codec.ee_poses(q)]) for q in q_native])


def frame_metrics(s, preds: np.ndarray, codec, executed_steps: int = 10) -> dict[str, float]:
    """FrameResult's error fields of served chunks `preds` [D, H, 80] (canonical) against the
    recorded chunk of Sample `s`, whose embodiment `codec` gives the kinematics."""
    v, m = s.step_valid, s.action_mask
    gt = s.actions[v][:, m]
    served = preds[:, v][:, :, m]
    gt_ee = _ee_positions(codec, codec.decode_chunk(s.actions[v], s.joints))
    obs_ee = _ee_positions(codec, s.joints[None])
    served_ee = np.stack([_ee_positions(codec, codec.decode_chunk(c[v], s.joints))
                          for c in preds])
    dist = np.linalg.norm(served_ee - gt_ee[None], axis=-1)               # [D, Hv, N_arm]
    hold = np.linalg.norm(obs_ee - gt_ee, axis=-1)                         # [Hv, N_arm]
    n = executed_steps
    return dict(joint_err=float(np.abs(served - gt).mean()),
                hold_joint_err=float(np.abs(s.state[m][None] - gt).mean()),
                ee_err_m=float(dist.mean()), hold_ee_err_m=float(hold.mean()),
                head_ee_err_m=float(dist[:, :n].mean()), hold_head_ee_err_m=float(hold[:n].mean()),
                spread=float(served.std(0).mean()),
                arm_ee_err_m=tuple(float(x) for x in dist.mean(axis=(0, 1))),
                arm_hold_ee_err_m=tuple(float(x) for x in hold.mean(axis=0)))


def offline_fit(cfg: OfflineConfig,
                progress: Callable[[int, int], None] | None = None) -> list[FrameResult]:
    """Serve every selected observation and compare it with the recording (module doc)."""
    import torch

    from tether_expert.checkpoint import load_checkpoint
    from tether_expert.sampling import PolicyInputs, sample
    from tether_training.dataset import DatasetConfig, EpisodeDataset
    from tether_vlm.prompt import Prompt

    torch.set_num_threads(cfg.threads)
    pol = load_checkpoint(Path(cfg.checkpoint), vlm=True)
    pc = pol.cfg
    # stride = every: the samples are policy steps 0, every, 2 every, ... of each episode.
    ds = EpisodeDataset(list(cfg.episodes),
                        DatasetConfig(chunk_len=pc.chunk_len, image_size=pc.vlm.image_size,
                                      stride=cfg.every, action_mode=pc.action_mode))
    missing = sorted({e.platform for e in ds.episodes} - set(pol.stats))
    if missing:
        raise ValueError(f"{cfg.checkpoint}: no normalisation stats for {missing}; "
                         f"it was trained on {sorted(pol.stats)}")
    keep = set(range(len(ds.episodes)))
    if cfg.max_episodes:
        by_path: dict[str, list[int]] = {}
        for e in ds.episodes:
            by_path.setdefault(e.path, []).append(e.index)
        keep = {i for ids in by_path.values() for i in ids[:cfg.max_episodes]}
    picks = [i for i, (ei, _) in enumerate(ds.index) if ei in keep]
    flow_steps = cfg.num_steps or pc.num_steps
    log.info("offline fit of %s: %d observations from %d episodes, %d draws, %d flow steps",
             cfg.checkpoint, len(picks), len(keep), cfg.draws, flow_steps)
    out: list[FrameResult] = []
    for n, i in enumerate(picks):
        s = ds[i]
        p = s.prompt
        enc = pol.vlm.encode(list(s.images), Prompt(p.embodiment, p.instruction, 0, p.fps,
                                                    p.camera_view_direction))
        inp = PolicyInputs(state=s.state, mask=s.action_mask, state_mask=s.state_mask,
                           ee_types=s.ee_types, blocks=s.blocks, calibrated=s.calibrated,
                           visual_tokens=enc.visual_tokens,
                           visual_camera_index=enc.visual_camera_index,
                           visual_patch_coords=enc.visual_patch_coords,
                           language_tokens=enc.language_tokens, camera_poses=s.camera_poses,
                           reference_poses=s.reference_poses, target=enc.target)
        stats = pol.stats[p.embodiment]
        preds = np.stack([sample(pol.expert, inp, stats, num_steps=flow_steps, seed=k)
                          for k in range(cfg.draws)])                        # [D, H, 80]
        out.append(FrameResult(task=s.task, platform=p.embodiment, episode=s.episode,
                               step=s.step, phase=phase_of(s.step, s.target_valid),
                               **frame_metrics(s, preds, ds.codec(s.episode),
                                               cfg.executed_steps)))
        if progress is not None:
            progress(n + 1, len(picks))
    if not out:
        raise ValueError(f"no observations selected from {list(cfg.episodes)} "
                         f"(every {cfg.every} steps)")
    return out


# Below this hold-still error (rad; as reported, rounded) a phase did not move: a start-up
# hold whose measured state is a few microradians off the command. A ratio to it is noise
# (one such start gave 66,000), so the row has none.
MIN_HOLD_ERR = 1e-4


def summarise(results: list[FrameResult]) -> list[dict]:
    """One row per (task, phase) and one per task over every phase ("all")."""
    rows = []
    for task in sorted({r.task for r in results}):
        mine = [r for r in results if r.task == task]
        for phase in (*PHASES, "all"):
            rs = mine if phase == "all" else [r for r in mine if r.phase == phase]
            if not rs:
                continue
            je = statistics.fmean(r.joint_err for r in rs)
            hj = round(statistics.fmean(r.hold_joint_err for r in rs), 5)
            rows.append(dict(
                task=task, phase=phase, observations=len(rs),
                episodes=len({r.episode for r in rs}),
                joint_err=round(je, 5), hold_joint_err=hj,
                ratio_to_hold=round(je / hj, 3) if hj >= MIN_HOLD_ERR else None,
                ee_err_cm=round(100 * statistics.fmean(r.ee_err_m for r in rs), 2),
                hold_ee_err_cm=round(100 * statistics.fmean(r.hold_ee_err_m for r in rs), 2),
                head_ee_err_cm=round(100 * statistics.fmean(r.head_ee_err_m for r in rs), 2),
                hold_head_ee_err_cm=round(100 * statistics.fmean(r.hold_head_ee_err_m
                                                                 for r in rs), 2),
                spread=round(statistics.fmean(r.spread for r in rs), 5),
                arm_ee_err_cm=_per_arm_cm([r.arm_ee_err_m for r in rs]),
                arm_hold_ee_err_cm=_per_arm_cm([r.arm_hold_ee_err_m for r in rs])))
    return rows


def _per_arm_cm(per_frame: list[tuple[float, ...]]) -> list[float]:
    """The per-arm mean in cm over frames of one platform's arm count ([] if they differ)."""
    if not per_frame or len({len(f) for f in per_frame}) != 1:
        return []
    return [round(100 * float(x), 2) for x in np.mean(np.asarray(per_frame), axis=0)]


def format_table(rows: list[dict]) -> str:
    """The rows as a table; with more than one arm, a column of the gripper error per arm."""
    arms = any(len(r.get("arm_ee_err_cm", [])) > 1 for r in rows)
    head = ("task", "phase", "obs", "joint err", "hold still", "ratio", "gripper err",
            "hold still", "head gripper err", "hold still", "draw spread",
            *(("per arm (hold still)",) if arms else ()))
    lines = [" | ".join(head), " | ".join("---" for _ in head)]
    for r in rows:
        ratio = "-" if r["ratio_to_hold"] is None else f"{r['ratio_to_hold']:.2f}"
        cells = [
            r["task"], r["phase"], str(r["observations"]), f"{r['joint_err']:.4f}",
            f"{r['hold_joint_err']:.4f}", ratio, f"{r['ee_err_cm']:.1f} cm",
            f"{r['hold_ee_err_cm']:.1f} cm", f"{r['head_ee_err_cm']:.2f} cm",
            f"{r['hold_head_ee_err_cm']:.2f} cm", f"{r['spread']:.4f}"]
        if arms:
            a, h = r.get("arm_ee_err_cm", []), r.get("arm_hold_ee_err_cm", [])
            cells.append(" / ".join(f"{x:.1f}" for x in a)
                         + f" ({' / '.join(f'{x:.1f}' for x in h)}) cm" if a else "-")
        lines.append(" | ".join(cells))
    return "\n".join(lines)
