//! The impact record: every identification, whichever door it came through, kept with its
//! trace, its source, the maps it used and what was decided, and queryable afterwards.
//!
//! This module is the plain part: what a record holds ([`NewRecord`], [`Summary`],
//! [`Detail`]), how a trace is packed ([`encode_trace`], lossless), how a query is written
//! ([`Query`] and [`where_clause`], one SQL text for both databases), the UTC time format, the
//! CSV export, and the [`Store`] interface both databases implement. The databases
//! ([`sqlite`], [`postgres`]) and the writer that keeps writes off the hot path
//! ([`writer::Records`]) need the `record` feature.
//!
//! Schema (versioned migrations, [`MIGRATIONS`]): one row per impact in `impacts` (the
//! summary columns a query filters on, the options and the result as JSON, the packed trace)
//! and one row per label in `impact_labels`.

#[cfg(feature = "record")]
pub mod postgres;
#[cfg(feature = "record")]
pub mod sqlite;
#[cfg(feature = "record")]
pub mod writer;

use std::collections::HashMap;

use serde::{Deserialize, Serialize};

use crate::error::InvalidField;
use crate::identify::{Identification, TraceInput};
use crate::strategy::Recommendation;

/// Why the record could not do what was asked.
#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    /// The database failed (open, migrate, read, write).
    #[error("impact record: {0}")]
    Database(String),
    /// A stored value is not what this version writes (a corrupt or foreign row).
    #[error("impact record: impact {id}: {what}")]
    Corrupt {
        /// Record id.
        id: i64,
        /// What is wrong.
        what: String,
    },
    /// The database holds a schema newer than this binary knows.
    #[error("impact record: the database is at schema version {found}, this binary knows up to {known}: run a newer impactometer")]
    NewerSchema {
        /// Version in the database.
        found: i64,
        /// Latest version this binary migrates to.
        known: i64,
    },
}

/// The entrance a record came through.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum Door {
    /// `POST /v1/identify` (the web page too).
    Http,
    /// `GET /v1/stream`.
    Stream,
    /// `impactometer identify --record`.
    Cli,
}

impl Door {
    /// The name stored and filtered on.
    pub fn as_str(self) -> &'static str {
        match self {
            Door::Http => "http",
            Door::Stream => "stream",
            Door::Cli => "cli",
        }
    }

    /// The door named `s`.
    pub fn parse(s: &str) -> Option<Door> {
        match s {
            "http" => Some(Door::Http),
            "stream" => Some(Door::Stream),
            "cli" => Some(Door::Cli),
            _ => None,
        }
    }
}

/// Most labels on one record.
pub const MAX_LABELS: usize = 16;
/// Longest label (characters).
pub const MAX_LABEL_CHARS: usize = 64;
/// Longest test id (characters).
pub const MAX_TEST_ID_CHARS: usize = 128;

/// What the client says about an impact: its test id and labels (validated).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Tags {
    /// The lab's id of the test (a drop, a run).
    pub test_id: Option<String>,
    /// Free labels to filter on later.
    pub labels: Vec<String>,
}

fn label_char(c: char) -> bool {
    c.is_ascii_alphanumeric() || "-_.:/=+@".contains(c)
}

impl Tags {
    /// Checks a test id and labels: a test id of 1 to 128 printable characters; at most 16
    /// labels of 1 to 64 characters from `A-Z a-z 0-9 - _ . : / = + @`. Duplicate labels are
    /// kept once.
    pub fn new(test_id: Option<String>, labels: Vec<String>) -> Result<Tags, InvalidField> {
        if let Some(t) = &test_id {
            let n = t.chars().count();
            if n == 0 || n > MAX_TEST_ID_CHARS || t.chars().any(|c| c.is_control()) {
                return Err(InvalidField::new(
                    "test_id",
                    format!("accepted: 1 to {MAX_TEST_ID_CHARS} printable characters"),
                ));
            }
        }
        if labels.len() > MAX_LABELS {
            return Err(InvalidField::new(
                "labels",
                format!("got {}, accepted: at most {MAX_LABELS}", labels.len()),
            ));
        }
        let mut out: Vec<String> = Vec::with_capacity(labels.len());
        for l in labels {
            check_label(&l, "labels")?;
            if !out.contains(&l) {
                out.push(l);
            }
        }
        Ok(Tags {
            test_id,
            labels: out,
        })
    }

    /// Labels from a comma-separated list (a query parameter, a CLI flag).
    pub fn split_labels(s: &str) -> Vec<String> {
        s.split(',')
            .map(|l| l.trim().to_string())
            .filter(|l| !l.is_empty())
            .collect()
    }
}

/// Checks one label (see [`Tags::new`]).
pub fn check_label(l: &str, field: &str) -> Result<(), InvalidField> {
    let n = l.chars().count();
    if n == 0 || n > MAX_LABEL_CHARS || !l.chars().all(label_char) {
        return Err(InvalidField::new(
            field,
            format!("got {l:?}, accepted: 1 to {MAX_LABEL_CHARS} characters of A-Z a-z 0-9 - _ . : / = + @"),
        ));
    }
    Ok(())
}

/// Where a record came from.
#[derive(Debug, Clone, PartialEq)]
pub struct Source {
    /// The entrance.
    pub door: Door,
    /// `POST /v1/identify`, `GET /v1/stream`, `impactometer identify`.
    pub route: String,
    /// The request id (HTTP `x-request-id`) or stream id.
    pub request_id: Option<String>,
    /// The client's `X-Client` header (the web page sends `impactometer-page`), else its
    /// user agent; truncated to 120 characters.
    pub client: Option<String>,
    /// The stream's sample index at the decision.
    pub stream_sample_index: Option<u64>,
    /// Test id and labels.
    pub tags: Tags,
}

/// One identification to record, as the door hands it over; the writer stamps the time and
/// packs it off the hot path.
#[derive(Debug, Clone)]
pub struct NewRecord {
    /// UTC milliseconds since 1970 (set by the writer when the record is accepted).
    pub recorded_at_ms: i64,
    /// Where it came from.
    pub source: Source,
    /// Map used and its checksum.
    pub map_id: String,
    /// `sha256:...` of the map file.
    pub map_checksum: String,
    /// The strategy map the recommendation came from (id, checksum).
    pub strategy_map: Option<(String, String)>,
    /// The options as asked (JSON).
    pub options: serde_json::Value,
    /// The identification as answered.
    pub identification: Identification,
    /// The valve recommendation as answered.
    pub valve_strategy: Option<Recommendation>,
    /// The trace identified.
    pub trace: TraceInput,
    /// Compute time of the identification (us).
    pub compute_time_us: f64,
}

/// Where the door hands every identification to be recorded (this module): the
/// adapters attach one (the record's writer); the door itself never waits for it.
pub trait RecordSink: Send + Sync {
    /// Takes a record without waiting; whether it was accepted.
    fn submit(&self, rec: NewRecord) -> bool;
    /// Whether a record would be accepted now; when not, the door counts it as dropped
    /// ([`RecordSink::dropped`]) without making it.
    fn has_room(&self) -> bool {
        true
    }
    /// Counts a record the door did not make because there was no room.
    fn dropped(&self) {}
}

/// One record in a listing: what a query filters on and a lab reads in a spreadsheet.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[cfg_attr(feature = "openapi", schema(as = ImpactSummary))]
pub struct Summary {
    /// Record id.
    pub id: i64,
    /// When it was recorded (UTC, RFC 3339).
    pub recorded_at: String,
    /// `http`, `stream` or `cli`.
    pub door: Door,
    /// The route.
    pub route: String,
    /// The client's test id.
    pub test_id: Option<String>,
    /// The client's labels.
    pub labels: Vec<String>,
    /// Response map used.
    pub map_id: String,
    /// Its checksum.
    pub map_checksum: String,
    /// Strategy map the recommendation came from.
    pub strategy_map_id: Option<String>,
    /// Its checksum.
    pub strategy_map_checksum: Option<String>,
    /// `response_map` or `peak_to_peak`.
    pub method: String,
    /// Identified mass (kg).
    pub mass_kg: f64,
    /// Identified velocity (m/s).
    pub velocity_m_s: f64,
    /// One-sigma mass uncertainty (kg).
    pub mass_sigma_kg: Option<f64>,
    /// One-sigma velocity uncertainty (m/s).
    pub velocity_sigma_m_s: Option<f64>,
    /// `good`, `poor`, `mismatch`, or null when the fit could not be judged.
    pub fit_verdict: Option<String>,
    /// Reduced chi-square of the fit.
    pub reduced_chi_square: Option<f64>,
    /// Decision instant after contact (s).
    pub decision_time_s: f64,
    /// `window` or the anytime rule that fired (`tolerance`, `deadline`, `window_complete`).
    pub decision_rule: String,
    /// Recommended strategy (`closed`, `constant_opening`, `real_time`), null without one.
    pub strategy: Option<String>,
    /// Number of warnings.
    pub warnings: i64,
    /// Compute time of the identification (us).
    pub compute_time_us: f64,
    /// Sampling rate of the trace (Hz).
    pub sample_rate_hz: f64,
    /// Samples per channel.
    pub trace_samples: i64,
    /// Whether the trace is stored (it is not when over the size cap).
    pub trace_stored: bool,
}

/// A stored trace, in the shape `POST /v1/identify` takes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct StoredTrace {
    /// Sampling rate (Hz).
    pub sample_rate_hz: f64,
    /// Contact force (N).
    pub force_n: Vec<f64>,
    /// Piston acceleration (m/s^2), when it was sent.
    pub piston_acceleration_m_s2: Option<Vec<f64>>,
    /// Initial gauge pressure sent (Pa).
    pub initial_gauge_pressure_pa: Option<f64>,
}

impl StoredTrace {
    /// The trace as the identification takes it.
    pub fn input(&self) -> TraceInput {
        TraceInput {
            sample_rate_hz: self.sample_rate_hz,
            force_n: self.force_n.clone(),
            piston_acceleration_m_s2: self.piston_acceleration_m_s2.clone(),
            initial_gauge_pressure_pa: self.initial_gauge_pressure_pa,
        }
    }
}

/// One whole record.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Detail {
    /// What the listing shows.
    #[serde(flatten)]
    pub summary: Summary,
    /// The request id.
    pub request_id: Option<String>,
    /// The client.
    pub client: Option<String>,
    /// The stream's sample index at the decision.
    pub stream_sample_index: Option<i64>,
    /// The options as asked.
    #[cfg_attr(feature = "openapi", schema(value_type = Object))]
    pub options: serde_json::Value,
    /// The answer as it was sent (identification and valve strategy).
    #[cfg_attr(feature = "openapi", schema(value_type = Object))]
    pub result: serde_json::Value,
    /// Why the trace is not stored, when it is not.
    pub trace_note: Option<String>,
    /// The trace (with `trace=true`).
    pub trace: Option<StoredTrace>,
}

/// A row ready to insert: the record packed.
#[derive(Debug, Clone)]
pub struct Row {
    /// The summary (id ignored).
    pub summary: Summary,
    /// UTC ms.
    pub recorded_at_ms: i64,
    /// Request id.
    pub request_id: Option<String>,
    /// Client.
    pub client: Option<String>,
    /// Stream sample index.
    pub stream_sample_index: Option<i64>,
    /// Options JSON text.
    pub options: String,
    /// Result JSON text.
    pub result: String,
    /// Initial gauge pressure sent.
    pub initial_gauge_pressure_pa: Option<f64>,
    /// Channels packed (1 or 2).
    pub trace_channels: i64,
    /// The packed trace ([`TRACE_ENCODING`]), `None` over the cap.
    pub trace: Option<Vec<u8>>,
    /// Why the trace is not stored.
    pub trace_note: Option<String>,
}

/// Settings of the record.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Settings {
    /// Records waiting to be written; one more is dropped (and counted).
    pub queue: usize,
    /// Largest packed trace kept (bytes); a larger one is recorded without its trace.
    pub max_trace_bytes: usize,
    /// Records older than this are deleted (days; `None`: kept).
    pub retention_days: Option<f64>,
    /// At most this many records are kept, the oldest deleted first (`None`: no cap).
    pub max_records: Option<u64>,
    /// Records written in one transaction at most.
    pub batch: usize,
    /// While the service is busy (see [`writer::Records::set_busy`]), the writer holds a
    /// batch back for up to this long (ms) before it writes it: under full load it takes at
    /// most about one batch's work per this interval, and a full queue drops (and counts).
    pub yield_ms: u64,
}

impl Default for Settings {
    fn default() -> Self {
        Settings {
            queue: 256,
            max_trace_bytes: 8 << 20,
            retention_days: None,
            max_records: Some(1_000_000),
            batch: 64,
            yield_ms: 500,
        }
    }
}

/// How a trace is packed: per channel, each f64 XOR the previous one, the eight bytes of the
/// values transposed (all first bytes, then all second bytes, ...), then LZ4 with the length
/// in front. Lossless: the identification of a stored trace is the one made then.
pub const TRACE_ENCODING: &str = "f64-xor-shuffle-lz4";

/// Packs the channels of a trace (see [`TRACE_ENCODING`]).
pub fn encode_trace(channels: &[&[f64]]) -> Vec<u8> {
    let n: usize = channels.iter().map(|c| c.len()).sum();
    let mut shuffled = vec![0u8; n * 8];
    let mut base = 0;
    for ch in channels {
        let len = ch.len();
        let mut prev = 0u64;
        for (i, x) in ch.iter().enumerate() {
            let bits = x.to_bits();
            let d = (bits ^ prev).to_le_bytes();
            prev = bits;
            for (k, b) in d.iter().enumerate() {
                shuffled[base + k * len + i] = *b;
            }
        }
        base += len * 8;
    }
    lz4_flex::compress_prepend_size(&shuffled)
}

/// Unpacks `channels` channels of `samples` samples each; `None` when the bytes are not such
/// a trace (the declared size is checked before anything is allocated).
pub fn decode_trace(bytes: &[u8], channels: usize, samples: usize) -> Option<Vec<Vec<f64>>> {
    let want = channels.checked_mul(samples)?.checked_mul(8)?;
    let declared = u32::from_le_bytes(bytes.get(..4)?.try_into().ok()?) as usize;
    if declared != want {
        return None;
    }
    let raw = lz4_flex::decompress_size_prepended(bytes).ok()?;
    if raw.len() != want {
        return None;
    }
    let mut out = Vec::with_capacity(channels);
    for c in 0..channels {
        let block = &raw[c * samples * 8..(c + 1) * samples * 8];
        let mut prev = 0u64;
        let mut ch = Vec::with_capacity(samples);
        for i in 0..samples {
            let mut d = [0u8; 8];
            for (k, b) in d.iter_mut().enumerate() {
                *b = block[k * samples + i];
            }
            let bits = u64::from_le_bytes(d) ^ prev;
            prev = bits;
            ch.push(f64::from_bits(bits));
        }
        out.push(ch);
    }
    Some(out)
}

/// Packs a record into a row (what the writer does off the hot path).
pub fn pack(rec: &NewRecord, settings: &Settings) -> Row {
    let id = &rec.identification;
    let t = &rec.trace;
    let mut channels: Vec<&[f64]> = vec![&t.force_n];
    if let Some(a) = &t.piston_acceleration_m_s2 {
        channels.push(a);
    }
    let packed = encode_trace(&channels);
    let (trace, trace_note) = if packed.len() > settings.max_trace_bytes {
        (
            None,
            Some(format!(
                "the packed trace is {} bytes, over the record's cap of {} bytes",
                packed.len(),
                settings.max_trace_bytes
            )),
        )
    } else {
        (Some(packed), None)
    };
    let finite = |x: f64| x.is_finite().then_some(x);
    let summary = Summary {
        id: 0,
        recorded_at: format_utc_ms(rec.recorded_at_ms),
        door: rec.source.door,
        route: rec.source.route.clone(),
        test_id: rec.source.tags.test_id.clone(),
        labels: rec.source.tags.labels.clone(),
        map_id: rec.map_id.clone(),
        map_checksum: rec.map_checksum.clone(),
        strategy_map_id: rec.strategy_map.as_ref().map(|s| s.0.clone()),
        strategy_map_checksum: rec.strategy_map.as_ref().map(|s| s.1.clone()),
        method: enum_name(&id.method),
        mass_kg: id.mass_kg,
        velocity_m_s: id.velocity_m_s,
        mass_sigma_kg: finite(id.uncertainty.mass_kg),
        velocity_sigma_m_s: finite(id.uncertainty.velocity_m_s),
        fit_verdict: id.fit.map(|f| enum_name(&f.verdict)),
        reduced_chi_square: id.fit.and_then(|f| finite(f.reduced_chi_square)),
        decision_time_s: id.decision_time_s,
        decision_rule: id
            .decision
            .as_ref()
            .map(|d| enum_name(&d.rule))
            .unwrap_or_else(|| "window".into()),
        strategy: rec.valve_strategy.as_ref().map(|r| r.strategy.clone()),
        warnings: id.warnings.len() as i64,
        compute_time_us: rec.compute_time_us,
        sample_rate_hz: t.sample_rate_hz,
        trace_samples: t.force_n.len() as i64,
        trace_stored: trace.is_some(),
    };
    Row {
        summary,
        recorded_at_ms: rec.recorded_at_ms,
        request_id: rec.source.request_id.clone(),
        client: rec.source.client.clone(),
        stream_sample_index: rec.source.stream_sample_index.map(|i| i as i64),
        options: rec.options.to_string(),
        result: answer_json(&rec.identification, rec.valve_strategy.as_ref()).to_string(),
        initial_gauge_pressure_pa: t.initial_gauge_pressure_pa,
        trace_channels: channels.len() as i64,
        trace,
        trace_note,
    }
}

/// The answer as `/v1/identify` sends it (without the compute time): the identification's
/// fields and `valve_strategy`.
pub fn answer_json(id: &Identification, rec: Option<&Recommendation>) -> serde_json::Value {
    let mut v = serde_json::to_value(id).unwrap_or_else(|_| serde_json::json!({}));
    if let Some(o) = v.as_object_mut() {
        o.insert(
            "valve_strategy".into(),
            serde_json::to_value(rec).unwrap_or(serde_json::Value::Null),
        );
    }
    v
}

fn enum_name<T: Serialize>(v: &T) -> String {
    serde_json::to_value(v)
        .ok()
        .and_then(|v| v.as_str().map(str::to_string))
        .unwrap_or_default()
}

/// Which records a query asks for; every filter is optional and they combine with AND.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Query {
    /// Recorded at or after (UTC ms).
    pub from_ms: Option<i64>,
    /// Recorded before (UTC ms).
    pub to_ms: Option<i64>,
    /// Map id.
    pub map_id: Option<String>,
    /// Test id.
    pub test_id: Option<String>,
    /// Carries this label.
    pub label: Option<String>,
    /// `good`, `poor` or `mismatch`.
    pub fit_verdict: Option<String>,
    /// Door.
    pub door: Option<Door>,
    /// Mass range (kg), inclusive.
    pub mass_min_kg: Option<f64>,
    /// Upper mass (kg).
    pub mass_max_kg: Option<f64>,
    /// Velocity range (m/s), inclusive.
    pub velocity_min_m_s: Option<f64>,
    /// Upper velocity (m/s).
    pub velocity_max_m_s: Option<f64>,
    /// Older than this cursor (from the previous page's `next_cursor`).
    pub before: Option<Cursor>,
    /// Records per page.
    pub limit: usize,
}

// Query parameters (HTTP and CLI take the same) -> a query.

fn number(p: &HashMap<String, String>, k: &str) -> Result<Option<f64>, InvalidField> {
    match p.get(k) {
        None => Ok(None),
        Some(v) => match v.trim().parse::<f64>() {
            Ok(x) if x.is_finite() => Ok(Some(x)),
            _ => Err(InvalidField::new(
                k,
                format!("got {v:?}, accepted: a finite number"),
            )),
        },
    }
}

fn text(p: &HashMap<String, String>, k: &str, max: usize) -> Result<Option<String>, InvalidField> {
    match p.get(k) {
        None => Ok(None),
        Some(v)
            if !v.is_empty() && v.chars().count() <= max && !v.chars().any(char::is_control) =>
        {
            Ok(Some(v.clone()))
        }
        Some(_) => Err(InvalidField::new(
            k,
            format!("accepted: 1 to {max} printable characters"),
        )),
    }
}

fn time(p: &HashMap<String, String>, k: &str) -> Result<Option<i64>, InvalidField> {
    match p.get(k) {
        None => Ok(None),
        Some(v) => parse_utc(v).map(Some).ok_or_else(|| {
            InvalidField::new(
                k,
                format!("got {v:?}, accepted: an RFC 3339 time such as 2026-12-14T14:02:00Z (or +01:00), or a date such as 2026-12-14"),
            )
        }),
    }
}

impl Query {
    /// The record query of a query string: `map_key` names the recorded-map filter (`map_id`
    /// for a listing; `recorded_map_id` for a batch re-identification, whose `map_id` is the
    /// new map).
    pub fn from_params(
        p: &HashMap<String, String>,
        map_key: &str,
        default_limit: usize,
        max_limit: usize,
    ) -> Result<Query, InvalidField> {
        let limit = match p.get("limit") {
            None => default_limit,
            Some(v) => match v.trim().parse::<usize>() {
                Ok(n) if (1..=max_limit).contains(&n) => n,
                _ => {
                    return Err(InvalidField::new(
                        "limit",
                        format!("got {v:?}, accepted: 1 to {max_limit}"),
                    ))
                }
            },
        };
        let q = Query {
            from_ms: time(p, "from")?,
            to_ms: time(p, "to")?,
            map_id: text(p, map_key, 128)?,
            test_id: text(p, "test_id", crate::record::MAX_TEST_ID_CHARS)?,
            label: match p.get("label") {
                None => None,
                Some(l) => {
                    check_label(l, "label")?;
                    Some(l.clone())
                }
            },
            fit_verdict: match p.get("fit_verdict").map(String::as_str) {
                None => None,
                Some(v @ ("good" | "poor" | "mismatch")) => Some(v.to_string()),
                Some(v) => {
                    return Err(InvalidField::new(
                        "fit_verdict",
                        format!("got {v:?}, accepted: good, poor, mismatch"),
                    ))
                }
            },
            door: match p.get("door") {
                None => None,
                Some(v) => Some(Door::parse(v).ok_or_else(|| {
                    InvalidField::new("door", format!("got {v:?}, accepted: http, stream, cli"))
                })?),
            },
            mass_min_kg: number(p, "mass_min_kg")?,
            mass_max_kg: number(p, "mass_max_kg")?,
            velocity_min_m_s: number(p, "velocity_min_m_s")?,
            velocity_max_m_s: number(p, "velocity_max_m_s")?,
            before: match p.get("cursor") {
                None => None,
                Some(c) => Some(Cursor::parse(c).ok_or_else(|| {
                    InvalidField::new(
                        "cursor",
                        format!("got {c:?}, accepted: the next_cursor of the previous page"),
                    )
                })?),
            },
            limit,
        };
        for (lo, hi, name) in [
            (q.from_ms.map(|x| x as f64), q.to_ms.map(|x| x as f64), "to"),
            (q.mass_min_kg, q.mass_max_kg, "mass_max_kg"),
            (q.velocity_min_m_s, q.velocity_max_m_s, "velocity_max_m_s"),
        ] {
            if let (Some(a), Some(b)) = (lo, hi) {
                if b < a {
                    return Err(InvalidField::new(
                        name,
                        "accepted: at least the lower end of the range",
                    ));
                }
            }
        }
        Ok(q)
    }
}

/// A page of the record, as `GET /v1/impacts` and `impactometer impacts list` give it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[cfg_attr(feature = "openapi", schema(as = ImpactPage))]
pub struct Page {
    /// The records, newest first.
    pub impacts: Vec<Summary>,
    /// Pass as `cursor` for the next (older) page; null on the last page.
    pub next_cursor: Option<String>,
}

impl Page {
    /// The page `q` gave: a next cursor when it is full (there may be more).
    pub fn new(impacts: Vec<Summary>, q: &Query) -> Page {
        Page {
            next_cursor: q.next_cursor(&impacts),
            impacts,
        }
    }
}

impl Query {
    /// The cursor after `rows`, the answer to this query, when the page is full.
    pub fn next_cursor(&self, rows: &[Summary]) -> Option<String> {
        let last = rows.last().filter(|_| rows.len() == self.limit)?;
        Some(
            Cursor {
                recorded_at_ms: parse_utc(&last.recorded_at)?,
                id: last.id,
            }
            .text(),
        )
    }
}

/// A position in the newest-first order: the last record of a page.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Cursor {
    /// Its time (UTC ms).
    pub recorded_at_ms: i64,
    /// Its id.
    pub id: i64,
}

impl Cursor {
    /// `MS_ID`, as `next_cursor` gives it.
    pub fn parse(s: &str) -> Option<Cursor> {
        let (a, b) = s.split_once('_')?;
        Some(Cursor {
            recorded_at_ms: a.parse().ok()?,
            id: b.parse().ok()?,
        })
    }

    /// The cursor's text.
    pub fn text(&self) -> String {
        format!("{}_{}", self.recorded_at_ms, self.id)
    }
}

/// A value bound to a query placeholder.
#[derive(Debug, Clone, PartialEq)]
pub enum Param {
    /// An integer.
    Int(i64),
    /// A float.
    Float(f64),
    /// A text.
    Text(String),
}

/// The WHERE clause of `q` (starting with ` WHERE`, or empty) and its values in order;
/// `ph(n)` writes the n-th placeholder (1-based) in the database's style.
pub fn where_clause(q: &Query, ph: &dyn Fn(usize) -> String) -> (String, Vec<Param>) {
    let mut conds: Vec<String> = Vec::new();
    let mut params: Vec<Param> = Vec::new();
    let mut push = |cond: &dyn Fn(&[String]) -> String, vals: Vec<Param>| {
        let names: Vec<String> = (0..vals.len()).map(|i| ph(params.len() + i + 1)).collect();
        conds.push(cond(&names));
        params.extend(vals);
    };
    if let Some(v) = q.from_ms {
        push(
            &|n| format!("recorded_at_ms >= {}", n[0]),
            vec![Param::Int(v)],
        );
    }
    if let Some(v) = q.to_ms {
        push(
            &|n| format!("recorded_at_ms < {}", n[0]),
            vec![Param::Int(v)],
        );
    }
    if let Some(v) = &q.map_id {
        push(
            &|n| format!("map_id = {}", n[0]),
            vec![Param::Text(v.clone())],
        );
    }
    if let Some(v) = &q.test_id {
        push(
            &|n| format!("test_id = {}", n[0]),
            vec![Param::Text(v.clone())],
        );
    }
    if let Some(v) = &q.label {
        push(
            &|n| {
                format!(
                    "EXISTS (SELECT 1 FROM impact_labels l WHERE l.label = {} AND l.impact_id = impacts.id)",
                    n[0]
                )
            },
            vec![Param::Text(v.clone())],
        );
    }
    if let Some(v) = &q.fit_verdict {
        push(
            &|n| format!("fit_verdict = {}", n[0]),
            vec![Param::Text(v.clone())],
        );
    }
    if let Some(v) = q.door {
        push(
            &|n| format!("door = {}", n[0]),
            vec![Param::Text(v.as_str().into())],
        );
    }
    if let Some(v) = q.mass_min_kg {
        push(&|n| format!("mass_kg >= {}", n[0]), vec![Param::Float(v)]);
    }
    if let Some(v) = q.mass_max_kg {
        push(&|n| format!("mass_kg <= {}", n[0]), vec![Param::Float(v)]);
    }
    if let Some(v) = q.velocity_min_m_s {
        push(
            &|n| format!("velocity_m_s >= {}", n[0]),
            vec![Param::Float(v)],
        );
    }
    if let Some(v) = q.velocity_max_m_s {
        push(
            &|n| format!("velocity_m_s <= {}", n[0]),
            vec![Param::Float(v)],
        );
    }
    if let Some(c) = q.before {
        push(
            &|n| format!("(recorded_at_ms, id) < ({}, {})", n[0], n[1]),
            vec![Param::Int(c.recorded_at_ms), Param::Int(c.id)],
        );
    }
    if conds.is_empty() {
        (String::new(), params)
    } else {
        (format!(" WHERE {}", conds.join(" AND ")), params)
    }
}

/// The summary columns, in [`Summary`]'s order after the id and time.
pub const SUMMARY_COLUMNS: &str = "id, recorded_at_ms, door, route, test_id, labels, map_id, map_checksum, strategy_map_id, strategy_map_checksum, method, mass_kg, velocity_m_s, mass_sigma_kg, velocity_sigma_m_s, fit_verdict, reduced_chi_square, decision_time_s, decision_rule, strategy, warnings, compute_time_us, sample_rate_hz, trace_samples, trace IS NOT NULL";

/// The columns of [`Row`] an insert writes, in order.
pub const INSERT_COLUMNS: [&str; 32] = [
    "recorded_at_ms",
    "door",
    "route",
    "request_id",
    "client",
    "test_id",
    "labels",
    "stream_sample_index",
    "map_id",
    "map_checksum",
    "strategy_map_id",
    "strategy_map_checksum",
    "method",
    "mass_kg",
    "velocity_m_s",
    "mass_sigma_kg",
    "velocity_sigma_m_s",
    "fit_verdict",
    "reduced_chi_square",
    "decision_time_s",
    "decision_rule",
    "strategy",
    "warnings",
    "compute_time_us",
    "options",
    "result",
    "sample_rate_hz",
    "initial_gauge_pressure_pa",
    "trace_samples",
    "trace_channels",
    "trace_encoding",
    "trace_note",
];

/// A nullable value of an insert.
#[derive(Debug, Clone, PartialEq)]
pub enum Value {
    /// NULL.
    Null,
    /// An integer.
    Int(i64),
    /// A float.
    Float(f64),
    /// A text.
    Text(String),
}

impl Row {
    /// The values of [`INSERT_COLUMNS`] (the trace blob is bound apart).
    pub fn values(&self) -> Vec<Value> {
        let s = &self.summary;
        let t = |v: &Option<String>| v.clone().map_or(Value::Null, Value::Text);
        let f = |v: Option<f64>| v.map_or(Value::Null, Value::Float);
        vec![
            Value::Int(self.recorded_at_ms),
            Value::Text(s.door.as_str().into()),
            Value::Text(s.route.clone()),
            t(&self.request_id),
            t(&self.client),
            t(&s.test_id),
            Value::Text(serde_json::to_string(&s.labels).unwrap_or_else(|_| "[]".into())),
            self.stream_sample_index.map_or(Value::Null, Value::Int),
            Value::Text(s.map_id.clone()),
            Value::Text(s.map_checksum.clone()),
            t(&s.strategy_map_id),
            t(&s.strategy_map_checksum),
            Value::Text(s.method.clone()),
            Value::Float(s.mass_kg),
            Value::Float(s.velocity_m_s),
            f(s.mass_sigma_kg),
            f(s.velocity_sigma_m_s),
            t(&s.fit_verdict),
            f(s.reduced_chi_square),
            Value::Float(s.decision_time_s),
            Value::Text(s.decision_rule.clone()),
            t(&s.strategy),
            Value::Int(s.warnings),
            Value::Float(s.compute_time_us),
            Value::Text(self.options.clone()),
            Value::Text(self.result.clone()),
            Value::Float(s.sample_rate_hz),
            f(self.initial_gauge_pressure_pa),
            Value::Int(s.trace_samples),
            Value::Int(self.trace_channels),
            if self.trace.is_some() {
                Value::Text(TRACE_ENCODING.into())
            } else {
                Value::Null
            },
            t(&self.trace_note),
        ]
    }
}

/// The SQL of one migration, written for both databases: `{id}` is the id column's type and
/// `{blob}` the binary type.
pub struct Migration {
    /// Version (1, 2, ...), applied in order, each once.
    pub version: i64,
    /// What it does.
    pub name: &'static str,
    /// Statements, separated by `;`.
    pub sql: &'static str,
}

/// Every migration, oldest first.
pub const MIGRATIONS: &[Migration] = &[Migration {
    version: 1,
    name: "impacts and labels",
    sql: "CREATE TABLE impacts (
            id {id},
            recorded_at_ms BIGINT NOT NULL,
            door TEXT NOT NULL,
            route TEXT NOT NULL,
            request_id TEXT,
            client TEXT,
            test_id TEXT,
            labels TEXT NOT NULL,
            stream_sample_index BIGINT,
            map_id TEXT NOT NULL,
            map_checksum TEXT NOT NULL,
            strategy_map_id TEXT,
            strategy_map_checksum TEXT,
            method TEXT NOT NULL,
            mass_kg DOUBLE PRECISION NOT NULL,
            velocity_m_s DOUBLE PRECISION NOT NULL,
            mass_sigma_kg DOUBLE PRECISION,
            velocity_sigma_m_s DOUBLE PRECISION,
            fit_verdict TEXT,
            reduced_chi_square DOUBLE PRECISION,
            decision_time_s DOUBLE PRECISION NOT NULL,
            decision_rule TEXT NOT NULL,
            strategy TEXT,
            warnings BIGINT NOT NULL,
            compute_time_us DOUBLE PRECISION NOT NULL,
            options TEXT NOT NULL,
            result TEXT NOT NULL,
            sample_rate_hz DOUBLE PRECISION NOT NULL,
            initial_gauge_pressure_pa DOUBLE PRECISION,
            trace_samples BIGINT NOT NULL,
            trace_channels BIGINT NOT NULL,
            trace_encoding TEXT,
            trace_note TEXT,
            trace {blob}
        );
        CREATE INDEX impacts_time ON impacts (recorded_at_ms, id);
        CREATE INDEX impacts_map_time ON impacts (map_id, recorded_at_ms, id);
        CREATE INDEX impacts_test_time ON impacts (test_id, recorded_at_ms, id);
        CREATE TABLE impact_labels (
            label TEXT NOT NULL,
            impact_id BIGINT NOT NULL REFERENCES impacts (id) ON DELETE CASCADE,
            PRIMARY KEY (label, impact_id)
        );
        CREATE INDEX impact_labels_impact ON impact_labels (impact_id)",
}];

/// The latest schema version this binary writes.
pub fn latest_version() -> i64 {
    MIGRATIONS.last().map_or(0, |m| m.version)
}

/// The statements of a migration with the database's types filled in.
pub fn statements(m: &Migration, id_type: &str, blob_type: &str) -> Vec<String> {
    m.sql
        .replace("{id}", id_type)
        .replace("{blob}", blob_type)
        .split(';')
        .map(|s| s.trim().to_string())
        .filter(|s| !s.is_empty())
        .collect()
}

/// What a database holding the record does; [`sqlite::Sqlite`] and [`postgres::Postgres`]
/// implement it with the same SQL.
pub trait Store: Send {
    /// `sqlite` or `postgresql`.
    fn backend(&self) -> &'static str;
    /// The schema version the database is at.
    fn schema_version(&mut self) -> Result<i64, RecordError>;
    /// Writes the rows in one transaction; their ids in order.
    fn insert(&mut self, rows: &[Row]) -> Result<Vec<i64>, RecordError>;
    /// The page of summaries `q` asks for, newest first.
    fn query(&mut self, q: &Query) -> Result<Vec<Summary>, RecordError>;
    /// One record, with its trace when asked.
    fn get(&mut self, id: i64, with_trace: bool) -> Result<Option<Detail>, RecordError>;
    /// Deletes one record; whether it existed.
    fn delete(&mut self, id: i64) -> Result<bool, RecordError>;
    /// Applies the retention policy as of `now_ms`; the records deleted.
    fn prune(
        &mut self,
        retention_days: Option<f64>,
        max_records: Option<u64>,
        now_ms: i64,
    ) -> Result<u64, RecordError>;
    /// Number of records.
    fn count(&mut self) -> Result<u64, RecordError>;
}

/// A row read back, column by column: each database's row type implements it, so that the
/// column order of [`SUMMARY_COLUMNS`] (and of the detail's columns after it) is read in one
/// place.
pub trait Columns {
    /// An integer.
    fn int(&self, i: usize) -> Result<i64, String>;
    /// A nullable integer.
    fn opt_int(&self, i: usize) -> Result<Option<i64>, String>;
    /// A float.
    fn float(&self, i: usize) -> Result<f64, String>;
    /// A nullable float.
    fn opt_float(&self, i: usize) -> Result<Option<f64>, String>;
    /// A text.
    fn text(&self, i: usize) -> Result<String, String>;
    /// A nullable text.
    fn opt_text(&self, i: usize) -> Result<Option<String>, String>;
    /// A boolean (SQLite: an integer).
    fn flag(&self, i: usize) -> Result<bool, String>;
    /// A nullable blob.
    fn opt_blob(&self, i: usize) -> Result<Option<Vec<u8>>, String>;
}

/// Implements [`Columns`] for a row wrapper whose `$get(row, i)` reads any column type
/// (rusqlite's `get`, postgres' `try_get`).
#[cfg(feature = "record")]
macro_rules! columns_by {
    ($ty:ty, $get:ident) => {
        impl $crate::record::Columns for $ty {
            fn int(&self, i: usize) -> Result<i64, String> {
                self.0.$get(i).map_err(|e| e.to_string())
            }
            fn opt_int(&self, i: usize) -> Result<Option<i64>, String> {
                self.0.$get(i).map_err(|e| e.to_string())
            }
            fn float(&self, i: usize) -> Result<f64, String> {
                self.0.$get(i).map_err(|e| e.to_string())
            }
            fn opt_float(&self, i: usize) -> Result<Option<f64>, String> {
                self.0.$get(i).map_err(|e| e.to_string())
            }
            fn text(&self, i: usize) -> Result<String, String> {
                self.0.$get(i).map_err(|e| e.to_string())
            }
            fn opt_text(&self, i: usize) -> Result<Option<String>, String> {
                self.0.$get(i).map_err(|e| e.to_string())
            }
            fn flag(&self, i: usize) -> Result<bool, String> {
                self.0.$get(i).map_err(|e| e.to_string())
            }
            fn opt_blob(&self, i: usize) -> Result<Option<Vec<u8>>, String> {
                self.0.$get(i).map_err(|e| e.to_string())
            }
        }
    };
}
#[cfg(feature = "record")]
pub(crate) use columns_by;

/// The summary of a row selected with [`SUMMARY_COLUMNS`] first.
pub fn summary_of(r: &dyn Columns) -> Result<Summary, RecordError> {
    let e = RecordError::Database;
    let door = r.text(2).map_err(e)?;
    Ok(Summary {
        id: r.int(0).map_err(e)?,
        recorded_at: format_utc_ms(r.int(1).map_err(e)?),
        door: Door::parse(&door).unwrap_or(Door::Http),
        route: r.text(3).map_err(e)?,
        test_id: r.opt_text(4).map_err(e)?,
        labels: labels_of(&r.text(5).map_err(e)?),
        map_id: r.text(6).map_err(e)?,
        map_checksum: r.text(7).map_err(e)?,
        strategy_map_id: r.opt_text(8).map_err(e)?,
        strategy_map_checksum: r.opt_text(9).map_err(e)?,
        method: r.text(10).map_err(e)?,
        mass_kg: r.float(11).map_err(e)?,
        velocity_m_s: r.float(12).map_err(e)?,
        mass_sigma_kg: r.opt_float(13).map_err(e)?,
        velocity_sigma_m_s: r.opt_float(14).map_err(e)?,
        fit_verdict: r.opt_text(15).map_err(e)?,
        reduced_chi_square: r.opt_float(16).map_err(e)?,
        decision_time_s: r.float(17).map_err(e)?,
        decision_rule: r.text(18).map_err(e)?,
        strategy: r.opt_text(19).map_err(e)?,
        warnings: r.int(20).map_err(e)?,
        compute_time_us: r.float(21).map_err(e)?,
        sample_rate_hz: r.float(22).map_err(e)?,
        trace_samples: r.int(23).map_err(e)?,
        trace_stored: r.flag(24).map_err(e)?,
    })
}

/// The columns a record's detail selects after [`SUMMARY_COLUMNS`]; the last is the trace
/// (`NULL` of the blob type when it is not asked for).
pub fn detail_columns(trace: &str) -> String {
    format!("{SUMMARY_COLUMNS}, request_id, client, stream_sample_index, options, result, trace_note, trace_encoding, trace_channels, initial_gauge_pressure_pa, {trace}")
}

/// The detail of a row selected with [`detail_columns`].
pub fn detail_from_row(r: &dyn Columns) -> Result<Detail, RecordError> {
    let e = RecordError::Database;
    let s = summary_of(r)?;
    let trace = match r.opt_blob(34).map_err(e)? {
        Some(b) => Some((
            r.opt_text(31).map_err(e)?,
            r.int(32).map_err(e)?,
            r.opt_float(33).map_err(e)?,
            b,
        )),
        None => None,
    };
    detail_of(
        s,
        r.opt_text(25).map_err(e)?,
        r.opt_text(26).map_err(e)?,
        r.opt_int(27).map_err(e)?,
        &r.text(28).map_err(e)?,
        &r.text(29).map_err(e)?,
        r.opt_text(30).map_err(e)?,
        trace,
    )
}

/// A stored trace as read: its encoding, channels, initial pressure and bytes.
pub type PackedTrace = (Option<String>, i64, Option<f64>, Vec<u8>);

/// The detail of a row read back: the summary columns, then request id, client, stream
/// index, options, result, trace note, and the trace (encoding, channels, initial pressure,
/// bytes).
#[allow(clippy::too_many_arguments)]
pub fn detail_of(
    summary: Summary,
    request_id: Option<String>,
    client: Option<String>,
    stream_sample_index: Option<i64>,
    options: &str,
    result: &str,
    trace_note: Option<String>,
    trace: Option<PackedTrace>,
) -> Result<Detail, RecordError> {
    let id = summary.id;
    let corrupt = |what: String| RecordError::Corrupt { id, what };
    let trace = match trace {
        None => None,
        Some((encoding, channels, p0, bytes)) => {
            if encoding.as_deref() != Some(TRACE_ENCODING) {
                return Err(corrupt(format!(
                    "trace encoding {encoding:?}, this binary reads {TRACE_ENCODING}"
                )));
            }
            let samples = usize::try_from(summary.trace_samples).unwrap_or(usize::MAX);
            let ch = match channels {
                1 => 1,
                2 => 2,
                c => return Err(corrupt(format!("trace with {c} channels"))),
            };
            let mut v = decode_trace(&bytes, ch, samples)
                .ok_or_else(|| corrupt("the trace does not unpack".into()))?;
            let accel = (ch == 2).then(|| v.pop()).flatten();
            let force = v.pop().unwrap_or_default();
            Some(StoredTrace {
                sample_rate_hz: summary.sample_rate_hz,
                force_n: force,
                piston_acceleration_m_s2: accel,
                initial_gauge_pressure_pa: p0,
            })
        }
    };
    Ok(Detail {
        summary,
        request_id,
        client,
        stream_sample_index,
        options: serde_json::from_str(options).map_err(|e| corrupt(format!("options: {e}")))?,
        result: serde_json::from_str(result).map_err(|e| corrupt(format!("result: {e}")))?,
        trace_note,
        trace,
    })
}

/// Parses the labels column.
pub fn labels_of(text: &str) -> Vec<String> {
    serde_json::from_str(text).unwrap_or_default()
}

// ---- UTC time, RFC 3339 -------------------------------------------------------------------

/// Days since 1970-01-01 of a civil date (proleptic Gregorian; H. Hinnant's algorithm).
fn days_from_civil(y: i64, m: i64, d: i64) -> i64 {
    let y = if m <= 2 { y - 1 } else { y };
    let era = y.div_euclid(400);
    let yoe = y - era * 400;
    let mp = (m + 9) % 12;
    let doy = (153 * mp + 2) / 5 + d - 1;
    let doe = yoe * 365 + yoe / 4 - yoe / 100 + doy;
    era * 146_097 + doe - 719_468
}

/// The civil date of a day count since 1970-01-01.
fn civil_from_days(z: i64) -> (i64, i64, i64) {
    let z = z + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let y = yoe + era * 400;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    (if m <= 2 { y + 1 } else { y }, m, d)
}

/// `2026-12-14T14:02:00.123Z` of UTC milliseconds since 1970.
pub fn format_utc_ms(ms: i64) -> String {
    let days = ms.div_euclid(86_400_000);
    let rem = ms.rem_euclid(86_400_000);
    let (y, m, d) = civil_from_days(days);
    format!(
        "{y:04}-{m:02}-{d:02}T{:02}:{:02}:{:02}.{:03}Z",
        rem / 3_600_000,
        rem / 60_000 % 60,
        rem / 1000 % 60,
        rem % 1000
    )
}

/// UTC milliseconds of an RFC 3339 time (`2026-12-14T14:02:00Z`, fractions and `+01:00`
/// offsets accepted) or of a date alone (`2026-12-14`, its midnight UTC).
pub fn parse_utc(s: &str) -> Option<i64> {
    let s = s.trim();
    let b = s.as_bytes();
    let num = |r: std::ops::Range<usize>| -> Option<i64> {
        let t = s.get(r)?;
        t.bytes()
            .all(|c| c.is_ascii_digit())
            .then(|| t.parse().ok())?
    };
    if b.len() < 10 || b[4] != b'-' || b[7] != b'-' {
        return None;
    }
    let (y, mo, d) = (num(0..4)?, num(5..7)?, num(8..10)?);
    let dim = [
        31,
        28 + i64::from(y % 4 == 0 && (y % 100 != 0 || y % 400 == 0)),
        31,
        30,
        31,
        30,
        31,
        31,
        30,
        31,
        30,
        31,
    ];
    if !(1..=12).contains(&mo) || d < 1 || d > dim[(mo - 1) as usize] {
        return None;
    }
    let day_ms = days_from_civil(y, mo, d) * 86_400_000;
    if b.len() == 10 {
        return Some(day_ms);
    }
    if !matches!(b[10], b'T' | b't' | b' ') || b.len() < 19 || b[13] != b':' || b[16] != b':' {
        return None;
    }
    let (h, mi, se) = (num(11..13)?, num(14..16)?, num(17..19)?);
    if h > 23 || mi > 59 || se > 60 {
        return None;
    }
    let mut i = 19;
    let mut frac_ms = 0i64;
    if b.get(i) == Some(&b'.') {
        let start = i + 1;
        i = start;
        while b.get(i).is_some_and(|c| c.is_ascii_digit()) {
            i += 1;
        }
        if i == start {
            return None;
        }
        let digits = &s[start..i.min(start + 3)];
        frac_ms = digits.parse::<i64>().ok()? * 10i64.pow(3 - digits.len() as u32);
    }
    let offset_min = match &s[i..] {
        "Z" | "z" => 0,
        o if o.len() == 6 && (o.starts_with('+') || o.starts_with('-')) && &o[3..4] == ":" => {
            let sign = if o.starts_with('-') { -1 } else { 1 };
            let (oh, om) = (num(i + 1..i + 3)?, num(i + 4..i + 6)?);
            if oh > 23 || om > 59 {
                return None;
            }
            sign * (oh * 60 + om)
        }
        _ => return None,
    };
    Some(day_ms + ((h * 60 + mi - offset_min) * 60 + se) * 1000 + frac_ms)
}

// ---- CSV ----------------------------------------------------------------------------------

/// The CSV export's header.
pub const CSV_HEADER: &str = "id,recorded_at,door,route,test_id,labels,map_id,map_checksum,strategy_map_id,method,mass_kg,velocity_m_s,mass_sigma_kg,velocity_sigma_m_s,fit_verdict,reduced_chi_square,decision_time_s,decision_rule,strategy,warnings,compute_time_us,sample_rate_hz,trace_samples,trace_stored";

fn csv_field(s: &str) -> String {
    // A leading =, +, - or @ would be a formula in a spreadsheet: quote it with a '.
    let s = if s.starts_with(['=', '+', '-', '@']) && s.parse::<f64>().is_err() {
        format!("'{s}")
    } else {
        s.to_string()
    };
    if s.contains([',', '"', '\n', '\r']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s
    }
}

/// One summary as a CSV line (no newline).
pub fn csv_line(s: &Summary) -> String {
    let o = |v: &Option<String>| csv_field(v.as_deref().unwrap_or(""));
    let f = |v: Option<f64>| v.map(|x| x.to_string()).unwrap_or_default();
    [
        s.id.to_string(),
        csv_field(&s.recorded_at),
        s.door.as_str().into(),
        csv_field(&s.route),
        o(&s.test_id),
        csv_field(&s.labels.join(";")),
        csv_field(&s.map_id),
        csv_field(&s.map_checksum),
        o(&s.strategy_map_id),
        csv_field(&s.method),
        s.mass_kg.to_string(),
        s.velocity_m_s.to_string(),
        f(s.mass_sigma_kg),
        f(s.velocity_sigma_m_s),
        o(&s.fit_verdict),
        f(s.reduced_chi_square),
        s.decision_time_s.to_string(),
        csv_field(&s.decision_rule),
        o(&s.strategy),
        s.warnings.to_string(),
        s.compute_time_us.to_string(),
        s.sample_rate_hz.to_string(),
        s.trace_samples.to_string(),
        s.trace_stored.to_string(),
    ]
    .join(",")
}

/// Summaries as a CSV document (header and one line each).
pub fn csv(rows: &[Summary]) -> String {
    let mut out = String::with_capacity(64 + rows.len() * 256);
    out.push_str(CSV_HEADER);
    out.push('\n');
    for r in rows {
        out.push_str(&csv_line(r));
        out.push('\n');
    }
    out
}

// ---- Re-identification --------------------------------------------------------------------

/// What was decided, in a few numbers, for a side-by-side view.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Verdict {
    /// Map used.
    pub map_id: String,
    /// Mass (kg).
    pub mass_kg: f64,
    /// Velocity (m/s).
    pub velocity_m_s: f64,
    /// Fit verdict.
    pub fit_verdict: Option<String>,
    /// Decision instant (s).
    pub decision_time_s: f64,
    /// Recommended strategy.
    pub strategy: Option<String>,
}

impl Verdict {
    /// What the record says was decided then.
    pub fn of_summary(s: &Summary) -> Verdict {
        Verdict {
            map_id: s.map_id.clone(),
            mass_kg: s.mass_kg,
            velocity_m_s: s.velocity_m_s,
            fit_verdict: s.fit_verdict.clone(),
            decision_time_s: s.decision_time_s,
            strategy: s.strategy.clone(),
        }
    }

    /// What an identification and its recommendation decide now.
    pub fn of_answer(id: &Identification, rec: Option<&Recommendation>) -> Verdict {
        Verdict {
            map_id: id.map_id.clone(),
            mass_kg: id.mass_kg,
            velocity_m_s: id.velocity_m_s,
            fit_verdict: id.fit.map(|f| enum_name(&f.verdict)),
            decision_time_s: id.decision_time_s,
            strategy: rec.map(|r| r.strategy.clone()),
        }
    }
}

/// One stored impact identified again with another map, beside what was decided then.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Comparison {
    /// Record id.
    pub id: i64,
    /// When it was recorded.
    pub recorded_at: String,
    /// Test id.
    pub test_id: Option<String>,
    /// Then.
    pub then: Verdict,
    /// Now (null when the trace could not be identified with the new map, see `problem`).
    pub now: Option<Verdict>,
    /// Relative mass change, now / then - 1.
    pub mass_change: Option<f64>,
    /// Relative velocity change.
    pub velocity_change: Option<f64>,
    /// Whether the recommended strategy differs.
    pub strategy_changed: bool,
    /// Whether the fit verdict differs.
    pub fit_changed: bool,
    /// Why it could not be identified again (no stored trace, not an impact for this map).
    pub problem: Option<String>,
}

impl Comparison {
    /// Then beside now.
    pub fn new(
        s: &Summary,
        now: Result<(&Identification, Option<&Recommendation>), String>,
    ) -> Comparison {
        let then = Verdict::of_summary(s);
        match now {
            Ok((id, rec)) => {
                let now = Verdict::of_answer(id, rec);
                Comparison {
                    id: s.id,
                    recorded_at: s.recorded_at.clone(),
                    test_id: s.test_id.clone(),
                    mass_change: Some(now.mass_kg / then.mass_kg - 1.0),
                    velocity_change: Some(now.velocity_m_s / then.velocity_m_s - 1.0),
                    strategy_changed: now.strategy != then.strategy,
                    fit_changed: now.fit_verdict != then.fit_verdict,
                    then,
                    now: Some(now),
                    problem: None,
                }
            }
            Err(p) => Comparison {
                id: s.id,
                recorded_at: s.recorded_at.clone(),
                test_id: s.test_id.clone(),
                then,
                now: None,
                mass_change: None,
                velocity_change: None,
                strategy_changed: false,
                fit_changed: false,
                problem: Some(p),
            },
        }
    }
}

/// A batch of comparisons and what they add up to.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct ComparisonSummary {
    /// Map identified with now.
    pub map_id: String,
    /// Records compared.
    pub records: usize,
    /// Of which identified again.
    pub identified: usize,
    /// Median of |mass change|.
    pub median_abs_mass_change: Option<f64>,
    /// Largest |mass change|.
    pub max_abs_mass_change: Option<f64>,
    /// Median of |velocity change|.
    pub median_abs_velocity_change: Option<f64>,
    /// Records whose strategy changes.
    pub strategy_changes: usize,
    /// Records whose fit verdict changes.
    pub fit_changes: usize,
    /// The cursor of the next batch (same query), when there may be more.
    pub next_cursor: Option<String>,
    /// Each record.
    pub comparisons: Vec<Comparison>,
}

impl ComparisonSummary {
    /// Sums up `comparisons`.
    pub fn new(map_id: &str, comparisons: Vec<Comparison>, next_cursor: Option<String>) -> Self {
        let med = |mut v: Vec<f64>| -> Option<f64> {
            if v.is_empty() {
                return None;
            }
            v.sort_by(f64::total_cmp);
            Some(v[v.len() / 2])
        };
        let dm: Vec<f64> = comparisons
            .iter()
            .filter_map(|c| c.mass_change.map(f64::abs))
            .collect();
        let dv: Vec<f64> = comparisons
            .iter()
            .filter_map(|c| c.velocity_change.map(f64::abs))
            .collect();
        ComparisonSummary {
            map_id: map_id.into(),
            records: comparisons.len(),
            identified: dm.len(),
            max_abs_mass_change: dm.iter().copied().reduce(f64::max),
            median_abs_mass_change: med(dm),
            median_abs_velocity_change: med(dv),
            strategy_changes: comparisons.iter().filter(|c| c.strategy_changed).count(),
            fit_changes: comparisons.iter().filter(|c| c.fit_changed).count(),
            next_cursor,
            comparisons,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn time_round_trips() {
        assert_eq!(format_utc_ms(0), "1970-01-01T00:00:00.000Z");
        let t = parse_utc("2026-12-14T14:02:03.5Z").unwrap();
        assert_eq!(format_utc_ms(t), "2026-12-14T14:02:03.500Z");
        assert_eq!(parse_utc("2026-12-14T15:02:03.5+01:00"), Some(t));
        assert_eq!(
            parse_utc("2024-02-29").map(format_utc_ms).unwrap(),
            "2024-02-29T00:00:00.000Z"
        );
        for bad in [
            "2023-02-29",
            "2026-13-01",
            "x",
            "2026-12-14T25:00:00Z",
            "2026-12-14T10:00:00",
        ] {
            assert_eq!(parse_utc(bad), None, "{bad}");
        }
        for ms in [-86_400_001i64, 951_782_400_000, 4_102_444_800_123] {
            assert_eq!(parse_utc(&format_utc_ms(ms)), Some(ms));
        }
    }

    #[test]
    fn trace_packing_is_lossless_and_refuses_garbage() {
        let f: Vec<f64> = (0..3000)
            .map(|i| (i as f64 * 0.01).sin() * 1e3 + 0.1 * (i % 7) as f64)
            .collect();
        let a: Vec<f64> = (0..3000).map(|i| -(i as f64).sqrt()).collect();
        let bytes = encode_trace(&[&f, &a]);
        assert!(bytes.len() < 2 * 3000 * 8);
        let back = decode_trace(&bytes, 2, 3000).unwrap();
        assert!(back[0]
            .iter()
            .zip(&f)
            .all(|(x, y)| x.to_bits() == y.to_bits()));
        assert!(back[1]
            .iter()
            .zip(&a)
            .all(|(x, y)| x.to_bits() == y.to_bits()));
        assert!(decode_trace(&bytes, 2, 2999).is_none());
        assert!(decode_trace(&bytes[..bytes.len() / 2], 2, 3000).is_none());
        assert!(decode_trace(&[255, 255, 255, 255, 0], 1, 1 << 29).is_none());
    }

    #[test]
    fn tags_are_checked() {
        assert!(
            Tags::new(Some("drop 17".into()), vec!["a".into(), "a".into()])
                .unwrap()
                .labels
                == vec!["a"]
        );
        assert_eq!(
            Tags::new(Some(String::new()), vec![]).unwrap_err().field,
            "test_id"
        );
        assert_eq!(
            Tags::new(None, vec!["no spaces".into()]).unwrap_err().field,
            "labels"
        );
        assert_eq!(
            Tags::new(None, vec!["x".into(); 17]).unwrap_err().field,
            "labels"
        );
    }

    #[test]
    fn csv_quotes_and_defuses_formulas() {
        assert_eq!(csv_field("a,b"), "\"a,b\"");
        assert_eq!(csv_field("=HYPERLINK(1)"), "'=HYPERLINK(1)");
        assert_eq!(csv_field("-1.5"), "-1.5");
    }

    #[test]
    fn where_clause_numbers_placeholders() {
        let q = Query {
            map_id: Some("m".into()),
            label: Some("l".into()),
            before: Some(Cursor {
                recorded_at_ms: 5,
                id: 9,
            }),
            ..Query::default()
        };
        let (w, p) = where_clause(&q, &|i| format!("${i}"));
        assert!(
            w.contains("map_id = $1") && w.contains("l.label = $2") && w.contains("< ($3, $4)"),
            "{w}"
        );
        assert_eq!(p.len(), 4);
    }
}
