//! Audits of what the web app wrote, for the load benchmark (`bench serve`): every acknowledged
//! label save is stored exactly as acknowledged, nothing is duplicated, no step has more
//! annotators than it needs, and SQLite's own integrity check passes.

use super::{Store, StoreError};
use crate::calib::policy::Label;
use std::collections::BTreeSet;

/// One acknowledged label save.
#[derive(Debug, Clone)]
pub struct Acked {
    /// `steps.id`.
    pub step: i64,
    /// The annotator.
    pub annotator: i64,
    /// Letters saved as bad (every other frontier of the step not bad).
    pub bad: Vec<String>,
}

/// What [`Store::audit_saves`] found.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Audit {
    /// Acknowledged saves not stored as acknowledged (a frontier missing or labelled otherwise).
    pub lost: u64,
    /// Label rows beyond one per (frontier, annotator) and beyond the acknowledged saves.
    pub duplicated: u64,
    /// Steps with more distinct annotators than the step needs.
    pub over: u64,
    /// `PRAGMA integrity_check`'s answer (`ok` when all is well).
    pub integrity: String,
}

impl Store {
    /// Checks acknowledged saves against the database (see the module docs); `other_labels`
    /// were written before them, `per_step` annotators is what a step needs. One read
    /// transaction.
    pub async fn audit_saves(
        &self,
        acks: &[Acked],
        other_labels: i64,
        per_step: u32,
    ) -> Result<Audit, StoreError> {
        let acks = acks.to_vec();
        self.read(move |c| audit(c, &acks, other_labels, per_step))
            .await
    }

    /// How many labels an annotator holds.
    pub async fn label_count(&self, annotator: i64) -> Result<i64, StoreError> {
        self.read(move |c| {
            c.prepare_cached("SELECT count(*) FROM labels WHERE annotator_id = ?")?
                .query_row([annotator], |r| r.get(0))
        })
        .await
    }

    /// Drops every lease an annotator holds (their reserved slots free up at once).
    pub async fn release_leases(&self, annotator: i64) -> Result<(), StoreError> {
        self.write(move |c, _| {
            c.prepare_cached("DELETE FROM step_leases WHERE annotator_id = ?")?
                .execute([annotator])?;
            Ok(())
        })
        .await
    }
}

fn audit(
    c: &rusqlite::Connection,
    acks: &[Acked],
    other_labels: i64,
    per_step: u32,
) -> rusqlite::Result<Audit> {
    let mut lost = 0;
    let mut expected = other_labels;
    let mut counted: BTreeSet<(i64, i64)> = BTreeSet::new();
    let mut labels = c.prepare_cached(
        "SELECT f.letter, l.label FROM frontiers f LEFT JOIN labels l \
         ON l.frontier_id = f.id AND l.annotator_id = ? WHERE f.step_id = ?",
    )?;
    for a in acks {
        let rows: Vec<(String, Option<Label>)> = labels
            .query_map([a.annotator, a.step], |r| Ok((r.get(0)?, r.get(1)?)))?
            .collect::<rusqlite::Result<_>>()?;
        let want: BTreeSet<&str> = a.bad.iter().map(String::as_str).collect();
        let ok = !rows.is_empty()
            && rows.iter().all(|(letter, label)| {
                *label
                    == Some(if want.contains(letter.as_str()) {
                        Label::Bad
                    } else {
                        Label::NotBad
                    })
            });
        if !ok {
            lost += 1;
        }
        if counted.insert((a.step, a.annotator)) {
            expected += rows.len() as i64;
        }
    }
    let (total, distinct): (i64, i64) = c.query_row(
        "SELECT count(*), count(DISTINCT frontier_id || ':' || annotator_id) FROM labels",
        [],
        |r| Ok((r.get(0)?, r.get(1)?)),
    )?;
    let duplicated = (total - distinct) + (total - expected).max(0);
    let over: i64 = c.query_row(
        "SELECT count(*) FROM (SELECT f.step_id FROM labels l JOIN frontiers f ON f.id = l.frontier_id \
         GROUP BY f.step_id HAVING count(DISTINCT l.annotator_id) > ?)",
        [i64::from(per_step)],
        |r| r.get(0),
    )?;
    let integrity: String = c.query_row("PRAGMA integrity_check", [], |r| r.get(0))?;
    Ok(Audit {
        lost,
        duplicated: duplicated as u64,
        over: over as u64,
        integrity,
    })
}
