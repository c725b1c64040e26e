//! The labelling queue: which step an annotator gets next, and the leases that reserve a slot.
//!
//! A step needs `per_step` annotators. Its occupied slots are the annotators who finished it
//! (`step_fill.done`) plus the live leases of annotators still working on it. "Next" gives an
//! annotator, in this order: the step they already hold a lease on; a step others have started
//! (most occupied first, so half-labelled steps are finished first); the first untouched step;
//! last, the steps they skipped (oldest skip first). Never a step whose slots are all taken by
//! others. "Steps others have started" looks at the first [`STARTED_WINDOW`] partly filled
//! steps of each fill level (and every step others hold) while untouched steps remain, so an
//! annotator far ahead of the others does not walk her own finished steps on every `next`;
//! once nothing untouched is left it looks at them all. Every decision runs in one `BEGIN IMMEDIATE` transaction, so two annotators can never
//! both take the last slot.
//!
//! **Blindness over time**: whatever rule picks a step, an annotator is handed the earliest
//! step of its episode that they have not finished or skipped and that still has a slot for
//! them, so the steps of an episode reach each annotator in order. A step prefetched behind
//! the one on screen ([`Access::Waiting`]) is not opened, heartbeated or saved until that one is
//! saved or skipped, so "seen a later step" (a work row: the step was handed out by `next`, its
//! view served, or its page shown) is true whenever a later step could have been seen.
//!
//! **Leases are few**: only the queue leases. `next` leases one step (the one an annotator
//! already holds, if any); the page's prefetch ([`Store::next_after`]) leases the step after the
//! current one, so an annotator holds at most [`MAX_LEASES`] at a time. Opening a step by id
//! never leases it unless the queue gave it to this annotator before (they opened it and have
//! not finished it) and they hold fewer than [`MAX_LEASES`]; a revoked account's leases are
//! dropped by a trigger (migration 0006).
//!
//! A step set aside on the flags page (see `flags.rs`) is handed out by no rule.

use super::{Store, StoreError};
use rusqlite::{Connection, OptionalExtension, params};

/// How long a lease lasts; the step page renews it while it is open.
pub const LEASE_MS: i64 = 10 * 60 * 1000;

/// Most live leases one annotator holds at once: the step on their screen and the next one,
/// prefetched.
pub const MAX_LEASES: i64 = 2;

/// Why an annotator may not work on a step.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Access {
    /// They finished it before: they may see and change their own labels.
    Mine,
    /// They hold a live lease on it.
    Leased,
    /// They hold a live lease on it (the page prefetched it), but it has not been shown and
    /// another step they hold is on their screen (shown, not finished): it opens once that one
    /// is saved or skipped.
    Waiting,
    /// It has a free slot, but the queue has not given it to this annotator (no lease).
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
    let row: Option<(bool, bool, bool, i64)> = conn
        .prepare_cached(
            "SELECT \
           EXISTS (SELECT 1 FROM step_label_counts c WHERE c.step_id = s.id \
                   AND c.annotator_id = ?2 AND c.n >= c.needed), \
           EXISTS (SELECT 1 FROM step_leases l WHERE l.step_id = s.id \
                   AND l.annotator_id = ?2 AND l.expires_at_ms > ?3) \
             AND NOT EXISTS (SELECT 1 FROM step_work w WHERE w.step_id = s.id AND w.annotator_id = ?2) \
             AND EXISTS (SELECT 1 FROM step_leases l JOIN step_work w \
                           ON w.step_id = l.step_id AND w.annotator_id = l.annotator_id \
                         WHERE l.annotator_id = ?2 AND l.step_id <> s.id AND l.expires_at_ms > ?3 \
                           AND NOT EXISTS (SELECT 1 FROM step_label_counts c \
                                           WHERE c.step_id = l.step_id AND c.annotator_id = ?2 \
                                             AND c.n >= c.needed)), \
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
            Ok((r.get(0)?, r.get(1)?, r.get(2)?, r.get(3)?))
        })
        .optional()?;
    Ok(match row {
        None => Access::Missing,
        Some((true, _, _, _)) => Access::Mine,
        Some((_, true, _, _)) => Access::Waiting,
        Some((_, _, true, _)) => Access::Leased,
        Some((_, _, _, taken)) if taken >= i64::from(per_step) => Access::Full,
        Some(_) => Access::Free,
    })
}

/// Takes or renews the annotator's lease on a step (no work row: a step counts as seen only
/// once it is shown, see [`mark_seen`]).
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
    Ok(())
}

/// Records that the annotator was shown the step (the start of their work time, and what
/// "seen a later step of this episode" looks up).
pub(super) fn mark_seen(
    conn: &Connection,
    step: i64,
    annotator: i64,
    now: i64,
) -> rusqlite::Result<()> {
    conn.prepare_cached(
        "INSERT INTO step_work (step_id, annotator_id, opened_at_ms) VALUES (?, ?, ?) \
         ON CONFLICT (step_id, annotator_id) DO NOTHING",
    )?
    .execute(params![step, annotator, now])?;
    Ok(())
}

/// The annotator's live leases.
fn live_leases(conn: &Connection, annotator: i64, now: i64) -> rusqlite::Result<i64> {
    conn.prepare_cached(
        "SELECT count(*) FROM step_leases WHERE annotator_id = ? AND expires_at_ms > ?",
    )?
    .query_row(params![annotator, now], |r| r.get(0))
}

/// True when the queue gave this step to the annotator before: they were shown it (a work row).
pub(super) fn given_before(conn: &Connection, step: i64, annotator: i64) -> rusqlite::Result<bool> {
    conn.prepare_cached(
        "SELECT EXISTS (SELECT 1 FROM step_work WHERE step_id = ?1 AND annotator_id = ?2)",
    )?
    .query_row(params![step, annotator], |r| r.get(0))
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
        // Handed out to be shown at once (the page, or an API client's next request).
        mark_seen(conn, step, annotator, now)?;
    }
    Ok(found)
}

/// The step after `after` for the annotator (the page prefetches it while they work on
/// `after`), leased to them: another step they hold if any, else a new one while they hold
/// fewer than [`MAX_LEASES`] (`None` otherwise, or when nothing else is left).
pub(super) fn next_after_in(
    conn: &Connection,
    annotator: i64,
    per_step: u32,
    after: i64,
    now: i64,
) -> rusqlite::Result<Option<i64>> {
    conn.prepare_cached("DELETE FROM step_leases WHERE expires_at_ms <= ?")?
        .execute([now])?;
    let found = pick(conn, annotator, per_step, now, Some(after))?;
    let Some(step) = found else { return Ok(None) };
    let held: bool = conn
        .prepare_cached(
            "SELECT EXISTS (SELECT 1 FROM step_leases WHERE step_id = ? AND annotator_id = ? \
             AND expires_at_ms > ?)",
        )?
        .query_row(params![step, annotator, now], |r| r.get(0))?;
    if !held {
        if live_leases(conn, annotator, now)? >= MAX_LEASES {
            return Ok(None);
        }
        take_lease(conn, step, annotator, now)?;
    }
    Ok(Some(step))
}

/// Skips a step for now: the lease goes (the slot is free for others) and the step moves to the
/// end of this annotator's queue. Nothing is labelled. False when the annotator may not open it
/// ([`open_in`]'s rule: never given, full, waiting behind the step on screen, missing) or has
/// finished it (a finished step is not skipped).
pub(super) fn skip_in(
    conn: &Connection,
    step: i64,
    annotator: i64,
    per_step: u32,
    now: i64,
) -> rusqlite::Result<bool> {
    if open_in(conn, step, annotator, per_step, now)? != Access::Leased {
        return Ok(false);
    }
    conn.prepare_cached("DELETE FROM step_leases WHERE step_id = ? AND annotator_id = ?")?
        .execute(params![step, annotator])?;
    conn.prepare_cached(
        "INSERT INTO step_skips (step_id, annotator_id, skipped_at_ms) VALUES (?, ?, ?) \
         ON CONFLICT (step_id, annotator_id) DO UPDATE SET skipped_at_ms = excluded.skipped_at_ms",
    )?
    .execute(params![step, annotator, now])?;
    Ok(true)
}

/// The first step an annotator may be handed: by the rules in the module docs, then moved to
/// the earliest step of its episode still open to them (`skip`: a step never to return, the
/// one on their screen).
fn pick(
    conn: &Connection,
    annotator: i64,
    per_step: u32,
    now: i64,
    skip: Option<i64>,
) -> rusqlite::Result<Option<i64>> {
    let skip = skip.unwrap_or(-1);
    // 1. A step this annotator already holds (page reloaded, or came back from an earlier step):
    //    the one on their screen (shown) before one prefetched behind it, then earliest first.
    let held: Option<i64> = conn
        .prepare_cached(
            "SELECT l.step_id FROM step_leases l JOIN steps s ON s.id = l.step_id \
         WHERE l.annotator_id = ?1 AND l.expires_at_ms > ?2 AND l.step_id <> ?3 \
           AND NOT EXISTS (SELECT 1 FROM step_label_counts c WHERE c.step_id = l.step_id \
                           AND c.annotator_id = ?1 AND c.n >= c.needed) \
         ORDER BY NOT EXISTS (SELECT 1 FROM step_work w WHERE w.step_id = l.step_id \
                              AND w.annotator_id = ?1), s.episode_id, s.step LIMIT 1",
        )?
        .query_row(params![annotator, now, skip], |r| r.get(0))
        .optional()?;
    if held.is_some() {
        return Ok(held);
    }
    let found = match started_or_untouched(conn, annotator, per_step, now, skip)? {
        Some(s) => Some(s),
        None => skipped(conn, annotator, per_step, now, skip)?,
    };
    match found {
        Some(s) => Ok(Some(earliest_in_episode(
            conn, annotator, per_step, now, s, skip,
        )?)),
        None => Ok(None),
    }
}

/// Slots of `step` taken by annotators other than `annotator` (finished, or holding a live
/// lease), as an SQL expression over `s.id`.
macro_rules! taken_by_others {
    () => {
        "(COALESCE((SELECT done FROM step_fill f WHERE f.step_id = s.id), 0) \
          + (SELECT count(*) FROM step_leases l WHERE l.step_id = s.id AND l.annotator_id <> ?1 \
               AND l.expires_at_ms > ?3 \
               AND NOT EXISTS (SELECT 1 FROM step_label_counts c WHERE c.step_id = l.step_id \
                               AND c.annotator_id = l.annotator_id AND c.n >= c.needed)))"
    };
}

/// How many partly filled steps of each fill level rule 2 first looks at, in import order. An
/// annotator working ahead of the others has finished most partly filled steps herself; walking
/// all of them on every `next` made it O(her work) on the writer (20 ms per `next` with 20,000
/// such steps, 58 ms for the annotator behind her, whose query ordered them all). Past the
/// window, rule 2 is looked at in full only once no untouched step is left (see [`pick`]).
pub const STARTED_WINDOW: i64 = 64;

/// Rules 2 and 3: a step others started, most occupied first (the first [`STARTED_WINDOW`]
/// partly filled steps of each fill level, and every step leased by others); else the first
/// untouched one; else rule 2 over every partly filled step, when the window did not hold them
/// all. Steps this annotator skipped wait for rule 4.
fn started_or_untouched(
    conn: &Connection,
    annotator: i64,
    per_step: u32,
    now: i64,
    skip: i64,
) -> rusqlite::Result<Option<i64>> {
    if let Some(s) = started(conn, annotator, per_step, now, skip, true)? {
        return Ok(Some(s));
    }
    if let Some(s) = untouched(conn, annotator, now, skip)? {
        return Ok(Some(s));
    }
    let widest: i64 = conn
        .prepare_cached(
            "SELECT COALESCE(max(steps), 0) FROM fill_histogram WHERE done > 0 AND done < ?",
        )?
        .query_row([i64::from(per_step)], |r| r.get(0))?;
    if widest > STARTED_WINDOW {
        return started(conn, annotator, per_step, now, skip, false);
    }
    Ok(None)
}

/// Rule 2: a step others have started (finished by fewer than `per_step`, or leased), most
/// occupied first, then in import order; `windowed`: only the first [`STARTED_WINDOW`] partly
/// filled steps of each fill level are candidates (with every step leased by others).
fn started(
    conn: &Connection,
    annotator: i64,
    per_step: u32,
    now: i64,
    skip: i64,
    windowed: bool,
) -> rusqlite::Result<Option<i64>> {
    // The partly filled steps: by level, each an index range of step_fill(done, step_id).
    let partial = if windowed {
        (1..per_step.max(1))
            .map(|d| {
                format!(
                    "SELECT step_id FROM (SELECT step_id FROM step_fill WHERE done = {d} \
                     ORDER BY step_id LIMIT {STARTED_WINDOW})"
                )
            })
            .chain(std::iter::once(
                "SELECT step_id FROM step_fill WHERE 0".to_string(),
            ))
            .collect::<Vec<_>>()
            .join(" UNION ALL ")
    } else {
        "SELECT step_id FROM step_fill WHERE done > 0 AND done < ?2".to_string()
    };
    let sql = format!(
        "WITH cand(id) AS ( \
             {partial} \
             UNION SELECT step_id FROM step_leases WHERE annotator_id <> ?1 AND expires_at_ms > ?3), \
         occ(step_id, taken) AS ( \
             SELECT s.id, {taken} FROM cand s \
             WHERE s.id <> ?4 \
               AND NOT EXISTS (SELECT 1 FROM step_label_counts c WHERE c.step_id = s.id \
                               AND c.annotator_id = ?1 AND c.n >= c.needed) \
               AND NOT EXISTS (SELECT 1 FROM step_skips k WHERE k.step_id = s.id \
                               AND k.annotator_id = ?1) \
               AND NOT EXISTS (SELECT 1 FROM set_aside_steps x WHERE x.step_id = s.id)) \
         SELECT step_id FROM occ WHERE taken < ?2 AND taken > 0 \
         ORDER BY taken DESC, step_id LIMIT 1",
        taken = taken_by_others!()
    );
    conn.prepare_cached(&sql)?
        .query_row(params![annotator, i64::from(per_step), now, skip], |r| {
            r.get(0)
        })
        .optional()
}

/// Rule 3: the first untouched step (nobody finished it, nobody holds it) that this annotator
/// did not skip.
fn untouched(
    conn: &Connection,
    annotator: i64,
    now: i64,
    skip: i64,
) -> rusqlite::Result<Option<i64>> {
    // 3. The first untouched step (nobody finished it, nobody holds it), by the index on
    //    step_fill(done, step_id).
    conn.prepare_cached(
        "SELECT f.step_id FROM step_fill f \
         WHERE f.done = 0 AND f.step_id <> ?2 \
           AND NOT EXISTS (SELECT 1 FROM step_leases l WHERE l.step_id = f.step_id AND l.expires_at_ms > ?1) \
           AND NOT EXISTS (SELECT 1 FROM step_skips k WHERE k.step_id = f.step_id AND k.annotator_id = ?3) \
           AND NOT EXISTS (SELECT 1 FROM set_aside_steps x WHERE x.step_id = f.step_id) \
         ORDER BY f.step_id LIMIT 1",
    )?
    .query_row(params![now, skip, annotator], |r| r.get(0))
    .optional()
}

/// Rule 4: a step this annotator skipped that still has a slot for them, oldest skip first.
fn skipped(
    conn: &Connection,
    annotator: i64,
    per_step: u32,
    now: i64,
    skip: i64,
) -> rusqlite::Result<Option<i64>> {
    conn.prepare_cached(concat!(
        "SELECT s.id FROM step_skips k JOIN steps s ON s.id = k.step_id \
         WHERE k.annotator_id = ?1 AND s.id <> ?4 \
           AND NOT EXISTS (SELECT 1 FROM set_aside_steps x WHERE x.step_id = s.id) \
           AND NOT EXISTS (SELECT 1 FROM step_label_counts c WHERE c.step_id = s.id \
                           AND c.annotator_id = ?1 AND c.n >= c.needed) \
           AND ",
        taken_by_others!(),
        " < ?2 ORDER BY k.skipped_at_ms, s.id LIMIT 1"
    ))?
    .query_row(params![annotator, i64::from(per_step), now, skip], |r| {
        r.get(0)
    })
    .optional()
}

/// The earliest step of `step`'s episode, up to `step` itself, that the annotator has neither
/// finished nor skipped and that still has a slot for them.
fn earliest_in_episode(
    conn: &Connection,
    annotator: i64,
    per_step: u32,
    now: i64,
    step: i64,
    skip: i64,
) -> rusqlite::Result<i64> {
    let earlier: Option<i64> = conn
        .prepare_cached(concat!(
            "SELECT s.id FROM steps t JOIN steps s ON s.episode_id = t.episode_id AND s.step < t.step \
             WHERE t.id = ?5 AND s.id <> ?4 \
               AND NOT EXISTS (SELECT 1 FROM set_aside_steps x WHERE x.step_id = s.id) \
               AND NOT EXISTS (SELECT 1 FROM step_label_counts c WHERE c.step_id = s.id \
                               AND c.annotator_id = ?1 AND c.n >= c.needed) \
               AND NOT EXISTS (SELECT 1 FROM step_skips k WHERE k.step_id = s.id \
                               AND k.annotator_id = ?1) \
               AND ",
            taken_by_others!(),
            " < ?2 ORDER BY s.step LIMIT 1"
        ))?
        .query_row(
            params![annotator, i64::from(per_step), now, skip, step],
            |r| r.get(0),
        )
        .optional()?;
    Ok(earlier.unwrap_or(step))
}

/// Whether the annotator may be shown a step on opening it by id, leasing it when the queue
/// gave it to them before (see the module docs): [`Access::Free`] means "not given to you".
pub(super) fn open_in(
    conn: &Connection,
    step: i64,
    annotator: i64,
    per_step: u32,
    now: i64,
) -> rusqlite::Result<Access> {
    let a = access(conn, step, annotator, per_step, now)?;
    if a == Access::Free
        && given_before(conn, step, annotator)?
        && live_leases(conn, annotator, now)? < MAX_LEASES
    {
        take_lease(conn, step, annotator, now)?;
        return Ok(Access::Leased);
    }
    Ok(a)
}

impl Store {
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

    /// The step after `after` for the annotator, leased (see [`next_after_in`]): what the page
    /// prefetches.
    pub async fn next_after(
        &self,
        annotator: i64,
        per_step: u32,
        after: i64,
    ) -> Result<Option<i64>, StoreError> {
        self.write_soft(move |c, now| next_after_in(c, annotator, per_step, after, now))
            .await
    }

    /// Skips a step for now (see [`skip_in`]).
    pub async fn skip_step(
        &self,
        step: i64,
        annotator: i64,
        per_step: u32,
    ) -> Result<bool, StoreError> {
        self.write_soft(move |c, now| skip_in(c, step, annotator, per_step, now))
            .await
    }

    /// The page's heartbeat and "shown" notice (see [`renew`]).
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

/// The step page's heartbeat, sent when the page shows the step and every two minutes after:
/// records that the step was shown ([`mark_seen`]) and renews the lease, inside the caller's
/// write transaction. A step the queue never gave this annotator is not leased by it (false);
/// true, without a lease, when they already finished it (nothing to reserve).
pub(super) fn renew(
    conn: &Connection,
    step: i64,
    annotator: i64,
    per_step: u32,
    now: i64,
) -> rusqlite::Result<bool> {
    match open_in(conn, step, annotator, per_step, now)? {
        Access::Leased => {
            take_lease(conn, step, annotator, now)?;
            mark_seen(conn, step, annotator, now)?;
            Ok(true)
        }
        Access::Mine => Ok(true),
        Access::Free | Access::Waiting | Access::Full | Access::Missing => Ok(false),
    }
}
