"""The policy's front door: tether/policy/<model>/infer (InferenceRequest -> ActionChunk).

Per request: decode images -> VLM features (query to tether/vlm/<model>/encode) -> canonical
state and camera poses (embodiment codec) -> guided flow sampling -> native waypoints (codec).
Bad requests get an Error reply that says what was wrong; the service keeps serving.
"""

from __future__ import annotations

import hashlib
import json
import logging
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, replace

import numpy as np
from tether_bus import Bus, QueryTimeout, RemoteError, ReplyError
from tether_schemas import ErrorCode
from tether_schemas.tensors import TensorError, expect, from_tensor, to_tensor
from tether_schemas.v1.common_pb2 import DType
from tether_schemas.v1.policy_pb2 import (
    ActionChunk, ActionMode, HistoryEntry, InferenceRequest, RtcMethod, RtcSchedule,
    VlmEncodeRequest, VlmFeatures,
)

from tether_expert.checkpoint import Policy
from tether_expert.model.packing import CANONICAL_DIM
from tether_expert.normalize import NormStats
from tether_expert.sampling import (
    PolicyInputs, RtcConfig, SamplingError, sample, valid_noise_scale,
)
from tether_expert.target_hold import TargetHold
from tether_vlm.images import ImageDecodeError, decode_image, resize_rgb, rgb8_message

log = logging.getLogger("tether.expert")
E = ErrorCode
_SCHEDULE = {RtcSchedule.RTC_SCHEDULE_UNSPECIFIED: "exp", RtcSchedule.RTC_SCHEDULE_EXP: "exp",
             RtcSchedule.RTC_SCHEDULE_LINEAR: "linear"}


@dataclass(frozen=True)
class ServiceConfig:
    model_id: str
    vlm_model: str
    vlm_timeout_s: float = 5.0
    action_mode: str | None = None     # joint | ee: how chunks are decoded to waypoints;
                                       # None: the mode the checkpoint was trained in
    hard_mask_jacobian: str = "vjp"    # RTC_METHOD_HARD_MASK guidance variant
    default_beta: float = 5.0
    num_steps: int | None = None       # None: the checkpoint's (4, or 10 with context)
    noise_scale: float | None = None   # initial flow noise x this; None: the checkpoint's
    codec_cache: int = 16
    target_log: str | None = None      # JSONL path: per chunk the VLM target it was sampled
                                       # with (diagnostics: `tether eval --traces`)
    target_hold_chunks: int = 3        # serve the median of an episode's first N VLM targets
                                       # for the rest of it (tether_expert.target_hold); 0: off

    def __post_init__(self) -> None:
        if self.action_mode not in (None, "joint", "ee"):
            raise ValueError(f"action_mode {self.action_mode!r}: expected joint or ee")
        if self.hard_mask_jacobian not in ("vjp", "identity"):
            raise ValueError("hard_mask_jacobian must be vjp or identity")
        if self.noise_scale is not None and not valid_noise_scale(self.noise_scale):
            raise ValueError(f"noise_scale {self.noise_scale}: must be finite and >= 0")
        if self.num_steps is not None and self.num_steps < 1:
            raise ValueError(f"num_steps {self.num_steps}: must be >= 1 (Euler steps)")
        if self.target_hold_chunks < 0:
            raise ValueError(f"target_hold_chunks {self.target_hold_chunks}: must be >= 0 "
                             f"(0 = off)")


class PolicyService:
    """Cheap to construct; `start` declares the queryable and the liveliness token."""

    def __init__(self, policy: Policy, cfg: ServiceConfig) -> None:
        if policy.expert is None:
            raise ValueError("policy has no expert weights")
        trained = policy.cfg.action_mode
        if cfg.action_mode == "ee" and trained != "ee":
            raise ValueError(f"action_mode ee: policy {policy.cfg.model_id!r} was trained in "
                             f"{trained!r} mode, so its end-effector slots are untrained; serve "
                             f"it in joint mode or train with --action-mode ee")
        self.policy, self.cfg = policy, cfg
        self.decode_mode = cfg.action_mode or trained
        self._codecs: OrderedDict[str, object] = OrderedDict()
        self._lock = threading.Lock()  # one sampling at a time
        self._bus: Bus | None = None
        self._target_log = None        # opened by start() when cfg.target_log is set
        self.target_hold = TargetHold(cfg.target_hold_chunks)
        self.served = 0

    # -- lifecycle ------------------------------------------------------------------------
    def start(self, bus: Bus, *, vlm_wait_s: float = 0.0, stop: threading.Event | None = None
              ) -> None:
        """Declare the queryable; announce liveliness once a VLM encoder is visible (or after
        `vlm_wait_s`: a front door that cannot reach its encoder is not ready, but requests
        still get a clear UNAVAILABLE error rather than silence)."""
        self._bus = bus
        if self.cfg.target_log:
            # line-buffered: a reader (tether eval) sees each chunk's line as it is served
            self._target_log = open(self.cfg.target_log, "a", buffering=1, encoding="utf-8")
        log.info("warm-up: %.0f ms", self.warm_up())
        bus.queryable("infer", InferenceRequest, ActionChunk, self.handle, model=self.cfg.model_id)
        deadline = time.monotonic() + vlm_wait_s
        while not self.vlm_visible():
            if time.monotonic() >= deadline or (stop is not None and stop.is_set()):
                if vlm_wait_s > 0:
                    log.warning("no vlm_encoder liveliness token after %.0f s; serving anyway",
                                vlm_wait_s)
                break
            time.sleep(0.2)
        bus.liveliness_token("action_expert")
        log.info("action_expert %s ready (H=%d, %d steps, noise scale %g, trained on %s "
                 "actions, decoding %s, VLM %s)", self.cfg.model_id, self.policy.cfg.chunk_len,
                 self.num_steps, self.noise_scale, self.policy.cfg.action_mode,
                 self.decode_mode, self.cfg.vlm_model)

    def warm_up(self, rounds: int = 2) -> float:
        """First sampling passes are several times slower (allocator, kernel selection); run
        them before announcing readiness, with and without RTC guidance."""
        d = self.policy.cfg.vlm.hidden
        mask = np.zeros(CANONICAL_DIM, bool)
        mask[0:17] = mask[29:46] = True
        eye = np.stack([np.eye(4)] * 3)
        inp = PolicyInputs(state=np.where(mask, 0.1, 0.0), mask=mask, ee_types=(2, 3),
                           calibrated=True, visual_tokens=np.zeros((75, d), np.float32),
                           visual_camera_index=np.repeat(np.arange(3, dtype=np.int32), 25),
                           visual_patch_coords=np.full((75, 2), 0.5, np.float32),
                           language_tokens=np.zeros((8, d), np.float32), camera_poses=eye,
                           reference_poses=eye[:2])
        h = self.policy.cfg.chunk_len
        t0 = time.perf_counter()
        with self._lock:
            for _ in range(rounds):
                prev = sample(self.policy.expert, inp, NormStats.identity(), seed=0,
                              num_steps=self.num_steps)
                rtc = RtcConfig(prefix=prev[4:], prefix_start_step=4, delay_steps=3,
                                execution_horizon=h // 2)
                sample(self.policy.expert, inp, NormStats.identity(), seed=1,
                       num_steps=self.num_steps, chunk_step=4, rtc=rtc)
        return (time.perf_counter() - t0) * 1e3

    def vlm_visible(self) -> bool:
        try:
            replies = self._bus.session.liveliness().get("tether/alive/vlm_encoder/*",
                                                         timeout=1.0)
            return any(r.ok is not None for r in replies)
        except Exception:  # session closing; treat as not visible
            log.debug("liveliness query failed", exc_info=True)
            return False

    def stop(self) -> None:
        if self._bus is not None:
            self._bus.close()
            self._bus = None
        if self._target_log is not None:
            self._target_log.close()
            self._target_log = None

    @property
    def num_steps(self) -> int:
        return self.cfg.num_steps or self.policy.cfg.num_steps

    @property
    def noise_scale(self) -> float:
        return self.policy.cfg.noise_scale if self.cfg.noise_scale is None \
            else self.cfg.noise_scale

    # -- pieces ---------------------------------------------------------------------------
    def codec_for(self, desc):
        """One EmbodimentCodec per distinct description (building one loads the robot model)."""
        from tether_expert.codec import CodecError, EmbodimentCodec

        d = type(desc)()
        d.CopyFrom(desc)
        d.ClearField("header")
        key = hashlib.sha256(d.SerializeToString(deterministic=True)).hexdigest()
        codec = self._codecs.get(key)
        if codec is None:
            try:
                codec = EmbodimentCodec(desc)
            except CodecError as e:
                raise ReplyError(E.ERROR_CODE_INVALID_ARGUMENT, f"embodiment: {e}") from None
            self._codecs[key] = codec
            while len(self._codecs) > self.cfg.codec_cache:
                self._codecs.popitem(last=False)
        else:
            self._codecs.move_to_end(key)
        return codec

    def _stats(self, platform: str) -> NormStats:
        s = self.policy.stats.get(platform)
        if s is None:
            raise ReplyError(E.ERROR_CODE_UNKNOWN_EMBODIMENT,
                             f"embodiment.platform {platform!r} has no normalisation stats in "
                             f"policy {self.cfg.model_id!r} (known: {sorted(self.policy.stats)})")
        return s

    def _images(self, req: InferenceRequest) -> tuple[list[str], list]:
        """Decoded, resized current views in the description's camera order."""
        size = self.policy.cfg.vlm.image_size
        described = [c.name for c in req.embodiment.cameras]
        if not described:
            raise ReplyError(E.ERROR_CODE_INVALID_ARGUMENT, "embodiment.cameras is empty")
        got: dict[str, object] = {}
        for i, im in enumerate(req.observation.images):
            if im.camera not in described:
                raise ReplyError(E.ERROR_CODE_INVALID_ARGUMENT,
                                 f"observation.images[{i}].camera {im.camera!r} is not in "
                                 f"embodiment.cameras {described}")
            if im.camera in got:
                raise ReplyError(E.ERROR_CODE_INVALID_ARGUMENT,
                                 f"observation.images: camera {im.camera!r} appears twice")
            got[im.camera] = im
        missing = [c for c in described if c not in got]
        if missing:
            raise ReplyError(E.ERROR_CODE_MISSING_CAMERA,
                             f"observation.images lacks cameras {missing} (got {sorted(got)})")
        try:
            frames = [rgb8_message(resize_rgb(decode_image(got[c], field=f"camera {c!r}"), size), c)
                      for c in described]
        except ImageDecodeError as e:
            raise ReplyError(E.ERROR_CODE_INVALID_ARGUMENT, str(e)) from None
        return described, frames

    def _history(self, req: InferenceRequest, stats: NormStats) -> list[HistoryEntry]:
        """Context chunks for the VLM, normalised like the expert's inputs (the history MLPs
        were trained on normalised vectors); dropped for the context-free variant."""
        if not self.policy.cfg.uses_context:
            return []
        size = self.policy.cfg.vlm.image_size
        out = []
        for i, h in enumerate(req.history):
            try:
                s = expect(h.state, field=f"history[{i}].state", dtype=DType.DTYPE_FLOAT32,
                           shape=(CANONICAL_DIM,))
                a = expect(h.actions, field=f"history[{i}].actions", dtype=DType.DTYPE_FLOAT32,
                           shape=(None, CANONICAL_DIM))
                imgs = [rgb8_message(resize_rgb(decode_image(m, field=f"history[{i}].images"),
                                                size), m.camera) for m in h.images]
            except (TensorError, ImageDecodeError) as e:
                raise ReplyError(E.ERROR_CODE_INVALID_ARGUMENT, str(e)) from None
            if not (np.isfinite(s).all() and np.isfinite(a).all()):
                raise ReplyError(E.ERROR_CODE_INVALID_ARGUMENT, f"history[{i}]: NaN/inf")
            out.append(HistoryEntry(step=h.step, images=imgs,
                                    state=to_tensor(stats.normalize(s)),
                                    actions=to_tensor(stats.normalize_action(a))))
        return out

    def _rtc(self, req: InferenceRequest) -> tuple[RtcConfig | None, int]:
        r = req.rtc
        m = r.method
        if m in (RtcMethod.RTC_METHOD_UNSPECIFIED, RtcMethod.RTC_METHOD_NONE):
            return None, RtcMethod.RTC_METHOD_NONE if m else 0
        if m not in (RtcMethod.RTC_METHOD_HARD_MASK, RtcMethod.RTC_METHOD_SOFT_VJP,
                     RtcMethod.RTC_METHOD_SOFT_IDENTITY):
            raise ReplyError(E.ERROR_CODE_INVALID_ARGUMENT, f"rtc.method {m} is unknown")
        if r.schedule not in _SCHEDULE:
            raise ReplyError(E.ERROR_CODE_INVALID_ARGUMENT, f"rtc.schedule {r.schedule} is unknown")
        if not r.prefix.shape or (r.prefix.shape and r.prefix.shape[0] == 0):
            return None, RtcMethod.RTC_METHOD_NONE  # first chunk: nothing to continue
        try:
            prefix = expect(r.prefix, field="rtc.prefix", dtype=DType.DTYPE_FLOAT32,
                            shape=(None, CANONICAL_DIM))
            hard = m == RtcMethod.RTC_METHOD_HARD_MASK
            cfg = RtcConfig(
                prefix=prefix, prefix_start_step=int(r.prefix_start_step),
                delay_steps=int(r.delay_steps), execution_horizon=int(r.execution_horizon),
                schedule="hard" if hard else _SCHEDULE[r.schedule],
                jacobian=(self.cfg.hard_mask_jacobian if hard else
                          "vjp" if m == RtcMethod.RTC_METHOD_SOFT_VJP else "identity"),
                beta=float(r.beta) if r.beta > 0 else self.cfg.default_beta)
        except (TensorError, SamplingError) as e:
            raise ReplyError(E.ERROR_CODE_INVALID_ARGUMENT, str(e)) from None
        if cfg.execution_horizon > self.policy.cfg.chunk_len:
            raise ReplyError(E.ERROR_CODE_INVALID_ARGUMENT,
                             f"rtc.execution_horizon {cfg.execution_horizon} > chunk length "
                             f"{self.policy.cfg.chunk_len}")
        return cfg, m

    @staticmethod
    def _prefix_at(codec, prefix: np.ndarray, q: np.ndarray) -> np.ndarray:
        """The RTC prefix with its end-effector slots re-expressed from the current observation.

        The smoother sends back the previous chunk's canonical rows, whose ee slots are deltas
        from the pose and camera axes of *that* chunk's observation; guiding the new chunk with
        them would pull it toward targets shifted by however far the arm has moved since. The
        prefix's joint slots are what was executed (with IK decoding the reply carries the IK
        solution there), so they give the absolute targets, and encoding them against q puts
        them in the new chunk's frame."""
        from tether_expert.codec import CodecError

        try:
            q_prefix = codec.decode_chunk(prefix, q, mode="joint")
            ee = codec.encode_actions(q_prefix, q, mode="ee")
        except CodecError as e:
            raise ReplyError(E.ERROR_CODE_INVALID_ARGUMENT, f"rtc.prefix: {e}") from None
        dims = codec.mask_for("ee") & ~codec.mask_for("joint")
        out = np.array(prefix, np.float32)
        out[:, dims] = ee[:, dims]
        return out

    def _features(self, req: InferenceRequest, frames, history, deadline: float | None,
                  held: np.ndarray | None = None) -> VlmFeatures:
        # the frames are in the description's camera order (`_images`), and so are these:
        # a VLM with a yaw reader projects into its camera with them
        enc = VlmEncodeRequest(images=frames, prompt=req.prompt, history=history,
                               cameras=req.embodiment.cameras)
        if held is not None:
            enc.held_target.CopyFrom(to_tensor(np.asarray(held, np.float32)))
        enc.header.trace_id = req.header.trace_id
        enc.header.robot_id = req.header.robot_id
        timeout = self.cfg.vlm_timeout_s
        if deadline is not None:
            timeout = min(timeout, deadline - time.monotonic())
            if timeout <= 0:
                raise ReplyError(E.ERROR_CODE_DEADLINE_EXCEEDED, "deadline passed before encoding")
        t0 = time.monotonic()
        try:
            return self._bus.query("encode", enc, VlmFeatures, timeout_s=timeout,
                                   model=self.cfg.vlm_model)
        except QueryTimeout:
            waited = time.monotonic() - t0
            why = (f"did not answer within {timeout:.2f} s" if waited >= 0.9 * timeout
                   else "is not reachable (no queryable on the key)")
            raise ReplyError(E.ERROR_CODE_UNAVAILABLE,
                             f"VLM encoder tether/vlm/{self.cfg.vlm_model}/encode {why}") from None
        except RemoteError as e:
            raise ReplyError(e.error.code, f"VLM encoder: {e.error.message}") from None

    def _log_target(self, req: InferenceRequest, target: np.ndarray) -> None:
        """One line per chunk: wall time, robot, step and the target (x, y m; cos, sin 4 yaw)
        that the chunk was sampled with."""
        line = {"t_wall": round(time.time(), 4), "robot": req.header.robot_id,
                "step": int(req.step), "target": [round(float(v), 5) for v in target]}
        try:
            self._target_log.write(json.dumps(line) + "\n")
        except OSError as e:   # a diagnostic must not cost the chunk
            log.warning("target log %s: %s; no longer written", self.cfg.target_log, e)
            self._target_log = None

    # -- the handler ----------------------------------------------------------------------
    def handle(self, req: InferenceRequest) -> ActionChunk:
        t0 = time.perf_counter()
        deadline = time.monotonic() + req.timeout_ms / 1e3 if req.timeout_ms else None
        desc = req.embodiment
        stats = self._stats(desc.platform)
        q = np.asarray(req.observation.state.position, np.float64)
        names = [j.name for j in desc.joints]
        if q.shape != (len(names),):
            raise ReplyError(E.ERROR_CODE_INVALID_ARGUMENT,
                             f"observation.state.position has {q.size} values, embodiment has "
                             f"{len(names)} joints {names}")
        if not np.isfinite(q).all():
            bad = [names[i] for i in np.flatnonzero(~np.isfinite(q))]
            raise ReplyError(E.ERROR_CODE_INVALID_ARGUMENT,
                             f"observation.state.position is NaN/inf for joints {bad}")
        cams, frames = self._images(req)
        rtc, rtc_method = self._rtc(req)
        history = self._history(req, stats)
        t1 = time.perf_counter()

        robot = req.header.robot_id
        held = self.target_hold.target_for(
            robot, int(req.step), b"%d|%s|" % (req.episode, desc.platform.encode())
            + req.prompt.SerializeToString(deterministic=True))
        feats = self._features(req, frames, history, deadline, held)
        if held is None and feats.HasField("target"):
            try:
                self.target_hold.observe(robot, from_tensor(feats.target, field="target"))
            except TensorError as e:
                raise ReplyError(E.ERROR_CODE_INTERNAL, f"VLM features: {e}") from None
        t2 = time.perf_counter()

        codec = self.codec_for(desc)
        state = codec.encode_state(q)
        poses = codec.camera_poses(q)
        refs = codec.reference_camera_poses(q)
        if rtc is not None and self.policy.cfg.action_mode == "ee":
            rtc = replace(rtc, prefix=self._prefix_at(codec, rtc.prefix, q))
        t3 = time.perf_counter()

        try:
            vis = expect(feats.visual_tokens, field="visual_tokens", dtype=DType.DTYPE_FLOAT32,
                         shape=(None, self.policy.cfg.expert.d_vlm))
            inp = PolicyInputs(
                # The dims of the mode trained in, as in training (dataset: mask_for(mode)):
                # for a joint-mode policy the ee slots stay masked, never left as noise.
                state=state, mask=codec.mask_for(self.policy.cfg.action_mode),
                state_mask=codec.mask,
                ee_types=tuple(int(t) for t in codec.ee_types),
                # Token order = the codec's arm order, which ee_types and refs follow too.
                blocks=tuple(int(i) for i in codec.arm_indices),
                calibrated=codec.calibrated(), visual_tokens=vis,
                visual_camera_index=from_tensor(feats.visual_camera_index),
                visual_patch_coords=from_tensor(feats.visual_patch_coords),
                language_tokens=expect(feats.language_tokens, field="language_tokens",
                                       dtype=DType.DTYPE_FLOAT32,
                                       shape=(None, self.policy.cfg.expert.d_vlm)),
                camera_poses=np.stack([poses[c] for c in cams]),
                reference_poses=np.stack(refs),
                target=(expect(feats.target, field="target", dtype=DType.DTYPE_FLOAT32,
                               shape=(4,)) if feats.HasField("target") else None))
        except TensorError as e:
            raise ReplyError(E.ERROR_CODE_INTERNAL, f"VLM features do not fit the expert: {e}"
                             ) from None
        if deadline is not None and time.monotonic() > deadline:
            raise ReplyError(E.ERROR_CODE_DEADLINE_EXCEEDED,
                             f"deadline of {req.timeout_ms} ms passed before sampling")
        try:
            with self._lock:
                chunk = sample(self.policy.expert, inp, stats, num_steps=self.num_steps,
                               chunk_step=int(req.step), rtc=rtc,
                               noise_scale=self.noise_scale)
                if self._target_log is not None and inp.target is not None:
                    self._log_target(req, inp.target)   # under the lock: one writer
        except SamplingError as e:
            raise ReplyError(E.ERROR_CODE_INVALID_ARGUMENT, str(e)) from None
        t4 = time.perf_counter()

        from tether_expert.codec import CodecError

        try:
            waypoints = codec.decode_chunk(chunk, q, mode=self.decode_mode)
            if self.decode_mode == "ee":
                # The reply's joint slots become the IK solution: the smoother sends this
                # chunk back as the next RTC prefix, whose ee slots _prefix_at re-derives from
                # its joint slots, so they must be what is executed, not the model's own
                # joint guess (which can sit centimetres from its ee deltas).
                joints = codec.mask_for("joint")
                chunk = np.where(joints, codec.encode_actions(waypoints, q, mode="joint"),
                                 chunk).astype(np.float32)
        except CodecError as e:
            raise ReplyError(E.ERROR_CODE_INTERNAL, f"decode: {e}") from None
        t5 = time.perf_counter()

        rate = desc.policy_rate_hz or self.policy.cfg.policy_rate_hz
        reply = ActionChunk(
            step=req.step, dt=1.0 / rate, canonical=to_tensor(chunk.astype(np.float32)),
            mask=to_tensor(np.asarray(codec.action_mask, bool)),
            waypoints=to_tensor(np.asarray(waypoints, np.float64)),
            mode=(ActionMode.ACTION_MODE_JOINT if self.decode_mode == "joint"
                  else ActionMode.ACTION_MODE_END_EFFECTOR),
            model_id=self.cfg.model_id, rtc_method=rtc_method)
        reply.header.trace_id = req.header.trace_id
        reply.header.robot_id = req.header.robot_id
        t6 = time.perf_counter()
        tm = reply.timings
        tm.decode_ms, tm.encode_ms = (t1 - t0) * 1e3, (t2 - t1) * 1e3
        tm.codec_ms = ((t3 - t2) + (t5 - t4)) * 1e3
        tm.sample_ms, tm.serialize_ms = (t4 - t3) * 1e3, (t6 - t5) * 1e3
        tm.total_ms = (time.perf_counter() - t0) * 1e3
        self.served += 1
        log.debug("chunk k=%d rtc=%d total %.1f ms (encode %.1f, sample %.1f)", req.step,
                  rtc_method, tm.total_ms, tm.encode_ms, tm.sample_ms)
        return reply
