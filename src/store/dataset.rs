//! Everything the calibration needs from the store, as plain values: every step with its
//! frontiers' scores, distances, every annotator's label and any adjudication; for the offline
//! evaluation also each step's trace (agent cell, logged choice, frontier cells, image hashes,
//! keys, logged confidences).
//!
//! Agreement, export and the offline evaluation all start from [`load`] (or
//! [`load_with_traces`]) and hand the result (plain values of [`crate::calib::labelled`] and
//! [`crate::calib::eval::trace`]) to the pure core, which never reaches back into the store.

use super::{Store, StoreError};
use crate::calib::eval::trace::{FrontierTrace, LoggedChoice, StepTrace};
use crate::calib::labelled::{FrontierRecord, StepRecord};
use crate::calib::policy::Label;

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
pub async fn load(store: &Store) -> Result<Vec<StepRecord>, StoreError> {
    Ok(load_with_traces(store).await?.0)
}

/// Loads every step as [`load`] does, with one [`StepTrace`] per step (same index, same
/// frontier order).
///
/// The rows are read on one of the engine's rusqlite read connections (one read transaction, on
/// the blocking pool, as every engine read): sqlx's driver hands every row over from its worker thread, which made
/// this read of 60,000 frontiers 3–5 times slower (0.5–1 s against 0.12–0.2 s), and it is most of
/// what `replay`, `agreement` and `export` spend.
///
/// One row per frontier, its labels folded into one string by SQLite, so the row count (the
/// cost that dominates here) is the number of frontiers, not of labels. SQLite walks the
/// frontiers in their `(step_id, position)` index order and folds the labels unsorted (no sort
/// in the database); the steps and each frontier's labels are ordered here.
pub async fn load_with_traces(
    store: &Store,
) -> Result<(Vec<StepRecord>, Vec<StepTrace>), StoreError> {
    store.engine().read(read).await
}

const QUERY: &str = "SELECT s.id, r.name, e.episode_id, s.step, e.category,
        f.id, f.letter, f.score, f.distance_m, a.label,
        (SELECT group_concat(an.name || char(31) || l.label, char(30))
         FROM labels l JOIN annotators an ON an.id = l.annotator_id
         WHERE l.frontier_id = f.id),
        s.agent_row, s.agent_col, s.chosen_logged, s.chosen,
        f.cell_row, f.cell_col, f.image_sha256, f.key_json, f.confidence
 FROM frontiers f
 JOIN steps s ON s.id = f.step_id
 JOIN episodes e ON e.id = s.episode_id
 JOIN runs r ON r.id = e.run_id
 LEFT JOIN adjudications a ON a.frontier_id = f.id
 ORDER BY f.step_id, f.position";

fn row(r: &rusqlite::Row<'_>) -> rusqlite::Result<Row> {
    Ok(Row {
        step_id: r.get(0)?,
        run: r.get(1)?,
        episode_id: r.get(2)?,
        step: r.get(3)?,
        category: r.get(4)?,
        frontier_id: r.get(5)?,
        letter: r.get(6)?,
        score: r.get(7)?,
        distance_m: r.get(8)?,
        adjudication: r.get(9)?,
        labels: r.get(10)?,
        agent_row: r.get(11)?,
        agent_col: r.get(12)?,
        chosen_logged: r.get(13)?,
        chosen: r.get(14)?,
        cell_row: r.get(15)?,
        cell_col: r.get(16)?,
        image_sha256: r.get(17)?,
        key_json: r.get(18)?,
        confidence: r.get(19)?,
    })
}

/// Reads the steps inside the engine's read transaction: one snapshot for the frontiers, the
/// open flags and the set-aside steps.
fn read(tx: &rusqlite::Connection) -> Result<(Vec<StepRecord>, Vec<StepTrace>), StoreError> {
    let rows: Vec<Row> = tx
        .prepare(QUERY)?
        .query_map([], row)?
        .collect::<rusqlite::Result<_>>()?;
    let flagged: std::collections::HashSet<i64> = tx
        .prepare("SELECT DISTINCT step_id FROM flags WHERE resolved_at_ms IS NULL")?
        .query_map([], |r| r.get(0))?
        .collect::<rusqlite::Result<_>>()?;
    let set_aside = super::flags::set_aside_ids(tx)?;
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
                set_aside: set_aside.contains(&r.step_id),
                frontiers: Vec::new(),
            });
        }
        let adjudication = match r.adjudication.as_deref() {
            None => None,
            Some(s) => Some(Label::parse(s).ok_or_else(|| {
                StoreError::corrupt(format!(
                    "adjudications: frontier {} has invalid label {s:?}",
                    r.frontier_id
                ))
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
    // Run, episode id, step number: the order every caller relies on (stable; step ids are
    // unique, so equal keys cannot occur within one store).
    let mut both: Vec<(StepRecord, StepTrace)> = steps.into_iter().zip(traces).collect();
    both.sort_by(|(a, _), (b, _)| {
        (a.run.as_str(), a.episode_id.as_str(), a.step).cmp(&(
            b.run.as_str(),
            b.episode_id.as_str(),
            b.step,
        ))
    });
    Ok(both.into_iter().unzip())
}

fn parse_labels(
    frontier_id: i64,
    folded: Option<&str>,
) -> Result<Vec<(String, Label)>, StoreError> {
    let Some(folded) = folded else {
        return Ok(Vec::new());
    };
    let mut labels = folded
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
        .collect::<Result<Vec<_>, StoreError>>()?;
    // Ordered by annotator name (byte-wise, as SQLite's BINARY collation).
    labels.sort_by(|a, b| a.0.cmp(&b.0));
    Ok(labels)
}
