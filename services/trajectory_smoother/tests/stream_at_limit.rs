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

/// Session 31's remaining fallbacks, from an ALOHA eval log (`ruckig (track): no profile
/// within position limits found in step 1`, right gripper): the finger 2e-5 m below its
/// target, which sits 1e-6 m under the open limit, but with a target velocity pointing back
/// down. Passing the target downwards means first going above it, and there is no room up
/// there for that speed.
#[test]
fn a_target_velocity_back_from_the_limit_is_capped_by_the_room_behind_it() {
    let l = finger();
    let mut s = Streamer::new(l.clone(), DT, &[0.0569805]);
    s.set_state(&[0.0569805], &[2.3e-5], &[0.0]);
    let r = s.step(Goal::Track { pos: &[0.056999], vel: &[-0.0003], arrive_in: 3.0 / 50.0 });
    assert!(r.is_ok(), "{r:?}");
    assert_eq!(s.errors, 0);
}

/// A reference that opens the finger past the limit and smoothly turns back (a policy that
/// asks for more than wide open, then closes): after the peak the target is clamped under the
/// limit while its velocity already points down, and the finger is still below the target.
#[test]
fn a_reference_that_turns_back_at_the_limit_is_tracked_without_fallbacks() {
    let l = finger();
    let mut s = Streamer::new(l.clone(), DT, &[0.052]);
    let mut c = SetpointChecker::new(l.clone(), DT);
    let arrive_in = 3.0 / 50.0;
    for k in 0..1500 {
        let t = k as f64 * DT + arrive_in;
        // a parabola with its peak 0.2 mm past the limit at t = 1 s, 4.8 mm under it at 0 and 2 s
        let (p, v) = (0.0572 - 0.005 * (t - 1.0).powi(2), -0.01 * (t - 1.0));
        let _ = s.step(Goal::Track { pos: &[p], vel: &[v], arrive_in });
        c.check(&s.pos);
    }
    assert_eq!(c.violations, 0);
    // 96 without the cap behind the target. The few left are the ticks just past the peak,
    // where the finger, 3e-6 m above a target asked to be passed at 2 mm/s in no less than
    // the lookahead (60 ms), would have to rise first to take that long, and the limit is
    // 1e-6 m away; the fallback holds at the target for those ticks.
    assert!(s.errors <= 10, "{} fallback ticks", s.errors);
}
