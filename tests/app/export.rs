//! `export` (docs: export folder): policies row by row on a hand-built label set, argmax
//! exclusion with ties, the artifact read back and fed to `prune`, atomic failure.
//!
//! Also holds the hand-built store the labels CSV and agreement tests share.

use crate::helpers::{TestData, bin, fresh_data};
use ptp_calib::calib::ecdf::Ecdf;
use ptp_calib::calib::policy::{Label, Policy};
use ptp_calib::export::{self, ExportError};
use std::collections::HashMap;
use std::io::Write;
use std::path::Path;
use std::process::{Command, Stdio};

/// A small store built row by row.
pub struct Fx {
    pub t: TestData,
    pub people: HashMap<String, i64>,
    /// (episode id, step, letter) → frontier id.
    pub frontiers: HashMap<(String, i64, String), i64>,
    /// (episode id, step) → step id.
    pub steps: HashMap<(String, i64), i64>,
}

/// One episode: id, category, and per step the frontiers' scores (letters A, B, ... in order).
pub type EpisodeSpec<'a> = (&'a str, Option<&'a str>, Vec<Vec<f64>>);

pub async fn build_store(episodes: &[EpisodeSpec<'_>], people: &[(&str, &str)]) -> Fx {
    let t = fresh_data().await;
    let pool = &t.store;
    pool.raw_execute("INSERT INTO images (sha256, mime, width, height, size_bytes) VALUES ('00aa', 'image/png', 1, 1, 1)", ())
        .await
        .unwrap();
    let run: i64 = pool.raw_scalar("INSERT INTO runs (name, run_json_sha256, imported_at_ms) VALUES ('run-1', '', 0) RETURNING id", ())
        .await
        .unwrap();
    let mut fx = Fx {
        people: HashMap::new(),
        frontiers: HashMap::new(),
        steps: HashMap::new(),
        t,
    };
    for (name, role) in people {
        let id: i64 = fx.t.store.raw_scalar("INSERT INTO annotators (name, role, token_sha256, created_at_ms) VALUES (?, ?, ?, 0) RETURNING id", (name, role, format!("tok-{name}")))
            .await
            .unwrap();
        fx.people.insert(name.to_string(), id);
    }
    for (ep, category, steps) in episodes {
        let eid: i64 = fx.t.store.raw_scalar("INSERT INTO episodes (run_id, episode_id, question, category, content_sha256) VALUES (?, ?, 'Where is the sink?', ?, '') RETURNING id", (run, ep, category))
            .await
            .unwrap();
        for (k, scores) in steps.iter().enumerate() {
            let sid: i64 =
                fx.t.store
                    .raw_scalar(
                        "INSERT INTO steps (episode_id, step) VALUES (?, ?) RETURNING id",
                        (eid, k as i64),
                    )
                    .await
                    .unwrap();
            fx.steps.insert((ep.to_string(), k as i64), sid);
            for (i, s) in scores.iter().enumerate() {
                let letter = ((b'A' + i as u8) as char).to_string();
                let fid: i64 = fx.t.store.raw_scalar("INSERT INTO frontiers (step_id, position, letter, image_sha256, confidence, score) VALUES (?, ?, ?, '00aa', ?, ?) RETURNING id", (sid, i as i64, &letter, s, s))
                    .await
                    .unwrap();
                fx.frontiers.insert((ep.to_string(), k as i64, letter), fid);
            }
        }
    }
    fx
}

impl Fx {
    pub fn fid(&self, ep: &str, step: i64, letter: &str) -> i64 {
        self.frontiers[&(ep.to_string(), step, letter.to_string())]
    }

    pub async fn label(&self, ep: &str, step: i64, letter: &str, who: &str, label: &str) {
        self.t.store.raw_execute("INSERT INTO labels (frontier_id, annotator_id, label, updated_at_ms) VALUES (?, ?, ?, 0)", (self.fid(ep, step, letter), self.people[who], label))
            .await
            .unwrap();
    }

    pub async fn flag(&self, ep: &str, step: i64, who: &str) {
        self.t.store.raw_execute("INSERT INTO flags (step_id, annotator_id, reason, created_at_ms) VALUES (?, ?, 'blurry', 0)", (self.steps[&(ep.to_string(), step)], self.people[who]))
            .await
            .unwrap();
    }

    pub fn data_dir(&self) -> &Path {
        self.t.data.root()
    }
}

/// The hand-built label set where `both`, `either` and `adjudicated` give different pools.
///
/// | frontier   | s    | ana     | ben     | judy (adjudicator) |
/// |------------|------|---------|---------|--------------------|
/// | ep-a/0/A   | 1.0  | bad     | bad     |                    |
/// | ep-a/0/B   | 1.0  | bad     | not_bad | bad                |
/// | ep-a/0/C   | 0.5  | bad     | bad     |                    |
/// | ep-a/0/D   | 0.3  | bad     | not_bad | not_bad            |
/// | ep-a/0/E   | 0.2  | not_bad | bad     | bad                |
/// | ep-a/0/F   | 0.1  | bad     | —       |                    |
/// | ep-b/0/A   | 1.0  | not_bad | not_bad |                    |
/// | ep-b/0/B   | 0.6  | bad     | bad     |                    |
/// | ep-b/0/C   | 0.4  | not_bad | not_bad |                    |
/// | ep-b/1/A,B | 1, .25 | bad   | bad     | (step flagged)     |
pub async fn policy_store() -> Fx {
    let fx = build_store(
        &[
            (
                "ep-a",
                Some("kitchen"),
                vec![vec![1.0, 1.0, 0.5, 0.3, 0.2, 0.1]],
            ),
            (
                "ep-b",
                Some("Hall / stairs"),
                vec![vec![1.0, 0.6, 0.4], vec![1.0, 0.25]],
            ),
        ],
        &[
            ("ana", "annotator"),
            ("ben", "annotator"),
            ("judy", "adjudicator"),
        ],
    )
    .await;
    for (l, a, b) in [
        ("A", "bad", Some("bad")),
        ("B", "bad", Some("not_bad")),
        ("C", "bad", Some("bad")),
        ("D", "bad", Some("not_bad")),
        ("E", "not_bad", Some("bad")),
        ("F", "bad", None),
    ] {
        fx.label("ep-a", 0, l, "ana", a).await;
        if let Some(b) = b {
            fx.label("ep-a", 0, l, "ben", b).await;
        }
    }
    for (l, v) in [("A", "not_bad"), ("B", "bad"), ("C", "not_bad")] {
        fx.label("ep-b", 0, l, "ana", v).await;
        fx.label("ep-b", 0, l, "ben", v).await;
    }
    for l in ["A", "B"] {
        fx.label("ep-b", 1, l, "ana", "bad").await;
        fx.label("ep-b", 1, l, "ben", "bad").await;
    }
    fx.flag("ep-b", 1, "ben").await;
    let judy = fx.people["judy"];
    for (l, v) in [("B", Label::Bad), ("D", Label::NotBad), ("E", Label::Bad)] {
        assert!(
            fx.t.store
                .decide(judy, fx.fid("ep-a", 0, l), v, Some("looked twice"))
                .await
                .unwrap()
        );
    }
    fx
}

fn read(path: &Path) -> String {
    std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

fn run_bin(args: &[&str], data: &Path) -> (i32, String, String) {
    let out = Command::new(bin())
        .arg("--data")
        .arg(data)
        .args(args)
        .output()
        .unwrap();
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8(out.stdout).unwrap(),
        String::from_utf8(out.stderr).unwrap(),
    )
}

#[tokio::test]
async fn policies_give_different_pools_row_by_row() {
    let fx = policy_store().await;
    let base = tempfile::tempdir().unwrap();
    let header = "episode_id,step,frontier,score,category\n";
    let ex_header = "episode_id,step,frontier,score,category,reason\n";
    let cases = [
        (
            Policy::Both,
            "ep-a,0,C,0.5,kitchen\nep-b,0,B,0.6,Hall / stairs\n",
            "ep-a,0,A,1,kitchen,argmax (s = 1)\n",
            (8, 3),
        ),
        (
            Policy::Either,
            "ep-a,0,C,0.5,kitchen\nep-a,0,D,0.3,kitchen\nep-a,0,E,0.2,kitchen\nep-a,0,F,0.1,kitchen\nep-b,0,B,0.6,Hall / stairs\n",
            // Both argmax frontiers of ep-a/0 (a tie at s = 1) are excluded.
            "ep-a,0,A,1,kitchen,argmax (s = 1)\nep-a,0,B,1,kitchen,argmax (s = 1)\n",
            (9, 7),
        ),
        (
            Policy::Adjudicated,
            "ep-a,0,C,0.5,kitchen\nep-a,0,E,0.2,kitchen\nep-b,0,B,0.6,Hall / stairs\n",
            "ep-a,0,A,1,kitchen,argmax (s = 1)\nep-a,0,B,1,kitchen,argmax (s = 1)\n",
            (8, 5),
        ),
    ];
    for (policy, pool_rows, excluded_rows, (labelled, bad)) in cases {
        let out = base.path().join(policy.as_str());
        let m = export::export(&fx.t.store, policy, &out, false)
            .await
            .unwrap();
        assert_eq!(
            read(&out.join("pool.csv")),
            format!("{header}{pool_rows}"),
            "{policy:?}"
        );
        assert_eq!(
            read(&out.join("excluded.csv")),
            format!("{ex_header}{excluded_rows}"),
            "{policy:?}"
        );
        assert_eq!((m.labelled_frontiers, m.bad), (labelled, bad), "{policy:?}");
        assert_eq!(m.n, pool_rows.lines().count());
        assert_eq!(m.excluded_argmax, excluded_rows.lines().count());
        assert_eq!(
            m.flagged_steps, 1,
            "the flagged step is left out and counted"
        );
        assert_eq!(m.steps, 3);

        let (ecdf, artifact) = Ecdf::from_artifact_json(&read(&out.join("ecdf.json"))).unwrap();
        let mut expected: Vec<f64> = pool_rows
            .lines()
            .map(|l| l.split(',').nth(3).unwrap().parse().unwrap())
            .collect();
        expected.sort_by(f64::total_cmp);
        assert_eq!(ecdf.scores(), expected.as_slice());
        let src = &artifact.source;
        assert_eq!(src["policy"], policy.as_str());
        assert_eq!(src["runs"], serde_json::json!(["run-1"]));
        assert_eq!(src["labelled_frontiers"], labelled);
        assert_eq!(src["bad"], bad);
        assert_eq!(src["excluded_argmax"], m.excluded_argmax);
        assert_eq!(src["flagged_steps"], 1);
        assert_eq!(src["category"], serde_json::Value::Null);
        assert_eq!(
            src["tool"],
            format!("ptp-calib {}", env!("CARGO_PKG_VERSION"))
        );
        assert!(src["created_at"].as_str().unwrap().ends_with('Z'));
        assert_eq!(src["labels_sha256"].as_str().unwrap().len(), 64);

        let manifest: serde_json::Value =
            serde_json::from_str(&read(&out.join("manifest.json"))).unwrap();
        assert_eq!(manifest["n"], m.n);
        assert_eq!(manifest["flagged_steps"], 1);
        assert_eq!(manifest["labels_sha256"], src["labels_sha256"]);
        let mut files: Vec<String> = std::fs::read_dir(&out)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        files.sort();
        assert_eq!(
            files,
            [
                "ecdf.json",
                "ecdf.svg",
                "excluded.csv",
                "manifest.json",
                "pool.csv"
            ]
        );
    }
    // Nothing but the three exports was left in the folder (no temporary siblings).
    assert_eq!(std::fs::read_dir(base.path()).unwrap().count(), 3);
}

#[tokio::test]
async fn labels_sha256_covers_exactly_the_labels_used() {
    let fx = policy_store().await;
    let steps = fx.t.store.load_dataset().await.unwrap();
    let both = export::annotator_labels_sha256(&steps, Policy::Both);
    let adj = export::annotator_labels_sha256(&steps, Policy::Adjudicated);
    assert_ne!(
        both, adj,
        "adjudications are part of the adjudicated labels"
    );
    // The flagged step's labels are not used: changing one leaves the hash alone.
    fx.t.store
        .raw_execute(
            "UPDATE labels SET label = 'not_bad' WHERE frontier_id = ?",
            (fx.fid("ep-b", 1, "B"),),
        )
        .await
        .unwrap();
    let again = fx.t.store.load_dataset().await.unwrap();
    assert_eq!(export::annotator_labels_sha256(&again, Policy::Both), both);
    // Under `both`, F (one label only) is not labelled: not part of the hash. Under `either` it is.
    fx.t.store
        .raw_execute(
            "UPDATE labels SET label = 'not_bad' WHERE frontier_id = ?",
            (fx.fid("ep-a", 0, "F"),),
        )
        .await
        .unwrap();
    let again2 = fx.t.store.load_dataset().await.unwrap();
    assert_eq!(export::annotator_labels_sha256(&again2, Policy::Both), both);
    assert_ne!(
        export::annotator_labels_sha256(&again2, Policy::Either),
        export::annotator_labels_sha256(&steps, Policy::Either)
    );
    // A used label changes it.
    fx.t.store
        .raw_execute(
            "UPDATE labels SET label = 'not_bad' WHERE frontier_id = ?",
            (fx.fid("ep-a", 0, "C"),),
        )
        .await
        .unwrap();
    let again3 = fx.t.store.load_dataset().await.unwrap();
    assert_ne!(export::annotator_labels_sha256(&again3, Policy::Both), both);

    // The documented serialisation, by hand, for `both`: every label of every frontier with
    // two or more labels in an unflagged step, sorted; F and the flagged step are left out.
    let canonical = "episode_id,step,frontier,annotator,label\n\
        ep-a,0,A,ana,bad\nep-a,0,A,ben,bad\nep-a,0,B,ana,bad\nep-a,0,B,ben,not_bad\n\
        ep-a,0,C,ana,bad\nep-a,0,C,ben,bad\nep-a,0,D,ana,bad\nep-a,0,D,ben,not_bad\n\
        ep-a,0,E,ana,not_bad\nep-a,0,E,ben,bad\n\
        ep-b,0,A,ana,not_bad\nep-b,0,A,ben,not_bad\nep-b,0,B,ana,bad\nep-b,0,B,ben,bad\n\
        ep-b,0,C,ana,not_bad\nep-b,0,C,ben,not_bad\n";
    use sha2::Digest;
    assert_eq!(
        both,
        hex::encode(sha2::Sha256::digest(canonical.as_bytes()))
    );
}

#[tokio::test]
async fn by_category_writes_one_artifact_per_category_with_scores() {
    let fx = policy_store().await;
    let base = tempfile::tempdir().unwrap();
    let out = base.path().join("cat");
    let m = export::export(&fx.t.store, Policy::Either, &out, true)
        .await
        .unwrap();
    let files: Vec<(&str, &str, usize)> = m
        .categories
        .iter()
        .map(|c| (c.category.as_str(), c.file.as_str(), c.n))
        .collect();
    assert_eq!(
        files,
        vec![
            ("Hall / stairs", "ecdf-hall-stairs.json", 1),
            ("kitchen", "ecdf-kitchen.json", 4)
        ]
    );
    let (k, art) = Ecdf::from_artifact_json(&read(&out.join("ecdf-kitchen.json"))).unwrap();
    assert_eq!(k.scores(), &[0.1, 0.2, 0.3, 0.5]);
    assert_eq!(art.source["category"], "kitchen");
    assert_eq!(art.source["excluded_argmax"], 2);
    let (h, art) = Ecdf::from_artifact_json(&read(&out.join("ecdf-hall-stairs.json"))).unwrap();
    assert_eq!(h.scores(), &[0.6]);
    assert_eq!(art.source["flagged_steps"], 1);
    assert_eq!(m.uncategorised_scores, 0);
}

#[tokio::test]
async fn svg_has_title_with_n_and_policy_and_the_dkw_band() {
    let fx = policy_store().await;
    let base = tempfile::tempdir().unwrap();
    let out = base.path().join("svg");
    export::export(&fx.t.store, Policy::Either, &out, false)
        .await
        .unwrap();
    let svg = read(&out.join("ecdf.svg"));
    assert!(svg.starts_with("<svg"), "{}", &svg[..100]);
    assert!(svg.contains("<text"), "labels are drawn as SVG text");
    assert!(svg.contains("policy either, N = 5"), "title");
    let eps = ptp_calib::calib::ecdf::dkw_epsilon(5);
    assert!(svg.contains(&format!("ε = {eps:.4}")), "band legend");
    assert!(svg.contains("<polygon"), "the band is a filled polygon");
    assert!(svg.contains("<polyline"), "the ECDF is a line");
}

#[tokio::test]
async fn exported_artifact_fed_to_prune_gives_the_formula_p_values() {
    let fx = policy_store().await;
    let base = tempfile::tempdir().unwrap();
    let out = base.path().join("either");
    // Through the binary, as a user runs it.
    let (code, stdout, stderr) = run_bin(
        &[
            "export",
            "--policy",
            "either",
            "--out",
            out.to_str().unwrap(),
            "--json",
        ],
        fx.data_dir(),
    );
    assert_eq!(code, 0, "{stderr}");
    let manifest: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    assert_eq!(manifest["n"], 5);
    let ecdf_path = out.join("ecdf.json");
    let (ecdf, _) = Ecdf::from_artifact_json(&read(&ecdf_path)).unwrap();
    assert_eq!(ecdf.scores(), &[0.1, 0.2, 0.3, 0.5, 0.6]);

    // Confidences with exact binary ratios: scores 1, 0.5, 0.25, 0.125, 0.875.
    let line = r#"{"step": 1, "frontiers": [{"id": "A", "confidence": 0.5, "distance_m": 1}, {"id": "B", "confidence": 0.25, "distance_m": 2}, {"id": "C", "confidence": 0.125, "distance_m": 3}, {"id": "D", "confidence": 0.0625, "distance_m": 4}, {"id": "E", "confidence": 0.4375, "distance_m": 5}]}"#;
    let mut child = Command::new(bin())
        .args(["prune", "--ecdf"])
        .arg(&ecdf_path)
        .args(["--alpha", "0.5"])
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    child
        .stdin
        .take()
        .unwrap()
        .write_all(format!("{line}\n").as_bytes())
        .unwrap();
    let outp = child.wait_with_output().unwrap();
    assert!(
        outp.status.success(),
        "{}",
        String::from_utf8_lossy(&outp.stderr)
    );
    let answer: serde_json::Value =
        serde_json::from_str(String::from_utf8(outp.stdout).unwrap().trim()).unwrap();
    let scores: Vec<f64> = answer["scores"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    let p: Vec<f64> = answer["p_values"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    // p = (1 + #{s_n > s}) / (1 + N), N = 5, counted from the artifact read back.
    let n = ecdf.n() as f64;
    for (s, p) in scores.iter().zip(&p) {
        let greater = ecdf.scores().iter().filter(|v| **v > *s).count() as f64;
        assert_eq!(*p, (1.0 + greater) / (1.0 + n), "s = {s}");
    }
    // And by hand: s = 1 → 1/6; 0.5 → 2/6; 0.25 → 4/6; 0.125 → 5/6; 0.875 → 1/6.
    assert_eq!(
        p,
        vec![1.0 / 6.0, 2.0 / 6.0, 4.0 / 6.0, 5.0 / 6.0, 1.0 / 6.0]
    );
}

#[tokio::test]
async fn failed_exports_leave_no_folder() {
    let fx = policy_store().await;
    let base = tempfile::tempdir().unwrap();

    // An empty pool: a store whose labels are all not bad.
    let empty = build_store(
        &[("ep", None, vec![vec![1.0, 0.5]])],
        &[("ana", "annotator"), ("ben", "annotator")],
    )
    .await;
    for l in ["A", "B"] {
        empty.label("ep", 0, l, "ana", "not_bad").await;
        empty.label("ep", 0, l, "ben", "not_bad").await;
    }
    let out = base.path().join("empty");
    let err = export::export(&empty.t.store, Policy::Both, &out, false)
        .await
        .unwrap_err();
    assert!(
        matches!(
            err,
            ExportError::EmptyPool {
                labelled: 2,
                bad: 0,
                ..
            }
        ),
        "{err}"
    );
    assert!(err.to_string().contains("empty"), "{err}");
    assert!(!out.exists());
    // Through the binary too: non-zero exit, a message, no folder.
    let (code, _, stderr) = run_bin(
        &["export", "--out", out.to_str().unwrap()],
        empty.data_dir(),
    );
    assert_ne!(code, 0);
    assert!(
        stderr.contains("pool under policy both is empty"),
        "{stderr}"
    );
    assert!(!out.exists());

    // Only argmax frontiers are bad: also an empty pool, with the exclusion counted.
    let only_top = build_store(
        &[("ep", None, vec![vec![1.0, 1.0, 0.5]])],
        &[("ana", "annotator"), ("ben", "annotator")],
    )
    .await;
    for (l, v) in [("A", "bad"), ("B", "bad"), ("C", "not_bad")] {
        only_top.label("ep", 0, l, "ana", v).await;
        only_top.label("ep", 0, l, "ben", v).await;
    }
    let err = export::export(&only_top.t.store, Policy::Both, &out, false)
        .await
        .unwrap_err();
    assert!(
        matches!(
            err,
            ExportError::EmptyPool {
                bad: 2,
                excluded: 2,
                ..
            }
        ),
        "{err}"
    );
    assert!(!out.exists());

    // An unwritable place: the parent "folder" is a file.
    let file = base.path().join("not-a-folder");
    std::fs::write(&file, "x").unwrap();
    let out = file.join("exp");
    let err = export::export(&fx.t.store, Policy::Both, &out, false)
        .await
        .unwrap_err();
    assert!(matches!(err, ExportError::Write(_)), "{err}");
    assert!(!out.exists());

    // An existing folder is refused and left as it was.
    let existing = base.path().join("existing");
    std::fs::create_dir(&existing).unwrap();
    std::fs::write(existing.join("keep.txt"), "mine").unwrap();
    let err = export::export(&fx.t.store, Policy::Both, &existing, false)
        .await
        .unwrap_err();
    assert!(matches!(err, ExportError::Exists(_)), "{err}");
    assert_eq!(read(&existing.join("keep.txt")), "mine");
    assert_eq!(std::fs::read_dir(&existing).unwrap().count(), 1);

    // A write that fails half-way (the second file cannot be created) removes what was written.
    let steps = fx.t.store.load_dataset().await.unwrap();
    let mut built =
        export::build(&steps, Policy::Both, false, "2026-01-01T00:00:00Z", "t").unwrap();
    built
        .files
        .insert(1, ("no-such-dir/x.json".into(), b"{}".to_vec()));
    let out = base.path().join("half");
    let err = export::write_files(&built.files, &out).unwrap_err();
    assert!(err.to_string().contains("x.json"), "{err}");
    assert!(!out.exists());

    let mut left: Vec<String> = std::fs::read_dir(base.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    left.sort();
    assert_eq!(
        left,
        ["existing", "not-a-folder"],
        "no partial folder anywhere"
    );
}

#[tokio::test]
async fn build_is_deterministic_for_the_same_inputs() {
    let fx = policy_store().await;
    let steps = fx.t.store.load_dataset().await.unwrap();
    let a = export::build(
        &steps,
        Policy::Adjudicated,
        true,
        "2026-01-01T00:00:00Z",
        "t",
    )
    .unwrap();
    let b = export::build(
        &steps,
        Policy::Adjudicated,
        true,
        "2026-01-01T00:00:00Z",
        "t",
    )
    .unwrap();
    assert_eq!(a.files, b.files);
    assert_eq!(a.manifest.precision.n, 3);
    assert_eq!(
        a.manifest.precision.more_needed,
        ptp_calib::calib::ecdf::dkw_n_for(0.02) - 3
    );
}

#[tokio::test]
async fn precision_under_a_policy() {
    let fx = policy_store().await;
    let p = export::store_precision(&fx.t.store, Policy::Either, 0.02)
        .await
        .unwrap();
    assert_eq!(p.n, 5);
    assert_eq!(p.epsilon, Some(ptp_calib::calib::ecdf::dkw_epsilon(5)));
    assert!((p.epsilon.unwrap() - 0.6074).abs() < 1e-4);
    assert_eq!(p.n_needed, 4612);
    assert_eq!(p.more_needed, 4607);
    // Two unflagged steps carry labels: 2.5 pooled scores per step → 1843 more steps.
    assert_eq!(p.pool_per_step, Some(2.5));
    assert_eq!(p.more_steps, Some(1843));
    assert!(
        export::store_precision(&fx.t.store, Policy::Either, 0.0)
            .await
            .is_err()
    );
}
