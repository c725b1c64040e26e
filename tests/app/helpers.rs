//! Shared test helpers: a fresh data folder per test, the built binary.

#![allow(dead_code)]

use ptp_calib::store::{self, DataDir};
use sqlx::SqlitePool;
use std::path::PathBuf;

/// A fresh data folder with a migrated database; the folder is removed when the guard drops.
pub struct TestData {
    pub dir: tempfile::TempDir,
    pub data: DataDir,
    pub pool: SqlitePool,
}

pub async fn fresh_data() -> TestData {
    let dir = tempfile::tempdir().expect("tempdir");
    let data = DataDir::new(dir.path().join("ptp-data"));
    let pool = store::open(&data).await.expect("open store");
    TestData { dir, data, pool }
}

impl TestData {
    /// A plain rusqlite connection to the test database (for the hot-path store functions).
    pub fn conn(&self) -> rusqlite::Connection {
        ptp_calib::store::engine::connect(&self.data.db_path()).expect("connect")
    }
}

/// The `ptp-calib` binary built for this test run.
pub fn bin() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_ptp-calib"))
}
