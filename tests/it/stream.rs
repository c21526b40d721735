//! The incremental identifier gives the batch answer on the same samples, for any block size.

use impactometer::identify::stream::{Event, StreamIdentifier};
use impactometer::identify::{self, Options, TraceInput};
use impactometer::maps::MapFile;
use impactometer::study::identification::{default_impacts, measure, Measurement};

use crate::common::reference as map;

/// Feeds `t` in blocks of `block` samples; returns the identifications made and the events.
fn feed(
    map: &MapFile,
    t: &TraceInput,
    block: usize,
    opts: &Options,
) -> (Vec<(u64, identify::Identification)>, Vec<Event>) {
    let accel = t.piston_acceleration_m_s2.as_ref().unwrap();
    let mut s = StreamIdentifier::new(
        t.sample_rate_hz,
        identify::extraction_config(&map.features, opts.method, opts.feature_set),
        true,
        1.0,
    );
    let mut ids = Vec::new();
    let mut events = Vec::new();
    for (fc, ac) in t.force_n.chunks(block).zip(accel.chunks(block)) {
        for (&f, &a) in fc.iter().zip(ac) {
            match s.push(f, a) {
                Event::None => {}
                Event::Ready { sample_index } => {
                    let r = identify::identify(&s.trace(t.initial_gauge_pressure_pa), map, opts)
                        .unwrap();
                    ids.push((sample_index, r));
                }
                e => events.push(e),
            }
        }
    }
    (ids, events)
}

#[test]
fn streaming_gives_the_batch_answer_for_any_block_size() {
    let m = map();
    for (k, imp) in default_impacts(4, 77).iter().enumerate() {
        let t = measure(
            &m.rig,
            imp,
            &Measurement {
                duration_s: 0.15,
                ..Measurement::default()
            },
            k,
        )
        .unwrap();
        for opts in [
            Options::default(),
            Options {
                method: identify::Method::PeakToPeak,
                ..Options::default()
            },
        ] {
            let batch = identify::identify(&t, &m, &opts).unwrap();
            let mut decided_at = None;
            for block in [1usize, 3, 64, 500, 4096, t.force_n.len()] {
                let (ids, _) = feed(&m, &t, block, &opts);
                assert_eq!(
                    ids.len(),
                    1,
                    "one impact, one identification (block {block})"
                );
                let (at, r) = &ids[0];
                assert_eq!(
                    r.mass_kg.to_bits(),
                    batch.mass_kg.to_bits(),
                    "block {block}: {} vs {}",
                    r.mass_kg,
                    batch.mass_kg
                );
                assert_eq!(r.velocity_m_s.to_bits(), batch.velocity_m_s.to_bits());
                assert_eq!(
                    *decided_at.get_or_insert(*at),
                    *at,
                    "the decision sample does not depend on the block size"
                );
            }
            // The response map decides the moment its features are complete (the window ends
            // 19.3 ms after contact): within 25 ms of the first sample's pre-trigger (1-5 ms).
            let at = decided_at.unwrap() as f64 / t.sample_rate_hz;
            if opts.method != identify::Method::PeakToPeak {
                assert!(at < 0.0275, "decided at {at} s");
            }
        }
    }
}

#[test]
fn the_stream_reports_the_rest_of_the_impact_and_re_arms() {
    let m = map();
    let imp = default_impacts(1, 5)[0];
    let one = measure(
        &m.rig,
        &imp,
        &Measurement {
            duration_s: 0.15,
            force_noise: 0.0,
            acceleration_noise: 0.0,
            ..Measurement::default()
        },
        0,
    )
    .unwrap();
    // The impact cut 60 ms after contact (well past the decision), then 100 ms of baseline, twice.
    let cut =
        (0.06 * one.sample_rate_hz) as usize + one.force_n.iter().position(|&f| f > 1.0).unwrap();
    let mut force = one.force_n[..cut].to_vec();
    force.extend(std::iter::repeat_n(one.force_n[0], 5000)); // the DAQ's baseline level
    let mut twice = force.clone();
    twice.extend_from_slice(&force);
    let accel = vec![0.0; twice.len()];
    let t = TraceInput {
        sample_rate_hz: one.sample_rate_hz,
        force_n: twice,
        piston_acceleration_m_s2: Some(accel),
        initial_gauge_pressure_pa: one.initial_gauge_pressure_pa,
    };
    let (ids, events) = feed(&m, &t, 256, &Options::default());
    let ended = events
        .iter()
        .filter(|e| matches!(e, Event::ImpactEnded { .. }))
        .count();
    assert_eq!(ended, 2, "{events:?}");
    assert_eq!(ids.len(), 2, "re-armed for the second impact: {events:?}");
    // The same impact again, recorded after another length of baseline: the same answer up to
    // the solver's convergence tolerance.
    assert!(
        (ids[0].1.mass_kg - ids[1].1.mass_kg).abs() < 1e-5 * ids[0].1.mass_kg,
        "{} vs {}",
        ids[0].1.mass_kg,
        ids[1].1.mass_kg
    );
}

#[test]
fn the_stream_makes_the_batch_anytime_estimates_and_decision() {
    use identify::anytime::{self, AnytimeOptions, Run};
    use identify::HasReference;
    let m = map();
    let reference = m.reference();
    let mut decided_early = 0;
    for (k, imp) in default_impacts(24, 17).iter().enumerate() {
        let t = measure(&m.rig, imp, &Measurement::default(), k).unwrap();
        let any = AnytimeOptions::default();
        let batch = anytime::identify(&t, &m, &any).unwrap();
        let bd = batch.decision.clone().unwrap();
        let mut s = StreamIdentifier::new(t.sample_rate_hz, m.features, false, 1.0);
        let mut run = Run::new(any);
        let mut path = Vec::new();
        let mut at = None;
        for (i, &f) in t.force_n.iter().enumerate() {
            match s.push(f, 0.0) {
                Event::Estimate { .. } | Event::Ready { .. } => {
                    path.extend(
                        run.advance(
                            &reference,
                            s.force_buffer(),
                            None,
                            t.sample_rate_hz,
                            imp.pressure_pa,
                        )
                        .unwrap(),
                    );
                    if run.decided().is_some() {
                        s.decide_now();
                        at = Some(i + 1);
                        break;
                    }
                }
                _ => {}
            }
        }
        assert_eq!(path, bd.estimates, "impact {k}");
        assert_eq!(run.decided(), Some(bd.rule));
        // Deciding needs no sample after the decision's estimate.
        assert_eq!(at, Some(bd.estimates.last().unwrap().samples), "impact {k}");
        // The batch answer on the samples the stream had is the same decision.
        let prefix = TraceInput {
            force_n: t.force_n[..at.unwrap()].to_vec(),
            piston_acceleration_m_s2: None,
            ..t.clone()
        };
        let again = anytime::identify(&prefix, &m, &any).unwrap();
        // (As JSON: the features not yet known are NaN, which is unequal to itself.)
        assert_eq!(
            serde_json::to_value(&again).unwrap(),
            serde_json::to_value(&batch).unwrap()
        );
        if bd.rule == anytime::StopRule::Tolerance {
            decided_early += 1;
        }
    }
    assert!(
        decided_early >= 12,
        "{decided_early} of 24 decided before the window"
    );
}

/// A short pre-trigger: the stream needs 16 quiet samples to learn its trigger level and
/// decides on the first impact with 0.5, 1 and 3 ms of baseline before contact, with the
/// batch answer on the same samples (the offset and noise then come from fewer samples).
#[test]
fn the_stream_decides_on_the_first_impact_after_a_short_pre_trigger() {
    let m = map();
    let opts = Options::default();
    for (k, imp) in default_impacts(3, 4_242).iter().enumerate() {
        let full = measure(&m.rig, imp, &Measurement::default(), k).unwrap();
        let onset = identify::identify(&full, &m, &opts).unwrap().onset_s;
        for pre_ms in [0.5, 1.0, 3.0] {
            let keep_from = ((onset - pre_ms * 1e-3) * full.sample_rate_hz).max(0.0) as usize;
            let t = TraceInput {
                force_n: full.force_n[keep_from..].to_vec(),
                piston_acceleration_m_s2: full
                    .piston_acceleration_m_s2
                    .as_ref()
                    .map(|a| a[keep_from..].to_vec()),
                ..full.clone()
            };
            let batch = identify::identify(&t, &m, &opts).unwrap();
            let (ids, _) = feed(&m, &t, 500, &opts);
            assert_eq!(
                ids.len(),
                1,
                "impact {k}, {pre_ms} ms pre-trigger: one identification"
            );
            let r = &ids[0].1;
            assert_eq!(r.mass_kg.to_bits(), batch.mass_kg.to_bits(), "{pre_ms} ms");
            assert!(
                (r.mass_kg / imp.mass_kg - 1.0).abs() < 0.1,
                "impact {k}, {pre_ms} ms: {} kg for {} kg",
                r.mass_kg,
                imp.mass_kg
            );
        }
    }
}

#[test]
fn the_stream_makes_the_batch_waveform_estimates_and_decision_with_the_acceleration() {
    use identify::anytime::{self, AnytimeOptions, Estimator, Run};
    use identify::HasReference;
    let m = map();
    let reference = m.reference();
    let any = AnytimeOptions {
        estimator: Estimator::Waveform,
        ..AnytimeOptions::default()
    };
    let mut later = Vec::new();
    for (k, imp) in default_impacts(8, 19).iter().enumerate() {
        let t = measure(&m.rig, imp, &Measurement::default(), k).unwrap();
        let accel = t.piston_acceleration_m_s2.clone().unwrap();
        let batch = anytime::identify(&t, &m, &any).unwrap();
        let bd = batch.decision.clone().unwrap();
        let mut s = StreamIdentifier::new(t.sample_rate_hz, m.features, true, 1.0)
            .with_estimator(Estimator::Waveform);
        let mut run = Run::new(any);
        let mut path = Vec::new();
        let mut at = None;
        for (i, (&f, &a)) in t.force_n.iter().zip(&accel).enumerate() {
            if let Event::Estimate { .. } | Event::Ready { .. } = s.push(f, a) {
                path.extend(
                    run.advance(
                        &reference,
                        s.force_buffer(),
                        s.accel_buffer(),
                        t.sample_rate_hz,
                        imp.pressure_pa,
                    )
                    .unwrap(),
                );
                if run.decided().is_some() {
                    at = Some(i + 1);
                    break;
                }
            }
        }
        // Estimates on the 0.1 ms grid (sparse while far from the rule, every 0.1 ms near it),
        // the same in the stream as in batch, and the decision on the samples delivered by then.
        assert_eq!(path, bd.estimates, "impact {k}");
        assert!(path
            .windows(2)
            .all(|w| (w[1].samples - w[0].samples).is_multiple_of(5)));
        assert!(path.windows(2).any(|w| w[1].samples - w[0].samples > 5));
        assert_eq!(run.decided(), Some(bd.rule));
        assert_eq!(at, Some(bd.estimates.last().unwrap().samples), "impact {k}");
        let prefix = TraceInput {
            force_n: t.force_n[..at.unwrap()].to_vec(),
            piston_acceleration_m_s2: Some(accel[..at.unwrap()].to_vec()),
            ..t.clone()
        };
        let again = anytime::identify(&prefix, &m, &any).unwrap();
        assert_eq!(
            serde_json::to_value(&again).unwrap(),
            serde_json::to_value(&batch).unwrap()
        );
        // Without the acceleration the force alone decides, later (on the whole: an impact's
        // force-only fit may meet the rule on a fluctuation first).
        let force_only = TraceInput {
            piston_acceleration_m_s2: None,
            ..t.clone()
        };
        let f = anytime::identify(&force_only, &m, &any).unwrap();
        let tf = f.decision.unwrap().time_s;
        eprintln!(
            "impact {k}: force alone {:.2} ms, with the acceleration {:.2} ms",
            tf * 1e3,
            bd.time_s * 1e3
        );
        later.push(tf - bd.time_s);
    }
    assert!(
        later.iter().filter(|&&d| d < -1e-4).count() <= 1,
        "{later:?}"
    );
    assert!(later.iter().sum::<f64>() > 0.0, "{later:?}");
}
