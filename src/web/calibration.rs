//! The admin calibration page: pool size N, ε = √(ln(2/0.05)/2N) and the bad labels still
//! needed to reach a target ε, the pool's ECDF, the score histograms of bad and not-bad
//! frontiers, with one-click export. Admins only: scores never reach an annotator (nor an
//! adjudicator).
//!
//! - `GET /calibration[?policy=P&target=E]` — the page; `GET /calibration/precision` the same
//!   figures as JSON (the page refreshes them live).
//! - `GET /calibration/ecdf.svg?policy=P`, `GET /calibration/ecdf.json?policy=P` — the pool's
//!   ECDF drawn, and the ECDF artifact alone (the export's `ecdf.json`) as a download.
//! - `POST /calibration/export` — writes `<exports>/<name>` through [`export::export`], the same
//!   path as `ptp-calib export`.
//!
//! **Exports** go to `<exports>/<name>`, where `<exports>` is the app's configured folder
//! ([`super::WebConfig::exports`]: `serve --exports`, or `PTP_EXPORTS`, default `exports`).

use super::agreement::Figure;
use super::auth::{Admin, Page, SameOrigin, Script};
use super::error::{AppError, AppJson, PageError};
use super::{AppState, truthy};
use crate::calib::distribution::{ScoreHistograms, score_histograms};
use crate::calib::policy::Policy;
use crate::export::{self, DEFAULT_TARGET_EPSILON, ExportError, Precision};
use crate::store::Account;
use askama::Template;
use askama_web::WebTemplate;
use axum::extract::{Query, State};
use axum::http::{StatusCode, header};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Form, Router};
use serde::Deserialize;
use std::path::PathBuf;

/// Longest export name accepted.
pub const MAX_EXPORT_NAME: usize = 100;

/// Routes of this area.
pub fn router() -> Router<AppState> {
    Router::new()
        .route("/calibration", get(calibration_page))
        .route("/calibration/precision", get(precision_json))
        .route("/calibration/export", post(export_post))
        .route("/calibration/ecdf.svg", get(ecdf_svg))
        .route("/calibration/ecdf.json", get(ecdf_json))
        .route("/calibration/export.tar", get(export_tar))
}

/// Builds the export of the store under `policy` in memory (nothing written), off the async
/// workers and in its whole-store turn: the same files `ptp-calib export` writes.
async fn build_export(
    state: &AppState,
    policy: Policy,
    by_category: bool,
) -> Result<export::Export, AppError> {
    let _turn = state.whole_store_turn().await;
    let steps = state.store().load_dataset().await?;
    tokio::task::spawn_blocking(move || export::build_now(&steps, policy, by_category))
        .await
        .map_err(super::error::join_error)?
        .map_err(AppError::from)
}

/// `GET /calibration/ecdf.svg?policy=P`: the live pool's ECDF with its 95 % DKW band, the
/// export's `ecdf.svg` drawn from the store as it is now.
async fn ecdf_svg(
    State(state): State<AppState>,
    _: Admin<Page>,
    Query(q): Query<PrecisionQuery>,
) -> Result<Response, AppError> {
    let policy = parse_policy(q.policy.as_deref())?;
    let export = build_export(&state, policy, false).await?;
    let svg = export
        .files
        .into_iter()
        .find(|(n, _)| n == "ecdf.svg")
        .map(|(_, b)| b)
        .ok_or_else(|| AppError::Internal(anyhow::anyhow!("the export has no ecdf.svg")))?;
    Ok((
        [
            (header::CONTENT_TYPE, "image/svg+xml"),
            (header::CACHE_CONTROL, "no-store"),
        ],
        svg,
    )
        .into_response())
}

/// `GET /calibration/ecdf.json?policy=P`: the ECDF artifact of the pool as it is now (the
/// export's `ecdf.json`, byte for byte), as a download; 422 when the pool is empty.
async fn ecdf_json(
    State(state): State<AppState>,
    _: Admin<Page>,
    Query(q): Query<PrecisionQuery>,
) -> Result<Response, PageError> {
    let policy = parse_policy(q.policy.as_deref())?;
    let export = build_export(&state, policy, false).await?;
    let json = export
        .files
        .into_iter()
        .find(|(n, _)| n == "ecdf.json")
        .map(|(_, b)| b)
        .ok_or_else(|| AppError::Internal(anyhow::anyhow!("the export has no ecdf.json")))?;
    Ok((
        [
            (header::CONTENT_TYPE, "application/json".to_string()),
            (
                header::CONTENT_DISPOSITION,
                format!("attachment; filename=\"ecdf-{policy}.json\""),
            ),
            (header::CACHE_CONTROL, "no-store".to_string()),
        ],
        json,
    )
        .into_response())
}

/// One bar of a score histogram, in the chart's units (see [`ScoreChart`]).
pub struct Bar {
    /// Left edge.
    pub x: f64,
    /// Top.
    pub y: f64,
    /// Width.
    pub w: f64,
    /// Height.
    pub h: f64,
    /// The count.
    pub count: u64,
    /// The bin, e.g. `0.01–0.018`.
    pub range: String,
}

/// One histogram (bad, or not bad) of the chart.
pub struct Panel {
    /// `bad` or `not bad`.
    pub name: &'static str,
    /// CSS class of its bars.
    pub class: &'static str,
    /// The bins' bars, lowest score first.
    pub bars: Vec<Bar>,
    /// The argmax bar (s = 1), drawn apart at the right.
    pub argmax: Bar,
    /// The tallest count (the bars' scale).
    pub top: u64,
    /// Frontiers with s < 1.
    pub total: u64,
    /// Their median score, formatted.
    pub median: String,
    /// What the picture says, for a screen reader.
    pub label: String,
}

/// The calibration page's score histograms: two panels over the same log-scale bins, in a
/// `0 0 600 130` box each (bins from x = 50 to 530, the argmax bar at 550–590, bars from
/// y = 10 down to 100, tick labels below).
pub struct ScoreChart {
    /// Bad, then not bad.
    pub panels: [Panel; 2],
    /// Tick marks: x and label (`0.001`, `0.01`, …).
    pub ticks: Vec<(f64, String)>,
    /// Every bin with both counts (the table beside the picture).
    pub rows: Vec<(String, u64, u64)>,
}

fn short_number(v: f64) -> String {
    if v >= 0.01 {
        let s = format!("{v:.3}");
        s.trim_end_matches('0').trim_end_matches('.').to_string()
    } else {
        format!("{v:.0e}")
    }
}

impl ScoreChart {
    /// Lays out the histograms.
    pub fn of(h: &ScoreHistograms) -> Self {
        let edges = h.edges();
        let bins = h.bad.len().max(1);
        let (x0, x1, y0, y1) = (50.0, 530.0, 10.0, 100.0);
        let w = (x1 - x0) / bins as f64;
        let ranges: Vec<String> = edges
            .windows(2)
            .map(|e| format!("{}–{}", short_number(e[0]), short_number(e[1])))
            .collect();
        let panel = |name, class, counts: &[u64], argmax: u64, median: Option<f64>| {
            let top = counts
                .iter()
                .copied()
                .chain([argmax])
                .max()
                .unwrap_or(0)
                .max(1);
            let height = |c: u64| (c as f64 / top as f64) * (y1 - y0);
            let bars = counts
                .iter()
                .zip(&ranges)
                .enumerate()
                .map(|(i, (&c, r))| Bar {
                    x: x0 + i as f64 * w,
                    y: y1 - height(c),
                    w: (w - 1.0).max(0.5),
                    h: height(c),
                    count: c,
                    range: r.clone(),
                })
                .collect();
            let total: u64 = counts.iter().sum();
            Panel {
                name,
                class,
                bars,
                argmax: Bar {
                    x: 550.0,
                    y: y1 - height(argmax),
                    w: 40.0,
                    h: height(argmax),
                    count: argmax,
                    range: "1 (argmax)".into(),
                },
                top,
                total,
                median: median.map_or("–".into(), |m| format!("{m:.4}")),
                label: format!(
                    "{name} frontiers: {total} with a score below 1, median {}; {argmax} with                      score 1 (their step's argmax)",
                    median.map_or("–".into(), |m| format!("{m:.4}"))
                ),
            }
        };
        let ticks = (0..=h.lowest_decade.unsigned_abs())
            .map(|k| {
                let x = x0 + (k as usize * crate::calib::distribution::PER_DECADE) as f64 * w;
                (x, short_number(10f64.powi(h.lowest_decade + k as i32)))
            })
            .collect();
        ScoreChart {
            panels: [
                panel("bad", "bad", &h.bad, h.bad_argmax, h.bad_median),
                panel(
                    "not bad",
                    "not-bad",
                    &h.not_bad,
                    h.not_bad_argmax,
                    h.not_bad_median,
                ),
            ],
            ticks,
            rows: ranges
                .into_iter()
                .zip(h.bad.iter().zip(&h.not_bad))
                .map(|(r, (b, n))| (r, *b, *n))
                .chain([("1 (argmax)".to_string(), h.bad_argmax, h.not_bad_argmax)])
                .collect(),
        }
    }

    /// A number as the SVG gets it.
    pub fn n(&self, v: &f64) -> String {
        format!("{v:.2}")
    }
}

#[derive(Deserialize)]
struct TarQuery {
    name: Option<String>,
    policy: Option<String>,
    by_category: Option<String>,
}

/// `GET /calibration/export.tar?name=N&policy=P[&by_category=1]`: the export as one archive,
/// its files in a folder `N/`, built in memory (nothing is written on the server).
async fn export_tar(
    State(state): State<AppState>,
    _: Admin<Page>,
    Query(q): Query<TarQuery>,
) -> Result<Response, PageError> {
    let policy = parse_policy(q.policy.as_deref())?;
    let name = q
        .name
        .map(|n| n.trim().to_string())
        .filter(|n| !n.is_empty())
        .unwrap_or_else(|| default_name(policy));
    if !valid_export_name(&name) {
        return Err(bad_name(&name).into());
    }
    let export = build_export(&state, policy, truthy(q.by_category.as_deref())).await?;
    let tar = tar_of(&name, &export.files).map_err(|e| AppError::Internal(e.into()))?;
    Ok((
        [
            (header::CONTENT_TYPE, "application/x-tar".to_string()),
            (
                header::CONTENT_DISPOSITION,
                format!("attachment; filename=\"{name}.tar\""),
            ),
            (header::CACHE_CONTROL, "no-store".to_string()),
        ],
        tar,
    )
        .into_response())
}

/// A ustar archive of `files` under the folder `name/` (mode 0644, the current time).
pub fn tar_of(name: &str, files: &[(String, Vec<u8>)]) -> std::io::Result<Vec<u8>> {
    let mut b = tar::Builder::new(Vec::new());
    let mtime = u64::try_from(crate::provenance::now_ms() / 1000).unwrap_or(0);
    for (file, bytes) in files {
        let mut h = tar::Header::new_ustar();
        h.set_size(bytes.len() as u64);
        h.set_mode(0o644);
        h.set_mtime(mtime);
        h.set_entry_type(tar::EntryType::Regular);
        b.append_data(&mut h, format!("{name}/{file}"), bytes.as_slice())?;
    }
    b.into_inner()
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

#[derive(Template, WebTemplate)]
#[template(path = "pages/calibration.html")]
struct CalibrationPage {
    user: Account,
    policies: [Policy; 3],
    policy: Policy,
    target: String,
    precision: Option<Precision>,
    epsilon: Figure,
    exports_dir: String,
    name: String,
    by_category: bool,
    error: Option<String>,
    manifest: Option<(String, String)>,
    chart: ScoreChart,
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

/// Smallest target ε the page takes: it needs about 1.8 × 10⁸ pooled labels, far beyond any
/// pool, and every figure of the answer stays an exact integer in JSON (≤ 2⁵³).
pub const MIN_TARGET: f64 = 1e-4;

/// Longest target text parsed (a decimal number needs far fewer characters).
pub const MAX_TARGET_CHARS: usize = 24;

/// The target ε of a query or form: empty → the default; otherwise a plain decimal number
/// (digits, `.`, an exponent; no `inf`, `NaN` or hex) of at most [`MAX_TARGET_CHARS`]
/// characters in [[`MIN_TARGET`], 1]. Anything else is a 422 naming `target`, answered at once.
pub fn parse_target(s: Option<&str>) -> Result<f64, AppError> {
    let Some(s) = s.map(str::trim).filter(|s| !s.is_empty()) else {
        return Ok(DEFAULT_TARGET_EPSILON);
    };
    let plain = s.len() <= MAX_TARGET_CHARS
        && s.bytes()
            .all(|b| b.is_ascii_digit() || matches!(b, b'.' | b'e' | b'E' | b'+' | b'-'));
    match s.parse::<f64>() {
        Ok(t) if plain && (MIN_TARGET..=1.0).contains(&t) => Ok(t),
        _ => Err(AppError::Unprocessable {
            field: "target".into(),
            message: format!(
                "target ε must be a number from {MIN_TARGET} to 1, got {:?}",
                s.chars().take(MAX_TARGET_CHARS).collect::<String>()
            ),
        }),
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

/// The refusal of a name [`valid_export_name`] refuses.
fn bad_name(name: &str) -> AppError {
    AppError::Unprocessable {
        field: "name".into(),
        message: format!(
            "export name {name:?}: use 1-{MAX_EXPORT_NAME} letters, digits, '.', '_' or '-' \
             (not starting with '.')"
        ),
    }
}

fn default_name(policy: Policy) -> String {
    let stamp = crate::provenance::compact_utc(crate::provenance::now_ms());
    format!("{}-{stamp}", policy.as_str())
}

impl CalibrationPage {
    async fn new(
        state: &AppState,
        user: Account,
        policy: Policy,
        target: f64,
        dir: PathBuf,
    ) -> Result<Self, AppError> {
        let (precision, histograms) = {
            let _turn = state.whole_store_turn().await;
            let steps = state.store().load_dataset().await?;
            tokio::task::spawn_blocking(move || {
                (
                    export::policy_precision(&steps, policy, target),
                    score_histograms(&steps, policy),
                )
            })
            .await
            .map_err(super::error::join_error)?
        };
        let precision = precision.ok_or_else(|| {
            AppError::Internal(anyhow::anyhow!("target ε must be in (0, 1], got {target}"))
        })?;
        Ok(CalibrationPage {
            user,
            policies: Policy::ALL,
            policy,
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
            chart: ScoreChart::of(&histograms),
        })
    }
}

async fn calibration_page(
    State(state): State<AppState>,
    user: Admin<Page>,
    Query(q): Query<PrecisionQuery>,
) -> Result<Response, PageError> {
    let user = user.into_account();
    let policy = parse_policy(q.policy.as_deref())?;
    let target = parse_target(q.target.as_deref())?;
    let page =
        CalibrationPage::new(&state, user, policy, target, state.config().exports.clone()).await?;
    Ok(page.into_response())
}

/// `GET /calibration/precision?policy=P&target=E`: [`Precision`] as JSON, for the live figures.
async fn precision_json(
    State(state): State<AppState>,
    _: Admin<Script>,
    Query(q): Query<PrecisionQuery>,
) -> Result<Response, AppError> {
    let policy = parse_policy(q.policy.as_deref())?;
    let target = parse_target(q.target.as_deref())?;
    let p = {
        let _turn = state.whole_store_turn().await;
        export::store_precision(state.store(), policy, target).await?
    };
    Ok(([(header::CACHE_CONTROL, "no-store")], AppJson(p)).into_response())
}

#[derive(Deserialize)]
struct ExportForm {
    name: String,
    policy: Option<String>,
    by_category: Option<String>,
    target: Option<String>,
}

async fn export_post(
    _: SameOrigin,
    State(state): State<AppState>,
    user: Admin<Page>,
    Form(f): Form<ExportForm>,
) -> Result<Response, PageError> {
    let user = user.into_account();
    let policy = parse_policy(f.policy.as_deref())?;
    let target = parse_target(f.target.as_deref()).unwrap_or(DEFAULT_TARGET_EPSILON);
    let by_category = truthy(f.by_category.as_deref());
    let dir = state.config().exports.clone();
    let name = f.name.trim().to_string();
    let result = if valid_export_name(&name) {
        let _turn = state.whole_store_turn().await;
        export::export(state.store(), policy, &dir.join(&name), by_category)
            .await
            .map_err(AppError::from)
    } else {
        Err(bad_name(&name))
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
    fn targets_are_parsed_strictly_and_bounded() {
        assert_eq!(parse_target(None).unwrap(), DEFAULT_TARGET_EPSILON);
        assert_eq!(parse_target(Some("  ")).unwrap(), DEFAULT_TARGET_EPSILON);
        for (s, t) in [
            ("0.02", 0.02),
            ("1", 1.0),
            ("1e-4", 1e-4),
            (" 5E-2 ", 0.05),
            ("+0.5", 0.5),
        ] {
            assert_eq!(parse_target(Some(s)).unwrap(), t, "{s}");
        }
        let long = format!("0.{}1", "0".repeat(MAX_TARGET_CHARS));
        for bad in [
            "0", "-1", "1e-10", "1e-100", "1e-300", "5e-324", "1.5", "1e308", "NaN", "nan", "inf",
            "-inf", "infinity", "0x10", "1/50", "0.02;", "２", &long,
        ] {
            let e = parse_target(Some(bad)).unwrap_err();
            assert_eq!(e.status(), StatusCode::UNPROCESSABLE_ENTITY, "{bad}");
            assert!(e.to_string().starts_with("target: "), "{bad}: {e}");
        }
    }

    #[test]
    fn export_names() {
        assert!(valid_export_name("both-2026"));
        assert!(valid_export_name("a.b_c"));
        for bad in ["", ".", "..", ".hidden", "a/b", "../x", "a b", "é"] {
            assert!(!valid_export_name(bad), "{bad:?}");
        }
        assert!(!valid_export_name(&"x".repeat(MAX_EXPORT_NAME + 1)));
    }
}
