//! The documented behaviours that had no test of their own: the server's defaults and duration
//! bounds, sessions of 30 days pruned at start, the connection cap's waiting room, a client that
//! does not read, `backup` while clients write, whole-store computations one at a time, and the
//! calibration target's bounds. Each test names the mutation it was checked against.

use crate::helpers::{fresh_data, signed_in};
use crate::reliability::{
    Server, add_account, check_passes, client, connect, labels_in_db, ptp_ok, read_response,
    synthetic_store, tcp_socket,
};
use axum::body::Body;
use axum::http::{Request, StatusCode, header};
use clap::Parser;
use ptp_calib::commands::{Cli, Command};
use ptp_calib::store::synth::{SynthSpec, generate};
use ptp_calib::store::{DataDir, Role, Store};
use ptp_calib::web::{self, AppState, WebConfig};
use std::collections::BTreeSet;
use std::io::{Read, Write};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::time::{Duration, Instant};
use tower::ServiceExt;

fn serve_args(flags: &[&str]) -> Result<ptp_calib::commands::serve::ServeArgs, clap::Error> {
    let argv = ["ptp-calib", "serve"].iter().chain(flags).copied();
    match Cli::try_parse_from(argv)?.command {
        Command::Serve(args) => Ok(args),
        other => panic!("parsed as another command: {other:?}"),
    }
}

/// `serve` with no flags: header timeout 10 s, idle 60 s, request 30 s, 256 connections,
/// shutdown grace 10 s — in the flags and in the connection limits `serve` builds from them.
/// Mutation checked: any one default changed (e.g. `--idle-timeout` to `30s`) fails it.
#[test]
fn serve_without_flags_has_the_documented_limits() {
    let args = serve_args(&[]).unwrap();
    let s = Duration::from_secs;
    assert_eq!(args.header_timeout, s(10));
    assert_eq!(args.idle_timeout, s(60));
    assert_eq!(args.request_timeout, s(30));
    assert_eq!(args.max_connections, 256);
    assert_eq!(args.shutdown_grace, s(10));
    let limits = args.limits();
    assert_eq!(limits.header_timeout, s(10));
    assert_eq!(limits.idle_timeout, s(60));
    assert_eq!(limits.shutdown_grace, s(10));
    // 256, unless `ulimit -n` leaves fewer (the cap is then lowered, with a warning).
    let fitted = ptp_calib::web::server::fit_to_file_limit(256).0;
    assert_eq!(limits.max_connections, fitted);
    assert_eq!(args.addr.to_string(), "127.0.0.1:8080");
    assert_eq!(args.per_step, 2);
}

/// Every server duration takes 100 ms to 1 h, in humantime's forms (`10s`, `500ms`, `2m`);
/// outside that the command line is refused with the bounds named. Mutation checked: the lower
/// bound at 10 ms, or the upper one removed, fails it.
#[test]
fn server_durations_are_bounded_from_100ms_to_an_hour() {
    for flag in [
        "--header-timeout",
        "--idle-timeout",
        "--request-timeout",
        "--shutdown-grace",
    ] {
        for ok in ["100ms", "500ms", "10s", "2m", "1h", "3600s"] {
            let args =
                serve_args(&[flag, ok]).unwrap_or_else(|e| panic!("{flag} {ok} refused: {e}"));
            let got = match flag {
                "--header-timeout" => args.header_timeout,
                "--idle-timeout" => args.idle_timeout,
                "--request-timeout" => args.request_timeout,
                _ => args.shutdown_grace,
            };
            assert_eq!(got, humantime::parse_duration(ok).unwrap(), "{flag} {ok}");
        }
        for bad in ["99ms", "0s", "3601s", "2h", "10", "soon"] {
            let e = serve_args(&[flag, bad])
                .map(|_| ())
                .expect_err(&format!("{flag} {bad} accepted"))
                .to_string();
            assert!(e.contains(flag), "{flag} {bad}: {e}");
            if humantime::parse_duration(bad).is_ok() {
                assert!(e.contains("must be from 100ms to 1h"), "{flag} {bad}: {e}");
            }
        }
    }
}

/// A login opens a session of 30 days (the cookie's `Max-Age` and the stored expiry), and the
/// server deletes expired sessions when it starts — through `serve` itself, not a call of the
/// store. Mutation checked: the pruning call removed from `serve`'s start fails it; so does a
/// session length other than 30 days.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sessions_last_30_days_and_expired_ones_are_deleted_at_server_start() {
    const DAYS_30_MS: i64 = 30 * 24 * 3600 * 1000;
    let (_dir, data) = synthetic_store(2, 3).await;
    let ana = add_account(data.root(), "ana", "annotator");
    let server = Server::start(data.root(), &[]);
    let r = reqwest::Client::builder()
        .redirect(reqwest::redirect::Policy::none())
        .build()
        .unwrap()
        .post(format!("{}/login", server.base))
        .header("origin", &server.base)
        .header("content-type", "application/x-www-form-urlencoded")
        .body(format!("token={ana}"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 303);
    let cookie = r.headers()["set-cookie"].to_str().unwrap().to_string();
    assert!(
        cookie.contains(&format!("Max-Age={}", DAYS_30_MS / 1000)),
        "{cookie}"
    );
    server.kill();
    let store = Store::open(&data).await.unwrap();
    let (created, expires): (i64, i64) = store
        .raw_rows("SELECT created_at_ms, expires_at_ms FROM sessions", ())
        .await
        .unwrap()
        .pop()
        .expect("the login's session");
    assert_eq!(expires - created, DAYS_30_MS);
    // One session expired a millisecond ago, one to expire in a minute, beside the login's.
    let now = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_millis() as i64;
    for (id, expires) in [("expired", now - 1), ("live", now + 60_000)] {
        store
            .raw_execute(
                "INSERT INTO sessions (id_sha256, annotator_id, created_at_ms, expires_at_ms) \
                 SELECT ?, id, ?, ? FROM annotators WHERE name = 'ana'",
                (id, expires - DAYS_30_MS, expires),
            )
            .await
            .unwrap();
    }
    store.close().await;
    // The server's start deletes the expired one (before it announces its address).
    let server = Server::start(data.root(), &[]);
    server.kill();
    let store = Store::open(&data).await.unwrap();
    let left: Vec<(String,)> = store
        .raw_rows(
            "SELECT id_sha256 FROM sessions WHERE id_sha256 IN ('expired', 'live')",
            (),
        )
        .await
        .unwrap();
    let total: i64 = store
        .raw_scalar("SELECT COUNT(*) FROM sessions", ())
        .await
        .unwrap();
    store.close().await;
    assert_eq!(left, vec![("live".to_string(),)]);
    assert_eq!(total, 2, "the login's session and the live one are kept");
}

/// Past the connection cap a connection waits for its 503; past the cap plus as many waiting,
/// the newest is closed without an answer (no descriptor, no task is kept for it). Mutation
/// checked: an unbounded waiting room (every refused connection waits for its 503) fails it.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn past_the_cap_and_as_many_waiting_the_newest_are_closed_unanswered() {
    let (_dir, data) = synthetic_store(2, 3).await;
    let ana = add_account(data.root(), "ana", "annotator");
    let server = Server::start(data.root(), &["--max-connections", "2"]);
    let signed_in =
        format!("GET /api/progress HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {ana}\r\n\r\n");
    // The cap: two signed-in connections, kept alive.
    let _held: Vec<std::net::TcpStream> = (0..2)
        .map(|_| {
            let mut s = connect(&server.base);
            s.write_all(signed_in.as_bytes()).unwrap();
            assert_eq!(read_response(&mut s).0, 200);
            s
        })
        .collect();
    // As many again wait for their answer (they have not sent their request yet).
    let mut waiting: Vec<std::net::TcpStream> = (0..2).map(|_| connect(&server.base)).collect();
    // The newest: closed at once, unanswered, though it sends a whole request.
    let mut newest = connect(&server.base);
    newest.write_all(signed_in.as_bytes()).unwrap();
    newest
        .set_read_timeout(Some(Duration::from_secs(10)))
        .unwrap();
    let mut buf = [0u8; 64];
    match newest.read(&mut buf) {
        Ok(0) => {}
        Err(e) if e.kind() == std::io::ErrorKind::ConnectionReset => {}
        Ok(n) => panic!(
            "the newest connection was answered: {:?}",
            String::from_utf8_lossy(&buf[..n])
        ),
        Err(e) => panic!("the newest connection was kept open: {e}"),
    }
    // The waiting ones get their 503 once they ask.
    for s in &mut waiting {
        s.write_all(signed_in.as_bytes()).unwrap();
        let (status, head, body) = read_response(s);
        assert_eq!(status, 503, "{head}{body}");
        assert!(body.contains("limit of 2 connections"), "{body}");
    }
}

/// A client that sends requests and never reads the answers is closed after the idle timeout
/// (the server's writes stall; it does not wait for ever). Mutation checked: the idle deadline
/// applied to reads only fails it (the connection stays open).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_client_that_does_not_read_its_answers_is_closed() {
    let (_dir, data) = synthetic_store(2, 3).await;
    let server = Server::start(data.root(), &["--idle-timeout", "1s"]);
    let mut sock = connect(&server.base);
    let (ours, theirs) = (
        sock.local_addr().unwrap().port(),
        sock.peer_addr().unwrap().port(),
    );
    // 1,500 pipelined requests for the page script (about 19 KB each): far more answer than
    // the socket buffers hold while nothing is read, so the server's writes stall.
    let one = "GET /static/app.js HTTP/1.1\r\nHost: x\r\n\r\n";
    let sent = Instant::now();
    sock.write_all(one.repeat(1500).as_bytes()).unwrap();
    let deadline = sent + Duration::from_secs(30);
    let mut most_queued = 0;
    let closed = loop {
        match tcp_socket(ours, theirs) {
            Some((1, rx)) => most_queued = most_queued.max(rx),
            _ => break sent.elapsed(),
        }
        assert!(
            Instant::now() < deadline,
            "a connection not reading its answers was kept open 30 s (idle timeout 1 s)"
        );
        std::thread::sleep(Duration::from_millis(20));
    };
    // The answers piled up unread (our receive window, about 128 KiB, filled).
    assert!(
        most_queued > 64 << 10,
        "the answers never filled the buffers ({most_queued} bytes queued)"
    );
    assert!(
        closed >= Duration::from_millis(900),
        "closed after {closed:?}, before the idle timeout"
    );
    // Reading now gets what was buffered and then the end: never all 1,500 answers.
    sock.set_read_timeout(Some(Duration::from_secs(10)))
        .unwrap();
    let mut got = Vec::new();
    let _ = sock.read_to_end(&mut got);
    let answers = got
        .windows(b"HTTP/1.1 200".len())
        .filter(|w| *w == b"HTTP/1.1 200")
        .count();
    assert!(answers < 1500, "all {answers} answers were delivered");
}

/// One annotator writing through the API: every save the server acknowledged, with when.
async fn writer(
    base: String,
    token: String,
    name: String,
    stop: Arc<AtomicBool>,
    acked_total: Arc<AtomicUsize>,
) -> Vec<(i64, String, BTreeSet<String>, Instant)> {
    let http = client();
    let mut acked = Vec::new();
    while !stop.load(Ordering::Relaxed) {
        let Ok(r) = http
            .get(format!("{base}/api/next"))
            .bearer_auth(&token)
            .send()
            .await
        else {
            break;
        };
        let v: serde_json::Value = r.json().await.unwrap_or_default();
        let Some(step) = v["step_id"].as_i64() else {
            break;
        };
        let bad: BTreeSet<String> = match step % 3 {
            0 => ["A"].as_slice(),
            1 => ["B", "C"].as_slice(),
            _ => [].as_slice(),
        }
        .iter()
        .map(|s| s.to_string())
        .collect();
        let r = http
            .put(format!("{base}/api/steps/{step}/labels"))
            .bearer_auth(&token)
            .json(&serde_json::json!({"bad": bad, "flag": null}))
            .send()
            .await;
        if r.is_ok_and(|r| r.status().is_success()) {
            acked.push((step, name.clone(), bad, Instant::now()));
            acked_total.fetch_add(1, Ordering::Relaxed);
        }
    }
    acked
}

/// `backup` is safe while the server writes: it runs while 8 clients save labels, the backup
/// restores into a new folder, `check` passes there, and every label acknowledged before the
/// backup started is in it, as acknowledged. Mutation checked: the database copied as a file
/// (`std::fs::copy` of `ptp.sqlite`, its WAL left behind) instead of `VACUUM INTO` fails it.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn backup_while_8_clients_write_restores_every_acknowledged_label() {
    let (dir, data) = synthetic_store(6000, 3).await;
    let tokens: Vec<(String, String)> = (0..8)
        .map(|i| {
            let name = format!("w{i}");
            let token = add_account(data.root(), &name, "annotator");
            (name, token)
        })
        .collect();
    let server = Server::start(data.root(), &[]);
    let stop = Arc::new(AtomicBool::new(false));
    let total = Arc::new(AtomicUsize::new(0));
    let writers: Vec<_> = tokens
        .into_iter()
        .map(|(name, token)| {
            tokio::spawn(writer(
                server.base.clone(),
                token,
                name,
                stop.clone(),
                total.clone(),
            ))
        })
        .collect();
    // The clients are writing: wait for their first acknowledged saves.
    let deadline = Instant::now() + Duration::from_secs(60);
    while total.load(Ordering::Relaxed) < 40 {
        assert!(Instant::now() < deadline, "the clients never saved");
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    let out = dir.path().join("backup");
    let started = Instant::now();
    let before = total.load(Ordering::Relaxed);
    let backup_data = data.root().to_path_buf();
    let backup_out = out.clone();
    tokio::task::spawn_blocking(move || {
        ptp_ok(&backup_data, &["backup".as_ref(), backup_out.as_os_str()]);
    })
    .await
    .unwrap();
    let during = total.load(Ordering::Relaxed) - before;
    stop.store(true, Ordering::Relaxed);
    let mut acked = Vec::new();
    for w in writers {
        acked.extend(w.await.unwrap());
    }
    server.kill();
    assert!(during > 0, "no client saved while the backup ran");

    let restored = DataDir::new(dir.path().join("restored"));
    ptp_ok(restored.root(), &["restore".as_ref(), out.as_os_str()]);
    check_passes(&restored);
    let labels = labels_in_db(&restored).await;
    let mut checked = 0;
    for (step, name, bad, at) in &acked {
        if *at < started {
            assert_eq!(
                labels.get(&(*step, name.clone())),
                Some(bad),
                "step {step} by {name}, acknowledged before the backup started"
            );
            checked += 1;
        }
    }
    assert!(checked >= 40, "{checked}");
    crate::reliability::record(&format!(
        "reliability: backup while 8 clients wrote: {} saves acknowledged, {during} during the backup; restored, check ok, all {checked} acknowledged before it present",
        acked.len()
    ));
}

/// A labelled store behind the app, and an admin's session cookie.
async fn review_app(steps: u32) -> (crate::helpers::TestData, AppState, axum::Router, String) {
    let t = fresh_data().await;
    generate(
        &t.data,
        &SynthSpec {
            steps,
            frontiers_per_step: 4,
            annotators: vec!["ana".into(), "ben".into()],
            disagreement: 0.2,
            seed: 3,
        },
    )
    .await
    .unwrap();
    let state = AppState::new(t.store.clone(), WebConfig::per_step(2));
    let router = web::router(state.clone());
    let (_, _, cookie) = signed_in(&t.store, "root", Role::Admin).await;
    (t, state, router, cookie)
}

fn get(path: &str, cookie: &str) -> Request<Body> {
    Request::get(path)
        .header(header::COOKIE, cookie)
        .header(header::ACCEPT, "application/json")
        .body(Body::empty())
        .unwrap()
}

/// Whole-store computations — the agreement page, the calibration page and its live figures,
/// the export download and the ECDF plot — run one at a time: while one holds its turn, each of
/// them waits, and runs once the turn is given back. Mutation checked: the semaphore made with
/// two permits fails it (the request is answered while the turn is held).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn whole_store_computations_run_one_at_a_time() {
    let (_t, state, router, cookie) = review_app(30).await;
    for path in [
        "/agreement",
        "/calibration",
        "/calibration/precision?target=0.02",
        "/calibration/export.tar?policy=either",
        "/calibration/ecdf.svg?policy=either",
    ] {
        let turn = state.whole_store_turn().await;
        let mut answer = tokio::spawn(router.clone().oneshot(get(path, &cookie)));
        assert!(
            tokio::time::timeout(Duration::from_secs(1), &mut answer)
                .await
                .is_err(),
            "{path} was answered while another whole-store computation held its turn"
        );
        drop(turn);
        let r = tokio::time::timeout(Duration::from_secs(60), answer)
            .await
            .unwrap_or_else(|_| panic!("{path} never ran after the turn was given back"))
            .unwrap()
            .unwrap();
        assert_eq!(r.status(), StatusCode::OK, "{path}");
    }
}

/// The calibration page's target ε is a plain decimal from 0.0001 to 1 of at most 24
/// characters: the edges are taken, just past them is a 422 naming `target`, and the page's
/// field says the same bounds. Mutation checked: the smallest target at 0.00001 (or the length
/// bound at 32) fails it.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_target_epsilon_is_taken_from_0_0001_to_1() {
    let (_t, _state, router, cookie) = review_app(20).await;
    let ask = |target: String| {
        let (router, cookie) = (router.clone(), cookie.clone());
        async move {
            let r = router
                .oneshot(get(
                    &format!("/calibration/precision?target={target}"),
                    &cookie,
                ))
                .await
                .unwrap();
            let status = r.status();
            let body = axum::body::to_bytes(r.into_body(), usize::MAX)
                .await
                .unwrap();
            let v: serde_json::Value = serde_json::from_slice(&body).unwrap();
            (status, v)
        }
    };
    let longest = format!("0.02{}", "0".repeat(20));
    assert_eq!(longest.len(), 24);
    for ok in ["0.0001", "1e-4", "1", "1.0", "0.5", longest.as_str()] {
        let (s, v) = ask(ok.to_string()).await;
        assert_eq!(s, StatusCode::OK, "{ok}: {v}");
        assert_eq!(
            v["target"]
                .as_f64()
                .or_else(|| v["target"].as_str()?.parse().ok()),
            Some(ok.parse::<f64>().unwrap()),
            "{ok}: {v}"
        );
    }
    for bad in [
        "0.0000999".to_string(),
        "0.00009999999".to_string(),
        "9e-5".to_string(),
        "1.0000001".to_string(),
        format!("{longest}0"),
    ] {
        let (s, v) = ask(bad.clone()).await;
        assert_eq!(s, StatusCode::UNPROCESSABLE_ENTITY, "{bad}: {v}");
        assert_eq!(v["field"], "target", "{bad}: {v}");
    }
    let r = router
        .clone()
        .oneshot(
            Request::get("/calibration")
                .header(header::COOKIE, &cookie)
                .body(Body::empty())
                .unwrap(),
        )
        .await
        .unwrap();
    let page = String::from_utf8(
        axum::body::to_bytes(r.into_body(), usize::MAX)
            .await
            .unwrap()
            .to_vec(),
    )
    .unwrap();
    assert!(
        page.contains(r#"name="target" id="target" step="any" min="0.0001" max="1""#),
        "the page's target field"
    );
}
