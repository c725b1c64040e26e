//! `backup`, `restore` and `check` (issue 7).

use crate::helpers::{bin, fresh_data};
use ptp_calib::store::{self, DataDir, backup, dataset, synth};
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
    assert!(backup::check(&t.pool, &t.data).await.unwrap().is_empty());
    let out = t.dir.path().join("backup-1");
    let m = backup::backup(&t.pool, &t.data, &out).await.unwrap();
    assert!(m.files.contains_key("ptp.sqlite"));
    assert!(m.files.keys().any(|k| k.starts_with("images/")));
    // A second backup into the same folder is refused.
    assert!(backup::backup(&t.pool, &t.data, &out).await.is_err());

    let restored = DataDir::new(t.dir.path().join("restored"));
    backup::restore(&out, &restored).await.unwrap();
    let pool2 = store::open(&restored).await.unwrap();
    assert_eq!(
        dataset::load(&t.pool).await.unwrap(),
        dataset::load(&pool2).await.unwrap()
    );
    assert!(backup::check(&pool2, &restored).await.unwrap().is_empty());
    // Restoring over a non-empty folder is refused.
    let err = backup::restore(&out, &restored)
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
    let err = backup::restore(&out, &target)
        .await
        .unwrap_err()
        .to_string();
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
    let (sha,): (String,) = sqlx::query_as("SELECT sha256 FROM images LIMIT 1")
        .fetch_one(&t.pool)
        .await
        .unwrap();
    std::fs::write(t.data.image_path(&sha), b"not the image").unwrap();
    std::fs::remove_file(t.data.thumb_path(&sha)).unwrap();
    let problems = backup::check(&t.pool, &t.data).await.unwrap();
    let kinds: Vec<&str> = problems.iter().map(|p| p.kind.as_str()).collect();
    assert_eq!(kinds, vec!["image_hash", "thumb_missing"]);
    t.pool.close().await;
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
