//! `serve --mqtt URL`: on-line identification over an MQTT broker.
//!
//! The service subscribes to `PREFIX/in/+/+`. A stream is a stream id (one topic level) and
//! three topics under it: `PREFIX/in/ID/start` takes the WebSocket's start message (JSON),
//! `PREFIX/in/ID/json` blocks of samples as JSON arrays and `PREFIX/in/ID/f32` blocks as
//! little-endian f32, both interleaved by channel as on the WebSocket. What the WebSocket
//! sends back is published to `PREFIX/out/ID/TYPE` (TYPE the message's `type`: `ready`,
//! `estimate`, `identification`, `valve_command`, `not_identified`, `contact_lost`,
//! `contact_regained`, `impact_ended`), the same JSON; a refused start or block goes to
//! `PREFIX/out/ID/error` as a problem, and the stream waits for a new start. Every stream
//! decides through the library's door exactly as the WebSocket's ([`super::stream::decide`]),
//! so the answers are the same and recorded alike (door `mqtt`, route the stream's topic).
//!
//! QoS: the service subscribes at 1 (a publisher's QoS 1 start message is delivered at least
//! once; blocks keep the QoS they were published with, 0 recommended: a block re-sent late is
//! worse than a block lost). Decisions, valve commands and errors are published at QoS 1 (at
//! least once: the valve command's id makes a duplicate harmless), estimates and contact
//! events at 0 (the next estimate supersedes them).
//!
//! TLS: `mqtts://` connects through rustls (ring provider), the broker's certificate checked
//! against the CA the CLI read (`--mqtt-ca`, else the system's bundle) and its name against the
//! URL's host; a client certificate is shown when given (`--mqtt-cert`, `--mqtt-key`). A
//! handshake that fails is a connection error like any other (logged with its cause, counted
//! as `connection_errors` and `tls_errors`), retried with the same backoff.
//!
//! The broker going away does not stop the service: the event loop reconnects with
//! exponential backoff (100 ms doubling to 5 s) and subscribes again; streams keep their
//! state while it does, and a publisher that re-publishes its start message (retained) starts
//! afresh. Each stream runs on its own task behind a bounded queue (the event loop waits for
//! room: no block is dropped on the way in); publishing never waits (a full request queue
//! drops the message and counts it).

use std::collections::HashMap;
use std::sync::Arc;
use std::time::{Duration, Instant};

use bytes::Bytes;
use rumqttc::{AsyncClient, ConnectionError, Event, MqttOptions, Packet, QoS};
use tokio::sync::mpsc;

use super::error::ApiError;
use super::stream::{decide, default_stream_id, message_json, IDLE_TIMEOUT, MAX_FRAME_BYTES};
use super::AppState;
use crate::ingest::frames;
use crate::record::Door;
use crate::service::stream::{Origin, Step, StreamSession, StreamStart};

/// Blocks queued for one stream before the event loop waits.
const QUEUE_BLOCKS: usize = 256;
/// Messages the client queues for the broker before publishing drops.
const REQUEST_QUEUE: usize = 8192;
/// The largest packet the client reads; payloads over [`MAX_FRAME_BYTES`] are refused.
const MAX_PACKET_BYTES: usize = 16 << 20;
/// The longest stream id (one topic level).
const MAX_STREAM_ID: usize = 128;

/// How to reach the broker and which topics to use.
#[derive(Debug, Clone)]
pub struct MqttConfig {
    /// Broker host.
    pub host: String,
    /// Broker port (1883).
    pub port: u16,
    /// User name, if the broker asks one.
    pub user: Option<String>,
    /// Password.
    pub password: Option<String>,
    /// The service's client id.
    pub client_id: String,
    /// First topic level(s) of every topic (`impactometer`).
    pub prefix: String,
    /// MQTT keep-alive.
    pub keep_alive: Duration,
    /// `mqtts://`: the connection is TLS, with [`Self::tls`].
    pub secure: bool,
    /// The TLS client (trusted CA, client certificate), built by the CLI from its files.
    pub tls: Option<Arc<rustls::ClientConfig>>,
}

impl MqttConfig {
    /// `mqtt://[user[:password]@]host[:port]` (`tcp://` too, port 1883) or `mqtts://` (`ssl://`,
    /// port 8883: TLS, [`Self::tls`] to be set).
    pub fn parse(url: &str) -> Result<Self, String> {
        let bad = |why: &str| format!("--mqtt {url}: {why}");
        let (secure, rest) = match url.split_once("://") {
            Some(("mqtt" | "tcp", rest)) => (false, rest),
            Some(("mqtts" | "ssl", rest)) => (true, rest),
            _ => {
                return Err(bad(
                    "accepted mqtt://[user[:password]@]host[:port] or mqtts://... (TLS)",
                ))
            }
        };
        let rest = rest.trim_end_matches('/');
        let (auth, hostport) = match rest.rsplit_once('@') {
            Some((a, h)) => (Some(a), h),
            None => (None, rest),
        };
        let (host, port) = match hostport.rsplit_once(':') {
            Some((h, p)) => (
                h,
                p.parse::<u16>()
                    .map_err(|_| bad("the port is not a number in [0, 65535]"))?,
            ),
            None => (hostport, if secure { 8883 } else { 1883 }),
        };
        if host.is_empty() || host.contains('/') {
            return Err(bad("no host"));
        }
        let (user, password) = match auth {
            None => (None, None),
            Some(a) => match a.split_once(':') {
                Some((u, p)) => (Some(u.to_string()), Some(p.to_string())),
                None => (Some(a.to_string()), None),
            },
        };
        Ok(MqttConfig {
            host: host.trim_matches(['[', ']']).to_string(),
            port,
            user,
            password,
            client_id: format!("impactometer-{}", std::process::id()),
            prefix: "impactometer".into(),
            keep_alive: Duration::from_secs(5),
            secure,
            tls: None,
        })
    }

    fn options(&self) -> MqttOptions {
        let mut o = MqttOptions::new(self.client_id.clone(), self.host.clone(), self.port);
        o.set_keep_alive(self.keep_alive);
        o.set_clean_session(true);
        // A packet over the client's limit drops the connection: take up to 16 MiB and refuse
        // payloads over 1 MiB one by one (the broker's own limit is the guard beyond).
        o.set_max_packet_size(MAX_PACKET_BYTES, MAX_FRAME_BYTES + 4096);
        if let Some(u) = &self.user {
            o.set_credentials(u.clone(), self.password.clone().unwrap_or_default());
        }
        if let (true, Some(tls)) = (self.secure, &self.tls) {
            o.set_transport(rumqttc::Transport::tls_with_config(
                rumqttc::TlsConfiguration::Rustls(tls.clone()),
            ));
        }
        o
    }
}

/// The TLS cause of a lost or refused connection, if TLS is the cause (an unknown CA, a name
/// the certificate does not carry, the broker's alert that a client certificate is required,
/// which comes on the first read after the handshake): the rustls error anywhere in the chain.
fn tls_cause(e: &ConnectionError) -> Option<String> {
    let mut at: Option<&(dyn std::error::Error + 'static)> = Some(e);
    while let Some(x) = at {
        if let Some(t) = x.downcast_ref::<rustls::Error>() {
            return Some(t.to_string());
        }
        if let Some(t) = x
            .downcast_ref::<std::io::Error>()
            .and_then(super::tls::cause)
        {
            return Some(t.to_string());
        }
        at = x.source();
    }
    match e {
        ConnectionError::Tls(t) => Some(t.to_string()),
        _ => None,
    }
}

/// What a topic under `PREFIX/in/` carries.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Kind {
    Start,
    Json,
    F32,
}

/// The stream id and kind of an inbound topic, if it is one.
fn inbound<'a>(prefix: &str, topic: &'a str) -> Option<(&'a str, Kind)> {
    let rest = topic.strip_prefix(prefix)?.strip_prefix("/in/")?;
    let (id, kind) = rest.split_once('/')?;
    let kind = match kind {
        "start" => Kind::Start,
        "json" => Kind::Json,
        "f32" => Kind::F32,
        _ => return None,
    };
    (!id.is_empty() && id.len() <= MAX_STREAM_ID).then_some((id, kind))
}

/// The QoS of an outbound message type (see the module docs).
fn qos_of(type_: &str) -> QoS {
    match type_ {
        "estimate" | "contact_lost" | "contact_regained" => QoS::AtMostOnce,
        _ => QoS::AtLeastOnce,
    }
}

/// Publishes the service's messages of one stream.
#[derive(Clone)]
struct Out {
    client: AsyncClient,
    base: String,
    state: Arc<AppState>,
}

impl Out {
    fn send(&self, m: &serde_json::Value) {
        let t = m["type"].as_str().unwrap_or("error");
        let topic = format!("{}/{t}", self.base);
        if self
            .client
            .try_publish(topic, qos_of(t), false, m.to_string().into_bytes())
            .is_err()
        {
            self.state.metrics.mqtt("dropped_out");
        }
    }

    fn error(&self, detail: String) {
        let p = ApiError::malformed(detail).problem();
        self.send(&serde_json::json!({"type": "error", "problem": p}));
    }
}

/// Runs the broker entrance until the server stops: connects, subscribes, reconnects.
pub async fn run(state: Arc<AppState>, config: MqttConfig) {
    if config.secure && config.tls.is_none() {
        state.metrics.mqtt("tls_errors");
        tracing::error!(host = %config.host, "mqtts:// without a TLS configuration: the broker entrance does not start");
        return;
    }
    let (client, mut events) = AsyncClient::new(config.options(), REQUEST_QUEUE);
    // Small messages that matter now: no Nagle delay on the decisions.
    let mut net = rumqttc::NetworkOptions::new();
    net.set_tcp_nodelay(true);
    net.set_connection_timeout(5);
    events.set_network_options(net);
    let filter = format!("{}/in/+/+", config.prefix);
    let mut streams: HashMap<String, mpsc::Sender<(Kind, Bytes, Instant)>> = HashMap::new();
    let mut stopping = Box::pin(state.stopping());
    let mut backoff = Duration::from_millis(100);
    loop {
        let event = tokio::select! {
            e = events.poll() => e,
            _ = &mut stopping => break,
        };
        match event {
            Ok(Event::Incoming(Packet::ConnAck(_))) => {
                tracing::info!(host = %config.host, port = config.port, topics = %filter, "MQTT broker connected");
                state.metrics.mqtt("connected");
                backoff = Duration::from_millis(100);
                if let Err(e) = client.try_subscribe(filter.clone(), QoS::AtLeastOnce) {
                    tracing::warn!(error = %e, "MQTT subscribe not queued");
                }
            }
            Ok(Event::Incoming(Packet::Publish(p))) => {
                let arrived = Instant::now();
                let Some((id, kind)) = inbound(&config.prefix, &p.topic) else {
                    continue;
                };
                let tx = match streams.get(id).filter(|tx| !tx.is_closed()) {
                    Some(tx) => tx.clone(),
                    None => {
                        let out = Out {
                            client: client.clone(),
                            base: format!("{}/out/{id}", config.prefix),
                            state: state.clone(),
                        };
                        let Some(slot) = state.try_stream_slot() else {
                            // Said once per start message, not once per block.
                            if kind == Kind::Start {
                                state.metrics.shed("stream");
                                out.error(format!(
                                    "the server has {} streams open, as many as it accepts",
                                    state.config.max_streams
                                ));
                            }
                            continue;
                        };
                        let (tx, rx) = mpsc::channel(QUEUE_BLOCKS);
                        let topic = format!("{}/in/{id}", config.prefix);
                        let st = state.clone();
                        let id = id.to_string();
                        streams.retain(|_, tx| !tx.is_closed());
                        streams.insert(id.clone(), tx.clone());
                        tokio::spawn(async move {
                            one_stream(st, out, id, topic, rx).await;
                            drop(slot);
                            super::memory::release_freed();
                        });
                        tx
                    }
                };
                // Wait for room: the stream is behind, not broken.
                let _ = tx.send((kind, p.payload, arrived)).await;
            }
            Ok(_) => {}
            Err(e) => {
                state.metrics.mqtt("connection_errors");
                if let Some(why) = tls_cause(&e) {
                    state.metrics.mqtt("tls_errors");
                    tracing::warn!(error = %e, tls = %why, retry_in_ms = backoff.as_millis() as u64, "MQTT broker: TLS failed");
                } else {
                    tracing::warn!(error = %e, retry_in_ms = backoff.as_millis() as u64, "MQTT broker connection lost");
                }
                tokio::select! {
                    _ = tokio::time::sleep(backoff) => {}
                    _ = &mut stopping => break,
                }
                backoff = (backoff * 2).min(Duration::from_secs(5));
            }
        }
    }
    let _ = client.try_disconnect();
}

/// One stream's task: start messages open (or restart) the session, blocks feed it, its
/// messages are published; it ends after [`IDLE_TIMEOUT`] without a message.
async fn one_stream(
    state: Arc<AppState>,
    out: Out,
    id: String,
    topic: String,
    mut rx: mpsc::Receiver<(Kind, Bytes, Instant)>,
) {
    let mut session: Option<StreamSession> = None;
    let mut values: Vec<f64> = Vec::new();
    let mut steps: Vec<Step> = Vec::new();
    let mut told = false;
    while let Ok(Some((kind, payload, arrived))) =
        tokio::time::timeout(IDLE_TIMEOUT, rx.recv()).await
    {
        if payload.len() > MAX_FRAME_BYTES {
            out.error(format!(
                "a message of {} bytes: accepted at most {MAX_FRAME_BYTES}",
                payload.len()
            ));
            session = None;
            told = true;
            continue;
        }
        if kind == Kind::Start && payload.is_empty() {
            // The retained start cleared: the stream is over.
            session = None;
            told = true;
            continue;
        }
        if kind == Kind::Start {
            session = open(&state, &out, &id, &topic, &payload);
            told = false;
            continue;
        }
        let Some(s) = session.as_mut() else {
            if !told {
                out.error(format!(
                    "no start message: publish it to {topic}/start (retained) before the blocks"
                ));
                told = true;
            }
            continue;
        };
        values.clear();
        let decoded = match kind {
            Kind::Json => std::str::from_utf8(&payload)
                .map_err(|_| "a JSON block is not UTF-8".to_string())
                .and_then(|t| frames::decode_text(t, s.channels(), &mut values).map_err(|e| e.0)),
            _ => frames::decode_binary(&payload, s.channels(), &mut values).map_err(|e| e.0),
        };
        if let Err(e) = decoded {
            // As the WebSocket closes on a bad frame: the stream ends, a new start opens it.
            out.error(e);
            session = None;
            told = true;
            continue;
        }
        s.push(&values, &mut steps);
        for step in steps.drain(..) {
            let ms = match step {
                Step::Send(m) => vec![message_json(&m)],
                Step::Decide(p) => decide(&state, p).await,
            };
            for m in ms {
                out.send(&m);
                if m["type"] == "identification" {
                    let lag = arrived.elapsed().as_secs_f64();
                    state.metrics.decision_latency("mqtt", lag);
                }
            }
        }
    }
}

/// The session a start message opens, its `ready` published; `None` (and the problem
/// published) when it is refused.
fn open(
    state: &Arc<AppState>,
    out: &Out,
    id: &str,
    topic: &str,
    payload: &[u8],
) -> Option<StreamSession> {
    let mut start: StreamStart = match serde_json::from_slice(payload) {
        Ok(s) => s,
        Err(e) => {
            out.error(format!("start message: {e}"));
            return None;
        }
    };
    if start.stream_id.is_none() {
        start.stream_id = Some(default_stream_id("mqtt", id));
    }
    let origin = Origin {
        door: Door::Mqtt,
        route: topic.to_string(),
        request_id: Some(id.to_string()),
        client: None,
    };
    match state.service.open_stream(&start, origin) {
        Ok(s) => {
            out.send(&message_json(&s.ready()));
            Some(s)
        }
        Err(e) => {
            out.error(ApiError::from(e).problem().detail);
            None
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn urls_and_topics() {
        let c = MqttConfig::parse("mqtt://lab:s3cret@broker.local:1884").unwrap();
        assert_eq!(
            (
                c.host.as_str(),
                c.port,
                c.user.as_deref(),
                c.password.as_deref()
            ),
            ("broker.local", 1884, Some("lab"), Some("s3cret"))
        );
        let c = MqttConfig::parse("tcp://127.0.0.1").unwrap();
        assert_eq!((c.host.as_str(), c.port, c.user), ("127.0.0.1", 1883, None));
        let c = MqttConfig::parse("mqtts://lab@broker.local").unwrap();
        assert_eq!(
            (c.port, c.secure, c.user.as_deref()),
            (8883, true, Some("lab"))
        );
        let c = MqttConfig::parse("ssl://127.0.0.1:18883/").unwrap();
        assert_eq!(
            (c.host.as_str(), c.port, c.secure),
            ("127.0.0.1", 18883, true)
        );
        assert!(!MqttConfig::parse("mqtt://b").unwrap().secure);
        for bad in ["mqtts://", "http://b", "mqtt://", "mqtt://b:x", "b:1883"] {
            assert!(
                MqttConfig::parse(bad).unwrap_err().contains("--mqtt"),
                "{bad}"
            );
        }
        assert_eq!(
            inbound("impactometer", "impactometer/in/r3/start"),
            Some(("r3", Kind::Start))
        );
        assert_eq!(
            inbound("impactometer", "impactometer/in/r3/f32"),
            Some(("r3", Kind::F32))
        );
        assert_eq!(
            inbound("impactometer", "impactometer/in/r3/json"),
            Some(("r3", Kind::Json))
        );
        assert_eq!(inbound("impactometer", "impactometer/in/r3/other"), None);
        assert_eq!(inbound("impactometer", "impactometer/out/r3/json"), None);
        assert_eq!(inbound("impactometer", "impactometer/in//json"), None);
    }
}
