//! `POST /v1/identify`: a trace in any accepted format, its options from the body and the
//! query, through the door.

#[allow(unused_imports)]
use super::*;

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
    /// Anytime: what makes the estimates, `bins` (the default) or `waveform`.
    #[serde(default)]
    pub estimator: Option<crate::identify::anytime::Estimator>,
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
    /// The instrumented-impact analysis in the answer (peak force, deflection, absorbed energy, restitution, ...): default true.
    #[serde(default)]
    pub analysis: Option<bool>,
    /// CFC filter (SAE J211-1 / ISO 6487) applied to the force before the analysis: `cfc60`, `cfc180`, `cfc600`, `cfc1000` (default none).
    #[serde(default)]
    pub analysis_cfc: Option<crate::analysis::cfc::Cfc>,
    /// The analysis's histories (time, force, velocity, deflection, energy) in the answer (default false).
    #[serde(default)]
    pub analysis_curves: Option<bool>,
    /// The striking mass as the lab knows it (kg, weighed): the answer conditions on it and checks the trace against it.
    #[serde(default)]
    pub known_mass_kg: Option<f64>,
    /// Its one-sigma uncertainty (kg; default 0: exact).
    #[serde(default)]
    pub known_mass_sigma_kg: Option<f64>,
    /// The contact velocity as the lab knows it (m/s, down positive; a light gate).
    #[serde(default)]
    pub known_velocity_m_s: Option<f64>,
    /// Its one-sigma uncertainty (m/s; default 0: exact).
    #[serde(default)]
    pub known_velocity_sigma_m_s: Option<f64>,
    /// The measurement chain between the impact and the samples: per channel the sensitivity
    /// and its tolerance, the sensor's resonance and the front-end filter, the DAQ's
    /// anti-alias filter and converter, a software CFC filter, the mains frequency
    /// (`{"mains_hz": 50}` removes 50 Hz hum and weights the baseline's noise spectrum); see
    /// docs/identification.md. Default: the ideal chain.
    #[serde(default)]
    pub chain: Option<crate::identify::chain::Chain>,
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
    /// The identification conditioned on what the lab stated (`known_mass_kg`,
    /// `known_velocity_m_s`) and whether the trace agrees; absent when nothing was stated.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub known: Option<crate::analysis::known::Conditioned>,
    /// The instrumented-impact analysis; absent with `analysis: false`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub analysis: Option<crate::analysis::impact::ImpactAnalysis>,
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
    /// CSV columns by number or name with units, e.g. `force=2:kN,accel=3:g,time=1:ms`.
    pub columns: Option<String>,
    /// The group of a TDMS file (or MAT struct) holding the channels.
    pub group: Option<String>,
    /// The force channel's name in a TDMS, MAT or MDF4 file.
    pub force_channel: Option<String>,
    /// The piston acceleration channel's name; empty for none.
    pub acceleration_channel: Option<String>,
    /// `window` (default) or `anytime`.
    pub decide: Option<Decide>,
    /// Anytime: the mass's 2-sigma relative tolerance (0.04).
    pub mass_tolerance: Option<f64>,
    /// Anytime: the velocity's (0.005).
    pub velocity_tolerance: Option<f64>,
    /// Anytime: the deadline after contact (s).
    pub deadline_s: Option<f64>,
    /// Anytime: the estimator, `bins` or `waveform`.
    pub estimator: Option<crate::identify::anytime::Estimator>,
    /// Test id for the impact record.
    pub test_id: Option<String>,
    /// Labels for the impact record, comma-separated.
    pub labels: Option<String>,
    /// Keep this identification in the impact record (default true).
    pub record: Option<bool>,
    /// The instrumented-impact analysis in the answer (peak force, deflection, absorbed energy, restitution, ...): default true.
    pub analysis: Option<bool>,
    /// CFC filter (SAE J211-1 / ISO 6487) applied to the force before the analysis: `cfc60`, `cfc180`, `cfc600`, `cfc1000` (default none).
    pub analysis_cfc: Option<crate::analysis::cfc::Cfc>,
    /// The analysis's histories (time, force, velocity, deflection, energy) in the answer (default false).
    pub analysis_curves: Option<bool>,
    /// The striking mass as the lab knows it (kg, weighed): the answer conditions on it and checks the trace against it.
    pub known_mass_kg: Option<f64>,
    /// Its one-sigma uncertainty (kg; default 0: exact).
    pub known_mass_sigma_kg: Option<f64>,
    /// The contact velocity as the lab knows it (m/s, down positive; a light gate).
    pub known_velocity_m_s: Option<f64>,
    /// Its one-sigma uncertainty (m/s; default 0: exact).
    pub known_velocity_sigma_m_s: Option<f64>,
    /// The site's mains frequency, 50 or 60 (Hz): the chain's `mains_hz` (hum removed from
    /// the baseline's estimate, the noise spectrum weighting the fit). The query carries only
    /// this part of the chain; the rest is the JSON body's `chain`.
    pub mains_hz: Option<f64>,
    /// The whole measurement chain as a JSON object (URL-encoded), the body's `chain`'s form,
    /// e.g. `{"force":{"front_end":{"kind":"butterworth","order":4,"cutoff_hz":1000}}}`: for
    /// a file body (CSV, UFF, TDMS, MAT, MDF4) the one way to declare it. With `mains_hz` or
    /// the body's `chain`, a field given twice must agree.
    pub chain: Option<String>,
    /// The body is a recording of several impacts (a test series, a stream saved to disk):
    /// each impact is found and identified in its own window, and the answer is
    /// `{"impacts": [...]}` (a `RecordingResponse`), one identification per impact; each
    /// is recorded, its test id suffixed `#N` when there are several (default false).
    pub recording: Option<bool>,
}

impl IdentifyQuery {
    /// How to read a file body (the library's one conversion, as the CLI's flags).
    fn read_params(&self) -> crate::ingest::ReadParams {
        crate::ingest::ReadParams {
            sample_rate_hz: self.sample_rate_hz,
            initial_gauge_pressure_pa: self.initial_gauge_pressure_pa,
            force_units: self.force_units.clone(),
            acceleration_units: self.acceleration_units.clone(),
            columns: self.columns.clone(),
            group: self.group.clone(),
            force_channel: self.force_channel.clone(),
            acceleration_channel: self.acceleration_channel.clone(),
        }
    }

    /// The query's chain: `chain` (JSON, field errors named `chain.PATH`) merged with
    /// `mains_hz`.
    fn chain(&self) -> Result<Option<crate::identify::chain::Chain>, ApiError> {
        use crate::identify::chain::Chain;
        let declared = match &self.chain {
            None => None,
            Some(text) => {
                let mut de = serde_json::Deserializer::from_str(text);
                let c: Chain = serde_path_to_error::deserialize(&mut de).map_err(|e| {
                        let path = e.path().to_string();
                        let field = if path == "." || path.is_empty() {
                            "chain".to_string()
                        } else {
                            format!("chain.{path}")
                        };
                        ApiError::invalid(
                            &field,
                            format!(
                                "{}: accepted, the chain as a JSON object (URL-encoded), as the body's `chain`",
                                e.into_inner()
                            ),
                        )
                    })?;
                de.end().map_err(|e| {
                    ApiError::invalid(
                        "chain",
                        format!("{e}: accepted, one JSON object and nothing after it"),
                    )
                })?;
                Some(c)
            }
        };
        let mains = self.mains_hz.map(|f| Chain {
            mains_hz: Some(f),
            ..Default::default()
        });
        Ok(match (mains, declared) {
            (Some(m), Some(c)) => Some(m.merged(&c)?),
            (m, c) => m.or(c),
        })
    }

    /// The query's identification options (labels split at commas).
    fn params(&self) -> Result<IdentifyParams, ApiError> {
        Ok(IdentifyParams {
            map_id: self.map_id.clone(),
            method: self.method,
            feature_set: self.feature_set,
            initial_gauge_pressure_pa: self.initial_gauge_pressure_pa,
            decide: self.decide,
            mass_tolerance: self.mass_tolerance,
            velocity_tolerance: self.velocity_tolerance,
            deadline_s: self.deadline_s,
            estimator: self.estimator,
            test_id: self.test_id.clone(),
            labels: self.labels.as_deref().map(Tags::split_labels),
            record: self.record,
            analysis: self.analysis,
            analysis_cfc: self.analysis_cfc,
            analysis_curves: self.analysis_curves,
            known_mass_kg: self.known_mass_kg,
            known_mass_sigma_kg: self.known_mass_sigma_kg,
            known_velocity_m_s: self.known_velocity_m_s,
            known_velocity_sigma_m_s: self.known_velocity_sigma_m_s,
            chain: self.chain()?,
        })
    }

    /// The parameter names (from the OpenAPI description, so the list cannot drift).
    fn names() -> Vec<String> {
        <IdentifyQuery as utoipa::IntoParams>::into_params(|| None)
            .into_iter()
            .map(|p| p.name)
            .collect()
    }
}

impl IdentifyRequest {
    /// The body's identification options.
    pub(crate) fn params(&self) -> IdentifyParams {
        IdentifyParams {
            map_id: self.map_id.clone(),
            method: self.method,
            feature_set: self.feature_set,
            initial_gauge_pressure_pa: self.initial_gauge_pressure_pa,
            decide: self.decide,
            mass_tolerance: self.mass_tolerance,
            velocity_tolerance: self.velocity_tolerance,
            deadline_s: self.deadline_s,
            estimator: self.estimator,
            test_id: self.test_id.clone(),
            labels: self.labels.clone(),
            record: self.record,
            analysis: self.analysis,
            analysis_cfc: self.analysis_cfc,
            analysis_curves: self.analysis_curves,
            known_mass_kg: self.known_mass_kg,
            known_mass_sigma_kg: self.known_mass_sigma_kg,
            known_velocity_m_s: self.known_velocity_m_s,
            known_velocity_sigma_m_s: self.known_velocity_sigma_m_s,
            chain: self.chain,
        }
    }
}

/// The file format a body's content type names (`None`: JSON, the API's own trace).
pub fn file_format(mime: &str) -> Option<crate::ingest::Format> {
    use crate::ingest::Format;
    match mime {
        "text/csv" => Some(Format::Csv),
        "application/x-uff" => Some(Format::Uff),
        "application/x-tdms" => Some(Format::Tdms),
        "application/x-matlab-data" => Some(Format::Mat),
        "application/x-mdf" | "application/mf4" => Some(Format::Mdf4),
        // Told by its first bytes (UFF 58b when none matches).
        "application/octet-stream" => Some(Format::Uff),
        _ => None,
    }
}

/// Where an HTTP identification came from, for the record: the route, the request id and the
/// client the headers name.
pub(super) fn http_source(headers: &HeaderMap, route: &str, tags: crate::record::Tags) -> Source {
    Source {
        door: Door::Http,
        route: route.into(),
        request_id: header_text(headers, "x-request-id"),
        client: header_text(headers, "x-client").or_else(|| header_text(headers, "user-agent")),
        stream_sample_index: None,
        tags,
    }
}

/// The format of a file body: its content type's, or for `application/octet-stream` its
/// first bytes' (UFF 58b when none matches).
pub fn body_format(mime: &str, bytes: &[u8]) -> crate::ingest::Format {
    use crate::ingest::Format;
    match file_format(mime) {
        Some(Format::Uff) if mime == "application/octet-stream" => {
            Format::sniff(bytes).unwrap_or(Format::Uff)
        }
        Some(f) => f,
        None => Format::Uff,
    }
}

/// The identify body in any accepted format: the trace, the options for the door, and the room
/// the body holds in the server's body budget until the answer is sent.
pub struct TraceBody {
    /// The trace.
    pub input: TraceInput,
    /// The options resolved by the door (map, method, decision, tags, record).
    pub resolved: Resolved,
    /// Room in the body budget.
    pub room: Option<crate::api::memory::BodyRoom>,
    /// The body is a recording of several impacts (`?recording=true`).
    pub recording: bool,
}

impl axum::extract::FromRequest<Arc<AppState>> for TraceBody {
    type Rejection = ApiError;

    async fn from_request(
        req: axum::extract::Request,
        state: &Arc<AppState>,
    ) -> Result<Self, ApiError> {
        let ct = req
            .headers()
            .get(header::CONTENT_TYPE)
            .and_then(|v| v.to_str().ok())
            .unwrap_or("")
            .to_ascii_lowercase();
        let mime = ct.split(';').next().unwrap_or("").trim().to_string();
        // The query applies to every body type: an option there is used (or refused when the
        // body says otherwise), never dropped.
        let names = IdentifyQuery::names();
        let names: Vec<&str> = names.iter().map(String::as_str).collect();
        let q: IdentifyQuery = query_params(req.uri(), &names)?;
        let recording = q.recording.unwrap_or(false);
        let file_format = file_format(&mime);
        let (input, params, warnings, room) = if file_format.is_none() {
            if let Some(f) = [
                ("force_units", q.force_units.is_some()),
                ("acceleration_units", q.acceleration_units.is_some()),
                ("columns", q.columns.is_some()),
                ("group", q.group.is_some()),
                ("force_channel", q.force_channel.is_some()),
                ("acceleration_channel", q.acceleration_channel.is_some()),
            ]
            .iter()
            .find(|f| f.1)
            {
                return Err(ApiError::invalid(
                    f.0,
                    "applies to file bodies only (CSV, UFF, TDMS, MAT, MDF4); a JSON trace is in N and m/s^2",
                ));
            }
            let ApiJson(r) = ApiJson::<IdentifyRequest>::from_request(req, state).await?;
            if let Some(rate) = q.sample_rate_hz {
                if rate != r.sample_rate_hz {
                    return Err(ApiError::invalid(
                        "sample_rate_hz",
                        format!(
                            "given twice with different values ({} in the body and {rate} in the query): give it once",
                            r.sample_rate_hz
                        ),
                    ));
                }
            }
            let params = r.params().merge(q.params()?, "query")?;
            let input = TraceInput {
                sample_rate_hz: r.sample_rate_hz,
                force_n: r.force_n,
                piston_acceleration_m_s2: r.piston_acceleration_m_s2,
                initial_gauge_pressure_pa: params.initial_gauge_pressure_pa,
            };
            (input, params, Vec::new(), None)
        } else {
            let (bytes, room) = crate::api::error::read_body(req, state).await?;
            let opts = q.read_params().options()?;
            let format = body_format(&mime, &bytes);
            let (input, md) = crate::ingest::read(format, &bytes, &opts)?;
            drop(bytes);
            let mut params = q.params()?;
            // The test id the file states, when the request gives none.
            if params.test_id.is_none() {
                params.test_id = md.test_id.clone();
            }
            let warnings = md.warnings;
            (input, params, warnings, room)
        };
        let resolved = state
            .service
            .resolve(&params, DefaultDecide::Window, warnings)?;
        Ok(TraceBody {
            input,
            resolved,
            room,
            recording,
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
        content((IdentifyRequest = "application/json"), (String = "text/csv"), (String = "application/x-uff"), (String = "application/x-tdms"), (String = "application/x-matlab-data"), (String = "application/x-mdf"), (String = "application/octet-stream"))
    ),
    responses(
        (status = 200, description = "The identified impact (an `IdentifyResponse`); with `recording=true`, one per impact of the recording (a `RecordingResponse`)", body = IdentifyAnswer,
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
    if body.recording {
        return super::recording::identify_recording(state, headers, body).await;
    }
    let TraceBody {
        input,
        resolved:
            Resolved {
                options: opts,
                tags,
                record,
            },
        room: _room,
        recording: _,
    } = body;
    let source = http_source(&headers, "POST /v1/identify", tags);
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
        known: outcome.known,
        analysis: outcome.analysis,
    })
    .into_response();
    resp.headers_mut()
        .insert("x-impact-record", HeaderValue::from_static(kept));
    Ok(resp)
}
