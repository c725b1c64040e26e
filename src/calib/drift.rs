//! Agreement over time: each annotator's agreement with the other annotators, block by block of
//! the steps they finished, in the order they finished them, and day by day, so a drift shows
//! early.
//!
//! An item is a (frontier, other annotator) pair: the annotator and someone else both labelled
//! the frontier. Flagged steps are left out, as in [`super::agreement`].
//!
//! ```
//! use ptp_calib::calib::drift::drift;
//! use ptp_calib::calib::labelled::{FrontierRecord, StepRecord};
//! use ptp_calib::calib::policy::Label::{Bad, NotBad};
//! let step = |id, a, b| StepRecord { step_id: id, run: "r".into(), episode_id: "e".into(),
//!     step: id, category: None, flagged: false, set_aside: false, frontiers: vec![FrontierRecord {
//!         frontier_id: id, letter: "A".into(), score: 0.5, distance_m: None,
//!         labels: vec![("ana".into(), a), ("ben".into(), b)], adjudication: None }] };
//! let steps = vec![step(1, Bad, Bad), step(2, Bad, NotBad), step(3, NotBad, NotBad)];
//! let order = vec![("ana".to_string(), 1), ("ana".to_string(), 2), ("ana".to_string(), 3)];
//! let rows = drift(&steps, &order, 2);
//! assert_eq!((rows[0].from, rows[0].to, rows[0].items, rows[0].agreement), (1, 2, 2, Some(0.5)));
//! assert_eq!((rows[1].from, rows[1].to, rows[1].agreement), (3, 3, Some(1.0)));
//! ```

use super::labelled::StepRecord;
use super::throughput::{DAY_MS, WorkRecord};
use std::collections::{BTreeMap, HashMap};

/// Steps per block on the agreement page.
pub const BLOCK: usize = 200;

/// One block of one annotator's finished steps.
#[derive(Debug, Clone, PartialEq)]
pub struct DriftRow {
    /// The annotator.
    pub annotator: String,
    /// Position of the block's first step among their finished steps (1-based).
    pub from: usize,
    /// Position of its last step.
    pub to: usize,
    /// Items: (frontier, other annotator) pairs labelled by both.
    pub items: u64,
    /// Share of the items where they agree (`None` without items).
    pub agreement: Option<f64>,
}

/// Items and agreeing items of `name` on the steps `ids` (flagged and set-aside steps left out).
fn tally<'a>(
    by_id: &HashMap<i64, &StepRecord>,
    name: &str,
    ids: impl Iterator<Item = &'a i64>,
) -> (u64, u64) {
    let (mut items, mut agree) = (0u64, 0u64);
    for id in ids {
        let Some(step) = by_id.get(id).filter(|s| !s.left_out()) else {
            continue;
        };
        for f in &step.frontiers {
            let Some((_, mine)) = f.labels.iter().find(|(n, _)| n == name) else {
                continue;
            };
            for (_, other) in f.labels.iter().filter(|(n, _)| n != name) {
                items += 1;
                agree += u64::from(other == mine);
            }
        }
    }
    (items, agree)
}

fn share(items: u64, agree: u64) -> Option<f64> {
    (items > 0).then(|| agree as f64 / items as f64)
}

/// Agreement over time: `order` lists `(annotator, step id)` in the order each annotator
/// finished their steps (grouped by annotator); every `block` of them gives one row.
pub fn drift(steps: &[StepRecord], order: &[(String, i64)], block: usize) -> Vec<DriftRow> {
    let block = block.max(1);
    let by_id: HashMap<i64, &StepRecord> = steps.iter().map(|s| (s.step_id, s)).collect();
    let mut rows = Vec::new();
    for theirs in order.chunk_by(|a, b| a.0 == b.0) {
        let name = &theirs[0].0;
        for (k, chunk) in theirs.chunks(block).enumerate() {
            let (items, agree) = tally(&by_id, name, chunk.iter().map(|(_, id)| id));
            rows.push(DriftRow {
                annotator: name.clone(),
                from: k * block + 1,
                to: k * block + chunk.len(),
                items,
                agreement: share(items, agree),
            });
        }
    }
    rows
}

/// One UTC day of one annotator's finished steps.
#[derive(Debug, Clone, PartialEq)]
pub struct DayRow {
    /// The annotator.
    pub annotator: String,
    /// The day they first saved these steps, in days since 1970-01-01.
    pub day: i64,
    /// Steps they finished that day.
    pub steps: usize,
    /// Items: (frontier, other annotator) pairs labelled by both.
    pub items: u64,
    /// Share of the items where they agree (`None` without items).
    pub agreement: Option<f64>,
}

/// Agreement over time by day: each annotator's agreement with the others on the steps they
/// first saved on each UTC day, by annotator then day. Days without a step have no row.
///
/// ```
/// use ptp_calib::calib::drift::drift_by_day;
/// use ptp_calib::calib::labelled::{FrontierRecord, StepRecord};
/// use ptp_calib::calib::policy::Label::{Bad, NotBad};
/// use ptp_calib::calib::throughput::{WorkRecord, DAY_MS};
/// let step = |id, a, b| StepRecord { step_id: id, run: "r".into(), episode_id: "e".into(),
///     step: id, category: None, flagged: false, set_aside: false, frontiers: vec![FrontierRecord {
///         frontier_id: id, letter: "A".into(), score: 0.5, distance_m: None,
///         labels: vec![("ana".into(), a), ("ben".into(), b)], adjudication: None }] };
/// let steps = vec![step(1, Bad, Bad), step(2, Bad, NotBad), step(3, NotBad, NotBad)];
/// let w = |id, at| WorkRecord { annotator: "ana".into(), step_id: id, first_saved_at_ms: at, seconds: None };
/// let rows = drift_by_day(&steps, &[w(1, 0), w(2, 5), w(3, DAY_MS)]);
/// assert_eq!((rows[0].day, rows[0].steps, rows[0].agreement), (0, 2, Some(0.5)));
/// assert_eq!((rows[1].day, rows[1].agreement), (1, Some(1.0)));
/// ```
pub fn drift_by_day(steps: &[StepRecord], work: &[WorkRecord]) -> Vec<DayRow> {
    let by_id: HashMap<i64, &StepRecord> = steps.iter().map(|s| (s.step_id, s)).collect();
    let mut days: BTreeMap<(&str, i64), Vec<i64>> = BTreeMap::new();
    for w in work {
        days.entry((&w.annotator, w.first_saved_at_ms.div_euclid(DAY_MS)))
            .or_default()
            .push(w.step_id);
    }
    days.into_iter()
        .map(|((name, day), ids)| {
            let (items, agree) = tally(&by_id, name, ids.iter());
            DayRow {
                annotator: name.to_string(),
                day,
                steps: ids.len(),
                items,
                agreement: share(items, agree),
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::calib::labelled::FrontierRecord;
    use crate::calib::policy::Label::{Bad, NotBad};

    #[test]
    fn flagged_steps_and_lone_labels_are_no_items_and_annotators_are_apart() {
        let f = |labels: Vec<(&str, crate::calib::policy::Label)>| FrontierRecord {
            frontier_id: 0,
            letter: "A".into(),
            score: 0.5,
            distance_m: None,
            labels: labels
                .into_iter()
                .map(|(n, l)| (n.to_string(), l))
                .collect(),
            adjudication: None,
        };
        let s = |id, flagged, frontiers| StepRecord {
            step_id: id,
            run: "r".into(),
            episode_id: "e".into(),
            step: id,
            category: None,
            flagged,
            set_aside: false,
            frontiers,
        };
        let steps = vec![
            s(1, true, vec![f(vec![("ana", Bad), ("ben", NotBad)])]),
            s(2, false, vec![f(vec![("ana", Bad)])]),
            s(
                3,
                false,
                vec![f(vec![("ana", Bad), ("ben", Bad), ("cy", NotBad)])],
            ),
        ];
        let o = |n: &str, id| (n.to_string(), id);
        let rows = drift(
            &steps,
            &[o("ana", 1), o("ana", 2), o("ana", 3), o("ben", 3)],
            200,
        );
        assert_eq!(rows.len(), 2);
        assert_eq!((rows[0].items, rows[0].agreement), (2, Some(0.5)));
        assert_eq!((rows[0].from, rows[0].to), (1, 3));
        assert_eq!((rows[1].annotator.as_str(), rows[1].items), ("ben", 2));
        assert_eq!(drift(&steps, &[o("ana", 2)], 0)[0].agreement, None);
        assert!(drift(&steps, &[], 10).is_empty());
    }

    #[test]
    fn by_day_groups_by_annotator_then_utc_day_and_skips_flagged_steps() {
        let f = |a, b| FrontierRecord {
            frontier_id: 0,
            letter: "A".into(),
            score: 0.5,
            distance_m: None,
            labels: vec![("ana".into(), a), ("ben".into(), b)],
            adjudication: None,
        };
        let s = |id, flagged, fr| StepRecord {
            step_id: id,
            run: "r".into(),
            episode_id: "e".into(),
            step: id,
            category: None,
            flagged,
            set_aside: false,
            frontiers: vec![fr],
        };
        let steps = vec![
            s(1, false, f(Bad, Bad)),
            s(2, true, f(Bad, NotBad)),
            s(3, false, f(Bad, NotBad)),
        ];
        let w = |who: &str, id, at| WorkRecord {
            annotator: who.into(),
            step_id: id,
            first_saved_at_ms: at,
            seconds: None,
        };
        let day = DAY_MS;
        let rows = drift_by_day(
            &steps,
            &[
                w("ben", 3, 2 * day),
                w("ana", 1, day - 1),
                w("ana", 2, day),
                w("ana", 3, day + 7),
                w("ben", 1, 2 * day + 1),
            ],
        );
        let got: Vec<(&str, i64, usize, u64, Option<f64>)> = rows
            .iter()
            .map(|r| (r.annotator.as_str(), r.day, r.steps, r.items, r.agreement))
            .collect();
        assert_eq!(
            got,
            [
                ("ana", 0, 1, 1, Some(1.0)),
                // The flagged step is a step of the day, without items.
                ("ana", 1, 2, 1, Some(0.0)),
                ("ben", 2, 2, 2, Some(0.5)),
            ]
        );
        assert!(drift_by_day(&steps, &[]).is_empty());
    }
}
