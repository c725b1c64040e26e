//! One module per subcommand; `run` dispatches the parsed command line.

use crate::cli::{BenchCmd, Cli, Command, EcdfCmd};
use crate::store::DataDir;
use std::fmt;

pub mod bench_import;
pub mod demo;
pub mod ecdf;
pub mod import;
pub mod prune;
pub mod status;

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
        Command::Ecdf(EcdfCmd::Build { scores, out }) => ecdf::build(&scores, &out),
        other => {
            let rt = tokio::runtime::Builder::new_multi_thread()
                .enable_all()
                .build()?;
            rt.block_on(run_async(other, ctx))
        }
    }
}

async fn run_async(command: Command, ctx: Ctx) -> anyhow::Result<()> {
    match command {
        Command::Import(args) => import::run(&args, &ctx).await,
        Command::Status(args) => status::run(&args, &ctx).await,
        Command::Demo(args) => demo::run(&args),
        Command::Bench(BenchCmd::Import { episodes }) => bench_import::run(episodes).await,
        other => anyhow::bail!("{other:?}: this subcommand is not implemented in this build yet"),
    }
}
