//! `ptp-calib sweep-alpha`: the replay at several αs, with the tuning plot; fold ECDFs or one
//! fixed ECDF (`--ecdf`), on every run or on the runs named by `--runs`.

use super::EvalArgs;
use super::{default_out, finish, fixed_ecdf, inputs, load, progress, warn_overlap};
use crate::calib::eval::{EcdfMode, FoldPools};
use crate::calib::holm::Alpha;
use crate::commands::Ctx;
use crate::eval_report;
use clap::Args;

/// `sweep-alpha`.
#[derive(Debug, Args)]
pub struct SweepArgs {
    /// Comma-separated alphas.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "0.05,0.1,0.2,0.3,0.4,0.5,0.6,0.7,0.8,0.9"
    )]
    pub alphas: Vec<Alpha>,
    /// Judge every step with this ECDF artifact (e.g. built on another dataset): no folds.
    #[arg(long, value_name = "FILE", conflicts_with_all = ["folds", "seed"])]
    pub ecdf: Option<std::path::PathBuf>,
    /// Shared options.
    #[command(flatten)]
    pub eval: EvalArgs,
}

/// Runs `sweep-alpha`.
pub async fn run(args: &SweepArgs, ctx: &Ctx) -> anyhow::Result<()> {
    if args.alphas.is_empty() {
        anyhow::bail!("--alphas: give at least one alpha");
    }
    let fixed = fixed_ecdf(args.ecdf.as_deref())?;
    let (steps, prepared) = load(ctx, &args.eval).await?;
    let pools = match &fixed {
        Some((ecdf, _)) => FoldPools::fixed(ecdf.clone()),
        None => prepared.fold_pools(None, EcdfMode::Pooled),
    };
    let bar = progress(args.alphas.len() as u64, "sweep-alpha");
    let replays = prepared.sweep_with(&pools, &args.alphas, args.eval.on_empty, &|| bar.inc(1))?;
    bar.finish_and_clear();
    let mut inputs = inputs(
        "sweep-alpha",
        &args.eval,
        &steps,
        args.alphas.iter().map(|a| a.get()).collect(),
    );
    inputs.ecdf = fixed.map(|(_, info)| info);
    warn_overlap(&inputs, &steps);
    let output = eval_report::replay_output(&prepared, &steps, &inputs, &replays)?;
    let out = args
        .eval
        .out
        .clone()
        .unwrap_or_else(|| default_out("sweep-alpha".into()));
    finish(&output, &out, args.eval.json)
}
