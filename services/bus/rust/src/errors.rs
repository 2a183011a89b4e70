//! Typed errors of the bus helpers.

use thiserror::Error;

#[derive(Debug, Error)]
pub enum BusError {
    #[error("transport config: {0}")]
    Config(String),
    #[error("rejected payload on {key_expr:?}: expected {expected}: {reason}")]
    Payload { key_expr: String, expected: String, reason: String },
    #[error("no reply on {key_expr:?} within {timeout_ms} ms")]
    Timeout { key_expr: String, timeout_ms: u64 },
    #[error("{key_expr}: {code}: {message}")]
    Remote { key_expr: String, code: String, message: String },
    #[error("zenoh on {key_expr:?}: {message}")]
    Zenoh { key_expr: String, message: String },
}

impl BusError {
    pub(crate) fn zenoh(key_expr: &str, e: impl std::fmt::Display) -> Self {
        BusError::Zenoh { key_expr: key_expr.to_string(), message: e.to_string() }
    }
}
