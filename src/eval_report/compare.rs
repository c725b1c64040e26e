//! The files of `compare-runs`: `results.csv` (one row per run × category), `episodes.csv`
//! (one row per run × episode), `summary.json`, `report.md` and `coverage.svg`, built as bytes
//! from the core's [`Comparison`] (no clock: the same inputs and seed give the same bytes).
//! Docs: `docs/src/formats/compare-runs.md`.

use super::{Output, json_bytes, opt, plot};
use crate::calib::closed_loop::{CategoryRow, Comparison, Estimate, Figure, PairedFigure};
use crate::csv_cell::text;
use serde_json::{Value, json};
use std::fmt::Write as _;

/// How the intervals are computed (written into `summary.json` and `report.md`).
pub const INTERVAL: &str = "95 % percentile bootstrap over episodes: R resamples of the run's (or category's) episodes with replacement, each figure recomputed per resample (pooled figures as pooled sums); the order statistics ⌊0.025·(R−1)⌋ and ⌈0.975·(R−1)⌉ of the resamples where the figure is defined";

/// The sentence on the paper's other Table 1 columns.
pub const NOT_COMPUTED: &str = "SPL and LLM-Match, the paper's other Table 1 columns, need the benchmark's judge (the ground-truth shortest path to the answer's view and an LLM grading the answer against the reference) and are not computed from logs.";

/// What the report says about a compared run folder besides its figures.
#[derive(Debug, Clone)]
pub struct RunInfo {
    /// The folder as given on the command line.
    pub folder: String,
    /// `run.json`'s `source`.
    pub source: Option<String>,
    /// `run.json`'s `dataset`.
    pub dataset: Option<String>,
}

fn est_json(e: &Estimate) -> Value {
    let (lo, hi) = match e.interval {
        Some((lo, hi)) => (json!(lo), json!(hi)),
        None => (Value::Null, Value::Null),
    };
    json!({"value": e.value, "lo": lo, "hi": hi})
}

fn row_json(r: &CategoryRow) -> Value {
    let figures: serde_json::Map<String, Value> = Figure::ALL
        .iter()
        .map(|f| (f.name().to_string(), est_json(&r.get(*f))))
        .collect();
    json!({"category": r.category, "episodes": r.episodes, "figures": figures})
}

fn paired_json(p: &PairedFigure) -> Value {
    let (lo, hi) = match p.interval {
        Some((lo, hi)) => (json!(lo), json!(hi)),
        None => (Value::Null, Value::Null),
    };
    let mut v = json!({"mean": p.mean, "lo": lo, "hi": hi, "n": p.n});
    if p.units_differ {
        v["note"] = json!("the two runs' coverage units differ; no difference is taken");
    }
    v
}

fn summary(c: &Comparison, infos: &[RunInfo]) -> Value {
    let inputs: Vec<Value> = c
        .runs
        .iter()
        .zip(infos)
        .map(|(r, i)| {
            json!({"name": r.name, "folder": i.folder, "source": i.source, "dataset": i.dataset})
        })
        .collect();
    let runs: Vec<Value> = c
        .runs
        .iter()
        .map(|r| {
            let gaps: Vec<Value> = r
                .gaps
                .iter()
                .map(|g| json!({"gap": g.as_str(), "why": g.sentence()}))
                .collect();
            json!({
                "name": r.name,
                "episodes": r.episodes.len(),
                "coverage_unit": r.unit.as_str(),
                "path_gaps": gaps,
                "rows": r.rows.iter().map(row_json).collect::<Vec<_>>(),
                "mean_coverage": r.mean_curve,
            })
        })
        .collect();
    let paired: Vec<Value> = c
        .paired
        .iter()
        .map(|p| {
            let mut m = serde_json::Map::new();
            m.insert("run".into(), json!(p.run));
            m.insert("baseline".into(), json!(p.baseline));
            m.insert("episodes".into(), json!(p.episodes));
            for (f, pf) in &p.figures {
                m.insert(f.episode_name().into(), paired_json(pf));
            }
            Value::Object(m)
        })
        .collect();
    json!({
        "format": "ptp-compare",
        "version": 1,
        "command": "compare-runs",
        "tool": crate::provenance::tool_name(),
        "inputs": {
            "runs": inputs,
            "budget": c.budget,
            "budget_default": c.budget_default,
            "reps": c.reps,
            "seed": c.seed,
        },
        "interval": INTERVAL,
        "not_computed": NOT_COMPUTED,
        "runs": runs,
        "paired": paired,
    })
}

fn results_csv(c: &Comparison) -> anyhow::Result<Vec<u8>> {
    let mut w = csv::Writer::from_writer(Vec::new());
    let mut head: Vec<String> = vec!["run".into(), "category".into(), "episodes".into()];
    head.extend(Figure::ALL.iter().map(|f| f.name().to_string()));
    for f in Figure::ALL {
        head.push(format!("{}_lo", f.name()));
        head.push(format!("{}_hi", f.name()));
    }
    w.write_record(&head)?;
    for r in &c.runs {
        for row in &r.rows {
            let mut rec = vec![
                text(&r.name).into_owned(),
                text(&row.category).into_owned(),
                row.episodes.to_string(),
            ];
            rec.extend(Figure::ALL.iter().map(|f| opt(row.get(*f).value)));
            for f in Figure::ALL {
                let iv = row.get(f).interval;
                rec.push(opt(iv.map(|x| x.0)));
                rec.push(opt(iv.map(|x| x.1)));
            }
            w.write_record(&rec)?;
        }
    }
    Ok(w.into_inner()?)
}

fn episodes_csv(c: &Comparison) -> anyhow::Result<Vec<u8>> {
    let mut w = csv::Writer::from_writer(Vec::new());
    let mut head: Vec<&str> = vec!["run", "episode_id", "category"];
    head.extend(Figure::ALL.iter().map(|f| f.episode_name()));
    w.write_record(&head)?;
    for r in &c.runs {
        for e in &r.episodes {
            let mut rec = vec![
                text(&r.name).into_owned(),
                text(&e.figures.episode_id).into_owned(),
                text(&e.figures.category).into_owned(),
            ];
            for f in Figure::ALL {
                rec.push(match f {
                    Figure::Steps => e.figures.steps.to_string(),
                    Figure::AnsweredRate => match e.figures.answered {
                        Some(true) => "1".into(),
                        Some(false) => "0".into(),
                        None => String::new(),
                    },
                    other => opt(e.value(other)),
                });
            }
            w.write_record(&rec)?;
        }
    }
    Ok(w.into_inner()?)
}

/// A markdown table cell's text: `|` escaped, line breaks as spaces.
fn md(s: &str) -> String {
    s.replace('|', "\\|").replace(['\n', '\r'], " ")
}

fn cell(e: &Estimate) -> String {
    match (e.value, e.interval) {
        (None, _) => "–".into(),
        (Some(v), None) => format!("{v:.3}"),
        (Some(v), Some((lo, hi))) => format!("{v:.3} [{lo:.3}, {hi:.3}]"),
    }
}

fn paired_cell(p: &PairedFigure) -> String {
    match (p.mean, p.interval) {
        (None, _) if p.units_differ => "– (units differ)".into(),
        (None, _) => "–".into(),
        (Some(v), None) => format!("{v:+.3}"),
        (Some(v), Some((lo, hi))) => format!("{v:+.3} [{lo:+.3}, {hi:+.3}]"),
    }
}

fn figures_head(lead: &str, seps: &str) -> String {
    let mut t = String::from(lead);
    for f in Figure::ALL {
        let _ = write!(t, " {} |", f.label());
    }
    t.push('\n');
    t.push_str(seps);
    for _ in Figure::ALL {
        t.push_str("---|");
    }
    t.push('\n');
    t
}

/// Table 1 (the overall row of every run): also what the terminal shows.
fn table(c: &Comparison) -> String {
    let mut t = figures_head("| run | episodes |", "|---|---:|");
    for r in &c.runs {
        let row = &r.rows[0];
        let _ = write!(t, "| {} | {} |", md(&r.name), row.episodes);
        for f in Figure::ALL {
            let _ = write!(t, " {} |", cell(&row.get(f)));
        }
        t.push('\n');
    }
    t
}

fn paired_table(c: &Comparison) -> String {
    let mut t = String::from("| run − baseline | shared episodes |");
    for f in Figure::PAIRED {
        let _ = write!(t, " {} |", f.label());
    }
    t.push_str("\n|---|---:|");
    for _ in Figure::PAIRED {
        t.push_str("---|");
    }
    t.push('\n');
    for p in &c.paired {
        let _ = write!(
            t,
            "| {} − {} | {} |",
            md(&p.run),
            md(&p.baseline),
            p.episodes
        );
        for (_, pf) in &p.figures {
            let _ = write!(t, " {} |", paired_cell(pf));
        }
        t.push('\n');
    }
    t
}

fn report(c: &Comparison, infos: &[RunInfo], table1: &str) -> String {
    let mut r = String::from("# Runs compared, closed loop\n\n");
    let _ = writeln!(
        r,
        "{} run{} compared; the first, {}, is the baseline of the paired differences. Coverage budget B = {} steps{}. Intervals: {INTERVAL} (R = {}, seed {}).\n",
        c.runs.len(),
        if c.runs.len() == 1 { "" } else { "s" },
        md(&c.runs[0].name),
        c.budget,
        if c.budget_default {
            " (the largest step count of any episode of any run)"
        } else {
            " (--budget)"
        },
        c.reps,
        c.seed
    );
    r.push_str("| run | folder | source | episodes | coverage unit |\n|---|---|---|---:|---|\n");
    for (run, i) in c.runs.iter().zip(infos) {
        let _ = writeln!(
            r,
            "| {} | `{}` | {} | {} | {} |",
            md(&run.name),
            md(&i.folder),
            md(i.source.as_deref().unwrap_or("–")),
            run.episodes.len(),
            run.unit.label()
        );
    }
    r.push_str("\n## Table 1: the path the agent walked\n\n");
    r.push_str(table1);
    r.push('\n');
    r.push_str(
        "Curvature is the mean turning angle between successive non-zero moves of the logged agent, pooled over the run's episodes (lower is steadier); coverage AUC the mean over episodes of (1/B) Σ c(t); switch and A → B → A rates are pooled over the pairs and triples of consecutive logged choices whose first choice has a match in the next step; answered is the share of episodes whose last step logs `chosen: null`.\n\n",
    );
    r.push_str(NOT_COMPUTED);
    r.push('\n');
    let gaps: Vec<String> = c
        .runs
        .iter()
        .flat_map(|run| {
            run.gaps
                .iter()
                .map(move |g| format!("- {}: {}.", md(&run.name), g.sentence()))
        })
        .collect();
    if !gaps.is_empty() {
        r.push_str("\n## Runs without a usable path\n\n");
        for g in gaps {
            r.push_str(&g);
            r.push('\n');
        }
    }
    if !c.paired.is_empty() {
        r.push_str("\n## Paired differences against the baseline\n\n");
        r.push_str(
            "Over the episodes both runs have (same `episode_id`), the mean of (run − baseline) per episode, where both values are defined.\n\n",
        );
        r.push_str(&paired_table(c));
    }
    r.push_str("\n## By category\n\n");
    let mut t = figures_head("| run | category | episodes |", "|---|---|---:|");
    for run in &c.runs {
        for row in &run.rows {
            let _ = write!(
                t,
                "| {} | {} | {} |",
                md(&run.name),
                md(&row.category),
                row.episodes
            );
            for f in Figure::ALL {
                let _ = write!(t, " {} |", cell(&row.get(f)));
            }
            t.push('\n');
        }
    }
    r.push_str(&t);
    r
}

/// Every file of `compare-runs`, and the table printed on the terminal. `infos` go with
/// `c.runs`, in order.
pub fn compare_output(c: &Comparison, infos: &[RunInfo]) -> anyhow::Result<Output> {
    anyhow::ensure!(c.runs.len() == infos.len(), "one RunInfo per run");
    let table1 = table(c);
    let summary = summary(c, infos);
    let mut terminal = table1.clone();
    if !c.paired.is_empty() {
        terminal.push('\n');
        terminal.push_str(&paired_table(c));
    }
    for run in &c.runs {
        for g in &run.gaps {
            let _ = writeln!(terminal, "note: {}: {}", run.name, g.sentence());
        }
    }
    let files = vec![
        ("results.csv".to_string(), results_csv(c)?),
        ("episodes.csv".to_string(), episodes_csv(c)?),
        ("summary.json".to_string(), json_bytes(&summary)?),
        (
            "report.md".to_string(),
            report(c, infos, &table1).into_bytes(),
        ),
        (
            "coverage.svg".to_string(),
            plot::coverage_svg(c)?.into_bytes(),
        ),
    ];
    Ok(Output {
        files,
        table: terminal,
        summary,
    })
}
