//! What an annotator may see of a step, and saving their labels: one transaction per save that
//! upserts every frontier's label, appends history rows for changes only, records the work time
//! and sets or clears the flag. Blind by construction: nothing here reads logits, scores,
//! distances, the answer or another annotator's labels into a view.

use crate::store::now_ms;
use crate::store::queue::{self, Access};
use sqlx::SqlitePool;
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
    pub labels: BTreeMap<String, String>,
    /// This annotator's flag reason, if flagged.
    pub flag: Option<String>,
}

/// One frontier card.
#[derive(Debug, Clone, sqlx::FromRow)]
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

#[derive(sqlx::FromRow)]
struct StepRow {
    step_id: i64,
    episode_id: String,
    step: i64,
    question: String,
    category: Option<String>,
    map_sha256: Option<String>,
}

/// Loads the blind view of a step for one annotator (no access check: see [`queue::open`]).
pub async fn step_view(
    pool: &SqlitePool,
    step_id: i64,
    annotator: i64,
) -> Result<Option<StepView>, sqlx::Error> {
    let mut conn = pool.acquire().await?;
    let Some(row) = sqlx::query_as::<_, StepRow>(
        "SELECT s.id AS step_id, e.episode_id, s.step, e.question, e.category, s.map_sha256 \
         FROM steps s JOIN episodes e ON e.id = s.episode_id WHERE s.id = ?",
    )
    .bind(step_id)
    .fetch_optional(&mut *conn)
    .await?
    else {
        return Ok(None);
    };
    let frontiers = sqlx::query_as::<_, FrontierView>(
        "SELECT f.id, f.letter, f.image_sha256, (i.thumb_sha256 IS NOT NULL) AS has_thumb \
         FROM frontiers f LEFT JOIN images i ON i.sha256 = f.image_sha256 \
         WHERE f.step_id = ? ORDER BY f.position",
    )
    .bind(step_id)
    .fetch_all(&mut *conn)
    .await?;
    let labels: Vec<(String, String)> = sqlx::query_as(
        "SELECT f.letter, l.label FROM labels l JOIN frontiers f ON f.id = l.frontier_id \
         WHERE f.step_id = ? AND l.annotator_id = ?",
    )
    .bind(step_id)
    .bind(annotator)
    .fetch_all(&mut *conn)
    .await?;
    let flag: Option<String> = sqlx::query_scalar(
        "SELECT reason FROM flags WHERE step_id = ? AND annotator_id = ? AND resolved_at_ms IS NULL",
    )
    .bind(step_id)
    .bind(annotator)
    .fetch_optional(&mut *conn)
    .await?;
    Ok(Some(StepView {
        step_id: row.step_id,
        episode_id: row.episode_id,
        step: row.step,
        question: row.question,
        category: row.category,
        map_sha256: row.map_sha256,
        frontiers,
        labels: labels.into_iter().collect(),
        flag,
    }))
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
    Db(#[from] sqlx::Error),
}

/// The result of a save.
#[derive(Debug, Clone)]
pub struct Saved {
    /// Labels now stored, by letter.
    pub labels: BTreeMap<String, String>,
    /// The flag now stored.
    pub flag: Option<String>,
    /// How many labels changed (history rows appended).
    pub changed: usize,
}

/// Saves an annotator's labels for every frontier of a step (listed letters bad, the rest not
/// bad) and sets (`Some`) or clears (`None`) their flag, in one transaction. Idempotent.
pub async fn save_labels(
    pool: &SqlitePool,
    step_id: i64,
    annotator: i64,
    per_step: u32,
    bad: &[String],
    flag: Option<&str>,
    source: Source,
) -> Result<Saved, SaveError> {
    let req = SaveRequest {
        step_id,
        annotator,
        per_step,
        bad: bad.to_vec(),
        flag: flag.map(str::to_string),
        source,
    };
    let mut tx = pool.begin_with("BEGIN IMMEDIATE").await?;
    let saved = save_in(&mut tx, &req, now_ms()).await?;
    tx.commit().await?;
    Ok(saved)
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

/// One write for the group committer.
#[derive(Debug, Clone)]
pub enum Write {
    /// Save an annotator's labels for a step.
    Save(SaveRequest),
    /// Hand the annotator their next step, leased to them.
    Next {
        /// The annotator.
        annotator: i64,
        /// Annotators each step needs.
        per_step: u32,
    },
}

/// What one [`Write`] did.
#[derive(Debug)]
pub enum Written {
    /// The save's result.
    Saved(Result<Saved, SaveError>),
    /// The next step (`None`: nothing left), or why it failed.
    Next(Result<Option<i64>, sqlx::Error>),
}

/// Group commit: every write of the batch in its own savepoint inside ONE transaction, so the
/// batch costs one WAL sync however many annotators wrote at once. A write that fails is rolled
/// back to its savepoint and answered with its error; the others still commit. The outer `Err`
/// means the commit itself failed and no write of the batch is durable.
pub async fn write_batch(pool: &SqlitePool, writes: &[Write]) -> Result<Vec<Written>, sqlx::Error> {
    let now = now_ms();
    let mut tx = pool.begin_with("BEGIN IMMEDIATE").await?;
    let mut out = Vec::with_capacity(writes.len());
    for w in writes {
        sqlx::query("SAVEPOINT one_write").execute(&mut *tx).await?;
        let (failed, done) = match w {
            Write::Save(req) => {
                let r = save_in(&mut tx, req, now).await;
                (r.is_err(), Written::Saved(r))
            }
            Write::Next {
                annotator,
                per_step,
            } => {
                let r = queue::next_in(&mut tx, *annotator, *per_step, now).await;
                (r.is_err(), Written::Next(r))
            }
        };
        if failed {
            sqlx::query("ROLLBACK TO one_write")
                .execute(&mut *tx)
                .await?;
        }
        sqlx::query("RELEASE one_write").execute(&mut *tx).await?;
        out.push(done);
    }
    tx.commit().await?;
    Ok(out)
}

/// [`write_batch`] of saves only.
pub async fn save_batch(
    pool: &SqlitePool,
    reqs: &[SaveRequest],
) -> Result<Vec<Result<Saved, SaveError>>, sqlx::Error> {
    let writes: Vec<Write> = reqs.iter().cloned().map(Write::Save).collect();
    Ok(write_batch(pool, &writes)
        .await?
        .into_iter()
        .map(|w| match w {
            Written::Saved(r) => r,
            Written::Next(_) => unreachable!("only saves were queued"),
        })
        .collect())
}

/// The body of a save, inside the caller's write transaction.
async fn save_in(
    tx: &mut sqlx::SqliteConnection,
    req: &SaveRequest,
    now: i64,
) -> Result<Saved, SaveError> {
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
    match queue::access(&mut *tx, step_id, annotator, per_step, now).await? {
        Access::Missing => return Err(SaveError::Missing),
        Access::Full => return Err(SaveError::Full),
        Access::Mine | Access::Leased | Access::Free => {}
    }
    let current: Vec<(i64, String, Option<String>)> = sqlx::query_as(
        "SELECT f.id, f.letter, l.label FROM frontiers f \
         LEFT JOIN labels l ON l.frontier_id = f.id AND l.annotator_id = ? \
         WHERE f.step_id = ? ORDER BY f.position",
    )
    .bind(annotator)
    .bind(step_id)
    .fetch_all(&mut *tx)
    .await?;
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
            "bad"
        } else {
            "not_bad"
        };
        if old.as_deref() != Some(new) {
            changes.push(serde_json::json!({"f": fid, "o": old, "n": new}));
        }
        labels.insert(letter.clone(), new.to_string());
    }
    let changed = changes.len();
    if changed > 0 {
        // Two statements for the whole step, whatever its size: the changed labels and their
        // history rows, from one JSON array of {f: frontier, o: old, n: new}.
        let changes = serde_json::Value::Array(changes).to_string();
        sqlx::query(
            "INSERT INTO labels (frontier_id, annotator_id, label, updated_at_ms) \
             SELECT json_extract(value, '$.f'), ?, json_extract(value, '$.n'), ? \
             FROM json_each(?) WHERE true \
             ON CONFLICT (frontier_id, annotator_id) DO UPDATE \
             SET label = excluded.label, updated_at_ms = excluded.updated_at_ms",
        )
        .bind(annotator)
        .bind(now)
        .bind(&changes)
        .execute(&mut *tx)
        .await?;
        sqlx::query(
            "INSERT INTO label_history (frontier_id, annotator_id, old_label, new_label, source, changed_at_ms) \
             SELECT json_extract(value, '$.f'), ?, json_extract(value, '$.o'), json_extract(value, '$.n'), ?, ? \
             FROM json_each(?)",
        )
        .bind(annotator)
        .bind(source.as_str())
        .bind(now)
        .bind(&changes)
        .execute(&mut *tx)
        .await?;
    }
    // Work time: opened -> first save, the figure behind "median seconds per step".
    sqlx::query(
        "INSERT INTO step_work (step_id, annotator_id, opened_at_ms, first_saved_at_ms, last_saved_at_ms, seconds_spent) \
         VALUES (?1, ?2, ?3, ?3, ?3, 0) \
         ON CONFLICT (step_id, annotator_id) DO UPDATE SET \
           first_saved_at_ms = COALESCE(first_saved_at_ms, excluded.last_saved_at_ms), \
           seconds_spent = COALESCE(seconds_spent, (excluded.last_saved_at_ms - opened_at_ms) / 1000.0), \
           last_saved_at_ms = excluded.last_saved_at_ms",
    )
    .bind(step_id)
    .bind(annotator)
    .bind(now)
    .execute(&mut *tx)
    .await?;
    match flag {
        Some(reason) => {
            sqlx::query(
                "INSERT INTO flags (step_id, annotator_id, reason, created_at_ms) VALUES (?, ?, ?, ?) \
                 ON CONFLICT (step_id, annotator_id) DO UPDATE SET reason = excluded.reason, \
                 created_at_ms = CASE WHEN flags.reason = excluded.reason AND flags.resolved_at_ms IS NULL \
                                      THEN flags.created_at_ms ELSE excluded.created_at_ms END, \
                 resolved_at_ms = NULL",
            )
            .bind(step_id)
            .bind(annotator)
            .bind(reason)
            .bind(now)
            .execute(&mut *tx)
            .await?;
        }
        None => {
            sqlx::query("DELETE FROM flags WHERE step_id = ? AND annotator_id = ?")
                .bind(step_id)
                .bind(annotator)
                .execute(&mut *tx)
                .await?;
        }
    }
    // Finished: the lease has done its job; the slot is now held by the labels themselves.
    sqlx::query("DELETE FROM step_leases WHERE step_id = ? AND annotator_id = ?")
        .bind(step_id)
        .bind(annotator)
        .execute(&mut *tx)
        .await?;
    Ok(Saved {
        labels,
        flag: flag.map(str::to_string),
        changed,
    })
}

/// One of an annotator's own saved steps.
#[derive(Debug, Clone, sqlx::FromRow)]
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
pub async fn my_recent(
    pool: &SqlitePool,
    annotator: i64,
    limit: i64,
) -> Result<Vec<MyStep>, sqlx::Error> {
    sqlx::query_as::<_, MyStep>(
        "SELECT w.step_id, e.episode_id, s.step, w.last_saved_at_ms, \
           COALESCE((SELECT group_concat(letter, ', ') FROM (SELECT f.letter FROM frontiers f \
              JOIN labels l ON l.frontier_id = f.id AND l.annotator_id = w.annotator_id \
              WHERE f.step_id = w.step_id AND l.label = 'bad' ORDER BY f.position)), '') AS bad \
         FROM step_work w JOIN steps s ON s.id = w.step_id JOIN episodes e ON e.id = s.episode_id \
         WHERE w.annotator_id = ? AND w.last_saved_at_ms IS NOT NULL \
         ORDER BY w.last_saved_at_ms DESC, w.step_id DESC LIMIT ?",
    )
    .bind(annotator)
    .bind(limit)
    .fetch_all(pool)
    .await
}

/// The annotator's step saved just before `current` (or their latest one when `current` is not
/// saved yet): where `Backspace` goes.
pub async fn previous_step(
    pool: &SqlitePool,
    annotator: i64,
    current: i64,
) -> Result<Option<i64>, sqlx::Error> {
    sqlx::query_scalar(
        "SELECT w.step_id FROM step_work w \
         WHERE w.annotator_id = ?1 AND w.step_id <> ?2 AND w.last_saved_at_ms IS NOT NULL \
           AND w.last_saved_at_ms <= COALESCE((SELECT last_saved_at_ms FROM step_work \
               WHERE annotator_id = ?1 AND step_id = ?2), 9223372036854775807) \
         ORDER BY w.last_saved_at_ms DESC, w.step_id DESC LIMIT 1",
    )
    .bind(annotator)
    .bind(current)
    .fetch_optional(pool)
    .await
}

/// One row of an annotator's own label history.
#[derive(Debug, Clone, sqlx::FromRow)]
pub struct HistoryRow {
    /// Frontier letter.
    pub letter: String,
    /// Previous label (none for the first).
    pub old_label: Option<String>,
    /// New label.
    pub new_label: String,
    /// `web`, `api` or `import`.
    pub source: String,
    /// When (Unix ms).
    pub changed_at_ms: i64,
}

/// The annotator's own history on one step, newest first.
pub async fn my_history(
    pool: &SqlitePool,
    step_id: i64,
    annotator: i64,
) -> Result<Vec<HistoryRow>, sqlx::Error> {
    sqlx::query_as::<_, HistoryRow>(
        "SELECT f.letter, h.old_label, h.new_label, h.source, h.changed_at_ms \
         FROM label_history h JOIN frontiers f ON f.id = h.frontier_id \
         WHERE f.step_id = ? AND h.annotator_id = ? ORDER BY h.id DESC",
    )
    .bind(step_id)
    .bind(annotator)
    .fetch_all(pool)
    .await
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
pub async fn counts(pool: &SqlitePool, per_step: u32) -> Result<Counts, sqlx::Error> {
    let (steps, done, partial): (i64, i64, i64) = sqlx::query_as(
        "SELECT (SELECT count(*) FROM steps), \
                (SELECT count(*) FROM step_fill WHERE done >= ?1), \
                (SELECT count(*) FROM step_fill WHERE done > 0 AND done < ?1)",
    )
    .bind(i64::from(per_step))
    .fetch_one(pool)
    .await?;
    Ok(Counts {
        steps,
        steps_done: done,
        steps_partial: partial,
        steps_untouched: steps - done - partial,
    })
}

/// Steps this annotator has finished.
pub async fn my_done(pool: &SqlitePool, annotator: i64) -> Result<i64, sqlx::Error> {
    sqlx::query_scalar(
        "SELECT count(*) FROM step_label_counts WHERE annotator_id = ? AND n >= needed",
    )
    .bind(annotator)
    .fetch_one(pool)
    .await
}

/// One annotator's row on the progress page.
#[derive(Debug, Clone, sqlx::FromRow)]
pub struct AnnotatorStats {
    /// Account name.
    pub name: String,
    /// Role.
    pub role: String,
    /// Steps finished.
    pub steps_done: i64,
    /// Frontier labels held.
    pub labels: i64,
    /// Seconds from opening to first save, summed.
    pub seconds_total: f64,
    /// Revoked?
    pub revoked: bool,
}

/// Per-annotator figures for the progress page.
pub async fn annotator_stats(pool: &SqlitePool) -> Result<Vec<AnnotatorStats>, sqlx::Error> {
    sqlx::query_as::<_, AnnotatorStats>(
        "SELECT a.name, a.role, \
           (SELECT count(*) FROM step_label_counts c WHERE c.annotator_id = a.id AND c.n >= c.needed) AS steps_done, \
           (SELECT count(*) FROM labels l WHERE l.annotator_id = a.id) AS labels, \
           COALESCE((SELECT sum(seconds_spent) FROM step_work w WHERE w.annotator_id = a.id), 0.0) AS seconds_total, \
           (a.revoked_at_ms IS NOT NULL) AS revoked \
         FROM annotators a WHERE a.role <> 'admin' ORDER BY a.name",
    )
    .fetch_all(pool)
    .await
}

/// Median seconds per step (opening to first save) of one annotator.
pub async fn median_seconds(pool: &SqlitePool, name: &str) -> Result<Option<f64>, sqlx::Error> {
    let secs: Vec<f64> = sqlx::query_scalar(
        "SELECT w.seconds_spent FROM step_work w JOIN annotators a ON a.id = w.annotator_id \
         WHERE a.name = ? AND w.seconds_spent IS NOT NULL ORDER BY w.seconds_spent",
    )
    .bind(name)
    .fetch_all(pool)
    .await?;
    Ok(median_sorted(&secs))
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
#[derive(Debug, Clone, sqlx::FromRow)]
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
pub async fn open_flags(pool: &SqlitePool) -> Result<Vec<FlagRow>, sqlx::Error> {
    sqlx::query_as::<_, FlagRow>(
        "SELECT fl.step_id, e.episode_id, s.step, a.name AS annotator, fl.reason, fl.created_at_ms \
         FROM flags fl JOIN steps s ON s.id = fl.step_id JOIN episodes e ON e.id = s.episode_id \
         JOIN annotators a ON a.id = fl.annotator_id \
         WHERE fl.resolved_at_ms IS NULL ORDER BY fl.created_at_ms DESC LIMIT 500",
    )
    .fetch_all(pool)
    .await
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
