//! Flags someone can resolve (migration 0008): the flagged steps with every annotator's reason,
//! the steps set aside, the resolutions with who and when, and the one write that resolves a
//! step's flags — back to the queue, or set aside with a reason. Reviewers only (adjudicators and
//! admins): nothing here is shown to an annotator, who only ever sees her own flag.
//!
//! A step is *left out* (of agreement, export, adjudication) while it has an open flag or is set
//! aside; the queue no longer hands out a set-aside step. See the migration for the two
//! outcomes.

use super::{Role, Store, StoreError};
use rusqlite::{Connection, OptionalExtension, params};
use std::collections::HashSet;

/// Longest reason for setting a step aside, in characters (the same bound as a flag's reason).
pub const MAX_REASON_CHARS: usize = super::save::MAX_FLAG_CHARS;

/// Most rows each list of the flags page holds.
pub const LISTED: i64 = 500;

/// How a step's flags are resolved.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Outcome {
    /// Back to the queue: the flags are closed and the step counts again (also reopens a
    /// set-aside step).
    Requeued,
    /// Set aside for good, with a reason: left out of agreement, export, adjudication and the
    /// queue.
    SetAside,
}

impl Outcome {
    /// The stored spelling.
    pub fn as_str(self) -> &'static str {
        match self {
            Outcome::Requeued => "requeued",
            Outcome::SetAside => "set_aside",
        }
    }
    /// Parses the stored (or form) spelling.
    pub fn parse(s: &str) -> Option<Outcome> {
        match s {
            "requeued" | "requeue" => Some(Outcome::Requeued),
            "set_aside" => Some(Outcome::SetAside),
            _ => None,
        }
    }
}

/// Why a resolution was refused.
#[derive(Debug, thiserror::Error)]
pub enum FlagError {
    /// No such step.
    #[error("no such step")]
    Missing,
    /// The account may not resolve flags (not an active adjudicator or admin).
    #[error("only active adjudicator and admin accounts resolve flags")]
    NotAllowed,
    /// Nothing to resolve that way: no open flag (and, for back to the queue, not set aside).
    #[error("{0}")]
    Nothing(&'static str),
    /// Setting aside needs a reason.
    #[error("say why the step is set aside")]
    NoReason,
    /// The reason is over [`MAX_REASON_CHARS`].
    #[error("the reason is longer than {MAX_REASON_CHARS} characters")]
    ReasonTooLong,
    /// The store failed.
    #[error(transparent)]
    Db(#[from] StoreError),
}

impl From<rusqlite::Error> for FlagError {
    fn from(e: rusqlite::Error) -> Self {
        FlagError::Db(e.into())
    }
}

/// One annotator's flag on a step.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FlagNote {
    /// Who flagged.
    pub annotator: String,
    /// Their reason.
    pub reason: String,
    /// When (Unix ms).
    pub created_at_ms: i64,
}

/// A step with open flags, or set aside.
#[derive(Debug, Clone, PartialEq)]
pub struct FlaggedStep {
    /// `steps.id`.
    pub step_id: i64,
    /// The logger's episode id.
    pub episode_id: String,
    /// Position of the step in its episode, `(t, T)` (1-based).
    pub position: (i64, i64),
    /// The question.
    pub question: String,
    /// Its category.
    pub category: Option<String>,
    /// The open flags, oldest first (empty for a set-aside step without a new flag).
    pub flags: Vec<FlagNote>,
    /// The resolution that set it aside, for a set-aside step.
    pub set_aside: Option<Resolution>,
}

/// One resolution, as stored.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Resolution {
    /// `flag_resolutions.id`.
    pub id: i64,
    /// The step.
    pub step_id: i64,
    /// What was decided.
    pub outcome: Outcome,
    /// Why (required for a set-aside step).
    pub reason: Option<String>,
    /// The flags it closed, one `name: reason` per line (empty when it reopened a set-aside
    /// step with no open flag).
    pub closed_flags: String,
    /// Who resolved.
    pub resolved_by: String,
    /// When (Unix ms).
    pub resolved_at_ms: i64,
}

/// What the flags page shows, read in one snapshot.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct FlagsReport {
    /// Steps with open flags, oldest flag first.
    pub open: Vec<FlaggedStep>,
    /// Steps set aside now, newest first.
    pub set_aside: Vec<FlaggedStep>,
    /// The latest resolutions, newest first.
    pub resolved: Vec<Resolution>,
}

/// The ids of the steps set aside now (for the dataset read).
pub(super) fn set_aside_ids(c: &Connection) -> rusqlite::Result<HashSet<i64>> {
    c.prepare_cached("SELECT step_id FROM set_aside_steps")?
        .query_map([], |r| r.get(0))?
        .collect()
}

/// Set-aside steps that still need an annotator and that `annotator` has not finished: the
/// steps "left for you" would count but the queue never hands out.
pub(super) fn set_aside_left_for(
    c: &Connection,
    annotator: i64,
    per_step: u32,
) -> rusqlite::Result<i64> {
    // CROSS JOIN keeps the set-aside steps (a handful) as the outer loop: left to itself the
    // planner walks every unfinished step by `step_fill_by_done` and looks each one up, which
    // made this count most of the step page's time on a large store.
    c.prepare_cached(
        "SELECT count(*) FROM set_aside_steps x CROSS JOIN step_fill f ON f.step_id = x.step_id \
         WHERE f.done < ?2 AND NOT EXISTS (SELECT 1 FROM step_label_counts c \
           WHERE c.step_id = x.step_id AND c.annotator_id = ?1 AND c.n >= c.needed)",
    )?
    .query_row(params![annotator, i64::from(per_step)], |r| r.get(0))
}

fn resolution_row(r: &rusqlite::Row<'_>) -> rusqlite::Result<Resolution> {
    let outcome: String = r.get(2)?;
    Ok(Resolution {
        id: r.get(0)?,
        step_id: r.get(1)?,
        outcome: Outcome::parse(&outcome).ok_or_else(|| {
            rusqlite::Error::FromSqlConversionFailure(
                2,
                rusqlite::types::Type::Text,
                format!("flag_resolutions.outcome {outcome:?}").into(),
            )
        })?,
        reason: r.get(3)?,
        closed_flags: r.get(4)?,
        resolved_by: r.get(5)?,
        resolved_at_ms: r.get(6)?,
    })
}

const RESOLUTION_COLUMNS: &str = "x.id, x.step_id, x.outcome, x.reason, x.closed_flags, \
     a.name, x.resolved_at_ms FROM flag_resolutions x JOIN annotators a ON a.id = x.resolved_by";

fn step_row(c: &Connection, step_id: i64) -> rusqlite::Result<Option<FlaggedStep>> {
    c.prepare_cached(
        "SELECT s.id, e.episode_id, \
           (SELECT count(*) FROM steps p WHERE p.episode_id = s.episode_id AND p.step <= s.step), \
           (SELECT count(*) FROM steps p WHERE p.episode_id = s.episode_id), \
           e.question, e.category \
         FROM steps s JOIN episodes e ON e.id = s.episode_id WHERE s.id = ?",
    )?
    .query_row([step_id], |r| {
        Ok(FlaggedStep {
            step_id: r.get(0)?,
            episode_id: r.get(1)?,
            position: (r.get(2)?, r.get(3)?),
            question: r.get(4)?,
            category: r.get(5)?,
            flags: Vec::new(),
            set_aside: None,
        })
    })
    .optional()
}

fn open_flags_of(c: &Connection, step_id: i64) -> rusqlite::Result<Vec<FlagNote>> {
    c.prepare_cached(
        "SELECT a.name, fl.reason, fl.created_at_ms FROM flags fl \
         JOIN annotators a ON a.id = fl.annotator_id \
         WHERE fl.step_id = ? AND fl.resolved_at_ms IS NULL ORDER BY fl.created_at_ms, a.name",
    )?
    .query_map([step_id], |r| {
        Ok(FlagNote {
            annotator: r.get(0)?,
            reason: r.get(1)?,
            created_at_ms: r.get(2)?,
        })
    })?
    .collect()
}

fn resolution_of(c: &Connection, id: i64) -> rusqlite::Result<Resolution> {
    c.prepare_cached(&format!("SELECT {RESOLUTION_COLUMNS} WHERE x.id = ?"))?
        .query_row([id], resolution_row)
}

fn report(c: &Connection) -> rusqlite::Result<FlagsReport> {
    let open_ids: Vec<i64> = c
        .prepare_cached(
            "SELECT step_id FROM flags WHERE resolved_at_ms IS NULL \
             GROUP BY step_id ORDER BY min(created_at_ms), step_id LIMIT ?",
        )?
        .query_map([LISTED], |r| r.get(0))?
        .collect::<rusqlite::Result<_>>()?;
    let aside: Vec<(i64, i64)> = c
        .prepare_cached(
            "SELECT step_id, resolution_id FROM set_aside_steps ORDER BY resolution_id DESC LIMIT ?",
        )?
        .query_map([LISTED], |r| Ok((r.get(0)?, r.get(1)?)))?
        .collect::<rusqlite::Result<_>>()?;
    let aside_of: std::collections::HashMap<i64, i64> = aside.iter().copied().collect();
    let mut out = FlagsReport::default();
    for id in open_ids {
        if let Some(mut s) = step_row(c, id)? {
            s.flags = open_flags_of(c, id)?;
            if let Some(&r) = aside_of.get(&id) {
                s.set_aside = Some(resolution_of(c, r)?);
            }
            out.open.push(s);
        }
    }
    for (id, r) in aside {
        if let Some(mut s) = step_row(c, id)? {
            s.flags = open_flags_of(c, id)?;
            s.set_aside = Some(resolution_of(c, r)?);
            out.set_aside.push(s);
        }
    }
    out.resolved = c
        .prepare_cached(&format!(
            "SELECT {RESOLUTION_COLUMNS} ORDER BY x.id DESC LIMIT ?"
        ))?
        .query_map([LISTED], resolution_row)?
        .collect::<rusqlite::Result<_>>()?;
    Ok(out)
}

/// Resolves a step's flags inside the caller's write transaction (see [`Store::resolve_flags`]).
fn resolve_in(
    c: &Connection,
    step_id: i64,
    by: i64,
    outcome: Outcome,
    reason: Option<&str>,
    now: i64,
) -> Result<Resolution, FlagError> {
    let live: Option<Role> = c
        .prepare_cached("SELECT role FROM annotators WHERE id = ? AND revoked_at_ms IS NULL")?
        .query_row([by], |r| r.get(0))
        .optional()?;
    if !live.is_some_and(Role::reviews) {
        return Err(FlagError::NotAllowed);
    }
    if step_row(c, step_id)?.is_none() {
        return Err(FlagError::Missing);
    }
    let open = open_flags_of(c, step_id)?;
    let aside: bool = c
        .prepare_cached("SELECT EXISTS (SELECT 1 FROM set_aside_steps WHERE step_id = ?)")?
        .query_row([step_id], |r| r.get(0))?;
    match outcome {
        Outcome::Requeued if open.is_empty() && !aside => {
            return Err(FlagError::Nothing(
                "this step has no open flag and is not set aside",
            ));
        }
        Outcome::SetAside if open.is_empty() => {
            return Err(FlagError::Nothing(if aside {
                "this step is set aside already"
            } else {
                "this step has no open flag"
            }));
        }
        _ => {}
    }
    let closed: String = open
        .iter()
        .map(|f| format!("{}: {}", f.annotator, f.reason))
        .collect::<Vec<_>>()
        .join("\n");
    c.prepare_cached(
        "INSERT INTO flag_resolutions (step_id, outcome, reason, closed_flags, resolved_by, resolved_at_ms) \
         VALUES (?, ?, ?, ?, ?, ?)",
    )?
    .execute(params![step_id, outcome.as_str(), reason, closed, by, now])?;
    let id = c.last_insert_rowid();
    c.prepare_cached(
        "UPDATE flags SET resolved_at_ms = ?, resolution_id = ? \
         WHERE step_id = ? AND resolved_at_ms IS NULL",
    )?
    .execute(params![now, id, step_id])?;
    match outcome {
        Outcome::Requeued => {
            c.prepare_cached("DELETE FROM set_aside_steps WHERE step_id = ?")?
                .execute([step_id])?;
        }
        Outcome::SetAside => {
            c.prepare_cached(
                "INSERT INTO set_aside_steps (step_id, resolution_id) VALUES (?, ?) \
                 ON CONFLICT (step_id) DO UPDATE SET resolution_id = excluded.resolution_id",
            )?
            .execute(params![step_id, id])?;
        }
    }
    Ok(resolution_of(c, id)?)
}

/// Checks a set-aside reason: trimmed, non-empty, at most [`MAX_REASON_CHARS`]. `None` (or
/// blank) is fine for back to the queue, where a given reason is kept as a comment.
pub fn checked_reason(outcome: Outcome, reason: Option<&str>) -> Result<Option<String>, FlagError> {
    let reason = reason.map(str::trim).filter(|r| !r.is_empty());
    if let Some(r) = reason
        && r.chars().count() > MAX_REASON_CHARS
    {
        return Err(FlagError::ReasonTooLong);
    }
    if outcome == Outcome::SetAside && reason.is_none() {
        return Err(FlagError::NoReason);
    }
    Ok(reason.map(str::to_string))
}

/// The flags page's reads and its one write (on the engine).
impl Store {
    /// Open flags, set-aside steps and the latest resolutions, in one snapshot.
    pub async fn flags_report(&self) -> Result<FlagsReport, StoreError> {
        self.read(report).await
    }

    /// Resolves every open flag of a step, as the account `by` (an active adjudicator or
    /// admin): back to the queue, or set aside with a reason (see the module docs). One synced
    /// write: the resolution row, the flags it closes and the set-aside mark together.
    pub async fn resolve_flags(
        &self,
        step_id: i64,
        by: i64,
        outcome: Outcome,
        reason: Option<&str>,
    ) -> Result<Resolution, FlagError> {
        let reason = checked_reason(outcome, reason)?;
        self.engine()
            .write(move |c, now| resolve_in(c, step_id, by, outcome, reason.as_deref(), now))
            .await
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_set_aside_needs_a_bounded_reason_and_requeue_does_not() {
        assert!(matches!(
            checked_reason(Outcome::SetAside, Some("  ")),
            Err(FlagError::NoReason)
        ));
        assert!(matches!(
            checked_reason(Outcome::SetAside, None),
            Err(FlagError::NoReason)
        ));
        assert_eq!(
            checked_reason(Outcome::SetAside, Some(" broken images ")).unwrap(),
            Some("broken images".to_string())
        );
        assert_eq!(checked_reason(Outcome::Requeued, Some("")).unwrap(), None);
        let long = "x".repeat(MAX_REASON_CHARS + 1);
        assert!(matches!(
            checked_reason(Outcome::Requeued, Some(&long)),
            Err(FlagError::ReasonTooLong)
        ));
        assert_eq!(Outcome::parse("set_aside"), Some(Outcome::SetAside));
        assert_eq!(Outcome::parse("requeue"), Some(Outcome::Requeued));
        assert_eq!(Outcome::parse("delete"), None);
    }
}
