//! The annotation web app and the JSON API on one router (SPEC section 11).
//!
//! One file per area: [`auth`] (accounts, sessions, CSRF), [`annotate`] (the step page and the
//! queue), [`progress`] (admin), [`api`] (JSON), [`assets`] (images by hash, css, js).

use crate::calib::ecdf::Ecdf;
use crate::calib::holm::OnEmpty;
use crate::store::DataDir;
use crate::store::annotate as saving;
use axum::Router;
use axum::extract::DefaultBodyLimit;
use axum::http::{HeaderName, HeaderValue, header};
use sqlx::SqlitePool;
use std::sync::Arc;
use tower_http::set_header::SetResponseHeaderLayer;

pub mod annotate;
pub mod api;
pub mod assets;
pub mod auth;
pub mod error;
pub mod progress;
pub mod review;

pub use error::AppError;

/// Largest accepted request body: a step of labels is a few hundred bytes, a prune step with a
/// text occupancy grid a few hundred KiB at most.
pub const BODY_LIMIT: usize = 1 << 20;

/// Shared state of every handler.
#[derive(Clone)]
pub struct AppState {
    inner: Arc<Inner>,
}

struct Inner {
    pool: SqlitePool,
    lease_pool: SqlitePool,
    data: DataDir,
    per_step: u32,
    ecdf: Option<Ecdf>,
    on_empty: OnEmpty,
    writer: Arc<tokio::sync::Mutex<()>>,
    saves: tokio::sync::mpsc::Sender<Job>,
}

/// A write waiting for the group committer, with where to send its answer.
enum Job {
    Save(
        saving::SaveRequest,
        tokio::sync::oneshot::Sender<Result<saving::Saved, saving::SaveError>>,
    ),
    Next(
        i64,
        u32,
        tokio::sync::oneshot::Sender<Result<Option<i64>, sqlx::Error>>,
    ),
}

/// Most writes one group commit takes at once.
const MAX_BATCH: usize = 64;

/// The group committer: takes every write waiting (label saves and `next` leases), commits them
/// in one transaction (one WAL sync for the lot, in the write lane), then answers each. Under
/// load the batch grows by itself, because writes queue up while the previous commit syncs;
/// alone, a write commits at once. Every answer is sent only after its commit is durable.
async fn group_commit(
    pool: SqlitePool,
    writer: Arc<tokio::sync::Mutex<()>>,
    mut rx: tokio::sync::mpsc::Receiver<Job>,
) {
    let mut jobs: Vec<Job> = Vec::with_capacity(MAX_BATCH);
    while rx.recv_many(&mut jobs, MAX_BATCH).await > 0 {
        let writes: Vec<saving::Write> = jobs
            .iter()
            .map(|j| match j {
                Job::Save(r, _) => saving::Write::Save(r.clone()),
                Job::Next(annotator, per_step, _) => saving::Write::Next {
                    annotator: *annotator,
                    per_step: *per_step,
                },
            })
            .collect();
        let result = {
            let _lane = writer.lock().await;
            saving::write_batch(&pool, &writes).await
        };
        match result {
            Ok(results) => {
                for (job, r) in jobs.drain(..).zip(results) {
                    match (job, r) {
                        (Job::Save(_, reply), saving::Written::Saved(r)) => {
                            let _ = reply.send(r);
                        }
                        (Job::Next(_, _, reply), saving::Written::Next(r)) => {
                            let _ = reply.send(r);
                        }
                        _ => unreachable!("answers come back in the order of the writes"),
                    }
                }
            }
            Err(e) => {
                tracing::error!("group commit of {} writes failed: {e}", jobs.len());
                let failed = || sqlx::Error::Protocol(format!("group commit failed: {e}"));
                for job in jobs.drain(..) {
                    match job {
                        Job::Save(_, reply) => {
                            let _ = reply.send(Err(saving::SaveError::Db(failed())));
                        }
                        Job::Next(_, _, reply) => {
                            let _ = reply.send(Err(failed()));
                        }
                    }
                }
            }
        }
    }
}

impl AppState {
    /// State over an open store; `per_step` annotators per step; the ECDF for `POST /api/prune`.
    ///
    /// Must be called inside a Tokio runtime: it starts the group committer.
    pub fn new(pool: SqlitePool, data: DataDir, per_step: u32, ecdf: Option<Ecdf>) -> Self {
        let writer = Arc::new(tokio::sync::Mutex::new(()));
        // Leases are reservations that expire by themselves: losing the last few to a power cut
        // is harmless, so their commits skip the WAL sync (synchronous = NORMAL on these
        // connections only). The next label commit syncs the WAL, leases included. Labels keep
        // synchronous = FULL.
        let lease_options = (*pool.connect_options())
            .clone()
            .synchronous(sqlx::sqlite::SqliteSynchronous::Normal);
        let lease_pool = sqlx::sqlite::SqlitePoolOptions::new()
            .max_connections(8)
            .connect_lazy_with(lease_options);
        let (saves, rx) = tokio::sync::mpsc::channel(4 * MAX_BATCH);
        tokio::spawn(group_commit(pool.clone(), writer.clone(), rx));
        AppState {
            inner: Arc::new(Inner {
                pool,
                lease_pool,
                data,
                per_step: per_step.max(1),
                ecdf,
                on_empty: OnEmpty::KeepAll,
                writer,
                saves,
            }),
        }
    }
    /// Saves labels through the group committer; answers once the save is durable.
    pub async fn save(&self, req: saving::SaveRequest) -> Result<saving::Saved, saving::SaveError> {
        let (tx, rx) = tokio::sync::oneshot::channel();
        let gone =
            || saving::SaveError::Db(sqlx::Error::Protocol("the group committer stopped".into()));
        self.inner
            .saves
            .send(Job::Save(req, tx))
            .await
            .map_err(|_| gone())?;
        rx.await.map_err(|_| gone())?
    }
    /// The annotator's next step, leased to them, through the group committer.
    pub async fn next(&self, annotator: i64) -> Result<Option<i64>, sqlx::Error> {
        let (tx, rx) = tokio::sync::oneshot::channel();
        let gone = || sqlx::Error::Protocol("the group committer stopped".into());
        self.inner
            .saves
            .send(Job::Next(annotator, self.per_step(), tx))
            .await
            .map_err(|_| gone())?;
        rx.await.map_err(|_| gone())?
    }
    /// The database pool.
    pub fn pool(&self) -> &SqlitePool {
        &self.inner.pool
    }
    /// Connections for lease writes (`next`, opening a step, heartbeats): same database,
    /// commits without a WAL sync.
    pub fn lease_pool(&self) -> &SqlitePool {
        &self.inner.lease_pool
    }
    /// The data folder.
    pub fn data(&self) -> &DataDir {
        &self.inner.data
    }
    /// Annotators each step needs.
    pub fn per_step(&self) -> u32 {
        self.inner.per_step
    }
    /// The server's ECDF, if started with `--ecdf`.
    pub fn ecdf(&self) -> Option<&Ecdf> {
        self.inner.ecdf.as_ref()
    }
    /// The in-process write lane. SQLite has one writer at a time anyway; queueing writers here
    /// (FIFO, without holding a pool connection) instead of in SQLite's busy handler (which
    /// sleeps with backoff while holding a connection) keeps write latency flat under load and
    /// leaves the pool's connections to readers.
    pub fn writer(&self) -> &tokio::sync::Mutex<()> {
        &self.inner.writer
    }
    /// The empty-set policy of `POST /api/prune`.
    pub fn on_empty(&self) -> OnEmpty {
        self.inner.on_empty
    }
}

/// The whole app: pages, API, assets, with the body limit and security headers.
pub fn router(state: AppState) -> Router {
    Router::new()
        .merge(auth::router())
        .merge(annotate::router())
        .merge(progress::router())
        .merge(review::router())
        .nest("/api", api::router())
        .merge(assets::router())
        .layer(DefaultBodyLimit::max(BODY_LIMIT))
        // Refuse an oversized body with 413 before reading it: at once when Content-Length
        // says so, and as soon as a streamed body passes the limit.
        .layer(tower_http::limit::RequestBodyLimitLayer::new(BODY_LIMIT))
        .layer(SetResponseHeaderLayer::if_not_present(
            header::X_CONTENT_TYPE_OPTIONS,
            HeaderValue::from_static("nosniff"),
        ))
        .layer(SetResponseHeaderLayer::if_not_present(
            header::X_FRAME_OPTIONS,
            HeaderValue::from_static("DENY"),
        ))
        .layer(SetResponseHeaderLayer::if_not_present(
            header::REFERRER_POLICY,
            HeaderValue::from_static("same-origin"),
        ))
        .layer(SetResponseHeaderLayer::if_not_present(
            HeaderName::from_static("content-security-policy"),
            HeaderValue::from_static(
                "default-src 'self'; img-src 'self'; script-src 'self'; style-src 'self'; \
                 frame-ancestors 'none'; form-action 'self'; base-uri 'none'",
            ),
        ))
        .with_state(state)
}
