//! `ptp-calib bench ablate`: the noise ablation on a generated store of 800 steps × 7 frontiers,
//! 4 levels × R repetitions, timed apart from the store generation.

use crate::calib::eval::{NoiseSpec, Prepared, Settings};
use crate::calib::holm::{Alpha, OnEmpty};
use crate::calib::policy::Policy;
use crate::commands::Ctx;
use crate::eval_report::{self, Inputs};
use crate::store::{DataDir, Store, synth};
use std::time::Instant;

/// Runs the benchmark and prints its figures.
pub async fn run(reps: u32, _ctx: &Ctx) -> anyhow::Result<()> {
    let root = super::scratch("ablate")?;
    bench(reps, root.path()).await
}

async fn bench(reps: u32, root: &std::path::Path) -> anyhow::Result<()> {
    let data = DataDir::new(root.join("data"));
    let store = Store::open(&data).await?;
    let spec = synth::SynthSpec {
        steps: 800,
        frontiers_per_step: 7,
        ..Default::default()
    };
    let t = Instant::now();
    synth::generate(&data, &spec).await?;
    let steps = store.load_dataset().await?;
    store.close().await;
    let gen_s = t.elapsed().as_secs_f64();

    let levels = vec![0.0, 0.05, 0.1, 0.2];
    let t = Instant::now();
    let prepared = Prepared::new(&steps, Policy::Both, 5, 1)?;
    let settings = Settings {
        alpha: Alpha::new(0.5).expect("valid"),
        on_empty: OnEmpty::KeepAll,
    };
    let noise = NoiseSpec {
        levels: levels.clone(),
        reps,
        seed: 1,
    };
    let ablation = prepared.ablate(settings, &noise, &|| {})?;
    let eval_s = t.elapsed().as_secs_f64();
    let t = Instant::now();
    let mut inputs = Inputs::new(
        "ablate-noise",
        Policy::Both,
        &steps,
        1,
        5,
        OnEmpty::KeepAll,
        vec![0.5],
    );
    inputs.levels = levels.clone();
    inputs.reps = reps;
    let output = eval_report::ablation_output(&prepared, &inputs, &ablation)?;
    output.write(&root.join("out"))?;
    let write_s = t.elapsed().as_secs_f64();
    let c = prepared.counts();
    println!(
        "bench ablate: {} levels × {reps} repetitions over {} labelled frontiers in {} steps ({} folds, α = 0.5)",
        levels.len(),
        c.labelled,
        c.steps_judged,
        prepared.folds()
    );
    println!(
        "  evaluation {eval_s:.3} s on {} threads ({:.3} ms per repetition); writing the outputs {write_s:.3} s; total {:.3} s",
        rayon::current_num_threads(),
        eval_s * 1000.0 / (levels.len() as f64 * reps as f64),
        eval_s + write_s
    );
    println!("  (store generation {gen_s:.2} s, not counted)");
    Ok(())
}
