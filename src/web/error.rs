//! One error type for every handler: each variant maps to one status; 5xx are logged with
//! `tracing::error!` and answered with a generic message, never the internal error text. Every
//! JSON error has one typed body, [`ErrorBody`]; the [`AppJson`] extractor turns a rejected
//! body into the same error (the shape of axum's `error-handling` example).

use crate::store::StoreError;
use crate::store::accounts::AccountError;
use crate::store::adjudication::AdjudicationError;
use crate::store::save::SaveError;
use axum::extract::rejection::JsonRejection;
use axum::extract::{FromRequest, Request};
use axum::http::{HeaderMap, StatusCode, header};
use axum::middleware::Next;
use axum::response::{Html, IntoResponse, Response};
use serde::Serialize;

/// The refusal of a step an annotator may not open, save or view, whether it is full or the
/// queue did not give it to her: one wording, so it tells her nothing of others' progress.
pub const NOT_OPEN: &str = "this step is not open to you: your next step is at / (GET /api/next)";

/// The refusal of a step prefetched behind the one on the annotator's screen.
pub const WAITING: &str = "this step comes after the one you are on: save or skip that one first";

/// A handler failure.
#[derive(Debug, thiserror::Error)]
pub enum AppError {
    /// 400.
    #[error("{0}")]
    BadRequest(String),
    /// 401: missing or invalid token (API).
    #[error("missing or invalid token: send Authorization: Bearer TOKEN")]
    Unauthorized,
    /// 401: a script's request whose browser session is missing, expired or revoked.
    #[error("your session has ended: sign in again")]
    SessionEnded,
    /// 403.
    #[error("{0}")]
    Forbidden(&'static str),
    /// 404.
    #[error("not found")]
    NotFound,
    /// 409.
    #[error("{0}")]
    Conflict(String),
    /// 422 with the offending field.
    #[error("{field}: {message}")]
    Unprocessable {
        /// JSON path of the field.
        field: String,
        /// What is wrong.
        message: String,
    },
    /// 413: the request body is over the server's limit.
    #[error("request body larger than {limit} bytes")]
    TooLarge {
        /// The limit, in bytes.
        limit: usize,
    },
    /// 503.
    #[error("{0}")]
    Unavailable(&'static str),
    /// Any other refusal with its own status: what the framework answered before a handler
    /// ran (a path, query or form that does not parse, a method the route lacks, a timeout),
    /// reshaped by [`one_error_shape`].
    #[error("{message}")]
    Refused {
        /// The framework's status.
        status: StatusCode,
        /// What it said.
        message: String,
    },
    /// 500: logged, never shown.
    #[error(transparent)]
    Internal(#[from] anyhow::Error),
}

impl From<StoreError> for AppError {
    fn from(e: StoreError) -> Self {
        AppError::Internal(e.into())
    }
}

impl From<askama::Error> for AppError {
    fn from(e: askama::Error) -> Self {
        AppError::Internal(e.into())
    }
}

impl From<SaveError> for AppError {
    fn from(e: SaveError) -> Self {
        match e {
            SaveError::Missing => AppError::NotFound,
            SaveError::Full | SaveError::NotGiven => AppError::Conflict(NOT_OPEN.into()),
            SaveError::Waiting => AppError::Conflict(WAITING.into()),
            SaveError::UnknownFrontier(_) => AppError::Unprocessable {
                field: "bad".into(),
                message: e.to_string(),
            },
            SaveError::FlagTooLong => AppError::Unprocessable {
                field: "flag".into(),
                message: e.to_string(),
            },
            SaveError::NoteTooLong => AppError::Unprocessable {
                field: "note".into(),
                message: e.to_string(),
            },
            SaveError::Db(e) => e.into(),
        }
    }
}

impl From<AccountError> for AppError {
    fn from(e: AccountError) -> Self {
        match e {
            AccountError::Db(e) => e.into(),
            other => AppError::BadRequest(other.to_string()),
        }
    }
}

impl From<AdjudicationError> for AppError {
    fn from(e: AdjudicationError) -> Self {
        match e {
            AdjudicationError::FrontierNotFound(_) => AppError::NotFound,
            AdjudicationError::NotAllowed(_) => AppError::Forbidden(
                "this account may not adjudicate (it must be an active adjudicator or admin)",
            ),
            AdjudicationError::NotDisputed(_) => AppError::Conflict(e.to_string()),
            AdjudicationError::NoteTooLong => AppError::Unprocessable {
                field: "note".into(),
                message: e.to_string(),
            },
            AdjudicationError::Db(e) => e.into(),
        }
    }
}

impl From<JsonRejection> for AppError {
    /// A body over the server's limit: 413; any other body that is not the JSON the route
    /// takes: 422 naming the body.
    fn from(e: JsonRejection) -> Self {
        if e.status() == StatusCode::PAYLOAD_TOO_LARGE {
            return AppError::TooLarge {
                limit: super::BODY_LIMIT,
            };
        }
        AppError::Unprocessable {
            field: "body".into(),
            message: e.body_text(),
        }
    }
}

/// The JSON body of every error answer: `{"error": "...", "field": "..."}`, `field` (the JSON
/// path or form field at fault) only on 422.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct ErrorBody {
    /// What went wrong, as the client may see it.
    pub error: String,
    /// The offending field, for 422.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub field: Option<String>,
}

/// `axum::Json` whose rejection is an [`AppError`] (so a malformed body gets the app's error
/// body, not axum's plain text); as a response, plain JSON.
#[derive(Debug, Clone, Copy, Default)]
pub struct AppJson<T>(pub T);

impl<S, T> FromRequest<S> for AppJson<T>
where
    axum::Json<T>: FromRequest<S, Rejection = JsonRejection>,
    S: Send + Sync,
{
    type Rejection = AppError;

    async fn from_request(req: Request, state: &S) -> Result<Self, AppError> {
        let axum::Json(v) = axum::Json::<T>::from_request(req, state).await?;
        Ok(AppJson(v))
    }
}

impl<T: Serialize> IntoResponse for AppJson<T> {
    fn into_response(self) -> Response {
        axum::Json(self.0).into_response()
    }
}

impl AppError {
    /// The HTTP status of this error.
    pub fn status(&self) -> StatusCode {
        match self {
            AppError::BadRequest(_) => StatusCode::BAD_REQUEST,
            AppError::Unauthorized | AppError::SessionEnded => StatusCode::UNAUTHORIZED,
            AppError::Forbidden(_) => StatusCode::FORBIDDEN,
            AppError::NotFound => StatusCode::NOT_FOUND,
            AppError::Conflict(_) => StatusCode::CONFLICT,
            AppError::Unprocessable { .. } => StatusCode::UNPROCESSABLE_ENTITY,
            AppError::TooLarge { .. } => StatusCode::PAYLOAD_TOO_LARGE,
            AppError::Unavailable(_) => StatusCode::SERVICE_UNAVAILABLE,
            AppError::Refused { status, .. } => *status,
            AppError::Internal(_) => StatusCode::INTERNAL_SERVER_ERROR,
        }
    }

    /// The message a client may see (a 5xx is logged here, with its cause).
    fn public_message(&self) -> String {
        match self {
            AppError::Internal(e) => {
                tracing::error!(error = ?e, "internal error");
                "internal error".to_string()
            }
            other => other.to_string(),
        }
    }

    /// The typed JSON body of this error.
    pub fn body(&self) -> ErrorBody {
        ErrorBody {
            error: self.public_message(),
            field: match self {
                AppError::Unprocessable { field, .. } => Some(field.clone()),
                _ => None,
            },
        }
    }
}

/// Answered as [`ErrorBody`] JSON.
impl IntoResponse for AppError {
    fn into_response(self) -> Response {
        (self.status(), AppJson(self.body())).into_response()
    }
}

/// The same errors, answered as a small HTML page (for browser routes).
#[derive(Debug)]
pub struct PageError(pub AppError);

impl<E: Into<AppError>> From<E> for PageError {
    fn from(e: E) -> Self {
        PageError(e.into())
    }
}

impl IntoResponse for PageError {
    fn into_response(self) -> Response {
        let status = self.0.status();
        let message = escape(&self.0.public_message());
        let body = format!(
            "<!doctype html><html lang=\"en\"><head><meta charset=\"utf-8\"><title>{code} · ptp-calib</title>\
             <link rel=\"stylesheet\" href=\"/static/app.css\"></head><body><main class=\"narrow\">\
             <h1>{code}</h1><p class=\"error\">{message}</p><p><a href=\"/\">Back to labelling</a></p>\
             </main></body></html>",
            code = status.as_u16(),
        );
        (status, Html(body)).into_response()
    }
}

/// Whether the request asks for JSON: it accepts `application/json` (the page script's fetches
/// say so) or its body is JSON. Such a request is never answered with a redirect or an HTML
/// page: a script cannot read either.
pub fn wants_json(headers: &HeaderMap) -> bool {
    let has = |name: header::HeaderName| {
        headers
            .get(name)
            .and_then(|v| v.to_str().ok())
            .is_some_and(|v| v.to_ascii_lowercase().contains("application/json"))
    };
    has(header::ACCEPT) || has(header::CONTENT_TYPE)
}

/// Whether an error answer to this request is JSON (`/api/*`, or a script asking for JSON) or
/// the app's HTML error page (every other page).
pub fn answers_json(path: &str, headers: &HeaderMap) -> bool {
    path == "/api" || path.starts_with("/api/") || wants_json(headers)
}

/// A background (blocking-pool) task that panicked or was cancelled: 500, logged.
pub(super) fn join_error(e: tokio::task::JoinError) -> AppError {
    AppError::Internal(anyhow::anyhow!("background task failed: {e}"))
}

/// `e` in the shape the request takes: [`ErrorBody`] JSON or the HTML error page.
pub fn shaped(e: AppError, json: bool) -> Response {
    if json {
        e.into_response()
    } else {
        PageError(e).into_response()
    }
}

/// Most bytes of a framework refusal's text read back to reshape it.
const REFUSAL_TEXT_LIMIT: usize = 4096;

/// Middleware giving every error answer of the app one shape: an error status
/// whose body is neither the app's JSON nor its HTML page (axum's plain-text rejections of a
/// path, query, form or body that does not parse, an empty 404 or 405, the body limit's 413, a
/// timeout's 408) is answered again as [`ErrorBody`] JSON for the API and script requests and as
/// the error page for pages, with the same status and headers (e.g. `Allow`). A 5xx keeps only
/// its status's name: its text could be internal.
pub async fn one_error_shape(req: Request, next: Next) -> Response {
    let json = answers_json(req.uri().path(), req.headers());
    let res = next.run(req).await;
    let status = res.status();
    let own = res
        .headers()
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|t| t.starts_with("application/json") || t.starts_with("text/html"));
    if !(status.is_client_error() || status.is_server_error()) || own {
        return res;
    }
    let (parts, body) = res.into_parts();
    let text = if status.is_server_error() {
        None
    } else {
        axum::body::to_bytes(body, REFUSAL_TEXT_LIMIT)
            .await
            .ok()
            .and_then(|b| String::from_utf8(b.to_vec()).ok())
            .map(|t| t.trim().to_string())
            .filter(|t| !t.is_empty())
    };
    let e = match status {
        StatusCode::NOT_FOUND => AppError::NotFound,
        StatusCode::PAYLOAD_TOO_LARGE => AppError::TooLarge {
            limit: super::BODY_LIMIT,
        },
        StatusCode::REQUEST_TIMEOUT => AppError::Refused {
            status,
            message: "the request was not completed within the server's request timeout".into(),
        },
        _ => AppError::Refused {
            status,
            message: text.unwrap_or_else(|| {
                status
                    .canonical_reason()
                    .unwrap_or("refused")
                    .to_lowercase()
            }),
        },
    };
    let mut out = shaped(e, json);
    for (k, v) in &parts.headers {
        if k != header::CONTENT_TYPE && k != header::CONTENT_LENGTH {
            out.headers_mut().entry(k).or_insert_with(|| v.clone());
        }
    }
    out
}

/// The app's answer to a path no route has: 404 in the request's shape.
pub async fn not_found(uri: axum::http::Uri, headers: HeaderMap) -> Response {
    shaped(AppError::NotFound, answers_json(uri.path(), &headers))
}

/// Minimal HTML escaping for the error page.
pub fn escape(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    for c in s.chars() {
        match c {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '"' => out.push_str("&quot;"),
            '\'' => out.push_str("&#x27;"),
            c => out.push(c),
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn internal_errors_do_not_leak() {
        let e = AppError::Internal(anyhow::anyhow!("secret path /etc/db"));
        assert_eq!(e.status(), StatusCode::INTERNAL_SERVER_ERROR);
        assert_eq!(e.public_message(), "internal error");
    }

    #[test]
    fn error_body_names_the_field_only_on_422() {
        let v = serde_json::to_value(AppError::NotFound.body()).unwrap();
        assert_eq!(v, serde_json::json!({"error": "not found"}));
        let e = AppError::Unprocessable {
            field: "bad".into(),
            message: "no".into(),
        };
        let v = serde_json::to_value(e.body()).unwrap();
        assert_eq!(v, serde_json::json!({"error": "bad: no", "field": "bad"}));
    }

    #[test]
    fn escapes() {
        assert_eq!(escape("<a href='x'>&"), "&lt;a href=&#x27;x&#x27;&gt;&amp;");
    }
}
