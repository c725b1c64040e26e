//! `ptp-calib compare-runs RUN [RUN ...] --out DIR`: the closed-loop figures of run folders
//! read in place (no import, no labels, no data folder), one episode at a time. Docs:
//! `docs/src/formats/compare-runs.md`.

use super::{finish, progress};
use crate::calib::closed_loop::{
    self, Choice, EpisodeFigures, FrontierKey, MAX_BUDGET, MAX_REPS, Seen, StepObs, compare,
};
use crate::eval_report::compare::{RunInfo, compare_output};
use crate::ingest::walk::{RunReader, Visit};
use crate::run_format::{Key, Problem};
use clap::Args;
use indicatif::ProgressBar;
use rayon::prelude::*;
use std::path::PathBuf;

/// The longest run name `--names` takes, in characters.
pub const MAX_NAME_CHARS: usize = 64;

/// `compare-runs`.
#[derive(Debug, Args)]
pub struct CompareArgs {
    /// Run folders over the same questions, one per planner; the first is the baseline of the
    /// paired differences.
    #[arg(required = true)]
    pub runs: Vec<PathBuf>,
    /// Names of the runs, comma-separated, in the same order (default: each folder's name).
    #[arg(long, value_delimiter = ',')]
    pub names: Option<Vec<String>>,
    /// Coverage budget B in steps (default: the largest step count of any episode of any run).
    #[arg(long, value_parser = clap::value_parser!(u64).range(1..=MAX_BUDGET as u64))]
    pub budget: Option<u64>,
    /// Bootstrap resamples of the episodes.
    #[arg(long, default_value_t = 1000, value_parser = clap::value_parser!(u32).range(1..=MAX_REPS as i64))]
    pub reps: u32,
    /// Seed of the resampling: the same inputs and seed write the same bytes.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Output folder (must not exist): results.csv, episodes.csv, summary.json, report.md,
    /// coverage.svg.
    #[arg(long)]
    pub out: PathBuf,
    /// Print summary.json instead of the table.
    #[arg(long)]
    pub json: bool,
}

/// The run names: `--names` (checked) or the folders' names.
fn names(args: &CompareArgs, readers: &[RunReader]) -> anyhow::Result<Vec<String>> {
    let Some(given) = &args.names else {
        return Ok(readers.iter().map(|r| r.name().to_string()).collect());
    };
    if given.len() != readers.len() {
        anyhow::bail!(
            "--names gives {} names for {} run folders; give one per folder, in order",
            given.len(),
            readers.len()
        );
    }
    given
        .iter()
        .map(|n| {
            let n = n.trim();
            let chars = n.chars().count();
            if n.is_empty() {
                anyhow::bail!("--names: a run name must not be empty");
            }
            if chars > MAX_NAME_CHARS {
                anyhow::bail!(
                    "--names: {n:?} is {chars} characters long; a run name has at most {MAX_NAME_CHARS}"
                );
            }
            if n.chars().any(char::is_control) {
                anyhow::bail!("--names: {n:?} holds a control character");
            }
            Ok(n.to_string())
        })
        .collect()
}

/// What the figures need from one visited step.
fn observe(v: Visit<'_>) -> StepObs {
    let st = v.step;
    let seen = v.grid.map(|g| Seen {
        resolution_m: g.resolution_m,
        known_cells: g.known_cells,
    });
    let choice = match &st.chosen {
        None => Choice::NotLogged,
        Some(None) => Choice::Null,
        // The reader checked that a logged id is one of the step's.
        Some(Some(id)) => st
            .frontiers
            .iter()
            .position(|f| f.id == *id)
            .map_or(Choice::NotLogged, Choice::Frontier),
    };
    StepObs {
        agent: st.agent.map(|(r, c)| [r as i64, c as i64]),
        seen,
        choice,
        keys: st
            .frontiers
            .iter()
            .map(|f| {
                f.key.as_ref().map(|k| match k {
                    Key::Int(i) => FrontierKey::Int(*i),
                    Key::Text(t) => FrontierKey::Text(t.clone()),
                })
            })
            .collect(),
        images: v.images,
    }
}

/// One episode's figures, or its problems.
fn read_episode(reader: &RunReader, folder: &str) -> Result<EpisodeFigures, Vec<Problem>> {
    let ep = reader.episode(folder)?;
    // Images are hashed only where frontiers are matched by image, not by key.
    let keyed = ep
        .steps
        .iter()
        .all(|s| s.frontiers.iter().all(|f| f.key.is_some()));
    let mut steps = Vec::with_capacity(ep.steps.len());
    reader.visit(&ep, !keyed, |v| steps.push(observe(v)))?;
    Ok(closed_loop::episode_figures(
        &ep.episode_id,
        ep.category.as_deref(),
        ep.scene_area_m2,
        &steps,
    ))
}

/// Every run's episode figures, in the runs' order, or the problems of the first run that has
/// any. The episodes of all runs are read in one parallel pass (no run waits for the last
/// episodes of the one before).
fn read_runs(readers: &[RunReader], bar: &ProgressBar) -> anyhow::Result<Vec<Vec<EpisodeFigures>>> {
    let jobs: Vec<(usize, &str)> = readers
        .iter()
        .enumerate()
        .flat_map(|(i, r)| r.episodes().iter().map(move |f| (i, f.as_str())))
        .collect();
    // One episode per job: rayon would otherwise hand a thread a sequential run of hundreds of
    // episodes that the other, once idle, cannot steal from (the last 0.3 s on one core).
    let results: Vec<Result<EpisodeFigures, Vec<Problem>>> = jobs
        .par_iter()
        .with_max_len(1)
        .map(|&(i, folder)| {
            let figures = read_episode(&readers[i], folder);
            bar.inc(1);
            figures
        })
        .collect();
    let mut results = results.into_iter();
    let mut runs = Vec::with_capacity(readers.len());
    for reader in readers {
        let mut problems = Vec::new();
        let mut episodes = Vec::with_capacity(reader.episodes().len());
        for r in results.by_ref().take(reader.episodes().len()) {
            match r {
                Ok(e) => episodes.push(e),
                Err(p) => problems.extend(p),
            }
        }
        if !problems.is_empty() {
            return Err(reader.refuse(problems).into());
        }
        runs.push(episodes);
    }
    Ok(runs)
}

/// Runs `compare-runs`.
pub fn run(args: &CompareArgs) -> anyhow::Result<()> {
    if args.out.exists() {
        anyhow::bail!(
            "{}: already exists; choose a new output folder",
            args.out.display()
        );
    }
    let readers = args
        .runs
        .iter()
        .map(|r| RunReader::open(r))
        .collect::<anyhow::Result<Vec<_>>>()?;
    let names = names(args, &readers)?;
    let total: usize = readers.iter().map(|r| r.episodes().len()).sum();
    let bar = progress(total as u64, "compare-runs");
    let runs: Vec<(String, Vec<EpisodeFigures>)> = names
        .iter()
        .cloned()
        .zip(read_runs(&readers, &bar)?)
        .collect();
    bar.finish_and_clear();
    let comparison = compare(runs, args.budget.map(|b| b as usize), args.reps, args.seed)
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let infos: Vec<RunInfo> = readers
        .iter()
        .map(|r| RunInfo {
            folder: r.path().display().to_string(),
            source: r.meta().source.clone(),
            dataset: r.meta().dataset.clone(),
        })
        .collect();
    let output = compare_output(&comparison, &infos)?;
    finish(&output, &args.out, args.json)
}
