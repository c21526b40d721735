//! The "peak-to-peak" method of Section 5: mass from the impulse between the two instants
//! of zero relative velocity, velocity from the integrated piston acceleration.
//!
//! # Equations
//!
//! - Eq. 14: M1 = int_{t01}^{t11} F_C dt / (g (t11 - t01) - (V2^11 - V2^01)), where V2 is the
//!   piston velocity from Eq. 15, V2(t) = int_{t00}^{t} d2u2/dt2 dt (the piston is at rest
//!   before contact, so integrating from the first sample is the same).
//! - Velocity: at t11 both bodies move at V2^11, so V0 = V2^11 + int_{t00}^{t11} F_C dt / M1
//!   - g (t11 - t00) (the paper uses t11, once the mass is known).
//!
//! # The instants t01 and t11
//!
//! For an elastic contact the relative velocity vanishes exactly at the force extrema
//! (Eq. 17). For a damped contact (Eq. 18) and for real rubber it vanishes a little after
//! each peak (Section 5.2.2-5.2.3); the seed found the delays nearly independent of mass and
//! velocity. So t01 = (first peak) + dt1 and t11 = (second peak) + dt2, with the shifts
//! calibrated once per rig by [`calibrate`] and stored with the map.
//!
//! **Calibration.** From labelled impacts (simulated or measured: force, piston acceleration,
//! the known mass and velocity), the shifts are the pair (dt1, dt2) on a 5 us grid over
//! [0, 2 ms]^2 that minimises the mean squared relative mass error plus the mean squared
//! relative velocity error over the set. With simulated impacts this reproduces the true
//! zero crossings of the relative velocity; with measured ones it absorbs the rubber's
//! behaviour, as the seed did.

use serde::{Deserialize, Serialize};

use super::features::{extract, Cumulative, FeatureConfig, Features};
use super::IdentifyError;
use crate::rig::GRAVITY_M_S2;

/// Time shifts from the force peaks to the instants of zero relative velocity.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct Calibration {
    /// dt1: t01 = first peak + dt1 (s).
    pub first_shift_s: f64,
    /// dt2: t11 = second peak + dt2 (s).
    pub second_shift_s: f64,
    /// Impacts the shifts were calibrated on.
    pub impacts: usize,
    /// Mean relative mass error on those impacts after calibration.
    pub mean_mass_error: f64,
}

impl Calibration {
    /// No shifts: the elastic-contact case of Eq. 17.
    pub fn elastic() -> Calibration {
        Calibration {
            first_shift_s: 0.0,
            second_shift_s: 0.0,
            impacts: 0,
            mean_mass_error: f64::NAN,
        }
    }
}

/// The peak-to-peak estimate.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PeakToPeak {
    /// M1 (kg), Eq. 14.
    pub mass_kg: f64,
    /// V0 (m/s).
    pub velocity_m_s: f64,
    /// t01 (s from the first sample).
    pub t01_s: f64,
    /// t11 (s from the first sample).
    pub t11_s: f64,
    /// Impulse between t01 and t11 (N s).
    pub impulse_n_s: f64,
    /// Denominator of Eq. 14 (m/s).
    pub denominator_m_s: f64,
}

/// Fewest samples across the first force peak's half-width for the instants to be located.
pub const MIN_SAMPLES_PER_HALF_PEAK: f64 = 8.0;

/// Runs the method on force and piston acceleration sampled at `fs`, with features already
/// extracted from the force (onset, offset, peaks).
pub fn identify_with(
    force: &[f64],
    accel: &[f64],
    fs: f64,
    feat: &Features,
    cal: &Calibration,
) -> Result<PeakToPeak, IdentifyError> {
    let na = |why: String| IdentifyError::NotApplicable(why);
    if accel.len() != force.len() {
        return Err(na(
            "piston_acceleration_m_s2 must have as many samples as force_n".into(),
        ));
    }
    let half_width = feat.first_peak_s - feat.onset_s;
    if half_width * fs < MIN_SAMPLES_PER_HALF_PEAK {
        return Err(na(format!(
            "sampling too slow to locate the instants: {:.1} samples from onset to the first peak, at least {MIN_SAMPLES_PER_HALF_PEAK} needed",
            half_width * fs
        )));
    }
    let cf = Cumulative::new(force, feat.offset_n);
    // Accelerometer offset from the same baseline as the force.
    let a_off = if feat.baseline_samples >= 8 {
        accel[..feat.baseline_samples].iter().sum::<f64>() / feat.baseline_samples as f64
    } else {
        0.0
    };
    let ca = Cumulative::new(accel, a_off);
    identify_prepared(&cf, &ca, fs, feat, cal)
}

fn identify_prepared(
    cf: &Cumulative,
    ca: &Cumulative,
    fs: f64,
    feat: &Features,
    cal: &Calibration,
) -> Result<PeakToPeak, IdentifyError> {
    let na = |why: String| IdentifyError::NotApplicable(why);
    let (Some(p2_s), Some(_)) = (feat.second_peak_s, feat.second_peak_confirmed_s) else {
        return Err(na(
            "no second contact phase: the force shows no second peak".into(),
        ));
    };
    let t01 = feat.first_peak_s + cal.first_shift_s;
    let t11 = p2_s + cal.second_shift_s;
    let n = cf.len();
    if t11 * fs > (n - 1) as f64 || t11 <= t01 {
        return Err(na(
            "the trace ends before the second instant of zero relative velocity".into(),
        ));
    }
    let dt = 1.0 / fs;
    let start = (feat.onset_s * fs - 2.0).max(0.0);
    let (i01, i11) = (t01 * fs, t11 * fs);
    let impulse = cf.integral(i01, i11) * dt;
    let v2_01 = ca.integral(start, i01) * dt;
    let v2_11 = ca.integral(start, i11) * dt;
    let denom = GRAVITY_M_S2 * (t11 - t01) - (v2_11 - v2_01);
    if denom.is_nan() || impulse.is_nan() || denom <= 1e-6 || impulse <= 0.0 {
        return Err(na(format!(
            "ill-conditioned: velocity change {:.3e} m/s between the instants leaves no mass to solve for",
            denom
        )));
    }
    let mass = impulse / denom;
    let impulse_total = cf.integral(start, i11) * dt;
    let t00 = feat.onset_s;
    let velocity = v2_11 + impulse_total / mass - GRAVITY_M_S2 * (t11 - t00);
    Ok(PeakToPeak {
        mass_kg: mass,
        velocity_m_s: velocity,
        t01_s: t01,
        t11_s: t11,
        impulse_n_s: impulse,
        denominator_m_s: denom,
    })
}

/// How far the second peak is searched for (s from the window start): the extractor's window
/// for this method. A trace must reach this far past the impact.
pub const SEARCH_WINDOW_S: f64 = 0.04;

/// The extractor options of this method: the map's, with the window stretched to the
/// second-peak search horizon.
pub fn extraction_config(cfg: &FeatureConfig) -> FeatureConfig {
    FeatureConfig {
        window_s: SEARCH_WINDOW_S,
        ..*cfg
    }
}

/// Extracts the force features and runs the method.
pub fn identify(
    force: &[f64],
    accel: &[f64],
    fs: f64,
    cal: &Calibration,
) -> Result<PeakToPeak, IdentifyError> {
    let feat = extract(force, fs, &extraction_config(&FeatureConfig::default()))?;
    identify_with(force, accel, fs, &feat, cal)
}

/// One labelled impact for calibration: force, piston acceleration, the truth.
pub struct Labelled<'a> {
    /// Contact force (N).
    pub force: &'a [f64],
    /// Piston acceleration (m/s^2).
    pub accel: &'a [f64],
    /// Sampling rate (Hz).
    pub sample_rate_hz: f64,
    /// Known mass (kg).
    pub mass_kg: f64,
    /// Known impact velocity (m/s).
    pub velocity_m_s: f64,
}

/// Calibrates (dt1, dt2) on labelled impacts (see the module docs). Impacts to which the
/// method does not apply are skipped; an error if none is left.
pub fn calibrate(set: &[Labelled]) -> Result<Calibration, IdentifyError> {
    let cfg = extraction_config(&FeatureConfig::default());
    let prepared: Vec<(&Labelled, Features, Cumulative, Cumulative)> = set
        .iter()
        .filter(|l| l.force.len() == l.accel.len() && l.force.len() >= 32)
        .filter_map(|l| {
            extract(l.force, l.sample_rate_hz, &cfg)
                .ok()
                .map(|f| (l, f))
        })
        .filter(|(_, f)| f.second_peak_s.is_some())
        .map(|(l, f)| {
            let a_off = if f.baseline_samples >= 8 {
                l.accel[..f.baseline_samples].iter().sum::<f64>() / f.baseline_samples as f64
            } else {
                0.0
            };
            let (cf, ca) = (
                Cumulative::new(l.force, f.offset_n),
                Cumulative::new(l.accel, a_off),
            );
            (l, f, cf, ca)
        })
        .collect();
    if prepared.is_empty() {
        return Err(IdentifyError::NotApplicable(
            "no labelled impact has a second contact phase".into(),
        ));
    }
    let score = |d1: f64, d2: f64| -> (f64, f64, usize) {
        let cal = Calibration {
            first_shift_s: d1,
            second_shift_s: d2,
            impacts: 0,
            mean_mass_error: 0.0,
        };
        let (mut s, mut em, mut n) = (0.0, 0.0, 0usize);
        for (l, f, cf, ca) in &prepared {
            match identify_prepared(cf, ca, l.sample_rate_hz, f, &cal) {
                Ok(r) => {
                    let e_m = r.mass_kg / l.mass_kg - 1.0;
                    let e_v = r.velocity_m_s / l.velocity_m_s - 1.0;
                    s += e_m * e_m + e_v * e_v;
                    em += e_m.abs();
                    n += 1;
                }
                Err(_) => s += 1.0,
            }
        }
        (s / prepared.len() as f64, em / n.max(1) as f64, n)
    };
    // Coarse 50 us grid, then 5 us refinement around the best.
    let mut best = (0.0, 0.0, f64::INFINITY);
    for i in 0..=40 {
        for j in 0..=40 {
            let (d1, d2) = (i as f64 * 5e-5, j as f64 * 5e-5);
            let (s, _, _) = score(d1, d2);
            if s < best.2 {
                best = (d1, d2, s);
            }
        }
    }
    let (c1, c2) = (best.0, best.1);
    for i in -10..=10 {
        for j in -10..=10 {
            let (d1, d2) = (
                (c1 + i as f64 * 5e-6).max(0.0),
                (c2 + j as f64 * 5e-6).max(0.0),
            );
            let (s, _, _) = score(d1, d2);
            if s < best.2 {
                best = (d1, d2, s);
            }
        }
    }
    let (_, mean_err, n) = score(best.0, best.1);
    Ok(Calibration {
        first_shift_s: best.0,
        second_shift_s: best.1,
        impacts: n,
        mean_mass_error: mean_err,
    })
}
