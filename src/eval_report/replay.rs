//! The files of `replay` and `sweep-alpha`: `results.csv` (the metrics and every stability, planner
//! and validity figure), `steps.csv` (replay), `summary.json`, `report.md` (the metrics table,
//! the planners table and the validity table) and the plots.

use super::{
    Inputs, Output, REPLAY_INTERVAL, REPLAY_METRICS, TABLE_METRICS, cell, data_line, ecdf_overlap,
    est_cell, est_json, f3, header, json_bytes, judging_title, md_head, num, opt, plot,
    selection_lines,
};
use crate::calib::eval::figures::VALIDITY;
use crate::calib::eval::{
    EcdfMode, EvalFigures, Figure, IntervalKind, Metric, Planner, PlannerMetric, Prepared, Replay,
    Summary,
};
use crate::calib::labelled::StepRecord;
use crate::csv_cell::text;
use serde_json::{Value, json};
use std::fmt::Write as _;

/// How the figures' intervals are computed (written into `summary.json` and `report.md`).
pub const FIGURE_INTERVALS: &str = "means over steps (chosen bad, distance, turn, false keep, single kept): the normal approximation above; rates over pairs, triples or p-values (switch, oscillation, bad p ≤ α): Wilson score 95 %; bad_p_ks and auroc: none (compare bad_p_ks with bad_p_dkw95, the 95 % DKW half-width for its n)";

fn metric_json(s: &Summary, m: Metric) -> Value {
    let (lo, hi) = match s.interval95(m) {
        Some((lo, hi)) => (json!(lo), json!(hi)),
        None => (Value::Null, Value::Null),
    };
    json!({"mean": s.mean(m), "lo": lo, "hi": hi, "n": s.stat(m).n()})
}

fn figures_json(f: &EvalFigures) -> Value {
    let mut m: serde_json::Map<String, Value> = Figure::all()
        .into_iter()
        .map(|fig| (fig.name(), est_json(&f.get(fig))))
        .collect();
    m.insert("bad_p_dkw95".into(), json!(f.bad_p_dkw95()));
    Value::Object(m)
}

/// `summary.json`'s entry of one replay.
pub(super) fn replay_json(p: &Prepared, r: &Replay) -> Value {
    let rows: Vec<Value> = p
        .row_names()
        .iter()
        .zip(&r.summaries)
        .zip(&r.figures)
        .zip(&r.pool_n)
        .map(|(((name, s), f), pool_n)| {
            let metrics: serde_json::Map<String, Value> = REPLAY_METRICS
                .iter()
                .map(|m| (m.name().to_string(), metric_json(s, *m)))
                .collect();
            json!({
                "category": name, "pool_n": pool_n, "steps": s.steps,
                "skipped_steps": s.skipped, "no_choice_steps": s.no_choice, "metrics": metrics,
                "figures": figures_json(f),
            })
        })
        .collect();
    json!({"alpha": r.settings.alpha.get(), "ecdf": r.mode.as_str(), "rows": rows})
}

fn replay_csv(p: &Prepared, replays: &[Replay]) -> anyhow::Result<Vec<u8>> {
    let figures = Figure::all();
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
    head.extend(figures.iter().map(|f| f.name()));
    head.extend(["bad_p_dkw95".to_string()]);
    for f in &figures {
        if f.interval_kind() != IntervalKind::None {
            head.push(format!("{}_lo", f.name()));
            head.push(format!("{}_hi", f.name()));
        }
        head.push(format!("{}_n", f.name()));
    }
    w.write_record(&head)?;
    for r in replays {
        let rows = p.row_names();
        for (((name, s), fig), pool_n) in
            rows.iter().zip(&r.summaries).zip(&r.figures).zip(&r.pool_n)
        {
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
            rec.extend(figures.iter().map(|f| opt(fig.value(*f))));
            rec.push(opt(fig.bad_p_dkw95()));
            for f in &figures {
                let e = fig.get(*f);
                if f.interval_kind() != IntervalKind::None {
                    rec.push(opt(e.interval.map(|x| x.0)));
                    rec.push(opt(e.interval.map(|x| x.1)));
                }
                rec.push(e.n.to_string());
            }
            w.write_record(&rec)?;
        }
    }
    Ok(w.into_inner()?)
}

fn steps_csv(p: &Prepared, steps: &[StepRecord], r: &Replay) -> anyhow::Result<Vec<u8>> {
    let mut w = csv::Writer::from_writer(Vec::new());
    let mut head: Vec<String> = [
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
        "chosen_logged",
        "logged",
        "false_keep",
        "largest_confidence",
        "logged_path_turn_deg",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    for pl in Planner::ALL {
        for what in ["switch", "oscillation", "turn_deg"] {
            head.push(format!("{}_{what}", pl.name()));
        }
    }
    w.write_record(&head)?;
    let letter = |si: usize, i: Option<usize>| {
        i.map(|i| text(&steps[si].frontiers[i].letter).into_owned())
            .unwrap_or_default()
    };
    let b = |x: bool| if x { "1" } else { "0" }.to_string();
    for j in &r.records {
        let s = &steps[j.step];
        let mut rec = vec![
            num(r.settings.alpha.get()),
            r.mode.as_str().to_string(),
            text(&s.run).into_owned(),
            text(&s.episode_id).into_owned(),
            s.step.to_string(),
            text(&p.categories()[j.category]).into_owned(),
            match r.mode {
                EcdfMode::Fixed => String::new(),
                _ => j.pool.fold.to_string(),
            },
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
            b(j.logged.is_some()),
            letter(j.step, j.logged.flatten()),
            b(j.false_keep),
            num(j.largest_confidence),
            opt(j.path_turn_deg),
        ];
        for ps in &j.planners {
            rec.push(ps.switch.map(b).unwrap_or_default());
            rec.push(ps.oscillation.map(b).unwrap_or_default());
            rec.push(opt(ps.turn_deg));
        }
        w.write_record(&rec)?;
    }
    Ok(w.into_inner()?)
}

/// The per-step metrics table (one row per replay × category, or with `with_alpha` one row
/// per α for `all`).
pub(super) fn replay_table(p: &Prepared, replays: &[Replay], with_alpha: bool) -> String {
    let (lead, seps) = if with_alpha {
        (
            "| α | category | ECDF | steps | skipped |",
            "|---:|---|---|---:|---:|",
        )
    } else {
        (
            "| category | ECDF | steps | skipped |",
            "|---|---|---:|---:|",
        )
    };
    let labels = TABLE_METRICS.iter().map(|m| m.label().to_string());
    let mut t = md_head(lead, seps, labels, "---|");
    let names = p.row_names();
    for (ri, c) in row_order(replays.len(), names.len(), with_alpha) {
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

/// `(replay, row)` pairs in table order: grouped by category so a by-category replay reads
/// side by side; for a sweep, `all` at each α.
fn row_order(replays: usize, rows: usize, with_alpha: bool) -> Vec<(usize, usize)> {
    if with_alpha {
        (0..replays).map(|r| (r, 0)).collect()
    } else {
        (0..rows)
            .flat_map(|c| (0..replays).map(move |r| (r, c)))
            .collect()
    }
}

/// A figure's cell: the value with its interval, and the count for rates over pairs, triples
/// or p-values.
fn fig_cell(f: &EvalFigures, fig: Figure) -> String {
    let e = f.get(fig);
    let mut s = est_cell(&e, 3);
    if e.kind == IntervalKind::Wilson && e.value.is_some() {
        let _ = write!(s, " ({})", e.n);
    }
    s
}

/// The planners table: per replay and category, the four planners' figures.
fn planners_table(p: &Prepared, replays: &[Replay], only_all: bool) -> String {
    let labels = PlannerMetric::ALL.iter().map(|m| m.label().to_string());
    let mut t = md_head(
        "| category | ECDF | planner |",
        "|---|---|---|",
        labels,
        "---|",
    );
    let names = p.row_names();
    let rows = if only_all { 1 } else { names.len() };
    for (ri, c) in row_order(replays.len(), rows, false) {
        let r = &replays[ri];
        for pl in Planner::ALL {
            let _ = write!(t, "| {} | {} | {} |", names[c], r.mode.as_str(), pl.name());
            for m in PlannerMetric::ALL {
                let _ = write!(t, " {} |", fig_cell(&r.figures[c], Figure::Planner(pl, m)));
            }
            t.push('\n');
        }
    }
    t
}

/// The validity table: per replay and category, the validity, separation and collapse figures,
/// with α beside `bad p ≤ α`.
fn validity_table(p: &Prepared, replays: &[Replay], only_all: bool) -> String {
    let mut t = md_head(
        "| category | ECDF | bad p KS (n; DKW 95 %) | α |",
        "|---|---|---|---:|",
        VALIDITY[1..].iter().map(|f| f.label()),
        "---|",
    );
    let names = p.row_names();
    let rows = if only_all { 1 } else { names.len() };
    for (ri, c) in row_order(replays.len(), rows, false) {
        let r = &replays[ri];
        let f = &r.figures[c];
        let ks = match (f.value(Figure::BadPKs), f.bad_p_dkw95()) {
            (Some(ks), Some(dkw)) => format!("{ks:.3} ({}; {dkw:.3})", f.bad_p_values().len()),
            _ => "–".into(),
        };
        let _ = write!(
            t,
            "| {} | {} | {ks} | {} |",
            names[c],
            r.mode.as_str(),
            num(r.settings.alpha.get())
        );
        for fig in &VALIDITY[1..] {
            let _ = write!(t, " {} |", fig_cell(f, *fig));
        }
        t.push('\n');
    }
    t
}

/// The sweep's stability and validity against α (`all`), the figures a lab reads to see
/// whether its α means what it thinks.
fn sweep_table(replays: &[Replay]) -> String {
    let cols = [
        Figure::BadPLeAlpha,
        Figure::FalseKeepRate,
        Figure::SingleKeptRate,
        Figure::Planner(Planner::Ptp, PlannerMetric::ChosenBadRate),
        Figure::Planner(Planner::Ptp, PlannerMetric::SwitchRate),
        Figure::Planner(Planner::Ptp, PlannerMetric::OscillationRate),
        Figure::Planner(Planner::Ptp, PlannerMetric::TurnDegMean),
        Figure::Planner(Planner::Ptp, PlannerMetric::ChosenDistanceM),
    ];
    let mut t = md_head("| α |", "|---:|", cols.iter().map(|f| f.label()), "---|");
    for r in replays {
        let _ = write!(t, "| {} |", num(r.settings.alpha.get()));
        for f in cols {
            let _ = write!(t, " {} |", fig_cell(&r.figures[0], f));
        }
        t.push('\n');
    }
    t
}

/// The reference planners of a sweep (they do not depend on α): closest, argmax, logged.
fn reference_table(r: &Replay) -> String {
    let labels = PlannerMetric::ALL.iter().map(|m| m.label().to_string());
    let mut t = md_head("| planner |", "|---|", labels, "---|");
    for pl in &Planner::ALL[1..] {
        let _ = write!(t, "| {} |", pl.name());
        for m in PlannerMetric::ALL {
            let _ = write!(t, " {} |", fig_cell(&r.figures[0], Figure::Planner(*pl, m)));
        }
        t.push('\n');
    }
    t
}

pub(super) const METRIC_NOTES: &str = "Metrics per judged step, averaged: **kept** frontiers kept; **chosen bad** the chosen frontier is labelled bad; **bad pruned** share of bad (s < 1) frontiers pruned; **good kept** share of not-bad frontiers kept; **= closest** / **= argmax** the choice equals the closest-frontier-only / VLM-argmax planner's. **skipped**: steps whose fold pool was empty.";

const PLANNER_NOTES: &str = "Open loop: every planner is judged at the logged agent positions, so these figures say what each planner would have chosen there, not where it would have gone next. **ptp** the method at α (closest kept frontier); **closest** every frontier kept, smallest distance; **argmax** the VLM's favourite among reachable frontiers; **logged** the run's own `chosen` (empty when the run logs none). **chosen bad** share of steps whose choice is labelled bad; **distance** mean distance of the choice; **switch** share of consecutive step pairs (same episode, adjacent in the logged order, both judged) where the choice is not the frontier matching the previous choice (matched by `key`, else by the same image); **oscillation** share of consecutive triples going A → B → A; **turn** mean angle between the last logged move and the direction to the choice. (n) pairs or triples.";

const VALIDITY_NOTES: &str = "**bad p KS** Kolmogorov–Smirnov statistic of the held-out p-values of labelled-bad frontiers (s < 1) against Uniform(0, 1), with their count and the 95 % DKW half-width: a KS above it is evidence that the p-values are not valid; **bad p ≤ α** share of those p-values at or below α (about α when valid; (n) p-values); **false keep** share of judged steps keeping at least one bad frontier with s < 1; **AUROC** probability that a not-bad frontier scores above a bad one (s < 1, ties one half); **single kept** share of judged steps keeping exactly one frontier, overall and by the step's largest confidence c.";

/// The files of `replay` (one or two replays: pooled, then by-category) or `sweep-alpha` (one
/// pooled replay per α).
pub fn replay_output(
    p: &Prepared,
    steps: &[StepRecord],
    inputs: &Inputs,
    replays: &[Replay],
) -> anyhow::Result<Output> {
    let sweep = inputs.command == "sweep-alpha";
    let mut summary = header(inputs.command, inputs, p);
    summary.insert("interval".into(), json!(REPLAY_INTERVAL));
    summary.insert("figure_intervals".into(), json!(FIGURE_INTERVALS));
    summary.insert(
        "results".into(),
        Value::Array(replays.iter().map(|r| replay_json(p, r)).collect()),
    );
    let summary = Value::Object(summary);
    let mut table = replay_table(p, replays, sweep);
    let mut md = String::new();
    if sweep {
        let _ = writeln!(
            md,
            "# α sweep (policy {}, {})\n",
            inputs.policy.as_str(),
            judging_title(inputs)
        );
    } else {
        let _ = writeln!(
            md,
            "# Replay at α = {} (policy {}, {})\n",
            num(inputs.alphas[0]),
            inputs.policy.as_str(),
            judging_title(inputs)
        );
    }
    md.push_str(&selection_lines(inputs, &ecdf_overlap(inputs, steps)));
    let _ = writeln!(md, "{}\n", data_line(p.counts(), inputs));
    let _ = writeln!(md, "Means with 95 % intervals ({REPLAY_INTERVAL}).\n");
    md.push_str(&table);
    let _ = writeln!(md, "\n{METRIC_NOTES}");
    if sweep {
        let st = sweep_table(replays);
        let _ = writeln!(
            md,
            "\n## Validity and stability against α (all categories)\n\n{st}"
        );
        table.push('\n');
        table.push_str(&st);
        let f = &replays[0].figures[0];
        let _ = writeln!(
            md,
            "The held-out bad p-values do not depend on α: KS against the uniform {} over {} p-values (95 % DKW half-width {}); AUROC {}.\n",
            f3(f.value(Figure::BadPKs)),
            f.bad_p_values().len(),
            f3(f.bad_p_dkw95()),
            f3(f.value(Figure::Auroc))
        );
        let _ = writeln!(
            md,
            "## Reference planners (independent of α, all categories)\n\n{}",
            reference_table(&replays[0])
        );
        md.push_str("## Chosen bad rate by category\n\n");
        md.push_str(&md_head(
            "| category |",
            "|---|",
            replays
                .iter()
                .map(|r| format!("α = {}", num(r.settings.alpha.get()))),
            "---:|",
        ));
        for (c, name) in p.row_names().iter().enumerate() {
            let _ = write!(md, "| {name} |");
            for r in replays {
                let _ = write!(md, " {} |", f3(r.summaries[c].mean(Metric::ChosenBadRate)));
            }
            md.push('\n');
        }
    } else {
        let _ = writeln!(
            md,
            "\n## Planners (open loop)\n\n{}",
            planners_table(p, replays, false)
        );
        let _ = writeln!(
            md,
            "Logged path: mean turn {} between consecutive logged moves ({} steps).\n",
            est_cell(&replays[0].figures[0].get(Figure::LoggedPathTurnDegMean), 1),
            replays[0].figures[0].get(Figure::LoggedPathTurnDegMean).n
        );
        let _ = writeln!(
            md,
            "## Validity of the p-values\n\n{}",
            validity_table(p, replays, false)
        );
        let _ = write!(
            table,
            "\n{}\n{}",
            planners_table(p, replays, true),
            validity_table(p, replays, true)
        );
    }
    let _ = writeln!(
        md,
        "\n{PLANNER_NOTES}\n\n{VALIDITY_NOTES}\n\nIntervals of these figures: {FIGURE_INTERVALS}."
    );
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
    if sweep {
        files.push((
            "sweep.svg".into(),
            plot::sweep_svg(p, replays)?.into_bytes(),
        ));
    } else {
        files.push((
            "replay.svg".into(),
            plot::replay_svg(p, replays)?.into_bytes(),
        ));
        files.push((
            "planners.svg".into(),
            plot::planners_svg(p, replays)?.into_bytes(),
        ));
    }
    files.push((
        "validity.svg".into(),
        plot::validity_svg(replays, sweep)?.into_bytes(),
    ));
    Ok(Output {
        files,
        table,
        summary,
    })
}
