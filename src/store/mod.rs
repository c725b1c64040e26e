//! The store: the only place with SQL. One [`Store`] owns the database and every statement;
//! the rest of the crate sees domain types and the store's error types.
//!
//! - **the migrations** (`migrate.rs`, sqlx's migrator on a connection of its own) bring the
//!   schema up to date when a store is opened, and nothing else.
//! - **the engine** (`engine.rs`, rusqlite on its own threads) runs every statement after that,
//!   for the web server and the commands alike: reads on pooled `query_only` connections,
//!   writes group-committed by one writer thread.
//!
//! Both take their settings from [`connection`], the one place that sets the pragmas.
//!
//! The data folder (`--data`, default `./ptp-data`) holds `ptp.sqlite` and the content-addressed
//! image store (`images/`, `thumbs/`).

use std::path::{Path, PathBuf};
use std::sync::Arc;

pub mod accounts;
pub mod adjudication;
pub mod audit;
pub mod backup;
pub mod dataset;
mod engine;
pub mod flags;
pub mod import;
pub mod labels_csv;
mod migrate;
pub mod notes;
pub mod progress;
pub mod queue;
/// Raw SQL for tests (`test-support`).
#[cfg(any(test, feature = "test-support"))]
pub mod raw;
pub mod save;
pub mod review;
mod sql_types;
pub mod status;
pub mod step_view;
pub mod synth;

pub use accounts::{Account, Role};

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

/// Connection settings, for the migrations and the engine: written once here.
pub(crate) mod connection {
    use std::path::Path;
    use std::time::Duration;

    /// How long a connection waits for another's write lock before giving up.
    pub const BUSY_TIMEOUT: Duration = Duration::from_secs(10);

    /// Every connection's pragmas. WAL keeps readers from blocking the writer;
    /// `synchronous = FULL` makes every acknowledged commit durable even across power loss, not
    /// just process crashes; SQLite leaves foreign keys off unless asked. `temp_store = MEMORY`
    /// keeps the statement journals in memory: every save runs in a savepoint of a group commit,
    /// and each page it touches was first copied into a temporary file (a write system call per
    /// page, a sixth of the writer's time under load). `journal_size_limit`: once the WAL starts
    /// over, its file is cut back to 32 MiB, twice what the checkpointer lets it reach before it
    /// starts it over (one large transaction, such as a big import, otherwise leaves it at its
    /// largest size for good).
    pub const PRAGMAS: [(&str, &str); 5] = [
        ("journal_mode", "WAL"),
        ("synchronous", "FULL"),
        ("foreign_keys", "ON"),
        ("temp_store", "MEMORY"),
        ("journal_size_limit", "33554432"),
    ];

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

/// Why a store operation failed: the one error type of the store's functions (beside the refusals
/// with their own types: [`save::SaveError`], [`accounts::AccountError`],
/// [`labels_csv::ImportError`], [`adjudication::AdjudicationError`], which wrap it for database
/// failures). Opaque to the rest of the crate, which answers it with a 500 (never showing it) or
/// prints it (the CLI): its message says what failed, the source chain why.
#[derive(Debug, thiserror::Error)]
#[error(transparent)]
pub struct StoreError(#[from] Kind);

#[derive(Debug, thiserror::Error)]
enum Kind {
    /// SQLite said no.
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
    /// Refused in words (no database in the folder, a backup that is damaged or not one, a data
    /// folder that is not empty, an import that met another): the message says it all.
    #[error("{0}")]
    Refused(String),
    /// What failed (a file, the schema, a step of an operation), and why in the source.
    #[error("{what}")]
    Failed {
        what: String,
        #[source]
        source: Box<dyn std::error::Error + Send + Sync>,
    },
    /// An error of a helper outside the store (atomic files), as it is.
    #[error(transparent)]
    Outside(Box<dyn std::error::Error + Send + Sync>),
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
    fn refused(message: impl Into<String>) -> Self {
        StoreError(Kind::Refused(message.into()))
    }
    fn failed(
        what: impl Into<String>,
        source: impl Into<Box<dyn std::error::Error + Send + Sync>>,
    ) -> Self {
        StoreError(Kind::Failed {
            what: what.into(),
            source: source.into(),
        })
    }
    fn outside(e: impl Into<Box<dyn std::error::Error + Send + Sync>>) -> Self {
        StoreError(Kind::Outside(e.into()))
    }
    /// This error under a message saying what failed.
    fn context(self, what: impl Into<String>) -> Self {
        StoreError::failed(what, self)
    }
    /// True when a unique constraint refused the write.
    fn is_unique_violation(&self) -> bool {
        match &self.0 {
            Kind::Sqlite(rusqlite::Error::SqliteFailure(e, _)) => {
                e.extended_code == rusqlite::ffi::SQLITE_CONSTRAINT_UNIQUE
                    || e.extended_code == rusqlite::ffi::SQLITE_CONSTRAINT_PRIMARYKEY
            }
            _ => false,
        }
    }
}

/// The open store of a data folder: cheap to clone (one engine, shared).
#[derive(Clone)]
pub struct Store {
    inner: Arc<Inner>,
}

struct Inner {
    data: DataDir,
    engine: engine::Engine,
    /// When migration 0005 was applied (Unix ms), read once at open (see `import.rs`).
    identity_since_ms: Option<i64>,
    /// One staged import at a time per store (its staging tables are the writer's).
    import_slot: tokio::sync::Mutex<()>,
}

impl Store {
    /// Opens (creating if needed) the data folder's database, brings its schema up to date and
    /// starts the engine (its writer thread; read connections open on first use).
    pub async fn open(data: &DataDir) -> Result<Store, StoreError> {
        std::fs::create_dir_all(data.root()).map_err(|e| {
            StoreError::failed(
                format!("cannot create data folder {}", data.root().display()),
                e,
            )
        })?;
        let identity_since_ms = migrate::run(&data.db_path()).await.map_err(|(what, e)| {
            StoreError::failed(format!("{what} {}", data.db_path().display()), e)
        })?;
        let engine = engine::Engine::start(&data.db_path()).map_err(|e| {
            e.context(format!(
                "cannot start the engine on {}",
                data.db_path().display()
            ))
        })?;
        Ok(Store {
            inner: Arc::new(Inner {
                data: data.clone(),
                engine,
                identity_since_ms,
                import_slot: tokio::sync::Mutex::new(()),
            }),
        })
    }

    /// Opens the data folder's database, refusing a folder that has none (a typo in `--data`
    /// should not silently create an empty store).
    pub async fn open_existing(data: &DataDir) -> Result<Store, StoreError> {
        if data.is_fresh() {
            return Err(StoreError::refused(format!(
                "{}: no ptp-calib database here (import a run first, or pass --data)",
                data.root().display()
            )));
        }
        Store::open(data).await
    }

    /// The data folder.
    pub fn data(&self) -> &DataDir {
        &self.inner.data
    }

    /// Waits for every write queued so far to commit and copies the WAL back into the database
    /// file as far as no reader holds it (a passive checkpoint), so another process finds the
    /// store whole and compact. The store stays usable; the engine stops when the last clone of
    /// the store is dropped, after its queued writes.
    pub async fn close(&self) {
        if let Err(e) = self.engine().flush().await {
            tracing::warn!("closing the store: {e}");
        }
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
        let n: i64 = self
            .read(|c| c.query_row("SELECT COUNT(*) FROM runs", [], |r| r.get(0)))
            .await?;
        Ok(n == 0)
    }

    /// Every step with its frontiers, labels and adjudications (see [`dataset::load`]).
    pub async fn load_dataset(
        &self,
    ) -> Result<Vec<crate::calib::labelled::StepRecord>, StoreError> {
        dataset::load(self).await
    }

    /// Every step as [`Store::load_dataset`] gives it, with one trace per step (agent, choice,
    /// frontier cells, images and keys) for the offline evaluation (see
    /// [`dataset::load_with_traces`]).
    pub async fn load_dataset_with_traces(
        &self,
    ) -> Result<
        (
            Vec<crate::calib::labelled::StepRecord>,
            Vec<crate::calib::eval::StepTrace>,
        ),
        StoreError,
    > {
        dataset::load_with_traces(self).await
    }

    /// The store's counts (see [`status::status`]).
    pub async fn status(&self, per_step: u32) -> Result<status::Status, StoreError> {
        self.read(move |c| status::status(c, per_step)).await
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
}

/// Current time as Unix milliseconds, the unit of every `*_ms` column.
pub use crate::provenance::now_ms;
