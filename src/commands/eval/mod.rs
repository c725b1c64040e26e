//! What `replay`, `sweep-alpha` and `ablate-noise` share: loading the store's labelled steps
//! into the evaluation's layout, the recorded inputs, the progress bar, writing the output
//! folder and printing its table.

use super::Ctx;
use super::prune::read_ecdf_file;
use crate::calib::eval::{Prepared, StepTrace};
use crate::calib::holm::OnEmpty;
use crate::calib::labelled::StepRecord;
use crate::calib::policy::Policy;
use crate::eval_report::{FixedEcdf, Inputs, Output};
use crate::store::Store;
use anyhow::Context;
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use std::collections::BTreeSet;
use std::io::IsTerminal;
use std::path::{Path, PathBuf};

pub mod ablate;
pub mod compare;
pub mod replay;
pub mod sweep;

/// Options shared by the offline evaluations.
#[derive(Debug, Args, Clone)]
pub struct EvalArgs {
    /// Which frontiers count as bad: both, either or adjudicated.
    #[arg(long, default_value_t = Policy::Both)]
    pub policy: Policy,
    /// Number of episode folds.
    #[arg(long, default_value_t = 5)]
    pub folds: u32,
    /// Seed of the fold split (and of the noise).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// What to keep when nothing is rejected.
    #[arg(long, default_value = "keep-all")]
    pub on_empty: OnEmpty,
    /// Judge only the steps of these imported runs (comma-separated names; folds are drawn
    /// within them). Default: every run.
    #[arg(long, value_name = "NAME,...", value_delimiter = ',')]
    pub runs: Vec<String>,
    /// Output folder.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Print the summary as JSON.
    #[arg(long)]
    pub json: bool,
}

/// Loads the store's steps with their traces and lays them out for evaluation under the shared
/// options.
pub async fn load(ctx: &Ctx, eval: &EvalArgs) -> anyhow::Result<(Vec<StepRecord>, Prepared)> {
    if ctx.data.is_fresh() {
        anyhow::bail!(
            "{}: no database here; import a run and label it first (or pass --data)",
            ctx.data.root().display()
        );
    }
    let store = Store::open(&ctx.data).await?;
    let (steps, traces) = store
        .load_dataset_with_traces()
        .await
        .context("cannot load the labelled steps")?;
    store.close().await;
    let (steps, traces) = select_runs(steps, traces, &eval.runs)?;
    let prepared =
        Prepared::with_traces(&steps, &traces, eval.policy, eval.folds as usize, eval.seed)?;
    if prepared.counts().steps_judged == 0 {
        let of_runs = match run_list(eval) {
            Some(r) => format!(" of run(s) {}", r.join(", ")),
            None => String::new(),
        };
        anyhow::bail!(
            "no step{of_runs} has a frontier labelled under policy {} ({} steps, {} flagged)",
            eval.policy.as_str(),
            prepared.counts().steps_total,
            prepared.counts().steps_flagged
        );
    }
    Ok((steps, prepared))
}

/// `--runs` as recorded: sorted, each name once; `None` when not given (every run).
fn run_list(eval: &EvalArgs) -> Option<Vec<String>> {
    let set: BTreeSet<&String> = eval.runs.iter().collect();
    (!set.is_empty()).then(|| set.into_iter().cloned().collect())
}

/// Keeps the steps (and their traces, same index) of the runs named by `--runs`; every step
/// when none is named. A name that is empty or that no step of the store carries is an error
/// naming it and the runs there are.
fn select_runs(
    steps: Vec<StepRecord>,
    traces: Vec<StepTrace>,
    runs: &[String],
) -> anyhow::Result<(Vec<StepRecord>, Vec<StepTrace>)> {
    if runs.is_empty() {
        return Ok((steps, traces));
    }
    let known: BTreeSet<&str> = steps.iter().map(|s| s.run.as_str()).collect();
    for r in runs {
        if r.is_empty() {
            anyhow::bail!("--runs: a run name is empty (give names separated by commas)");
        }
        if !known.contains(r.as_str()) {
            let there: Vec<&str> = known.iter().copied().collect();
            anyhow::bail!(
                "--runs: no imported run is named {r:?} (the store's runs: {})",
                if there.is_empty() {
                    "none".to_string()
                } else {
                    there.join(", ")
                }
            );
        }
    }
    Ok(steps
        .into_iter()
        .zip(traces)
        .filter(|(s, _)| runs.contains(&s.run))
        .unzip())
}

/// Reads `--ecdf FILE` (before any other work, so a bad file fails fast): the ECDF and what
/// the outputs record of it.
pub fn fixed_ecdf(
    path: Option<&Path>,
) -> anyhow::Result<Option<(crate::calib::ecdf::Ecdf, FixedEcdf)>> {
    let Some(path) = path else {
        return Ok(None);
    };
    let f = read_ecdf_file(path).context("--ecdf")?;
    let info = FixedEcdf {
        file: path.display().to_string(),
        sha256: f.sha256,
        n: f.ecdf.n(),
        source: f.artifact.source,
    };
    Ok(Some((f.ecdf, info)))
}

/// Prints the report's warning on stderr when the fixed ECDF names a judged run among its
/// sources.
pub fn warn_overlap(inputs: &Inputs, steps: &[StepRecord]) {
    let overlap = crate::eval_report::ecdf_overlap(inputs, steps);
    if !overlap.is_empty() {
        eprintln!(
            "note: the fixed ECDF's source names the judged run(s) {}: if they are these runs, the figures are not held out",
            overlap.join(", ")
        );
    }
}

/// The recorded inputs shared by the three commands.
pub fn inputs(
    command: &'static str,
    eval: &EvalArgs,
    steps: &[StepRecord],
    alphas: Vec<f64>,
) -> Inputs {
    let mut inputs = Inputs::new(
        command,
        eval.policy,
        steps,
        eval.seed,
        eval.folds as usize,
        eval.on_empty,
        alphas,
    );
    inputs.runs = run_list(eval);
    inputs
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
