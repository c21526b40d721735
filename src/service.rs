//! The library's one door: what every entrance (HTTP, WebSocket, CLI, the page) calls.
//!
//! A [`Service`] holds what was loaded at startup (response maps, the strategy map) and the
//! limits in force, and offers the operations users ask for: [`Service::identify`] (the
//! identification, its fit and the valve recommendation, under one policy),
//! [`Service::simulate`], [`Service::strategy`] and [`Service::build_map`]. Every policy (when
//! to recommend a valve strategy, what to warn about, which caps apply and in which order) is
//! written here once; the entrances only parse, call and render, so the same trace gets the
//! same answer whichever door it came through.
//!
//! The door is as pure as the numerics: no HTTP, no files, no clock. Long work runs in the
//! caller's cancellation scope ([`crate::cancel`]), so an adapter that stops wanting an answer
//! frees the core.

use std::collections::BTreeMap;
use std::sync::{Arc, RwLock};

use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::calibrate::{CalibrateError, CalibrationReport, CalibrationRequest};
use crate::error::{InvalidField, SimError};
use crate::identify::anytime::AnytimeOptions;
use crate::identify::features::FeatureConfig;
use crate::identify::{self, FitVerdict, Identification, IdentifyError, Options, TraceInput};
use crate::maps::{self, Generation, LabelledTrace, MapFile, SimulationSpec};
use crate::rig::{Impact, Rig};
use crate::simulate::{self, Scenario, Simulation};
use crate::strategy::map::StrategyMap;
use crate::strategy::{self, Recommendation, StrategyOptions};

/// Caps of one service. The defaults are the HTTP server's; the CLI uses [`Limits::local`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Limits {
    /// Most samples per channel a simulation may return.
    pub max_simulation_samples: usize,
    /// Longest simulation (s).
    pub max_simulation_duration_s: f64,
    /// Most scenarios of one map build.
    pub max_map_scenarios: usize,
    /// Most maps held (built ones included).
    pub max_maps: usize,
    /// Peak memory a map build may need (bytes), computed before it starts
    /// ([`SimulationSpec::memory_budget_bytes`]).
    pub max_build_memory_bytes: u64,
    /// Worker threads of a map build (for its memory budget).
    pub build_threads: usize,
    /// Sampling rates of a map build (Hz).
    pub map_sample_rate_hz: (f64, f64),
    /// Pre-trigger of a map build (s).
    pub map_pretrigger_s: (f64, f64),
    /// Highest sampling rate of a stream (Hz).
    pub max_stream_sample_rate_hz: f64,
    /// Most labelled drops of one calibration.
    pub max_calibration_drops: usize,
    /// Most compared samples of one calibration, over all its drops (each drop's window,
    /// baseline included): the memory and time a calibration holds grow with it.
    pub max_calibration_samples: usize,
}

impl Default for Limits {
    fn default() -> Self {
        Limits {
            max_simulation_samples: 100_000,
            max_simulation_duration_s: 2.0,
            max_map_scenarios: 20_000,
            max_maps: 32,
            max_build_memory_bytes: 512 << 20,
            build_threads: 1,
            map_sample_rate_hz: (1.0e3, 2.0e5),
            map_pretrigger_s: (0.0, 0.05),
            max_stream_sample_rate_hz: 2.0e5,
            max_calibration_drops: 32,
            max_calibration_samples: 300_000,
        }
    }
}

impl Limits {
    /// The library's own limits: what a local command may do on its own machine.
    pub fn local() -> Limits {
        Limits {
            max_simulation_samples: 500_000,
            max_simulation_duration_s: 5.0,
            max_map_scenarios: 200_000,
            max_maps: usize::MAX,
            max_build_memory_bytes: u64::MAX,
            max_stream_sample_rate_hz: identify::TRACE_RATE_RANGE_HZ.1,
            max_calibration_drops: crate::calibrate::MAX_DROPS,
            max_calibration_samples: usize::MAX,
            ..Limits::default()
        }
    }
}

/// Why the door refused or failed a request.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum ServiceError {
    /// A request field is invalid; the message says what is accepted.
    #[error(transparent)]
    Invalid(#[from] InvalidField),
    /// No map of that id is loaded.
    #[error("map_id: no map {id:?} is loaded; loaded: {}", known.join(", "))]
    UnknownMap {
        /// The id asked for.
        id: String,
        /// The ids loaded.
        known: Vec<String>,
    },
    /// The identification could not be made.
    #[error(transparent)]
    Identify(#[from] IdentifyError),
    /// A simulation failed (or was cancelled).
    #[error(transparent)]
    Simulation(#[from] SimError),
    /// The resource exists already, or the service holds its maximum.
    #[error("{0}")]
    Conflict(String),
    /// A map build failed.
    #[error("{0}")]
    Build(String),
}

/// Options of one identification as an entrance receives them.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct IdentifyOptions {
    /// Map to use (default: the service's default map).
    pub map_id: Option<String>,
    /// Method and feature set.
    pub options: Options,
    /// What reading the trace's file gave to know (for example a record read in SI units
    /// because it had no unit label); they lead the identification's warnings.
    pub input_warnings: Vec<String>,
    /// Decide as early as the answer is good enough ([`identify::anytime`]); `None`: at the
    /// end of the feature window.
    pub anytime: Option<AnytimeOptions>,
}

/// The identification with its valve recommendation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct IdentifyOutcome {
    /// The identified impact (flattened: the JSON is the one `/v1/identify` answers, without
    /// the server's compute time).
    #[serde(flatten)]
    pub identification: Identification,
    /// The recommended valve strategy; `None` when no strategy map fits the map's rig (a
    /// warning of the identification says so).
    pub valve_strategy: Option<Recommendation>,
}

/// A valve strategy for one impact.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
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
#[derive(Debug, Clone, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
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
#[derive(Debug, Clone, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct StrategyResponse {
    /// The recommended strategy and the three predictions.
    pub recommendation: Recommendation,
    /// Force histories (with `simulate: true`).
    pub histories: Option<Histories>,
}

/// A loaded map: identity, ranges and provenance.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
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
#[derive(Debug, Clone, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct AxisInfo {
    /// Lowest node.
    pub min: f64,
    /// Highest node.
    pub max: f64,
    /// Number of nodes.
    pub nodes: usize,
    /// The nodes themselves, increasing (not always evenly spaced).
    pub values: Vec<f64>,
}

/// How to build a new map.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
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
#[derive(Debug, Clone, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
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

/// A calibration's answer at the door: the report, and the maps built from the fitted rig
/// when they were asked for.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct CalibrationOutcome {
    /// The fitted rig and the report.
    #[serde(flatten)]
    pub report: CalibrationReport,
    /// The maps built from the fitted rig (`build_maps`), loaded and ready for
    /// `/v1/identify?map_id=...`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub maps: Option<BuiltMaps>,
}

/// The response map and strategy map built from a fitted rig.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct BuiltMaps {
    /// The response map.
    pub map: MapInfo,
    /// The strategy map's id (the map's).
    pub strategy_map_id: String,
    /// The strategy map's checksum.
    pub strategy_map_checksum: String,
}

/// The summary of a loaded map.
pub fn map_info(m: &MapFile) -> MapInfo {
    let ax = |a: &crate::identify::response_map::Axis| AxisInfo {
        min: a.min(),
        max: a.max(),
        nodes: a.len(),
        values: a.0.clone(),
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

/// Whether `id` is a valid map id: 1 to 64 of a-z, 0-9, `-`, `_`.
pub fn valid_map_id(id: &str) -> bool {
    (1..=64).contains(&id.len())
        && id
            .bytes()
            .all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || b == b'-' || b == b'_')
}

/// Rigs equal in everything but the charge (a strategy map spans pressures).
pub fn same_rig_but_charge(a: &Rig, b: &Rig) -> bool {
    let mut a = *a;
    a.initial_gauge_pressure_pa = b.initial_gauge_pressure_pa;
    a == *b
}

/// The safe recommendation when the identification cannot be trusted: keep the valve closed
/// (the gas spring the absorber is without control).
fn safe_closed(mut rec: Recommendation) -> Recommendation {
    rec.note = format!(
        "the valve stays closed, the safe choice, because the trace does not fit the map's rig (the {} the strategy map would choose assumes an identification that cannot be trusted)",
        rec.strategy
    );
    rec.strategy = "closed".into();
    rec.opening = 0.0;
    rec.set_point_pa = None;
    rec
}

pub use crate::record::RecordSink;

/// The options of an identification as the record keeps them (and a re-identification
/// reads them back with [`IdentifyOptions::from_record`]).
pub fn options_json(opts: &IdentifyOptions) -> serde_json::Value {
    serde_json::json!({
        "map_id": opts.map_id,
        "method": opts.options.method,
        "feature_set": opts.options.feature_set,
        "decide": if opts.anytime.is_some() { "anytime" } else { "window" },
        "anytime": opts.anytime,
        "input_warnings": opts.input_warnings,
    })
}

impl IdentifyOptions {
    /// The options a record kept ([`options_json`]), with another map.
    pub fn from_record(v: &serde_json::Value, map_id: Option<String>) -> IdentifyOptions {
        let get = |k: &str| v.get(k).cloned().unwrap_or(serde_json::Value::Null);
        IdentifyOptions {
            map_id,
            options: Options {
                method: serde_json::from_value(get("method")).unwrap_or_default(),
                feature_set: serde_json::from_value(get("feature_set")).unwrap_or_default(),
            },
            input_warnings: Vec::new(),
            anytime: serde_json::from_value(get("anytime")).unwrap_or(None),
        }
    }
}

/// The loaded maps, the strategy maps and the limits: the library's door.
pub struct Service {
    maps: RwLock<BTreeMap<String, Arc<MapFile>>>,
    default_map: String,
    /// One per rig (a strategy map spans pressures): an identification's recommendation comes
    /// from the one made for its response map's rig.
    strategies: RwLock<Vec<Arc<StrategyMap>>>,
    limits: Limits,
    sink: RwLock<Option<Arc<dyn RecordSink>>>,
}

impl Service {
    /// A service over `maps` (the default is the one named `reference`, else the first) and an
    /// optional strategy map.
    pub fn new(maps: Vec<MapFile>, strategy: Option<StrategyMap>, limits: Limits) -> Service {
        Service::with_strategy_maps(maps, strategy.into_iter().collect(), limits)
    }

    /// A service over `maps` and several strategy maps (one per rig, e.g. the reference rig's
    /// and a calibrated lab rig's; for two of the same rig the first is used).
    pub fn with_strategy_maps(
        maps: Vec<MapFile>,
        strategies: Vec<StrategyMap>,
        limits: Limits,
    ) -> Service {
        let default_map = maps
            .iter()
            .find(|m| m.id == "reference")
            .or(maps.first())
            .map(|m| m.id.clone())
            .unwrap_or_default();
        Service {
            maps: RwLock::new(
                maps.into_iter()
                    .map(|m| (m.id.clone(), Arc::new(m)))
                    .collect(),
            ),
            default_map,
            strategies: RwLock::new(strategies.into_iter().map(Arc::new).collect()),
            limits,
            sink: RwLock::new(None),
        }
    }

    /// Adds a strategy map (or replaces the one with the same id).
    pub fn upsert_strategy_map(&self, sm: StrategyMap) {
        let mut v = self.strategies.write().unwrap_or_else(|e| e.into_inner());
        v.retain(|m| m.id != sm.id);
        v.push(Arc::new(sm));
    }

    /// Every loaded strategy map.
    pub fn strategy_maps(&self) -> Vec<Arc<StrategyMap>> {
        self.strategies
            .read()
            .unwrap_or_else(|e| e.into_inner())
            .clone()
    }

    /// The strategy map made for `rig` (any charge) with the default options, else any made
    /// for it, when one is loaded.
    pub fn strategy_map_for(&self, rig: &Rig) -> Option<Arc<StrategyMap>> {
        let v = self.strategies.read().unwrap_or_else(|e| e.into_inner());
        let of_rig = || v.iter().filter(|m| same_rig_but_charge(&m.rig, rig));
        of_rig()
            .find(|m| m.options == StrategyOptions::default())
            .or_else(|| of_rig().next())
            .cloned()
    }

    /// The strategy map for an identification on `rig` decided `decision_s` after contact: of
    /// the maps made for the rig with the default options but for the decision instant, the
    /// one whose valve acts earliest at or after the decision (the valve cannot act on a
    /// decision not yet made), else the latest; else any map of the rig.
    pub fn strategy_map_at(&self, rig: &Rig, decision_s: f64) -> Option<Arc<StrategyMap>> {
        let v = self.strategies.read().unwrap_or_else(|e| e.into_inner());
        let default = StrategyOptions::default();
        let t = |m: &&Arc<StrategyMap>| m.options.decision_time_s;
        let timed: Vec<&Arc<StrategyMap>> = v
            .iter()
            .filter(|m| {
                same_rig_but_charge(&m.rig, rig)
                    && StrategyOptions {
                        decision_time_s: default.decision_time_s,
                        ..m.options
                    } == default
            })
            .collect();
        timed
            .iter()
            .filter(|m| t(m) >= decision_s - 1e-4)
            .min_by(|a, b| t(a).total_cmp(&t(b)))
            .or_else(|| timed.iter().max_by(|a, b| t(a).total_cmp(&t(b))))
            .map(|m| Arc::clone(m))
            .or_else(|| v.iter().find(|m| same_rig_but_charge(&m.rig, rig)).cloned())
    }

    /// Records every identification from now on into `sink` (`None`: stops recording).
    pub fn set_record_sink(&self, sink: Option<Arc<dyn RecordSink>>) {
        *self.sink.write().unwrap_or_else(|e| e.into_inner()) = sink;
    }

    /// Whether identifications are recorded.
    pub fn recording(&self) -> bool {
        self.sink.read().map(|s| s.is_some()).unwrap_or(false)
    }

    /// Hands one identification to the record, the same for every door: the trace, where it
    /// came from, the maps used (ids and checksums), the options and the answer. Returns at
    /// once (whether the record took it; false when none is attached).
    pub fn record(
        &self,
        source: crate::record::Source,
        opts: &IdentifyOptions,
        trace: TraceInput,
        outcome: &IdentifyOutcome,
        compute_time_us: f64,
    ) -> bool {
        let Some(sink) = self.sink.read().ok().and_then(|s| s.clone()) else {
            return false;
        };
        if !sink.has_room() {
            // A full queue: not even made (the answer's path stays as without a record).
            sink.dropped();
            return false;
        }
        let id = &outcome.identification;
        let map = self.map(Some(&id.map_id)).ok();
        let strategy_map = map
            .as_ref()
            .filter(|_| outcome.valve_strategy.is_some())
            .and_then(|m| self.strategy_map_at(&m.rig, id.decision_time_s))
            .map(|sm| (sm.id.clone(), sm.checksum.clone()));
        sink.submit(crate::record::NewRecord {
            recorded_at_ms: 0,
            source,
            map_id: id.map_id.clone(),
            map_checksum: map.map(|m| m.checksum.clone()).unwrap_or_default(),
            strategy_map,
            options: options_json(opts),
            identification: outcome.identification.clone(),
            valve_strategy: outcome.valve_strategy.clone(),
            trace,
            compute_time_us,
        })
    }

    /// A recorded impact identified again, with the options it was identified with then and
    /// `map_id`'s map (default: the default map), beside what was decided then.
    pub fn reidentify(
        &self,
        d: &crate::record::Detail,
        map_id: Option<String>,
    ) -> Result<(crate::record::Comparison, IdentifyOutcome), ServiceError> {
        let Some(trace) = &d.trace else {
            return Err(ServiceError::Conflict(format!(
                "impact {} was recorded without its trace ({}): it cannot be identified again",
                d.summary.id,
                d.trace_note.as_deref().unwrap_or("not stored")
            )));
        };
        let opts = IdentifyOptions::from_record(&d.options, map_id);
        let out = self.identify(&trace.input(), &opts)?;
        let c = crate::record::Comparison::new(
            &d.summary,
            Ok((&out.identification, out.valve_strategy.as_ref())),
        );
        Ok((c, out))
    }

    /// The limits in force.
    pub fn limits(&self) -> &Limits {
        &self.limits
    }

    /// The reference rig's strategy map (what `/v1/strategy` interpolates), when one is loaded.
    pub fn strategy_map(&self) -> Option<Arc<StrategyMap>> {
        self.strategy_map_for(&Rig::default())
    }

    /// Number of loaded maps.
    pub fn map_count(&self) -> usize {
        self.maps.read().map(|m| m.len()).unwrap_or(0)
    }

    /// The map `id`, or the default one.
    pub fn map(&self, id: Option<&str>) -> Result<Arc<MapFile>, ServiceError> {
        let maps = self.maps.read().unwrap_or_else(|p| p.into_inner());
        let id = id.unwrap_or(&self.default_map);
        maps.get(id)
            .cloned()
            .ok_or_else(|| ServiceError::UnknownMap {
                id: id.to_string(),
                known: maps.keys().cloned().collect(),
            })
    }

    /// Summaries of every loaded map, by id.
    pub fn list_maps(&self) -> Vec<MapInfo> {
        let maps = self.maps.read().unwrap_or_else(|p| p.into_inner());
        maps.values().map(|m| map_info(m)).collect()
    }

    /// Identifies the impact in `input` and recommends a valve strategy: the one policy.
    pub fn identify(
        &self,
        input: &TraceInput,
        opts: &IdentifyOptions,
    ) -> Result<IdentifyOutcome, ServiceError> {
        let map = self.map(opts.map_id.as_deref())?;
        let mut out = match &opts.anytime {
            Some(any) => self.decide_with(&map, input, &opts.options, any)?,
            None => self.identify_with(&map, input, &opts.options)?,
        };
        if out
            .identification
            .fit
            .is_some_and(|f| f.verdict == FitVerdict::Mismatch)
        {
            // Which loaded map, if any, explains the trace.
            let others: Vec<Arc<MapFile>> = {
                let maps = self.maps.read().unwrap_or_else(|p| p.into_inner());
                maps.values().filter(|m| m.id != map.id).cloned().collect()
            };
            let better = others
                .iter()
                .filter_map(|m| {
                    let r = identify::identify(input, m.as_ref(), &opts.options).ok()?;
                    let f = r.fit?;
                    (f.verdict != FitVerdict::Mismatch)
                        .then(|| (m.id.clone(), f.reduced_chi_square))
                })
                .min_by(|a, b| a.1.total_cmp(&b.1));
            if let Some((id, x)) = better {
                out.identification.warnings.push(format!(
                    "map '{id}' fits this trace (reduced chi-square {x:.2}): send map_id '{id}'"
                ));
            }
        }
        if !opts.input_warnings.is_empty() {
            let w = &mut out.identification.warnings;
            let rest = std::mem::take(w);
            w.extend(opts.input_warnings.iter().cloned());
            w.extend(rest);
        }
        Ok(out)
    }

    /// Checks that the options allow an anytime decision (the response map's waveform
    /// features) and its settings.
    pub fn check_anytime(opts: &Options, any: &AnytimeOptions) -> Result<(), InvalidField> {
        if opts.method == identify::Method::PeakToPeak
            || opts.feature_set != identify::features::FeatureSet::Waveform
        {
            return Err(InvalidField::new(
                "decide",
                "anytime decides on the response map's waveform features: send method auto or response_map with feature_set waveform, or decide window",
            ));
        }
        any.validate()
    }

    /// The anytime decision with a map already looked up, and its valve recommendation.
    pub fn decide_with(
        &self,
        map: &MapFile,
        input: &TraceInput,
        opts: &Options,
        any: &AnytimeOptions,
    ) -> Result<IdentifyOutcome, IdentifyError> {
        Service::check_anytime(opts, any)?;
        let mut identification = identify::anytime::identify(input, map, any)?;
        let valve_strategy = self.recommend(&map.rig, &mut identification);
        Ok(IdentifyOutcome {
            identification,
            valve_strategy,
        })
    }

    /// [`Service::identify`] with a map already looked up (a stream looks it up once).
    pub fn identify_with(
        &self,
        map: &MapFile,
        input: &TraceInput,
        opts: &Options,
    ) -> Result<IdentifyOutcome, IdentifyError> {
        let mut identification = identify::identify(input, map, opts)?;
        let valve_strategy = self.recommend(&map.rig, &mut identification);
        Ok(IdentifyOutcome {
            identification,
            valve_strategy,
        })
    }

    /// The valve recommendation for an identification made with a map of rig `map_rig`: from
    /// the strategy map when it was made for the same rig (any charge), with a note when the
    /// features came later than the instant the strategy map assumes; otherwise none, and a
    /// warning on the identification says why.
    pub fn recommend(
        &self,
        map_rig: &Rig,
        identification: &mut Identification,
    ) -> Option<Recommendation> {
        let rec = self.recommend_from_strategy_map(map_rig, identification)?;
        match identification.fit {
            Some(f) if f.verdict == FitVerdict::Mismatch => {
                identification.warnings.push(format!(
                    "the trace does not fit the rig of map '{}' (reduced chi-square {:.0}; drops of the map's own rig stay below {:.0}): its mass and velocity are not to be trusted. The rig differs from the map's: calibrate it from a few labelled drops and build its map, or use a map of this rig",
                    identification.map_id,
                    f.reduced_chi_square,
                    identify::FIT_POOR
                ));
                Some(safe_closed(rec))
            }
            Some(f) if f.verdict == FitVerdict::Poor => {
                identification.warnings.push(format!(
                    "the trace fits the rig of map '{}' worse than its own drops do (reduced chi-square {:.1}): use the answer with care",
                    identification.map_id, f.reduced_chi_square
                ));
                Some(rec)
            }
            _ => Some(rec),
        }
    }

    /// The strategy map's recommendation when it was made for this rig (any charge).
    fn recommend_from_strategy_map(
        &self,
        map_rig: &Rig,
        identification: &mut Identification,
    ) -> Option<Recommendation> {
        match self.strategy_map_at(map_rig, identification.decision_time_s) {
            Some(sm) => {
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
            None => {
                let loaded: Vec<String> =
                    self.strategy_maps().iter().map(|m| m.id.clone()).collect();
                identification.warnings.push(if loaded.is_empty() {
                    "no strategy map is loaded: no valve recommendation".into()
                } else {
                    format!(
                        "no strategy map was made for the rig of map '{}' (loaded: {}): no valve recommendation; build one with `impactometer strategy-map build --rig RIG.json --id {}` into the maps folder's strategies/",
                        identification.map_id,
                        loaded.join(", "),
                        identification.map_id
                    )
                });
                None
            }
        }
    }

    /// Checks a scenario against this service's caps first (so the message quotes them), then
    /// against the library's own rules.
    pub fn check_scenario(&self, s: &Scenario) -> Result<(), InvalidField> {
        let l = &self.limits;
        if s.duration_s.is_finite() && s.duration_s > l.max_simulation_duration_s {
            return Err(InvalidField::new(
                "duration_s",
                format!(
                    "got {}, accepted: at most {} s here",
                    s.duration_s, l.max_simulation_duration_s
                ),
            ));
        }
        if let Some(n) = s.sample_count() {
            if n > l.max_simulation_samples {
                return Err(InvalidField::new(
                    "sample_rate_hz",
                    format!(
                        "(duration_s + pretrigger_s) * sample_rate_hz gives {n} samples, accepted: at most {} here",
                        l.max_simulation_samples
                    ),
                ));
            }
        }
        s.validate().map(|_| ())
    }

    /// Simulates a scenario within the caps.
    pub fn simulate(&self, s: &Scenario) -> Result<Simulation, ServiceError> {
        self.check_scenario(s)?;
        Ok(simulate::simulate(s)?)
    }

    /// The reference rig's strategy map, or what to send instead when there is none.
    fn loaded_strategy_map(&self) -> Result<Arc<StrategyMap>, InvalidField> {
        self.strategy_map().ok_or_else(|| {
            InvalidField::new(
                "simulate",
                "no strategy map of the reference rig is loaded: send simulate: true",
            )
        })
    }

    /// The impact, rig and options of a strategy request, validated.
    pub fn check_strategy(
        &self,
        req: &StrategyRequest,
    ) -> Result<(Rig, f64, f64, StrategyOptions), ServiceError> {
        let (m, v) = Impact {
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
            .map_err(|e| InvalidField::new(format!("rig.{}", e.field), e.message))?;
        if !req.simulate {
            let sm = self.loaded_strategy_map()?;
            if req.options.is_some_and(|o| o != sm.options) {
                return Err(InvalidField::new("options", "the strategy map was made with other options: send simulate: true to optimise with these").into());
            }
            return Ok((rig, m, v, sm.options));
        }
        let opts = req.options.unwrap_or_default();
        opts.validate(&rig)?;
        Ok((rig, m, v, opts))
    }

    /// A valve strategy: interpolated from the strategy map, or optimised by direct simulation
    /// with the three force histories (`simulate: true`, Fig. 17b).
    pub fn strategy(&self, req: &StrategyRequest) -> Result<StrategyResponse, ServiceError> {
        let (rig, m, v, opts) = self.check_strategy(req)?;
        if !req.simulate {
            let sm = self.loaded_strategy_map()?;
            return Ok(StrategyResponse {
                recommendation: sm.recommend(rig.initial_gauge_pressure_pa, m, v),
                histories: None,
            });
        }
        let rec = strategy::optimize(&rig, m, v, &opts)?;
        let [c, k, r] = strategy::histories(&rig, m, v, &rec, &opts)?;
        Ok(StrategyResponse {
            recommendation: rec,
            histories: Some(Histories {
                sample_rate_hz: c.sample_rate_hz,
                closed_contact_force_n: c.contact_force_n,
                constant_opening_contact_force_n: k.contact_force_n,
                real_time_contact_force_n: r.contact_force_n,
            }),
        })
    }

    /// Checks a map-build request against the caps before any work: id, rig, room for the map,
    /// scenario count, settings, and the memory the build will need.
    pub fn check_build(&self, req: &BuildMapRequest) -> Result<(), ServiceError> {
        let l = &self.limits;
        if !valid_map_id(&req.id) {
            return Err(InvalidField::new(
                "id",
                "accepted: 1 to 64 characters of a-z, 0-9, '-', '_'",
            )
            .into());
        }
        req.rig
            .validate()
            .map_err(|e| InvalidField::new(format!("rig.{}", e.field), e.message))?;
        {
            let maps = self.maps.read().unwrap_or_else(|p| p.into_inner());
            if maps.contains_key(&req.id) {
                return Err(ServiceError::Conflict(format!(
                    "a map {:?} is already loaded",
                    req.id
                )));
            }
            if maps.len() >= l.max_maps {
                return Err(ServiceError::Conflict(format!(
                    "the server holds its maximum of {} maps",
                    l.max_maps
                )));
            }
        }
        if let MapSource::Simulation { settings } = &req.source {
            let n = settings.scenarios();
            if n > l.max_map_scenarios {
                return Err(InvalidField::new(
                    "source.settings",
                    format!(
                        "{n} scenarios, accepted: at most {} here",
                        l.max_map_scenarios
                    ),
                )
                .into());
            }
            if !(settings.duration_s.is_finite()
                && settings.duration_s > 0.0
                && settings.duration_s <= l.max_simulation_duration_s)
            {
                return Err(InvalidField::new(
                    "source.settings.duration_s",
                    format!("accepted: (0, {}] s", l.max_simulation_duration_s),
                )
                .into());
            }
            let (lo, hi) = l.map_sample_rate_hz;
            if !(settings.sample_rate_hz.is_finite()
                && (lo..=hi).contains(&settings.sample_rate_hz))
            {
                return Err(InvalidField::new(
                    "source.settings.sample_rate_hz",
                    format!("accepted: [{lo}, {hi}] Hz"),
                )
                .into());
            }
            let (lo, hi) = l.map_pretrigger_s;
            if !(settings.pretrigger_s.is_finite() && (lo..=hi).contains(&settings.pretrigger_s)) {
                return Err(InvalidField::new(
                    "source.settings.pretrigger_s",
                    format!("accepted: [{lo}, {hi}] s"),
                )
                .into());
            }
            settings.tolerances.validate()?;
            let need =
                settings.memory_budget_bytes(l.build_threads, FeatureConfig::default().len());
            if need > l.max_build_memory_bytes {
                return Err(InvalidField::new(
                    "source.settings",
                    format!(
                        "the build would need about {} MiB, accepted: at most {} MiB here (fewer scenarios or a lower sample_rate_hz)",
                        need >> 20,
                        l.max_build_memory_bytes >> 20
                    ),
                )
                .into());
            }
        }
        Ok(())
    }

    /// Builds a map (checked with [`Service::check_build`]); it is not loaded: see
    /// [`Service::insert_map`].
    pub fn build_map(&self, req: BuildMapRequest) -> Result<MapFile, ServiceError> {
        self.check_build(&req)?;
        let cfg = FeatureConfig::default();
        let BuildMapRequest {
            id,
            description,
            rig,
            source,
        } = req;
        match source {
            MapSource::Simulation { settings } => {
                maps::build_from_simulation(&id, &description, &rig, &cfg, &settings, || {})
            }
            MapSource::Measurements { traces } => {
                maps::build_from_measurements(&id, &description, &rig, &cfg, &traces)
            }
        }
        .map_err(|e| ServiceError::Build(e.0))
    }

    /// Checks a calibration request against the caps before any work: the drops, their
    /// compared samples, the id of the maps to build.
    pub fn check_calibration(
        &self,
        req: &CalibrationRequest,
        build_maps: Option<&str>,
    ) -> Result<(), ServiceError> {
        let l = &self.limits;
        if req.drops.len() < 2 || req.drops.len() > l.max_calibration_drops {
            return Err(InvalidField::new(
                "drops",
                format!(
                    "got {} drops, accepted: 2 to {} here",
                    req.drops.len(),
                    l.max_calibration_drops
                ),
            )
            .into());
        }
        // Each drop compares about (5 ms of baseline + window_s) of its samples.
        let samples: f64 = req
            .drops
            .iter()
            .map(|d| (req.window_s + 0.005) * d.trace.sample_rate_hz)
            .sum();
        if samples.is_finite() && samples > l.max_calibration_samples as f64 {
            return Err(InvalidField::new(
                "window_s",
                format!(
                    "(window_s + 5 ms) x sample_rate_hz over the drops gives {samples:.0} samples, accepted: at most {} here (fewer drops, a shorter window or a lower rate)",
                    l.max_calibration_samples
                ),
            )
            .into());
        }
        if let Some(id) = build_maps {
            if !valid_map_id(id) {
                return Err(InvalidField::new(
                    "build_maps",
                    "accepted: 1 to 64 characters of a-z, 0-9, '-', '_'",
                )
                .into());
            }
            let maps = self.maps.read().unwrap_or_else(|p| p.into_inner());
            if maps.contains_key(id) {
                return Err(ServiceError::Conflict(format!(
                    "a map {id:?} is already loaded: choose another build_maps id"
                )));
            }
            if maps.len() >= l.max_maps {
                return Err(ServiceError::Conflict(format!(
                    "the server holds its maximum of {} maps",
                    l.max_maps
                )));
            }
        }
        Ok(())
    }

    /// Fits the rig to labelled drops ([`crate::calibrate`]); with `build_maps`, then builds
    /// the fitted rig's response map (the reference map's grid, by simulation) and its
    /// strategy map (the reference strategy grid), both under that id. Neither is loaded:
    /// see [`Service::insert_map`] and [`Service::upsert_strategy_map`].
    pub fn calibrate(
        &self,
        req: &CalibrationRequest,
        build_maps: Option<&str>,
    ) -> Result<(CalibrationReport, Option<(MapFile, StrategyMap)>), ServiceError> {
        self.check_calibration(req, build_maps)?;
        let report = crate::calibrate::calibrate(req).map_err(|e| match e {
            CalibrateError::Invalid(f) => ServiceError::Invalid(f),
            CalibrateError::Simulation(s) => ServiceError::Simulation(s),
        })?;
        let Some(id) = build_maps else {
            return Ok((report, None));
        };
        let rig = report.rig;
        let spec = SimulationSpec::reference(&rig);
        let need =
            spec.memory_budget_bytes(self.limits.build_threads, FeatureConfig::default().len());
        if need > self.limits.max_build_memory_bytes {
            return Err(ServiceError::Build(format!(
                "the maps of the fitted rig would need about {} MiB, more than the {} MiB allowed here: build them with `impactometer map build --rig` and `strategy-map build --rig`",
                need >> 20,
                self.limits.max_build_memory_bytes >> 20
            )));
        }
        let map = maps::build_from_simulation(
            id,
            &format!(
                "built by simulation of a rig calibrated on {} labelled drops (reduced chi-square {:.3})",
                report.drops.len(),
                report.reduced_chi_square
            ),
            &rig,
            &FeatureConfig::default(),
            &spec,
            || {},
        )
        .map_err(|e| ServiceError::Build(e.0))?;
        let sm = StrategyMap::build(
            id,
            &rig,
            &StrategyOptions::default(),
            &crate::strategy::map::StrategyGrid::reference(),
            || {},
        )
        .map_err(ServiceError::Build)?;
        Ok((report, Some((map, sm))))
    }

    /// Loads `map`, replacing a loaded map of the same id (a map file that changed); refuses a
    /// new id when the service holds its maximum.
    pub fn upsert_map(&self, map: MapFile) -> Result<(), ServiceError> {
        let mut maps = self.maps.write().unwrap_or_else(|p| p.into_inner());
        if !maps.contains_key(&map.id) && maps.len() >= self.limits.max_maps {
            return Err(ServiceError::Conflict(format!(
                "the server holds its maximum of {} maps",
                self.limits.max_maps
            )));
        }
        maps.insert(map.id.clone(), Arc::new(map));
        Ok(())
    }

    /// Unloads map `id`; whether it was loaded.
    pub fn remove_map(&self, id: &str) -> bool {
        let mut maps = self.maps.write().unwrap_or_else(|p| p.into_inner());
        maps.remove(id).is_some()
    }

    /// Loads a built map; refuses an id in use or a full service.
    pub fn insert_map(&self, map: MapFile) -> Result<MapInfo, ServiceError> {
        let mut maps = self.maps.write().unwrap_or_else(|p| p.into_inner());
        if maps.contains_key(&map.id) {
            return Err(ServiceError::Conflict(format!(
                "a map {:?} is already loaded",
                map.id
            )));
        }
        if maps.len() >= self.limits.max_maps {
            return Err(ServiceError::Conflict(format!(
                "the server holds its maximum of {} maps",
                self.limits.max_maps
            )));
        }
        let info = map_info(&map);
        maps.insert(map.id.clone(), Arc::new(map));
        Ok(info)
    }
}
