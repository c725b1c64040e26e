//! The step page on one screen, measured in a real browser: with 8
//! frontiers the map and every card fit the first screen at 1440 × 900, 1280 × 720 and
//! 1280 × 720 at 150 % zoom (853 × 480 CSS pixels at device scale 1.5), with the bar — save
//! status, the step's tally, the buttons, the keys — at the bottom; on a 390 × 844 phone the
//! cards come first and the map is a tap away, a tap on a picture marks it, checkboxes are at
//! least 24 px; the status reacts on the first screen to a 409 and to a stalled save; how to
//! label is on the first screen and the guidelines open on a first visit; steps are numbered
//! from 1 with a short episode label; Backspace saves nothing; a marker click toggles; an early
//! Enter is dropped with a sign.

use crate::browser::{Driver, TIMEOUT, driver, poll, press, sign_in, sign_in_first_time};
use crate::helpers::{TestData, serve_loopback, unlabelled_store};
use fantoccini::Client;
use fantoccini::key::Key;
use ptp_calib::store::Role;
use ptp_calib::web::{self, AppState, WebConfig};
use serde_json::{Value, json};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

async fn page(c: &Client) -> Value {
    c.execute(
        "var m = document.getElementById('step'); var s = document.getElementById('status'); \
         return { path: location.pathname, ready: m && !m.dataset.ready ? 'guarded' : document.readyState, \
           step: m ? m.dataset.step : null, status: s ? s.textContent : null, \
           checked: Array.prototype.map.call(document.querySelectorAll('input[name=bad]:checked'), function (e) { return e.value; }), \
           guide: (document.getElementById('guidelines') || {}).open || false };",
        vec![],
    )
    .await
    .unwrap_or(Value::Null)
}

async fn wait(c: &Client, what: &str, ok: impl Fn(&Value) -> bool) -> Value {
    poll(what, || page(c), ok).await
}

/// Rectangles of what must be on the first screen, in CSS pixels of the viewport, with the
/// page scrolled to the top.
async fn rects(c: &Client) -> Value {
    c.execute(
        "window.scrollTo(0, 0); \
         var r = function (e) { if (!e) return null; var b = e.getBoundingClientRect(); \
           return { top: b.top, bottom: b.bottom, left: b.left, right: b.right, width: b.width, height: b.height }; }; \
         var q = function (s) { return r(document.querySelector(s)); }; \
         return { vw: innerWidth, vh: innerHeight, scroll_h: document.documentElement.scrollHeight, \
           map: q('#map'), bar: q('#bar'), status: q('#status'), save: q('#save-next'), tally: q('#tally'), howto: q('#howto'), \
           note: q('#note'), flag: q('#flag'), unsure_step: q('#step-unsure'), map_open: q('#map-open'), \
           cards: Array.prototype.map.call(document.querySelectorAll('#cards .card'), r), \
           shots: Array.prototype.map.call(document.querySelectorAll('#cards .card img'), r), \
           boxes: Array.prototype.map.call(document.querySelectorAll('#cards input[name=unsure]'), r), \
           keys: document.querySelectorAll('#bar kbd').length, \
           where: (document.getElementById('where') || {}).textContent };",
        vec![],
    )
    .await
    .unwrap()
}

/// With `PTP_SCREENSHOTS=DIR`, saves what the browser shows as `DIR/NAME.png` (the docs'
/// pictures come from here).
pub(crate) async fn screenshot(c: &Client, name: &str) {
    if let Some(dir) = std::env::var_os("PTP_SCREENSHOTS") {
        let png = c.screenshot().await.unwrap();
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(std::path::Path::new(&dir).join(format!("{name}.png")), png).unwrap();
    }
}

fn within(r: &Value, vh: f64, vw: f64) -> bool {
    let f = |k: &str| r[k].as_f64().unwrap_or(f64::NAN);
    f("top") >= -0.5 && f("bottom") <= vh + 0.5 && f("left") >= -0.5 && f("right") <= vw + 0.5
}

/// A new annotator `name` signed in to `base` in a browser session at `width` × `height` CSS
/// pixels and `scale` device pixels per CSS pixel, once their first step is on screen and set up.
async fn on_first_step(
    driver: &Driver,
    t: &TestData,
    base: &str,
    name: &str,
    (width, height, scale): (u32, u32, f64),
) -> Client {
    let token = t.store.create_account(name, Role::Annotator).await.unwrap();
    let c = driver.session_scaled(name, width, height, scale).await;
    sign_in(&c, &format!("{base}/login?token={token}")).await;
    wait(&c, "the first step", |s| {
        s["step"].is_string() && s["ready"] == "complete"
    })
    .await;
    c
}

async fn start(
    t: &TestData,
    per_step: u32,
    stall: Option<Arc<AtomicBool>>,
) -> (String, tokio::task::JoinHandle<std::io::Result<()>>) {
    let mut app = web::router(AppState::new(
        t.store.clone(),
        WebConfig::per_step(per_step),
    ));
    if let Some(flag) = stall {
        // A server that stalls step saves while the flag is up (a slow disk, a lock).
        app = app.layer(axum::middleware::from_fn(
            move |req: axum::extract::Request, next: axum::middleware::Next| {
                let flag = flag.clone();
                async move {
                    let save = req.method() == axum::http::Method::POST
                        && req.uri().path().starts_with("/steps/")
                        && !req.uri().path().ends_with("/lease");
                    while save && flag.load(Ordering::SeqCst) {
                        tokio::time::sleep(Duration::from_millis(20)).await;
                    }
                    next.run(req).await
                }
            },
        ));
    }
    serve_loopback(app).await
}

#[cfg_attr(
    ptp_no_browser,
    ignore = "needs chromium and chromedriver (apt-get install chromium chromium-driver)"
)]
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_map_and_eight_cards_fit_the_first_screen_with_the_bar_at_the_bottom() {
    let driver = driver();
    let t = unlabelled_store(4, 8, 41).await;
    crate::browser_page::with_maps(&t).await;
    let (base, server) = start(&t, 2, None).await;
    for (name, w, h, scale) in [
        ("desk-1440", 1440, 900, 1.0),
        ("desk-1280", 1280, 720, 1.0),
        ("desk-1280-150", 853, 480, 1.5),
    ] {
        let c = on_first_step(&driver, &t, &base, name, (w, h, scale)).await;
        let r = rects(&c).await;
        screenshot(&c, name).await;
        let (vw, vh) = (r["vw"].as_f64().unwrap(), r["vh"].as_f64().unwrap());
        assert_eq!((vw, vh), (f64::from(w), f64::from(h)), "{name}: {r}");
        for k in [
            "map",
            "bar",
            "status",
            "save",
            "tally",
            "howto",
            "note",
            "flag",
            "unsure_step",
        ] {
            assert!(
                within(&r[k], vh, vw),
                "{name}: {k} is not on the first screen: {}",
                r[k]
            );
        }
        let cards = r["cards"].as_array().unwrap();
        assert_eq!(cards.len(), 8);
        for (i, card) in cards.iter().enumerate() {
            assert!(
                within(card, vh, vw),
                "{name}: card {i} is not on the first screen: {card}"
            );
            let shot = &r["shots"][i];
            assert!(
                shot["height"].as_f64().unwrap() >= 40.0,
                "{name}: card {i}'s picture is too small to judge: {shot}"
            );
        }
        // The bar is at the bottom of the screen, the cards above it.
        let bar_top = r["bar"]["top"].as_f64().unwrap();
        assert!(
            r["bar"]["bottom"].as_f64().unwrap() >= vh - 2.0,
            "{name}: {}",
            r["bar"]
        );
        assert!(
            cards
                .iter()
                .all(|c| c["bottom"].as_f64().unwrap() <= bar_top + 0.5),
            "{name}"
        );
        assert!(
            r["map"]["bottom"].as_f64().unwrap() <= bar_top + 0.5,
            "{name}: {}",
            r["map"]
        );
        assert!(
            r["keys"].as_u64().unwrap() >= 5,
            "{name}: the key hints are in the bar"
        );
        // One step numbering, from 1; a short episode label, not the logger's id.
        let place = r["where"].as_str().unwrap();
        let n: Vec<i64> = place
            .strip_prefix("step ")
            .and_then(|p| p.split(" · ").next())
            .map(|p| p.split(" of ").filter_map(|x| x.parse().ok()).collect())
            .unwrap_or_default();
        assert!(n.len() == 2 && n[0] >= 1 && n[0] <= n[1], "{name}: {place}");
        c.close().await.ok();
    }
    server.abort();
}

#[cfg_attr(
    ptp_no_browser,
    ignore = "needs chromium and chromedriver (apt-get install chromium chromium-driver)"
)]
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn on_a_phone_the_cards_come_first_a_tap_marks_and_the_map_is_a_tap_away() {
    let driver = driver();
    let t = unlabelled_store(3, 6, 42).await;
    crate::browser_page::with_maps(&t).await;
    let (base, server) = start(&t, 2, None).await;
    let token = t
        .store
        .create_account("ana", Role::Annotator)
        .await
        .unwrap();
    let c = driver.session_sized("phone", 390, 844).await;
    sign_in(&c, &format!("{base}/login?token={token}")).await;
    wait(&c, "the first step", |s| {
        s["step"].is_string() && s["ready"] == "complete"
    })
    .await;
    let r = rects(&c).await;
    screenshot(&c, "phone-390").await;
    let vh = r["vh"].as_f64().unwrap();
    let first_card = &r["cards"][0];
    assert!(
        within(first_card, vh, 390.0),
        "card A on the first screen: {first_card}"
    );
    assert!(
        r["map"]["top"].as_f64().unwrap() > r["cards"][5]["top"].as_f64().unwrap(),
        "the cards come before the map: {r}"
    );
    assert!(
        within(&r["map_open"], vh, 390.0),
        "the map button: {}",
        r["map_open"]
    );
    assert!(
        within(&r["status"], vh, 390.0),
        "the status: {}",
        r["status"]
    );
    for b in r["boxes"].as_array().unwrap() {
        assert!(
            b["width"].as_f64().unwrap() >= 24.0 && b["height"].as_f64().unwrap() >= 24.0,
            "{b}"
        );
    }
    // A tap on the picture marks the frontier (the zoom has its own control).
    c.find(fantoccini::Locator::Css("#card-B img"))
        .await
        .unwrap()
        .click()
        .await
        .unwrap();
    let s = wait(&c, "B marked by a tap", |s| s["checked"] == json!(["B"])).await;
    assert_eq!(s["status"], "unsaved changes");
    let zoom_open = || async {
        c.execute("return document.getElementById('lightbox').open;", vec![])
            .await
            .unwrap()
    };
    assert_eq!(
        zoom_open().await,
        false,
        "a tap on the picture does not zoom"
    );
    c.find(fantoccini::Locator::Css("#card-B .zoom"))
        .await
        .unwrap()
        .click()
        .await
        .unwrap();
    assert_eq!(zoom_open().await, true, "the zoom has its own control");
    press(&c, &[Key::Escape.into()]).await;
    c.find(fantoccini::Locator::Id("map-open"))
        .await
        .unwrap()
        .click()
        .await
        .unwrap();
    let title = c
        .execute(
            "return document.getElementById('lightbox-title').textContent;",
            vec![],
        )
        .await
        .unwrap();
    assert!(title.as_str().unwrap().starts_with("map"), "{title}");
    c.close().await.ok();
    server.abort();
}

#[cfg_attr(
    ptp_no_browser,
    ignore = "needs chromium and chromedriver (apt-get install chromium chromium-driver)"
)]
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_status_on_the_first_screen_reacts_to_a_refusal_and_to_a_stalled_save() {
    let driver = driver();
    let t = unlabelled_store(3, 6, 43).await;
    let stall = Arc::new(AtomicBool::new(false));
    let (base, server) = start(&t, 1, Some(stall.clone())).await;
    let token = t
        .store
        .create_account("ana", Role::Annotator)
        .await
        .unwrap();
    let ben = t
        .store
        .create_account("ben", Role::Annotator)
        .await
        .unwrap();
    let c = driver.session_sized("status", 1440, 900).await;
    sign_in(&c, &format!("{base}/login?token={token}")).await;
    let s = wait(&c, "the first step", |s| {
        s["step"].is_string() && s["ready"] == "complete"
    })
    .await;
    let first: i64 = s["step"].as_str().unwrap().parse().unwrap();
    let on_screen = |c: &Client| {
        let c = c.clone();
        async move {
            let r = rects(&c).await;
            within(
                &r["status"],
                r["vh"].as_f64().unwrap(),
                r["vw"].as_f64().unwrap(),
            )
        }
    };

    // A stalled save: "saving…" at once, on the first screen; then the next step.
    stall.store(true, Ordering::SeqCst);
    press(&c, &['a', Key::Enter.into()]).await;
    let started = Instant::now();
    wait(&c, "saving…", |s| s["status"] == "saving…").await;
    assert!(started.elapsed() < Duration::from_secs(2));
    assert!(
        on_screen(&c).await,
        "the saving status is on the first screen"
    );
    tokio::time::sleep(Duration::from_millis(800)).await;
    assert_eq!(
        page(&c).await["status"],
        "saving…",
        "still saying so while stalled"
    );
    stall.store(false, Ordering::SeqCst);
    let s = wait(&c, "the next step", |s| {
        s["step"].as_str().is_some_and(|x| x != first.to_string()) && s["ready"] == "complete"
    })
    .await;
    let second: i64 = s["step"].as_str().unwrap().parse().unwrap();

    // A refusal: another annotator took the step's only slot meanwhile (ana's lease gone).
    t.store
        .raw_execute("DELETE FROM step_leases WHERE step_id = ?", (second,))
        .await
        .unwrap();
    let http = reqwest::Client::new();
    let put = http
        .put(format!("{base}/api/steps/{second}/labels"))
        .bearer_auth(&ben)
        .json(&json!({"bad": []}))
        .send()
        .await
        .unwrap();
    // Ben may only save a step the queue gave him: ask it first.
    let put = if put.status() == reqwest::StatusCode::CONFLICT {
        let start = Instant::now();
        loop {
            let next: Value = http
                .get(format!("{base}/api/next"))
                .bearer_auth(&ben)
                .send()
                .await
                .unwrap()
                .json()
                .await
                .unwrap();
            if next["step_id"] == second {
                break;
            }
            assert!(
                start.elapsed() < TIMEOUT,
                "ben never got step {second}: {next}"
            );
            let s = next["step_id"].as_i64().unwrap();
            http.put(format!("{base}/api/steps/{s}/labels"))
                .bearer_auth(&ben)
                .json(&json!({"bad": []}))
                .send()
                .await
                .unwrap();
        }
        http.put(format!("{base}/api/steps/{second}/labels"))
            .bearer_auth(&ben)
            .json(&json!({"bad": []}))
            .send()
            .await
            .unwrap()
    } else {
        put
    };
    assert!(put.status().is_success(), "{}", put.status());
    press(&c, &['b', Key::Enter.into()]).await;
    let s = wait(&c, "the refusal", |s| {
        s["status"]
            .as_str()
            .is_some_and(|t| t.starts_with("not saved: "))
    })
    .await;
    assert!(
        s["status"]
            .as_str()
            .unwrap()
            .contains("this step is not open to you"),
        "{s}"
    );
    assert!(on_screen(&c).await, "the refusal is on the first screen");
    c.close().await.ok();
    server.abort();
}

#[cfg_attr(
    ptp_no_browser,
    ignore = "needs chromium and chromedriver (apt-get install chromium chromium-driver)"
)]
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_guidelines_open_on_a_first_visit_and_teach_bad_with_pictures() {
    let driver = driver();
    let t = unlabelled_store(2, 3, 44).await;
    let (base, server) = start(&t, 2, None).await;
    let token = t
        .store
        .create_account("ana", Role::Annotator)
        .await
        .unwrap();
    let c = driver.session_sized("first-visit", 1440, 900).await;
    sign_in_first_time(&c, &format!("{base}/login?token={token}")).await;
    let s = wait(&c, "the guidelines on the first step", |s| {
        s["guide"] == true
    })
    .await;
    assert!(s["step"].is_string());
    let guide: Value = c
        .execute(
            "var g = document.getElementById('guidelines'); \
             return { text: g.textContent.replace(/\\s+/g, ' '), \
               pictures: Array.prototype.map.call(g.querySelectorAll('.example img'), function (i) { \
                 return { src: i.getAttribute('src'), w: i.naturalWidth, bad: !!i.closest('.bad-example') }; }), \
               maps: g.querySelectorAll('.example svg.mini-map').length };",
            vec![],
        )
        .await
        .unwrap();
    let text = guide["text"].as_str().unwrap();
    for want in [
        "given the question and what the map already shows",
        "Irrelevant",
        "Nothing new, given the map",
        "already shows explored",
        "dead end",
        "Not bad.",
    ] {
        assert!(
            text.contains(want),
            "{want:?} not in the guidelines: {text}"
        );
    }
    let pictures = guide["pictures"].as_array().unwrap();
    assert_eq!(pictures.len(), 5, "{guide}");
    assert_eq!(
        pictures.iter().filter(|p| p["bad"] == true).count(),
        4,
        "two of each kind"
    );
    for p in pictures {
        assert_eq!(p["w"], 320, "a picture that loaded: {p}");
    }
    assert_eq!(guide["maps"], 2, "the nothing-new examples show their map");
    // Esc closes them (letters do nothing meanwhile); after a reload they stay closed, and
    // `?` is one key away; "how to label" is on the first screen all along.
    press(&c, &['a', Key::Escape.into()]).await;
    let s = wait(&c, "the guidelines closed", |s| s["guide"] == false).await;
    assert_eq!(s["checked"], json!([]));
    c.refresh().await.unwrap();
    let s = wait(&c, "the step again", |s| {
        s["ready"] == "complete" && s["step"].is_string()
    })
    .await;
    assert_eq!(s["guide"], false);
    let r = rects(&c).await;
    assert!(within(
        &r["howto"],
        r["vh"].as_f64().unwrap(),
        r["vw"].as_f64().unwrap()
    ));
    press(&c, &['?']).await;
    wait(&c, "the guidelines again", |s| s["guide"] == true).await;
    c.close().await.ok();
    server.abort();
}

#[cfg_attr(
    ptp_no_browser,
    ignore = "needs chromium and chromedriver (apt-get install chromium chromium-driver)"
)]
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn backspace_saves_nothing_a_marker_click_toggles_and_an_early_enter_shows_a_sign() {
    let driver = driver();
    let t = unlabelled_store(4, 3, 45).await;
    crate::browser_page::with_maps(&t).await;
    t.store
        .raw_execute(
            "UPDATE episodes SET episode_id = printf('2b70c1e2-8f4a-4c1d-9a77-%012d', id)",
            (),
        )
        .await
        .unwrap();
    let (base, server) = start(&t, 2, None).await;
    let token = t
        .store
        .create_account("ana", Role::Annotator)
        .await
        .unwrap();
    let c = driver.session_sized("small-ones", 1440, 900).await;
    sign_in(&c, &format!("{base}/login?token={token}")).await;
    let s = wait(&c, "the first step", |s| {
        s["step"].is_string() && s["ready"] == "complete"
    })
    .await;
    let first: i64 = s["step"].as_str().unwrap().parse().unwrap();
    let label: Value = c
        .execute(
            "return [document.getElementById('where').textContent, document.title, \
               document.getElementById('step').textContent.indexOf('0123456789ab') >= 0];",
            vec![],
        )
        .await
        .unwrap();
    let place = label[0].as_str().unwrap();
    assert!(
        place.starts_with("step 1 of ") && place.ends_with(" · episode 2b70c1e2"),
        "{label}"
    );
    assert!(
        label[1].as_str().unwrap().starts_with("Step 1 of "),
        "{label}"
    );
    assert_eq!(
        label[2], false,
        "the full episode id is not on the page: {label}"
    );

    // A click on a map marker toggles its frontier (and does not jump the page).
    c.find(fantoccini::Locator::Css("#marker-B"))
        .await
        .unwrap()
        .click()
        .await
        .unwrap();
    let s = wait(&c, "B marked from the map", |s| {
        s["checked"] == json!(["B"])
    })
    .await;
    let scrolled = c.execute("return window.scrollY;", vec![]).await.unwrap();
    assert_eq!(scrolled, 0, "{s}");
    c.find(fantoccini::Locator::Css("#marker-B"))
        .await
        .unwrap()
        .click()
        .await
        .unwrap();
    wait(&c, "B unmarked from the map", |s| s["checked"] == json!([])).await;
    press(&c, &[Key::Enter.into()]).await;
    let s = wait(&c, "the second step", |s| {
        s["step"].as_str().is_some_and(|x| x != first.to_string()) && s["ready"] == "complete"
    })
    .await;
    let second: i64 = s["step"].as_str().unwrap().parse().unwrap();

    // Half-labelled, Backspace: back to the first step, nothing of the second saved; the
    // marks are kept and come back with the step.
    press(&c, &['a', 'c', Key::Backspace.into()]).await;
    wait(&c, "back on the first step", |s| {
        s["step"].as_str() == Some(first.to_string().as_str()) && s["ready"] == "complete"
    })
    .await;
    let saved: i64 = t
        .store
        .raw_scalar(
            "SELECT count(*) FROM labels l JOIN frontiers f ON f.id = l.frontier_id WHERE f.step_id = ?",
            (second,),
        )
        .await
        .unwrap();
    assert_eq!(saved, 0, "Backspace saved the half-labelled step");
    c.goto(&format!("{base}/steps/{second}")).await.unwrap();
    let s = wait(&c, "the second step again", |s| {
        s["step"].as_str() == Some(second.to_string().as_str()) && s["ready"] == "complete"
    })
    .await;
    assert_eq!(
        s["checked"],
        json!(["A", "C"]),
        "the kept marks are back: {s}"
    );
    assert!(s["status"].as_str().unwrap().contains("kept"), "{s}");

    // An Enter before the step is ready is dropped, with a sign: Enter saves this step (its
    // kept marks), and a second Enter the moment the next one is swapped in is not taken.
    let third = c
        .execute_async(
            "var done = arguments[arguments.length - 1]; \
             var from = document.getElementById('step').dataset.step; \
             var enter = function () { document.dispatchEvent(new KeyboardEvent('keydown', { key: 'Enter', bubbles: true })); }; \
             enter(); \
             (function watch() { var m = document.getElementById('step'); \
               if (m && m.dataset.step !== from && m.dataset.live) { \
                 var early = !m.dataset.ready; enter(); done({ step: m.dataset.step, early: early }); } \
               else requestAnimationFrame(watch); })();",
            vec![],
        )
        .await
        .unwrap();
    assert_eq!(third["early"], true, "{third}");
    let s = poll(
        "the early-Enter sign",
        || page(&c),
        |s| {
            s["status"]
                .as_str()
                .is_some_and(|t| t.contains("Enter not taken"))
        },
    )
    .await;
    assert_eq!(s["step"], third["step"], "the early Enter did not move on");
    c.close().await.ok();
    server.abort();
}

/// Every box of the step page, rounded to a tenth of a pixel: the page, the question, the map,
/// the work area, each card and its parts, the bar.
async fn boxes(c: &Client) -> Value {
    c.execute(
        "window.scrollTo(0, 0); \
         var r = function (e) { var b = e.getBoundingClientRect(); \
           return [b.x, b.y, b.width, b.height].map(function (v) { return Math.round(v * 10) / 10; }); }; \
         var q = function (s) { return Array.prototype.map.call(document.querySelectorAll(s), r); }; \
         return { page: document.documentElement.scrollHeight, \
           boxes: ['main.step', '#step-form', '.question', '.map-svg', '.work', '.cards', '.card', \
                   '.card .pick', '.card .shot', '.card img', '.card .foot', '.bar'].map(q) };",
        vec![],
    )
    .await
    .unwrap()
}

/// The step page's desk layout gives the screen-sized parts (the page, the form, the work area,
/// a card's picture area) a flex basis of 0, which spares the browser measuring their content
/// first. It must give the same sizes as `auto`: every box is compared with the one `auto`
/// gives, for 1 to 13 frontiers, on a desk screen, a short one and a phone.
#[cfg_attr(
    ptp_no_browser,
    ignore = "needs chromium and chromedriver (apt-get install chromium chromium-driver)"
)]
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_flex_basis_of_the_desk_layout_moves_no_box() {
    let driver = driver();
    for frontiers in [1, 3, 8, 10, 13] {
        let t = unlabelled_store(1, frontiers, 60 + u64::from(frontiers)).await;
        crate::browser_page::with_maps(&t).await;
        // Three annotators a step: one account for each screen gets the same step.
        let (base, server) = start(&t, 3, None).await;
        for (w, h) in [(1440, 900), (853, 480), (390, 844)] {
            let name = format!("basis-{frontiers}-{w}");
            let c = on_first_step(&driver, &t, &base, &name, (w, h, 1.0)).await;
            let ours = boxes(&c).await;
            // Through the style sheet's object model: the page's content security policy
            // refuses a <style> element added by a script.
            let rule = c
                .execute(
                    "var sheet = Array.prototype.find.call(document.styleSheets, \
                       function (s) { return s.href && s.href.indexOf('/static/app.css') >= 0; }); \
                     sheet.insertRule('main.step, #step-form, .work, .card .pick, .card .shot \
                       { flex-basis: auto !important; }', sheet.cssRules.length); \
                     return sheet.cssRules[sheet.cssRules.length - 1].cssText;",
                    vec![],
                )
                .await
                .unwrap();
            assert!(
                rule.as_str()
                    .unwrap()
                    .contains("flex-basis: auto !important"),
                "{rule}"
            );
            let auto = boxes(&c).await;
            assert_eq!(
                ours, auto,
                "{frontiers} frontiers at {w} × {h}: a box moved with flex-basis auto"
            );
            c.close().await.ok();
        }
        server.abort();
    }
}
