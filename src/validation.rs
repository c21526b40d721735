//! Held-out simulated impacts, recorded as a DAQ would: the ground truth the accuracy
//! studies, the tests and the uncertainty calibration of a map build (`maps::uncertainty`)
//! measure the identification against.
//!
//! A held-out impact is drawn uniformly in a range (never on grid nodes), simulated for 50 ms
//! (the trace a lab sends for identification), and turned into what a DAQ records: a
//! pre-trigger baseline of random length (1-5 ms), a random force offset, Gaussian noise as a
//! fraction of each channel's RMS, and, optionally, another sampling rate.

use rand::{Rng, SeedableRng};
use serde::Serialize;

use crate::identify::chain::Chain;
use crate::identify::TraceInput;
use crate::rig::{velocity_from_drop_height, Rig};
use crate::signal::{self, Noise};
use crate::simulate::{self, StopRule, ValveSpec};
use crate::solver::Tolerances;

/// One held-out impact.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Impact {
    /// Initial gauge pressure (Pa).
    pub pressure_pa: f64,
    /// Mass (kg).
    pub mass_kg: f64,
    /// Velocity (m/s).
    pub velocity_m_s: f64,
}

/// `n` impacts drawn uniformly (seeded) in mass x drop height x pressure.
pub fn random_impacts(
    n: usize,
    seed: u64,
    mass: (f64, f64),
    drop: (f64, f64),
    pressure: (f64, f64),
) -> Vec<Impact> {
    let mut rng = rand_pcg::Pcg64::seed_from_u64(seed);
    (0..n)
        .map(|_| Impact {
            mass_kg: rng.random_range(mass.0..=mass.1),
            velocity_m_s: velocity_from_drop_height(rng.random_range(drop.0..=drop.1)),
            pressure_pa: rng.random_range(pressure.0..=pressure.1),
        })
        .collect()
}

/// Impacts inside the default map's range (mass 10-55 kg, drop 0.05-0.5 m, 0-400 kPa), kept
/// a hair inside the edges.
pub fn default_impacts(n: usize, seed: u64) -> Vec<Impact> {
    random_impacts(n, seed, (10.5, 54.5), (0.055, 0.495), (0.0, 400_000.0))
}

/// How the measurement is made.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Measurement {
    /// DAQ sampling rate (Hz).
    pub sample_rate_hz: f64,
    /// Force noise as a fraction of its RMS.
    pub force_noise: f64,
    /// Acceleration noise as a fraction of its RMS.
    pub acceleration_noise: f64,
    /// Seed of the noise, pre-trigger length and offset.
    pub seed: u64,
    /// Length of the recorded trace after contact (s); the noise RMS is relative to the RMS
    /// of what is recorded.
    pub duration_s: f64,
}

impl Default for Measurement {
    fn default() -> Self {
        Measurement {
            sample_rate_hz: 50_000.0,
            force_noise: 0.01,
            acceleration_noise: 0.01,
            seed: 1,
            duration_s: 0.05,
        }
    }
}

/// Simulates `imp` on `rig` and records it as a DAQ would.
pub fn measure(
    rig: &Rig,
    imp: &Impact,
    meas: &Measurement,
    k: usize,
) -> Result<TraceInput, crate::SimError> {
    measure_through(rig, imp, meas, k, &Chain::default())
}

/// [`measure`] through the dynamics of `chain` (its analog links at the simulator's high
/// rate before the DAQ's sampling, its software filter after the noise; the gains are not
/// applied: the trace is what a lab gives after dividing by its sensitivities).
pub fn measure_through(
    rig: &Rig,
    imp: &Impact,
    meas: &Measurement,
    k: usize,
    chain: &Chain,
) -> Result<TraceInput, crate::SimError> {
    let mut r = *rig;
    r.initial_gauge_pressure_pa = imp.pressure_pa;
    let base_rate = 50_000.0f64.max(meas.sample_rate_hz);
    let over = chain.oversampling(base_rate);
    let sim_rate = base_rate * over as f64;
    let sim = simulate::run_with(
        &r,
        (imp.mass_kg, imp.velocity_m_s),
        &ValveSpec::Closed,
        &simulate::Recording {
            duration_s: meas.duration_s,
            sample_rate_hz: sim_rate,
            stop: StopRule::Duration,
        },
        &Tolerances::default(),
    )?;
    let mut rng =
        rand_pcg::Pcg64::seed_from_u64(meas.seed.wrapping_mul(1_000_003).wrapping_add(k as u64));
    let pre = rng.random_range(0.001..0.005);
    let offset = rng.random_range(-20.0..20.0);
    // Contact falls anywhere between two samples: shift the sampling grid by a random phase.
    let mut trace = signal::with_pretrigger(&sim.trace, pre);
    if over > 1 {
        chain.apply_analog(&mut trace)?;
        trace = signal::decimate(&trace, over);
        trace.sample_rate_hz = base_rate;
    }
    if (meas.sample_rate_hz - base_rate).abs() > 1e-9 {
        trace = signal::resample_trace(&trace, meas.sample_rate_hz);
    }
    signal::add_noise(
        &mut trace,
        &Noise {
            force_rms_fraction: meas.force_noise,
            acceleration_rms_fraction: meas.acceleration_noise,
            seed: rng.random(),
        },
    );
    let mut force: Vec<f64> = trace.contact_force_n.iter().map(|f| f + offset).collect();
    let mut accel = trace.piston_acceleration_m_s2;
    chain.software(&mut force, meas.sample_rate_hz, "chain.software_filter")?;
    chain.software(&mut accel, meas.sample_rate_hz, "chain.software_filter")?;
    Ok(TraceInput {
        sample_rate_hz: meas.sample_rate_hz,
        force_n: force,
        piston_acceleration_m_s2: Some(accel),
        initial_gauge_pressure_pa: Some(imp.pressure_pa),
    })
}

/// `n` labelled drops on `rig` for a calibration, as a lab makes them: the initial pressures
/// cycled through `pressures`, masses and drop heights drawn uniformly (seeded) in the
/// ranges (scattered, not a grid), each recorded for `meas.duration_s` after contact at
/// `meas.sample_rate_hz` with a 1-5 ms pre-trigger, a force offset, the noise of `meas`,
/// and the sampling grid at a random phase to the contact instant (simulated at five times
/// the rate and sampled from a random one of the five).
pub fn labelled_drops(
    rig: &Rig,
    n: usize,
    pressures: &[f64],
    mass: (f64, f64),
    drop: (f64, f64),
    meas: &Measurement,
) -> Result<Vec<crate::calibrate::LabelledDrop>, crate::SimError> {
    let mut rng = rand_pcg::Pcg64::seed_from_u64(meas.seed);
    (0..n)
        .map(|k| {
            let p = pressures[k % pressures.len().max(1)];
            let m = rng.random_range(mass.0..=mass.1);
            let h = rng.random_range(drop.0..=drop.1);
            let mut r = *rig;
            r.initial_gauge_pressure_pa = p;
            let fine = 5.0 * meas.sample_rate_hz;
            let sim = simulate::run_with(
                &r,
                (m, velocity_from_drop_height(h)),
                &ValveSpec::Closed,
                &simulate::Recording {
                    duration_s: meas.duration_s,
                    sample_rate_hz: fine,
                    stop: StopRule::Duration,
                },
                &Tolerances::default(),
            )?;
            let mut t = signal::with_pretrigger(&sim.trace, rng.random_range(0.001..0.005));
            signal::add_noise(
                &mut t,
                &Noise {
                    force_rms_fraction: meas.force_noise,
                    acceleration_rms_fraction: meas.acceleration_noise,
                    seed: rng.random(),
                },
            );
            let phase = rng.random_range(0..5usize);
            let offset = rng.random_range(-20.0..20.0);
            let pick =
                |x: &[f64]| -> Vec<f64> { x.iter().skip(phase).step_by(5).copied().collect() };
            Ok(crate::calibrate::LabelledDrop {
                name: format!("drop {k}: {m:.1} kg from {h:.3} m at {:.0} kPa", p / 1e3),
                impact: crate::rig::Impact::with_drop_height(m, h),
                trace: TraceInput {
                    sample_rate_hz: meas.sample_rate_hz,
                    force_n: pick(&t.contact_force_n)
                        .iter()
                        .map(|f| f + offset)
                        .collect(),
                    piston_acceleration_m_s2: None,
                    initial_gauge_pressure_pa: Some(p),
                },
            })
        })
        .collect()
}
