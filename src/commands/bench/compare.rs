//! `ptp-calib bench compare`: `compare-runs` over two generated run folders (by default 1,000
//! episodes × 50 steps × 6 frontiers each, every step with a 120 × 120 occupancy PNG, keys,
//! cells, an agent walk and a logged choice), run as a child process of this binary: its wall
//! time and its true peak resident set (the kernel's high-water mark from `getrusage`, not a
//! sample). Then the demo's closed loop: `demo` with each planner (`vlm`, `closest`, `ptp` with
//! an ECDF of the vlm run's truly bad frontiers), each a child, timed. Targets: compare-runs ≤ 2 s
//! and ≤ 200 MiB; each demo ≤ 10 s. A miss exits non-zero unless `--ignore-targets`.

use super::prune::children_peak_rss_kib;
use crate::calib::ecdf::{Ecdf, EcdfArtifact};
use crate::calib::grid::{CellKind, Grid};
use crate::ingest::walk::RunReader;
use crate::run_format::Key;
use crate::run_format::wire::{EpisodeFile, FrontierFile, OccupancyFile, RunFile, StepFile};
use anyhow::Context;
use clap::Args;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use std::path::Path;
use std::process::Command;
use std::time::Instant;

const COMPARE_TARGET_S: f64 = 2.0;
const COMPARE_TARGET_MIB: f64 = 200.0;
const DEMO_TARGET_S: f64 = 10.0;
/// Side of the generated occupancy grids, cells (3D-Mem's 0.1 m voxels over a 12 m floor).
const SIDE: usize = 120;
const FRONTIERS: usize = 6;
/// Distinct walks (each episode takes one): their grids are encoded once and hard-linked.
const TEMPLATES: usize = 16;
/// Distinct snapshot files per episode.
const SNAPSHOTS: usize = 8;

/// `bench compare`.
#[derive(Debug, Args)]
pub struct BenchCompareArgs {
    /// Episodes of each generated run.
    #[arg(long, default_value_t = 1000, value_parser = clap::value_parser!(u32).range(1..=100_000))]
    pub episodes: u32,
    /// Steps of each episode.
    #[arg(long, default_value_t = 50, value_parser = clap::value_parser!(u32).range(1..=1_000))]
    pub steps: u32,
    /// Episodes of each demo run.
    #[arg(long, default_value_t = 12, value_parser = clap::value_parser!(u32).range(1..=1_000))]
    pub demo_episodes: u32,
    /// Report the targets without failing when one is missed (smoke runs, debug builds).
    #[arg(long)]
    pub ignore_targets: bool,
    /// Write the two generated runs into this folder (must not exist) and keep them, for
    /// profiling `compare-runs` on them; nothing is timed.
    #[arg(long)]
    pub keep: Option<std::path::PathBuf>,
}

/// One generated walk: per step the agent's cell and the grid's PNG.
struct Template {
    agents: Vec<[usize; 2]>,
    maps: Vec<Vec<u8>>,
}

/// A walk of `steps` moves of 1–4 cells; `turny` turns often (a VLM-led agent), otherwise it
/// mostly keeps its heading. The map is what was seen within 12 cells of the walk so far.
fn template(rng: &mut ChaCha8Rng, steps: usize, turny: bool) -> Template {
    let mut known = vec![false; SIDE * SIDE];
    let (mut r, mut c) = (SIDE as i64 / 2, SIDE as i64 / 2);
    let mut heading = rng.random_range(0..8usize);
    let dirs: [(i64, i64); 8] = [
        (0, 1),
        (1, 1),
        (1, 0),
        (1, -1),
        (0, -1),
        (-1, -1),
        (-1, 0),
        (-1, 1),
    ];
    let (mut agents, mut maps) = (Vec::new(), Vec::new());
    for _ in 0..steps {
        let rad = 12i64;
        for dr in -rad..=rad {
            for dc in -rad..=rad {
                let (y, x) = (r + dr, c + dc);
                if dr * dr + dc * dc <= rad * rad
                    && (0..SIDE as i64).contains(&y)
                    && (0..SIDE as i64).contains(&x)
                {
                    known[y as usize * SIDE + x as usize] = true;
                }
            }
        }
        let cells: Vec<CellKind> = (0..SIDE * SIDE)
            .map(|i| {
                let (y, x) = (i / SIDE, i % SIDE);
                match (known[i], y % 17 == 0 || x % 23 == 0) {
                    (false, _) => CellKind::Unknown,
                    (true, true) => CellKind::Occupied,
                    (true, false) => CellKind::Free,
                }
            })
            .collect();
        let grid = Grid::new(SIDE, SIDE, cells, 0.1).expect("valid grid");
        agents.push([r as usize, c as usize]);
        maps.push(crate::images::grid_to_png(&grid));
        let turn = if turny { 0.6 } else { 0.15 };
        if rng.random_bool(turn) {
            heading = (heading + rng.random_range(1..8usize)) % 8;
        }
        let len = rng.random_range(1..=4i64);
        let (dr, dc) = dirs[heading];
        let (nr, nc) = (r + dr * len, c + dc * len);
        if (2..SIDE as i64 - 2).contains(&nr) && (2..SIDE as i64 - 2).contains(&nc) {
            (r, c) = (nr, nc);
        } else {
            heading = (heading + 4) % 8;
        }
    }
    Template { agents, maps }
}

fn snapshot_png(k: usize) -> Vec<u8> {
    let img = image::RgbImage::from_fn(64, 48, |x, y| {
        image::Rgb([(x * 4) as u8, (y * 5) as u8, (k * 30) as u8])
    });
    crate::images::png_rgb(&img)
}

fn link_or_copy(from: &Path, to: &Path) -> anyhow::Result<()> {
    if std::fs::hard_link(from, to).is_err() {
        std::fs::copy(from, to)
            .with_context(|| format!("cannot copy {} to {}", from.display(), to.display()))?;
    }
    Ok(())
}

/// Writes a run folder of `episodes` episodes; `turny` picks the kind of walk.
fn generate(dir: &Path, episodes: u32, steps: usize, turny: bool, seed: u64) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir.join("episodes"))?;
    let run = RunFile {
        format: crate::run_format::FORMAT_TAG.into(),
        version: crate::run_format::FORMAT_VERSION,
        source: Some("ptp-calib bench compare".into()),
        dataset: None,
        notes: None,
    };
    std::fs::write(dir.join("run.json"), serde_json::to_vec(&run)?)?;
    let pool = dir.join("templates");
    let templates: Vec<Template> = (0..TEMPLATES)
        .into_par_iter()
        .map(|t| {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            rng.set_stream(t as u64);
            template(&mut rng, steps, turny)
        })
        .collect();
    for (t, tpl) in templates.iter().enumerate() {
        let d = pool.join(t.to_string());
        std::fs::create_dir_all(&d)?;
        for (s, png) in tpl.maps.iter().enumerate() {
            std::fs::write(d.join(format!("{s}.png")), png)?;
        }
    }
    for k in 0..SNAPSHOTS {
        std::fs::write(pool.join(format!("snap{k}.png")), snapshot_png(k))?;
    }
    (0..episodes)
        .into_par_iter()
        .try_for_each(|e| -> anyhow::Result<()> {
            let id = format!("ep{e:06}");
            let ed = dir.join("episodes").join(&id);
            std::fs::create_dir_all(ed.join("maps"))?;
            std::fs::create_dir_all(ed.join("frontier"))?;
            let t = e as usize % TEMPLATES;
            for s in 0..steps {
                link_or_copy(
                    &pool.join(t.to_string()).join(format!("{s}.png")),
                    &ed.join(format!("maps/{s}.png")),
                )?;
            }
            for k in 0..SNAPSHOTS {
                link_or_copy(
                    &pool.join(format!("snap{k}.png")),
                    &ed.join(format!("frontier/{k}.png")),
                )?;
            }
            let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5eed);
            rng.set_stream(e as u64);
            let mut next_key = 0i64;
            let mut keys: Vec<i64> = (0..FRONTIERS as i64).collect();
            next_key += FRONTIERS as i64;
            let tpl = &templates[t];
            let steps: Vec<StepFile> = (0..steps)
                .map(|s| {
                    // A frontier or two is explored away each step, new ones appear.
                    for _ in 0..rng.random_range(0..=2) {
                        let i = rng.random_range(0..FRONTIERS);
                        keys[i] = next_key;
                        next_key += 1;
                    }
                    let frontiers: Vec<FrontierFile> = keys
                        .iter()
                        .enumerate()
                        .map(|(i, k)| FrontierFile {
                            id: ((b'A' + i as u8) as char).to_string(),
                            image: format!("frontier/{}.png", *k as usize % SNAPSHOTS),
                            cell: Some([rng.random_range(0..SIDE), rng.random_range(0..SIDE)]),
                            logit: Some((rng.random_range(-4.0..12.0f64) * 1e4).round() / 1e4),
                            confidence: None,
                            distance_m: None,
                            score: None,
                            key: Some(Key::Int(*k)),
                        })
                        .collect();
                    let chosen = if s + 1 == tpl.agents.len() && rng.random_bool(0.7) {
                        None
                    } else {
                        Some(frontiers[rng.random_range(0..FRONTIERS)].id.clone())
                    };
                    StepFile {
                        step: s as u32,
                        agent: Some(tpl.agents[s]),
                        trajectory: None,
                        occupancy: Some(OccupancyFile {
                            image: Some(format!("maps/{s}.png")),
                            rows: None,
                            resolution_m: 0.1,
                        }),
                        map_image: None,
                        frontiers,
                        chosen: Some(chosen),
                    }
                })
                .collect();
            let ep = EpisodeFile {
                episode_id: id.clone(),
                scene_id: Some(format!("scene-{t}")),
                question: "Where is the kettle?".into(),
                answer: None,
                category: Some(
                    ["object localization", "attribute recognition"][e as usize % 2].into(),
                ),
                scene_area_m2: None,
                steps,
            };
            std::fs::write(ed.join("episode.json"), serde_json::to_vec(&ep)?)?;
            Ok(())
        })?;
    std::fs::remove_dir_all(&pool)?;
    Ok(())
}

/// User + system CPU seconds of every child this process has waited for
/// (`getrusage(RUSAGE_CHILDREN)`).
fn children_cpu_s() -> Option<f64> {
    let mut usage = std::mem::MaybeUninit::<libc::rusage>::zeroed();
    // SAFETY: getrusage writes a `struct rusage` into the pointer it is given and nothing else.
    if unsafe { libc::getrusage(libc::RUSAGE_CHILDREN, usage.as_mut_ptr()) } != 0 {
        return None;
    }
    // SAFETY: getrusage returned 0, so it filled the struct.
    let u = unsafe { usage.assume_init() };
    let secs = |t: libc::timeval| t.tv_sec as f64 + t.tv_usec as f64 / 1e6;
    Some(secs(u.ru_utime) + secs(u.ru_stime))
}

/// Writes back every dirty page of the file system holding `dir` (the generated runs, still in
/// the page cache afterwards), so the timed run does not share the machine with the kernel
/// writing the generator's ~85 MB.
fn write_back(dir: &Path) -> std::io::Result<()> {
    use std::os::fd::AsRawFd;
    let folder = std::fs::File::open(dir)?;
    // SAFETY: a plain system call on a descriptor open for the whole call.
    if unsafe { libc::syncfs(folder.as_raw_fd()) } != 0 {
        return Err(std::io::Error::last_os_error());
    }
    Ok(())
}

/// Runs this binary with `args`, timed; fails on a non-zero exit.
fn child(args: &[&std::ffi::OsStr]) -> anyhow::Result<f64> {
    let exe = std::env::current_exe().context("cannot find this binary")?;
    let t = Instant::now();
    let out = Command::new(exe)
        .args(args)
        .output()
        .context("cannot start a child ptp-calib")?;
    let secs = t.elapsed().as_secs_f64();
    anyhow::ensure!(
        out.status.success(),
        "ptp-calib {:?} exited with {}: {}",
        args,
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    Ok(secs)
}

/// The ECDF of a demo run's truly bad frontiers (s < 1): what two perfect annotators give.
fn truth_ecdf(run: &Path) -> anyhow::Result<Ecdf> {
    let scores = crate::demo::labels::truth_scores(&RunReader::open(run)?)?;
    Ecdf::from_scores(scores).map_err(|e| anyhow::anyhow!("{e}"))
}

/// Runs the bench in a scratch folder (removed afterwards) and prints its figures, the last
/// line as JSON on stdout.
pub fn run(args: &BenchCompareArgs) -> anyhow::Result<()> {
    let steps = args.steps as usize;
    if let Some(keep) = &args.keep {
        anyhow::ensure!(!keep.exists(), "{}: already exists", keep.display());
        generate(&keep.join("vlm"), args.episodes, steps, true, 1)?;
        generate(&keep.join("ptp"), args.episodes, steps, false, 2)?;
        eprintln!("wrote {}/vlm and {}/ptp", keep.display(), keep.display());
        return Ok(());
    }
    let scratch = super::scratch("compare")?;
    let dir = scratch.path();
    let t = Instant::now();
    generate(&dir.join("vlm"), args.episodes, steps, true, 1)?;
    generate(&dir.join("ptp"), args.episodes, steps, false, 2)?;
    write_back(dir).context("cannot write the generated runs back to disk")?;
    let generate_s = t.elapsed().as_secs_f64();
    eprintln!(
        "generated 2 runs × {} episodes × {steps} steps × {FRONTIERS} frontiers ({SIDE}×{SIDE} grids) and wrote them back to disk in {generate_s:.1} s (not counted)",
        args.episodes
    );
    let os = |s: &str| std::ffi::OsString::from(s);
    let compare_s = child(&[
        os("compare-runs").as_os_str(),
        dir.join("vlm").as_os_str(),
        dir.join("ptp").as_os_str(),
        os("--out").as_os_str(),
        dir.join("out").as_os_str(),
    ])?;
    let peak_mib = children_peak_rss_kib().context("getrusage failed")? as f64 / 1024.0;
    let compare_cpu = children_cpu_s();
    eprintln!(
        "compare-runs: {compare_s:.3} s wall (process start included), {} CPU, peak RSS {peak_mib:.1} MiB",
        compare_cpu.map_or("?".into(), |c| format!("{c:.2} s"))
    );

    // The demo's closed loop, one child per planner.
    let n = args.demo_episodes.to_string();
    let demo = |planner: &str, out: &Path, extra: &[&std::ffi::OsStr]| {
        let mut a: Vec<&std::ffi::OsStr> = vec![
            std::ffi::OsStr::new("demo"),
            std::ffi::OsStr::new("--episodes"),
            std::ffi::OsStr::new(&n),
            std::ffi::OsStr::new("--planner"),
            std::ffi::OsStr::new(planner),
            std::ffi::OsStr::new("--out"),
            out.as_os_str(),
        ];
        a.extend_from_slice(extra);
        child(&a)
    };
    let vlm_s = demo("vlm", &dir.join("demo-vlm"), &[])?;
    let closest_s = demo("closest", &dir.join("demo-closest"), &[])?;
    let ecdf = truth_ecdf(&dir.join("demo-vlm"))?;
    let ecdf_path = dir.join("ecdf.json");
    std::fs::write(
        &ecdf_path,
        serde_json::to_vec(&EcdfArtifact::new(
            &ecdf,
            serde_json::json!({"bench": "compare"}),
        ))?,
    )?;
    let ptp_s = demo(
        "ptp",
        &dir.join("demo-ptp"),
        &[
            std::ffi::OsStr::new("--ecdf"),
            ecdf_path.as_os_str(),
            std::ffi::OsStr::new("--alpha"),
            std::ffi::OsStr::new("0.5"),
        ],
    )?;
    eprintln!(
        "demo closed loop, {} episodes: vlm {vlm_s:.2} s, closest {closest_s:.2} s, ptp {ptp_s:.2} s (α 0.5, truth ECDF N = {})",
        args.demo_episodes,
        ecdf.n()
    );
    let ok = |good: bool| if good { "ok" } else { "MISSED" };
    let demo_max = vlm_s.max(closest_s).max(ptp_s);
    let compare_ok = compare_s <= COMPARE_TARGET_S && peak_mib <= COMPARE_TARGET_MIB;
    let demo_ok = demo_max <= DEMO_TARGET_S;
    eprintln!(
        "targets: compare-runs ≤ {COMPARE_TARGET_S} s and ≤ {COMPARE_TARGET_MIB} MiB {}, demo ≤ {DEMO_TARGET_S} s per planner {}; {} threads",
        ok(compare_ok),
        ok(demo_ok),
        rayon::current_num_threads()
    );
    println!(
        "{}",
        serde_json::json!({
            "episodes": args.episodes,
            "steps": steps,
            "frontiers": FRONTIERS,
            "grid_side": SIDE,
            "compare_s": compare_s,
            "compare_cpu_s": compare_cpu,
            "compare_peak_rss_mib": peak_mib,
            "demo_episodes": args.demo_episodes,
            "demo_vlm_s": vlm_s,
            "demo_closest_s": closest_s,
            "demo_ptp_s": ptp_s,
        })
    );
    if !(args.ignore_targets || compare_ok && demo_ok) {
        anyhow::bail!(
            "bench compare: a target was missed (compare-runs {compare_s:.3} s, {peak_mib:.1} MiB; slowest demo {demo_max:.2} s); --ignore-targets only reports"
        );
    }
    Ok(())
}
