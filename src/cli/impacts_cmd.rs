//! `impacts`: the impact record from the command line (list, export, show, re-identify with
//! another map, delete, prune), and the record flags `serve` and `identify --record` share.
//! The same library code answers as over HTTP: the query is made from the same parameters
//! ([`impactometer::record::Query::from_params`]) and a re-identification goes through the
//! door ([`impactometer::service::Service::reidentify`]).

use std::collections::HashMap;
use std::path::Path;

use impactometer::record::writer::Location;
use impactometer::record::{self, ComparisonSummary, Query, Settings, Store};

use super::*;

/// Where the impact record lives and how much it keeps.
#[derive(Args, Debug, Clone)]
pub struct RecordArgs {
    /// The impact record: an SQLite file, a postgres:// URL (replicas sharing one record), or
    /// `off`. Default: impacts.sqlite in the maps folder when the folder exists, else off.
    #[arg(long = "record", env = "IMPACTOMETER_RECORD")]
    pub record: Option<String>,
    /// Records waiting to be written; one more is dropped and counted
    /// (impactometer_records_dropped_total). A kill -9 loses at most this many plus one batch
    /// (64).
    #[arg(long, env = "IMPACTOMETER_RECORD_QUEUE", default_value_t = 256)]
    pub record_queue: usize,
    /// Largest packed trace kept (bytes); an impact with a larger one is recorded without it.
    #[arg(long, env = "IMPACTOMETER_RECORD_MAX_TRACE_BYTES", default_value_t = 8 << 20)]
    pub record_max_trace_bytes: usize,
    /// Delete records older than this many days (checked every minute; default: keep).
    #[arg(long, env = "IMPACTOMETER_RECORD_RETENTION_DAYS")]
    pub record_retention_days: Option<f64>,
    /// Keep at most this many records, the oldest deleted first (0: no cap).
    #[arg(
        long,
        env = "IMPACTOMETER_RECORD_MAX_RECORDS",
        default_value_t = 1_000_000
    )]
    pub record_max_records: u64,
    /// The record's byte budget on disk (database and log), e.g. 200MB, 2GiB or 0 for none:
    /// past 90% of it the oldest records are deleted down to 75% (counted:
    /// impactometer_records_pruned_for_space_total), and a trace over a fiftieth of it is
    /// recorded without its samples (the row says so).
    #[arg(long, env = "IMPACTOMETER_RECORD_MAX_BYTES", default_value = "2GiB", value_parser = parse_bytes)]
    pub record_max_bytes: u64,
}

/// A byte count: a number with an optional unit (B, kB, MB, GB: powers of 1000; KiB, MiB,
/// GiB: of 1024).
pub fn parse_bytes(s: &str) -> Result<u64, String> {
    let t = s.trim();
    let split = t
        .find(|c: char| !(c.is_ascii_digit() || c == '.'))
        .unwrap_or(t.len());
    let (num, unit) = t.split_at(split);
    let v: f64 = num
        .parse()
        .map_err(|_| format!("{s:?}: a number of bytes, e.g. 200MB or 2GiB"))?;
    let k = match unit.trim() {
        "" | "B" => 1.0,
        "kB" | "KB" | "k" => 1e3,
        "MB" | "M" => 1e6,
        "GB" | "G" => 1e9,
        "KiB" => 1024.0,
        "MiB" => 1048576.0,
        "GiB" => 1073741824.0,
        u => {
            return Err(format!(
                "{s:?}: unit {u:?} is not one of B, kB, MB, GB, KiB, MiB, GiB"
            ))
        }
    };
    let b = v * k;
    if !(b.is_finite() && (0.0..=1e18).contains(&b)) {
        return Err(format!("{s:?}: out of range"));
    }
    Ok(b as u64)
}

impl RecordArgs {
    /// The settings, checked.
    pub fn settings(&self) -> Result<Settings, String> {
        if !(1..=1_000_000).contains(&self.record_queue) {
            return Err("--record-queue: accepted 1 to 1000000".into());
        }
        if let Some(d) = self.record_retention_days {
            if !(d.is_finite() && d > 0.0) {
                return Err("--record-retention-days: accepted a positive number of days".into());
            }
        }
        Ok(Settings {
            queue: self.record_queue,
            max_trace_bytes: self.record_max_trace_bytes,
            retention_days: self.record_retention_days,
            max_records: (self.record_max_records > 0).then_some(self.record_max_records),
            max_bytes: match self.record_max_bytes {
                0 => None,
                b if b < 1 << 20 => {
                    return Err("--record-max-bytes: accepted 0 (none) or at least 1MiB".into())
                }
                b => Some(b),
            },
            ..Settings::default()
        })
    }

    /// Where the record lives: `--record`, else impacts.sqlite in `maps` when that folder
    /// exists; `None` when off.
    pub fn location(&self, maps: Option<&Path>) -> Option<Location> {
        match self.record.as_deref() {
            Some("off") | Some("") => None,
            Some(s) => Some(Location::parse(s)),
            None => maps
                .filter(|d| d.is_dir())
                .map(|d| Location::Sqlite(d.join("impacts.sqlite"))),
        }
    }
}

/// The record's filters, as flags (the names of the HTTP query parameters).
#[derive(Args, Debug, Clone, Default)]
pub struct FilterArgs {
    /// Recorded at or after (RFC 3339, e.g. 2026-12-14T14:00:00Z, or a date).
    #[arg(long)]
    pub from: Option<String>,
    /// Recorded before.
    #[arg(long)]
    pub to: Option<String>,
    /// Identified with this map (then).
    #[arg(long)]
    pub map_id: Option<String>,
    /// The client's test id.
    #[arg(long)]
    pub test_id: Option<String>,
    /// Carries this label.
    #[arg(long)]
    pub label: Option<String>,
    /// good, poor or mismatch.
    #[arg(long)]
    pub fit_verdict: Option<String>,
    /// http, stream or cli.
    #[arg(long)]
    pub door: Option<String>,
    /// Mass at least (kg).
    #[arg(long)]
    pub mass_min_kg: Option<f64>,
    /// Mass at most (kg).
    #[arg(long)]
    pub mass_max_kg: Option<f64>,
    /// Velocity at least (m/s).
    #[arg(long)]
    pub velocity_min_m_s: Option<f64>,
    /// Velocity at most (m/s).
    #[arg(long)]
    pub velocity_max_m_s: Option<f64>,
    /// The analysis's peak force at least (N).
    #[arg(long)]
    pub peak_force_min_n: Option<f64>,
    /// The analysis's peak force at most (N).
    #[arg(long)]
    pub peak_force_max_n: Option<f64>,
    /// The analysis's absorbed energy at least (J).
    #[arg(long)]
    pub absorbed_energy_min_j: Option<f64>,
    /// The analysis's absorbed energy at most (J).
    #[arg(long)]
    pub absorbed_energy_max_j: Option<f64>,
    /// Records (default 100; CSV 10000).
    #[arg(long)]
    pub limit: Option<usize>,
    /// The previous page's next cursor.
    #[arg(long)]
    pub cursor: Option<String>,
}

impl FilterArgs {
    /// The query, checked as the HTTP query parameters are.
    pub fn query(&self, default_limit: usize, max_limit: usize) -> Result<Query, String> {
        let mut p: HashMap<String, String> = HashMap::new();
        let mut put = |k: &str, v: Option<String>| {
            if let Some(v) = v {
                p.insert(k.to_string(), v);
            }
        };
        put("from", self.from.clone());
        put("to", self.to.clone());
        put("map_id", self.map_id.clone());
        put("test_id", self.test_id.clone());
        put("label", self.label.clone());
        put("fit_verdict", self.fit_verdict.clone());
        put("door", self.door.clone());
        put("mass_min_kg", self.mass_min_kg.map(|x| x.to_string()));
        put("mass_max_kg", self.mass_max_kg.map(|x| x.to_string()));
        put(
            "velocity_min_m_s",
            self.velocity_min_m_s.map(|x| x.to_string()),
        );
        put(
            "velocity_max_m_s",
            self.velocity_max_m_s.map(|x| x.to_string()),
        );
        for (k, v) in [
            ("peak_force_min_n", self.peak_force_min_n),
            ("peak_force_max_n", self.peak_force_max_n),
            ("absorbed_energy_min_j", self.absorbed_energy_min_j),
            ("absorbed_energy_max_j", self.absorbed_energy_max_j),
        ] {
            put(k, v.map(|x| x.to_string()));
        }
        put("limit", self.limit.map(|x| x.to_string()));
        put("cursor", self.cursor.clone());
        Query::from_params(&p, "map_id", default_limit, max_limit)
            .map_err(|e| format!("--{}: {}", e.field.replace('_', "-"), e.message))
    }
}

/// The record database a command reads.
#[derive(Args, Debug, Clone)]
pub struct DbArgs {
    /// The record: an SQLite file or a postgres:// URL.
    #[arg(
        long,
        env = "IMPACTOMETER_RECORD",
        default_value = "maps/impacts.sqlite"
    )]
    pub db: String,
}

impl DbArgs {
    fn open(&self) -> Result<Box<dyn Store>, String> {
        let at = Location::parse(&self.db);
        if let Location::Sqlite(p) = &at {
            if !p.is_file() {
                return Err(format!(
                    "--db {}: no record there (the server writes impacts.sqlite in its maps folder; identify --record writes where it is told)",
                    p.display()
                ));
            }
        }
        at.open().map_err(|e| e.to_string())
    }
}

#[derive(Clone, Copy, ValueEnum)]
pub enum ListFormat {
    /// One line per impact.
    Table,
    /// The page as GET /v1/impacts answers.
    Json,
    /// The CSV export.
    Csv,
}

#[derive(Subcommand)]
pub enum ImpactsCommand {
    /// List records, newest first (table, JSON or CSV for the lab's spreadsheet).
    List {
        #[command(flatten)]
        db: DbArgs,
        #[command(flatten)]
        filter: FilterArgs,
        /// Output format.
        #[arg(long, value_enum, default_value_t = ListFormat::Table)]
        format: ListFormat,
        /// Output file (default: stdout).
        #[arg(short, long)]
        output: Option<PathBuf>,
    },
    /// Print one record as JSON (with --trace, its samples).
    Show {
        #[command(flatten)]
        db: DbArgs,
        /// Record id.
        id: i64,
        /// Include the trace.
        #[arg(long)]
        trace: bool,
    },
    /// Identify stored impacts again with another map, beside what was decided then: one
    /// (ID) or every record the filters select.
    Reidentify {
        #[command(flatten)]
        db: DbArgs,
        /// One record id (else the filters choose).
        id: Option<i64>,
        /// The map file to identify with (its folder's strategies/ give the recommendation).
        #[arg(long)]
        map: PathBuf,
        #[command(flatten)]
        filter: FilterArgs,
    },
    /// Delete one record.
    Delete {
        #[command(flatten)]
        db: DbArgs,
        /// Record id.
        id: i64,
    },
    /// Apply a retention policy now: delete records older than --retention-days, and the
    /// oldest beyond --max-records.
    Prune {
        #[command(flatten)]
        db: DbArgs,
        /// Days to keep.
        #[arg(long)]
        retention_days: Option<f64>,
        /// Records to keep.
        #[arg(long)]
        max_records: Option<u64>,
    },
}

fn table(rows: &[record::Summary]) -> String {
    let mut out = format!(
        "{:>8}  {:<24}  {:<6}  {:<16}  {:<12}  {:>9}  {:>8}  {:<8}  {:>8}  {:<16}\n",
        "id",
        "recorded_at",
        "door",
        "test_id",
        "map",
        "mass_kg",
        "v_m_s",
        "fit",
        "t_ms",
        "strategy"
    );
    for r in rows {
        out.push_str(&format!(
            "{:>8}  {:<24}  {:<6}  {:<16}  {:<12}  {:>9.3}  {:>8.4}  {:<8}  {:>8.2}  {:<16}\n",
            r.id,
            r.recorded_at,
            r.door.as_str(),
            r.test_id.as_deref().unwrap_or("-"),
            r.map_id,
            r.mass_kg,
            r.velocity_m_s,
            r.fit_verdict.as_deref().unwrap_or("-"),
            r.decision_time_s * 1e3,
            r.strategy.as_deref().unwrap_or("-"),
        ));
    }
    out
}

fn json<T: serde::Serialize>(v: &T) -> Result<String, String> {
    let mut s = serde_json::to_string_pretty(v).map_err(|e| e.to_string())?;
    s.push('\n');
    Ok(s)
}

pub fn run(cmd: ImpactsCommand) -> Result<(), String> {
    match cmd {
        ImpactsCommand::List {
            db,
            filter,
            format,
            output,
        } => {
            let q = match format {
                ListFormat::Csv => filter.query(10_000, 100_000)?,
                _ => filter.query(100, 1000)?,
            };
            let rows = db.open()?.query(&q).map_err(|e| e.to_string())?;
            let text = match format {
                ListFormat::Table => table(&rows),
                ListFormat::Csv => record::csv(&rows),
                ListFormat::Json => json(&record::Page::new(rows, &q))?,
            };
            write_out(&output, &text)
        }
        ImpactsCommand::Show { db, id, trace } => {
            let d = db
                .open()?
                .get(id, trace)
                .map_err(|e| e.to_string())?
                .ok_or_else(|| format!("no impact {id} in the record"))?;
            write_out(&None, &json(&d)?)
        }
        ImpactsCommand::Reidentify {
            db,
            id,
            map,
            filter,
        } => {
            let maps_dir = map
                .parent()
                .map(|d| d.to_path_buf())
                .filter(|d| !d.as_os_str().is_empty())
                .unwrap_or_else(|| PathBuf::from("maps"));
            let m = load_map(&Some(map))?;
            let new_id = m.id.clone();
            let service = impactometer::service::Service::with_strategy_maps(
                vec![m],
                load_strategy_maps(&maps_dir)?,
                impactometer::service::Limits::local(),
            );
            let mut store = db.open()?;
            let rows = match id {
                Some(id) => vec![
                    store
                        .get(id, false)
                        .map_err(|e| e.to_string())?
                        .ok_or_else(|| format!("no impact {id} in the record"))?
                        .summary,
                ],
                None => store
                    .query(&filter.query(100, 1000)?)
                    .map_err(|e| e.to_string())?,
            };
            let mut out = Vec::with_capacity(rows.len());
            for s in &rows {
                let d = store.get(s.id, true).map_err(|e| e.to_string())?;
                out.push(
                    match d.map(|d| service.reidentify(&d, Some(new_id.clone()))) {
                        Some(Ok((c, _))) => c,
                        Some(Err(e)) => record::Comparison::new(s, Err(e.to_string())),
                        None => record::Comparison::new(s, Err("deleted meanwhile".into())),
                    },
                );
            }
            write_out(&None, &json(&ComparisonSummary::new(&new_id, out, None))?)
        }
        ImpactsCommand::Delete { db, id } => {
            if db.open()?.delete(id).map_err(|e| e.to_string())? {
                eprintln!("deleted impact {id}");
                Ok(())
            } else {
                Err(format!("no impact {id} in the record"))
            }
        }
        ImpactsCommand::Prune {
            db,
            retention_days,
            max_records,
        } => {
            if retention_days.is_none() && max_records.is_none() {
                return Err("give --retention-days, --max-records or both".into());
            }
            if retention_days.is_some_and(|d| !(d.is_finite() && d > 0.0)) {
                return Err("--retention-days: accepted a positive number of days".into());
            }
            let now = impactometer::record::writer::now_ms();
            let n = db
                .open()?
                .prune(retention_days, max_records, now)
                .map_err(|e| e.to_string())?;
            eprintln!("deleted {n} records");
            Ok(())
        }
    }
}
