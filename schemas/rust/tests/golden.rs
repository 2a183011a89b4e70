//! Golden vectors (schemas/testdata, written by schemas/golden.py): for every case,
//! decode(binary) equals the JSON value and encode(JSON value) equals the binary exactly.

use prost::Message;
use std::path::PathBuf;
use tether_schemas::v1;

fn check<M>(name: &str, json: &str, bin: &[u8]) -> Result<(), String>
where
    M: Message + Default + serde::Serialize + serde::de::DeserializeOwned,
{
    let decoded = M::decode(bin).map_err(|e| format!("{name}: binary does not decode: {e}"))?;
    let want: serde_json::Value = serde_json::from_str(json).map_err(|e| e.to_string())?;
    let got = serde_json::to_value(&decoded).map_err(|e| e.to_string())?;
    if !json_eq(&got, &want) {
        return Err(format!("{name}: decode(binary) != JSON\n got  {got}\n want {want}"));
    }
    let from_json: M = serde_json::from_str(json).map_err(|e| format!("{name}: JSON: {e}"))?;
    let bytes = from_json.encode_to_vec();
    if bytes != bin {
        return Err(format!("{name}: encode(JSON) differs from binary ({} vs {} bytes)",
                           bytes.len(), bin.len()));
    }
    Ok(())
}

/// JSON equality, except that pbjson writes non-finite floats as `null` where proto3 JSON
/// (and Python) write "NaN"/"Infinity"/"-Infinity"; their bits are checked through the binary
/// comparison instead (encode(JSON) == binary).
fn json_eq(got: &serde_json::Value, want: &serde_json::Value) -> bool {
    use serde_json::Value::*;
    match (got, want) {
        (Null, String(s)) => matches!(s.as_str(), "NaN" | "Infinity" | "-Infinity"),
        (Array(a), Array(b)) => a.len() == b.len() && a.iter().zip(b).all(|(x, y)| json_eq(x, y)),
        (Object(a), Object(b)) => {
            a.len() == b.len() && a.iter().all(|(k, v)| b.get(k).is_some_and(|w| json_eq(v, w)))
        }
        _ => got == want,
    }
}

macro_rules! dispatch {
    ($msg:expr, $case:expr, $json:expr, $bin:expr; $($t:ident),* $(,)?) => {
        match $msg {
            $(stringify!($t) => check::<v1::$t>($case, $json, $bin),)*
            other => Err(format!("{}: no Rust type for message {other}", $case)),
        }
    };
}

#[test]
fn golden_vectors_roundtrip_exactly() {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../testdata");
    let mut cases: Vec<_> = std::fs::read_dir(&dir)
        .expect("schemas/testdata exists")
        .filter_map(|e| {
            let p = e.ok()?.path();
            (p.extension()? == "json").then_some(p)
        })
        .collect();
    cases.sort();
    assert!(cases.len() >= 60, "expected the golden cases, found {}", cases.len());
    let mut failures = vec![];
    for path in &cases {
        let case = path.file_stem().unwrap().to_string_lossy().to_string();
        let msg = case.split('.').next().unwrap().to_string();
        let json = std::fs::read_to_string(path).unwrap();
        let bin = std::fs::read(path.with_extension("binpb")).expect("binary beside JSON");
        let r = dispatch!(msg.as_str(), &case, &json, &bin;
            Header, Tensor, Vec3, Quaternion, Pose, Error,
            JointLimit, ArmSlot, CameraIntrinsics, CameraMount, LinkMount, CameraInfo,
            EmbodimentDescription, JointState, JointCommand, Image,
            PromptFields, Observation, HistoryEntry, RtcFields, InferenceRequest, StageTimings,
            ActionChunk, VlmEncodeRequest, VlmFeatures,
            LoopStats, SmootherStatus, ResetRequest, EpisodeStatus, ObjectPose);
        if let Err(e) = r {
            failures.push(e);
        }
    }
    assert!(failures.is_empty(), "{} golden failures:\n{}", failures.len(), failures.join("\n"));
}
