//! `GET /v1/stream`: on-line identification over a WebSocket.
//!
//! # Protocol
//!
//! 1. The client's first message (text) starts the stream:
//!    `{"sample_rate_hz": 50000, "channels": ["contact_force_n", "piston_acceleration_m_s2"],
//!      "initial_gauge_pressure_pa": 100000, "map_id": "reference", "method": "auto"}`
//!    (`channels` is `["contact_force_n"]` or both, in this order; the rest is optional).
//!    The server answers `{"type": "ready", ...}`.
//! 2. Then blocks of samples, as the acquisition produces them, interleaved by channel
//!    (f0, a0, f1, a1, ...): a text frame holding a JSON array of numbers, or a binary frame of
//!    little-endian f32 values (4 bytes each, the frame length a multiple of 4 x channels).
//! 3. The server sends `{"type": "identification", "sample_index", "time_into_impact_s",
//!    "identification", "valve_strategy"}` the moment the features are complete (while
//!    processing the block that completes them), its `{"type": "valve_command", ...}`, then `contact_lost` / `contact_regained` events
//!    and `impact_ended` (with the peak force), and re-arms for the next impact.
//!
//! # Limits
//!
//! Frames over 1 MiB close the stream (1009); a malformed start or frame closes it with 1007
//! and the reason; a WebSocket protocol violation (an unmasked client frame, a reserved opcode)
//! with 1002; a stream idle for 30 s, or open when the server shuts down, with 1001 and the
//! reason. At most `max_streams` streams are open at once (one more is answered 503 before the
//! upgrade) and a stream's rate is at most the server's `max_stream_sample_rate_hz`. Frames are
//! processed one at a time before the next is read, so a client that sends faster than the
//! server identifies is slowed by TCP itself: no queue grows. The sample buffer is sized from
//! what the features need (plus 100 ms of idle baseline), not from the stream's length, and
//! the identification runs on the blocking pool within the identification budget.
//!
//! The start message names the channels as `/v1/identify` does (`force_n`,
//! `piston_acceleration_m_s2`); the rig document's `contact_force_n` is accepted as an alias.

use std::sync::Arc;
use std::time::Duration;

use axum::extract::ws::{CloseFrame, Message, WebSocket, WebSocketUpgrade};
use axum::extract::State;
use axum::response::{IntoResponse, Response};

use super::error::ApiError;
use super::{AppState, Work};
use crate::ingest::frames;
use crate::record::Door;
use crate::service::stream::{Origin, PendingDecision, Step, StreamMessage};

/// Largest accepted frame (bytes).
pub const MAX_FRAME_BYTES: usize = 1 << 20;
/// A stream with no message for this long is closed.
pub const IDLE_TIMEOUT: Duration = Duration::from_secs(30);

pub use crate::service::stream::StreamStart;

/// How long a close waits for the client's close frame (the closing handshake).
const CLOSE_WAIT: std::time::Duration = std::time::Duration::from_secs(1);

/// Sends the close frame, then waits (at most [`CLOSE_WAIT`]) for the client's close or the
/// connection's end before dropping it: the closing handshake, so that a server ending right
/// after (SIGTERM) never drops a connection whose close frame the client has yet to read.
async fn close(mut socket: WebSocket, code: u16, reason: String) {
    let reason: String = reason.chars().take(120).collect();
    let sent = socket
        .send(Message::Close(Some(CloseFrame {
            code,
            reason: reason.into(),
        })))
        .await;
    if sent.is_ok() {
        let reply = async {
            while let Some(Ok(m)) = socket.recv().await {
                if matches!(m, Message::Close(_)) {
                    break;
                }
            }
        };
        let _ = tokio::time::timeout(CLOSE_WAIT, reply).await;
    }
}

/// Upgrade to the streaming protocol (see the module docs).
#[utoipa::path(
    get, path = "/v1/stream", tag = "identification",
    responses(
        (status = 101, description = "Switching to the WebSocket streaming protocol: its messages, the valve command among them, are described by the AsyncAPI document at /asyncapi.json (committed at asyncapi/asyncapi.json; docs/stream.md)"),
        (status = 400, description = "Not a WebSocket upgrade request", body = super::error::Problem, content_type = "application/problem+json"),
    )
)]
pub async fn stream(
    State(state): State<Arc<AppState>>,
    headers: axum::http::HeaderMap,
    ws: Result<WebSocketUpgrade, axum::extract::ws::rejection::WebSocketUpgradeRejection>,
) -> Response {
    let who = Who {
        request_id: super::request::header_text(&headers, "x-request-id"),
        client: super::request::header_text(&headers, "x-client")
            .or_else(|| super::request::header_text(&headers, "user-agent")),
    };
    match ws {
        Ok(ws) => {
            let Some(slot) = state.try_stream_slot() else {
                state.metrics.shed("stream");
                return ApiError::overloaded(format!(
                    "the server has {} streams open, as many as it accepts",
                    state.config.max_streams
                ))
                .into_response();
            };
            ws.max_message_size(MAX_FRAME_BYTES)
                .max_frame_size(MAX_FRAME_BYTES)
                .on_upgrade(move |socket| async move {
                    run(socket, state, who).await;
                    drop(slot);
                    // The stream's buffers are gone: give their memory back.
                    super::memory::release_freed();
                })
        }
        Err(e) => ApiError::malformed(format!("GET /v1/stream is a WebSocket endpoint: {e}"))
            .into_response(),
    }
}

/// The close code for a frame the WebSocket layer refused.
pub fn close_code_for(error: &str) -> u16 {
    let e = error.to_ascii_lowercase();
    if e.contains("space limit") || e.contains("too long") || e.contains("capacity") {
        1009
    } else if e.contains("utf-8") || e.contains("utf8") {
        1007
    } else {
        1002
    }
}

async fn next(
    socket: &mut WebSocket,
    stopping: &mut (impl std::future::Future<Output = ()> + Unpin),
) -> Result<Option<Message>, (u16, String)> {
    tokio::select! {
        r = tokio::time::timeout(IDLE_TIMEOUT, socket.recv()) => match r {
            Err(_) => Err((1001, format!("idle for {} s", IDLE_TIMEOUT.as_secs()))),
            Ok(None) => Ok(None),
            Ok(Some(Err(e))) => {
                let why = e.to_string();
                Err((close_code_for(&why), format!("bad frame: {why}")))
            }
            Ok(Some(Ok(m))) => Ok(Some(m)),
        },
        _ = stopping => Err((1001, "the server is shutting down".into())),
    }
}

/// Who opened the stream (for the impact record).
struct Who {
    request_id: Option<String>,
    client: Option<String>,
}

/// The start message, or how the stream ended before it.
async fn start_message(
    socket: &mut WebSocket,
    stopping: &mut (impl std::future::Future<Output = ()> + Unpin),
) -> Result<StreamStart, Option<(u16, String)>> {
    loop {
        match next(socket, stopping).await {
            Err(close) => return Err(Some(close)),
            Ok(None) => return Err(None),
            Ok(Some(Message::Text(t))) => {
                return serde_json::from_str(t.as_str())
                    .map_err(|e| Some((1007, format!("start message: {e}"))))
            }
            Ok(Some(Message::Ping(_) | Message::Pong(_))) => continue,
            Ok(Some(Message::Close(_))) => {
                let _ = futures_util::SinkExt::close(socket).await;
                return Err(None);
            }
            Ok(Some(Message::Binary(_))) => {
                return Err(Some((
                    1007,
                    "the first message must be the JSON start message".into(),
                )))
            }
        }
    }
}

/// A message of the session as the client reads it: JSON, a problem for an impact not
/// identified.
pub fn message_json(m: &StreamMessage) -> serde_json::Value {
    match m {
        StreamMessage::NotIdentified {
            sample_index,
            error,
        } => {
            let p = ApiError::from(error.clone()).problem();
            serde_json::json!({"type": "not_identified", "sample_index": sample_index, "problem": p})
        }
        m => serde_json::to_value(m)
            .unwrap_or_else(|e| serde_json::json!({"type": "error", "detail": e.to_string()})),
    }
}

async fn send(socket: &mut WebSocket, m: serde_json::Value) -> bool {
    socket
        .send(Message::Text(m.to_string().into()))
        .await
        .is_ok()
}

async fn run(mut socket: WebSocket, state: Arc<AppState>, who: Who) {
    let mut stopping = Box::pin(state.stopping());
    let mut start = match start_message(&mut socket, &mut stopping).await {
        Ok(s) => s,
        Err(Some((code, why))) => return close(socket, code, why).await,
        Err(None) => return,
    };
    if start.stream_id.is_none() {
        let request = who.request_id.as_deref().unwrap_or("stream");
        start.stream_id = Some(default_stream_id("ws", request));
    }
    let origin = Origin {
        door: Door::Stream,
        route: "GET /v1/stream".into(),
        request_id: who.request_id,
        client: who.client,
    };
    let mut session = match state.service.open_stream(&start, origin) {
        Ok(s) => s,
        Err(e) => return close(socket, 1007, ApiError::from(e).problem().detail).await,
    };
    if !send(&mut socket, message_json(&session.ready())).await {
        return;
    }
    let ch = session.channels();
    let mut values: Vec<f64> = Vec::new();
    let mut steps: Vec<Step> = Vec::new();
    loop {
        values.clear();
        match next(&mut socket, &mut stopping).await {
            Err((code, why)) => return close(socket, code, why).await,
            Ok(None) => return,
            // Answer the client's close (tungstenite queued the reply; flush it).
            Ok(Some(Message::Close(_))) => {
                let _ = futures_util::SinkExt::close(&mut socket).await;
                return;
            }
            Ok(Some(Message::Ping(_) | Message::Pong(_))) => continue,
            Ok(Some(Message::Text(t))) => {
                if let Err(e) = frames::decode_text(t.as_str(), ch, &mut values) {
                    return close(socket, 1007, e.0).await;
                }
            }
            Ok(Some(Message::Binary(b))) => {
                if let Err(e) = frames::decode_binary(&b, ch, &mut values) {
                    return close(socket, 1007, e.0).await;
                }
            }
        }
        let arrived = std::time::Instant::now();
        session.push(&values, &mut steps);
        for step in steps.drain(..) {
            let ms = match step {
                Step::Send(m) => vec![message_json(&m)],
                Step::Decide(p) => decide(&state, p).await,
            };
            for m in ms {
                let decision = m["type"] == "identification";
                if !send(&mut socket, m).await {
                    return;
                }
                if decision {
                    let s = arrived.elapsed().as_secs_f64();
                    state.metrics.decision_latency("ws", s);
                }
            }
        }
    }
}

/// A decision of the session, made on the identification budget: its messages, in order
/// (the `identification` and its `valve_command`, or `not_identified`), the valve command
/// handed to the controller's webhook when the server has one. Every live entrance decides
/// through this.
pub async fn decide(state: &Arc<AppState>, pending: PendingDecision) -> Vec<serde_json::Value> {
    let st = state.clone();
    let sample_index = pending.sample_index();
    let result = state
        .compute(Work::Identify, move || {
            let t0 = std::time::Instant::now();
            let r = pending.identify(&st.service);
            let micros = t0.elapsed().as_secs_f64() * 1e6;
            pending.conclude(&st.service, r, micros)
        })
        .await;
    match result {
        Ok(messages) => messages
            .iter()
            .map(|m| {
                match m {
                    StreamMessage::Identification { identification, .. } => {
                        state.metrics.identified(identification.method)
                    }
                    StreamMessage::ValveCommand(c) => super::valve_webhook::dispatch(state, c),
                    _ => {}
                }
                message_json(m)
            })
            .collect(),
        Err(e) => {
            let p = e.problem();
            vec![
                serde_json::json!({"type": "not_identified", "sample_index": sample_index, "problem": p}),
            ]
        }
    }
}

/// The stream id of a stream whose start message names none: unique to this server process
/// (its start time) and the request.
pub fn default_stream_id(transport: &str, request: &str) -> String {
    static BOOT: std::sync::OnceLock<String> = std::sync::OnceLock::new();
    let boot = BOOT.get_or_init(|| {
        let t = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .unwrap_or_default();
        format!("{:x}", t.as_micros())
    });
    format!("{transport}-{boot}-{request}")
}
