//! Properties of the control core: whatever chunks arrive (random waypoints, abrupt switches,
//! stale, pending, none at all), the emitted setpoints never exceed the joint limits, and the
//! watchdog brings the arm to rest and holds.

use clap::Parser;
use tether_schemas::{tensor::f64_tensor, v1};
use tether_smoother::chunk::Offer;
use tether_smoother::config::Cli;
use tether_smoother::core::Core;
use tether_smoother::limits::Limits;
use tether_smoother::v1::SmootherState;

/// Tiny deterministic generator (no dependency needed for a test).
struct Lcg(u64);
impl Lcg {
    fn next(&mut self) -> f64 {
        self.0 = self.0.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        (self.0 >> 11) as f64 / (1u64 << 53) as f64
    }
    fn range(&mut self, a: f64, b: f64) -> f64 {
        a + (b - a) * self.next()
    }
}

fn limits() -> Limits {
    Limits {
        names: vec!["a".into(), "b".into(), "grip".into()],
        min_pos: vec![-1.0, -3.0, 0.0],
        max_pos: vec![1.0, 3.0, 0.04],
        max_vel: vec![2.0, 3.0, 0.2],
        max_acc: vec![10.0, 20.0, 2.0],
        max_jerk: vec![200.0, 400.0, 40.0],
    }
}

fn msg(step: u64, rows: &[Vec<f64>]) -> v1::ActionChunk {
    let flat: Vec<f64> = rows.iter().flatten().copied().collect();
    v1::ActionChunk {
        step,
        dt: 1.0 / 30.0,
        waypoints: Some(f64_tensor(&[rows.len() as u32, rows[0].len() as u32], &flat)),
        ..Default::default()
    }
}

fn core(args: &[&str]) -> Core {
    let mut a = vec!["tether-smoother"];
    a.extend_from_slice(args);
    let cfg = Cli::parse_from(a).smoother;
    Core::new(cfg, limits(), 30.0, &[0.0, 0.0, 0.02])
}

#[test]
fn random_chunks_and_abrupt_switches_stay_within_limits() {
    for seed in 1..=6u64 {
        let mut rng = Lcg(seed);
        let mut c = core(&["--source", "scripted", "--execution-horizon", "5", "--d-init", "1"]);
        let l = limits();
        let mut switched = 0;
        for tick in 0..6000u64 {
            // Every ~0.1-0.5 s a chunk of random waypoints (jumps anywhere inside the position
            // limits, so the target leaps at every switch), sometimes stale, sometimes late.
            if tick % (50 + (seed * 37) % 200) == 0 {
                let t = c.policy_step();
                let k = t.saturating_sub((rng.next() * 12.0) as u64);
                let rows: Vec<Vec<f64>> = (0..20)
                    .map(|_| (0..3).map(|j| rng.range(l.min_pos[j], l.max_pos[j])).collect())
                    .collect();
                if let Ok(Offer::Switched { .. }) = c.offer(&msg(k, &rows), None) {
                    switched += 1;
                }
            }
            c.tick(false);
        }
        assert!(switched > 5, "seed {seed}: only {switched} switches");
        assert_eq!(c.checker.violations, 0, "seed {seed}: {}", c.checker.last_violation);
        // Waypoints that leap across the whole range at 30 Hz are far beyond the limits, so
        // the streamer often falls back (hold/brake/previous plan); it must stay safe anyway.
    }
}

#[test]
fn smooth_chunks_are_tracked() {
    let mut c = core(&["--source", "scripted", "--execution-horizon", "5", "--d-init", "1"]);
    let f = |s: u64| 0.5 * (s as f64 / 30.0 * 2.0).sin();
    let mut max_err: f64 = 0.0;
    for tick in 0..3000u64 {
        if tick % 100 == 0 {
            let t = c.policy_step();
            let rows: Vec<Vec<f64>> = (0..30).map(|i| vec![f(t + i), 0.0, 0.02]).collect();
            c.offer(&msg(t, &rows), None).unwrap();
        }
        c.tick(false);
        if tick > 500 {
            let tau = (tick as f64) * 30.0 / 500.0;
            max_err = max_err.max((c.stream.pos[0] - 0.5 * (tau / 30.0 * 2.0).sin()).abs());
        }
    }
    assert_eq!(c.state(), SmootherState::Running);
    assert_eq!(c.stream.errors, 0, "{}", c.last_error);
    assert!(max_err < 0.02, "tracking error {max_err}");
    assert_eq!(c.checker.violations, 0, "{}", c.checker.last_violation);
}

#[test]
fn watchdog_decelerates_within_limits_and_holds_then_resumes() {
    let mut c = core(&["--source", "scripted", "--execution-horizon", "5", "--d-init", "1"]);
    // A fast ramp toward +0.9 that ends abruptly (the source died mid-motion).
    let rows: Vec<Vec<f64>> = (0..20).map(|i| vec![-0.9 + 0.06 * i as f64, 0.0, 0.02]).collect();
    c.offer(&msg(0, &rows), None).unwrap();
    let mut peak_v: f64 = 0.0;
    for _ in 0..1500 {
        c.tick(false);
        peak_v = peak_v.max(c.stream.vel[0].abs());
    }
    assert!(peak_v > 1.0, "the arm was moving ({peak_v})");
    assert_eq!(c.state(), SmootherState::Holding);
    assert!(c.stream.is_at_rest(1e-6), "velocity -> 0: {:?}", c.stream.vel);
    assert!((c.stream.pos[0] - rows[19][0]).abs() < 1e-6, "holds at the last waypoint");
    assert_eq!(c.watchdog.holds, 1);
    let t = c.policy_step();
    let rows2: Vec<Vec<f64>> = (0..20).map(|_| vec![0.0, 1.0, 0.01]).collect();
    assert!(matches!(c.offer(&msg(t, &rows2), None), Ok(Offer::Switched { index: 0 })));
    c.tick(false);
    assert_eq!(c.state(), SmootherState::Running, "resumes when chunks return");
    for _ in 0..2000 {
        c.tick(false);
    }
    assert_eq!(c.checker.violations, 0, "{}", c.checker.last_violation);
}

#[test]
fn safe_stop_brakes_within_limits() {
    let mut c = core(&["--source", "scripted"]);
    let rows: Vec<Vec<f64>> = (0..60).map(|i| vec![0.9 * (i as f64 / 60.0), -2.0, 0.0]).collect();
    c.offer(&msg(0, &rows), None).unwrap();
    for _ in 0..300 {
        c.tick(false);
    }
    c.begin_stop();
    for _ in 0..2000 {
        c.tick(false);
        if c.is_stopped() {
            break;
        }
    }
    assert!(c.is_stopped());
    assert_eq!(c.state(), SmootherState::Stopped);
    assert_eq!(c.checker.violations, 0, "{}", c.checker.last_violation);
}

#[test]
fn bad_chunks_rejected_and_never_executed() {
    let mut c = core(&["--source", "scripted"]);
    let mut rows: Vec<Vec<f64>> = vec![vec![0.5, 0.0, 0.02]; 20];
    rows[4][2] = f64::NAN;
    assert!(c.offer(&msg(0, &rows), None).is_err());
    rows[4][2] = 0.05; // above the gripper's 0.04
    let e = c.offer(&msg(0, &rows), None).unwrap_err().to_string();
    assert!(e.contains("waypoints[4, 2] (grip)"), "{e}");
    assert!(c.offer(&msg(0, &vec![vec![0.0; 2]; 20]), None).is_err(), "wrong dims");
    for _ in 0..200 {
        c.tick(false);
    }
    assert_eq!(c.rejected, 3);
    assert!(c.store.current().is_none());
    assert_eq!(c.stream.pos, vec![0.0, 0.0, 0.02], "still holding the start position");
}

#[test]
fn infeasible_horizon_rejected_on_first_chunk() {
    let mut c = core(&["--execution-horizon", "10", "--d-init", "3"]);
    let e = c.offer(&msg(0, &vec![vec![0.0, 0.0, 0.02]; 12]), None).unwrap_err().to_string();
    assert!(e.contains("s <= H - d"), "{e}");
    assert!(c.offer(&msg(0, &vec![vec![0.0, 0.0, 0.02]; 13]), None).is_ok());
}

#[test]
fn policy_schedule_switches_by_elapsed_steps_and_drops_stale() {
    let mut c = core(&["--execution-horizon", "5", "--d-init", "2", "--method", "rtc_identity"]);
    let req = c.tick(true).expect("bootstrap request at step 0");
    assert_eq!(req.step, 0);
    for _ in 0..(500 / 30 * 3) {
        assert!(c.tick(true).is_none(), "one request in flight");
    }
    let t = c.policy_step();
    let rows = vec![vec![0.1, 0.0, 0.02]; 20];
    assert_eq!(c.offer(&msg(req.step, &rows), Some(req.step)).unwrap(), Offer::Switched { index: t });
    assert_eq!(c.sched.delay.last, Some(t as u32));
    // Run until the next request, answer it 16 steps late: stale with H - s = 15.
    let mut next = None;
    while next.is_none() {
        next = c.tick(true);
    }
    let r = next.unwrap_or_else(|| unreachable!());
    assert!(r.prefix_rows > 0 && r.prefix_start_step == r.step);
    while c.policy_step() < r.step + 16 {
        c.tick(true);
    }
    assert!(matches!(c.offer(&msg(r.step, &rows), Some(r.step)), Ok(Offer::Stale { .. })));
    assert_eq!(c.store.stale, 1);
}

#[test]
fn reanchor_after_a_reset_continues_from_the_measured_state() {
    let mut c = core(&["--execution-horizon", "5", "--d-init", "2", "--method", "rtc_identity"]);
    let first = c.tick(true).expect("bootstrap request");
    assert_eq!(first.episode, 0, "the first episode");
    // Run a chunk towards (0.8, 2.0, 0.04) until the arm is well on its way and a second
    // request is in flight.
    let far = vec![vec![0.8, 2.0, 0.04]; 40];
    c.tick(true);
    assert!(matches!(c.offer(&msg(first.step, &far), Some(first.step)), Ok(Offer::Switched { .. })));
    let mut pending = None;
    for _ in 0..400 {
        if let Some(r) = c.tick(true) {
            pending = Some(r);
        }
    }
    let pending = pending.expect("a request in flight before the reset");
    assert!(c.stream.pos[1] > 1.0, "moved towards the chunk: {:?}", c.stream.pos);

    // The gateway teleported the arm home: re-anchor there.
    let home = [-0.5, -1.0, 0.01];
    c.reanchor(&home).expect("valid state");
    assert_eq!(c.stream.pos, home.to_vec(), "setpoints continue from the measured state");
    assert_eq!(c.state(), SmootherState::Holding, "no chunk after a reset");
    // The answer to the request sent before the reset is dropped, not executed.
    let old = c.offer(&msg(pending.step, &far), Some(pending.step)).unwrap();
    assert!(matches!(old, Offer::Superseded { .. }), "{old:?}");
    assert!(c.store.current().is_none());
    // The next request goes out at once, with nothing of the old chunk as its prefix.
    let r = c.tick(true).expect("a fresh request right after the re-anchor");
    assert_eq!(r.prefix_rows, 0, "remainder of the old episode's chunk sent");
    assert!(r.step > pending.step && r.episode == 1, "the step goes on, the episode is the next: {r:?}");
    for _ in 0..200 {
        c.tick(true);
        for j in 0..3 {
            assert!((c.stream.pos[j] - home[j]).abs() < 1e-9, "drifted from home: {:?}", c.stream.pos);
        }
    }
    assert_eq!(c.checker.violations, 0, "the reset's jump counted as a setpoint violation");
    assert_eq!(c.reanchors, 1);
    // A new chunk from home is followed.
    let near = vec![vec![-0.4, -1.0, 0.01]; 40];
    assert!(matches!(c.offer(&msg(r.step, &near), Some(r.step)), Ok(Offer::Switched { .. })));
    for _ in 0..300 {
        c.tick(true);
    }
    assert!((c.stream.pos[0] + 0.4).abs() < 1e-3, "{:?}", c.stream.pos);
    assert_eq!(c.checker.violations, 0);
}

#[test]
fn reanchor_refuses_a_state_of_the_wrong_shape_or_outside_the_limits() {
    let mut c = core(&["--execution-horizon", "5", "--d-init", "2"]);
    let before = c.stream.pos.clone();
    assert!(c.reanchor(&[0.0, 0.0]).unwrap_err().contains("2 positions"));
    assert!(c.reanchor(&[0.0, f64::NAN, 0.0]).is_err());
    let mut out = before.clone();
    out[1] = c.limits.max_pos[1] + 0.1;
    assert!(c.reanchor(&out).unwrap_err().contains("outside its limits"));
    assert_eq!(c.stream.pos, before);
    assert_eq!(c.reanchors, 0);
}
