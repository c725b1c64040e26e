//! One step of Prune-Then-Plan: scores → p-values → kept / pruned → chosen (docs: the method).

use super::ecdf::Ecdf;
use super::holm::{Alpha, OnEmpty, step_down_into};
use super::score::{ScoreError, Signal, confidences_into, step_scores_into};
use std::fmt;

/// Why a step cannot be pruned.
#[derive(Debug, Clone, PartialEq)]
pub enum PruneError {
    /// The logits or confidences are invalid.
    Score(ScoreError),
    /// `distances` does not have one entry per frontier.
    DistanceCount {
        /// Number of frontiers.
        frontiers: usize,
        /// Number of distances given.
        distances: usize,
    },
    /// A distance is negative or not finite (index, value).
    BadDistance(usize, f64),
}

impl fmt::Display for PruneError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            PruneError::Score(e) => e.fmt(f),
            PruneError::DistanceCount {
                frontiers,
                distances,
            } => {
                write!(f, "{frontiers} frontiers but {distances} distances")
            }
            PruneError::BadDistance(i, d) => {
                write!(
                    f,
                    "frontier {i}: distance_m must be finite and ≥ 0, got {d}"
                )
            }
        }
    }
}

impl std::error::Error for PruneError {}

impl From<ScoreError> for PruneError {
    fn from(e: ScoreError) -> Self {
        PruneError::Score(e)
    }
}

/// The outcome of one step, arrays in the input's frontier order.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct StepOutcome {
    /// Softmax of the logits, or the confidences as given.
    pub confidences: Vec<f64>,
    /// Step scores in (0, 1].
    pub scores: Vec<f64>,
    /// Smoothed p-values against the bad pool.
    pub p_values: Vec<f64>,
    /// Kept (`true`) or pruned.
    pub kept: Vec<bool>,
    /// Index of the chosen frontier, `None` when no kept frontier is reachable.
    pub chosen: Option<usize>,
    /// The step-down rejected nothing and the empty-set policy decided what is kept.
    pub fallback: bool,
    order: Vec<usize>,
}

/// Prunes one step and plans: see the module docs and docs/src/method.md.
///
/// `distances[i]` is frontier `i`'s geodesic distance in metres, `None` when unreachable.
///
/// ```
/// use ptp_calib::calib::{ecdf::Ecdf, holm::{Alpha, OnEmpty}, prune::prune_step, score::Signal};
/// let pool = Ecdf::from_scores(vec![0.05, 0.1, 0.2, 0.3]).unwrap();
/// let out = prune_step(
///     &pool,
///     Signal::Confidences(&[0.6, 0.3, 0.06]),
///     &[Some(4.0), Some(1.0), Some(0.5)],
///     Alpha::new(0.5).unwrap(),
///     OnEmpty::KeepAll,
/// ).unwrap();
/// // scores 1, 0.5, 0.1 → p = 1/5, 1/5, 3/5; thresholds 1/6, 1/4, 1/2
/// assert_eq!(out.p_values, vec![0.2, 0.2, 0.6]);
/// assert!(out.fallback);                         // 0.2 > 1/6: nothing rejected,
/// assert_eq!(out.kept, vec![true, true, true]);   // so every frontier is kept...
/// assert_eq!(out.chosen, Some(2));                // ...and the closest one is chosen
/// ```
pub fn prune_step(
    ecdf: &Ecdf,
    signal: Signal<'_>,
    distances: &[Option<f64>],
    alpha: Alpha,
    on_empty: OnEmpty,
) -> Result<StepOutcome, PruneError> {
    let mut out = StepOutcome::default();
    prune_step_into(ecdf, signal, distances, alpha, on_empty, &mut out)?;
    Ok(out)
}

/// [`prune_step`] into a reused outcome, so a stream of steps allocates nothing per step.
///
/// ```
/// use ptp_calib::calib::{ecdf::Ecdf, holm::{Alpha, OnEmpty}, prune::{prune_step_into, StepOutcome}, score::Signal};
/// let pool = Ecdf::from_scores(vec![0.5; 99]).unwrap();
/// let mut out = StepOutcome::default();
/// prune_step_into(&pool, Signal::Logits(&[0.0, -5.0]), &[None, Some(2.0)],
///                 Alpha::new(0.1).unwrap(), OnEmpty::KeepAll, &mut out).unwrap();
/// // s = 1 → p = 1/100 kept; s = e^-5 → p = 1 pruned. The kept one is unreachable.
/// assert_eq!(out.kept, vec![true, false]);
/// assert_eq!(out.chosen, None);
/// ```
pub fn prune_step_into(
    ecdf: &Ecdf,
    signal: Signal<'_>,
    distances: &[Option<f64>],
    alpha: Alpha,
    on_empty: OnEmpty,
    out: &mut StepOutcome,
) -> Result<(), PruneError> {
    let k = signal.len();
    if distances.len() != k {
        return Err(PruneError::DistanceCount {
            frontiers: k,
            distances: distances.len(),
        });
    }
    for (i, d) in distances.iter().enumerate() {
        if let Some(d) = *d {
            if !(d.is_finite() && d >= 0.0) {
                return Err(PruneError::BadDistance(i, d));
            }
        }
    }
    step_scores_into(signal, &mut out.scores)?;
    confidences_into(signal, &mut out.confidences)?;
    out.p_values.clear();
    out.p_values
        .extend(out.scores.iter().map(|s| ecdf.p_value(*s)));
    let m = step_down_into(&out.p_values, alpha, &mut out.kept, &mut out.order);
    out.fallback = m == 0;
    if out.fallback {
        match on_empty {
            OnEmpty::KeepAll => out.kept.iter_mut().for_each(|k| *k = true),
            OnEmpty::Argmax => {
                for (kept, s) in out.kept.iter_mut().zip(&out.scores) {
                    *kept = *s == 1.0;
                }
            }
        }
    }
    out.chosen = choose(&out.kept, &out.scores, distances);
    Ok(())
}

/// The planner: among kept, reachable frontiers the smallest distance; ties go to the higher
/// score, then to the earlier input position.
///
/// ```
/// use ptp_calib::calib::prune::choose;
/// let kept = [true, true, true];
/// assert_eq!(choose(&kept, &[0.5, 0.9, 0.9], &[Some(1.0), Some(1.0), Some(1.0)]), Some(1));
/// assert_eq!(choose(&kept, &[0.5, 0.9, 0.9], &[None, None, None]), None);
/// ```
pub fn choose(kept: &[bool], scores: &[f64], distances: &[Option<f64>]) -> Option<usize> {
    let mut best: Option<(usize, f64)> = None;
    for i in 0..kept.len() {
        let Some(d) = distances[i] else { continue };
        if !kept[i] {
            continue;
        }
        best = match best {
            None => Some((i, d)),
            Some((j, bd)) => {
                if d < bd || (d == bd && scores[i] > scores[j]) {
                    Some((i, d))
                } else {
                    Some((j, bd))
                }
            }
        };
    }
    best.map(|(i, _)| i)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn pool() -> Ecdf {
        Ecdf::from_scores(vec![0.05, 0.1, 0.2, 0.3]).unwrap()
    }

    #[test]
    fn empty_set_fallback_both_ways() {
        let signal = Signal::Confidences(&[0.6, 0.6, 0.06]);
        let d = [Some(4.0), Some(3.0), Some(0.5)];
        let a = Alpha::new(0.05).unwrap();
        let keep_all = prune_step(&pool(), signal, &d, a, OnEmpty::KeepAll).unwrap();
        assert!(keep_all.fallback);
        assert_eq!(keep_all.kept, vec![true, true, true]);
        assert_eq!(keep_all.chosen, Some(2));
        let argmax = prune_step(&pool(), signal, &d, a, OnEmpty::Argmax).unwrap();
        assert!(argmax.fallback);
        assert_eq!(argmax.kept, vec![true, true, false]); // both argmax ties
        assert_eq!(argmax.chosen, Some(1)); // the closer of the two
    }

    #[test]
    fn alpha_one_and_k_one() {
        let out = prune_step(
            &pool(),
            Signal::Logits(&[3.0]),
            &[Some(2.0)],
            Alpha::new(1.0).unwrap(),
            OnEmpty::KeepAll,
        )
        .unwrap();
        // s = 1 → p = 1/5 ≤ 1 → kept without fallback
        assert_eq!(out.p_values, vec![0.2]);
        assert_eq!(out.kept, vec![true]);
        assert!(!out.fallback);
        assert_eq!(out.chosen, Some(0));
        let out = prune_step(
            &pool(),
            Signal::Logits(&[3.0]),
            &[Some(2.0)],
            Alpha::new(0.1).unwrap(),
            OnEmpty::KeepAll,
        )
        .unwrap();
        assert!(out.fallback);
        assert_eq!(out.kept, vec![true]);
    }

    #[test]
    fn tie_rules_for_choice() {
        let kept = [true, true, true, false];
        let scores = [0.4, 0.7, 0.7, 1.0];
        let d = [Some(1.0), Some(1.0), Some(1.0), Some(0.1)];
        assert_eq!(choose(&kept, &scores, &d), Some(1));
    }

    #[test]
    fn bad_distances_refused() {
        let a = Alpha::new(0.5).unwrap();
        assert!(matches!(
            prune_step(
                &pool(),
                Signal::Logits(&[1.0]),
                &[Some(-1.0)],
                a,
                OnEmpty::KeepAll
            ),
            Err(PruneError::BadDistance(0, _))
        ));
        assert!(matches!(
            prune_step(&pool(), Signal::Logits(&[1.0]), &[], a, OnEmpty::KeepAll),
            Err(PruneError::DistanceCount { .. })
        ));
    }

    proptest! {
        #[test]
        fn p_in_unit_interval_and_non_increasing(pool in prop::collection::vec(1u32..=1000, 1..50), s in prop::collection::vec(1u32..=1000, 2..20)) {
            let e = Ecdf::from_scores(pool.iter().map(|v| *v as f64 / 1000.0).collect()).unwrap();
            let mut s: Vec<f64> = s.iter().map(|v| *v as f64 / 1000.0).collect();
            s.sort_by(f64::total_cmp);
            let mut last = f64::INFINITY;
            for x in s {
                let p = e.p_value(x);
                prop_assert!(p > 0.0 && p <= 1.0);
                prop_assert!(p <= last);
                last = p;
            }
        }

        #[test]
        fn kept_set_grows_with_alpha_end_to_end(z in prop::collection::vec(-5.0f64..5.0, 1..10), a in 1u32..100, b in 1u32..=100) {
            let e = pool();
            let d: Vec<Option<f64>> = z.iter().map(|_| Some(1.0)).collect();
            let (lo, hi) = (a.min(b) as f64 / 100.0, a.max(b) as f64 / 100.0);
            let r_lo = prune_step(&e, Signal::Logits(&z), &d, Alpha::new(lo).unwrap(), OnEmpty::Argmax).unwrap();
            let r_hi = prune_step(&e, Signal::Logits(&z), &d, Alpha::new(hi).unwrap(), OnEmpty::Argmax).unwrap();
            if !r_lo.fallback {
                for (l, h) in r_lo.kept.iter().zip(&r_hi.kept) {
                    prop_assert!(!l | h);
                }
            }
        }
    }
}
