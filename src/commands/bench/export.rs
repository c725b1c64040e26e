//! `ptp-calib bench export [--steps N]`: `agreement` and `export` on a synthetic store of N steps
//! × 6 frontiers with two annotators, timed end to end (store read included, process start
//! excluded). The figures of the docs come from this command in a release build.

use super::{cpu_seconds, cpu_since, fmt_cpu};
use crate::calib::agreement::{AgreementOptions, agreement};
use crate::calib::policy::Policy;
use crate::store::{DataDir, Store, synth};
use std::time::Instant;

/// Frontiers per synthetic step.
const FRONTIERS: u32 = 6;

/// Runs the bench in a temporary data folder (removed afterwards) and prints the timings as
/// one JSON object on stdout.
pub async fn run(steps: u32) -> anyhow::Result<()> {
    let root = super::scratch("export")?;
    bench(root.path(), steps).await
}

async fn bench(root: &std::path::Path, steps: u32) -> anyhow::Result<()> {
    let data = DataDir::new(root.join("data"));
    let store = Store::open(&data).await?;
    let t = Instant::now();
    synth::generate(
        &data,
        &synth::SynthSpec {
            steps,
            frontiers_per_step: FRONTIERS,
            annotators: vec!["ana".into(), "ben".into()],
            disagreement: 0.08,
            seed: 1,
        },
    )
    .await?;
    let generate_s = t.elapsed().as_secs_f64();

    // agreement, as the command runs it: load the store, compute with 1000 resamples.
    let t = Instant::now();
    let c = cpu_seconds();
    let loaded = store.load_dataset().await?;
    let load_s = t.elapsed().as_secs_f64();
    let report = agreement(&loaded, &AgreementOptions::default());
    let agreement_s = t.elapsed().as_secs_f64();
    let agreement_cpu = cpu_since(c);
    drop(loaded);

    // export, as the command runs it: load, build every file, write the folder atomically.
    let t = Instant::now();
    let c = cpu_seconds();
    let manifest = crate::export::export(&store, Policy::Both, &root.join("out"), false).await?;
    let export_s = t.elapsed().as_secs_f64();
    let export_cpu = cpu_since(c);
    let t = Instant::now();
    let c = cpu_seconds();
    let by_cat = crate::export::export(&store, Policy::Both, &root.join("out-cat"), true).await?;
    let export_cat_s = t.elapsed().as_secs_f64();
    let export_cat_cpu = cpu_since(c);
    store.close().await;

    let frontiers = steps as u64 * FRONTIERS as u64;
    eprintln!(
        "synthetic store: {steps} steps, {frontiers} frontiers, 2 annotators ({generate_s:.1} s to generate)"
    );
    eprintln!(
        "agreement (load {load_s:.3} s + 1000 bootstrap resamples): {agreement_s:.3} s wall, {} CPU  [kappa {:.3}, items {}]",
        fmt_cpu(agreement_cpu),
        report.cohen_kappa.unwrap_or(f64::NAN),
        report.items
    );
    eprintln!(
        "export --policy both: {export_s:.3} s wall, {} CPU  [N = {}]",
        fmt_cpu(export_cpu),
        manifest.n
    );
    eprintln!(
        "export --policy both --by-category: {export_cat_s:.3} s wall, {} CPU  [{} category files]",
        fmt_cpu(export_cat_cpu),
        by_cat.categories.len()
    );
    println!(
        "{}",
        serde_json::json!({
            "steps": steps,
            "frontiers": frontiers,
            "annotators": 2,
            "load_s": load_s,
            "agreement_s": agreement_s,
            "export_s": export_s,
            "export_by_category_s": export_cat_s,
            "agreement_cpu_s": agreement_cpu,
            "export_cpu_s": export_cpu,
            "export_by_category_cpu_s": export_cat_cpu,
            "pool_n": manifest.n,
            "items": report.items,
        })
    );
    Ok(())
}
