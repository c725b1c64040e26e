//! The import's worker threads: a pool of its own at a lower scheduling priority than the
//! server's threads.
//!
//! An import decodes every image of a run, renders maps and computes distances: minutes of
//! work for all cores. Beside a server (in the same process for `serve --demo`, or a CLI
//! `import` next to it), that work would take CPU from the annotators' saves and pages; on its
//! own threads at niceness [`NICENESS`] it gets every core the server leaves idle and yields
//! them whenever a request is waiting. Alone on a machine it runs as fast as ever.

use std::sync::OnceLock;

/// The import threads' niceness (0 is the default, 19 the lowest priority): the Linux scheduler
/// gives such a thread about a tenth of the CPU of a default one it competes with.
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

/// Lowers the calling thread's scheduling priority to [`NICENESS`] (Linux sets niceness per
/// thread); elsewhere, or when refused, the thread keeps its priority.
fn lower_priority() {
    #[cfg(target_os = "linux")]
    {
        // SAFETY: plain system calls on the calling thread's own id.
        let refused = unsafe {
            let tid = libc::syscall(libc::SYS_gettid) as libc::id_t;
            libc::setpriority(libc::PRIO_PROCESS, tid, NICENESS) != 0
        };
        if refused {
            tracing::debug!("import thread keeps its priority: setpriority refused");
        }
    }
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
    fn import_work_runs_at_a_lower_priority_and_the_caller_keeps_its_own() {
        let before = niceness();
        let seen: Vec<i32> = run(|| (0..64).into_par_iter().map(|_| niceness()).collect());
        assert!(
            seen.iter().all(|n| *n == NICENESS.max(before)),
            "import threads at {seen:?}"
        );
        assert_eq!(niceness(), before, "the caller's thread is untouched");
        assert!(
            std::thread::current().name() != Some("ptp-import-0"),
            "the test itself is not on the pool"
        );
    }
}
