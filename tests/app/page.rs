//! The annotator's page and the queue's blindness, through `web::router`:
//! leases only the queue gives (at most two per annotator), steps of an episode in order, skip,
//! unsure and notes stored with history, late edits marked, continuity hints from the
//! annotator's own labels only, and the agent's choice never on anything an annotator reaches.

use crate::web::{App, User, app_with};
use axum::http::StatusCode;
use ptp_calib::store::Role;
use ptp_calib::store::queue::MAX_LEASES;
use serde_json::{Value, json};

const ORIGIN: Option<&str> = Some("http://127.0.0.1:8080");

async fn leases_of(app: &App, u: &User) -> i64 {
    app.t
        .store
        .raw_scalar(
            "SELECT count(*) FROM step_leases WHERE annotator_id = ?",
            (u.id,),
        )
        .await
        .unwrap()
}

/// The step form's JSON answer (the page's script posts it so).
async fn post_step(app: &App, u: &User, step: i64, body: &str) -> (StatusCode, Value) {
    let (s, _, b) = app.script_form(&format!("/steps/{step}"), u, body).await;
    (s, serde_json::from_str(&b).unwrap_or(Value::String(b)))
}

async fn prefetch(app: &App, u: &User, step: i64) -> Value {
    let (s, body) = app.page(&format!("/steps/{step}/prefetch"), u).await;
    assert_eq!(s, StatusCode::OK, "{body}");
    serde_json::from_str(&body).unwrap()
}

async fn shown(app: &App, u: &User, step: i64) -> StatusCode {
    app.form(&format!("/steps/{step}/lease"), u, "", ORIGIN)
        .await
        .0
}

#[tokio::test]
async fn walking_ids_leases_nothing_and_leaves_every_step_for_a_third_annotator() {
    let app = app_with(16, 2, None).await;
    let ana = app.user("ana", Role::Annotator).await;
    let ben = app.user("ben", Role::Annotator).await;
    let carl = app.user("carl", Role::Annotator).await;
    // Two accounts open every step by id, by every route that opens one.
    for u in [&ana, &ben] {
        for id in 1..=16 {
            let (s, v) = app.api("GET", &format!("/api/steps/{id}"), u, None).await;
            assert_eq!(s, StatusCode::CONFLICT, "{v}");
            assert!(v.to_string().contains("not open to you"), "{v}");
            assert_eq!(
                app.page(&format!("/steps/{id}"), u).await.0,
                StatusCode::CONFLICT
            );
            assert_eq!(shown(&app, u, id).await, StatusCode::CONFLICT);
        }
        assert_eq!(leases_of(&app, u).await, 0, "opening by id leases nothing");
    }
    // `next` asked again and again holds one step; the prefetch one more, never a third.
    let first = app.next(&ana).await.unwrap();
    for _ in 0..5 {
        assert_eq!(app.next(&ana).await, Some(first));
    }
    assert_eq!(leases_of(&app, &ana).await, 1);
    let second = prefetch(&app, &ana, first).await["step_id"]
        .as_i64()
        .unwrap();
    for _ in 0..3 {
        assert_eq!(prefetch(&app, &ana, first).await["step_id"], second);
        assert_eq!(prefetch(&app, &ana, second).await["step_id"], first);
    }
    for id in 1..=16 {
        app.page(&format!("/steps/{id}/prefetch"), &ana).await;
    }
    assert_eq!(leases_of(&app, &ana).await, MAX_LEASES);
    // The third annotator labels every step but the ones ana holds (per step 2: ben could take
    // the second slot of those).
    let mut carl_did = Vec::new();
    while let Some(s) = app.next(&carl).await {
        assert_eq!(app.put(&carl, s, &[], None).await.0, StatusCode::OK);
        carl_did.push(s);
        assert!(carl_did.len() <= 16);
    }
    assert_eq!(carl_did.len(), 16, "every step was open to carl");
    // A step opened by id without the queue is refused; the step the queue gave is shown.
    assert_eq!(
        app.page(&format!("/steps/{first}"), &ana).await.0,
        StatusCode::OK
    );
}

#[tokio::test]
async fn a_revoked_accounts_leases_drop_at_once() {
    let app = app_with(8, 1, None).await;
    let ana = app.user("ana", Role::Annotator).await;
    let ben = app.user("ben", Role::Annotator).await;
    let s = app.next(&ana).await.unwrap();
    prefetch(&app, &ana, s).await;
    assert_eq!(leases_of(&app, &ana).await, 2);
    // Any writer that revokes (here raw SQL, as a restore or a future tool would): the trigger
    // of migration 0006 drops the leases.
    app.t
        .store
        .raw_execute(
            "UPDATE annotators SET revoked_at_ms = 1 WHERE id = ?",
            (ana.id,),
        )
        .await
        .unwrap();
    assert_eq!(leases_of(&app, &ana).await, 0);
    assert_eq!(app.next(&ben).await, Some(s), "ana's step is free again");
}

#[tokio::test]
async fn the_steps_of_an_episode_reach_each_annotator_in_order() {
    // 16 synthetic steps: two episodes of 8 (steps 1-8 and 9-16).
    let app = app_with(16, 2, None).await;
    let ana = app.user("ana", Role::Annotator).await;
    let ben = app.user("ben", Role::Annotator).await;
    // Ben has labelled steps 3 and 11 (an import, or another queue order): "started" steps
    // come first, but ana still gets each episode from its first step.
    for step in [3, 11] {
        app.t
            .store
            .raw_execute(
                "INSERT INTO labels (frontier_id, annotator_id, label, updated_at_ms) \
                 SELECT id, ?, 'not_bad', 0 FROM frontiers WHERE step_id = ?",
                (ben.id, step),
            )
            .await
            .unwrap();
    }
    let mut order = Vec::new();
    while let Some(s) = app.next(&ana).await {
        // The prefetch names the step next would give after this one.
        let after = prefetch(&app, &ana, s).await["step_id"].as_i64();
        assert_eq!(app.put(&ana, s, &[], None).await.0, StatusCode::OK);
        order.push(s);
        if let Some(a) = after {
            assert_eq!(
                app.next(&ana).await,
                Some(a),
                "the prefetched step comes next"
            );
        }
    }
    let mut by_episode: Vec<Vec<i64>> = vec![vec![], vec![]];
    for s in &order {
        by_episode[((s - 1) / 8) as usize].push(*s);
    }
    assert_eq!(by_episode[0], (1..=8).collect::<Vec<_>>(), "{order:?}");
    assert_eq!(by_episode[1], (9..=16).collect::<Vec<_>>(), "{order:?}");
}

#[tokio::test]
async fn a_skipped_step_stays_unlabelled_and_comes_back_when_nothing_else_is_left() {
    let app = app_with(3, 2, None).await;
    let ana = app.user("ana", Role::Annotator).await;
    let s1 = app.next(&ana).await.unwrap();
    let (st, v) = post_step(&app, &ana, s1, "bad=A&then=skip").await;
    assert_eq!(st, StatusCode::OK, "{v}");
    assert_eq!(
        (v["skipped"].as_bool(), v["saved"].as_bool()),
        (Some(true), Some(false))
    );
    assert_eq!(
        app.count("SELECT count(*) FROM labels").await,
        0,
        "a skip labels nothing"
    );
    assert_eq!(
        leases_of(&app, &ana).await,
        0,
        "its slot is free for others"
    );
    let mut seen = Vec::new();
    while let Some(s) = app.next(&ana).await {
        assert_eq!(app.put(&ana, s, &[], None).await.0, StatusCode::OK);
        seen.push(s);
        assert!(seen.len() <= 3);
    }
    assert_eq!(seen.len(), 3);
    assert_eq!(
        *seen.last().unwrap(),
        s1,
        "the skipped step comes back last: {seen:?}"
    );
    assert_eq!(app.count("SELECT count(*) FROM step_skips").await, 0);
    // A finished step is not skipped.
    let (st, _) = post_step(&app, &ana, s1, "then=skip").await;
    assert_eq!(st, StatusCode::CONFLICT);
    // Without JavaScript, the form's skip goes to the next step.
    let ben = app.user("ben", Role::Annotator).await;
    let b1 = app.next(&ben).await.unwrap();
    let (st, h, _) = app
        .form(&format!("/steps/{b1}"), &ben, "then=skip", ORIGIN)
        .await;
    assert!(st.is_redirection());
    assert_eq!(h["location"], "/");
    assert_ne!(app.next(&ben).await, Some(b1));
}

#[tokio::test]
async fn unsure_and_a_note_are_stored_with_history_and_keep_the_step_in_agreement() {
    let app = app_with(2, 2, None).await;
    let ana = app.user("ana", Role::Annotator).await;
    let s = app.next(&ana).await.unwrap();
    let (st, v) = post_step(
        &app,
        &ana,
        s,
        "bad=A&unsure=A&unsure=B&step_unsure=1&note=%20the+sink+is+half+hidden%20&flag=&then=next",
    )
    .await;
    assert_eq!(st, StatusCode::OK, "{v}");
    assert_eq!(v["unsure"], json!(["A", "B"]));
    assert_eq!(v["note"], "the sink is half hidden");
    // Done: this step; left for ana: the other step (this one needs ben, not her).
    assert_eq!(v["progress"], json!({"done": 1, "left": 1}));
    let rows: Vec<(String, String, i64)> = app
        .t
        .store
        .raw_rows(
            "SELECT f.letter, l.label, l.unsure FROM labels l JOIN frontiers f ON f.id = l.frontier_id \
             WHERE f.step_id = ? ORDER BY f.position",
            (s,),
        )
        .await
        .unwrap();
    assert_eq!(
        rows,
        [("A", "bad", 1), ("B", "not_bad", 1), ("C", "not_bad", 0)].map(|(a, b, c)| (
            a.to_string(),
            b.to_string(),
            c
        ))
    );
    // The API reads and writes them too; a PUT is the whole state (omitted = none).
    let (_, api) = app.api("GET", &format!("/api/steps/{s}"), &ana, None).await;
    assert_eq!(
        (&api["unsure"], &api["step_unsure"], &api["note"]),
        (
            &json!(["A", "B"]),
            &json!(true),
            &json!("the sink is half hidden")
        )
    );
    let (st, put) = app
        .api(
            "PUT",
            &format!("/api/steps/{s}/labels"),
            &ana,
            Some(json!({"bad": ["A"], "unsure": ["B"], "note": "ok now"})),
        )
        .await;
    assert_eq!(st, StatusCode::OK, "{put}");
    assert_eq!(
        put["changed"], 2,
        "A no longer unsure; the step's unsure and note"
    );
    // The history holds every change, unsure and note included.
    let (_, html) = app.page(&format!("/steps/{s}"), &ana).await;
    for change in [
        "– → bad (unsure)",
        "– → not_bad (unsure)",
        "bad (unsure) → bad",
        "unsure about the step; note: – → &#34;the sink is half hidden&#34;",
    ] {
        assert!(
            html.contains(change) || html.contains(&change.replace("&#34;", "&quot;")),
            "history lacks {change:?}"
        );
    }
    let notes: i64 = app.count("SELECT count(*) FROM step_note_history").await;
    assert_eq!(notes, 2);
    // Too long a note is refused, naming the field.
    let (st, v) = post_step(
        &app,
        &ana,
        s,
        &format!("note={}&then=stay", "x".repeat(2001)),
    )
    .await;
    assert_eq!(st, StatusCode::UNPROCESSABLE_ENTITY);
    assert_eq!(v["field"], "note", "{v}");
    // Unsure is not a flag: the step stays in agreement and export.
    let ben = app.user("ben", Role::Annotator).await;
    assert_eq!(app.next(&ben).await, Some(s));
    app.put(&ben, s, &["A"], None).await;
    let steps = app.t.store.load_dataset().await.unwrap();
    let step = steps.iter().find(|r| r.step_id == s).unwrap();
    assert!(!step.flagged);
    assert!(step.frontiers.iter().all(|f| f.labels.len() == 2));
}

#[tokio::test]
async fn an_edit_after_a_later_step_was_shown_is_marked_but_a_prefetch_is_not_a_showing() {
    let app = app_with(8, 2, None).await;
    let ana = app.user("ana", Role::Annotator).await;
    let s1 = app.next(&ana).await.unwrap();
    // The page prefetches the next step while ana works on s1: not shown yet.
    let s2 = prefetch(&app, &ana, s1).await["step_id"].as_i64().unwrap();
    let (st, v) = post_step(&app, &ana, s1, "bad=A&then=next").await;
    assert_eq!(st, StatusCode::OK);
    assert_eq!(
        v["after_later"], false,
        "saved before the next step was shown"
    );
    // Now the page shows s2 (its "shown" notice), and ana goes back to change s1.
    assert_eq!(shown(&app, &ana, s2).await, StatusCode::OK);
    let (st, v) = post_step(&app, &ana, s1, "bad=B&note=changed+my+mind&then=stay").await;
    assert_eq!(st, StatusCode::OK);
    assert_eq!(v["after_later"], true);
    let late: Vec<(i64,)> = app
        .t
        .store
        .raw_rows(
            "SELECT after_later FROM label_history h JOIN frontiers f ON f.id = h.frontier_id \
             WHERE f.step_id = ? ORDER BY h.id",
            (s1,),
        )
        .await
        .unwrap();
    assert_eq!(late, vec![(0,), (0,), (0,), (1,), (1,)]);
    let late_notes: i64 = app
        .count("SELECT count(*) FROM step_note_history WHERE after_later = 1")
        .await;
    assert_eq!(late_notes, 1);
    // An idempotent repeat marks nothing more.
    let (_, v) = post_step(&app, &ana, s1, "bad=B&note=changed+my+mind&then=stay").await;
    assert_eq!(
        (v["changed"].as_u64(), v["after_later"].as_bool()),
        (Some(0), Some(false))
    );
}

/// Gives every frontier of steps 1 and 2 a key, so that step 2's A is step 1's C (key k-c),
/// step 2's B is new, and step 2's C is step 1's A.
async fn keyed_pair(app: &App) {
    for (step, letters) in [(1, ["a", "b", "c"]), (2, ["c", "x", "a"])] {
        for (pos, k) in letters.iter().enumerate() {
            app.t
                .store
                .raw_execute(
                    "UPDATE frontiers SET key_json = json_quote(?) WHERE step_id = ? AND position = ?",
                    (format!("k-{k}"), step, pos as i64),
                )
                .await
                .unwrap();
        }
    }
}

fn hints(html: &str) -> Vec<String> {
    html.match_indices("class=\"hint\"")
        .map(|(i, _)| {
            let rest = &html[i..];
            let start = rest.find('>').unwrap() + 1;
            let end = rest.find("</span>").unwrap();
            rest[start..end].to_string()
        })
        .collect()
}

#[tokio::test]
async fn continuity_hints_come_from_the_annotators_own_labels_only() {
    let app = app_with(8, 2, None).await;
    keyed_pair(&app).await;
    let ana = app.user("ana", Role::Annotator).await;
    let ben = app.user("ben", Role::Annotator).await;
    // Ana: step 1 with A and C bad; Ben: step 1 with nothing bad.
    assert_eq!(app.next(&ana).await, Some(1));
    app.put(&ana, 1, &["A", "C"], None).await;
    assert_eq!(app.next(&ben).await, Some(1));
    app.put(&ben, 1, &[], None).await;
    assert_eq!(app.next(&ana).await, Some(2));
    assert_eq!(app.next(&ben).await, Some(2));
    let (_, ana_html) = app.page("/steps/2", &ana).await;
    let (_, ben_html) = app.page("/steps/2", &ben).await;
    // Step 2's A is step 1's C, its C step 1's A; B is new. Steps are numbered as the page
    // numbers them, from 1 (synthetic step 1 is the episode's first).
    assert_eq!(
        hints(&ana_html),
        [
            "you said bad at step 1 (as C)",
            "you said bad at step 1 (as A)"
        ]
    );
    assert_eq!(
        hints(&ben_html),
        [
            "you said not bad at step 1 (as C)",
            "you said not bad at step 1 (as A)"
        ]
    );
    for html in [&ana_html, &ben_html] {
        assert_eq!(html.matches("class=\"new\"").count(), 1, "B is new");
        let b = html.find("id=\"card-B\"").unwrap();
        let c = html.find("id=\"card-C\"").unwrap();
        assert!(html[b..c].contains("class=\"new\""));
        for secret in ["k-a", "k-c", "k-x", "key_json"] {
            assert!(!html.contains(secret), "leaks {secret}");
        }
    }
    // Without keys, the same snapshot matches (synthetic frontiers share one image), and a
    // third annotator with no earlier step gets no hint at all.
    app.t
        .store
        .raw_execute("UPDATE frontiers SET key_json = NULL", ())
        .await
        .unwrap();
    let (_, html) = app.page("/steps/2", &ana).await;
    assert_eq!(hints(&html).len(), 3);
    assert!(
        hints(&html)
            .iter()
            .all(|h| h.starts_with("you said ") && h.contains(" at step 1")),
        "{:?}",
        hints(&html)
    );
    assert_eq!(html.matches("class=\"new\"").count(), 0);
    let carl = app.user("carl", Role::Annotator).await;
    let c = app.next(&carl).await.unwrap();
    let (_, html) = app.page(&format!("/steps/{c}"), &carl).await;
    assert!(hints(&html).is_empty());
}

/// `body` with the times of "My recent steps" ("saved 2026-12-19 22:21:18 UTC") blanked: a
/// test that saves again and again may cross a second between two reads.
fn without_save_times(body: &str) -> String {
    let mut out = String::with_capacity(body.len());
    let mut rest = body;
    while let Some(i) = rest.find("· saved ") {
        let start = i + "· saved ".len();
        out.push_str(&rest[..start]);
        let end = rest[start..].find(" UTC").map_or(start, |j| start + j);
        out.push_str("(time)");
        rest = &rest[end..];
    }
    out.push_str(rest);
    out
}

/// Everything an annotator receives about a step, through every route they can reach.
async fn reachable(app: &App, u: &User, step: i64) -> Vec<String> {
    let mut out = Vec::new();
    for path in [
        format!("/steps/{step}"),
        format!("/steps/{step}/prefetch"),
        "/mine".to_string(),
        "/".to_string(),
    ] {
        let (s, body) = app.page(&path, u).await;
        assert!(s.is_success() || s.is_redirection(), "{path}: {s}");
        out.push(without_save_times(&body));
    }
    for path in [
        format!("/api/steps/{step}"),
        "/api/next".to_string(),
        "/api/progress".to_string(),
    ] {
        let (s, v) = app.api("GET", &path, u, None).await;
        assert_eq!(s, StatusCode::OK, "{path}");
        out.push(v.to_string());
    }
    // The guidelines' pictures: the same for everyone, whatever the store holds.
    for name in [
        "good",
        "irrelevant-1",
        "irrelevant-2",
        "nothing-new-1",
        "nothing-new-2",
    ] {
        let (s, body) = app.page(&format!("/guide/{name}.png"), u).await;
        assert_eq!(s, StatusCode::OK, "{name}");
        out.push(format!("{name}: {} bytes", body.len()));
    }
    out
}

/// Another annotator's flag, and a reviewer's resolution of it, never reach an
/// annotator: her step page and the API's step answer are the same, value for value.
#[tokio::test]
async fn another_annotators_flag_and_its_resolution_never_reach_an_annotator() {
    let app = app_with(4, 2, None).await;
    let ana = app.user("ana", Role::Annotator).await;
    let ben = app.user("ben", Role::Annotator).await;
    let judy = app.user("judy", Role::Adjudicator).await;
    let s = app.next(&ana).await.unwrap();
    assert_eq!(app.put(&ana, s, &["A"], None).await.0, StatusCode::OK);
    assert_eq!(app.next(&ben).await, Some(s));
    assert_eq!(app.put(&ben, s, &["B"], None).await.0, StatusCode::OK);
    let views = || async {
        let (_, html) = app.page(&format!("/steps/{s}"), &ana).await;
        let (_, api) = app.api("GET", &format!("/api/steps/{s}"), &ana, None).await;
        (html, api)
    };
    let before = views().await;
    assert_eq!(
        app.put(&ben, s, &["B"], Some("secret reason")).await.0,
        StatusCode::OK
    );
    assert_eq!(views().await, before, "ben's flag reached ana");
    let (st, _, b) = app
        .script_form(
            &format!("/flags/{s}"),
            &judy,
            "outcome=set_aside&reason=judy+says+broken",
        )
        .await;
    assert_eq!(st, StatusCode::OK, "{b}");
    let after = views().await;
    assert_eq!(after, before, "the resolution reached ana");
    assert!(!after.0.contains("secret reason") && !after.0.contains("judy"));
    assert_eq!(app.page("/flags", &ana).await.0, StatusCode::FORBIDDEN);
}

#[tokio::test]
async fn the_agents_choice_never_reaches_an_annotator_with_hints_on_the_page() {
    let app = app_with(8, 2, None).await;
    keyed_pair(&app).await;
    let ana = app.user("ana", Role::Annotator).await;
    app.next(&ana).await;
    app.put(&ana, 1, &["A"], None).await;
    assert_eq!(app.next(&ana).await, Some(2));
    let choose = |chosen: Option<&'static str>| {
        let store = app.t.store.clone();
        async move {
            store
                .raw_execute("UPDATE steps SET chosen_logged = 1, chosen = ?", (chosen,))
                .await
                .unwrap();
        }
    };
    choose(Some("A")).await;
    let save = || post_step(&app, &ana, 2, "bad=C&then=stay");
    save().await;
    let saved = save().await;
    assert_eq!(saved.0, StatusCode::OK);
    let first = reachable(&app, &ana, 2).await;
    assert!(!saved.1.to_string().contains("chosen"));
    assert!(
        hints(&first[0]).len() == 2,
        "the page has hints: {:?}",
        hints(&first[0])
    );
    for text in &first {
        assert!(!text.contains("chosen"), "leaks chosen: {text}");
    }
    // On values: every other pick, or none, changes nothing an annotator receives.
    for pick in [Some("B"), Some("C"), None] {
        choose(pick).await;
        assert_eq!(reachable(&app, &ana, 2).await, first, "chosen = {pick:?}");
        assert_eq!(save().await, saved, "the save's answer, chosen = {pick:?}");
    }
}

#[tokio::test]
async fn adjudicators_see_unsure_notes_and_late_edits_and_the_agreement_page_counts_them() {
    let app = app_with(8, 2, None).await;
    let ana = app.user("ana", Role::Annotator).await;
    let ben = app.user("ben", Role::Annotator).await;
    let judge = app.user("judy", Role::Adjudicator).await;
    let s1 = app.next(&ana).await.unwrap();
    post_step(
        &app,
        &ana,
        s1,
        "bad=A&unsure=B&step_unsure=1&note=%3Cb%3Edark%3C%2Fb%3E+room&then=next",
    )
    .await;
    // Ana is shown her next step, then changes s1: a late edit.
    let s2 = app.next(&ana).await.unwrap();
    assert_ne!(s2, s1);
    let (_, v) = post_step(
        &app,
        &ana,
        s1,
        "bad=A&bad=C&unsure=B&step_unsure=1&note=%3Cb%3Edark%3C%2Fb%3E+room&then=stay",
    )
    .await;
    assert_eq!(v["after_later"], true);
    assert_eq!(app.next(&ben).await, Some(s1));
    app.put(&ben, s1, &["A"], None).await;
    let (st, html) = app.page(&format!("/adjudicate/steps/{s1}"), &judge).await;
    assert_eq!(st, StatusCode::OK);
    let notes = &html[html.find("id=\"annotator-notes\"").expect("the notes")..];
    let notes = &notes[..notes.find("</ul>").unwrap()];
    assert!(notes.contains("data-annotator=\"ana\""));
    assert!(
        !notes.contains("data-annotator=\"ben\""),
        "ben has nothing to show"
    );
    for want in [
        "unsure about the step",
        "unsure about B",
        "&lt;b&gt;dark&lt;/b&gt; room",
        "changed this step after seeing a later step of the episode",
    ] {
        assert!(
            notes.contains(want)
                || notes.contains(&want.replace("&lt;", "&#60;").replace("&gt;", "&#62;")),
            "adjudication view lacks {want:?}: {notes}"
        );
    }
    assert!(!notes.contains("<b>dark"), "a note is text");
    // Ana's unsure B, under her name in B's card.
    let b = html.find("id=\"frontier-B\"").unwrap();
    let c = html.find("id=\"frontier-C\"").unwrap();
    assert_eq!(html[b..c].matches("unsure-mark").count(), 1);
    assert_eq!(html[c..].matches("unsure-mark").count(), 0);
    // The agreement page counts them per annotator and shows agreement over time.
    let (st, html) = app.page("/agreement", &judge).await;
    assert_eq!(st, StatusCode::OK);
    let row = |name: &str| {
        let i = html
            .find(&format!(
                "<tr data-annotator=\"{name}\"><td>{name}</td><td class=\"unsure-labels\">"
            ))
            .unwrap();
        html[i..i + html[i..].find("</tr>").unwrap()].to_string()
    };
    let ana_row = row("ana");
    for (class, n) in [
        ("unsure-labels", 1),
        ("unsure-steps", 1),
        ("notes", 1),
        ("late-steps", 1),
        ("skipped", 0),
    ] {
        assert!(
            ana_row.contains(&format!("class=\"{class}\">{n}<")),
            "{class} {n}: {ana_row}"
        );
    }
    assert!(row("ben").contains("class=\"late-steps\">0<"));
    let drift = &html[html.find("id=\"drift\"").unwrap()..];
    // Ana and ben share s1's 3 frontiers: A (bad) and B (not bad) agree, C does not.
    assert!(
        drift.contains(
            "<td>ana</td><td>1–1</td><td>3</td><td data-value=\"0.6666666666666666\">66.7 %</td>"
        ),
        "{drift}"
    );
}

#[tokio::test]
async fn the_calibration_page_draws_the_live_ecdf_and_downloads_the_export_as_one_archive() {
    let t = crate::helpers::fresh_data().await;
    ptp_calib::store::synth::generate(
        &t.data,
        &ptp_calib::store::synth::SynthSpec {
            steps: 40,
            frontiers_per_step: 4,
            ..Default::default()
        },
    )
    .await
    .unwrap();
    let router = ptp_calib::web::router(ptp_calib::web::AppState::new(
        t.store.clone(),
        ptp_calib::web::WebConfig::default(),
    ));
    let app = App { t, router };
    let admin = app.user("root", Role::Admin).await;
    let ana = app.user("ann", Role::Annotator).await;
    let (s, html) = app.page("/calibration?policy=either", &admin).await;
    assert_eq!(s, StatusCode::OK);
    assert!(
        html.contains("src=\"/calibration/ecdf.svg?policy=either\""),
        "{html}"
    );
    assert!(html.contains("formaction=\"/calibration/export.tar\""));
    let steps = app.t.store.load_dataset().await.unwrap();
    let want = ptp_calib::export::build(
        &steps,
        ptp_calib::calib::policy::Policy::Either,
        false,
        "2026-01-01T00:00:00Z",
        "test",
    )
    .unwrap();
    let file = |name: &str| {
        want.files
            .iter()
            .find(|(n, _)| n == name)
            .unwrap()
            .1
            .clone()
    };
    let req = |path: &str, cookie: &str| {
        axum::http::Request::get(path)
            .header("cookie", cookie)
            .body(axum::body::Body::empty())
            .unwrap()
    };
    let r = app
        .router
        .clone()
        .oneshot_into(req("/calibration/ecdf.svg?policy=either", &admin.cookie))
        .await;
    assert_eq!(r.0, StatusCode::OK);
    assert_eq!(r.1["content-type"], "image/svg+xml");
    assert_eq!(r.2, file("ecdf.svg"), "the export's SVG, with its DKW band");
    assert!(String::from_utf8_lossy(&r.2).contains("DKW"));
    // The archive: every file of the export under the chosen name.
    let r = app
        .router
        .clone()
        .oneshot_into(req(
            "/calibration/export.tar?name=lab-1&policy=either&target=0.02",
            &admin.cookie,
        ))
        .await;
    assert_eq!(r.0, StatusCode::OK);
    assert_eq!(
        r.1["content-disposition"],
        "attachment; filename=\"lab-1.tar\""
    );
    let mut archive = tar::Archive::new(std::io::Cursor::new(r.2));
    let mut got = Vec::new();
    for e in archive.entries().unwrap() {
        let mut e = e.unwrap();
        let path = e.path().unwrap().display().to_string();
        let mut bytes = Vec::new();
        std::io::Read::read_to_end(&mut e, &mut bytes).unwrap();
        got.push((path, bytes));
    }
    let names: Vec<&str> = got.iter().map(|(n, _)| n.as_str()).collect();
    assert_eq!(
        names,
        [
            "lab-1/pool.csv",
            "lab-1/ecdf.json",
            "lab-1/excluded.csv",
            "lab-1/ecdf.svg",
            "lab-1/manifest.json"
        ]
    );
    assert_eq!(got[0].1, file("pool.csv"));
    let scores = |b: &[u8]| serde_json::from_slice::<Value>(b).unwrap()["scores"].clone();
    assert_eq!(scores(&got[1].1), scores(&file("ecdf.json")));
    // Admins only; a bad name is refused with the field.
    let r = app
        .router
        .clone()
        .oneshot_into(req("/calibration/export.tar", &ana.cookie))
        .await;
    assert_eq!(r.0, StatusCode::FORBIDDEN);
    let r = app
        .router
        .clone()
        .oneshot_into(req("/calibration/export.tar?name=..%2Fx", &admin.cookie))
        .await;
    assert_eq!(r.0, StatusCode::UNPROCESSABLE_ENTITY);
}

/// `oneshot` answering status, headers and body bytes.
trait OneshotInto {
    async fn oneshot_into(
        self,
        req: axum::http::Request<axum::body::Body>,
    ) -> (StatusCode, axum::http::HeaderMap, Vec<u8>);
}

impl OneshotInto for axum::Router {
    async fn oneshot_into(
        self,
        req: axum::http::Request<axum::body::Body>,
    ) -> (StatusCode, axum::http::HeaderMap, Vec<u8>) {
        use tower::ServiceExt;
        let r = self.oneshot(req).await.unwrap();
        let (s, h) = (r.status(), r.headers().clone());
        let b = axum::body::to_bytes(r.into_body(), usize::MAX)
            .await
            .unwrap();
        (s, h, b.to_vec())
    }
}

#[tokio::test]
async fn every_page_has_a_favicon_that_is_served_to_anyone() {
    let app = app_with(1, 2, None).await;
    let (s, h, body) = app
        .send(
            axum::http::Request::get("/favicon.ico")
                .body(axum::body::Body::empty())
                .unwrap(),
        )
        .await;
    assert_eq!(s, StatusCode::OK, "no login needed");
    assert_eq!(h["content-type"], "image/x-icon");
    assert!(body.as_bytes().starts_with(&[0, 0, 1, 0]), "an ICO file");
    let (_, _, login) = app
        .send(
            axum::http::Request::get("/login")
                .body(axum::body::Body::empty())
                .unwrap(),
        )
        .await;
    assert!(login.contains("<link rel=\"icon\" href=\"/favicon.ico\""));
}

#[tokio::test]
async fn my_progress_and_my_recent_steps_say_what_i_did() {
    let app = app_with(3, 2, None).await;
    let ana = app.user("ana", Role::Annotator).await;
    let s1 = app.next(&ana).await.unwrap();
    let (_, html) = app.page(&format!("/steps/{s1}"), &ana).await;
    assert!(html.contains(
        "<span id=\"my-done\">0</span> done · <span id=\"my-left\">3</span> left for you"
    ));
    assert!(
        html.contains("step 1 of 3 · "),
        "synthetic episodes of 8 steps, 3 made"
    );
    app.put(&ana, s1, &[], Some("broken images")).await;
    let s2 = app.next(&ana).await.unwrap();
    post_step(&app, &ana, s2, "bad=A&bad=C&unsure=C&note=dim&then=next").await;
    let s3 = app.next(&ana).await.unwrap();
    let (_, html) = app.page(&format!("/steps/{s3}"), &ana).await;
    assert!(html.contains(
        "<span id=\"my-done\">2</span> done · <span id=\"my-left\">1</span> left for you"
    ));
    assert!(html.contains("step 3 of 3 · "));
    let (_, mine) = app.page("/mine", &ana).await;
    let item = |s: i64| {
        let i = mine.find(&format!("data-step=\"{s}\"")).unwrap();
        mine[i..i + mine[i..].find("</li>").unwrap()].to_string()
    };
    let one = item(s1);
    assert!(one.contains("Synthetic question"), "{one}");
    assert!(
        one.contains("step 1 · <span title=\"episode synth-00000\">episode synth-00000</span>"),
        "{one}"
    );
    assert!(
        one.contains("flagged: <bdi>broken images</bdi>") && one.contains("no bad frontiers"),
        "{one}"
    );
    let two = item(s2);
    for want in ["bad: A, C", "unsure: C", "note: <bdi>dim</bdi>"] {
        assert!(two.contains(want), "{want}: {two}");
    }
    assert!(!two.contains("flagged"));
}

/// "N done · M left for you" from the counter of migration 0007 and the smaller of the two walks
/// (an annotator's finished steps, or the partly filled steps) agrees with counting the tables,
/// on both walks and after labels are removed and saved again.
#[tokio::test]
async fn my_progress_agrees_with_counting_the_tables() {
    let app = app_with(12, 2, None).await;
    let ana = app.user("ana", Role::Annotator).await;
    let ben = app.user("ben", Role::Annotator).await;
    for _ in 0..8 {
        let s = app.next(&ana).await.unwrap();
        assert_eq!(app.put(&ana, s, &["A"], None).await.0, StatusCode::OK);
    }
    for _ in 0..3 {
        let s = app.next(&ben).await.unwrap();
        assert_eq!(app.put(&ben, s, &[], None).await.0, StatusCode::OK);
    }
    let store = &app.t.store;
    let direct = |who: i64| async move {
        store
            .raw_row::<(i64, i64)>(
                "SELECT (SELECT count(*) FROM step_label_counts WHERE annotator_id = ?1 \
                           AND n >= needed), \
                        (SELECT count(*) FROM step_fill f WHERE f.done < 2 AND NOT EXISTS \
                           (SELECT 1 FROM step_label_counts c WHERE c.step_id = f.step_id \
                              AND c.annotator_id = ?1 AND c.n >= c.needed))",
                (who,),
            )
            .await
            .unwrap()
    };
    let check = |who: i64, want: (i64, i64)| async move {
        let p = store.my_progress(who, 2).await.unwrap();
        assert_eq!((p.done, p.left), direct(who).await);
        assert_eq!((p.done, p.left), want);
    };
    // ana: 8 done, 5 of them still partial (her walk is the partial steps'); ben: 3 done (his own).
    check(ana.id, (8, 4)).await;
    check(ben.id, (3, 9)).await;
    // One of ana's labels removed: that step is unfinished for her (the counter goes down).
    store
        .raw_execute(
            "DELETE FROM labels WHERE id = (SELECT min(id) FROM labels WHERE annotator_id = ?)",
            (ana.id,),
        )
        .await
        .unwrap();
    check(ana.id, (7, 5)).await;
    check(ben.id, (3, 9)).await;
    // Saved again through the page: finished once more, counted once.
    let again = store
        .raw_scalar::<i64>(
            "SELECT f.step_id FROM frontiers f JOIN labels l ON l.frontier_id = f.id \
             WHERE l.annotator_id = ? GROUP BY f.step_id HAVING count(*) < \
             (SELECT count(*) FROM frontiers g WHERE g.step_id = f.step_id)",
            (ana.id,),
        )
        .await
        .unwrap();
    assert_eq!(app.put(&ana, again, &[], None).await.0, StatusCode::OK);
    check(ana.id, (8, 4)).await;
}

/// The counters the triggers keep (each annotator's labels and frontiers per step, the
/// annotators who finished each step, the histogram of those, each annotator's finished steps)
/// equal a count of the tables after every kind of label write: first saves and re-saves on the
/// page, a labels CSV import (new labels, changed ones, a step left partial), a label removed and
/// a frontier added to a step already labelled.
#[tokio::test]
async fn the_counters_equal_a_count_of_the_tables_after_every_kind_of_write() {
    let app = app_with(12, 2, None).await;
    let ana = app.user("ana", Role::Annotator).await;
    let ben = app.user("ben", Role::Annotator).await;
    let store = &app.t.store;
    let check = |when: &'static str| async move {
        let kept: Vec<(i64, i64, i64, i64)> = store
            .raw_rows(
                "SELECT step_id, annotator_id, n, needed FROM step_label_counts WHERE n > 0 \
                 ORDER BY 1, 2",
                (),
            )
            .await
            .unwrap();
        let counted: Vec<(i64, i64, i64, i64)> = store
            .raw_rows(
                "SELECT f.step_id, l.annotator_id, count(*), \
                        (SELECT count(*) FROM frontiers g WHERE g.step_id = f.step_id) \
                 FROM labels l JOIN frontiers f ON f.id = l.frontier_id \
                 GROUP BY 1, 2 ORDER BY 1, 2",
                (),
            )
            .await
            .unwrap();
        assert_eq!(kept, counted, "labels per step and annotator, {when}");
        let finished = "SELECT f.step_id, l.annotator_id FROM labels l \
                        JOIN frontiers f ON f.id = l.frontier_id GROUP BY 1, 2 \
                        HAVING count(*) >= (SELECT count(*) FROM frontiers g \
                                            WHERE g.step_id = f.step_id)";
        let fill: Vec<(i64, i64)> = store
            .raw_rows("SELECT step_id, done FROM step_fill ORDER BY 1", ())
            .await
            .unwrap();
        let fill_counted: Vec<(i64, i64)> = store
            .raw_rows(
                &format!(
                    "SELECT s.id, (SELECT count(*) FROM ({finished}) d WHERE d.step_id = s.id) \
                     FROM steps s ORDER BY 1"
                ),
                (),
            )
            .await
            .unwrap();
        assert_eq!(fill, fill_counted, "finished annotators per step, {when}");
        let histogram: Vec<(i64, i64)> = store
            .raw_rows(
                "SELECT done, steps FROM fill_histogram WHERE steps > 0 ORDER BY 1",
                (),
            )
            .await
            .unwrap();
        let histogram_counted: Vec<(i64, i64)> = store
            .raw_rows(
                "SELECT done, count(*) FROM step_fill GROUP BY 1 ORDER BY 1",
                (),
            )
            .await
            .unwrap();
        assert_eq!(histogram, histogram_counted, "fill histogram, {when}");
        let done: Vec<(i64, i64)> = store
            .raw_rows(
                "SELECT annotator_id, steps FROM annotator_done WHERE steps > 0 ORDER BY 1",
                (),
            )
            .await
            .unwrap();
        let done_counted: Vec<(i64, i64)> = store
            .raw_rows(
                &format!("SELECT annotator_id, count(*) FROM ({finished}) GROUP BY 1 ORDER BY 1"),
                (),
            )
            .await
            .unwrap();
        assert_eq!(done, done_counted, "finished steps per annotator, {when}");
        kept.len()
    };
    // First saves, then one re-saved with other labels.
    let mut anas = Vec::new();
    for k in 0..6 {
        let s = app.next(&ana).await.unwrap();
        let bad: &[&str] = if k % 2 == 0 { &["A"] } else { &[] };
        assert_eq!(app.put(&ana, s, bad, None).await.0, StatusCode::OK);
        anas.push(s);
    }
    for _ in 0..2 {
        let s = app.next(&ben).await.unwrap();
        assert_eq!(app.put(&ben, s, &["B"], None).await.0, StatusCode::OK);
    }
    assert_eq!(
        app.put(&ana, anas[1], &["A", "C"], None).await.0,
        StatusCode::OK
    );
    assert!(check("after the page's saves").await > 0);
    // A labels CSV: ana's rows given to ben as well (new labels for him, the last frontier of one
    // step left out, so it stays partial) and one of ana's own labels changed.
    let (csv, _) = store.labels_csv().await.unwrap();
    let text = String::from_utf8(csv).unwrap();
    let mut lines: Vec<String> = text.lines().map(str::to_string).collect();
    let header = lines.remove(0);
    // episode,step of the steps ben labelled himself.
    let step_of = |l: &str| l.splitn(3, ',').take(2).collect::<Vec<_>>().join(",");
    let bens: std::collections::BTreeSet<String> = lines
        .iter()
        .filter(|l| l.contains(",ben,"))
        .map(|l| step_of(l))
        .collect();
    let mut out = vec![header];
    let mut left_out = false;
    for l in &lines {
        out.push(l.clone());
        if bens.contains(&step_of(l)) {
            continue;
        }
        if let Some(rest) = l.strip_suffix(",bad").or(l.strip_suffix(",not_bad")) {
            let label = &l[rest.len() + 1..];
            if let Some(key) = rest.strip_suffix(",ana") {
                if !left_out && key.ends_with(",C") {
                    left_out = true;
                    continue;
                }
                out.push(format!("{key},ben,{label}"));
            }
        }
    }
    let flip = out
        .iter()
        .position(|l| l.ends_with(",ana,not_bad"))
        .expect("ana has a not-bad label");
    out[flip] = out[flip].replace(",ana,not_bad", ",ana,bad");
    let mut csv = out.join("\n");
    csv.push('\n');
    store.import_labels(csv.as_bytes()).await.unwrap();
    check("after a labels CSV import").await;
    // A label removed, and a frontier added to a step both annotators labelled.
    store
        .raw_execute(
            "DELETE FROM labels WHERE id = (SELECT min(id) FROM labels WHERE annotator_id = ?)",
            (ben.id,),
        )
        .await
        .unwrap();
    check("after a label was removed").await;
    store
        .raw_execute(
            "INSERT INTO frontiers (step_id, position, letter, image_sha256, score, logit) \
             SELECT step_id, 99, 'Z', image_sha256, score, logit FROM frontiers WHERE id = \
               (SELECT min(l.frontier_id) FROM labels l WHERE l.annotator_id = ?)",
            (ana.id,),
        )
        .await
        .unwrap();
    check("after a frontier was added").await;
    // Saved once more on the page: the new frontier labelled, the step finished again.
    let step: i64 = store
        .raw_scalar("SELECT step_id FROM frontiers WHERE letter = 'Z'", ())
        .await
        .unwrap();
    assert_eq!(app.put(&ana, step, &["Z"], None).await.0, StatusCode::OK);
    check("after the step was saved again").await;
}

/// An annotator far ahead of the others: rule 2 ("steps others started first") looks at the
/// first `STARTED_WINDOW` partly filled steps while untouched steps remain, so her `next` does
/// not walk all of her own finished steps; a step another annotator started beyond that window
/// still reaches her once nothing untouched is left, and a newcomer gets the half-labelled
/// steps first.
#[tokio::test]
async fn an_annotator_far_ahead_still_gets_every_step() {
    use ptp_calib::store::queue::STARTED_WINDOW;
    use ptp_calib::store::save::{SaveRequest, Source};
    let app = app_with(80, 2, None).await;
    let ana = app.user("ana", Role::Annotator).await;
    let ben = app.user("ben", Role::Annotator).await;
    let carl = app.user("carl", Role::Annotator).await;
    let mut anas = Vec::new();
    for _ in 0..70 {
        let s = app.next(&ana).await.unwrap();
        assert_eq!(app.put(&ana, s, &[], None).await.0, StatusCode::OK);
        anas.push(s);
    }
    assert!(anas.len() as i64 > STARTED_WINDOW);
    // ben has labelled the last step of the last episode (beyond ana's window of her own
    // partly filled steps), written through the store as an import or API client would.
    let last: i64 = app
        .t
        .store
        .raw_scalar("SELECT max(id) FROM steps", ())
        .await
        .unwrap();
    assert!(!anas.contains(&last));
    // Saves follow the queue: the step was handed to ben.
    app.t.store.give_step(last, ben.id).await.unwrap();
    app.t
        .store
        .save_labels(SaveRequest {
            step_id: last,
            annotator: ben.id,
            per_step: 2,
            bad: vec!["A".into()],
            unsure: Vec::new(),
            step_unsure: false,
            note: None,
            flag: None,
            source: Source::Api,
        })
        .await
        .unwrap();
    // ana: the untouched steps first (her window holds only her own), then ben's, then nothing.
    let mut rest = Vec::new();
    while let Some(s) = app.next(&ana).await {
        assert_eq!(app.put(&ana, s, &[], None).await.0, StatusCode::OK);
        rest.push(s);
        assert!(rest.len() <= 10);
    }
    assert_eq!(rest.len(), 10, "{rest:?}");
    assert_eq!(
        rest.last(),
        Some(&last),
        "ben's step comes once nothing untouched is left"
    );
    // carl, new: the half-labelled steps first, in import order.
    assert_eq!(app.next(&carl).await, Some(anas[0]));
}

/// The step page's progress for an annotator whose count walks more steps than an inline read
/// should (an annotator far ahead: thousands of finished, partly filled steps) is counted on the
/// engine's read pool, off the request's thread, and is the same figure. "Off the request
/// thread" is measured: a step page's own reads run inline on the request's thread (a near
/// annotator's page runs nothing on the pool), and the far-ahead page runs exactly one read on
/// the pool — the walk.
///
/// Mutation: the walk moved onto the request thread — `INLINE_PROGRESS_WALK` raised to
/// `i64::MAX` (the inline read walks everything), or `page.mine` counted through `read_inline`
/// instead of `Store::my_progress` — leaves the pool untouched and fails the second count.
#[tokio::test]
async fn my_progress_of_an_annotator_far_ahead_is_counted_off_the_request_thread() {
    let app = app_with(2_200, 2, None).await;
    let ana = app.user("ana", Role::Annotator).await;
    let ben = app.user("ben", Role::Annotator).await;
    // 2,100 finished steps of ana's, written in one statement (the triggers keep the counts).
    app.t
        .store
        .raw_execute(
            "INSERT INTO labels (frontier_id, annotator_id, label, updated_at_ms) \
             SELECT f.id, ?, 'not_bad', 0 FROM frontiers f WHERE f.step_id <= 2100",
            (ana.id,),
        )
        .await
        .unwrap();
    let store = &app.t.store;
    // ben, near (nothing labelled): his page is read inline, nothing on the pool.
    let b = app.next(&ben).await.unwrap();
    let before = store.pool_reads();
    let (st, html) = app.page(&format!("/steps/{b}"), &ben).await;
    assert_eq!(st, StatusCode::OK);
    assert!(html.contains("<span id=\"my-done\">0</span>"), "{html}");
    assert_eq!(
        store.pool_reads() - before,
        0,
        "a near annotator's step page runs no read on the pool"
    );
    // ana, far ahead: the same page, and one read on the pool for her count.
    let s = app.next(&ana).await.unwrap();
    let before = store.pool_reads();
    let (st, html) = app.page(&format!("/steps/{s}"), &ana).await;
    let on_the_pool = store.pool_reads() - before;
    assert_eq!(st, StatusCode::OK);
    assert!(
        html.contains(
            "<span id=\"my-done\">2100</span> done · <span id=\"my-left\">100</span> left for you"
        ),
        "{}",
        &html[html.find("my-done").unwrap_or(0)..][..200]
    );
    assert_eq!(
        on_the_pool, 1,
        "the far-ahead count runs on the read pool, not on the request's thread"
    );
}

/// A request that asks for JSON never gets a redirect without a session: 401 in
/// the app's error shape (the page's script reads it and keeps the marks); a page still goes to
/// the login.
#[tokio::test]
async fn a_script_without_a_session_gets_401_json_and_a_page_the_login() {
    use axum::body::Body;
    use axum::http::{Request, header};
    let app = app_with(2, 2, None).await;
    let ana = app.user("ana", Role::Annotator).await;
    let s = app.next(&ana).await.unwrap();
    app.t
        .store
        .raw_execute("DELETE FROM sessions", ())
        .await
        .unwrap();
    let json_asks: [(&str, &str, &str, &str); 4] = [
        ("POST", "/steps/{s}", "accept", "application/json"),
        ("POST", "/steps/{s}", "content-type", "application/json"),
        ("POST", "/steps/{s}/lease", "accept", "application/json"),
        ("GET", "/steps/{s}/prefetch", "accept", "application/json"),
    ];
    for (method, path, name, value) in json_asks {
        let path = path.replace("{s}", &s.to_string());
        let mut req = Request::builder()
            .method(method)
            .uri(&path)
            .header(header::HOST, "127.0.0.1:8080")
            .header(header::ORIGIN, "http://127.0.0.1:8080")
            .header(header::COOKIE, &ana.cookie)
            .header(name, value);
        if name != "content-type" {
            req = req.header(header::CONTENT_TYPE, "application/x-www-form-urlencoded");
        }
        let (st, h, b) = app
            .send(req.body(Body::from("bad=A&then=next")).unwrap())
            .await;
        assert_eq!(
            st,
            StatusCode::UNAUTHORIZED,
            "{method} {path} ({name}): {b}"
        );
        assert!(h.get(header::LOCATION).is_none(), "{method} {path}");
        assert!(h[header::CONTENT_TYPE].to_str().unwrap().contains("json"));
        let v: Value = serde_json::from_str(&b).unwrap();
        assert_eq!(v, json!({"error": "your session has ended: sign in again"}));
    }
    assert_eq!(app.count("SELECT count(*) FROM labels").await, 0);
    // A page (or a plain form post) without a session still goes to the login.
    let (st, body) = app.page(&format!("/steps/{s}"), &ana).await;
    assert!(st.is_redirection(), "{st}");
    assert_eq!(body, "/login");
    let (st, h, _) = app
        .form(&format!("/steps/{s}"), &ana, "then=next", ORIGIN)
        .await;
    assert!(st.is_redirection(), "{st}");
    assert_eq!(h[header::LOCATION], "/login");
}

/// Flags someone can resolve. A reviewer sets a flagged step aside (a reason is
/// required) or sends it back to the queue; each resolution is stored with who and when; an
/// annotator cannot resolve; a set-aside step is counted apart in agreement and export, and the
/// queue no longer hands it out.
#[tokio::test]
async fn flags_are_resolved_by_reviewers_and_set_aside_steps_are_counted_apart() {
    use ptp_calib::calib::agreement::{AgreementOptions, agreement};
    let app = app_with(4, 2, None).await;
    let ana = app.user("ana", Role::Annotator).await;
    let judy = app.user("judy", Role::Adjudicator).await;
    let root = app.user("root", Role::Admin).await;
    // Ana labels every step (A bad), flags step 2.
    let mut steps = Vec::new();
    while let Some(s) = app.next(&ana).await {
        let flag = (steps.len() == 1).then_some("broken images");
        assert_eq!(
            app.put(&ana, s, &["A", "B", "C"], flag).await.0,
            StatusCode::OK
        );
        steps.push(s);
    }
    assert_eq!(steps.len(), 4);
    let flagged = steps[1];
    // Nobody but a reviewer resolves; nothing to resolve on an unflagged step.
    let (st, _, _) = app
        .form(
            &format!("/flags/{flagged}"),
            &ana,
            "outcome=set_aside&reason=x",
            ORIGIN,
        )
        .await;
    assert_eq!(st, StatusCode::FORBIDDEN);
    assert_eq!(app.page("/flags", &ana).await.0, StatusCode::FORBIDDEN);
    let (st, _, b) = app
        .script_form(&format!("/flags/{}", steps[0]), &judy, "outcome=requeue")
        .await;
    assert_eq!(st, StatusCode::CONFLICT, "{b}");
    // The page lists the flag with the annotator's reason; setting aside needs a reason.
    let (st, html) = app.page("/flags", &judy).await;
    assert_eq!(st, StatusCode::OK);
    assert!(
        html.contains(&format!("id=\"flag-step-{flagged}\"")),
        "{html}"
    );
    assert!(html.contains("broken images") && html.contains("ana"));
    let (st, _, b) = app
        .script_form(
            &format!("/flags/{flagged}"),
            &judy,
            "outcome=set_aside&reason=+",
        )
        .await;
    assert_eq!(st, StatusCode::UNPROCESSABLE_ENTITY, "{b}");
    assert!(b.contains("\"field\":\"reason\""), "{b}");
    let (st, h, _) = app
        .form(
            &format!("/flags/{flagged}"),
            &judy,
            "outcome=set_aside&reason=the+snapshots+are+black",
            ORIGIN,
        )
        .await;
    assert!(st.is_redirection(), "{st}");
    assert_eq!(h["location"], format!("/flags?done={flagged}"));
    let stored: Vec<(String, String, String, i64)> = app
        .t
        .store
        .raw_rows(
            "SELECT x.outcome, x.reason, a.name, x.resolved_at_ms FROM flag_resolutions x \
             JOIN annotators a ON a.id = x.resolved_by WHERE x.step_id = ?",
            (flagged,),
        )
        .await
        .unwrap();
    assert_eq!(stored.len(), 1);
    assert_eq!(
        (
            stored[0].0.as_str(),
            stored[0].1.as_str(),
            stored[0].2.as_str()
        ),
        ("set_aside", "the snapshots are black", "judy")
    );
    assert!(stored[0].3 > 0);
    let open: i64 = app
        .t
        .store
        .raw_scalar(
            "SELECT count(*) FROM flags WHERE resolved_at_ms IS NULL",
            (),
        )
        .await
        .unwrap();
    assert_eq!(open, 0, "the flag is closed");
    let steps_now = app.t.store.load_dataset().await.unwrap();
    let r = agreement(&steps_now, &AgreementOptions::default());
    assert_eq!((r.flagged_steps, r.set_aside_steps), (0, 1));
    let v = serde_json::to_value(&r).unwrap();
    assert_eq!(v["set_aside_steps"], 1);
    let ex = ptp_calib::export::build(
        &steps_now,
        ptp_calib::calib::policy::Policy::Either,
        false,
        "2026-01-01T00:00:00Z",
        "test",
    )
    .unwrap();
    assert_eq!(
        (ex.manifest.flagged_steps, ex.manifest.set_aside_steps),
        (0, 1)
    );
    let file = |name: &str| -> Value {
        serde_json::from_slice(&ex.files.iter().find(|(n, _)| n == name).unwrap().1).unwrap()
    };
    assert_eq!(file("ecdf.json")["source"]["set_aside_steps"], 1);
    assert_eq!(file("manifest.json")["set_aside_steps"], 1);
    // Set aside: the admin's page shows it with who; the queue no longer hands it out.
    let (_, html) = app.page("/flags", &root).await;
    assert!(
        html.contains(&format!("id=\"aside-step-{flagged}\"")),
        "{html}"
    );
    assert!(html.contains("judy") && html.contains("the snapshots are black"));
    let ben = app.user("ben", Role::Annotator).await;
    let left = |u: &User| {
        let (app, token) = (&app, u.token.clone());
        async move {
            let u = User {
                id: 0,
                token,
                cookie: String::new(),
            };
            app.api("GET", "/api/progress", &u, None).await.1["mine"]["steps_left"].clone()
        }
    };
    assert_eq!(left(&ben).await, 3, "the set-aside step is left for nobody");
    let mut ben_got = Vec::new();
    while let Some(s) = app.next(&ben).await {
        assert_eq!(app.put(&ben, s, &[], None).await.0, StatusCode::OK);
        ben_got.push(s);
        assert!(ben_got.len() <= 4);
    }
    assert!(!ben_got.contains(&flagged), "{ben_got:?}");
    // Back to the queue: counted again, handed out again.
    let (st, _, b) = app
        .script_form(&format!("/flags/{flagged}"), &root, "outcome=requeue")
        .await;
    assert_eq!(st, StatusCode::OK, "{b}");
    let v: Value = serde_json::from_str(&b).unwrap();
    assert_eq!(
        (&v["outcome"], &v["resolved_by"]),
        (&json!("requeued"), &json!("root"))
    );
    let r = agreement(
        &app.t.store.load_dataset().await.unwrap(),
        &AgreementOptions::default(),
    );
    assert_eq!((r.flagged_steps, r.set_aside_steps), (0, 0));
    assert_eq!(left(&ben).await, 1, "back in the queue, left for ben");
    assert_eq!(app.next(&ben).await, Some(flagged));
    let n: i64 = app
        .t
        .store
        .raw_scalar(
            "SELECT count(*) FROM flag_resolutions WHERE step_id = ?",
            (flagged,),
        )
        .await
        .unwrap();
    assert_eq!(n, 2, "both resolutions are kept");
}
