//! tether-bus: typed Zenoh messaging for tether's Rust processes, mirroring the Python
//! `tether_bus` one-to-one (same flags, same encoding tags, same rejection rules).

pub mod config;
pub mod errors;
pub mod typed;

pub use config::TransportArgs;
pub use errors::BusError;
pub use typed::{decode_payload, encoding_of, Bus, TypedPublisher};
