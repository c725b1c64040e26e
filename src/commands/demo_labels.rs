//! `ptp-calib demo-labels RUN --noise X --seed S --out FILE`: a labels CSV for a demo run from
//! its ground truth, by simulated annotators who each invert a share X of their labels.

use crate::demo::labels::{ANNOTATORS, labels_csv, truth};
use crate::ingest::walk::RunReader;
use clap::Args;
use std::path::PathBuf;

/// The most simulated annotators.
const MAX_ANNOTATORS: usize = 16;

fn noise(s: &str) -> Result<f64, String> {
    let x: f64 = s.parse().map_err(|_| format!("{s:?} is not a number"))?;
    if x.is_finite() && (0.0..=1.0).contains(&x) {
        Ok(x)
    } else {
        Err(format!("must be in [0, 1], got {s}"))
    }
}

/// `demo-labels`.
#[derive(Debug, Args)]
pub struct DemoLabelsArgs {
    /// A run folder written by `ptp-calib demo` (any planner).
    pub run: PathBuf,
    /// Share of each annotator's labels inverted, in [0, 1] (round(X · n) of their n labels):
    /// one level for all, or comma-separated, one per annotator.
    #[arg(long, value_parser = noise, value_delimiter = ',', required = true)]
    pub noise: Vec<f64>,
    /// Seed of the inversions: the same run, noise and seed write the same file.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Names of the simulated annotators, comma-separated (create their accounts before
    /// `labels import`).
    #[arg(long, value_delimiter = ',', default_values_t = ANNOTATORS.map(String::from))]
    pub annotators: Vec<String>,
    /// The labels CSV to write (episode_id,step,frontier,annotator,label).
    #[arg(long)]
    pub out: PathBuf,
}

/// Runs `demo-labels`.
pub fn run(args: &DemoLabelsArgs) -> anyhow::Result<()> {
    if args.annotators.is_empty() || args.annotators.len() > MAX_ANNOTATORS {
        anyhow::bail!("--annotators: give 1 to {MAX_ANNOTATORS} names");
    }
    for (i, a) in args.annotators.iter().enumerate() {
        if a.trim().is_empty() || a.trim() != a || a.chars().any(char::is_control) {
            anyhow::bail!("--annotators: {a:?} is not an account name");
        }
        if args.annotators[..i].contains(a) {
            anyhow::bail!("--annotators: {a:?} is given twice");
        }
    }
    let reader = RunReader::open(&args.run)?;
    let truth = truth(&reader)?;
    let csv = labels_csv(&truth, &args.annotators, &args.noise, args.seed)?;
    crate::atomic::write_file(&args.out, &csv)?;
    let bad = truth.iter().filter(|t| t.bad).count();
    let who: Vec<String> = args
        .annotators
        .iter()
        .enumerate()
        .map(|(a, name)| {
            let x = args.noise[a.min(args.noise.len() - 1)];
            format!(
                "{name} inverts {} (noise {x})",
                crate::calib::eval::n_inverted(x, truth.len())
            )
        })
        .collect();
    eprintln!(
        "wrote {}: {} frontiers ({bad} truly bad) labelled by each of {} annotators; {} (seed {}); import it with: ptp-calib labels import {} (after ptp-calib annotators add NAME --role annotator for each)",
        args.out.display(),
        truth.len(),
        args.annotators.len(),
        who.join(", "),
        args.seed,
        args.out.display()
    );
    Ok(())
}
