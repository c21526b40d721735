//! What a calibration is asked: the labelled drops ([`LabelledDrop`], or a lab's
//! [`Manifest`] of files), the parameters to fit ([`Parameter`]) and the options
//! ([`CalibrationRequest`]), and their validation.

use serde::{Deserialize, Serialize};

use super::{
    default_parameters, model_field, Model, FITTABLE, FITTABLE_CHAIN, MAX_DROPS, MAX_ITERATIONS,
    MAX_PARAMETERS, MAX_STARTS,
};
use crate::error::InvalidField;
use crate::identify::chain::Chain;
use crate::identify::TraceInput;
use crate::rig::{Impact, Rig};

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
    /// The measurement chain the drops were recorded through (default: the ideal chain). Its
    /// links are simulated with the rig; a `chain.` field in `fit` is fitted like a rig field
    /// (the link must be declared here: its kind and order stay as given).
    #[serde(default, skip_serializing_if = "Chain::is_ideal")]
    pub chain: Chain,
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
            chain: Chain::default(),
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
    /// The measurement chain the drops were recorded through (see
    /// [`CalibrationRequest::chain`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub chain: Option<Chain>,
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
        req.chain = self.chain.unwrap_or_default();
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

/// Validates the request and returns the parameters with their bounds.
pub(super) fn check(
    req: &CalibrationRequest,
) -> Result<Vec<(String, f64, f64, f64)>, InvalidField> {
    req.rig
        .validate()
        .map_err(|e| InvalidField::new(format!("rig.{}", e.field), e.message))?;
    req.chain.validate()?;
    let model = Model {
        rig: req.rig,
        chain: req.chain,
    };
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
        let Some(v) = model_field(&model, &p.path) else {
            let declared = if FITTABLE_CHAIN.contains(&p.path.as_str()) {
                " (a chain link's field needs the link declared in `chain`)"
            } else {
                ""
            };
            return Err(InvalidField::new(
                at(".path"),
                format!(
                    "got '{}'{declared}, accepted: {}, {}",
                    p.path,
                    FITTABLE.join(", "),
                    FITTABLE_CHAIN.join(", ")
                ),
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
