//! Thread priorities: the work that must give way to identification runs on threads that
//! lowered their own priority once, when they started (an unprivileged thread cannot raise
//! it again, so such threads are kept for that work and never lent to identification).

/// The nice value of the threads that run simulations, strategies, map builds,
/// calibrations and reads of the impact record: they take a core when nothing else wants
/// it, and about a tenth of one when an identification competes for it (CFS weights 110
/// against 1024).
pub const BACKGROUND_NICE: i32 = 10;

/// Lowers the calling thread's priority to `nice`, never raising it (Linux: per thread;
/// elsewhere nothing).
pub fn lower_this_thread(nice: i32) {
    #[cfg(target_os = "linux")]
    {
        let target = nice.max(this_thread_nice());
        // SAFETY: acts on the calling thread (who = 0) and only reads its arguments.
        unsafe {
            libc::setpriority(libc::PRIO_PROCESS, 0, target);
        }
    }
    #[cfg(not(target_os = "linux"))]
    let _ = nice;
}

/// Schedules the calling thread SCHED_IDLE: it runs only on CPU time nothing else wants
/// (failing that, nice 19). Linux only; elsewhere nothing.
pub fn idle_this_thread() {
    #[cfg(target_os = "linux")]
    // SAFETY: both calls act on the calling thread (pid 0) and only read their arguments.
    unsafe {
        let param = libc::sched_param { sched_priority: 0 };
        if libc::sched_setscheduler(0, libc::SCHED_IDLE, &param) != 0 {
            libc::setpriority(libc::PRIO_PROCESS, 0, 19);
        }
    }
}

/// The calling thread's nice value (Linux; 0 elsewhere).
pub fn this_thread_nice() -> i32 {
    #[cfg(target_os = "linux")]
    // SAFETY: reads the calling thread's priority; errno is cleared first as getpriority
    // may legitimately return -1.
    unsafe {
        *libc::__errno_location() = 0;
        libc::getpriority(libc::PRIO_PROCESS, 0)
    }
    #[cfg(not(target_os = "linux"))]
    0
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_lowered_thread_keeps_its_nice_and_others_keep_theirs() {
        let before = this_thread_nice();
        let inside = std::thread::spawn(|| {
            lower_this_thread(BACKGROUND_NICE);
            this_thread_nice()
        })
        .join()
        .unwrap();
        if cfg!(target_os = "linux") {
            assert_eq!(inside, BACKGROUND_NICE.max(before));
        }
        assert_eq!(
            this_thread_nice(),
            before,
            "the caller's priority is untouched"
        );
    }
}
