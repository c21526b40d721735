//! Cooperative cancellation of long numerical work.
//!
//! A [`Cancel`] is a shared flag: whoever no longer wants an answer (the service when a request
//! timed out, its connection closed or the process is shutting down) sets it, and the work stops
//! at its next check. The numerics never read a clock: a deadline is the adapter's business, it
//! only sets the flag.
//!
//! The integrator checks the flag of the *current scope* (see [`scope`]) every
//! [`CHECK_EVERY_STEPS`] steps, so every simulation, strategy optimisation and map build run
//! inside a scope stops within that many steps of the flag being set (a few milliseconds of
//! work at worst; see `README.md`, "Hostile input"). Work that fans out over rayon threads
//! carries the token into each task with [`current`] and [`scope`].

use std::cell::RefCell;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

/// How many integrator steps may pass between two looks at the flag.
pub const CHECK_EVERY_STEPS: usize = 64;

/// A cancellation flag shared between the work and whoever may stop it.
#[derive(Debug, Clone, Default)]
pub struct Cancel(Arc<AtomicBool>);

impl Cancel {
    /// A flag not yet set.
    pub fn new() -> Cancel {
        Cancel::default()
    }

    /// Asks the work to stop.
    pub fn cancel(&self) {
        self.0.store(true, Ordering::Relaxed);
    }

    /// Whether [`Cancel::cancel`] was called.
    pub fn is_cancelled(&self) -> bool {
        self.0.load(Ordering::Relaxed)
    }
}

thread_local! {
    static CURRENT: RefCell<Option<Cancel>> = const { RefCell::new(None) };
}

/// Runs `f` with `token` as this thread's current token (restoring the previous one after).
pub fn scope<T>(token: Option<&Cancel>, f: impl FnOnce() -> T) -> T {
    let prev = CURRENT.with(|c| c.replace(token.cloned()));
    struct Restore(Option<Cancel>);
    impl Drop for Restore {
        fn drop(&mut self) {
            let prev = self.0.take();
            CURRENT.with(|c| *c.borrow_mut() = prev);
        }
    }
    let _restore = Restore(prev);
    f()
}

/// This thread's current token, to hand to tasks on other threads.
pub fn current() -> Option<Cancel> {
    CURRENT.with(|c| c.borrow().clone())
}

/// Whether the current scope's work has been cancelled.
pub fn requested() -> bool {
    CURRENT.with(|c| c.borrow().as_ref().is_some_and(Cancel::is_cancelled))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scopes_nest_and_restore() {
        let outer = Cancel::new();
        let inner = Cancel::new();
        assert!(!requested());
        scope(Some(&outer), || {
            inner.cancel();
            scope(Some(&inner), || assert!(requested()));
            assert!(!requested());
            outer.cancel();
            assert!(requested());
        });
        assert!(!requested());
    }
}
