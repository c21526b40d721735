//! `identify`: a trace file through the library door, as `/v1/identify` would answer.

use super::*;
use impactometer::service::IdentifyParams;

/// Identify the impact in a trace file and print the result: JSON (sample_rate_hz, force_n,
/// optional piston_acceleration_m_s2, optional initial_gauge_pressure_pa), CSV (.csv: a
/// header row of channel names, a time_s column or --sample-rate-hz) or UFF dataset 58/58b
/// (.uff, .unv).
#[derive(Args)]
pub struct IdentifyArgs {
    /// The trace file.
    pub trace: PathBuf,
    /// Sampling rate (Hz), for a CSV without a time_s column.
    #[arg(long)]
    pub sample_rate_hz: Option<f64>,
    /// Initial gauge pressure (Pa); overrides the file's.
    #[arg(long)]
    pub pressure_pa: Option<f64>,
    /// Map file (default: maps/reference.json, or the embedded map when absent).
    #[arg(long, conflicts_with = "maps")]
    pub map: Option<PathBuf>,
    /// A maps folder, as `serve --maps` takes it: every map in it is loaded (and its
    /// strategies/), so a trace that does not fit its map is told which loaded map fits, as
    /// the server tells it.
    #[arg(long)]
    pub maps: Option<PathBuf>,
    /// With --maps: the map to identify with (default: `reference`, else the first).
    #[arg(long)]
    pub map_id: Option<String>,
    /// Method.
    #[arg(long, value_enum, default_value_t = MethodArg::Auto)]
    pub method: MethodArg,
    /// Features of the response map's objective.
    #[arg(long, value_enum, default_value_t = FeatureSetArg::Waveform)]
    pub feature_set: FeatureSetArg,
    /// Units of unlabelled UFF records.
    #[command(flatten)]
    pub units: UnitArgs,
    /// When to decide: window (default, at the end of the feature window) or anytime (as
    /// early as the stopping rule allows; the answer carries the decision and the estimates).
    #[arg(long, value_enum)]
    pub decide: Option<DecideArg>,
    /// Anytime: decide once the mass's 2-sigma relative uncertainty is at most this (0.04).
    #[arg(long)]
    pub mass_tolerance: Option<f64>,
    /// Anytime: ... and the velocity's at most this (0.005).
    #[arg(long)]
    pub velocity_tolerance: Option<f64>,
    /// Anytime: decide at the first estimate at or after this time after contact (s).
    #[arg(long)]
    pub deadline_s: Option<f64>,
    /// Anytime: what makes the estimates, bins (default) or waveform.
    #[arg(long, value_enum)]
    pub estimator: Option<EstimatorArg>,
    /// The instrumented-impact analysis and what the lab knows.
    #[command(flatten)]
    pub analysis: AnalysisArgs,
    /// The file is a recording of several impacts (a test series, a stream saved to disk):
    /// each impact is found and identified in its own window, one JSON line per impact
    /// (index, onset_s, trigger_s, window_start_s, window_end_s, decided_s, identification or
    /// error). With --record each is recorded, its test id suffixed `#N` when there are
    /// several.
    #[arg(long)]
    pub recording: bool,
    /// Keep the identification in the impact record: an SQLite file or a postgres:// URL
    /// (what `serve --record` takes).
    #[cfg(feature = "record")]
    #[arg(long)]
    pub record: Option<String>,
    /// Test id kept with the record.
    #[cfg(feature = "record")]
    #[arg(long, requires = "record")]
    pub test_id: Option<String>,
    /// Labels kept with the record (comma-separated, or the flag repeated).
    #[cfg(feature = "record")]
    #[arg(long = "label", requires = "record")]
    pub labels: Vec<String>,
}

/// The analysis in the answer and what the lab knows of the impact.
#[derive(Args, Clone, Default)]
pub struct AnalysisArgs {
    /// Leave the instrumented-impact analysis (peak force, deflection, absorbed energy, ...)
    /// out of the answer.
    #[arg(long)]
    pub no_analysis: bool,
    /// CFC filter applied to the force before the analysis (SAE J211-1 / ISO 6487).
    #[arg(long, value_enum)]
    pub analysis_cfc: Option<CfcArg>,
    /// The analysis's histories (time, force, velocity, deflection, energy) in the answer.
    #[arg(long)]
    pub analysis_curves: bool,
    /// The striking mass as the lab knows it (kg): the answer conditions on it and checks it.
    #[arg(long)]
    pub known_mass_kg: Option<f64>,
    /// Its one-sigma uncertainty (kg; default 0: exact).
    #[arg(long, requires = "known_mass_kg")]
    pub known_mass_sigma_kg: Option<f64>,
    /// The contact velocity as the lab knows it (m/s, down positive; a light gate).
    #[arg(long)]
    pub known_velocity_m_s: Option<f64>,
    /// Its one-sigma uncertainty (m/s; default 0: exact).
    #[arg(long, requires = "known_velocity_m_s")]
    pub known_velocity_sigma_m_s: Option<f64>,
    /// The site's mains frequency, 50 or 60 (Hz): the measurement chain's `mains_hz` (hum at
    /// it and its harmonics estimated from the baseline and removed, the baseline's noise
    /// spectrum weighting the fit).
    #[arg(long)]
    pub mains_hz: Option<f64>,
    /// The measurement chain (JSON file, the body's `chain` object: sensitivities and their
    /// tolerances, sensor resonance, front-end and anti-alias filters, converter, software
    /// filter, mains frequency; see docs/identification.md). With `--mains-hz` both must agree.
    #[arg(long)]
    pub chain: Option<PathBuf>,
}

#[derive(Clone, Copy, ValueEnum)]
pub enum CfcArg {
    Cfc60,
    Cfc180,
    Cfc600,
    Cfc1000,
}

impl AnalysisArgs {
    /// These flags as the door's parameters (the rest left as `base` has them).
    pub fn apply(&self, base: IdentifyParams) -> IdentifyParams {
        use impactometer::analysis::cfc::Cfc;
        IdentifyParams {
            analysis: self.no_analysis.then_some(false),
            analysis_cfc: self.analysis_cfc.map(|c| match c {
                CfcArg::Cfc60 => Cfc::Cfc60,
                CfcArg::Cfc180 => Cfc::Cfc180,
                CfcArg::Cfc600 => Cfc::Cfc600,
                CfcArg::Cfc1000 => Cfc::Cfc1000,
            }),
            analysis_curves: self.analysis_curves.then_some(true),
            known_mass_kg: self.known_mass_kg,
            known_mass_sigma_kg: self.known_mass_sigma_kg,
            known_velocity_m_s: self.known_velocity_m_s,
            known_velocity_sigma_m_s: self.known_velocity_sigma_m_s,
            chain: self.mains_hz.map(|f| impactometer::identify::chain::Chain {
                mains_hz: Some(f),
                ..Default::default()
            }),
            ..base
        }
    }
}

#[derive(Clone, Copy, ValueEnum)]
pub enum DecideArg {
    Window,
    Anytime,
}

#[derive(Clone, Copy, ValueEnum)]
pub enum EstimatorArg {
    Bins,
    Waveform,
}

pub fn run(args: IdentifyArgs) -> Result<(), String> {
    let IdentifyArgs {
        trace,
        sample_rate_hz,
        pressure_pa,
        map,
        maps,
        map_id,
        method,
        feature_set,
        units,
        decide,
        mass_tolerance,
        velocity_tolerance,
        deadline_s,
        estimator,
        analysis,
        recording,
        #[cfg(feature = "record")]
        record,
        #[cfg(feature = "record")]
        test_id,
        #[cfg(feature = "record")]
        labels,
    } = args;
    use impactometer::identify::anytime::Decide;
    // The strategy maps beside the response map (its folder's strategies/), so a lab map
    // gets its own rig's recommendation.
    let (loaded, maps_dir) = match &maps {
        Some(dir) => (load_maps_dir(dir)?, dir.clone()),
        None => (
            vec![load_map(&map)?],
            map.as_ref()
                .and_then(|p| p.parent().map(|d| d.to_path_buf()))
                .filter(|d| !d.as_os_str().is_empty())
                .unwrap_or_else(|| PathBuf::from("maps")),
        ),
    };
    let (input, input_warnings) =
        read_trace_file_with(&trace, sample_rate_hz, pressure_pa, &units)?;
    let params = IdentifyParams {
        map_id,
        method: Some(match method {
            MethodArg::Auto => Method::Auto,
            MethodArg::ResponseMap => Method::ResponseMap,
            MethodArg::PeakToPeak => Method::PeakToPeak,
        }),
        feature_set: Some(match feature_set {
            FeatureSetArg::Peaks => FeatureSet::Peaks,
            FeatureSetArg::MaxIntegral => FeatureSet::MaxIntegral,
            FeatureSetArg::Waveform => FeatureSet::Waveform,
        }),
        decide: decide.map(|d| match d {
            DecideArg::Window => Decide::Window,
            DecideArg::Anytime => Decide::Anytime,
        }),
        mass_tolerance,
        velocity_tolerance,
        deadline_s,
        estimator: estimator.map(|e| match e {
            EstimatorArg::Bins => impactometer::identify::anytime::Estimator::Bins,
            EstimatorArg::Waveform => impactometer::identify::anytime::Estimator::Waveform,
        }),
        #[cfg(feature = "record")]
        test_id,
        #[cfg(feature = "record")]
        labels: Some(
            labels
                .iter()
                .flat_map(|l| impactometer::record::Tags::split_labels(l))
                .collect(),
        ),
        ..Default::default()
    };
    let mut params = analysis.apply(params);
    if let Some(c) = super::read_chain(&analysis.chain)? {
        let merged = match params.chain {
            Some(q) => q.merged(&c).map_err(|e| format!("--chain: {e}"))?,
            None => c,
        };
        params.chain = Some(merged);
    }
    let service = impactometer::service::Service::with_strategy_maps(
        loaded,
        load_strategy_maps(&maps_dir)?,
        impactometer::service::Limits::local(),
    );
    let resolved = service
        .resolve(
            &params,
            impactometer::service::DefaultDecide::Window,
            input_warnings,
        )
        .map_err(as_flag_error)?;
    let how = resolved.options;
    if recording {
        #[cfg(feature = "record")]
        let at = record;
        #[cfg(not(feature = "record"))]
        let at: Option<String> = None;
        return run_recording(&service, input, &how, resolved.tags, at);
    }
    let t0 = std::time::Instant::now();
    let r = service.identify(&input, &how).map_err(|e| e.to_string())?;
    #[cfg(feature = "record")]
    if let Some(at) = record {
        let micros = t0.elapsed().as_secs_f64() * 1e6;
        record_one(&service, &at, resolved.tags, &how, input, &r, micros)?;
    }
    #[cfg(not(feature = "record"))]
    let _ = t0;
    let mut s = serde_json::to_string_pretty(&r).map_err(|e| e.to_string())?;
    s.push('\n');
    write_out(&None, &s)
}

/// `identify --recording`: every impact of the recording, one JSON line each, recorded at
/// `at` when given.
fn run_recording(
    service: &impactometer::service::Service,
    input: impactometer::identify::TraceInput,
    how: &impactometer::service::IdentifyOptions,
    tags: impactometer::record::Tags,
    at: Option<String>,
) -> Result<(), String> {
    use impactometer::service::{IdentifyOutcome, ImpactError};
    let t0 = std::time::Instant::now();
    let impacts = service
        .identify_recording(&input, how)
        .map_err(|e| e.to_string())?;
    let micros = t0.elapsed().as_secs_f64() * 1e6;
    let mut s = String::new();
    let mut failed = 0;
    for imp in &impacts {
        let view = match &imp.result {
            Ok(out) => imp.view::<IdentifyOutcome, ImpactError>(Some(out), None),
            Err(e) => {
                failed += 1;
                imp.view(None, Some(ImpactError::from(e)))
            }
        };
        s.push_str(&serde_json::to_string(&view).map_err(|e| e.to_string())?);
        s.push('\n');
    }
    write_out(&None, &s)?;
    if failed > 0 {
        eprintln!("{failed} of {} impacts not identified", impacts.len());
    }
    #[cfg(feature = "record")]
    if let Some(at) = at {
        record_many(service, &at, tags, how, impacts, micros)?;
    }
    #[cfg(not(feature = "record"))]
    let _ = (at, tags, micros);
    Ok(())
}

/// Keeps every identified impact of a recording in the record at `at`, and waits until they
/// are written.
#[cfg(feature = "record")]
fn record_many(
    service: &impactometer::service::Service,
    at: &str,
    tags: impactometer::record::Tags,
    how: &impactometer::service::IdentifyOptions,
    impacts: Vec<impactometer::service::RecordingImpact>,
    micros: f64,
) -> Result<(), String> {
    use impactometer::record::{writer, Door, Source};
    let want = impacts.iter().filter(|i| i.result.is_ok()).count();
    // A queue that holds them all: a command waits for its record, it never drops.
    let settings = impactometer::record::Settings {
        queue: want.max(impactometer::record::Settings::default().queue),
        ..Default::default()
    };
    let records = std::sync::Arc::new(
        writer::Records::open(writer::Location::parse(at), settings)
            .map_err(|e| format!("--record: {e}"))?,
    );
    service.set_record_sink(Some(records.clone()));
    let source = Source {
        door: Door::Cli,
        route: "impactometer identify --recording".into(),
        request_id: None,
        client: Some(format!("impactometer {}", env!("CARGO_PKG_VERSION"))),
        stream_sample_index: None,
        tags,
    };
    service.record_recording(&source, how, impacts, micros);
    let s = records.close();
    if s.written as usize != want {
        return Err(format!(
            "--record: {} of {want} identifications recorded ({})",
            s.written,
            records.last_error().unwrap_or_else(|| "dropped".into())
        ));
    }
    eprintln!("recorded {want} impacts in {}", records.describe());
    Ok(())
}

/// A door error as the command line says it: the field named by its flag.
fn as_flag_error(e: impactometer::service::ServiceError) -> String {
    match e {
        impactometer::service::ServiceError::UnknownMap { .. } => format!("--map-id: {e}"),
        impactometer::service::ServiceError::Invalid(f) => format!(
            "--{}: {}",
            match f.field.as_str() {
                "labels" => "label".to_string(),
                f => f.replace('_', "-"),
            },
            f.message
        ),
        e => e.to_string(),
    }
}

/// Keeps one identification in the record at `at` (through the door, as every entrance
/// records), and waits until it is written.
#[cfg(feature = "record")]
fn record_one(
    service: &impactometer::service::Service,
    at: &str,
    tags: impactometer::record::Tags,
    how: &impactometer::service::IdentifyOptions,
    input: impactometer::identify::TraceInput,
    outcome: &impactometer::service::IdentifyOutcome,
    micros: f64,
) -> Result<(), String> {
    use impactometer::record::{writer, Door, Source};
    let records = std::sync::Arc::new(
        writer::Records::open(writer::Location::parse(at), Default::default())
            .map_err(|e| format!("--record: {e}"))?,
    );
    service.set_record_sink(Some(records.clone()));
    let source = Source {
        door: Door::Cli,
        route: "impactometer identify".into(),
        request_id: None,
        client: Some(format!("impactometer {}", env!("CARGO_PKG_VERSION"))),
        stream_sample_index: None,
        tags,
    };
    service.record(source, how, input, outcome, micros);
    let s = records.close();
    if s.written != 1 {
        return Err(format!(
            "--record: the identification was not recorded ({})",
            records.last_error().unwrap_or_else(|| "dropped".into())
        ));
    }
    eprintln!("recorded in {}", records.describe());
    Ok(())
}
