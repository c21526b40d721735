//! The uncertainty budget of an answer (issue 22, part 6): the stated 1-sigma of mass and
//! velocity as the quadrature sum of uncorrelated components, GUM-style, each listed.
//!
//! Today's components: the noise (what the identification itself states: the features' noise
//! through the fit, calibrated on held-out impacts) and the declared sensitivity tolerances
//! of the chain. A force gain error e scales every response-map feature by (1 + e) (they are
//! linear in the samples, offset removed), so its sensitivity coefficients are exact to first
//! order from the fit's own Jacobian J and weights W: d(m, v)/de = (J^T W J)^-1 J^T W Y, one
//! 2 x 2 solve with the measured features Y as the right-hand side. Peak-to-peak's mass is a
//! force over an acceleration: its coefficient is the mass for either gain (opposite signs);
//! its velocity, read from the acceleration, is not propagated yet. The components are added
//! to the covariance (the gain's is fully correlated between mass and velocity), so drop
//! height, energy and the correlation follow.

use nalgebra::{Matrix2, Vector2};
use serde::{Deserialize, Serialize};

use super::Chain;
use crate::identify::features::FeatureConfig;
use crate::identify::response_map::{Point, ResponseMap, Sensitivity, Target};
use crate::identify::{Identification, Method};

/// One component of the budget: its 1-sigma contribution to mass and velocity.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct BudgetTerm {
    /// What it comes from: `noise`, `force_sensitivity`, `acceleration_sensitivity`, or
    /// `total` (the quadrature sum, the stated uncertainty).
    pub source: String,
    /// Its 1-sigma on the mass (kg).
    pub mass_kg: f64,
    /// Its 1-sigma on the velocity (m/s).
    pub velocity_m_s: f64,
}

/// The components of the stated uncertainty and their total.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Budget {
    /// The uncorrelated components, added in quadrature.
    pub terms: Vec<BudgetTerm>,
    /// Their quadrature sum: the answer's `uncertainty`.
    pub total: BudgetTerm,
}

/// d(m, v)/de of the response map's answer in `id` for a force gain error e (see the module
/// docs); `None` when the answer is not the response map's or the solve is singular.
pub fn force_gain_coefficients(
    rm: &ResponseMap,
    cfg: &FeatureConfig,
    id: &Identification,
) -> Option<[f64; 2]> {
    let set = id.feature_set?;
    if id.method != Method::ResponseMap {
        return None;
    }
    let idx = set.indices(cfg);
    let y: Vec<f64> = idx.iter().map(|&k| id.features.values[k]).collect();
    if y.iter().any(|v| !v.is_finite()) {
        return None;
    }
    let t = Target::new(&idx, &y, set.common_scale());
    let k = idx.len();
    let mut out = Sensitivity {
        features: vec![0.0; k],
        d_mass: vec![0.0; k],
        d_velocity: vec![0.0; k],
    };
    rm.eval(
        Point {
            pressure_pa: id.initial_gauge_pressure_pa,
            mass_kg: id.mass_kg,
            velocity_m_s: id.velocity_m_s,
        },
        &idx,
        &mut out,
    );
    let (mut a, mut b) = (Matrix2::zeros(), Vector2::zeros());
    for (j, yj) in y.iter().enumerate() {
        let w = 1.0 / (t.scale[j] * t.scale[j]);
        let g = Vector2::new(out.d_mass[j], out.d_velocity[j]);
        a += w * g * g.transpose();
        b += w * g * *yj;
    }
    let s = a.try_inverse()? * b;
    s.iter().all(|v| v.is_finite()).then(|| [s[0], s[1]])
}

/// The covariance an [`Identification`] states, from its sigmas and correlation.
fn covariance(id: &Identification) -> Matrix2<f64> {
    let u = &id.uncertainty;
    let c = u.mass_velocity_correlation * u.mass_kg * u.velocity_m_s;
    Matrix2::new(u.mass_kg.powi(2), c, c, u.velocity_m_s.powi(2))
}

/// Adds the chain's declared sensitivity tolerances to `id`'s uncertainty and lists the
/// budget; nothing when no tolerance is declared.
pub fn add_sensitivities(
    id: &mut Identification,
    chain: &Chain,
    rm: &ResponseMap,
    cfg: &FeatureConfig,
) {
    let (sf, sa) = (
        chain.force.sensitivity_sigma,
        chain.acceleration.sensitivity_sigma,
    );
    if sf == 0.0 && sa == 0.0 {
        return;
    }
    let noise = BudgetTerm {
        source: "noise".into(),
        mass_kg: id.uncertainty.mass_kg,
        velocity_m_s: id.uncertainty.velocity_m_s,
    };
    // (source, tolerance, d(m, v)/de).
    let mut parts: Vec<(&str, f64, [f64; 2])> = Vec::new();
    match id.method {
        Method::PeakToPeak => {
            parts.push(("force_sensitivity", sf, [id.mass_kg, 0.0]));
            parts.push(("acceleration_sensitivity", sa, [-id.mass_kg, 0.0]));
        }
        _ => {
            if let Some(s) = force_gain_coefficients(rm, cfg, id) {
                parts.push(("force_sensitivity", sf, s));
            }
        }
    }
    let mut cov = covariance(id);
    let mut terms = vec![noise];
    for (source, sigma, s) in parts.into_iter().filter(|p| p.1 > 0.0) {
        let d = Vector2::new(s[0], s[1]) * sigma;
        cov += d * d.transpose();
        terms.push(BudgetTerm {
            source: source.into(),
            mass_kg: d[0].abs(),
            velocity_m_s: d[1].abs(),
        });
    }
    let (_, unc) = super::super::energy_and_uncertainty(id.mass_kg, id.velocity_m_s, &cov);
    id.uncertainty = unc;
    id.budget = Some(Budget {
        terms,
        total: BudgetTerm {
            source: "total".into(),
            mass_kg: unc.mass_kg,
            velocity_m_s: unc.velocity_m_s,
        },
    });
}
