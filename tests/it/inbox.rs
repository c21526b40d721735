//! The inbox folder against the real binary: files dropped at 20 per second in every
//! format, some written slowly in chunks over longer than the settle time, each identified
//! and recorded exactly once, none read half-written; broken and oversized files in
//! failed/ with their reason; nothing identified again after a restart.

use std::path::{Path, PathBuf};
use std::process::{Child, Command};
use std::time::{Duration, Instant};

use serde_json::Value;

use crate::common::*;

const SETTLE_S: f64 = 0.5;

fn serve(inbox: &Path, db: &Path, port: u16, log: &Path) -> Child {
    let log = std::fs::File::create(log).unwrap();
    Command::new(env!("CARGO_BIN_EXE_impactometer"))
        .args(["serve", "--addr", &format!("127.0.0.1:{port}")])
        .args(["--maps", concat!(env!("CARGO_MANIFEST_DIR"), "/maps")])
        .args(["--record", db.to_str().unwrap()])
        .args(["--inbox", inbox.to_str().unwrap()])
        .args(["--inbox-poll-s", "0.1"])
        .args(["--inbox-settle-s", &SETTLE_S.to_string()])
        .args(["--body-limit-bytes", "150000", "--maps-watch-s", "0"])
        .stdout(log.try_clone().unwrap())
        .stderr(log)
        .spawn()
        .unwrap()
}

fn sources() -> Vec<(&'static str, Vec<u8>)> {
    vec![
        ("json", fixture("trace-30kg-0.2m-150kPa.json")),
        ("csv", fixture("trace-30kg-0.2m-150kPa.csv")),
        ("uff", fixture("trace-30kg-0.2m-150kPa.uff")),
        ("unv", fixture("trace-30kg-0.2m-150kPa-58b.uff")),
        ("csv", fixture("lab/trace-30kg-0.2m-150kPa-lab.csv")),
        ("tdms", fixture("lab/trace-30kg-0.2m-150kPa.tdms")),
        ("mat", fixture("lab/trace-30kg-0.2m-150kPa-v5.mat")),
        ("mat", fixture("lab/trace-30kg-0.2m-150kPa-v7.mat")),
    ]
}

fn records(db: &Path) -> Vec<(String, Option<String>, String)> {
    let c = rusqlite::Connection::open(db).unwrap();
    let mut st = c
        .prepare("SELECT door, test_id, route FROM impacts")
        .unwrap();
    st.query_map([], |r| Ok((r.get(0)?, r.get(1)?, r.get(2)?)))
        .unwrap()
        .map(|r| r.unwrap())
        .collect()
}

fn names(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(dir)
        .map(|d| {
            d.flatten()
                .map(|e| e.file_name().to_string_lossy().to_string())
                .collect()
        })
        .unwrap_or_default();
    v.sort();
    v
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_hundred_files_at_20_per_second_are_each_identified_and_recorded_once() {
    let root = std::env::temp_dir().join(format!("impactometer-inbox-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    let inbox = root.join("inbox");
    std::fs::create_dir_all(&inbox).unwrap();
    let db = root.join("impacts.sqlite");
    let port = free_port();
    let addr: std::net::SocketAddr = format!("127.0.0.1:{port}").parse().unwrap();
    let child = serve(&inbox, &db, port, &root.join("serve.log"));
    wait_ready(addr).await;
    let sources = sources();
    let mut expected: Vec<PathBuf> = Vec::new();
    let mut slow = Vec::new();
    let t0 = Instant::now();
    for k in 0..100usize {
        let (ext, bytes) = &sources[k % sources.len()];
        let name = format!("drop-{k:03}.{ext}");
        let path = inbox.join(&name);
        expected.push(path.clone());
        if k % 10 == 3 {
            // Written slowly: 6 chunks 0.2 s apart, 1 s in all (twice the settle time).
            let bytes = bytes.clone();
            slow.push(std::thread::spawn(move || {
                use std::io::Write;
                let mut f = std::fs::File::create(&path).unwrap();
                for chunk in bytes.chunks(bytes.len().div_ceil(6)) {
                    f.write_all(chunk).unwrap();
                    f.flush().unwrap();
                    std::thread::sleep(Duration::from_millis(200));
                }
            }));
        } else {
            std::fs::write(&path, bytes).unwrap();
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    // A broken file and one over the body limit.
    std::fs::write(inbox.join("broken.csv"), b"force_n\n1,2,3\nnot a number\n").unwrap();
    std::fs::write(inbox.join("huge.csv"), vec![b'1'; 200_000]).unwrap();
    let dropped_s = t0.elapsed().as_secs_f64();
    for s in slow {
        s.join().unwrap();
    }
    let done = inbox.join("done");
    let failed = inbox.join("failed");
    let deadline = Instant::now() + Duration::from_secs(120);
    while Instant::now() < deadline && (names(&done).len() < 200 || names(&failed).len() < 4) {
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let all_s = t0.elapsed().as_secs_f64();
    // The page's recent impacts show them.
    let r = send(addr, "GET", "/v1/impacts?door=inbox&limit=5", &[], b"").await;
    assert_eq!(r.status, 200);
    assert_eq!(r.json()["impacts"].as_array().unwrap().len(), 5);
    let metrics =
        String::from_utf8_lossy(&send(addr, "GET", "/metrics", &[], b"").await.body).to_string();
    stop(child);
    eprintln!(
        "inbox: 100 files dropped in {dropped_s:.2} s, all identified after {all_s:.2} s ({:.1} files/s over the whole run)",
        100.0 / all_s
    );
    let log = std::fs::read_to_string(root.join("serve.log")).unwrap();
    // Every file in done/ beside its answer, none left, none failed but the two.
    assert_eq!(names(&inbox), vec!["done", "failed"], "{log}");
    assert_eq!(
        names(&failed),
        vec![
            "broken.csv",
            "broken.csv.error.json",
            "huge.csv",
            "huge.csv.error.json"
        ]
    );
    for p in &expected {
        let name = p.file_name().unwrap().to_string_lossy().to_string();
        assert!(done.join(&name).is_file(), "{name}: {log}");
        // Unchanged: moved, not rewritten, and whole.
        let k: usize = name[5..8].parse().unwrap();
        assert_eq!(
            std::fs::read(done.join(&name)).unwrap(),
            sources[k % sources.len()].1,
            "{name}"
        );
        let a: Value = serde_json::from_slice(
            &std::fs::read(done.join(format!("{name}.identification.json"))).unwrap(),
        )
        .unwrap();
        assert_eq!(a["file"], name.as_str());
        let imp = a["impacts"].as_array().unwrap();
        assert_eq!(imp.len(), 1, "{name}: {a}");
        let m = imp[0]["identification"]["mass_kg"].as_f64().unwrap();
        // The files that state the charge (150 kPa) give the 30 kg drop; the others are
        // identified at the map rig's charge.
        if matches!(k % sources.len(), 0 | 4) {
            assert!((m - 30.0).abs() < 3.0, "{name}: {m}");
        }
        assert_eq!(a["record"], "accepted", "{name}");
    }
    let e: Value =
        serde_json::from_slice(&std::fs::read(failed.join("broken.csv.error.json")).unwrap())
            .unwrap();
    assert!(e["title"].is_string() && e["detail"].is_string(), "{e}");
    let e: Value =
        serde_json::from_slice(&std::fs::read(failed.join("huge.csv.error.json")).unwrap())
            .unwrap();
    assert_eq!(e["field"], "file");
    assert!(e["detail"].as_str().unwrap().contains("body limit"), "{e}");
    // Recorded exactly once each: the file's name, or its metadata's test id.
    let recs = records(&db);
    assert_eq!(recs.len(), 100, "{recs:?}");
    assert!(recs.iter().all(|r| r.0 == "inbox" && r.2 == "inbox"));
    for (k, _) in expected.iter().enumerate() {
        let stem = format!("drop-{k:03}");
        let n = recs
            .iter()
            .filter(|r| r.1.as_deref() == Some(&stem))
            .count();
        let from_metadata = matches!(k % sources.len(), 4 | 5);
        assert_eq!(n, usize::from(!from_metadata), "{stem}");
    }
    let meta = recs
        .iter()
        .filter(|r| r.1.as_deref() == Some("drop-30kg-0.2m"))
        .count();
    assert_eq!(meta, (0..100).filter(|k| matches!(k % 8, 4 | 5)).count());
    assert!(
        metrics.contains("impactometer_inbox_files_total{outcome=\"done\"} 100")
            && metrics.contains("impactometer_inbox_files_total{outcome=\"failed\"} 2"),
        "{metrics}"
    );
    // A restart sees nothing to do: done/ and failed/ are out of the inbox.
    let child = serve(&inbox, &db, port, &root.join("serve2.log"));
    wait_ready(addr).await;
    tokio::time::sleep(Duration::from_secs_f64(SETTLE_S * 3.0)).await;
    stop(child);
    assert_eq!(records(&db).len(), 100);
    assert_eq!(names(&done).len(), 200);
    let _ = std::fs::remove_dir_all(&root);
}
