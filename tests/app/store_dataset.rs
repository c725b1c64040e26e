//! The synthetic store and the dataset loader every calibration command starts from.

use crate::helpers::fresh_data;
use ptp_calib::calib::labelled::policy_pool;
use ptp_calib::calib::policy::{Label, Policy};
use ptp_calib::store::synth;

#[tokio::test]
async fn synthetic_store_loads_back_whole() {
    let t = fresh_data().await;
    let spec = synth::SynthSpec {
        steps: 20,
        frontiers_per_step: 5,
        ..Default::default()
    };
    synth::generate(&t.data, &spec).await.unwrap();
    let steps = t.store.load_dataset().await.unwrap();
    assert_eq!(steps.len(), 20);
    assert!(steps.iter().all(|s| s.frontiers.len() == 5));
    for s in &steps {
        assert!(
            s.frontiers.iter().any(|f| f.score == 1.0),
            "every step has an argmax"
        );
        for f in &s.frontiers {
            assert_eq!(f.labels.len(), 2);
            assert_eq!(f.labels[0].0, "ana");
            assert!(f.final_label(Policy::Both).is_some());
        }
    }
    // Flag one step: the loader marks it.
    let sid = steps[3].step_id;
    let aid: i64 = t
        .store
        .raw_scalar("SELECT id FROM annotators WHERE name = 'ana'", ())
        .await
        .unwrap();
    t.store.raw_execute("INSERT INTO flags (step_id, annotator_id, reason, created_at_ms) VALUES (?, ?, 'broken', 0)", (sid, aid))
        .await
        .unwrap();
    let fid = steps[0].frontiers[0].frontier_id;
    t.store.raw_execute("INSERT INTO adjudications (frontier_id, adjudicator_id, label, decided_at_ms) VALUES (?, ?, 'bad', 0)", (fid, aid))
        .await
        .unwrap();
    let before = policy_pool(&steps, Policy::Both);
    let again = t.store.load_dataset().await.unwrap();
    let after = policy_pool(&again, Policy::Both);
    assert_eq!(after.flagged_steps, 1);
    assert_eq!(after.labelled, before.labelled - 5);
    assert!(
        before
            .excluded
            .iter()
            .all(|e| steps[e.step].frontiers[e.frontier].score == 1.0)
    );
    assert!(before.scores.iter().all(|s| *s < 1.0));
    assert!(again[3].flagged && !again[2].flagged);
    assert_eq!(again[0].frontiers[0].adjudication, Some(Label::Bad));
    assert_eq!(
        again[0].frontiers[0].final_label(Policy::Adjudicated),
        Some(Label::Bad)
    );
}
