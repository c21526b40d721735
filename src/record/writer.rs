//! Keeping the record without delaying an answer: a door hands a [`NewRecord`] to
//! [`Records::submit`], which stamps the time and puts it on a bounded queue (a full queue
//! drops the record and counts it: an answer never waits for the database). One writer
//! thread, at a lower scheduling priority than the identifications, packs the records (the
//! trace compression happens there) and writes them in batches, one transaction each;
//! [`Records::close`] writes everything accepted before it returns (a clean shutdown loses
//! nothing). A process killed outright loses at most the records not yet committed: the
//! queue and the batch being written, at most `queue + batch` records.
//!
//! The writer gives way to the answers: it runs SCHED_IDLE, and while the service says it is
//! busy ([`Records::set_busy`]: identifications in flight) it holds each batch back for up to
//! `yield_ms`, so that under full load the record costs the identification about one batch's
//! work (a few ms) per `yield_ms`; what the queue cannot hold meanwhile is dropped and counted.
//!
//! Reads (queries, a record, deletions) take a connection of their own from a small pool, so
//! they never wait for the writer (SQLite in WAL mode; PostgreSQL).

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{self, Receiver, RecvTimeoutError, SyncSender, TrySendError};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use super::{pack, Detail, NewRecord, Query, RecordError, Settings, Store, Summary};

pub use super::location::Location;

/// Counters of the record.
#[derive(Debug, Default)]
pub struct Counters {
    /// Records accepted onto the queue.
    pub accepted: AtomicU64,
    /// Records committed.
    pub written: AtomicU64,
    /// Records dropped because the queue was full.
    pub dropped_full: AtomicU64,
    /// Records dropped because the record was closed.
    pub dropped_closed: AtomicU64,
    /// Records lost to a failed write.
    pub failed: AtomicU64,
    /// Records deleted by the retention policy.
    pub pruned: AtomicU64,
    /// Records on the queue now.
    pub queued: AtomicU64,
    /// Records deleted to keep the record within its byte budget.
    pub pruned_for_space: AtomicU64,
    /// Bytes the record took on disk at the last look.
    pub disk_bytes: AtomicU64,
}

/// A snapshot of [`Counters`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize)]
pub struct Stats {
    /// Accepted onto the queue.
    pub accepted: u64,
    /// Committed.
    pub written: u64,
    /// Dropped, queue full.
    pub dropped_full: u64,
    /// Dropped, record closed.
    pub dropped_closed: u64,
    /// Lost to a failed write.
    pub failed: u64,
    /// Deleted by the retention policy.
    pub pruned: u64,
    /// Deleted to stay within the byte budget.
    pub pruned_for_space: u64,
    /// Bytes on disk at the last look (database and log).
    pub disk_bytes: u64,
}

enum Msg {
    Record(Box<NewRecord>),
    Flush(mpsc::Sender<()>),
    Stop,
}

/// The record: a writer thread behind a bounded queue, and a pool of read connections.
pub struct Records {
    location: Location,
    settings: Settings,
    tx: Mutex<Option<SyncSender<Msg>>>,
    writer: Mutex<Option<JoinHandle<()>>>,
    counters: Arc<Counters>,
    last_error: Arc<Mutex<Option<String>>>,
    readers: Mutex<Vec<Box<dyn Store>>>,
    backend: &'static str,
    busy: Busy,
}

/// Whether the service is busy now (set by the adapter that owns the record).
type Busy = Arc<std::sync::RwLock<Option<Box<dyn Fn() -> bool + Send + Sync>>>>;

pub use super::calendar::now_ms;

/// After a write: the log checkpointed, and past 90% of the byte budget the oldest records
/// deleted down to 75% of it (counted).
fn keep_within_budget(store: &mut dyn Store, settings: &Settings, counters: &Counters) {
    let _ = store.checkpoint();
    let Ok(f) = store.footprint() else { return };
    counters.disk_bytes.store(f.total_bytes, Ordering::Relaxed);
    let Some(max) = settings.max_bytes else {
        return;
    };
    if f.total_bytes.max(f.live_bytes) * 10 > max * 9 {
        if let Ok(n) = store.shrink(max / 4 * 3) {
            counters.pruned_for_space.fetch_add(n, Ordering::Relaxed);
        }
        if let Ok(f) = store.footprint() {
            counters.disk_bytes.store(f.total_bytes, Ordering::Relaxed);
        }
    }
}

/// How often the writer applies the retention policy.
pub const PRUNE_EVERY: Duration = Duration::from_secs(60);

impl Records {
    /// Opens the record at `location` (creating and migrating it), starts its writer and
    /// applies the retention policy once.
    pub fn open(location: Location, settings: Settings) -> Result<Records, RecordError> {
        let mut store = location.open()?;
        let backend = store.backend();
        let counters = Arc::new(Counters::default());
        let pruned = store.prune(settings.retention_days, settings.max_records, now_ms())?;
        counters.pruned.fetch_add(pruned, Ordering::Relaxed);
        keep_within_budget(store.as_mut(), &settings, &counters);
        let (tx, rx) = mpsc::sync_channel(settings.queue.max(1));
        let last_error = Arc::new(Mutex::new(None));
        let (c, e, l) = (counters.clone(), last_error.clone(), location.clone());
        let busy: Busy = Default::default();
        let b = busy.clone();
        let writer = std::thread::Builder::new()
            .name("impact-record".into())
            .spawn(move || {
                lower_priority();
                write_loop(l, store, rx, settings, c, e, b)
            })
            .map_err(|e| RecordError::Database(format!("the writer thread: {e}")))?;
        Ok(Records {
            location,
            settings,
            tx: Mutex::new(Some(tx)),
            writer: Mutex::new(Some(writer)),
            counters,
            last_error,
            readers: Mutex::new(Vec::new()),
            backend,
            busy,
        })
    }

    /// Tells the writer how to see that the service is busy (for example: identifications in
    /// flight): it then holds batches back (see the module docs).
    pub fn set_busy(&self, probe: impl Fn() -> bool + Send + Sync + 'static) {
        *self.busy.write().unwrap_or_else(|p| p.into_inner()) = Some(Box::new(probe));
    }

    /// `sqlite` or `postgresql`.
    pub fn backend(&self) -> &'static str {
        self.backend
    }

    /// Where it lives, for logs.
    pub fn describe(&self) -> String {
        self.location.describe()
    }

    /// The settings.
    pub fn settings(&self) -> &Settings {
        &self.settings
    }

    /// Puts a record on the queue without waiting: stamped with the time now; dropped and
    /// counted when the queue is full or the record closed. Whether it was accepted.
    pub fn submit(&self, mut rec: NewRecord) -> bool {
        rec.recorded_at_ms = now_ms();
        let tx = self.tx.lock().unwrap_or_else(|p| p.into_inner()).clone();
        let Some(tx) = tx else {
            self.counters.dropped_closed.fetch_add(1, Ordering::Relaxed);
            return false;
        };
        // Counted as queued before it is sent: the writer may take it (and count it off)
        // before `try_send` returns, and a count taken off first would wrap below zero and
        // make `has_room` refuse every record until it came back.
        self.counters.queued.fetch_add(1, Ordering::SeqCst);
        match tx.try_send(Msg::Record(Box::new(rec))) {
            Ok(()) => {
                self.counters.accepted.fetch_add(1, Ordering::Relaxed);
                true
            }
            Err(e) => {
                self.counters.queued.fetch_sub(1, Ordering::SeqCst);
                let counter = match e {
                    TrySendError::Full(_) => &self.counters.dropped_full,
                    TrySendError::Disconnected(_) => &self.counters.dropped_closed,
                };
                counter.fetch_add(1, Ordering::Relaxed);
                false
            }
        }
    }

    /// Waits until every record accepted so far is committed (or `timeout` passes).
    pub fn flush(&self, timeout: Duration) -> bool {
        let tx = self.tx.lock().unwrap_or_else(|p| p.into_inner()).clone();
        let Some(tx) = tx else { return true };
        let (ack, done) = mpsc::channel();
        let deadline = Instant::now() + timeout;
        let mut msg = Msg::Flush(ack);
        loop {
            match tx.try_send(msg) {
                Ok(()) => break,
                Err(TrySendError::Full(m)) => {
                    if Instant::now() >= deadline {
                        return false;
                    }
                    msg = m;
                    std::thread::sleep(Duration::from_millis(1));
                }
                Err(TrySendError::Disconnected(_)) => return true,
            }
        }
        done.recv_timeout(deadline.saturating_duration_since(Instant::now()))
            .is_ok()
    }

    /// Stops taking records, writes every one accepted, and stops the writer; the counters
    /// at the end. Later submissions are dropped (and counted).
    pub fn close(&self) -> Stats {
        let tx = self.tx.lock().unwrap_or_else(|p| p.into_inner()).take();
        if let Some(tx) = tx {
            // Blocking: the stop goes behind every accepted record.
            let _ = tx.send(Msg::Stop);
        }
        if let Some(h) = self.writer.lock().unwrap_or_else(|p| p.into_inner()).take() {
            let _ = h.join();
        }
        self.stats()
    }

    /// The counters now.
    pub fn stats(&self) -> Stats {
        let c = &self.counters;
        Stats {
            accepted: c.accepted.load(Ordering::Relaxed),
            written: c.written.load(Ordering::Relaxed),
            dropped_full: c.dropped_full.load(Ordering::Relaxed),
            dropped_closed: c.dropped_closed.load(Ordering::Relaxed),
            failed: c.failed.load(Ordering::Relaxed),
            pruned: c.pruned.load(Ordering::Relaxed),
            pruned_for_space: c.pruned_for_space.load(Ordering::Relaxed),
            disk_bytes: c.disk_bytes.load(Ordering::Relaxed),
        }
    }

    /// The byte budget (`None`: none).
    pub fn max_bytes(&self) -> Option<u64> {
        self.settings.max_bytes
    }

    /// Records accepted and not yet committed.
    pub fn pending(&self) -> u64 {
        let s = self.stats();
        s.accepted.saturating_sub(s.written + s.failed)
    }

    /// The last write error, if any.
    pub fn last_error(&self) -> Option<String> {
        self.last_error
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .clone()
    }

    fn with_reader<T>(
        &self,
        f: impl FnOnce(&mut dyn Store) -> Result<T, RecordError>,
    ) -> Result<T, RecordError> {
        let taken = self.readers.lock().unwrap_or_else(|p| p.into_inner()).pop();
        let mut store = match taken {
            Some(s) => s,
            None => self.location.open()?,
        };
        let r = f(store.as_mut());
        // A connection that failed may be broken: open a new one next time.
        if r.is_ok() {
            let mut idle = self.readers.lock().unwrap_or_else(|p| p.into_inner());
            if idle.len() < 4 {
                idle.push(store);
            }
        }
        r
    }

    /// A page of summaries, newest first.
    pub fn query(&self, q: &Query) -> Result<Vec<Summary>, RecordError> {
        self.with_reader(|s| s.query(q))
    }

    /// One record.
    pub fn get(&self, id: i64, with_trace: bool) -> Result<Option<Detail>, RecordError> {
        self.with_reader(|s| s.get(id, with_trace))
    }

    /// Deletes one record.
    pub fn delete(&self, id: i64) -> Result<bool, RecordError> {
        self.with_reader(|s| s.delete(id))
    }

    /// Number of records.
    pub fn count(&self) -> Result<u64, RecordError> {
        self.with_reader(|s| s.count())
    }

    /// Applies the retention policy now.
    pub fn prune(&self) -> Result<u64, RecordError> {
        let n = self.with_reader(|s| {
            s.prune(
                self.settings.retention_days,
                self.settings.max_records,
                now_ms(),
            )
        })?;
        self.counters.pruned.fetch_add(n, Ordering::Relaxed);
        Ok(n)
    }

    /// The schema version.
    pub fn schema_version(&self) -> Result<i64, RecordError> {
        self.with_reader(|s| s.schema_version())
    }
}

impl Drop for Records {
    fn drop(&mut self) {
        self.close();
    }
}

impl super::RecordSink for Records {
    fn submit(&self, rec: NewRecord) -> bool {
        Records::submit(self, rec)
    }
    fn has_room(&self) -> bool {
        self.counters.queued.load(Ordering::SeqCst) < self.settings.queue.max(1) as u64
    }
    fn dropped(&self) {
        self.counters.dropped_full.fetch_add(1, Ordering::Relaxed);
    }
}

/// The writer runs behind the identifications: on Linux it is scheduled SCHED_IDLE (it runs
/// only on CPU time nothing else wants; failing that, nice 19), so under full load the cores
/// go to answers and the queue, not an answer, waits (and overflows, counted).
fn lower_priority() {
    crate::priority::idle_this_thread();
}

fn write_loop(
    location: Location,
    mut store: Box<dyn Store>,
    rx: Receiver<Msg>,
    settings: Settings,
    counters: Arc<Counters>,
    last_error: Arc<Mutex<Option<String>>>,
    busy: Busy,
) {
    let is_busy = || {
        busy.read()
            .ok()
            .and_then(|b| b.as_ref().map(|f| f()))
            .unwrap_or(false)
    };
    let mut next_prune = Instant::now() + PRUNE_EVERY;
    let mut batch: Vec<Box<NewRecord>> = Vec::with_capacity(settings.batch);
    let mut acks: Vec<mpsc::Sender<()>> = Vec::new();
    let write = |store: &mut Box<dyn Store>, batch: &mut Vec<Box<NewRecord>>| {
        if batch.is_empty() {
            return;
        }
        let rows: Vec<_> = batch.iter().map(|r| pack(r, &settings)).collect();
        // Transactions of at most `batch_bytes`: the log grows by at most that much between
        // checkpoints.
        let mut chunks: Vec<&[super::Row]> = Vec::new();
        let (mut from, mut bytes) = (0, 0usize);
        for (i, r) in rows.iter().enumerate() {
            let b = r.trace.as_ref().map_or(0, Vec::len) + 4096;
            if i > from && bytes + b > settings.batch_bytes() {
                chunks.push(&rows[from..i]);
                (from, bytes) = (i, 0);
            }
            bytes += b;
        }
        chunks.push(&rows[from..]);
        for chunk in chunks {
            let n = chunk.len() as u64;
            let mut result = store.insert(chunk);
            if result.is_err() {
                // One retry on a fresh connection (a restarted server, a dropped socket).
                std::thread::sleep(Duration::from_millis(200));
                if let Ok(fresh) = location.open() {
                    *store = fresh;
                }
                result = store.insert(chunk);
            }
            match result {
                Ok(_) => {
                    counters.written.fetch_add(n, Ordering::Relaxed);
                }
                Err(e) => {
                    counters.failed.fetch_add(n, Ordering::Relaxed);
                    *last_error.lock().unwrap_or_else(|p| p.into_inner()) = Some(e.to_string());
                }
            }
            keep_within_budget(store.as_mut(), &settings, &counters);
        }
        batch.clear();
    };
    loop {
        let wait = next_prune.saturating_duration_since(Instant::now());
        let first = match rx.recv_timeout(wait) {
            Ok(m) => Some(m),
            Err(RecvTimeoutError::Timeout) => None,
            Err(RecvTimeoutError::Disconnected) => Some(Msg::Stop),
        };
        let mut stop = false;
        let take = |m: Msg,
                    batch: &mut Vec<Box<NewRecord>>,
                    acks: &mut Vec<mpsc::Sender<()>>,
                    stop: &mut bool| {
            match m {
                Msg::Record(r) => {
                    counters.queued.fetch_sub(1, Ordering::SeqCst);
                    batch.push(r)
                }
                Msg::Flush(a) => acks.push(a),
                Msg::Stop => *stop = true,
            }
        };
        if let Some(m) = first {
            take(m, &mut batch, &mut acks, &mut stop);
            // Give way while the service is busy, up to yield_ms (not when asked to flush or
            // stop).
            let held = Instant::now();
            let hold = Duration::from_millis(settings.yield_ms);
            while !stop && acks.is_empty() && held.elapsed() < hold && is_busy() {
                std::thread::sleep(Duration::from_millis(10));
            }
            while batch.len() < settings.batch.max(1) {
                match rx.try_recv() {
                    Ok(m) => take(m, &mut batch, &mut acks, &mut stop),
                    Err(_) => break,
                }
            }
        }
        write(&mut store, &mut batch);
        for a in acks.drain(..) {
            let _ = a.send(());
        }
        if stop {
            // Records a submit sent after the stop (it cloned the sender before close took it).
            while let Ok(Msg::Record(r)) = rx.try_recv() {
                batch.push(r);
                if batch.len() >= settings.batch.max(1) {
                    write(&mut store, &mut batch);
                }
            }
            write(&mut store, &mut batch);
            return;
        }
        if Instant::now() >= next_prune {
            next_prune = Instant::now() + PRUNE_EVERY;
            if let Ok(n) = store.prune(settings.retention_days, settings.max_records, now_ms()) {
                counters.pruned.fetch_add(n, Ordering::Relaxed);
            }
        }
    }
}
