//! One door into the library: the same trace through the CLI, HTTP and the WebSocket stream
//! gets the same identification and the same valve recommendation, bit for bit.

use crate::common::{send, start};
use futures_util::{SinkExt, StreamExt};
use impactometer::api::Config;
use serde_json::{json, Value};
use tokio_tungstenite::tungstenite::Message;

const FIXTURE: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/tests/fixtures/trace-30kg-0.2m-150kPa.json"
);

fn cli(args: &[&str]) -> Value {
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_impactometer"))
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .args(args)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

async fn over_the_stream(
    addr: std::net::SocketAddr,
    trace: &Value,
    method: &str,
    decide: Option<&str>,
    test_id: &str,
) -> Value {
    let url = format!("ws://{addr}/v1/stream");
    let (mut ws, _) = tokio_tungstenite::connect_async(url.as_str())
        .await
        .unwrap();
    ws.send(Message::Text(
        {
            let mut start = json!({"sample_rate_hz": trace["sample_rate_hz"], "channels": ["force_n", "piston_acceleration_m_s2"],
               "initial_gauge_pressure_pa": trace["initial_gauge_pressure_pa"], "method": method, "test_id": test_id});
            if let Some(d) = decide {
                start["decide"] = json!(d);
            }
            start.to_string().into()
        },
    ))
    .await
    .unwrap();
    let ready: Value =
        serde_json::from_str(ws.next().await.unwrap().unwrap().to_text().unwrap()).unwrap();
    assert_eq!(ready["type"], "ready", "{ready}");
    let f = trace["force_n"].as_array().unwrap();
    let a = trace["piston_acceleration_m_s2"].as_array().unwrap();
    let mut block = Vec::new();
    for (x, y) in f.iter().zip(a) {
        block.push(x.clone());
        block.push(y.clone());
        if block.len() == 500 {
            ws.send(Message::Text(
                Value::Array(std::mem::take(&mut block)).to_string().into(),
            ))
            .await
            .unwrap();
        }
    }
    ws.send(Message::Text(Value::Array(block).to_string().into()))
        .await
        .unwrap();
    loop {
        let m = ws.next().await.expect("a message").unwrap();
        let v: Value = serde_json::from_str(m.to_text().unwrap()).unwrap();
        match v["type"].as_str() {
            Some("identification") => return v,
            Some("not_identified") => panic!("{v}"),
            _ => continue,
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn one_trace_gets_one_answer_through_every_door() {
    let srv = start(Config::default()).await;
    // Every door records into one record (the CLI when asked to): the same record each time.
    let dir = std::env::temp_dir().join(format!("impactometer-doors-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let db = dir.join("impacts.sqlite");
    let records = std::sync::Arc::new(
        impactometer::record::writer::Records::open(
            impactometer::record::writer::Location::Sqlite(db.clone()),
            Default::default(),
        )
        .unwrap(),
    );
    srv.state.attach_records(records.clone());
    let trace: Value = serde_json::from_slice(&std::fs::read(FIXTURE).unwrap()).unwrap();
    // The stream decides anytime by default with the response map (window with
    // peak-to-peak); the CLI and HTTP are asked for the same, and for the window decision.
    for (method, flag, decide) in [
        ("response_map", "response-map", "anytime"),
        ("response_map", "response-map", "window"),
        ("peak_to_peak", "peak-to-peak", "window"),
    ] {
        // CLI.
        let test_id = format!("{method}-{decide}");
        let from_cli = cli(&[
            "identify",
            "--method",
            flag,
            "--decide",
            decide,
            FIXTURE,
            "--record",
            db.to_str().unwrap(),
            "--test-id",
            &test_id,
        ]);
        // HTTP.
        let mut body = trace.clone();
        body["method"] = json!(method);
        body["decide"] = json!(decide);
        body["test_id"] = json!(test_id);
        let r = send(
            srv.addr,
            "POST",
            "/v1/identify",
            &[("Content-Type", "application/json")],
            &serde_json::to_vec(&body).unwrap(),
        )
        .await;
        assert_eq!(r.status, 200, "{}", String::from_utf8_lossy(&r.body));
        let mut from_http = r.json();
        from_http.as_object_mut().unwrap().remove("compute_time_us");
        // WebSocket: the default for the method, or the window when asked.
        let streamed = over_the_stream(
            srv.addr,
            &trace,
            method,
            (method == "response_map" && decide == "window").then_some("window"),
            &test_id,
        )
        .await;
        let mut from_ws = streamed["identification"].clone();
        from_ws["valve_strategy"] = streamed["valve_strategy"].clone();

        assert!(
            from_http["valve_strategy"].is_object(),
            "a recommendation is expected: {from_http}"
        );
        assert_eq!(
            from_http["decision"].is_object(),
            decide == "anytime",
            "{from_http}"
        );
        assert_eq!(
            from_cli, from_http,
            "CLI and HTTP differ ({method}, {decide})"
        );
        // A whole trace carries the impact analysis; the stream decides before the contact
        // ends and analyses only when asked: the rest is the same.
        assert!(
            from_http["analysis"]["peak_force_n"]["value"]
                .as_f64()
                .unwrap()
                > 0.0
        );
        let mut without_analysis = from_http.clone();
        without_analysis.as_object_mut().unwrap().remove("analysis");
        assert_eq!(
            without_analysis, from_ws,
            "HTTP and WebSocket differ ({method}, {decide})"
        );
        // The record holds the same answer from each door, with the maps it used.
        assert!(records.flush(std::time::Duration::from_secs(10)));
        let page = records
            .query(&impactometer::record::Query {
                test_id: Some(test_id.clone()),
                limit: 10,
                ..Default::default()
            })
            .unwrap();
        let mut doors: Vec<&str> = page.iter().map(|s| s.door.as_str()).collect();
        doors.sort();
        assert_eq!(doors, ["cli", "http", "stream"], "{test_id}");
        for s in &page {
            let d = records.get(s.id, true).unwrap().unwrap();
            assert_eq!(
                &d.result,
                if s.door.as_str() == "stream" {
                    &without_analysis
                } else {
                    &from_http
                },
                "{test_id}: the {} record",
                s.door.as_str()
            );
            assert_eq!(
                s.map_checksum,
                srv.state.service.map(None).unwrap().checksum
            );
            assert_eq!(s.strategy_map_id, page[0].strategy_map_id);
            assert!(s.strategy_map_id.is_some());
            assert_eq!(
                s.decision_rule == "window",
                decide == "window" || method == "peak_to_peak"
            );
            assert_eq!(d.stream_sample_index.is_some(), s.door.as_str() == "stream");
            assert!(d.trace.is_some());
        }
    }
    records.close();
    std::fs::remove_dir_all(&dir).ok();
    drop(srv.stop);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn anytime_settings_are_checked_at_every_door() {
    let srv = start(Config::default()).await;
    let trace: Value = serde_json::from_slice(&std::fs::read(FIXTURE).unwrap()).unwrap();
    for (extra, field) in [
        (
            json!({"decide": "window", "mass_tolerance": 0.02}),
            "decide",
        ),
        (json!({"mass_tolerance": 0.0}), "mass_tolerance"),
        (json!({"deadline_s": -1.0}), "deadline_s"),
        (
            json!({"decide": "anytime", "method": "peak_to_peak"}),
            "decide",
        ),
        (
            json!({"decide": "anytime", "feature_set": "peaks"}),
            "decide",
        ),
    ] {
        let mut body = trace.clone();
        for (k, v) in extra.as_object().unwrap() {
            body[k] = v.clone();
        }
        let r = send(
            srv.addr,
            "POST",
            "/v1/identify",
            &[("Content-Type", "application/json")],
            &serde_json::to_vec(&body).unwrap(),
        )
        .await;
        let p = r.problem(422, "/problems/invalid-field");
        assert_eq!(p["field"], field, "{extra}: {p}");
    }
    // A tolerance alone asks for the anytime decision; a deadline fires its own rule.
    let mut body = trace.clone();
    body["deadline_s"] = json!(0.0035);
    body["mass_tolerance"] = json!(0.001);
    let r = send(
        srv.addr,
        "POST",
        "/v1/identify",
        &[("Content-Type", "application/json")],
        &serde_json::to_vec(&body).unwrap(),
    )
    .await;
    assert_eq!(r.status, 200, "{}", String::from_utf8_lossy(&r.body));
    let v = r.json();
    assert_eq!(v["decision"]["rule"], "deadline", "{v}");
    assert!(v["decision"]["time_s"].as_f64().unwrap() >= 0.0035);
    // The CLI names the flag.
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_impactometer"))
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .args([
            "identify",
            "--decide",
            "window",
            "--mass-tolerance",
            "0.02",
            FIXTURE,
        ])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("--decide"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    drop(srv.stop);
}

/// A lab rig (a stiffer, more damped bumper than the reference) and a small map of it around
/// the lab's drops: a trace of this rig does not fit the reference map, and fits this one.
fn lab_rig() -> impactometer::rig::Rig {
    let mut rig = impactometer::rig::Rig::default();
    rig.contact.stiffness_n_m *= 1.6;
    rig.contact.damping_n_s_m *= 1.5;
    rig
}

fn lab_map() -> impactometer::maps::MapFile {
    use impactometer::maps::{self, Range, SimulationSpec};
    use impactometer::rig::velocity_from_drop_height as v;
    let rig = lab_rig();
    let spec = SimulationSpec {
        pressure_nodes_pa: vec![100_000.0, 150_000.0, 200_000.0],
        mass_kg: Range {
            min: 20.0,
            max: 40.0,
            count: 5,
        },
        velocity_m_s: Range {
            min: v(0.1),
            max: v(0.3),
            count: 5,
        },
        ..SimulationSpec::reference(&rig)
    };
    maps::build_from_simulation(
        "lab",
        "a small map of a stiffer bumper",
        &rig,
        &impactometer::identify::features::FeatureConfig::default(),
        &spec,
        || {},
    )
    .unwrap()
}

/// The trace as a CSV body (`force_n`, `piston_acceleration_m_s2`; the rate in the query):
/// Rust prints the shortest text that reads back as the same f64, so nothing is rounded.
fn csv_of(t: &Value) -> String {
    let f = t["force_n"].as_array().unwrap();
    let a = t["piston_acceleration_m_s2"].as_array().unwrap();
    let mut s = String::from("force_n,piston_acceleration_m_s2\n");
    for (x, y) in f.iter().zip(a) {
        s.push_str(&format!(
            "{},{}\n",
            x.as_f64().unwrap(),
            y.as_f64().unwrap()
        ));
    }
    s
}

async fn http(addr: std::net::SocketAddr, path: &str, ct: &str, body: &[u8]) -> Value {
    let r = send(addr, "POST", path, &[("Content-Type", ct)], body).await;
    assert_eq!(
        r.status,
        200,
        "{path}: {}",
        String::from_utf8_lossy(&r.body)
    );
    let mut v = r.json();
    v.as_object_mut().unwrap().remove("compute_time_us");
    v
}

/// Every door, one answer: a trace that fits the default map and one that does not (a second
/// map that fits it is loaded), each decided at the window and anytime, through the CLI (a
/// JSON file and a CSV file, the same maps folder), HTTP (the options in the JSON body, in the
/// query of a JSON body, in the query of a CSV body) and the stream: the same identification,
/// warnings and recommendation, byte for byte. The shipped UFF file likewise through the CLI,
/// HTTP and, as the samples it holds, the stream.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn fitting_and_misfitting_traces_get_one_answer_through_every_door() {
    use impactometer::study::identification::{measure, Impact, Measurement};
    let dir = std::env::temp_dir().join(format!("impactometer-doors-fit-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(dir.join("strategies")).unwrap();
    let lab = lab_map();
    std::fs::write(dir.join("lab.json"), lab.to_bytes().unwrap()).unwrap();
    std::fs::copy(
        concat!(env!("CARGO_MANIFEST_DIR"), "/maps/reference.json"),
        dir.join("reference.json"),
    )
    .unwrap();
    for e in std::fs::read_dir(concat!(env!("CARGO_MANIFEST_DIR"), "/maps/strategies")).unwrap() {
        let p = e.unwrap().path();
        std::fs::copy(&p, dir.join("strategies").join(p.file_name().unwrap())).unwrap();
    }
    let srv =
        crate::common::start_with(vec![crate::common::reference(), lab], Config::default()).await;

    let fitting: Value = serde_json::from_slice(&std::fs::read(FIXTURE).unwrap()).unwrap();
    let lab_drop = measure(
        &lab_rig(),
        &Impact {
            pressure_pa: 150_000.0,
            mass_kg: 30.0,
            velocity_m_s: impactometer::rig::velocity_from_drop_height(0.2),
        },
        &Measurement {
            force_noise: 0.01,
            acceleration_noise: 0.01,
            seed: 7,
            ..Measurement::default()
        },
        3,
    )
    .unwrap();
    let misfitting = serde_json::to_value(&lab_drop).unwrap();
    let uff = std::fs::read(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/fixtures/trace-30kg-0.2m-150kPa.uff"
    ))
    .unwrap();
    let from_uff = serde_json::to_value(
        impactometer::ingest::uff(&uff, fitting["initial_gauge_pressure_pa"].as_f64()).unwrap(),
    )
    .unwrap();
    let maps = dir.to_str().unwrap().to_string();
    let traces = dir.join("traces");
    std::fs::create_dir_all(&traces).unwrap();
    for (name, trace) in [
        ("fits", &fitting),
        ("does-not-fit", &misfitting),
        ("uff", &from_uff),
    ] {
        let file = traces.join(format!("{name}.json"));
        std::fs::write(&file, serde_json::to_vec(trace).unwrap()).unwrap();
        let csv_file = traces.join(format!("{name}.csv"));
        std::fs::write(&csv_file, csv_of(trace)).unwrap();
        let rate = trace["sample_rate_hz"].as_f64().unwrap();
        let pressure = trace["initial_gauge_pressure_pa"].as_f64().unwrap();
        for decide in ["window", "anytime"] {
            let mut answers: Vec<(String, Value)> = Vec::new();
            let cli_args = |f: &str| -> Vec<String> {
                ["identify", "--maps", &maps, "--decide", decide, f]
                    .iter()
                    .map(|s| s.to_string())
                    .collect()
            };
            let args = cli_args(file.to_str().unwrap());
            answers.push((
                "CLI, JSON file".into(),
                cli(&args.iter().map(String::as_str).collect::<Vec<_>>()),
            ));
            let mut args = cli_args(csv_file.to_str().unwrap());
            args.extend([
                "--sample-rate-hz".into(),
                rate.to_string(),
                "--pressure-pa".into(),
                pressure.to_string(),
            ]);
            answers.push((
                "CLI, CSV file".into(),
                cli(&args.iter().map(String::as_str).collect::<Vec<_>>()),
            ));
            let mut body = trace.clone();
            body["decide"] = json!(decide);
            answers.push((
                "HTTP, options in the JSON body".into(),
                http(
                    srv.addr,
                    "/v1/identify",
                    "application/json",
                    &serde_json::to_vec(&body).unwrap(),
                )
                .await,
            ));
            answers.push((
                "HTTP, options in the query of a JSON body".into(),
                http(
                    srv.addr,
                    &format!("/v1/identify?decide={decide}"),
                    "application/json",
                    &serde_json::to_vec(trace).unwrap(),
                )
                .await,
            ));
            answers.push((
                "HTTP, CSV body".into(),
                http(
                    srv.addr,
                    &format!("/v1/identify?decide={decide}&sample_rate_hz={rate}&initial_gauge_pressure_pa={pressure}"),
                    "text/csv",
                    csv_of(trace).as_bytes(),
                )
                .await,
            ));
            if name == "uff" {
                let uff_file = concat!(
                    env!("CARGO_MANIFEST_DIR"),
                    "/tests/fixtures/trace-30kg-0.2m-150kPa.uff"
                );
                let mut args = cli_args(uff_file);
                args.extend(["--pressure-pa".into(), pressure.to_string()]);
                answers.push((
                    "CLI, UFF file".into(),
                    cli(&args.iter().map(String::as_str).collect::<Vec<_>>()),
                ));
                answers.push((
                    "HTTP, UFF body".into(),
                    http(
                        srv.addr,
                        &format!(
                            "/v1/identify?decide={decide}&initial_gauge_pressure_pa={pressure}"
                        ),
                        "application/x-uff",
                        &uff,
                    )
                    .await,
                ));
            }
            let streamed = over_the_stream(srv.addr, trace, "auto", Some(decide), name).await;
            let mut from_ws = streamed["identification"].clone();
            from_ws["valve_strategy"] = streamed["valve_strategy"].clone();
            answers.push(("the stream".into(), from_ws));

            let (first_door, first) = &answers[0];
            let warnings = first["warnings"].to_string();
            assert_eq!(
                first["decision"].is_object(),
                decide == "anytime",
                "{name} {decide}: {first}"
            );
            if name == "does-not-fit" {
                assert_eq!(first["fit"]["verdict"], "mismatch", "{first}");
                assert!(warnings.contains("map 'lab' fits this trace"), "{warnings}");
                assert_eq!(first["valve_strategy"]["strategy"], "closed", "{first}");
            } else {
                assert_ne!(first["fit"]["verdict"], "mismatch", "{first}");
            }
            assert!(
                first["analysis"]["absorbed_energy_j"].is_object(),
                "{first}"
            );
            let mut without_analysis = first.clone();
            without_analysis.as_object_mut().unwrap().remove("analysis");
            for (door, answer) in &answers[1..] {
                // The stream analyses only when asked (it decides before the contact ends).
                let expected = if door == "the stream" {
                    &without_analysis
                } else {
                    first
                };
                assert_eq!(
                    answer.to_string(),
                    expected.to_string(),
                    "{name}, {decide}: {door} differs from {first_door}"
                );
            }
        }
    }
    std::fs::remove_dir_all(&dir).ok();
    drop(srv.stop);
}

/// A query option on a JSON body is applied, never dropped: an unknown map in the query is
/// refused as in the body; the same option given twice with different values is refused,
/// naming it; a UFF-only option on a JSON body is refused.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn query_options_on_a_json_body_are_applied_or_refused() {
    let srv = start(Config::default()).await;
    let trace = std::fs::read(FIXTURE).unwrap();
    let post = |path: String, body: Vec<u8>| async move {
        send(
            srv.addr,
            "POST",
            &path,
            &[("Content-Type", "application/json")],
            &body,
        )
        .await
    };
    let r = post("/v1/identify?map_id=doesnotexist".into(), trace.clone()).await;
    assert_eq!(r.status, 422, "{}", String::from_utf8_lossy(&r.body));
    assert!(String::from_utf8_lossy(&r.body).contains("doesnotexist"));
    let mut body: Value = serde_json::from_slice(&trace).unwrap();
    body["decide"] = json!("window");
    let r = post(
        "/v1/identify?decide=anytime".into(),
        serde_json::to_vec(&body).unwrap(),
    )
    .await;
    let p = r.problem(422, "/problems/invalid-field");
    assert_eq!(p["field"], "decide", "{p}");
    let r = post("/v1/identify?force_units=kN".into(), trace.clone()).await;
    let p = r.problem(422, "/problems/invalid-field");
    assert_eq!(p["field"], "force_units", "{p}");
    let r = post("/v1/identify?colour=red".into(), trace.clone()).await;
    assert_eq!(r.status, 422, "{}", String::from_utf8_lossy(&r.body));
    let r = post("/v1/identify?decide=anytime".into(), trace.clone()).await;
    assert_eq!(r.status, 200);
    assert!(
        r.json()["decision"].is_object(),
        "the query's decide is applied"
    );
    drop(srv.stop);
}

/// The lab's own files, written by independent writers (npTDMS, scipy.io.savemat, asammdf,
/// pyisomme; `scripts/make_lab_format_fixtures.py`) and a CSV exported with units, a preamble,
/// semicolons and decimal commas: through the CLI and HTTP the same answer, byte for byte,
/// and the JSON trace's mass and velocity to 1e-9.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn lab_files_of_every_format_get_the_json_traces_answer_through_every_door() {
    let srv = start(Config::default()).await;
    let lab = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/lab");
    let json = cli(&["identify", FIXTURE]);
    let pressure = "150000";
    // The MDF4 files hold the force twice (calibrated and raw): the channel is named.
    let files: [(&str, Option<&str>, Option<&str>); 8] = [
        ("trace-30kg-0.2m-150kPa-lab.csv", Some("text/csv"), None),
        (
            "trace-30kg-0.2m-150kPa.tdms",
            Some("application/x-tdms"),
            None,
        ),
        (
            "trace-30kg-0.2m-150kPa-v5.mat",
            Some("application/x-matlab-data"),
            None,
        ),
        (
            "trace-30kg-0.2m-150kPa-v7.mat",
            Some("application/octet-stream"),
            None,
        ),
        (
            "trace-30kg-0.2m-150kPa.mf4",
            Some("application/x-mdf"),
            Some("Force"),
        ),
        (
            "trace-30kg-0.2m-150kPa-dz.mf4",
            Some("application/x-mdf"),
            Some("Force"),
        ),
        (
            "trace-30kg-0.2m-150kPa-dzt.mf4",
            Some("application/octet-stream"),
            Some("Force"),
        ),
        ("mme", None, None),
    ];
    for (name, ct, channel) in files {
        let path = format!("{lab}/{name}");
        let mut args = vec!["identify", &path, "--pressure-pa", pressure];
        if let Some(c) = channel {
            args.extend(["--force-channel", c]);
        }
        let from_cli = cli(&args);
        for k in ["mass_kg", "velocity_m_s"] {
            let (a, b) = (from_cli[k].as_f64().unwrap(), json[k].as_f64().unwrap());
            assert!(
                (a / b - 1.0).abs() < 1e-9,
                "{name}: {k} {a} against the JSON trace's {b}"
            );
        }
        if let Some(ct) = ct {
            let from_http = http(
                srv.addr,
                &format!(
                    "/v1/identify?initial_gauge_pressure_pa={pressure}{}",
                    channel
                        .map(|c| format!("&force_channel={c}"))
                        .unwrap_or_default()
                ),
                ct,
                &std::fs::read(&path).unwrap(),
            )
            .await;
            assert_eq!(
                from_http.to_string(),
                from_cli.to_string(),
                "{name}: HTTP ({ct}) and the CLI differ"
            );
            // What the page draws: the samples `POST /v1/read` returns are the JSON trace's.
            let read = http(
                srv.addr,
                &format!(
                    "/v1/read?initial_gauge_pressure_pa={pressure}{}",
                    channel
                        .map(|c| format!("&force_channel={c}"))
                        .unwrap_or_default()
                ),
                ct,
                &std::fs::read(&path).unwrap(),
            )
            .await;
            assert_same_samples(name, &read);
        }
    }
    drop(srv.stop);
}

/// The samples of `POST /v1/read` against the JSON trace's (accelerations stored as f32
/// in some files).
fn assert_same_samples(name: &str, read: &Value) {
    let want: Value = serde_json::from_slice(&std::fs::read(FIXTURE).unwrap()).unwrap();
    assert_eq!(read["sample_rate_hz"], want["sample_rate_hz"], "{name}");
    assert_eq!(
        read["initial_gauge_pressure_pa"].as_f64(),
        Some(150e3),
        "{name}"
    );
    for (k, tol) in [("force_n", 1e-12), ("piston_acceleration_m_s2", 1e-6)] {
        let (a, b) = (read[k].as_array().unwrap(), want[k].as_array().unwrap());
        assert_eq!(a.len(), b.len(), "{name}: {k}");
        for (x, y) in a.iter().zip(b) {
            let (x, y) = (x.as_f64().unwrap(), y.as_f64().unwrap());
            assert!(
                (x - y).abs() <= tol * (1.0 + y.abs()),
                "{name}: {k} {x} {y}"
            );
        }
    }
    assert!(
        read["channels"].as_array().unwrap().len() >= 2,
        "{name}: {read}"
    );
}

/// `estimator` through the HTTP door: `waveform` in the query or the body gives the library's
/// decision; a value that is not one is refused naming the field and the accepted values, in
/// the query and in the body; the query and the body disagreeing is refused.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_estimator_is_taken_and_checked_at_the_http_door() {
    use impactometer::identify::anytime::{self, AnytimeOptions, Estimator};
    let srv = start(Config::default()).await;
    let bytes = std::fs::read(FIXTURE).unwrap();
    let trace: Value = serde_json::from_slice(&bytes).unwrap();
    let input: impactometer::identify::TraceInput = serde_json::from_slice(&bytes).unwrap();
    let lib = anytime::identify(
        &input,
        &crate::common::reference(),
        &AnytimeOptions {
            estimator: Estimator::Waveform,
            ..AnytimeOptions::default()
        },
    )
    .unwrap();
    let want = serde_json::to_value(lib.decision.as_ref().unwrap()).unwrap();
    let post = |path: &'static str, body: Value| {
        let addr = srv.addr;
        async move {
            send(
                addr,
                "POST",
                path,
                &[("Content-Type", "application/json")],
                &serde_json::to_vec(&body).unwrap(),
            )
            .await
        }
    };
    let mut with_body = trace.clone();
    with_body["estimator"] = json!("waveform");
    for r in [
        post("/v1/identify?estimator=waveform", trace.clone()).await,
        post("/v1/identify", with_body.clone()).await,
        post("/v1/identify?estimator=waveform", with_body.clone()).await,
    ] {
        assert_eq!(r.status, 200, "{}", String::from_utf8_lossy(&r.body));
        let v = r.json();
        assert_eq!(v["decision"], want);
        assert_eq!(v["mass_kg"].as_f64(), Some(lib.mass_kg));
        assert_eq!(v["velocity_m_s"].as_f64(), Some(lib.velocity_m_s));
        assert_eq!(v["decision_time_s"].as_f64(), Some(lib.decision_time_s));
    }
    // The waveform estimator decides differently from the bins one on this trace.
    let bins = post("/v1/identify?estimator=bins", trace.clone())
        .await
        .json();
    assert_ne!(bins["decision"]["estimates"], want["estimates"]);
    // Not an estimator: in the query, then in the body.
    let mut foo = trace.clone();
    foo["estimator"] = json!("foo");
    for r in [
        post("/v1/identify?estimator=foo", trace.clone()).await,
        post("/v1/identify", foo).await,
    ] {
        assert_eq!(r.status, 422, "{}", String::from_utf8_lossy(&r.body));
        assert_eq!(r.header("content-type"), Some("application/problem+json"));
        let p = r.json();
        assert_eq!(p["field"], "estimator", "{p}");
        let text = p["detail"].as_str().unwrap();
        assert!(
            text.contains("foo") && text.contains("`bins`") && text.contains("`waveform`"),
            "{p}"
        );
        // The field is named once, in front.
        assert!(
            text.starts_with("estimator: ") && !text.contains("estimator: estimator"),
            "{p}"
        );
    }
    // The query and the body disagreeing.
    let r = post("/v1/identify?estimator=bins", with_body).await;
    let p = r.problem(422, "/problems/invalid-field");
    assert_eq!(p["field"], "estimator", "{p}");
    drop(srv.stop);
}
