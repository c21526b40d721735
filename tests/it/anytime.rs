//! Anytime identification on held-out impacts over the map's range (random mass, height,
//! pressure, pre-trigger and offset; seeded): when it decides, how right it is then, and
//! whether its stated 2-sigma intervals hold the truth.

use impactometer::identify::anytime::{self, AnytimeOptions, StopRule};
use impactometer::maps::MapFile;
use impactometer::validation::{default_impacts, measure, Measurement};

use crate::common::reference as map;

struct Run {
    time_ms: Vec<f64>,
    mass_err: Vec<f64>,
    vel_err: Vec<f64>,
    mass_in: usize,
    vel_in: usize,
    rules: [usize; 4],
    refused: usize,
}

fn run(m: &MapFile, n: usize, noise: f64, seed: u64) -> Run {
    let mut r = Run {
        time_ms: vec![],
        mass_err: vec![],
        vel_err: vec![],
        mass_in: 0,
        vel_in: 0,
        rules: [0; 4],
        refused: 0,
    };
    for (k, imp) in default_impacts(n, seed).iter().enumerate() {
        let meas = Measurement {
            force_noise: noise,
            acceleration_noise: noise,
            seed: seed * 1000 + k as u64,
            ..Measurement::default()
        };
        let t = measure(&m.rig, imp, &meas, k).unwrap();
        // A trace the batch identifier refuses too (3% noise can hide the onset) is counted.
        let Ok(id) = anytime::identify(&t, m, &AnytimeOptions::default()) else {
            assert!(impactometer::identify::identify(&t, m, &Default::default()).is_err());
            r.refused += 1;
            continue;
        };
        let d = id.decision.as_ref().unwrap();
        r.time_ms.push(d.time_s * 1e3);
        r.rules[match d.rule {
            StopRule::Tolerance => 0,
            StopRule::Deadline => 1,
            StopRule::WindowComplete => 2,
            StopRule::TraceEnd => 3,
        }] += 1;
        let em = (id.mass_kg - imp.mass_kg) / imp.mass_kg;
        let ev = (id.velocity_m_s - imp.velocity_m_s) / imp.velocity_m_s;
        r.mass_err.push(em.abs());
        r.vel_err.push(ev.abs());
        if (id.mass_kg - imp.mass_kg).abs() <= 2.0 * id.uncertainty.mass_kg {
            r.mass_in += 1;
        }
        if (id.velocity_m_s - imp.velocity_m_s).abs() <= 2.0 * id.uncertainty.velocity_m_s {
            r.vel_in += 1;
        }
        // The decision's estimate is the answer, and the path ends there.
        let last = d.estimates.last().unwrap();
        assert_eq!(last.mass_kg, id.mass_kg);
        // More bins each time; the window's or the trace's end may decide on no new bin.
        let k = d.estimates.len().saturating_sub(1);
        assert!(d.estimates[..k].windows(2).all(|w| w[1].bins > w[0].bins));
        assert!(k == 0 || d.estimates[k].bins >= d.estimates[k - 1].bins);
        if k > 0 && d.estimates[k].bins == d.estimates[k - 1].bins {
            assert!(matches!(
                d.rule,
                StopRule::WindowComplete | StopRule::TraceEnd
            ));
        }
    }
    r
}

fn median(x: &[f64]) -> f64 {
    let mut v = x.to_vec();
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn mean(x: &[f64]) -> f64 {
    x.iter().sum::<f64>() / x.len() as f64
}

fn worst(x: &[f64]) -> f64 {
    x.iter().copied().fold(0.0, f64::max)
}

#[test]
fn decides_early_and_its_intervals_hold_the_truth() {
    let m = map();
    let n = 150;
    for (noise, seed) in [(0.01, 31u64), (0.03, 32)] {
        let r = run(&m, n, noise, seed);
        let done = r.mass_err.len();
        assert!(r.refused * 100 <= n, "{} refused", r.refused);
        let cm = r.mass_in as f64 / done as f64;
        let cv = r.vel_in as f64 / done as f64;
        eprintln!(
            "noise {noise}: decision median {:.1} ms (max {:.1}); rules tolerance/deadline/window {:?}; mass error mean {:.2}%, worst {:.2}%; velocity mean {:.3}%, worst {:.3}%; 2-sigma coverage mass {:.1}%, velocity {:.1}%; refused {}",
            median(&r.time_ms),
            worst(&r.time_ms),
            r.rules,
            100.0 * mean(&r.mass_err),
            100.0 * worst(&r.mass_err),
            100.0 * mean(&r.vel_err),
            100.0 * worst(&r.vel_err),
            100.0 * cm,
            100.0 * cv,
            r.refused
        );
        assert!(
            (0.90..=0.98).contains(&cm),
            "mass coverage {cm} at noise {noise}"
        );
        assert!(
            (0.90..=0.98).contains(&cv),
            "velocity coverage {cv} at noise {noise}"
        );
        if noise == 0.01 {
            assert!(median(&r.time_ms) <= 10.0, "decision median");
            assert!(mean(&r.mass_err) <= 0.025, "mass mean");
            assert!(worst(&r.mass_err) <= 0.08, "mass worst");
            assert!(mean(&r.vel_err) <= 0.003, "velocity mean");
        }
    }
}

/// The waveform estimator against the Cramér-Rao bound on held-out impacts: prints the
/// figures (the asserted version is below).
#[test]
#[ignore = "figures on demand: cargo test --test it waveform_figures -- --ignored --nocapture"]
fn waveform_figures() {
    use impactometer::identify::anytime::{AnytimeOptions, Estimator};
    use impactometer::study::decision_limit::outcomes;
    let m = map();
    let n: usize = std::env::var("IMPACTS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(40);
    let seed: u64 = std::env::var("SEED")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(25);
    for noise in [0.01, 0.03] {
        for est in [Estimator::Waveform] {
            let rule = AnytimeOptions {
                estimator: est,
                ..AnytimeOptions::default()
            };
            let o = outcomes(&m, n, noise, seed, &rule);
            let ratio: Vec<f64> = o
                .iter()
                .map(|x| x.decision_s / x.bound_s)
                .filter(|x| x.is_finite())
                .collect();
            let me: Vec<f64> = o
                .iter()
                .map(|x| x.mass_error.abs())
                .filter(|x| x.is_finite())
                .collect();
            let ve: Vec<f64> = o
                .iter()
                .map(|x| x.velocity_error.abs())
                .filter(|x| x.is_finite())
                .collect();
            let cm = o.iter().filter(|x| x.mass_covered).count() as f64 / o.len() as f64;
            let cv = o.iter().filter(|x| x.velocity_covered).count() as f64 / o.len() as f64;
            let rb: Vec<f64> = o
                .iter()
                .map(|x| x.decision_s / x.bound_both_s)
                .filter(|x| x.is_finite())
                .collect();
            println!(
                "ratio to the force+acceleration bound: median {:.2}",
                median(&rb)
            );
            for x in o.iter().filter(|_| std::env::var("ROWS").is_ok()) {
                println!(
                    "  bound {:.2} both {:.2} dec {:.2} me {:+.4} ve {:+.5} {} {}",
                    x.bound_s * 1e3,
                    x.bound_both_s * 1e3,
                    x.decision_s * 1e3,
                    x.mass_error,
                    x.velocity_error,
                    x.mass_covered,
                    x.velocity_covered
                );
            }
            println!(
                "{est:?} noise {noise}: {} answers of {}, ratio median {:.2}, mass mean {:.4} worst {:.4}, vel mean {:.5}, coverage {cm:.3} / {cv:.3}",
                me.len(), o.len(), median(&ratio), mean(&me), worst(&me), mean(&ve)
            );
        }
    }
}

/// The waveform estimator on four held-out sets (seeds 4242, 9001, 1234 and 8080; the sigma
/// factor was set on seeds 7 and 25): how its decision compares with the Cramér-Rao bound of
/// the force and the acceleration, how right it is then, and how often its 2-sigma holds the
/// truth (over the 240 impacts of the sets at each noise level).
#[test]
fn the_waveform_estimator_decides_near_the_bound() {
    use impactometer::identify::anytime::Estimator;
    use impactometer::study::decision_limit::outcomes;
    let m = map();
    let rule = AnytimeOptions {
        estimator: Estimator::Waveform,
        ..AnytimeOptions::default()
    };
    // (noise, ratio to the bound at most); measured: ratio 1.24-1.26 at 1%, 1.09-1.15 at 3%;
    // coverage of the four sets 96.3% / 97.1% at 1%, 95.4% / 95.4% at 3% (two sets, 120
    // impacts, left the 90-98% band by sampling alone: 98.3% at 3%).
    for (noise, max_ratio) in [(0.01, 1.5), (0.03, 2.0)] {
        let (mut mass_in, mut vel_in, mut all) = (0, 0, 0);
        for seed in [4242, 9001, 1234, 8080] {
            let o = outcomes(&m, 60, noise, seed, &rule);
            assert_eq!(o.len(), 60);
            assert!(
                o.iter().all(|x| x.decision_s.is_finite()),
                "every impact decided"
            );
            let ratio: Vec<f64> = o.iter().map(|x| x.decision_s / x.bound_both_s).collect();
            let me: Vec<f64> = o.iter().map(|x| x.mass_error.abs()).collect();
            let ve: Vec<f64> = o.iter().map(|x| x.velocity_error.abs()).collect();
            let cm = o.iter().filter(|x| x.mass_covered).count();
            let cv = o.iter().filter(|x| x.velocity_covered).count();
            eprintln!(
                "seed {seed} noise {noise}: ratio {:.2}, mass mean {:.4} worst {:.4}, velocity mean {:.5}, coverage {cm} / {cv} of 60",
                median(&ratio), mean(&me), worst(&me), mean(&ve)
            );
            assert!(median(&ratio) <= max_ratio, "ratio {}", median(&ratio));
            // Never past the window: its last instant is lead + window + 1.5 ms after the
            // trigger.
            assert!(o.iter().all(|x| x.decision_s <= 0.0225));
            assert!(mean(&me) <= 0.025 && worst(&me) <= 0.08, "mass");
            assert!(mean(&ve) <= 0.003, "velocity");
            (mass_in, vel_in, all) = (mass_in + cm, vel_in + cv, all + 60);
        }
        let (cm, cv) = (mass_in as f64 / all as f64, vel_in as f64 / all as f64);
        assert!((0.90..=0.98).contains(&cm), "mass coverage {cm}");
        assert!((0.90..=0.98).contains(&cv), "velocity coverage {cv}");
    }
}

/// The waveform estimator impact by impact (figures on demand): the simulations it ran, the
/// decision's error and stated 2-sigma, the errors in sigmas (z: mass, zv: velocity), and the
/// estimates' path of impact PATHK. SEED, IMPACTS, NOISE, TOL (the mass tolerance), NOACC
/// (force alone) select the set.
#[test]
#[ignore = "figures on demand: SEED=7 cargo test --test it waveform_diagnostics -- --ignored --nocapture"]
fn waveform_diagnostics() {
    use impactometer::identify::anytime::Estimator;
    use impactometer::validation::{default_impacts, measure, Measurement};
    use rayon::prelude::*;
    let m = map();
    let env = |k: &str, d: f64| {
        std::env::var(k)
            .ok()
            .and_then(|s| s.parse().ok())
            .unwrap_or(d)
    };
    let n = env("IMPACTS", 60.0) as usize;
    let seed = env("SEED", 4242.0) as u64;
    let noise = env("NOISE", 0.01);
    let rule = AnytimeOptions {
        estimator: Estimator::Waveform,
        mass_tolerance: env("TOL", 0.04),
        ..AnytimeOptions::default()
    };
    let meas = Measurement {
        force_noise: noise,
        acceleration_noise: noise,
        seed,
        ..Measurement::default()
    };
    let rows: Vec<String> = default_impacts(n, seed)
        .into_par_iter()
        .enumerate()
        .map(|(k, imp)| {
            let mut t = measure(&m.rig, &imp, &meas, k).unwrap();
            if std::env::var("NOACC").is_ok() {
                t.piston_acceleration_m_s2 = None;
            }
            let id = anytime::identify(&t, &m, &rule).unwrap();
            let sims = {
                use impactometer::identify::HasReference;
                let r = m.reference();
                let mut run = anytime::Run::new(rule);
                let a = t.piston_acceleration_m_s2.as_deref();
                let p = t.initial_gauge_pressure_pa.unwrap();
                run.advance(&r, &t.force_n, a, t.sample_rate_hz, p).unwrap();
                run.simulations()
            };
            let d = id.decision.unwrap();
            if std::env::var("PATHK").ok().and_then(|s| s.parse::<usize>().ok()) == Some(k) {
                println!("impact {k}: truth M {} V {}", imp.mass_kg, imp.velocity_m_s);
                for e in &d.estimates {
                    println!(
                        "  n {:4} t {:.3} ms contact {:.2} samples M {:.3} ({:.3}) V {:.4} ({:.4})",
                        e.samples, 1e3 * e.time_s, (e.samples - 1) as f64 - e.time_s * t.sample_rate_hz,
                        e.mass_kg, e.mass_sigma_kg, e.velocity_m_s, e.velocity_sigma_m_s
                    );
                }
            }
            let e = d.estimates.last().unwrap();
            let z = (e.mass_kg - imp.mass_kg) / e.mass_sigma_kg;
            let zv = (e.velocity_m_s - imp.velocity_m_s) / e.velocity_sigma_m_s;
            format!(
                "{k:3} sims {sims:3} M {:5.1} V {:.3} p {:6.0} dec {:5.2} ms n_est {:3} me {:+.4} 2s/M {:.4} z {:+.2} zv {:+.2} {}",
                imp.mass_kg, imp.velocity_m_s, imp.pressure_pa, 1e3 * d.time_s, d.estimates.len(),
                e.mass_kg / imp.mass_kg - 1.0, 2.0 * e.mass_sigma_kg / e.mass_kg, z, zv,
                if z.abs() > 2.0 { "MISS" } else { "" }
            )
        })
        .collect();
    let sims: f64 = rows
        .iter()
        .map(|r| r[9..12].trim().parse::<f64>().unwrap())
        .sum();
    println!("mean simulations {:.1}", sims / n as f64);
    let miss = rows.iter().filter(|r| r.contains("MISS")).count();
    for r in &rows {
        println!("{r}");
    }
    let col = |key: &str| {
        rows.iter()
            .map(|r| {
                let i = r.find(key).unwrap() + key.len();
                r[i..]
                    .split_whitespace()
                    .next()
                    .unwrap()
                    .parse::<f64>()
                    .unwrap()
            })
            .collect::<Vec<f64>>()
    };
    let (z, zv, dec) = (col(" z "), col(" zv "), col(" dec "));
    println!(
        "misses {miss} of {n}; mean z {:+.2} (rms {:.2}), mean zv {:+.2} (rms {:.2}), decision median {:.2} ms",
        mean(&z),
        (z.iter().map(|x| x * x).sum::<f64>() / n as f64).sqrt(),
        mean(&zv),
        (zv.iter().map(|x| x * x).sum::<f64>() / n as f64).sqrt(),
        median(&dec)
    );
}

/// A long trace on which the tolerances are never met decides at the window's end, never
/// past it, and says why, in batch and over the stream (the same decision); a trace that ends
/// inside the window decides on all of it and says that.
#[cfg(feature = "server")]
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_decision_without_the_tolerances_is_the_windows_end_and_says_so() {
    use crate::common::live::{of_type, over_ws, start_of};
    use serde_json::json;
    let m = map();
    let never = AnytimeOptions {
        mass_tolerance: 1e-5,
        velocity_tolerance: 1e-6,
        ..AnytimeOptions::default()
    };
    let cfg = m.features;
    // The window's end: its lead and length after contact, and the extractor's margin.
    let window_end = cfg.lead_s + cfg.window_s + 0.0015 + 2e-4;
    let srv = crate::common::start(impactometer::api::Config::default()).await;
    for (k, imp) in default_impacts(4, 2026).iter().enumerate() {
        let meas = Measurement {
            duration_s: 0.2,
            seed: 77 + k as u64,
            ..Measurement::default()
        };
        let t = measure(&m.rig, imp, &meas, k).unwrap();
        let id = anytime::identify(&t, &m, &never).unwrap();
        let d = id.decision.as_ref().unwrap();
        assert_eq!(d.rule, StopRule::WindowComplete, "impact {k}");
        assert!(
            d.time_s <= window_end,
            "impact {k}: decided at {} s",
            d.time_s
        );
        assert_eq!(d.bins, cfg.bins);
        assert!(
            d.note
                .contains("tolerances were not met by the window's end")
                && d.note.contains("full window"),
            "{}",
            d.note
        );
        // The stream decides the same, on the samples up to then.
        let trace = serde_json::to_value(&t).unwrap();
        let extra = json!({"mass_tolerance": never.mass_tolerance,
            "velocity_tolerance": never.velocity_tolerance});
        let msgs = over_ws(srv.addr, &start_of(&trace, extra), &trace).await;
        let live = &of_type(&msgs, "identification")["identification"];
        assert_eq!(live["decision"]["rule"], "window_complete", "impact {k}");
        assert_eq!(live["decision"]["note"], json!(d.note), "impact {k}");
        assert_eq!(live["decision"]["time_s"], json!(d.time_s), "impact {k}");
        assert_eq!(live["mass_kg"], json!(id.mass_kg), "impact {k}");
        // Cut inside the window: the decision is the trace's end, and the note says so.
        let onset = (id.onset_s * t.sample_rate_hz) as usize;
        let cut = onset + (0.012 * t.sample_rate_hz) as usize;
        let short = impactometer::identify::TraceInput {
            force_n: t.force_n[..cut].to_vec(),
            piston_acceleration_m_s2: t
                .piston_acceleration_m_s2
                .as_ref()
                .map(|a| a[..cut].to_vec()),
            ..t.clone()
        };
        let ds = anytime::identify(&short, &m, &never)
            .unwrap()
            .decision
            .unwrap();
        assert_eq!(ds.rule, StopRule::TraceEnd, "impact {k}");
        assert!(ds.bins < cfg.bins && ds.time_s < 0.0125, "{ds:?}");
        assert!(
            ds.note.contains("before the window completes") && ds.note.contains("whole trace"),
            "{}",
            ds.note
        );
    }
    drop(srv.stop);
}

/// The waveform track of one impact (SEED, NOISE, K; the first MAXN instants) estimate by
/// estimate: the estimates, their reduced chi-square, the simulations so far, the contact
/// instant, and the cost of each channel at the linearisation with its worst sample.
#[test]
#[ignore = "figures on demand: SEED=9001 K=18 cargo test --test it waveform_track_path -- --ignored --nocapture"]
fn waveform_track_path() {
    use impactometer::identify::anytime::{instants_of, Estimator};
    use impactometer::identify::features::trigger_index;
    use impactometer::identify::track::Track;
    use impactometer::validation::{default_impacts, measure, Measurement};
    let m = map();
    let env = |k: &str, d: f64| {
        std::env::var(k)
            .ok()
            .and_then(|s| s.parse().ok())
            .unwrap_or(d)
    };
    let (seed, noise, k) = (
        env("SEED", 9001.0) as u64,
        env("NOISE", 0.01),
        env("K", 0.0) as usize,
    );
    let meas = Measurement {
        force_noise: noise,
        acceleration_noise: noise,
        seed,
        ..Measurement::default()
    };
    let imp = default_impacts(k + 1, seed)[k];
    let t = measure(&m.rig, &imp, &meas, k).unwrap();
    let fs = t.sample_rate_hz;
    let trig = trigger_index(&t.force_n).unwrap();
    let a = t.piston_acceleration_m_s2.as_deref();
    let p = imp.pressure_pa;
    let rm = &m.map;
    let full = (
        (rm.mass.min(), rm.mass.max()),
        (rm.velocity.min(), rm.velocity.max()),
    );
    let (mt, vt) = (imp.mass_kg, imp.velocity_m_s);
    let mut free = Track::new(&m.rig, p, fs, full, &t.force_n, a, trig);
    println!("impact {k}: M {mt:.3} V {vt:.4} p {p:.0}");
    for n in instants_of(Estimator::Waveform, trig, fs, &m.features)
        .into_iter()
        .take(env("MAXN", 60.0) as usize)
    {
        let Some(e) = free.update(&t.force_n, a, n) else {
            continue;
        };
        let res = free.residuals(&t.force_n, a, n);
        let sq = |f: fn(&(f64, f64)) -> f64| res.iter().map(|r| f(r).powi(2)).sum::<f64>();
        let (cf, ca) = (sq(|r| r.0), sq(|r| r.1));
        let worst = (0..res.len())
            .max_by(|&i, &j| {
                let g = |r: &(f64, f64)| r.0.abs().max(r.1.abs());
                g(&res[i]).total_cmp(&g(&res[j]))
            })
            .unwrap_or(0);
        println!(
            "  cost force {cf:.1} accel {ca:.1} over {} samples; worst at {worst}: {:.1} / {:.1}",
            res.len(),
            res.get(worst).map_or(0.0, |r| r.0),
            res.get(worst).map_or(0.0, |r| r.1)
        );
        println!(
            "  n {n:4} M {:7.3} ({:.3}) V {:.4} ({:.5}) chi2 {:8.2} sims {:3} t0 {:.2} samples",
            e.mass_kg,
            e.mass_sigma_kg,
            e.velocity_m_s,
            e.velocity_sigma_m_s,
            e.reduced_chi_square,
            free.simulations,
            e.contact_s * fs
        );
    }
}
