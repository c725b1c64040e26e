//! `ptp-calib bench precision`: the calibration page's live figures under load.
//!
//! `GET /calibration/precision?target=…` once pinned a worker for the target 1e-10 and stalled
//! everyone. Its targets are parsed strictly now (the worst answered at once, 422) and the
//! whole-store work runs off the async workers, one at a time. This measures that on a
//! labelled synthetic store (`--steps`, 6 frontiers each) served on loopback by the server's own
//! accept loop:
//! 1. one valid request alone (a whole-store load), then each worst target alone;
//! 2. for `--seconds`, 4 admins asking for the figures back to back while an annotator works
//!    (`GET /api/progress`, `GET /login`) and the worst targets keep coming;
//!
//! and prints the latencies with the targets: worst targets answered within 100 ms idle and
//! under load, the annotator's p99 under 100 ms. The reliability suite
//! (`precision_requests_never_stall_the_server`) checks the answers themselves.

use super::serve::percentile_ms;
use crate::store::synth::{self, SynthSpec};
use crate::store::{DataDir, Role, Store};
use crate::web::{self, AppState, WebConfig};
use anyhow::{Context, bail};
use std::time::{Duration, Instant};

/// Targets that once cost the most, each refused with 422 (the reliability suite sends them
/// too).
pub fn worst_targets() -> Vec<String> {
    [
        "1e-10", "1e-100", "1e-300", "5e-324", "0", "-0", "-1", "NaN", "inf", "1e400",
    ]
    .iter()
    .map(|s| s.to_string())
    .chain([
        format!("1{}", "0".repeat(5000)),
        format!("0.{}1", "0".repeat(400)),
    ])
    .collect()
}

/// One `GET /calibration/precision?target=T`: its status and how long it took.
async fn precision(
    http: &reqwest::Client,
    base: &str,
    cookie: &str,
    target: &str,
) -> anyhow::Result<(u16, Duration)> {
    let t0 = Instant::now();
    let r = http
        .get(format!("{base}/calibration/precision?target={target}"))
        .header("cookie", cookie)
        .header("accept", "application/json")
        .send()
        .await?;
    let status = r.status().as_u16();
    let _ = r.bytes().await?;
    Ok((status, t0.elapsed()))
}

/// Runs the benchmark and prints its figures; with `enforce`, fails when a target is missed.
pub async fn run(steps: u32, seconds: u64, enforce: bool) -> anyhow::Result<()> {
    if steps == 0 || seconds == 0 {
        bail!("--steps and --seconds must be at least 1");
    }
    let root = super::scratch("precision")?;
    let data = DataDir::new(root.path());
    let store = Store::open(&data).await?;
    synth::generate(
        &data,
        &SynthSpec {
            steps,
            frontiers_per_step: 6,
            ..Default::default()
        },
    )
    .await?;
    let admin = store.create_account("bench-admin", Role::Admin).await?;
    let (_, sid) = store
        .open_session(&admin)
        .await?
        .context("the admin's session")?;
    let cookie = format!("{}={sid}", web::auth::COOKIE);
    let annotator = store
        .create_account("bench-annotator", Role::Annotator)
        .await?;

    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await?;
    let base = format!("http://{}", listener.local_addr()?);
    let (stop_server, stopped) = tokio::sync::oneshot::channel::<()>();
    let server = tokio::spawn(web::server::serve(
        listener,
        web::router(AppState::new(store.clone(), WebConfig::per_step(2))),
        web::server::Limits::default(),
        async move {
            let _ = stopped.await;
        },
    ));
    let http = reqwest::Client::builder()
        .timeout(Duration::from_secs(60))
        .build()?;

    // 1. Alone.
    let (status, alone) = precision(&http, &base, &cookie, "0.02").await?;
    if status != 200 {
        bail!("the figures answered {status}");
    }
    let worst = worst_targets();
    let mut idle = Vec::new();
    for t in &worst {
        let (status, took) = precision(&http, &base, &cookie, t).await?;
        if status != 422 {
            bail!("target {:.20} answered {status}, not 422", t);
        }
        idle.push(took);
    }
    idle.sort();

    // 2. Under load.
    let stop = Instant::now() + Duration::from_secs(seconds);
    let loaders: Vec<_> = (0..4)
        .map(|_| {
            let (http, base, cookie) = (http.clone(), base.clone(), cookie.clone());
            tokio::spawn(async move {
                let mut n = 0u32;
                while Instant::now() < stop {
                    let (status, _) = precision(&http, &base, &cookie, "0.01").await?;
                    if status != 200 {
                        bail!("the figures answered {status} under load");
                    }
                    n += 1;
                }
                Ok(n)
            })
        })
        .collect();
    let worker = {
        let (http, base) = (http.clone(), base.clone());
        tokio::spawn(async move {
            let mut theirs = Vec::new();
            while Instant::now() < stop {
                for path in ["/api/progress", "/login"] {
                    let t0 = Instant::now();
                    let r = http
                        .get(format!("{base}{path}"))
                        .bearer_auth(&annotator)
                        .send()
                        .await?;
                    if !r.status().is_success() {
                        bail!("{path}: {}", r.status());
                    }
                    let _ = r.bytes().await?;
                    theirs.push(t0.elapsed());
                }
                tokio::time::sleep(Duration::from_millis(10)).await;
            }
            Ok(theirs)
        })
    };
    let mut busy = Vec::new();
    let mut k = 0;
    while Instant::now() < stop {
        let (status, took) = precision(&http, &base, &cookie, &worst[k % worst.len()]).await?;
        if status != 422 {
            bail!("a worst target answered {status} under load");
        }
        busy.push(took);
        k += 1;
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let mut theirs = worker.await??;
    let mut loads = 0;
    for l in loaders {
        loads += l.await??;
    }
    let _ = stop_server.send(());
    let _ = server.await;
    store.close().await;
    theirs.sort();
    busy.sort();

    let ms = |d: Duration| d.as_secs_f64() * 1000.0;
    let worst_idle = percentile_ms(&idle, 100.0);
    let worst_busy = percentile_ms(&busy, 100.0);
    let p99 = percentile_ms(&theirs, 99.0);
    println!(
        "calibration figures of {steps} labelled steps, alone: {:.0} ms (one whole-store load)",
        ms(alone)
    );
    println!(
        "{} worst targets (1e-10 … 1e-300, 0, -1, NaN, inf, a 5,001-digit number), each refused with 422: slowest {worst_idle:.1} ms idle",
        worst.len()
    );
    println!(
        "for {seconds} s, 4 admins ran {loads} whole-store loads back to back: worst targets ({} sent) slowest {worst_busy:.1} ms; an annotator's requests (/api/progress, /login, {} sent): median {:.1} ms, p99 {p99:.1} ms, max {:.1} ms",
        busy.len(),
        theirs.len(),
        percentile_ms(&theirs, 50.0),
        percentile_ms(&theirs, 100.0)
    );
    let targets = [
        (
            "a worst target answered within 100 ms idle",
            worst_idle < 100.0,
        ),
        (
            "a worst target answered within 100 ms under load",
            worst_busy < 100.0,
        ),
        ("the annotator's p99 < 100 ms under load", p99 < 100.0),
        ("the loads ran (at least 4)", loads >= 4),
    ];
    super::report_targets(&targets, enforce)
}
