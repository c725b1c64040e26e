//! The store: the only place with SQL. One [`Store`] owns both connection kinds and every
//! statement; the rest of the crate sees domain types and one error type, [`StoreError`].
//!
//! - **sqlx** (an async pool) keeps the schema and the batch paths: migrations, import, export,
//!   labels CSV, backups, the CLI's account management.
//! - **the engine** (`engine.rs`, rusqlite on its own threads) owns the web server's whole
//!   request path, authentication included: reads on pooled `query_only` connections, writes
//!   group-committed by one writer thread. How writes queue (the in-process write lane) is the
//!   store's private business.
//!
//! Both open their connections through [`connection`], the one place that sets the pragmas.
//!
//! The data folder (`--data`, default `./ptp-data`) holds `ptp.sqlite` and the content-addressed
//! image store (`images/`, `thumbs/`).

use anyhow::Context;
use sqlx::SqlitePool;
use sqlx::sqlite::SqlitePoolOptions;
use std::path::{Path, PathBuf};
use std::sync::Arc;

pub mod accounts;
pub mod adjudication;
pub mod annotate;
pub mod audit;
pub mod backup;
pub mod dataset;
mod engine;
pub mod flags;
pub mod import;
pub mod labels_csv;
pub mod notes;
pub mod queue;
#[doc(hidden)]
pub mod raw;
mod sql_types;
pub mod status;
pub mod synth;

pub use accounts::{Account, Role};

/// The schema, embedded at compile time from `migrations/`.
pub static MIGRATOR: sqlx::migrate::Migrator = sqlx::migrate!("./migrations");

/// File name of the database inside the data folder.
pub const DB_FILE: &str = "ptp.sqlite";

/// Paths inside a data folder.
#[derive(Debug, Clone)]
pub struct DataDir {
    root: PathBuf,
}

impl DataDir {
    /// Wraps a data folder path (not created until [`Store::open`]).
    pub fn new(root: impl Into<PathBuf>) -> Self {
        DataDir { root: root.into() }
    }
    /// The folder itself.
    pub fn root(&self) -> &Path {
        &self.root
    }
    /// The SQLite database file.
    pub fn db_path(&self) -> PathBuf {
        self.root.join(DB_FILE)
    }
    /// Where an original image with this SHA-256 (hex) is stored.
    pub fn image_path(&self, sha256: &str) -> PathBuf {
        self.root.join("images").join(&sha256[..2]).join(sha256)
    }
    /// Where the JPEG thumbnail of the image with this SHA-256 is stored.
    pub fn thumb_path(&self, sha256: &str) -> PathBuf {
        self.root
            .join("thumbs")
            .join(&sha256[..2])
            .join(format!("{sha256}.jpg"))
    }
    /// True when the folder does not exist or holds no database yet.
    pub fn is_fresh(&self) -> bool {
        !self.db_path().exists()
    }
}

/// Connection settings, for both libraries: written once here.
pub(crate) mod connection {
    use std::path::Path;
    use std::str::FromStr;
    use std::time::Duration;

    /// How long a connection waits for another's write lock before giving up.
    pub const BUSY_TIMEOUT: Duration = Duration::from_secs(10);

    /// Every connection's pragmas. WAL keeps readers from blocking the writer;
    /// `synchronous = FULL` makes every acknowledged commit durable even across power loss, not
    /// just process crashes; SQLite leaves foreign keys off unless asked.
    pub const PRAGMAS: [(&str, &str); 3] = [
        ("journal_mode", "WAL"),
        ("synchronous", "FULL"),
        ("foreign_keys", "ON"),
    ];

    /// sqlx options for the database file (created if missing).
    pub fn sqlx_options(db_path: &Path) -> anyhow::Result<sqlx::sqlite::SqliteConnectOptions> {
        let url = format!("sqlite://{}", db_path.display());
        let mut o = sqlx::sqlite::SqliteConnectOptions::from_str(&url)
            .map_err(|e| anyhow::anyhow!("bad database path {}: {e}", db_path.display()))?
            .create_if_missing(true)
            .busy_timeout(BUSY_TIMEOUT);
        for (k, v) in PRAGMAS {
            o = o.pragma(k, v);
        }
        Ok(o)
    }

    /// A rusqlite connection to the (existing) database file, for the engine.
    pub fn rusqlite(db_path: &Path) -> rusqlite::Result<rusqlite::Connection> {
        use rusqlite::OpenFlags;
        let c = rusqlite::Connection::open_with_flags(
            db_path,
            OpenFlags::SQLITE_OPEN_READ_WRITE | OpenFlags::SQLITE_OPEN_NO_MUTEX,
        )?;
        c.busy_timeout(BUSY_TIMEOUT)?;
        for (k, v) in PRAGMAS {
            c.pragma_update(None, k, v)?;
        }
        c.set_prepared_statement_cache_capacity(64);
        Ok(c)
    }
}

/// A database failure: opaque to the rest of the crate (which answers it with a 500 or an error
/// message), with its cause in the message and the source chain.
#[derive(Debug, thiserror::Error)]
#[error(transparent)]
pub struct StoreError(#[from] Kind);

#[derive(Debug, thiserror::Error)]
enum Kind {
    /// sqlx said no.
    #[error(transparent)]
    Sqlx(#[from] sqlx::Error),
    /// rusqlite (the engine) said no.
    #[error(transparent)]
    Sqlite(#[from] rusqlite::Error),
    /// A group commit failed: nothing of its batch is durable.
    #[error("group commit failed: {0}")]
    Commit(String),
    /// The write was dropped before it was committed (its batch failed to start, it panicked,
    /// or the engine is shutting down).
    #[error("the write was not committed")]
    Abandoned,
    /// A read task failed.
    #[error("the read task failed")]
    ReadFailed,
    /// The engine has stopped.
    #[error("the database engine has stopped")]
    Stopped,
    /// A stored value is not what the schema promises.
    #[error("corrupt row: {0}")]
    Corrupt(String),
}

impl From<sqlx::Error> for StoreError {
    fn from(e: sqlx::Error) -> Self {
        StoreError(Kind::Sqlx(e))
    }
}

impl From<rusqlite::Error> for StoreError {
    fn from(e: rusqlite::Error) -> Self {
        StoreError(Kind::Sqlite(e))
    }
}

impl StoreError {
    fn corrupt(what: impl Into<String>) -> Self {
        StoreError(Kind::Corrupt(what.into()))
    }
    /// True when a unique constraint refused the write.
    fn is_unique_violation(&self) -> bool {
        match &self.0 {
            Kind::Sqlx(sqlx::Error::Database(e)) => e.is_unique_violation(),
            Kind::Sqlite(rusqlite::Error::SqliteFailure(e, _)) => {
                e.extended_code == rusqlite::ffi::SQLITE_CONSTRAINT_UNIQUE
                    || e.extended_code == rusqlite::ffi::SQLITE_CONSTRAINT_PRIMARYKEY
            }
            _ => false,
        }
    }
}

/// The open store of a data folder: cheap to clone (one pool, one engine, shared).
#[derive(Clone)]
pub struct Store {
    inner: Arc<Inner>,
}

struct Inner {
    data: DataDir,
    pool: SqlitePool,
    engine: engine::Engine,
}

impl Store {
    /// Opens (creating if needed) the data folder's database, brings its schema up to date and
    /// starts the engine (its writer thread; read connections open on first use).
    pub async fn open(data: &DataDir) -> anyhow::Result<Store> {
        std::fs::create_dir_all(data.root())
            .with_context(|| format!("cannot create data folder {}", data.root().display()))?;
        let pool = SqlitePoolOptions::new()
            .max_connections(8)
            .connect_with(connection::sqlx_options(&data.db_path())?)
            .await
            .with_context(|| format!("cannot open database {}", data.db_path().display()))?;
        MIGRATOR
            .run(&pool)
            .await
            .with_context(|| format!("cannot migrate database {}", data.db_path().display()))?;
        let engine = engine::Engine::start(&data.db_path())
            .with_context(|| format!("cannot start the engine on {}", data.db_path().display()))?;
        Ok(Store {
            inner: Arc::new(Inner {
                data: data.clone(),
                pool,
                engine,
            }),
        })
    }

    /// Opens the data folder's database, refusing a folder that has none (a typo in `--data`
    /// should not silently create an empty store).
    pub async fn open_existing(data: &DataDir) -> anyhow::Result<Store> {
        if data.is_fresh() {
            anyhow::bail!(
                "{}: no ptp-calib database here (import a run first, or pass --data)",
                data.root().display()
            );
        }
        Store::open(data).await
    }

    /// The data folder.
    pub fn data(&self) -> &DataDir {
        &self.inner.data
    }

    /// Closes the sqlx pool (checkpointing the WAL when it was the last connection). The
    /// engine stops when the last clone of the store is dropped, after its queued writes.
    pub async fn close(&self) {
        self.inner.pool.close().await;
    }

    /// Group commits the engine has run so far (for benchmarks and tests).
    pub fn group_commits(&self) -> u64 {
        self.inner.engine.batches()
    }

    /// Reads the engine has run on its read pool so far, off the calling thread (for tests: a
    /// request's own reads run inline, on the request's thread, and do not count).
    pub fn pool_reads(&self) -> u64 {
        self.inner.engine.pool_reads()
    }

    /// True when no run has been imported yet.
    pub async fn has_no_runs(&self) -> Result<bool, StoreError> {
        let n: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM runs")
            .fetch_one(self.pool())
            .await?;
        Ok(n == 0)
    }

    /// Every step with its frontiers, labels and adjudications (see [`dataset::load`]).
    pub async fn load_dataset(&self) -> anyhow::Result<Vec<crate::calib::labelled::StepRecord>> {
        dataset::load(self).await
    }

    /// Every step as [`Store::load_dataset`] gives it, with one trace per step (agent, choice,
    /// frontier cells, images and keys) for the offline evaluation (see
    /// [`dataset::load_with_traces`]).
    pub async fn load_dataset_with_traces(
        &self,
    ) -> anyhow::Result<(
        Vec<crate::calib::labelled::StepRecord>,
        Vec<crate::calib::eval::StepTrace>,
    )> {
        dataset::load_with_traces(self).await
    }

    /// The store's counts (see [`status::status`]).
    pub async fn status(&self, per_step: u32) -> anyhow::Result<status::Status> {
        status::status(self.pool(), per_step).await
    }

    fn pool(&self) -> &SqlitePool {
        &self.inner.pool
    }

    fn engine(&self) -> &engine::Engine {
        &self.inner.engine
    }

    /// Runs `f` on one of the engine's read connections, in one read transaction.
    async fn read<T: Send + 'static>(
        &self,
        f: impl FnOnce(&rusqlite::Connection) -> rusqlite::Result<T> + Send + 'static,
    ) -> Result<T, StoreError> {
        self.engine()
            .read(move |c| f(c).map_err(StoreError::from))
            .await
    }

    /// Runs `f` on one of the engine's read connections on this thread (a point read of the
    /// request path; see `engine.rs`).
    fn read_inline<T>(
        &self,
        f: impl FnOnce(&rusqlite::Connection) -> rusqlite::Result<T>,
    ) -> Result<T, StoreError> {
        self.engine()
            .read_inline(move |c| f(c).map_err(StoreError::from))
    }

    /// Runs `f` in the engine's next group commit (see `engine.rs`), at the batch's time.
    async fn write<T: Send + 'static>(
        &self,
        f: impl FnOnce(&rusqlite::Connection, i64) -> rusqlite::Result<T> + Send + 'static,
    ) -> Result<T, StoreError> {
        self.engine()
            .write(move |c, now| f(c, now).map_err(StoreError::from))
            .await
    }

    /// [`Store::write`] for a reservation that need not wait for the disk (see `engine.rs`,
    /// soft writes).
    async fn write_soft<T: Send + 'static>(
        &self,
        f: impl FnOnce(&rusqlite::Connection, i64) -> rusqlite::Result<T> + Send + 'static,
    ) -> Result<T, StoreError> {
        self.engine()
            .write_as(engine::Durability::Soft, move |c, now| {
                f(c, now).map_err(StoreError::from)
            })
            .await
    }

    /// Runs an sqlx write in the write lane, so the app's writers queue in FIFO order here
    /// instead of sleeping in SQLite's busy handler while the engine commits.
    async fn lane(&self) -> tokio::sync::MutexGuard<'_, ()> {
        self.inner.engine.lane().lock().await
    }
}

/// Current time as Unix milliseconds, the unit of every `*_ms` column.
pub use crate::provenance::now_ms;
