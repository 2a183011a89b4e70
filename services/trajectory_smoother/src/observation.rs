//! Observation assembly for policy requests: the latest JointState and the latest frame of
//! every camera of the description (written by bus callbacks, read by the request worker),
//! packed with the description, prompt and RTC fields into an InferenceRequest.

use crate::config::SmootherConfig;
use crate::limits::CANONICAL_DIM;
use crate::scheduler::RequestSpec;
use std::collections::BTreeMap;
use std::sync::Mutex;
use tether_schemas::{tensor, v1};

#[derive(Default)]
pub struct Latest {
    state: Mutex<Option<v1::JointState>>,
    images: Mutex<BTreeMap<String, v1::Image>>,
    fresh: Mutex<Fresh>,
}

/// Frames per camera stamped after a mark (an episode reset's stamp, same host clock).
#[derive(Default)]
struct Fresh {
    since_ns: i64,
    count: BTreeMap<String, u32>,
}

/// A camera's first frame stamped after a reset can still show the scene before it (it was
/// rendered from a state copied before the reset, then published after); its second was
/// rendered after the first was published, so after the reset.
pub const FRESH_FRAMES: u32 = 2;

impl Latest {
    pub fn set_state(&self, s: v1::JointState) {
        if let Ok(mut g) = self.state.lock() {
            *g = Some(s);
        }
    }

    pub fn set_image(&self, img: v1::Image) {
        if let Ok(mut f) = self.fresh.lock() {
            if img.header.as_ref().is_some_and(|h| h.stamp_ns > f.since_ns) {
                *f.count.entry(img.camera.clone()).or_default() += 1;
            }
        }
        if let Ok(mut g) = self.images.lock() {
            g.insert(img.camera.clone(), img);
        }
    }

    pub fn state(&self) -> Option<v1::JointState> {
        self.state.lock().ok().and_then(|g| g.clone())
    }

    /// Count frames from now on only where they are stamped after `since_ns`.
    pub fn mark(&self, since_ns: i64) {
        if let Ok(mut f) = self.fresh.lock() {
            f.since_ns = since_ns;
            f.count.clear();
        }
    }

    /// Whether every described camera has sent `FRESH_FRAMES` frames since the mark.
    pub fn frames_fresh(&self, desc: &v1::EmbodimentDescription) -> bool {
        match self.fresh.lock() {
            Ok(f) => desc.cameras.iter().all(|c| f.count.get(&c.name).copied().unwrap_or(0) >= FRESH_FRAMES),
            Err(_) => true,
        }
    }

    /// Latest frames in the description's camera order (cameras without a frame yet are
    /// left out; the server reports a missing camera).
    pub fn images(&self, desc: &v1::EmbodimentDescription) -> Vec<v1::Image> {
        let g = match self.images.lock() {
            Ok(g) => g,
            Err(_) => return vec![],
        };
        desc.cameras.iter().filter_map(|c| g.get(&c.name).cloned()).collect()
    }
}

pub fn build_request(
    spec: &RequestSpec,
    cfg: &SmootherConfig,
    desc: &v1::EmbodimentDescription,
    latest: &Latest,
    instruction: &str,
) -> v1::InferenceRequest {
    let rtc = v1::RtcFields {
        method: cfg.method.rtc_method() as i32,
        schedule: v1::RtcSchedule::Exp as i32,
        prefix: Some(tensor::f32_tensor(&[spec.prefix_rows as u32, CANONICAL_DIM], &spec.prefix)),
        prefix_start_step: spec.prefix_start_step,
        delay_steps: spec.delay_steps,
        execution_horizon: spec.execution_horizon,
        beta: 0.0,
    };
    v1::InferenceRequest {
        header: None,
        embodiment: Some(desc.clone()),
        observation: Some(v1::Observation { state: latest.state(), images: latest.images(desc) }),
        step: spec.step,
        prompt: Some(v1::PromptFields {
            embodiment: desc.platform.clone(),
            instruction: instruction.to_string(),
            speed: 0,
            fps: desc.policy_rate_hz.round() as u32,
            camera_view_direction: desc.cameras.first().map(|c| c.view_direction.clone()).unwrap_or_default(),
        }),
        history: vec![],
        rtc: Some(rtc),
        timeout_ms: cfg.policy_timeout_ms,
        episode: spec.episode,
    }
}
