//! Accessibility in a real browser: axe-core finds no WCAG 2.1 AA violation (nor
//! the 2.2 target-size one) on the login page, the step page (with its zoom and guidelines
//! open, on a desk and on a phone), `/progress` and `/flags`; the step page's controls are named
//! "bad: frontier A", "unsure about A", "full size A"; after Enter the focus is on the new
//! question.
//!
//! [`assert_axe_clean`] is the one helper every page's check calls: it injects axe-core's
//! `axe.min.js` (the npm package, installed by `.ci/run` into `target/axe`, or the file named
//! by `PTP_AXE_JS`) and fails with each violation's rule, help text and first elements.

use crate::browser::{driver, poll, press, sign_in};
use crate::helpers::{serve_loopback, unlabelled_store};
use fantoccini::Client;
use fantoccini::key::Key;
use ptp_calib::store::Role;
use ptp_calib::web::{self, AppState, WebConfig};
use serde_json::{Value, json};
use std::path::PathBuf;

/// Where axe-core's browser build is: `PTP_AXE_JS`, else `target/axe/node_modules/axe-core/`.
fn axe_path() -> PathBuf {
    std::env::var_os("PTP_AXE_JS").map_or_else(
        || {
            PathBuf::from(env!("CARGO_MANIFEST_DIR"))
                .join("target/axe/node_modules/axe-core/axe.min.js")
        },
        PathBuf::from,
    )
}

/// axe-core's source, or `None` (with a notice) when it is not installed and browser tests are
/// not required.
fn axe_source() -> Option<String> {
    let path = axe_path();
    match std::fs::read_to_string(&path) {
        Ok(s) => Some(s),
        Err(e) => {
            if std::env::var("PTP_BROWSER_TESTS").as_deref() == Ok("required") {
                panic!(
                    "PTP_BROWSER_TESTS=required but axe-core is missing at {}: {e} \
                     (npm install --prefix target/axe axe-core, as .ci/run does)",
                    path.display()
                );
            }
            eprintln!(
                "NOTICE: axe checks skipped: {} not found (npm install --prefix target/axe axe-core)",
                path.display()
            );
            None
        }
    }
}

/// The WCAG rules checked: 2.0 and 2.1 A and AA, and 2.2 AA (target size).
const AXE_TAGS: [&str; 5] = ["wcag2a", "wcag2aa", "wcag21a", "wcag21aa", "wcag22aa"];

/// Runs axe-core on the page the browser shows and fails naming every violation. `page_name`
/// says which page (and state) in the failure. The next pages to check call it the same way.
pub(crate) async fn assert_axe_clean(c: &Client, page_name: &str) {
    let Some(violations) = axe_violations(c, page_name).await else {
        return;
    };
    assert!(
        violations.is_empty(),
        "{page_name}: {} axe violation(s):\n{}",
        violations.len(),
        violations
            .iter()
            .map(|v| format!(
                "- {} ({}): {}\n    {}",
                v["id"].as_str().unwrap_or("?"),
                v["impact"].as_str().unwrap_or("?"),
                v["help"].as_str().unwrap_or(""),
                v["nodes"]
                    .as_array()
                    .map(|n| n
                        .iter()
                        .filter_map(Value::as_str)
                        .collect::<Vec<_>>()
                        .join("\n    "))
                    .unwrap_or_default()
            ))
            .collect::<Vec<_>>()
            .join("\n")
    );
}

/// axe-core's violations on the page the browser shows (`id`, `impact`, `help`, `nodes`), or
/// `None` when axe-core is not installed and not required.
pub(crate) async fn axe_violations(c: &Client, page_name: &str) -> Option<Vec<Value>> {
    let axe = axe_source()?;
    let loaded = c
        .execute("return typeof window.axe !== 'undefined';", vec![])
        .await
        .unwrap();
    if loaded != Value::Bool(true) {
        c.execute(&format!("{axe}\n;return true;"), vec![])
            .await
            .unwrap_or_else(|e| panic!("{page_name}: cannot inject axe-core: {e}"));
    }
    let found = c
        .execute_async(
            "var done = arguments[arguments.length - 1]; \
             axe.run(document, { runOnly: { type: 'tag', values: arguments[0] }, resultTypes: ['violations'] }) \
               .then(function (r) { done(r.violations.map(function (v) { return { id: v.id, impact: v.impact, \
                  help: v.help, nodes: v.nodes.slice(0, 5).map(function (n) { return n.target.join(' ') + ' — ' + \
                  (n.failureSummary || '').replace(/\\s+/g, ' '); }) }; })); }, \
                 function (e) { done([{ id: 'axe-error', help: String(e), nodes: [] }]); });",
            vec![json!(AXE_TAGS)],
        )
        .await
        .unwrap_or_else(|e| panic!("{page_name}: axe did not run: {e}"));
    Some(found.as_array().cloned().unwrap_or_default())
}

/// The check can fail: a picture without a text alternative and grey-on-white text, put on a
/// clean page, are found.
#[cfg_attr(
    ptp_no_browser,
    ignore = "needs chromium and chromedriver (apt-get install chromium chromium-driver)"
)]
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_axe_check_finds_what_is_wrong() {
    let driver = driver();
    let t = unlabelled_store(1, 2, 30).await;
    let (base, server) = serve_loopback(web::router(AppState::new(
        t.store.clone(),
        WebConfig::per_step(2),
    )))
    .await;
    let c = driver.session("axe-self-test").await;
    c.goto(&format!("{base}/login")).await.unwrap();
    assert_eq!(
        axe_violations(&c, "login").await.map(|v| v.len()),
        axe_source().map(|_| 0)
    );
    c.execute(
        "var i = document.createElement('img'); i.src = '/favicon.ico'; document.querySelector('main').appendChild(i); \
         var p = document.createElement('p'); p.textContent = 'faint'; p.style.color = '#bbb'; \
         document.querySelector('main').appendChild(p);",
        vec![],
    )
    .await
    .unwrap();
    if let Some(v) = axe_violations(&c, "login, broken on purpose").await {
        let ids: Vec<&str> = v.iter().filter_map(|x| x["id"].as_str()).collect();
        assert!(
            ids.contains(&"image-alt") && ids.contains(&"color-contrast"),
            "{ids:?}"
        );
    }
    c.close().await.ok();
    server.abort();
}

async fn state(c: &Client) -> Value {
    c.execute(
        "var m = document.getElementById('step'); var a = document.activeElement; \
         return { path: location.pathname, ready: m && !m.dataset.ready ? 'guarded' : document.readyState, \
           step: m ? m.dataset.step : null, focus: a ? a.id : null, \
           question: (document.getElementById('question') || {}).textContent || null };",
        vec![],
    )
    .await
    .unwrap_or(Value::Null)
}

async fn wait(c: &Client, what: &str, ok: impl Fn(&Value) -> bool) -> Value {
    poll(what, || state(c), ok).await
}

#[cfg_attr(
    ptp_no_browser,
    ignore = "needs chromium and chromedriver (apt-get install chromium chromium-driver)"
)]
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_step_page_login_progress_and_flags_pass_axe_and_say_what_each_control_does() {
    let driver = driver();
    let t = unlabelled_store(4, 4, 31).await;
    crate::browser_page::with_maps(&t).await;
    let app = web::router(AppState::new(t.store.clone(), WebConfig::per_step(2)));
    let (base, server) = serve_loopback(app).await;
    let token = t
        .store
        .create_account("ana", Role::Annotator)
        .await
        .unwrap();
    let root = t.store.create_account("root", Role::Admin).await.unwrap();

    let c = driver.session_sized("a11y-desk", 1440, 900).await;
    c.goto(&format!("{base}/login")).await.unwrap();
    assert_axe_clean(&c, "login").await;
    c.goto(&format!("{base}/login?back=1")).await.unwrap();
    assert_axe_clean(&c, "login from an ended session").await;
    c.goto(&format!("{base}/login?token={token}"))
        .await
        .unwrap();
    assert_axe_clean(&c, "login confirm").await;
    sign_in(&c, &format!("{base}/login?token={token}")).await;
    let s = wait(&c, "the first step", |s| s["step"].is_string()).await;
    let first = s["step"].as_str().unwrap().to_string();
    assert_axe_clean(&c, "step page").await;

    // Names that say what each control does.
    let names: Value = c
        .execute(
            "var q = function (s) { var e = document.querySelector(s); return e ? e.getAttribute('aria-label') : null; }; \
             return [q('#card-A input[name=bad]'), q('#card-A input[name=unsure]'), q('#card-A .zoom')];",
            vec![],
        )
        .await
        .unwrap();
    assert_eq!(
        names,
        json!(["bad: frontier A", "unsure about A", "full size A"])
    );
    // The map's classes (free, occupied, unknown) as drawn, and their legend swatches: at
    // least 3 : 1 against each other.
    let drawn = c
        .execute_async(
            "var done = arguments[arguments.length - 1]; \
             var img = new Image(); img.onload = function () { var k = document.createElement('canvas'); \
               k.width = img.width; k.height = img.height; var x = k.getContext('2d'); x.drawImage(img, 0, 0); \
               var d = x.getImageData(0, 0, k.width, k.height).data; var seen = {}; \
               for (var i = 0; i < d.length; i += 4) seen[[d[i], d[i + 1], d[i + 2]].join(',')] = 1; \
               var sw = ['free', 'occupied', 'unknown'].map(function (n) { \
                 return getComputedStyle(document.querySelector('.sw.' + n)).backgroundColor.match(/\\d+/g).slice(0, 3).join(','); }); \
               done({ grid: Object.keys(seen), legend: sw }); }; \
             img.src = document.querySelector('#map image.grid').getAttribute('href');",
            vec![],
        )
        .await
        .unwrap();
    for set in ["grid", "legend"] {
        let colours: Vec<[f64; 3]> = drawn[set]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| {
                let p: Vec<f64> = v
                    .as_str()
                    .unwrap()
                    .split(',')
                    .map(|x| x.parse().unwrap())
                    .collect();
                [p[0], p[1], p[2]]
            })
            .collect();
        assert_eq!(colours.len(), 3, "{set}: {drawn}");
        for (i, a) in colours.iter().enumerate() {
            for b in &colours[i + 1..] {
                let r = contrast(*a, *b);
                assert!(r >= 3.0, "{set}: {a:?} against {b:?} is {r:.2} : 1");
            }
        }
    }
    // The zoom and the guidelines are modal dialogs, clean too.
    press(&c, &[' ']).await;
    poll(
        "the zoom",
        || async {
            c.execute(
                "return { ready: 'complete', open: document.getElementById('lightbox').open };",
                vec![],
            )
            .await
            .unwrap()
        },
        |v| v["open"] == true,
    )
    .await;
    assert_axe_clean(&c, "step page, zoom open").await;
    press(&c, &[Key::Escape.into(), '?']).await;
    poll(
        "the guidelines",
        || async {
            c.execute(
                "return { ready: 'complete', open: document.getElementById('guidelines').open };",
                vec![],
            )
            .await
            .unwrap()
        },
        |v| v["open"] == true,
    )
    .await;
    assert_axe_clean(&c, "step page, guidelines open").await;
    press(&c, &[Key::Escape.into()]).await;

    // After Enter the focus is on the new question (so it is announced).
    press(&c, &['a', Key::Enter.into()]).await;
    let s = wait(&c, "the next step", |s| {
        s["step"].as_str().is_some_and(|x| x != first) && s["ready"] == "complete"
    })
    .await;
    assert_eq!(s["focus"], "question", "{s}");
    // A flag, so the progress and flags pages list one.
    press(&c, &['!']).await;
    press(&c, &[Key::Enter.into(), Key::Enter.into()]).await;
    let second = s["step"].as_str().unwrap().to_string();
    wait(&c, "the step after the flagged one", |s| {
        s["step"].as_str().is_some_and(|x| x != second)
    })
    .await;
    c.close().await.ok();

    let phone = driver.session_sized("a11y-phone", 390, 844).await;
    let ben = t
        .store
        .create_account("ben", Role::Annotator)
        .await
        .unwrap();
    sign_in(&phone, &format!("{base}/login?token={ben}")).await;
    wait(&phone, "ben's step", |s| s["step"].is_string()).await;
    assert_axe_clean(&phone, "step page on a phone").await;
    phone.close().await.ok();

    let a = driver.session_sized("a11y-admin", 1440, 900).await;
    sign_in(&a, &format!("{base}/login?token={root}")).await;
    wait(&a, "the admin's landing page", |s| s["path"] == "/progress").await;
    assert_axe_clean(&a, "progress").await;
    a.goto(&format!("{base}/flags")).await.unwrap();
    wait(&a, "the flags page", |s| s["path"] == "/flags").await;
    let listed = a
        .execute(
            "return document.querySelectorAll('.flag-item').length;",
            vec![],
        )
        .await
        .unwrap();
    assert_eq!(listed, 1);
    assert_axe_clean(&a, "flags").await;
    a.close().await.ok();
    server.abort();
}

/// WCAG's contrast ratio of two sRGB colours (0–255 channels).
fn contrast(a: [f64; 3], b: [f64; 3]) -> f64 {
    let lum = |c: [f64; 3]| {
        let f = |v: f64| {
            let v = v / 255.0;
            if v <= 0.039_28 {
                v / 12.92
            } else {
                ((v + 0.055) / 1.055).powf(2.4)
            }
        };
        0.2126 * f(c[0]) + 0.7152 * f(c[1]) + 0.0722 * f(c[2])
    };
    let (x, y) = (lum(a), lum(b));
    (x.max(y) + 0.05) / (x.min(y) + 0.05)
}
