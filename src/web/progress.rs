//! The admin progress page: per annotator steps done, labels per hour, median seconds per step;
//! steps done / partial / untouched; open flags.

use super::AppState;
use super::auth::PageUser;
use super::error::{AppError, PageError};
use crate::store::accounts::Account;
use crate::store::annotate::{self, Counts, FlagRow};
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
    pub role: String,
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
}

async fn progress(
    State(state): State<AppState>,
    PageUser(user): PageUser,
) -> Result<Response, PageError> {
    if !user.is_admin() {
        return Err(AppError::Forbidden("the progress page is for admin accounts").into());
    }
    let pool = state.pool();
    let per_step = state.per_step();
    let counts = state
        .engine()
        .read(move |c| Ok::<_, AppError>(annotate::counts(c, per_step)?))
        .await?;
    let mut rows = Vec::new();
    for s in annotate::annotator_stats(pool).await? {
        let median = annotate::median_seconds(pool, &s.name).await?;
        let per_hour = (s.seconds_total > 0.0).then(|| s.labels as f64 * 3600.0 / s.seconds_total);
        rows.push(Row {
            labels_per_hour: per_hour.map_or("–".into(), |v| format!("{v:.0}")),
            median_seconds: median.map_or("–".into(), |v| format!("{v:.1}")),
            name: s.name,
            role: s.role,
            steps_done: s.steps_done,
            labels: s.labels,
            revoked: s.revoked,
        });
    }
    let flags = annotate::open_flags(pool).await?;
    Ok(ProgressPage {
        user,
        per_step: state.per_step(),
        counts,
        rows,
        flags,
    }
    .into_response())
}
