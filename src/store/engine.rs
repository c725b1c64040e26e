//! The store's database engine, the one way to the database for every statement after the
//! schema is migrated: the web server's request path (authentication, the queue, the step page,
//! label saves, adjudication, progress, images) and the batch paths alike (import, labels CSV,
//! backups, status, accounts, the dataset the calibration reads). One writer thread owns the
//! only write connection and group-commits; a few read connections are used from Tokio's
//! blocking pool. Private to the store: the rest of the crate calls [`super::Store`] methods.
//!
//! Why not an async driver here: sqlx's SQLite driver runs every connection on its own worker
//! thread and sends it each statement over a channel, so a save of ~10 statements costs ~20
//! thread hand-offs, and the single writer spends most of its time waiting for wake-ups
//! (`bench serve` shows it). Here a
//! whole batch of writes, or a whole page's reads, runs on one thread with rusqlite (the same
//! bundled SQLite), with one hand-off per request. Only the migrations run before the engine
//! starts, on their own connection (`migrate.rs`).
//!
//! **Writes** go through [`Engine::write`]: the writer thread takes every write waiting (up to
//! [`MAX_BATCH`]), runs each in its own savepoint inside ONE `BEGIN IMMEDIATE` transaction and
//! commits once (one WAL sync for the lot, `synchronous = FULL`), then answers each. A write
//! whose closure fails is rolled back to its savepoint alone; if the commit fails, every write of
//! the batch is answered with the error and none is durable. Alone, a write commits at once;
//! under load the batch grows by itself while the previous commit syncs. An answer is sent only
//! after its commit is durable.
//!
//! **Reads** go through [`Engine::read`]: the closure runs in one read transaction (one
//! consistent snapshot) on a pooled `query_only` connection, on the blocking pool; the request
//! path's point reads (authentication, the step page, image lookups) run the same way on the
//! calling thread ([`Engine::read_inline`]), so such a request makes no thread hand-off at all
//! and a write makes one.
//!
//! **Soft writes** ([`Engine::write_as`] with [`Durability::Soft`]): leases and the time a step
//! was opened are reservations that expire by themselves; they commit in a transaction of their
//! own, just before the batch's synced one, with `synchronous = NORMAL` (committed and visible,
//! surviving a crash of the process, not waited for on disk), so a `next` is not held up behind
//! the labels' sync. Everything else is synced.
//!
//! **Checkpoints** run on a thread of their own ([`checkpointer`]): the writer's connection has
//! SQLite's auto-checkpoint turned off, so copying the WAL back into the database file (and that
//! file's sync) never runs inside a group commit, where it held up every write waiting behind
//! it. The checkpointer runs a `PASSIVE` checkpoint (it never blocks the writer or a reader) a
//! moment after writes were committed; should the WAL still pass [`WAL_LIMIT_PAGES`] (the
//! checkpointer stopped), the writer checkpoints itself. Once the WAL is long and all copied
//! back, the checkpointer also makes the next write start it over (`restart`): reads that never
//! pause would otherwise keep it growing.
//!
//! Since every write of the process goes through the one writer thread, writes queue in FIFO
//! order in its channel, never in SQLite's busy handler; only another process (a CLI command
//! beside the server) meets this one at SQLite's write lock. A long batch job (an import) is cut
//! into several short writes so it never holds the writer for long (see `import.rs`).

use super::{Kind, StoreError, connection, now_ms};
use rusqlite::Connection;
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use tokio::sync::{Semaphore, mpsc, oneshot};

/// Most writes one group commit takes at once.
pub(super) const MAX_BATCH: usize = 64;

/// Read connections kept, and reads run at once.
const READERS: usize = 4;

/// How long the checkpointer waits after a commit before it checkpoints (more commits in the
/// meantime join the same checkpoint).
const CHECKPOINT_EVERY: std::time::Duration = std::time::Duration::from_millis(200);

/// WAL size (pages) past which the writer checkpoints itself: SQLite's own auto-checkpoint
/// threshold is 1,000; this is a backstop the checkpointer normally keeps far from.
pub(super) const WAL_LIMIT_PAGES: i64 = 20_000;

fn connect_reader(db_path: &Path) -> rusqlite::Result<Connection> {
    let c = connection::rusqlite(db_path)?;
    c.pragma_update(None, "query_only", true)?;
    Ok(c)
}

/// A write's answer, sent after its batch commits (`Err`: the commit failed).
type Done = Box<dyn FnOnce(Result<(), &str>) + Send>;
/// A queued write: runs inside the batch transaction (at the batch's time, Unix ms) and says
/// whether it succeeded (else it is rolled back to its savepoint).
type Task = Box<dyn FnOnce(&Connection, i64) -> (bool, Done) + Send>;

/// How durable a write must be before it is answered.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Durability {
    /// Synced to disk (`synchronous = FULL`): labels, decisions, sessions, everything by
    /// default.
    Synced,
    /// Committed and visible, not waited for on disk (`synchronous = NORMAL`): reservations
    /// that expire by themselves (leases) and the time a step was opened. It survives a crash
    /// of the process; only a power loss before the next synced commit can drop it, and a
    /// dropped lease is simply taken again.
    Soft,
}

/// What the writer thread is sent.
enum Job {
    /// A write and how durable it must be.
    Write(Durability, Task),
    /// Tests: the writer waits until the sender is dropped, so that the writes queued meanwhile
    /// go in one batch.
    #[cfg(test)]
    Hold(std::sync::mpsc::Receiver<()>),
}

struct EngineInner {
    db_path: PathBuf,
    jobs: Option<mpsc::UnboundedSender<Job>>,
    thread: Option<std::thread::JoinHandle<()>>,
    /// Dropping it stops the checkpointer.
    checkpoints: Option<std::sync::mpsc::Sender<()>>,
    checkpointer: Option<std::thread::JoinHandle<()>>,
    readers: Mutex<Vec<Connection>>,
    read_slots: Semaphore,
    batches: Arc<AtomicU64>,
    /// Reads run on the blocking pool ([`Engine::read`]) so far.
    pool_reads: AtomicU64,
}

impl EngineInner {
    /// A pooled read connection (opened when the pool is empty).
    fn reader(&self) -> Result<Connection, StoreError> {
        let pooled = self.readers.lock().map(|mut r| r.pop()).unwrap_or(None);
        match pooled {
            Some(c) => Ok(c),
            None => Ok(connect_reader(&self.db_path)?),
        }
    }

    /// Puts a read connection back in the pool.
    fn give_back(&self, conn: Connection) {
        if let Ok(mut pool) = self.readers.lock() {
            pool.push(conn);
        }
    }

    /// One read transaction on a pooled read connection.
    fn read_now<T, E, F>(&self, f: F) -> Result<T, E>
    where
        E: From<StoreError>,
        F: FnOnce(&Connection) -> Result<T, E>,
    {
        let conn = self.reader()?;
        exec(&conn, "BEGIN").map_err(StoreError::from)?;
        let r = f(&conn);
        // A read transaction has nothing to lose: end it either way.
        if exec(&conn, "COMMIT").is_ok() {
            self.give_back(conn);
        }
        r
    }

    /// `f` on a pooled read connection outside any transaction, `query_only` off for the call.
    fn unscoped_now<T, E, F>(&self, f: F) -> Result<T, E>
    where
        E: From<StoreError>,
        F: FnOnce(&Connection) -> Result<T, E>,
    {
        let conn = self.reader()?;
        conn.pragma_update(None, "query_only", false)
            .map_err(StoreError::from)?;
        let r = f(&conn);
        if conn.pragma_update(None, "query_only", true).is_ok() {
            self.give_back(conn);
        }
        r
    }
}

impl Drop for EngineInner {
    fn drop(&mut self) {
        // Closing the queue lets the writer thread finish what is queued and close its
        // connection; wait for that so the database is closed cleanly.
        self.jobs.take();
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
        self.checkpoints.take();
        if let Some(t) = self.checkpointer.take() {
            let _ = t.join();
        }
    }
}

/// The engine: stops (after the queued writes) when it is dropped.
pub(super) struct Engine {
    inner: Arc<EngineInner>,
}

impl Engine {
    /// Starts the writer thread on the database at `db_path` (already created and migrated).
    pub(super) fn start(db_path: &Path) -> Result<Engine, StoreError> {
        let conn = connection::rusqlite(db_path)?;
        conn.pragma_update(None, "wal_autocheckpoint", 0)?;
        let checkpoint_conn = connection::rusqlite(db_path)?;
        let batches = Arc::new(AtomicU64::new(0));
        let (tx, rx) = mpsc::unbounded_channel();
        let (ctx, crx) = std::sync::mpsc::channel();
        let checkpointer = {
            let batches = batches.clone();
            std::thread::Builder::new()
                .name("ptp-checkpoint".into())
                .spawn(move || checkpointer(checkpoint_conn, crx, batches))
                .map_err(|e| {
                    StoreError(Kind::Commit(format!(
                        "cannot start the checkpoint thread: {e}"
                    )))
                })?
        };
        let thread = {
            let batches = batches.clone();
            std::thread::Builder::new()
                .name("ptp-writer".into())
                .spawn(move || writer(conn, rx, batches))
                .map_err(|e| {
                    StoreError(Kind::Commit(format!("cannot start the writer thread: {e}")))
                })?
        };
        Ok(Engine {
            inner: Arc::new(EngineInner {
                db_path: db_path.to_path_buf(),
                jobs: Some(tx),
                thread: Some(thread),
                checkpoints: Some(ctx),
                checkpointer: Some(checkpointer),
                readers: Mutex::new(Vec::new()),
                read_slots: Semaphore::new(READERS),
                batches,
                pool_reads: AtomicU64::new(0),
            }),
        })
    }

    /// Queues a write for the next group commit (at once, in call order) and returns its answer,
    /// which arrives once the write is durable. `f` gets the connection, inside the batch's
    /// transaction and its own savepoint, and the batch's time (Unix ms); returning `Err` rolls
    /// back its statements alone. `f` runs on the writer thread and must not own a clone of the
    /// engine or of the [`super::Store`] (dropping the last one there would make the thread wait
    /// for itself).
    pub(super) fn write<T, E, F>(&self, f: F) -> impl Future<Output = Result<T, E>> + Send + 'static
    where
        T: Send + 'static,
        E: From<StoreError> + Send + 'static,
        F: FnOnce(&Connection, i64) -> Result<T, E> + Send + 'static,
    {
        self.write_as(Durability::Synced, f)
    }

    /// [`Engine::write`] with the given durability: a [`Durability::Soft`] write is answered
    /// once committed, without waiting for the disk, in a transaction of its own kind run just
    /// before the batch's synced one.
    pub(super) fn write_as<T, E, F>(
        &self,
        durability: Durability,
        f: F,
    ) -> impl Future<Output = Result<T, E>> + Send + 'static
    where
        T: Send + 'static,
        E: From<StoreError> + Send + 'static,
        F: FnOnce(&Connection, i64) -> Result<T, E> + Send + 'static,
    {
        let (tx, rx) = oneshot::channel::<Result<T, E>>();
        let task: Task = Box::new(move |conn, now| {
            let r = f(conn, now);
            let ok = r.is_ok();
            let done: Done = Box::new(move |commit| {
                let _ = tx.send(match commit {
                    Ok(()) => r,
                    Err(e) => Err(E::from(StoreError(Kind::Commit(e.to_string())))),
                });
            });
            (ok, done)
        });
        let queued = match &self.inner.jobs {
            Some(jobs) => jobs.send(Job::Write(durability, task)).is_ok(),
            None => false,
        };
        async move {
            if !queued {
                return Err(E::from(StoreError(Kind::Stopped)));
            }
            rx.await
                .unwrap_or_else(|_| Err(E::from(StoreError(Kind::Abandoned))))
        }
    }

    /// Runs `f` on a read connection, in one read transaction, on the blocking pool.
    pub(super) async fn read<T, E, F>(&self, f: F) -> Result<T, E>
    where
        T: Send + 'static,
        E: From<StoreError> + Send + 'static,
        F: FnOnce(&Connection) -> Result<T, E> + Send + 'static,
    {
        self.blocking(move |inner| {
            inner.pool_reads.fetch_add(1, Ordering::Relaxed);
            inner.read_now(f)
        })
        .await
    }

    /// Runs `f` with the engine on the blocking pool, holding one of the read slots.
    async fn blocking<T, E, F>(&self, f: F) -> Result<T, E>
    where
        T: Send + 'static,
        E: From<StoreError> + Send + 'static,
        F: FnOnce(&EngineInner) -> Result<T, E> + Send + 'static,
    {
        let _slot = self
            .inner
            .read_slots
            .acquire()
            .await
            .map_err(|_| E::from(StoreError(Kind::Stopped)))?;
        let inner = self.inner.clone();
        tokio::task::spawn_blocking(move || f(&inner))
            .await
            .unwrap_or_else(|_| Err(E::from(StoreError(Kind::ReadFailed))))
    }

    /// Runs `f` on a read connection, in one read transaction, on the calling thread: for the
    /// point reads of the request path (a token or session lookup, the step page: tens of
    /// microseconds, and a WAL reader never waits for the writer), where a hand-off to another
    /// thread would cost more than the read. Anything that scans goes through [`Engine::read`].
    pub(super) fn read_inline<T, E, F>(&self, f: F) -> Result<T, E>
    where
        E: From<StoreError>,
        F: FnOnce(&Connection) -> Result<T, E>,
    {
        self.inner.read_now(f)
    }

    /// Runs `f` on a read connection outside any transaction, with writes to other files
    /// allowed (`query_only` off for the call), on the blocking pool: for `VACUUM INTO`, which
    /// reads one consistent snapshot of its own and cannot run inside a transaction. The
    /// connection goes back to the pool only once it is `query_only` again.
    pub(super) async fn read_unscoped<T, E, F>(&self, f: F) -> Result<T, E>
    where
        T: Send + 'static,
        E: From<StoreError> + Send + 'static,
        F: FnOnce(&Connection) -> Result<T, E> + Send + 'static,
    {
        self.blocking(move |inner| inner.unscoped_now(f)).await
    }

    /// Waits until every write queued before this call is committed, then copies what it can of
    /// the WAL back into the database file (a `PASSIVE` checkpoint: it waits for nobody).
    pub(super) async fn flush(&self) -> Result<(), StoreError> {
        self.write_as(Durability::Soft, |_, _| Ok::<_, StoreError>(()))
            .await?;
        self.blocking(|inner| {
            let conn = inner.reader()?;
            checkpoint(&conn)?;
            inner.give_back(conn);
            Ok(())
        })
        .await
    }

    /// Tests: holds the writer thread until the returned sender is dropped, so that every write
    /// queued meanwhile goes in one batch.
    #[cfg(test)]
    pub(super) fn hold(&self) -> std::sync::mpsc::Sender<()> {
        let (tx, rx) = std::sync::mpsc::channel();
        if let Some(jobs) = &self.inner.jobs {
            let _ = jobs.send(Job::Hold(rx));
        }
        tx
    }

    /// Group commits run so far (for benchmarks and tests).
    pub(super) fn batches(&self) -> u64 {
        self.inner.batches.load(Ordering::Relaxed)
    }

    /// Reads run on the blocking pool so far, off the calling thread (for tests).
    pub(super) fn pool_reads(&self) -> u64 {
        self.inner.pool_reads.load(Ordering::Relaxed)
    }
}

fn writer(conn: Connection, mut rx: mpsc::UnboundedReceiver<Job>, batches: Arc<AtomicU64>) {
    let mut soft: Vec<Task> = Vec::with_capacity(MAX_BATCH);
    let mut synced: Vec<Task> = Vec::with_capacity(MAX_BATCH);
    // Files a write; `false` for a hold, which the writer waits out (tests).
    let take = |job: Job, soft: &mut Vec<Task>, synced: &mut Vec<Task>| match job {
        Job::Write(Durability::Soft, t) => {
            soft.push(t);
            true
        }
        Job::Write(Durability::Synced, t) => {
            synced.push(t);
            true
        }
        #[cfg(test)]
        Job::Hold(until) => {
            let _ = until.recv();
            false
        }
    };
    while let Some(first) = rx.blocking_recv() {
        if !take(first, &mut soft, &mut synced) {
            continue;
        }
        // Whatever queued up while the previous batch committed joins this one.
        while soft.len() + synced.len() < MAX_BATCH {
            match rx.try_recv() {
                Ok(job) => {
                    if !take(job, &mut soft, &mut synced) {
                        break;
                    }
                }
                Err(_) => break,
            }
        }
        // Soft writes first, in a commit that does not wait for the disk, so a lease is never
        // held up behind the labels' sync.
        if !soft.is_empty() {
            match exec(&conn, "PRAGMA synchronous = NORMAL") {
                Ok(()) => {
                    batches.fetch_add(1, Ordering::Relaxed);
                    commit_batch(&conn, soft.drain(..))
                }
                Err(e) => {
                    tracing::error!("cannot relax synchronous for soft writes: {e}");
                    synced.append(&mut soft);
                }
            }
            if let Err(e) = exec(&conn, "PRAGMA synchronous = FULL") {
                // Never leave the connection relaxed: stop writing rather than commit labels
                // without a sync.
                tracing::error!("cannot restore synchronous = FULL, stopping the writer: {e}");
                return;
            }
        }
        if !synced.is_empty() {
            // Counted before the answers go out, so a caller sees its own batch counted.
            batches.fetch_add(1, Ordering::Relaxed);
            commit_batch(&conn, synced.drain(..));
        }
        if wal_pages(&conn).is_some_and(|p| p > WAL_LIMIT_PAGES) {
            tracing::warn!("the WAL passed {WAL_LIMIT_PAGES} pages: the writer checkpoints");
            if let Err(e) = checkpoint(&conn) {
                tracing::error!("checkpoint failed: {e}");
            }
        }
    }
}

/// Pages in the WAL that no checkpoint has copied back yet (`None` when SQLite will not say).
fn wal_pages(conn: &Connection) -> Option<i64> {
    // A NOOP checkpoint copies nothing; it reports (busy, frames in the WAL, frames checkpointed).
    conn.query_row("PRAGMA wal_checkpoint(NOOP)", [], |r| {
        Ok((r.get::<_, i64>(1)?, r.get::<_, i64>(2)?))
    })
    .ok()
    .map(|(log, done)| log - done)
}

/// A `PASSIVE` checkpoint: copies what it can of the WAL into the database file without
/// waiting for any reader or writer. Answers (frames in the WAL, frames copied back).
fn checkpoint(conn: &Connection) -> rusqlite::Result<(i64, i64)> {
    conn.query_row("PRAGMA wal_checkpoint(PASSIVE)", [], |r| {
        Ok((r.get(1)?, r.get(2)?))
    })
}

/// Frames in the WAL past which the checkpointer, once everything is copied back, makes the
/// next write start the WAL over (see [`restart`]).
pub(super) const RESTART_FRAMES: i64 = 4096;

/// How long a restart waits for the reads still using the old WAL (writers wait meanwhile).
const RESTART_WAIT: std::time::Duration = std::time::Duration::from_millis(5);

/// Lets the next write start the WAL from its beginning. SQLite does so by itself only when,
/// as a write begins, everything is copied back *and* no read is using the WAL; under a steady
/// stream of reads that never happens and the WAL grows for as long as the stream lasts (to
/// gigabytes under `bench serve`). A `RESTART` checkpoint waits for those reads to finish
/// (new ones read the database file); called once a passive one has copied everything, it has
/// next to nothing left to copy, so writers are held up for at most [`RESTART_WAIT`].
fn restart(conn: &Connection) {
    if conn.busy_timeout(RESTART_WAIT).is_err() {
        return;
    }
    // Busy (a read outlived the wait) is an answer, not an error: tried again next time.
    if let Err(e) = conn.query_row("PRAGMA wal_checkpoint(RESTART)", [], |_| Ok(())) {
        tracing::debug!("WAL restart not done (retried later): {e}");
    }
    if let Err(e) = conn.busy_timeout(super::connection::BUSY_TIMEOUT) {
        tracing::warn!("cannot restore the checkpointer's busy timeout: {e}");
    }
}

/// The checkpoint thread: a moment after writes were committed, one `PASSIVE` checkpoint, and
/// a restart of the WAL once it is long and all copied back; stops when its channel's sender is
/// dropped.
fn checkpointer(conn: Connection, stop: std::sync::mpsc::Receiver<()>, batches: Arc<AtomicU64>) {
    use std::sync::mpsc::RecvTimeoutError;
    let mut seen = batches.load(Ordering::Relaxed);
    loop {
        match stop.recv_timeout(CHECKPOINT_EVERY) {
            Err(RecvTimeoutError::Timeout) => {}
            Ok(()) | Err(RecvTimeoutError::Disconnected) => return,
        }
        let now = batches.load(Ordering::Relaxed);
        if now != seen {
            seen = now;
            match checkpoint(&conn) {
                Ok((log, done)) if log > RESTART_FRAMES && done == log => restart(&conn),
                Ok(_) => {}
                Err(e) => tracing::warn!("checkpoint failed (retried later): {e}"),
            }
        }
    }
}

fn exec(conn: &Connection, sql: &str) -> rusqlite::Result<()> {
    conn.prepare_cached(sql)?.execute([])?;
    Ok(())
}

/// Runs one batch: every task in its own savepoint, one commit, then the answers.
fn commit_batch(conn: &Connection, tasks: impl Iterator<Item = Task>) {
    let now = now_ms();
    if let Err(e) = exec(conn, "BEGIN IMMEDIATE") {
        // Dropping the tasks unrun answers them `Abandoned`.
        tracing::error!("group commit could not begin: {e}");
        return;
    }
    let mut dones: Vec<Done> = Vec::with_capacity(MAX_BATCH);
    let mut broken = None;
    for task in tasks {
        if broken.is_some() {
            continue; // dropped unrun: answered `Abandoned`
        }
        if let Err(e) = exec(conn, "SAVEPOINT one_write") {
            broken = Some(e);
            continue;
        }
        let ran = catch_unwind(AssertUnwindSafe(|| task(conn, now)));
        let ok = match ran {
            Ok((ok, done)) => {
                dones.push(done);
                ok
            }
            Err(_) => {
                tracing::error!("a write panicked; rolled back alone");
                false
            }
        };
        let end = if ok {
            exec(conn, "RELEASE one_write")
        } else {
            exec(conn, "ROLLBACK TO one_write").and_then(|()| exec(conn, "RELEASE one_write"))
        };
        if let Err(e) = end {
            broken = Some(e);
        }
    }
    let committed = match broken {
        Some(e) => Err(e),
        None => exec(conn, "COMMIT"),
    };
    match committed {
        Ok(()) => dones.into_iter().for_each(|d| d(Ok(()))),
        Err(e) => {
            let _ = conn.execute_batch("ROLLBACK");
            let msg = e.to_string();
            tracing::error!("group commit of {} writes failed: {msg}", dones.len());
            dones.into_iter().for_each(|d| d(Err(&msg)));
        }
    }
}

// Moved from the integration tests with the engine (now private to the store): group commit,
// many saves in one transaction, each in its own savepoint.
#[cfg(test)]
mod tests {
    use super::*;
    use crate::store::save::{SaveError, SaveRequest, Source, save_in};
    use crate::store::{DataDir, Role, Store, synth};

    fn req(step_id: i64, annotator: i64, bad: &[&str]) -> SaveRequest {
        SaveRequest {
            step_id,
            annotator,
            per_step: 2,
            bad: bad.iter().map(|s| s.to_string()).collect(),
            unsure: Vec::new(),
            step_unsure: false,
            note: None,
            flag: None,
            source: Source::Api,
        }
    }

    async fn fresh() -> (tempfile::TempDir, Store) {
        let dir = tempfile::tempdir().expect("tempdir");
        let store = Store::open(&DataDir::new(dir.path().join("ptp-data")))
            .await
            .expect("open store");
        (dir, store)
    }

    fn is(e: &StoreError, want: fn(&Kind) -> bool) -> bool {
        want(&e.0)
    }

    /// A row of `runs` named `name` whose notes are `notes` (the WAL tests' way to write pages).
    fn insert_run(c: &Connection, name: &str, now: i64, notes: &str) -> Result<(), StoreError> {
        c.execute(
            "INSERT INTO runs (name, run_json_sha256, imported_at_ms, notes) \
             VALUES (?, 'x', ?, ?)",
            rusqlite::params![name, now, notes],
        )?;
        Ok(())
    }

    /// The writer never checkpoints in a group commit (its auto-checkpoint is off); the
    /// checkpoint thread copies the WAL back a moment after writes, so the WAL does not grow.
    #[tokio::test]
    async fn checkpoints_run_on_their_own_thread_and_keep_the_wal_small() {
        let (_dir, t) = fresh().await;
        let engine = Engine::start(&t.data().db_path()).unwrap();
        let auto: i64 = engine
            .write(|c, _| {
                c.query_row("PRAGMA wal_autocheckpoint", [], |r| r.get(0))
                    .map_err(StoreError::from)
            })
            .await
            .unwrap();
        assert_eq!(auto, 0, "the writer does not checkpoint inside a commit");
        for i in 0..200 {
            engine
                .write(move |c, now| {
                    c.execute(
                        "INSERT INTO runs (name, run_json_sha256, imported_at_ms) VALUES (?, 'x', ?)",
                        rusqlite::params![format!("r{i}"), now],
                    )
                    .map_err(StoreError::from)
                })
                .await
                .unwrap();
        }
        let probe = connection::rusqlite(&t.data().db_path()).unwrap();
        assert!(
            wal_pages(&probe).unwrap() > 0,
            "writes left frames in the WAL"
        );
        let deadline = std::time::Instant::now() + std::time::Duration::from_secs(10);
        while wal_pages(&probe).unwrap() > 0 {
            assert!(
                std::time::Instant::now() < deadline,
                "the checkpointer did not copy the WAL back"
            );
            tokio::time::sleep(std::time::Duration::from_millis(20)).await;
        }
    }

    /// Reads that never pause (two threads, one read right after another) do not keep the WAL
    /// growing: once it passes [`RESTART_FRAMES`] and is all copied back, the checkpointer makes
    /// the next write start it over, so its length falls back at least once. (Without the
    /// restart it only grew, to more frames than were written.)
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn the_wal_starts_over_while_reads_never_pause() {
        let (_dir, t) = fresh().await;
        let db = t.data().db_path();
        let engine = Engine::start(&db).unwrap();
        let stop = Arc::new(std::sync::atomic::AtomicBool::new(false));
        let readers: Vec<_> = (0..2)
            .map(|_| {
                let (db, stop) = (db.clone(), stop.clone());
                std::thread::spawn(move || {
                    let c = connect_reader(&db).unwrap();
                    let mut reads = 0u64;
                    while !stop.load(Ordering::Relaxed) {
                        c.query_row("SELECT count(*) FROM runs", [], |r| r.get::<_, i64>(0))
                            .unwrap();
                        reads += 1;
                    }
                    reads
                })
            })
            .collect();
        let probe = connection::rusqlite(&db).unwrap();
        let frames = |c: &Connection| -> i64 {
            c.query_row("PRAGMA wal_checkpoint(NOOP)", [], |r| r.get(1))
                .unwrap()
        };
        // Rows of 64 KiB: 16 or 17 pages a write, about five times RESTART_FRAMES in all.
        let blob = "x".repeat(64 * 1024);
        let (mut most, mut written, mut last, mut restarts) = (0, 0, 0, 0);
        for i in 0..1300 {
            let blob = blob.clone();
            engine
                .write(move |c, now| insert_run(c, &format!("r{i}"), now, &blob))
                .await
                .unwrap();
            written += 16;
            let now = frames(&probe);
            if now < last {
                restarts += 1;
            }
            (last, most) = (now, most.max(now));
        }
        stop.store(true, Ordering::Relaxed);
        let reads: u64 = readers.into_iter().map(|r| r.join().unwrap()).sum();
        assert!(reads > 1000, "the reads kept going ({reads})");
        assert!(written > 4 * RESTART_FRAMES);
        assert!(
            restarts >= 1 && most < written,
            "the WAL never started over: {most} frames at most ({written} pages written)"
        );
    }

    #[tokio::test]
    async fn the_wal_file_shrinks_back_after_one_large_transaction() {
        let (_dir, t) = fresh().await;
        let db = t.data().db_path();
        let engine = Engine::start(&db).unwrap();
        let wal = PathBuf::from(format!("{}-wal", db.display()));
        let limit: u64 = 32 << 20;
        assert_eq!(
            connection::PRAGMAS
                .iter()
                .find(|(k, _)| *k == "journal_size_limit")
                .map(|(_, v)| v.parse::<u64>().unwrap()),
            Some(limit)
        );
        let blob = "x".repeat(64 * 1024);
        // One write of 48 MiB: the WAL file grows past the limit.
        engine
            .write(move |c, now| {
                (0..768).try_for_each(|i| insert_run(c, &format!("big{i}"), now, &blob))
            })
            .await
            .unwrap();
        let grown = std::fs::metadata(&wal).unwrap().len();
        assert!(grown > limit, "the WAL file only reached {grown} bytes");
        // Small writes after it: the checkpointer copies it back and starts it over, and the
        // file is cut back to the limit.
        let deadline = std::time::Instant::now() + std::time::Duration::from_secs(20);
        let mut i = 0;
        let size = loop {
            let size = std::fs::metadata(&wal).unwrap().len();
            if size <= limit || std::time::Instant::now() > deadline {
                break size;
            }
            engine
                .write(move |c, now| insert_run(c, &format!("small{i}"), now, "y"))
                .await
                .unwrap();
            i += 1;
            tokio::time::sleep(std::time::Duration::from_millis(20)).await;
        };
        assert!(
            size <= limit,
            "the WAL file stayed at {size} bytes (limit {limit}, {grown} after the large write)"
        );
    }

    #[tokio::test]
    async fn a_failing_save_does_not_take_the_batch_down_and_caps_hold_inside_a_batch() {
        let (_dir, t) = fresh().await;
        synth::generate(
            t.data(),
            &synth::SynthSpec {
                steps: 2,
                frontiers_per_step: 3,
                annotators: vec![],
                ..Default::default()
            },
        )
        .await
        .unwrap();
        let mut ids = Vec::new();
        for name in ["a1", "a2", "a3"] {
            let token = t.create_account(name, Role::Annotator).await.unwrap();
            ids.push(t.account_by_token(&token).await.unwrap().unwrap().id);
        }
        let engine = Engine::start(&t.data().db_path()).unwrap();
        // Saves follow the queue: each step is given to the annotators saving it first.
        let given = [(1, ids[0]), (1, ids[1]), (1, ids[2]), (2, ids[2])];
        engine
            .write(move |c, now| {
                for (step, annotator) in given {
                    crate::store::queue::mark_seen(c, step, annotator, now)?;
                }
                Ok::<_, StoreError>(())
            })
            .await
            .unwrap();
        let reqs = [
            req(1, ids[0], &["A"]),
            req(1, ids[1], &["Z"]), // unknown frontier: rolled back alone
            req(1, ids[1], &["B"]),
            req(1, ids[2], &["C"]), // third annotator on a full step (within the same batch)
            req(99, ids[0], &[]),   // no such step
            req(2, ids[2], &[]),
        ];
        // Hold the writer while queueing, so it takes all six in one batch.
        let hold = engine.hold();
        let before = engine.batches();
        let pending: Vec<_> = reqs
            .into_iter()
            .map(|r| engine.write(move |c, now| save_in(c, &r, now)))
            .collect();
        tokio::time::sleep(std::time::Duration::from_millis(50)).await;
        drop(hold);
        let mut results = Vec::new();
        for p in pending {
            results.push(p.await);
        }
        assert_eq!(engine.batches() - before, 1, "one group commit for the six");
        assert!(results[0].is_ok());
        assert!(matches!(results[1], Err(SaveError::UnknownFrontier(_))));
        assert!(results[2].is_ok());
        assert!(matches!(results[3], Err(SaveError::Full)));
        assert!(matches!(results[4], Err(SaveError::Missing)));
        assert!(results[5].is_ok());
        let rows: Vec<(i64, i64, String, String)> = t
            .raw_rows(
                "SELECT f.step_id, l.annotator_id, f.letter, l.label FROM labels l JOIN frontiers f ON f.id = l.frontier_id ORDER BY 1, 2, 3",
                (),
            )
            .await
            .unwrap();
        let bad: Vec<(i64, i64, String)> = rows
            .iter()
            .filter(|r| r.3 == "bad")
            .map(|r| (r.0, r.1, r.2.clone()))
            .collect();
        assert_eq!(bad, vec![(1, ids[0], "A".into()), (1, ids[1], "B".into())]);
        assert_eq!(
            rows.len(),
            9,
            "3 frontiers × (a1, a2 on step 1; a3 on step 2)"
        );
        let history: i64 = t
            .raw_scalar("SELECT COUNT(*) FROM label_history", ())
            .await
            .unwrap();
        assert_eq!(history, 9);
    }

    #[tokio::test]
    async fn a_panicking_write_is_rolled_back_alone_and_the_engine_goes_on() {
        let (_dir, t) = fresh().await;
        kv_table(&t).await;
        let engine = Engine::start(&t.data().db_path()).unwrap();
        let hold = engine.hold();
        let a = engine.write(|c, _| {
            c.execute("INSERT INTO kv (key, value) VALUES ('a', '1')", [])?;
            Ok::<_, StoreError>(())
        });
        let boom = engine.write(|c, _| -> Result<(), StoreError> {
            c.execute("INSERT INTO kv (key, value) VALUES ('boom', '1')", [])?;
            panic!("a bug in one write");
        });
        let failing = engine.write(|c, _| {
            c.execute("INSERT INTO kv (key, value) VALUES ('f', '1')", [])?;
            c.execute("INSERT INTO no_such_table VALUES (1)", [])?;
            Ok::<_, StoreError>(())
        });
        let b = engine.write(|c, _| {
            c.execute("INSERT INTO kv (key, value) VALUES ('b', '1')", [])?;
            Ok::<_, StoreError>(())
        });
        tokio::time::sleep(std::time::Duration::from_millis(50)).await;
        drop(hold);
        assert!(a.await.is_ok());
        assert!(is(&boom.await.unwrap_err(), |k| matches!(
            k,
            Kind::Abandoned
        )));
        assert!(is(&failing.await.unwrap_err(), |k| matches!(
            k,
            Kind::Sqlite(_)
        )));
        assert!(b.await.is_ok());
        let keys: Vec<String> = t
            .raw_column(
                "SELECT key FROM kv WHERE key IN ('a', 'b', 'boom', 'f') ORDER BY key",
                (),
            )
            .await
            .unwrap();
        assert_eq!(keys, ["a", "b"]);
        // The writer thread survived the panic.
        let after = engine.write(|c, now| {
            c.execute("INSERT INTO kv (key, value) VALUES ('c', ?)", [now])?;
            Ok::<_, StoreError>(())
        });
        assert!(after.await.is_ok());
    }

    #[tokio::test]
    async fn reads_see_committed_writes_and_cannot_write() {
        let (_dir, t) = fresh().await;
        kv_table(&t).await;
        let engine = Engine::start(&t.data().db_path()).unwrap();
        engine
            .write(|c, _| {
                c.execute("INSERT INTO kv (key, value) VALUES ('seen', 'yes')", [])?;
                Ok::<_, StoreError>(())
            })
            .await
            .unwrap();
        let v: String = engine
            .read(|c| {
                Ok::<_, StoreError>(c.query_row(
                    "SELECT value FROM kv WHERE key = 'seen'",
                    [],
                    |r| r.get(0),
                )?)
            })
            .await
            .unwrap();
        assert_eq!(v, "yes");
        let w = engine
            .read(|c| Ok::<_, StoreError>(c.execute("DELETE FROM kv", [])?))
            .await;
        assert!(w.is_err(), "read connections are query_only");
    }

    #[tokio::test]
    async fn soft_writes_commit_apart_and_never_leave_labels_unsynced() {
        let (_dir, t) = fresh().await;
        let engine = Engine::start(&t.data().db_path()).unwrap();
        let level = |c: &Connection| c.query_row("PRAGMA synchronous", [], |r| r.get::<_, i64>(0));
        let hold = engine.hold();
        let before = engine.batches();
        let synced_first = engine.write(move |c, _| level(c).map_err(StoreError::from));
        let soft = engine.write_as(Durability::Soft, move |c, _| {
            level(c).map_err(StoreError::from)
        });
        let synced_after = engine.write(move |c, _| level(c).map_err(StoreError::from));
        tokio::time::sleep(std::time::Duration::from_millis(50)).await;
        drop(hold);
        // synchronous: 1 = NORMAL, 2 = FULL.
        assert_eq!(
            soft.await.unwrap(),
            1,
            "a soft write commits without the sync"
        );
        assert_eq!(synced_first.await.unwrap(), 2);
        assert_eq!(synced_after.await.unwrap(), 2);
        assert_eq!(
            engine.batches() - before,
            2,
            "one soft and one synced commit"
        );
        // Alone, a synced write after a soft one is synced too.
        let soft = engine.write_as(Durability::Soft, move |c, _| {
            level(c).map_err(StoreError::from)
        });
        assert_eq!(soft.await.unwrap(), 1);
        let synced = engine.write(move |c, _| level(c).map_err(StoreError::from));
        assert_eq!(synced.await.unwrap(), 2);
    }

    async fn kv_table(t: &Store) {
        t.raw_execute("CREATE TABLE kv (key TEXT PRIMARY KEY, value TEXT)", ())
            .await
            .unwrap();
    }
}
