//! `ptp-calib replay`: judge every labelled step at one α with fold ECDFs (SPEC section 9).

use super::Ctx;
use crate::calib::eval::{EcdfMode, Prepared, Settings, labels_sha256};
use crate::calib::labelled::StepRecord;
use crate::cli::{EvalArgs, ReplayArgs};
use crate::eval_report::{self, Inputs, Output};
use crate::store::Store;
use anyhow::Context;
use indicatif::{ProgressBar, ProgressStyle};
use std::io::IsTerminal;
use std::path::{Path, PathBuf};

/// Loads the store's steps and lays them out for evaluation under the shared options.
pub async fn load(ctx: &Ctx, eval: &EvalArgs) -> anyhow::Result<(Vec<StepRecord>, Prepared)> {
    if ctx.data.is_fresh() {
        anyhow::bail!(
            "{}: no database here; import a run and label it first (or pass --data)",
            ctx.data.root().display()
        );
    }
    let store = Store::open(&ctx.data).await?;
    let steps = store
        .load_dataset()
        .await
        .context("cannot load the labelled steps")?;
    store.close().await;
    let prepared = Prepared::new(&steps, eval.policy, eval.folds as usize, eval.seed)
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    if prepared.counts().steps_judged == 0 {
        anyhow::bail!(
            "no step has a frontier labelled under policy {} ({} steps, {} flagged)",
            eval.policy.as_str(),
            prepared.counts().steps_total,
            prepared.counts().steps_flagged
        );
    }
    Ok((steps, prepared))
}

/// The recorded inputs shared by the three commands.
pub fn inputs(
    command: &'static str,
    eval: &EvalArgs,
    steps: &[StepRecord],
    alphas: Vec<f64>,
) -> Inputs {
    let policy = eval.policy;
    Inputs {
        command,
        policy,
        labels_sha256: labels_sha256(steps, policy),
        seed: eval.seed,
        folds: eval.folds as usize,
        on_empty: eval.on_empty,
        alphas,
        by_category: false,
        levels: Vec::new(),
        reps: 0,
    }
}

/// A progress bar on stderr when it is a terminal, hidden otherwise.
pub fn progress(len: u64, what: &str) -> ProgressBar {
    if !std::io::stderr().is_terminal() {
        return ProgressBar::hidden();
    }
    let bar = ProgressBar::new(len);
    bar.set_style(
        ProgressStyle::with_template("{msg} [{bar:40}] {pos}/{len} {elapsed_precise}")
            .expect("valid template")
            .progress_chars("=> "),
    );
    bar.set_message(what.to_string());
    bar
}

/// Writes the output folder and prints the table (or `summary.json` with `--json`).
pub fn finish(output: &Output, out: &Path, json: bool) -> anyhow::Result<()> {
    let dir = output.write(out)?;
    if json {
        println!("{}", serde_json::to_string_pretty(&output.summary)?);
    } else {
        print!("{}", output.table);
    }
    eprintln!("wrote {}", dir.display());
    Ok(())
}

/// The default output folder under `exports/`.
pub fn default_out(name: String) -> PathBuf {
    Path::new("exports").join(name)
}

/// Runs `replay`.
pub async fn run(args: &ReplayArgs, ctx: &Ctx) -> anyhow::Result<()> {
    let (steps, prepared) = load(ctx, &args.eval).await?;
    let settings = Settings {
        alpha: args.alpha,
        on_empty: args.eval.on_empty,
    };
    let modes: &[EcdfMode] = if args.by_category {
        &[EcdfMode::Pooled, EcdfMode::ByCategory]
    } else {
        &[EcdfMode::Pooled]
    };
    let bar = progress(modes.len() as u64, "replay");
    let mut replays = Vec::new();
    for mode in modes {
        replays.push(
            prepared
                .replay(settings, *mode)
                .map_err(|e| anyhow::anyhow!("{e}"))?,
        );
        bar.inc(1);
    }
    bar.finish_and_clear();
    let mut inputs = inputs("replay", &args.eval, &steps, vec![args.alpha.get()]);
    inputs.by_category = args.by_category;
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
