//! The admin progress page: per annotator steps done, labels per hour, median seconds per step;
//! steps done / partial / untouched; open flags.

use super::AppState;
use super::auth::Admin;
use super::error::PageError;
use crate::store::progress::{Counts, FlagRow};
use crate::store::{Account, Role};
use askama::Template;
use askama_web::WebTemplate;
use axum::Router;
use axum::extract::State;
use axum::response::{IntoResponse, Response};
use axum::routing::get;

/// Routes of this area.
pub fn router() -> Router<AppState> {
    Router::new().route("/progress", get(progress))
}

/// One annotator's row, formatted.
pub struct Row {
    /// Name.
    pub name: String,
    /// Role.
    pub role: Role,
    /// Steps finished.
    pub steps_done: i64,
    /// Labels held.
    pub labels: i64,
    /// Labels per hour of labelling time, formatted.
    pub labels_per_hour: String,
    /// Median seconds per step, formatted.
    pub median_seconds: String,
    /// Revoked?
    pub revoked: bool,
}

#[derive(Template, WebTemplate)]
#[template(path = "pages/progress.html")]
struct ProgressPage {
    user: Account,
    per_step: u32,
    counts: Counts,
    rows: Vec<Row>,
    flags: Vec<FlagRow>,
}

impl ProgressPage {
    fn when(&self, ms: &i64) -> String {
        super::annotate::fmt_ms(ms)
    }
    fn short(&self, id: &str) -> String {
        super::annotate::short_episode(id)
    }
}

async fn progress(State(state): State<AppState>, user: Admin) -> Result<Response, PageError> {
    let report = state.store().progress_report(state.per_step()).await?;
    let rows = report
        .annotators
        .into_iter()
        .map(|s| {
            let per_hour =
                (s.seconds_total > 0.0).then(|| s.labels as f64 * 3600.0 / s.seconds_total);
            Row {
                labels_per_hour: per_hour.map_or("–".into(), |v| format!("{v:.0}")),
                median_seconds: s.median_seconds.map_or("–".into(), |v| format!("{v:.1}")),
                name: s.name,
                role: s.role,
                steps_done: s.steps_done,
                labels: s.labels,
                revoked: s.revoked,
            }
        })
        .collect();
    Ok(ProgressPage {
        user: user.into_account(),
        per_step: state.per_step(),
        counts: report.counts,
        rows,
        flags: report.flags,
    }
    .into_response())
}
