//! tether-smoother: the robot-side trajectory smoother (ARCHITECTURE.md, RTC.md). It owns
//! time on the robot: the policy-step clock, RTC scheduling and delay estimation, jerk-limited
//! ruckig streaming at the control rate within the joint limits, the watchdog and safe stop.

pub mod chunk;
pub mod clock;
pub mod config;
pub mod core;
pub mod delay;
pub mod limits;
pub mod node;
pub mod observation;
pub mod scheduler;
pub mod status;
pub mod stream;
pub mod watchdog;

pub use tether_schemas::v1;
