//! `ptp-calib labels import FILE` / `labels export FILE`: labels as CSV (docs: labels CSV).

use super::{Ctx, open_existing};
use crate::atomic;
use anyhow::Context;
use clap::Subcommand;
use std::path::PathBuf;

/// `labels ...`.
#[derive(Debug, Subcommand)]
pub enum LabelsCmd {
    /// Import labels from CSV (episode_id,step,frontier,annotator,label), all or nothing.
    Import {
        /// The CSV file.
        file: PathBuf,
    },
    /// Export every current label as CSV.
    Export {
        /// The CSV file to write.
        file: PathBuf,
    },
}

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
