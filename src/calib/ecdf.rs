//! The bad-frontier pool's empirical CDF and its smoothed right-tail p-values (docs: the method).

use serde::{Deserialize, Serialize};
use std::fmt;

/// The `format` tag of an ECDF artifact.
pub const ARTIFACT_FORMAT: &str = "ptp-ecdf";
/// The artifact version this build reads and writes.
pub const ARTIFACT_VERSION: u32 = 1;

/// Why a pool of scores or an artifact is not a valid ECDF.
#[derive(Debug, Clone, PartialEq)]
pub enum EcdfError {
    /// The pool has no score (N must be ≥ 1).
    Empty,
    /// A score is NaN, infinite, ≤ 0 or > 1 (index, value).
    OutOfRange(usize, f64),
    /// The artifact's scores are not sorted ascending (first index out of order).
    NotSorted(usize),
    /// The artifact's `n` differs from the number of scores.
    CountMismatch {
        /// `n` as written.
        n: usize,
        /// `scores.len()`.
        len: usize,
    },
    /// The artifact's `format` or `version` is not one this build reads.
    WrongFormat(String),
    /// The artifact is not valid JSON of the expected shape.
    Json(String),
}

impl fmt::Display for EcdfError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            EcdfError::Empty => write!(f, "scores: the pool is empty (n must be at least 1)"),
            EcdfError::OutOfRange(i, v) => {
                write!(f, "scores[{i}]: {v} is not a finite score in (0, 1]")
            }
            EcdfError::NotSorted(i) => {
                write!(f, "scores[{i}]: scores must be sorted ascending")
            }
            EcdfError::CountMismatch { n, len } => {
                write!(f, "n: says {n} but scores holds {len} values")
            }
            EcdfError::WrongFormat(m) => write!(f, "{m}"),
            EcdfError::Json(m) => write!(f, "not a valid ECDF artifact: {m}"),
        }
    }
}

impl std::error::Error for EcdfError {}

fn valid_score(v: f64) -> bool {
    v.is_finite() && v > 0.0 && v <= 1.0
}

/// The ECDF of a pool of bad-frontier step scores, `F(x) = #{s ≤ x} / N`.
///
/// ```
/// use ptp_calib::calib::ecdf::Ecdf;
/// let e = Ecdf::from_scores(vec![0.5, 0.1, 0.3]).unwrap();
/// assert_eq!(e.n(), 3);
/// assert_eq!(e.cdf(0.3), 2.0 / 3.0);
/// // p = (1 + #{s_n > s}) / (1 + N)
/// assert_eq!(e.p_value(0.3), (1.0 + 1.0) / 4.0);
/// ```
#[derive(Debug, Clone, PartialEq)]
pub struct Ecdf {
    sorted: Vec<f64>,
}

impl Ecdf {
    /// Builds the ECDF from scores in any order; each must be finite in (0, 1], N ≥ 1.
    ///
    /// ```
    /// use ptp_calib::calib::ecdf::Ecdf;
    /// assert!(Ecdf::from_scores(vec![]).is_err());
    /// assert!(Ecdf::from_scores(vec![0.0]).is_err());
    /// assert_eq!(Ecdf::from_scores(vec![0.9, 0.2]).unwrap().scores(), &[0.2, 0.9]);
    /// ```
    pub fn from_scores(mut scores: Vec<f64>) -> Result<Self, EcdfError> {
        if scores.is_empty() {
            return Err(EcdfError::Empty);
        }
        if let Some(i) = scores.iter().position(|v| !valid_score(*v)) {
            return Err(EcdfError::OutOfRange(i, scores[i]));
        }
        scores.sort_by(f64::total_cmp);
        Ok(Ecdf { sorted: scores })
    }

    /// Takes scores that must already be sorted ascending (as in an artifact).
    ///
    /// ```
    /// use ptp_calib::calib::ecdf::Ecdf;
    /// assert!(Ecdf::from_sorted(vec![0.1, 0.1, 0.4]).is_ok());
    /// assert!(Ecdf::from_sorted(vec![0.4, 0.1]).is_err());
    /// ```
    pub fn from_sorted(scores: Vec<f64>) -> Result<Self, EcdfError> {
        if scores.is_empty() {
            return Err(EcdfError::Empty);
        }
        if let Some(i) = scores.iter().position(|v| !valid_score(*v)) {
            return Err(EcdfError::OutOfRange(i, scores[i]));
        }
        if let Some(i) = scores.windows(2).position(|w| w[1] < w[0]) {
            return Err(EcdfError::NotSorted(i + 1));
        }
        Ok(Ecdf { sorted: scores })
    }

    /// Loads and validates an ECDF artifact from its JSON text.
    ///
    /// ```
    /// use ptp_calib::calib::ecdf::Ecdf;
    /// let json = r#"{"format":"ptp-ecdf","version":1,"n":2,"scores":[0.2,0.7],"source":{}}"#;
    /// let (e, artifact) = Ecdf::from_artifact_json(json).unwrap();
    /// assert_eq!(e.n(), 2);
    /// assert_eq!(artifact.n, 2);
    /// let bad = r#"{"format":"ptp-ecdf","version":1,"n":3,"scores":[0.2,0.7]}"#;
    /// assert!(Ecdf::from_artifact_json(bad).is_err());
    /// ```
    pub fn from_artifact_json(json: &str) -> Result<(Self, EcdfArtifact), EcdfError> {
        let artifact: EcdfArtifact =
            serde_json::from_str(json).map_err(|e| EcdfError::Json(e.to_string()))?;
        let ecdf = Ecdf::from_artifact(&artifact)?;
        Ok((ecdf, artifact))
    }

    /// Validates an already-parsed artifact and builds its ECDF.
    ///
    /// ```
    /// use ptp_calib::calib::ecdf::{Ecdf, EcdfArtifact};
    /// let a = EcdfArtifact::new(&Ecdf::from_scores(vec![0.5]).unwrap(), serde_json::json!({}));
    /// assert_eq!(Ecdf::from_artifact(&a).unwrap().n(), 1);
    /// ```
    pub fn from_artifact(artifact: &EcdfArtifact) -> Result<Self, EcdfError> {
        if artifact.format != ARTIFACT_FORMAT {
            return Err(EcdfError::WrongFormat(format!(
                "format: expected \"{ARTIFACT_FORMAT}\", got \"{}\"",
                artifact.format
            )));
        }
        if artifact.version != ARTIFACT_VERSION {
            return Err(EcdfError::WrongFormat(format!(
                "version: expected {ARTIFACT_VERSION}, got {}",
                artifact.version
            )));
        }
        if artifact.n != artifact.scores.len() {
            return Err(EcdfError::CountMismatch {
                n: artifact.n,
                len: artifact.scores.len(),
            });
        }
        Ecdf::from_sorted(artifact.scores.clone())
    }

    /// Pool size N.
    ///
    /// ```
    /// # use ptp_calib::calib::ecdf::Ecdf;
    /// assert_eq!(Ecdf::from_scores(vec![0.1, 0.1]).unwrap().n(), 2);
    /// ```
    pub fn n(&self) -> usize {
        self.sorted.len()
    }

    /// The pool, sorted ascending.
    ///
    /// ```
    /// # use ptp_calib::calib::ecdf::Ecdf;
    /// assert_eq!(Ecdf::from_scores(vec![0.3, 0.1]).unwrap().scores(), &[0.1, 0.3]);
    /// ```
    pub fn scores(&self) -> &[f64] {
        &self.sorted
    }

    /// `#{s_n ≤ x}` by binary search (right-continuous: a pool value equal to `x` counts).
    ///
    /// ```
    /// # use ptp_calib::calib::ecdf::Ecdf;
    /// let e = Ecdf::from_scores(vec![0.1, 0.2, 0.2, 0.9]).unwrap();
    /// assert_eq!(e.count_le(0.2), 3);
    /// assert_eq!(e.count_le(0.05), 0);
    /// ```
    pub fn count_le(&self, x: f64) -> usize {
        self.sorted.partition_point(|v| *v <= x)
    }

    /// `#{s_n > x}`, the integer count behind the p-value.
    ///
    /// ```
    /// # use ptp_calib::calib::ecdf::Ecdf;
    /// let e = Ecdf::from_scores(vec![0.1, 0.2, 0.2, 0.9]).unwrap();
    /// assert_eq!(e.count_greater(0.2), 1);
    /// ```
    pub fn count_greater(&self, x: f64) -> usize {
        self.sorted.len() - self.count_le(x)
    }

    /// `F(x) = #{s ≤ x} / N`.
    ///
    /// ```
    /// # use ptp_calib::calib::ecdf::Ecdf;
    /// assert_eq!(Ecdf::from_scores(vec![0.1, 0.5]).unwrap().cdf(0.5), 1.0);
    /// ```
    pub fn cdf(&self, x: f64) -> f64 {
        self.count_le(x) as f64 / self.sorted.len() as f64
    }

    /// The smoothed right-tail p-value `(1 + #{s_n > s}) / (1 + N)`, always in (0, 1].
    ///
    /// A NaN `s` compares false with every pool value, so it gets p = 1; callers validate
    /// scores before asking.
    ///
    /// ```
    /// # use ptp_calib::calib::ecdf::Ecdf;
    /// let e = Ecdf::from_scores(vec![0.2; 4]).unwrap();
    /// assert_eq!(e.p_value(0.1), 1.0);        // below the whole pool
    /// assert_eq!(e.p_value(0.2), 1.0 / 5.0);  // equal to pool values: they are not "greater"
    /// assert_eq!(e.p_value(1.0), 1.0 / 5.0);
    /// ```
    pub fn p_value(&self, s: f64) -> f64 {
        (1 + self.count_greater(s)) as f64 / (1 + self.sorted.len()) as f64
    }

    /// Kolmogorov–Smirnov distance `sup_x |F(x) − G(x)|` between two ECDFs.
    ///
    /// ```
    /// # use ptp_calib::calib::ecdf::Ecdf;
    /// let a = Ecdf::from_scores(vec![0.1, 0.2]).unwrap();
    /// let b = Ecdf::from_scores(vec![0.3]).unwrap();
    /// assert_eq!(a.ks_distance(&a), 0.0);
    /// assert_eq!(a.ks_distance(&b), 1.0);
    /// ```
    pub fn ks_distance(&self, other: &Ecdf) -> f64 {
        // The supremum is reached at a jump of either function; walk both sorted pools.
        let (a, b) = (&self.sorted, &other.sorted);
        let (na, nb) = (a.len() as f64, b.len() as f64);
        let (mut i, mut j) = (0usize, 0usize);
        let mut d: f64 = 0.0;
        while i < a.len() || j < b.len() {
            let x = match (a.get(i), b.get(j)) {
                (Some(x), Some(y)) => x.min(*y),
                (Some(x), None) => *x,
                (None, Some(y)) => *y,
                (None, None) => unreachable!(),
            };
            while i < a.len() && a[i] <= x {
                i += 1;
            }
            while j < b.len() && b[j] <= x {
                j += 1;
            }
            d = d.max((i as f64 / na - j as f64 / nb).abs());
        }
        d
    }
}

/// The ECDF artifact (docs/src/formats/ecdf.md), as written to and read from `ecdf.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EcdfArtifact {
    /// Always `"ptp-ecdf"`.
    pub format: String,
    /// Always 1.
    pub version: u32,
    /// Pool size, equal to `scores.len()`.
    pub n: usize,
    /// The pool, sorted ascending, each in (0, 1].
    pub scores: Vec<f64>,
    /// Provenance; free-form, may grow fields.
    #[serde(default)]
    pub source: serde_json::Value,
}

impl EcdfArtifact {
    /// An artifact holding `ecdf`'s pool with the given provenance.
    ///
    /// ```
    /// use ptp_calib::calib::ecdf::{Ecdf, EcdfArtifact};
    /// let a = EcdfArtifact::new(&Ecdf::from_scores(vec![0.4, 0.2]).unwrap(), serde_json::json!({"policy": "both"}));
    /// assert_eq!((a.n, a.scores.clone()), (2, vec![0.2, 0.4]));
    /// ```
    pub fn new(ecdf: &Ecdf, source: serde_json::Value) -> Self {
        EcdfArtifact {
            format: ARTIFACT_FORMAT.to_string(),
            version: ARTIFACT_VERSION,
            n: ecdf.n(),
            scores: ecdf.scores().to_vec(),
            source,
        }
    }
}

/// Half-width of the 95 % Dvoretzky–Kiefer–Wolfowitz band for a pool of `n`: `√(ln(2/0.05) / 2n)`.
///
/// ```
/// use ptp_calib::calib::ecdf::dkw_epsilon;
/// assert!((dkw_epsilon(3600) - 0.02263).abs() < 1e-5);
/// ```
pub fn dkw_epsilon(n: usize) -> f64 {
    ((2.0f64 / 0.05).ln() / (2.0 * n as f64)).sqrt()
}

/// Smallest pool size whose 95 % DKW half-width is at most `target`.
///
/// Closed form, `⌈ln(2/0.05) / (2·target²)⌉`, then at most a few steps either way to absorb
/// rounding, so it answers in O(1) whatever the target (a request can send any). It never loops
/// on its input: a `target` that is NaN or ≤ 0 has no pool size that reaches it and gets
/// `usize::MAX`; a target so small that the size does not fit (below ~3.2e-10) saturates at
/// `usize::MAX`; a target ≥ ~1.36 needs one score. Exact (the smallest such n) while
/// the size stays below 2⁵³, where every integer is a double.
///
/// ```
/// use ptp_calib::calib::ecdf::{dkw_epsilon, dkw_n_for};
/// let n = dkw_n_for(0.02);
/// assert!(dkw_epsilon(n) <= 0.02 && dkw_epsilon(n - 1) > 0.02);
/// assert_eq!(dkw_n_for(1e-100), usize::MAX); // far beyond any pool: saturates, at once
/// assert_eq!(dkw_n_for(f64::NAN), usize::MAX);
/// ```
pub fn dkw_n_for(target: f64) -> usize {
    if target.is_nan() || target <= 0.0 {
        return usize::MAX;
    }
    let exact = (2.0f64 / 0.05).ln() / (2.0 * target * target);
    // 2⁵³: beyond it the closed form is all a double can say (and it may not fit a usize).
    const EXACT_LIMIT: f64 = 9_007_199_254_740_992.0;
    if exact >= EXACT_LIMIT {
        // NaN is excluded above, so this is +∞ (a subnormal target squares to 0) or huge; `as`
        // saturates both to usize::MAX.
        return exact.ceil() as usize;
    }
    let mut n = (exact.ceil() as usize).max(1);
    // The closed form is off by at most one or two from rounding; the loops are bounded anyway.
    for _ in 0..4 {
        if n > 1 && dkw_epsilon(n - 1) <= target {
            n -= 1;
        }
    }
    for _ in 0..4 {
        if dkw_epsilon(n) > target {
            n += 1;
        }
    }
    n
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dkw_n_for_answers_at_once_for_the_worst_targets() {
        // Each of these once cast to usize::MAX and then counted towards 2⁶⁴.
        let started = std::time::Instant::now();
        for t in [1e-10, 1e-100, 1e-300, 5e-324, f64::MIN_POSITIVE / 3.0] {
            assert_eq!(dkw_n_for(t), usize::MAX, "{t}");
        }
        for t in [0.0, -0.0, -1.0, f64::NAN, f64::NEG_INFINITY] {
            assert_eq!(dkw_n_for(t), usize::MAX, "{t} has no pool size");
        }
        assert_eq!(dkw_n_for(f64::INFINITY), 1);
        assert_eq!(dkw_n_for(1.0), 2);
        assert_eq!(dkw_n_for(2.0), 1);
        // Below the limit of exact doubles it is the smallest n, well inside usize.
        let n = dkw_n_for(1e-8);
        assert!(n > 10usize.pow(16) && n < usize::MAX);
        assert!(started.elapsed() < std::time::Duration::from_secs(1));
    }

    #[test]
    fn dkw_n_for_is_the_smallest_pool() {
        for i in 1..=2000 {
            let t = 10f64.powf(-(i as f64) / 400.0); // 1 down to 1e-5
            let n = dkw_n_for(t);
            assert!(dkw_epsilon(n) <= t, "{t}: {n}");
            assert!(
                n == 1 || dkw_epsilon(n - 1) > t,
                "{t}: {n} is not the smallest"
            );
        }
    }

    #[test]
    fn n_equals_one() {
        let e = Ecdf::from_scores(vec![0.5]).unwrap();
        assert_eq!(e.p_value(0.4), 1.0); // (1 + 1) / 2
        assert_eq!(e.p_value(0.5), 0.5); // (1 + 0) / 2
        assert_eq!(e.p_value(0.6), 0.5);
    }

    #[test]
    fn all_pool_scores_equal() {
        let e = Ecdf::from_scores(vec![0.3; 9]).unwrap();
        assert_eq!(e.p_value(0.29), 1.0);
        assert_eq!(e.p_value(0.3), 0.1);
        assert_eq!(e.p_value(0.31), 0.1);
        assert_eq!(e.cdf(0.3), 1.0);
        assert_eq!(e.cdf(0.2999), 0.0);
    }

    #[test]
    fn right_continuity_at_a_pool_value() {
        let e = Ecdf::from_scores(vec![0.1, 0.2, 0.3, 0.4]).unwrap();
        // s = 0.2: pool values > 0.2 are 0.3, 0.4 → (1 + 2) / 5
        assert_eq!(e.p_value(0.2), 3.0 / 5.0);
        assert_eq!(e.cdf(0.2), 0.5);
        // just below 0.2, 0.2 itself is greater
        assert_eq!(e.p_value(0.2 - 1e-12), 4.0 / 5.0);
    }

    #[test]
    fn s_one_with_ties_at_the_top() {
        let e = Ecdf::from_scores(vec![0.5, 1.0, 1.0]).unwrap();
        assert_eq!(e.p_value(1.0), 1.0 / 4.0);
        assert_eq!(e.p_value(0.99), 3.0 / 4.0);
    }

    #[test]
    fn artifact_validation() {
        let ok = r#"{"format":"ptp-ecdf","version":1,"n":2,"scores":[0.2,0.7],"source":{"policy":"both"}}"#;
        assert!(Ecdf::from_artifact_json(ok).is_ok());
        let cases = [
            (
                r#"{"format":"ptp-ecdf","version":1,"n":2,"scores":[0.7,0.2]}"#,
                "sorted",
            ),
            (
                r#"{"format":"ptp-ecdf","version":1,"n":1,"scores":[1.5]}"#,
                "(0, 1]",
            ),
            (
                r#"{"format":"ptp-ecdf","version":1,"n":1,"scores":[0]}"#,
                "(0, 1]",
            ),
            (
                r#"{"format":"ptp-ecdf","version":1,"n":0,"scores":[]}"#,
                "empty",
            ),
            (
                r#"{"format":"ptp-ecdf","version":2,"n":1,"scores":[0.5]}"#,
                "version",
            ),
            (
                r#"{"format":"other","version":1,"n":1,"scores":[0.5]}"#,
                "format",
            ),
            (
                r#"{"format":"ptp-ecdf","version":1,"n":5,"scores":[0.5]}"#,
                "n: says 5",
            ),
            (r#"{"format":"ptp-ecdf","version":1,"n":1}"#, "scores"),
            (r#"not json"#, "not a valid"),
        ];
        for (json, needle) in cases {
            let err = Ecdf::from_artifact_json(json).unwrap_err().to_string();
            assert!(err.contains(needle), "{json}: {err}");
        }
    }

    #[test]
    fn ks_on_tiny_pools() {
        let a = Ecdf::from_scores(vec![0.1, 0.2, 0.3, 0.4]).unwrap();
        let b = Ecdf::from_scores(vec![0.25, 0.35]).unwrap();
        // at 0.2: F_a = 0.5, F_b = 0 → 0.5; at 0.25: 0.5 vs 0.5; at 0.3: 0.75 vs 0.5; ...
        assert_eq!(a.ks_distance(&b), 0.5);
        assert_eq!(b.ks_distance(&a), 0.5);
        let c = Ecdf::from_scores(vec![0.1, 0.2, 0.3, 0.4, 0.4]).unwrap();
        // at 0.3: 0.75 vs 0.6 (the largest gap)
        assert!((a.ks_distance(&c) - 0.15).abs() < 1e-12);
    }
}
