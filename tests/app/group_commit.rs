//! Group commit: many saves in one transaction, each in its own savepoint.

use crate::helpers::fresh_data;
use ptp_calib::store::annotate::{SaveError, SaveRequest, Source, save_in};
use ptp_calib::store::engine::{DbError, Engine};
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
    let engine = Engine::start(&t.data.db_path()).unwrap();
    let reqs = [
        req(1, ids[0], &["A"]),
        req(1, ids[1], &["Z"]), // unknown frontier: rolled back alone
        req(1, ids[1], &["B"]),
        req(1, ids[2], &["C"]), // third annotator on a full step (within the same batch)
        req(99, ids[0], &[]),   // no such step
        req(2, ids[2], &[]),
    ];
    // Hold the write lane while queueing, so the writer thread takes all six in one batch.
    let lane = engine.lane().lock().await;
    let before = engine.batches();
    let pending: Vec<_> = reqs
        .into_iter()
        .map(|r| engine.write(move |c, now| save_in(c, &r, now)))
        .collect();
    tokio::time::sleep(std::time::Duration::from_millis(50)).await;
    drop(lane);
    let mut results = Vec::new();
    for p in pending {
        results.push(p.await);
    }
    assert_eq!(engine.batches() - before, 1, "one group commit for the six");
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

#[tokio::test]
async fn a_panicking_write_is_rolled_back_alone_and_the_engine_goes_on() {
    let t = fresh_data().await;
    kv_table(&t.pool).await;
    let engine = Engine::start(&t.data.db_path()).unwrap();
    let lane = engine.lane().lock().await;
    let a = engine.write(|c, _| {
        c.execute("INSERT INTO kv (key, value) VALUES ('a', '1')", [])?;
        Ok::<_, DbError>(())
    });
    let boom = engine.write(|c, _| -> Result<(), DbError> {
        c.execute("INSERT INTO kv (key, value) VALUES ('boom', '1')", [])?;
        panic!("a bug in one write");
    });
    let failing = engine.write(|c, _| {
        c.execute("INSERT INTO kv (key, value) VALUES ('f', '1')", [])?;
        c.execute("INSERT INTO no_such_table VALUES (1)", [])?;
        Ok::<_, DbError>(())
    });
    let b = engine.write(|c, _| {
        c.execute("INSERT INTO kv (key, value) VALUES ('b', '1')", [])?;
        Ok::<_, DbError>(())
    });
    tokio::time::sleep(std::time::Duration::from_millis(50)).await;
    drop(lane);
    assert!(a.await.is_ok());
    assert!(matches!(boom.await, Err(DbError::Abandoned)));
    assert!(matches!(failing.await, Err(DbError::Sqlite(_))));
    assert!(b.await.is_ok());
    let keys: Vec<String> =
        sqlx::query_scalar("SELECT key FROM kv WHERE key IN ('a', 'b', 'boom', 'f') ORDER BY key")
            .fetch_all(&t.pool)
            .await
            .unwrap();
    assert_eq!(keys, ["a", "b"]);
    // The writer thread survived the panic.
    let after = engine.write(|c, now| {
        c.execute("INSERT INTO kv (key, value) VALUES ('c', ?)", [now])?;
        Ok::<_, DbError>(())
    });
    assert!(after.await.is_ok());
}

#[tokio::test]
async fn reads_see_committed_writes_and_cannot_write() {
    let t = fresh_data().await;
    kv_table(&t.pool).await;
    let engine = Engine::start(&t.data.db_path()).unwrap();
    engine
        .write(|c, _| {
            c.execute("INSERT INTO kv (key, value) VALUES ('seen', 'yes')", [])?;
            Ok::<_, DbError>(())
        })
        .await
        .unwrap();
    let v: String = engine
        .read(|c| {
            Ok::<_, DbError>(
                c.query_row("SELECT value FROM kv WHERE key = 'seen'", [], |r| r.get(0))?,
            )
        })
        .await
        .unwrap();
    assert_eq!(v, "yes");
    let w = engine
        .read(|c| Ok::<_, DbError>(c.execute("DELETE FROM kv", [])?))
        .await;
    assert!(w.is_err(), "read connections are query_only");
}

async fn kv_table(pool: &sqlx::SqlitePool) {
    sqlx::query("CREATE TABLE kv (key TEXT PRIMARY KEY, value TEXT)")
        .execute(pool)
        .await
        .unwrap();
}
