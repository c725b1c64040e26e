//! The admin progress page: steps done / partial / untouched; per annotator steps finished,
//! steps per hour and the time per step (median and a small histogram); steps finished per day
//! and when labelling should be done at the recent pace ([`crate::calib::throughput`]); open
//! flags.

use super::AppState;
use super::auth::Admin;
use super::error::PageError;
use crate::calib::throughput::{
    self, AnnotatorPace, DayCount, Histogram, PACE_DAYS, STEP_SECONDS_CAP, Throughput,
};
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

/// Most days listed in "steps per day" (the latest).
pub const MAX_DAYS: usize = 60;

/// A small histogram as the template draws it: one bar per bin.
pub struct Bars {
    /// `(x, y, width, height, count, label)` of each bar in a 0–100 × 0–30 box.
    pub bars: Vec<(u32, u32, u32, u32, u64, String)>,
    /// What the picture says, for a screen reader: `<5 s: 3, 5–10 s: 10, …`.
    pub label: String,
}

impl Bars {
    fn of(h: &Histogram) -> Self {
        let labels = Histogram::labels();
        let top = h.counts.iter().copied().max().unwrap_or(0).max(1);
        let n = h.counts.len().max(1) as u32;
        let w = 100 / n;
        let bars = h
            .counts
            .iter()
            .zip(&labels)
            .enumerate()
            .map(|(i, (&c, l))| {
                let height = if c == 0 {
                    0
                } else {
                    ((c as f64 / top as f64) * 28.0).round().max(1.0) as u32
                };
                (i as u32 * w, 30 - height, w - 1, height, c, l.clone())
            })
            .collect();
        let label = labels
            .iter()
            .zip(&h.counts)
            .map(|(l, c)| format!("{l}: {c}"))
            .collect::<Vec<_>>()
            .join(", ");
        Bars { bars, label }
    }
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
    /// Steps per hour of labelling time, formatted.
    pub steps_per_hour: String,
    /// Median seconds per step, formatted.
    pub median_seconds: String,
    /// Their time-per-step histogram (annotators with a timed step).
    pub histogram: Option<Bars>,
    /// Revoked?
    pub revoked: bool,
}

/// A day of "steps per day", formatted.
pub struct DayRow {
    /// `YYYY-MM-DD`.
    pub date: String,
    /// Steps finished.
    pub steps: u64,
    /// Per annotator: `(name, steps)`.
    pub by: Vec<(String, u64)>,
    /// Width of the bar (0–100).
    pub bar: u32,
}

#[derive(Template, WebTemplate)]
#[template(path = "pages/progress.html")]
struct ProgressPage {
    user: Account,
    per_step: u32,
    counts: Counts,
    rows: Vec<Row>,
    overall_per_hour: String,
    overall_median: String,
    overall: Option<Bars>,
    bins: Vec<String>,
    days: Vec<DayRow>,
    days_total: usize,
    forecast: String,
    finish: Option<String>,
    cap_minutes: f64,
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

fn per_hour(p: Option<&AnnotatorPace>) -> String {
    p.and_then(|p| p.steps_per_hour)
        .map_or("–".into(), |v| format!("{v:.1}"))
}

fn median_text(p: Option<&AnnotatorPace>) -> String {
    p.and_then(|p| p.median_seconds)
        .map_or("–".into(), |v| format!("{v:.1}"))
}

fn bars(p: Option<&AnnotatorPace>) -> Option<Bars> {
    p.filter(|p| p.histogram.counts.iter().any(|c| *c > 0))
        .map(|p| Bars::of(&p.histogram))
}

/// The expected finish in words, and its date.
fn forecast_text(t: &Throughput, per_step: u32) -> (String, Option<String>) {
    let f = &t.forecast;
    let each = if per_step == 1 {
        "each step needs one annotator".to_string()
    } else {
        format!("each step needs {per_step} annotators")
    };
    if f.remaining == 0 {
        return (format!("Nothing is left to label ({each})."), None);
    }
    let left = format!(
        "{} step{} of work left ({each})",
        f.remaining,
        if f.remaining == 1 { "" } else { "s" }
    );
    match (f.per_day, f.days_left, f.finish_day) {
        (Some(pace), Some(days), Some(day)) => (
            format!(
                "{left}. At the pace of the last {} day{} ({pace:.1} steps a day), about {:.1} \
                 days more: done around",
                f.window_days,
                if f.window_days == 1 { "" } else { "s" },
                days
            ),
            Some(throughput::day_text(day)),
        ),
        (None, _, _) => (
            format!("{left}. No step is finished yet, so no date can be given."),
            None,
        ),
        _ => (
            format!(
                "{left}. No step was finished in the last {PACE_DAYS} days, so no date can be \
                 given."
            ),
            None,
        ),
    }
}

async fn progress(State(state): State<AppState>, user: Admin) -> Result<Response, PageError> {
    let per_step = state.per_step();
    let report = state.store().progress_report(per_step).await?;
    let work = state.store().work_log().await?;
    let remaining = state.store().remaining_work(per_step).await?;
    let now = crate::provenance::now_ms();
    let t = tokio::task::spawn_blocking(move || throughput::throughput(&work, remaining, now))
        .await
        .map_err(super::error::join_error)?;
    let pace_of = |name: &str| t.annotators.iter().find(|p| p.annotator == name);
    let rows = report
        .annotators
        .into_iter()
        .map(|s| {
            let p = pace_of(&s.name);
            Row {
                steps_per_hour: per_hour(p),
                median_seconds: median_text(p),
                histogram: bars(p),
                name: s.name,
                role: s.role,
                steps_done: s.steps_done,
                labels: s.labels,
                revoked: s.revoked,
            }
        })
        .collect();
    let top = t.days.iter().map(|d| d.steps).max().unwrap_or(1).max(1);
    let days: Vec<DayRow> = t
        .days
        .iter()
        .rev()
        .take(MAX_DAYS)
        .map(|d: &DayCount| DayRow {
            date: throughput::day_text(d.day),
            steps: d.steps,
            by: d
                .by_annotator
                .iter()
                .map(|(n, c)| (n.clone(), *c))
                .collect(),
            bar: ((d.steps as f64 / top as f64) * 100.0).round() as u32,
        })
        .collect();
    let (forecast, finish) = forecast_text(&t, per_step);
    Ok(ProgressPage {
        user: user.into_account(),
        per_step,
        counts: report.counts,
        rows,
        overall_per_hour: per_hour(Some(&t.overall)),
        overall_median: median_text(Some(&t.overall)),
        overall: bars(Some(&t.overall)),
        bins: Histogram::labels(),
        days_total: t.days.len(),
        days,
        forecast,
        finish,
        cap_minutes: STEP_SECONDS_CAP / 60.0,
        flags: report.flags,
    }
    .into_response())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bars_scale_to_the_tallest_and_say_every_count() {
        let b = Bars::of(&Histogram {
            counts: vec![0, 4, 2, 0, 0, 0, 0, 1],
        });
        assert_eq!(b.bars.len(), 8);
        assert_eq!((b.bars[1].3, b.bars[2].3, b.bars[0].3), (28, 14, 0));
        assert_eq!(b.bars[7].3, 7);
        assert!(
            b.label.starts_with("<5 s: 0, 5–10 s: 4, 10–20 s: 2"),
            "{}",
            b.label
        );
        assert!(b.label.ends_with("≥5 min: 1"));
    }
}
