//! The threads of the work that gives way to identification: simulations, strategies, map
//! builds, calibrations and reads of the impact record run here, on threads that lowered
//! their priority when they started ([`crate::priority::BACKGROUND_NICE`]); identification
//! runs on tokio's blocking pool at normal priority. On 2 cores this is what keeps an
//! identification's p99 near its time alone while every other kind of work runs at once
//! (docs/performance.md): the slots bound how many of each run, the priority who gets the
//! core when both want it.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::mpsc;
use std::sync::{Arc, Mutex};

type Job = Box<dyn FnOnce() + Send + 'static>;

/// A fixed set of lowered-priority threads taking jobs in order.
pub struct Background {
    tx: Mutex<mpsc::Sender<Job>>,
}

/// A job that panicked.
#[derive(Debug)]
pub struct Panicked;

impl Background {
    /// Starts `threads` threads (at least one), each lowering its priority to `nice` first.
    pub fn new(threads: usize, nice: i32) -> std::io::Result<Background> {
        let (tx, rx) = mpsc::channel::<Job>();
        let rx = Arc::new(Mutex::new(rx));
        let threads = threads.max(1);
        for i in 0..threads {
            let rx = rx.clone();
            std::thread::Builder::new()
                .name(format!("background-{i}"))
                .spawn(move || {
                    crate::priority::lower_this_thread(nice);
                    loop {
                        // The lock is held only while waiting for the next job.
                        let job = match rx.lock() {
                            Ok(rx) => rx.recv(),
                            Err(p) => p.into_inner().recv(),
                        };
                        match job {
                            Ok(job) => job(),
                            Err(_) => return,
                        }
                    }
                })?;
        }
        Ok(Background { tx: Mutex::new(tx) })
    }

    /// Runs `f` on one of the threads; its result (or that it panicked) arrives on the
    /// returned channel. A job waits in order while every thread is busy.
    pub fn run<T, F>(&self, f: F) -> tokio::sync::oneshot::Receiver<Result<T, Panicked>>
    where
        T: Send + 'static,
        F: FnOnce() -> T + Send + 'static,
    {
        let (tx, rx) = tokio::sync::oneshot::channel();
        let job: Job = Box::new(move || {
            let r = catch_unwind(AssertUnwindSafe(f)).map_err(|_| Panicked);
            let _ = tx.send(r);
        });
        // The threads never stop while `self` lives (a job's panic is caught), so the
        // channel is open; were it not, the dropped sender tells the caller.
        let _ = self.tx.lock().unwrap_or_else(|p| p.into_inner()).send(job);
        rx
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn jobs_run_on_lowered_threads_and_panics_are_caught() {
        let pool = Background::new(2, crate::priority::BACKGROUND_NICE).unwrap();
        let rt = tokio::runtime::Builder::new_current_thread()
            .build()
            .unwrap();
        let nice = rt
            .block_on(pool.run(crate::priority::this_thread_nice))
            .unwrap()
            .unwrap();
        if cfg!(target_os = "linux") {
            assert!(nice >= crate::priority::BACKGROUND_NICE, "nice {nice}");
        }
        assert!(rt.block_on(pool.run(|| panic!("boom"))).unwrap().is_err());
        // The thread that caught the panic still takes jobs.
        let sum: Vec<_> = (0..8).map(|i| pool.run(move || i * 2)).collect();
        let got: Vec<i32> = sum
            .into_iter()
            .map(|r| rt.block_on(r).unwrap().unwrap())
            .collect();
        assert_eq!(got, (0..8).map(|i| i * 2).collect::<Vec<_>>());
    }
}
