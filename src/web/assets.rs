//! Images by content hash only (`/images/{sha}`, `/thumbs/{sha}`), and the embedded css / js,
//! so the binary is self-contained.

use super::AppState;
use super::auth::AnyUser;
use super::error::AppError;
use axum::Router;
use axum::extract::{Path, State};
use axum::http::header;
use axum::response::{IntoResponse, Response};
use axum::routing::get;

const CSS: &str = include_str!("../../static/app.css");
const JS: &str = include_str!("../../static/app.js");
const REVIEW_CSS: &str = include_str!("../../static/review.css");
const REVIEW_JS: &str = include_str!("../../static/review.js");
const SWAP_JS: &str = include_str!("../../static/swap.js");
const FAVICON: &[u8] = include_bytes!("../../static/favicon.ico");

/// Routes of this area.
pub fn router() -> Router<AppState> {
    Router::new()
        .route("/images/{sha}", get(image))
        .route("/thumbs/{sha}", get(thumb))
        .route(
            "/static/app.css",
            get(|| async { static_file(CSS, "text/css; charset=utf-8") }),
        )
        .route(
            "/static/app.js",
            get(|| async { static_file(JS, "text/javascript; charset=utf-8") }),
        )
        .route(
            "/static/review.css",
            get(|| async { static_file(REVIEW_CSS, "text/css; charset=utf-8") }),
        )
        .route(
            "/static/review.js",
            get(|| async { static_file(REVIEW_JS, "text/javascript; charset=utf-8") }),
        )
        .route(
            "/static/swap.js",
            get(|| async { static_file(SWAP_JS, "text/javascript; charset=utf-8") }),
        )
        // Asked for by every browser on every page, signed in or not.
        .route(
            "/favicon.ico",
            get(|| async {
                (
                    [
                        (header::CONTENT_TYPE, "image/x-icon"),
                        (header::CACHE_CONTROL, "public, max-age=86400"),
                    ],
                    FAVICON,
                )
            }),
        )
}

/// An embedded text asset (served from the binary; revalidated on every load).
fn static_file(body: &'static str, mime: &'static str) -> Response {
    (
        [
            (header::CONTENT_TYPE, mime),
            (header::CACHE_CONTROL, "no-cache"),
        ],
        body,
    )
        .into_response()
}

/// A SHA-256 in the store's spelling: exactly 64 lowercase hex digits. Anything else never
/// reaches the filesystem.
pub fn valid_sha(s: &str) -> bool {
    s.len() == 64
        && s.bytes()
            .all(|b| b.is_ascii_digit() || (b'a'..=b'f').contains(&b))
}

async fn image(
    State(state): State<AppState>,
    _: AnyUser,
    Path(sha): Path<String>,
) -> Result<Response, AppError> {
    if !valid_sha(&sha) {
        return Err(AppError::NotFound);
    }
    let mime = state
        .store()
        .image_mime(&sha)
        .await?
        .ok_or(AppError::NotFound)?;
    serve(state.data().image_path(&sha), mime).await
}

async fn thumb(
    State(state): State<AppState>,
    _: AnyUser,
    Path(sha): Path<String>,
) -> Result<Response, AppError> {
    if !valid_sha(&sha) {
        return Err(AppError::NotFound);
    }
    if !state.store().has_thumb(&sha).await? {
        return Err(AppError::NotFound);
    }
    let path = state.data().thumb_path(&sha);
    // Thumbnails are JPEG; a tiny source image may have been kept as is: sniff the magic.
    let bytes = match tokio::fs::read(&path).await {
        Ok(b) => b,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Err(AppError::NotFound),
        Err(e) => return Err(anyhow::Error::from(e).into()),
    };
    let mime = if bytes.starts_with(b"\x89PNG") {
        "image/png"
    } else {
        "image/jpeg"
    };
    Ok(image_response(bytes, mime.to_string()))
}

async fn serve(path: std::path::PathBuf, mime: String) -> Result<Response, AppError> {
    match tokio::fs::read(&path).await {
        Ok(bytes) => Ok(image_response(bytes, mime)),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Err(AppError::NotFound),
        Err(e) => Err(anyhow::Error::from(e).into()),
    }
}

fn image_response(bytes: Vec<u8>, mime: String) -> Response {
    (
        [
            (header::CONTENT_TYPE, mime),
            // Content-addressed: the bytes behind a URL never change.
            (
                header::CACHE_CONTROL,
                "private, max-age=31536000, immutable".to_string(),
            ),
        ],
        bytes,
    )
        .into_response()
}

#[cfg(test)]
mod tests {
    use super::valid_sha;

    #[test]
    fn sha_validation() {
        assert!(valid_sha(&"a".repeat(64)));
        assert!(valid_sha(&"0123456789abcdef".repeat(4)));
        assert!(!valid_sha(&"A".repeat(64)));
        assert!(!valid_sha(&"a".repeat(63)));
        assert!(!valid_sha("../../etc/passwd"));
        assert!(!valid_sha(&format!("{}/", "a".repeat(63))));
    }
}
