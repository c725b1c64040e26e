//! Real-browser tests of the annotator's page: a held Enter saves one step at most,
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
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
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

/// Dispatches `n` auto-repeat keydowns of Enter (`repeat: true`, as a held key sends them) at
/// the focused element, and answers the status line as it reads right after each one (a taken
/// Enter says "saving…" at once, before anything is sent).
async fn repeat_enters(c: &Client, n: u32) -> Vec<String> {
    let v = c
        .execute(
            "var seen = []; \
             for (var i = 0; i < arguments[0]; i++) { \
               (document.activeElement || document.body).dispatchEvent(new KeyboardEvent('keydown', \
                 { key: 'Enter', code: 'Enter', repeat: true, bubbles: true, cancelable: true })); \
               seen.push(document.getElementById('status').textContent); } \
             return seen;",
            vec![json!(n)],
        )
        .await
        .unwrap();
    serde_json::from_value(v).unwrap()
}

/// A held Enter saves one step: the key goes down (saved, the next step comes), and while it
/// stays down the browser repeats it. The repeats are dispatched explicitly once the next step
/// has been swapped in and its guard has lifted (`data-ready`), so only the `repeat` check
/// stands between them and a second save, whatever the machine's speed.
///
/// Mutation: the Enter branch's `if (e.repeat) return;` removed from `static/app.js` — the
/// first repeat is taken ("saving…") and step 2 is saved without a key press; fails.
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
    // Enter goes down and stays down: the first step is saved and the next one comes.
    keys(
        &c,
        vec![KeyAction::Down {
            value: Key::Enter.into(),
        }],
    )
    .await;
    let s = wait(&c, "the next step, taking Enter", |s| {
        step_id(s) != first && s["ready"] == "complete"
    })
    .await;
    let second = step_id(&s);
    assert_eq!(s["status"], "step 1 saved ✓", "steps are numbered from 1");
    // The key is still down: the browser's repeats reach a page that takes Enter. None is.
    let seen = repeat_enters(&c, 20).await;
    assert!(
        seen.iter().all(|st| st == "step 1 saved ✓"),
        "a repeat of the held Enter was taken: {seen:?}"
    );
    keys(
        &c,
        vec![KeyAction::Up {
            value: Key::Enter.into(),
        }],
    )
    .await;
    let s = page(&c).await;
    assert_eq!(step_id(&s), second, "the repeats moved on: {s}");
    assert_eq!(labelled_steps(&t.store, "ana").await, vec![first]);
    // A new press is taken: step 2 saved, and nothing else was (a repeat's save would have
    // moved the page on, and this press would have saved a third step).
    press(&c, &[Key::Enter.into()]).await;
    let s = wait(&c, "the third step", |s| {
        step_id(s) != second && s["ready"] == "complete"
    })
    .await;
    assert_eq!(s["status"], "step 2 saved ✓");
    let mut both = vec![first, second];
    both.sort();
    assert_eq!(labelled_steps(&t.store, "ana").await, both);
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

/// The swap moves in the pictures decoded ahead: every picture of the swapped-in step (its
/// snapshots and the map's grid) is an element whose decoding settled before Enter, so nothing
/// is left to decode between the save's answer and the step on screen.
///
/// Mutations in `static/app.js` / `static/swap.js`, each failing here: `usePictures` leaving
/// the parsed page's own pictures in place (the grid and snapshots decoded after Enter, or never);
/// the prefetch preloading no grid (`j.grid` ignored: the grid decoded after Enter).
#[cfg_attr(
    ptp_no_browser,
    ignore = "needs chromium and chromedriver (apt-get install chromium chromium-driver)"
)]
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_swapped_in_step_shows_the_pictures_decoded_before_enter() {
    let driver = driver();
    let t = unlabelled_store(4, 3, 17).await;
    with_maps(&t).await;
    let (c, _, first, server) = start(&driver, &t.store, "ana").await;
    let first = step_id(&first);
    wait(&c, "the first step taking Enter", |s| {
        step_id(s) == first && s["ready"] == "complete"
    })
    .await;
    crate::browser::watch_decodes(&c).await;
    c.execute("window.ptpTestMark = 1;", vec![]).await.unwrap();
    // The first swap: the step ahead of the second is fetched while the watch runs.
    press(&c, &[Key::Enter.into()]).await;
    let s = wait(&c, "the second step", |s| {
        step_id(s) != first && s["ready"] == "complete"
    })
    .await;
    let second = step_id(&s);
    crate::browser::until_fetched_and_decoded(&c, &format!("/steps/{second}/prefetch")).await;
    press(&c, &[Key::Enter.into()]).await;
    let s = wait(&c, "the third step", |s| {
        step_id(s) != first && step_id(s) != second && s["ready"] == "complete"
    })
    .await;
    assert_eq!(s["swapped"], true, "shown without a page load");
    let got = crate::browser::pictures_decoded_after_enter(&c, "step", "ptp.paints").await;
    assert_eq!(got["step"], got["recorded"], "{got}");
    assert_eq!(got["pictures"], 4, "three snapshots and the grid: {got}");
    assert_eq!(got["late"], json!([]), "decoded after Enter: {got}");
    c.close().await.ok();
    server.abort();
}

/// A test server's hand on the page's requests: pictures (`/images/…`) and step saves
/// (`POST /steps/{id}`) wait while their flag is up, and the step pages it serves are noted.
#[derive(Default)]
struct Gate {
    pictures_held: AtomicBool,
    saves_held: AtomicBool,
    pages: Mutex<Vec<String>>,
}

impl Gate {
    fn pages(&self) -> Vec<String> {
        self.pages.lock().unwrap().clone()
    }
}

/// A server on `store` behind `gate`, and a signed-in browser on its way to the first step
/// (not waited for: the pictures may be held).
async fn start_gated(
    driver: &Driver,
    store: &Store,
    name: &str,
    gate: Arc<Gate>,
) -> (Client, tokio::task::JoinHandle<std::io::Result<()>>) {
    let app = web::router(AppState::new(store.clone(), WebConfig::per_step(2))).layer(
        axum::middleware::from_fn(
            move |req: axum::extract::Request, next: axum::middleware::Next| {
                let gate = gate.clone();
                async move {
                    let path = req.uri().path().to_string();
                    let get = req.method() == axum::http::Method::GET;
                    let step = path.starts_with("/steps/");
                    if get && step {
                        gate.pages.lock().unwrap().push(path.clone());
                    }
                    let held = if get && path.starts_with("/images/") {
                        &gate.pictures_held
                    } else if !get && step && !path.ends_with("/lease") {
                        &gate.saves_held
                    } else {
                        return next.run(req).await;
                    };
                    while held.load(Ordering::SeqCst) {
                        tokio::time::sleep(Duration::from_millis(20)).await;
                    }
                    next.run(req).await
                }
            },
        ),
    );
    let (base, server) = serve_loopback(app).await;
    let token = store.create_account(name, Role::Annotator).await.unwrap();
    let c = driver.session_eager(name).await;
    crate::browser::sign_in(&c, &format!("{base}/login?token={token}")).await;
    (c, server)
}

/// The step page as the guard tests read it, ready or not: whether the script runs it (`live`)
/// and whether it takes Enter (`taking`).
async fn guard_state(c: &Client) -> Value {
    c.execute(
        "var m = document.getElementById('step'); var s = document.getElementById('status'); \
         return { ready: 'complete', step: m ? m.dataset.step : null, live: !!(m && m.dataset.live), \
           taking: !!(m && m.dataset.ready), status: s ? s.textContent : null, \
           pictures: Array.prototype.map.call(document.querySelectorAll('#cards img'), function (i) { return i.complete; }) };",
        vec![],
    )
    .await
    .unwrap_or(Value::Null)
}

/// Enter waits until the step's pictures are painted and 250 ms have passed since the step
/// appeared; an earlier Enter is dropped with a sign in the status line, a later one is taken.
/// Both halves are driven by the page's state, not by sleeps: the first step's pictures are
/// held by the server (its Enter must wait however long that takes), and the second step is
/// watched from the moment it is swapped in — an Enter the moment it appears and one every
/// frame for its first 240 ms (timed from `history.pushState`, which the swap calls before the
/// step's clock starts) are all dropped, and `data-ready` (the guard lifting) comes at 250 ms
/// or later.
///
/// Mutations in `static/app.js`, each failing here: `ready()` answering true (the first step's
/// Enter, its pictures still held, is taken: "saving…"); `GUARD_MS = 0` (the guard lifts once
/// the step is painted, some 35 ms in, and the next Enter inside the 240 ms is taken); the
/// pictures left out of the wait (`pics = []`: the first step takes Enter with its pictures
/// still held).
#[cfg_attr(
    ptp_no_browser,
    ignore = "needs chromium and chromedriver (apt-get install chromium chromium-driver)"
)]
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn enter_waits_for_the_painted_step_plus_250_ms_and_an_early_one_is_dropped_with_a_sign() {
    let driver = driver();
    let t = unlabelled_store(4, 3, 18).await;
    with_maps(&t).await;
    let gate = Arc::new(Gate::default());
    gate.pictures_held.store(true, Ordering::SeqCst);
    let (c, server) = start_gated(&driver, &t.store, "ana", gate.clone()).await;
    // The first step is on screen, its pictures still on their way.
    let s = poll(
        "the first step, running",
        || guard_state(&c),
        |s| s["live"] == true,
    )
    .await;
    let first = step_id(&s);
    let early = c
        .execute_async(
            "var done = arguments[arguments.length - 1]; var m = document.getElementById('step'); \
             setTimeout(function () { \
               var before = !!m.dataset.ready; \
               (document.activeElement || document.body).dispatchEvent(new KeyboardEvent('keydown', \
                 { key: 'Enter', code: 'Enter', bubbles: true, cancelable: true })); \
               done({ taking: before, status: document.getElementById('status').textContent, \
                 pictures: Array.prototype.map.call(document.querySelectorAll('#cards img'), function (i) { return i.complete; }) }); \
             }, 400);",
            vec![],
        )
        .await
        .unwrap();
    assert!(
        early["pictures"]
            .as_array()
            .unwrap()
            .contains(&json!(false)),
        "the pictures were held: {early}"
    );
    assert_eq!(
        early["taking"], false,
        "Enter taken with the pictures unpainted: {early}"
    );
    assert!(
        early["status"]
            .as_str()
            .unwrap()
            .starts_with("Enter not taken"),
        "{early}"
    );
    // The pictures arrive: the guard lifts, and the next step's pictures are fetched ahead.
    gate.pictures_held.store(false, Ordering::SeqCst);
    wait(&c, "the first step taking Enter", |s| step_id(s) == first).await;
    let started = Instant::now();
    while !gate.pages().contains(&format!("/steps/{first}/prefetch")) {
        assert!(
            started.elapsed() < TIMEOUT,
            "no prefetch: {:?}",
            gate.pages()
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    assert!(labelled_steps(&t.store, "ana").await.is_empty());
    // Enter on the first step is taken; the second is watched from the moment it appears.
    let watched = c
        .execute_async(
            "var done = arguments[arguments.length - 1]; \
             var from = document.getElementById('step').dataset.step; \
             var t0 = null, log = [], finished = false, watched = null, readyAt = null; \
             var push = history.pushState; \
             history.pushState = function () { t0 = performance.now(); history.pushState = push; return push.apply(history, arguments); }; \
             var status = function () { return document.getElementById('status').textContent; }; \
             var enter = function () { (document.activeElement || document.body).dispatchEvent(new KeyboardEvent('keydown', \
               { key: 'Enter', code: 'Enter', bubbles: true, cancelable: true })); }; \
             var finish = function () { finished = true; o.disconnect(); \
               done({ from: from, to: watched, ready_at: readyAt, log: log }); }; \
             var tick = function () { if (finished) return; \
               var m = document.getElementById('step'); var at = performance.now() - t0; \
               if (!m || m.dataset.step !== watched) return finish(); \
               if (at < 240) { enter(); log.push({ at: at, status: status(), step: document.getElementById('step').dataset.step }); } \
               else if (readyAt !== null) return finish(); \
               requestAnimationFrame(tick); }; \
             var o = new MutationObserver(function () { if (finished) return; \
               var m = document.getElementById('step'); \
               if (watched === null && t0 !== null && m && m.dataset.step !== from && m.dataset.live) { watched = m.dataset.step; tick(); } \
               if (watched !== null && readyAt === null && m && m.dataset.step === watched && m.dataset.ready) readyAt = performance.now() - t0; }); \
             o.observe(document.body, { subtree: true, childList: true, attributes: true, attributeFilter: ['data-live', 'data-ready'] }); \
             enter();",
            vec![],
        )
        .await
        .unwrap();
    let log = watched["log"].as_array().unwrap();
    // Every logged Enter came within 240 ms of the step appearing, before its 250 ms guard
    // ended. How soon the first one comes depends on the machine: the script sends it as soon as
    // the page has set the step up (100 ms and more in a loaded test run), so no bound on it
    // here beyond that.
    assert!(
        !log.is_empty(),
        "no Enter reached the new step early: {watched}"
    );
    for e in log {
        assert!(
            e["status"].as_str().unwrap().starts_with("Enter not taken"),
            "an Enter {} ms after the step appeared was taken: {watched}",
            e["at"]
        );
        assert_eq!(e["step"], watched["to"], "{watched}");
    }
    let ready_at = watched["ready_at"].as_f64().unwrap();
    assert!(ready_at >= 250.0, "the guard lifted {ready_at} ms in");
    let second = watched["to"].as_str().unwrap().parse::<i64>().unwrap();
    assert_eq!(labelled_steps(&t.store, "ana").await, vec![first]);
    // The second step's page came in the first step's save answer (its `ahead`): the page never
    // fetched it (mutation: `ahead` left out of the form, the page GETs it after the save).
    assert!(
        !gate.pages().contains(&format!("/steps/{second}")),
        "the next step's page was fetched: {:?}",
        gate.pages()
    );
    // Once it lifts, Enter is taken.
    press(&c, &[Key::Enter.into()]).await;
    let s = wait(&c, "the third step", |s| {
        step_id(s) != second && step_id(s) != first
    })
    .await;
    assert_eq!(s["status"], "step 2 saved ✓");
    let mut both = vec![first, second];
    both.sort();
    assert_eq!(labelled_steps(&t.store, "ana").await, both);
    c.close().await.ok();
    server.abort();
}

/// Leaving the page (closing the tab, a link, a reload) as the page's `beforeunload` listener
/// answers it: `defaultPrevented` is the browser's "leave this page?" prompt. The event is
/// dispatched for real (a listener, so `window.onbeforeunload` says nothing about it). Warned:
/// unsaved marks (and they are kept for the step's return), a save under way; not warned: a
/// fresh step, marks toggled back, a saved step, the next step after a save.
///
/// Mutations in `static/app.js`, each failing here: the listener's `e.preventDefault();
/// e.returnValue = "";` removed (no warning with unsaved marks); its condition reduced to
/// `page` (a saved step warns) or to `dirty()` (a save under way does not warn).
#[cfg_attr(
    ptp_no_browser,
    ignore = "needs chromium and chromedriver (apt-get install chromium chromium-driver)"
)]
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn leaving_warns_only_while_the_step_has_unsaved_marks_or_a_save_under_way() {
    let driver = driver();
    let t = unlabelled_store(3, 3, 19).await;
    let gate = Arc::new(Gate::default());
    let (c, server) = start_gated(&driver, &t.store, "ana", gate.clone()).await;
    let leave = || async {
        c.execute(
            "var e = new Event('beforeunload', { cancelable: true }); window.dispatchEvent(e); \
             return { warned: e.defaultPrevented, \
               kept: Object.keys(sessionStorage).filter(function (k) { return k.indexOf('ptp.kept.') === 0; }).length, \
               status: document.getElementById('status').textContent };",
            vec![],
        )
        .await
        .unwrap()
    };
    let s = wait(&c, "the first step", |s| step_id(s) > 0).await;
    let first = step_id(&s);
    assert_eq!(leave().await["warned"], false, "a fresh step warned");
    press(&c, &['a']).await;
    wait(&c, "A marked", |s| s["checked"] == json!(["A"])).await;
    let l = leave().await;
    assert_eq!((&l["warned"], &l["kept"]), (&json!(true), &json!(1)), "{l}");
    press(&c, &['a']).await;
    wait(&c, "A unmarked", |s| s["checked"] == json!([])).await;
    assert_eq!(leave().await["warned"], false, "marks toggled back warned");
    // Saved and staying (Enter on the focused Save button): nothing to lose.
    press(&c, &['b']).await;
    wait(&c, "B marked", |s| s["checked"] == json!(["B"])).await;
    assert_eq!(leave().await["warned"], true);
    c.execute("document.getElementById('save').focus();", vec![])
        .await
        .unwrap();
    press(&c, &[Key::Enter.into()]).await;
    wait(&c, "saved, staying", |s| s["status"] == "saved ✓").await;
    let l = leave().await;
    assert_eq!(
        (&l["warned"], &l["kept"]),
        (&json!(false), &json!(0)),
        "{l}"
    );
    // A save under way warns until the server has answered (here with nothing unsaved: Enter
    // on the saved step), and the next step does not.
    gate.saves_held.store(true, Ordering::SeqCst);
    c.execute("document.getElementById('question').focus();", vec![])
        .await
        .unwrap();
    press(&c, &[Key::Enter.into()]).await;
    wait(&c, "the save under way", |s| s["status"] == "saving…").await;
    assert_eq!(leave().await["warned"], true, "a save under way");
    gate.saves_held.store(false, Ordering::SeqCst);
    let s = wait(&c, "the next step", |s| step_id(s) != first).await;
    assert_eq!(s["status"], "step 1 saved ✓");
    assert_eq!(leave().await["warned"], false, "the next step warned");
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
