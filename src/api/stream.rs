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
//!    processing the block that completes them), then `contact_lost` / `contact_regained` events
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
use serde::{Deserialize, Serialize};

use super::error::ApiError;
use super::{AppState, Work};
use crate::identify::features::FeatureSet;
use crate::identify::stream::{Event, StreamIdentifier};
use crate::identify::{self, Method, Options};
use crate::ingest::frames;

/// Largest accepted frame (bytes).
pub const MAX_FRAME_BYTES: usize = 1 << 20;
/// A stream with no message for this long is closed.
pub const IDLE_TIMEOUT: Duration = Duration::from_secs(30);

/// The first message of a stream.
#[derive(Debug, Clone, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct StreamStart {
    /// Sampling rate (Hz).
    pub sample_rate_hz: f64,
    /// `["force_n"]` or `["force_n", "piston_acceleration_m_s2"]` (`contact_force_n` is
    /// accepted for `force_n`).
    pub channels: Vec<String>,
    /// Initial gauge pressure (Pa).
    #[serde(default)]
    pub initial_gauge_pressure_pa: Option<f64>,
    /// Map id.
    #[serde(default)]
    pub map_id: Option<String>,
    /// Method.
    #[serde(default)]
    pub method: Option<Method>,
    /// Feature set.
    #[serde(default)]
    pub feature_set: Option<FeatureSet>,
    /// `anytime` (default with the response map's waveform features): `estimate` messages as
    /// the bins complete and the decision the moment the stopping rule holds; `window`: one
    /// decision when the feature window is complete.
    #[serde(default)]
    pub decide: Option<crate::identify::anytime::Decide>,
    /// Anytime: decide once the mass's 2-sigma relative uncertainty is at most this (0.04).
    #[serde(default)]
    pub mass_tolerance: Option<f64>,
    /// Anytime: ... and the velocity's at most this (0.005).
    #[serde(default)]
    pub velocity_tolerance: Option<f64>,
    /// Anytime: decide at the first estimate at or after this time after contact (s).
    #[serde(default)]
    pub deadline_s: Option<f64>,
    /// The lab's test id, kept with every impact of this stream in the impact record.
    #[serde(default)]
    pub test_id: Option<String>,
    /// Labels kept with every impact of this stream.
    #[serde(default)]
    pub labels: Option<Vec<String>>,
}

async fn close(mut socket: WebSocket, code: u16, reason: String) {
    let reason: String = reason.chars().take(120).collect();
    let _ = socket
        .send(Message::Close(Some(CloseFrame {
            code,
            reason: reason.into(),
        })))
        .await;
}

/// Upgrade to the streaming protocol (see the module docs).
#[utoipa::path(
    get, path = "/v1/stream", tag = "identification",
    responses(
        (status = 101, description = "Switching to the WebSocket streaming protocol (see the README)"),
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

async fn run(mut socket: WebSocket, state: Arc<AppState>, who: Who) {
    let mut stopping = Box::pin(state.stopping());
    // 1. The start message.
    let start: StreamStart = loop {
        match next(&mut socket, &mut stopping).await {
            Err((code, why)) => return close(socket, code, why).await,
            Ok(None) => return,
            Ok(Some(Message::Text(t))) => match serde_json::from_str(t.as_str()) {
                Ok(s) => break s,
                Err(e) => return close(socket, 1007, format!("start message: {e}")).await,
            },
            Ok(Some(Message::Ping(_) | Message::Pong(_))) => continue,
            Ok(Some(Message::Close(_))) => {
                let _ = futures_util::SinkExt::close(&mut socket).await;
                return;
            }
            Ok(Some(Message::Binary(_))) => {
                return close(
                    socket,
                    1007,
                    "the first message must be the JSON start message".into(),
                )
                .await
            }
        }
    };
    let (lo, _) = identify::TRACE_RATE_RANGE_HZ;
    let hi = state.service.limits().max_stream_sample_rate_hz;
    if !(start.sample_rate_hz.is_finite() && (lo..=hi).contains(&start.sample_rate_hz)) {
        return close(
            socket,
            1007,
            format!("sample_rate_hz: accepted [{lo}, {hi}] Hz"),
        )
        .await;
    }
    let names: Vec<&str> = start
        .channels
        .iter()
        .map(|s| {
            if s == "contact_force_n" {
                "force_n"
            } else {
                s.as_str()
            }
        })
        .collect();
    let with_accel = match names.as_slice() {
        ["force_n"] => false,
        ["force_n", "piston_acceleration_m_s2"] => true,
        _ => return close(socket, 1007, "channels: accepted [\"force_n\"] or [\"force_n\", \"piston_acceleration_m_s2\"] (contact_force_n for force_n)".into()).await,
    };
    let tags = match crate::record::Tags::new(
        start.test_id.clone(),
        start.labels.clone().unwrap_or_default(),
    ) {
        Ok(t) => t,
        Err(e) => return close(socket, 1007, e.to_string()).await,
    };
    let map = match state.map(start.map_id.as_deref()) {
        Ok(m) => m,
        Err(e) => return close(socket, 1007, e.problem().detail).await,
    };
    let opts = Options {
        method: start.method.unwrap_or_default(),
        feature_set: start.feature_set.unwrap_or_default(),
    };
    // Anytime by default where it applies (the response map's waveform features, a pressure
    // inside the map); asked for explicitly, it must apply.
    let pressure = crate::identify::anytime::pressure_of(
        start.initial_gauge_pressure_pa,
        &crate::identify::HasReference::reference(map.as_ref()),
    );
    let applies = opts.method != Method::PeakToPeak
        && opts.feature_set == FeatureSet::Waveform
        && pressure.is_ok();
    let anytime = match crate::identify::anytime::resolve(
        start.decide,
        start.mass_tolerance,
        start.velocity_tolerance,
        start.deadline_s,
        applies,
    ) {
        Ok(a) => a,
        Err(e) => return close(socket, 1007, e.to_string()).await,
    };
    let pressure = match (&anytime, pressure) {
        (Some(a), p) => {
            if let Err(e) = crate::service::Service::check_anytime(&opts, a) {
                return close(socket, 1007, e.to_string()).await;
            }
            match p {
                Ok((p, _)) => p,
                Err(e) => return close(socket, 1007, e.to_string()).await,
            }
        }
        // Not used without the anytime decision.
        (None, _) => f64::NAN,
    };
    let mut run = anytime.map(crate::identify::anytime::Run::new);
    let fs = start.sample_rate_hz;
    let cfg = identify::extraction_config(&map.features, opts.method, opts.feature_set);
    let mut ident = StreamIdentifier::new(fs, cfg, with_accel, 0.1);
    let ch = if with_accel { 2 } else { 1 };
    let ready = serde_json::json!({
        "type": "ready", "map_id": map.id, "sample_rate_hz": fs, "channels": start.channels,
        "samples_to_decide_after_trigger": crate::identify::features::samples_needed(0, fs, &cfg),
        "decide": if anytime.is_some() { "anytime" } else { "window" }, "anytime": anytime,
    });
    if socket
        .send(Message::Text(ready.to_string().into()))
        .await
        .is_err()
    {
        return;
    }
    let mut values: Vec<f64> = Vec::new();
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
        for s in values.chunks_exact(ch) {
            let event = ident.push(s[0], if ch == 2 { s[1] } else { 0.0 });
            let event = match event {
                Event::Estimate { sample_index } => {
                    let Some(r) = run.as_mut() else { continue };
                    let reference = crate::identify::HasReference::reference(map.as_ref());
                    let new = match r.advance(&reference, ident.force_buffer(), fs, pressure) {
                        Ok(v) => v,
                        Err(e) => {
                            let p = ApiError::from(e).problem();
                            let msg = serde_json::json!({"type": "not_identified", "sample_index": sample_index, "problem": p});
                            ident.decide_now();
                            run = None;
                            if socket
                                .send(Message::Text(msg.to_string().into()))
                                .await
                                .is_err()
                            {
                                return;
                            }
                            continue;
                        }
                    };
                    for e in &new {
                        let msg = serde_json::json!({
                            "type": "estimate", "sample_index": sample_index,
                            "estimate": e,
                        });
                        if socket
                            .send(Message::Text(msg.to_string().into()))
                            .await
                            .is_err()
                        {
                            return;
                        }
                    }
                    if r.decided().is_none() {
                        continue;
                    }
                    // The rule fired: decide now, as when the window completes.
                    ident.decide_now();
                    Event::Ready { sample_index }
                }
                e => e,
            };
            let msg = match event {
                Event::None | Event::Estimate { .. } => continue,
                Event::Ready { sample_index } => {
                    let source = crate::record::Source {
                        door: crate::record::Door::Stream,
                        route: "GET /v1/stream".into(),
                        request_id: who.request_id.clone(),
                        client: who.client.clone(),
                        stream_sample_index: Some(sample_index),
                        tags: tags.clone(),
                    };
                    let how = crate::service::IdentifyOptions {
                        map_id: start.map_id.clone(),
                        options: opts,
                        input_warnings: Vec::new(),
                        anytime,
                    };
                    decide(&state, &map, &ident, &start, &how, source, sample_index).await
                }
                Event::ContactLost { sample_index } => {
                    serde_json::json!({"type": "contact_lost", "sample_index": sample_index, "time_s": sample_index as f64 / fs})
                }
                Event::ContactRegained { sample_index } => {
                    serde_json::json!({"type": "contact_regained", "sample_index": sample_index, "time_s": sample_index as f64 / fs})
                }
                Event::ImpactEnded {
                    sample_index,
                    peak_force_n,
                    peak_index,
                } => {
                    // The next impact decides afresh.
                    run = anytime.map(crate::identify::anytime::Run::new);
                    serde_json::json!({
                        "type": "impact_ended", "sample_index": sample_index, "peak_force_n": peak_force_n, "peak_time_s": peak_index as f64 / fs,
                    })
                }
            };
            if socket
                .send(Message::Text(msg.to_string().into()))
                .await
                .is_err()
            {
                return;
            }
        }
    }
}

/// The decision message of one impact: the anytime decision (the batch identifier's on the
/// buffered prefix, which makes the same estimates and the same decision) or the window's.
async fn decide(
    state: &Arc<AppState>,
    map: &Arc<crate::maps::MapFile>,
    ident: &StreamIdentifier,
    start: &StreamStart,
    how: &crate::service::IdentifyOptions,
    source: crate::record::Source,
    sample_index: u64,
) -> serde_json::Value {
    let fs = start.sample_rate_hz;
    let onset_index = ident.buffer_start();
    let trace = ident.trace(start.initial_gauge_pressure_pa);
    let (st, m, how) = (state.clone(), map.clone(), how.clone());
    let result = state
        .compute(Work::Identify, move || {
            let t0 = std::time::Instant::now();
            let r = match &how.anytime {
                Some(a) => st.service.decide_with(&m, &trace, &how.options, a),
                None => st.service.identify_with(&m, &trace, &how.options),
            };
            if let Ok(out) = &r {
                let micros = t0.elapsed().as_secs_f64() * 1e6;
                st.service.record(source, &how, trace, out, micros);
            }
            r
        })
        .await
        .and_then(|r| r.map_err(ApiError::from));
    match result {
        Ok(out) => {
            let id = out.identification;
            state.metrics.identified(id.method);
            let onset = onset_index as f64 / fs + id.onset_s;
            serde_json::json!({
                "type": "identification", "sample_index": sample_index,
                "time_into_impact_s": sample_index as f64 / fs - onset,
                "identification": id, "valve_strategy": out.valve_strategy,
            })
        }
        Err(e) => {
            let p = e.problem();
            serde_json::json!({"type": "not_identified", "sample_index": sample_index, "problem": p})
        }
    }
}
