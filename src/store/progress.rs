//! How far labelling has come: an annotator's own progress and recent steps, the overall step
//! counts behind the progress bar and `GET /api/progress`, and the admin progress page's
//! figures (per annotator, open flags). The store returns numbers and rows; the pages turn them
//! into text.

use super::sql_types::columns;
use super::{Store, StoreError};
use crate::store::Role;
use rusqlite::Connection;

/// One of an annotator's own saved steps.
#[derive(Debug, Clone)]
pub struct MyStep {
    /// `steps.id`.
    pub step_id: i64,
    /// Episode id.
    pub episode_id: String,
    /// Its position in the episode (1-based, as the step page numbers steps).
    pub step: i64,
    /// The episode's question.
    pub question: String,
    /// Last save (Unix ms).
    pub last_saved_at_ms: i64,
    /// Letters labelled bad, in position order.
    pub bad: Vec<String>,
    /// Letters marked unsure, in position order.
    pub unsure: Vec<String>,
    /// Unsure about the step as a whole.
    pub step_unsure: bool,
    /// The note.
    pub note: Option<String>,
    /// The open flag's reason.
    pub flag: Option<String>,
}

/// The annotator's most recently saved steps, newest first.
fn my_recent(c: &Connection, annotator: i64, limit: i64) -> rusqlite::Result<Vec<MyStep>> {
    c.prepare_cached(
        "SELECT w.step_id, e.episode_id, \
           (SELECT count(*) FROM steps q WHERE q.episode_id = s.episode_id AND q.step <= s.step), \
           e.question, w.last_saved_at_ms, \
           (SELECT json_group_array(letter) FROM (SELECT f.letter FROM frontiers f \
              JOIN labels l ON l.frontier_id = f.id AND l.annotator_id = w.annotator_id \
              WHERE f.step_id = w.step_id AND l.label = 'bad' ORDER BY f.position)) AS bad, \
           (SELECT json_group_array(letter) FROM (SELECT f.letter FROM frontiers f \
              JOIN labels l ON l.frontier_id = f.id AND l.annotator_id = w.annotator_id \
              WHERE f.step_id = w.step_id AND l.unsure = 1 ORDER BY f.position)) AS unsure, \
           COALESCE(n.unsure, 0), n.note, fl.reason \
         FROM step_work w JOIN steps s ON s.id = w.step_id JOIN episodes e ON e.id = s.episode_id \
         LEFT JOIN step_notes n ON n.step_id = w.step_id AND n.annotator_id = w.annotator_id \
         LEFT JOIN flags fl ON fl.step_id = w.step_id AND fl.annotator_id = w.annotator_id \
              AND fl.resolved_at_ms IS NULL \
         WHERE w.annotator_id = ? AND w.last_saved_at_ms IS NOT NULL \
         ORDER BY w.last_saved_at_ms DESC, w.step_id DESC LIMIT ?",
    )?
    .query_map([annotator, limit], |r| {
        // Letters folded by SQLite into a JSON array, in position order.
        let letters = |i: usize| -> rusqlite::Result<Vec<String>> {
            let folded: String = r.get(i)?;
            serde_json::from_str(&folded).map_err(|e| {
                rusqlite::Error::FromSqlConversionFailure(i, rusqlite::types::Type::Text, e.into())
            })
        };
        Ok(MyStep {
            step_id: r.get(0)?,
            episode_id: r.get(1)?,
            step: r.get(2)?,
            question: r.get(3)?,
            last_saved_at_ms: r.get(4)?,
            bad: letters(5)?,
            unsure: letters(6)?,
            step_unsure: r.get(7)?,
            note: r.get(8)?,
            flag: r.get(9)?,
        })
    })?
    .collect()
}

/// This annotator's progress: steps they finished, and steps still open to them (steps that
/// need another annotator and that they have not finished).
#[derive(Debug, Clone, Copy, serde::Serialize, PartialEq, Eq)]
pub struct MyProgress {
    /// Steps finished.
    pub done: i64,
    /// Steps left for them.
    pub left: i64,
}

/// The longest walk [`my_progress_within`] makes on the calling thread (a request's inline read):
/// about a millisecond. Beyond it the step page counts on the engine's read pool instead.
pub(super) const INLINE_PROGRESS_WALK: i64 = 2_000;

fn my_progress(c: &Connection, annotator: i64, per_step: u32) -> rusqlite::Result<MyProgress> {
    Ok(my_progress_within(c, annotator, per_step, i64::MAX)?.expect("no walk limit"))
}

/// [`my_progress`], or `None` when the walk it needs is longer than `max_walk` steps.
pub(super) fn my_progress_within(
    c: &Connection,
    annotator: i64,
    per_step: u32,
    max_walk: i64,
) -> rusqlite::Result<Option<MyProgress>> {
    // "Left for you": the steps still needing someone (the fill histogram, a few rows) less the
    // ones among them this annotator finished. Those are counted by walking the smaller of two
    // sets: the annotator's finished steps (migration 0007 keeps their number) or the partly
    // filled steps; so the page's cost no longer grows with an annotator's history.
    let (done, needing, partial): (i64, i64, i64) = c
        .prepare_cached(
            "SELECT COALESCE((SELECT steps FROM annotator_done WHERE annotator_id = ?1), 0), \
               (SELECT COALESCE(sum(steps), 0) FROM fill_histogram WHERE done < ?2), \
               (SELECT COALESCE(sum(steps), 0) FROM fill_histogram WHERE done > 0 AND done < ?2)",
        )?
        .query_row([annotator, i64::from(per_step)], |r| {
            Ok((r.get(0)?, r.get(1)?, r.get(2)?))
        })?;
    if done.min(partial) > max_walk {
        return Ok(None);
    }
    let mine_needing: i64 = if done <= partial {
        c.prepare_cached(
            "SELECT count(*) FROM step_label_counts c JOIN step_fill f ON f.step_id = c.step_id \
             WHERE c.annotator_id = ?1 AND c.n >= c.needed AND f.done < ?2",
        )?
        .query_row([annotator, i64::from(per_step)], |r| r.get(0))?
    } else {
        c.prepare_cached(
            "SELECT count(*) FROM step_fill f CROSS JOIN step_label_counts c \
               ON c.step_id = f.step_id AND c.annotator_id = ?1 AND c.n >= c.needed \
             WHERE f.done > 0 AND f.done < ?2",
        )?
        .query_row([annotator, i64::from(per_step)], |r| r.get(0))?
    };
    // Set-aside steps are handed out to nobody: not left for anyone.
    let aside = super::flags::set_aside_left_for(c, annotator, per_step)?;
    Ok(Some(MyProgress {
        done,
        left: needing - mine_needing - aside,
    }))
}

/// Counts behind the progress bar and `GET /api/progress`.
#[derive(Debug, Clone, Copy, serde::Serialize)]
pub struct Counts {
    /// Steps in the store.
    pub steps: i64,
    /// Steps finished by `per_step` annotators.
    pub steps_done: i64,
    /// Steps finished by some but fewer than `per_step` annotators.
    pub steps_partial: i64,
    /// Steps nobody finished.
    pub steps_untouched: i64,
}

/// Overall step counts.
fn counts(c: &Connection, per_step: u32) -> rusqlite::Result<Counts> {
    let (steps, done, partial): (i64, i64, i64) = c
        .prepare_cached(
            // The histogram of migration 0004: a few rows, whatever the store's size.
            "SELECT COALESCE(sum(steps), 0), \
                    COALESCE(sum(CASE WHEN done >= ?1 THEN steps END), 0), \
                    COALESCE(sum(CASE WHEN done > 0 AND done < ?1 THEN steps END), 0) \
             FROM fill_histogram",
        )?
        .query_row([i64::from(per_step)], |r| {
            Ok((r.get(0)?, r.get(1)?, r.get(2)?))
        })?;
    Ok(Counts {
        steps,
        steps_done: done,
        steps_partial: partial,
        steps_untouched: steps - done - partial,
    })
}

/// Steps this annotator has finished.
fn my_done(c: &Connection, annotator: i64) -> rusqlite::Result<i64> {
    c.prepare_cached(
        "SELECT COALESCE((SELECT steps FROM annotator_done WHERE annotator_id = ?), 0)",
    )?
    .query_row([annotator], |r| r.get(0))
}

/// One annotator's row on the progress page.
#[derive(Debug, Clone)]
pub struct AnnotatorStats {
    /// Account name.
    pub name: String,
    /// Role.
    pub role: Role,
    /// Steps finished.
    pub steps_done: i64,
    /// Frontier labels held.
    pub labels: i64,
    /// Seconds from opening to first save, summed.
    pub seconds_total: f64,
    /// Median seconds per step (opening to first save), if any step was saved.
    pub median_seconds: Option<f64>,
    /// Revoked?
    pub revoked: bool,
}

/// Per-annotator figures for the progress page.
fn annotator_stats(c: &Connection) -> rusqlite::Result<Vec<AnnotatorStats>> {
    let mut rows: Vec<(i64, AnnotatorStats)> = c
        .prepare_cached(
            "SELECT a.id, a.name, a.role, \
               COALESCE((SELECT steps FROM annotator_done d WHERE d.annotator_id = a.id), 0) AS steps_done, \
               (SELECT count(*) FROM labels l WHERE l.annotator_id = a.id) AS labels, \
               COALESCE((SELECT sum(seconds_spent) FROM step_work w WHERE w.annotator_id = a.id), 0.0) AS seconds_total, \
               (a.revoked_at_ms IS NOT NULL) AS revoked \
             FROM annotators a WHERE a.role <> 'admin' ORDER BY a.name",
        )?
        .query_map([], |r| {
            Ok((
                r.get(0)?,
                AnnotatorStats {
                    name: r.get(1)?,
                    role: r.get(2)?,
                    steps_done: r.get(3)?,
                    labels: r.get(4)?,
                    seconds_total: r.get(5)?,
                    median_seconds: None,
                    revoked: r.get(6)?,
                },
            ))
        })?
        .collect::<rusqlite::Result<_>>()?;
    let mut secs = c.prepare_cached(
        "SELECT seconds_spent FROM step_work WHERE annotator_id = ? AND seconds_spent IS NOT NULL \
         ORDER BY seconds_spent",
    )?;
    for (id, row) in &mut rows {
        let v: Vec<f64> = secs
            .query_map([*id], |r| r.get(0))?
            .collect::<rusqlite::Result<_>>()?;
        row.median_seconds = median_sorted(&v);
    }
    Ok(rows.into_iter().map(|(_, r)| r).collect())
}

/// Median of a sorted slice.
pub fn median_sorted(v: &[f64]) -> Option<f64> {
    match v.len() {
        0 => None,
        n if n % 2 == 1 => Some(v[n / 2]),
        n => Some((v[n / 2 - 1] + v[n / 2]) / 2.0),
    }
}

/// An open flag for the progress page.
#[derive(Debug, Clone)]
pub struct FlagRow {
    /// `steps.id`.
    pub step_id: i64,
    /// Episode id.
    pub episode_id: String,
    /// Step index.
    pub step: i64,
    /// Who flagged.
    pub annotator: String,
    /// Why.
    pub reason: String,
    /// When (Unix ms).
    pub created_at_ms: i64,
}

/// Unresolved flags, newest first.
fn open_flags(c: &Connection) -> rusqlite::Result<Vec<FlagRow>> {
    c.prepare_cached(
        "SELECT fl.step_id, e.episode_id, s.step, a.name AS annotator, fl.reason, fl.created_at_ms \
         FROM flags fl JOIN steps s ON s.id = fl.step_id JOIN episodes e ON e.id = s.episode_id \
         JOIN annotators a ON a.id = fl.annotator_id \
         WHERE fl.resolved_at_ms IS NULL ORDER BY fl.created_at_ms DESC LIMIT 500",
    )?
    .query_map(
        [],
        columns!(FlagRow {
            step_id,
            episode_id,
            step,
            annotator,
            reason,
            created_at_ms
        }),
    )?
    .collect()
}

/// Everything the admin progress page shows, read in one snapshot.
#[derive(Debug, Clone)]
pub struct LabellingStats {
    /// Overall counts.
    pub counts: Counts,
    /// One row per annotator and adjudicator, by name.
    pub annotators: Vec<AnnotatorStats>,
    /// Unresolved flags, newest first (at most 500).
    pub flags: Vec<FlagRow>,
}

/// Progress figures (all reads of the engine).
impl Store {
    /// This annotator's progress (see [`MyProgress`]).
    pub async fn my_progress(
        &self,
        annotator: i64,
        per_step: u32,
    ) -> Result<MyProgress, StoreError> {
        self.read(move |c| my_progress(c, annotator, per_step))
            .await
    }

    /// Steps this annotator has finished.
    pub async fn steps_done_by(&self, annotator: i64) -> Result<i64, StoreError> {
        self.read(move |c| my_done(c, annotator)).await
    }

    /// Overall step counts.
    pub async fn counts(&self, per_step: u32) -> Result<Counts, StoreError> {
        self.read(move |c| counts(c, per_step)).await
    }

    /// Overall step counts and this annotator's progress, in one snapshot.
    pub async fn counts_with_mine(
        &self,
        annotator: i64,
        per_step: u32,
    ) -> Result<(Counts, MyProgress), StoreError> {
        self.read(move |c| Ok((counts(c, per_step)?, my_progress(c, annotator, per_step)?)))
            .await
    }

    /// The annotator's most recently saved steps, newest first, at most `limit`.
    pub async fn recent_steps(
        &self,
        annotator: i64,
        limit: i64,
    ) -> Result<Vec<MyStep>, StoreError> {
        self.read(move |c| my_recent(c, annotator, limit)).await
    }

    /// Everything the admin progress page shows.
    pub async fn progress_report(&self, per_step: u32) -> Result<LabellingStats, StoreError> {
        self.read(move |c| {
            Ok(LabellingStats {
                counts: counts(c, per_step)?,
                annotators: annotator_stats(c)?,
                flags: open_flags(c)?,
            })
        })
        .await
    }
}

#[cfg(test)]
mod tests {
    use super::median_sorted;

    #[test]
    fn median() {
        assert_eq!(median_sorted(&[]), None);
        assert_eq!(median_sorted(&[3.0]), Some(3.0));
        assert_eq!(median_sorted(&[1.0, 3.0]), Some(2.0));
        assert_eq!(median_sorted(&[1.0, 2.0, 10.0]), Some(2.0));
    }
}
