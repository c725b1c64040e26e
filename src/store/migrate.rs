//! The schema: the numbered files of `migrations/`, embedded at compile time and applied with
//! sqlx's migrator when a store is opened, on a connection of their own that is closed again
//! before the engine starts. This is the one place sqlx is used; every statement after the
//! migrations runs on the engine (`engine.rs`).

use super::connection::{BUSY_TIMEOUT, PRAGMAS};
use sqlx::sqlite::{SqliteConnectOptions, SqliteConnection};
use sqlx::{ConnectOptions, Connection};
use std::path::Path;
use std::str::FromStr;

/// The schema, embedded at compile time from `migrations/`.
static MIGRATOR: sqlx::migrate::Migrator = sqlx::migrate!("./migrations");

/// What a migration step failed at, and why (the cause's own message).
pub(super) type Failure = (&'static str, Box<dyn std::error::Error + Send + Sync>);

/// Options for the database file (created if missing), with every connection's pragmas.
fn options(db_path: &Path) -> Result<SqliteConnectOptions, Failure> {
    let url = format!("sqlite://{}", db_path.display());
    let mut o = SqliteConnectOptions::from_str(&url)
        .map_err(|e| ("bad database path", e.into()))?
        .create_if_missing(true)
        .busy_timeout(BUSY_TIMEOUT);
    for (k, v) in PRAGMAS {
        o = o.pragma(k, v);
    }
    Ok(o)
}

/// Creates the database file if needed and brings its schema up to date. Returns when this
/// store started keeping `key` and `chosen` (migration 0005) as Unix milliseconds (whole
/// seconds, as the migrator records it), `None` when that migration is not recorded.
pub(super) async fn run(db_path: &Path) -> Result<Option<i64>, Failure> {
    let mut conn: SqliteConnection = options(db_path)?
        .connect()
        .await
        .map_err(|e| ("cannot open database", e.into()))?;
    MIGRATOR
        .run(&mut conn)
        .await
        .map_err(|e| ("cannot migrate database", e.into()))?;
    let identity_since: Option<i64> = sqlx::query_scalar(
        "SELECT CAST(strftime('%s', installed_on) AS INTEGER) * 1000 FROM _sqlx_migrations \
          WHERE version = 5",
    )
    .fetch_optional(&mut conn)
    .await
    .map_err(|e| ("cannot read the migration history of", e.into()))?
    .flatten();
    conn.close()
        .await
        .map_err(|e| ("cannot close the migration connection to", e.into()))?;
    Ok(identity_since)
}
