//! How early the samples allow a decision: the Cramér-Rao bound on the mass and velocity
//! estimated from the sampled force (and the piston acceleration, when measured) up to each
//! instant, with the contact instant and the channels' offsets as nuisance parameters, against
//! the instant the anytime identification actually decides.
//!
//! # The bound
//!
//! The samples are y_i = f_i(theta) + e_i, e_i white with the channel's sigma, theta = (M1, V0,
//! t0, force offset[, acceleration offset]). With g_i = d f_i / d theta, the Fisher information
//! of the samples up to k is F_k = F_pre + sum_{i <= k} g_i g_i^T / sigma^2 (F_pre: the
//! pre-trigger baseline, which informs the offsets only), and no unbiased estimator from those
//! samples has a covariance below F_k^-1. The mass and velocity sensitivities are central
//! differences of the simulator (the seed's Eqs. 1-11) at +-0.1% of M1 and V0; the contact
//! instant's is -df/dt (a shift of the whole response); an offset's is 1. The earliest
//! instant is the first sample at which 2 sigma of both meet the anytime rule's tolerances
//! (by default 4% of the mass, 0.5% of the velocity).

use nalgebra::DMatrix;
use rayon::prelude::*;

use super::sensitivity::Table;
use crate::identify::anytime;
use crate::maps::MapFile;
use crate::validation::{default_impacts, measure};

use crate::identify::anytime::AnytimeOptions;
use crate::rig::Rig;
use crate::simulate::{self, StopRule, ValveSpec};
use crate::solver::Tolerances;
use crate::validation::{Impact, Measurement};

/// The bound at every sample from contact.
#[derive(Debug, Clone, PartialEq)]
pub struct Bound {
    /// Time after contact (s) of each sample.
    pub time_s: Vec<f64>,
    /// Lowest 1-sigma of an unbiased mass estimate from the samples up to then (kg).
    pub mass_sigma_kg: Vec<f64>,
    /// Lowest 1-sigma of an unbiased velocity estimate (m/s).
    pub velocity_sigma_m_s: Vec<f64>,
}

impl Bound {
    /// The first instant (s after contact) at which 2 sigma of the mass is at most
    /// `mass_tolerance` of `mass_kg` and 2 sigma of the velocity at most `velocity_tolerance`
    /// of `velocity_m_s`; `None` when the samples never allow it.
    pub fn earliest(&self, imp: &Impact, rule: &AnytimeOptions) -> Option<f64> {
        (0..self.time_s.len())
            .find(|&k| {
                2.0 * self.mass_sigma_kg[k] <= rule.mass_tolerance * imp.mass_kg
                    && 2.0 * self.velocity_sigma_m_s[k]
                        <= rule.velocity_tolerance * imp.velocity_m_s
            })
            .map(|k| self.time_s[k])
    }
}

/// The bound from per-sample sensitivities `g` (one row of parameters per sample, the mass and
/// velocity first), the noise sigma of each row and the prior information `prior` (the
/// pre-trigger's); `None` at the samples where the information is still singular (infinite).
pub fn bound_from_sensitivities(
    g: &[Vec<f64>],
    sigma: &[f64],
    prior: &DMatrix<f64>,
    dt: f64,
) -> Bound {
    let p = prior.nrows();
    let mut fisher = prior.clone();
    let mut out = Bound {
        time_s: Vec::with_capacity(g.len()),
        mass_sigma_kg: Vec::with_capacity(g.len()),
        velocity_sigma_m_s: Vec::with_capacity(g.len()),
    };
    for (k, (row, s)) in g.iter().zip(sigma).enumerate() {
        let w = 1.0 / (s * s);
        for a in 0..p {
            for b in 0..p {
                fisher[(a, b)] += w * row[a] * row[b];
            }
        }
        let (sm, sv) = match inverse_if_informed(&fisher) {
            Some(c) if c[(0, 0)] > 0.0 && c[(1, 1)] > 0.0 => (c[(0, 0)].sqrt(), c[(1, 1)].sqrt()),
            _ => (f64::INFINITY, f64::INFINITY),
        };
        out.time_s.push(k as f64 * dt);
        out.mass_sigma_kg.push(sm);
        out.velocity_sigma_m_s.push(sv);
    }
    out
}

/// The inverse of the information `fisher`, or `None` while some combination of the
/// parameters is not yet informed: scaled to unit diagonal (the parameters' units differ by
/// orders of magnitude), its smallest eigenvalue must be above 1e-12 of the largest.
fn inverse_if_informed(fisher: &DMatrix<f64>) -> Option<DMatrix<f64>> {
    let d: Vec<f64> = (0..fisher.nrows()).map(|i| fisher[(i, i)]).collect();
    if d.iter().any(|&x| !(x > 0.0 && x.is_finite())) {
        return None;
    }
    let scaled = DMatrix::from_fn(fisher.nrows(), fisher.ncols(), |a, b| {
        fisher[(a, b)] / (d[a] * d[b]).sqrt()
    });
    let eig = scaled.clone().symmetric_eigen().eigenvalues;
    let (lo, hi) = eig
        .iter()
        .fold((f64::INFINITY, 0.0f64), |(l, h), &e| (l.min(e), h.max(e)));
    if lo.is_nan() || lo <= 1e-12 * hi {
        return None;
    }
    let inv = scaled.try_inverse()?;
    Some(DMatrix::from_fn(inv.nrows(), inv.ncols(), |a, b| {
        inv[(a, b)] / (d[a] * d[b]).sqrt()
    }))
}

/// The Cramér-Rao bound of `imp` on `rig` measured as `meas` says (its rate, its duration
/// after contact, its noise as a fraction of each channel's RMS over that duration), with a
/// pre-trigger baseline of `pretrigger_s`; the acceleration used when `with_acceleration`.
pub fn bound(
    rig: &Rig,
    imp: &Impact,
    meas: &Measurement,
    pretrigger_s: f64,
    with_acceleration: bool,
) -> Result<Bound, crate::SimError> {
    let mut r = *rig;
    r.initial_gauge_pressure_pa = imp.pressure_pa;
    let fs = meas.sample_rate_hz;
    let run = |m: f64, v: f64| {
        simulate::run_with(
            &r,
            (m, v),
            &ValveSpec::Closed,
            &simulate::Recording {
                duration_s: meas.duration_s,
                sample_rate_hz: fs,
                stop: StopRule::Duration,
            },
            &Tolerances::default(),
        )
        .map(|s| (s.trace.contact_force_n, s.trace.piston_acceleration_m_s2))
    };
    let (m, v) = (imp.mass_kg, imp.velocity_m_s);
    let (hm, hv) = (1e-3 * m, 1e-3 * v);
    let nominal = run(m, v)?;
    let (mp, mm) = (run(m + hm, v)?, run(m - hm, v)?);
    let (vp, vm) = (run(m, v + hv)?, run(m, v - hv)?);
    let n = [&nominal.0, &mp.0, &mm.0, &vp.0, &vm.0]
        .iter()
        .map(|x| x.len())
        .min()
        .unwrap_or(0);
    let rms = |x: &[f64]| (x.iter().map(|a| a * a).sum::<f64>() / x.len().max(1) as f64).sqrt();
    let sigma_f = meas.force_noise * rms(&nominal.0[..n]);
    let sigma_a = meas.acceleration_noise * rms(&nominal.1[..n]);
    let dt = 1.0 / fs;
    // d/dt by central differences (one-sided at the ends; the force is 0 before contact).
    let slope = |x: &[f64], k: usize| {
        let before = if k == 0 { 0.0 } else { x[k - 1] };
        let after = if k + 1 < x.len() { x[k + 1] } else { x[k] };
        (after - before) / (2.0 * dt)
    };
    let use_a = with_acceleration && sigma_a > 0.0;
    let p = if use_a { 5 } else { 4 };
    let mut rows = Vec::with_capacity(if use_a { 2 * n } else { n });
    let mut sigmas = Vec::with_capacity(rows.capacity());
    let mut times = Vec::with_capacity(rows.capacity());
    for k in 0..n {
        let mut gf = vec![
            (mp.0[k] - mm.0[k]) / (2.0 * hm),
            (vp.0[k] - vm.0[k]) / (2.0 * hv),
            -slope(&nominal.0[..n], k),
            1.0,
        ];
        if use_a {
            gf.push(0.0);
            let ga = vec![
                (mp.1[k] - mm.1[k]) / (2.0 * hm),
                (vp.1[k] - vm.1[k]) / (2.0 * hv),
                -slope(&nominal.1[..n], k),
                0.0,
                1.0,
            ];
            rows.push(gf);
            sigmas.push(sigma_f);
            rows.push(ga);
            sigmas.push(sigma_a);
            times.push(k);
            times.push(k);
        } else {
            rows.push(gf);
            sigmas.push(sigma_f);
            times.push(k);
        }
    }
    // The baseline before contact: its samples inform the offsets (a force of 0, an
    // acceleration of 0 on the stop).
    let pre = (pretrigger_s * fs).round().max(0.0);
    let mut prior = DMatrix::zeros(p, p);
    prior[(3, 3)] = pre / (sigma_f * sigma_f);
    if use_a {
        prior[(4, 4)] = pre / (sigma_a * sigma_a);
    }
    let all = bound_from_sensitivities(&rows, &sigmas, &prior, dt);
    // One entry per sample: the last row of each sample (both channels read).
    let mut out = Bound {
        time_s: Vec::with_capacity(n),
        mass_sigma_kg: Vec::with_capacity(n),
        velocity_sigma_m_s: Vec::with_capacity(n),
    };
    for (j, &k) in times.iter().enumerate() {
        if times.get(j + 1) == Some(&k) {
            continue;
        }
        out.time_s.push(k as f64 * dt);
        out.mass_sigma_kg.push(all.mass_sigma_kg[j]);
        out.velocity_sigma_m_s.push(all.velocity_sigma_m_s[j]);
    }
    Ok(out)
}

/// The pre-trigger the study's bound assumes (s): the middle of the held-out traces' 1-5 ms.
pub const STUDY_PRETRIGGER_S: f64 = 0.003;

/// One held-out impact's decision against its bound.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Outcome {
    /// The bound's earliest instant from the force (s after contact; NaN: never).
    pub bound_s: f64,
    /// ... from the force and the acceleration.
    pub bound_both_s: f64,
    /// The anytime decision (s after contact; NaN: no answer).
    pub decision_s: f64,
    /// Relative errors of the decided mass and velocity.
    pub mass_error: f64,
    /// ...
    pub velocity_error: f64,
    /// Whether the stated 2-sigma interval holds the true mass / velocity.
    pub mass_covered: bool,
    /// ...
    pub velocity_covered: bool,
}

/// The outcomes of `n` held-out impacts (drawn with `seed` over the map's range, noise and
/// pre-trigger seeded by `seed` too) at `noise`, decided by `rule`.
pub fn outcomes(
    map: &MapFile,
    n: usize,
    noise: f64,
    seed: u64,
    rule: &AnytimeOptions,
) -> Vec<Outcome> {
    let meas = Measurement {
        force_noise: noise,
        acceleration_noise: noise,
        seed,
        ..Measurement::default()
    };
    default_impacts(n, seed)
        .into_par_iter()
        .enumerate()
        .filter_map(|(k, imp)| {
            let force = bound(&map.rig, &imp, &meas, STUDY_PRETRIGGER_S, false).ok()?;
            let both = bound(&map.rig, &imp, &meas, STUDY_PRETRIGGER_S, true).ok()?;
            let trace = measure(&map.rig, &imp, &meas, k).ok()?;
            let id = anytime::identify(&trace, map, rule).ok();
            let nan = f64::NAN;
            let (d, me, ve, mc, vc) = id.map_or((nan, nan, nan, false, false), |id| {
                let me = id.mass_kg / imp.mass_kg - 1.0;
                let ve = id.velocity_m_s / imp.velocity_m_s - 1.0;
                let u = &id.uncertainty;
                (
                    id.decision.map_or(nan, |d| d.time_s),
                    me,
                    ve,
                    (id.mass_kg - imp.mass_kg).abs() <= 2.0 * u.mass_kg,
                    (id.velocity_m_s - imp.velocity_m_s).abs() <= 2.0 * u.velocity_m_s,
                )
            });
            Some(Outcome {
                bound_s: force.earliest(&imp, rule).unwrap_or(nan),
                bound_both_s: both.earliest(&imp, rule).unwrap_or(nan),
                decision_s: d,
                mass_error: me,
                velocity_error: ve,
                mass_covered: mc,
                velocity_covered: vc,
            })
        })
        .collect()
}

/// The decision instants over `n` held-out impacts inside the map's range at `noise` (a
/// fraction of each channel's RMS): the bound's earliest instant from the force alone and with
/// the acceleration, and the anytime identification's decision under the same rule by each
/// estimator (`bins`, `waveform` with the acceleration), impact by impact (rows sorted by the
/// force bound).
pub fn study(map: &MapFile, n: usize, noise: f64, seed: u64) -> Table {
    let rule = AnytimeOptions::default();
    let waveform = AnytimeOptions {
        estimator: anytime::Estimator::Waveform,
        ..rule
    };
    let meas = Measurement {
        force_noise: noise,
        acceleration_noise: noise,
        ..Measurement::default()
    };
    let decided = |trace: &crate::identify::TraceInput, o: &AnytimeOptions| {
        anytime::identify(trace, map, o)
            .ok()
            .and_then(|id| id.decision.map(|d| d.time_s))
            .unwrap_or(f64::NAN)
    };
    let mut rows: Vec<[f64; 4]> = default_impacts(n, seed)
        .into_par_iter()
        .enumerate()
        .filter_map(|(k, imp)| {
            let force = bound(&map.rig, &imp, &meas, STUDY_PRETRIGGER_S, false).ok()?;
            let both = bound(&map.rig, &imp, &meas, STUDY_PRETRIGGER_S, true).ok()?;
            let trace = measure(&map.rig, &imp, &meas, k).ok()?;
            Some([
                force.earliest(&imp, &rule).unwrap_or(f64::NAN),
                both.earliest(&imp, &rule).unwrap_or(f64::NAN),
                decided(&trace, &rule),
                decided(&trace, &waveform),
            ])
        })
        .collect();
    rows.sort_by(|a, b| a[0].total_cmp(&b[0]));
    let median = |mut x: Vec<f64>| {
        x.sort_by(f64::total_cmp);
        x.get(x.len() / 2).copied().unwrap_or(f64::NAN)
    };
    let column_ms = |j: usize| {
        median(
            rows.iter()
                .map(|r| r[j] * 1e3)
                .filter(|x| x.is_finite())
                .collect(),
        )
    };
    // Decision over the bound each estimator is measured against: the force's for `bins`
    // (it reads the force alone), the force and acceleration's for `waveform`.
    let ratios = |j: usize, b: usize| -> Vec<f64> {
        rows.iter()
            .map(|r| r[j] / r[b])
            .filter(|x| x.is_finite())
            .collect()
    };
    let (bins_ratio, wave_ratio) = (ratios(2, 0), ratios(3, 1));
    let (nb, nw) = (bins_ratio.len(), wave_ratio.len());
    let summary = format!(
        "median: bound {:.2} ms (force), {:.2} ms (with the acceleration); decision {:.2} ms (bins), {:.2} ms (waveform); median decision / bound {:.2} (bins / force bound, {nb} impacts), {:.2} (waveform / force and acceleration bound, {nw} impacts), {:.2} (waveform / force bound)",
        column_ms(0),
        column_ms(1),
        column_ms(2),
        column_ms(3),
        median(bins_ratio),
        median(wave_ratio),
        median(ratios(3, 0)),
    );
    Table {
        name: format!("decision_limit_{:.0}pct", noise * 100.0),
        title: format!(
            "Earliest decision the samples allow (Cramér-Rao) and the anytime decisions, {} held-out impacts, {:.0}% noise",
            rows.len(),
            noise * 100.0
        ),
        x_label: "impact (sorted by the force bound)".into(),
        y_label: "time after contact (ms)".into(),
        columns: vec![
            "bound, force".into(),
            "bound, force and acceleration".into(),
            "anytime decision, bins estimator".into(),
            "anytime decision, waveform estimator".into(),
        ],
        rows: rows
            .iter()
            .enumerate()
            .map(|(i, r)| (i as f64, r.iter().map(|t| t * 1e3).collect()))
            .collect(),
        distributions: vec![summary],
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn orthogonal_sensitivities_give_the_closed_form() {
        // Two sinusoids and two constants... made orthogonal over the window: the bound of
        // each parameter is sigma / sqrt(sum of its sensitivity squared).
        let n = 400;
        let dt = 1e-4;
        let g: Vec<Vec<f64>> = (0..n)
            .map(|i| {
                let x = 2.0 * std::f64::consts::PI * i as f64 / n as f64;
                vec![x.sin(), x.cos(), (2.0 * x).sin(), 1.0]
            })
            .collect();
        let sigma = vec![0.5; n];
        let b = bound_from_sensitivities(&g, &sigma, &DMatrix::zeros(4, 4), dt);
        let (sm, sv) = (b.mass_sigma_kg[n - 1], b.velocity_sigma_m_s[n - 1]);
        let want = 0.5 / (n as f64 / 2.0).sqrt();
        assert!((sm / want - 1.0).abs() < 1e-9, "{sm} {want}");
        assert!((sv / want - 1.0).abs() < 1e-9, "{sv} {want}");
        // Singular before four samples: no bound.
        assert!(b.mass_sigma_kg[2].is_infinite());
    }

    #[test]
    fn the_bound_falls_with_time_scales_with_the_noise_and_the_acceleration_helps() {
        let rig = Rig::default();
        let imp = Impact {
            mass_kg: 30.0,
            velocity_m_s: (2.0 * 9.81 * 0.2f64).sqrt(),
            pressure_pa: 150_000.0,
        };
        let meas = Measurement::default();
        let b = bound(&rig, &imp, &meas, 0.003, false).unwrap();
        let finite: Vec<usize> = (0..b.time_s.len())
            .filter(|&k| b.mass_sigma_kg[k].is_finite())
            .collect();
        assert!(finite.len() > b.time_s.len() / 2);
        for w in finite.windows(2) {
            // More samples never know less (to rounding).
            assert!(b.mass_sigma_kg[w[1]] <= b.mass_sigma_kg[w[0]] * (1.0 + 1e-9));
            assert!(b.velocity_sigma_m_s[w[1]] <= b.velocity_sigma_m_s[w[0]] * (1.0 + 1e-9));
        }
        let twice = bound(
            &rig,
            &imp,
            &Measurement {
                force_noise: 2.0 * meas.force_noise,
                ..meas
            },
            0.003,
            false,
        )
        .unwrap();
        let k = b.time_s.len() - 1;
        assert!((twice.mass_sigma_kg[k] / b.mass_sigma_kg[k] - 2.0).abs() < 1e-6);
        let rule = AnytimeOptions::default();
        let t = b.earliest(&imp, &rule).expect("decidable within 50 ms");
        assert!(t > 0.0005 && t < 0.02, "earliest {t}");
        assert!(twice.earliest(&imp, &rule).unwrap_or(f64::INFINITY) >= t);
        let both = bound(&rig, &imp, &meas, 0.003, true).unwrap();
        assert!(both.mass_sigma_kg[k] <= b.mass_sigma_kg[k]);
        assert!(both.earliest(&imp, &rule).unwrap() <= t);
    }
}
