//! The inbox folder (`serve --inbox DIR`): the DAQ software saves each test's file there; the
//! server identifies it through the door once the file has stopped changing, records it, and
//! moves it to `done/` beside its answer (`NAME.identification.json`) or to `failed/` beside
//! the problem (`NAME.error.json`).
//!
//! A file is read once its size and modification time have stayed the same for the settle
//! time (and it was last modified at least that long ago), so a file still being written is
//! not read early. Hidden files, `*.tmp` and `*.part` are never read (write-then-rename
//! writers are safe at any settle time). A file is identified at most once: it leaves the
//! folder (into `done/` or `failed/`) before it is recorded, so a restart does not see it
//! again. Files over the body limit go to `failed/` unread. The reading and identifying run
//! on the identification slots, as HTTP identifications do; a file that finds every slot
//! busy is left where it is and tried again at the next look.

use std::collections::{HashMap, HashSet};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant, SystemTime};

use serde::Serialize;

use super::error::{ApiError, Problem};
use super::handlers::{answer, IdentifyRequest, RecordingImpactResponse};
use super::{AppState, Work};
use crate::record::{Door, Source};
use crate::service::{DefaultDecide, IdentifyParams};

/// The extensions read (lower case): the JSON trace, CSV, UFF, TDMS, MAT, MDF4.
pub const EXTENSIONS: [&str; 10] = [
    "json", "csv", "tsv", "txt", "uff", "unv", "tdms", "mat", "mf4", "mdf",
];

/// How the inbox is watched.
#[derive(Debug, Clone, PartialEq)]
pub struct InboxConfig {
    /// The folder.
    pub dir: PathBuf,
    /// How often it is looked at.
    pub poll: Duration,
    /// How long a file must stay unchanged before it is read.
    pub settle: Duration,
}

impl InboxConfig {
    /// Makes the folder and its `done/` and `failed/` when missing.
    pub fn open(&self) -> Result<(), String> {
        for d in [
            self.dir.clone(),
            self.dir.join("done"),
            self.dir.join("failed"),
        ] {
            std::fs::create_dir_all(&d).map_err(|e| format!("--inbox {}: {e}", d.display()))?;
        }
        Ok(())
    }
}

/// What is written beside a file identified (`NAME.identification.json`): the file, the
/// test id it was recorded under, and every impact it holds as
/// `POST /v1/identify?recording=true` answers them.
#[derive(Debug, Serialize)]
pub struct InboxAnswer {
    /// The file's name as it arrived.
    pub file: String,
    /// The test id (from the file's metadata, else its name without the extension); with
    /// several impacts the record keeps it with `#N` appended.
    pub test_id: Option<String>,
    /// The impacts, in order.
    pub impacts: Vec<RecordingImpactResponse>,
    /// Compute time (us).
    pub compute_time_us: f64,
    /// Whether the impacts were handed to the record (`accepted`, `dropped`, `off`).
    pub record: &'static str,
}

/// What is written beside a file that failed (`NAME.error.json`).
#[derive(Debug, Serialize)]
pub struct InboxError {
    /// The file's name as it arrived.
    pub file: String,
    /// The problem, as HTTP states it (title, detail, field).
    #[serde(flatten)]
    pub problem: Problem,
}

/// A file seen unchanged since `since`.
struct Seen {
    len: u64,
    mtime: SystemTime,
    since: Instant,
}

/// Watches the inbox until the server stops.
pub fn spawn(state: Arc<AppState>, cfg: InboxConfig) -> tokio::task::JoinHandle<()> {
    tokio::spawn(async move {
        let stopping = state.stopping();
        tokio::pin!(stopping);
        let busy: Arc<Mutex<HashSet<PathBuf>>> = Arc::default();
        let mut seen: HashMap<PathBuf, Seen> = HashMap::new();
        let parallel = state.config.identify_slots.max(1);
        loop {
            tokio::select! {
                _ = tokio::time::sleep(cfg.poll) => {}
                _ = &mut stopping => return,
            }
            let dir = cfg.dir.clone();
            let Ok(files) = tokio::task::spawn_blocking(move || candidates(&dir)).await else {
                continue;
            };
            seen.retain(|p, _| files.iter().any(|(q, ..)| q == p));
            for (path, len, mtime) in files {
                let s = seen.entry(path.clone()).or_insert(Seen {
                    len,
                    mtime,
                    since: Instant::now(),
                });
                if (s.len, s.mtime) != (len, mtime) {
                    *s = Seen {
                        len,
                        mtime,
                        since: Instant::now(),
                    };
                    continue;
                }
                let old = SystemTime::now()
                    .duration_since(mtime)
                    .is_ok_and(|d| d >= cfg.settle);
                if s.since.elapsed() < cfg.settle || !old {
                    continue;
                }
                {
                    let mut b = busy.lock().unwrap_or_else(|p| p.into_inner());
                    if b.len() >= parallel || !b.insert(path.clone()) {
                        continue;
                    }
                }
                let (state, busy, cfg) = (state.clone(), busy.clone(), cfg.clone());
                tokio::spawn(async move {
                    process(&state, &cfg, &path, len).await;
                    busy.lock().unwrap_or_else(|p| p.into_inner()).remove(&path);
                });
            }
        }
    })
}

/// The inbox's files that may be read: (path, size, modification time).
fn candidates(dir: &Path) -> Vec<(PathBuf, u64, SystemTime)> {
    let Ok(rd) = std::fs::read_dir(dir) else {
        return Vec::new();
    };
    rd.flatten()
        .filter_map(|e| {
            let name = e.file_name().to_string_lossy().to_string();
            let lower = name.to_ascii_lowercase();
            let ext = lower.rsplit('.').next().unwrap_or("");
            if name.starts_with('.')
                || !lower.contains('.')
                || !EXTENSIONS.contains(&ext)
                || lower.ends_with(".identification.json")
                || lower.ends_with(".error.json")
            {
                return None;
            }
            let md = e.metadata().ok().filter(|m| m.is_file())?;
            Some((e.path(), md.len(), md.modified().ok()?))
        })
        .collect()
}

/// What became of one file.
enum Outcome {
    /// Identified (at least one impact).
    Done(InboxAnswer, usize),
    /// Not identified.
    Failed(Problem),
    /// Changed while it was read: look again later.
    Again,
}

/// Reads, identifies, moves and records one file.
async fn process(state: &Arc<AppState>, cfg: &InboxConfig, path: &Path, len: u64) {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().to_string())
        .unwrap_or_default();
    let limit = state.config.body_limit_bytes as u64;
    if len > limit {
        let p = ApiError::invalid(
            "file",
            format!("{len} bytes, over the server's body limit of {limit} bytes (--body-limit-bytes): not read"),
        )
        .problem();
        finish_failed(state, cfg, path, &name, p).await;
        return;
    }
    let st = state.clone();
    let (p, dir, n) = (path.to_path_buf(), cfg.dir.clone(), name.clone());
    let done = state
        .compute(Work::Identify, move || {
            identify_file(&st, &dir, &p, &n, len)
        })
        .await;
    match done {
        Ok(Outcome::Done(answer, impacts)) => {
            state.metrics.inbox("done", impacts);
            tracing::info!(file = %name, impacts, record = answer.record, "inbox: identified");
        }
        Ok(Outcome::Failed(p)) => finish_failed(state, cfg, path, &name, p).await,
        Ok(Outcome::Again) => {}
        // Every slot busy, a timeout or the shutdown: the file stays for the next look.
        Err(e) => {
            tracing::warn!(file = %name, error = %e.problem().detail, "inbox: not identified now; tried again later")
        }
    }
}

async fn finish_failed(state: &AppState, cfg: &InboxConfig, path: &Path, name: &str, p: Problem) {
    let (path, dir, name2) = (path.to_path_buf(), cfg.dir.clone(), name.to_string());
    let detail = p.detail.clone();
    let moved = tokio::task::spawn_blocking(move || {
        let to = move_into(&dir, "failed", &path)?;
        let e = InboxError {
            file: name2,
            problem: p,
        };
        let json = serde_json::to_vec_pretty(&e).map_err(|e| e.to_string())?;
        crate::store::write_atomically(&beside(&to, "error.json"), &json)
    })
    .await;
    match moved {
        Ok(Ok(())) => {
            state.metrics.inbox("failed", 0);
            tracing::warn!(file = %name, problem = %detail, "inbox: failed");
        }
        Ok(Err(e)) => tracing::error!(file = %name, error = %e, "inbox: could not move to failed/"),
        Err(e) => tracing::error!(file = %name, error = %e, "inbox: could not move to failed/"),
    }
}

/// `NAME.SUFFIX` beside `file`.
fn beside(file: &Path, suffix: &str) -> PathBuf {
    let name = file
        .file_name()
        .map(|n| n.to_string_lossy().to_string())
        .unwrap_or_default();
    file.with_file_name(format!("{name}.{suffix}"))
}

/// Moves `file` into `dir/sub/` under its name, or `STEM.N.EXT` when that is taken (a
/// test file sent again).
fn move_into(dir: &Path, sub: &str, file: &Path) -> Result<PathBuf, String> {
    let name = file
        .file_name()
        .map(|n| n.to_string_lossy().to_string())
        .unwrap_or_default();
    let (stem, ext) = match name.rsplit_once('.') {
        Some((s, e)) => (s.to_string(), format!(".{e}")),
        None => (name.clone(), String::new()),
    };
    let target = (0..10_000)
        .map(|k| {
            dir.join(sub).join(if k == 0 {
                name.clone()
            } else {
                format!("{stem}.{k}{ext}")
            })
        })
        .find(|t| !t.exists())
        .ok_or_else(|| format!("{sub}/{name}: 10000 files of that name already"))?;
    std::fs::rename(file, &target).map_err(|e| format!("{}: {e}", file.display()))?;
    Ok(target)
}

/// The file's test id when its metadata has none: its name without the extension, as the
/// record accepts it (printable, at most 128 characters).
fn stem_id(name: &str) -> Option<String> {
    let stem = name.rsplit_once('.').map_or(name, |(s, _)| s);
    let id: String = stem
        .chars()
        .filter(|c| !c.is_control())
        .take(crate::record::MAX_TEST_ID_CHARS)
        .collect();
    (!id.is_empty()).then_some(id)
}

/// On an identification slot: the file read, identified (every impact it holds), moved to
/// `done/` with its answer, then recorded; or the problem that sends it to `failed/`.
fn identify_file(state: &AppState, dir: &Path, path: &Path, name: &str, len: u64) -> Outcome {
    let bytes = match std::fs::read(path) {
        Ok(b) => b,
        Err(_) => return Outcome::Again,
    };
    if bytes.len() as u64 != len {
        // Written to since it settled: it is not finished.
        return Outcome::Again;
    }
    let (input, params, warnings) = match read(name, &bytes) {
        Ok(x) => x,
        Err(e) => return Outcome::Failed(e.problem()),
    };
    drop(bytes);
    let service = &state.service;
    let resolved = match service.resolve(&params, DefaultDecide::Window, warnings) {
        Ok(r) => r,
        Err(e) => return Outcome::Failed(ApiError::from(e).problem()),
    };
    let t0 = Instant::now();
    let impacts = match service.identify_recording(&input, &resolved.options) {
        Ok(i) => i,
        Err(e) => return Outcome::Failed(ApiError::from(e).problem()),
    };
    let micros = t0.elapsed().as_secs_f64() * 1e6;
    let identified = impacts.iter().filter(|i| i.result.is_ok()).count();
    if identified == 0 {
        // No impact identified: the first one's problem (a single-drop file's).
        if let Some(Err(e)) = impacts.into_iter().next().map(|i| i.result) {
            return Outcome::Failed(ApiError::from(e).problem());
        }
        return Outcome::Again;
    }
    let mut answer = InboxAnswer {
        file: name.to_string(),
        test_id: resolved.tags.test_id.clone(),
        impacts: answer(&impacts, micros),
        compute_time_us: micros,
        record: "off",
    };
    // Out of the inbox before anything is kept, so that it is never identified twice.
    let to = match move_into(dir, "done", path) {
        Ok(t) => t,
        Err(e) => {
            tracing::error!(file = %name, error = %e, "inbox: could not move to done/");
            return Outcome::Again;
        }
    };
    if resolved.record && service.recording() {
        let source = Source {
            door: Door::Inbox,
            route: "inbox".into(),
            request_id: Some(name.to_string()),
            client: None,
            stream_sample_index: None,
            tags: resolved.tags.clone(),
        };
        let kept = service.record_recording(&source, &resolved.options, impacts, micros);
        answer.record = if kept == identified {
            "accepted"
        } else {
            "dropped"
        };
    }
    match serde_json::to_vec_pretty(&answer) {
        Ok(json) => {
            if let Err(e) =
                crate::store::write_atomically(&beside(&to, "identification.json"), &json)
            {
                tracing::error!(file = %name, error = %e, "inbox: the answer was not written");
            }
        }
        Err(e) => tracing::error!(file = %name, error = %e, "inbox: the answer was not written"),
    }
    Outcome::Done(answer, identified)
}

/// The file's trace, its options (a JSON trace may carry them, as the `/v1/identify` body
/// does) and what reading it gave to know; the test id from its metadata, else its name.
fn read(
    name: &str,
    bytes: &[u8],
) -> Result<(crate::identify::TraceInput, IdentifyParams, Vec<String>), ApiError> {
    let ext = name.rsplit('.').next().unwrap_or("").to_ascii_lowercase();
    let (input, mut params, warnings) = if ext == "json" {
        let r: IdentifyRequest = serde_json::from_slice(bytes)
            .map_err(|e| ApiError::invalid("file", format!("not a JSON trace: {e}")))?;
        let params = r.params();
        let input = crate::identify::TraceInput {
            sample_rate_hz: r.sample_rate_hz,
            force_n: r.force_n,
            piston_acceleration_m_s2: r.piston_acceleration_m_s2,
            initial_gauge_pressure_pa: r.initial_gauge_pressure_pa,
        };
        (input, params, Vec::new())
    } else {
        let format = crate::ingest::Format::from_name(&ext)
            .ok_or_else(|| ApiError::invalid("file", format!("{ext}: not a trace format")))?;
        let (input, md) = crate::ingest::read(format, bytes, &Default::default())?;
        let params = IdentifyParams {
            test_id: md.test_id.clone(),
            ..Default::default()
        };
        (input, params, md.warnings)
    };
    if params.test_id.is_none() {
        params.test_id = stem_id(name);
    }
    Ok((input, params, warnings))
}
