//! Anytime identification: an estimate with its uncertainty at every completed bin of the
//! feature window, and a decision the moment a stopping rule holds.
//!
//! The waveform features make this natural: a prefix of the bins is a shorter window, and the
//! response map holds every bin at every node, so the estimate after k bins solves Eq. 21 over
//! the first peak and bins 0..k. Estimates are made on the trace as it stood at fixed
//! instants after the causal trigger (every bin length; [`instants`]), with the extractor's
//! view of that prefix ([`features::extract_partial`]): so the batch identifier and a stream
//! that has delivered those samples make exactly the same estimates and the same decision.
//!
//! The stopping rule: decide at the first estimate whose 2-sigma relative uncertainty of the
//! mass is at most `mass_tolerance` and of the velocity at most `velocity_tolerance`, or at
//! the first one at or after `deadline_s` (time after contact), or when the window is
//! complete, whichever comes first. The uncertainties are the map's calibrated ones for that
//! number of bins ([`super::UncertaintyCalibration::anytime`]).

use serde::{Deserialize, Serialize};

use super::features::{self, FeatureConfig, Features, F_BINS, F_FIRST_PEAK};
use super::{
    energy_and_uncertainty, reduced_chi_square, response_map_solution, Fit, IdentifyError,
    Reference, UncertaintyCalibration,
};
use crate::error::InvalidField;

/// Fewest bins an estimate uses (with the first peak: three features for two unknowns).
pub const MIN_BINS: usize = 2;

fn default_mass_tolerance() -> f64 {
    0.04
}

fn default_velocity_tolerance() -> f64 {
    0.005
}

/// The stopping rule's settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct AnytimeOptions {
    /// Decide once the 2-sigma relative uncertainty of the mass is at most this.
    #[serde(default = "default_mass_tolerance")]
    pub mass_tolerance: f64,
    /// ... and that of the velocity at most this.
    #[serde(default = "default_velocity_tolerance")]
    pub velocity_tolerance: f64,
    /// Decide at the first estimate at or after this time after contact (s), whatever the
    /// uncertainty; default: when the window is complete.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub deadline_s: Option<f64>,
    /// What makes the estimates: `bins` (the response map at every completed bin, the
    /// default) or `waveform` (the rig's model fitted to the whole partial waveform every
    /// 0.1 ms, [`super::track`]).
    #[serde(default, skip_serializing_if = "Estimator::is_bins")]
    pub estimator: Estimator,
}

/// What makes the anytime estimates.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum Estimator {
    /// The response map's answer over the first peak and the completed bins.
    #[default]
    Bins,
    /// The rig's model fitted sample by sample to the whole partial waveform (force and,
    /// when measured, piston acceleration), the uncertainty from the fit's information.
    Waveform,
}

impl Estimator {
    fn is_bins(&self) -> bool {
        *self == Estimator::Bins
    }
}

impl Default for AnytimeOptions {
    fn default() -> Self {
        AnytimeOptions {
            mass_tolerance: default_mass_tolerance(),
            velocity_tolerance: default_velocity_tolerance(),
            deadline_s: None,
            estimator: Estimator::Bins,
        }
    }
}

impl AnytimeOptions {
    /// Validates the settings; names the field.
    pub fn validate(&self) -> Result<(), InvalidField> {
        for (f, v) in [
            ("mass_tolerance", self.mass_tolerance),
            ("velocity_tolerance", self.velocity_tolerance),
        ] {
            if !(v.is_finite() && v > 0.0 && v <= 1.0) {
                return Err(InvalidField::new(
                    f,
                    format!("got {v}, accepted: (0, 1] (a relative 2-sigma uncertainty)"),
                ));
            }
        }
        if let Some(d) = self.deadline_s {
            if !(d.is_finite() && d > 0.0 && d <= 1.0) {
                return Err(InvalidField::new(
                    "deadline_s",
                    format!("got {d}, accepted: (0, 1] s after contact"),
                ));
            }
        }
        Ok(())
    }
}

/// Which rule made the decision.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum StopRule {
    /// Both uncertainties within their tolerances.
    Tolerance,
    /// The deadline came first.
    Deadline,
    /// The window completed before either: the decision is the full window's estimate.
    WindowComplete,
    /// The trace ended before the window completed (and before either): the decision is on
    /// every sample it holds.
    TraceEnd,
}

/// One estimate on the way.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Estimate {
    /// When the data it uses were complete (s after contact).
    pub time_s: f64,
    /// Samples of the trace it saw (from the trace's first sample).
    pub samples: usize,
    /// Bins of the window it used.
    pub bins: usize,
    /// M1 (kg).
    pub mass_kg: f64,
    /// V0 (m/s).
    pub velocity_m_s: f64,
    /// One-sigma of the mass (kg), calibrated.
    pub mass_sigma_kg: f64,
    /// One-sigma of the velocity (m/s), calibrated.
    pub velocity_sigma_m_s: f64,
}

impl Estimate {
    /// Whether the tolerances of `o` hold.
    pub fn within(&self, o: &AnytimeOptions) -> bool {
        2.0 * self.mass_sigma_kg <= o.mass_tolerance * self.mass_kg
            && 2.0 * self.velocity_sigma_m_s <= o.velocity_tolerance * self.velocity_m_s
    }
}

/// The decision and the path that led to it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Decision {
    /// Which rule fired.
    pub rule: StopRule,
    /// The decision instant (s after contact).
    pub time_s: f64,
    /// Bins the decision used.
    pub bins: usize,
    /// The settings it applied.
    pub options: AnytimeOptions,
    /// Every estimate up to and including the decision's.
    pub estimates: Vec<Estimate>,
    /// Why the decision came when it did, in words: the rule's figures against the
    /// tolerances, and when the tolerances were not met, what the decision is instead.
    #[serde(default)]
    pub note: String,
}

/// The sample counts (from the trace's first sample) at which estimates are made for a
/// trigger at `trigger`: one bin length apart after the trigger, up to the samples the full
/// window needs ([`features::samples_needed`]), which is the last.
pub fn instants(trigger: usize, fs: f64, cfg: &FeatureConfig) -> Vec<usize> {
    instants_of(Estimator::Bins, trigger, fs, cfg)
}

/// Every waveform estimate is this far after the previous one (s).
pub const WAVEFORM_STEP_S: f64 = 1e-4;

/// The first waveform estimate is this long after the trigger (s).
pub const WAVEFORM_FIRST_S: f64 = 5e-4;

/// The instants of [`instants`] for an estimator: the waveform track's come every
/// [`WAVEFORM_STEP_S`] from [`WAVEFORM_FIRST_S`] after the trigger (at least every sample).
pub fn instants_of(est: Estimator, trigger: usize, fs: f64, cfg: &FeatureConfig) -> Vec<usize> {
    let bin = cfg.window_s / cfg.bins as f64 * fs;
    let (first, step) = match est {
        Estimator::Bins => (bin, bin),
        Estimator::Waveform => (
            (WAVEFORM_FIRST_S * fs).max(1.0),
            (WAVEFORM_STEP_S * fs).max(1.0),
        ),
    };
    let last = features::samples_needed(trigger, fs, cfg);
    let mut out: Vec<usize> = (0..)
        .map(|j| trigger + (first + j as f64 * step).ceil() as usize)
        .take_while(|&n| n < last)
        .collect();
    out.push(last);
    out
}

/// One estimate on the first `prefix.len()` samples, if they hold more bins than `after`.
pub fn estimate(
    map: &Reference,
    prefix: &[f64],
    fs: f64,
    pressure: f64,
    after: usize,
) -> Result<Option<(Estimate, Features)>, IdentifyError> {
    let cfg = map.features;
    let feat = match features::extract_partial(prefix, fs, cfg) {
        Ok(f) => f,
        // Not yet: the first peak is not confirmed, or the prefix is too early to tell an
        // impact from the noise (the full trace's extraction judges those).
        Err(
            IdentifyError::TooShort(_) | IdentifyError::NoImpact(_) | IdentifyError::OnsetMissed(_),
        ) => return Ok(None),
        Err(e) => return Err(e),
    };
    let k = feat.complete_bins();
    if k < MIN_BINS || k <= after {
        return Ok(None);
    }
    let (sol, _, cov, _) = solve_prefix(map, pressure, &feat)?;
    let time_s = (prefix.len() - 1) as f64 / fs - feat.onset_s;
    Ok(Some((
        Estimate {
            time_s,
            samples: prefix.len(),
            bins: k,
            mass_kg: sol.mass_kg,
            velocity_m_s: sol.velocity_m_s,
            mass_sigma_kg: cov[(0, 0)].max(0.0).sqrt(),
            velocity_sigma_m_s: cov[(1, 1)].max(0.0).sqrt(),
        },
        feat,
    )))
}

/// The stopping rule over the estimates as they come: batch and stream feed it the same
/// estimates and it makes the same decision.
#[derive(Debug, Clone)]
pub struct Anytime {
    options: AnytimeOptions,
    estimates: Vec<Estimate>,
}

impl Anytime {
    /// A new rule with these settings.
    pub fn new(options: AnytimeOptions) -> Anytime {
        Anytime {
            options,
            estimates: Vec::new(),
        }
    }

    /// The settings.
    pub fn options(&self) -> &AnytimeOptions {
        &self.options
    }

    /// Bins of the last estimate (0 before the first).
    pub fn bins(&self) -> usize {
        self.estimates.last().map_or(0, |e| e.bins)
    }

    /// Takes one estimate; the rule that fires on it, if one does (`last` when this is the
    /// last instant, at which the window is complete).
    pub fn offer(&mut self, e: Estimate, window_bins: usize, last: bool) -> Option<StopRule> {
        self.estimates.push(e);
        if e.within(&self.options) {
            Some(StopRule::Tolerance)
        } else if self.options.deadline_s.is_some_and(|d| e.time_s >= d) {
            Some(StopRule::Deadline)
        } else if last || e.bins >= window_bins {
            Some(StopRule::WindowComplete)
        } else {
            None
        }
    }

    /// The decision, once a rule fired.
    pub fn decision(self, rule: StopRule) -> Decision {
        let last = self.estimates.last().copied();
        Decision {
            rule,
            time_s: last.map_or(f64::NAN, |e| e.time_s),
            bins: last.map_or(0, |e| e.bins),
            options: self.options,
            note: last.map_or_else(String::new, |e| explain(rule, &e, &self.options)),
            estimates: self.estimates,
        }
    }
}

/// The decision's note: the decided estimate's 2-sigma against the tolerances, and what the
/// decision is when they were not met.
fn explain(rule: StopRule, e: &Estimate, o: &AnytimeOptions) -> String {
    let (m, v) = (
        200.0 * e.mass_sigma_kg / e.mass_kg.abs(),
        200.0 * e.velocity_sigma_m_s / e.velocity_m_s.abs(),
    );
    let (mt, vt) = (100.0 * o.mass_tolerance, 100.0 * o.velocity_tolerance);
    let figures = format!(
        "2-sigma of the mass {m:.2}% (tolerance {mt:.2}%), of the velocity {v:.3}% (tolerance {vt:.3}%)"
    );
    let at = e.time_s * 1e3;
    match rule {
        StopRule::Tolerance => format!("the tolerances held at {at:.2} ms after contact: {figures}"),
        StopRule::Deadline => format!(
            "the deadline ({:.2} ms) came before the tolerances held: the decision is the estimate at {at:.2} ms, {figures}",
            o.deadline_s.unwrap_or(f64::NAN) * 1e3
        ),
        StopRule::WindowComplete => format!(
            "the tolerances were not met by the window's end: the decision is the full window's estimate ({} bins), at {at:.2} ms after contact; {figures}",
            e.bins
        ),
        StopRule::TraceEnd => format!(
            "the trace ends {at:.2} ms after contact, before the window completes, and the tolerances were not met: the decision is on the whole trace ({} bins); {figures}",
            e.bins
        ),
    }
}

/// An estimate on a prefix: the estimate, the prefix's features when the answer can be made
/// from them, and the waveform track's estimate (waveform estimator only).
type Estimated = (
    Estimate,
    Option<Features>,
    Option<super::track::TrackEstimate>,
);

/// The response map's answer over the first peak and the complete bins of `feat`, with the
/// map's calibrated covariance for that many bins, the map's features there, and the feature
/// indices and values used.
#[allow(clippy::type_complexity)]
fn solve_prefix(
    map: &Reference,
    pressure: f64,
    feat: &Features,
) -> Result<
    (
        super::response_map::Solution,
        Vec<f64>,
        nalgebra::Matrix2<f64>,
        (Vec<usize>, Vec<f64>),
    ),
    IdentifyError,
> {
    let k = feat.complete_bins();
    let idx: Vec<usize> = std::iter::once(F_FIRST_PEAK)
        .chain(F_BINS..F_BINS + k)
        .collect();
    let measured: Vec<f64> = idx.iter().map(|&i| feat.values[i]).collect();
    let scale = map
        .uncertainty
        .map(|c| super::SigmaScale::factor(c.anytime_factor(k)));
    let (sol, y, cov) =
        response_map_solution(map.map, pressure, &idx, &measured, feat, false, scale)?;
    Ok((sol, y, cov, (idx, measured)))
}

/// The decided estimate's identification fields: energy, uncertainty (with the calibrated
/// covariance), fit of the features it used.
pub(crate) fn finish(
    map: &Reference,
    pressure: f64,
    feat: &Features,
) -> Result<(super::response_map::Solution, f64, super::Uncertainty, Fit), IdentifyError> {
    let (sol, y, cov, (idx, measured)) = solve_prefix(map, pressure, feat)?;
    let (energy, unc) = energy_and_uncertainty(sol.mass_kg, sol.velocity_m_s, &cov);
    let fit = Fit::of(reduced_chi_square(&idx, &measured, &y, feat));
    Ok((sol, energy, unc, fit))
}

impl UncertaintyCalibration {
    /// The factors (mass, velocity) on the noise-derived sigma of an estimate over `bins`
    /// bins; the waveform set's when the map has no anytime calibration.
    pub fn anytime_factor(&self, bins: usize) -> [f64; 2] {
        bins.checked_sub(1)
            .and_then(|i| self.anytime.get(i))
            .copied()
            .filter(|f| f[0].is_finite() && f[1].is_finite())
            .unwrap_or(self.response_map[0])
    }
}

/// Every estimate of `input` from the first to the full window (no stopping rule): what the
/// uncertainty calibration of a map build measures.
pub fn path(
    input: &super::TraceInput,
    map: &Reference,
    pressure: f64,
) -> Result<Vec<Estimate>, IdentifyError> {
    let force = &input.force_n;
    if features::trigger_index(force).is_none() {
        return Err(IdentifyError::NoImpact(
            "the force never rises clearly above its noise".into(),
        ));
    }
    let mut run = Run {
        stops: false,
        ..Run::new(AnytimeOptions::default())
    };
    let accel = input.piston_acceleration_m_s2.as_deref();
    run.advance(map, force, accel, input.sample_rate_hz, pressure)?;
    run.conclude(map, force, accel, input.sample_rate_hz, pressure)?;
    Ok(run.rule.estimates)
}

/// One impact's anytime identification as the samples come: the instants reached so far are
/// estimated and offered to the stopping rule. The batch identifier advances it once over the
/// whole trace, a stream at each [`super::stream::Event::Estimate`]; both make the same
/// estimates and the same decision.
#[derive(Debug, Clone)]
pub struct Run {
    rule: Anytime,
    instants: Option<Vec<usize>>,
    trigger: usize,
    next: usize,
    decided: Option<(StopRule, Features)>,
    /// The waveform track (estimator `waveform`), once the trigger fired, and its estimate
    /// at the decision.
    track: Option<super::track::Track>,
    decided_track: Option<super::track::TrackEstimate>,
    /// False for [`path`]: every estimate to the window's end, whatever the rule says.
    stops: bool,
}

impl Run {
    /// A run with these settings.
    pub fn new(options: AnytimeOptions) -> Run {
        Run {
            rule: Anytime::new(options),
            instants: None,
            trigger: 0,
            next: 0,
            decided: None,
            track: None,
            decided_track: None,
            stops: true,
        }
    }

    /// The rule that fired, once one has.
    pub fn decided(&self) -> Option<StopRule> {
        self.decided.as_ref().map(|d| d.0)
    }

    /// Simulations the waveform track ran so far (0 for the bins estimator).
    pub fn simulations(&self) -> usize {
        self.track.as_ref().map_or(0, |t| t.simulations)
    }

    /// Estimates every instant the prefix `force` (with `accel`, the piston acceleration,
    /// when measured: the waveform estimator reads it) reaches and not yet estimated, until
    /// the rule fires; returns the new estimates.
    pub fn advance(
        &mut self,
        map: &Reference,
        force: &[f64],
        accel: Option<&[f64]>,
        fs: f64,
        pressure: f64,
    ) -> Result<Vec<Estimate>, IdentifyError> {
        let mut out = Vec::new();
        if self.decided.is_some() {
            return Ok(out);
        }
        let est = self.rule.options.estimator;
        if self.instants.is_none() {
            let Some(trigger) = features::trigger_index(force) else {
                return Ok(out);
            };
            self.trigger = trigger;
            self.instants = Some(instants_of(est, trigger, fs, map.features));
        }
        let ns = self.instants.clone().unwrap_or_default();
        while self.next < ns.len() && ns[self.next] <= force.len() {
            let n = ns[self.next];
            let last = self.next + 1 == ns.len();
            self.next += 1;
            let got = self.estimate_at(map, force, accel, fs, pressure, n)?;
            let Some((e, feat, te)) = got else { continue };
            out.push(e);
            // A waveform decision needs the features of its prefix for the answer: a rule
            // that would fire before the extractor confirms the first peak waits.
            let Some(feat) = feat else {
                self.rule.estimates.push(e);
                continue;
            };
            match self.rule.offer(e, map.features.bins, last) {
                Some(r) if self.stops || r == StopRule::WindowComplete => {
                    self.decided = Some((r, feat));
                    self.decided_track = te;
                    break;
                }
                _ => {}
            }
        }
        Ok(out)
    }

    /// The estimator's estimate on the first `n` samples of `force`, with the prefix's
    /// features when the answer can be made from them, and the track's estimate (waveform).
    fn estimate_at(
        &mut self,
        map: &Reference,
        force: &[f64],
        accel: Option<&[f64]>,
        fs: f64,
        pressure: f64,
        n: usize,
    ) -> Result<Option<Estimated>, IdentifyError> {
        Ok(match self.rule.options.estimator {
            Estimator::Bins => estimate(map, &force[..n], fs, pressure, self.rule.bins())?
                .map(|(e, f)| (e, Some(f), None)),
            Estimator::Waveform => self.waveform_estimate(map, force, accel, fs, pressure, n),
        })
    }

    /// The waveform track's estimate on the first `n` samples, with the prefix's features
    /// when the rule may fire on it (within the tolerances, or the last instant).
    fn waveform_estimate(
        &mut self,
        map: &Reference,
        force: &[f64],
        accel: Option<&[f64]>,
        fs: f64,
        pressure: f64,
        n: usize,
    ) -> Option<Estimated> {
        let accel = accel.filter(|a| a.len() >= n);
        let trigger = self.trigger;
        let track = self.track.get_or_insert_with(|| {
            let rm = map.map;
            super::track::Track::new(
                map.rig,
                pressure,
                fs,
                (
                    (rm.mass.min(), rm.mass.max()),
                    (rm.velocity.min(), rm.velocity.max()),
                ),
                force,
                accel,
                trigger,
            )
            .with_rule((
                self.rule.options.mass_tolerance,
                self.rule.options.velocity_tolerance,
            ))
        });
        let last = self.instants.as_ref().and_then(|v| v.last()) == Some(&n);
        let opts = &self.rule.options;
        if n < track.due && !last && self.stops {
            return None;
        }
        let te = track.update(&force[..n], accel.map(|a| &a[..n]), n)?;
        track.due = track.due_after(&te, n, (opts.mass_tolerance, opts.velocity_tolerance));
        if let Some(d) = opts.deadline_s {
            track.due = track.due.min(((te.contact_s + d) * fs).ceil() as usize + 1);
        }
        let cfg = map.features;
        let time_s = (n - 1) as f64 / fs - te.contact_s;
        let bin = cfg.window_s / cfg.bins as f64;
        let e = Estimate {
            time_s,
            samples: n,
            bins: ((time_s / bin).floor().max(0.0) as usize).min(cfg.bins),
            mass_kg: te.mass_kg,
            velocity_m_s: te.velocity_m_s,
            mass_sigma_kg: te.mass_sigma_kg,
            velocity_sigma_m_s: te.velocity_sigma_m_s,
        };
        let deadline = self.rule.options.deadline_s.is_some_and(|d| time_s >= d);
        let feat = (e.within(&self.rule.options) || last || deadline || !self.stops)
            .then(|| features::extract_partial(&force[..n], fs, cfg).ok())
            .flatten();
        Some((e, feat, Some(te)))
    }

    /// When the rule has not fired: for a trace that ends before the window completes,
    /// decides on what the whole of `force` holds (an estimate over every complete bin,
    /// [`StopRule::TraceEnd`]); for a longer one, on its samples up to the window's last
    /// instant ([`StopRule::WindowComplete`]), never on later ones: the decision is never
    /// past the window, and a stream that stops at the window's end decides the same.
    pub fn conclude(
        &mut self,
        map: &Reference,
        force: &[f64],
        accel: Option<&[f64]>,
        fs: f64,
        pressure: f64,
    ) -> Result<(), IdentifyError> {
        if self.decided.is_some() {
            return Ok(());
        }
        let waveform = self.rule.options.estimator == Estimator::Waveform;
        let last = self.instants.as_ref().and_then(|v| v.last().copied());
        // The calibration's path (no stopping) keeps reading the whole trace, as the
        // committed maps' per-bin factors were measured.
        let n = match last {
            Some(l) if self.stops => l.min(force.len()),
            _ => force.len(),
        };
        let ended = last.is_none_or(|l| force.len() < l);
        let got = if waveform && (self.instants.is_none() || force.is_empty()) {
            None
        } else {
            // An estimate even when these samples complete no bin beyond the last estimate's
            // (which the rule did not take): the decision is made on them, then, with the
            // same bins.
            let prior = if self.stops {
                std::mem::take(&mut self.rule.estimates)
            } else {
                Vec::new()
            };
            let got = self.estimate_at(map, force, accel, fs, pressure, n);
            if self.stops {
                self.rule.estimates = prior;
            }
            got?
        };
        if let Some((e, Some(feat), te)) = got {
            let bins = map.features.bins;
            let r = match self.rule.offer(e, bins, true) {
                Some(StopRule::WindowComplete) | None if ended && e.bins < bins => {
                    StopRule::TraceEnd
                }
                Some(r) => r,
                None => StopRule::WindowComplete,
            };
            self.decided = Some((r, feat));
            self.decided_track = te;
        }
        Ok(())
    }

    /// The identification at the decision (its estimate is the answer).
    pub fn identification(
        self,
        map: &Reference,
        pressure: f64,
        pressure_source: super::PressureSource,
    ) -> Result<super::Identification, IdentifyError> {
        let Some((stop, feat)) = self.decided else {
            return Err(IdentifyError::TooShort(format!(
                "the trace ends before {MIN_BINS} bins of the window are complete"
            )));
        };
        let decision = self.rule.decision(stop);
        let rm = map.map;
        let (sol, energy, unc, fit) = match self.decided_track {
            Some(te) => super::track::finish(&te),
            None => finish(map, pressure, &feat)?,
        };
        let mut warnings = Vec::new();
        if pressure_source == super::PressureSource::MapDefault {
            warnings.push(super::assumed_pressure(map));
        }
        if feat.baseline_samples == 0 {
            warnings.push(super::NO_BASELINE.into());
        }
        let boundary = super::Boundary::on_map(rm, sol.mass_kg, sol.velocity_m_s, &mut warnings);
        Ok(super::Identification {
            method: super::Method::ResponseMap,
            map_id: map.id.to_string(),
            mass_kg: sol.mass_kg,
            velocity_m_s: sol.velocity_m_s,
            drop_height_m: crate::rig::drop_height_from_velocity(sol.velocity_m_s),
            energy_j: energy,
            uncertainty: unc,
            residual: sol.residual,
            boundary,
            decision_time_s: decision.time_s,
            onset_s: feat.onset_s,
            initial_gauge_pressure_pa: pressure,
            pressure_source,
            feature_set: Some(features::FeatureSet::Waveform),
            features: feat,
            fit: Some(fit),
            warnings,
            decision: Some(decision),
            chain: None,
            budget: None,
        })
    }
}

/// The pressure an anytime identification assumes and where it comes from; an error when it
/// is outside the map (the anytime decision needs the response map).
pub fn pressure_of(
    input_pressure: Option<f64>,
    map: &Reference,
) -> Result<(f64, super::PressureSource), IdentifyError> {
    let (pressure, source, in_range) = super::pressure_for(input_pressure, map);
    if !in_range {
        let rm = map.map;
        return Err(IdentifyError::NotApplicable(format!(
            "initial_gauge_pressure_pa {pressure} is outside map '{}' ({} to {} Pa): the anytime decision needs the response map",
            map.id,
            rm.pressure.min(),
            rm.pressure.max()
        )));
    }
    Ok((pressure, source))
}

/// The anytime identification of `input`: estimates at the instants of [`instants`] until
/// the stopping rule of `any` holds; the answer is the decided estimate's, with the decision
/// (rule, instant, path) attached. The response map's waveform features only.
pub fn identify<M: super::HasReference + ?Sized>(
    input: &super::TraceInput,
    map: &M,
    any: &AnytimeOptions,
) -> Result<super::Identification, IdentifyError> {
    let map = map.reference();
    input.validate()?;
    any.validate()?;
    let fs = input.sample_rate_hz;
    let (pressure, source) = pressure_of(input.initial_gauge_pressure_pa, &map)?;
    let force = &input.force_n;
    // The full extraction first: its verdicts on the trace (no impact, onset missed) are the
    // batch identifier's; a trace too short for the window still decides on what it has.
    if let Err(e @ (IdentifyError::NoImpact(_) | IdentifyError::OnsetMissed(_))) =
        features::extract(force, fs, map.features)
    {
        return Err(e);
    }
    let mut run = Run::new(*any);
    let accel = input.piston_acceleration_m_s2.as_deref();
    run.advance(&map, force, accel, fs, pressure)?;
    run.conclude(&map, force, accel, fs, pressure)?;
    run.identification(&map, pressure, source)
}

/// When to decide, as an entrance asks for it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum Decide {
    /// At the end of the feature window (the batch default).
    Window,
    /// As early as the stopping rule allows (the stream's default).
    Anytime,
}

/// The anytime settings an entrance's fields ask for: `decide` and the rule's three settings
/// (any of which asks for `anytime`); `default_anytime` when neither says.
pub fn resolve(
    decide: Option<Decide>,
    mass_tolerance: Option<f64>,
    velocity_tolerance: Option<f64>,
    deadline_s: Option<f64>,
    estimator: Option<Estimator>,
    default_anytime: bool,
) -> Result<Option<AnytimeOptions>, InvalidField> {
    let any_setting = mass_tolerance.is_some()
        || velocity_tolerance.is_some()
        || deadline_s.is_some()
        || estimator.is_some();
    let on = match decide {
        Some(Decide::Window) if any_setting => {
            return Err(InvalidField::new(
                "decide",
                "window takes no mass_tolerance, velocity_tolerance, deadline_s or estimator: send decide anytime, or leave them out",
            ))
        }
        Some(Decide::Window) => false,
        Some(Decide::Anytime) => true,
        None => any_setting || default_anytime,
    };
    if !on {
        return Ok(None);
    }
    let d = AnytimeOptions::default();
    let o = AnytimeOptions {
        mass_tolerance: mass_tolerance.unwrap_or(d.mass_tolerance),
        velocity_tolerance: velocity_tolerance.unwrap_or(d.velocity_tolerance),
        deadline_s,
        estimator: estimator.unwrap_or(d.estimator),
    };
    o.validate()?;
    Ok(Some(o))
}
