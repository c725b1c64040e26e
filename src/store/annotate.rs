//! What an annotator may see of a step, and saving their labels: one transaction per save that
//! upserts every frontier's label, appends history rows for changes only, records the work time
//! and sets or clears the flag. Blind by construction: nothing here reads logits, scores,
//! distances, the answer or another annotator's labels into a view.

use super::queue::{self, Access};
use super::sql_types::columns;
use super::{Store, StoreError};
use crate::calib::policy::Label;
use crate::store::Role;
use rusqlite::{Connection, OptionalExtension, params};
use std::collections::BTreeMap;

/// A step as its annotator may see it.
#[derive(Debug, Clone)]
pub struct StepView {
    /// `steps.id`.
    pub step_id: i64,
    /// The logger's episode id.
    pub episode_id: String,
    /// Step index within the episode.
    pub step: i64,
    /// The question.
    pub question: String,
    /// Question category.
    pub category: Option<String>,
    /// SHA-256 of the rendered map, if any.
    pub map_sha256: Option<String>,
    /// Frontiers in position (letter) order.
    pub frontiers: Vec<FrontierView>,
    /// This annotator's own labels, by letter.
    pub labels: BTreeMap<String, Label>,
    /// This annotator's flag reason, if flagged.
    pub flag: Option<String>,
}

/// One frontier card.
#[derive(Debug, Clone)]
pub struct FrontierView {
    /// `frontiers.id`.
    pub id: i64,
    /// Letter shown to the VLM.
    pub letter: String,
    /// Snapshot image hash.
    pub image_sha256: String,
    /// Whether a thumbnail exists.
    pub has_thumb: bool,
}

/// Loads the blind view of a step for one annotator (no access check: see
/// [`Store::open_step`]).
fn step_view(c: &Connection, step_id: i64, annotator: i64) -> rusqlite::Result<Option<StepView>> {
    let Some(mut view) = c
        .prepare_cached(
            "SELECT s.id, e.episode_id, s.step, e.question, e.category, s.map_sha256 \
             FROM steps s JOIN episodes e ON e.id = s.episode_id WHERE s.id = ?",
        )?
        .query_row([step_id], columns!(StepView { step_id, episode_id, step, question, category, map_sha256; frontiers: Vec::new(), labels: BTreeMap::new(), flag: None }))
        .optional()?
    else {
        return Ok(None);
    };
    view.frontiers = c
        .prepare_cached(
            "SELECT f.id, f.letter, f.image_sha256, (i.thumb_sha256 IS NOT NULL) AS has_thumb \
             FROM frontiers f LEFT JOIN images i ON i.sha256 = f.image_sha256 \
             WHERE f.step_id = ? ORDER BY f.position",
        )?
        .query_map(
            [step_id],
            columns!(FrontierView {
                id,
                letter,
                image_sha256,
                has_thumb
            }),
        )?
        .collect::<rusqlite::Result<_>>()?;
    view.labels = c
        .prepare_cached(
            // CROSS JOIN keeps the step's frontiers as the outer loop: the planner would otherwise
            // walk every label of the annotator (O(their work) per page instead of O(frontiers)).
            "SELECT f.letter, l.label FROM frontiers f CROSS JOIN labels l \
             ON l.frontier_id = f.id WHERE f.step_id = ? AND l.annotator_id = ?",
        )?
        .query_map([step_id, annotator], |r| Ok((r.get(0)?, r.get(1)?)))?
        .collect::<rusqlite::Result<_>>()?;
    view.flag = c
        .prepare_cached(
            "SELECT reason FROM flags WHERE step_id = ? AND annotator_id = ? \
             AND resolved_at_ms IS NULL",
        )?
        .query_row([step_id, annotator], |r| r.get(0))
        .optional()?;
    Ok(Some(view))
}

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

/// Why a save was refused.
#[derive(Debug, thiserror::Error)]
pub enum SaveError {
    /// No such step.
    #[error("no such step")]
    Missing,
    /// The step has every annotator it needs, and this one is not among them.
    #[error("this step already has all the annotators it needs")]
    Full,
    /// A listed letter is not a frontier of the step.
    #[error("step has no frontier {0:?}")]
    UnknownFrontier(String),
    /// The flag reason is too long.
    #[error("flag reason longer than 500 characters")]
    FlagTooLong,
    /// Database failure.
    #[error(transparent)]
    Db(#[from] StoreError),
}

impl From<rusqlite::Error> for SaveError {
    fn from(e: rusqlite::Error) -> Self {
        SaveError::Db(e.into())
    }
}

/// The result of a save.
#[derive(Debug, Clone)]
pub struct Saved {
    /// Labels now stored, by letter.
    pub labels: BTreeMap<String, Label>,
    /// The flag now stored.
    pub flag: Option<String>,
    /// How many labels changed (history rows appended).
    pub changed: usize,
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
    /// Flag reason to set, or `None` to clear.
    pub flag: Option<String>,
    /// Where the write came from.
    pub source: Source,
}

/// Saves an annotator's labels for every frontier of a step (listed letters bad, the rest not
/// bad) and sets (`Some`) or clears (`None`) their flag, inside the caller's write transaction
/// (the engine runs it in a savepoint of a group commit). Idempotent.
pub(super) fn save_in(c: &Connection, req: &SaveRequest, now: i64) -> Result<Saved, SaveError> {
    let (step_id, annotator, per_step, bad, source) = (
        req.step_id,
        req.annotator,
        req.per_step,
        &req.bad[..],
        req.source,
    );
    let flag = req.flag.as_deref().map(str::trim).filter(|f| !f.is_empty());
    if flag.is_some_and(|f| f.chars().count() > 500) {
        return Err(SaveError::FlagTooLong);
    }
    match queue::access(c, step_id, annotator, per_step, now)? {
        Access::Missing => return Err(SaveError::Missing),
        Access::Full => return Err(SaveError::Full),
        Access::Mine | Access::Leased | Access::Free => {}
    }
    let current: Vec<(i64, String, Option<Label>)> = c
        .prepare_cached(
            "SELECT f.id, f.letter, l.label FROM frontiers f \
             LEFT JOIN labels l ON l.frontier_id = f.id AND l.annotator_id = ? \
             WHERE f.step_id = ? ORDER BY f.position",
        )?
        .query_map([annotator, step_id], |r| {
            Ok((r.get(0)?, r.get(1)?, r.get(2)?))
        })?
        .collect::<rusqlite::Result<_>>()?;
    if let Some(unknown) = bad
        .iter()
        .find(|b| !current.iter().any(|(_, l, _)| l == *b))
    {
        return Err(SaveError::UnknownFrontier(unknown.clone()));
    }
    let mut labels = BTreeMap::new();
    let mut changes = Vec::new();
    for (fid, letter, old) in &current {
        let new = if bad.contains(letter) {
            Label::Bad
        } else {
            Label::NotBad
        };
        if *old != Some(new) {
            changes.push(
                serde_json::json!({"f": fid, "o": old.map(Label::as_str), "n": new.as_str()}),
            );
        }
        labels.insert(letter.clone(), new);
    }
    let changed = changes.len();
    if changed > 0 {
        // Two statements for the whole step, whatever its size: the changed labels and their
        // history rows, from one JSON array of {f: frontier, o: old, n: new}.
        let changes = serde_json::Value::Array(changes).to_string();
        c.prepare_cached(
            "INSERT INTO labels (frontier_id, annotator_id, label, updated_at_ms) \
             SELECT json_extract(value, '$.f'), ?, json_extract(value, '$.n'), ? \
             FROM json_each(?) WHERE true \
             ON CONFLICT (frontier_id, annotator_id) DO UPDATE \
             SET label = excluded.label, updated_at_ms = excluded.updated_at_ms",
        )?
        .execute(params![annotator, now, &changes])?;
        c.prepare_cached(
            "INSERT INTO label_history (frontier_id, annotator_id, old_label, new_label, source, changed_at_ms) \
             SELECT json_extract(value, '$.f'), ?, json_extract(value, '$.o'), json_extract(value, '$.n'), ?, ? \
             FROM json_each(?)",
        )?
        .execute(params![annotator, source.as_str(), now, &changes])?;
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
    // Finished: the lease has done its job; the slot is now held by the labels themselves.
    c.prepare_cached("DELETE FROM step_leases WHERE step_id = ? AND annotator_id = ?")?
        .execute([step_id, annotator])?;
    Ok(Saved {
        labels,
        flag: flag.map(str::to_string),
        changed,
    })
}

/// One of an annotator's own saved steps.
#[derive(Debug, Clone)]
pub struct MyStep {
    /// `steps.id`.
    pub step_id: i64,
    /// Episode id.
    pub episode_id: String,
    /// Step index.
    pub step: i64,
    /// Last save (Unix ms).
    pub last_saved_at_ms: i64,
    /// Letters labelled bad, comma separated.
    pub bad: String,
}

/// The annotator's most recently saved steps, newest first.
fn my_recent(c: &Connection, annotator: i64, limit: i64) -> rusqlite::Result<Vec<MyStep>> {
    c.prepare_cached(
        "SELECT w.step_id, e.episode_id, s.step, w.last_saved_at_ms, \
           COALESCE((SELECT group_concat(letter, ', ') FROM (SELECT f.letter FROM frontiers f \
              JOIN labels l ON l.frontier_id = f.id AND l.annotator_id = w.annotator_id \
              WHERE f.step_id = w.step_id AND l.label = 'bad' ORDER BY f.position)), '') AS bad \
         FROM step_work w JOIN steps s ON s.id = w.step_id JOIN episodes e ON e.id = s.episode_id \
         WHERE w.annotator_id = ? AND w.last_saved_at_ms IS NOT NULL \
         ORDER BY w.last_saved_at_ms DESC, w.step_id DESC LIMIT ?",
    )?
    .query_map(
        [annotator, limit],
        columns!(MyStep {
            step_id,
            episode_id,
            step,
            last_saved_at_ms,
            bad
        }),
    )?
    .collect()
}

/// The annotator's step saved just before `current` (or their latest one when `current` is not
/// saved yet): where `Backspace` goes.
fn previous_step(c: &Connection, annotator: i64, current: i64) -> rusqlite::Result<Option<i64>> {
    c.prepare_cached(
        "SELECT w.step_id FROM step_work w \
         WHERE w.annotator_id = ?1 AND w.step_id <> ?2 AND w.last_saved_at_ms IS NOT NULL \
           AND w.last_saved_at_ms <= COALESCE((SELECT last_saved_at_ms FROM step_work \
               WHERE annotator_id = ?1 AND step_id = ?2), 9223372036854775807) \
         ORDER BY w.last_saved_at_ms DESC, w.step_id DESC LIMIT 1",
    )?
    .query_row([annotator, current], |r| r.get(0))
    .optional()
}

/// One row of an annotator's own label history.
#[derive(Debug, Clone)]
pub struct HistoryRow {
    /// Frontier letter.
    pub letter: String,
    /// Previous label (none for the first).
    pub old_label: Option<Label>,
    /// New label.
    pub new_label: Label,
    /// `web`, `api` or `import`.
    pub source: String,
    /// When (Unix ms).
    pub changed_at_ms: i64,
}

/// The annotator's own history on one step, newest first.
fn my_history(c: &Connection, step_id: i64, annotator: i64) -> rusqlite::Result<Vec<HistoryRow>> {
    c.prepare_cached(
        // Frontiers of the step first (CROSS JOIN fixes the order), as in `step_view`.
        "SELECT f.letter, h.old_label, h.new_label, h.source, h.changed_at_ms \
         FROM frontiers f CROSS JOIN label_history h ON h.frontier_id = f.id \
         WHERE f.step_id = ? AND h.annotator_id = ? ORDER BY h.id DESC",
    )?
    .query_map(
        [step_id, annotator],
        columns!(HistoryRow {
            letter,
            old_label,
            new_label,
            source,
            changed_at_ms
        }),
    )?
    .collect()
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
        "SELECT count(*) FROM step_label_counts WHERE annotator_id = ? AND n >= needed",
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
               (SELECT count(*) FROM step_label_counts c WHERE c.annotator_id = a.id AND c.n >= c.needed) AS steps_done, \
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

/// Everything the step page shows, read in one snapshot.
#[derive(Debug, Clone)]
pub struct StepPage {
    /// The blind view of the step.
    pub view: StepView,
    /// Where `Backspace` goes: the annotator's step saved before this one.
    pub previous: Option<i64>,
    /// The annotator's own history on the step, newest first.
    pub history: Vec<HistoryRow>,
    /// Steps the annotator has finished.
    pub my_done: i64,
    /// Overall counts.
    pub counts: Counts,
}

/// Everything the admin progress page shows, read in one snapshot.
#[derive(Debug, Clone)]
pub struct ProgressReport {
    /// Overall counts.
    pub counts: Counts,
    /// One row per annotator and adjudicator, by name.
    pub annotators: Vec<AnnotatorStats>,
    /// Unresolved flags, newest first (at most 500).
    pub flags: Vec<FlagRow>,
}

/// The labelling pages and the JSON API (all on the engine).
impl Store {
    /// Saves an annotator's labels through the group commit (see [`save_in`]); answers once the
    /// save is durable.
    pub async fn save_labels(&self, req: SaveRequest) -> Result<Saved, SaveError> {
        self.engine()
            .write(move |c, now| save_in(c, &req, now))
            .await
    }

    /// Opens a step for an annotator (see [`Store::open_step`]) and, when they may work on it,
    /// loads what `load` reads of it. In the common case (their own step, or one `next` leased
    /// them) the check and the load are one read, one snapshot; a step with a free slot is
    /// leased through the group commit first.
    async fn open_and_load<T: Send + 'static>(
        &self,
        step_id: i64,
        annotator: i64,
        per_step: u32,
        load: impl Fn(&Connection) -> rusqlite::Result<Option<T>> + Send + Clone + 'static,
    ) -> Result<(Access, Option<T>), StoreError> {
        let now = super::now_ms();
        let first = load.clone();
        let (a, loaded) = self.read_inline(move |c| {
            let a = queue::access(c, step_id, annotator, per_step, now)?;
            let loaded = match a {
                Access::Mine | Access::Leased => first(c)?,
                Access::Free | Access::Full | Access::Missing => None,
            };
            Ok((a, loaded))
        })?;
        if a != Access::Free {
            return Ok((a, loaded));
        }
        let a = self.open_step(step_id, annotator, per_step).await?;
        let loaded = match a {
            Access::Full | Access::Missing => None,
            Access::Mine | Access::Leased | Access::Free => self.read(load).await?,
        };
        Ok((a, loaded))
    }

    /// Opens a step for an annotator ([`Store::open_step`]) and loads everything the step page
    /// shows when they may work on it (`None` otherwise, or when the step has vanished).
    pub async fn open_step_page(
        &self,
        step_id: i64,
        annotator: i64,
        per_step: u32,
    ) -> Result<(Access, Option<StepPage>), StoreError> {
        self.open_and_load(step_id, annotator, per_step, move |c| {
            let Some(view) = step_view(c, step_id, annotator)? else {
                return Ok(None);
            };
            Ok(Some(StepPage {
                view,
                previous: previous_step(c, annotator, step_id)?,
                history: my_history(c, step_id, annotator)?,
                my_done: my_done(c, annotator)?,
                counts: counts(c, per_step)?,
            }))
        })
        .await
    }

    /// Opens a step for an annotator ([`Store::open_step`]) and loads its blind view when they
    /// may work on it (`GET /api/steps/{id}`).
    pub async fn open_step_view(
        &self,
        step_id: i64,
        annotator: i64,
        per_step: u32,
    ) -> Result<(Access, Option<StepView>), StoreError> {
        self.open_and_load(step_id, annotator, per_step, move |c| {
            step_view(c, step_id, annotator)
        })
        .await
    }

    /// The view of the step `next` would most likely hand out after `after` (not leased): what
    /// the page prefetches.
    pub async fn peek_next_view(
        &self,
        annotator: i64,
        per_step: u32,
        after: i64,
    ) -> Result<Option<StepView>, StoreError> {
        self.read(move |c| {
            let now = super::now_ms();
            match queue::peek_after(c, annotator, per_step, after, now)? {
                Some(next) => step_view(c, next, annotator),
                None => Ok(None),
            }
        })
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

    /// Overall step counts and this annotator's finished steps, in one snapshot.
    pub async fn counts_with_mine(
        &self,
        annotator: i64,
        per_step: u32,
    ) -> Result<(Counts, i64), StoreError> {
        self.read(move |c| Ok((counts(c, per_step)?, my_done(c, annotator)?)))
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

    /// The MIME type of a stored image, `None` when no image has this hash.
    pub async fn image_mime(&self, sha256: &str) -> Result<Option<String>, StoreError> {
        self.read_inline(|c| {
            c.prepare_cached("SELECT mime FROM images WHERE sha256 = ?")?
                .query_row([sha256], |r| r.get(0))
                .optional()
        })
    }

    /// Whether the image with this hash has a stored thumbnail.
    pub async fn has_thumb(&self, sha256: &str) -> Result<bool, StoreError> {
        self.read_inline(|c| {
            let t: Option<Option<String>> = c
                .prepare_cached("SELECT thumb_sha256 FROM images WHERE sha256 = ?")?
                .query_row([sha256], |r| r.get(0))
                .optional()?;
            Ok(matches!(t, Some(Some(_))))
        })
    }

    /// Everything the admin progress page shows.
    pub async fn progress_report(&self, per_step: u32) -> Result<ProgressReport, StoreError> {
        self.read(move |c| {
            Ok(ProgressReport {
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
