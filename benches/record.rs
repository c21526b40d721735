//! Criterion benches of the impact record (issue target: a query over 100,000 records by time
//! range and map answers within 50 ms). The records are real ones (an identification of a
//! simulated impact through the library door, packed as the writer packs it), 100,000 of
//! them over 30 days and 4 maps, in an SQLite file; the baseline in the same run is one page
//! with no filter (the newest 100).

use criterion::{criterion_group, criterion_main, Criterion};
use impactometer::maps::MapFile;
use impactometer::record::sqlite::Sqlite;
use impactometer::record::{self, Door, Query, Settings, Source, Store, Tags};
use impactometer::service::{IdentifyOptions, Limits, Service};
use impactometer::study::identification::{measure, Impact, Measurement};
use std::hint::black_box;

const RECORDS: usize = 100_000;
const DAY_MS: i64 = 86_400_000;

fn bench(c: &mut Criterion) {
    let bytes =
        std::fs::read(concat!(env!("CARGO_MANIFEST_DIR"), "/maps/reference.json")).expect("map");
    let map = MapFile::from_bytes(&bytes, "reference").expect("valid map");
    let imp = Impact {
        pressure_pa: 100_000.0,
        mass_kg: 31.7,
        velocity_m_s: 2.23,
    };
    let trace = measure(&map.rig, &imp, &Measurement::default(), 3).expect("trace");
    let service = Service::new(vec![map], None, Limits::default());
    let opts = IdentifyOptions::default();
    let outcome = service.identify(&trace, &opts).expect("identifies");
    let rec = record::NewRecord {
        recorded_at_ms: 0,
        source: Source {
            door: Door::Http,
            route: "POST /v1/identify".into(),
            request_id: Some("0".into()),
            client: None,
            stream_sample_index: None,
            tags: Tags::default(),
        },
        map_id: "reference".into(),
        map_checksum: "sha256:0".into(),
        strategy_map: None,
        options: impactometer::service::options_json(&opts),
        identification: outcome.identification.clone(),
        valve_strategy: outcome.valve_strategy.clone(),
        known: outcome.known,
        analysis: outcome.analysis.clone(),
        trace: trace.clone(),
        compute_time_us: 20.0,
    };
    let settings = Settings {
        // The traces are left out of the bulk rows (the query never reads them); one packed
        // trace is measured below.
        max_trace_bytes: 0,
        ..Settings::default()
    };
    let template = record::pack(&rec, &settings);
    let dir = std::env::temp_dir().join(format!("impactometer-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("temp dir");
    let path = dir.join("impacts.sqlite");
    let _ = std::fs::remove_file(&path);
    let mut store = Sqlite::open(&path).expect("opens");
    let t0 = 1_767_225_600_000i64; // 2026-01-01
    let maps = ["reference", "lab-a", "lab-b", "lab-c"];
    let mut rows = Vec::with_capacity(5000);
    for i in 0..RECORDS {
        let mut r = template.clone();
        r.recorded_at_ms = t0 + (i as i64) * 30 * DAY_MS / RECORDS as i64;
        r.summary.map_id = maps[i % 4].into();
        r.summary.mass_kg = 10.0 + (i % 50) as f64;
        r.summary.test_id = Some(format!("drop-{}", i / 10));
        rows.push(r);
        if rows.len() == 5000 {
            store.insert(&rows).expect("inserts");
            rows.clear();
        }
    }
    assert_eq!(store.count().expect("counts"), RECORDS as u64);

    let mut g = c.benchmark_group("record");
    g.bench_function("baseline_newest_100", |b| {
        b.iter(|| {
            store
                .query(black_box(&Query {
                    limit: 100,
                    ..Query::default()
                }))
                .expect("queries")
        })
    });
    // One day in the middle of the month, one map: ~830 matching records, the newest 100.
    let day = Query {
        from_ms: Some(t0 + 14 * DAY_MS),
        to_ms: Some(t0 + 15 * DAY_MS),
        map_id: Some("lab-b".into()),
        limit: 100,
        ..Query::default()
    };
    assert_eq!(store.query(&day).expect("queries").len(), 100);
    g.bench_function("time_range_and_map_100k_records", |b| {
        b.iter(|| store.query(black_box(&day)).expect("queries"))
    });
    // The whole month of one map, with a mass range: scans a quarter of the records.
    let month = Query {
        from_ms: Some(t0),
        to_ms: Some(t0 + 30 * DAY_MS),
        map_id: Some("lab-a".into()),
        mass_min_kg: Some(40.0),
        mass_max_kg: Some(45.0),
        limit: 1000,
        ..Query::default()
    };
    g.bench_function("month_map_and_mass_range_1000_rows", |b| {
        b.iter(|| store.query(black_box(&month)).expect("queries"))
    });
    // The door's share of recording, on the answer's path: the record made and handed over
    // (here to a sink that drops it, as a full queue does).
    struct Drop0;
    impl impactometer::service::RecordSink for Drop0 {
        fn submit(&self, rec: record::NewRecord) -> bool {
            drop(black_box(rec));
            false
        }
    }
    service.set_record_sink(Some(std::sync::Arc::new(Drop0)));
    g.bench_function("door_record_call_on_the_answer_path", |b| {
        b.iter_batched(
            || rec.trace.clone(),
            |t| service.record(rec.source.clone(), &opts, t, &outcome, 20.0),
            criterion::BatchSize::SmallInput,
        )
    });
    g.bench_function("baseline_identify_same_trace", |b| {
        b.iter(|| {
            service
                .identify(black_box(&rec.trace), &opts)
                .expect("identifies")
        })
    });
    g.bench_function("pack_one_record_with_its_trace", |b| {
        b.iter(|| record::pack(black_box(&rec), &Settings::default()))
    });
    // The writer's throughput: 500 records (each with its 2 x 2,651-sample trace) through
    // the queue into a fresh file, until committed.
    g.sample_size(10);
    g.bench_function("writer_500_records_with_traces", |b| {
        b.iter_custom(|iters| {
            let mut total = std::time::Duration::ZERO;
            for i in 0..iters {
                let p = dir.join(format!("w{i}.sqlite"));
                let r = impactometer::record::writer::Records::open(
                    impactometer::record::writer::Location::Sqlite(p.clone()),
                    Settings {
                        queue: 1000,
                        ..Settings::default()
                    },
                )
                .expect("opens");
                let t = std::time::Instant::now();
                for _ in 0..500 {
                    assert!(r.submit(rec.clone()));
                }
                assert_eq!(r.close().written, 500);
                total += t.elapsed();
                drop(r);
                for ext in ["", "-wal", "-shm"] {
                    let _ = std::fs::remove_file(format!("{}{ext}", p.display()));
                }
            }
            total
        })
    });
    g.finish();
    drop(store);
    let _ = std::fs::remove_dir_all(&dir);
}

criterion_group!(benches, bench);
criterion_main!(benches);
