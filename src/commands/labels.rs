//! `ptp-calib labels import FILE` / `labels export FILE`: labels as CSV (SPEC section 5).

use super::{Ctx, open_existing};
use crate::atomic;
use crate::cli::LabelsCmd;
use anyhow::Context;

/// Runs `labels import` or `labels export`.
pub async fn run(cmd: LabelsCmd, ctx: &Ctx) -> anyhow::Result<()> {
    let store = open_existing(ctx).await?;
    match cmd {
        LabelsCmd::Import { file } => {
            let bytes =
                std::fs::read(&file).with_context(|| format!("cannot read {}", file.display()))?;
            let summary = store
                .import_labels(&bytes)
                .await
                .map_err(|e| anyhow::anyhow!("{}: {e}", file.display()))?;
            eprintln!("imported {}: {summary}", file.display());
        }
        LabelsCmd::Export { file } => {
            let (bytes, rows) = store.labels_csv().await?;
            atomic::write_file(&file, &bytes)?;
            eprintln!("wrote {} ({rows} labels)", file.display());
        }
    }
    Ok(())
}
