//! The adjudicator's and the researchers' pages in a real browser: the adjudication page draws
//! the step page's map (cropped grid, legend, letter badges) and, with 8 frontiers, fits the map,
//! every card (each with who said what) and the bar in the first screen at 1440 × 900 and
//! 1280 × 720; a letter scrolls its card into view; Enter is the page's only (a focused link or
//! button does what it says), arrow keys on a focused radio are the radio's; Save & next shows
//! the next disputed step without a page load, the focus on its question. axe-core finds no
//! WCAG 2.1 AA violation on the adjudication, agreement, calibration and progress pages.

use crate::browser::{Driver, driver, poll, press, sign_in};
use crate::browser_a11y::assert_axe_clean;
use crate::browser_screen::screenshot;
use crate::helpers::{TestData, serve_loopback, unlabelled_store};
use fantoccini::Client;
use fantoccini::key::Key;
use ptp_calib::store::Role;
use ptp_calib::store::save::{SaveRequest, Source};
use ptp_calib::web::{self, AppState, WebConfig};
use serde_json::{Value, json};

/// What the tests read of the adjudication page. `ready` is `complete` once the page's script
/// has painted the step (its pictures decoded).
async fn state(c: &Client) -> Value {
    c.execute(
        "var m = document.getElementById('adjudicate'); var cur = document.querySelector('.adj-card.current'); \
         var a = document.activeElement; var s = document.getElementById('status'); \
         return { path: location.pathname, search: location.search, \
           ready: m ? (m.dataset.ready ? document.readyState : 'painting') : document.readyState, \
           step: m ? m.dataset.step : null, current: cur ? cur.dataset.letter : null, \
           focus: a ? (a.id || a.tagName) : null, status: s ? s.textContent : null, \
           marker: window.ptpMarker || null, \
           checked: Array.prototype.map.call(document.querySelectorAll('#cards input[type=radio]:checked'), \
             function (e) { return e.closest('.adj-card').dataset.letter + '=' + e.value; }) };",
        vec![],
    )
    .await
    .unwrap_or(Value::Null)
}

async fn wait(c: &Client, what: &str, ok: impl Fn(&Value) -> bool) -> Value {
    poll(what, || state(c), ok).await
}

/// A store of `steps` steps of `frontiers` frontiers each, on the test map, labelled by ana and
/// ben: ana says the letters `ana` are bad (and is unsure about B), ben the letters `ben` (with
/// a note).
async fn disputed(steps: u32, frontiers: u32, seed: u64, ana: &[&str], ben: &[&str]) -> TestData {
    let t = unlabelled_store(steps, frontiers, seed).await;
    crate::browser_page::with_maps(&t).await;
    let ids: Vec<i64> = t
        .store
        .raw_column("SELECT id FROM steps ORDER BY id", ())
        .await
        .unwrap();
    for (name, bad) in [("ana", ana), ("ben", ben)] {
        t.store.create_account(name, Role::Annotator).await.unwrap();
        let who: i64 = t
            .store
            .raw_scalar("SELECT id FROM annotators WHERE name = ?", (name,))
            .await
            .unwrap();
        for &step in &ids {
            // Saves follow the queue: the step is handed to them first.
            t.store.give_step(step, who).await.unwrap();
            t.store
                .save_labels(SaveRequest {
                    step_id: step,
                    annotator: who,
                    per_step: 2,
                    bad: bad.iter().map(|s| s.to_string()).collect(),
                    unsure: if name == "ana" {
                        vec!["B".into()]
                    } else {
                        vec![]
                    },
                    step_unsure: false,
                    note: (name == "ben").then(|| "the door on the left is open".to_string()),
                    flag: None,
                    source: Source::Web,
                })
                .await
                .unwrap();
        }
    }
    t
}

async fn start(t: &TestData) -> (String, tokio::task::JoinHandle<std::io::Result<()>>) {
    serve_loopback(web::router(AppState::new(
        t.store.clone(),
        WebConfig::per_step(2),
    )))
    .await
}

async fn judge(driver: &Driver, t: &TestData, base: &str, name: &str, w: u32, h: u32) -> Client {
    let token = t
        .store
        .create_account(name, Role::Adjudicator)
        .await
        .unwrap();
    let c = driver.session_sized(name, w, h).await;
    sign_in(&c, &format!("{base}/login?token={token}")).await;
    wait(&c, "the adjudicator's landing page", |s| {
        s["path"] == "/adjudicate"
    })
    .await;
    c
}

async fn first_step(t: &TestData) -> i64 {
    t.store
        .adjudication_queue(false, 2)
        .await
        .unwrap()
        .first()
        .expect("a disputed step")
        .step_id
}

async fn adjudications(t: &TestData) -> Vec<(String, String)> {
    t.store
        .raw_rows(
            "SELECT f.letter, a.label FROM adjudications a JOIN frontiers f ON f.id = a.frontier_id \
             ORDER BY f.step_id, f.position",
            (),
        )
        .await
        .unwrap()
}

#[cfg_attr(
    ptp_no_browser,
    ignore = "needs chromium and chromedriver (apt-get install chromium chromium-driver)"
)]
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_adjudication_page_draws_the_step_map_and_fits_eight_cards_on_one_screen() {
    let driver = driver();
    let t = disputed(3, 8, 51, &["A", "C", "E"], &["A", "B", "F"]).await;
    let (base, server) = start(&t).await;
    let step = first_step(&t).await;
    for (name, w, h) in [
        ("adjudicate-1440", 1440, 900),
        ("adjudicate-1280", 1280, 720),
        ("adjudicate-390", 390, 844),
    ] {
        let c = judge(&driver, &t, &base, name, w, h).await;
        c.goto(&format!("{base}/adjudicate/steps/{step}"))
            .await
            .unwrap();
        wait(&c, "the step painted", |s| s["current"].is_string()).await;
        screenshot(&c, name).await;
        let r = c
            .execute(
                "window.scrollTo(0, 0); \
                 var r = function (e) { if (!e) return null; var b = e.getBoundingClientRect(); \
                   return { top: b.top, bottom: b.bottom, left: b.left, right: b.right }; }; \
                 var q = function (s) { return r(document.querySelector(s)); }; \
                 var map = document.getElementById('map'); \
                 return { vw: innerWidth, vh: innerHeight, scroll_h: document.documentElement.scrollHeight, \
                   map_tag: map ? map.tagName.toLowerCase() : null, \
                   grid: (document.querySelector('#map image.grid') || { getAttribute: function () { return null; } }).getAttribute('href'), \
                   raw_map: !!document.querySelector('img.map-img'), \
                   markers: Array.prototype.map.call(document.querySelectorAll('#map .marker'), function (m) { return m.dataset.letter + (m.classList.contains('disputed') ? '!' : ''); }), \
                   map: q('#map'), legend: q('#legend'), save: q('#save-next'), status: q('#status'), question: q('#question'), \
                   cards: Array.prototype.map.call(document.querySelectorAll('#cards .adj-card'), r), \
                   shots: Array.prototype.map.call(document.querySelectorAll('#cards .adj-card img'), r), \
                   said: Array.prototype.map.call(document.querySelectorAll('#cards .adj-card'), function (c) { \
                     return Array.prototype.map.call(c.querySelectorAll('tr[data-annotator]'), function (t) { \
                       return Array.prototype.map.call(t.cells, function (x) { return x.textContent.replace(/\\s+/g, ' ').trim(); }).join(' '); \
                     }).join(' / '); }), \
                   radios: Array.prototype.map.call(document.querySelectorAll('#cards input[type=radio]'), r) };",
                vec![],
            )
            .await
            .unwrap();
        // The step page's map: SVG over the coloured grid, a badge per frontier (disputed ones
        // marked), its legend; never the logger's map image.
        assert_eq!(r["map_tag"], "svg", "{name}: {r}");
        assert!(r["grid"].as_str().unwrap().starts_with("/grids/"), "{name}");
        assert_eq!(r["raw_map"], false);
        assert_eq!(
            r["markers"],
            json!(["A", "B!", "C!", "D", "E!", "F!", "G", "H"]),
            "{name}"
        );
        // Who said what, on every card: both names and their marks (ana unsure about B).
        let said: Vec<&str> = r["said"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_str().unwrap())
            .collect();
        assert_eq!(said.len(), 8, "{name}");
        assert_eq!(said[0], "ana bad / ben bad");
        assert_eq!(said[1], "ana not bad unsure / ben bad");
        assert_eq!(said[2], "ana bad / ben not bad");
        assert_eq!(said[3], "ana not bad / ben not bad");
        let (vw, vh) = (r["vw"].as_f64().unwrap(), r["vh"].as_f64().unwrap());
        let inside = |b: &Value| {
            let f = |k: &str| b[k].as_f64().unwrap_or(f64::NAN);
            f("top") >= -0.5
                && f("bottom") <= vh + 0.5
                && f("left") >= -0.5
                && f("right") <= vw + 0.5
        };
        if w >= 1280 {
            // One screen: nothing to scroll, every part inside it.
            assert!(r["scroll_h"].as_f64().unwrap() <= vh + 1.0, "{name}: {r}");
            for k in ["map", "legend", "save", "status", "question"] {
                assert!(
                    inside(&r[k]),
                    "{name}: {k} is off the first screen: {}",
                    r[k]
                );
            }
            for (i, b) in r["cards"].as_array().unwrap().iter().enumerate() {
                assert!(inside(b), "{name}: card {i} off the first screen: {b}");
            }
            for b in r["shots"].as_array().unwrap() {
                let h = b["bottom"].as_f64().unwrap() - b["top"].as_f64().unwrap();
                assert!(h >= 60.0, "{name}: a picture only {h} px tall");
            }
            // Cards in a grid beside the map, not one column.
            let lefts: std::collections::BTreeSet<i64> = r["cards"]
                .as_array()
                .unwrap()
                .iter()
                .map(|b| b["left"].as_f64().unwrap().round() as i64)
                .collect();
            assert!(lefts.len() >= 3, "{name}: {lefts:?}");
        } else {
            // A phone: the cards first, the map after them; radios at least 24 px.
            let first_card = r["cards"][0]["top"].as_f64().unwrap();
            assert!(
                first_card < r["map"]["top"].as_f64().unwrap(),
                "{name}: {r}"
            );
            for b in r["radios"].as_array().unwrap() {
                let s = b["right"].as_f64().unwrap() - b["left"].as_f64().unwrap();
                assert!(s >= 24.0, "{name}: a {s} px radio");
            }
        }
        c.close().await.ok();
    }
    server.abort();
}

#[cfg_attr(
    ptp_no_browser,
    ignore = "needs chromium and chromedriver (apt-get install chromium chromium-driver)"
)]
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn adjudication_keys_scroll_the_card_leave_links_and_radios_alone_and_swap_in_the_next_step()
{
    let driver = driver();
    let all: Vec<String> = (b'A'..=b'L').map(|b| (b as char).to_string()).collect();
    let all: Vec<&str> = all.iter().map(String::as_str).collect();
    // Every frontier disputed: ana says all 12 are bad, ben none.
    let t = disputed(3, 12, 52, &all, &[]).await;
    let (base, server) = start(&t).await;
    let step = first_step(&t).await;
    let page = format!("/adjudicate/steps/{step}");
    let c = judge(&driver, &t, &base, "judy", 1280, 720).await;
    c.goto(&format!("{base}{page}")).await.unwrap();
    let s = wait(&c, "the step painted", |s| s["current"] == "A").await;
    assert_eq!(s["checked"], json!([]));

    // A letter selects its card and scrolls it into view (12 cards do not fit: they scroll).
    let visible = "var c = document.getElementById('frontier-L').getBoundingClientRect(); \
                   var box = document.getElementById('cards').getBoundingClientRect(); \
                   return c.top >= box.top - 1 && c.bottom <= box.bottom + 1 && c.bottom <= innerHeight;";
    assert_eq!(
        c.execute(visible, vec![]).await.unwrap(),
        false,
        "L starts out of view"
    );
    press(&c, &['l']).await;
    wait(&c, "L selected", |s| s["current"] == "L").await;
    poll(
        "card L scrolled into view",
        || async {
            json!({ "ready": "complete", "in": c.execute(visible, vec![]).await.unwrap() })
        },
        |v| v["in"] == true,
    )
    .await;

    // Enter on a focused link does what the link says: the nav's "Adjudicate" opens the queue
    // and nothing is saved (the choice made before stays unsaved).
    press(&c, &['a', '1']).await;
    wait(&c, "A chosen bad", |s| s["checked"] == json!(["A=bad"])).await;
    c.execute(
        "document.querySelector('nav a[href=\"/adjudicate\"]').focus();",
        vec![],
    )
    .await
    .unwrap();
    press(&c, &[Key::Enter.into()]).await;
    wait(&c, "the queue", |s| s["path"] == "/adjudicate").await;
    assert!(adjudications(&t).await.is_empty(), "Enter on a link saved");

    // Arrow keys on a focused radio are the radio's: → moves B's choice from bad to not bad,
    // and the selected card stays B.
    c.goto(&format!("{base}{page}")).await.unwrap();
    wait(&c, "the step again", |s| s["current"] == "A").await;
    c.execute(
        "document.querySelector('#frontier-B input[value=bad]').focus(); \
         document.querySelector('#frontier-B input[value=bad]').click();",
        vec![],
    )
    .await
    .unwrap();
    wait(&c, "B bad, B selected", |s| {
        s["checked"] == json!(["B=bad"]) && s["current"] == "B"
    })
    .await;
    press(&c, &[Key::Right.into()]).await;
    let s = wait(&c, "B's radio moved", |s| {
        s["checked"] == json!(["B=not_bad"])
    })
    .await;
    assert_eq!(
        s["current"], "B",
        "an arrow on a radio moved the card selection"
    );

    // Enter on the focused Save button saves and stays (not "Save & next").
    c.execute("document.getElementById('save').focus();", vec![])
        .await
        .unwrap();
    press(&c, &[Key::Enter.into()]).await;
    let s = wait(&c, "saved, the same step", |s| s["search"] == "?saved=1").await;
    assert_eq!(s["path"], page.as_str());
    assert_eq!(adjudications(&t).await, [("B".into(), "not_bad".into())]);

    // Enter on the page: saved, and the next disputed step is swapped in (no page load), the
    // focus on its question.
    c.execute(
        "window.ptpMarker = 'kept'; document.activeElement.blur();",
        vec![],
    )
    .await
    .unwrap();
    press(&c, &['c', '1', Key::Enter.into()]).await;
    let s = wait(&c, "the next step", |s| {
        s["path"] != page.as_str() && s["current"].is_string()
    })
    .await;
    assert_ne!(s["step"], step.to_string());
    assert_eq!(
        s["path"],
        format!("/adjudicate/steps/{}", s["step"].as_str().unwrap())
    );
    assert_eq!(s["marker"], "kept", "a page load instead of a swap");
    assert_eq!(s["focus"], "question");
    assert_eq!(s["checked"], json!([]));
    assert_eq!(
        adjudications(&t).await,
        [("B".into(), "not_bad".into()), ("C".into(), "bad".into())]
    );
    // And again from the swapped step.
    let second = s["step"].as_str().unwrap().to_string();
    press(&c, &['1', Key::Enter.into()]).await;
    wait(&c, "the step after", |s| {
        s["step"].as_str().is_some_and(|x| x != second) || s["path"] == "/adjudicate"
    })
    .await;
    assert_eq!(adjudications(&t).await.len(), 3);
    c.close().await.ok();
    server.abort();
}

/// The swap moves in the pictures decoded ahead: every picture of the swapped-in disputed step
/// (its snapshots and the map's grid) is an element whose decoding settled before Enter, so
/// nothing is left to decode between the save's answer and the step on screen.
///
/// Mutations in `static/review.js` / `static/swap.js`, each failing here: the prefetch decoding
/// copies and the swap adopting the parsed page's own pictures (the grid and snapshots decoded
/// after Enter, or never); `usePictures` leaving the parsed pictures in place.
#[cfg_attr(
    ptp_no_browser,
    ignore = "needs chromium and chromedriver (apt-get install chromium chromium-driver)"
)]
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_swapped_in_disputed_step_shows_the_pictures_decoded_before_enter() {
    let driver = driver();
    let t = disputed(4, 3, 53, &["A"], &[]).await;
    let (base, server) = start(&t).await;
    let step = first_step(&t).await;
    let first = step.to_string();
    let c = judge(&driver, &t, &base, "judy", 1440, 900).await;
    c.goto(&format!("{base}/adjudicate/steps/{step}"))
        .await
        .unwrap();
    wait(&c, "the step painted", |s| {
        s["current"] == "A" && s["ready"] == "complete"
    })
    .await;
    crate::browser::watch_decodes(&c).await;
    c.execute("window.ptpMarker = 'kept';", vec![])
        .await
        .unwrap();
    // The first swap: the step ahead of the second is fetched while the watch runs.
    press(&c, &['1', Key::Enter.into()]).await;
    let s = wait(&c, "the second step", |s| {
        s["step"] != first.as_str() && s["ready"] == "complete"
    })
    .await;
    let second = s["step"].as_str().unwrap().to_string();
    let ahead = c
        .execute(
            "return document.getElementById('adjudicate').dataset.next;",
            vec![],
        )
        .await
        .unwrap();
    let ahead = ahead.as_str().expect("a step ahead").to_string();
    crate::browser::until_fetched_and_decoded(&c, &ahead).await;
    press(&c, &['1', Key::Enter.into()]).await;
    let s = wait(&c, "the third step", |s| {
        s["step"] != first.as_str() && s["step"] != second.as_str() && s["ready"] == "complete"
    })
    .await;
    assert_eq!(s["marker"], "kept", "a page load instead of a swap");
    assert_eq!(s["path"], ahead);
    let got =
        crate::browser::pictures_decoded_after_enter(&c, "adjudicate", "ptp.adj.paints").await;
    assert_eq!(got["step"], got["recorded"], "{got}");
    assert_eq!(got["pictures"], 4, "three snapshots and the grid: {got}");
    assert_eq!(got["late"], json!([]), "decoded after Enter: {got}");
    assert_eq!(adjudications(&t).await.len(), 2);
    c.close().await.ok();
    server.abort();
}

#[cfg_attr(
    ptp_no_browser,
    ignore = "needs chromium and chromedriver (apt-get install chromium chromium-driver)"
)]
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_adjudication_agreement_calibration_and_progress_pages_pass_axe() {
    let driver = driver();
    let t = disputed(4, 6, 53, &["A", "C"], &["A", "B", "D"]).await;
    let (base, server) = start(&t).await;
    let step = first_step(&t).await;
    let c = judge(&driver, &t, &base, "judy", 1440, 900).await;
    c.goto(&format!("{base}/adjudicate/steps/{step}"))
        .await
        .unwrap();
    wait(&c, "the step painted", |s| s["current"].is_string()).await;
    assert_axe_clean(&c, "adjudication page").await;
    // A decision, so the agreement page has one to compare annotators against.
    press(&c, &['1', '2', Key::Enter.into()]).await;
    let first = step.to_string();
    wait(&c, "the next step", |s| {
        s["step"].as_str().is_some_and(|x| x != first)
    })
    .await;
    c.goto(&format!("{base}/adjudicate")).await.unwrap();
    wait(&c, "the queue", |s| s["path"] == "/adjudicate").await;
    assert_axe_clean(&c, "adjudication queue").await;
    c.close().await.ok();

    let root = t.store.create_account("root", Role::Admin).await.unwrap();
    let a = driver.session_sized("a11y-review", 1440, 900).await;
    sign_in(&a, &format!("{base}/login?token={root}")).await;
    wait(&a, "progress", |s| s["path"] == "/progress").await;
    let pace = a
        .execute(
            "return document.querySelectorAll('#annotators svg.bars').length;",
            vec![],
        )
        .await
        .unwrap();
    assert_eq!(pace, 2, "a time-per-step histogram for ana and ben");
    screenshot(&a, "progress-1440").await;
    assert_axe_clean(&a, "progress").await;
    for (path, name) in [("/agreement", "agreement"), ("/calibration", "calibration")] {
        a.goto(&format!("{base}{path}")).await.unwrap();
        wait(&a, name, |s| s["path"] == path).await;
        screenshot(&a, &format!("{name}-1440")).await;
        assert_axe_clean(&a, name).await;
    }
    let hist = a
        .execute(
            "return document.querySelectorAll('#scores svg.hist rect.bin').length;",
            vec![],
        )
        .await
        .unwrap();
    assert!(hist.as_u64().unwrap() > 0, "the score histograms are drawn");
    a.close().await.ok();
    server.abort();
}
