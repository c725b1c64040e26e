//! `ptp-calib bench serve`: simulated annotators against a live server on loopback.
//!
//! Starts the server in-process on `127.0.0.1:0` over a temporary data folder holding a
//! synthetic store (`--steps`, default 32,000 steps × 7 frontiers: the demo dataset's 96 steps
//! would be used up by 32 annotators in a tenth of a second), then:
//! 1. measures the step page's server time (the router called directly, no network) on that
//!    store, three ways, each printed on its own line: a **cold** pass (2,000 pages never
//!    served before, each handed out by the queue, by an account with no labels), a **warm**
//!    pass (each of those pages a second time), and an account **with history** (the same
//!    account after labelling 500 steps, opening 2,000 other pages never served before);
//! 2. runs `clients` annotators for `seconds`, each looping `GET /api/next` → `GET /steps/{id}`
//!    (the HTML page) → `PUT /api/steps/{id}/labels`, and prints p50/p99 latencies and PUTs/s;
//! 3. checks every acknowledged PUT is in the database exactly as acknowledged, that no step has
//!    more annotators than it needs, and `PRAGMA integrity_check`.
//!
//! With `--with-import`, a demo run (generated before the load) is imported into the same store,
//! through the same engine, while the clients run: the import starts a quarter into the load,
//! and the PUTs are reported before, during and after it as well as overall.
//!
//! With `--grid-clients N` (the grid-load mode), two steps logging the largest occupancy grid an
//! import accepts (4,096² cells, [`largest_grid_png`]) are imported too, and N more clients
//! fetch their coloured grids (`GET /grids/{sha}`) in a loop all through the load: the targets
//! are then the annotators' label-PUT p99 and the process's peak resident memory (server and
//! clients, one process).

use crate::ingest;
use crate::store::audit::{Acked, Audit};
use crate::store::synth::{self, SynthSpec};
use crate::store::{DataDir, Role, Store};
use crate::web::{self, AppState, WebConfig};
use anyhow::{Context, bail};
use axum::body::Body;
use axum::http::{Request, header};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::time::{Duration, Instant};
use tower::ServiceExt;

const FRONTIERS: u32 = 7;
const PER_STEP: u32 = 2;

/// Percentile (nearest rank) of sorted durations, in milliseconds.
pub fn percentile_ms(sorted: &[Duration], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let rank = ((p / 100.0) * sorted.len() as f64).ceil() as usize;
    sorted[rank.clamp(1, sorted.len()) - 1].as_secs_f64() * 1000.0
}

/// What `bench serve` runs.
#[derive(Debug, Clone)]
pub struct Load {
    /// Simulated annotators.
    pub clients: u32,
    /// Seconds of load.
    pub seconds: u64,
    /// Steps in the synthetic store.
    pub steps: u32,
    /// Clients fetching the largest grids through the load (the grid-load mode when > 0).
    pub grid_clients: u32,
    /// Episodes of a demo run imported while the clients run, if any.
    pub with_import: Option<u32>,
}

#[derive(Default)]
struct ClientStats {
    next: Vec<Duration>,
    page: Vec<Duration>,
    put: Vec<Duration>,
    /// When each PUT of `put` was sent (same order).
    put_sent: Vec<Instant>,
    acks: Vec<Acked>,
    errors: u64,
    ran_out: bool,
}

/// Side of the largest occupancy grid an import accepts.
const GRID_SIDE: usize = crate::run_format::limits::MAX_GRID_SIDE;

/// Peak resident memory allowed in the grid-load mode.
const GRID_RSS_LIMIT: u64 = 300 << 20;

/// The largest occupancy grid an import accepts (4,096² cells) as an 8-bit grey PNG: unknown all
/// round, a large explored block of free cells with a wall every 60 rows and 1 % occupied
/// speckle (`seed` varies it), so its coloured PNG is as large as a real one gets.
pub fn largest_grid_png(seed: u64) -> Vec<u8> {
    use image::ImageEncoder;
    let n = GRID_SIDE;
    let mut px = vec![127u8; n * n];
    let mut x = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    for r in n / 8..n * 7 / 8 {
        let wall = (r - n / 8) % 60 < 2;
        for cell in &mut px[r * n + n / 10..r * n + n * 9 / 10] {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            *cell = if wall || x % 100 == 0 { 0 } else { 255 };
        }
    }
    let mut out = Vec::new();
    image::codecs::png::PngEncoder::new_with_quality(
        &mut out,
        image::codecs::png::CompressionType::Fast,
        image::codecs::png::FilterType::Sub,
    )
    .write_image(&px, n as u32, n as u32, image::ExtendedColorType::L8)
    .expect("encoding a PNG into memory cannot fail");
    out
}

/// Writes a run of one episode whose two steps log [`largest_grid_png`] grids into `root`.
pub fn write_grid_run(root: &std::path::Path) -> anyhow::Result<()> {
    let ep = root.join("episodes/grid-ep");
    std::fs::create_dir_all(ep.join("maps"))?;
    std::fs::write(
        root.join("run.json"),
        r#"{"format": "ptp-run", "version": 1}"#,
    )?;
    let mut card = Vec::new();
    image::RgbImage::from_pixel(64, 48, image::Rgb([9, 99, 199])).write_to(
        &mut std::io::Cursor::new(&mut card),
        image::ImageFormat::Png,
    )?;
    std::fs::write(ep.join("a.png"), card)?;
    let mut steps = Vec::new();
    for i in 0..2u64 {
        std::fs::write(ep.join(format!("maps/{i}.png")), largest_grid_png(i + 1))?;
        steps.push(serde_json::json!({
            "step": i,
            "agent": [1000, 1000 + i],
            "occupancy": {"image": format!("maps/{i}.png"), "resolution_m": 0.05},
            "frontiers": [
                {"id": "A", "image": "a.png", "logit": 1.0, "cell": [1200, 1300]},
                {"id": "B", "image": "a.png", "logit": 0.5, "cell": [2000, 2000]}
            ]
        }));
    }
    let episode = serde_json::json!({"episode_id": "grid-ep", "question": "Where is the sink?", "steps": steps});
    std::fs::write(ep.join("episode.json"), episode.to_string())?;
    Ok(())
}

/// This process's `VmHWM` (peak resident memory) in bytes, and a way to reset it first
/// (`/proc/self/clear_refs`, Linux); `None` where it cannot be read.
fn peak_rss() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let kib: u64 = status
        .lines()
        .find_map(|l| l.strip_prefix("VmHWM:"))?
        .trim()
        .trim_end_matches("kB")
        .trim()
        .parse()
        .ok()?;
    Some(kib * 1024)
}

/// What the grid clients measured.
#[derive(Default)]
struct GridStats {
    gets: Vec<Duration>,
    bytes: usize,
    errors: u64,
}

/// Fetches `urls` in turn until `deadline`: the grid-load mode's client.
async fn grid_client(
    http: reqwest::Client,
    base: String,
    token: String,
    urls: Vec<String>,
    deadline: Instant,
) -> anyhow::Result<GridStats> {
    let mut s = GridStats::default();
    let mut i = 0;
    while Instant::now() < deadline {
        let t = Instant::now();
        let r = http
            .get(format!("{base}{}", urls[i % urls.len()]))
            .bearer_auth(&token)
            .send()
            .await?;
        let ok = r.status().is_success();
        let n = r.bytes().await?.len();
        if ok {
            s.gets.push(t.elapsed());
            s.bytes = s.bytes.max(n);
        } else {
            s.errors += 1;
        }
        i += 1;
    }
    Ok(s)
}

/// Runs the benchmark and prints its figures; with `enforce`, fails when a target is missed.
/// `load.grid_clients` > 0 runs the grid-load mode (see the module docs).
pub async fn run(load: &Load, enforce: bool) -> anyhow::Result<()> {
    let Load {
        clients,
        seconds,
        steps,
        grid_clients,
        with_import,
    } = *load;
    if clients == 0 || steps == 0 {
        bail!("--clients and --steps must be at least 1");
    }
    if with_import == Some(0) {
        bail!("--with-import: give at least one episode");
    }
    let root = super::scratch("serve")?;
    let data = DataDir::new(root.path().join("data"));
    let store = Store::open(&data).await?;
    eprintln!("database: {} (synchronous=FULL)", data.db_path().display());
    let t = Instant::now();
    synth::generate(
        &data,
        &SynthSpec {
            steps,
            frontiers_per_step: FRONTIERS,
            annotators: vec![],
            disagreement: 0.0,
            seed: 7,
        },
    )
    .await?;
    eprintln!(
        "synthetic store: {steps} steps x {FRONTIERS} frontiers in {:.1}s",
        t.elapsed().as_secs_f64()
    );
    let import_run = match with_import {
        None => None,
        Some(episodes) => {
            let run = root.path().join("import-run");
            let (r, t) = (run.clone(), Instant::now());
            tokio::task::spawn_blocking(move || {
                crate::demo::write_demo(&r, episodes, crate::commands::serve::DEMO_SEED)
            })
            .await??;
            eprintln!(
                "demo run to import during the load: {episodes} episodes, written in {:.1}s",
                t.elapsed().as_secs_f64()
            );
            Some(run)
        }
    };
    // The grid-load mode's two steps with the largest grid, imported after the synthetic ones.
    let mut grid_urls = Vec::new();
    if grid_clients > 0 {
        let t = Instant::now();
        let run = root.path().join("grid-run");
        write_grid_run(&run)?;
        crate::ingest::import_run(&store, &run, &crate::ingest::Options::default()).await?;
        for id in i64::from(steps) + 1..=i64::from(steps) + 2 {
            let images = store.step_images(id).await?;
            let sha = images
                .and_then(|i| i.grid_sha256)
                .with_context(|| format!("step {id} of the grid run has no grid"))?;
            grid_urls.push(format!("/grids/{sha}"));
        }
        eprintln!(
            "grid run: 2 steps with {GRID_SIDE}² grids imported in {:.1}s",
            t.elapsed().as_secs_f64()
        );
    }
    let state = AppState::new(store.clone(), WebConfig::per_step(PER_STEP));
    let app = web::router(state);

    // 1. Step page server time on the synthetic store: cold, warm, and with history.
    let (probe_id, probe_token, cookie) = annotator(&store, "probe").await?;
    // Pages as the queue hands them out (a step opened by id that the queue did not give is
    // refused): `next` leases a step, its page is timed, and the step is skipped so the
    // queue moves on; skipped steps come back only once no untouched step is left, so every
    // sample is a page never served before.
    let samples = 2000usize.min(steps as usize / 5).max(1);
    let get_page = |id: i64| {
        Request::get(format!("/steps/{id}"))
            .header(header::COOKIE, &cookie)
            .body(Body::empty())
            .expect("request")
    };
    let report = |what: &str, times: &[Duration]| {
        println!(
            "step page server time, {steps} steps in store, {what}: median {:.2} ms, p99 {:.2} ms ({} requests, router called in-process)",
            percentile_ms(times, 50.0),
            percentile_ms(times, 99.0),
            times.len()
        );
    };
    let (mut cold, mut page_times) = (Vec::new(), Vec::new());
    for _ in 0..samples {
        let id = queue_next(&store, probe_id).await?;
        cold.push(time_one(&app, get_page(id)).await?);
        page_times.push(time_one(&app, get_page(id)).await?);
        store.skip_step(id, probe_id, PER_STEP).await?;
    }
    cold.sort();
    page_times.sort();
    report(
        "cold (pages never served before, an account with no labels)",
        &cold,
    );
    report("warm (the same pages a second time)", &page_times);
    // Label PUTs, one at a time (server time of one write transaction), on steps the queue gave.
    let auth = format!("Bearer {probe_token}");
    let mut put_times = Vec::new();
    for _ in 0..500 {
        let id = queue_next(&store, probe_id).await?;
        let put = Request::put(format!("/api/steps/{id}/labels"))
            .header(header::AUTHORIZATION, &auth)
            .header(header::CONTENT_TYPE, "application/json")
            .body(Body::from(r#"{"bad": ["B", "E"], "flag": null}"#))
            .expect("request");
        put_times.push(time_one(&app, put).await?);
    }
    put_times.sort();
    println!(
        "label PUT server time, one at a time: median {:.2} ms, p99 {:.2} ms ({} requests)",
        percentile_ms(&put_times, 50.0),
        percentile_ms(&put_times, 99.0),
        put_times.len()
    );
    // The same account, now with labelled steps (its history, "my steps done", the previous
    // step, continuity hints), opening pages no one has served yet.
    let mut history = Vec::new();
    for _ in 0..samples {
        let id = queue_next(&store, probe_id).await?;
        history.push(time_one(&app, get_page(id)).await?);
        store.skip_step(id, probe_id, PER_STEP).await?;
    }
    history.sort();
    report(
        &format!(
            "an account with history ({} labelled steps; pages never served before)",
            put_times.len()
        ),
        &history,
    );
    let probe_labels = store.label_count(probe_id).await?;
    store.release_leases(probe_id).await?;

    // 2. The load.
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await?;
    let addr = listener.local_addr()?;
    let app_after = app.clone();
    // The server's own accept loop and limits, as `serve` runs it.
    let (stop_server, stopped) = tokio::sync::oneshot::channel::<()>();
    let server = tokio::spawn(web::server::serve(
        listener,
        app,
        web::server::Limits::default(),
        async move {
            let _ = stopped.await;
        },
    ));
    let base = format!("http://{addr}");
    let mut accounts_ = Vec::new();
    for i in 0..clients {
        accounts_.push(annotator(&store, &format!("bench-{i:02}")).await?);
    }
    let (first_id, first_cookie) = (accounts_[0].0, accounts_[0].2.clone());
    let http = reqwest::Client::builder()
        .pool_max_idle_per_host((clients + grid_clients) as usize * 2)
        .build()?;
    let viewer = if grid_clients > 0 {
        Some(annotator(&store, "grid-viewer").await?.1)
    } else {
        None
    };
    // The peak from here on: the load, not the set-up (Linux: writing 5 resets `VmHWM`).
    let _ = std::fs::write("/proc/self/clear_refs", "5");
    let batches_before = store.group_commits();
    let start = Instant::now();
    let deadline = start + Duration::from_secs(seconds);
    let mut grid_tasks = Vec::new();
    if let Some(token) = &viewer {
        for i in 0..grid_clients as usize {
            let mut urls = grid_urls.clone();
            let turn = i % urls.len();
            urls.rotate_left(turn);
            grid_tasks.push(tokio::spawn(grid_client(
                http.clone(),
                base.clone(),
                token.clone(),
                urls,
                deadline,
            )));
        }
    }
    let mut tasks = Vec::new();
    for (i, (id, token, cookie)) in accounts_.into_iter().enumerate() {
        let http = http.clone();
        let base = base.clone();
        tasks.push(tokio::spawn(async move {
            client(http, base, id, token, cookie, i as u64, deadline).await
        }));
    }
    // The import, a quarter into the load, through the same store and engine as the server.
    let importing = import_run.map(|run| {
        let store = store.clone();
        let at = start + Duration::from_secs_f64(seconds as f64 / 4.0);
        tokio::spawn(async move {
            tokio::time::sleep_until(at.into()).await;
            let began = Instant::now();
            let summary = ingest::import_run(&store, &run, &ingest::Options::default()).await?;
            anyhow::Ok((began, Instant::now(), summary))
        })
    });
    let mut all = ClientStats::default();
    for t in tasks {
        let s = t.await??;
        all.next.extend(s.next);
        all.page.extend(s.page);
        all.put.extend(s.put);
        all.put_sent.extend(s.put_sent);
        all.acks.extend(s.acks);
        all.errors += s.errors;
        all.ran_out |= s.ran_out;
    }
    let mut grids = GridStats::default();
    for t in grid_tasks {
        let s = t.await??;
        grids.gets.extend(s.gets);
        grids.bytes = grids.bytes.max(s.bytes);
        grids.errors += s.errors;
    }
    let peak = peak_rss();
    let elapsed = start.elapsed().as_secs_f64();
    let imported = match importing {
        Some(task) => Some(task.await?.context("the import during the load")?),
        None => None,
    };
    let _ = stop_server.send(());
    let _ = server.await;
    // The PUTs sent before, during and after the import.
    let windows = imported.as_ref().map(|(began, ended, _)| {
        let mut w: [Vec<Duration>; 3] = Default::default();
        for (sent, took) in all.put_sent.iter().zip(&all.put) {
            let i = if sent < began {
                0
            } else if sent < ended {
                1
            } else {
                2
            };
            w[i].push(*took);
        }
        w.iter_mut().for_each(|v| v.sort());
        let spans = [
            began.duration_since(start).as_secs_f64(),
            ended.duration_since(*began).as_secs_f64(),
            (elapsed - ended.duration_since(start).as_secs_f64()).max(0.0),
        ];
        (w, spans)
    });
    for v in [&mut all.next, &mut all.page, &mut all.put] {
        v.sort();
    }
    println!(
        "{clients} clients for {elapsed:.1}s over loopback (next -> GET /steps/{{id}} -> PUT labels):"
    );
    for (name, v) in [
        ("GET /api/next", &all.next),
        ("GET /steps/{id}", &all.page),
        ("PUT /api/steps/{id}/labels", &all.put),
    ] {
        println!(
            "  {name:<28} n={:<7} p50 {:>6.2} ms  p99 {:>6.2} ms",
            v.len(),
            percentile_ms(v, 50.0),
            percentile_ms(v, 99.0)
        );
    }
    println!(
        "  label PUTs/s: {:.0} ({} acknowledged, {} errors)",
        all.acks.len() as f64 / elapsed,
        all.acks.len(),
        all.errors
    );
    if grid_clients > 0 {
        grids.gets.sort();
        println!(
            "  {grid_clients} grid clients on two {GRID_SIDE}² grids (GET /grids/{{sha}}, {} KiB each): n={} p50 {:.2} ms p99 {:.2} ms, {} errors",
            grids.bytes / 1024,
            grids.gets.len(),
            percentile_ms(&grids.gets, 50.0),
            percentile_ms(&grids.gets, 99.0),
            grids.errors
        );
    }
    if let Some(p) = peak {
        println!(
            "  peak resident memory during the load: {} MiB (server and clients, one process)",
            p >> 20
        );
    }
    let batches = store.group_commits() - batches_before;
    println!(
        "  group commits: {batches} ({:.1} writes each on average: nexts and label saves)",
        (all.next.len() + all.put.len()) as f64 / batches.max(1) as f64
    );
    if let (Some((began, ended, s)), Some((w, spans))) = (&imported, &windows) {
        println!(
            "  import alongside the load: a demo run of {} episodes, {} steps, {} frontiers, {} images stored, from {:.1}s to {:.1}s ({:.2}s)",
            s.episodes_new,
            s.steps,
            s.frontiers,
            s.images_stored,
            began.duration_since(start).as_secs_f64(),
            ended.duration_since(start).as_secs_f64(),
            ended.duration_since(*began).as_secs_f64()
        );
        for (name, (v, span)) in ["before", "during", "after"]
            .iter()
            .zip(w.iter().zip(spans))
        {
            println!(
                "  PUTs sent {name:<6} the import: n={:<7} {:>6.0} PUTs/s  p50 {:>6.2} ms  p99 {:>6.2} ms  max {:>7.2} ms",
                v.len(),
                v.len() as f64 / span.max(1e-9),
                percentile_ms(v, 50.0),
                percentile_ms(v, 99.0),
                percentile_ms(v, 100.0)
            );
        }
    }

    // The step page again, after the load: one annotator reopening their own labelled steps
    // (their labels, history and "previous step" now come from a store with weeks' worth of
    // writes in it).
    let theirs: Vec<i64> = all
        .acks
        .iter()
        .filter(|a| a.annotator == first_id)
        .map(|a| a.step)
        .take(500)
        .collect();
    let reopens = theirs.iter().map(|id| {
        Request::get(format!("/steps/{id}"))
            .header(header::COOKIE, &first_cookie)
            .body(Body::empty())
            .expect("request")
    });
    let reopen = time_in_process(&app_after, reopens)
        .await
        .context("reopening steps after the load")?;
    println!(
        "step page server time after the load, {} labels in store, an annotator reopening their own steps: median {:.2} ms, p99 {:.2} ms ({} requests, in-process)",
        all.acks.len() * FRONTIERS as usize,
        percentile_ms(&reopen, 50.0),
        percentile_ms(&reopen, 99.0),
        reopen.len()
    );
    drop(app_after);

    // 3. Nothing lost, nothing duplicated.
    let Audit {
        lost,
        duplicated: dup,
        over,
        integrity,
    } = store.audit_saves(&all.acks, probe_labels, PER_STEP).await?;
    println!(
        "  verification: {lost} lost or wrong, {dup} duplicated, {over} steps over {PER_STEP} annotators, integrity_check {integrity}"
    );
    store.close().await;
    if all.ran_out {
        bail!("the store ran out of steps before the time was up: raise --steps");
    }
    if lost + dup + over > 0 || integrity != "ok" || all.errors > 0 || grids.errors > 0 {
        bail!("verification failed");
    }
    let rate = all.acks.len() as f64 / elapsed;
    let mut targets: Vec<(&str, bool)> = if grid_clients > 0 {
        // The grid-load mode's targets: the annotators keep saving quickly, memory stays bounded.
        vec![
            (
                "label PUT p99 < 50 ms with the grid clients",
                percentile_ms(&all.put, 99.0) < 50.0,
            ),
            (
                "peak resident memory < 300 MB with the grid clients",
                peak.is_some_and(|p| p < GRID_RSS_LIMIT),
            ),
        ]
    } else {
        // The web app's targets (32 annotators for 30 s on this 2-core machine).
        vec![
            (
                "step page server time median <= 5 ms (cold, warm and with history)",
                [&cold, &page_times, &history]
                    .iter()
                    .all(|t| percentile_ms(t, 50.0) <= 5.0),
            ),
            (
                "step page p99 < 50 ms under load",
                percentile_ms(&all.page, 99.0) < 50.0,
            ),
            (
                "label PUT p99 < 50 ms under load",
                percentile_ms(&all.put, 99.0) < 50.0,
            ),
            (">= 500 label PUTs/s", rate >= 500.0),
            (
                ">= 1,400 label PUTs/s with PUT p99 <= 25 ms",
                rate >= 1400.0 && percentile_ms(&all.put, 99.0) <= 25.0,
            ),
        ]
    };
    if let Some((w, spans)) = &windows {
        targets.push((
            "while the import runs: >= 1,400 label PUTs/s with PUT p99 <= 25 ms",
            w[1].len() as f64 / spans[1].max(1e-9) >= 1400.0 && percentile_ms(&w[1], 99.0) <= 25.0,
        ));
    }
    super::report_targets(&targets, enforce)
}

/// A new annotator account with a browser session: its id, token and `Cookie` value.
async fn annotator(store: &Store, name: &str) -> anyhow::Result<(i64, String, String)> {
    let token = store.create_account(name, Role::Annotator).await?;
    let (account, sid) = store
        .open_session(&token)
        .await?
        .with_context(|| format!("account {name}"))?;
    Ok((account.id, token, format!("{}={sid}", web::auth::COOKIE)))
}

/// The probe's next step from the queue (leased to it); an error when none is left.
async fn queue_next(store: &Store, annotator: i64) -> anyhow::Result<i64> {
    store
        .next_step(annotator, PER_STEP)
        .await?
        .context("the store ran out of steps for the step-page probe: raise --steps")
}

/// One request's server time through the router in-process (see [`time_in_process`]).
async fn time_one(app: &axum::Router, req: Request<Body>) -> anyhow::Result<Duration> {
    Ok(time_in_process(app, std::iter::once(req)).await?[0])
}

/// Sends the requests through the router in-process, one at a time, and returns their server
/// times (handler and body), sorted; fails on an answer that is not a success.
async fn time_in_process(
    app: &axum::Router,
    reqs: impl IntoIterator<Item = Request<Body>>,
) -> anyhow::Result<Vec<Duration>> {
    let mut times = Vec::new();
    for req in reqs {
        let what = format!("{} {}", req.method(), req.uri());
        let t = Instant::now();
        let r = app.clone().oneshot(req).await?;
        let status = r.status();
        let _ = axum::body::to_bytes(r.into_body(), usize::MAX).await?;
        times.push(t.elapsed());
        if !status.is_success() {
            bail!("{what}: {status}");
        }
    }
    times.sort();
    Ok(times)
}

async fn client(
    http: reqwest::Client,
    base: String,
    annotator: i64,
    token: String,
    cookie: String,
    seed: u64,
    deadline: Instant,
) -> anyhow::Result<ClientStats> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut s = ClientStats::default();
    let auth = format!("Bearer {token}");
    while Instant::now() < deadline {
        let t = Instant::now();
        let r = http
            .get(format!("{base}/api/next"))
            .header(header::AUTHORIZATION, &auth)
            .send()
            .await?;
        if !r.status().is_success() {
            s.errors += 1;
            continue;
        }
        let v: serde_json::Value = r.json().await?;
        s.next.push(t.elapsed());
        let Some(step) = v["step_id"].as_i64() else {
            s.ran_out = true;
            break;
        };
        let t = Instant::now();
        let r = http
            .get(format!("{base}/steps/{step}"))
            .header(header::COOKIE, &cookie)
            .send()
            .await?;
        let ok = r.status().is_success();
        let _ = r.bytes().await?;
        if !ok {
            s.errors += 1;
            continue;
        }
        s.page.push(t.elapsed());
        let bad: Vec<String> = (0..FRONTIERS)
            .filter(|_| rng.random_bool(0.4))
            .map(|i| ((b'A' + i as u8) as char).to_string())
            .collect();
        let t = Instant::now();
        let r = http
            .put(format!("{base}/api/steps/{step}/labels"))
            .header(header::AUTHORIZATION, &auth)
            .json(&serde_json::json!({"bad": bad, "flag": null}))
            .send()
            .await?;
        let ok = r.status().is_success();
        let _ = r.bytes().await?;
        if ok {
            s.put.push(t.elapsed());
            s.put_sent.push(t);
            s.acks.push(Acked {
                step,
                annotator,
                bad,
            });
        } else {
            s.errors += 1;
        }
    }
    Ok(s)
}

#[cfg(test)]
mod tests {
    use super::percentile_ms;
    use std::time::Duration;

    #[test]
    fn percentiles() {
        let v: Vec<Duration> = (1..=100).map(Duration::from_millis).collect();
        assert_eq!(percentile_ms(&v, 50.0), 50.0);
        assert_eq!(percentile_ms(&v, 99.0), 99.0);
        assert_eq!(percentile_ms(&v, 100.0), 100.0);
        assert!(percentile_ms(&[], 50.0).is_nan());
    }
}
