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
//! Gauss-Newton, warm-started, on a linearisation: the model at a point (M1, V0) and its
//! sensitivities to M1 and V0 (forward differences, +0.1%, of two more simulations), on a
//! grid [`OVERSAMPLE`] times finer than the trace's, read by linear interpolation (the
//! contact instant's sensitivity is minus the interpolant's slope). The simulations are
//! resumable ([`Trajectory`]): when the samples pass the grid's horizon, each is integrated
//! on from where it stopped, so a linearisation costs the simulated time once however often
//! it is extended. The normal equations J^T J and J^T r are accumulated sample by sample as
//! the samples come (a few multiply-adds each); every estimate solves them (5 x 5). The
//! mass is stepped in 1/M1 (`step_in_inverse_mass`): the early force depends on the mass
//! through the acceleration F/M1, nearly linearly in 1/M1, so one step from the range's
//! middle lands near the answer (in M1 it took four or five linearisations); the mass's sigma
//! is carried to the estimate the same way. The linear model's answer is the estimate while
//! it stays within [`TRUST_SIGMAS`] of its sigmas (or [`TRUST_RELATIVE`]) of the model's
//! point: there the model's curvature moves the answer by a small fraction of a sigma.
//! Further, the model alone is simulated again at the estimate while it is within
//! [`SENSITIVITY_REUSE`] of where the sensitivities were taken (one simulation; the mass
//! sensitivity carried there as M1^-2 V0); else a new linearisation (three), on which the
//! contact alignment is chosen again. An estimate far from the rule is not iterated
//! ([`FAR_ITERATIONS`]): the next one starts from its answer.
//!
//! The model steps at contact (the bumper's damping): the cost jumps where a sample crosses
//! the contact instant, which the sensitivities do not see. So the first sample in contact
//! is held within a solve, and the normal equations are kept at three alignments, the
//! contact one trace sample earlier and later too; the estimate is the cheapest alignment's.
//!
//! Estimates are due sparsely while the sigmas are far from the rule and every
//! [`super::anytime::WAVEFORM_STEP_S`] near it ([`Track::due_after`]: the sigmas taken to
//! fall faster than they do, so the schedule errs early). The covariance is the fit's own:
//! sigma^2 (J^T J)^-1 at the estimate, times [`SIGMA_FACTOR`] and widened by the square root
//! of the reduced chi-square when above 1 (the Cramér-Rao bound of `study::decision_limit`
//! evaluated at the estimate instead of the truth). The track reads only the samples it is
//! given, and its state depends only on them and the instants it was asked at: batch and
//! stream make the same estimates.

use nalgebra::{SMatrix, SVector};

use crate::rig::Rig;

mod linear;
use linear::{locate, row, row_at, Acc, Channel, Linearisation, Solved, Trajectory};

pub(super) type M5 = SMatrix<f64, 5, 5>;
pub(super) type V5 = SVector<f64, 5>;

/// Simulated samples per trace sample (an integer: the alignments one trace sample apart
/// read the same interpolation weights).
const OVERSAMPLE: f64 = 2.0;
/// Relative step of the forward differences.
const REL_STEP: f64 = 1e-3;
/// Re-linearisations at most per estimate.
const MAX_ITERATIONS: usize = 6;
/// ... and for an estimate whose 2-sigma is more than [`FAR`] times the rule's tolerance:
/// it decides nothing, and the next one starts from it.
const FAR_ITERATIONS: usize = 1;
const FAR: f64 = 3.0;
/// The reduced chi-square above which the model is taken not to explain the samples: the
/// contact alignment is then not searched ([`Track::align`]).
const MISMATCH_CHI2: f64 = 100.0;
/// Contact-sample shifts at most per estimate ([`Track::align`]).
pub(super) const MAX_CONTACT_SHIFTS: usize = 4;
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
/// How far (in its sigmas) the linear model's answer may be from the model's point and
/// stand without a simulation at it.
const TRUST_SIGMAS: f64 = 3.0;
/// ... or how far relative to (M1, V0), whichever is larger.
const TRUST_RELATIVE: [f64; 2] = [0.003, 0.001];
/// How far (relative M1, V0) the model's point may be from where the sensitivities were
/// simulated for them to be reused (one simulation instead of three).
const SENSITIVITY_REUSE: [f64; 2] = [0.25, 0.05];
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

/// The track's state for one impact.
#[derive(Debug, Clone)]
pub struct Track {
    rig: Rig,
    fs: f64,
    mass_range: (f64, f64),
    velocity_range: (f64, f64),
    noise_f: f64,
    noise_a: Option<f64>,
    /// The baseline's offsets: the alignments' reference.
    offsets: [f64; 2],
    theta: [f64; 5],
    lin: Option<Linearisation>,
    /// The rule's relative 2-sigma tolerances (mass, velocity), when one is deciding.
    rule: Option<(f64, f64)>,
    /// Simulations started so far (a trajectory integrated on counts once).
    pub simulations: usize,
    /// Contact alignments summed afresh so far ([`Track::align`]).
    pub shifts: usize,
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
        let offsets = [
            mean(base),
            accel.map_or(0.0, |a| mean(&a[..base_end.min(a.len())])),
        ];
        Track {
            rig: r,
            fs,
            mass_range: mr,
            velocity_range: vr,
            noise_f: noise_of(base),
            noise_a,
            offsets,
            theta: [
                (mr.0 * mr.1).sqrt(),
                0.5 * (vr.0 + vr.1),
                (trigger as f64 - 0.5) / fs,
                offsets[0],
                offsets[1],
            ],
            lin: None,
            rule: None,
            simulations: 0,
            shifts: 0,
            due: 0,
        }
    }

    /// The same track for a rule of relative 2-sigma tolerances `tol` (mass, velocity): an
    /// estimate far from them is not iterated to convergence ([`FAR_ITERATIONS`]).
    pub fn with_rule(mut self, tol: (f64, f64)) -> Track {
        self.rule = Some(tol);
        self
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

    /// The horizon (s after contact) a model is simulated to for the first `n` samples with
    /// contact at `t0`: a quarter beyond what they have seen (integrating on is cheap; what a
    /// linearisation left behind simulated beyond the samples is lost).
    fn horizon_for(&self, n: usize, t0: f64) -> f64 {
        let seen = (n as f64 / self.fs - t0).max(0.0);
        (1.25 * seen).max(MIN_HORIZON_S) + (2.0 + MAX_CONTACT_SHIFTS as f64) / self.fs
    }

    /// A new linearisation at `theta` (three simulations) for the first `n` samples.
    fn linearise(
        &mut self,
        theta: [f64; 5],
        force: &[f64],
        accel: Option<&[f64]>,
        n: usize,
    ) -> Option<()> {
        let (m, v) = (theta[0], theta[1]);
        let dt = 1.0 / (self.fs * OVERSAMPLE);
        let horizon = self.horizon_for(n, theta[2]);
        let mut run = |m, v| {
            self.simulations += 1;
            let mut t = Trajectory::new(&self.rig, m, v)?;
            t.extend(&self.rig, horizon, dt)?;
            Some(t)
        };
        let base = run(m, v)?;
        let pm = run(m * (1.0 + REL_STEP), v)?;
        let pv = run(m, v * (1.0 + REL_STEP))?;
        let mut lin = Linearisation {
            dt,
            base,
            pm,
            pv,
            nom: None,
            force: Channel::default(),
            accel: None,
            last: 0,
            complete: false,
            acc: self.alignments(theta[2]),
            used: 0,
        };
        lin.rebuild(0, self.noise_a.is_some() && accel.is_some());
        self.accumulate(&mut lin, force, accel, n);
        self.lin = Some(lin);
        Some(())
    }

    /// The three alignments' empty normal equations around contact at `t0`.
    fn alignments(&self, t0: f64) -> [Acc; 3] {
        [-1.0, 0.0, 1.0].map(|d| Acc {
            t0: t0 + d / self.fs,
            a: M5::zeros(),
            b: V5::zeros(),
            rr: 0.0,
        })
    }

    /// The model's point moved to `theta`: within [`SENSITIVITY_REUSE`] of the
    /// sensitivities' point only the model is simulated again (one simulation; Gauss-Newton
    /// with sensitivities from a point that near converges to the same minimum), else a new
    /// linearisation.
    fn relinearise(
        &mut self,
        theta: [f64; 5],
        force: &[f64],
        accel: Option<&[f64]>,
        n: usize,
    ) -> Option<()> {
        let Some(mut lin) = self.lin.take() else {
            return self.linearise(theta, force, accel, n);
        };
        let (m0, v0) = (lin.base.mass, lin.base.velocity);
        let near = (theta[0] / m0 - 1.0).abs() <= SENSITIVITY_REUSE[0]
            && (theta[1] / v0 - 1.0).abs() <= SENSITIVITY_REUSE[1];
        if !near {
            return self.linearise(theta, force, accel, n);
        }
        self.simulations += 1;
        let mut nom = Trajectory::new(&self.rig, theta[0], theta[1])?;
        nom.extend(&self.rig, lin.horizon(), lin.dt)?;
        lin.nom = Some(nom);
        lin.rebuild(0, lin.accel.is_some());
        lin.acc = self.alignments(theta[2]);
        lin.used = 0;
        self.accumulate(&mut lin, force, accel, n);
        self.lin = Some(lin);
        Some(())
    }

    /// The normalised residuals (force, acceleration) of the first `n` samples at the
    /// current estimate (the linear model about the model's point): what a diagnosis of the
    /// fit reads.
    pub fn residuals(&self, force: &[f64], accel: Option<&[f64]>, n: usize) -> Vec<(f64, f64)> {
        let Some(lin) = self.lin.as_ref() else {
            return Vec::new();
        };
        let th = self.theta;
        let (m, v) = lin.at();
        let (dm, dv) = (th[0] - m, th[1] - v);
        let value = |ch: &Channel, tau: f64| {
            let (s, g) = row(ch, lin.dt, tau);
            s + g[0] * dm + g[1] * dv
        };
        let n = n.min(lin.limit(self.fs)).min(force.len());
        (0..n)
            .map(|i| {
                let tau = i as f64 / self.fs - th[2];
                let rf = (force[i] - th[3] - value(&lin.force, tau)) / self.noise_f;
                let ra = match (lin.accel.as_ref(), accel, self.noise_a) {
                    (Some(ch), Some(a), Some(s)) => (a[i] - th[4] - value(ch, tau)) / s,
                    _ => 0.0,
                };
                (rf, ra)
            })
            .collect()
    }

    /// Adds samples `lin.used..n` (at most what the model covers) to every alignment.
    fn accumulate(&self, lin: &mut Linearisation, force: &[f64], accel: Option<&[f64]>, n: usize) {
        let n = n.min(lin.limit(self.fs)).min(force.len());
        if n <= lin.used {
            return;
        }
        for k in 0..3 {
            let mut acc = lin.acc[k].clone();
            self.add_samples(lin, &mut acc, force, accel, (lin.used, n));
            lin.acc[k] = acc;
        }
        lin.used = n;
    }

    /// Adds samples `from..to` to the normal equations `acc`.
    fn add_samples(
        &self,
        lin: &Linearisation,
        acc: &mut Acc,
        force: &[f64],
        accel: Option<&[f64]>,
        (from, to): (usize, usize),
    ) {
        let wf = 1.0 / (self.noise_f * self.noise_f);
        let wa = self.noise_a.map_or(0.0, |s| 1.0 / (s * s));
        let [cf, ca] = self.offsets;
        // Upper triangles of the two channels' 4 x 4 blocks (M1, V0, t0, own offset), summed
        // in plain arrays and added to the 5 x 5 equations once.
        let (mut af, mut bf, mut aa, mut ba) = ([0.0; 10], [0.0; 4], [0.0; 10], [0.0; 4]);
        let (mut rr_f, mut rr_a) = (0.0, 0.0);
        let both = lin.accel.as_ref().zip(accel);
        let (inv_fs, inv_dt, len) = (1.0 / self.fs, 1.0 / lin.dt, lin.force.s.len());
        for i in from..to {
            let tau = i as f64 * inv_fs - acc.t0;
            let at = locate(len, inv_dt, tau);
            let (val, g) = at.map_or((0.0, [0.0; 3]), |(k, w)| row_at(&lin.force, k, w, inv_dt));
            rr_f += add_row(&mut af, &mut bf, g, force[i] - cf - val);
            if let Some((ch, a)) = both {
                let (val, g) = at.map_or((0.0, [0.0; 3]), |(k, w)| row_at(ch, k, w, inv_dt));
                rr_a += add_row(&mut aa, &mut ba, g, a[i] - ca - val);
            }
        }
        for (w, blk, rhs, off) in [(wf, &af, &bf, 3), (wa, &aa, &ba, 4)] {
            let idx = [0, 1, 2, off];
            let mut k = 0;
            for p in 0..4 {
                acc.b[idx[p]] += w * rhs[p];
                for q in p..4 {
                    acc.a[(idx[p], idx[q])] += w * blk[k];
                    if p != q {
                        acc.a[(idx[q], idx[p])] += w * blk[k];
                    }
                    k += 1;
                }
            }
        }
        acc.rr += wf * rr_f + wa * rr_a;
    }

    /// The estimate on `force[..n]` (and `accel[..n]`): the normal equations brought up to
    /// `n` (the model integrated on when the samples pass its horizon), solved at the best
    /// alignment, the model moved to the answer while it is beyond the linear model's trust.
    /// `None` when the simulator fails or the information is still singular.
    pub fn update(
        &mut self,
        force: &[f64],
        accel: Option<&[f64]>,
        n: usize,
    ) -> Option<TrackEstimate> {
        let n = n.min(force.len());
        match self.lin.take() {
            None => self.linearise(self.theta, force, accel, n)?,
            Some(mut lin) => {
                if n > lin.limit(self.fs) && !lin.complete {
                    let horizon = self.horizon_for(n, lin.acc[1].t0);
                    let (rig, dt, from) = (self.rig, lin.dt, lin.force.s.len());
                    lin.trajectories()
                        .try_for_each(|t| t.extend(&rig, horizon, dt))?;
                    lin.rebuild(from, lin.accel.is_some());
                }
                self.accumulate(&mut lin, force, accel, n);
                self.lin = Some(lin);
            }
        }
        let mut out = None;
        let mut fresh = true;
        for it in 0..MAX_ITERATIONS {
            // The alignment is chosen on the linearisation the update starts from (at the
            // previous estimate) and on every new one; the model moved to its answer within
            // the sensitivities' reach keeps it.
            let (te, trusted) = self.align(force, accel, fresh)?;
            out = Some(te);
            let far = self.rule.is_some_and(|tol| {
                2.0 * te.mass_sigma_kg > FAR * tol.0 * te.mass_kg
                    || 2.0 * te.velocity_sigma_m_s > FAR * tol.1 * te.velocity_m_s
            });
            if trusted || it + 1 == MAX_ITERATIONS || (far && it + 1 >= FAR_ITERATIONS) {
                break;
            }
            let before = self.simulations;
            self.relinearise(self.theta, force, accel, n)?;
            fresh = self.simulations >= before + 3;
        }
        out
    }

    /// The estimate at the cheapest alignment (with `shift`, the three shifted while a
    /// neighbour is the cheapest, at most [`MAX_CONTACT_SHIFTS`] times; else the middle
    /// one), and whether it is within the linear model's trust of the model's point.
    fn align(
        &mut self,
        force: &[f64],
        accel: Option<&[f64]>,
        shift: bool,
    ) -> Option<(TrackEstimate, bool)> {
        let mut lin = self.lin.take()?;
        let mut shifts = 0;
        // The rows fitted (the shifts re-sum the same samples).
        let rows = lin.used * if lin.accel.is_some() { 2 } else { 1 };
        let (k, sol) = loop {
            let sols = [0, 1, 2].map(|k| self.solve(&lin, k));
            // A model that does not explain the samples (a bounce on an absorber not at
            // rest, another rig) is not aligned: the contact sample's step is at most
            // (50 sigma)^2 of the cost, and shifting would re-sum every sample each time.
            let explained = sols[1]
                .is_none_or(|s| s.cost <= MISMATCH_CHI2 * rows.saturating_sub(5).max(1) as f64);
            let best = (0..3)
                .filter(|&k| lin.acc[k].t0 >= 0.0 && ((shift && explained) || k == 1))
                .filter_map(|k| sols[k].map(|s| (k, s)))
                .min_by(|a, b| {
                    a.1.cost
                        .total_cmp(&b.1.cost)
                        .then((a.0 != 1).cmp(&(b.0 != 1)))
                });
            let Some((k, s)) = best else {
                self.lin = Some(lin);
                return None;
            };
            if k == 1 || shifts == MAX_CONTACT_SHIFTS {
                break (k, s);
            }
            shifts += 1;
            self.shifts += 1;
            let d = if k == 0 { -1.0 } else { 1.0 };
            let mut new = Acc {
                t0: lin.acc[k].t0 + d / self.fs,
                a: M5::zeros(),
                b: V5::zeros(),
                rr: 0.0,
            };
            self.add_samples(&lin, &mut new, force, accel, (0, lin.used));
            if k == 0 {
                lin.acc.rotate_right(1);
                lin.acc[0] = new;
            } else {
                lin.acc.rotate_left(1);
                lin.acc[2] = new;
            }
        };
        let (m, v) = lin.at();
        let d = sol.delta;
        let next = [
            step_in_inverse_mass(m, d[0]).clamp(self.mass_range.0, self.mass_range.1),
            (v + d[1]).clamp(self.velocity_range.0, self.velocity_range.1),
            lin.acc[k].t0 + d[2],
            self.offsets[0] + d[3],
            self.offsets[1] + d[4],
        ];
        if !next.iter().all(|x| x.is_finite()) {
            self.lin = Some(lin);
            return None;
        }
        let chi2 = sol.cost.max(0.0) / (rows.saturating_sub(5).max(1)) as f64;
        // Sigmas that follow the residual: widened when the fit is worse than the noise.
        let f = SIGMA_FACTOR * chi2.max(1.0).sqrt();
        let (sm, sv) = (sol.cov[(0, 0)].sqrt(), sol.cov[(1, 1)].sqrt());
        let trusted = (next[0] - m).abs() <= (TRUST_SIGMAS * sm).max(TRUST_RELATIVE[0] * m)
            && (next[1] - v).abs() <= (TRUST_SIGMAS * sv).max(TRUST_RELATIVE[1] * v);
        // The mass's sigma carried from the model's point to the estimate as the step was
        // taken, in 1/M1 (its sigma there is the same): times (M1 / M1 at the point)^2.
        let sm = sm * (next[0] / m).powi(2);
        self.theta = next;
        self.lin = Some(lin);
        Some((
            TrackEstimate {
                mass_kg: next[0],
                velocity_m_s: next[1],
                mass_sigma_kg: f * sm,
                velocity_sigma_m_s: f * sv,
                correlation: sol.cov[(0, 1)] / (sm * sv),
                contact_s: next[2],
                offset_n: next[3],
                reduced_chi_square: chi2,
            },
            trusted,
        ))
    }

    /// The least-squares answer of alignment `k`, the first sample in contact held: a
    /// contact instant beyond its sample's interval ((j - 1, j] samples for the first sample
    /// j) is held at the interval's edge and the rest solved for it.
    fn solve(&self, lin: &Linearisation, k: usize) -> Option<Solved> {
        let acc = &lin.acc[k];
        let mut a = acc.a;
        if lin.accel.is_none() {
            a[(4, 4)] = 1.0;
        }
        let mut cov = scaled_inverse(&a)?;
        let mut delta = cov * acc.b;
        // (The edges themselves within a rounding: an instant held at j is in j's interval.)
        let j = (acc.t0 * self.fs - 1e-9).ceil();
        let (lo, hi) = ((j - 1.0 + 1e-6) / self.fs - acc.t0, j / self.fs - acc.t0);
        let held = delta[2].clamp(lo, hi.max(lo));
        if held != delta[2] {
            let (mut ah, mut bh) = (a, acc.b);
            for i in 0..5 {
                bh[i] -= a[(i, 2)] * held;
                ah[(i, 2)] = 0.0;
                ah[(2, i)] = 0.0;
            }
            ah[(2, 2)] = 1.0;
            bh[2] = held;
            // Held there, the contact instant is not a free parameter of the answer: the
            // covariance is the rest's with it fixed.
            let inv = scaled_inverse(&ah)?;
            delta = inv * bh;
            cov = inv;
        }
        let cost = acc.rr - 2.0 * acc.b.dot(&delta) + (delta.transpose() * acc.a * delta)[(0, 0)];
        Some(Solved { delta, cov, cost })
    }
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

/// The mass a linear step `dm` from `m` leads to, taken in 1/M1: the early waveform depends
/// on the mass through the acceleration F/M1, nearly linearly in 1/M1, so that from a mass far
/// off the step lands near the answer (in M1 itself, it undershoots a heavier mass and
/// overshoots a lighter one, and took four or five linearisations from the range's middle).
/// The linear answer is the same to first order; a step to 1/M1 <= 0 is an infinite mass.
fn step_in_inverse_mass(m: f64, dm: f64) -> f64 {
    let q = 1.0 - dm / m;
    if q > 0.0 {
        m / q
    } else {
        f64::INFINITY
    }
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

#[cfg(test)]
mod tests {
    use super::{step_in_inverse_mass, Track};
    use crate::identify::features::trigger_index;
    use crate::rig::Rig;
    use crate::validation::{measure, Impact, Measurement};

    /// The track on the first `n` samples of `force`, estimated every 100 samples.
    fn track_on(force: &[f64], n: usize) -> (Track, f64) {
        let rig = Rig::default();
        let trigger = trigger_index(force).unwrap();
        let ranges = ((10.0, 55.0), (0.99, 3.13));
        let mut t = Track::new(&rig, 100_000.0, 50_000.0, ranges, force, None, trigger);
        let mut chi2 = f64::NAN;
        for m in (trigger + 100..=n).step_by(100) {
            chi2 = t.update(force, None, m).unwrap().reduced_chi_square;
        }
        (t, chi2)
    }

    /// A trace the rig's model cannot explain (the force three times what any mass and
    /// velocity of the range give) is not aligned: its reduced chi-square is far above
    /// `MISMATCH_CHI2`, and no alignment is summed afresh; the trace itself fits.
    #[test]
    fn a_trace_the_model_does_not_explain_is_not_aligned() {
        let imp = Impact {
            pressure_pa: 100_000.0,
            mass_kg: 30.0,
            velocity_m_s: 2.0,
        };
        let meas = Measurement {
            seed: 3,
            ..Measurement::default()
        };
        let trace = measure(&Rig::default(), &imp, &meas, 0).unwrap();
        let f = trace.force_n;
        let n = f.len().min(trigger_index(&f).unwrap() + 900);
        let (_, chi2) = track_on(&f, n);
        assert!(chi2 < 3.0, "the trace fits: {chi2}");
        let level = f[0];
        let tripled: Vec<f64> = f.iter().map(|v| level + 3.0 * (v - level)).collect();
        let (t, chi2) = track_on(&tripled, n);
        assert!(chi2 > 10.0 * super::MISMATCH_CHI2, "{chi2}");
        assert_eq!(t.shifts, 0);
    }

    /// For a force a + b/M1 (the early waveform's dependence on the mass), one linear step
    /// taken in 1/M1 lands on the answer from either side; past 1/M1 = 0, an infinite mass.
    #[test]
    fn a_step_in_the_inverse_mass_is_exact_for_a_force_linear_in_it() {
        let (a, b) = (300.0, 4.0e4);
        let f = |m: f64| a + b / m;
        let df = |m: f64| -b / (m * m);
        for (from, to) in [(10.0, 25.0), (55.0, 25.0), (23.45, 51.5)] {
            let dm = (f(to) - f(from)) / df(from);
            let got = step_in_inverse_mass(from, dm);
            assert!((got / to - 1.0).abs() < 1e-12, "{from} -> {got}, not {to}");
        }
        assert_eq!(step_in_inverse_mass(20.0, 20.0), f64::INFINITY);
        assert_eq!(step_in_inverse_mass(20.0, 30.0), f64::INFINITY);
    }
}
