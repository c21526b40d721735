//! The database side, one SQL text for both databases: the where-clause of a query, the
//! columns, the versioned migrations, the [`Store`] interface and decoding a row.

#[allow(unused_imports)]
use super::*;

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
    for (v, cond) in [
        (q.peak_force_min_n, "peak_force_n >= "),
        (q.peak_force_max_n, "peak_force_n <= "),
        (q.absorbed_energy_min_j, "absorbed_energy_j >= "),
        (q.absorbed_energy_max_j, "absorbed_energy_j <= "),
    ] {
        if let Some(v) = v {
            push(&|n| format!("{cond}{}", n[0]), vec![Param::Float(v)]);
        }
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
pub const SUMMARY_COLUMNS: &str = "id, recorded_at_ms, door, route, test_id, labels, map_id, map_checksum, strategy_map_id, strategy_map_checksum, method, mass_kg, velocity_m_s, mass_sigma_kg, velocity_sigma_m_s, fit_verdict, reduced_chi_square, decision_time_s, decision_rule, strategy, warnings, compute_time_us, sample_rate_hz, trace_samples, trace IS NOT NULL, peak_force_n, absorbed_energy_j";

/// The columns of [`Row`] an insert writes, in order.
pub const INSERT_COLUMNS: [&str; 34] = [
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
    "peak_force_n",
    "absorbed_energy_j",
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
            f(s.peak_force_n),
            f(s.absorbed_energy_j),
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
pub const MIGRATIONS: &[Migration] = &[
    Migration {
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
    },
    Migration {
        version: 2,
        name: "the impact analysis's peak force and absorbed energy",
        sql: "ALTER TABLE impacts ADD COLUMN peak_force_n DOUBLE PRECISION;
        ALTER TABLE impacts ADD COLUMN absorbed_energy_j DOUBLE PRECISION",
    },
];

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
    /// What the record takes on disk.
    fn footprint(&mut self) -> Result<Footprint, RecordError>;
    /// Deletes the oldest records until the live rows hold at most `target` bytes, then gives
    /// the freed space back where the database can and bounds its log; the records deleted.
    fn shrink(&mut self, target: u64) -> Result<u64, RecordError>;
    /// Bounds the write-ahead log after a write (a checkpoint where the database keeps one).
    fn checkpoint(&mut self) -> Result<(), RecordError> {
        Ok(())
    }
}

/// What the record takes on disk.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Footprint {
    /// The database's files (SQLite: the file and its write-ahead log; PostgreSQL: the
    /// record's tables with their indexes and TOAST).
    pub total_bytes: u64,
    /// Of that, what the records hold (the rest is free space the database reuses).
    pub live_bytes: u64,
}

/// How many of `count` records, the oldest, to delete so that `live` bytes fall to `target`
/// (at least one, when over it; by the average record's size).
pub fn records_to_delete(count: u64, live: u64, target: u64) -> u64 {
    if live <= target || count == 0 {
        return 0;
    }
    let per = (live / count).max(1);
    ((live - target).div_ceil(per)).clamp(1, count)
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
        peak_force_n: r.opt_float(25).map_err(e)?,
        absorbed_energy_j: r.opt_float(26).map_err(e)?,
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
    let trace = match r.opt_blob(36).map_err(e)? {
        Some(b) => Some((
            r.opt_text(33).map_err(e)?,
            r.int(34).map_err(e)?,
            r.opt_float(35).map_err(e)?,
            b,
        )),
        None => None,
    };
    detail_of(DetailColumns {
        summary: s,
        request_id: r.opt_text(27).map_err(e)?,
        client: r.opt_text(28).map_err(e)?,
        stream_sample_index: r.opt_int(29).map_err(e)?,
        options: r.text(30).map_err(e)?,
        result: r.text(31).map_err(e)?,
        trace_note: r.opt_text(32).map_err(e)?,
        trace,
    })
}

/// The columns of a record's detail as read back, before they are checked and decoded.
pub struct DetailColumns {
    /// The summary columns.
    pub summary: Summary,
    /// Request or stream id.
    pub request_id: Option<String>,
    /// The client.
    pub client: Option<String>,
    /// The stream's sample index at the decision.
    pub stream_sample_index: Option<i64>,
    /// The options (JSON text).
    pub options: String,
    /// The answer (JSON text).
    pub result: String,
    /// Why the trace is not kept, when it is not.
    pub trace_note: Option<String>,
    /// The packed trace, when asked for and kept.
    pub trace: Option<PackedTrace>,
}

/// A stored trace as read: its encoding, channels, initial pressure and bytes.
pub type PackedTrace = (Option<String>, i64, Option<f64>, Vec<u8>);

/// The detail of a row read back: its columns checked, the options and answer parsed, the
/// trace unpacked.
pub fn detail_of(c: DetailColumns) -> Result<Detail, RecordError> {
    let DetailColumns {
        summary,
        request_id,
        client,
        stream_sample_index,
        options,
        result,
        trace_note,
        trace,
    } = c;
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
        options: serde_json::from_str(&options).map_err(|e| corrupt(format!("options: {e}")))?,
        result: serde_json::from_str(&result).map_err(|e| corrupt(format!("result: {e}")))?,
        trace_note,
        trace,
    })
}

/// Parses the labels column.
pub fn labels_of(text: &str) -> Vec<String> {
    serde_json::from_str(text).unwrap_or_default()
}
