//! Inference delay estimate d in policy steps: the maximum over the last b measured delays,
//! seeded with d_init, with the first warm-up samples (model compile, cold caches) excluded.
//! Old maxima are forgotten: an all-time maximum would keep a cold start's delay forever.

use std::collections::VecDeque;

#[derive(Debug, Clone)]
pub struct DelayEstimator {
    window: VecDeque<u32>,
    capacity: usize,
    warmup_left: usize,
    pub last: Option<u32>,
    pub samples: u64,
}

impl DelayEstimator {
    pub fn new(d_init: u32, window: usize, warmup: usize) -> Self {
        let capacity = window.max(1);
        let mut w = VecDeque::with_capacity(capacity);
        w.push_back(d_init); // the seed ages out like any sample once b real ones arrived
        DelayEstimator { window: w, capacity, warmup_left: warmup, last: None, samples: 0 }
    }

    /// One measured delay: steps elapsed between taking the observation and the chunk's arrival.
    pub fn record(&mut self, steps: u32) {
        self.last = Some(steps);
        self.samples += 1;
        if self.warmup_left > 0 {
            self.warmup_left -= 1;
            return;
        }
        if self.window.len() == self.capacity {
            self.window.pop_front();
        }
        self.window.push_back(steps);
    }

    pub fn estimate(&self) -> u32 {
        self.window.iter().copied().max().unwrap_or(0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn seeded_with_d_init() {
        assert_eq!(DelayEstimator::new(4, 5, 0).estimate(), 4);
    }

    #[test]
    fn warmup_excluded() {
        let mut d = DelayEstimator::new(2, 5, 2);
        d.record(40); // compile
        d.record(25);
        assert_eq!(d.estimate(), 2, "warm-up samples must not count");
        d.record(3);
        assert_eq!(d.estimate(), 3);
        assert_eq!(d.last, Some(3));
    }

    #[test]
    fn forgets_old_maxima() {
        let mut d = DelayEstimator::new(2, 3, 0);
        d.record(12); // a burst
        assert_eq!(d.estimate(), 12);
        for _ in 0..3 {
            d.record(3);
        }
        assert_eq!(d.estimate(), 3, "the burst left the window");
        d.record(1);
        d.record(1);
        d.record(1);
        assert_eq!(d.estimate(), 1, "the seed and old samples are forgotten too");
    }
}
