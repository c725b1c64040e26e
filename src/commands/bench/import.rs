//! `ptp-calib bench import [--episodes 200]`: import throughput against the floor of decoding
//! and thumbnailing the same snapshots with the `image` crate alone, and `status` latency.
//!
//! Everything happens in a temporary folder: a demo run of N episodes × 8 steps × 6 frontiers
//! with 640 × 640 snapshots is generated, imported into a fresh store, and measured.

use crate::demo::{DemoOptions, write_demo_with};
use crate::images::{THUMB_MAX, THUMB_QUALITY};
use crate::ingest;
use crate::store::{DataDir, Store, synth};
use anyhow::Context;
use image::ImageEncoder;
use rayon::prelude::*;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// Decodes and thumbnails `files` on all cores with the `image` crate alone; returns the time.
fn floor(files: &[PathBuf]) -> anyhow::Result<Duration> {
    let t = Instant::now();
    files.par_iter().try_for_each(|f| -> anyhow::Result<()> {
        let bytes = std::fs::read(f)?;
        let img = image::load_from_memory(&bytes)?;
        let small = img.thumbnail(THUMB_MAX, THUMB_MAX).to_rgb8();
        let mut out = Vec::new();
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, THUMB_QUALITY).write_image(
            small.as_raw(),
            small.width(),
            small.height(),
            image::ExtendedColorType::Rgb8,
        )?;
        std::hint::black_box(out);
        Ok(())
    })?;
    Ok(t.elapsed())
}

fn snapshot_files(run: &Path) -> anyhow::Result<Vec<PathBuf>> {
    let mut files = Vec::new();
    for ep in std::fs::read_dir(run.join("episodes"))? {
        let dir = ep?.path().join("frontier");
        for f in std::fs::read_dir(&dir).with_context(|| format!("{}", dir.display()))? {
            files.push(f?.path());
        }
    }
    files.sort();
    Ok(files)
}

/// Runs the benchmark and prints its figures.
pub async fn run(episodes: u32) -> anyhow::Result<()> {
    let tmp = super::scratch("import")?;
    bench(tmp.path(), episodes).await
}

async fn bench(tmp: &Path, episodes: u32) -> anyhow::Result<()> {
    let threads = rayon::current_num_threads();
    let run = tmp.join("bench-run");
    let opts = DemoOptions {
        episodes,
        seed: 1,
        steps: 8,
        frontiers: 6,
        snapshot: (640, 640),
        ..DemoOptions::default()
    };
    eprintln!(
        "generating a demo run: {episodes} episodes x {} steps x {} frontiers, 640x640 snapshots ...",
        opts.steps, opts.frontiers
    );
    let t = Instant::now();
    let r2 = run.clone();
    tokio::task::spawn_blocking(move || write_demo_with(&r2, &opts)).await??;
    let gen_s = t.elapsed().as_secs_f64();
    let files = snapshot_files(&run)?;
    let bytes: u64 = files
        .iter()
        .map(|f| std::fs::metadata(f).map(|m| m.len()).unwrap_or(0))
        .sum();

    eprintln!(
        "floor: decode + thumbnail {} snapshots with the image crate ...",
        files.len()
    );
    let f2 = files.clone();
    let floor1 = tokio::task::spawn_blocking(move || floor(&f2)).await??;

    eprintln!("importing ...");
    let data = DataDir::new(tmp.join("data"));
    let store = Store::open(&data).await?;
    let t = Instant::now();
    let s = ingest::import_run(&store, &run, &ingest::Options::default()).await?;
    let import_t = t.elapsed();

    let f3 = files.clone();
    let floor2 = tokio::task::spawn_blocking(move || floor(&f3)).await??;
    // The floor is measured just before and just after the import and averaged: on a shared
    // machine the load drifts, and bracketing the import in time keeps the ratio fair.
    let floor_t = (floor1 + floor2) / 2;

    // Label most of the store as two annotators would, so `status` has real work to do.
    synth::label_most(&store).await?;
    let mut lat = Vec::new();
    let mut last = None;
    for _ in 0..21 {
        let t = Instant::now();
        last = Some(store.status(2).await?);
        lat.push(t.elapsed().as_secs_f64() * 1000.0);
    }
    lat.sort_by(f64::total_cmp);
    let st = last.expect("ran");
    store.close().await;

    let secs = import_t.as_secs_f64();
    let ratio = secs / floor_t.as_secs_f64();
    println!("bench import ({threads} threads)");
    println!(
        "  run            {} episodes, {} steps, {} frontiers, {} distinct snapshots ({:.1} MB), generated in {gen_s:.1} s",
        s.episodes_new,
        s.steps,
        s.frontiers,
        files.len(),
        bytes as f64 / 1e6
    );
    println!(
        "  import         {secs:.2} s: {:.0} frontiers/s, {:.0} snapshots/s, {:.0} stored images/s ({} stored: snapshots, occupancy grids, rendered maps; {} references de-duplicated)",
        s.frontiers as f64 / secs,
        files.len() as f64 / secs,
        s.images_stored as f64 / secs,
        s.images_stored,
        s.images_deduplicated
    );
    println!(
        "  floor          {:.2} s (before {:.2} s, after {:.2} s): decode + {THUMB_MAX}px JPEG thumbnail of the same snapshots, image crate alone, {threads} threads ({:.0} images/s)",
        floor_t.as_secs_f64(),
        floor1.as_secs_f64(),
        floor2.as_secs_f64(),
        files.len() as f64 / floor_t.as_secs_f64()
    );
    println!(
        "  overhead       import / floor = {ratio:.2} ({:+.0} %; target <= +25 %)",
        (ratio - 1.0) * 100.0
    );
    println!(
        "  status         median {:.1} ms, max {:.1} ms over {} runs ({} labels, {} steps done, {} partial, {} untouched; target <= 50 ms)",
        lat[lat.len() / 2],
        lat[lat.len() - 1],
        lat.len(),
        st.labels,
        st.steps_done,
        st.steps_partial,
        st.steps_untouched
    );
    Ok(())
}
