//! The web app's database engine for its hot path (the queue, the step page, label saves):
//! one writer thread that owns the only write connection and group-commits, and a few read
//! connections used from Tokio's blocking pool.
//!
//! Why not sqlx here: sqlx's SQLite driver runs every connection on its own worker thread and
//! sends it each statement over a channel, so a save of ~10 statements costs ~20 thread
//! hand-offs, and the single writer spends most of its time waiting for wake-ups (measured with
//! `bench serve`: ~390 label PUTs/s with the server on about one core). Here a whole batch of
//! writes, or a whole page's reads, runs on one thread with rusqlite (the same bundled SQLite),
//! with one hand-off per request. Everything else (import, export, accounts, adjudication, the
//! CLI) stays on sqlx.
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
//! consistent snapshot) on a pooled `query_only` connection.
//!
//! The in-process **write lane** ([`Engine::lane`]) is held by the writer thread for each batch
//! and by the app's other (sqlx) writers, so they queue in FIFO order here instead of sleeping in
//! SQLite's busy handler.

use crate::store::now_ms;
use rusqlite::{Connection, OpenFlags};
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;
use tokio::sync::{Semaphore, mpsc, oneshot};

/// Most writes one group commit takes at once.
pub const MAX_BATCH: usize = 64;

/// Read connections kept, and reads run at once.
const READERS: usize = 4;

/// A database failure on the hot path.
#[derive(Debug, thiserror::Error)]
pub enum DbError {
    /// SQLite said no.
    #[error(transparent)]
    Sqlite(#[from] rusqlite::Error),
    /// The batch's commit failed: nothing of it is durable.
    #[error("group commit failed: {0}")]
    Commit(String),
    /// The write was dropped before it was committed (its batch failed to start, or the engine
    /// is shutting down).
    #[error("the write was not committed")]
    Abandoned,
    /// A read task failed.
    #[error("the read task failed")]
    ReadFailed,
    /// The engine has stopped.
    #[error("the database engine has stopped")]
    Stopped,
}

/// Opens a connection to the store's database (which [`crate::store::open`] created and
/// migrated): WAL, `busy_timeout` 10 s, foreign keys, `synchronous = FULL`.
pub fn connect(db_path: &Path) -> rusqlite::Result<Connection> {
    let c = Connection::open_with_flags(
        db_path,
        OpenFlags::SQLITE_OPEN_READ_WRITE | OpenFlags::SQLITE_OPEN_NO_MUTEX,
    )?;
    c.busy_timeout(Duration::from_secs(10))?;
    c.pragma_update(None, "journal_mode", "WAL")?;
    c.pragma_update(None, "synchronous", "FULL")?;
    c.pragma_update(None, "foreign_keys", true)?;
    c.set_prepared_statement_cache_capacity(64);
    Ok(c)
}

fn connect_reader(db_path: &Path) -> rusqlite::Result<Connection> {
    let c = connect(db_path)?;
    c.pragma_update(None, "query_only", true)?;
    Ok(c)
}

/// A write's answer, sent after its batch commits (`Err`: the commit failed).
type Done = Box<dyn FnOnce(Result<(), &str>) + Send>;
/// A queued write: runs inside the batch transaction (at the batch's time, Unix ms) and says
/// whether it succeeded (else it is rolled back to its savepoint).
type Task = Box<dyn FnOnce(&Connection, i64) -> (bool, Done) + Send>;

struct Inner {
    db_path: PathBuf,
    jobs: Option<mpsc::UnboundedSender<Task>>,
    thread: Option<std::thread::JoinHandle<()>>,
    lane: Arc<tokio::sync::Mutex<()>>,
    readers: Mutex<Vec<Connection>>,
    read_slots: Semaphore,
    batches: Arc<AtomicU64>,
}

impl Drop for Inner {
    fn drop(&mut self) {
        // Closing the queue lets the writer thread finish what is queued and close its
        // connection; wait for that so the database is closed cleanly.
        self.jobs.take();
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// The engine: cheap to clone, stops (after the queued writes) when the last clone is dropped.
#[derive(Clone)]
pub struct Engine {
    inner: Arc<Inner>,
}

impl Engine {
    /// Starts the writer thread on the database at `db_path` (already created and migrated).
    pub fn start(db_path: &Path) -> Result<Engine, DbError> {
        let conn = connect(db_path)?;
        let lane = Arc::new(tokio::sync::Mutex::new(()));
        let batches = Arc::new(AtomicU64::new(0));
        let (tx, rx) = mpsc::unbounded_channel();
        let thread = {
            let lane = lane.clone();
            let batches = batches.clone();
            std::thread::Builder::new()
                .name("ptp-writer".into())
                .spawn(move || writer(conn, lane, rx, batches))
                .map_err(|e| DbError::Commit(format!("cannot start the writer thread: {e}")))?
        };
        Ok(Engine {
            inner: Arc::new(Inner {
                db_path: db_path.to_path_buf(),
                jobs: Some(tx),
                thread: Some(thread),
                lane,
                readers: Mutex::new(Vec::new()),
                read_slots: Semaphore::new(READERS),
                batches,
            }),
        })
    }

    /// Queues a write for the next group commit (at once, in call order) and returns its answer,
    /// which arrives once the write is durable. `f` gets the connection, inside the batch's
    /// transaction and its own savepoint, and the batch's time (Unix ms); returning `Err` rolls
    /// back its statements alone. `f` runs on the writer thread and must not own a clone of the
    /// engine (dropping the last one there would make the thread wait for itself).
    pub fn write<T, E, F>(&self, f: F) -> impl Future<Output = Result<T, E>> + Send + 'static
    where
        T: Send + 'static,
        E: From<DbError> + Send + 'static,
        F: FnOnce(&Connection, i64) -> Result<T, E> + Send + 'static,
    {
        let (tx, rx) = oneshot::channel::<Result<T, E>>();
        let task: Task = Box::new(move |conn, now| {
            let r = f(conn, now);
            let ok = r.is_ok();
            let done: Done = Box::new(move |commit| {
                let _ = tx.send(match commit {
                    Ok(()) => r,
                    Err(e) => Err(E::from(DbError::Commit(e.to_string()))),
                });
            });
            (ok, done)
        });
        let queued = match &self.inner.jobs {
            Some(jobs) => jobs.send(task).is_ok(),
            None => false,
        };
        async move {
            if !queued {
                return Err(E::from(DbError::Stopped));
            }
            rx.await
                .unwrap_or_else(|_| Err(E::from(DbError::Abandoned)))
        }
    }

    /// Runs `f` on a read connection, in one read transaction, on the blocking pool.
    pub async fn read<T, E, F>(&self, f: F) -> Result<T, E>
    where
        T: Send + 'static,
        E: From<DbError> + Send + 'static,
        F: FnOnce(&Connection) -> Result<T, E> + Send + 'static,
    {
        let _slot = self
            .inner
            .read_slots
            .acquire()
            .await
            .map_err(|_| E::from(DbError::Stopped))?;
        let inner = self.inner.clone();
        tokio::task::spawn_blocking(move || {
            let pooled = inner.readers.lock().map(|mut r| r.pop()).unwrap_or(None);
            let conn = match pooled {
                Some(c) => c,
                None => connect_reader(&inner.db_path).map_err(DbError::from)?,
            };
            conn.execute_batch("BEGIN").map_err(DbError::from)?;
            let r = f(&conn);
            // A read transaction has nothing to lose: end it either way.
            if conn.execute_batch("COMMIT").is_ok()
                && let Ok(mut pool) = inner.readers.lock()
            {
                pool.push(conn);
            }
            r
        })
        .await
        .unwrap_or_else(|_| Err(E::from(DbError::ReadFailed)))
    }

    /// The in-process write lane (see the module docs).
    pub fn lane(&self) -> &tokio::sync::Mutex<()> {
        &self.inner.lane
    }

    /// Group commits run so far (for benchmarks and tests).
    pub fn batches(&self) -> u64 {
        self.inner.batches.load(Ordering::Relaxed)
    }
}

fn writer(
    conn: Connection,
    lane: Arc<tokio::sync::Mutex<()>>,
    mut rx: mpsc::UnboundedReceiver<Task>,
    batches: Arc<AtomicU64>,
) {
    let mut batch: Vec<Task> = Vec::with_capacity(MAX_BATCH);
    while let Some(first) = rx.blocking_recv() {
        batch.push(first);
        let _lane = lane.blocking_lock();
        // Whatever queued up while the lane was busy joins this batch.
        while batch.len() < MAX_BATCH {
            match rx.try_recv() {
                Ok(t) => batch.push(t),
                Err(_) => break,
            }
        }
        commit_batch(&conn, batch.drain(..));
        batches.fetch_add(1, Ordering::Relaxed);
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
