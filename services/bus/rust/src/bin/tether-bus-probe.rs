//! tether-bus-probe: a small Rust peer for cross-language tests and debugging.
//!
//!   tether-bus-probe publish --robot r0 --count 20        # JointState on tether/r0/state
//!   tether-bus-probe describe --robot r0                  # query tether/r0/describe, print JSON
//!   tether-bus-probe listen --robot r0 --seconds 3        # count valid/rejected JointState
//! Every line printed on stdout is one JSON object.

use anyhow::Result;
use clap::{Parser, Subcommand};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;
use tether_bus::{Bus, TransportArgs};
use tether_schemas::{topics, v1};

#[derive(Parser)]
#[command(about = "Rust peer for tether bus tests: publish, query, listen")]
struct Cli {
    #[command(flatten)]
    transport: TransportArgs,
    #[arg(long, default_value = "r0")]
    robot: String,
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Publish JointState messages (position = [i, i/2]) on tether/<robot>/state
    Publish {
        #[arg(long, default_value_t = 20)]
        count: u64,
        #[arg(long, default_value_t = 20)]
        period_ms: u64,
    },
    /// Query tether/<robot>/describe and print the reply (or the error) as JSON
    Describe {
        #[arg(long, default_value_t = 3000)]
        timeout_ms: u64,
    },
    /// Subscribe to tether/<robot>/state for a while; print counts of valid and rejected
    Listen {
        #[arg(long, default_value_t = 3.0)]
        seconds: f64,
    },
}

fn main() -> Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::from_default_env())
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    let bus = Bus::open(&cli.transport, &cli.robot)?;
    let r = [("robot", cli.robot.as_str())];
    match cli.cmd {
        Cmd::Publish { count, period_ms } => {
            let mut publisher = bus.publisher::<v1::JointState>("state", &r)?;
            std::thread::sleep(Duration::from_millis(500)); // let the route to the peer settle
            for i in 0..count {
                let mut js = v1::JointState {
                    position: vec![i as f64, i as f64 / 2.0],
                    names: vec!["j0".into(), "j1".into()],
                    ..Default::default()
                };
                publisher.put(&mut js)?;
                std::thread::sleep(Duration::from_millis(period_ms));
            }
            println!("{}", serde_json::json!({"published": count}));
        }
        Cmd::Describe { timeout_ms } => {
            let key = topics::key("describe", &r);
            let res = bus.query::<v1::ResetRequest, v1::EmbodimentDescription>(
                &key, None, Duration::from_millis(timeout_ms));
            match res {
                Ok(d) => println!("{}", serde_json::to_string(&d)?),
                Err(e) => println!("{}", serde_json::json!({"error": e.to_string()})),
            }
        }
        Cmd::Listen { seconds } => {
            let valid = Arc::new(AtomicU64::new(0));
            let v = valid.clone();
            let key = topics::key("state", &r);
            let _sub = bus.subscribe::<v1::JointState, _>(&key, move |_m| {
                v.fetch_add(1, Ordering::Relaxed);
            })?;
            std::thread::sleep(Duration::from_secs_f64(seconds));
            let rejected: u64 = bus.rejected().values().sum();
            println!("{}", serde_json::json!({"valid": valid.load(Ordering::Relaxed), "rejected": rejected}));
        }
    }
    Ok(())
}
