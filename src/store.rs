//! Writing files so that a reader never sees half of one: the one helper the adapters (the
//! CLI's `map build`/`merge`, the service's maps folder) share. The numerics never call it.

use std::io::Write;
use std::path::Path;
use std::time::SystemTime;

/// A name for a temporary file beside `target` that no other process writing into a shared
/// folder picks (the pid alone is 1 in every container). It starts with a dot and ends in
/// `.tmp`, so a folder watcher ignores it.
pub fn temporary_name(target: &str) -> String {
    use std::sync::atomic::{AtomicU64, Ordering};
    static N: AtomicU64 = AtomicU64::new(0);
    let nanos = SystemTime::now()
        .duration_since(SystemTime::UNIX_EPOCH)
        .map(|d| d.as_nanos())
        .unwrap_or(0);
    let host = std::env::var("HOSTNAME").unwrap_or_default();
    format!(
        ".{target}.{host}.{}.{nanos}.{}.tmp",
        std::process::id(),
        N.fetch_add(1, Ordering::Relaxed)
    )
}

/// Writes `bytes` to `path` atomically: a temporary file beside it, flushed to disk, renamed
/// over the target, then the folder synced so that the rename is durable.
pub fn write_atomically(path: &Path, bytes: &[u8]) -> Result<(), String> {
    let dir = path
        .parent()
        .filter(|d| !d.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().to_string())
        .unwrap_or_default();
    let tmp = dir.join(temporary_name(&name));
    let write = || -> std::io::Result<()> {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)?;
        if let Ok(d) = std::fs::File::open(dir) {
            let _ = d.sync_all();
        }
        Ok(())
    };
    write().map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        format!("{}: {e}", path.display())
    })
}
