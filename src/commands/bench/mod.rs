//! `ptp-calib bench ...`: one module per benchmark, and what they share (a scratch folder that
//! cleans up after itself, CPU time beside wall time).

use clap::Subcommand;

pub mod ablate;
pub mod compare;
pub mod export;
pub mod import;
pub mod precision;
pub mod prune;
pub mod replay;
pub mod serve;

/// `bench ...`: reproducible measurements whose figures docs/src/benchmarks.md quotes.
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
        /// Also run this many clients fetching two of the largest occupancy grids (4,096²) all
        /// through the load: the grid-load mode (its targets: PUT p99, peak memory).
        #[arg(long, default_value_t = 0, value_parser = clap::value_parser!(u32).range(0..=1024))]
        grid_clients: u32,
        /// Report the targets without failing when one is missed (smoke runs, debug builds).
        #[arg(long)]
        ignore_targets: bool,
        /// Also import a demo run of this many episodes (12 without a number, the `serve --demo`
        /// run) into the same store while the clients run, starting a quarter into the load,
        /// and report the load before, during and after it.
        #[arg(long, value_name = "EPISODES", num_args = 0..=1, default_missing_value = "12")]
        with_import: Option<u32>,
    },
    /// The calibration page's live figures under load: worst targets and an annotator's
    /// requests while admins keep asking.
    Precision {
        /// Labelled steps in the synthetic store (6 frontiers each).
        #[arg(long, default_value_t = 4000)]
        steps: u32,
        /// Seconds of load.
        #[arg(long, default_value_t = 4)]
        seconds: u64,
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
    /// `replay` (all its figures) and `sweep-alpha` over 10 αs on a generated store.
    Replay {
        /// Steps in the generated store (6 frontiers each).
        #[arg(long, default_value_t = 10_000)]
        steps: u32,
        /// Report the targets without failing when one is missed (smoke runs, debug builds).
        #[arg(long)]
        ignore_targets: bool,
    },
    /// `compare-runs` over two generated runs (time, peak RSS) and the demo with each planner.
    Compare(compare::BenchCompareArgs),
    /// The noise ablation on generated labels.
    Ablate {
        /// Repetitions per level.
        #[arg(long, default_value_t = 1000)]
        reps: u32,
    },
}

/// Prints each target with `met` or `MISSED`; with `enforce`, an error naming the missed ones.
pub(crate) fn report_targets(targets: &[(&str, bool)], enforce: bool) -> anyhow::Result<()> {
    for (what, met) in targets {
        println!("  target {what}: {}", if *met { "met" } else { "MISSED" });
    }
    let missed: Vec<&str> = targets.iter().filter(|t| !t.1).map(|t| t.0).collect();
    if enforce && !missed.is_empty() {
        anyhow::bail!("targets missed: {}", missed.join("; "));
    }
    Ok(())
}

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

pub(crate) fn scratch(name: &str) -> anyhow::Result<Scratch> {
    use anyhow::Context;
    let dir = std::env::temp_dir().join(format!("ptp-bench-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).with_context(|| format!("cannot create {}", dir.display()))?;
    Ok(Scratch(dir))
}

/// CPU seconds (user + system) used by this process so far, from `/proc/self/stat` (Linux;
/// `None` elsewhere). Reported beside wall time because the bench machine may be shared.
pub(crate) fn cpu_seconds() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    // Fields after the command name (which is in parentheses and may hold spaces).
    let rest = &stat[stat.rfind(')')? + 2..];
    let fields: Vec<&str> = rest.split_whitespace().collect();
    let utime: f64 = fields.get(11)?.parse().ok()?;
    let stime: f64 = fields.get(12)?.parse().ok()?;
    Some((utime + stime) / 100.0) // USER_HZ is 100 on Linux
}

/// CPU seconds since `start` (a [`cpu_seconds`] reading).
pub(crate) fn cpu_since(start: Option<f64>) -> Option<f64> {
    Some(cpu_seconds()? - start?)
}

/// CPU seconds as text, `?` where `/proc` is missing.
pub(crate) fn fmt_cpu(s: Option<f64>) -> String {
    s.map(|x| format!("{x:.2} s")).unwrap_or_else(|| "?".into())
}
