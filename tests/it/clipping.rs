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

/// The seeded set (seed 20_261_217, corners of the map's range included), each clipped at a
/// fresh level in 60-90% of its peak.
#[test]
fn every_clipped_force_is_named_and_no_whole_trace_is() {
    let map = reference();
    let service = Service::new(vec![map.clone()], None, Limits::local());
    let mut impacts = default_impacts(40, 20_261_217);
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
    let mut rng = rand_pcg::Pcg64::seed_from_u64(20_261_217);
    let (mut cases, mut named, mut goods, mut accel_named) = (0usize, 0usize, 0usize, 0usize);
    let (mut whole, mut false_flags, mut whole_good) = (0usize, 0usize, 0usize);
    for (k, imp) in impacts.iter().enumerate() {
        let t = measure(&map.rig, imp, &Measurement::default(), 900 + k).unwrap();
        let a = t.piston_acceleration_m_s2.as_ref().unwrap();
        let accel_scale = 1.25 * a.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        let q = TraceInput {
            force_n: quantise(&t.force_n, force_scale),
            piston_acceleration_m_s2: Some(quantise(a, accel_scale)),
            ..t.clone()
        };
        for trace in [&t, &q] {
            let frac = rng.random_range(0.6..0.9);
            let clipped = clip_force(trace, frac);
            for opts in [&auto, &p2p] {
                cases += 1;
                let r = service.identify(&clipped, opts);
                named += usize::from(flagged(&r, FORCE));
                goods += usize::from(good(&r));
                assert!(flagged(&r, FORCE), "{imp:?} at {frac:.2}: {r:?}");
                assert!(!good(&r), "{imp:?} at {frac:.2}");

                whole += 1;
                let r = service.identify(trace, opts);
                false_flags += usize::from(mentions_clipping(&r));
                whole_good += usize::from(good(&r));
                assert!(!mentions_clipping(&r), "{imp:?}: {r:?}");
            }
            let frac = rng.random_range(0.6..0.9);
            let r = service.identify(&clip_accel(trace, frac), &p2p);
            accel_named += usize::from(flagged(&r, ACCEL));
            assert!(flagged(&r, ACCEL), "{imp:?} accel at {frac:.2}: {r:?}");
        }
    }
    println!(
        "clipped force: {named}/{cases} named, {goods} good; clipped acceleration (peak-to-peak): {accel_named}/{} named; whole traces (half 12-bit): {false_flags}/{whole} flagged, {whole_good} good",
        2 * impacts.len()
    );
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
