//! `ptp-calib status`: counts of what is stored and how far labelling has come.

use super::sql_types::columns;
use serde::Serialize;

/// The store's counts, serialised exactly as `status --json` (docs: administration).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct Status {
    /// Imported runs.
    pub runs: i64,
    /// Episodes.
    pub episodes: i64,
    /// Steps.
    pub steps: i64,
    /// Frontiers.
    pub frontiers: i64,
    /// Distinct stored images (snapshots, occupancy grids, maps).
    pub images: i64,
    /// Active (not revoked) accounts with the `annotator` role.
    pub annotators: i64,
    /// Current labels (one per annotator per frontier).
    pub labels: i64,
    /// Steps labelled completely by at least `per_step` annotators.
    pub steps_done: i64,
    /// Steps with some labels that are not done yet.
    pub steps_partial: i64,
    /// Steps without any label.
    pub steps_untouched: i64,
}

/// Reads the counts. A step counts as labelled by an annotator when that annotator has a label
/// for each of its frontiers; it is done when `per_step` annotators have.
/// Runs inside the caller's read transaction.
pub(super) fn status(c: &rusqlite::Connection, per_step: u32) -> rusqlite::Result<Status> {
    // One statement, so the counts come from one consistent snapshot.
    c.prepare_cached(
        "WITH fc AS (SELECT step_id, COUNT(*) AS n FROM frontiers GROUP BY step_id),
              la AS (SELECT f.step_id, l.annotator_id, COUNT(*) AS n
                       FROM labels l JOIN frontiers f ON f.id = l.frontier_id
                      GROUP BY f.step_id, l.annotator_id),
              per AS (SELECT s.id,
                             COALESCE(SUM(CASE WHEN la.n = fc.n THEN 1 ELSE 0 END), 0) AS complete,
                             COUNT(la.annotator_id) AS touched
                        FROM steps s
                        LEFT JOIN fc ON fc.step_id = s.id
                        LEFT JOIN la ON la.step_id = s.id
                       GROUP BY s.id)
         SELECT (SELECT COUNT(*) FROM runs) AS runs,
                (SELECT COUNT(*) FROM episodes) AS episodes,
                (SELECT COUNT(*) FROM steps) AS steps,
                (SELECT COUNT(*) FROM frontiers) AS frontiers,
                (SELECT COUNT(*) FROM images) AS images,
                (SELECT COUNT(*) FROM annotators
                  WHERE role = 'annotator' AND revoked_at_ms IS NULL) AS annotators,
                (SELECT COUNT(*) FROM labels) AS labels,
                (SELECT COUNT(*) FROM per WHERE complete >= ?1) AS steps_done,
                (SELECT COUNT(*) FROM per WHERE complete < ?1 AND touched > 0) AS steps_partial,
                (SELECT COUNT(*) FROM per WHERE touched = 0) AS steps_untouched",
    )?
    .query_row(
        [i64::from(per_step)],
        columns!(Status {
            runs,
            episodes,
            steps,
            frontiers,
            images,
            annotators,
            labels,
            steps_done,
            steps_partial,
            steps_untouched
        }),
    )
}

impl Status {
    /// The table `status` prints by default.
    pub fn table(&self) -> String {
        let rows = [
            ("runs", self.runs),
            ("episodes", self.episodes),
            ("steps", self.steps),
            ("frontiers", self.frontiers),
            ("images", self.images),
            ("annotators", self.annotators),
            ("labels", self.labels),
            ("steps done", self.steps_done),
            ("steps partial", self.steps_partial),
            ("steps untouched", self.steps_untouched),
        ];
        let mut out = String::new();
        for (k, v) in rows {
            out.push_str(&format!("{k:<16} {v:>9}\n"));
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn json_keys_in_spec_order() {
        let j = serde_json::to_string(&Status::default()).unwrap();
        assert_eq!(
            j,
            r#"{"runs":0,"episodes":0,"steps":0,"frontiers":0,"images":0,"annotators":0,"labels":0,"steps_done":0,"steps_partial":0,"steps_untouched":0}"#
        );
    }
}
