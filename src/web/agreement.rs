//! The agreement page (`GET /agreement`, adjudicators and admins): the figures of
//! `ptp-calib agreement` (same seed and resamples as the command's defaults), the confusion
//! matrix, per pair and per category with κ's interval, each annotator against the
//! adjudication, agreement over time (by blocks of steps and by day), and the disagreements with
//! who said what. `GET /agreement.json` is the report as `ptp-calib agreement --json` prints it,
//! `GET /agreement.csv` its κ tables (docs: the agreement CSV), both as downloads.
//!
//! **Agreement is computed per request**, not cached: the store is loaded (async), then
//! [`agreement`] and [`disagreements`] run in `spawn_blocking` (≈0.36 s at 60k frontiers in
//! release), so the async workers stay free. The page is opened by a handful of reviewers, and a
//! cache keyed on a fingerprint of labels, adjudications and flags would have to be exactly right
//! to never show stale figures next to a decision just saved; the reload is the simpler truth.

use super::AppState;
use super::auth::Reviewer;
use super::error::{AppError, PageError};
use crate::calib::agreement::{
    Agreement, AgreementOptions, Confusion, PairFigures, agreement, disagreements,
};
use crate::calib::drift;
use crate::calib::policy::Label;
use crate::store::Account;
use crate::store::notes::AnnotatorExtras;
use askama::Template;
use askama_web::WebTemplate;
use axum::Router;
use axum::extract::State;
use axum::http::header;
use axum::response::{IntoResponse, Response};
use axum::routing::get;

/// Most disagreements listed on the agreement page (the queue holds them all).
pub const MAX_LISTED: usize = 1000;

/// Routes of this area.
pub fn router() -> Router<AppState> {
    Router::new()
        .route("/agreement", get(agreement_page))
        .route("/agreement.json", get(agreement_json))
        .route("/agreement.csv", get(agreement_csv))
}

/// A figure as shown: three decimals, or "undefined" with the reason as a tooltip.
pub struct Figure {
    /// Formatted value (`0.781`, `91.2 %`) or `undefined`.
    pub text: String,
    /// The exact value (`f64` Display, round-trips), empty when undefined.
    pub exact: String,
    /// Why the value is undefined.
    pub reason: Option<&'static str>,
}

pub(super) fn figure(v: Option<f64>, reason: Option<&'static str>) -> Figure {
    match v {
        Some(x) => Figure {
            text: format!("{x:.3}"),
            exact: x.to_string(),
            reason: None,
        },
        None => Figure {
            text: "undefined".into(),
            exact: String::new(),
            reason: Some(reason.unwrap_or("no shared items")),
        },
    }
}

pub(super) fn percent(v: Option<f64>) -> Figure {
    match v {
        Some(x) => Figure {
            text: format!("{:.1} %", x * 100.0),
            exact: x.to_string(),
            reason: None,
        },
        None => Figure {
            text: "–".into(),
            exact: String::new(),
            reason: Some("no shared items"),
        },
    }
}

/// One cell of the drawn confusion matrix.
pub struct ConfusionCell {
    /// The count.
    pub count: u64,
    /// Share of all items, formatted.
    pub share: String,
    /// CSS class: agreement or disagreement, and a shade bucket 0–10 by share.
    pub class: String,
}

fn cells(c: &Confusion) -> [[ConfusionCell; 2]; 2] {
    let total = c.items().max(1) as f64;
    let cell = |count: u64, agree: bool| {
        let share = count as f64 / total;
        ConfusionCell {
            count,
            share: format!("{:.1} %", share * 100.0),
            class: format!(
                "{} shade-{}",
                if agree { "agree" } else { "disagree" },
                (share * 10.0).round() as u32
            ),
        }
    };
    [
        [cell(c.bad_bad, true), cell(c.bad_not_bad, false)],
        [cell(c.not_bad_bad, false), cell(c.not_bad_not_bad, true)],
    ]
}

/// A row of the per-pair or per-category table.
pub struct Row {
    /// Pair `a – b`, or the category.
    pub name: String,
    /// Shared items.
    pub items: u64,
    /// Percent agreement.
    pub percent: Figure,
    /// Prevalence of bad.
    pub prevalence: Figure,
    /// Cohen's κ.
    pub kappa: Figure,
    /// κ's 95 % interval, `[0.712, 0.801]`, or `–`.
    pub ci: String,
}

fn ci_text(ci: Option<[f64; 2]>) -> String {
    ci.map_or("–".into(), |[lo, hi]| format!("[{lo:.3}, {hi:.3}]"))
}

impl Row {
    fn of(name: String, f: &PairFigures) -> Self {
        Row {
            name,
            items: f.items,
            percent: percent(f.percent_agreement),
            prevalence: percent(f.prevalence_bad),
            kappa: figure(f.cohen_kappa, f.cohen_kappa_reason),
            ci: ci_text(f.cohen_kappa_ci95),
        }
    }
}

/// A row of "each annotator against the adjudication".
pub struct VersusRow {
    /// The annotator.
    pub annotator: String,
    /// Decided frontiers they labelled.
    pub decided: u64,
    /// Of those, decisions that are their label.
    pub upheld: u64,
    /// `upheld / decided`.
    pub upheld_share: Figure,
    /// Their labels against the adjudicated labels.
    pub row: Row,
}

/// One disagreement as listed: who said what.
pub struct DisagreementRow {
    /// The step's database id.
    pub step_id: i64,
    /// Episode (short label) and its full id.
    pub episode: String,
    /// The full episode id.
    pub episode_id: String,
    /// The step's place in its episode: `3 of 8`.
    pub step: String,
    /// The frontier's letter.
    pub frontier: String,
    /// The category.
    pub category: Option<String>,
    /// Each annotator's label: `(name, "bad" | "not bad", css class)`.
    pub said: Vec<(String, &'static str, &'static str)>,
    /// The decision, if any.
    pub decision: Option<&'static str>,
}

#[derive(Template, WebTemplate)]
#[template(path = "pages/agreement.html")]
struct AgreementPage {
    user: Account,
    report: Agreement,
    percent: Figure,
    prevalence: Figure,
    kappa: Figure,
    ci: Option<(String, String)>,
    alpha: Figure,
    matrix: [[ConfusionCell; 2]; 2],
    pairs: Vec<Row>,
    categories: Vec<Row>,
    disagreements: Vec<DisagreementRow>,
    total_disagreements: usize,
    undecided: usize,
    extras: Vec<AnnotatorExtras>,
    drift: Vec<DriftView>,
    days: Vec<DayDriftView>,
    block: usize,
    versus: Vec<VersusRow>,
}

/// A row of "agreement over time, by day".
pub struct DayDriftView {
    /// The annotator.
    pub annotator: String,
    /// `YYYY-MM-DD`.
    pub date: String,
    /// Steps they finished that day.
    pub steps: usize,
    /// Shared items.
    pub items: u64,
    /// Percent agreement.
    pub percent: Figure,
    /// Width of the bar (0–100).
    pub bar: u32,
}

/// A row of "agreement over time".
pub struct DriftView {
    /// The annotator.
    pub annotator: String,
    /// `1–200`: positions among their finished steps.
    pub steps: String,
    /// Shared items.
    pub items: u64,
    /// Percent agreement.
    pub percent: Figure,
    /// Width of the bar (0–100).
    pub bar: u32,
}

impl AgreementPage {
    fn name_a(&self) -> &str {
        self.report
            .annotators
            .first()
            .map_or("first", |s| s.as_str())
    }
    fn name_b(&self) -> &str {
        self.report
            .annotators
            .get(1)
            .map_or("second", |s| s.as_str())
    }
}

/// The report of the store as it is now (in a whole-store turn, off the async workers).
async fn report_now(state: &AppState) -> Result<Agreement, AppError> {
    let _turn = state.whole_store_turn().await;
    let steps = state.store().load_dataset().await?;
    tokio::task::spawn_blocking(move || agreement(&steps, &AgreementOptions::default()))
        .await
        .map_err(super::error::join_error)
}

fn download(body: Vec<u8>, mime: &'static str, name: &'static str) -> Response {
    (
        [
            (header::CONTENT_TYPE, mime.to_string()),
            (
                header::CONTENT_DISPOSITION,
                format!("attachment; filename=\"{name}\""),
            ),
            (header::CACHE_CONTROL, "no-store".to_string()),
        ],
        body,
    )
        .into_response()
}

/// `GET /agreement.json`: the report, exactly as `ptp-calib agreement --json` prints it.
async fn agreement_json(State(state): State<AppState>, _: Reviewer) -> Result<Response, PageError> {
    let report = report_now(&state).await?;
    let mut body = serde_json::to_vec_pretty(&report).map_err(|e| AppError::Internal(e.into()))?;
    body.push(b'\n');
    Ok(download(body, "application/json", "agreement.json"))
}

/// `GET /agreement.csv`: the report's κ tables, one row per figure set (docs: the agreement
/// CSV).
async fn agreement_csv(State(state): State<AppState>, _: Reviewer) -> Result<Response, PageError> {
    let report = report_now(&state).await?;
    let body = agreement_csv_of(&report).map_err(|e| AppError::Internal(e.into()))?;
    Ok(download(body, "text/csv; charset=utf-8", "agreement.csv"))
}

/// The header of the agreement CSV.
pub const CSV_HEADER: [&str; 13] = [
    "scope",
    "name",
    "items",
    "percent_agreement",
    "prevalence_bad",
    "cohen_kappa",
    "cohen_kappa_ci95_low",
    "cohen_kappa_ci95_high",
    "cohen_kappa_reason",
    "bad_bad",
    "bad_not_bad",
    "not_bad_bad",
    "not_bad_not_bad",
];

/// The agreement CSV of a report: `top` (the report's own pair), every `pair` (`a – b`, the
/// first name's label first in the counts), every `category` (the top pair within it) and every
/// annotator `versus_adjudicated` (their label first). Text cells are safe in a spreadsheet.
pub fn agreement_csv_of(r: &Agreement) -> Result<Vec<u8>, csv::Error> {
    let mut w = csv::Writer::from_writer(Vec::new());
    w.write_record(CSV_HEADER)?;
    let num = |v: Option<f64>| v.map_or(String::new(), |x| x.to_string());
    let mut row = |scope: &str, name: &str, f: &PairFigures| {
        let c = &f.confusion;
        w.write_record([
            scope.to_string(),
            crate::csv_cell::text(name).into_owned(),
            f.items.to_string(),
            num(f.percent_agreement),
            num(f.prevalence_bad),
            num(f.cohen_kappa),
            num(f.cohen_kappa_ci95.map(|[lo, _]| lo)),
            num(f.cohen_kappa_ci95.map(|[_, hi]| hi)),
            f.cohen_kappa_reason.unwrap_or("").to_string(),
            c.bad_bad.to_string(),
            c.bad_not_bad.to_string(),
            c.not_bad_bad.to_string(),
            c.not_bad_not_bad.to_string(),
        ])
    };
    let mut top = PairFigures::of(r.confusion);
    top.cohen_kappa_ci95 = r.cohen_kappa_ci95;
    top.cohen_kappa_reason = r.cohen_kappa_reason;
    row("top", &r.annotators.join(" – "), &top)?;
    for p in &r.pairs {
        row("pair", &format!("{} – {}", p.a, p.b), &p.figures)?;
    }
    for (cat, f) in &r.by_category {
        row("category", cat, f)?;
    }
    for v in &r.versus_adjudicated {
        row("versus_adjudicated", &v.annotator, &v.figures)?;
    }
    w.into_inner().map_err(|e| e.into_error().into())
}

async fn agreement_page(
    State(state): State<AppState>,
    user: Reviewer,
) -> Result<Response, PageError> {
    let user = user.into_account();
    let turn = state.whole_store_turn().await;
    let steps = state.store().load_dataset().await?;
    let extras = state.store().annotator_extras().await?;
    let order = state.store().work_order().await?;
    let work = state.store().work_log().await?;
    let positions = state.store().step_positions().await?;
    let (report, disagreements, drift, days) = tokio::task::spawn_blocking(move || {
        let report = agreement(&steps, &AgreementOptions::default());
        let drift = drift::drift(&steps, &order, drift::BLOCK);
        let days = drift::drift_by_day(&steps, &work);
        (report, disagreements(&steps), drift, days)
    })
    .await
    .map_err(super::error::join_error)?;
    drop(turn);
    let days = days
        .into_iter()
        .map(|d| DayDriftView {
            date: crate::calib::throughput::day_text(d.day),
            steps: d.steps,
            items: d.items,
            bar: d.agreement.map_or(0, |a| (a * 100.0).round() as u32),
            percent: percent(d.agreement),
            annotator: d.annotator,
        })
        .collect();
    let versus = report
        .versus_adjudicated
        .iter()
        .map(|v| VersusRow {
            annotator: v.annotator.clone(),
            decided: v.decided,
            upheld: v.upheld,
            upheld_share: percent(v.upheld_share),
            row: Row::of(v.annotator.clone(), &v.figures),
        })
        .collect();
    let drift = drift
        .into_iter()
        .map(|d| DriftView {
            steps: format!("{}–{}", d.from, d.to),
            items: d.items,
            bar: d.agreement.map_or(0, |a| (a * 100.0).round() as u32),
            percent: percent(d.agreement),
            annotator: d.annotator,
        })
        .collect();
    let pairs = report
        .pairs
        .iter()
        .map(|p| Row::of(format!("{} – {}", p.a, p.b), &p.figures))
        .collect();
    let categories = report
        .by_category
        .iter()
        .map(|(name, c)| Row::of(name.clone(), c))
        .collect();
    let total_disagreements = disagreements.len();
    let undecided = disagreements
        .iter()
        .filter(|d| d.adjudication.is_none())
        .count();
    let disagreements = disagreements
        .into_iter()
        .take(MAX_LISTED)
        .map(|d| DisagreementRow {
            step_id: d.step_id,
            episode: super::annotate::short_episode(&d.episode_id),
            step: positions
                .get(&d.step_id)
                .map_or_else(|| d.step.to_string(), |(t, n)| format!("{t} of {n}")),
            frontier: d.frontier,
            category: d.category,
            said: d
                .labels
                .into_iter()
                .map(|(n, l)| match l {
                    Label::Bad => (n, "bad", "is-bad"),
                    Label::NotBad => (n, "not bad", "is-ok"),
                })
                .collect(),
            decision: d.adjudication.map(|l| match l {
                Label::Bad => "bad",
                Label::NotBad => "not bad",
            }),
            episode_id: d.episode_id,
        })
        .collect();
    Ok(AgreementPage {
        percent: percent(report.percent_agreement),
        prevalence: percent(report.prevalence_bad),
        kappa: figure(report.cohen_kappa, report.cohen_kappa_reason),
        ci: report
            .cohen_kappa_ci95
            .map(|[lo, hi]| (format!("{lo:.3}"), format!("{hi:.3}"))),
        alpha: figure(report.krippendorff_alpha, report.krippendorff_alpha_reason),
        matrix: cells(&report.confusion),
        pairs,
        categories,
        disagreements,
        total_disagreements,
        undecided,
        extras,
        drift,
        days,
        block: drift::BLOCK,
        versus,
        report,
        user,
    }
    .into_response())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn figures() {
        assert_eq!(figure(Some(0.78125), None).text, "0.781");
        assert_eq!(figure(Some(0.78125), None).exact, "0.78125");
        let u = figure(None, Some("why"));
        assert_eq!((u.text.as_str(), u.reason), ("undefined", Some("why")));
        assert_eq!(percent(Some(0.9125)).text, "91.2 %");
    }
}
