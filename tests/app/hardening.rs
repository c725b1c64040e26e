//! The second red-team pass, in-process (`oneshot`): blindness over time (a prefetched step,
//! saves and skips on steps never given), what an annotator's progress and refusals tell her,
//! caching of pages with user data, user text isolated from the page's direction, and the
//! logged `map_image` that is never shown.

use crate::web::{App, User, app_with};
use axum::body::Body;
use axum::http::{Request, StatusCode, header};
use ptp_calib::store::Role;
use serde_json::{Value, json};

const ORIGIN: Option<&str> = Some("http://127.0.0.1:8080");

async fn prefetched(app: &App, u: &User, step: i64) -> i64 {
    let (s, body) = app.page(&format!("/steps/{step}/prefetch"), u).await;
    assert_eq!(s, StatusCode::OK, "{body}");
    let v: Value = serde_json::from_str(&body).unwrap();
    v["step_id"].as_i64().expect("a step after this one")
}

async fn shown_count(app: &App, u: &User, step: i64) -> i64 {
    app.t
        .store
        .raw_scalar(
            "SELECT count(*) FROM step_work WHERE step_id = ? AND annotator_id = ?",
            (step, u.id),
        )
        .await
        .unwrap()
}

/// The heartbeat the page sends when it shows a step.
async fn heartbeat(app: &App, u: &User, step: i64) -> StatusCode {
    app.form(&format!("/steps/{step}/lease"), u, "", ORIGIN)
        .await
        .0
}

/// `GET /steps/{id}/prefetch` leased the next step, and `/api/steps/{next}` and `/steps/{next}`
/// then showed it in full while the current step's save still recorded "no later step seen".
/// Now the view of a step prefetched behind the one on screen is not served (page, API,
/// heartbeat, save: 409) until that one is saved or skipped, so a save's "after a later step"
/// record stays true; the prefetch hands only image URLs, for the browser's cache.
#[tokio::test]
async fn a_prefetched_step_opens_only_once_the_current_one_is_saved_or_skipped() {
    let app = app_with(8, 2, None).await;
    let ana = app.user("ana", Role::Annotator).await;
    let s1 = app.next(&ana).await.unwrap();
    let s2 = prefetched(&app, &ana, s1).await;
    assert_ne!(s1, s2);
    for _ in 0..2 {
        let (st, v) = app
            .api("GET", &format!("/api/steps/{s2}"), &ana, None)
            .await;
        assert_eq!(st, StatusCode::CONFLICT, "{v}");
        assert!(v["error"].as_str().unwrap().contains("save or skip"), "{v}");
        assert!(v.get("frontiers").is_none() && v.get("question").is_none());
        let (st, html) = app.page(&format!("/steps/{s2}"), &ana).await;
        assert_eq!(st, StatusCode::CONFLICT);
        assert!(!html.contains("id=\"cards\""), "{html}");
        assert_eq!(heartbeat(&app, &ana, s2).await, StatusCode::CONFLICT);
        let (st, _) = app.put(&ana, s2, &["A"], None).await;
        assert_eq!(st, StatusCode::CONFLICT);
        // `/` and `next` stay on the step on screen.
        assert_eq!(app.page("/", &ana).await.1, format!("/steps/{s1}"));
        assert_eq!(app.next(&ana).await, Some(s1));
    }
    assert_eq!(
        shown_count(&app, &ana, s2).await,
        0,
        "nothing of s2 was shown"
    );
    // The step on screen opens as before; its save records no later step seen, truthfully.
    assert_eq!(
        app.page(&format!("/steps/{s1}"), &ana).await.0,
        StatusCode::OK
    );
    let (st, v) = app.put(&ana, s1, &["B"], None).await;
    assert_eq!(st, StatusCode::OK, "{v}");
    assert_eq!(
        app.count("SELECT count(*) FROM label_history WHERE after_later = 1")
            .await,
        0
    );
    // Saved: the prefetched step opens.
    let (st, v) = app
        .api("GET", &format!("/api/steps/{s2}"), &ana, None)
        .await;
    assert_eq!(st, StatusCode::OK, "{v}");
    assert_eq!(
        app.page(&format!("/steps/{s2}"), &ana).await.0,
        StatusCode::OK
    );
    assert_eq!(heartbeat(&app, &ana, s2).await, StatusCode::OK);
    // Skipping the step on screen opens the prefetched one too.
    let s3 = prefetched(&app, &ana, s2).await;
    assert_eq!(
        app.page(&format!("/steps/{s3}"), &ana).await.0,
        StatusCode::CONFLICT
    );
    let (st, _, body) = app
        .script_form(&format!("/steps/{s2}"), &ana, "then=skip")
        .await;
    assert_eq!(st, StatusCode::OK, "{body}");
    assert_eq!(
        app.page(&format!("/steps/{s3}"), &ana).await.0,
        StatusCode::OK
    );
    // Going back to a step saved earlier is allowed while another is on screen, and a change
    // there is recorded as made after a later step was seen.
    let (st, v) = app.put(&ana, s1, &["A"], None).await;
    assert_eq!(st, StatusCode::OK, "{v}");
    assert!(
        app.count("SELECT count(*) FROM label_history WHERE after_later = 1")
            .await
            > 0
    );
}

/// A save that moves on carries the page of the step fetched ahead (the form's `ahead`), so
/// the script swaps it in without another round trip — rendered only once the step on screen
/// is saved or skipped, exactly the page `GET /steps/{id}` then serves, and never for a step the
/// queue would not open (or for a save that stays). Mutations: rendering `ahead` before the
/// save (it would be the view of a waiting step: the blindness check above and the
/// `after_later` count here fail); dropping the field (the carried page is missing).
#[tokio::test]
async fn a_save_that_moves_on_carries_the_page_ahead_and_only_then() {
    let app = app_with(8, 2, None).await;
    let ana = app.user("ana", Role::Annotator).await;
    let s1 = app.next(&ana).await.unwrap();
    let s2 = prefetched(&app, &ana, s1).await;
    // Staying on the step: nothing ahead is rendered.
    let (st, _, body) = app
        .script_form(
            &format!("/steps/{s1}"),
            &ana,
            &format!("bad=A&then=stay&ahead={s2}"),
        )
        .await;
    assert_eq!(st, StatusCode::OK, "{body}");
    let v: Value = serde_json::from_str(&body).unwrap();
    assert!(v.get("ahead").is_none(), "{v}");
    assert_eq!(
        shown_count(&app, &ana, s2).await,
        0,
        "s2 not shown by a save that stays"
    );
    // Moving on: the answer carries s2's page, the same the server then serves.
    let (st, _, body) = app
        .script_form(
            &format!("/steps/{s1}"),
            &ana,
            &format!("bad=A&then=next&ahead={s2}"),
        )
        .await;
    assert_eq!(st, StatusCode::OK, "{body}");
    let v: Value = serde_json::from_str(&body).unwrap();
    assert_eq!(v["ahead"]["step_id"], s2, "{v}");
    let html = v["ahead"]["html"].as_str().unwrap();
    assert!(
        html.contains(&format!("id=\"step\" data-step=\"{s2}\"")),
        "{html}"
    );
    assert!(html.contains("id=\"cards\""), "{html}");
    assert_eq!(
        app.count("SELECT count(*) FROM label_history WHERE after_later = 1")
            .await,
        0,
        "the save was made before the step ahead was shown"
    );
    // A step the queue has not opened to her is never carried.
    let last: i64 = app.count("SELECT max(id) FROM steps").await;
    let s3 = prefetched(&app, &ana, s2).await;
    assert_ne!(s3, last);
    let (st, _, body) = app
        .script_form(
            &format!("/steps/{s2}"),
            &ana,
            &format!("bad=B&then=next&ahead={last}"),
        )
        .await;
    assert_eq!(st, StatusCode::OK, "{body}");
    let v: Value = serde_json::from_str(&body).unwrap();
    assert!(v.get("ahead").is_none(), "a step never given: {v}");
    assert_eq!(shown_count(&app, &ana, last).await, 0);
}

/// `PUT /api/steps/8/labels` on the last step of an episode, never handed out, answered 200 and
/// then its view opened before steps 1–7; a form-post skip of a step never given answered 200.
/// Now saves and skips follow the rule of opening a step: given before (or leased), else 409,
/// and nothing is written.
#[tokio::test]
async fn saves_and_skips_need_a_step_the_queue_gave() {
    let app = app_with(16, 2, None).await;
    let ana = app.user("ana", Role::Annotator).await;
    // Step 8 closes the first episode of eight.
    let (st, v) = app.put(&ana, 8, &["A"], None).await;
    assert_eq!(st, StatusCode::CONFLICT, "{v}");
    let (st, _, body) = app.form("/steps/8", &ana, "bad=A&then=next", ORIGIN).await;
    assert_eq!(st, StatusCode::CONFLICT, "{body}");
    for skip in ["then=skip", "bad=A&then=skip"] {
        let (st, _, body) = app.script_form("/steps/8", &ana, skip).await;
        assert_eq!(st, StatusCode::CONFLICT, "{body}");
        let (st, _, body) = app.form("/steps/9", &ana, skip, ORIGIN).await;
        assert_eq!(st, StatusCode::CONFLICT, "{body}");
    }
    for table in [
        "labels",
        "step_work",
        "step_skips",
        "step_notes",
        "label_history",
    ] {
        let n: i64 = app
            .t
            .store
            .raw_scalar(
                &format!("SELECT count(*) FROM {table} WHERE annotator_id = ?"),
                (ana.id,),
            )
            .await
            .unwrap();
        assert_eq!(n, 0, "{table} written for a step never given");
    }
    assert_eq!(
        app.api("GET", "/api/steps/8", &ana, None).await.0,
        StatusCode::CONFLICT,
        "its view does not open"
    );
    // The queue's step saves; then it can be changed again (it is hers).
    let s = app.next(&ana).await.unwrap();
    assert_eq!(s, 1);
    assert_eq!(app.put(&ana, s, &["A"], None).await.0, StatusCode::OK);
    assert_eq!(app.put(&ana, s, &[], None).await.0, StatusCode::OK);
    // A step given before whose lease lapsed still saves (and skips).
    let lapse = || async {
        app.t
            .store
            .raw_execute(
                "UPDATE step_leases SET expires_at_ms = 1 WHERE annotator_id = ?",
                (ana.id,),
            )
            .await
            .unwrap()
    };
    let s = app.next(&ana).await.unwrap();
    lapse().await;
    assert_eq!(app.put(&ana, s, &["C"], None).await.0, StatusCode::OK);
    let s = app.next(&ana).await.unwrap();
    lapse().await;
    let (st, _, body) = app
        .script_form(&format!("/steps/{s}"), &ana, "then=skip")
        .await;
    assert_eq!(st, StatusCode::OK, "{body}");
}

/// The refusal an annotator gets for a step that is full and for one the queue did not give
/// her: one wording, so it does not tell her whether others labelled it.
const NOT_OPEN: &str = "this step is not open to you: your next step is at / (GET /api/next)";

/// `/api/progress` showed an annotator the overall done and partial counts, and a 409 told her
/// a step "already has all the annotators it needs": both told her others' progress. Now she
/// gets her own counts and the number of steps; reviewers and admins get the overall counts.
#[tokio::test]
async fn an_annotator_sees_only_her_own_counts_and_neutral_refusals() {
    let app = app_with(3, 2, None).await;
    let ana = app.user("ana", Role::Annotator).await;
    let ben = app.user("ben", Role::Annotator).await;
    let carl = app.user("carl", Role::Annotator).await;
    let root = app.user("root", Role::Admin).await;
    let s = app.next(&ana).await.unwrap();
    assert_eq!(app.put(&ana, s, &["A"], None).await.0, StatusCode::OK);
    assert_eq!(app.next(&ben).await, Some(s));
    assert_eq!(app.put(&ben, s, &[], None).await.0, StatusCode::OK);
    let s2 = app.next(&ben).await.unwrap();
    assert_eq!(app.put(&ben, s2, &[], None).await.0, StatusCode::OK);
    let (st, v) = app.api("GET", "/api/progress", &carl, None).await;
    assert_eq!(st, StatusCode::OK);
    assert_eq!(
        v,
        json!({"annotator": "carl", "mine": {"steps_done": 0, "steps_left": 2},
               "overall": {"steps": 3}, "per_step": 2})
    );
    let (_, v) = app.api("GET", "/api/progress", &ana, None).await;
    assert_eq!(v["overall"], json!({"steps": 3}), "{v}");
    assert_eq!(v["mine"]["steps_done"], 1);
    let (_, v) = app.api("GET", "/api/progress", &root, None).await;
    assert_eq!(
        v["overall"],
        json!({"steps": 3, "steps_done": 1, "steps_partial": 1, "steps_untouched": 1})
    );
    // Full (ana and ben finished s) and never given (s3) read the same.
    let s3 = 6 - s - s2;
    for step in [s, s3] {
        let (st, v) = app.put(&carl, step, &[], None).await;
        assert_eq!(st, StatusCode::CONFLICT);
        assert_eq!(v["error"], NOT_OPEN, "PUT {step}");
        let (st, v) = app
            .api("GET", &format!("/api/steps/{step}"), &carl, None)
            .await;
        assert_eq!(st, StatusCode::CONFLICT);
        assert_eq!(v["error"], NOT_OPEN, "GET {step}");
        let (st, html) = app.page(&format!("/steps/{step}"), &carl).await;
        assert_eq!(st, StatusCode::CONFLICT);
        assert!(html.contains(NOT_OPEN), "{html}");
        let (st, _, body) = app
            .script_form(&format!("/steps/{step}"), &carl, "bad=A&then=next")
            .await;
        assert_eq!(st, StatusCode::CONFLICT);
        let v: Value = serde_json::from_str(&body).unwrap();
        assert_eq!(v["error"], NOT_OPEN, "form {step}");
    }
}

/// Nothing with user data may sit in a browser's or a proxy's cache: `Cache-Control: no-store`
/// on every page and API answer (only content-addressed images and the embedded assets say
/// otherwise).
#[tokio::test]
async fn pages_and_answers_with_user_data_are_never_stored() {
    let app = app_with(3, 2, None).await;
    let ana = app.user("ana", Role::Annotator).await;
    let judge = app.user("judge", Role::Adjudicator).await;
    let root = app.user("root", Role::Admin).await;
    let s = app.next(&ana).await.unwrap();
    app.put(&ana, s, &["A"], None).await;
    let cookie_get = |path: String, u: &User| {
        Request::get(path)
            .header(header::COOKIE, &u.cookie)
            .body(Body::empty())
            .unwrap()
    };
    let bearer_get = |path: &str, u: &User| {
        Request::get(path)
            .header(header::AUTHORIZATION, format!("Bearer {}", u.token))
            .body(Body::empty())
            .unwrap()
    };
    let mut checked = Vec::new();
    for (req, what) in [
        (cookie_get(format!("/steps/{s}"), &ana), "step page"),
        (cookie_get("/mine".into(), &ana), "/mine"),
        (cookie_get(format!("/steps/{s}/prefetch"), &ana), "prefetch"),
        (cookie_get("/agreement".into(), &judge), "/agreement"),
        (cookie_get("/adjudicate".into(), &judge), "/adjudicate"),
        (cookie_get("/progress".into(), &root), "/progress"),
        (cookie_get("/calibration".into(), &root), "/calibration"),
        (bearer_get(&format!("/api/steps/{s}"), &ana), "/api/steps"),
        (bearer_get("/api/next", &ana), "/api/next"),
        (bearer_get("/api/progress", &ana), "/api/progress"),
        (
            Request::get("/login").body(Body::empty()).unwrap(),
            "/login",
        ),
        (bearer_get("/api/steps/999", &ana), "a 404"),
    ] {
        let (st, h, body) = app.send(req).await;
        assert!(
            st.is_success() || st == StatusCode::NOT_FOUND,
            "{what}: {st} {body}"
        );
        assert_eq!(
            h.get(header::CACHE_CONTROL).map(|v| v.to_str().unwrap()),
            Some("no-store"),
            "{what}"
        );
        checked.push(what);
    }
    // Content-addressed images keep their long cache.
    let (_, v) = app.api("GET", &format!("/api/steps/{s}"), &ana, None).await;
    let img = v["frontiers"][0]["image_url"].as_str().unwrap().to_string();
    let (st, h, _) = app.send(cookie_get(img, &ana)).await;
    assert_eq!(st, StatusCode::OK);
    assert!(
        h[header::CACHE_CONTROL]
            .to_str()
            .unwrap()
            .contains("immutable")
    );
    assert_eq!(checked.len(), 12);
}

/// Whether the text at `at` in `html` sits inside a `<bdi>` element.
fn inside_bdi(html: &str, at: usize) -> bool {
    let before = &html[..at];
    match (before.rfind("<bdi"), before.rfind("</bdi>")) {
        (Some(open), Some(close)) => open > close,
        (Some(_), None) => true,
        _ => false,
    }
}

/// Every occurrence of `needle` in `html` is inside a `<bdi>`; and there is one.
fn isolated(html: &str, needle: &str) -> usize {
    let hits: Vec<usize> = html.match_indices(needle).map(|(i, _)| i).collect();
    assert!(!hits.is_empty(), "{needle:?} not on the page");
    for &i in &hits {
        assert!(
            inside_bdi(html, i),
            "{needle:?} not isolated: …{}…",
            &html[i.saturating_sub(120)..(i + 60).min(html.len())]
        );
    }
    hits.len()
}

/// A U+202E (right-to-left override) in a note once reversed the rest of the adjudicator's
/// line (the annotator's name, the labels after it). User text — notes, flag reasons — is now
/// isolated in `<bdi>` wherever a reviewer or the annotator sees it.
#[tokio::test]
async fn user_text_is_isolated_from_the_line_around_it() {
    let app = app_with(3, 2, None).await;
    let ana = app.user("ana", Role::Annotator).await;
    let ben = app.user("ben", Role::Annotator).await;
    let judge = app.user("judge", Role::Adjudicator).await;
    let root = app.user("root", Role::Admin).await;
    let note = "looks fine \u{202E}dab si A";
    let s = app.next(&ana).await.unwrap();
    let (st, v) = app
        .api(
            "PUT",
            &format!("/api/steps/{s}/labels"),
            &ana,
            Some(json!({"bad": ["A"], "note": note})),
        )
        .await;
    assert_eq!(st, StatusCode::OK, "{v}");
    assert_eq!(app.next(&ben).await, Some(s));
    app.put(&ben, s, &[], None).await;
    let (st, html) = app.page(&format!("/adjudicate/steps/{s}"), &judge).await;
    assert_eq!(st, StatusCode::OK);
    let mut seen = isolated(&html, "\u{202E}dab si A");
    // In a text field: its direction follows its own text.
    let (_, html) = app.page(&format!("/steps/{s}"), &ana).await;
    let field = &html[html.find("id=\"note\"").expect("the note field")..];
    let field = &field[..field.find('>').unwrap()];
    assert!(
        field.contains("dir=\"auto\"") && field.contains("\u{202E}"),
        "{field}"
    );
    let (_, html) = app.page("/mine", &ana).await;
    seen += isolated(&html, "\u{202E}dab si A");
    // A flag reason on the admin's progress page.
    let s2 = app.next(&ana).await.unwrap();
    app.put(&ana, s2, &[], Some("\u{202E}nekorb sgami")).await;
    let (_, html) = app.page("/progress", &root).await;
    seen += isolated(&html, "\u{202E}nekorb sgami");
    assert!(seen >= 3);
}

/// A logged `map_image` without an occupancy grid: 3D-Mem's own visualisation can mark the
/// frontier the VLM picked, so it is kept in the store and never shown to annotators — not on
/// the step page, not in the API's `map_url`, not among the prefetched URLs.
#[tokio::test]
async fn a_logged_map_image_without_a_grid_is_never_shown() {
    let t = crate::helpers::fresh_data().await;
    let run = t.dir.path().join("run");
    let ep = run.join("episodes/ep1");
    std::fs::create_dir_all(ep.join("visualization")).unwrap();
    std::fs::write(
        run.join("run.json"),
        r#"{"format": "ptp-run", "version": 1}"#,
    )
    .unwrap();
    let png = |rgb: [u8; 3]| {
        crate::helpers::encoded(
            &image::RgbImage::from_pixel(40, 30, image::Rgb(rgb)),
            image::ImageFormat::Png,
        )
    };
    std::fs::write(ep.join("a.png"), png([9, 99, 199])).unwrap();
    std::fs::write(ep.join("b.png"), png([199, 99, 9])).unwrap();
    std::fs::write(ep.join("visualization/0_map.png"), png([250, 0, 0])).unwrap();
    let steps: Vec<Value> = (0..2)
        .map(|i| {
            json!({"step": i, "map_image": "visualization/0_map.png", "chosen": "A",
                   "frontiers": [{"id": "A", "image": "a.png", "logit": 2.0},
                                 {"id": "B", "image": "b.png", "logit": 1.0}]})
        })
        .collect();
    std::fs::write(
        ep.join("episode.json"),
        json!({"episode_id": "ep1", "question": "Where is the sink?", "steps": steps}).to_string(),
    )
    .unwrap();
    ptp_calib::ingest::import_run(&t.store, &run, &ptp_calib::ingest::Options::default())
        .await
        .unwrap();
    let logged: String = t
        .store
        .raw_scalar("SELECT logged_map_sha256 FROM steps LIMIT 1", ())
        .await
        .unwrap();
    let router = ptp_calib::web::router(crate::web::state(&t, 2));
    let app = App { t, router };
    let ana = app.user("ana", Role::Annotator).await;
    let judge = app.user("judge", Role::Adjudicator).await;
    let s = app.next(&ana).await.unwrap();
    let (st, html) = app.page(&format!("/steps/{s}"), &ana).await;
    assert_eq!(st, StatusCode::OK);
    assert!(html.contains("No map for this step."), "{html}");
    assert!(!html.contains(&logged));
    let (_, v) = app.api("GET", &format!("/api/steps/{s}"), &ana, None).await;
    assert_eq!(v["map_url"], Value::Null, "{v}");
    assert!(!v.to_string().contains(&logged));
    let (_, body) = app.page(&format!("/steps/{s}/prefetch"), &ana).await;
    assert!(body.contains("\"urls\""), "{body}");
    assert!(!body.contains(&logged), "{body}");
    // Nor to reviewers (the page draws the same map an annotator gets).
    let ben = app.user("ben", Role::Annotator).await;
    app.put(&ana, s, &["A"], None).await;
    assert_eq!(app.next(&ben).await, Some(s));
    app.put(&ben, s, &[], None).await;
    let (st, html) = app.page(&format!("/adjudicate/steps/{s}"), &judge).await;
    assert_eq!(st, StatusCode::OK);
    assert!(!html.contains(&logged));
}

/// An import names the file and the JSON path of every text field out of bounds (the run
/// format's own tests hold each rule): nothing of the run is stored.
#[tokio::test]
async fn an_import_refuses_unbounded_text_naming_file_and_field() {
    let t = crate::helpers::fresh_data().await;
    let run = t.dir.path().join("run");
    let ep = run.join("episodes/ep1");
    std::fs::create_dir_all(&ep).unwrap();
    std::fs::write(
        run.join("run.json"),
        json!({"format": "ptp-run", "version": 1, "dataset": "d".repeat(300)}).to_string(),
    )
    .unwrap();
    std::fs::write(
        ep.join("a.png"),
        crate::helpers::encoded(&image::RgbImage::new(8, 8), image::ImageFormat::Png),
    )
    .unwrap();
    let episode = json!({"episode_id": "ep1", "question": "q".repeat(5000),
        "steps": [{"step": 0, "frontiers": [
            {"id": "../x", "image": "a.png", "logit": 1.0},
            {"id": " A", "image": "a.png", "logit": 0.5},
            {"id": "A\u{0}", "image": "a.png", "logit": 0.2}]}]});
    std::fs::write(ep.join("episode.json"), episode.to_string()).unwrap();
    let e = ptp_calib::ingest::import_run(&t.store, &run, &ptp_calib::ingest::Options::default())
        .await
        .unwrap_err();
    let text = format!("{e:#}");
    for want in [
        "run.json: dataset: is 300 characters long; a dataset name has at most 256",
        "episodes/ep1/episode.json: question: is 5000 characters long; a question has at most 4096",
        "episodes/ep1/episode.json: steps[0].frontiers[0].id: must not contain '/' or '\\'",
        "episodes/ep1/episode.json: steps[0].frontiers[1].id: must not contain whitespace",
        "episodes/ep1/episode.json: steps[0].frontiers[2].id: contains a control character (U+0000)",
    ] {
        assert!(text.contains(want), "{want}\nnot in:\n{text}");
    }
    let episodes: i64 = t
        .store
        .raw_scalar("SELECT count(*) FROM episodes", ())
        .await
        .unwrap();
    assert_eq!(episodes, 0);
}

/// The prefetch names the next step's own grid and snapshots — not the current step's, and not
/// without the grid (a synthetic store, where every frontier shares one image and no step has a
/// grid, could not tell). Mutations it catches: building the list from the step on screen, or
/// leaving out the grid.
#[tokio::test]
async fn the_prefetch_names_the_next_steps_own_grid_and_snapshots() {
    use sha2::{Digest, Sha256};
    let t = crate::helpers::fresh_data().await;
    let run = t.dir.path().join("run");
    let ep = run.join("episodes/ep1");
    std::fs::create_dir_all(&ep).unwrap();
    std::fs::write(
        run.join("run.json"),
        r#"{"format": "ptp-run", "version": 1}"#,
    )
    .unwrap();
    let mut shas = Vec::new();
    let mut steps = Vec::new();
    for s in 0..2u8 {
        let mut mine = Vec::new();
        for (i, letter) in ["A", "B"].iter().enumerate() {
            let png = crate::helpers::encoded(
                &image::RgbImage::from_pixel(40, 30, image::Rgb([s * 100, i as u8 * 50, 7])),
                image::ImageFormat::Png,
            );
            mine.push(hex::encode(Sha256::digest(&png)));
            std::fs::write(ep.join(format!("{letter}{s}.png")), png).unwrap();
        }
        shas.push(mine);
        let rows: Vec<String> = (0..6)
            .map(|r| {
                if r == usize::from(s) + 1 {
                    "#####".into()
                } else {
                    ".....".into()
                }
            })
            .collect();
        steps.push(json!({"step": s, "agent": [0, 0],
            "occupancy": {"rows": rows, "resolution_m": 0.1},
            "frontiers": [{"id": "A", "image": format!("A{s}.png"), "logit": 2.0, "cell": [4, 1]},
                          {"id": "B", "image": format!("B{s}.png"), "logit": 1.0, "cell": [5, 3]}]}));
    }
    std::fs::write(
        ep.join("episode.json"),
        json!({"episode_id": "ep1", "question": "Where is the sink?", "steps": steps}).to_string(),
    )
    .unwrap();
    ptp_calib::ingest::import_run(&t.store, &run, &ptp_calib::ingest::Options::default())
        .await
        .unwrap();
    let grids: Vec<String> = t
        .store
        .raw_column("SELECT occupancy_sha256 FROM steps ORDER BY step", ())
        .await
        .unwrap();
    assert_ne!(grids[0], grids[1]);
    let router = ptp_calib::web::router(crate::web::state(&t, 2));
    let app = App { t, router };
    let ana = app.user("ana", Role::Annotator).await;
    let s0 = app.next(&ana).await.unwrap();
    let (st, body) = app.page(&format!("/steps/{s0}/prefetch"), &ana).await;
    assert_eq!(st, StatusCode::OK, "{body}");
    let v: Value = serde_json::from_str(&body).unwrap();
    let urls: Vec<&str> = v["urls"]
        .as_array()
        .unwrap()
        .iter()
        .map(|u| u.as_str().unwrap())
        .collect();
    let want = [
        format!("/grids/{}", grids[1]),
        format!("/images/{}", shas[1][0]),
        format!("/images/{}", shas[1][1]),
    ];
    assert_eq!(urls, want.iter().map(String::as_str).collect::<Vec<_>>());
    // And each of them is served.
    for u in want {
        let (st, _) = app.page(&u, &ana).await;
        assert_eq!(st, StatusCode::OK, "{u}");
    }
}
