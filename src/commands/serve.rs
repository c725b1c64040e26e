//! `ptp-calib serve`: the annotation web app and the JSON API on one address.

use super::Ctx;
use crate::calib::ecdf::Ecdf;
use crate::store::accounts::AccountError;
use crate::store::{DataDir, Role, Store};
use crate::web::server::{self, Limits};
use crate::web::{self, AppState, PublicOrigin, WebConfig};
use anyhow::Context;
use clap::Args;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

/// `serve`.
#[derive(Debug, Args)]
pub struct ServeArgs {
    /// Address to listen on.
    #[arg(long, default_value = "127.0.0.1:8080")]
    pub addr: SocketAddr,
    /// Annotators each step needs (1 to 16).
    #[arg(long, default_value_t = 2, value_parser = clap::value_parser!(u32).range(1..=16))]
    pub per_step: u32,
    /// ECDF artifact used by `POST /api/prune`.
    #[arg(long)]
    pub ecdf: Option<PathBuf>,
    /// Prepare the demo dataset (and demo accounts) first when the data folder is empty.
    #[arg(long)]
    pub demo: bool,
    /// The URL browsers reach the app at (default: http://ADDR): printed in login links, and
    /// the only origin a form post may come from; an https:// URL (a TLS proxy in front) also
    /// marks session cookies Secure.
    #[arg(long, value_parser = base_url_arg)]
    pub base_url: Option<String>,
    /// Folder the calibration page writes exports into.
    #[arg(long, env = "PTP_EXPORTS", default_value = "exports")]
    pub exports: PathBuf,
    /// A new connection must send its first byte within this (or the header timeout, if
    /// shorter), e.g. `2s`.
    #[arg(long, default_value = "2s", value_parser = limit_duration)]
    pub first_byte_timeout: Duration,
    /// A request's head must arrive within this of its first byte, e.g. `10s`, `500ms`.
    #[arg(long, default_value = "10s", value_parser = limit_duration)]
    pub header_timeout: Duration,
    /// A kept-alive connection without a request for this long is closed.
    #[arg(long, default_value = "60s", value_parser = limit_duration)]
    pub idle_timeout: Duration,
    /// A request not answered within this (its body read included) gets 408.
    #[arg(long, default_value = "30s", value_parser = limit_duration)]
    pub request_timeout: Duration,
    /// Connections served at once (lowered to fit `ulimit -n` if needed). At the cap, one that
    /// has not signed in gives way to a new one; when none can, the new one gets 503.
    #[arg(long, default_value_t = 256, value_parser = clap::value_parser!(u32).range(1..=65_536))]
    pub max_connections: u32,
    /// On Ctrl-C or SIGTERM, how long requests in flight may take to finish before the
    /// connections still open are dropped.
    #[arg(long, default_value = "10s", value_parser = limit_duration)]
    pub shutdown_grace: Duration,
}

/// `--base-url`: an http:// or https:// URL naming a host; kept without its trailing `/`.
fn base_url_arg(s: &str) -> Result<String, String> {
    PublicOrigin::of_url(s.trim())?;
    Ok(s.trim().trim_end_matches('/').to_string())
}

/// A server time limit on the command line: a duration (`10s`, `1m`, `250ms`) from 100 ms to
/// one hour.
fn limit_duration(s: &str) -> Result<Duration, String> {
    let d =
        humantime::parse_duration(s).map_err(|e| format!("{s:?}: {e} (e.g. 10s, 500ms, 2m)"))?;
    if d < Duration::from_millis(100) || d > Duration::from_secs(3600) {
        return Err(format!("{s:?}: must be from 100ms to 1h"));
    }
    Ok(d)
}

impl ServeArgs {
    /// The connection limits these flags give, fitted to the file descriptor limit.
    pub fn limits(&self) -> Limits {
        let (max_connections, note) = server::fit_to_file_limit(self.max_connections as usize);
        if let Some(note) = note {
            eprintln!("warning: {note}");
        }
        Limits {
            first_byte_timeout: self.first_byte_timeout,
            header_timeout: self.header_timeout,
            idle_timeout: self.idle_timeout,
            max_connections,
            shutdown_grace: self.shutdown_grace,
        }
    }
}

/// The demo accounts `serve --demo` creates and prints login links for.
pub const DEMO_ACCOUNTS: [(&str, Role); 3] = [
    ("ana", Role::Annotator),
    ("ben", Role::Annotator),
    ("admin", Role::Admin),
];

/// The lock a running server holds on its data folder (`DATA/serve.lock`), so a second server
/// on the same folder is refused instead of re-minting the demo tokens under the first one.
/// Released when the process ends, however it ends.
pub struct ServeLock {
    _file: std::fs::File,
}

impl ServeLock {
    /// Takes the lock, or explains who holds it.
    pub fn acquire(data: &DataDir) -> anyhow::Result<ServeLock> {
        std::fs::create_dir_all(data.root())
            .with_context(|| format!("cannot create {}", data.root().display()))?;
        let path = data.root().join("serve.lock");
        let Ok(file) = crate::ingest::try_lock(&path)? else {
            anyhow::bail!(
                "another `ptp-calib serve` is running on {} (it holds {}); stop it first, or \
                 serve another --data folder",
                data.root().display(),
                path.display()
            );
        };
        Ok(ServeLock { _file: file })
    }
}

/// The app's configuration from the flags: `base` is the base URL of printed links.
pub fn web_config(args: &ServeArgs, base: &str, ecdf: Option<Ecdf>) -> anyhow::Result<WebConfig> {
    let public_origin = match &args.base_url {
        Some(url) => Some(PublicOrigin::of_url(url).map_err(anyhow::Error::msg)?),
        None => None,
    };
    Ok(WebConfig {
        per_step: args.per_step,
        ecdf,
        // Behind a TLS proxy (`--base-url https://…`) the session cookie must not travel in the
        // clear.
        secure_cookies: base.starts_with("https://"),
        request_timeout: Some(args.request_timeout),
        public_origin,
        exports: args.exports.clone(),
    })
}

/// Runs the server until Ctrl-C.
pub async fn run(args: &ServeArgs, ctx: &Ctx) -> anyhow::Result<()> {
    let _lock = ServeLock::acquire(&ctx.data)?;
    // A process killed during an export leaves its half-written folder: gone before anyone
    // looks.
    crate::export::remove_stale_partials(&args.exports);
    let store = Store::open(&ctx.data).await?;
    let pruned = store.prune_sessions().await?;
    if pruned > 0 {
        tracing::info!(pruned, "expired browser sessions deleted");
    }
    // "Empty" means no run imported yet, so an interrupted first start is completed next time.
    let fresh = store.has_no_runs().await?;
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
            prepare_demo(&store).await?;
        }
        print_demo_logins(&store, &base).await?;
    }
    // Announced on stdout so scripts (and the reliability suite) can find a port chosen with :0.
    println!("listening on http://{addr}");
    let closer = store.clone();
    let state = AppState::new(store, web_config(args, &base, ecdf)?);
    let limits = args.limits();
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
    let stopped = server::serve(listener, web::router(state), limits, shutdown_signal()).await;
    if stopped.dropped > 0 {
        eprintln!(
            "ptp-calib: {} connection(s) still open after the {:?} grace period were dropped",
            stopped.dropped, limits.shutdown_grace
        );
    }
    // The router and its state are dropped by now; closing the pool checkpoints the WAL, and
    // dropping the last store stops the engine once its queued writes are committed.
    closer.close().await;
    drop(closer);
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
pub async fn prepare_demo(store: &Store) -> anyhow::Result<()> {
    let run = store.data().root().join("demo-run");
    if !run.exists() {
        let out = run.clone();
        tokio::task::spawn_blocking(move || {
            crate::demo::write_demo(&out, DEMO_EPISODES, DEMO_SEED)
        })
        .await
        .context("demo generator panicked")??;
    }
    let summary = crate::ingest::import_run(store, &run, &super::import::options()).await?;
    eprintln!(
        "demo dataset: {} episodes, {} steps, {} frontiers imported from {}",
        summary.episodes_new + summary.episodes_unchanged,
        summary.steps,
        summary.frontiers,
        run.display()
    );
    for (name, role) in DEMO_ACCOUNTS {
        match store.create_account(name, role).await {
            Ok(_) | Err(AccountError::Exists(_)) => {}
            Err(e) => return Err(e.into()),
        }
    }
    Ok(())
}

/// Mints fresh tokens for the demo accounts (so the printed links always work; only hashes are
/// stored) and prints their login links.
pub async fn print_demo_logins(store: &Store, base: &str) -> anyhow::Result<()> {
    println!("Demo accounts (fresh tokens each start; old demo links stop working):");
    for (name, role) in DEMO_ACCOUNTS {
        let token = match store.rotate_token(name).await {
            Ok(t) => t,
            Err(AccountError::Unknown(_)) => store.create_account(name, role).await?,
            Err(e) => return Err(e.into()),
        };
        println!(
            "  {name:<6} ({:<9})  {base}/login?token={token}",
            role.as_str()
        );
    }
    Ok(())
}

/// Resolves on Ctrl-C or SIGTERM: in-flight requests then finish (within the grace period)
/// and the pool closes cleanly.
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
