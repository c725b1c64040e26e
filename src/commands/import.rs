//! `ptp-calib import RUN`: validate a run folder and store it, all or nothing.

use super::Ctx;
use crate::cli::ImportArgs;
use crate::store::Store;
use std::io::IsTerminal;

/// Runs `import`.
pub async fn run(args: &ImportArgs, ctx: &Ctx) -> anyhow::Result<()> {
    let store = Store::open(&ctx.data).await?;
    let progress = std::io::stderr().is_terminal();
    let started = std::time::Instant::now();
    let s = store.import_run(&args.run, progress).await?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&s)?);
    } else {
        println!(
            "imported run {:?} in {:.1} s: {} new episodes ({} unchanged), {} steps, {} frontiers",
            s.run,
            started.elapsed().as_secs_f64(),
            s.episodes_new,
            s.episodes_unchanged,
            s.steps,
            s.frontiers
        );
        println!(
            "images: {} stored, {} references de-duplicated; distances: {} logged, {} computed, {} unreachable",
            s.images_stored,
            s.images_deduplicated,
            s.distances_logged,
            s.distances_computed,
            s.distances_unreachable
        );
    }
    store.close().await;
    Ok(())
}
