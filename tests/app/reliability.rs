//! The fault and load suite, black-box against the real binary over loopback:
//! SIGKILL mid-stream, import killed half-way, 64 concurrent clients, abuse.
//!
//! Each test appends its figures as one line to `target/ptp-reliability.txt`, which `.ci/run`
//! prints after the tests.

use crate::helpers::{bin, fresh_data};
use ptp_calib::store::{DataDir, Store, synth};
use std::collections::{BTreeSet, HashMap};
use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// Acknowledged writes: (step id, client index) → frontier ids marked bad.
type Acked = HashMap<(i64, usize), BTreeSet<String>>;

/// Appends one line of figures to the suite's summary file.
pub fn record(line: &str) {
    use std::io::Write;
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("target")
        .join("ptp-reliability.txt");
    if let Ok(mut f) = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
    {
        let _ = writeln!(f, "{line}");
    }
    eprintln!("{line}");
}

/// The real server binary on a loopback port chosen by the OS.
pub struct Server {
    pub child: Child,
    pub base: String,
}

impl Server {
    /// Starts `ptp-calib serve --addr 127.0.0.1:0` and waits for the line announcing its address.
    pub fn start(data: &Path, extra: &[&str]) -> Server {
        let mut child = Command::new(bin())
            .arg("--data")
            .arg(data)
            .args(["serve", "--addr", "127.0.0.1:0"])
            .args(extra)
            .env("PTP_LOG", "warn")
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .expect("start server");
        let stdout = child.stdout.take().expect("piped");
        let mut reader = BufReader::new(stdout);
        let deadline = Instant::now() + Duration::from_secs(60);
        let mut line = String::new();
        let base = loop {
            line.clear();
            assert!(
                Instant::now() < deadline,
                "server did not announce its address"
            );
            let n = reader.read_line(&mut line).expect("read server stdout");
            assert!(n > 0, "server exited before announcing its address");
            if let Some(i) = line.find("listening on http://") {
                break line[i + "listening on ".len()..]
                    .trim()
                    .trim_end_matches('/')
                    .to_string();
            }
        };
        // Keep draining stdout so the server never blocks on a full pipe.
        std::thread::spawn(move || {
            let mut sink = String::new();
            while reader.read_line(&mut sink).map(|n| n > 0).unwrap_or(false) {
                sink.clear();
            }
        });
        Server { child, base }
    }

    pub fn kill(mut self) {
        let _ = self.child.kill(); // SIGKILL on Unix
        let _ = self.child.wait();
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Runs `ptp-calib --data DATA ARGS...` to completion and asserts it succeeded.
pub(crate) fn ptp_ok(data: &Path, args: &[&std::ffi::OsStr]) -> std::process::Output {
    let out = Command::new(bin())
        .arg("--data")
        .arg(data)
        .args(args)
        .output()
        .expect("run ptp-calib");
    assert!(
        out.status.success(),
        "ptp-calib {args:?} failed: {}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

/// Creates an account with the CLI and returns its token.
pub fn add_account(data: &Path, name: &str, role: &str) -> String {
    let out = Command::new(bin())
        .arg("--data")
        .arg(data)
        .args(["annotators", "add", name, "--role", role, "--json"])
        .output()
        .expect("annotators add");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("json");
    v["token"].as_str().expect("token").to_string()
}

/// A synthetic store in a fresh folder, closed again so a server process can own it.
pub(crate) async fn synthetic_store(steps: u32, frontiers: u32) -> (tempfile::TempDir, DataDir) {
    let t = fresh_data().await;
    let spec = synth::SynthSpec {
        steps,
        frontiers_per_step: frontiers,
        annotators: vec![],
        ..Default::default()
    };
    synth::generate(&t.data, &spec)
        .await
        .expect("synthetic store");
    t.store.close().await;
    (t.dir, t.data)
}

pub(crate) fn client() -> reqwest::Client {
    reqwest::Client::builder()
        .timeout(Duration::from_secs(20))
        .build()
        .expect("client")
}

/// One annotator's loop: next → get → put, until `stop`. Returns acknowledged writes:
/// step id → the set of frontier ids marked bad in the last acknowledged PUT.
async fn annotate_loop(
    base: String,
    token: String,
    stop: Instant,
    seed: u64,
    errors: Arc<Mutex<Vec<String>>>,
) -> HashMap<i64, BTreeSet<String>> {
    let http = client();
    let mut acked = HashMap::new();
    let mut n = seed;
    while Instant::now() < stop {
        let Ok(r) = http
            .get(format!("{base}/api/next"))
            .bearer_auth(&token)
            .send()
            .await
        else {
            break;
        };
        if !r.status().is_success() {
            errors.lock().unwrap().push(format!("next: {}", r.status()));
            break;
        }
        let Ok(v) = r.json::<serde_json::Value>().await else {
            break;
        };
        let Some(step_id) = v["step_id"].as_i64() else {
            break;
        };
        let Ok(r) = http
            .get(format!("{base}/api/steps/{step_id}"))
            .bearer_auth(&token)
            .send()
            .await
        else {
            break;
        };
        let Ok(step) = r.json::<serde_json::Value>().await else {
            break;
        };
        let ids: Vec<String> = step["frontiers"]
            .as_array()
            .unwrap()
            .iter()
            .map(|f| f["id"].as_str().unwrap().to_string())
            .collect();
        n = n
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        let bad: BTreeSet<String> = ids
            .iter()
            .enumerate()
            .filter(|(i, _)| (n >> (33 + i)) & 1 == 1)
            .map(|(_, id)| id.clone())
            .collect();
        let body = serde_json::json!({"bad": bad, "flag": null});
        match http
            .put(format!("{base}/api/steps/{step_id}/labels"))
            .bearer_auth(&token)
            .json(&body)
            .send()
            .await
        {
            Ok(r) if r.status().is_success() => {
                acked.insert(step_id, bad);
            }
            Ok(r) if r.status().as_u16() == 409 => {}
            Ok(r) => {
                let status = r.status();
                let text = r.text().await.unwrap_or_default();
                errors.lock().unwrap().push(format!("put: {status} {text}"));
            }
            Err(_) => break, // the server is gone (killed): stop this client
        }
    }
    acked
}

/// Reads the database directly: (step id, annotator name) → frontier letters labelled bad.
pub(crate) async fn labels_in_db(data: &DataDir) -> HashMap<(i64, String), BTreeSet<String>> {
    let pool = Store::open(data).await.unwrap();
    let rows: Vec<(i64, String, String, String)> = pool.raw_rows("SELECT f.step_id, a.name, f.letter, l.label FROM labels l JOIN frontiers f ON f.id = l.frontier_id JOIN annotators a ON a.id = l.annotator_id", ())
    .await
    .unwrap();
    pool.close().await;
    let mut out: HashMap<(i64, String), BTreeSet<String>> = HashMap::new();
    for (step, who, letter, label) in rows {
        let e = out.entry((step, who)).or_default();
        if label == "bad" {
            e.insert(letter);
        }
    }
    out
}

pub(crate) fn check_passes(data: &DataDir) {
    ptp_ok(data.root(), &["check".as_ref()]);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn sigkill_mid_stream_loses_no_acknowledged_write() {
    let (_dir, data) = synthetic_store(400, 5).await;
    let names: Vec<String> = (0..6).map(|i| format!("crash{i}")).collect();
    let tokens: Vec<String> = names
        .iter()
        .map(|n| add_account(data.root(), n, "annotator"))
        .collect();
    let server = Server::start(data.root(), &[]);
    let errors = Arc::new(Mutex::new(Vec::new()));
    let stop = Instant::now() + Duration::from_secs(20);
    let tasks: Vec<_> = tokens
        .iter()
        .enumerate()
        .map(|(i, t)| {
            tokio::spawn(annotate_loop(
                server.base.clone(),
                t.clone(),
                stop,
                i as u64 + 1,
                errors.clone(),
            ))
        })
        .collect();
    tokio::time::sleep(Duration::from_millis(1500)).await;
    server.kill();
    let mut acked = HashMap::new();
    for (i, t) in tasks.into_iter().enumerate() {
        for (step, bad) in t.await.unwrap() {
            acked.insert((step, names[i].clone()), bad);
        }
    }
    assert!(
        errors.lock().unwrap().is_empty(),
        "{:?}",
        errors.lock().unwrap()
    );
    assert!(
        acked.len() > 10,
        "too few writes before the kill to mean anything: {}",
        acked.len()
    );
    // Restart on the same data: it must come up, and hold every acknowledged write.
    let server = Server::start(data.root(), &[]);
    let r = client()
        .get(format!("{}/api/next", server.base))
        .bearer_auth(&tokens[0])
        .send()
        .await
        .unwrap();
    assert!(r.status().is_success());
    server.kill();
    let db = labels_in_db(&data).await;
    let mut lost = 0;
    for (key, bad) in &acked {
        if db.get(key) != Some(bad) {
            lost += 1;
        }
    }
    check_passes(&data);
    record(&format!(
        "reliability: SIGKILL mid-stream survived: {} acknowledged step writes from {} clients, labels lost = {lost}, check ok",
        acked.len(),
        names.len()
    ));
    assert_eq!(lost, 0);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn sixty_four_clients_on_a_few_steps() {
    let (_dir, data) = synthetic_store(6, 4).await;
    let tokens: Vec<String> = (0..64)
        .map(|i| add_account(data.root(), &format!("load{i:02}"), "annotator"))
        .collect();
    let server = Server::start(data.root(), &[]);
    let base = server.base.clone();
    let stop = Instant::now() + Duration::from_secs(4);
    let stats = Arc::new(Mutex::new((0u64, 0u64, Vec::<String>::new()))); // (requests, conflicts, errors)
    let put_acks = Arc::new(std::sync::atomic::AtomicU64::new(0));
    let acked: Arc<Mutex<Acked>> = Arc::new(Mutex::new(HashMap::new()));
    let step_ids: Vec<i64> = {
        let pool = Store::open(&data).await.unwrap();
        let ids: Vec<(i64,)> = pool
            .raw_rows("SELECT id FROM steps ORDER BY id", ())
            .await
            .unwrap();
        pool.close().await;
        ids.into_iter().map(|(i,)| i).collect()
    };
    let mut tasks = Vec::new();
    for (who, token) in tokens.iter().enumerate() {
        let (base, token, stats, acked, step_ids) = (
            base.clone(),
            token.clone(),
            stats.clone(),
            acked.clone(),
            step_ids.clone(),
        );
        let put_acks = put_acks.clone();
        tasks.push(tokio::spawn(async move {
            let http = client();
            let mut n = who as u64 * 7919 + 1;
            while Instant::now() < stop {
                n = n
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                let step = step_ids[(n >> 40) as usize % step_ids.len()];
                let (kind, resp) = match (n >> 20) % 3 {
                    0 => (
                        "next",
                        http.get(format!("{base}/api/next"))
                            .bearer_auth(&token)
                            .send()
                            .await,
                    ),
                    1 => (
                        "get",
                        http.get(format!("{base}/api/steps/{step}"))
                            .bearer_auth(&token)
                            .send()
                            .await,
                    ),
                    _ => {
                        let letters = ["A", "B", "C", "D"];
                        let bad: BTreeSet<String> = letters
                            .iter()
                            .enumerate()
                            .filter(|(i, _)| (n >> (10 + i)) & 1 == 1)
                            .map(|(_, l)| l.to_string())
                            .collect();
                        let body = serde_json::json!({"bad": bad, "flag": null});
                        let r = http
                            .put(format!("{base}/api/steps/{step}/labels"))
                            .bearer_auth(&token)
                            .json(&body)
                            .send()
                            .await;
                        if let Ok(r) = &r {
                            if r.status().is_success() {
                                put_acks.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                                acked.lock().unwrap().insert((step, who), bad);
                            }
                        }
                        ("put", r)
                    }
                };
                let mut s = stats.lock().unwrap();
                s.0 += 1;
                match resp {
                    Ok(r) if r.status().is_success() => {}
                    // A full step is refused to annotators who are not among its labellers.
                    Ok(r) if r.status().as_u16() == 409 && kind != "next" => s.1 += 1,
                    Ok(r) => s.2.push(format!("{kind}: {}", r.status())),
                    Err(e) => s.2.push(format!("{kind}: {e}")),
                }
            }
        }));
    }
    for t in tasks {
        t.await.unwrap();
    }
    server.kill();
    let (requests, conflicts, errors) = stats.lock().unwrap().clone();
    let db = labels_in_db(&data).await;
    let acked = acked.lock().unwrap().clone();
    let mut lost = 0;
    for ((step, who), bad) in &acked {
        if db.get(&(*step, format!("load{who:02}"))) != Some(bad) {
            lost += 1;
        }
    }
    let mut per_step: HashMap<i64, usize> = HashMap::new();
    for (step, _) in db.keys() {
        *per_step.entry(*step).or_default() += 1;
    }
    let over = per_step.values().filter(|n| **n > 2).count();
    let pool = Store::open(&data).await.unwrap();
    let dup: i64 = pool.raw_scalar("SELECT COUNT(*) FROM (SELECT frontier_id, annotator_id FROM labels GROUP BY 1, 2 HAVING COUNT(*) > 1)", ())
        .await
        .unwrap();
    pool.close().await;
    check_passes(&data);
    record(&format!(
        "reliability: 64 clients × 4 s on {} steps held: {requests} requests, {} acknowledged label PUTs on {} (step, annotator) pairs, {conflicts} refused as full (409), server errors = {}, labels lost = {lost}, duplicated = {dup}, steps over 2 annotators = {over}",
        step_ids.len(),
        put_acks.load(std::sync::atomic::Ordering::Relaxed),
        acked.len(),
        errors.len()
    ));
    assert!(errors.is_empty(), "{:?}", &errors[..errors.len().min(10)]);
    assert_eq!((lost, dup, over), (0, 0, 0));
}

/// SIGKILL lands deliberately in each phase of an import (timed kills never show
/// which phase they hit): the import stops at a test-only pause point (`PTP_TEST_PAUSE_AT`,
/// debug builds), says so on stderr, and is killed there. Before the commit the store holds
/// nothing of the run; after it, all of it; `check` passes every time.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
#[cfg_attr(
    not(debug_assertions),
    ignore = "the import's pause points exist only in debug builds"
)]
async fn import_killed_in_each_phase_leaves_all_or_nothing() {
    use std::io::Read;
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    // Several episodes, so the `write` pause (after the first episode's rows) is mid-transaction.
    ptp_calib::demo::write_demo(&run, 6, 11).unwrap();
    let data = DataDir::new(dir.path().join("data"));
    // Let an import complete once elsewhere to learn the full counts.
    let reference = DataDir::new(dir.path().join("reference"));
    ptp_ok(reference.root(), &["import".as_ref(), run.as_os_str()]);
    let full = status(&reference);
    let mut outcomes = Vec::new();
    for (phase, expect_whole) in [
        ("staged", false),
        ("write", false),
        ("commit", false),
        ("committed", true),
    ] {
        let mut child = Command::new(bin())
            .arg("--data")
            .arg(data.root())
            .arg("import")
            .arg(&run)
            .env(ptp_calib::store::import::TEST_PAUSE_VAR, phase)
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        // Wait for the import to say it reached the phase, then kill it there.
        let mut stderr = child.stderr.take().unwrap();
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            let mut seen = Vec::new();
            let mut buf = [0u8; 256];
            while let Ok(n) = stderr.read(&mut buf) {
                if n == 0 {
                    break;
                }
                seen.extend_from_slice(&buf[..n]);
                let _ = tx.send(String::from_utf8_lossy(&seen).into_owned());
            }
        });
        let marker = format!("ptp-test: import paused at {phase}");
        let deadline = Instant::now() + Duration::from_secs(120);
        loop {
            match rx.recv_timeout(Duration::from_millis(100)) {
                Ok(text) if text.contains(&marker) => break,
                Ok(_) | Err(std::sync::mpsc::RecvTimeoutError::Timeout) => {}
                Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => {
                    panic!("the import ended before reaching {phase}")
                }
            }
            assert!(
                Instant::now() < deadline,
                "the import never reached {phase}"
            );
        }
        assert!(
            child.try_wait().unwrap().is_none(),
            "the import exited at {phase}"
        );
        child.kill().unwrap();
        child.wait().unwrap();
        let s = status(&data);
        let whole = s["episodes"] == full["episodes"]
            && s["steps"] == full["steps"]
            && s["frontiers"] == full["frontiers"];
        let none = s["episodes"] == 0 && s["steps"] == 0 && s["frontiers"] == 0;
        assert!(
            if expect_whole { whole } else { none },
            "killed at {phase}: {s} (full: {full})"
        );
        outcomes.push(format!(
            "{phase} → {}",
            if whole { "whole" } else { "nothing" }
        ));
        if data.db_path().exists() {
            check_passes(&data);
        }
    }
    // Importing again completes (a no-op after the committed kill) and equals the reference.
    ptp_ok(data.root(), &["import".as_ref(), run.as_os_str()]);
    assert_eq!(status(&data)["frontiers"], full["frontiers"]);
    check_passes(&data);
    record(&format!(
        "reliability: import killed by SIGKILL in each phase ({}), store whole or empty every time, check ok",
        outcomes.join(", ")
    ));
}

fn status(data: &DataDir) -> serde_json::Value {
    if !data.db_path().exists() {
        return serde_json::json!({"episodes": 0, "steps": 0, "frontiers": 0});
    }
    let out = ptp_ok(data.root(), &["status".as_ref(), "--json".as_ref()]);
    serde_json::from_slice(&out.stdout).unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn abuse_over_loopback() {
    let (_dir, data) = synthetic_store(4, 3).await;
    {
        let pool = Store::open(&data).await.unwrap();
        pool.raw_execute("UPDATE episodes SET question = '<script>alert(1)</script><img src=x onerror=alert(2)> where?'", ())
            .await
            .unwrap();
        // An episode id a spreadsheet would run.
        pool.raw_execute(
            "UPDATE episodes SET episode_id = '=HYPERLINK(\"http://evil.example\")'",
            (),
        )
        .await
        .unwrap();
        pool.close().await;
    }
    let ana = add_account(data.root(), "ana", "annotator");
    let ben = add_account(data.root(), "ben", "annotator");
    let admin = add_account(data.root(), "root", "admin");
    let judge = add_account(data.root(), "judge", "adjudicator");
    let server = Server::start(data.root(), &[]);
    let base = server.base.clone();
    let http = reqwest::Client::builder()
        .redirect(reqwest::redirect::Policy::none())
        .build()
        .unwrap();
    // Every hostile request below, by kind, pushed as it is sent; each is asserted refused (or
    // rendered inert), so the count recorded at the end is of requests that were checked.
    let mut hostile: Vec<&str> = Vec::new();

    // No session: pages send to the login page, the API answers 401.
    for path in ["/", "/steps/1", "/mine", "/progress"] {
        hostile.push("a page without a session");
        let r = http.get(format!("{base}{path}")).send().await.unwrap();
        let loc = r
            .headers()
            .get("location")
            .map(|v| v.to_str().unwrap().to_string())
            .unwrap_or_default();
        assert!(
            r.status().is_redirection() && loc.starts_with("/login"),
            "{path}: {} {loc}",
            r.status()
        );
    }
    for (method, path) in [
        ("GET", "/api/next"),
        ("GET", "/api/steps/1"),
        ("PUT", "/api/steps/1/labels"),
        ("GET", "/api/progress"),
    ] {
        for auth in [None, Some("Bearer nope"), Some("Basic YTpi")] {
            hostile.push("an API call with no or a bad token");
            let mut req = http.request(method.parse().unwrap(), format!("{base}{path}"));
            if let Some(a) = auth {
                req = req.header("authorization", a);
            }
            let r = req
                .json(&serde_json::json!({"bad": []}))
                .send()
                .await
                .unwrap();
            assert_eq!(r.status(), 401, "{method} {path} with {auth:?}");
        }
    }

    // Both are handed step 1 first (saves follow the queue).
    assert_eq!(next_step(&base, &ben).await, Some(1));
    assert_eq!(next_step(&base, &ana).await, Some(1));
    // A's token cannot read or write as B: writes land on the token's owner by construction.
    let put = |token: String, step: i64, bad: Vec<&'static str>| {
        let http = http.clone();
        let base = base.clone();
        async move {
            http.put(format!("{base}/api/steps/{step}/labels"))
                .bearer_auth(token)
                .json(&serde_json::json!({"bad": bad, "flag": null}))
                .send()
                .await
                .unwrap()
                .status()
        }
    };
    // Naming another annotator in the body is refused (or could only ever write as the owner).
    hostile.push("a body naming another annotator");
    let r = http
        .put(format!("{base}/api/steps/1/labels"))
        .bearer_auth(&ana)
        .json(&serde_json::json!({"bad": ["C"], "flag": null, "annotator": "ben"}))
        .send()
        .await
        .unwrap();
    assert!(
        r.status().is_client_error(),
        "a body naming another annotator: {}",
        r.status()
    );
    assert!(put(ben.clone(), 1, vec!["A"]).await.is_success());
    assert!(put(ana.clone(), 1, vec!["B"]).await.is_success());
    let db = labels_in_db(&data).await;
    assert_eq!(
        db[&(1, "ben".to_string())],
        BTreeSet::from(["A".to_string()])
    );
    assert_eq!(
        db[&(1, "ana".to_string())],
        BTreeSet::from(["B".to_string()])
    );
    let v: serde_json::Value = http
        .get(format!("{base}/api/steps/1"))
        .bearer_auth(&ana)
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(
        v["labels"]["A"], "not_bad",
        "ana sees her own labels only: {v}"
    );
    assert_eq!(v["labels"]["B"], "bad");

    // Cross-origin form POST with a valid session is refused and writes nothing.
    let cookie = session_cookie(&base, &admin).await;
    // The step form posted with a session cookie from `origin`: its status.
    let step_form = |step: i64, cookie: String, origin: String, body: &'static str| {
        let (http, base) = (http.clone(), base.clone());
        async move {
            http.post(format!("{base}/steps/{step}"))
                .header("cookie", cookie)
                .header("origin", origin)
                .header("content-type", "application/x-www-form-urlencoded")
                .body(body)
                .send()
                .await
                .unwrap()
                .status()
        }
    };
    for origin in ["http://evil.example", "null"] {
        hostile.push("a cross-origin form post");
        let status = step_form(2, cookie.clone(), origin.into(), "bad=A&bad=B").await;
        assert_eq!(status, 403, "origin {origin}");
    }
    assert!(
        !labels_in_db(&data)
            .await
            .contains_key(&(2, "root".to_string()))
    );

    // Paths that try to leave the image store.
    for path in [
        "/images/..%2f..%2fptp.sqlite",
        "/images/..%2F..%2Fptp.sqlite",
        "/thumbs/..%2f..%2fptp.sqlite",
        "/images/%2fetc%2fpasswd",
        "/images//etc/passwd",
        "/images/../ptp.sqlite",
    ] {
        hostile.push("a path leaving the image store");
        let r = http
            .get(format!("{base}{path}"))
            .bearer_auth(&ana)
            .send()
            .await
            .unwrap();
        assert!(
            r.status() == 404 || r.status() == 400,
            "{path}: {}",
            r.status()
        );
    }

    // A body announced as 50 MB is refused with 413 before any of it is read: the headers
    // alone get the answer (the body is never sent).
    hostile.push("a 50 MB body");
    {
        use std::io::{Read, Write};
        let addr = base.trim_start_matches("http://").to_string();
        let mut sock = std::net::TcpStream::connect(&addr).unwrap();
        sock.set_read_timeout(Some(Duration::from_secs(10)))
            .unwrap();
        write!(
            sock,
            "PUT /api/steps/1/labels HTTP/1.1\r\nHost: {addr}\r\nAuthorization: Bearer {ana}\r\n\
             Content-Type: application/json\r\nContent-Length: {}\r\n\r\n",
            50 * 1024 * 1024
        )
        .unwrap();
        let t0 = Instant::now();
        let mut head = [0u8; 12];
        sock.read_exact(&mut head)
            .expect("an answer before the body is sent");
        assert_eq!(&head, b"HTTP/1.1 413", "{}", String::from_utf8_lossy(&head));
        assert!(t0.elapsed() < Duration::from_secs(5));
    }

    // HTML in the question and in a flag reason renders as text. Step 3 is handed to ana
    // first (saves follow the queue: step 2 before it, labelled none bad).
    assert_eq!(next_step(&base, &ana).await, Some(2));
    assert!(put(ana.clone(), 2, vec![]).await.is_success());
    assert_eq!(next_step(&base, &ana).await, Some(3));
    hostile.push("HTML in a flag reason");
    let r = http
        .put(format!("{base}/api/steps/3/labels"))
        .bearer_auth(&ana)
        .json(&serde_json::json!({"bad": [], "flag": "<script>alert(3)</script> broken"}))
        .send()
        .await
        .unwrap();
    assert!(r.status().is_success());
    let page = http
        .get(format!("{base}/steps/1"))
        .header("cookie", &cookie)
        .send()
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    assert!(
        !page.contains("<script>alert(1)") && !page.contains("<img src=x"),
        "question rendered as HTML"
    );
    let progress = http
        .get(format!("{base}/progress"))
        .header("cookie", &cookie)
        .send()
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    assert!(
        progress.contains("broken"),
        "flag listed on the progress page"
    );
    assert!(
        !progress.contains("<script>alert(3)"),
        "flag reason rendered as HTML"
    );

    // The adjudicator opens a step ana alone labelled (refused, nothing shown),
    // then tries to label it like her (refused on every labelling route).
    hostile.push("an adjudicator opening a step before it has its annotators");
    assert_eq!(next_step(&base, &ana).await, Some(4));
    assert!(put(ana.clone(), 4, vec!["A"]).await.is_success());
    let judge_cookie = session_cookie(&base, &judge).await;
    let r = http
        .get(format!("{base}/adjudicate/steps/4"))
        .header("cookie", &judge_cookie)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 409);
    assert!(!r.text().await.unwrap().contains("data-annotator"));
    for (method, path) in [("GET", "/api/next"), ("GET", "/api/steps/4")] {
        hostile.push("an adjudicator on a labelling route");
        let r = http
            .request(method.parse().unwrap(), format!("{base}{path}"))
            .bearer_auth(&judge)
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 403, "adjudicator {method} {path}");
    }
    hostile.push("an adjudicator on a labelling route");
    assert_eq!(put(judge.clone(), 4, vec!["A"]).await, 403);
    hostile.push("an adjudicator on a labelling route");
    let status = step_form(4, judge_cookie.clone(), base.clone(), "bad=A&then=next").await;
    assert_eq!(status, 403, "adjudicator's step form");
    assert!(
        !labels_in_db(&data)
            .await
            .contains_key(&(4, "judge".to_string()))
    );

    // A login link opens no session by itself (a colleague's link cannot switch
    // this browser), and path-parse failures answer in the app's error shape.
    hostile.push("a GET of a login link");
    let r = http
        .get(format!("{base}/login?token={ben}"))
        .header("cookie", &cookie)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    assert!(
        r.headers().get("set-cookie").is_none(),
        "a GET started a session"
    );
    let ana_cookie = session_cookie(&base, &ana).await;
    for (path, json) in [
        ("/steps/9223372036854775808", false),
        ("/steps/abc", false),
        ("/api/steps/9223372036854775808", true),
    ] {
        hostile.push("a path that does not parse");
        let r = http
            .get(format!("{base}{path}"))
            .header("cookie", &ana_cookie)
            .bearer_auth(&ana)
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 400, "{path}");
        let ct = r.headers()["content-type"].to_str().unwrap().to_string();
        let body = r.text().await.unwrap();
        if json {
            assert!(ct.starts_with("application/json"), "{path}: {ct}");
            assert!(serde_json::from_str::<serde_json::Value>(&body).unwrap()["error"].is_string());
        } else {
            assert!(
                ct.starts_with("text/html") && body.contains("<h1>400</h1>"),
                "{path}: {body}"
            );
        }
    }
    server.kill();

    // The labels export quotes the formula, and reads back unchanged.
    let csv = data.root().join("labels.csv");
    ptp_ok(
        data.root(),
        &["labels".as_ref(), "export".as_ref(), csv.as_os_str()],
    );
    let text = std::fs::read_to_string(&csv).unwrap();
    assert!(
        text.lines()
            .skip(1)
            .all(|l| l.starts_with("\"'=HYPERLINK(\"\"http://evil.example\"\")\",")),
        "{text}"
    );
    let out = ptp_ok(
        data.root(),
        &["labels".as_ref(), "import".as_ref(), csv.as_os_str()],
    );
    let said = String::from_utf8_lossy(&out.stderr);
    assert!(
        said.contains("0 new") && said.contains("0 changed"),
        "{said}"
    );
    check_passes(&data);
    let mut kinds: Vec<(&str, usize)> = Vec::new();
    for k in &hostile {
        match kinds.iter_mut().find(|(n, _)| n == k) {
            Some((_, c)) => *c += 1,
            None => kinds.push((k, 1)),
        }
    }
    let kinds: Vec<String> = kinds.iter().map(|(k, n)| format!("{n} × {k}")).collect();
    record(&format!(
        "reliability: abuse suite: {} hostile requests, each refused or rendered inert ({}); labels written as another user = 0, labels by a reviewing account = 0, sessions opened by a GET = 0, formula cells in the labels CSV = 0 (read back unchanged)",
        hostile.len(),
        kinds.join(", ")
    ));
}

/// The loopback TCP socket from port `local` to port `remote` as `/proc/net/tcp` lists it: its
/// state (1 established, 8 close-wait: the peer closed) and receive queue in bytes; `None` once
/// the kernel no longer lists it (closed, or reset by the peer). Linux only.
pub(crate) fn tcp_socket(local: u16, remote: u16) -> Option<(u8, u64)> {
    let port = |field: &str| {
        field
            .rsplit(':')
            .next()
            .and_then(|p| u16::from_str_radix(p, 16).ok())
    };
    let table = std::fs::read_to_string("/proc/net/tcp").expect("/proc/net/tcp (Linux)");
    table.lines().skip(1).find_map(|l| {
        let f: Vec<&str> = l.split_whitespace().collect();
        if f.len() < 5 || port(f[1]) != Some(local) || port(f[2]) != Some(remote) {
            return None;
        }
        let state = u8::from_str_radix(f[3], 16).ok()?;
        let rx = u64::from_str_radix(f[4].split(':').nth(1)?, 16).ok()?;
        Some((state, rx))
    })
}

/// Whether the server side of the loopback connection `client` (this process's socket to the
/// server) has read everything sent on it so far: its receive queue is empty. Bytes the server
/// has read are a request it is serving (hyper parses a head as it reads it), so a test can
/// wait on this state instead of sleeping and hoping.
pub(crate) fn server_read_all(client: &std::net::TcpStream) -> bool {
    let (ours, theirs) = (
        client.local_addr().unwrap().port(),
        client.peer_addr().unwrap().port(),
    );
    tcp_socket(theirs, ours).is_some_and(|(_, rx)| rx == 0)
}

/// A save in flight when SIGTERM arrives is answered and stored, and the server exits 0 with
/// its WAL checkpointed. The signal is sent once the server has read the save's head and half
/// its body (waited for on the socket's state, not a sleep). Mutation checked: hyper's
/// graceful shutdown replaced by dropping every connection at the signal fails it ("the
/// in-flight save was not answered").
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigterm_shuts_down_cleanly() {
    use std::io::{Read, Write};
    let (_dir, data) = synthetic_store(4, 3).await;
    let ana = add_account(data.root(), "ana", "annotator");
    let mut server = Server::start(data.root(), &[]);
    assert_eq!(next_step(&server.base, &ana).await, Some(1));
    let r = client()
        .put(format!("{}/api/steps/1/labels", server.base))
        .bearer_auth(&ana)
        .json(&serde_json::json!({"bad": ["A"], "flag": null}))
        .send()
        .await
        .unwrap();
    assert!(r.status().is_success());
    assert_eq!(next_step(&server.base, &ana).await, Some(2));
    // A second save is in flight when the signal arrives: its headers and half its body are
    // sent, the rest only once the server has stopped accepting connections.
    let addr = server.base.trim_start_matches("http://").to_string();
    let body = br#"{"bad": ["B", "C"], "flag": null}"#;
    let mut sock = std::net::TcpStream::connect(&addr).unwrap();
    sock.set_read_timeout(Some(Duration::from_secs(20)))
        .unwrap();
    write!(
        sock,
        "PUT /api/steps/2/labels HTTP/1.1\r\nHost: {addr}\r\nAuthorization: Bearer {ana}\r\n\
         Content-Type: application/json\r\nContent-Length: {}\r\nConnection: close\r\n\r\n",
        body.len()
    )
    .unwrap();
    sock.write_all(&body[..10]).unwrap();
    sock.flush().unwrap();
    let read = Instant::now() + Duration::from_secs(20);
    while !server_read_all(&sock) {
        assert!(
            Instant::now() < read,
            "the server never read the save's head"
        );
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    let pid = server.child.id().to_string();
    assert!(
        Command::new("kill")
            .args(["-TERM", &pid])
            .status()
            .unwrap()
            .success()
    );
    let refusing = Instant::now() + Duration::from_secs(10);
    while std::net::TcpStream::connect(&addr).is_ok() {
        assert!(
            Instant::now() < refusing,
            "server still accepts connections after SIGTERM"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    assert!(
        server.child.try_wait().unwrap().is_none(),
        "server exited with a request in flight"
    );
    sock.write_all(&body[10..]).unwrap();
    let mut answer = String::new();
    sock.read_to_string(&mut answer).unwrap();
    assert!(
        answer.starts_with("HTTP/1.1 200"),
        "the in-flight save was not answered: {answer:?}"
    );
    let deadline = Instant::now() + Duration::from_secs(20);
    let status = loop {
        if let Some(s) = server.child.try_wait().unwrap() {
            break s;
        }
        assert!(
            Instant::now() < deadline,
            "server did not exit after SIGTERM"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    };
    assert!(status.success(), "exit status after SIGTERM: {status}");
    // The pool closed cleanly: the WAL was checkpointed into the database file.
    let wal = data.root().join("ptp.sqlite-wal");
    assert!(
        !wal.exists() || std::fs::metadata(&wal).unwrap().len() == 0,
        "WAL left behind"
    );
    let labels = labels_in_db(&data).await;
    assert_eq!(
        labels[&(1, "ana".to_string())],
        BTreeSet::from(["A".to_string()])
    );
    assert_eq!(
        labels[&(2, "ana".to_string())],
        BTreeSet::from(["B".to_string(), "C".to_string()]),
        "the save in flight at SIGTERM is stored"
    );
    check_passes(&data);
    record(
        "reliability: SIGTERM: a save in flight when the signal arrived finished (200, stored), \
         exit 0, WAL checkpointed, check ok",
    );
}

// ---------------------------------------------------------------------------------------------
// Hostile runs: each import limit refuses its attack with the file and
// field, and the import process's peak memory stays bounded.

/// Peak resident memory the import may reach on a refused hostile run: each is refused from a
/// file's length or an image's header before anything large is read (about 17–20 MB are the
/// process itself). Mutation checked: `read_bounded` reading a file whole before checking its
/// length (the same refusal, after holding the 200 MB episode.json) fails this bound.
const IMPORT_PEAK_RSS_LIMIT: u64 = 64 << 20;

/// Peak resident memory of the import of 12 large snapshots on 32 threads: their decoding
/// shares the import's 256 MiB memory budget whatever the number of threads. Mutation checked:
/// a budget that lets every decode start at once fails this bound.
const IMPORT_MANY_LARGE_RSS_LIMIT: u64 = 256 << 20;

/// Runs `ptp-calib --data DATA import RUN` to its end: exit code, stderr and the child's peak
/// resident set size in bytes.
///
/// The peak is the `VmHWM` of `/proc/<pid>/status`, read every 2 ms while the child runs: it
/// is the high-water mark of the child's own address space and never decreases, so any read
/// after the peak sees it. (`wait4`'s `ru_maxrss` would not do: Linux folds the address space
/// the child had before `exec` — this test process's — into it.)
fn import_measured(data: &Path, run: &Path, threads: usize) -> (i32, String, u64) {
    use std::io::Read;
    let mut child = Command::new(bin())
        .env("RAYON_NUM_THREADS", threads.to_string())
        .arg("--data")
        .arg(data)
        .arg("import")
        .arg(run)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start import");
    let mut stderr = child.stderr.take().expect("piped");
    let reader = std::thread::spawn(move || {
        let mut s = String::new();
        let _ = stderr.read_to_string(&mut s);
        s
    });
    let status_file = format!("/proc/{}/status", child.id());
    let mut peak_kib = 0u64;
    let status = loop {
        if let Ok(text) = std::fs::read_to_string(&status_file) {
            let hwm = text
                .lines()
                .find_map(|l| l.strip_prefix("VmHWM:"))
                .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<u64>().ok());
            peak_kib = peak_kib.max(hwm.unwrap_or(0));
        }
        if let Some(s) = child.try_wait().expect("wait for import") {
            break s;
        }
        std::thread::sleep(Duration::from_millis(2));
    };
    assert!(peak_kib > 0, "the import's memory was never read");
    (
        status.code().unwrap_or(-1),
        reader.join().unwrap(),
        peak_kib * 1024,
    )
}

fn grey_png(w: u32, h: u32) -> Vec<u8> {
    use image::ImageEncoder;
    let px = vec![127u8; w as usize * h as usize];
    let mut out = Vec::new();
    image::codecs::png::PngEncoder::new_with_quality(
        &mut out,
        image::codecs::png::CompressionType::Default,
        image::codecs::png::FilterType::NoFilter,
    )
    .write_image(&px, w, h, image::ExtendedColorType::L8)
    .unwrap();
    out
}

fn rgb_jpeg(w: u32, h: u32) -> Vec<u8> {
    let img = image::RgbImage::from_fn(w, h, |x, y| image::Rgb([x as u8, y as u8, (x ^ y) as u8]));
    crate::helpers::encoded(&img, image::ImageFormat::Jpeg)
}

/// A run of one episode `ep1` whose one step is `step` (its frontiers' images `a.png` etc. and
/// `maps/0.png` written by the caller, or the small defaults here).
fn hostile_run(root: &Path, step: serde_json::Value) -> std::path::PathBuf {
    let ep = root.join("episodes/ep1");
    std::fs::create_dir_all(ep.join("maps")).unwrap();
    std::fs::write(
        root.join("run.json"),
        r#"{"format": "ptp-run", "version": 1}"#,
    )
    .unwrap();
    std::fs::write(ep.join("a.png"), grey_png(32, 24)).unwrap();
    std::fs::write(ep.join("maps/0.png"), grey_png(8, 8)).unwrap();
    let episode =
        serde_json::json!({"episode_id": "ep1", "question": "Where is the sink?", "steps": [step]});
    std::fs::write(ep.join("episode.json"), episode.to_string()).unwrap();
    root.to_path_buf()
}

#[test]
fn hostile_runs_are_refused_by_the_import_limits_with_bounded_memory() {
    let dir = tempfile::tempdir().unwrap();
    let frontier = |id: &str, image: &str| serde_json::json!({"id": id, "image": image, "logit": 1.0, "cell": [1, 1]});
    let mut figures = Vec::new();
    let mut attack = |name: &str, run: std::path::PathBuf, expected: &[&str]| {
        let data = dir.path().join(format!("data-{}", figures.len()));
        let (code, err, peak) = import_measured(&data, &run, 2);
        assert_ne!(code, 0, "{name}: imported");
        for e in expected {
            assert!(err.contains(e), "{name}: expected {e:?} in {err}");
        }
        assert!(!err.contains("constraint"), "{name}: {err}");
        assert!(
            peak < IMPORT_PEAK_RSS_LIMIT,
            "{name}: peak RSS {} MB",
            peak >> 20
        );
        figures.push(format!("{name} {} MB", peak >> 20));
        // Nothing half-written: the store holds nothing.
        let st = ptp_ok(&data, &["status".as_ref(), "--json".as_ref()]);
        let v: serde_json::Value = serde_json::from_slice(&st.stdout).unwrap();
        assert_eq!(v["episodes"], 0, "{name}");
    };

    // A 5,000-character frontier id (took 10.7 GB and 60 s: the map grew to fit the label).
    let long_id = "W".repeat(5000);
    attack(
        "5,000-character id",
        hostile_run(
            &dir.path().join("long-id"),
            serde_json::json!({"step": 0, "agent": [0, 0],
                "occupancy": {"image": "maps/0.png", "resolution_m": 0.1},
                "frontiers": [frontier(&long_id, "a.png")]}),
        ),
        &[
            "episodes/ep1/episode.json: steps[0].frontiers[0].id: is 5000 characters long; an id has at most 16",
        ],
    );

    // A 200 MB episode.json of valid JSON (took 4.5 GB): trajectories of 100,000 points.
    let big = hostile_run(
        &dir.path().join("big-json"),
        serde_json::json!({"step": 0, "frontiers": [frontier("A", "a.png")]}),
    );
    {
        use std::io::Write;
        let path = big.join("episodes/ep1/episode.json");
        let mut f = std::io::BufWriter::new(std::fs::File::create(&path).unwrap());
        write!(f, r#"{{"episode_id": "ep1", "question": "q", "steps": ["#).unwrap();
        let points = vec!["[1,1]"; 100_000].join(",");
        let mut step = 0;
        while f.get_ref().metadata().unwrap().len() < 200 << 20 {
            if step > 0 {
                write!(f, ",").unwrap();
            }
            write!(
                f,
                r#"{{"step": {step}, "trajectory": [{points}], "frontiers": [{{"id": "A", "image": "a.png", "logit": 1}}]}}"#
            )
            .unwrap();
            f.flush().unwrap();
            step += 1;
        }
        write!(f, "]}}").unwrap();
    }
    attack(
        "200 MB episode.json",
        big,
        &[
            "episodes/ep1/episode.json: is 200.",
            "MiB; an episode.json has at most 64.0 MiB",
        ],
    );

    // A 16,000² PNG (279 KB took 2.8 GB and gave a 16,032² map), as occupancy and as snapshot.
    let huge = hostile_run(
        &dir.path().join("huge-png"),
        serde_json::json!({"step": 0, "agent": [0, 0],
            "occupancy": {"image": "maps/huge.png", "resolution_m": 0.1},
            "frontiers": [frontier("A", "snap.png")]}),
    );
    let png = grey_png(16_000, 16_000);
    std::fs::write(huge.join("episodes/ep1/maps/huge.png"), &png).unwrap();
    std::fs::write(huge.join("episodes/ep1/snap.png"), &png).unwrap();
    drop(png);
    attack(
        "16,000² PNG",
        huge,
        &[
            "episodes/ep1/episode.json: steps[0].occupancy.image: \"maps/huge.png\": is 16000 × 16000 pixels; an occupancy grid has at most 4096 × 4096",
            "episodes/ep1/episode.json: steps[0].frontiers[0].image: \"snap.png\": is 16000 × 16000 pixels; an image has at most 8192 × 8192",
        ],
    );

    // A JPEG cut to 30 % (imported as a valid 640 × 480 image; Pillow refuses it).
    let cut = hostile_run(
        &dir.path().join("cut-jpeg"),
        serde_json::json!({"step": 0, "frontiers": [frontier("A", "cut.jpg")]}),
    );
    let jpg = rgb_jpeg(640, 480);
    std::fs::write(cut.join("episodes/ep1/cut.jpg"), &jpg[..jpg.len() * 3 / 10]).unwrap();
    attack(
        "JPEG cut to 30 %",
        cut,
        &["episodes/ep1/episode.json: steps[0].frontiers[0].image: \"cut.jpg\": is truncated"],
    );

    // Memory does not grow with the number of cores: 12 large snapshots (50 MB decoded each)
    // on 32 worker threads are decoded a few at a time, within the import's budget.
    let many = hostile_run(
        &dir.path().join("many-large"),
        serde_json::json!({"step": 0, "frontiers": (0..12)
            .map(|k| frontier(&format!("F{k}"), &format!("big-{k}.jpg")))
            .collect::<Vec<_>>()}),
    );
    let jpg = rgb_jpeg(4096, 4096);
    for k in 0..12 {
        std::fs::write(many.join(format!("episodes/ep1/big-{k}.jpg")), &jpg).unwrap();
    }
    drop(jpg);
    let data = dir.path().join("data-many");
    let (code, err, peak) = import_measured(&data, &many, 32);
    assert_eq!(code, 0, "{err}");
    assert!(
        peak < IMPORT_MANY_LARGE_RSS_LIMIT,
        "12 × 4096² on 32 threads: peak RSS {} MB",
        peak >> 20
    );
    let many = format!(
        "12 × 4096² snapshots imported on 32 threads {} MB (limit {} MB)",
        peak >> 20,
        IMPORT_MANY_LARGE_RSS_LIMIT >> 20
    );

    record(&format!(
        "reliability: hostile runs refused by the import limits with the file and field, peak RSS of the import (limit {} MB): {}; {many}",
        IMPORT_PEAK_RSS_LIMIT >> 20,
        figures.join(", ")
    ));
}

// ---------------------------------------------------------------------------------------------
// No request can stall the server.

/// A labelled synthetic store in a fresh folder, closed again so a server process can own it.
pub(crate) async fn labelled_store(steps: u32) -> (tempfile::TempDir, DataDir) {
    let t = fresh_data().await;
    let spec = synth::SynthSpec {
        steps,
        frontiers_per_step: 6,
        ..Default::default()
    };
    synth::generate(&t.data, &spec)
        .await
        .expect("synthetic store");
    t.store.close().await;
    (t.dir, t.data)
}

/// The login link's confirm button: `POST /login` with the token, from `origin`.
pub(crate) async fn login_from(base: &str, origin: &str, token: &str) -> reqwest::Response {
    reqwest::Client::builder()
        .redirect(reqwest::redirect::Policy::none())
        .build()
        .unwrap()
        .post(format!("{base}/login"))
        .header("origin", origin)
        .header("content-type", "application/x-www-form-urlencoded")
        .body(format!("token={token}"))
        .send()
        .await
        .unwrap()
}

/// A browser session of the token's account, as its login link's confirm button opens it: the
/// `Cookie` header value.
pub(crate) async fn session_cookie(base: &str, token: &str) -> String {
    let r = login_from(base, base, token).await;
    assert_eq!(r.status(), 303);
    r.headers()["set-cookie"]
        .to_str()
        .unwrap()
        .split(';')
        .next()
        .unwrap()
        .to_string()
}

/// The calibration page's live figures (`GET /calibration/precision?target=…`) once pinned a
/// worker at 100 % CPU for the target 1e-10 (counting towards 2⁶⁴ on an async worker) and
/// stalled everyone. Now every target is parsed strictly and bounded — the worst answered 422
/// naming `target` — and the whole-store work runs off the async workers, one at a time, so
/// annotators' requests are answered while admins keep asking. How fast is measured by
/// `ptp-calib bench precision` (a debug build on a shared machine is no place for latency
/// bounds); this test checks every answer. Mutation checked: the target parsed with `parse()`
/// alone (1e-10 accepted) fails it.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn precision_requests_never_stall_the_server() {
    let (_dir, data) = labelled_store(4000).await;
    let admin = add_account(data.root(), "root", "admin");
    let ana = add_account(data.root(), "ana-web", "annotator");
    let server = Server::start(data.root(), &[]);
    let base = server.base.clone();
    let cookie = session_cookie(&base, &admin).await;
    let http = client();
    let precision = {
        let (http, base, cookie) = (http.clone(), base.clone(), cookie.clone());
        move |target: String| {
            let (http, base, cookie) = (http.clone(), base.clone(), cookie.clone());
            async move {
                let t0 = Instant::now();
                let r = http
                    // Every target here is URL-safe as it is (digits, letters, '.', '-').
                    .get(format!("{base}/calibration/precision?target={target}"))
                    .header("cookie", cookie)
                    .header("accept", "application/json")
                    .send()
                    .await
                    .unwrap();
                let status = r.status().as_u16();
                let v: serde_json::Value = r.json().await.unwrap();
                (status, v, t0.elapsed())
            }
        }
    };
    // One valid request first: the store's figures, and how long a whole-store load takes.
    let (status, v, _) = precision("0.02".into()).await;
    assert_eq!(status, 200, "{v}");
    assert!(v["n"].as_u64().unwrap() > 1000, "{v}");
    let worst = ptp_calib::commands::bench::precision::worst_targets();
    for t in &worst {
        let (status, v, _) = precision(t.clone()).await;
        assert_eq!(status, 422, "{t:.20}: {v}");
        assert_eq!(v["field"], "target", "{v}");
    }

    // Several admins keep asking for the figures (whole-store loads back to back) while an
    // annotator works: the annotator's requests and the worst targets still answer at once.
    let stop = Instant::now() + Duration::from_secs(4);
    let loaders: Vec<_> = (0..4)
        .map(|_| {
            let precision = precision.clone();
            tokio::spawn(async move {
                let mut n = 0u32;
                while Instant::now() < stop {
                    let (status, _, _) = precision("0.01".into()).await;
                    assert_eq!(status, 200);
                    n += 1;
                }
                n
            })
        })
        .collect();
    tokio::time::sleep(Duration::from_millis(300)).await;
    let annotator = {
        let (http, base) = (http.clone(), base.clone());
        tokio::spawn(async move {
            let mut theirs = Vec::new();
            while Instant::now() + Duration::from_millis(300) < stop {
                for path in ["/api/progress", "/login"] {
                    let t0 = Instant::now();
                    let r = http
                        .get(format!("{base}{path}"))
                        .bearer_auth(&ana)
                        .send()
                        .await
                        .unwrap();
                    assert!(r.status().is_success(), "{path}: {}", r.status());
                    let _ = r.bytes().await.unwrap();
                    theirs.push(t0.elapsed());
                }
                tokio::time::sleep(Duration::from_millis(10)).await;
            }
            theirs
        })
    };
    let mut refused_busy = Vec::new();
    let mut k = 0usize;
    while Instant::now() + Duration::from_millis(300) < stop {
        let (status, _, took) = precision(worst[k % worst.len()].clone()).await;
        assert_eq!(status, 422);
        refused_busy.push(took);
        k += 1;
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let theirs = annotator.await.unwrap();
    let mut loads = 0;
    for l in loaders {
        loads += l.await.unwrap();
    }
    server.kill();
    record(&format!(
        "reliability: precision requests: {} worst targets (1e-10 … 1e-300, 0, -1, NaN, inf, a 5,001-digit number) refused (422, naming target) idle and {} times while 4 admins ran {loads} whole-store loads; meanwhile {} annotator requests (/api/progress, /login) all answered (latencies: `ptp-calib bench precision`)",
        worst.len(),
        refused_busy.len(),
        theirs.len()
    ));
    assert!(loads >= 4, "the loads did not run: {loads}");
    assert!(!refused_busy.is_empty() && !theirs.is_empty());
}

/// One HTTP/1.1 response read off a raw socket: status, head and body (by `Content-Length`).
pub(crate) fn read_response(sock: &mut std::net::TcpStream) -> (u16, String, String) {
    use std::io::Read;
    let mut buf = Vec::new();
    let mut byte = [0u8; 1];
    while !buf.ends_with(b"\r\n\r\n") {
        let n = sock.read(&mut byte).expect("read a response head");
        assert!(
            n > 0,
            "closed before a response: {:?}",
            String::from_utf8_lossy(&buf)
        );
        buf.push(byte[0]);
    }
    let head = String::from_utf8(buf).unwrap();
    let status: u16 = head[9..12].parse().unwrap();
    let len: usize = head
        .lines()
        .find_map(|l| {
            let (k, v) = l.split_once(':')?;
            k.eq_ignore_ascii_case("content-length")
                .then(|| v.trim().parse().unwrap())
        })
        .unwrap_or(0);
    let mut body = vec![0u8; len];
    sock.read_exact(&mut body).unwrap();
    (status, head, String::from_utf8_lossy(&body).into_owned())
}

/// Waits until the server closes `sock` (EOF or reset), for at most `limit`: how long it took
/// from `since`, `None` if it stayed open.
pub(crate) fn closed_after(
    sock: &mut std::net::TcpStream,
    since: Instant,
    limit: Duration,
) -> Option<Duration> {
    use std::io::Read;
    sock.set_read_timeout(Some(Duration::from_millis(50)))
        .unwrap();
    let mut buf = [0u8; 4096];
    while since.elapsed() < limit {
        match sock.read(&mut buf) {
            Ok(0) => return Some(since.elapsed()),
            Ok(_) => {}
            Err(e)
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                ) => {}
            Err(_) => return Some(since.elapsed()),
        }
    }
    None
}

pub(crate) fn connect(base: &str) -> std::net::TcpStream {
    std::net::TcpStream::connect(base.trim_start_matches("http://")).unwrap()
}

/// 40 idle, 40 slow-header and 40 slow-body connections once stayed open 105 s
/// (and 300 idle sockets locked real users out). Now a new connection must send its request
/// head within the header timeout (counted from its first byte: trickling does not help), a
/// kept-alive one may idle only the idle timeout, and a request must be done within the
/// request timeout (a slow body gets 408).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn slow_and_idle_connections_are_closed_after_their_timeouts() {
    use std::io::Write;
    let (_dir, data) = synthetic_store(4, 3).await;
    let ana = add_account(data.root(), "ana", "annotator");
    let server = Server::start(
        data.root(),
        &[
            "--header-timeout",
            "1s",
            "--idle-timeout",
            "3s",
            "--request-timeout",
            "2s",
        ],
    );
    let base = server.base.clone();
    let limit = Duration::from_secs(8);
    let mut attacks = Vec::new();
    // 40 silent connections: nothing ever sent.
    for _ in 0..40 {
        let base = base.clone();
        attacks.push(std::thread::spawn(move || {
            let mut s = connect(&base);
            (
                "silent",
                closed_after(&mut s, Instant::now(), limit),
                String::new(),
            )
        }));
    }
    // 40 slow headers: a byte every 200 ms, never the end of the head.
    for _ in 0..40 {
        let base = base.clone();
        attacks.push(std::thread::spawn(move || {
            let mut s = connect(&base);
            let t0 = Instant::now();
            s.write_all(b"GET /login HTTP/1.1\r\nHost: x\r\nX-Slow: ")
                .unwrap();
            let mut w = s.try_clone().unwrap();
            std::thread::spawn(move || {
                while t0.elapsed() < Duration::from_secs(8) && w.write_all(b"a").is_ok() {
                    std::thread::sleep(Duration::from_millis(200));
                }
            });
            (
                "slow header",
                closed_after(&mut s, t0, limit),
                String::new(),
            )
        }));
    }
    // 40 slow bodies: the head at once, then a byte of the body every 300 ms.
    for _ in 0..40 {
        let (base, ana) = (base.clone(), ana.clone());
        attacks.push(std::thread::spawn(move || {
            let mut s = connect(&base);
            let t0 = Instant::now();
            write!(
                s,
                "PUT /api/steps/1/labels HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {ana}\r\n\
                 Content-Type: application/json\r\nContent-Length: 40\r\n\r\n{{\"bad\""
            )
            .unwrap();
            let mut w = s.try_clone().unwrap();
            std::thread::spawn(move || {
                while t0.elapsed() < Duration::from_secs(8) && w.write_all(b" ").is_ok() {
                    std::thread::sleep(Duration::from_millis(300));
                }
            });
            let (status, _, body) = read_response(&mut s);
            let answered = t0.elapsed();
            assert_eq!(status, 408, "{body}");
            let v: serde_json::Value = serde_json::from_str(&body).unwrap();
            assert!(
                v["error"].as_str().unwrap().contains("request timeout"),
                "{v}"
            );
            ("slow body", Some(answered), body)
        }));
    }
    // A kept-alive connection that goes quiet after its answer.
    let idle = {
        let base = base.clone();
        std::thread::spawn(move || {
            let mut s = connect(&base);
            s.write_all(b"GET /login HTTP/1.1\r\nHost: x\r\n\r\n")
                .unwrap();
            let (status, _, _) = read_response(&mut s);
            assert_eq!(status, 200);
            closed_after(&mut s, Instant::now(), limit)
        })
    };
    let mut worst: HashMap<&str, Duration> = HashMap::new();
    let mut best: HashMap<&str, Duration> = HashMap::new();
    for a in attacks {
        let (what, closed, _) = a.join().unwrap();
        let closed = closed.unwrap_or_else(|| panic!("a {what} connection stayed open"));
        let w = worst.entry(what).or_insert(closed);
        *w = (*w).max(closed);
        let b = best.entry(what).or_insert(closed);
        *b = (*b).min(closed);
    }
    let idle = idle
        .join()
        .unwrap()
        .expect("an idle kept-alive connection stayed open");
    // The server still answers real users.
    let r = client()
        .get(format!("{base}/api/progress"))
        .bearer_auth(&ana)
        .send()
        .await
        .unwrap();
    assert!(r.status().is_success());
    server.kill();
    let s = |d: Duration| format!("{:.1} s", d.as_secs_f64());
    record(&format!(
        "reliability: slow and idle connections closed (header timeout 1 s, idle 3 s, request 2 s): 40 silent after {}–{}, 40 trickling a header byte every 200 ms after {}–{}, 40 slow bodies answered 408 after {}–{}, an idle kept-alive connection after {}; a real user still served",
        s(best["silent"]),
        s(worst["silent"]),
        s(best["slow header"]),
        s(worst["slow header"]),
        s(best["slow body"]),
        s(worst["slow body"]),
        s(idle)
    ));
    // Never before the limit; soon after it (a loaded machine's slack).
    for (what, lo, hi) in [
        ("silent", 0.9, 4.0),
        ("slow header", 0.9, 4.0),
        ("slow body", 1.9, 5.0),
    ] {
        assert!(
            best[what].as_secs_f64() >= lo,
            "{what} closed early: {:?}",
            best[what]
        );
        assert!(
            worst[what].as_secs_f64() < hi,
            "{what} closed late: {:?}",
            worst[what]
        );
    }
    assert!(
        idle.as_secs_f64() >= 2.9 && idle.as_secs_f64() < 6.0,
        "the idle connection was closed after {idle:?}, the idle timeout is 3 s"
    );
}

/// Beyond `--max-connections` a connection gets a clear 503 (the app's JSON error
/// body, `Retry-After`) instead of a file descriptor when every connection is signed in; a
/// connection that is not (it sent no valid session or token) gives way to a new one instead;
/// a freed slot serves again.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn connections_beyond_the_cap_get_a_clear_503() {
    use std::io::Write;
    let (_dir, data) = synthetic_store(4, 3).await;
    let ana = add_account(data.root(), "ana", "annotator");
    let server = Server::start(data.root(), &["--max-connections", "4"]);
    let get = b"GET /login HTTP/1.1\r\nHost: x\r\n\r\n";
    let signed_in =
        format!("GET /api/progress HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {ana}\r\n\r\n");
    // Three signed-in connections and one anonymous one fill the cap.
    let mut held: Vec<std::net::TcpStream> = (0..3)
        .map(|_| {
            let mut s = connect(&server.base);
            s.write_all(signed_in.as_bytes()).unwrap();
            assert_eq!(read_response(&mut s).0, 200);
            s
        })
        .collect();
    let mut anonymous = connect(&server.base);
    anonymous.write_all(get).unwrap();
    assert_eq!(read_response(&mut anonymous).0, 200);
    // A new connection: the anonymous one gives way.
    let mut newcomer = connect(&server.base);
    newcomer.write_all(signed_in.as_bytes()).unwrap();
    assert_eq!(read_response(&mut newcomer).0, 200);
    assert!(
        closed_after(&mut anonymous, Instant::now(), Duration::from_secs(5)).is_some(),
        "the anonymous connection was kept at the cap"
    );
    held.push(newcomer);
    // Every slot signed in: the next ones get 503.
    let mut refused = Vec::new();
    for _ in 0..3 {
        let mut s = connect(&server.base);
        s.write_all(get).unwrap();
        let (status, head, body) = read_response(&mut s);
        assert_eq!(status, 503, "{head}{body}");
        assert!(
            head.to_ascii_lowercase().contains("retry-after: 1"),
            "{head}"
        );
        let v: serde_json::Value = serde_json::from_str(&body).unwrap();
        assert!(
            v["error"]
                .as_str()
                .unwrap()
                .contains("limit of 4 connections"),
            "{v}"
        );
        assert!(closed_after(&mut s, Instant::now(), Duration::from_secs(5)).is_some());
        refused.push(v["error"].as_str().unwrap().to_string());
    }
    // The held connections still work, and a freed slot is served again.
    for s in &mut held {
        s.write_all(signed_in.as_bytes()).unwrap();
        assert_eq!(read_response(s).0, 200);
    }
    drop(held.pop());
    let deadline = Instant::now() + Duration::from_secs(5);
    loop {
        let mut s = connect(&server.base);
        s.write_all(get).unwrap();
        let (status, _, _) = read_response(&mut s);
        if status == 200 {
            break;
        }
        assert!(Instant::now() < deadline, "the freed slot was never served");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    server.kill();
    record(&format!(
        "reliability: connection cap 4: an anonymous connection gave way to a new one; with 4 signed-in connections held, 3 more answered 503 {:?} with Retry-After and closed, a freed slot served again",
        refused[0]
    ));
}

/// Three half-sent headers (and a stalled body) once kept the server from ever
/// exiting on SIGTERM. Now it stops accepting at once and drops what is still open after the
/// grace period, exits 0 and leaves the database checkpointed and whole.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigterm_exits_within_the_grace_period_with_stalled_connections_open() {
    use std::io::Write;
    let (_dir, data) = synthetic_store(4, 3).await;
    let ana = add_account(data.root(), "ana", "annotator");
    let mut server = Server::start(
        data.root(),
        &[
            "--header-timeout",
            "60s",
            "--request-timeout",
            "60s",
            "--shutdown-grace",
            "2s",
        ],
    );
    let mut stalled: Vec<std::net::TcpStream> = (0..3)
        .map(|_| {
            let mut s = connect(&server.base);
            s.write_all(b"GET /login HTTP/1.1\r\nHost: x\r\nX-Half: ")
                .unwrap();
            s
        })
        .collect();
    let mut body = connect(&server.base);
    write!(
        body,
        "PUT /api/steps/1/labels HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {ana}\r\n\
         Content-Type: application/json\r\nContent-Length: 40\r\n\r\n{{\"bad\""
    )
    .unwrap();
    stalled.push(body);
    tokio::time::sleep(Duration::from_millis(300)).await;
    let t0 = Instant::now();
    assert!(
        Command::new("kill")
            .args(["-TERM", &server.child.id().to_string()])
            .status()
            .unwrap()
            .success()
    );
    let status = loop {
        if let Some(s) = server.child.try_wait().unwrap() {
            break s;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(10),
            "the server did not exit within the grace period (2 s) with stalled connections open"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    };
    let took = t0.elapsed();
    assert!(status.success(), "exit status after SIGTERM: {status}");
    for s in &mut stalled {
        assert!(closed_after(s, Instant::now(), Duration::from_secs(2)).is_some());
    }
    let wal = data.root().join("ptp.sqlite-wal");
    assert!(
        !wal.exists() || std::fs::metadata(&wal).unwrap().len() == 0,
        "WAL left behind"
    );
    check_passes(&data);
    record(&format!(
        "reliability: SIGTERM with 3 half-sent headers and a stalled body open: exited 0 after {:.1} s (grace period 2 s), WAL checkpointed, check ok",
        took.as_secs_f64()
    ));
    assert!(
        took >= Duration::from_millis(1900),
        "the grace period was not given: {took:?}"
    );
    assert!(took < Duration::from_secs(5), "exit took {took:?}");
}

/// `GET /api/next` as `token`: the step the queue hands out (saves follow the queue).
pub(crate) async fn next_step(base: &str, token: &str) -> Option<i64> {
    let v: serde_json::Value = client()
        .get(format!("{base}/api/next"))
        .bearer_auth(token)
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    v["step_id"].as_i64()
}
