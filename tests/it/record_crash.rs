//! The record survives the process: a clean SIGTERM during a load test loses no accepted
//! record; a kill -9 loses at most the records not yet committed (the queue and the batch
//! being written, `--record-queue` + 256), and the file stays sound.

use std::process::{Child, Command};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use crate::common::{free_port, send, wait_ready};

const FIXTURE: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/tests/fixtures/trace-30kg-0.2m-150kPa.json"
);
const QUEUE: u64 = 64;
const BATCH: u64 = 64;

fn serve(record: &str, port: u16, log: &std::path::Path) -> Child {
    let log = std::fs::File::create(log).unwrap();
    Command::new(env!("CARGO_BIN_EXE_impactometer"))
        .args([
            "serve",
            "--addr",
            &format!("127.0.0.1:{port}"),
            "--maps",
            "/nonexistent-maps",
        ])
        .args(["--record", record, "--record-queue", &QUEUE.to_string()])
        .args(["--log-format", "json", "--shutdown-grace-s", "5"])
        .stdout(log.try_clone().unwrap())
        .stderr(log)
        .spawn()
        .unwrap()
}

/// Clients posting identifications until `stop`; the count of 200 answers, and of those the
/// record accepted (the answer's `x-impact-record: accepted`).
#[allow(clippy::type_complexity)]
fn load(
    addr: std::net::SocketAddr,
    clients: usize,
    stop: Arc<AtomicBool>,
) -> (
    Arc<AtomicU64>,
    Arc<AtomicU64>,
    Vec<tokio::task::JoinHandle<()>>,
) {
    let ok = Arc::new(AtomicU64::new(0));
    let accepted = Arc::new(AtomicU64::new(0));
    let body = std::fs::read(FIXTURE).unwrap();
    let tasks = (0..clients)
        .map(|_| {
            let (ok, acc, stop, body) = (ok.clone(), accepted.clone(), stop.clone(), body.clone());
            tokio::spawn(async move {
                while !stop.load(Ordering::Relaxed) {
                    let r = tokio::time::timeout(Duration::from_secs(5), async {
                        let mut s = match tokio::net::TcpStream::connect(addr).await {
                            Ok(s) => s,
                            Err(_) => return None,
                        };
                        use tokio::io::{AsyncReadExt, AsyncWriteExt};
                        let head = format!("POST /v1/identify HTTP/1.1\r\nHost: t\r\nConnection: close\r\nContent-Type: application/json\r\nContent-Length: {}\r\n\r\n", body.len());
                        s.write_all(head.as_bytes()).await.ok()?;
                        s.write_all(&body).await.ok()?;
                        let mut raw = Vec::new();
                        s.read_to_end(&mut raw).await.ok()?;
                        let head = String::from_utf8_lossy(&raw[..raw.len().min(1024)]).to_ascii_lowercase();
                        Some((raw.starts_with(b"HTTP/1.1 200"), head.contains("x-impact-record: accepted")))
                    })
                    .await;
                    match r {
                        Ok(Some((true, kept))) => {
                            ok.fetch_add(1, Ordering::Relaxed);
                            if kept {
                                acc.fetch_add(1, Ordering::Relaxed);
                            }
                        }
                        Ok(Some((false, _))) => {}
                        _ => tokio::time::sleep(Duration::from_millis(5)).await,
                    }
                }
            })
        })
        .collect();
    (ok, accepted, tasks)
}

fn count(db: &std::path::Path) -> (u64, String) {
    let c = rusqlite::Connection::open(db).unwrap();
    let n: i64 = c
        .query_row("SELECT COUNT(*) FROM impacts", [], |r| r.get(0))
        .unwrap();
    let integrity: String = c
        .query_row("PRAGMA integrity_check", [], |r| r.get(0))
        .unwrap();
    (n as u64, integrity)
}

fn temp(name: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("impactometer-crash-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn signal(child: &Child, sig: &str) {
    assert!(Command::new("kill")
        .args([sig, &child.id().to_string()])
        .status()
        .unwrap()
        .success());
}

/// What the run gave: identifications answered 200, of those the record accepted (their
/// `x-impact-record` header), and the server's log.
struct Run {
    answered: u64,
    accepted: u64,
    log: String,
}

async fn run_until_signal(
    record: &str,
    sig: &str,
    clients: usize,
    load_s: f64,
    dir: &std::path::Path,
) -> Run {
    let port = free_port();
    let addr: std::net::SocketAddr = format!("127.0.0.1:{port}").parse().unwrap();
    let log = dir.join("server.log");
    let mut child = serve(record, port, &log);
    wait_ready(addr).await;
    let stop = Arc::new(AtomicBool::new(false));
    let (ok, accepted, tasks) = load(addr, clients, stop.clone());
    tokio::time::sleep(Duration::from_secs_f64(load_s)).await;
    // The record answers queries during the load (a read connection of its own); the
    // writer gives way to the load, so its first batch may take a few of its yields.
    let t_page = Instant::now();
    loop {
        let page = send(addr, "GET", "/v1/impacts?limit=5", &[], b"").await;
        assert_eq!(page.status, 200, "{}", String::from_utf8_lossy(&page.body));
        if !page.json()["impacts"].as_array().unwrap().is_empty() {
            break;
        }
        assert!(
            t_page.elapsed() < Duration::from_secs(10),
            "nothing recorded within 10 s of load: {}",
            std::fs::read_to_string(&log).unwrap_or_default()
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let before = ok.load(Ordering::Relaxed);
    assert!(before > 50, "the load ran: {before} answers");
    signal(&child, sig);
    let t0 = Instant::now();
    let status = tokio::task::spawn_blocking(move || {
        let s = child.wait().unwrap();
        (s, child)
    })
    .await
    .unwrap();
    stop.store(true, Ordering::Relaxed);
    for t in tasks {
        let _ = t.await;
    }
    let answered = ok.load(Ordering::Relaxed);
    let accepted = accepted.load(Ordering::Relaxed);
    eprintln!(
        "{sig}: {answered} answered 200 ({accepted} accepted by the record), exit {:?} after {:.0} ms",
        status.0,
        t0.elapsed().as_secs_f64() * 1e3
    );
    let log = std::fs::read_to_string(&log).unwrap();
    if sig == "-TERM" {
        assert!(status.0.success(), "a clean stop exits 0: {log}");
    }
    Run {
        answered,
        accepted,
        log,
    }
}

/// The record's counters as the server logged them when it closed the record.
fn closing_counts(log: &str) -> (u64, u64, u64) {
    let line = log
        .lines()
        .find(|l| l.contains("impact record closed"))
        .unwrap_or_else(|| panic!("no closing line in the log: {log}"));
    let v: serde_json::Value = serde_json::from_str(line).unwrap();
    let f = &v["fields"];
    let n = |k: &str| f[k].as_u64().unwrap_or_else(|| panic!("{k} in {line}"));
    (n("accepted"), n("written"), n("dropped_queue_full"))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigterm_during_a_load_loses_no_record() {
    let dir = temp("term");
    let db = dir.join("impacts.sqlite");
    let run = run_until_signal(db.to_str().unwrap(), "-TERM", 4, 2.0, &dir).await;
    let (n, integrity) = count(&db);
    assert_eq!(integrity, "ok");
    let (accepted, written, dropped) = closing_counts(&run.log);
    eprintln!("SIGTERM: {} answered, {accepted} accepted, {written} written, {dropped} dropped (queue full), {n} in the file", run.answered);
    assert_eq!(
        accepted + dropped,
        run.answered,
        "every answer was recorded or counted as dropped"
    );
    assert_eq!(
        written, accepted,
        "a clean stop writes every accepted record"
    );
    assert_eq!(accepted, run.accepted, "the answers said so");
    assert_eq!(n, written);
    std::fs::remove_dir_all(&dir).ok();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn kill_9_during_a_load_loses_at_most_the_uncommitted_records() {
    let dir = temp("kill");
    let db = dir.join("impacts.sqlite");
    let run = run_until_signal(db.to_str().unwrap(), "-KILL", 4, 2.0, &dir).await;
    let (n, integrity) = count(&db);
    assert_eq!(integrity, "ok", "the file is sound after kill -9");
    // Of the identifications the record accepted (their answers said so), what was not yet
    // committed is lost: at most the queue and the batch in hand.
    assert!(
        n <= run.accepted,
        "{n} in the file, {} accepted",
        run.accepted
    );
    let lost = run.accepted - n;
    eprintln!(
        "kill -9: {} answered, {} accepted by the record, {n} in the file: {lost} lost (bound {})",
        run.answered,
        run.accepted,
        QUEUE + BATCH
    );
    assert!(
        lost <= QUEUE + BATCH,
        "lost {lost}: more than the queue and one batch"
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigterm_loses_nothing_on_postgresql_either() {
    let Some(url) = crate::common::postgres_url() else {
        return;
    };
    // The synchronous client runs a runtime of its own: off this test's async threads.
    let pg = |url: String, sql: &'static str| -> u64 {
        std::thread::spawn(move || {
            let mut c = postgres::Client::connect(&url, postgres::NoTls).unwrap();
            if sql.starts_with("SELECT") {
                c.query_one(sql, &[]).unwrap().get::<_, i64>(0) as u64
            } else {
                c.batch_execute(sql).unwrap();
                0
            }
        })
        .join()
        .unwrap()
    };
    const RESET: &str = "DROP TABLE IF EXISTS impact_labels, impacts, schema_migrations";
    pg(url.clone(), RESET);
    let dir = temp("pg");
    let run = run_until_signal(&url, "-TERM", 4, 1.5, &dir).await;
    let n = pg(url.clone(), "SELECT COUNT(*) FROM impacts");
    let (accepted, written, dropped) = closing_counts(&run.log);
    eprintln!(
        "PostgreSQL, SIGTERM: {} answered, {accepted} accepted, {written} written, {dropped} dropped",
        run.answered
    );
    assert_eq!(accepted + dropped, run.answered);
    assert_eq!(written, accepted);
    assert_eq!(accepted, run.accepted);
    assert_eq!(n, written);
    std::fs::remove_dir_all(&dir).ok();
    pg(url, RESET);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_default_record_that_does_not_open_leaves_the_server_answering() {
    // The maps folder's impacts.sqlite cannot be opened (a directory stands there, as a
    // read-only folder would refuse it): the default record is left out, loudly, and the
    // server still answers; asked for explicitly, the same record stops startup.
    let dir = temp("unopenable");
    let maps = dir.join("maps");
    std::fs::create_dir_all(maps.join("impacts.sqlite")).unwrap();
    std::fs::copy(
        concat!(env!("CARGO_MANIFEST_DIR"), "/maps/reference.json"),
        maps.join("reference.json"),
    )
    .unwrap();
    let port = free_port();
    let addr: std::net::SocketAddr = format!("127.0.0.1:{port}").parse().unwrap();
    let log = dir.join("server.log");
    let mut child = Command::new(env!("CARGO_BIN_EXE_impactometer"))
        .args([
            "serve",
            "--addr",
            &addr.to_string(),
            "--log-format",
            "json",
            "--maps",
        ])
        .arg(&maps)
        .stdout(std::fs::File::create(&log).unwrap())
        .stderr(std::fs::File::create(dir.join("err.log")).unwrap())
        .spawn()
        .unwrap();
    wait_ready(addr).await;
    let body = std::fs::read(FIXTURE).unwrap();
    let r = send(
        addr,
        "POST",
        "/v1/identify",
        &[("Content-Type", "application/json")],
        &body,
    )
    .await;
    assert_eq!(r.status, 200);
    assert_eq!(r.header("x-impact-record"), Some("off"));
    assert_eq!(send(addr, "GET", "/v1/impacts", &[], b"").await.status, 404);
    signal(&child, "-TERM");
    assert!(child.wait().unwrap().success());
    let text = std::fs::read_to_string(&log).unwrap();
    assert!(text.contains("running WITHOUT a record"), "{text}");
    let out = Command::new(env!("CARGO_BIN_EXE_impactometer"))
        .args(["serve", "--addr", "127.0.0.1:0", "--maps"])
        .arg(&maps)
        .arg("--record")
        .arg(maps.join("impacts.sqlite"))
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("--record:"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}
