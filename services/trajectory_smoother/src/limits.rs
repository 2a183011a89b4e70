//! Joint limits from the EmbodimentDescription, chunk validation (a bad chunk is rejected
//! with an error naming what and where, never executed) and the independent setpoint check
//! that counts limit violations by finite differences of what was actually emitted.

use crate::chunk::Chunk;
use tether_schemas::{tensor, v1};
use thiserror::Error;

/// Canonical action width (MODEL.md).
pub const CANONICAL_DIM: u32 = 80;

#[derive(Debug, Error, PartialEq)]
pub enum LimitError {
    #[error("description: {0}")]
    Description(String),
    #[error("chunk (step {step}): {what}")]
    Chunk { step: u64, what: String },
}

/// Per-joint limits in description order.
#[derive(Debug, Clone, PartialEq)]
pub struct Limits {
    pub names: Vec<String>,
    pub min_pos: Vec<f64>,
    pub max_pos: Vec<f64>,
    pub max_vel: Vec<f64>,
    pub max_acc: Vec<f64>,
    pub max_jerk: Vec<f64>,
}

impl Limits {
    pub fn from_description(d: &v1::EmbodimentDescription) -> Result<Self, LimitError> {
        if d.joints.is_empty() {
            return Err(LimitError::Description("no joints".into()));
        }
        let mut l = Limits {
            names: vec![], min_pos: vec![], max_pos: vec![], max_vel: vec![], max_acc: vec![], max_jerk: vec![],
        };
        for (i, j) in d.joints.iter().enumerate() {
            let pos_ok = j.min_position.is_finite() && j.max_position.is_finite() && j.min_position < j.max_position;
            let pos = |x: f64| x.is_finite() && x > 0.0;
            if !pos_ok || !pos(j.max_velocity) || !pos(j.max_acceleration) || !pos(j.max_jerk) {
                return Err(LimitError::Description(format!(
                    "joint {i} {:?}: limits must be finite with min < max and positive \
                     velocity/acceleration/jerk, got {j:?}", j.name)));
            }
            l.names.push(j.name.clone());
            l.min_pos.push(j.min_position);
            l.max_pos.push(j.max_position);
            l.max_vel.push(j.max_velocity);
            l.max_acc.push(j.max_acceleration);
            l.max_jerk.push(j.max_jerk);
        }
        Ok(l)
    }

    pub fn dof(&self) -> usize {
        self.names.len()
    }

    pub fn clamp_position(&self, q: &mut [f64]) {
        for (i, x) in q.iter_mut().enumerate() {
            *x = x.clamp(self.min_pos[i], self.max_pos[i]);
        }
    }
}

/// Decode and check an ActionChunk: waypoints float64 [H, n_joints] finite and inside the
/// position limits, dt > 0, canonical (if present) float32 [H, 80] finite.
pub fn validate_chunk(msg: &v1::ActionChunk, limits: &Limits) -> Result<Chunk, LimitError> {
    let step = msg.step;
    let err = |what: String| LimitError::Chunk { step, what };
    if !(msg.dt.is_finite() && msg.dt > 0.0) {
        return Err(err(format!("dt = {} must be finite and > 0", msg.dt)));
    }
    let wp_t = msg.waypoints.as_ref().ok_or_else(|| err("waypoints missing".into()))?;
    let n = limits.dof();
    let (h, _) = tensor::matrix_shape(wp_t, "waypoints", Some(n as u32))
        .map_err(|e| err(format!("{e} (robot has {n} joints)")))?;
    if h == 0 {
        return Err(err("waypoints has zero rows".into()));
    }
    let wp = tensor::to_f64(wp_t, "waypoints").map_err(|e| err(e.to_string()))?;
    for (idx, &x) in wp.iter().enumerate() {
        let (row, j) = (idx / n, idx % n);
        if !x.is_finite() {
            return Err(err(format!("waypoints[{row}, {j}] ({}) is {x}", limits.names[j])));
        }
        if x < limits.min_pos[j] || x > limits.max_pos[j] {
            return Err(err(format!(
                "waypoints[{row}, {j}] ({}) = {x:.6} outside position limits [{:.6}, {:.6}]",
                limits.names[j], limits.min_pos[j], limits.max_pos[j])));
        }
    }
    let canonical = match &msg.canonical {
        Some(t) if !t.data.is_empty() || !t.shape.is_empty() => {
            let (rows, _) = tensor::matrix_shape(t, "canonical", Some(CANONICAL_DIM)).map_err(|e| err(e.to_string()))?;
            if rows != h {
                return Err(err(format!("canonical has {rows} rows, waypoints {h}")));
            }
            let c = tensor::to_f32(t, "canonical").map_err(|e| err(e.to_string()))?;
            if let Some(i) = c.iter().position(|x| !x.is_finite()) {
                return Err(err(format!("canonical[{}, {}] is {}", i / 80, i % 80, c[i])));
            }
            c
        }
        _ => vec![0.0; h * CANONICAL_DIM as usize],
    };
    Ok(Chunk { step, dt: msg.dt, horizon: h, dof: n, waypoints: wp, canonical })
}

/// Independent check of emitted setpoints: position bounds and finite-difference velocity,
/// acceleration and jerk against the limits. It does not trust the generator that produced
/// the setpoints.
#[derive(Debug, Clone)]
pub struct SetpointChecker {
    limits: Limits,
    dt: f64,
    hist: Vec<Vec<f64>>, // last up to 4 positions, newest last
    pub violations: u64,
    pub last_violation: String,
}

/// Relative slack for float rounding in the finite differences.
const REL_TOL: f64 = 1e-6;

impl SetpointChecker {
    pub fn new(limits: Limits, dt: f64) -> Self {
        SetpointChecker { limits, dt, hist: Vec::with_capacity(4), violations: 0, last_violation: String::new() }
    }

    /// Start a fresh history (after a hold where the commanded position is the measured one).
    pub fn reset(&mut self) {
        self.hist.clear();
    }

    /// Check one emitted setpoint; returns the number of violated quantities (0 when fine).
    pub fn check(&mut self, q: &[f64]) -> u64 {
        if self.hist.len() == 4 {
            self.hist.remove(0);
        }
        self.hist.push(q.to_vec());
        let l = &self.limits;
        let dt = self.dt;
        let h = &self.hist;
        let m = h.len();
        let mut bad = 0u64;
        for j in 0..q.len() {
            let mut fail = |what: &str, v: f64, lim: f64| {
                bad += 1;
                self.last_violation = format!("joint {j} ({}): {what} {v:.6} exceeds {lim:.6}", l.names[j]);
            };
            let x = q[j];
            if !x.is_finite() || x < l.min_pos[j] - 1e-9 || x > l.max_pos[j] + 1e-9 {
                fail("position", x, if x < l.min_pos[j] { l.min_pos[j] } else { l.max_pos[j] });
            }
            let v = |a: usize| (h[a][j] - h[a - 1][j]) / dt;
            if m >= 2 {
                let v1 = v(m - 1);
                if v1.abs() > l.max_vel[j] * (1.0 + REL_TOL) + 1e-9 {
                    fail("velocity", v1, l.max_vel[j]);
                }
            }
            if m >= 3 {
                let a1 = (v(m - 1) - v(m - 2)) / dt;
                if a1.abs() > l.max_acc[j] * (1.0 + REL_TOL) + 1e-6 {
                    fail("acceleration", a1, l.max_acc[j]);
                }
            }
            if m >= 4 {
                let a = |b: usize| (v(b) - v(b - 1)) / dt;
                let jk = (a(m - 1) - a(m - 2)) / dt;
                // Third differences amplify rounding by 1/dt^3: allow a little more slack.
                if jk.abs() > l.max_jerk[j] * (1.0 + 1e-4) + 1e-3 {
                    fail("jerk", jk, l.max_jerk[j]);
                }
            }
        }
        self.violations += bad;
        bad
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use tether_schemas::tensor::f64_tensor;

    pub fn limits(n: usize) -> Limits {
        Limits {
            names: (0..n).map(|i| format!("j{i}")).collect(),
            min_pos: vec![-2.0; n],
            max_pos: vec![2.0; n],
            max_vel: vec![1.5; n],
            max_acc: vec![8.0; n],
            max_jerk: vec![80.0; n],
        }
    }

    pub fn chunk_msg(step: u64, rows: &[Vec<f64>]) -> v1::ActionChunk {
        let n = rows[0].len();
        let flat: Vec<f64> = rows.iter().flatten().copied().collect();
        v1::ActionChunk {
            step,
            dt: 1.0 / 30.0,
            waypoints: Some(f64_tensor(&[rows.len() as u32, n as u32], &flat)),
            ..Default::default()
        }
    }

    #[test]
    fn good_chunk_accepted() {
        let c = validate_chunk(&chunk_msg(5, &vec![vec![0.1, 0.2]; 8]), &limits(2)).unwrap();
        assert_eq!((c.step, c.horizon, c.dof), (5, 8, 2));
    }

    #[test]
    fn nan_rejected_with_location() {
        let mut rows = vec![vec![0.0, 0.0]; 8];
        rows[3][1] = f64::NAN;
        let e = validate_chunk(&chunk_msg(7, &rows), &limits(2)).unwrap_err().to_string();
        assert!(e.contains("waypoints[3, 1]") && e.contains("NaN") && e.contains("step 7"), "{e}");
        rows[3][1] = f64::INFINITY;
        assert!(validate_chunk(&chunk_msg(7, &rows), &limits(2)).is_err());
    }

    #[test]
    fn out_of_limits_rejected() {
        let mut rows = vec![vec![0.0, 0.0]; 8];
        rows[6][0] = 2.5;
        let e = validate_chunk(&chunk_msg(1, &rows), &limits(2)).unwrap_err().to_string();
        assert!(e.contains("waypoints[6, 0]") && e.contains("outside position limits"), "{e}");
    }

    #[test]
    fn wrong_dims_rejected() {
        let e = validate_chunk(&chunk_msg(1, &vec![vec![0.0; 3]; 8]), &limits(2)).unwrap_err().to_string();
        assert!(e.contains("waypoints") && e.contains("2 joints"), "{e}");
    }

    #[test]
    fn checker_flags_velocity_jump() {
        let mut c = SetpointChecker::new(limits(1), 0.002);
        assert_eq!(c.check(&[0.0]), 0);
        assert!(c.check(&[0.1]) > 0, "0.1 rad in 2 ms is 50 rad/s");
        assert!(c.violations > 0);
    }
}
