//! Real-browser tests: chromium + chromedriver over WebDriver, started by the test.
//!
//! Reported as ignored where build.rs found no chromium or chromedriver (`cfg(ptp_no_browser)`);
//! a missing browser fails the test everywhere else (see [`driver`]).
//! Install them with `apt-get install -y --no-install-recommends chromium chromium-driver`.

use crate::helpers::{serve_loopback, unlabelled_store};
use fantoccini::actions::{InputSource, KeyAction, KeyActions};
use fantoccini::key::Key;
use fantoccini::{Client, ClientBuilder};
use ptp_calib::store::Role;
use ptp_calib::web::{self, AppState, WebConfig};
use serde_json::{Value, json};
use std::os::unix::process::CommandExt;
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

pub(crate) const TIMEOUT: Duration = Duration::from_secs(20);

fn find_exe(names: &[&str]) -> Option<PathBuf> {
    let path = std::env::var_os("PATH")?;
    for dir in std::env::split_paths(&path) {
        for n in names {
            let p = dir.join(n);
            if p.is_file() {
                return Some(p);
            }
        }
    }
    None
}

pub(crate) struct Driver {
    child: Child,
    url: String,
    _profiles: tempfile::TempDir,
    chromium: PathBuf,
}

impl Drop for Driver {
    fn drop(&mut self) {
        // chromedriver runs in a process group of its own, with every browser it started: end
        // the whole group (a browser whose chromedriver is killed alone keeps running, and a
        // whole test run would leave one behind per test). Its pid stays reserved until the
        // wait below, so the group cannot be another's.
        end_group(&mut self.child);
    }
}

/// Kills the process group led by `child` (started with `process_group(0)`) and reaps `child`.
pub(crate) fn end_group(child: &mut Child) {
    if let Ok(pgid) = i32::try_from(child.id()) {
        // SAFETY: a plain system call on a process group we started.
        unsafe { libc::kill(-pgid, libc::SIGKILL) };
    }
    let _ = child.kill();
    let _ = child.wait();
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// Starts chromedriver: the one way a test gets a browser. A test that calls it carries
/// `#[cfg_attr(ptp_no_browser, ignore = "...")]`, so where build.rs found no chromium it is
/// reported as ignored; when it runs anyway and a tool is missing (chromium removed after the
/// build, `PTP_BROWSER_TESTS=required`, a test without the attribute, `--ignored`), this panics
/// with the reason: a browser test either runs, fails or is ignored, and never returns early as
/// passed.
pub(crate) fn driver() -> Driver {
    let chromium = find_exe(&["chromium", "chromium-browser", "google-chrome"]);
    let chromedriver = find_exe(&["chromedriver"]);
    let (Some(chromium), Some(chromedriver)) = (chromium, chromedriver) else {
        panic!(
            "this test needs chromium and chromedriver, and they are not both on PATH: {}",
            crate::helpers::missing_tool_reason(
                cfg!(ptp_no_browser),
                "PTP_BROWSER_TESTS",
                "ptp_no_browser",
                "apt-get install chromium chromium-driver"
            )
        );
    };
    let port = free_port();
    let child = Command::new(chromedriver)
        .arg(format!("--port={port}"))
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        // Its own process group, which its browsers join: see `Drop for Driver`.
        .process_group(0)
        .spawn()
        .expect("start chromedriver");
    Driver {
        child,
        url: format!("http://127.0.0.1:{port}"),
        _profiles: tempfile::tempdir().unwrap(),
        chromium,
    }
}

impl Driver {
    /// A new browser session with its own profile folder.
    pub(crate) async fn session(&self, name: &str) -> Client {
        self.session_with(name, true).await
    }

    /// A new browser session; `javascript: false` turns page scripts off (content setting).
    pub(crate) async fn session_with(&self, name: &str, javascript: bool) -> Client {
        self.session_full(name, javascript, None, false).await
    }

    /// A new browser session whose commands do not wait for a page's pictures: navigation
    /// ends at `DOMContentLoaded` (page load strategy "eager"), so a test can read a page whose
    /// pictures the server holds back.
    pub(crate) async fn session_eager(&self, name: &str) -> Client {
        self.session_full(name, true, None, true).await
    }

    /// A new browser session whose viewport is `width` × `height` CSS pixels (a phone's when
    /// narrow: device metrics emulated).
    pub(crate) async fn session_sized(&self, name: &str, width: u32, height: u32) -> Client {
        self.session_full(name, true, Some((width, height, 1.0)), false)
            .await
    }

    /// [`Driver::session_sized`] with `scale` device pixels per CSS pixel: 1280 × 720 at 150 %
    /// zoom is 853 × 480 at 1.5.
    pub(crate) async fn session_scaled(
        &self,
        name: &str,
        width: u32,
        height: u32,
        scale: f64,
    ) -> Client {
        self.session_full(name, true, Some((width, height, scale)), false)
            .await
    }

    async fn session_full(
        &self,
        name: &str,
        javascript: bool,
        size: Option<(u32, u32, f64)>,
        eager: bool,
    ) -> Client {
        let profile = self._profiles.path().join(name);
        std::fs::create_dir_all(&profile).unwrap();
        let mut caps = serde_json::Map::new();
        if eager {
            caps.insert("pageLoadStrategy".into(), json!("eager"));
        }
        caps.insert(
            "goog:chromeOptions".into(),
            json!({
                "binary": self.chromium,
                "args": [
                    "--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--disable-gpu",
                    "--no-first-run", "--disable-background-networking",
                    "--disable-component-update", "--disable-sync",
                    format!("--user-data-dir={}", profile.display()),
                ],
                "prefs": {
                    "profile.managed_default_content_settings.javascript":
                        if javascript { 1 } else { 2 }
                }
            }),
        );
        if let Some((width, height, scale)) = size {
            caps["goog:chromeOptions"]["mobileEmulation"] =
                json!({"deviceMetrics": {"width": width, "height": height, "pixelRatio": scale}});
        }
        let start = Instant::now();
        loop {
            let connector = hyper_util::client::legacy::connect::HttpConnector::new();
            match ClientBuilder::new(connector)
                .capabilities(caps.clone())
                .connect(&self.url)
                .await
            {
                Ok(c) => return c,
                // chromedriver may not be listening yet: an explicit wait with a deadline.
                Err(e) if start.elapsed() < TIMEOUT => {
                    let _ = e;
                    tokio::time::sleep(Duration::from_millis(100)).await;
                }
                Err(e) => panic!("cannot start a browser session: {e}"),
            }
        }
    }
}

/// Watches, in the page, every picture decoded (`decode()` of an `<img>` or an SVG `<image>`):
/// when each element's decoding settled, and how many are under way. It lives as long as the
/// document does (a swap keeps it).
pub(crate) async fn watch_decodes(c: &Client) {
    c.execute(
        "if (!window.ptpDecodes) { \
           var w = window.ptpDecodes = { at: new WeakMap(), pending: 0, done: 0 }; \
           [HTMLImageElement, SVGImageElement].forEach(function (C) { \
             var d = C.prototype.decode; \
             C.prototype.decode = function () { \
               var el = this; w.pending += 1; \
               return d.call(this).then(function (v) { \
                 w.at.set(el, performance.timeOrigin + performance.now()); w.pending -= 1; w.done += 1; return v; \
               }, function (e) { w.pending -= 1; w.done += 1; throw e; }); \
             }; \
           }); \
         }",
        vec![],
    )
    .await
    .unwrap();
}

/// Waits until the page has fetched a URL ending in `fetched` (resource timing) and no picture
/// has been decoding for a moment since (see [`watch_decodes`]): the step ahead is ready.
pub(crate) async fn until_fetched_and_decoded(c: &Client, fetched: &str) {
    let script = format!(
        "var w = window.ptpDecodes; \
         var got = performance.getEntriesByType('resource').some(function (e) {{ return e.name.endsWith({fetched:?}); }}); \
         return {{ got: got, pending: w.pending, done: w.done }};"
    );
    let mut last = Value::Null;
    let mut quiet = 0;
    let start = Instant::now();
    while quiet < 3 {
        assert!(
            start.elapsed() < TIMEOUT,
            "{fetched} not fetched and decoded: {last}"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
        let now = c.execute(&script, vec![]).await.unwrap();
        let settled = now["got"] == true && now["pending"] == 0 && now["done"].as_u64() > Some(0);
        quiet = if settled && now == last { quiet + 1 } else { 0 };
        last = now;
    }
}

/// The pictures of the element `root` that were not decoded before the Enter of the page's last
/// paint record (`records`: its sessionStorage key), by URL, with the record's step and the
/// number of pictures.
pub(crate) async fn pictures_decoded_after_enter(c: &Client, root: &str, records: &str) -> Value {
    c.execute(
        &format!(
            "var list = JSON.parse(sessionStorage.getItem({records:?}) || '[]'); var r = list[list.length - 1]; \
             var m = document.getElementById({root:?}); var w = window.ptpDecodes; \
             var pics = Array.prototype.slice.call(m.querySelectorAll('img, svg image')); \
             return {{ step: m.dataset.step, recorded: r ? r.step : null, pictures: pics.length, \
               late: pics.filter(function (el) {{ var t = w.at.get(el); return !(r && t < r.enter); }}) \
                 .map(function (el) {{ return el.getAttribute('src') || el.getAttribute('href'); }}) }};"
        ),
        vec![],
    )
    .await
    .unwrap()
}

/// Opens a login link and presses its confirm page's "Sign in" button (a plain form POST, with
/// or without JavaScript): the session starts with that POST, never with the link's GET. The
/// browser has seen the guidelines before (they open by themselves on a first visit only; see
/// [`sign_in_first_time`]).
pub(crate) async fn sign_in(c: &Client, link: &str) {
    c.goto(link).await.unwrap();
    c.execute(
        "try { localStorage.setItem('ptp.guide', 'seen'); } catch (e) {}",
        vec![],
    )
    .await
    .unwrap();
    press_sign_in(c, link).await;
}

/// [`sign_in`] in a browser that never saw the step page: the guidelines open on the first
/// step.
pub(crate) async fn sign_in_first_time(c: &Client, link: &str) {
    c.goto(link).await.unwrap();
    press_sign_in(c, link).await;
}

async fn press_sign_in(c: &Client, link: &str) {
    c.wait()
        .at_most(TIMEOUT)
        .for_element(fantoccini::Locator::Id("sign-in"))
        .await
        .unwrap_or_else(|e| panic!("no sign-in button at {link}: {e}"))
        .click()
        .await
        .unwrap();
}

/// The page's state as the test reads it. `ready` is `guarded` while a step page does not take
/// Enter yet (until its images are painted and 250 ms have passed), so a test presses
/// Enter when a person's Enter would be taken.
async fn state(c: &Client) -> Value {
    let v = c
        .execute(
            "var s = document.getElementById('status'); \
             var ptpReady = function () { var m = document.getElementById('step'); \
               return m && !m.dataset.ready ? 'guarded' : document.readyState; }; \
             return { path: location.pathname, \
               bad: Array.prototype.map.call(document.querySelectorAll('.card.bad'), function (e) { return e.dataset.letter; }), \
               checked: Array.prototype.map.call(document.querySelectorAll('input[name=bad]:checked'), function (e) { return e.value; }), \
               status: s ? s.textContent : null, \
               history: Array.prototype.map.call(document.querySelectorAll('.history-row'), function (e) { return e.textContent.replace(/\\s+/g, ' ').trim(); }), \
               nothing: !!document.getElementById('nothing-left'), \
               ready: ptpReady() };",
            vec![],
        )
        .await;
    v.unwrap_or(Value::Null)
}

/// Polls `read` (a page-state reader) until the page has loaded and `ok` holds: an explicit
/// wait with a deadline, no fixed sleeps. Shared by every browser test.
pub(crate) async fn poll<F, Fut>(what: &str, read: F, ok: impl Fn(&Value) -> bool) -> Value
where
    F: Fn() -> Fut,
    Fut: std::future::Future<Output = Value>,
{
    let start = Instant::now();
    loop {
        let s = read().await;
        if s["ready"] == "complete" && ok(&s) {
            return s;
        }
        if start.elapsed() > TIMEOUT {
            panic!("timed out waiting for {what}; page state: {s}");
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

/// Polls this test's page state until `ok` holds.
async fn wait_for(c: &Client, what: &str, ok: impl Fn(&Value) -> bool) -> Value {
    poll(what, || state(c), ok).await
}

pub(crate) async fn press(c: &Client, keys: &[char]) {
    let mut a = KeyActions::new("keyboard".into());
    for &k in keys {
        a = a
            .then(KeyAction::Down { value: k })
            .then(KeyAction::Up { value: k });
    }
    c.perform_actions(a).await.unwrap();
}

fn step_of(path: &Value) -> i64 {
    path.as_str()
        .and_then(|p| p.strip_prefix("/steps/"))
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| panic!("not a step page: {path}"))
}

/// The live processes (not zombies) of process group `pgid`, by name.
fn group_members(pgid: u32) -> Vec<String> {
    let mut names = Vec::new();
    for entry in std::fs::read_dir("/proc").unwrap().flatten() {
        let Ok(stat) = std::fs::read_to_string(entry.path().join("stat")) else {
            continue;
        };
        // "pid (name) state ppid pgrp ...": the name may hold spaces, so read after its ')'.
        let (Some(open), Some(close)) = (stat.find('('), stat.rfind(')')) else {
            continue;
        };
        let rest: Vec<&str> = stat[close + 1..].split_whitespace().collect();
        if rest.len() > 2 && rest[0] != "Z" && rest[2] == pgid.to_string() {
            names.push(stat[open + 1..close].to_string());
        }
    }
    names
}

#[cfg_attr(
    ptp_no_browser,
    ignore = "needs chromium and chromedriver (apt-get install chromium chromium-driver)"
)]
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_dropped_driver_leaves_no_browser_running() {
    let driver = driver();
    let pgid = driver.child.id();
    let c = driver.session("left-open").await;
    c.goto("about:blank").await.unwrap();
    // The session is never closed (as when a test fails half-way).
    let running = group_members(pgid);
    assert!(
        running
            .iter()
            .any(|n| n.contains("chrom") && n != "chromedriver"),
        "the browser is not in chromedriver's process group: {running:?}"
    );
    drop(c);
    drop(driver);
    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        let left = group_members(pgid);
        if left.is_empty() {
            break;
        }
        assert!(
            Instant::now() < deadline,
            "still running 10 s after the driver was dropped: {left:?}"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

#[cfg_attr(
    ptp_no_browser,
    ignore = "needs chromium and chromedriver (apt-get install chromium chromium-driver)"
)]
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn label_by_keyboard_blind_second_annotator_and_no_third() {
    let driver = driver();
    let t = unlabelled_store(4, 3, 5).await;
    let app = web::router(AppState::new(t.store.clone(), WebConfig::default()));
    let (base, server) = serve_loopback(app).await;
    let ana_token = t
        .store
        .create_account("ana", Role::Annotator)
        .await
        .unwrap();
    let ben_token = t
        .store
        .create_account("ben", Role::Annotator)
        .await
        .unwrap();
    let carl_token = t
        .store
        .create_account("carl", Role::Annotator)
        .await
        .unwrap();

    // Ana logs in by link and lands on her first step.
    let ana = driver.session("ana").await;
    sign_in(&ana, &format!("{base}/login?token={ana_token}")).await;
    let s = wait_for(&ana, "ana's first step", |s| {
        s["path"].as_str().is_some_and(|p| p.starts_with("/steps/"))
    })
    .await;
    let first = step_of(&s["path"]);
    assert_eq!(s["bad"], json!([]));
    assert_eq!(s["status"], "not labelled yet");

    // Keyboard only: A and C bad, then B on and off again.
    press(&ana, &['a', 'c', 'b', 'b']).await;
    wait_for(&ana, "A and C marked bad", |s| {
        s["bad"] == json!(["A", "C"])
    })
    .await;
    // Enter saves and goes to the next step.
    press(&ana, &[Key::Enter.into()]).await;
    let s = wait_for(&ana, "the next step", |s| {
        s["path"]
            .as_str()
            .is_some_and(|p| p.starts_with("/steps/") && p != format!("/steps/{first}"))
    })
    .await;
    let second = step_of(&s["path"]);
    assert_eq!(
        s["bad"],
        json!([]),
        "a fresh step starts with nothing marked"
    );

    // Backspace goes back to the previous step; its labels were kept, also after a reload.
    press(&ana, &[Key::Backspace.into()]).await;
    let s = wait_for(&ana, "back to the first step", |s| {
        s["path"] == format!("/steps/{first}")
    })
    .await;
    assert_eq!(s["checked"], json!(["A", "C"]));
    assert_eq!(s["status"], "saved ✓");
    ana.refresh().await.unwrap();
    let s = wait_for(&ana, "reloaded first step", |s| {
        s["path"] == format!("/steps/{first}")
    })
    .await;
    assert_eq!(s["bad"], json!(["A", "C"]));
    assert_eq!(s["history"].as_array().unwrap().len(), 3);

    // Change one (B becomes bad) and save; the history shows the change.
    press(&ana, &['b', Key::Enter.into()]).await;
    wait_for(&ana, "next after the change", |s| {
        s["path"] == format!("/steps/{second}")
    })
    .await;
    ana.goto(&format!("{base}/steps/{first}")).await.unwrap();
    let s = wait_for(&ana, "first step with history", |s| {
        s["history"].as_array().is_some_and(|h| h.len() == 4)
    })
    .await;
    assert_eq!(s["bad"], json!(["A", "B", "C"]));
    let newest = s["history"][0].as_str().unwrap();
    assert!(
        newest.contains("B") && newest.contains("not_bad → bad"),
        "{newest}"
    );
    let labels: Vec<(String, String)> = t.store.raw_rows("SELECT f.letter, l.label FROM labels l JOIN frontiers f ON f.id = l.frontier_id \
         JOIN annotators a ON a.id = l.annotator_id WHERE a.name = 'ana' AND f.step_id = ? ORDER BY f.position", (first,))
    .await
    .unwrap();
    assert_eq!(
        labels,
        [("A", "bad"), ("B", "bad"), ("C", "bad")].map(|(a, b)| (a.to_string(), b.to_string()))
    );

    // Ben, in a second browser session, gets the same first step as its second annotator, and
    // does not see Ana's labels.
    let ben = driver.session("ben").await;
    sign_in(&ben, &format!("{base}/login?token={ben_token}")).await;
    let s = wait_for(&ben, "ben's step", |s| {
        s["path"].as_str().is_some_and(|p| p.starts_with("/steps/"))
    })
    .await;
    assert_eq!(step_of(&s["path"]), first);
    assert_eq!(s["bad"], json!([]));
    assert_eq!(s["checked"], json!([]));
    assert_eq!(s["history"], json!([]));
    let html = ben.source().await.unwrap();
    assert!(!html.contains("ana"), "ben's page never names ana");

    // Carl, a third annotator, is not given it (ana is done, ben holds the second slot).
    let next: Value = reqwest::Client::new()
        .get(format!("{base}/api/next"))
        .bearer_auth(&carl_token)
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    let carl_step = next["step_id"].as_i64();
    assert!(carl_step.is_some());
    assert_ne!(carl_step, Some(first));

    // Ben labels with "no bad frontiers" (Enter alone).
    press(&ben, &[Key::Enter.into()]).await;
    let s = wait_for(&ben, "ben's next step", |s| {
        s["path"]
            .as_str()
            .is_some_and(|p| p.starts_with("/steps/") && p != format!("/steps/{first}"))
    })
    .await;
    let ben_second = step_of(&s["path"]);
    // `!` proposes a flag in its own confirmation (a reason is proposed and can be edited);
    // Enter there confirms it, and Enter on the page saves it.
    press(&ben, &['!']).await;
    press(&ben, &[Key::Enter.into()]).await;
    wait_for(&ben, "the flag confirmed", |s| {
        s["status"].as_str().is_some_and(|t| t.contains("flag"))
    })
    .await;
    press(&ben, &[Key::Enter.into()]).await;
    wait_for(&ben, "after flagging", |s| {
        s["path"] != format!("/steps/{ben_second}")
    })
    .await;
    let reason: String = t.store.raw_scalar("SELECT reason FROM flags fl JOIN annotators a ON a.id = fl.annotator_id WHERE a.name = 'ben' AND fl.step_id = ?", (ben_second,))
    .await
    .unwrap();
    assert_eq!(reason, "unclear question");
    let n: i64 = t.store.raw_scalar("SELECT count(DISTINCT l.annotator_id) FROM labels l JOIN frontiers f ON f.id = l.frontier_id WHERE f.step_id = ?", (first,))
    .await
    .unwrap();
    assert_eq!(n, 2);

    ana.close().await.unwrap();
    ben.close().await.unwrap();
    server.abort();
}

/// Without JavaScript the step page still labels a step: clicking a card checks it and shows it
/// bad (CSS only), keys do nothing, and "Save & next" is a plain form post.
#[cfg_attr(
    ptp_no_browser,
    ignore = "needs chromium and chromedriver (apt-get install chromium chromium-driver)"
)]
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_step_page_labels_without_javascript() {
    let driver = driver();
    let t = unlabelled_store(3, 3, 8).await;
    let app = web::router(AppState::new(t.store.clone(), WebConfig::default()));
    let (base, server) = serve_loopback(app).await;
    let token = t
        .store
        .create_account("ana", Role::Annotator)
        .await
        .unwrap();
    let c = driver.session_with("nojs", false).await;
    sign_in(&c, &format!("{base}/login?token={token}")).await;
    // Signing in redirects to /, which redirects to the first step.
    let start = Instant::now();
    let first = loop {
        let url = c.current_url().await.unwrap();
        if let Some(id) = url.path().strip_prefix("/steps/") {
            break id.parse::<i64>().unwrap();
        }
        assert!(
            start.elapsed() < TIMEOUT,
            "no step page without JavaScript: {url}"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    };
    let border = |letter: &'static str| {
        let c = c.clone();
        async move {
            c.find(fantoccini::Locator::Id(&format!("card-{letter}")))
                .await
                .unwrap()
                .css_value("border-top-color")
                .await
                .unwrap()
        }
    };
    let plain = border("A").await;
    // Keys belong to the script: with scripts off, B stays unchecked.
    press(&c, &['b']).await;
    c.find(fantoccini::Locator::Id("card-A"))
        .await
        .unwrap()
        .click()
        .await
        .unwrap();
    let bad = border("A").await;
    assert_ne!(bad, plain, "a checked card looks bad without JavaScript");
    assert_eq!(bad, "rgba(192, 57, 43, 1)", "the bad colour");
    assert_eq!(
        border("B").await,
        plain,
        "keys do nothing without JavaScript"
    );
    c.find(fantoccini::Locator::Id("save-next"))
        .await
        .unwrap()
        .click()
        .await
        .unwrap();
    let start = Instant::now();
    loop {
        let url = c.current_url().await.unwrap();
        if url.path().starts_with("/steps/") && url.path() != format!("/steps/{first}") {
            break;
        }
        assert!(
            start.elapsed() < TIMEOUT,
            "the form post did not move on: {url}"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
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
        [("A", "bad"), ("B", "not_bad"), ("C", "not_bad")]
            .map(|(a, b)| (a.to_string(), b.to_string()))
    );
    c.close().await.ok();
    server.abort();
}
