//! Over-range channels, through the door: fresh seeded impacts over the shipped map's range
//! with the force clipped at 60-90% of its peak are refused naming `force_n` as clipped, by
//! both methods, never answered `good`; an acceleration clipped where peak-to-peak reads it
//! is refused naming `piston_acceleration_m_s2`. The same impacts unclipped, as measured and
//! quantised by a 12-bit converter, are never flagged. One clipped trace goes through HTTP.

use impactometer::identify::plausibility::map_force_range;
use impactometer::identify::{FitVerdict, Method, Options, TraceInput};
use impactometer::rig::GRAVITY_M_S2;
use impactometer::service::{IdentifyOptions, IdentifyOutcome, Limits, Service, ServiceError};
use impactometer::validation::{default_impacts, measure, Impact, Measurement};
use rand::{Rng, SeedableRng};

use crate::common::reference;

const FORCE: &str = "force_n";
const ACCEL: &str = "piston_acceleration_m_s2";

fn clip_force(t: &TraceInput, frac: f64) -> TraceInput {
    let top = t.force_n.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let level = frac * top;
    TraceInput {
        force_n: t.force_n.iter().map(|v| v.min(level)).collect(),
        ..t.clone()
    }
}

fn clip_accel(t: &TraceInput, frac: f64) -> TraceInput {
    let a = t.piston_acceleration_m_s2.as_ref().unwrap();
    let level = frac * a.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    TraceInput {
        piston_acceleration_m_s2: Some(a.iter().map(|v| v.clamp(-level, level)).collect()),
        ..t.clone()
    }
}

fn quantise(x: &[f64], full_scale: f64) -> Vec<f64> {
    // A bipolar 12-bit converter over +-full_scale.
    let lsb = 2.0 * full_scale / 4096.0;
    x.iter()
        .map(|v| (v.clamp(-full_scale, full_scale) / lsb).round() * lsb)
        .collect()
}

/// Refused naming `field` as clipped, or answered with a warning naming it clipped and a fit
/// verdict other than good.
fn flagged(r: &Result<IdentifyOutcome, ServiceError>, field: &str) -> bool {
    match r {
        Err(ServiceError::Invalid(e)) => e.field == field && e.message.contains("clipped"),
        Err(_) => false,
        Ok(out) => out
            .identification
            .warnings
            .iter()
            .any(|w| w.starts_with(field) && w.contains("clipped")),
    }
}

fn mentions_clipping(r: &Result<IdentifyOutcome, ServiceError>) -> bool {
    match r {
        Err(e) => e.to_string().contains("clipped"),
        Ok(out) => out
            .identification
            .warnings
            .iter()
            .any(|w| w.contains("clipped")),
    }
}

fn good(r: &Result<IdentifyOutcome, ServiceError>) -> bool {
    matches!(r, Ok(out) if out.identification.fit.is_some_and(|f| f.verdict == FitVerdict::Good))
}

/// Counts over one seeded set: (cases, named, good) for clipped forces, accelerations named,
/// and (whole traces, flagged) for the same traces unclipped.
#[derive(Default, Debug)]
struct Tally {
    cases: usize,
    named: usize,
    goods: usize,
    accel: usize,
    accel_named: usize,
    whole: usize,
    false_flags: usize,
    missed: Vec<String>,
}

/// One seeded set: `n` impacts over the map's range plus its four corners, each as measured
/// and through a 12-bit converter; the force clipped at a fresh level in 60-90% of its peak
/// (after the noise, and at the converter's last code), by both methods; the acceleration clipped
/// where peak-to-peak reads it; and the whole traces, which must never be flagged.
fn clipped_set(seed: u64, n: usize) -> Tally {
    let map = reference();
    let service = Service::new(vec![map.clone()], None, Limits::local());
    let mut impacts = default_impacts(n, seed);
    for (m, h, p) in [
        (10.5, 0.055, 0.0),
        (54.5, 0.495, 400e3),
        (10.5, 0.495, 400e3),
        (54.5, 0.055, 0.0),
    ] {
        impacts.push(Impact {
            mass_kg: m,
            velocity_m_s: (2.0 * GRAVITY_M_S2 * h).sqrt(),
            pressure_pa: p,
        });
    }
    let (_, hi) = map_force_range(&map.map).unwrap();
    let force_scale = 1.25 * hi;
    let auto = IdentifyOptions::default();
    let p2p = IdentifyOptions {
        options: Options {
            method: Method::PeakToPeak,
            ..Options::default()
        },
        ..IdentifyOptions::default()
    };
    let mut rng = rand_pcg::Pcg64::seed_from_u64(seed);
    let mut t = Tally::default();
    for (k, imp) in impacts.iter().enumerate() {
        let measured = measure(&map.rig, imp, &Measurement::default(), 900 + k).unwrap();
        let a = measured.piston_acceleration_m_s2.as_ref().unwrap();
        let accel_scale = 1.25 * a.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        let q = TraceInput {
            force_n: quantise(&measured.force_n, force_scale),
            piston_acceleration_m_s2: Some(quantise(a, accel_scale)),
            ..measured.clone()
        };
        for (kind, trace) in [("measured", &measured), ("12-bit", &q)] {
            let frac = rng.random_range(0.6..0.9);
            let top = trace
                .force_n
                .iter()
                .copied()
                .fold(f64::NEG_INFINITY, f64::max);
            let clipped = [
                ("after the noise", clip_force(trace, frac)),
                (
                    // The converter's last code: the clip level is a code of the channel.
                    "at the converter's code",
                    TraceInput {
                        force_n: quantise(&clip_force(trace, frac).force_n, force_scale)
                            .iter()
                            .map(|v| v.min(quantise(&[frac * top], force_scale)[0]))
                            .collect(),
                        ..trace.clone()
                    },
                ),
            ];
            for (how, c) in &clipped {
                for opts in [&auto, &p2p] {
                    t.cases += 1;
                    let r = service.identify(c, opts);
                    t.named += usize::from(flagged(&r, FORCE));
                    t.goods += usize::from(good(&r));
                    if !flagged(&r, FORCE) {
                        t.missed.push(format!(
                            "{imp:?} {kind} clipped {how} at {frac:.2}: {}",
                            match &r {
                                Ok(o) => format!("{:?}", o.identification.fit.map(|f| f.verdict)),
                                Err(e) => e.to_string(),
                            }
                        ));
                    }
                }
            }
            for opts in [&auto, &p2p] {
                t.whole += 1;
                let r = service.identify(trace, opts);
                t.false_flags += usize::from(mentions_clipping(&r));
                assert!(!mentions_clipping(&r), "seed {seed}: {imp:?} {kind}: {r:?}");
            }
            let frac = rng.random_range(0.6..0.9);
            let r = service.identify(&clip_accel(trace, frac), &p2p);
            t.accel += 1;
            t.accel_named += usize::from(flagged(&r, ACCEL));
            assert!(
                flagged(&r, ACCEL),
                "seed {seed}: {imp:?} {kind} accel at {frac:.2}: {r:?}"
            );
        }
    }
    t
}

/// Three seeded sets: the development seed (20,261,217), the two the detector's second
/// criterion was set on (31,415,926 and 27,182,818, where the first criterion alone named
/// 88-96%), and one never tuned on (5,551,212): every clipped force named, never `good`; no
/// whole trace flagged.
#[test]
fn every_clipped_force_is_named_and_no_whole_trace_is() {
    for (seed, n) in [
        (20_261_217, 40),
        (31_415_926, 64),
        (27_182_818, 64),
        (5_551_212, 64),
    ] {
        let t = clipped_set(seed, n);
        println!(
            "seed {seed}: clipped force {}/{} named, {} good; clipped acceleration (peak-to-peak) {}/{} named; whole traces (half 12-bit) {}/{} flagged",
            t.named, t.cases, t.goods, t.accel_named, t.accel, t.false_flags, t.whole
        );
        assert!(
            t.missed.is_empty(),
            "seed {seed}: not named:\n{}",
            t.missed.join("\n")
        );
        assert_eq!(t.goods, 0, "seed {seed}");
    }
}

/// A clipped force through `POST /v1/identify`: 422 problem+json naming `force_n` and the
/// clipped samples.
#[cfg(feature = "server")]
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_clipped_force_is_a_422_naming_the_field() {
    use crate::common::{post_json, start};
    use impactometer::api::Config;
    let map = reference();
    let imp = Impact {
        mass_kg: 30.0,
        velocity_m_s: 2.0,
        pressure_pa: 150e3,
    };
    let t = measure(&map.rig, &imp, &Measurement::default(), 11).unwrap();
    let body = serde_json::to_value(clip_force(&t, 0.8)).unwrap();
    let srv = start(Config::default()).await;
    let p = post_json(srv.addr, "/v1/identify", &body)
        .await
        .problem(422, "/problems/invalid-field");
    let s = p.to_string();
    assert!(s.contains(FORCE) && s.contains("clipped: "), "{p}");
    drop(srv.stop);
}

/// The converter's range declared (`chain.daq.force_range_n`, 16 bits): a force whose top
/// reaches the range for only a few samples (the clip at 98.5-99.9% of its peak, after the
/// noise, at the converter's codes) is named clipped at the declared range, whatever its
/// shape; the same drops whole, with the range above their peak, get the answers they get
/// undeclared, bit for bit; a sample beyond the declared range names the declaration.
#[test]
fn a_force_at_the_declared_converter_range_is_named() {
    use impactometer::identify::chain::{Chain, Daq};
    let map = reference();
    let service = Service::new(vec![map.clone()], None, Limits::local());
    // CLIP_SEED for another set by hand; the asserted set is 20,261,218.
    let seed = std::env::var("CLIP_SEED")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(20_261_218);
    let mut rng = rand_pcg::Pcg64::seed_from_u64(seed);
    let declared = |range: f64| IdentifyOptions {
        chain: Chain {
            daq: Some(Daq {
                bits: Some(16),
                force_range_n: Some(range),
                ..Daq::default()
            }),
            ..Chain::default()
        },
        ..IdentifyOptions::default()
    };
    let code = |range: f64, v: f64| {
        let lsb = 2.0 * range / 65536.0;
        (v.clamp(-range, range) / lsb).round() * lsb
    };
    let (mut named, mut shape_named, mut n) = (0, 0, 0);
    for (k, imp) in default_impacts(24, seed).iter().enumerate() {
        let measured = measure(&map.rig, imp, &Measurement::default(), 1200 + k).unwrap();
        let top = measured
            .force_n
            .iter()
            .copied()
            .fold(f64::NEG_INFINITY, f64::max);
        // Clipped: the converter's range just under the peak.
        let range = rng.random_range(0.985..0.999) * top;
        let clipped = TraceInput {
            force_n: measured.force_n.iter().map(|v| code(range, *v)).collect(),
            ..measured.clone()
        };
        n += 1;
        let r = service.identify(&clipped, &declared(range));
        assert!(
            flagged(&r, FORCE) && !good(&r),
            "{imp:?} at {range:.1} N: {r:?}"
        );
        assert!(
            matches!(&r, Err(ServiceError::Invalid(e)) if e.message.contains("declared converter range")),
            "{r:?}"
        );
        named += 1;
        shape_named += usize::from(flagged(
            &service.identify(&clipped, &IdentifyOptions::default()),
            FORCE,
        ));
        // Whole: the range above the peak changes nothing.
        let range = rng.random_range(1.05..2.0) * top;
        let whole = TraceInput {
            force_n: measured.force_n.iter().map(|v| code(range, *v)).collect(),
            ..measured.clone()
        };
        let a = service.identify(&whole, &declared(range)).unwrap();
        let b = service
            .identify(&whole, &IdentifyOptions::default())
            .unwrap();
        assert_eq!(
            a.identification.mass_kg, b.identification.mass_kg,
            "{imp:?}"
        );
        assert_eq!(a.identification.velocity_m_s, b.identification.velocity_m_s);
        assert!(!mentions_clipping(&Ok(a)));
        // Beyond the declared range: the declaration is at fault.
        match service.identify(&whole, &declared(0.9 * top)) {
            Err(ServiceError::Invalid(e)) => {
                assert_eq!(e.field, "chain.daq.force_range_n", "{e:?}")
            }
            other => panic!("{other:?}"),
        }
    }
    println!(
        "declared range: {named}/{n} named at the range; undeclared, the shape alone named {shape_named}/{n}"
    );
}
