//! `ptp-calib serve`: the annotation web app and the JSON API on one address.

use super::Ctx;
use crate::cli::ServeArgs;
use crate::store::{self, DataDir, accounts};
use crate::web::{self, AppState};
use anyhow::Context;
use sqlx::SqlitePool;

/// The demo accounts `serve --demo` creates and prints login links for.
pub const DEMO_ACCOUNTS: [(&str, &str); 3] = [
    ("ana", "annotator"),
    ("ben", "annotator"),
    ("admin", "admin"),
];

/// Runs the server until Ctrl-C.
pub async fn run(args: &ServeArgs, ctx: &Ctx) -> anyhow::Result<()> {
    let pool = store::open(&ctx.data).await?;
    // "Empty" means no run imported yet, so an interrupted first start is completed next time.
    let fresh = sqlx::query_scalar::<_, i64>("SELECT COUNT(*) FROM runs")
        .fetch_one(&pool)
        .await?
        == 0;
    let ecdf = args
        .ecdf
        .as_deref()
        .map(super::prune::load_ecdf)
        .transpose()?;
    // Bind first, so printed links carry the real port (also with --addr 127.0.0.1:0).
    let listener = tokio::net::TcpListener::bind(args.addr)
        .await
        .with_context(|| format!("cannot listen on {}", args.addr))?;
    let addr = listener.local_addr()?;
    let base = base_url(args, addr);
    if args.demo {
        if fresh {
            prepare_demo(&pool, &ctx.data).await?;
        }
        print_demo_logins(&pool, &base).await?;
    }
    // Announced on stdout so scripts (and the reliability suite) can find a port chosen with :0.
    println!("listening on http://{addr}");
    let closer = pool.clone();
    let state = AppState::new(pool, ctx.data.clone(), args.per_step, ecdf)
        .context("cannot start the database engine")?
        // Behind a TLS proxy (`--base-url https://…`) the session cookie must not travel in the
        // clear.
        .with_secure_cookies(base.starts_with("https://"));
    eprintln!(
        "ptp-calib serving {} on http://{addr} ({} annotators per step{})",
        ctx.data.root().display(),
        args.per_step,
        if args.ecdf.is_some() {
            ", POST /api/prune enabled"
        } else {
            ""
        }
    );
    axum::serve(listener, web::router(state))
        .with_graceful_shutdown(shutdown_signal())
        .await
        .context("server failed")?;
    // The router and its state are dropped by now: the engine's writer has committed what was
    // queued and closed its connections. Checkpoint the WAL and close the rest before exiting.
    closer.close().await;
    Ok(())
}

/// The base of printed login links: `--base-url`, else `http://ADDR` of the bound address.
pub fn base_url(args: &ServeArgs, bound: std::net::SocketAddr) -> String {
    args.base_url
        .clone()
        .unwrap_or_else(|| format!("http://{bound}"))
        .trim_end_matches('/')
        .to_string()
}

/// Episodes of the dataset `serve --demo` prepares.
pub const DEMO_EPISODES: u32 = 12;
/// Seed of the demo dataset (the same demo on every machine).
pub const DEMO_SEED: u64 = 7;

/// Prepares a fresh data folder for the demo: writes the demo run (OpenEQA questions in
/// generated houses) inside the data folder, imports it, and creates the demo accounts (two
/// annotators and an admin).
pub async fn prepare_demo(pool: &SqlitePool, data: &DataDir) -> anyhow::Result<()> {
    let run = data.root().join("demo-run");
    if !run.exists() {
        let out = run.clone();
        tokio::task::spawn_blocking(move || {
            crate::demo::write_demo(&out, DEMO_EPISODES, DEMO_SEED)
        })
        .await
        .context("demo generator panicked")??;
    }
    let summary = crate::ingest::import_run(pool, data, &run, &super::import::options()).await?;
    eprintln!(
        "demo dataset: {} episodes, {} steps, {} frontiers imported from {}",
        summary.episodes_new + summary.episodes_unchanged,
        summary.steps,
        summary.frontiers,
        run.display()
    );
    for (name, role) in DEMO_ACCOUNTS {
        match accounts::create(pool, name, role).await {
            Ok(_) | Err(accounts::AccountError::Exists(_)) => {}
            Err(e) => return Err(e.into()),
        }
    }
    Ok(())
}

/// Mints fresh tokens for the demo accounts (so the printed links always work; only hashes are
/// stored) and prints their login links.
pub async fn print_demo_logins(pool: &SqlitePool, base: &str) -> anyhow::Result<()> {
    println!("Demo accounts (fresh tokens each start; old demo links stop working):");
    for (name, role) in DEMO_ACCOUNTS {
        let token = match accounts::rotate_token(pool, name).await {
            Ok(t) => t,
            Err(accounts::AccountError::Unknown(_)) => accounts::create(pool, name, role).await?,
            Err(e) => return Err(e.into()),
        };
        println!("  {name:<6} ({role:<9})  {base}/login?token={token}");
    }
    Ok(())
}

/// Resolves on Ctrl-C or SIGTERM: in-flight requests then finish and the pool closes cleanly.
async fn shutdown_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        _ = ctrl_c => {}
        _ = term => {}
    }
    tracing::info!("shutting down: finishing in-flight requests");
}
