//! Jerk-limited streaming with rsruckig: one trajectory update per control tick from our own
//! last commanded state (never the measured one, which would inject sensor noise into the
//! derivatives) toward the goal of this tick. Ruckig plans time-optimally within the
//! velocity/acceleration/jerk limits and the position limits, so abrupt target changes (chunk
//! switches, watchdog holds) stay within limits by construction; `limits::SetpointChecker`
//! verifies that independently.

use crate::limits::Limits;
use rsruckig::prelude::*;
use std::time::Instant;
use thiserror::Error;

#[derive(Debug, Error)]
pub enum StreamError {
    #[error("ruckig ({goal}): {message}")]
    Ruckig { goal: &'static str, message: String },
}

/// What the arm should do this tick.
#[derive(Debug, Clone, Copy)]
pub enum Goal<'a> {
    /// Follow a moving reference: be at `pos` with velocity `vel` in `arrive_in` seconds
    /// (the reference sampled that far ahead). Asking for the future point at its own time
    /// makes an on-track plan simply continue along the reference; a plan to the present
    /// point would have to "run up" (move backwards first) to match its velocity.
    Track { pos: &'a [f64], vel: &'a [f64], arrive_in: f64 },
    /// Come to rest at `pos`.
    Hold { pos: &'a [f64] },
    /// Decelerate to zero velocity wherever that ends (safe stop).
    Brake,
}

/// A DoF's profile as phases (duration, start velocity, start acceleration, jerk): the
/// pre-trajectories (brake, accel), then the profile's seven; empty phases left out.
fn phases(pr: &Profile) -> Phases {
    let mut out = Phases { ph: [(0.0, 0.0, 0.0, 0.0); 11], n: 0 };
    let mut push = |x| {
        out.ph[out.n] = x;
        out.n += 1;
    };
    for b in [&pr.brake, &pr.accel] {
        for i in 0..2 {
            if b.duration > 0.0 && b.t[i] > 0.0 {
                push((b.t[i], b.v[i], b.a[i], b.j[i]));
            }
        }
    }
    for i in 0..7 {
        if pr.t[i] > 0.0 {
            push((pr.t[i], pr.v[i], pr.a[i], pr.j[i]));
        }
    }
    out
}

/// Up to 11 phases without allocating (the control thread calls this every tick).
struct Phases {
    ph: [(f64, f64, f64, f64); 11],
    n: usize,
}

impl std::ops::Deref for Phases {
    type Target = [(f64, f64, f64, f64)];
    fn deref(&self) -> &Self::Target {
        &self.ph[..self.n]
    }
}

/// The position range [min, max] that `phases` sweep from `p0`, integrated here: rsruckig's
/// velocity-interface profiles do not carry positions (their `p` reads 0 for some DoFs, so
/// `get_position_extrema` reported a stop at 0 m for a gripper at rest near 0.057).
fn travel(p0: f64, phases: &[(f64, f64, f64, f64)]) -> (f64, f64) {
    let (mut lo, mut hi, mut p) = (p0, p0, p0);
    let at = |p: f64, v: f64, a: f64, j: f64, t: f64| p + v * t + 0.5 * a * t * t + j * t * t * t / 6.0;
    for &(t, v, a, j) in phases {
        // interior extrema where v + a tau + j tau^2 / 2 = 0
        let mut roots = [f64::NAN; 2];
        if j.abs() > 1e-12 {
            let disc = a * a - 2.0 * j * v;
            if disc >= 0.0 {
                let r = disc.sqrt();
                roots = [(-a + r) / j, (-a - r) / j];
            }
        } else if a.abs() > 1e-12 {
            roots[0] = -v / a;
        }
        for tau in roots {
            if tau > 0.0 && tau < t {
                let x = at(p, v, a, j, tau);
                (lo, hi) = (lo.min(x), hi.max(x));
            }
        }
        p = at(p, v, a, j, t);
        (lo, hi) = (lo.min(p), hi.max(p));
    }
    (lo, hi)
}

/// An upper bound on how far a joint moving at `v` with acceleration `a` toward a limit (both
/// signed toward it) travels before a time-optimal brake (limits `am`, `jm`) stops it.
/// Braking turns the acceleration round to -A in (a + A)/J while the speed still grows, to at
/// most u + a^2/2J; then at most peak^2/2A at -A, and A/J to bring the acceleration back to
/// 0. So the stop is at most peak (a + 2A)/J + peak^2/2A away.
fn stop_bound(v: f64, a: f64, am: f64, jm: f64) -> f64 {
    let (u, a) = (v.max(0.0), a.max(0.0));
    let peak = u + a * a / (2.0 * jm);
    peak * (a + 2.0 * am) / jm + peak * peak / (2.0 * am)
}

/// Fraction of the velocity limit a tracked target may ask for, so that the plan keeps
/// headroom to correct position error without touching the limit.
const TARGET_VEL_FRACTION: f64 = 0.9;
/// A tracked target is kept this far inside each position limit (rad or m). On the limit
/// itself (ALOHA's fingers when the policy opens them wide) ruckig's plans end a rounding
/// error past it or find no profile at all, and the tick falls back to hold or brake:
/// hundreds of such ticks per episode in session 31's evaluations.
const TARGET_LIMIT_MARGIN: f64 = 1e-6;

/// A speed from which a joint stops within `room`: v^2 / (2a) + v a / (2 j) <= room / 2,
/// solved loosely by taking the smaller of the two bounds.
fn stop_cap(room: f64, max_acc: f64, max_jerk: f64) -> f64 {
    let by_acc = (max_acc * room.max(0.0)).sqrt();
    let by_jerk = max_jerk * room.max(0.0) / max_acc;
    by_acc.min(by_jerk)
}

pub struct Streamer {
    otg: Ruckig<0, ThrowErrorHandler>,
    input: InputParameter<0>,
    /// The last good plan (the one the current state was sampled from).
    output: OutputParameter<0>,
    /// Scratch for a new plan; swapped into `output` only once it has been accepted. A failed
    /// ruckig calculation overwrites the profiles of its trajectory in place (every DoF up to
    /// the one that failed), so planning straight into `output` destroyed the last good plan.
    trial: OutputParameter<0>,
    limits: Limits,
    /// A brake planned from a candidate next state, to check that every joint can still stop
    /// inside its position limits from there (`stoppable`).
    probe_input: InputParameter<0>,
    probe: OutputParameter<0>,
    tpos: Vec<f64>,
    tvel: Vec<f64>,
    /// Time along the last good plan, for following it when a new plan fails.
    along: f64,
    dt: f64,
    pub pos: Vec<f64>,
    pub vel: Vec<f64>,
    pub acc: Vec<f64>,
    /// Ticks on which the requested goal had no plan and a fallback was used.
    pub errors: u64,
    /// Ticks on which the next state would have left a joint unable to stop before its
    /// position limit, so the streamer braked from the last state instead (counted in
    /// `errors` too).
    pub guard_brakes: u64,
    pub last_update_us: f64,
}

impl Streamer {
    pub fn new(limits: Limits, dt: f64, q0: &[f64]) -> Self {
        let n = limits.dof();
        let mut input = InputParameter::new(Some(n));
        let mut pos = q0.to_vec();
        limits.clamp_position(&mut pos);
        let mut probe_input = InputParameter::new(Some(n));
        for j in 0..n {
            input.max_velocity[j] = limits.max_vel[j];
            input.max_acceleration[j] = limits.max_acc[j];
            input.max_jerk[j] = limits.max_jerk[j];
            input.current_position[j] = pos[j];
            probe_input.max_velocity[j] = limits.max_vel[j];
            probe_input.max_acceleration[j] = limits.max_acc[j];
            probe_input.max_jerk[j] = limits.max_jerk[j];
        }
        probe_input.control_interface = ControlInterface::Velocity;
        probe_input.synchronization = Synchronization::None;
        Streamer {
            otg: Ruckig::new(Some(n), dt),
            input,
            output: OutputParameter::new(Some(n)),
            trial: OutputParameter::new(Some(n)),
            probe_input,
            probe: OutputParameter::new(Some(n)),
            tpos: vec![0.0; n],
            tvel: vec![0.0; n],
            along: 0.0,
            dt,
            pos,
            vel: vec![0.0; n],
            acc: vec![0.0; n],
            limits,
            errors: 0,
            guard_brakes: 0,
            last_update_us: 0.0,
        }
    }

    /// Continue from this state (position, velocity, acceleration per DoF), e.g. one logged
    /// with a ruckig error, as the next tick's planning start.
    pub fn set_state(&mut self, pos: &[f64], vel: &[f64], acc: &[f64]) {
        for j in 0..self.pos.len() {
            (self.pos[j], self.vel[j], self.acc[j]) = (pos[j], vel[j], acc[j]);
            self.input.current_position[j] = pos[j];
            self.input.current_velocity[j] = vel[j];
            self.input.current_acceleration[j] = acc[j];
        }
    }

    /// Start over at rest at the measured position `q` (clamped into the limits): after an
    /// episode reset moved the arm outside the command stream. The hold planned here replaces
    /// the last good plan, which a failed tick would otherwise follow back towards the old
    /// pose. At rest, because a reset ends at rest (the sim zeroes the velocities).
    pub fn reanchor(&mut self, q: &[f64]) -> Result<(), StreamError> {
        let mut p = q.to_vec();
        self.limits.clamp_position(&mut p);
        let zero = vec![0.0; p.len()];
        self.set_state(&p, &zero, &zero);
        self.along = 0.0;
        self.safe_target(&p, &zero);
        self.to_state("re-anchor hold", None)
    }

    pub fn is_at_rest(&self, tol: f64) -> bool {
        self.vel.iter().all(|v| v.abs() < tol) && self.acc.iter().all(|a| a.abs() < tol * 10.0)
    }

    /// Clamp a tracked target into the position limits, and its velocity to a fraction of
    /// the limit, to what can still stop before the position limit it points at, and to what
    /// fits behind the target where the joint must overshoot it.
    fn safe_target(&mut self, pos: &[f64], vel: &[f64]) {
        let l = &self.limits;
        for j in 0..pos.len() {
            let m = TARGET_LIMIT_MARGIN.min(0.25 * (l.max_pos[j] - l.min_pos[j]));
            let p = pos[j].clamp(l.min_pos[j] + m, l.max_pos[j] - m);
            let mut v = vel[j].clamp(-TARGET_VEL_FRACTION * l.max_vel[j], TARGET_VEL_FRACTION * l.max_vel[j]);
            // Room ahead: after the target the joint must still stop before the limit it
            // moves towards.
            let ahead = if v > 0.0 { l.max_pos[j] - p } else { p - l.min_pos[j] };
            let cap = stop_cap(ahead, l.max_acc[j], l.max_jerk[j]);
            v = v.clamp(-cap, cap);
            // Room behind: to pass the target at v the joint needs a run-up, and it can only
            // take it in the room between the target and the limit behind it. From the wrong
            // side (below the target with v pointing down) it must overshoot into that room
            // first: ALOHA's fingers, 2e-5 m under a target 1e-6 m inside the open limit,
            // asked to pass it going down, had no plan (session 31). From the right side but
            // not yet moving that way it must turn round in it: the finger 2e-6 m above such
            // a target, creeping up, asked to pass it at 0.5 mm/s going down, had none either
            // (346 of the 369 fallback ticks logged in two of session 34's demos). A joint
            // already on its way there got its speed in that same room and keeps it.
            let (cur, w) = (self.pos[j], self.vel[j]);
            let on_its_way = (v < 0.0 && cur > p && w < 0.0) || (v > 0.0 && cur < p && w > 0.0);
            let behind = if v < 0.0 { l.max_pos[j] - p } else { p - l.min_pos[j] };
            let mut cap = stop_cap(behind, l.max_acc[j], l.max_jerk[j]);
            if on_its_way {
                cap = cap.max(w.abs());
            }
            v = v.clamp(-cap, cap);
            self.tpos[j] = p;
            self.tvel[j] = v;
        }
    }

    /// Plan from the current state into `trial`; on success (ruckig succeeded and the plan
    /// passed `check_plan`) it becomes `output`, otherwise `output` keeps the last good plan.
    fn run(&mut self, what: &'static str) -> Result<(), StreamError> {
        // Always recalculate. Ruckig skips the calculation when the input equals the one of
        // its last *successful* update and just samples the trajectory it holds, but a failed
        // calculation in between (a fallback tick) has already overwritten that trajectory,
        // so the "continuation" was sampled from a half-overwritten plan at the old plan's
        // time: jumps of thousands of rad/s^3 (tests/stream_fallback.rs).
        self.otg.reset();
        let t0 = Instant::now();
        let r = self.otg.update(&self.input, &mut self.trial);
        self.last_update_us += t0.elapsed().as_secs_f64() * 1e6;
        match r {
            Ok(RuckigResult::Working) | Ok(RuckigResult::Finished) => {
                self.check_plan().map_err(|message| StreamError::Ruckig { goal: what, message })?;
                std::mem::swap(&mut self.output, &mut self.trial);
                Ok(())
            }
            Ok(other) => Err(StreamError::Ruckig { goal: what, message: format!("{other:?}") }),
            Err(e) => Err(StreamError::Ruckig { goal: what, message: e.to_string() }),
        }
    }

    /// Do not trust a plan that ruckig reports as found: check every phase of every DoF
    /// against the jerk, acceleration and velocity limits (and the position limits when they
    /// were given). rsruckig's time-synchronised (step 2) profiles can violate them: e.g. a
    /// velocity-interface brake from v = -0.056, a = 5.9 synchronised to another DoF's
    /// 0.42 s used jerk -313 with a limit of 100. A rejected plan is treated as not found.
    fn check_plan(&self) -> Result<(), String> {
        let l = &self.limits;
        let with_pos = self.input.max_position.is_some();
        for (j, pr) in self.trial.trajectory.profiles[0].iter().enumerate().take(self.pos.len()) {
            let (jl, al, vl) = (l.max_jerk[j] * (1.0 + 1e-6), l.max_acc[j] * (1.0 + 1e-6) + 1e-9, l.max_vel[j] * (1.0 + 1e-6) + 1e-9);
            for &(t, v, a, jk) in phases(pr).iter() {
                let a_end = a + jk * t;
                let v_end = v + a * t + 0.5 * jk * t * t;
                // Velocity extremum inside the phase where the acceleration crosses zero.
                let tz = if jk != 0.0 { -a / jk } else { -1.0 };
                let v_mid = if tz > 0.0 && tz < t { v - 0.5 * a * a / jk } else { v };
                if jk.abs() > jl || a.abs() > al || a_end.abs() > al || v.abs() > vl || v_end.abs() > vl || v_mid.abs() > vl {
                    return Err(format!(
                        "plan rejected: joint {j} ({}) phase jerk {jk:.3} acc {a:.3}..{a_end:.3} vel {v:.3}..{v_end:.3} \
                         outside the limits ({}, {}, {})", l.names[j], l.max_jerk[j], l.max_acc[j], l.max_vel[j]));
                }
            }
            if with_pos {
                let ext = pr.get_position_extrema();
                if ext.min < l.min_pos[j] - 1e-9 || ext.max > l.max_pos[j] + 1e-9 {
                    return Err(format!(
                        "plan rejected: joint {j} ({}) reaches {:.6}..{:.6} outside the position limits",
                        l.names[j], ext.min, ext.max));
                }
            }
        }
        Ok(())
    }

    fn set_position_limits(&mut self, on: bool) {
        if on {
            self.input.min_position = Some(DataArrayOrVec::Heap(self.limits.min_pos.clone()));
            self.input.max_position = Some(DataArrayOrVec::Heap(self.limits.max_pos.clone()));
        } else {
            self.input.min_position = None;
            self.input.max_position = None;
        }
    }

    fn to_state(&mut self, what: &'static str, arrive_in: Option<f64>) -> Result<(), StreamError> {
        self.input.control_interface = ControlInterface::Position;
        self.input.synchronization = Synchronization::Time;
        self.input.minimum_duration = arrive_in;
        self.set_position_limits(true);
        for j in 0..self.pos.len() {
            self.input.target_position[j] = self.tpos[j];
            self.input.target_velocity[j] = self.tvel[j];
            self.input.target_acceleration[j] = 0.0;
        }
        self.run(what)
    }

    fn brake(&mut self) -> Result<(), StreamError> {
        self.input.control_interface = ControlInterface::Velocity;
        self.input.minimum_duration = None;
        // Every joint stops on its own time-optimal (step 1) profile, which is also its
        // shortest stopping distance: no time synchronisation, whose step-2 profiles are the
        // ones found violating the jerk limit, and no joint stopping later than it could.
        self.input.synchronization = Synchronization::None;
        // Braking only needs velocity/acceleration/jerk; position limits cannot be honoured
        // by a velocity plan anyway and only make it fail.
        self.set_position_limits(false);
        for j in 0..self.pos.len() {
            self.input.target_velocity[j] = 0.0;
            self.input.target_acceleration[j] = 0.0;
        }
        self.run("brake")
    }

    fn plan(&mut self, goal: Goal) -> Result<(), StreamError> {
        match goal {
            Goal::Track { pos, vel, arrive_in } => {
                self.safe_target(pos, vel);
                self.to_state("track", Some(arrive_in))
            }
            Goal::Hold { pos } => {
                self.safe_target(pos, &vec![0.0; pos.len()]);
                self.to_state("hold", None)
            }
            Goal::Brake => self.brake(),
        }
    }

    /// Clamp the emitted state into the position limits. A joint driven at a limit was seen a
    /// rounding error past it (session 25's ALOHA eval; plan extrema are checked to 1e-9, and
    /// the fallback brake plans without position limits). From outside every plan with
    /// position limits fails, so the brake then held the whole arm still, one limit violation
    /// per tick, until the episode ended. At the limit, motion further out is stopped.
    fn keep_inside(&mut self) {
        let l = &self.limits;
        for j in 0..self.pos.len() {
            let (lo, hi) = (l.min_pos[j], l.max_pos[j]);
            let out = if self.pos[j] < lo { -1.0 } else if self.pos[j] > hi { 1.0 } else { 0.0 };
            if out != 0.0 {
                self.pos[j] = self.pos[j].clamp(lo, hi);
                if self.vel[j] * out > 0.0 {
                    self.vel[j] = 0.0;
                }
                if self.acc[j] * out > 0.0 {
                    self.acc[j] = 0.0;
                }
            }
        }
    }

    /// The time-optimal brake from the state in `pos`, `vel`, `acc`, into `probe`.
    fn plan_stop(&mut self) -> Result<(), String> {
        for j in 0..self.pos.len() {
            self.probe_input.current_position[j] = self.pos[j];
            self.probe_input.current_velocity[j] = self.vel[j];
            self.probe_input.current_acceleration[j] = self.acc[j];
            self.probe_input.target_velocity[j] = 0.0;
            self.probe_input.target_acceleration[j] = 0.0;
        }
        self.otg.reset();
        let t0 = Instant::now();
        let r = self.otg.update(&self.probe_input, &mut self.probe);
        self.last_update_us += t0.elapsed().as_secs_f64() * 1e6;
        match r {
            Ok(RuckigResult::Working) | Ok(RuckigResult::Finished) => Ok(()),
            other => Err(format!("no brake from the next state: {other:?}")),
        }
    }

    /// Whether every joint can still stop inside its position limits from the state in
    /// `pos`, `vel`, `acc`:
    /// a cheap upper bound on the stopping distance first, and where that does not clear the
    /// limit, the time-optimal brake itself (ruckig, velocity interface, each joint on its
    /// own) and its position extrema.
    fn stoppable(&mut self) -> Result<(), String> {
        let (l, pos, vel, acc) = (&self.limits, &self.pos, &self.vel, &self.acc);
        let mut near = false;
        for j in 0..pos.len() {
            let (am, jm) = (l.max_acc[j], l.max_jerk[j]);
            for (dir, room) in [(1.0, l.max_pos[j] - pos[j]), (-1.0, pos[j] - l.min_pos[j])] {
                if stop_bound(vel[j] * dir, acc[j] * dir, am, jm) >= room - 1e-6 {
                    near = true;
                }
            }
        }
        if !near {
            return Ok(());
        }
        self.plan_stop()?;
        let (l, pos, vel, acc) = (&self.limits, &self.pos, &self.vel, &self.acc);
        for (j, pr) in self.probe.trajectory.profiles[0].iter().enumerate().take(pos.len()) {
            let (lo, hi) = travel(pos[j], &phases(pr));
            if lo < l.min_pos[j] - 1e-9 || hi > l.max_pos[j] + 1e-9 {
                return Err(format!(
                    "joint {j} ({}) at {:.6} rad, {:.4} rad/s, {:.3} rad/s^2 would stop at {:.6}..{:.6}, \
                     outside its position limits [{}, {}]; braking from the last state",
                    l.names[j], pos[j], vel[j], acc[j], lo, hi, l.min_pos[j], l.max_pos[j]));
            }
        }
        Ok(())
    }

    /// Advance one control period toward `goal`. Fallbacks when ruckig finds no plan (e.g.
    /// the goal is unreachable inside the position limits): come to rest at the clamped
    /// target, then brake, then keep following the last good plan, which respected the
    /// limits when it was made.
    pub fn step(&mut self, goal: Goal) -> Result<(), StreamError> {
        self.last_update_us = 0.0;
        let first = self.plan(goal);
        let mut ok = first.is_ok();
        if !ok {
            self.errors += 1;
            if let Goal::Track { .. } = goal {
                self.tvel.iter_mut().for_each(|v| *v = 0.0);
                ok = self.to_state("hold fallback", None).is_ok();
            }
            if !ok && !matches!(goal, Goal::Brake) {
                ok = self.brake().is_ok();
            }
        }
        let n = self.pos.len();
        if ok {
            self.along = 0.0;
            for j in 0..n {
                self.pos[j] = self.output.new_position[j];
                self.vel[j] = self.output.new_velocity[j];
                self.acc[j] = self.output.new_acceleration[j];
            }
        } else {
            // `output` still holds the last good plan, which was checked and left the state
            // it ends in able to stop inside the position limits. Its `time` is that of the
            // last sample taken from it; past its end ruckig extrapolates its final state
            // (continuous), where clamping the time froze the position while the velocity
            // was not zero.
            self.along += self.dt;
            let t = self.output.time + self.along;
            let mut section = None;
            self.output.trajectory.at_time(
                t,
                &mut Some(&mut self.output.new_position),
                &mut Some(&mut self.output.new_velocity),
                &mut Some(&mut self.output.new_acceleration),
                &mut Some(&mut self.output.new_jerk),
                &mut section,
            );
            for j in 0..n {
                self.pos[j] = self.output.new_position[j];
                self.vel[j] = self.output.new_velocity[j];
                self.acc[j] = self.output.new_acceleration[j];
            }
        }
        // Every plan accepted above stays inside the position limits until it ends, but the
        // fallbacks need not (the brake plans without them, the last good plan is followed
        // past its end), and neither has to leave a state from which the next tick can
        // still stop. Session 27's ALOHA bench: tracking a target by the right forearm_roll's
        // limit failed tick after tick while the joint sped up towards it, until braking
        // at the full 10 rad/s^2 could no longer stop it; the clamp then stopped it dead
        // (jerk 2e5 rad/s^3). So a next state from which some joint cannot stop inside its
        // limits is replaced by the brake from the last state, which could (by induction
        // from rest).
        let mut guard = Ok(());
        if let Err(why) = self.stoppable() {
            if self.brake().is_ok() {
                self.guard_brakes += 1;
                if first.is_ok() {
                    self.errors += 1;
                }
                self.along = 0.0;
                for j in 0..n {
                    self.pos[j] = self.output.new_position[j];
                    self.vel[j] = self.output.new_velocity[j];
                    self.acc[j] = self.output.new_acceleration[j];
                }
                guard = Err(StreamError::Ruckig { goal: "stop guard", message: why });
            }
        }
        self.keep_inside();
        for j in 0..n {
            self.input.current_position[j] = self.pos[j];
            self.input.current_velocity[j] = self.vel[j];
            self.input.current_acceleration[j] = self.acc[j];
        }
        first.and(guard)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::limits::tests::limits;
    use crate::limits::SetpointChecker;

    /// The stop guard's two measures of a brake, on 2000 random one-joint states: `travel`
    /// (positions integrated from the brake's phases) matches the brake ruckig actually
    /// follows, sampled every 0.1 ms, and the cheap bound in `stoppable` is never below it.
    #[test]
    fn stop_travel_matches_the_brake_and_the_bound_covers_it() {
        let mut rng = 0x2545_F491_4F6C_DD1Du64;
        let mut next = || {
            rng ^= rng << 13;
            rng ^= rng >> 7;
            rng ^= rng << 17;
            (rng >> 11) as f64 / (1u64 << 53) as f64
        };
        let mut l = limits(1);
        (l.min_pos[0], l.max_pos[0]) = (-100.0, 100.0);
        let (am, jm) = (l.max_acc[0], l.max_jerk[0]);
        for case in 0..2000 {
            let v = (2.0 * next() - 1.0) * l.max_vel[0];
            let a = (2.0 * next() - 1.0) * am;
            let p0 = 0.7;
            let mut s = Streamer::new(l.clone(), 0.002, &[p0]);
            s.set_state(&[p0], &[v], &[a]);
            s.plan_stop().unwrap();
            let (lo, hi) = travel(p0, &phases(&s.probe.trajectory.profiles[0][0]));
            // the brake itself, sampled
            let (mut slo, mut shi) = (p0, p0);
            let dur = s.probe.trajectory.get_duration();
            let z = || DataArrayOrVec::<f64, 0>::Heap(vec![0.0]);
            let (mut p, mut vv, mut aa, mut jj) = (z(), z(), z(), z());
            let mut section = None;
            let mut t = 0.0;
            while t <= dur + 1e-4 {
                s.probe.trajectory.at_time(t, &mut Some(&mut p), &mut Some(&mut vv),
                                           &mut Some(&mut aa), &mut Some(&mut jj), &mut section);
                (slo, shi) = (slo.min(p[0]), shi.max(p[0]));
                t += 1e-4;
            }
            assert!((lo - slo).abs() < 1e-6 && (hi - shi).abs() < 1e-6,
                    "case {case} v {v} a {a}: travel {lo}..{hi}, sampled {slo}..{shi}");
            for (dir, reach) in [(1.0, hi - p0), (-1.0, p0 - lo)] {
                let bound = stop_bound(v * dir, a * dir, am, jm);
                assert!(bound >= reach - 1e-9, "case {case} v {v} a {a}: bound {bound} < {reach}");
            }
        }
    }

    #[test]
    fn hold_reaches_target_within_limits() {
        let l = limits(2);
        let mut s = Streamer::new(l.clone(), 0.002, &[0.0, 0.0]);
        let mut c = SetpointChecker::new(l, 0.002);
        for _ in 0..2000 {
            s.step(Goal::Hold { pos: &[1.0, -1.0] }).unwrap();
            c.check(&s.pos);
        }
        assert!((s.pos[0] - 1.0).abs() < 1e-6 && (s.pos[1] + 1.0).abs() < 1e-6);
        assert_eq!(c.violations, 0, "{}", c.last_violation);
    }

    #[test]
    fn brake_stops_within_limits() {
        let l = limits(1);
        let mut s = Streamer::new(l.clone(), 0.002, &[0.0]);
        let mut c = SetpointChecker::new(l, 0.002);
        for _ in 0..300 {
            s.step(Goal::Track { pos: &[1.9], vel: &[1.5], arrive_in: 0.033 }).ok();
            c.check(&s.pos);
        }
        for _ in 0..1000 {
            s.step(Goal::Brake).unwrap();
            c.check(&s.pos);
        }
        assert!(s.is_at_rest(1e-6));
        assert_eq!(c.violations, 0, "{}", c.last_violation);
        assert!(s.pos[0] <= 2.0 + 1e-9);
    }

    /// A policy that keeps asking for a joint past its limit (ALOHA's right wrist_rotate,
    /// limits +-3.14158, session 25's eval), which was seen standing a rounding error
    /// outside it. From outside, every later plan with position limits failed and the
    /// fallback brake held the whole arm there, counted as a violation per tick.
    #[test]
    fn tracking_past_a_limit_stays_inside_and_can_leave_again() {
        for lim in [3.14158_f64, std::f64::consts::PI, 2.0, 1.2345678901] {
            let mut l = limits(1);
            l.min_pos = vec![-lim];
            l.max_pos = vec![lim];
            let mut s = Streamer::new(l.clone(), 0.002, &[0.0]);
            let mut c = SetpointChecker::new(l.clone(), 0.002);
            for _ in 0..3000 {
                s.step(Goal::Track { pos: &[-lim - 0.3], vel: &[-1.0], arrive_in: 0.033 }).ok();
                c.check(&s.pos);
                assert!(s.pos[0] >= -lim, "limit {lim}: emitted {:.12} past {:.12}", s.pos[0], -lim);
            }
            assert_eq!(c.violations, 0, "limit {lim}: {}", c.last_violation);
            // A rounding error outside the limit (as a plan's end could leave it) is clamped
            // back inside, and the arm follows the policy out again.
            s.input.current_position[0] = -lim - 2e-9;
            s.pos[0] = -lim - 2e-9;
            let errors = s.errors;
            for _ in 0..500 {
                s.step(Goal::Track { pos: &[0.0], vel: &[0.0], arrive_in: 0.033 }).ok();
                assert!(s.pos[0] >= -lim, "limit {lim}: emitted {:.12}", s.pos[0]);
            }
            assert!(s.pos[0] > -lim + 0.3, "limit {lim}: stuck at {}", s.pos[0]);
            assert!(s.errors - errors <= 1, "limit {lim}: {} fallback ticks", s.errors - errors);
        }
    }

    /// The safe stop of `./tether demo` (ALOHA, SIGTERM while the untrained policy drove the
    /// arms hard): the state of the 14 joints at the first braking tick, from the recording.
    /// A time-synchronised brake gave the right elbow (joint 9: v = -0.31, a = 9.4) a single
    /// jerk phase of -141 rad/s^3 (limit 100) for ~0.07 s: 34 violations in a row.
    #[test]
    fn safe_stop_from_demo_state_within_limits() {
        let p = [-0.11013092603368066, -0.18589781266356042, -0.21609939108664805, -0.02613815892415172, -0.1122410433991182, 0.004349564572882009, 0.036007166350533054, -0.1575793568069803, 0.02912579764494864, -0.043732727420418185, -0.0360327773684438, 0.012725591559867713, -0.06606856578787675, 0.03756715026488479];
        let v = [0.47400591970917955, -0.04003256579312862, 0.5475037382872823, 0.3063480457839247, -0.10531732030400186, -0.09766516022199036, 0.014126453482324997, 1.0216103359315494, -1.3338349438462471, -0.31275124922906017, 0.15122817574295763, -0.8450544521236526, -1.2111452738550217, -0.006885614130233282];
        let a = [10.0, 6.433560810275102, 7.800000000000007, -0.5896486291972335, 3.9999999999999982, 9.747704107717926, 0.3106295195167977, -1.9999999999999978, 4.482238126846859, 9.399999999999997, -2.619910096429497, -0.8000000000000018, 3.737187436172411, -0.1404292125771615];
        let mut l = limits(14);
        for j in 0..14 {
            let arm = j != 6 && j != 13;
            (l.min_pos[j], l.max_pos[j]) = if arm { (-1.7, 1.6) } else { (0.021, 0.057) };
            (l.max_vel[j], l.max_acc[j], l.max_jerk[j]) = if arm { (3.0, 10.0, 100.0) } else { (0.1, 1.0, 10.0) };
        }
        let mut s = Streamer::new(l.clone(), 0.002, &p);
        for j in 0..14 {
            (s.vel[j], s.acc[j]) = (v[j], a[j]);
            (s.input.current_velocity[j], s.input.current_acceleration[j]) = (v[j], a[j]);
        }
        let mut c = SetpointChecker::new(l, 0.002);
        // Seed the checker's history with the two setpoints before, as the arm emitted them.
        let back = |k: f64| -> Vec<f64> { (0..14).map(|j| p[j] - v[j] * k * 0.002 + 0.5 * a[j] * (k * 0.002).powi(2)).collect() };
        c.check(&back(2.0));
        c.check(&back(1.0));
        c.check(&p);
        for _ in 0..500 {
            s.step(Goal::Brake).unwrap();
            c.check(&s.pos);
        }
        assert!(s.is_at_rest(1e-6));
        assert_eq!(c.violations, 0, "{}", c.last_violation);
    }
}
