//! The import's worker threads: a pool of its own at the lowest scheduling priority.
//!
//! An import decodes every image of a run, renders maps and computes distances: minutes of
//! work for all cores. Beside a server (in the same process for `serve --demo`, or a CLI
//! `import` next to it), that work would take CPU from the annotators' saves and pages. On
//! Linux its threads run under `SCHED_IDLE`: they get every core the server leaves idle and
//! give it up as soon as a request's thread wants it. (A niceness of 10, the first choice, still
//! let them take a third of the two cores from a busy server: a niced thread keeps its share of
//! a core it already runs on.) Where `SCHED_IDLE` is refused or missing they run at niceness
//! [`NICENESS`] instead. Alone on a machine the import runs as fast as ever.

use std::sync::OnceLock;

/// The import threads' niceness where `SCHED_IDLE` is refused (0 is the default, 19 the lowest
/// priority): the Linux scheduler gives such a thread about a tenth of the CPU of a default one
/// it competes with.
pub const NICENESS: i32 = 10;

/// Runs `f` on the import pool: `f` and every parallel iterator inside it run on its threads.
/// Without a pool (the threads could not be started) `f` runs on the caller's thread.
pub(super) fn run<T: Send>(f: impl FnOnce() -> T + Send) -> T {
    match pool() {
        Some(p) => p.install(f),
        None => f(),
    }
}

fn pool() -> Option<&'static rayon::ThreadPool> {
    static POOL: OnceLock<Option<rayon::ThreadPool>> = OnceLock::new();
    POOL.get_or_init(|| {
        rayon::ThreadPoolBuilder::new()
            .thread_name(|i| format!("ptp-import-{i}"))
            .start_handler(|_| lower_priority())
            .build()
            .map_err(|e| tracing::warn!("import threads not started, importing on the caller's: {e}"))
            .ok()
    })
    .as_ref()
}

/// Lowers the calling thread's scheduling priority: `SCHED_IDLE` on Linux, else niceness
/// [`NICENESS`] (Linux sets both per thread); elsewhere, or when both are refused, the thread
/// keeps its priority.
fn lower_priority() {
    #[cfg(target_os = "linux")]
    {
        let idle = libc::sched_param { sched_priority: 0 };
        // SAFETY: plain system calls on the calling thread (pid 0 is the caller) with a
        // parameter that lives across the call.
        let refused = unsafe {
            libc::sched_setscheduler(0, libc::SCHED_IDLE, &idle) != 0 && {
                let tid = libc::syscall(libc::SYS_gettid) as libc::id_t;
                libc::setpriority(libc::PRIO_PROCESS, tid, NICENESS) != 0
            }
        };
        if refused {
            tracing::debug!("import thread keeps its priority: SCHED_IDLE and setpriority refused");
        }
    }
}

/// The calling thread's scheduling policy (tests).
#[cfg(all(test, target_os = "linux"))]
pub(super) fn policy() -> i32 {
    // SAFETY: a plain system call on the calling thread.
    unsafe { libc::sched_getscheduler(0) }
}

/// The calling thread's niceness (tests).
#[cfg(all(test, target_os = "linux"))]
pub(super) fn niceness() -> i32 {
    // SAFETY: as above; getpriority may return -1 legitimately, so errno is cleared first.
    unsafe {
        *libc::__errno_location() = 0;
        let tid = libc::syscall(libc::SYS_gettid) as libc::id_t;
        libc::getpriority(libc::PRIO_PROCESS, tid)
    }
}

#[cfg(all(test, target_os = "linux"))]
mod tests {
    use super::*;
    use rayon::prelude::*;

    #[test]
    fn import_work_runs_at_the_idle_priority_and_the_caller_keeps_its_own() {
        let (before, before_policy) = (niceness(), policy());
        let seen: Vec<(i32, i32)> =
            run(|| (0..64).into_par_iter().map(|_| (policy(), niceness())).collect());
        assert!(
            seen.iter().all(|s| *s == (libc::SCHED_IDLE, before)),
            "import threads at (policy, niceness) {seen:?}"
        );
        assert_eq!((niceness(), policy()), (before, before_policy), "the caller's thread is untouched");
        assert!(
            std::thread::current().name() != Some("ptp-import-0"),
            "the test itself is not on the pool"
        );
    }
}
