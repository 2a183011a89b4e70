"""Recorded MCAP episodes -> training samples for the tiny policy.

One sample per observation step k (every `stride` policy steps, at the policy rate of the
recorded EmbodimentDescription):
- images: the latest frame of every described camera at t_k, resized to the VLM image size;
- state: canonical 80-dim state of the measured joints at t_k (the embodiment codec);
- actions: the H-step commanded joint trajectory at t_k, t_k + dt, ... (the smoother's setpoints,
  i.e. what was executed), joint mode, via `codec.encode_actions`; steps past the last command
  or the episode end are invalid (and every later step with them);
- masks: slot masks of the codec (state and joint-mode action dims) and the step validity;
- prompt fields: embodiment (platform), instruction, speed (episode length in policy steps;
  binned to 500 by the prompt renderer), fps (policy rate), camera view direction (of the first
  described camera, like the smoother sends it).

Auxiliary target (training only, from privileged sim state): where the object the instruction
names sits, as the episode's first status reported it: (x, y) in the robot base frame and
(cos 4 yaw, sin 4 yaw) (a cube looks the same every quarter turn). It is valid up to the first
gripper closing, while the object still rests where the reset put it; recordings without
object poses (real robots) have none. A second target, valid at the same samples, lists every
cube on the table: (x, y) per colour of `CUBE_COLOURS`, with a mask for colours the scene lacks.
A third says where each cube's centre appears in the first camera's image (`cube_pixels`:
normalised (u, v) through the recorded intrinsics and extrinsics, with a mask for cubes outside
the view), so a loss can point at the visual token that shows it.

JPEG frames stay encoded in memory and are decoded when a sample is drawn: a 20 s two-camera
episode is ~1 MB encoded and ~90 MB decoded at 160x160.
"""

from __future__ import annotations

import glob
import hashlib
import io
import logging
from dataclasses import dataclass

import numpy as np

log = logging.getLogger("tether.training.dataset")


class DatasetError(ValueError):
    """Recordings cannot be turned into training samples."""


@dataclass(frozen=True)
class DatasetConfig:
    chunk_len: int = 32          # H: must match the expert's chunk length
    image_size: int = 160        # must match the VLM preset's image size
    stride: int = 3              # observation every `stride` policy steps
    action_mode: str = "joint"
    min_valid_steps: int = 4     # drop samples whose chunk has fewer valid steps
    min_motion: float = 1e-3     # drop episodes whose commands never move (rad): e.g. the
                                 # hold before a demonstrator's first reset teaches nothing
    # In-context variant (MODEL.md section 5): the `context_chunks` executed chunks of
    # `context_steps` actions before t_k, oldest first; 0 = context-free samples.
    context_chunks: int = 0
    context_steps: int = 16
    # Where a gripper closes twice (a grasp closed on nothing, then a retry), the samples
    # observed before the first close had finished are dropped: they teach the miss itself
    # (deliberate in `tether demos --miss-fraction`); the recovery from it is kept.
    drop_missed_grasps: bool = True
    # Samples observed before the last chunk of a deliberate perturbation (`tether demos
    # --correct-fraction`: an approach aimed off the grasp point on purpose;
    # `--recentre-fraction`: a descent beside it) are dropped too: they teach the
    # perturbation; the correction after it is kept.
    drop_perturbations: bool = True
    # After a missed grasp, the retry reopens at grasp height and rises before it picks
    # again (`plan_ur5e_retry`). Its samples show an open hand beside the cube going up, the
    # very state where a policy should close or move over low; session 20's policies rose
    # open-handed from a centred hand. True drops the samples observed from the reopening
    # until the commanded hand is RETRY_RISE_M above where it reopened (`retry_rise_ns`).
    drop_retry_rise: bool = False
    successful_only: bool = False  # skip episodes whose success predicate ended false

    def __post_init__(self) -> None:
        if self.chunk_len < 1 or self.image_size < 1 or self.stride < 1:
            raise DatasetError("chunk_len, image_size and stride must be >= 1")
        if self.context_chunks < 0 or self.context_steps < 1:
            raise DatasetError("context_chunks >= 0 and context_steps >= 1 required")
        if self.action_mode not in ("joint", "ee"):
            raise DatasetError(f"action_mode {self.action_mode!r}: expected joint or ee")


CUBE_COLOURS = ("red", "green", "blue")


def cube_index(name: str) -> int:
    """CUBE_COLOURS index of an object named "<colour>_cube", -1 for anything else."""
    colour = name.split("_")[0]
    return CUBE_COLOURS.index(colour) if name.endswith("cube") and colour in CUBE_COLOURS else -1


def cube_targets(objects) -> tuple[np.ndarray, np.ndarray]:
    """(x, y) of each colour's cube in CUBE_COLOURS order [6], and which are present [6]."""
    xy, mask = np.zeros(2 * len(CUBE_COLOURS), np.float32), np.zeros(2 * len(CUBE_COLOURS), bool)
    for o in objects:
        if (c := cube_index(o.name)) >= 0:
            i = 2 * c
            xy[i:i + 2] = (o.pose.translation.x, o.pose.translation.y)
            mask[i:i + 2] = True
    return xy, mask


def cube_pixels(objects, t_base_cam: np.ndarray, intr) -> tuple[np.ndarray, np.ndarray]:
    """Normalised image coordinates (u, v) in [0, 1) of each CUBE_COLOURS cube's centre in a
    camera (T_base_cam in OpenCV axes, CameraIntrinsics), [3, 2], and which are in view [3]."""
    uv = np.zeros((len(CUBE_COLOURS), 2), np.float32)
    ok = np.zeros(len(CUBE_COLOURS), bool)
    t_cam_base = np.linalg.inv(np.asarray(t_base_cam, np.float64))
    for o in objects:
        i = cube_index(o.name)
        if i < 0:
            continue
        t = o.pose.translation
        x, y, z = t_cam_base[:3, :3] @ (t.x, t.y, t.z) + t_cam_base[:3, 3]
        if z <= 1e-3:
            continue   # behind the camera
        # pixel centres sit at integers (OpenCV), so pixel i spans [i - 0.5, i + 0.5)
        u = (intr.fx * x / z + intr.cx + 0.5) / intr.width
        v = (intr.fy * y / z + intr.cy + 0.5) / intr.height
        uv[i] = (u, v)
        ok[i] = 0.0 <= u < 1.0 and 0.0 <= v < 1.0
    return uv, ok


def named_object(instruction: str, objects):
    """The object the instruction names: the first cube whose colour word it contains."""
    words = set(instruction.lower().replace(",", " ").split())
    for o in objects:
        colour = o.name.split("_")[0]
        if o.name.endswith("cube") and colour in words:
            return o
    return None


def object_target(o) -> np.ndarray:
    """(x, y, cos 4 yaw, sin 4 yaw) of an ObjectPose."""
    t, q = o.pose.translation, o.pose.rotation
    yaw = np.arctan2(2 * (q.w * q.z + q.x * q.y), 1 - 2 * (q.y * q.y + q.z * q.z))
    return np.array([t.x, t.y, np.cos(4 * yaw), np.sin(4 * yaw)], np.float32)


def first_grasp_ns(ep, desc) -> int | None:
    """When a gripper command first closes by a quarter of its range from where it started."""
    names = list(ep.joint_names)
    joints = {j.name: j for j in desc.joints}
    first = None
    for arm in desc.arms:
        g = arm.gripper_joint
        if not g or g not in names:
            continue
        j = joints[g]
        c = ep.command_position[:, names.index(g)]
        hit = np.flatnonzero(c < c[0] - 0.25 * (j.max_position - j.min_position))
        if len(hit):
            t = int(ep.command_time_ns[hit[0]])
            first = t if first is None else min(first, t)
    return first


def perturbation_end_ns(ep) -> int | None:
    """When the last chunk of the episode's leading run of chunks marked as a deliberate
    perturbation was accepted (the smoother's re-published stamp), or None. Only the leading
    run: a perturbation opens its episode (a correction's approach), and the recorder, which
    polls episode/status every 0.5 s, can file the next episode's first chunks at the end of
    this one."""
    from tether_sim.demonstrator import PERTURBATION_MODEL_ID

    end = None
    for t, m in zip(ep.chunks.time_ns, ep.chunks.model_id):
        if m != PERTURBATION_MODEL_ID:
            break
        end = int(t)
    return end


def _missed_grasps(ep, desc) -> list[tuple[int, int, int]]:
    """(arm, first-close command index, reopen command index) of every arm whose gripper
    command closes (by a quarter of its range from where it started) more than once; the
    first close lasts until `reopen`, the first index not closed again."""
    names = list(ep.joint_names)
    joints = {j.name: j for j in desc.joints}
    found = []
    for i, arm in enumerate(desc.arms):
        g = arm.gripper_joint
        if not g or g not in names:
            continue
        j = joints[g]
        c = ep.command_position[:, names.index(g)]
        closed = c < c[0] - 0.25 * (j.max_position - j.min_position)
        starts = np.flatnonzero(closed[1:] & ~closed[:-1]) + 1
        if closed[0]:
            starts = np.r_[0, starts]
        if len(starts) >= 2:
            first = int(starts[0])
            found.append((i, first, first + int(np.argmin(closed[first:]))))
    return found


# m: the retry rises 5-9 cm (`plan_ur5e_retry`); 4 cm up, the hand is clear of the cube
RETRY_RISE_M = 0.04
RETRY_RISE_MAX_S = 4.0


def retry_rise_ns(ep, desc, codec) -> tuple[int, int] | None:
    """[start, end] command times of the retry's reopening and rise after a missed grasp
    (DatasetConfig.drop_retry_rise): from the command index where the missed arm's gripper is
    no longer closed until its commanded hand (the codec's forward kinematics) is
    RETRY_RISE_M above where it was then (at most RETRY_RISE_MAX_S later). None without a
    missed grasp."""
    from tether_expert.codec.layout import EE_POS, block

    misses = _missed_grasps(ep, desc)
    if not misses:
        return None
    arm, _, reopen = min(misses, key=lambda m: m[1])
    z_slot = block(desc.arms[arm].arm_index, EE_POS.start + 2)   # the hand's base-frame z
    t = ep.command_time_ns
    window = np.flatnonzero((t >= t[reopen]) & (t <= t[reopen] + RETRY_RISE_MAX_S * 1e9))
    z0 = codec.encode_state(ep.command_position[reopen])[z_slot]
    end = window[-1]
    for k in window:
        if codec.encode_state(ep.command_position[k])[z_slot] >= z0 + RETRY_RISE_M:
            end = k
            break
    return int(t[reopen]), int(t[end])


def missed_grasp_end_ns(ep, desc) -> int | None:
    """Where some gripper command closes (by a quarter of its range from where it started)
    more than once: when its first close reached closed (within a tenth of the range of its
    minimum; the reopening if it never got there). None for a single grasp."""
    names = list(ep.joint_names)
    joints = {j.name: j for j in desc.joints}
    ends = []
    for arm, first, reopen in _missed_grasps(ep, desc):
        j = joints[desc.arms[arm].gripper_joint]
        c = ep.command_position[:, names.index(j.name)]
        shut = np.flatnonzero(c[first:reopen] <= j.min_position
                              + 0.1 * (j.max_position - j.min_position))
        ends.append(int(ep.command_time_ns[first + shut[0] if len(shut) else reopen]))
    return min(ends) if ends else None


@dataclass(frozen=True)
class PromptFields:
    embodiment: str
    instruction: str
    speed: int                   # episode length in policy steps (the renderer bins it)
    fps: int
    camera_view_direction: str


@dataclass(frozen=True)
class Sample:
    images: np.ndarray           # uint8 [N_cam, S, S, 3] in description camera order
    cameras: tuple[str, ...]
    state: np.ndarray            # float32 [80] canonical
    state_mask: np.ndarray       # bool [80]
    actions: np.ndarray          # float32 [H, 80] canonical, zeros at masked dims
    action_mask: np.ndarray      # bool [80]
    step_valid: np.ndarray       # bool [H], monotone (once False, False after)
    camera_poses: np.ndarray     # float64 [N_cam, 4, 4] T_base_cam at t_k
    reference_poses: np.ndarray  # float64 [N_ee, 4, 4]
    ee_types: tuple[int, ...]
    blocks: tuple[int, ...]
    calibrated: bool
    prompt: PromptFields
    task: str
    episode: int                 # index into EpisodeDataset.episodes
    step: int                    # policy step k since the episode start
    # Context chunks, oldest first (empty for context-free samples). Chunks before the episode
    # start are absent (present False): the encoder then uses its zero placeholders.
    history_images: np.ndarray | None = None   # uint8 [C, S, S, 3] first camera at chunk start
    history_states: np.ndarray | None = None   # float32 [C, 80] canonical
    history_actions: np.ndarray | None = None  # float32 [C, K, 80] canonical, executed
    history_present: np.ndarray | None = None  # bool [C]
    target: np.ndarray | None = None           # float32 [4] auxiliary target (module doc)
    target_valid: bool = False
    cubes: np.ndarray | None = None            # float32 [6] every cube's (x, y) (module doc)
    cubes_mask: np.ndarray | None = None       # bool [6]
    cube_uv: np.ndarray | None = None          # float32 [3, 2] first-camera (u, v) (module doc)
    cube_uv_mask: np.ndarray | None = None     # bool [3]
    named_cube: int = -1                       # CUBE_COLOURS index of the named cube, or -1
    joints: np.ndarray | None = None           # float64 [n_joints] native q(t_k), measured


@dataclass
class _Episode:
    """Precomputed per observation step; images as JPEG bytes."""

    path: str
    index: int
    task: str
    instruction: str
    platform: str
    cameras: tuple[str, ...]
    steps: np.ndarray            # int [K]
    states: np.ndarray           # float32 [K, 80]
    actions: np.ndarray          # float32 [K, H, 80]
    step_valid: np.ndarray       # bool [K, H]
    camera_poses: np.ndarray     # [K, N_cam, 4, 4]
    reference_poses: np.ndarray  # [K, N_ee, 4, 4]
    frames: list[list[bytes]]    # [K][N_cam] encoded frames
    state_mask: np.ndarray
    action_mask: np.ndarray
    ee_types: tuple[int, ...]
    blocks: tuple[int, ...]
    calibrated: bool
    speed: int
    fps: int
    view_direction: str
    hist_states: np.ndarray | None = None    # [K, C, 80]
    hist_actions: np.ndarray | None = None   # [K, C, Kc, 80]
    hist_frames: list[list[bytes | None]] | None = None
    hist_present: np.ndarray | None = None   # [K, C]
    target: np.ndarray | None = None         # [4] the named object's auxiliary target
    target_valid: np.ndarray | None = None   # bool [K]: before the first grasp
    cubes: np.ndarray | None = None          # [6] every cube's (x, y); see cube_targets
    cubes_mask: np.ndarray | None = None     # bool [6]
    cube_uv: np.ndarray | None = None        # [K, 3, 2] see cube_pixels (first camera)
    cube_uv_mask: np.ndarray | None = None   # bool [K, 3]
    named_cube: int = -1                     # CUBE_COLOURS index of the named cube, -1: none
    joints: np.ndarray | None = None         # [K, n_joints] native q(t_k)
    codec: object = None                     # the EmbodimentCodec of the description
    file_index: int = 0                      # the episode's position in its recording


def expand_episodes(pattern: str | list[str]) -> list[str]:
    pats = [pattern] if isinstance(pattern, str) else list(pattern)
    files = sorted({f for p in pats for f in glob.glob(str(p), recursive=True)})
    if not files:
        raise DatasetError(f"no recordings match {pats}")
    return files


def _latest(times: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Index of the latest sample at or before each t (first sample if none is)."""
    return np.clip(np.searchsorted(times, t, side="right") - 1, 0, len(times) - 1)


class _Codecs:
    """One EmbodimentCodec per distinct description (loading one compiles the robot model)."""

    def __init__(self) -> None:
        self._c: dict[str, object] = {}

    def __call__(self, desc):
        from tether_expert.codec import EmbodimentCodec

        d = type(desc)()
        d.CopyFrom(desc)
        d.ClearField("header")
        key = hashlib.sha256(d.SerializeToString(deterministic=True)).hexdigest()
        if key not in self._c:
            self._c[key] = EmbodimentCodec(desc)
        return self._c[key]


def _episode_samples(ep, path: str, index: int, cfg: DatasetConfig, codec) -> _Episode | None:
    desc = ep.description
    if desc is None:
        log.warning("%s episode %d: no EmbodimentDescription recorded; skipped", path, ep.index)
        return None
    cams = tuple(c.name for c in desc.cameras)
    missing = [c for c in cams if c not in ep.cameras or len(ep.cameras[c].jpeg) == 0]
    if missing or not cams:
        log.warning("%s episode %d: no frames for cameras %s; skipped", path, ep.index,
                    missing or "(none described)")
        return None
    if len(ep.command_time_ns) < 2 or len(ep.time_ns) < 2:
        log.warning("%s episode %d: no commanded trajectory; skipped", path, ep.index)
        return None
    if float(np.ptp(ep.command_position, axis=0).max()) < cfg.min_motion:
        log.info("%s episode %d: the commands never move; skipped", path, ep.index)
        return None
    if cfg.successful_only and not ep.success:
        log.info("%s episode %d: unsuccessful; skipped", path, ep.index)
        return None
    rate = float(desc.policy_rate_hz) or 30.0
    dt_ns = 1e9 / rate
    h = cfg.chunk_len
    # Observations start once every camera has a frame and the smoother commands.
    t_first = max([int(ep.cameras[c].time_ns[0]) for c in cams] +
                  [int(ep.command_time_ns[0]), int(ep.time_ns[0])])
    t_last = min(int(ep.command_time_ns[-1]), int(ep.end_ns))
    n_steps = int((t_last - t_first) // dt_ns)
    if n_steps < cfg.min_valid_steps:
        return None
    steps = np.arange(0, n_steps - cfg.min_valid_steps + 2, cfg.stride)
    for why, t_drop in (("a missed grasp",
                         missed_grasp_end_ns(ep, desc) if cfg.drop_missed_grasps else None),
                        ("a deliberate perturbation",
                         perturbation_end_ns(ep) if cfg.drop_perturbations else None)):
        if t_drop is None:
            continue
        keep = t_first + steps * dt_ns >= t_drop
        log.debug("%s episode %d: %s; %d samples before it dropped", path, ep.index, why,
                  int((~keep).sum()))
        steps = steps[keep]
        if not len(steps):
            return None
    rise = retry_rise_ns(ep, desc, codec) if cfg.drop_retry_rise else None
    if rise is not None:
        t = t_first + steps * dt_ns
        keep = (t < rise[0]) | (t > rise[1])
        log.debug("%s episode %d: the retry's rise; %d samples in it dropped", path, ep.index,
                  int((~keep).sum()))
        steps = steps[keep]
        if not len(steps):
            return None
    t_obs = t_first + steps * dt_ns
    i_state = _latest(ep.time_ns, t_obs)
    t_act = t_obs[:, None] + np.arange(h)[None] * dt_ns                     # [K, H]
    valid = t_act <= t_last
    i_cmd = _latest(ep.command_time_ns, t_act.ravel()).reshape(t_act.shape)
    states, actions, cposes, rposes = [], [], [], []
    for k in range(len(steps)):
        q_obs = ep.joint_position[i_state[k]]
        q_traj = ep.command_position[i_cmd[k]]
        states.append(codec.encode_state(q_obs))
        a = codec.encode_actions(q_traj, q_obs, cfg.action_mode)
        actions.append(np.where(valid[k][:, None], a, a[np.flatnonzero(valid[k])[-1]]))
        poses = codec.camera_poses(q_obs)
        cposes.append(np.stack([poses[c] for c in cams]))
        rposes.append(np.stack(codec.reference_camera_poses(q_obs)))
    frames = []
    for k in range(len(steps)):
        row = []
        for c in cams:
            s = ep.cameras[c]
            row.append(s.jpeg[int(_latest(s.time_ns, np.array([t_obs[k]]))[0])])
        frames.append(row)
    amask = np.asarray(codec.mask_for(cfg.action_mode), bool)
    hist = _history(ep, cfg, codec, cams[0], t_first, steps, dt_ns, amask) \
        if cfg.context_chunks else {}
    named = named_object(ep.instruction, ep.objects)
    if named is not None:
        t_grasp = first_grasp_ns(ep, desc)
        hist["target"] = object_target(named)
        # No grasp at all: the object rests where the reset put it all episode long.
        hist["target_valid"] = (t_obs <= t_grasp if t_grasp is not None
                                else np.ones(len(steps), bool))
        hist["cubes"], hist["cubes_mask"] = cube_targets(ep.objects)
        intr = desc.cameras[0].intrinsics
        pix = [cube_pixels(ep.objects, cposes[k][0], intr) for k in range(len(steps))]
        hist["cube_uv"] = np.stack([p[0] for p in pix])
        hist["cube_uv_mask"] = np.stack([p[1] for p in pix])
        hist["named_cube"] = cube_index(named.name)
    return _Episode(
        path=path, index=index, file_index=ep.index, task=ep.task, instruction=ep.instruction,
        platform=desc.platform, cameras=cams, steps=steps,
        states=np.stack(states).astype(np.float32),
        actions=(np.stack(actions) * amask).astype(np.float32), step_valid=valid,
        camera_poses=np.stack(cposes), reference_poses=np.stack(rposes), frames=frames,
        state_mask=np.asarray(codec.mask, bool), action_mask=amask,
        ee_types=tuple(int(t) for t in codec.ee_types),
        blocks=tuple(int(i) for i in codec.arm_indices), calibrated=bool(codec.calibrated()),
        speed=int(round(ep.duration_s * rate)), fps=int(round(rate)),
        view_direction=desc.cameras[0].view_direction,
        joints=np.asarray(ep.joint_position[i_state], np.float64), codec=codec, **hist)


def _history(ep, cfg: DatasetConfig, codec, camera: str, t_first: int, steps: np.ndarray,
             dt_ns: float, amask: np.ndarray) -> dict:
    """Chunk j of sample k starts at step k - (C - j) K and holds the K commands from there."""
    c, kc = cfg.context_chunks, cfg.context_steps
    n = len(steps)
    states = np.zeros((n, c, 80), np.float32)
    actions = np.zeros((n, c, kc, 80), np.float32)
    present = np.zeros((n, c), bool)
    frames: list[list[bytes | None]] = [[None] * c for _ in range(n)]
    cam = ep.cameras[camera]
    for i, k in enumerate(steps):
        for j in range(c):
            s = int(k) - (c - j) * kc
            if s < 0:
                continue
            t0 = t_first + s * dt_ns
            q_obs = ep.joint_position[_latest(ep.time_ns, np.array([t0]))[0]]
            q_traj = ep.command_position[_latest(ep.command_time_ns,
                                                 t0 + np.arange(kc) * dt_ns)]
            states[i, j] = codec.encode_state(q_obs)
            actions[i, j] = codec.encode_actions(q_traj, q_obs, cfg.action_mode) * amask
            frames[i][j] = cam.jpeg[int(_latest(cam.time_ns, np.array([t0]))[0])]
            present[i, j] = True
    return dict(hist_states=states, hist_actions=actions, hist_frames=frames,
                hist_present=present)


def decode_frame(data: bytes, size: int) -> np.ndarray:
    from PIL import Image

    with Image.open(io.BytesIO(data)) as im:
        im = im.convert("RGB")
        if im.size != (size, size):
            im = im.resize((size, size), Image.BICUBIC)
        return np.asarray(im)


class EpisodeDataset:
    """All observation steps of the given recordings, in a fixed order (file, episode, step)."""

    def __init__(self, paths: str | list[str], cfg: DatasetConfig = DatasetConfig()) -> None:
        from tether_recorder.reader import open_episodes

        self.cfg = cfg
        self.episodes: list[_Episode] = []
        codecs = _Codecs()
        for path in expand_episodes(paths):
            for ep in open_episodes(path, decode_images=False):
                e = _episode_samples(ep, path, len(self.episodes), cfg, codecs(ep.description)
                                     if ep.description is not None else None)
                if e is not None:
                    self.episodes.append(e)
        if not self.episodes:
            raise DatasetError(f"no usable episodes in {paths}")
        self.index = [(e.index, k) for e in self.episodes for k in range(len(e.steps))]
        log.info("dataset: %d samples from %d episodes", len(self.index), len(self.episodes))

    def __len__(self) -> int:
        return len(self.index)

    @property
    def platforms(self) -> list[str]:
        return sorted({e.platform for e in self.episodes})

    def group(self, i: int) -> tuple:
        """Samples with the same group can share a batch (same tokens, cameras, masks)."""
        e = self.episodes[self.index[i][0]]
        return (e.platform, e.cameras, e.blocks)

    def __getitem__(self, i: int) -> Sample:
        ei, k = self.index[i]
        e = self.episodes[ei]
        size = self.cfg.image_size
        images = np.stack([decode_frame(f, size) for f in e.frames[k]])
        hist = {}
        if e.hist_present is not None:
            blank = np.zeros((size, size, 3), np.uint8)
            hist = dict(
                history_images=np.stack([blank if f is None else decode_frame(f, size)
                                         for f in e.hist_frames[k]]),
                history_states=e.hist_states[k], history_actions=e.hist_actions[k],
                history_present=e.hist_present[k])
        return Sample(
            images=images, cameras=e.cameras, state=e.states[k], state_mask=e.state_mask,
            actions=e.actions[k], action_mask=e.action_mask, step_valid=e.step_valid[k],
            camera_poses=e.camera_poses[k], reference_poses=e.reference_poses[k],
            ee_types=e.ee_types, blocks=e.blocks, calibrated=e.calibrated,
            prompt=PromptFields(e.platform, e.instruction, e.speed, e.fps, e.view_direction),
            task=e.task, episode=ei, step=int(e.steps[k]), target=e.target,
            target_valid=bool(e.target_valid[k]) if e.target_valid is not None else False,
            cubes=e.cubes, cubes_mask=e.cubes_mask,
            cube_uv=e.cube_uv[k] if e.cube_uv is not None else None,
            cube_uv_mask=e.cube_uv_mask[k] if e.cube_uv_mask is not None else None,
            named_cube=e.named_cube, joints=e.joints[k] if e.joints is not None else None,
            **hist)

    def codec(self, episode: int):
        """The EmbodimentCodec of episode `episode` (Sample.episode): its kinematics."""
        return self.episodes[episode].codec

    def norm_values(self, platform: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(values [N, 80], valid [N, 80], is_action [N]) of every state and valid action row
        of a platform: what the normalisation quantiles are computed from."""
        vals, oks, kinds = [], [], []
        for e in self.episodes:
            if e.platform != platform:
                continue
            vals.append(e.states)
            oks.append(np.broadcast_to(e.state_mask, e.states.shape))
            kinds.append(np.zeros(len(e.states), bool))
            a = e.actions[e.step_valid]
            vals.append(a)
            oks.append(np.broadcast_to(e.action_mask, a.shape))
            kinds.append(np.ones(len(a), bool))
        return np.concatenate(vals), np.concatenate(oks), np.concatenate(kinds)
