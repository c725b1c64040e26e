//! The labelling queue: which step an annotator gets next, and the leases that reserve a slot.
//!
//! A step needs `per_step` annotators. Its occupied slots are the annotators who finished it
//! (`step_fill.done`) plus the live leases of annotators still working on it. "Next" gives an
//! annotator, in this order: the step they already hold a lease on; a step others have started
//! (most occupied first, so half-labelled steps are finished first); the first untouched step.
//! Never a step whose slots are all taken by others. Every decision runs in one `BEGIN IMMEDIATE`
//! transaction, so two annotators can never both take the last slot.

use crate::store::now_ms;
use sqlx::{SqliteConnection, SqlitePool};

/// How long a lease lasts; the step page renews it while it is open.
pub const LEASE_MS: i64 = 10 * 60 * 1000;

/// Why an annotator may not work on a step.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Access {
    /// They finished it before: they may see and change their own labels.
    Mine,
    /// They hold a live lease on it.
    Leased,
    /// It has a free slot (a lease was taken just now when asked to).
    Free,
    /// Every slot is taken by other annotators.
    Full,
    /// No such step.
    Missing,
}

/// Whether `annotator` has a label on every frontier of `step`.
pub async fn done_by(
    conn: &mut SqliteConnection,
    step: i64,
    annotator: i64,
) -> Result<bool, sqlx::Error> {
    let n: Option<i64> = sqlx::query_scalar(
        "SELECT 1 FROM step_label_counts WHERE step_id = ? AND annotator_id = ? AND n >= needed",
    )
    .bind(step)
    .bind(annotator)
    .fetch_optional(&mut *conn)
    .await?;
    Ok(n.is_some())
}

/// Classifies the annotator's access to a step, inside the caller's transaction (one query).
pub async fn access(
    conn: &mut SqliteConnection,
    step: i64,
    annotator: i64,
    per_step: u32,
    now: i64,
) -> Result<Access, sqlx::Error> {
    let row: Option<(bool, bool, i64)> = sqlx::query_as(
        "SELECT \
           EXISTS (SELECT 1 FROM step_label_counts c WHERE c.step_id = s.id \
                   AND c.annotator_id = ?2 AND c.n >= c.needed), \
           EXISTS (SELECT 1 FROM step_leases l WHERE l.step_id = s.id \
                   AND l.annotator_id = ?2 AND l.expires_at_ms > ?3), \
           (SELECT count(*) FROM step_label_counts c \
            WHERE c.step_id = s.id AND c.n >= c.needed AND c.annotator_id <> ?2) \
           + (SELECT count(*) FROM step_leases l \
              WHERE l.step_id = s.id AND l.annotator_id <> ?2 AND l.expires_at_ms > ?3 \
                AND NOT EXISTS (SELECT 1 FROM step_label_counts c \
                                WHERE c.step_id = l.step_id AND c.annotator_id = l.annotator_id \
                                  AND c.n >= c.needed)) \
         FROM steps s WHERE s.id = ?1",
    )
    .bind(step)
    .bind(annotator)
    .bind(now)
    .fetch_optional(&mut *conn)
    .await?;
    Ok(match row {
        None => Access::Missing,
        Some((true, _, _)) => Access::Mine,
        Some((_, true, _)) => Access::Leased,
        Some((_, _, taken)) if taken >= i64::from(per_step) => Access::Full,
        Some(_) => Access::Free,
    })
}

/// Takes or renews the annotator's lease on a step and records when they opened it.
pub async fn take_lease(
    conn: &mut SqliteConnection,
    step: i64,
    annotator: i64,
    now: i64,
) -> Result<(), sqlx::Error> {
    sqlx::query(
        "INSERT INTO step_leases (step_id, annotator_id, expires_at_ms) VALUES (?, ?, ?) \
         ON CONFLICT (step_id, annotator_id) DO UPDATE SET expires_at_ms = excluded.expires_at_ms",
    )
    .bind(step)
    .bind(annotator)
    .bind(now + LEASE_MS)
    .execute(&mut *conn)
    .await?;
    sqlx::query(
        "INSERT INTO step_work (step_id, annotator_id, opened_at_ms) VALUES (?, ?, ?) \
         ON CONFLICT (step_id, annotator_id) DO NOTHING",
    )
    .bind(step)
    .bind(annotator)
    .bind(now)
    .execute(&mut *conn)
    .await?;
    Ok(())
}

/// The next step for an annotator, leased to them; `None` when nothing is left for them.
pub async fn next_step(
    pool: &SqlitePool,
    annotator: i64,
    per_step: u32,
) -> Result<Option<i64>, sqlx::Error> {
    let mut tx = pool.begin_with("BEGIN IMMEDIATE").await?;
    let found = next_in(&mut tx, annotator, per_step, now_ms()).await?;
    tx.commit().await?;
    Ok(found)
}

/// The body of [`next_step`], inside the caller's write transaction (the group committer runs
/// it in a savepoint of a batch).
pub async fn next_in(
    conn: &mut SqliteConnection,
    annotator: i64,
    per_step: u32,
    now: i64,
) -> Result<Option<i64>, sqlx::Error> {
    // Expired leases free their slots (and keep the table small).
    sqlx::query("DELETE FROM step_leases WHERE expires_at_ms <= ?")
        .bind(now)
        .execute(&mut *conn)
        .await?;
    let found = pick(&mut *conn, annotator, per_step, now, None).await?;
    if let Some(step) = found {
        take_lease(&mut *conn, step, annotator, now).await?;
    }
    Ok(found)
}

/// What `next_step` would hand out after `after`, without leasing it (for prefetching images).
pub async fn peek_after(
    pool: &SqlitePool,
    annotator: i64,
    per_step: u32,
    after: i64,
) -> Result<Option<i64>, sqlx::Error> {
    let mut conn = pool.acquire().await?;
    pick(&mut conn, annotator, per_step, now_ms(), Some(after)).await
}

async fn pick(
    conn: &mut SqliteConnection,
    annotator: i64,
    per_step: u32,
    now: i64,
    skip: Option<i64>,
) -> Result<Option<i64>, sqlx::Error> {
    let skip = skip.unwrap_or(-1);
    // 1. A step this annotator already holds (page reloaded, or came back from an earlier step).
    let held: Option<i64> = sqlx::query_scalar(
        "SELECT l.step_id FROM step_leases l \
         WHERE l.annotator_id = ?1 AND l.expires_at_ms > ?2 AND l.step_id <> ?3 \
           AND NOT EXISTS (SELECT 1 FROM step_label_counts c WHERE c.step_id = l.step_id \
                           AND c.annotator_id = ?1 AND c.n >= c.needed) \
         ORDER BY l.step_id LIMIT 1",
    )
    .bind(annotator)
    .bind(now)
    .bind(skip)
    .fetch_optional(&mut *conn)
    .await?;
    if held.is_some() {
        return Ok(held);
    }
    // 2. Steps others have started (finished by fewer than per_step, or leased): most occupied
    //    first, then in import order.
    let started: Option<i64> = sqlx::query_scalar(
        "WITH cand(step_id) AS ( \
             SELECT step_id FROM step_fill WHERE done > 0 AND done < ?2 \
             UNION SELECT step_id FROM step_leases WHERE annotator_id <> ?1 AND expires_at_ms > ?3), \
         occ(step_id, taken) AS ( \
             SELECT step_id, \
                    COALESCE((SELECT done FROM step_fill f WHERE f.step_id = cand.step_id), 0) \
                  + (SELECT count(*) FROM step_leases l \
                     WHERE l.step_id = cand.step_id AND l.annotator_id <> ?1 \
                       AND l.expires_at_ms > ?3 \
                       AND NOT EXISTS (SELECT 1 FROM step_label_counts c \
                                       WHERE c.step_id = l.step_id \
                                         AND c.annotator_id = l.annotator_id AND c.n >= c.needed)) \
             FROM cand \
             WHERE step_id <> ?4 \
               AND NOT EXISTS (SELECT 1 FROM step_label_counts c WHERE c.step_id = cand.step_id \
                               AND c.annotator_id = ?1 AND c.n >= c.needed)) \
         SELECT step_id FROM occ WHERE taken < ?2 AND taken > 0 \
         ORDER BY taken DESC, step_id LIMIT 1",
    )
    .bind(annotator)
    .bind(i64::from(per_step))
    .bind(now)
    .bind(skip)
    .fetch_optional(&mut *conn)
    .await?;
    if started.is_some() {
        return Ok(started);
    }
    // 3. The first untouched step (nobody finished it, nobody holds it), by the index on
    //    step_fill(done, step_id).
    sqlx::query_scalar(
        "SELECT f.step_id FROM step_fill f \
         WHERE f.done = 0 AND f.step_id <> ?2 \
           AND NOT EXISTS (SELECT 1 FROM step_leases l WHERE l.step_id = f.step_id AND l.expires_at_ms > ?1) \
         ORDER BY f.step_id LIMIT 1",
    )
    .bind(now)
    .bind(skip)
    .fetch_optional(&mut *conn)
    .await
}

/// Opens a step for an annotator (step page or `GET /api/steps/{id}`): takes a lease when the
/// step has a free slot, renews one they hold. One `BEGIN IMMEDIATE` transaction, only when a
/// write is needed, taken in the caller's write lane.
pub async fn open(
    pool: &SqlitePool,
    writer: &tokio::sync::Mutex<()>,
    step: i64,
    annotator: i64,
    per_step: u32,
) -> Result<Access, sqlx::Error> {
    let now = now_ms();
    {
        // Fast path, read-only: the annotator's own step or their live lease (the common case:
        // `next` just leased it).
        let mut conn = pool.acquire().await?;
        let a = access(&mut conn, step, annotator, per_step, now).await?;
        if matches!(a, Access::Mine | Access::Leased | Access::Missing) {
            return Ok(a);
        }
    }
    let _lane = writer.lock().await;
    let mut tx = pool.begin_with("BEGIN IMMEDIATE").await?;
    let a = access(&mut tx, step, annotator, per_step, now).await?;
    if a == Access::Free {
        take_lease(&mut tx, step, annotator, now).await?;
    }
    tx.commit().await?;
    Ok(a)
}

/// Renews the annotator's lease while their page is open (heartbeat). Returns false when the
/// step cannot be held (full, missing, or already finished by them: nothing to reserve).
pub async fn renew(
    pool: &SqlitePool,
    step: i64,
    annotator: i64,
    per_step: u32,
) -> Result<bool, sqlx::Error> {
    let now = now_ms();
    let mut tx = pool.begin_with("BEGIN IMMEDIATE").await?;
    let a = access(&mut tx, step, annotator, per_step, now).await?;
    let ok = matches!(a, Access::Leased | Access::Free);
    if ok {
        take_lease(&mut tx, step, annotator, now).await?;
    }
    tx.commit().await?;
    Ok(ok || a == Access::Mine)
}
