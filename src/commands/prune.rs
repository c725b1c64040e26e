//! `ptp-calib prune`: JSON Lines in, JSON Lines out, streaming in constant memory.

use super::ExitCode;
use crate::calib::ecdf::Ecdf;
use crate::calib::holm::{Alpha, OnEmpty};
use crate::cli::PruneArgs;
use crate::prune_line::{ImageAccess, Scratch, answer, parse_step};
use anyhow::Context;
use std::io::{BufRead, BufWriter, Write};
use std::path::Path;

/// Loads and validates an ECDF artifact file.
pub fn load_ecdf(path: &Path) -> anyhow::Result<Ecdf> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    let (ecdf, _) =
        Ecdf::from_artifact_json(&text).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    Ok(ecdf)
}

/// Runs the command on stdin / stdout.
pub fn run(args: &PruneArgs) -> anyhow::Result<()> {
    let ecdf = load_ecdf(&args.ecdf).map_err(|e| ExitCode {
        code: 2,
        message: format!("{e:#}"),
    })?;
    let stdin = std::io::stdin().lock();
    let stdout = BufWriter::with_capacity(1 << 16, std::io::stdout().lock());
    stream(
        &ecdf,
        args.alpha,
        args.on_empty,
        Path::new("."),
        stdin,
        stdout,
    )?;
    Ok(())
}

/// Prunes every line of `input` into `output`; returns the number of steps answered.
///
/// Blank lines are skipped. A malformed line stops the stream with [`ExitCode`] 2, naming the
/// line number (1-based) and the field; the lines before it have been answered and flushed.
pub fn stream<R: BufRead, W: Write>(
    ecdf: &Ecdf,
    alpha: Alpha,
    on_empty: OnEmpty,
    base: &Path,
    mut input: R,
    mut output: W,
) -> anyhow::Result<u64> {
    let mut line = String::new();
    let mut scratch = Scratch::default();
    let (mut n, mut answered) = (0u64, 0u64);
    loop {
        line.clear();
        let read = input
            .read_line(&mut line)
            .with_context(|| format!("line {}: cannot read stdin", n + 1))?;
        if read == 0 {
            break;
        }
        n += 1;
        if line.trim().is_empty() {
            continue;
        }
        let result = parse_step(&line).and_then(|step| {
            answer(
                ecdf,
                alpha,
                on_empty,
                &step,
                ImageAccess::Files(base),
                &mut scratch,
                |out| serde_json::to_writer(&mut output, out),
            )
        });
        match result {
            Ok(written) => {
                written.context("cannot write stdout")?;
                output.write_all(b"\n").context("cannot write stdout")?;
                answered += 1;
            }
            Err(e) => {
                output.flush().ok();
                return Err(ExitCode {
                    code: 2,
                    message: format!("line {n}: {e}"),
                }
                .into());
            }
        }
    }
    output.flush().context("cannot write stdout")?;
    Ok(answered)
}
