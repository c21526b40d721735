//! The whole chain from the command line, as a lab runs it: labelled drop files (CSV and
//! JSON) and a manifest -> `calibrate --build-maps lab` -> `identify --map maps/lab.json`,
//! which then recommends a valve strategy from the lab rig's own strategy map.

use std::process::Command;

use impactometer::rig::Rig;
use impactometer::validation::{self, Measurement};

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_impactometer"))
}

fn lab_rig() -> Rig {
    let mut r = Rig::default();
    r.contact.stiffness_n_m *= 0.75;
    r.contact.damping_n_s_m *= 1.4;
    r.piston_mass_kg *= 0.85;
    r
}

#[test]
fn calibrate_builds_the_lab_maps_and_identify_then_recommends_from_them() {
    let dir = std::env::temp_dir().join(format!("impactometer-calibrate-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(dir.join("drops")).unwrap();
    let truth = lab_rig();
    let meas = Measurement {
        seed: 5,
        duration_s: 0.06,
        ..Measurement::default()
    };
    let drops =
        validation::labelled_drops(&truth, 8, &[100e3, 300e3], (15.0, 50.0), (0.08, 0.4), &meas)
            .unwrap();
    let mut entries = Vec::new();
    for (k, d) in drops.iter().enumerate() {
        // Half as CSV (no time column: the manifest gives the rate), half as JSON.
        let file = if k % 2 == 0 {
            let mut csv = String::from("force_n\n");
            for f in &d.trace.force_n {
                csv.push_str(&format!("{f:.4}\n"));
            }
            let f = format!("drops/drop-{k}.csv");
            std::fs::write(dir.join(&f), csv).unwrap();
            f
        } else {
            let mut t = d.trace.clone();
            t.initial_gauge_pressure_pa = None;
            let f = format!("drops/drop-{k}.json");
            std::fs::write(dir.join(&f), serde_json::to_vec(&t).unwrap()).unwrap();
            f
        };
        entries.push(serde_json::json!({
            "file": file,
            "mass_kg": d.impact.mass_kg,
            "drop_height_m": d.impact.drop_height_m,
            "initial_gauge_pressure_pa": d.trace.initial_gauge_pressure_pa,
            "sample_rate_hz": 50000.0,
        }));
    }
    std::fs::write(
        dir.join("labelled.json"),
        serde_json::to_vec_pretty(&serde_json::json!({ "drops": entries })).unwrap(),
    )
    .unwrap();
    let maps = dir.join("maps");
    let out = bin()
        .arg("calibrate")
        .arg(dir.join("labelled.json"))
        .args([
            "--fit",
            "contact.stiffness_n_m",
            "--fit",
            "contact.damping_n_s_m",
        ])
        .args(["--fit", "piston_mass_kg:0.5:10"])
        .arg("-o")
        .arg(dir.join("lab-rig.json"))
        .arg("--report")
        .arg(dir.join("report.json"))
        .arg("--plot")
        .arg(dir.join("plots"))
        .args(["--build-maps", "lab", "--act-times-ms", "7.5", "--maps-dir"])
        .arg(&maps)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    let fitted: Rig =
        serde_json::from_slice(&std::fs::read(dir.join("lab-rig.json")).unwrap()).unwrap();
    let rel = |a: f64, b: f64| ((a - b) / b).abs();
    assert!(
        rel(fitted.contact.stiffness_n_m, truth.contact.stiffness_n_m) < 0.02,
        "{stderr}"
    );
    assert!(
        rel(fitted.contact.damping_n_s_m, truth.contact.damping_n_s_m) < 0.10,
        "{stderr}"
    );
    assert!(
        rel(fitted.piston_mass_kg, truth.piston_mass_kg) < 0.03,
        "{stderr}"
    );
    let report: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("report.json")).unwrap()).unwrap();
    assert_eq!(report["parameters"].as_array().unwrap().len(), 3);
    assert_eq!(report["parameters"][2]["lower"], 0.5);
    assert_eq!(report["drops"].as_array().unwrap().len(), 8);
    assert!(report["drops"][0]["name"]
        .as_str()
        .unwrap()
        .ends_with("drop-0.csv"));
    // One overlay per drop, with the three curves.
    for k in 0..8 {
        let svg = std::fs::read_to_string(dir.join(format!("plots/drop-{k:02}.svg"))).unwrap();
        assert!(svg.contains("simulated, fitted rig") && svg.contains("measured"));
        assert!(svg.contains("simulated, starting rig"));
    }
    assert!(maps.join("lab.json").exists() && maps.join("strategies/lab.json").exists());
    assert!(maps.join("strategies/lab-act-7_5ms.json").exists());
    // The lab map carries the calibration's covariance and a derivative per fitted field.
    let lab: serde_json::Value =
        serde_json::from_slice(&std::fs::read(maps.join("lab.json")).unwrap()).unwrap();
    let cal = &lab["generation"]["calibration"];
    let paths: Vec<&str> = cal["parameters"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| p["path"].as_str().unwrap())
        .collect();
    let fitted: Vec<&str> = report["parameters"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|p| p["sigma"].is_number())
        .map(|p| p["path"].as_str().unwrap())
        .collect();
    assert_eq!(paths, fitted, "{cal}");
    assert_eq!(cal["correlation"].as_array().unwrap().len(), paths.len());
    let derived: Vec<&str> = lab["parameter_derivatives"]
        .as_array()
        .unwrap()
        .iter()
        .map(|d| d["path"].as_str().unwrap())
        .collect();
    assert_eq!(derived, paths);

    // An unlabelled drop of the lab's rig, identified with the lab map: mass and velocity
    // close, the fit good, and a valve strategy recommended from the lab's strategy map.
    let imp = validation::Impact {
        pressure_pa: 200e3,
        mass_kg: 33.0,
        velocity_m_s: impactometer::rig::velocity_from_drop_height(0.25),
    };
    let t = validation::measure(&truth, &imp, &Measurement::default(), 1).unwrap();
    std::fs::write(dir.join("unknown.json"), serde_json::to_vec(&t).unwrap()).unwrap();
    let out = bin()
        .arg("identify")
        .arg(dir.join("unknown.json"))
        .arg("--map")
        .arg(maps.join("lab.json"))
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert!(rel(v["mass_kg"].as_f64().unwrap(), 33.0) < 0.05, "{v}");
    assert_eq!(v["fit"]["verdict"], "good", "{v}");
    assert!(v["valve_strategy"].is_object(), "{v}");
    // Its budget lists the calibrated rig's term.
    let sources: Vec<&str> = v["budget"]["terms"]
        .as_array()
        .unwrap()
        .iter()
        .map(|t| t["source"].as_str().unwrap())
        .collect();
    assert_eq!(sources, ["noise", "map", "rig"], "{v}");
    assert!(
        !v["warnings"]
            .as_array()
            .unwrap()
            .iter()
            .any(|w| w.as_str().unwrap().contains("strategy map")),
        "{v}"
    );
    // Decided anytime (before 7.5 ms), the valve acts from the lab's 7.5 ms strategy map.
    let out = bin()
        .arg("identify")
        .arg(dir.join("unknown.json"))
        .args(["--decide", "anytime", "--map"])
        .arg(maps.join("lab.json"))
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let decided = v["decision"]["time_s"].as_f64().unwrap();
    let acts = v["valve_strategy"]["act_at_s"].as_f64().unwrap();
    assert!(acts >= decided - 1e-4, "{v}");
    if decided <= 0.0075 {
        assert_eq!(acts, 0.0075, "{v}");
    }
    // The same drop with the reference map is flagged, and the valve stays closed.
    let out = bin()
        .arg("identify")
        .arg(dir.join("unknown.json"))
        .output()
        .unwrap();
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_ne!(v["fit"]["verdict"], "good", "{v}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn map_build_from_scattered_traces_points_to_calibration() {
    let dir = std::env::temp_dir().join(format!("impactometer-scattered-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let drops = validation::labelled_drops(
        &Rig::default(),
        3,
        &[100e3],
        (15.0, 50.0),
        (0.08, 0.4),
        &Measurement::default(),
    )
    .unwrap();
    let set: Vec<serde_json::Value> = drops
        .iter()
        .map(|d| {
            serde_json::json!({"name": d.name, "mass_kg": d.impact.mass_kg, "drop_height_m": d.impact.drop_height_m, "trace": d.trace})
        })
        .collect();
    std::fs::write(dir.join("set.json"), serde_json::to_vec(&set).unwrap()).unwrap();
    let out = bin()
        .args(["map", "build", "--id", "lab", "--from-traces"])
        .arg(dir.join("set.json"))
        .arg("-o")
        .arg(dir.join("lab.json"))
        .output()
        .unwrap();
    assert!(!out.status.success());
    let e = String::from_utf8_lossy(&out.stderr);
    assert!(
        e.contains("do not cover a full grid") && e.contains("impactometer calibrate"),
        "{e}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
