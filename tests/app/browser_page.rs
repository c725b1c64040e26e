//! Real-browser tests of the annotator's page (issue 15): a held Enter saves one step at most,
//! a letter key toggles its frontier even when it is F, skip brings the step back later, unsure
//! and a note reach the adjudicator, the zoom works by keyboard, Enter on a focused button does
//! what the button says, and the client-side swap keeps Back and reload right.

use crate::browser::{Driver, TIMEOUT, driver, poll, press};
use crate::helpers::{serve_loopback, unlabelled_store};
use fantoccini::Client;
use fantoccini::actions::{InputSource, KeyAction, KeyActions};
use fantoccini::key::Key;
use ptp_calib::store::{Role, Store};
use ptp_calib::web::{self, AppState, WebConfig};
use serde_json::{Value, json};
use std::time::{Duration, Instant};

/// The step page as the tests read it; `ready` is `guarded` until the page takes Enter.
async fn page(c: &Client) -> Value {
    c.execute(
        "var m = document.getElementById('step'); var s = document.getElementById('status'); \
         var lb = document.getElementById('lightbox'); var g = document.getElementById('guidelines'); \
         return { path: location.pathname, \
           ready: m && !m.dataset.ready ? 'guarded' : document.readyState, \
           step: m ? m.dataset.step : null, \
           checked: Array.prototype.map.call(document.querySelectorAll('input[name=bad]:checked'), function (e) { return e.value; }), \
           unsure: Array.prototype.map.call(document.querySelectorAll('input[name=unsure]:checked'), function (e) { return e.value; }), \
           status: s ? s.textContent : null, \
           zoom: lb && lb.open ? document.getElementById('lightbox-title').textContent : null, \
           focus: document.activeElement ? document.activeElement.id : null, \
           guidelines: g ? g.open : null, \
           swapped: window.ptpTestMark === 1, \
           nothing: !!document.getElementById('nothing-left') };",
        vec![],
    )
    .await
    .unwrap_or(Value::Null)
}

async fn wait(c: &Client, what: &str, ok: impl Fn(&Value) -> bool) -> Value {
    poll(what, || page(c), ok).await
}

fn step_id(v: &Value) -> i64 {
    v["step"]
        .as_str()
        .and_then(|s| s.parse().ok())
        .unwrap_or(-1)
}

/// A server on `store` and a signed-in browser on the first step page.
async fn start(
    driver: &Driver,
    store: &Store,
    name: &str,
) -> (
    Client,
    String,
    Value,
    tokio::task::JoinHandle<std::io::Result<()>>,
) {
    let app = web::router(AppState::new(store.clone(), WebConfig::default()));
    let (base, server) = serve_loopback(app).await;
    let token = store.create_account(name, Role::Annotator).await.unwrap();
    let c = driver.session(name).await;
    crate::browser::sign_in(&c, &format!("{base}/login?token={token}")).await;
    let s = wait(&c, "the first step", |s| {
        s["path"].as_str().is_some_and(|p| p.starts_with("/steps/"))
    })
    .await;
    (c, base, s, server)
}

/// Gives every synthetic step an occupancy grid (a 20 × 20 room), an agent and frontier cells,
/// so the page draws its map.
pub(crate) async fn with_maps(t: &crate::helpers::TestData) {
    let rows: Vec<String> = (0..20)
        .map(|r| {
            (0..20)
                .map(|c| match (r, c) {
                    (0 | 19, _) | (_, 0 | 19) => '?',
                    (1 | 18, _) | (_, 1 | 18) => '#',
                    _ => '.',
                })
                .collect()
        })
        .collect();
    let refs: Vec<&str> = rows.iter().map(String::as_str).collect();
    let grid = ptp_calib::calib::grid::Grid::from_rows(&refs, 0.1).unwrap();
    let png = ptp_calib::images::grid_to_png(&grid);
    let sha = hex::encode(<sha2::Sha256 as sha2::Digest>::digest(&png));
    let path = t.data.image_path(&sha);
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    std::fs::write(&path, &png).unwrap();
    t.store
        .raw_execute(
            "INSERT INTO images (sha256, mime, width, height, size_bytes) VALUES (?, 'image/png', 20, 20, ?)",
            (&sha, png.len() as i64),
        )
        .await
        .unwrap();
    t.store
        .raw_execute(
            "UPDATE steps SET occupancy_sha256 = ?, resolution_m = 0.1, agent_row = 10, agent_col = 10, \
             trajectory_json = '[[14,10],[12,10]]'",
            (&sha,),
        )
        .await
        .unwrap();
    t.store
        .raw_execute(
            "UPDATE frontiers SET cell_row = 2 + position * 5, cell_col = 17",
            (),
        )
        .await
        .unwrap();
}

async fn labelled_steps(store: &Store, name: &str) -> Vec<i64> {
    store
        .raw_column(
            "SELECT DISTINCT f.step_id FROM labels l JOIN frontiers f ON f.id = l.frontier_id \
             JOIN annotators a ON a.id = l.annotator_id WHERE a.name = ? ORDER BY 1",
            (name,),
        )
        .await
        .unwrap()
}

async fn keys(c: &Client, actions: Vec<KeyAction>) {
    let mut a = KeyActions::new("keyboard".into());
    for k in actions {
        a = a.then(k);
    }
    c.perform_actions(a).await.unwrap();
}

#[cfg_attr(
    ptp_no_browser,
    ignore = "needs chromium and chromedriver (apt-get install chromium chromium-driver)"
)]
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_held_enter_saves_one_step_at_most() {
    let driver = driver();
    let t = unlabelled_store(8, 3, 11).await;
    let (c, _, first, server) = start(&driver, &t.store, "ana").await;
    let first = step_id(&first);
    // Enter goes down and stays down: the browser repeats it (20 repeats over a second, as a
    // held key does), then it comes up.
    keys(
        &c,
        vec![KeyAction::Down {
            value: Key::Enter.into(),
        }],
    )
    .await;
    for _ in 0..20 {
        c.execute(
            "document.dispatchEvent(new KeyboardEvent('keydown', \
               { key: 'Enter', code: 'Enter', repeat: true, bubbles: true }));",
            vec![],
        )
        .await
        .unwrap();
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    keys(
        &c,
        vec![KeyAction::Up {
            value: Key::Enter.into(),
        }],
    )
    .await;
    let s = wait(&c, "the next step", |s| {
        step_id(s) != first && s["ready"] == "complete"
    })
    .await;
    // Give any stray save time to land before counting.
    tokio::time::sleep(Duration::from_millis(600)).await;
    assert_eq!(
        labelled_steps(&t.store, "ana").await,
        vec![first],
        "one step saved: {s}"
    );
    assert_eq!(s["status"], "step 1 saved ✓", "steps are numbered from 1");
    c.close().await.ok();
    server.abort();
}

#[cfg_attr(
    ptp_no_browser,
    ignore = "needs chromium and chromedriver (apt-get install chromium chromium-driver)"
)]
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_letter_f_toggles_frontier_f_and_commands_are_not_letters() {
    let driver = driver();
    // Six frontiers: A to F.
    let t = unlabelled_store(2, 6, 12).await;
    let (c, _, first, server) = start(&driver, &t.store, "ana").await;
    assert_eq!(first["checked"], json!([]));
    press(&c, &['f']).await;
    wait(&c, "F marked bad", |s| {
        s["checked"] == json!(["F"]) && s["status"] == "unsaved changes"
    })
    .await;
    // Toggled back to what is saved: no unsaved changes.
    press(&c, &['f']).await;
    wait(&c, "F unmarked", |s| {
        s["checked"] == json!([]) && s["status"] == "not labelled yet"
    })
    .await;
    // Shift+letter: unsure about that frontier; `?` folds the guidelines, remembered.
    keys(
        &c,
        vec![
            KeyAction::Down {
                value: Key::Shift.into(),
            },
            KeyAction::Down { value: 'F' },
            KeyAction::Up { value: 'F' },
            KeyAction::Up {
                value: Key::Shift.into(),
            },
        ],
    )
    .await;
    wait(&c, "F unsure", |s| {
        s["unsure"] == json!(["F"]) && s["checked"] == json!([])
    })
    .await;
    // `?` opens the guidelines (seen before: they did not open by themselves), Esc closes them,
    // and they stay closed after a reload.
    assert_eq!(page(&c).await["guidelines"], false);
    press(&c, &['?']).await;
    wait(&c, "the guidelines open", |s| s["guidelines"] == true).await;
    press(&c, &['a']).await;
    press(&c, &[Key::Escape.into()]).await;
    let s = wait(&c, "the guidelines closed", |s| s["guidelines"] == false).await;
    assert_eq!(
        s["checked"],
        json!([]),
        "a letter in the guidelines marks nothing"
    );
    c.refresh().await.unwrap();
    wait(&c, "the guidelines stay closed after a reload", |s| {
        s["guidelines"] == false && s["ready"] == "complete"
    })
    .await;
    assert!(
        labelled_steps(&t.store, "ana").await.is_empty(),
        "nothing saved by a letter"
    );
    c.close().await.ok();
    server.abort();
}

#[cfg_attr(
    ptp_no_browser,
    ignore = "needs chromium and chromedriver (apt-get install chromium chromium-driver)"
)]
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn skip_leaves_the_step_unlabelled_and_brings_it_back_later() {
    let driver = driver();
    let t = unlabelled_store(3, 3, 13).await;
    let (c, _, first, server) = start(&driver, &t.store, "ana").await;
    let first = step_id(&first);
    press(&c, &['a', Key::Right.into()]).await;
    let s = wait(&c, "the step after the skipped one", |s| {
        step_id(s) != first && s["ready"] == "complete"
    })
    .await;
    assert_eq!(s["status"], "step 1 skipped");
    assert!(labelled_steps(&t.store, "ana").await.is_empty());
    let skipped: i64 = t
        .store
        .raw_scalar(
            "SELECT count(*) FROM step_skips WHERE step_id = ?",
            (first,),
        )
        .await
        .unwrap();
    assert_eq!(skipped, 1);
    // Two more steps saved with Enter, then the skipped one is back.
    let mut seen = vec![step_id(&s)];
    for _ in 0..2 {
        let here = *seen.last().unwrap();
        press(&c, &[Key::Enter.into()]).await;
        let s = wait(&c, "the next step", |s| {
            step_id(s) != here && s["ready"] == "complete"
        })
        .await;
        seen.push(step_id(&s));
    }
    assert_eq!(
        *seen.last().unwrap(),
        first,
        "the skipped step comes back: {seen:?}"
    );
    assert_eq!(seen.len(), 3);
    c.close().await.ok();
    server.abort();
}

#[cfg_attr(
    ptp_no_browser,
    ignore = "needs chromium and chromedriver (apt-get install chromium chromium-driver)"
)]
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn unsure_and_a_note_are_saved_and_shown_to_the_adjudicator() {
    let driver = driver();
    let t = unlabelled_store(3, 3, 14).await;
    let (c, base, first, server) = start(&driver, &t.store, "ana").await;
    let first = step_id(&first);
    // A bad; unsure about B; unsure about the step (`*`); a note (`/`, typed, Enter saves).
    keys(
        &c,
        vec![
            KeyAction::Down { value: 'a' },
            KeyAction::Up { value: 'a' },
            KeyAction::Down {
                value: Key::Shift.into(),
            },
            KeyAction::Down { value: 'B' },
            KeyAction::Up { value: 'B' },
            KeyAction::Up {
                value: Key::Shift.into(),
            },
            KeyAction::Down { value: '*' },
            KeyAction::Up { value: '*' },
            KeyAction::Down { value: '/' },
            KeyAction::Up { value: '/' },
        ],
    )
    .await;
    wait(&c, "the marks", |s| {
        s["checked"] == json!(["A"]) && s["unsure"] == json!(["B"])
    })
    .await;
    let mut typed = KeyActions::new("keyboard".into());
    for ch in "the sink is half hidden".chars() {
        typed = typed
            .then(KeyAction::Down { value: ch })
            .then(KeyAction::Up { value: ch });
    }
    c.perform_actions(typed).await.unwrap();
    press(&c, &[Key::Enter.into()]).await;
    wait(&c, "the next step", |s| {
        step_id(s) != first && s["ready"] == "complete"
    })
    .await;
    let stored: Vec<(i64, Option<String>)> = t
        .store
        .raw_rows(
            "SELECT unsure, note FROM step_notes WHERE step_id = ?",
            (first,),
        )
        .await
        .unwrap();
    assert_eq!(
        stored,
        vec![(1, Some("the sink is half hidden".to_string()))]
    );
    let unsure: Vec<String> = t
        .store
        .raw_column(
            "SELECT f.letter FROM labels l JOIN frontiers f ON f.id = l.frontier_id \
             WHERE f.step_id = ? AND l.unsure = 1",
            (first,),
        )
        .await
        .unwrap();
    assert_eq!(unsure, ["B"]);
    // A second annotator disagrees; the adjudicator sees ana's unsure marks and her note.
    let ben = t
        .store
        .create_account("ben", Role::Annotator)
        .await
        .unwrap();
    let http = reqwest::Client::new();
    let next: Value = http
        .get(format!("{base}/api/next"))
        .bearer_auth(&ben)
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(next["step_id"], first);
    let r = http
        .put(format!("{base}/api/steps/{first}/labels"))
        .bearer_auth(&ben)
        .json(&json!({"bad": ["B"]}))
        .send()
        .await
        .unwrap();
    assert!(r.status().is_success());
    let judge = t
        .store
        .create_account("judy", Role::Adjudicator)
        .await
        .unwrap();
    let j = driver.session("judy").await;
    crate::browser::sign_in(&j, &format!("{base}/login?token={judge}")).await;
    wait(&j, "the adjudicator's landing page", |s| {
        s["path"].as_str().is_some()
    })
    .await;
    j.goto(&format!("{base}/adjudicate/steps/{first}"))
        .await
        .unwrap();
    let notes = poll(
        "the annotators' notes",
        || {
            let j = j.clone();
            async move {
                j.execute(
                    "var n = document.getElementById('annotator-notes'); \
                     return { ready: document.readyState, text: n ? n.textContent.replace(/\\s+/g, ' ') : null, \
                       marks: document.querySelectorAll('#frontier-B .unsure-mark').length };",
                    vec![],
                )
                .await
                .unwrap_or(Value::Null)
            }
        },
        |v| v["text"].is_string(),
    )
    .await;
    let text = notes["text"].as_str().unwrap();
    for want in [
        "ana",
        "unsure about the step",
        "unsure about B",
        "the sink is half hidden",
    ] {
        assert!(text.contains(want), "{want:?} not in {text:?}");
    }
    assert_eq!(notes["marks"], 1);
    c.close().await.ok();
    j.close().await.ok();
    server.abort();
}

#[cfg_attr(
    ptp_no_browser,
    ignore = "needs chromium and chromedriver (apt-get install chromium chromium-driver)"
)]
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_zoom_opens_moves_and_closes_by_keyboard_and_enter_on_a_button_does_what_it_says() {
    let driver = driver();
    let t = unlabelled_store(3, 3, 15).await;
    with_maps(&t).await;
    let (c, _, first, server) = start(&driver, &t.store, "ana").await;
    let first = step_id(&first);
    press(&c, &[' ']).await;
    wait(&c, "the zoom on A", |s| s["zoom"] == "frontier A (1 of 4)").await;
    press(&c, &[Key::Right.into()]).await;
    wait(&c, "B", |s| s["zoom"] == "frontier B (2 of 4)").await;
    press(&c, &[Key::Right.into(), Key::Right.into()]).await;
    wait(&c, "the map", |s| s["zoom"] == "map (4 of 4)").await;
    press(&c, &[Key::Right.into()]).await;
    wait(&c, "round to A", |s| s["zoom"] == "frontier A (1 of 4)").await;
    press(&c, &[Key::Left.into()]).await;
    wait(&c, "back to the map", |s| s["zoom"] == "map (4 of 4)").await;
    // A letter inside the zoom marks that frontier (the title says so); the zoom is a modal
    // dialog: Tab stays inside, Esc closes it and focus goes back where it was.
    press(&c, &[Key::Right.into(), 'a']).await;
    let s = wait(&c, "A marked in the zoom", |s| {
        s["zoom"] == "frontier A — bad (1 of 4)" && s["checked"] == json!(["A"])
    })
    .await;
    assert_eq!(step_id(&s), first, "a letter in the zoom does not move on");
    press(&c, &[Key::Tab.into(), Key::Tab.into(), Key::Tab.into()]).await;
    let inside: bool = c
        .execute(
            "return document.getElementById('lightbox').contains(document.activeElement);",
            vec![],
        )
        .await
        .unwrap()
        .as_bool()
        .unwrap();
    assert!(inside, "Tab stays in the zoom dialog");
    press(&c, &['a', Key::Escape.into()]).await;
    let s = wait(&c, "the zoom closed", |s| s["zoom"].is_null()).await;
    assert_eq!((step_id(&s), &s["checked"]), (first, &json!([])));
    let role: Value = c
        .execute(
            "var d = document.getElementById('lightbox'); return [d.tagName, d.getAttribute('aria-labelledby')];",
            vec![],
        )
        .await
        .unwrap();
    assert_eq!(role, json!(["DIALOG", "lightbox-title"]));
    // Enter on the focused Save button saves and stays (what it says), not "save & next".
    c.execute("document.getElementById('save').focus();", vec![])
        .await
        .unwrap();
    press(&c, &[Key::Enter.into()]).await;
    let s = wait(&c, "saved, staying", |s| s["status"] == "saved ✓").await;
    assert_eq!(step_id(&s), first);
    assert_eq!(labelled_steps(&t.store, "ana").await, vec![first]);
    // Enter on the focused guidelines button opens them, and saves nothing more.
    c.execute("document.getElementById('guide-open').focus();", vec![])
        .await
        .unwrap();
    press(&c, &[Key::Enter.into()]).await;
    let s = wait(&c, "the guidelines open", |s| s["guidelines"] == true).await;
    assert_eq!(step_id(&s), first);
    c.close().await.ok();
    server.abort();
}

#[cfg_attr(
    ptp_no_browser,
    ignore = "needs chromium and chromedriver (apt-get install chromium chromium-driver)"
)]
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_client_side_swap_keeps_back_and_reload_right() {
    let driver = driver();
    let t = unlabelled_store(4, 3, 16).await;
    with_maps(&t).await;
    let (c, _, first, server) = start(&driver, &t.store, "ana").await;
    let first = step_id(&first);
    // A mark that only survives while the document does: a swap keeps it, a load drops it.
    c.execute("window.ptpTestMark = 1;", vec![]).await.unwrap();
    press(&c, &['a', 'c']).await;
    wait(&c, "A and C", |s| s["checked"] == json!(["A", "C"])).await;
    press(&c, &[Key::Enter.into()]).await;
    let s = wait(&c, "the next step", |s| {
        step_id(s) != first && s["ready"] == "complete"
    })
    .await;
    let second = step_id(&s);
    assert_eq!(s["swapped"], true, "shown without a page load");
    assert_eq!(s["path"], format!("/steps/{second}"), "the address follows");
    assert_eq!(s["checked"], json!([]));
    // Back: the first step as the server holds it.
    c.back().await.unwrap();
    let s = wait(&c, "back on the first step", |s| {
        step_id(s) == first && s["ready"] == "complete"
    })
    .await;
    assert_eq!(s["checked"], json!(["A", "C"]));
    assert_eq!(s["status"], "saved ✓");
    // Forward, then a reload: the second step again, fresh.
    c.forward().await.unwrap();
    wait(&c, "forward on the second step", |s| {
        step_id(s) == second && s["ready"] == "complete"
    })
    .await;
    press(&c, &['b']).await;
    wait(&c, "B marked", |s| s["checked"] == json!(["B"])).await;
    c.execute("window.onbeforeunload = null;", vec![])
        .await
        .ok();
    // Save it, reload, and the page shows what was saved.
    press(&c, &[Key::Enter.into()]).await;
    let s = wait(&c, "the third step", |s| {
        step_id(s) != second && step_id(s) != first && s["ready"] == "complete"
    })
    .await;
    let third = step_id(&s);
    c.refresh().await.unwrap();
    let s = wait(&c, "the third step reloaded", |s| {
        step_id(s) == third && s["ready"] == "complete"
    })
    .await;
    assert_eq!(s["path"], format!("/steps/{third}"));
    assert_eq!(s["swapped"], false, "a reload is a real load");
    let started = Instant::now();
    while labelled_steps(&t.store, "ana").await != vec![first, second] {
        assert!(
            started.elapsed() < TIMEOUT,
            "{:?}",
            labelled_steps(&t.store, "ana").await
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    c.close().await.ok();
    server.abort();
}

/// What the page measures at a size: card widths, the smallest map badge, whether the question
/// stays at the top after scrolling, the page's height.
async fn layout(c: &Client) -> Value {
    c.execute(
        "window.scrollTo(0, 400); \
         var cards = Array.prototype.map.call(document.querySelectorAll('.card'), function (e) { return e.getBoundingClientRect().width; }); \
         var badges = Array.prototype.map.call(document.querySelectorAll('.marker rect'), function (e) { var r = e.getBoundingClientRect(); return Math.min(r.width, r.height); }); \
         var q = document.getElementById('question-bar').getBoundingClientRect(); \
         var gutter = getComputedStyle(document.documentElement).scrollbarGutter; \
         return { cards: cards, badge: Math.min.apply(null, badges), question_top: q.top, \
           gutter: gutter, width: innerWidth, legend: !!document.getElementById('legend'), \
           scale: document.getElementById('scale-bar').textContent.trim() };",
        vec![],
    )
    .await
    .unwrap()
}

#[cfg_attr(
    ptp_no_browser,
    ignore = "needs chromium and chromedriver (apt-get install chromium chromium-driver)"
)]
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn cards_and_badges_are_large_and_the_question_stays_pinned_on_a_phone() {
    let driver = driver();
    let t = unlabelled_store(3, 6, 17).await;
    with_maps(&t).await;
    let app = web::router(AppState::new(t.store.clone(), WebConfig::default()));
    let (base, server) = serve_loopback(app).await;
    for (name, w, h) in [("desk", 1440, 900), ("phone", 390, 844)] {
        let token = t.store.create_account(name, Role::Annotator).await.unwrap();
        let c = driver.session_sized(name, w, h).await;
        crate::browser::sign_in(&c, &format!("{base}/login?token={token}")).await;
        wait(&c, "the first step", |s| {
            s["path"].as_str().is_some_and(|p| p.starts_with("/steps/")) && s["ready"] == "complete"
        })
        .await;
        let l = layout(&c).await;
        assert_eq!(l["width"], w, "{l}");
        assert_eq!(l["gutter"], "stable", "scrollbar space reserved");
        assert_eq!((&l["legend"], &l["scale"]), (&json!(true), &json!("1 m")));
        let badge = l["badge"].as_f64().unwrap();
        assert!(badge >= 24.0, "{name}: map badges {badge} px");
        let cards: Vec<f64> = l["cards"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect();
        assert_eq!(cards.len(), 6);
        if name == "desk" {
            // Six cards share the space beside the map in a grid of three columns.
            assert!(
                cards.iter().all(|w| *w >= 240.0),
                "cards at 1440 px: {cards:?}"
            );
        } else {
            assert!(
                l["question_top"].as_f64().unwrap().abs() < 1.0,
                "the question is pinned: {l}"
            );
        }
        c.close().await.ok();
    }
    server.abort();
}
