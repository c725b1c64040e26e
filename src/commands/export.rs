//! `ptp-calib export --policy P --out exports/NAME [--by-category]` (docs: export).

use super::{Ctx, open_existing};
use crate::calib::policy::Policy;
use crate::export;
use clap::Args;
use std::path::PathBuf;

/// `export`.
#[derive(Debug, Args)]
pub struct ExportArgs {
    /// Which frontiers count as bad: both, either or adjudicated.
    #[arg(long, default_value_t = Policy::Both)]
    pub policy: Policy,
    /// Output folder (must not exist).
    #[arg(long)]
    pub out: PathBuf,
    /// Also write one ECDF per category.
    #[arg(long)]
    pub by_category: bool,
    /// Print the manifest as JSON.
    #[arg(long)]
    pub json: bool,
}

/// Runs the command: a summary on stderr, the manifest on stdout with `--json`.
pub async fn run(args: &ExportArgs, ctx: &Ctx) -> anyhow::Result<()> {
    if args.out.exists() {
        anyhow::bail!(
            "{}: already exists; choose a new output folder",
            args.out.display()
        );
    }
    let store = open_existing(ctx).await?;
    let manifest = export::export(&store, args.policy, &args.out, args.by_category).await?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&manifest)?);
    } else {
        let eps = manifest
            .precision
            .epsilon
            .map(|e| format!("{e:.4}"))
            .unwrap_or_default();
        eprintln!(
            "wrote {}: policy {}, N = {} (labelled {}, bad {}, argmax excluded {}, flagged steps left out {}, set aside {}), DKW ε = {eps}; {} more bad labels for ε ≤ {}",
            args.out.display(),
            manifest.policy,
            manifest.n,
            manifest.labelled_frontiers,
            manifest.bad,
            manifest.excluded_argmax,
            manifest.flagged_steps,
            manifest.set_aside_steps,
            manifest.precision.more_needed,
            manifest.precision.target,
        );
        for c in &manifest.categories {
            eprintln!("  {} ({}): N = {}", c.category, c.file, c.n);
        }
    }
    Ok(())
}
