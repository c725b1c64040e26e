//! Flags in a real browser: `!` proposes a flag in its own confirmation, Esc
//! cancels it (Enter then saves the step without a flag); a confirmed flag is saved with the
//! step; the admin's progress page links to the flags page, where an adjudicator sets the step
//! aside with a reason and later sends it back to the queue.

use crate::browser::{driver, poll, press, sign_in};
use crate::helpers::{serve_loopback, unlabelled_store};
use fantoccini::actions::{InputSource, KeyAction, KeyActions};
use fantoccini::key::Key;
use fantoccini::{Client, Locator};
use ptp_calib::store::Role;
use ptp_calib::web::{self, AppState, WebConfig};
use serde_json::Value;

async fn page(c: &Client) -> Value {
    c.execute(
        "var m = document.getElementById('step'); var s = document.getElementById('status'); \
         var d = document.getElementById('flag-dialog'); var f = document.getElementById('flag'); \
         return { path: location.pathname + location.search, ready: m && !m.dataset.ready ? 'guarded' : document.readyState, \
           step: m ? m.dataset.step : null, status: s ? s.textContent : null, \
           dialog: d ? d.open : null, flag: f ? f.value : null, \
           open_flags: document.querySelectorAll('.flag-item').length, \
           aside: document.querySelectorAll('#set-aside tbody tr').length };",
        vec![],
    )
    .await
    .unwrap_or(Value::Null)
}

async fn wait(c: &Client, what: &str, ok: impl Fn(&Value) -> bool) -> Value {
    poll(what, || page(c), ok).await
}

async fn typed(c: &Client, text: &str) {
    let mut a = KeyActions::new("keyboard".into());
    for ch in text.chars() {
        a = a
            .then(KeyAction::Down { value: ch })
            .then(KeyAction::Up { value: ch });
    }
    c.perform_actions(a).await.unwrap();
}

#[cfg_attr(
    ptp_no_browser,
    ignore = "needs chromium and chromedriver (apt-get install chromium chromium-driver)"
)]
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_flag_needs_its_own_confirmation_and_a_reviewer_resolves_it() {
    let driver = driver();
    let t = unlabelled_store(4, 3, 51).await;
    let app = web::router(AppState::new(t.store.clone(), WebConfig::per_step(2)));
    let (base, server) = serve_loopback(app).await;
    let ana = t
        .store
        .create_account("ana", Role::Annotator)
        .await
        .unwrap();
    let judy = t
        .store
        .create_account("judy", Role::Adjudicator)
        .await
        .unwrap();
    let root = t.store.create_account("root", Role::Admin).await.unwrap();
    let flags_of = |step: i64| {
        let store = t.store.clone();
        async move {
            store
                .raw_column::<String>(
                    "SELECT reason FROM flags WHERE step_id = ? AND resolved_at_ms IS NULL",
                    (step,),
                )
                .await
                .unwrap()
        }
    };

    let c = driver.session("flagger").await;
    sign_in(&c, &format!("{base}/login?token={ana}")).await;
    let s = wait(&c, "the first step", |s| s["step"].is_string()).await;
    let first: i64 = s["step"].as_str().unwrap().parse().unwrap();
    // `!` proposes; Esc cancels; Enter then saves the step with no flag.
    press(&c, &['!']).await;
    wait(&c, "the flag's confirmation", |s| s["dialog"] == true).await;
    press(&c, &[Key::Escape.into()]).await;
    let s = wait(&c, "the confirmation cancelled", |s| s["dialog"] == false).await;
    assert_eq!(s["flag"], "", "Esc left a flag set: {s}");
    assert!(!s["status"].as_str().unwrap().contains("flag"), "{s}");
    press(&c, &[Key::Enter.into()]).await;
    let s = wait(&c, "the second step", |s| {
        s["step"].as_str().is_some_and(|x| x != first.to_string()) && s["ready"] == "complete"
    })
    .await;
    assert!(
        flags_of(first).await.is_empty(),
        "the step was saved with a flag"
    );
    let second: i64 = s["step"].as_str().unwrap().parse().unwrap();

    // `!`, a reason typed over the proposed one, confirmed with Enter; Enter saves the step.
    press(&c, &['!']).await;
    wait(&c, "the flag's confirmation", |s| s["dialog"] == true).await;
    typed(&c, "snapshots are black").await;
    press(&c, &[Key::Enter.into()]).await;
    let s = wait(&c, "the flag confirmed", |s| s["dialog"] == false).await;
    assert_eq!(s["flag"], "snapshots are black");
    assert_eq!(s["status"], "unsaved changes (flag)");
    press(&c, &[Key::Enter.into()]).await;
    wait(&c, "the third step", |s| {
        s["step"].as_str().is_some_and(|x| x != second.to_string()) && s["ready"] == "complete"
    })
    .await;
    assert_eq!(flags_of(second).await, ["snapshots are black"]);
    c.close().await.ok();

    // The admin's progress page links the flag to the flags page.
    let a = driver.session("admin").await;
    sign_in(&a, &format!("{base}/login?token={root}")).await;
    wait(&a, "progress", |s| s["path"] == "/progress").await;
    let link = a
        .find(Locator::Css("#flags a[href^='/flags']"))
        .await
        .unwrap()
        .attr("href")
        .await
        .unwrap();
    assert_eq!(
        link.as_deref(),
        Some(format!("/flags#flag-step-{second}").as_str())
    );
    a.close().await.ok();

    // The adjudicator sets it aside with a reason, then sends it back to the queue.
    let j = driver.session("judy").await;
    sign_in(&j, &format!("{base}/login?token={judy}")).await;
    wait(&j, "the adjudicator's landing page", |s| {
        s["path"].is_string()
    })
    .await;
    j.goto(&format!("{base}/flags")).await.unwrap();
    let s = wait(&j, "the flags page", |s| s["open_flags"] == 1).await;
    assert_eq!(s["aside"], 0);
    let item = j
        .find(Locator::Id(&format!("flag-step-{second}")))
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    assert!(
        item.contains("ana") && item.contains("snapshots are black"),
        "{item}"
    );
    j.find(Locator::Id(&format!("reason-{second}")))
        .await
        .unwrap()
        .send_keys("black frames in the log")
        .await
        .unwrap();
    j.find(Locator::Id(&format!("set-aside-{second}")))
        .await
        .unwrap()
        .click()
        .await
        .unwrap();
    let s = wait(&j, "set aside", |s| s["aside"] == 1 && s["open_flags"] == 0).await;
    assert_eq!(s["path"], format!("/flags?done={second}"));
    let by: Vec<(String, String, String)> = t
        .store
        .raw_rows(
            "SELECT x.outcome, x.reason, a.name FROM flag_resolutions x \
             JOIN annotators a ON a.id = x.resolved_by WHERE x.step_id = ? ORDER BY x.id",
            (second,),
        )
        .await
        .unwrap();
    assert_eq!(
        by,
        [("set_aside", "black frames in the log", "judy")].map(|(a, b, c)| (
            a.to_string(),
            b.to_string(),
            c.to_string()
        ))
    );
    j.find(Locator::Id(&format!("reopen-{second}")))
        .await
        .unwrap()
        .click()
        .await
        .unwrap();
    wait(&j, "back to the queue", |s| {
        s["aside"] == 0 && s["path"] == format!("/flags?done={second}")
    })
    .await;
    let outcomes: Vec<String> = t
        .store
        .raw_column(
            "SELECT outcome FROM flag_resolutions WHERE step_id = ? ORDER BY id",
            (second,),
        )
        .await
        .unwrap();
    assert_eq!(outcomes, ["set_aside", "requeued"]);
    j.close().await.ok();
    server.abort();
}
