//! Offline evaluation end to end: `replay`, `sweep-alpha`, `ablate-noise` on a synthetic store.

use crate::helpers::{TestData, bin, fresh_data};
use ptp_calib::calib::eval::{EcdfMode, Metric, NoiseSpec, Prepared, Settings, labels_sha256};
use ptp_calib::calib::holm::{Alpha, OnEmpty};
use ptp_calib::calib::labelled::StepRecord;
use ptp_calib::calib::policy::Policy;
use ptp_calib::eval_report::{self, Inputs};
use ptp_calib::store::synth;
use std::collections::HashMap;
use std::path::Path;
use std::process::Command;

async fn store(steps: u32) -> (TestData, Vec<StepRecord>) {
    let t = fresh_data().await;
    let spec = synth::SynthSpec {
        steps,
        frontiers_per_step: 6,
        ..Default::default()
    };
    synth::generate(&t.data, &spec).await.unwrap();
    let records = t.store.load_dataset().await.unwrap();
    (t, records)
}

fn run(t: &TestData, args: &[&str], threads: &str) -> std::process::Output {
    let out = Command::new(bin())
        .arg("--data")
        .arg(t.data.root())
        .args(args)
        .current_dir(t.dir.path())
        .env("RAYON_NUM_THREADS", threads)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

fn read_csv(path: &Path) -> Vec<HashMap<String, String>> {
    let mut r = csv::Reader::from_path(path).unwrap();
    let head: Vec<String> = r.headers().unwrap().iter().map(String::from).collect();
    r.records()
        .map(|rec| {
            let rec = rec.unwrap();
            head.iter()
                .cloned()
                .zip(rec.iter().map(String::from))
                .collect()
        })
        .collect()
}

fn files(dir: &Path) -> Vec<(String, Vec<u8>)> {
    let mut v: Vec<(String, Vec<u8>)> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| {
            let e = e.unwrap();
            (
                e.file_name().to_string_lossy().into_owned(),
                std::fs::read(e.path()).unwrap(),
            )
        })
        .collect();
    v.sort();
    v
}

const SPEC_COLUMNS: &str = "level,rep,category,n_inverted,pool_n,ks,steps,kept_mean,chosen_bad_rate,bad_pruned_rate,good_kept_rate,same_as_clean_rate";

#[tokio::test]
async fn ablation_files_are_reproducible_whatever_the_threads() {
    let (t, _) = store(120).await;
    let dir = t.dir.path();
    let args = |out: &str, seed: &str| {
        vec![
            "ablate-noise".to_string(),
            "--levels".into(),
            "0,0.1,0.5".into(),
            "--reps".into(),
            "6".into(),
            "--alpha".into(),
            "0.5".into(),
            "--seed".into(),
            seed.into(),
            "--out".into(),
            dir.join(out).to_string_lossy().into_owned(),
        ]
    };
    let a = args("a", "3");
    let b = args("b", "3");
    let c = args("c", "4");
    fn strs(v: &[String]) -> Vec<&str> {
        v.iter().map(String::as_str).collect()
    }
    run(&t, &strs(&a), "1");
    run(&t, &strs(&b), "2");
    run(&t, &strs(&c), "2");
    let (fa, fb, fc) = (
        files(&dir.join("a")),
        files(&dir.join("b")),
        files(&dir.join("c")),
    );
    let names: Vec<&str> = fa.iter().map(|(n, _)| n.as_str()).collect();
    assert_eq!(
        names,
        ["ablate.svg", "report.md", "results.csv", "summary.json"]
    );
    assert_eq!(fa, fb, "same seed, 1 vs 2 threads: identical bytes");
    let get = |f: &[(String, Vec<u8>)], n: &str| f.iter().find(|x| x.0 == n).unwrap().1.clone();
    assert_ne!(get(&fa, "results.csv"), get(&fc, "results.csv"));
    assert_ne!(get(&fa, "summary.json"), get(&fc, "summary.json"));

    // The SPEC columns come first, in order.
    let text = String::from_utf8(get(&fa, "results.csv")).unwrap();
    assert!(
        text.starts_with(SPEC_COLUMNS),
        "{}",
        text.lines().next().unwrap()
    );
    let rows = read_csv(&dir.join("a/results.csv"));
    // 3 levels × 6 reps × (all + 7 categories)
    assert_eq!(rows.len(), 3 * 6 * 8);
    let summary: serde_json::Value = serde_json::from_slice(&get(&fa, "summary.json")).unwrap();
    let n = summary["data"]["labelled_frontiers"].as_u64().unwrap() as f64;
    for r in &rows {
        let level: f64 = r["level"].parse().unwrap();
        assert_eq!(r["n_inverted"], ((level * n).round() as u64).to_string());
        if level == 0.0 {
            assert_eq!(r["ks"], "0");
            assert_eq!(r["same_as_clean_rate"], "1");
        }
    }
    // Noise at 0.5 moves the pool away from the clean one.
    assert!(
        rows.iter()
            .filter(|r| r["level"] == "0.5")
            .all(|r| r["ks"].parse::<f64>().unwrap() > 0.0)
    );
    let inputs = &summary["inputs"];
    assert_eq!(inputs["policy"], "both");
    assert_eq!(inputs["seed"], 3);
    assert_eq!(inputs["folds"], 5);
    assert_eq!(inputs["reps"], 6);
    assert_eq!(inputs["levels"], serde_json::json!([0.0, 0.1, 0.5]));
    assert_eq!(inputs["labels_sha256"].as_str().unwrap().len(), 64);
    let svg = String::from_utf8(get(&fa, "ablate.svg")).unwrap();
    assert!(svg.contains("<text") && svg.contains("share of labels inverted"));
    assert!(svg.contains("<polygon"), "interval band drawn");
    let md = String::from_utf8(get(&fa, "report.md")).unwrap();
    assert!(md.contains("| noise | inverted | pool N | KS |"));
}

#[tokio::test]
async fn level_zero_reproduces_the_clean_replay_file_for_file() {
    let (t, _) = store(96).await;
    let dir = t.dir.path();
    let out_r = dir.join("replay");
    let out_a = dir.join("ablate");
    run(
        &t,
        &[
            "replay",
            "--alpha",
            "0.3",
            "--seed",
            "2",
            "--out",
            out_r.to_str().unwrap(),
        ],
        "2",
    );
    run(
        &t,
        &[
            "ablate-noise",
            "--levels",
            "0",
            "--reps",
            "2",
            "--alpha",
            "0.3",
            "--seed",
            "2",
            "--out",
            out_a.to_str().unwrap(),
        ],
        "2",
    );
    let replay = read_csv(&out_r.join("results.csv"));
    let ablate = read_csv(&out_a.join("results.csv"));
    assert_eq!(replay.len(), 8);
    assert_eq!(ablate.len(), 16);
    for a in &ablate {
        let r = replay
            .iter()
            .find(|r| r["category"] == a["category"])
            .unwrap();
        for col in [
            "pool_n",
            "steps",
            "kept_mean",
            "chosen_bad_rate",
            "bad_pruned_rate",
            "good_kept_rate",
            "same_as_closest_rate",
            "same_as_argmax_rate",
            "k_mean",
            "fallback_rate",
            "skipped_steps",
        ] {
            assert_eq!(a[col], r[col], "{col} in {}", a["category"]);
        }
        assert_eq!(a["n_inverted"], "0");
    }
    // The replay writes its per-step records and a plot with the category names.
    let steps = read_csv(&out_r.join("steps.csv"));
    assert_eq!(steps.len(), 96);
    let svg = std::fs::read_to_string(out_r.join("replay.svg")).unwrap();
    assert!(svg.contains("<text") && svg.contains("object localization"));
    // Writing into an existing folder is refused and changes nothing.
    let again = Command::new(bin())
        .arg("--data")
        .arg(t.data.root())
        .args(["replay", "--alpha", "0.3", "--out", out_r.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(!again.status.success());
    assert!(String::from_utf8_lossy(&again.stderr).contains("already exists"));
}

#[tokio::test]
async fn replay_by_category_reports_both_side_by_side() {
    let (t, _) = store(112).await;
    let out = t.dir.path().join("bycat");
    let o = run(
        &t,
        &[
            "replay",
            "--alpha",
            "0.5",
            "--by-category",
            "--json",
            "--out",
            out.to_str().unwrap(),
        ],
        "2",
    );
    let printed: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let written: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(printed, written);
    assert_eq!(written["inputs"]["by_category"], true);
    let results = written["results"].as_array().unwrap();
    assert_eq!(results.len(), 2);
    assert_eq!(results[0]["ecdf"], "pooled");
    assert_eq!(results[1]["ecdf"], "by-category");
    let rows = read_csv(&out.join("results.csv"));
    assert_eq!(
        rows.iter().filter(|r| r["ecdf"] == "by-category").count(),
        8
    );
    // A category row's pool under by-category is that category's pool; `all` sums them.
    let bc: Vec<_> = rows.iter().filter(|r| r["ecdf"] == "by-category").collect();
    let total: u64 = bc
        .iter()
        .skip(1)
        .map(|r| r["pool_n"].parse::<u64>().unwrap())
        .sum();
    assert_eq!(bc[0]["pool_n"], total.to_string());
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(md.contains("| all | pooled |") && md.contains("| all | by-category |"));
}

#[tokio::test]
async fn sweep_has_a_row_per_alpha_and_category_and_fallback_falls_with_alpha() {
    let (t, _) = store(96).await;
    let out = t.dir.path().join("sweep");
    run(
        &t,
        &[
            "sweep-alpha",
            "--alphas",
            "0.05,0.2,0.5,0.9",
            "--out",
            out.to_str().unwrap(),
        ],
        "2",
    );
    let rows = read_csv(&out.join("results.csv"));
    assert_eq!(rows.len(), 4 * 8);
    let all: Vec<f64> = rows
        .iter()
        .filter(|r| r["category"] == "all")
        .map(|r| r["fallback_rate"].parse().unwrap())
        .collect();
    assert_eq!(all.len(), 4);
    // A larger α rejects at least as much at every step, so fewer steps fall back.
    assert!(all.windows(2).all(|w| w[1] <= w[0]), "{all:?}");
    let svg = std::fs::read_to_string(out.join("sweep.svg")).unwrap();
    assert!(
        svg.contains("<text") && svg.contains("chosen bad") && svg.contains("functional reasoning")
    );
    assert!(svg.contains("<polyline"), "lines drawn");
}

#[tokio::test]
async fn library_outputs_identical_across_thread_pools_and_folds_never_leak() {
    let (_t, steps) = store(160).await;
    let p = Prepared::new(&steps, Policy::Both, 5, 7).unwrap();
    let settings = Settings {
        alpha: Alpha::new(0.5).unwrap(),
        on_empty: OnEmpty::KeepAll,
    };
    let spec = NoiseSpec {
        levels: vec![0.0, 0.05, 0.2],
        reps: 10,
        seed: 7,
    };
    let inputs = Inputs {
        command: "ablate-noise",
        policy: Policy::Both,
        labels_sha256: labels_sha256(&steps, Policy::Both),
        seed: 7,
        folds: 5,
        on_empty: OnEmpty::KeepAll,
        alphas: vec![0.5],
        by_category: false,
        levels: spec.levels.clone(),
        reps: spec.reps,
    };
    let bytes = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        let a = pool.install(|| p.ablate(settings, &spec, &|| {}).unwrap());
        eval_report::ablation_output(&p, &inputs, &a).unwrap().files
    };
    assert_eq!(bytes(1), bytes(2));

    // No step is judged with an ECDF containing its own episode (checked on episode ids).
    for mode in [EcdfMode::Pooled, EcdfMode::ByCategory] {
        let pools = p.fold_pools(None, mode);
        let r = p.judge(&pools, settings).unwrap();
        assert_eq!(r.records.len() + r.skipped.len(), steps.len());
        for j in &r.records {
            let own = &steps[j.step].episode_id;
            let ids: Vec<&str> = pools
                .contributors(j.pool)
                .iter()
                .map(|e| p.episodes()[*e].as_str())
                .collect();
            assert!(!ids.is_empty());
            assert!(
                !ids.contains(&own.as_str()),
                "{own} judged with its own pool"
            );
        }
    }
    // The labels hash ignores the order of the steps.
    let mut rev = steps.clone();
    rev.reverse();
    assert_eq!(labels_sha256(&rev, Policy::Both), inputs.labels_sha256);
    assert_ne!(labels_sha256(&steps, Policy::Either), inputs.labels_sha256);
    // And the clean replay's overall mean of chosen bad is a share.
    let r = p.replay(settings, EcdfMode::Pooled).unwrap();
    let m = r.summaries[0].mean(Metric::ChosenBadRate).unwrap();
    assert!((0.0..=1.0).contains(&m));
}

#[tokio::test]
async fn evaluation_refuses_an_empty_store() {
    let t = fresh_data().await;
    let out = Command::new(bin())
        .arg("--data")
        .arg(t.data.root())
        .args(["replay", "--alpha", "0.5", "--out"])
        .arg(t.dir.path().join("x"))
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("no step has a frontier labelled"));
    assert!(!t.dir.path().join("x").exists());
}

/// Issue 13 #9: the evaluation's CSV files quote text cells a spreadsheet would run as
/// formulas (categories, run names, episode ids), and write numbers as they are.
#[tokio::test]
async fn evaluation_csv_cells_are_neutralised() {
    let (t, _) = store(64).await;
    t.store
        .raw_execute(
            "UPDATE episodes SET category = '=cmd|'' /C calc''!A0', episode_id = '-' || episode_id",
            (),
        )
        .await
        .unwrap();
    t.store
        .raw_execute("UPDATE runs SET name = '@run'", ())
        .await
        .unwrap();
    let out = t.dir.path().join("formula");
    run(
        &t,
        &["replay", "--alpha", "0.5", "--out", out.to_str().unwrap()],
        "2",
    );
    for name in ["results.csv", "steps.csv"] {
        let rows = read_csv(&out.join(name));
        assert!(!rows.is_empty(), "{name}");
        for r in &rows {
            for (col, v) in r {
                assert!(
                    !v.starts_with(['=', '+', '-', '@', '\t', '\r']),
                    "{name}: {col} = {v:?}"
                );
            }
        }
        if name == "steps.csv" {
            assert!(rows.iter().all(|r| r["category"] == "'=cmd|' /C calc'!A0"));
            assert!(
                rows.iter()
                    .all(|r| r["run"] == "'@run" && r["episode_id"].starts_with("'-"))
            );
        }
    }
}
