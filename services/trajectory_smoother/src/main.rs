//! tether-smoother: robot-side trajectory smoother (see docs/smoother.md).
//!
//!   tether-smoother --robot-id r0 --source scripted --connect tcp/127.0.0.1:7447
//!   tether-smoother --bare-loop 10     # bare sleep+spin loop jitter baseline, one JSON line

use anyhow::Result;
use clap::Parser;
use tether_smoother::clock::Pacer;
use tether_smoother::config::Cli;

fn bare_loop(seconds: f64, rate_hz: f64, spin_us: u64, rt_priority: i32) {
    if let Err(e) = tether_smoother::clock::set_realtime(rt_priority) {
        eprintln!("bare loop: no SCHED_FIFO ({e}); normal scheduling");
    }
    let mut p = Pacer::new(rate_hz, spin_us);
    let n = (seconds * rate_hz) as u64;
    while p.ticks < n {
        p.wait();
    }
    println!(
        "{}",
        serde_json::json!({
            "rate_hz": p.rate_hz(),
            "period_jitter_p50_us": p.jitter.percentile(50.0),
            "period_jitter_p99_us": p.jitter.percentile(99.0),
            "period_jitter_max_us": p.jitter.max_us,
            "overruns": p.overruns,
            "ticks": p.ticks,
        })
    );
}

fn main() -> Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    if let Some(s) = cli.bare_loop {
        bare_loop(s, cli.smoother.control_rate_hz, cli.smoother.spin_us, cli.smoother.rt_priority);
        return Ok(());
    }
    tether_smoother::node::run(cli.smoother, &cli.transport)
}
