//! Model updating: the rig parameters that make the simulator (seed Eqs. 1-11) reproduce a
//! lab's labelled drops.
//!
//! # Problem
//!
//! Each labelled drop d gives its striking mass M1, its velocity V0 (or drop height, V0 =
//! sqrt(2 g h)), its initial gauge pressure and its measured force F_d(t) (optionally the
//! piston acceleration a_d(t)). For rig parameters p the simulator gives F(t; p, d). The fit
//! minimises
//!
//! ```text
//! chi2(p) = sum_d sum_k ((F_d(t_k) - o_d) - F(t_k - s_d(p); p, d))^2 / sigma_d^2
//!         (+ the same for the acceleration, with its own sigma, when present)
//! ```
//!
//! over the samples of a window after contact (default 40 ms), where o_d is the force offset
//! and sigma_d the baseline noise the feature extractor measures on that drop's pre-trigger,
//! and s_d(p) aligns the two traces at the instant t_ref the extractor finds on each
//! (the rising edge crossing half the first peak, interpolated between samples): so the
//! pre-trigger length and where contact falls between two samples do not matter.
//!
//! # Method
//!
//! Levenberg-Marquardt (Marquardt's diagonal scaling) on theta = ln(p / p_start), clamped to
//! the bounds; the Jacobian by forward finite differences (step 1e-3 in theta), each column a
//! set of independent simulations run in parallel (rayon). Several starts (the given rig and
//! points scattered around it within the bounds); the best minimum wins.
//!
//! # Report
//!
//! At the optimum, C = s^2 (J^T J)^+ with s^2 = chi2 / (N - P) (the covariance of theta,
//! scaled by the residual so that model error widens it); a parameter's 1-sigma is p sqrt(C_jj)
//! (theta is a relative change), the correlation C_ij / sqrt(C_ii C_jj). A parameter is
//! `poorly_determined` when its relative 1-sigma exceeds [`POOR_RELATIVE_SIGMA`], when its
//! correlation with another exceeds [`POOR_CORRELATION`] in magnitude, or when the traces do
//! not depend on it; the reason says which.

use nalgebra::{DMatrix, DVector};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::error::{InvalidField, SimError};
use crate::identify::features::{self, FeatureConfig};
use crate::identify::TraceInput;
use crate::rig::{ContactModel, FrictionModel, Impact, Rig};
use crate::simulate::{self, StopRule, ValveSpec};
use crate::solver::Tolerances;

/// Above this relative 1-sigma a parameter is poorly determined.
pub const POOR_RELATIVE_SIGMA: f64 = 0.1;
/// Above this correlation (in magnitude) with another parameter, poorly determined: the drops
/// then pin down a combination of the two, not each.
pub const POOR_CORRELATION: f64 = 0.99;
/// Most labelled drops in one calibration.
pub const MAX_DROPS: usize = 64;
/// Most fitted parameters.
pub const MAX_PARAMETERS: usize = 10;
/// Most starts.
pub const MAX_STARTS: usize = 8;
/// Most iterations per start.
pub const MAX_ITERATIONS: usize = 200;
/// Most samples in one drop's window (both channels counted once).
pub const MAX_WINDOW_SAMPLES: usize = 100_000;
/// The growing windows of the fit's first stages (s after t_ref); the last stage is the
/// whole window.
const STAGES_S: [f64; 2] = [0.008, 0.02];
/// Forward-difference step in theta = ln(p / p_start).
const FD_STEP: f64 = 1e-3;
/// Tolerances of the calibration's simulations: tighter than the defaults so that the finite
/// differences see the parameters, not the integrator's error control.
const TOLERANCES: Tolerances = Tolerances {
    rtol: 1e-8,
    atol: 1e-8,
    max_step_s: 1e-3,
    max_steps: 2_000_000,
};

/// Rig fields that can be fitted (each a positive number).
pub const FITTABLE: &[&str] = &[
    "piston_mass_kg",
    "bore_diameter_m",
    "rod_diameter_m",
    "upper_dead_length_m",
    "lower_chamber_length_m",
    "contact.stiffness_n_m",
    "contact.damping_n_s_m",
    "contact.exponent",
    "friction.coefficient_n_s_m",
    "friction.force_n",
    "friction.smoothing_velocity_m_s",
    "stop_stiffness_n_m",
    "upper_flow.linear_resistance_pa_s_kg",
    "upper_flow.quadratic_resistance_pa_s2_kg2",
    "valve.discharge_coefficient",
    "heat_capacity_ratio",
];

/// The rig field at `path` (one of [`FITTABLE`]).
pub fn field_mut<'r>(rig: &'r mut Rig, path: &str) -> Option<&'r mut f64> {
    Some(match path {
        "piston_mass_kg" => &mut rig.piston_mass_kg,
        "bore_diameter_m" => &mut rig.bore_diameter_m,
        "rod_diameter_m" => &mut rig.rod_diameter_m,
        "upper_dead_length_m" => &mut rig.upper_dead_length_m,
        "lower_chamber_length_m" => &mut rig.lower_chamber_length_m,
        "contact.stiffness_n_m" => &mut rig.contact.stiffness_n_m,
        "contact.damping_n_s_m" => &mut rig.contact.damping_n_s_m,
        "contact.exponent" => &mut rig.contact.exponent,
        "friction.coefficient_n_s_m" => &mut rig.friction.coefficient_n_s_m,
        "friction.force_n" => &mut rig.friction.force_n,
        "friction.smoothing_velocity_m_s" => &mut rig.friction.smoothing_velocity_m_s,
        "stop_stiffness_n_m" => &mut rig.stop_stiffness_n_m,
        "upper_flow.linear_resistance_pa_s_kg" => &mut rig.upper_flow.linear_resistance_pa_s_kg,
        "upper_flow.quadratic_resistance_pa_s2_kg2" => {
            &mut rig.upper_flow.quadratic_resistance_pa_s2_kg2
        }
        "valve.discharge_coefficient" => &mut rig.valve.discharge_coefficient,
        "heat_capacity_ratio" => &mut rig.heat_capacity_ratio,
        _ => return None,
    })
}

/// The value of the rig field at `path`.
pub fn field(rig: &Rig, path: &str) -> Option<f64> {
    let mut r = *rig;
    field_mut(&mut r, path).map(|v| *v)
}

/// The parameters fitted when none are named: the bumper's stiffness (and damping, unless
/// the bumper is Hertzian), the piston mass and the seal friction of the rig's friction law.
pub fn default_parameters(rig: &Rig) -> Vec<Parameter> {
    let mut out = vec![Parameter::named("contact.stiffness_n_m")];
    if rig.contact.model != ContactModel::Hertz {
        out.push(Parameter::named("contact.damping_n_s_m"));
    }
    out.push(Parameter::named("piston_mass_kg"));
    match rig.friction.model {
        FrictionModel::Viscous => out.push(Parameter::named("friction.coefficient_n_s_m")),
        FrictionModel::Coulomb => out.push(Parameter::named("friction.force_n")),
        FrictionModel::None => {}
    }
    out
}

/// One parameter to fit, with optional bounds (default: a tenth to ten times its start).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct Parameter {
    /// Rig field path, e.g. `contact.stiffness_n_m` (see the accepted list in errors).
    pub path: String,
    /// Lower bound (> 0).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lower: Option<f64>,
    /// Upper bound.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub upper: Option<f64>,
}

impl Parameter {
    /// A parameter with the default bounds.
    pub fn named(path: &str) -> Parameter {
        Parameter {
            path: path.into(),
            lower: None,
            upper: None,
        }
    }

    /// Parses `path` or `path:lower:upper`.
    pub fn parse(s: &str) -> Result<Parameter, InvalidField> {
        let parts: Vec<&str> = s.split(':').collect();
        let num = |t: &str| -> Result<f64, InvalidField> {
            t.trim()
                .parse::<f64>()
                .map_err(|e| InvalidField::new("fit", format!("{s}: {e}")))
        };
        match parts.as_slice() {
            [p] => Ok(Parameter::named(p.trim())),
            [p, lo, hi] => Ok(Parameter {
                path: p.trim().into(),
                lower: Some(num(lo)?),
                upper: Some(num(hi)?),
            }),
            _ => Err(InvalidField::new(
                "fit",
                format!("got '{s}', accepted: PATH or PATH:LOWER:UPPER"),
            )),
        }
    }
}

/// One drop of known mass and velocity, with its measured trace.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct LabelledDrop {
    /// A name for the report (the file name, a test id).
    #[serde(default)]
    pub name: String,
    /// What hit the absorber: mass and velocity or drop height.
    pub impact: Impact,
    /// The recorded trace; its `initial_gauge_pressure_pa` is required.
    pub trace: TraceInput,
}

fn default_window() -> f64 {
    0.04
}

fn default_starts() -> usize {
    3
}

fn default_iterations() -> usize {
    40
}

/// What to calibrate from what.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct CalibrationRequest {
    /// The starting rig; the fields not fitted stay as given (partial JSON takes the
    /// reference rig's defaults).
    #[serde(default)]
    pub rig: Rig,
    /// The labelled drops.
    pub drops: Vec<LabelledDrop>,
    /// Parameters to fit; default: see [`default_parameters`].
    #[serde(default)]
    pub fit: Vec<Parameter>,
    /// Length of the compared window after contact (s).
    #[serde(default = "default_window")]
    pub window_s: f64,
    /// Starts of the optimisation (the given rig is the first).
    #[serde(default = "default_starts")]
    pub starts: usize,
    /// Most Levenberg-Marquardt iterations per start.
    #[serde(default = "default_iterations")]
    pub max_iterations: usize,
}

impl CalibrationRequest {
    /// A request with the default options.
    pub fn new(rig: Rig, drops: Vec<LabelledDrop>) -> CalibrationRequest {
        CalibrationRequest {
            rig,
            drops,
            fit: Vec::new(),
            window_s: default_window(),
            starts: default_starts(),
            max_iterations: default_iterations(),
        }
    }
}

/// One drop of a manifest: a trace file and what is known of the impact.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ManifestDrop {
    /// The trace file (JSON, CSV or UFF 58/58b, by extension), relative to the manifest.
    pub file: String,
    /// Striking mass (kg).
    pub mass_kg: f64,
    /// Velocity at contact (m/s); give this or `drop_height_m`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub velocity_m_s: Option<f64>,
    /// Free-fall drop height (m).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub drop_height_m: Option<f64>,
    /// Initial gauge pressure (Pa); default: the file's, if it has one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub initial_gauge_pressure_pa: Option<f64>,
    /// Sampling rate (Hz), for a CSV file without a time_s column.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sample_rate_hz: Option<f64>,
    /// Name in the report (default: the file name).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub name: Option<String>,
}

/// A lab's description of its labelled drops: which file holds each, with its mass, velocity
/// or height and pressure; optionally the starting rig and the options.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    /// Starting rig (partial JSON takes the reference rig's defaults).
    #[serde(default)]
    pub rig: Option<Rig>,
    /// The drops.
    pub drops: Vec<ManifestDrop>,
    /// Parameters to fit.
    #[serde(default)]
    pub fit: Vec<Parameter>,
    /// Compared window after contact (s).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub window_s: Option<f64>,
    /// Starts of the optimisation.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub starts: Option<usize>,
}

impl Manifest {
    /// Parses a manifest (JSON); errors name the field.
    pub fn from_bytes(bytes: &[u8]) -> Result<Manifest, InvalidField> {
        serde_json::from_slice(bytes).map_err(|e| InvalidField::new("manifest", e.to_string()))
    }

    /// The calibration request, with each drop's trace from `read` (the adapter opens the
    /// files: the library never does).
    pub fn into_request(
        self,
        mut read: impl FnMut(&ManifestDrop) -> Result<TraceInput, InvalidField>,
    ) -> Result<CalibrationRequest, InvalidField> {
        if self.drops.len() > MAX_DROPS {
            return Err(InvalidField::new(
                "drops",
                format!("got {} drops, accepted: 2 to {MAX_DROPS}", self.drops.len()),
            ));
        }
        let mut drops = Vec::with_capacity(self.drops.len());
        for (i, d) in self.drops.iter().enumerate() {
            let mut trace = read(d).map_err(|e| {
                InvalidField::new(format!("drops[{i}].file"), format!("{}: {e}", d.file))
            })?;
            if let Some(p) = d.initial_gauge_pressure_pa {
                trace.initial_gauge_pressure_pa = Some(p);
            }
            drops.push(LabelledDrop {
                name: d.name.clone().unwrap_or_else(|| d.file.clone()),
                impact: Impact {
                    mass_kg: d.mass_kg,
                    velocity_m_s: d.velocity_m_s,
                    drop_height_m: d.drop_height_m,
                },
                trace,
            });
        }
        let mut req = CalibrationRequest::new(self.rig.unwrap_or_default(), drops);
        req.fit = self.fit;
        if let Some(w) = self.window_s {
            req.window_s = w;
        }
        if let Some(n) = self.starts {
            req.starts = n;
        }
        Ok(req)
    }
}

/// Whether the drops pin a parameter down.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum Determination {
    /// Small relative uncertainty, not confounded with another parameter.
    Determined,
    /// See the reason.
    PoorlyDetermined,
}

/// One fitted parameter.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct FittedParameter {
    /// Rig field path.
    pub path: String,
    /// Value in the starting rig.
    pub initial: f64,
    /// Fitted value.
    pub value: f64,
    /// 1-sigma uncertainty (same unit; null when the traces do not depend on it).
    pub sigma: Option<f64>,
    /// sigma / value.
    pub relative_sigma: Option<f64>,
    /// Bounds used.
    pub lower: f64,
    /// Bounds used.
    pub upper: f64,
    /// Whether the value is pinned down.
    pub verdict: Determination,
    /// Why it is poorly determined (large relative sigma, strong correlation, no sensitivity,
    /// at a bound).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub reason: Option<String>,
}

/// How well one drop is reproduced.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct DropReport {
    /// The drop's name.
    pub name: String,
    /// Mass (kg).
    pub mass_kg: f64,
    /// Velocity (m/s).
    pub velocity_m_s: f64,
    /// Initial gauge pressure (Pa).
    pub initial_gauge_pressure_pa: f64,
    /// Compared force samples.
    pub samples: usize,
    /// RMS of measured minus simulated force over the window, at the start (N).
    pub initial_rms_residual_n: f64,
    /// The same at the fitted rig (N).
    pub rms_residual_n: f64,
    /// Baseline noise RMS of the force (N).
    pub noise_rms_n: f64,
    /// rms_residual_n / noise_rms_n: about 1 when the fitted model explains the drop.
    pub residual_to_noise: f64,
    /// Same for the acceleration when the drop has one.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub acceleration_residual_to_noise: Option<f64>,
}

/// One start of the optimisation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct StartReport {
    /// Parameter values it started from.
    pub from: Vec<f64>,
    /// chi2 / (N - P) there.
    pub initial_reduced_chi_square: f64,
    /// chi2 / (N - P) where it ended.
    pub reduced_chi_square: f64,
    /// Iterations taken.
    pub iterations: usize,
}

/// The calibration's answer.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct CalibrationReport {
    /// The fitted rig (the starting rig with the fitted fields replaced).
    pub rig: Rig,
    /// The fitted parameters.
    pub parameters: Vec<FittedParameter>,
    /// Correlation matrix of the parameters, in `parameters` order.
    pub correlation: Vec<Vec<f64>>,
    /// chi2 / (N - P) at the optimum (about 1 when the model explains the drops to their noise).
    pub reduced_chi_square: f64,
    /// Residual samples N.
    pub residuals: usize,
    /// Per drop.
    pub drops: Vec<DropReport>,
    /// Per start; the best is used.
    pub starts: Vec<StartReport>,
    /// Simulations run.
    pub simulations: usize,
    /// What the user should know.
    pub warnings: Vec<String>,
}

/// Why a calibration could not run.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CalibrateError {
    /// A request field is invalid.
    #[error(transparent)]
    Invalid(#[from] InvalidField),
    /// A simulation failed at the starting rig (or was cancelled).
    #[error(transparent)]
    Simulation(#[from] SimError),
}

/// A drop ready for the objective: its measured window and alignment.
struct Prepared {
    name: String,
    mass_kg: f64,
    velocity_m_s: f64,
    pressure_pa: f64,
    fs: f64,
    /// Times (s after the measured t_ref) of the compared samples.
    tau: Vec<f64>,
    /// Offset-free measured force at those samples.
    force: Vec<f64>,
    sigma_f: f64,
    /// Offset-free measured acceleration, when present.
    accel: Option<Vec<f64>>,
    sigma_a: f64,
    /// Simulated duration needed (s after contact).
    duration_s: f64,
}

fn prepare(
    d: &LabelledDrop,
    i: usize,
    window_s: f64,
    cfg: &FeatureConfig,
) -> Result<Prepared, InvalidField> {
    let at = |f: &str| format!("drops[{i}].{f}");
    let (m, v) = d
        .impact
        .resolve()
        .map_err(|e| InvalidField::new(at(&e.field), e.message))?;
    d.trace
        .validate()
        .map_err(|e| InvalidField::new(at(&format!("trace.{}", e.field)), e.message))?;
    let p = d.trace.initial_gauge_pressure_pa.ok_or_else(|| {
        InvalidField::new(
            at("trace.initial_gauge_pressure_pa"),
            "required: a labelled drop needs its initial gauge pressure (Pa)",
        )
    })?;
    let fs = d.trace.sample_rate_hz;
    let f = &d.trace.force_n;
    let feat = features::extract(f, fs, cfg)
        .map_err(|e| InvalidField::new(at("trace.force_n"), e.to_string()))?;
    // Window: up to 5 ms of the recorded baseline (after any padding) before the onset, which
    // pins the force offset, to window_s after it, within the trace.
    let data_start = features::trigger(f).0;
    let k0 = (((feat.onset_s - 5e-3) * fs).floor().max(0.0) as usize).max(data_start);
    let k1 = (((feat.onset_s + window_s) * fs).ceil() as usize).min(f.len() - 1);
    if k1 <= k0 + 16 {
        return Err(InvalidField::new(
            at("trace.force_n"),
            "the trace ends right after the impact's onset",
        ));
    }
    if k1 - k0 > MAX_WINDOW_SAMPLES {
        return Err(InvalidField::new(
            at("trace.sample_rate_hz"),
            format!(
                "window_s * sample_rate_hz gives {} samples, accepted: at most {MAX_WINDOW_SAMPLES}",
                k1 - k0
            ),
        ));
    }
    let tau: Vec<f64> = (k0..=k1)
        .map(|k| k as f64 / fs - feat.reference_s)
        .collect();
    let force: Vec<f64> = f[k0..=k1].iter().map(|x| x - feat.offset_n).collect();
    let peak = force.iter().copied().fold(0.0, f64::max);
    // A clean (simulated) trace has no noise: a floor keeps the weights finite.
    let sigma_f = feat.noise_rms_n.max(1e-4 * peak).max(1e-9);
    let (accel, sigma_a) = match &d.trace.piston_acceleration_m_s2 {
        Some(a) => {
            let base = feat.baseline_samples.min(k0);
            let (off, sd) = if base >= 32 {
                let off = a[..base].iter().sum::<f64>() / base as f64;
                let var = a[..base].iter().map(|x| (x - off) * (x - off)).sum::<f64>()
                    / (base - 1) as f64;
                (off, var.sqrt())
            } else {
                (0.0, features::noise_rms(&a[k0..=k1]))
            };
            let w: Vec<f64> = a[k0..=k1].iter().map(|x| x - off).collect();
            let amax = w.iter().fold(0.0f64, |m, x| m.max(x.abs()));
            (Some(w), sd.max(1e-4 * amax).max(1e-9))
        }
        None => (None, 1.0),
    };
    let duration_s =
        (tau.last().copied().unwrap_or(0.0) + feat.reference_s - feat.onset_s).max(0.0) + 0.01;
    Ok(Prepared {
        name: if d.name.is_empty() {
            format!("drop {i}")
        } else {
            d.name.clone()
        },
        mass_kg: m,
        velocity_m_s: v,
        pressure_pa: p,
        fs,
        tau,
        force,
        sigma_f,
        accel,
        sigma_a,
        duration_s: duration_s.min(simulate::MAX_DURATION_S),
    })
}

/// One drop simulated at a rig: the channels at twice the DAQ's rate, with a 1 ms baseline
/// of zeros before contact (as a DAQ records it; a Kelvin-Voigt bumper's force jumps to c V0
/// at contact).
struct SimTrace {
    fs: f64,
    pre_s: f64,
    force: Vec<f64>,
    accel: Vec<f64>,
    /// Where contact is made (s after the first contact; 0 first): a Kelvin-Voigt force
    /// jumps there.
    contacts: Vec<f64>,
}

impl SimTrace {
    /// Linear interpolation of `x` at `t` seconds after contact.
    fn at(&self, x: &[f64], t: f64) -> f64 {
        // Nothing moves before contact; the force may jump at contact (c V0 of a Kelvin-Voigt
        // bumper), so no sample straddles it.
        if t < 0.0 {
            return 0.0;
        }
        let u = (t + self.pre_s) * self.fs;
        if u <= 0.0 {
            return x[0];
        }
        let i = u.floor() as usize;
        if i + 1 >= x.len() {
            return *x.last().unwrap_or(&0.0);
        }
        let w = u - i as f64;
        // Cubic (Catmull-Rom) between samples i and i + 1, linear where a neighbour is missing
        // or lies across the contact instant.
        let first = (self.pre_s * self.fs).round() as usize;
        if i < first + 1 || i + 2 >= x.len() {
            return x[i] * (1.0 - w) + x[i + 1] * w;
        }
        let (p0, p1, p2, p3) = (x[i - 1], x[i], x[i + 1], x[i + 2]);
        p1 + 0.5
            * w
            * (p2 - p0
                + w * (2.0 * p0 - 5.0 * p1 + 4.0 * p2 - p3 + w * (3.0 * (p1 - p2) + p3 - p0)))
    }

    /// The slope of `x` at `t` (central difference over one sample either side).
    fn slope(&self, x: &[f64], t: f64) -> f64 {
        let h = 1.0 / self.fs;
        if t < 0.0 {
            return 0.0;
        }
        if t < h {
            return (self.at(x, t + h) - self.at(x, t)) / h;
        }
        (self.at(x, t + h) - self.at(x, t - h)) / (2.0 * h)
    }

    /// t_ref (s after contact) as the feature extractor reads it on the simulated force.
    fn reference_s(&self, cfg: &FeatureConfig) -> Result<f64, SimError> {
        let feat =
            features::extract(&self.force, self.fs, cfg).map_err(|e| SimError::Integration {
                t_s: 0.0,
                reason: format!("the simulated trace has no features: {e}"),
            })?;
        Ok(feat.reference_s - self.pre_s)
    }
}

fn simulate_drop(rig: &Rig, d: &Prepared) -> Result<SimTrace, SimError> {
    let mut r = *rig;
    r.initial_gauge_pressure_pa = d.pressure_pa;
    r.validate()?;
    // Twice the DAQ's rate, interpolated by cubics at the shifted times: far below the noise.
    let fs = 2.0 * d.fs;
    let sim = simulate::run(
        &r,
        d.mass_kg,
        d.velocity_m_s,
        &ValveSpec::Closed,
        d.duration_s,
        fs,
        &TOLERANCES,
        StopRule::Duration,
    )?;
    let pre = (1e-3 * fs).round() as usize;
    let padded = |x: &[f64]| -> Vec<f64> {
        let mut v = vec![0.0; pre];
        v.extend_from_slice(x);
        v
    };
    let f = &sim.trace.contact_force_n;
    let contacts = std::iter::once(0.0)
        .chain(
            (1..f.len())
                .filter(|&i| f[i - 1] <= 0.0 && f[i] > 0.0)
                .map(|i| (i as f64 - 0.5) / fs),
        )
        .collect();
    Ok(SimTrace {
        fs,
        pre_s: pre as f64 / fs,
        force: padded(f),
        accel: padded(&sim.trace.piston_acceleration_m_s2),
        contacts,
    })
}

/// The problem. Unknowns: theta = ln(p / p_start) for the rig parameters, then two nuisance
/// parameters per drop: its alignment c_d, the simulated time after contact that corresponds
/// to the measured t_ref (started where the extractor puts t_ref on the simulated trace, so
/// that the objective is smooth in the rig parameters), and a correction o_d to the force
/// offset the baseline gave (its error is common to every sample of the drop, not noise).
struct Problem<'a> {
    rig: Rig,
    paths: Vec<String>,
    start: Vec<f64>,
    lo: Vec<f64>,
    hi: Vec<f64>,
    drops: &'a [Prepared],
    cfg: FeatureConfig,
    n: usize,
    /// The residuals use the samples up to this time after the measured t_ref (the window
    /// grows over the stages of the fit).
    until_s: f64,
    /// Per drop, the measured times (after t_ref) of the simulated contact instants (first
    /// contact and every contact made again after a rebound) when the current iteration
    /// began: the samples within 1.5 DAQ samples of one carry no residual. A Kelvin-Voigt
    /// force jumps there, and a sample crossing the jump as the parameters move would make
    /// the objective discontinuous.
    contact_at: Vec<Vec<f64>>,
    sims: std::sync::atomic::AtomicUsize,
}

impl Problem<'_> {
    /// Compared samples of drop d in the current stage.
    fn used(&self, d: &Prepared) -> usize {
        d.tau.partition_point(|&t| t <= self.until_s)
    }

    /// Whether sample time t of drop k sits at the contact jump (see `contact_at`).
    fn masked(&self, k: usize, t: f64) -> bool {
        let d = &self.drops[k];
        self.contact_at
            .get(k)
            .is_some_and(|v| v.iter().any(|&c| (t - c).abs() <= 1.5 / d.fs))
    }

    /// Fixes the mask from the simulations and alignments at x.
    fn set_mask(&mut self, x: &[f64], sims: &[SimTrace]) {
        let p = self.p();
        self.contact_at = sims
            .iter()
            .enumerate()
            .map(|(k, s)| s.contacts.iter().map(|t| t - x[p + k]).collect())
            .collect();
    }

    fn p(&self) -> usize {
        self.paths.len()
    }

    fn rig_at(&self, theta: &[f64]) -> Rig {
        let mut r = self.rig;
        for (j, path) in self.paths.iter().enumerate() {
            if let Some(v) = field_mut(&mut r, path) {
                *v = self.start[j] * theta[j].exp();
            }
        }
        r
    }

    fn clamp(&self, x: &mut [f64]) {
        let p = self.p();
        for (j, v) in x.iter_mut().enumerate().take(p) {
            *v = v.clamp(self.lo[j], self.hi[j]);
        }
        let nd = self.drops.len();
        for (k, d) in self.drops.iter().enumerate() {
            x[p + k] = x[p + k].clamp(0.0, d.duration_s);
            x[p + nd + k] = x[p + nd + k].clamp(-100.0 * d.sigma_f, 100.0 * d.sigma_f);
        }
    }

    fn simulate_all(&self, rig: &Rig) -> Result<Vec<SimTrace>, SimError> {
        self.sims
            .fetch_add(self.drops.len(), std::sync::atomic::Ordering::Relaxed);
        // Each worker joins the caller's cancellation scope (it is per thread).
        let token = crate::cancel::current();
        self.drops
            .par_iter()
            .map(|d| crate::cancel::scope(token.as_ref(), || simulate_drop(rig, d)))
            .collect()
    }

    /// Where each drop's t_ref falls on its simulation at theta: the starting alignments.
    fn alignments(&self, theta: &[f64]) -> Result<Vec<f64>, SimError> {
        self.simulate_all(&self.rig_at(theta))?
            .iter()
            .map(|s| s.reference_s(&self.cfg))
            .collect()
    }

    /// Weighted residuals of every drop, given the simulations and the alignments.
    fn residuals_of(&self, sims: &[SimTrace], nuisance: &[f64]) -> Vec<f64> {
        let nd = self.drops.len();
        let (c, o) = nuisance.split_at(nd);
        let mut out = Vec::with_capacity(self.n);
        for (k, (((d, s), &ck), &ok)) in self.drops.iter().zip(sims).zip(c).zip(o).enumerate() {
            let u = self.used(d);
            out.extend(d.tau[..u].iter().zip(&d.force).map(|(&t, m)| {
                if self.masked(k, t) {
                    0.0
                } else {
                    (m - ok - s.at(&s.force, t + ck)) / d.sigma_f
                }
            }));
            if let Some(a) = &d.accel {
                out.extend(d.tau[..u].iter().zip(a).map(|(&t, m)| {
                    if self.masked(k, t) {
                        0.0
                    } else {
                        (m - s.at(&s.accel, t + ck)) / d.sigma_a
                    }
                }));
            }
        }
        out
    }

    /// All weighted residuals at x = (theta, c).
    fn residuals(&self, x: &[f64]) -> Result<(Vec<f64>, Vec<SimTrace>), SimError> {
        let p = self.p();
        let sims = self.simulate_all(&self.rig_at(&x[..p]))?;
        Ok((self.residuals_of(&sims, &x[p..]), sims))
    }

    /// The Jacobian at x: forward differences for the rig parameters (every column's
    /// simulations in parallel), the alignments' columns from the simulated slopes.
    fn jacobian(
        &self,
        x: &[f64],
        r0: &[f64],
        sims0: &[SimTrace],
    ) -> Result<DMatrix<f64>, SimError> {
        let p = self.p();
        let nd = self.drops.len();
        let token = crate::cancel::current();
        let cols: Result<Vec<(usize, Vec<f64>, f64)>, SimError> = (0..p)
            .into_par_iter()
            .map(|j| {
                crate::cancel::scope(token.as_ref(), || {
                    let mut t = x.to_vec();
                    // Step inward at the upper bound so the probe stays inside.
                    let step = if t[j] + FD_STEP > self.hi[j] {
                        -FD_STEP
                    } else {
                        FD_STEP
                    };
                    t[j] += step;
                    let (r, _) = self.residuals(&t)?;
                    Ok((j, r, step))
                })
            })
            .collect();
        let mut jm = DMatrix::zeros(r0.len(), p + 2 * nd);
        for (j, r, step) in cols? {
            for i in 0..r0.len() {
                jm[(i, j)] = (r[i] - r0[i]) / step;
            }
        }
        let mut row = 0;
        for (k, (d, s)) in self.drops.iter().zip(sims0).enumerate() {
            let ck = x[p + k];
            let u = self.used(d);
            for &t in &d.tau[..u] {
                if !self.masked(k, t) {
                    jm[(row, p + k)] = -s.slope(&s.force, t + ck) / d.sigma_f;
                    jm[(row, p + nd + k)] = -1.0 / d.sigma_f;
                }
                row += 1;
            }
            if d.accel.is_some() {
                for &t in &d.tau[..u] {
                    if !self.masked(k, t) {
                        jm[(row, p + k)] = -s.slope(&s.accel, t + ck) / d.sigma_a;
                    }
                    row += 1;
                }
            }
        }
        Ok(jm)
    }
}

/// Jacobi scaling of a normal matrix A: D = diag(A)^-1/2 (0 where the diagonal is 0) and
/// D A D, whose diagonal is 1 (the unknowns span many orders of magnitude).
fn jacobi(a: &DMatrix<f64>) -> (Vec<f64>, DMatrix<f64>) {
    let q = a.nrows();
    let d: Vec<f64> = (0..q)
        .map(|k| {
            let v = a[(k, k)];
            if v > 0.0 {
                1.0 / v.sqrt()
            } else {
                0.0
            }
        })
        .collect();
    let mut scaled = a.clone();
    for i in 0..q {
        for k in 0..q {
            scaled[(i, k)] *= d[i] * d[k];
        }
    }
    (d, scaled)
}

fn chi2(r: &[f64]) -> f64 {
    r.iter().map(|x| x * x).sum()
}

struct Minimum {
    x: Vec<f64>,
    r: Vec<f64>,
    sims: Vec<SimTrace>,
    chi2: f64,
    iterations: usize,
}

/// Levenberg-Marquardt from x0 = (theta, c).
fn levenberg_marquardt(
    pb: &mut Problem,
    x0: Vec<f64>,
    max_iter: usize,
) -> Result<Minimum, SimError> {
    let q = x0.len();
    let mut x = x0;
    let (_, mut sims) = pb.residuals(&x)?;
    let mut r;
    let mut c;
    let mut lambda = 1e-3;
    let mut it = 0;
    loop {
        // The mask of this iteration (see `Problem::contact_at`): every comparison within
        // the iteration uses it.
        pb.set_mask(&x, &sims);
        r = pb.residuals_of(&sims, &x[pb.p()..]);
        c = chi2(&r);
        if it >= max_iter {
            break;
        }
        it += 1;
        let j = pb.jacobian(&x, &r, &sims)?;
        let a = j.transpose() * &j;
        let g = j.transpose() * DVector::from_column_slice(&r);
        // Jacobi scaling: the unknowns span many orders of magnitude (relative rig changes,
        // alignments in seconds, offsets in newtons), so the damped normal equations are
        // solved as (D A D + lambda I) z = -D g with D = diag(A)^-1/2, delta = D z
        // (Marquardt's scaling, well conditioned for the Cholesky factorisation).
        let (dscale, scaled) = jacobi(&a);
        let sg = DVector::from_iterator(q, (0..q).map(|k| -g[k] * dscale[k]));
        let mut improved = false;
        let mut converged = false;
        for _ in 0..16 {
            let mut m = scaled.clone();
            for k in 0..q {
                m[(k, k)] += lambda + if dscale[k] == 0.0 { 1.0 } else { 0.0 };
            }
            let Some(z) = m.cholesky().map(|ch| ch.solve(&sg)) else {
                lambda *= 10.0;
                continue;
            };
            let delta: Vec<f64> = (0..q).map(|k| z[k] * dscale[k]).collect();
            let mut trial: Vec<f64> = x.iter().zip(delta.iter()).map(|(t, d)| t + d).collect();
            pb.clamp(&mut trial);
            let moved = trial[..pb.p()]
                .iter()
                .zip(&x)
                .fold(0.0f64, |m, (a, b)| m.max((a - b).abs()));
            // A rig the simulator rejects is a failed step.
            match pb.residuals(&trial) {
                Ok((rt, st)) if chi2(&rt) <= c => {
                    let ct = chi2(&rt);
                    let rel = (c - ct) / c.max(1e-300);
                    x = trial;
                    r = rt;
                    sims = st;
                    c = ct;
                    lambda = (lambda / 3.0).max(1e-9);
                    improved = true;
                    converged = rel < 1e-8 && moved < 1e-5;
                    break;
                }
                Err(SimError::Cancelled { t_s }) => return Err(SimError::Cancelled { t_s }),
                _ => lambda *= 4.0,
            }
            if lambda > 1e12 {
                break;
            }
        }
        if !improved || converged {
            break;
        }
    }
    Ok(Minimum {
        x,
        r,
        sims,
        chi2: c,
        iterations: it,
    })
}

/// Start points: the given rig, then points at +-ln 1.6 from it in alternating directions,
/// clamped to the bounds.
fn start_points(p: usize, n: usize, lo: &[f64], hi: &[f64]) -> Vec<Vec<f64>> {
    let d = 1.6f64.ln();
    (0..n)
        .map(|s| {
            (0..p)
                .map(|j| {
                    if s == 0 {
                        0.0
                    } else {
                        let sign = if (j + s) % 2 == 0 { 1.0 } else { -1.0 };
                        let mag = d * (1.0 + 0.5 * ((s - 1) / 2) as f64);
                        (sign * mag).clamp(lo[j], hi[j])
                    }
                })
                .collect()
        })
        .collect()
}

/// Validates the request and returns the parameters with their bounds.
fn check(req: &CalibrationRequest) -> Result<Vec<(String, f64, f64, f64)>, InvalidField> {
    req.rig
        .validate()
        .map_err(|e| InvalidField::new(format!("rig.{}", e.field), e.message))?;
    if req.drops.len() < 2 || req.drops.len() > MAX_DROPS {
        return Err(InvalidField::new(
            "drops",
            format!("got {} drops, accepted: 2 to {MAX_DROPS}", req.drops.len()),
        ));
    }
    if !(req.window_s.is_finite() && (0.005..=0.5).contains(&req.window_s)) {
        return Err(InvalidField::new(
            "window_s",
            format!("got {}, accepted: [0.005, 0.5] s", req.window_s),
        ));
    }
    if req.starts == 0 || req.starts > MAX_STARTS {
        return Err(InvalidField::new(
            "starts",
            format!("got {}, accepted: 1 to {MAX_STARTS}", req.starts),
        ));
    }
    if req.max_iterations == 0 || req.max_iterations > MAX_ITERATIONS {
        return Err(InvalidField::new(
            "max_iterations",
            format!(
                "got {}, accepted: 1 to {MAX_ITERATIONS}",
                req.max_iterations
            ),
        ));
    }
    let fit = if req.fit.is_empty() {
        default_parameters(&req.rig)
    } else {
        req.fit.clone()
    };
    if fit.len() > MAX_PARAMETERS {
        return Err(InvalidField::new(
            "fit",
            format!(
                "got {} parameters, accepted: 1 to {MAX_PARAMETERS}",
                fit.len()
            ),
        ));
    }
    let mut out: Vec<(String, f64, f64, f64)> = Vec::new();
    for (j, p) in fit.iter().enumerate() {
        let at = |f: &str| format!("fit[{j}]{f}");
        let Some(v) = field(&req.rig, &p.path) else {
            return Err(InvalidField::new(
                at(".path"),
                format!("got '{}', accepted: {}", p.path, FITTABLE.join(", ")),
            ));
        };
        if out.iter().any(|(q, ..)| q == &p.path) {
            return Err(InvalidField::new(at(".path"), "named twice"));
        }
        if !(v.is_finite() && v > 0.0) {
            return Err(InvalidField::new(
                at(".path"),
                format!(
                    "{} is {v} in the starting rig; a fitted parameter starts from a positive value",
                    p.path
                ),
            ));
        }
        let lo = p.lower.unwrap_or(v / 10.0);
        let hi = p.upper.unwrap_or(v * 10.0);
        if !(lo.is_finite() && lo > 0.0) {
            return Err(InvalidField::new(
                at(".lower"),
                format!("got {lo}, accepted: a positive number"),
            ));
        }
        if !(hi.is_finite() && hi > lo && lo <= v && v <= hi) {
            return Err(InvalidField::new(
                at(".upper"),
                format!(
                    "got [{lo}, {hi}], accepted: lower < upper with the starting value {v} inside"
                ),
            ));
        }
        out.push((p.path.clone(), v, lo, hi));
    }
    Ok(out)
}

/// Fits the rig to the labelled drops. Pure: no files, no clock; simulations in parallel on
/// the current rayon pool; stops when the current cancellation scope is cancelled.
pub fn calibrate(req: &CalibrationRequest) -> Result<CalibrationReport, CalibrateError> {
    let params = check(req)?;
    let cfg = FeatureConfig::default();
    let drops: Vec<Prepared> = req
        .drops
        .iter()
        .enumerate()
        .map(|(i, d)| prepare(d, i, req.window_s, &cfg))
        .collect::<Result<_, _>>()?;
    let n: usize = drops
        .iter()
        .map(|d| d.tau.len() * if d.accel.is_some() { 2 } else { 1 })
        .sum();
    let p = params.len();
    let mut pb = Problem {
        rig: req.rig,
        paths: params.iter().map(|x| x.0.clone()).collect(),
        start: params.iter().map(|x| x.1).collect(),
        lo: params.iter().map(|x| (x.2 / x.1).ln()).collect(),
        hi: params.iter().map(|x| (x.3 / x.1).ln()).collect(),
        drops: &drops,
        cfg,
        n,
        until_s: f64::INFINITY,
        contact_at: Vec::new(),
        sims: Default::default(),
    };
    let nd = drops.len();
    let dof = (pb.n.saturating_sub(p + 2 * nd)).max(1) as f64;
    let r_start = {
        let theta = vec![0.0; p];
        let mut x = theta.clone();
        x.extend(pb.alignments(&theta)?);
        x.extend(vec![0.0; nd]);
        let (_, sims) = pb.residuals(&x)?;
        pb.set_mask(&x, &sims);
        pb.residuals_of(&sims, &x[p..])
    };
    let mut best: Option<Minimum> = None;
    let mut starts = Vec::new();
    for theta0 in start_points(p, req.starts, &pb.lo, &pb.hi) {
        let from: Vec<f64> = theta0
            .iter()
            .zip(&pb.start)
            .map(|(t, s)| s * t.exp())
            .collect();
        let mut run = || -> Result<(f64, Minimum), SimError> {
            let mut x0 = theta0.clone();
            x0.extend(pb.alignments(&theta0)?);
            x0.extend(vec![0.0; nd]);
            pb.until_s = f64::INFINITY;
            let c0 = chi2(&pb.residuals(&x0)?.0);
            // The window grows over three stages (the first contact, then half, then all of
            // it): the phase of the later oscillations is what makes a long window's
            // objective rugged far from the optimum.
            let mut iterations = 0;
            let mut x = x0;
            for until in STAGES_S {
                pb.until_s = until.min(req.window_s);
                let m = levenberg_marquardt(&mut pb, x, req.max_iterations)?;
                iterations += m.iterations;
                x = m.x;
            }
            pb.until_s = f64::INFINITY;
            let mut m = levenberg_marquardt(&mut pb, x, req.max_iterations)?;
            m.iterations += iterations;
            Ok((c0, m))
        };
        let (c0, m) = match run() {
            Ok(v) => v,
            Err(SimError::Cancelled { t_s }) => return Err(SimError::Cancelled { t_s }.into()),
            // A start the simulator cannot run from is skipped (the first always runs: it
            // was checked above).
            Err(_) => continue,
        };
        starts.push(StartReport {
            from,
            initial_reduced_chi_square: c0 / dof,
            reduced_chi_square: m.chi2 / dof,
            iterations: m.iterations,
        });
        if best.as_ref().is_none_or(|b| m.chi2 < b.chi2) {
            best = Some(m);
        }
    }
    let best = best.ok_or_else(|| SimError::Integration {
        t_s: 0.0,
        reason: "no start could be simulated".into(),
    })?;
    // The best start's own mask, for its residuals and Jacobian.
    pb.set_mask(&best.x, &best.sims);
    let (r_best, sims_best) = pb.residuals(&best.x)?;
    let best = Minimum {
        chi2: chi2(&r_best),
        r: r_best,
        sims: sims_best,
        ..best
    };
    let s2 = best.chi2 / dof;
    let jfull = pb.jacobian(&best.x, &best.r, &best.sims)?;
    let afull = jfull.transpose() * &jfull;
    // Pseudo-inverse of the Jacobi-scaled normal matrix (the unknowns span many orders of
    // magnitude): a direction the traces do not see has no finite variance. The rig block of
    // the inverse marginalises the alignments and offsets.
    let q = p + 2 * nd;
    let (dscale, scaled) = jacobi(&afull);
    let mut covfull = scaled
        .svd(true, true)
        .pseudo_inverse(1e-12)
        .unwrap_or_else(|_| DMatrix::zeros(q, q))
        * s2;
    for i in 0..q {
        for k in 0..q {
            covfull[(i, k)] *= dscale[i] * dscale[k];
        }
    }
    let cov = covfull.view((0, 0), (p, p)).into_owned();
    let smax = afull.diagonal().max().max(1e-300);
    let blind: Vec<bool> = (0..p).map(|k| afull[(k, k)] <= 1e-12 * smax).collect();
    let theta_best = best.x[..p].to_vec();
    let rig = pb.rig_at(&theta_best);
    let mut correlation = vec![vec![0.0; p]; p];
    for i in 0..p {
        for k in 0..p {
            let d = (cov[(i, i)] * cov[(k, k)]).sqrt();
            correlation[i][k] = if i == k {
                1.0
            } else if d > 0.0 && !blind[i] && !blind[k] {
                cov[(i, k)] / d
            } else {
                0.0
            };
        }
    }
    let mut parameters = Vec::new();
    for (k, (path, initial, lo, hi)) in params.iter().enumerate() {
        let value = pb.start[k] * theta_best[k].exp();
        let rel = (!blind[k]).then(|| cov[(k, k)].max(0.0).sqrt());
        let mut reasons = Vec::new();
        match rel {
            None => reasons.push("the traces do not depend on it".to_string()),
            Some(r) if r > POOR_RELATIVE_SIGMA => reasons.push(format!(
                "relative 1-sigma {:.0}% exceeds {:.0}%",
                100.0 * r,
                100.0 * POOR_RELATIVE_SIGMA
            )),
            _ => {}
        }
        for (i, other) in params.iter().enumerate() {
            if i != k && correlation[k][i].abs() > POOR_CORRELATION {
                reasons.push(format!(
                    "correlated {:.3} with {}",
                    correlation[k][i], other.0
                ));
            }
        }
        let at_bound =
            (theta_best[k] - pb.lo[k]).abs() < 1e-6 || (theta_best[k] - pb.hi[k]).abs() < 1e-6;
        if at_bound {
            reasons.push(format!("at its bound [{lo}, {hi}]"));
        }
        parameters.push(FittedParameter {
            path: path.clone(),
            initial: *initial,
            value,
            sigma: rel.map(|r| r * value),
            relative_sigma: rel,
            lower: *lo,
            upper: *hi,
            verdict: if reasons.is_empty() {
                Determination::Determined
            } else {
                Determination::PoorlyDetermined
            },
            reason: (!reasons.is_empty()).then(|| reasons.join("; ")),
        });
    }
    // Per-drop residuals, at the start and at the optimum.
    let mut drop_reports = Vec::new();
    let mut off = 0;
    let mut warnings = Vec::new();
    for d in &drops {
        let nf = d.tau.len();
        let rms = |r: &[f64]| (chi2(r) / r.len().max(1) as f64).sqrt();
        let rf = rms(&best.r[off..off + nf]);
        let rf0 = rms(&r_start[off..off + nf]);
        let ra = d
            .accel
            .as_ref()
            .map(|_| rms(&best.r[off + nf..off + 2 * nf]));
        off += nf * if d.accel.is_some() { 2 } else { 1 };
        if rf > 3.0 {
            warnings.push(format!(
                "{}: the fitted model leaves {:.1} times the noise: check its mass, velocity and pressure, or fit more parameters",
                d.name, rf
            ));
        }
        drop_reports.push(DropReport {
            name: d.name.clone(),
            mass_kg: d.mass_kg,
            velocity_m_s: d.velocity_m_s,
            initial_gauge_pressure_pa: d.pressure_pa,
            samples: nf,
            initial_rms_residual_n: rf0 * d.sigma_f,
            rms_residual_n: rf * d.sigma_f,
            noise_rms_n: d.sigma_f,
            residual_to_noise: rf,
            acceleration_residual_to_noise: ra,
        });
    }
    let pressures: Vec<f64> = {
        let mut v: Vec<f64> = drops.iter().map(|d| d.pressure_pa).collect();
        v.sort_by(f64::total_cmp);
        v.dedup_by(|a, b| (*a - *b).abs() <= 1e-6 * b.abs().max(1.0));
        v
    };
    if pressures.len() < 2 {
        warnings.push(
            "all drops share one initial pressure: the pneumatic parameters and the rest are hard to tell apart; drop at 2-4 pressures".into(),
        );
    }
    if parameters
        .iter()
        .any(|p| p.verdict == Determination::PoorlyDetermined)
    {
        warnings.push(
            "some parameters are poorly determined (see their reason): fix them at known values, or add drops that excite them (other masses, heights, pressures)".into(),
        );
    }
    Ok(CalibrationReport {
        rig,
        parameters,
        correlation,
        reduced_chi_square: s2,
        residuals: pb.n,
        drops: drop_reports,
        starts,
        simulations: pb.sims.load(std::sync::atomic::Ordering::Relaxed),
        warnings,
    })
}

/// Measured and simulated force of one drop, on the measured samples (ms after the
/// measured onset), for the overlay plot.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Overlay {
    /// The drop's name.
    pub name: String,
    /// Time (ms after the measured t_ref).
    pub time_ms: Vec<f64>,
    /// Measured force, offset removed (N).
    pub measured_n: Vec<f64>,
    /// Simulated force at the rig (N).
    pub simulated_n: Vec<f64>,
}

/// The overlays of every drop of `req` at `rig` (for example the fitted one), each aligned
/// as the calibration aligns it (the best shift for that rig).
pub fn overlays(req: &CalibrationRequest, rig: &Rig) -> Result<Vec<Overlay>, CalibrateError> {
    let cfg = FeatureConfig::default();
    req.drops
        .iter()
        .enumerate()
        .map(|(i, d)| {
            let p = prepare(d, i, req.window_s, &cfg)?;
            let s = simulate_drop(rig, &p)?;
            let mut c = s.reference_s(&cfg)?;
            // Gauss-Newton on the one alignment (the calibration's own nuisance parameter).
            for _ in 0..8 {
                let (mut num, mut den) = (0.0, 0.0);
                for (&t, m) in p.tau.iter().zip(&p.force) {
                    let g = s.slope(&s.force, t + c);
                    num += (m - s.at(&s.force, t + c)) * g;
                    den += g * g;
                }
                if den <= 0.0 {
                    break;
                }
                c = (c + num / den).clamp(0.0, p.duration_s);
            }
            Ok(Overlay {
                name: p.name.clone(),
                time_ms: p.tau.iter().map(|t| t * 1e3).collect(),
                measured_n: p.force.clone(),
                simulated_n: p.tau.iter().map(|&t| s.at(&s.force, t + c)).collect(),
            })
        })
        .collect()
}
