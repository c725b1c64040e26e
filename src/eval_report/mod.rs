//! The files of the offline evaluations (docs: evaluation outputs): `results.csv`,
//! `summary.json`, `report.md` and the SVG plots, built as bytes from the core's results (no
//! clock, no randomness: the same inputs give the same bytes) and written into `--out`
//! atomically. [`replay`] writes `replay` and `sweep-alpha`, [`ablate`] `ablate-noise`,
//! [`compare`] `compare-runs`, [`plot`] draws.

use crate::atomic::AtomicDir;
use crate::calib::eval::{DataCounts, Estimate, Metric, Prepared, Summary, labels_sha256};
use crate::calib::holm::OnEmpty;
use crate::calib::labelled::StepRecord;
use crate::calib::policy::Policy;
use anyhow::Context;
use serde_json::{Value, json};
use std::path::{Path, PathBuf};

pub mod ablate;
pub mod compare;
pub mod plot;
pub mod replay;

pub use ablate::ablation_output;
pub use replay::replay_output;

/// The metrics of `replay` and `sweep-alpha`, in column order (the documented names first).
pub const REPLAY_METRICS: [Metric; 8] = [
    Metric::KeptMean,
    Metric::ChosenBadRate,
    Metric::BadPrunedRate,
    Metric::GoodKeptRate,
    Metric::SameAsClosestRate,
    Metric::SameAsArgmaxRate,
    Metric::KMean,
    Metric::FallbackRate,
];

/// The metrics of `ablate-noise`, in column order (the documented names first).
pub const ABLATE_METRICS: [Metric; 9] = [
    Metric::KeptMean,
    Metric::ChosenBadRate,
    Metric::BadPrunedRate,
    Metric::GoodKeptRate,
    Metric::SameAsCleanRate,
    Metric::SameAsClosestRate,
    Metric::SameAsArgmaxRate,
    Metric::KMean,
    Metric::FallbackRate,
];

/// How replay intervals are computed (written into `summary.json` and `report.md`).
pub const REPLAY_INTERVAL: &str = "normal approximation over judged steps: mean ± 1.96·sd/√n (sd with n − 1), rates clipped to [0, 1], null when n < 2";
/// How ablation intervals are computed.
pub const ABLATE_INTERVAL: &str = "over repetitions: order statistics ⌊0.025·(R−1)⌋ and ⌈0.975·(R−1)⌉ of the per-repetition means (the central ≥ 95 % of repetitions)";

/// What the user asked for, recorded in `summary.json`.
#[derive(Debug, Clone)]
pub struct Inputs {
    /// `replay`, `sweep-alpha` or `ablate-noise`.
    pub command: &'static str,
    /// The merge policy.
    pub policy: Policy,
    /// SHA-256 of the final labels used (see `calib::eval::labels_sha256`).
    pub labels_sha256: String,
    /// Seed of the fold split and of the noise.
    pub seed: u64,
    /// Number of folds.
    pub folds: usize,
    /// Empty-set policy.
    pub on_empty: OnEmpty,
    /// The α or αs.
    pub alphas: Vec<f64>,
    /// `replay --by-category`.
    pub by_category: bool,
    /// Noise levels (ablation only).
    pub levels: Vec<f64>,
    /// Repetitions (ablation only).
    pub reps: u32,
    /// `--runs`: the runs whose steps were judged, `None` for every run.
    pub runs: Option<Vec<String>>,
    /// `--ecdf`: the fixed ECDF every step was judged with, `None` for the k-fold split.
    pub ecdf: Option<FixedEcdf>,
}

/// The fixed ECDF an evaluation judged with (`--ecdf FILE`), as recorded in its outputs.
#[derive(Debug, Clone, PartialEq)]
pub struct FixedEcdf {
    /// The file as given on the command line.
    pub file: String,
    /// SHA-256 (hex) of the file's bytes.
    pub sha256: String,
    /// Its pool size N.
    pub n: usize,
    /// The artifact's `source` (which policy, runs and labels built it).
    pub source: Value,
}

impl FixedEcdf {
    /// The run names the artifact's `source.runs` lists (none when it lists none).
    pub fn source_runs(&self) -> Vec<&str> {
        self.source
            .get("runs")
            .and_then(Value::as_array)
            .map(|a| a.iter().filter_map(Value::as_str).collect())
            .unwrap_or_default()
    }
}

/// The judged runs (those of `steps`) that the fixed ECDF's `source.runs` also names, sorted:
/// if they are the same runs, those steps' own labels built the ECDF that judges them, and the
/// figures are not held out. Empty without a fixed ECDF.
pub fn ecdf_overlap(inputs: &Inputs, steps: &[StepRecord]) -> Vec<String> {
    let Some(e) = &inputs.ecdf else {
        return Vec::new();
    };
    let source = e.source_runs();
    let mut v: Vec<String> = steps
        .iter()
        .map(|s| s.run.as_str())
        .filter(|r| source.contains(r))
        .map(String::from)
        .collect();
    v.sort();
    v.dedup();
    v
}

impl Inputs {
    /// The inputs of `command` over `steps` (the labels hash is computed here), with no
    /// `by_category`, levels or repetitions (set them after).
    pub fn new(
        command: &'static str,
        policy: Policy,
        steps: &[StepRecord],
        seed: u64,
        folds: usize,
        on_empty: OnEmpty,
        alphas: Vec<f64>,
    ) -> Inputs {
        Inputs {
            command,
            policy,
            labels_sha256: labels_sha256(steps, policy),
            seed,
            folds,
            on_empty,
            alphas,
            by_category: false,
            levels: Vec::new(),
            reps: 0,
            runs: None,
            ecdf: None,
        }
    }
}

/// The output folder's files, and the table printed on the terminal.
#[derive(Debug, Clone)]
pub struct Output {
    /// `(file name, bytes)`, in writing order.
    pub files: Vec<(String, Vec<u8>)>,
    /// The main markdown table (also in `report.md`).
    pub table: String,
    /// `summary.json` as a value (printed by `--json`).
    pub summary: Value,
}

impl Output {
    /// The bytes of one file.
    pub fn file(&self, name: &str) -> Option<&[u8]> {
        self.files
            .iter()
            .find(|(n, _)| n == name)
            .map(|(_, b)| b.as_slice())
    }

    /// Writes every file into `out`, which must not exist, all at once.
    pub fn write(&self, out: &Path) -> anyhow::Result<PathBuf> {
        if let Some(parent) = out.parent().filter(|p| !p.as_os_str().is_empty()) {
            std::fs::create_dir_all(parent)
                .with_context(|| format!("cannot create {}", parent.display()))?;
        }
        let dir = AtomicDir::create(out)?;
        for (name, bytes) in &self.files {
            let p = dir.join(name);
            std::fs::write(&p, bytes).with_context(|| format!("cannot write {}", p.display()))?;
        }
        dir.commit()
    }
}

fn on_empty_str(o: OnEmpty) -> &'static str {
    match o {
        OnEmpty::KeepAll => "keep-all",
        OnEmpty::Argmax => "argmax",
    }
}

/// A number as CSV / markdown text: the shortest representation that reads back exactly.
pub(super) fn num(x: f64) -> String {
    format!("{x}")
}

pub(super) fn opt(x: Option<f64>) -> String {
    x.map(num).unwrap_or_default()
}

fn inputs_json(i: &Inputs) -> Value {
    let fixed = i.ecdf.is_some();
    let mut v = json!({
        "policy": i.policy.as_str(),
        "labels_sha256": i.labels_sha256,
        "seed": if fixed { Value::Null } else { json!(i.seed) },
        "folds": if fixed { Value::Null } else { json!(i.folds) },
        "on_empty": on_empty_str(i.on_empty),
        "runs": i.runs,
        "judging": if fixed { "fixed-ecdf" } else { "k-fold" },
        "ecdf_sha256": i.ecdf.as_ref().map(|e| &e.sha256),
        "ecdf_file": i.ecdf.as_ref().map(|e| &e.file),
        "ecdf_source": i.ecdf.as_ref().map(|e| &e.source),
    });
    let m = v.as_object_mut().expect("object");
    match i.command {
        "replay" => {
            m.insert("alpha".into(), json!(i.alphas[0]));
            m.insert("by_category".into(), json!(i.by_category));
        }
        "sweep-alpha" => {
            m.insert("alphas".into(), json!(i.alphas));
        }
        _ => {
            m.insert("alpha".into(), json!(i.alphas[0]));
            m.insert("levels".into(), json!(i.levels));
            m.insert("reps".into(), json!(i.reps));
        }
    }
    v
}

fn counts_json(c: &DataCounts) -> Value {
    json!({
        "steps_total": c.steps_total,
        "steps_flagged": c.steps_flagged,
        "steps_unlabelled": c.steps_unlabelled,
        "steps_judged": c.steps_judged,
        "episodes": c.episodes,
        "labelled_frontiers": c.labelled,
        "bad": c.bad,
        "excluded_argmax": c.excluded_argmax,
        "pool_n": c.pool_n,
        "steps_logged": c.steps_logged,
    })
}

fn folds_json(p: &Prepared) -> Value {
    let folds: Vec<Value> = (0..p.folds())
        .map(|f| {
            let ids: Vec<&str> = p
                .episodes()
                .iter()
                .enumerate()
                .filter(|(e, _)| p.fold_of_episode(*e) == f)
                .map(|(_, id)| id.as_str())
                .collect();
            json!({"fold": f, "episodes": ids})
        })
        .collect();
    Value::Array(folds)
}

pub(super) fn header(
    command: &str,
    inputs: &Inputs,
    p: &Prepared,
) -> serde_json::Map<String, Value> {
    let mut m = serde_json::Map::new();
    m.insert("format".into(), json!("ptp-eval"));
    m.insert("version".into(), json!(1));
    m.insert("command".into(), json!(command));
    m.insert("tool".into(), json!(crate::provenance::tool_name()));
    m.insert("inputs".into(), inputs_json(inputs));
    m.insert("data".into(), counts_json(p.counts()));
    let folds = match inputs.ecdf {
        Some(_) => Value::Null,
        None => folds_json(p),
    };
    m.insert("folds".into(), folds);
    m
}

pub(super) fn json_bytes(v: &Value) -> anyhow::Result<Vec<u8>> {
    let mut b = serde_json::to_vec_pretty(v)?;
    b.push(b'\n');
    Ok(b)
}

pub(super) fn f3(x: Option<f64>) -> String {
    x.map(|v| format!("{v:.3}"))
        .unwrap_or_else(|| "–".to_string())
}

pub(super) fn cell(s: &Summary, m: Metric) -> String {
    let mean = f3(s.mean(m));
    match s.interval95(m) {
        Some((lo, hi)) => format!("{mean} [{lo:.3}, {hi:.3}]"),
        None => mean,
    }
}

pub(super) const TABLE_METRICS: [Metric; 6] = [
    Metric::KeptMean,
    Metric::ChosenBadRate,
    Metric::BadPrunedRate,
    Metric::GoodKeptRate,
    Metric::SameAsClosestRate,
    Metric::SameAsArgmaxRate,
];

pub(super) fn data_line(c: &DataCounts, inputs: &Inputs) -> String {
    let (judged, pool) = match &inputs.ecdf {
        None => (
            format!("in {} folds", inputs.folds),
            format!(
                "pool N = {} ({} argmax excluded)",
                c.pool_n, c.excluded_argmax
            ),
        ),
        Some(e) => (
            format!("with the fixed ECDF of N = {}", e.n),
            format!(
                "their own pool, not used to judge here: N = {} ({} argmax excluded)",
                c.pool_n, c.excluded_argmax
            ),
        ),
    };
    format!(
        "{} steps judged from {} episodes {judged} ({} flagged and {} unlabelled steps left out; {} with a logged choice); {} labelled frontiers, {} bad, {pool}.",
        c.steps_judged,
        c.episodes,
        c.steps_flagged,
        c.steps_unlabelled,
        c.steps_logged,
        c.labelled,
        c.bad,
    )
}

/// How the steps were judged, for a report's title: `5 folds, seed 1` or
/// `fixed ECDF 0123456789ab…` (the first 12 hex digits of its SHA-256).
pub(super) fn judging_title(inputs: &Inputs) -> String {
    match &inputs.ecdf {
        None => format!("{} folds, seed {}", inputs.folds, inputs.seed),
        Some(e) => format!("fixed ECDF {}…", &e.sha256[..12.min(e.sha256.len())]),
    }
}

/// The report's lines on which runs were judged and with which fixed ECDF, and a warning when
/// the ECDF names a judged run among its sources; empty when neither `--runs` nor `--ecdf`
/// was given.
pub(super) fn selection_lines(inputs: &Inputs, overlap: &[String]) -> String {
    let mut t = String::new();
    if let Some(runs) = &inputs.runs {
        t.push_str(&format!("Runs judged: {}.\n\n", runs.join(", ")));
    }
    if let Some(e) = &inputs.ecdf {
        let source = e.source_runs();
        let built = if source.is_empty() {
            "its `source` names no runs".to_string()
        } else {
            format!("built, by its `source`, from run(s) {}", source.join(", "))
        };
        t.push_str(&format!(
            "Every step judged with the fixed ECDF `{}` (N = {}, SHA-256 `{}`; {built}): no folds, no step held out of it.\n\n",
            e.file, e.n, e.sha256
        ));
    }
    if !overlap.is_empty() {
        t.push_str(&format!(
            "**Note**: the fixed ECDF's `source` names the judged run(s) {}: if they are these runs, their own labels built the ECDF that judges them, and these figures are not held out.\n\n",
            overlap.join(", ")
        ));
    }
    t
}

pub(super) fn metric_pos(m: Metric) -> usize {
    Metric::ALL.iter().position(|x| *x == m).expect("listed")
}

/// A stability, planner or validity figure as JSON: value, interval, count and how the
/// interval was computed.
pub(super) fn est_json(e: &Estimate) -> Value {
    let (lo, hi) = match e.interval {
        Some((lo, hi)) => (json!(lo), json!(hi)),
        None => (Value::Null, Value::Null),
    };
    json!({"value": e.value, "lo": lo, "hi": hi, "n": e.n, "interval": e.kind.as_str()})
}

/// A stability, planner or validity figure as a table cell: `value [lo, hi]`, `–` when undefined.
pub(super) fn est_cell(e: &Estimate, digits: usize) -> String {
    match (e.value, e.interval) {
        (None, _) => "–".into(),
        (Some(v), None) => format!("{v:.digits$}"),
        (Some(v), Some((lo, hi))) => format!("{v:.digits$} [{lo:.digits$}, {hi:.digits$}]"),
    }
}

/// The head of a markdown table: the fixed columns `lead` (e.g. `| category | ECDF |`) with
/// their separators `seps` (`|---|---|`), then one column per label, `align` its separator.
pub(super) fn md_head(
    lead: &str,
    seps: &str,
    labels: impl IntoIterator<Item = String>,
    align: &str,
) -> String {
    let labels: Vec<String> = labels.into_iter().collect();
    let mut t = String::from(lead);
    for l in &labels {
        t.push(' ');
        t.push_str(l);
        t.push_str(" |");
    }
    t.push('\n');
    t.push_str(seps);
    for _ in &labels {
        t.push_str(align);
    }
    t.push('\n');
    t
}
