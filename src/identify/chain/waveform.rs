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
//! sum_t (A(z) [y - F(. - t0; M1, V0) - c - b (t - t_m)])_t^2
//! ```
//!
//! over the samples from 1 ms before the identification's onset to the end of the map's
//! feature window after it (what the features read: the decision time is unchanged), the
//! filter's p samples of history before that included; theta = (M1, V0, t0, c, b): mass,
//! velocity, contact instant, force offset and a slow baseline slope (pink noise's wander
//! that the AR model of order <= 16 leaves). F is the simulator's contact force (valve
//! closed, as the map's drops are) through the declared chain's analog links, sampled at
//! [`OVERSAMPLING`] times the trace's rate and read at the trace's instants by cubics.
//!
//! Gauss-Newton from the features' answer: dF/dM1 and dF/dV0 forward differences of two
//! more simulations, dF/dt0 the model's slope, the step halved when the cost does not fall,
//! at most [`MAX_ITERATIONS`] steps. The covariance is `s2 (J_w^T J_w)^-1` (J_w the whitened
//! Jacobian), widened by the reduced chi-square `|A(z) r|^2 / s2 / (n - 5)` when above 1; that
//! reduced chi-square is the fit verdict's. A trace with a software filter declared is not
//! refined (its model would need the whole trace filtered): the features' answer stands.

use nalgebra::{Matrix2, SMatrix, SVector};
use serde::{Deserialize, Serialize};

use super::declared::{Chain, Channel};
use crate::identify::waveform_fit::{model_force, read};
use crate::identify::TraceInput;
use crate::rig::Rig;
use crate::signal::ar::ArModel;
use crate::signal::lti::Cascade;

/// Gauss-Newton steps at most.
pub const MAX_ITERATIONS: usize = 6;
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
/// Fitted parameters: M1, V0, t0, c, b.
const P: usize = 5;

type Mat = SMatrix<f64, P, P>;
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
    /// The instant the slope term is centred on (s).
    tm: f64,
    analog: Cascade,
    simulations: usize,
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
            .map(|t| x[t] - a.iter().enumerate().map(|(k, c)| c * x[t - 1 - k]).sum::<f64>())
            .collect()
    }

    /// The residual at theta for the model's values `f` (samples [h0, i1)).
    fn residual(&self, f: &[f64], th: &Vect) -> Vec<f64> {
        (self.h0..self.i1)
            .zip(f)
            .map(|(i, f)| self.y[i] - f - th[3] - th[4] * (i as f64 / self.fs - self.tm) * 1e3)
            .collect()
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
        let n = end - self.h0;
        let f: Vec<f64> = (self.h0..end)
            .map(|i| read(model, self.fine, i as f64 / self.fs - th[2] + PRE_S).0)
            .collect();
        let r: Vec<f64> = (self.h0..end).zip(&f).map(|(i, f)| self.y[i] - f).collect();
        let tau: Vec<f64> = (self.h0..end)
            .map(|i| (i as f64 / self.fs - self.tm) * 1e3)
            .collect();
        let (rw, w1, wt) = (
            self.whiten(&r),
            self.whiten(&vec![1.0; n]),
            self.whiten(&tau),
        );
        let dot = |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(x, y)| x * y).sum::<f64>();
        let g = nalgebra::Matrix2::new(dot(&w1, &w1), dot(&w1, &wt), dot(&w1, &wt), dot(&wt, &wt));
        let b = nalgebra::Vector2::new(dot(&w1, &rw), dot(&wt, &rw));
        let Some(x) = g.cholesky().map(|c| c.solve(&b)) else {
            return f64::INFINITY;
        };
        th[3] = x[0];
        th[4] = x[1];
        dot(&rw, &rw) - b.dot(&x)
    }

    /// The contact instant re-fitted to `model` from `th` (the offset and slope with it): the
    /// force rises steeply at contact, so the cost is scanned, `span` each way, coarse on
    /// the first milliseconds then fine on the whole window. No simulation.
    fn align(&self, model: &[f64], th: &mut Vect, span: f64) {
        let mut best = (f64::INFINITY, th[2]);
        let head = (ALIGN_HEAD_S * self.fs) as usize + (self.i0 as f64 - th[2] * self.fs).abs() as usize;
        for (step, len, centre) in [(1e-5, head, th[2]), (1e-6, usize::MAX, f64::NAN)] {
            let c0 = if centre.is_nan() { best.1 } else { centre };
            let k = if centre.is_nan() { 10 } else { (span / step).round() as i64 };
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
    fn normal(&mut self, base: &[f64], th: &Vect) -> Result<(Mat, Vect), String> {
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
                2 => (fa[i] - fb[i]) / (2.0 * ht),
                3 => 1.0,
                _ => ((self.h0 + i) as f64 / self.fs - self.tm) * 1e3,
            }
        };
        let cols: Vec<Vec<f64>> = (0..P)
            .map(|j| self.whiten(&(0..n).map(|i| col(j, i)).collect::<Vec<_>>()))
            .collect();
        let rw = self.whiten(&self.residual(&f, th));
        let mut a = Mat::zeros();
        let mut b = Vect::zeros();
        for t in 0..rw.len() {
            let g = Vect::from_fn(|j, _| cols[j][t]);
            a += g * g.transpose();
            b += g * rw[t];
        }
        Ok((a, b))
    }
}

/// Refines `start` by the whitened waveform fit of `input`'s force (the hum removed) with the
/// model of `rig` (charged to the identification's pressure), the noise model `ar` and the
/// chain's dynamics `chain` (see the module docs). Errors say why it could not be made.
pub fn refine(
    input: &TraceInput,
    rig: &Rig,
    ar: &ArModel,
    chain: &Chain,
    start: &Start,
) -> Result<Refined, String> {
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
        tm: 0.5 * (i0 + i1) as f64 / fs,
        analog: chain
            .analog(Channel::Force, fine)
            .map_err(|e| e.to_string())?,
        simulations: 0,
    };
    let mut th = Vect::from_column_slice(&[
        start.mass_kg,
        start.velocity_m_s,
        start.onset_s,
        start.offset_n,
        0.0,
    ]);
    let clamp = |th: &mut Vect| {
        for (j, (lo, hi)) in start.bounds.iter().enumerate() {
            th[j] = th[j].clamp(*lo, *hi);
        }
    };
    let mut base = pb.model(th[0], th[1])?;
    pb.align(&base, &mut th, ALIGN_SPAN_S);
    let mut cost = pb.cost(&base, &th);
    let mut iterations = 0;
    let mut normal = Mat::zeros();
    while iterations < MAX_ITERATIONS {
        iterations += 1;
        let (a, b) = pb.normal(&base, &th)?;
        normal = a;
        // The step of (M1, V0, c, b), the contact instant held (it is re-scanned after).
        let keep = [0, 1, 3, 4];
        let sub = SMatrix::<f64, 4, 4>::from_fn(|i, j| a[(keep[i], keep[j])]);
        let sb = SVector::<f64, 4>::from_fn(|i, _| b[keep[i]]);
        let Some(d) = sub.cholesky().map(|c| c.solve(&sb)) else {
            return Err("the whitened fit's normal matrix is singular".into());
        };
        let mut step = Vect::zeros();
        for (i, &k) in keep.iter().enumerate() {
            step[k] = d[i];
        }
        let mut scale = 1.0;
        let mut moved = false;
        for _ in 0..6 {
            let mut cand = th + step * scale;
            clamp(&mut cand);
            let model = pb.model(cand[0], cand[1])?;
            pb.align(&model, &mut cand, REALIGN_SPAN_S);
            let c = pb.cost(&model, &cand);
            if c <= cost {
                let small = ((cand[0] - th[0]) / th[0]).abs() < 1e-5
                    && ((cand[1] - th[1]) / th[1]).abs() < 1e-6;
                (th, base, cost) = (cand, model, c);
                moved = !small;
                break;
            }
            scale *= 0.5;
        }
        if !moved {
            break;
        }
    }
    let n = pb.i1 - pb.i0;
    let s2 = ar.innovation_variance.max(1e-300);
    let rchi2 = cost / s2 / (n - P) as f64;
    // The contact instant is fixed by the force's steep rise to a small part of a sample;
    // the information is that of (M1, V0, c, b) with it held.
    let keep = [0, 1, 3, 4];
    let sub = SMatrix::<f64, 4, 4>::from_fn(|i, j| normal[(keep[i], keep[j])]);
    let inv = sub
        .try_inverse()
        .ok_or("the whitened fit's normal matrix is singular")?;
    let cov = inv.fixed_view::<2, 2>(0, 0).into_owned() * s2 * rchi2.max(1.0);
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
    noise: &super::FeatureNoise,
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
    let r = refine(input, &rig, &noise.ar, chain, &start)?;
    let (energy, unc) =
        crate::identify::energy_and_uncertainty(r.mass_kg, r.velocity_m_s, &r.covariance);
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
        let onset = t.force_n.iter().position(|&v| v > t.force_n[0] + 1.0).unwrap() as f64 / fs;
        let start = Start {
            mass_kg: 31.0,
            velocity_m_s: 2.21,
            onset_s: onset,
            offset_n: t.force_n[0],
            window_s: 0.0195,
            bounds: [(5.0, 60.0), (1.0, 4.0)],
        };
        let ar = ArModel::white(1.0);
        let r = refine(&t, &rig, &ar, &Chain::default(), &start).unwrap();
        eprintln!("{r:?}");
        assert!((r.mass_kg / 30.0 - 1.0).abs() < 1e-3, "{r:?}");
    }
}
