//! The annotation web app and the JSON API on one router (SPEC section 11).
//!
//! One file per area: [`auth`] (accounts, sessions, CSRF), [`annotate`] (the step page and the
//! queue), [`progress`] (admin), [`api`] (JSON), [`assets`] (images by hash, css, js).

use crate::calib::ecdf::Ecdf;
use crate::calib::holm::OnEmpty;
use crate::store::DataDir;
use crate::store::annotate as saving;
use crate::store::engine::{DbError, Engine};
use crate::store::queue;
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
    engine: Engine,
    data: DataDir,
    per_step: u32,
    ecdf: Option<Ecdf>,
    on_empty: OnEmpty,
    secure_cookies: bool,
}

impl AppState {
    /// State over an open store; `per_step` annotators per step; the ECDF for `POST /api/prune`.
    /// Starts the hot-path [`Engine`] (its writer thread) on the store's database.
    pub fn new(
        pool: SqlitePool,
        data: DataDir,
        per_step: u32,
        ecdf: Option<Ecdf>,
    ) -> Result<Self, DbError> {
        let engine = Engine::start(&data.db_path())?;
        Ok(AppState {
            inner: Arc::new(Inner {
                pool,
                engine,
                data,
                per_step: per_step.max(1),
                ecdf,
                on_empty: OnEmpty::KeepAll,
                secure_cookies: false,
            }),
        })
    }
    /// Marks session cookies `Secure` (the app is reached over HTTPS, e.g. behind a TLS proxy).
    /// Call right after [`AppState::new`], before the state is shared.
    pub fn with_secure_cookies(mut self, on: bool) -> Self {
        if let Some(inner) = Arc::get_mut(&mut self.inner) {
            inner.secure_cookies = on;
        }
        self
    }
    /// Whether session cookies carry `Secure`.
    pub fn secure_cookies(&self) -> bool {
        self.inner.secure_cookies
    }
    /// Saves labels through the group commit; answers once the save is durable.
    pub async fn save(&self, req: saving::SaveRequest) -> Result<saving::Saved, saving::SaveError> {
        self.inner
            .engine
            .write(move |c, now| saving::save_in(c, &req, now))
            .await
    }
    /// The annotator's next step, leased to them, through the group commit.
    pub async fn next(&self, annotator: i64) -> Result<Option<i64>, DbError> {
        let per_step = self.per_step();
        self.inner
            .engine
            .write(move |c, now| Ok(queue::next_in(c, annotator, per_step, now)?))
            .await
    }
    /// The database pool (sqlx: everything but the hot path).
    pub fn pool(&self) -> &SqlitePool {
        &self.inner.pool
    }
    /// The hot path's engine: the queue, the step page, label saves.
    pub fn engine(&self) -> &Engine {
        &self.inner.engine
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
    /// The in-process write lane, shared with the engine's writer thread. SQLite has one writer
    /// at a time anyway; queueing the app's other writers here (FIFO, without holding a pool
    /// connection) instead of in SQLite's busy handler (which sleeps with backoff while holding
    /// a connection) keeps write latency flat under load.
    pub fn writer(&self) -> &tokio::sync::Mutex<()> {
        self.inner.engine.lane()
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
