//! Saving an annotator's labels: one transaction per save (a savepoint of a group commit) that
//! upserts every frontier's label, appends history rows for changes only, records the work time
//! and sets or clears the flag.

use super::queue::{self, Access};
use super::{Store, StoreError};
use crate::calib::policy::Label;
use rusqlite::{Connection, OptionalExtension, params};
use std::collections::{BTreeMap, BTreeSet};

/// Where a save came from (recorded in the label history).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Source {
    /// The step page.
    Web,
    /// The JSON API.
    Api,
}

impl Source {
    fn as_str(self) -> &'static str {
        match self {
            Source::Web => "web",
            Source::Api => "api",
        }
    }
}

/// Longest note on a step, in characters: the same bound as an adjudication's note.
pub use super::adjudication::MAX_NOTE_CHARS;

/// Longest flag reason, in characters.
pub const MAX_FLAG_CHARS: usize = 500;

/// Why a save was refused.
#[derive(Debug, thiserror::Error)]
pub enum SaveError {
    /// No such step.
    #[error("no such step")]
    Missing,
    /// The step has every annotator it needs, and this one is not among them.
    #[error("this step already has all the annotators it needs")]
    Full,
    /// The queue never gave this step to the annotator (and it is not leased to them).
    #[error("this step was not given to this annotator")]
    NotGiven,
    /// The step was prefetched behind the one on the annotator's screen: it is saved only
    /// once that one is saved or skipped.
    #[error("this step waits behind the one on the annotator's screen")]
    Waiting,
    /// A listed letter is not a frontier of the step.
    #[error("step has no frontier {0:?}")]
    UnknownFrontier(String),
    /// The flag reason is too long.
    #[error("flag reason longer than {MAX_FLAG_CHARS} characters")]
    FlagTooLong,
    /// The note is too long.
    #[error("note longer than {MAX_NOTE_CHARS} characters")]
    NoteTooLong,
    /// Database failure.
    #[error(transparent)]
    Db(#[from] StoreError),
}

impl From<rusqlite::Error> for SaveError {
    fn from(e: rusqlite::Error) -> Self {
        SaveError::Db(e.into())
    }
}

/// The result of a save (nothing saved: the default).
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct Saved {
    /// Labels now stored, by letter.
    pub labels: BTreeMap<String, Label>,
    /// Letters now marked unsure.
    pub unsure: BTreeSet<String>,
    /// Unsure about the step as a whole.
    pub step_unsure: bool,
    /// The note now stored.
    pub note: Option<String>,
    /// The flag now stored.
    pub flag: Option<String>,
    /// How many labels changed (history rows appended), the step's unsure or note included.
    pub changed: usize,
    /// The save changed something after this annotator had been shown a later step of the
    /// episode (recorded so in the history).
    pub after_later: bool,
}

/// One annotator's save of one step, as queued for a group commit.
#[derive(Debug, Clone)]
pub struct SaveRequest {
    /// `steps.id`.
    pub step_id: i64,
    /// The annotator (the token's owner).
    pub annotator: i64,
    /// Annotators each step needs.
    pub per_step: u32,
    /// Letters labelled bad; every other frontier of the step is not bad.
    pub bad: Vec<String>,
    /// Letters whose label (bad or not) the annotator is unsure of.
    pub unsure: Vec<String>,
    /// Unsure about the step as a whole.
    pub step_unsure: bool,
    /// A note on the step, or `None` (blank) for none.
    pub note: Option<String>,
    /// Flag reason to set, or `None` to clear.
    pub flag: Option<String>,
    /// Where the write came from.
    pub source: Source,
}

/// A text field as stored: trimmed, blank meaning none.
fn trimmed(s: &Option<String>) -> Option<&str> {
    s.as_deref().map(str::trim).filter(|f| !f.is_empty())
}

/// Whether the annotator has been shown a step of the same episode after this one.
fn seen_later(c: &Connection, step_id: i64, annotator: i64) -> rusqlite::Result<bool> {
    c.prepare_cached(
        "SELECT EXISTS (SELECT 1 FROM steps s \
           JOIN steps p ON p.episode_id = s.episode_id AND p.step > s.step \
           JOIN step_work w ON w.step_id = p.id AND w.annotator_id = ?2 WHERE s.id = ?1)",
    )?
    .query_row([step_id, annotator], |r| r.get(0))
}

/// Saves an annotator's labels for every frontier of a step (listed letters bad, the rest not
/// bad, `unsure` ones marked so), their unsure-about-the-step and note, and sets (`Some`) or
/// clears (`None`) their flag, inside the caller's write transaction (the engine runs it in a
/// savepoint of a group commit). Idempotent. A change made after the annotator was shown a
/// later step of the same episode is marked `after_later` in the history.
pub(super) fn save_in(c: &Connection, req: &SaveRequest, now: i64) -> Result<Saved, SaveError> {
    let (step_id, annotator, per_step, bad, source) = (
        req.step_id,
        req.annotator,
        req.per_step,
        &req.bad[..],
        req.source,
    );
    let flag = trimmed(&req.flag);
    if flag.is_some_and(|f| f.chars().count() > MAX_FLAG_CHARS) {
        return Err(SaveError::FlagTooLong);
    }
    let note = trimmed(&req.note);
    if note.is_some_and(|n| n.chars().count() > MAX_NOTE_CHARS) {
        return Err(SaveError::NoteTooLong);
    }
    // The rule of opening a step: given before (or leased), not waiting behind another.
    match queue::open_in(c, step_id, annotator, per_step, now)? {
        Access::Missing => return Err(SaveError::Missing),
        Access::Full => return Err(SaveError::Full),
        Access::Free => return Err(SaveError::NotGiven),
        Access::Waiting => return Err(SaveError::Waiting),
        Access::Mine | Access::Leased => {}
    }
    let current: Vec<(i64, String, Option<Label>, Option<bool>)> = c
        .prepare_cached(
            "SELECT f.id, f.letter, l.label, l.unsure FROM frontiers f \
             LEFT JOIN labels l ON l.frontier_id = f.id AND l.annotator_id = ? \
             WHERE f.step_id = ? ORDER BY f.position",
        )?
        .query_map([annotator, step_id], |r| {
            Ok((r.get(0)?, r.get(1)?, r.get(2)?, r.get(3)?))
        })?
        .collect::<rusqlite::Result<_>>()?;
    if let Some(unknown) = bad
        .iter()
        .chain(&req.unsure)
        .find(|b| !current.iter().any(|(_, l, _, _)| l == *b))
    {
        return Err(SaveError::UnknownFrontier(unknown.clone()));
    }
    let after_later = seen_later(c, step_id, annotator)?;
    let mut labels = BTreeMap::new();
    let mut unsure_now = BTreeSet::new();
    let mut changes = Vec::new();
    for (fid, letter, old, old_unsure) in &current {
        let new = if bad.contains(letter) {
            Label::Bad
        } else {
            Label::NotBad
        };
        let unsure = req.unsure.contains(letter);
        if *old != Some(new) || old_unsure.unwrap_or(false) != unsure {
            changes.push(serde_json::json!({
                "f": fid, "o": old.map(Label::as_str), "n": new.as_str(),
                "ou": *old_unsure, "nu": unsure,
            }));
        }
        if unsure {
            unsure_now.insert(letter.clone());
        }
        labels.insert(letter.clone(), new);
    }
    let mut changed = changes.len();
    if changed > 0 {
        // Two statements for the whole step, whatever its size: the changed labels and their
        // history rows, from one JSON array of {f: frontier, o/n: old/new label, ou/nu: unsure}.
        let changes = serde_json::Value::Array(changes).to_string();
        c.prepare_cached(
            "INSERT INTO labels (frontier_id, annotator_id, label, unsure, updated_at_ms) \
             SELECT json_extract(value, '$.f'), ?, json_extract(value, '$.n'), \
                    json_extract(value, '$.nu'), ? \
             FROM json_each(?) WHERE true \
             ON CONFLICT (frontier_id, annotator_id) DO UPDATE \
             SET label = excluded.label, unsure = excluded.unsure, \
                 updated_at_ms = excluded.updated_at_ms",
        )?
        .execute(params![annotator, now, &changes])?;
        c.prepare_cached(
            "INSERT INTO label_history (frontier_id, annotator_id, old_label, new_label, source, \
               changed_at_ms, old_unsure, new_unsure, after_later) \
             SELECT json_extract(value, '$.f'), ?, json_extract(value, '$.o'), \
                    json_extract(value, '$.n'), ?, ?, json_extract(value, '$.ou'), \
                    json_extract(value, '$.nu'), ? \
             FROM json_each(?)",
        )?
        .execute(params![
            annotator,
            source.as_str(),
            now,
            after_later,
            &changes
        ])?;
    }
    // The step's own unsure and note, with their history.
    let old: Option<(bool, Option<String>)> = c
        .prepare_cached(
            "SELECT unsure, note FROM step_notes WHERE step_id = ? AND annotator_id = ?",
        )?
        .query_row([step_id, annotator], |r| Ok((r.get(0)?, r.get(1)?)))
        .optional()?;
    let (old_unsure, old_note) = old.clone().unwrap_or((false, None));
    if old_unsure != req.step_unsure || old_note.as_deref() != note {
        changed += 1;
        if req.step_unsure || note.is_some() {
            c.prepare_cached(
                "INSERT INTO step_notes (step_id, annotator_id, unsure, note, updated_at_ms) \
                 VALUES (?, ?, ?, ?, ?) ON CONFLICT (step_id, annotator_id) DO UPDATE SET \
                 unsure = excluded.unsure, note = excluded.note, updated_at_ms = excluded.updated_at_ms",
            )?
            .execute(params![step_id, annotator, req.step_unsure, note, now])?;
        } else {
            c.prepare_cached("DELETE FROM step_notes WHERE step_id = ? AND annotator_id = ?")?
                .execute([step_id, annotator])?;
        }
        c.prepare_cached(
            "INSERT INTO step_note_history (step_id, annotator_id, old_unsure, new_unsure, \
               old_note, new_note, source, after_later, changed_at_ms) \
             VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
        )?
        .execute(params![
            step_id,
            annotator,
            old.as_ref().map(|o| o.0),
            req.step_unsure,
            old_note,
            note,
            source.as_str(),
            after_later,
            now
        ])?;
    }
    // Work time: opened -> first save, the figure behind "median seconds per step".
    c.prepare_cached(
        "INSERT INTO step_work (step_id, annotator_id, opened_at_ms, first_saved_at_ms, last_saved_at_ms, seconds_spent) \
         VALUES (?1, ?2, ?3, ?3, ?3, 0) \
         ON CONFLICT (step_id, annotator_id) DO UPDATE SET \
           first_saved_at_ms = COALESCE(first_saved_at_ms, excluded.last_saved_at_ms), \
           seconds_spent = COALESCE(seconds_spent, (excluded.last_saved_at_ms - opened_at_ms) / 1000.0), \
           last_saved_at_ms = excluded.last_saved_at_ms",
    )?
    .execute(params![step_id, annotator, now])?;
    match flag {
        Some(reason) => {
            c.prepare_cached(
                "INSERT INTO flags (step_id, annotator_id, reason, created_at_ms) VALUES (?, ?, ?, ?) \
                 ON CONFLICT (step_id, annotator_id) DO UPDATE SET reason = excluded.reason, \
                 created_at_ms = CASE WHEN flags.reason = excluded.reason AND flags.resolved_at_ms IS NULL \
                                      THEN flags.created_at_ms ELSE excluded.created_at_ms END, \
                 resolved_at_ms = NULL",
            )?
            .execute(params![step_id, annotator, reason, now])?;
        }
        None => {
            c.prepare_cached("DELETE FROM flags WHERE step_id = ? AND annotator_id = ?")?
                .execute([step_id, annotator])?;
        }
    }
    // Finished: the lease has done its job (the slot is now held by the labels themselves),
    // and a skipped step is no longer waiting.
    c.prepare_cached("DELETE FROM step_leases WHERE step_id = ? AND annotator_id = ?")?
        .execute([step_id, annotator])?;
    c.prepare_cached("DELETE FROM step_skips WHERE step_id = ? AND annotator_id = ?")?
        .execute([step_id, annotator])?;
    Ok(Saved {
        labels,
        unsure: unsure_now,
        step_unsure: req.step_unsure,
        note: note.map(str::to_string),
        flag: flag.map(str::to_string),
        changed,
        after_later: after_later && changed > 0,
    })
}

/// Label saves (on the engine's group commit).
impl Store {
    /// Saves an annotator's labels through the group commit (see [`save_in`]); answers once the
    /// save is durable.
    pub async fn save_labels(&self, req: SaveRequest) -> Result<Saved, SaveError> {
        self.engine()
            .write(move |c, now| save_in(c, &req, now))
            .await
    }
}
