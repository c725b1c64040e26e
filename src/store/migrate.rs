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

/// Migrations whose text changed after they shipped, in SQL comments only, with the SHA-384 of
/// the text they were first applied with. A store that applied that text has its recorded
/// checksum moved to the current file's before the migrator compares them; any other
/// difference from what a store applied is still refused. (Applied migrations are otherwise
/// never edited: see CONTRIBUTING.md.)
const COMMENT_EDITS: [(i64, &str); 3] = [
    (
        1,
        "de668b740b28698a81e1536dad05902dd033fb96c41b1420e8b8540948df912b7b1e9f205d6865d5ede1992583b2737a",
    ),
    (
        3,
        "9a7733a33f7c25e23d25dcafa565fdd5ab349edbc3773f8ec2d765682fba7d8137126bc882e1eeed43fab2175de4c4ba",
    ),
    (
        5,
        "e32056e554dd2f9dde560bdb8c2ba96f57d0b18a893d22235f40cfad20aea40b27af5ee075b16c143ecbc5721492fba4",
    ),
];

/// Moves the recorded checksum of each of [`COMMENT_EDITS`] applied with its old text to the
/// current one (nothing on a new database, or one that applied the current text).
async fn accept_comment_edits(conn: &mut SqliteConnection) -> Result<(), Failure> {
    let table: Option<String> = sqlx::query_scalar(
        "SELECT name FROM sqlite_master WHERE type = 'table' AND name = '_sqlx_migrations'",
    )
    .fetch_optional(&mut *conn)
    .await
    .map_err(|e| ("cannot read the migration history of", e.into()))?;
    if table.is_none() {
        return Ok(());
    }
    for (version, old) in COMMENT_EDITS {
        let Some(current) = MIGRATOR.iter().find(|m| m.version == version) else {
            continue;
        };
        let old = hex::decode(old).expect("a hex constant");
        sqlx::query("UPDATE _sqlx_migrations SET checksum = ? WHERE version = ? AND checksum = ?")
            .bind(current.checksum.as_ref())
            .bind(version)
            .bind(&old)
            .execute(&mut *conn)
            .await
            .map_err(|e| ("cannot update the migration history of", e.into()))?;
    }
    Ok(())
}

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
    accept_comment_edits(&mut conn).await?;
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

#[cfg(test)]
mod tests {
    use super::*;

    async fn checksum(db: &Path, version: i64) -> Vec<u8> {
        let mut c = options(db).unwrap().connect().await.unwrap();
        sqlx::query_scalar("SELECT checksum FROM _sqlx_migrations WHERE version = ?")
            .bind(version)
            .fetch_one(&mut c)
            .await
            .unwrap()
    }

    async fn set_checksum(db: &Path, version: i64, bytes: &[u8]) {
        let mut c = options(db).unwrap().connect().await.unwrap();
        sqlx::query("UPDATE _sqlx_migrations SET checksum = ? WHERE version = ?")
            .bind(bytes)
            .bind(version)
            .execute(&mut c)
            .await
            .unwrap();
    }

    /// A store that applied a migration's text from before its comment-only edit opens, its
    /// recorded checksum moved to the current one; any other recorded checksum is refused as
    /// before. Mutation: `accept_comment_edits` not called (the first open fails).
    #[tokio::test]
    async fn a_store_migrated_before_a_comment_edit_opens_and_a_tampered_one_does_not() {
        let dir = tempfile::tempdir().unwrap();
        let db = dir.path().join("ptp.sqlite");
        run(&db).await.unwrap();
        for (version, old) in COMMENT_EDITS {
            let current = MIGRATOR.iter().find(|m| m.version == version).unwrap();
            assert_ne!(hex::decode(old).unwrap(), current.checksum.as_ref(), "version {version} is edited");
            set_checksum(&db, version, &hex::decode(old).unwrap()).await;
        }
        run(&db).await.expect("a store of the old texts opens");
        for (version, _) in COMMENT_EDITS {
            let current = MIGRATOR.iter().find(|m| m.version == version).unwrap();
            assert_eq!(checksum(&db, version).await, current.checksum.as_ref());
        }
        set_checksum(&db, 3, &[7u8; 48]).await;
        let err = run(&db).await.expect_err("another text is refused");
        assert_eq!(err.0, "cannot migrate database");
    }
}
