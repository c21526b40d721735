//! Route handlers, request/response bodies and the OpenAPI document.

use std::sync::Arc;

use axum::extract::{Path, State};
use axum::http::{header, HeaderMap, HeaderValue, Method, StatusCode, Uri};
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde::{Deserialize, Serialize};
use utoipa::{OpenApi, ToSchema};

use super::error::{ApiError, ApiJson, Problem};
use super::request::{header_text, query_params};
use super::{AppState, Work};
use crate::identify::anytime::Decide;
use crate::identify::features::FeatureSet;
use crate::identify::{Identification, Method as IdMethod, Options, TraceInput};
use crate::record::{Door, Source, Tags};
use crate::rig::Rig;
use crate::service::IdentifyOptions;
pub use crate::service::{
    AxisInfo, BuildMapRequest, Histories, MapInfo, MapSource, StrategyRequest, StrategyResponse,
};
use crate::signal::analysis::{self, Summary};
use crate::signal::Trace;
use crate::simulate::{self, Scenario};
use crate::solver::Stats;
use crate::strategy::Recommendation;

/// A trace to identify.
#[derive(Debug, Clone, Deserialize, Serialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct IdentifyRequest {
    /// Sampling rate of both channels (Hz), 1e3 to 1e6.
    pub sample_rate_hz: f64,
    /// Contact force (N), pre-trigger baseline included; 32 to 1,000,000 samples.
    #[serde(deserialize_with = "crate::identify::samples::required")]
    pub force_n: Vec<f64>,
    /// Piston acceleration (m/s^2), same length; needed by `peak_to_peak`.
    #[serde(default, deserialize_with = "crate::identify::samples::optional")]
    pub piston_acceleration_m_s2: Option<Vec<f64>>,
    /// Initial gauge pressure (Pa); default: the map rig's.
    #[serde(default)]
    pub initial_gauge_pressure_pa: Option<f64>,
    /// `auto` (default), `response_map` or `peak_to_peak`.
    #[serde(default)]
    pub method: Option<IdMethod>,
    /// Features of the response map's objective (default `waveform`).
    #[serde(default)]
    pub feature_set: Option<FeatureSet>,
    /// Map to use (default: the server's default map, `reference`).
    #[serde(default)]
    pub map_id: Option<String>,
    /// `window` (default): decide at the end of the feature window; `anytime`: as early as
    /// the stopping rule allows (the answer carries `decision`).
    #[serde(default)]
    pub decide: Option<Decide>,
    /// Anytime: decide once the mass's 2-sigma relative uncertainty is at most this (0.04).
    #[serde(default)]
    pub mass_tolerance: Option<f64>,
    /// Anytime: ... and the velocity's at most this (0.005).
    #[serde(default)]
    pub velocity_tolerance: Option<f64>,
    /// Anytime: decide at the first estimate at or after this time after contact (s).
    #[serde(default)]
    pub deadline_s: Option<f64>,
    /// The lab's id of this test, kept in the impact record (1 to 128 printable characters).
    #[serde(default)]
    pub test_id: Option<String>,
    /// Labels kept in the impact record, to filter on later (at most 16, each 1 to 64 of
    /// `A-Z a-z 0-9 - _ . : / = + @`).
    #[serde(default)]
    pub labels: Option<Vec<String>>,
    /// Keep this identification in the impact record (default true; false for a re-run of
    /// an impact already recorded, as the page does when it opens one).
    #[serde(default)]
    pub record: Option<bool>,
}

/// The identification, with the server's compute time and the valve recommendation.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct IdentifyResponse {
    /// The identified impact.
    #[serde(flatten)]
    pub identification: Identification,
    /// Server-side compute time of the identification (us).
    pub compute_time_us: f64,
    /// The recommended valve strategy (from the strategy map), null when no strategy map fits
    /// the map's rig.
    pub valve_strategy: Option<Recommendation>,
}

/// A simulation's channels, scenario analysis and solver statistics.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct SimulateResponse {
    /// The channels (names as in the rig doc).
    #[serde(flatten)]
    pub trace: Trace,
    /// Section 4's analysis; null when the trace shows no contact.
    pub summary: Option<Summary>,
    /// Integrator statistics.
    pub solver: Stats,
}

/// Liveness/readiness.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct Health {
    /// `ok`, `ready` or `not_ready`.
    pub status: String,
    /// Maps loaded.
    pub maps: usize,
    /// Map files in the maps folder that did not load at the last look (file: reason); they
    /// are skipped, the server stays ready while it has a map.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub map_file_errors: Vec<String>,
}

/// Query parameters of `POST /v1/identify` for CSV and UFF bodies (JSON bodies carry them inside).
#[derive(Debug, Clone, Default, Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
pub struct IdentifyQuery {
    /// Sampling rate (Hz), for a CSV without a `time_s` column.
    pub sample_rate_hz: Option<f64>,
    /// Initial gauge pressure (Pa).
    pub initial_gauge_pressure_pa: Option<f64>,
    /// `auto`, `response_map` or `peak_to_peak`.
    pub method: Option<IdMethod>,
    /// `waveform`, `peaks` or `max_integral`.
    pub feature_set: Option<FeatureSet>,
    /// Map id.
    pub map_id: Option<String>,
    /// Unit of UFF force records without a unit label: `N` or `kN` (default: N, with a warning).
    pub force_units: Option<String>,
    /// Unit of UFF acceleration records without a unit label: `m/s^2` or `g` (default: m/s^2,
    /// with a warning).
    pub acceleration_units: Option<String>,
    /// `window` (default) or `anytime`.
    pub decide: Option<Decide>,
    /// Anytime: the mass's 2-sigma relative tolerance (0.04).
    pub mass_tolerance: Option<f64>,
    /// Anytime: the velocity's (0.005).
    pub velocity_tolerance: Option<f64>,
    /// Anytime: the deadline after contact (s).
    pub deadline_s: Option<f64>,
    /// Test id for the impact record.
    pub test_id: Option<String>,
    /// Labels for the impact record, comma-separated.
    pub labels: Option<String>,
    /// Keep this identification in the impact record (default true).
    pub record: Option<bool>,
}

/// The query parameters [`IdentifyQuery`] accepts.
const QUERY_PARAMS: [&str; 14] = [
    "sample_rate_hz",
    "initial_gauge_pressure_pa",
    "method",
    "feature_set",
    "map_id",
    "force_units",
    "acceleration_units",
    "decide",
    "mass_tolerance",
    "velocity_tolerance",
    "deadline_s",
    "test_id",
    "labels",
    "record",
];

/// The identify body in any accepted format: the trace, the options for the door, and the room
/// the body holds in the server's body budget until the answer is sent.
pub struct TraceBody {
    /// The trace.
    pub input: TraceInput,
    /// Map, method, feature set, and what reading the file gave to know.
    pub options: IdentifyOptions,
    /// Room in the body budget.
    pub room: Option<super::memory::BodyRoom>,
    /// Test id and labels for the impact record.
    pub tags: Tags,
    /// Whether the identification is kept in the record.
    pub record: bool,
}

/// When to decide, as the body or the query asks.
struct DecideFields {
    decide: Option<Decide>,
    mass_tolerance: Option<f64>,
    velocity_tolerance: Option<f64>,
    deadline_s: Option<f64>,
}

fn options(
    map_id: Option<String>,
    method: Option<IdMethod>,
    feature_set: Option<FeatureSet>,
    input_warnings: Vec<String>,
    d: DecideFields,
) -> Result<IdentifyOptions, ApiError> {
    let options = Options {
        method: method.unwrap_or_default(),
        feature_set: feature_set.unwrap_or_default(),
    };
    let anytime = crate::identify::anytime::resolve(
        d.decide,
        d.mass_tolerance,
        d.velocity_tolerance,
        d.deadline_s,
        false,
    )?;
    if let Some(a) = &anytime {
        crate::service::Service::check_anytime(&options, a)?;
    }
    Ok(IdentifyOptions {
        map_id,
        options,
        input_warnings,
        anytime,
    })
}

impl<S: Send + Sync> axum::extract::FromRequest<S> for TraceBody {
    type Rejection = ApiError;

    async fn from_request(req: axum::extract::Request, state: &S) -> Result<Self, ApiError> {
        let ct = req
            .headers()
            .get(header::CONTENT_TYPE)
            .and_then(|v| v.to_str().ok())
            .unwrap_or("")
            .to_ascii_lowercase();
        let mime = ct.split(';').next().unwrap_or("").trim().to_string();
        if !matches!(
            mime.as_str(),
            "text/csv" | "application/x-uff" | "application/octet-stream"
        ) {
            let ApiJson(r) = ApiJson::<IdentifyRequest>::from_request(req, state).await?;
            let tags = Tags::new(r.test_id, r.labels.unwrap_or_default())?;
            return Ok(TraceBody {
                tags,
                record: r.record.unwrap_or(true),
                input: TraceInput {
                    sample_rate_hz: r.sample_rate_hz,
                    force_n: r.force_n,
                    piston_acceleration_m_s2: r.piston_acceleration_m_s2,
                    initial_gauge_pressure_pa: r.initial_gauge_pressure_pa,
                },
                options: options(
                    r.map_id,
                    r.method,
                    r.feature_set,
                    Vec::new(),
                    DecideFields {
                        decide: r.decide,
                        mass_tolerance: r.mass_tolerance,
                        velocity_tolerance: r.velocity_tolerance,
                        deadline_s: r.deadline_s,
                    },
                )?,
                room: None,
            });
        }
        let q: IdentifyQuery = query_params(req.uri(), &QUERY_PARAMS)?;
        let tags = Tags::new(
            q.test_id.clone(),
            q.labels
                .as_deref()
                .map(Tags::split_labels)
                .unwrap_or_default(),
        )?;
        let (bytes, room) = super::error::read_body(req, state).await?;
        let (input, warnings) = if mime == "text/csv" {
            (
                crate::ingest::csv(&bytes, q.sample_rate_hz, q.initial_gauge_pressure_pa)?,
                Vec::new(),
            )
        } else {
            crate::ingest::uff_read(
                &bytes,
                q.initial_gauge_pressure_pa,
                &crate::ingest::UffUnits {
                    force: q.force_units.clone(),
                    acceleration: q.acceleration_units.clone(),
                },
            )?
        };
        drop(bytes);
        Ok(TraceBody {
            input,
            options: options(
                q.map_id,
                q.method,
                q.feature_set,
                warnings,
                DecideFields {
                    decide: q.decide,
                    mass_tolerance: q.mass_tolerance,
                    velocity_tolerance: q.velocity_tolerance,
                    deadline_s: q.deadline_s,
                },
            )?,
            room,
            tags,
            record: q.record.unwrap_or(true),
        })
    }
}

/// Identify the impact in a trace: JSON, CSV (a header row with the rig doc's channel names,
/// and a `time_s` column or `sample_rate_hz`), or UFF dataset 58/58b as exported by the DAQ.
#[utoipa::path(
    post, path = "/v1/identify", tag = "identification",
    params(IdentifyQuery),
    request_body(
        description = "A trace of contact force (and optionally piston acceleration) with its pre-trigger baseline",
        content((IdentifyRequest = "application/json"), (String = "text/csv"), (String = "application/x-uff"))
    ),
    responses(
        (status = 200, description = "The identified impact", body = IdentifyResponse,
            headers(("x-impact-record" = String, description = "What the impact record did with this identification: `accepted` (queued for the record), `dropped` (the record's queue was full; counted), `skipped` (`record: false`) or `off` (the server keeps no record)"))),
        (status = 400, description = "Malformed JSON", body = Problem, content_type = "application/problem+json"),
        (status = 413, description = "Body over the limit", body = Problem, content_type = "application/problem+json"),
        (status = 415, description = "Not an accepted content type", body = Problem, content_type = "application/problem+json"),
        (status = 422, description = "Invalid field, no impact, trace too short, unknown map, method not applicable", body = Problem, content_type = "application/problem+json"),
        (status = 503, description = "Overloaded or timed out", body = Problem, content_type = "application/problem+json"),
    )
)]
pub async fn identify(
    State(state): State<Arc<AppState>>,
    headers: HeaderMap,
    body: TraceBody,
) -> Result<Response, ApiError> {
    let TraceBody {
        input,
        options: opts,
        room: _room,
        tags,
        record,
    } = body;
    let source = Source {
        door: Door::Http,
        route: "POST /v1/identify".into(),
        request_id: header_text(&headers, "x-request-id"),
        client: header_text(&headers, "x-client").or_else(|| header_text(&headers, "user-agent")),
        stream_sample_index: None,
        tags,
    };
    let st = state.clone();
    let (result, micros, kept) = state
        .compute(Work::Identify, move || {
            let t0 = std::time::Instant::now();
            let r = st.service.identify(&input, &opts);
            let micros = t0.elapsed().as_secs_f64() * 1e6;
            let kept = match (&r, record, st.service.recording()) {
                (_, _, false) => "off",
                (_, false, _) => "skipped",
                (Ok(out), true, true) => {
                    if st.service.record(source, &opts, input, out, micros) {
                        "accepted"
                    } else {
                        "dropped"
                    }
                }
                (Err(_), ..) => "off",
            };
            (r, micros, kept)
        })
        .await?;
    let outcome = result?;
    state.metrics.identified(outcome.identification.method);
    let mut resp = Json(IdentifyResponse {
        identification: outcome.identification,
        compute_time_us: micros,
        valve_strategy: outcome.valve_strategy,
    })
    .into_response();
    resp.headers_mut()
        .insert("x-impact-record", HeaderValue::from_static(kept));
    Ok(resp)
}

/// Recommend a valve strategy for an impact: interpolated from the strategy map, or optimised
/// by direct simulation with the force histories (`simulate: true`, Fig. 17b).
#[utoipa::path(
    post, path = "/v1/strategy", tag = "strategy",
    request_body(content = StrategyRequest),
    responses(
        (status = 200, description = "The recommendation (and histories)", body = StrategyResponse),
        (status = 400, description = "Malformed JSON", body = Problem, content_type = "application/problem+json"),
        (status = 413, description = "Body over the limit", body = Problem, content_type = "application/problem+json"),
        (status = 415, description = "Not application/json", body = Problem, content_type = "application/problem+json"),
        (status = 422, description = "Invalid impact or options, no strategy map loaded, or the simulation failed", body = Problem, content_type = "application/problem+json"),
        (status = 503, description = "Overloaded or timed out", body = Problem, content_type = "application/problem+json"),
    )
)]
pub async fn strategy(
    State(state): State<Arc<AppState>>,
    ApiJson(req): ApiJson<StrategyRequest>,
) -> Result<Json<StrategyResponse>, ApiError> {
    state.service.check_strategy(&req)?;
    if !req.simulate {
        // Interpolating the strategy map costs microseconds: no slot needed.
        return Ok(Json(state.service.strategy(&req)?));
    }
    let st = state.clone();
    let r = state
        .compute(Work::Heavy, move || st.service.strategy(&req))
        .await??;
    Ok(Json(r))
}

/// Simulate one impact on the rig.
#[utoipa::path(
    post, path = "/v1/simulate", tag = "simulation",
    request_body(content = Scenario, description = "The impact, an optional partial rig, duration, sampling rate, valve, noise"),
    responses(
        (status = 200, description = "Channels, scenario analysis and solver statistics (JSON), or the channels as CSV with Accept: text/csv", content((SimulateResponse = "application/json"), (String = "text/csv"))),
        (status = 400, description = "Malformed JSON", body = Problem, content_type = "application/problem+json"),
        (status = 413, description = "Body over the limit", body = Problem, content_type = "application/problem+json"),
        (status = 415, description = "Not application/json", body = Problem, content_type = "application/problem+json"),
        (status = 422, description = "Invalid scenario or rig, over the caps, or the simulation failed", body = Problem, content_type = "application/problem+json"),
        (status = 503, description = "Overloaded or timed out", body = Problem, content_type = "application/problem+json"),
    )
)]
pub async fn simulate(
    State(state): State<Arc<AppState>>,
    headers: HeaderMap,
    ApiJson(scenario): ApiJson<Scenario>,
) -> Result<Response, ApiError> {
    state.service.check_scenario(&scenario)?;
    let csv = headers
        .get(header::ACCEPT)
        .and_then(|v| v.to_str().ok())
        .map(|a| a.contains("text/csv"))
        .unwrap_or(false);
    let stroke = scenario.rig.stroke_m;
    let st = state.clone();
    let sim = state
        .compute(Work::Heavy, move || st.service.simulate(&scenario))
        .await??;
    if csv {
        let mut resp = sim.trace.to_csv().into_response();
        resp.headers_mut().insert(
            header::CONTENT_TYPE,
            HeaderValue::from_static("text/csv; charset=utf-8"),
        );
        return Ok(resp);
    }
    let summary = analysis::analyze_trace(&sim.trace, stroke);
    Ok(Json(SimulateResponse {
        trace: sim.trace,
        summary,
        solver: sim.stats,
    })
    .into_response())
}

/// List the loaded maps.
#[utoipa::path(get, path = "/v1/maps", tag = "maps", responses((status = 200, description = "Loaded maps", body = Vec<MapInfo>)))]
pub async fn list_maps(State(state): State<Arc<AppState>>) -> Json<Vec<MapInfo>> {
    Json(state.service.list_maps())
}

/// One loaded map.
#[utoipa::path(
    get, path = "/v1/maps/{id}", tag = "maps",
    params(("id" = String, Path, description = "Map id")),
    responses(
        (status = 200, description = "The map", body = MapInfo),
        (status = 404, description = "No such map", body = Problem, content_type = "application/problem+json"),
    )
)]
pub async fn get_map(
    State(state): State<Arc<AppState>>,
    Path(id): Path<String>,
) -> Result<Json<MapInfo>, ApiError> {
    loaded(&state, &id).map(|m| Json(crate::service::map_info(&m)))
}

/// Build a map (by simulation or from labelled traces) and load it. Needs the API key when the
/// server has one.
#[utoipa::path(
    post, path = "/v1/maps", tag = "maps",
    request_body(content = BuildMapRequest),
    params(("X-Api-Key" = Option<String>, Header, description = "The server's API key, when it has one")),
    responses(
        (status = 201, description = "Built and loaded", body = MapInfo),
        (status = 400, description = "Malformed JSON", body = Problem, content_type = "application/problem+json"),
        (status = 401, description = "API key missing or wrong", body = Problem, content_type = "application/problem+json"),
        (status = 409, description = "A map with this id exists, or the server holds its maximum", body = Problem, content_type = "application/problem+json"),
        (status = 413, description = "Body over the limit", body = Problem, content_type = "application/problem+json"),
        (status = 415, description = "Not application/json", body = Problem, content_type = "application/problem+json"),
        (status = 422, description = "Invalid request or the build failed", body = Problem, content_type = "application/problem+json"),
        (status = 503, description = "Overloaded or timed out", body = Problem, content_type = "application/problem+json"),
    )
)]
pub async fn post_map(
    State(state): State<Arc<AppState>>,
    ApiJson(req): ApiJson<BuildMapRequest>,
) -> Result<Response, ApiError> {
    state.service.check_build(&req)?;
    let st = state.clone();
    let built = state
        .compute(Work::Heavy, move || st.run_build(req))
        .await??;
    let body = store_and_load(&state, built, None).await?;
    Ok((StatusCode::CREATED, Json(body)).into_response())
}

/// Stores a built map (and the strategy map of its rig, when there is one) in the maps folder,
/// atomically, before serving them, so they survive a restart and other replicas sharing the
/// folder load them too (in memory only when the server has no folder); then loads them.
async fn store_and_load(
    state: &Arc<AppState>,
    map: crate::maps::MapFile,
    strategy: Option<crate::strategy::map::StrategyMap>,
) -> Result<MapInfo, ApiError> {
    let (id, checksum) = (map.id.clone(), map.checksum.clone());
    let (map, strategy) = if state.maps_dir.is_some() {
        let st = state.clone();
        tokio::task::spawn_blocking(move || {
            let r = st.maps_dir.as_ref().map(|d| {
                d.write(&map)?;
                match &strategy {
                    Some(sm) => d.write_strategy(sm).map(|_| ()),
                    None => Ok(()),
                }
            });
            (map, strategy, r)
        })
        .await
        .map_err(|e| ApiError::internal(format!("writing the map failed: {e}")))
        .and_then(|(map, strategy, r)| match r {
            Some(Err(e)) => Err(ApiError::storage(format!(
                "the map was built but could not be written to the maps folder: {e}"
            ))),
            _ => Ok((map, strategy)),
        })?
    } else {
        state
            .built_in_memory
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .insert(id.clone());
        (map, strategy)
    };
    let info = state.service.insert_map(map)?;
    if let Some(sm) = strategy {
        state.service.upsert_strategy_map(sm);
    }
    // The build's traces are gone: give their memory back, as after a large body.
    super::memory::release_freed();
    state.metrics.set_maps_loaded(state.service.map_count());
    tracing::info!(id = %id, checksum = %checksum, "map built and loaded");
    Ok(info)
}

/// Query parameters of `POST /v1/calibrations`.
#[derive(Debug, Clone, Default, Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
pub struct CalibrationQuery {
    /// Then build the fitted rig's response map and strategy map under this id (1-64 of
    /// a-z, 0-9, `-`, `_`), store them in the maps folder and load them: `/v1/identify` with
    /// `map_id` then recommends from the lab rig's own strategy map.
    pub build_maps: Option<String>,
}

/// Fit the rig's parameters to labelled drops (model updating): the fitted rig, 1-sigma
/// uncertainties, correlations, a verdict per parameter and per-drop residuals. A bounded
/// synchronous call on the simulation slots: at most `max_calibration_drops` drops and
/// `max_calibration_samples` compared samples (README), within the request timeout; with
/// `build_maps` the response map and the strategy map of the fitted rig are built as well
/// (about ten seconds more on two cores). Needs the API key when the server has one.
#[utoipa::path(
    post, path = "/v1/calibrations", tag = "maps",
    request_body(content = crate::calibrate::CalibrationRequest, description = "The starting rig, the labelled drops (impact and trace, with its initial_gauge_pressure_pa), the parameters to fit"),
    params(CalibrationQuery, ("X-Api-Key" = Option<String>, Header, description = "The server's API key, when it has one")),
    responses(
        (status = 200, description = "The fitted rig and the report (and the maps built)", body = crate::service::CalibrationOutcome),
        (status = 400, description = "Malformed JSON", body = Problem, content_type = "application/problem+json"),
        (status = 401, description = "API key missing or wrong", body = Problem, content_type = "application/problem+json"),
        (status = 409, description = "A map with the build_maps id exists, or the server holds its maximum", body = Problem, content_type = "application/problem+json"),
        (status = 413, description = "Body over the limit", body = Problem, content_type = "application/problem+json"),
        (status = 415, description = "Not application/json", body = Problem, content_type = "application/problem+json"),
        (status = 422, description = "Invalid request, or no drop could be simulated", body = Problem, content_type = "application/problem+json"),
        (status = 503, description = "Overloaded or timed out", body = Problem, content_type = "application/problem+json"),
        (status = 507, description = "The maps were built but could not be stored", body = Problem, content_type = "application/problem+json"),
    )
)]
pub async fn post_calibration(
    State(state): State<Arc<AppState>>,
    uri: axum::http::Uri,
    ApiJson(req): ApiJson<crate::calibrate::CalibrationRequest>,
) -> Result<Json<crate::service::CalibrationOutcome>, ApiError> {
    use crate::service::ServiceError;
    let q = axum::extract::Query::<CalibrationQuery>::try_from_uri(&uri)
        .map_err(|e| {
            let text = e.body_text();
            let what = text
                .split_once("query string: ")
                .map_or(text.as_str(), |(_, w)| w);
            ApiError::invalid(
                "build_maps",
                format!("{what}; accepted parameters: build_maps"),
            )
        })?
        .0;
    let build = q.build_maps.clone();
    state.service.check_calibration(&req, build.as_deref())?;
    let st = state.clone();
    let (report, built) = state
        .compute(Work::Heavy, move || {
            st.run_calibration(&req, build.as_deref())
        })
        .await?
        .map_err(|e| match e {
            ServiceError::Build(d) if !d.starts_with("cancelled") => {
                ApiError::invalid("build_maps", d)
            }
            e => e.into(),
        })?;
    let maps = match built {
        None => None,
        Some((map, sm)) => {
            let (strategy_map_id, strategy_map_checksum) = (sm.id.clone(), sm.checksum.clone());
            let info = store_and_load(&state, map, Some(sm)).await?;
            Some(crate::service::BuiltMaps {
                map: info,
                strategy_map_id,
                strategy_map_checksum,
            })
        }
    };
    super::memory::release_freed();
    Ok(Json(crate::service::CalibrationOutcome { report, maps }))
}

/// The loaded map `id`, or 404 (a path names a resource: a missing one is not found, not an
/// invalid field).
fn loaded(state: &AppState, id: &str) -> Result<Arc<crate::maps::MapFile>, ApiError> {
    state
        .service
        .map(Some(id))
        .map_err(|_| ApiError::not_found(format!("no map {id:?} is loaded")))
}

/// Download a loaded map's file (what `impactometer map build` writes; its checksum is the one
/// `GET /v1/maps/{id}` reports).
#[utoipa::path(
    get, path = "/v1/maps/{id}/file", tag = "maps",
    params(("id" = String, Path, description = "Map id")),
    responses(
        (status = 200, description = "The map file (JSON)", body = Object),
        (status = 404, description = "No such map", body = Problem, content_type = "application/problem+json"),
    )
)]
pub async fn get_map_file(
    State(state): State<Arc<AppState>>,
    Path(id): Path<String>,
) -> Result<Response, ApiError> {
    let map = loaded(&state, &id)?;
    let bytes = tokio::task::spawn_blocking(move || map.to_bytes())
        .await
        .map_err(|e| ApiError::internal(format!("serialising the map failed: {e}")))?
        .map_err(|e| ApiError::internal(e.to_string()))?;
    let mut resp = bytes.into_response();
    let h = resp.headers_mut();
    h.insert(
        header::CONTENT_TYPE,
        HeaderValue::from_static("application/json"),
    );
    if let Ok(v) = HeaderValue::from_str(&format!("attachment; filename=\"{id}.json\"")) {
        h.insert(header::CONTENT_DISPOSITION, v);
    }
    Ok(resp)
}

/// Remove a map: unloaded, and its file deleted from the maps folder. Needs the API key, and
/// a server that has one (an open server refuses with 403). The embedded reference map cannot
/// be removed.
#[utoipa::path(
    delete, path = "/v1/maps/{id}", tag = "maps",
    params(("id" = String, Path, description = "Map id"), ("X-Api-Key" = Option<String>, Header, description = "The server's API key, when it has one")),
    responses(
        (status = 204, description = "Removed"),
        (status = 401, description = "API key missing or wrong", body = Problem, content_type = "application/problem+json"),
        (status = 403, description = "The server has no API key: maps cannot be deleted over HTTP", body = Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such map", body = Problem, content_type = "application/problem+json"),
        (status = 409, description = "Not stored in the maps folder (the embedded reference map)", body = Problem, content_type = "application/problem+json"),
        (status = 507, description = "The file could not be removed", body = Problem, content_type = "application/problem+json"),
    )
)]
pub async fn delete_map(
    State(state): State<Arc<AppState>>,
    Path(id): Path<String>,
) -> Result<Response, ApiError> {
    // Deleting is destructive: only a server that checks keys allows it.
    if state.config.api_key.is_none() {
        return Err(ApiError::forbidden(
            "this server has no API key: start it with --api-key to allow deleting maps over HTTP",
        ));
    }
    loaded(&state, &id)?;
    let in_memory = state
        .built_in_memory
        .lock()
        .unwrap_or_else(|p| p.into_inner())
        .remove(&id);
    if !in_memory {
        let st = state.clone();
        let key = id.clone();
        let removed = tokio::task::spawn_blocking(move || {
            st.maps_dir
                .as_ref()
                .map(|d| d.remove(&key))
                .unwrap_or(Ok(false))
        })
        .await
        .map_err(|e| ApiError::internal(format!("removing the map failed: {e}")))?
        .map_err(ApiError::storage)?;
        if !removed {
            return Err(ApiError::conflict(format!(
                "map {id:?} is not stored in the maps folder (the embedded reference map): it cannot be removed"
            )));
        }
    }
    state.unload_map(&id);
    tracing::info!(id = %id, "map removed");
    Ok(StatusCode::NO_CONTENT.into_response())
}

/// The default rig (the reference rig's parameters).
#[utoipa::path(get, path = "/v1/rig", tag = "simulation", responses((status = 200, description = "The reference rig", body = Rig)))]
pub async fn get_rig() -> Json<Rig> {
    Json(Rig::default())
}

/// Liveness.
#[utoipa::path(get, path = "/healthz", tag = "operations", responses((status = 200, description = "Alive", body = Health)))]
pub async fn healthz(State(state): State<Arc<AppState>>) -> Json<Health> {
    let n = state.service.map_count();
    Json(Health {
        status: "ok".into(),
        maps: n,
        map_file_errors: Vec::new(),
    })
}

/// Readiness: maps loaded.
#[utoipa::path(
    get, path = "/readyz", tag = "operations",
    responses((status = 200, description = "Ready", body = Health), (status = 503, description = "No map loaded", body = Health))
)]
pub async fn readyz(State(state): State<Arc<AppState>>) -> (StatusCode, Json<Health>) {
    let n = state.service.map_count();
    let code = super::ready(&state);
    let status = if code == StatusCode::OK {
        "ready"
    } else {
        "not_ready"
    };
    (
        code,
        Json(Health {
            status: status.into(),
            maps: n,
            map_file_errors: state
                .maps_dir
                .as_ref()
                .map(|d| d.errors())
                .unwrap_or_default(),
        }),
    )
}

/// Prometheus metrics.
#[utoipa::path(get, path = "/metrics", tag = "operations", responses((status = 200, description = "Prometheus text format", body = String, content_type = "text/plain")))]
pub async fn metrics(State(state): State<Arc<AppState>>) -> Response {
    let mut text = state.metrics.render();
    if let Some(r) = state.records() {
        let s = r.stats();
        for (name, help, v) in [
            (
                "impactometer_records_written_total",
                "Impact records committed to the record",
                s.written,
            ),
            (
                "impactometer_records_dropped_total",
                "Impact records dropped because the record's queue was full",
                s.dropped_full,
            ),
            (
                "impactometer_records_failed_total",
                "Impact records lost to a failed write",
                s.failed,
            ),
            (
                "impactometer_records_pruned_total",
                "Impact records deleted by the retention policy",
                s.pruned,
            ),
        ] {
            text.push_str(&format!(
                "# HELP {name} {help}\n# TYPE {name} counter\n{name} {v}\n"
            ));
        }
        text.push_str(&format!(
            "# HELP impactometer_records_pending Impact records accepted and not yet committed\n# TYPE impactometer_records_pending gauge\nimpactometer_records_pending {}\n",
            r.pending()
        ));
    }
    let mut resp = text.into_response();
    resp.headers_mut().insert(
        header::CONTENT_TYPE,
        HeaderValue::from_static("text/plain; version=0.0.4; charset=utf-8"),
    );
    resp
}

/// This document.
#[utoipa::path(get, path = "/openapi.json", tag = "operations", responses((status = 200, description = "The OpenAPI 3.1 document", body = Object)))]
pub async fn openapi_json() -> Response {
    let mut resp = super::openapi_json().into_response();
    resp.headers_mut().insert(
        header::CONTENT_TYPE,
        HeaderValue::from_static("application/json"),
    );
    resp
}

/// 404 for unknown routes.
pub async fn not_found(uri: Uri) -> ApiError {
    ApiError::not_found(format!("no route {}; see /openapi.json", uri.path()))
}

/// 405 for known routes with the wrong method.
pub async fn method_not_allowed(method: Method, uri: Uri) -> ApiError {
    ApiError::method_not_allowed(format!(
        "{method} is not allowed on {}; see /openapi.json",
        uri.path()
    ))
}

#[derive(OpenApi)]
#[openapi(
    info(
        title = "impactometer",
        description = "On-line impact load identification for an instrumented pneumatic absorber: the striking mass and velocity from the first milliseconds of contact force, simulations of the rig, response maps. Errors are RFC 9457 problem+json.",
        license(name = "MIT OR Apache-2.0")
    ),
    paths(identify, super::stream::stream, simulate, strategy, list_maps, get_map, get_map_file, post_map, delete_map, post_calibration, super::impacts::list, super::impacts::get_one, super::impacts::delete_one, super::impacts::reidentify_one, super::impacts::reidentify_batch, get_rig, healthz, readyz, metrics, openapi_json),
    components(schemas(Problem, super::stream::StreamStart, crate::record::Page, super::impacts::Reidentification, crate::record::Summary, crate::record::Detail, crate::record::StoredTrace, crate::record::Comparison, crate::record::ComparisonSummary, crate::record::Verdict, crate::record::Door)),
    tags(
        (name = "identification", description = "Mass and velocity from a measured trace"),
        (name = "simulation", description = "The rig's simulator"),
        (name = "strategy", description = "Valve strategies for adaptive impact absorption"),
        (name = "maps", description = "Response maps"),
        (name = "record", description = "The impact record: every identification kept, queryable, identified again with another map"),
        (name = "operations", description = "Health, metrics, this document"),
    )
)]
struct ApiDoc;

/// A valid example trace for the document: 30 kg from 0.2 m at 100 kPa, 25 ms at 10 kHz with
/// a 2 ms pre-trigger, made by the simulator so it is always an identifiable impact.
fn example_trace() -> serde_json::Value {
    let s = Scenario {
        duration_s: 0.025,
        sample_rate_hz: 10_000.0,
        pretrigger_s: 0.002,
        ..Scenario::new(crate::rig::Impact::with_drop_height(30.0, 0.2))
    };
    let force: Vec<f64> = simulate::simulate(&s)
        .map(|sim| {
            sim.trace
                .contact_force_n
                .iter()
                .map(|f| (f * 10.0).round() / 10.0)
                .collect()
        })
        .unwrap_or_default();
    serde_json::json!({ "sample_rate_hz": 10000.0, "force_n": force, "initial_gauge_pressure_pa": 100000.0 })
}

/// The OpenAPI document with request examples that are valid requests.
pub fn openapi() -> utoipa::openapi::OpenApi {
    let mut doc = ApiDoc::openapi();
    doc.info.version = env!("CARGO_PKG_VERSION").to_string();
    let examples: [(&str, serde_json::Value); 4] = [
        (
            "/v1/strategy",
            serde_json::json!({"mass_kg": 55.0, "drop_height_m": 0.5, "initial_gauge_pressure_pa": 100000.0}),
        ),
        ("/v1/identify", example_trace()),
        (
            "/v1/simulate",
            serde_json::json!({"impact": {"mass_kg": 30.0, "drop_height_m": 0.2}, "duration_s": 0.05, "sample_rate_hz": 10000.0}),
        ),
        (
            "/v1/maps",
            serde_json::json!({"id": "small", "description": "3 x 3 at 100 kPa", "source": {"source": "simulation", "settings": {
                "pressure_nodes_pa": [100000.0], "mass_kg": {"min": 10.0, "max": 50.0, "count": 3},
                "velocity_m_s": {"min": 1.0, "max": 3.0, "count": 3}, "sample_rate_hz": 50000.0, "duration_s": 0.06,
                "pretrigger_s": 0.002, "tolerances": {"rtol": 1e-6, "atol": 1e-6, "max_step_s": 0.001, "max_steps": 2000000}}}}),
        ),
    ];
    for (path, ex) in examples {
        if let Some(item) = doc.paths.paths.get_mut(path) {
            if let Some(op) = item.post.as_mut() {
                if let Some(body) = op.request_body.as_mut() {
                    if let Some(c) = body.content.get_mut("application/json") {
                        c.example = Some(ex);
                    }
                }
            }
        }
    }
    doc
}
