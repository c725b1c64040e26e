//! Real-browser tests of issue 7: a save made while the server is down is kept in the page and
//! sent when the server returns; HTML in a question and in a flag reason renders as text.

use crate::browser::{driver, poll, press};
use crate::helpers::unlabelled_store;
use fantoccini::Client;
use fantoccini::key::Key;
use ptp_calib::store::Role;
use ptp_calib::web::{self, AppState, WebConfig};
use serde_json::Value;
use std::net::SocketAddr;

async fn page(c: &Client) -> Value {
    c.execute(
        "var s = document.getElementById('status'); \
             var ptpReady = function () { var m = document.getElementById('step'); \
               return m && !m.dataset.ready ? 'guarded' : document.readyState; }; var q = document.getElementById('question'); \
         var f = document.getElementById('flags'); \
         return { path: location.pathname, ready: ptpReady(), title: document.title, \
           status: s ? s.textContent : null, question: q ? q.textContent : null, \
           flags: f ? f.textContent : null, injected: !!document.getElementById('pwn') };",
        vec![],
    )
    .await
    .unwrap_or(Value::Null)
}

async fn wait(c: &Client, what: &str, ok: impl Fn(&Value) -> bool) -> Value {
    poll(what, || page(c), ok).await
}

/// Serves the app on `addr` until the returned sender fires (graceful: idle connections close).
async fn serve(
    state: AppState,
    addr: SocketAddr,
) -> (
    tokio::sync::oneshot::Sender<()>,
    tokio::task::JoinHandle<()>,
) {
    let listener = tokio::net::TcpListener::bind(addr).await.unwrap();
    let (tx, rx) = tokio::sync::oneshot::channel::<()>();
    let app = web::router(state);
    let handle = tokio::spawn(async move {
        axum::serve(listener, app)
            .with_graceful_shutdown(async {
                let _ = rx.await;
            })
            .await
            .unwrap();
    });
    (tx, handle)
}

#[cfg_attr(
    ptp_no_browser,
    ignore = "needs chromium and chromedriver (apt-get install chromium chromium-driver)"
)]
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_save_while_the_server_is_down_is_sent_when_it_returns_and_html_stays_text() {
    let driver = driver();
    let t = unlabelled_store(3, 3, 3).await;
    t.store.raw_execute("UPDATE episodes SET question = '<b id=\"pwn\">Where</b><img src=x onerror=\"document.title=''pwned''\"> is it?'", ())
        .await
        .unwrap();
    let token = t
        .store
        .create_account("ana", Role::Annotator)
        .await
        .unwrap();
    let admin = t.store.create_account("root", Role::Admin).await.unwrap();
    let addr: SocketAddr = {
        let l = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        l.local_addr().unwrap()
    };
    let base = format!("http://{addr}");
    let state = AppState::new(t.store.clone(), WebConfig::default());
    let (stop, handle) = serve(state.clone(), addr).await;

    let c = driver.session("offline").await;
    crate::browser::sign_in(&c, &format!("{base}/login?token={token}")).await;
    let s = wait(&c, "the first step", |s| {
        s["path"].as_str().is_some_and(|p| p.starts_with("/steps/"))
    })
    .await;
    let first = s["path"].as_str().unwrap().to_string();
    // The question's markup is shown as text, not run.
    assert_eq!(s["injected"], false, "question HTML was rendered: {s}");
    assert_ne!(s["title"], "pwned");
    assert!(
        s["question"]
            .as_str()
            .unwrap()
            .contains("<b id=\"pwn\">Where</b>"),
        "{s}"
    );

    // The server goes away; the annotator labels and saves anyway.
    stop.send(()).unwrap();
    handle.await.unwrap();
    press(&c, &['a', 'c']).await;
    press(&c, &[Key::Enter.into()]).await;
    wait(&c, "the retry notice", |s| {
        s["status"]
            .as_str()
            .is_some_and(|t| t.contains("failed, retrying"))
    })
    .await;
    let stored: i64 = t
        .store
        .raw_scalar("SELECT COUNT(*) FROM labels", ())
        .await
        .unwrap();
    assert_eq!(stored, 0, "nothing can be stored while the server is down");

    // The server comes back on the same address: the page sends the same save and moves on.
    let (_stop2, _handle2) = serve(state, addr).await;
    wait(&c, "the save to go through and the next step", |s| {
        s["path"]
            .as_str()
            .is_some_and(|p| p.starts_with("/steps/") && p != first)
    })
    .await;
    let bad: Vec<(String,)> = t.store.raw_rows("SELECT f.letter FROM labels l JOIN frontiers f ON f.id = l.frontier_id WHERE l.label = 'bad' ORDER BY f.letter", ())
    .await
    .unwrap();
    assert_eq!(bad, vec![("A".to_string(),), ("C".to_string(),)]);

    // A flag reason with markup, seen by the admin on the progress page: text, not HTML.
    let http = reqwest::Client::new();
    // A step the queue gives her (saves follow the queue).
    let next: serde_json::Value = http
        .get(format!("{base}/api/next"))
        .bearer_auth(&token)
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    let step_id = next["step_id"].as_i64().expect("a step for ana");
    let r = http
        .put(format!("{base}/api/steps/{step_id}/labels"))
        .bearer_auth(&token)
        .json(&serde_json::json!({"bad": [], "flag": "<b id=\"pwn\">broken</b> images"}))
        .send()
        .await
        .unwrap();
    assert!(r.status().is_success(), "{}", r.status());
    let a = driver.session("admin").await;
    crate::browser::sign_in(&a, &format!("{base}/login?token={admin}")).await;
    wait(&a, "the admin's landing page", |s| {
        s["path"].as_str().is_some()
    })
    .await;
    a.goto(&format!("{base}/progress")).await.unwrap();
    let s = wait(&a, "the progress page with the flag", |s| {
        s["flags"].as_str().is_some_and(|f| f.contains("broken"))
    })
    .await;
    assert_eq!(s["injected"], false, "flag reason HTML was rendered: {s}");
    assert!(
        s["flags"]
            .as_str()
            .unwrap()
            .contains("<b id=\"pwn\">broken</b> images"),
        "{s}"
    );
    c.close().await.ok();
    a.close().await.ok();
}

/// Issue 16's lost change: a label toggled while a save is retrying must be saved too, and the
/// page must not move on (or say "saved ✓") before the server holds it.
#[cfg_attr(
    ptp_no_browser,
    ignore = "needs chromium and chromedriver (apt-get install chromium chromium-driver)"
)]
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_change_made_while_a_save_is_retrying_is_saved_too() {
    let driver = driver();
    let t = unlabelled_store(3, 3, 4).await;
    let token = t
        .store
        .create_account("ana", Role::Annotator)
        .await
        .unwrap();
    let addr: SocketAddr = {
        let l = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        l.local_addr().unwrap()
    };
    let state = AppState::new(t.store.clone(), WebConfig::default());
    let (stop, handle) = serve(state.clone(), addr).await;

    let c = driver.session("lost-change").await;
    crate::browser::sign_in(&c, &format!("http://{addr}/login?token={token}")).await;
    let s = wait(&c, "the first step", |s| {
        s["path"].as_str().is_some_and(|p| p.starts_with("/steps/"))
    })
    .await;
    let first = s["path"].as_str().unwrap().to_string();
    let first_id: i64 = first.trim_start_matches("/steps/").parse().unwrap();

    // Offline: mark A, Enter (the save starts retrying), then mark C while it retries.
    stop.send(()).unwrap();
    handle.await.unwrap();
    press(&c, &['a']).await;
    press(&c, &[Key::Enter.into()]).await;
    wait(&c, "the retry notice", |s| {
        s["status"]
            .as_str()
            .is_some_and(|t| t.contains("failed, retrying"))
    })
    .await;
    press(&c, &['c']).await;

    // Back online: the page saves A and C, and only then moves on.
    let (_stop2, _handle2) = serve(state, addr).await;
    wait(&c, "the save to go through and the next step", |s| {
        s["path"]
            .as_str()
            .is_some_and(|p| p.starts_with("/steps/") && p != first)
    })
    .await;
    let bad: Vec<(String,)> = t
        .store
        .raw_rows(
            "SELECT f.letter FROM labels l JOIN frontiers f ON f.id = l.frontier_id \
         WHERE l.label = 'bad' AND f.step_id = ? ORDER BY f.letter",
            (first_id,),
        )
        .await
        .unwrap();
    assert_eq!(
        bad,
        vec![("A".to_string(),), ("C".to_string(),)],
        "the change made during the retrying save was lost"
    );
    c.close().await.ok();
}
