//! The `impactometer` command line: a thin adapter that parses flags, reads and writes
//! files, and calls the library (its door, [`impactometer::service`], for identification). One
//! file per command group; flags shared by several commands are one flattened struct
//! ([`ImpactArgs`]).

mod calibrate_cmd;
mod identify_cmd;
#[cfg(feature = "record")]
mod impacts_cmd;
#[cfg(feature = "server")]
mod inbox_args;
#[cfg(feature = "server")]
mod live_args;
mod maps_cmd;
mod serve_cmd;
mod simulate_cmd;
mod strategy_cmd;
mod study_cmd;

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Args, Parser, Subcommand, ValueEnum};
use impactometer::identify::{self, features::FeatureSet, Method, TraceInput};
use impactometer::maps::{self, MapFile, SimulationSpec};
use impactometer::rig::{Impact, Rig};
use impactometer::signal::{analysis, Noise};
use impactometer::simulate::{self, Scenario, StopRule, ValveSpec};
use impactometer::study::ratio_map;

/// The default map, embedded so the binary works without the maps/ folder.
pub const EMBEDDED_MAP: &[u8] = include_bytes!("../../maps/reference.json");
/// Where the default map lives in the repository.
pub const DEFAULT_MAP_PATH: &str = "maps/reference.json";
/// The default strategy map, embedded like the response map.
pub const EMBEDDED_STRATEGY_MAP: &[u8] = include_bytes!("../../maps/strategies/reference.json");
/// Where the default strategy map lives in the repository.
pub const DEFAULT_STRATEGY_MAP_PATH: &str = "maps/strategies/reference.json";

#[derive(Parser)]
#[command(
    name = "impactometer",
    version,
    about = "On-line impact identification for an instrumented pneumatic absorber"
)]
pub struct Cli {
    #[command(subcommand)]
    command: Command,
}

/// Every command; each group's flags and code live in its own file.
#[derive(Subcommand)]
pub enum Command {
    /// Run the HTTP service on the maps folder (or the embedded map).
    #[cfg(feature = "server")]
    Serve(serve_cmd::ServeArgs),
    /// Probe a running server's /healthz (exit 0 when healthy): the container's HEALTHCHECK.
    Healthcheck(serve_cmd::HealthcheckArgs),
    /// Recommend a valve strategy for one impact by direct optimisation and write the three
    /// force histories (Fig. 17b) as CSV and SVG.
    Strategy(strategy_cmd::StrategyArgs),
    /// Build the strategy map or draw its reduction map.
    StrategyMap {
        #[command(subcommand)]
        command: strategy_cmd::StrategyMapCommand,
    },
    /// Stream a recorded trace to a server's /v1/stream as a DAQ would (JSON, CSV or UFF file),
    /// and print what came back and when.
    #[cfg(feature = "server")]
    Replay(serve_cmd::ReplayArgs),
    /// Write the OpenAPI document (what openapi/openapi.json holds).
    #[cfg(feature = "server")]
    Openapi(serve_cmd::OpenapiArgs),
    /// Write the AsyncAPI document of the stream (what asyncapi/asyncapi.json holds).
    #[cfg(feature = "server")]
    Asyncapi(serve_cmd::AsyncapiArgs),
    /// Simulate one impact on the rig and print the channels and the scenario analysis.
    Simulate(simulate_cmd::SimulateArgs),
    /// Build or check response maps.
    Map {
        #[command(subcommand)]
        command: maps_cmd::MapCommand,
    },
    /// Identify the impact in a trace file and print the result (what `/v1/identify` answers,
    /// valve recommendation included): JSON, CSV (.csv) or UFF dataset 58/58b (.uff, .unv).
    Identify(identify_cmd::IdentifyArgs),
    /// The impact record: list and export (CSV), show one, identify stored impacts again
    /// with another map beside what was decided then, delete, prune.
    #[cfg(feature = "record")]
    Impacts {
        #[command(subcommand)]
        command: impacts_cmd::ImpactsCommand,
    },
    /// Fit the rig's parameters to a lab's labelled drops (model updating), write the fitted
    /// rig and the report, plot measured against simulated force, and optionally build the
    /// fitted rig's response map and strategy map (--build-maps ID).
    Calibrate(calibrate_cmd::CalibrateArgs),
    /// Sensitivity studies of the identification (the seed's Figs. 12-16): CSV + SVG each.
    Study(study_cmd::StudyArgs),
    /// The ratio of stage-B to stage-A peak forces over a mass x drop-height grid (Figs. 4, 7).
    RatioMap(simulate_cmd::RatioMapArgs),
}

/// The impact, as several commands take it.
#[derive(Args, Debug, Clone, Copy)]
pub struct ImpactArgs {
    /// Striking mass M1 (kg).
    #[arg(long)]
    pub mass_kg: f64,
    /// Impact velocity V0 (m/s); give this or --drop-height-m.
    #[arg(long, conflicts_with = "drop_height_m")]
    pub velocity_m_s: Option<f64>,
    /// Free-fall drop height (m); V0 = sqrt(2 g h).
    #[arg(long)]
    pub drop_height_m: Option<f64>,
}

impl ImpactArgs {
    /// The impact, as the rig doc names it.
    pub fn impact(&self) -> Impact {
        Impact {
            mass_kg: self.mass_kg,
            velocity_m_s: self.velocity_m_s,
            drop_height_m: self.drop_height_m,
        }
    }
}

/// Which share of a grid a build computes, as `map build` and `strategy-map build` take it.
#[derive(Args, Debug, Clone, Copy)]
pub struct ShardArgs {
    /// Build one share of the grid, K/N (K from 0), and write it as a part file for the
    /// matching `merge`; or give --shard-count (and --shard-index).
    #[arg(long, value_parser = parse_shard, conflicts_with_all = ["shard_count", "shard_index"])]
    pub shard: Option<(usize, usize)>,
    /// Number of shards (with --shard-index, or the index a Kubernetes Indexed Job sets).
    #[arg(long, env = "IMPACTOMETER_SHARD_COUNT")]
    pub shard_count: Option<usize>,
    /// This shard's index, from 0 (default: JOB_COMPLETION_INDEX, set by an Indexed Job).
    #[arg(long, env = "JOB_COMPLETION_INDEX")]
    pub shard_index: Option<usize>,
}

impl ShardArgs {
    /// The shard (K, N), if one was asked for.
    pub fn resolve(&self) -> Result<Option<(usize, usize)>, String> {
        resolve_shard(self.shard, self.shard_count, self.shard_index)
    }
}

/// Runs one command.
pub fn run(cli: Cli) -> Result<(), String> {
    match cli.command {
        #[cfg(feature = "server")]
        Command::Serve(a) => serve_cmd::serve(a),
        Command::Healthcheck(a) => serve_cmd::healthcheck(a),
        Command::Strategy(a) => strategy_cmd::strategy_command(a),
        Command::StrategyMap { command } => strategy_cmd::run(command),
        #[cfg(feature = "server")]
        Command::Replay(a) => serve_cmd::replay_command(a),
        #[cfg(feature = "server")]
        Command::Openapi(a) => serve_cmd::openapi(a),
        #[cfg(feature = "server")]
        Command::Asyncapi(a) => serve_cmd::asyncapi(a),
        Command::Simulate(a) => simulate_cmd::simulate_command(a),
        Command::Map { command } => maps_cmd::run(command),
        Command::Identify(a) => identify_cmd::run(a),
        #[cfg(feature = "record")]
        Command::Impacts { command } => impacts_cmd::run(command),
        Command::Calibrate(a) => calibrate_cmd::run(a),
        Command::Study(a) => study_cmd::run(a),
        Command::RatioMap(a) => simulate_cmd::ratio_map_command(a),
    }
}

/// Parses the command line, runs it, prints an error and exits non-zero on failure.
pub fn main() -> ExitCode {
    match run(Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}

#[derive(Clone, Copy, ValueEnum)]
pub enum Format {
    Json,
    Csv,
}

#[derive(Clone, Copy, ValueEnum)]
pub enum MethodArg {
    Auto,
    ResponseMap,
    PeakToPeak,
}

#[derive(Clone, Copy, ValueEnum)]
pub enum FeatureSetArg {
    Peaks,
    MaxIntegral,
    Waveform,
}

pub fn parse_range(s: &str) -> Result<(f64, f64, usize), String> {
    let (lo, hi, n) = parse_axis(s)?;
    if !(lo.is_finite() && hi.is_finite() && lo > 0.0 && hi >= lo && (1..=200).contains(&n)) {
        return Err("expected 0 < MIN <= MAX and 1 <= N <= 200".into());
    }
    Ok((lo, hi, n))
}

pub fn parse_axis(s: &str) -> Result<(f64, f64, usize), String> {
    let p: Vec<&str> = s.split(',').collect();
    if p.len() != 3 {
        return Err("expected MIN,MAX,N".into());
    }
    let lo: f64 = p[0].trim().parse().map_err(|e| format!("MIN: {e}"))?;
    let hi: f64 = p[1].trim().parse().map_err(|e| format!("MAX: {e}"))?;
    let n: usize = p[2].trim().parse().map_err(|e| format!("N: {e}"))?;
    Ok((lo, hi, n))
}

pub fn load_map(path: &Option<PathBuf>) -> Result<MapFile, String> {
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

/// Every map of a maps folder (`*.json` directly in it, not dot files or `.part.json`), by
/// file name; a file that does not load stops the command, naming it. None there: the
/// embedded reference map.
pub fn load_maps_dir(dir: &std::path::Path) -> Result<Vec<MapFile>, String> {
    let rd = std::fs::read_dir(dir).map_err(|e| format!("--maps {}: {e}", dir.display()))?;
    let mut files: Vec<PathBuf> = rd
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            let name = p
                .file_name()
                .map(|n| n.to_string_lossy().to_string())
                .unwrap_or_default();
            p.is_file()
                && !name.starts_with('.')
                && name.ends_with(".json")
                && !name.ends_with(".part.json")
        })
        .collect();
    files.sort();
    let mut maps: Vec<MapFile> = Vec::new();
    for f in files {
        let bytes = std::fs::read(&f).map_err(|e| format!("{}: {e}", f.display()))?;
        let m = MapFile::from_bytes(&bytes, &f.display().to_string()).map_err(|e| e.to_string())?;
        if maps.iter().any(|o| o.id == m.id) {
            return Err(format!(
                "{}: map id {:?} is used by another file",
                f.display(),
                m.id
            ));
        }
        maps.push(m);
    }
    if maps.is_empty() {
        maps.push(MapFile::from_bytes(EMBEDDED_MAP, "embedded").map_err(|e| e.to_string())?);
    }
    Ok(maps)
}

/// How to read a lab's file: units for records and channels that state none, CSV columns,
/// channels of a multi-channel file (TDMS, MAT, MDF4, ISO-MME).
#[derive(Args, Debug, Clone, Default)]
pub struct UnitArgs {
    /// CSV columns by number or name with units, e.g. `force=2:kN,accel=3:g,time=1:ms`.
    #[arg(long)]
    pub columns: Option<String>,
    /// The group of a TDMS file (or MAT struct) holding the channels.
    #[arg(long)]
    pub group: Option<String>,
    /// The force channel's name (or ISO-MME channel code).
    #[arg(long)]
    pub force_channel: Option<String>,
    /// The piston acceleration channel's name; "" for none.
    #[arg(long)]
    pub acceleration_channel: Option<String>,
    /// Unit of UFF force records without a unit label: N or kN (default N, with a warning).
    #[arg(long)]
    pub force_units: Option<String>,
    /// Unit of UFF acceleration records without a unit label: m/s^2 or g (default m/s^2, with
    /// a warning).
    #[arg(long)]
    pub acceleration_units: Option<String>,
}

#[cfg_attr(not(feature = "server"), allow(dead_code))]
pub fn read_trace_file(
    trace: &std::path::Path,
    sample_rate_hz: Option<f64>,
    pressure_pa: Option<f64>,
) -> Result<TraceInput, String> {
    read_trace_file_with(trace, sample_rate_hz, pressure_pa, &UnitArgs::default()).map(|(t, _)| t)
}

/// [`read_trace_file`], with units for unlabelled UFF records; also returns what reading the
/// file gave to know.
pub fn read_trace_file_with(
    trace: &std::path::Path,
    sample_rate_hz: Option<f64>,
    pressure_pa: Option<f64>,
    units: &UnitArgs,
) -> Result<(TraceInput, Vec<String>), String> {
    use impactometer::ingest::{self, Format};
    let mut warnings = Vec::new();
    let opts = read_options(sample_rate_hz, pressure_pa, units)
        .map_err(|e| format!("--{}: {}", e.field.replace('_', "-"), e.message))?;
    let ext = trace
        .extension()
        .and_then(|e| e.to_str())
        .unwrap_or("")
        .to_ascii_lowercase();
    // ISO-MME: a test folder (or its .mme file) with its channel files.
    if trace.is_dir() || ext == "mme" {
        let files = mme_files(trace)?;
        let (mut input, md) = ingest::mme::mme_read(&files, &opts.channels)
            .map_err(|e| format!("{}: {e}", trace.display()))?;
        if pressure_pa.is_some() {
            input.initial_gauge_pressure_pa = pressure_pa;
        }
        input
            .validate()
            .map_err(|e| format!("{}: {e}", trace.display()))?;
        return Ok((input, md.warnings));
    }
    let file = LabFile::open(trace).map_err(|e| format!("{}: {e}", trace.display()))?;
    let bytes: &[u8] = &file;
    let format = match ext.as_str() {
        "json" => None,
        e => Format::from_name(e).or_else(|| Format::sniff(bytes)),
    };
    let mut input: TraceInput = match format {
        Some(f) => ingest::read(f, bytes, &opts).map(|(t, md)| {
            warnings = md.warnings;
            t
        }),
        None => serde_json::from_slice(bytes)
            .map_err(|e| impactometer::InvalidField::new("file", e.to_string())),
    }
    .map_err(|e| format!("{}: {e}", trace.display()))?;
    if pressure_pa.is_some() {
        input.initial_gauge_pressure_pa = pressure_pa;
    }
    input
        .validate()
        .map_err(|e| format!("{}: {e}", trace.display()))?;
    Ok((input, warnings))
}

/// A lab file's bytes: read whole when small, memory-mapped from [`LabFile::MAP_FROM`] bytes
/// on, so that a reader touches only the bytes it reads (a TDMS file's segment headers and
/// its chosen channels) and the process never holds a copy of a large file.
pub enum LabFile {
    /// Read into memory.
    Read(Vec<u8>),
    /// Mapped read-only.
    Mapped(memmap2::Mmap),
}

impl LabFile {
    /// Files from this size on are mapped.
    pub const MAP_FROM: u64 = 16 << 20;

    /// Opens `path`.
    pub fn open(path: &std::path::Path) -> std::io::Result<LabFile> {
        let file = std::fs::File::open(path)?;
        if file.metadata()?.len() < Self::MAP_FROM {
            let mut v = Vec::new();
            std::io::Read::read_to_end(&mut &file, &mut v)?;
            return Ok(LabFile::Read(v));
        }
        // SAFETY: the map is read-only and lives no longer than this value; the readers take
        // it as a `&[u8]`. A file truncated by another process while it is read ends the
        // process with SIGBUS, as it would a DAQ tool reading it: the lab's files are not
        // written while they are identified.
        let map = unsafe { memmap2::Mmap::map(&file)? };
        Ok(LabFile::Mapped(map))
    }
}

impl std::ops::Deref for LabFile {
    type Target = [u8];
    fn deref(&self) -> &[u8] {
        match self {
            LabFile::Read(v) => v,
            LabFile::Mapped(m) => m,
        }
    }
}

/// The reading options of the flags (the same fields HTTP takes in its query).
pub fn read_options(
    sample_rate_hz: Option<f64>,
    pressure_pa: Option<f64>,
    units: &UnitArgs,
) -> Result<impactometer::ingest::ReadOptions, impactometer::InvalidField> {
    impactometer::ingest::ReadParams {
        sample_rate_hz,
        initial_gauge_pressure_pa: pressure_pa,
        force_units: units.force_units.clone(),
        acceleration_units: units.acceleration_units.clone(),
        columns: units.columns.clone(),
        group: units.group.clone(),
        force_channel: units.force_channel.clone(),
        acceleration_channel: units.acceleration_channel.clone(),
    }
    .options()
}

/// The files of an ISO-MME test (its folder, or the folder of its `.mme` file), by their
/// paths relative to it; at most 4,096 files and 2 GB.
fn mme_files(at: &std::path::Path) -> Result<Vec<impactometer::ingest::mme::NamedFile>, String> {
    let root = if at.is_dir() {
        at.to_path_buf()
    } else {
        at.parent().map(|p| p.to_path_buf()).unwrap_or_default()
    };
    let mut out = Vec::new();
    let mut total = 0u64;
    let mut stack = vec![root.clone()];
    while let Some(d) = stack.pop() {
        let rd = std::fs::read_dir(&d).map_err(|e| format!("{}: {e}", d.display()))?;
        for e in rd.flatten() {
            let p = e.path();
            if p.is_dir() {
                stack.push(p);
                continue;
            }
            let len = e.metadata().map(|m| m.len()).unwrap_or(0);
            total += len;
            if out.len() >= 4096 || total > 2_000_000_000 {
                return Err(format!(
                    "{}: more than 4096 files or 2 GB: not an ISO-MME test folder",
                    root.display()
                ));
            }
            let rel = p
                .strip_prefix(&root)
                .unwrap_or(&p)
                .to_string_lossy()
                .replace('\\', "/");
            out.push((
                rel,
                std::fs::read(&p).map_err(|e| format!("{}: {e}", p.display()))?,
            ));
        }
    }
    Ok(out)
}

pub fn suffixed(prefix: &std::path::Path, ext: &str) -> PathBuf {
    PathBuf::from(format!("{}.{ext}", prefix.display()))
}

/// The strategy maps of a maps folder (`DIR/strategies/*.json`, sorted by name), with the
/// embedded reference one when none of them was made for the reference rig.
pub fn load_strategy_maps(
    maps_dir: &std::path::Path,
) -> Result<Vec<impactometer::strategy::map::StrategyMap>, String> {
    use impactometer::strategy::map::StrategyMap;
    let dir = maps_dir.join("strategies");
    let mut files: Vec<PathBuf> = match std::fs::read_dir(&dir) {
        Ok(rd) => rd
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| {
                p.extension().is_some_and(|e| e == "json")
                    && !p.to_string_lossy().ends_with(".part.json")
            })
            .collect(),
        Err(_) => Vec::new(),
    };
    files.sort();
    let mut out = Vec::new();
    for f in files {
        let bytes = std::fs::read(&f).map_err(|e| format!("{}: {e}", f.display()))?;
        out.push(
            StrategyMap::from_bytes(&bytes, &f.display().to_string()).map_err(|e| e.to_string())?,
        );
    }
    let reference = Rig::default();
    if !out
        .iter()
        .any(|m| impactometer::service::same_rig_but_charge(&m.rig, &reference))
    {
        out.push(
            StrategyMap::from_bytes(EMBEDDED_STRATEGY_MAP, "embedded strategy map")
                .map_err(|e| e.to_string())?,
        );
    }
    Ok(out)
}

pub fn load_strategy_map() -> Result<impactometer::strategy::map::StrategyMap, String> {
    use impactometer::strategy::map::StrategyMap;
    match std::fs::read(DEFAULT_STRATEGY_MAP_PATH) {
        Ok(b) => StrategyMap::from_bytes(&b, DEFAULT_STRATEGY_MAP_PATH),
        Err(_) => StrategyMap::from_bytes(EMBEDDED_STRATEGY_MAP, "embedded"),
    }
    .map_err(|e| e.to_string())
}

pub fn progress_bar(n: usize, what: &str) -> Result<indicatif::ProgressBar, String> {
    Ok(indicatif::ProgressBar::new(n as u64).with_style(
        indicatif::ProgressStyle::with_template(&format!(
            "{{bar:40}} {{pos}}/{{len}} {what}, {{elapsed}} (eta {{eta}})"
        ))
        .map_err(|e| e.to_string())?,
    ))
}

pub fn read_rig(path: &Option<PathBuf>) -> Result<Rig, String> {
    match path {
        None => Ok(Rig::default()),
        Some(p) => {
            let text = std::fs::read_to_string(p).map_err(|e| format!("{}: {e}", p.display()))?;
            serde_json::from_str(&text).map_err(|e| format!("{}: {e}", p.display()))
        }
    }
}

/// A measurement chain file (JSON, the identification's `chain` object), validated.
pub fn read_chain(path: &Option<PathBuf>) -> Result<Option<identify::chain::Chain>, String> {
    let Some(p) = path else {
        return Ok(None);
    };
    let text = std::fs::read_to_string(p).map_err(|e| format!("{}: {e}", p.display()))?;
    let c: identify::chain::Chain =
        serde_json::from_str(&text).map_err(|e| format!("{}: chain: {e}", p.display()))?;
    c.validate().map_err(|e| format!("{}: {e}", p.display()))?;
    Ok(Some(c))
}

pub fn write_out(output: &Option<PathBuf>, text: &str) -> Result<(), String> {
    match output {
        Some(p) => std::fs::write(p, text).map_err(|e| format!("{}: {e}", p.display())),
        None => {
            use std::io::Write;
            let mut out = std::io::stdout().lock();
            out.write_all(text.as_bytes()).map_err(|e| e.to_string())
        }
    }
}

pub use impactometer::store::write_atomically;

/// `K/N` with K < N.
pub fn parse_shard(s: &str) -> Result<(usize, usize), String> {
    let (k, n) = s
        .split_once('/')
        .ok_or_else(|| format!("{s:?}: expected K/N, e.g. 2/7"))?;
    let (k, n): (usize, usize) = (
        k.trim()
            .parse()
            .map_err(|_| format!("{s:?}: K is not a number"))?,
        n.trim()
            .parse()
            .map_err(|_| format!("{s:?}: N is not a number"))?,
    );
    if n == 0 || k >= n {
        return Err(format!("{s:?}: accepted 0 <= K < N"));
    }
    Ok((k, n))
}

/// The shard of a build: `--shard K/N`, or `--shard-count N` with `--shard-index K` (by default
/// the `JOB_COMPLETION_INDEX` a Kubernetes Indexed Job sets).
pub fn resolve_shard(
    shard: Option<(usize, usize)>,
    count: Option<usize>,
    index: Option<usize>,
) -> Result<Option<(usize, usize)>, String> {
    match (shard, count) {
        (Some(s), _) => Ok(Some(s)),
        (None, Some(n)) => {
            let k = index.ok_or("--shard-count needs --shard-index (or JOB_COMPLETION_INDEX)")?;
            if n == 0 || k >= n {
                return Err(format!("shard {k}/{n}: accepted 0 <= index < count"));
            }
            Ok(Some((k, n)))
        }
        (None, None) => Ok(None),
    }
}

/// Part files given as files or folders (every `*.part.json` in a folder, sorted).
/// What `map merge` and `strategy-map merge` take.
#[derive(Args)]
pub struct MergeArgs {
    /// Part files, or folders whose *.part.json files are all taken.
    #[arg(required = true)]
    pub parts: Vec<PathBuf>,
    /// Where to write the merged file (atomically: a temporary file, then a rename).
    #[arg(long, short)]
    pub output: PathBuf,
}

impl MergeArgs {
    /// Every part file named, parsed by `parse`.
    pub fn read<T, E: std::fmt::Display>(
        &self,
        parse: impl Fn(&[u8], &str) -> Result<T, E>,
    ) -> Result<Vec<T>, String> {
        part_files(&self.parts)?
            .iter()
            .map(|f| {
                let bytes = std::fs::read(f).map_err(|e| format!("{}: {e}", f.display()))?;
                parse(&bytes, &f.display().to_string()).map_err(|e| e.to_string())
            })
            .collect()
    }
}

pub fn part_files(parts: &[PathBuf]) -> Result<Vec<PathBuf>, String> {
    let mut files = Vec::new();
    for p in parts {
        if p.is_dir() {
            let mut inside: Vec<PathBuf> = std::fs::read_dir(p)
                .map_err(|e| format!("{}: {e}", p.display()))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|f| f.to_string_lossy().ends_with(".part.json"))
                .collect();
            inside.sort();
            files.extend(inside);
        } else {
            files.push(p.clone());
        }
    }
    Ok(files)
}
