//! Accounts on the web: login by link or pasted token, session cookies, logout, and the
//! extractors every other handler uses: [`SignedIn`] (any account), the role-typed
//! [`Annotator`], [`Reviewer`] and [`Admin`] (403 for any other role), [`AnyUser`] for images,
//! and the CSRF check ([`SameOrigin`]) on every state-changing form POST.
//!
//! Each extractor takes the account from a session cookie or a bearer token and answers a
//! refusal in the route's own format; both are chosen by its type parameter, a [`Via`]:
//! [`Page`] (cookie; no session: redirect to `/login`; refused: an HTML error page), [`Script`]
//! (cookie; refused: JSON, for the page script's fetches), [`Form`] (cookie; refused: JSON when
//! the script asked for it, else HTML) and [`Api`] (bearer token; 401 or refused: JSON).

use super::error::{AppError, PageError, wants_json};
use super::{AppState, PublicOrigin};
use crate::store::Role;
use crate::store::accounts::{self, Account};
use askama::Template;
use askama_web::WebTemplate;
use axum::extract::{FromRequestParts, Query, State};
use axum::http::request::Parts;
use axum::http::{HeaderMap, StatusCode, header};
use axum::response::{IntoResponse, Redirect, Response};
use axum::routing::{get, post};
use axum::{Form as FormBody, Router};
use serde::Deserialize;
use std::marker::PhantomData;

/// Name of the session cookie.
pub const COOKIE: &str = "ptp_session";

/// Routes of this area.
pub fn router() -> Router<AppState> {
    Router::new()
        .route("/login", get(login_page).post(login_post))
        .route("/login/again", get(signed_in_again))
        .route("/logout", post(logout))
}

fn session_id(headers: &HeaderMap) -> Option<String> {
    headers
        .get_all(header::COOKIE)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .flat_map(|v| v.split(';'))
        .filter_map(|kv| kv.trim().split_once('='))
        .find(|(k, _)| *k == COOKIE)
        .map(|(_, v)| v.to_string())
        .filter(|v| v.len() == 64 && v.bytes().all(|b| b.is_ascii_hexdigit()))
}

fn bearer(headers: &HeaderMap) -> Option<&str> {
    let v = headers.get(header::AUTHORIZATION)?.to_str().ok()?;
    let (scheme, token) = v.split_once(' ')?;
    scheme
        .eq_ignore_ascii_case("bearer")
        .then_some(token.trim())
        .filter(|t| !t.is_empty())
}

/// Where a request's account comes from and how a refusal is answered (see the module docs).
/// By default: the session cookie, and a redirect to `/login` without one.
pub trait Via: Send + Sync + 'static {
    /// The account of the request, `Ok(None)` when it carries no valid credential.
    fn account(
        parts: &Parts,
        state: &AppState,
    ) -> impl Future<Output = Result<Option<Account>, AppError>> + Send {
        async move {
            match session_id(&parts.headers) {
                Some(sid) => Ok(state.store().account_by_session(&sid).await?),
                None => Ok(None),
            }
        }
    }
    /// The answer to a request without a valid credential: a page is sent to `/login`; a
    /// request that asks for JSON gets 401 in the app's error shape (a script cannot follow a
    /// redirect to a login page, and must learn that the session ended).
    fn unauthenticated(parts: &Parts) -> Response {
        if wants_json(&parts.headers) {
            session_ended()
        } else {
            Redirect::to("/login").into_response()
        }
    }
    /// The answer to a refused request (wrong role, or the store failed).
    fn refused(parts: &Parts, e: AppError) -> Response;
}

/// Browser pages: the session cookie; HTML answers.
pub struct Page;
/// The page script's fetches: the session cookie; JSON refusals.
pub struct Script;
/// The step form, posted plainly or by the script: the session cookie; JSON refusals when the
/// request accepts JSON, HTML otherwise.
pub struct Form;
/// The JSON API: `Authorization: Bearer TOKEN`; JSON answers, 401 without a valid token.
pub struct Api;

impl Via for Page {
    fn refused(_: &Parts, e: AppError) -> Response {
        PageError(e).into_response()
    }
}

impl Via for Script {
    fn refused(_: &Parts, e: AppError) -> Response {
        e.into_response()
    }
}

/// 401 for a browser session that is missing, expired or revoked, in the app's error shape.
fn session_ended() -> Response {
    AppError::SessionEnded.into_response()
}

impl Via for Form {
    fn refused(parts: &Parts, e: AppError) -> Response {
        super::error::shaped(e, wants_json(&parts.headers))
    }
}

impl Via for Api {
    async fn account(parts: &Parts, state: &AppState) -> Result<Option<Account>, AppError> {
        match bearer(&parts.headers) {
            Some(token) => Ok(state.store().account_by_token(token).await?),
            None => Ok(None),
        }
    }
    fn unauthenticated(_: &Parts) -> Response {
        AppError::Unauthorized.into_response()
    }
    fn refused(_: &Parts, e: AppError) -> Response {
        e.into_response()
    }
}

async fn extract<V: Via>(
    parts: &Parts,
    state: &AppState,
    allowed: fn(Role) -> bool,
    refusal: &'static str,
) -> Result<Account, Response> {
    let found = V::account(parts, state).await;
    if let Ok(Some(_)) = &found {
        // A valid session or token: its connection keeps its room at the server's cap.
        super::server::mark_trusted(&parts.extensions);
    }
    match found {
        Ok(Some(a)) if allowed(a.role) => Ok(a),
        Ok(Some(_)) => Err(V::refused(parts, AppError::Forbidden(refusal))),
        Ok(None) => Err(V::unauthenticated(parts)),
        Err(e) => Err(V::refused(parts, e)),
    }
}

macro_rules! role_extractor {
    ($(#[$doc:meta])* $name:ident, $allowed:expr, $refusal:literal) => {
        $(#[$doc])*
        pub struct $name<V = Page>(pub Account, PhantomData<V>);

        impl<V> $name<V> {
            /// The account.
            pub fn account(&self) -> &Account {
                &self.0
            }
            /// The account, owned.
            pub fn into_account(self) -> Account {
                self.0
            }
        }

        impl<V: Via> FromRequestParts<AppState> for $name<V> {
            type Rejection = Response;
            async fn from_request_parts(
                parts: &mut Parts,
                state: &AppState,
            ) -> Result<Self, Response> {
                let a = extract::<V>(parts, state, $allowed, $refusal).await?;
                Ok($name(a, PhantomData))
            }
        }
    };
}

role_extractor!(
    /// Any signed-in account.
    SignedIn,
    |_| true,
    "refused"
);
role_extractor!(
    /// An account that labels steps: annotators only (adjudicators and admins see others'
    /// labels, so they never label).
    Annotator,
    Role::labels,
    "only annotator accounts label steps (adjudicator and admin accounts see others' labels)"
);
role_extractor!(
    /// An account that reviews (adjudicators and admins): agreement and adjudication.
    Reviewer,
    Role::reviews,
    "agreement and adjudication are for adjudicator and admin accounts"
);
role_extractor!(
    /// An admin account: progress and calibration.
    Admin,
    Role::is_admin,
    "this page is for admin accounts"
);

/// A session or a bearer token (images are fetched by pages and API clients alike).
pub struct AnyUser(pub Account);

impl FromRequestParts<AppState> for AnyUser {
    type Rejection = AppError;
    async fn from_request_parts(parts: &mut Parts, state: &AppState) -> Result<Self, AppError> {
        let found = if bearer(&parts.headers).is_some() {
            Api::account(parts, state).await?
        } else {
            Page::account(parts, state).await?
        };
        if found.is_some() {
            super::server::mark_trusted(&parts.extensions);
        }
        found.map(AnyUser).ok_or(AppError::Unauthorized)
    }
}

/// CSRF defence for state-changing browser requests, on top of the SameSite=Strict cookie:
/// the `Origin` (or, failing that, `Referer`) must be the app's public origin when it has one
/// (`serve --base-url`: behind a proxy that rewrites Host, the Host is not where browsers are),
/// else name the request's own Host. A request that carries neither is refused too.
pub struct SameOrigin;

fn authority(url: &str) -> Option<&str> {
    let rest = url
        .strip_prefix("http://")
        .or_else(|| url.strip_prefix("https://"))?;
    Some(rest.split(['/', '?', '#']).next().unwrap_or(rest))
}

/// Whether the request's Origin/Referer is `public` (when given) or names its Host.
pub fn same_origin(headers: &HeaderMap, public: Option<&PublicOrigin>) -> bool {
    let source = headers
        .get(header::ORIGIN)
        .or_else(|| headers.get(header::REFERER))
        .and_then(|v| v.to_str().ok());
    if let Some(public) = public {
        return source
            .and_then(|s| PublicOrigin::of_url(s).ok())
            .is_some_and(|o| o == *public);
    }
    let Some(host) = headers.get(header::HOST).and_then(|h| h.to_str().ok()) else {
        return false;
    };
    matches!(source.and_then(authority), Some(a) if a.eq_ignore_ascii_case(host))
}

impl FromRequestParts<AppState> for SameOrigin {
    /// The refusal in the request's shape (a script's JSON or the error page), like every other.
    type Rejection = Response;
    async fn from_request_parts(parts: &mut Parts, state: &AppState) -> Result<Self, Response> {
        if same_origin(&parts.headers, state.config().public_origin.as_ref()) {
            Ok(SameOrigin)
        } else {
            Err(super::error::shaped(
                AppError::Forbidden(
                    "cross-site request refused (Origin does not match this server)",
                ),
                super::error::answers_json(parts.uri.path(), &parts.headers),
            ))
        }
    }
}

/// A `Set-Cookie` value for the session cookie (`Max-Age=0` clears it); `Secure` when the app is
/// served over HTTPS (`serve --base-url https://…`).
fn session_cookie(state: &AppState, value: &str, max_age_s: i64) -> String {
    format!(
        "{COOKIE}={value}; Path=/; HttpOnly; SameSite=Strict; Max-Age={max_age_s}{}",
        if state.secure_cookies() {
            "; Secure"
        } else {
            ""
        }
    )
}

/// Opens a browser session for the token's live account: its session cookie (`Set-Cookie`
/// value), or `None` for an unknown or revoked token.
async fn start_session(state: &AppState, token: &str) -> Result<Option<String>, AppError> {
    Ok(state
        .store()
        .open_session(token)
        .await?
        .map(|(_, sid)| session_cookie(state, &sid, accounts::SESSION_MS / 1000)))
}

/// 401 with the login page and why.
fn bad_token(back: bool) -> Response {
    (
        StatusCode::UNAUTHORIZED,
        LoginPage {
            error: Some("That token is not valid (or has been revoked)."),
            back,
        },
    )
        .into_response()
}

#[derive(Template, WebTemplate)]
#[template(path = "pages/login.html")]
struct LoginPage {
    error: Option<&'static str>,
    /// Opened from a step page whose session ended (`/login?back=1`): after signing in, a page
    /// says to go back to that tab rather than starting a second one on the step.
    back: bool,
}

/// After signing in from a step page whose session ended: go back to that tab.
#[derive(Template, WebTemplate)]
#[template(path = "pages/login_again.html")]
struct SignedInAgain {
    name: String,
}

/// `GET /login/again`.
async fn signed_in_again(user: SignedIn<Page>) -> Response {
    SignedInAgain {
        name: user.into_account().name,
    }
    .into_response()
}

/// The login link's confirm page: whose account the link opens, a button that POSTs it.
#[derive(Template, WebTemplate)]
#[template(path = "pages/login_confirm.html")]
struct LoginConfirm {
    /// The account the token opens.
    name: String,
    /// The token, posted back by the form.
    token: String,
    /// The account this browser is signed in as now, if another one.
    current: Option<String>,
}

#[derive(Deserialize)]
struct TokenQuery {
    token: Option<String>,
    back: Option<String>,
}

/// `GET /login` shows the paste-a-token form; `GET /login?token=...` (the login link) shows
/// whose account the link opens and a button: the session starts only with that form's
/// same-origin `POST /login`, so a link (or an image, or a colleague's page) can never switch a
/// browser into another account, and no GET creates a session. The confirm page is never
/// cached.
async fn login_page(
    State(state): State<AppState>,
    headers: HeaderMap,
    Query(q): Query<TokenQuery>,
) -> Result<Response, PageError> {
    let Some(token) = q
        .token
        .map(|t| t.trim().to_string())
        .filter(|t| !t.is_empty())
    else {
        return Ok(LoginPage {
            error: None,
            back: super::truthy(q.back.as_deref()),
        }
        .into_response());
    };
    let Some(account) = state.store().account_by_token(&token).await? else {
        return Ok(bad_token(false));
    };
    let current = match session_id(&headers) {
        Some(sid) => state.store().account_by_session(&sid).await?,
        None => None,
    }
    .map(|a| a.name)
    .filter(|n| *n != account.name);
    Ok((
        [(header::CACHE_CONTROL, "no-store")],
        LoginConfirm {
            name: account.name,
            token,
            current,
        },
    )
        .into_response())
}

#[derive(Deserialize)]
struct TokenForm {
    token: String,
    /// `back`: signed in from a step page whose session ended (see [`LoginPage::back`]).
    #[serde(default)]
    then: Option<String>,
}

/// `POST /login` with a pasted token: sets the cookie and redirects to `/` (to
/// `/login/again` when signing in again for a step page's tab).
async fn login_post(
    _: SameOrigin,
    State(state): State<AppState>,
    FormBody(f): FormBody<TokenForm>,
) -> Result<Response, PageError> {
    // A pasted login link works as well as a bare token.
    let raw = f.token.trim();
    let token = raw
        .split_once("token=")
        .map(|(_, t)| t.split('&').next().unwrap_or(t))
        .unwrap_or(raw);
    let back = f.then.as_deref() == Some("back");
    match start_session(&state, token).await? {
        Some(cookie) => Ok((
            [(header::SET_COOKIE, cookie)],
            Redirect::to(if back { "/login/again" } else { "/" }),
        )
            .into_response()),
        None => Ok(bad_token(back)),
    }
}

/// `POST /logout`: ends the session and clears the cookie.
async fn logout(
    _: SameOrigin,
    State(state): State<AppState>,
    headers: HeaderMap,
) -> Result<Response, PageError> {
    if let Some(sid) = session_id(&headers) {
        state.store().close_session(&sid).await?;
    }
    Ok((
        [(header::SET_COOKIE, session_cookie(&state, "", 0))],
        Redirect::to("/login"),
    )
        .into_response())
}

#[cfg(test)]
mod tests {
    use super::*;
    use axum::http::HeaderValue;

    fn headers(pairs: &[(header::HeaderName, &str)]) -> HeaderMap {
        let mut h = HeaderMap::new();
        for (k, v) in pairs {
            h.append(k.clone(), HeaderValue::from_str(v).unwrap());
        }
        h
    }

    #[test]
    fn origin_check() {
        let host = (header::HOST, "127.0.0.1:8080");
        let same = |h: &[(header::HeaderName, &str)]| same_origin(&headers(h), None);
        assert!(same(&[
            host.clone(),
            (header::ORIGIN, "http://127.0.0.1:8080")
        ]));
        assert!(same(&[
            host.clone(),
            (header::REFERER, "http://127.0.0.1:8080/steps/3")
        ]));
        assert!(!same(&[
            host.clone(),
            (header::ORIGIN, "http://evil.example")
        ]));
        assert!(!same(&[
            host.clone(),
            (header::ORIGIN, "http://127.0.0.1:8080.evil.example")
        ]));
        assert!(!same(&[host.clone(), (header::ORIGIN, "null")]));
        assert!(!same(std::slice::from_ref(&host)));
        // With a public origin (behind a proxy), only it counts: not the Host.
        let public = PublicOrigin::of_url("https://calib.example.org").unwrap();
        let behind = |h: &[(header::HeaderName, &str)]| same_origin(&headers(h), Some(&public));
        assert!(behind(&[
            host.clone(),
            (header::ORIGIN, "https://calib.example.org")
        ]));
        assert!(behind(&[
            host.clone(),
            (header::REFERER, "https://calib.example.org/steps/3")
        ]));
        assert!(!behind(&[
            host.clone(),
            (header::ORIGIN, "http://127.0.0.1:8080")
        ]));
        assert!(!behind(&[
            host.clone(),
            (header::ORIGIN, "http://calib.example.org")
        ]));
        assert!(!behind(&[host]));
    }

    #[test]
    fn cookie_and_bearer_parsing() {
        let sid = "a".repeat(64);
        let h = headers(&[(header::COOKIE, &format!("x=1; {COOKIE}={sid}; y=2"))]);
        assert_eq!(session_id(&h).as_deref(), Some(sid.as_str()));
        let h = headers(&[(header::COOKIE, &format!("{COOKIE}=short"))]);
        assert_eq!(session_id(&h), None);
        let h = headers(&[(header::AUTHORIZATION, "Bearer abc")]);
        assert_eq!(bearer(&h), Some("abc"));
        let h = headers(&[(header::AUTHORIZATION, "Basic abc")]);
        assert_eq!(bearer(&h), None);
    }
}
