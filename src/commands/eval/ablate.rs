//! `ptp-calib ablate-noise`: invert a share of the labels, rebuild the pools, judge against the
//! clean labels (docs: evaluation outputs).

use super::EvalArgs;
use super::{default_out, finish, inputs, load, progress};
use crate::calib::eval::{NoiseSpec, Settings};
use crate::calib::holm::Alpha;
use crate::commands::Ctx;
use crate::eval_report;
use clap::Args;

/// `ablate-noise`.
#[derive(Debug, Args)]
pub struct AblateArgs {
    /// Comma-separated noise levels in [0, 1].
    #[arg(long, value_delimiter = ',', default_value = "0,0.05,0.1,0.2")]
    pub levels: Vec<f64>,
    /// Repetitions per level.
    #[arg(long, default_value_t = 100)]
    pub reps: u32,
    /// Family-wise level.
    #[arg(long, default_value = "0.5")]
    pub alpha: Alpha,
    /// Shared options.
    #[command(flatten)]
    pub eval: EvalArgs,
}

/// Runs `ablate-noise`.
pub async fn run(args: &AblateArgs, ctx: &Ctx) -> anyhow::Result<()> {
    let (steps, prepared) = load(ctx, &args.eval).await?;
    let spec = NoiseSpec {
        levels: args.levels.clone(),
        reps: args.reps,
        seed: args.eval.seed,
    };
    let settings = Settings {
        alpha: args.alpha,
        on_empty: args.eval.on_empty,
    };
    let bar = progress(args.levels.len() as u64 * args.reps as u64, "ablate-noise");
    let ablation = prepared.ablate(settings, &spec, &|| bar.inc(1))?;
    bar.finish_and_clear();
    let mut inputs = inputs("ablate-noise", &args.eval, &steps, vec![args.alpha.get()]);
    inputs.levels = args.levels.clone();
    inputs.reps = args.reps;
    let output = eval_report::ablation_output(&prepared, &inputs, &ablation)?;
    let out = args
        .eval
        .out
        .clone()
        .unwrap_or_else(|| default_out(format!("ablate-noise-a{}", args.alpha.get())));
    finish(&output, &out, args.eval.json)
}
