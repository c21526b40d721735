//! `/v1/impacts`: the impact record over HTTP. Listing and CSV export (paged newest first,
//! filtered), one record (its trace with `trace=true`, behind the API key when the server
//! has one), deletion (API key), and re-identification of stored traces with another map,
//! one or a query's worth, side by side with what was decided then (API key).
//!
//! Reads run on the blocking pool within the identification budget and the request timeout,
//! on a read connection of their own, so they never wait for the record's writer.

use std::collections::HashMap;
use std::sync::Arc;

use axum::extract::{Path, State};
use axum::http::{header, HeaderMap, HeaderValue, StatusCode, Uri};
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use super::error::{ApiError, Problem};
use super::{AppState, Work};
use crate::record::writer::Records;
use crate::record::{Comparison, ComparisonSummary, Detail, Query, RecordError, Summary};

/// One stored impact identified again.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct Reidentification {
    /// Then beside now.
    pub comparison: Comparison,
    /// The new identification and valve strategy, as `/v1/identify` answers.
    #[schema(value_type = Object)]
    pub outcome: serde_json::Value,
}

/// The filters of a listing: every one optional, combined with AND.
const FILTERS: [&str; 16] = [
    "from",
    "to",
    "test_id",
    "label",
    "fit_verdict",
    "door",
    "mass_min_kg",
    "mass_max_kg",
    "velocity_min_m_s",
    "velocity_max_m_s",
    "peak_force_min_n",
    "peak_force_max_n",
    "absorbed_energy_min_j",
    "absorbed_energy_max_j",
    "limit",
    "cursor",
];

/// The record's filters, as the document describes them (the query string is read by
/// [`Query::from_params`], which names what it refuses); every one optional, combined with
/// AND.
#[derive(utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
#[allow(dead_code)]
struct Filters {
    /// Recorded at or after (RFC 3339, e.g. 2026-12-14T14:00:00Z, or a date).
    from: Option<String>,
    /// Recorded before (RFC 3339 or a date).
    to: Option<String>,
    /// The client's test id.
    test_id: Option<String>,
    /// Carries this label.
    label: Option<String>,
    /// `good`, `poor` or `mismatch`.
    fit_verdict: Option<String>,
    /// `http`, `stream` or `cli`.
    door: Option<String>,
    /// Identified mass (then) at least (kg).
    mass_min_kg: Option<f64>,
    /// Identified mass (then) at most (kg).
    mass_max_kg: Option<f64>,
    /// Identified velocity (then) at least (m/s).
    velocity_min_m_s: Option<f64>,
    /// Identified velocity (then) at most (m/s).
    velocity_max_m_s: Option<f64>,
    /// The analysis's peak force at least (N); records without an analysis never match.
    peak_force_min_n: Option<f64>,
    /// The analysis's peak force at most (N).
    peak_force_max_n: Option<f64>,
    /// The analysis's absorbed energy at least (J).
    absorbed_energy_min_j: Option<f64>,
    /// The analysis's absorbed energy at most (J).
    absorbed_energy_max_j: Option<f64>,
    /// The previous page's (or call's) `next_cursor`.
    cursor: Option<String>,
}

fn records(state: &AppState) -> Result<Arc<Records>, ApiError> {
    state.records().cloned().ok_or_else(ApiError::no_record)
}

fn record_error(e: RecordError) -> ApiError {
    match e {
        RecordError::Corrupt { .. } => ApiError::internal(e.to_string()),
        e => ApiError::record_unavailable(e.to_string()),
    }
}

/// The query string as name -> value, refusing names outside `accepted`.
fn pairs(uri: &Uri, accepted: &[&str]) -> Result<HashMap<String, String>, ApiError> {
    let p: HashMap<String, String> = super::request::query_params(uri, accepted)?;
    if let Some(k) = p.keys().find(|k| !accepted.contains(&k.as_str())) {
        return Err(ApiError::invalid(
            "query",
            format!(
                "unknown parameter {k:?}; accepted parameters: {}",
                accepted.join(", ")
            ),
        ));
    }
    Ok(p)
}

fn impact_id(id: &str) -> Result<i64, ApiError> {
    id.parse::<i64>()
        .ok()
        .filter(|n| *n > 0)
        .ok_or_else(|| ApiError::not_found(format!("no impact {id:?}: ids are positive integers")))
}

/// List the impact record, newest first (JSON), or export it as CSV (`format=csv`).
#[utoipa::path(
    get, path = "/v1/impacts", tag = "record",
    params(
        Filters,
        ("map_id" = Option<String>, Query, description = "Identified with this map"),
        ("limit" = Option<usize>, Query, description = "Records per page: 1 to 1000 (default 100); CSV 1 to 100000 (default 10000)"),
        ("format" = Option<String>, Query, description = "json (default) or csv"),
    ),
    responses(
        (status = 200, description = "A page of records (JSON), or the CSV export (`format=csv`) with the next cursor in X-Next-Cursor",
            content((crate::record::Page = "application/json"), (String = "text/csv"))),
        (status = 401, description = "The server has an API key and the request does not carry it", body = Problem, content_type = "application/problem+json"),
        (status = 404, description = "The server keeps no record", body = Problem, content_type = "application/problem+json"),
        (status = 422, description = "Invalid parameter", body = Problem, content_type = "application/problem+json"),
        (status = 503, description = "Overloaded, timed out, or the record's database failed", body = Problem, content_type = "application/problem+json"),
    )
)]
pub async fn list(State(state): State<Arc<AppState>>, uri: Uri) -> Result<Response, ApiError> {
    let mut accepted = FILTERS.to_vec();
    accepted.extend(["map_id", "format"]);
    let p = pairs(&uri, &accepted)?;
    let csv = match p.get("format").map(String::as_str) {
        None | Some("json") => false,
        Some("csv") => true,
        Some(v) => {
            return Err(ApiError::invalid(
                "format",
                format!("got {v:?}, accepted: json, csv"),
            ))
        }
    };
    let q = if csv {
        Query::from_params(&p, "map_id", 10_000, 100_000)?
    } else {
        Query::from_params(&p, "map_id", 100, 1000)?
    };
    let records = records(&state)?;
    let q2 = q.clone();
    let rows = state
        .compute(Work::Record, move || records.query(&q2))
        .await?
        .map_err(record_error)?;
    let page = crate::record::Page::new(rows, &q);
    if csv {
        let mut resp = (
            [
                (header::CONTENT_TYPE, "text/csv; charset=utf-8"),
                (
                    header::CONTENT_DISPOSITION,
                    "attachment; filename=\"impacts.csv\"",
                ),
            ],
            crate::record::csv(&page.impacts),
        )
            .into_response();
        if let Some(c) = page
            .next_cursor
            .and_then(|c| HeaderValue::from_str(&c).ok())
        {
            resp.headers_mut().insert("x-next-cursor", c);
        }
        return Ok(resp);
    }
    Ok(Json(page).into_response())
}

/// One record: source, maps, options, the answer as sent; the trace with `trace=true` (the
/// API key is needed for it when the server has one).
#[utoipa::path(
    get, path = "/v1/impacts/{id}", tag = "record",
    params(
        ("id" = i64, Path, description = "Record id"),
        ("trace" = Option<bool>, Query, description = "Include the samples (default false)"),
        ("X-Api-Key" = Option<String>, Header, description = "The server's API key, for trace=true when it has one"),
    ),
    responses(
        (status = 200, description = "The record", body = Detail),
        (status = 401, description = "trace=true without the API key", body = Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such record, or no record kept", body = Problem, content_type = "application/problem+json"),
        (status = 422, description = "Invalid parameter", body = Problem, content_type = "application/problem+json"),
        (status = 503, description = "Overloaded, timed out, or the record's database failed", body = Problem, content_type = "application/problem+json"),
    )
)]
pub async fn get_one(
    State(state): State<Arc<AppState>>,
    Path(id): Path<String>,
    headers: HeaderMap,
    uri: Uri,
) -> Result<Json<Detail>, ApiError> {
    let p = pairs(&uri, &["trace"])?;
    let with_trace = match p.get("trace").map(String::as_str) {
        None | Some("false") => false,
        Some("true") => true,
        Some(v) => {
            return Err(ApiError::invalid(
                "trace",
                format!("got {v:?}, accepted: true, false"),
            ))
        }
    };
    if with_trace && !super::has_key(&state.config, &headers) {
        return Err(ApiError::unauthorized());
    }
    let id = impact_id(&id)?;
    let records = records(&state)?;
    state
        .compute(Work::Record, move || records.get(id, with_trace))
        .await?
        .map_err(record_error)?
        .map(Json)
        .ok_or_else(|| ApiError::not_found(format!("no impact {id} in the record")))
}

/// Delete one record (API key).
#[utoipa::path(
    delete, path = "/v1/impacts/{id}", tag = "record",
    params(
        ("id" = i64, Path, description = "Record id"),
        ("X-Api-Key" = Option<String>, Header, description = "The server's API key, when it has one"),
    ),
    responses(
        (status = 204, description = "Deleted"),
        (status = 401, description = "API key missing or wrong", body = Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such record, or no record kept", body = Problem, content_type = "application/problem+json"),
        (status = 503, description = "Overloaded, timed out, or the record's database failed", body = Problem, content_type = "application/problem+json"),
    )
)]
pub async fn delete_one(
    State(state): State<Arc<AppState>>,
    Path(id): Path<String>,
) -> Result<StatusCode, ApiError> {
    let id = impact_id(&id)?;
    let records = records(&state)?;
    let gone = state
        .compute(Work::Record, move || records.delete(id))
        .await?
        .map_err(record_error)?;
    if gone {
        Ok(StatusCode::NO_CONTENT)
    } else {
        Err(ApiError::not_found(format!("no impact {id} in the record")))
    }
}

/// The map a re-identification uses: `map_id` of the query, else the default map; checked
/// before anything is read.
fn new_map(state: &AppState, p: &HashMap<String, String>) -> Result<Option<String>, ApiError> {
    let id = p.get("map_id").cloned();
    state.map(id.as_deref())?;
    Ok(id)
}

/// One stored impact again: its trace with the record's options and `map_id`'s map.
fn reidentify(
    state: &AppState,
    records: &Records,
    s: &Summary,
    map_id: Option<String>,
) -> Result<(Comparison, serde_json::Value), ApiError> {
    let d = records.get(s.id, true).map_err(record_error)?;
    let Some(d) = d else {
        return Err(ApiError::not_found(format!(
            "no impact {} in the record",
            s.id
        )));
    };
    let (c, out) = state.service.reidentify(&d, map_id)?;
    Ok((c, serde_json::to_value(&out).unwrap_or_default()))
}

/// Identify a stored impact again with another map (a calibrated one, a new version), beside
/// what was decided then (API key).
#[utoipa::path(
    post, path = "/v1/impacts/{id}/reidentify", tag = "record",
    params(
        ("id" = i64, Path, description = "Record id"),
        ("map_id" = Option<String>, Query, description = "Map to identify with (default: the server's default map)"),
        ("X-Api-Key" = Option<String>, Header, description = "The server's API key, when it has one"),
    ),
    responses(
        (status = 200, description = "Then and now", body = Reidentification),
        (status = 401, description = "API key missing or wrong", body = Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such record, or no record kept", body = Problem, content_type = "application/problem+json"),
        (status = 409, description = "The record has no stored trace", body = Problem, content_type = "application/problem+json"),
        (status = 422, description = "Unknown map, invalid parameter, or the trace cannot be identified with this map", body = Problem, content_type = "application/problem+json"),
        (status = 503, description = "Overloaded, timed out, or the record's database failed", body = Problem, content_type = "application/problem+json"),
    )
)]
pub async fn reidentify_one(
    State(state): State<Arc<AppState>>,
    Path(id): Path<String>,
    uri: Uri,
) -> Result<Json<Reidentification>, ApiError> {
    let p = pairs(&uri, &["map_id"])?;
    let id = impact_id(&id)?;
    let records = records(&state)?;
    let map_id = new_map(&state, &p)?;
    let st = state.clone();
    let (comparison, outcome) = state
        .compute(Work::Record, move || {
            let d = records.get(id, false).map_err(record_error)?;
            let s = d
                .ok_or_else(|| ApiError::not_found(format!("no impact {id} in the record")))?
                .summary;
            reidentify(&st, &records, &s, map_id)
        })
        .await??;
    Ok(Json(Reidentification {
        comparison,
        outcome,
    }))
}

/// Identify every stored impact of a query again with another map (`map_id`; the recorded
/// map is filtered with `recorded_map_id`), beside what was decided then, and what the
/// change adds up to (API key). At most `limit` (1 to 1000, default 100) per call, newest
/// first; `next_cursor` continues.
#[utoipa::path(
    post, path = "/v1/impacts/reidentify", tag = "record",
    params(
        Filters,
        ("map_id" = Option<String>, Query, description = "Map to identify with (default: the server's default map)"),
        ("recorded_map_id" = Option<String>, Query, description = "Only records identified then with this map"),
        ("limit" = Option<usize>, Query, description = "Records: 1 to 1000 (default 100)"),
        ("X-Api-Key" = Option<String>, Header, description = "The server's API key, when it has one"),
    ),
    responses(
        (status = 200, description = "Every record then and now, and the summary", body = ComparisonSummary),
        (status = 401, description = "API key missing or wrong", body = Problem, content_type = "application/problem+json"),
        (status = 404, description = "The server keeps no record", body = Problem, content_type = "application/problem+json"),
        (status = 422, description = "Unknown map or invalid parameter", body = Problem, content_type = "application/problem+json"),
        (status = 503, description = "Overloaded, timed out, or the record's database failed", body = Problem, content_type = "application/problem+json"),
    )
)]
pub async fn reidentify_batch(
    State(state): State<Arc<AppState>>,
    uri: Uri,
) -> Result<Json<ComparisonSummary>, ApiError> {
    let mut accepted = FILTERS.to_vec();
    accepted.extend(["map_id", "recorded_map_id"]);
    let p = pairs(&uri, &accepted)?;
    let q = Query::from_params(&p, "recorded_map_id", 100, 1000)?;
    let records = records(&state)?;
    let map_id = new_map(&state, &p)?;
    let new_id = state.map(map_id.as_deref())?.id.clone();
    let st = state.clone();
    let summary = state
        .compute(Work::Record, move || {
            let rows = records.query(&q).map_err(record_error)?;
            let mut out = Vec::with_capacity(rows.len());
            for s in &rows {
                if crate::cancel::requested() {
                    break;
                }
                out.push(match reidentify(&st, &records, s, map_id.clone()) {
                    Ok((c, _)) => c,
                    Err(e) => Comparison::new(s, Err(e.problem().detail)),
                });
            }
            Ok::<_, ApiError>(ComparisonSummary::new(&new_id, out, q.next_cursor(&rows)))
        })
        .await??;
    Ok(Json(summary))
}

/// What a report may load: its inline style and data: images, nothing from anywhere.
const REPORT_CSP: &str = "default-src 'none'; style-src 'unsafe-inline'; img-src data:; base-uri 'none'; form-action 'none'; frame-ancestors 'none'";

/// The printable report of one impact (HTML: the trace with onset and peak, force-deflection,
/// velocity and energy histories, the quantities with their uncertainties, the identification,
/// the valve recommendation and the provenance; print it to PDF from the browser), or the
/// analysis's histories at every sample of the contact as CSV (`format=csv`). The recorded
/// trace is identified again with the options and map it was recorded with, so the figures
/// are the answer's. Needs the trace: the API key when the server has one.
#[utoipa::path(
    get, path = "/v1/impacts/{id}/report", tag = "record",
    params(
        ("id" = i64, Path, description = "Record id"),
        ("format" = Option<String>, Query, description = "html (default) or csv (the curves)"),
        ("X-Api-Key" = Option<String>, Header, description = "The server's API key, when it has one"),
    ),
    responses(
        (status = 200, description = "The report (HTML) or the curves (CSV)",
            content((String = "text/html"), (String = "text/csv"))),
        (status = 401, description = "The server has an API key and the request does not carry it", body = Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such record, or no record kept", body = Problem, content_type = "application/problem+json"),
        (status = 409, description = "The record holds no trace, or the trace cannot be analysed", body = Problem, content_type = "application/problem+json"),
        (status = 422, description = "Invalid parameter", body = Problem, content_type = "application/problem+json"),
        (status = 503, description = "Overloaded, timed out, or the record's database failed", body = Problem, content_type = "application/problem+json"),
    )
)]
pub async fn report(
    State(state): State<Arc<AppState>>,
    Path(id): Path<String>,
    headers: HeaderMap,
    uri: Uri,
) -> Result<Response, ApiError> {
    let p = pairs(&uri, &["format"])?;
    let csv = match p.get("format").map(String::as_str) {
        None | Some("html") => false,
        Some("csv") => true,
        Some(v) => {
            return Err(ApiError::invalid(
                "format",
                format!("got {v:?}, accepted: html, csv"),
            ))
        }
    };
    if !super::has_key(&state.config, &headers) {
        return Err(ApiError::unauthorized());
    }
    let id = impact_id(&id)?;
    let records = records(&state)?;
    let st = state.clone();
    let generated = format!(
        "Made by impactometer {} on {}",
        env!("CARGO_PKG_VERSION"),
        crate::record::format_utc_ms(crate::record::now_ms())
    );
    let made = state
        .compute(Work::Record, move || {
            let d = match records.get(id, true) {
                Ok(Some(d)) => d,
                Ok(None) => return Ok(None),
                Err(e) => return Err(Err(e)),
            };
            let out = if csv {
                st.service.report_curves_csv(&d)
            } else {
                st.service.report_html(&d, generated)
            };
            out.map(Some).map_err(Ok)
        })
        .await?;
    let body = match made {
        Ok(Some(b)) => b,
        Ok(None) => return Err(ApiError::not_found(format!("no impact {id} in the record"))),
        Err(Err(e)) => return Err(record_error(e)),
        Err(Ok(e)) => return Err(e.into()),
    };
    let (ct, disposition) = if csv {
        (
            "text/csv; charset=utf-8",
            format!("attachment; filename=\"impact-{id}-curves.csv\""),
        )
    } else {
        (
            "text/html; charset=utf-8",
            format!("inline; filename=\"impact-{id}-report.html\""),
        )
    };
    let mut resp = ([(header::CONTENT_TYPE, ct)], body).into_response();
    if let Ok(v) = HeaderValue::from_str(&disposition) {
        resp.headers_mut().insert(header::CONTENT_DISPOSITION, v);
    }
    // The report is one document with its own inline style and figures: nothing else loads.
    resp.headers_mut().insert(
        header::CONTENT_SECURITY_POLICY,
        HeaderValue::from_static(REPORT_CSP),
    );
    Ok(resp)
}
