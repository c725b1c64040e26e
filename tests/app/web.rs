//! Handler tests driving `web::router` with `oneshot`: auth, roles, blindness, the queue, the
//! label API, CSRF, images, limits and errors.

use crate::helpers::{TestData, fresh_data, signed_in, unlabelled_store};
use axum::Router;
use axum::body::Body;
use axum::http::{Request, StatusCode, header};
use ptp_calib::calib::ecdf::Ecdf;
use ptp_calib::store::Role;
use ptp_calib::store::synth::{SynthSpec, generate};
use ptp_calib::web::{self, AppState, WebConfig};
use serde_json::{Value, json};
use sha2::{Digest, Sha256};
use tower::ServiceExt;

pub struct App {
    pub t: TestData,
    pub router: Router,
}

pub struct User {
    pub id: i64,
    pub token: String,
    pub cookie: String,
}

/// The app's state over a test store, `per_step` annotators per step.
pub fn state(t: &TestData, per_step: u32) -> AppState {
    AppState::new(t.store.clone(), WebConfig::per_step(per_step))
}

/// A store of `steps` synthetic steps with 3 frontiers each and no labels.
pub async fn app_with(steps: u32, per_step: u32, ecdf: Option<Ecdf>) -> App {
    let t = unlabelled_store(steps, 3, 3).await;
    let router = web::router(AppState::new(
        t.store.clone(),
        WebConfig {
            per_step,
            ecdf,
            ..WebConfig::default()
        },
    ));
    App { t, router }
}

impl App {
    pub async fn user(&self, name: &str, role: Role) -> User {
        let (id, token, cookie) = signed_in(&self.t.store, name, role).await;
        User { id, token, cookie }
    }

    /// The login link's confirm button: `POST /login` with the token, from this server's page.
    pub async fn confirm_login(&self, token: &str) -> (StatusCode, axum::http::HeaderMap, String) {
        self.send(
            Request::post("/login")
                .header(header::HOST, "127.0.0.1:8080")
                .header(header::ORIGIN, "http://127.0.0.1:8080")
                .header(header::CONTENT_TYPE, "application/x-www-form-urlencoded")
                .body(Body::from(format!("token={token}")))
                .unwrap(),
        )
        .await
    }

    /// `GET /login?token=TOKEN`, as a login link opens it.
    pub async fn open_login_link(
        &self,
        token: &str,
    ) -> (StatusCode, axum::http::HeaderMap, String) {
        self.send(
            Request::get(format!("/login?token={token}"))
                .body(Body::empty())
                .unwrap(),
        )
        .await
    }

    pub async fn send(&self, req: Request<Body>) -> (StatusCode, axum::http::HeaderMap, String) {
        let r = self.router.clone().oneshot(req).await.unwrap();
        let status = r.status();
        let headers = r.headers().clone();
        let body = axum::body::to_bytes(r.into_body(), usize::MAX)
            .await
            .unwrap();
        (status, headers, String::from_utf8_lossy(&body).into_owned())
    }

    pub async fn page(&self, path: &str, u: &User) -> (StatusCode, String) {
        let (s, h, b) = self
            .send(
                Request::get(path)
                    .header(header::COOKIE, &u.cookie)
                    .body(Body::empty())
                    .unwrap(),
            )
            .await;
        let body = if s.is_redirection() {
            h[header::LOCATION].to_str().unwrap().to_string()
        } else {
            b
        };
        (s, body)
    }

    pub async fn api(
        &self,
        method: &str,
        path: &str,
        u: &User,
        body: Option<Value>,
    ) -> (StatusCode, Value) {
        let mut req = Request::builder()
            .method(method)
            .uri(path)
            .header(header::AUTHORIZATION, format!("Bearer {}", u.token));
        let body = match body {
            Some(v) => {
                req = req.header(header::CONTENT_TYPE, "application/json");
                Body::from(v.to_string())
            }
            None => Body::empty(),
        };
        let (s, _, b) = self.send(req.body(body).unwrap()).await;
        (s, serde_json::from_str(&b).unwrap_or(Value::String(b)))
    }

    pub async fn next(&self, u: &User) -> Option<i64> {
        let (s, v) = self.api("GET", "/api/next", u, None).await;
        assert_eq!(s, StatusCode::OK, "{v}");
        v["step_id"].as_i64()
    }

    pub async fn put(
        &self,
        u: &User,
        step: i64,
        bad: &[&str],
        flag: Option<&str>,
    ) -> (StatusCode, Value) {
        self.api(
            "PUT",
            &format!("/api/steps/{step}/labels"),
            u,
            Some(json!({"bad": bad, "flag": flag})),
        )
        .await
    }

    /// A same-origin form POST from the browser session.
    pub async fn form(
        &self,
        path: &str,
        u: &User,
        body: &str,
        origin: Option<&str>,
    ) -> (StatusCode, axum::http::HeaderMap, String) {
        let mut req = Request::post(path)
            .header(header::HOST, "127.0.0.1:8080")
            .header(header::COOKIE, &u.cookie)
            .header(header::CONTENT_TYPE, "application/x-www-form-urlencoded");
        if let Some(o) = origin {
            req = req.header(header::ORIGIN, o);
        }
        self.send(req.body(Body::from(body.to_string())).unwrap())
            .await
    }

    /// A form POST as the step page's script sends it (same origin, answered as JSON).
    pub async fn script_form(
        &self,
        path: &str,
        u: &User,
        body: &str,
    ) -> (StatusCode, axum::http::HeaderMap, String) {
        self.send(
            Request::post(path)
                .header(header::HOST, "127.0.0.1:8080")
                .header(header::ORIGIN, "http://127.0.0.1:8080")
                .header(header::COOKIE, &u.cookie)
                .header(header::ACCEPT, "application/json")
                .header(header::CONTENT_TYPE, "application/x-www-form-urlencoded")
                .body(Body::from(body.to_string()))
                .unwrap(),
        )
        .await
    }

    pub async fn count(&self, sql: &'static str) -> i64 {
        self.t.store.raw_scalar(sql, ()).await.unwrap()
    }
}

const ORIGIN: Option<&str> = Some("http://127.0.0.1:8080");

/// The `name=value` pair of a response's `Set-Cookie` (what a browser sends back).
fn cookie_pair(h: &axum::http::HeaderMap) -> String {
    let set = h[header::SET_COOKIE].to_str().unwrap();
    set.split(';').next().unwrap().to_string()
}

#[tokio::test]
async fn pages_without_session_redirect_to_login() {
    let app = app_with(2, 2, None).await;
    for path in ["/", "/steps/1", "/mine", "/progress"] {
        let (s, h, _) = app
            .send(Request::get(path).body(Body::empty()).unwrap())
            .await;
        assert!(s.is_redirection(), "{path}: {s}");
        assert_eq!(h[header::LOCATION], "/login", "{path}");
    }
    // A made-up session cookie is no session.
    let (s, h, _) = app
        .send(
            Request::get("/")
                .header(
                    header::COOKIE,
                    format!("{}={}", web::auth::COOKIE, "ab".repeat(32)),
                )
                .body(Body::empty())
                .unwrap(),
        )
        .await;
    assert!(s.is_redirection());
    assert_eq!(h[header::LOCATION], "/login");
    let (s, _, body) = app
        .send(Request::get("/login").body(Body::empty()).unwrap())
        .await;
    assert_eq!(s, StatusCode::OK);
    assert!(body.contains("name=\"token\""));
}

#[tokio::test]
async fn api_without_valid_token_is_401_json() {
    let app = app_with(2, 2, None).await;
    let sha = "a".repeat(64);
    for (method, path) in [
        ("GET", "/api/next".to_string()),
        ("GET", "/api/steps/1".to_string()),
        ("PUT", "/api/steps/1/labels".to_string()),
        ("GET", "/api/progress".to_string()),
        ("POST", "/api/prune?alpha=0.1".to_string()),
        ("GET", format!("/images/{sha}")),
        ("GET", format!("/thumbs/{sha}")),
    ] {
        for auth in [None, Some("Bearer nope"), Some("Basic abc")] {
            let mut req = Request::builder().method(method).uri(&path);
            if let Some(a) = auth {
                req = req.header(header::AUTHORIZATION, a);
            }
            let (s, h, b) = app.send(req.body(Body::from("{}")).unwrap()).await;
            assert_eq!(s, StatusCode::UNAUTHORIZED, "{method} {path} {auth:?}");
            assert!(h[header::CONTENT_TYPE].to_str().unwrap().contains("json"));
            let v: Value = serde_json::from_str(&b).unwrap();
            assert!(v["error"].as_str().unwrap().contains("token"));
        }
    }
}

#[tokio::test]
async fn wrong_role_is_403() {
    let app = app_with(2, 2, None).await;
    let ana = app.user("ana", Role::Annotator).await;
    let admin = app.user("root", Role::Admin).await;
    assert_eq!(app.page("/progress", &ana).await.0, StatusCode::FORBIDDEN);
    assert_eq!(app.page("/progress", &admin).await.0, StatusCode::OK);
    assert_eq!(app.page("/steps/1", &admin).await.0, StatusCode::FORBIDDEN);
    assert_eq!(app.page("/mine", &admin).await.0, StatusCode::FORBIDDEN);
    let (s, _) = app.page("/", &admin).await;
    assert!(s.is_redirection());
    assert_eq!(
        app.api("GET", "/api/next", &admin, None).await.0,
        StatusCode::FORBIDDEN
    );
    assert_eq!(
        app.api("GET", "/api/steps/1", &admin, None).await.0,
        StatusCode::FORBIDDEN
    );
    assert_eq!(app.put(&admin, 1, &[], None).await.0, StatusCode::FORBIDDEN);
    // Progress counts are for everyone with a token.
    assert_eq!(
        app.api("GET", "/api/progress", &admin, None).await.0,
        StatusCode::OK
    );
}

/// The roles that see others' labels (adjudicator, admin) never label, on the API
/// and on the pages alike (403), and their `/` leads to their own pages, not to a step.
#[tokio::test]
async fn accounts_that_see_labels_cannot_label() {
    let app = app_with(2, 2, None).await;
    for (name, role, home) in [
        ("judge", Role::Adjudicator, "/adjudicate"),
        ("root", Role::Admin, "/progress"),
    ] {
        let u = app.user(name, role).await;
        for (method, path) in [("GET", "/api/next"), ("GET", "/api/steps/1")] {
            let (s, v) = app.api(method, path, &u, None).await;
            assert_eq!(s, StatusCode::FORBIDDEN, "{name}: {method} {path}");
            assert!(
                v["error"].as_str().unwrap().contains("only annotator"),
                "{v}"
            );
        }
        assert_eq!(app.put(&u, 1, &["A"], None).await.0, StatusCode::FORBIDDEN);
        for path in ["/steps/1", "/mine", "/steps/1/prefetch"] {
            assert_eq!(
                app.page(path, &u).await.0,
                StatusCode::FORBIDDEN,
                "{name}: {path}"
            );
        }
        let form = Request::post("/steps/1")
            .header(header::COOKIE, &u.cookie)
            .header(header::HOST, "localhost")
            .header(header::ORIGIN, "http://localhost")
            .header(header::CONTENT_TYPE, "application/x-www-form-urlencoded")
            .body(Body::from("bad=A&then=next"))
            .unwrap();
        assert_eq!(
            app.send(form).await.0,
            StatusCode::FORBIDDEN,
            "{name}: form post"
        );
        let (s, loc) = app.page("/", &u).await;
        assert!(s.is_redirection(), "{name}: {s}");
        assert_eq!(loc, home, "{name}");
    }
    let labels: i64 = app
        .t
        .store
        .raw_scalar("SELECT COUNT(*) FROM labels", ())
        .await
        .unwrap();
    assert_eq!(labels, 0, "no label was written by a reviewing account");
    let leases: i64 = app
        .t
        .store
        .raw_scalar("SELECT COUNT(*) FROM step_leases", ())
        .await
        .unwrap();
    assert_eq!(leases, 0, "no step was reserved for a reviewing account");
}

#[tokio::test]
async fn login_link_sets_a_strict_httponly_cookie_storing_only_a_hash() {
    let app = app_with(2, 2, None).await;
    let token = app
        .t
        .store
        .create_account("ana", Role::Annotator)
        .await
        .unwrap();
    // The link shows whose account it opens and a button; it starts no session (a GET
    // could be a colleague's link, an image or a prefetch).
    for _ in 0..3 {
        let (s, h, body) = app.open_login_link(&token).await;
        assert_eq!(s, StatusCode::OK);
        assert!(h.get(header::SET_COOKIE).is_none(), "a GET set a cookie");
        assert_eq!(h[header::CACHE_CONTROL], "no-store");
        assert!(body.contains("Sign in as ana"), "{body}");
        assert!(body.contains("method=\"post\" action=\"/login\""), "{body}");
        assert!(body.contains(&format!("value=\"{token}\"")), "{body}");
    }
    let sessions: i64 = app
        .t
        .store
        .raw_scalar("SELECT COUNT(*) FROM sessions", ())
        .await
        .unwrap();
    assert_eq!(sessions, 0, "no GET creates a session");
    // Its button posts the token from this server's page: now the session starts.
    let (s, h, _) = app.confirm_login(&token).await;
    assert_eq!(s, StatusCode::SEE_OTHER);
    assert_eq!(h[header::LOCATION], "/");
    let cookie = h[header::SET_COOKIE].to_str().unwrap().to_string();
    assert!(cookie.contains("HttpOnly"), "{cookie}");
    assert!(cookie.contains("SameSite=Strict"), "{cookie}");
    assert!(!cookie.contains("Secure"), "plain HTTP: {cookie}");
    let pair = cookie_pair(&h);
    let sid = pair.split_once('=').unwrap().1.to_string();
    let stored: Vec<String> = app
        .t
        .store
        .raw_column("SELECT id_sha256 FROM sessions", ())
        .await
        .unwrap();
    assert_eq!(stored, vec![hex::encode(Sha256::digest(sid.as_bytes()))]);
    let tokens: Vec<String> = app
        .t
        .store
        .raw_column("SELECT token_sha256 FROM annotators", ())
        .await
        .unwrap();
    assert!(!tokens.contains(&token));
    // The cookie opens the app: `/` sends the annotator to a step.
    let (s, h, _) = app
        .send(
            Request::get("/")
                .header(header::COOKIE, &pair)
                .body(Body::empty())
                .unwrap(),
        )
        .await;
    assert!(s.is_redirection());
    assert!(h[header::LOCATION].to_str().unwrap().starts_with("/steps/"));
    // A wrong token does not log in.
    let (s, h, _) = app
        .send(
            Request::get("/login?token=wrong")
                .body(Body::empty())
                .unwrap(),
        )
        .await;
    assert_eq!(s, StatusCode::UNAUTHORIZED);
    assert!(h.get(header::SET_COOKIE).is_none());
}

#[tokio::test]
async fn pasted_token_login_needs_same_origin_and_logout_ends_the_session() {
    let app = app_with(2, 2, None).await;
    let token = app
        .t
        .store
        .create_account("ana", Role::Annotator)
        .await
        .unwrap();
    let post = |origin: Option<&'static str>, body: String| {
        let mut r = Request::post("/login")
            .header(header::HOST, "127.0.0.1:8080")
            .header(header::CONTENT_TYPE, "application/x-www-form-urlencoded");
        if let Some(o) = origin {
            r = r.header(header::ORIGIN, o);
        }
        r.body(Body::from(body)).unwrap()
    };
    let (s, _, _) = app
        .send(post(Some("http://evil.example"), format!("token={token}")))
        .await;
    assert_eq!(s, StatusCode::FORBIDDEN);
    let (s, _, _) = app.send(post(None, format!("token={token}"))).await;
    assert_eq!(s, StatusCode::FORBIDDEN);
    let (s, h, _) = app.send(post(ORIGIN, format!("token={token}"))).await;
    assert!(s.is_redirection());
    assert_eq!(h[header::LOCATION], "/");
    let cookie = cookie_pair(&h);
    // A whole pasted link works too.
    let (s, _, _) = app
        .send(post(
            ORIGIN,
            format!("token=http%3A%2F%2Fx%2Flogin%3Ftoken%3D{token}"),
        ))
        .await;
    assert!(s.is_redirection());
    let user = User {
        id: 0,
        token: token.clone(),
        cookie,
    };
    assert!(app.page("/", &user).await.0.is_redirection());
    assert!(app.page("/", &user).await.1.starts_with("/steps/"));
    // Logout needs same origin too, then the cookie is dead.
    let (s, _, _) = app.form("/logout", &user, "", None).await;
    assert_eq!(s, StatusCode::FORBIDDEN);
    let (s, h, _) = app.form("/logout", &user, "", ORIGIN).await;
    assert!(s.is_redirection());
    assert!(
        h[header::SET_COOKIE]
            .to_str()
            .unwrap()
            .contains("Max-Age=0")
    );
    assert_eq!(app.page("/", &user).await.1, "/login");
}

#[tokio::test]
async fn revoked_token_and_sessions_stop_at_once() {
    let app = app_with(2, 2, None).await;
    let ana = app.user("ana", Role::Annotator).await;
    assert!(app.next(&ana).await.is_some());
    assert_eq!(app.page("/mine", &ana).await.0, StatusCode::OK);
    app.t.store.revoke_account("ana").await.unwrap();
    assert_eq!(
        app.api("GET", "/api/next", &ana, None).await.0,
        StatusCode::UNAUTHORIZED
    );
    assert_eq!(app.page("/mine", &ana).await.1, "/login");
    // Its lease was released: another annotator is not blocked by it.
    assert_eq!(app.count("SELECT count(*) FROM step_leases").await, 0);
}

/// Every way a number might be printed.
fn spellings(x: f64) -> Vec<String> {
    let mut v = vec![format!("{x}")];
    for d in 2..=6 {
        v.push(format!("{x:.d$}"));
    }
    v
}

#[tokio::test]
async fn step_page_and_api_are_blind() {
    let app = app_with(3, 2, None).await;
    let ana = app.user("ana", Role::Annotator).await;
    let ben = app.user("ben", Role::Annotator).await;
    // Distinctive values that must never reach an annotator.
    app.t
        .store
        .raw_execute(
            "UPDATE frontiers SET logit = 7.654321 + position, distance_m = 4.321987 + position",
            (),
        )
        .await
        .unwrap();
    app.t
        .store
        .raw_execute(
            "UPDATE frontiers SET score = 0.4567891 + position * 0.1",
            (),
        )
        .await
        .unwrap();
    app.t
        .store
        .raw_execute("UPDATE episodes SET answer = 'ANSWER-zebra-cupboard'", ())
        .await
        .unwrap();
    let step = app.next(&ben).await.unwrap();
    let (s, _) = app
        .put(&ben, step, &["A", "C"], Some("ben-flag-reason"))
        .await;
    assert_eq!(s, StatusCode::OK);
    assert_eq!(
        app.next(&ana).await,
        Some(step),
        "ana is the second annotator"
    );

    let (s, html) = app.page(&format!("/steps/{step}"), &ana).await;
    assert_eq!(s, StatusCode::OK);
    let (s, api) = app
        .api("GET", &format!("/api/steps/{step}"), &ana, None)
        .await;
    assert_eq!(s, StatusCode::OK);
    let api_text = api.to_string();
    let frontiers: Vec<(f64, f64, f64)> = app
        .t
        .store
        .raw_rows(
            "SELECT logit, score, distance_m FROM frontiers WHERE step_id = ?",
            (step,),
        )
        .await
        .unwrap();
    for text in [&html, &api_text] {
        for (z, sc, d) in &frontiers {
            for x in [*z, *sc, *d] {
                for sp in spellings(x) {
                    assert!(!text.contains(&sp), "leaks {sp}");
                }
            }
        }
        for secret in [
            "ANSWER-zebra-cupboard",
            "ben-flag-reason",
            "ben",
            "logit",
            "score",
            "distance",
        ] {
            assert!(!text.contains(secret), "leaks {secret}");
        }
        assert!(
            !text.contains("checked"),
            "ben's labels must not show as ana's"
        );
    }
    // Cards in letter (position) order.
    let order: Vec<&str> = html
        .match_indices("data-letter=\"")
        .map(|(i, m)| &html[i + m.len()..i + m.len() + 1])
        .collect();
    assert_eq!(order, ["A", "B", "C"]);
    // The API shape of docs/src/formats/http-api.md, with ana's own (empty) labels.
    let keys: Vec<&str> = api
        .as_object()
        .unwrap()
        .keys()
        .map(String::as_str)
        .collect();
    let mut want = vec![
        "category",
        "episode_id",
        "flag",
        "frontiers",
        "labels",
        "map_url",
        "note",
        "question",
        "step",
        "step_id",
        "step_unsure",
        "unsure",
    ];
    want.sort();
    let mut keys = keys;
    keys.sort();
    assert_eq!(keys, want);
    assert_eq!(api["labels"], json!({}));
    assert_eq!(api["flag"], Value::Null);
    assert_eq!(api["unsure"], json!([]));
    assert_eq!(
        (&api["step_unsure"], &api["note"]),
        (&json!(false), &Value::Null)
    );
    assert_eq!(api["frontiers"][0]["id"], "A");
    assert!(
        api["frontiers"][0]["image_url"]
            .as_str()
            .unwrap()
            .starts_with("/images/")
    );
    assert!(
        api["frontiers"][0]["thumb_url"]
            .as_str()
            .unwrap()
            .starts_with("/thumbs/")
    );
    for f in api["frontiers"].as_array().unwrap() {
        assert_eq!(f.as_object().unwrap().len(), 3);
    }
    // Ben sees his own labels.
    let (_, v) = app
        .api("GET", &format!("/api/steps/{step}"), &ben, None)
        .await;
    assert_eq!(v["labels"], json!({"A": "bad", "B": "not_bad", "C": "bad"}));
    assert_eq!(v["flag"], "ben-flag-reason");
    let (_, html) = app.page(&format!("/steps/{step}"), &ben).await;
    assert_eq!(html.matches(" checked").count(), 2);
}

/// What an annotator can reach about `step`: the step page, its API answer, `/api/next` and
/// `/mine`.
async fn annotator_views(app: &App, u: &User, step: i64) -> Vec<String> {
    let mut out = Vec::new();
    for path in [format!("/steps/{step}"), "/mine".to_string()] {
        let (s, body) = app.page(&path, u).await;
        assert_eq!(s, StatusCode::OK, "{path}");
        out.push(body);
    }
    for path in [format!("/api/steps/{step}"), "/api/next".to_string()] {
        let (s, v) = app.api("GET", &path, u, None).await;
        assert_eq!(s, StatusCode::OK, "{path}");
        out.push(v.to_string());
    }
    out
}

#[tokio::test]
async fn the_agents_choice_and_frontier_keys_never_reach_an_annotator() {
    let app = app_with(3, 2, None).await;
    let ana = app.user("ana", Role::Annotator).await;
    let step = app.next(&ana).await.unwrap();
    let set_identity = |chosen: &'static str, key: &'static str| {
        let store = app.t.store.clone();
        async move {
            store
                .raw_execute("UPDATE steps SET chosen_logged = 1, chosen = ?", (chosen,))
                .await
                .unwrap();
            store
                .raw_execute(
                    "UPDATE frontiers SET key_json = json_quote(? || '-' || position)",
                    (key,),
                )
                .await
                .unwrap();
        }
    };
    set_identity("B", "KEY-walrus").await;
    let first = annotator_views(&app, &ana, step).await;
    for text in &first {
        for secret in ["KEY-walrus", "chosen", "key_json"] {
            assert!(!text.contains(secret), "leaks {secret}: {text}");
        }
    }
    // On values: another pick and other keys change nothing an annotator receives.
    set_identity("C", "KEY-narwhal").await;
    assert_eq!(annotator_views(&app, &ana, step).await, first);
    app.t
        .store
        .raw_execute("UPDATE steps SET chosen_logged = 1, chosen = NULL", ())
        .await
        .unwrap();
    assert_eq!(annotator_views(&app, &ana, step).await, first);
}

#[tokio::test]
async fn question_with_script_renders_as_text() {
    let app = app_with(1, 2, None).await;
    app.t.store.raw_execute("UPDATE episodes SET question = '<script>alert(1)</script> where?', category = '<b>x</b>'", ())
    .await
    .unwrap();
    let ana = app.user("ana", Role::Annotator).await;
    assert_eq!(app.next(&ana).await, Some(1));
    let (s, html) = app.page("/steps/1", &ana).await;
    assert_eq!(s, StatusCode::OK);
    assert!(!html.contains("<script>alert(1)"));
    assert!(
        html.contains("&lt;script&gt;alert(1)&lt;/script&gt; where?")
            || html.contains("&#60;script&#62;alert(1)&#60;/script&#62; where?"),
        "{html}"
    );
    assert!(!html.contains("<b>x</b>"));
}

#[tokio::test]
async fn queue_fills_started_steps_first_and_never_over_per_step() {
    let app = app_with(4, 2, None).await;
    let ana = app.user("ana", Role::Annotator).await;
    let ben = app.user("ben", Role::Annotator).await;
    let carl = app.user("carl", Role::Annotator).await;
    let s1 = app.next(&ana).await.unwrap();
    assert_eq!(app.next(&ana).await, Some(s1), "same lease again on reload");
    assert_eq!(
        app.next(&ben).await,
        Some(s1),
        "second annotator joins the started step"
    );
    let s2 = app.next(&carl).await.unwrap();
    assert_ne!(
        s2, s1,
        "a third annotator is not given a step with both slots taken"
    );
    // Carl cannot open or write s1.
    assert_eq!(
        app.page(&format!("/steps/{s1}"), &carl).await.0,
        StatusCode::CONFLICT
    );
    assert_eq!(
        app.api("GET", &format!("/api/steps/{s1}"), &carl, None)
            .await
            .0,
        StatusCode::CONFLICT
    );
    let (s, v) = app.put(&carl, s1, &[], None).await;
    assert_eq!(s, StatusCode::CONFLICT, "{v}");
    // Ana and Ben finish s1; carl still cannot write it.
    assert_eq!(app.put(&ana, s1, &["A"], None).await.0, StatusCode::OK);
    assert_eq!(app.put(&ben, s1, &[], None).await.0, StatusCode::OK);
    assert_eq!(app.put(&carl, s1, &[], None).await.0, StatusCode::CONFLICT);
    // Ana goes on to the step Carl started (half taken) before an untouched one.
    assert_eq!(app.next(&ana).await, Some(s2));
    // Half-labelled beats untouched: Carl finished s2 alone, Ben gets s2 after ana releases it.
    assert_eq!(app.put(&carl, s2, &["B"], None).await.0, StatusCode::OK);
    app.t
        .store
        .raw_execute("DELETE FROM step_leases", ())
        .await
        .unwrap();
    assert_eq!(app.next(&ben).await, Some(s2));
    // An expired lease frees its slot.
    let s3 = app.next(&carl).await.unwrap();
    assert!(s3 != s1 && s3 != s2);
    app.t
        .store
        .raw_execute(
            "UPDATE step_leases SET expires_at_ms = 0 WHERE annotator_id = ?",
            (carl.id,),
        )
        .await
        .unwrap();
    assert_eq!(app.put(&ben, s2, &[], None).await.0, StatusCode::OK);
    let dave = app.user("dave", Role::Annotator).await;
    let erin = app.user("erin", Role::Annotator).await;
    assert_eq!(app.next(&dave).await, Some(s3));
    assert_eq!(
        app.next(&erin).await,
        Some(s3),
        "carl's expired lease no longer holds a slot"
    );
    assert_eq!(app.put(&carl, s3, &[], None).await.0, StatusCode::CONFLICT);
    // Nothing left once every step has its annotators.
    let mut guard = 0;
    for u in [&ana, &ben, &carl, &dave, &erin] {
        while let Some(s) = app.next(u).await {
            assert_eq!(app.put(u, s, &[], None).await.0, StatusCode::OK);
            guard += 1;
            assert!(guard < 50);
        }
    }
    let over = app
        .count("SELECT count(*) FROM (SELECT f.step_id FROM labels l JOIN frontiers f ON f.id = l.frontier_id GROUP BY f.step_id HAVING count(DISTINCT l.annotator_id) > 2)")
        .await;
    assert_eq!(over, 0);
    // The overall fill is a reviewer's or an admin's to see (an annotator gets her own counts).
    let root = app.user("root", Role::Admin).await;
    let (_, v) = app.api("GET", "/api/progress", &root, None).await;
    assert_eq!(v["overall"]["steps"], 4);
    assert_eq!(v["overall"]["steps_done"], 4);
    assert_eq!(v["overall"]["steps_untouched"], 0);
    let (s, html) = app.page("/", &ana).await;
    assert_eq!(s, StatusCode::OK);
    assert!(html.contains("nothing-left"));
}

#[tokio::test]
async fn put_labels_is_idempotent_and_records_history_of_changes_only() {
    let app = app_with(2, 2, None).await;
    let ana = app.user("ana", Role::Annotator).await;
    let s = app.next(&ana).await.unwrap();
    let (st, v) = app.put(&ana, s, &["B"], None).await;
    assert_eq!(st, StatusCode::OK);
    assert_eq!(
        v["labels"],
        json!({"A": "not_bad", "B": "bad", "C": "not_bad"})
    );
    assert_eq!(app.count("SELECT count(*) FROM label_history").await, 3);
    for _ in 0..3 {
        assert_eq!(app.put(&ana, s, &["B"], None).await.0, StatusCode::OK);
    }
    assert_eq!(app.count("SELECT count(*) FROM labels").await, 3);
    assert_eq!(
        app.count("SELECT count(*) FROM label_history").await,
        3,
        "no history for no change"
    );
    let (_, v) = app.put(&ana, s, &["B", "C"], Some("broken images")).await;
    assert_eq!(v["changed"], 1);
    let rows: Vec<(Option<String>, String, String)> = app
        .t
        .store
        .raw_rows(
            "SELECT old_label, new_label, source FROM label_history ORDER BY id DESC LIMIT 1",
            (),
        )
        .await
        .unwrap();
    assert_eq!(
        rows,
        vec![(Some("not_bad".into()), "bad".into(), "api".into())]
    );
    assert_eq!(
        app.count("SELECT count(*) FROM flags WHERE reason = 'broken images'")
            .await,
        1
    );
    // Clearing the flag.
    app.put(&ana, s, &["B", "C"], None).await;
    assert_eq!(app.count("SELECT count(*) FROM flags").await, 0);
    // step_work records opening and saving.
    assert_eq!(
        app.count("SELECT count(*) FROM step_work WHERE first_saved_at_ms IS NOT NULL AND seconds_spent >= 0").await,
        1
    );
    // Bad input.
    let (st, v) = app.put(&ana, s, &["Z"], None).await;
    assert_eq!(st, StatusCode::UNPROCESSABLE_ENTITY);
    assert_eq!(v["field"], "bad");
    let (st, _) = app
        .api(
            "PUT",
            &format!("/api/steps/{s}/labels"),
            &ana,
            Some(json!({"bad": "A"})),
        )
        .await;
    assert_eq!(st, StatusCode::UNPROCESSABLE_ENTITY);
    let (st, _) = app
        .api(
            "PUT",
            &format!("/api/steps/{s}/labels"),
            &ana,
            Some(json!({"bad": [], "annotator": "ben"})),
        )
        .await;
    assert_eq!(
        st,
        StatusCode::UNPROCESSABLE_ENTITY,
        "no writing on another's behalf"
    );
    assert_eq!(app.put(&ana, 999, &[], None).await.0, StatusCode::NOT_FOUND);
    // Still exactly as last saved.
    let (_, v) = app.api("GET", &format!("/api/steps/{s}"), &ana, None).await;
    assert_eq!(v["labels"], json!({"A": "not_bad", "B": "bad", "C": "bad"}));
}

#[tokio::test]
async fn request_body_limit() {
    let app = app_with(1, 2, None).await;
    let ana = app.user("ana", Role::Annotator).await;
    let big = format!("{{\"bad\": [], \"flag\": \"{}\"}}", "x".repeat(2 << 20));
    let (s, _, _) = app
        .send(
            Request::put("/api/steps/1/labels")
                .header(header::AUTHORIZATION, format!("Bearer {}", ana.token))
                .header(header::CONTENT_TYPE, "application/json")
                .body(Body::from(big))
                .unwrap(),
        )
        .await;
    assert_eq!(s, StatusCode::PAYLOAD_TOO_LARGE);
    assert_eq!(app.count("SELECT count(*) FROM labels").await, 0);
    let (s, _, _) = app
        .send(
            Request::post("/api/prune?alpha=0.5")
                .header(header::AUTHORIZATION, format!("Bearer {}", ana.token))
                .body(Body::from("x".repeat(2 << 20)))
                .unwrap(),
        )
        .await;
    assert_eq!(s, StatusCode::PAYLOAD_TOO_LARGE);
}

#[tokio::test]
async fn step_form_needs_same_origin_and_works_without_js() {
    let app = app_with(2, 2, None).await;
    let ana = app.user("ana", Role::Annotator).await;
    let s = app.next(&ana).await.unwrap();
    let path = format!("/steps/{s}");
    let (st, _, _) = app.form(&path, &ana, "bad=A&then=next", None).await;
    assert_eq!(st, StatusCode::FORBIDDEN);
    let (st, _, _) = app
        .form(&path, &ana, "bad=A&then=next", Some("http://evil.example"))
        .await;
    assert_eq!(st, StatusCode::FORBIDDEN);
    // A script's refusal is JSON in the one error shape, like every other refusal it gets.
    let (st, _, body) = app
        .send(
            Request::post(&path)
                .header(header::HOST, "127.0.0.1:8080")
                .header(header::ORIGIN, "http://evil.example")
                .header(header::COOKIE, &ana.cookie)
                .header(header::ACCEPT, "application/json")
                .header(header::CONTENT_TYPE, "application/x-www-form-urlencoded")
                .body(Body::from("bad=A"))
                .unwrap(),
        )
        .await;
    assert_eq!(st, StatusCode::FORBIDDEN);
    let v: Value = serde_json::from_str(&body).unwrap_or_else(|_| panic!("not JSON: {body}"));
    assert!(
        v["error"]
            .as_str()
            .unwrap()
            .contains("cross-site request refused"),
        "{v}"
    );
    assert_eq!(
        app.count("SELECT count(*) FROM labels").await,
        0,
        "refused writes change nothing"
    );
    let (st, h, _) = app
        .form(&path, &ana, "bad=A&bad=C&flag=&then=next", ORIGIN)
        .await;
    assert!(st.is_redirection(), "{st}");
    assert_eq!(h[header::LOCATION], "/");
    let (_, v) = app.api("GET", &format!("/api/steps/{s}"), &ana, None).await;
    assert_eq!(v["labels"], json!({"A": "bad", "B": "not_bad", "C": "bad"}));
    let history: Vec<String> = app
        .t
        .store
        .raw_column("SELECT DISTINCT source FROM label_history", ())
        .await
        .unwrap();
    assert_eq!(history, vec!["web".to_string()]);
    // The page now shows them saved, with my history; the next page links back to it.
    let (_, html) = app.page(&path, &ana).await;
    assert!(html.contains("saved ✓"));
    assert_eq!(html.matches("class=\"history-row\"").count(), 3);
    let s2 = app.next(&ana).await.unwrap();
    let (_, html) = app.page(&format!("/steps/{s2}"), &ana).await;
    assert!(
        html.contains(&format!("data-prev=\"/steps/{s}\"")),
        "back goes to my previous step"
    );
    // JSON answer for the script.
    let (st, _, body) = app.script_form(&path, &ana, "bad=B&then=stay").await;
    assert_eq!(st, StatusCode::OK);
    let v: Value = serde_json::from_str(&body).unwrap();
    assert_eq!(v["saved"], true);
    assert_eq!(v["changed"], 3);
    // Heartbeat renews the lease on s2 (and is CSRF-checked).
    assert_eq!(
        app.form(&format!("/steps/{s2}/lease"), &ana, "", None)
            .await
            .0,
        StatusCode::FORBIDDEN
    );
    app.t
        .store
        .raw_execute("UPDATE step_leases SET expires_at_ms = 1", ())
        .await
        .unwrap();
    assert_eq!(
        app.form(&format!("/steps/{s2}/lease"), &ana, "", ORIGIN)
            .await
            .0,
        StatusCode::OK
    );
    assert_eq!(
        app.count("SELECT count(*) FROM step_leases WHERE expires_at_ms > 1")
            .await,
        1
    );
}

/// The step page's prefetch names exactly the map and thumbnail URLs of the step `next` gives
/// after this one, and nothing else (the old check ran `.all()` over an empty list), and which
/// of them is the grid its map draws.
#[tokio::test]
async fn prefetch_names_the_next_steps_images() {
    let app = app_with(3, 2, None).await;
    let ana = app.user("ana", Role::Annotator).await;
    let s1 = app.next(&ana).await.unwrap();
    let (st, body) = app.page(&format!("/steps/{s1}/prefetch"), &ana).await;
    assert_eq!(st, StatusCode::OK);
    let v: Value = serde_json::from_str(&body).unwrap();
    let urls: Vec<String> = v["urls"]
        .as_array()
        .unwrap()
        .iter()
        .map(|u| u.as_str().unwrap().to_string())
        .collect();
    let named_grid = v["grid"].clone();
    let s2 = v["step_id"].as_i64().expect("a next step");
    assert_ne!(s2, s1);
    assert_eq!(v["url"], format!("/steps/{s2}"));
    assert_eq!(app.put(&ana, s1, &[], None).await.0, StatusCode::OK);
    // The queue gives the prefetched step next: it was leased to ana.
    assert_eq!(app.next(&ana).await, Some(s2));
    let (_, v) = app
        .api("GET", &format!("/api/steps/{s2}"), &ana, None)
        .await;
    // The page draws its map from the occupancy grid when there is one, else shows the map.
    let grid: Option<String> = app
        .t
        .store
        .raw_scalar("SELECT occupancy_sha256 FROM steps WHERE id = ?", (s2,))
        .await
        .unwrap();
    let grid_url = grid.map(|g| format!("/grids/{g}"));
    assert_eq!(
        named_grid,
        grid_url
            .as_ref()
            .map_or(Value::Null, |g| Value::from(g.as_str())),
        "the grid its map draws"
    );
    let map = grid_url.or(v["map_url"].as_str().map(str::to_string));
    let mut want: Vec<String> = map.into_iter().collect();
    want.extend(
        v["frontiers"]
            .as_array()
            .unwrap()
            .iter()
            .map(|f| f["image_url"].as_str().unwrap().to_string()),
    );
    assert!(want.len() >= 3);
    assert_eq!(urls, want, "prefetch names the next step's images");
}

#[tokio::test]
async fn my_recent_steps_and_history() {
    let app = app_with(3, 2, None).await;
    let ana = app.user("ana", Role::Annotator).await;
    let s1 = app.next(&ana).await.unwrap();
    app.put(&ana, s1, &["A"], None).await;
    let s2 = app.next(&ana).await.unwrap();
    app.put(&ana, s2, &[], None).await;
    let (st, html) = app.page("/mine", &ana).await;
    assert_eq!(st, StatusCode::OK);
    let i1 = html
        .find(&format!("href=\"/steps/{s1}\""))
        .expect("s1 listed");
    let i2 = html
        .find(&format!("href=\"/steps/{s2}\""))
        .expect("s2 listed");
    assert!(i2 < i1, "newest first");
    // Reopen s1 and change it: the history shows old -> new.
    app.put(&ana, s1, &["B"], None).await;
    let (_, html) = app.page(&format!("/steps/{s1}"), &ana).await;
    assert!(html.contains("bad → not_bad"));
    assert!(html.contains("not_bad → bad"));
    assert_eq!(html.matches("class=\"history-row").count(), 5);
    // s2 is a later step of the same episode that ana has seen: the two changes are marked.
    assert_eq!(html.matches("class=\"history-row late\"").count(), 2);
    assert_eq!(html.matches("after seeing a later step").count(), 2);
}

#[tokio::test]
async fn progress_page_for_admin() {
    let app = app_with(3, 2, None).await;
    let ana = app.user("ana", Role::Annotator).await;
    let ben = app.user("ben", Role::Annotator).await;
    let admin = app.user("root", Role::Admin).await;
    let s = app.next(&ana).await.unwrap();
    app.put(&ana, s, &["A"], Some("unclear <question>")).await;
    assert_eq!(app.next(&ben).await, Some(s));
    app.put(&ben, s, &[], None).await;
    let s2 = app.next(&ben).await.unwrap();
    app.put(&ben, s2, &[], None).await;
    let (st, html) = app.page("/progress", &admin).await;
    assert_eq!(st, StatusCode::OK);
    assert!(html.contains("<td id=\"steps-total\">3</td>"));
    assert!(html.contains("<td id=\"steps-done\">1</td>"));
    assert!(html.contains("<td id=\"steps-partial\">1</td>"));
    assert!(html.contains("<td id=\"steps-untouched\">1</td>"));
    // Each annotator's row: name, role, steps done, … and frontier labels last.
    let row = |name: &str| {
        let start = html
            .find(&format!("<tr data-annotator=\"{name}\">"))
            .unwrap_or_else(|| panic!("no row for {name}: {html}"));
        let end = start + html[start..].find("</tr>").unwrap();
        html[start..end].to_string()
    };
    for (name, steps, labels) in [("ana", 1, 3), ("ben", 2, 6)] {
        let r = row(name);
        assert!(
            r.contains(&format!("<td><bdi>{name}</bdi></td><td>annotator</td>"))
                && r.contains(&format!("<td class=\"steps-done\">{steps}</td>"))
                && r.ends_with(&format!("<td>{labels}</td>")),
            "{r}"
        );
    }
    assert!(
        html.contains("unclear &lt;question&gt;") || html.contains("unclear &#60;question&#62;")
    );
    assert!(
        !html.contains("data-annotator=\"root\""),
        "an admin is not an annotator row"
    );
}

#[tokio::test]
async fn images_by_hash_only() {
    let app = app_with(1, 2, None).await;
    let ana = app.user("ana", Role::Annotator).await;
    let sha: String = app
        .t
        .store
        .raw_scalar("SELECT sha256 FROM images LIMIT 1", ())
        .await
        .unwrap();
    let (st, body) = app.page(&format!("/images/{sha}"), &ana).await;
    assert_eq!(st, StatusCode::OK);
    assert!(body.contains("PNG"));
    let (st, h, _) = app
        .send(
            Request::get(format!("/thumbs/{sha}"))
                .header(header::AUTHORIZATION, format!("Bearer {}", ana.token))
                .body(Body::empty())
                .unwrap(),
        )
        .await;
    assert_eq!(st, StatusCode::OK);
    assert!(
        h[header::CACHE_CONTROL]
            .to_str()
            .unwrap()
            .contains("immutable")
    );
    for bad in [
        sha.to_uppercase(),
        sha[..63].to_string(),
        "..%2F..%2Fptp.sqlite".to_string(),
        format!("{}0", sha),
        "b".repeat(64),
    ] {
        assert_eq!(
            app.page(&format!("/images/{bad}"), &ana).await.0,
            StatusCode::NOT_FOUND,
            "{bad}"
        );
    }
}

#[tokio::test]
async fn prune_endpoint() {
    let app = app_with(1, 2, None).await;
    let ana = app.user("ana", Role::Annotator).await;
    let step = json!({"step": 1, "frontiers": [{"id": "A", "logit": 2.0, "distance_m": 1.0}, {"id": "B", "logit": -3.0, "distance_m": 2.0}]});
    let (st, v) = app
        .api("POST", "/api/prune?alpha=0.5", &ana, Some(step.clone()))
        .await;
    assert_eq!(st, StatusCode::SERVICE_UNAVAILABLE);
    assert!(v["error"].as_str().unwrap().contains("--ecdf"));

    let ecdf = Ecdf::from_scores((1..=50).map(|i| i as f64 / 1000.0).collect()).unwrap();
    let app = app_with(1, 2, Some(ecdf)).await;
    let ana = app.user("ana", Role::Annotator).await;
    let (st, v) = app
        .api("POST", "/api/prune?alpha=0.5", &ana, Some(step.clone()))
        .await;
    assert_eq!(st, StatusCode::OK, "{v}");
    assert_eq!(v["step"], 1);
    assert_eq!(v["kept"], json!(["A"]));
    assert_eq!(v["chosen"], "A");
    assert_eq!(v["scores"][0], 1.0);
    for alpha in ["0", "1.5", "x"] {
        let (st, _) = app
            .api(
                "POST",
                &format!("/api/prune?alpha={alpha}"),
                &ana,
                Some(step.clone()),
            )
            .await;
        assert_eq!(st, StatusCode::BAD_REQUEST, "{alpha}");
    }
    assert_eq!(
        app.api("POST", "/api/prune", &ana, Some(step)).await.0,
        StatusCode::BAD_REQUEST
    );
    let (st, v) = app
        .api(
            "POST",
            "/api/prune?alpha=0.5",
            &ana,
            Some(json!({"frontiers": [{"id": "A", "logit": "x", "distance_m": 1.0}]})),
        )
        .await;
    assert_eq!(st, StatusCode::UNPROCESSABLE_ENTITY);
    assert_eq!(v["field"], "frontiers[0].logit");
    let (st, v) = app
        .api(
            "POST",
            "/api/prune?alpha=0.5",
            &ana,
            Some(json!({"frontiers": [{"id": "A", "logit": 1.0}]})),
        )
        .await;
    assert_eq!(st, StatusCode::UNPROCESSABLE_ENTITY);
    assert_eq!(v["field"], "frontiers[0]");
}

#[tokio::test]
async fn prune_endpoint_bounds_depth_and_frontiers_and_applies_the_core_rules() {
    let ecdf = Ecdf::from_scores(vec![0.05, 0.1, 0.2, 0.3]).unwrap();
    let app = app_with(1, 2, Some(ecdf)).await;
    let ana = app.user("ana", Role::Annotator).await;
    let raw = |body: String| {
        Request::post("/api/prune?alpha=0.5")
            .header(header::AUTHORIZATION, format!("Bearer {}", ana.token))
            .header(header::CONTENT_TYPE, "application/json")
            .body(Body::from(body))
            .unwrap()
    };
    // A step nested 128+ deep once gave a 500 and a backtrace: now a 422 naming the field.
    for depth in [65, 128, 200, 100_000] {
        let body = format!(
            r#"{{"step": {}1{}, "frontiers": [{{"id": "A", "logit": 1.0, "distance_m": 1.0}}]}}"#,
            "[".repeat(depth),
            "]".repeat(depth)
        );
        let (st, _, b) = app.send(raw(body)).await;
        assert_eq!(st, StatusCode::UNPROCESSABLE_ENTITY, "{depth}");
        let v: Value = serde_json::from_str(&b).unwrap();
        assert_eq!(v["field"], "step", "{depth}");
        assert!(
            v["error"]
                .as_str()
                .unwrap()
                .contains("nested deeper than 64"),
            "{v}"
        );
    }
    // 63 levels in the echoed step are answered and echoed as sent.
    let echoed = format!("{}1{}", "[".repeat(63), "]".repeat(63));
    let body = format!(
        r#"{{"step": {echoed}, "frontiers": [{{"id": "A", "logit": 1.0, "distance_m": 1.0}}]}}"#
    );
    let (st, h, b) = app.send(raw(body)).await;
    assert_eq!(st, StatusCode::OK, "{b}");
    assert_eq!(h[header::CONTENT_TYPE], "application/json");
    assert!(b.starts_with(&format!(r#"{{"step":{echoed},"#)), "{b}");
    let prune = |body: Value| app.api("POST", "/api/prune?alpha=0.5", &ana, Some(body));
    // K is bounded: 256 answered, 257 refused.
    let frontiers = |k: usize| -> Vec<Value> {
        (0..k)
            .map(|i| json!({"id": format!("F{i}"), "logit": (i % 5) as f64, "distance_m": 1.0}))
            .collect()
    };
    let (st, v) = prune(json!({"frontiers": frontiers(256)})).await;
    assert_eq!(st, StatusCode::OK, "{v}");
    assert_eq!(v["scores"].as_array().unwrap().len(), 256);
    let (st, v) = prune(json!({"frontiers": frontiers(20_000)})).await;
    assert_eq!(st, StatusCode::UNPROCESSABLE_ENTITY);
    assert_eq!(v["field"], "frontiers");
    assert!(
        v["error"].as_str().unwrap().contains("more than 256"),
        "{v}"
    );
    // A duplicate late in a large step.
    let mut fs = frontiers(100);
    fs[99]["id"] = json!("F3");
    let (st, v) = prune(json!({"frontiers": fs})).await;
    assert_eq!(st, StatusCode::UNPROCESSABLE_ENTITY);
    assert_eq!(v["field"], "frontiers[99].id");
    // The sentinel logit is clamped; a frontier on an unknown cell is reached from its neighbour.
    let step = json!({"frontiers": [
        {"id": "A", "logit": 3.0, "cell": [0, 3]},
        {"id": "B", "logit": -1e4, "distance_m": 1.0}],
        "occupancy": {"rows": ["...?"], "resolution_m": 0.5}, "agent": [0, 0]});
    let (st, v) = prune(step).await;
    assert_eq!(st, StatusCode::OK, "{v}");
    assert_eq!(v["scores"], json!([1.0, f64::MIN_POSITIVE]));
    assert_eq!(v["distances"], json!([1.5, 1.0]));
    assert_eq!(v["chosen"], "A");
}

#[tokio::test]
async fn server_errors_do_not_leak_internals() {
    let app = app_with(1, 2, None).await;
    let ana = app.user("ana", Role::Annotator).await;
    app.t
        .store
        .raw_execute("DROP TABLE step_fill", ())
        .await
        .unwrap();
    let (st, v) = app.api("GET", "/api/next", &ana, None).await;
    assert_eq!(st, StatusCode::INTERNAL_SERVER_ERROR);
    assert_eq!(v, json!({"error": "internal error"}));
    let (st, html) = app.page("/", &ana).await;
    assert_eq!(st, StatusCode::INTERNAL_SERVER_ERROR);
    assert!(!html.contains("step_fill") && !html.contains("no such table"));
}

#[tokio::test]
async fn unknown_api_route_is_json_404_and_security_headers_are_set() {
    let app = app_with(1, 2, None).await;
    let ana = app.user("ana", Role::Annotator).await;
    let (st, v) = app.api("GET", "/api/nope", &ana, None).await;
    assert_eq!(st, StatusCode::NOT_FOUND);
    assert_eq!(v["error"], "not found");
    let (_, h, _) = app
        .send(Request::get("/login").body(Body::empty()).unwrap())
        .await;
    assert_eq!(h[header::X_CONTENT_TYPE_OPTIONS], "nosniff");
    assert_eq!(h[header::X_FRAME_OPTIONS], "DENY");
    assert!(
        h["content-security-policy"]
            .to_str()
            .unwrap()
            .contains("script-src 'self'")
    );
}

#[test]
fn annotators_cli_add_list_revoke() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("d");
    let run = |args: &[&str]| {
        std::process::Command::new(crate::helpers::bin())
            .arg("--data")
            .arg(&data)
            .args(args)
            .output()
            .unwrap()
    };
    let out = run(&[
        "annotators",
        "add",
        "ana",
        "--role",
        "annotator",
        "--json",
        "--base-url",
        "http://h:9/",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();
    let token = v["token"].as_str().unwrap();
    assert_eq!(v["name"], "ana");
    assert_eq!(v["role"], "annotator");
    assert_eq!(v["login_url"], format!("http://h:9/login?token={token}"));
    let out = run(&["annotators", "add", "boss", "--role", "admin"]);
    assert!(out.status.success());
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        text.contains("http://127.0.0.1:8080/login?token="),
        "{text}"
    );
    let out = run(&["annotators", "add", "ana"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("already exists"));
    let out = run(&["annotators", "list", "--json"]);
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v.as_array().unwrap().len(), 2);
    assert!(
        !String::from_utf8_lossy(&out.stdout).contains(token),
        "list never shows tokens"
    );
    let out = run(&["annotators", "revoke", "ana"]);
    assert!(out.status.success());
    let out = run(&["annotators", "list", "--json"]);
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert!(v[0]["revoked_at_ms"].is_i64() || v[1]["revoked_at_ms"].is_i64());
    let out = run(&["annotators", "revoke", "nobody"]);
    assert!(!out.status.success());
}

#[test]
fn serve_demo_prints_working_links_with_fresh_tokens_each_start() {
    use std::io::{BufRead, BufReader};
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("d");
    let start = || {
        let mut child = std::process::Command::new(crate::helpers::bin())
            .arg("--data")
            .arg(&data)
            .args([
                "serve",
                "--demo",
                "--addr",
                "127.0.0.1:0",
                "--base-url",
                "http://demo.test",
            ])
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap();
        let mut links = Vec::new();
        let mut lines = BufReader::new(child.stdout.take().unwrap()).lines();
        while links.len() < 3 {
            let line = lines.next().expect("three login links").unwrap();
            if let Some(i) = line.find("http://demo.test/login?token=") {
                links.push(line[i..].trim().to_string());
            }
        }
        child.kill().unwrap();
        child.wait().unwrap();
        links
    };
    let first = start();
    let second = start();
    assert_eq!(first.len(), 3);
    for (a, b) in first.iter().zip(&second) {
        assert_ne!(a, b, "fresh tokens each start");
    }
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        let pool = ptp_calib::store::Store::open(&ptp_calib::store::DataDir::new(&data))
            .await
            .unwrap();
        let names: Vec<String> = pool
            .raw_column(
                "SELECT name || ':' || role FROM annotators ORDER BY name",
                (),
            )
            .await
            .unwrap();
        assert_eq!(names, ["admin:admin", "ana:annotator", "ben:annotator"]);
        for (old, new) in first.iter().zip(&second) {
            let tok = |l: &str| l.split("token=").nth(1).unwrap().to_string();
            assert!(pool.account_by_token(&tok(old)).await.unwrap().is_none());
            assert!(pool.account_by_token(&tok(new)).await.unwrap().is_some());
        }
    });
}

#[tokio::test]
async fn queue_counts_labels_from_any_writer() {
    // Labels written straight into the table (as `labels import` or the synthetic store do)
    // count for the queue and the progress figures, through the triggers of migration 0003.
    let t = fresh_data().await;
    generate(
        &t.data,
        &SynthSpec {
            steps: 10,
            frontiers_per_step: 4,
            annotators: vec!["ana".into(), "ben".into()],
            disagreement: 0.1,
            seed: 9,
        },
    )
    .await
    .unwrap();
    let counts = t.store.counts(2).await.unwrap();
    assert_eq!(
        (counts.steps, counts.steps_done, counts.steps_partial),
        (10, 10, 0)
    );
    let router = web::router(AppState::new(t.store.clone(), WebConfig::default()));
    let app = App { t, router };
    let carl = app.user("carl", Role::Annotator).await;
    assert_eq!(
        app.next(&carl).await,
        None,
        "every step already has two annotators"
    );
    // Removing one of ben's labels makes that step partial again, and carl may take it.
    let r = app.t.store.raw_execute("DELETE FROM labels WHERE id = (SELECT l.id FROM labels l JOIN annotators a ON a.id = l.annotator_id WHERE a.name = 'ben' ORDER BY l.id LIMIT 1)", ())
        .await
        .unwrap();
    assert_eq!(r, 1);
    let counts = app.t.store.counts(2).await.unwrap();
    assert_eq!((counts.steps_done, counts.steps_partial), (9, 1));
    assert_eq!(app.next(&carl).await, Some(1));
    assert_eq!(app.put(&carl, 1, &["A"], None).await.0, StatusCode::OK);
    // The histogram behind the counts (migration 0004) agrees with counting the tables.
    let store = &app.t.store;
    let direct = || async {
        store
            .raw_row::<(i64, i64, i64)>(
                "SELECT (SELECT count(*) FROM steps), \
                        (SELECT count(*) FROM step_fill WHERE done >= 2), \
                        (SELECT count(*) FROM step_fill WHERE done > 0 AND done < 2)",
                (),
            )
            .await
            .unwrap()
    };
    let counts = store.counts(2).await.unwrap();
    assert_eq!(
        (counts.steps, counts.steps_done, counts.steps_partial),
        direct().await
    );
    assert_eq!((counts.steps_done, counts.steps_partial), (10, 0));
    store
        .raw_execute(
            "DELETE FROM labels WHERE annotator_id = (SELECT id FROM annotators WHERE name = 'ana')",
            (),
        )
        .await
        .unwrap();
    let counts = store.counts(2).await.unwrap();
    assert_eq!(
        (counts.steps, counts.steps_done, counts.steps_partial),
        direct().await
    );
    assert_eq!((counts.steps_done, counts.steps_partial), (0, 10));
}

#[tokio::test]
async fn a_step_is_done_only_when_every_frontier_is_labelled() {
    let app = app_with(1, 1, None).await;
    let ana = app.user("ana", Role::Annotator).await;
    // Two of the three frontiers labelled directly: not done, ana still gets the step.
    app.t.store.raw_execute("INSERT INTO labels (frontier_id, annotator_id, label, updated_at_ms) SELECT id, ?, 'bad', 0 FROM frontiers WHERE position < 2", (ana.id,))
        .await
        .unwrap();
    assert_eq!(app.next(&ana).await, Some(1));
    assert_eq!(app.t.store.steps_done_by(ana.id).await.unwrap(), 0);
    assert_eq!(app.put(&ana, 1, &["A"], None).await.0, StatusCode::OK);
    assert_eq!(app.t.store.steps_done_by(ana.id).await.unwrap(), 1);
    assert_eq!(app.next(&ana).await, None);
}

#[tokio::test]
async fn cookies_are_secure_when_served_over_https() {
    let t = fresh_data().await;
    let token = t
        .store
        .create_account("ana", Role::Annotator)
        .await
        .unwrap();
    let state = AppState::new(
        t.store.clone(),
        WebConfig {
            secure_cookies: true,
            ..WebConfig::default()
        },
    );
    let app = App {
        t,
        router: web::router(state),
    };
    let (s, h, _) = app.confirm_login(&token).await;
    assert_eq!(s, StatusCode::SEE_OTHER);
    let cookie = h[header::SET_COOKIE].to_str().unwrap();
    assert!(cookie.contains("; Secure"), "{cookie}");
    assert!(cookie.contains("HttpOnly") && cookie.contains("SameSite=Strict"));
}

/// Log lines captured from the `tracing` subscriber installed for one test.
#[derive(Clone, Default)]
struct LogBuf(std::sync::Arc<std::sync::Mutex<Vec<u8>>>);

impl std::io::Write for LogBuf {
    fn write(&mut self, b: &[u8]) -> std::io::Result<usize> {
        self.0.lock().unwrap().extend_from_slice(b);
        Ok(b.len())
    }
    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

impl<'a> tracing_subscriber::fmt::MakeWriter<'a> for LogBuf {
    type Writer = LogBuf;
    fn make_writer(&'a self) -> LogBuf {
        self.clone()
    }
}

#[tokio::test]
async fn every_request_runs_in_a_span_with_method_route_status_and_latency() {
    // tracing caches each callsite's interest process-wide: another test thread reaching the same
    // `debug!` with no subscriber can cache "never" past this test's scoped one (the line went
    // missing under the full suite). So the test runs itself again, alone, in a child process.
    const NAME: &str = "web::every_request_runs_in_a_span_with_method_route_status_and_latency";
    if std::env::var_os("PTP_SPAN_TEST_CHILD").is_none() {
        let out = std::process::Command::new(std::env::current_exe().unwrap())
            .args(["--exact", NAME, "--test-threads=1", "--nocapture"])
            .env("PTP_SPAN_TEST_CHILD", "1")
            .output()
            .unwrap();
        let text = format!(
            "{}{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
        assert!(out.status.success(), "{text}");
        assert!(text.contains("1 passed"), "the child ran the test: {text}");
        return;
    }
    let app = app_with(1, 2, None).await;
    let ana = app.user("ana", Role::Annotator).await;
    let logs = LogBuf::default();
    let subscriber = tracing_subscriber::fmt()
        .with_writer(logs.clone())
        .with_max_level(tracing::Level::DEBUG)
        .with_ansi(false)
        .finish();
    let _guard = tracing::subscriber::set_default(subscriber);
    assert_eq!(app.next(&ana).await, Some(1));
    assert_eq!(app.put(&ana, 1, &["A"], None).await.0, StatusCode::OK);
    // A 500: its error line carries the span, so the log names the route that failed.
    break_the_progress_counts(&app).await;
    let (st, _) = app.api("GET", "/api/progress", &ana, None).await;
    assert_eq!(st, StatusCode::INTERNAL_SERVER_ERROR);
    let text = String::from_utf8(logs.0.lock().unwrap().clone()).unwrap();
    let put = text
        .lines()
        .find(|l| l.contains("answered") && l.contains("method=PUT"))
        .unwrap_or_else(|| panic!("no response event in:\n{text}"));
    assert!(
        put.contains(r#"request{method=PUT path="/api/steps/{step_id}/labels""#),
        "{put}"
    );
    assert!(put.contains("status=200"), "{put}");
    assert!(put.contains("latency_ms="), "{put}");
    let error = text
        .lines()
        .find(|l| l.contains("ERROR"))
        .unwrap_or_else(|| panic!("no error line in:\n{text}"));
    assert!(
        error.contains(r#"request{method=GET path="/api/progress""#),
        "{error}"
    );
    assert!(
        text.lines()
            .any(|l| l.contains(r#"path="/api/progress""#) && l.contains("status=500")),
        "{text}"
    );
}

async fn break_the_progress_counts(app: &App) {
    app.t
        .store
        .raw_execute("DROP TABLE fill_histogram", ())
        .await
        .unwrap();
}

#[tokio::test]
async fn refusals_answer_in_the_route_s_format_and_bad_bodies_get_the_error_body() {
    let app = app_with(2, 2, None).await;
    let ana = app.user("ana", Role::Annotator).await;
    let admin = app.user("root", Role::Admin).await;
    // A page: an HTML error page. The page script's heartbeat: JSON. The JSON API: JSON.
    let (s, body) = app.page("/steps/1", &admin).await;
    assert_eq!(s, StatusCode::FORBIDDEN);
    assert!(body.starts_with("<!doctype html>"), "{body}");
    let (s, _, body) = app
        .form("/steps/1/lease", &admin, "", Some("http://127.0.0.1:8080"))
        .await;
    assert_eq!(s, StatusCode::FORBIDDEN);
    let v: Value = serde_json::from_str(&body).unwrap();
    assert!(v["error"].as_str().unwrap().contains("label steps"), "{v}");
    let (s, v) = app.api("GET", "/api/next", &admin, None).await;
    assert_eq!(s, StatusCode::FORBIDDEN);
    assert!(v["error"].as_str().unwrap().contains("label steps"), "{v}");
    // The step form answers JSON to the script, HTML to a plain post.
    let (s, _, body) = app.script_form("/steps/1", &admin, "bad=A").await;
    assert_eq!(s, StatusCode::FORBIDDEN);
    assert!(serde_json::from_str::<Value>(&body).unwrap()["error"].is_string());
    let (s, _, body) = app
        .form("/steps/1", &admin, "bad=A", Some("http://127.0.0.1:8080"))
        .await;
    assert_eq!(s, StatusCode::FORBIDDEN);
    assert!(body.starts_with("<!doctype html>"), "{body}");
    // A body that is not the route's JSON: 422 with the app's error body naming the body.
    for (content_type, body) in [
        ("application/json", "{not json"),
        ("application/json", r#"{"bad": ["A"], "annotator": "ben"}"#),
        ("text/plain", r#"{"bad": []}"#),
    ] {
        let (s, _, text) = app
            .send(
                Request::put("/api/steps/1/labels")
                    .header(header::AUTHORIZATION, format!("Bearer {}", ana.token))
                    .header(header::CONTENT_TYPE, content_type)
                    .body(Body::from(body))
                    .unwrap(),
            )
            .await;
        assert_eq!(s, StatusCode::UNPROCESSABLE_ENTITY, "{body}: {text}");
        let v: Value = serde_json::from_str(&text).unwrap();
        assert_eq!(v["field"], "body", "{text}");
        assert!(v["error"].as_str().unwrap().starts_with("body: "), "{text}");
        assert_eq!(v.as_object().unwrap().len(), 2, "{text}");
    }
}

/// Every error answer has the app's shape, the framework's own refusals (a path
/// that does not parse, an unknown route, a wrong method, a body limit, a form without its
/// content type) included: `{"error": ...}` JSON on `/api/*` and for scripts, the app's error
/// page on pages, with the framework's status.
#[tokio::test]
async fn every_error_answer_has_the_app_shape() {
    let app = app_with(2, 2, None).await;
    let ana = app.user("ana", Role::Annotator).await;
    let huge = "x".repeat(web::BODY_LIMIT + 10);
    // (method, path, content type, accept, body, status)
    type Case<'a> = (
        &'a str,
        &'a str,
        Option<&'a str>,
        Option<&'a str>,
        String,
        StatusCode,
    );
    let cases: Vec<Case> = vec![
        (
            "GET",
            "/steps/9223372036854775808",
            None,
            None,
            String::new(),
            StatusCode::BAD_REQUEST,
        ),
        (
            "GET",
            "/steps/abc",
            None,
            None,
            String::new(),
            StatusCode::BAD_REQUEST,
        ),
        (
            "GET",
            "/steps/-1x/prefetch",
            None,
            None,
            String::new(),
            StatusCode::BAD_REQUEST,
        ),
        (
            "GET",
            "/no/such/page",
            None,
            None,
            String::new(),
            StatusCode::NOT_FOUND,
        ),
        (
            "DELETE",
            "/steps/1",
            None,
            None,
            String::new(),
            StatusCode::METHOD_NOT_ALLOWED,
        ),
        (
            "POST",
            "/steps/1",
            Some("text/plain"),
            None,
            "bad=A".into(),
            StatusCode::UNSUPPORTED_MEDIA_TYPE,
        ),
        (
            "POST",
            "/steps/1",
            Some("application/x-www-form-urlencoded"),
            None,
            huge.clone(),
            StatusCode::PAYLOAD_TOO_LARGE,
        ),
        (
            "GET",
            "/api/steps/9223372036854775808",
            None,
            None,
            String::new(),
            StatusCode::BAD_REQUEST,
        ),
        (
            "GET",
            "/api/steps/abc",
            None,
            None,
            String::new(),
            StatusCode::BAD_REQUEST,
        ),
        (
            "GET",
            "/api/no/such/call",
            None,
            None,
            String::new(),
            StatusCode::NOT_FOUND,
        ),
        (
            "DELETE",
            "/api/next",
            None,
            None,
            String::new(),
            StatusCode::METHOD_NOT_ALLOWED,
        ),
        (
            "PUT",
            "/api/steps/1/labels",
            Some("application/json"),
            None,
            huge,
            StatusCode::PAYLOAD_TOO_LARGE,
        ),
        // A script's fetch asks for JSON, and gets it.
        (
            "GET",
            "/steps/abc/prefetch",
            None,
            Some("application/json"),
            String::new(),
            StatusCode::BAD_REQUEST,
        ),
    ];
    for (method, path, ctype, accept, body, status) in cases {
        let mut req = Request::builder()
            .method(method)
            .uri(path)
            .header(header::HOST, "127.0.0.1:8080")
            .header(header::ORIGIN, "http://127.0.0.1:8080")
            .header(header::COOKIE, &ana.cookie)
            .header(header::AUTHORIZATION, format!("Bearer {}", ana.token));
        if let Some(c) = ctype {
            req = req.header(header::CONTENT_TYPE, c);
        }
        if let Some(a) = accept {
            req = req.header(header::ACCEPT, a);
        }
        let (s, h, b) = app.send(req.body(Body::from(body)).unwrap()).await;
        assert_eq!(s, status, "{method} {path}: {b}");
        let ct = h[header::CONTENT_TYPE].to_str().unwrap();
        if path.starts_with("/api/") || accept.is_some() {
            assert!(ct.starts_with("application/json"), "{method} {path}: {ct}");
            let v: Value = serde_json::from_str(&b).unwrap();
            assert!(
                !v["error"].as_str().unwrap().is_empty(),
                "{method} {path}: {v}"
            );
        } else {
            assert!(ct.starts_with("text/html"), "{method} {path}: {ct}");
            assert!(
                b.contains(&format!("<h1>{}</h1>", status.as_u16()))
                    && b.contains("Back to labelling"),
                "{method} {path}: {b}"
            );
        }
        if status == StatusCode::METHOD_NOT_ALLOWED {
            assert!(h.contains_key(header::ALLOW), "{method} {path}: Allow kept");
        }
    }
}

/// Expired sessions are deleted (at each login and when the server starts), and
/// one account keeps at most `MAX_SESSIONS_PER_ACCOUNT` live sessions (the oldest go first).
#[tokio::test]
async fn sessions_are_pruned_and_bounded() {
    use ptp_calib::store::accounts::MAX_SESSIONS_PER_ACCOUNT;
    let app = app_with(2, 2, None).await;
    let token = app
        .t
        .store
        .create_account("ana", Role::Annotator)
        .await
        .unwrap();
    let (_, h, _) = app.confirm_login(&token).await;
    let first = cookie_pair(&h);
    // Another account's session, expired long ago.
    app.t
        .store
        .raw_execute("INSERT INTO sessions (id_sha256, annotator_id, created_at_ms, expires_at_ms) SELECT 'old', id, 0, 1 FROM annotators", ())
        .await
        .unwrap();
    for _ in 0..MAX_SESSIONS_PER_ACCOUNT + 4 {
        assert_eq!(app.confirm_login(&token).await.0, StatusCode::SEE_OTHER);
    }
    assert_eq!(
        app.count("SELECT COUNT(*) FROM sessions WHERE id_sha256 = 'old'")
            .await,
        0
    );
    assert_eq!(
        app.count("SELECT COUNT(*) FROM sessions").await,
        MAX_SESSIONS_PER_ACCOUNT
    );
    let oldest = User {
        id: 0,
        token: token.clone(),
        cookie: first,
    };
    assert_eq!(
        app.page("/", &oldest).await.1,
        "/login",
        "the oldest session ended"
    );
    // The server prunes expired ones on its own too.
    app.t
        .store
        .raw_execute("UPDATE sessions SET expires_at_ms = 1", ())
        .await
        .unwrap();
    assert_eq!(
        app.t.store.prune_sessions().await.unwrap(),
        MAX_SESSIONS_PER_ACCOUNT as usize
    );
    assert_eq!(app.count("SELECT COUNT(*) FROM sessions").await, 0);
}

/// The login link's confirm page says which account this browser is signed in as, when another.
#[tokio::test]
async fn login_link_names_the_account_it_would_replace() {
    let app = app_with(2, 2, None).await;
    let ben = app.user("ben", Role::Annotator).await;
    let token = app
        .t
        .store
        .create_account("ana", Role::Annotator)
        .await
        .unwrap();
    let (s, h, body) = app
        .send(
            Request::get(format!("/login?token={token}"))
                .header(header::COOKIE, &ben.cookie)
                .body(Body::empty())
                .unwrap(),
        )
        .await;
    assert_eq!(s, StatusCode::OK);
    assert!(h.get(header::SET_COOKIE).is_none());
    assert!(body.contains("signed in as ben now"), "{body}");
    // ben's session is untouched by the GET.
    assert!(app.page("/", &ben).await.1.starts_with("/steps/"));
}
