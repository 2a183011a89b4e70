//! The smoother's control logic without any I/O: one `tick` per control period (clock,
//! chunk store, watchdog, ruckig streaming, setpoint check, RTC schedule) and `offer` for
//! every arriving chunk. The binary wires it to the bus; tests drive it directly.

use crate::chunk::{ChunkStore, Offer};
use crate::clock::{Histogram, PolicyClock};
use crate::config::{ConfigError, SmootherConfig};
use crate::limits::{validate_chunk, LimitError, Limits, SetpointChecker};
use crate::scheduler::{RequestSpec, Scheduler};
use crate::stream::{Goal, Streamer};
use crate::watchdog::{Mode, Watchdog};
use tether_schemas::v1::{self, SmootherState};
use thiserror::Error;

/// How far past a position limit a re-anchor state may be (rad or m) and still be followed.
const REANCHOR_LIMIT_TOL: f64 = 0.01;

#[derive(Debug, Error)]
pub enum CoreError {
    #[error(transparent)]
    Invalid(#[from] LimitError),
    #[error("chunk (step {step}): {source}")]
    Infeasible { step: u64, source: ConfigError },
    #[error("chunk (step {step}): dt {dt} does not match the policy step {policy_dt}")]
    DtMismatch { step: u64, dt: f64, policy_dt: f64 },
}

/// Velocity (unit/s) under which the arm counts as at rest for the safe stop.
const REST_TOL: f64 = 1e-4;

pub struct Core {
    cfg: SmootherConfig,
    pub limits: Limits,
    policy_dt: f64,
    pub clock: PolicyClock,
    pub store: ChunkStore,
    pub sched: Scheduler,
    pub stream: Streamer,
    pub checker: SetpointChecker,
    pub watchdog: Watchdog,
    pub ruckig_us: Histogram,
    pub received: u64,
    pub rejected: u64,
    pub last_error: String,
    stopping: bool,
    stopped: bool,
    first_chunk_checked: bool,
    tpos: Vec<f64>,
    tvel: Vec<f64>,
    /// Policy step of the last re-anchor: answers to requests sent before it are dropped.
    reanchored_at: u64,
    pub reanchors: u64,
    /// Streaming errors are logged at most once per second of policy steps, with a count of
    /// those left out: each carries ruckig's whole input, and a run of them at 500 Hz made
    /// 49 MB of log in 16 demo episodes (session 31).
    err_logged_at: Option<u64>,
    errs_unlogged: u64,
}

impl Core {
    pub fn new(cfg: SmootherConfig, limits: Limits, policy_rate_hz: f64, q0: &[f64]) -> Self {
        let control_dt = 1.0 / cfg.control_rate_hz;
        let n = limits.dof();
        let stream = Streamer::new(limits.clone(), control_dt, q0);
        let watchdog = Watchdog::new(&stream.pos);
        Core {
            sched: Scheduler::new(&cfg),
            clock: PolicyClock::new(cfg.control_rate_hz, policy_rate_hz),
            checker: SetpointChecker::new(limits.clone(), control_dt),
            policy_dt: 1.0 / policy_rate_hz,
            store: ChunkStore::default(),
            stream,
            watchdog,
            ruckig_us: Histogram::default(),
            received: 0,
            rejected: 0,
            last_error: String::new(),
            stopping: false,
            stopped: false,
            first_chunk_checked: false,
            tpos: vec![0.0; n],
            tvel: vec![0.0; n],
            reanchored_at: 0,
            reanchors: 0,
            err_logged_at: None,
            errs_unlogged: 0,
            limits,
            cfg,
        }
    }

    pub fn policy_step(&self) -> u64 {
        self.clock.step()
    }

    pub fn state(&self) -> SmootherState {
        if self.stopped {
            SmootherState::Stopped
        } else if self.watchdog.mode == Mode::Running && !self.stopping {
            SmootherState::Running
        } else {
            SmootherState::Holding
        }
    }

    /// A chunk arrived. `sent_step` is the step its request was sent at (None for scripted
    /// chunks). Invalid chunks are counted and never executed.
    pub fn offer(&mut self, msg: &v1::ActionChunk, sent_step: Option<u64>) -> Result<Offer, CoreError> {
        let t = self.clock.step();
        self.received += 1;
        if let Some(s) = sent_step {
            self.sched.on_answer(s, t, true);
            if s < self.reanchored_at {
                tracing::info!(policy_step = t, sent_step = s, since = self.reanchored_at,
                    "chunk asked for before the re-anchor dropped");
                return Ok(Offer::Superseded { sent_step: s, since: self.reanchored_at });
            }
        }
        let r = self.accept(msg, t);
        if let Err(e) = &r {
            self.rejected += 1;
            self.last_error = e.to_string();
            tracing::error!(rejected = self.rejected, "rejected {e}");
        }
        r
    }

    fn accept(&mut self, msg: &v1::ActionChunk, t: u64) -> Result<Offer, CoreError> {
        let mut chunk = validate_chunk(msg, &self.limits)?;
        if (chunk.dt - self.policy_dt).abs() > 0.01 * self.policy_dt {
            return Err(CoreError::DtMismatch { step: chunk.step, dt: chunk.dt, policy_dt: self.policy_dt });
        }
        let s = self.cfg.execution_horizon as u64;
        if self.sched.is_sync() {
            // Synchronous baseline: the arm held still while waiting, so the chunk starts now
            // at its first action, and only s actions are executed.
            chunk.step = t;
            chunk.truncate(s as usize);
        } else if !self.first_chunk_checked {
            self.cfg
                .check_horizon(chunk.horizon, self.cfg.d_init)
                .map_err(|source| CoreError::Infeasible { step: chunk.step, source })?;
            self.first_chunk_checked = true;
        }
        let offer = self.store.offer(chunk, t, if self.sched.is_sync() { 0 } else { s });
        match &offer {
            Offer::Stale { index, limit } => {
                self.last_error = format!("stale chunk dropped: t - k = {index} >= H - s = {limit}");
                tracing::warn!(policy_step = t, chunk_step = msg.step, index, limit, "stale chunk dropped");
            }
            Offer::OutOfOrder { step, current } => {
                tracing::warn!(policy_step = t, step, current, "out-of-order chunk dropped");
            }
            Offer::Switched { index } => {
                tracing::debug!(policy_step = t, chunk_step = msg.step, index, "switched chunk");
            }
            Offer::Pending | Offer::Superseded { .. } => {}
        }
        Ok(offer)
    }

    /// The request sent at `sent_step` failed (timeout, remote error).
    pub fn request_failed(&mut self, sent_step: u64, error: String) {
        let t = self.clock.step();
        self.sched.on_answer(sent_step, t, false);
        tracing::warn!(policy_step = t, sent_step, "policy request failed: {error}");
        self.last_error = error;
    }

    /// The arm was moved outside the command stream (an episode reset teleported it to `q`,
    /// the measured state): start over there, at rest, holding, with no chunk. Setpoints
    /// continue from `q` instead of pulling the arm back to where the last chunk left it, and
    /// the next request's remainder is empty (nothing of the old episode's chunk is kept).
    /// A `q` of the wrong length or with a non-finite value is refused and changes nothing.
    pub fn reanchor(&mut self, q: &[f64]) -> Result<(), String> {
        if q.len() != self.limits.dof() || q.iter().any(|x| !x.is_finite()) {
            return Err(format!("re-anchor state has {} positions (finite: {}), the robot {} joints",
                q.len(), q.iter().all(|x| x.is_finite()), self.limits.dof()));
        }
        // A measured state can sit a hair past a limit (a gripper on its stop); one further
        // out is not this robot's state, and re-anchoring there would be clamped into a jump.
        let l = &self.limits;
        if let Some(j) = (0..q.len()).find(|&j| q[j] < l.min_pos[j] - REANCHOR_LIMIT_TOL || q[j] > l.max_pos[j] + REANCHOR_LIMIT_TOL) {
            return Err(format!("re-anchor state joint {j} ({}) = {:.4} is outside its limits [{:.4}, {:.4}]",
                l.names[j], q[j], l.min_pos[j], l.max_pos[j]));
        }
        let t = self.clock.step();
        if let Err(e) = self.stream.reanchor(q) {
            // The state is set to q at rest even so; the next tick plans from there.
            tracing::warn!(policy_step = t, "{e}");
        }
        self.store.clear();
        self.sched.forget_in_flight();
        let holds = self.watchdog.holds;
        self.watchdog = Watchdog::new(&self.stream.pos);
        self.watchdog.holds = holds;
        // The jump from the old setpoint to q is the reset's, not a setpoint of ours.
        self.checker.reset();
        self.reanchored_at = t;
        self.reanchors += 1;
        Ok(())
    }

    /// Start the safe stop: decelerate within limits, then report STOPPED.
    pub fn begin_stop(&mut self) {
        self.stopping = true;
    }

    pub fn is_stopped(&self) -> bool {
        self.stopped
    }

    /// One control period. Returns a request to send when one is due (policy source only).
    pub fn tick(&mut self, want_requests: bool) -> Option<RequestSpec> {
        let t = self.clock.step();
        let tau = self.clock.tau();
        self.store.advance(t);
        let goal = if self.stopping {
            Goal::Brake
        } else {
            match self.watchdog.update(&self.store, t) {
                Mode::Running => match self.store.current() {
                    Some(c) => {
                        let la = self.cfg.lookahead_steps;
                        c.target(tau + la, &mut self.tpos, &mut self.tvel);
                        Goal::Track { pos: &self.tpos, vel: &self.tvel, arrive_in: la * self.policy_dt }
                    }
                    None => Goal::Hold { pos: &self.watchdog.hold },
                },
                Mode::Holding => Goal::Hold { pos: &self.watchdog.hold },
            }
        };
        if let Err(e) = self.stream.step(goal) {
            self.last_error = e.to_string();
            let every = (1.0 / self.policy_dt).round().max(1.0) as u64;
            if self.err_logged_at.is_none_or(|s| t >= s + every) {
                tracing::error!(policy_step = t, not_logged_since = self.errs_unlogged,
                    fallback_ticks = self.stream.errors, "{e}");
                self.err_logged_at = Some(t);
                self.errs_unlogged = 0;
            } else {
                self.errs_unlogged += 1;
            }
        }
        self.ruckig_us.record(self.stream.last_update_us);
        if self.checker.check(&self.stream.pos) > 0 {
            tracing::error!(policy_step = t, "limit violation: {}", self.checker.last_violation);
        }
        if self.stopping && self.stream.is_at_rest(REST_TOL) {
            self.stopped = true;
        }
        let req = (want_requests && !self.stopping && self.sched.due(t, &self.store))
            .then(|| {
                let r = self.sched.make_request(t, &self.store);
                RequestSpec { episode: self.reanchors, ..r }
            });
        self.clock.advance();
        req
    }
}
