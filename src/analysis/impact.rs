//! The instrumented-impact analysis: from the contact force and the striking mass and
//! velocity, the histories and the quantities a drop-tower user reads.
//!
//! # The equations
//!
//! With t = 0 at first contact, positions and velocities positive **down** (the rig doc's
//! convention, `docs/rig.md`) and F the contact force on the mass (positive when it pushes the
//! mass up), Newton's law for the striking mass m (the seed's Eq. 1 for body 1: m u1'' =
//! m g - F_C) integrates to
//!
//! ```text
//! I(t) = int_0^t F dt,         J(t) = int_0^t I dt
//! v(t) = v0 + g t - I(t) / m                       (velocity)
//! d(t) = int_0^t v dt = v0 t + g t^2 / 2 - J(t) / m (deflection)
//! E(t) = m (v0^2 - v(t)^2) / 2 + m g d(t)         (absorbed energy)
//!      = (v0 + g t) I - I^2 / (2 m) - g J  =  int_0^t F v dt
//! ```
//!
//! These are the instrumented drop-weight equations that ASTM D7136/D7136M and D3763 and
//! ISO 6603-2 give for the impactor's (striker's) velocity, displacement and absorbed energy
//! from the contact force, the impactor mass and the velocity at contact: Newton's law for the
//! impactor integrated once and twice, and the energy as the work of the contact force (the
//! kinetic energy lost plus the work of gravity over the deflection). The clauses are not
//! cited: this project has not had the documents' text to check their numbering, and the
//! equations follow from the physics above whatever the edition. The last form of E (the work of the contact
//! force on the mass) is what the uncertainty propagation differentiates. The integrals are
//! cumulative trapezoids on the samples.
//!
//! # What is measured and what depends on the identification
//!
//! The peak force and its instant, the impulse and the contact duration come from the force
//! alone ([`Basis::Measured`]). Velocity, deflection and energy need m and v0, so every
//! quantity built from them carries their uncertainty ([`Basis::Identification`]): identified
//! by the response map, or known (a light gate, a weighed mass).
//!
//! # Uncertainty
//!
//! Linearised: the analytic partial derivatives with respect to m and v0 (with their
//! correlation, as the identification states it), plus the force noise: the pre-trigger
//! baseline's standard deviation sigma_F, taken as white, propagated exactly through the
//! trapezoid sums (the variances and covariance of I and J in closed form, [`noise_cov`]), and
//! the baseline mean's own error sigma_F / sqrt(N_b) as a constant force offset. After a CFC
//! filter the integrals' noise is still that of the raw force to first order (the filter's DC
//! gain is 1 and the integrals only see the low frequencies), so sigma_F is the raw one; the
//! peak force's sigma is the filtered baseline's.
//!
//! # Contact end
//!
//! The contact ends at the first sample after the force's running maximum where the force,
//! averaged over 0.2 ms (centred), falls below the threshold max(1% of the peak force,
//! 5 sigma of the averaged noise) while the mass moves up or stands (v <= 0). The velocity
//! condition keeps a momentary separation between the bumper's first peak and the gas
//! spring's stage (the mass still moving down, so it will catch the rod again) from being
//! read as the end. When no such sample exists, the contact lasts to the end of the trace and
//! a warning says so.

use serde::{Deserialize, Serialize};

use super::cfc::{self, Cfc, Convention};
use super::scan::{scan, Histories, Scan};
use crate::error::InvalidField;
use crate::identify::features::noise_rms;
use crate::identify::{MAX_TRACE_SAMPLES, TRACE_RATE_RANGE_HZ};

/// A value with its one-sigma uncertainty, as an input.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
// Its own name in the documents: `Estimate` is the anytime estimate's
// (`identify::anytime::Estimate`), and two schemas of one name overwrite each other.
#[cfg_attr(feature = "openapi", schema(as = ValueWithSigma))]
pub struct Estimate {
    /// The value.
    pub value: f64,
    /// Its one-sigma uncertainty (>= 0).
    pub sigma: f64,
}

/// Where a quantity comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum Basis {
    /// From the force samples alone.
    Measured,
    /// Needs the striking mass and contact velocity (identified or known).
    Identification,
}

/// A result with its one-sigma uncertainty.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Quantity {
    /// The value (SI, unit in the field's name).
    pub value: f64,
    /// Total one-sigma uncertainty: mass and velocity (linearised) and noise, in quadrature.
    pub sigma: f64,
    /// The force noise's share of `sigma` alone.
    pub sigma_noise: f64,
    /// Measured, or dependent on the identification.
    pub basis: Basis,
}

/// Options of the analysis.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(default, deny_unknown_fields)]
pub struct AnalysisOptions {
    /// CFC filter applied to the force before the analysis (none by default).
    pub filter: Option<Cfc>,
    /// Which document's filter constant (SAE J211-1 by default).
    pub convention: Convention,
    /// Subtract the pre-trigger baseline's mean from the force (on by default).
    pub subtract_baseline: bool,
    /// Most points of the curves in the answer (16 to [`MAX_CURVE_POINTS`]).
    pub max_curve_points: usize,
    /// Every sample of the contact in the curves instead of at most `max_curve_points`.
    pub full_resolution: bool,
}

/// Largest `max_curve_points` accepted.
pub const MAX_CURVE_POINTS: usize = 100_000;

impl Default for AnalysisOptions {
    fn default() -> Self {
        AnalysisOptions {
            filter: None,
            convention: Convention::SaeJ211,
            subtract_baseline: true,
            max_curve_points: 512,
            full_resolution: false,
        }
    }
}

/// What the analysis needs.
#[derive(Debug, Clone, Copy)]
pub struct AnalysisInput<'a> {
    /// Contact force (N), pre-trigger baseline included.
    pub force_n: &'a [f64],
    /// Sampling rate (Hz).
    pub sample_rate_hz: f64,
    /// The sample at first contact (t = 0): the identification's onset
    /// (`Features::onset_s * sample_rate_hz`), or [`crate::Trace::contact_index`].
    pub contact_index: usize,
    /// Striking mass M1 (kg).
    pub mass_kg: Estimate,
    /// Velocity at contact V0 (m/s, down positive).
    pub velocity_m_s: Estimate,
    /// Correlation of the mass and velocity errors, in [-1, 1] (0 when independent, as for
    /// a known velocity).
    pub mass_velocity_correlation: f64,
    /// Options.
    pub options: AnalysisOptions,
    /// Whether to return the histories ([`ImpactAnalysis::curves`]); left empty otherwise,
    /// which saves their evaluation.
    pub curves: bool,
}

/// The histories over the contact, sampled at `index`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Curves {
    /// Sample indices into the input force (every `stride`-th, plus the peak and the end).
    pub index: Vec<usize>,
    /// Time from first contact (s).
    pub time_s: Vec<f64>,
    /// Contact force used (filtered and offset-corrected) (N).
    pub force_n: Vec<f64>,
    /// Mass velocity, down positive (m/s).
    pub velocity_m_s: Vec<f64>,
    /// Deflection from the contact position, down positive (m): with `force_n`, the
    /// force-deflection curve.
    pub deflection_m: Vec<f64>,
    /// Energy absorbed from the mass so far (J).
    pub energy_j: Vec<f64>,
    /// The decimation stride (1: full resolution).
    pub stride: usize,
}

/// The analysis of one impact.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct ImpactAnalysis {
    /// Sampling rate (Hz).
    pub sample_rate_hz: f64,
    /// The contact sample (t = 0).
    pub contact_index: usize,
    /// First contact, from the trace's first sample (s).
    pub contact_s: f64,
    /// The CFC filter applied to the force, if any.
    pub filter: Option<Cfc>,
    /// The filter's constant (when filtered).
    pub convention: Convention,
    /// The offset subtracted from the force (the baseline mean; 0 when not subtracted) (N).
    pub offset_n: f64,
    /// Force noise: the raw baseline's standard deviation (N).
    pub noise_rms_n: f64,
    /// Baseline samples the offset and noise came from (0: none, noise from the second
    /// differences of the whole trace).
    pub baseline_samples: usize,
    /// The mass used (kg) and its sigma.
    pub mass_kg: Estimate,
    /// The contact velocity used (m/s) and its sigma.
    pub velocity_m_s: Estimate,
    /// The mass-velocity correlation used.
    pub mass_velocity_correlation: f64,
    /// M1 V0^2 / 2 (J).
    pub impact_energy_j: Quantity,
    /// Largest force during the contact (N).
    pub peak_force_n: Quantity,
    /// Its instant from first contact (s).
    pub time_of_peak_s: Quantity,
    /// Deflection at the peak force (m).
    pub deflection_at_peak_m: Quantity,
    /// Energy absorbed up to the peak force (J).
    pub energy_at_peak_j: Quantity,
    /// Largest deflection (m).
    pub max_deflection_m: Quantity,
    /// Its instant from first contact (s).
    pub time_of_max_deflection_s: f64,
    /// Energy absorbed at the end of contact (J): impact energy less the rebound's (plus the
    /// weight's work over the deflection).
    pub absorbed_energy_j: Quantity,
    /// Mass velocity at the end of contact, upward positive (m/s).
    pub rebound_velocity_m_s: Quantity,
    /// Rebound over impact velocity, -v(t_end) / v0.
    pub coefficient_of_restitution: Quantity,
    /// Integral of the force over the contact (N s).
    pub impulse_n_s: Quantity,
    /// From first contact to the end of contact (s).
    pub contact_duration_s: Quantity,
    /// Whether the contact ended within the trace (else the quantities "at the end" are at
    /// the trace's last sample).
    pub contact_ended: bool,
    /// Force threshold of the end of contact (N, see the module docs).
    pub contact_end_threshold_n: f64,
    /// The histories over the contact.
    pub curves: Curves,
    /// Anything the user should know.
    pub warnings: Vec<String>,
}

/// Variances and covariance of the trapezoid sums I_j and J_j (the module docs) for unit
/// white noise on the samples: (var I, var J, cov(I, J)) in units of (dt^2, dt^4, dt^3).
/// The weight of sample i in I_j is 1/2 at both ends and 1 between; in J_j it is
/// j/2 - 1/4 for i = 0, j - i between and 1/4 for i = j.
pub fn noise_cov(j: usize) -> (f64, f64, f64) {
    if j == 0 {
        return (0.0, 0.0, 0.0);
    }
    let k = j as f64;
    let var_i = k - 0.5;
    let var_j = (k / 2.0 - 0.25).powi(2) + (k - 1.0) * k * (2.0 * k - 1.0) / 6.0 + 1.0 / 16.0;
    let cov = k / 4.0 + k * (k - 1.0) / 2.0;
    (var_i, var_j, cov)
}

fn mean_std(x: &[f64]) -> (f64, f64) {
    let k = x.len() as f64;
    let mean = x.iter().sum::<f64>() / k;
    let var = x.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / (k - 1.0).max(1.0);
    (mean, var.sqrt())
}

/// Gradients of one quantity: with respect to m, v0, I and J at one instant.
#[derive(Clone, Copy)]
pub(super) struct Grad {
    pub(super) m: f64,
    pub(super) v0: f64,
    pub(super) i: f64,
    pub(super) j: f64,
}

struct Propagator {
    sm: f64,
    sv: f64,
    rho: f64,
    /// Raw noise sigma (N).
    sigma_f: f64,
    /// Sigma of the baseline offset (N); 0 when not subtracted.
    sigma_b: f64,
    dt: f64,
}

impl Propagator {
    /// (total sigma, noise sigma) of a quantity with gradient `g` at relative sample `j`.
    fn sigma(&self, g: Grad, j: usize) -> (f64, f64) {
        let param = g.m * g.m * self.sm * self.sm
            + g.v0 * g.v0 * self.sv * self.sv
            + 2.0 * g.m * g.v0 * self.rho * self.sm * self.sv;
        let (vi, vj, cij) = noise_cov(j);
        let dt = self.dt;
        let s2 = self.sigma_f * self.sigma_f;
        let t = j as f64 * dt;
        let b2 = self.sigma_b * self.sigma_b;
        let var_i = s2 * vi * dt * dt + b2 * t * t;
        let var_j = s2 * vj * dt.powi(4) + b2 * t.powi(4) / 4.0;
        let cov = s2 * cij * dt.powi(3) + b2 * t.powi(3) / 2.0;
        let noise = g.i * g.i * var_i + g.j * g.j * var_j + 2.0 * g.i * g.j * cov;
        let noise = noise.max(0.0);
        ((param.max(0.0) + noise).sqrt(), noise.sqrt())
    }

    fn quantity(&self, value: f64, g: Grad, j: usize, basis: Basis) -> Quantity {
        let (sigma, sigma_noise) = self.sigma(g, j);
        Quantity {
            value,
            sigma,
            sigma_noise,
            basis,
        }
    }
}

fn check_estimate(field: &str, e: Estimate) -> Result<(), InvalidField> {
    if !(e.value.is_finite() && e.value > 0.0) {
        return Err(InvalidField::new(
            format!("{field}.value"),
            format!("got {}, accepted: a finite number > 0", e.value),
        ));
    }
    if !(e.sigma.is_finite() && e.sigma >= 0.0) {
        return Err(InvalidField::new(
            format!("{field}.sigma"),
            format!("got {}, accepted: a finite number >= 0", e.sigma),
        ));
    }
    Ok(())
}

fn validate(input: &AnalysisInput) -> Result<(), InvalidField> {
    let (lo, hi) = TRACE_RATE_RANGE_HZ;
    let fs = input.sample_rate_hz;
    if !(fs.is_finite() && (lo..=hi).contains(&fs)) {
        return Err(InvalidField::new(
            "sample_rate_hz",
            format!("got {fs}, accepted: [{lo}, {hi}] Hz"),
        ));
    }
    let n = input.force_n.len();
    if !(8..=MAX_TRACE_SAMPLES).contains(&n) {
        return Err(InvalidField::new(
            "force_n",
            format!("got {n} samples, accepted: 8 to {MAX_TRACE_SAMPLES}"),
        ));
    }
    if let Some(i) = input.force_n.iter().position(|v| !v.is_finite()) {
        return Err(InvalidField::new(
            format!("force_n[{i}]"),
            "not a finite number",
        ));
    }
    if input.contact_index + 4 > n {
        return Err(InvalidField::new(
            "contact_index",
            format!(
                "got {}, accepted: 0 to {} (at least 4 samples of contact in the {n} of force_n)",
                input.contact_index,
                n - 4
            ),
        ));
    }
    check_estimate("mass_kg", input.mass_kg)?;
    check_estimate("velocity_m_s", input.velocity_m_s)?;
    let rho = input.mass_velocity_correlation;
    if !(rho.is_finite() && (-1.0..=1.0).contains(&rho)) {
        return Err(InvalidField::new(
            "mass_velocity_correlation",
            format!("got {rho}, accepted: [-1, 1]"),
        ));
    }
    let p = input.options.max_curve_points;
    if !(16..=MAX_CURVE_POINTS).contains(&p) {
        return Err(InvalidField::new(
            "max_curve_points",
            format!("got {p}, accepted: 16 to {MAX_CURVE_POINTS}"),
        ));
    }
    Ok(())
}

/// The analysis of one impact (see the module docs for the equations, the uncertainties and
/// the end of contact). Memory: a few buffers of the trace's length.
pub fn analyse(input: &AnalysisInput) -> Result<ImpactAnalysis, InvalidField> {
    validate(input)?;
    let opts = input.options;
    let fs = input.sample_rate_hz;
    let dt = 1.0 / fs;
    let raw = input.force_n;
    let n = raw.len();
    let k0 = input.contact_index;
    let m = input.mass_kg.value;
    let v0 = input.velocity_m_s.value;
    let mut warnings = Vec::new();

    // Baseline: the samples ending 0.25 ms before contact (as the feature extractor).
    let guard = ((2.5e-4 * fs).round() as usize).max(2);
    let nb = k0.saturating_sub(guard);
    let filtered;
    let force: &[f64] = match opts.filter {
        Some(c) => {
            filtered = cfc::filter_with(raw, fs, c, opts.convention)?;
            &filtered
        }
        None => raw,
    };
    let Baseline {
        offset,
        sigma_raw,
        samples: baseline_samples,
        sigma_used,
        sigma_b,
    } = baseline(input, force, nb, &mut warnings)?;

    // One pass from contact: the cumulative trapezoids, the end of contact, the peak and
    // the largest deflection.
    let Scan {
        h,
        end,
        threshold,
        kp,
        peak,
        kd,
    } = scan(
        &force[k0..],
        offset,
        dt,
        (m, v0),
        sigma_raw,
        fs,
        input.curves,
    )?;
    let t_of = |k: usize| h.t(k);
    let contact_ended = end.is_some();
    let ke = end.unwrap_or(n - k0 - 1);
    if !contact_ended {
        warnings.push(
            "the contact does not end within the trace (no rebound seen): the quantities at the end of contact are at the last sample".into(),
        );
    }
    let defl = |k: usize| h.defl(k);
    let energy = |k: usize| h.energy(k);

    let prop = Propagator {
        sm: input.mass_kg.sigma,
        sv: input.velocity_m_s.sigma,
        rho: input.mass_velocity_correlation,
        sigma_f: sigma_raw,
        sigma_b,
        dt,
    };
    let grad_defl = |k: usize| h.grad_defl(k);
    let grad_energy = |k: usize| h.grad_energy(k);
    let measured = |value: f64, sigma: f64| Quantity {
        value,
        sigma,
        sigma_noise: sigma,
        basis: Basis::Measured,
    };
    let id = Basis::Identification;
    let EndQuantities {
        impact_energy,
        rebound,
        cor,
        impulse,
    } = end_quantities(&prop, &h, ke);

    let curves = if input.curves {
        decimate(k0, ke, kp, &opts, &h)
    } else {
        Curves::default()
    };

    Ok(ImpactAnalysis {
        sample_rate_hz: fs,
        contact_index: k0,
        contact_s: k0 as f64 * dt,
        filter: opts.filter,
        convention: opts.convention,
        offset_n: offset,
        noise_rms_n: sigma_raw,
        baseline_samples,
        mass_kg: input.mass_kg,
        velocity_m_s: input.velocity_m_s,
        mass_velocity_correlation: input.mass_velocity_correlation,
        impact_energy_j: impact_energy,
        peak_force_n: measured(peak, sigma_used),
        time_of_peak_s: measured(t_of(kp), dt / 12f64.sqrt()),
        deflection_at_peak_m: prop.quantity(defl(kp), grad_defl(kp), kp, id),
        energy_at_peak_j: prop.quantity(energy(kp), grad_energy(kp), kp, id),
        max_deflection_m: prop.quantity(defl(kd), grad_defl(kd), kd, id),
        time_of_max_deflection_s: t_of(kd),
        absorbed_energy_j: prop.quantity(energy(ke), grad_energy(ke), ke, id),
        rebound_velocity_m_s: rebound,
        coefficient_of_restitution: cor,
        impulse_n_s: impulse,
        contact_duration_s: measured(t_of(ke), dt),
        contact_ended,
        contact_end_threshold_n: threshold,
        curves,
        warnings,
    })
}

/// The quantities of the whole impact: the impact energy M1 V0²/2, the rebound velocity,
/// the coefficient of restitution and the impulse, with their uncertainties.
struct EndQuantities {
    impact_energy: Quantity,
    rebound: Quantity,
    cor: Quantity,
    impulse: Quantity,
}

/// The [`EndQuantities`] at the end of contact `ke`.
fn end_quantities(prop: &Propagator, h: &Histories, ke: usize) -> EndQuantities {
    let (m, v0, i_end) = (h.m, h.v0, h.impulse(ke));
    let zero = Grad {
        m: 0.0,
        v0: 0.0,
        i: 0.0,
        j: 0.0,
    };
    let v_end = h.vel(ke);
    let id = Basis::Identification;
    let impact_energy = prop.quantity(
        0.5 * m * v0 * v0,
        Grad {
            m: 0.5 * v0 * v0,
            v0: m * v0,
            ..zero
        },
        0,
        id,
    );
    let rebound = prop.quantity(
        -v_end,
        Grad {
            m: -i_end / (m * m),
            v0: -1.0,
            i: 1.0 / m,
            j: 0.0,
        },
        ke,
        id,
    );
    let cor = prop.quantity(
        -v_end / v0,
        Grad {
            m: -i_end / (m * m * v0),
            v0: (v_end - v0) / (v0 * v0),
            i: 1.0 / (m * v0),
            j: 0.0,
        },
        ke,
        id,
    );
    let impulse = prop.quantity(i_end, Grad { i: 1.0, ..zero }, ke, Basis::Measured);

    EndQuantities {
        impact_energy,
        rebound,
        cor,
        impulse,
    }
}

/// The baseline before contact: the offset subtracted, the raw noise and the noise of one
/// sample of the force used.
struct Baseline {
    /// The mean of the force used over the baseline (0 when not subtracted).
    offset: f64,
    /// The raw force's noise (standard deviation) over the baseline, else over the trace.
    sigma_raw: f64,
    /// The baseline's length in samples (0 when too short).
    samples: usize,
    /// One sample's noise of the force used (raw sigma times the filter's noise gain).
    sigma_used: f64,
    /// The offset's own uncertainty (raw sigma over the root of the baseline's length).
    sigma_b: f64,
}

/// The baseline from the `nb` samples before the guard ahead of contact (as the feature
/// extractor); `force` is the force used (filtered or raw).
fn baseline(
    input: &AnalysisInput,
    force: &[f64],
    nb: usize,
    warnings: &mut Vec<String>,
) -> Result<Baseline, InvalidField> {
    let opts = input.options;
    let fs = input.sample_rate_hz;
    let raw = input.force_n;
    let (offset, sigma_raw, baseline_samples) = if nb >= 8 {
        let (_, s_raw) = mean_std(&raw[..nb]);
        let (mean, _) = mean_std(&force[..nb]);
        (mean, s_raw, nb)
    } else {
        warnings.push(format!(
            "only {nb} baseline samples before contact (8 needed): no offset subtracted, the noise estimated from the whole trace"
        ));
        (0.0, noise_rms(raw), 0)
    };
    // One filtered sample's noise: the raw sigma times the filter's white-noise gain (the
    // filtered baseline's own scatter would also hold the contact's smear before t = 0).
    let sigma_used = match opts.filter {
        Some(c) => sigma_raw * cfc::noise_gain(fs, c, opts.convention)?,
        None => sigma_raw,
    };
    let offset = if opts.subtract_baseline { offset } else { 0.0 };
    let sigma_b = if opts.subtract_baseline && baseline_samples > 0 {
        sigma_raw / (baseline_samples as f64).sqrt()
    } else {
        0.0
    };
    Ok(Baseline {
        offset,
        sigma_raw,
        samples: baseline_samples,
        sigma_used,
        sigma_b,
    })
}

/// The curves from contact to its end, strided to at most `max_curve_points` (unless full
/// resolution), always with the peak `kp` and the end `ke`.
fn decimate(k0: usize, ke: usize, kp: usize, opts: &AnalysisOptions, h: &Histories) -> Curves {
    let (t, f, v, d, e) = (
        |k: usize| h.t(k),
        |k: usize| h.f(k),
        |k: usize| h.vel(k),
        |k: usize| h.defl(k),
        |k: usize| h.energy(k),
    );
    let count = ke + 1;
    let stride = if opts.full_resolution {
        1
    } else {
        // Room for the peak and the last sample besides the strided ones.
        let room = opts.max_curve_points.saturating_sub(3).max(1);
        count.div_ceil(room).max(1)
    };
    let mut idx: Vec<usize> = (0..count).step_by(stride).collect();
    idx.push(kp);
    idx.push(ke);
    idx.sort_unstable();
    idx.dedup();
    Curves {
        index: idx.iter().map(|&k| k + k0).collect(),
        time_s: idx.iter().map(|&k| t(k)).collect(),
        force_n: idx.iter().map(|&k| f(k)).collect(),
        velocity_m_s: idx.iter().map(|&k| v(k)).collect(),
        deflection_m: idx.iter().map(|&k| d(k)).collect(),
        energy_j: idx.iter().map(|&k| e(k)).collect(),
        stride,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rig::Impact;
    use crate::rig::GRAVITY_M_S2;
    use crate::signal::Noise;
    use crate::simulate::{simulate, Scenario};
    use rand::SeedableRng;
    use rand_distr::{Distribution, StandardNormal};

    fn range(x: &[f64]) -> f64 {
        let (lo, hi) = x
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &v| {
                (a.min(v), b.max(v))
            });
        hi - lo
    }

    fn input(force: &[f64], fs: f64, k0: usize, m: Estimate, v: Estimate) -> AnalysisInput<'_> {
        AnalysisInput {
            force_n: force,
            sample_rate_hz: fs,
            contact_index: k0,
            mass_kg: m,
            velocity_m_s: v,
            mass_velocity_correlation: 0.0,
            options: AnalysisOptions::default(),
            curves: true,
        }
    }

    const fn est(value: f64, sigma: f64) -> Estimate {
        Estimate { value, sigma }
    }

    /// A half-sine pulse F = A sin(pi t / T) on a rigid mass; 1 MHz, 1 ms of zero baseline.
    struct HalfSine {
        a: f64,
        tp: f64,
        m: f64,
        v0: f64,
        fs: f64,
        k0: usize,
        force: Vec<f64>,
    }

    impl HalfSine {
        fn new(a: f64, tp: f64, m: f64, v0: f64) -> HalfSine {
            let fs = 1.0e6;
            let k0 = 1000;
            let n = k0 + (tp * fs) as usize + 2000;
            let force = (0..n)
                .map(|i| {
                    let t = (i as f64 - k0 as f64) / fs;
                    if (0.0..=tp).contains(&t) {
                        a * (std::f64::consts::PI * t / tp).sin()
                    } else {
                        0.0
                    }
                })
                .collect();
            HalfSine {
                a,
                tp,
                m,
                v0,
                fs,
                k0,
                force,
            }
        }

        /// Closed-form (I, J) at t (inside or after the pulse).
        fn ij(&self, t: f64) -> (f64, f64) {
            let pi = std::f64::consts::PI;
            let w = self.a * self.tp / pi;
            if t <= self.tp {
                (
                    w * (1.0 - (pi * t / self.tp).cos()),
                    w * (t - self.tp / pi * (pi * t / self.tp).sin()),
                )
            } else {
                let (i_end, j_end) = (2.0 * w, w * self.tp);
                (i_end, j_end + i_end * (t - self.tp))
            }
        }

        fn v(&self, t: f64) -> f64 {
            self.v0 + GRAVITY_M_S2 * t - self.ij(t).0 / self.m
        }

        fn d(&self, t: f64) -> f64 {
            self.v0 * t + 0.5 * GRAVITY_M_S2 * t * t - self.ij(t).1 / self.m
        }

        /// The standards' form, m (v0^2 - v^2) / 2 + m g d, not the one the code uses.
        fn e(&self, t: f64) -> f64 {
            let v = self.v(t);
            0.5 * self.m * (self.v0 * self.v0 - v * v) + self.m * GRAVITY_M_S2 * self.d(t)
        }
    }

    #[test]
    fn half_sine_on_a_rigid_mass_matches_the_closed_form() {
        let p = HalfSine::new(20_000.0, 0.005, 20.0, 2.0);
        let mut inp = input(&p.force, p.fs, p.k0, est(p.m, 0.0), est(p.v0, 0.0));
        inp.options.full_resolution = true;
        let a = analyse(&inp).expect("analysis");
        let c = &a.curves;
        assert_eq!(c.stride, 1);
        assert!(a.contact_ended);
        let want_v: Vec<f64> = c.time_s.iter().map(|&t| p.v(t)).collect();
        let want_d: Vec<f64> = c.time_s.iter().map(|&t| p.d(t)).collect();
        let want_e: Vec<f64> = c.time_s.iter().map(|&t| p.e(t)).collect();
        for (name, got, want) in [
            ("velocity", &c.velocity_m_s, &want_v),
            ("deflection", &c.deflection_m, &want_d),
            ("energy", &c.energy_j, &want_e),
        ] {
            let r = range(want);
            let worst = got
                .iter()
                .zip(want)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f64::max);
            assert!(worst <= 1e-6 * r, "{name}: {worst:e} of range {r}");
        }
        let t_end = a.contact_duration_s.value;
        assert!((a.impulse_n_s.value - p.ij(t_end).0).abs() <= 1e-6 * p.ij(p.tp).0);
        assert!((a.peak_force_n.value - p.a).abs() <= 1e-9 * p.a);
        assert!((a.time_of_peak_s.value - p.tp / 2.0).abs() < 1.5e-6);
        // The contact ends where the force falls below 1% of the peak: sin = 0.01, 16 us
        // before T, within the 0.1 ms smoothing half-width.
        assert!((t_end - p.tp).abs() < 1.2e-4, "{t_end}");
        let r_e = range(&want_e);
        assert!((a.absorbed_energy_j.value - p.e(t_end)).abs() <= 1e-6 * r_e);
        assert!((a.rebound_velocity_m_s.value + p.v(t_end)).abs() <= 1e-6 * p.v0);
        // Largest deflection where v = 0: bisection on the closed form.
        let (mut lo, mut hi) = (0.0, p.tp);
        for _ in 0..80 {
            let mid = 0.5 * (lo + hi);
            if p.v(mid) > 0.0 {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        let dmax = p.d(lo);
        assert!(
            (a.max_deflection_m.value - dmax).abs() <= 1e-6 * dmax,
            "{} vs {dmax}",
            a.max_deflection_m.value
        );
        assert!((a.time_of_max_deflection_s - lo).abs() < 1.5e-6);
        // Energy balance: absorbed = impact energy - rebound energy + m g d_end.
        let u = a.rebound_velocity_m_s.value;
        let balance = 0.5 * p.m * (p.v0 * p.v0 - u * u) + p.m * GRAVITY_M_S2 * p.d(t_end);
        assert!((a.absorbed_energy_j.value - balance).abs() <= 1e-6 * r_e);
        assert!(a.coefficient_of_restitution.value > 0.0);
        assert_eq!(a.impulse_n_s.basis, Basis::Measured);
        assert_eq!(a.absorbed_energy_j.basis, Basis::Identification);
    }

    #[test]
    fn curves_are_decimated_to_the_bound_and_keep_peak_and_end() {
        let p = HalfSine::new(20_000.0, 0.005, 20.0, 2.0);
        let a = analyse(&input(&p.force, p.fs, p.k0, est(p.m, 0.1), est(p.v0, 0.01)))
            .expect("analysis");
        let c = &a.curves;
        assert!(c.time_s.len() <= 512, "{}", c.time_s.len());
        assert!(c.time_s.len() > 400, "{}", c.time_s.len());
        assert!(c.stride > 1);
        assert!(c.force_n.contains(&a.peak_force_n.value));
        assert_eq!(c.time_s.last().copied(), Some(a.contact_duration_s.value));
        assert!(c.time_s.windows(2).all(|w| w[1] > w[0]));
    }

    /// The reference rig's simulator over the map's range: the analysis of the 1%-noise force
    /// with the true mass and velocity against the simulator's own mass velocity,
    /// displacement and energy, within 0.5% of each history's range over the contact.
    #[test]
    fn simulated_impacts_agree_with_the_simulators_own_histories() {
        for (k, (m, h)) in [
            (10.0, 0.05),
            (25.0, 0.2),
            (40.0, 0.35),
            (55.0, 0.5),
            (15.0, 0.5),
        ]
        .into_iter()
        .enumerate()
        {
            let mut sc = Scenario::new(Impact::with_drop_height(m, h));
            // The gas spring holds the heaviest mass for about 0.2 s.
            sc.duration_s = 0.4;
            sc.pretrigger_s = 0.005;
            sc.noise = Some(Noise {
                force_rms_fraction: 0.01,
                acceleration_rms_fraction: 0.0,
                seed: 100 + k as u64,
            });
            let tr = simulate(&sc).expect("simulation").trace;
            let k0 = tr.contact_index();
            let v0 = (2.0 * GRAVITY_M_S2 * h).sqrt();
            let mut inp = input(
                &tr.contact_force_n,
                tr.sample_rate_hz,
                k0,
                est(m, 0.0),
                est(v0, 0.0),
            );
            inp.options.full_resolution = true;
            let a = analyse(&inp).expect("analysis");
            assert!(a.contact_ended, "m {m} h {h}: {:?}", a.warnings);
            let c = &a.curves;
            let u1_0 = tr.mass_displacement_m[k0];
            let idx = &c.index;
            let sim_v: Vec<f64> = idx.iter().map(|&i| tr.mass_velocity_m_s[i]).collect();
            let sim_d: Vec<f64> = idx
                .iter()
                .map(|&i| tr.mass_displacement_m[i] - u1_0)
                .collect();
            let sim_e: Vec<f64> = idx
                .iter()
                .zip(&sim_v)
                .zip(&sim_d)
                .map(|((_, &v), &d)| 0.5 * m * (v0 * v0 - v * v) + m * GRAVITY_M_S2 * d)
                .collect();
            for (name, got, want) in [
                ("velocity", &c.velocity_m_s, &sim_v),
                ("displacement", &c.deflection_m, &sim_d),
                ("energy", &c.energy_j, &sim_e),
            ] {
                let r = range(want);
                let worst = got
                    .iter()
                    .zip(want)
                    .map(|(a, b)| (a - b).abs())
                    .fold(0.0, f64::max);
                println!(
                    "m {m} h {h}: {name} worst {:.4}% of range",
                    100.0 * worst / r
                );
                assert!(
                    worst <= 0.005 * r,
                    "m {m} h {h}: {name} off by {worst:e}, {:.3}% of its range {r:e}",
                    100.0 * worst / r
                );
            }
            // Energy: the work of the force on the mass, int F v dt, summed independently,
            // equals the absorbed energy; the mass leaves slower than it came.
            let mut work = 0.0;
            for w in 0..idx.len() - 1 {
                let (fa, fb) = (c.force_n[w], c.force_n[w + 1]);
                let (va, vb) = (c.velocity_m_s[w], c.velocity_m_s[w + 1]);
                work += 0.5 * (fa * va + fb * vb) * (c.time_s[w + 1] - c.time_s[w]);
            }
            let e_end = a.absorbed_energy_j.value;
            assert!(
                (work - e_end).abs() <= 0.005 * range(&c.energy_j),
                "m {m} h {h}: work {work} vs absorbed {e_end}"
            );
            assert!(
                e_end > 0.0
                    && e_end
                        < a.impact_energy_j.value + m * GRAVITY_M_S2 * a.max_deflection_m.value
            );
            assert!(
                a.coefficient_of_restitution.value > 0.0
                    && a.coefficient_of_restitution.value < 1.0
            );
            // The mass's own rebound in the simulator.
            let v_sim_end = tr.mass_velocity_m_s[idx[idx.len() - 1]];
            assert!(
                (a.rebound_velocity_m_s.value + v_sim_end).abs() <= 0.005 * range(&sim_v),
                "m {m} h {h}"
            );
        }
    }

    fn draw2(rng: &mut rand_pcg::Pcg64, rho: f64) -> (f64, f64) {
        let z1: f64 = StandardNormal.sample(rng);
        let z2: f64 = StandardNormal.sample(rng);
        (z1, rho * z1 + (1.0 - rho * rho).sqrt() * z2)
    }

    fn std(x: &[f64]) -> f64 {
        let (_, s) = mean_std(x);
        s
    }

    /// The linearised sigmas from (sigma_m, sigma_v0, rho) against the scatter of the same
    /// analysis over 2000 correlated (m, v0) draws, within 10%.
    #[test]
    fn mass_and_velocity_uncertainty_matches_a_monte_carlo() {
        let mut sc = Scenario::new(Impact::with_drop_height(30.0, 0.3));
        sc.duration_s = 0.4;
        sc.pretrigger_s = 0.005;
        let tr = simulate(&sc).expect("simulation").trace;
        let k0 = tr.contact_index();
        let (m, v0) = (30.0, (2.0 * GRAVITY_M_S2 * 0.3).sqrt());
        let (sm, sv, rho) = (0.6, 0.03, -0.4);
        let mut inp = input(
            &tr.contact_force_n,
            tr.sample_rate_hz,
            k0,
            est(m, sm),
            est(v0, sv),
        );
        inp.mass_velocity_correlation = rho;
        let a = analyse(&inp).expect("analysis");
        let pick = |a: &ImpactAnalysis| {
            [
                a.deflection_at_peak_m.value,
                a.energy_at_peak_j.value,
                a.max_deflection_m.value,
                a.absorbed_energy_j.value,
                a.rebound_velocity_m_s.value,
                a.coefficient_of_restitution.value,
                a.impact_energy_j.value,
            ]
        };
        let stated = [
            a.deflection_at_peak_m.sigma,
            a.energy_at_peak_j.sigma,
            a.max_deflection_m.sigma,
            a.absorbed_energy_j.sigma,
            a.rebound_velocity_m_s.sigma,
            a.coefficient_of_restitution.sigma,
            a.impact_energy_j.sigma,
        ];
        let mut rng = rand_pcg::Pcg64::seed_from_u64(7);
        let mut draws: Vec<[f64; 7]> = Vec::new();
        for _ in 0..2000 {
            let (z1, z2) = draw2(&mut rng, rho);
            let mut d = inp;
            d.mass_kg = est(m + sm * z1, 0.0);
            d.velocity_m_s = est(v0 + sv * z2, 0.0);
            let b = analyse(&d).expect("draw");
            draws.push(pick(&b));
        }
        let names = [
            "defl@peak",
            "E@peak",
            "max defl",
            "absorbed",
            "rebound",
            "COR",
            "E_impact",
        ];
        for q in 0..7 {
            let col: Vec<f64> = draws.iter().map(|d| d[q]).collect();
            let s = std(&col);
            let ratio = stated[q] / s;
            assert!(
                (0.9..=1.1).contains(&ratio),
                "{}: stated {} vs Monte Carlo {s}, ratio {ratio}",
                names[q],
                stated[q]
            );
        }
    }

    /// The noise sigmas (baseline RMS through the trapezoid sums) against the scatter over
    /// 400 noise realisations of one impact, within 10%.
    #[test]
    fn noise_uncertainty_matches_a_monte_carlo() {
        let mut sc = Scenario::new(Impact::with_drop_height(20.0, 0.25));
        sc.duration_s = 0.4;
        sc.pretrigger_s = 0.005;
        let clean = simulate(&sc).expect("simulation").trace;
        let k0 = clean.contact_index();
        let (m, v0) = (20.0, (2.0 * GRAVITY_M_S2 * 0.25).sqrt());
        let sigma = 0.01 * crate::signal::rms(&clean.contact_force_n[k0..]);
        let mut rng = rand_pcg::Pcg64::seed_from_u64(11);
        let mut cols: Vec<[f64; 5]> = Vec::new();
        let mut stated: Vec<[f64; 5]> = Vec::new();
        for _ in 0..400 {
            let mut f = clean.contact_force_n.clone();
            for v in f.iter_mut() {
                let z: f64 = StandardNormal.sample(&mut rng);
                *v += sigma * z;
            }
            let a = analyse(&input(
                &f,
                clean.sample_rate_hz,
                k0,
                est(m, 0.0),
                est(v0, 0.0),
            ))
            .expect("analysis");
            cols.push([
                a.impulse_n_s.value,
                a.absorbed_energy_j.value,
                a.rebound_velocity_m_s.value,
                a.max_deflection_m.value,
                a.peak_force_n.value,
            ]);
            stated.push([
                a.impulse_n_s.sigma_noise,
                a.absorbed_energy_j.sigma_noise,
                a.rebound_velocity_m_s.sigma_noise,
                a.max_deflection_m.sigma_noise,
                a.peak_force_n.sigma_noise,
            ]);
        }
        let names = ["impulse", "absorbed", "rebound", "max defl", "peak force"];
        for q in 0..4 {
            let col: Vec<f64> = cols.iter().map(|d| d[q]).collect();
            let s = std(&col);
            let st = stated.iter().map(|d| d[q]).sum::<f64>() / stated.len() as f64;
            let ratio = st / s;
            assert!(
                (0.9..=1.1).contains(&ratio),
                "{}: stated {st:e} vs Monte Carlo {s:e}, ratio {ratio}",
                names[q]
            );
        }
        // The peak force's sigma is one sample's noise (a raw maximum over noisy samples is
        // biased up instead; the scatter is smaller than sigma, not larger).
        let col: Vec<f64> = cols.iter().map(|d| d[4]).collect();
        assert!(std(&col) <= 1.1 * sigma, "{} vs {sigma}", std(&col));
    }

    #[test]
    fn bad_input_names_the_field() {
        let p = HalfSine::new(20_000.0, 0.005, 20.0, 2.0);
        let ok = input(&p.force, p.fs, p.k0, est(20.0, 0.1), est(2.0, 0.01));
        let mut i = ok;
        i.mass_kg = est(-1.0, 0.1);
        assert_eq!(analyse(&i).unwrap_err().field, "mass_kg.value");
        let mut i = ok;
        i.velocity_m_s = est(2.0, f64::NAN);
        assert_eq!(analyse(&i).unwrap_err().field, "velocity_m_s.sigma");
        let mut i = ok;
        i.contact_index = p.force.len();
        assert_eq!(analyse(&i).unwrap_err().field, "contact_index");
        let mut i = ok;
        i.mass_velocity_correlation = 1.5;
        assert_eq!(analyse(&i).unwrap_err().field, "mass_velocity_correlation");
        let mut i = ok;
        i.options.max_curve_points = 3;
        assert_eq!(analyse(&i).unwrap_err().field, "max_curve_points");
        let flat = vec![1.0; 5000];
        let e = analyse(&input(&flat, p.fs, 1000, est(20.0, 0.1), est(2.0, 0.1))).unwrap_err();
        assert_eq!(e.field, "force_n");
        let mut bad = p.force.clone();
        bad[17] = f64::INFINITY;
        let e = analyse(&input(&bad, p.fs, p.k0, est(20.0, 0.1), est(2.0, 0.1))).unwrap_err();
        assert_eq!(e.field, "force_n[17]");
    }

    #[test]
    fn a_cfc_filter_before_the_analysis_changes_little_of_a_smooth_pulse() {
        let mut sc = Scenario::new(Impact::with_drop_height(25.0, 0.2));
        sc.duration_s = 0.4;
        sc.pretrigger_s = 0.01;
        sc.noise = Some(Noise {
            force_rms_fraction: 0.05,
            acceleration_rms_fraction: 0.0,
            seed: 5,
        });
        let tr = simulate(&sc).expect("simulation").trace;
        let k0 = tr.contact_index();
        let v0 = (2.0 * GRAVITY_M_S2 * 0.2).sqrt();
        let raw = analyse(&input(
            &tr.contact_force_n,
            tr.sample_rate_hz,
            k0,
            est(25.0, 0.0),
            est(v0, 0.0),
        ))
        .expect("raw");
        let mut inp = input(
            &tr.contact_force_n,
            tr.sample_rate_hz,
            k0,
            est(25.0, 0.0),
            est(v0, 0.0),
        );
        inp.options.filter = Some(Cfc::Cfc180);
        let filt = analyse(&inp).expect("filtered");
        assert_eq!(filt.filter, Some(Cfc::Cfc180));
        // The filter removes most of the 5% noise from the peak's sigma ...
        assert!(filt.peak_force_n.sigma < 0.3 * raw.peak_force_n.sigma);
        // ... and keeps the energy (a low-pass leaves the integrals alone).
        let r = raw.absorbed_energy_j.value;
        assert!(
            (filt.absorbed_energy_j.value - r).abs() < 0.02 * r,
            "{} vs {r}",
            filt.absorbed_energy_j.value
        );
    }
}
