//! Sampled channels and pure functions on them: the [`Trace`], measurement realism (noise,
//! resampling, pre-trigger baseline), the scenario analysis of Section 4 ([`analysis`]), the
//! standards' CFC filters ([`cfc`]), mains hum ([`hum`]) and the baseline's noise model
//! ([`ar`]).

pub mod analysis;
pub mod ar;
pub mod cfc;
pub mod hum;
pub mod lti;

use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

use crate::error::InvalidField;
use crate::model::{self, Model, EVENTS, N};
use crate::rig::GRAVITY_M_S2;

/// The channels a simulation reports, sampled at one rate (names as in the rig doc).
/// `time_s` is 0 at first contact; a pre-trigger baseline has negative times.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Trace {
    /// Sampling rate of every channel (Hz).
    pub sample_rate_hz: f64,
    /// Sample times (s).
    pub time_s: Vec<f64>,
    /// F_C, the piezoelectric sensor on the rod (N).
    pub contact_force_n: Vec<f64>,
    /// d2u2/dt2, the accelerometer on the rod (m/s^2, down positive).
    pub piston_acceleration_m_s2: Vec<f64>,
    /// d2u1/dt2, the accelerometer on the carriage (m/s^2).
    pub mass_acceleration_m_s2: Vec<f64>,
    /// du1/dt (m/s).
    pub mass_velocity_m_s: Vec<f64>,
    /// du2/dt (m/s).
    pub piston_velocity_m_s: Vec<f64>,
    /// u1, measured in the piston's frame so that u1 - u2 is the bumper indentation (m).
    pub mass_displacement_m: Vec<f64>,
    /// u2 from the top stop (m).
    pub piston_displacement_m: Vec<f64>,
    /// p1, absolute (Pa).
    pub upper_pressure_pa: Vec<f64>,
    /// p2, absolute (Pa).
    pub lower_pressure_pa: Vec<f64>,
    /// Valve opening in [0, 1].
    pub valve_opening: Vec<f64>,
}

/// Names of the channels, in CSV column order.
pub const CHANNELS: [&str; 11] = [
    "time_s",
    "contact_force_n",
    "piston_acceleration_m_s2",
    "mass_acceleration_m_s2",
    "mass_velocity_m_s",
    "piston_velocity_m_s",
    "mass_displacement_m",
    "piston_displacement_m",
    "upper_pressure_pa",
    "lower_pressure_pa",
    "valve_opening",
];

impl Trace {
    /// An empty trace with room for `n` samples.
    pub fn with_capacity(sample_rate_hz: f64, n: usize) -> Trace {
        let v = || Vec::with_capacity(n);
        Trace {
            sample_rate_hz,
            time_s: v(),
            contact_force_n: v(),
            piston_acceleration_m_s2: v(),
            mass_acceleration_m_s2: v(),
            mass_velocity_m_s: v(),
            piston_velocity_m_s: v(),
            mass_displacement_m: v(),
            piston_displacement_m: v(),
            upper_pressure_pa: v(),
            lower_pressure_pa: v(),
            valve_opening: v(),
        }
    }

    /// Number of samples.
    pub fn len(&self) -> usize {
        self.time_s.len()
    }

    /// True when there are no samples.
    pub fn is_empty(&self) -> bool {
        self.time_s.is_empty()
    }

    /// The channels in [`CHANNELS`] order.
    pub fn columns(&self) -> [&Vec<f64>; 11] {
        [
            &self.time_s,
            &self.contact_force_n,
            &self.piston_acceleration_m_s2,
            &self.mass_acceleration_m_s2,
            &self.mass_velocity_m_s,
            &self.piston_velocity_m_s,
            &self.mass_displacement_m,
            &self.piston_displacement_m,
            &self.upper_pressure_pa,
            &self.lower_pressure_pa,
            &self.valve_opening,
        ]
    }

    fn columns_mut(&mut self) -> [&mut Vec<f64>; 11] {
        [
            &mut self.time_s,
            &mut self.contact_force_n,
            &mut self.piston_acceleration_m_s2,
            &mut self.mass_acceleration_m_s2,
            &mut self.mass_velocity_m_s,
            &mut self.piston_velocity_m_s,
            &mut self.mass_displacement_m,
            &mut self.piston_displacement_m,
            &mut self.upper_pressure_pa,
            &mut self.lower_pressure_pa,
            &mut self.valve_opening,
        ]
    }

    /// Appends the channels of state y at time t, read from the model's own evaluation.
    pub fn push_state(&mut self, m: &Model, t: f64, y: &[f64; N], active: &[bool; EVENTS]) {
        let e = m.evaluate(t, y, active);
        self.time_s.push(t);
        self.contact_force_n.push(e.contact_force_n.max(0.0));
        self.piston_acceleration_m_s2
            .push(e.piston_acceleration_m_s2);
        self.mass_acceleration_m_s2.push(e.mass_acceleration_m_s2);
        self.mass_velocity_m_s.push(y[model::XD] + y[model::V2]);
        self.piston_velocity_m_s.push(y[model::V2]);
        self.mass_displacement_m.push(y[model::X] + y[model::U2]);
        self.piston_displacement_m.push(y[model::U2]);
        self.upper_pressure_pa.push(y[model::P1]);
        self.lower_pressure_pa.push(y[model::P2]);
        self.valve_opening.push(e.valve_opening);
    }

    /// Index of the first sample at t >= 0 (first contact).
    pub fn contact_index(&self) -> usize {
        self.time_s
            .partition_point(|&t| t < -0.5 / self.sample_rate_hz)
    }

    /// CSV with a header row of channel names.
    pub fn to_csv(&self) -> String {
        let mut s = String::with_capacity(self.len() * 160);
        s.push_str(&CHANNELS.join(","));
        s.push('\n');
        let cols = self.columns();
        for i in 0..self.len() {
            for (j, c) in cols.iter().enumerate() {
                if j > 0 {
                    s.push(',');
                }
                s.push_str(&format!("{}", c[i]));
            }
            s.push('\n');
        }
        s
    }
}

/// Gaussian measurement noise, each channel's RMS a given fraction of that channel's own
/// RMS over t >= 0 (the seed's definition, Section 5.3). Seeded, so reproducible.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(default, deny_unknown_fields)]
pub struct Noise {
    /// On `contact_force_n`.
    pub force_rms_fraction: f64,
    /// On both acceleration channels.
    pub acceleration_rms_fraction: f64,
    /// Seed of the generator (PCG64).
    pub seed: u64,
}

impl Default for Noise {
    fn default() -> Self {
        Noise {
            force_rms_fraction: 0.0,
            acceleration_rms_fraction: 0.0,
            seed: 0,
        }
    }
}

impl Noise {
    /// Fractions in [0, 1].
    pub fn validate(&self) -> Result<(), InvalidField> {
        for (f, v) in [
            ("noise.force_rms_fraction", self.force_rms_fraction),
            (
                "noise.acceleration_rms_fraction",
                self.acceleration_rms_fraction,
            ),
        ] {
            if !(v.is_finite() && (0.0..=1.0).contains(&v)) {
                return Err(InvalidField::new(f, format!("got {v}, accepted: [0, 1]")));
            }
        }
        Ok(())
    }
}

/// Mean and sample standard deviation (divided by n - 1) of `x`; at least 2 samples.
pub fn mean_and_sd(x: &[f64]) -> (f64, f64) {
    let k = x.len() as f64;
    let mean = x.iter().sum::<f64>() / k;
    let var = x.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / (k - 1.0);
    (mean, var.sqrt())
}

/// Root mean square of a channel.
pub fn rms(x: &[f64]) -> f64 {
    if x.is_empty() {
        return 0.0;
    }
    (x.iter().map(|v| v * v).sum::<f64>() / x.len() as f64).sqrt()
}

/// Adds Gaussian noise of `fraction` x RMS(x[from..]) to every sample of x.
pub fn add_gaussian_noise(x: &mut [f64], from: usize, fraction: f64, rng: &mut rand_pcg::Pcg64) {
    if fraction <= 0.0 {
        return;
    }
    let sigma = fraction * rms(&x[from.min(x.len())..]);
    for v in x.iter_mut() {
        let z: f64 = StandardNormal.sample(rng);
        *v += sigma * z;
    }
}

/// Adds the noise of `noise` to the measured channels of `trace`.
pub fn add_noise(trace: &mut Trace, noise: &Noise) {
    let mut rng = rand_pcg::Pcg64::seed_from_u64(noise.seed);
    let from = trace.contact_index();
    add_gaussian_noise(
        &mut trace.contact_force_n,
        from,
        noise.force_rms_fraction,
        &mut rng,
    );
    add_gaussian_noise(
        &mut trace.piston_acceleration_m_s2,
        from,
        noise.acceleration_rms_fraction,
        &mut rng,
    );
    add_gaussian_noise(
        &mut trace.mass_acceleration_m_s2,
        from,
        noise.acceleration_rms_fraction,
        &mut rng,
    );
}

/// Prepends `pretrigger_s` of baseline before first contact, as a DAQ's pre-trigger
/// records it: the piston at rest, no contact force, the mass in exact free fall towards
/// the rod (u1 = u2 + V0 t + g t^2 / 2 for t < 0).
pub fn with_pretrigger(trace: &Trace, pretrigger_s: f64) -> Trace {
    let fs = trace.sample_rate_hz;
    let n_pre = (pretrigger_s * fs).round() as usize;
    if trace.is_empty() || n_pre == 0 {
        return trace.clone();
    }
    let mut out = Trace::with_capacity(fs, n_pre + trace.len());
    let v0 = trace.mass_velocity_m_s[0];
    let u2 = trace.piston_displacement_m[0];
    for j in (1..=n_pre).rev() {
        let t = -(j as f64) / fs;
        out.time_s.push(t);
        out.contact_force_n.push(0.0);
        out.piston_acceleration_m_s2.push(0.0);
        out.mass_acceleration_m_s2.push(GRAVITY_M_S2);
        out.mass_velocity_m_s.push(v0 + GRAVITY_M_S2 * t);
        out.piston_velocity_m_s.push(0.0);
        out.mass_displacement_m
            .push(u2 + v0 * t + 0.5 * GRAVITY_M_S2 * t * t);
        out.piston_displacement_m.push(u2);
        out.upper_pressure_pa.push(trace.upper_pressure_pa[0]);
        out.lower_pressure_pa.push(trace.lower_pressure_pa[0]);
        out.valve_opening.push(trace.valve_opening[0]);
    }
    for (dst, src) in out.columns_mut().into_iter().zip(trace.columns()) {
        dst.extend_from_slice(src);
    }
    out
}

/// Every `k`-th sample of every channel of `trace`, from the first (the rate divided by `k`).
pub fn decimate(trace: &Trace, k: usize) -> Trace {
    let k = k.max(1);
    if k == 1 {
        return trace.clone();
    }
    let n = trace.len().div_ceil(k);
    let mut out = Trace::with_capacity(trace.sample_rate_hz / k as f64, n);
    for (dst, src) in out.columns_mut().into_iter().zip(trace.columns()) {
        dst.extend(src.iter().step_by(k));
    }
    out
}

/// Lanczos window size (lobes) of [`resample`].
const LANCZOS_A: f64 = 3.0;

fn sinc(x: f64) -> f64 {
    if x.abs() < 1e-12 {
        1.0
    } else {
        let px = std::f64::consts::PI * x;
        px.sin() / px
    }
}

/// Resamples a channel sampled at `fs_in` (first sample at t = t0) onto the grid
/// t0 + k / fs_out, k = 0..n_out, by Lanczos-3 windowed-sinc interpolation. When
/// downsampling, the kernel is stretched to the output's Nyquist frequency, so it is also
/// the anti-aliasing filter a DAQ would apply.
pub fn resample(x: &[f64], fs_in: f64, fs_out: f64, n_out: usize) -> Vec<f64> {
    let stretch = (fs_in / fs_out).max(1.0);
    let half = (LANCZOS_A * stretch).ceil() as isize;
    let n = x.len() as isize;
    (0..n_out)
        .map(|k| {
            let pos = k as f64 * fs_in / fs_out;
            let c = pos.floor() as isize;
            let (mut acc, mut wsum) = (0.0, 0.0);
            for j in (c - half + 1)..=(c + half) {
                if j < 0 || j >= n {
                    continue;
                }
                let d = (pos - j as f64) / stretch;
                if d.abs() >= LANCZOS_A {
                    continue;
                }
                let w = sinc(d) * sinc(d / LANCZOS_A);
                acc += w * x[j as usize];
                wsum += w;
            }
            if wsum.abs() > 1e-12 {
                acc / wsum
            } else {
                0.0
            }
        })
        .collect()
}

/// The whole trace resampled to `fs_out` (time axis recomputed on the new grid).
pub fn resample_trace(trace: &Trace, fs_out: f64) -> Trace {
    if trace.is_empty() {
        return Trace::with_capacity(fs_out, 0);
    }
    let fs_in = trace.sample_rate_hz;
    let span = (trace.len() - 1) as f64 / fs_in;
    let n_out = (span * fs_out + 1e-9).floor() as usize + 1;
    let t0 = trace.time_s[0];
    let mut out = Trace::with_capacity(fs_out, n_out);
    out.time_s = (0..n_out).map(|k| t0 + k as f64 / fs_out).collect();
    let src = trace.columns();
    for (j, dst) in out.columns_mut().into_iter().enumerate().skip(1) {
        *dst = resample(src[j], fs_in, fs_out, n_out);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn noise_has_the_requested_rms_and_is_seeded() {
        let x: Vec<f64> = (0..20000)
            .map(|i| (i as f64 * 0.01).sin() * 100.0)
            .collect();
        let mut a = x.clone();
        let mut rng = rand_pcg::Pcg64::seed_from_u64(3);
        add_gaussian_noise(&mut a, 0, 0.05, &mut rng);
        let diff: Vec<f64> = a.iter().zip(&x).map(|(p, q)| p - q).collect();
        let ratio = rms(&diff) / rms(&x);
        assert!((ratio - 0.05).abs() < 0.002, "{ratio}");
        let mut b = x.clone();
        add_gaussian_noise(&mut b, 0, 0.05, &mut rand_pcg::Pcg64::seed_from_u64(3));
        assert_eq!(a, b);
    }

    #[test]
    fn resampling_a_slow_sine_is_accurate_both_ways() {
        let f = 200.0;
        let fs = 50_000.0;
        let x: Vec<f64> = (0..5000)
            .map(|i| (2.0 * std::f64::consts::PI * f * i as f64 / fs).sin())
            .collect();
        for fs_out in [20_000.0, 100_000.0, 31_250.0] {
            let n_out = (4999.0 / fs * fs_out) as usize;
            let y = resample(&x, fs, fs_out, n_out);
            let worst = y
                .iter()
                .enumerate()
                .skip(20)
                .take(n_out - 40)
                .map(|(k, v)| {
                    (v - (2.0 * std::f64::consts::PI * f * k as f64 / fs_out).sin()).abs()
                })
                .fold(0.0, f64::max);
            assert!(worst < 2e-3, "fs_out {fs_out}: {worst}");
        }
    }
}
