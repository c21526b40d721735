//! The measurement chain between the impact and the samples, as a request declares it
//! ([`Chain`]), and what the identification does with it (issue 22, part 3: hum and
//! coloured noise).
//!
//! With the mains frequency declared, [`condition`]:
//!
//! 1. finds the samples before contact (the pre-trigger baseline, up to 0.5 ms before the
//!    force rises through 5% of its range);
//! 2. fits the hum there by least squares: a constant, then a cosine and a sine at each
//!    harmonic of the mains frequency up to [`crate::signal::hum::MAX_HARMONICS`] (below
//!    0.45 fs), as nuisance parameters;
//! 3. fits the baseline's residual noise spectrum as an AR model (Yule-Walker, order by AIC,
//!    bounded: [`crate::signal::ar`]) and refits the hum with that spectrum for its covariance;
//! 4. subtracts the hum from the whole trace.
//!
//! The response map's features (the first peak and the window's bin means, offset removed)
//! are linear in the samples, so the AR model gives their noise covariance exactly up to the
//! shape of each functional ([`feature_covariance`]: a bin is a boxcar, the offset the
//! baseline's mean, the peak's parabola vertex a centred boxcar plus its zero-sum part), plus
//! what the hum's own estimate leaves ([`FeatureNoise`]). The identification whitens the
//! measured and the map's features alike by that covariance's Cholesky factor (generalised
//! least squares, a few Gauss-Newton steps from the ordinary solve): the reduced chi-square,
//! the fit verdict and the uncertainty then hold under coloured noise. Without a declared
//! mains frequency nothing changes: the baseline is only looked at for hum, and a warning
//! says when some is seen ([`undeclared_hum`]).

use std::ops::Range;

use nalgebra::{DMatrix, DVector, Matrix2, Vector2};
use serde::{Deserialize, Serialize};

use super::features::{self, FeatureConfig, Features, F_BINS, F_FIRST_PEAK};
use super::response_map::{Point, ResponseMap, Sensitivity};
use super::TraceInput;
use crate::error::InvalidField;
use crate::signal::ar::{self, ArModel};
use crate::signal::hum::{self, Harmonic, HumFit};

pub mod budget;
mod declared;
pub mod waveform;
pub use budget::{Budget, BudgetTerm, CalibratedField, CalibrationCovariance};
pub use declared::{Chain, Channel, ChannelChain, Daq};

/// What the identification removed and how it weighted the noise, as the answer reports it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct ChainReport {
    /// Mains frequency of the hum removed (Hz).
    pub mains_hz: f64,
    /// The harmonics estimated from the baseline and subtracted from the whole force trace.
    pub harmonics: Vec<Harmonic>,
    /// Samples of the baseline the hum and the noise spectrum were estimated from.
    pub baseline_samples: usize,
    /// The baseline's noise after the hum: its AR model.
    pub noise: NoiseReport,
    /// Anything to know about the removal (a baseline shorter than a mains period, ...).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub notes: Vec<String>,
}

/// The noise model of the baseline, as reported.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct NoiseReport {
    /// Order of the AR model (0: white).
    pub ar_order: usize,
    /// RMS of the baseline's noise after the hum (channel unit).
    pub rms: f64,
    /// RMS of the AR model's white innovation.
    pub innovation_rms: f64,
    /// Whether the features were whitened by the model (generalised least squares on the
    /// response map's waveform features, batch decision); false: the hum was removed only.
    pub whitened: bool,
    /// The whitened waveform fit that refined the features' answer (the samples themselves
    /// fitted with the rig's model, residual and Jacobian through the AR model's
    /// prediction-error filter: [`waveform`]); absent when it was not made.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub waveform: Option<waveform::WaveformReport>,
    /// Why the whitened waveform fit was not made or not used, when it was tried.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub waveform_skipped: Option<String>,
}

/// What the identification needs of the conditioning: the noise model and the hum fit.
#[derive(Debug, Clone, PartialEq)]
pub struct FeatureNoise {
    /// The baseline's noise after the hum.
    pub ar: ArModel,
    /// The hum fit (its coefficients' covariance enters the features').
    pub hum: HumFit,
    /// First sample of the whole trace the identification reads.
    pub read_from: usize,
    /// The baseline's last blocks ([`baseline_blocks`]) and their means, hum removed.
    pub blocks: Vec<((i64, i64), f64)>,
    /// The standard deviation of the baseline the extractor reads (from `read_from` to
    /// contact, hum removed; N): the floor of its trigger's
    /// ([`features::trigger_floored`]), so that slow noise a smoothing filter left is not
    /// taken for the impact's start.
    pub trigger_floor: f64,
}

/// A trace with its declared chain applied.
#[derive(Debug, Clone, PartialEq)]
pub struct Conditioned {
    /// The trace with the hum removed, from [`FeatureNoise::read_from`] on: what is
    /// identified ([`shift_times`] then counts its times from the whole trace's start).
    pub input: TraceInput,
    /// The whole trace with the hum removed (for the analysis).
    pub whole: TraceInput,
    /// What was done.
    pub report: ChainReport,
    /// The noise model for the features' covariance.
    pub noise: FeatureNoise,
}

/// The baseline before contact: from the end of any padding to 0.5 ms before the force first
/// rises through 5% of its range (walking back from where it first passes 30%).
pub fn baseline_range(force: &[f64], fs: f64) -> Range<usize> {
    let start = features::trigger(force).0.min(force.len());
    let x = &force[start..];
    if x.len() < 16 {
        return start..start;
    }
    let top = x.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let imax = x.iter().position(|&v| v == top).unwrap_or(0);
    let lo = x[..=imax].iter().copied().fold(f64::INFINITY, f64::min);
    let span = top - lo;
    let Some(up) = x.iter().position(|&v| v > lo + 0.3 * span) else {
        return start..start;
    };
    let mut r = up;
    while r > 0 && x[r - 1] > lo + 0.05 * span {
        r -= 1;
    }
    let guard = (5e-4 * fs).round() as usize;
    start..start + r.saturating_sub(guard)
}

/// Applies the declared chain to `input`: `None` when nothing is declared (the trace is used
/// as it is). The baseline must span at least half a mains period.
pub fn condition(
    input: &TraceInput,
    chain: &Chain,
    cfg: &FeatureConfig,
) -> Result<Option<Conditioned>, InvalidField> {
    let Some(f0) = chain.mains_hz else {
        return Ok(None);
    };
    let fs = input.sample_rate_hz;
    let force = &input.force_n;
    let range = baseline_range(force, fs);
    let n = range.len();
    // Below half a period the hum's sines and the level are too alike to be told apart.
    let needed = ((0.5 * fs / f0).ceil() as usize).max(32);
    if n < needed {
        return Err(InvalidField::new(
            "chain.mains_hz",
            format!(
                "hum cannot be estimated: the force has {:.1} ms of baseline before contact, accepted: at least half a mains period ({:.0} ms; one period or more, {:.0} ms, is better)",
                n as f64 / fs * 1e3,
                500.0 / f0,
                1e3 / f0
            ),
        ));
    }
    let k = hum::harmonic_count(fs, f0);
    let invalid = || {
        InvalidField::new(
            "chain.mains_hz",
            "hum cannot be estimated from this baseline (the least squares are singular)",
        )
    };
    let first = hum::fit(force, range.clone(), fs, f0, k, None).ok_or_else(invalid)?;
    let mut residual = force[range.clone()].to_vec();
    first.subtract_at(&mut residual, range.start);
    let model = ArModel::fit(&residual, ar::MAX_ORDER).ok_or_else(invalid)?;
    let fit = hum::fit(force, range.clone(), fs, f0, k, Some(&model)).ok_or_else(invalid)?;
    let mut cleaned = force.clone();
    fit.subtract(&mut cleaned);
    // The identification reads the trace from the last READ_BASELINE_S of the baseline (the
    // level at contact of slow noise is the recent one, and the extractor's causal trigger
    // learns from a local head); its times are shifted back to the whole trace's.
    let read_from = range
        .end
        .saturating_sub((READ_BASELINE_S * fs).round() as usize)
        .max(range.start);
    let read_base = &cleaned[read_from..range.end.max(read_from)];
    let trigger_floor = if read_base.len() >= 2 {
        crate::signal::mean_and_sd(read_base).1
    } else {
        0.0
    };
    let bin_len = (cfg.window_s * fs) / cfg.bins as f64;
    let blocks = baseline_blocks(&range, bin_len, BASELINE_BLOCKS)
        .into_iter()
        .map(|(a, b)| {
            let m = cleaned[a as usize..b as usize].iter().sum::<f64>() / (b - a) as f64;
            ((a, b), m)
        })
        .collect();
    let mut notes = Vec::new();
    if (n as f64) < fs / f0 {
        notes.push(format!(
            "the baseline ({:.1} ms) is shorter than a mains period ({:.1} ms): the hum is poorly determined, and its uncertainty is in the answer's",
            n as f64 / fs * 1e3,
            1e3 / f0
        ));
    }
    let report = ChainReport {
        mains_hz: f0,
        harmonics: fit.harmonics(),
        baseline_samples: n,
        noise: NoiseReport {
            ar_order: model.order(),
            rms: model.variance.max(0.0).sqrt(),
            innovation_rms: model.innovation_variance.max(0.0).sqrt(),
            whitened: false,
            waveform: None,
            waveform_skipped: None,
        },
        notes,
    };
    let whole = TraceInput {
        force_n: cleaned,
        ..input.clone()
    };
    Ok(Some(Conditioned {
        input: from_sample(&whole, read_from),
        whole,
        report,
        noise: FeatureNoise {
            ar: model,
            hum: fit,
            read_from,
            blocks,
            trigger_floor,
        },
    }))
}

/// `input` from sample `from` on, both channels (times then count from there).
pub fn from_sample(input: &TraceInput, from: usize) -> TraceInput {
    TraceInput {
        force_n: input.force_n[from.min(input.force_n.len())..].to_vec(),
        piston_acceleration_m_s2: input
            .piston_acceleration_m_s2
            .as_ref()
            .map(|a| a[from.min(a.len())..].to_vec()),
        ..input.clone()
    }
}

/// Counts an identification's times (made on [`Conditioned::input`]) from the whole trace's
/// first sample: `samples` earlier at `fs`.
pub fn shift_times(id: &mut super::Identification, samples: usize, fs: f64) {
    let dt = samples as f64 / fs;
    id.onset_s += dt;
    let f = &mut id.features;
    for t in [
        &mut f.onset_s,
        &mut f.reference_s,
        &mut f.window_start_s,
        &mut f.window_end_s,
        &mut f.first_peak_s,
    ] {
        *t += dt;
    }
    for t in [&mut f.second_peak_s, &mut f.second_peak_confirmed_s]
        .into_iter()
        .flatten()
    {
        *t += dt;
    }
    if f.baseline_samples > 0 {
        f.baseline_samples += samples;
    }
}

/// Without a declared mains frequency: the warning of a baseline that clearly hums (at 50 or
/// 60 Hz, more than 6 sigmas of its noise), never removed silently.
pub fn undeclared_hum(input: &TraceInput) -> Option<String> {
    let fs = input.sample_rate_hz;
    let range = baseline_range(&input.force_n, fs);
    let f = hum::detect(&input.force_n, range, fs, 6.0)?;
    let h = f.harmonics();
    let list: Vec<String> = h
        .iter()
        .filter(|h| h.amplitude > 3.0 * h.amplitude_sigma)
        .map(|h| format!("{:.0} Hz {:.3} N", h.frequency_hz, h.amplitude))
        .collect();
    Some(format!(
        "force_n: mains hum at {:.0} Hz is seen in the baseline ({}) and was not removed: declare chain.mains_hz {:.0} to remove it and weight the noise",
        f.mains_hz,
        list.join(", "),
        f.mains_hz
    ))
}

/// How much of the baseline the extractor reads after the hum is removed (s).
pub const READ_BASELINE_S: f64 = 0.005;

/// How many of the baseline's last blocks join the features ([`baseline_blocks`]).
pub const BASELINE_BLOCKS: usize = 4;

/// The last `count` blocks of `len` samples of the baseline the hum was fitted on, as
/// sample ranges (fewer when the baseline is shorter). Their means (offset removed) are
/// measured features whose map value is 0: through their correlation with the window's
/// features, generalised least squares reads the slow noise's level at contact from them.
pub fn baseline_blocks(r: &Range<usize>, len: f64, count: usize) -> Vec<(i64, i64)> {
    let len = len.round().max(1.0) as i64;
    (0..count as i64)
        .map(|j| (r.end as i64 - (j + 1) * len, r.end as i64 - j * len))
        .filter(|&(a, _)| a >= r.start as i64)
        .collect()
}

/// `e` with the undeclared-hum warning `w` appended to its message.
pub fn with_hum(e: super::IdentifyError, w: &str) -> super::IdentifyError {
    use super::IdentifyError as E;
    let add = |m: String| format!("{m} ({w})");
    match e {
        E::TooShort(m) => E::TooShort(add(m)),
        E::NoImpact(m) => E::NoImpact(add(m)),
        E::OnsetMissed(m) => E::OnsetMissed(add(m)),
        E::NotApplicable(m) => E::NotApplicable(add(m)),
        other => other,
    }
}

/// Running double sums of an autocovariance, for the covariance of two boxcar means in O(1).
struct BoxcarCov {
    c2: Vec<f64>,
    lag: i64,
}

impl BoxcarCov {
    fn new(gamma: &[f64], lag: usize) -> BoxcarCov {
        let l = lag as i64;
        let g = |t: i64| gamma.get(t.unsigned_abs() as usize).copied().unwrap_or(0.0);
        // c1[d + L] = sum_{tau = -L}^{d - 1} gamma(tau); c2[d + L] = sum_{u = -L}^{d - 1} c1(u).
        let len = (2 * l + 4) as usize;
        let mut c1 = vec![0.0; len];
        for i in 1..len {
            c1[i] = c1[i - 1] + g(i as i64 - 1 - l);
        }
        let mut c2 = vec![0.0; len];
        for i in 1..len {
            c2[i] = c2[i - 1] + c1[i - 1];
        }
        BoxcarCov { c2, lag: l }
    }

    fn c2(&self, d: i64) -> f64 {
        let i = (d + self.lag).clamp(0, self.c2.len() as i64 - 1) as usize;
        self.c2[i]
    }

    /// Covariance of the means over [a1, b1) and [a2, b2).
    fn cov(&self, (a1, b1): (i64, i64), (a2, b2): (i64, i64)) -> f64 {
        let d = (self.c2(b1 - a2 + 1) - self.c2(a1 - a2 + 1))
            - (self.c2(b1 - b2 + 1) - self.c2(a1 - b2 + 1));
        d / ((b1 - a1) * (b2 - a2)) as f64
    }
}

/// The noise covariance of the features `idx` (the first peak and bins) of `feat`, read from
/// a trace at `fs`, then of the means over the `extra` sample ranges (each minus the
/// baseline's): the AR model's (each feature a boxcar mean minus the baseline's), plus the
/// hum estimate's. `None` for another feature.
pub fn feature_covariance(
    feat: &Features,
    idx: &[usize],
    cfg: &FeatureConfig,
    fs: f64,
    noise: &FeatureNoise,
    extra: &[(i64, i64)],
) -> Option<DMatrix<f64>> {
    // The features' times count from the sample read first.
    let base = noise.read_from as f64;
    let ws = base + feat.window_start_s * fs;
    let bin_len = (feat.window_end_s - feat.window_start_s) * fs / cfg.bins as f64;
    let half = ((4e-4 * fs).round() as i64).max(2);
    let peak = (base + feat.first_peak_s * fs).round() as i64;
    let boxes: Vec<(i64, i64)> = idx
        .iter()
        .map(|&f| match f {
            F_FIRST_PEAK => Some((peak - half, peak + half + 1)),
            b if (F_BINS..F_BINS + cfg.bins).contains(&b) => {
                let j = (b - F_BINS) as f64;
                let a = (ws + j * bin_len).round() as i64;
                let e = ((ws + (j + 1.0) * bin_len).round() as i64).max(a + 1);
                Some((a, e))
            }
            _ => None,
        })
        .collect::<Option<Vec<_>>>()?;
    let boxes: Vec<(i64, i64)> = boxes.into_iter().chain(extra.iter().copied()).collect();
    let k = boxes.len();
    let hum = &noise.hum;
    let o = (
        noise.read_from as i64,
        (noise.read_from + feat.baseline_samples) as i64,
    );
    let has_offset = o.1 - o.0 >= 8;
    let lo = if has_offset {
        o.0
    } else {
        boxes.iter().map(|b| b.0).min()?
    };
    let hi = boxes.iter().map(|b| b.1).max()?;
    let lag = (hi - lo + 2).max(1) as usize;
    let gamma = noise.ar.autocovariance(lag);
    let bc = BoxcarCov::new(&gamma, lag);
    let mut c = DMatrix::<f64>::zeros(k, k);
    let v_off = if has_offset { bc.cov(o, o) } else { 0.0 };
    let with_off: Vec<f64> = boxes
        .iter()
        .map(|&b| if has_offset { bc.cov(b, o) } else { 0.0 })
        .collect();
    for i in 0..k {
        for j in 0..=i {
            let v = bc.cov(boxes[i], boxes[j]) - with_off[i] - with_off[j] + v_off;
            c[(i, j)] = v;
            c[(j, i)] = v;
        }
    }
    // The parabola's vertex beyond its centred mean: a zero-sum functional that sees the
    // spectrum near its own scale (1.25 / n of white noise's variance there).
    if let Some(p) = idx.iter().position(|&f| f == F_FIRST_PEAK) {
        let n = (2 * half + 1) as f64;
        let s = noise.ar.psd(std::f64::consts::PI / half as f64);
        c[(p, p)] += 1.25 * s / n;
    }
    // What the hum's estimate leaves: G Sigma G^T, G each feature's functional applied to
    // each harmonic's cosine and sine.
    let w = hum.omega();
    let nh = hum.coefficients.len();
    let mean_of = |(a, b): (i64, i64), om: f64| -> (f64, f64) {
        let n = (b - a) as usize;
        let (re, im) = sum_exp(om, a.max(0) as usize, n);
        (re / n as f64, im / n as f64)
    };
    let mut g = DMatrix::<f64>::zeros(k, 2 * nh);
    for h in 0..nh {
        let om = w * (h + 1) as f64;
        let off = if has_offset {
            mean_of(o, om)
        } else {
            (0.0, 0.0)
        };
        for (i, &b) in boxes.iter().enumerate() {
            let (cm, sm) = mean_of(b, om);
            g[(i, 2 * h)] = cm - off.0;
            g[(i, 2 * h + 1)] = sm - off.1;
        }
    }
    c += &g * &hum.covariance * g.transpose();
    Some(c)
}

/// sum over i in [s, s + n) of exp(j theta i), as (re, im).
fn sum_exp(theta: f64, s: usize, n: usize) -> (f64, f64) {
    let half = 0.5 * theta;
    let sh = half.sin();
    if sh.abs() < 1e-12 {
        return (n as f64, 0.0);
    }
    let mag = (n as f64 * half).sin() / sh;
    let ph = theta * s as f64 + half * (n as f64 - 1.0);
    (mag * ph.cos(), mag * ph.sin())
}

/// The generalised least-squares answer on the map.
#[derive(Debug, Clone, PartialEq)]
pub struct Gls {
    /// Mass (kg).
    pub mass_kg: f64,
    /// Velocity (m/s).
    pub velocity_m_s: f64,
    /// The map's features at the answer.
    pub features: Vec<f64>,
    /// Covariance of (mass, velocity): the whitened Fisher matrix's inverse, scaled by the
    /// reduced chi-square when above 1, then by the map's calibration factors.
    pub covariance: Matrix2<f64>,
    /// Reduced chi-square with the fit's model floor.
    pub reduced_chi_square: f64,
}

/// The question of [`gls`].
pub struct GlsInput<'a> {
    /// The response map.
    pub map: &'a ResponseMap,
    /// Pressure (Pa).
    pub pressure: f64,
    /// Feature indices.
    pub idx: &'a [usize],
    /// Their measured values.
    pub measured: &'a [f64],
    /// Measured values of further features whose map value is 0 (the baseline's blocks).
    pub extra: &'a [f64],
    /// The noise covariance of the features, then of the further ones.
    pub covariance: &'a DMatrix<f64>,
}

/// Generalised least squares on the map at `pressure`: the measured features `measured`
/// (indices `idx`) and the map's, whitened alike by the Cholesky factor of `c` (the features'
/// noise covariance, plus 1e-4 of each feature in quadrature), by Gauss-Newton steps from
/// `start` kept in the map's box. The reduced chi-square adds `fit_floor` of each feature
/// (the map's interpolation) instead.
pub fn gls(
    q: &GlsInput,
    start: (f64, f64),
    factor: Option<super::SigmaScale>,
    fit_floor: f64,
) -> Option<Gls> {
    let (rm, pressure, idx, c) = (q.map, q.pressure, q.idx, q.covariance);
    let k = idx.len();
    let measured: Vec<f64> = q.measured.iter().chain(q.extra).copied().collect();
    let n = measured.len();
    let top = q.measured.iter().fold(0.0f64, |a, v| a.max(v.abs()));
    let est_floor: Vec<f64> = vec![1e-4 * top; n];
    let ch = floored_cholesky(c, &est_floor, 1.0)?;
    let l = ch.l();
    let mut out = Sensitivity {
        features: vec![0.0; k],
        d_mass: vec![0.0; k],
        d_velocity: vec![0.0; k],
    };
    let (mut dm_all, mut dv_all) = (vec![0.0; n], vec![0.0; n]);
    let (mut m, mut v) = start;
    let mut fisher = Matrix2::zeros();
    let mut r = measured.clone();
    // The map's features and their derivatives at (m, v), and the residual there.
    let eval = |m: f64, v: f64, out: &mut Sensitivity, r: &mut [f64]| {
        let at = Point {
            pressure_pa: pressure,
            mass_kg: m,
            velocity_m_s: v,
        };
        rm.eval(at, idx, out);
        for j in 0..k {
            r[j] = measured[j] - out.features[j];
        }
    };
    for step in 0..6 {
        eval(m, v, &mut out, &mut r);
        dm_all[..k].copy_from_slice(&out.d_mass);
        dv_all[..k].copy_from_slice(&out.d_velocity);
        let w = |x: &[f64]| l.solve_lower_triangular(&DVector::from_column_slice(x));
        let (rw, dm, dv) = (w(&r)?, w(&dm_all)?, w(&dv_all)?);
        fisher = Matrix2::new(dm.dot(&dm), dm.dot(&dv), dm.dot(&dv), dv.dot(&dv));
        if step == 5 {
            break;
        }
        let g = Vector2::new(dm.dot(&rw), dv.dot(&rw));
        let d = fisher.try_inverse()? * g;
        let (m1, v1) = (
            (m + d[0]).clamp(rm.mass.min(), rm.mass.max()),
            (v + d[1]).clamp(rm.velocity.min(), rm.velocity.max()),
        );
        let small = (m1 - m).abs() < 1e-7 * m.abs() && (v1 - v).abs() < 1e-8 * v.abs();
        (m, v) = (m1, v1);
        if small {
            eval(m, v, &mut out, &mut r);
            break;
        }
    }
    let dof = (n as f64 - 2.0).max(1.0);
    let chi2 = quadratic(&ch, &r) / dof;
    let cov = super::stated_covariance(&fisher, chi2, factor, (m, v));
    let fit_scale: Vec<f64> = (0..n)
        .map(|j| if j < k { fit_floor * measured[j] } else { 0.0 })
        .collect();
    let fit = floored_cholesky(c, &fit_scale, 1.0)?;
    Some(Gls {
        mass_kg: m,
        velocity_m_s: v,
        features: out.features,
        covariance: cov,
        reduced_chi_square: quadratic(&fit, &r) / dof,
    })
}

/// Cholesky factor of `c` with `floor * |y|` added in quadrature on the diagonal.
pub fn floored_cholesky(
    c: &DMatrix<f64>,
    y: &[f64],
    floor: f64,
) -> Option<nalgebra::Cholesky<f64, nalgebra::Dyn>> {
    let mut m = c.clone();
    for (j, v) in y.iter().enumerate() {
        m[(j, j)] += (floor * v).powi(2) + 1e-24;
    }
    m.cholesky()
}

/// r^T C^-1 r for the Cholesky factor of C.
pub fn quadratic(ch: &nalgebra::Cholesky<f64, nalgebra::Dyn>, r: &[f64]) -> f64 {
    let l = ch.l();
    let z = l
        .solve_lower_triangular(&DVector::from_column_slice(r))
        .unwrap_or_else(|| DVector::from_element(r.len(), f64::INFINITY));
    z.norm_squared()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn boxcar_covariances_match_the_double_sums() {
        let m = ArModel {
            coefficients: vec![0.9, -0.2],
            innovation_variance: 1.5,
            variance: 0.0,
        };
        let lag = 400;
        let g = m.autocovariance(lag);
        let bc = BoxcarCov::new(&g, lag);
        let gam = |d: i64| g.get(d.unsigned_abs() as usize).copied().unwrap_or(0.0);
        for (a, b) in [
            ((0, 50), (30, 120)),
            ((10, 11), (10, 11)),
            ((100, 180), (0, 90)),
        ] {
            let mut direct = 0.0;
            for n in a.0..a.1 {
                for k in b.0..b.1 {
                    direct += gam(n - k);
                }
            }
            direct /= ((a.1 - a.0) * (b.1 - b.0)) as f64;
            let got = bc.cov(a, b);
            assert!(
                (got - direct).abs() < 1e-9 * direct.abs().max(1.0),
                "{a:?} {b:?}: {got} {direct}"
            );
        }
    }

    #[test]
    fn the_chain_is_validated_naming_the_field() {
        assert!(Chain::default().validate().is_ok() && Chain::default().is_ideal());
        let at = |f| Chain {
            mains_hz: Some(f),
            ..Chain::default()
        };
        for f in [50.0, 60.0] {
            assert!(at(f).validate().is_ok());
        }
        for f in [0.0, 55.0, f64::NAN, -50.0] {
            let e = at(f).validate().unwrap_err();
            assert_eq!(e.field, "chain.mains_hz");
        }
        let e = serde_json::from_str::<Chain>(r#"{"mains": 50}"#).unwrap_err();
        assert!(e.to_string().contains("mains"), "{e}");
    }
}
