//! `ptp-calib demo --out RUN [--planner vlm|ptp|closest]`: write the demo run folder, the
//! simulated agent walking where the chosen planner sends it.

use crate::calib::holm::Alpha;
use crate::demo::{DemoOptions, Planner};
use anyhow::Context;
use clap::{Args, ValueEnum};
use std::path::PathBuf;

/// Which planner the demo's agent follows.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum PlannerArg {
    /// The simulated VLM's favourite (today's demo).
    Vlm,
    /// Prune-Then-Plan with `--ecdf` at `--alpha`: the closest frontier the pruning keeps.
    Ptp,
    /// The closest frontier.
    Closest,
}

/// `demo --out RUN`.
#[derive(Debug, Args)]
pub struct DemoArgs {
    /// Folder to write the run into (must not exist or be empty).
    #[arg(long)]
    pub out: PathBuf,
    /// Number of episodes.
    #[arg(long, default_value_t = 12)]
    pub episodes: u32,
    /// Seed of the generator: the same seed writes the same files.
    #[arg(long, default_value_t = 7)]
    pub seed: u64,
    /// Where the agent walks at each step, chosen on the step as logged.
    #[arg(long, value_enum, default_value_t = PlannerArg::Vlm)]
    pub planner: PlannerArg,
    /// ECDF artifact of the bad pool (with `--planner ptp`).
    #[arg(long)]
    pub ecdf: Option<PathBuf>,
    /// Family-wise level in (0, 1] (with `--planner ptp`).
    #[arg(long)]
    pub alpha: Option<Alpha>,
}

/// The planner the arguments ask for, its ECDF loaded and checked.
fn planner(args: &DemoArgs) -> anyhow::Result<Planner> {
    match (args.planner, &args.ecdf, args.alpha) {
        (PlannerArg::Ptp, Some(path), Some(alpha)) => {
            let ecdf = super::prune::load_ecdf(path)?;
            let bytes =
                std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
            Ok(Planner::Ptp {
                ecdf,
                alpha,
                ecdf_sha256: crate::ingest::sha256_hex(&bytes),
            })
        }
        (PlannerArg::Ptp, _, _) => {
            anyhow::bail!("--planner ptp needs --ecdf FILE and --alpha A (the ECDF to prune with)")
        }
        (other, ecdf, alpha) if ecdf.is_some() || alpha.is_some() => anyhow::bail!(
            "--ecdf and --alpha are for --planner ptp; --planner {} does not prune",
            other.to_possible_value().expect("named").get_name()
        ),
        (PlannerArg::Vlm, _, _) => Ok(Planner::Vlm),
        (PlannerArg::Closest, _, _) => Ok(Planner::Closest),
    }
}

/// Runs `demo`.
pub fn run(args: &DemoArgs) -> anyhow::Result<()> {
    let started = std::time::Instant::now();
    let planner = planner(args)?;
    let name = planner.name();
    crate::demo::write_demo_with(
        &args.out,
        &DemoOptions {
            episodes: args.episodes,
            seed: args.seed,
            planner,
            ..DemoOptions::default()
        },
    )?;
    println!(
        "wrote a demo run of {} episodes (seed {}, planner {name}) to {} in {:.1} s; import it with: ptp-calib import {}",
        args.episodes,
        args.seed,
        args.out.display(),
        started.elapsed().as_secs_f64(),
        args.out.display()
    );
    Ok(())
}
