//! What a calibration answers ([`CalibrationReport`]: the fitted parameters with their
//! uncertainty and verdict, the per-drop residuals, the starts) and the overlays of measured
//! and simulated force for the plot.

use serde::{Deserialize, Serialize};

use super::problem::{prepare, simulate_drop};
use super::CalibrationRequest;
use crate::error::{InvalidField, SimError};
use crate::identify::chain::Chain;
use crate::identify::features::FeatureConfig;
use crate::rig::Rig;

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
    /// The fitted measurement chain (the request's with the fitted `chain.` fields replaced;
    /// absent: the ideal chain).
    #[serde(default, skip_serializing_if = "Chain::is_ideal")]
    pub chain: Chain,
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

/// The overlays of every drop of `req` at `rig` and `chain` (for example the fitted ones),
/// each aligned as the calibration aligns it (the best shift for that rig).
pub fn overlays(
    req: &CalibrationRequest,
    rig: &Rig,
    chain: &Chain,
) -> Result<Vec<Overlay>, CalibrateError> {
    let model = super::Model {
        rig: *rig,
        chain: *chain,
    };
    let cfg = FeatureConfig::default();
    req.drops
        .iter()
        .enumerate()
        .map(|(i, d)| {
            let p = prepare(d, i, req.window_s, &cfg)?;
            let s = simulate_drop(&model, &p)?;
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
