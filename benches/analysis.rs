//! Criterion benches of the instrumented-impact analysis (issue target: the analysis adds at
//! most 20% to the cost of an identification through the door, same run). The setup is
//! light (the reference map parsed, one simulated trace), so a profile of this bench is a
//! profile of the analysis.

use criterion::{criterion_group, criterion_main, Criterion};
use impactometer::analysis::impact::{analyse, AnalysisInput, AnalysisOptions, Estimate};
use impactometer::identify::{self, Options, TraceInput};
use impactometer::maps::MapFile;
use impactometer::service::{DefaultDecide, IdentifyParams, Limits, Service};
use impactometer::study::identification::{measure, Impact, Measurement};
use std::hint::black_box;

fn bench(c: &mut Criterion) {
    let bytes =
        std::fs::read(concat!(env!("CARGO_MANIFEST_DIR"), "/maps/reference.json")).expect("map");
    let map = MapFile::from_bytes(&bytes, "reference").expect("valid map");
    let strategies = std::fs::read(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/maps/strategies/reference.json"
    ))
    .expect("strategy map");
    let strategies = impactometer::strategy::map::StrategyMap::from_bytes(&strategies, "strategy")
        .expect("valid");
    // The trace of the identify bench: 31.7 kg at 2.23 m/s, 100 kPa, 1% noise.
    let imp = Impact {
        pressure_pa: 100_000.0,
        mass_kg: 31.7,
        velocity_m_s: 2.23,
    };
    let trace = measure(&map.rig, &imp, &Measurement::default(), 3).expect("trace");
    assert!(
        trace.force_n.len() >= 2550,
        "a 50 ms trace plus pre-trigger"
    );

    let mut g = c.benchmark_group("analysis");
    // Baseline for machine-independent ratios: one pass summing the force samples.
    g.bench_function("baseline_one_pass_over_the_trace", |b| {
        b.iter(|| black_box(&trace.force_n).iter().sum::<f64>())
    });

    // The door's identification with and without the analysis, the valve recommendation in
    // both: the ratio of these two is the figure.
    let service = Service::new(vec![map.clone()], Some(strategies), Limits::default());
    let input = TraceInput {
        initial_gauge_pressure_pa: Some(imp.pressure_pa),
        ..trace.clone()
    };
    for (name, analysis) in [("without_analysis", false), ("with_analysis", true)] {
        let p = IdentifyParams {
            analysis: Some(analysis),
            ..IdentifyParams::default()
        };
        let opts = service
            .resolve(&p, DefaultDecide::Window, Vec::new())
            .expect("options")
            .options;
        g.bench_function(format!("door_{name}_50ms_50kHz"), |b| {
            b.iter(|| {
                service
                    .identify(black_box(&input), &opts)
                    .expect("identifies")
            })
        });
    }

    // The analysis alone on the same trace, the identified mass and velocity given; with
    // and without its histories (the curves of the answer and the report).
    let id = identify::identify(&trace, &map, &Options::default()).expect("identifies");
    for (name, curves) in [("quantities", false), ("with_curves", true)] {
        let a = AnalysisInput {
            force_n: &trace.force_n,
            sample_rate_hz: trace.sample_rate_hz,
            contact_index: (id.onset_s * trace.sample_rate_hz).round() as usize,
            mass_kg: Estimate {
                value: id.mass_kg,
                sigma: 0.3,
            },
            velocity_m_s: Estimate {
                value: id.velocity_m_s,
                sigma: 0.01,
            },
            mass_velocity_correlation: 0.2,
            options: AnalysisOptions::default(),
            curves,
        };
        g.bench_function(format!("analyse_{name}_50ms_50kHz"), |b| {
            b.iter(|| analyse(black_box(&a)).expect("analyses"))
        });
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
