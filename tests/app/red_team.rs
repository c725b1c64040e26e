//! The second red-team pass, black-box against the real binary over loopback: occupancy-grid
//! renders that exhausted memory, connection exhaustion without a login, Host and Origin behind
//! a proxy, refusals made below the app, a second server on one data folder, and export folders
//! left half-written by a killed process.
//!
//! Like the rest of the reliability suite, each test appends its figures to
//! `target/ptp-reliability.txt`.

use crate::reliability::{
    Server, add_account, client, closed_after, connect, labelled_store, login_from, ptp_ok,
    read_response, record, session_cookie, synthetic_store,
};
use std::io::{BufRead, BufReader, Write};
use std::path::Path;
use std::process::{Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::time::{Duration, Instant};

/// A process's resident set size now, in bytes (`VmRSS`).
fn rss_bytes(pid: u32) -> u64 {
    proc_status_kib(pid, "VmRSS:") * 1024
}

fn proc_status_kib(pid: u32, key: &str) -> u64 {
    std::fs::read_to_string(format!("/proc/{pid}/status"))
        .unwrap_or_default()
        .lines()
        .find_map(|l| l.strip_prefix(key))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
        .unwrap_or(0)
}

/// CPU time (user + system) a process has used so far.
fn cpu_time(pid: u32) -> Duration {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap();
    // Fields after the command name (which may hold spaces) in parentheses.
    let rest = &stat[stat.rfind(')').unwrap() + 2..];
    let f: Vec<&str> = rest.split(' ').collect();
    let ticks: u64 = f[11].parse::<u64>().unwrap() + f[12].parse::<u64>().unwrap();
    // SAFETY: sysconf has no preconditions.
    let hz = unsafe { libc::sysconf(libc::_SC_CLK_TCK) }.max(1) as u64;
    Duration::from_millis(ticks * 1000 / hz)
}

/// Samples a process's RSS every few milliseconds until stopped: the largest value seen, and a
/// flag raised as soon as it passes `limit` (so a failing run stops early).
struct RssWatch {
    peak: Arc<AtomicU64>,
    over: Arc<AtomicBool>,
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl RssWatch {
    fn start(pid: u32, limit: u64) -> RssWatch {
        let (peak, over, stop) = (
            Arc::new(AtomicU64::new(0)),
            Arc::new(AtomicBool::new(false)),
            Arc::new(AtomicBool::new(false)),
        );
        let (p, o, s) = (peak.clone(), over.clone(), stop.clone());
        let thread = std::thread::spawn(move || {
            while !s.load(Ordering::Relaxed) {
                let rss = rss_bytes(pid);
                p.fetch_max(rss, Ordering::Relaxed);
                if rss > limit {
                    o.store(true, Ordering::Relaxed);
                }
                std::thread::sleep(Duration::from_millis(5));
            }
        });
        RssWatch {
            peak,
            over,
            stop,
            thread: Some(thread),
        }
    }
    fn over(&self) -> bool {
        self.over.load(Ordering::Relaxed)
    }
    fn finish(mut self) -> u64 {
        self.stop.store(true, Ordering::Relaxed);
        self.thread.take().unwrap().join().unwrap();
        self.peak.load(Ordering::Relaxed)
    }
}

/// The `/grids/{sha}` URL on a step page.
fn grid_url(page: &str) -> String {
    let at = page.find("/grids/").expect("the step page draws its grid");
    page[at..at + "/grids/".len() + 64].to_string()
}

const MIB: u64 = 1 << 20;
/// Resident memory the server may reach while clients hammer the largest grid.
const GRID_RSS_LIMIT: u64 = 300 * MIB;

/// `/grids/{sha}` once decoded and re-encoded the grid on every request, with no cache, no
/// bound on renders at once, and went on after the client left: one 4096² grid (the import
/// limit) cost +175 MB a request, 48 clients 6.3 GB, and 40 requests sent and dropped kept the
/// server rendering for 15 s. Now the grid is coloured once per hash and kept (within a bound on
/// bytes), renders run a few at a time, and one whose clients have all gone stops. Under 48
/// clients on two such grids the server stays under 300 MB and the annotator's saves all
/// succeed (their latency is a bench's: `ptp-calib bench serve --grid-clients 48`).
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn forty_eight_clients_on_the_largest_grid_leave_memory_bounded() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    // Two steps, each with a 4096² grid (the import limit), as the grid-load bench imports them.
    let run = dir.path().join("run");
    ptp_calib::commands::bench::serve::write_grid_run(&run).unwrap();
    ptp_ok(&data, &["import".as_ref(), run.as_os_str()]);
    let ana = add_account(&data, "ana", "annotator");
    let server = Server::start(&data, &[]);
    let pid = server.child.id();
    let base = server.base.clone();
    let cookie = session_cookie(&base, &ana).await;
    let http = client();
    // Each step's grid, from its page (the first step is saved to be handed the second).
    let mut grids = Vec::new();
    let mut steps = Vec::new();
    for _ in 0..2 {
        let step = crate::reliability::next_step(&base, &ana)
            .await
            .expect("a step");
        let page = http
            .get(format!("{base}/steps/{step}"))
            .header("cookie", &cookie)
            .send()
            .await
            .unwrap()
            .text()
            .await
            .unwrap();
        grids.push(grid_url(&page));
        steps.push(step);
        let r = http
            .put(format!("{base}/api/steps/{step}/labels"))
            .bearer_auth(&ana)
            .json(&serde_json::json!({"bad": ["A"]}))
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 200);
    }
    assert_ne!(grids[0], grids[1]);
    let watch = RssWatch::start(pid, GRID_RSS_LIMIT);

    // 40 requests for the second grid, sent and dropped at once: the server must not go on
    // rendering for clients that have gone.
    let mut dropped: Vec<std::net::TcpStream> = (0..40)
        .map(|_| {
            let mut s = connect(&base);
            write!(
                s,
                "GET {} HTTP/1.1\r\nHost: x\r\nCookie: {cookie}\r\n\r\n",
                grids[1]
            )
            .unwrap();
            s
        })
        .collect();
    std::thread::sleep(Duration::from_millis(150));
    dropped.clear();
    tokio::time::sleep(Duration::from_millis(500)).await;
    let cpu_before = cpu_time(pid);
    tokio::time::sleep(Duration::from_secs(3)).await;
    let cpu_after_drop = cpu_time(pid) - cpu_before;

    // 48 clients on both grids for 6 s, while the annotator keeps saving.
    let stop = Instant::now() + Duration::from_secs(6);
    let served = Arc::new(AtomicUsize::new(0));
    let mut tasks = Vec::new();
    for i in 0..48 {
        let (base, ana, url, served) = (
            base.clone(),
            ana.clone(),
            grids[i % 2].clone(),
            served.clone(),
        );
        let over = watch.over.clone();
        tasks.push(tokio::spawn(async move {
            let http = client();
            let mut lens = Vec::new();
            while Instant::now() < stop && !over.load(Ordering::Relaxed) {
                let r = http
                    .get(format!("{base}{url}"))
                    .bearer_auth(&ana)
                    .send()
                    .await
                    .unwrap();
                assert_eq!(r.status(), 200);
                assert_eq!(r.headers()["content-type"], "image/png");
                lens.push(r.bytes().await.unwrap().len());
                served.fetch_add(1, Ordering::Relaxed);
            }
            lens
        }));
    }
    let mut saves = Vec::new();
    while Instant::now() < stop && !watch.over() {
        let t = Instant::now();
        let r = http
            .put(format!(
                "{base}/api/steps/{}/labels",
                steps[saves.len() % 2]
            ))
            .bearer_auth(&ana)
            .json(&serde_json::json!({"bad": if saves.len() % 4 < 2 { vec!["B"] } else { vec![] }}))
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 200, "{}", r.text().await.unwrap());
        saves.push(t.elapsed());
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let mut sizes = std::collections::BTreeSet::new();
    for t in tasks {
        sizes.extend(t.await.unwrap());
    }
    let peak = watch.finish();
    let hwm = proc_status_kib(pid, "VmHWM:") * 1024;
    server.kill();
    saves.sort();
    let p99 = saves
        .get(saves.len() * 99 / 100)
        .map_or(f64::NAN, |d| d.as_secs_f64() * 1000.0);
    record(&format!(
        "reliability: 40 requests for an uncached 4096² grid sent and dropped: {:.2} s of server CPU in the 3 s after; 48 clients on two 4096² grids for 6 s: {} grids served ({} distinct sizes), {} saves all 200 (p99 {p99:.1} ms, a debug build: latency is the bench's), server RSS peak {} MiB (high-water mark {} MiB, limit {} MiB)",
        cpu_after_drop.as_secs_f64(),
        served.load(Ordering::Relaxed),
        sizes.len(),
        saves.len(),
        peak / MIB,
        hwm / MIB,
        GRID_RSS_LIMIT / MIB
    ));
    assert!(
        peak < GRID_RSS_LIMIT && hwm < GRID_RSS_LIMIT,
        "server RSS reached {} MiB (high-water mark {} MiB)",
        peak / MIB,
        hwm / MIB
    );
    assert_eq!(sizes.len(), 2, "each grid is always the same bytes");
    assert!(
        served.load(Ordering::Relaxed) >= 48,
        "the grids were served"
    );
    assert!(saves.len() >= 5, "only {} saves in 6 s", saves.len());
    assert!(
        cpu_after_drop < Duration::from_millis(600),
        "the server went on working {:?} for 40 clients that had gone",
        cpu_after_drop
    );
}

/// 300 idle TCP connections that reconnect as soon as they are closed once held every slot of
/// the connection cap: 89 % of annotators' saves were answered 503. Now a connection that has
/// not yet sent a valid session or token gives way (the oldest silent one first) when the cap is
/// reached, a new connection must send its first byte quickly, and those that signed in keep
/// their room: every save of a signed-in annotator succeeds, on a kept-alive connection and on
/// a new connection per request alike. (Nothing limits connections per address: the load bench
/// and this suite run 64 signed-in clients from 127.0.0.1.)
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn idle_reconnecting_connections_do_not_lock_out_signed_in_annotators() {
    let (_dir, data) = synthetic_store(2000, 3).await;
    let ana = add_account(data.root(), "ana", "annotator");
    let ben = add_account(data.root(), "ben", "annotator");
    let server = Server::start(data.root(), &[]);
    let base = server.base.clone();
    let addr = base.trim_start_matches("http://").to_string();
    let stop = Arc::new(AtomicBool::new(false));
    let reconnects = Arc::new(AtomicUsize::new(0));
    let mut attackers = Vec::new();
    for _ in 0..300 {
        let (addr, stop, reconnects) = (addr.clone(), stop.clone(), reconnects.clone());
        attackers.push(tokio::spawn(async move {
            use tokio::io::AsyncReadExt;
            while !stop.load(Ordering::Relaxed) {
                let Ok(mut s) = tokio::net::TcpStream::connect(&addr).await else {
                    tokio::time::sleep(Duration::from_millis(5)).await;
                    continue;
                };
                reconnects.fetch_add(1, Ordering::Relaxed);
                let mut buf = [0u8; 512];
                // Idle until the server closes it (or answers it), then at once again.
                loop {
                    tokio::select! {
                        r = s.read(&mut buf) => match r {
                            Ok(0) | Err(_) => break,
                            Ok(_) => {}
                        },
                        () = tokio::time::sleep(Duration::from_millis(200)) => {
                            if stop.load(Ordering::Relaxed) { return; }
                        }
                    }
                }
            }
        }));
    }
    // Let the attack fill the server's slots.
    tokio::time::sleep(Duration::from_millis(1500)).await;
    let attack_started = reconnects.load(Ordering::Relaxed);
    let until = Instant::now() + Duration::from_secs(8);
    let annotator = |token: String, fresh_connections: bool| {
        let base = base.clone();
        tokio::spawn(async move {
            let mut b = reqwest::Client::builder().timeout(Duration::from_secs(20));
            if fresh_connections {
                b = b.pool_max_idle_per_host(0);
            }
            let http = b.build().unwrap();
            let (mut saves, mut failures) = (0usize, Vec::new());
            while Instant::now() < until {
                let next = http
                    .get(format!("{base}/api/next"))
                    .bearer_auth(&token)
                    .send()
                    .await;
                let step = match next {
                    Ok(r) if r.status() == 200 => {
                        r.json::<serde_json::Value>().await.unwrap()["step_id"]
                            .as_i64()
                            .unwrap()
                    }
                    Ok(r) => {
                        failures.push(format!("next: {}", r.status()));
                        continue;
                    }
                    Err(e) => {
                        failures.push(format!("next: {e}"));
                        continue;
                    }
                };
                match http
                    .put(format!("{base}/api/steps/{step}/labels"))
                    .bearer_auth(&token)
                    .json(&serde_json::json!({"bad": ["A"]}))
                    .send()
                    .await
                {
                    Ok(r) if r.status() == 200 => saves += 1,
                    Ok(r) => failures.push(format!("put: {}", r.status())),
                    Err(e) => failures.push(format!("put: {e}")),
                }
            }
            (saves, failures)
        })
    };
    let kept = annotator(ana, false);
    let fresh = annotator(ben, true);
    let (kept_saves, kept_failures) = kept.await.unwrap();
    let (fresh_saves, fresh_failures) = fresh.await.unwrap();
    let attack = reconnects.load(Ordering::Relaxed);
    stop.store(true, Ordering::Relaxed);
    for a in attackers {
        let _ = a.await;
    }
    server.kill();
    record(&format!(
        "reliability: 300 idle reconnecting connections (default cap 256; {} connections in 1.5 s before the annotators started, {} in all): a signed-in annotator on a kept-alive connection saved {kept_saves} times, one on a new connection per request {fresh_saves} times in 8 s; {} failures",
        attack_started,
        attack,
        kept_failures.len() + fresh_failures.len()
    ));
    assert!(
        kept_failures.is_empty() && fresh_failures.is_empty(),
        "signed-in annotators were refused: kept-alive {:?}, fresh connections {:?}",
        &kept_failures[..kept_failures.len().min(5)],
        &fresh_failures[..fresh_failures.len().min(5)]
    );
    assert!(
        kept_saves >= 10 && fresh_saves >= 10,
        "{kept_saves} / {fresh_saves}"
    );
    assert!(attack >= 300, "the attack ran: {attack} connections");
}

/// `--base-url https://…` behind a proxy that rewrites Host: the cross-origin check once
/// compared Origin with Host, so every login and save through the proxy was refused. Now it
/// compares with `--base-url`'s origin (and only that one, when given); Host is validated (an
/// HTTP/1.1 request without one, with two, or with one that is no host name gets 400 in the
/// app's error shape).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn origin_is_checked_against_the_base_url_and_host_is_validated() {
    let (_dir, data) = synthetic_store(4, 3).await;
    let ana = add_account(data.root(), "ana", "annotator");
    let server = Server::start(data.root(), &["--base-url", "https://calib.example.org/"]);
    let base = server.base.clone();
    let login = |origin: &'static str| login_from(&base, origin, &ana);
    // Through the proxy: Host is the server's own address, Origin the public one.
    let r = login("https://calib.example.org").await;
    assert_eq!(r.status(), 303, "{:?}", r.text().await);
    let cookie = r.headers()["set-cookie"].to_str().unwrap().to_string();
    assert!(cookie.contains("; Secure"), "{cookie}");
    // The public origin's default port spelled out is the same origin.
    assert_eq!(login("https://calib.example.org:443").await.status(), 303);
    // Any other origin is refused, the Host's own included (it is not the public one).
    for other in [
        "http://calib.example.org",
        "https://calib.example.org.evil.example",
        "https://evil.example",
        "null",
    ] {
        let r = login(other).await;
        assert_eq!(r.status(), 403, "{other}");
    }
    assert_eq!(login_from(&base, &base, &ana).await.status(), 403);

    // Host: required on HTTP/1.1, once, and a host name.
    let raw = |request: String| {
        let mut s = connect(&base);
        s.write_all(request.as_bytes()).unwrap();
        read_response(&mut s)
    };
    let mut refused = Vec::new();
    for (what, request) in [
        ("no Host", "GET /api/next HTTP/1.1\r\n\r\n".to_string()),
        (
            "two Hosts",
            "GET /api/next HTTP/1.1\r\nHost: a\r\nHost: b\r\n\r\n".to_string(),
        ),
        (
            "not a host name",
            "GET /api/next HTTP/1.1\r\nHost: a b/c\r\n\r\n".to_string(),
        ),
        (
            "a bad port",
            "GET /api/next HTTP/1.1\r\nHost: a:99999\r\n\r\n".to_string(),
        ),
    ] {
        let (status, head, body) = raw(request);
        assert_eq!(status, 400, "{what}: {head}{body}");
        let v: serde_json::Value = serde_json::from_str(&body)
            .unwrap_or_else(|_| panic!("{what}: not the error shape: {body:?}"));
        assert!(v["error"].as_str().unwrap().contains("Host"), "{what}: {v}");
        refused.push(v["error"].as_str().unwrap().to_string());
    }
    // The page routes answer it as the error page.
    let (status, head, body) = raw("GET /login HTTP/1.1\r\n\r\n".to_string());
    assert_eq!(status, 400);
    assert!(
        head.to_ascii_lowercase()
            .contains("content-type: text/html"),
        "{head}"
    );
    assert!(body.contains("Host"), "{body}");
    // HTTP/1.0 has no Host requirement; IPv6 and ports are host names.
    for request in [
        "GET /login HTTP/1.0\r\n\r\n",
        "GET /login HTTP/1.1\r\nHost: [::1]:8080\r\n\r\n",
        "GET /login HTTP/1.1\r\nHost: Calib.Example.org\r\n\r\n",
    ] {
        let (status, head, _) = raw(request.to_string());
        assert_eq!(status, 200, "{request:?}: {head}");
    }
    server.kill();
    record(&format!(
        "reliability: behind a proxy rewriting Host (--base-url https://calib.example.org): login with the public Origin 303 (cookie Secure), 5 other origins 403; Host missing, twice, malformed, bad port: 400 {:?}",
        refused[0]
    ));
}

/// hyper's own refusals (a head too large, a URI too long, a malformed request) once went out
/// with empty bodies: now they carry the app's error shape, JSON for the API and the error page
/// for the rest, like every other refusal.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn refusals_below_the_app_carry_the_error_shape() {
    let (_dir, data) = synthetic_store(4, 3).await;
    let server = Server::start(data.root(), &[]);
    let raw = |request: Vec<u8>| {
        let mut s = connect(&server.base);
        // The server may answer before it has read everything we send.
        let _ = s.write_all(&request);
        let r = read_response(&mut s);
        assert!(closed_after(&mut s, Instant::now(), Duration::from_secs(5)).is_some());
        r
    };
    let many_headers = {
        let mut r = b"GET /api/next HTTP/1.1\r\nHost: x\r\n".to_vec();
        for i in 0..150 {
            r.extend_from_slice(format!("X-Filler-{i}: 1\r\n").as_bytes());
        }
        r.extend_from_slice(b"\r\n");
        r
    };
    let long_uri = format!(
        "GET /steps/{} HTTP/1.1\r\nHost: x\r\n\r\n",
        "9".repeat(70_000)
    );
    let mut seen = Vec::new();
    for (what, request, status, json) in [
        ("too many headers", many_headers, 431, true),
        ("a URI too long", long_uri.into_bytes(), 414, false),
        (
            "a malformed header",
            b"GET /api/progress HTTP/1.1\r\nHost: x\r\nno colon here\r\n\r\n".to_vec(),
            400,
            true,
        ),
        (
            "a malformed header on a page",
            b"GET /login HTTP/1.1\r\nHost: x\r\nno colon here\r\n\r\n".to_vec(),
            400,
            false,
        ),
    ] {
        let (got, head, body) = raw(request);
        assert_eq!(got, status, "{what}: {head}");
        let lower = head.to_ascii_lowercase();
        assert!(
            lower.contains("x-content-type-options: nosniff"),
            "{what}: {head}"
        );
        if json {
            assert!(
                lower.contains("content-type: application/json"),
                "{what}: {head}"
            );
            let v: serde_json::Value = serde_json::from_str(&body)
                .unwrap_or_else(|_| panic!("{what}: not the error shape: {body:?}"));
            let e = v["error"].as_str().unwrap();
            assert!(!e.is_empty(), "{what}: {v}");
            seen.push(format!("{status} {e:?}"));
        } else {
            assert!(lower.contains("content-type: text/html"), "{what}: {head}");
            assert!(
                body.contains(&format!("<h1>{status}</h1>")),
                "{what}: {body}"
            );
            seen.push(format!("{status} page"));
        }
    }
    server.kill();
    record(&format!(
        "reliability: refusals made below the app in the app's shape: {}",
        seen.join(", ")
    ));
}

/// Starts `serve --demo` and reads its output up to the address line: the server and the demo
/// login tokens it printed, by account name.
fn start_demo(data: &Path) -> (std::process::Child, String, Vec<(String, String)>) {
    let mut child = Command::new(crate::helpers::bin())
        .arg("--data")
        .arg(data)
        .args(["serve", "--addr", "127.0.0.1:0", "--demo"])
        .env("PTP_LOG", "warn")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut out = BufReader::new(child.stdout.take().unwrap());
    let mut tokens = Vec::new();
    let mut line = String::new();
    let base = loop {
        line.clear();
        if out.read_line(&mut line).unwrap() == 0 {
            let mut err = String::new();
            let _ = std::io::Read::read_to_string(child.stderr.as_mut().unwrap(), &mut err);
            panic!("server exited before announcing its address: {err}");
        }
        if let Some(i) = line.find("login?token=") {
            let name = line.split_whitespace().next().unwrap().to_string();
            tokens.push((name, line[i + "login?token=".len()..].trim().to_string()));
        }
        if let Some(i) = line.find("listening on http://") {
            break line[i + "listening on ".len()..].trim().to_string();
        }
    };
    std::thread::spawn(move || {
        let mut sink = String::new();
        while out.read_line(&mut sink).map(|n| n > 0).unwrap_or(false) {
            sink.clear();
        }
    });
    (child, base, tokens)
}

/// A second `serve --demo` on the same data folder once started silently and minted fresh demo
/// tokens, ending the first server's sessions. Now it is refused at once with a message naming
/// the lock, and the first server's links keep working.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_second_server_on_one_data_folder_is_refused() {
    let (_dir, data) = synthetic_store(4, 3).await;
    let (mut first, base, tokens) = start_demo(data.root());
    let ana = tokens
        .iter()
        .find(|(n, _)| n == "ana")
        .map(|(_, t)| t.clone())
        .expect("the demo prints ana's link");
    let progress = |token: String| {
        let base = base.clone();
        async move {
            client()
                .get(format!("{base}/api/progress"))
                .bearer_auth(token)
                .send()
                .await
                .unwrap()
                .status()
        }
    };
    assert_eq!(progress(ana.clone()).await, 200);
    let t0 = Instant::now();
    let mut second = Command::new(crate::helpers::bin())
        .arg("--data")
        .arg(data.root())
        .args(["serve", "--addr", "127.0.0.1:0", "--demo"])
        .env("PTP_LOG", "warn")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let exited = loop {
        if let Some(s) = second.try_wait().unwrap() {
            break Some(s);
        }
        if t0.elapsed() > Duration::from_secs(20) {
            break None;
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    let Some(status) = exited else {
        let _ = second.kill();
        let _ = second.wait();
        let _ = first.kill();
        panic!("a second server on the same data folder kept running");
    };
    let mut err = String::new();
    std::io::Read::read_to_string(second.stderr.as_mut().unwrap(), &mut err).unwrap();
    let mut out = String::new();
    std::io::Read::read_to_string(second.stdout.as_mut().unwrap(), &mut out).unwrap();
    assert!(!status.success());
    assert!(
        err.contains("another `ptp-calib serve` is running") && err.contains("serve.lock"),
        "{err}"
    );
    assert!(
        !out.contains("login?token="),
        "the second server printed links: {out}"
    );
    // The first server's demo link still works.
    assert_eq!(progress(ana).await, 200);
    let _ = first.kill();
    let _ = first.wait();
    // Once the first server is gone, the folder can be served again.
    let (mut again, _, tokens) = start_demo(data.root());
    assert!(!tokens.is_empty());
    let _ = again.kill();
    let _ = again.wait();
    record(&format!(
        "reliability: a second serve --demo on one data folder refused in {:.1} s ({}); the first server's demo link still signed in",
        t0.elapsed().as_secs_f64(),
        err.lines().last().unwrap_or("").trim()
    ));
}

/// A PID no process can have (above Linux's largest `pid_max`, 2²²).
const DEAD_PID: u32 = 4_194_305;

/// A SIGKILL during an export once left `.NAME.partial-PID` folders in the exports folder for
/// ever. Now stale ones (their process gone, or started after the folder was made, i.e. the PID
/// was reused) are removed when the server starts and before every export; one of a live
/// export in another process is left alone.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn stale_partial_export_folders_are_cleaned_and_live_ones_kept() {
    let (dir, data) = labelled_store(40).await;
    let exports = dir.path().join("exports");
    std::fs::create_dir_all(&exports).unwrap();
    let stale = |name: &str| {
        let p = exports.join(format!(".{name}.partial-{DEAD_PID}"));
        std::fs::create_dir_all(&p).unwrap();
        std::fs::write(p.join("pool.csv"), "half").unwrap();
        p
    };
    // A live export elsewhere: its process started before its folder was made.
    let mut live_proc = Command::new("sleep").arg("60").spawn().unwrap();
    std::thread::sleep(Duration::from_millis(50));
    let live = exports.join(format!(".running.partial-{}", live_proc.id()));
    std::fs::create_dir_all(&live).unwrap();
    let old = stale("killed");
    let export_to = |out: &Path| {
        let args = ["export", "--policy", "either", "--out"].map(std::ffi::OsStr::new);
        let mut args = args.to_vec();
        args.push(out.as_os_str());
        ptp_ok(data.root(), &args);
    };
    let out = exports.join("first");
    export_to(&out);
    assert!(out.join("ecdf.json").exists());
    assert!(!old.exists(), "a dead process's partial folder was left");
    assert!(live.exists(), "a live export's partial folder was removed");
    // The server cleans its exports folder when it starts.
    let old = stale("at-start");
    let server = Server::start(data.root(), &["--exports", exports.to_str().unwrap()]);
    let deadline = Instant::now() + Duration::from_secs(10);
    while old.exists() && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(20));
    }
    assert!(
        !old.exists(),
        "the server left a stale partial folder at start"
    );
    assert!(live.exists());
    // A folder whose PID is alive but belongs to a process started after the folder was last
    // written (the PID was reused): stale too.
    let mut late = Command::new("sleep").arg("60").spawn().unwrap();
    let reused = exports.join(format!(".reused.partial-{}", late.id()));
    std::fs::create_dir_all(&reused).unwrap();
    let file = std::fs::File::open(&reused).unwrap();
    file.set_modified(std::time::SystemTime::now() - Duration::from_secs(3600))
        .unwrap();
    drop(file);
    export_to(&exports.join("second"));
    assert!(
        !reused.exists(),
        "a folder older than its PID's process was left"
    );
    assert!(live.exists());
    server.kill();
    let _ = live_proc.kill();
    let _ = live_proc.wait();
    let _ = late.kill();
    let _ = late.wait();
    let left: Vec<String> = std::fs::read_dir(&exports)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    record(&format!(
        "reliability: stale export folders: one of a dead PID removed by an export and one at server start, one of a reused PID removed, a live export's kept; left {left:?}"
    ));
}
