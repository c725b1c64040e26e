//! Real-browser tests of saving offline: a save made while the server is down is kept in the page
//! and sent when the server returns; HTML in a question and in a flag reason renders as text.

use crate::browser::{driver, poll, press};
use crate::helpers::unlabelled_store;
use fantoccini::Client;
use fantoccini::key::Key;
use ptp_calib::store::{Role, Store};
use ptp_calib::web::{self, AppState, WebConfig};
use serde_json::Value;
use std::net::SocketAddr;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, OnceLock};

async fn page(c: &Client) -> Value {
    c.execute(
        "var s = document.getElementById('status'); \
             var ptpReady = function () { var m = document.getElementById('step'); \
               return m && !m.dataset.ready ? 'guarded' : document.readyState; }; var q = document.getElementById('question'); \
         var f = document.getElementById('flags'); \
         return { path: location.pathname, ready: ptpReady(), title: document.title, \
           status: s ? s.textContent : null, question: q ? q.textContent : null, \
           flags: f ? f.textContent : null, injected: !!document.getElementById('pwn'), \
           checked: Array.prototype.map.call(document.querySelectorAll('input[name=bad]:checked'), function (e) { return e.value; }) };",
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

/// A hand on the lost-change test's server: while `held`, every step save waits for a permit
/// the test gives (`arrived` counts the saves that reached the server); the step pages served
/// are noted, and so are the first step's bad letters in the database when the page first
/// leases another step (the moment it has moved on).
struct SaveGate {
    held: AtomicBool,
    permits: tokio::sync::Semaphore,
    arrived: AtomicUsize,
    first: OnceLock<i64>,
    pages: Mutex<Vec<String>>,
    at_the_move: OnceLock<Vec<String>>,
}

impl SaveGate {
    fn new() -> SaveGate {
        SaveGate {
            held: AtomicBool::new(false),
            permits: tokio::sync::Semaphore::new(0),
            arrived: AtomicUsize::new(0),
            first: OnceLock::new(),
            pages: Mutex::new(Vec::new()),
            at_the_move: OnceLock::new(),
        }
    }
}

/// A step's bad letters as stored.
async fn bad_letters(store: &Store, step: i64) -> Vec<String> {
    store
        .raw_column(
            "SELECT f.letter FROM labels l JOIN frontiers f ON f.id = l.frontier_id \
             WHERE l.label = 'bad' AND f.step_id = ? ORDER BY f.letter",
            (step,),
        )
        .await
        .unwrap()
}

/// [`serve`] behind `gate`.
async fn serve_gated(
    state: AppState,
    addr: SocketAddr,
    gate: Arc<SaveGate>,
) -> (
    tokio::sync::oneshot::Sender<()>,
    tokio::task::JoinHandle<()>,
) {
    let store = state.store().clone();
    let listener = tokio::net::TcpListener::bind(addr).await.unwrap();
    let (tx, rx) = tokio::sync::oneshot::channel::<()>();
    let app = web::router(state).layer(axum::middleware::from_fn(
        move |req: axum::extract::Request, next: axum::middleware::Next| {
            let (gate, store) = (gate.clone(), store.clone());
            async move {
                let path = req.uri().path().to_string();
                let step: Option<i64> = path
                    .strip_prefix("/steps/")
                    .and_then(|r| r.split('/').next())
                    .and_then(|n| n.parse().ok());
                if req.method() == axum::http::Method::GET {
                    if step.is_some() {
                        gate.pages.lock().unwrap().push(path);
                    }
                } else if path.ends_with("/lease") {
                    if let (Some(s), Some(&first)) = (step, gate.first.get())
                        && s != first
                    {
                        let _ = gate.at_the_move.set(bad_letters(&store, first).await);
                    }
                } else if step.is_some() && gate.held.load(Ordering::SeqCst) {
                    gate.arrived.fetch_add(1, Ordering::SeqCst);
                    gate.permits.acquire().await.unwrap().forget();
                }
                next.run(req).await
            }
        },
    ));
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

/// Waits until `ok` holds of the gate, or panics naming `what`.
async fn until(what: &str, ok: impl Fn() -> bool) {
    let started = std::time::Instant::now();
    while !ok() {
        assert!(
            started.elapsed() < crate::browser::TIMEOUT,
            "timed out waiting for {what}"
        );
        tokio::time::sleep(std::time::Duration::from_millis(20)).await;
    }
}

/// The lost change: a label toggled while a save is retrying, or while a save is on its
/// way to the server, must be saved too, and the page must not move on (or say "saved ✓")
/// before the server holds it. The server holds each save until the test lets it through, so
/// the page's state is read while the catch-up save is held — the database then has only the
/// first save, and the page must still be on the first step — and the database is read again
/// at the moment the page leases its next step.
///
/// Mutation: `save()` answering after its first 200 and sending the catch-up save in the
/// background (the page moves on at once) — caught while the catch-up is held: the page has
/// left the first step, and at its move the database lacks B; fails.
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
    let state = AppState::new(t.store.clone(), WebConfig::per_step(2));
    let gate = Arc::new(SaveGate::new());
    let (stop, handle) = serve_gated(state.clone(), addr, gate.clone()).await;

    let c = driver.session("lost-change").await;
    crate::browser::sign_in(&c, &format!("http://{addr}/login?token={token}")).await;
    let s = wait(&c, "the first step", |s| {
        s["path"].as_str().is_some_and(|p| p.starts_with("/steps/"))
    })
    .await;
    let first = s["path"].as_str().unwrap().to_string();
    let first_id: i64 = first.trim_start_matches("/steps/").parse().unwrap();
    gate.first.set(first_id).unwrap();
    // The next step's pictures are fetched ahead before the server goes (its page is served
    // only once this step is saved).
    let ahead = format!("{first}/prefetch");
    until("the next step fetched ahead", || {
        gate.pages.lock().unwrap().contains(&ahead)
    })
    .await;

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

    // Back online, saves held: the retry (A and C) reaches the server; B is marked while it is
    // on its way.
    gate.held.store(true, Ordering::SeqCst);
    let (_stop2, _handle2) = serve_gated(state, addr, gate.clone()).await;
    until("the retried save", || {
        gate.arrived.load(Ordering::SeqCst) == 1
    })
    .await;
    press(&c, &['b']).await;
    wait(&c, "B marked during the save", |s| {
        s["checked"] == serde_json::json!(["A", "B", "C"])
    })
    .await;
    gate.permits.add_permits(1);
    // The page catches up (A, B and C), and that save is held: the database has the first
    // save's A and C, and the page has neither moved on nor said "saved ✓".
    until("the catch-up save", || {
        gate.arrived.load(Ordering::SeqCst) == 2
    })
    .await;
    assert_eq!(bad_letters(&t.store, first_id).await, ["A", "C"]);
    let s = page(&c).await;
    assert_eq!(
        s["path"], first,
        "moved on before the server held the change: {s}"
    );
    assert!(
        !s["status"].as_str().unwrap_or("").contains('✓'),
        "\"saved\" before the server held the change: {s}"
    );
    // Let it through: the page moves on, and by then the server holds every change.
    gate.permits.add_permits(1);
    wait(&c, "the save to go through and the next step", |s| {
        s["path"]
            .as_str()
            .is_some_and(|p| p.starts_with("/steps/") && p != first)
    })
    .await;
    let want = ["A", "B", "C"].map(String::from).to_vec();
    assert_eq!(
        gate.at_the_move.get(),
        Some(&want),
        "the change made during the save was not stored when the page moved on"
    );
    assert_eq!(bad_letters(&t.store, first_id).await, want);
    assert_eq!(
        gate.arrived.load(Ordering::SeqCst),
        2,
        "one retried save and one catch-up"
    );
    c.close().await.ok();
}
