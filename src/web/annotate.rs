//! The labelling pages: `/` (next step), the step page, saving, the lease heartbeat, the
//! prefetch hint and "my recent steps". Pages work without JavaScript (plain forms); the small
//! script in `static/app.js` adds keys, save status, retries and prefetching.

use super::AppState;
use super::auth::{Annotator, Form, Page, SameOrigin, Script, SignedIn};
use super::error::{AppError, AppJson, PageError, wants_json};
use super::map::{self, MapView};
use crate::calib::policy::Label;
use crate::store::Account;
use crate::store::progress::{MyProgress, MyStep};
use crate::store::queue::Access;
use crate::store::save::{SaveRequest, Saved, Source};
use crate::store::step_view::{AnnotatorView, Change, HistoryRow, SeenBefore};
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
        .route("/grids/{sha}", get(map::grid_png))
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
    /// Marked unsure by this annotator.
    pub unsure: bool,
    /// New since this annotator's previous step of the episode.
    pub new: bool,
    /// The same frontier in an earlier step this annotator was shown.
    pub before: Option<SeenBefore>,
}

impl Card {
    /// The continuity hint, e.g. `you said bad at step 3` (empty when there is none; the page's
    /// script fills in a label it saved itself since the page was rendered).
    pub fn hint(&self) -> String {
        match &self.before {
            None => String::new(),
            Some(b) => match b.label {
                Some(Label::Bad) => format!("you said bad at step {}", b.step),
                Some(Label::NotBad) => format!("you said not bad at step {}", b.step),
                None => format!("also at step {}", b.step),
            },
        }
    }
}

/// The cards of a step, in position order.
pub fn cards(view: &AnnotatorView) -> Vec<Card> {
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
            unsure: view.unsure.contains(&f.letter),
            new: f.seen.new,
            before: f.seen.before.clone(),
        })
        .collect()
}

/// One row of the step page's "my changes" table, as text.
pub struct HistoryLine {
    /// The frontier's letter, or `step` for the step's unsure mark and note.
    pub letter: String,
    /// The change, e.g. `not_bad → bad (unsure)` or `note: – → "dark"`.
    pub change: String,
    /// `web`, `api` or `import`.
    pub source: String,
    /// When (Unix ms).
    pub changed_at_ms: i64,
    /// Made after this annotator had been shown a later step of the episode.
    pub after_later: bool,
}

impl HistoryLine {
    /// A history row as the table shows it.
    pub fn of(row: HistoryRow) -> HistoryLine {
        fn label(l: Option<(Label, bool)>) -> String {
            match l {
                None => "–".into(),
                Some((l, true)) => format!("{} (unsure)", l.as_str()),
                Some((l, false)) => l.as_str().to_string(),
            }
        }
        fn note(n: &Option<String>) -> String {
            match n {
                None => "–".into(),
                Some(n) => format!("{n:?}"),
            }
        }
        let (letter, change) = match row.change {
            Change::Label { letter, old, new } => {
                (letter, format!("{} → {}", label(old), label(Some(new))))
            }
            Change::Step { unsure, note: text } => {
                let mut parts = Vec::new();
                if let Some(u) = unsure {
                    parts.push(
                        if u {
                            "unsure about the step"
                        } else {
                            "no longer unsure"
                        }
                        .to_string(),
                    );
                }
                if let Some((old, new)) = &text {
                    parts.push(format!("note: {} → {}", note(old), note(new)));
                }
                ("step".to_string(), parts.join("; "))
            }
        };
        HistoryLine {
            letter,
            change,
            source: row.source,
            changed_at_ms: row.changed_at_ms,
            after_later: row.after_later,
        }
    }
}

#[derive(Template, WebTemplate)]
#[template(path = "pages/step.html")]
struct StepPage {
    user: Account,
    view: AnnotatorView,
    cards: Vec<Card>,
    map: Option<MapView>,
    map_url: Option<String>,
    saved: bool,
    prev: Option<i64>,
    history: Vec<HistoryLine>,
    mine: MyProgress,
}

impl StepPage {
    fn when(&self, ms: &i64) -> String {
        fmt_ms(ms)
    }
    /// The episode's short label.
    fn episode(&self) -> String {
        short_episode(&self.view.header.episode_id)
    }
    /// Whether this annotator's saved label of `letter` is bad.
    fn is_bad(&self, letter: &str) -> bool {
        self.cards.iter().any(|c| c.letter == letter && c.bad)
    }
    /// A map badge's extra classes (the shared map partial): a card marked bad marks its badge.
    fn marker_class(&self, letter: &str) -> &'static str {
        if self.is_bad(letter) { " is-bad" } else { "" }
    }
    /// What a badge is, and what a click on it does.
    fn marker_legend(&self) -> &'static str {
        "frontier (click: bad)"
    }
    /// No further badge styles on the annotator's map.
    fn legend_extra(&self) -> [(&'static str, &'static str); 0] {
        []
    }
    /// How many cards are marked bad as served.
    fn bad_count(&self) -> usize {
        self.cards.iter().filter(|c| c.bad).count()
    }
}

/// A short label for an episode id, shown in place of a long logger id (a UUID, a hash): its
/// first 8 characters (up to the first `-`) when the id is longer than 12, else the id. Pages
/// carry the full id in a tooltip.
pub fn short_episode(id: &str) -> String {
    if id.chars().count() <= 12 {
        return id.to_string();
    }
    let head: String = id.chars().take_while(|c| *c != '-').take(8).collect();
    if head.chars().count() >= 4 {
        head
    } else {
        id.chars().take(8).collect()
    }
}

/// 404 for no such step, 409 when it has all the annotators it needs or the queue did not give
/// it to this annotator (one wording for both: it must not tell her others' progress): why an
/// annotator may not open a step (the step page and `GET /api/steps/{id}` both answer so).
pub(super) fn refuse(access: Access) -> Result<(), AppError> {
    match access {
        Access::Missing => Err(AppError::NotFound),
        Access::Full | Access::Free => Err(AppError::Conflict(super::error::NOT_OPEN.into())),
        Access::Waiting => Err(AppError::Conflict(super::error::WAITING.into())),
        Access::Mine | Access::Leased => Ok(()),
    }
}

/// `GET /steps/{step_id}`: the step page.
async fn step_page(
    State(state): State<AppState>,
    user: Annotator<Page>,
    Path(step_id): Path<i64>,
) -> Result<Response, PageError> {
    let page = step_page_of(&state, user.into_account(), step_id).await?;
    Ok(([(header::CACHE_CONTROL, "no-store")], page).into_response())
}

/// The step page of `step_id` for `user`, when the queue lets them open it (the rule of
/// [`refuse`]): what `GET /steps/{id}` serves and a save's answer carries for the step ahead.
async fn step_page_of(
    state: &AppState,
    user: crate::store::Account,
    step_id: i64,
) -> Result<StepPage, AppError> {
    let (access, page) = state
        .store()
        .open_step_page(step_id, user.id, state.per_step())
        .await?;
    refuse(access)?;
    let page = page.ok_or(AppError::NotFound)?;
    let view = page.view;
    let map = match &view.grid {
        Some(g) => {
            let explored = state
                .grids()
                .explored(&g.sha256, state.data().image_path(&g.sha256))
                .await;
            Some(map::layout(g, &view.frontiers, explored))
        }
        None => None,
    };
    // Without a grid, the map rendered at import, if any; a logged `map_image` never (3D-Mem's
    // own map can mark the frontier the VLM picked).
    let map_url = view
        .header
        .map_sha256
        .as_ref()
        .map(|s| format!("/images/{s}"));
    Ok(StepPage {
        cards: cards(&view),
        map,
        map_url,
        saved: access == Access::Mine,
        prev: page.previous,
        history: page.history.into_iter().map(HistoryLine::of).collect(),
        mine: page.mine,
        user,
        view,
    })
}

/// What the step form's script gets back from a save or a skip.
#[derive(Serialize)]
struct SavedJson {
    saved: bool,
    skipped: bool,
    /// What the store holds now (labels, unsure, note, flag, changed, after_later).
    #[serde(flatten)]
    state: Saved,
    next: String,
    progress: MyProgress,
    /// The page of the step the script fetched ahead (its `ahead` field), rendered once this
    /// step is saved or skipped — when the queue opens it — so the page swaps it in without
    /// another round trip. Absent when none was named or it cannot be opened.
    #[serde(skip_serializing_if = "Option::is_none")]
    ahead: Option<AheadPage>,
}

/// The step page a save's answer carries for the step ahead.
#[derive(Serialize)]
struct AheadPage {
    step_id: i64,
    html: String,
}

/// The values of a repeated form field.
fn all(fields: &[(String, String)], name: &str) -> Vec<String> {
    fields
        .iter()
        .filter(|(k, _)| k == name)
        .map(|(_, v)| v.clone())
        .collect()
}

fn one<'a>(fields: &'a [(String, String)], name: &str) -> Option<&'a str> {
    fields
        .iter()
        .find(|(k, _)| k == name)
        .map(|(_, v)| v.as_str())
}

/// `POST /steps/{step_id}`: the step form. Fields: `bad` and `unsure` (repeated letters),
/// `step_unsure` (checkbox), `note`, `flag` (reason, empty = none), `then` (`next` to go on,
/// `skip` to skip the step without labelling it, anything else to stay). Answers JSON to the
/// script (`Accept: application/json`), a redirect to a plain form.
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
    let then = one(&fields, "then").unwrap_or("stay");
    let result = async {
        if then == "skip" {
            if !state
                .store()
                .skip_step(step_id, user.id, state.per_step())
                .await?
            {
                return Err(AppError::Conflict(
                    "this step cannot be skipped: it is saved already, or not yours to hold".into(),
                ));
            }
            return Ok(None);
        }
        let saved = state
            .store()
            .save_labels(SaveRequest {
                step_id,
                annotator: user.id,
                per_step: state.per_step(),
                bad: all(&fields, "bad"),
                unsure: all(&fields, "unsure"),
                step_unsure: super::truthy(one(&fields, "step_unsure")),
                note: one(&fields, "note").map(str::to_string),
                flag: one(&fields, "flag").map(str::to_string),
                source: Source::Web,
            })
            .await?;
        Ok::<_, AppError>(Some(saved))
    }
    .await;
    let go_on = then == "next" || then == "skip";
    let next = if go_on {
        "/".to_string()
    } else {
        format!("/steps/{step_id}")
    };
    match (result, json) {
        (Ok(saved), true) => {
            let progress = match state.store().my_progress(user.id, state.per_step()).await {
                Ok(p) => p,
                Err(e) => return AppError::from(e).into_response(),
            };
            let skipped = saved.is_none();
            // The step ahead opens only now, this one saved or skipped (never before: a label
            // is not made after its later step could be seen).
            let ahead = match one(&fields, "ahead").and_then(|a| a.parse::<i64>().ok()) {
                Some(id) if go_on && id != step_id => {
                    match step_page_of(&state, user.clone(), id).await {
                        Ok(page) => page
                            .render()
                            .ok()
                            .map(|html| AheadPage { step_id: id, html }),
                        Err(_) => None,
                    }
                }
                _ => None,
            };
            AppJson(SavedJson {
                saved: !skipped,
                skipped,
                state: saved.unwrap_or_default(),
                next,
                progress,
                ahead,
            })
            .into_response()
        }
        (Ok(_), false) => Redirect::to(&next).into_response(),
        (Err(e), json) => super::error::shaped(e, json),
    }
}

/// `POST /steps/{step_id}/lease`: sent by the page when it shows the step and every two
/// minutes after: records that the step was shown and renews the lease (see
/// [`crate::store::queue::renew`]).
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

/// `GET /steps/{step_id}/prefetch`: the step the annotator gets after this one, leased to them
/// (see [`crate::store::Store::next_after`]), and its image URLs, so the script can load them
/// (hidden) while they work; `grid` is the one of them its map draws as an SVG image. The step's
/// own page and view are served only once this step is saved or skipped ([`Access::Waiting`]).
#[derive(Serialize)]
struct Prefetch {
    step_id: Option<i64>,
    url: Option<String>,
    urls: Vec<String>,
    grid: Option<String>,
}

async fn prefetch(
    State(state): State<AppState>,
    user: Annotator<Script>,
    Path(step_id): Path<i64>,
) -> Result<AppJson<Prefetch>, AppError> {
    let me = user.account().id;
    let next = state
        .store()
        .next_after(me, state.per_step(), step_id)
        .await?;
    let mut urls = Vec::new();
    let mut grid = None;
    if let Some(next) = next {
        if let Some(images) = state.store().step_images(next).await? {
            match (&images.grid_sha256, &images.map_sha256) {
                (Some(g), _) => {
                    let url = format!("/grids/{g}");
                    grid = Some(url.clone());
                    urls.push(url);
                }
                (None, Some(m)) => urls.push(format!("/images/{m}")),
                (None, None) => {}
            }
            urls.extend(images.frontiers.iter().map(|s| format!("/images/{s}")));
        }
    }
    Ok(AppJson(Prefetch {
        step_id: next,
        url: next.map(|n| format!("/steps/{n}")),
        urls,
        grid,
    }))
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
    fn short(&self, id: &str) -> String {
        short_episode(id)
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

#[cfg(test)]
mod tests {
    #[test]
    fn short_episode_labels() {
        use super::short_episode;
        assert_eq!(
            short_episode("2b70c1e2-8f4a-4c1d-9a77-0123456789ab"),
            "2b70c1e2"
        );
        assert_eq!(short_episode("ep-1"), "ep-1");
        assert_eq!(short_episode("kitchen-episode-0042"), "kitchen");
        assert_eq!(short_episode("ab-cdefghijklmnop"), "ab-cdefg");
        assert_eq!(short_episode("0123456789abcdef0123"), "01234567");
    }
}
