//! The annotator's page in a real browser (issue 15): Enter → next step painted, over 50 steps
//! of the demo dataset in headless chromium (chromium and chromedriver from `PATH`).
//!
//! `cargo bench --bench page [-- --steps 50 --ignore-targets]`
//!
//! The server runs in this process on loopback (release build, the demo's 96 steps in a fresh
//! data folder); one annotator labels by keyboard: it waits until the page takes Enter (images
//! painted, 250 ms guard), marks nothing or one frontier, and presses Enter. The page itself
//! records, for every step, the keydown event's time and the time the next step is painted
//! (every image of it decoded, then two animation frames), so the figure is what the annotator
//! waits for: the save's round trip (the next step is shown only once the save is durable) plus
//! the client-side swap. Targets: median ≤ 50 ms, max ≤ 100 ms; the run exits non-zero when one
//! is missed (unless `--ignore-targets`).

use fantoccini::actions::{InputSource, KeyAction, KeyActions};
use fantoccini::key::Key;
use fantoccini::{Client, ClientBuilder};
use ptp_calib::store::{DataDir, Role, Store};
use ptp_calib::web::{self, AppState, WebConfig};
use serde_json::{Value, json};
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
    let i = ((sorted.len() - 1) as f64 * p).round() as usize;
    sorted[i]
}

#[tokio::main(flavor = "multi_thread", worker_threads = 2)]
async fn main() -> anyhow::Result<()> {
    // `cargo bench` passes `--bench`; anything else of ours is read by name.
    let steps: usize = arg("--steps")
        .and_then(|s| s.parse().ok())
        .unwrap_or(50)
        .clamp(1, 90);
    let ignore_targets = std::env::args().any(|a| a == "--ignore-targets");
    let (Some(chromium), Some(chromedriver)) = (
        find_exe(&["chromium", "chromium-browser", "google-chrome"]),
        find_exe(&["chromedriver"]),
    ) else {
        anyhow::bail!("bench page needs chromium and chromedriver on PATH");
    };

    let dir = tempfile::tempdir()?;
    let store = Store::open(&DataDir::new(dir.path().join("ptp-data"))).await?;
    ptp_calib::commands::serve::prepare_demo(&store).await?;
    let token = store.create_account("bench", Role::Annotator).await?;
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await?;
    let base = format!("http://{}", listener.local_addr()?);
    let app = web::router(AppState::new(store.clone(), WebConfig::default()));
    let server = tokio::spawn(async move { axum::serve(listener, app).await });

    let port = std::net::TcpListener::bind("127.0.0.1:0")?
        .local_addr()?
        .port();
    let mut driver = Command::new(chromedriver)
        .arg(format!("--port={port}"))
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()?;
    let profile = dir.path().join("profile");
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
    let c = loop {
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
    // The login link shows a confirm page; its "Sign in" button's POST starts the session.
    c.goto(&format!("{base}/login?token={token}")).await?;
    // The guidelines open by themselves on a first visit only: this annotator has seen them.
    js(&c, "localStorage.setItem('ptp.guide', 'seen'); return true").await;
    c.wait()
        .at_most(Duration::from_secs(20))
        .for_element(fantoccini::Locator::Id("sign-in"))
        .await?
        .click()
        .await?;
    until(
        &c,
        "the first step",
        "return location.pathname.startsWith('/steps/')",
    )
    .await;

    let ready = "var m = document.getElementById('step'); return !!(m && m.dataset.ready)";
    let mut full_loads = 0;
    for i in 0..steps {
        until(&c, "the step to take Enter", ready).await;
        let here = js(&c, "return document.getElementById('step').dataset.step").await;
        let mut keys = KeyActions::new("keyboard".into());
        if i % 3 == 1 {
            keys = keys
                .then(KeyAction::Down { value: 'a' })
                .then(KeyAction::Up { value: 'a' });
        }
        let enter: char = Key::Enter.into();
        keys = keys
            .then(KeyAction::Down { value: enter })
            .then(KeyAction::Up { value: enter });
        c.perform_actions(keys).await?;
        let recorded = i + 1;
        until(
            &c,
            "the next step painted",
            &format!(
                "var p = JSON.parse(sessionStorage.getItem('ptp.paints') || '[]'); \
                 return p.length >= {recorded} && p[p.length - 1].step !== {here};"
            ),
        )
        .await;
        if js(&c, "return window.ptpBenchMark === undefined").await == Value::Bool(true) {
            // A page load (no prefetched step) rather than a swap: counted apart.
            full_loads += usize::from(i > 0);
            js(&c, "window.ptpBenchMark = 1; return true").await;
        }
    }
    let paints = js(
        &c,
        "return JSON.parse(sessionStorage.getItem('ptp.paints') || '[]')",
    )
    .await;
    let span = |from: &str, to: &str| -> Vec<f64> {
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
    };
    let ms = span("enter", "painted");
    let (save, swap, decode, paint) = (
        span("enter", "saved"),
        span("saved", "swapped"),
        span("swapped", "decoded"),
        span("decoded", "painted"),
    );
    c.close().await.ok();
    let _ = driver.kill();
    let _ = driver.wait();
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
    let (median, p90, max) = (percentile(&ms, 0.5), percentile(&ms, 0.9), ms[ms.len() - 1]);
    println!(
        "bench page: Enter → next step painted over {steps} steps of the demo (headless chromium, \
         1440×900, server in process): median {median:.1} ms, p90 {p90:.1} ms, max {max:.1} ms \
         (targets: median ≤ {MEDIAN_TARGET_MS} ms, max ≤ {MAX_TARGET_MS} ms); {full_loads} full \
         page loads, {labelled} steps stored; medians of its parts: Enter → save answered \
         {:.1} ms, → next step in the document {:.1} ms, → its images decoded {:.1} ms, → two \
         frames painted {:.1} ms",
        percentile(&save, 0.5),
        percentile(&swap, 0.5),
        percentile(&decode, 0.5),
        percentile(&paint, 0.5),
    );
    anyhow::ensure!(
        labelled == steps as i64,
        "{labelled} steps stored for {steps} Enters"
    );
    if !ignore_targets && (median > MEDIAN_TARGET_MS || max > MAX_TARGET_MS) {
        anyhow::bail!("target missed");
    }
    Ok(())
}
