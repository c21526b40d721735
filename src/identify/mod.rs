//! Impact identification: from a measured trace, the striking mass and its velocity.
//!
//! - [`features`]: the one extractor (onset, offset, peaks, window integrals).
//! - [`response_map`]: Section 6, features against an interpolated map (Eq. 21-23).
//! - [`peak_to_peak`]: Section 5, impulse between the instants of zero relative velocity
//!   (Eqs. 12-19).
//!
//! [`identify`] runs either method on a validated [`TraceInput`] against a [`Reference`]: what
//! an identification needs of a map (a map file holds one, see `crate::maps`; this room does
//! not depend on that one).

pub mod anytime;
pub mod chain;
pub mod clipping;
pub mod features;
pub mod peak_to_peak;
pub mod plausibility;
pub mod recording;
pub mod response_map;
pub mod stream;
pub mod track;
pub mod waveform_fit;

mod batch;
pub use batch::{identify, identify_with_noise};

use nalgebra::Matrix2;
use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::error::InvalidField;
use crate::rig::Rig;
use crate::rig::GRAVITY_M_S2;
use features::{FeatureSet, Features};
use response_map::{ResponseMap, Solution, Target};

/// Why a trace could not be identified.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum IdentifyError {
    /// A request field is invalid.
    #[error(transparent)]
    Invalid(#[from] InvalidField),
    /// The trace is too short for the features.
    #[error("trace too short: {0}")]
    TooShort(String),
    /// No impact is visible in the force.
    #[error("no impact found: {0}")]
    NoImpact(String),
    /// The recording starts after the impact's onset (no baseline before contact).
    #[error("onset missed: {0}")]
    OnsetMissed(String),
    /// The method does not apply to this trace; the reason says why.
    #[error("method not applicable: {0}")]
    NotApplicable(String),
}

/// Most samples accepted in one trace.
pub const MAX_TRACE_SAMPLES: usize = 1_000_000;
/// Sampling rates accepted (Hz).
pub const TRACE_RATE_RANGE_HZ: (f64, f64) = (1.0e3, 1.0e6);

/// Serde readers for sample arrays that stop at [`MAX_TRACE_SAMPLES`] while parsing (never
/// after), so that a body cannot make the server hold more samples than it accepts.
pub mod samples {
    use serde::de::{Deserializer, Error, SeqAccess, Visitor};

    struct Bounded;

    impl<'de> Visitor<'de> for Bounded {
        type Value = Vec<f64>;

        fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
            write!(
                f,
                "an array of at most {} finite numbers",
                super::MAX_TRACE_SAMPLES
            )
        }

        fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Vec<f64>, A::Error> {
            let mut v = Vec::with_capacity(seq.size_hint().unwrap_or(0).min(1 << 16));
            while let Some(x) = seq.next_element::<f64>()? {
                if v.len() == super::MAX_TRACE_SAMPLES {
                    return Err(A::Error::custom(format!(
                        "more than {} samples, accepted: 32 to {}",
                        super::MAX_TRACE_SAMPLES,
                        super::MAX_TRACE_SAMPLES
                    )));
                }
                v.push(x);
            }
            Ok(v)
        }
    }

    /// A required sample array.
    pub fn required<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<f64>, D::Error> {
        d.deserialize_seq(Bounded)
    }

    struct MaybeBounded;

    impl<'de> Visitor<'de> for MaybeBounded {
        type Value = Option<Vec<f64>>;

        fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
            write!(
                f,
                "null or an array of at most {} finite numbers",
                super::MAX_TRACE_SAMPLES
            )
        }

        fn visit_none<E: Error>(self) -> Result<Self::Value, E> {
            Ok(None)
        }

        fn visit_unit<E: Error>(self) -> Result<Self::Value, E> {
            Ok(None)
        }

        fn visit_some<D: Deserializer<'de>>(self, d: D) -> Result<Self::Value, D::Error> {
            required(d).map(Some)
        }
    }

    /// An optional sample array.
    pub fn optional<'de, D: Deserializer<'de>>(d: D) -> Result<Option<Vec<f64>>, D::Error> {
        d.deserialize_option(MaybeBounded)
    }
}

/// Whether every value is finite, without an early exit so that it vectorises (the index of a
/// bad value is looked for only when there is one).
fn all_finite(x: &[f64]) -> bool {
    x.iter().fold(true, |ok, v| ok & v.is_finite())
}

/// A measured trace as a lab sends it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct TraceInput {
    /// Sampling rate of both channels (Hz).
    pub sample_rate_hz: f64,
    /// Contact force from the sensor on the rod (N), pre-trigger baseline included.
    #[serde(deserialize_with = "samples::required")]
    pub force_n: Vec<f64>,
    /// Piston acceleration (m/s^2), same length; needed by the peak-to-peak method.
    #[serde(
        default,
        skip_serializing_if = "Option::is_none",
        deserialize_with = "samples::optional"
    )]
    pub piston_acceleration_m_s2: Option<Vec<f64>>,
    /// Initial gauge pressure of the lower chamber (Pa); default: the map's rig.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub initial_gauge_pressure_pa: Option<f64>,
}

impl TraceInput {
    /// Checks lengths, rates and finiteness; names the field.
    pub fn validate(&self) -> Result<(), InvalidField> {
        let (lo, hi) = TRACE_RATE_RANGE_HZ;
        if !(self.sample_rate_hz.is_finite() && (lo..=hi).contains(&self.sample_rate_hz)) {
            return Err(InvalidField::new(
                "sample_rate_hz",
                format!("got {}, accepted: [{lo}, {hi}] Hz", self.sample_rate_hz),
            ));
        }
        let n = self.force_n.len();
        if !(32..=MAX_TRACE_SAMPLES).contains(&n) {
            return Err(InvalidField::new(
                "force_n",
                format!("got {n} samples, accepted: 32 to {MAX_TRACE_SAMPLES}"),
            ));
        }
        if !all_finite(&self.force_n) {
            let i = self
                .force_n
                .iter()
                .position(|v| !v.is_finite())
                .unwrap_or(0);
            return Err(InvalidField::new(
                format!("force_n[{i}]"),
                "not a finite number",
            ));
        }
        if let Some(a) = &self.piston_acceleration_m_s2 {
            if a.len() != n {
                return Err(InvalidField::new(
                    "piston_acceleration_m_s2",
                    format!(
                        "got {} samples, accepted: the same number as force_n ({n})",
                        a.len()
                    ),
                ));
            }
            if !all_finite(a) {
                let i = a.iter().position(|v| !v.is_finite()).unwrap_or(0);
                return Err(InvalidField::new(
                    format!("piston_acceleration_m_s2[{i}]"),
                    "not a finite number",
                ));
            }
        }
        if let Some(p) = self.initial_gauge_pressure_pa {
            if !(p.is_finite() && p > -1.0e5 && p <= 1.0e7) {
                return Err(InvalidField::new(
                    "initial_gauge_pressure_pa",
                    format!("got {p}, accepted: (-1e5, 1e7] Pa"),
                ));
            }
        }
        Ok(())
    }
}

/// Which method to use.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum Method {
    /// The response map when the map covers the pressure, else peak-to-peak when the
    /// acceleration is present.
    #[default]
    Auto,
    /// Section 6.
    ResponseMap,
    /// Section 5.
    PeakToPeak,
}

/// Options of one identification.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(default, deny_unknown_fields)]
pub struct Options {
    /// Method.
    pub method: Method,
    /// Features of the response map's objective.
    pub feature_set: FeatureSet,
}

/// One-sigma uncertainties.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Uncertainty {
    /// Of the mass (kg).
    pub mass_kg: f64,
    /// Of the velocity (m/s).
    pub velocity_m_s: f64,
    /// Of the drop height (m).
    pub drop_height_m: f64,
    /// Of the energy (J).
    pub energy_j: f64,
    /// Correlation of the mass and velocity errors, in [-1, 1] (the tilt of the uncertainty
    /// ellipse in the mass x velocity plane).
    pub mass_velocity_correlation: f64,
}

/// Where the answer sits relative to the map's ranges.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Boundary {
    /// At or below the smallest mass of the map.
    pub mass_low: bool,
    /// At or above the largest mass.
    pub mass_high: bool,
    /// At or below the smallest velocity.
    pub velocity_low: bool,
    /// At or above the largest velocity.
    pub velocity_high: bool,
}

impl Boundary {
    /// Where a response-map answer (m, v) sits on `rm`'s ranges; warns when on a side.
    pub(crate) fn on_map(rm: &ResponseMap, m: f64, v: f64, warnings: &mut Vec<String>) -> Boundary {
        let eps_m = 1e-6 * (rm.mass.max() - rm.mass.min());
        let eps_v = 1e-6 * (rm.velocity.max() - rm.velocity.min());
        let b = Boundary {
            mass_low: m <= rm.mass.min() + eps_m,
            mass_high: m >= rm.mass.max() - eps_m,
            velocity_low: v <= rm.velocity.min() + eps_v,
            velocity_high: v >= rm.velocity.max() - eps_v,
        };
        if b.any() {
            warnings.push(
                "the answer sits on the map's boundary: the impact may lie outside the map".into(),
            );
        }
        b
    }

    /// True when any side is touched.
    pub fn any(&self) -> bool {
        self.mass_low || self.mass_high || self.velocity_low || self.velocity_high
    }
}

/// The answer.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Identification {
    /// Method used.
    pub method: Method,
    /// Map used (response map; the calibration's map for peak-to-peak).
    pub map_id: String,
    /// M1 (kg).
    pub mass_kg: f64,
    /// V0 (m/s).
    pub velocity_m_s: f64,
    /// V0^2 / (2 g) (m).
    pub drop_height_m: f64,
    /// M1 V0^2 / 2 (J).
    pub energy_j: f64,
    /// One-sigma uncertainties from the features' local sensitivity and the noise.
    pub uncertainty: Uncertainty,
    /// L of Eq. 21 at the answer (response map); 0 for peak-to-peak.
    pub residual: f64,
    /// Whether the answer is on the map's boundary (or outside it, for peak-to-peak).
    pub boundary: Boundary,
    /// Time into the impact (from onset) at which the features were complete (s).
    pub decision_time_s: f64,
    /// Estimated first contact, from the trace's first sample (s).
    pub onset_s: f64,
    /// Pressure the answer assumes (Pa).
    pub initial_gauge_pressure_pa: f64,
    /// `request` or `map_default`.
    pub pressure_source: PressureSource,
    /// Feature set used (response map).
    pub feature_set: Option<FeatureSet>,
    /// The extractor's reading of the trace.
    pub features: Features,
    /// How well the trace fits the map's rig; `None` when it cannot be assessed (the pressure
    /// is outside the map).
    pub fit: Option<Fit>,
    /// Anything the user should know about this answer.
    pub warnings: Vec<String>,
    /// The anytime decision (which rule fired, when, and the estimates on the way), when the
    /// identification was asked to decide as early as the answer is good enough.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub decision: Option<anytime::Decision>,
    /// What a declared measurement chain made the identification do (the hum removed, the
    /// noise model); absent without a chain.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub chain: Option<chain::ChainReport>,
    /// The uncertainty budget: its components (noise, map, the chain's declared sensitivity
    /// tolerances, a calibrated map's rig and chain) and their total, the stated uncertainty;
    /// every answer of the door lists one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub budget: Option<chain::Budget>,
}

/// What a client can branch on: does the map's rig explain the trace?
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum FitVerdict {
    /// The map explains the trace within the sensor noise and the map's own interpolation.
    Good,
    /// Worse than reference-rig drops usually fit, but not far off: use the answer with care.
    Poor,
    /// No point of the map explains the trace: the rig differs from the map's (calibrate), or
    /// the trace is not an impact of this kind.
    Mismatch,
}

/// Goodness of fit of the trace's features against the map at the answer.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Fit {
    /// Sum over the waveform features of ((measured - map) / sigma)^2 divided by the degrees of
    /// freedom (features - 2), sigma from the baseline noise (and 0.5% of the feature, for the
    /// map's interpolation).
    pub reduced_chi_square: f64,
    /// [`FitVerdict::Good`] up to [`FIT_POOR`], [`FitVerdict::Poor`] up to [`FIT_MISMATCH`],
    /// [`FitVerdict::Mismatch`] above.
    pub verdict: FitVerdict,
}

/// Reduced chi-square above which a fit is poor (see `tests/it/fit_guard.rs` for how the
/// thresholds were set from reference-rig and perturbed-rig drops).
pub const FIT_POOR: f64 = 25.0;
/// Reduced chi-square above which the map does not explain the trace.
pub const FIT_MISMATCH: f64 = 100.0;

impl Fit {
    fn of(reduced_chi_square: f64) -> Fit {
        let verdict = if reduced_chi_square.is_nan() || reduced_chi_square > FIT_MISMATCH {
            FitVerdict::Mismatch
        } else if reduced_chi_square > FIT_POOR {
            FitVerdict::Poor
        } else {
            FitVerdict::Good
        };
        Fit {
            reduced_chi_square,
            verdict,
        }
    }
}

/// The reduced chi-square of the waveform features against the map at its best point (the
/// response-map solve), for any method.
fn assess_fit(
    rm: &response_map::ResponseMap,
    cfg: &features::FeatureConfig,
    pressure: f64,
    feat: &Features,
) -> Option<f64> {
    let set = FeatureSet::Waveform;
    let idx = set.indices(cfg);
    let measured: Vec<f64> = idx.iter().map(|&k| feat.values[k]).collect();
    if measured.iter().any(|v| !v.is_finite()) {
        return None;
    }
    let target = Target::new(&idx, &measured, set.common_scale());
    let (_, sens) = rm.solve_with_sensitivity(pressure, &target)?;
    Some(reduced_chi_square(&idx, &measured, &sens.features, feat))
}

/// sum ((y_measured - y_map) / sigma)^2 / (k - 2), sigma the feature's noise sigma floored at
/// 0.5% of the feature (the map's interpolation and f32 storage).
fn reduced_chi_square(idx: &[usize], measured: &[f64], map: &[f64], feat: &Features) -> f64 {
    let mut chi2 = 0.0;
    for j in 0..idx.len() {
        let sigma = feat.sigmas[idx[j]]
            .max(FIT_MODEL_FLOOR * measured[j].abs())
            .max(1e-12);
        let r = (measured[j] - map[j]) / sigma;
        chi2 += r * r;
    }
    chi2 / (idx.len() as f64 - 2.0).max(1.0)
}

/// Relative floor of a feature's sigma in the fit (interpolation between map nodes).
const FIT_MODEL_FLOOR: f64 = 0.005;

pub(crate) fn energy_and_uncertainty(m: f64, v: f64, cov: &Matrix2<f64>) -> (f64, Uncertainty) {
    let e = 0.5 * m * v * v;
    let (sm2, sv2, cmv) = (cov[(0, 0)].max(0.0), cov[(1, 1)].max(0.0), cov[(0, 1)]);
    let (de_dm, de_dv) = (0.5 * v * v, m * v);
    let se2 = de_dm * de_dm * sm2 + de_dv * de_dv * sv2 + 2.0 * de_dm * de_dv * cmv;
    (
        e,
        Uncertainty {
            mass_kg: sm2.sqrt(),
            velocity_m_s: sv2.sqrt(),
            drop_height_m: v / GRAVITY_M_S2 * sv2.sqrt(),
            energy_j: se2.max(0.0).sqrt(),
            mass_velocity_correlation: {
                let d = (sm2 * sv2).sqrt();
                if d > 0.0 && d.is_finite() && cmv.is_finite() {
                    (cmv / d).clamp(-1.0, 1.0)
                } else {
                    0.0
                }
            },
        },
    )
}

/// The extractor options that bound what a method reads of a trace: the map's for the response
/// map, the map's with the second-peak search window for peak-to-peak and for the `peaks`
/// feature set. A stream must buffer as far as these reach to get the batch answer.
pub fn extraction_config(
    map_cfg: &features::FeatureConfig,
    method: Method,
    set: FeatureSet,
) -> features::FeatureConfig {
    match (method, set) {
        (Method::PeakToPeak, _) | (_, FeatureSet::Peaks) => features::second_peak_config(map_cfg),
        _ => *map_cfg,
    }
}

/// What an identification reads of a map: its id, the rig and extractor options it was made
/// with, the response map (Section 6) and the peak-to-peak calibration (Section 5).
#[derive(Debug, Clone, Copy)]
pub struct Reference<'a> {
    /// The map's id, reported with the answer.
    pub id: &'a str,
    /// The rig the map was made for (its charge is the default pressure).
    pub rig: &'a Rig,
    /// The extractor options the map's features were read with.
    pub features: &'a features::FeatureConfig,
    /// The response map.
    pub map: &'a response_map::ResponseMap,
    /// The time shifts of the peak-to-peak method.
    pub peak_to_peak: &'a peak_to_peak::Calibration,
    /// The calibration of the stated uncertainties, when the map carries one.
    pub uncertainty: Option<&'a UncertaintyCalibration>,
}

/// How a map's stated uncertainties are made honest: measured on held-out impacts when the
/// map was built (`maps::uncertainty`), so that the one-sigma values mean what they say (the
/// 2-sigma interval holds the truth in about 95% of impacts). The noise alone misses the map's
/// interpolation error and, for peak-to-peak, how the noise moves the instants t01 and t11.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct UncertaintyCalibration {
    /// Factors on the response map's noise-derived one-sigma (mass, velocity), per feature set
    /// (waveform, peaks, max_integral).
    pub response_map: [[f64; 2]; 3],
    /// Peak-to-peak relative one-sigma a + b n, n the force noise RMS relative to the first
    /// peak: (a, b) for the mass, then for the velocity.
    pub peak_to_peak: [[f64; 2]; 2],
    /// Correlation of peak-to-peak's mass and velocity errors (for the energy's sigma).
    #[serde(default)]
    pub peak_to_peak_correlation: f64,
    /// Floors (mass, velocity) per feature set, as a fraction of the estimate, added in
    /// quadrature to the factor-scaled sigma: the map's interpolation error, which does not
    /// shrink with the noise (zero, and absent from the file, where the held-out impacts
    /// did not need one; maps made before it existed have none).
    #[serde(default, skip_serializing_if = "no_floor")]
    pub response_map_floor: [[f64; 2]; 3],
    /// Held-out impacts it was measured on.
    pub impacts: usize,
    /// Factors (mass, velocity) on the noise-derived one-sigma of an anytime estimate over
    /// k bins, at index k - 1 ([`anytime`]); empty in maps made before it existed.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub anytime: Vec<[f64; 2]>,
}

fn no_floor(f: &[[f64; 2]; 3]) -> bool {
    f.iter().flatten().all(|v| *v == 0.0)
}

/// What a map's uncertainty calibration does to one answer's noise-derived sigma: the
/// (mass, velocity) `factor` scales it, then `floor` (a fraction of the estimate) is added in
/// quadrature: sigma^2 = (f sigma_F)^2 + (s x)^2.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SigmaScale {
    pub factor: [f64; 2],
    pub floor: [f64; 2],
}

impl SigmaScale {
    /// A factor without a floor.
    pub fn factor(factor: [f64; 2]) -> SigmaScale {
        SigmaScale {
            factor,
            floor: [0.0; 2],
        }
    }
}

impl UncertaintyCalibration {
    /// The factors (mass, velocity) on the noise-derived sigma of a batch answer by `set`.
    pub fn set_factor(&self, set: FeatureSet) -> [f64; 2] {
        self.response_map[Self::set_index(set)]
    }

    /// The factors and floors of a batch answer by `set`.
    pub fn set_scale(&self, set: FeatureSet) -> SigmaScale {
        let i = Self::set_index(set);
        SigmaScale {
            factor: self.response_map[i],
            floor: self.response_map_floor[i],
        }
    }

    fn set_index(set: FeatureSet) -> usize {
        match set {
            FeatureSet::Waveform => 0,
            FeatureSet::Peaks => 1,
            FeatureSet::MaxIntegral => 2,
        }
    }
}

/// Anything that holds a [`Reference`] (a map file does).
pub trait HasReference {
    /// The reference data.
    fn reference(&self) -> Reference<'_>;
}

impl HasReference for Reference<'_> {
    fn reference(&self) -> Reference<'_> {
        *self
    }
}

/// Where the pressure an identification assumes comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum PressureSource {
    /// The request (or the trace's file) gave it.
    Request,
    /// None was given: the map rig's charge.
    MapDefault,
}

/// The pressure an identification assumes (the request's, else the map rig's charge), where
/// it comes from, and whether the map's pressure range holds it.
pub(crate) fn pressure_for(input: Option<f64>, map: &Reference) -> (f64, PressureSource, bool) {
    let (p, source) = match input {
        Some(p) => (p, PressureSource::Request),
        None => (
            map.rig.initial_gauge_pressure_pa,
            PressureSource::MapDefault,
        ),
    };
    let tol = 1e-6 * (1.0 + p.abs());
    let in_range = p >= map.map.pressure.min() - tol && p <= map.map.pressure.max() + tol;
    (p, source, in_range)
}

/// The warning of an answer that assumed the map rig's charge.
pub(crate) fn assumed_pressure(map: &Reference) -> String {
    format!(
        "initial_gauge_pressure_pa not given: assumed the map rig's {} Pa",
        map.rig.initial_gauge_pressure_pa
    )
}

/// The warning of an answer read from a trace without a pre-trigger baseline.
pub(crate) const NO_BASELINE: &str = "no pre-trigger baseline: the force offset is assumed to be 0";

/// The response map's answer for the features `idx` (measured values `measured`) of `feat`:
/// the solution, the map's features there, and the covariance of (mass, velocity):
/// (J^T Sigma^-1 J)^-1, scaled by the reduced chi-square when the residual exceeds what the
/// noise explains, then by the map's calibration factors (mass, velocity) when given.
pub(crate) fn response_map_solution(
    rm: &ResponseMap,
    pressure: f64,
    idx: &[usize],
    measured: &[f64],
    feat: &Features,
    common_scale: bool,
    scale: Option<SigmaScale>,
) -> Result<(Solution, Vec<f64>, Matrix2<f64>), IdentifyError> {
    let target = Target::new(idx, measured, common_scale);
    let (sol, sens) = rm
        .solve_with_sensitivity(pressure, &target)
        .ok_or_else(|| {
            IdentifyError::NotApplicable("the map has no valid node for these features".into())
        })?;
    let k = idx.len();
    let (y, dm, dv) = (&sens.features, &sens.d_mass, &sens.d_velocity);
    let mut fisher = Matrix2::zeros();
    let mut chi2 = 0.0;
    for j in 0..k {
        let sigma = feat.sigmas[idx[j]].max(1e-4 * measured[j].abs()).max(1e-12);
        let g = nalgebra::Vector2::new(dm[j], dv[j]) / sigma;
        fisher += g * g.transpose();
        let r = (measured[j] - y[j]) / sigma;
        chi2 += r * r;
    }
    let dof = (k as f64 - 2.0).max(1.0);
    Ok((
        sol,
        y.clone(),
        stated_covariance(&fisher, chi2 / dof, scale, (sol.mass_kg, sol.velocity_m_s)),
    ))
}

/// The covariance of (mass, velocity) an answer states: the inverse of the Fisher matrix,
/// scaled by the reduced chi-square when the residual exceeds what the noise explains, then
/// by the map's calibration factors (mass, velocity) when given, plus its floors (fractions
/// of the estimate `at`, uncorrelated) on the diagonal.
pub(crate) fn stated_covariance(
    fisher: &Matrix2<f64>,
    reduced_chi_square: f64,
    scale: Option<SigmaScale>,
    at: (f64, f64),
) -> Matrix2<f64> {
    let cov = fisher
        .try_inverse()
        .unwrap_or(Matrix2::from_diagonal_element(f64::INFINITY))
        * reduced_chi_square.max(1.0);
    match scale {
        Some(SigmaScale {
            factor: [fm, fv],
            floor: [sm, sv],
        }) => {
            let d = Matrix2::new(fm, 0.0, 0.0, fv);
            let floor = Matrix2::new((sm * at.0).powi(2), 0.0, 0.0, (sv * at.1).powi(2));
            d * cov * d + floor
        }
        None => cov,
    }
}
