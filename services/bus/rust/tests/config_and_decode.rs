//! TransportArgs never multicasts; decode_payload rejects wrong tags and bad bytes with
//! errors naming the key expression and expected schema.

use prost::Message;
use tether_bus::{decode_payload, encoding_of, BusError, TransportArgs};
use tether_schemas::v1;
use zenoh::bytes::Encoding;

fn args(connect: &[&str]) -> TransportArgs {
    TransportArgs {
        mode: "peer".into(),
        connect: connect.iter().map(|s| s.to_string()).collect(),
        ..Default::default()
    }
}

#[test]
fn multicast_is_always_off() {
    let conf = args(&["tcp/127.0.0.1:7447"]).to_zenoh().expect("valid");
    assert_eq!(conf.get_json("scouting/multicast/enabled").unwrap(), "false");
    assert_eq!(conf.get_json("listen/endpoints").unwrap().replace(' ', ""), "[]");
}

#[test]
fn config_file_enabling_multicast_is_rejected() {
    let dir = std::env::temp_dir().join(format!("tether-bus-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let f = dir.join("z.json5");
    std::fs::write(&f, "{ scouting: { multicast: { enabled: true } } }").unwrap();
    let a = TransportArgs { config: Some(f.display().to_string()), ..args(&[]) };
    let err = a.to_zenoh().unwrap_err().to_string();
    assert!(err.contains("multicast"), "{err}");
    let bad_mode = TransportArgs { mode: "broker".into(), ..args(&[]) };
    assert!(bad_mode.to_zenoh().unwrap_err().to_string().contains("--mode"));
    assert!(args(&["127.0.0.1:1"]).to_zenoh().is_err());
}

#[test]
fn decode_rejects_wrong_tag_missing_tag_and_bad_bytes() {
    let good = v1::JointState { position: vec![1.0, 2.0], ..Default::default() }.encode_to_vec();
    let key = "tether/r0/state";
    let ok: v1::JointState = decode_payload(key, Some(&encoding_of::<v1::JointState>()), &good).unwrap();
    assert_eq!(ok.position, vec![1.0, 2.0]);

    let wrong = decode_payload::<v1::JointState>(key, Some(&encoding_of::<v1::JointCommand>()), &good);
    let none = decode_payload::<v1::JointState>(key, None, &good);
    let json = decode_payload::<v1::JointState>(key, Some(&Encoding::APPLICATION_JSON), &good);
    let cut = decode_payload::<v1::JointState>(key, Some(&encoding_of::<v1::JointState>()), &good[..good.len() - 3]);
    for r in [wrong, none, json, cut] {
        match r {
            Err(BusError::Payload { key_expr, expected, .. }) => {
                assert_eq!(key_expr, key);
                assert_eq!(expected, "tether.v1.JointState");
            }
            other => panic!("expected a payload rejection, got {other:?}"),
        }
    }
}
