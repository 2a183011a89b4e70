//! The running smoother: bus wiring around the control core. Threads:
//! - control (this module's loop): sleep+spin at the control rate, drains the inbox, ticks the
//!   core, publishes the setpoint; never waits on the network;
//! - request worker: assembles the observation and queries the policy with a deadline, so a
//!   dead server only ever delays chunks, never the control loop;
//! - publisher: status (10 Hz) and re-published accepted chunks, off the control thread;
//! - zenoh's own callback threads fill `Latest` and the inbox (scripted chunks, episode
//!   resets).

use crate::clock::Pacer;
use crate::config::{SmootherConfig, Source};
use crate::core::Core;
use crate::limits::Limits;
use crate::observation::{build_request, Latest};
use crate::scheduler::RequestSpec;
use crate::status::status;
use anyhow::{bail, Context, Result};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{self, Receiver, Sender};
use std::sync::Arc;
use std::time::{Duration, Instant};
use tether_bus::{Bus, TransportArgs};
use tether_schemas::{topics, v1};

/// Something for the control loop.
pub enum Event {
    Chunk { msg: Box<v1::ActionChunk>, sent_step: Option<u64> },
    Failed { sent_step: u64, error: String },
    /// The gateway reset the episode (`episode/started`): re-anchor at `position`, the state
    /// measured right after the reset; `stamp_ns` is the announcement's (gateway clock).
    Reset { position: Vec<f64>, stamp_ns: i64, episode: u64, seed: u64, robot_id: String },
}

/// Something for the publisher thread.
enum Outgoing {
    Status(Box<v1::SmootherStatus>),
    Chunk(Box<v1::ActionChunk>),
}

/// Control ticks between status messages at 500 Hz -> 10 Hz.
const STATUS_PERIOD_S: f64 = 0.1;
/// The safe stop gives up braking after this long (the arm is then at rest in practice).
const STOP_TIMEOUT_S: f64 = 5.0;
/// After a re-anchor the next request waits for post-reset camera frames at most this long
/// (a camera that stopped sending must not stop the policy for good).
const FRESH_FRAMES_TIMEOUT_S: f64 = 1.0;

/// The largest difference between two joint vectors (infinite when their lengths differ).
fn max_abs_diff(a: &[f64], b: &[f64]) -> f64 {
    if a.len() != b.len() {
        return f64::INFINITY;
    }
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max)
}

fn describe(bus: &Bus, robot: &str, retries: u32) -> Result<v1::EmbodimentDescription> {
    let key = topics::key("describe", &[("robot", robot)]);
    let mut last = None;
    for attempt in 0..=retries {
        match bus.query::<v1::ResetRequest, v1::EmbodimentDescription>(&key, None, Duration::from_secs(1)) {
            Ok(d) => return Ok(d),
            Err(e) => {
                tracing::info!(attempt, "describe on {key} not answered yet: {e}");
                last = Some(e);
                std::thread::sleep(Duration::from_millis(500));
            }
        }
    }
    Err(last.map(anyhow::Error::from).unwrap_or_else(|| anyhow::anyhow!("no reply")))
        .with_context(|| format!("querying {key} ({retries} retries)"))
}

fn wait_state(latest: &Latest, n: usize, timeout: Duration) -> Result<Vec<f64>> {
    let t0 = Instant::now();
    while t0.elapsed() < timeout {
        if let Some(s) = latest.state() {
            if s.position.len() == n && s.position.iter().all(|x| x.is_finite()) {
                return Ok(s.position);
            }
            tracing::warn!("joint state has {} positions, description {n} joints", s.position.len());
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    bail!("no valid joint state within {timeout:?}")
}

fn spawn_signal_watch(stop: Arc<AtomicBool>) -> Result<()> {
    use tokio::signal::unix::{signal, SignalKind};
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build()?;
    let (mut int, mut term) = {
        let _g = rt.enter();
        (signal(SignalKind::interrupt())?, signal(SignalKind::terminate())?)
    };
    std::thread::Builder::new().name("signals".into()).spawn(move || {
        rt.block_on(async {
            tokio::select! { _ = int.recv() => {}, _ = term.recv() => {} }
        });
        tracing::info!("stop requested: decelerating to a hold");
        stop.store(true, Ordering::SeqCst);
    })?;
    Ok(())
}

fn spawn_worker(
    bus: Bus,
    cfg: SmootherConfig,
    desc: v1::EmbodimentDescription,
    latest: Arc<Latest>,
    requests: Receiver<RequestSpec>,
    inbox: Sender<Event>,
) -> Result<()> {
    let key = topics::key("infer", &[("model", &cfg.model)]);
    let mut copy = bus.publisher::<v1::InferenceRequest>("request", &[("robot", &cfg.robot_id)])?;
    let status_key = topics::key("episode_status", &[("robot", &cfg.robot_id)]);
    std::thread::Builder::new().name("request".into()).spawn(move || {
        let mut instruction = cfg.instruction.clone();
        for spec in requests {
            if cfg.instruction.is_empty() {
                follow_episode_instruction(&bus, &status_key, &mut instruction);
            }
            let mut req = build_request(&spec, &cfg, &desc, &latest, &instruction);
            let timeout = Duration::from_millis(cfg.policy_timeout_ms as u64);
            // The copy goes out first so that its stamp is the send time: recorders and the
            // demo measure request -> chunk latency on the robot's own clock from it.
            if let Err(e) = copy.put(&mut req) {
                tracing::debug!("request copy not published: {e}");
            }
            let r = bus.query::<v1::InferenceRequest, v1::ActionChunk>(&key, Some(&mut req), timeout);
            let ev = match r {
                Ok(chunk) => Event::Chunk { msg: Box::new(chunk), sent_step: Some(spec.step) },
                Err(e) => Event::Failed { sent_step: spec.step, error: e.to_string() },
            };
            if inbox.send(ev).is_err() {
                break; // control loop gone
            }
        }
    })?;
    Ok(())
}

/// Without `--instruction`, the prompt says what the robot's current episode asks for: the
/// gateway's episode/status (a reset changes it). Asked before every request, so the first
/// request after a reset already carries the new task; a gateway that does not answer keeps
/// the last instruction.
fn follow_episode_instruction(bus: &Bus, key: &str, instruction: &mut String) {
    match bus.query::<v1::ResetRequest, v1::EpisodeStatus>(key, None, Duration::from_millis(300)) {
        Ok(st) if !st.instruction.is_empty() && st.instruction != *instruction => {
            tracing::info!(instruction = %st.instruction, seed = st.seed, "instruction from the episode");
            *instruction = st.instruction;
        }
        Ok(_) => {}
        Err(e) => tracing::debug!("episode status not available ({e}); instruction unchanged"),
    }
}

fn spawn_publisher(bus: &Bus, robot: &str, out: Receiver<Outgoing>) -> Result<()> {
    let r = [("robot", robot)];
    let mut status_pub = bus.publisher::<v1::SmootherStatus>("status", &r)?;
    let mut chunk_pub = bus.publisher::<v1::ActionChunk>("chunk", &r)?;
    std::thread::Builder::new().name("publisher".into()).spawn(move || {
        for o in out {
            let res = match o {
                Outgoing::Status(mut s) => status_pub.put(&mut s),
                Outgoing::Chunk(mut c) => chunk_pub.put(&mut c),
            };
            if let Err(e) = res {
                tracing::warn!("publish failed: {e}");
            }
        }
    })?;
    Ok(())
}

pub fn run(cfg: SmootherConfig, transport: &TransportArgs) -> Result<()> {
    cfg.validate()?;
    let robot = cfg.robot_id.clone();
    let r = [("robot", robot.as_str())];
    let bus = Bus::open(transport, &robot).context("opening the zenoh session")?;
    let stop = Arc::new(AtomicBool::new(false));
    spawn_signal_watch(stop.clone()).context("installing SIGINT/SIGTERM handlers")?;

    let desc = describe(&bus, &robot, cfg.describe_retries)?;
    let limits = Limits::from_description(&desc).context("joint limits of the description")?;
    if !(desc.policy_rate_hz.is_finite() && desc.policy_rate_hz > 0.0) {
        bail!("description policy_rate_hz = {} must be > 0", desc.policy_rate_hz);
    }
    let _token = bus.liveliness_token("smoother")?;
    tracing::info!(platform = %desc.platform, joints = limits.dof(), policy_rate_hz = desc.policy_rate_hz,
        control_rate_hz = cfg.control_rate_hz, source = ?cfg.source, method = ?cfg.method, "described");

    let latest = Arc::new(Latest::default());
    let l = latest.clone();
    let _state_sub = bus.subscribe::<v1::JointState, _>(&topics::key("state", &r), move |m| l.set_state(m))?;
    let mut _subs = vec![];
    let (inbox_tx, inbox) = mpsc::channel::<Event>();
    let (req_tx, req_rx) = mpsc::channel::<RequestSpec>();
    match cfg.source {
        Source::Policy => {
            for cam in &desc.cameras {
                let l = latest.clone();
                let key = topics::key("camera", &[("robot", &robot), ("camera", &cam.name)]);
                _subs.push(bus.subscribe::<v1::Image, _>(&key, move |m| l.set_image(m))?);
            }
            spawn_worker(bus.clone(), cfg.clone(), desc.clone(), latest.clone(), req_rx, inbox_tx.clone())?;
        }
        Source::Scripted => {
            let tx = inbox_tx.clone();
            _subs.push(bus.subscribe::<v1::ActionChunk, _>(&topics::key("scripted_chunk", &r), move |m| {
                let _ = tx.send(Event::Chunk { msg: Box::new(m), sent_step: None });
            })?);
        }
    }
    let tx = inbox_tx.clone();
    _subs.push(bus.subscribe::<v1::EpisodeStatus, _>(&topics::key("episode_started", &r), move |m| {
        let position = m.state.map(|s| s.position).unwrap_or_default();
        let (stamp_ns, robot_id) = m.header.map(|h| (h.stamp_ns, h.robot_id)).unwrap_or_default();
        let _ = tx.send(Event::Reset { position, stamp_ns, episode: m.episode, seed: m.seed, robot_id });
    })?);
    let q0 = wait_state(&latest, limits.dof(), Duration::from_secs(10))?;
    let (out_tx, out_rx) = mpsc::channel::<Outgoing>();
    spawn_publisher(&bus, &robot, out_rx)?;
    let cmd_pub = bus.publisher::<v1::JointCommand>("command", &r)?;
    let core = Core::new(cfg.clone(), limits, desc.policy_rate_hz, &q0);

    let control = std::thread::Builder::new().name("control".into()).spawn(move || {
        let io = LoopIo { cmd_pub, inbox, requests: req_tx, out: out_tx, latest, desc };
        control_loop(core, cfg, io, stop)
    })?;
    let final_status = control.join().map_err(|_| anyhow::anyhow!("control thread panicked"))??;
    // Publish the final STOPPED status from here, synchronously, so it leaves before exit.
    let mut p = bus.publisher::<v1::SmootherStatus>("status", &r)?;
    let mut s = final_status;
    for _ in 0..3 {
        p.put(&mut s)?;
        std::thread::sleep(Duration::from_millis(30));
    }
    tracing::info!(violations = s.limit_violations, "stopped");
    Ok(())
}

/// What the control loop talks to.
struct LoopIo {
    cmd_pub: tether_bus::TypedPublisher<v1::JointCommand>,
    inbox: Receiver<Event>,
    requests: Sender<RequestSpec>,
    out: Sender<Outgoing>,
    latest: Arc<Latest>,
    desc: v1::EmbodimentDescription,
}

fn control_loop(mut core: Core, cfg: SmootherConfig, io: LoopIo, stop: Arc<AtomicBool>) -> Result<v1::SmootherStatus> {
    let LoopIo { mut cmd_pub, inbox, requests, out, latest, desc } = io;
    match crate::clock::set_realtime(cfg.rt_priority) {
        Ok(()) => tracing::info!(priority = cfg.rt_priority, "control thread scheduling"),
        Err(e) => tracing::warn!(priority = cfg.rt_priority, "no SCHED_FIFO ({e}); normal scheduling"),
    }
    let mut pacer = Pacer::new(cfg.control_rate_hz, cfg.spin_us);
    let status_every = ((cfg.control_rate_hz * STATUS_PERIOD_S).round() as u64).max(1);
    let want_requests = cfg.source == Source::Policy;
    let robot = cfg.robot_id.clone();
    let mut stop_started: Option<Instant> = None;
    let mut cmd = v1::JointCommand::default();
    // Since a re-anchor, until every camera has a post-reset frame: no request, so that the
    // first chunk of the new episode is computed from the new scene.
    let mut frames_wait: Option<Instant> = None;
    loop {
        pacer.wait();
        while let Ok(ev) = inbox.try_recv() {
            match ev {
                Event::Chunk { msg, sent_step } => {
                    if let Ok(crate::chunk::Offer::Switched { .. } | crate::chunk::Offer::Pending) =
                        core.offer(&msg, sent_step)
                    {
                        let _ = out.send(Outgoing::Chunk(msg));
                    }
                }
                Event::Failed { sent_step, error } => core.request_failed(sent_step, error),
                Event::Reset { position, stamp_ns, episode, seed, robot_id } => {
                    // The key is this robot's, but the header names the gateway that reset: a
                    // message from another robot's gateway must not move this one's setpoint.
                    if !robot_id.is_empty() && robot_id != robot {
                        tracing::error!(episode, seed, announced_by = %robot_id,
                            "episode reset not followed: announced by robot {robot_id}, this smoother drives {robot}");
                        continue;
                    }
                    // Re-anchored at the state the gateway measured right after the reset, not
                    // at the latest state heard here: until the smoother hears the reset the arm
                    // gets the old setpoints and moves back towards them (waiting for a measured
                    // state to agree refused 4 of 16 demo resets, session 34).
                    let measured = latest.state().map(|s| s.position).unwrap_or_default();
                    match core.reanchor(&position) {
                        Ok(()) => {
                            tracing::info!(episode, seed, policy_step = core.policy_step(),
                                announced_vs_latest = max_abs_diff(&position, &measured),
                                "episode reset: re-anchored at the measured state");
                            latest.mark(stamp_ns);
                            frames_wait = (want_requests && !desc.cameras.is_empty()).then(Instant::now);
                        }
                        Err(e) => tracing::error!(episode, seed, "episode reset not followed: {e}"),
                    }
                }
            }
        }
        if let Some(t0) = frames_wait {
            if latest.frames_fresh(&desc) {
                frames_wait = None;
            } else if t0.elapsed().as_secs_f64() > FRESH_FRAMES_TIMEOUT_S {
                tracing::warn!("no post-reset frame from every camera in {FRESH_FRAMES_TIMEOUT_S} s; requesting anyway");
                frames_wait = None;
            }
        }
        if stop.load(Ordering::Relaxed) && stop_started.is_none() {
            core.begin_stop();
            stop_started = Some(Instant::now());
        }
        if let Some(spec) = core.tick(want_requests && frames_wait.is_none()) {
            if requests.send(spec).is_err() {
                tracing::error!("request worker gone");
            }
        }
        cmd.position.clone_from(&core.stream.pos);
        cmd.velocity.clone_from(&core.stream.vel);
        cmd.acceleration.clone_from(&core.stream.acc);
        cmd.tick = pacer.ticks;
        if let Err(e) = cmd_pub.put(&mut cmd) {
            tracing::warn!("command not published: {e}");
        }
        let done = core.is_stopped() || stop_started.is_some_and(|t| t.elapsed().as_secs_f64() > STOP_TIMEOUT_S);
        if done {
            return Ok(status(&core, &pacer, v1::SmootherState::Stopped));
        }
        if pacer.ticks % status_every == 0 {
            let _ = out.send(Outgoing::Status(Box::new(status(&core, &pacer, core.state()))));
        }
    }
}
