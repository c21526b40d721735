//! One door into the library: the same trace through the CLI, HTTP and the WebSocket stream
//! gets the same identification and the same valve recommendation, bit for bit.
#![cfg(feature = "server")]

mod common;

use common::{send, start};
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
        assert_eq!(
            from_http, from_ws,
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
                d.result,
                from_http,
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
