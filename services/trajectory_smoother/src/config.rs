//! Typed smoother configuration: clap flags (the same transport flags as every tether
//! process) and a validated, frozen `SmootherConfig` that rejects unknown keys when loaded
//! from YAML/JSON. `new` only validates; nothing is opened here.

use clap::{Parser, ValueEnum};
use serde::{Deserialize, Serialize};
use tether_bus::TransportArgs;
use tether_schemas::v1::RtcMethod;
use thiserror::Error;

#[derive(Debug, Error, PartialEq)]
pub enum ConfigError {
    #[error("config: {0}")]
    Invalid(String),
}

/// Where chunks come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Source {
    /// Query `tether/policy/<model>/infer` on the RTC schedule.
    Policy,
    /// Accept chunks pushed on `tether/<robot>/scripted_chunk` (tests, demonstrations).
    Scripted,
}

/// Scheduling / guidance method (RTC.md "Baselines").
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
#[value(rename_all = "snake_case")]
pub enum Method {
    /// Stop, request, wait, execute s steps.
    Sync,
    /// Asynchronous schedule, no guidance, hard switch.
    Naive,
    /// Asynchronous schedule, hard-mask guidance.
    Hard,
    /// Asynchronous schedule, soft mask, true vector-Jacobian product.
    RtcVjp,
    /// Asynchronous schedule, soft mask, identity-Jacobian shortcut.
    RtcIdentity,
}

impl Method {
    pub fn rtc_method(self) -> RtcMethod {
        match self {
            Method::Sync | Method::Naive => RtcMethod::None,
            Method::Hard => RtcMethod::HardMask,
            Method::RtcVjp => RtcMethod::SoftVjp,
            Method::RtcIdentity => RtcMethod::SoftIdentity,
        }
    }
}

/// The smoother's behaviour (transport flags live in `Cli`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, clap::Args)]
#[serde(deny_unknown_fields)]
pub struct SmootherConfig {
    /// Robot id in key expressions (e.g. r0)
    #[arg(long, default_value = "r0")]
    pub robot_id: String,
    /// Policy model id: queries tether/policy/<model>/infer
    #[arg(long, default_value = "tiny")]
    pub model: String,
    /// Chunk source
    #[arg(long, value_enum, default_value = "policy")]
    pub source: Source,
    /// Scheduling / guidance method
    #[arg(long, value_enum, default_value = "rtc_identity")]
    pub method: Method,
    /// Execution horizon s in policy steps (d <= s <= H - d)
    #[arg(long, default_value_t = 10)]
    pub execution_horizon: u32,
    /// Control (setpoint) rate in Hz
    #[arg(long, default_value_t = 500.0)]
    pub control_rate_hz: f64,
    /// Deadline of one policy request in ms (also sent as InferenceRequest.timeout_ms)
    #[arg(long, default_value_t = 2000)]
    pub policy_timeout_ms: u32,
    /// Initial delay estimate d in policy steps (seeds the window)
    #[arg(long, default_value_t = 3)]
    pub d_init: u32,
    /// Delay estimate window b: max over the last b measured delays
    #[arg(long, default_value_t = 10)]
    pub delay_window: usize,
    /// Measured delays excluded at start (model warm-up / compile outliers)
    #[arg(long, default_value_t = 1)]
    pub delay_warmup: usize,
    /// Natural-language task sent in the prompt (default: the instruction of the robot's
    /// current episode, from the gateway's episode/status before every request)
    #[arg(long, default_value = "")]
    pub instruction: String,
    /// Spin (busy-wait) this many microseconds before each tick instead of sleeping
    #[arg(long, default_value_t = 300)]
    pub spin_us: u64,
    /// How far ahead along the chunk (policy steps) each ruckig plan aims, arriving on time.
    /// Too short and the jerk limit cannot meet the deadline (lag); too long cuts corners.
    #[arg(long, default_value_t = 3.0)]
    pub lookahead_steps: f64,
    /// SCHED_FIFO priority of the control thread (0 = normal scheduling); falls back to
    /// normal scheduling with a warning when not permitted
    #[arg(long, default_value_t = 80)]
    pub rt_priority: i32,
    /// Retries of the describe query at start (1 s apart)
    #[arg(long, default_value_t = 30)]
    pub describe_retries: u32,
}

#[derive(Debug, Parser)]
#[command(name = "tether-smoother", about = "tether trajectory smoother: policy-step clock, \
RTC scheduling, jerk-limited ruckig streaming at the control rate, watchdog, safe stop")]
pub struct Cli {
    #[command(flatten)]
    pub smoother: SmootherConfig,
    #[command(flatten)]
    pub transport: TransportArgs,
    /// Run only a bare sleep+spin loop at the control rate for this many seconds, print its
    /// jitter as one JSON line, and exit (benchmark baseline; no bus)
    #[arg(long, value_name = "SECONDS")]
    pub bare_loop: Option<f64>,
}

impl SmootherConfig {
    /// Validate; every rule that does not need the chunk length H.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let bad = |m: String| Err(ConfigError::Invalid(m));
        if self.robot_id.is_empty() || self.robot_id.contains(['/', '*', '?', '$']) {
            return bad(format!("robot_id {:?} must be a non-empty key-expression chunk", self.robot_id));
        }
        if self.model.is_empty() || self.model.contains(['/', '*']) {
            return bad(format!("model {:?} must be a non-empty key-expression chunk", self.model));
        }
        if !(self.control_rate_hz.is_finite() && (1.0..=5000.0).contains(&self.control_rate_hz)) {
            return bad(format!("control_rate_hz {} must be in [1, 5000]", self.control_rate_hz));
        }
        if self.execution_horizon == 0 {
            return bad("execution_horizon must be >= 1".into());
        }
        if self.d_init > self.execution_horizon {
            return bad(format!(
                "d_init {} > execution_horizon {}: RTC needs d <= s", self.d_init, self.execution_horizon));
        }
        if !(self.lookahead_steps.is_finite() && (0.1..=30.0).contains(&self.lookahead_steps)) {
            return bad(format!("lookahead_steps {} must be in [0.1, 30]", self.lookahead_steps));
        }
        if self.delay_window == 0 {
            return bad("delay_window must be >= 1".into());
        }
        if self.policy_timeout_ms == 0 {
            return bad("policy_timeout_ms must be > 0: a request without deadline can block forever".into());
        }
        Ok(())
    }

    /// The second half of the feasibility rule d <= s <= H - d, checked on the first chunk.
    pub fn check_horizon(&self, h: usize, d: u32) -> Result<(), ConfigError> {
        let s = self.execution_horizon as usize;
        if s + d as usize > h {
            return Err(ConfigError::Invalid(format!(
                "execution_horizon s={s} infeasible for chunk length H={h} and delay d={d}: need s <= H - d")));
        }
        Ok(())
    }

    pub fn from_yaml(text: &str) -> Result<Self, ConfigError> {
        let c: Self = serde_yaml::from_str(text).map_err(|e| ConfigError::Invalid(e.to_string()))?;
        c.validate()?;
        Ok(c)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn base() -> SmootherConfig {
        Cli::parse_from(["tether-smoother"]).smoother
    }

    #[test]
    fn defaults_are_valid() {
        base().validate().unwrap();
    }

    #[test]
    fn s_feasibility() {
        let mut c = base();
        c.execution_horizon = 2;
        c.d_init = 3;
        assert!(c.validate().is_err(), "d > s must be rejected at config time");
        c.execution_horizon = 10;
        assert!(c.check_horizon(12, 3).is_err(), "s > H - d must be rejected");
        assert!(c.check_horizon(13, 3).is_ok());
    }

    #[test]
    fn unknown_yaml_key_rejected() {
        let y = serde_yaml::to_string(&base()).unwrap() + "bogus: 1\n";
        let e = SmootherConfig::from_yaml(&y).unwrap_err();
        assert!(e.to_string().contains("bogus"), "{e}");
    }
}
