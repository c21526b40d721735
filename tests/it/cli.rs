//! The command line as a lab user calls it.

use std::process::Command;

use crate::common::{free_port, stop, wait_ready};

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_impactometer"))
}

#[test]
fn simulate_prints_channels_under_the_rig_doc_names_and_a_summary() {
    let out = bin()
        .args([
            "simulate",
            "--mass-kg",
            "30",
            "--drop-height-m",
            "0.2",
            "--duration-s",
            "0.05",
        ])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    for name in impactometer::signal::CHANNELS {
        assert_eq!(v[name].as_array().map(|a| a.len()), Some(2501), "{name}");
    }
    assert_eq!(v["sample_rate_hz"], 50_000.0);
    let s = &v["summary"];
    assert!(s["first_peak_force_n"].as_f64().unwrap() > 100.0);
    assert!(s["stage_a_end_s"].as_f64().unwrap() > 0.0);
}

#[test]
fn simulate_csv_has_a_header_and_one_row_per_sample() {
    let out = bin()
        .args([
            "simulate",
            "--mass-kg",
            "10",
            "--velocity-m-s",
            "1.5",
            "--duration-s",
            "0.01",
            "--sample-rate-hz",
            "10000",
            "--format",
            "csv",
            "--noise",
            "0.01",
            "--pretrigger-s",
            "0.002",
        ])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8(out.stdout).unwrap();
    let mut lines = text.lines();
    assert_eq!(
        lines.next().unwrap(),
        impactometer::signal::CHANNELS.join(",")
    );
    let rows: Vec<&str> = lines.collect();
    assert_eq!(rows.len(), 101 + 20);
    assert!(rows[0].starts_with("-0.002"));
}

#[test]
fn invalid_input_names_the_field() {
    let out = bin()
        .args(["simulate", "--mass-kg=-3", "--velocity-m-s", "1"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("impact.mass_kg"), "{err}");

    let dir = std::env::temp_dir().join(format!("impactometer-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let rig = dir.join("rig.json");
    std::fs::write(&rig, r#"{"rod_diameter_m": 0.1}"#).unwrap();
    let out = bin()
        .args(["simulate", "--mass-kg", "3", "--velocity-m-s", "1", "--rig"])
        .arg(&rig)
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("rig.rod_diameter_m"));
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn ratio_map_writes_csv_and_svg() {
    let dir = std::env::temp_dir().join(format!("impactometer-rm-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let prefix = dir.join("map");
    let out = bin()
        .args([
            "ratio-map",
            "--pressure-pa",
            "20000",
            "--mass-kg",
            "10,190,4",
            "--drop-height-m",
            "0.1,1.9,3",
            "--output",
        ])
        .arg(&prefix)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let csv = std::fs::read_to_string(prefix.with_extension("csv")).unwrap();
    assert_eq!(csv.lines().count(), 1 + 12);
    let svg = std::fs::read_to_string(prefix.with_extension("svg")).unwrap();
    assert!(svg.starts_with("<svg"));
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn identify_works_from_anywhere_with_the_embedded_map() {
    let dir = std::env::temp_dir().join(format!("impactometer-id-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let sim = bin()
        .args([
            "simulate",
            "--mass-kg",
            "30",
            "--drop-height-m",
            "0.2",
            "--pressure-pa",
            "150000",
            "--duration-s",
            "0.05",
            "--pretrigger-s",
            "0.003",
        ])
        .output()
        .unwrap();
    assert!(sim.status.success());
    let v: serde_json::Value = serde_json::from_slice(&sim.stdout).unwrap();
    let trace = serde_json::json!({
        "sample_rate_hz": v["sample_rate_hz"],
        "force_n": v["contact_force_n"],
        "piston_acceleration_m_s2": v["piston_acceleration_m_s2"],
        "initial_gauge_pressure_pa": 150000.0,
    });
    let path = dir.join("trace.json");
    std::fs::write(&path, serde_json::to_vec(&trace).unwrap()).unwrap();
    // Run outside the repository: no maps/ folder, so the embedded map is used.
    let out = bin()
        .current_dir(&dir)
        .arg("identify")
        .arg(&path)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let r: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(r["map_id"], "reference");
    assert!(
        (r["mass_kg"].as_f64().unwrap() / 30.0 - 1.0).abs() < 0.02,
        "{r}"
    );
    let out = bin()
        .current_dir(&dir)
        .args(["identify", "--method", "peak-to-peak"])
        .arg(&path)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    std::fs::remove_dir_all(&dir).ok();
}

/// `replay --realtime` paces the shipped example by the clock, reports each message's latency
/// from its triggering sample's due time and a summary, and ends with the server's normal
/// close (issue: "closed: None" before).
#[tokio::test]
async fn replay_in_real_time_reports_latencies_and_closes_normally() {
    let port = free_port();
    let child = std::process::Command::new(env!("CARGO_BIN_EXE_impactometer"))
        .args([
            "serve",
            "--addr",
            &format!("127.0.0.1:{port}"),
            "--record",
            "off",
        ])
        .args([
            "--maps",
            concat!(env!("CARGO_MANIFEST_DIR"), "/maps"),
            "--maps-watch-s",
            "0",
        ])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    wait_ready(([127, 0, 0, 1], port).into()).await;
    let out = bin()
        .args([
            "replay",
            concat!(
                env!("CARGO_MANIFEST_DIR"),
                "/tests/fixtures/trace-30kg-0.2m-150kPa.json"
            ),
        ])
        .args(["--url", &format!("ws://127.0.0.1:{port}/v1/stream")])
        .args(["--realtime", "--binary", "--block-samples", "500"])
        .output()
        .unwrap();
    stop(child);
    let (stdout, stderr) = (
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr),
    );
    assert!(out.status.success(), "{stderr}");
    assert!(stdout.contains("\"type\":\"identification\""), "{stdout}");
    assert!(stdout.contains("ms after its sample)"), "{stdout}");
    assert!(stderr.contains("closed by the server: 1000"), "{stderr}");
    assert!(stderr.contains("53.0 ms of trace"), "{stderr}");
    let summary = stderr
        .lines()
        .find(|l| l.starts_with("latency from the triggering sample's due time"))
        .unwrap_or_else(|| panic!("no latency summary: {stderr}"));
    assert!(
        summary.contains("blocks of 10.00 ms") && summary.contains("p99"),
        "{summary}"
    );
}
