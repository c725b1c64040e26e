//! Adjudication: the queue of steps where annotators disagree, the adjudicator's view of a step
//! (every annotator's label with their name, the only place labels are shown to someone else),
//! decisions with their append-only history, and the CSV export.
//!
//! A frontier is *disputed* when it has labels from two or more annotators and they are not all
//! the same. A step is in the queue while it is not flagged, has all the annotators it needs
//! (`per_step` finished it: before that, showing its labels could reach someone who still has to
//! label it) and some disputed frontier of it has no decision yet.

use super::sql_types::columns;
use super::step_view::{HEADER_COLUMNS, StepHeader};
use super::{Store, StoreError};
use crate::calib::policy::Label;
use crate::csv_cell::text;
use crate::store::Role;
use rusqlite::{Connection, OptionalExtension, params};
use std::collections::HashMap;

/// Longest note accepted, in characters.
pub const MAX_NOTE_CHARS: usize = 2000;

/// A step in the adjudication queue.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct QueueItem {
    /// Database id of the step.
    pub step_id: i64,
    /// The logger's episode id.
    pub episode_id: String,
    /// Step number.
    pub step: i64,
    /// The episode's category.
    pub category: Option<String>,
    /// The question.
    pub question: String,
    /// Disputed frontiers of the step.
    pub disputed: i64,
    /// Of those, how many have a decision.
    pub decided: i64,
}

/// Steps with disputed frontiers finished by at least `per_step` annotators, by episode id and
/// step number; with `include_decided` false (the queue proper) only those where some disputed
/// frontier still lacks a decision. Flagged steps are left out: they are out of agreement and
/// export anyway.
fn queue(c: &Connection, include_decided: bool, per_step: u32) -> rusqlite::Result<Vec<QueueItem>> {
    c.prepare_cached(
        "WITH disputed AS (
             SELECT frontier_id FROM labels GROUP BY frontier_id HAVING COUNT(DISTINCT label) > 1
         )
         SELECT s.id AS step_id, e.episode_id, s.step, e.category, e.question,
                COUNT(*) AS disputed, COUNT(a.frontier_id) AS decided
         FROM disputed d
         JOIN frontiers f ON f.id = d.frontier_id
         JOIN steps s ON s.id = f.step_id
         JOIN episodes e ON e.id = s.episode_id
         JOIN step_fill sf ON sf.step_id = s.id
         LEFT JOIN adjudications a ON a.frontier_id = d.frontier_id
         WHERE NOT EXISTS (SELECT 1 FROM flags fl WHERE fl.step_id = s.id AND fl.resolved_at_ms IS NULL)
           AND NOT EXISTS (SELECT 1 FROM set_aside_steps x WHERE x.step_id = s.id)
           AND sf.done >= ?2
         GROUP BY s.id
         HAVING ?1 OR COUNT(a.frontier_id) < COUNT(*)
         ORDER BY e.episode_id, s.step",
    )?
    .query_map(params![include_decided, i64::from(per_step)], columns!(QueueItem { step_id, episode_id, step, category, question, disputed, decided }))?
    .collect()
}

/// A decision as shown to the adjudicator.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct DecisionView {
    /// The decided label.
    pub label: Label,
    /// Who decided.
    pub adjudicator: String,
    /// Their note.
    pub note: Option<String>,
    /// When (Unix ms).
    pub decided_at_ms: i64,
}

/// One frontier of a step as the adjudicator sees it.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct FrontierView {
    /// Database id (what [`decide`] takes).
    pub frontier_id: i64,
    /// The letter shown to the VLM and the annotators.
    pub letter: String,
    /// SHA-256 of the frontier's image in the image store.
    pub image_sha256: String,
    /// Each annotator's label, aligned with [`AdjudicatorView::annotators`] (`None`: not
    /// labelled).
    pub labels: Vec<Option<Label>>,
    /// True when the annotators disagree on this frontier.
    pub disputed: bool,
    /// The current decision, if any.
    pub decision: Option<DecisionView>,
}

/// A step as the adjudicator sees it: no logits, scores or answer, every annotator's labels with
/// their names.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct AdjudicatorView {
    /// Which step, and what was asked.
    #[serde(flatten)]
    pub header: StepHeader,
    /// True when an annotator's flag on the step is unresolved.
    pub flagged: bool,
    /// How many annotators have finished the step (a label for each of its frontiers): the
    /// view is shown only once this reaches the annotators a step needs.
    pub finished_by: i64,
    /// Every annotator with a label on this step, by name.
    pub annotators: Vec<String>,
    /// The frontiers in the logger's order.
    pub frontiers: Vec<FrontierView>,
}

struct FrontierRow {
    frontier_id: i64,
    letter: String,
    image_sha256: String,
    label: Option<Label>,
    note: Option<String>,
    decided_at_ms: Option<i64>,
    adjudicator: Option<String>,
}

/// The adjudicator's view of a step, `None` when there is no such step.
fn adjudicator_view(c: &Connection, step_id: i64) -> rusqlite::Result<Option<AdjudicatorView>> {
    let Some(mut view) = c
        .prepare_cached(&format!(
            "SELECT {HEADER_COLUMNS},
                EXISTS (SELECT 1 FROM flags fl WHERE fl.step_id = s.id AND fl.resolved_at_ms IS NULL)
                OR EXISTS (SELECT 1 FROM set_aside_steps x WHERE x.step_id = s.id) AS flagged,
                COALESCE((SELECT done FROM step_fill sf WHERE sf.step_id = s.id), 0) AS finished_by
         FROM steps s JOIN episodes e ON e.id = s.episode_id WHERE s.id = ?"
        ))?
        .query_row([step_id], |r| {
            Ok(AdjudicatorView {
                header: StepHeader::from_row(r)?,
                flagged: r.get(6)?,
                finished_by: r.get(7)?,
                annotators: Vec::new(),
                frontiers: Vec::new(),
            })
        })
        .optional()?
    else {
        return Ok(None);
    };
    let frontiers: Vec<FrontierRow> = c
        .prepare_cached(
            "SELECT f.id AS frontier_id, f.letter, f.image_sha256, a.label, a.note, a.decided_at_ms,
                adj.name AS adjudicator
         FROM frontiers f
         LEFT JOIN adjudications a ON a.frontier_id = f.id
         LEFT JOIN annotators adj ON adj.id = a.adjudicator_id
         WHERE f.step_id = ? ORDER BY f.position",
        )?
        .query_map([step_id], columns!(FrontierRow { frontier_id, letter, image_sha256, label, note, decided_at_ms, adjudicator }))?
        .collect::<rusqlite::Result<_>>()?;
    let labels: Vec<(i64, String, Label)> = c
        .prepare_cached(
            "SELECT l.frontier_id, an.name, l.label FROM labels l
         JOIN annotators an ON an.id = l.annotator_id
         JOIN frontiers f ON f.id = l.frontier_id
         WHERE f.step_id = ? ORDER BY an.name",
        )?
        .query_map([step_id], |r| Ok((r.get(0)?, r.get(1)?, r.get(2)?)))?
        .collect::<rusqlite::Result<_>>()?;
    let mut annotators: Vec<String> = labels.iter().map(|l| l.1.clone()).collect();
    annotators.dedup(); // sorted by name already
    let column: HashMap<&str, usize> = annotators
        .iter()
        .enumerate()
        .map(|(i, n)| (n.as_str(), i))
        .collect();
    let mut by_frontier: HashMap<i64, Vec<Option<Label>>> = HashMap::new();
    for (frontier, name, label) in &labels {
        by_frontier
            .entry(*frontier)
            .or_insert_with(|| vec![None; annotators.len()])[column[name.as_str()]] = Some(*label);
    }
    for f in frontiers {
        let labels = by_frontier
            .remove(&f.frontier_id)
            .unwrap_or_else(|| vec![None; annotators.len()]);
        let given: Vec<Label> = labels.iter().flatten().copied().collect();
        let disputed = given.iter().any(|l| *l != given[0]);
        let decision = match (f.label, f.decided_at_ms) {
            (Some(label), Some(at)) => Some(DecisionView {
                label,
                adjudicator: f.adjudicator.unwrap_or_default(),
                note: f.note,
                decided_at_ms: at,
            }),
            _ => None,
        };
        view.frontiers.push(FrontierView {
            frontier_id: f.frontier_id,
            letter: f.letter,
            image_sha256: f.image_sha256,
            labels,
            disputed,
            decision,
        });
    }
    view.annotators = annotators;
    Ok(Some(view))
}

/// Why a decision was refused (nothing was written).
#[derive(Debug, thiserror::Error)]
pub enum AdjudicationError {
    /// No such frontier (404).
    #[error("no frontier with id {0}")]
    FrontierNotFound(i64),
    /// The account does not exist, is revoked, or is not an adjudicator or admin (403).
    #[error("account {0} may not adjudicate (it must be an active adjudicator or admin)")]
    NotAllowed(i64),
    /// The annotators agree on the frontier (or fewer than two labelled it) (409).
    #[error("frontier {0} is not disputed: there is no disagreement to decide")]
    NotDisputed(i64),
    /// The note is longer than [`MAX_NOTE_CHARS`] (422).
    #[error("the note is longer than {MAX_NOTE_CHARS} characters")]
    NoteTooLong,
    /// The database failed (500).
    #[error("database error: {0}")]
    Db(#[from] StoreError),
}

impl From<rusqlite::Error> for AdjudicationError {
    fn from(e: rusqlite::Error) -> Self {
        AdjudicationError::Db(e.into())
    }
}

/// One decision to record.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Decision {
    /// The disputed frontier.
    pub frontier_id: i64,
    /// The final label.
    pub label: Label,
    /// An optional note (trimmed; empty means none).
    pub note: Option<String>,
}

/// Records decisions inside the caller's write transaction (see [`Store::decide_all`]).
fn decide_in(
    c: &Connection,
    adjudicator_id: i64,
    decisions: &[Decision],
    now: i64,
) -> Result<usize, AdjudicationError> {
    let allowed: Option<(Role, Option<i64>)> = c
        .prepare_cached("SELECT role, revoked_at_ms FROM annotators WHERE id = ?")?
        .query_row([adjudicator_id], |r| Ok((r.get(0)?, r.get(1)?)))
        .optional()?;
    match allowed {
        Some((role, None)) if role.reviews() => {}
        _ => return Err(AdjudicationError::NotAllowed(adjudicator_id)),
    }
    let mut changed = 0;
    for d in decisions {
        let note = d
            .note
            .as_deref()
            .map(str::trim)
            .filter(|n| !n.is_empty())
            .map(str::to_string);
        if note
            .as_ref()
            .is_some_and(|n| n.chars().count() > MAX_NOTE_CHARS)
        {
            return Err(AdjudicationError::NoteTooLong);
        }
        let exists: Option<i64> = c
            .prepare_cached("SELECT id FROM frontiers WHERE id = ?")?
            .query_row([d.frontier_id], |r| r.get(0))
            .optional()?;
        if exists.is_none() {
            return Err(AdjudicationError::FrontierNotFound(d.frontier_id));
        }
        let distinct: i64 = c
            .prepare_cached("SELECT COUNT(DISTINCT label) FROM labels WHERE frontier_id = ?")?
            .query_row([d.frontier_id], |r| r.get(0))?;
        if distinct < 2 {
            return Err(AdjudicationError::NotDisputed(d.frontier_id));
        }
        let old: Option<(Label, Option<String>)> = c
            .prepare_cached("SELECT label, note FROM adjudications WHERE frontier_id = ?")?
            .query_row([d.frontier_id], |r| Ok((r.get(0)?, r.get(1)?)))
            .optional()?;
        if let Some((l, n)) = &old {
            if *l == d.label && *n == note {
                continue;
            }
        }
        c.prepare_cached(
            "INSERT INTO adjudications (frontier_id, adjudicator_id, label, note, decided_at_ms)
             VALUES (?, ?, ?, ?, ?)
             ON CONFLICT (frontier_id) DO UPDATE SET adjudicator_id = excluded.adjudicator_id,
                 label = excluded.label, note = excluded.note, decided_at_ms = excluded.decided_at_ms",
        )?
        .execute(params![d.frontier_id, adjudicator_id, d.label, note, now])?;
        c.prepare_cached(
            "INSERT INTO adjudication_history (frontier_id, adjudicator_id, old_label, new_label, note, changed_at_ms)
             VALUES (?, ?, ?, ?, ?, ?)",
        )?
        .execute(params![
            d.frontier_id,
            adjudicator_id,
            old.map(|(l, _)| l),
            d.label,
            note,
            now
        ])?;
        changed += 1;
    }
    Ok(changed)
}

/// Adjudication: the review pages and the CSV export.
impl Store {
    /// The adjudication queue (see the module docs) of steps that need `per_step` annotators;
    /// with `include_decided`, decided steps too.
    pub async fn adjudication_queue(
        &self,
        include_decided: bool,
        per_step: u32,
    ) -> Result<Vec<QueueItem>, StoreError> {
        self.read(move |c| queue(c, include_decided, per_step))
            .await
    }

    /// The adjudicator's view of a step, `None` when there is no such step. The caller shows it
    /// only when [`AdjudicatorView::finished_by`] reaches the annotators a step needs.
    pub async fn adjudication_view(
        &self,
        step_id: i64,
    ) -> Result<Option<AdjudicatorView>, StoreError> {
        self.read(move |c| adjudicator_view(c, step_id)).await
    }

    /// Records one decision; see [`Store::decide_all`]. Returns whether anything changed.
    pub async fn decide(
        &self,
        adjudicator_id: i64,
        frontier_id: i64,
        label: Label,
        note: Option<&str>,
    ) -> Result<bool, AdjudicationError> {
        let changed = self
            .decide_all(
                adjudicator_id,
                vec![Decision {
                    frontier_id,
                    label,
                    note: note.map(str::to_string),
                }],
            )
            .await?;
        Ok(changed > 0)
    }

    /// Records decisions in one transaction, all or none. A decision equal to the current one
    /// (same label, same note) changes nothing; any other replaces it and appends an
    /// `adjudication_history` row. Returns how many decisions changed.
    pub async fn decide_all(
        &self,
        adjudicator_id: i64,
        decisions: Vec<Decision>,
    ) -> Result<usize, AdjudicationError> {
        self.engine()
            .write(move |c, now| decide_in(c, adjudicator_id, &decisions, now))
            .await
    }
}

/// The header of the adjudications CSV.
pub const CSV_HEADER: [&str; 8] = [
    "episode_id",
    "step",
    "frontier",
    "label",
    "adjudicator",
    "note",
    "decided_at",
    "annotator_labels",
];

struct LabelRow {
    frontier_id: i64,
    name: String,
    label: Label,
}

struct ExportRow {
    frontier_id: i64,
    episode_id: String,
    step: i64,
    frontier: String,
    label: Label,
    adjudicator: String,
    note: Option<String>,
    decided_at_ms: i64,
}

/// Every current decision as CSV (header [`CSV_HEADER`], LF line endings), sorted by episode id,
/// step number and frontier position; `annotator_labels` lists the annotators' labels as
/// `name=label` joined by `;`, by name. Returns the bytes and the number of rows. Runs inside
/// the caller's read transaction.
fn export_csv(c: &Connection) -> rusqlite::Result<(Vec<u8>, usize)> {
    let rows: Vec<ExportRow> = c
        .prepare(
            "SELECT a.frontier_id, e.episode_id, s.step, f.letter AS frontier, a.label,
                adj.name AS adjudicator, a.note, a.decided_at_ms
         FROM adjudications a
         JOIN frontiers f ON f.id = a.frontier_id
         JOIN steps s ON s.id = f.step_id
         JOIN episodes e ON e.id = s.episode_id
         JOIN annotators adj ON adj.id = a.adjudicator_id
         ORDER BY e.episode_id, s.step, f.position",
        )?
        .query_map(
            [],
            columns!(ExportRow {
                frontier_id,
                episode_id,
                step,
                frontier,
                label,
                adjudicator,
                note,
                decided_at_ms
            }),
        )?
        .collect::<rusqlite::Result<_>>()?;
    let labels: Vec<LabelRow> = c
        .prepare(
            "SELECT l.frontier_id, an.name, l.label FROM labels l
         JOIN annotators an ON an.id = l.annotator_id
         WHERE l.frontier_id IN (SELECT frontier_id FROM adjudications)
         ORDER BY l.frontier_id, an.name",
        )?
        .query_map(
            [],
            columns!(LabelRow {
                frontier_id,
                name,
                label
            }),
        )?
        .collect::<rusqlite::Result<_>>()?;
    let mut by_frontier: HashMap<i64, Vec<String>> = HashMap::new();
    for l in labels {
        by_frontier.entry(l.frontier_id).or_default().push(format!(
            "{}={}",
            l.name,
            l.label.as_str()
        ));
    }
    let mut w = csv::WriterBuilder::new()
        .terminator(csv::Terminator::Any(b'\n'))
        .from_writer(Vec::new());
    w.write_record(CSV_HEADER).expect("write to memory");
    for r in &rows {
        let step = r.step.to_string();
        let at = crate::provenance::rfc3339_millis(r.decided_at_ms);
        let labels = by_frontier
            .get(&r.frontier_id)
            .map(|v| v.join(";"))
            .unwrap_or_default();
        w.write_record([
            &*text(&r.episode_id),
            step.as_str(),
            &text(&r.frontier),
            r.label.as_str(),
            &text(&r.adjudicator),
            &text(r.note.as_deref().unwrap_or("")),
            at.as_str(),
            &text(&labels),
        ])
        .expect("write to memory");
    }
    Ok((w.into_inner().expect("flush to memory"), rows.len()))
}

impl Store {
    /// Every current decision as CSV (see `export_csv`): the bytes and the number of rows.
    pub async fn adjudications_csv(&self) -> Result<(Vec<u8>, usize), StoreError> {
        self.read(export_csv).await
    }
}
