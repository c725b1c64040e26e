//! The command line: one binary, `ptp-calib`, with a subcommand per task. The
//! command tree is here; each subcommand's module holds its arguments beside the code that runs
//! them, and `run` dispatches the parsed command line.

use crate::store::DataDir;
use adjudications::AdjudicationsCmd;
use agreement::AgreementArgs;
use annotators::AnnotatorsCmd;
use bench::BenchCmd;
use clap::{Parser, Subcommand};
use demo::DemoArgs;
use demo_labels::DemoLabelsArgs;
use ecdf::EcdfCmd;
use eval::ablate::AblateArgs;
use eval::compare::CompareArgs;
use eval::replay::ReplayArgs;
use eval::sweep::SweepArgs;
use export::ExportArgs;
use import::ImportArgs;
use labels::LabelsCmd;
use maintenance::{BackupArgs, CheckArgs, RestoreArgs};
use prune::PruneArgs;
use serve::ServeArgs;
use status::StatusArgs;
use std::fmt;
use std::path::PathBuf;

pub mod adjudications;
pub mod agreement;
pub mod annotators;
pub mod bench;
pub mod demo;
pub mod demo_labels;
pub mod ecdf;
pub mod eval;
pub mod export;
pub mod import;
pub mod labels;
pub mod maintenance;
pub mod prune;
pub mod serve;
pub mod status;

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
    /// Import a logged run folder, all or nothing.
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
    /// Import or export labels as CSV.
    #[command(subcommand)]
    Labels(LabelsCmd),
    /// Inter-annotator agreement: percent, Cohen's kappa with CI, Krippendorff's alpha.
    Agreement(AgreementArgs),
    /// Export adjudication decisions.
    #[command(subcommand)]
    Adjudications(AdjudicationsCmd),
    /// Export the bad-frontier pool and its ECDF artifact.
    Export(ExportArgs),
    /// Build ECDF artifacts.
    #[command(subcommand)]
    Ecdf(EcdfCmd),
    /// Prune steps read as JSON Lines on stdin.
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
    /// Benchmarks of the hot paths (figures in docs/src/benchmarks.md).
    #[command(subcommand)]
    Bench(BenchCmd),
}

/// What every command gets: where the data folder is.
#[derive(Debug, Clone)]
pub struct Ctx {
    /// The `--data` folder.
    pub data: DataDir,
}

/// An error that asks for a specific process exit code (2 for malformed input to `prune`).
#[derive(Debug)]
pub struct ExitCode {
    /// The exit code.
    pub code: i32,
    /// The message printed to stderr.
    pub message: String,
}

impl fmt::Display for ExitCode {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.message)
    }
}

impl std::error::Error for ExitCode {}

/// Runs the command line. Pure commands run on the calling thread; the rest get a runtime.
pub fn run(cli: Cli) -> anyhow::Result<()> {
    let ctx = Ctx {
        data: DataDir::new(cli.data),
    };
    match cli.command {
        Command::Prune(args) => prune::run(&args),
        Command::CompareRuns(args) => eval::compare::run(&args),
        Command::DemoLabels(args) => demo_labels::run(&args),
        Command::Bench(BenchCmd::Compare(args)) => bench::compare::run(&args),
        Command::Ecdf(EcdfCmd::Build { scores, out }) => ecdf::build(&scores, &out),
        Command::Bench(BenchCmd::Prune { lines }) => bench::prune::run(lines),
        other => {
            let rt = tokio::runtime::Builder::new_multi_thread()
                .enable_all()
                .build()?;
            rt.block_on(run_async(other, ctx))
        }
    }
}

/// Opens the data folder's store, refusing a folder that has none (a typo in `--data` should
/// not silently create an empty store).
pub async fn open_existing(ctx: &Ctx) -> anyhow::Result<crate::store::Store> {
    Ok(crate::store::Store::open_existing(&ctx.data).await?)
}

async fn run_async(command: Command, ctx: Ctx) -> anyhow::Result<()> {
    match command {
        Command::Backup(args) => maintenance::backup(&args, &ctx).await,
        Command::Restore(args) => maintenance::restore(&args, &ctx).await,
        Command::Check(args) => maintenance::check(&args, &ctx).await,
        Command::Replay(args) => eval::replay::run(&args, &ctx).await,
        Command::SweepAlpha(args) => eval::sweep::run(&args, &ctx).await,
        Command::AblateNoise(args) => eval::ablate::run(&args, &ctx).await,
        Command::Bench(BenchCmd::Ablate { reps }) => bench::ablate::run(reps, &ctx).await,
        Command::Bench(BenchCmd::Replay {
            steps,
            ignore_targets,
        }) => bench::replay::run(steps, !ignore_targets).await,
        Command::Labels(cmd) => labels::run(cmd, &ctx).await,
        Command::Agreement(args) => agreement::run(&args, &ctx).await,
        Command::Adjudications(cmd) => adjudications::run(cmd, &ctx).await,
        Command::Export(args) => export::run(&args, &ctx).await,
        Command::Bench(BenchCmd::Export { steps }) => bench::export::run(steps).await,
        Command::Serve(args) => serve::run(&args, &ctx).await,
        Command::Annotators(cmd) => annotators::run(&cmd, &ctx).await,
        Command::Bench(BenchCmd::Serve {
            clients,
            seconds,
            steps,
            grid_clients,
            ignore_targets,
            with_import,
        }) => {
            let load = bench::serve::Load {
                clients,
                seconds,
                steps,
                grid_clients,
                with_import,
            };
            bench::serve::run(&load, !ignore_targets).await
        }
        Command::Import(args) => import::run(&args, &ctx).await,
        Command::Status(args) => status::run(&args, &ctx).await,
        Command::Demo(args) => demo::run(&args),
        Command::Bench(BenchCmd::Import { episodes }) => bench::import::run(episodes).await,
        Command::Bench(BenchCmd::Precision {
            steps,
            seconds,
            ignore_targets,
        }) => bench::precision::run(steps, seconds, !ignore_targets).await,
        Command::Prune(_)
        | Command::Ecdf(_)
        | Command::CompareRuns(_)
        | Command::DemoLabels(_)
        | Command::Bench(BenchCmd::Compare(_))
        | Command::Bench(BenchCmd::Prune { .. }) => {
            unreachable!("pure commands run in `run`, without a runtime")
        }
    }
}
