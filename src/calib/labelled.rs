//! Labelled steps as plain values: what the store hands the core for agreement, pooling and
//! evaluation, and the bad pool (docs: the method).

use super::policy::{Label, Policy};

/// One frontier with its labels.
#[derive(Debug, Clone, PartialEq)]
pub struct FrontierRecord {
    /// Database id.
    pub frontier_id: i64,
    /// The letter shown to the VLM.
    pub letter: String,
    /// The recomputed step score in (0, 1].
    pub score: f64,
    /// Geodesic distance in metres, `None` when unreachable or unknown.
    pub distance_m: Option<f64>,
    /// Every annotator's current label, ordered by annotator name.
    pub labels: Vec<(String, Label)>,
    /// The adjudicator's decision, if any.
    pub adjudication: Option<Label>,
}

impl FrontierRecord {
    /// The final label under `policy` (see [`Policy::final_label`]).
    pub fn final_label(&self, policy: Policy) -> Option<Label> {
        let labels: Vec<Label> = self.labels.iter().map(|(_, l)| *l).collect();
        policy.final_label(&labels, self.adjudication)
    }
}

/// One step with its frontiers in the logger's order.
#[derive(Debug, Clone, PartialEq)]
pub struct StepRecord {
    /// Database id.
    pub step_id: i64,
    /// The run's name.
    pub run: String,
    /// The logger's episode id.
    pub episode_id: String,
    /// Step number within the episode.
    pub step: i64,
    /// The question's category, if logged.
    pub category: Option<String>,
    /// True when an annotator flagged the step and the flag is unresolved: such steps are left
    /// out of agreement, export and evaluation.
    pub flagged: bool,
    /// True when a reviewer set the step aside (its flags resolved as broken for good): left
    /// out as a flagged step is, and counted apart.
    pub set_aside: bool,
    /// Frontiers in input order.
    pub frontiers: Vec<FrontierRecord>,
}

impl StepRecord {
    /// Whether the step is left out of agreement, export and evaluation: an open flag, or set
    /// aside.
    pub fn left_out(&self) -> bool {
        self.flagged || self.set_aside
    }
}

/// A frontier that would be in the bad pool but has s = 1 (a per-step argmax, ties included).
#[derive(Debug, Clone, PartialEq)]
pub struct Excluded {
    /// Index of the step in the input slice.
    pub step: usize,
    /// Index of the frontier in its step.
    pub frontier: usize,
    /// Why it is left out.
    pub reason: &'static str,
}

/// The bad pool under a policy: which frontiers, their scores, and what was left out.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Pool {
    /// `(step index, frontier index)` of every pooled frontier, in input order.
    pub members: Vec<(usize, usize)>,
    /// Their scores, in the same order (unsorted).
    pub scores: Vec<f64>,
    /// Bad frontiers left out because s = 1.
    pub excluded: Vec<Excluded>,
    /// Frontiers labelled under the policy (in unflagged, included steps).
    pub labelled: usize,
    /// Of those, how many are bad (pooled + excluded).
    pub bad: usize,
    /// Steps left out because they are flagged (an open flag, not set aside).
    pub flagged_steps: usize,
    /// Steps left out because a reviewer set them aside.
    pub set_aside_steps: usize,
}

/// Reason written for argmax exclusions.
pub const ARGMAX_REASON: &str = "argmax (s = 1)";

/// Builds the bad pool from the steps for which `include(step_index)` is true, with final labels
/// given by `label(step_index, frontier_index)` (`None`: not labelled under the policy).
///
/// Flagged steps are skipped and counted. The closure form lets the noise ablation pass
/// inverted labels and the evaluation pass fold membership without copying the steps.
///
/// ```
/// use ptp_calib::calib::labelled::{build_pool, FrontierRecord, StepRecord};
/// use ptp_calib::calib::policy::{Label, Policy};
/// let f = |score: f64, a: Label, b: Label| FrontierRecord {
///     frontier_id: 0, letter: "A".into(), score, distance_m: None,
///     labels: vec![("ana".into(), a), ("ben".into(), b)], adjudication: None,
/// };
/// let step = StepRecord { step_id: 1, run: "r".into(), episode_id: "e".into(), step: 0,
///     category: None, flagged: false, set_aside: false,
///     frontiers: vec![f(1.0, Label::Bad, Label::Bad), f(0.3, Label::Bad, Label::Bad), f(0.2, Label::Bad, Label::NotBad)] };
/// let steps = vec![step];
/// let pool = build_pool(&steps, |_| true, |s, i| steps[s].frontiers[i].final_label(Policy::Both));
/// assert_eq!(pool.scores, vec![0.3]);
/// assert_eq!(pool.excluded.len(), 1);
/// assert_eq!((pool.labelled, pool.bad), (3, 2));
/// ```
pub fn build_pool(
    steps: &[StepRecord],
    include: impl Fn(usize) -> bool,
    label: impl Fn(usize, usize) -> Option<Label>,
) -> Pool {
    let mut pool = Pool::default();
    for (si, step) in steps.iter().enumerate() {
        if !include(si) {
            continue;
        }
        if step.set_aside {
            pool.set_aside_steps += 1;
            continue;
        }
        if step.flagged {
            pool.flagged_steps += 1;
            continue;
        }
        for (fi, f) in step.frontiers.iter().enumerate() {
            let Some(l) = label(si, fi) else { continue };
            pool.labelled += 1;
            if !l.is_bad() {
                continue;
            }
            pool.bad += 1;
            if f.score == 1.0 {
                pool.excluded.push(Excluded {
                    step: si,
                    frontier: fi,
                    reason: ARGMAX_REASON,
                });
            } else {
                pool.members.push((si, fi));
                pool.scores.push(f.score);
            }
        }
    }
    pool
}

/// [`build_pool`] over every step with the policy's own final labels.
///
/// ```
/// use ptp_calib::calib::labelled::policy_pool;
/// use ptp_calib::calib::policy::Policy;
/// assert!(policy_pool(&[], Policy::Both).scores.is_empty());
/// ```
pub fn policy_pool(steps: &[StepRecord], policy: Policy) -> Pool {
    build_pool(
        steps,
        |_| true,
        |s, f| steps[s].frontiers[f].final_label(policy),
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::calib::policy::Policy;

    #[test]
    fn flagged_and_set_aside_steps_are_left_out_of_the_pool_and_counted_apart() {
        let f = |score: f64| FrontierRecord {
            frontier_id: 0,
            letter: "A".into(),
            score,
            distance_m: None,
            labels: vec![("ana".into(), Label::Bad), ("ben".into(), Label::Bad)],
            adjudication: None,
        };
        let step = |id: i64, flagged: bool, set_aside: bool| StepRecord {
            step_id: id,
            run: "r".into(),
            episode_id: "e".into(),
            step: id,
            category: None,
            flagged,
            set_aside,
            frontiers: vec![f(0.25), f(0.5)],
        };
        let steps = vec![
            step(1, false, false),
            step(2, true, false),
            step(3, false, true),
            step(4, true, true),
        ];
        let pool = build_pool(
            &steps,
            |_| true,
            |s, i| steps[s].frontiers[i].final_label(Policy::Both),
        );
        assert_eq!(pool.scores, vec![0.25, 0.5]);
        assert_eq!((pool.flagged_steps, pool.set_aside_steps), (1, 2));
        assert!(!steps[0].left_out() && steps[1].left_out() && steps[2].left_out());
    }
}
