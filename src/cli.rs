//! The command line: one binary, `ptp-calib`, with a subcommand per task (SPEC section 10).

use crate::calib::holm::{Alpha, OnEmpty};
use crate::calib::policy::Policy;
use clap::{Args, Parser, Subcommand};
use std::path::PathBuf;

// Argument structs that live beside their command (STYLE), re-exported so the command line reads
// as one list here.
pub use crate::commands::adjudications::AdjudicationsCmd;
pub use crate::commands::agreement::AgreementArgs;
pub use crate::commands::annotators::AnnotatorsCmd;
pub use crate::commands::compare::CompareArgs;
pub use crate::commands::demo::DemoArgs;
pub use crate::commands::demo_labels::DemoLabelsArgs;
pub use crate::commands::export::ExportArgs;
pub use crate::commands::labels::LabelsCmd;
pub use crate::commands::maintenance::{BackupArgs, CheckArgs, RestoreArgs};
pub use crate::commands::serve::ServeArgs;
pub use crate::commands::status::StatusArgs;

/// Human calibration for Prune-Then-Plan exploration.
#[derive(Debug, Parser)]
#[command(name = "ptp-calib", version, about, long_about = None)]
pub struct Cli {
    /// Data folder holding the SQLite database and the image store.
    #[arg(long, global = true, env = "PTP_DATA", default_value = "ptp-data")]
    pub data: PathBuf,

    /// The task to run.
    #[command(subcommand)]
    pub command: Command,
}

/// Every subcommand.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Import a logged run folder (SPEC section 2), all or nothing.
    Import(ImportArgs),
    /// Counts of runs, steps, frontiers, labels and labelling progress.
    Status(StatusArgs),
    /// Write a realistic demo run folder (OpenEQA questions, generated houses).
    Demo(DemoArgs),
    /// Labels CSV for a demo run from its ground truth, by simulated annotators.
    DemoLabels(DemoLabelsArgs),
    /// Start the annotation web app and JSON API.
    Serve(ServeArgs),
    /// Manage annotator, adjudicator and admin accounts.
    #[command(subcommand)]
    Annotators(AnnotatorsCmd),
    /// Import or export labels as CSV (SPEC section 5).
    #[command(subcommand)]
    Labels(LabelsCmd),
    /// Inter-annotator agreement: percent, Cohen's kappa with CI, Krippendorff's alpha.
    Agreement(AgreementArgs),
    /// Export adjudication decisions.
    #[command(subcommand)]
    Adjudications(AdjudicationsCmd),
    /// Export the bad-frontier pool and its ECDF artifact (SPEC section 8).
    Export(ExportArgs),
    /// Build ECDF artifacts.
    #[command(subcommand)]
    Ecdf(EcdfCmd),
    /// Prune steps read as JSON Lines on stdin (SPEC section 4).
    Prune(PruneArgs),
    /// Offline replay of the pruning core over labelled steps at one alpha.
    Replay(ReplayArgs),
    /// Replay at several alphas, with a tuning plot.
    SweepAlpha(SweepArgs),
    /// Label-noise ablation: invert a share of labels and measure what changes.
    AblateNoise(AblateArgs),
    /// Closed loop: path, curvature, coverage and stability of run folders, one per planner.
    CompareRuns(CompareArgs),
    /// Consistent copy of the database and image store, safe while the server runs.
    Backup(BackupArgs),
    /// Restore a backup into an empty data folder.
    Restore(RestoreArgs),
    /// Verify the database and every stored image against its hash.
    Check(CheckArgs),
    /// Benchmarks of the hot paths (figures quoted in the README).
    #[command(subcommand)]
    Bench(BenchCmd),
}

/// `import RUN`.
#[derive(Debug, Args)]
pub struct ImportArgs {
    /// The run folder (holding run.json and episodes/).
    pub run: PathBuf,
    /// Print the import summary as JSON.
    #[arg(long)]
    pub json: bool,
    /// Also compute the distances of already imported episodes of this run again (the current
    /// geodesic rule) and rewrite the computed ones that changed; labels are kept.
    #[arg(long)]
    pub recompute_distances: bool,
}

/// `ecdf ...`.
#[derive(Debug, Subcommand)]
pub enum EcdfCmd {
    /// Build an artifact from a list of scores (one per line, or CSV with a `score` column).
    Build {
        /// The scores file.
        #[arg(long)]
        scores: PathBuf,
        /// The artifact to write.
        #[arg(long)]
        out: PathBuf,
    },
}

/// `prune`.
#[derive(Debug, Args)]
pub struct PruneArgs {
    /// ECDF artifact of the bad pool.
    #[arg(long)]
    pub ecdf: PathBuf,
    /// Family-wise level, in (0, 1].
    #[arg(long)]
    pub alpha: Alpha,
    /// What to keep when nothing is rejected.
    #[arg(long, default_value = "keep-all")]
    pub on_empty: OnEmpty,
}

/// Options shared by the offline evaluations.
#[derive(Debug, Args, Clone)]
pub struct EvalArgs {
    /// Which frontiers count as bad: both, either or adjudicated (SPEC section 6).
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
    /// Output folder.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Print the summary as JSON.
    #[arg(long)]
    pub json: bool,
}

/// `replay`.
#[derive(Debug, Args)]
pub struct ReplayArgs {
    /// Family-wise level.
    #[arg(long)]
    pub alpha: Alpha,
    /// Also judge with per-category ECDFs and report both.
    #[arg(long)]
    pub by_category: bool,
    /// Shared options.
    #[command(flatten)]
    pub eval: EvalArgs,
}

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
    /// Shared options.
    #[command(flatten)]
    pub eval: EvalArgs,
}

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

/// `bench ...`: reproducible measurements whose figures the README quotes.
#[derive(Debug, Subcommand)]
pub enum BenchCmd {
    /// Import throughput against the decode + thumbnail floor, and `status` latency.
    Import {
        /// Episodes of the generated run.
        #[arg(long, default_value_t = 200)]
        episodes: u32,
    },
    /// `prune` end to end on generated JSON Lines.
    Prune {
        /// Number of lines.
        #[arg(long, default_value_t = 1_000_000)]
        lines: u64,
    },
    /// Concurrent simulated annotators against a live server on loopback.
    Serve {
        /// Simulated annotators.
        #[arg(long, default_value_t = 32)]
        clients: u32,
        /// Seconds to run.
        #[arg(long, default_value_t = 30)]
        seconds: u64,
        /// Steps in the synthetic store (each takes two label PUTs; the run fails rather than
        /// run out of steps).
        #[arg(long, default_value_t = 32_000)]
        steps: u32,
        /// Report the targets without failing when one is missed (smoke runs, debug builds).
        #[arg(long)]
        ignore_targets: bool,
    },
    /// Agreement and export on a generated store.
    Export {
        /// Steps in the generated store.
        #[arg(long, default_value_t = 10_000)]
        steps: u32,
    },
    /// `replay` (all of SPEC section 12) and `sweep-alpha` over 10 αs on a generated store.
    Replay {
        /// Steps in the generated store (6 frontiers each).
        #[arg(long, default_value_t = 10_000)]
        steps: u32,
        /// Report the targets without failing when one is missed (smoke runs, debug builds).
        #[arg(long)]
        ignore_targets: bool,
    },
    /// `compare-runs` over two generated runs (time, peak RSS) and the demo with each planner.
    Compare(crate::commands::bench_compare::BenchCompareArgs),
    /// The noise ablation on generated labels.
    Ablate {
        /// Repetitions per level.
        #[arg(long, default_value_t = 1000)]
        reps: u32,
    },
}
