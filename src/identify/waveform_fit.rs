//! What a known velocity or mass adds: the force fitted sample by sample with the rig's own
//! model, the known quantity held (or weighed by its sigma), the other one fitted.
//!
//! # Why not only the map
//!
//! The map's features (the first peak and the early waveform's bin means, Section 6) carry
//! little information about the mass once the velocity is known: held at the true velocity,
//! a re-fit of the mass on the features alone is only 1.2x closer to the truth than the joint
//! identification (60 held-out impacts, 1% noise), because the features were chosen to tell
//! mass and velocity apart in the first milliseconds, not to weigh the mass. The whole contact
//! does weigh it: the mass decides how the stroke unfolds (Eqs. 1-11). With the velocity
//! known, the trace has one unknown of the impact left, and the rig's model predicts every
//! sample of the force from it.
//!
//! # The method
//!
//! Parameters theta = (M1, V0, t0, c): mass, velocity, contact instant, force offset. The
//! model of sample i is F(t_i - t0; M1, V0) + c, F the simulator's contact force (Eq. 1 with
//! the model of Eqs. 2-11, valve closed as the map's drops are), 0 before contact. A
//! Levenberg-Marquardt fit minimises
//!
//! ```text
//! sum_i (L[y]_i - L[F](t_i - t0) - c)^2 / s^2 + sum_known ((q - q_known) / sigma_q)^2
//! ```
//!
//! over the samples from 1 ms before the identification's onset to the end of the trace (at
//! most [`MAX_WINDOW_S`]), s the baseline's noise RMS and L the CFC 1000 filter (SAE J211-1,
//! phaseless) applied to the trace and to the model alike. A quantity known exactly (sigma 0)
//! is held, not fitted.
//!
//! Two things make the fit converge to the right minimum, found on held-out impacts:
//!
//! - the filter: the model rings at high frequency (the mass, the piston and the rod's
//!   contact), and over tens of milliseconds that ringing's phase moves with M1 and V0 so fast
//!   that the raw samples' cost has a minimum per cycle; without it the 2-sigma coverage of
//!   the fitted mass was 83%, with it 92% (and the error 30% smaller). What the filter leaves
//!   (below about 1.6 kHz) still weighs the mass through the whole stroke;
//! - continuation: the window grows from 8 ms after the onset, doubling, each stage starting
//!   where the last one ended; then hops of 0.25-2% each way along the mass-velocity valley
//!   (the contact instant and offset re-fitted) restart the descent where the cost is lower
//!   (two rounds at most).
//!
//! dF/dM1 and dF/dV0 are forward differences of two more simulations (step 1e-3 of the
//! value), dF/dt0 the model's own slope; the simulator samples at four times the trace's rate
//! (at least 100 kHz) and is read at the trace's own instants by cubics (Catmull-Rom).
//!
//! Like with like: the model is filtered as the trace is, on the trace's grid from its first
//! sample to its last, with the same filter at the same rate and the same extended ends (not
//! at the simulator's rate: the bilinear filter's response differs with the rate, and the
//! trace's end is extended by reflection where the model goes on). The last
//! [`END_MARGIN_S`] is left out of the fit: the backward pass starts there from the
//! reflection about the last sample, so one sample's noise moves a millisecond of the
//! filtered trace. On noise-free traces of 120 held-out impacts (the velocity exact) the
//! fitted mass is then within 0.005% of the truth (mean 0.001%); filtered at the
//! simulator's rate it was off by up to 0.35% (mean 0.04%), a bias of a sigma at 1% noise.
//!
//! The covariance is the inverse of the normal matrix with s^2 the white-noise variance that
//! the filtered residual amounts to (never below the baseline's): the filter passes the
//! model's derivatives whole, so their information is that of the raw samples, and the
//! stated sigma grows with what the model does not explain. Where the cost along the valley
//! (the hops, the contact instant and offset re-fitted at each: the profile of the lead
//! quantity) rises slower than the curvature at the minimum says, the profile's width is the
//! sigma (a rise of 1 at one sigma), the others keeping their regression on it: a strongly
//! nonlinear response (a violent stroke) ripples the cost, and the curvature alone then
//! stated 0.014-0.03% where the error was 0.1-0.3%.
//!
//! Measured (`analysis::known` tests, 60 held-out impacts per seed at 1% noise, a 0.3% light
//! gate): mass error mean 0.16% / 0.14% / 0.17% against the identification's 1.00% / 0.89% /
//! 0.81% (6.1x, 6.2x, 4.6x), 2-sigma coverage 95% / 92% / 93% (seeds 20,261,217, the one
//! it was developed on, 4,712,026 and 88,172,635); an exact velocity: 0.13%, coverage 92%.
//!
//! Limits: the fit is the rig's model's answer, so it is as right as the map's rig is for the
//! lab's (the fit verdict says so); the valve is taken closed throughout the trace; the cost
//! is 90-140 simulations of the trace (about 0.15 s in a release build for a 50 ms trace at
//! 50 kHz; [`WaveformFit::simulations`] counts them), paid only when a quantity is known.

use nalgebra::{DMatrix, DVector};
use serde::{Deserialize, Serialize};

use super::TraceInput;
use crate::rig::Rig;
use crate::signal::cfc::{self, Cfc};
use crate::simulate::{self, Recording, StopRule, ValveSpec};
use crate::solver::Tolerances;

/// The longest stretch of trace after the onset that the fit reads (s).
pub const MAX_WINDOW_S: f64 = 0.15;
/// Gauss-Newton iterations at most.
pub const MAX_ITERATIONS: usize = 25;
/// The filter applied to the trace and the model alike (see the module docs).
const LOWPASS: Cfc = Cfc::Cfc1000;
/// The last stretch of the filtered trace left out of the fit (s): there the filter's
/// backward pass starts from the trace's end, extended by reflection about its last sample,
/// so one sample's noise moves a whole millisecond of the filtered trace.
const END_MARGIN_S: f64 = 2e-3;
/// Zeros before contact in the model, so that the filter's response before contact is there.
const PRE_S: f64 = 2e-3;
/// Relative hops along the valley tried after the descent (see [`fit`]), each way.
const HOPS: [f64; 4] = [0.0025, 0.005, 0.01, 0.02];
/// Rounds of hops at most.
const HOP_ROUNDS: usize = 2;
/// The first window of the fit after the onset (s; see [`fit`]).
const FIRST_WINDOW_S: f64 = 0.008;

/// A quantity the lab states: its value and 1-sigma (0: exact, held).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Stated {
    /// The value.
    pub value: f64,
    /// Its 1-sigma (>= 0).
    pub sigma: f64,
}

/// Where the fit starts and what it knows.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FitStart {
    /// Starting mass (kg): the identification's.
    pub mass_kg: f64,
    /// Starting velocity (m/s): the identification's.
    pub velocity_m_s: f64,
    /// The identification's onset (s from the first sample).
    pub onset_s: f64,
    /// The baseline's force offset (N).
    pub offset_n: f64,
    /// The baseline's noise RMS (N): the floor of the stated noise.
    pub noise_rms_n: f64,
    /// The stated mass, if any.
    pub known_mass: Option<Stated>,
    /// The stated velocity, if any.
    pub known_velocity: Option<Stated>,
    /// The measurement chain's dynamics the trace went through: the model is passed through
    /// its analog links at the model's own rate and its software filter at the trace's, as
    /// the trace was (the ideal chain: nothing).
    pub chain: super::chain::Chain,
}

/// The waveform fit's answer.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct WaveformFit {
    /// M1 (kg).
    pub mass_kg: f64,
    /// Its 1-sigma (kg).
    pub mass_sigma_kg: f64,
    /// V0 (m/s).
    pub velocity_m_s: f64,
    /// Its 1-sigma (m/s).
    pub velocity_sigma_m_s: f64,
    /// Correlation of the two errors.
    pub correlation: f64,
    /// Fitted contact instant (s from the first sample).
    pub contact_s: f64,
    /// Fitted force offset (N).
    pub offset_n: f64,
    /// RMS of the residual (N), as the white noise of the raw samples that the filtered
    /// residual amounts to (compare with the baseline's noise).
    pub residual_rms_n: f64,
    /// Samples fitted.
    pub samples: usize,
    /// Levenberg-Marquardt iterations made.
    pub iterations: usize,
    /// Simulations of the rig's model the fit ran (its cost).
    pub simulations: usize,
}

/// The force of the model struck by (m, v), sampled at `fs` for `dur` s from contact.
pub(crate) fn model_force(
    rig: &Rig,
    m: f64,
    v: f64,
    fs: f64,
    dur: f64,
) -> Result<Vec<f64>, String> {
    let rec = Recording {
        duration_s: dur,
        sample_rate_hz: fs,
        stop: StopRule::Duration,
    };
    simulate::run_with(
        rig,
        (m, v),
        &ValveSpec::Closed,
        &rec,
        &Tolerances::default(),
    )
    .map(|s| s.trace.contact_force_n)
    .map_err(|e| format!("the rig's model could not be run at {m} kg, {v} m/s: {e}"))
}

/// The sampled model read at time t after contact, and its slope: the cubic through the four
/// nearest samples (Catmull-Rom), 0 before contact.
pub(crate) fn read(s: &[f64], fs: f64, t: f64) -> (f64, f64) {
    if t <= 0.0 || s.len() < 4 {
        return (0.0, 0.0);
    }
    let x = t * fs;
    // x > 0 here: truncation is the floor (and no call to libm's floor).
    let i = x as usize;
    if i + 2 >= s.len() {
        return (s[s.len() - 1], 0.0);
    }
    let u = x - i as f64;
    let p0 = if i == 0 { 2.0 * s[0] - s[1] } else { s[i - 1] };
    let (p1, p2, p3) = (s[i], s[i + 1], s[i + 2]);
    let a = -0.5 * p0 + 1.5 * p1 - 1.5 * p2 + 0.5 * p3;
    let b = p0 - 2.5 * p1 + 2.0 * p2 - 0.5 * p3;
    let c = 0.5 * (p2 - p0);
    (
        ((a * u + b) * u + c) * u + p1,
        ((3.0 * a * u + 2.0 * b) * u + c) * fs,
    )
}

/// The fit's data: the samples read, the model's sampling and the priors.
struct Problem<'a> {
    rig: &'a Rig,
    /// The trace's rate.
    fs: f64,
    /// The window [i0, i1) fitted, and the trace's samples [0, i_end) filtered.
    i0: usize,
    i1: usize,
    i_end: usize,
    y: Vec<f64>,
    /// The model's sampling rate (Hz) and duration from contact (s).
    fine: f64,
    dur: f64,
    /// The baseline's noise variance (N^2): the weight of a sample.
    noise2: f64,
    /// Stated mass and velocity.
    priors: [Option<Stated>; 2],
    /// The filter's white-noise gain at the trace's rate.
    noise_gain: f64,
    /// Simulations run so far.
    simulations: std::cell::Cell<usize>,
    /// The chain's analog links at the model's rate, and the chain (its software filter).
    analog: crate::signal::lti::Cascade,
    chain: super::chain::Chain,
}

/// The cost along the valley around a point: the lead quantity (0 mass, 1 velocity; `None`
/// when neither is fitted), the cost at the point, and per hop its distance in the lead
/// quantity, the point reached and its cost.
struct Profile {
    lead: Option<usize>,
    at: f64,
    hops: Vec<(f64, [f64; 4], f64)>,
}

impl Profile {
    /// The lowest hop, when it is lower than the point.
    fn lower(&self) -> Option<[f64; 4]> {
        self.hops
            .iter()
            .filter(|h| h.2 < self.at)
            .min_by(|a, b| a.2.total_cmp(&b.2))
            .map(|h| h.1)
    }

    /// The lead quantity's 1-sigma as the profile's envelope says it: the widest of
    /// h / sqrt(cost rise) over the hops (a rise of 1 at one sigma, Wilks), a rise below 1
    /// counted as 1. For a quadratic cost every hop gives the linearised sigma; where the
    /// cost is rippled or flat beyond the curvature at the minimum, wider. The rises are
    /// weighed by `scale` (the baseline's noise variance over the residual's).
    fn sigma(&self, scale: f64) -> Option<f64> {
        self.hops
            .iter()
            .map(|(h, _, c)| h / ((c - self.at) * scale).max(1.0).sqrt())
            .reduce(f64::max)
    }
}

/// Which of (m, v, t0, c) are fitted, and their current values.
struct State {
    theta: [f64; 4],
    free: Vec<usize>,
}

impl Problem<'_> {
    /// The model's force at the model's own sampling, from PRE_S before contact (unfiltered:
    /// [`Problem::predict`] samples it on the trace's grid and filters it there, as the trace).
    fn model(&self, m: f64, v: f64) -> Result<Vec<f64>, String> {
        self.simulations.set(self.simulations.get() + 1);
        let mut x = vec![0.0; (PRE_S * self.fine).round() as usize];
        x.extend(model_force(self.rig, m, v, self.fine, self.dur)?);
        self.analog.apply(&mut x);
        Ok(x)
    }

    /// The model as the trace's chain delivers it for contact at t0, and its slope, at the
    /// window's samples: the model read at the trace's instants from its first sample to the
    /// last one filtered (`i_end`), filtered there with the trace's own filter (the same
    /// rate, the same ends), then cut to the window. Like with like: the filter's response
    /// at the trace's rate and its end effects are the trace's.
    fn predict(&self, model: &[f64], t0: f64) -> Result<(Vec<f64>, Vec<f64>), String> {
        let slope = self.through_chain(|t| read(model, self.fine, t).1, t0)?;
        Ok((self.values(model, t0)?, slope))
    }

    /// [`Problem::predict`]'s values alone (the slope neither read nor filtered).
    fn values(&self, model: &[f64], t0: f64) -> Result<Vec<f64>, String> {
        self.through_chain(|t| read(model, self.fine, t).0, t0)
    }

    /// `at` (a function of the time after contact) on the trace's samples up to `i_end`,
    /// through the trace's filter, cut to the window.
    fn through_chain(&self, at: impl Fn(f64) -> f64, t0: f64) -> Result<Vec<f64>, String> {
        let x: Vec<f64> = (0..self.i_end)
            .map(|i| at(i as f64 / self.fs - t0 + PRE_S))
            .collect();
        let mut x = x;
        self.chain
            .software(&mut x, self.fs, "chain.software_filter")
            .map_err(|e| e.message)?;
        let f = cfc::filter(&x, self.fs, LOWPASS).map_err(|e| e.message)?;
        Ok(f[self.i0..self.i1].to_vec())
    }

    /// A stated quantity with a sigma (an exact one is held, not weighed).
    fn prior(&self, j: usize) -> Option<Stated> {
        self.priors
            .get(j)
            .copied()
            .flatten()
            .filter(|p| p.sigma > 0.0)
    }

    /// The filtered residual's sum of squares at theta, its model sampled in `model`.
    fn rss(&self, theta: &[f64; 4], model: &[f64]) -> Result<f64, String> {
        let f = self.values(model, theta[2])?;
        let y = &self.y[self.i0..self.i1];
        Ok(y.iter()
            .zip(&f)
            .map(|(y, f)| (y - f - theta[3]).powi(2))
            .sum())
    }

    /// The objective at theta, its model sampled in `model`.
    fn cost(&self, theta: &[f64; 4], model: &[f64]) -> Result<f64, String> {
        let prior: f64 = (0..2)
            .filter_map(|j| {
                self.prior(j)
                    .map(|k| ((theta[j] - k.value) / k.sigma).powi(2))
            })
            .sum();
        Ok(self.rss(theta, model)? / self.noise2 + prior)
    }

    /// Levenberg-Marquardt from `st` on the current window (at most [`MAX_ITERATIONS`]):
    /// the iterations made, the normal matrix at the end and the model there.
    fn descend(&self, st: &mut State) -> Result<(usize, DMatrix<f64>, Vec<f64>), String> {
        let mut base = self.model(st.theta[0], st.theta[1])?;
        let mut cost = self.cost(&st.theta, &base)?;
        let mut lambda = 1e-3;
        let mut iterations = 0;
        loop {
            iterations += 1;
            let (normal, b) = self.normal(st, &base)?;
            let mut moved = false;
            for _ in 0..10 {
                let mut damped = normal.clone();
                for k in 0..damped.nrows() {
                    damped[(k, k)] *= 1.0 + lambda;
                }
                let Some(step) = damped.lu().solve(&b) else {
                    lambda *= 10.0;
                    continue;
                };
                let mut cand = st.theta;
                for (k, &j) in st.free.iter().enumerate() {
                    cand[j] += step[k];
                }
                if cand[0] > 0.0 && cand[1] > 0.0 {
                    let model = self.model(cand[0], cand[1])?;
                    let c = self.cost(&cand, &model)?;
                    if c <= cost {
                        let rel = (cand[0] / st.theta[0] - 1.0)
                            .abs()
                            .max((cand[1] / st.theta[1] - 1.0).abs())
                            .max((cand[2] - st.theta[2]).abs() * self.fs * 1e-3);
                        (st.theta, base, cost) = (cand, model, c);
                        moved = rel > 1e-7;
                        lambda = (lambda / 3.0).max(1e-7);
                        break;
                    }
                }
                lambda *= 4.0;
            }
            if !moved || iterations >= MAX_ITERATIONS {
                return Ok((iterations, normal, base));
            }
        }
    }

    /// The contact instant and offset re-fitted to `model` from `theta` (Gauss-Newton, the
    /// model's shape held: no simulation), and the cost there.
    fn align(&self, theta: [f64; 4], model: &[f64]) -> Result<([f64; 4], f64), String> {
        let mut th = theta;
        for _ in 0..4 {
            let (f, d) = self.predict(model, th[2])?;
            let (mut a, mut b) = (nalgebra::Matrix2::zeros(), nalgebra::Vector2::zeros());
            for ((y, f), d) in self.y[self.i0..self.i1].iter().zip(&f).zip(&d) {
                let g = nalgebra::Vector2::new(-d, 1.0);
                a += g * g.transpose();
                b += g * (y - f - th[3]);
            }
            let Some(step) = a.lu().solve(&b) else {
                break;
            };
            th[2] += step[0];
            th[3] += step[1];
        }
        Ok((th, self.cost(&th, model)?))
    }

    /// The hops along the valley of the fitted quantities from `st` (the mass, or the
    /// velocity when the mass is held; the other one moved along their regression in the
    /// covariance `normal`^-1), each with the contact instant and offset re-fitted.
    fn hop(&self, st: &State, normal: &DMatrix<f64>, base: &[f64]) -> Result<Profile, String> {
        let pos = |j: usize| st.free.iter().position(|&f| f == j);
        let (lead, other) = match (pos(0), pos(1)) {
            (Some(a), b) => (0, b.map(|b| (1, a, b))),
            (None, Some(_)) => (1, None),
            (None, None) => {
                return Ok(Profile {
                    lead: None,
                    at: self.cost(&st.theta, base)?,
                    hops: Vec::new(),
                })
            }
        };
        let cov = normal.clone().try_inverse();
        let slope = match (other, &cov) {
            (Some((_, a, b)), Some(c)) if c[(a, a)] > 0.0 => c[(b, a)] / c[(a, a)],
            _ => 0.0,
        };
        let mut hops = Vec::with_capacity(2 * HOPS.len());
        for h in HOPS {
            for sign in [-1.0, 1.0] {
                let mut th = st.theta;
                let dx = sign * h * th[lead];
                th[lead] += dx;
                if let Some((j, _, _)) = other {
                    th[j] += slope * dx;
                }
                if th[0] <= 0.0 || th[1] <= 0.0 {
                    continue;
                }
                let (th, c) = self.align(th, &self.model(th[0], th[1])?)?;
                hops.push((dx.abs(), th, c));
            }
        }
        Ok(Profile {
            lead: Some(lead),
            at: self.cost(&st.theta, base)?,
            hops,
        })
    }

    /// The Gauss-Newton normal equations at `st` (sample weights 1/noise2, the priors added).
    fn normal(&self, st: &State, base: &[f64]) -> Result<(DMatrix<f64>, DVector<f64>), String> {
        let [m, v, t0, c] = st.theta;
        let (hm, hv) = (1e-3 * m, 1e-3 * v);
        let (f0, slope) = self.predict(base, t0)?;
        let mut columns = Vec::with_capacity(st.free.len());
        for &j in &st.free {
            columns.push(match j {
                0 => {
                    let f = self.values(&self.model(m + hm, v)?, t0)?;
                    f.iter().zip(&f0).map(|(a, b)| (a - b) / hm).collect()
                }
                1 => {
                    let f = self.values(&self.model(m, v + hv)?, t0)?;
                    f.iter().zip(&f0).map(|(a, b)| (a - b) / hv).collect()
                }
                2 => slope.iter().map(|d| -d).collect(),
                _ => vec![1.0; f0.len()],
            });
        }
        let k = st.free.len();
        let mut a = DMatrix::zeros(k, k);
        let mut b = DVector::zeros(k);
        for (i, (y, f)) in self.y[self.i0..self.i1].iter().zip(&f0).enumerate() {
            let r = y - f - c;
            for p in 0..k {
                b[p] += columns[p][i] * r / self.noise2;
                for q in 0..k {
                    a[(p, q)] += columns[p][i] * columns[q][i] / self.noise2;
                }
            }
        }
        for (kk, &j) in st.free.iter().enumerate() {
            if let Some(p) = self.prior(j) {
                a[(kk, kk)] += 1.0 / p.sigma.powi(2);
                b[kk] += (p.value - st.theta[j]) / p.sigma.powi(2);
            }
        }
        Ok((a, b))
    }
}

/// The covariance `cov` of the fitted parameters `free` widened along the valley where the
/// profile is wider than the curvature at the minimum says: the profile's width (its cost rises
/// weighed by `scale`, the baseline's noise variance over the residual's) is then the lead
/// quantity's sigma, the others keeping their regression on it (a rank-one widening).
fn widen(mut cov: DMatrix<f64>, profile: &Profile, scale: f64, free: &[usize]) -> DMatrix<f64> {
    let lead = profile.lead.and_then(|j| free.iter().position(|&f| f == j));
    if let (Some(l), Some(sl)) = (lead, profile.sigma(scale)) {
        let cll = cov[(l, l)];
        if cll > 0.0 && sl * sl > cll {
            let b = cov.column(l) / cll;
            cov += (sl * sl - cll) * &b * b.transpose();
        }
    }
    cov
}

/// Fits the force of `input` with the model of `rig` (its charge the input's pressure) from
/// `start` (see the module docs). Errors say why the fit could not be made.
pub fn fit(input: &TraceInput, rig: &Rig, start: &FitStart) -> Result<WaveformFit, String> {
    let fs = input.sample_rate_hz;
    let i0 = ((start.onset_s - 1e-3) * fs).max(0.0).floor() as usize;
    let i_end = (i0 + (MAX_WINDOW_S * fs) as usize).min(input.force_n.len());
    let i_last = i_end.saturating_sub((END_MARGIN_S * fs).ceil() as usize);
    if i_last < i0 + 20 {
        return Err("fewer than 20 samples after the onset".into());
    }
    let mut pb = Problem {
        rig,
        fs,
        i0,
        i1: i_last,
        i_end,
        y: cfc::filter(&input.force_n[..i_end], fs, LOWPASS).map_err(|e| e.message)?,
        fine: (4.0 * fs).clamp(100_000.0, 1_000_000.0),
        dur: i_end as f64 / fs - (start.onset_s - 2e-3).max(0.0),
        noise2: start.noise_rms_n.max(1e-9).powi(2),
        priors: [start.known_mass, start.known_velocity],
        noise_gain: cfc::noise_gain(fs, LOWPASS, cfc::Convention::SaeJ211)
            .map_err(|e| e.message)?,
        simulations: std::cell::Cell::new(0),
        analog: Default::default(),
        chain: start.chain,
    };
    pb.analog = start
        .chain
        .analog(super::chain::Channel::Force, pb.fine)
        .map_err(|e| e.to_string())?;
    let mut free = vec![2, 3];
    if start.known_velocity.is_none_or(|k| k.sigma > 0.0) {
        free.insert(0, 1);
    }
    if start.known_mass.is_none_or(|k| k.sigma > 0.0) {
        free.insert(0, 0);
    }
    let held = |k: Option<Stated>, x: f64| k.filter(|k| k.sigma == 0.0).map_or(x, |k| k.value);
    let mut st = State {
        theta: [
            held(start.known_mass, start.mass_kg),
            held(start.known_velocity, start.velocity_m_s),
            start.onset_s,
            start.offset_n,
        ],
        free,
    };
    // The force rings (piston and gas column, Eqs. 2-3): over a long window the cost has a
    // minimum per cycle of phase error. So the fit grows its window from the first
    // FIRST_WINDOW_S after the onset, doubling it, each stage starting where the last ended.
    let mut window = FIRST_WINDOW_S;
    let mut iterations = 0;
    let (mut normal, mut base) = loop {
        pb.i1 = (i0 + ((window + 1e-3) * fs) as usize).min(i_last);
        let (k, normal, base) = pb.descend(&mut st)?;
        iterations += k;
        if pb.i1 >= i_last {
            break (normal, base);
        }
        window *= 2.0;
    };
    // Neighbouring minima: hop along the valley and descend again from a lower cost.
    let mut rounds = 0;
    let profile = loop {
        let profile = pb.hop(&st, &normal, &base)?;
        let Some(theta) = profile.lower().filter(|_| rounds < HOP_ROUNDS) else {
            break profile;
        };
        rounds += 1;
        st.theta = theta;
        let (k, n, b) = pb.descend(&mut st)?;
        iterations += k;
        (normal, base) = (n, b);
    };
    let rss = pb.rss(&st.theta, &base)?;
    let n = (pb.i1 - i0) as f64;
    // The filtered residual's variance, as the white noise that would leave it (the filter
    // passes the model's derivatives whole, so their information is that of the raw samples).
    let white = rss / (n - st.free.len() as f64).max(1.0) / pb.noise_gain.powi(2);
    let s2 = white.max(pb.noise2);
    // The normal matrix weighs the samples with the baseline's noise: re-weigh them with the
    // residual's variance (the priors keep their own).
    let mut info = normal.clone() * (pb.noise2 / s2);
    for (k, &j) in st.free.iter().enumerate() {
        if let Some(p) = pb.prior(j) {
            info[(k, k)] += (1.0 - pb.noise2 / s2) / p.sigma.powi(2);
        }
    }
    let cov = widen(
        info.try_inverse()
            .ok_or("the fit's information matrix is singular")?,
        &profile,
        pb.noise2 / s2,
        &st.free,
    );
    let pos = |j: usize| st.free.iter().position(|&f| f == j);
    let var = |j: usize| pos(j).map_or(0.0, |k| cov[(k, k)].max(0.0));
    let (sm, sv) = (var(0).sqrt(), var(1).sqrt());
    let cross = match (pos(0), pos(1)) {
        (Some(a), Some(b)) => cov[(a, b)],
        _ => 0.0,
    };
    Ok(WaveformFit {
        mass_kg: st.theta[0],
        mass_sigma_kg: sm,
        velocity_m_s: st.theta[1],
        velocity_sigma_m_s: sv,
        correlation: if sm > 0.0 && sv > 0.0 {
            (cross / (sm * sv)).clamp(-1.0, 1.0)
        } else {
            0.0
        },
        contact_s: st.theta[2],
        offset_n: st.theta[3],
        residual_rms_n: white.sqrt(),
        samples: pb.i1 - i0,
        iterations,
        simulations: pb.simulations.get(),
    })
}
