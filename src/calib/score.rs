//! Step scores and confidences (docs: the method).
//!
//! A step's frontiers carry either next-token logits `z` or confidences `c`. The *step score* of
//! frontier `i` is `s_i = c_i / max_j c_j`, which lies in (0, 1] and is exactly 1 for every
//! argmax frontier (ties included). From logits it is computed as `exp(z_i − max z)`, which
//! neither overflows nor divides.
//!
//! A logit gap beyond ~745 (a logger's sentinel such as −1e4) underflows `exp` to 0, and a gap
//! beyond ~708 to a subnormal number; such a score is clamped to [`MIN_SCORE`], the smallest
//! positive normal double, so every score stays in (0, 1] wherever it is used: `prune`, import
//! and the exports all take their scores from here.

use std::fmt;

/// What a step's frontiers carry: one logit each, or one confidence each.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Signal<'a> {
    /// Next-token logits, any finite values.
    Logits(&'a [f64]),
    /// Confidences, each finite in (0, 1].
    Confidences(&'a [f64]),
}

impl Signal<'_> {
    /// Number of frontiers.
    ///
    /// ```
    /// use ptp_calib::calib::score::Signal;
    /// assert_eq!(Signal::Logits(&[1.0, 2.0]).len(), 2);
    /// ```
    pub fn len(&self) -> usize {
        match self {
            Signal::Logits(v) | Signal::Confidences(v) => v.len(),
        }
    }

    /// True when the step has no frontier (always refused by the scoring functions).
    ///
    /// ```
    /// use ptp_calib::calib::score::Signal;
    /// assert!(Signal::Confidences(&[]).is_empty());
    /// ```
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// Why a step's logits or confidences cannot be scored.
#[derive(Debug, Clone, PartialEq)]
pub enum ScoreError {
    /// The step has no frontier.
    Empty,
    /// A logit is NaN or infinite (index of the frontier).
    NonFiniteLogit(usize),
    /// A confidence is not finite or not in (0, 1] (index of the frontier, value).
    BadConfidence(usize, f64),
}

impl fmt::Display for ScoreError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ScoreError::Empty => write!(f, "a step needs at least one frontier"),
            ScoreError::NonFiniteLogit(i) => write!(f, "frontier {i}: logit must be finite"),
            ScoreError::BadConfidence(i, c) => {
                write!(
                    f,
                    "frontier {i}: confidence must be finite and in (0, 1], got {c}"
                )
            }
        }
    }
}

impl std::error::Error for ScoreError {}

fn check(signal: Signal<'_>) -> Result<(), ScoreError> {
    match signal {
        Signal::Logits(z) => {
            if z.is_empty() {
                return Err(ScoreError::Empty);
            }
            if let Some(i) = z.iter().position(|v| !v.is_finite()) {
                return Err(ScoreError::NonFiniteLogit(i));
            }
        }
        Signal::Confidences(c) => {
            if c.is_empty() {
                return Err(ScoreError::Empty);
            }
            if let Some(i) = c
                .iter()
                .position(|v| !(v.is_finite() && *v > 0.0 && *v <= 1.0))
            {
                return Err(ScoreError::BadConfidence(i, c[i]));
            }
        }
    }
    Ok(())
}

/// The smallest step score: `f64::MIN_POSITIVE` (2.2e-308), what an underflowing score becomes.
pub const MIN_SCORE: f64 = f64::MIN_POSITIVE;

/// Clamps an underflowed (zero or subnormal) score up to [`MIN_SCORE`].
fn clamp(s: f64) -> f64 {
    s.max(MIN_SCORE)
}

fn max_of(v: &[f64]) -> f64 {
    v.iter().copied().fold(f64::NEG_INFINITY, f64::max)
}

/// Step scores `s_i` in (0, 1]: `exp(z_i − max z)` from logits, `c_i / max c` from confidences,
/// each at least [`MIN_SCORE`].
///
/// ```
/// use ptp_calib::calib::score::{step_scores, Signal, MIN_SCORE};
/// let s = step_scores(Signal::Logits(&[2.0, 2.0, 1.0])).unwrap();
/// assert_eq!(s[0], 1.0);
/// assert_eq!(s[1], 1.0); // ties at the top all score exactly 1
/// assert!((s[2] - (-1.0f64).exp()).abs() < 1e-15);
/// let s = step_scores(Signal::Confidences(&[0.5, 0.25])).unwrap();
/// assert_eq!(s, vec![1.0, 0.5]);
/// // A sentinel logit underflows exp to 0: clamped to the smallest normal double.
/// assert_eq!(step_scores(Signal::Logits(&[3.0, -1e4])).unwrap(), vec![1.0, MIN_SCORE]);
/// ```
pub fn step_scores(signal: Signal<'_>) -> Result<Vec<f64>, ScoreError> {
    let mut out = Vec::with_capacity(signal.len());
    step_scores_into(signal, &mut out)?;
    Ok(out)
}

/// [`step_scores`] into a reused buffer (cleared first), for hot loops.
///
/// ```
/// use ptp_calib::calib::score::{step_scores_into, Signal};
/// let mut buf = Vec::new();
/// step_scores_into(Signal::Logits(&[0.0, 0.0]), &mut buf).unwrap();
/// assert_eq!(buf, vec![1.0, 1.0]);
/// ```
pub fn step_scores_into(signal: Signal<'_>, out: &mut Vec<f64>) -> Result<(), ScoreError> {
    check(signal)?;
    out.clear();
    match signal {
        Signal::Logits(z) => {
            let m = max_of(z);
            out.extend(z.iter().map(|v| clamp((v - m).exp())));
        }
        Signal::Confidences(c) => {
            let m = max_of(c);
            out.extend(c.iter().map(|v| clamp(v / m)));
        }
    }
    Ok(())
}

/// Confidences: `softmax(z)` from logits, the given values from confidences.
///
/// ```
/// use ptp_calib::calib::score::{confidences, Signal};
/// let c = confidences(Signal::Logits(&[0.0, 0.0])).unwrap();
/// assert_eq!(c, vec![0.5, 0.5]);
/// ```
pub fn confidences(signal: Signal<'_>) -> Result<Vec<f64>, ScoreError> {
    let mut out = Vec::with_capacity(signal.len());
    confidences_into(signal, &mut out)?;
    Ok(out)
}

/// [`confidences`] into a reused buffer (cleared first).
///
/// ```
/// use ptp_calib::calib::score::{confidences_into, Signal};
/// let mut buf = vec![9.0];
/// confidences_into(Signal::Confidences(&[0.2]), &mut buf).unwrap();
/// assert_eq!(buf, vec![0.2]);
/// ```
pub fn confidences_into(signal: Signal<'_>, out: &mut Vec<f64>) -> Result<(), ScoreError> {
    check(signal)?;
    out.clear();
    match signal {
        Signal::Logits(z) => softmax_into(z, out),
        Signal::Confidences(c) => out.extend_from_slice(c),
    }
    Ok(())
}

/// Numerically stable softmax of finite logits (empty in, empty out).
///
/// ```
/// use ptp_calib::calib::score::softmax;
/// let p = softmax(&[1000.0, 1000.0, 1000.0 - 2f64.ln()]);
/// assert!((p[0] - 0.4).abs() < 1e-12 && (p[2] - 0.2).abs() < 1e-12);
/// ```
pub fn softmax(z: &[f64]) -> Vec<f64> {
    let mut out = Vec::with_capacity(z.len());
    softmax_into(z, &mut out);
    out
}

fn softmax_into(z: &[f64], out: &mut Vec<f64>) {
    let m = max_of(z);
    let start = out.len();
    let mut sum = 0.0;
    for v in z {
        let e = (v - m).exp();
        sum += e;
        out.push(e);
    }
    for e in &mut out[start..] {
        *e /= sum;
    }
}

/// Indices of the argmax frontiers (every index whose score is exactly 1).
///
/// ```
/// use ptp_calib::calib::score::argmax_indices;
/// assert_eq!(argmax_indices(&[1.0, 0.3, 1.0]), vec![0, 2]);
/// ```
pub fn argmax_indices(scores: &[f64]) -> Vec<usize> {
    scores
        .iter()
        .enumerate()
        .filter(|(_, s)| **s == 1.0)
        .map(|(i, _)| i)
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn logit_scores_match_confidence_ratio() {
        let z = [3.0, 1.5, -2.0, 3.0];
        let s = step_scores(Signal::Logits(&z)).unwrap();
        let c = softmax(&z);
        let cmax = c.iter().copied().fold(0.0, f64::max);
        for (si, ci) in s.iter().zip(&c) {
            assert!((si - ci / cmax).abs() < 1e-12);
        }
        assert_eq!(s[0], 1.0);
        assert_eq!(s[3], 1.0);
    }

    #[test]
    fn huge_logits_do_not_overflow() {
        let s = step_scores(Signal::Logits(&[1e300, 1e300 - 1e299])).unwrap();
        assert_eq!(s, vec![1.0, MIN_SCORE]);
        let c = confidences(Signal::Logits(&[800.0, 799.0])).unwrap();
        assert!(c.iter().all(|v| v.is_finite()));
    }

    #[test]
    fn underflowing_scores_are_clamped_to_the_smallest_normal() {
        assert_eq!(MIN_SCORE, 2.2250738585072014e-308);
        // A logger's sentinel: exp(-10003) is 0.
        let s = step_scores(Signal::Logits(&[3.0, -1e4, 2.0])).unwrap();
        assert_eq!(s, vec![1.0, MIN_SCORE, (-1.0f64).exp()]);
        // Gap 740: exp gives a subnormal (> 0 but below MIN_POSITIVE), clamped too.
        assert!((-740.0f64).exp() > 0.0 && (-740.0f64).exp() < MIN_SCORE);
        assert_eq!(
            step_scores(Signal::Logits(&[0.0, -740.0])).unwrap()[1],
            MIN_SCORE
        );
        // Gap 700: a normal double, left as it is.
        assert_eq!(
            step_scores(Signal::Logits(&[0.0, -700.0])).unwrap()[1],
            (-700.0f64).exp()
        );
        // A subnormal confidence scores below MIN_POSITIVE: clamped.
        let s = step_scores(Signal::Confidences(&[1.0, 1e-310])).unwrap();
        assert_eq!(s, vec![1.0, MIN_SCORE]);
        // Every score in (0, 1], the argmax exactly 1.
        let mut buf = Vec::new();
        for gap in [0.0, 1.0, 700.0, 708.5, 745.0, 746.0, 1e4, 1e300] {
            step_scores_into(Signal::Logits(&[0.0, -gap]), &mut buf).unwrap();
            assert!(buf.iter().all(|s| *s > 0.0 && *s <= 1.0), "{gap}: {buf:?}");
            assert!(buf[1] >= MIN_SCORE && buf[0] == 1.0);
        }
        // Confidences from a sentinel's softmax may be 0; they are reported, not scored.
        assert_eq!(
            confidences(Signal::Logits(&[0.0, -1e4])).unwrap(),
            vec![1.0, 0.0]
        );
    }

    #[test]
    fn k_equals_one() {
        assert_eq!(step_scores(Signal::Logits(&[-7.0])).unwrap(), vec![1.0]);
        assert_eq!(confidences(Signal::Logits(&[-7.0])).unwrap(), vec![1.0]);
        assert_eq!(
            step_scores(Signal::Confidences(&[0.01])).unwrap(),
            vec![1.0]
        );
    }

    #[test]
    fn refusals() {
        assert_eq!(step_scores(Signal::Logits(&[])), Err(ScoreError::Empty));
        assert_eq!(
            step_scores(Signal::Logits(&[1.0, f64::NAN])),
            Err(ScoreError::NonFiniteLogit(1))
        );
        assert_eq!(
            step_scores(Signal::Logits(&[f64::INFINITY])),
            Err(ScoreError::NonFiniteLogit(0))
        );
        assert!(matches!(
            step_scores(Signal::Confidences(&[0.5, 0.0])),
            Err(ScoreError::BadConfidence(1, _))
        ));
        assert!(matches!(
            step_scores(Signal::Confidences(&[1.5])),
            Err(ScoreError::BadConfidence(0, _))
        ));
    }
}
