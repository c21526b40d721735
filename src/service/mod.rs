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

mod analysis;
mod catalogue;
pub mod chain;
mod dto;
mod params;
mod recording;
mod report;
pub mod stream;
pub mod valve;
mod work;

pub use dto::*;
pub use params::*;
pub use recording::{ImpactError, RecordingImpact, RecordingImpactView};
pub use report::Analysed;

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
    /// Memory one calibration may hold (bytes), estimated before it starts from its
    /// compared samples ([`CALIBRATION_BYTES_PER_SAMPLE`]).
    pub max_calibration_memory_bytes: u64,
}

/// Memory a calibration holds per compared sample (bytes), from one measurement reported
/// against the release server (issue of the budgets): the largest calibration then accepted,
/// 32 drops and 299,520 compared samples, held 747 MiB. No script in the repository
/// reproduces it yet; it is an estimate, not a bound.
pub const CALIBRATION_BYTES_PER_SAMPLE: u64 = 2_620;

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
            // About 100,000 compared samples by the estimate: a third of the calibration that
            // was measured not to finish within the 30 s request timeout on 2 cores.
            max_calibration_memory_bytes: 256 << 20,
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
            max_calibration_memory_bytes: u64::MAX,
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
    /// The work was cancelled (time limit, closed connection or shutdown).
    #[error("{0}")]
    Cancelled(String),
}

impl ServiceError {
    /// A build's failure: [`ServiceError::Cancelled`] when the caller's cancellation scope was
    /// cancelled (the build stopped because it was no longer wanted), else
    /// [`ServiceError::Build`].
    pub fn build(message: String) -> ServiceError {
        if crate::cancel::requested() {
            ServiceError::Cancelled(message)
        } else {
            ServiceError::Build(message)
        }
    }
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
    /// The identification conditioned on what the lab states it knows (known mass or
    /// velocity), and whether the trace agrees with it; absent when nothing is known.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub known: Option<crate::analysis::known::Conditioned>,
    /// The instrumented-impact analysis (peak force, deflection, absorbed energy, ...);
    /// absent when not asked for.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub analysis: Option<crate::analysis::impact::ImpactAnalysis>,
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
            known: outcome.known,
            analysis: outcome.analysis.clone(),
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

    /// Identifies the impact in `input` and recommends a valve strategy: the one policy.
    pub fn identify(
        &self,
        input: &TraceInput,
        opts: &IdentifyOptions,
    ) -> Result<IdentifyOutcome, ServiceError> {
        let map = self.map_for(opts.map_id.as_deref(), &opts.chain)?;
        self.identify_on(&map, input, opts)
    }

    /// [`Service::identify`] with the map already looked up (a stream looks it up once): the
    /// decision (anytime or at the window), the valve recommendation, the warnings of a trace
    /// that does not fit its map (and which loaded map fits it), and what reading the file
    /// gave to know leading the warnings.
    pub fn identify_on(
        &self,
        map: &MapFile,
        input: &TraceInput,
        opts: &IdentifyOptions,
    ) -> Result<IdentifyOutcome, ServiceError> {
        if let Some(v) = &opts.known.velocity_m_s {
            identify::plausibility::check_known_velocity(v.value, &map.map)?;
        }
        if let Some(m) = &opts.known.mass_kg {
            identify::plausibility::check_known_mass(m.value, &map.map)?;
        }
        if let Some(any) = &opts.anytime {
            Service::check_anytime(&opts.options, any)?;
        }
        // A clipped channel is never answered as if it were whole: a force clipped where the
        // identification reads it is refused naming the samples; a run after that is cut off
        // and named (see `identify::clipping`).
        let clips = if input.validate().is_ok() {
            identify::clipping::check_trace(input, &map.features, opts.chain.daq.as_ref())?
        } else {
            identify::clipping::ClipCheck::default()
        };
        // A run cut off and the samples before it give no answer: refused naming the run.
        let refuse = |e: ServiceError| refused_after_cut(clips.excluded.as_ref(), e);
        let cut = clips.keep.map(|k| cut_before(input, k));
        let input = cut.as_ref().unwrap_or(input);
        let before_filter = input;
        // The declared gains undone and the software filter applied (`service::chain`).
        let prepared = chain::prepare(input, &opts.chain)?;
        let input = prepared.as_ref().unwrap_or(input);
        // A declared chain: the hum estimated from the baseline and removed, the noise
        // spectrum for the features' weights (`identify::chain`). Undeclared hum is named.
        let conditioned = identify::chain::condition(input, &opts.chain, &map.features)?;
        let input = conditioned.as_ref().map_or(input, |c| &c.input);
        let identified =
            Service::identify_chained(map, (input, before_filter), opts, conditioned.as_ref());
        // The units are checked when the answer is doubtful (no answer, a trace the map's rig
        // does not explain, an answer on the map's edge): a mis-scaled channel then gets its
        // likely unit named instead, and a trace that fits pays nothing for the check.
        let doubtful = match &identified {
            Err(_) => true,
            Ok(id) => id.boundary.any() || id.fit.is_none_or(|f| f.verdict == FitVerdict::Mismatch),
        };
        let unit_warnings = if doubtful {
            identify::plausibility::check_trace(input, &map.map).map_err(|e| refuse(e.into()))?
        } else {
            Vec::new()
        };
        // The acceleration's unit is checked whenever the channel is sent (a pass over the
        // first 30 ms of contact): refused when the answer rests on it (peak-to-peak, or no
        // answer), a warning when the response map answered from the force alone.
        let mut unit_warnings = unit_warnings;
        unit_warnings.extend(clips.warnings);
        let accel_doubt = clips
            .acceleration
            .or_else(|| identify::plausibility::check_acceleration(input, &map.rig));
        if let Some(e) = accel_doubt {
            match &identified {
                Ok(id) if id.method != identify::Method::PeakToPeak => unit_warnings.push(format!(
                    "{}: {} (the response map used only the force)",
                    e.field, e.message
                )),
                _ => return Err(refuse(e.into())),
            }
        }
        let mut identification = identified.map_err(|e| refuse(e.into()))?;
        let known = analysis::conditioned(
            &mut identification,
            &opts.known,
            input,
            (&map.rig, &opts.chain),
        )?;
        let joint = analysis::best_joint(&identification, known.as_ref());
        let valve_strategy = self.recommend_at(&map.rig, &mut identification, &joint);
        let mut out = IdentifyOutcome {
            identification,
            valve_strategy,
            known,
            analysis: None,
        };
        if out
            .identification
            .fit
            .is_some_and(|f| f.verdict == FitVerdict::Mismatch)
        {
            if let Some((id, x)) = self.better_fit(map, input, &opts.options) {
                out.identification.warnings.push(format!(
                    "map '{id}' fits this trace (reduced chi-square {x:.2}): send map_id '{id}'"
                ));
            }
        }
        out.identification.warnings.extend(unit_warnings);
        out.identification
            .warnings
            .extend(chain::mismatch(&opts.chain, map));
        if let Some(choice) = &opts.analysis {
            let whole = conditioned.as_ref().map_or(input, |c| &c.whole);
            out.analysis = analysis::analysis(whole, &mut out.identification, &joint, choice);
        }
        if !opts.input_warnings.is_empty() {
            let w = &mut out.identification.warnings;
            let rest = std::mem::take(w);
            w.extend(opts.input_warnings.iter().cloned());
            w.extend(rest);
        }
        Ok(out)
    }

    /// The identification of `input` (the conditioned trace when a chain is declared) by
    /// the decision asked for, with the chain's report, or the warning of undeclared hum.
    fn identify_chained(
        map: &MapFile,
        (input, before_filter): (&TraceInput, &TraceInput),
        opts: &IdentifyOptions,
        conditioned: Option<&identify::chain::Conditioned>,
    ) -> Result<Identification, IdentifyError> {
        let hum_warning = match conditioned {
            None if input.validate().is_ok() => identify::chain::undeclared_hum(input),
            _ => None,
        };
        let identified = match &opts.anytime {
            Some(any) => identify::anytime::identify(input, map, any),
            None => identify::identify_with_noise(
                input,
                map,
                &opts.options,
                conditioned.map(|c| &c.noise),
            ),
        };
        let identified = identified.map(|mut id| {
            if let Some(c) = conditioned {
                let mut report = c.report.clone();
                report.noise.whitened = opts.anytime.is_none()
                    && id.method == identify::Method::ResponseMap
                    && id.feature_set == Some(identify::features::FeatureSet::Waveform);
                // The features' answer refined by the whitened fit of the samples themselves
                // (`identify::chain::waveform`); where it cannot be made, the features' stands.
                if report.noise.whitened {
                    match Self::refine_by_waveform(map, &mut id, (input, before_filter), opts, c) {
                        Ok(w) => {
                            report.noise.waveform = Some(w);
                            report.notes.extend(chain::unfiltered_note(&opts.chain));
                        }
                        Err(e) => report.noise.waveform_skipped = Some(e),
                    }
                }
                identify::chain::shift_times(&mut id, c.noise.read_from, c.input.sample_rate_hz);
                id.chain = Some(report);
            }
            id.warnings.extend(hum_warning.clone());
            Self::attach_budget(&mut id, map, &opts.chain);
            id
        });
        // A trace that cannot be identified while it hums says so too.
        identified.map_err(|e| match &hum_warning {
            Some(w) => identify::chain::with_hum(e, w),
            None => e,
        })
    }

    /// The features' answer `id` refined by the whitened fit of the samples themselves
    /// (`identify::chain::waveform`): of the conditioned trace `input`, or with a software
    /// filter declared, of the samples before it (`chain::unfiltered_for_waveform`).
    fn refine_by_waveform(
        map: &MapFile,
        id: &mut Identification,
        (input, before_filter): (&TraceInput, &TraceInput),
        opts: &IdentifyOptions,
        c: &identify::chain::Conditioned,
    ) -> Result<identify::chain::waveform::WaveformReport, String> {
        use identify::chain::waveform;
        let mut dynamics = opts.chain.dynamics();
        let unfiltered = chain::unfiltered_for_waveform(
            before_filter,
            &opts.chain,
            &map.features,
            c.noise.read_from,
        );
        let (input, noise, baseline) = match &unfiltered {
            None => (input, &c.noise, waveform::baseline_of(c)),
            Some(Err(e)) => return Err(e.clone()),
            Some(Ok((read, raw))) => {
                dynamics.software_filter = None;
                (read, &raw.noise, waveform::baseline_of(raw))
            }
        };
        let fit = (&map.rig, &dynamics);
        waveform::apply(
            id,
            input,
            fit,
            (noise, baseline),
            &map.map,
            map.features.window_s,
        )
    }

    /// The answer's uncertainty budget (`identify::chain::budget`): the map's calibration
    /// factor for this answer (the anytime estimate's for its bins), the declared chain, and
    /// the calibration covariance of the map's rig for a batch answer.
    fn attach_budget(id: &mut Identification, map: &MapFile, chain: &identify::chain::Chain) {
        let factor = map
            .uncertainty
            .as_ref()
            .and_then(|u| match (&id.decision, id.feature_set) {
                (Some(d), _) => Some(identify::SigmaScale::factor(u.anytime_factor(d.bins))),
                (None, Some(set)) => Some(u.set_scale(set)),
                _ => None,
            });
        let calibration = map
            .calibration()
            .filter(|_| id.decision.is_none())
            .map(|c| {
                let maps = c
                    .parameters
                    .iter()
                    .map(|p| {
                        map.parameter_derivatives
                            .iter()
                            .find(|d| d.path == p.path)
                            .map(|d| &d.map)
                    })
                    .collect();
                (c, maps)
            });
        identify::chain::budget::attach(
            id,
            &identify::chain::budget::BudgetInput {
                chain,
                map: &map.map,
                features: &map.features,
                factor,
                calibration,
            },
        );
    }

    /// [`Service::recommend`] for the mass and velocity of `joint` (the identification's own,
    /// or conditioned on what the lab knows: then the note says so).
    fn recommend_at(
        &self,
        map_rig: &Rig,
        identification: &mut Identification,
        joint: &crate::analysis::known::Joint,
    ) -> Option<Recommendation> {
        let own = (identification.mass_kg, identification.velocity_m_s);
        let at = (joint.mass_kg.value, joint.velocity_m_s.value);
        if at == own {
            return self.recommend(map_rig, identification);
        }
        (identification.mass_kg, identification.velocity_m_s) = at;
        let rec = self.recommend(map_rig, identification);
        (identification.mass_kg, identification.velocity_m_s) = own;
        rec.map(|mut r| {
            r.note = format!(
                "for {:.3} kg at {:.3} m/s, the identification conditioned on what the lab knows: {}",
                at.0, at.1, r.note
            );
            r
        })
    }

    /// The loaded map other than `map` that explains the trace best, if any does (its id and
    /// reduced chi-square).
    fn better_fit(
        &self,
        map: &MapFile,
        input: &TraceInput,
        opts: &Options,
    ) -> Option<(String, f64)> {
        let others: Vec<Arc<MapFile>> = {
            let maps = self.maps.read().unwrap_or_else(|p| p.into_inner());
            maps.values().filter(|m| m.id != map.id).cloned().collect()
        };
        others
            .iter()
            .filter_map(|m| {
                let r = identify::identify(input, m.as_ref(), opts).ok()?;
                let f = r.fit?;
                (f.verdict != FitVerdict::Mismatch).then(|| (m.id.clone(), f.reduced_chi_square))
            })
            .min_by(|a, b| a.1.total_cmp(&b.1))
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
                let decided = identification.decision_time_s;
                if decided > sm.options.decision_time_s + 1e-6 {
                    // The valve acts on the decision, after the instant the map assumed.
                    rec.act_at_s = rec.act_at_s.max(decided);
                    rec.note = format!(
                        "decided at {:.2} ms, after the {:.2} ms the strategy map '{}' was optimised for: the valve acts from the decision and the predicted outcomes are those of acting at {:.2} ms; {}",
                        decided * 1e3,
                        sm.options.decision_time_s * 1e3,
                        sm.id,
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
}

/// `input` up to sample `k` (a clipped run's start: what is identified without it).
fn cut_before(input: &TraceInput, k: usize) -> TraceInput {
    TraceInput {
        sample_rate_hz: input.sample_rate_hz,
        force_n: input.force_n[..k].to_vec(),
        piston_acceleration_m_s2: input
            .piston_acceleration_m_s2
            .as_ref()
            .map(|a| a[..k.min(a.len())].to_vec()),
        initial_gauge_pressure_pa: input.initial_gauge_pressure_pa,
    }
}

/// An identification's refusal after a clipped run was cut off: it names the run (the
/// samples before it gave no answer), and what those samples gave after it.
fn refused_after_cut(excluded: Option<&InvalidField>, e: ServiceError) -> ServiceError {
    match (excluded, e) {
        (Some(x), e @ (ServiceError::Invalid(_) | ServiceError::Identify(_))) => {
            ServiceError::Invalid(InvalidField::new(
                x.field.clone(),
                format!("{}; the samples before it give no answer: {e}", x.message),
            ))
        }
        (_, e) => e,
    }
}
