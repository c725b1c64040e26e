//! `ptp-calib prune`: JSON Lines in, JSON Lines out, streaming in constant memory.

use super::ExitCode;
use crate::calib::ecdf::Ecdf;
use crate::calib::holm::{Alpha, OnEmpty};
use crate::cli::PruneArgs;
use crate::prune_line::{ImageAccess, Scratch, answer, parse_step};
use anyhow::Context;
use std::io::{BufWriter, Read, Write};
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
/// Input is read in large blocks and each line parsed where it lies (no per-line copy); memory
/// stays bounded by the block size and the longest line.
pub fn stream<R: Read, W: Write>(
    ecdf: &Ecdf,
    alpha: Alpha,
    on_empty: OnEmpty,
    base: &Path,
    mut input: R,
    mut output: W,
) -> anyhow::Result<u64> {
    const BLOCK: usize = 1 << 20;
    let mut buf: Vec<u8> = Vec::with_capacity(BLOCK);
    let mut scratch = Scratch::default();
    let (mut n, mut answered) = (0u64, 0u64);
    let mut start = 0usize;
    let mut eof = false;
    loop {
        let line_end = memchr::memchr(b'\n', &buf[start..]).map(|p| start + p);
        let (line, next) = match line_end {
            Some(end) => (&buf[start..end], end + 1),
            None if eof => {
                if start >= buf.len() {
                    break;
                }
                (&buf[start..], buf.len())
            }
            None => {
                // Keep the partial line, read the next block after it.
                buf.drain(..start);
                start = 0;
                let have = buf.len();
                buf.resize(have + BLOCK, 0);
                let got = loop {
                    match input.read(&mut buf[have..]) {
                        Ok(k) => break k,
                        Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
                        Err(e) => {
                            return Err(anyhow::Error::new(e)
                                .context(format!("line {}: cannot read stdin", n + 1)));
                        }
                    }
                };
                buf.truncate(have + got);
                eof = got == 0;
                continue;
            }
        };
        n += 1;
        let result = std::str::from_utf8(line)
            .map_err(|e| crate::prune_line::FieldError {
                field: String::new(),
                message: format!("invalid UTF-8 at byte {}", e.valid_up_to()),
            })
            .and_then(|text| {
                if text.trim().is_empty() {
                    return Ok(None);
                }
                let step = parse_step(text)?;
                answer(
                    ecdf,
                    alpha,
                    on_empty,
                    &step,
                    ImageAccess::Files(base),
                    &mut scratch,
                    |out| serde_json::to_writer(&mut output, out),
                )
                .map(Some)
            });
        match result {
            Ok(None) => {}
            Ok(Some(written)) => {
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
        start = next;
    }
    output.flush().context("cannot write stdout")?;
    Ok(answered)
}
