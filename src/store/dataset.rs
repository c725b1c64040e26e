//! Everything the calibration needs from the store, as plain values: every step with its
//! frontiers' scores, distances, every annotator's label and any adjudication.
//!
//! Agreement, export and the offline evaluation all start from [`load`] and hand the result (plain
//! values of [`crate::calib::labelled`]) to the pure core, which never reaches back into the store.

use super::StoreError;
use super::sql_types::columns;
use crate::calib::labelled::{FrontierRecord, StepRecord};
use crate::calib::policy::Label;
use rusqlite::Connection;

struct Row {
    step_id: i64,
    run: String,
    episode_id: String,
    step: i64,
    category: Option<String>,
    frontier_id: i64,
    letter: String,
    score: f64,
    distance_m: Option<f64>,
    adjudication: Option<Label>,
    /// `name US label` pairs separated by RS (ASCII 31 / 30), ordered by annotator name.
    labels: Option<String>,
}

/// Loads every step, ordered by run, episode id and step number, in the caller's read
/// transaction (one snapshot: the flags and the labels are of the same moment).
///
/// One row per frontier, its labels folded into one string by SQLite, so the row count (the
/// cost that dominates here) is the number of frontiers, not of labels. It runs on one of the
/// engine's read connections on the blocking pool ([`super::Store::load_dataset`]): at 60,000
/// frontiers the rows take a few hundred milliseconds to decode, which must not happen on an
/// async worker of the web server (the calibration page's live figures call it per keystroke).
pub(super) fn load(c: &Connection) -> Result<Vec<StepRecord>, StoreError> {
    let flagged: std::collections::HashSet<i64> = c
        .prepare("SELECT DISTINCT step_id FROM flags WHERE resolved_at_ms IS NULL")?
        .query_map([], |r| r.get(0))?
        .collect::<rusqlite::Result<_>>()?;
    let mut stmt = c.prepare(
        "SELECT s.id AS step_id, r.name AS run, e.episode_id, s.step, e.category,
                f.id AS frontier_id, f.letter, f.score, f.distance_m, a.label AS adjudication,
                (SELECT group_concat(name || char(31) || label, char(30)) FROM
                    (SELECT an.name, l.label FROM labels l JOIN annotators an ON an.id = l.annotator_id
                     WHERE l.frontier_id = f.id ORDER BY an.name)) AS labels
         FROM steps s
         JOIN episodes e ON e.id = s.episode_id
         JOIN runs r ON r.id = e.run_id
         JOIN frontiers f ON f.step_id = s.id
         LEFT JOIN adjudications a ON a.frontier_id = f.id
         ORDER BY r.name, e.episode_id, s.step, f.position",
    )?;
    let rows = stmt.query_map(
        [],
        columns!(Row {
            step_id,
            run,
            episode_id,
            step,
            category,
            frontier_id,
            letter,
            score,
            distance_m,
            adjudication,
            labels
        }),
    )?;
    let mut steps: Vec<StepRecord> = Vec::new();
    for r in rows {
        let r = r?;
        if steps.last().map(|s| s.step_id) != Some(r.step_id) {
            steps.push(StepRecord {
                step_id: r.step_id,
                run: r.run,
                episode_id: r.episode_id,
                step: r.step,
                category: r.category,
                flagged: flagged.contains(&r.step_id),
                frontiers: Vec::new(),
            });
        }
        steps
            .last_mut()
            .expect("pushed")
            .frontiers
            .push(FrontierRecord {
                frontier_id: r.frontier_id,
                letter: r.letter,
                score: r.score,
                distance_m: r.distance_m,
                labels: parse_labels(r.frontier_id, r.labels.as_deref())?,
                adjudication: r.adjudication,
            });
    }
    Ok(steps)
}

fn parse_labels(
    frontier_id: i64,
    folded: Option<&str>,
) -> Result<Vec<(String, Label)>, StoreError> {
    let Some(folded) = folded else {
        return Ok(Vec::new());
    };
    folded
        .split('\u{1e}')
        .map(|pair| {
            let (name, label) = pair.split_once('\u{1f}').ok_or_else(|| {
                StoreError::corrupt(format!(
                    "labels: frontier {frontier_id}: malformed label list"
                ))
            })?;
            let label = Label::parse(label).ok_or_else(|| {
                StoreError::corrupt(format!(
                    "labels: frontier {frontier_id} has invalid label {label:?}"
                ))
            })?;
            Ok((name.to_string(), label))
        })
        .collect()
}
