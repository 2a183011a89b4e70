//! RTC scheduling (RTC.md, robot side): when to ask for the next chunk, what the request
//! carries (step t, remainder Y, delay estimate d, s, method), measuring the delay of each
//! answer in policy steps, and the synchronous baseline (stop, request, wait, execute s).

use crate::chunk::ChunkStore;
use crate::config::{Method, SmootherConfig};
use crate::delay::DelayEstimator;

/// What the control loop hands to the request worker; the worker adds the observation.
#[derive(Debug, Clone, PartialEq)]
pub struct RequestSpec {
    /// Policy step t at which the observation is taken (becomes InferenceRequest.step).
    pub step: u64,
    /// Remainder Y, canonical float32 [prefix_rows, 80] row-major.
    pub prefix: Vec<f32>,
    pub prefix_rows: usize,
    pub prefix_start_step: u64,
    pub delay_steps: u32,
    pub execution_horizon: u32,
    /// Episode resets re-anchored at before it (becomes InferenceRequest.episode; set by the
    /// core, which counts them).
    pub episode: u64,
}

#[derive(Debug)]
pub struct Scheduler {
    method: Method,
    s: u64,
    pub delay: DelayEstimator,
    in_flight: Option<u64>,
    last_request: Option<u64>,
    retry_at: u64,
    pub requests: u64,
    pub failures: u64,
}

impl Scheduler {
    pub fn new(cfg: &SmootherConfig) -> Self {
        Scheduler {
            method: cfg.method,
            s: cfg.execution_horizon as u64,
            delay: DelayEstimator::new(cfg.d_init, cfg.delay_window, cfg.delay_warmup),
            in_flight: None,
            last_request: None,
            retry_at: 0,
            requests: 0,
            failures: 0,
        }
    }

    pub fn in_flight(&self) -> Option<u64> {
        self.in_flight
    }

    /// Should a request go out at step t?
    pub fn due(&self, t: u64, store: &ChunkStore) -> bool {
        if self.in_flight.is_some() || t < self.retry_at {
            return false;
        }
        match (self.method, store.current()) {
            (_, None) => true,
            // Synchronous: only once the executed part is used up (the arm then holds).
            (Method::Sync, Some(_)) => store.exhausted(t),
            // Asynchronous: every s steps; also if the chunk would run dry before an answer
            // can come (fewer than d + 1 actions left).
            (_, Some(c)) => {
                let every_s = self.last_request.is_none_or(|r| t >= r + self.s);
                let left = c.last_step().saturating_sub(t);
                every_s || left <= self.delay.estimate() as u64 + 1
            }
        }
    }

    /// Build the request for step t and mark it in flight.
    pub fn make_request(&mut self, t: u64, store: &ChunkStore) -> RequestSpec {
        self.in_flight = Some(t);
        self.last_request = Some(t);
        self.requests += 1;
        let (prefix, rows, start) = if self.method == Method::Sync { (vec![], 0, t) } else { store.remainder(t) };
        RequestSpec {
            step: t,
            prefix,
            prefix_rows: rows,
            prefix_start_step: start,
            delay_steps: self.delay.estimate(),
            execution_horizon: self.s as u32,
            episode: 0,
        }
    }

    /// The answer to the request sent at `sent_step` arrived at step t (chunk or not).
    /// Records the measured delay t - sent_step; a failure allows a retry after one step.
    pub fn on_answer(&mut self, sent_step: u64, t: u64, ok: bool) {
        if self.in_flight == Some(sent_step) {
            self.in_flight = None;
        }
        if ok {
            self.delay.record(t.saturating_sub(sent_step).min(u32::MAX as u64) as u32);
        } else {
            self.failures += 1;
            self.retry_at = t + 1;
        }
    }

    /// After a re-anchor: the request in flight asked about a scene that is gone, so the next
    /// one may go out at once (its answer is dropped on arrival, `Offer::Superseded`). The
    /// delay estimate stays: the link and the server did not change.
    pub fn forget_in_flight(&mut self) {
        self.in_flight = None;
        self.last_request = None;
        self.retry_at = 0;
    }

    pub fn is_sync(&self) -> bool {
        self.method == Method::Sync
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::chunk::tests::chunk;
    use crate::config::Cli;
    use clap::Parser;

    fn cfg(method: &str) -> SmootherConfig {
        Cli::parse_from(["x", "--method", method, "--execution-horizon", "5", "--d-init", "2"]).smoother
    }

    #[test]
    fn async_requests_every_s_steps() {
        let mut s = Scheduler::new(&cfg("rtc_identity"));
        let mut store = ChunkStore::default();
        assert!(s.due(0, &store), "bootstrap request with no chunk");
        let r = s.make_request(0, &store);
        assert_eq!((r.step, r.prefix_rows, r.delay_steps, r.execution_horizon), (0, 0, 2, 5));
        assert!(!s.due(1, &store), "one request in flight at a time");
        s.on_answer(0, 3, true);
        store.offer(chunk(0, 20, 1, |_, _| 0.0), 3, 5);
        assert!(!s.due(4, &store));
        assert!(s.due(5, &store));
        let r = s.make_request(5, &store);
        assert_eq!((r.prefix_rows, r.prefix_start_step), (15, 5));
        assert_eq!(s.delay.last, Some(3));
    }

    #[test]
    fn sync_waits_for_exhaustion() {
        let mut s = Scheduler::new(&cfg("sync"));
        let mut store = ChunkStore::default();
        s.make_request(0, &store);
        s.on_answer(0, 4, true);
        store.offer(chunk(4, 5, 1, |_, _| 0.0), 4, 0);
        assert!(!s.due(6, &store));
        assert!(s.due(8, &store), "last action reached: stop and request");
        assert_eq!(s.make_request(8, &store).prefix_rows, 0, "sync sends no prefix");
    }

    #[test]
    fn failure_retries_later() {
        let mut s = Scheduler::new(&cfg("naive"));
        let store = ChunkStore::default();
        s.make_request(0, &store);
        s.on_answer(0, 10, false);
        assert!(!s.due(10, &store));
        assert!(s.due(11, &store));
        assert_eq!(s.delay.samples, 0, "a timeout is not a delay sample");
    }
}
