//! The files of the offline evaluations (SPEC section 9): `results.csv`, `summary.json`,
//! `report.md` and the SVG plot, built as bytes from the core's results (no clock, no
//! randomness: the same inputs give the same bytes) and written into `--out` atomically.

use crate::atomic::AtomicDir;
use crate::calib::eval::{
    Ablation, DataCounts, LevelSummary, Metric, Prepared, Replay, Spread, Summary,
};
use crate::calib::holm::OnEmpty;
use crate::calib::policy::Policy;
use crate::csv_cell::text;
use anyhow::Context;
use serde_json::{Value, json};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

pub mod plot;

/// The metrics of `replay` and `sweep-alpha`, in column order (SPEC names first).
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

/// The metrics of `ablate-noise`, in column order (SPEC names first).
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
fn num(x: f64) -> String {
    format!("{x}")
}

fn opt(x: Option<f64>) -> String {
    x.map(num).unwrap_or_default()
}

fn inputs_json(i: &Inputs) -> Value {
    let mut v = json!({
        "policy": i.policy.as_str(),
        "labels_sha256": i.labels_sha256,
        "seed": i.seed,
        "folds": i.folds,
        "on_empty": on_empty_str(i.on_empty),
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

fn header(command: &str, inputs: &Inputs, p: &Prepared) -> serde_json::Map<String, Value> {
    let mut m = serde_json::Map::new();
    m.insert("format".into(), json!("ptp-eval"));
    m.insert("version".into(), json!(1));
    m.insert("command".into(), json!(command));
    m.insert("tool".into(), json!(crate::provenance::tool_name()));
    m.insert("inputs".into(), inputs_json(inputs));
    m.insert("data".into(), counts_json(p.counts()));
    m.insert("folds".into(), folds_json(p));
    m
}

fn metric_json(s: &Summary, m: Metric) -> Value {
    let (lo, hi) = match s.interval95(m) {
        Some((lo, hi)) => (json!(lo), json!(hi)),
        None => (Value::Null, Value::Null),
    };
    json!({"mean": s.mean(m), "lo": lo, "hi": hi, "n": s.stat(m).n()})
}

fn replay_json(p: &Prepared, r: &Replay) -> Value {
    let rows: Vec<Value> = p
        .row_names()
        .iter()
        .zip(&r.summaries)
        .zip(&r.pool_n)
        .map(|((name, s), pool_n)| {
            let metrics: serde_json::Map<String, Value> = REPLAY_METRICS
                .iter()
                .map(|m| (m.name().to_string(), metric_json(s, *m)))
                .collect();
            json!({
                "category": name, "pool_n": pool_n, "steps": s.steps,
                "skipped_steps": s.skipped, "no_choice_steps": s.no_choice, "metrics": metrics,
            })
        })
        .collect();
    json!({"alpha": r.settings.alpha.get(), "ecdf": r.mode.as_str(), "rows": rows})
}

fn spread_json(s: Option<&Spread>) -> Value {
    match s {
        Some(s) => json!({"mean": s.mean, "lo": s.lo, "hi": s.hi, "n": s.n}),
        None => json!({"mean": null, "lo": null, "hi": null, "n": 0}),
    }
}

fn level_json(p: &Prepared, l: &LevelSummary) -> Value {
    let rows: Vec<Value> = p
        .row_names()
        .iter()
        .zip(&l.rows)
        .map(|(name, row)| {
            let metrics: serde_json::Map<String, Value> = ABLATE_METRICS
                .iter()
                .map(|m| {
                    let i = Metric::ALL.iter().position(|x| x == m).expect("listed");
                    (m.name().to_string(), spread_json(row.metrics[i].as_ref()))
                })
                .collect();
            json!({"category": name, "steps": spread_json(Some(&row.steps)), "metrics": metrics})
        })
        .collect();
    json!({
        "level": l.level, "n_inverted": l.n_inverted,
        "pool_n": spread_json(Some(&l.pool_n)), "ks": spread_json(l.ks.as_ref()), "rows": rows,
    })
}

fn json_bytes(v: &Value) -> anyhow::Result<Vec<u8>> {
    let mut b = serde_json::to_vec_pretty(v)?;
    b.push(b'\n');
    Ok(b)
}

fn f3(x: Option<f64>) -> String {
    x.map(|v| format!("{v:.3}"))
        .unwrap_or_else(|| "–".to_string())
}

fn cell(s: &Summary, m: Metric) -> String {
    let mean = f3(s.mean(m));
    match s.interval95(m) {
        Some((lo, hi)) => format!("{mean} [{lo:.3}, {hi:.3}]"),
        None => mean,
    }
}

fn spread_cell(s: Option<&Spread>, digits: usize) -> String {
    match s {
        Some(s) => format!("{:.d$} [{:.d$}, {:.d$}]", s.mean, s.lo, s.hi, d = digits),
        None => "–".into(),
    }
}

const TABLE_METRICS: [Metric; 6] = [
    Metric::KeptMean,
    Metric::ChosenBadRate,
    Metric::BadPrunedRate,
    Metric::GoodKeptRate,
    Metric::SameAsClosestRate,
    Metric::SameAsArgmaxRate,
];

fn replay_csv(p: &Prepared, replays: &[Replay]) -> anyhow::Result<Vec<u8>> {
    let mut w = csv::Writer::from_writer(Vec::new());
    let mut head: Vec<String> = ["alpha", "category", "ecdf", "pool_n", "steps"]
        .iter()
        .map(|s| s.to_string())
        .collect();
    head.extend(REPLAY_METRICS.iter().map(|m| m.name().to_string()));
    head.extend(["skipped_steps".into(), "no_choice_steps".into()]);
    for m in REPLAY_METRICS {
        head.push(format!("{}_lo", m.name()));
        head.push(format!("{}_hi", m.name()));
    }
    w.write_record(&head)?;
    for r in replays {
        for ((name, s), pool_n) in p.row_names().iter().zip(&r.summaries).zip(&r.pool_n) {
            let mut rec = vec![
                num(r.settings.alpha.get()),
                text(name).into_owned(),
                r.mode.as_str().to_string(),
                pool_n.to_string(),
                s.steps.to_string(),
            ];
            rec.extend(REPLAY_METRICS.iter().map(|m| opt(s.mean(*m))));
            rec.extend([s.skipped.to_string(), s.no_choice.to_string()]);
            for m in REPLAY_METRICS {
                let iv = s.interval95(m);
                rec.push(opt(iv.map(|x| x.0)));
                rec.push(opt(iv.map(|x| x.1)));
            }
            w.write_record(&rec)?;
        }
    }
    Ok(w.into_inner()?)
}

fn steps_csv(
    p: &Prepared,
    steps: &[crate::calib::labelled::StepRecord],
    r: &Replay,
) -> anyhow::Result<Vec<u8>> {
    let mut w = csv::Writer::from_writer(Vec::new());
    w.write_record([
        "alpha",
        "ecdf",
        "run",
        "episode_id",
        "step",
        "category",
        "fold",
        "k",
        "kept",
        "fallback",
        "chosen",
        "chosen_bad",
        "bad_pruned",
        "good_kept",
        "closest",
        "argmax",
        "same_as_closest",
        "same_as_argmax",
    ])?;
    let letter = |si: usize, i: Option<usize>| {
        i.map(|i| text(&steps[si].frontiers[i].letter).into_owned())
            .unwrap_or_default()
    };
    let b = |x: bool| if x { "1" } else { "0" }.to_string();
    for j in &r.records {
        let s = &steps[j.step];
        w.write_record([
            num(r.settings.alpha.get()),
            r.mode.as_str().to_string(),
            text(&s.run).into_owned(),
            text(&s.episode_id).into_owned(),
            s.step.to_string(),
            text(&p.categories()[j.category]).into_owned(),
            j.pool.fold.to_string(),
            j.k.to_string(),
            j.kept.to_string(),
            b(j.fallback),
            letter(j.step, j.chosen),
            j.chosen_bad.map(b).unwrap_or_default(),
            opt(j.bad_pruned),
            opt(j.good_kept),
            letter(j.step, j.closest),
            letter(j.step, j.argmax),
            b(j.same_as_closest()),
            b(j.same_as_argmax()),
        ])?;
    }
    Ok(w.into_inner()?)
}

fn data_line(c: &DataCounts, folds: usize) -> String {
    format!(
        "{} steps judged from {} episodes in {folds} folds ({} flagged and {} unlabelled steps left out); {} labelled frontiers, {} bad, pool N = {} ({} argmax excluded).",
        c.steps_judged,
        c.episodes,
        c.steps_flagged,
        c.steps_unlabelled,
        c.labelled,
        c.bad,
        c.pool_n,
        c.excluded_argmax
    )
}

fn replay_table(p: &Prepared, replays: &[Replay], with_alpha: bool) -> String {
    let mut t = String::new();
    let first = if with_alpha {
        "| α | category "
    } else {
        "| category "
    };
    t.push_str(first);
    t.push_str("| ECDF | steps | skipped |");
    for m in TABLE_METRICS {
        let _ = write!(t, " {} |", m.label());
    }
    t.push('\n');
    t.push_str(if with_alpha { "|---:|---|" } else { "|---|" });
    t.push_str("---|---:|---:|");
    for _ in TABLE_METRICS {
        t.push_str("---|");
    }
    t.push('\n');
    let names = p.row_names();
    // Rows grouped by category so a by-category replay reads side by side.
    let rows: Vec<(usize, usize)> = if with_alpha {
        (0..replays.len()).map(|r| (r, 0)).collect()
    } else {
        (0..names.len())
            .flat_map(|c| (0..replays.len()).map(move |r| (r, c)))
            .collect()
    };
    for (ri, c) in rows {
        let r = &replays[ri];
        let s = &r.summaries[c];
        if with_alpha {
            let _ = write!(t, "| {} ", num(r.settings.alpha.get()));
        }
        let _ = write!(
            t,
            "| {} | {} | {} | {} |",
            names[c],
            r.mode.as_str(),
            s.steps,
            s.skipped
        );
        for m in TABLE_METRICS {
            let _ = write!(t, " {} |", cell(s, m));
        }
        t.push('\n');
    }
    t
}

const METRIC_NOTES: &str = "Metrics per judged step, averaged: **kept** frontiers kept; **chosen bad** the chosen frontier is labelled bad; **bad pruned** share of bad (s < 1) frontiers pruned; **good kept** share of not-bad frontiers kept; **= closest** / **= argmax** the choice equals the closest-frontier-only / VLM-argmax planner's. **skipped**: steps whose fold pool was empty.";

/// The files of `replay` (one or two replays: pooled, then by-category) or `sweep-alpha` (one
/// pooled replay per α).
pub fn replay_output(
    p: &Prepared,
    steps: &[crate::calib::labelled::StepRecord],
    inputs: &Inputs,
    replays: &[Replay],
) -> anyhow::Result<Output> {
    let sweep = inputs.command == "sweep-alpha";
    let mut summary = header(inputs.command, inputs, p);
    summary.insert("interval".into(), json!(REPLAY_INTERVAL));
    summary.insert(
        "results".into(),
        Value::Array(replays.iter().map(|r| replay_json(p, r)).collect()),
    );
    let summary = Value::Object(summary);
    let table = replay_table(p, replays, sweep);
    let mut md = String::new();
    if sweep {
        let _ = writeln!(
            md,
            "# α sweep (policy {}, {} folds, seed {})\n",
            inputs.policy.as_str(),
            inputs.folds,
            inputs.seed
        );
    } else {
        let _ = writeln!(
            md,
            "# Replay at α = {} (policy {}, {} folds, seed {})\n",
            num(inputs.alphas[0]),
            inputs.policy.as_str(),
            inputs.folds,
            inputs.seed
        );
    }
    let _ = writeln!(md, "{}\n", data_line(p.counts(), inputs.folds));
    let _ = writeln!(md, "Means with 95 % intervals ({REPLAY_INTERVAL}).\n");
    md.push_str(&table);
    if sweep {
        md.push_str("\n## Chosen bad rate by category\n\n| category |");
        for r in replays {
            let _ = write!(md, " α = {} |", num(r.settings.alpha.get()));
        }
        md.push_str("\n|---|");
        for _ in replays {
            md.push_str("---:|");
        }
        md.push('\n');
        for (c, name) in p.row_names().iter().enumerate() {
            let _ = write!(md, "| {name} |");
            for r in replays {
                let _ = write!(md, " {} |", f3(r.summaries[c].mean(Metric::ChosenBadRate)));
            }
            md.push('\n');
        }
    }
    let _ = writeln!(md, "\n{METRIC_NOTES}");
    let svg = if sweep {
        plot::sweep_svg(p, replays)?
    } else {
        plot::replay_svg(p, replays)?
    };
    let mut files = vec![("results.csv".to_string(), replay_csv(p, replays)?)];
    if !sweep {
        let mut b = Vec::new();
        for (i, r) in replays.iter().enumerate() {
            let one = steps_csv(p, steps, r)?;
            // One header for both ECDF modes.
            let skip = if i == 0 {
                0
            } else {
                one.iter().position(|c| *c == b'\n').map_or(0, |x| x + 1)
            };
            b.extend_from_slice(&one[skip..]);
        }
        files.push(("steps.csv".into(), b));
    }
    files.push(("summary.json".into(), json_bytes(&summary)?));
    files.push(("report.md".into(), md.into_bytes()));
    files.push((
        if sweep { "sweep.svg" } else { "replay.svg" }.into(),
        svg.into_bytes(),
    ));
    Ok(Output {
        files,
        table,
        summary,
    })
}

fn ablate_csv(p: &Prepared, a: &Ablation, levels: &[f64]) -> anyhow::Result<Vec<u8>> {
    let mut w = csv::Writer::from_writer(Vec::new());
    let mut head: Vec<String> = [
        "level",
        "rep",
        "category",
        "n_inverted",
        "pool_n",
        "ks",
        "steps",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    head.extend(ABLATE_METRICS.iter().map(|m| m.name().to_string()));
    head.extend(["skipped_steps".into(), "no_choice_steps".into()]);
    w.write_record(&head)?;
    let names = p.row_names();
    for r in &a.reps {
        for (name, s) in names.iter().zip(&r.summaries) {
            let mut rec = vec![
                num(levels[r.level]),
                r.rep.to_string(),
                text(name).into_owned(),
                r.n_inverted.to_string(),
                r.pool_n.to_string(),
                opt(r.ks),
                s.steps.to_string(),
            ];
            rec.extend(ABLATE_METRICS.iter().map(|m| opt(s.mean(*m))));
            rec.extend([s.skipped.to_string(), s.no_choice.to_string()]);
            w.write_record(&rec)?;
        }
    }
    Ok(w.into_inner()?)
}

fn metric_pos(m: Metric) -> usize {
    Metric::ALL.iter().position(|x| *x == m).expect("listed")
}

/// The files of `ablate-noise`.
pub fn ablation_output(p: &Prepared, inputs: &Inputs, a: &Ablation) -> anyhow::Result<Output> {
    let mut summary = header(inputs.command, inputs, p);
    summary.insert("interval".into(), json!(ABLATE_INTERVAL));
    summary.insert("clean_interval".into(), json!(REPLAY_INTERVAL));
    summary.insert("clean".into(), replay_json(p, &a.clean));
    summary.insert(
        "levels".into(),
        Value::Array(a.levels.iter().map(|l| level_json(p, l)).collect()),
    );
    let summary = Value::Object(summary);
    let cols = [
        Metric::KeptMean,
        Metric::ChosenBadRate,
        Metric::BadPrunedRate,
        Metric::GoodKeptRate,
        Metric::SameAsCleanRate,
    ];
    let mut table = String::from("| noise | inverted | pool N | KS |");
    for m in cols {
        let _ = write!(table, " {} |", m.label());
    }
    table.push_str("\n|---:|---:|---|---|");
    for _ in cols {
        table.push_str("---|");
    }
    table.push('\n');
    for l in &a.levels {
        let _ = write!(
            table,
            "| {} | {} | {} | {} |",
            num(l.level),
            l.n_inverted,
            spread_cell(Some(&l.pool_n), 1),
            spread_cell(l.ks.as_ref(), 4)
        );
        for m in cols {
            let _ = write!(
                table,
                " {} |",
                spread_cell(l.rows[0].metrics[metric_pos(m)].as_ref(), 3)
            );
        }
        table.push('\n');
    }
    let mut md = String::new();
    let _ = writeln!(
        md,
        "# Label-noise ablation at α = {} (policy {}, {} folds, {} repetitions, seed {})\n",
        num(inputs.alphas[0]),
        inputs.policy.as_str(),
        inputs.folds,
        inputs.reps,
        inputs.seed
    );
    let _ = writeln!(md, "{}\n", data_line(p.counts(), inputs.folds));
    let _ = writeln!(
        md,
        "Each repetition inverts round(X·n) of the n = {} labelled frontiers, rebuilds the pools from the noisy labels and judges against the clean labels. Means over repetitions with intervals {ABLATE_INTERVAL}. pool N and KS are for the pool over all labelled episodes.\n",
        p.counts().labelled
    );
    md.push_str(&table);
    md.push_str("\n## Chosen bad rate by category\n\n| category |");
    for l in &a.levels {
        let _ = write!(md, " noise {} |", num(l.level));
    }
    md.push_str("\n|---|");
    for _ in &a.levels {
        md.push_str("---|");
    }
    md.push('\n');
    for (c, name) in p.row_names().iter().enumerate() {
        let _ = write!(md, "| {name} |");
        for l in &a.levels {
            let _ = write!(
                md,
                " {} |",
                spread_cell(
                    l.rows[c].metrics[metric_pos(Metric::ChosenBadRate)].as_ref(),
                    3
                )
            );
        }
        md.push('\n');
    }
    md.push_str("\n## Clean replay (the reference)\n\n");
    md.push_str(&replay_table(p, std::slice::from_ref(&a.clean), false));
    let _ = writeln!(
        md,
        "\n{METRIC_NOTES} **= clean**: the choice equals the clean-label replay's."
    );
    let files = vec![
        ("results.csv".to_string(), ablate_csv(p, a, &inputs.levels)?),
        ("summary.json".into(), json_bytes(&summary)?),
        ("report.md".into(), md.into_bytes()),
        ("ablate.svg".into(), plot::ablate_svg(a)?.into_bytes()),
    ];
    Ok(Output {
        files,
        table,
        summary,
    })
}
