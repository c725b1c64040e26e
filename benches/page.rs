//! The labelling pages in a real browser, in headless chromium (chromium and chromedriver from
//! `PATH`): the annotator's page (Enter → next step painted, over 50 steps of the demo) and the
//! adjudicator's (Save & next → next disputed step painted, over the demo's disputed steps).
//!
//! `cargo bench --bench page [-- --steps 50 --disputed 90 --only step|adjudication --ignore-targets]`
//!
//! The server runs in this process on loopback (release build, the demo's 96 steps in a fresh
//! data folder); one annotator labels by keyboard: it waits until the page takes Enter (images
//! painted, 250 ms guard), marks nothing or one frontier, and presses Enter. The page itself
//! records, for every step, the keydown event's time and the time the next step is on screen,
//! so the figure is what the annotator waits for: the save's round trip (the next step is shown
//! only once the save is durable) plus the client-side swap. Targets: median ≤ 50 ms,
//! max ≤ 100 ms; the run exits non-zero when one is missed (unless `--ignore-targets`).
//!
//! "On screen" (both pages, `static/swap.js`): the new step is in the document, every picture of
//! it decoded (before the swap: the pictures are decoded ahead and moved into the new page; or
//! after it, waited for), and then the first frame that holds it has been produced — the next
//! animation frame's callback, then a task posted from it, which runs once that frame's style,
//! layout and paint are done. Until 2026-12-20 the mark was two animation frames after the
//! pictures were decoded: the start of the frame after that one, one frame interval later than
//! the frame that shows the step. The pages record both; the bench prints both and judges the
//! targets on the first.
//!
//! The adjudication bench: the demo labelled by two annotators who disagree on one frontier of
//! every other step; an adjudicator at 1440 × 900 presses `1` (bad) on the disputed frontier and
//! Enter. The page records Enter's keydown and the next disputed step on screen (the same mark):
//! the save's round trip plus the swap of the prefetched next step. Same targets.

use fantoccini::actions::{InputSource, KeyAction, KeyActions};
use fantoccini::key::Key;
use fantoccini::{Client, ClientBuilder};
use ptp_calib::store::{DataDir, Role, Store};
use ptp_calib::web::{self, AppState, WebConfig};
use serde_json::{Value, json};
use std::os::unix::process::CommandExt;
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

const MEDIAN_TARGET_MS: f64 = 50.0;
const MAX_TARGET_MS: f64 = 100.0;

fn find_exe(names: &[&str]) -> Option<PathBuf> {
    let path = std::env::var_os("PATH")?;
    std::env::split_paths(&path)
        .flat_map(|d| names.iter().map(move |n| d.join(n)))
        .find(|p| p.is_file())
}

fn arg(name: &str) -> Option<String> {
    let args: Vec<String> = std::env::args().collect();
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1).cloned())
}

async fn js(c: &Client, script: &str) -> Value {
    c.execute(script, vec![]).await.unwrap_or(Value::Null)
}

/// Waits (bounded) until `script` returns true.
async fn until(c: &Client, what: &str, script: &str) {
    let start = Instant::now();
    while js(c, script).await != Value::Bool(true) {
        assert!(
            start.elapsed() < Duration::from_secs(30),
            "timed out waiting for {what}"
        );
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let i = ((sorted.len() - 1) as f64 * p).round() as usize;
    sorted[i]
}

/// A headless chromium at 1440 × 900 behind its own chromedriver (killed on drop).
struct Browser {
    driver: std::process::Child,
    client: Client,
}

impl Drop for Browser {
    fn drop(&mut self) {
        // chromedriver leads a process group of its own that its browser joins: end them all
        // (a browser whose chromedriver is killed alone keeps running). Its pid stays reserved
        // until the wait, so the group cannot be another's.
        if let Ok(pgid) = i32::try_from(self.driver.id()) {
            // SAFETY: a plain system call on a process group this bench started.
            unsafe { libc::kill(-pgid, libc::SIGKILL) };
        }
        let _ = self.driver.kill();
        let _ = self.driver.wait();
    }
}

async fn browser(profile: &std::path::Path) -> anyhow::Result<Browser> {
    let (Some(chromium), Some(chromedriver)) = (
        find_exe(&["chromium", "chromium-browser", "google-chrome"]),
        find_exe(&["chromedriver"]),
    ) else {
        anyhow::bail!("bench page needs chromium and chromedriver on PATH");
    };
    let port = std::net::TcpListener::bind("127.0.0.1:0")?
        .local_addr()?
        .port();
    let driver = Command::new(chromedriver)
        .arg(format!("--port={port}"))
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .process_group(0)
        .spawn()?;
    let caps: serde_json::Map<String, Value> = serde_json::from_value(json!({
        "goog:chromeOptions": {
            "binary": chromium,
            "args": ["--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--disable-gpu",
                     "--no-first-run", "--disable-background-networking", "--disable-sync",
                     format!("--user-data-dir={}", profile.display())],
            "mobileEmulation": {"deviceMetrics": {"width": 1440, "height": 900, "pixelRatio": 1.0}}
        }
    }))?;
    let start = Instant::now();
    let client = loop {
        match ClientBuilder::new(hyper_util::client::legacy::connect::HttpConnector::new())
            .capabilities(caps.clone())
            .connect(&format!("http://127.0.0.1:{port}"))
            .await
        {
            Ok(c) => break c,
            Err(_) if start.elapsed() < Duration::from_secs(20) => {
                tokio::time::sleep(Duration::from_millis(100)).await
            }
            Err(e) => anyhow::bail!("cannot start chromium: {e}"),
        }
    };
    Ok(Browser { driver, client })
}

/// The demo in a fresh data folder, served in this process on loopback.
async fn demo_server(
    dir: &std::path::Path,
) -> anyhow::Result<(Store, String, tokio::task::JoinHandle<std::io::Result<()>>)> {
    let store = Store::open(&DataDir::new(dir.join("ptp-data"))).await?;
    ptp_calib::commands::serve::prepare_demo(&store).await?;
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await?;
    let base = format!("http://{}", listener.local_addr()?);
    let app = web::router(AppState::new(store.clone(), WebConfig::per_step(2)));
    let server = tokio::spawn(async move { axum::serve(listener, app).await });
    Ok((store, base, server))
}

/// Signs in with a login link: its confirm page's "Sign in" button starts the session.
async fn sign_in(c: &Client, base: &str, token: &str) -> anyhow::Result<()> {
    c.goto(&format!("{base}/login?token={token}")).await?;
    // The guidelines open by themselves on a first visit only: this annotator has seen them.
    js(c, "localStorage.setItem('ptp.guide', 'seen'); return true").await;
    c.wait()
        .at_most(Duration::from_secs(20))
        .for_element(fantoccini::Locator::Id("sign-in"))
        .await?
        .click()
        .await?;
    Ok(())
}

/// Presses `keys` (one down and up each).
async fn keys(c: &Client, keys: &[char]) -> anyhow::Result<()> {
    let mut a = KeyActions::new("keyboard".into());
    for &k in keys {
        a = a
            .then(KeyAction::Down { value: k })
            .then(KeyAction::Up { value: k });
    }
    c.perform_actions(a).await?;
    Ok(())
}

/// Sorted spans `to − from` of the recorded paints.
fn spans(paints: &Value, from: &str, to: &str) -> Vec<f64> {
    let mut v: Vec<f64> = paints
        .as_array()
        .map(|a| {
            a.iter()
                .filter_map(|p| Some(p[to].as_f64()? - p[from].as_f64()?))
                .collect()
        })
        .unwrap_or_default();
    v.sort_by(f64::total_cmp);
    v
}

/// The parts of Enter → on screen, and the earlier mark (two animation frames after the
/// pictures were decoded) for comparison.
struct Parts {
    save: Vec<f64>,
    swap: Vec<f64>,
    setup: Vec<f64>,
    decode: Vec<f64>,
    paint: Vec<f64>,
    two_frames: Vec<f64>,
}

impl Parts {
    fn of(paints: &Value) -> Parts {
        Parts {
            save: spans(paints, "enter", "saved"),
            swap: spans(paints, "saved", "swapped"),
            setup: spans(paints, "swapped", "setup"),
            decode: spans(paints, "setup", "decoded"),
            paint: spans(paints, "decoded", "painted"),
            two_frames: spans(paints, "enter", "frames2"),
        }
    }

    fn describe(&self) -> String {
        let m = |v: &[f64]| percentile(v, 0.5);
        let t = &self.two_frames;
        format!(
            "medians of its parts: Enter → save answered {:.1} ms, → next step in the document \
             {:.1} ms, → set up by the page (its state, the focus on its question) {:.1} ms, → its \
             pictures decoded {:.1} ms, → the frame holding it produced {:.1} ms; \
             the earlier mark (two animation frames after the decoding): median {:.1} ms, p90 \
             {:.1} ms, max {:.1} ms",
            m(&self.save),
            m(&self.swap),
            m(&self.setup),
            m(&self.decode),
            m(&self.paint),
            m(t),
            percentile(t, 0.9),
            t.last().copied().unwrap_or(f64::NAN),
        )
    }
}

/// The verdict of one bench: its median and max against the targets.
fn verdict(ms: &[f64]) -> (f64, f64, f64, bool) {
    let (median, p90, max) = (percentile(ms, 0.5), percentile(ms, 0.9), ms[ms.len() - 1]);
    (
        median,
        p90,
        max,
        median <= MEDIAN_TARGET_MS && max <= MAX_TARGET_MS,
    )
}

/// The annotator's page: Enter → next step painted over `steps` steps.
async fn bench_step(steps: usize) -> anyhow::Result<bool> {
    let dir = tempfile::tempdir()?;
    let (store, base, server) = demo_server(dir.path()).await?;
    let token = store.create_account("bench", Role::Annotator).await?;
    let b = browser(&dir.path().join("profile")).await?;
    let c = &b.client;
    sign_in(c, &base, &token).await?;
    until(
        c,
        "the first step",
        "return location.pathname.startsWith('/steps/')",
    )
    .await;

    let ready = "var m = document.getElementById('step'); return !!(m && m.dataset.ready)";
    let mut full_loads = 0;
    for i in 0..steps {
        until(c, "the step to take Enter", ready).await;
        let here = js(c, "return document.getElementById('step').dataset.step").await;
        let enter: char = Key::Enter.into();
        if i % 3 == 1 {
            keys(c, &['a', enter]).await?;
        } else {
            keys(c, &[enter]).await?;
        }
        let recorded = i + 1;
        until(
            c,
            "the next step painted",
            &format!(
                "var p = JSON.parse(sessionStorage.getItem('ptp.paints') || '[]'); \
                 return p.length >= {recorded} && p[p.length - 1].step !== {here};"
            ),
        )
        .await;
        if js(c, "return window.ptpBenchMark === undefined").await == Value::Bool(true) {
            // A page load (no prefetched step) rather than a swap: counted apart.
            full_loads += usize::from(i > 0);
            js(c, "window.ptpBenchMark = 1; return true").await;
        }
    }
    let paints = js(
        c,
        "return JSON.parse(sessionStorage.getItem('ptp.paints') || '[]')",
    )
    .await;
    let ms = spans(&paints, "enter", "painted");
    let parts = Parts::of(&paints);
    drop(b);
    server.abort();

    let labelled: i64 = store
        .raw_scalar(
            "SELECT count(DISTINCT f.step_id) FROM labels l JOIN frontiers f ON f.id = l.frontier_id",
            (),
        )
        .await?;
    anyhow::ensure!(
        ms.len() == steps,
        "{} paints recorded for {steps} steps",
        ms.len()
    );
    let (median, p90, max, met) = verdict(&ms);
    println!(
        "bench page: Enter → next step on screen over {steps} steps of the demo (headless \
         chromium, 1440×900, server in process): median {median:.1} ms, p90 {p90:.1} ms, max \
         {max:.1} ms (targets: median ≤ {MEDIAN_TARGET_MS} ms, max ≤ {MAX_TARGET_MS} ms); \
         {full_loads} full page loads, {labelled} steps stored; {}",
        parts.describe()
    );
    anyhow::ensure!(
        labelled == steps as i64,
        "{labelled} steps stored for {steps} Enters"
    );
    Ok(met)
}

/// The demo labelled by ana and ben, who disagree on one frontier of every other step; the
/// number of disputed steps.
async fn label_with_disputes(store: &Store) -> anyhow::Result<usize> {
    use ptp_calib::store::save::{SaveRequest, Source};
    let frontiers: Vec<(i64, String, i64)> = store
        .raw_rows(
            "SELECT step_id, letter, position FROM frontiers ORDER BY step_id, position",
            (),
        )
        .await?;
    let mut disputed = 0;
    for name in ["ana", "ben"] {
        // The demo's own annotators when it has them (serve --demo makes ana and ben).
        let known: Vec<i64> = store
            .raw_column("SELECT id FROM annotators WHERE name = ?", (name,))
            .await?;
        if known.is_empty() {
            store.create_account(name, Role::Annotator).await?;
        }
        let who: i64 = store
            .raw_scalar("SELECT id FROM annotators WHERE name = ?", (name,))
            .await?;
        for step in frontiers.chunk_by(|a, b| a.0 == b.0) {
            let id = step[0].0;
            let differ = id % 2 == 0 && step.len() > 1;
            disputed += usize::from(name == "ana" && differ);
            let bad = step
                .iter()
                .filter(|(_, _, pos)| {
                    let ana = (id + pos) % 3 == 0;
                    if name == "ben" && differ && *pos == 1 {
                        !ana
                    } else {
                        ana
                    }
                })
                .map(|(_, letter, _)| letter.clone())
                .collect();
            // Saves follow the queue: the step is handed to them first.
            store.give_step(id, who).await?;
            store
                .save_labels(SaveRequest {
                    step_id: id,
                    annotator: who,
                    per_step: 2,
                    bad,
                    unsure: Vec::new(),
                    step_unsure: false,
                    note: None,
                    flag: None,
                    source: Source::Web,
                })
                .await?;
        }
    }
    Ok(disputed)
}

/// The adjudicator's page: Save & next → next disputed step painted over `wanted` steps (at
/// most one fewer than the demo's disputed steps: the last one leads to the queue).
async fn bench_adjudication(wanted: usize) -> anyhow::Result<bool> {
    let dir = tempfile::tempdir()?;
    let (store, base, server) = demo_server(dir.path()).await?;
    let disputed = label_with_disputes(&store).await?;
    let steps = wanted.min(disputed.saturating_sub(1)).max(1);
    let token = store.create_account("judge", Role::Adjudicator).await?;
    let b = browser(&dir.path().join("profile")).await?;
    let c = &b.client;
    sign_in(c, &base, &token).await?;
    until(c, "the queue", "return location.pathname === '/adjudicate'").await;
    c.goto(&format!("{base}/adjudicate")).await?;
    c.wait()
        .at_most(Duration::from_secs(20))
        .for_element(fantoccini::Locator::Id("first"))
        .await?
        .click()
        .await?;
    let ready = "var m = document.getElementById('adjudicate'); return !!(m && m.dataset.ready)";
    for i in 0..steps {
        until(c, "the disputed step painted", ready).await;
        let here = js(
            c,
            "return document.getElementById('adjudicate').dataset.step",
        )
        .await;
        keys(c, &['1', Key::Enter.into()]).await?;
        let recorded = i + 1;
        until(
            c,
            "the next disputed step painted",
            &format!(
                "var p = JSON.parse(sessionStorage.getItem('ptp.adj.paints') || '[]');                  return p.length >= {recorded} && p[p.length - 1].step !== {here};"
            ),
        )
        .await;
    }
    let paints = js(
        c,
        "return JSON.parse(sessionStorage.getItem('ptp.adj.paints') || '[]')",
    )
    .await;
    drop(b);
    server.abort();
    let ms = spans(&paints, "enter", "painted");
    let parts = Parts::of(&paints);
    let loads = paints
        .as_array()
        .map_or(0, |a| a.iter().filter(|p| p["swap"] != true).count());
    let decided: i64 = store
        .raw_scalar("SELECT count(*) FROM adjudications", ())
        .await?;
    anyhow::ensure!(
        ms.len() == steps,
        "{} paints recorded for {steps} steps",
        ms.len()
    );
    let (median, p90, max, met) = verdict(&ms);
    println!(
        "bench page (adjudication): Save & next → next disputed step on screen over {steps} of \
         the demo's {disputed} disputed steps (headless chromium, 1440×900, server in process): \
         median {median:.1} ms, p90 {p90:.1} ms, max {max:.1} ms (targets: median ≤ \
         {MEDIAN_TARGET_MS} ms, max ≤ {MAX_TARGET_MS} ms); {loads} page loads instead of a swap, \
         {decided} decisions stored; {}",
        parts.describe()
    );
    anyhow::ensure!(
        decided == steps as i64,
        "{decided} decisions stored for {steps} Enters"
    );
    Ok(met)
}

#[tokio::main(flavor = "multi_thread", worker_threads = 2)]
async fn main() -> anyhow::Result<()> {
    // `cargo bench` passes `--bench`; anything else of ours is read by name.
    let steps: usize = arg("--steps")
        .and_then(|s| s.parse().ok())
        .unwrap_or(50)
        .clamp(1, 90);
    let disputed: usize = arg("--disputed")
        .and_then(|s| s.parse().ok())
        .unwrap_or(90)
        .clamp(1, 90);
    let only = arg("--only");
    let ignore_targets = std::env::args().any(|a| a == "--ignore-targets");
    let mut met = true;
    if only.as_deref().is_none_or(|o| o == "step") {
        met &= bench_step(steps).await?;
    }
    if only.as_deref().is_none_or(|o| o == "adjudication") {
        met &= bench_adjudication(disputed).await?;
    }
    if !ignore_targets && !met {
        anyhow::bail!("target missed");
    }
    Ok(())
}
