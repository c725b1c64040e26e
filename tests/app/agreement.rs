//! `agreement --json` on the hand-built store and a synthetic one, and adjudication: the queue,
//! the adjudicator's view, decisions with history, the CSV export.

use crate::export::policy_store;
use crate::helpers::{bin, fresh_data};
use ptp_calib::calib::agreement::{AgreementOptions, agreement};
use ptp_calib::calib::policy::Label;
use ptp_calib::store::adjudication::{self, AdjudicationError, Decision};
use ptp_calib::store::synth;
use serde_json::json;
use std::process::Command;

fn agreement_json(data: &std::path::Path, extra: &[&str]) -> serde_json::Value {
    let out = Command::new(bin())
        .arg("--data")
        .arg(data)
        .args(["agreement", "--json"])
        .args(extra)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

#[tokio::test]
async fn agreement_json_on_the_hand_built_store() {
    let fx = policy_store().await;
    let v = agreement_json(fx.data_dir(), &[]);
    // Shared items (ana first): ep-a/0 A bb, B bn, C bb, D bn, E nb (F: ana only) and
    // ep-b/0 A nn, B bb, C nn; ep-b/1 is flagged and left out.
    assert_eq!(v["annotators"], json!(["ana", "ben"]));
    assert_eq!(v["items"], 8);
    assert_eq!(v["steps"], 2);
    assert_eq!(v["flagged_steps"], 1);
    assert_eq!(
        v["confusion"],
        json!({"bad_bad": 3, "bad_not_bad": 2, "not_bad_bad": 1, "not_bad_not_bad": 2})
    );
    // p_o = 5/8; ana bad 5/8, ben bad 4/8 → p_e = (5·4 + 3·4) / 64 = 1/2 → κ = 1/4.
    assert_eq!(v["percent_agreement"], 0.625);
    assert_eq!(v["cohen_kappa"], 0.25);
    assert_eq!(v["cohen_kappa_reason"], serde_json::Value::Null);
    assert_eq!(v["prevalence_bad"], 9.0 / 16.0);
    // α: 8 units of 2 values, 3 disagreeing (6 off-diagonal coincidences), n_bad = 9,
    // n_not = 7 → 1 − 15 · 6 / (256 − 81 − 49).
    let alpha = v["krippendorff_alpha"].as_f64().unwrap();
    assert!((alpha - (1.0 - 90.0 / 126.0)).abs() < 1e-12, "{alpha}");
    let ci = v["cohen_kappa_ci95"].as_array().unwrap();
    assert!(ci[0].as_f64().unwrap() <= ci[1].as_f64().unwrap());
    assert_eq!(v["bootstrap"]["resamples"], 1000);
    assert_eq!(v["pairs"].as_array().unwrap().len(), 1);
    assert_eq!(v["pairs"][0]["a"], "ana");
    assert_eq!(v["pairs"][0]["items"], 8);
    assert_eq!(v["pairs"][0]["cohen_kappa"], 0.25);
    // kitchen: bb 2, bn 2, nb 1 → p_o = 2/5, p_e = (4·3 + 1·2)/25 → κ = (10 − 14) / 11.
    let k = &v["by_category"]["kitchen"];
    assert_eq!(k["items"], 5);
    assert!((k["cohen_kappa"].as_f64().unwrap() + 4.0 / 11.0).abs() < 1e-12);
    assert_eq!(v["by_category"]["Hall / stairs"]["cohen_kappa"], 1.0);

    // The same seed gives the same report; no resamples, no interval.
    assert_eq!(agreement_json(fx.data_dir(), &[]), v);
    let none = agreement_json(fx.data_dir(), &["--bootstrap", "0"]);
    assert_eq!(none["cohen_kappa_ci95"], serde_json::Value::Null);

    // The table form names the pair and the figures.
    let out = Command::new(bin())
        .arg("--data")
        .arg(fx.data_dir())
        .arg("agreement")
        .output()
        .unwrap();
    let table = String::from_utf8(out.stdout).unwrap();
    assert!(table.contains("ana × ben"), "{table}");
    assert!(table.contains("Cohen's kappa   0.250"), "{table}");
    assert!(table.contains("prevalence bad  0.562"), "{table}");
}

#[tokio::test]
async fn agreement_on_a_synthetic_store() {
    let t = fresh_data().await;
    synth::generate(
        &t.data,
        &synth::SynthSpec {
            steps: 400,
            frontiers_per_step: 6,
            disagreement: 0.1,
            ..Default::default()
        },
    )
    .await
    .unwrap();
    let steps = t.store.load_dataset().await.unwrap();
    let r = agreement(&steps, &AgreementOptions::default());
    assert_eq!(r.items, 2400);
    assert_eq!(r.steps, 400);
    let pa = r.percent_agreement.unwrap();
    assert!((pa - 0.9).abs() < 0.03, "{pa}");
    let [lo, hi] = r.cohen_kappa_ci95.unwrap();
    let k = r.cohen_kappa.unwrap();
    assert!(lo < k && k < hi && hi - lo < 0.1, "{lo} {k} {hi}");
    // With two annotators and no missing labels α is close to κ.
    assert!((r.krippendorff_alpha.unwrap() - k).abs() < 0.01);
    assert_eq!(r.by_category.len(), 7);
    let per_cat: u64 = r.by_category.values().map(|c| c.items).sum();
    assert_eq!(per_cat, 2400);
}

#[tokio::test]
async fn adjudication_queue_view_and_decisions() {
    let fx = policy_store().await;
    let pool = &fx.t.store;
    let judy = fx.people["judy"];
    // policy_store decided every dispute of ep-a/0; ep-b/0 has none; ep-b/1 is flagged.
    assert!(pool.adjudication_queue(false, 2).await.unwrap().is_empty());
    // ben never labelled ep-a/0's F: the step is finished by ana alone, so it is adjudicated
    // only where a step needs one annotator; needing two, its labels are shown to no one yet.
    assert!(pool.adjudication_queue(true, 2).await.unwrap().is_empty());
    let all = pool.adjudication_queue(true, 1).await.unwrap();
    assert_eq!(all.len(), 1);
    assert_eq!(
        (
            all[0].episode_id.as_str(),
            all[0].step,
            all[0].disputed,
            all[0].decided
        ),
        ("ep-a", 0, 3, 3)
    );

    // New disputes: one in ep-b/0, one in the flagged step (which stays out of the queue).
    for (step, letter) in [(0, "C"), (1, "B")] {
        pool.raw_execute("UPDATE labels SET label = CASE label WHEN 'bad' THEN 'not_bad' ELSE 'bad' END WHERE frontier_id = ? AND annotator_id = ?", (fx.fid("ep-b", step, letter), fx.people["ben"]))
            .await
            .unwrap();
    }
    let q = pool.adjudication_queue(false, 2).await.unwrap();
    assert_eq!(q.len(), 1);
    assert_eq!((q[0].episode_id.as_str(), q[0].step), ("ep-b", 0));
    assert_eq!((q[0].disputed, q[0].decided), (1, 0));
    assert_eq!(q[0].question, "Where is the sink?");

    // The view: names side by side, labels aligned with them, no scores.
    let v = pool.adjudication_view(q[0].step_id).await.unwrap().unwrap();
    assert_eq!(v.annotators, vec!["ana", "ben"]);
    let letters: Vec<&str> = v.frontiers.iter().map(|f| f.letter.as_str()).collect();
    assert_eq!(letters, ["A", "B", "C"]);
    assert_eq!(
        v.frontiers[2].labels,
        vec![Some(Label::NotBad), Some(Label::Bad)]
    );
    assert!(v.frontiers[2].disputed && !v.frontiers[0].disputed);
    assert!(v.frontiers[2].decision.is_none());
    let json = serde_json::to_value(&v).unwrap();
    assert_eq!(json["frontiers"][2]["labels"], json!(["not_bad", "bad"]));
    assert!(
        !json.to_string().contains("score"),
        "no scores for the adjudicator"
    );
    assert!(pool.adjudication_view(9999).await.unwrap().is_none());
    let a = pool
        .adjudication_view(fx.steps[&("ep-a".into(), 0)])
        .await
        .unwrap()
        .unwrap();
    assert_eq!(a.frontiers[5].labels, vec![Some(Label::Bad), None]);
    let d = a.frontiers[1].decision.as_ref().unwrap();
    assert_eq!(
        (d.label, d.adjudicator.as_str(), d.note.as_deref()),
        (Label::Bad, "judy", Some("looked twice"))
    );

    // Refusals, each writing nothing.
    let c = fx.fid("ep-b", 0, "C");
    let history = || async {
        pool.raw_scalar::<i64>("SELECT COUNT(*) FROM adjudication_history", ())
            .await
            .unwrap()
    };
    let before = history().await;
    let e = pool
        .decide(fx.people["ana"], c, Label::Bad, None)
        .await
        .unwrap_err();
    assert!(matches!(e, AdjudicationError::NotAllowed(_)), "{e}");
    let e = pool
        .decide(judy, fx.fid("ep-b", 0, "B"), Label::Bad, None)
        .await
        .unwrap_err();
    assert!(matches!(e, AdjudicationError::NotDisputed(_)), "{e}");
    let e = pool
        .decide(judy, 123_456, Label::Bad, None)
        .await
        .unwrap_err();
    assert!(
        matches!(e, AdjudicationError::FrontierNotFound(123_456)),
        "{e}"
    );
    let long = "x".repeat(adjudication::MAX_NOTE_CHARS + 1);
    let e = pool
        .decide(judy, c, Label::Bad, Some(&long))
        .await
        .unwrap_err();
    assert!(matches!(e, AdjudicationError::NoteTooLong), "{e}");
    // A batch with one bad decision writes none of them.
    let e = pool
        .decide_all(
            judy,
            vec![
                Decision {
                    frontier_id: c,
                    label: Label::Bad,
                    note: None,
                },
                Decision {
                    frontier_id: fx.fid("ep-b", 0, "A"),
                    label: Label::Bad,
                    note: None,
                },
            ],
        )
        .await
        .unwrap_err();
    assert!(matches!(e, AdjudicationError::NotDisputed(_)), "{e}");
    assert_eq!(history().await, before);
    assert_eq!(pool.adjudication_queue(false, 2).await.unwrap().len(), 1);
    pool.raw_execute(
        "UPDATE annotators SET revoked_at_ms = 1 WHERE id = ?",
        (judy,),
    )
    .await
    .unwrap();
    let e = pool.decide(judy, c, Label::Bad, None).await.unwrap_err();
    assert!(matches!(e, AdjudicationError::NotAllowed(_)), "{e}");
    pool.raw_execute(
        "UPDATE annotators SET revoked_at_ms = NULL WHERE id = ?",
        (judy,),
    )
    .await
    .unwrap();

    // Decide: the queue empties; the same decision again changes nothing; a new one is
    // history with the old label.
    assert!(
        pool.decide(judy, c, Label::Bad, Some("  the bin is visible  "))
            .await
            .unwrap()
    );
    assert!(pool.adjudication_queue(false, 2).await.unwrap().is_empty());
    assert!(
        !pool
            .decide(judy, c, Label::Bad, Some("the bin is visible"))
            .await
            .unwrap()
    );
    assert_eq!(history().await, before + 1);
    assert!(pool.decide(judy, c, Label::NotBad, None).await.unwrap());
    let trail: Vec<(Option<String>, String, Option<String>)> = pool.raw_rows("SELECT old_label, new_label, note FROM adjudication_history WHERE frontier_id = ? ORDER BY id", (c,))
    .await
    .unwrap();
    assert_eq!(
        trail,
        vec![
            (None, "bad".into(), Some("the bin is visible".into())),
            (Some("bad".into()), "not_bad".into(), None)
        ]
    );

    // The CSV export through the binary.
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("adj.csv");
    let out = Command::new(bin())
        .arg("--data")
        .arg(fx.data_dir())
        .args(["adjudications", "export"])
        .arg(&file)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = std::fs::read_to_string(&file).unwrap();
    let rows: Vec<Vec<String>> = text
        .lines()
        .map(|l| l.split(',').map(str::to_string).collect())
        .collect();
    assert_eq!(
        rows[0],
        [
            "episode_id",
            "step",
            "frontier",
            "label",
            "adjudicator",
            "note",
            "decided_at",
            "annotator_labels"
        ]
    );
    let keys: Vec<(String, String, String, String)> = rows[1..]
        .iter()
        .map(|r| (r[0].clone(), r[2].clone(), r[3].clone(), r[7].clone()))
        .collect();
    assert_eq!(
        keys,
        vec![
            (
                "ep-a".into(),
                "B".into(),
                "bad".into(),
                "ana=bad;ben=not_bad".into()
            ),
            (
                "ep-a".into(),
                "D".into(),
                "not_bad".into(),
                "ana=bad;ben=not_bad".into()
            ),
            (
                "ep-a".into(),
                "E".into(),
                "bad".into(),
                "ana=not_bad;ben=bad".into()
            ),
            (
                "ep-b".into(),
                "C".into(),
                "not_bad".into(),
                "ana=not_bad;ben=bad".into()
            ),
        ]
    );
    assert_eq!(rows[1][5], "looked twice");
    assert!(
        rows[1][6].ends_with('Z') && rows[1][6].contains('T'),
        "{}",
        rows[1][6]
    );
}
