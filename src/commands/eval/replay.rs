//! `ptp-calib replay`: judge every labelled step at one α with fold ECDFs, or with one fixed
//! ECDF (`--ecdf`), on every run or on the runs named by `--runs`.

use super::EvalArgs;
use super::{default_out, finish, fixed_ecdf, inputs, load, progress, warn_overlap};
use crate::calib::eval::{EcdfMode, FoldPools, Settings};
use crate::calib::holm::Alpha;
use crate::commands::Ctx;
use crate::eval_report;
use clap::Args;

/// `replay`.
#[derive(Debug, Args)]
pub struct ReplayArgs {
    /// Family-wise level.
    #[arg(long)]
    pub alpha: Alpha,
    /// Also judge with per-category ECDFs and report both.
    #[arg(long)]
    pub by_category: bool,
    /// Judge every step with this ECDF artifact (e.g. built on another dataset): no folds.
    #[arg(long, value_name = "FILE", conflicts_with_all = ["by_category", "folds", "seed"])]
    pub ecdf: Option<std::path::PathBuf>,
    /// Shared options.
    #[command(flatten)]
    pub eval: EvalArgs,
}

/// Runs `replay`.
pub async fn run(args: &ReplayArgs, ctx: &Ctx) -> anyhow::Result<()> {
    let fixed = fixed_ecdf(args.ecdf.as_deref())?;
    let (steps, prepared) = load(ctx, &args.eval).await?;
    let settings = Settings {
        alpha: args.alpha,
        on_empty: args.eval.on_empty,
    };
    let modes: &[EcdfMode] = if fixed.is_some() {
        &[EcdfMode::Fixed]
    } else if args.by_category {
        &[EcdfMode::Pooled, EcdfMode::ByCategory]
    } else {
        &[EcdfMode::Pooled]
    };
    let bar = progress(modes.len() as u64, "replay");
    let mut replays = Vec::new();
    for mode in modes {
        let pools = match &fixed {
            Some((ecdf, _)) => FoldPools::fixed(ecdf.clone()),
            None => prepared.fold_pools(None, *mode),
        };
        replays.push(prepared.judge(&pools, settings)?);
        bar.inc(1);
    }
    bar.finish_and_clear();
    let mut inputs = inputs("replay", &args.eval, &steps, vec![args.alpha.get()]);
    inputs.by_category = args.by_category;
    inputs.ecdf = fixed.map(|(_, info)| info);
    warn_overlap(&inputs, &steps);
    let output = eval_report::replay_output(&prepared, &steps, &inputs, &replays)?;
    let out = args
        .eval
        .out
        .clone()
        .unwrap_or_else(|| default_out(format!("replay-a{}", args.alpha.get())));
    for r in &replays {
        if r.summaries[0].skipped > 0 {
            eprintln!(
                "note: {} steps skipped with the {} ECDF (their fold pool is empty)",
                r.summaries[0].skipped,
                r.mode.as_str()
            );
        }
    }
    finish(&output, &out, args.eval.json)
}
