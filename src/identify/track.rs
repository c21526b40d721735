//! The waveform track: anytime estimates of the mass and velocity from the whole partial
//! waveform, sample by sample, as the samples arrive.
//!
//! The samples are fitted by the rig's own model (the simulator of the map's rig at the
//! trace's pressure): y_i = offset + S(t_i - t0; M1, V0) for the force and, when the piston
//! acceleration is measured, a second channel with its own offset, each weighed by its noise
//! (1.4826 MAD of second differences / sqrt 6 over the pre-trigger baseline). The parameters
//! are theta = (M1, V0, t0, force offset, acceleration offset): the contact instant and the
//! offsets are nuisance parameters, fitted with the rest.
//!
//! Gauss-Newton, warm-started: the model and its sensitivities to M1 and V0 (forward
//! differences, +0.1%) are simulated once at a linearisation point, up to a horizon twice the
//! contact time seen so far, oversampled 4x and read by linear interpolation (the contact
//! instant's sensitivity is minus the interpolant's slope). The normal equations J^T J and
//! J^T r are accumulated sample by sample as the samples come (a few multiply-adds each);
//! every estimate solves them (5 x 5). What a step costs depends on what it moves:
//!
//! - M1 and V0 within a fraction of a sigma: nothing more (the linear model's answer);
//! - only the contact instant or the offsets: the samples summed again at the new alignment
//!   (the model's shape at M1, V0 holds; no simulation);
//! - M1 and V0 further, but within `SENSITIVITY_REUSE` of where the sensitivities were
//!   simulated: the model alone simulated again (one simulation, the sensitivities kept);
//! - else, or when the samples pass the horizon: a new linearisation (three simulations).
//!
//! Estimates are due sparsely while the sigmas are far from the rule and every
//! [`super::anytime::WAVEFORM_STEP_S`] near it ([`Track::due_after`]: the sigmas taken to
//! fall faster than they do, so the schedule errs early). The covariance is the fit's own:
//! sigma^2 (J^T J)^-1 at the estimate, times [`SIGMA_FACTOR`] (the Cramér-Rao bound of
//! `study::decision_limit` evaluated at the estimate instead of the truth). The track reads only the samples it is given, and its state
//! depends only on them and the instants it was asked at: batch and stream make the same
//! estimates.

use std::sync::Arc;

use nalgebra::{SMatrix, SVector};

use crate::rig::Rig;
use crate::simulate::{self, StopRule, ValveSpec};
use crate::solver::Tolerances;

type M5 = SMatrix<f64, 5, 5>;
type V5 = SVector<f64, 5>;

/// Simulated samples per trace sample.
const OVERSAMPLE: f64 = 4.0;
/// Relative step of the forward differences.
const REL_STEP: f64 = 1e-3;
/// A step smaller than this fraction of its sigma (mass and velocity) needs no new
/// linearisation.
const STEP_TOLERANCE: f64 = 0.1;
/// Gauss-Newton iterations at most per estimate.
const MAX_ITERATIONS: usize = 6;
/// Contact-sample shifts tried at most per estimate ([`Track::update`]).
const MAX_CONTACT_SHIFTS: usize = 4;
/// The factor on the fit's own sigmas: the decision comes at the first estimate whose sigmas
/// meet the rule, when the noise has made them smallest, and the partial waveform's fit is
/// still nonlinear in the mass; measured on the development seeds (7 and 25, 60 held-out
/// impacts each at 1% and 3% noise: 1.0 held 80-90% of the masses in 2 sigma, 1.35 87-95%).
pub const SIGMA_FACTOR: f64 = 1.0;
/// The power of the time after contact that the sigmas are taken to fall with when the
/// next estimate is scheduled ([`Track::due_after`]); they fall slower (about t^-1.5 to
/// t^-2.5 once the first peak is past), so the schedule errs early.
const SIGMA_FALL_POWER: f64 = 3.0;
/// The fraction of the predicted wait the next estimate comes after.
const DUE_FRACTION: f64 = 0.5;
/// The longest wait between two estimates (s).
const MAX_DUE_S: f64 = 0.004;
/// How far (relative M1, V0) a new linearisation may be from where the sensitivities were
/// simulated for them to be reused ([`Track::relinearise`]).
const SENSITIVITY_REUSE: [f64; 2] = [0.03, 0.01];
/// Shortest horizon a linearisation is simulated to (s after contact).
const MIN_HORIZON_S: f64 = 0.001;

/// One estimate of the track.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrackEstimate {
    /// M1 (kg).
    pub mass_kg: f64,
    /// V0 (m/s).
    pub velocity_m_s: f64,
    /// One-sigma of the mass from the fit's information (kg).
    pub mass_sigma_kg: f64,
    /// ... of the velocity (m/s).
    pub velocity_sigma_m_s: f64,
    /// Correlation of the two.
    pub correlation: f64,
    /// Fitted contact instant (s from the trace's first sample).
    pub contact_s: f64,
    /// Fitted force offset (N).
    pub offset_n: f64,
    /// Sum of squared normalised residuals over the degrees of freedom.
    pub reduced_chi_square: f64,
}

/// A channel's model at one linearisation point, on the simulation's grid from contact.
#[derive(Debug, Clone, Default)]
struct Channel {
    s: Arc<[f64]>,
    dm: Arc<[f64]>,
    dv: Arc<[f64]>,
}

#[derive(Debug, Clone)]
struct Linearisation {
    theta: [f64; 5],
    dt: f64,
    force: Channel,
    accel: Option<Channel>,
    /// Trace samples (from the first) the linearisation's model covers.
    covers: usize,
    /// Whether the model's contact ended within them (the samples after are not fitted).
    complete: bool,
    /// The simulations' duration (s), and the (M1, V0) their sensitivities were taken at.
    dur: f64,
    sens_at: (f64, f64),
    a: M5,
    b: V5,
    rr: f64,
    /// Samples accumulated into `a`, `b`.
    used: usize,
}

/// The track's state for one impact.
#[derive(Debug, Clone)]
pub struct Track {
    rig: Rig,
    fs: f64,
    mass_range: (f64, f64),
    velocity_range: (f64, f64),
    noise_f: f64,
    noise_a: Option<f64>,
    theta: [f64; 5],
    lin: Option<Linearisation>,
    /// Simulations run so far.
    pub simulations: usize,
    /// The sample count before which no estimate is needed ([`Track::due_after`]).
    pub due: usize,
}

fn noise_of(x: &[f64]) -> f64 {
    let n = super::features::noise_rms(x);
    if n.is_finite() && n > 0.0 {
        n
    } else {
        // An exactly flat baseline: a hair, so the weights stay finite.
        1e-6 * (1.0 + x.iter().fold(0.0f64, |m, v| m.max(v.abs())))
    }
}

fn mean(x: &[f64]) -> f64 {
    x.iter().sum::<f64>() / x.len().max(1) as f64
}

impl Track {
    /// A track for the impact whose causal trigger fired at sample `trigger` of `force`
    /// (`accel` the acceleration samples, when measured), on `rig` at `pressure`, the mass and
    /// velocity held within the map's ranges; the baseline before the trigger gives the
    /// offsets and the noise.
    pub fn new(
        rig: &Rig,
        pressure: f64,
        fs: f64,
        ranges: ((f64, f64), (f64, f64)),
        force: &[f64],
        accel: Option<&[f64]>,
        trigger: usize,
    ) -> Track {
        let mut r = *rig;
        r.initial_gauge_pressure_pa = pressure;
        let base_end = trigger.saturating_sub(1).max(2).min(force.len());
        let base = &force[..base_end];
        let noise_a = accel.map(|a| noise_of(&a[..base_end.min(a.len())]));
        let (mr, vr) = ranges;
        Track {
            rig: r,
            fs,
            mass_range: mr,
            velocity_range: vr,
            noise_f: noise_of(base),
            noise_a,
            theta: [
                (mr.0 * mr.1).sqrt(),
                0.5 * (vr.0 + vr.1),
                (trigger as f64 - 0.5) / fs,
                mean(base),
                accel.map_or(0.0, |a| mean(&a[..base_end.min(a.len())])),
            ],
            lin: None,
            simulations: 0,
            due: 0,
        }
    }

    fn simulate(&mut self, m: f64, v: f64, dur: f64, fs: f64) -> Option<(Vec<f64>, Vec<f64>)> {
        self.simulations += 1;
        simulate::run_with(
            &self.rig,
            (m, v),
            &ValveSpec::Closed,
            &simulate::Recording {
                duration_s: dur,
                sample_rate_hz: fs,
                stop: StopRule::Duration,
            },
            &Tolerances::default(),
        )
        .ok()
        .map(|s| (s.trace.contact_force_n, s.trace.piston_acceleration_m_s2))
    }

    /// The sample count the next estimate is due at after `te` on `n` samples, for a rule of
    /// relative 2-sigma tolerances `tol` (mass, velocity): while the sigmas are far from
    /// them, part of the way to where they would meet them if the sigmas fell like
    /// `t^-`[`SIGMA_FALL_POWER`] (faster than they do: the prediction comes early), so that
    /// the estimates are sparse far from the rule and dense near it.
    pub fn due_after(&self, te: &TrackEstimate, n: usize, tol: (f64, f64)) -> usize {
        let q = (2.0 * te.mass_sigma_kg / (tol.0 * te.mass_kg))
            .max(2.0 * te.velocity_sigma_m_s / (tol.1 * te.velocity_m_s));
        let tau = n as f64 / self.fs - te.contact_s;
        if !(q > 1.0 && q.is_finite() && tau > 0.0) {
            return n;
        }
        let ahead = tau * (q.powf(1.0 / SIGMA_FALL_POWER) - 1.0);
        n + (DUE_FRACTION * ahead.min(MAX_DUE_S) * self.fs).floor() as usize
    }

    /// Simulates the model and its sensitivities at `theta` for samples up to `n` (and a
    /// horizon beyond), and accumulates the normal equations over `force[..n]`.
    fn linearise(
        &mut self,
        theta: [f64; 5],
        force: &[f64],
        accel: Option<&[f64]>,
        n: usize,
    ) -> Option<()> {
        let fs = self.fs;
        let seen = (n as f64 / fs - theta[2]).max(0.0);
        let dur = (2.0 * seen).max(MIN_HORIZON_S) + 2.0 / fs;
        let sim_fs = fs * OVERSAMPLE;
        let (m, v) = (theta[0], theta[1]);
        let (hm, hv) = (REL_STEP * m, REL_STEP * v);
        let nom = self.simulate(m, v, dur, sim_fs)?;
        let pm = self.simulate(m + hm, v, dur, sim_fs)?;
        let pv = self.simulate(m, v + hv, dur, sim_fs)?;
        let len = nom.0.len().min(pm.0.len()).min(pv.0.len());
        let channel = |x: &[f64], xm: &[f64], xv: &[f64]| Channel {
            s: Arc::from(&x[..len]),
            dm: (0..len).map(|k| (xm[k] - x[k]) / hm).collect(),
            dv: (0..len).map(|k| (xv[k] - x[k]) / hv).collect(),
        };
        let dt = 1.0 / sim_fs;
        let (covers, complete) = covers_of(&nom.0[..len], dt, theta[2], fs);
        let mut lin = Linearisation {
            theta,
            dt,
            force: channel(&nom.0, &pm.0, &pv.0),
            accel: self
                .noise_a
                .and(accel)
                .map(|_| channel(&nom.1, &pm.1, &pv.1)),
            covers,
            complete,
            dur,
            sens_at: (m, v),
            a: M5::zeros(),
            b: V5::zeros(),
            rr: 0.0,
            used: 0,
        };
        self.accumulate(&mut lin, force, accel, n);
        self.lin = Some(lin);
        Some(())
    }

    /// A new linearisation at `theta` for the same samples: when its (M1, V0) are within
    /// `SENSITIVITY_REUSE` of where the sensitivities were taken, only the model itself is
    /// simulated again (one simulation instead of three; Gauss-Newton with sensitivities
    /// from a point that near converges to the same minimum, a little slower).
    fn relinearise(
        &mut self,
        theta: [f64; 5],
        force: &[f64],
        accel: Option<&[f64]>,
        n: usize,
    ) -> Option<()> {
        let near = self.lin.as_ref().is_some_and(|l| {
            (theta[0] / l.sens_at.0 - 1.0).abs() <= SENSITIVITY_REUSE[0]
                && (theta[1] / l.sens_at.1 - 1.0).abs() <= SENSITIVITY_REUSE[1]
        });
        if !near {
            return self.linearise(theta, force, accel, n);
        }
        let mut lin = self.lin.take()?;
        let nom = self.simulate(theta[0], theta[1], lin.dur, self.fs * OVERSAMPLE)?;
        let len = lin.force.s.len();
        if nom.0.len() < len || nom.1.len() < len {
            return self.linearise(theta, force, accel, n);
        }
        lin.force.s = Arc::from(&nom.0[..len]);
        (lin.covers, lin.complete) = covers_of(&lin.force.s, lin.dt, theta[2], self.fs);
        if let Some(ch) = lin.accel.as_mut() {
            ch.s = Arc::from(&nom.1[..len]);
        }
        lin.theta = theta;
        self.resum(lin, force, accel, n);
        Some(())
    }

    /// The normal equations summed again over the first `n` samples at the contact instant
    /// and offsets of `theta`, the linearisation's (M1, V0) kept.
    fn realign(&mut self, theta: [f64; 5], force: &[f64], accel: Option<&[f64]>, n: usize) {
        let Some(mut lin) = self.lin.take() else {
            return;
        };
        lin.theta[2..].copy_from_slice(&theta[2..]);
        self.resum(lin, force, accel, n);
    }

    /// The normal equations of `lin` summed afresh over the first `n` samples at its `theta`;
    /// it becomes the track's linearisation.
    fn resum(&mut self, mut lin: Linearisation, force: &[f64], accel: Option<&[f64]>, n: usize) {
        lin.a = M5::zeros();
        lin.b = V5::zeros();
        lin.rr = 0.0;
        lin.used = 0;
        self.accumulate(&mut lin, force, accel, n);
        self.lin = Some(lin);
    }

    /// The normalised residuals (force, acceleration) of the first `n` samples at the
    /// current linearisation: what a diagnosis of the fit reads.
    pub fn residuals(&self, force: &[f64], accel: Option<&[f64]>, n: usize) -> Vec<(f64, f64)> {
        let Some(lin) = self.lin.as_ref() else {
            return Vec::new();
        };
        let th = lin.theta;
        let n = n.min(lin.covers).min(force.len());
        (0..n)
            .map(|i| {
                let tau = i as f64 / self.fs - th[2];
                let rf = (force[i] - th[3] - row(&lin.force, lin.dt, tau).0) / self.noise_f;
                let ra = match (lin.accel.as_ref(), accel, self.noise_a) {
                    (Some(ch), Some(a), Some(s)) => (a[i] - th[4] - row(ch, lin.dt, tau).0) / s,
                    _ => 0.0,
                };
                (rf, ra)
            })
            .collect()
    }

    /// Adds samples `lin.used..n` to the normal equations.
    fn accumulate(&self, lin: &mut Linearisation, force: &[f64], accel: Option<&[f64]>, n: usize) {
        let n = n.min(lin.covers).min(force.len());
        let wf = 1.0 / (self.noise_f * self.noise_f);
        let wa = self.noise_a.map_or(0.0, |s| 1.0 / (s * s));
        let th = lin.theta;
        // Upper triangles of the two channels' 4 x 4 blocks (M1, V0, t0, own offset), summed
        // in plain arrays and added to the 5 x 5 equations once.
        let (mut af, mut bf, mut aa, mut ba) = ([0.0; 10], [0.0; 4], [0.0; 10], [0.0; 4]);
        let (mut rr_f, mut rr_a) = (0.0, 0.0);
        let acc = lin.accel.as_ref().zip(accel);
        let start = lin.used.min(n);
        for i in start..n {
            let tau = i as f64 / self.fs - th[2];
            let (val, g) = row(&lin.force, lin.dt, tau);
            rr_f += add_row(&mut af, &mut bf, g, force[i] - th[3] - val);
            if let Some((ch, a)) = acc {
                let (val, g) = row(ch, lin.dt, tau);
                rr_a += add_row(&mut aa, &mut ba, g, a[i] - th[4] - val);
            }
        }
        for (w, blk, rhs, off) in [(wf, &af, &bf, 3), (wa, &aa, &ba, 4)] {
            let idx = [0, 1, 2, off];
            let mut k = 0;
            for p in 0..4 {
                lin.b[idx[p]] += w * rhs[p];
                for q in p..4 {
                    lin.a[(idx[p], idx[q])] += w * blk[k];
                    if p != q {
                        lin.a[(idx[q], idx[p])] += w * blk[k];
                    }
                    k += 1;
                }
            }
        }
        lin.rr += wf * rr_f + wa * rr_a;
        lin.used = lin.used.max(n);
    }

    /// The estimate on `force[..n]` (and `accel[..n]`): the normal equations brought up to
    /// `n`, solved, re-linearised while the step is large. `None` when the simulator fails
    /// or the information is still singular.
    pub fn update(
        &mut self,
        force: &[f64],
        accel: Option<&[f64]>,
        n: usize,
    ) -> Option<TrackEstimate> {
        let n = n.min(force.len());
        let needs_new = self
            .lin
            .as_ref()
            .is_none_or(|l| n > l.covers && !l.complete);
        if needs_new {
            self.linearise(self.theta, force, accel, n)?;
        } else if let Some(mut lin) = self.lin.take() {
            self.accumulate(&mut lin, force, accel, n);
            self.lin = Some(lin);
        }
        let mut out = self.gauss_newton(force, accel, n, MAX_ITERATIONS)?;
        // The model steps at contact (the bumper's damping): the cost jumps where a sample
        // crosses the contact instant, which the sensitivities do not see. Gauss-Newton keeps
        // the first sample in contact; the neighbouring choices are tried by their cost.
        for _ in 0..MAX_CONTACT_SHIFTS {
            let here = self.cost_at(self.theta, force, accel, n);
            let best = [-1.0, 1.0]
                .into_iter()
                .map(|d| {
                    let mut th = self.theta;
                    th[2] += d / self.fs;
                    (th, self.cost_at(th, force, accel, n))
                })
                .filter(|(th, _)| th[2] >= 0.0)
                .min_by(|a, b| a.1.total_cmp(&b.1));
            match best {
                Some((th, c)) if c < here => {
                    self.theta = th;
                    self.realign(th, force, accel, n);
                    out = self.gauss_newton(force, accel, n, MAX_ITERATIONS)?;
                }
                _ => {
                    let th = self.theta;
                    self.realign(th, force, accel, n);
                    break;
                }
            }
        }
        Some(out)
    }

    /// The sum of squared normalised residuals over the first `n` samples at the contact
    /// instant and offsets of `theta` (the linearisation's M1, V0); the linearisation is left
    /// realigned there.
    fn cost_at(&mut self, theta: [f64; 5], force: &[f64], accel: Option<&[f64]>, n: usize) -> f64 {
        self.realign(theta, force, accel, n);
        self.lin.as_ref().map_or(f64::INFINITY, |l| l.rr)
    }

    /// Up to `iterations` Gauss-Newton steps from the current linearisation, the first sample
    /// in contact kept; the last estimate.
    fn gauss_newton(
        &mut self,
        force: &[f64],
        accel: Option<&[f64]>,
        n: usize,
        iterations: usize,
    ) -> Option<TrackEstimate> {
        let mut out = None;
        for it in 0..iterations {
            let lin = self.lin.as_ref()?;
            let mut a = lin.a;
            if lin.accel.is_none() {
                a[(4, 4)] = 1.0;
            }
            let cov = scaled_inverse(&a)?;
            let delta = cov * lin.b;
            let th = lin.theta;
            let mut next = [
                (th[0] + delta[0]).clamp(self.mass_range.0, self.mass_range.1),
                (th[1] + delta[1]).clamp(self.velocity_range.0, self.velocity_range.1),
                th[2] + delta[2].clamp(-2.0 / self.fs, 2.0 / self.fs),
                th[3] + delta[3],
                th[4] + delta[4],
            ];
            if !next.iter().all(|x| x.is_finite()) {
                return None;
            }
            // The same first sample in contact: (k - 1, k] samples for the first sample k.
            let k = (th[2] * self.fs).ceil();
            next[2] = next[2]
                .clamp((k - 1.0 + 1e-6) / self.fs, k / self.fs)
                .max(0.0);
            let rows = lin.used * if lin.accel.is_some() { 2 } else { 1 };
            let chi2 =
                (lin.rr - lin.b.dot(&delta)).max(0.0) / (rows.saturating_sub(5).max(1)) as f64;
            // Sigmas that follow the residual: widened when the fit is worse than the noise.
            let k = SIGMA_FACTOR * chi2.max(1.0).sqrt();
            let (sm, sv) = (cov[(0, 0)].sqrt(), cov[(1, 1)].sqrt());
            let moved_little = (next[0] - th[0]).abs() <= STEP_TOLERANCE * sm
                && (next[1] - th[1]).abs() <= STEP_TOLERANCE * sv;
            let small = moved_little && (next[2] - th[2]).abs() <= STEP_TOLERANCE / self.fs;
            out = Some(TrackEstimate {
                mass_kg: next[0],
                velocity_m_s: next[1],
                mass_sigma_kg: k * sm,
                velocity_sigma_m_s: k * sv,
                correlation: cov[(0, 1)] / (sm * sv),
                contact_s: next[2],
                offset_n: next[3],
                reduced_chi_square: chi2,
            });
            self.theta = next;
            if small || it + 1 == iterations {
                break;
            }
            if moved_little {
                // The contact instant or the offsets moved: the model's shape at (M1, V0)
                // holds, the samples are summed again at the new alignment (no simulation).
                self.realign(next, force, accel, n);
            } else {
                self.relinearise(next, force, accel, n)?;
            }
        }
        out
    }
}

/// The trace samples a model `s` (on a grid of `dt` from contact at `t0`) covers, and whether
/// it saw the mass come back: the fit stops before a second contact, whose instant hangs on
/// the whole state at the first separation (a jump in the cost the sensitivities do not
/// follow).
fn covers_of(s: &[f64], dt: f64, t0: f64, fs: f64) -> (usize, bool) {
    let (mut pushed, mut parted) = (false, false);
    let again = s.iter().position(|&f| {
        parted |= pushed && f <= 0.0;
        pushed |= f > 0.0;
        parted && f > 0.0
    });
    let last = again.map_or(s.len().saturating_sub(2), |k| k.saturating_sub(1));
    let covers = ((last as f64 * dt + t0) * fs).floor() as usize;
    (covers.max(1), again.is_some())
}

/// Adds one sample's row (sensitivities `g` to M1, V0, t0 and 1 to the channel's offset)
/// with residual `r` to a block's upper triangle `a` and right-hand side `b`; returns r^2.
#[inline]
fn add_row(a: &mut [f64; 10], b: &mut [f64; 4], g: [f64; 3], r: f64) -> f64 {
    let x = [g[0], g[1], g[2], 1.0];
    let mut k = 0;
    for p in 0..4 {
        b[p] += r * x[p];
        for q in p..4 {
            a[k] += x[p] * x[q];
            k += 1;
        }
    }
    r * r
}

/// A channel's value and its sensitivities (M1, V0, t0) at `tau` after contact.
fn row(ch: &Channel, dt: f64, tau: f64) -> (f64, [f64; 3]) {
    if tau < 0.0 {
        return (0.0, [0.0; 3]);
    }
    let x = tau / dt;
    let k = (x.floor() as usize).min(ch.s.len().saturating_sub(2));
    let w = x - k as f64;
    let lerp = |y: &[f64]| y[k] + w * (y[k + 1] - y[k]);
    let slope = (ch.s[k + 1] - ch.s[k]) / dt;
    (lerp(&ch.s), [lerp(&ch.dm), lerp(&ch.dv), -slope])
}

/// The inverse of the information `a`, scaled to unit diagonal first (the parameters' units
/// differ by orders of magnitude); `None` while it is singular.
fn scaled_inverse(a: &M5) -> Option<M5> {
    let d: Vec<f64> = (0..5).map(|i| a[(i, i)]).collect();
    if d.iter().any(|&x| !(x > 0.0 && x.is_finite())) {
        return None;
    }
    let s = M5::from_fn(|i, j| a[(i, j)] / (d[i] * d[j]).sqrt());
    let inv = s.try_inverse()?;
    let out = M5::from_fn(|i, j| inv[(i, j)] / (d[i] * d[j]).sqrt());
    (out[(0, 0)] > 0.0 && out[(1, 1)] > 0.0).then_some(out)
}

/// The decided estimate's identification fields: energy, uncertainty (the fit's covariance),
/// the fit (reduced chi-square of the samples).
pub(crate) fn finish(
    te: &TrackEstimate,
) -> (
    super::response_map::Solution,
    f64,
    super::Uncertainty,
    super::Fit,
) {
    let (sm, sv) = (te.mass_sigma_kg, te.velocity_sigma_m_s);
    let c = te.correlation * sm * sv;
    let cov = nalgebra::Matrix2::new(sm * sm, c, c, sv * sv);
    let (energy, unc) = super::energy_and_uncertainty(te.mass_kg, te.velocity_m_s, &cov);
    (
        super::response_map::Solution {
            mass_kg: te.mass_kg,
            velocity_m_s: te.velocity_m_s,
            residual: te.reduced_chi_square,
            iterations: 0,
        },
        energy,
        unc,
        super::Fit::of(te.reduced_chi_square),
    )
}
