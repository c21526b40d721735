//! Units that cannot be mistaken, through the door: over a fresh seeded set of impacts
//! across the reference map's range, a force in kN sent as N, an acceleration in g sent as
//! m/s^2 (and m/s^2 converted as if in g), a light gate's velocity in mm/s are each refused
//! or warned naming the likely unit, every time; the correct traces never are. One trace
//! also goes through HTTP and the CLI (with `--columns accel=N:g` as the fix); the stream's
//! decision is the door's (`StreamSession::identify` calls `Service::identify_on`).

use std::process::Command;

use impactometer::analysis::impact::Estimate;
use impactometer::analysis::known::Known;
use impactometer::identify::{Method, Options, TraceInput};
use impactometer::rig::GRAVITY_M_S2;
use impactometer::service::{IdentifyOptions, Limits, Service, ServiceError};
use impactometer::validation::{default_impacts, measure, Impact, Measurement};

use crate::common::reference;

const G_N: f64 = 9.806_65;
const ACCEL: &str = "piston_acceleration_m_s2";

fn scaled_accel(t: &TraceInput, k: f64) -> TraceInput {
    TraceInput {
        piston_acceleration_m_s2: t
            .piston_acceleration_m_s2
            .as_ref()
            .map(|a| a.iter().map(|v| v * k).collect()),
        ..t.clone()
    }
}

fn refused(
    r: Result<impactometer::service::IdentifyOutcome, ServiceError>,
    field: &str,
    says: &str,
) -> bool {
    matches!(r, Err(ServiceError::Invalid(e)) if e.field == field && e.message.contains(says))
}

fn mentions_accel(w: &[String]) -> bool {
    w.iter().any(|w| w.contains(ACCEL))
}

/// The seeded set (seed 20_260_423, never used to set a band), corners of the map's range
/// included: every mistake flagged, no correct trace flagged.
#[test]
fn every_unit_mistake_in_a_seeded_set_is_named_and_no_correct_trace_is() {
    let map = reference();
    let service = Service::new(vec![map.clone()], None, Limits::local());
    let mut impacts = default_impacts(80, 20_260_423);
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
    let auto = IdentifyOptions::default();
    let p2p = IdentifyOptions {
        options: Options {
            method: Method::PeakToPeak,
            ..Options::default()
        },
        ..IdentifyOptions::default()
    };
    let (mut flagged, mut false_flags, mut cases) = ([0usize; 4], 0usize, 0usize);
    for (k, imp) in impacts.iter().enumerate() {
        let t = measure(&map.rig, imp, &Measurement::default(), 50 + k).unwrap();
        cases += 1;
        // Correct units: answered, by both methods, with no unit warning.
        for opts in [&auto, &p2p] {
            let out = service
                .identify(&t, opts)
                .unwrap_or_else(|e| panic!("{imp:?}: {e}"));
            if mentions_accel(&out.identification.warnings) {
                false_flags += 1;
            }
        }
        // In g, read as m/s^2: peak-to-peak refuses; the response map warns.
        let g = scaled_accel(&t, 1.0 / G_N);
        let says = "looks like g read as m/s^2";
        let warned = service.identify(&g, &auto).is_ok_and(|o| {
            o.identification
                .warnings
                .iter()
                .any(|w| w.contains(says) && w.contains("state the unit g"))
        });
        if warned && refused(service.identify(&g, &p2p), ACCEL, says) {
            flagged[0] += 1;
        }
        // In m/s^2, converted as if in g.
        let m = scaled_accel(&t, G_N);
        if refused(
            service.identify(&m, &p2p),
            ACCEL,
            "looks like m/s^2 scaled as if in g",
        ) {
            flagged[1] += 1;
        }
        // kN sent as N.
        let kn = TraceInput {
            force_n: t.force_n.iter().map(|f| f / 1e3).collect(),
            ..t.clone()
        };
        if refused(service.identify(&kn, &auto), "force_n", "looks like kN") {
            flagged[2] += 1;
        }
        // A light gate's velocity in mm/s.
        let mm = IdentifyOptions {
            known: Known {
                velocity_m_s: Some(Estimate {
                    value: imp.velocity_m_s * 1e3,
                    sigma: 10.0,
                }),
                mass_kg: None,
            },
            ..IdentifyOptions::default()
        };
        if refused(
            service.identify(&t, &mm),
            "known_velocity_m_s",
            "looks like mm/s",
        ) {
            flagged[3] += 1;
        }
    }
    eprintln!(
        "{cases} impacts: flagged g-in-m/s^2 {}, m/s^2-as-g {}, kN-in-N {}, mm/s-in-m/s {}; correct traces flagged {false_flags} of {}",
        flagged[0],
        flagged[1],
        flagged[2],
        flagged[3],
        2 * cases
    );
    assert_eq!(flagged, [cases; 4]);
    assert_eq!(false_flags, 0);
}

/// The same mistake through HTTP (422 naming g) and the CLI (refused; `--columns accel=N:g`
/// fixes it).
#[cfg(feature = "server")]
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_acceleration_in_g_is_named_at_every_door() {
    use crate::common::{post_json, start};
    use impactometer::api::Config;
    let map = reference();
    let imp = Impact {
        mass_kg: 30.0,
        velocity_m_s: 2.0,
        pressure_pa: 150e3,
    };
    let t = measure(&map.rig, &imp, &Measurement::default(), 7).unwrap();
    let g = scaled_accel(&t, 1.0 / G_N);
    let mut body = serde_json::to_value(&g).unwrap();
    body["method"] = "peak_to_peak".into();
    let srv = start(Config::default()).await;
    let p = post_json(srv.addr, "/v1/identify", &body)
        .await
        .problem(422, "/problems/invalid-field");
    assert!(p.to_string().contains("looks like g read as m/s^2"), "{p}");
    drop(srv.stop);

    let dir = std::env::temp_dir().join(format!("impactometer-g-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("drop.csv");
    let mut csv = String::from("time (s),force (N),accel (m/s^2)\n");
    let a = g.piston_acceleration_m_s2.as_ref().unwrap();
    for (i, (f, a)) in g.force_n.iter().zip(a).enumerate() {
        csv.push_str(&format!(
            "{:.7},{f:.4},{a:.6}\n",
            i as f64 / g.sample_rate_hz
        ));
    }
    std::fs::write(&file, csv).unwrap();
    let run = |columns: &str| {
        Command::new(env!("CARGO_BIN_EXE_impactometer"))
            .args([
                "identify",
                file.to_str().unwrap(),
                "--method",
                "peak-to-peak",
            ])
            .args(["--columns", columns])
            .output()
            .unwrap()
    };
    let out = run("time=1,force=2:N,accel=3:m/s^2");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("looks like g read as m/s^2"),
        "{err}"
    );
    let out = run("time=1,force=2:N,accel=3:g");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let mass = v["mass_kg"].as_f64().unwrap();
    // The answer of the trace in m/s^2 (peak-to-peak's own error aside).
    let service = Service::new(vec![map.clone()], None, Limits::local());
    let p2p = IdentifyOptions {
        options: Options {
            method: Method::PeakToPeak,
            ..Options::default()
        },
        ..IdentifyOptions::default()
    };
    let want = service.identify(&t, &p2p).unwrap().identification.mass_kg;
    assert!((mass - want).abs() < 1e-3 * want, "{mass} {want}");
    std::fs::remove_dir_all(&dir).ok();
}
