//! The broker entrance: streams over a real MQTT broker (Debian's mosquitto) get the
//! WebSocket's answers, are recorded alike, and survive the broker's restart.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use impactometer::api::mqtt::MqttConfig;
use impactometer::api::{AppState, Config};
use rumqttc::{AsyncClient, Event, MqttOptions, Packet, QoS};
use serde_json::{json, Value};
use tokio::sync::mpsc;

use crate::common::live::{blocks, example, over_ws, start_of};
use crate::common::{mosquitto, mosquitto_installed, mqtt_url, start};

mod tls;

/// A DAQ's client and a subscriber to the service's answers, in one MQTT connection.
struct Daq {
    client: AsyncClient,
    rx: mpsc::UnboundedReceiver<(String, Value)>,
    subscribed: Arc<AtomicU64>,
    prefix: String,
}

static CLIENTS: AtomicU64 = AtomicU64::new(0);

fn options(url: &str, name: &str) -> MqttOptions {
    let c = MqttConfig::parse(url).unwrap();
    let n = CLIENTS.fetch_add(1, Ordering::Relaxed);
    let mut o = MqttOptions::new(
        format!("it-{name}-{}-{n}", std::process::id()),
        c.host,
        c.port,
    );
    o.set_keep_alive(Duration::from_secs(5));
    o.set_max_packet_size(2 << 20, 2 << 20);
    if let Some(u) = c.user {
        o.set_credentials(u, c.password.unwrap_or_default());
    }
    o
}

impl Daq {
    async fn connect(url: &str, prefix: &str) -> Daq {
        let (client, mut events) = AsyncClient::new(options(url, "daq"), 4096);
        let (tx, rx) = mpsc::unbounded_channel();
        let subscribed = Arc::new(AtomicU64::new(0));
        let (c, s, filter) = (
            client.clone(),
            subscribed.clone(),
            format!("{prefix}/out/#"),
        );
        tokio::spawn(async move {
            loop {
                match events.poll().await {
                    Ok(Event::Incoming(Packet::ConnAck(_))) => {
                        c.try_subscribe(filter.clone(), QoS::AtLeastOnce).unwrap();
                    }
                    Ok(Event::Incoming(Packet::SubAck(_))) => {
                        s.fetch_add(1, Ordering::Relaxed);
                    }
                    Ok(Event::Incoming(Packet::Publish(p))) => {
                        let v = serde_json::from_slice(&p.payload).unwrap_or(Value::Null);
                        if tx.send((p.topic, v)).is_err() {
                            return;
                        }
                    }
                    Ok(_) => {}
                    Err(_) => tokio::time::sleep(Duration::from_millis(50)).await,
                }
            }
        });
        let daq = Daq {
            client,
            rx,
            subscribed,
            prefix: prefix.to_string(),
        };
        daq.wait_subscribed(1).await;
        daq
    }

    async fn wait_subscribed(&self, n: u64) {
        for _ in 0..400 {
            if self.subscribed.load(Ordering::Relaxed) >= n {
                return;
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        panic!("no SUBACK from the broker");
    }

    /// Publishes the start message (retained, QoS 1) and waits for the stream's `ready`.
    async fn start(&mut self, id: &str, start: &Value) {
        let topic = format!("{}/in/{id}/start", self.prefix);
        self.client
            .publish(
                topic,
                QoS::AtLeastOnce,
                true,
                start.to_string().into_bytes(),
            )
            .await
            .unwrap();
        let ready = self.until(id, "ready").await;
        assert_eq!(ready.last().unwrap()["type"], "ready");
    }

    /// Publishes `trace` in blocks of 500 samples, JSON or f32.
    async fn samples(&self, id: &str, trace: &Value, binary: bool) {
        let kind = if binary { "f32" } else { "json" };
        let topic = format!("{}/in/{id}/{kind}", self.prefix);
        for b in blocks(trace, 500) {
            let payload = if binary {
                b.iter().flat_map(|v| (*v as f32).to_le_bytes()).collect()
            } else {
                serde_json::to_vec(&b).unwrap()
            };
            self.client
                .publish(topic.clone(), QoS::AtLeastOnce, false, payload)
                .await
                .unwrap();
        }
    }

    /// The stream's messages up to and including the first of `type_` (at most 30 s).
    async fn until(&mut self, id: &str, type_: &str) -> Vec<Value> {
        let base = format!("{}/out/{id}/", self.prefix);
        let mut out = Vec::new();
        loop {
            let (topic, v) = tokio::time::timeout(Duration::from_secs(30), self.rx.recv())
                .await
                .unwrap_or_else(|_| panic!("no {type_} on {base}: {out:?}"))
                .unwrap();
            let Some(t) = topic.strip_prefix(&base) else {
                continue;
            };
            assert_eq!(v["type"].as_str(), Some(t), "the topic names the type: {v}");
            assert_ne!(t, "error", "{v}");
            out.push(v);
            if t == type_ {
                return out;
            }
        }
    }

    /// The next message on the stream's error topic, past the rest of the impact's (at most
    /// 10 s).
    async fn next_error(&mut self, id: &str) -> Value {
        let topic = format!("{}/out/{id}/error", self.prefix);
        loop {
            let (t, v) = tokio::time::timeout(Duration::from_secs(10), self.rx.recv())
                .await
                .unwrap_or_else(|_| panic!("nothing on {topic}"))
                .unwrap();
            if t == topic {
                return v;
            }
        }
    }
}

/// The broker entrance of `state` on `url` under `prefix`.
fn serve_mqtt(state: &Arc<AppState>, url: &str, prefix: &str) {
    serve_config(state, MqttConfig::parse(url).unwrap(), prefix);
}

/// The broker entrance of `state` as `c` says, under `prefix`.
fn serve_config(state: &Arc<AppState>, mut c: MqttConfig, prefix: &str) {
    c.prefix = prefix.to_string();
    c.client_id = format!("it-service-{}", prefix.replace('/', "-"));
    tokio::spawn(impactometer::api::mqtt::run(state.clone(), c));
}

fn prefix(name: &str) -> String {
    format!("it{}/{name}", std::process::id())
}

/// The answers that must agree: the estimates (by sample index), the decision, the command.
fn answers(messages: &[Value]) -> (Vec<Value>, Value, Value) {
    let mut estimates: Vec<Value> = messages
        .iter()
        .filter(|m| m["type"] == "estimate")
        .cloned()
        .collect();
    estimates.sort_by_key(|m| m["sample_index"].as_u64());
    let one = |t: &str| messages.iter().find(|m| m["type"] == t).unwrap().clone();
    (estimates, one("identification"), one("valve_command"))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stream_over_the_broker_gets_the_websockets_answers_and_is_recorded() {
    let Some(url) = mqtt_url() else { return };
    let srv = start(Config::default()).await;
    let dir = std::env::temp_dir().join(format!("impactometer-mqtt-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let records = Arc::new(
        impactometer::record::writer::Records::open(
            impactometer::record::writer::Location::Sqlite(dir.join("impacts.sqlite")),
            Default::default(),
        )
        .unwrap(),
    );
    srv.state.attach_records(records.clone());
    let p = prefix("same");
    serve_mqtt(&srv.state, &url, &p);
    let trace = example();
    let test_id = format!("mqtt-{}", std::process::id());
    let start = start_of(&trace, json!({"stream_id": "rig-7", "test_id": test_id}));
    let ws = over_ws(srv.addr, &start, &trace).await;
    let mut daq = Daq::connect(&url, &p).await;
    for binary in [false, true] {
        daq.start("rig7", &start).await;
        daq.samples("rig7", &trace, binary).await;
        let over_mqtt = daq.until("rig7", "valve_command").await;
        if binary {
            // float32 blocks: the same decision to the float's precision.
            let (_, d, _) = answers(&over_mqtt);
            let (_, w, _) = answers(&ws);
            let (a, b) = (
                &d["identification"]["mass_kg"],
                &w["identification"]["mass_kg"],
            );
            assert!((a.as_f64().unwrap() / b.as_f64().unwrap() - 1.0).abs() < 1e-3);
        } else {
            assert_eq!(
                answers(&over_mqtt),
                answers(&ws),
                "MQTT and WebSocket agree"
            );
        }
    }
    // Each transport's decisions in its own latency histogram.
    let text = srv.state.metrics.render();
    let h = "impactometer_stream_decision_latency_seconds";
    assert!(
        text.contains(&format!("{h}_count{{transport=\"ws\"}} 1\n")),
        "{text}"
    );
    assert!(
        text.contains(&format!("{h}_count{{transport=\"mqtt\"}} 2\n")),
        "{text}"
    );
    // Recorded like every door: the WebSocket's and the broker's, the same answer.
    assert!(records.flush(Duration::from_secs(10)));
    let page = records
        .query(&impactometer::record::Query {
            test_id: Some(test_id.clone()),
            limit: 10,
            ..Default::default()
        })
        .unwrap();
    let mut doors: Vec<&str> = page.iter().map(|s| s.door.as_str()).collect();
    doors.sort();
    assert_eq!(doors, ["mqtt", "mqtt", "stream"]);
    let json_mqtt = page
        .iter()
        .rev()
        .find(|s| s.door.as_str() == "mqtt")
        .unwrap();
    let stream = page.iter().find(|s| s.door.as_str() == "stream").unwrap();
    let (a, b) = (
        records.get(json_mqtt.id, true).unwrap().unwrap(),
        records.get(stream.id, true).unwrap().unwrap(),
    );
    assert_eq!(a.result, b.result);
    // A bad block is answered on the error topic, and the stream waits for a new start.
    let topic = format!("{p}/in/rig7/json");
    daq.client
        .publish(topic, QoS::AtLeastOnce, false, b"[1, \"x\"]".to_vec())
        .await
        .unwrap();
    let e = daq.next_error("rig7").await;
    assert_eq!(e["problem"]["status"], 400, "{e}");
    // A payload over 1 MiB is refused by its size, and the service keeps its connection.
    daq.start("rig7", &start).await;
    let topic = format!("{p}/in/rig7/f32");
    daq.client
        .publish(topic, QoS::AtLeastOnce, false, vec![0u8; (1 << 20) + 8])
        .await
        .unwrap();
    let e = daq.next_error("rig7").await;
    let detail = e["problem"]["detail"].as_str().unwrap();
    assert!(detail.contains("accepted at most 1048576"), "{e}");
    assert_eq!(srv.state.metrics.mqtt_count("connection_errors"), 0);
    let _ = std::fs::remove_dir_all(&dir);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_service_reconnects_after_the_broker_restarts_and_identifies_the_next_impact() {
    if !mosquitto_installed() {
        assert!(
            std::env::var("CI").is_err(),
            "CI must run the broker restart: install Debian's mosquitto (.ci/run does)"
        );
        eprintln!("mosquitto is not installed: the broker restart is skipped");
        return;
    }
    // A broker of its own: the others' tests keep theirs.
    let env = [
        ("MQTTTEST_PORT", crate::common::free_port().to_string()),
        ("MQTTTEST_TLS_PORT", crate::common::free_port().to_string()),
        ("MQTTTEST_MTLS_PORT", crate::common::free_port().to_string()),
        (
            "MQTTTEST_DIR",
            format!("/tmp/impactometer-mqtt-restart-{}", std::process::id()),
        ),
    ];
    let url = mosquitto(&[], &env);
    let srv = start(Config::default()).await;
    let p = prefix("restart");
    serve_mqtt(&srv.state, &url, &p);
    let trace = example();
    let start = start_of(&trace, json!({"stream_id": "rig-9"}));
    let mut daq = Daq::connect(&url, &p).await;
    daq.start("rig9", &start).await;
    // The first half of the trace, then the broker goes away mid-stream.
    let half = trace["force_n"].as_array().unwrap().len() / 2;
    let mut first = trace.clone();
    for k in ["force_n", "piston_acceleration_m_s2"] {
        first[k] = Value::Array(trace[k].as_array().unwrap()[..half].to_vec());
    }
    daq.samples("rig9", &first, true).await;
    let before = daq.until("rig9", "valve_command").await;
    mosquitto(&["restart"], &env);
    let m = &srv.state.metrics;
    for _ in 0..400 {
        if m.mqtt_count("connected") >= 2 && daq.subscribed.load(Ordering::Relaxed) >= 2 {
            break;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    assert!(m.mqtt_count("connection_errors") >= 1, "the loss was seen");
    assert!(m.mqtt_count("connected") >= 2, "the service reconnected");
    daq.wait_subscribed(2).await;
    // The next impact: the DAQ starts its stream again (the broker lost the retained start).
    daq.start("rig9", &start).await;
    daq.samples("rig9", &trace, true).await;
    let after = daq.until("rig9", "valve_command").await;
    assert_eq!(
        answers(&after).2,
        answers(&before).2,
        "the same impact, the same command"
    );
    // The HTTP side is unharmed.
    let r = crate::common::send(srv.addr, "GET", "/healthz", &[], b"").await;
    assert_eq!(r.status, 200);
    mosquitto(&["stop"], &env);
}
