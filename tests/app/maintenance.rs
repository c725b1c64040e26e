//! `backup`, `restore` and `check`.

use crate::helpers::{bin, fresh_data};
use ptp_calib::store::{DataDir, Store, synth};
use std::process::Command;

#[tokio::test]
async fn backup_restore_round_trip_and_check() {
    let t = fresh_data().await;
    synth::generate(
        &t.data,
        &synth::SynthSpec {
            steps: 24,
            frontiers_per_step: 4,
            ..Default::default()
        },
    )
    .await
    .unwrap();
    assert!(t.store.check().await.unwrap().is_empty());
    let out = t.dir.path().join("backup-1");
    let m = t.store.backup(&out).await.unwrap();
    assert!(m.files.contains_key("ptp.sqlite"));
    assert!(m.files.keys().any(|k| k.starts_with("images/")));
    // A second backup into the same folder is refused.
    assert!(t.store.backup(&out).await.is_err());

    let restored = DataDir::new(t.dir.path().join("restored"));
    Store::restore(&out, &restored).await.unwrap();
    let pool2 = Store::open(&restored).await.unwrap();
    assert_eq!(
        t.store.load_dataset().await.unwrap(),
        pool2.load_dataset().await.unwrap()
    );
    assert!(pool2.check().await.unwrap().is_empty());
    // Restoring over a non-empty folder is refused.
    let err = Store::restore(&out, &restored)
        .await
        .unwrap_err()
        .to_string();
    assert!(err.contains("not empty"), "{err}");
    pool2.close().await;

    // A damaged backup is refused and leaves no data folder behind.
    let img = m
        .files
        .keys()
        .find(|k| k.starts_with("images/"))
        .unwrap()
        .clone();
    std::fs::write(out.join(&img), b"garbage").unwrap();
    let target = DataDir::new(t.dir.path().join("from-damaged"));
    let err = Store::restore(&out, &target).await.unwrap_err().to_string();
    assert!(err.contains("does not match the manifest"), "{err}");
    assert!(!target.root().exists());
}

#[tokio::test]
async fn check_reports_damaged_and_missing_images() {
    let t = fresh_data().await;
    synth::generate(
        &t.data,
        &synth::SynthSpec {
            steps: 8,
            frontiers_per_step: 3,
            ..Default::default()
        },
    )
    .await
    .unwrap();
    let (sha,): (String,) = t
        .store
        .raw_row("SELECT sha256 FROM images LIMIT 1", ())
        .await
        .unwrap();
    std::fs::write(t.data.image_path(&sha), b"not the image").unwrap();
    std::fs::remove_file(t.data.thumb_path(&sha)).unwrap();
    let problems = t.store.check().await.unwrap();
    let kinds: Vec<&str> = problems.iter().map(|p| p.kind.as_str()).collect();
    assert_eq!(kinds, vec!["image_hash", "thumb_missing"]);
    t.store.close().await;
    let out = Command::new(bin())
        .arg("--data")
        .arg(t.data.root())
        .args(["check", "--json"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["ok"], false);
    assert_eq!(v["problems"].as_array().unwrap().len(), 2);
}
