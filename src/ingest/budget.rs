//! A bound on the memory the import's workers hold at once, whatever the number of cores.
//!
//! Each unit of work (parsing an episode, decoding an image, rendering a step's map) first
//! takes an estimate of the memory it needs from one shared budget and gives it back when done;
//! a worker whose estimate does not fit waits. A unit larger than the whole budget runs alone.
//! Rayon's pool has one worker per core: without this, a 64-core machine would decode 64 large
//! snapshots at once.

use std::sync::{Condvar, Mutex};

/// Working memory the import may hold at once, estimated (256 MiB).
pub(super) const IMPORT_BUDGET_BYTES: u64 = 256 << 20;

/// The shared budget.
pub(super) struct Budget {
    limit: u64,
    state: Mutex<State>,
    freed: Condvar,
}

/// What the budget's lock guards.
#[derive(Default)]
struct State {
    /// Bytes held by leases.
    used: u64,
    /// Workers waiting for bytes to be given back: a lease given back wakes them only when
    /// there are some (a wake-up is a system call; a run reader gives back a lease per grid).
    waiting: u32,
}

/// A share of the budget, given back when dropped.
pub(super) struct Lease<'a> {
    budget: &'a Budget,
    bytes: u64,
}

impl Budget {
    pub(super) fn new(limit: u64) -> Self {
        Budget {
            limit,
            state: Mutex::new(State::default()),
            freed: Condvar::new(),
        }
    }

    /// Waits until `bytes` (at most the whole budget) fit, and takes them.
    pub(super) fn take(&self, bytes: u64) -> Lease<'_> {
        let bytes = bytes.min(self.limit);
        let mut state = self.state.lock().unwrap_or_else(|e| e.into_inner());
        while state.used + bytes > self.limit {
            state.waiting += 1;
            state = self.freed.wait(state).unwrap_or_else(|e| e.into_inner());
            state.waiting -= 1;
        }
        state.used += bytes;
        Lease {
            budget: self,
            bytes,
        }
    }

    #[cfg(test)]
    fn used(&self) -> u64 {
        self.state.lock().unwrap().used
    }
}

impl Drop for Lease<'_> {
    fn drop(&mut self) {
        let mut state = self.budget.state.lock().unwrap_or_else(|e| e.into_inner());
        state.used -= self.bytes;
        if state.waiting > 0 {
            self.budget.freed.notify_all();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::{AtomicU64, Ordering};

    #[test]
    fn leases_never_exceed_the_budget_and_a_large_one_runs_alone() {
        let b = Budget::new(100);
        let peak = AtomicU64::new(0);
        let now = AtomicU64::new(0);
        std::thread::scope(|s| {
            for k in 0..16u64 {
                let (b, peak, now) = (&b, &peak, &now);
                s.spawn(move || {
                    let want = if k == 7 { 1_000 } else { 30 };
                    let _l = b.take(want);
                    let cur = now.fetch_add(want.min(100), Ordering::SeqCst) + want.min(100);
                    peak.fetch_max(cur, Ordering::SeqCst);
                    std::thread::sleep(std::time::Duration::from_millis(2));
                    now.fetch_sub(want.min(100), Ordering::SeqCst);
                });
            }
        });
        assert!(peak.load(Ordering::SeqCst) <= 100);
        assert_eq!(b.used(), 0);
    }
}
