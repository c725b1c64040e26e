//! How the step scores of bad and not-bad frontiers are spread: two histograms over the same
//! bins, for the calibration page. Pruning works when bad frontiers score low and good ones
//! high; these show how far apart the two really are.
//!
//! Scores `s` lie in (0, 1] and crowd near 0 (a softmax ratio), so the bins are on a log scale:
//! [`PER_DECADE`] bins per power of ten from the lowest decade that holds a score (at most
//! [`MAX_DECADES`] below 1) up to 1. A frontier with `s = 1` (its step's argmax, never pooled)
//! is counted apart. Frontiers count under a merge policy as the pool does: labelled under the
//! policy, in steps that are neither flagged nor set aside.
//!
//! ```
//! use ptp_calib::calib::distribution::score_histograms;
//! use ptp_calib::calib::labelled::{FrontierRecord, StepRecord};
//! use ptp_calib::calib::policy::{Label::{self, *}, Policy};
//! let f = |score: f64, l: Label| FrontierRecord { frontier_id: 0, letter: "A".into(), score,
//!     distance_m: None, labels: vec![("ana".into(), l), ("ben".into(), l)], adjudication: None };
//! let step = StepRecord { step_id: 1, run: "r".into(), episode_id: "e".into(), step: 0,
//!     category: None, flagged: false, set_aside: false,
//!     frontiers: vec![f(1.0, NotBad), f(0.5, NotBad), f(0.002, Bad), f(0.003, Bad)] };
//! let h = score_histograms(&[step], Policy::Both);
//! assert_eq!(h.lowest_decade, -3);
//! assert_eq!(h.bad.iter().sum::<u64>(), 2);
//! assert_eq!((h.not_bad.iter().sum::<u64>(), h.not_bad_argmax), (1, 1));
//! assert_eq!(h.bad_median, Some(0.0025));
//! ```

use super::labelled::StepRecord;
use super::policy::{Label, Policy};
use super::throughput::median;

/// Bins per power of ten.
pub const PER_DECADE: usize = 4;

/// Most decades below 1 the bins reach; lower scores go in the first bin.
pub const MAX_DECADES: i32 = 8;

/// The two histograms over the same bins.
#[derive(Debug, Clone, PartialEq)]
pub struct ScoreHistograms {
    /// The first bin starts at `10^lowest_decade` (−8 to −1).
    pub lowest_decade: i32,
    /// Bad frontiers with s < 1, per bin (lowest first).
    pub bad: Vec<u64>,
    /// Not-bad frontiers with s < 1, per bin.
    pub not_bad: Vec<u64>,
    /// Bad frontiers with s = 1 (not pooled).
    pub bad_argmax: u64,
    /// Not-bad frontiers with s = 1.
    pub not_bad_argmax: u64,
    /// Median score of the bad frontiers with s < 1.
    pub bad_median: Option<f64>,
    /// Median score of the not-bad frontiers with s < 1.
    pub not_bad_median: Option<f64>,
}

impl ScoreHistograms {
    /// The bins' edges: `bins + 1` values from `10^lowest_decade` to 1.
    pub fn edges(&self) -> Vec<f64> {
        (0..=self.bad.len())
            .map(|k| 10f64.powf(f64::from(self.lowest_decade) + k as f64 / PER_DECADE as f64))
            .collect()
    }
}

/// The bin of a score below 1, given the lowest decade.
fn bin(s: f64, lowest: i32, bins: usize) -> usize {
    let at = ((s.log10() - f64::from(lowest)) * PER_DECADE as f64).floor();
    if at.is_nan() || at < 0.0 {
        0
    } else {
        (at as usize).min(bins - 1)
    }
}

/// The score histograms of bad and not-bad frontiers under `policy`.
pub fn score_histograms(steps: &[StepRecord], policy: Policy) -> ScoreHistograms {
    let mut below: Vec<(f64, Label)> = Vec::new();
    let (mut bad_argmax, mut not_bad_argmax) = (0, 0);
    for s in steps.iter().filter(|s| !s.left_out()) {
        for f in &s.frontiers {
            let Some(l) = f.final_label(policy) else {
                continue;
            };
            if f.score >= 1.0 {
                match l {
                    Label::Bad => bad_argmax += 1,
                    Label::NotBad => not_bad_argmax += 1,
                }
            } else if f.score > 0.0 {
                below.push((f.score, l));
            }
        }
    }
    let lowest = below
        .iter()
        .map(|(s, _)| s.log10().floor() as i32)
        .min()
        .unwrap_or(-1)
        .clamp(-MAX_DECADES, -1);
    let bins = (-lowest) as usize * PER_DECADE;
    let (mut bad, mut not_bad) = (vec![0; bins], vec![0; bins]);
    let (mut bad_s, mut not_bad_s) = (Vec::new(), Vec::new());
    for (s, l) in below {
        let k = bin(s, lowest, bins);
        match l {
            Label::Bad => {
                bad[k] += 1;
                bad_s.push(s);
            }
            Label::NotBad => {
                not_bad[k] += 1;
                not_bad_s.push(s);
            }
        }
    }
    ScoreHistograms {
        lowest_decade: lowest,
        bad,
        not_bad,
        bad_argmax,
        not_bad_argmax,
        bad_median: median(&bad_s),
        not_bad_median: median(&not_bad_s),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::calib::labelled::FrontierRecord;
    use crate::calib::policy::Label::{Bad, NotBad};

    fn f(score: f64, a: Label, b: Label) -> FrontierRecord {
        FrontierRecord {
            frontier_id: 0,
            letter: "A".into(),
            score,
            distance_m: None,
            labels: vec![("ana".into(), a), ("ben".into(), b)],
            adjudication: None,
        }
    }

    fn step(frontiers: Vec<FrontierRecord>, flagged: bool) -> StepRecord {
        StepRecord {
            step_id: 1,
            run: "r".into(),
            episode_id: "e".into(),
            step: 0,
            category: None,
            flagged,
            set_aside: false,
            frontiers,
        }
    }

    #[test]
    fn empty_and_left_out_steps() {
        let h = score_histograms(&[], Policy::Both);
        assert_eq!(h.lowest_decade, -1);
        assert_eq!((h.bad.len(), h.not_bad.len()), (PER_DECADE, PER_DECADE));
        assert!(h.bad.iter().chain(&h.not_bad).all(|c| *c == 0));
        assert_eq!((h.bad_median, h.not_bad_median), (None, None));
        let flagged = step(vec![f(0.5, Bad, Bad)], true);
        assert_eq!(score_histograms(&[flagged], Policy::Both).bad, vec![0; 4]);
    }

    #[test]
    fn bins_are_a_quarter_decade_from_the_lowest_score_to_one() {
        let s = step(
            vec![
                f(1.0, Bad, Bad),
                f(0.99, Bad, Bad),
                f(0.1, Bad, Bad),
                f(0.0999, NotBad, NotBad),
                f(0.011, Bad, Bad),
                // Disputed: not bad under `both`, bad under `either`, none under `adjudicated`.
                f(0.05, Bad, NotBad),
            ],
            false,
        );
        let h = score_histograms(std::slice::from_ref(&s), Policy::Both);
        assert_eq!(h.lowest_decade, -2);
        // Bins from 10^-2: [0.01, 0.0178), [0.0178, 0.0316), [0.0316, 0.0562), [0.0562, 0.1),
        // [0.1, 0.178), … [0.562, 1).
        assert_eq!(h.bad, vec![1, 0, 0, 0, 1, 0, 0, 1]);
        assert_eq!(h.not_bad, vec![0, 0, 1, 1, 0, 0, 0, 0]);
        assert_eq!((h.bad_argmax, h.not_bad_argmax), (1, 0));
        assert_eq!(h.bad_median, Some(0.1));
        let e = h.edges();
        assert_eq!(e.len(), 9);
        assert!((e[0] - 0.01).abs() < 1e-15 && (e[8] - 1.0).abs() < 1e-12);
        assert!((e[4] - 0.1).abs() < 1e-15);
        let either = score_histograms(std::slice::from_ref(&s), Policy::Either);
        assert_eq!(either.bad.iter().sum::<u64>(), 4);
        let adjudicated = score_histograms(&[s], Policy::Adjudicated);
        assert_eq!(
            adjudicated.bad.iter().sum::<u64>() + adjudicated.not_bad.iter().sum::<u64>(),
            4
        );
    }

    #[test]
    fn tiny_scores_share_the_first_bin() {
        let s = step(
            vec![
                f(f64::MIN_POSITIVE, Bad, Bad),
                f(1e-9, Bad, Bad),
                f(5e-9, Bad, Bad),
            ],
            false,
        );
        let h = score_histograms(&[s], Policy::Both);
        assert_eq!(h.lowest_decade, -MAX_DECADES);
        assert_eq!(h.bad.len(), 32);
        assert_eq!(h.bad[0], 3);
    }
}
