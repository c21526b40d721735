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

async fn over_the_stream(addr: std::net::SocketAddr, trace: &Value, method: &str) -> Value {
    let url = format!("ws://{addr}/v1/stream");
    let (mut ws, _) = tokio_tungstenite::connect_async(url.as_str())
        .await
        .unwrap();
    ws.send(Message::Text(
        json!({"sample_rate_hz": trace["sample_rate_hz"], "channels": ["force_n", "piston_acceleration_m_s2"],
               "initial_gauge_pressure_pa": trace["initial_gauge_pressure_pa"], "method": method})
            .to_string()
            .into(),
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
    let trace: Value = serde_json::from_slice(&std::fs::read(FIXTURE).unwrap()).unwrap();
    for (method, flag) in [
        ("response_map", "response-map"),
        ("peak_to_peak", "peak-to-peak"),
    ] {
        // CLI.
        let from_cli = cli(&["identify", "--method", flag, FIXTURE]);
        // HTTP.
        let mut body = trace.clone();
        body["method"] = json!(method);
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
        // WebSocket.
        let streamed = over_the_stream(srv.addr, &trace, method).await;
        let mut from_ws = streamed["identification"].clone();
        from_ws["valve_strategy"] = streamed["valve_strategy"].clone();

        assert!(
            from_http["valve_strategy"].is_object(),
            "a recommendation is expected: {from_http}"
        );
        assert_eq!(from_cli, from_http, "CLI and HTTP differ ({method})");
        assert_eq!(from_http, from_ws, "HTTP and WebSocket differ ({method})");
    }
    drop(srv.stop);
}
