//! Route handlers, request/response bodies and the OpenAPI document.

use std::sync::Arc;

use axum::extract::{Path, State};
use axum::http::{header, HeaderMap, HeaderValue, Method, StatusCode, Uri};
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde::{Deserialize, Serialize};
use utoipa::{OpenApi, ToSchema};

use super::error::{ApiError, ApiJson, Problem};
use super::AppState;
use crate::identify::features::{FeatureConfig, FeatureSet};
use crate::identify::{self, Identification, Method as IdMethod, Options, TraceInput};
use crate::maps::{self, Generation, LabelledTrace, MapFile, SimulationSpec};
use crate::rig::Rig;
use crate::signal::analysis::{self, Summary};
use crate::signal::Trace;
use crate::simulate::{self, Scenario};
use crate::solver::Stats;
use crate::strategy::{self, Recommendation, StrategyOptions};

/// A trace to identify.
#[derive(Debug, Clone, Deserialize, Serialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct IdentifyRequest {
    /// Sampling rate of both channels (Hz), 1e3 to 1e6.
    pub sample_rate_hz: f64,
    /// Contact force (N), pre-trigger baseline included; 32 to 1,000,000 samples.
    pub force_n: Vec<f64>,
    /// Piston acceleration (m/s^2), same length; needed by `peak_to_peak`.
    #[serde(default)]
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
}

/// A valve strategy for one impact.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct StrategyRequest {
    /// Striking mass (kg).
    pub mass_kg: f64,
    /// Impact velocity (m/s); or `drop_height_m`.
    #[serde(default)]
    pub velocity_m_s: Option<f64>,
    /// Drop height (m).
    #[serde(default)]
    pub drop_height_m: Option<f64>,
    /// Initial gauge pressure (Pa); default: the reference rig's.
    #[serde(default)]
    pub initial_gauge_pressure_pa: Option<f64>,
    /// Decision instant, valve lag, stroke margin, regulator gain.
    #[serde(default)]
    pub options: Option<StrategyOptions>,
    /// Optimise by direct simulation and return the three force histories (slower), instead
    /// of interpolating the strategy map.
    #[serde(default)]
    pub simulate: bool,
}

/// The contact force under each strategy, sampled at 10 kHz from first contact.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct Histories {
    /// Sampling rate (Hz).
    pub sample_rate_hz: f64,
    /// Valve closed (N).
    pub closed_contact_force_n: Vec<f64>,
    /// Best constant opening (N).
    pub constant_opening_contact_force_n: Vec<f64>,
    /// Real-time control (N).
    pub real_time_contact_force_n: Vec<f64>,
}

/// The recommendation, and the force histories when simulated.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct StrategyResponse {
    /// The recommended strategy and the three predictions.
    pub recommendation: Recommendation,
    /// Force histories (with `simulate: true`).
    pub histories: Option<Histories>,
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

/// A loaded map: identity, ranges and provenance.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct MapInfo {
    /// Identifier.
    pub id: String,
    /// Description.
    pub description: String,
    /// SHA-256 checksum of the map document.
    pub checksum: String,
    /// Initial gauge pressure range [min, max] (Pa) and node count.
    pub pressure_pa: AxisInfo,
    /// Mass range (kg).
    pub mass_kg: AxisInfo,
    /// Velocity range (m/s).
    pub velocity_m_s: AxisInfo,
    /// Feature names.
    pub features: Vec<String>,
    /// Extractor options.
    pub feature_config: FeatureConfig,
    /// The rig it was made for.
    pub rig: Rig,
    /// How it was made.
    pub generation: Generation,
}

/// One axis of a map.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct AxisInfo {
    /// Lowest node.
    pub min: f64,
    /// Highest node.
    pub max: f64,
    /// Number of nodes.
    pub nodes: usize,
}

/// How to build a new map.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
#[serde(tag = "source", rename_all = "snake_case", deny_unknown_fields)]
pub enum MapSource {
    /// Simulate a grid on the project's simulator.
    Simulation {
        /// The grid and simulation settings.
        settings: SimulationSpec,
    },
    /// From labelled measured traces covering a full grid.
    Measurements {
        /// The traces.
        traces: Vec<LabelledTrace>,
    },
}

/// A request to build and load a map.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct BuildMapRequest {
    /// New map's id: 1-64 of a-z, 0-9, `-`, `_`.
    pub id: String,
    /// Description.
    #[serde(default)]
    pub description: String,
    /// Rig (partial; defaults from the reference rig).
    #[serde(default)]
    pub rig: Rig,
    /// Where the map comes from.
    pub source: MapSource,
}

/// Liveness/readiness.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct Health {
    /// `ok`, `ready` or `not_ready`.
    pub status: String,
    /// Maps loaded.
    pub maps: usize,
}

fn info(m: &MapFile) -> MapInfo {
    let ax = |a: &crate::identify::response_map::Axis| AxisInfo {
        min: a.min(),
        max: a.max(),
        nodes: a.len(),
    };
    MapInfo {
        id: m.id.clone(),
        description: m.description.clone(),
        checksum: m.checksum.clone(),
        pressure_pa: ax(&m.map.pressure),
        mass_kg: ax(&m.map.mass),
        velocity_m_s: ax(&m.map.velocity),
        features: m.features.names(),
        feature_config: m.features,
        rig: m.rig,
        generation: m.generation.clone(),
    }
}

/// Query parameters of `POST /v1/identify` for CSV and UFF bodies (JSON bodies carry them inside).
#[derive(Debug, Clone, Default, Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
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
}

/// The identify body in any accepted format, as an [`IdentifyRequest`].
pub struct TraceBody(pub IdentifyRequest);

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
        if mime == "application/json"
            || mime.is_empty()
            || !matches!(
                mime.as_str(),
                "text/csv" | "application/x-uff" | "application/octet-stream"
            )
        {
            let ApiJson(r) = ApiJson::<IdentifyRequest>::from_request(req, state).await?;
            return Ok(TraceBody(r));
        }
        let q: IdentifyQuery = match req.uri().query() {
            Some(qs) => serde_urlencoded_like(qs)?,
            None => IdentifyQuery::default(),
        };
        let bytes = super::error::read_body(req, state).await?;
        let trace = if mime == "text/csv" {
            crate::ingest::csv(&bytes, q.sample_rate_hz, q.initial_gauge_pressure_pa)?
        } else {
            crate::ingest::uff(&bytes, q.initial_gauge_pressure_pa)?
        };
        Ok(TraceBody(IdentifyRequest {
            sample_rate_hz: trace.sample_rate_hz,
            force_n: trace.force_n,
            piston_acceleration_m_s2: trace.piston_acceleration_m_s2,
            initial_gauge_pressure_pa: trace.initial_gauge_pressure_pa,
            method: q.method,
            feature_set: q.feature_set,
            map_id: q.map_id,
        }))
    }
}

fn word<T: serde::de::DeserializeOwned>(k: &str, v: &str) -> Result<T, ApiError> {
    serde_json::from_value(serde_json::Value::String(v.to_string()))
        .map_err(|_| ApiError::invalid(k.to_string(), format!("{v:?} is not accepted")))
}

fn serde_urlencoded_like(qs: &str) -> Result<IdentifyQuery, ApiError> {
    let mut q = IdentifyQuery::default();
    for pair in qs.split('&').filter(|p| !p.is_empty()) {
        let (k, v) = pair.split_once('=').unwrap_or((pair, ""));
        let num = |v: &str| {
            v.parse::<f64>()
                .ok()
                .filter(|x| x.is_finite())
                .ok_or_else(|| {
                    ApiError::invalid(k.to_string(), format!("{v:?} is not a finite number"))
                })
        };
        match k {
            "sample_rate_hz" => q.sample_rate_hz = Some(num(v)?),
            "initial_gauge_pressure_pa" => q.initial_gauge_pressure_pa = Some(num(v)?),
            "method" => q.method = Some(word(k, v)?),
            "feature_set" => q.feature_set = Some(word(k, v)?),
            "map_id" => q.map_id = Some(v.to_string()),
            other => return Err(ApiError::invalid(other.to_string(), "unknown query parameter; accepted: sample_rate_hz, initial_gauge_pressure_pa, method, feature_set, map_id")),
        }
    }
    Ok(q)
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
        (status = 200, description = "The identified impact", body = IdentifyResponse),
        (status = 400, description = "Malformed JSON", body = Problem, content_type = "application/problem+json"),
        (status = 413, description = "Body over the limit", body = Problem, content_type = "application/problem+json"),
        (status = 415, description = "Not an accepted content type", body = Problem, content_type = "application/problem+json"),
        (status = 422, description = "Invalid field, no impact, trace too short, unknown map, method not applicable", body = Problem, content_type = "application/problem+json"),
        (status = 503, description = "Overloaded or timed out", body = Problem, content_type = "application/problem+json"),
    )
)]
pub async fn identify(
    State(state): State<Arc<AppState>>,
    TraceBody(req): TraceBody,
) -> Result<Json<IdentifyResponse>, ApiError> {
    let map = state.map(req.map_id.as_deref())?;
    let input = TraceInput {
        sample_rate_hz: req.sample_rate_hz,
        force_n: req.force_n,
        piston_acceleration_m_s2: req.piston_acceleration_m_s2,
        initial_gauge_pressure_pa: req.initial_gauge_pressure_pa,
    };
    input.validate()?;
    let opts = Options {
        method: req.method.unwrap_or_default(),
        feature_set: req.feature_set.unwrap_or_default(),
    };
    let map_rig = map.rig;
    let (result, micros) = state
        .compute(move || {
            let t0 = std::time::Instant::now();
            let r = identify::identify(&input, &map, &opts);
            (r, t0.elapsed().as_secs_f64() * 1e6)
        })
        .await?;
    let mut identification = result?;
    state.metrics.identified(identification.method);
    let valve_strategy = match &state.strategy {
        Some(sm) if same_rig(&sm.rig, &map_rig) => {
            let mut rec = sm.recommend(
                identification.initial_gauge_pressure_pa,
                identification.mass_kg,
                identification.velocity_m_s,
            );
            if identification.decision_time_s > sm.options.decision_time_s + 1e-3 {
                rec.note = format!(
                    "the features were complete at {:.1} ms, later than the {:.1} ms the strategy map assumes: {}",
                    identification.decision_time_s * 1e3,
                    sm.options.decision_time_s * 1e3,
                    rec.note
                );
            }
            Some(rec)
        }
        _ => {
            identification
                .warnings
                .push("no strategy map for this map's rig: no valve recommendation".into());
            None
        }
    };
    Ok(Json(IdentifyResponse {
        identification,
        compute_time_us: micros,
        valve_strategy,
    }))
}

/// Rigs equal in everything but the charge (the strategy map spans pressures).
fn same_rig(a: &Rig, b: &Rig) -> bool {
    let mut a = *a;
    a.initial_gauge_pressure_pa = b.initial_gauge_pressure_pa;
    a == *b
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
    let (m, v) = crate::rig::Impact {
        mass_kg: req.mass_kg,
        velocity_m_s: req.velocity_m_s,
        drop_height_m: req.drop_height_m,
    }
    .resolve()?;
    let mut rig = Rig::default();
    if let Some(p) = req.initial_gauge_pressure_pa {
        rig.initial_gauge_pressure_pa = p;
    }
    rig.validate()
        .map_err(|e| ApiError::invalid(format!("rig.{}", e.field), e.message))?;
    if !req.simulate {
        let sm = state.strategy.clone().ok_or_else(|| {
            ApiError::invalid("simulate", "no strategy map is loaded: send simulate: true")
        })?;
        if req.options.is_some_and(|o| o != sm.options) {
            return Err(ApiError::invalid("options", "the strategy map was made with other options: send simulate: true to optimise with these"));
        }
        return Ok(Json(StrategyResponse {
            recommendation: sm.recommend(rig.initial_gauge_pressure_pa, m, v),
            histories: None,
        }));
    }
    let opts = req.options.unwrap_or_default();
    opts.validate(&rig)?;
    let (rec, hist) = state
        .compute(move || -> Result<_, crate::SimError> {
            let rec = strategy::optimize(&rig, m, v, &opts)?;
            let [c, k, r] = strategy::histories(&rig, m, v, &rec, &opts)?;
            Ok((
                rec,
                Histories {
                    sample_rate_hz: c.sample_rate_hz,
                    closed_contact_force_n: c.contact_force_n,
                    constant_opening_contact_force_n: k.contact_force_n,
                    real_time_contact_force_n: r.contact_force_n,
                },
            ))
        })
        .await??;
    Ok(Json(StrategyResponse {
        recommendation: rec,
        histories: Some(hist),
    }))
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
    scenario.validate()?;
    let cfg = &state.config;
    if scenario.duration_s > cfg.max_simulation_duration_s {
        return Err(ApiError::invalid(
            "duration_s",
            format!(
                "got {}, accepted: at most {} s on this server",
                scenario.duration_s, cfg.max_simulation_duration_s
            ),
        ));
    }
    let samples = ((scenario.duration_s + scenario.pretrigger_s) * scenario.sample_rate_hz).floor()
        as usize
        + 1;
    if samples > cfg.max_simulation_samples {
        return Err(ApiError::invalid(
            "sample_rate_hz",
            format!("(duration_s + pretrigger_s) * sample_rate_hz gives {samples} samples, accepted: at most {} on this server", cfg.max_simulation_samples),
        ));
    }
    let csv = headers
        .get(header::ACCEPT)
        .and_then(|v| v.to_str().ok())
        .map(|a| a.contains("text/csv"))
        .unwrap_or(false);
    let stroke = scenario.rig.stroke_m;
    let sim = state
        .compute(move || simulate::simulate(&scenario))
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
    let maps = state.maps.read().unwrap_or_else(|p| p.into_inner());
    Json(maps.values().map(|m| info(m)).collect())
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
    let maps = state.maps.read().unwrap_or_else(|p| p.into_inner());
    maps.get(&id)
        .map(|m| Json(info(m)))
        .ok_or_else(|| ApiError::not_found(format!("no map {id:?} is loaded")))
}

fn valid_id(id: &str) -> bool {
    (1..=64).contains(&id.len())
        && id
            .bytes()
            .all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || b == b'-' || b == b'_')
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
    headers: HeaderMap,
    ApiJson(req): ApiJson<BuildMapRequest>,
) -> Result<Response, ApiError> {
    if let Some(key) = &state.config.api_key {
        let given = headers
            .get("x-api-key")
            .and_then(|v| v.to_str().ok())
            .map(|s| s.to_string())
            .or_else(|| {
                headers
                    .get(header::AUTHORIZATION)
                    .and_then(|v| v.to_str().ok())
                    .and_then(|s| s.strip_prefix("Bearer "))
                    .map(|s| s.to_string())
            });
        if given.as_deref() != Some(key.as_str()) {
            return Err(ApiError::unauthorized());
        }
    }
    if !valid_id(&req.id) {
        return Err(ApiError::invalid(
            "id",
            "accepted: 1 to 64 characters of a-z, 0-9, '-', '_'",
        ));
    }
    req.rig
        .validate()
        .map_err(|e| ApiError::invalid(format!("rig.{}", e.field), e.message))?;
    {
        let maps = state.maps.read().unwrap_or_else(|p| p.into_inner());
        if maps.contains_key(&req.id) {
            return Err(ApiError::conflict(format!(
                "a map {:?} is already loaded",
                req.id
            )));
        }
        if maps.len() >= state.config.max_maps {
            return Err(ApiError::conflict(format!(
                "the server holds its maximum of {} maps",
                state.config.max_maps
            )));
        }
    }
    if let MapSource::Simulation { settings } = &req.source {
        let n = settings.scenarios();
        if n > state.config.max_map_scenarios {
            return Err(ApiError::invalid(
                "source.settings",
                format!(
                    "{n} scenarios, accepted: at most {} on this server",
                    state.config.max_map_scenarios
                ),
            ));
        }
        if !(settings.duration_s.is_finite()
            && settings.duration_s > 0.0
            && settings.duration_s <= state.config.max_simulation_duration_s)
        {
            return Err(ApiError::invalid(
                "source.settings.duration_s",
                format!(
                    "accepted: (0, {}] s",
                    state.config.max_simulation_duration_s
                ),
            ));
        }
        if !(settings.sample_rate_hz.is_finite() && (1e3..=2e5).contains(&settings.sample_rate_hz))
        {
            return Err(ApiError::invalid(
                "source.settings.sample_rate_hz",
                "accepted: [1000, 200000] Hz",
            ));
        }
        if !(settings.pretrigger_s.is_finite() && (0.0..=0.05).contains(&settings.pretrigger_s)) {
            return Err(ApiError::invalid(
                "source.settings.pretrigger_s",
                "accepted: [0, 0.05] s",
            ));
        }
        settings.tolerances.validate()?;
    }
    let cfg = FeatureConfig::default();
    let BuildMapRequest {
        id,
        description,
        rig,
        source,
    } = req;
    let built = state
        .compute(move || match source {
            MapSource::Simulation { settings } => {
                maps::build_from_simulation(&id, &description, &rig, &cfg, &settings, || {})
            }
            MapSource::Measurements { traces } => {
                maps::build_from_measurements(&id, &description, &rig, &cfg, &traces)
            }
        })
        .await?
        .map_err(|e| ApiError::invalid("source", e.0))?;
    let body = info(&built);
    {
        let mut maps = state.maps.write().unwrap_or_else(|p| p.into_inner());
        if maps.contains_key(&built.id) {
            return Err(ApiError::conflict(format!(
                "a map {:?} is already loaded",
                built.id
            )));
        }
        tracing::info!(id = %built.id, checksum = %built.checksum, "map built and loaded");
        maps.insert(built.id.clone(), Arc::new(built));
        state.metrics.set_maps_loaded(maps.len());
    }
    Ok((StatusCode::CREATED, Json(body)).into_response())
}

/// The default rig (the reference rig's parameters).
#[utoipa::path(get, path = "/v1/rig", tag = "simulation", responses((status = 200, description = "The reference rig", body = Rig)))]
pub async fn get_rig() -> Json<Rig> {
    Json(Rig::default())
}

/// Liveness.
#[utoipa::path(get, path = "/healthz", tag = "operations", responses((status = 200, description = "Alive", body = Health)))]
pub async fn healthz(State(state): State<Arc<AppState>>) -> Json<Health> {
    let n = state.maps.read().map(|m| m.len()).unwrap_or(0);
    Json(Health {
        status: "ok".into(),
        maps: n,
    })
}

/// Readiness: maps loaded.
#[utoipa::path(
    get, path = "/readyz", tag = "operations",
    responses((status = 200, description = "Ready", body = Health), (status = 503, description = "No map loaded", body = Health))
)]
pub async fn readyz(State(state): State<Arc<AppState>>) -> (StatusCode, Json<Health>) {
    let n = state.maps.read().map(|m| m.len()).unwrap_or(0);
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
        }),
    )
}

/// Prometheus metrics.
#[utoipa::path(get, path = "/metrics", tag = "operations", responses((status = 200, description = "Prometheus text format", body = String, content_type = "text/plain")))]
pub async fn metrics(State(state): State<Arc<AppState>>) -> Response {
    let mut resp = state.metrics.render().into_response();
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
    paths(identify, super::stream::stream, simulate, strategy, list_maps, get_map, post_map, get_rig, healthz, readyz, metrics, openapi_json),
    components(schemas(Problem, super::stream::StreamStart)),
    tags(
        (name = "identification", description = "Mass and velocity from a measured trace"),
        (name = "simulation", description = "The rig's simulator"),
        (name = "strategy", description = "Valve strategies for adaptive impact absorption"),
        (name = "maps", description = "Response maps"),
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
