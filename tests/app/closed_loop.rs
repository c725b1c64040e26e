//! The closed loop: the demo's planners pick what the core picks on the step they log,
//! `demo-labels` writes the demo's ground truth, and `compare-runs` gives the figures a hand
//! computation gives, byte for byte the same for the same seed.

use crate::helpers::{bin, fresh_data};
use ptp_calib::calib::ecdf::{Ecdf, EcdfArtifact};
use ptp_calib::calib::eval::argmax_choice;
use ptp_calib::calib::prune::choose;
use ptp_calib::calib::score::{Signal, step_scores};
use ptp_calib::demo::{DemoOptions, Planner, write_demo_with};
use ptp_calib::ingest::walk::RunReader;
use serde_json::{Value, json};
use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

fn demo(out: &Path, episodes: u32, planner: Planner) {
    write_demo_with(
        out,
        &DemoOptions {
            episodes,
            seed: 7,
            planner,
            ..DemoOptions::default()
        },
    )
    .unwrap();
}

fn episodes(run: &Path) -> Vec<Value> {
    let mut out = Vec::new();
    let mut dirs: Vec<PathBuf> = std::fs::read_dir(run.join("episodes"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    dirs.sort();
    for d in dirs {
        out.push(serde_json::from_slice(&std::fs::read(d.join("episode.json")).unwrap()).unwrap());
    }
    out
}

/// The ECDF of the run's truly bad frontiers, written as an artifact.
fn truth_ecdf(run: &Path, out: &Path) -> Ecdf {
    let scores = ptp_calib::demo::labels::truth_scores(&RunReader::open(run).unwrap()).unwrap();
    let ecdf = Ecdf::from_scores(scores).unwrap();
    std::fs::write(
        out,
        serde_json::to_vec(&EcdfArtifact::new(&ecdf, json!({}))).unwrap(),
    )
    .unwrap();
    ecdf
}

fn run_bin(args: &[&str], stdin: Option<&str>) -> (i32, String, String) {
    let mut child = Command::new(bin())
        .args(args)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut input = child.stdin.take().unwrap();
    if let Some(s) = stdin {
        input.write_all(s.as_bytes()).unwrap();
    }
    drop(input);
    let out = child.wait_with_output().unwrap();
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8(out.stdout).unwrap(),
        String::from_utf8(out.stderr).unwrap(),
    )
}

/// Every step's `chosen` in a `--planner ptp` run is what `ptp-calib prune` answers for that
/// logged step (its logits, cells, occupancy PNG and agent) with the same ECDF and α.
#[test]
fn ptp_demo_chooses_what_prune_answers_on_each_logged_step() {
    let tmp = tempfile::tempdir().unwrap();
    let vlm = tmp.path().join("vlm");
    demo(&vlm, 3, Planner::Vlm);
    let ecdf_path = tmp.path().join("ecdf.json");
    let ecdf = truth_ecdf(&vlm, &ecdf_path);
    let ptp = tmp.path().join("ptp");
    let alpha = ptp_calib::calib::holm::Alpha::new(0.5).unwrap();
    demo(
        &ptp,
        3,
        Planner::Ptp {
            ecdf,
            alpha,
            ecdf_sha256: "x".into(),
        },
    );
    let mut lines = String::new();
    let mut logged = Vec::new();
    for ep in episodes(&ptp) {
        let id = ep["episode_id"].as_str().unwrap();
        for st in ep["steps"].as_array().unwrap() {
            let map = ptp
                .join("episodes")
                .join(id)
                .join(st["occupancy"]["image"].as_str().unwrap());
            let frontiers: Vec<Value> = st["frontiers"]
                .as_array()
                .unwrap()
                .iter()
                .map(|f| json!({"id": f["id"], "logit": f["logit"], "cell": f["cell"]}))
                .collect();
            let line = json!({"step": [id, st["step"]], "frontiers": frontiers,
                "occupancy": {"image": map, "resolution_m": st["occupancy"]["resolution_m"]},
                "agent": st["agent"]});
            lines.push_str(&line.to_string());
            lines.push('\n');
            logged.push(st["chosen"].clone());
        }
    }
    let ecdf_arg = ecdf_path.to_str().unwrap();
    let (code, out, err) = run_bin(
        &["prune", "--ecdf", ecdf_arg, "--alpha", "0.5"],
        Some(&lines),
    );
    assert_eq!(code, 0, "{err}");
    let answers: Vec<Value> = out
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(answers.len(), logged.len());
    let mut pruned_steps = 0;
    for (a, c) in answers.iter().zip(&logged) {
        assert_eq!(
            &a["chosen"], c,
            "step {}: prune says {}",
            a["step"], a["chosen"]
        );
        pruned_steps += !a["pruned"].as_array().unwrap().is_empty() as usize;
    }
    assert!(
        pruned_steps > 0,
        "no step pruned anything: the test would not tell planners apart"
    );
    // The agent went elsewhere than the VLM's favourite at least once.
    let cells = |run: &Path| -> Vec<Value> {
        episodes(run)
            .iter()
            .flat_map(|e| {
                e["steps"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(|s| s["agent"].clone())
            })
            .collect()
    };
    assert_ne!(cells(&vlm), cells(&ptp));
}

/// `--planner closest` and `--planner vlm` pick what the offline evaluation's `closest` and
/// `argmax` pick on each logged step (distances on the logged grid, scores of the logged logits).
#[test]
fn closest_and_vlm_demo_choose_like_the_reference_planners() {
    let tmp = tempfile::tempdir().unwrap();
    for (name, planner) in [("closest", Planner::Closest), ("vlm", Planner::Vlm)] {
        let run = tmp.path().join(name);
        demo(&run, 3, planner);
        let mut steps = 0;
        for ep in episodes(&run) {
            let id = ep["episode_id"].as_str().unwrap();
            for st in ep["steps"].as_array().unwrap() {
                let png = std::fs::read(
                    run.join("episodes")
                        .join(id)
                        .join(st["occupancy"]["image"].as_str().unwrap()),
                )
                .unwrap();
                let grid = ptp_calib::images::grid_from_png(&png, 0.1).unwrap();
                let agent = &st["agent"];
                let field = grid
                    .geodesic_from((
                        agent[0].as_u64().unwrap() as usize,
                        agent[1].as_u64().unwrap() as usize,
                    ))
                    .unwrap();
                let fs = st["frontiers"].as_array().unwrap();
                let logits: Vec<f64> = fs.iter().map(|f| f["logit"].as_f64().unwrap()).collect();
                let distances: Vec<Option<f64>> = fs
                    .iter()
                    .map(|f| {
                        field.frontier_distance_m((
                            f["cell"][0].as_u64().unwrap() as usize,
                            f["cell"][1].as_u64().unwrap() as usize,
                        ))
                    })
                    .collect();
                let scores = step_scores(Signal::Logits(&logits)).unwrap();
                let want = match name {
                    "closest" => choose(&vec![true; fs.len()], &scores, &distances),
                    _ => argmax_choice(&scores, &distances),
                };
                let want = want.map(|i| fs[i]["id"].clone()).unwrap_or(Value::Null);
                assert_eq!(
                    st["chosen"], want,
                    "{name}: episode {id} step {}",
                    st["step"]
                );
                steps += 1;
            }
        }
        assert!(steps >= 12, "{name}: {steps} steps");
    }
}

/// The default demo (the VLM's pick) writes exactly the bytes it wrote before the planners
/// existed: `serve --demo`, the docs' figures and many tests rest on it.
#[test]
fn the_default_demo_is_unchanged() {
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path().join("d");
    ptp_calib::demo::write_demo(&run, 3, 42).unwrap();
    let mut files: Vec<(String, String)> = Vec::new();
    fn walk(root: &Path, dir: &Path, out: &mut Vec<(String, String)>) {
        for e in std::fs::read_dir(dir).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                walk(root, &p, out);
            } else {
                let rel = p.strip_prefix(root).unwrap().to_string_lossy().into_owned();
                out.push((
                    rel,
                    ptp_calib::ingest::sha256_hex(&std::fs::read(&p).unwrap()),
                ));
            }
        }
    }
    walk(&run, &run, &mut files);
    files.sort();
    let listing: String = files.iter().map(|(p, h)| format!("{h}  ./{p}\n")).collect();
    assert_eq!(files.len(), 116);
    // SHA-256 of the `sha256sum` listing of `demo --episodes 3 --seed 42`, taken before the
    // planners were added.
    assert_eq!(
        ptp_calib::ingest::sha256_hex(listing.as_bytes()),
        DEFAULT_DEMO_LISTING_SHA256
    );
}

const DEFAULT_DEMO_LISTING_SHA256: &str =
    "8a7d1685ce655a6dabadcbee880655422cfadf70c9335466a08c0fcd84a503c7";

/// `demo-labels` writes the demo's ground truth (bad: the room beyond is not the question's and
/// the step has another frontier) for two annotators, each inverting round(X·n) of their labels
/// independently; `labels import` reads it; the same seed writes the same bytes.
#[tokio::test]
async fn demo_labels_are_the_ground_truth_with_seeded_inversions() {
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path().join("run");
    demo(&run, 3, Planner::Vlm);
    // The truth by hand from each episode's demo_truth.json.
    let mut truth: BTreeMap<(String, u64, String), bool> = BTreeMap::new();
    for ep in episodes(&run) {
        let id = ep["episode_id"].as_str().unwrap().to_string();
        let t: Value = serde_json::from_slice(
            &std::fs::read(run.join("episodes").join(&id).join("demo_truth.json")).unwrap(),
        )
        .unwrap();
        for st in ep["steps"].as_array().unwrap() {
            let n = st["step"].as_u64().unwrap();
            let ts = t["steps"]
                .as_array()
                .unwrap()
                .iter()
                .find(|s| s["step"].as_u64() == Some(n))
                .unwrap();
            let fs = st["frontiers"].as_array().unwrap();
            for (k, f) in fs.iter().enumerate() {
                let bad = ts["beyond"][k] != t["target_room"] && fs.len() > 1;
                truth.insert((id.clone(), n, f["id"].as_str().unwrap().to_string()), bad);
            }
        }
    }
    assert!(truth.values().any(|b| *b) && truth.values().any(|b| !*b));
    let labels = |noise: &str, seed: &str, out: &Path| {
        let (code, _, err) = run_bin(
            &[
                "demo-labels",
                run.to_str().unwrap(),
                "--noise",
                noise,
                "--seed",
                seed,
                "--out",
                out.to_str().unwrap(),
            ],
            None,
        );
        assert_eq!(code, 0, "{err}");
        let mut rows: Vec<(String, u64, String, String, String)> = Vec::new();
        let mut r = csv::Reader::from_path(out).unwrap();
        assert_eq!(
            r.headers().unwrap(),
            vec!["episode_id", "step", "frontier", "annotator", "label"]
        );
        for rec in r.records() {
            let rec = rec.unwrap();
            rows.push((
                rec[0].to_string(),
                rec[1].parse().unwrap(),
                rec[2].to_string(),
                rec[3].to_string(),
                rec[4].to_string(),
            ));
        }
        rows
    };
    let clean = labels("0", "1", &tmp.path().join("clean.csv"));
    assert_eq!(clean.len(), 2 * truth.len());
    for (e, s, f, _, l) in &clean {
        assert_eq!(
            truth[&(e.clone(), *s, f.clone())],
            l == "bad",
            "{e} {s} {f}"
        );
    }
    let noisy = labels("0.1", "1", &tmp.path().join("noisy.csv"));
    let want = (0.1 * truth.len() as f64).round() as usize;
    let mut wrong: BTreeMap<String, Vec<(String, u64, String)>> = BTreeMap::new();
    for (e, s, f, a, l) in &noisy {
        if truth[&(e.clone(), *s, f.clone())] != (l == "bad") {
            wrong
                .entry(a.clone())
                .or_default()
                .push((e.clone(), *s, f.clone()));
        }
    }
    assert_eq!(wrong.keys().collect::<Vec<_>>(), ["ana", "ben"]);
    assert_eq!(wrong["ana"].len(), want);
    assert_eq!(wrong["ben"].len(), want);
    assert_ne!(
        wrong["ana"], wrong["ben"],
        "each annotator errs on their own frontiers"
    );
    let again = tmp.path().join("again.csv");
    labels("0.1", "1", &again);
    assert_eq!(
        std::fs::read(&again).unwrap(),
        std::fs::read(tmp.path().join("noisy.csv")).unwrap()
    );
    assert_ne!(labels("0.1", "2", &tmp.path().join("other.csv")), noisy);
    // One level per annotator: ana never errs, ben inverts a fifth.
    let each = labels("0,0.2", "1", &tmp.path().join("each.csv"));
    let wrong_of = |who: &str| {
        each.iter()
            .filter(|(e, s, f, a, l)| {
                a == who && truth[&(e.clone(), *s, f.clone())] != (l == "bad")
            })
            .count()
    };
    assert_eq!(wrong_of("ana"), 0);
    assert_eq!(wrong_of("ben"), (0.2 * truth.len() as f64).round() as usize);
    let (code, _, err) = run_bin(
        &[
            "demo-labels",
            run.to_str().unwrap(),
            "--noise",
            "0.1,0.2,0.3",
            "--out",
            "x.csv",
        ],
        None,
    );
    assert_ne!(code, 0);
    assert!(err.contains("3 levels for 2 annotators"), "{err}");
    // A bad noise is refused by name.
    let (code, _, err) = run_bin(
        &[
            "demo-labels",
            run.to_str().unwrap(),
            "--noise",
            "1.5",
            "--out",
            "x.csv",
        ],
        None,
    );
    assert_ne!(code, 0);
    assert!(err.contains("--noise") && err.contains("[0, 1]"), "{err}");

    // labels import reads it.
    let t = fresh_data().await;
    ptp_calib::ingest::import_run(&t.store, &run, &ptp_calib::ingest::Options::default())
        .await
        .unwrap();
    for a in ["ana", "ben"] {
        t.store
            .create_account(a, ptp_calib::store::Role::Annotator)
            .await
            .unwrap();
    }
    let summary = t
        .store
        .import_labels(&std::fs::read(tmp.path().join("noisy.csv")).unwrap())
        .await
        .unwrap();
    assert_eq!(summary.inserted, noisy.len());
}

/// The ground truth's rule on a hand-made demo-like run: not the question's room → bad, unless
/// it is the step's only frontier (the only way on); a truth file that does not fit is refused
/// naming it.
#[test]
fn demo_truth_rule_and_a_truth_file_that_does_not_fit() {
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path().join("run");
    write_run(
        &run,
        &[
            json!({"episode_id": "e1", "question": "Where is the kettle?", "steps": [
            {"step": 0, "frontiers": keyed()},
            {"step": 1, "frontiers": [{"id": "A", "image": "a.png", "logit": 0.0}]}]}),
        ],
    );
    let truth_file = run.join("episodes/e1/demo_truth.json");
    std::fs::write(
        &truth_file,
        json!({"target_room": "KITCHEN", "steps": [
            {"step": 0, "beyond": ["KITCHEN", "BEDROOM"]}, {"step": 1, "beyond": ["BEDROOM"]}]})
        .to_string(),
    )
    .unwrap();
    let reader = RunReader::open(&run).unwrap();
    let truth = ptp_calib::demo::labels::truth(&reader).unwrap();
    let got: Vec<(u32, &str, bool)> = truth
        .iter()
        .map(|t| (t.step, t.frontier.as_str(), t.bad))
        .collect();
    assert_eq!(got, [(0, "A", false), (0, "B", true), (1, "A", false)]);
    std::fs::write(
        &truth_file,
        json!({"target_room": "KITCHEN", "steps": [
            {"step": 0, "beyond": ["KITCHEN"]}, {"step": 1, "beyond": ["BEDROOM"]}]})
        .to_string(),
    )
    .unwrap();
    let e = format!("{:#}", ptp_calib::demo::labels::truth(&reader).unwrap_err());
    assert!(
        e.contains("episodes/e1/demo_truth.json: steps[0].beyond: names 1 rooms for the 2 frontiers of step 0"),
        "{e}"
    );
    std::fs::remove_file(&truth_file).unwrap();
    let e = format!("{:#}", ptp_calib::demo::labels::truth(&reader).unwrap_err());
    assert!(e.contains("episodes/e1/demo_truth.json: is missing"), "{e}");
}

// ---------------------------------------------------------------------------------------------
// compare-runs on hand-made runs.

fn png(rgb: [u8; 3]) -> Vec<u8> {
    let img = image::RgbImage::from_pixel(4, 3, image::Rgb(rgb));
    crate::helpers::encoded(&img, image::ImageFormat::Png)
}

/// Writes a run folder: `episodes` are episode.json values; each episode folder gets a.png and
/// b.png (different pictures).
fn write_run(dir: &Path, episodes: &[Value]) {
    std::fs::create_dir_all(dir.join("episodes")).unwrap();
    std::fs::write(
        dir.join("run.json"),
        json!({"format": "ptp-run", "version": 1, "source": "hand"}).to_string(),
    )
    .unwrap();
    for ep in episodes {
        let d = dir
            .join("episodes")
            .join(ep["episode_id"].as_str().unwrap());
        std::fs::create_dir_all(&d).unwrap();
        std::fs::write(d.join("a.png"), png([200, 10, 10])).unwrap();
        std::fs::write(d.join("b.png"), png([10, 10, 200])).unwrap();
        std::fs::write(d.join("episode.json"), ep.to_string()).unwrap();
    }
}

/// A 4 × 4 grid at 0.5 m whose first `known` cells (row-major) are seen.
fn occ(known: usize) -> Value {
    occ_at(known, 0.5)
}

/// A 4 × 4 grid at `res` metres a cell whose first `known` cells (row-major) are seen.
fn occ_at(known: usize, res: f64) -> Value {
    let rows: Vec<String> = (0..4)
        .map(|r| {
            (0..4)
                .map(|c| if r * 4 + c < known { '.' } else { '?' })
                .collect()
        })
        .collect();
    json!({"rows": rows, "resolution_m": res})
}

fn keyed() -> Value {
    json!([{"id": "A", "image": "a.png", "logit": 1.0, "key": 1},
           {"id": "B", "image": "b.png", "logit": 0.5, "key": 2}])
}

fn unkeyed() -> Value {
    json!([{"id": "A", "image": "a.png", "logit": 1.0},
           {"id": "B", "image": "b.png", "logit": 0.5}])
}

/// Run `a`: every episode has `scene_area_m2` (coverage as a fraction).
fn run_a() -> Vec<Value> {
    vec![
        json!({"episode_id": "e1", "question": "q?", "category": "kitchen", "scene_area_m2": 10.0,
            "steps": [
            {"step": 0, "agent": [0, 0], "occupancy": occ(4), "frontiers": keyed(), "chosen": "A"},
            {"step": 1, "agent": [0, 2], "occupancy": occ(6), "frontiers": keyed(), "chosen": "B"},
            // a zero move, no occupancy
            {"step": 2, "agent": [0, 2], "frontiers": keyed(), "chosen": "A"},
            // no agent
            {"step": 3, "occupancy": occ(8), "frontiers": keyed(), "chosen": "A"},
            // down 2 (90°) at this step's 0.25 m, no chosen
            {"step": 4, "agent": [2, 2], "occupancy": occ_at(12, 0.25), "frontiers": keyed()},
            // back up 2 (180°), no occupancy; answered
            {"step": 5, "agent": [0, 2], "frontiers": keyed(), "chosen": null}]}),
        // shorter than the budget, no category, never moves
        json!({"episode_id": "e2", "question": "q?", "scene_area_m2": 20.0, "steps": [
            {"step": 0, "agent": [1, 1], "occupancy": occ(4), "frontiers": keyed()},
            {"step": 1, "agent": [1, 1], "occupancy": occ(8), "frontiers": keyed(), "chosen": "A"}]}),
    ]
}

/// Run `b`: one episode without `scene_area_m2` (coverage in m²); frontiers matched by image.
fn run_b() -> Vec<Value> {
    vec![
        json!({"episode_id": "e1", "question": "q?", "category": "kitchen", "scene_area_m2": 10.0,
            "steps": [
            {"step": 0, "agent": [0, 0], "occupancy": occ(4), "frontiers": unkeyed(), "chosen": "A"},
            {"step": 1, "agent": [0, 1], "occupancy": occ(4), "frontiers": unkeyed(), "chosen": "B"},
            {"step": 2, "agent": [1, 2], "occupancy": occ(6), "frontiers": unkeyed(), "chosen": "B"}]}),
        json!({"episode_id": "e2", "question": "q?", "steps": [
            {"step": 0, "agent": [0, 0], "occupancy": occ(2), "frontiers": keyed(), "chosen": null}]}),
    ]
}

fn compare(args: &[&str]) -> (i32, String, String) {
    let mut a = vec!["compare-runs"];
    a.extend_from_slice(args);
    run_bin(&a, None)
}

/// `(run, category or episode) → column → cell` of a CSV written by compare-runs.
fn table(path: &Path) -> BTreeMap<(String, String), BTreeMap<String, String>> {
    let mut r = csv::Reader::from_path(path).unwrap();
    let head: Vec<String> = r.headers().unwrap().iter().map(String::from).collect();
    let mut out = BTreeMap::new();
    for rec in r.records() {
        let rec = rec.unwrap();
        let row: BTreeMap<String, String> = head
            .iter()
            .cloned()
            .zip(rec.iter().map(String::from))
            .collect();
        out.insert((rec[0].to_string(), rec[1].to_string()), row);
    }
    out
}

fn close(cell: &str, want: f64) -> bool {
    cell.parse::<f64>().is_ok_and(|v| (v - want).abs() < 1e-12)
}

#[test]
fn compare_runs_figures_equal_a_hand_computation() {
    let tmp = tempfile::tempdir().unwrap();
    let (a, b) = (tmp.path().join("a"), tmp.path().join("b"));
    write_run(&a, &run_a());
    write_run(&b, &run_b());
    let out = tmp.path().join("out");
    let (code, stdout, err) = compare(&[
        a.to_str().unwrap(),
        b.to_str().unwrap(),
        "--names",
        "base,other",
        "--reps",
        "200",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "{err}");
    assert!(stdout.contains("| base | 2 |"), "{stdout}");
    let eps = table(&out.join("episodes.csv"));
    let e = |run: &str, id: &str, col: &str| eps[&(run.to_string(), id.to_string())][col].clone();
    // base e1: moves (0,2) 2 × 0.5 m, zero, (2,0) 2 × 0.25 m (the step it ends at), (−2,0)
    // 2 × 0.25 m (no occupancy there: the previous step's resolution); turns 90° and 180°.
    assert_eq!(e("base", "e1", "steps"), "6");
    assert!(close(&e("base", "e1", "path_m"), 2.0));
    assert!(close(&e("base", "e1", "curvature_deg"), 135.0));
    // Coverage (m²): 1, 1.5, 1.5 (carried), 2, 0.75 (12 × 0.25²), 0.75 over 10 m²; B = 6.
    assert!(close(&e("base", "e1", "coverage_auc"), 0.75 / 6.0));
    assert!(close(&e("base", "e1", "coverage_at_budget"), 0.075));
    // A→B (switch), B→A (switch), A→A; then no chosen: 2 of 3 pairs; A→B→A once in 2 triples.
    assert!(close(&e("base", "e1", "switch_rate"), 2.0 / 3.0));
    assert!(close(&e("base", "e1", "oscillation_rate"), 0.5));
    assert_eq!(e("base", "e1", "answered"), "1");
    // base e2: 2 steps, never moves; carried to B: 0.05, 0.1 × 5 over 20 m².
    assert_eq!(e("base", "e2", "category"), "uncategorized");
    assert!(close(&e("base", "e2", "path_m"), 0.0));
    assert_eq!(e("base", "e2", "curvature_deg"), "");
    assert!(close(&e("base", "e2", "coverage_auc"), 0.55 / 6.0));
    assert!(close(&e("base", "e2", "coverage_at_budget"), 0.1));
    assert_eq!(e("base", "e2", "switch_rate"), "");
    assert_eq!(e("base", "e2", "answered"), "0");
    // other e1 (m², e2 has no area): 0.5 m then a diagonal √2 × 0.5 m; 45°; matched by image:
    // A→B a switch, B→B not; one triple, no oscillation.
    assert!(close(&e("other", "e1", "path_m"), 0.5 + 0.5 * 2f64.sqrt()));
    assert!(close(&e("other", "e1", "curvature_deg"), 45.0));
    assert!(close(
        &e("other", "e1", "coverage_auc"),
        (1.0 + 1.0 + 1.5 * 4.0) / 6.0
    ));
    assert!(close(&e("other", "e1", "switch_rate"), 0.5));
    assert!(close(&e("other", "e1", "oscillation_rate"), 0.0));
    assert!(close(&e("other", "e2", "coverage_at_budget"), 0.5));

    let res = table(&out.join("results.csv"));
    let r = |run: &str, cat: &str, col: &str| res[&(run.to_string(), cat.to_string())][col].clone();
    let mut head = csv::Reader::from_path(out.join("results.csv")).unwrap();
    let head: Vec<String> = head.headers().unwrap().iter().map(String::from).collect();
    let figures = [
        "steps_mean",
        "path_m_mean",
        "curvature_deg",
        "coverage_auc",
        "coverage_at_budget",
        "switch_rate",
        "oscillation_rate",
        "answered_rate",
    ];
    let mut want_head: Vec<String> = ["run", "category", "episodes"]
        .iter()
        .chain(&figures)
        .map(|s| s.to_string())
        .collect();
    for f in figures {
        want_head.push(format!("{f}_lo"));
        want_head.push(format!("{f}_hi"));
    }
    assert_eq!(head, want_head);
    assert_eq!(r("base", "all", "episodes"), "2");
    assert!(close(&r("base", "all", "steps_mean"), 4.0));
    assert!(close(&r("base", "all", "path_m_mean"), 1.0));
    // Pooled: e1's two angles (e2 has none).
    assert!(close(&r("base", "all", "curvature_deg"), 135.0));
    assert!(close(
        &r("base", "all", "coverage_auc"),
        (0.125 + 0.55 / 6.0) / 2.0
    ));
    assert!(close(
        &r("base", "all", "coverage_at_budget"),
        (0.075 + 0.1) / 2.0
    ));
    assert!(close(&r("base", "all", "switch_rate"), 2.0 / 3.0));
    assert!(close(&r("base", "all", "answered_rate"), 0.5));
    assert!(close(&r("base", "kitchen", "steps_mean"), 6.0));
    assert!(close(&r("base", "uncategorized", "steps_mean"), 2.0));
    // Pooled over both episodes' pairs: 1 switch in e1's 2 pairs; e2 has none.
    assert!(close(&r("other", "all", "switch_rate"), 0.5));
    assert!(close(&r("other", "all", "answered_rate"), 0.5));
    let lo: f64 = r("base", "all", "path_m_mean_lo").parse().unwrap();
    let hi: f64 = r("base", "all", "path_m_mean_hi").parse().unwrap();
    assert!(
        lo <= 1.0 && 1.0 <= hi && lo >= 0.0 && hi <= 2.0,
        "{lo} {hi}"
    );
    assert_eq!(r("base", "uncategorized", "curvature_deg_lo"), "");

    let summary: Value =
        serde_json::from_slice(&std::fs::read(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["inputs"]["budget"], 6);
    assert_eq!(summary["runs"][0]["coverage_unit"], "fraction");
    assert_eq!(summary["runs"][1]["coverage_unit"], "m2");
    let p = &summary["paired"][0];
    assert_eq!(
        (&p["run"], &p["baseline"], &p["episodes"]),
        (&json!("other"), &json!("base"), &json!(2))
    );
    // steps: 3 − 6 and 1 − 2; path: (0.5 + 0.5√2 − 2) and 0 − 0.
    assert!((p["steps"]["mean"].as_f64().unwrap() + 2.0).abs() < 1e-12);
    let path = (0.5 + 0.5 * 2f64.sqrt() - 2.0) / 2.0;
    assert!((p["path_m"]["mean"].as_f64().unwrap() - path).abs() < 1e-12);
    // Different coverage units: no difference taken.
    assert_eq!(p["coverage_auc"]["mean"], Value::Null);
    let report = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(report.contains("fraction of scene_area_m2 seen") && report.contains("m² seen"));
    assert!(report.contains("SPL and LLM-Match"), "{report}");
    assert!(report.contains("– (units differ)"));
    let svg = std::fs::read_to_string(out.join("coverage.svg")).unwrap();
    assert!(svg.starts_with("<svg") && svg.contains("base") && svg.contains("other"));

    // --budget bounds the coverage figures only: B = 2 for base e1 → (0.1 + 0.15) / 2.
    let out2 = tmp.path().join("out2");
    let (code, _, err) = compare(&[
        a.to_str().unwrap(),
        "--budget",
        "2",
        "--reps",
        "10",
        "--out",
        out2.to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "{err}");
    let eps = table(&out2.join("episodes.csv"));
    let row = &eps[&("a".to_string(), "e1".to_string())];
    assert!(close(&row["coverage_auc"], 0.125));
    assert!(close(&row["coverage_at_budget"], 0.15));
    assert_eq!(row["steps"], "6");
    assert!(close(&row["path_m"], 2.0));
}

/// `n` episodes of 1 to 4 steps, each walking and seeing its own way.
fn varied(n: usize) -> Vec<Value> {
    (0..n)
        .map(|i| {
            let steps: Vec<Value> = (0..1 + i % 4)
                .map(|t| {
                    json!({"step": t, "agent": [t % 2 * (i % 3), t * (i + 1) % 4],
                        "occupancy": occ(2 + i % 9 + t), "frontiers": keyed(),
                        "chosen": (["A", "B"][(i + t) % 2])})
                })
                .collect();
            json!({"episode_id": format!("e{i}"), "question": "q?", "steps": steps})
        })
        .collect()
}

#[test]
fn compare_runs_writes_the_same_bytes_for_the_same_seed() {
    let tmp = tempfile::tempdir().unwrap();
    let (a, b) = (tmp.path().join("a"), tmp.path().join("b"));
    write_run(&a, &run_a());
    write_run(&b, &varied(20));
    let go = |name: &str, seed: &str| {
        let out = tmp.path().join(name);
        let (code, _, err) = compare(&[
            a.to_str().unwrap(),
            b.to_str().unwrap(),
            "--seed",
            seed,
            "--out",
            out.to_str().unwrap(),
        ]);
        assert_eq!(code, 0, "{err}");
        let mut files: Vec<(String, Vec<u8>)> = std::fs::read_dir(&out)
            .unwrap()
            .map(|e| {
                let p = e.unwrap().path();
                (
                    p.file_name().unwrap().to_string_lossy().into_owned(),
                    std::fs::read(&p).unwrap(),
                )
            })
            .collect();
        files.sort();
        files
    };
    let first = go("one", "5");
    let names: Vec<&str> = first.iter().map(|(n, _)| n.as_str()).collect();
    assert_eq!(
        names,
        [
            "coverage.svg",
            "episodes.csv",
            "report.md",
            "results.csv",
            "summary.json"
        ]
    );
    assert_eq!(first, go("two", "5"));
    let other = go("three", "6");
    let file = |fs: &[(String, Vec<u8>)], n: &str| fs.iter().find(|f| f.0 == n).unwrap().1.clone();
    assert_ne!(file(&first, "results.csv"), file(&other, "results.csv"));
    assert_eq!(file(&first, "episodes.csv"), file(&other, "episodes.csv"));
    // An existing output folder is refused and left alone.
    let (code, _, err) = compare(&[
        a.to_str().unwrap(),
        "--out",
        tmp.path().join("one").to_str().unwrap(),
    ]);
    assert_ne!(code, 0);
    assert!(err.contains("already exists"), "{err}");
}

#[test]
fn compare_runs_refuses_a_bad_run_folder_with_the_readers_errors() {
    let tmp = tempfile::tempdir().unwrap();
    let (good, bad) = (tmp.path().join("good"), tmp.path().join("bad"));
    write_run(&good, &run_a());
    let mut eps = run_b();
    eps[0]["steps"][1]["frontiers"][0]["image"] = json!("missing.png");
    eps[1]["steps"][0]["agent"] = json!([9, 0]);
    write_run(&bad, &eps);
    // A logit the JSON reader refuses by name.
    let e3 = bad.join("episodes").join("e3");
    std::fs::create_dir_all(&e3).unwrap();
    std::fs::write(
        e3.join("episode.json"),
        r#"{"episode_id": "e3", "question": "q?", "steps": [{"step": 0,
            "frontiers": [{"id": "A", "image": "a.png", "logit": NaN}]}]}"#,
    )
    .unwrap();
    let out = tmp.path().join("out");
    let (code, _, err) = compare(&[
        good.to_str().unwrap(),
        bad.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(code, 1, "{err}");
    for want in [
        "the run folder was refused: 3 problems found",
        "episodes/e1/episode.json: steps[1].frontiers[0].image: \"missing.png\" does not exist",
        "episodes/e2/episode.json: steps[0].agent: [9, 0] is outside the occupancy grid (4 rows × 4 cols)",
        "episodes/e3/episode.json: steps[0].frontiers[0].logit: must be a finite number, got NaN",
    ] {
        assert!(err.contains(want), "missing {want:?} in {err}");
    }
    assert!(!out.exists());
    // Not a run folder at all; --names of the wrong length.
    let (code, _, err) = compare(&[
        tmp.path().join("nope").to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_ne!(code, 0);
    assert!(err.contains("not a folder"), "{err}");
    let (code, _, err) = compare(&[
        good.to_str().unwrap(),
        "--names",
        "x,y",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_ne!(code, 0);
    assert!(
        err.contains("--names gives 2 names for 1 run folders"),
        "{err}"
    );
    let (code, _, err) = compare(&[
        good.to_str().unwrap(),
        "--reps",
        "0",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_ne!(code, 0);
    assert!(err.contains("--reps"), "{err}");
    assert!(!out.exists());
}

#[test]
fn a_run_with_no_usable_path_is_reported_not_a_crash() {
    let tmp = tempfile::tempdir().unwrap();
    let (a, none) = (tmp.path().join("a"), tmp.path().join("none"));
    write_run(&a, &run_a());
    write_run(
        &none,
        &[json!({"episode_id": "e1", "question": "q?", "steps": [
            {"step": 0, "occupancy": occ(4), "frontiers": keyed(), "chosen": "A"},
            {"step": 1, "occupancy": occ(5), "frontiers": keyed(), "chosen": "A"}]})],
    );
    let out = tmp.path().join("out");
    let (code, stdout, err) = compare(&[
        a.to_str().unwrap(),
        none.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "{err}");
    assert!(
        stdout.contains("note: none: no step of any episode logs `agent`"),
        "{stdout}"
    );
    let res = table(&out.join("results.csv"));
    let row = &res[&("none".to_string(), "all".to_string())];
    assert_eq!(
        (row["path_m_mean"].as_str(), row["curvature_deg"].as_str()),
        ("", "")
    );
    assert!(close(&row["switch_rate"], 0.0));
    let report = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(report.contains("## Runs without a usable path"), "{report}");
    assert!(report.contains("- none: no step of any episode logs `agent`, so the run has no path"));
    let summary: Value =
        serde_json::from_slice(&std::fs::read(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(
        summary["runs"][1]["rows"][0]["figures"]["path_m_mean"]["value"],
        Value::Null
    );
    assert_eq!(summary["runs"][1]["path_gaps"][0]["gap"], "no_agent");
}

// ---------------------------------------------------------------------------------------------
// compare-runs reading occupancy PNGs and image files in place.

/// A PNG of `w` × `h` pixels of `colour` type and bit `depth`, with `trns` as its tRNS chunk.
fn raw_png(
    (w, h): (u32, u32),
    (colour, depth): (png::ColorType, png::BitDepth),
    trns: Option<&[u8]>,
    data: &[u8],
) -> Vec<u8> {
    let mut out = Vec::new();
    let mut e = png::Encoder::new(&mut out, w, h);
    e.set_color(colour);
    e.set_depth(depth);
    if let Some(t) = trns {
        e.set_trns(t.to_vec());
    }
    let mut w = e.write_header().unwrap();
    w.write_image_data(data).unwrap();
    w.finish().unwrap();
    out
}

/// An 8-bit grey 4 × 4 PNG of these rows of pixels.
fn grey_png(rows: [[u8; 4]; 4]) -> Vec<u8> {
    let eight = (png::ColorType::Grayscale, png::BitDepth::Eight);
    raw_png((4, 4), eight, None, rows.as_flattened())
}

/// One episode `id` in `run` whose single step's grid is `maps/0.png` and whose frontier's
/// snapshot is `a.png`; the caller puts those files in place.
fn grid_episode(run: &Path, id: &str) -> PathBuf {
    let dir = run.join("episodes").join(id);
    std::fs::create_dir_all(dir.join("maps")).unwrap();
    let ep = json!({"episode_id": id, "question": "q?", "steps": [{"step": 0, "agent": [0, 0],
        "occupancy": {"image": "maps/0.png", "resolution_m": 0.5},
        "frontiers": [{"id": "A", "image": "a.png", "logit": 1.0, "key": 1}], "chosen": "A"}]});
    std::fs::write(dir.join("episode.json"), ep.to_string()).unwrap();
    dir
}

/// Grids and snapshots are read from the run folder as `import` resolves them: a link that
/// stays inside the run is followed, one that leaves it, a broken link, a folder or a FIFO in a
/// file's place is refused by name (the FIFO without waiting on it), and a grid PNG that is not
/// 8-bit grey, has a pixel other than 0, 127 or 255 or is cut short gets the decoder's words;
/// a 1-bit grey PNG (0 and 255 once expanded) is a grid.
#[cfg(unix)]
#[test]
fn compare_runs_reads_grids_and_links_in_place_as_import_resolves_them() {
    use std::os::unix::fs::symlink;
    let tmp = tempfile::tempdir().unwrap();
    let outside = tmp.path().join("outside");
    std::fs::create_dir_all(&outside).unwrap();
    std::fs::write(outside.join("grid.png"), grey_png([[255; 4]; 4])).unwrap();
    std::fs::write(outside.join("snap.png"), png([200, 10, 10])).unwrap();

    // A good run: step 0's grid and the snapshot are links inside the episode, step 1's grid
    // is named through `./`; 8 + 12 of the 16 cells are known.
    let good = tmp.path().join("good");
    let dir = grid_episode(&good, "e1");
    std::fs::write(
        good.join("run.json"),
        r#"{"format": "ptp-run", "version": 1}"#,
    )
    .unwrap();
    std::fs::create_dir_all(dir.join("store")).unwrap();
    std::fs::write(dir.join("store/a.png"), png([200, 10, 10])).unwrap();
    symlink("store/a.png", dir.join("a.png")).unwrap();
    std::fs::write(dir.join("store/0.png"), grey_png([[255, 0, 127, 127]; 4])).unwrap();
    symlink("../store/0.png", dir.join("maps/0.png")).unwrap();
    std::fs::write(dir.join("maps/1.png"), grey_png([[255, 0, 255, 127]; 4])).unwrap();
    let mut ep: Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("episode.json")).unwrap()).unwrap();
    let mut second = ep["steps"][0].clone();
    second["step"] = json!(1);
    second["agent"] = json!([1, 1]);
    second["occupancy"]["image"] = json!("./maps/1.png");
    ep["steps"].as_array_mut().unwrap().push(second);
    std::fs::write(dir.join("episode.json"), ep.to_string()).unwrap();
    let out = tmp.path().join("out-good");
    let (code, _, err) = compare(&[good.to_str().unwrap(), "--out", out.to_str().unwrap()]);
    assert_eq!(code, 0, "{err}");
    let rows = table(&out.join("episodes.csv"));
    let row = &rows[&("good".to_string(), "e1".to_string())];
    // Coverage 8 then 12 cells of 0.25 m²: 2 m² then 3 m², AUC the sum over the two steps.
    assert!(close(&row["coverage_at_budget"], 3.0), "{row:?}");
    assert!(close(&row["coverage_auc"], 2.5), "{row:?}");

    // A bad run: one episode per problem.
    let bad = tmp.path().join("bad");
    std::fs::create_dir_all(&bad).unwrap();
    std::fs::write(
        bad.join("run.json"),
        r#"{"format": "ptp-run", "version": 1}"#,
    )
    .unwrap();
    let snap = |d: &Path| std::fs::write(d.join("a.png"), png([200, 10, 10])).unwrap();
    let grid = |d: &Path, bytes: &[u8]| std::fs::write(d.join("maps/0.png"), bytes).unwrap();
    let d = grid_episode(&bad, "e1");
    snap(&d);
    symlink(outside.join("grid.png"), d.join("maps/0.png")).unwrap();
    let d = grid_episode(&bad, "e2");
    grid(&d, &grey_png([[255; 4]; 4]));
    symlink(outside.join("snap.png"), d.join("a.png")).unwrap();
    let d = grid_episode(&bad, "e3");
    snap(&d);
    let fifo = Command::new("mkfifo")
        .arg(d.join("maps/0.png"))
        .status()
        .unwrap();
    assert!(fifo.success());
    let d = grid_episode(&bad, "e4");
    snap(&d);
    grid(
        &d,
        &crate::helpers::encoded(
            &image::RgbImage::from_pixel(4, 4, image::Rgb([255, 255, 255])),
            image::ImageFormat::Png,
        ),
    );
    let d = grid_episode(&bad, "e5");
    snap(&d);
    let mut pixels = [[255; 4]; 4];
    pixels[2][1] = 37;
    grid(&d, &grey_png(pixels));
    let d = grid_episode(&bad, "e6");
    snap(&d);
    symlink("nothing.png", d.join("maps/0.png")).unwrap();
    let d = grid_episode(&bad, "e7");
    snap(&d);
    std::fs::create_dir_all(d.join("maps/0.png")).unwrap();
    let d = grid_episode(&bad, "e8");
    snap(&d);
    let whole = grey_png([[255; 4]; 4]);
    grid(&d, &whole[..whole.len() - 20]);
    let d = grid_episode(&bad, "e9");
    snap(&d);
    // 1-bit grey, each row one byte: 1011 → 255, 0, 255, 255.
    let one_bit = (png::ColorType::Grayscale, png::BitDepth::One);
    grid(&d, &raw_png((4, 4), one_bit, None, &[0b1011_0000; 4]));
    let d = grid_episode(&bad, "e10");
    snap(&d);
    let eight = (png::ColorType::Grayscale, png::BitDepth::Eight);
    grid(&d, &raw_png((4, 4), eight, Some(&[0, 0]), &[255; 16]));

    let out = tmp.path().join("out-bad");
    let (code, _, err) = compare(&[bad.to_str().unwrap(), "--out", out.to_str().unwrap()]);
    assert_eq!(code, 1, "{err}");
    let grid_at = "steps[0].occupancy.image";
    let want = [
        "the run folder was refused: 9 problems found".to_string(),
        format!(
            "episodes/e1/episode.json: {grid_at}: \"maps/0.png\" leads outside the run folder through a link"
        ),
        format!(
            "episodes/e10/episode.json: {grid_at}: \"maps/0.png\": must be an 8-bit greyscale PNG, got La8"
        ),
        "episodes/e2/episode.json: steps[0].frontiers[0].image: \"a.png\" leads outside the run folder through a link".to_string(),
        format!("episodes/e3/episode.json: {grid_at}: \"maps/0.png\" is not a file"),
        format!(
            "episodes/e4/episode.json: {grid_at}: \"maps/0.png\": must be an 8-bit greyscale PNG, got Rgb8"
        ),
        format!(
            "episodes/e5/episode.json: {grid_at}: \"maps/0.png\": pixel (row 2, col 1) has grey value 37; use 255 free, 0 occupied, 127 unknown"
        ),
        format!("episodes/e6/episode.json: {grid_at}: \"maps/0.png\" is a broken link"),
        format!("episodes/e7/episode.json: {grid_at}: \"maps/0.png\" is not a file"),
        format!("episodes/e8/episode.json: {grid_at}: \"maps/0.png\": cannot decode PNG: "),
    ];
    for w in &want {
        assert!(err.contains(w.as_str()), "missing {w:?} in {err}");
    }
    assert!(!err.contains("episodes/e9/"), "{err}");
    assert!(!out.exists());
}
