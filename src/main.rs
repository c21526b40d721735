//! The `impactometer` command line: a thin adapter that parses flags, reads and writes
//! files, and calls the library.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand, ValueEnum};
use impactometer::identify::{self, features::FeatureSet, Method, TraceInput};
use impactometer::maps::{self, MapFile, SimulationSpec};
use impactometer::rig::{Impact, Rig};
use impactometer::signal::{analysis, Noise};
use impactometer::simulate::{self, Scenario, StopRule, ValveSpec};
use impactometer::study::ratio_map;

/// The default map, embedded so the binary works without the maps/ folder.
pub const EMBEDDED_MAP: &[u8] = include_bytes!("../maps/reference.json");
/// Where the default map lives in the repository.
const DEFAULT_MAP_PATH: &str = "maps/reference.json";
/// The default strategy map, embedded like the response map.
pub const EMBEDDED_STRATEGY_MAP: &[u8] = include_bytes!("../maps/strategies/reference.json");
/// Where the default strategy map lives in the repository.
const DEFAULT_STRATEGY_MAP_PATH: &str = "maps/strategies/reference.json";

#[derive(Parser)]
#[command(
    name = "impactometer",
    version,
    about = "On-line impact identification for an instrumented pneumatic absorber"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Clone, Copy, ValueEnum)]
enum Format {
    Json,
    Csv,
}

#[derive(Clone, Copy, ValueEnum)]
enum MethodArg {
    Auto,
    ResponseMap,
    PeakToPeak,
}

#[derive(Clone, Copy, ValueEnum)]
enum FeatureSetArg {
    Peaks,
    MaxIntegral,
    Waveform,
}

#[derive(Clone, Copy, PartialEq, Eq, ValueEnum)]
enum StudyName {
    /// Fig. 13: error vs. noise on force, acceleration, both.
    Noise,
    /// Fig. 14: error vs. sampling rate.
    SamplingRate,
    /// Fig. 15: error and time vs. map density (brute force and continuous).
    MapDensity,
    /// Fig. 16: error vs. the force window t_end.
    Window,
    /// Fig. 12: error vs. mass, pressure and velocity.
    ImpactParameters,
    /// The README's accuracy table (held-out impacts, every method and feature set).
    Accuracy,
    /// All of the above.
    All,
}

#[derive(Subcommand)]
enum StrategyMapCommand {
    /// Optimise the strategies over the reference grid and write the strategy map.
    Build {
        /// Where to write it.
        #[arg(long, short, default_value = DEFAULT_STRATEGY_MAP_PATH)]
        output: PathBuf,
    },
    /// Heat map of the peak-force reduction of the recommended strategy over mass x velocity.
    Reduction {
        /// Initial gauge pressure (Pa).
        #[arg(long, default_value_t = 100_000.0)]
        pressure_pa: f64,
        /// Output prefix: PREFIX.csv and PREFIX.svg.
        #[arg(long, default_value = "strategy-reduction")]
        output: PathBuf,
    },
}

#[derive(Subcommand)]
enum MapCommand {
    /// Build a response map by simulation (default: the reference map) or from labelled traces.
    Build {
        /// Where to write the map.
        #[arg(long, short, default_value = DEFAULT_MAP_PATH)]
        output: PathBuf,
        /// Map id.
        #[arg(long, default_value = "reference")]
        id: String,
        /// Rig file (JSON, partial).
        #[arg(long)]
        rig: Option<PathBuf>,
        /// Build from labelled measured traces instead: a JSON array of
        /// {"name", "mass_kg", "velocity_m_s" | "drop_height_m", "trace": {...}}.
        #[arg(long)]
        from_traces: Option<PathBuf>,
        /// Pressure axis MIN,MAX,N (Pa), evenly spaced (default: the reference nodes).
        #[arg(long, value_parser = parse_axis)]
        pressure_pa: Option<(f64, f64, usize)>,
        /// Mass axis MIN,MAX,N (kg).
        #[arg(long, value_parser = parse_axis)]
        mass_kg: Option<(f64, f64, usize)>,
        /// Drop-height axis MIN,MAX,N (m), converted to evenly spaced velocities.
        #[arg(long, value_parser = parse_axis)]
        drop_height_m: Option<(f64, f64, usize)>,
    },
    /// Load a map file, check it and print its header.
    Check {
        /// The map file.
        file: PathBuf,
    },
}

#[derive(Clone, Copy, ValueEnum)]
enum LogFormat {
    Human,
    Json,
}

#[derive(Subcommand)]
enum Command {
    /// Run the HTTP service on the maps folder (or the embedded map).
    Serve {
        /// Listen address.
        #[arg(long, env = "IMPACTOMETER_ADDR", default_value = "127.0.0.1:8080")]
        addr: String,
        /// Folder of map files (*.json); when absent, the map embedded in the binary.
        #[arg(long, env = "IMPACTOMETER_MAPS", default_value = "maps")]
        maps: PathBuf,
        /// Largest request body (bytes).
        #[arg(long, env = "IMPACTOMETER_BODY_LIMIT_BYTES", default_value_t = 32 * 1024 * 1024)]
        body_limit_bytes: usize,
        /// Time limit of one request (s).
        #[arg(long, env = "IMPACTOMETER_REQUEST_TIMEOUT_S", default_value_t = 30.0)]
        request_timeout_s: f64,
        /// Concurrent simulations, strategy optimisations and map builds (default: cores - 1,
        /// at least 1).
        #[arg(long, env = "IMPACTOMETER_COMPUTE_SLOTS")]
        compute_slots: Option<usize>,
        /// Concurrent identifications, a budget of their own (default: 2 per core).
        #[arg(long, env = "IMPACTOMETER_IDENTIFY_SLOTS")]
        identify_slots: Option<usize>,
        /// Open connections accepted at once.
        #[arg(long, env = "IMPACTOMETER_MAX_CONNECTIONS", default_value_t = 1024)]
        max_connections: usize,
        /// Time a connection has to send a request head (also the keep-alive idle time) (s).
        #[arg(long, env = "IMPACTOMETER_HEADER_TIMEOUT_S", default_value_t = 10.0)]
        header_timeout_s: f64,
        /// Concurrent WebSocket streams.
        #[arg(long, env = "IMPACTOMETER_MAX_STREAMS", default_value_t = 128)]
        max_streams: usize,
        /// Highest sampling rate of a stream (Hz).
        #[arg(
            long,
            env = "IMPACTOMETER_MAX_STREAM_RATE_HZ",
            default_value_t = 200_000.0
        )]
        max_stream_rate_hz: f64,
        /// On SIGTERM, computations in flight may finish within this time, then they are
        /// cancelled (s).
        #[arg(long, env = "IMPACTOMETER_SHUTDOWN_GRACE_S", default_value_t = 10.0)]
        shutdown_grace_s: f64,
        /// Request-body bytes held in memory at once, over all requests.
        #[arg(long, env = "IMPACTOMETER_BODY_BUDGET_BYTES", default_value_t = 256 * 1024 * 1024)]
        body_budget_bytes: usize,
        /// Requests in flight before new ones are shed with 503.
        #[arg(long, env = "IMPACTOMETER_MAX_IN_FLIGHT", default_value_t = 1024)]
        max_in_flight: usize,
        /// API key required by POST /v1/maps (header X-Api-Key or Authorization: Bearer).
        #[arg(long, env = "IMPACTOMETER_API_KEY")]
        api_key: Option<String>,
        /// Log format.
        #[arg(long, env = "IMPACTOMETER_LOG_FORMAT", value_enum, default_value_t = LogFormat::Human)]
        log_format: LogFormat,
    },
    /// Probe a running server's /healthz (exit 0 when healthy): the container's HEALTHCHECK.
    Healthcheck {
        /// The server's listen address; 0.0.0.0 is probed on 127.0.0.1.
        #[arg(long, env = "IMPACTOMETER_ADDR", default_value = "127.0.0.1:8080")]
        addr: String,
    },
    /// Recommend a valve strategy for one impact by direct optimisation and write the three
    /// force histories (Fig. 17b) as CSV and SVG.
    Strategy {
        /// Striking mass (kg).
        #[arg(long)]
        mass_kg: f64,
        /// Impact velocity (m/s); or --drop-height-m.
        #[arg(long, conflicts_with = "drop_height_m")]
        velocity_m_s: Option<f64>,
        /// Drop height (m).
        #[arg(long)]
        drop_height_m: Option<f64>,
        /// Initial gauge pressure (Pa).
        #[arg(long, default_value_t = 100_000.0)]
        pressure_pa: f64,
        /// Decision instant (s after contact).
        #[arg(long, default_value_t = 0.0193)]
        decision_time_s: f64,
        /// Valve lag time constant (s).
        #[arg(long, default_value_t = 0.003)]
        valve_lag_s: f64,
        /// Output prefix: PREFIX.csv and PREFIX.svg.
        #[arg(long, default_value = "strategy")]
        output: PathBuf,
    },
    /// Build the strategy map or draw its reduction map.
    StrategyMap {
        #[command(subcommand)]
        command: StrategyMapCommand,
    },
    /// Stream a recorded trace to a server's /v1/stream as a DAQ would (JSON, CSV or UFF file),
    /// and print what came back and when.
    Replay {
        /// The trace file.
        trace: PathBuf,
        /// The stream endpoint.
        #[arg(long, default_value = "ws://127.0.0.1:8080/v1/stream")]
        url: String,
        /// Samples per block.
        #[arg(long, default_value_t = 250)]
        block_samples: usize,
        /// Send at the trace's real sampling rate (default: as fast as possible).
        #[arg(long)]
        realtime: bool,
        /// Send binary frames of little-endian f32 (default: JSON arrays).
        #[arg(long)]
        binary: bool,
        /// Initial gauge pressure (Pa); overrides the file's.
        #[arg(long)]
        pressure_pa: Option<f64>,
        /// Sampling rate (Hz), for a CSV without a time_s column.
        #[arg(long)]
        sample_rate_hz: Option<f64>,
    },
    /// Write the OpenAPI document (what openapi/openapi.json holds).
    Openapi {
        /// Write here instead of standard output.
        #[arg(long, short)]
        output: Option<PathBuf>,
    },
    /// Simulate one impact on the rig and print the channels and the scenario analysis.
    Simulate {
        /// Striking mass M1 (kg).
        #[arg(long)]
        mass_kg: f64,
        /// Impact velocity V0 (m/s); give this or --drop-height-m.
        #[arg(long, conflicts_with = "drop_height_m")]
        velocity_m_s: Option<f64>,
        /// Free-fall drop height (m); V0 = sqrt(2 g h).
        #[arg(long)]
        drop_height_m: Option<f64>,
        /// Initial gauge pressure of the lower chamber (Pa); overrides the rig file.
        #[arg(long)]
        pressure_pa: Option<f64>,
        /// Rig file (JSON, partial: missing fields take the reference rig's defaults).
        #[arg(long)]
        rig: Option<PathBuf>,
        /// Simulated time after first contact (s).
        #[arg(long, default_value_t = 0.15)]
        duration_s: f64,
        /// Output sampling rate (Hz).
        #[arg(long, default_value_t = 50_000.0)]
        sample_rate_hz: f64,
        /// Constant valve opening in [0, 1] (default: closed).
        #[arg(long)]
        valve_opening: Option<f64>,
        /// Time the valve opens (s), with --valve-opening.
        #[arg(long, default_value_t = 0.0)]
        valve_from_s: f64,
        /// Gaussian noise on force and accelerations, as a fraction of each channel's RMS.
        #[arg(long, default_value_t = 0.0)]
        noise: f64,
        /// Noise seed.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Pre-trigger baseline before first contact (s).
        #[arg(long, default_value_t = 0.0)]
        pretrigger_s: f64,
        /// Output format: JSON (channels + summary) or CSV (channels).
        #[arg(long, value_enum, default_value_t = Format::Json)]
        format: Format,
        /// Write here instead of standard output.
        #[arg(long, short)]
        output: Option<PathBuf>,
        /// Also draw the contact force and piston acceleration to this SVG file.
        #[arg(long)]
        plot: Option<PathBuf>,
    },
    /// Build or check response maps.
    Map {
        #[command(subcommand)]
        command: MapCommand,
    },
    /// Identify the impact in a trace file and print the result: JSON (sample_rate_hz, force_n,
    /// optional piston_acceleration_m_s2, optional initial_gauge_pressure_pa), CSV (.csv: a
    /// header row of channel names, a time_s column or --sample-rate-hz) or UFF dataset 58/58b
    /// (.uff, .unv).
    Identify {
        /// The trace file.
        trace: PathBuf,
        /// Sampling rate (Hz), for a CSV without a time_s column.
        #[arg(long)]
        sample_rate_hz: Option<f64>,
        /// Initial gauge pressure (Pa); overrides the file's.
        #[arg(long)]
        pressure_pa: Option<f64>,
        /// Map file (default: maps/reference.json, or the embedded map when absent).
        #[arg(long)]
        map: Option<PathBuf>,
        /// Method.
        #[arg(long, value_enum, default_value_t = MethodArg::Auto)]
        method: MethodArg,
        /// Features of the response map's objective.
        #[arg(long, value_enum, default_value_t = FeatureSetArg::Waveform)]
        feature_set: FeatureSetArg,
    },
    /// Sensitivity studies of the identification (the seed's Figs. 12-16): CSV + SVG each.
    Study {
        /// Which study.
        #[arg(value_enum, default_value_t = StudyName::All)]
        name: StudyName,
        /// Output folder.
        #[arg(long, default_value = "docs/figures/studies")]
        output_dir: PathBuf,
        /// Impacts per point (the paper used 125).
        #[arg(long, default_value_t = 125)]
        impacts: usize,
        /// Map file (default: maps/reference.json, or the embedded map).
        #[arg(long)]
        map: Option<PathBuf>,
    },
    /// The ratio of stage-B to stage-A peak forces over a mass x drop-height grid (Figs. 4, 7).
    RatioMap {
        /// Initial gauge pressure (Pa).
        #[arg(long, default_value_t = 20_000.0)]
        pressure_pa: f64,
        /// Mass range and count: MIN,MAX,N (kg).
        #[arg(long, default_value = "10,190,19", value_parser = parse_range)]
        mass_kg: (f64, f64, usize),
        /// Drop-height range and count: MIN,MAX,N (m).
        #[arg(long, default_value = "0.1,1.9,19", value_parser = parse_range)]
        drop_height_m: (f64, f64, usize),
        /// Rig file (JSON, partial).
        #[arg(long)]
        rig: Option<PathBuf>,
        /// Output prefix: writes PREFIX.csv and PREFIX.svg.
        #[arg(long, default_value = "ratio-map")]
        output: PathBuf,
    },
}

fn parse_range(s: &str) -> Result<(f64, f64, usize), String> {
    let p: Vec<&str> = s.split(',').collect();
    if p.len() != 3 {
        return Err("expected MIN,MAX,N".into());
    }
    let lo: f64 = p[0].trim().parse().map_err(|e| format!("MIN: {e}"))?;
    let hi: f64 = p[1].trim().parse().map_err(|e| format!("MAX: {e}"))?;
    let n: usize = p[2].trim().parse().map_err(|e| format!("N: {e}"))?;
    if !(lo.is_finite() && hi.is_finite() && lo > 0.0 && hi >= lo && (1..=200).contains(&n)) {
        return Err("expected 0 < MIN <= MAX and 1 <= N <= 200".into());
    }
    Ok((lo, hi, n))
}

fn parse_axis(s: &str) -> Result<(f64, f64, usize), String> {
    let p: Vec<&str> = s.split(',').collect();
    if p.len() != 3 {
        return Err("expected MIN,MAX,N".into());
    }
    let lo: f64 = p[0].trim().parse().map_err(|e| format!("MIN: {e}"))?;
    let hi: f64 = p[1].trim().parse().map_err(|e| format!("MAX: {e}"))?;
    let n: usize = p[2].trim().parse().map_err(|e| format!("N: {e}"))?;
    Ok((lo, hi, n))
}

fn load_map(path: &Option<PathBuf>) -> Result<MapFile, String> {
    let (bytes, name) = match path {
        Some(p) => (
            std::fs::read(p).map_err(|e| format!("{}: {e}", p.display()))?,
            p.display().to_string(),
        ),
        None => match std::fs::read(DEFAULT_MAP_PATH) {
            Ok(b) => (b, DEFAULT_MAP_PATH.to_string()),
            Err(_) => (EMBEDDED_MAP.to_vec(), "embedded".to_string()),
        },
    };
    MapFile::from_bytes(&bytes, &name).map_err(|e| e.to_string())
}

/// Reads a trace file by its extension: .csv, .uff/.unv, else JSON.
fn read_trace_file(
    trace: &std::path::Path,
    sample_rate_hz: Option<f64>,
    pressure_pa: Option<f64>,
) -> Result<TraceInput, String> {
    let bytes = std::fs::read(trace).map_err(|e| format!("{}: {e}", trace.display()))?;
    let ext = trace
        .extension()
        .and_then(|e| e.to_str())
        .unwrap_or("")
        .to_ascii_lowercase();
    let mut input: TraceInput = match ext.as_str() {
        "csv" => impactometer::ingest::csv(&bytes, sample_rate_hz, pressure_pa),
        "uff" | "unv" => impactometer::ingest::uff(&bytes, pressure_pa),
        _ => serde_json::from_slice(&bytes)
            .map_err(|e| impactometer::InvalidField::new("file", e.to_string())),
    }
    .map_err(|e| format!("{}: {e}", trace.display()))?;
    if pressure_pa.is_some() {
        input.initial_gauge_pressure_pa = pressure_pa;
    }
    input
        .validate()
        .map_err(|e| format!("{}: {e}", trace.display()))?;
    Ok(input)
}

/// Streams `input` to `url` in blocks, printing each server message with the time since the
/// first sample was sent and, for an identification, how long after the completing sample.
async fn replay(
    input: TraceInput,
    url: String,
    block: usize,
    realtime: bool,
    binary: bool,
) -> Result<(), String> {
    use futures_util::{SinkExt, StreamExt};
    use tokio_tungstenite::tungstenite::Message;
    let (ws, _) = tokio_tungstenite::connect_async(url.as_str())
        .await
        .map_err(|e| format!("{url}: {e}"))?;
    let (mut tx, mut rx) = ws.split();
    let fs = input.sample_rate_hz;
    let accel = input.piston_acceleration_m_s2.clone();
    let mut channels = vec!["contact_force_n"];
    if accel.is_some() {
        channels.push("piston_acceleration_m_s2");
    }
    let start = serde_json::json!({"sample_rate_hz": fs, "channels": channels, "initial_gauge_pressure_pa": input.initial_gauge_pressure_pa});
    tx.send(Message::Text(start.to_string().into()))
        .await
        .map_err(|e| e.to_string())?;
    match rx.next().await {
        Some(Ok(Message::Text(t))) => println!("{t}"),
        other => return Err(format!("no ready message: {other:?}")),
    }
    let t0 = std::time::Instant::now();
    let reader = tokio::spawn(async move {
        let mut n = 0usize;
        while let Some(Ok(m)) = rx.next().await {
            match m {
                Message::Text(t) => {
                    let v: serde_json::Value = serde_json::from_str(t.as_str()).unwrap_or_default();
                    let at = t0.elapsed().as_secs_f64();
                    let lag = v["sample_index"].as_f64().map(|i| at - (i + 1.0) / fs);
                    println!(
                        "{:9.3} ms  {}{}",
                        at * 1e3,
                        t,
                        lag.filter(|_| realtime)
                            .map(|l| format!("  (+{:.3} ms after its sample)", l * 1e3))
                            .unwrap_or_default()
                    );
                    n += 1;
                }
                Message::Close(c) => {
                    println!("closed: {c:?}");
                    break;
                }
                _ => {}
            }
        }
        n
    });
    let n = input.force_n.len();
    let mut k = 0usize;
    while k < n {
        let end = (k + block).min(n);
        if realtime {
            let due = std::time::Duration::from_secs_f64(end as f64 / fs);
            if let Some(wait) = due.checked_sub(t0.elapsed()) {
                tokio::time::sleep(wait).await;
            }
        }
        let msg = if binary {
            let mut b = Vec::with_capacity((end - k) * 8);
            for i in k..end {
                b.extend_from_slice(&(input.force_n[i] as f32).to_le_bytes());
                if let Some(a) = &accel {
                    b.extend_from_slice(&(a[i] as f32).to_le_bytes());
                }
            }
            Message::Binary(b.into())
        } else {
            let mut v = Vec::with_capacity((end - k) * 2);
            for i in k..end {
                v.push(input.force_n[i]);
                if let Some(a) = &accel {
                    v.push(a[i]);
                }
            }
            Message::Text(serde_json::to_string(&v).map_err(|e| e.to_string())?.into())
        };
        tx.send(msg).await.map_err(|e| e.to_string())?;
        k = end;
    }
    tokio::time::sleep(std::time::Duration::from_millis(200)).await;
    let _ = tx.send(Message::Close(None)).await;
    let got = reader.await.map_err(|e| e.to_string())?;
    eprintln!(
        "sent {n} samples in {:.1} ms, received {got} messages",
        t0.elapsed().as_secs_f64() * 1e3
    );
    Ok(())
}

/// PREFIX.ext, keeping any dots in the prefix (`0.5m` is not an extension).
fn suffixed(prefix: &std::path::Path, ext: &str) -> PathBuf {
    PathBuf::from(format!("{}.{ext}", prefix.display()))
}

fn load_strategy_map() -> Result<impactometer::strategy::map::StrategyMap, String> {
    use impactometer::strategy::map::StrategyMap;
    match std::fs::read(DEFAULT_STRATEGY_MAP_PATH) {
        Ok(b) => StrategyMap::from_bytes(&b, DEFAULT_STRATEGY_MAP_PATH),
        Err(_) => StrategyMap::from_bytes(EMBEDDED_STRATEGY_MAP, "embedded"),
    }
    .map_err(|e| e.to_string())
}

fn progress_bar(n: usize, what: &str) -> Result<indicatif::ProgressBar, String> {
    Ok(indicatif::ProgressBar::new(n as u64).with_style(
        indicatif::ProgressStyle::with_template(&format!(
            "{{bar:40}} {{pos}}/{{len}} {what}, {{elapsed}} (eta {{eta}})"
        ))
        .map_err(|e| e.to_string())?,
    ))
}

fn read_rig(path: &Option<PathBuf>) -> Result<Rig, String> {
    match path {
        None => Ok(Rig::default()),
        Some(p) => {
            let text = std::fs::read_to_string(p).map_err(|e| format!("{}: {e}", p.display()))?;
            serde_json::from_str(&text).map_err(|e| format!("{}: {e}", p.display()))
        }
    }
}

fn write_out(output: &Option<PathBuf>, text: &str) -> Result<(), String> {
    match output {
        Some(p) => std::fs::write(p, text).map_err(|e| format!("{}: {e}", p.display())),
        None => {
            use std::io::Write;
            let mut out = std::io::stdout().lock();
            out.write_all(text.as_bytes()).map_err(|e| e.to_string())
        }
    }
}

/// Loads every *.json map of `dir` (sorted by name), or the embedded map when `dir` does not
/// exist. Any bad file stops startup with its name and the problem.
fn load_maps_dir(dir: &std::path::Path) -> Result<Vec<MapFile>, String> {
    if !dir.exists() {
        tracing::warn!(folder = %dir.display(), "maps folder absent: serving the embedded reference map");
        return Ok(vec![
            MapFile::from_bytes(EMBEDDED_MAP, "embedded").map_err(|e| e.to_string())?
        ]);
    }
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(|e| format!("{}: {e}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "json"))
        .collect();
    files.sort();
    let mut maps: Vec<MapFile> = Vec::new();
    for f in files {
        let bytes = std::fs::read(&f).map_err(|e| format!("{}: {e}", f.display()))?;
        let m = MapFile::from_bytes(&bytes, &f.display().to_string()).map_err(|e| e.to_string())?;
        if maps.iter().any(|o| o.id == m.id) {
            return Err(format!(
                "map {}: id {:?} is used by another file",
                f.display(),
                m.id
            ));
        }
        let r = &m.map;
        tracing::info!(
            file = %f.display(), id = %m.id, checksum = %m.checksum,
            pressure_pa = %format!("{}..{}", r.pressure.min(), r.pressure.max()),
            mass_kg = %format!("{}..{}", r.mass.min(), r.mass.max()),
            velocity_m_s = %format!("{:.3}..{:.3}", r.velocity.min(), r.velocity.max()),
            "map loaded"
        );
        maps.push(m);
    }
    if maps.is_empty() {
        tracing::warn!(folder = %dir.display(), "no map in the folder: serving the embedded reference map");
        maps.push(MapFile::from_bytes(EMBEDDED_MAP, "embedded").map_err(|e| e.to_string())?);
    }
    Ok(maps)
}

fn run(cli: Cli) -> Result<(), String> {
    match cli.command {
        Command::Serve {
            addr,
            maps,
            body_limit_bytes,
            request_timeout_s,
            compute_slots,
            identify_slots,
            max_connections,
            header_timeout_s,
            max_streams,
            max_stream_rate_hz,
            shutdown_grace_s,
            body_budget_bytes,
            max_in_flight,
            api_key,
            log_format,
        } => {
            let filter = tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| "info".into());
            match log_format {
                LogFormat::Human => tracing_subscriber::fmt().with_env_filter(filter).init(),
                LogFormat::Json => tracing_subscriber::fmt()
                    .json()
                    .with_env_filter(filter)
                    .init(),
            }
            if !(request_timeout_s.is_finite()
                && request_timeout_s > 0.0
                && request_timeout_s <= 3600.0)
            {
                return Err("--request-timeout-s: accepted (0, 3600]".into());
            }
            if body_limit_bytes < 1024 {
                return Err("--body-limit-bytes: accepted at least 1024".into());
            }
            if !(header_timeout_s.is_finite()
                && header_timeout_s > 0.0
                && header_timeout_s <= 3600.0)
            {
                return Err("--header-timeout-s: accepted (0, 3600]".into());
            }
            let (lo, hi) = impactometer::identify::TRACE_RATE_RANGE_HZ;
            if !(max_stream_rate_hz.is_finite() && (lo..=hi).contains(&max_stream_rate_hz)) {
                return Err(format!("--max-stream-rate-hz: accepted [{lo}, {hi}]"));
            }
            if !(shutdown_grace_s.is_finite() && (0.0..=3600.0).contains(&shutdown_grace_s)) {
                return Err("--shutdown-grace-s: accepted [0, 3600]".into());
            }
            if body_budget_bytes < body_limit_bytes {
                return Err("--body-budget-bytes: accepted at least --body-limit-bytes".into());
            }
            let loaded = load_maps_dir(&maps)?;
            let mut config = impactometer::api::Config {
                body_limit_bytes,
                body_budget_bytes,
                request_timeout: std::time::Duration::from_secs_f64(request_timeout_s),
                header_read_timeout: std::time::Duration::from_secs_f64(header_timeout_s),
                shutdown_grace: std::time::Duration::from_secs_f64(shutdown_grace_s),
                max_in_flight,
                max_connections: max_connections.max(1),
                max_streams: max_streams.max(1),
                api_key: api_key.filter(|k| !k.is_empty()),
                ..Default::default()
            };
            config.limits.max_stream_sample_rate_hz = max_stream_rate_hz;
            if let Some(n) = compute_slots {
                config.compute_slots = n.max(1);
                config.limits.build_threads = n.max(1);
            }
            if let Some(n) = identify_slots {
                config.identify_slots = n.max(1);
            }
            let strategy = {
                use impactometer::strategy::map::StrategyMap;
                let path = maps.join("strategies").join("reference.json");
                let m = match std::fs::read(&path) {
                    Ok(b) => StrategyMap::from_bytes(&b, &path.display().to_string()),
                    Err(_) => {
                        StrategyMap::from_bytes(EMBEDDED_STRATEGY_MAP, "embedded strategy map")
                    }
                }
                .map_err(|e| e.to_string())?;
                tracing::info!(id = %m.id, checksum = %m.checksum, "strategy map loaded");
                m
            };
            let state = impactometer::api::AppState::with_strategy(loaded, Some(strategy), config);
            let rt = tokio::runtime::Builder::new_multi_thread()
                .enable_all()
                .build()
                .map_err(|e| e.to_string())?;
            rt.block_on(async move {
                let listener = tokio::net::TcpListener::bind(&addr).await.map_err(|e| format!("--addr {addr}: {e}"))?;
                let local = listener.local_addr().map_err(|e| e.to_string())?;
                tracing::info!(addr = %local, maps = state.service.map_count(), "impactometer listening");
                let config = state.config.clone();
                let app = impactometer::api::app(state.clone());
                let shutdown = async move {
                    impactometer::api::shutdown_signal().await;
                    // Cancel computations in flight and close open streams with 1001.
                    state.begin_shutdown();
                };
                impactometer::api::run_with(listener, app, shutdown, &config)
                    .await
                    .map_err(|e| e.to_string())?;
                tracing::info!("stopped");
                Ok::<(), String>(())
            })
        }
        Command::Healthcheck { addr } => {
            use std::io::{Read, Write};
            let addr = addr
                .replace("0.0.0.0", "127.0.0.1")
                .replace("[::]", "[::1]");
            let sock: std::net::SocketAddr = std::net::ToSocketAddrs::to_socket_addrs(&addr)
                .map_err(|e| format!("--addr {addr}: {e}"))?
                .next()
                .ok_or_else(|| format!("--addr {addr}: no address"))?;
            let timeout = std::time::Duration::from_secs(2);
            let mut s = std::net::TcpStream::connect_timeout(&sock, timeout)
                .map_err(|e| format!("{sock}: {e}"))?;
            s.set_read_timeout(Some(timeout))
                .map_err(|e| e.to_string())?;
            s.write_all(b"GET /healthz HTTP/1.1\r\nHost: localhost\r\nConnection: close\r\n\r\n")
                .map_err(|e| e.to_string())?;
            let mut head = [0u8; 12];
            s.read_exact(&mut head).map_err(|e| e.to_string())?;
            if &head[9..12] == b"200" {
                Ok(())
            } else {
                Err(format!(
                    "{sock}: /healthz answered {}",
                    String::from_utf8_lossy(&head)
                ))
            }
        }
        Command::Strategy {
            mass_kg,
            velocity_m_s,
            drop_height_m,
            pressure_pa,
            decision_time_s,
            valve_lag_s,
            output,
        } => {
            use impactometer::strategy::{self, StrategyOptions};
            let (m, v) = Impact {
                mass_kg,
                velocity_m_s,
                drop_height_m,
            }
            .resolve()
            .map_err(|e| e.to_string())?;
            let rig = Rig {
                initial_gauge_pressure_pa: pressure_pa,
                ..Rig::default()
            };
            rig.validate().map_err(|e| format!("rig.{e}"))?;
            let opts = StrategyOptions {
                decision_time_s,
                valve_lag_s,
                ..StrategyOptions::default()
            };
            opts.validate(&rig).map_err(|e| e.to_string())?;
            let rec = strategy::optimize(&rig, m, v, &opts).map_err(|e| e.to_string())?;
            let [c, k, r] =
                strategy::histories(&rig, m, v, &rec, &opts).map_err(|e| e.to_string())?;
            let mut csv = String::from("time_s,closed_contact_force_n,constant_opening_contact_force_n,real_time_contact_force_n\n");
            let n = c.len().max(k.len()).max(r.len());
            let at = |t: &impactometer::Trace, i: usize| {
                t.contact_force_n
                    .get(i)
                    .map(|x| x.to_string())
                    .unwrap_or_default()
            };
            for i in 0..n {
                csv.push_str(&format!(
                    "{},{},{},{}\n",
                    i as f64 / c.sample_rate_hz,
                    at(&c, i),
                    at(&k, i),
                    at(&r, i)
                ));
            }
            let pts = |t: &impactometer::Trace| {
                t.time_s
                    .iter()
                    .zip(&t.contact_force_n)
                    .map(|(a, b)| (a * 1e3, *b))
                    .collect()
            };
            let svg = impactometer::study::plot::line_plot(
                &format!(
                    "Fig. 17b: {m} kg at {v:.2} m/s, {:.0} kPa, valve acts at {:.1} ms",
                    pressure_pa / 1e3,
                    decision_time_s * 1e3
                ),
                "time after first contact (ms)",
                "contact force (N)",
                &[
                    impactometer::study::plot::Series {
                        name: format!("closed (peak {:.0} N)", rec.closed.peak_force_n),
                        points: pts(&c),
                    },
                    impactometer::study::plot::Series {
                        name: format!(
                            "constant opening {:.2} (peak {:.0} N)",
                            rec.best_constant_opening, rec.constant_opening.peak_force_n
                        ),
                        points: pts(&k),
                    },
                    impactometer::study::plot::Series {
                        name: format!(
                            "real-time control (peak {:.0} N)",
                            rec.real_time.peak_force_n
                        ),
                        points: pts(&r),
                    },
                ],
            )?;
            let (csvp, svgp) = (suffixed(&output, "csv"), suffixed(&output, "svg"));
            std::fs::write(&csvp, csv).map_err(|e| format!("{}: {e}", csvp.display()))?;
            std::fs::write(&svgp, svg).map_err(|e| format!("{}: {e}", svgp.display()))?;
            let mut s = serde_json::to_string_pretty(&rec).map_err(|e| e.to_string())?;
            s.push('\n');
            write_out(&None, &s)
        }
        Command::StrategyMap {
            command: StrategyMapCommand::Build { output },
        } => {
            use impactometer::strategy::{
                map::{StrategyGrid, StrategyMap},
                StrategyOptions,
            };
            let grid = StrategyGrid::reference();
            let n = grid.pressure_nodes_pa.len() * grid.mass_kg.count * grid.velocity_m_s.count;
            let bar = progress_bar(n, "impacts optimised")?;
            let t0 = std::time::Instant::now();
            let m = StrategyMap::build(
                "reference",
                &Rig::default(),
                &StrategyOptions::default(),
                &grid,
                || bar.inc(1),
            )?;
            bar.finish();
            if let Some(dir) = output.parent() {
                std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
            }
            std::fs::write(&output, m.to_bytes())
                .map_err(|e| format!("{}: {e}", output.display()))?;
            eprintln!(
                "wrote {} ({}) in {:.1} s",
                output.display(),
                m.checksum,
                t0.elapsed().as_secs_f64()
            );
            Ok(())
        }
        Command::StrategyMap {
            command:
                StrategyMapCommand::Reduction {
                    pressure_pa,
                    output,
                },
        } => {
            let sm = load_strategy_map()?;
            let [_, (m0, m1), (v0, v1)] = sm.ranges();
            let (nm, nv) = (37usize, 37usize);
            let ms: Vec<f64> = (0..nm)
                .map(|i| m0 + (m1 - m0) * i as f64 / (nm - 1) as f64)
                .collect();
            let vs: Vec<f64> = (0..nv)
                .map(|i| v0 + (v1 - v0) * i as f64 / (nv - 1) as f64)
                .collect();
            let mut csv = String::from("mass_kg,velocity_m_s,strategy,peak_force_reduction\n");
            let mut values = vec![vec![0.0; nv]; nm];
            for (i, &m) in ms.iter().enumerate() {
                for (j, &v) in vs.iter().enumerate() {
                    let r = sm.recommend(pressure_pa, m, v);
                    let red = match r.strategy.as_str() {
                        "real_time" => r.real_time.reduction,
                        "constant_opening" => r.constant_opening.reduction,
                        _ => 0.0,
                    };
                    values[i][j] = 100.0 * red;
                    csv.push_str(&format!("{m},{v},{},{red}\n", r.strategy));
                }
            }
            let svg = impactometer::study::plot::heat_map(
                &format!(
                    "Peak-force reduction (%) of the recommended valve strategy, {:.0} kPa",
                    pressure_pa / 1e3
                ),
                "mass (kg)",
                "impact velocity (m/s)",
                &ms,
                &vs,
                &values,
                &[10.0, 20.0, 30.0],
                "reduction %",
            )?;
            let (csvp, svgp) = (suffixed(&output, "csv"), suffixed(&output, "svg"));
            std::fs::write(&csvp, csv).map_err(|e| format!("{}: {e}", csvp.display()))?;
            std::fs::write(&svgp, svg).map_err(|e| format!("{}: {e}", svgp.display()))?;
            eprintln!("wrote {} and {}", csvp.display(), svgp.display());
            Ok(())
        }
        Command::Replay {
            trace,
            url,
            block_samples,
            realtime,
            binary,
            pressure_pa,
            sample_rate_hz,
        } => {
            let input = read_trace_file(&trace, sample_rate_hz, pressure_pa)?;
            if block_samples == 0 {
                return Err("--block-samples: at least 1".into());
            }
            let rt = tokio::runtime::Builder::new_multi_thread()
                .enable_all()
                .build()
                .map_err(|e| e.to_string())?;
            rt.block_on(replay(input, url, block_samples, realtime, binary))
        }
        Command::Openapi { output } => write_out(&output, &impactometer::api::openapi_json()),
        Command::Simulate {
            mass_kg,
            velocity_m_s,
            drop_height_m,
            pressure_pa,
            rig,
            duration_s,
            sample_rate_hz,
            valve_opening,
            valve_from_s,
            noise,
            seed,
            pretrigger_s,
            format,
            output,
            plot,
        } => {
            let mut rig = read_rig(&rig)?;
            if let Some(p) = pressure_pa {
                rig.initial_gauge_pressure_pa = p;
            }
            let scenario = Scenario {
                impact: Impact {
                    mass_kg,
                    velocity_m_s,
                    drop_height_m,
                },
                rig,
                duration_s,
                sample_rate_hz,
                valve: match valve_opening {
                    Some(o) => ValveSpec::Constant {
                        opening: o,
                        from_s: valve_from_s,
                    },
                    None => ValveSpec::Closed,
                },
                noise: (noise > 0.0).then_some(Noise {
                    force_rms_fraction: noise,
                    acceleration_rms_fraction: noise,
                    seed,
                }),
                pretrigger_s,
                stop: StopRule::Duration,
                tolerances: Default::default(),
            };
            let sim = simulate::simulate(&scenario).map_err(|e| e.to_string())?;
            if let Some(p) = &plot {
                let svg = impactometer::study::plot::trace_plot(
                    &sim.trace,
                    &format!(
                        "{mass_kg} kg at {:.3} m/s, {:.0} kPa",
                        scenario.impact.resolve().map(|x| x.1).unwrap_or(f64::NAN),
                        scenario.rig.initial_gauge_pressure_pa / 1e3
                    ),
                )?;
                std::fs::write(p, svg).map_err(|e| format!("{}: {e}", p.display()))?;
            }
            let text = match format {
                Format::Csv => sim.trace.to_csv(),
                Format::Json => {
                    let summary = analysis::analyze_trace(&sim.trace, scenario.rig.stroke_m);
                    let mut v = serde_json::to_value(&sim.trace).map_err(|e| e.to_string())?;
                    v["summary"] = serde_json::to_value(&summary).map_err(|e| e.to_string())?;
                    v["scenario"] = serde_json::to_value(&scenario).map_err(|e| e.to_string())?;
                    v["solver"] = serde_json::to_value(sim.stats).map_err(|e| e.to_string())?;
                    let mut s = serde_json::to_string(&v).map_err(|e| e.to_string())?;
                    s.push('\n');
                    s
                }
            };
            write_out(&output, &text)
        }
        Command::Map {
            command: MapCommand::Check { file },
        } => {
            let m = load_map(&Some(file))?;
            let r = &m.map;
            println!(
                "{}: {} | pressure {}..{} Pa ({}), mass {}..{} kg ({}), velocity {:.4}..{:.4} m/s ({}), {} features | {}",
                m.id, m.description, r.pressure.min(), r.pressure.max(), r.pressure.len(), r.mass.min(), r.mass.max(), r.mass.len(),
                r.velocity.min(), r.velocity.max(), r.velocity.len(), r.features, m.checksum
            );
            Ok(())
        }
        Command::Map {
            command:
                MapCommand::Build {
                    output,
                    id,
                    rig,
                    from_traces,
                    pressure_pa,
                    mass_kg,
                    drop_height_m,
                },
        } => {
            let rig = read_rig(&rig)?;
            let cfg = identify::features::FeatureConfig::default();
            let t0 = std::time::Instant::now();
            let map = match from_traces {
                Some(p) => {
                    let text =
                        std::fs::read_to_string(&p).map_err(|e| format!("{}: {e}", p.display()))?;
                    let set: Vec<maps::LabelledTrace> =
                        serde_json::from_str(&text).map_err(|e| format!("{}: {e}", p.display()))?;
                    maps::build_from_measurements(
                        &id,
                        &format!(
                            "built from {} labelled traces in {}",
                            set.len(),
                            p.display()
                        ),
                        &rig,
                        &cfg,
                        &set,
                    )
                    .map_err(|e| e.to_string())?
                }
                None => {
                    let mut spec = SimulationSpec::reference(&rig);
                    if let Some((a, b, n)) = pressure_pa {
                        spec.pressure_nodes_pa = maps::Range {
                            min: a,
                            max: b,
                            count: n,
                        }
                        .nodes();
                    }
                    if let Some((a, b, n)) = mass_kg {
                        spec.mass_kg = maps::Range {
                            min: a,
                            max: b,
                            count: n,
                        };
                    }
                    if let Some((a, b, n)) = drop_height_m {
                        if !(a > 0.0 && b >= a) {
                            return Err("--drop-height-m: need 0 < MIN <= MAX".into());
                        }
                        spec.velocity_m_s = maps::Range {
                            min: impactometer::rig::velocity_from_drop_height(a),
                            max: impactometer::rig::velocity_from_drop_height(b),
                            count: n,
                        };
                    }
                    let bar = progress_bar(spec.scenarios(), "scenarios")?;
                    let description = format!(
                        "simulated response map: {}-{} kPa, {}-{} kg, {:.3}-{:.3} m/s",
                        spec.pressure_nodes_pa[0] / 1e3,
                        spec.pressure_nodes_pa[spec.pressure_nodes_pa.len() - 1] / 1e3,
                        spec.mass_kg.min,
                        spec.mass_kg.max,
                        spec.velocity_m_s.min,
                        spec.velocity_m_s.max
                    );
                    let m =
                        maps::build_from_simulation(&id, &description, &rig, &cfg, &spec, || {
                            bar.inc(1)
                        })
                        .map_err(|e| e.to_string())?;
                    bar.finish();
                    m
                }
            };
            std::fs::write(&output, map.to_bytes())
                .map_err(|e| format!("{}: {e}", output.display()))?;
            eprintln!(
                "wrote {} ({}) in {:.2} s",
                output.display(),
                map.checksum,
                t0.elapsed().as_secs_f64()
            );
            Ok(())
        }
        Command::Identify {
            trace,
            sample_rate_hz,
            pressure_pa,
            map,
            method,
            feature_set,
        } => {
            let map = load_map(&map)?;
            let input = read_trace_file(&trace, sample_rate_hz, pressure_pa)?;
            let opts = identify::Options {
                method: match method {
                    MethodArg::Auto => Method::Auto,
                    MethodArg::ResponseMap => Method::ResponseMap,
                    MethodArg::PeakToPeak => Method::PeakToPeak,
                },
                feature_set: match feature_set {
                    FeatureSetArg::Peaks => FeatureSet::Peaks,
                    FeatureSetArg::MaxIntegral => FeatureSet::MaxIntegral,
                    FeatureSetArg::Waveform => FeatureSet::Waveform,
                },
            };
            let service = impactometer::service::Service::new(
                vec![map],
                Some(load_strategy_map()?),
                impactometer::service::Limits::local(),
            );
            let r = service
                .identify(
                    &input,
                    &impactometer::service::IdentifyOptions {
                        map_id: None,
                        options: opts,
                    },
                )
                .map_err(|e| e.to_string())?;
            let mut s = serde_json::to_string_pretty(&r).map_err(|e| e.to_string())?;
            s.push('\n');
            write_out(&None, &s)
        }
        Command::Study {
            name,
            output_dir,
            impacts,
            map,
        } => {
            use impactometer::study::sensitivity as st;
            if !(1..=5000).contains(&impacts) {
                return Err("--impacts: accepted 1 to 5000".into());
            }
            let map = load_map(&map)?;
            std::fs::create_dir_all(&output_dir)
                .map_err(|e| format!("{}: {e}", output_dir.display()))?;
            let start = std::time::Instant::now();
            let clock = move || start.elapsed().as_secs_f64();
            let paper = st::paper_impacts(impacts, 125);
            let want = |n: StudyName| name == StudyName::All || name == n;
            let mut tables = Vec::new();
            if want(StudyName::Noise) {
                tables.push(st::noise(
                    &map,
                    &paper,
                    &[0.0, 0.005, 0.01, 0.02, 0.03, 0.05, 0.075, 0.1],
                ));
            }
            if want(StudyName::SamplingRate) {
                tables.push(st::sampling_rate(
                    &map,
                    &paper,
                    &[10e3, 20e3, 30e3, 40e3, 50e3, 75e3, 100e3],
                ));
            }
            if want(StudyName::MapDensity) {
                let (a, b) = st::map_density(
                    &map,
                    &[10, 25, 50, 100, 250, 500, 1000, 2000, 3000],
                    impacts.min(50),
                    &clock,
                )?;
                tables.push(a);
                tables.push(b);
            }
            if want(StudyName::Window) {
                tables.push(st::window(
                    &map,
                    &[
                        0.005, 0.0075, 0.01, 0.0125, 0.015, 0.0175, 0.0195, 0.025, 0.03, 0.04,
                    ],
                    impacts.min(50),
                )?);
            }
            if want(StudyName::Accuracy) {
                tables.push(st::accuracy(&map, impacts.max(200)));
            }
            if want(StudyName::ImpactParameters) {
                let many = impactometer::study::identification::default_impacts(impacts * 2, 12);
                tables.extend(st::impact_parameters(&map, &many, 5));
            }
            for t in &tables {
                let (csv, svg) = (
                    output_dir.join(format!("{}.csv", t.name)),
                    output_dir.join(format!("{}.svg", t.name)),
                );
                std::fs::write(&csv, t.to_csv()).map_err(|e| format!("{}: {e}", csv.display()))?;
                std::fs::write(&svg, t.to_svg()?).map_err(|e| format!("{}: {e}", svg.display()))?;
                println!("== {} -> {}", t.title, svg.display());
                for line in &t.distributions {
                    println!("   {line}");
                }
            }
            eprintln!("studies done in {:.1} s", clock());
            Ok(())
        }
        Command::RatioMap {
            pressure_pa,
            mass_kg,
            drop_height_m,
            rig,
            output,
        } => {
            let mut rig = read_rig(&rig)?;
            rig.initial_gauge_pressure_pa = pressure_pa;
            rig.validate().map_err(|e| format!("rig.{e}"))?;
            let grid = ratio_map::Grid::linspace(mass_kg, drop_height_m);
            let bar = indicatif::ProgressBar::new(grid.len() as u64).with_style(
                indicatif::ProgressStyle::with_template(
                    "{bar:40} {pos}/{len} scenarios, {elapsed} (eta {eta})",
                )
                .map_err(|e| e.to_string())?,
            );
            let map = ratio_map::compute(&rig, &grid, || bar.inc(1)).map_err(|e| e.to_string())?;
            bar.finish();
            let csv = suffixed(&output, "csv");
            let svg = suffixed(&output, "svg");
            std::fs::write(&csv, map.to_csv()).map_err(|e| format!("{}: {e}", csv.display()))?;
            std::fs::write(&svg, map.to_svg(pressure_pa)?)
                .map_err(|e| format!("{}: {e}", svg.display()))?;
            eprintln!("wrote {} and {}", csv.display(), svg.display());
            Ok(())
        }
    }
}

fn main() -> ExitCode {
    match run(Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}
