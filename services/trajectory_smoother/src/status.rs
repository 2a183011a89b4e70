//! SmootherStatus from the control core and the loop pacer (published at 10 Hz).

use crate::clock::Pacer;
use crate::core::Core;
use tether_schemas::v1;

pub fn status(core: &Core, pacer: &Pacer, state: v1::SmootherState) -> v1::SmootherStatus {
    let t = core.policy_step();
    let (chunk_step, chunk_index) = match core.store.current() {
        Some(c) => (c.step, t.saturating_sub(c.step).min(u32::MAX as u64) as u32),
        None => (0, 0),
    };
    v1::SmootherStatus {
        header: None,
        state: state as i32,
        policy_step: t,
        chunk_step,
        chunk_index,
        chunks_received: core.received,
        chunks_rejected: core.rejected,
        stale_chunks: core.store.stale,
        limit_violations: core.checker.violations,
        delay_estimate_steps: core.sched.delay.estimate() as f64,
        last_delay_steps: core.sched.delay.last.unwrap_or(0) as f64,
        r#loop: Some(v1::LoopStats {
            rate_hz: pacer.rate_hz(),
            period_jitter_p50_us: pacer.jitter.percentile(50.0),
            period_jitter_p99_us: pacer.jitter.percentile(99.0),
            ruckig_update_p99_us: core.ruckig_us.percentile(99.0),
            overruns: pacer.overruns,
            ticks: pacer.ticks,
        }),
        last_error: core.last_error.clone(),
        lateness_us: pacer.lateness_us,
        reanchors: core.reanchors,
    }
}
