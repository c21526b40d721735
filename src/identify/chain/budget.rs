//! The uncertainty budget of an answer (issue 22, part 6): the stated 1-sigma of mass and
//! velocity as the quadrature sum of uncorrelated components, GUM-style, each listed.
//!
//! The components, each a source of error with its own 1-sigma on (mass, velocity):
//!
//! - `noise`: the features' measured baseline noise through the fit (the Fisher information
//!   of Eq. 21's features, widened by the reduced chi-square when the residual exceeds it).
//!   The baseline is read through the same converter as the impact, so its noise estimate
//!   already holds the quantisation's (LSB^2 / 12 once the noise spans a code or more):
//!   `chain.daq.bits` and the range add no term of their own (no double counting).
//! - `map`: what the map's calibration factor (measured on held-out impacts at map build,
//!   [`crate::maps::uncertainty`]) adds to the noise: the interpolation error and the
//!   ill-conditioning noise alone does not show. The stated sigma is
//!   sqrt((f sigma_F)^2 + (s x)^2) (f the factor, sigma_F the noise's, s the map's floor, x
//!   the estimate): the noise term is sigma_F, the map's the rest,
//!   sqrt((f^2 - 1) sigma_F^2 + (s x)^2). Where f <= 1 (the Fisher sigma overstates the
//!   error) the noise term is f sigma_F and the map's the floor alone. Peak-to-peak's calibrated sigma is one model
//!   (a + b n) and is listed as noise.
//! - `force_sensitivity`, `acceleration_sensitivity`: the chain's declared gain tolerances.
//!   A force gain error e scales every response-map feature by (1 + e) (they are linear in
//!   the samples, offset removed), so its sensitivity coefficients are exact to first order
//!   from the fit's own Jacobian J and weights W: d(m, v)/de = (J^T W J)^-1 J^T W Y, one 2 x 2
//!   solve with the measured features Y as the right-hand side. Peak-to-peak's mass is a force
//!   over an acceleration: its coefficient is the mass for either gain (opposite signs); its
//!   velocity, read from the acceleration, is not propagated.
//! - `rig` and `chain`: the covariance of the calibration the map's rig and chain were fitted
//!   by ([`CalibrationCovariance`], carried in a calibrated map's provenance). For a fitted
//!   parameter p with theta = ln p, a true rig off by delta theta shifts the measured features
//!   by D delta theta, D = dY/dtheta, which the map stores per node (finite differences of its
//!   own simulation at build, [`crate::maps`]) and interpolates like Y; the fit answers
//!   d(m, v) = (J^T W J)^-1 J^T W D delta theta. With S (2 x P) those coefficients and C the
//!   calibration's covariance of theta, the term's covariance is S C S^T: `rig` over the rig
//!   fields, `chain` over the fitted `chain.` fields (a fitted gain's D is Y itself, as
//!   above; a fitted gain replaces the declared tolerance of the same channel).
//!
//! The components are added to the covariance (a gain's and a fitted parameter's are fully
//! correlated between mass and velocity), so drop height, energy and the correlation follow.

use nalgebra::{DMatrix, Matrix2, Vector2};
use serde::{Deserialize, Serialize};

use super::Chain;
use crate::identify::features::FeatureConfig;
use crate::identify::response_map::{Point, ResponseMap, Sensitivity, Target};
use crate::identify::{Identification, Method, SigmaScale};

/// One component of the budget: its 1-sigma contribution to mass and velocity.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct BudgetTerm {
    /// What it comes from: `noise`, `map`, `force_sensitivity`, `acceleration_sensitivity`,
    /// `rig`, `chain`, or `total` (the quadrature sum, the stated uncertainty).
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

/// One fitted parameter of the calibration a map's rig (and chain) comes from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct CalibratedField {
    /// The field's path (`contact.stiffness_n_m`, `chain.force.sensitivity`, ...).
    pub path: String,
    /// Its fitted value (the map's rig or chain holds it).
    pub value: f64,
    /// Its 1-sigma (same unit).
    pub sigma: f64,
}

/// The covariance of a calibration's fitted fields, as a calibrated map carries it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct CalibrationCovariance {
    /// The fitted fields with a 1-sigma (those the drops did not depend on are left out).
    pub parameters: Vec<CalibratedField>,
    /// Their correlation matrix, in `parameters` order.
    pub correlation: Vec<Vec<f64>>,
    /// Labelled drops of the calibration.
    pub drops: usize,
}

/// Most fitted fields a calibration carries ([`crate::calibrate::MAX_PARAMETERS`]).
pub const MAX_CALIBRATED: usize = 10;

impl CalibrationCovariance {
    /// Checks sizes and values; the error names the field.
    pub fn validate(&self) -> Result<(), String> {
        let n = self.parameters.len();
        if n == 0 || n > MAX_CALIBRATED {
            return Err(format!(
                "calibration.parameters: {n} given, accepted 1 to {MAX_CALIBRATED}"
            ));
        }
        for (j, p) in self.parameters.iter().enumerate() {
            if p.path.is_empty() || p.path.len() > 64 {
                return Err(format!(
                    "calibration.parameters[{j}].path: accepted 1 to 64 characters"
                ));
            }
            if !(p.value.is_finite() && p.value > 0.0) {
                return Err(format!(
                    "calibration.parameters[{j}].value: accepted a finite number > 0"
                ));
            }
            if !(p.sigma.is_finite() && p.sigma >= 0.0) {
                return Err(format!(
                    "calibration.parameters[{j}].sigma: accepted a finite number >= 0"
                ));
            }
        }
        let c = &self.correlation;
        if c.len() != n || c.iter().any(|r| r.len() != n) {
            return Err(format!(
                "calibration.correlation: accepted a {n} x {n} matrix (one row per parameter)"
            ));
        }
        for (i, row) in c.iter().enumerate() {
            for (j, &x) in row.iter().enumerate() {
                let ok = x.is_finite()
                    && x.abs() <= 1.0 + 1e-9
                    && (x - c[j][i]).abs() <= 1e-6
                    && (i != j || (x - 1.0).abs() <= 1e-6);
                if !ok {
                    return Err(format!(
                        "calibration.correlation[{i}][{j}]: accepted a symmetric matrix of values in [-1, 1] with 1 on the diagonal"
                    ));
                }
            }
        }
        Ok(())
    }

    /// The covariance of theta = ln p (relative sigmas times the correlation).
    pub fn relative_covariance(&self) -> DMatrix<f64> {
        let r: Vec<f64> = self.parameters.iter().map(|p| p.sigma / p.value).collect();
        let n = r.len();
        DMatrix::from_fn(n, n, |i, j| r[i] * r[j] * self.correlation[i][j])
    }
}

/// Whether `path` is a channel's gain (its D is the features themselves).
pub fn is_gain(path: &str) -> bool {
    matches!(
        path,
        "chain.force.sensitivity" | "chain.acceleration.sensitivity"
    )
}

/// What the budget of one answer is made of, beside the answer itself.
pub struct BudgetInput<'a> {
    /// The chain declared with the request.
    pub chain: &'a Chain,
    /// The map's features and their options.
    pub map: &'a ResponseMap,
    pub features: &'a FeatureConfig,
    /// The map's calibration factor and floor (mass, velocity) applied to this answer's
    /// noise sigma.
    pub factor: Option<SigmaScale>,
    /// The calibration the map's rig comes from, and per parameter its dY/dtheta map (none
    /// for a gain).
    pub calibration: Option<(&'a CalibrationCovariance, Vec<Option<&'a ResponseMap>>)>,
}

/// (J^T W J)^-1 J^T W r of the response map's answer in `id`, r the measured features
/// (`rhs` None) or a parameter's dY/dtheta interpolated at the answer: the shift of (m, v)
/// the fit makes for features moved by r. `None` when the answer is not the response map's
/// or the solve is singular.
pub fn fit_shift(
    rm: &ResponseMap,
    cfg: &FeatureConfig,
    id: &Identification,
    rhs: Option<&ResponseMap>,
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
    let scale = Target::new(&idx, &y, set.common_scale()).scale;
    let k = idx.len();
    let at = Point {
        pressure_pa: id.initial_gauge_pressure_pa,
        mass_kg: id.mass_kg,
        velocity_m_s: id.velocity_m_s,
    };
    let blank = || Sensitivity {
        features: vec![0.0; k],
        d_mass: vec![0.0; k],
        d_velocity: vec![0.0; k],
    };
    let mut out = blank();
    rm.eval(at, &idx, &mut out);
    let r = match rhs {
        None => y,
        Some(d) => {
            let mut o = blank();
            d.eval(at, &idx, &mut o);
            o.features
        }
    };
    let (mut a, mut b) = (Matrix2::zeros(), Vector2::zeros());
    for (j, rj) in r.iter().enumerate() {
        if !rj.is_finite() {
            continue;
        }
        let w = 1.0 / (scale[j] * scale[j]);
        let g = Vector2::new(out.d_mass[j], out.d_velocity[j]);
        a += w * g * g.transpose();
        b += w * g * *rj;
    }
    let s = a.try_inverse()? * b;
    s.iter().all(|v| v.is_finite()).then(|| [s[0], s[1]])
}

/// d(m, v)/de of the response map's answer in `id` for a force gain error e.
pub fn force_gain_coefficients(
    rm: &ResponseMap,
    cfg: &FeatureConfig,
    id: &Identification,
) -> Option<[f64; 2]> {
    fit_shift(rm, cfg, id, None)
}

/// The covariance an [`Identification`] states, from its sigmas and correlation.
fn covariance(id: &Identification) -> Matrix2<f64> {
    let u = &id.uncertainty;
    let c = u.mass_velocity_correlation * u.mass_kg * u.velocity_m_s;
    Matrix2::new(u.mass_kg.powi(2), c, c, u.velocity_m_s.powi(2))
}

/// The term of covariance `c`.
fn term(source: &str, c: &Matrix2<f64>) -> BudgetTerm {
    BudgetTerm {
        source: source.into(),
        mass_kg: c[(0, 0)].max(0.0).sqrt(),
        velocity_m_s: c[(1, 1)].max(0.0).sqrt(),
    }
}

/// The noise and the map's terms of the stated sigma (see the module docs).
fn noise_and_map(id: &Identification, factor: Option<SigmaScale>) -> Vec<BudgetTerm> {
    let u = &id.uncertainty;
    // The stated s = sqrt((f sigma_F)^2 + fl^2): the noise is sigma_F (all of f sigma_F
    // where f <= 1), the map the rest.
    let split = |s: f64, f: f64, fl: f64| {
        let scaled = (s * s - fl * fl).max(0.0).sqrt();
        let noise = if f > 1.0 && f.is_finite() {
            scaled / f
        } else {
            scaled
        };
        (noise, (s * s - noise * noise).max(0.0).sqrt())
    };
    let mut terms = Vec::new();
    match factor.filter(|_| id.method == Method::ResponseMap) {
        Some(SigmaScale {
            factor: [fm, fv],
            floor: [sm, sv],
        }) => {
            let (nm, mm) = split(u.mass_kg, fm, sm * id.mass_kg);
            let (nv, mv) = split(u.velocity_m_s, fv, sv * id.velocity_m_s);
            terms.push(("noise", nm, nv));
            terms.push(("map", mm, mv));
        }
        None => terms.push(("noise", u.mass_kg, u.velocity_m_s)),
    }
    terms
        .into_iter()
        .map(|(s, m, v)| BudgetTerm {
            source: s.into(),
            mass_kg: m,
            velocity_m_s: v,
        })
        .collect()
}

/// The covariance of the calibration's `rig` and `chain` terms of `id`, and the gains it
/// fitted (force, acceleration).
fn calibrated(
    id: &Identification,
    input: &BudgetInput,
) -> (Option<Matrix2<f64>>, Option<Matrix2<f64>>, [bool; 2]) {
    let Some((cal, maps)) = &input.calibration else {
        return (None, None, [false; 2]);
    };
    let c = cal.relative_covariance();
    let n = cal.parameters.len();
    // S: 2 x n coefficients d(m, v)/dtheta_j.
    let mut s = vec![None; n];
    for (j, p) in cal.parameters.iter().enumerate() {
        s[j] = match (id.method, p.path.as_str()) {
            (Method::PeakToPeak, "chain.force.sensitivity") => Some([id.mass_kg, 0.0]),
            (Method::PeakToPeak, "chain.acceleration.sensitivity") => Some([-id.mass_kg, 0.0]),
            (Method::PeakToPeak, _) => None,
            (_, "chain.acceleration.sensitivity") => Some([0.0, 0.0]),
            (_, "chain.force.sensitivity") => fit_shift(input.map, input.features, id, None),
            _ => maps
                .get(j)
                .copied()
                .flatten()
                .and_then(|d| fit_shift(input.map, input.features, id, Some(d))),
        };
    }
    let part = |chain: bool| -> Option<Matrix2<f64>> {
        let pick: Vec<usize> = (0..n)
            .filter(|&j| cal.parameters[j].path.starts_with("chain.") == chain)
            .filter(|&j| s[j].is_some())
            .collect();
        if pick.is_empty() {
            return None;
        }
        let mut out = Matrix2::zeros();
        for &i in &pick {
            for &j in &pick {
                let (a, b) = (s[i].unwrap_or_default(), s[j].unwrap_or_default());
                let (a, b) = (Vector2::new(a[0], a[1]), Vector2::new(b[0], b[1]));
                out += a * b.transpose() * c[(i, j)];
            }
        }
        Some(out)
    };
    let fitted = |path: &str| cal.parameters.iter().any(|p| p.path == path);
    (
        part(false),
        part(true),
        [
            fitted("chain.force.sensitivity"),
            fitted("chain.acceleration.sensitivity"),
        ],
    )
}

/// With a calibration's derivatives, the factor on the stated noise-and-map covariance that
/// takes out of its reduced chi-square widening the residual the rig's uncertainty explains:
/// the residual r (weighted by the features' noise sigmas) projected off the span of the
/// fit's Jacobian and the parameters' dY/dtheta, over k - 2 - P degrees of freedom, against
/// the widening the answer applied (r off the Jacobian alone, over k - 2). `None` when it does
/// not apply (not a response-map batch answer, whitened, or singular).
fn widening_ratio(id: &Identification, input: &BudgetInput) -> Option<f64> {
    let (cal, maps) = input.calibration.as_ref()?;
    let set = id.feature_set?;
    let whitened = id.chain.as_ref().is_some_and(|c| c.noise.whitened);
    if id.method != Method::ResponseMap || id.decision.is_some() || whitened {
        return None;
    }
    let idx = set.indices(input.features);
    let k = idx.len();
    let at = Point {
        pressure_pa: id.initial_gauge_pressure_pa,
        mass_kg: id.mass_kg,
        velocity_m_s: id.velocity_m_s,
    };
    let eval = |m: &ResponseMap| {
        let mut o = Sensitivity {
            features: vec![0.0; k],
            d_mass: vec![0.0; k],
            d_velocity: vec![0.0; k],
        };
        m.eval(at, &idx, &mut o);
        o
    };
    let model = eval(input.map);
    let mut columns: Vec<Vec<f64>> = vec![model.d_mass.clone(), model.d_velocity.clone()];
    for (j, p) in cal.parameters.iter().enumerate() {
        match maps.get(j).copied().flatten() {
            Some(d) => columns.push(eval(d).features),
            None if p.path == "chain.force.sensitivity" => {
                columns.push(idx.iter().map(|&i| id.features.values[i]).collect())
            }
            None => {}
        }
    }
    let n = columns.len();
    if k <= n {
        return None;
    }
    let mut a = DMatrix::zeros(k, n);
    let mut r = nalgebra::DVector::zeros(k);
    for (j, &i) in idx.iter().enumerate() {
        let y = id.features.values[i];
        let sigma = id.features.sigmas[i].max(1e-4 * y.abs()).max(1e-12);
        r[j] = (y - model.features[j]) / sigma;
        for (c, col) in columns.iter().enumerate() {
            a[(j, c)] = col[j] / sigma;
        }
    }
    if !(r.iter().chain(a.iter()).all(|v| v.is_finite())) {
        return None;
    }
    let off = |a: &DMatrix<f64>| -> Option<f64> {
        let svd = a.clone().svd(true, true);
        let x = svd.solve(&r, 1e-12).ok()?;
        Some((&r - a * x).norm_squared())
    };
    let before = off(&a.columns(0, 2).into_owned())? / (k as f64 - 2.0).max(1.0);
    let after = off(&a)? / (k - n) as f64;
    Some(after.max(1.0) / before.max(1.0)).filter(|x| x.is_finite() && *x > 0.0)
}

/// Adds the chain's declared sensitivity tolerances and the map's calibration covariance to
/// `id`'s uncertainty, and lists the budget (noise and map always; the others when present).
pub fn attach(id: &mut Identification, input: &BudgetInput) {
    let mut added = false;
    if let Some(ratio) = widening_ratio(id, input).filter(|r| *r < 1.0) {
        let (_, unc) = super::super::energy_and_uncertainty(
            id.mass_kg,
            id.velocity_m_s,
            &(covariance(id) * ratio),
        );
        id.uncertainty = unc;
        added = true;
    }
    let mut terms = noise_and_map(id, input.factor);
    let mut cov = covariance(id);
    let (rig, chain, fitted_gain) = calibrated(id, input);
    let (sf, sa) = (
        input.chain.force.sensitivity_sigma,
        input.chain.acceleration.sensitivity_sigma,
    );
    // (source, channel, tolerance, d(m, v)/de); a gain the calibration fitted is its term.
    let mut parts: Vec<(&str, usize, f64, [f64; 2])> = Vec::new();
    match id.method {
        Method::PeakToPeak => {
            parts.push(("force_sensitivity", 0, sf, [id.mass_kg, 0.0]));
            parts.push(("acceleration_sensitivity", 1, sa, [-id.mass_kg, 0.0]));
        }
        _ if sf > 0.0 => {
            if let Some(s) = force_gain_coefficients(input.map, input.features, id) {
                parts.push(("force_sensitivity", 0, sf, s));
            }
        }
        _ => {}
    }
    for (source, channel, sigma, s) in parts {
        if sigma <= 0.0 || fitted_gain[channel] {
            continue;
        }
        let d = Vector2::new(s[0], s[1]) * sigma;
        let c = d * d.transpose();
        cov += c;
        added = true;
        terms.push(term(source, &c));
    }
    for (source, c) in [("rig", rig), ("chain", chain)] {
        if let Some(c) = c {
            cov += c;
            added = true;
            terms.push(term(source, &c));
        }
    }
    if added {
        let (_, unc) = super::super::energy_and_uncertainty(id.mass_kg, id.velocity_m_s, &cov);
        id.uncertainty = unc;
    }
    let unc = id.uncertainty;
    id.budget = Some(Budget {
        terms,
        total: BudgetTerm {
            source: "total".into(),
            mass_kg: unc.mass_kg,
            velocity_m_s: unc.velocity_m_s,
        },
    });
}
