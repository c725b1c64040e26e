//! 16 tasks as 8 annotators labelling through the API at once, against a real server on
//! loopback: every acknowledged write is in the database exactly once, no step has more than
//! two annotators, and the database passes `PRAGMA integrity_check`.

use crate::helpers::{serve_loopback, unlabelled_store};
use ptp_calib::store::Role;
use ptp_calib::web::{self, AppState, WebConfig};
use serde_json::{Value, json};
use std::collections::{BTreeMap, BTreeSet};
use std::time::{Duration, Instant};

struct Ack {
    step: i64,
    annotator: i64,
    bad: BTreeSet<String>,
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn sixteen_tasks_eight_annotators_nothing_lost_or_duplicated() {
    let t = unlabelled_store(120, 3, 11).await;
    let app = web::router(AppState::new(t.store.clone(), WebConfig::default()));
    let (base, server) = serve_loopback(app).await;

    let mut users = Vec::new();
    for i in 0..8 {
        let token = t
            .store
            .create_account(&format!("a{i}"), Role::Annotator)
            .await
            .unwrap();
        let id = t.store.account_by_token(&token).await.unwrap().unwrap().id;
        users.push((id, token));
    }
    let http = reqwest::Client::new();
    let deadline = Instant::now() + Duration::from_secs(3);
    let mut tasks = Vec::new();
    for task in 0..16u64 {
        let (annotator, token) = users[(task % 8) as usize].clone();
        let http = http.clone();
        let base = base.clone();
        tasks.push(tokio::spawn(async move {
            let auth = format!("Bearer {token}");
            let mut acks = Vec::new();
            let mut failures = Vec::new();
            let mut n = task;
            while Instant::now() < deadline {
                let r = http
                    .get(format!("{base}/api/next"))
                    .header("authorization", &auth)
                    .send()
                    .await
                    .unwrap();
                assert_eq!(r.status(), 200);
                let v: Value = r.json().await.unwrap();
                let Some(step) = v["step_id"].as_i64() else {
                    break;
                };
                n = n
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                let bad: BTreeSet<String> = ["A", "B", "C"]
                    .iter()
                    .enumerate()
                    .filter(|(i, _)| (n >> (33 + i)) & 1 == 1)
                    .map(|(_, l)| l.to_string())
                    .collect();
                let r = http
                    .put(format!("{base}/api/steps/{step}/labels"))
                    .header("authorization", &auth)
                    .json(&json!({"bad": bad, "flag": null}))
                    .send()
                    .await
                    .unwrap();
                let status = r.status();
                if status == 200 {
                    acks.push(Ack {
                        step,
                        annotator,
                        bad,
                    });
                } else {
                    failures.push((step, status.as_u16(), r.text().await.unwrap()));
                }
            }
            (acks, failures)
        }));
    }
    let mut acks = Vec::new();
    for task in tasks {
        let (a, f) = task.await.unwrap();
        assert!(f.is_empty(), "refused writes after next: {f:?}");
        acks.extend(a);
    }
    server.abort();
    assert!(
        acks.len() > 20,
        "the test must actually write ({} acks)",
        acks.len()
    );

    // Every acknowledged (step, annotator) holds one of its acknowledged label sets (two tasks
    // of one annotator may race on the same step; the later commit wins).
    let mut by_pair: BTreeMap<(i64, i64), Vec<&BTreeSet<String>>> = BTreeMap::new();
    for a in &acks {
        by_pair
            .entry((a.step, a.annotator))
            .or_default()
            .push(&a.bad);
    }
    for ((step, annotator), sets) in &by_pair {
        let rows: Vec<(String, String)> = t
            .store
            .raw_rows(
                "SELECT f.letter, l.label FROM frontiers f JOIN labels l ON l.frontier_id = f.id \
             WHERE f.step_id = ? AND l.annotator_id = ? ORDER BY f.position",
                (step, annotator),
            )
            .await
            .unwrap();
        assert_eq!(rows.len(), 3, "step {step} annotator {annotator}");
        let stored: BTreeSet<String> = rows
            .iter()
            .filter(|(_, l)| l == "bad")
            .map(|(f, _)| f.clone())
            .collect();
        assert!(
            sets.contains(&&stored),
            "step {step}: stored {stored:?} not among {sets:?}"
        );
    }
    let (total, distinct): (i64, i64) = t
        .store
        .raw_row(
            "SELECT count(*), count(DISTINCT frontier_id || ':' || annotator_id) FROM labels",
            (),
        )
        .await
        .unwrap();
    assert_eq!(total, distinct);
    assert_eq!(
        total,
        by_pair.len() as i64 * 3,
        "no label without an acknowledged write"
    );
    // The history ends in the current label for every (frontier, annotator).
    let mismatched: i64 = t.store.raw_scalar("SELECT count(*) FROM labels l WHERE l.label <> (SELECT h.new_label FROM label_history h \
         WHERE h.frontier_id = l.frontier_id AND h.annotator_id = l.annotator_id ORDER BY h.id DESC LIMIT 1)", ())
    .await
    .unwrap();
    assert_eq!(mismatched, 0);
    let over: i64 = t.store.raw_scalar("SELECT count(*) FROM (SELECT f.step_id FROM labels l JOIN frontiers f ON f.id = l.frontier_id \
         GROUP BY f.step_id HAVING count(DISTINCT l.annotator_id) > 2)", ())
    .await
    .unwrap();
    assert_eq!(over, 0, "no step has more than two annotators");
    let ok: String = t
        .store
        .raw_scalar("PRAGMA integrity_check", ())
        .await
        .unwrap();
    assert_eq!(ok, "ok");
}

/// `bench serve` itself (the load command behind the web figures) keeps working: a
/// short run with a few clients verifies its writes and prints every figure.
#[test]
fn bench_serve_runs_and_verifies_its_writes() {
    let stdout = bench_serve(&[
        "--seconds",
        "1",
        "--clients",
        "4",
        "--steps",
        "3000",
        "--ignore-targets",
    ]);
    for want in [
        // The step page three ways: never served before, again, and by an account
        // with labelled steps.
        "step page server time, 3000 steps in store, cold (pages never served before, an account with no labels): median",
        "step page server time, 3000 steps in store, warm (the same pages a second time): median",
        "step page server time, 3000 steps in store, an account with history (500 labelled steps; pages never served before): median",
        "PUT /api/steps/{id}/labels",
        "label PUTs/s:",
        "group commits:",
        "step page server time after the load",
        "verification: 0 lost or wrong, 0 duplicated, 0 steps over 2 annotators, integrity_check ok",
        "target >= 500 label PUTs/s:",
        "target >= 1,400 label PUTs/s with PUT p99 <= 25 ms:",
    ] {
        assert!(stdout.contains(want), "missing {want:?} in:\n{stdout}");
    }
}

/// `bench serve --with-import`: an import of a demo run through the same store while the clients
/// run; the load is reported before, during and after it, and every write still verifies.
#[test]
fn bench_serve_with_an_import_alongside_reports_the_load_during_it() {
    let stdout = bench_serve(&[
        "--seconds",
        "2",
        "--clients",
        "2",
        "--steps",
        "3000",
        "--with-import",
        "1",
        "--ignore-targets",
    ]);
    for want in [
        "import alongside the load: a demo run of 1 episodes,",
        "PUTs sent before the import: n=",
        "PUTs sent during the import: n=",
        "PUTs sent after  the import: n=",
        "verification: 0 lost or wrong, 0 duplicated, 0 steps over 2 annotators, integrity_check ok",
        "target while the import runs: >= 1,400 label PUTs/s with PUT p99 <= 25 ms:",
    ] {
        assert!(stdout.contains(want), "missing {want:?} in:\n{stdout}");
    }
}

/// Runs `ptp-calib bench serve ARGS`, asserts it succeeded, and returns its stdout.
fn bench_serve(args: &[&str]) -> String {
    let out = std::process::Command::new(crate::helpers::bin())
        .args(["bench", "serve"])
        .args(args)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    stdout
}
