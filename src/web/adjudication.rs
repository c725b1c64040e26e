//! Adjudication (adjudicators and admins): the queue of steps with undecided disputed
//! frontiers, and the step view with every annotator's label and the decision form.
//!
//! - `GET /adjudicate[?all=1]` — steps with undecided disputed frontiers (`all`: decided too).
//! - `GET /adjudicate/steps/{step_id}` — question, the step page's map (cropped grid, legend,
//!   letter badges), the snapshots in a grid and on each every annotator's label with their name
//!   (the only page that shows one person's labels to another), with a form; 409 until the step
//!   has all the annotators it needs (`serve --per-step`).
//! - `POST /adjudicate/steps/{step_id}` — `label-<frontier_id>=bad|not_bad` and
//!   `note-<frontier_id>=...` for each decided frontier, saved in one transaction with history;
//!   `then=next` goes on to the next step of the queue. A plain form gets a redirect; the page's
//!   script (`Accept: application/json`) gets `{"changed", "next"}` and shows the next step
//!   itself (prefetched while the adjudicator works).

use super::annotate::short_episode;
use super::auth::{self, Reviewer, SameOrigin};
use super::error::{AppError, AppJson, PageError, wants_json};
use super::map::{self, MapView};
use super::{AppState, truthy};
use crate::calib::policy::Label;
use crate::store::Account;
use crate::store::adjudication::{AdjudicatorView, Decision, MAX_NOTE_CHARS, QueueItem};
use crate::store::notes::AnnotatorNote;
use askama::Template;
use askama_web::WebTemplate;
use axum::extract::{Path, Query, State};
use axum::http::{HeaderMap, header};
use axum::response::{IntoResponse, Redirect, Response};
use axum::routing::get;
use axum::{Form, Router};
use serde::{Deserialize, Serialize};
use std::collections::{HashMap, HashSet};

/// Routes of this area.
pub fn router() -> Router<AppState> {
    Router::new().route("/adjudicate", get(queue_page)).route(
        "/adjudicate/steps/{step_id}",
        get(adjudicate_page).post(adjudicate_post),
    )
}

#[derive(Template, WebTemplate)]
#[template(path = "pages/adjudicate.html")]
struct QueuePage {
    user: Account,
    items: Vec<QueueItem>,
    positions: HashMap<i64, (i64, i64)>,
    all: bool,
}

impl QueuePage {
    fn short(&self, id: &str) -> String {
        short_episode(id)
    }
    /// `3 of 8`: the step's place in its episode, as every page numbers steps.
    fn position(&self, step_id: &i64) -> String {
        self.positions
            .get(step_id)
            .map_or("–".into(), |(t, n)| format!("{t} of {n}"))
    }
}

#[derive(Deserialize)]
struct QueueQuery {
    all: Option<String>,
}

async fn queue_page(
    State(state): State<AppState>,
    user: Reviewer,
    Query(q): Query<QueueQuery>,
) -> Result<Response, PageError> {
    let user = user.into_account();
    let all = truthy(q.all.as_deref());
    let items = state
        .store()
        .adjudication_queue(all, state.per_step())
        .await?;
    let positions = state.store().step_positions().await?;
    Ok(QueuePage {
        user,
        items,
        positions,
        all,
    }
    .into_response())
}

/// What one annotator said about a frontier, as its card shows it.
pub struct Said {
    /// The annotator.
    pub name: String,
    /// `bad`, `not bad` or `–` (no label).
    pub label: &'static str,
    /// CSS class of the label (`is-bad`, `is-ok` or empty).
    pub class: &'static str,
    /// They marked it unsure.
    pub unsure: bool,
}

/// One frontier of the adjudication form.
pub struct FrontierCard {
    /// Database id (the form's field suffix).
    pub id: i64,
    /// Letter.
    pub letter: String,
    /// Full image URL.
    pub image_url: String,
    /// Each annotator's label, by name (the step's annotators, in order).
    pub said: Vec<Said>,
    /// Annotators disagree.
    pub disputed: bool,
    /// Current decision (`bad` / `not_bad`).
    pub decision: Option<&'static str>,
    /// Who decided, when, with what note.
    pub decided_by: Option<String>,
    /// The decision's note (the form's default).
    pub note: String,
}

#[derive(Template, WebTemplate)]
#[template(path = "pages/adjudicate_step.html")]
struct StepPage {
    user: Account,
    view: AdjudicatorView,
    map: Option<MapView>,
    map_url: Option<String>,
    position: (i64, i64),
    episode: String,
    cards: Vec<FrontierCard>,
    disputed: usize,
    decided: usize,
    next: Option<i64>,
    saved: Option<usize>,
    max_note: usize,
    notes: Vec<AnnotatorNote>,
    has_notes: bool,
}

impl StepPage {
    /// A map badge's classes: disputed frontiers stand out.
    fn marker_class(&self, letter: &str) -> &'static str {
        if self.cards.iter().any(|c| c.letter == letter && c.disputed) {
            " disputed"
        } else {
            ""
        }
    }
    fn marker_legend(&self) -> &'static str {
        "frontier (click: select its card)"
    }
    fn legend_extra(&self) -> [(&'static str, &'static str); 1] {
        [("disputed", "disputed frontier")]
    }
}

fn label_text(l: Option<Label>) -> (&'static str, &'static str) {
    match l {
        Some(Label::Bad) => ("bad", "is-bad"),
        Some(Label::NotBad) => ("not bad", "is-ok"),
        None => ("–", ""),
    }
}

#[derive(Deserialize)]
struct SavedQuery {
    saved: Option<usize>,
}

/// The adjudicator's view of a step; 404 when there is none, 409 before the step has all the
/// annotators it needs (its labels are shown to no one while someone may still label it).
async fn view_of(state: &AppState, step_id: i64) -> Result<AdjudicatorView, AppError> {
    let view = state
        .store()
        .adjudication_view(step_id)
        .await?
        .ok_or(AppError::NotFound)?;
    let needed = i64::from(state.per_step());
    if view.finished_by < needed {
        return Err(AppError::Conflict(format!(
            "this step has {} of the {needed} annotators it needs; it can be adjudicated once \
             all have labelled it",
            view.finished_by
        )));
    }
    Ok(view)
}

/// The next step of the queue after `current` (wrapping to the first), if any other is left.
async fn next_in_queue(state: &AppState, current: i64) -> Result<Option<i64>, AppError> {
    let q = state
        .store()
        .adjudication_queue(false, state.per_step())
        .await?;
    let pos = q.iter().position(|i| i.step_id == current);
    let after = pos.map_or(0, |p| p + 1);
    Ok(q[after.min(q.len())..]
        .iter()
        .chain(q.iter())
        .map(|i| i.step_id)
        .find(|s| *s != current))
}

fn cards_of(view: &AdjudicatorView, notes: &[AnnotatorNote]) -> Vec<FrontierCard> {
    let unsure_of = |name: &str, letter: &str| {
        notes
            .iter()
            .any(|n| n.name == name && n.unsure.iter().any(|l| l == letter))
    };
    view.frontiers
        .iter()
        .map(|f| FrontierCard {
            id: f.frontier_id,
            letter: f.letter.clone(),
            image_url: format!("/images/{}", f.image_sha256),
            said: view
                .annotators
                .iter()
                .zip(&f.labels)
                .map(|(n, l)| {
                    let (label, class) = label_text(*l);
                    Said {
                        name: n.clone(),
                        label,
                        class,
                        unsure: unsure_of(n, &f.letter),
                    }
                })
                .collect(),
            disputed: f.disputed,
            decision: f.decision.as_ref().map(|d| d.label.as_str()),
            decided_by: f.decision.as_ref().map(|d| {
                format!(
                    "{} at {}",
                    d.adjudicator,
                    crate::provenance::utc_display(d.decided_at_ms)
                )
            }),
            note: f
                .decision
                .as_ref()
                .and_then(|d| d.note.clone())
                .unwrap_or_default(),
        })
        .collect()
}

async fn adjudicate_page(
    State(state): State<AppState>,
    user: Reviewer,
    Path(step_id): Path<i64>,
    Query(q): Query<SavedQuery>,
) -> Result<Response, PageError> {
    let user = user.into_account();
    let view = view_of(&state, step_id).await?;
    let notes = state.store().step_notes(step_id).await?;
    let step_map = state
        .store()
        .step_map(step_id)
        .await?
        .ok_or(AppError::NotFound)?;
    // The step page's map: the grid cropped to the explored area, badges in the cards' style.
    let map = match &step_map.grid {
        Some(g) => {
            let explored = state
                .grids()
                .explored(&g.sha256, state.data().image_path(&g.sha256))
                .await;
            Some(map::layout(g, &step_map.frontiers, explored))
        }
        None => None,
    };
    let cards = cards_of(&view, &notes);
    let disputed = cards.iter().filter(|c| c.disputed).count();
    let decided = cards
        .iter()
        .filter(|c| c.disputed && c.decision.is_some())
        .count();
    let next = next_in_queue(&state, step_id).await?;
    Ok((
        [(header::CACHE_CONTROL, "no-store")],
        StepPage {
            user,
            map,
            // Without a grid, the map rendered at import, if any (a logged map image never).
            map_url: view
                .header
                .map_sha256
                .as_ref()
                .map(|s| format!("/images/{s}")),
            position: step_map.position,
            episode: short_episode(&view.header.episode_id),
            view,
            cards,
            disputed,
            decided,
            next,
            saved: q.saved,
            max_note: MAX_NOTE_CHARS,
            has_notes: notes.iter().any(AnnotatorNote::any),
            notes,
        },
    )
        .into_response())
}

/// Parses the adjudication form into decisions for frontiers of `step` (`frontiers`).
fn parse_decisions(
    fields: &[(String, String)],
    frontiers: &HashSet<i64>,
) -> Result<Vec<Decision>, AppError> {
    let bad_field = |field: &str, message: String| AppError::Unprocessable {
        field: field.to_string(),
        message,
    };
    let mut notes: HashMap<i64, String> = HashMap::new();
    let mut labels: Vec<(i64, Label)> = Vec::new();
    for (k, v) in fields {
        let (kind, id) = match k.split_once('-') {
            Some((kind @ ("label" | "note"), id)) => (kind, id),
            _ => continue, // buttons and anything else
        };
        let id: i64 = id
            .parse()
            .map_err(|_| bad_field(k, format!("{id:?} is not a frontier id")))?;
        if !frontiers.contains(&id) {
            return Err(bad_field(
                k,
                format!("frontier {id} is not a frontier of this step"),
            ));
        }
        if kind == "note" {
            notes.insert(id, v.clone());
        } else if !v.is_empty() {
            let label = Label::parse(v)
                .ok_or_else(|| bad_field(k, format!("label must be bad or not_bad, got {v:?}")))?;
            if labels.iter().any(|(f, _)| *f == id) {
                return Err(bad_field(k, "given twice".into()));
            }
            labels.push((id, label));
        }
    }
    Ok(labels
        .into_iter()
        .map(|(frontier_id, label)| Decision {
            frontier_id,
            label,
            note: notes.remove(&frontier_id),
        })
        .collect())
}

/// What the page's script gets back from a save.
#[derive(Serialize)]
struct SavedJson {
    /// Decisions changed by this save.
    changed: usize,
    /// Where "Save & next" goes: the next step of the queue, or the queue when none is left.
    next: String,
}

async fn adjudicate_post(
    _: SameOrigin,
    State(state): State<AppState>,
    user: Reviewer<auth::Form>,
    Path(step_id): Path<i64>,
    headers: HeaderMap,
    Form(fields): Form<Vec<(String, String)>>,
) -> Response {
    let json = wants_json(&headers);
    let user = user.into_account();
    let result = async {
        let view = view_of(&state, step_id).await?;
        let ids: HashSet<i64> = view.frontiers.iter().map(|f| f.frontier_id).collect();
        let decisions = parse_decisions(&fields, &ids)?;
        if decisions.is_empty() {
            return Err(AppError::Unprocessable {
                field: "label".into(),
                message: "nothing to save: choose bad or not bad for a disputed frontier".into(),
            });
        }
        let changed = state.store().decide_all(user.id, decisions).await?;
        let next = match next_in_queue(&state, step_id).await? {
            Some(s) => format!("/adjudicate/steps/{s}"),
            None => "/adjudicate".to_string(),
        };
        Ok::<_, AppError>((changed, next))
    }
    .await;
    let then_next = fields.iter().any(|(k, v)| k == "then" && v == "next");
    match result {
        Ok((changed, next)) if json => AppJson(SavedJson { changed, next }).into_response(),
        Ok((_, next)) if then_next => Redirect::to(&next).into_response(),
        Ok((changed, _)) => {
            Redirect::to(&format!("/adjudicate/steps/{step_id}?saved={changed}")).into_response()
        }
        Err(e) => super::error::shaped(e, json),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn decisions_parse_and_stay_in_the_step() {
        let ids: HashSet<i64> = [1, 2, 3].into();
        let f = |v: &[(&str, &str)]| {
            v.iter()
                .map(|(k, v)| (k.to_string(), v.to_string()))
                .collect::<Vec<_>>()
        };
        let d = parse_decisions(
            &f(&[
                ("label-1", "bad"),
                ("note-1", "roof"),
                ("label-2", ""),
                ("label-3", "not_bad"),
                ("then", "next"),
            ]),
            &ids,
        )
        .unwrap();
        assert_eq!(d.len(), 2);
        assert_eq!((d[0].frontier_id, d[0].label), (1, Label::Bad));
        assert_eq!(d[0].note.as_deref(), Some("roof"));
        assert_eq!((d[1].frontier_id, d[1].note.clone()), (3, None));
        assert!(parse_decisions(&f(&[("label-9", "bad")]), &ids).is_err());
        assert!(parse_decisions(&f(&[("label-1", "maybe")]), &ids).is_err());
        assert!(parse_decisions(&f(&[("label-x", "bad")]), &ids).is_err());
    }
}
