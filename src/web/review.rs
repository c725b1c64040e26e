//! The review area: the agreement page, the adjudication queue and step view (adjudicators and
//! admins), and the admin calibration page (one-click export, live DKW precision).
//!
//! Routes:
//!
//! - `GET /agreement` — the figures of `ptp-calib agreement` (same seed and resamples as the
//!   command's defaults), the confusion matrix, per pair, per category, and the disagreements.
//! - `GET /adjudicate[?all=1]` — steps with undecided disputed frontiers (`all`: decided too).
//! - `GET /adjudicate/steps/{step_id}` — question, map, snapshots and every annotator's label
//!   with their name (the only page that shows one person's labels to another), with a form.
//! - `POST /adjudicate/steps/{step_id}` — `label-<frontier_id>=bad|not_bad` and
//!   `note-<frontier_id>=...` for each decided frontier, saved in one transaction with history.
//! - `GET /calibration[?policy=P&target=E]` — admin: pool size N, ε = √(ln(2/0.05)/2N) and the
//!   bad labels still needed to reach the target ε; `GET /calibration/precision` the same as
//!   JSON (the page refreshes it live); `POST /calibration/export` writes `exports/<name>`.
//!
//! **Agreement is computed per request**, not cached: the store is loaded (async), then
//! [`agreement`] and [`disagreements`] run in `spawn_blocking` (≈0.36 s at 60k frontiers in
//! release), so the async workers stay free. The page is opened by a handful of reviewers, and a
//! cache keyed on a fingerprint of labels, adjudications and flags would have to be exactly right
//! to never show stale figures next to a decision just saved; the reload is the simpler truth.
//!
//! **Exports** go to `<exports>/<name>`, where `<exports>` is, in order: an
//! [`ExportsDir`] request extension (embedding, tests), the `PTP_EXPORTS` environment variable,
//! or `exports` under the server's working directory. The store is loaded on the async side, then
//! building the files and the atomic write (file syncs, a rename) run in `spawn_blocking`: the
//! write does blocking file I/O and fsyncs that can take a while on a slow disk, which must not
//! stall a tokio worker that other annotators' requests share.

use super::AppState;
use super::auth::{PageUser, SameOrigin};
use super::error::{AppError, PageError};
use crate::calib::agreement::{
    Agreement, AgreementOptions, Confusion, Disagreement, Figures, agreement, disagreements,
};
use crate::calib::policy::{Label, Policy};
use crate::export::{self, DEFAULT_TARGET_EPSILON, ExportError, Manifest, Precision};
use crate::store::accounts::Account;
use crate::store::adjudication::{
    self, AdjudicationError, Decision, MAX_NOTE_CHARS, QueueItem, StepView,
};
use crate::store::dataset;
use askama::Template;
use askama_web::WebTemplate;
use axum::extract::{Path, Query, State};
use axum::http::{StatusCode, header};
use axum::response::{IntoResponse, Redirect, Response};
use axum::routing::{get, post};
use axum::{Extension, Form, Json, Router};
use serde::Deserialize;
use std::collections::{HashMap, HashSet};
use std::path::PathBuf;

/// Most disagreements listed on the agreement page (the queue holds them all).
pub const MAX_LISTED: usize = 1000;

/// Longest export name accepted.
pub const MAX_EXPORT_NAME: usize = 100;

const CSS: &str = include_str!("../../static/review.css");
const JS: &str = include_str!("../../static/review.js");

/// The folder exports are written into, when set as a request extension (see the module docs).
#[derive(Debug, Clone)]
pub struct ExportsDir(pub PathBuf);

/// Routes of this area.
pub fn router() -> Router<AppState> {
    use super::assets::static_file;
    Router::new()
        .route("/agreement", get(agreement_page))
        .route("/adjudicate", get(queue_page))
        .route(
            "/adjudicate/steps/{step_id}",
            get(adjudicate_page).post(adjudicate_post),
        )
        .route("/calibration", get(calibration_page))
        .route("/calibration/precision", get(precision_json))
        .route("/calibration/export", post(export_post))
        .route(
            "/static/review.css",
            get(|| async { static_file(CSS, "text/css; charset=utf-8") }),
        )
        .route(
            "/static/review.js",
            get(|| async { static_file(JS, "text/javascript; charset=utf-8") }),
        )
}

/// Adjudicators and admins review; annotators never see anyone else's labels.
fn require_reviewer(a: &Account) -> Result<(), AppError> {
    if a.role == "adjudicator" || a.is_admin() {
        Ok(())
    } else {
        Err(AppError::Forbidden(
            "agreement and adjudication are for adjudicator and admin accounts",
        ))
    }
}

fn require_admin(a: &Account) -> Result<(), AppError> {
    if a.is_admin() {
        Ok(())
    } else {
        Err(AppError::Forbidden(
            "the calibration page is for admin accounts",
        ))
    }
}

impl From<AdjudicationError> for AppError {
    fn from(e: AdjudicationError) -> Self {
        match e {
            AdjudicationError::FrontierNotFound(_) => AppError::NotFound,
            AdjudicationError::NotAllowed(_) => AppError::Forbidden(
                "this account may not adjudicate (it must be an active adjudicator or admin)",
            ),
            AdjudicationError::NotDisputed(_) => AppError::Conflict(e.to_string()),
            AdjudicationError::NoteTooLong => AppError::Unprocessable {
                field: "note".into(),
                message: e.to_string(),
            },
            AdjudicationError::Db(e) => e.into(),
        }
    }
}

impl From<ExportError> for AppError {
    fn from(e: ExportError) -> Self {
        match e {
            ExportError::EmptyPool { .. } => AppError::Unprocessable {
                field: "policy".into(),
                message: e.to_string(),
            },
            ExportError::Exists(_) => AppError::Conflict(e.to_string()),
            ExportError::Store(e) | ExportError::Write(e) => AppError::Internal(e),
        }
    }
}

fn join_error(e: tokio::task::JoinError) -> AppError {
    AppError::Internal(anyhow::anyhow!("background task failed: {e}"))
}

// ---------------------------------------------------------------------------------------------
// Formatting helpers shared by the templates.

/// A figure as shown: three decimals, or "undefined" with the reason as a tooltip.
pub struct Figure {
    /// Formatted value (`0.781`, `91.2 %`) or `undefined`.
    pub text: String,
    /// The exact value (`f64` Display, round-trips), empty when undefined.
    pub exact: String,
    /// Why the value is undefined.
    pub reason: Option<&'static str>,
}

fn figure(v: Option<f64>, reason: Option<&'static str>) -> Figure {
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

fn percent(v: Option<f64>) -> Figure {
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
pub struct Cell {
    /// The count.
    pub count: u64,
    /// Share of all items, formatted.
    pub share: String,
    /// CSS class: agreement or disagreement, and a shade bucket 0–10 by share.
    pub class: String,
}

fn cells(c: &Confusion) -> [[Cell; 2]; 2] {
    let total = c.items().max(1) as f64;
    let cell = |count: u64, agree: bool| {
        let share = count as f64 / total;
        Cell {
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
}

impl Row {
    fn of(name: String, f: &Figures) -> Self {
        Row {
            name,
            items: f.items,
            percent: percent(f.percent_agreement),
            prevalence: percent(f.prevalence_bad),
            kappa: figure(f.cohen_kappa, f.cohen_kappa_reason),
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Agreement page.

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
    matrix: [[Cell; 2]; 2],
    pairs: Vec<Row>,
    categories: Vec<Row>,
    disagreements: Vec<Disagreement>,
    total_disagreements: usize,
    undecided: usize,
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

async fn agreement_page(
    State(state): State<AppState>,
    PageUser(user): PageUser,
) -> Result<Response, PageError> {
    require_reviewer(&user)?;
    let steps = dataset::load(state.pool()).await?;
    let (report, disagreements) = tokio::task::spawn_blocking(move || {
        let report = agreement(&steps, &AgreementOptions::default());
        (report, disagreements(&steps))
    })
    .await
    .map_err(join_error)?;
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
    let mut disagreements = disagreements;
    disagreements.truncate(MAX_LISTED);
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
        report,
        user,
    }
    .into_response())
}

// ---------------------------------------------------------------------------------------------
// Adjudication queue and step.

#[derive(Template, WebTemplate)]
#[template(path = "pages/adjudicate.html")]
struct QueuePage {
    user: Account,
    items: Vec<QueueItem>,
    all: bool,
}

#[derive(Deserialize)]
struct QueueQuery {
    all: Option<String>,
}

fn truthy(v: &Option<String>) -> bool {
    matches!(v.as_deref(), Some("1" | "true" | "on" | "yes"))
}

async fn queue_page(
    State(state): State<AppState>,
    PageUser(user): PageUser,
    Query(q): Query<QueueQuery>,
) -> Result<Response, PageError> {
    require_reviewer(&user)?;
    let all = truthy(&q.all);
    let items = adjudication::queue(state.pool(), all).await?;
    Ok(QueuePage { user, items, all }.into_response())
}

/// One frontier of the adjudication form.
pub struct FrontierCard {
    /// Database id (the form's field suffix).
    pub id: i64,
    /// Letter.
    pub letter: String,
    /// Full image URL.
    pub image_url: String,
    /// Each annotator's label, aligned with the step's annotators: `bad`, `not bad` or `–`.
    pub labels: Vec<(String, &'static str)>,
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
    view: StepView,
    map_url: Option<String>,
    cards: Vec<FrontierCard>,
    disputed: usize,
    decided: usize,
    next: Option<i64>,
    saved: Option<usize>,
    max_note: usize,
}

fn label_text(l: Option<Label>) -> &'static str {
    match l {
        Some(Label::Bad) => "bad",
        Some(Label::NotBad) => "not bad",
        None => "–",
    }
}

#[derive(Deserialize)]
struct SavedQuery {
    saved: Option<usize>,
}

/// The next step of the queue after `current` (wrapping to the first), if any other is left.
async fn next_in_queue(state: &AppState, current: i64) -> Result<Option<i64>, AppError> {
    let q = adjudication::queue(state.pool(), false).await?;
    let pos = q.iter().position(|i| i.step_id == current);
    let after = pos.map_or(0, |p| p + 1);
    Ok(q[after.min(q.len())..]
        .iter()
        .chain(q.iter())
        .map(|i| i.step_id)
        .find(|s| *s != current))
}

async fn adjudicate_page(
    State(state): State<AppState>,
    PageUser(user): PageUser,
    Path(step_id): Path<i64>,
    Query(q): Query<SavedQuery>,
) -> Result<Response, PageError> {
    require_reviewer(&user)?;
    let view = adjudication::step_view(state.pool(), step_id)
        .await?
        .ok_or(AppError::NotFound)?;
    let cards: Vec<FrontierCard> = view
        .frontiers
        .iter()
        .map(|f| FrontierCard {
            id: f.frontier_id,
            letter: f.letter.clone(),
            image_url: format!("/images/{}", f.image_sha256),
            labels: view
                .annotators
                .iter()
                .zip(&f.labels)
                .map(|(n, l)| (n.clone(), label_text(*l)))
                .collect(),
            disputed: f.disputed,
            decision: f.decision.as_ref().map(|d| d.label.as_str()),
            decided_by: f.decision.as_ref().map(|d| {
                format!(
                    "{} at {}",
                    d.adjudicator,
                    adjudication::rfc3339_ms(d.decided_at_ms)
                )
            }),
            note: f
                .decision
                .as_ref()
                .and_then(|d| d.note.clone())
                .unwrap_or_default(),
        })
        .collect();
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
            map_url: view.map_sha256.as_ref().map(|s| format!("/images/{s}")),
            view,
            cards,
            disputed,
            decided,
            next,
            saved: q.saved,
            max_note: MAX_NOTE_CHARS,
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

async fn adjudicate_post(
    _: SameOrigin,
    State(state): State<AppState>,
    PageUser(user): PageUser,
    Path(step_id): Path<i64>,
    Form(fields): Form<Vec<(String, String)>>,
) -> Result<Response, PageError> {
    require_reviewer(&user)?;
    let view = adjudication::step_view(state.pool(), step_id)
        .await?
        .ok_or(AppError::NotFound)?;
    let ids: HashSet<i64> = view.frontiers.iter().map(|f| f.frontier_id).collect();
    let decisions = parse_decisions(&fields, &ids)?;
    if decisions.is_empty() {
        return Err(AppError::Unprocessable {
            field: "label".into(),
            message: "nothing to save: choose bad or not bad for a disputed frontier".into(),
        }
        .into());
    }
    let changed = {
        let _lane = state.writer().lock().await;
        adjudication::decide_all(state.pool(), user.id, &decisions).await?
    };
    let then_next = fields.iter().any(|(k, v)| k == "then" && v == "next");
    if then_next {
        let to = match next_in_queue(&state, step_id).await? {
            Some(s) => format!("/adjudicate/steps/{s}"),
            None => "/adjudicate".to_string(),
        };
        return Ok(Redirect::to(&to).into_response());
    }
    Ok(Redirect::to(&format!("/adjudicate/steps/{step_id}?saved={changed}")).into_response())
}

// ---------------------------------------------------------------------------------------------
// Calibration page.

const POLICIES: [&str; 3] = ["both", "either", "adjudicated"];

#[derive(Template, WebTemplate)]
#[template(path = "pages/calibration.html")]
struct CalibrationPage {
    user: Account,
    policies: [&'static str; 3],
    policy: &'static str,
    target: String,
    precision: Option<Precision>,
    epsilon: Figure,
    exports_dir: String,
    name: String,
    by_category: bool,
    error: Option<String>,
    manifest: Option<(String, String)>,
}

#[derive(Deserialize)]
struct PrecisionQuery {
    policy: Option<String>,
    target: Option<String>,
}

fn parse_policy(s: Option<&str>) -> Result<Policy, AppError> {
    match s.filter(|s| !s.is_empty()) {
        None => Ok(Policy::default()),
        Some(s) => s.parse().map_err(|m: String| AppError::Unprocessable {
            field: "policy".into(),
            message: m,
        }),
    }
}

fn parse_target(s: Option<&str>) -> Result<f64, AppError> {
    match s.map(str::trim).filter(|s| !s.is_empty()) {
        None => Ok(DEFAULT_TARGET_EPSILON),
        Some(s) => match s.parse::<f64>() {
            Ok(t) if t > 0.0 && t <= 1.0 => Ok(t),
            _ => Err(AppError::Unprocessable {
                field: "target".into(),
                message: format!("target ε must be a number in (0, 1], got {s:?}"),
            }),
        },
    }
}

/// Where exports go (see the module docs).
fn exports_dir(ext: Option<Extension<ExportsDir>>) -> PathBuf {
    if let Some(Extension(ExportsDir(d))) = ext {
        return d;
    }
    match std::env::var_os("PTP_EXPORTS") {
        Some(d) if !d.is_empty() => PathBuf::from(d),
        _ => PathBuf::from("exports"),
    }
}

/// An export name is one plain path component: letters, digits, `.`, `_`, `-`, not starting
/// with `.`, at most [`MAX_EXPORT_NAME`] characters.
pub fn valid_export_name(name: &str) -> bool {
    !name.is_empty()
        && name.len() <= MAX_EXPORT_NAME
        && !name.starts_with('.')
        && name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '.' | '_' | '-'))
}

fn default_name(policy: Policy) -> String {
    let stamp = crate::provenance::compact_utc(crate::provenance::now_ms());
    format!("{}-{stamp}", policy.as_str())
}

fn policy_name(p: Policy) -> &'static str {
    p.as_str()
}

impl CalibrationPage {
    async fn new(
        state: &AppState,
        user: Account,
        policy: Policy,
        target: f64,
        dir: PathBuf,
    ) -> Result<Self, AppError> {
        let precision = export::store_precision(state.pool(), policy, target).await?;
        Ok(CalibrationPage {
            user,
            policies: POLICIES,
            policy: policy_name(policy),
            target: target.to_string(),
            epsilon: Figure {
                text: precision
                    .epsilon
                    .map_or(String::new(), |e| format!("{e:.4}")),
                exact: precision.epsilon.map_or(String::new(), |e| e.to_string()),
                reason: precision.epsilon.is_none().then_some("the pool is empty"),
            },
            precision: Some(precision),
            // Shown absolute, so "exports" says which working directory it is under.
            exports_dir: std::path::absolute(&dir)
                .unwrap_or_else(|_| dir.clone())
                .display()
                .to_string(),
            name: default_name(policy),
            by_category: false,
            error: None,
            manifest: None,
        })
    }
}

async fn calibration_page(
    State(state): State<AppState>,
    PageUser(user): PageUser,
    ext: Option<Extension<ExportsDir>>,
    Query(q): Query<PrecisionQuery>,
) -> Result<Response, PageError> {
    require_admin(&user)?;
    let policy = parse_policy(q.policy.as_deref())?;
    let target = parse_target(q.target.as_deref())?;
    let page = CalibrationPage::new(&state, user, policy, target, exports_dir(ext)).await?;
    Ok(page.into_response())
}

/// `GET /calibration/precision?policy=P&target=E`: [`Precision`] as JSON, for the live figures.
async fn precision_json(
    State(state): State<AppState>,
    PageUser(user): PageUser,
    Query(q): Query<PrecisionQuery>,
) -> Result<Response, AppError> {
    require_admin(&user)?;
    let policy = parse_policy(q.policy.as_deref())?;
    let target = parse_target(q.target.as_deref())?;
    let p = export::store_precision(state.pool(), policy, target).await?;
    Ok(([(header::CACHE_CONTROL, "no-store")], Json(p)).into_response())
}

#[derive(Deserialize)]
struct ExportForm {
    name: String,
    policy: Option<String>,
    by_category: Option<String>,
    target: Option<String>,
}

/// Loads the store and writes the export (building and writing off the async workers).
async fn run_export(
    state: &AppState,
    policy: Policy,
    out: PathBuf,
    by_category: bool,
) -> Result<Manifest, ExportError> {
    if out.exists() {
        return Err(ExportError::Exists(out));
    }
    let steps = dataset::load(state.pool())
        .await
        .map_err(ExportError::Store)?;
    tokio::task::spawn_blocking(move || {
        if let Some(parent) = out.parent().filter(|p| !p.as_os_str().is_empty()) {
            std::fs::create_dir_all(parent)
                .map_err(|e| ExportError::Write(anyhow::anyhow!("{}: {e}", parent.display())))?;
        }
        let built = export::build(
            &steps,
            policy,
            by_category,
            &crate::provenance::now_rfc3339(),
            &crate::provenance::tool_name(),
        )?;
        export::write_files(&built.files, &out)?;
        Ok(built.manifest)
    })
    .await
    .map_err(|e| ExportError::Write(anyhow::anyhow!("export task failed: {e}")))?
}

async fn export_post(
    _: SameOrigin,
    State(state): State<AppState>,
    PageUser(user): PageUser,
    ext: Option<Extension<ExportsDir>>,
    Form(f): Form<ExportForm>,
) -> Result<Response, PageError> {
    require_admin(&user)?;
    let policy = parse_policy(f.policy.as_deref())?;
    let target = parse_target(f.target.as_deref()).unwrap_or(DEFAULT_TARGET_EPSILON);
    let by_category = truthy(&f.by_category);
    let dir = exports_dir(ext);
    let name = f.name.trim().to_string();
    let result = if valid_export_name(&name) {
        run_export(&state, policy, dir.join(&name), by_category)
            .await
            .map_err(AppError::from)
    } else {
        Err(AppError::Unprocessable {
            field: "name".into(),
            message: format!(
                "export name {name:?}: use 1-{MAX_EXPORT_NAME} letters, digits, '.', '_' or '-' \
                 (not starting with '.')"
            ),
        })
    };
    let mut page = CalibrationPage::new(&state, user, policy, target, dir.clone()).await?;
    page.by_category = by_category;
    let status = match result {
        Ok(manifest) => {
            let json = serde_json::to_string_pretty(&manifest)
                .map_err(|e| AppError::Internal(e.into()))?;
            page.manifest = Some((dir.join(&name).display().to_string(), json));
            StatusCode::OK
        }
        Err(e) => {
            let status = e.status();
            page.error = Some(match &e {
                AppError::Internal(err) => {
                    tracing::error!(error = ?err, "export failed");
                    "the export could not be written; the server log has the details (nothing \
                     was left behind)"
                        .to_string()
                }
                other => other.to_string(),
            });
            page.name = name;
            status
        }
    };
    Ok((status, page).into_response())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn export_names() {
        assert!(valid_export_name("both-2026"));
        assert!(valid_export_name("a.b_c"));
        for bad in ["", ".", "..", ".hidden", "a/b", "../x", "a b", "é"] {
            assert!(!valid_export_name(bad), "{bad:?}");
        }
        assert!(!valid_export_name(&"x".repeat(MAX_EXPORT_NAME + 1)));
    }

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

    #[test]
    fn figures() {
        assert_eq!(figure(Some(0.78125), None).text, "0.781");
        assert_eq!(figure(Some(0.78125), None).exact, "0.78125");
        let u = figure(None, Some("why"));
        assert_eq!((u.text.as_str(), u.reason), ("undefined", Some("why")));
        assert_eq!(percent(Some(0.9125)).text, "91.2 %");
    }
}
