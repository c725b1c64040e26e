//! One module per subcommand; `run` dispatches the parsed command line.

use crate::cli::{BenchCmd, Cli, Command, EcdfCmd};
use crate::store::DataDir;
use std::fmt;

pub mod ablate;
pub mod adjudications;
pub mod agreement;
pub mod annotators;
pub mod bench_ablate;
pub mod bench_compare;
pub mod bench_export;
pub mod bench_import;
pub mod bench_prune;
pub mod bench_replay;
pub mod bench_serve;
pub mod compare;
pub mod demo;
pub mod demo_labels;
pub mod ecdf;
pub mod evaluation;
pub mod export;
pub mod import;
pub mod labels;
pub mod maintenance;
pub mod prune;
pub mod replay;
pub mod serve;
pub mod status;
pub mod sweep;

/// A bench's scratch folder, `ptp-bench-NAME-PID` under the system's temp folder (emptied first),
/// removed when the guard drops (on an error too).
pub(crate) struct Scratch(std::path::PathBuf);

impl Scratch {
    pub(crate) fn path(&self) -> &std::path::Path {
        &self.0
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

pub(crate) fn bench_scratch(name: &str) -> anyhow::Result<Scratch> {
    use anyhow::Context;
    let dir = std::env::temp_dir().join(format!("ptp-bench-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).with_context(|| format!("cannot create {}", dir.display()))?;
    Ok(Scratch(dir))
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
        Command::CompareRuns(args) => compare::run(&args),
        Command::DemoLabels(args) => demo_labels::run(&args),
        Command::Bench(BenchCmd::Compare(args)) => bench_compare::run(&args),
        Command::Ecdf(EcdfCmd::Build { scores, out }) => ecdf::build(&scores, &out),
        Command::Bench(BenchCmd::Prune { lines }) => bench_prune::run(lines),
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
    crate::store::Store::open_existing(&ctx.data).await
}

async fn run_async(command: Command, ctx: Ctx) -> anyhow::Result<()> {
    match command {
        Command::Backup(args) => maintenance::backup(&args, &ctx).await,
        Command::Restore(args) => maintenance::restore(&args, &ctx).await,
        Command::Check(args) => maintenance::check(&args, &ctx).await,
        Command::Replay(args) => replay::run(&args, &ctx).await,
        Command::SweepAlpha(args) => sweep::run(&args, &ctx).await,
        Command::AblateNoise(args) => ablate::run(&args, &ctx).await,
        Command::Bench(BenchCmd::Ablate { reps }) => bench_ablate::run(reps, &ctx).await,
        Command::Bench(BenchCmd::Replay {
            steps,
            ignore_targets,
        }) => bench_replay::run(steps, !ignore_targets).await,
        Command::Labels(cmd) => labels::run(cmd, &ctx).await,
        Command::Agreement(args) => agreement::run(&args, &ctx).await,
        Command::Adjudications(cmd) => adjudications::run(cmd, &ctx).await,
        Command::Export(args) => export::run(&args, &ctx).await,
        Command::Bench(BenchCmd::Export { steps }) => bench_export::run(steps).await,
        Command::Serve(args) => serve::run(&args, &ctx).await,
        Command::Annotators(cmd) => annotators::run(&cmd, &ctx).await,
        Command::Bench(BenchCmd::Serve {
            clients,
            seconds,
            steps,
            ignore_targets,
        }) => bench_serve::run(clients, seconds, steps, !ignore_targets).await,
        Command::Import(args) => import::run(&args, &ctx).await,
        Command::Status(args) => status::run(&args, &ctx).await,
        Command::Demo(args) => demo::run(&args),
        Command::Bench(BenchCmd::Import { episodes }) => bench_import::run(episodes).await,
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
