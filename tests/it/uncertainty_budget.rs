//! The uncertainty budget (issue 22, part 6), through the door: a calibrated map carries its
//! calibration's covariance and the features' derivatives per fitted parameter, and each
//! answer from it lists the noise, the map and the rig's terms. Drops are simulated from rigs
//! drawn here from that covariance (the test's own Cholesky factor and normal draws), with
//! noise and an offset, and identified with the calibrated map.

use crate::chain::{DROP, MASS, PRESSURE};
use impactometer::identify::chain::{Budget, CalibratedField, CalibrationCovariance};
use impactometer::identify::TraceInput;
use impactometer::maps::{self, MapFile, SimulationSpec};
use impactometer::rig::{velocity_from_drop_height, Rig};
use impactometer::service::{IdentifyOptions, Limits, Service};
use impactometer::simulate::{self, Recording, StopRule, ValveSpec};
use impactometer::solver::Tolerances;
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, StandardNormal};

const FS: f64 = 50_000.0;

/// The chain tests' reduced map (150 kPa, 20-40 kg, 0.1-0.3 m, 6 x 6), ideal chain.
fn spec() -> SimulationSpec {
    crate::chain::spec(None)
}

/// The calibration the lab's rig came out of: the bumper's stiffness to 3%, the piston's
/// mass to 3%, correlated 0.5.
fn calibration(rig: &Rig) -> CalibrationCovariance {
    CalibrationCovariance {
        parameters: vec![
            CalibratedField {
                path: "contact.stiffness_n_m".into(),
                value: rig.contact.stiffness_n_m,
                sigma: 0.03 * rig.contact.stiffness_n_m,
            },
            CalibratedField {
                path: "piston_mass_kg".into(),
                value: rig.piston_mass_kg,
                sigma: 0.03 * rig.piston_mass_kg,
            },
        ],
        correlation: vec![vec![1.0, 0.5], vec![0.5, 1.0]],
        drops: 12,
    }
}

fn calibrated_map() -> MapFile {
    let rig = Rig::default();
    let t0 = std::time::Instant::now();
    let m = maps::build_calibrated(
        "calibrated",
        "reduced map of a calibrated rig",
        &rig,
        &Default::default(),
        &spec(),
        &calibration(&rig),
        || {},
    )
    .unwrap();
    eprintln!(
        "calibrated map: built in {:.1} s",
        t0.elapsed().as_secs_f64()
    );
    m
}

/// A drop of (mass, velocity) on `rig` at 50 kHz, a random pre-trigger, a force offset and
/// 1% noise (of each channel's RMS).
fn drop_on(rig: &Rig, imp: (f64, f64), rng: &mut rand_pcg::Pcg64) -> TraceInput {
    let rig = Rig {
        initial_gauge_pressure_pa: PRESSURE,
        ..*rig
    };
    let sim = simulate::run_with(
        &rig,
        imp,
        &ValveSpec::Closed,
        &Recording {
            duration_s: 0.05,
            sample_rate_hz: FS,
            stop: StopRule::Duration,
        },
        &Tolerances::default(),
    )
    .unwrap();
    let n_pre = rng.random_range(50..200);
    let noisy = |x: &[f64], offset: f64, rng: &mut rand_pcg::Pcg64| -> Vec<f64> {
        let rms = (x.iter().map(|v| v * v).sum::<f64>() / x.len() as f64).sqrt();
        std::iter::repeat_n(0.0, n_pre)
            .chain(x.iter().copied())
            .map(|v| {
                let e: f64 = StandardNormal.sample(rng);
                v + offset + 0.01 * rms * e
            })
            .collect()
    };
    let offset = rng.random_range(-20.0..20.0);
    TraceInput {
        sample_rate_hz: FS,
        force_n: noisy(&sim.trace.contact_force_n, offset, rng),
        piston_acceleration_m_s2: Some(noisy(&sim.trace.piston_acceleration_m_s2, 0.0, rng)),
        initial_gauge_pressure_pa: Some(PRESSURE),
    }
}

/// The rig drawn from the calibration's covariance: theta = ln p + L z, L the Cholesky
/// factor of the relative covariance (2 x 2, by hand).
fn drawn_rig(cal: &CalibrationCovariance, rng: &mut rand_pcg::Pcg64) -> Rig {
    let r: Vec<f64> = cal.parameters.iter().map(|p| p.sigma / p.value).collect();
    let rho = cal.correlation[0][1];
    let (z0, z1): (f64, f64) = (StandardNormal.sample(rng), StandardNormal.sample(rng));
    let t0 = r[0] * z0;
    let t1 = r[1] * (rho * z0 + (1.0 - rho * rho).sqrt() * z1);
    let mut rig = Rig::default();
    rig.contact.stiffness_n_m = cal.parameters[0].value * t0.exp();
    rig.piston_mass_kg = cal.parameters[1].value * t1.exp();
    rig
}

fn term<'a>(b: &'a Budget, source: &str) -> Option<&'a impactometer::identify::chain::BudgetTerm> {
    b.terms.iter().find(|t| t.source == source)
}

#[test]
fn a_calibrated_maps_answers_cover_drops_of_rigs_drawn_from_its_covariance() {
    let map = calibrated_map();
    // The provenance and the derivatives survive the file format.
    let again = MapFile::from_bytes(&map.to_bytes().unwrap(), "again").unwrap();
    assert_eq!(again, map);
    assert_eq!(map.calibration(), Some(&calibration(&Rig::default())));
    let paths: Vec<&str> = map
        .parameter_derivatives
        .iter()
        .map(|d| d.path.as_str())
        .collect();
    assert_eq!(paths, ["contact.stiffness_n_m", "piston_mass_kg"]);
    // A calibrated map whose derivatives do not match its calibration is refused by name.
    for (edit, says) in [
        (
            Box::new(|d: &mut serde_json::Value| {
                d["parameter_derivatives"].as_array_mut().unwrap().pop();
            }) as Box<dyn Fn(&mut serde_json::Value)>,
            "parameter_derivatives",
        ),
        (
            Box::new(|d: &mut serde_json::Value| {
                d["generation"]["calibration"]["correlation"][0][1] = 1.5.into();
            }),
            "calibration.correlation[0][1]",
        ),
        (
            Box::new(|d: &mut serde_json::Value| {
                d["parameter_derivatives"][0]["values"]
                    .as_array_mut()
                    .unwrap()
                    .pop();
            }),
            "parameter_derivatives[contact.stiffness_n_m].values",
        ),
    ] {
        let mut doc: serde_json::Value = serde_json::from_slice(&map.to_bytes().unwrap()).unwrap();
        edit(&mut doc);
        // The documented canonical form: checksum "", keys sorted, compact.
        doc["checksum"] = "".into();
        use sha2::Digest;
        let sum: String = sha2::Sha256::digest(serde_json::to_vec(&doc).unwrap())
            .iter()
            .map(|b| format!("{b:02x}"))
            .collect();
        doc["checksum"] = format!("sha256:{sum}").into();
        let e = MapFile::from_bytes(&serde_json::to_vec(&doc).unwrap(), "edited").unwrap_err();
        assert!(e.problem.contains(says), "{e}");
    }
    let cal = calibration(&Rig::default());
    // The same map without its calibration: today's answer (the residual's widening only).
    let mut plain_map = map.clone();
    if let impactometer::maps::Generation::Simulation { calibration, .. } =
        &mut plain_map.generation
    {
        *calibration = None;
    }
    plain_map.parameter_derivatives.clear();
    let plain = Service::new(vec![plain_map], None, Limits::local());
    let service = Service::new(vec![map], None, Limits::local());
    // BUDGET_SEED for another set by hand; the asserted set is 20,261,218.
    let seed = std::env::var("BUDGET_SEED")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(20_261_218);
    let mut rng = rand_pcg::Pcg64::seed_from_u64(seed);
    let n = 120;
    let (mut with, mut without, mut today) = ([0usize; 2], [0usize; 2], [0usize; 2]);
    let mut rig_share = Vec::new();
    for _ in 0..n {
        let rig = drawn_rig(&cal, &mut rng);
        let m = rng.random_range(MASS.0 + 1.0..MASS.1 - 1.0);
        let h = rng.random_range(DROP.0 + 0.01..DROP.1 - 0.01);
        let v = velocity_from_drop_height(h);
        let t = drop_on(&rig, (m, v), &mut rng);
        let id = service
            .identify(&t, &IdentifyOptions::default())
            .unwrap()
            .identification;
        let old = plain
            .identify(&t, &IdentifyOptions::default())
            .unwrap()
            .identification;
        assert_eq!(
            (old.mass_kg, old.velocity_m_s),
            (id.mass_kg, id.velocity_m_s)
        );
        let b = id.budget.as_ref().expect("a budget");
        let names: Vec<&str> = b.terms.iter().map(|t| t.source.as_str()).collect();
        assert_eq!(names, ["noise", "map", "rig"], "{b:?}");
        // The terms sum in quadrature to the stated sigma.
        let q = |f: fn(&impactometer::identify::chain::BudgetTerm) -> f64| {
            b.terms.iter().map(|t| f(t).powi(2)).sum::<f64>().sqrt()
        };
        assert!((q(|t| t.mass_kg) / id.uncertainty.mass_kg - 1.0).abs() < 1e-9);
        assert!((q(|t| t.velocity_m_s) / id.uncertainty.velocity_m_s - 1.0).abs() < 1e-9);
        let r = term(b, "rig").unwrap();
        rig_share.push(r.mass_kg / id.uncertainty.mass_kg);
        let err = [(id.mass_kg - m).abs(), (id.velocity_m_s - v).abs()];
        let total = [id.uncertainty.mass_kg, id.uncertainty.velocity_m_s];
        let rig = [r.mass_kg, r.velocity_m_s];
        for k in 0..2 {
            with[k] += usize::from(err[k] <= 2.0 * total[k]);
            let rest = (total[k].powi(2) - rig[k].powi(2)).max(0.0).sqrt();
            without[k] += usize::from(err[k] <= 2.0 * rest);
            let old = [old.uncertainty.mass_kg, old.uncertainty.velocity_m_s];
            today[k] += usize::from(err[k] <= 2.0 * old[k]);
        }
    }
    let f = |c: usize| c as f64 / n as f64;
    rig_share.sort_by(f64::total_cmp);
    eprintln!(
        "rig drawn from the calibration (stiffness 3%, piston mass 3%, rho 0.5), {n} drops: 2-sigma coverage with the rig term mass {:.3} velocity {:.3}; without it mass {:.3} velocity {:.3}; the map without its calibration mass {:.3} velocity {:.3}; median rig share of the mass sigma {:.2}",
        f(with[0]),
        f(with[1]),
        f(without[0]),
        f(without[1]),
        f(today[0]),
        f(today[1]),
        rig_share[n / 2]
    );
    for k in 0..2 {
        assert!((0.9..=0.98).contains(&f(with[k])), "{with:?} {without:?}");
    }
    for k in 0..2 {
        assert!(f(without[k]) < f(with[k]) - 0.1, "{with:?} {without:?}");
        assert!(f(today[k]) < f(with[k]) - 0.05, "{with:?} {today:?}");
    }
}
