//! Holm–Bonferroni step-down over one step's p-values (docs: the method).
//!
//! Sort the K p-values ascending (stable: ties keep input order) and find the largest m with
//! `p_(j) ≤ α / (K − j + 1)` for every j ≤ m. Frontiers (1)..(m) are *kept* (their null
//! hypothesis "this frontier is bad" is rejected); the others are *pruned*.

use std::fmt;

/// A significance level α in (0, 1].
#[derive(Debug, Clone, Copy, PartialEq, PartialOrd)]
pub struct Alpha(f64);

/// Why a value is not a valid α.
#[derive(Debug, Clone, PartialEq)]
pub struct AlphaError(pub f64);

impl fmt::Display for AlphaError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "alpha must be in (0, 1], got {}", self.0)
    }
}

impl std::error::Error for AlphaError {}

impl Alpha {
    /// Checks that `a` is in (0, 1].
    ///
    /// ```
    /// use ptp_calib::calib::holm::Alpha;
    /// assert!(Alpha::new(0.5).is_ok());
    /// assert!(Alpha::new(1.0).is_ok());
    /// assert!(Alpha::new(0.0).is_err());
    /// assert!(Alpha::new(1.01).is_err());
    /// assert!(Alpha::new(f64::NAN).is_err());
    /// ```
    pub fn new(a: f64) -> Result<Self, AlphaError> {
        if a > 0.0 && a <= 1.0 {
            Ok(Alpha(a))
        } else {
            Err(AlphaError(a))
        }
    }

    /// The value.
    ///
    /// ```
    /// # use ptp_calib::calib::holm::Alpha;
    /// assert_eq!(Alpha::new(0.25).unwrap().get(), 0.25);
    /// ```
    pub fn get(self) -> f64 {
        self.0
    }
}

impl std::str::FromStr for Alpha {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        let v: f64 = s
            .trim()
            .parse()
            .map_err(|_| format!("alpha must be a number in (0, 1], got {s:?}"))?;
        Alpha::new(v).map_err(|e| e.to_string())
    }
}

/// What to keep when the step-down rejects nothing (m = 0).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum OnEmpty {
    /// Keep every frontier and let the planner decide (the default).
    #[default]
    KeepAll,
    /// Keep only the argmax frontier(s), those with score exactly 1.
    Argmax,
}

impl std::str::FromStr for OnEmpty {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "keep-all" => Ok(OnEmpty::KeepAll),
            "argmax" => Ok(OnEmpty::Argmax),
            _ => Err(format!("on-empty must be keep-all or argmax, got {s:?}")),
        }
    }
}

/// The number m of hypotheses the step-down rejects, and which ones, written into `kept`.
///
/// `order` is scratch space (cleared and refilled) so hot loops need not allocate.
///
/// ```
/// use ptp_calib::calib::holm::{step_down_into, Alpha};
/// let (mut kept, mut order) = (Vec::new(), Vec::new());
/// // K = 3, α = 0.3: thresholds 0.1, 0.15, 0.3
/// let m = step_down_into(&[0.2, 0.05, 0.14], Alpha::new(0.3).unwrap(), &mut kept, &mut order);
/// assert_eq!(m, 3);
/// let m = step_down_into(&[0.2, 0.05, 0.16], Alpha::new(0.3).unwrap(), &mut kept, &mut order);
/// assert_eq!(m, 1);
/// assert_eq!(kept, vec![false, true, false]);
/// ```
pub fn step_down_into(
    p: &[f64],
    alpha: Alpha,
    kept: &mut Vec<bool>,
    order: &mut Vec<usize>,
) -> usize {
    let k = p.len();
    order.clear();
    order.extend(0..k);
    // Stable: equal p-values keep input order.
    order.sort_by(|&a, &b| p[a].total_cmp(&p[b]));
    kept.clear();
    kept.resize(k, false);
    let mut m = 0;
    for (j0, &i) in order.iter().enumerate() {
        // j = j0 + 1, threshold α / (K − j + 1) = α / (K − j0)
        if p[i] <= alpha.0 / (k - j0) as f64 {
            kept[i] = true;
            m += 1;
        } else {
            break;
        }
    }
    m
}

/// Holm step-down: which frontiers are kept (`true`) for the given p-values.
///
/// ```
/// use ptp_calib::calib::holm::{step_down, Alpha};
/// assert_eq!(step_down(&[0.01, 0.9], Alpha::new(0.05).unwrap()), vec![true, false]);
/// assert_eq!(step_down(&[0.5], Alpha::new(1.0).unwrap()), vec![true]);
/// ```
pub fn step_down(p: &[f64], alpha: Alpha) -> Vec<bool> {
    let (mut kept, mut order) = (Vec::new(), Vec::new());
    step_down_into(p, alpha, &mut kept, &mut order);
    kept
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// The definition read literally: the largest m such that every j ≤ m passes.
    fn brute_force(p: &[f64], alpha: f64) -> Vec<bool> {
        let k = p.len();
        let mut order: Vec<usize> = (0..k).collect();
        order.sort_by(|&a, &b| p[a].partial_cmp(&p[b]).unwrap());
        let mut best = 0;
        for m in 0..=k {
            if (1..=m).all(|j| p[order[j - 1]] <= alpha / (k - j + 1) as f64) {
                best = m;
            }
        }
        let mut kept = vec![false; k];
        for &i in &order[..best] {
            kept[i] = true;
        }
        kept
    }

    #[test]
    fn k_one() {
        let a = Alpha::new(0.1).unwrap();
        assert_eq!(step_down(&[0.1], a), vec![true]);
        assert_eq!(step_down(&[0.1000001], a), vec![false]);
    }

    #[test]
    fn alpha_one_keeps_everything_with_p_le_threshold() {
        let a = Alpha::new(1.0).unwrap();
        // K = 2: thresholds 0.5, 1.0; p = 1 always passes the last one
        assert_eq!(step_down(&[1.0, 0.4], a), vec![true, true]);
        assert_eq!(step_down(&[1.0, 0.6], a), vec![false, false]);
    }

    #[test]
    fn ties_keep_input_order_and_pass_together() {
        let a = Alpha::new(0.2).unwrap();
        // K = 3, thresholds 0.0667, 0.1, 0.2
        assert_eq!(step_down(&[0.05, 0.05, 0.5], a), vec![true, true, false]);
    }

    #[test]
    fn step_down_stops_at_first_failure() {
        let a = Alpha::new(0.3).unwrap();
        // sorted 0.05 ≤ 0.1 ok, 0.2 > 0.15 fail → 0.25 ≤ 0.3 would pass but is not reached
        assert_eq!(step_down(&[0.25, 0.05, 0.2], a), vec![false, true, false]);
    }

    fn p_strategy() -> impl Strategy<Value = Vec<f64>> {
        // Draw from a small grid so that ties are common.
        prop::collection::vec((1u32..=20).prop_map(|v| v as f64 / 20.0), 1..12)
    }

    proptest! {
        #[test]
        fn equals_brute_force(p in p_strategy(), a in 1u32..=100) {
            let alpha = Alpha::new(a as f64 / 100.0).unwrap();
            prop_assert_eq!(step_down(&p, alpha), brute_force(&p, alpha.get()));
        }

        #[test]
        fn kept_set_only_grows_with_alpha(p in p_strategy(), a in 1u32..=99, b in 1u32..=100) {
            let (lo, hi) = (a.min(b), a.max(b));
            let k_lo = step_down(&p, Alpha::new(lo as f64 / 100.0).unwrap());
            let k_hi = step_down(&p, Alpha::new(hi as f64 / 100.0).unwrap());
            for (l, h) in k_lo.iter().zip(&k_hi) {
                prop_assert!(!l | h);
            }
        }
    }
}
