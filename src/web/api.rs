//! The JSON API (docs: `docs/src/formats/http-api.md`). Every route needs
//! `Authorization: Bearer TOKEN`; the annotator is always the token's owner, so writing on
//! someone else's behalf is impossible.

use super::AppState;
use super::annotate::{cards, refuse};
use super::auth::{Annotator, Api, SignedIn};
use super::error::{AppError, AppJson};
use crate::calib::holm::Alpha;
use crate::calib::policy::Label;
use crate::prune_line::{FieldError, ImageAccess, Scratch, answer, parse_step};
use crate::store::Role;
use crate::store::progress::Counts;
use crate::store::save::{SaveRequest, Source};
use axum::Router;
use axum::extract::{Path, Query, State};
use axum::http::header;
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post, put};
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, BTreeSet};

/// Routes of this area (nested under `/api`).
pub fn router() -> Router<AppState> {
    Router::new()
        .route("/next", get(next))
        .route("/steps/{step_id}", get(step))
        .route("/steps/{step_id}/labels", put(put_labels))
        .route("/progress", get(progress))
        .route("/prune", post(prune))
        .fallback(|| async { AppError::NotFound })
}

#[derive(Serialize)]
struct Next {
    step_id: Option<i64>,
}

async fn next(
    State(state): State<AppState>,
    user: Annotator<Api>,
) -> Result<AppJson<Next>, AppError> {
    let step_id = state
        .store()
        .next_step(user.account().id, state.per_step())
        .await?;
    Ok(AppJson(Next { step_id }))
}

/// A frontier of `GET /api/steps/{id}`.
#[derive(Serialize)]
struct ApiFrontier {
    id: String,
    image_url: String,
    thumb_url: String,
}

/// `GET /api/steps/{id}`: only what the annotator may see.
#[derive(Serialize)]
struct ApiStep {
    step_id: i64,
    episode_id: String,
    step: i64,
    question: String,
    category: Option<String>,
    map_url: Option<String>,
    frontiers: Vec<ApiFrontier>,
    labels: BTreeMap<String, Label>,
    unsure: BTreeSet<String>,
    step_unsure: bool,
    note: Option<String>,
    flag: Option<String>,
}

async fn step(
    State(state): State<AppState>,
    user: Annotator<Api>,
    Path(step_id): Path<i64>,
) -> Result<AppJson<ApiStep>, AppError> {
    let (access, view) = state
        .store()
        .open_step_view(step_id, user.account().id, state.per_step())
        .await?;
    refuse(access)?;
    let view = view.ok_or(AppError::NotFound)?;
    let frontiers = cards(&view)
        .into_iter()
        .map(|c| ApiFrontier {
            id: c.letter,
            image_url: c.image_url,
            thumb_url: c.thumb_url,
        })
        .collect();
    let head = view.header;
    Ok(AppJson(ApiStep {
        step_id: head.step_id,
        map_url: head.map_sha256.as_ref().map(|s| format!("/images/{s}")),
        episode_id: head.episode_id,
        step: head.step,
        question: head.question,
        category: head.category,
        frontiers,
        labels: view.labels,
        unsure: view.unsure,
        step_unsure: view.step_unsure,
        note: view.note,
        flag: view.flag,
    }))
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct LabelsBody {
    bad: Vec<String>,
    #[serde(default)]
    flag: Option<String>,
    /// Letters whose label the annotator is unsure of (none when absent).
    #[serde(default)]
    unsure: Vec<String>,
    /// Unsure about the step as a whole.
    #[serde(default)]
    step_unsure: bool,
    /// A note on the step (none when absent).
    #[serde(default)]
    note: Option<String>,
}

#[derive(Serialize)]
struct PutAnswer {
    step_id: i64,
    labels: BTreeMap<String, Label>,
    unsure: BTreeSet<String>,
    step_unsure: bool,
    note: Option<String>,
    flag: Option<String>,
    changed: usize,
}

async fn put_labels(
    State(state): State<AppState>,
    user: Annotator<Api>,
    Path(step_id): Path<i64>,
    AppJson(body): AppJson<LabelsBody>,
) -> Result<AppJson<PutAnswer>, AppError> {
    let saved = state
        .store()
        .save_labels(SaveRequest {
            step_id,
            annotator: user.account().id,
            per_step: state.per_step(),
            bad: body.bad,
            unsure: body.unsure,
            step_unsure: body.step_unsure,
            note: body.note,
            flag: body.flag,
            source: Source::Api,
        })
        .await?;
    Ok(AppJson(PutAnswer {
        step_id,
        labels: saved.labels,
        unsure: saved.unsure,
        step_unsure: saved.step_unsure,
        note: saved.note,
        flag: saved.flag,
        changed: saved.changed,
    }))
}

#[derive(Serialize)]
struct Mine {
    steps_done: i64,
    steps_left: i64,
}

/// The store's counts as an account may see them: the number of steps for everyone; how many
/// are done, partly done and untouched only for reviewers and admins (for an annotator they
/// would tell others' progress).
#[derive(Serialize)]
struct Overall {
    steps: i64,
    #[serde(flatten, skip_serializing_if = "Option::is_none")]
    fill: Option<Fill>,
}

#[derive(Serialize)]
struct Fill {
    steps_done: i64,
    steps_partial: i64,
    steps_untouched: i64,
}

impl Overall {
    fn for_role(c: Counts, role: Role) -> Overall {
        Overall {
            steps: c.steps,
            fill: (!role.labels()).then_some(Fill {
                steps_done: c.steps_done,
                steps_partial: c.steps_partial,
                steps_untouched: c.steps_untouched,
            }),
        }
    }
}

#[derive(Serialize)]
struct Progress {
    annotator: String,
    mine: Mine,
    overall: Overall,
    per_step: u32,
}

async fn progress(
    State(state): State<AppState>,
    user: SignedIn<Api>,
) -> Result<AppJson<Progress>, AppError> {
    let user = user.into_account();
    let (overall, mine) = state
        .store()
        .counts_with_mine(user.id, state.per_step())
        .await?;
    Ok(AppJson(Progress {
        annotator: user.name,
        mine: Mine {
            steps_done: mine.done,
            steps_left: mine.left,
        },
        overall: Overall::for_role(overall, user.role),
        per_step: state.per_step(),
    }))
}

#[derive(Deserialize)]
struct AlphaQuery {
    alpha: Option<String>,
}

async fn prune(
    State(state): State<AppState>,
    _: SignedIn<Api>,
    Query(q): Query<AlphaQuery>,
    body: String,
) -> Result<Response, AppError> {
    let raw = q
        .alpha
        .ok_or_else(|| AppError::BadRequest("missing query parameter alpha".into()))?;
    let alpha = raw
        .parse::<f64>()
        .ok()
        .and_then(|a| Alpha::new(a).ok())
        .ok_or_else(|| AppError::BadRequest(format!("alpha must be in (0, 1], got {raw:?}")))?;
    if state.ecdf().is_none() {
        return Err(AppError::Unavailable(
            "this server has no ECDF: start it with `ptp-calib serve --ecdf FILE`",
        ));
    }
    // Parsing, the geodesic search and Holm are CPU work: off the async workers. The answer is
    // written as text (the echoed `step` is never re-parsed into a value).
    let text = tokio::task::spawn_blocking(move || {
        let ecdf = state.ecdf().expect("checked above");
        let unprocessable = |e: FieldError| AppError::Unprocessable {
            field: e.field,
            message: e.message,
        };
        let step = parse_step(&body).map_err(unprocessable)?;
        let mut scratch = Scratch::default();
        answer(
            ecdf,
            alpha,
            state.on_empty(),
            &step,
            ImageAccess::Refused,
            &mut scratch,
            |o| serde_json::to_string(o),
        )
        .map_err(unprocessable)?
        .map_err(|e| AppError::Internal(e.into()))
    })
    .await
    .map_err(|e| AppError::Internal(e.into()))??;
    Ok(([(header::CONTENT_TYPE, "application/json")], text).into_response())
}
