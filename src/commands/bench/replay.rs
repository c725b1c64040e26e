//! `ptp-calib bench replay [--steps N]`: `replay` (with every figure of its results, pooled and
//! `--by-category`) and `sweep-alpha` over 10 αs on a synthetic store of N steps × 6 frontiers
//! with two annotators, keys, cells, agent positions and logged choices. Each is timed as the
//! command runs it: read the store, lay out, judge, build every file, write the folder (process
//! start excluded; the store generation is not counted). Targets (for 10,000 steps on this
//! project's 2-core machine): replay ≤ 1 s, sweep ≤ 3 s; a miss exits non-zero unless
//! `--ignore-targets`.

use super::{cpu_seconds, cpu_since, fmt_cpu};
use crate::calib::eval::{EcdfMode, Figure, Planner, PlannerMetric, Prepared, Settings};
use crate::calib::holm::{Alpha, OnEmpty};
use crate::calib::policy::Policy;
use crate::eval_report::{self, Inputs};
use crate::store::{DataDir, Store, synth};
use std::path::Path;
use std::time::Instant;

const FRONTIERS: u32 = 6;
const REPLAY_TARGET_S: f64 = 1.0;
const SWEEP_TARGET_S: f64 = 3.0;
const ALPHAS: [f64; 10] = [0.05, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9];

/// Runs the bench in a temporary data folder (removed afterwards) and prints its figures, the
/// last line as JSON on stdout.
pub async fn run(steps: u32, enforce: bool) -> anyhow::Result<()> {
    let root = super::scratch("replay")?;
    bench(root.path(), steps, enforce).await
}

fn inputs(
    command: &'static str,
    steps: &[crate::calib::labelled::StepRecord],
    alphas: Vec<f64>,
) -> Inputs {
    Inputs::new(command, Policy::Both, steps, 1, 5, OnEmpty::KeepAll, alphas)
}

async fn bench(root: &Path, steps: u32, enforce: bool) -> anyhow::Result<()> {
    let data = DataDir::new(root.join("data"));
    let store = Store::open(&data).await?;
    let t = Instant::now();
    synth::generate(
        &data,
        &synth::SynthSpec {
            steps,
            frontiers_per_step: FRONTIERS,
            ..Default::default() // ana and ben, 8 % disagreement, seed 1
        },
    )
    .await?;
    let generate_s = t.elapsed().as_secs_f64();
    let settings = Settings {
        alpha: Alpha::new(0.5).expect("valid"),
        on_empty: OnEmpty::KeepAll,
    };

    // replay --alpha 0.5, then with --by-category.
    let mut replay_s = Vec::new();
    let mut replay_cpu = Vec::new();
    let mut ptp_switch = None;
    for (name, modes) in [
        ("replay", &[EcdfMode::Pooled][..]),
        (
            "replay-by-category",
            &[EcdfMode::Pooled, EcdfMode::ByCategory][..],
        ),
    ] {
        let t = Instant::now();
        let c = cpu_seconds();
        let (records, traces) = store.load_dataset_with_traces().await?;
        let load_s = t.elapsed().as_secs_f64();
        let p = Prepared::with_traces(&records, &traces, Policy::Both, 5, 1)?;
        let replays = modes
            .iter()
            .map(|m| p.replay(settings, *m))
            .collect::<Result<Vec<_>, _>>()?;
        let mut inp = inputs("replay", &records, vec![0.5]);
        inp.by_category = modes.len() > 1;
        let out = eval_report::replay_output(&p, &records, &inp, &replays)?;
        out.write(&root.join(name))?;
        let s = t.elapsed().as_secs_f64();
        replay_cpu.push(cpu_since(c));
        ptp_switch =
            replays[0].figures[0].value(Figure::Planner(Planner::Ptp, PlannerMetric::SwitchRate));
        eprintln!(
            "{name} --alpha 0.5: {s:.3} s wall (store read {load_s:.3} s), {} CPU, over {} judged steps, {} frontiers",
            fmt_cpu(replay_cpu[replay_cpu.len() - 1]),
            p.counts().steps_judged,
            records.iter().map(|r| r.frontiers.len()).sum::<usize>()
        );
        replay_s.push(s);
    }

    // sweep-alpha over 10 αs.
    let t = Instant::now();
    let c = cpu_seconds();
    let (records, traces) = store.load_dataset_with_traces().await?;
    let p = Prepared::with_traces(&records, &traces, Policy::Both, 5, 1)?;
    let alphas: Vec<Alpha> = ALPHAS
        .iter()
        .map(|a| Alpha::new(*a).expect("valid"))
        .collect();
    let replays = p.sweep(&alphas, OnEmpty::KeepAll, &|| {})?;
    let inp = inputs("sweep-alpha", &records, ALPHAS.to_vec());
    eval_report::replay_output(&p, &records, &inp, &replays)?.write(&root.join("sweep"))?;
    let sweep_s = t.elapsed().as_secs_f64();
    let sweep_cpu = cpu_since(c);
    store.close().await;

    let threads = rayon::current_num_threads();
    eprintln!(
        "sweep-alpha over {} αs: {sweep_s:.3} s wall, {} CPU",
        ALPHAS.len(),
        fmt_cpu(sweep_cpu)
    );
    eprintln!(
        "synthetic store: {steps} steps × {FRONTIERS} frontiers, 2 annotators ({generate_s:.1} s to generate, not counted); {threads} threads"
    );
    let verdict = |s: f64, target: f64| if s <= target { "ok" } else { "MISSED" };
    eprintln!(
        "targets: replay ≤ {REPLAY_TARGET_S} s {}, sweep ≤ {SWEEP_TARGET_S} s {}",
        verdict(replay_s[0], REPLAY_TARGET_S),
        verdict(sweep_s, SWEEP_TARGET_S)
    );
    println!(
        "{}",
        serde_json::json!({
            "steps": steps,
            "frontiers": steps as u64 * FRONTIERS as u64,
            "threads": threads,
            "replay_s": replay_s[0],
            "replay_by_category_s": replay_s[1],
            "sweep_s": sweep_s,
            "replay_cpu_s": replay_cpu[0],
            "replay_by_category_cpu_s": replay_cpu[1],
            "sweep_cpu_s": sweep_cpu,
            "alphas": ALPHAS.len(),
            "ptp_switch_rate": ptp_switch,
        })
    );
    if enforce && (replay_s[0] > REPLAY_TARGET_S || sweep_s > SWEEP_TARGET_S) {
        anyhow::bail!(
            "bench replay: a target was missed (replay {:.3} s, sweep {sweep_s:.3} s); --ignore-targets only reports",
            replay_s[0]
        );
    }
    Ok(())
}
