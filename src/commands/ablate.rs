//! `ptp-calib ablate-noise`: invert a share of the labels, rebuild the pools, judge against the
//! clean labels (SPEC section 9).

use super::Ctx;
use super::evaluation::{default_out, finish, inputs, load, progress};
use crate::calib::eval::{NoiseSpec, Settings};
use crate::cli::AblateArgs;
use crate::eval_report;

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
    let ablation = prepared
        .ablate(settings, &spec, &|| bar.inc(1))
        .map_err(|e| anyhow::anyhow!("{e}"))?;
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
