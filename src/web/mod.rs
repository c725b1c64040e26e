//! The annotation web app and the JSON API on one router (SPEC section 11).
//!
//! One file per area: [`auth`] (accounts, sessions, CSRF), [`annotate`] (the step page and the
//! queue), [`progress`] (admin), [`api`] (JSON), [`assets`] (images by hash, css, js).

use crate::calib::ecdf::Ecdf;
use crate::calib::holm::OnEmpty;
use crate::store::DataDir;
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
    data: DataDir,
    per_step: u32,
    ecdf: Option<Ecdf>,
    on_empty: OnEmpty,
}

impl AppState {
    /// State over an open store; `per_step` annotators per step; the ECDF for `POST /api/prune`.
    pub fn new(pool: SqlitePool, data: DataDir, per_step: u32, ecdf: Option<Ecdf>) -> Self {
        AppState {
            inner: Arc::new(Inner {
                pool,
                data,
                per_step: per_step.max(1),
                ecdf,
                on_empty: OnEmpty::KeepAll,
            }),
        }
    }
    /// The database pool.
    pub fn pool(&self) -> &SqlitePool {
        &self.inner.pool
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
