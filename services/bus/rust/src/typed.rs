//! Typed publish / subscribe / query over Zenoh. Payloads are tagged
//! `application/protobuf;<schema>`; receivers check the tag before decoding and reject a
//! wrong/missing tag or undecodable bytes with a logged error (counted, never a panic).

use crate::errors::BusError;
use prost::{Message, Name};
use std::collections::BTreeMap;
use std::marker::PhantomData;
use std::sync::{Arc, Mutex};
use std::time::{Duration, SystemTime, UNIX_EPOCH};
use tether_schemas::{topics, v1, HasHeader};
use zenoh::bytes::Encoding;
use zenoh::qos::{CongestionControl, Priority};
use zenoh::{Session, Wait};

pub const PROTOBUF: &str = "application/protobuf";

pub fn encoding_of<M: Name>() -> Encoding {
    Encoding::from(format!("{PROTOBUF};{}", M::full_name()))
}

/// Check the schema tag and decode; the error names the key expression and expected schema.
pub fn decode_payload<M: Message + Default + Name>(
    key_expr: &str,
    encoding: Option<&Encoding>,
    payload: &[u8],
) -> Result<M, BusError> {
    let expected = M::full_name();
    let tag = encoding.map(|e| e.to_string()).unwrap_or_default();
    let reject = |reason: String| BusError::Payload {
        key_expr: key_expr.to_string(),
        expected: expected.clone(),
        reason,
    };
    if tag != format!("{PROTOBUF};{expected}") {
        let got = if tag.is_empty() { "(no encoding)".to_string() } else { tag };
        return Err(reject(format!("encoding tag is {got:?}")));
    }
    M::decode(payload).map_err(|e| reject(format!("{} bytes do not decode: {e}", payload.len())))
}

fn now_ns() -> i64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_nanos() as i64).unwrap_or(0)
}

fn priority(name: &str) -> Priority {
    match name {
        "real_time" => Priority::RealTime,
        "interactive_high" => Priority::InteractiveHigh,
        "interactive_low" => Priority::InteractiveLow,
        "data_high" => Priority::DataHigh,
        "data_low" => Priority::DataLow,
        "background" => Priority::Background,
        _ => Priority::Data,
    }
}

fn congestion(name: &str) -> CongestionControl {
    if name == "drop" { CongestionControl::Drop } else { CongestionControl::Block }
}

/// A Zenoh session plus typed helpers.
#[derive(Clone)]
pub struct Bus {
    pub session: Session,
    pub session_id: String,
    pub robot_id: String,
    rejected: Arc<Mutex<BTreeMap<String, u64>>>,
}

impl Bus {
    pub fn open(args: &crate::TransportArgs, robot_id: &str) -> Result<Self, BusError> {
        let conf = args.to_zenoh()?;
        let session = zenoh::open(conf).wait().map_err(|e| BusError::zenoh("(open)", e))?;
        let session_id = format!("{:016x}", now_ns() as u64 ^ (std::process::id() as u64) << 32);
        Ok(Bus { session, session_id, robot_id: robot_id.to_string(), rejected: Default::default() })
    }

    /// Rejected payloads per key expression so far.
    pub fn rejected(&self) -> BTreeMap<String, u64> {
        self.rejected.lock().map(|m| m.clone()).unwrap_or_default()
    }

    pub fn stamp<M: HasHeader>(&self, msg: &mut M, seq: Option<u64>) {
        let (sid, rid) = (self.session_id.clone(), self.robot_id.clone());
        let h = msg.header_mut();
        h.stamp_ns = now_ns();
        if let Some(s) = seq {
            h.seq = s;
        }
        if h.session_id.is_empty() {
            h.session_id = sid;
        }
        if h.robot_id.is_empty() {
            h.robot_id = rid;
        }
    }

    fn reject(rejected: &Mutex<BTreeMap<String, u64>>, e: &BusError) {
        if let (BusError::Payload { key_expr, .. }, Ok(mut m)) = (e, rejected.lock()) {
            let n = m.entry(key_expr.clone()).or_default();
            *n += 1;
            tracing::error!(rejected_so_far = *n, "{e}");
        }
    }

    /// Publisher of `M` on a catalogue topic (`name` from topics.yaml) with its QoS.
    pub fn publisher<M: Message + Name + HasHeader>(
        &self,
        name: &str,
        placeholders: &[(&str, &str)],
    ) -> Result<TypedPublisher<M>, BusError> {
        let t = topics::topic(name);
        let key = topics::key(name, placeholders);
        let publisher = self
            .session
            .declare_publisher(key.clone())
            .encoding(encoding_of::<M>())
            .congestion_control(congestion(&t.congestion))
            .priority(priority(&t.priority))
            .express(t.express)
            .wait()
            .map_err(|e| BusError::zenoh(&key, e))?;
        Ok(TypedPublisher { bus: self.clone(), key, publisher, seq: 0, _m: PhantomData })
    }

    /// Calls `f(msg)` for every valid message on `key`; invalid ones are rejected and counted.
    pub fn subscribe<M, F>(&self, key: &str, f: F) -> Result<zenoh::pubsub::Subscriber<()>, BusError>
    where
        M: Message + Default + Name + 'static,
        F: Fn(M) + Send + Sync + 'static,
    {
        let rejected = self.rejected.clone();
        self.session
            .declare_subscriber(key.to_string())
            .callback(move |sample| {
                let bytes = sample.payload().to_bytes();
                match decode_payload::<M>(sample.key_expr().as_str(), Some(sample.encoding()), &bytes) {
                    Ok(m) => f(m),
                    Err(e) => Bus::reject(&rejected, &e),
                }
            })
            .wait()
            .map_err(|e| BusError::zenoh(key, e))
    }

    /// One query; the first reply decoded as `R`, an Error reply as BusError::Remote.
    pub fn query<Q, R>(&self, key: &str, request: Option<&mut Q>, timeout: Duration) -> Result<R, BusError>
    where
        Q: Message + Name + HasHeader,
        R: Message + Default + Name,
    {
        let mut get = self.session.get(key.to_string()).timeout(timeout);
        if let Some(req) = request {
            self.stamp(req, None);
            get = get.payload(req.encode_to_vec()).encoding(encoding_of::<Q>());
        }
        let replies = get.wait().map_err(|e| BusError::zenoh(key, e))?;
        match replies.recv() {
            Ok(reply) => match reply.result() {
                Ok(s) => decode_payload::<R>(s.key_expr().as_str(), Some(s.encoding()), &s.payload().to_bytes()),
                Err(e) => {
                    let bytes = e.payload().to_bytes();
                    let err: v1::Error = match decode_payload(key, Some(e.encoding()), &bytes) {
                        Ok(err) => err,
                        // Not from a tether queryable: Zenoh itself answers (e.g. a router's
                        // query timeout) with a plain text error.
                        Err(_) => {
                            let text = String::from_utf8_lossy(&bytes).chars().take(200).collect::<String>();
                            if text.to_lowercase().contains("timeout") {
                                return Err(BusError::Timeout {
                                    key_expr: key.to_string(),
                                    timeout_ms: timeout.as_millis() as u64,
                                });
                            }
                            v1::Error {
                                code: v1::ErrorCode::Unavailable as i32,
                                message: format!("zenoh: {text}"),
                                ..Default::default()
                            }
                        }
                    };
                    Err(BusError::Remote {
                        key_expr: key.to_string(),
                        code: v1::ErrorCode::try_from(err.code)
                            .map(|c| c.as_str_name().to_string())
                            .unwrap_or_else(|_| err.code.to_string()),
                        message: err.message,
                    })
                }
            },
            Err(_) => Err(BusError::Timeout { key_expr: key.to_string(), timeout_ms: timeout.as_millis() as u64 }),
        }
    }

    /// Serve `handler(request) -> Result<reply, (code, message)>`; bad requests get an Error.
    pub fn queryable<Q, R, F>(&self, key: &str, handler: F) -> Result<zenoh::query::Queryable<()>, BusError>
    where
        Q: Message + Default + Name + 'static,
        R: Message + Name + HasHeader + 'static,
        F: Fn(Q) -> Result<R, (v1::ErrorCode, String)> + Send + Sync + 'static,
    {
        let bus = self.clone();
        let k = key.to_string();
        self.session
            .declare_queryable(key.to_string())
            .callback(move |query| {
                let payload = query.payload().map(|p| p.to_bytes().to_vec()).unwrap_or_default();
                let result = decode_payload::<Q>(&k, query.encoding(), &payload)
                    .map_err(|e| {
                        Bus::reject(&bus.rejected, &e);
                        let code = match &e {
                            BusError::Payload { reason, .. } if reason.starts_with("encoding tag") => {
                                v1::ErrorCode::BadSchema
                            }
                            _ => v1::ErrorCode::Undecodable,
                        };
                        (code, e.to_string())
                    })
                    .and_then(&handler);
                let sent = match result {
                    Ok(mut reply) => {
                        bus.stamp(&mut reply, None);
                        query.reply(k.clone(), reply.encode_to_vec()).encoding(encoding_of::<R>()).wait()
                    }
                    Err((code, message)) => {
                        let mut err = v1::Error {
                            code: code as i32,
                            message,
                            key_expr: k.clone(),
                            expected_schema: Q::full_name(),
                            ..Default::default()
                        };
                        bus.stamp(&mut err, None);
                        query.reply_err(err.encode_to_vec()).encoding(encoding_of::<v1::Error>()).wait()
                    }
                };
                if let Err(e) = sent {
                    tracing::warn!("reply on {k} failed: {e}");
                }
            })
            .wait()
            .map_err(|e| BusError::zenoh(key, e))
    }

    pub fn liveliness_token(&self, service: &str) -> Result<zenoh::liveliness::LivelinessToken, BusError> {
        let key = topics::key("alive", &[("service", service), ("id", &self.session_id)]);
        self.session.liveliness().declare_token(key.clone()).wait().map_err(|e| BusError::zenoh(&key, e))
    }
}

/// Publishes one message type on one key; fills header seq/stamp/session id.
pub struct TypedPublisher<M> {
    bus: Bus,
    pub key: String,
    publisher: zenoh::pubsub::Publisher<'static>,
    seq: u64,
    _m: PhantomData<M>,
}

impl<M: Message + Name + HasHeader> TypedPublisher<M> {
    pub fn put(&mut self, msg: &mut M) -> Result<(), BusError> {
        self.bus.stamp(msg, Some(self.seq));
        self.seq += 1;
        self.publisher.put(msg.encode_to_vec()).wait().map_err(|e| BusError::zenoh(&self.key, e))
    }
}
