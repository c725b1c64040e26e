//! `ptp-calib adjudications export FILE`: every adjudication decision as CSV.

use super::{Ctx, open_existing};
use crate::atomic;
use clap::Subcommand;
use std::path::PathBuf;

/// `adjudications ...`.
#[derive(Debug, Subcommand)]
pub enum AdjudicationsCmd {
    /// Export decisions as CSV.
    Export {
        /// The CSV file to write.
        file: PathBuf,
    },
}

/// Runs `adjudications export`.
pub async fn run(cmd: AdjudicationsCmd, ctx: &Ctx) -> anyhow::Result<()> {
    let store = open_existing(ctx).await?;
    match cmd {
        AdjudicationsCmd::Export { file } => {
            let (bytes, rows) = store.adjudications_csv().await?;
            atomic::write_file(&file, &bytes)?;
            eprintln!("wrote {} ({rows} decisions)", file.display());
        }
    }
    Ok(())
}
