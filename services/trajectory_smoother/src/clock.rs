//! Time on the robot: the policy-step clock driven by control ticks, the sleep+spin pacer of
//! the control thread, and fixed-bin histograms for period jitter and ruckig update time.

use std::time::{Duration, Instant};

/// Policy steps counted from control ticks: the clock advances exactly with what was emitted,
/// so a late tick delays the policy clock instead of skipping actions.
#[derive(Debug, Clone)]
pub struct PolicyClock {
    pub tick: u64,
    steps_per_tick: f64,
}

impl PolicyClock {
    pub fn new(control_rate_hz: f64, policy_rate_hz: f64) -> Self {
        PolicyClock { tick: 0, steps_per_tick: policy_rate_hz / control_rate_hz }
    }

    /// Continuous policy time in steps (the small epsilon keeps k * ratio from rounding to
    /// just below an integer).
    pub fn tau(&self) -> f64 {
        self.tick as f64 * self.steps_per_tick + 1e-9
    }

    pub fn step(&self) -> u64 {
        self.tau().floor() as u64
    }

    pub fn advance(&mut self) {
        self.tick += 1;
    }
}

/// Histogram with 1 µs bins up to 20 ms (larger values land in the last bin).
#[derive(Debug, Clone)]
pub struct Histogram {
    bins: Vec<u64>,
    pub count: u64,
    pub max_us: f64,
}

const BINS: usize = 20_000;

impl Default for Histogram {
    fn default() -> Self {
        Histogram { bins: vec![0; BINS], count: 0, max_us: 0.0 }
    }
}

impl Histogram {
    pub fn record(&mut self, us: f64) {
        let b = (us.max(0.0) as usize).min(BINS - 1);
        self.bins[b] += 1;
        self.count += 1;
        self.max_us = self.max_us.max(us);
    }

    /// Percentile (0..100) in µs, bin centre; 0 when empty.
    pub fn percentile(&self, p: f64) -> f64 {
        if self.count == 0 {
            return 0.0;
        }
        let want = ((p / 100.0) * self.count as f64).ceil().max(1.0) as u64;
        let mut acc = 0;
        for (i, &n) in self.bins.iter().enumerate() {
            acc += n;
            if acc >= want {
                return i as f64 + 0.5;
            }
        }
        BINS as f64
    }
}

/// Paces a loop at a fixed period: sleep until `spin` before the deadline, then busy-wait.
/// Sleep alone wakes 50-100 µs late on a loaded Linux box; the spin absorbs that.
pub struct Pacer {
    period: Duration,
    spin: Duration,
    next: Instant,
    last_start: Option<Instant>,
    pub jitter: Histogram,
    pub overruns: u64,
    pub lateness_us: i64,
    pub ticks: u64,
    started: Instant,
}

impl Pacer {
    pub fn new(rate_hz: f64, spin_us: u64) -> Self {
        let now = Instant::now();
        Pacer {
            period: Duration::from_secs_f64(1.0 / rate_hz),
            spin: Duration::from_micros(spin_us),
            next: now,
            last_start: None,
            jitter: Histogram::default(),
            overruns: 0,
            lateness_us: 0,
            ticks: 0,
            started: now,
        }
    }

    /// Block until the next tick; record period jitter |actual - nominal| and lateness.
    pub fn wait(&mut self) {
        let now = Instant::now();
        if self.next > now + self.spin {
            std::thread::sleep(self.next - now - self.spin);
        }
        let mut now = Instant::now();
        while now < self.next {
            std::hint::spin_loop();
            now = Instant::now();
        }
        let late = now - self.next;
        self.lateness_us = late.as_micros() as i64;
        if let Some(prev) = self.last_start {
            let actual = (now - prev).as_secs_f64();
            self.jitter.record((actual - self.period.as_secs_f64()).abs() * 1e6);
        }
        self.last_start = Some(now);
        self.ticks += 1;
        if late > self.period {
            // More than a period behind: re-anchor instead of bursting to catch up.
            self.overruns += 1;
            self.next = now + self.period;
        } else {
            self.next += self.period;
        }
    }

    pub fn rate_hz(&self) -> f64 {
        let el = self.started.elapsed().as_secs_f64();
        if el > 0.0 { self.ticks as f64 / el } else { 0.0 }
    }
}

/// Put the calling thread under SCHED_FIFO at `priority` (1..99) so that rendering and
/// Python processes on the same cores cannot delay a tick by a whole time slice. Returns the
/// OS error text when not permitted (no CAP_SYS_NICE / RLIMIT_RTPRIO); the loop then runs at
/// normal priority.
pub fn set_realtime(priority: i32) -> Result<(), String> {
    if priority <= 0 {
        return Ok(());
    }
    let param = libc::sched_param { sched_priority: priority.min(99) };
    // SAFETY: plain syscall on the calling thread with a valid, initialised sched_param.
    let rc = unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) };
    if rc == 0 { Ok(()) } else { Err(std::io::Error::last_os_error().to_string()) }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn policy_clock_counts_ticks() {
        let mut c = PolicyClock::new(500.0, 30.0);
        for _ in 0..50 {
            c.advance();
        }
        assert_eq!(c.step(), 3);
        let mut c = PolicyClock::new(500.0, 50.0);
        for _ in 0..10 {
            c.advance();
        }
        assert_eq!(c.step(), 1, "exact multiples land on the step, not just below");
    }

    #[test]
    fn histogram_percentiles() {
        let mut h = Histogram::default();
        for i in 0..100 {
            h.record(i as f64);
        }
        assert_eq!(h.percentile(50.0), 49.5);
        assert_eq!(h.percentile(99.0), 98.5);
    }
}
