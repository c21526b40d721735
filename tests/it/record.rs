//! The impact record: what a record keeps, how it is queried, and that SQLite and
//! PostgreSQL answer the same (the PostgreSQL half runs against the server `.ci/run` starts,
//! named by IMPACTOMETER_TEST_POSTGRES_URL); the writer's queue; the record over HTTP (API
//! key on the traces, CSV, re-identification with another map).

use std::sync::Arc;
use std::time::Duration;

use crate::common::{send, start};
use impactometer::api::Config;
use impactometer::maps::MapFile;
use impactometer::record::writer::{Location, Records};
use impactometer::record::{self, Cursor, Door, NewRecord, Query, Settings, Source, Store, Tags};
use impactometer::service::{IdentifyOptions, Limits, Service};
use impactometer::validation::{measure, Impact, Measurement};
use serde_json::{json, Value};

fn service() -> Service {
    Service::with_strategy_maps(
        vec![crate::common::reference()],
        crate::common::strategy_maps(),
        Limits::local(),
    )
}

/// Real records: simulated impacts identified through the door, with tags and times.
fn new_records(n: usize) -> Vec<NewRecord> {
    let s = service();
    let map = crate::common::reference();
    (0..n)
        .map(|k| {
            let imp = Impact {
                pressure_pa: 100_000.0,
                mass_kg: 15.0 + 5.0 * k as f64,
                velocity_m_s: 1.5 + 0.1 * k as f64,
            };
            let trace = measure(&map.rig, &imp, &Measurement::default(), k).unwrap();
            let opts = IdentifyOptions::default();
            let outcome = s.identify(&trace, &opts).unwrap();
            NewRecord {
                recorded_at_ms: 1_765_000_000_000 + 60_000 * k as i64,
                source: Source {
                    door: if k % 2 == 0 { Door::Http } else { Door::Stream },
                    route: "test".into(),
                    request_id: Some(format!("r{k}")),
                    client: None,
                    stream_sample_index: (k % 2 == 1).then_some(1000 + k as u64),
                    tags: Tags::new(
                        Some(format!("drop-{}", k / 2)),
                        if k % 3 == 0 {
                            vec!["week50".into()]
                        } else {
                            vec![]
                        },
                    )
                    .unwrap(),
                },
                map_id: if k < n / 2 {
                    "reference".into()
                } else {
                    "lab".into()
                },
                map_checksum: map.checksum.clone(),
                strategy_map: Some(("reference".into(), "sha256:x".into())),
                options: impactometer::service::options_json(&opts),
                identification: outcome.identification,
                valve_strategy: outcome.valve_strategy,
                known: outcome.known,
                analysis: outcome.analysis,
                trace,
                compute_time_us: 20.0 + k as f64,
            }
        })
        .collect()
}

/// What every store must do; run on SQLite and on PostgreSQL.
fn contract(store: &mut dyn Store) {
    assert_eq!(store.schema_version().unwrap(), record::latest_version());
    assert_eq!(store.count().unwrap(), 0, "a fresh record");
    let recs = new_records(8);
    let rows: Vec<_> = recs
        .iter()
        .map(|r| record::pack(r, &Settings::default()))
        .collect();
    let ids = store.insert(&rows).unwrap();
    assert_eq!(ids.len(), 8);
    assert!(ids.windows(2).all(|w| w[1] > w[0]));
    // Newest first.
    let every = store_query(
        store,
        Query {
            limit: 100,
            ..Query::default()
        },
    );
    assert_eq!(every.len(), 8);
    assert!(every
        .windows(2)
        .all(|w| w[0].recorded_at >= w[1].recorded_at));
    assert_eq!(every[0].id, ids[7]);
    let s = &every[7];
    assert_eq!(s.test_id.as_deref(), Some("drop-0"));
    assert_eq!(s.labels, vec!["week50"]);
    assert_eq!(s.door, Door::Http);
    assert_eq!(s.recorded_at, "2025-12-06T05:46:40.000Z");
    assert!(s.trace_stored && s.trace_samples > 2500);
    assert_eq!(
        s.strategy.as_deref(),
        Some(recs[0].valve_strategy.as_ref().unwrap().strategy.as_str())
    );
    assert_eq!(s.mass_kg, recs[0].identification.mass_kg);
    // Filters, alone and together.
    assert_eq!(
        count(
            store,
            Query {
                map_id: Some("lab".into()),
                ..Query::default()
            }
        ),
        4
    );
    assert_eq!(
        count(
            store,
            Query {
                test_id: Some("drop-1".into()),
                ..Query::default()
            }
        ),
        2
    );
    assert_eq!(
        count(
            store,
            Query {
                label: Some("week50".into()),
                ..Query::default()
            }
        ),
        3
    );
    assert_eq!(
        count(
            store,
            Query {
                door: Some(Door::Stream),
                ..Query::default()
            }
        ),
        4
    );
    assert_eq!(
        count(
            store,
            Query {
                fit_verdict: Some("good".into()),
                ..Query::default()
            }
        ),
        every
            .iter()
            .filter(|s| s.fit_verdict.as_deref() == Some("good"))
            .count()
    );
    let t2 = 1_765_000_000_000 + 2 * 60_000;
    assert_eq!(
        count(
            store,
            Query {
                from_ms: Some(t2),
                to_ms: Some(t2 + 3 * 60_000),
                ..Query::default()
            }
        ),
        3
    );
    let masses: Vec<f64> = every.iter().map(|s| s.mass_kg).collect();
    let (lo, hi) = (30.0, 40.0);
    assert_eq!(
        count(
            store,
            Query {
                mass_min_kg: Some(lo),
                mass_max_kg: Some(hi),
                ..Query::default()
            }
        ),
        masses.iter().filter(|m| (lo..=hi).contains(*m)).count()
    );
    assert_eq!(
        count(
            store,
            Query {
                map_id: Some("reference".into()),
                door: Some(Door::Http),
                label: Some("week50".into()),
                ..Query::default()
            }
        ),
        every
            .iter()
            .filter(|s| s.map_id == "reference"
                && s.door == Door::Http
                && s.labels.contains(&"week50".to_string()))
            .count()
    );
    // Pages of 3 cover everything once.
    let mut seen = Vec::new();
    let mut before = None;
    loop {
        let page = store_query(
            store,
            Query {
                limit: 3,
                before,
                ..Query::default()
            },
        );
        seen.extend(page.iter().map(|s| s.id));
        if page.len() < 3 {
            break;
        }
        let last = page.last().unwrap();
        before = Some(Cursor {
            recorded_at_ms: record::parse_utc(&last.recorded_at).unwrap(),
            id: last.id,
        });
    }
    assert_eq!(seen, every.iter().map(|s| s.id).collect::<Vec<_>>());
    // One record, its trace bit for bit, its answer as sent.
    let d = store.get(ids[3], true).unwrap().unwrap();
    let t = d.trace.as_ref().unwrap();
    assert!(t
        .force_n
        .iter()
        .zip(&recs[3].trace.force_n)
        .all(|(a, b)| a.to_bits() == b.to_bits()));
    assert_eq!(
        t.piston_acceleration_m_s2,
        recs[3].trace.piston_acceleration_m_s2
    );
    assert_eq!(t.sample_rate_hz, recs[3].trace.sample_rate_hz);
    assert_eq!(
        d.result,
        record::answer_json(&recs[3].identification, recs[3].valve_strategy.as_ref())
    );
    assert_eq!(d.stream_sample_index, Some(1003));
    assert_eq!(d.request_id.as_deref(), Some("r3"));
    assert_eq!(d.options["decide"], "window");
    assert!(store.get(ids[3], false).unwrap().unwrap().trace.is_none());
    assert!(store.get(ids[7] + 1000, false).unwrap().is_none());
    // Deletion takes the labels with it.
    assert!(store.delete(ids[0]).unwrap());
    assert!(!store.delete(ids[0]).unwrap());
    assert_eq!(
        count(
            store,
            Query {
                label: Some("week50".into()),
                ..Query::default()
            }
        ),
        2
    );
    // Retention: by age (as of a "now"), then by count, oldest first.
    let now = 1_765_000_000_000 + 7 * 60_000 + 86_400_000;
    let n = store
        .prune(Some(1.0 + 2.5 * 60_000.0 / 86_400_000.0), None, now)
        .unwrap();
    assert_eq!(
        n, 4,
        "records older than a day and 2.5 minutes before the last"
    );
    assert_eq!(store.prune(None, Some(2), now).unwrap(), 1);
    let left = store_query(
        store,
        Query {
            limit: 100,
            ..Query::default()
        },
    );
    assert_eq!(
        left.iter().map(|s| s.id).collect::<Vec<_>>(),
        vec![ids[7], ids[6]]
    );
    // A trace over the cap: the record without it, and why.
    let small = Settings {
        max_trace_bytes: 1000,
        ..Settings::default()
    };
    let id = store.insert(&[record::pack(&recs[1], &small)]).unwrap()[0];
    let d = store.get(id, true).unwrap().unwrap();
    assert!(d.trace.is_none() && !d.summary.trace_stored);
    assert!(d
        .trace_note
        .unwrap()
        .contains("over the record's cap of 1000 bytes"));
}

fn count(store: &mut dyn Store, q: Query) -> usize {
    store_query(store, Query { limit: 100, ..q }).len()
}

fn store_query(store: &mut dyn Store, q: Query) -> Vec<record::Summary> {
    store.query(&q).unwrap()
}

fn temp(name: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("impactometer-record-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

#[test]
fn sqlite_keeps_and_answers_queries_and_migrates_once() {
    let dir = temp("sqlite");
    let path = dir.join("impacts.sqlite");
    {
        let mut s = record::sqlite::Sqlite::open(&path).unwrap();
        contract(&mut s);
        assert_eq!(s.integrity().unwrap(), "ok");
    }
    // Reopened: the migrations are not applied again, the records are there.
    let mut s = record::sqlite::Sqlite::open(&path).unwrap();
    assert_eq!(s.schema_version().unwrap(), record::latest_version());
    assert_eq!(s.count().unwrap(), 3);
    drop(s);
    // A database from a newer binary is refused with a clear message.
    rusqlite::Connection::open(&path)
        .unwrap()
        .execute("INSERT INTO schema_migrations VALUES (99, 'future', 0)", [])
        .unwrap();
    let e = record::sqlite::Sqlite::open(&path)
        .err()
        .unwrap()
        .to_string();
    assert!(
        e.contains("schema version 99") && e.contains("newer"),
        "{e}"
    );
    std::fs::remove_dir_all(&dir).ok();
}

fn reset_postgres(url: &str) {
    let mut c = postgres::Client::connect(url, postgres::NoTls).unwrap();
    c.batch_execute("DROP TABLE IF EXISTS impact_labels, impacts, schema_migrations")
        .unwrap();
}

#[test]
fn postgresql_answers_as_sqlite_does_and_serves_a_replica_set() {
    let Some(url) = crate::common::postgres_url() else {
        return;
    };
    reset_postgres(&url);
    {
        let mut p = record::postgres::Postgres::connect(&url).unwrap();
        contract(&mut p);
    }
    // Two replicas start together: the schema is made once.
    reset_postgres(&url);
    let handles: Vec<_> = (0..2)
        .map(|_| {
            let u = url.clone();
            std::thread::spawn(move || record::postgres::Postgres::connect(&u).map(|_| ()))
        })
        .collect();
    for h in handles {
        h.join().unwrap().unwrap();
    }
    // Two writers (two replicas) into one record, read from either.
    let a = Records::open(Location::parse(&url), Settings::default()).unwrap();
    let b = Records::open(Location::parse(&url), Settings::default()).unwrap();
    for (i, r) in new_records(6).into_iter().enumerate() {
        assert!(if i % 2 == 0 { a.submit(r) } else { b.submit(r) });
    }
    assert_eq!(a.close().written + b.close().written, 6);
    let c = Records::open(Location::parse(&url), Settings::default()).unwrap();
    assert_eq!(c.count().unwrap(), 6);
    let page = c
        .query(&Query {
            limit: 10,
            ..Query::default()
        })
        .unwrap();
    assert_eq!(page.len(), 6);
    let d = c.get(page[0].id, true).unwrap().unwrap();
    assert!(d.trace.is_some());
    assert!(
        c.describe().contains(":***@") || !url.contains('@'),
        "{}",
        c.describe()
    );
    reset_postgres(&url);
}

#[test]
fn the_writer_never_blocks_counts_what_it_drops_and_loses_nothing_on_close() {
    let dir = temp("writer");
    let at = Location::Sqlite(dir.join("impacts.sqlite"));
    let recs = new_records(2);
    let r = Records::open(
        at.clone(),
        Settings {
            queue: 8,
            ..Settings::default()
        },
    )
    .unwrap();
    let t0 = std::time::Instant::now();
    let mut accepted = 0;
    for i in 0..3000 {
        if r.submit(recs[i % 2].clone()) {
            accepted += 1;
        }
    }
    let submit_s = t0.elapsed().as_secs_f64();
    let s = r.close();
    assert_eq!(s.accepted, accepted);
    assert_eq!(s.accepted + s.dropped_full, 3000);
    assert!(
        s.dropped_full > 0,
        "a queue of 8 overflows under 3000 records at once: {s:?}"
    );
    assert_eq!(
        s.written, s.accepted,
        "close writes every accepted record: {s:?}"
    );
    assert!(!r.submit(recs[0].clone()), "closed");
    assert_eq!(r.stats().dropped_closed, 1);
    eprintln!(
        "3000 submissions in {:.1} ms ({:.2} us each): {s:?}",
        submit_s * 1e3,
        submit_s * 1e6 / 3000.0
    );
    let r = Records::open(at, Settings::default()).unwrap();
    assert_eq!(r.count().unwrap(), accepted);
    // Flush: what was accepted is committed when it returns.
    assert!(r.submit(recs[0].clone()));
    assert!(r.flush(Duration::from_secs(10)));
    assert_eq!(r.count().unwrap(), accepted + 1);
    drop(r);
    std::fs::remove_dir_all(&dir).ok();
}

async fn identify(addr: std::net::SocketAddr, body: &Value, headers: &[(&str, &str)]) -> Value {
    let mut h = vec![("Content-Type", "application/json")];
    h.extend_from_slice(headers);
    let r = send(
        addr,
        "POST",
        "/v1/identify",
        &h,
        &serde_json::to_vec(body).unwrap(),
    )
    .await;
    assert_eq!(r.status, 200, "{}", String::from_utf8_lossy(&r.body));
    r.json()
}

fn trace_json(t: &impactometer::identify::TraceInput) -> Value {
    json!({"sample_rate_hz": t.sample_rate_hz, "force_n": t.force_n,
           "piston_acceleration_m_s2": t.piston_acceleration_m_s2, "initial_gauge_pressure_pa": 100000.0})
}

/// A map of a stiffer rig (the lab's calibrated one, say), built by simulation on a coarse grid.
fn other_map(s: &Service) -> MapFile {
    let mut rig = impactometer::rig::Rig::default();
    rig.contact.stiffness_n_m *= 2.0;
    let mut spec =
        serde_json::to_value(impactometer::maps::SimulationSpec::reference(&rig)).unwrap();
    spec["pressure_nodes_pa"] = json!([100000.0]);
    spec["mass_kg"] = json!({"min": 10.0, "max": 60.0, "count": 11});
    spec["velocity_m_s"] = json!({"min": 1.0, "max": 3.0, "count": 11});
    let req: impactometer::service::BuildMapRequest = serde_json::from_value(json!({
        "id": "stiffer", "rig": rig, "source": {"source": "simulation", "settings": spec}
    }))
    .unwrap();
    s.build_map(req).unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn over_http_the_record_lists_exports_guards_traces_and_reidentifies() {
    let dir = temp("http");
    let srv = start(Config {
        api_key: Some("k3y".into()),
        ..Config::default()
    })
    .await;
    let records = Arc::new(
        Records::open(
            Location::Sqlite(dir.join("impacts.sqlite")),
            Settings::default(),
        )
        .unwrap(),
    );
    srv.state.attach_records(records.clone());
    let map = crate::common::reference();
    let mut sent = Vec::new();
    let mut sent_body = Value::Null;
    for k in 0..4 {
        let imp = Impact {
            pressure_pa: 100_000.0,
            mass_kg: 20.0 + 8.0 * k as f64,
            velocity_m_s: 1.8 + 0.2 * k as f64,
        };
        let t = measure(&map.rig, &imp, &Measurement::default(), 40 + k).unwrap();
        let mut body = trace_json(&t);
        body["test_id"] = json!(format!("drop-{k}"));
        body["labels"] = json!(if k % 2 == 0 {
            vec!["even"]
        } else {
            vec!["odd", "x"]
        });
        sent.push(identify(srv.addr, &body, &[("X-Client", "impactometer-page")]).await);
        sent_body = body;
    }
    // The answer says what the record did; `record: false` keeps an identification out.
    let mut again = sent_body.clone();
    let r = send(
        srv.addr,
        "POST",
        "/v1/identify",
        &[("Content-Type", "application/json")],
        &serde_json::to_vec(&again).unwrap(),
    )
    .await;
    assert_eq!(r.header("x-impact-record"), Some("accepted"));
    again["record"] = json!(false);
    let r = send(
        srv.addr,
        "POST",
        "/v1/identify",
        &[("Content-Type", "application/json")],
        &serde_json::to_vec(&again).unwrap(),
    )
    .await;
    assert_eq!(r.header("x-impact-record"), Some("skipped"));
    assert!(records.flush(Duration::from_secs(10)));
    let extra = records
        .query(&Query {
            limit: 100,
            ..Query::default()
        })
        .unwrap();
    assert_eq!(
        extra.len(),
        5,
        "four, and one more accepted; the skipped one is not kept"
    );
    assert!(records.delete(extra[0].id).unwrap());
    // Reading the record needs the key too.
    send(srv.addr, "GET", "/v1/impacts", &[], b"")
        .await
        .problem(401, "/problems/unauthorized");
    // The listing, newest first, as the answers were sent.
    let page = send(srv.addr, "GET", "/v1/impacts", &[("X-Api-Key", "k3y")], b"")
        .await
        .json();
    let list = page["impacts"].as_array().unwrap();
    assert_eq!(list.len(), 4);
    assert!(page["next_cursor"].is_null());
    for (i, s) in list.iter().rev().enumerate() {
        assert_eq!(s["test_id"], format!("drop-{i}"));
        assert_eq!(s["mass_kg"], sent[i]["mass_kg"]);
        assert_eq!(s["strategy"], sent[i]["valve_strategy"]["strategy"]);
        assert_eq!(s["map_checksum"], map.checksum);
        assert_eq!(s["door"], "http");
    }
    let odd = send(
        srv.addr,
        "GET",
        "/v1/impacts?label=odd&limit=1",
        &[("X-Api-Key", "k3y")],
        b"",
    )
    .await
    .json();
    assert_eq!(odd["impacts"].as_array().unwrap().len(), 1);
    assert_eq!(odd["impacts"][0]["test_id"], "drop-3");
    let cur = odd["next_cursor"].as_str().unwrap().to_string();
    let next = send(
        srv.addr,
        "GET",
        &format!("/v1/impacts?label=odd&limit=1&cursor={cur}"),
        &[("X-Api-Key", "k3y")],
        b"",
    )
    .await
    .json();
    assert_eq!(next["impacts"][0]["test_id"], "drop-1");
    // CSV for the spreadsheet: a header and a line per record.
    let csv = send(
        srv.addr,
        "GET",
        "/v1/impacts?format=csv&door=http",
        &[("X-Api-Key", "k3y")],
        b"",
    )
    .await;
    assert_eq!(csv.status, 200);
    assert!(csv.header("content-type").unwrap().starts_with("text/csv"));
    let text = String::from_utf8(csv.body.clone()).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines[0], record::CSV_HEADER);
    assert_eq!(lines.len(), 5);
    assert!(
        lines[1].contains(",drop-3,odd;x,reference,"),
        "{}",
        lines[1]
    );
    // One record; the trace needs the key.
    let id = list[0]["id"].as_i64().unwrap();
    let one = send(
        srv.addr,
        "GET",
        &format!("/v1/impacts/{id}"),
        &[("X-Api-Key", "k3y")],
        b"",
    )
    .await
    .json();
    assert_eq!(one["client"], "impactometer-page");
    assert!(one["trace"].is_null());
    assert_eq!(one["result"]["mass_kg"], sent[3]["mass_kg"]);
    send(
        srv.addr,
        "GET",
        &format!("/v1/impacts/{id}?trace=true"),
        &[],
        b"",
    )
    .await
    .problem(401, "/problems/unauthorized");
    let with = send(
        srv.addr,
        "GET",
        &format!("/v1/impacts/{id}?trace=true"),
        &[("X-Api-Key", "k3y")],
        b"",
    )
    .await
    .json();
    assert_eq!(
        with["trace"]["force_n"].as_array().unwrap().len(),
        list[0]["trace_samples"].as_u64().unwrap() as usize
    );
    // Re-identification needs the key; with the same map it reproduces what was decided.
    send(
        srv.addr,
        "POST",
        &format!("/v1/impacts/{id}/reidentify"),
        &[],
        b"",
    )
    .await
    .problem(401, "/problems/unauthorized");
    let key = [("X-Api-Key", "k3y")];
    let same = send(
        srv.addr,
        "POST",
        &format!("/v1/impacts/{id}/reidentify"),
        &key,
        b"",
    )
    .await
    .json();
    assert_eq!(same["comparison"]["mass_change"], 0.0);
    assert_eq!(same["comparison"]["now"], same["comparison"]["then"]);
    // With another map: side by side, and the batch over a query adds it up.
    let stiffer = other_map(&srv.state.service);
    srv.state.service.upsert_map(stiffer).unwrap();
    let other = send(
        srv.addr,
        "POST",
        &format!("/v1/impacts/{id}/reidentify?map_id=stiffer"),
        &key,
        b"",
    )
    .await
    .json();
    let c = &other["comparison"];
    assert_eq!(c["now"]["map_id"], "stiffer");
    assert_eq!(c["then"]["map_id"], "reference");
    assert!(
        c["mass_change"].as_f64().unwrap().abs() > 0.01,
        "a stiffer rig reads the trace differently: {c}"
    );
    assert_eq!(other["outcome"]["map_id"], "stiffer");
    let batch = send(
        srv.addr,
        "POST",
        "/v1/impacts/reidentify?map_id=stiffer&recorded_map_id=reference&limit=3",
        &key,
        b"",
    )
    .await
    .json();
    assert_eq!(batch["records"], 3);
    assert_eq!(batch["identified"], 3);
    assert!(batch["next_cursor"].is_string());
    assert!(
        batch["max_abs_mass_change"].as_f64().unwrap()
            >= batch["median_abs_mass_change"].as_f64().unwrap()
    );
    // Bad requests name the field; a missing map is named before anything is read.
    send(
        srv.addr,
        "POST",
        &format!("/v1/impacts/{id}/reidentify?map_id=nope"),
        &key,
        b"",
    )
    .await
    .problem(422, "/problems/unknown-map");
    let p = send(
        srv.addr,
        "GET",
        "/v1/impacts?velocity_min_m_s=inf",
        &[("X-Api-Key", "k3y")],
        b"",
    )
    .await
    .problem(422, "/problems/invalid-field");
    assert_eq!(p["field"], "velocity_min_m_s");
    let p = send(
        srv.addr,
        "POST",
        "/v1/identify",
        &[("Content-Type", "application/json")],
        &serde_json::to_vec(
            &json!({"sample_rate_hz": 50000, "force_n": vec![0.0; 64], "labels": ["has space"]}),
        )
        .unwrap(),
    )
    .await
    .problem(422, "/problems/invalid-field");
    assert_eq!(p["field"], "labels");
    send(
        srv.addr,
        "GET",
        "/v1/impacts/0",
        &[("X-Api-Key", "k3y")],
        b"",
    )
    .await
    .problem(404, "/problems/not-found");
    // Deletion needs the key.
    send(srv.addr, "DELETE", &format!("/v1/impacts/{id}"), &[], b"")
        .await
        .problem(401, "/problems/unauthorized");
    assert_eq!(
        send(srv.addr, "DELETE", &format!("/v1/impacts/{id}"), &key, b"")
            .await
            .status,
        204
    );
    send(
        srv.addr,
        "GET",
        &format!("/v1/impacts/{id}"),
        &[("X-Api-Key", "k3y")],
        b"",
    )
    .await
    .problem(404, "/problems/not-found");
    // The metrics count what was written.
    let m = String::from_utf8(
        send(srv.addr, "GET", "/metrics", &[("X-Api-Key", "k3y")], b"")
            .await
            .body,
    )
    .unwrap();
    assert!(m.contains("impactometer_records_written_total 5"), "{m}");
    assert!(m.contains("impactometer_records_dropped_total 0"));
    drop(srv.stop);
    records.close();
    std::fs::remove_dir_all(&dir).ok();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_server_without_a_record_says_so() {
    let srv = start(Config::default()).await;
    let body = std::fs::read(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/fixtures/trace-30kg-0.2m-150kPa.json"
    ))
    .unwrap();
    let r = send(
        srv.addr,
        "POST",
        "/v1/identify",
        &[("Content-Type", "application/json")],
        &body,
    )
    .await;
    assert_eq!(r.header("x-impact-record"), Some("off"));
    for (m, p) in [
        ("GET", "/v1/impacts"),
        ("GET", "/v1/impacts/1"),
        ("POST", "/v1/impacts/1/reidentify"),
        ("POST", "/v1/impacts/reidentify"),
        ("DELETE", "/v1/impacts/1"),
    ] {
        send(srv.addr, m, p, &[], b"")
            .await
            .problem(404, "/problems/no-record");
    }
    drop(srv.stop);
}

fn bin(args: &[&str]) -> std::process::Output {
    std::process::Command::new(env!("CARGO_BIN_EXE_impactometer"))
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .args(args)
        .output()
        .unwrap()
}

fn ok_text(args: &[&str]) -> String {
    let out = bin(args);
    assert!(
        out.status.success(),
        "{args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).unwrap()
}

#[test]
fn the_cli_records_lists_exports_shows_reidentifies_and_prunes() {
    let dir = temp("cli");
    let db = dir.join("impacts.sqlite");
    let db = db.to_str().unwrap();
    let fixture = "tests/fixtures/trace-30kg-0.2m-150kPa.json";
    let first: Value = serde_json::from_str(&ok_text(&[
        "identify",
        fixture,
        "--record",
        db,
        "--test-id",
        "d1",
        "--label",
        "a,b",
    ]))
    .unwrap();
    ok_text(&[
        "identify",
        "tests/fixtures/trace-30kg-0.2m-150kPa.csv",
        "--pressure-pa",
        "150000",
        "--record",
        db,
        "--test-id",
        "d2",
        "--decide",
        "anytime",
    ]);
    let table = ok_text(&["impacts", "list", "--db", db]);
    let lines: Vec<&str> = table.lines().collect();
    assert_eq!(lines.len(), 3, "{table}");
    assert!(
        lines[1].contains("d2") && lines[2].contains("d1") && lines[2].contains("cli"),
        "{table}"
    );
    let page: Value = serde_json::from_str(&ok_text(&[
        "impacts", "list", "--db", db, "--format", "json", "--label", "a",
    ]))
    .unwrap();
    assert_eq!(page["impacts"].as_array().unwrap().len(), 1);
    let id = page["impacts"][0]["id"].as_i64().unwrap().to_string();
    assert_eq!(page["impacts"][0]["mass_kg"], first["mass_kg"]);
    let out = dir.join("export.csv");
    ok_text(&[
        "impacts",
        "list",
        "--db",
        db,
        "--format",
        "csv",
        "-o",
        out.to_str().unwrap(),
    ]);
    let csv = std::fs::read_to_string(&out).unwrap();
    assert_eq!(csv.lines().next(), Some(record::CSV_HEADER));
    assert_eq!(csv.lines().count(), 3);
    let shown: Value =
        serde_json::from_str(&ok_text(&["impacts", "show", &id, "--db", db, "--trace"])).unwrap();
    assert_eq!(shown["result"], first);
    assert_eq!(
        shown["client"],
        format!("impactometer {}", env!("CARGO_PKG_VERSION"))
    );
    assert!(shown["trace"]["force_n"].as_array().unwrap().len() > 2000);
    // Identified again with the same map: what was decided then, for both (the anytime one too).
    let again: Value = serde_json::from_str(&ok_text(&[
        "impacts",
        "reidentify",
        "--db",
        db,
        "--map",
        "maps/reference.json",
    ]))
    .unwrap();
    assert_eq!(again["records"], 2);
    assert_eq!(again["identified"], 2);
    assert_eq!(again["max_abs_mass_change"], 0.0, "{again}");
    assert_eq!(again["strategy_changes"], 0);
    // Filters are checked as over HTTP, named as flags.
    let bad = bin(&["impacts", "list", "--db", db, "--from", "last week"]);
    assert!(!bad.status.success());
    assert!(
        String::from_utf8_lossy(&bad.stderr).contains("--from: got \"last week\""),
        "{}",
        String::from_utf8_lossy(&bad.stderr)
    );
    let missing = bin(&[
        "impacts",
        "list",
        "--db",
        dir.join("none.sqlite").to_str().unwrap(),
    ]);
    assert!(String::from_utf8_lossy(&missing.stderr).contains("no record there"));
    // Delete and prune.
    ok_text(&["impacts", "delete", &id, "--db", db]);
    assert!(!bin(&["impacts", "delete", &id, "--db", db])
        .status
        .success());
    ok_text(&["identify", fixture, "--record", db]);
    let out = bin(&["impacts", "prune", "--db", db, "--max-records", "1"]);
    assert!(String::from_utf8_lossy(&out.stderr).contains("deleted 1 records"));
    assert_eq!(ok_text(&["impacts", "list", "--db", db]).lines().count(), 2);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn the_shipped_trace_packs_losslessly_to_under_nine_tenths() {
    // The README's figure: the 1%-noise simulated fixture packs to about 0.85 of its raw f64
    // size (noisy mantissas compress little; real ADC data packs better).
    let t: Value = serde_json::from_slice(
        &std::fs::read(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/tests/fixtures/trace-30kg-0.2m-150kPa.json"
        ))
        .unwrap(),
    )
    .unwrap();
    let ch = |k: &str| -> Vec<f64> {
        t[k].as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect()
    };
    let (f, a) = (ch("force_n"), ch("piston_acceleration_m_s2"));
    let packed = record::encode_trace(&[&f, &a]);
    let ratio = packed.len() as f64 / ((f.len() + a.len()) * 8) as f64;
    eprintln!(
        "{} samples x 2 channels pack to {} bytes: {ratio:.3} of raw",
        f.len(),
        packed.len()
    );
    assert!(ratio < 0.9, "{ratio}");
    let back = record::decode_trace(&packed, 2, f.len()).unwrap();
    assert_eq!(back, vec![f, a]);
}
