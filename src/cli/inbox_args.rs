//! `serve --inbox DIR`: the flags of the inbox folder.

use std::path::PathBuf;

use clap::Args;

/// The inbox folder the DAQ software saves each test's file into.
#[derive(Args, Clone, Default)]
pub struct InboxArgs {
    /// Watch this folder: each trace file saved there (JSON, CSV, UFF, TDMS, MAT, MDF4, by
    /// extension) is identified once it has stopped changing, recorded, and moved to done/
    /// beside NAME.identification.json (or to failed/ beside NAME.error.json).
    #[arg(long, env = "IMPACTOMETER_INBOX")]
    pub inbox: Option<PathBuf>,
    /// How often the inbox is looked at (s).
    #[arg(long, env = "IMPACTOMETER_INBOX_POLL_S", default_value_t = 0.25)]
    pub inbox_poll_s: f64,
    /// How long a file must stay unchanged (size and modification time) before it is read
    /// (s): longer than the longest pause of the DAQ's writer.
    #[arg(long, env = "IMPACTOMETER_INBOX_SETTLE_S", default_value_t = 1.0)]
    pub inbox_settle_s: f64,
}

impl InboxArgs {
    /// The inbox's configuration (its folders made), none without --inbox.
    pub fn config(&self) -> Result<Option<impactometer::api::inbox::InboxConfig>, String> {
        let Some(dir) = &self.inbox else {
            return Ok(None);
        };
        if !(self.inbox_poll_s.is_finite() && (0.01..=3600.0).contains(&self.inbox_poll_s)) {
            return Err("--inbox-poll-s: accepted [0.01, 3600]".into());
        }
        if !(self.inbox_settle_s.is_finite() && (0.0..=3600.0).contains(&self.inbox_settle_s)) {
            return Err("--inbox-settle-s: accepted [0, 3600]".into());
        }
        let cfg = impactometer::api::inbox::InboxConfig {
            dir: dir.clone(),
            poll: std::time::Duration::from_secs_f64(self.inbox_poll_s),
            settle: std::time::Duration::from_secs_f64(self.inbox_settle_s),
        };
        cfg.open()?;
        Ok(Some(cfg))
    }
}
