//! What reviewers see of the annotators' unsure marks, notes, skips and late edits:
//! per step for the adjudicator, counted per annotator for the agreement page, and the order in
//! which each annotator finished their steps (agreement over time). Reviewers only: nothing
//! here is ever shown to an annotator.

use super::{Store, StoreError};
use rusqlite::{Connection, params};

/// One annotator's extras on one step, as the adjudicator sees them.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct AnnotatorNote {
    /// Account name.
    pub name: String,
    /// Letters they marked unsure.
    pub unsure: Vec<String>,
    /// Unsure about the step as a whole.
    pub step_unsure: bool,
    /// Their note.
    pub note: Option<String>,
    /// They changed this step after they had been shown a later step of its episode.
    pub late: bool,
}

impl AnnotatorNote {
    /// Whether there is anything to show.
    pub fn any(&self) -> bool {
        self.step_unsure || self.note.is_some() || self.late || !self.unsure.is_empty()
    }
}

/// Every annotator with a label on the step, by name, with their extras.
fn step_notes(c: &Connection, step_id: i64) -> rusqlite::Result<Vec<AnnotatorNote>> {
    let rows: Vec<(i64, AnnotatorNote)> = c
        .prepare_cached(
            "SELECT a.name, COALESCE(n.unsure, 0), n.note, \
               EXISTS (SELECT 1 FROM label_history h JOIN frontiers g ON g.id = h.frontier_id \
                       WHERE g.step_id = ?1 AND h.annotator_id = a.id AND h.after_later = 1) \
               OR EXISTS (SELECT 1 FROM step_note_history sh WHERE sh.step_id = ?1 \
                          AND sh.annotator_id = a.id AND sh.after_later = 1), a.id \
             FROM annotators a LEFT JOIN step_notes n ON n.step_id = ?1 AND n.annotator_id = a.id \
             WHERE EXISTS (SELECT 1 FROM labels l JOIN frontiers f ON f.id = l.frontier_id \
                           WHERE f.step_id = ?1 AND l.annotator_id = a.id) \
             ORDER BY a.name",
        )?
        .query_map([step_id], |r| {
            Ok((
                r.get(4)?,
                AnnotatorNote {
                    name: r.get(0)?,
                    step_unsure: r.get(1)?,
                    note: r.get(2)?,
                    late: r.get(3)?,
                    unsure: Vec::new(),
                },
            ))
        })?
        .collect::<rusqlite::Result<_>>()?;
    let mut letters = c.prepare_cached(
        "SELECT f.letter FROM frontiers f JOIN labels l ON l.frontier_id = f.id \
         WHERE f.step_id = ? AND l.annotator_id = ? AND l.unsure = 1 ORDER BY f.position",
    )?;
    let mut notes = Vec::with_capacity(rows.len());
    for (id, mut row) in rows {
        row.unsure = letters
            .query_map(params![step_id, id], |r| r.get(0))?
            .collect::<rusqlite::Result<_>>()?;
        notes.push(row);
    }
    Ok(notes)
}

/// One annotator's extras over the whole store, for the agreement page.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct AnnotatorExtras {
    /// Account name.
    pub name: String,
    /// Labels they marked unsure (these count in agreement like any other).
    pub unsure_labels: i64,
    /// Steps they marked unsure as a whole.
    pub unsure_steps: i64,
    /// Steps with a note from them.
    pub notes: i64,
    /// Steps they changed after being shown a later step of the episode.
    pub late_steps: i64,
    /// Steps they skipped and have not labelled yet.
    pub skipped: i64,
}

fn extras(c: &Connection) -> rusqlite::Result<Vec<AnnotatorExtras>> {
    c.prepare_cached(
        "SELECT a.name, \
           (SELECT count(*) FROM labels l WHERE l.annotator_id = a.id AND l.unsure = 1), \
           (SELECT count(*) FROM step_notes n WHERE n.annotator_id = a.id AND n.unsure = 1), \
           (SELECT count(*) FROM step_notes n WHERE n.annotator_id = a.id AND n.note IS NOT NULL), \
           (SELECT count(*) FROM (SELECT f.step_id FROM label_history h \
                JOIN frontiers f ON f.id = h.frontier_id \
                WHERE h.annotator_id = a.id AND h.after_later = 1 \
              UNION SELECT sh.step_id FROM step_note_history sh \
                WHERE sh.annotator_id = a.id AND sh.after_later = 1)), \
           (SELECT count(*) FROM step_skips k WHERE k.annotator_id = a.id) \
         FROM annotators a WHERE a.role = 'annotator' ORDER BY a.name",
    )?
    .query_map([], |r| {
        Ok(AnnotatorExtras {
            name: r.get(0)?,
            unsure_labels: r.get(1)?,
            unsure_steps: r.get(2)?,
            notes: r.get(3)?,
            late_steps: r.get(4)?,
            skipped: r.get(5)?,
        })
    })?
    .collect()
}

/// Every step each annotator finished, in the order they first saved them: `(name, step id)`,
/// by name, then by first save.
fn work_order(c: &Connection) -> rusqlite::Result<Vec<(String, i64)>> {
    c.prepare_cached(
        "SELECT a.name, w.step_id FROM step_work w JOIN annotators a ON a.id = w.annotator_id \
         WHERE w.first_saved_at_ms IS NOT NULL AND a.role = 'annotator' \
         ORDER BY a.name, w.first_saved_at_ms, w.step_id",
    )?
    .query_map([], |r| Ok((r.get(0)?, r.get(1)?)))?
    .collect()
}

/// The reviewers' views of unsure marks, notes and late edits.
impl Store {
    /// Each annotator's unsure marks, note and late-edit mark on a step (adjudication view).
    pub async fn step_notes(&self, step_id: i64) -> Result<Vec<AnnotatorNote>, StoreError> {
        self.read(move |c| step_notes(c, step_id)).await
    }

    /// Per annotator: unsure labels and steps, notes, late edits, skips (agreement page).
    pub async fn annotator_extras(&self) -> Result<Vec<AnnotatorExtras>, StoreError> {
        self.read(extras).await
    }

    /// The steps each annotator finished, in the order they first saved them.
    pub async fn work_order(&self) -> Result<Vec<(String, i64)>, StoreError> {
        self.read(work_order).await
    }
}
