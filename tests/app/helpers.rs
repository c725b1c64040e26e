//! Shared test helpers: a fresh data folder per test, the built binary.

#![allow(dead_code)]

use ptp_calib::store::{DataDir, Role, Store};
use std::path::PathBuf;

/// A fresh data folder with a migrated database; the folder is removed when the guard drops.
pub struct TestData {
    pub dir: tempfile::TempDir,
    pub data: DataDir,
    pub store: Store,
}

pub async fn fresh_data() -> TestData {
    let dir = tempfile::tempdir().expect("tempdir");
    let data = DataDir::new(dir.path().join("ptp-data"));
    let store = Store::open(&data).await.expect("open store");
    TestData { dir, data, store }
}

/// A fresh data folder holding `steps` unlabelled synthetic steps of `frontiers` frontiers each.
pub async fn unlabelled_store(steps: u32, frontiers: u32, seed: u64) -> TestData {
    let t = fresh_data().await;
    let spec = ptp_calib::store::synth::SynthSpec {
        steps,
        frontiers_per_step: frontiers,
        annotators: vec![],
        disagreement: 0.0,
        seed,
    };
    ptp_calib::store::synth::generate(&t.data, &spec)
        .await
        .expect("synthetic store");
    t
}

/// Serves `router` on a free loopback port: its base URL and the server task.
pub async fn serve_loopback(
    router: axum::Router,
) -> (String, tokio::task::JoinHandle<std::io::Result<()>>) {
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let base = format!("http://{}", listener.local_addr().unwrap());
    (
        base,
        tokio::spawn(async move { axum::serve(listener, router).await }),
    )
}

/// A new account with a browser session: its id, token and `Cookie` header value.
pub async fn signed_in(store: &Store, name: &str, role: Role) -> (i64, String, String) {
    let token = store.create_account(name, role).await.unwrap();
    let (account, sid) = store.open_session(&token).await.unwrap().unwrap();
    (
        account.id,
        token,
        format!("{}={sid}", ptp_calib::web::auth::COOKIE),
    )
}

/// `img` encoded as `format` (PNG, JPEG) in memory.
pub fn encoded(img: &image::RgbImage, format: image::ImageFormat) -> Vec<u8> {
    let mut out = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut out), format)
        .unwrap();
    out
}

/// The `ptp-calib` binary built for this test run.
pub fn bin() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_ptp-calib"))
}
