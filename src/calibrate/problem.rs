//! The objective of the module's "Problem": each labelled drop prepared for comparison
//! ([`Prepared`]), simulated at a rig ([`SimTrace`]), and the residuals and their Jacobian
//! over the rig parameters and the per-drop nuisance parameters ([`Problem`]).

use nalgebra::DMatrix;
use rayon::prelude::*;

use super::{model_field_mut, LabelledDrop, Model, FD_STEP, MAX_WINDOW_SAMPLES, TOLERANCES};
use crate::error::{InvalidField, SimError};
use crate::identify::chain::Channel;
use crate::identify::features::{self, FeatureConfig};
use crate::simulate::{self, StopRule, ValveSpec};

/// A drop ready for the objective: its measured window and alignment.
pub(super) struct Prepared {
    pub(super) name: String,
    pub(super) mass_kg: f64,
    pub(super) velocity_m_s: f64,
    pub(super) pressure_pa: f64,
    pub(super) fs: f64,
    /// Times (s after the measured t_ref) of the compared samples.
    pub(super) tau: Vec<f64>,
    /// Offset-free measured force at those samples.
    pub(super) force: Vec<f64>,
    pub(super) sigma_f: f64,
    /// Offset-free measured acceleration, when present.
    pub(super) accel: Option<Vec<f64>>,
    pub(super) sigma_a: f64,
    /// Simulated duration needed (s after contact).
    pub(super) duration_s: f64,
}

pub(super) fn prepare(
    d: &LabelledDrop,
    i: usize,
    window_s: f64,
    cfg: &FeatureConfig,
) -> Result<Prepared, InvalidField> {
    let at = |f: &str| format!("drops[{i}].{f}");
    let (m, v) = d
        .impact
        .resolve()
        .map_err(|e| InvalidField::new(at(&e.field), e.message))?;
    d.trace
        .validate()
        .map_err(|e| InvalidField::new(at(&format!("trace.{}", e.field)), e.message))?;
    let p = d.trace.initial_gauge_pressure_pa.ok_or_else(|| {
        InvalidField::new(
            at("trace.initial_gauge_pressure_pa"),
            "required: a labelled drop needs its initial gauge pressure (Pa)",
        )
    })?;
    let fs = d.trace.sample_rate_hz;
    let f = &d.trace.force_n;
    let feat = features::extract(f, fs, cfg)
        .map_err(|e| InvalidField::new(at("trace.force_n"), e.to_string()))?;
    // Window: up to 5 ms of the recorded baseline (after any padding) before the onset, which
    // pins the force offset, to window_s after it, within the trace.
    let data_start = features::trigger(f).0;
    let k0 = (((feat.onset_s - 5e-3) * fs).floor().max(0.0) as usize).max(data_start);
    let k1 = (((feat.onset_s + window_s) * fs).ceil() as usize).min(f.len() - 1);
    if k1 <= k0 + 16 {
        return Err(InvalidField::new(
            at("trace.force_n"),
            "the trace ends right after the impact's onset",
        ));
    }
    if k1 - k0 > MAX_WINDOW_SAMPLES {
        return Err(InvalidField::new(
            at("trace.sample_rate_hz"),
            format!(
                "window_s * sample_rate_hz gives {} samples, accepted: at most {MAX_WINDOW_SAMPLES}",
                k1 - k0
            ),
        ));
    }
    let tau: Vec<f64> = (k0..=k1)
        .map(|k| k as f64 / fs - feat.reference_s)
        .collect();
    let force: Vec<f64> = f[k0..=k1].iter().map(|x| x - feat.offset_n).collect();
    let peak = force.iter().copied().fold(0.0, f64::max);
    // A clean (simulated) trace has no noise: a floor keeps the weights finite.
    let sigma_f = feat.noise_rms_n.max(1e-4 * peak).max(1e-9);
    let (accel, sigma_a) = match &d.trace.piston_acceleration_m_s2 {
        Some(a) => {
            let base = feat.baseline_samples.min(k0);
            let (off, sd) = if base >= 32 {
                let off = a[..base].iter().sum::<f64>() / base as f64;
                let var = a[..base].iter().map(|x| (x - off) * (x - off)).sum::<f64>()
                    / (base - 1) as f64;
                (off, var.sqrt())
            } else {
                (0.0, features::noise_rms(&a[k0..=k1]))
            };
            let w: Vec<f64> = a[k0..=k1].iter().map(|x| x - off).collect();
            let amax = w.iter().fold(0.0f64, |m, x| m.max(x.abs()));
            (Some(w), sd.max(1e-4 * amax).max(1e-9))
        }
        None => (None, 1.0),
    };
    let duration_s =
        (tau.last().copied().unwrap_or(0.0) + feat.reference_s - feat.onset_s).max(0.0) + 0.01;
    Ok(Prepared {
        name: if d.name.is_empty() {
            format!("drop {i}")
        } else {
            d.name.clone()
        },
        mass_kg: m,
        velocity_m_s: v,
        pressure_pa: p,
        fs,
        tau,
        force,
        sigma_f,
        accel,
        sigma_a,
        duration_s: duration_s.min(simulate::MAX_DURATION_S),
    })
}

/// One drop simulated at a rig: the channels at twice the DAQ's rate, with a 1 ms baseline
/// of zeros before contact (as a DAQ records it; a Kelvin-Voigt bumper's force jumps to c V0
/// at contact).
pub(super) struct SimTrace {
    pub(super) fs: f64,
    pub(super) pre_s: f64,
    pub(super) force: Vec<f64>,
    pub(super) accel: Vec<f64>,
    /// Where contact is made (s after the first contact; 0 first): a Kelvin-Voigt force
    /// jumps there.
    pub(super) contacts: Vec<f64>,
}

impl SimTrace {
    /// Linear interpolation of `x` at `t` seconds after contact.
    pub(super) fn at(&self, x: &[f64], t: f64) -> f64 {
        // Nothing moves before contact; the force may jump at contact (c V0 of a Kelvin-Voigt
        // bumper), so no sample straddles it.
        if t < 0.0 {
            return 0.0;
        }
        let u = (t + self.pre_s) * self.fs;
        if u <= 0.0 {
            return x[0];
        }
        let i = u.floor() as usize;
        if i + 1 >= x.len() {
            return *x.last().unwrap_or(&0.0);
        }
        let w = u - i as f64;
        // Cubic (Catmull-Rom) between samples i and i + 1, linear where a neighbour is missing
        // or lies across the contact instant.
        let first = (self.pre_s * self.fs).round() as usize;
        if i < first + 1 || i + 2 >= x.len() {
            return x[i] * (1.0 - w) + x[i + 1] * w;
        }
        let (p0, p1, p2, p3) = (x[i - 1], x[i], x[i + 1], x[i + 2]);
        p1 + 0.5
            * w
            * (p2 - p0
                + w * (2.0 * p0 - 5.0 * p1 + 4.0 * p2 - p3 + w * (3.0 * (p1 - p2) + p3 - p0)))
    }

    /// The slope of `x` at `t` (central difference over one sample either side).
    pub(super) fn slope(&self, x: &[f64], t: f64) -> f64 {
        let h = 1.0 / self.fs;
        if t < 0.0 {
            return 0.0;
        }
        if t < h {
            return (self.at(x, t + h) - self.at(x, t)) / h;
        }
        (self.at(x, t + h) - self.at(x, t - h)) / (2.0 * h)
    }

    /// t_ref (s after contact) as the feature extractor reads it on the simulated force.
    pub(super) fn reference_s(&self, cfg: &FeatureConfig) -> Result<f64, SimError> {
        let feat =
            features::extract(&self.force, self.fs, cfg).map_err(|e| SimError::Integration {
                t_s: 0.0,
                reason: format!("the simulated trace has no features: {e}"),
            })?;
        Ok(feat.reference_s - self.pre_s)
    }
}

pub(super) fn simulate_drop(model: &Model, d: &Prepared) -> Result<SimTrace, SimError> {
    let mut r = model.rig;
    r.initial_gauge_pressure_pa = d.pressure_pa;
    r.validate()?;
    // Twice the DAQ's rate, interpolated by cubics at the shifted times: far below the noise;
    // faster when the chain has analog links, so that their digital cascades follow them.
    let fs = d.fs * (model.chain.oversampling(d.fs).max(2) as f64);
    let sim = simulate::run_with(
        &r,
        (d.mass_kg, d.velocity_m_s),
        &ValveSpec::Closed,
        &simulate::Recording {
            duration_s: d.duration_s,
            sample_rate_hz: fs,
            stop: StopRule::Duration,
        },
        &TOLERANCES,
    )?;
    let pre = (1e-3 * fs).round() as usize;
    let padded = |x: &[f64]| -> Vec<f64> {
        let mut v = vec![0.0; pre];
        v.extend_from_slice(x);
        v
    };
    let f = &sim.trace.contact_force_n;
    let contacts = std::iter::once(0.0)
        .chain(
            (1..f.len())
                .filter(|&i| f[i - 1] <= 0.0 && f[i] > 0.0)
                .map(|i| (i as f64 - 0.5) / fs),
        )
        .collect();
    // The drop as the chain delivered it: through the analog links from rest before contact
    // (where both channels are zero), times each channel's sensitivity.
    let through = |x: &[f64], channel: Channel| -> Result<Vec<f64>, SimError> {
        let mut v = padded(x);
        let c = &model.chain;
        c.analog(channel, fs)
            .map_err(|e| SimError::Integration {
                t_s: 0.0,
                reason: format!("{}: {}", e.field, e.message),
            })?
            .apply(&mut v);
        let gain = match channel {
            Channel::Force => c.force.sensitivity,
            Channel::Acceleration => c.acceleration.sensitivity,
        };
        if gain != 1.0 {
            v.iter_mut().for_each(|y| *y *= gain);
        }
        Ok(v)
    };
    Ok(SimTrace {
        fs,
        pre_s: pre as f64 / fs,
        force: through(f, Channel::Force)?,
        accel: through(&sim.trace.piston_acceleration_m_s2, Channel::Acceleration)?,
        contacts,
    })
}

/// The problem. Unknowns: theta = ln(p / p_start) for the rig parameters, then two nuisance
/// parameters per drop: its alignment c_d, the simulated time after contact that corresponds
/// to the measured t_ref (started where the extractor puts t_ref on the simulated trace, so
/// that the objective is smooth in the rig parameters), and a correction o_d to the force
/// offset the baseline gave (its error is common to every sample of the drop, not noise).
pub(super) struct Problem<'a> {
    pub(super) model: Model,
    pub(super) paths: Vec<String>,
    pub(super) start: Vec<f64>,
    pub(super) lo: Vec<f64>,
    pub(super) hi: Vec<f64>,
    pub(super) drops: &'a [Prepared],
    pub(super) cfg: FeatureConfig,
    pub(super) n: usize,
    /// The residuals use the samples up to this time after the measured t_ref (the window
    /// grows over the stages of the fit).
    pub(super) until_s: f64,
    /// Per drop, the measured times (after t_ref) of the simulated contact instants (first
    /// contact and every contact made again after a rebound) when the current iteration
    /// began: the samples within 1.5 DAQ samples of one carry no residual. A Kelvin-Voigt
    /// force jumps there, and a sample crossing the jump as the parameters move would make
    /// the objective discontinuous.
    pub(super) contact_at: Vec<Vec<f64>>,
    pub(super) sims: std::sync::atomic::AtomicUsize,
}

impl Problem<'_> {
    /// Compared samples of drop d in the current stage.
    pub(super) fn used(&self, d: &Prepared) -> usize {
        d.tau.partition_point(|&t| t <= self.until_s)
    }

    /// Whether sample time t of drop k sits at the contact jump (see `contact_at`).
    pub(super) fn masked(&self, k: usize, t: f64) -> bool {
        let d = &self.drops[k];
        self.contact_at
            .get(k)
            .is_some_and(|v| v.iter().any(|&c| (t - c).abs() <= 1.5 / d.fs))
    }

    /// Fixes the mask from the simulations and alignments at x.
    pub(super) fn set_mask(&mut self, x: &[f64], sims: &[SimTrace]) {
        let p = self.p();
        self.contact_at = sims
            .iter()
            .enumerate()
            .map(|(k, s)| s.contacts.iter().map(|t| t - x[p + k]).collect())
            .collect();
    }

    pub(super) fn p(&self) -> usize {
        self.paths.len()
    }

    pub(super) fn model_at(&self, theta: &[f64]) -> Model {
        let mut m = self.model;
        for (j, path) in self.paths.iter().enumerate() {
            if let Some(v) = model_field_mut(&mut m, path) {
                *v = self.start[j] * theta[j].exp();
            }
        }
        m
    }

    pub(super) fn clamp(&self, x: &mut [f64]) {
        let p = self.p();
        for (j, v) in x.iter_mut().enumerate().take(p) {
            *v = v.clamp(self.lo[j], self.hi[j]);
        }
        let nd = self.drops.len();
        for (k, d) in self.drops.iter().enumerate() {
            x[p + k] = x[p + k].clamp(0.0, d.duration_s);
            x[p + nd + k] = x[p + nd + k].clamp(-100.0 * d.sigma_f, 100.0 * d.sigma_f);
        }
    }

    pub(super) fn simulate_all(&self, model: &Model) -> Result<Vec<SimTrace>, SimError> {
        self.sims
            .fetch_add(self.drops.len(), std::sync::atomic::Ordering::Relaxed);
        // Each worker joins the caller's cancellation scope (it is per thread).
        let token = crate::cancel::current();
        self.drops
            .par_iter()
            .map(|d| crate::cancel::scope(token.as_ref(), || simulate_drop(model, d)))
            .collect()
    }

    /// Where each drop's t_ref falls on its simulation at theta: the starting alignments.
    pub(super) fn alignments(&self, theta: &[f64]) -> Result<Vec<f64>, SimError> {
        self.simulate_all(&self.model_at(theta))?
            .iter()
            .map(|s| s.reference_s(&self.cfg))
            .collect()
    }

    /// Weighted residuals of every drop, given the simulations and the alignments.
    pub(super) fn residuals_of(&self, sims: &[SimTrace], nuisance: &[f64]) -> Vec<f64> {
        let nd = self.drops.len();
        let (c, o) = nuisance.split_at(nd);
        let mut out = Vec::with_capacity(self.n);
        for (k, (((d, s), &ck), &ok)) in self.drops.iter().zip(sims).zip(c).zip(o).enumerate() {
            let u = self.used(d);
            out.extend(d.tau[..u].iter().zip(&d.force).map(|(&t, m)| {
                if self.masked(k, t) {
                    0.0
                } else {
                    (m - ok - s.at(&s.force, t + ck)) / d.sigma_f
                }
            }));
            if let Some(a) = &d.accel {
                out.extend(d.tau[..u].iter().zip(a).map(|(&t, m)| {
                    if self.masked(k, t) {
                        0.0
                    } else {
                        (m - s.at(&s.accel, t + ck)) / d.sigma_a
                    }
                }));
            }
        }
        out
    }

    /// All weighted residuals at x = (theta, c).
    pub(super) fn residuals(&self, x: &[f64]) -> Result<(Vec<f64>, Vec<SimTrace>), SimError> {
        let p = self.p();
        let sims = self.simulate_all(&self.model_at(&x[..p]))?;
        Ok((self.residuals_of(&sims, &x[p..]), sims))
    }

    /// The Jacobian at x: forward differences for the rig parameters (every column's
    /// simulations in parallel), the alignments' columns from the simulated slopes.
    pub(super) fn jacobian(
        &self,
        x: &[f64],
        r0: &[f64],
        sims0: &[SimTrace],
    ) -> Result<DMatrix<f64>, SimError> {
        let p = self.p();
        let nd = self.drops.len();
        let token = crate::cancel::current();
        let cols: Result<Vec<(usize, Vec<f64>, f64)>, SimError> = (0..p)
            .into_par_iter()
            .map(|j| {
                crate::cancel::scope(token.as_ref(), || {
                    let mut t = x.to_vec();
                    // Step inward at the upper bound so the probe stays inside.
                    let step = if t[j] + FD_STEP > self.hi[j] {
                        -FD_STEP
                    } else {
                        FD_STEP
                    };
                    t[j] += step;
                    let (r, _) = self.residuals(&t)?;
                    Ok((j, r, step))
                })
            })
            .collect();
        let mut jm = DMatrix::zeros(r0.len(), p + 2 * nd);
        for (j, r, step) in cols? {
            for i in 0..r0.len() {
                jm[(i, j)] = (r[i] - r0[i]) / step;
            }
        }
        let mut row = 0;
        for (k, (d, s)) in self.drops.iter().zip(sims0).enumerate() {
            let ck = x[p + k];
            let u = self.used(d);
            for &t in &d.tau[..u] {
                if !self.masked(k, t) {
                    jm[(row, p + k)] = -s.slope(&s.force, t + ck) / d.sigma_f;
                    jm[(row, p + nd + k)] = -1.0 / d.sigma_f;
                }
                row += 1;
            }
            if d.accel.is_some() {
                for &t in &d.tau[..u] {
                    if !self.masked(k, t) {
                        jm[(row, p + k)] = -s.slope(&s.accel, t + ck) / d.sigma_a;
                    }
                    row += 1;
                }
            }
        }
        Ok(jm)
    }
}
