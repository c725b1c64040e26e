//! Real-browser test of an ended session: a save whose session has ended is
//! answered 401 (never a redirect the script cannot read); the page keeps the step's marks and
//! note, says so with a link that opens the login in a new tab, and saves them once the
//! annotator has signed in again.

use crate::browser::{TIMEOUT, driver, poll, press, sign_in};
use crate::helpers::{serve_loopback, unlabelled_store};
use fantoccini::Client;
use fantoccini::actions::{InputSource, KeyAction, KeyActions};
use fantoccini::key::Key;
use ptp_calib::store::Role;
use ptp_calib::web::{self, AppState, WebConfig};
use serde_json::Value;
use std::time::{Duration, Instant};

async fn page(c: &Client) -> Value {
    c.execute(
        "var m = document.getElementById('step'); var s = document.getElementById('status'); \
         var a = document.getElementById('session-login'); var kept = []; \
         try { for (var i = 0; i < sessionStorage.length; i++) { var k = sessionStorage.key(i); \
           if (k.indexOf('ptp.kept.') === 0) kept.push(k); } } catch (e) {} \
         return { path: location.pathname, \
           ready: m && !m.dataset.ready ? 'guarded' : document.readyState, \
           step: m ? m.dataset.step : null, status: s ? s.textContent : null, \
           login: a ? { href: a.getAttribute('href'), target: a.target, text: a.textContent } : null, \
           kept: kept };",
        vec![],
    )
    .await
    .unwrap_or(Value::Null)
}

async fn wait(c: &Client, what: &str, ok: impl Fn(&Value) -> bool) -> Value {
    poll(what, || page(c), ok).await
}

#[cfg_attr(
    ptp_no_browser,
    ignore = "needs chromium and chromedriver (apt-get install chromium chromium-driver)"
)]
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_save_after_the_session_ended_keeps_the_marks_and_lands_after_signing_in_again() {
    let driver = driver();
    let t = unlabelled_store(3, 3, 23).await;
    let app = web::router(AppState::new(t.store.clone(), WebConfig::per_step(2)));
    let (base, server) = serve_loopback(app).await;
    let token = t
        .store
        .create_account("ana", Role::Annotator)
        .await
        .unwrap();
    let link = format!("{base}/login?token={token}");
    let c = driver.session("ended").await;
    sign_in(&c, &link).await;
    let s = wait(&c, "the first step", |s| s["step"].is_string()).await;
    let first: i64 = s["step"].as_str().unwrap().parse().unwrap();

    // Marks and a note, then the session ends (deleted from the store, as an expiry or a
    // logout elsewhere does) before Enter.
    press(&c, &['a', 'c', '/']).await;
    let mut typed = KeyActions::new("keyboard".into());
    for ch in "sink half hidden".chars() {
        typed = typed
            .then(KeyAction::Down { value: ch })
            .then(KeyAction::Up { value: ch });
    }
    c.perform_actions(typed).await.unwrap();
    t.store
        .raw_execute("DELETE FROM sessions", ())
        .await
        .unwrap();
    press(&c, &[Key::Enter.into()]).await;
    let s = wait(&c, "the session-ended notice", |s| {
        s["status"]
            .as_str()
            .is_some_and(|t| t.contains("Your session ended"))
    })
    .await;
    assert!(
        s["status"]
            .as_str()
            .unwrap()
            .contains("sign in again; your marks are kept"),
        "{s}"
    );
    assert_eq!(s["step"], first.to_string(), "the page stays on the step");
    assert_eq!(s["login"]["target"], "_blank", "{s}");
    assert!(
        s["login"]["href"]
            .as_str()
            .is_some_and(|h| h.starts_with("/login")),
        "{s}"
    );
    let kept = s["kept"].as_array().unwrap();
    assert!(
        kept.iter().any(|k| k
            .as_str()
            .is_some_and(|k| k.contains("ana") && k.ends_with(&format!(".{first}")))),
        "the marks are kept per account and step: {s}"
    );
    let stored: i64 = t
        .store
        .raw_scalar("SELECT count(*) FROM labels", ())
        .await
        .unwrap();
    assert_eq!(stored, 0);

    // Signing in again in another tab (the notice's link, the token pasted): that tab says to
    // go back; back on the first tab, the kept marks and note are saved and the page moves on.
    let here = c.window().await.unwrap();
    let other = c.new_window(true).await.unwrap();
    c.switch_to_window(other.handle).await.unwrap();
    c.goto(&format!("{base}{}", s["login"]["href"].as_str().unwrap()))
        .await
        .unwrap();
    c.find(fantoccini::Locator::Id("login-back")).await.unwrap();
    c.find(fantoccini::Locator::Id("token"))
        .await
        .unwrap()
        .send_keys(&token)
        .await
        .unwrap();
    c.find(fantoccini::Locator::Css(
        "form[action='/login'] button[type=submit]",
    ))
    .await
    .unwrap()
    .click()
    .await
    .unwrap();
    let start = Instant::now();
    while c.current_url().await.unwrap().path() != "/login/again" {
        assert!(start.elapsed() < TIMEOUT, "signed in again");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let said = c
        .find(fantoccini::Locator::Id("signed-in-again"))
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    assert!(said.contains("signed in again, ana"), "{said}");
    c.close_window().await.unwrap();
    c.switch_to_window(here).await.unwrap();
    wait(&c, "the kept save to land and the next step", |s| {
        s["step"].as_str().is_some_and(|x| x != first.to_string())
    })
    .await;
    let labels: Vec<(String, String)> = t
        .store
        .raw_rows(
            "SELECT f.letter, l.label FROM labels l JOIN frontiers f ON f.id = l.frontier_id \
             WHERE f.step_id = ? ORDER BY f.position",
            (first,),
        )
        .await
        .unwrap();
    assert_eq!(
        labels,
        [("A", "bad"), ("B", "not_bad"), ("C", "bad")].map(|(a, b)| (a.to_string(), b.to_string()))
    );
    let note: String = t
        .store
        .raw_scalar("SELECT note FROM step_notes WHERE step_id = ?", (first,))
        .await
        .unwrap();
    assert_eq!(note, "sink half hidden");
    let s = page(&c).await;
    assert_eq!(s["kept"], serde_json::json!([]), "nothing left kept: {s}");
    c.close().await.ok();
    server.abort();
}
