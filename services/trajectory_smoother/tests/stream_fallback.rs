//! The streamer must keep every emitted setpoint inside the position, velocity, acceleration
//! and jerk limits even when the tracked goal is infeasible inside the position limits and
//! the fallbacks (hold / brake / last good plan) take over. Reproduces the `./tether demo`
//! failure (untrained policy, waypoints at the joint limits): ruckig "no profile within
//! position limits found in step 1, dof: 13" followed by jerk violations of ~4x the limit.

use tether_smoother::limits::{Limits, SetpointChecker};
use tether_smoother::stream::{Goal, Streamer};

/// xorshift64*: deterministic, no dependency.
struct Rng(u64);
impl Rng {
    fn next(&mut self) -> f64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        (self.0.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 11) as f64 / (1u64 << 53) as f64
    }
    fn below(&mut self, n: u64) -> u64 {
        (self.next() * n as f64) as u64 % n
    }
}

/// ALOHA-like: two arms of (3 rad/s, 10 rad/s^2, 100 rad/s^3) joints with a gripper
/// (0.1 m/s, 1 m/s^2, 10 m/s^3, 0.021..0.057 m) each; 14 DoF like the demo.
fn aloha_limits() -> Limits {
    let arm_pos = [(-3.14, 3.14), (-1.85, 1.26), (-1.76, 1.61), (-3.14, 3.14), (-1.87, 2.23), (-3.14, 3.14)];
    let mut l = Limits { names: vec![], min_pos: vec![], max_pos: vec![], max_vel: vec![], max_acc: vec![], max_jerk: vec![] };
    for side in ["left", "right"] {
        for (i, (lo, hi)) in arm_pos.iter().enumerate() {
            l.names.push(format!("{side}/{i}"));
            l.min_pos.push(*lo);
            l.max_pos.push(*hi);
            l.max_vel.push(3.0);
            l.max_acc.push(10.0);
            l.max_jerk.push(100.0);
        }
        l.names.push(format!("{side}/gripper"));
        l.min_pos.push(0.021);
        l.max_pos.push(0.057);
        l.max_vel.push(0.1);
        l.max_acc.push(1.0);
        l.max_jerk.push(10.0);
    }
    l
}

const DT: f64 = 0.002;

/// Random-ish goals like an untrained policy: targets at / near / beyond-clamped the limits
/// with velocities pointing at the limit, switching abruptly every few ticks between the two
/// limits, with occasional Hold and Brake goals.
fn run_seed(seed: u64, ticks: usize) -> (u64, String, u64, f64) {
    let l = aloha_limits();
    let n = l.dof();
    let mut rng = Rng(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1);
    let q0: Vec<f64> = (0..n).map(|j| l.min_pos[j] + rng.next() * (l.max_pos[j] - l.min_pos[j])).collect();
    let mut s = Streamer::new(l.clone(), DT, &q0);
    let mut c = SetpointChecker::new(l.clone(), DT);
    c.check(&s.pos);
    let mut pos = q0.clone();
    let mut vel = vec![0.0; n];
    let mut kind = 0u64;
    let mut next_switch = 0usize;
    let mut max_excess = 0.0f64;
    for k in 0..ticks {
        if k >= next_switch {
            let span_ticks = if rng.next() < 0.5 { 5 } else { 60 };
            next_switch = k + 1 + rng.below(span_ticks) as usize;
            kind = match rng.below(20) { 0 => 1, 1 => 2, _ => 0 };
            for j in 0..n {
                let span = l.max_pos[j] - l.min_pos[j];
                let r = rng.next();
                let (p, dir) = if r < 0.4 {
                    (l.max_pos[j] - rng.next() * 0.02 * span, 1.0)
                } else if r < 0.8 {
                    (l.min_pos[j] + rng.next() * 0.02 * span, -1.0)
                } else {
                    (l.min_pos[j] + rng.next() * span, if rng.next() < 0.5 { 1.0 } else { -1.0 })
                };
                pos[j] = p;
                vel[j] = dir * rng.next() * l.max_vel[j] * 1.2;
            }
        }
        let goal = match kind {
            1 => Goal::Hold { pos: &pos },
            2 => Goal::Brake,
            _ => Goal::Track { pos: &pos, vel: &vel, arrive_in: 3.0 / 50.0 },
        };
        let _ = s.step(goal);
        if c.check(&s.pos) > 0 {
            // Log the first few for diagnosis.
            if c.violations <= 3 {
                eprintln!("seed {seed} tick {k}: {}", c.last_violation);
            }
        }
        for j in 0..n {
            max_excess = max_excess.max(l.min_pos[j] - s.pos[j]).max(s.pos[j] - l.max_pos[j]);
        }
    }
    // Safe stop (SIGTERM): brake to rest from wherever the random goals left the arm.
    for k in 0..1500 {
        let _ = s.step(Goal::Brake);
        if c.check(&s.pos) > 0 && c.violations <= 3 {
            eprintln!("seed {seed} stop tick {k}: {}", c.last_violation);
        }
        for j in 0..n {
            max_excess = max_excess.max(l.min_pos[j] - s.pos[j]).max(s.pos[j] - l.max_pos[j]);
        }
    }
    assert!(s.is_at_rest(1e-6), "seed {seed}: not at rest after the stop: {:?}", s.vel);
    (c.violations, c.last_violation.clone(), s.errors, max_excess)
}

#[test]
fn fallbacks_keep_every_setpoint_within_limits() {
    let mut total = 0;
    let mut errors = 0;
    let mut worst = 0.0f64;
    let mut first = String::new();
    for seed in 1..=40 {
        let (v, last, e, excess) = run_seed(seed, 5000);
        if v > 0 && first.is_empty() {
            first = format!("seed {seed}: {v} violations, last: {last}");
        }
        total += v;
        errors += e;
        worst = worst.max(excess);
    }
    eprintln!("fallback ticks: {errors}, violations: {total}, worst position excess {worst:e}");
    assert!(errors > 0, "the scenario must exercise the fallbacks");
    assert_eq!(total, 0, "{first}");
    assert!(worst <= 1e-9, "position limit exceeded by {worst}");
}


/// Session 27's closed-loop bench (ALOHA, `rtc_identity`, 0 ms, seed 1006), replayed from the
/// smoother's log (`fixtures/aloha_forearm_roll_limit.json`): the 14 joints' state on a tick
/// whose tracking plan failed, and the targets tracked after it. The right forearm_roll (joint
/// 10) is at 2.11 rad moving at 2.63 rad/s towards targets near its 3.14158 limit. Tracking
/// failed on most ticks ("no profile within position limits", dof 10) while the fallbacks let
/// it speed up to 3 rad/s, 0.6 rad from the limit: too fast to stop there at 10 rad/s^2. The
/// clamp into the limits then stopped it dead: 8 jerk violations here (10 in the bench, up
/// to 2.3e5 rad/s^3 against a limit of 100). The stop guard (session 27) made it brake in
/// time; since session 32 the target velocity is also capped by the room behind the target
/// (`safe_target`), and the replay tracks without a single fallback: the failing plans were
/// targets by the limit whose velocity pointed back from it.
#[test]
fn tracking_towards_a_limit_too_fast_to_stop_brakes_in_time() {
    let f: serde_json::Value = serde_json::from_str(include_str!("fixtures/aloha_forearm_roll_limit.json")).unwrap();
    let vec = |v: &serde_json::Value| -> Vec<f64> { v.as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect() };
    let (p, v, a) = (vec(&f["position"]), vec(&f["velocity"]), vec(&f["acceleration"]));
    let n = p.len();
    let l = Limits {
        names: (0..n).map(|j| format!("joint{j}")).collect(),
        min_pos: vec(&f["min_position"]),
        max_pos: vec(&f["max_position"]),
        max_vel: vec(&f["max_velocity"]),
        max_acc: vec(&f["max_acceleration"]),
        max_jerk: vec(&f["max_jerk"]),
    };
    let targets: Vec<(Vec<f64>, Vec<f64>)> = f["targets"].as_array().unwrap().iter()
        .map(|t| (vec(&t["position"]), vec(&t["velocity"]))).collect();
    let times = vec(&f["log_times_s"]);
    let arrive_in = f["arrive_in"].as_f64().unwrap();
    let mut s = Streamer::new(l.clone(), DT, &p);
    s.set_state(&p, &v, &a);
    let mut c = SetpointChecker::new(l.clone(), DT);
    // the checker's history: the two setpoints before, as the arm emitted them
    let back = |k: f64| -> Vec<f64> { (0..n).map(|j| p[j] - v[j] * k * DT + 0.5 * a[j] * (k * DT).powi(2)).collect() };
    c.check(&back(2.0));
    c.check(&back(1.0));
    c.check(&p);
    let (mut worst, mut peak) = (0.0f64, f64::NEG_INFINITY);
    let mut logged = 0;
    for k in 0..400 {
        // the target logged last by this tick's time, kept for 5 logs (every 5th is stored)
        while logged + 1 < times.len() && times[logged + 1] <= k as f64 * DT + 1e-4 {
            logged += 1;
        }
        let (tp, tv) = &targets[logged / 5];
        let _ = s.step(Goal::Track { pos: tp, vel: tv, arrive_in });
        c.check(&s.pos);
        peak = peak.max(s.pos[10]);
        for j in 0..n {
            worst = worst.max(l.min_pos[j] - s.pos[j]).max(s.pos[j] - l.max_pos[j]);
        }
    }
    assert_eq!(c.violations, 0, "{} ({} fallback ticks)", c.last_violation, s.errors);
    assert!(worst <= 1e-9, "position limit exceeded by {worst}");
    assert_eq!(s.errors, 0, "fallback ticks ({} by the stop guard)", s.guard_brakes);
    // the forearm_roll turned back short of its limit, towards the target
    assert!(peak < l.max_pos[10] - 1e-3, "forearm_roll peaked at {peak}");
    let last = &targets[targets.len() - 1].0;
    assert!((s.pos[10] - last[10]).abs() < 0.1, "forearm_roll at {} (target {})", s.pos[10], last[10]);
}
