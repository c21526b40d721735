//! The broker entrance over TLS (mqtts): the test broker's TLS listener with its test CA, a
//! wrong CA, and the listener that requires a client certificate (mutual TLS).

use std::path::Path;
use std::process::{Command, Stdio};
use std::sync::Arc;
use std::time::Duration;

use impactometer::api::mqtt::MqttConfig;
use impactometer::api::{AppState, Config};
use serde_json::json;

use super::{answers, prefix, serve_config, serve_mqtt, Daq};
use crate::common::live::{example, start_of};
use crate::common::tls::{client, mqtt_tls};
use crate::common::{free_port, send, start, stop, wait_ready};

/// The broker entrance on `url` over TLS with `tls`, under `prefix`.
fn serve_tls(state: &Arc<AppState>, url: &str, p: &str, tls: Arc<rustls::ClientConfig>) {
    let mut c = MqttConfig::parse(url).unwrap();
    assert!(c.secure, "{url}");
    c.tls = Some(tls);
    serve_config(state, c, p);
}

/// Waits (at most 15 s) until the entrance counted `n` TLS failures.
async fn tls_errors(state: &AppState, n: u64) {
    for _ in 0..300 {
        if state.metrics.mqtt_count("tls_errors") >= n {
            return;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    panic!(
        "fewer than {n} TLS errors: {}",
        state.metrics.mqtt_count("tls_errors")
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn over_mqtts_a_stream_gets_the_same_answers_as_over_plain_mqtt_with_or_without_a_client_certificate(
) {
    let Some(b) = mqtt_tls() else { return };
    // The plain listener of the same broker.
    let url = b.plain.clone();
    let srv = start(Config::default()).await;
    let ca = b.certs.join("ca.pem");
    let (plain, secure, mutual) = (prefix("plain"), prefix("tls"), prefix("mtls"));
    serve_mqtt(&srv.state, &url, &plain);
    serve_tls(&srv.state, &b.url, &secure, client(&ca, None, &[]));
    let identity = (b.certs.join("client.pem"), b.certs.join("client.key"));
    let with_cert = client(&ca, Some((&identity.0, &identity.1)), &[]);
    serve_tls(&srv.state, &b.mtls_url, &mutual, with_cert);
    let trace = example();
    let start = start_of(&trace, json!({"stream_id": "rig-5"}));
    let mut got = Vec::new();
    // The DAQ publishes on the plain listener; the broker carries its blocks to the service
    // on whichever listener the service came in by.
    for p in [&plain, &secure, &mutual] {
        let mut daq = Daq::connect(&url, p).await;
        daq.start("rig5", &start).await;
        daq.samples("rig5", &trace, false).await;
        got.push(answers(&daq.until("rig5", "valve_command").await));
    }
    assert_eq!(got[0], got[1], "mqtt and mqtts agree");
    assert_eq!(got[0], got[2], "mqtt and mutual-TLS mqtts agree");
    let m = &srv.state.metrics;
    assert_eq!(m.mqtt_count("connected"), 3);
    assert_eq!(m.mqtt_count("tls_errors"), 0);
    assert_eq!(m.mqtt_count("connection_errors"), 0);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_mutual_tls_listener_refuses_a_service_without_a_client_certificate_of_its_ca() {
    let Some(b) = mqtt_tls() else { return };
    let ca = b.certs.join("ca.pem");
    let (other, other_key) = (
        b.certs.join("other-client.pem"),
        b.certs.join("other-client.key"),
    );
    for (name, tls) in [
        ("nocert", client(&ca, None, &[])),
        ("othercert", client(&ca, Some((&other, &other_key)), &[])),
    ] {
        let srv = start(Config::default()).await;
        serve_tls(&srv.state, &b.mtls_url, &prefix(name), tls);
        tls_errors(&srv.state, 2).await;
        let m = &srv.state.metrics;
        assert_eq!(m.mqtt_count("connected"), 0, "{name}");
        assert!(m.mqtt_count("connection_errors") >= 2, "{name}");
        // The HTTP side is unharmed.
        let r = send(srv.addr, "GET", "/healthz", &[], b"").await;
        assert_eq!(r.status, 200);
    }
}

/// `serve` with `args`, logging to `log`, on a free port.
fn serve(args: &[&str], log: &Path) -> (std::process::Child, std::net::SocketAddr) {
    let port = free_port();
    let out = std::fs::File::create(log).unwrap();
    let child = Command::new(env!("CARGO_BIN_EXE_impactometer"))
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
        .args(args)
        .stdout(out.try_clone().unwrap())
        .stderr(out)
        .spawn()
        .unwrap();
    (child, ([127, 0, 0, 1], port).into())
}

/// A counter of the server's `/metrics`.
async fn metric(addr: std::net::SocketAddr, line: &str) -> u64 {
    let r = send(addr, "GET", "/metrics", &[], b"").await;
    let text = String::from_utf8(r.body).unwrap();
    text.lines()
        .find_map(|l| l.strip_prefix(line)?.trim().parse().ok())
        .unwrap_or_else(|| panic!("no {line} in {text}"))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn with_the_wrong_ca_the_service_does_not_connect_says_why_and_keeps_serving() {
    let Some(b) = mqtt_tls() else { return };
    let dir = std::env::temp_dir().join(format!("impactometer-mqtts-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let log = dir.join("serve.log");
    let wrong = b.certs.join("other-ca.pem");
    let p = prefix("wrongca");
    let (child, addr) = serve(
        &[
            "--mqtt",
            &b.url,
            "--mqtt-ca",
            wrong.to_str().unwrap(),
            "--mqtt-prefix",
            &p,
        ],
        &log,
    );
    wait_ready(addr).await;
    let tls = "impactometer_mqtt_events_total{event=\"tls_errors\"}";
    let mut n = 0;
    for _ in 0..300 {
        n = metric(addr, tls).await;
        if n >= 2 {
            break;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    assert!(n >= 2, "the failed handshakes are counted: {n}");
    let connected = "impactometer_mqtt_events_total{event=\"connected\"}";
    assert_eq!(metric(addr, connected).await, 0);
    assert_eq!(send(addr, "GET", "/healthz", &[], b"").await.status, 200);
    stop(child);
    let text = std::fs::read_to_string(&log).unwrap();
    assert!(text.contains("MQTT broker: TLS failed"), "{text}");
    assert!(text.contains("UnknownIssuer"), "the log says why: {text}");
    assert!(!text.contains("panicked"), "{text}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// Bad TLS flags stop `serve` at startup with the flag named and what is wrong.
#[test]
fn bad_tls_files_are_refused_at_startup_with_the_flag_named() {
    let certs = crate::common::tls::certs("flags");
    let f = |n: &str| certs.join(n).to_str().unwrap().to_string();
    let tls_url = "mqtts://127.0.0.1:1";
    let cases: Vec<(Vec<String>, &str)> = vec![
        (
            vec![
                "--mqtt".into(),
                tls_url.into(),
                "--mqtt-ca".into(),
                f("missing.pem"),
            ],
            "--mqtt-ca ",
        ),
        (
            vec![
                "--mqtt".into(),
                tls_url.into(),
                "--mqtt-ca".into(),
                f("ca.key"),
            ],
            "no certificate in the PEM",
        ),
        (
            vec![
                "--mqtt".into(),
                tls_url.into(),
                "--mqtt-ca".into(),
                f("ca.pem"),
                "--mqtt-cert".into(),
                f("client.pem"),
                "--mqtt-key".into(),
                f("other-client.key"),
            ],
            "the key is not the certificate's key",
        ),
        (
            vec![
                "--mqtt".into(),
                tls_url.into(),
                "--mqtt-ca".into(),
                f("ca.pem"),
                "--mqtt-cert".into(),
                f("client.pem"),
                "--mqtt-key".into(),
                f("client.pem"),
            ],
            "--mqtt-key",
        ),
        (
            vec![
                "--mqtt".into(),
                tls_url.into(),
                "--mqtt-cert".into(),
                f("client.pem"),
            ],
            "--mqtt-cert: given without --mqtt-key",
        ),
        (
            vec![
                "--mqtt".into(),
                "mqtt://127.0.0.1:1".into(),
                "--mqtt-ca".into(),
                f("ca.pem"),
            ],
            "--mqtt-ca: given with a plain mqtt:// URL",
        ),
        (
            vec![
                "--valve-webhook".into(),
                "https://127.0.0.1:1/v".into(),
                "--valve-webhook-ca".into(),
                f("client.key"),
            ],
            "--valve-webhook-ca",
        ),
    ];
    for (args, want) in cases {
        let out = Command::new(env!("CARGO_BIN_EXE_impactometer"))
            .args(["serve", "--addr", "127.0.0.1:0", "--record", "off"])
            .args(["--maps", concat!(env!("CARGO_MANIFEST_DIR"), "/maps")])
            .args(&args)
            .stdout(Stdio::null())
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{args:?}: {err}");
        assert!(err.contains(want), "{args:?}: {err}");
        assert!(!err.contains("panicked"), "{args:?}: {err}");
    }
    let _ = std::fs::remove_dir_all(&certs);
}
