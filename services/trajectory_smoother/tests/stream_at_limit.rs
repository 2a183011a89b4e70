//! A tracked reference that runs onto a position limit and stays there (ALOHA's fingers when
//! the policy opens them wide) must be followed without fallbacks. With the target on the
//! limit itself, ruckig's plans ended a rounding error past it or found no profile, and every
//! such tick fell back to hold or brake: hundreds of ticks per episode in session 31's
//! `checkpoints/aloha` evaluations.

use tether_smoother::limits::{Limits, SetpointChecker};
use tether_smoother::stream::{Goal, Streamer};

/// One gripper of ALOHA's: 0.021..0.057 m, 0.1 m/s, 1 m/s^2, 10 m/s^3.
fn finger() -> Limits {
    Limits {
        names: vec!["gripper".into()],
        min_pos: vec![0.021],
        max_pos: vec![0.057],
        max_vel: vec![0.1],
        max_acc: vec![1.0],
        max_jerk: vec![10.0],
    }
}

const DT: f64 = 0.002;

/// Open from `start` at `speed` m/s towards the open limit, then hold the reference there:
/// (fallback ticks, limit violations, final position).
fn open_onto_the_limit(start: f64, speed: f64) -> (u64, u64, f64) {
    let l = finger();
    let mut s = Streamer::new(l.clone(), DT, &[start]);
    let mut c = SetpointChecker::new(l.clone(), DT);
    let arrive_in = 3.0 / 50.0;
    for k in 0..1500 {
        // The reference `arrive_in` ahead, as the scheduler samples it.
        let t = k as f64 * DT + arrive_in;
        let p = (start + speed * t).min(l.max_pos[0]);
        let v = if p < l.max_pos[0] { speed } else { 0.0 };
        let _ = s.step(Goal::Track { pos: &[p], vel: &[v], arrive_in });
        c.check(&s.pos);
    }
    (s.errors, c.violations, s.pos[0])
}

#[test]
fn a_reference_on_the_limit_is_tracked_without_fallbacks() {
    for (start, speed) in [(0.030, 0.02), (0.050, 0.05), (0.0569, 0.001), (0.045, 0.09)] {
        let (errors, violations, end) = open_onto_the_limit(start, speed);
        assert_eq!(violations, 0, "from {start} at {speed} m/s");
        assert_eq!(errors, 0, "from {start} at {speed} m/s: {errors} fallback ticks");
        assert!((0.057 - end).abs() < 1e-5 && end <= 0.057, "from {start}: ended at {end}");
    }
}
