//! Budgets no client can take from another (over real sockets): uploads are charged as their
//! bytes arrive and lose their room when they stall, the identification keeps a share of the
//! body budget, the record's readers need the key, the liveness probe answers through a
//! connection flood, map files are sized and their ids checked before they are served, the
//! record stays within its byte budget.

use std::time::{Duration, Instant};

use crate::common::{fixture, send, start};
use impactometer::api::Config;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;

async fn identify(addr: std::net::SocketAddr) -> (u16, Duration) {
    let t0 = Instant::now();
    let r = send(
        addr,
        "POST",
        "/v1/identify",
        &[("Content-Type", "application/json")],
        &fixture("trace-30kg-0.2m-150kPa.json"),
    )
    .await;
    (r.status, t0.elapsed())
}

/// A connection that declares a large body and sends a few bytes of it.
async fn stalled_upload(addr: std::net::SocketAddr, path: &str, declared: usize) -> TcpStream {
    let mut s = TcpStream::connect(addr).await.unwrap();
    let head = format!(
        "POST {path} HTTP/1.1\r\nHost: t\r\nContent-Type: application/json\r\nContent-Length: {declared}\r\n\r\n{{\"sample_rate"
    );
    s.write_all(head.as_bytes()).await.unwrap();
    s
}

async fn status_of(s: &mut TcpStream, within: Duration) -> Option<u16> {
    let mut raw = Vec::new();
    let mut buf = [0u8; 1024];
    let t0 = Instant::now();
    while t0.elapsed() < within {
        match tokio::time::timeout(within - t0.elapsed(), s.read(&mut buf)).await {
            Ok(Ok(0)) | Ok(Err(_)) | Err(_) => break,
            Ok(Ok(n)) => {
                raw.extend_from_slice(&buf[..n]);
                if raw.windows(4).any(|w| w == b"\r\n\r\n") {
                    break;
                }
            }
        }
    }
    let text = String::from_utf8_lossy(&raw);
    text.split_whitespace().nth(1).and_then(|c| c.parse().ok())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn stalled_uploads_hold_only_what_they_sent_and_lose_it_when_they_stall() {
    // A budget that eight declared 32 MB bodies would fill four times over.
    let srv = start(Config {
        body_budget_bytes: 64 << 20,
        body_idle_timeout: Duration::from_secs(1),
        ..Config::default()
    })
    .await;
    let mut stalled = Vec::new();
    for i in 0..8 {
        let path = if i % 2 == 0 {
            "/v1/identify"
        } else {
            "/v1/simulate"
        };
        stalled.push(stalled_upload(srv.addr, path, 32 << 20).await);
    }
    tokio::time::sleep(Duration::from_millis(200)).await;
    // Identification and simulation are answered meanwhile, at once.
    for _ in 0..5 {
        let (status, took) = identify(srv.addr).await;
        assert_eq!(status, 200);
        assert!(took < Duration::from_secs(1), "{took:?}");
    }
    let r = send(
        srv.addr,
        "POST",
        "/v1/simulate",
        &[("Content-Type", "application/json")],
        br#"{"impact": {"mass_kg": 20, "drop_height_m": 0.2}, "duration_s": 0.02}"#,
    )
    .await;
    assert_eq!(r.status, 200, "{}", String::from_utf8_lossy(&r.body));
    // The stalled bodies are answered 408 once idle for the timeout.
    for s in &mut stalled {
        assert_eq!(status_of(s, Duration::from_secs(5)).await, Some(408));
    }
    drop(srv.stop);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn uploads_to_other_routes_cannot_take_the_identifications_share() {
    // 8 MiB budget: 6 MiB shared, 2 MiB kept for identification. Uploads to /v1/simulate
    // that fill the shared part but 16 KiB (and stall) leave identification its share.
    let srv = start(Config {
        body_budget_bytes: 8 << 20,
        body_idle_timeout: Duration::from_secs(5),
        queue_timeout: Duration::from_millis(300),
        ..Config::default()
    })
    .await;
    let mut hogs = Vec::new();
    for _ in 0..4 {
        let mut s = stalled_upload(srv.addr, "/v1/simulate", 2 << 20).await;
        s.write_all(&vec![b' '; (3 << 19) - 4096 - 12])
            .await
            .unwrap();
        hogs.push(s);
    }
    tokio::time::sleep(Duration::from_millis(300)).await;
    let (status, _) = identify(srv.addr).await;
    assert_eq!(
        status, 200,
        "identification keeps its share of the body budget"
    );
    // Another upload to a route other than identification finds no room: 503.
    let r = send(
        srv.addr,
        "POST",
        "/v1/simulate",
        &[("Content-Type", "application/json")],
        &vec![b' '; 1 << 20],
    )
    .await;
    assert_eq!(r.status, 503, "{}", String::from_utf8_lossy(&r.body));
    drop(hogs);
    drop(srv.stop);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn reading_the_record_needs_the_key_and_every_answer_says_nosniff() {
    let srv = start(Config {
        api_key: Some("secret".into()),
        ..Config::default()
    })
    .await;
    for path in ["/v1/impacts", "/v1/impacts?format=csv", "/v1/impacts/1"] {
        let r = send(srv.addr, "GET", path, &[], b"").await;
        r.problem(401, "/problems/unauthorized");
        let r = send(srv.addr, "GET", path, &[("X-Api-Key", "secret")], b"").await;
        assert_ne!(r.status, 401, "{path}");
    }
    for path in ["/v1/maps", "/healthz", "/v1/rig", "/nowhere"] {
        let r = send(srv.addr, "GET", path, &[], b"").await;
        assert_eq!(
            r.header("x-content-type-options"),
            Some("nosniff"),
            "{path}"
        );
    }
    drop(srv.stop);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_liveness_probe_answers_through_a_flood_of_idle_connections() {
    let srv = start(Config {
        max_connections: 64,
        ..Config::default()
    })
    .await;
    let mut idle = Vec::new();
    for _ in 0..64 {
        idle.push(TcpStream::connect(srv.addr).await.unwrap());
    }
    tokio::time::sleep(Duration::from_millis(200)).await;
    let mut worst = Duration::ZERO;
    for _ in 0..20 {
        let t0 = Instant::now();
        let r = send(srv.addr, "GET", "/healthz", &[], b"").await;
        worst = worst.max(t0.elapsed());
        assert_eq!(r.status, 200, "{}", String::from_utf8_lossy(&r.body));
    }
    assert!(worst < Duration::from_millis(100), "healthz took {worst:?}");
    // Anything else over the cap is shed.
    let r = send(srv.addr, "GET", "/v1/rig", &[], b"").await;
    assert_eq!(r.status, 503);
    drop(idle);
    drop(srv.stop);
}

#[test]
fn map_files_are_sized_before_they_are_read_and_their_ids_checked() {
    use impactometer::api::maps_dir::MapsDir;
    let dir = std::env::temp_dir().join(format!("impactometer-budget-maps-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    // A 2 GB sparse file named like a map: skipped by its size, never read.
    let f = std::fs::File::create(dir.join("x.json")).unwrap();
    f.set_len(2 << 30).unwrap();
    // A valid map whose id would escape the folder in a download's file name.
    let mut m = crate::common::reference();
    m.id = "../../evil".into();
    std::fs::write(dir.join("evil.json"), m.to_bytes().unwrap()).unwrap();
    std::fs::copy(
        concat!(env!("CARGO_MANIFEST_DIR"), "/maps/reference.json"),
        dir.join("reference.json"),
    )
    .unwrap();
    let t0 = Instant::now();
    let (store, maps) = MapsDir::open(dir.clone(), true, 16 << 20).unwrap();
    assert!(t0.elapsed() < Duration::from_secs(5), "{:?}", t0.elapsed());
    let ids: Vec<&str> = maps.iter().map(|m| m.id.as_str()).collect();
    assert_eq!(ids, ["reference"]);
    let errors = store.errors().join("\n");
    assert!(
        errors.contains("x.json") && errors.contains("not read"),
        "{errors}"
    );
    assert!(
        errors.contains("evil.json") && errors.contains("not accepted"),
        "{errors}"
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn an_empty_api_key_is_refused_at_startup() {
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_impactometer"))
        .args(["serve", "--addr", "127.0.0.1:0", "--api-key", ""])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("--api-key") && err.contains("empty"), "{err}");
}

#[test]
fn the_record_stays_within_its_byte_budget_and_says_what_it_dropped() {
    use impactometer::record::writer::{Location, Records};
    use impactometer::record::Settings;
    let dir = std::env::temp_dir().join(format!("impactometer-budget-rec-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let db = dir.join("impacts.sqlite");
    let max = 40u64 << 20;
    let records = Records::open(
        Location::Sqlite(db.clone()),
        Settings {
            max_bytes: Some(max),
            yield_ms: 0,
            ..Settings::default()
        },
    )
    .unwrap();
    let service = impactometer::service::Service::new(
        vec![crate::common::reference()],
        Some(crate::common::strategy_map()),
        impactometer::service::Limits::local(),
    );
    let records = std::sync::Arc::new(records);
    service.set_record_sink(Some(records.clone()));
    let input: impactometer::identify::TraceInput =
        serde_json::from_slice(&fixture("trace-30kg-0.2m-150kPa.json")).unwrap();
    let opts = impactometer::service::IdentifyOptions::default();
    let out = service.identify(&input, &opts).unwrap();
    // A long noisy trace (about 0.6 MB packed: under a fiftieth of 40 MiB) and a longer one
    // (about 1.2 MB: over it, recorded without its samples).
    let long = |n: usize| {
        let mut t = input.clone();
        let mut x = 1u64;
        for _ in 0..n {
            x = x
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            t.force_n.push((x >> 11) as f64 / (1u64 << 53) as f64);
        }
        t.piston_acceleration_m_s2 = None;
        t
    };
    let small = long(70_000);
    let big = long(150_000);
    let mut largest = 0u64;
    let size = || {
        let wal = std::fs::metadata(dir.join("impacts.sqlite-wal")).map_or(0, |m| m.len());
        std::fs::metadata(&db).map_or(0, |m| m.len()) + wal
    };
    for i in 0..120 {
        let source = impactometer::record::Source {
            door: impactometer::record::Door::Cli,
            route: "test".into(),
            request_id: None,
            client: None,
            stream_sample_index: None,
            tags: Default::default(),
        };
        let t = if i % 10 == 9 {
            big.clone()
        } else {
            small.clone()
        };
        while !service.record(source.clone(), &opts, t.clone(), &out, 1.0) {
            std::thread::sleep(Duration::from_millis(5));
        }
        if i % 8 == 0 {
            assert!(records.flush(Duration::from_secs(20)));
            largest = largest.max(size());
        }
    }
    assert!(records.flush(Duration::from_secs(20)));
    largest = largest.max(size());
    let s = records.stats();
    assert!(
        largest <= max + max / 10,
        "{largest} bytes on disk, budget {max}"
    );
    assert!(s.pruned_for_space > 0, "{s:?}");
    assert_eq!(s.written, 120, "{s:?}");
    let page = records
        .query(&impactometer::record::Query {
            limit: 1000,
            ..Default::default()
        })
        .unwrap();
    assert!((page.len() as u64) < 120);
    let without: Vec<_> = page
        .iter()
        .filter_map(|r| records.get(r.id, false).unwrap())
        .filter(|d| d.trace_note.is_some())
        .collect();
    assert!(
        !without.is_empty(),
        "the big traces are kept without their samples"
    );
    assert!(without[0]
        .trace_note
        .as_deref()
        .unwrap()
        .contains("byte budget"));
    records.close();
    std::fs::remove_dir_all(&dir).ok();
}

/// On SIGTERM every open stream is closed with 1001, whether or not the server keeps a record
/// (without one, nothing else held the process open for the close frames).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigterm_closes_streams_with_1001_without_a_record_too() {
    use futures_util::{SinkExt, StreamExt};
    use tokio_tungstenite::tungstenite::Message;
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_impactometer"))
        .args([
            "serve",
            "--addr",
            &format!("127.0.0.1:{port}"),
            "--record",
            "off",
        ])
        .args(["--maps", "/nonexistent-maps"])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let addr: std::net::SocketAddr = format!("127.0.0.1:{port}").parse().unwrap();
    for _ in 0..200 {
        if TcpStream::connect(addr).await.is_ok() {
            break;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let mut streams = Vec::new();
    for _ in 0..4 {
        let (mut ws, _) = tokio_tungstenite::connect_async(format!("ws://{addr}/v1/stream"))
            .await
            .unwrap();
        ws.send(Message::Text(
            r#"{"sample_rate_hz": 50000, "channels": ["force_n"]}"#.into(),
        ))
        .await
        .unwrap();
        let ready = ws.next().await.unwrap().unwrap();
        assert!(ready.to_text().unwrap().contains("ready"));
        streams.push(ws);
    }
    assert!(std::process::Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status()
        .unwrap()
        .success());
    for (k, mut ws) in streams.into_iter().enumerate() {
        let (code, seen) = loop {
            match tokio::time::timeout(Duration::from_secs(10), ws.next()).await {
                Ok(Some(Ok(Message::Close(Some(f))))) => break (Some(u16::from(f.code)), None),
                Ok(Some(Ok(_))) => continue,
                other => break (None, Some(format!("{other:?}"))),
            }
        };
        assert_eq!(code, Some(1001), "stream {k}: {seen:?}");
    }
    let status = child.wait().unwrap();
    assert!(status.success(), "{status:?}");
}

/// A calibration whose memory estimate is over the budget is refused before it starts, with
/// what it would hold and what is allowed.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_calibration_over_the_memory_budget_is_refused_before_it_starts() {
    use impactometer::calibrate::CalibrationRequest;
    use impactometer::validation::{labelled_drops, Measurement};
    let srv = start(Config::default()).await;
    let drops = labelled_drops(
        &impactometer::rig::Rig::default(),
        32,
        &[50e3, 200e3],
        (12.0, 52.0),
        (0.06, 0.45),
        &Measurement {
            duration_s: 0.08,
            ..Measurement::default()
        },
    )
    .unwrap();
    let mut req = CalibrationRequest::new(impactometer::rig::Rig::default(), drops);
    req.window_s = 0.06;
    let t0 = Instant::now();
    let r = crate::common::post_json(
        srv.addr,
        "/v1/calibrations",
        &serde_json::to_value(&req).unwrap(),
    )
    .await;
    let p = r.problem(422, "/problems/invalid-field");
    assert!(p["detail"].as_str().unwrap().contains("MiB"), "{p}");
    assert!(t0.elapsed() < Duration::from_secs(2), "{:?}", t0.elapsed());
    drop(srv.stop);
}
