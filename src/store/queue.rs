//! The labelling queue: which step an annotator gets next, and the leases that reserve a slot.
//!
//! A step needs `per_step` annotators. Its occupied slots are the annotators who finished it
//! (`step_fill.done`) plus the live leases of annotators still working on it. "Next" gives an
//! annotator, in this order: the step they already hold a lease on; a step others have started
//! (most occupied first, so half-labelled steps are finished first); the first untouched step.
//! Never a step whose slots are all taken by others. Every decision runs in one `BEGIN IMMEDIATE`
//! transaction, so two annotators can never both take the last slot.

use super::{Store, StoreError};
use rusqlite::{Connection, OptionalExtension, params};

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

/// Classifies the annotator's access to a step, inside the caller's transaction (one query).
pub(super) fn access(
    conn: &Connection,
    step: i64,
    annotator: i64,
    per_step: u32,
    now: i64,
) -> rusqlite::Result<Access> {
    let row: Option<(bool, bool, i64)> = conn
        .prepare_cached(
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
        )?
        .query_row(params![step, annotator, now], |r| {
            Ok((r.get(0)?, r.get(1)?, r.get(2)?))
        })
        .optional()?;
    Ok(match row {
        None => Access::Missing,
        Some((true, _, _)) => Access::Mine,
        Some((_, true, _)) => Access::Leased,
        Some((_, _, taken)) if taken >= i64::from(per_step) => Access::Full,
        Some(_) => Access::Free,
    })
}

/// Takes or renews the annotator's lease on a step and records when they opened it.
pub(super) fn take_lease(
    conn: &Connection,
    step: i64,
    annotator: i64,
    now: i64,
) -> rusqlite::Result<()> {
    conn.prepare_cached(
        "INSERT INTO step_leases (step_id, annotator_id, expires_at_ms) VALUES (?, ?, ?) \
         ON CONFLICT (step_id, annotator_id) DO UPDATE SET expires_at_ms = excluded.expires_at_ms",
    )?
    .execute(params![step, annotator, now + LEASE_MS])?;
    conn.prepare_cached(
        "INSERT INTO step_work (step_id, annotator_id, opened_at_ms) VALUES (?, ?, ?) \
         ON CONFLICT (step_id, annotator_id) DO NOTHING",
    )?
    .execute(params![step, annotator, now])?;
    Ok(())
}

/// The next step for an annotator, leased to them (`None`: nothing is left for them), inside the
/// caller's write transaction (the engine runs it in a savepoint of a group commit).
pub(super) fn next_in(
    conn: &Connection,
    annotator: i64,
    per_step: u32,
    now: i64,
) -> rusqlite::Result<Option<i64>> {
    // Expired leases free their slots (and keep the table small).
    conn.prepare_cached("DELETE FROM step_leases WHERE expires_at_ms <= ?")?
        .execute([now])?;
    let found = pick(conn, annotator, per_step, now, None)?;
    if let Some(step) = found {
        take_lease(conn, step, annotator, now)?;
    }
    Ok(found)
}

/// What `next` would hand out after `after`, without leasing it (for prefetching images).
pub(super) fn peek_after(
    conn: &Connection,
    annotator: i64,
    per_step: u32,
    after: i64,
    now: i64,
) -> rusqlite::Result<Option<i64>> {
    pick(conn, annotator, per_step, now, Some(after))
}

fn pick(
    conn: &Connection,
    annotator: i64,
    per_step: u32,
    now: i64,
    skip: Option<i64>,
) -> rusqlite::Result<Option<i64>> {
    let skip = skip.unwrap_or(-1);
    // 1. A step this annotator already holds (page reloaded, or came back from an earlier step).
    let held: Option<i64> = conn
        .prepare_cached(
            "SELECT l.step_id FROM step_leases l \
         WHERE l.annotator_id = ?1 AND l.expires_at_ms > ?2 AND l.step_id <> ?3 \
           AND NOT EXISTS (SELECT 1 FROM step_label_counts c WHERE c.step_id = l.step_id \
                           AND c.annotator_id = ?1 AND c.n >= c.needed) \
         ORDER BY l.step_id LIMIT 1",
        )?
        .query_row(params![annotator, now, skip], |r| r.get(0))
        .optional()?;
    if held.is_some() {
        return Ok(held);
    }
    // 2. Steps others have started (finished by fewer than per_step, or leased): most occupied
    //    first, then in import order.
    let started: Option<i64> = conn
        .prepare_cached(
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
        )?
        .query_row(params![annotator, i64::from(per_step), now, skip], |r| r.get(0))
        .optional()?;
    if started.is_some() {
        return Ok(started);
    }
    // 3. The first untouched step (nobody finished it, nobody holds it), by the index on
    //    step_fill(done, step_id).
    conn.prepare_cached(
        "SELECT f.step_id FROM step_fill f \
         WHERE f.done = 0 AND f.step_id <> ?2 \
           AND NOT EXISTS (SELECT 1 FROM step_leases l WHERE l.step_id = f.step_id AND l.expires_at_ms > ?1) \
         ORDER BY f.step_id LIMIT 1",
    )?
    .query_row(params![now, skip], |r| r.get(0))
    .optional()
}

impl Store {
    /// Opens a step for an annotator (step page or `GET /api/steps/{id}`): takes a lease when
    /// the step has a free slot, renews nothing otherwise. Read-only in the common case (their
    /// own step, or one `next` just leased them); a lease is taken through the group commit.
    pub async fn open_step(
        &self,
        step: i64,
        annotator: i64,
        per_step: u32,
    ) -> Result<Access, StoreError> {
        let now = crate::store::now_ms();
        let a = self
            .read(move |c| access(c, step, annotator, per_step, now))
            .await?;
        if a != Access::Free {
            return Ok(a);
        }
        self.write_soft(move |c, now| {
            let a = access(c, step, annotator, per_step, now)?;
            if a == Access::Free {
                take_lease(c, step, annotator, now)?;
            }
            Ok(a)
        })
        .await
    }

    /// The annotator's next step, leased to them (`None`: nothing is left for them), through
    /// the group commit.
    pub async fn next_step(
        &self,
        annotator: i64,
        per_step: u32,
    ) -> Result<Option<i64>, StoreError> {
        self.write_soft(move |c, now| next_in(c, annotator, per_step, now))
            .await
    }

    /// Renews the annotator's lease while their page is open (the heartbeat); see [`renew`].
    pub async fn renew_lease(
        &self,
        step: i64,
        annotator: i64,
        per_step: u32,
    ) -> Result<bool, StoreError> {
        self.write_soft(move |c, now| renew(c, step, annotator, per_step, now))
            .await
    }
}

/// Renews the annotator's lease while their page is open (heartbeat), inside the caller's write
/// transaction. Returns false when the step cannot be held (full or missing); true, without a
/// lease, when they already finished it (nothing to reserve).
pub(super) fn renew(
    conn: &Connection,
    step: i64,
    annotator: i64,
    per_step: u32,
    now: i64,
) -> rusqlite::Result<bool> {
    let a = access(conn, step, annotator, per_step, now)?;
    let ok = matches!(a, Access::Leased | Access::Free);
    if ok {
        take_lease(conn, step, annotator, now)?;
    }
    Ok(ok || a == Access::Mine)
}
