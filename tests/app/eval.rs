//! Offline evaluation end to end: `replay`, `sweep-alpha`, `ablate-noise` on a synthetic store.

use crate::helpers::{TestData, bin, fresh_data};
use ptp_calib::calib::eval::{
    EcdfMode, LoggedChoice, Metric, NoiseSpec, Prepared, Settings, labels_sha256,
};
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

pub(crate) fn read_csv(path: &Path) -> Vec<HashMap<String, String>> {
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

const DOC_COLUMNS: &str = "level,rep,category,n_inverted,pool_n,ks,steps,kept_mean,chosen_bad_rate,bad_pruned_rate,good_kept_rate,same_as_clean_rate";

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

    // The documented columns come first, in order.
    let text = String::from_utf8(get(&fa, "results.csv")).unwrap();
    assert!(
        text.starts_with(DOC_COLUMNS),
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
        runs: None,
        ecdf: None,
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

/// Every stability, planner and validity figure name, as the docs give it.
fn figure_names() -> Vec<String> {
    ptp_calib::calib::eval::Figure::all()
        .iter()
        .map(|f| f.name())
        .collect()
}

fn mean_of(rows: &[&HashMap<String, String>], col: &str) -> Option<f64> {
    let v: Vec<f64> = rows
        .iter()
        .filter(|r| !r[col].is_empty())
        .map(|r| r[col].parse::<f64>().unwrap())
        .collect();
    (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
}

fn close(a: &str, b: Option<f64>, what: &str) {
    match b {
        None => assert_eq!(a, "", "{what}"),
        Some(b) => {
            let a: f64 = a.parse().unwrap_or_else(|_| panic!("{what}: {a:?}"));
            assert!((a - b).abs() < 1e-9, "{what}: {a} vs {b}");
        }
    }
}

#[tokio::test]
async fn replay_writes_every_section_12_figure_and_steps_csv_audits_them() {
    let (t, records) = store(160).await;
    let out = t.dir.path().join("r12");
    run(
        &t,
        &[
            "replay",
            "--alpha",
            "0.4",
            "--by-category",
            "--out",
            out.to_str().unwrap(),
        ],
        "2",
    );
    let names: Vec<String> = files(&out).into_iter().map(|(n, _)| n).collect();
    assert_eq!(
        names,
        [
            "planners.svg",
            "replay.svg",
            "report.md",
            "results.csv",
            "steps.csv",
            "summary.json",
            "validity.svg"
        ]
    );
    let rows = read_csv(&out.join("results.csv"));
    assert_eq!(rows.len(), 2 * 8, "(all + 7 categories) × 2 ECDF kinds");
    for name in figure_names() {
        assert!(rows[0].contains_key(&name), "results.csv lacks {name}");
    }
    for col in [
        "ptp_switch_rate_lo",
        "ptp_switch_rate_hi",
        "ptp_switch_rate_n",
        "bad_p_dkw95",
    ] {
        assert!(rows[0].contains_key(col), "{col}");
    }
    // The synthetic run logs keys, cells, agents and choices: every planner has figures.
    let all = &rows[0];
    assert_eq!(
        (all["category"].as_str(), all["ecdf"].as_str()),
        ("all", "pooled")
    );
    for name in figure_names() {
        assert!(
            !all[&name].is_empty(),
            "{name} is empty on the synthetic store"
        );
    }
    // ptp's chosen-bad rate is the metric's, row for row.
    for r in &rows {
        assert_eq!(r["ptp_chosen_bad_rate"], r["chosen_bad_rate"]);
    }

    // steps.csv: every figure of a row recomputed from the per-step columns.
    let steps = read_csv(&out.join("steps.csv"));
    let pooled = steps.iter().filter(|s| s["ecdf"] == "pooled").count();
    assert_eq!(pooled, records.len());
    let by_cat: u64 = rows
        .iter()
        .filter(|r| r["ecdf"] == "by-category" && r["category"] == "all")
        .map(|r| r["steps"].parse::<u64>().unwrap())
        .sum();
    assert_eq!(steps.len() - pooled, by_cat as usize);
    for col in [
        "logged",
        "chosen_logged",
        "ptp_switch",
        "closest_switch",
        "argmax_switch",
        "logged_switch",
    ] {
        assert!(steps[0].contains_key(col), "steps.csv lacks {col}");
    }
    for r in &rows {
        let mine: Vec<&HashMap<String, String>> = steps
            .iter()
            .filter(|s| {
                s["ecdf"] == r["ecdf"] && (r["category"] == "all" || s["category"] == r["category"])
            })
            .collect();
        let what = |c: &str| format!("{} {} {c}", r["ecdf"], r["category"]);
        for p in ["ptp", "closest", "argmax", "logged"] {
            for (fig, col) in [
                ("switch_rate", "switch"),
                ("oscillation_rate", "oscillation"),
                ("turn_deg_mean", "turn_deg"),
            ] {
                let name = format!("{p}_{fig}");
                close(
                    &r[&name],
                    mean_of(&mine, &format!("{p}_{col}")),
                    &what(&name),
                );
            }
        }
        close(
            &r["false_keep_rate"],
            mean_of(&mine, "false_keep"),
            &what("false_keep"),
        );
        close(
            &r["logged_path_turn_deg_mean"],
            mean_of(&mine, "logged_path_turn_deg"),
            &what("path turn"),
        );
        let single: Vec<&HashMap<String, String>> = mine.clone();
        let kept_one = |rs: &[&HashMap<String, String>]| {
            (!rs.is_empty())
                .then(|| rs.iter().filter(|s| s["kept"] == "1").count() as f64 / rs.len() as f64)
        };
        close(&r["single_kept_rate"], kept_one(&single), &what("single"));
        let bin = |lo: f64, hi: f64| -> Vec<&HashMap<String, String>> {
            mine.iter()
                .copied()
                .filter(|s| {
                    let c: f64 = s["largest_confidence"].parse().unwrap();
                    c >= lo && (c < hi || hi > 1.0)
                })
                .collect()
        };
        close(
            &r["single_kept_rate_c0_50"],
            kept_one(&bin(0.0, 0.5)),
            &what("c0_50"),
        );
        close(
            &r["single_kept_rate_c50_80"],
            kept_one(&bin(0.5, 0.8)),
            &what("c50_80"),
        );
        close(
            &r["single_kept_rate_c80_100"],
            kept_one(&bin(0.8, 2.0)),
            &what("c80_100"),
        );
        // The logged column is the run's chosen letter (the synthetic agent goes to the VLM's
        // argmax, or logs null one step in ten).
        assert!(mine.iter().all(|s| s["chosen_logged"] == "1"));
    }
    let logged: Vec<&String> = steps.iter().map(|s| &s["logged"]).collect();
    assert!(logged.iter().any(|l| l.is_empty()) && logged.iter().any(|l| !l.is_empty()));
    assert!(
        steps
            .iter()
            .all(|s| s["logged"].is_empty() || s["logged"] == s["argmax"])
    );

    // summary.json: the same figures with their intervals.
    let summary: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["data"]["steps_logged"], records.len());
    let row = &summary["results"][0]["rows"][0];
    for name in figure_names() {
        let f = &row["figures"][&name];
        assert!(f["value"].is_number(), "{name}: {f}");
        assert!(f["interval"].is_string(), "{name}");
    }
    assert_eq!(row["figures"]["ptp_switch_rate"]["interval"], "wilson");
    assert_eq!(row["figures"]["ptp_chosen_bad_rate"]["interval"], "normal");
    assert_eq!(row["figures"]["bad_p_ks"]["interval"], "none");
    assert_eq!(
        row["figures"]["ptp_chosen_bad_rate"]["value"],
        row["metrics"]["chosen_bad_rate"]["mean"]
    );

    // report.md: the planners table (rows ptp / closest / argmax / logged) and the validity
    // table (with α beside bad p ≤ α), overall and per category, for both ECDF kinds.
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(md.contains("| category | ECDF | planner | chosen bad | distance (m) | switch | oscillation | turn (°) |"));
    for p in ["ptp", "closest", "argmax", "logged"] {
        assert!(md.contains(&format!("| all | pooled | {p} |")), "{p}");
        assert!(
            md.contains(&format!("| world knowledge | by-category | {p} |")),
            "{p}"
        );
    }
    assert!(md.contains("| category | ECDF | bad p KS (n; DKW 95 %) | α | bad p ≤ α | false keep | AUROC | single kept |"));
    assert!(md.contains("| all | pooled | ") && md.contains(" | 0.4 | "));
    assert!(md.contains("Open loop"));
    // Plots: the planners side by side per category, the PP plot with its band and α.
    let svg = std::fs::read_to_string(out.join("planners.svg")).unwrap();
    for s in [
        "ptp (pooled ECDF)",
        "ptp (by-category ECDF)",
        "closest",
        "argmax",
        "logged",
        "switch",
        "oscillation",
        "world knowledge",
    ] {
        assert!(svg.contains(s), "planners.svg lacks {s}");
    }
    let svg = std::fs::read_to_string(out.join("validity.svg")).unwrap();
    assert!(svg.contains("<polygon"), "DKW band");
    assert!(svg.contains("α = 0.4") && svg.contains("KS = ") && svg.contains("by-category ECDF"));
}

#[tokio::test]
async fn sweep_reports_validity_next_to_each_alpha_and_stability_against_alpha() {
    let (t, _) = store(120).await;
    let out = t.dir.path().join("sweep12");
    let alphas = ["0.05", "0.2", "0.5", "0.9"];
    run(
        &t,
        &[
            "sweep-alpha",
            "--alphas",
            &alphas.join(","),
            "--out",
            out.to_str().unwrap(),
        ],
        "2",
    );
    let rows = read_csv(&out.join("results.csv"));
    for name in figure_names() {
        assert!(rows[0].contains_key(&name), "{name}");
    }
    let all: Vec<&HashMap<String, String>> =
        rows.iter().filter(|r| r["category"] == "all").collect();
    assert_eq!(all.len(), alphas.len());
    // The held-out p-values do not depend on α; their share ≤ α grows with α, as does the
    // share of steps keeping a bad frontier.
    assert!(all.iter().all(|r| r["bad_p_ks"] == all[0]["bad_p_ks"]));
    assert!(
        all.iter()
            .all(|r| r["closest_switch_rate"] == all[0]["closest_switch_rate"])
    );
    let col = |c: &str| {
        all.iter()
            .map(|r| r[c].parse::<f64>().unwrap())
            .collect::<Vec<f64>>()
    };
    assert!(col("bad_p_le_alpha").windows(2).all(|w| w[0] <= w[1]));
    assert!(col("false_keep_rate").windows(2).all(|w| w[0] <= w[1]));
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(md.contains("| α | bad p ≤ α | false keep | single kept | ptp chosen bad | ptp switch | ptp oscillation |"));
    for (a, r) in alphas.iter().zip(&all) {
        let v: f64 = r["bad_p_le_alpha"].parse().unwrap();
        assert!(md.contains(&format!("| {a} | {v:.3} [")), "α = {a} row");
    }
    assert!(md.contains("## Reference planners") && md.contains("| closest |"));
    let svg = std::fs::read_to_string(out.join("sweep.svg")).unwrap();
    for s in [
        "ptp switch",
        "ptp oscillation",
        "closest (all, dashed)",
        "argmax (all, dashed)",
        "bad p ≤ α",
    ] {
        assert!(svg.contains(s), "sweep.svg lacks {s}");
    }
    assert!(out.join("validity.svg").exists());
}

#[tokio::test]
async fn replay_and_sweep_files_are_the_same_bytes_whatever_the_threads() {
    let (t, _) = store(96).await;
    let dir = t.dir.path();
    for (i, threads) in ["1", "2"].iter().enumerate() {
        let r = dir.join(format!("r{i}"));
        let s = dir.join(format!("s{i}"));
        run(
            &t,
            &[
                "replay",
                "--alpha",
                "0.3",
                "--by-category",
                "--seed",
                "4",
                "--out",
                r.to_str().unwrap(),
            ],
            threads,
        );
        run(
            &t,
            &[
                "sweep-alpha",
                "--alphas",
                "0.1,0.3,0.7",
                "--seed",
                "4",
                "--out",
                s.to_str().unwrap(),
            ],
            threads,
        );
    }
    assert_eq!(files(&dir.join("r0")), files(&dir.join("r1")));
    assert_eq!(files(&dir.join("s0")), files(&dir.join("s1")));
}

#[tokio::test]
async fn a_store_without_logged_choices_leaves_the_logged_columns_empty() {
    let (t, _) = store(64).await;
    t.store
        .raw_execute("UPDATE steps SET chosen_logged = 0, chosen = NULL", ())
        .await
        .unwrap();
    let out = t.dir.path().join("nolog");
    run(
        &t,
        &["replay", "--alpha", "0.5", "--out", out.to_str().unwrap()],
        "2",
    );
    for r in read_csv(&out.join("results.csv")) {
        for name in figure_names()
            .iter()
            .filter(|n| n.starts_with("logged_") && *n != "logged_path_turn_deg_mean")
        {
            assert_eq!(r[name], "", "{name}");
        }
        assert!(!r["ptp_switch_rate"].is_empty());
    }
    let steps = read_csv(&out.join("steps.csv"));
    assert!(
        steps
            .iter()
            .all(|s| s["chosen_logged"] == "0" && s["logged"].is_empty())
    );
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(md.contains("| all | pooled | logged | – | – | – | – | – |"));
}

#[tokio::test]
async fn a_logged_choice_naming_no_frontier_is_refused_with_its_step() {
    let (t, _) = store(16).await;
    t.store.raw_execute("UPDATE steps SET chosen_logged = 1, chosen = 'Z' WHERE id = (SELECT min(id) FROM steps)", ()).await
    .unwrap();
    let out = t.dir.path().join("bad");
    let o = Command::new(bin())
        .arg("--data")
        .arg(t.data.root())
        .args(["replay", "--alpha", "0.5", "--out", out.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("episode synth-00000 step 0: chosen \"Z\" is not a frontier of it"),
        "{err}"
    );
    assert!(!out.exists(), "nothing written");
}

#[tokio::test]
async fn bench_replay_smoke_run() {
    let t = fresh_data().await;
    let o = Command::new(bin())
        .args(["bench", "replay", "--steps", "240", "--ignore-targets"])
        .current_dir(t.dir.path())
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let line = String::from_utf8_lossy(&o.stdout);
    let v: serde_json::Value = serde_json::from_str(line.trim()).unwrap();
    assert_eq!(v["steps"], 240);
    assert_eq!(v["frontiers"], 240 * 6);
    for k in [
        "replay_s",
        "replay_by_category_s",
        "sweep_s",
        "replay_cpu_s",
        "sweep_cpu_s",
    ] {
        assert!(v[k].as_f64().unwrap() > 0.0, "{k}");
    }
    assert!(v["ptp_switch_rate"].is_number());
}

#[tokio::test]
async fn the_store_hands_over_traces_and_labels_in_order() {
    let t = fresh_data().await;
    // Accounts created zed first: ids and names disagree on the order.
    let spec = synth::SynthSpec {
        steps: 40,
        frontiers_per_step: 4,
        annotators: vec!["zed".into(), "amy".into()],
        disagreement: 0.3,
        seed: 3,
    };
    synth::generate(&t.data, &spec).await.unwrap();
    let (steps, traces) = t.store.load_dataset_with_traces().await.unwrap();
    assert_eq!(t.store.load_dataset().await.unwrap(), steps);
    assert_eq!(steps.len(), 40);
    assert_eq!(traces.len(), 40);
    // Ordered by run, episode, step; labels by annotator name.
    let keys: Vec<(String, i64)> = steps
        .iter()
        .map(|s| (s.episode_id.clone(), s.step))
        .collect();
    let mut sorted = keys.clone();
    sorted.sort();
    assert_eq!(keys, sorted);
    for s in &steps {
        for f in &s.frontiers {
            let names: Vec<&str> = f.labels.iter().map(|(n, _)| n.as_str()).collect();
            assert_eq!(names, ["amy", "zed"]);
        }
    }
    // Each trace is the database's, column for column.
    type StepCols = (i64, Option<i64>, Option<i64>, i64, Option<String>);
    type FrontierCols = (Option<i64>, Option<i64>, String, Option<String>);
    for (s, tr) in steps.iter().zip(&traces) {
        let (_, row, col, logged, chosen): StepCols = t
            .store
            .raw_row(
                "SELECT id, agent_row, agent_col, chosen_logged, chosen FROM steps WHERE id = ?",
                (s.step_id,),
            )
            .await
            .unwrap();
        assert_eq!(tr.agent, Some([row.unwrap(), col.unwrap()]));
        let want = match (logged, chosen) {
            (0, _) => LoggedChoice::NotLogged,
            (_, None) => LoggedChoice::Nothing,
            (_, Some(c)) => LoggedChoice::Frontier(c),
        };
        assert_eq!(tr.chosen, want);
        assert_eq!(tr.frontiers.len(), s.frontiers.len());
        for (f, ft) in s.frontiers.iter().zip(&tr.frontiers) {
            let (r, c, img, key): FrontierCols = t
                .store
                .raw_row(
                    "SELECT cell_row, cell_col, image_sha256, key_json FROM frontiers WHERE id = ?",
                    (f.frontier_id,),
                )
                .await
                .unwrap();
            assert_eq!(ft.cell, Some([r.unwrap(), c.unwrap()]));
            assert_eq!(ft.image_sha256.as_deref(), Some(img.as_str()));
            assert_eq!(ft.key, key);
            assert!(ft.key.is_some());
            assert_eq!(ft.confidence, None, "synthetic frontiers log logits");
        }
    }
    // Keys persist across steps (the synthetic frontiers stay with probability 0.7), so the
    // stability figures have pairs to count.
    let shared = traces
        .windows(2)
        .zip(steps.windows(2))
        .filter(|(_, s)| s[0].episode_id == s[1].episode_id)
        .filter(|(t, _)| {
            t[0].frontiers
                .iter()
                .any(|a| t[1].frontiers.iter().any(|b| a.key == b.key))
        })
        .count();
    assert!(shared > 20, "{shared}");
}

/// The evaluation's CSV files quote text cells a spreadsheet would run as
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
