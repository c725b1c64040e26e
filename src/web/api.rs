//! The JSON API (SPEC section 11). Every route needs `Authorization: Bearer TOKEN`; the
//! annotator is always the token's owner, so writing on someone else's behalf is impossible.

use super::AppState;
use super::annotate::{cards, open_step, require_labeller};
use super::auth::ApiUser;
use super::error::AppError;
use crate::calib::holm::Alpha;
use crate::prune_line::{FieldError, ImageAccess, Scratch, answer, parse_step};
use crate::store::annotate::{self, Source};
use axum::extract::rejection::JsonRejection;
use axum::extract::{Path, Query, State};
use axum::http::header;
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post, put};
use axum::{Json, Router};
use serde::Deserialize;
use serde_json::{Value, json};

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

async fn next(
    State(state): State<AppState>,
    ApiUser(user): ApiUser,
) -> Result<Json<Value>, AppError> {
    require_labeller(&user)?;
    let step = state.next(user.id).await?;
    Ok(Json(json!({ "step_id": step })))
}

async fn step(
    State(state): State<AppState>,
    ApiUser(user): ApiUser,
    Path(step_id): Path<i64>,
) -> Result<Json<Value>, AppError> {
    open_step(&state, &user, step_id).await?;
    let uid = user.id;
    let view = state
        .engine()
        .read(move |c| Ok::<_, AppError>(annotate::step_view(c, step_id, uid)?))
        .await?
        .ok_or(AppError::NotFound)?;
    let frontiers: Vec<Value> = cards(&view)
        .into_iter()
        .map(|c| json!({"id": c.letter, "image_url": c.image_url, "thumb_url": c.thumb_url}))
        .collect();
    Ok(Json(json!({
        "step_id": view.step_id,
        "episode_id": view.episode_id,
        "step": view.step,
        "question": view.question,
        "category": view.category,
        "map_url": view.map_sha256.as_ref().map(|s| format!("/images/{s}")),
        "frontiers": frontiers,
        "labels": view.labels,
        "flag": view.flag,
    })))
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct LabelsBody {
    bad: Vec<String>,
    #[serde(default)]
    flag: Option<String>,
}

async fn put_labels(
    State(state): State<AppState>,
    ApiUser(user): ApiUser,
    Path(step_id): Path<i64>,
    body: Result<Json<LabelsBody>, JsonRejection>,
) -> Result<Json<Value>, AppError> {
    require_labeller(&user)?;
    let Json(body) = body.map_err(|e| {
        if e.status() == axum::http::StatusCode::PAYLOAD_TOO_LARGE {
            AppError::TooLarge {
                limit: super::BODY_LIMIT,
            }
        } else {
            AppError::Unprocessable {
                field: "body".into(),
                message: e.body_text(),
            }
        }
    })?;
    let saved = state
        .save(annotate::SaveRequest {
            step_id,
            annotator: user.id,
            per_step: state.per_step(),
            bad: body.bad,
            flag: body.flag,
            source: Source::Api,
        })
        .await?;
    Ok(Json(json!({
        "step_id": step_id,
        "labels": saved.labels,
        "flag": saved.flag,
        "changed": saved.changed,
    })))
}

async fn progress(
    State(state): State<AppState>,
    ApiUser(user): ApiUser,
) -> Result<Json<Value>, AppError> {
    let (uid, per_step) = (user.id, state.per_step());
    let (counts, mine) = state
        .engine()
        .read(move |c| {
            Ok::<_, AppError>((annotate::counts(c, per_step)?, annotate::my_done(c, uid)?))
        })
        .await?;
    Ok(Json(json!({
        "annotator": user.name,
        "mine": {"steps_done": mine},
        "overall": counts,
        "per_step": state.per_step(),
    })))
}

#[derive(Deserialize)]
struct AlphaQuery {
    alpha: Option<String>,
}

async fn prune(
    State(state): State<AppState>,
    ApiUser(_): ApiUser,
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
