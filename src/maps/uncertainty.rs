//! Honest uncertainty: the stated one-sigma values of a map's identifications, calibrated on
//! held-out impacts when the map is built.
//!
//! The response map's sigma comes from the features' sensitivity and the baseline noise
//! (the Fisher information of Eq. 21's features); it misses the map's own interpolation error
//! and the ill-conditioning that noise alone does not show, so on held-out impacts the truth
//! fell inside the 2-sigma interval for only about 70% of masses. Peak-to-peak's sigma was a
//! constant fraction, blind to how the noise moves the instants t01 and t11.
//!
//! A map build therefore identifies [`IMPACTS_PER_NOISE`] held-out impacts at 1% and as many
//! at 3% noise (seeded, uniform inside the map's range, never on nodes, random pre-trigger and
//! offset: [`crate::validation`]) with the map as stored, and records:
//!
//! - for the response map, per feature set and for mass and velocity, a factor f and a floor
//!   s (a fraction of the estimate) of the stated sigma sqrt((f sigma_F)^2 + (s x)^2), which
//!   make the 95th percentile of |error| / sigma equal 2 (so that the 2-sigma interval holds
//!   about 95%) at every noise level alike: the 1% impacts are identified again at
//!   [`QUIET_NOISE`], where the map's own error, which does not shrink with the noise,
//!   dominates ([`factor_and_floor`]); drop height and energy follow from the covariance;
//! - for peak-to-peak, a relative sigma a + b n in the relative force noise n (a line through
//!   the median relative errors of the quieter and the noisier half), scaled the same way.
//!
//! `tests/it/identification.rs` checks the coverage on another seeded set.

use rayon::prelude::*;

use crate::identify::features::{FeatureSet, F_FIRST_PEAK};
use crate::identify::{self, Method, Options, UncertaintyCalibration};
use crate::rig::drop_height_from_velocity;
use crate::validation::{measure_through, random_impacts, Impact, Measurement};

use super::MapFile;

/// Held-out impacts per noise level.
pub const IMPACTS_PER_NOISE: usize = 120;
/// Noise levels (fraction of each channel's RMS).
pub const NOISE_LEVELS: [f64; 2] = [0.01, 0.03];

/// The noise of the quiet copies of the first level's impacts, which measure the map's own
/// error: small beside the noise levels, yet enough that the fit weighs the features as a
/// noisy trace's fit does (a noiseless trace's features would be weighed by their floors).
const QUIET_NOISE: f64 = 0.003;

/// The quantile of |error| / sigma that peak-to-peak's scale puts at 2.
const P2P_QUANTILE: f64 = 0.90;

const SETS: [FeatureSet; 3] = [
    FeatureSet::Waveform,
    FeatureSet::Peaks,
    FeatureSet::MaxIntegral,
];

/// One response-map answer of a held-out impact, for mass or velocity: |error|, the
/// noise-derived sigma and the estimate.
#[derive(Clone, Copy)]
struct Answer {
    error: f64,
    sigma: f64,
    estimate: f64,
}

impl Answer {
    /// |error| / sigma under factor `f` and floor `s` (a fraction of the estimate).
    fn z(&self, f: f64, s: f64) -> f64 {
        self.error / ((f * self.sigma).powi(2) + (s * self.estimate).powi(2)).sqrt()
    }
}

/// What one held-out impact gave: its noise level's index in [`NOISE_LEVELS`]; per feature
/// set the (mass, velocity) answers; for peak-to-peak the relative errors and the relative
/// noise.
struct Sample {
    level: usize,
    z: [Option<[Answer; 2]>; 3],
    /// Per feature set the answers for the same impact at [`QUIET_NOISE`] (the impacts of
    /// the first level only), where the map's own error dominates.
    quiet: [Option<[Answer; 2]>; 3],
    p2p: Option<([f64; 2], f64)>,
    /// Anytime estimates: (bins, [mass z, velocity z]).
    any: Vec<(usize, [f64; 2])>,
}

fn quantile(mut x: Vec<f64>, q: f64) -> Option<f64> {
    if x.is_empty() {
        return None;
    }
    x.sort_by(f64::total_cmp);
    Some(x[(((x.len() - 1) as f64) * q).round() as usize])
}

/// The calibration of `map` (built with no calibration yet); `None` when too few held-out
/// impacts could be identified to measure it.
pub fn calibrate(map: &MapFile) -> Option<UncertaintyCalibration> {
    let samples = held_out_samples(map);
    if samples.len() < 40 {
        return None;
    }
    let (response_map, response_map_floor) = response_map_factors(&samples);
    let p2p: Vec<([f64; 2], f64)> = samples.iter().filter_map(|s| s.p2p).collect();
    let peak_to_peak = peak_to_peak_model(&p2p);
    let corr = peak_to_peak_correlation(&p2p, &peak_to_peak);
    let anytime = anytime_factors(&samples, map.features.bins, response_map[0]);
    Some(UncertaintyCalibration {
        response_map,
        response_map_floor,
        peak_to_peak,
        peak_to_peak_correlation: corr,
        impacts: samples.len(),
        anytime,
    })
}

/// The held-out impacts: [`IMPACTS_PER_NOISE`] at each of [`NOISE_LEVELS`], inside the map's
/// range shrunk by 3% at each end, identified in parallel (honouring the caller's
/// cancellation); those that could not be measured are left out.
fn held_out_samples(map: &MapFile) -> Vec<Sample> {
    let rm = &map.map;
    let shrink = |lo: f64, hi: f64| (lo + 0.03 * (hi - lo), hi - 0.03 * (hi - lo));
    let mass = shrink(rm.mass.min(), rm.mass.max());
    let (v0, v1) = shrink(rm.velocity.min(), rm.velocity.max());
    let drop = (drop_height_from_velocity(v0), drop_height_from_velocity(v1));
    let pressure = (rm.pressure.min(), rm.pressure.max());
    let token = crate::cancel::current();
    NOISE_LEVELS
        .iter()
        .enumerate()
        .flat_map(|(j, &noise)| {
            random_impacts(IMPACTS_PER_NOISE, 7_001 + j as u64, mass, drop, pressure)
                .into_iter()
                .enumerate()
                .map(move |(k, imp)| (j, noise, k + j * IMPACTS_PER_NOISE, imp))
        })
        .collect::<Vec<_>>()
        .into_par_iter()
        .filter_map(|(j, noise, k, imp)| {
            crate::cancel::scope(token.as_ref(), || Sample::measure(map, noise, k, &imp))
                .map(|s| Sample { level: j, ..s })
        })
        .collect()
}

impl Sample {
    /// Impact `k` measured at `noise` and identified with `map` by each feature set, by
    /// peak-to-peak and by the anytime path.
    fn measure(map: &MapFile, noise: f64, k: usize, imp: &Impact) -> Option<Sample> {
        let meas = Measurement {
            force_noise: noise,
            acceleration_noise: noise,
            seed: 4_242 + k as u64,
            ..Measurement::default()
        };
        let t = measure_through(&map.rig, imp, &meas, k, &map.chain()).ok()?;
        let answers = |t: &crate::identify::TraceInput| {
            let mut z = [None; 3];
            for (i, set) in SETS.iter().enumerate() {
                let opts = Options {
                    method: Method::ResponseMap,
                    feature_set: *set,
                };
                if let Ok(r) = identify::identify(t, map, &opts) {
                    let (sm, sv) = (r.uncertainty.mass_kg, r.uncertainty.velocity_m_s);
                    if sm > 0.0 && sv > 0.0 && sm.is_finite() && sv.is_finite() {
                        z[i] = Some([
                            Answer {
                                error: (r.mass_kg - imp.mass_kg).abs(),
                                sigma: sm,
                                estimate: r.mass_kg.abs(),
                            },
                            Answer {
                                error: (r.velocity_m_s - imp.velocity_m_s).abs(),
                                sigma: sv,
                                estimate: r.velocity_m_s.abs(),
                            },
                        ]);
                    }
                }
            }
            z
        };
        let z = answers(&t);
        let quiet = if k < IMPACTS_PER_NOISE {
            let quiet = Measurement {
                force_noise: QUIET_NOISE,
                acceleration_noise: QUIET_NOISE,
                ..meas
            };
            measure_through(&map.rig, imp, &quiet, k, &map.chain())
                .map(|t| answers(&t))
                .unwrap_or_default()
        } else {
            [None; 3]
        };
        let p2p = identify::identify(
            &t,
            map,
            &Options {
                method: Method::PeakToPeak,
                ..Options::default()
            },
        )
        .ok()
        .map(|r| {
            let n = r.features.noise_rms_n / r.features.values[F_FIRST_PEAK].abs().max(1e-9);
            (
                [
                    r.mass_kg / imp.mass_kg - 1.0,
                    r.velocity_m_s / imp.velocity_m_s - 1.0,
                ],
                n,
            )
        });
        let any =
            identify::anytime::path(&t, &identify::HasReference::reference(map), imp.pressure_pa)
                .map(|es| {
                    es.iter()
                        .filter(|e| e.mass_sigma_kg > 0.0 && e.velocity_sigma_m_s > 0.0)
                        .map(|e| {
                            (
                                e.bins,
                                [
                                    (e.mass_kg - imp.mass_kg).abs() / e.mass_sigma_kg,
                                    (e.velocity_m_s - imp.velocity_m_s).abs()
                                        / e.velocity_sigma_m_s,
                                ],
                            )
                        })
                        .collect()
                })
                .unwrap_or_default();
        Some(Sample {
            level: 0,
            z,
            quiet,
            p2p,
            any,
        })
    }
}

/// The factor that puts the 95th percentile of `zs` at 2, clamped to [0.25, 50]; `None` with
/// fewer than 40 values.
fn factor_95(zs: Vec<f64>) -> Option<f64> {
    if zs.len() < 40 {
        return None;
    }
    quantile(zs, 0.95).map(|p95| (p95 / 2.0).clamp(0.25, 50.0))
}

/// Response map: per feature set and for (mass, velocity), the factor f and the floor s
/// ([`factor_and_floor`]); (1, 0) where fewer than 40 impacts were identified.
fn response_map_factors(samples: &[Sample]) -> ([[f64; 2]; 3], [[f64; 2]; 3]) {
    let mut factors = [[1.0; 2]; 3];
    let mut floors = [[0.0; 2]; 3];
    for i in 0..3 {
        for q in 0..2 {
            let noisy: Vec<&Answer> = samples
                .iter()
                .filter(|s| s.level + 1 == NOISE_LEVELS.len())
                .filter_map(|s| s.z[i].as_ref().map(|z| &z[q]))
                .collect();
            let quiet: Vec<&Answer> = samples
                .iter()
                .filter_map(|s| s.quiet[i].as_ref().map(|z| &z[q]))
                .collect();
            let all: Vec<&Answer> = samples
                .iter()
                .flat_map(|s| [s.z[i].as_ref(), s.quiet[i].as_ref()])
                .flatten()
                .map(|z| &z[q])
                .collect();
            if let Some((f, s)) = factor_and_floor(&all, &quiet, &noisy) {
                factors[i][q] = f;
                floors[i][q] = s;
            }
        }
    }
    (factors, floors)
}

/// The factor f and the floor s (a fraction of the estimate) of the stated sigma
/// sqrt((f sigma_F)^2 + (s x)^2). The map's own error (interpolation between its nodes)
/// does not shrink with the noise, so one factor pooled over the noise levels covers a quiet
/// trace too little and a noisy one too much. The floor is the smallest s at which the 95th
/// percentile of |z| of the `quiet` answers ([`QUIET_NOISE`]) is no more than the noisiest
/// level's (`noisy`), 0 where it is already; f puts the 95th percentile of `all` the
/// answers' |z| at 2 with that floor. `None` with fewer than 40 answers.
fn factor_and_floor(all: &[&Answer], quiet: &[&Answer], noisy: &[&Answer]) -> Option<(f64, f64)> {
    if all.len() < 40 {
        return None;
    }
    let p95 = |set: &[&Answer], f: f64, s: f64| {
        quantile(set.iter().map(|a| a.z(f, s)).collect(), 0.95).unwrap_or(0.0)
    };
    // > 0 while the quiet answers are covered less than the noisy ones.
    let gap = |s: f64| {
        let f = factor_with_floor(all, s);
        (f, p95(quiet, f, s) - p95(noisy, f, s))
    };
    let (f0, g0) = gap(0.0);
    if quiet.len() < 40 || noisy.len() < 40 || g0 <= 0.0 {
        return Some((f0, 0.0));
    }
    // At the quiet answers' 95th percentile of relative |error| over 2 the floor alone
    // covers them: the search's upper end.
    let mut hi = quantile(quiet.iter().map(|a| a.error / a.estimate).collect(), 0.95)? / 2.0;
    if !(hi > 0.0 && hi.is_finite()) || gap(hi).1 > 0.0 {
        return Some((f0, 0.0));
    }
    let mut lo = 0.0;
    for _ in 0..40 {
        let mid = 0.5 * (lo + hi);
        if gap(mid).1 > 0.0 {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    Some((factor_with_floor(all, hi), hi))
}

/// The smallest factor in [0.25, 50] that puts the 95th percentile of |z| at 2 with the
/// floor `s` (0.25 when even that covers more).
fn factor_with_floor(rows: &[&Answer], s: f64) -> f64 {
    let p95 = |f: f64| quantile(rows.iter().map(|a| a.z(f, s)).collect(), 0.95).unwrap_or(0.0);
    let (mut lo, mut hi) = (0.25, 50.0);
    if p95(lo) <= 2.0 {
        return lo;
    }
    for _ in 0..60 {
        let mid = 0.5 * (lo + hi);
        if p95(mid) > 2.0 {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    hi
}

/// Peak-to-peak: |r| = a + b n for (mass, velocity), a line through the median |r| of the
/// quieter and of the noisier half (outlier-tolerant), then scaled so that the
/// [`P2P_QUANTILE`] of |r| / (a + b n) is at 2. The defaults (5% and 0.5%) with fewer than 40
/// impacts.
fn peak_to_peak_model(p2p: &[([f64; 2], f64)]) -> [[f64; 2]; 2] {
    let mut peak_to_peak = [[0.05, 0.0], [0.005, 0.0]];
    if p2p.len() < 40 {
        return peak_to_peak;
    }
    for (q, ab) in peak_to_peak.iter_mut().enumerate() {
        // Median |r| in the lower and upper half of the noise: a line through them.
        let mut by_n: Vec<(f64, f64)> = p2p.iter().map(|(r, n)| (*n, r[q].abs())).collect();
        by_n.sort_by(|x, y| x.0.total_cmp(&y.0));
        let half = by_n.len() / 2;
        let med = |v: &[(f64, f64)]| {
            let n = quantile(v.iter().map(|x| x.0).collect(), 0.5).unwrap_or(0.0);
            let r = quantile(v.iter().map(|x| x.1).collect(), 0.5).unwrap_or(0.0);
            (n, r)
        };
        let ((n1, r1), (n2, r2)) = (med(&by_n[..half]), med(&by_n[half..]));
        let b = if n2 > n1 {
            ((r2 - r1) / (n2 - n1)).max(0.0)
        } else {
            0.0
        };
        let a = (r1 - b * n1).max(1e-4);
        let zs: Vec<f64> = p2p.iter().map(|(r, n)| r[q].abs() / (a + b * n)).collect();
        // Peak-to-peak errors are heavy-tailed: a few outliers set the 95th percentile, so
        // the scale is set at the 90th (measured coverage on another set: README).
        let k = quantile(zs, P2P_QUANTILE).map_or(1.0, |p| (p / 2.0).clamp(0.25, 50.0));
        *ab = [a * k, b * k];
    }
    peak_to_peak
}

/// The correlation of peak-to-peak's mass and velocity errors relative to their sigmas
/// (`model`), for the energy's sigma; 0 with fewer than 40 impacts.
fn peak_to_peak_correlation(p2p: &[([f64; 2], f64)], model: &[[f64; 2]; 2]) -> f64 {
    let z2: Vec<[f64; 2]> = p2p
        .iter()
        .map(|(r, n)| {
            [
                r[0] / (model[0][0] + model[0][1] * n),
                r[1] / (model[1][0] + model[1][1] * n),
            ]
        })
        .collect();
    if z2.len() < 40 {
        return 0.0;
    }
    let (mut sxy, mut sxx, mut syy) = (0.0, 0.0, 0.0);
    for [x, y] in &z2 {
        sxy += x * y;
        sxx += x * x;
        syy += y * y;
    }
    (sxy / (sxx * syy).sqrt().max(1e-300)).clamp(-0.99, 0.99)
}

/// Anytime: per number of bins k (1 to `bins`), the factors that put the 95th percentile of
/// |z| at 2, the waveform set's (`waveform`) where fewer than 40 estimates had k bins.
fn anytime_factors(samples: &[Sample], bins: usize, waveform: [f64; 2]) -> Vec<[f64; 2]> {
    (1..=bins)
        .map(|k| {
            let mut f = waveform;
            for (q, fq) in f.iter_mut().enumerate() {
                let zs: Vec<f64> = samples
                    .iter()
                    .flat_map(|s| s.any.iter().filter(|(b, _)| *b == k).map(|(_, z)| z[q]))
                    .collect();
                if let Some(factor) = factor_95(zs) {
                    *fq = factor;
                }
            }
            f
        })
        .collect()
}
