//! The valve command: the stream's decision as the command a controller acts on, on the
//! WebSocket right after the decision and POSTed to the controller's webhook with bounded
//! retries and time.

use std::path::Path;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use axum::http::{HeaderMap, StatusCode};
use impactometer::api::valve_webhook::{Webhook, WebhookConfig};
use impactometer::api::Config;
use impactometer::service::valve::command_id;
use serde_json::{json, Value};

use crate::common::live::{example, of_type, over_ws, start_of};
use crate::common::start;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_command_follows_the_decision_and_carries_its_strategy_instant_and_uncertainty() {
    let srv = start(Config::default()).await;
    let trace = example();
    let start = start_of(&trace, json!({"stream_id": "rig-3"}));
    let messages = over_ws(srv.addr, &start, &trace).await;
    let n = messages.len();
    assert_eq!(messages[n - 2]["type"], "identification", "{messages:?}");
    let decision = &messages[n - 2];
    let c = &messages[n - 1];
    let (id, r) = (&decision["identification"], &decision["valve_strategy"]);
    assert!(
        r.is_object(),
        "the stream recommends a strategy: {decision}"
    );
    for (cf, rf) in [
        ("strategy", "strategy"),
        ("opening", "opening"),
        ("set_point_pa", "set_point_pa"),
        ("act_at_s", "act_at_s"),
        ("valve_lag_s", "valve_lag_s"),
    ] {
        assert_eq!(c[cf], r[rf], "{cf}");
    }
    assert_eq!(c["mass_kg"], id["mass_kg"]);
    assert_eq!(c["velocity_m_s"], id["velocity_m_s"]);
    assert_eq!(c["mass_sigma_kg"], id["uncertainty"]["mass_kg"]);
    assert_eq!(c["velocity_sigma_m_s"], id["uncertainty"]["velocity_m_s"]);
    assert_eq!(c["fit"], id["fit"]["verdict"]);
    assert_eq!(c["decision_sample_index"], decision["sample_index"]);
    assert_eq!(c["stream_id"], "rig-3");
    // The instants, from the sample indices: the decision's, less the time into the impact,
    // is the onset; the act-at instant is act_at_s after it.
    let fs = trace["sample_rate_hz"].as_f64().unwrap();
    let onset = c["impact_onset_sample_index"].as_u64().unwrap();
    let from_decision = decision["sample_index"].as_f64().unwrap()
        - decision["time_into_impact_s"].as_f64().unwrap() * fs;
    assert!(
        (onset as f64 - from_decision).abs() <= 1.0,
        "{onset} vs {from_decision}"
    );
    let act = c["act_at_sample_index"].as_u64().unwrap() as f64;
    let act_at_s = r["act_at_s"].as_f64().unwrap();
    assert!((act - (onset as f64 + act_at_s * fs)).abs() <= 1.0, "{act}");
    let lead = c["lead_s"].as_f64().unwrap();
    let expected = c["act_at_stream_time_s"].as_f64().unwrap()
        - decision["sample_index"].as_f64().unwrap() / fs;
    assert!((lead - expected).abs() < 1e-12);
    assert_eq!(c["command_id"], command_id("rig-3", onset));
    // The decision's latency is in the WebSocket's histogram, one count, in a finite bucket.
    let text = srv.state.metrics.render();
    let h = "impactometer_stream_decision_latency_seconds";
    assert!(
        text.contains(&format!("{h}_count{{transport=\"ws\"}} 1\n")),
        "{text}"
    );
    assert!(text.contains(&format!("{h}_bucket{{transport=\"ws\",le=\"1\"}} 1\n")));
    assert!(text.contains(&format!("{h}_count{{transport=\"mqtt\"}} 0\n")));
    // The same impact of the same stream: the same command, id included; another stream id,
    // another id.
    let again = over_ws(srv.addr, &start, &trace).await;
    assert_eq!(again.last().unwrap(), c);
    let other = over_ws(
        srv.addr,
        &start_of(&trace, json!({"stream_id": "rig-4"})),
        &trace,
    )
    .await;
    let o = other.last().unwrap();
    assert_ne!(o["command_id"], c["command_id"]);
    assert_eq!(o["opening"], c["opening"]);
    // Without a stream id, each stream is its own: the ids differ.
    let a = over_ws(srv.addr, &start_of(&trace, json!({})), &trace).await;
    let b = over_ws(srv.addr, &start_of(&trace, json!({})), &trace).await;
    assert_ne!(
        a.last().unwrap()["command_id"],
        b.last().unwrap()["command_id"]
    );
    // A stream id that is empty or too long is refused with the field named.
    for bad in [json!(""), json!("x".repeat(129))] {
        let url = format!("ws://{}/v1/stream", srv.addr);
        let (mut ws, _) = tokio_tungstenite::connect_async(url.as_str())
            .await
            .unwrap();
        use futures_util::{SinkExt, StreamExt};
        let s = start_of(&trace, json!({"stream_id": bad}));
        ws.send(tokio_tungstenite::tungstenite::Message::Text(
            s.to_string().into(),
        ))
        .await
        .unwrap();
        match ws.next().await.unwrap().unwrap() {
            tokio_tungstenite::tungstenite::Message::Close(Some(f)) => {
                assert_eq!(u16::from(f.code), 1007);
                assert!(f.reason.contains("stream_id"), "{}", f.reason);
            }
            m => panic!("{m:?}"),
        }
    }
}

/// What the controller saw: each request's idempotency key and body.
type Seen = Arc<Mutex<Vec<(String, Value)>>>;

/// A controller on the loopback answering the n-th request (from 0) with `answer(n)`; a
/// `None` answer never comes (the request hangs).
async fn controller(answer: fn(usize) -> Option<StatusCode>) -> (String, Seen) {
    let (app, seen) = controller_app(answer);
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let url = format!("http://{}/valve", listener.local_addr().unwrap());
    tokio::spawn(async move { axum::serve(listener, app).await });
    (url, seen)
}

/// The controller's routes and what it saw.
fn controller_app(answer: fn(usize) -> Option<StatusCode>) -> (axum::Router, Seen) {
    let seen: Seen = Default::default();
    let s = seen.clone();
    let app = axum::Router::new().route(
        "/valve",
        axum::routing::post(move |headers: HeaderMap, body: String| {
            let s = s.clone();
            async move {
                let key = headers
                    .get("idempotency-key")
                    .and_then(|v| v.to_str().ok())
                    .unwrap_or_default()
                    .to_string();
                let n = {
                    let mut g = s.lock().unwrap();
                    g.push((key, serde_json::from_str(&body).unwrap()));
                    g.len() - 1
                };
                match answer(n) {
                    Some(code) => code,
                    None => std::future::pending().await,
                }
            }
        }),
    );
    (app, seen)
}

/// The controller over TLS (HTTP/1.1) with the server certificate of `certs` (localhost,
/// 127.0.0.1), at `https://localhost:PORT/valve`; also the number of TLS handshakes that failed
/// on its side.
async fn tls_controller(
    certs: &Path,
    answer: fn(usize) -> Option<StatusCode>,
) -> (String, Seen, Arc<AtomicUsize>) {
    let (app, seen) = controller_app(answer);
    let acceptor =
        tokio_rustls::TlsAcceptor::from(crate::common::tls::server(certs, &[b"http/1.1"]));
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let url = format!(
        "https://localhost:{}/valve",
        listener.local_addr().unwrap().port()
    );
    let failed = Arc::new(AtomicUsize::new(0));
    let f = failed.clone();
    tokio::spawn(async move {
        while let Ok((tcp, _)) = listener.accept().await {
            let (acceptor, app, f) = (acceptor.clone(), app.clone(), f.clone());
            tokio::spawn(async move {
                let Ok(tls) = acceptor.accept(tcp).await else {
                    f.fetch_add(1, Ordering::Relaxed);
                    return;
                };
                let svc = hyper_util::service::TowerToHyperService::new(app);
                let _ = hyper::server::conn::http1::Builder::new()
                    .serve_connection(hyper_util::rt::TokioIo::new(tls), svc)
                    .await;
            });
        }
    });
    (url, seen, failed)
}

/// Waits (at most 10 s) until the webhook has settled `n` commands (delivered or failed).
async fn settled(srv: &crate::common::Server, n: u64) {
    let m = &srv.state.metrics;
    for _ in 0..1000 {
        if m.valve_webhook_count("delivered") + m.valve_webhook_count("failed") >= n {
            return;
        }
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    panic!("the webhook did not settle");
}

async fn with_webhook(url: &str, timeout_ms: u64, retries: u32) -> crate::common::Server {
    with_tls_webhook(url, None, timeout_ms, retries).await
}

/// A server whose webhook trusts the PEM file `ca` (an https URL).
async fn with_tls_webhook(
    url: &str,
    ca: Option<&Path>,
    timeout_ms: u64,
    retries: u32,
) -> crate::common::Server {
    let srv = start(Config::default()).await;
    let mut cfg = WebhookConfig::new(
        url,
        Duration::from_millis(timeout_ms),
        retries,
        Duration::from_millis(5),
    )
    .unwrap();
    if let Some(ca) = ca {
        cfg = cfg.with_tls(crate::common::tls::client(ca, None, &[b"http/1.1"]));
    }
    srv.state.attach_valve_webhook(Webhook::new(cfg));
    srv
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_webhook_retries_a_failing_controller_with_the_same_command_and_id() {
    // 503, 500, then 200.
    let (url, seen) = controller(|n| {
        Some(match n {
            0 => StatusCode::SERVICE_UNAVAILABLE,
            1 => StatusCode::INTERNAL_SERVER_ERROR,
            _ => StatusCode::NO_CONTENT,
        })
    })
    .await;
    let srv = with_webhook(&url, 2000, 3).await;
    let trace = example();
    let messages = over_ws(
        srv.addr,
        &start_of(&trace, json!({"stream_id": "s1"})),
        &trace,
    )
    .await;
    let mut command = of_type(&messages, "valve_command").clone();
    // The webhook's body is the command itself, without the stream's message tag.
    command.as_object_mut().unwrap().remove("type");
    settled(&srv, 1).await;
    let m = &srv.state.metrics;
    assert_eq!(m.valve_webhook_count("delivered"), 1);
    assert_eq!(m.valve_webhook_count("failed"), 0);
    assert_eq!(m.valve_webhook_count("retried"), 2);
    let seen = seen.lock().unwrap().clone();
    assert_eq!(seen.len(), 3, "{seen:?}");
    for (key, body) in &seen {
        assert_eq!(key, command["command_id"].as_str().unwrap());
        assert_eq!(
            body, &command,
            "every attempt carries the command sent on the stream"
        );
    }
    let text = m.render();
    assert!(
        text.contains("impactometer_valve_webhook_total{outcome=\"delivered\"} 1"),
        "{text}"
    );
    assert!(text.contains("impactometer_valve_webhook_total{outcome=\"retried\"} 2"));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_controller_that_never_answers_costs_bounded_attempts_and_never_holds_the_stream() {
    // One attempt of 5 s on a controller that hangs: the stream's command and the rest of its
    // impact reach the client while the webhook is still waiting.
    let (url, _) = controller(|_| None).await;
    let srv = with_webhook(&url, 5000, 0).await;
    let trace = example();
    let messages = over_ws(srv.addr, &start_of(&trace, json!({})), &trace).await;
    of_type(&messages, "valve_command");
    let m = &srv.state.metrics;
    assert_eq!(
        m.valve_webhook_count("failed") + m.valve_webhook_count("delivered"),
        0,
        "the stream did not wait for the webhook"
    );
    drop(srv);
    let (url, seen) = controller(|_| None).await;
    let srv = with_webhook(&url, 50, 2).await;
    let trace = example();
    // The stream's messages come while the webhook waits on the hanging controller; a second
    // stream on the same server too.
    for id in ["a", "b"] {
        let messages = over_ws(
            srv.addr,
            &start_of(&trace, json!({"stream_id": id})),
            &trace,
        )
        .await;
        of_type(&messages, "valve_command");
    }
    settled(&srv, 2).await;
    let m = &srv.state.metrics;
    assert_eq!(m.valve_webhook_count("failed"), 2);
    assert_eq!(m.valve_webhook_count("delivered"), 0);
    assert_eq!(m.valve_webhook_count("retried"), 4, "two retries each");
    assert_eq!(seen.lock().unwrap().len(), 6, "three attempts each");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_refusing_controller_is_not_retried_and_nobody_listening_is() {
    let (url, seen) = controller(|_| Some(StatusCode::UNPROCESSABLE_ENTITY)).await;
    let srv = with_webhook(&url, 2000, 3).await;
    let trace = example();
    over_ws(srv.addr, &start_of(&trace, json!({})), &trace).await;
    settled(&srv, 1).await;
    assert_eq!(srv.state.metrics.valve_webhook_count("failed"), 1);
    assert_eq!(srv.state.metrics.valve_webhook_count("retried"), 0);
    assert_eq!(seen.lock().unwrap().len(), 1);
    // A port nobody listens on: connection refused, retried, failed.
    let port = crate::common::free_port();
    let srv = with_webhook(&format!("http://127.0.0.1:{port}/v"), 200, 2).await;
    over_ws(srv.addr, &start_of(&trace, json!({})), &trace).await;
    settled(&srv, 1).await;
    assert_eq!(srv.state.metrics.valve_webhook_count("failed"), 1);
    assert_eq!(srv.state.metrics.valve_webhook_count("retried"), 2);
    // Only http:// or https:// URLs with a host.
    for bad in ["https:///v", "ctl:80", "ftp://x/"] {
        let e = WebhookConfig::new(bad, Duration::from_millis(1), 0, Duration::ZERO).unwrap_err();
        assert!(e.contains("--valve-webhook"), "{e}");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn over_https_the_controller_gets_the_command_and_a_wrong_ca_costs_counted_attempts_only() {
    let certs = crate::common::tls::certs("webhook");
    let (url, seen, refused) = tls_controller(&certs, |_| Some(StatusCode::NO_CONTENT)).await;
    let srv = with_tls_webhook(&url, Some(&certs.join("ca.pem")), 2000, 3).await;
    let trace = example();
    let start = start_of(&trace, json!({"stream_id": "s-tls"}));
    let messages = over_ws(srv.addr, &start, &trace).await;
    let mut command = of_type(&messages, "valve_command").clone();
    command.as_object_mut().unwrap().remove("type");
    settled(&srv, 1).await;
    let m = &srv.state.metrics;
    assert_eq!(m.valve_webhook_count("delivered"), 1);
    assert_eq!(m.valve_webhook_count("retried"), 0);
    {
        let seen = seen.lock().unwrap();
        assert_eq!(seen.len(), 1, "{seen:?}");
        assert_eq!(seen[0].0, command["command_id"].as_str().unwrap());
        assert_eq!(
            seen[0].1, command,
            "the controller got the stream's command over TLS"
        );
    }
    assert_eq!(refused.load(Ordering::Relaxed), 0);
    // Trusting another CA: every attempt's handshake fails, is counted and retried; the stream
    // gets the same messages.
    let srv = with_tls_webhook(&url, Some(&certs.join("other-ca.pem")), 200, 2).await;
    let again = over_ws(srv.addr, &start, &trace).await;
    assert_eq!(again, messages, "the stream is unaffected");
    settled(&srv, 1).await;
    let m = &srv.state.metrics;
    assert_eq!(m.valve_webhook_count("failed"), 1);
    assert_eq!(m.valve_webhook_count("retried"), 2);
    assert_eq!(m.valve_webhook_count("delivered"), 0);
    assert_eq!(
        seen.lock().unwrap().len(),
        1,
        "no request went past a failed handshake"
    );
    for _ in 0..200 {
        if refused.load(Ordering::Relaxed) >= 3 {
            break;
        }
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    assert_eq!(
        refused.load(Ordering::Relaxed),
        3,
        "three handshakes, all refused"
    );
    // A peer that accepts the connection and never answers the handshake: the handshake is
    // inside the attempt's time limit.
    let silent = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let port = silent.local_addr().unwrap().port();
    let held = Arc::new(Mutex::new(Vec::new()));
    let h = held.clone();
    tokio::spawn(async move {
        while let Ok((tcp, _)) = silent.accept().await {
            h.lock().unwrap().push(tcp);
        }
    });
    let url = format!("https://127.0.0.1:{port}/valve");
    let srv = with_tls_webhook(&url, Some(&certs.join("ca.pem")), 100, 1).await;
    let again = over_ws(srv.addr, &start, &trace).await;
    assert_eq!(again, messages);
    settled(&srv, 1).await;
    assert_eq!(srv.state.metrics.valve_webhook_count("failed"), 1);
    assert_eq!(srv.state.metrics.valve_webhook_count("retried"), 1);
    assert_eq!(
        held.lock().unwrap().len(),
        2,
        "two attempts, each timed out in its handshake"
    );
    let _ = std::fs::remove_dir_all(&certs);
}
