//! Calibration learns the measurement chain (issue 22, part 5): 12 labelled drops of a lab's
//! rig (perturbed from the reference) at 3 pressures, recorded through a chain whose force
//! sensitivity slipped by 2% and whose front-end low-pass sits 8% above the declared cutoff,
//! seen through the continuous-time chain model of `chain.rs` (written apart from the
//! library's filters). The calibration fits the chain's fields beside the rig's.

use impactometer::calibrate::{self, CalibrationRequest, Determination, LabelledDrop, Parameter};
use impactometer::identify::chain::{Chain, ChannelChain};
use impactometer::identify::TraceInput;
use impactometer::rig::{velocity_from_drop_height, Impact, Rig};
use impactometer::signal::lti::{FilterKind, LowPass};
use impactometer::simulate::{self, Recording, StopRule, ValveSpec};
use impactometer::solver::Tolerances;
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, StandardNormal};

use crate::chain::{butterworth, FINE};

/// The lab's rig: bumper stiffer and less damped, piston heavier, seal rubbing more.
fn lab_rig() -> Rig {
    let mut r = Rig::default();
    r.contact.stiffness_n_m *= 1.35;
    r.contact.damping_n_s_m *= 0.7;
    r.piston_mass_kg *= 1.25;
    r.friction.coefficient_n_s_m *= 1.5;
    r
}

/// The lab's chain as it truly is: force sensitivity 1.02, a 4th-order Butterworth front end
/// at `cutoff_hz` on the force, the acceleration ideal.
struct TrueChain {
    force_gain: f64,
    order: usize,
    cutoff_hz: f64,
}

/// `n` labelled drops of `rig` at `pressures`, masses 12-52 kg, heights 0.06-0.45 m, through
/// `chain`, sampled at 50 kHz from a random phase, 1% noise on both channels, a 1-5 ms
/// pre-trigger and a force offset.
fn drops(
    rig: &Rig,
    chain: &TrueChain,
    n: usize,
    pressures: &[f64],
    seed: u64,
) -> Vec<LabelledDrop> {
    let mut rng = rand_pcg::Pcg64::seed_from_u64(seed);
    let fs = 50_000.0;
    (0..n)
        .map(|k| {
            let p = pressures[k % pressures.len()];
            let m: f64 = rng.random_range(12.0..52.0);
            let h: f64 = rng.random_range(0.06..0.45);
            let mut r = *rig;
            r.initial_gauge_pressure_pa = p;
            let sim = simulate::run_with(
                &r,
                (m, velocity_from_drop_height(h)),
                &ValveSpec::Closed,
                &Recording {
                    duration_s: 0.06,
                    sample_rate_hz: FINE,
                    stop: StopRule::Duration,
                },
                &Tolerances::default(),
            )
            .unwrap();
            let n_pre = (rng.random_range(0.001..0.005) * FINE) as usize;
            let pad = |x: &[f64]| -> Vec<f64> {
                std::iter::repeat_n(0.0, n_pre)
                    .chain(x.iter().copied())
                    .collect()
            };
            let force = butterworth(
                &pad(&sim.trace.contact_force_n),
                chain.order,
                chain.cutoff_hz,
            );
            let accel = pad(&sim.trace.piston_acceleration_m_s2);
            let phase: f64 = rng.random_range(0.0..1.0);
            let count = ((force.len() - 2) as f64 / FINE * fs) as usize;
            let at = |x: &[f64], i: usize| {
                let t = (i as f64 + phase) / fs * FINE;
                let j = t.floor() as usize;
                let a = t - j as f64;
                x[j] * (1.0 - a) + x[j + 1] * a
            };
            let mut f: Vec<f64> = (0..count).map(|i| at(&force, i)).collect();
            let mut a: Vec<f64> = (0..count).map(|i| at(&accel, i)).collect();
            let rms = |x: &[f64]| (x.iter().map(|v| v * v).sum::<f64>() / x.len() as f64).sqrt();
            let (rf, ra) = (rms(&f), rms(&a));
            let offset: f64 = rng.random_range(-20.0..20.0);
            for v in f.iter_mut() {
                let e: f64 = StandardNormal.sample(&mut rng);
                *v = (*v + 0.01 * rf * e) * chain.force_gain + offset;
            }
            for v in a.iter_mut() {
                let e: f64 = StandardNormal.sample(&mut rng);
                *v += 0.01 * ra * e;
            }
            LabelledDrop {
                name: format!("drop {k}"),
                impact: Impact {
                    mass_kg: m,
                    velocity_m_s: None,
                    drop_height_m: Some(h),
                },
                trace: TraceInput {
                    sample_rate_hz: fs,
                    force_n: f,
                    piston_acceleration_m_s2: Some(a),
                    initial_gauge_pressure_pa: Some(p),
                },
            }
        })
        .collect()
}

/// The chain the lab declares: a 4th-order Butterworth front end at 1 kHz on the force (the
/// amplifier's setting), sensitivities as calibrated (1).
fn declared() -> Chain {
    Chain {
        force: ChannelChain {
            front_end: Some(LowPass {
                kind: FilterKind::Butterworth,
                order: 4,
                cutoff_hz: 1000.0,
            }),
            ..ChannelChain::default()
        },
        ..Chain::default()
    }
}

fn calibrated(seed: u64) -> (calibrate::CalibrationReport, Rig) {
    let truth = lab_rig();
    let chain = TrueChain {
        force_gain: 1.02,
        order: 4,
        cutoff_hz: 1080.0,
    };
    let mut req = CalibrationRequest::new(
        Rig::default(),
        drops(&truth, &chain, 12, &[50e3, 200e3, 350e3], seed),
    );
    req.chain = declared();
    req.fit = [
        "contact.stiffness_n_m",
        "contact.damping_n_s_m",
        "piston_mass_kg",
        "friction.coefficient_n_s_m",
        "chain.force.sensitivity",
        "chain.force.front_end.cutoff_hz",
    ]
    .iter()
    .map(|p| Parameter::named(p))
    .collect();
    (calibrate::calibrate(&req).expect("calibrates"), truth)
}

#[test]
fn calibration_recovers_a_sensitivity_slip_and_a_front_end_cutoff_beside_the_rig() {
    for seed in [7u64, 20_261_218] {
        let (rep, truth) = calibrated(seed);
        let value = |path: &str| rep.parameters.iter().find(|p| p.path == path).unwrap();
        let rig_err = |path: &str| {
            calibrate::field(&rep.rig, path).unwrap() / calibrate::field(&truth, path).unwrap()
                - 1.0
        };
        for p in &rep.parameters {
            eprintln!(
                "seed {seed}: {}: {:.5e} (1-sigma {:.3}%) {:?} {}",
                p.path,
                p.value,
                100.0 * p.relative_sigma.unwrap_or(f64::NAN),
                p.verdict,
                p.reason.clone().unwrap_or_default()
            );
        }
        let s = value("chain.force.sensitivity");
        let c = value("chain.force.front_end.cutoff_hz");
        eprintln!(
            "seed {seed}: sensitivity {:.4} (true 1.02, error {:+.3}%), cutoff {:.1} Hz (true 1080, error {:+.2}%); stiffness {:+.2}%, damping {:+.2}%, piston mass {:+.2}%; reduced chi-square {:.3}, {} simulations",
            s.value,
            100.0 * (s.value / 1.02 - 1.0),
            c.value,
            100.0 * (c.value / 1080.0 - 1.0),
            100.0 * rig_err("contact.stiffness_n_m"),
            100.0 * rig_err("contact.damping_n_s_m"),
            100.0 * rig_err("piston_mass_kg"),
            rep.reduced_chi_square,
            rep.simulations
        );
        // The targets: the slip within 0.3%, the cutoff within 5%.
        assert!(
            (s.value / 1.02 - 1.0).abs() < 0.003,
            "sensitivity {}",
            s.value
        );
        assert!((c.value / 1080.0 - 1.0).abs() < 0.05, "cutoff {}", c.value);
        assert_eq!(s.verdict, Determination::Determined);
        assert_eq!(c.verdict, Determination::Determined);
        // The fitted chain is reported, beside the rig.
        assert_eq!(rep.chain.force.sensitivity, s.value);
        assert_eq!(rep.chain.force.front_end.unwrap().cutoff_hz, c.value);
        assert!(rig_err("contact.stiffness_n_m").abs() < 0.03);
        assert!(rig_err("piston_mass_kg").abs() < 0.05);
        assert!(rep.reduced_chi_square < 1.3, "{}", rep.reduced_chi_square);
    }
}

#[test]
fn a_chain_field_needs_its_link_declared() {
    let truth = lab_rig();
    let chain = TrueChain {
        force_gain: 1.0,
        order: 4,
        cutoff_hz: 1000.0,
    };
    let mut req = CalibrationRequest::new(Rig::default(), drops(&truth, &chain, 2, &[50e3], 3));
    req.fit = vec![Parameter::named("chain.force.front_end.cutoff_hz")];
    let e = calibrate::calibrate(&req).unwrap_err().to_string();
    assert!(
        e.contains("fit[0].path") && e.contains("declared in `chain`"),
        "{e}"
    );
    req.fit = vec![Parameter::named("chain.force.gain")];
    let e = calibrate::calibrate(&req).unwrap_err().to_string();
    assert!(e.contains("chain.force.sensitivity"), "{e}");
}
