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

/// Fraction of the velocity limit a tracked target may ask for, so that the plan keeps
/// headroom to correct position error without touching the limit.
const TARGET_VEL_FRACTION: f64 = 0.9;

pub struct Streamer {
    otg: Ruckig<0, ThrowErrorHandler>,
    input: InputParameter<0>,
    output: OutputParameter<0>,
    limits: Limits,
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
    pub last_update_us: f64,
}

impl Streamer {
    pub fn new(limits: Limits, dt: f64, q0: &[f64]) -> Self {
        let n = limits.dof();
        let mut input = InputParameter::new(Some(n));
        let mut pos = q0.to_vec();
        limits.clamp_position(&mut pos);
        for j in 0..n {
            input.max_velocity[j] = limits.max_vel[j];
            input.max_acceleration[j] = limits.max_acc[j];
            input.max_jerk[j] = limits.max_jerk[j];
            input.current_position[j] = pos[j];
        }
        Streamer {
            otg: Ruckig::new(Some(n), dt),
            input,
            output: OutputParameter::new(Some(n)),
            tpos: vec![0.0; n],
            tvel: vec![0.0; n],
            along: 0.0,
            dt,
            pos,
            vel: vec![0.0; n],
            acc: vec![0.0; n],
            limits,
            errors: 0,
            last_update_us: 0.0,
        }
    }

    pub fn is_at_rest(&self, tol: f64) -> bool {
        self.vel.iter().all(|v| v.abs() < tol) && self.acc.iter().all(|a| a.abs() < tol * 10.0)
    }

    /// Clamp a tracked target into the position limits, and its velocity to a fraction of
    /// the limit and to what can still stop before the position limit it points at.
    fn safe_target(&mut self, pos: &[f64], vel: &[f64]) {
        let l = &self.limits;
        for j in 0..pos.len() {
            let p = pos[j].clamp(l.min_pos[j], l.max_pos[j]);
            let mut v = vel[j].clamp(-TARGET_VEL_FRACTION * l.max_vel[j], TARGET_VEL_FRACTION * l.max_vel[j]);
            let room = if v > 0.0 { l.max_pos[j] - p } else { p - l.min_pos[j] };
            // v^2 / (2a) + v a / (2 j) <= room / 2, solved loosely by taking the smaller bound.
            let by_acc = (l.max_acc[j] * room.max(0.0)).sqrt();
            let by_jerk = l.max_jerk[j] * room.max(0.0) / l.max_acc[j];
            let cap = by_acc.min(by_jerk);
            v = v.clamp(-cap, cap);
            self.tpos[j] = p;
            self.tvel[j] = v;
        }
    }

    fn run(&mut self, what: &'static str) -> Result<(), StreamError> {
        let t0 = Instant::now();
        let r = self.otg.update(&self.input, &mut self.output);
        self.last_update_us += t0.elapsed().as_secs_f64() * 1e6;
        match r {
            Ok(RuckigResult::Working) | Ok(RuckigResult::Finished) => Ok(()),
            Ok(other) => Err(StreamError::Ruckig { goal: what, message: format!("{other:?}") }),
            Err(e) => Err(StreamError::Ruckig { goal: what, message: e.to_string() }),
        }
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
            self.along += self.dt;
            let t = (self.output.time + self.along).min(self.output.trajectory.get_duration());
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
        for j in 0..n {
            self.input.current_position[j] = self.pos[j];
            self.input.current_velocity[j] = self.vel[j];
            self.input.current_acceleration[j] = self.acc[j];
        }
        first
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::limits::tests::limits;
    use crate::limits::SetpointChecker;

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
}
