//! The page's saves against a server that refuses them on cue: 5xx, 408 and 429 are retried
//! with a backoff that starts at 0.4 s and doubles; 409 and 422 are shown and not retried.
//!
//! The app is served as it is, behind one layer that answers the script's saves (`POST
//! /steps/{id}` asking for JSON) with the statuses queued by the test, and notes when each save
//! arrived. The page's own timers are watched too: the delays it asks `setTimeout` for while it
//! says "retrying" (0.4 s doubling, at most 10 s).

use crate::browser::{driver, poll, press};
use crate::helpers::unlabelled_store;
use axum::body::Body;
use axum::extract::Request;
use axum::http::{Method, StatusCode, header};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use fantoccini::Client;
use fantoccini::key::Key;
use ptp_calib::store::Role;
use ptp_calib::web::{self, AppState, WebConfig};
use serde_json::Value;
use std::collections::VecDeque;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// What the refusing layer answers and what it saw.
#[derive(Default)]
struct Script {
    /// Statuses for the next saves, in order; a save finding none passes to the app.
    refuse: VecDeque<u16>,
    /// When each save arrived.
    saves: Vec<Instant>,
}

type Shared = Arc<Mutex<Script>>;

/// Whether `req` is the page script's save of a step: `POST /steps/{id}` asking for JSON.
fn is_save(req: &Request) -> bool {
    let path = req.uri().path();
    req.method() == Method::POST
        && path
            .strip_prefix("/steps/")
            .is_some_and(|id| !id.is_empty() && id.bytes().all(|b| b.is_ascii_digit()))
        && req
            .headers()
            .get(header::ACCEPT)
            .is_some_and(|a| a.to_str().unwrap_or("").contains("application/json"))
}

/// Answers the next queued status to a save, or passes it on. Every answer closes its
/// connection: Chromium sends a request again by itself when a reused connection answers 408
/// (it takes that for a server closing an idle connection), so no connection is ever reused
/// and every answer reaches the page.
async fn refusing(script: Shared, req: Request, next: Next) -> Response {
    let refuse = is_save(&req).then(|| {
        let mut s = script.lock().unwrap();
        s.saves.push(Instant::now());
        s.refuse.pop_front()
    });
    let mut res = match refuse.flatten() {
        Some(code) => {
            let status = StatusCode::from_u16(code).unwrap();
            let body = serde_json::json!({"error": format!("refused on cue with {code}")});
            (status, axum::Json(body)).into_response()
        }
        None => next.run(req).await,
    };
    res.headers_mut().insert(
        header::CONNECTION,
        header::HeaderValue::from_static("close"),
    );
    res
}

/// The app behind the refusing layer, with one annotator signed in on its first step: the
/// browser session, the script, the store's data and the path of that step.
async fn signed_in_page(
    driver: &crate::browser::Driver,
    name: &str,
) -> (Client, Shared, crate::helpers::TestData, String) {
    let t = unlabelled_store(4, 3, 9).await;
    let token = t
        .store
        .create_account("ana", Role::Annotator)
        .await
        .unwrap();
    let script = Shared::default();
    let layer_script = script.clone();
    let app = web::router(AppState::new(t.store.clone(), WebConfig::per_step(2))).layer(
        axum::middleware::from_fn(move |req: Request<Body>, next: Next| {
            refusing(layer_script.clone(), req, next)
        }),
    );
    let (base, _server) = crate::helpers::serve_loopback(app).await;
    let c = driver.session(name).await;
    crate::browser::sign_in(&c, &format!("{base}/login?token={token}")).await;
    let s = wait(&c, "the first step, ready for Enter", |s| {
        s["path"].as_str().is_some_and(|p| p.starts_with("/steps/"))
    })
    .await;
    // Watch the page's timers: the delays it waits while it says it is retrying (run at once
    // when a test sets `ptpFast`, the delay asked still recorded).
    c.execute(
        "window.ptpDelays = []; var orig = window.setTimeout; \
         window.setTimeout = function (f, ms) { \
           var s = document.getElementById('status'); \
           var retrying = s && s.textContent.indexOf('retrying') >= 0; \
           if (retrying) window.ptpDelays.push(ms); \
           return orig.call(window, f, retrying && window.ptpFast ? 0 : ms); };",
        vec![],
    )
    .await
    .unwrap();
    let path = s["path"].as_str().unwrap().to_string();
    (c, script, t, path)
}

async fn page(c: &Client) -> Value {
    c.execute(
        "var s = document.getElementById('status'); var m = document.getElementById('step'); \
         return { path: location.pathname, status: s ? s.textContent : null, \
           ready: m && !m.dataset.ready ? 'guarded' : document.readyState, \
           delays: window.ptpDelays || null };",
        vec![],
    )
    .await
    .unwrap_or(Value::Null)
}

async fn wait(c: &Client, what: &str, ok: impl Fn(&Value) -> bool) -> Value {
    poll(what, || page(c), ok).await
}

/// A save refused with 503, 408, 429 and 500 is sent again after 0.4, 0.8, 1.6 and 3.2 s, and
/// the fifth attempt, let through, saves the step and moves on. Mutations checked: 429 treated
/// as final, a constant 0.4 s backoff, or a first delay of 1 s each fail it.
#[cfg_attr(
    ptp_no_browser,
    ignore = "needs chromium and chromedriver (apt-get install chromium chromium-driver)"
)]
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn saves_refused_with_5xx_408_or_429_are_retried_with_a_doubling_backoff() {
    let driver = driver();
    let (c, script, t, first) = signed_in_page(&driver, "retry").await;
    script.lock().unwrap().refuse = VecDeque::from([503, 408, 429, 500]);
    press(&c, &['a', Key::Enter.into()]).await;
    let s = wait(&c, "the save to go through on its fifth attempt", |s| {
        s["path"] != first.as_str()
    })
    .await;
    let saves = script.lock().unwrap().saves.clone();
    assert_eq!(saves.len(), 5, "attempts: {}", saves.len());
    let gaps: Vec<Duration> = saves.windows(2).map(|w| w[1] - w[0]).collect();
    for (gap, want_ms) in gaps.iter().zip([400u64, 800, 1600, 3200]) {
        // A timer never fires early; the request's own trip is a few ms.
        assert!(
            *gap >= Duration::from_millis(want_ms - 20),
            "gaps between attempts {gaps:?}: expected at least {want_ms} ms"
        );
    }
    // The page's first four timers while it says "retrying" are the backoff (it may set others
    // of its own once the save is through, before the status line changes).
    let delays = s["delays"].as_array().cloned().unwrap_or_default();
    assert_eq!(
        delays.get(..4),
        Some(
            &serde_json::json!([400, 800, 1600, 3200])
                .as_array()
                .unwrap()[..]
        ),
        "the page's backoff delays: {delays:?}"
    );
    let step: i64 = first.trim_start_matches("/steps/").parse().unwrap();
    let stored: i64 = t
        .store
        .raw_scalar(
            "SELECT COUNT(*) FROM labels l JOIN frontiers f ON f.id = l.frontier_id \
             WHERE f.step_id = ? AND f.letter = 'A' AND l.label = 'bad'",
            (step,),
        )
        .await
        .unwrap();
    assert_eq!(stored, 1, "the retried save was stored");
    c.close().await.ok();
}

/// A save refused with 409 or 422 is shown ("not saved: " and the server's reason) and not
/// sent again; the page stays on the step, and a later Enter saves it. Mutation checked: 409
/// retried like a 5xx fails it.
#[cfg_attr(
    ptp_no_browser,
    ignore = "needs chromium and chromedriver (apt-get install chromium chromium-driver)"
)]
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn saves_refused_with_409_or_422_are_shown_and_not_retried() {
    let driver = driver();
    let (c, script, _t, first) = signed_in_page(&driver, "refused").await;
    press(&c, &['b']).await;
    for code in [409, 422] {
        let before = {
            let mut s = script.lock().unwrap();
            s.refuse = VecDeque::from([code]);
            s.saves.len()
        };
        press(&c, &[Key::Enter.into()]).await;
        let shown = format!("not saved: refused on cue with {code}");
        wait(&c, "the refusal shown", |s| s["status"] == shown.as_str()).await;
        // Five times the first backoff: a retry would have come by now.
        tokio::time::sleep(Duration::from_secs(2)).await;
        let s = page(&c).await;
        assert_eq!(
            script.lock().unwrap().saves.len(),
            before + 1,
            "a {code} was sent again"
        );
        assert_eq!(
            s["path"],
            first.as_str(),
            "the page moved on after a {code}"
        );
        assert_eq!(s["delays"], serde_json::json!([]), "{s}");
    }
    // Nothing queued: the next Enter saves and moves on.
    press(&c, &[Key::Enter.into()]).await;
    wait(&c, "the next step after a save let through", |s| {
        s["path"] != first.as_str()
    })
    .await;
    c.close().await.ok();
}

/// The backoff doubles up to 10 s and stays there: seven refusals in a row are waited out with
/// 0.4, 0.8, 1.6, 3.2, 6.4, 10 and 10 s. The page's timers are run at once here (their delays
/// recorded), so the test does not sit through 32 s of backoff. Mutation checked: the cap
/// removed (12.8 s as the sixth delay) fails it.
#[cfg_attr(
    ptp_no_browser,
    ignore = "needs chromium and chromedriver (apt-get install chromium chromium-driver)"
)]
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_backoff_doubles_up_to_10_s() {
    let driver = driver();
    let (c, script, _t, first) = signed_in_page(&driver, "cap").await;
    c.execute("window.ptpFast = true;", vec![]).await.unwrap();
    script.lock().unwrap().refuse = VecDeque::from([503; 7]);
    press(&c, &['c', Key::Enter.into()]).await;
    let s = wait(&c, "the save to go through on its eighth attempt", |s| {
        s["path"] != first.as_str()
    })
    .await;
    assert_eq!(script.lock().unwrap().saves.len(), 8);
    let delays = s["delays"].as_array().cloned().unwrap_or_default();
    assert_eq!(
        delays.get(..7),
        Some(
            &serde_json::json!([400, 800, 1600, 3200, 6400, 10000, 10000])
                .as_array()
                .unwrap()[..]
        ),
        "the page's backoff delays: {delays:?}"
    );
    c.close().await.ok();
}
