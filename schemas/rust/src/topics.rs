//! The key-expression catalogue, shared with Python (schemas/topics.yaml).

use serde::Deserialize;
use std::collections::BTreeMap;
use std::sync::OnceLock;

const CATALOGUE: &str = include_str!("../../topics.yaml");

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Topic {
    pub key: String,
    pub kind: String,
    #[serde(rename = "type")]
    pub type_: String,
    #[serde(default)]
    pub reply_type: String,
    pub rate_hz: f64,
    pub reliability: String,
    pub congestion: String,
    pub priority: String,
    pub express: bool,
    pub doc: String,
}

#[derive(Debug, Deserialize)]
pub struct Catalogue {
    pub version: u32,
    pub placeholders: BTreeMap<String, String>,
    pub keys: BTreeMap<String, Topic>,
}

pub fn catalogue() -> &'static Catalogue {
    static CAT: OnceLock<Catalogue> = OnceLock::new();
    CAT.get_or_init(|| serde_yaml::from_str(CATALOGUE).expect("schemas/topics.yaml is valid"))
}

/// The topic named `name`; panics on an unknown name (names are compile-time constants).
pub fn topic(name: &str) -> &'static Topic {
    catalogue().keys.get(name).unwrap_or_else(|| panic!("no topic {name:?} in topics.yaml"))
}

/// Concrete key: `key("state", &[("robot", "aloha0")])` -> "tether/aloha0/state".
pub fn key(name: &str, values: &[(&str, &str)]) -> String {
    let mut k = topic(name).key.clone();
    for (p, v) in values {
        k = k.replace(&format!("{{{p}}}"), v);
    }
    assert!(!k.contains('{'), "topic {name}: unfilled placeholder in {k}");
    k
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn catalogue_parses_and_formats() {
        assert_eq!(key("state", &[("robot", "r0")]), "tether/r0/state");
        assert_eq!(key("infer", &[("model", "tiny")]), "tether/policy/tiny/infer");
        assert!(catalogue().keys.len() >= 10);
    }
}
