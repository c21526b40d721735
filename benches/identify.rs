//! Criterion benches of identification (issue targets: one identification from a 50 ms,
//! 50 kHz trace, feature extraction included, <= 20 us median; the paper's brute force over a
//! 3000 x 3000 densified map in the same run for the ratio; map building per scenario).

use criterion::{criterion_group, criterion_main, Criterion};
use impactometer::identify::features::{self, FeatureSet};
use impactometer::identify::response_map::{DenseGrid, Target};
use impactometer::identify::{self, Method, Options};
use impactometer::maps::{self, MapFile, Range, SimulationSpec};
use impactometer::rig::Rig;
use impactometer::study::identification::{measure, Impact, Measurement};
use std::hint::black_box;

/// The shipped strategy map of the reference rig.
fn strategy_map() -> impactometer::strategy::map::StrategyMap {
    let bytes = std::fs::read(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/maps/strategies/reference.json"
    ))
    .expect("strategy map");
    impactometer::strategy::map::StrategyMap::from_bytes(&bytes, "strategy")
        .expect("valid strategy map")
}

/// The reduced map of the door benches: one pressure (150 kPa), 6 x 6 nodes over 20-40 kg and
/// 0.1-0.3 m, the reference rig.
fn reduced_spec() -> SimulationSpec {
    use impactometer::rig::velocity_from_drop_height;
    SimulationSpec {
        pressure_nodes_pa: vec![150_000.0],
        mass_kg: Range {
            min: 20.0,
            max: 40.0,
            count: 6,
        },
        velocity_m_s: Range {
            min: velocity_from_drop_height(0.1),
            max: velocity_from_drop_height(0.3),
            count: 6,
        },
        ..SimulationSpec::reference(&Rig::default())
    }
}

fn bench(c: &mut Criterion) {
    let bytes =
        std::fs::read(concat!(env!("CARGO_MANIFEST_DIR"), "/maps/reference.json")).expect("map");
    let map = MapFile::from_bytes(&bytes, "reference").expect("valid map");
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

    let mut g = c.benchmark_group("identify");
    // Baseline for machine-independent ratios: one pass summing the force samples.
    g.bench_function("baseline_one_pass_over_the_trace", |b| {
        b.iter(|| black_box(&trace.force_n).iter().sum::<f64>())
    });
    for (name, set) in [
        ("waveform", FeatureSet::Waveform),
        ("peaks", FeatureSet::Peaks),
        ("max_integral", FeatureSet::MaxIntegral),
    ] {
        let opts = Options {
            method: Method::ResponseMap,
            feature_set: set,
        };
        g.bench_function(format!("response_map_{name}_50ms_50kHz"), |b| {
            b.iter(|| identify::identify(black_box(&trace), &map, &opts).expect("identifies"))
        });
    }
    let p2p = Options {
        method: Method::PeakToPeak,
        ..Options::default()
    };
    g.bench_function("peak_to_peak_50ms_50kHz", |b| {
        b.iter(|| identify::identify(black_box(&trace), &map, &p2p).expect("identifies"))
    });
    // Anytime (issue target: one estimate <= 20 us median): the estimate after the third bin,
    // on the samples a stream has then, and the whole decision on the trace.
    {
        use impactometer::identify::anytime::{self, AnytimeOptions};
        use impactometer::identify::HasReference;
        let reference = map.reference();
        let path = anytime::path(&trace, &reference, imp.pressure_pa).expect("estimates");
        let third = path.iter().find(|e| e.bins == 3).expect("a 3-bin estimate");
        let prefix = &trace.force_n[..third.samples];
        g.bench_function("anytime_one_estimate_3_bins", |b| {
            b.iter(|| {
                anytime::estimate(&reference, black_box(prefix), 50_000.0, imp.pressure_pa, 0)
                    .expect("estimates")
            })
        });
        g.bench_function("anytime_decision_50ms_50kHz", |b| {
            b.iter(|| {
                anytime::identify(black_box(&trace), &map, &AnytimeOptions::default())
                    .expect("decides")
            })
        });
        // The waveform estimator (issue 25; target: at most 1 us per sample delivered): the
        // whole decision, every estimate on the samples delivered by then (the stream runs
        // the same code), force and acceleration; divide by the samples it decided on,
        // printed once here.
        let waveform = AnytimeOptions {
            estimator: anytime::Estimator::Waveform,
            ..AnytimeOptions::default()
        };
        let id = anytime::identify(&trace, &map, &waveform).expect("decides");
        let d = id.decision.as_ref().expect("an anytime decision");
        println!(
            "waveform estimator: decided {:.2} ms after contact on {} samples",
            1e3 * d.time_s,
            d.estimates.last().map_or(0, |e| e.samples)
        );
        g.bench_function("anytime_decision_waveform_50ms_50kHz", |b| {
            b.iter(|| anytime::identify(black_box(&trace), &map, &waveform).expect("decides"))
        });
        // ... and over a held-out set: twelve impacts over the map's range (seed 4242, or
        // BENCH_SEED; 1% noise, random pre-trigger), all decided in one iteration; divide by
        // the samples they decided on, printed once here.
        let seed = std::env::var("BENCH_SEED")
            .ok()
            .and_then(|s| s.parse().ok())
            .unwrap_or(4242);
        let set: Vec<_> = impactometer::validation::default_impacts(12, seed)
            .iter()
            .enumerate()
            .map(|(k, imp)| {
                let meas = impactometer::validation::Measurement {
                    seed,
                    ..Default::default()
                };
                impactometer::validation::measure(&map.rig, imp, &meas, k).expect("trace")
            })
            .collect();
        // Impact by impact (printed, not asserted): the median of 21 runs over the samples
        // it decided on.
        let mut per_sample = Vec::new();
        let mut samples = 0;
        for (k, t) in set.iter().enumerate() {
            let id = anytime::identify(t, &map, &waveform).expect("decides");
            let d = id.decision.expect("an anytime decision");
            let n = d.estimates.last().map_or(0, |e| e.samples);
            let mut runs: Vec<f64> = (0..21)
                .map(|_| {
                    let start = std::time::Instant::now();
                    black_box(anytime::identify(black_box(t), &map, &waveform).expect("decides"));
                    start.elapsed().as_secs_f64()
                })
                .collect();
            runs.sort_by(f64::total_cmp);
            let us = 1e6 * runs[10];
            println!(
                "  impact {k:2}: decided {:.2} ms after contact on {n} samples, {us:.0} us, {:.2} us a sample",
                1e3 * d.time_s,
                us / n as f64
            );
            per_sample.push(us / n as f64);
            samples += n;
        }
        per_sample.sort_by(f64::total_cmp);
        println!(
            "waveform estimator: twelve impacts decided on {samples} samples in all; \
             per sample, median over the impacts {:.2} us",
            0.5 * (per_sample[5] + per_sample[6])
        );
        g.bench_function("anytime_decision_waveform_12_impacts", |b| {
            b.iter(|| {
                for t in &set {
                    black_box(anytime::identify(black_box(t), &map, &waveform).expect("decides"));
                }
            })
        });
    }
    // A declared chain (issue 22, part 3; target: at most 2x the same trace without it): the
    // trace with a 45 ms pre-trigger, 1% white noise, 50 and 150 Hz hum of 1% and 0.3% of
    // the peak, identified at the door without and with `chain.mains_hz`.
    {
        use impactometer::identify::chain::Chain;
        use impactometer::service::{IdentifyOptions, Limits, Service};
        use rand::SeedableRng;
        use rand_distr::{Distribution, StandardNormal};
        let mut rng = rand_pcg::Pcg64::seed_from_u64(5);
        let level = trace.force_n[0];
        let peak = trace.force_n.iter().fold(0.0f64, |m, v| m.max(v - level));
        let mut hum = trace.clone();
        hum.piston_acceleration_m_s2 = None;
        hum.force_n = std::iter::repeat_n(level, 2250)
            .chain(trace.force_n.iter().copied())
            .enumerate()
            .map(|(i, v)| {
                let t = i as f64 / 50_000.0;
                let z: f64 = StandardNormal.sample(&mut rng);
                v + 0.004 * peak * z
                    + 0.01 * peak * (std::f64::consts::TAU * 50.0 * t + 0.4).sin()
                    + 0.003 * peak * (std::f64::consts::TAU * 150.0 * t + 1.3).sin()
            })
            .collect();
        let service = Service::new(vec![map.clone()], None, Limits::local());
        let plain = IdentifyOptions::default();
        let declared = IdentifyOptions {
            chain: Chain {
                mains_hz: Some(50.0),
                ..Chain::default()
            },
            ..IdentifyOptions::default()
        };
        g.bench_function("door_hum_45ms_pretrigger_no_chain", |b| {
            b.iter(|| {
                service
                    .identify(black_box(&hum), &plain)
                    .expect("identifies")
            })
        });
        g.bench_function("door_hum_45ms_pretrigger_chain_mains_50", |b| {
            b.iter(|| {
                service
                    .identify(black_box(&hum), &declared)
                    .expect("identifies")
            })
        });
    }
    {
        // The door on the standard trace, without and with a declared chain (gains and their
        // tolerances, then also the CFC 1000 software filter): the gains undone, the filter
        // applied, the budget computed, the map's chain compared. A chain's analog links cost
        // nothing here: they are in the map built for them.
        use impactometer::identify::chain::{Chain, ChannelChain};
        use impactometer::service::{IdentifyOptions, Limits, Service};
        let service = Service::new(vec![map.clone()], None, Limits::local());
        let plain = IdentifyOptions::default();
        let declared = IdentifyOptions {
            chain: Chain {
                force: ChannelChain {
                    sensitivity: 1.02,
                    sensitivity_sigma: 0.01,
                    ..ChannelChain::default()
                },
                acceleration: ChannelChain {
                    sensitivity: 0.97,
                    sensitivity_sigma: 0.01,
                    ..ChannelChain::default()
                },
                software_filter: Some(impactometer::signal::cfc::Cfc::Cfc1000),
                ..Chain::default()
            },
            ..IdentifyOptions::default()
        };
        g.bench_function("door_50ms_no_chain", |b| {
            b.iter(|| {
                service
                    .identify(black_box(&trace), &plain)
                    .expect("identifies")
            })
        });
        let gains = IdentifyOptions {
            chain: Chain {
                software_filter: None,
                ..declared.chain
            },
            ..IdentifyOptions::default()
        };
        g.bench_function("door_50ms_declared_chain_gains", |b| {
            b.iter(|| {
                service
                    .identify(black_box(&trace), &gains)
                    .expect("identifies")
            })
        });
        g.bench_function("door_50ms_declared_chain_gains_cfc1000", |b| {
            b.iter(|| {
                service
                    .identify(black_box(&trace), &declared)
                    .expect("identifies")
            })
        });
    }
    {
        // The software filter like with like: two reduced maps of the same spec (one
        // pressure, 6 x 6 nodes), one built for CFC 1000 (`map build --chain`), and the door on
        // a trace inside them, without a chain on the first and with CFC 1000 declared on the
        // second (the door picks the map built for it; no mismatch path).
        use impactometer::identify::chain::Chain;
        use impactometer::rig::velocity_from_drop_height;
        use impactometer::service::{IdentifyOptions, Limits, Service};
        let cfc = Chain {
            software_filter: Some(impactometer::signal::cfc::Cfc::Cfc1000),
            ..Chain::default()
        };
        let reduced = |id: &str, chain: Option<&Chain>| {
            let spec = SimulationSpec {
                chain: chain.map(|c| Box::new(c.dynamics())),
                ..reduced_spec()
            };
            maps::build_from_simulation(
                id,
                "bench",
                &Rig::default(),
                &Default::default(),
                &spec,
                || {},
            )
            .expect("reduced map")
        };
        let ideal = Service::new(vec![reduced("ideal", None)], None, Limits::local());
        let filtered = Service::new(vec![reduced("cfc1000", Some(&cfc))], None, Limits::local());
        let imp = Impact {
            pressure_pa: 150_000.0,
            mass_kg: 29.3,
            velocity_m_s: velocity_from_drop_height(0.21),
        };
        let t = measure(&Rig::default(), &imp, &Measurement::default(), 5).expect("trace");
        let with_cfc = IdentifyOptions {
            chain: cfc,
            ..IdentifyOptions::default()
        };
        let plain = IdentifyOptions::default();
        assert!(filtered
            .identify(&t, &with_cfc)
            .expect("identifies")
            .identification
            .warnings
            .iter()
            .all(|w| !w.contains("chain-mismatch")));
        g.bench_function("door_reduced_map_no_chain", |b| {
            b.iter(|| ideal.identify(black_box(&t), &plain).expect("identifies"))
        });
        g.bench_function("door_reduced_cfc1000_map_cfc1000_declared", |b| {
            b.iter(|| {
                filtered
                    .identify(black_box(&t), &with_cfc)
                    .expect("identifies")
            })
        });
    }
    g.bench_function("feature_extraction_only", |b| {
        b.iter(|| {
            features::extract(black_box(&trace.force_n), 50_000.0, &map.features).expect("features")
        })
    });

    // The paper's baseline: exhaustive search of a densified map, same features, same trace.
    let feat = features::extract(&trace.force_n, 50_000.0, &map.features).expect("features");
    for (name, set, n) in [
        ("peaks", FeatureSet::Peaks, 3000),
        ("waveform", FeatureSet::Waveform, 1000),
    ] {
        let idx = set.indices(&map.features);
        let y: Vec<f64> = idx.iter().map(|&k| feat.values[k]).collect();
        let target = Target::new(&idx, &y, set.common_scale());
        let dense = DenseGrid::new(&map.map, 100_000.0, &idx, n, n);
        g.bench_function(format!("brute_force_{name}_{n}x{n}"), |b| {
            b.iter(|| dense.search(black_box(&target)).expect("found"))
        });
        g.bench_function(format!("continuous_{name}_solve_only"), |b| {
            b.iter(|| map.map.solve(100_000.0, black_box(&target)).expect("found"))
        });
    }
    g.finish();

    // The incremental identifier's cost per sample (issue target: <= 0.2 us median): a 50 ms,
    // 50 kHz trace pushed sample by sample, up to the decision (identification excluded).
    let mut g = c.benchmark_group("stream");
    let accel = trace.piston_acceleration_m_s2.clone().expect("accel");
    let n_push = trace.force_n.len() as u64;
    g.throughput(criterion::Throughput::Elements(n_push));
    g.bench_function("push_2600_samples", |b| {
        b.iter_batched(
            || {
                impactometer::identify::stream::StreamIdentifier::new(
                    50_000.0,
                    map.features,
                    true,
                    1.0,
                )
            },
            |mut s| {
                let mut ready = 0u64;
                for (f, a) in trace.force_n.iter().zip(&accel) {
                    if let impactometer::identify::stream::Event::Ready { sample_index } =
                        s.push(*f, *a)
                    {
                        ready = sample_index;
                    }
                }
                ready
            },
            criterion::BatchSize::SmallInput,
        )
    });
    g.finish();

    // A valve recommendation from the strategy map (issue target: <= 5 us median).
    let sm = strategy_map();
    let mut g = c.benchmark_group("strategy");
    g.bench_function("recommendation_from_strategy_map", |b| {
        b.iter(|| sm.recommend(black_box(123_000.0), black_box(41.3), black_box(2.37)))
    });
    g.finish();

    // Map building: 1 pressure x 10 x 10 scenarios (the paper's map size), in parallel.
    let mut g = c.benchmark_group("map_build");
    g.sample_size(10);
    let spec = SimulationSpec {
        pressure_nodes_pa: vec![100_000.0],
        mass_kg: Range {
            min: 10.0,
            max: 50.0,
            count: 10,
        },
        velocity_m_s: Range {
            min: 0.99,
            max: 3.13,
            count: 10,
        },
        ..SimulationSpec::reference(&Rig::default())
    };
    g.bench_function("100_scenarios_parallel", |b| {
        b.iter(|| {
            maps::build_from_simulation("b", "b", &Rig::default(), &map.features, &spec, || {})
                .expect("builds")
        })
    });
    g.finish();
}

/// The uncertainty budget of a calibrated map (issue 22, part 6), same run: the door on a
/// reduced map (one pressure, 6 x 6) of the reference rig with and without a calibration of two
/// rig fields in its provenance (the rig term: one interpolation and a 2 x 2 solve per field,
/// and the residual's projection), and the two maps' build.
fn budget(c: &mut Criterion) {
    use impactometer::identify::chain::{CalibratedField, CalibrationCovariance};
    use impactometer::service::{IdentifyOptions, Limits, Service};
    let rig = Rig::default();
    let spec = reduced_spec();
    let cal = CalibrationCovariance {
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
    };
    let cfg = Default::default();
    let plain = maps::build_from_simulation("plain", "b", &rig, &cfg, &spec, || {}).expect("map");
    let calibrated =
        maps::build_calibrated("calibrated", "b", &rig, &cfg, &spec, &cal, || {}).expect("map");
    let imp = Impact {
        pressure_pa: 150_000.0,
        mass_kg: 31.7,
        velocity_m_s: 2.0,
    };
    let trace = measure(&rig, &imp, &Measurement::default(), 3).expect("trace");
    let mut g = c.benchmark_group("budget");
    for (name, m) in [
        ("door_plain_map", plain),
        ("door_calibrated_map", calibrated),
    ] {
        let service = Service::new(vec![m], None, Limits::local());
        let opts = IdentifyOptions::default();
        let out = service.identify(&trace, &opts).expect("identifies");
        assert!(out.identification.budget.is_some());
        g.bench_function(name, |b| {
            b.iter(|| {
                service
                    .identify(black_box(&trace), &opts)
                    .expect("identifies")
            })
        });
    }
    g.sample_size(10);
    g.bench_function("build_36_nodes_plain", |b| {
        b.iter(|| maps::build_from_simulation("b", "b", &rig, &cfg, &spec, || {}).expect("builds"))
    });
    g.bench_function("build_36_nodes_calibrated_2_fields", |b| {
        b.iter(|| maps::build_calibrated("b", "b", &rig, &cfg, &spec, &cal, || {}).expect("builds"))
    });
    g.finish();
}

criterion_group!(benches, bench, budget);
criterion_main!(benches);
