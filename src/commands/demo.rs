//! `ptp-calib demo --out RUN`: write the demo run folder.

use crate::cli::DemoArgs;

/// Runs `demo`.
pub fn run(args: &DemoArgs) -> anyhow::Result<()> {
    let started = std::time::Instant::now();
    crate::demo::write_demo(&args.out, args.episodes, args.seed)?;
    println!(
        "wrote a demo run of {} episodes (seed {}) to {} in {:.1} s; import it with: ptp-calib import {}",
        args.episodes,
        args.seed,
        args.out.display(),
        started.elapsed().as_secs_f64(),
        args.out.display()
    );
    Ok(())
}
