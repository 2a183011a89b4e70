//! The chunk store: the executing chunk (action i belongs to policy step k + i), a pending one
//! that starts in the future, alignment by absolute step index, stale/out-of-order drops, and
//! the remainder Y (canonical rows for steps >= t) that RTC sends back to the policy.

use crate::limits::CANONICAL_DIM;

/// A validated chunk: waypoints [horizon, dof] row-major, canonical [horizon, 80].
#[derive(Debug, Clone, PartialEq)]
pub struct Chunk {
    pub step: u64,
    pub dt: f64,
    pub horizon: usize,
    pub dof: usize,
    pub waypoints: Vec<f64>,
    pub canonical: Vec<f32>,
}

impl Chunk {
    pub fn row(&self, i: usize) -> &[f64] {
        let i = i.min(self.horizon - 1);
        &self.waypoints[i * self.dof..(i + 1) * self.dof]
    }

    /// Last policy step this chunk has an action for.
    pub fn last_step(&self) -> u64 {
        self.step + self.horizon as u64 - 1
    }

    /// Target at continuous policy time `tau` (steps): a Catmull-Rom spline through the
    /// actions (passes through every waypoint, continuous velocity), zero velocity at and
    /// past the last action so that a chunk that runs out ends at rest.
    pub fn target(&self, tau: f64, pos: &mut [f64], vel: &mut [f64]) {
        let i = (tau - self.step as f64).max(0.0);
        let i0 = i.floor() as usize;
        if i0 + 1 >= self.horizon {
            pos.copy_from_slice(self.row(self.horizon - 1));
            vel.iter_mut().for_each(|v| *v = 0.0);
            return;
        }
        let f = i - i0 as f64;
        let (h00, h10, h01, h11) = (
            2.0 * f * f * f - 3.0 * f * f + 1.0,
            f * f * f - 2.0 * f * f + f,
            -2.0 * f * f * f + 3.0 * f * f,
            f * f * f - f * f,
        );
        let (d00, d10, d01, d11) =
            (6.0 * f * f - 6.0 * f, 3.0 * f * f - 4.0 * f + 1.0, -6.0 * f * f + 6.0 * f, 3.0 * f * f - 2.0 * f);
        let (a, b) = (self.row(i0), self.row(i0 + 1));
        for j in 0..self.dof {
            // Tangents in units per step.
            let m0 = self.tangent(i0, j);
            let m1 = self.tangent(i0 + 1, j);
            pos[j] = h00 * a[j] + h10 * m0 + h01 * b[j] + h11 * m1;
            vel[j] = (d00 * a[j] + d10 * m0 + d01 * b[j] + d11 * m1) / self.dt;
        }
    }

    fn tangent(&self, i: usize, j: usize) -> f64 {
        let last = self.horizon - 1;
        if i >= last {
            0.0
        } else if i == 0 {
            self.row(1)[j] - self.row(0)[j]
        } else {
            0.5 * (self.row(i + 1)[j] - self.row(i - 1)[j])
        }
    }

    /// Keep only the first `n` actions (sync mode executes s steps of each chunk).
    pub fn truncate(&mut self, n: usize) {
        let n = n.clamp(1, self.horizon);
        self.horizon = n;
        self.waypoints.truncate(n * self.dof);
        self.canonical.truncate(n * CANONICAL_DIM as usize);
    }
}

/// What happened to an offered chunk.
#[derive(Debug, Clone, PartialEq)]
pub enum Offer {
    /// Execution switched to it at index t - k.
    Switched { index: u64 },
    /// It starts after t; it takes over when the clock reaches its step.
    Pending,
    /// t - k >= H - s (or >= H): too old to execute; the old chunk keeps going.
    Stale { index: u64, limit: u64 },
    /// Computed from an observation older than the executing chunk's.
    OutOfOrder { step: u64, current: u64 },
    /// Asked for before the smoother re-anchored at `since` (an episode reset moved the arm):
    /// computed from a scene that is gone.
    Superseded { sent_step: u64, since: u64 },
}

#[derive(Debug, Default)]
pub struct ChunkStore {
    current: Option<Chunk>,
    pending: Option<Chunk>,
    pub accepted: u64,
    pub stale: u64,
}

impl ChunkStore {
    pub fn current(&self) -> Option<&Chunk> {
        self.current.as_ref()
    }

    /// Offer a chunk at policy step `t` with execution horizon `s`. The switch index uses the
    /// steps actually elapsed on our clock (t - k), never the delay estimate.
    pub fn offer(&mut self, chunk: Chunk, t: u64, s: u64) -> Offer {
        if let Some(cur) = &self.current {
            if chunk.step < cur.step {
                self.stale += 1;
                return Offer::OutOfOrder { step: chunk.step, current: cur.step };
            }
        }
        if chunk.step > t {
            self.accepted += 1;
            self.pending = Some(chunk);
            return Offer::Pending;
        }
        let index = t - chunk.step;
        let limit = (chunk.horizon as u64).saturating_sub(s).max(1);
        if index >= limit {
            self.stale += 1;
            return Offer::Stale { index, limit };
        }
        self.accepted += 1;
        self.pending = None;
        self.current = Some(chunk);
        Offer::Switched { index }
    }

    /// Forget the executing and the pending chunk (a re-anchor); the counters stay.
    pub fn clear(&mut self) {
        self.current = None;
        self.pending = None;
    }

    /// Called every tick: a pending chunk whose first step has come takes over.
    pub fn advance(&mut self, t: u64) -> bool {
        if self.pending.as_ref().is_some_and(|p| p.step <= t) {
            self.current = self.pending.take();
            return true;
        }
        false
    }

    /// True when the executing chunk has no action left after step t (or there is none).
    pub fn exhausted(&self, t: u64) -> bool {
        self.current.as_ref().is_none_or(|c| t >= c.last_step())
    }

    /// Remainder Y: canonical rows of the current chunk for steps >= t, row-major [n, 80],
    /// with the step of its first row. Once the chunk has run out the arm holds its last
    /// action, so Y is that one row at step t: the next chunk must continue from the held
    /// pose (the server pads a short Y with its last row), not start anywhere (an empty Y
    /// means unguided sampling: a jump at the resume). Empty only when there is no chunk.
    pub fn remainder(&self, t: u64) -> (Vec<f32>, usize, u64) {
        match &self.current {
            Some(c) => {
                let from = (t.saturating_sub(c.step) as usize).min(c.horizon - 1);
                let w = CANONICAL_DIM as usize;
                (c.canonical[from * w..].to_vec(), c.horizon - from, t.max(c.step))
            }
            None => (vec![], 0, t),
        }
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    pub fn chunk(step: u64, h: usize, dof: usize, f: impl Fn(u64, usize) -> f64) -> Chunk {
        let mut waypoints = vec![];
        let mut canonical = vec![];
        for i in 0..h {
            for j in 0..dof {
                waypoints.push(f(step + i as u64, j));
            }
            for c in 0..80 {
                canonical.push((step + i as u64) as f32 + c as f32 * 1e-3);
            }
        }
        Chunk { step, dt: 1.0 / 30.0, horizon: h, dof, waypoints, canonical }
    }

    #[test]
    fn switch_index_uses_elapsed_steps() {
        let mut s = ChunkStore::default();
        assert_eq!(s.offer(chunk(0, 20, 1, |_, _| 0.0), 0, 5), Offer::Switched { index: 0 });
        // computed at k = 10, arrives at t = 13: executes from index 3 whatever d was.
        assert_eq!(s.offer(chunk(10, 20, 1, |_, _| 0.0), 13, 5), Offer::Switched { index: 3 });
        assert_eq!(s.current().map(|c| c.step), Some(10));
    }

    #[test]
    fn stale_chunk_dropped_old_one_kept() {
        let mut s = ChunkStore::default();
        s.offer(chunk(0, 20, 1, |_, _| 0.0), 0, 5);
        // H - s = 15: arriving 15 steps after its observation is stale.
        assert_eq!(s.offer(chunk(2, 20, 1, |_, _| 1.0), 17, 5), Offer::Stale { index: 15, limit: 15 });
        assert_eq!(s.stale, 1);
        assert_eq!(s.current().map(|c| c.step), Some(0));
        assert!(matches!(s.offer(chunk(14, 20, 1, |_, _| 1.0), 17, 5), Offer::Switched { index: 3 }));
        assert!(matches!(s.offer(chunk(3, 20, 1, |_, _| 1.0), 17, 5), Offer::OutOfOrder { .. }));
    }

    #[test]
    fn pending_takes_over_at_its_step() {
        let mut s = ChunkStore::default();
        s.offer(chunk(0, 20, 1, |_, _| 0.0), 0, 5);
        assert_eq!(s.offer(chunk(8, 20, 1, |_, _| 0.0), 6, 5), Offer::Pending);
        assert!(!s.advance(7));
        assert!(s.advance(8));
        assert_eq!(s.current().map(|c| c.step), Some(8));
    }

    #[test]
    fn remainder_aligned_by_step() {
        let mut s = ChunkStore::default();
        s.offer(chunk(10, 8, 1, |_, _| 0.0), 12, 3);
        let (y, rows, start) = s.remainder(12);
        assert_eq!((rows, start), (6, 12));
        assert_eq!(y.len(), 6 * 80);
        assert_eq!(y[0], 12.0, "row 0 is the action of step 12");
        let (y, rows, start) = s.remainder(30);
        assert_eq!((rows, start), (1, 30), "run out: the held last action, at step t");
        assert_eq!(y[0], 17.0, "row 0 is the chunk's last action (step 17)");
        assert_eq!(ChunkStore::default().remainder(3).1, 0, "no chunk: nothing to continue");
    }

    #[test]
    fn interpolated_target() {
        let c = chunk(0, 4, 1, |k, _| k as f64);
        let (mut p, mut v) = ([0.0], [0.0]);
        c.target(1.5, &mut p, &mut v);
        assert!((p[0] - 1.5).abs() < 1e-12 && (v[0] - 30.0).abs() < 1e-9, "{p:?} {v:?}");
        c.target(2.0, &mut p, &mut v);
        assert!((p[0] - 2.0).abs() < 1e-12, "passes through the waypoints");
        c.target(10.0, &mut p, &mut v);
        assert_eq!((p[0], v[0]), (3.0, 0.0));
    }
}
