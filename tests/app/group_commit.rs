//! Group commit: many saves in one transaction, each in its own savepoint.

use crate::helpers::fresh_data;
use ptp_calib::store::annotate::{SaveError, SaveRequest, Source, save_batch};
use ptp_calib::store::{accounts, synth};

fn req(step_id: i64, annotator: i64, bad: &[&str]) -> SaveRequest {
    SaveRequest {
        step_id,
        annotator,
        per_step: 2,
        bad: bad.iter().map(|s| s.to_string()).collect(),
        flag: None,
        source: Source::Api,
    }
}

#[tokio::test]
async fn a_failing_save_does_not_take_the_batch_down_and_caps_hold_inside_a_batch() {
    let t = fresh_data().await;
    synth::generate(
        &t.pool,
        &t.data,
        &synth::SynthSpec {
            steps: 2,
            frontiers_per_step: 3,
            annotators: vec![],
            ..Default::default()
        },
    )
    .await
    .unwrap();
    let mut ids = Vec::new();
    for name in ["a1", "a2", "a3"] {
        accounts::create(&t.pool, name, "annotator").await.unwrap();
        let id: i64 = sqlx::query_scalar("SELECT id FROM annotators WHERE name = ?")
            .bind(name)
            .fetch_one(&t.pool)
            .await
            .unwrap();
        ids.push(id);
    }
    let results = save_batch(
        &t.pool,
        &[
            req(1, ids[0], &["A"]),
            req(1, ids[1], &["Z"]), // unknown frontier: rolled back alone
            req(1, ids[1], &["B"]),
            req(1, ids[2], &["C"]), // third annotator on a full step (within the same batch)
            req(99, ids[0], &[]),   // no such step
            req(2, ids[2], &[]),
        ],
    )
    .await
    .unwrap();
    assert!(results[0].is_ok());
    assert!(matches!(results[1], Err(SaveError::UnknownFrontier(_))));
    assert!(results[2].is_ok());
    assert!(matches!(results[3], Err(SaveError::Full)));
    assert!(matches!(results[4], Err(SaveError::Missing)));
    assert!(results[5].is_ok());
    let rows: Vec<(i64, i64, String, String)> = sqlx::query_as(
        "SELECT f.step_id, l.annotator_id, f.letter, l.label FROM labels l JOIN frontiers f ON f.id = l.frontier_id ORDER BY 1, 2, 3",
    )
    .fetch_all(&t.pool)
    .await
    .unwrap();
    let bad: Vec<(i64, i64, String)> = rows
        .iter()
        .filter(|r| r.3 == "bad")
        .map(|r| (r.0, r.1, r.2.clone()))
        .collect();
    assert_eq!(bad, vec![(1, ids[0], "A".into()), (1, ids[1], "B".into())]);
    assert_eq!(
        rows.len(),
        9,
        "3 frontiers × (a1, a2 on step 1; a3 on step 2)"
    );
    let history: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM label_history")
        .fetch_one(&t.pool)
        .await
        .unwrap();
    assert_eq!(history, 9);
}
