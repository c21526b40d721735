//! Maps of a calibrated rig: the calibration's covariance in the provenance, and per fitted
//! parameter the features' derivative with respect to its logarithm on the map's grid, so
//! that each answer from the map propagates the calibration's uncertainty cheaply
//! ([`crate::identify::chain::budget`]: one interpolation and a 2 x 2 solve per parameter).
//!
//! The derivative of node n's features Y_n with respect to theta = ln p is a central
//! difference of the map's own simulation, (Y_n(p (1 + h)) - Y_n(p (1 - h))) / ln((1 + h) /
//! (1 - h)), with the step h the parameter's own relative 1-sigma clamped to [0.5%, 20%]: the
//! secant over the range the calibration leaves open (the features bend over it: the tangent,
//! or a forward difference, overstated the mass's spread by 20-30% on the test's rig), and far
//! above the integrator's error control. A channel's gain needs none (its derivative is Y
//! itself). Building the map then costs two more simulations of the grid per fitted rig or
//! chain-dynamics parameter (docs/calibration.md has the figures).

use serde::{Deserialize, Serialize};

use super::build::{build_from_simulation, simulate_nodes, validate_build};
use super::{BuildError, Generation, MapFile, SimulationSpec};
use crate::identify::chain::budget::is_gain;
use crate::identify::chain::CalibrationCovariance;
use crate::identify::features::FeatureConfig;
use crate::identify::response_map::ResponseMap;
use crate::rig::Rig;

/// Smallest and largest finite-difference step (relative).
pub const STEP_RANGE: (f64, f64) = (0.005, 0.2);

/// The features' derivative with respect to ln(parameter) at every node of a map.
#[derive(Debug, Clone, PartialEq)]
pub struct ParameterDerivative {
    /// The parameter's path (as in the calibration).
    pub path: String,
    /// The relative step of the forward difference.
    pub step: f64,
    /// dY/dtheta on the map's grid (same axes and layout as the map; NaN where a feature is
    /// absent at either end of the difference).
    pub map: ResponseMap,
}

/// The derivative's form in the map file: values in the map's `values` layout.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub(super) struct DerivativeDoc {
    pub path: String,
    pub step: f64,
    pub values: Vec<Option<f64>>,
}

/// The relative step for a parameter of relative sigma `rel`.
pub fn step_for(rel: f64) -> f64 {
    if rel.is_finite() {
        rel.clamp(STEP_RANGE.0, STEP_RANGE.1)
    } else {
        STEP_RANGE.1
    }
}

/// The rig and spec with `path` scaled by (1 + h).
fn perturbed(
    rig: &Rig,
    spec: &SimulationSpec,
    path: &str,
    h: f64,
) -> Result<(Rig, SimulationSpec), BuildError> {
    let (mut r, mut s) = (*rig, spec.clone());
    let missing = || {
        BuildError(format!(
            "calibration.parameters: {path} is not a field of the map's rig or of its chain's dynamics"
        ))
    };
    if path.starts_with("chain.") {
        let mut chain = s.chain.as_deref().copied().unwrap_or_default();
        *crate::calibrate::chain_field_mut(&mut chain, path).ok_or_else(missing)? *= 1.0 + h;
        s.chain = Some(Box::new(chain));
    } else {
        *crate::calibrate::field_mut(&mut r, path).ok_or_else(missing)? *= 1.0 + h;
    }
    Ok((r, s))
}

/// Builds the map of a calibrated rig (and chain dynamics in `spec`): the map of
/// [`build_from_simulation`], the calibration's covariance in its provenance, and the
/// derivatives of the module's docs. `progress` is called once per simulated node.
pub fn build_calibrated<P: Fn() + Sync>(
    id: &str,
    description: &str,
    rig: &Rig,
    cfg: &FeatureConfig,
    spec: &SimulationSpec,
    calibration: &CalibrationCovariance,
    progress: P,
) -> Result<MapFile, BuildError> {
    calibration.validate().map_err(BuildError)?;
    validate_build(rig, cfg, spec)?;
    let all: Vec<usize> = (0..spec.scenarios()).collect();
    let mut derivatives = Vec::new();
    let base = build_from_simulation(id, description, rig, cfg, spec, &progress)?;
    for p in calibration.parameters.iter().filter(|p| !is_gain(&p.path)) {
        let h = step_for(p.sigma / p.value);
        let mut ends = Vec::with_capacity(2);
        for sign in [1.0, -1.0] {
            let (r, s) = perturbed(rig, spec, &p.path, sign * h)?;
            validate_build(&r, cfg, &s).map_err(|e| {
                BuildError(format!("{} scaled by {}: {}", p.path, 1.0 + sign * h, e.0))
            })?;
            ends.push(simulate_nodes(&r, cfg, &s, &all, &progress)?);
        }
        let ln = (1.0 + h).ln() - (1.0 - h).ln();
        let d: Vec<f32> = ends[0]
            .iter()
            .flatten()
            .zip(ends[1].iter().flatten())
            .map(|(a, b)| ((a - b) / ln) as f32)
            .collect();
        derivatives.push(ParameterDerivative {
            path: p.path.clone(),
            step: h,
            map: ResponseMap {
                values: d,
                ..base.map.clone()
            },
        });
    }
    let mut map = base;
    if let Generation::Simulation {
        calibration: slot, ..
    } = &mut map.generation
    {
        *slot = Some(calibration.clone());
    }
    map.parameter_derivatives = derivatives;
    map.normalized().map_err(|e| BuildError(e.to_string()))
}

/// Checks a loaded map's calibration and derivatives against each other: every fitted
/// parameter but a gain has its derivative, and nothing else does.
pub(super) fn check(
    calibration: Option<&CalibrationCovariance>,
    derivatives: &[DerivativeDoc],
    expected_len: usize,
) -> Result<(), String> {
    let wanted: Vec<&str> = calibration
        .map(|c| {
            c.parameters
                .iter()
                .map(|p| p.path.as_str())
                .filter(|p| !is_gain(p))
                .collect()
        })
        .unwrap_or_default();
    if let Some(c) = calibration {
        c.validate().map_err(|e| format!("generation.{e}"))?;
    }
    let have: Vec<&str> = derivatives.iter().map(|d| d.path.as_str()).collect();
    if have != wanted {
        return Err(format!(
            "parameter_derivatives: for {have:?}, the calibration in the provenance needs them for {wanted:?} (in its order)"
        ));
    }
    for d in derivatives {
        if !(d.step.is_finite() && d.step >= STEP_RANGE.0 && d.step <= STEP_RANGE.1) {
            return Err(format!(
                "parameter_derivatives[{}].step: accepted {} to {}",
                d.path, STEP_RANGE.0, STEP_RANGE.1
            ));
        }
        if d.values.len() != expected_len || d.values.iter().flatten().any(|v| !v.is_finite()) {
            return Err(format!(
                "parameter_derivatives[{}].values: accepted {expected_len} finite numbers or null",
                d.path
            ));
        }
    }
    Ok(())
}
