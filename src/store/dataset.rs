//! Everything the calibration needs from the store, as plain values: every step with its
//! frontiers' scores, distances, every annotator's label and any adjudication; for the offline
//! evaluation also each step's trace (agent cell, logged choice, frontier cells, image hashes,
//! keys, logged confidences).
//!
//! Agreement, export and the offline evaluation all start from [`load`] (or
//! [`load_with_traces`]) and hand the result (plain values of [`crate::calib::labelled`] and
//! [`crate::calib::eval::trace`]) to the pure core, which never reaches back into the store.

use crate::calib::eval::trace::{FrontierTrace, LoggedChoice, StepTrace};
use crate::calib::labelled::{FrontierRecord, StepRecord};
use crate::calib::policy::Label;
use sqlx::SqlitePool;

#[derive(sqlx::FromRow)]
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
    adjudication: Option<String>,
    /// `name US label` pairs separated by RS (ASCII 31 / 30), ordered by annotator name.
    labels: Option<String>,
    agent_row: Option<i64>,
    agent_col: Option<i64>,
    chosen_logged: i64,
    chosen: Option<String>,
    cell_row: Option<i64>,
    cell_col: Option<i64>,
    image_sha256: String,
    key_json: Option<String>,
    confidence: Option<f64>,
}

fn cell(row: Option<i64>, col: Option<i64>) -> Option<[i64; 2]> {
    Some([row?, col?])
}

/// Loads every step, ordered by run, episode id and step number.
pub async fn load(pool: &SqlitePool) -> anyhow::Result<Vec<StepRecord>> {
    Ok(load_with_traces(pool).await?.0)
}

/// Loads every step as [`load`] does, with one [`StepTrace`] per step (same index, same
/// frontier order).
///
/// One row per frontier, its labels folded into one string by SQLite, so the row count (the
/// cost that dominates here) is the number of frontiers, not of labels.
pub async fn load_with_traces(
    pool: &SqlitePool,
) -> anyhow::Result<(Vec<StepRecord>, Vec<StepTrace>)> {
    let rows: Vec<Row> = sqlx::query_as(
        "SELECT s.id AS step_id, r.name AS run, e.episode_id, s.step, e.category,
                f.id AS frontier_id, f.letter, f.score, f.distance_m, a.label AS adjudication,
                s.agent_row, s.agent_col, s.chosen_logged, s.chosen,
                f.cell_row, f.cell_col, f.image_sha256, f.key_json, f.confidence,
                (SELECT group_concat(name || char(31) || label, char(30)) FROM
                    (SELECT an.name, l.label FROM labels l JOIN annotators an ON an.id = l.annotator_id
                     WHERE l.frontier_id = f.id ORDER BY an.name)) AS labels
         FROM steps s
         JOIN episodes e ON e.id = s.episode_id
         JOIN runs r ON r.id = e.run_id
         JOIN frontiers f ON f.step_id = s.id
         LEFT JOIN adjudications a ON a.frontier_id = f.id
         ORDER BY r.name, e.episode_id, s.step, f.position",
    )
    .fetch_all(pool)
    .await?;
    let flagged: Vec<(i64,)> =
        sqlx::query_as("SELECT DISTINCT step_id FROM flags WHERE resolved_at_ms IS NULL")
            .fetch_all(pool)
            .await?;
    let flagged: std::collections::HashSet<i64> = flagged.into_iter().map(|(s,)| s).collect();
    let mut steps: Vec<StepRecord> = Vec::new();
    let mut traces: Vec<StepTrace> = Vec::new();
    for r in rows {
        if steps.last().map(|s| s.step_id) != Some(r.step_id) {
            traces.push(StepTrace {
                agent: cell(r.agent_row, r.agent_col),
                chosen: match (r.chosen_logged, r.chosen.clone()) {
                    (0, _) => LoggedChoice::NotLogged,
                    (_, None) => LoggedChoice::Nothing,
                    (_, Some(letter)) => LoggedChoice::Frontier(letter),
                },
                frontiers: Vec::new(),
            });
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
        let adjudication = match r.adjudication.as_deref() {
            None => None,
            Some(s) => Some(Label::parse(s).ok_or_else(|| {
                anyhow::anyhow!(
                    "adjudications: frontier {} has invalid label {s:?}",
                    r.frontier_id
                )
            })?),
        };
        traces
            .last_mut()
            .expect("pushed")
            .frontiers
            .push(FrontierTrace {
                cell: cell(r.cell_row, r.cell_col),
                image_sha256: Some(r.image_sha256),
                key: r.key_json,
                confidence: r.confidence,
            });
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
                adjudication,
            });
    }
    Ok((steps, traces))
}

fn parse_labels(frontier_id: i64, folded: Option<&str>) -> anyhow::Result<Vec<(String, Label)>> {
    let Some(folded) = folded else {
        return Ok(Vec::new());
    };
    folded
        .split('\u{1e}')
        .map(|pair| {
            let (name, label) = pair.split_once('\u{1f}').ok_or_else(|| {
                anyhow::anyhow!("labels: frontier {frontier_id}: malformed label list")
            })?;
            let label = Label::parse(label).ok_or_else(|| {
                anyhow::anyhow!("labels: frontier {frontier_id} has invalid label {label:?}")
            })?;
            Ok((name.to_string(), label))
        })
        .collect()
}
