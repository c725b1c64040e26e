//! The review pages driven with `oneshot`: the agreement page against the core's figures, the
//! adjudication queue, step view and POST (decision, history, refusals, CSRF, escaping), and the
//! admin calibration page (export folder, a second export refused, DKW figures).

use crate::helpers::{TestData, fresh_data, serve_loopback, signed_in};
use axum::Router;
use axum::body::Body;
use axum::http::{HeaderMap, Request, StatusCode, header};
use ptp_calib::calib::agreement::{AgreementOptions, agreement, disagreements};
use ptp_calib::calib::ecdf::{dkw_epsilon, dkw_n_for};
use ptp_calib::calib::policy::Policy;
use ptp_calib::export::policy_precision;
use ptp_calib::store::Role;
use ptp_calib::store::synth::{SynthSpec, generate};
use ptp_calib::web::{self, AppState, WebConfig};
use std::path::PathBuf;
use tower::ServiceExt;

const HOST: &str = "127.0.0.1:8080";
const ORIGIN: &str = "http://127.0.0.1:8080";

struct App {
    t: TestData,
    router: Router,
    exports: PathBuf,
}

struct User {
    id: i64,
    cookie: String,
}

/// A store of `steps` synthetic steps (4 frontiers each), labelled by ana and ben who disagree
/// on about a fifth of the frontiers (none when `labelled` is false); exports go to a folder of
/// the test's own.
async fn app(steps: u32, labelled: bool) -> App {
    let t = fresh_data().await;
    generate(
        &t.data,
        &SynthSpec {
            steps,
            frontiers_per_step: 4,
            annotators: if labelled {
                vec!["ana".into(), "ben".into()]
            } else {
                vec![]
            },
            disagreement: 0.2,
            seed: 11,
        },
    )
    .await
    .expect("synth");
    let exports = t.dir.path().join("exports");
    let router = web::router(AppState::new(
        t.store.clone(),
        WebConfig {
            exports: exports.clone(),
            ..WebConfig::default()
        },
    ));
    App { t, router, exports }
}

impl App {
    async fn user(&self, name: &str, role: Role) -> User {
        let (id, _, cookie) = signed_in(&self.t.store, name, role).await;
        User { id, cookie }
    }

    async fn send(&self, req: Request<Body>) -> (StatusCode, HeaderMap, String) {
        let r = self.router.clone().oneshot(req).await.unwrap();
        let status = r.status();
        let headers = r.headers().clone();
        let body = axum::body::to_bytes(r.into_body(), usize::MAX)
            .await
            .unwrap();
        (status, headers, String::from_utf8_lossy(&body).into_owned())
    }

    async fn get(&self, path: &str, u: Option<&User>) -> (StatusCode, HeaderMap, String) {
        let mut req = Request::get(path);
        if let Some(u) = u {
            req = req.header(header::COOKIE, &u.cookie);
        }
        self.send(req.body(Body::empty()).unwrap()).await
    }

    async fn page(&self, path: &str, u: &User) -> (StatusCode, String) {
        let (s, _, b) = self.get(path, Some(u)).await;
        (s, b)
    }

    async fn post(
        &self,
        path: &str,
        u: Option<&User>,
        body: &str,
        origin: Option<&str>,
    ) -> (StatusCode, HeaderMap, String) {
        let mut req = Request::post(path)
            .header(header::HOST, HOST)
            .header(header::CONTENT_TYPE, "application/x-www-form-urlencoded");
        if let Some(u) = u {
            req = req.header(header::COOKIE, &u.cookie);
        }
        if let Some(o) = origin {
            req = req.header(header::ORIGIN, o);
        }
        self.send(req.body(Body::from(body.to_string())).unwrap())
            .await
    }

    async fn count(&self, sql: &'static str) -> i64 {
        self.t.store.raw_scalar(sql, ()).await.unwrap()
    }

    /// The id of frontier `letter` of step `step_id`.
    async fn frontier(&self, step_id: i64, letter: &str) -> i64 {
        self.t
            .store
            .raw_scalar(
                "SELECT id FROM frontiers WHERE step_id = ? AND letter = ?",
                (step_id, letter),
            )
            .await
            .unwrap()
    }
}

/// Whether a card of the adjudication page names `who` beside their label.
fn said_by(body: &str, who: &str) -> bool {
    body.contains(&format!(
        "<tr data-annotator=\"{who}\"><th scope=\"row\"><bdi>{who}</bdi></th>"
    ))
}

/// `<tag id="ID" data-value="V"` → V.
fn data_value(body: &str, id: &str) -> String {
    let at = body
        .find(&format!("id=\"{id}\""))
        .unwrap_or_else(|| panic!("no #{id} in the page"));
    let rest = &body[at..];
    let v = rest.find("data-value=\"").expect("data-value") + "data-value=\"".len();
    rest[v..v + rest[v..].find('"').unwrap()].to_string()
}

/// The text of the element with this id (up to the next tag).
fn text_of(body: &str, id: &str) -> String {
    let at = body
        .find(&format!("id=\"{id}\""))
        .unwrap_or_else(|| panic!("no #{id} in the page"));
    let rest = &body[at..];
    let start = rest.find('>').unwrap() + 1;
    rest[start..start + rest[start..].find('<').unwrap()].to_string()
}

const GET_ROUTES: [&str; 6] = [
    "/agreement",
    "/adjudicate",
    "/adjudicate?all=1",
    "/adjudicate/steps/1",
    "/calibration",
    "/calibration/precision",
];

#[tokio::test]
async fn review_routes_without_session_redirect_to_login() {
    let app = app(8, true).await;
    for path in GET_ROUTES {
        let (s, h, _) = app.get(path, None).await;
        assert!(s.is_redirection(), "{path}: {s}");
        assert_eq!(h[header::LOCATION], "/login", "{path}");
    }
    for path in ["/adjudicate/steps/1", "/calibration/export"] {
        let (s, h, _) = app.post(path, None, "name=x", Some(ORIGIN)).await;
        assert!(s.is_redirection(), "{path}: {s}");
        assert_eq!(h[header::LOCATION], "/login", "{path}");
    }
    let (s, h, b) = app.get("/static/review.css", None).await;
    assert_eq!(s, StatusCode::OK);
    assert!(
        h[header::CONTENT_TYPE]
            .to_str()
            .unwrap()
            .starts_with("text/css")
    );
    assert!(b.contains("matrix"));
}

#[tokio::test]
async fn wrong_roles_get_403() {
    let app = app(8, true).await;
    let ana = app.user("ann", Role::Annotator).await;
    for path in GET_ROUTES {
        assert_eq!(
            app.page(path, &ana).await.0,
            StatusCode::FORBIDDEN,
            "{path}"
        );
    }
    let (s, _, _) = app
        .post(
            "/adjudicate/steps/1",
            Some(&ana),
            "label-1=bad",
            Some(ORIGIN),
        )
        .await;
    assert_eq!(s, StatusCode::FORBIDDEN);
    // Adjudicators review but do not export.
    let judge = app.user("judge", Role::Adjudicator).await;
    for path in ["/agreement", "/adjudicate", "/adjudicate/steps/1"] {
        assert_eq!(app.page(path, &judge).await.0, StatusCode::OK, "{path}");
    }
    for path in ["/calibration", "/calibration/precision"] {
        assert_eq!(
            app.page(path, &judge).await.0,
            StatusCode::FORBIDDEN,
            "{path}"
        );
    }
    let (s, _, _) = app
        .post("/calibration/export", Some(&judge), "name=x", Some(ORIGIN))
        .await;
    assert_eq!(s, StatusCode::FORBIDDEN);
    assert!(!app.exports.join("x").exists());
    // The nav shows the links to those who may follow them.
    let (_, body) = app.page("/agreement", &judge).await;
    assert!(body.contains("href=\"/adjudicate\""));
    assert!(!body.contains("href=\"/calibration\""));
    let admin = app.user("root", Role::Admin).await;
    let (_, body) = app.page("/agreement", &admin).await;
    assert!(body.contains("href=\"/calibration\""));
}

#[tokio::test]
async fn agreement_page_shows_the_cores_figures() {
    let app = app(40, true).await;
    // Flag one step: it leaves agreement and the disagreement list.
    app.t
        .store
        .raw_execute(
            "INSERT INTO flags (step_id, annotator_id, reason, created_at_ms)
         SELECT 2, id, 'broken images', 0 FROM annotators WHERE name = 'ana'",
            (),
        )
        .await
        .unwrap();
    let steps = app.t.store.load_dataset().await.unwrap();
    let report = agreement(&steps, &AgreementOptions::default());
    let dis = disagreements(&steps);
    assert!(
        !dis.is_empty(),
        "the synthetic store should have disagreements"
    );
    assert_eq!(report.flagged_steps, 1);
    for role in [Role::Adjudicator, Role::Admin] {
        let u = app.user(&format!("u-{role}"), role).await;
        let (s, body) = app.page("/agreement", &u).await;
        assert_eq!(s, StatusCode::OK, "{role}");
        assert_eq!(
            data_value(&body, "kappa"),
            report.cohen_kappa.unwrap().to_string()
        );
        assert_eq!(
            text_of(&body, "kappa"),
            format!("{:.3}", report.cohen_kappa.unwrap())
        );
        assert_eq!(
            data_value(&body, "percent"),
            report.percent_agreement.unwrap().to_string()
        );
        assert_eq!(
            data_value(&body, "alpha"),
            report.krippendorff_alpha.unwrap().to_string()
        );
        assert_eq!(
            data_value(&body, "prevalence"),
            report.prevalence_bad.unwrap().to_string()
        );
        let [lo, hi] = report.cohen_kappa_ci95.unwrap();
        assert_eq!(
            text_of(&body, "kappa-ci"),
            format!("95 % interval [{lo:.3}, {hi:.3}]")
        );
        assert_eq!(text_of(&body, "items"), report.items.to_string());
        assert_eq!(text_of(&body, "flagged").trim(), "1");
        assert_eq!(text_of(&body, "pair"), "ana – ben");
        assert_eq!(
            text_of(&body, "bad-bad"),
            report.confusion.bad_bad.to_string()
        );
        assert_eq!(
            text_of(&body, "bad-not-bad"),
            report.confusion.bad_not_bad.to_string()
        );
        assert_eq!(
            text_of(&body, "not-bad-bad"),
            report.confusion.not_bad_bad.to_string()
        );
        assert_eq!(
            text_of(&body, "not-bad-not-bad"),
            report.confusion.not_bad_not_bad.to_string()
        );
        assert_eq!(text_of(&body, "disagreement-count"), dis.len().to_string());
        for d in &dis {
            assert!(body.contains(&format!("href=\"/adjudicate/steps/{}\"", d.step_id)));
        }
        assert!(
            !body.contains("href=\"/adjudicate/steps/2\""),
            "flagged step"
        );
        // Every category and the pair have a row with their κ.
        for (name, c) in &report.by_category {
            assert!(body.contains(&format!("<td>{name}</td>")), "{name}");
            if let Some(k) = c.cohen_kappa {
                assert!(body.contains(&format!("data-value=\"{k}\"")), "{name}");
            }
        }
        assert!(body.contains(&format!(
            "data-value=\"{}\"",
            report.pairs[0].figures.cohen_kappa.unwrap()
        )));
    }
}

#[tokio::test]
async fn agreement_page_with_three_annotators_lists_every_pair() {
    let app = app(16, true).await;
    for sql in [
        "INSERT INTO annotators (name, role, token_sha256, created_at_ms) VALUES ('cy', 'annotator', 'not-a-token', 0)",
        "INSERT INTO labels (frontier_id, annotator_id, label, updated_at_ms)
         SELECT l.frontier_id, (SELECT id FROM annotators WHERE name = 'cy'),
                CASE WHEN l.frontier_id % 3 = 0 THEN 'bad' ELSE l.label END, 0
         FROM labels l JOIN annotators a ON a.id = l.annotator_id
         WHERE a.name = 'ana' AND l.frontier_id IN (SELECT id FROM frontiers WHERE step_id <= 6)",
    ] {
        app.t.store.raw_execute(sql, ()).await.unwrap();
    }
    let steps = app.t.store.load_dataset().await.unwrap();
    let report = agreement(&steps, &AgreementOptions::default());
    assert_eq!(report.pairs.len(), 3);
    let judge = app.user("judge", Role::Adjudicator).await;
    let (s, body) = app.page("/agreement", &judge).await;
    assert_eq!(s, StatusCode::OK);
    assert_eq!(text_of(&body, "all-annotators"), "ana, ben, cy");
    for p in &report.pairs {
        assert!(body.contains(&format!("<td>{} – {}</td>", p.a, p.b)));
    }
    assert_eq!(
        data_value(&body, "alpha"),
        report.krippendorff_alpha.unwrap().to_string()
    );
    assert_eq!(
        data_value(&body, "kappa"),
        report.cohen_kappa.unwrap().to_string()
    );
}

#[tokio::test]
async fn agreement_page_with_no_labels_says_undefined() {
    let app = app(4, false).await;
    let judge = app.user("judge", Role::Adjudicator).await;
    let (s, body) = app.page("/agreement", &judge).await;
    assert_eq!(s, StatusCode::OK);
    assert_eq!(text_of(&body, "kappa"), "undefined");
    assert!(body.contains("fewer than two annotators have labels"));
    assert!(body.contains("id=\"no-pair\""));
}

/// An adjudicator sees a step's labels only once it has all its annotators. The
/// attack: the adjudicator opened a step ana alone had labelled, read her labels, and could have
/// labelled it the same (labelling is refused to adjudicators too: `web::accounts_that_see_...`).
#[tokio::test]
async fn adjudication_waits_for_all_the_step_annotators() {
    use ptp_calib::store::save::{SaveRequest, Source};
    let app = app(6, false).await;
    let judge = app.user("judge", Role::Adjudicator).await;
    let ana = app.user("ana", Role::Annotator).await;
    let ben = app.user("ben", Role::Annotator).await;
    let save = |who: i64, bad: &[&str]| SaveRequest {
        step_id: 1,
        annotator: who,
        per_step: 3,
        bad: bad.iter().map(|s| s.to_string()).collect(),
        unsure: Vec::new(),
        step_unsure: false,
        note: None,
        flag: None,
        source: Source::Web,
    };
    // Each annotator saves the step the queue gives them.
    assert_eq!(app.t.store.next_step(ana.id, 3).await.unwrap(), Some(1));
    app.t.store.save_labels(save(ana.id, &["A"])).await.unwrap();
    let (s, body) = app.page("/adjudicate/steps/1", &judge).await;
    assert_eq!(s, StatusCode::CONFLICT, "{body}");
    assert!(body.contains("1 of the 2 annotators"), "{body}");
    assert!(
        !body.contains("ana"),
        "no name or label before the step is full: {body}"
    );
    // A decision posted for it is refused the same way, and writes nothing.
    let form = format!("label-{}=bad", app.frontier(1, "A").await);
    let (s, _, _) = app
        .post("/adjudicate/steps/1", Some(&judge), &form, Some(ORIGIN))
        .await;
    assert_eq!(s, StatusCode::CONFLICT);
    assert_eq!(app.count("SELECT COUNT(*) FROM adjudications").await, 0);

    // ben disagrees on A and B: the step is full, disputed, listed and open.
    assert_eq!(app.t.store.next_step(ben.id, 3).await.unwrap(), Some(1));
    app.t.store.save_labels(save(ben.id, &["B"])).await.unwrap();
    let (s, body) = app.page("/adjudicate", &judge).await;
    assert_eq!(s, StatusCode::OK);
    assert!(body.contains("href=\"/adjudicate/steps/1\""), "{body}");
    let (s, body) = app.page("/adjudicate/steps/1", &judge).await;
    assert_eq!(s, StatusCode::OK);
    assert!(said_by(&body, "ana") && said_by(&body, "ben"));

    // Where a step needs three annotators, two are not enough.
    let three = web::router(AppState::new(app.t.store.clone(), WebConfig::per_step(3)));
    let get = |path: &str| {
        Request::get(path)
            .header(header::COOKIE, &judge.cookie)
            .body(Body::empty())
            .unwrap()
    };
    let r = three
        .clone()
        .oneshot(get("/adjudicate/steps/1"))
        .await
        .unwrap();
    assert_eq!(r.status(), StatusCode::CONFLICT);
    let r = three.oneshot(get("/adjudicate")).await.unwrap();
    let body = axum::body::to_bytes(r.into_body(), usize::MAX)
        .await
        .unwrap();
    assert!(!String::from_utf8_lossy(&body).contains("/adjudicate/steps/1"));
}

#[tokio::test]
async fn adjudication_queue_view_and_decisions() {
    let app = app(24, true).await;
    let judge = app.user("judge", Role::Adjudicator).await;
    let steps = app.t.store.load_dataset().await.unwrap();
    let dis = disagreements(&steps);
    let d = &dis[0];
    let step = steps.iter().find(|s| s.step_id == d.step_id).unwrap();
    let agreed = step
        .frontiers
        .iter()
        .find(|f| f.labels.iter().all(|(_, l)| *l == f.labels[0].1))
        .map(|f| f.frontier_id);

    // The queue lists the step; HTML in the question is text.
    app.t
        .store
        .raw_execute(
            "UPDATE episodes SET question = '<script>alert(1)</script> where?'",
            (),
        )
        .await
        .unwrap();
    let (s, body) = app.page("/adjudicate", &judge).await;
    assert_eq!(s, StatusCode::OK);
    assert!(body.contains(&format!("href=\"/adjudicate/steps/{}\"", d.step_id)));
    assert!(!body.contains("<script>alert(1)"));
    assert!(body.contains("&#60;script&#62;alert(1)&#60;/script&#62; where?"));

    // The step view: both names and labels side by side, radio buttons for disputed frontiers.
    let path = format!("/adjudicate/steps/{}", d.step_id);
    let (s, body) = app.page(&path, &judge).await;
    assert_eq!(s, StatusCode::OK);
    assert!(said_by(&body, "ana") && said_by(&body, "ben"));
    assert!(body.contains(&format!("name=\"label-{}\"", d.frontier_id)));
    assert!(!body.contains("<script>alert(1)"));
    if let Some(a) = agreed {
        assert!(!body.contains(&format!("name=\"label-{a}\"")));
    }

    // A cross-origin POST is refused and writes nothing.
    let form = format!(
        "label-{id}=bad&note-{id}=%3Cscript%3Ealert(2)%3C%2Fscript%3E&then=stay",
        id = d.frontier_id
    );
    for origin in [Some("http://evil.example"), None] {
        let (s, _, _) = app.post(&path, Some(&judge), &form, origin).await;
        assert_eq!(s, StatusCode::FORBIDDEN, "{origin:?}");
    }
    assert_eq!(app.count("SELECT COUNT(*) FROM adjudications").await, 0);

    // The decision is written with its history.
    let (s, h, _) = app.post(&path, Some(&judge), &form, Some(ORIGIN)).await;
    assert_eq!(s, StatusCode::SEE_OTHER);
    assert_eq!(h[header::LOCATION], format!("{path}?saved=1"));
    let row: (String, i64, Option<String>) = app
        .t
        .store
        .raw_row(
            "SELECT label, adjudicator_id, note FROM adjudications WHERE frontier_id = ?",
            (d.frontier_id,),
        )
        .await
        .unwrap();
    assert_eq!(
        row,
        (
            "bad".into(),
            judge.id,
            Some("<script>alert(2)</script>".into())
        )
    );
    assert_eq!(
        app.count("SELECT COUNT(*) FROM adjudication_history").await,
        1
    );
    // The same again changes nothing; a new label appends history.
    let (s, h, _) = app.post(&path, Some(&judge), &form, Some(ORIGIN)).await;
    assert_eq!(s, StatusCode::SEE_OTHER);
    assert_eq!(h[header::LOCATION], format!("{path}?saved=0"));
    let relabel = form.replace("=bad", "=not_bad");
    app.post(&path, Some(&judge), &relabel, Some(ORIGIN)).await;
    assert_eq!(
        app.count("SELECT COUNT(*) FROM adjudication_history").await,
        2
    );

    // The note renders as text (askama escapes `<` as `&#60;`).
    let (_, body) = app.page(&format!("{path}?saved=1"), &judge).await;
    assert!(!body.contains("<script>alert(2)"));
    assert!(body.contains("&#60;script&#62;alert(2)&#60;/script&#62;"));
    assert!(body.contains("saved ✓"));
    assert!(body.contains("decided by <bdi>judge at "));

    // A frontier the annotators agree on: 409, nothing written.
    if let Some(a) = agreed {
        let (s, _, b) = app
            .post(&path, Some(&judge), &format!("label-{a}=bad"), Some(ORIGIN))
            .await;
        assert_eq!(s, StatusCode::CONFLICT, "{b}");
        assert!(b.contains("not disputed"));
    }
    // A frontier of another step: 422; an unknown step: 404; nothing chosen: 422.
    let other = dis.iter().find(|o| o.step_id != d.step_id).unwrap();
    let (s, _, _) = app
        .post(
            &path,
            Some(&judge),
            &format!("label-{}=bad", other.frontier_id),
            Some(ORIGIN),
        )
        .await;
    assert_eq!(s, StatusCode::UNPROCESSABLE_ENTITY);
    let (s, _, _) = app
        .post(&path, Some(&judge), "then=next", Some(ORIGIN))
        .await;
    assert_eq!(s, StatusCode::UNPROCESSABLE_ENTITY);
    let (s, _, _) = app
        .post(
            "/adjudicate/steps/999999",
            Some(&judge),
            "label-1=bad",
            Some(ORIGIN),
        )
        .await;
    assert_eq!(s, StatusCode::NOT_FOUND);
    assert_eq!(
        app.page("/adjudicate/steps/999999", &judge).await.0,
        StatusCode::NOT_FOUND
    );
    // A note over the limit: 422.
    let long = "x".repeat(2001);
    let (s, _, _) = app
        .post(
            &path,
            Some(&judge),
            &format!("label-{id}=bad&note-{id}={long}", id = d.frontier_id),
            Some(ORIGIN),
        )
        .await;
    assert_eq!(s, StatusCode::UNPROCESSABLE_ENTITY);
    assert_eq!(
        app.count("SELECT COUNT(*) FROM adjudication_history").await,
        2
    );

    // Deciding every disputed frontier of the step takes it out of the queue; "save & next"
    // goes on to another queued step; an admin may adjudicate too.
    let admin = app.user("root", Role::Admin).await;
    let all: Vec<String> = dis
        .iter()
        .filter(|o| o.step_id == d.step_id)
        .map(|o| format!("label-{}=bad", o.frontier_id))
        .collect();
    let (s, h, _) = app
        .post(
            &path,
            Some(&admin),
            &format!("{}&then=next", all.join("&")),
            Some(ORIGIN),
        )
        .await;
    assert_eq!(s, StatusCode::SEE_OTHER);
    let to = h[header::LOCATION].to_str().unwrap();
    assert!(to.starts_with("/adjudicate/steps/") && to != path, "{to}");
    let (_, body) = app.page("/adjudicate", &judge).await;
    assert!(!body.contains(&format!("href=\"{path}\"")));
    let (_, body) = app.page("/adjudicate?all=1", &judge).await;
    assert!(body.contains(&format!("href=\"{path}\"")));
}

#[tokio::test]
async fn export_button_writes_the_folder_once() {
    let app = app(40, true).await;
    let admin = app.user("root", Role::Admin).await;
    let (s, _, body) = app
        .post(
            "/calibration/export",
            Some(&admin),
            "name=first&policy=both&by_category=1&target=0.02",
            Some(ORIGIN),
        )
        .await;
    assert_eq!(s, StatusCode::OK, "{body}");
    let out = app.exports.join("first");
    for f in [
        "pool.csv",
        "ecdf.json",
        "excluded.csv",
        "ecdf.svg",
        "manifest.json",
    ] {
        assert!(out.join(f).is_file(), "{f}");
    }
    assert!(
        std::fs::read_dir(&out).unwrap().any(|e| e
            .unwrap()
            .file_name()
            .to_string_lossy()
            .starts_with("ecdf-")),
        "per-category ECDFs"
    );
    let manifest: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("manifest.json")).unwrap()).unwrap();
    assert!(body.contains("id=\"export-done\""));
    assert!(body.contains("&#34;ptp-export&#34;"), "manifest shown");
    assert!(body.contains(&format!(
        "&#34;labels_sha256&#34;: &#34;{}&#34;",
        manifest["labels_sha256"].as_str().unwrap()
    )));

    // The same name again: a clear 409 message, the first folder untouched.
    let (s, _, body) = app
        .post(
            "/calibration/export",
            Some(&admin),
            "name=first&policy=either",
            Some(ORIGIN),
        )
        .await;
    assert_eq!(s, StatusCode::CONFLICT);
    assert!(body.contains("id=\"export-error\""));
    assert!(body.contains("already exists; choose a new output folder"));
    let again: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("manifest.json")).unwrap()).unwrap();
    assert_eq!(again["policy"], "both");

    // A name that is not one plain folder name: 422, nothing written outside.
    for bad in ["..%2Fescape", ".hidden", "a%2Fb", ""] {
        let (s, _, _) = app
            .post(
                "/calibration/export",
                Some(&admin),
                &format!("name={bad}&policy=both"),
                Some(ORIGIN),
            )
            .await;
        assert_eq!(s, StatusCode::UNPROCESSABLE_ENTITY, "{bad}");
    }
    assert!(!app.t.dir.path().join("escape").exists());
    // Cross-origin: refused.
    let (s, _, _) = app
        .post(
            "/calibration/export",
            Some(&admin),
            "name=second&policy=both",
            Some("http://evil.example"),
        )
        .await;
    assert_eq!(s, StatusCode::FORBIDDEN);
    assert!(!app.exports.join("second").exists());
}

#[tokio::test]
async fn export_of_an_empty_pool_is_422_and_leaves_nothing() {
    let app = app(4, false).await;
    let admin = app.user("root", Role::Admin).await;
    let (s, _, body) = app
        .post(
            "/calibration/export",
            Some(&admin),
            "name=empty&policy=both",
            Some(ORIGIN),
        )
        .await;
    assert_eq!(s, StatusCode::UNPROCESSABLE_ENTITY);
    assert!(body.contains("is empty"), "{body}");
    assert!(!app.exports.join("empty").exists());
    let leftovers = std::fs::read_dir(&app.exports)
        .map(|d| d.count())
        .unwrap_or(0);
    assert_eq!(leftovers, 0);
}

#[tokio::test]
async fn calibration_figures_match_dkw() {
    let app = app(40, true).await;
    let admin = app.user("root", Role::Admin).await;
    let steps = app.t.store.load_dataset().await.unwrap();
    for (policy, name, target) in [
        (Policy::Both, "both", 0.02),
        (Policy::Either, "either", 0.05),
        (Policy::Adjudicated, "adjudicated", 0.1),
    ] {
        let want = policy_precision(&steps, policy, target).unwrap();
        assert!(want.n > 0);
        let (s, body) = app
            .page(
                &format!("/calibration?policy={name}&target={target}"),
                &admin,
            )
            .await;
        assert_eq!(s, StatusCode::OK);
        assert_eq!(text_of(&body, "pool-n"), want.n.to_string());
        assert_eq!(
            data_value(&body, "epsilon"),
            dkw_epsilon(want.n).to_string()
        );
        assert_eq!(
            text_of(&body, "epsilon"),
            format!("{:.4}", dkw_epsilon(want.n))
        );
        assert_eq!(text_of(&body, "n-needed"), dkw_n_for(target).to_string());
        assert_eq!(
            text_of(&body, "more-needed"),
            dkw_n_for(target).saturating_sub(want.n).to_string()
        );
        assert!(body.contains(&format!("<option value=\"{name}\" selected>")));
        // The live endpoint gives the same numbers.
        let (s, _, json) = app
            .get(
                &format!("/calibration/precision?policy={name}&target={target}"),
                Some(&admin),
            )
            .await;
        assert_eq!(s, StatusCode::OK);
        let v: serde_json::Value = serde_json::from_str(&json).unwrap();
        assert_eq!(v["n"], want.n);
        assert_eq!(v["epsilon"].as_f64(), Some(dkw_epsilon(want.n)));
        assert_eq!(v["n_needed"], dkw_n_for(target));
        assert_eq!(v["more_needed"], want.more_needed);
    }
    // The default target is 0.02.
    let (_, body) = app.page("/calibration", &admin).await;
    assert_eq!(text_of(&body, "n-needed"), dkw_n_for(0.02).to_string());
    for bad in ["0", "-1", "2", "abc"] {
        let (s, _) = app
            .page(&format!("/calibration?target={bad}"), &admin)
            .await;
        assert_eq!(s, StatusCode::UNPROCESSABLE_ENTITY, "{bad}");
    }
    let (s, _) = app.page("/calibration?policy=most", &admin).await;
    assert_eq!(s, StatusCode::UNPROCESSABLE_ENTITY);
}

/// The cell of class `class` in the table row that starts with `row` (up to `</tr>`).
fn cell_in_row(body: &str, row: &str, class: &str) -> String {
    let at = body
        .find(row)
        .unwrap_or_else(|| panic!("no row {row:?} in the page"));
    let tr = &body[at..at + body[at..].find("</tr>").unwrap()];
    let c = tr
        .find(&format!("class=\"{class}\""))
        .unwrap_or_else(|| panic!("no .{class} in {tr}"));
    let start = c + tr[c..].find('>').unwrap() + 1;
    tr[start..start + tr[start..].find("</td>").unwrap()].to_string()
}

/// Sets when `who` first saved `step` and how long it took them.
async fn set_work(app: &App, step: i64, who: i64, at_ms: i64, seconds: f64) {
    app.t
        .store
        .raw_execute(
            "UPDATE step_work SET first_saved_at_ms = ?, last_saved_at_ms = ?, seconds_spent = ? \
             WHERE step_id = ? AND annotator_id = ?",
            (at_ms, at_ms, seconds, step, who),
        )
        .await
        .unwrap();
}

async fn save(app: &App, step: i64, who: i64, bad: &[&str]) {
    use ptp_calib::store::save::{SaveRequest, Source};
    // Saves follow the queue: the step is handed to `who` first.
    app.t.store.give_step(step, who).await.unwrap();
    app.t
        .store
        .save_labels(SaveRequest {
            step_id: step,
            annotator: who,
            per_step: 2,
            bad: bad.iter().map(|s| s.to_string()).collect(),
            unsure: Vec::new(),
            step_unsure: false,
            note: None,
            flag: None,
            source: Source::Web,
        })
        .await
        .unwrap();
}

#[tokio::test]
async fn progress_shows_steps_per_hour_time_per_step_days_and_the_expected_finish() {
    use ptp_calib::calib::throughput::{DAY_MS, day_text};
    let app = app(12, false).await;
    let admin = app.user("root", Role::Admin).await;
    let ana = app.user("ana", Role::Annotator).await;
    let ben = app.user("ben", Role::Annotator).await;
    let (_, body) = app.page("/progress", &admin).await;
    assert!(
        text_of(&body, "forecast").contains("No step is finished yet"),
        "{body}"
    );
    let today = ptp_calib::provenance::now_ms().div_euclid(DAY_MS);
    let yesterday = (today - 1) * DAY_MS + 3_600_000;
    // ana, yesterday: 30, 60 and 90 s, and a step left open for two hours; ben, today: 20, 40 s.
    for (step, secs) in [(1, 30.0), (2, 60.0), (3, 90.0), (4, 7200.0)] {
        save(&app, step, ana.id, &["A"]).await;
        set_work(&app, step, ana.id, yesterday + step * 1000, secs).await;
    }
    for (step, secs) in [(1, 20.0), (2, 40.0)] {
        save(&app, step, ben.id, &[]).await;
        set_work(&app, step, ben.id, today * DAY_MS + step * 1000, secs).await;
    }
    let (s, body) = app.page("/progress", &admin).await;
    assert_eq!(s, StatusCode::OK);
    // Steps (not the 4 frontier labels of each) per hour of capped time: 4 steps in
    // 30 + 60 + 90 + 600 s; ben 2 in 60 s; everyone 6 in 840 s.
    let ana_row = "<tr data-annotator=\"ana\"";
    let ben_row = "<tr data-annotator=\"ben\"";
    assert_eq!(cell_in_row(&body, ana_row, "per-hour"), "18.5");
    assert_eq!(cell_in_row(&body, ben_row, "per-hour"), "120.0");
    assert_eq!(cell_in_row(&body, ana_row, "median"), "75.0");
    assert_eq!(cell_in_row(&body, ben_row, "median"), "30.0");
    assert_eq!(text_of(&body, "overall-per-hour"), "25.7");
    assert_eq!(text_of(&body, "overall-median"), "50.0");
    assert!(
        cell_in_row(&body, ana_row, "histogram").contains(
            "aria-label=\"time per step: &#60;5 s: 0, 5–10 s: 0, 10–20 s: 0, 20–30 s: 0, \
             30 s–1 min: 1, 1–2 min: 2, 2–5 min: 0, ≥5 min: 1\""
        ),
        "{}",
        cell_in_row(&body, ana_row, "histogram")
    );
    // Per day, newest first.
    let y = day_text(today - 1);
    let t = day_text(today);
    assert_eq!(
        cell_in_row(&body, &format!("<tr data-day=\"{y}\""), "day-steps"),
        "4"
    );
    assert_eq!(
        cell_in_row(&body, &format!("<tr data-day=\"{t}\""), "day-steps"),
        "2"
    );
    assert!(body.find(&format!("data-day=\"{t}\"")) < body.find(&format!("data-day=\"{y}\"")));
    // 24 steps of work, 6 done: 18 left at 3 a day (6 steps over the 2 days since labelling
    // began) is 6 more days.
    let f = text_of(&body, "forecast");
    assert!(
        f.starts_with("18 steps of work left (each step needs 2 annotators)"),
        "{f}"
    );
    assert!(
        f.contains("the last 2 days (3.0 steps a day), about 6.0 days more"),
        "{f}"
    );
    assert_eq!(text_of(&body, "finish-date"), day_text(today + 6));
}

#[tokio::test]
async fn agreement_page_has_intervals_the_adjudication_days_and_who_said_what() {
    use ptp_calib::calib::drift::drift_by_day;
    use ptp_calib::calib::throughput::{DAY_MS, day_text};
    use ptp_calib::store::adjudication::Decision;
    let app = app(40, true).await;
    let judge = app.user("judge", Role::Adjudicator).await;
    let steps = app.t.store.load_dataset().await.unwrap();
    let dis = disagreements(&steps);
    // Three decisions: bad each time.
    app.t
        .store
        .decide_all(
            judge.id,
            dis.iter()
                .take(3)
                .map(|d| Decision {
                    frontier_id: d.frontier_id,
                    label: ptp_calib::calib::policy::Label::Bad,
                    note: None,
                })
                .collect(),
        )
        .await
        .unwrap();
    // ana's first 10 steps the day before yesterday, the next 10 yesterday.
    let today = ptp_calib::provenance::now_ms().div_euclid(DAY_MS);
    for step in 1..=20i64 {
        let day = if step <= 10 { today - 2 } else { today - 1 };
        app.t
            .store
            .raw_execute(
                "INSERT INTO step_work (step_id, annotator_id, opened_at_ms, first_saved_at_ms, \
                 last_saved_at_ms, seconds_spent) \
                 SELECT ?1, id, ?2, ?2, ?2, 12.0 FROM annotators WHERE name = 'ana'",
                (step, day * DAY_MS + step * 1000),
            )
            .await
            .unwrap();
    }
    let steps = app.t.store.load_dataset().await.unwrap();
    let report = agreement(&steps, &AgreementOptions::default());
    let (s, body) = app.page("/agreement", &judge).await;
    assert_eq!(s, StatusCode::OK);
    // Every category's κ interval.
    assert!(!report.by_category.is_empty());
    for (name, c) in &report.by_category {
        let [lo, hi] = c.cohen_kappa_ci95.expect("an interval");
        assert_eq!(
            cell_in_row(&body, &format!("<tr><td>{name}</td>"), "kappa-ci"),
            format!("[{lo:.3}, {hi:.3}]"),
            "{name}"
        );
    }
    let p = &report.pairs[0];
    let [lo, hi] = p.figures.cohen_kappa_ci95.unwrap();
    assert_eq!(
        cell_in_row(
            &body,
            &format!("<tr><td>{} – {}</td>", p.a, p.b),
            "kappa-ci"
        ),
        format!("[{lo:.3}, {hi:.3}]")
    );
    // Each annotator against the adjudication.
    let decided: u64 = report.versus_adjudicated.iter().map(|v| v.decided).sum();
    assert_eq!(
        decided, 6,
        "three decisions, each on a frontier both labelled"
    );
    for v in &report.versus_adjudicated {
        let row = format!("<tr data-annotator=\"{}\"><td><bdi>", v.annotator);
        let versus = &body[body.find("id=\"versus\"").unwrap()..];
        assert_eq!(cell_in_row(versus, &row, "decided"), v.decided.to_string());
        assert!(
            cell_in_row(versus, &row, "upheld").starts_with(&v.upheld.to_string()),
            "{}",
            v.annotator
        );
        assert_eq!(
            cell_in_row(versus, &row, "items"),
            v.figures.items.to_string()
        );
    }
    // Agreement by day: ana's two days.
    let work = app.t.store.work_log().await.unwrap();
    let days = drift_by_day(&steps, &work);
    assert_eq!(days.len(), 2);
    for d in &days {
        let at = body
            .find(&format!(
                "data-annotator=\"ana\" data-day=\"{}\"",
                day_text(d.day)
            ))
            .unwrap();
        let row = &body[at..at + body[at..].find("</tr>").unwrap()];
        assert!(row.contains("<td>10</td>"), "{row}");
        assert!(
            row.contains(&format!("data-value=\"{}\"", d.agreement.unwrap())),
            "{row}"
        );
    }
    // Who said what in each disagreement.
    for d in dis.iter().take(5) {
        let said: Vec<String> = d
            .labels
            .iter()
            .map(|(n, l)| {
                let (text, class) = if l.is_bad() {
                    ("bad", "is-bad")
                } else {
                    ("not bad", "is-ok")
                };
                format!(
                    "<span class=\"who\" data-annotator=\"{n}\"><bdi>{n}</bdi>: <span class=\"{class}\">{text}</span></span>"
                )
            })
            .collect();
        assert!(body.contains(&said.join(" · ")), "{said:?}");
    }
    assert!(
        !body.contains("<td>2</td><td>open"),
        "no bare count of annotators"
    );
}

#[tokio::test]
async fn agreement_downloads_as_json_and_csv_for_reviewers_only() {
    use ptp_calib::web::agreement::CSV_HEADER;
    let app = app(24, true).await;
    let judge = app.user("judge", Role::Adjudicator).await;
    let ann = app.user("ann", Role::Annotator).await;
    let steps = app.t.store.load_dataset().await.unwrap();
    let report = agreement(&steps, &AgreementOptions::default());
    let (s, h, body) = app.get("/agreement.json", Some(&judge)).await;
    assert_eq!(s, StatusCode::OK);
    assert_eq!(
        h[header::CONTENT_DISPOSITION],
        "attachment; filename=\"agreement.json\""
    );
    let got: serde_json::Value = serde_json::from_str(&body).unwrap();
    assert_eq!(got, serde_json::to_value(&report).unwrap());
    let (s, h, body) = app.get("/agreement.csv", Some(&judge)).await;
    assert_eq!(s, StatusCode::OK);
    assert!(
        h[header::CONTENT_TYPE]
            .to_str()
            .unwrap()
            .starts_with("text/csv")
    );
    let mut r = csv::Reader::from_reader(body.as_bytes());
    assert_eq!(r.headers().unwrap(), CSV_HEADER.as_slice());
    let rows: Vec<csv::StringRecord> = r.records().map(Result::unwrap).collect();
    assert_eq!(
        rows.len(),
        1 + report.pairs.len() + report.by_category.len() + report.versus_adjudicated.len()
    );
    assert_eq!(&rows[0][0], "top");
    assert_eq!(&rows[0][1], "ana – ben");
    assert_eq!(rows[0][2].parse::<u64>().unwrap(), report.items);
    assert_eq!(
        rows[0][5].parse::<f64>().unwrap(),
        report.cohen_kappa.unwrap()
    );
    let [lo, hi] = report.cohen_kappa_ci95.unwrap();
    assert_eq!(rows[0][6].parse::<f64>().unwrap(), lo);
    assert_eq!(rows[0][7].parse::<f64>().unwrap(), hi);
    assert_eq!(rows[0][9].parse::<u64>().unwrap(), report.confusion.bad_bad);
    let cats: Vec<&str> = rows
        .iter()
        .filter(|r| &r[0] == "category")
        .map(|r| &r[1])
        .collect();
    assert_eq!(
        cats,
        report
            .by_category
            .keys()
            .map(String::as_str)
            .collect::<Vec<_>>()
    );
    for (row, (_, c)) in rows
        .iter()
        .filter(|r| &r[0] == "category")
        .zip(&report.by_category)
    {
        assert_eq!(row[6].parse::<f64>().ok(), c.cohen_kappa_ci95.map(|x| x[0]));
    }
    // The page links both; annotators get neither, a browser without a session the login.
    let (_, page) = app.page("/agreement", &judge).await;
    assert!(page.contains("href=\"/agreement.json\"") && page.contains("href=\"/agreement.csv\""));
    for path in ["/agreement.json", "/agreement.csv"] {
        let (s, _, b) = app.get(path, Some(&ann)).await;
        assert_eq!(s, StatusCode::FORBIDDEN, "{path}");
        assert!(!b.contains("cohen_kappa"), "{path}");
        let (s, h, _) = app.get(path, None).await;
        assert!(s.is_redirection(), "{path}");
        assert_eq!(h[header::LOCATION], "/login");
    }
}

#[tokio::test]
async fn calibration_shows_score_histograms_and_gives_the_ecdf_alone_to_admins_only() {
    use ptp_calib::calib::distribution::score_histograms;
    use ptp_calib::calib::ecdf::Ecdf;
    let app = app(40, true).await;
    let admin = app.user("root", Role::Admin).await;
    let judge = app.user("judge", Role::Adjudicator).await;
    let ann = app.user("ann", Role::Annotator).await;
    let steps = app.t.store.load_dataset().await.unwrap();
    for (policy, name) in [(Policy::Both, "both"), (Policy::Either, "either")] {
        let (s, h, body) = app
            .get(
                &format!("/calibration/ecdf.json?policy={name}"),
                Some(&admin),
            )
            .await;
        assert_eq!(s, StatusCode::OK, "{body}");
        assert_eq!(
            h[header::CONTENT_DISPOSITION],
            format!("attachment; filename=\"ecdf-{name}.json\"")
        );
        // The export's ecdf.json: the same pool, loadable as the agent loads it.
        let (ecdf, artifact) = Ecdf::from_artifact_json(&body).unwrap();
        let export = ptp_calib::export::build_now(&steps, policy, false).unwrap();
        let (_, want) = export.files.iter().find(|(n, _)| n == "ecdf.json").unwrap();
        let (want_ecdf, _) = Ecdf::from_artifact_json(std::str::from_utf8(want).unwrap()).unwrap();
        assert_eq!(ecdf.scores(), want_ecdf.scores());
        assert_eq!(artifact.source["policy"], name);
        // The histograms: the same counts as the core's, bad and not bad, argmax last.
        let hist = score_histograms(&steps, policy);
        let (_, page) = app
            .page(&format!("/calibration?policy={name}"), &admin)
            .await;
        let counts = |class: &str| -> Vec<u64> {
            page.match_indices(&format!("<td class=\"{class}\">"))
                .map(|(i, m)| {
                    let rest = &page[i + m.len()..];
                    rest[..rest.find('<').unwrap()].parse().unwrap()
                })
                .collect()
        };
        let mut bad = hist.bad.clone();
        bad.push(hist.bad_argmax);
        let mut not_bad = hist.not_bad.clone();
        not_bad.push(hist.not_bad_argmax);
        assert_eq!(counts("bad-count"), bad, "{name}");
        assert_eq!(counts("not-bad-count"), not_bad, "{name}");
        assert!(bad.iter().sum::<u64>() > 0 && not_bad.iter().sum::<u64>() > 0);
        assert!(page.contains("id=\"hist-bad\"") && page.contains("id=\"hist-not-bad\""));
        assert!(page.contains(&format!("href=\"/calibration/ecdf.json?policy={name}\"")));
    }
    // Scores never reach an annotator, nor an adjudicator: every calibration route is refused
    // and says nothing of the pool.
    let pooled = format!(
        "{}",
        steps
            .iter()
            .flat_map(|s| &s.frontiers)
            .find(|f| f.score < 1.0)
            .unwrap()
            .score
    );
    for u in [&ann, &judge] {
        for path in [
            "/calibration",
            "/calibration/ecdf.json?policy=both",
            "/calibration/ecdf.svg?policy=both",
            "/calibration/precision",
            "/calibration/export.tar?name=x",
        ] {
            let (s, _, b) = app.get(path, Some(u)).await;
            assert_eq!(s, StatusCode::FORBIDDEN, "{path}");
            for secret in ["ptp-ecdf", "hist-bad", "bad-count", pooled.as_str()] {
                assert!(!b.contains(secret), "{path} shows {secret}");
            }
        }
    }
    // An empty pool has no ECDF: 422 naming the policy.
    let empty = self::app(4, false).await;
    let root = empty.user("root", Role::Admin).await;
    let (s, _, b) = empty
        .get("/calibration/ecdf.json?policy=both", Some(&root))
        .await;
    assert_eq!(s, StatusCode::UNPROCESSABLE_ENTITY, "{b}");
    assert!(b.contains("empty"), "{b}");
}

#[tokio::test]
async fn adjudication_page_draws_the_step_map_and_answers_the_script_in_json() {
    let app = app(6, false).await;
    crate::browser_page::with_maps(&app.t).await;
    let judge = app.user("judge", Role::Adjudicator).await;
    let ana = app.user("ana", Role::Annotator).await;
    let ben = app.user("ben", Role::Annotator).await;
    for step in [1, 2] {
        save(&app, step, ana.id, &["A", "C"]).await;
        save(&app, step, ben.id, &["A", "B"]).await;
    }
    let (s, body) = app.page("/adjudicate/steps/1", &judge).await;
    assert_eq!(s, StatusCode::OK);
    // The step page's map: the cropped SVG over the coloured grid, badges, the legend; never
    // the logger's raw map image.
    assert!(body.contains("<svg class=\"map-svg\" id=\"map\""), "{body}");
    assert!(body.contains("href=\"/grids/"));
    assert!(body.contains("id=\"legend\""));
    assert!(!body.contains("<img class=\"map-img\""));
    for (letter, disputed) in [("A", false), ("B", true), ("C", true), ("D", false)] {
        let class = if disputed {
            "marker disputed"
        } else {
            "marker"
        };
        assert!(
            body.contains(&format!("<g class=\"{class}\" id=\"marker-{letter}\"")),
            "{letter}"
        );
    }
    // One numbering, from 1, and a short episode label.
    assert!(body.contains("step 1 of "), "{body}");
    assert!(said_by(&body, "ana") && said_by(&body, "ben"));
    // The script's save: JSON, never a redirect.
    let b = app.frontier(1, "B").await;
    let form = format!("label-{b}=bad&then=next");
    let json = |cookie: Option<&str>, body: String| {
        let mut req = Request::post("/adjudicate/steps/1")
            .header(header::HOST, HOST)
            .header(header::ORIGIN, ORIGIN)
            .header(header::ACCEPT, "application/json")
            .header(header::CONTENT_TYPE, "application/x-www-form-urlencoded");
        if let Some(c) = cookie {
            req = req.header(header::COOKIE, c);
        }
        req.body(Body::from(body)).unwrap()
    };
    let (s, _, answer) = app.send(json(Some(&judge.cookie), form.clone())).await;
    assert_eq!(s, StatusCode::OK, "{answer}");
    let v: serde_json::Value = serde_json::from_str(&answer).unwrap();
    assert_eq!(
        v,
        serde_json::json!({"changed": 1, "next": "/adjudicate/steps/2"})
    );
    // Nothing chosen: 422 naming the field; no session: 401, in the same shape.
    let (s, _, answer) = app
        .send(json(Some(&judge.cookie), "then=next".into()))
        .await;
    assert_eq!(s, StatusCode::UNPROCESSABLE_ENTITY);
    let v: serde_json::Value = serde_json::from_str(&answer).unwrap();
    assert_eq!(v["field"], "label");
    let (s, h, answer) = app.send(json(None, form)).await;
    assert_eq!(s, StatusCode::UNAUTHORIZED, "{answer}");
    assert!(h.get(header::LOCATION).is_none());
    assert!(serde_json::from_str::<serde_json::Value>(&answer).unwrap()["error"].is_string());
}

// ---------------------------------------------------------------------------------------------
// Real browser (chromium + chromedriver, skipped with a notice when missing, like browser.rs):
// keyboard adjudication and the live calibration figures.

mod browser {
    use super::*;
    use fantoccini::Client;
    use fantoccini::key::Key;
    use serde_json::{Value, json};

    use crate::browser::{driver, poll, press};

    async fn state(c: &Client) -> Value {
        c.execute(
            "function t(id) { var e = document.getElementById(id); return e ? e.textContent : null; } \
             var cur = document.querySelector('.adj-card.current'); \
             return { path: location.pathname, search: location.search, \
               marker: window.ptpNoReload || null, ready: document.readyState, \
               current: cur ? cur.dataset.letter : null, \
               checked: Array.prototype.map.call(document.querySelectorAll('input[type=radio]:checked'), \
                 function (e) { return e.name + '=' + e.value; }), \
               n_needed: t('n-needed'), more_needed: t('more-needed'), pool_n: t('pool-n') };",
            vec![],
        )
        .await
        .unwrap_or(Value::Null)
    }

    async fn wait_for(c: &Client, what: &str, ok: impl Fn(&Value) -> bool) -> Value {
        poll(what, || state(c), ok).await
    }

    #[cfg_attr(
        ptp_no_browser,
        ignore = "needs chromium and chromedriver (apt-get install chromium chromium-driver)"
    )]
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn adjudicate_by_keyboard_and_live_calibration() {
        let driver = driver();
        let app = app(24, true).await;
        let token = app
            .t
            .store
            .create_account("root", Role::Admin)
            .await
            .unwrap();
        let (base, server) = serve_loopback(app.router.clone()).await;

        let steps = app.t.store.load_dataset().await.unwrap();
        let dis = disagreements(&steps);
        let d = &dis[0];
        let disputed: Vec<_> = dis.iter().filter(|o| o.step_id == d.step_id).collect();

        let c = driver.session("review").await;
        crate::browser::sign_in(&c, &format!("{base}/login?token={token}")).await;
        wait_for(&c, "the admin's landing page", |s| s["path"] == "/progress").await;
        let path = format!("/adjudicate/steps/{}", d.step_id);
        c.goto(&format!("{base}{path}")).await.unwrap();
        let s = wait_for(&c, "the step with a current frontier", |s| {
            s["current"].is_string()
        })
        .await;
        assert_eq!(s["current"], disputed[0].frontier.as_str());
        assert_eq!(s["checked"], json!([]));
        // 2 = not bad on the current frontier, then the cursor moves on; Enter saves & next.
        press(&c, &['2']).await;
        let s = wait_for(&c, "one radio checked", |s| {
            s["checked"].as_array().is_some_and(|a| a.len() == 1)
        })
        .await;
        assert_eq!(
            s["checked"],
            json!([format!("label-{}=not_bad", disputed[0].frontier_id)])
        );
        press(&c, &[Key::Enter.into()]).await;
        wait_for(&c, "the next page", |s| s["path"] != path.as_str()).await;
        let label: String = app
            .t
            .store
            .raw_scalar(
                "SELECT label FROM adjudications WHERE frontier_id = ?",
                (disputed[0].frontier_id,),
            )
            .await
            .unwrap();
        assert_eq!(label, "not_bad");

        // The calibration figures follow the form without a reload.
        c.goto(&format!("{base}/calibration")).await.unwrap();
        let s = wait_for(&c, "calibration", |s| s["n_needed"].is_string()).await;
        assert_eq!(s["n_needed"], dkw_n_for(0.02).to_string());
        c.execute(
            "window.ptpNoReload = 'kept'; \
             var t = document.getElementById('target'); t.value = '0.05'; \
             t.dispatchEvent(new Event('input')); \
             var p = document.getElementById('policy'); p.value = 'either'; \
             p.dispatchEvent(new Event('change'));",
            vec![],
        )
        .await
        .unwrap();
        let steps = app.t.store.load_dataset().await.unwrap();
        let want = policy_precision(&steps, Policy::Either, 0.05).unwrap();
        let s = wait_for(&c, "live figures for either / 0.05", |s| {
            s["n_needed"].as_str() == Some(dkw_n_for(0.05).to_string().as_str())
                && s["pool_n"].as_str() == Some(want.n.to_string().as_str())
        })
        .await;
        assert_eq!(s["more_needed"], want.more_needed.to_string());
        // A reload (or a GET form submit) would drop the page's window state and query.
        assert_eq!(s["path"], "/calibration", "no reload");
        assert_eq!(s["search"], "", "no GET submit");
        assert_eq!(s["marker"], "kept", "no reload");
        c.close().await.unwrap();
        server.abort();
    }
}
