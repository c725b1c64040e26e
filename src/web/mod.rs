//! The annotation web app and the JSON API on one router (docs: `docs/src/formats/http-api.md`).
//!
//! One file per area: [`auth`] (accounts, sessions, CSRF, the role extractors), [`annotate`]
//! (the step page and the queue), [`progress`] (admin), [`agreement`], [`adjudication`] and
//! [`calibration`] (the review pages), [`api`] (JSON), [`assets`] (images by hash, css, js);
//! [`error`] holds the one error type, its typed JSON body and the [`AppJson`] extractor. Every
//! handler reaches the database through [`Store`] methods, so one request is one hop to the
//! store's engine.

use crate::calib::ecdf::Ecdf;
use crate::calib::holm::OnEmpty;
use crate::store::{DataDir, Store};
use axum::Router;
use axum::extract::{DefaultBodyLimit, MatchedPath, Request};
use axum::http::{HeaderName, HeaderValue, StatusCode};
use axum::response::Response;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;
use tower_http::trace::TraceLayer;

pub mod adjudication;
pub mod agreement;
pub mod annotate;
pub mod api;
pub mod assets;
pub mod auth;
pub mod calibration;
pub mod error;
pub mod flags;
pub mod guide;
pub mod map;
pub mod progress;
pub mod server;

pub use error::{AppError, AppJson};

/// Largest accepted request body: a step of labels is a few hundred bytes, a prune step with a
/// text occupancy grid a few hundred KiB at most.
pub const BODY_LIMIT: usize = 1 << 20;

/// What `serve` decides once for the whole app (built from its flags; tests build their own).
#[derive(Debug, Clone)]
pub struct WebConfig {
    /// Annotators each step needs (at least 1).
    pub per_step: u32,
    /// The ECDF `POST /api/prune` uses (`serve --ecdf`); without it that route answers 503.
    pub ecdf: Option<Ecdf>,
    /// Session cookies carry `Secure` (the app is reached over HTTPS, e.g. behind a TLS proxy).
    pub secure_cookies: bool,
    /// A request not done after this (its body read included) gets 408 in the app's error
    /// shape (`serve --request-timeout`); `None`: no limit (in-process tests).
    pub request_timeout: Option<Duration>,
    /// The origin browsers reach the app at (`serve --base-url`'s scheme, host and port). When
    /// set, a state-changing form post must come from exactly it; when not, from the request's
    /// own Host (see [`auth::SameOrigin`]).
    pub public_origin: Option<PublicOrigin>,
    /// Where the calibration page writes exports (`serve --exports`).
    pub exports: PathBuf,
}

impl Default for WebConfig {
    /// Two annotators a step, no ECDF, plain HTTP, no request timeout, the Host's origin,
    /// `exports/` under the working directory.
    fn default() -> Self {
        WebConfig {
            per_step: 2,
            ecdf: None,
            secure_cookies: false,
            request_timeout: None,
            public_origin: None,
            exports: PathBuf::from("exports"),
        }
    }
}

impl WebConfig {
    /// The defaults with `per_step` annotators a step.
    pub fn per_step(per_step: u32) -> Self {
        WebConfig {
            per_step,
            ..WebConfig::default()
        }
    }
}

/// An origin as browsers send it in `Origin`: scheme, lowercase host, and the port when it is
/// not the scheme's default (`https://calib.example.org`, `http://10.0.0.5:8080`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PublicOrigin(String);

impl PublicOrigin {
    /// The origin of an `http://` or `https://` URL (a path after the host is allowed and
    /// ignored); an error sentence for anything else.
    ///
    /// ```
    /// use ptp_calib::web::PublicOrigin;
    /// let o = PublicOrigin::of_url("https://Calib.Example.org:443/labels/").unwrap();
    /// assert_eq!(o.as_str(), "https://calib.example.org");
    /// assert_eq!(PublicOrigin::of_url("http://10.0.0.5:8080").unwrap().as_str(), "http://10.0.0.5:8080");
    /// assert!(PublicOrigin::of_url("ftp://x").is_err());
    /// assert!(PublicOrigin::of_url("https://").is_err());
    /// assert!(PublicOrigin::of_url("https://a b").is_err());
    /// ```
    pub fn of_url(url: &str) -> Result<PublicOrigin, String> {
        let (scheme, rest) = if let Some(r) = url.strip_prefix("https://") {
            ("https", r)
        } else if let Some(r) = url.strip_prefix("http://") {
            ("http", r)
        } else {
            return Err(format!("{url:?} is not an http:// or https:// URL"));
        };
        let authority = rest.split(['/', '?', '#']).next().unwrap_or("");
        let (host, port) = server::parse_host(authority)
            .ok_or_else(|| format!("{url:?} does not name a host (and optional port)"))?;
        let default = if scheme == "https" { 443 } else { 80 };
        Ok(PublicOrigin(match port {
            Some(p) if p != default => format!("{scheme}://{host}:{p}"),
            _ => format!("{scheme}://{host}"),
        }))
    }

    /// `scheme://host[:port]`.
    pub fn as_str(&self) -> &str {
        &self.0
    }

    /// Whether the origin is served over HTTPS.
    pub fn is_https(&self) -> bool {
        self.0.starts_with("https://")
    }
}

/// Shared state of every handler: the store and the [`WebConfig`], fixed when it is built.
#[derive(Clone)]
pub struct AppState {
    inner: Arc<Inner>,
}

struct Inner {
    store: Store,
    config: WebConfig,
    whole_store: tokio::sync::Semaphore,
    grids: map::GridCache,
}

/// Whole-store computations (agreement, the calibration figures, an export) run this many at a
/// time; others wait their turn. Each loads every frontier of the store and works on it on the
/// blocking pool, so at once they would take every core (and hold a copy of the store each),
/// while annotators' requests need a core free.
pub const WHOLE_STORE_AT_ONCE: usize = 1;

impl AppState {
    /// State over an open store, configured once.
    pub fn new(store: Store, config: WebConfig) -> Self {
        AppState {
            inner: Arc::new(Inner {
                store,
                config: WebConfig {
                    per_step: config.per_step.max(1),
                    ..config
                },
                whole_store: tokio::sync::Semaphore::new(WHOLE_STORE_AT_ONCE),
                grids: map::GridCache::new(map::GRID_CACHE_BYTES),
            }),
        }
    }
    /// The configuration the app was built with.
    pub fn config(&self) -> &WebConfig {
        &self.inner.config
    }
    /// Whether session cookies carry `Secure`.
    pub fn secure_cookies(&self) -> bool {
        self.inner.config.secure_cookies
    }
    /// The store.
    pub fn store(&self) -> &Store {
        &self.inner.store
    }
    /// The data folder.
    pub fn data(&self) -> &DataDir {
        self.inner.store.data()
    }
    /// Annotators each step needs.
    pub fn per_step(&self) -> u32 {
        self.inner.config.per_step
    }
    /// The server's ECDF, if started with `--ecdf`.
    pub fn ecdf(&self) -> Option<&Ecdf> {
        self.inner.config.ecdf.as_ref()
    }
    /// The empty-set policy of `POST /api/prune`: keep every frontier.
    pub fn on_empty(&self) -> OnEmpty {
        OnEmpty::KeepAll
    }
    /// The coloured occupancy grids, rendered once per hash and kept (see [`map::GridCache`]).
    pub fn grids(&self) -> &map::GridCache {
        &self.inner.grids
    }
    /// Waits for a turn to run a whole-store computation (see [`WHOLE_STORE_AT_ONCE`]); the
    /// turn ends when the permit drops.
    pub async fn whole_store_turn(&self) -> tokio::sync::SemaphorePermit<'_> {
        self.inner
            .whole_store
            .acquire()
            .await
            .expect("the semaphore is never closed")
    }
}

/// A checkbox or query flag: `1`, `true`, `on` or `yes`.
pub(crate) fn truthy(v: Option<&str>) -> bool {
    matches!(v, Some("1" | "true" | "on" | "yes"))
}

/// The span every request runs in: method and matched route at once, status and latency
/// recorded when the response is ready (a `debug` event then reports them). Errors logged by a
/// handler carry the span, so a 500 in the log names its route.
fn request_span(req: &Request) -> tracing::Span {
    let path = req
        .extensions()
        .get::<MatchedPath>()
        .map(MatchedPath::as_str);
    tracing::info_span!(
        "request",
        method = %req.method(),
        path,
        status = tracing::field::Empty,
        latency_ms = tracing::field::Empty,
    )
}

fn on_response(res: &Response, latency: Duration, span: &tracing::Span) {
    let ms = latency.as_secs_f64() * 1000.0;
    span.record("status", res.status().as_u16());
    span.record("latency_ms", ms);
    tracing::debug!(status = res.status().as_u16(), latency_ms = ms, "answered");
}

/// Headers every answer carries unless it sets its own: the security headers, and
/// `Cache-Control: no-store` — pages and answers carry user data (labels, notes, names,
/// progress) never to be kept in a browser's or a proxy's cache; content-addressed images and
/// the embedded assets set their own. The server's own refusals carry them too.
pub const DEFAULT_HEADERS: [(&str, &str); 5] = [
    ("cache-control", "no-store"),
    ("x-content-type-options", "nosniff"),
    ("x-frame-options", "DENY"),
    ("referrer-policy", "same-origin"),
    (
        "content-security-policy",
        "default-src 'self'; img-src 'self'; script-src 'self'; style-src 'self'; \
         frame-ancestors 'none'; form-action 'self'; base-uri 'none'",
    ),
];

async fn default_headers(req: Request, next: axum::middleware::Next) -> Response {
    let mut res = next.run(req).await;
    for (k, v) in DEFAULT_HEADERS {
        res.headers_mut()
            .entry(HeaderName::from_static(k))
            .or_insert(HeaderValue::from_static(v));
    }
    res
}

/// The whole app: pages, API, assets, with the body limit and security headers.
pub fn router(state: AppState) -> Router {
    let app = Router::new()
        .merge(auth::router())
        .merge(annotate::router())
        .merge(progress::router())
        .merge(agreement::router())
        .merge(adjudication::router())
        .merge(flags::router())
        .merge(guide::router())
        .merge(calibration::router())
        .nest("/api", api::router())
        .merge(assets::router())
        .fallback(error::not_found)
        .layer(DefaultBodyLimit::max(BODY_LIMIT))
        // Refuse an oversized body with 413 before reading it: at once when Content-Length
        // says so, and as soon as a streamed body passes the limit.
        .layer(tower_http::limit::RequestBodyLimitLayer::new(BODY_LIMIT));
    // The request timeout: the handler, body read included (its empty 408 is reshaped below).
    let app = match state.inner.config.request_timeout {
        Some(d) => app.layer(tower_http::timeout::TimeoutLayer::with_status_code(
            StatusCode::REQUEST_TIMEOUT,
            d,
        )),
        None => app,
    };
    app
        // One shape for every error answer, the framework's own refusals included (outside the
        // body limit, so its 413 is reshaped too).
        .layer(axum::middleware::from_fn(error::one_error_shape))
        // Host checked on requests that came over a connection (in-process calls have none).
        .layer(axum::middleware::from_fn(server::valid_host))
        .layer(axum::middleware::from_fn(default_headers))
        .layer(
            TraceLayer::new_for_http()
                .make_span_with(request_span)
                .on_request(())
                .on_response(on_response)
                // 5xx are logged by `AppError` with their cause; no second line.
                .on_failure(()),
        )
        .with_state(state)
}
