//! The labelling pages: `/` (next step), the step page, saving, the lease heartbeat, the
//! prefetch hint and "my recent steps". Pages work without JavaScript (plain forms); the small
//! script in `static/app.js` adds keys, save status, retries and prefetching.

use super::AppState;
use super::auth::{Annotator, Form, Page, SameOrigin, Script, SignedIn, wants_json};
use super::error::{AppError, AppJson, PageError};
use crate::store::Account;
use crate::store::annotate::{HistoryRow, MyStep, SaveRequest, Source, StepView};
use crate::store::queue::Access;
use askama::Template;
use askama_web::WebTemplate;
use axum::Router;
use axum::extract::{Path, State};
use axum::http::{HeaderMap, header};
use axum::response::{IntoResponse, Redirect, Response};
use axum::routing::{get, post};
use serde::Serialize;

/// Routes of this area.
pub fn router() -> Router<AppState> {
    Router::new()
        .route("/", get(home))
        .route("/steps/{step_id}", get(step_page).post(save))
        .route("/steps/{step_id}/lease", post(heartbeat))
        .route("/steps/{step_id}/prefetch", get(prefetch))
        .route("/mine", get(mine))
}

#[derive(Template, WebTemplate)]
#[template(path = "pages/nothing_left.html")]
struct NothingLeft {
    user: Account,
    done: i64,
}

/// `/`: an annotator goes to their next step (or learns nothing is left); an admin to progress,
/// an adjudicator to the adjudication queue (neither labels).
async fn home(State(state): State<AppState>, user: SignedIn) -> Result<Response, PageError> {
    let user = user.into_account();
    if user.is_admin() {
        return Ok(Redirect::to("/progress").into_response());
    }
    if !user.labels() {
        return Ok(Redirect::to("/adjudicate").into_response());
    }
    let next = state.store().next_step(user.id, state.per_step()).await?;
    match next {
        Some(step) => Ok(Redirect::to(&format!("/steps/{step}")).into_response()),
        None => {
            let done = state.store().steps_done_by(user.id).await?;
            Ok(NothingLeft { user, done }.into_response())
        }
    }
}

/// A frontier card as the template needs it.
pub struct Card {
    /// Letter.
    pub letter: String,
    /// Thumbnail URL (the full image when no thumbnail exists).
    pub thumb_url: String,
    /// Full-resolution URL.
    pub image_url: String,
    /// Currently labelled bad by this annotator.
    pub bad: bool,
}

/// The cards of a step, in position order.
pub fn cards(view: &StepView) -> Vec<Card> {
    view.frontiers
        .iter()
        .map(|f| Card {
            letter: f.letter.clone(),
            thumb_url: if f.has_thumb {
                format!("/thumbs/{}", f.image_sha256)
            } else {
                format!("/images/{}", f.image_sha256)
            },
            image_url: format!("/images/{}", f.image_sha256),
            bad: view.labels.get(&f.letter).is_some_and(|l| l.is_bad()),
        })
        .collect()
}

#[derive(Template, WebTemplate)]
#[template(path = "pages/step.html")]
struct StepPage {
    user: Account,
    view: StepView,
    cards: Vec<Card>,
    map_url: Option<String>,
    saved: bool,
    prev: Option<i64>,
    history: Vec<HistoryRow>,
    my_done: i64,
    steps_total: i64,
    steps_done: i64,
    percent: i64,
    flag_key: &'static str,
}

impl StepPage {
    fn when(&self, ms: &i64) -> String {
        fmt_ms(ms)
    }
}

/// 404 for no such step, 409 when it has all the annotators it needs: why an annotator may not
/// open a step (the step page and `GET /api/steps/{id}` both answer so).
pub(super) fn refuse(access: Access) -> Result<(), AppError> {
    match access {
        Access::Missing => Err(AppError::NotFound),
        Access::Full => Err(AppError::Conflict(
            "this step already has all the annotators it needs".into(),
        )),
        Access::Mine | Access::Leased | Access::Free => Ok(()),
    }
}

/// `GET /steps/{step_id}`: the step page.
async fn step_page(
    State(state): State<AppState>,
    user: Annotator<Page>,
    Path(step_id): Path<i64>,
) -> Result<Response, PageError> {
    let user = user.into_account();
    let (access, page) = state
        .store()
        .open_step_page(step_id, user.id, state.per_step())
        .await?;
    refuse(access)?;
    let page = page.ok_or(AppError::NotFound)?;
    let (view, prev, history, my_done, counts) = (
        page.view,
        page.previous,
        page.history,
        page.my_done,
        page.counts,
    );
    let percent = (counts.steps_done * 100)
        .checked_div(counts.steps)
        .unwrap_or(100);
    let flag_key = if view
        .frontiers
        .iter()
        .any(|f| f.letter.eq_ignore_ascii_case("f"))
    {
        "Shift+F"
    } else {
        "F"
    };
    let page = StepPage {
        cards: cards(&view),
        map_url: view.map_sha256.as_ref().map(|s| format!("/images/{s}")),
        saved: access == Access::Mine,
        prev,
        history,
        my_done,
        steps_total: counts.steps,
        steps_done: counts.steps_done,
        percent,
        flag_key,
        user,
        view,
    };
    Ok(([(header::CACHE_CONTROL, "no-store")], page).into_response())
}

/// What the step form's script gets back from a save.
#[derive(Serialize)]
struct SavedJson {
    saved: bool,
    labels: std::collections::BTreeMap<String, crate::calib::policy::Label>,
    flag: Option<String>,
    changed: usize,
    next: String,
}

/// `POST /steps/{step_id}`: the step form. Fields: `bad` (repeated letters), `flag` (reason,
/// empty = none), `then` (`next` to go on, anything else to stay). Answers JSON to the script
/// (`Accept: application/json`), a redirect to a plain form.
async fn save(
    _: SameOrigin,
    State(state): State<AppState>,
    user: Annotator<Form>,
    Path(step_id): Path<i64>,
    headers: HeaderMap,
    axum::Form(fields): axum::Form<Vec<(String, String)>>,
) -> Response {
    let user = user.into_account();
    let json = wants_json(&headers);
    let result = async {
        let bad: Vec<String> = fields
            .iter()
            .filter(|(k, _)| k == "bad")
            .map(|(_, v)| v.clone())
            .collect();
        let flag = fields
            .iter()
            .find(|(k, _)| k == "flag")
            .map(|(_, v)| v.as_str());
        let saved = state
            .store()
            .save_labels(SaveRequest {
                step_id,
                annotator: user.id,
                per_step: state.per_step(),
                bad,
                flag: flag.map(str::to_string),
                source: Source::Web,
            })
            .await?;
        Ok::<_, AppError>(saved)
    }
    .await;
    let go_next = fields.iter().any(|(k, v)| k == "then" && v == "next");
    match (result, json) {
        (Ok(saved), true) => AppJson(SavedJson {
            saved: true,
            labels: saved.labels,
            flag: saved.flag,
            changed: saved.changed,
            next: if go_next {
                "/".to_string()
            } else {
                format!("/steps/{step_id}")
            },
        })
        .into_response(),
        (Ok(_), false) if go_next => Redirect::to("/").into_response(),
        (Ok(_), false) => Redirect::to(&format!("/steps/{step_id}")).into_response(),
        (Err(e), true) => e.into_response(),
        (Err(e), false) => PageError(e).into_response(),
    }
}

/// `POST /steps/{step_id}/lease`: the page's heartbeat renews the lease while it is open.
#[derive(Serialize)]
struct Held {
    held: bool,
}

async fn heartbeat(
    _: SameOrigin,
    State(state): State<AppState>,
    user: Annotator<Script>,
    Path(step_id): Path<i64>,
) -> Result<AppJson<Held>, AppError> {
    let held = state
        .store()
        .renew_lease(step_id, user.account().id, state.per_step())
        .await?;
    if held {
        Ok(AppJson(Held { held: true }))
    } else {
        Err(AppError::Conflict("this step cannot be held".into()))
    }
}

/// `GET /steps/{step_id}/prefetch`: image URLs of the step `next` would most likely give after
/// this one (not leased), so the script can warm the browser cache.
#[derive(Serialize)]
struct Prefetch {
    urls: Vec<String>,
}

async fn prefetch(
    State(state): State<AppState>,
    user: Annotator<Script>,
    Path(step_id): Path<i64>,
) -> Result<AppJson<Prefetch>, AppError> {
    let view = state
        .store()
        .peek_next_view(user.account().id, state.per_step(), step_id)
        .await?;
    let mut urls = Vec::new();
    if let Some(view) = view {
        if let Some(m) = &view.map_sha256 {
            urls.push(format!("/images/{m}"));
        }
        urls.extend(cards(&view).into_iter().map(|c| c.thumb_url));
    }
    Ok(AppJson(Prefetch { urls }))
}

#[derive(Template, WebTemplate)]
#[template(path = "pages/mine.html")]
struct MinePage {
    user: Account,
    steps: Vec<MyStep>,
}

impl MinePage {
    fn when(&self, ms: &i64) -> String {
        fmt_ms(ms)
    }
}

/// `GET /mine`: my recent steps, to reopen and change.
async fn mine(State(state): State<AppState>, user: Annotator<Page>) -> Result<Response, PageError> {
    let user = user.into_account();
    let steps = state.store().recent_steps(user.id, 200).await?;
    Ok(MinePage { user, steps }.into_response())
}

/// Formats Unix milliseconds as `YYYY-MM-DD HH:MM:SS UTC` for templates.
pub fn fmt_ms(ms: &i64) -> String {
    crate::provenance::utc_display(*ms)
}
