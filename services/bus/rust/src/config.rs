//! The transport flags of every tether process (`--mode --connect --listen --config`) and the
//! Zenoh config built from them. Multicast scouting is always off.

use crate::errors::BusError;
use clap::Args;

#[derive(Debug, Clone, Args, Default)]
pub struct TransportArgs {
    /// Zenoh mode: peer, client or router
    #[arg(long, default_value = "peer", env = "TETHER_ZENOH_MODE")]
    pub mode: String,
    /// Endpoint to connect to, repeatable (e.g. tcp/127.0.0.1:7447)
    #[arg(long, env = "TETHER_ZENOH_CONNECT", value_delimiter = ',')]
    pub connect: Vec<String>,
    /// Endpoint to listen on, repeatable (e.g. tcp/127.0.0.1:0)
    #[arg(long, env = "TETHER_ZENOH_LISTEN", value_delimiter = ',')]
    pub listen: Vec<String>,
    /// Zenoh JSON5 config file (multicast scouting is forced off)
    #[arg(long, env = "TETHER_ZENOH_CONFIG")]
    pub config: Option<String>,
}

impl TransportArgs {
    pub fn to_zenoh(&self) -> Result<zenoh::Config, BusError> {
        let bad = |m: String| BusError::Config(m);
        // An empty TETHER_ZENOH_LISTEN/CONNECT (as launchers write for "none") means no endpoint.
        let nonempty = |v: &[String]| v.iter().filter(|e| !e.trim().is_empty()).cloned().collect::<Vec<_>>();
        let (connect, listen) = (nonempty(&self.connect), nonempty(&self.listen));
        if !matches!(self.mode.as_str(), "peer" | "client" | "router") {
            return Err(bad(format!("--mode must be peer, client or router, not {:?}", self.mode)));
        }
        for ep in connect.iter().chain(&listen) {
            if !ep.contains('/') {
                return Err(bad(format!("endpoint {ep:?} is not '<proto>/<addr>:<port>'")));
            }
        }
        let mut conf = match &self.config {
            Some(path) => {
                let c = zenoh::Config::from_file(path)
                    .map_err(|e| bad(format!("--config {path}: {e}")))?;
                if c.get_json("scouting/multicast/enabled").ok().as_deref() == Some("true") {
                    return Err(bad(format!(
                        "--config {path}: scouting/multicast/enabled is true; tether never \
                         multicasts, give explicit endpoints instead")));
                }
                c
            }
            None => zenoh::Config::from_json5("{}").map_err(|e| bad(e.to_string()))?,
        };
        let ins = |c: &mut zenoh::Config, k: &str, v: String| {
            c.insert_json5(k, &v).map_err(|e| bad(format!("{k}={v}: {e}")))
        };
        // Never multicast: the default would send scouting traffic to the LAN.
        ins(&mut conf, "scouting/multicast/enabled", "false".into())?;
        ins(&mut conf, "mode", format!("{:?}", self.mode))?;
        let list = |v: &[String]| serde_json::to_string(v).expect("strings serialize");
        if !connect.is_empty() {
            ins(&mut conf, "connect/endpoints", list(&connect))?;
        }
        if !listen.is_empty() {
            ins(&mut conf, "listen/endpoints", list(&listen))?;
        } else if self.mode != "router" {
            ins(&mut conf, "listen/endpoints", "[]".into())?;
        }
        Ok(conf)
    }
}
