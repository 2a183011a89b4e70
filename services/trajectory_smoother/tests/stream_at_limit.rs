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
    // 96 without the cap behind the target (session 32), 7 with it applied only from the
    // wrong side of the target: the ticks just past the peak, where the finger, 3e-6 m above
    // a target asked to be passed at 2 mm/s going down, had first to turn round in the 1e-6 m
    // left under the limit. Capped on both sides (session 35): none.
    assert_eq!(s.errors, 0, "{} fallback ticks", s.errors);
}

/// Session 34's remaining fallbacks, from two 16-episode ALOHA demos' smoother logs: 346 of
/// the 369 logged fallback ticks (`no profile within position limits`, or ruckig's own
/// `trajectory ... exceeds position limits`) were a finger on the *right*
/// side of a target next to a limit (just above a target under the open limit, with a target
/// velocity pointing down, or the mirror case at the closed limit), but not yet moving that
/// way. It must turn round first, and the room for the run-up is the few micrometres between
/// the target and the limit. Each case is (position, velocity, acceleration, target position,
/// target velocity), copied from that log.
#[test]
fn a_target_passed_from_its_right_side_next_to_a_limit_is_capped_by_the_room_behind_it() {
    let cases = [
        (0.0568986280278535, 0.0000275446130739, -0.0034606299829322, 0.0568969286975836, -0.0072271563664944),
        (0.0569877066001248, 0.0000069025183124, -0.0020135897250006, 0.0569852920332558, -0.0022124186622421),
        (0.0569979419411105, 0.0000070517217326, 0.0, 0.0569972768425270, -0.0020130533046799),
        (0.0210010395096952, -0.0000004249810403, 0.0, 0.0210015621102354, 0.0004073262877439),
        (0.0569989994934599, 0.0000000673506877, 0.0, 0.0569989969176469, -0.0008420999851826),
        (0.0569923086613324, 0.0000105261451144, 0.0, 0.0569923046158853, -0.0008862578464523),
        (0.0210012721437460, -0.0000010156306488, 0.0, 0.0210026662708924, 0.0007614608640850),
        // ruckig's "trajectory of DoF 6 exceeds position limits"
        (0.0210345373745287, -0.0000325112697938, -0.0125824365824545, 0.0210425059200228, 0.0026841178588248),
        (0.0569973652417305, 0.0000088534282444, 0.0, 0.0569873571309726, -0.0011801525766388),
        (0.0569973553558045, 0.0000218524364150, 0.0, 0.0569839377655520, -0.0013895622109365),
    ];
    let l = finger();
    for (q, v, a, p, pv) in cases {
        let mut s = Streamer::new(l.clone(), DT, &[q]);
        s.set_state(&[q], &[v], &[a]);
        let r = s.step(Goal::Track { pos: &[p], vel: &[pv], arrive_in: 3.0 / 50.0 });
        assert!(r.is_ok() && s.errors == 0, "finger at {q} ({v} m/s), target {p} at {pv}: {r:?}");
    }
}

/// The same for an arm joint, from that log: the right forearm_roll 0.14 rad under its +pi
/// limit, still rising at 0.75 rad/s and braking hard, asked to pass a target 0.04 rad below
/// it at 1.64 rad/s going down: no plan. It must turn round on the way to the limit, and the
/// 0.18 rad between the target and the limit are its run-up; the cap allows 1.35 rad/s.
#[test]
fn an_arm_joint_turning_round_under_its_limit_is_capped_by_the_room_behind_the_target() {
    let l = Limits {
        names: vec!["forearm_roll".into()],
        min_pos: vec![-3.14158],
        max_pos: vec![3.14158],
        max_vel: vec![3.0],
        max_acc: vec![10.0],
        max_jerk: vec![100.0],
    };
    let (q, v, a) = (3.0020157811901651, 0.7502626165219767, -9.6000000000000014);
    let mut s = Streamer::new(l.clone(), DT, &[q]);
    let mut c = SetpointChecker::new(l.clone(), DT);
    s.set_state(&[q], &[v], &[a]);
    let r = s.step(Goal::Track { pos: &[2.9590251742741014], vel: &[-1.6370434502424041], arrive_in: 3.0 / 50.0 });
    assert!(r.is_ok() && s.errors == 0, "{r:?}");
    c.check(&s.pos);
    assert_eq!(c.violations, 0);
}
