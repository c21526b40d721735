//! `POST /v1/read`: a trace file read exactly as `POST /v1/identify` reads it, its samples
//! returned (the page draws these, so it needs no reader of its own).

#[allow(unused_imports)]
use super::*;

/// Query parameters of `POST /v1/read`: how to read a file body (those of `/v1/identify`).
#[derive(Debug, Clone, Default, Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
pub struct ReadQuery {
    /// Sampling rate (Hz), for a CSV without time stamps.
    pub sample_rate_hz: Option<f64>,
    /// Initial gauge pressure (Pa), overriding the file's.
    pub initial_gauge_pressure_pa: Option<f64>,
    /// Unit of UFF force records without a unit label: `N` or `kN`.
    pub force_units: Option<String>,
    /// Unit of UFF acceleration records without a unit label: `m/s^2` or `g`.
    pub acceleration_units: Option<String>,
    /// CSV columns by number or name with units, e.g. `force=2:kN,accel=3:g,time=1:ms`.
    pub columns: Option<String>,
    /// The group of a TDMS file (or MAT struct) holding the channels.
    pub group: Option<String>,
    /// The force channel's name in a TDMS, MAT or MDF4 file.
    pub force_channel: Option<String>,
    /// The piston acceleration channel's name; empty for none.
    pub acceleration_channel: Option<String>,
}

/// One channel as the server read it.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct ChannelRead {
    /// `time`, `force` or `accel`.
    pub role: String,
    /// Its name in the file (column header, `group/channel`, variable name).
    pub name: String,
    /// The unit it was written in (converted to s, N or m/s^2).
    pub unit: String,
}

/// A trace as the server reads it: the samples `/v1/identify` would identify.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct TraceRead {
    /// The format read: `json`, `csv`, `uff`, `tdms`, `mat` or `mdf4`.
    pub format: String,
    /// Sampling rate (Hz).
    pub sample_rate_hz: f64,
    /// Contact force (N).
    pub force_n: Vec<f64>,
    /// Piston acceleration (m/s^2), when the file holds one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub piston_acceleration_m_s2: Option<Vec<f64>>,
    /// Initial gauge pressure the file (or the query) states (Pa).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub initial_gauge_pressure_pa: Option<f64>,
    /// The test id the file states.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub test_id: Option<String>,
    /// The channels read, with the units they were written in (empty for JSON).
    pub channels: Vec<ChannelRead>,
    /// What the reader assumed or skipped (the identification's answer leads with these too).
    pub warnings: Vec<String>,
}

fn format_name(f: crate::ingest::Format) -> &'static str {
    use crate::ingest::Format;
    match f {
        Format::Csv => "csv",
        Format::Uff => "uff",
        Format::Tdms => "tdms",
        Format::Mat => "mat",
        Format::Mdf4 => "mdf4",
    }
}

/// Read a trace file as the identification reads it, and return its samples: the same
/// content types, reading options and errors as `POST /v1/identify`.
#[utoipa::path(
    post, path = "/v1/read", tag = "identification",
    params(ReadQuery),
    request_body(
        description = "A trace, as for /v1/identify",
        content((IdentifyRequest = "application/json"), (String = "text/csv"), (String = "application/x-uff"), (String = "application/x-tdms"), (String = "application/x-matlab-data"), (String = "application/x-mdf"), (String = "application/octet-stream"))
    ),
    responses(
        (status = 200, description = "The samples read", body = TraceRead),
        (status = 400, description = "Malformed JSON", body = Problem, content_type = "application/problem+json"),
        (status = 413, description = "Body over the limit", body = Problem, content_type = "application/problem+json"),
        (status = 415, description = "Not an accepted content type", body = Problem, content_type = "application/problem+json"),
        (status = 422, description = "Invalid field: the file cannot be read, or its trace is not one the identification takes", body = Problem, content_type = "application/problem+json"),
    )
)]
pub async fn read_trace(
    State(state): State<Arc<AppState>>,
    req: axum::extract::Request,
) -> Result<Json<TraceRead>, ApiError> {
    let mime = req
        .headers()
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .unwrap_or("")
        .to_ascii_lowercase();
    let mime = mime.split(';').next().unwrap_or("").trim().to_string();
    let names = <ReadQuery as utoipa::IntoParams>::into_params(|| None)
        .into_iter()
        .map(|p| p.name)
        .collect::<Vec<_>>();
    let names: Vec<&str> = names.iter().map(String::as_str).collect();
    let q: ReadQuery = query_params(req.uri(), &names)?;
    let (format, input, md) = if file_format(&mime).is_none() {
        let ApiJson(r) =
            <ApiJson<IdentifyRequest> as axum::extract::FromRequest<_>>::from_request(req, &state)
                .await?;
        let md = crate::ingest::channels::Metadata {
            test_id: r.test_id,
            ..Default::default()
        };
        let input = TraceInput {
            sample_rate_hz: r.sample_rate_hz,
            force_n: r.force_n,
            piston_acceleration_m_s2: r.piston_acceleration_m_s2,
            initial_gauge_pressure_pa: q.initial_gauge_pressure_pa.or(r.initial_gauge_pressure_pa),
        };
        ("json", input, md)
    } else {
        let (bytes, _room) = crate::api::error::read_body(req, &state).await?;
        let opts = crate::ingest::ReadParams {
            sample_rate_hz: q.sample_rate_hz,
            initial_gauge_pressure_pa: q.initial_gauge_pressure_pa,
            force_units: q.force_units,
            acceleration_units: q.acceleration_units,
            columns: q.columns,
            group: q.group,
            force_channel: q.force_channel,
            acceleration_channel: q.acceleration_channel,
        }
        .options()?;
        let format = body_format(&mime, &bytes);
        let (input, md) = crate::ingest::read(format, &bytes, &opts)?;
        (format_name(format), input, md)
    };
    // The trace the identification would take (lengths, rate, finiteness), else its 422.
    input.validate()?;
    Ok(Json(TraceRead {
        format: format.into(),
        sample_rate_hz: input.sample_rate_hz,
        force_n: input.force_n,
        piston_acceleration_m_s2: input.piston_acceleration_m_s2,
        initial_gauge_pressure_pa: input.initial_gauge_pressure_pa,
        test_id: md.test_id,
        channels: md
            .channels
            .into_iter()
            .map(|c| ChannelRead {
                role: c.role.name().into(),
                name: c.name,
                unit: c.unit,
            })
            .collect(),
        warnings: md.warnings,
    }))
}
