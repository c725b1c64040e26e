//! The SQLite store: pool setup (WAL, busy_timeout, foreign keys) and the embedded migrations.
//!
//! The data folder (`--data`, default `./ptp-data`) holds `ptp.sqlite` and the content-addressed
//! image store (`images/`, `thumbs/`).

use anyhow::Context;
use sqlx::SqlitePool;
use sqlx::sqlite::{SqliteConnectOptions, SqliteJournalMode, SqlitePoolOptions, SqliteSynchronous};
use std::path::{Path, PathBuf};
use std::str::FromStr;
use std::time::Duration;

pub mod accounts;
pub mod adjudication;
pub mod annotate;
pub mod backup;
pub mod dataset;
pub mod engine;
pub mod import;
pub mod labels_csv;
pub mod queue;
pub mod status;
pub mod synth;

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
    /// Wraps a data folder path (not created until [`open`]).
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

/// Connection options for the database file: WAL, `busy_timeout`, foreign keys, full sync.
///
/// `synchronous = FULL` makes every acknowledged commit durable even across power loss, not just
/// process crashes; the WAL keeps readers from blocking the writer.
pub fn connect_options(db_path: &Path) -> anyhow::Result<SqliteConnectOptions> {
    let url = format!("sqlite://{}", db_path.display());
    Ok(SqliteConnectOptions::from_str(&url)
        .with_context(|| format!("bad database path {}", db_path.display()))?
        .create_if_missing(true)
        .journal_mode(SqliteJournalMode::Wal)
        .synchronous(SqliteSynchronous::Full)
        .busy_timeout(Duration::from_secs(10))
        .foreign_keys(true))
}

/// Opens (creating if needed) the data folder's database and brings its schema up to date.
pub async fn open(data: &DataDir) -> anyhow::Result<SqlitePool> {
    std::fs::create_dir_all(data.root())
        .with_context(|| format!("cannot create data folder {}", data.root().display()))?;
    let pool = SqlitePoolOptions::new()
        .max_connections(8)
        .connect_with(connect_options(&data.db_path())?)
        .await
        .with_context(|| format!("cannot open database {}", data.db_path().display()))?;
    MIGRATOR
        .run(&pool)
        .await
        .with_context(|| format!("cannot migrate database {}", data.db_path().display()))?;
    Ok(pool)
}

/// Current time as Unix milliseconds, the unit of every `*_ms` column.
pub fn now_ms() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_millis() as i64)
        .unwrap_or(0)
}
