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

//!
//! # Code
//!
//! `request.rs` holds what is asked and its validation, `problem.rs` the objective (prepared
//! drops, simulations, residuals, Jacobian), `lm.rs` the Levenberg-Marquardt loop, `report.rs`
//! the answer and the overlays; [`calibrate`] runs the steps.

use nalgebra::DMatrix;

use crate::error::SimError;
use crate::identify::chain::Chain;
use crate::identify::features::FeatureConfig;
use crate::rig::{ContactModel, FrictionModel, Rig};
use crate::solver::Tolerances;

mod lm;
mod problem;
mod report;
mod request;

use lm::{chi2, jacobi, levenberg_marquardt, start_points, Minimum};
use problem::{prepare, Prepared, Problem};
pub use report::{
    overlays, CalibrateError, CalibrationReport, Determination, DropReport, FittedParameter,
    Overlay, StartReport,
};
use request::check;
pub use request::{CalibrationRequest, LabelledDrop, Manifest, ManifestDrop, Parameter};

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

/// What a calibration fits: the rig and the measurement chain its drops were recorded
/// through (issue 22, part 5: the labelled drops measure the chain too).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Model {
    /// The rig.
    pub rig: Rig,
    /// The chain between the impact and the samples.
    pub chain: Chain,
}

/// Chain fields that can be fitted (each a positive number; the link must be declared in the
/// request's `chain` for its cutoff or resonance to be fitted: its kind and order stay).
pub const FITTABLE_CHAIN: &[&str] = &[
    "chain.force.sensitivity",
    "chain.acceleration.sensitivity",
    "chain.force.front_end.cutoff_hz",
    "chain.acceleration.front_end.cutoff_hz",
    "chain.force.sensor.natural_hz",
    "chain.force.sensor.damping_ratio",
    "chain.acceleration.sensor.natural_hz",
    "chain.acceleration.sensor.damping_ratio",
    "chain.daq.anti_alias.cutoff_hz",
];

/// The chain field at `path` (one of [`FITTABLE_CHAIN`]); `None` for another path or a link
/// the chain does not declare.
pub fn chain_field_mut<'c>(chain: &'c mut Chain, path: &str) -> Option<&'c mut f64> {
    let rest = path.strip_prefix("chain.")?;
    if let Some(r) = rest.strip_prefix("daq.anti_alias.") {
        let a = chain.daq.as_mut()?.anti_alias.as_mut()?;
        return (r == "cutoff_hz").then_some(&mut a.cutoff_hz);
    }
    let (channel, field) = rest.split_once('.')?;
    let c = match channel {
        "force" => &mut chain.force,
        "acceleration" => &mut chain.acceleration,
        _ => return None,
    };
    Some(match field {
        "sensitivity" => &mut c.sensitivity,
        "front_end.cutoff_hz" => &mut c.front_end.as_mut()?.cutoff_hz,
        "sensor.natural_hz" => &mut c.sensor.as_mut()?.natural_hz,
        "sensor.damping_ratio" => &mut c.sensor.as_mut()?.damping_ratio,
        _ => return None,
    })
}

/// The field at `path` of the model: a rig field ([`FITTABLE`]) or a chain field
/// ([`FITTABLE_CHAIN`]).
pub fn model_field_mut<'m>(model: &'m mut Model, path: &str) -> Option<&'m mut f64> {
    if path.starts_with("chain.") {
        chain_field_mut(&mut model.chain, path)
    } else {
        field_mut(&mut model.rig, path)
    }
}

/// The value of the model's field at `path`.
pub fn model_field(model: &Model, path: &str) -> Option<f64> {
    let mut m = *model;
    model_field_mut(&mut m, path).map(|v| *v)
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
    let mut pb = problem(req, &params, &drops, cfg);
    let p = params.len();
    let dof = (pb.n.saturating_sub(p + 2 * drops.len())).max(1) as f64;
    let r_start = start_residuals(&mut pb)?;
    let (best, starts) = fit_from_starts(&mut pb, req, dof)?;
    let best = refreshed(&mut pb, best)?;
    let s2 = best.chi2 / dof;
    let cov = Covariance::at(&pb, &best, s2)?;
    let theta_best = best.x[..p].to_vec();
    let fitted = pb.model_at(&theta_best);
    let parameters = fitted_parameters(&params, &pb, &theta_best, &cov);
    let mut warnings = Vec::new();
    let drop_reports = drop_reports(&drops, &best.r, &r_start, &mut warnings);
    design_warnings(&drops, &parameters, &mut warnings);
    Ok(CalibrationReport {
        rig: fitted.rig,
        chain: fitted.chain,
        parameters,
        correlation: cov.correlation,
        reduced_chi_square: s2,
        residuals: pb.n,
        drops: drop_reports,
        starts,
        simulations: pb.sims.load(std::sync::atomic::Ordering::Relaxed),
        warnings,
    })
}

/// The problem of the module's docs for the checked parameters `params` (path, start,
/// lower, upper) and the prepared drops: theta is bounded by ln(lower / start) and
/// ln(upper / start).
fn problem<'a>(
    req: &CalibrationRequest,
    params: &[(String, f64, f64, f64)],
    drops: &'a [Prepared],
    cfg: FeatureConfig,
) -> Problem<'a> {
    let n: usize = drops
        .iter()
        .map(|d| d.tau.len() * if d.accel.is_some() { 2 } else { 1 })
        .sum();
    Problem {
        model: Model {
            rig: req.rig,
            chain: req.chain,
        },
        paths: params.iter().map(|x| x.0.clone()).collect(),
        start: params.iter().map(|x| x.1).collect(),
        lo: params.iter().map(|x| (x.2 / x.1).ln()).collect(),
        hi: params.iter().map(|x| (x.3 / x.1).ln()).collect(),
        drops,
        cfg,
        n,
        until_s: f64::INFINITY,
        contact_at: Vec::new(),
        sims: Default::default(),
    }
}

/// The residuals at the starting rig (theta = 0, aligned, no offset correction), for the
/// per-drop report.
fn start_residuals(pb: &mut Problem) -> Result<Vec<f64>, SimError> {
    let p = pb.p();
    let nd = pb.drops.len();
    let theta = vec![0.0; p];
    let mut x = theta.clone();
    x.extend(pb.alignments(&theta)?);
    x.extend(vec![0.0; nd]);
    let (_, sims) = pb.residuals(&x)?;
    pb.set_mask(&x, &sims);
    Ok(pb.residuals_of(&sims, &x[p..]))
}

/// The fit from every start point: the best minimum and the report of each start that could
/// be simulated (a start the simulator cannot run from is skipped; the first always runs: it
/// was checked before). A cancellation ends it.
fn fit_from_starts(
    pb: &mut Problem,
    req: &CalibrationRequest,
    dof: f64,
) -> Result<(Minimum, Vec<StartReport>), SimError> {
    let p = pb.p();
    let mut best: Option<Minimum> = None;
    let mut starts = Vec::new();
    for theta0 in start_points(p, req.starts, &pb.lo, &pb.hi) {
        let from: Vec<f64> = theta0
            .iter()
            .zip(&pb.start)
            .map(|(t, s)| s * t.exp())
            .collect();
        let (c0, m) = match fit_from(pb, &theta0, req) {
            Ok(v) => v,
            Err(SimError::Cancelled { t_s }) => return Err(SimError::Cancelled { t_s }),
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
    Ok((best, starts))
}

/// One start: chi2 at `theta0` (aligned, whole window) and the minimum that Levenberg-Marquardt
/// reaches over the growing windows of [`STAGES_S`], then the whole window.
fn fit_from(
    pb: &mut Problem,
    theta0: &[f64],
    req: &CalibrationRequest,
) -> Result<(f64, Minimum), SimError> {
    let nd = pb.drops.len();
    let mut x0 = theta0.to_vec();
    x0.extend(pb.alignments(theta0)?);
    x0.extend(vec![0.0; nd]);
    pb.until_s = f64::INFINITY;
    let c0 = chi2(&pb.residuals(&x0)?.0);
    // The window grows over three stages (the first contact, then half, then all of it): the
    // phase of the later oscillations is what makes a long window's objective rugged far from
    // the optimum.
    let mut iterations = 0;
    let mut x = x0;
    for until in STAGES_S {
        pb.until_s = until.min(req.window_s);
        let m = levenberg_marquardt(pb, x, req.max_iterations)?;
        iterations += m.iterations;
        x = m.x;
    }
    pb.until_s = f64::INFINITY;
    let mut m = levenberg_marquardt(pb, x, req.max_iterations)?;
    m.iterations += iterations;
    Ok((c0, m))
}

/// The best start's residuals again under its own mask, for its report and Jacobian.
fn refreshed(pb: &mut Problem, best: Minimum) -> Result<Minimum, SimError> {
    pb.set_mask(&best.x, &best.sims);
    let (r_best, sims_best) = pb.residuals(&best.x)?;
    Ok(Minimum {
        chi2: chi2(&r_best),
        r: r_best,
        sims: sims_best,
        ..best
    })
}

/// The module's "Report": the covariance of theta at the optimum, which parameters the traces
/// do not see, and the correlations.
struct Covariance {
    /// C = s^2 (J^T J)^+ of the rig parameters (the alignments and offsets marginalised).
    cov: DMatrix<f64>,
    /// Parameters whose diagonal of J^T J is below 1e-12 of the largest: the traces do not
    /// depend on them.
    blind: Vec<bool>,
    /// C_ij / sqrt(C_ii C_jj); 0 for a blind parameter, 1 on the diagonal.
    correlation: Vec<Vec<f64>>,
}

impl Covariance {
    /// At the minimum `best`, with s^2 = `s2`.
    fn at(pb: &Problem, best: &Minimum, s2: f64) -> Result<Covariance, SimError> {
        let p = pb.p();
        let nd = pb.drops.len();
        let jfull = pb.jacobian(&best.x, &best.r, &best.sims)?;
        let afull = jfull.transpose() * &jfull;
        // Pseudo-inverse of the Jacobi-scaled normal matrix (the unknowns span many orders of
        // magnitude): a direction the traces do not see has no finite variance. The rig block
        // of the inverse marginalises the alignments and offsets.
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
        Ok(Covariance {
            cov,
            blind,
            correlation,
        })
    }
}

/// Each parameter's fitted value, 1-sigma and verdict: poorly determined when the traces do
/// not see it, its relative 1-sigma exceeds [`POOR_RELATIVE_SIGMA`], it correlates beyond
/// [`POOR_CORRELATION`] with another, or it sits at its bound.
fn fitted_parameters(
    params: &[(String, f64, f64, f64)],
    pb: &Problem,
    theta_best: &[f64],
    c: &Covariance,
) -> Vec<FittedParameter> {
    let mut parameters = Vec::new();
    for (k, (path, initial, lo, hi)) in params.iter().enumerate() {
        let value = pb.start[k] * theta_best[k].exp();
        let rel = (!c.blind[k]).then(|| c.cov[(k, k)].max(0.0).sqrt());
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
            if i != k && c.correlation[k][i].abs() > POOR_CORRELATION {
                reasons.push(format!(
                    "correlated {:.3} with {}",
                    c.correlation[k][i], other.0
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
    parameters
}

/// Per-drop residuals (relative to the drop's noise) at the start and at the optimum `r_best`;
/// warns of a drop the fitted model leaves more than 3 times the noise.
fn drop_reports(
    drops: &[Prepared],
    r_best: &[f64],
    r_start: &[f64],
    warnings: &mut Vec<String>,
) -> Vec<DropReport> {
    let mut drop_reports = Vec::new();
    let mut off = 0;
    for d in drops {
        let nf = d.tau.len();
        let rms = |r: &[f64]| (chi2(r) / r.len().max(1) as f64).sqrt();
        let rf = rms(&r_best[off..off + nf]);
        let rf0 = rms(&r_start[off..off + nf]);
        let ra = d
            .accel
            .as_ref()
            .map(|_| rms(&r_best[off + nf..off + 2 * nf]));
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
    drop_reports
}

/// Warnings on the drops' design: one pressure only, or poorly determined parameters.
fn design_warnings(drops: &[Prepared], parameters: &[FittedParameter], warnings: &mut Vec<String>) {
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
}
