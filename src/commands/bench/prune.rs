//! `ptp-calib bench prune`: the `prune` command end to end (this binary as a child process, JSON
//! Lines through real pipes), with its throughput and resident memory sampled during the run.

use crate::calib::ecdf::{Ecdf, EcdfArtifact};
use anyhow::Context;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::io::{Read, Write};
use std::process::{Command, Stdio};
use std::time::Instant;

/// Distinct generated lines, cycled to reach the requested count.
const DISTINCT: usize = 10_000;

fn lines(seed: u64) -> Vec<u8> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut out = Vec::new();
    for i in 0..DISTINCT {
        let k = rng.random_range(2..=10);
        let frontiers: Vec<serde_json::Value> = (0..k)
            .map(|j| {
                serde_json::json!({
                    "id": ((b'A' + j as u8) as char).to_string(),
                    "logit": (rng.random_range(-40.0..40.0f64) * 100.0).round() / 100.0,
                    "distance_m": (rng.random_range(0.3..25.0f64) * 100.0).round() / 100.0,
                })
            })
            .collect();
        serde_json::to_writer(
            &mut out,
            &serde_json::json!({"step": i, "frontiers": frontiers}),
        )
        .expect("json");
        out.push(b'\n');
    }
    out
}

/// The largest resident set (KiB) of any child process this process has waited for, from
/// `getrusage(RUSAGE_CHILDREN)`: the kernel's own high-water mark, not a sample. The bench waits
/// for exactly one child, so this is its true peak.
pub fn children_peak_rss_kib() -> Option<u64> {
    let mut usage = std::mem::MaybeUninit::<libc::rusage>::zeroed();
    // SAFETY: getrusage writes a `struct rusage` into the pointer it is given and nothing else.
    let rc = unsafe { libc::getrusage(libc::RUSAGE_CHILDREN, usage.as_mut_ptr()) };
    if rc != 0 {
        return None;
    }
    // SAFETY: getrusage returned 0, so it filled the struct.
    let usage = unsafe { usage.assume_init() };
    u64::try_from(usage.ru_maxrss).ok() // Linux: KiB
}

/// Runs the bench and prints one line of figures.
pub fn run(total: u64) -> anyhow::Result<()> {
    let scratch = super::scratch("prune")?;
    let dir = scratch.path();
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let ecdf = Ecdf::from_scores(
        (0..3600)
            .map(|_| rng.random_range(0.0005..0.999f64).powi(2))
            .collect(),
    )?;
    let ecdf_path = dir.join("ecdf.json");
    std::fs::write(
        &ecdf_path,
        serde_json::to_vec(&EcdfArtifact::new(&ecdf, serde_json::json!({})))?,
    )?;
    let input = lines(3);
    let exe = std::env::current_exe().context("cannot find this binary")?;
    let start = Instant::now();
    let mut child = Command::new(exe)
        .args(["prune", "--alpha", "0.5", "--ecdf"])
        .arg(&ecdf_path)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .context("cannot start `ptp-calib prune`")?;
    let mut stdin = child.stdin.take().expect("piped");
    let writer = std::thread::spawn(move || -> std::io::Result<()> {
        let per_cycle = DISTINCT as u64;
        let mut left = total;
        while left >= per_cycle {
            stdin.write_all(&input)?;
            left -= per_cycle;
        }
        let mut rest = 0;
        for _ in 0..left {
            rest += input[rest..]
                .iter()
                .position(|b| *b == b'\n')
                .expect("newline")
                + 1;
        }
        stdin.write_all(&input[..rest])?;
        Ok(())
    });
    let mut reader = child.stdout.take().expect("piped");
    let (mut answered, mut buf) = (0u64, vec![0u8; 1 << 20]);
    loop {
        let got = reader.read(&mut buf)?;
        if got == 0 {
            break;
        }
        answered += memchr::memchr_iter(b'\n', &buf[..got]).count() as u64;
    }
    let status = child.wait()?;
    let peak = children_peak_rss_kib().context("getrusage failed")?;
    writer.join().expect("writer thread")?;
    let secs = start.elapsed().as_secs_f64();
    anyhow::ensure!(status.success(), "prune exited with {status}");
    anyhow::ensure!(
        answered == total,
        "expected {total} answers, got {answered}"
    );
    println!(
        "bench prune: {answered} steps (K 2..10, distances given, N = 3600) in {secs:.2} s = {:.0} steps/s end to end; peak RSS of the prune process {:.1} MiB",
        answered as f64 / secs,
        peak as f64 / 1024.0
    );
    Ok(())
}
