//! Valve strategies (seed Section 7): ordering of the three strategies, no new bottoming, the
//! plain-words cases, the valve lag, and the strategy map against direct optimisation.

use impactometer::model::{Model, VALVE};
use impactometer::rig::Rig;
use impactometer::simulate::{self, StopRule};
use impactometer::solver::Tolerances;
use impactometer::strategy::map::{StrategyGrid, StrategyMap};
use impactometer::strategy::{optimize, Command, StrategyOptions};
use impactometer::study::identification::default_impacts;

fn rig_at(p: f64) -> Rig {
    Rig {
        initial_gauge_pressure_pa: p,
        ..Rig::default()
    }
}

#[test]
fn real_time_is_never_worse_than_constant_which_is_never_worse_than_closed() {
    let opts = StrategyOptions::default();
    for imp in default_impacts(24, 17) {
        let rig = rig_at(imp.pressure_pa);
        let r = optimize(&rig, imp.mass_kg, imp.velocity_m_s, &opts).unwrap();
        let (c, k, t) = (
            r.closed.peak_force_n,
            r.constant_opening.peak_force_n,
            r.real_time.peak_force_n,
        );
        assert!(
            k <= c * (1.0 + 1e-9),
            "{imp:?}: constant {k} above closed {c}"
        );
        assert!(
            t <= k * (1.0 + 1e-9),
            "{imp:?}: real-time {t} above constant {k}"
        );
        // No recommended strategy bottoms out where the closed valve does not.
        if !r.closed.bottomed_out {
            assert!(
                !r.constant_opening.bottomed_out && !r.real_time.bottomed_out,
                "{imp:?}"
            );
            assert!(r.real_time.stroke_used_m <= rig.stroke_m - opts.stroke_margin_m + 1e-9);
        }
    }
}

#[test]
fn a_heavy_fast_impact_on_a_soft_spring_is_cushioned_substantially() {
    let r = optimize(&rig_at(100_000.0), 55.0, 3.13, &StrategyOptions::default()).unwrap();
    assert!(
        r.strategy == "real_time" || r.strategy == "constant_opening",
        "{r:?}"
    );
    assert!(r.real_time.reduction > 0.2, "{}", r.real_time.reduction);
    assert!(r.real_time.peak_deceleration_m_s2 < r.closed.peak_deceleration_m_s2);
}

#[test]
fn the_recommendation_says_when_no_strategy_helps_or_the_rig_is_exceeded() {
    let opts = StrategyOptions::default();
    let over = optimize(&rig_at(20_000.0), 190.0, 6.0, &opts).unwrap();
    assert!(over.closed.bottomed_out);
    assert_eq!(over.strategy, "closed");
    assert!(over.note.contains("exceeds the rig"), "{}", over.note);
    let light = optimize(&rig_at(400_000.0), 10.0, 1.0, &opts).unwrap();
    assert_eq!(light.strategy, "closed");
    assert!(light.note.contains("no strategy"), "{}", light.note);
}

#[test]
fn the_valve_follows_its_command_with_a_first_order_lag() {
    let tau = 0.003;
    let cmd = Command {
        from_s: 0.01,
        opening: 0.8,
        set_point_pa: None,
        gain: 0.0,
    };
    let model = Model::new(&Rig::default(), 30.0, 2.0, &cmd).with_valve_lag(tau);
    let sim = simulate::run_model(
        &model,
        &cmd,
        0.03,
        50_000.0,
        &Tolerances {
            rtol: 1e-9,
            atol: 1e-9,
            ..Tolerances::default()
        },
        StopRule::Duration,
    )
    .unwrap();
    let t = &sim.trace;
    for (i, &time) in t.time_s.iter().enumerate() {
        let expected = if time < 0.01 {
            0.0
        } else {
            0.8 * (1.0 - (-(time - 0.01) / tau).exp())
        };
        assert!(
            (t.valve_opening[i] - expected).abs() < 1e-6,
            "t = {time}: {} vs {expected}",
            t.valve_opening[i]
        );
    }
    assert_eq!(VALVE, 8);
}

fn committed() -> StrategyMap {
    let bytes = std::fs::read(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/maps/strategies/reference.json"
    ))
    .unwrap();
    StrategyMap::from_bytes(&bytes, "maps/strategies/reference.json").unwrap()
}

#[test]
fn the_strategy_map_agrees_with_direct_optimisation_at_held_out_points() {
    let sm = committed();
    let opts = sm.options;
    let mut worst = 0.0f64;
    for imp in default_impacts(20, 31) {
        let direct = optimize(
            &rig_at(imp.pressure_pa),
            imp.mass_kg,
            imp.velocity_m_s,
            &opts,
        )
        .unwrap();
        let map = sm.recommend(imp.pressure_pa, imp.mass_kg, imp.velocity_m_s);
        // The predicted peak force of each strategy, relative to the closed valve's.
        for (a, b) in [
            (map.closed.peak_force_n, direct.closed.peak_force_n),
            (
                map.constant_opening.peak_force_n,
                direct.constant_opening.peak_force_n,
            ),
            (map.real_time.peak_force_n, direct.real_time.peak_force_n),
        ] {
            worst = worst.max((a - b).abs() / direct.closed.peak_force_n);
        }
    }
    // Stated tolerance: 10% of the closed-valve peak force (the map has 10 x 10 nodes per
    // pressure over 10-55 kg and 1-3.1 m/s).
    assert!(worst < 0.10, "worst disagreement {worst}");
}

#[test]
fn committed_strategy_map_matches_what_the_build_command_produces() {
    let sm = committed();
    assert_eq!(
        sm.grid,
        StrategyGrid::reference(),
        "the reference grid changed: run `impactometer strategy-map build`"
    );
    let rebuilt = StrategyMap::build(
        "reference",
        &Rig::default(),
        &StrategyOptions::default(),
        &StrategyGrid::reference(),
        || {},
    )
    .unwrap();
    let bytes = std::fs::read(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/maps/strategies/reference.json"
    ))
    .unwrap();
    assert!(
        rebuilt.to_bytes().unwrap() == bytes,
        "maps/strategies/reference.json drifted: run `impactometer strategy-map build`"
    );
}

#[test]
fn corrupt_strategy_maps_are_rejected_with_the_file_name() {
    let bytes = std::fs::read(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/maps/strategies/reference.json"
    ))
    .unwrap();
    let e = StrategyMap::from_bytes(&bytes[..bytes.len() - 10], "s.json").unwrap_err();
    assert!(e.file == "s.json" && e.problem.contains("truncated"));
    let mut c = bytes.clone();
    let k = (bytes.len() / 2..bytes.len())
        .find(|&i| bytes[i].is_ascii_digit() && bytes[i] != b'9')
        .unwrap();
    c[k] += 1;
    assert!(StrategyMap::from_bytes(&c, "s.json")
        .unwrap_err()
        .problem
        .contains("checksum"));
    let response_map =
        std::fs::read(concat!(env!("CARGO_MANIFEST_DIR"), "/maps/reference.json")).unwrap();
    assert!(StrategyMap::from_bytes(&response_map, "r.json")
        .unwrap_err()
        .problem
        .contains("not a strategy map"));
}

/// The strategy maps of earlier decision instants shipped in maps/strategies/ are what
/// `strategy-map build --decision-time-s` makes (byte for byte), and the service recommends
/// from the one whose valve acts nearest an identification's decision (a tie to the later).
#[test]
fn the_act_time_strategy_maps_are_rebuilt_exactly_and_chosen_by_the_decision() {
    use impactometer::service::{Limits, Service};
    use impactometer::strategy::map::{StrategyGrid, StrategyMap};
    use impactometer::strategy::StrategyOptions;
    let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/maps/strategies");
    let mut loaded = Vec::new();
    for (file, t) in [
        ("reference-act-3ms", 0.003),
        ("reference-act-5ms", 0.005),
        ("reference-act-7_5ms", 0.0075),
        ("reference-act-10ms", 0.01),
        ("reference-act-15ms", 0.015),
    ] {
        let bytes = std::fs::read(format!("{dir}/{file}.json")).unwrap();
        let committed = StrategyMap::from_bytes(&bytes, file).unwrap();
        assert_eq!(committed.options.decision_time_s, t, "{file}");
        let opts = StrategyOptions {
            decision_time_s: t,
            ..StrategyOptions::default()
        };
        let built = StrategyMap::build(
            file,
            &impactometer::rig::Rig::default(),
            &opts,
            &StrategyGrid::reference(),
            || {},
        )
        .unwrap();
        assert!(
            built.to_bytes().unwrap() == bytes,
            "maps/strategies/{file}.json differs from `strategy-map build --id {file} --decision-time-s {t}`"
        );
        loaded.push(committed);
    }
    let reference = StrategyMap::from_bytes(
        &std::fs::read(format!("{dir}/reference.json")).unwrap(),
        "r",
    )
    .unwrap();
    loaded.push(reference);
    let svc = Service::with_strategy_maps(Vec::new(), loaded, Limits::local());
    let rig = impactometer::rig::Rig::default();
    for (decided, want) in [
        (0.002, 0.003),
        (0.0035, 0.003),
        (0.0042, 0.005),
        (0.0066, 0.0075),
        (0.0075, 0.0075),
        (0.012, 0.01),
        (0.0125, 0.015),
        (0.0193, 0.0193),
        (0.025, 0.0193),
    ] {
        let sm = svc.strategy_map_at(&rig, decided).unwrap();
        assert_eq!(sm.options.decision_time_s, want, "decided at {decided}");
    }
    // The default options' map is the one /v1/strategy interpolates.
    assert_eq!(
        svc.strategy_map().unwrap().options,
        StrategyOptions::default()
    );
}

/// Through the door: an anytime decision's recommendation comes from the strategy map whose
/// valve acts nearest the decision; the valve never acts before the decision, and when it acts
/// later than its map assumed the note says so and names the map.
#[test]
fn an_early_decision_acts_from_the_decision_with_the_nearest_map() {
    use impactometer::identify::anytime::{AnytimeOptions, Estimator};
    use impactometer::service::{IdentifyOptions, Limits, Service};
    let svc = Service::with_strategy_maps(
        vec![crate::common::reference()],
        crate::common::strategy_maps(),
        Limits::local(),
    );
    let input: impactometer::identify::TraceInput =
        serde_json::from_slice(&crate::common::fixture("trace-30kg-0.2m-150kPa.json")).unwrap();
    let act_times = [0.003, 0.005, 0.0075, 0.01, 0.015, 0.0193];
    let mut decided_at = Vec::new();
    for (estimator, deadline) in [
        (Estimator::Waveform, 0.0035),
        (Estimator::Waveform, 0.0042),
        (Estimator::Bins, 0.0035),
        (Estimator::Bins, 0.011),
    ] {
        let opts = IdentifyOptions {
            anytime: Some(AnytimeOptions {
                mass_tolerance: 1e-4,
                velocity_tolerance: 1e-5,
                deadline_s: Some(deadline),
                estimator,
            }),
            ..IdentifyOptions::default()
        };
        let out = svc.identify(&input, &opts).unwrap();
        let d = out.identification.decision_time_s;
        let rec = out.valve_strategy.expect("a recommendation");
        let nearest = act_times
            .iter()
            .copied()
            .min_by(|a, b| {
                ((a - d).abs(), -a)
                    .partial_cmp(&((b - d).abs(), -b))
                    .unwrap()
            })
            .unwrap();
        assert!(
            rec.act_at_s >= d - 1e-12,
            "acts at {} before deciding at {d}",
            rec.act_at_s
        );
        assert!(
            (rec.act_at_s - d.max(nearest)).abs() < 1e-12,
            "{estimator:?} {d}: {rec:?}"
        );
        if d > nearest + 1e-6 {
            assert!(rec.note.contains("strategy map 'reference"), "{}", rec.note);
        }
        decided_at.push((d, nearest));
    }
    // The case of the issue: a decision at 3.5 ms acts with the 3 ms map, from 3.5 ms.
    assert!(
        decided_at.iter().any(|&(d, t)| t == 0.003 && d > 0.003),
        "{decided_at:?}"
    );
}

/// The decision study's earlier-action table reads the strategy maps' own outcomes: the
/// closed valve it simulates over the whole impact agrees with each map's closed prediction
/// after the map's instant, and an early map's valve cannot lower the peak that came before
/// its instant.
#[test]
fn the_earlier_action_table_agrees_with_the_maps_it_reads() {
    use impactometer::maps::Range;
    use impactometer::strategy::closed_history;
    use impactometer::study::decision::earlier_action;
    let grid = StrategyGrid {
        pressure_nodes_pa: vec![20_000.0, 200_000.0],
        mass_kg: Range {
            min: 15.0,
            max: 50.0,
            count: 2,
        },
        velocity_m_s: Range {
            min: 1.5,
            max: 3.0,
            count: 2,
        },
    };
    let maps: Vec<StrategyMap> = [0.003, 0.015]
        .iter()
        .map(|&t| {
            let opts = StrategyOptions {
                decision_time_s: t,
                ..StrategyOptions::default()
            };
            StrategyMap::build("small", &Rig::default(), &opts, &grid, || {}).unwrap()
        })
        .collect();
    for sm in &maps {
        let t = sm.options.decision_time_s;
        for [p, m, v] in sm.nodes() {
            let c = closed_history(&rig_at(p), m, v).unwrap();
            let k = c.time_s.partition_point(|&x| x < t);
            let after = c.contact_force_n[k..].iter().copied().fold(0.0, f64::max);
            let map = sm.recommend(p, m, v).closed.peak_force_n;
            assert!(
                (after - map).abs() <= 1e-3 * map,
                "{p} Pa {m} kg {v} m/s from {t}: {after} vs {map}"
            );
        }
    }
    let refs: Vec<&StrategyMap> = maps.iter().rev().collect();
    let table = earlier_action(&refs).unwrap();
    assert_eq!(
        table.rows.iter().map(|r| r.0).collect::<Vec<_>>(),
        vec![3.0, 15.0]
    );
    for (_, ys) in &table.rows {
        assert!(ys[..2].iter().all(|r| (0.0..1.0).contains(r)), "{ys:?}");
        assert!(ys[1] >= ys[0]);
        // The closed valve uses the same stroke whatever the instant.
        assert!((ys[3] - table.rows[0].1[3]).abs() < 1e-4, "{ys:?}");
    }
    // Maps of another grid are refused, naming the map.
    let other = StrategyMap::build(
        "other",
        &Rig::default(),
        &StrategyOptions::default(),
        &StrategyGrid {
            pressure_nodes_pa: vec![100_000.0],
            ..grid.clone()
        },
        || {},
    )
    .unwrap();
    let e = earlier_action(&[&maps[0], &other]).unwrap_err();
    assert!(e.contains("'other'"), "{e}");
}
