//! Watchdog: when the executing chunk has no action left and no new one has come (link loss,
//! dead policy, stopped script), come to rest within the limits at its last waypoint and hold
//! there; resume as soon as a usable chunk arrives.

use crate::chunk::ChunkStore;

#[derive(Debug, Clone, PartialEq)]
pub enum Mode {
    /// Follow the current chunk.
    Running,
    /// No usable chunk: come to rest at `hold` (position interface, zero target velocity).
    Holding,
}

#[derive(Debug)]
pub struct Watchdog {
    pub mode: Mode,
    pub hold: Vec<f64>,
    /// Times the arm had to stop because chunks ran out.
    pub holds: u64,
}

impl Watchdog {
    /// Start holding at the initial (measured) position until the first chunk comes.
    pub fn new(q0: &[f64]) -> Self {
        Watchdog { mode: Mode::Holding, hold: q0.to_vec(), holds: 0 }
    }

    pub fn update(&mut self, store: &ChunkStore, t: u64) -> &Mode {
        let exhausted = store.exhausted(t);
        match (&self.mode, exhausted, store.current()) {
            (Mode::Running, true, Some(c)) => {
                // The last action is a validated waypoint inside the position limits: a safe
                // place to rest.
                self.hold.copy_from_slice(c.row(c.horizon - 1));
                self.mode = Mode::Holding;
                self.holds += 1;
                tracing::warn!(policy_step = t, chunk_step = c.step, "chunk exhausted, holding");
            }
            (Mode::Holding, false, Some(c)) => {
                tracing::info!(policy_step = t, chunk_step = c.step, "chunk available, running");
                self.mode = Mode::Running;
            }
            _ => {}
        }
        &self.mode
    }
}
