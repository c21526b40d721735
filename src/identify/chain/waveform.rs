//! The whitened waveform fit: after the features' generalised least squares, mass and
//! velocity refined by a fit of the samples themselves with the rig's own model, the residual
//! and the Jacobian passed through the baseline's AR prediction-error filter A(z) so that
//! what is summed is white (generalised least squares on the samples).
//!
//! The response map's 12 features are bin means: 1% pink noise puts its power where they read
//! the waveform, and no weighting of them recovers what they do not hold. The samples do:
//! the rig's model predicts every one of them from (M1, V0), and under the AR model
//! `e_t = sum_k a_k e_{t-k} + eps_t` the innovations `A(z) r` of the residual `r = y - model`
//! are white with the baseline's innovation variance `s2`. So the fit minimises
//!
//! ```text
//! sum_t (A(z) [y - F(. - t0; M1, V0) - sum_j c_j x_t^j])_t^2,   x_t = (t - t_m) / h
//! ```
//!
//! over the samples from 1 ms before the identification's onset to the end of the map's
//! feature window after it (what the features read: the decision time is unchanged), the
//! filter's p samples of history before that included; theta = (M1, V0, t0, c_0..c_3): mass,
//! velocity, contact instant, and a cubic in the time over the window (t_m its middle, h its
//! half-width) for the force offset and pink noise's slow wander that the AR model of order
//! <= 16 leaves. With a slope only, the wander was read as the gas spring's slow shape and the
//! heavy masses' answers sat at minima 10-30 cost units below the truth's (mass error mean
//! 1.66% on the development seed; with the cubic 1.50%; a quintic overfits: 2.69%). F is the
//! simulator's contact force (valve closed, as the map's drops are) through the declared chain's analog links, sampled at
//! [`OVERSAMPLING`] times the trace's rate and read at the trace's instants by cubics.
//!
//! The start is the lowest of the features' answer and its neighbours in `SCAN` (+-4% and
//! +-8% of the mass, +-0.4% of the velocity): from the features' answer alone a few fits
//! (fast, violent strokes) stayed at a cost hundreds of units above the truth's, the velocity
//! off by 0.9%. Then Levenberg-Marquardt: dF/dM1 and dF/dV0 forward differences of two
//! more simulations, dF/dt0 the model's slope, at most [`MAX_ITERATIONS`] steps; then hops
//! of the mass along the valley (`HOPS`), a descent again from a lower one, at most
//! `HOP_ROUNDS` rounds. The samples reading across a jump of the model's force (each
//! contact's start, `missing::jumps`) are left out of the Jacobian and the step, not of the cost.
//! The covariance is `s2 (J_w^T J_w)^-1` (J_w the whitened Jacobian), or the sandwich with
//! the innovations' leftover correlation when wider, widened by the reduced chi-square
//! `|A(z) r|^2 / s2 / (n - 7)` when above 1, plus what the hum's estimate leaves
//! ([`hum_covariance`]); it is the stated one. That reduced chi-square is the fit verdict's.
//! The fit reads samples as acquired: a chain with a
//! software filter is refused here, and the door hands it the samples before the filter with
//! the filter left out of the chain (`service::chain::unfiltered_for_waveform`).

use std::cell::RefCell;

use nalgebra::{Cholesky, Const, DMatrix, Matrix2, SMatrix, SVector};
use serde::{Deserialize, Serialize};

use super::declared::{Chain, Channel};
use crate::identify::waveform_fit::{model_force, read};
use crate::identify::TraceInput;
use crate::rig::Rig;
use crate::signal::ar::ArModel;
use crate::signal::hum::HumFit;
use crate::signal::lti::Cascade;
use missing::{jumps, project_out, Impulse};

mod missing;

/// Gauss-Newton steps at most.
pub const MAX_ITERATIONS: usize = 12;
/// Relative hops of the mass along the valley tried after the descent (see [`refine`]).
const HOPS: [f64; 4] = [-0.04, -0.015, 0.015, 0.04];
/// Rounds of hops at most.
const HOP_ROUNDS: usize = 3;
/// The starts tried (relative steps of the mass and the velocity from the features').
const SCAN: [(f64, f64); 7] = [
    (0.0, 0.0),
    (-0.08, 0.0),
    (-0.04, 0.0),
    (0.04, 0.0),
    (0.08, 0.0),
    (0.0, -0.004),
    (0.0, 0.004),
];
/// The model's sampling rate over the trace's.
pub const OVERSAMPLING: f64 = 2.0;
/// Samples before the onset fitted (s).
const BEFORE_S: f64 = 1e-3;
/// Zeros before contact in the model (s), for the analog links' response there.
const PRE_S: f64 = 1e-3;
/// The first stretch of the window the coarse scan of the contact instant reads (s).
const ALIGN_HEAD_S: f64 = 3e-3;
/// How far the contact instant is scanned each way at the start (s), then after each step.
const ALIGN_SPAN_S: f64 = 4e-4;
const REALIGN_SPAN_S: f64 = 3e-5;
/// Lags of the innovations' leftover autocovariance in the sandwich.
const SANDWICH_LAGS: usize = 400;
/// Terms of the slow baseline fitted: a polynomial of this many coefficients in the time.
const NUISANCE: usize = 4;
/// Fitted parameters: M1, V0, t0, then the baseline's polynomial.
const P: usize = 3 + NUISANCE;
/// The parameters stepped (the contact instant is scanned).
const K: usize = P - 1;
const KEEP: [usize; K] = [0, 1, 3, 4, 5, 6];

type Mat = SMatrix<f64, P, P>;
/// The Cholesky factor of the baseline polynomial's Gram matrix.
type GramFactor = Cholesky<f64, Const<NUISANCE>>;
type Vect = SVector<f64, P>;

/// What the refinement starts from and reads.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Start {
    /// The features' mass (kg).
    pub mass_kg: f64,
    /// The features' velocity (m/s).
    pub velocity_m_s: f64,
    /// The identification's onset (s from the input's first sample).
    pub onset_s: f64,
    /// The baseline's force offset (N).
    pub offset_n: f64,
    /// How much of the trace after the onset is fitted (s).
    pub window_s: f64,
    /// The box the answer is kept in: mass (kg) then velocity (m/s), each (min, max).
    pub bounds: [(f64, f64); 2],
}

/// What the whitened waveform fit did, as the answer reports it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct WaveformReport {
    /// Samples whose innovations were summed.
    pub samples: usize,
    /// The stretch after the onset fitted (s).
    pub window_s: f64,
    /// Gauss-Newton steps made.
    pub iterations: usize,
    /// Simulations of the rig's model run.
    pub simulations: usize,
    /// The whitened residual's reduced chi-square (its innovations over the baseline's).
    pub reduced_chi_square: f64,
    /// The features' answer it started from: mass (kg).
    pub start_mass_kg: f64,
    /// The features' answer it started from: velocity (m/s).
    pub start_velocity_m_s: f64,
}

/// The refined answer.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Refined {
    /// M1 (kg).
    pub mass_kg: f64,
    /// V0 (m/s).
    pub velocity_m_s: f64,
    /// Covariance of (M1, V0).
    pub covariance: Matrix2<f64>,
    /// What was done.
    pub report: WaveformReport,
}

struct Problem<'a> {
    rig: &'a Rig,
    ar: &'a ArModel,
    fs: f64,
    fine: f64,
    dur: f64,
    /// First sample read (the filter's history), first whitened sample, end.
    h0: usize,
    i0: usize,
    i1: usize,
    y: &'a [f64],
    /// The instant the baseline's polynomial is centred on (s), and its half-width (s).
    tm: f64,
    half: f64,
    analog: Cascade,
    simulations: usize,
    /// The map's box: mass then velocity.
    bounds: [(f64, f64); 2],
    /// The innovations of the baseline polynomial's terms at [i0, i1): the filter is causal,
    /// so those over a shorter window are their first samples.
    basis_innovations: Vec<Vec<f64>>,
    /// The Cholesky factor of their Gram matrix over the last window length profiled (the
    /// contact instant's scan profiles many times over the same length).
    gram: RefCell<Option<(usize, Option<GramFactor>)>>,
}

impl Problem<'_> {
    /// The model's force on its own grid from PRE_S before contact, through the analog links.
    fn model(&mut self, m: f64, v: f64) -> Result<Vec<f64>, String> {
        self.simulations += 1;
        let mut x = vec![0.0; (PRE_S * self.fine).round() as usize];
        x.extend(model_force(self.rig, m, v, self.fine, self.dur)?);
        self.analog.apply(&mut x);
        Ok(x)
    }

    /// The model read at the samples [h0, i1) for contact at t0: values and slopes.
    fn sample(&self, model: &[f64], t0: f64) -> (Vec<f64>, Vec<f64>) {
        (self.h0..self.i1)
            .map(|i| read(model, self.fine, i as f64 / self.fs - t0 + PRE_S))
            .unzip()
    }

    /// The innovations of `x` (samples [h0, i1)) at [i0, i1).
    fn whiten(&self, x: &[f64]) -> Vec<f64> {
        let a = &self.ar.coefficients;
        let off = self.i0 - self.h0;
        (off..x.len())
            .map(|t| {
                x[t] - a
                    .iter()
                    .enumerate()
                    .map(|(k, c)| c * x[t - 1 - k])
                    .sum::<f64>()
            })
            .collect()
    }

    /// Term `j` of the baseline's polynomial at sample `i`.
    fn basis(&self, i: usize, j: usize) -> f64 {
        ((i as f64 / self.fs - self.tm) / self.half).powi(j as i32)
    }

    /// The residual at theta for the model's values `f` (samples [h0, i1)).
    fn residual(&self, f: &[f64], th: &Vect) -> Vec<f64> {
        (self.h0..self.i1)
            .zip(f)
            .map(|(i, f)| {
                self.y[i]
                    - f
                    - (0..NUISANCE)
                        .map(|j| th[3 + j] * self.basis(i, j))
                        .sum::<f64>()
            })
            .collect()
    }

    /// The whitened impulses of the samples whose reading of `model` at contact instant `t0`
    /// straddles one of its jumps (`missing::jumps`), over the first `len` whitened samples:
    /// each its offset there and its values (1, then -a_k).
    fn gap(&self, model: &[f64], t0: f64, len: usize) -> Vec<Impulse> {
        let a = &self.ar.coefficients;
        let (lo, hi) = (self.i0, self.i0 + len);
        let mut out: Vec<Impulse> = Vec::new();
        for i in jumps(model) {
            // Readings whose cubic's stencil holds both sides, and half a sample each way.
            let (u0, u1) = (
                (i as f64 - 1.0) / self.fine - 0.5 / self.fs,
                (i as f64 + 2.0) / self.fine + 0.5 / self.fs,
            );
            let j0 = ((u0 + t0 - PRE_S) * self.fs).ceil().max(lo as f64) as usize;
            let j1 = ((u1 + t0 - PRE_S) * self.fs).floor().min(hi as f64 - 1.0);
            for j in (j0..).take_while(|&j| j as f64 <= j1) {
                let off = j - lo;
                if out.iter().all(|g| g.0 != off) {
                    let n = (len - off).min(a.len() + 1);
                    let v = (0..n).map(|k| if k == 0 { 1.0 } else { -a[k - 1] });
                    out.push((off, v.collect()));
                }
            }
        }
        out
    }

    fn cost(&self, model: &[f64], th: &Vect) -> f64 {
        let (f, _) = self.sample(model, th[2]);
        self.whiten(&self.residual(&f, th))
            .iter()
            .map(|e| e * e)
            .sum()
    }

    /// The whitened cost at theta over the window's first `len` samples (all: `usize::MAX`),
    /// the offset and slope fitted (linear: projected out).
    fn profiled(&self, model: &[f64], th: &mut Vect, len: usize) -> f64 {
        let end = self.i0.saturating_add(len).min(self.i1);
        let f: Vec<f64> = (self.h0..end)
            .map(|i| read(model, self.fine, i as f64 / self.fs - th[2] + PRE_S).0)
            .collect();
        let r: Vec<f64> = (self.h0..end).zip(&f).map(|(i, f)| self.y[i] - f).collect();
        let rw = self.whiten(&r);
        let w: Vec<&[f64]> = self
            .basis_innovations
            .iter()
            .map(|b| &b[..rw.len()])
            .collect();
        let dot = |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(x, y)| x * y).sum::<f64>();
        let b = SVector::<f64, NUISANCE>::from_fn(|i, _| dot(w[i], &rw));
        let mut gram = self.gram.borrow_mut();
        if gram.as_ref().is_none_or(|(n, _)| *n != rw.len()) {
            let g = SMatrix::<f64, NUISANCE, NUISANCE>::from_fn(|i, j| dot(w[i], w[j]));
            *gram = Some((rw.len(), g.cholesky()));
        }
        let Some(x) = gram
            .as_ref()
            .and_then(|(_, c)| c.as_ref())
            .map(|c| c.solve(&b))
        else {
            return f64::INFINITY;
        };
        for j in 0..NUISANCE {
            th[3 + j] = x[j];
        }
        dot(&rw, &rw) - b.dot(&x)
    }

    /// The contact instant re-fitted to `model` from `th` (the offset and slope with it): the
    /// force rises steeply at contact, so the cost is scanned, `span` each way, coarse on
    /// the first milliseconds then fine on the whole window. No simulation.
    fn align(&self, model: &[f64], th: &mut Vect, span: f64) {
        let mut best = (f64::INFINITY, th[2]);
        let head =
            (ALIGN_HEAD_S * self.fs) as usize + (self.i0 as f64 - th[2] * self.fs).abs() as usize;
        for (step, len, centre) in [(1e-5, head, th[2]), (1e-6, usize::MAX, f64::NAN)] {
            let c0 = if centre.is_nan() { best.1 } else { centre };
            let k = if centre.is_nan() {
                10
            } else {
                (span / step).round() as i64
            };
            best = (f64::INFINITY, c0);
            for j in -k..=k {
                let mut t = *th;
                t[2] = c0 + j as f64 * step;
                let c = self.profiled(model, &mut t, len);
                if c < best.0 {
                    best = (c, t[2]);
                }
            }
        }
        th[2] = best.1;
        self.profiled(model, th, usize::MAX);
    }

    /// The whitened normal equations at theta (model `base` there).
    fn normal(&mut self, base: &[f64], th: &Vect) -> Result<(Mat, Vect, Vec<Vec<f64>>), String> {
        let (m, v, t0) = (th[0], th[1], th[2]);
        let (hm, hv) = (1e-3 * m, 1e-3 * v);
        let (f, _) = self.sample(base, t0);
        let ht = 1.0 / self.fine;
        let fa = self.sample(base, t0 + ht).0;
        let fb = self.sample(base, t0 - ht).0;
        let mm = self.model(m + hm, v)?;
        let fm = self.sample(&mm, t0).0;
        let mv = self.model(m, v + hv)?;
        let fv = self.sample(&mv, t0).0;
        let n = f.len();
        let col = |j: usize, i: usize| -> f64 {
            match j {
                0 => (fm[i] - f[i]) / hm,
                1 => (fv[i] - f[i]) / hv,
                _ => (fa[i] - fb[i]) / (2.0 * ht),
            }
        };
        let cols: Vec<Vec<f64>> = (0..P)
            .map(|j| match j {
                0..3 => self.whiten(&(0..n).map(|i| col(j, i)).collect::<Vec<_>>()),
                _ => self.basis_innovations[j - 3].clone(),
            })
            .collect();
        let mut rw = self.whiten(&self.residual(&f, th));
        // The samples reading across a jump of the model are left out of the step and the
        // information (see `missing::jumps`); the cost still holds them.
        let gs = self.gap(base, t0, rw.len());
        let mut cols = cols;
        for c in cols.iter_mut().chain(std::iter::once(&mut rw)) {
            project_out(&gs, c);
        }
        let mut a = Mat::zeros();
        let mut b = Vect::zeros();
        for t in 0..rw.len() {
            let g = Vect::from_fn(|j, _| cols[j][t]);
            a += g * g.transpose();
            b += g * rw[t];
        }
        Ok((a, b, cols))
    }
}

impl Problem<'_> {
    /// Keeps theta's mass and velocity in the map's box.
    fn clamp(&self, th: &mut Vect) {
        for (j, (lo, hi)) in self.bounds.iter().enumerate() {
            th[j] = th[j].clamp(*lo, *hi);
        }
    }

    /// Neighbouring minima: hops of the mass along the valley from `th` (the velocity moved
    /// along its regression on the mass in `normal`^-1), the contact instant, offset and
    /// slope re-fitted at each: the lowest, when it is lower than `th`, and its model.
    fn hop(
        &mut self,
        th: &Vect,
        base: &[f64],
        normal: &Mat,
    ) -> Result<Option<(Vect, Vec<f64>)>, String> {
        let sub = SMatrix::<f64, K, K>::from_fn(|i, j| normal[(KEEP[i], KEEP[j])]);
        let slope = sub.try_inverse().map_or(0.0, |c| c[(1, 0)] / c[(0, 0)]);
        let at = self.cost(base, th);
        let mut best: Option<(f64, Vect, Vec<f64>)> = None;
        for h in HOPS {
            let mut cand = *th;
            cand[0] += h * th[0];
            cand[1] += slope * h * th[0];
            self.clamp(&mut cand);
            let model = self.model(cand[0], cand[1])?;
            self.align(&model, &mut cand, ALIGN_SPAN_S);
            let c = self.cost(&model, &cand);
            if c < at && best.as_ref().is_none_or(|b| c < b.0) {
                best = Some((c, cand, model));
            }
        }
        Ok(best.map(|(_, t, m)| (t, m)))
    }

    /// The start: the features' answer or a neighbour along the mass or the velocity,
    /// whichever has the lowest cost (the contact instant, offset and slope re-fitted).
    fn scan(&mut self, th: &mut Vect) -> Result<Vec<f64>, String> {
        let mut best: Option<(f64, Vect, Vec<f64>)> = None;
        for (dm, dv) in SCAN {
            let mut cand = *th;
            cand[0] *= 1.0 + dm;
            cand[1] *= 1.0 + dv;
            self.clamp(&mut cand);
            let model = self.model(cand[0], cand[1])?;
            self.align(&model, &mut cand, ALIGN_SPAN_S);
            let c = self.cost(&model, &cand);
            if best.as_ref().is_none_or(|b| c < b.0) {
                best = Some((c, cand, model));
            }
        }
        let (_, t, m) = best.ok_or("no start")?;
        *th = t;
        Ok(m)
    }

    /// Levenberg-Marquardt on (M1, V0, c, b) from `th` (its model `base`), the contact
    /// instant held and re-scanned after each trial (the force's steep rise makes the cost in
    /// it a staircase): the steps made, the last normal matrix and whitened Jacobian columns.
    fn descend(&mut self, th: &mut Vect, base: &mut Vec<f64>) -> Result<Descent, String> {
        let mut cost = self.cost(base, th);
        let mut lambda = 1e-3;
        let mut k = 0;
        loop {
            k += 1;
            let (a, b, columns) = self.normal(base, th)?;
            let sub = SMatrix::<f64, K, K>::from_fn(|i, j| a[(KEEP[i], KEEP[j])]);
            let sb = SVector::<f64, K>::from_fn(|i, _| b[KEEP[i]]);
            let mut moved = false;
            for _ in 0..8 {
                let mut damped = sub;
                for q in 0..K {
                    damped[(q, q)] *= 1.0 + lambda;
                }
                let Some(d) = damped.cholesky().map(|c| c.solve(&sb)) else {
                    lambda *= 10.0;
                    continue;
                };
                let mut cand = *th;
                for (i, &q) in KEEP.iter().enumerate() {
                    cand[q] += d[i];
                }
                self.clamp(&mut cand);
                let model = self.model(cand[0], cand[1])?;
                self.align(&model, &mut cand, REALIGN_SPAN_S);
                let c = self.cost(&model, &cand);
                if c <= cost {
                    let small = ((cand[0] - th[0]) / th[0]).abs() < 1e-5
                        && ((cand[1] - th[1]) / th[1]).abs() < 1e-6;
                    (*th, *base, cost) = (cand, model, c);
                    moved = !small;
                    lambda = (lambda / 3.0).max(1e-7);
                    break;
                }
                lambda *= 4.0;
            }
            if !moved || k >= MAX_ITERATIONS {
                return Ok((k, a, columns));
            }
        }
    }
}

/// A descent's steps, last normal matrix and whitened Jacobian columns.
type Descent = (usize, Mat, Vec<Vec<f64>>);

/// The covariance of (M1, V0): the contact instant is fixed by the force's steep rise to a
/// small part of a sample, so the information is that of (M1, V0, c, b) with it held; the
/// white innovations' `s2` times its inverse, or (when wider) the sandwich of that inverse
/// around what the innovations' leftover correlation `gamma` (measured on the baseline)
/// makes of the whitened Jacobian `columns`.
fn covariance(
    normal: &Mat,
    columns: &[Vec<f64>],
    gamma: &[f64],
    s2: f64,
) -> Result<Matrix2<f64>, String> {
    let inv = stepped_inverse(normal)?;
    let meat = meat(columns, gamma);
    let pick = |m: SMatrix<f64, K, K>| m.fixed_view::<2, 2>(0, 0).into_owned();
    let (cs, cw) = (pick(inv * meat * inv), pick(inv * s2));
    let wider = cs[(0, 0)] > cw[(0, 0)] || cs[(1, 1)] > cw[(1, 1)];
    Ok(if wider { cs } else { cw })
}

/// The inverse of `normal` over the stepped parameters (the contact instant held).
fn stepped_inverse(normal: &Mat) -> Result<SMatrix<f64, K, K>, String> {
    SMatrix::<f64, K, K>::from_fn(|i, j| normal[(KEEP[i], KEEP[j])])
        .try_inverse()
        .ok_or_else(|| "the whitened fit's normal matrix is singular".into())
}

/// What the hum's estimate leaves in (M1, V0): the hum subtracted is the baseline's fit, and
/// its coefficients' error (their covariance `hum.covariance`) is a sum of the harmonics'
/// cosines and sines in the window; each, whitened (and off the gap, as the columns are),
/// moves the fit by the normal matrix's inverse times the Jacobian's projection of it.
/// `at` is the absolute index of the input's first sample (the hum's phases count from
/// there).
fn hum_covariance(
    pb: &Problem,
    (normal, columns, gs): (&Mat, &[Vec<f64>], &[Impulse]),
    hum: &HumFit,
    at: usize,
) -> Result<Matrix2<f64>, String> {
    let inv = stepped_inverse(normal)?;
    let nh = hum.coefficients.len();
    let mut sens = DMatrix::<f64>::zeros(2, 2 * nh);
    for h in 0..nh {
        let om = hum.omega() * (h + 1) as f64;
        for q in 0..2 {
            let x: Vec<f64> = (pb.h0..pb.i1)
                .map(|i| {
                    let ph = om * (at + i) as f64;
                    if q == 0 {
                        ph.cos()
                    } else {
                        ph.sin()
                    }
                })
                .collect();
            let mut xw = pb.whiten(&x);
            project_out(gs, &mut xw);
            let jt = SVector::<f64, K>::from_fn(|r, _| {
                columns[KEEP[r]].iter().zip(&xw).map(|(a, b)| a * b).sum()
            });
            let d = inv * jt;
            sens[(0, 2 * h + q)] = d[0];
            sens[(1, 2 * h + q)] = d[1];
        }
    }
    let c = &sens * &hum.covariance * sens.transpose();
    Ok(Matrix2::new(c[(0, 0)], c[(0, 1)], c[(1, 0)], c[(1, 1)]))
}

/// `J^T Gamma J` over the stepped columns, `Gamma` the symmetric Toeplitz matrix of `gamma`
/// (zero beyond its last lag): `Gamma` applied to each column once, then the dot products
/// (the double sum over lags and samples, about three times cheaper).
fn meat(columns: &[Vec<f64>], gamma: &[f64]) -> SMatrix<f64, K, K> {
    let len = columns.first().map_or(0, |c| c.len());
    let lags = gamma.len().saturating_sub(1);
    let spread: Vec<Vec<f64>> = KEEP
        .iter()
        .map(|&j| {
            let c = &columns[j];
            (0..len)
                .map(|t| {
                    let (lo, hi) = (t.saturating_sub(lags), (t + lags).min(len - 1));
                    (lo..=hi).map(|s| gamma[t.abs_diff(s)] * c[s]).sum::<f64>()
                })
                .collect()
        })
        .collect();
    SMatrix::<f64, K, K>::from_fn(|i, j| {
        columns[KEEP[i]]
            .iter()
            .zip(&spread[j])
            .map(|(a, b)| a * b)
            .sum::<f64>()
    })
}

/// The innovations' autocovariance beyond lag 0 that the AR model leaves (pink noise's
/// slowest part, which an AR model of order <= 16 does not hold): of `baseline` whitened by
/// `ar`, lags 0..=`lags`, Bartlett-tapered (so the sandwich stays positive).
fn leftover_autocovariance(ar: &ArModel, baseline: &[f64], lags: usize) -> Vec<f64> {
    let p = ar.order();
    if baseline.len() < p + 4 * lags.max(1) {
        return vec![ar.innovation_variance];
    }
    let mean = baseline.iter().sum::<f64>() / baseline.len() as f64;
    let x: Vec<f64> = baseline.iter().map(|v| v - mean).collect();
    let e = &ar.whiten(&x)[p..];
    let m = e.iter().sum::<f64>() / e.len() as f64;
    let e: Vec<f64> = e.iter().map(|v| v - m).collect();
    let n = e.len() as f64;
    (0..=lags)
        .map(|l| {
            let g = e[..e.len() - l]
                .iter()
                .zip(&e[l..])
                .map(|(a, b)| a * b)
                .sum::<f64>()
                / n;
            g * (1.0 - l as f64 / (lags + 1) as f64)
        })
        .collect()
}

/// The fit's problem: the samples read, the model's grid, the chain's analog links.
fn problem<'a>(
    input: &'a TraceInput,
    rig: &'a Rig,
    ar: &'a ArModel,
    chain: &Chain,
    start: &Start,
) -> Result<Problem<'a>, String> {
    if chain.software_filter.is_some() {
        return Err("a software filter is declared".into());
    }
    let fs = input.sample_rate_hz;
    let p = ar.order();
    let i0 = ((start.onset_s - BEFORE_S) * fs).floor().max(p as f64) as usize;
    let i1 = (((start.onset_s + start.window_s) * fs).ceil() as usize).min(input.force_n.len());
    if i1 < i0 + 4 * P + 20 {
        return Err("too few samples after the onset".into());
    }
    let fine = (OVERSAMPLING * fs).max(50e3);
    let mut pb = Problem {
        rig,
        ar,
        fs,
        fine,
        dur: i1 as f64 / fs - start.onset_s + 2e-3,
        h0: i0 - p,
        i0,
        i1,
        y: &input.force_n,
        tm: 0.5 * (i0 - p + i1) as f64 / fs,
        half: 0.5 * (i1 - i0 + p) as f64 / fs,
        analog: chain
            .analog(Channel::Force, fine)
            .map_err(|e| e.to_string())?,
        simulations: 0,
        bounds: start.bounds,
        basis_innovations: Vec::new(),
        gram: RefCell::new(None),
    };
    pb.basis_innovations = (0..NUISANCE)
        .map(|j| pb.whiten(&(pb.h0..pb.i1).map(|i| pb.basis(i, j)).collect::<Vec<_>>()))
        .collect();
    Ok(pb)
}

/// The whitened cost at (`mass_kg`, `velocity_m_s`), the contact instant, offset and slope
/// re-fitted from `start` (see [`refine`]): for a look at the cost's landscape.
pub fn profile_cost(
    input: &TraceInput,
    rig: &Rig,
    ar: &ArModel,
    chain: &Chain,
    start: &Start,
    (mass_kg, velocity_m_s): (f64, f64),
) -> Result<f64, String> {
    let mut pb = problem(input, rig, ar, chain, start)?;
    let mut th = Vect::zeros();
    (th[0], th[1], th[2], th[3]) = (mass_kg, velocity_m_s, start.onset_s, start.offset_n);
    let model = pb.model(mass_kg, velocity_m_s)?;
    pb.align(&model, &mut th, ALIGN_SPAN_S);
    Ok(pb.cost(&model, &th))
}

/// Refines `start` by the whitened waveform fit of `input`'s force (the hum removed) with the
/// model of `rig` (charged to the identification's pressure), the noise model `ar` and the
/// chain's dynamics `chain` (see the module docs). Errors say why it could not be made.
pub fn refine(
    input: &TraceInput,
    rig: &Rig,
    (ar, baseline, hum): (&ArModel, &[f64], Option<(&HumFit, usize)>),
    chain: &Chain,
    start: &Start,
) -> Result<Refined, String> {
    let mut pb = problem(input, rig, ar, chain, start)?;
    let mut th = Vect::zeros();
    (th[0], th[1], th[2], th[3]) = (
        start.mass_kg,
        start.velocity_m_s,
        start.onset_s,
        start.offset_n,
    );
    let mut base = pb.scan(&mut th)?;
    let mut iterations = 0;
    let (mut normal, mut columns) = (Mat::zeros(), Vec::new());
    for round in 0..=HOP_ROUNDS {
        if round > 0 {
            let Some((cand, model)) = pb.hop(&th, &base, &normal)? else {
                break;
            };
            (th, base) = (cand, model);
        }
        let (k, a, c) = pb.descend(&mut th, &mut base)?;
        (iterations, normal, columns) = (iterations + k, a, c);
    }
    let cost = pb.cost(&base, &th);
    let n = pb.i1 - pb.i0;
    let s2 = ar.innovation_variance.max(1e-300);
    let rchi2 = cost / s2 / (n - P) as f64;
    let gamma = leftover_autocovariance(ar, baseline, SANDWICH_LAGS);
    let mut cov = covariance(&normal, &columns, &gamma, s2)? * rchi2.max(1.0);
    if let Some((h, at)) = hum {
        let gs = pb.gap(&base, th[2], n);
        cov += hum_covariance(&pb, (&normal, &columns, &gs), h, at)?;
    }
    Ok(Refined {
        mass_kg: th[0],
        velocity_m_s: th[1],
        covariance: cov,
        report: WaveformReport {
            samples: n,
            window_s: start.window_s,
            iterations,
            simulations: pb.simulations,
            reduced_chi_square: rchi2,
            start_mass_kg: start.mass_kg,
            start_velocity_m_s: start.velocity_m_s,
        },
    })
}

/// The identification `id` (made on the conditioned `input`, times from its first sample)
/// refined by [`refine`] with the model of `rig` (the map's, charged to the answer's
/// pressure), the noise model of `noise`, the chain's dynamics `chain` and the map `map` (its
/// box bounds the answer; `window_s` its features' window): mass, velocity, their
/// uncertainty, the energy, the fit and the boundary become the whitened fit's. The error says
/// why it could not be made (`id` is then left as it is).
pub fn apply(
    id: &mut crate::identify::Identification,
    input: &TraceInput,
    (rig, chain): (&Rig, &Chain),
    (noise, baseline): (&super::FeatureNoise, &[f64]),
    map: &crate::identify::response_map::ResponseMap,
    window_s: f64,
) -> Result<WaveformReport, String> {
    let mut rig = *rig;
    rig.initial_gauge_pressure_pa = id.initial_gauge_pressure_pa;
    let start = Start {
        mass_kg: id.mass_kg,
        velocity_m_s: id.velocity_m_s,
        onset_s: id.onset_s,
        offset_n: id.features.offset_n,
        window_s,
        bounds: [
            (map.mass.min(), map.mass.max()),
            (map.velocity.min(), map.velocity.max()),
        ],
    };
    let hum = Some((&noise.hum, noise.read_from));
    let r = refine(input, &rig, (&noise.ar, baseline, hum), chain, &start)?;
    // The stated covariance is the fit's own: the noise's (with the innovations' leftover
    // correlation), widened by the reduced chi-square, plus what the hum's estimate leaves.
    let cov = r.covariance;
    let (energy, unc) = crate::identify::energy_and_uncertainty(r.mass_kg, r.velocity_m_s, &cov);
    id.mass_kg = r.mass_kg;
    id.velocity_m_s = r.velocity_m_s;
    id.drop_height_m = crate::rig::drop_height_from_velocity(r.velocity_m_s);
    id.energy_j = energy;
    id.uncertainty = unc;
    id.fit = Some(crate::identify::Fit::of(r.report.reduced_chi_square));
    let mut warnings = Vec::new();
    id.boundary = crate::identify::Boundary::on_map(map, r.mass_kg, r.velocity_m_s, &mut warnings);
    id.warnings
        .retain(|w| !w.starts_with("the answer sits on the map's boundary"));
    id.warnings.extend(warnings);
    Ok(r.report)
}

/// The baseline the noise model was fitted on (its last [`crate::signal::ar::MAX_SAMPLES`]),
/// hum removed, from the conditioned trace.
pub fn baseline_of(c: &super::Conditioned) -> &[f64] {
    let fs = c.input.sample_rate_hz;
    let f = &c.whole.force_n;
    let end = (c.noise.read_from + (super::READ_BASELINE_S * fs).round() as usize).min(f.len());
    let n = c
        .report
        .baseline_samples
        .min(crate::signal::ar::MAX_SAMPLES)
        .min(end);
    &f[end - n..end]
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::validation::{measure, Impact, Measurement};

    #[test]
    fn a_white_noise_trace_is_refined_to_the_truth() {
        let rig = Rig::default();
        let imp = Impact {
            mass_kg: 30.0,
            velocity_m_s: 2.2,
            pressure_pa: rig.initial_gauge_pressure_pa,
        };
        let meas = Measurement {
            force_noise: 0.0,
            seed: 5,
            ..Measurement::default()
        };
        let t = measure(&rig, &imp, &meas, 0).unwrap();
        let fs = t.sample_rate_hz;
        let onset = t
            .force_n
            .iter()
            .position(|&v| v > t.force_n[0] + 1.0)
            .unwrap() as f64
            / fs;
        let start = Start {
            mass_kg: 31.0,
            velocity_m_s: 2.21,
            onset_s: onset,
            offset_n: t.force_n[0],
            window_s: 0.0195,
            bounds: [(5.0, 60.0), (1.0, 4.0)],
        };
        let ar = ArModel::white(1.0);
        let r = refine(&t, &rig, (&ar, &[], None), &Chain::default(), &start).unwrap();
        eprintln!("{r:?}");
        assert!((r.mass_kg / 30.0 - 1.0).abs() < 1e-3, "{r:?}");
    }

    #[test]
    fn the_sandwich_meat_is_the_double_sum_over_lags() {
        let n = 37;
        let columns: Vec<Vec<f64>> = (0..P)
            .map(|j| {
                (0..n)
                    .map(|t| ((t * (j + 3)) as f64 * 0.37).sin() + 0.1 * j as f64)
                    .collect()
            })
            .collect();
        let gamma = [1.0, 0.5, -0.2, 0.05];
        let m = meat(&columns, &gamma);
        for i in 0..K {
            for j in 0..K {
                let (ci, cj) = (&columns[KEEP[i]], &columns[KEEP[j]]);
                let mut naive = 0.0;
                for (t, a) in ci.iter().enumerate() {
                    for (s, b) in cj.iter().enumerate() {
                        if let Some(g) = gamma.get(t.abs_diff(s)) {
                            naive += a * g * b;
                        }
                    }
                }
                assert!(
                    (m[(i, j)] - naive).abs() < 1e-9 * (1.0 + naive.abs()),
                    "{i} {j}"
                );
            }
        }
    }
}
