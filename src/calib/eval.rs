//! Offline evaluation of the pruning core over logged, labelled steps (SPEC section 9): the
//! seeded episode fold split, judging each step against an ECDF built without its episode,
//! summaries with 95 % intervals, and the label-noise ablation.
//!
//! # What is judged
//!
//! - A step is *judged* when it is not flagged and at least one of its frontiers is labelled
//!   under the policy. Flagged steps and steps without any labelled frontier are counted
//!   ([`DataCounts`]) and left out. Pruning always runs over **all** K frontiers of a judged step
//!   (the agent sees them all); the label-based metrics use only the labelled ones.
//! - **Folds**: the distinct episode ids of the judged steps are sorted, shuffled by Fisher–Yates
//!   with `ChaCha8Rng::seed_from_u64(seed)`, and dealt round-robin into k folds (position mod k).
//!   Episodes are identified by `episode_id` alone, so the same episode logged in two runs lands
//!   in one fold. A step in fold f is judged with the ECDF of the bad pool of every *other* fold's
//!   episodes (with `by-category`, only other folds' episodes of the step's own category).
//! - **Empty pool**: when that pool is empty (no bad, non-argmax labelled frontier outside the
//!   fold) the step cannot be judged: it is skipped and counted in `skipped` ([`Summary`]); the
//!   metrics are over the judged steps only.
//!
//! # Per-step metrics ([`StepJudgement`])
//!
//! K; kept count; `fallback`; *chosen bad* (the chosen frontier's clean label is bad — undefined
//! when nothing reachable was chosen or the chosen frontier is unlabelled); *bad pruned* (share of
//! the labelled-bad frontiers with s < 1 that were pruned — undefined when there is none);
//! *good kept* (share of labelled not-bad frontiers kept — undefined when there is none);
//! *same as closest* (the choice equals the closest-frontier-only planner's: the core's planner
//! with every frontier kept, i.e. smallest distance, ties to the higher score, then the earlier
//! position); *same as argmax* (the choice equals the VLM-argmax planner's: among reachable
//! frontiers the highest score, ties to the smaller distance, then the earlier position). Both
//! comparisons are on `Option<index>`, so two planners that both find nothing reachable agree.
//! In the ablation, *same as clean* compares the choice with the clean-label replay's choice of
//! the same step (undefined when the step was skipped in either).
//!
//! # Summaries
//!
//! Means over judged steps where the metric is defined, overall (`all`) and per category (a step
//! without a category is in `uncategorized`). The 95 % interval of a replay is the normal
//! approximation `mean ± 1.96·sd/√n` over steps (sd with n − 1; rates clipped to [0, 1]; none
//! when n < 2). Steps of one episode are correlated, so read it as a lower bound on the
//! uncertainty. The ablation's interval is over repetitions: the order statistics
//! `⌊0.025·(R−1)⌋` and `⌈0.975·(R−1)⌉` of the R per-repetition means ([`Spread`]), i.e. the
//! central ≥ 95 % of what one noisy labelling does.
//!
//! # Noise
//!
//! For level X, `round(X·n)` (half away from zero) of the n frontiers labelled under the policy
//! (over every judged step) are drawn uniformly without replacement (partial Fisher–Yates) and
//! their final labels flipped. Repetition r of level X draws from its own ChaCha8 stream seeded
//! with `SHA-256("ptp-ablate-noise" ‖ seed ‖ X ‖ r)` (little-endian u64, f64 bits, u32), so a
//! repetition's noise does not depend on the thread that runs it nor on the other levels listed.
//! The noisy labels rebuild the pool over all episodes (for `pool_n` and the KS distance to the
//! clean pool) and the fold pools (for judging); judging always uses the clean labels.
//!
//! ```
//! use ptp_calib::calib::eval::{EcdfMode, Prepared, Settings};
//! use ptp_calib::calib::holm::{Alpha, OnEmpty};
//! use ptp_calib::calib::labelled::{FrontierRecord, StepRecord};
//! use ptp_calib::calib::policy::{Label, Policy};
//! let f = |score: f64, d: f64, l: Label| FrontierRecord { frontier_id: 0, letter: "A".into(),
//!     score, distance_m: Some(d), labels: vec![("a".into(), l), ("b".into(), l)], adjudication: None };
//! let step = |e: &str| StepRecord { step_id: 0, run: "r".into(), episode_id: e.into(), step: 0,
//!     category: None, flagged: false,
//!     frontiers: vec![f(1.0, 5.0, Label::NotBad), f(0.01, 1.0, Label::Bad)] };
//! let steps: Vec<StepRecord> = ["e1", "e2", "e3"].iter().map(|e| step(e)).collect();
//! let prepared = Prepared::new(&steps, Policy::Both, 3, 0).unwrap();
//! let settings = Settings { alpha: Alpha::new(0.9).unwrap(), on_empty: OnEmpty::KeepAll };
//! let replay = prepared.replay(settings, EcdfMode::Pooled).unwrap();
//! let all = &replay.summaries[0];
//! assert_eq!(all.steps, 3);
//! // Each step's pool is the other two episodes' bad scores {0.01, 0.01}: B's score is not
//! // below any of them, so p(B) = 1/3 ≤ α/2 and B survives; being closest, it is chosen.
//! use ptp_calib::calib::eval::Metric;
//! assert_eq!(all.mean(Metric::KeptMean), Some(2.0));
//! assert_eq!(all.mean(Metric::ChosenBadRate), Some(1.0));
//! assert_eq!(all.mean(Metric::SameAsArgmaxRate), Some(0.0));
//! ```

use super::ecdf::Ecdf;
use super::holm::{Alpha, OnEmpty};
use super::labelled::StepRecord;
use super::policy::Policy;
use super::prune::{PruneError, StepOutcome, choose, prune_step_into};
use super::score::Signal;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use sha2::{Digest, Sha256};
use std::fmt;

/// The category name of steps logged without one.
pub const UNCATEGORIZED: &str = "uncategorized";
/// The name of the overall summary row.
pub const ALL: &str = "all";

/// Why an evaluation cannot run.
#[derive(Debug, Clone, PartialEq)]
pub struct EvalError {
    kind: ErrorKind,
}

#[derive(Debug, Clone, PartialEq)]
enum ErrorKind {
    TooFewFolds(usize),
    BadLevel(f64),
    NoReps,
    NoLevels,
    Frontier {
        episode: String,
        step: i64,
        letter: String,
        what: String,
    },
}

impl EvalError {
    fn frontier(step: &StepRecord, letter: &str, what: String) -> Self {
        EvalError {
            kind: ErrorKind::Frontier {
                episode: step.episode_id.clone(),
                step: step.step,
                letter: letter.to_string(),
                what,
            },
        }
    }
}

impl fmt::Display for EvalError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match &self.kind {
            ErrorKind::TooFewFolds(k) => write!(f, "folds must be at least 2, got {k}"),
            ErrorKind::BadLevel(x) => write!(f, "noise levels must be in [0, 1], got {x}"),
            ErrorKind::NoReps => write!(f, "reps must be at least 1"),
            ErrorKind::NoLevels => write!(f, "give at least one noise level"),
            ErrorKind::Frontier {
                episode,
                step,
                letter,
                what,
            } => write!(f, "episode {episode} step {step} frontier {letter}: {what}"),
        }
    }
}

impl std::error::Error for EvalError {}

impl From<PruneError> for EvalError {
    fn from(e: PruneError) -> Self {
        // Unreachable after `Prepared::new` validated every score and distance; kept as an
        // error rather than a panic.
        EvalError {
            kind: ErrorKind::Frontier {
                episode: String::new(),
                step: -1,
                letter: String::new(),
                what: e.to_string(),
            },
        }
    }
}

/// The pruning settings a judgement uses.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Settings {
    /// Family-wise level of the step-down.
    pub alpha: Alpha,
    /// What to keep when nothing is rejected.
    pub on_empty: OnEmpty,
}

/// Which ECDF judges a step.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EcdfMode {
    /// One pool over every category (what `export` writes).
    Pooled,
    /// The pool of the step's own category only.
    ByCategory,
}

impl EcdfMode {
    /// `pooled` or `by-category`, as written in the outputs.
    ///
    /// ```
    /// # use ptp_calib::calib::eval::EcdfMode;
    /// assert_eq!(EcdfMode::ByCategory.as_str(), "by-category");
    /// ```
    pub fn as_str(self) -> &'static str {
        match self {
            EcdfMode::Pooled => "pooled",
            EcdfMode::ByCategory => "by-category",
        }
    }
}

/// What the input held and what was left out.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct DataCounts {
    /// Steps given.
    pub steps_total: usize,
    /// Left out: flagged (unresolved flag).
    pub steps_flagged: usize,
    /// Left out: no frontier labelled under the policy.
    pub steps_unlabelled: usize,
    /// Steps judged (the rest).
    pub steps_judged: usize,
    /// Distinct episodes of the judged steps.
    pub episodes: usize,
    /// Frontiers labelled under the policy in judged steps: the ablation's n.
    pub labelled: usize,
    /// Of those, bad.
    pub bad: usize,
    /// Bad frontiers left out of the pool because s = 1.
    pub excluded_argmax: usize,
    /// The clean pool over every episode (bad, s < 1).
    pub pool_n: usize,
}

#[derive(Debug, Clone)]
struct JStep {
    source: usize,
    episode: usize,
    category: usize,
    fold: usize,
    start: usize,
    len: usize,
    closest: Option<usize>,
    argmax: Option<usize>,
}

/// A labelled frontier with s < 1: a possible pool member.
#[derive(Debug, Clone, Copy)]
struct Cand {
    score: f64,
    /// Clean label is bad.
    bad: bool,
    lab: usize,
    episode: usize,
    category: usize,
    fold: usize,
}

/// The labelled steps of one evaluation, laid out once in flat arrays so that judging, sweeping
/// and the ablation's repetitions allocate almost nothing per step.
#[derive(Debug, Clone)]
pub struct Prepared {
    folds: usize,
    episodes: Vec<String>,
    fold_of_episode: Vec<usize>,
    categories: Vec<String>,
    steps: Vec<JStep>,
    scores: Vec<f64>,
    dist: Vec<Option<f64>>,
    /// Clean final label per flat frontier: `Some(true)` bad, `Some(false)` not bad.
    clean: Vec<Option<bool>>,
    /// Labelled index per flat frontier (`usize::MAX` when unlabelled).
    lab_of: Vec<usize>,
    /// Per labelled index: (source step, frontier in step, flat index).
    labelled: Vec<(usize, usize, usize)>,
    /// Pool candidates sorted by score ascending (stable: ties keep input order).
    cand: Vec<Cand>,
    counts: DataCounts,
}

/// The VLM-argmax planner: among reachable frontiers the highest score; ties go to the smaller
/// distance, then to the earlier position.
///
/// ```
/// use ptp_calib::calib::eval::argmax_choice;
/// assert_eq!(argmax_choice(&[1.0, 0.5, 1.0], &[Some(4.0), Some(1.0), Some(2.0)]), Some(2));
/// assert_eq!(argmax_choice(&[1.0, 0.5], &[None, Some(1.0)]), Some(1));
/// assert_eq!(argmax_choice(&[1.0], &[None]), None);
/// ```
pub fn argmax_choice(scores: &[f64], distances: &[Option<f64>]) -> Option<usize> {
    let mut best: Option<(usize, f64)> = None;
    for (i, d) in distances.iter().enumerate() {
        let Some(d) = *d else { continue };
        best = match best {
            Some((j, bd)) if !(scores[i] > scores[j] || (scores[i] == scores[j] && d < bd)) => {
                Some((j, bd))
            }
            _ => Some((i, d)),
        };
    }
    best.map(|(i, _)| i)
}

/// `round(level · n)`, half away from zero: how many labels a level inverts.
///
/// ```
/// use ptp_calib::calib::eval::n_inverted;
/// assert_eq!(n_inverted(0.05, 5503), 275);
/// assert_eq!(n_inverted(0.5, 3), 2);
/// assert_eq!(n_inverted(1.0, 7), 7);
/// assert_eq!(n_inverted(0.0, 7), 0);
/// ```
pub fn n_inverted(level: f64, n: usize) -> usize {
    ((level * n as f64).round() as usize).min(n)
}

/// The 32-byte ChaCha8 seed of repetition `rep` at noise level `level` (see the module docs).
///
/// ```
/// use ptp_calib::calib::eval::rep_seed;
/// assert_eq!(rep_seed(1, 0.1, 0), rep_seed(1, 0.1, 0));
/// assert_ne!(rep_seed(1, 0.1, 0), rep_seed(1, 0.1, 1));
/// assert_ne!(rep_seed(1, 0.1, 0), rep_seed(2, 0.1, 0));
/// ```
pub fn rep_seed(seed: u64, level: f64, rep: u32) -> [u8; 32] {
    let mut h = Sha256::new();
    h.update(b"ptp-ablate-noise");
    h.update(seed.to_le_bytes());
    h.update(level.to_bits().to_le_bytes());
    h.update(rep.to_le_bytes());
    h.finalize().into()
}

/// SHA-256 (hex) of the final labels an evaluation uses: one line
/// `episode_id,step,frontier,label\n` per frontier labelled under `policy` in an unflagged step,
/// lines sorted byte-wise, concatenated. Independent of input order and of annotator names.
///
/// ```
/// use ptp_calib::calib::eval::labels_sha256;
/// use ptp_calib::calib::policy::Policy;
/// // No labelled frontier: the hash of the empty string.
/// assert_eq!(labels_sha256(&[], Policy::Both),
///            "e3b0c44298fc1c149afbf4c8996fb92427ae41e4649b934ca495991b7852b855");
/// ```
pub fn labels_sha256(steps: &[StepRecord], policy: Policy) -> String {
    let mut lines: Vec<String> = Vec::new();
    for s in steps.iter().filter(|s| !s.flagged) {
        for f in &s.frontiers {
            if let Some(l) = f.final_label(policy) {
                lines.push(format!(
                    "{},{},{},{}\n",
                    s.episode_id,
                    s.step,
                    f.letter,
                    l.as_str()
                ));
            }
        }
    }
    lines.sort();
    let mut h = Sha256::new();
    for l in &lines {
        h.update(l.as_bytes());
    }
    hex::encode(h.finalize())
}

/// Identifies the ECDF a step was judged with.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PoolId {
    /// The fold being judged (its episodes are left out of the pool).
    pub fold: usize,
    /// With [`EcdfMode::ByCategory`], the category index (into [`Prepared::categories`]).
    pub category: Option<usize>,
}

/// The judging ECDFs: one per fold (pooled) or per fold × category, with the episodes whose
/// frontiers actually entered each.
#[derive(Debug, Clone)]
pub struct FoldPools {
    mode: EcdfMode,
    categories: usize,
    ecdfs: Vec<Option<Ecdf>>,
    contributors: Vec<Vec<usize>>,
}

impl FoldPools {
    fn index(&self, id: PoolId) -> usize {
        match id.category {
            Some(c) => id.fold * self.categories + c,
            None => id.fold,
        }
    }

    /// The mode these pools were built for.
    pub fn mode(&self) -> EcdfMode {
        self.mode
    }

    /// The ECDF of a pool, `None` when it is empty.
    pub fn ecdf(&self, id: PoolId) -> Option<&Ecdf> {
        self.ecdfs[self.index(id)].as_ref()
    }

    /// Sorted indices (into [`Prepared::episodes`]) of the episodes with at least one frontier in
    /// the pool, read off the pooled frontiers themselves. Empty when the pools were built
    /// without tracking (inside the ablation's repetitions).
    pub fn contributors(&self, id: PoolId) -> &[usize] {
        &self.contributors[self.index(id)]
    }
}

/// The judgement of one step (see the module docs for each field's rule).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepJudgement {
    /// Index of the step in the input slice.
    pub step: usize,
    /// Episode index (into [`Prepared::episodes`]).
    pub episode: usize,
    /// Category index (into [`Prepared::categories`]).
    pub category: usize,
    /// The ECDF it was judged with.
    pub pool: PoolId,
    /// Frontiers in the step.
    pub k: usize,
    /// Frontiers kept.
    pub kept: usize,
    /// The step-down rejected nothing.
    pub fallback: bool,
    /// The chosen frontier (index in the step).
    pub chosen: Option<usize>,
    /// The closest-frontier-only planner's choice.
    pub closest: Option<usize>,
    /// The VLM-argmax planner's choice.
    pub argmax: Option<usize>,
    /// The chosen frontier's clean label is bad.
    pub chosen_bad: Option<bool>,
    /// Share of labelled-bad, s < 1 frontiers pruned.
    pub bad_pruned: Option<f64>,
    /// Share of labelled not-bad frontiers kept.
    pub good_kept: Option<f64>,
}

impl StepJudgement {
    /// The choice equals the closest-frontier-only planner's.
    pub fn same_as_closest(&self) -> bool {
        self.chosen == self.closest
    }
    /// The choice equals the VLM-argmax planner's.
    pub fn same_as_argmax(&self) -> bool {
        self.chosen == self.argmax
    }
}

/// A step that could not be judged because its pool is empty.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Skipped {
    /// Index of the step in the input slice.
    pub step: usize,
    /// The empty pool.
    pub pool: PoolId,
}

/// The summary metrics.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Metric {
    /// Mean K.
    KMean,
    /// Mean number of frontiers kept.
    KeptMean,
    /// Share of steps where the step-down rejected nothing.
    FallbackRate,
    /// Share of steps whose chosen frontier is labelled bad.
    ChosenBadRate,
    /// Mean share of bad (s < 1) frontiers pruned.
    BadPrunedRate,
    /// Mean share of not-bad frontiers kept.
    GoodKeptRate,
    /// Share of steps choosing what the closest-frontier-only planner chooses.
    SameAsClosestRate,
    /// Share of steps choosing what the VLM-argmax planner chooses.
    SameAsArgmaxRate,
    /// Share of steps choosing what the clean-label replay chooses (ablation only).
    SameAsCleanRate,
}

impl Metric {
    /// Every metric, in output column order.
    pub const ALL: [Metric; 9] = [
        Metric::KMean,
        Metric::KeptMean,
        Metric::FallbackRate,
        Metric::ChosenBadRate,
        Metric::BadPrunedRate,
        Metric::GoodKeptRate,
        Metric::SameAsClosestRate,
        Metric::SameAsArgmaxRate,
        Metric::SameAsCleanRate,
    ];

    /// The column name.
    ///
    /// ```
    /// # use ptp_calib::calib::eval::Metric;
    /// assert_eq!(Metric::ChosenBadRate.name(), "chosen_bad_rate");
    /// ```
    pub fn name(self) -> &'static str {
        match self {
            Metric::KMean => "k_mean",
            Metric::KeptMean => "kept_mean",
            Metric::FallbackRate => "fallback_rate",
            Metric::ChosenBadRate => "chosen_bad_rate",
            Metric::BadPrunedRate => "bad_pruned_rate",
            Metric::GoodKeptRate => "good_kept_rate",
            Metric::SameAsClosestRate => "same_as_closest_rate",
            Metric::SameAsArgmaxRate => "same_as_argmax_rate",
            Metric::SameAsCleanRate => "same_as_clean_rate",
        }
    }

    /// A short human label for tables and plots.
    pub fn label(self) -> &'static str {
        match self {
            Metric::KMean => "K",
            Metric::KeptMean => "kept",
            Metric::FallbackRate => "fallback",
            Metric::ChosenBadRate => "chosen bad",
            Metric::BadPrunedRate => "bad pruned",
            Metric::GoodKeptRate => "good kept",
            Metric::SameAsClosestRate => "= closest",
            Metric::SameAsArgmaxRate => "= argmax",
            Metric::SameAsCleanRate => "= clean",
        }
    }

    /// True for shares in [0, 1] (their intervals are clipped to [0, 1]).
    pub fn is_rate(self) -> bool {
        !matches!(self, Metric::KMean | Metric::KeptMean)
    }

    fn index(self) -> usize {
        self as usize
    }
}

/// Running sum and sum of squares, added in a fixed order so results are reproducible. (No
/// division per value: the ablation pushes millions of them.)
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Stat {
    n: usize,
    sum: f64,
    sumsq: f64,
}

impl Stat {
    /// Adds one value.
    ///
    /// ```
    /// # use ptp_calib::calib::eval::Stat;
    /// let mut s = Stat::default();
    /// for x in [1.0, 2.0, 3.0] { s.push(x); }
    /// assert_eq!((s.n(), s.mean(), s.sd()), (3, Some(2.0), Some(1.0)));
    /// ```
    pub fn push(&mut self, x: f64) {
        self.n += 1;
        self.sum += x;
        self.sumsq += x * x;
    }
    /// Number of values.
    pub fn n(&self) -> usize {
        self.n
    }
    /// The mean `sum / n` (exact for counts and 0/1 rates), `None` without values.
    pub fn mean(&self) -> Option<f64> {
        (self.n > 0).then(|| self.sum / self.n as f64)
    }
    /// The sample standard deviation (n − 1), `None` when n < 2.
    pub fn sd(&self) -> Option<f64> {
        (self.n > 1).then(|| {
            let n = self.n as f64;
            ((self.sumsq - self.sum * self.sum / n).max(0.0) / (n - 1.0)).sqrt()
        })
    }
    /// The normal-approximation 95 % interval `mean ± 1.96·sd/√n`, clipped to [0, 1] when
    /// `rate`; `None` when n < 2.
    ///
    /// ```
    /// # use ptp_calib::calib::eval::Stat;
    /// let mut s = Stat::default();
    /// for x in [0.0, 1.0, 1.0, 1.0] { s.push(x); }
    /// let (lo, hi) = s.interval95(true).unwrap();
    /// assert!((lo - (0.75 - 1.96 * 0.5 / 2.0)).abs() < 1e-12);
    /// assert_eq!(hi, 1.0);
    /// ```
    pub fn interval95(&self, rate: bool) -> Option<(f64, f64)> {
        let sd = self.sd()?;
        let h = 1.96 * sd / (self.n as f64).sqrt();
        let mean = self.sum / self.n as f64;
        let (lo, hi) = (mean - h, mean + h);
        Some(if rate {
            (lo.max(0.0), hi.min(1.0))
        } else {
            (lo, hi)
        })
    }
}

/// The summary of a set of judged steps (one category, or all).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Summary {
    /// Steps judged.
    pub steps: usize,
    /// Steps skipped because their pool was empty.
    pub skipped: usize,
    /// Judged steps where no kept frontier was reachable.
    pub no_choice: usize,
    stats: [Stat; 9],
}

impl Summary {
    /// The statistic of one metric.
    pub fn stat(&self, m: Metric) -> &Stat {
        &self.stats[m.index()]
    }
    /// Its mean, `None` when undefined for every step.
    pub fn mean(&self, m: Metric) -> Option<f64> {
        self.stat(m).mean()
    }
    /// Its normal-approximation 95 % interval over steps.
    pub fn interval95(&self, m: Metric) -> Option<(f64, f64)> {
        self.stat(m).interval95(m.is_rate())
    }

    fn add(&mut self, j: &StepJudgement, same_as_clean: Option<bool>) {
        let b = |x: bool| if x { 1.0 } else { 0.0 };
        self.steps += 1;
        if j.chosen.is_none() {
            self.no_choice += 1;
        }
        self.stats[Metric::KMean.index()].push(j.k as f64);
        self.stats[Metric::KeptMean.index()].push(j.kept as f64);
        self.stats[Metric::FallbackRate.index()].push(b(j.fallback));
        if let Some(x) = j.chosen_bad {
            self.stats[Metric::ChosenBadRate.index()].push(b(x));
        }
        if let Some(x) = j.bad_pruned {
            self.stats[Metric::BadPrunedRate.index()].push(x);
        }
        if let Some(x) = j.good_kept {
            self.stats[Metric::GoodKeptRate.index()].push(x);
        }
        self.stats[Metric::SameAsClosestRate.index()].push(b(j.same_as_closest()));
        self.stats[Metric::SameAsArgmaxRate.index()].push(b(j.same_as_argmax()));
        if let Some(x) = same_as_clean {
            self.stats[Metric::SameAsCleanRate.index()].push(b(x));
        }
    }
}

/// A replay at one α: per-step records, skipped steps and summaries (index 0 is `all`, then
/// one per category in [`Prepared::categories`] order).
#[derive(Debug, Clone, PartialEq)]
pub struct Replay {
    /// The pruning settings.
    pub settings: Settings,
    /// Which ECDFs judged.
    pub mode: EcdfMode,
    /// The pool size over every episode behind each summary row (the whole pool, or with
    /// [`EcdfMode::ByCategory`] the category's pool; `all` is their sum).
    pub pool_n: Vec<usize>,
    /// One record per judged step, in input order.
    pub records: Vec<StepJudgement>,
    /// Steps skipped because their pool was empty, in input order.
    pub skipped: Vec<Skipped>,
    /// `all`, then each category.
    pub summaries: Vec<Summary>,
}

/// Mean and spread over repetitions of the ablation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Spread {
    /// Mean over the repetitions where the value is defined.
    pub mean: f64,
    /// Order statistic `⌊0.025·(R−1)⌋` of those values.
    pub lo: f64,
    /// Order statistic `⌈0.975·(R−1)⌉`.
    pub hi: f64,
    /// Number of repetitions with a value.
    pub n: usize,
}

impl Spread {
    /// The spread of `values` (any order; NaN-free), `None` when empty.
    ///
    /// ```
    /// # use ptp_calib::calib::eval::Spread;
    /// let v: Vec<f64> = (0..1000).map(|i| i as f64).collect();
    /// let s = Spread::of(&v).unwrap();
    /// assert_eq!((s.lo, s.hi, s.mean, s.n), (24.0, 975.0, 499.5, 1000));
    /// assert_eq!(Spread::of(&[0.3]).unwrap().lo, 0.3);
    /// ```
    pub fn of(values: &[f64]) -> Option<Spread> {
        if values.is_empty() {
            return None;
        }
        let mut v = values.to_vec();
        v.sort_by(f64::total_cmp);
        let last = (v.len() - 1) as f64;
        let lo = v[(0.025 * last).floor() as usize];
        let hi = v[(0.975 * last).ceil() as usize];
        let mean = values.iter().sum::<f64>() / values.len() as f64;
        Some(Spread {
            mean,
            lo,
            hi,
            n: values.len(),
        })
    }
}

/// What to ablate.
#[derive(Debug, Clone, PartialEq)]
pub struct NoiseSpec {
    /// Noise levels in [0, 1].
    pub levels: Vec<f64>,
    /// Repetitions per level (≥ 1).
    pub reps: u32,
    /// Seed of the noise streams.
    pub seed: u64,
}

/// One repetition at one level.
#[derive(Debug, Clone, PartialEq)]
pub struct RepResult {
    /// Index into [`NoiseSpec::levels`].
    pub level: usize,
    /// Repetition number.
    pub rep: u32,
    /// Labels inverted.
    pub n_inverted: usize,
    /// The noisy pool's size over every episode.
    pub pool_n: usize,
    /// KS distance between the noisy and the clean pool over every episode (`None` when either
    /// is empty).
    pub ks: Option<f64>,
    /// `all`, then each category, judged against the clean labels.
    pub summaries: Vec<Summary>,
}

/// One summary row of a level: each metric's spread over repetitions.
#[derive(Debug, Clone, PartialEq)]
pub struct LevelRow {
    /// Judged steps (varies only when noise empties a fold pool).
    pub steps: Spread,
    /// By [`Metric`] order; `None` when undefined in every repetition.
    pub metrics: Vec<Option<Spread>>,
}

/// A level summarised over its repetitions.
#[derive(Debug, Clone, PartialEq)]
pub struct LevelSummary {
    /// The level X.
    pub level: f64,
    /// `round(X·n)`.
    pub n_inverted: usize,
    /// The noisy pool size.
    pub pool_n: Spread,
    /// The KS distance to the clean pool.
    pub ks: Option<Spread>,
    /// `all`, then each category.
    pub rows: Vec<LevelRow>,
}

/// The ablation: the clean replay, every repetition (level-major order) and the level summaries.
#[derive(Debug, Clone, PartialEq)]
pub struct Ablation {
    /// The clean-label replay with the pooled ECDF.
    pub clean: Replay,
    /// Every (level, repetition), level-major.
    pub reps: Vec<RepResult>,
    /// One per level.
    pub levels: Vec<LevelSummary>,
}

/// Reused buffers of one worker.
#[derive(Debug, Default)]
struct Scratch {
    out: StepOutcome,
    idx: Vec<usize>,
    flips: Vec<bool>,
}

impl Prepared {
    /// Lays out the judged steps (see the module docs) and splits their episodes into `folds`
    /// folds with `seed`. Refuses fewer than 2 folds and any invalid score or distance.
    pub fn new(
        steps: &[StepRecord],
        policy: Policy,
        folds: usize,
        seed: u64,
    ) -> Result<Prepared, EvalError> {
        if folds < 2 {
            return Err(EvalError {
                kind: ErrorKind::TooFewFolds(folds),
            });
        }
        let mut counts = DataCounts {
            steps_total: steps.len(),
            ..Default::default()
        };
        let mut labels: Vec<Vec<Option<bool>>> = Vec::with_capacity(steps.len());
        let mut judged: Vec<usize> = Vec::new();
        for (si, s) in steps.iter().enumerate() {
            let l: Vec<Option<bool>> = if s.flagged {
                Vec::new()
            } else {
                s.frontiers
                    .iter()
                    .map(|f| f.final_label(policy).map(|l| l.is_bad()))
                    .collect()
            };
            if s.flagged {
                counts.steps_flagged += 1;
            } else if l.iter().all(Option::is_none) {
                counts.steps_unlabelled += 1;
            } else {
                judged.push(si);
            }
            labels.push(l);
        }
        fn cat_name(s: &StepRecord) -> &str {
            s.category.as_deref().unwrap_or(UNCATEGORIZED)
        }
        let mut episodes: Vec<String> = judged
            .iter()
            .map(|&i| steps[i].episode_id.clone())
            .collect();
        episodes.sort();
        episodes.dedup();
        let mut categories: Vec<String> = judged
            .iter()
            .map(|&i| cat_name(&steps[i]).to_string())
            .collect();
        categories.sort();
        categories.dedup();

        // Seeded Fisher–Yates over the sorted ids, dealt round-robin.
        let mut order: Vec<usize> = (0..episodes.len()).collect();
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        for i in (1..order.len()).rev() {
            let j = rng.random_range(0..=i);
            order.swap(i, j);
        }
        let mut fold_of_episode = vec![0; episodes.len()];
        for (pos, &e) in order.iter().enumerate() {
            fold_of_episode[e] = pos % folds;
        }

        let mut p = Prepared {
            folds,
            episodes,
            fold_of_episode,
            categories,
            steps: Vec::with_capacity(judged.len()),
            scores: Vec::new(),
            dist: Vec::new(),
            clean: Vec::new(),
            lab_of: Vec::new(),
            labelled: Vec::new(),
            cand: Vec::new(),
            counts,
        };
        let mut all_kept = Vec::new();
        for &si in &judged {
            let s = &steps[si];
            let episode = p
                .episodes
                .binary_search(&s.episode_id)
                .expect("collected above");
            let category = p
                .categories
                .binary_search_by(|c| c.as_str().cmp(cat_name(s)))
                .expect("collected above");
            let fold = p.fold_of_episode[episode];
            let start = p.scores.len();
            for (fi, f) in s.frontiers.iter().enumerate() {
                if !(f.score.is_finite() && f.score > 0.0 && f.score <= 1.0) {
                    return Err(EvalError::frontier(
                        s,
                        &f.letter,
                        format!("score {} is not in (0, 1]", f.score),
                    ));
                }
                if let Some(d) = f.distance_m {
                    if !(d.is_finite() && d >= 0.0) {
                        return Err(EvalError::frontier(
                            s,
                            &f.letter,
                            format!("distance_m {d} is not finite and ≥ 0"),
                        ));
                    }
                }
                let flat = p.scores.len();
                let label = labels[si][fi];
                p.scores.push(f.score);
                p.dist.push(f.distance_m);
                p.clean.push(label);
                if let Some(bad) = label {
                    let lab = p.labelled.len();
                    p.labelled.push((si, fi, flat));
                    p.lab_of.push(lab);
                    if bad {
                        p.counts.bad += 1;
                        if f.score == 1.0 {
                            p.counts.excluded_argmax += 1;
                        } else {
                            p.counts.pool_n += 1;
                        }
                    }
                    if f.score < 1.0 {
                        p.cand.push(Cand {
                            score: f.score,
                            bad,
                            lab,
                            episode,
                            category,
                            fold,
                        });
                    }
                } else {
                    p.lab_of.push(usize::MAX);
                }
            }
            let len = s.frontiers.len();
            all_kept.clear();
            all_kept.resize(len, true);
            let (sc, di) = (&p.scores[start..], &p.dist[start..]);
            p.steps.push(JStep {
                source: si,
                episode,
                category,
                fold,
                start,
                len,
                closest: choose(&all_kept, sc, di),
                argmax: argmax_choice(sc, di),
            });
        }
        p.cand.sort_by(|a, b| a.score.total_cmp(&b.score));
        p.counts.steps_judged = p.steps.len();
        p.counts.episodes = p.episodes.len();
        p.counts.labelled = p.labelled.len();
        Ok(p)
    }

    /// What the input held.
    pub fn counts(&self) -> &DataCounts {
        &self.counts
    }

    /// Number of folds.
    pub fn folds(&self) -> usize {
        self.folds
    }

    /// Distinct episode ids of the judged steps, sorted.
    pub fn episodes(&self) -> &[String] {
        &self.episodes
    }

    /// The fold of an episode (index into [`Prepared::episodes`]).
    pub fn fold_of_episode(&self, episode: usize) -> usize {
        self.fold_of_episode[episode]
    }

    /// Category names of the judged steps, sorted (missing ones as [`UNCATEGORIZED`]).
    pub fn categories(&self) -> &[String] {
        &self.categories
    }

    /// Summary row names: [`ALL`], then each category.
    pub fn row_names(&self) -> Vec<&str> {
        std::iter::once(ALL)
            .chain(self.categories.iter().map(String::as_str))
            .collect()
    }

    /// `(step index in the input, frontier index in the step)` of labelled frontier `lab`
    /// (`0..counts().labelled`, in input order).
    pub fn labelled_frontier(&self, lab: usize) -> (usize, usize) {
        let (s, f, _) = self.labelled[lab];
        (s, f)
    }

    /// The labelled indices a repetition inverts, sorted: `round(level·n)` distinct ones drawn
    /// from the repetition's own stream.
    pub fn inversions(&self, level: f64, seed: u64, rep: u32) -> Vec<usize> {
        let mut scratch = Scratch::default();
        self.draw_flips(level, seed, rep, &mut scratch);
        let mut v: Vec<usize> = (0..self.labelled.len())
            .filter(|&i| scratch.flips[i])
            .collect();
        v.sort_unstable();
        v
    }

    fn draw_flips(&self, level: f64, seed: u64, rep: u32, s: &mut Scratch) -> usize {
        let n = self.labelled.len();
        let m = n_inverted(level, n);
        let mut rng = ChaCha8Rng::from_seed(rep_seed(seed, level, rep));
        s.idx.clear();
        s.idx.extend(0..n);
        s.flips.clear();
        s.flips.resize(n, false);
        for i in 0..m {
            let j = rng.random_range(i..n);
            s.idx.swap(i, j);
            s.flips[s.idx[i]] = true;
        }
        m
    }

    fn is_bad(c: &Cand, flips: Option<&[bool]>) -> bool {
        match flips {
            Some(f) => c.bad != f[c.lab],
            None => c.bad,
        }
    }

    /// The pool over every episode, sorted: scores of the frontiers bad under the clean labels
    /// (`flips` = `None`) or under the labels with `flips[lab]` inverted, leaving out s = 1.
    pub fn pool_scores(&self, flips: Option<&[bool]>) -> Vec<f64> {
        self.cand
            .iter()
            .filter(|c| Self::is_bad(c, flips))
            .map(|c| c.score)
            .collect()
    }

    /// The judging pools for clean labels (`flips` = `None`) or inverted ones, tracking which
    /// episodes entered each.
    pub fn fold_pools(&self, flips: Option<&[bool]>, mode: EcdfMode) -> FoldPools {
        self.build_pools(flips, mode, true)
    }

    fn build_pools(&self, flips: Option<&[bool]>, mode: EcdfMode, track: bool) -> FoldPools {
        let groups = match mode {
            EcdfMode::Pooled => 1,
            EcdfMode::ByCategory => self.categories.len(),
        };
        let mut ecdfs = Vec::with_capacity(self.folds * groups);
        let mut contributors = Vec::with_capacity(self.folds * groups);
        let mut seen = vec![false; if track { self.episodes.len() } else { 0 }];
        for f in 0..self.folds {
            for g in 0..groups {
                let mut v = Vec::new();
                for c in &self.cand {
                    if c.fold != f
                        && (mode == EcdfMode::Pooled || c.category == g)
                        && Self::is_bad(c, flips)
                    {
                        v.push(c.score);
                        if track {
                            seen[c.episode] = true;
                        }
                    }
                }
                let mut who = Vec::new();
                if track {
                    for (e, s) in seen.iter_mut().enumerate() {
                        if *s {
                            who.push(e);
                            *s = false;
                        }
                    }
                }
                contributors.push(who);
                ecdfs.push(Ecdf::from_sorted(v).ok());
            }
        }
        FoldPools {
            mode,
            categories: self.categories.len(),
            ecdfs,
            contributors,
        }
    }

    /// Judges every step with `pools` against the clean labels, calling `each` with the step's
    /// position and its judgement (`Err` with the empty pool when skipped).
    fn judge_each(
        &self,
        pools: &FoldPools,
        settings: Settings,
        out: &mut StepOutcome,
        mut each: impl FnMut(usize, Result<StepJudgement, Skipped>),
    ) -> Result<(), EvalError> {
        for (pos, js) in self.steps.iter().enumerate() {
            let pool = PoolId {
                fold: js.fold,
                category: (pools.mode == EcdfMode::ByCategory).then_some(js.category),
            };
            let Some(ecdf) = pools.ecdf(pool) else {
                each(
                    pos,
                    Err(Skipped {
                        step: js.source,
                        pool,
                    }),
                );
                continue;
            };
            let range = js.start..js.start + js.len;
            let scores = &self.scores[range.clone()];
            prune_step_into(
                ecdf,
                Signal::Confidences(scores),
                &self.dist[range.clone()],
                settings.alpha,
                settings.on_empty,
                out,
            )?;
            let clean = &self.clean[range];
            let (mut bad_n, mut bad_pruned, mut good_n, mut good_kept) = (0usize, 0, 0usize, 0);
            let mut kept = 0;
            for i in 0..js.len {
                let k = out.kept[i];
                kept += k as usize;
                match clean[i] {
                    Some(true) if scores[i] < 1.0 => {
                        bad_n += 1;
                        bad_pruned += !k as usize;
                    }
                    Some(false) => {
                        good_n += 1;
                        good_kept += k as usize;
                    }
                    _ => {}
                }
            }
            let share = |a: usize, n: usize| (n > 0).then(|| a as f64 / n as f64);
            each(
                pos,
                Ok(StepJudgement {
                    step: js.source,
                    episode: js.episode,
                    category: js.category,
                    pool,
                    k: js.len,
                    kept,
                    fallback: out.fallback,
                    chosen: out.chosen,
                    closest: js.closest,
                    argmax: js.argmax,
                    chosen_bad: out.chosen.and_then(|c| clean[c]),
                    bad_pruned: share(bad_pruned, bad_n),
                    good_kept: share(good_kept, good_n),
                }),
            );
        }
        Ok(())
    }

    fn pool_sizes(&self, mode: EcdfMode) -> Vec<usize> {
        let mut per_cat = vec![0usize; self.categories.len()];
        for c in &self.cand {
            if Self::is_bad(c, None) {
                per_cat[c.category] += 1;
            }
        }
        match mode {
            EcdfMode::Pooled => vec![self.counts.pool_n; self.categories.len() + 1],
            EcdfMode::ByCategory => std::iter::once(self.counts.pool_n).chain(per_cat).collect(),
        }
    }

    /// Judges every step with the given pools (clean labels), keeping per-step records.
    pub fn judge(&self, pools: &FoldPools, settings: Settings) -> Result<Replay, EvalError> {
        let mut summaries = vec![Summary::default(); self.categories.len() + 1];
        let (mut records, mut skipped) = (Vec::new(), Vec::new());
        let mut out = StepOutcome::default();
        self.judge_each(pools, settings, &mut out, |pos, r| {
            let cat = self.steps[pos].category + 1;
            match r {
                Ok(j) => {
                    summaries[0].add(&j, None);
                    summaries[cat].add(&j, None);
                    records.push(j);
                }
                Err(s) => {
                    summaries[0].skipped += 1;
                    summaries[cat].skipped += 1;
                    skipped.push(s);
                }
            }
        })?;
        Ok(Replay {
            settings,
            mode: pools.mode,
            pool_n: self.pool_sizes(pools.mode),
            records,
            skipped,
            summaries,
        })
    }

    /// The clean replay at one α with the given ECDF mode.
    pub fn replay(&self, settings: Settings, mode: EcdfMode) -> Result<Replay, EvalError> {
        self.judge(&self.fold_pools(None, mode), settings)
    }

    /// The pooled replay at each α (in parallel, results in `alphas` order); `progress` is
    /// called once per α finished.
    pub fn sweep(
        &self,
        alphas: &[Alpha],
        on_empty: OnEmpty,
        progress: &(dyn Fn() + Sync),
    ) -> Result<Vec<Replay>, EvalError> {
        let pools = self.fold_pools(None, EcdfMode::Pooled);
        alphas
            .par_iter()
            .map(|&alpha| {
                let r = self.judge(&pools, Settings { alpha, on_empty });
                progress();
                r
            })
            .collect()
    }

    /// The label-noise ablation (see the module docs). Repetitions run in parallel on the current
    /// rayon pool; the result does not depend on the number of threads. `progress` is called
    /// once per repetition finished.
    pub fn ablate(
        &self,
        settings: Settings,
        spec: &NoiseSpec,
        progress: &(dyn Fn() + Sync),
    ) -> Result<Ablation, EvalError> {
        if spec.levels.is_empty() {
            return Err(EvalError {
                kind: ErrorKind::NoLevels,
            });
        }
        if let Some(&x) = spec.levels.iter().find(|x| !(**x >= 0.0 && **x <= 1.0)) {
            return Err(EvalError {
                kind: ErrorKind::BadLevel(x),
            });
        }
        if spec.reps == 0 {
            return Err(EvalError {
                kind: ErrorKind::NoReps,
            });
        }
        let clean_pools = self.fold_pools(None, EcdfMode::Pooled);
        let clean = self.judge(&clean_pools, settings)?;
        // The clean choice per step position: None when skipped.
        let mut clean_choice: Vec<Option<Option<usize>>> = vec![None; self.steps.len()];
        let mut out = StepOutcome::default();
        self.judge_each(&clean_pools, settings, &mut out, |pos, r| {
            clean_choice[pos] = r.ok().map(|j| j.chosen);
        })?;
        let clean_full = Ecdf::from_sorted(self.pool_scores(None)).ok();
        let reps = spec.reps as usize;
        let total = spec.levels.len() * reps;
        let results: Result<Vec<RepResult>, EvalError> = (0..total)
            .into_par_iter()
            .map_init(Scratch::default, |scratch, i| {
                let (li, rep) = (i / reps, (i % reps) as u32);
                let r = self.one_rep(
                    settings,
                    spec,
                    li,
                    rep,
                    &clean_choice,
                    clean_full.as_ref(),
                    scratch,
                );
                progress();
                r
            })
            .collect();
        let results = results?;
        let levels = spec
            .levels
            .iter()
            .enumerate()
            .map(|(li, &level)| self.level_summary(level, &results[li * reps..(li + 1) * reps]))
            .collect();
        Ok(Ablation {
            clean,
            reps: results,
            levels,
        })
    }

    #[allow(clippy::too_many_arguments)]
    fn one_rep(
        &self,
        settings: Settings,
        spec: &NoiseSpec,
        li: usize,
        rep: u32,
        clean_choice: &[Option<Option<usize>>],
        clean_full: Option<&Ecdf>,
        scratch: &mut Scratch,
    ) -> Result<RepResult, EvalError> {
        let level = spec.levels[li];
        let m = self.draw_flips(level, spec.seed, rep, scratch);
        let flips = std::mem::take(&mut scratch.flips);
        let noisy_full = self.pool_scores(Some(&flips));
        let pool_n = noisy_full.len();
        let ks = match (clean_full, Ecdf::from_sorted(noisy_full).ok()) {
            (Some(a), Some(b)) => Some(a.ks_distance(&b)),
            _ => None,
        };
        let pools = self.build_pools(Some(&flips), EcdfMode::Pooled, false);
        scratch.flips = flips;
        let mut summaries = vec![Summary::default(); self.categories.len() + 1];
        self.judge_each(&pools, settings, &mut scratch.out, |pos, r| {
            let cat = self.steps[pos].category + 1;
            match r {
                Ok(j) => {
                    let same = clean_choice[pos].map(|c| c == j.chosen);
                    summaries[0].add(&j, same);
                    summaries[cat].add(&j, same);
                }
                Err(_) => {
                    summaries[0].skipped += 1;
                    summaries[cat].skipped += 1;
                }
            }
        })?;
        Ok(RepResult {
            level: li,
            rep,
            n_inverted: m,
            pool_n,
            ks,
            summaries,
        })
    }

    fn level_summary(&self, level: f64, reps: &[RepResult]) -> LevelSummary {
        let spread = |v: Vec<f64>| Spread::of(&v);
        let rows = (0..=self.categories.len())
            .map(|row| LevelRow {
                steps: spread(reps.iter().map(|r| r.summaries[row].steps as f64).collect())
                    .expect("reps ≥ 1"),
                metrics: Metric::ALL
                    .iter()
                    .map(|m| {
                        spread(
                            reps.iter()
                                .filter_map(|r| r.summaries[row].mean(*m))
                                .collect(),
                        )
                    })
                    .collect(),
            })
            .collect();
        LevelSummary {
            level,
            n_inverted: n_inverted(level, self.labelled.len()),
            pool_n: spread(reps.iter().map(|r| r.pool_n as f64).collect()).expect("reps ≥ 1"),
            ks: spread(reps.iter().filter_map(|r| r.ks).collect()),
            rows,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::calib::labelled::{FrontierRecord, build_pool, policy_pool};
    use crate::calib::policy::Label::{self, Bad, NotBad};

    fn fr(letter: &str, score: f64, d: Option<f64>, l: Option<Label>) -> FrontierRecord {
        FrontierRecord {
            frontier_id: 0,
            letter: letter.into(),
            score,
            distance_m: d,
            labels: l
                .map(|l| vec![("a".to_string(), l), ("b".to_string(), l)])
                .unwrap_or_default(),
            adjudication: None,
        }
    }

    fn st(e: &str, t: i64, cat: Option<&str>, frontiers: Vec<FrontierRecord>) -> StepRecord {
        StepRecord {
            step_id: t,
            run: "r".into(),
            episode_id: e.into(),
            step: t,
            category: cat.map(Into::into),
            flagged: false,
            frontiers,
        }
    }

    fn settings(alpha: f64) -> Settings {
        Settings {
            alpha: Alpha::new(alpha).unwrap(),
            on_empty: OnEmpty::KeepAll,
        }
    }

    /// Many small episodes with score-correlated labels, deterministic.
    fn synthetic(episodes: usize) -> Vec<StepRecord> {
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let mut steps = Vec::new();
        for e in 0..episodes {
            for t in 0..4 {
                let k = rng.random_range(2..7);
                let z: Vec<f64> = (0..k).map(|_| rng.random_range(-3.0..3.0)).collect();
                let mx = z.iter().copied().fold(f64::MIN, f64::max);
                let frontiers = z
                    .iter()
                    .enumerate()
                    .map(|(i, zi)| {
                        let s = (zi - mx).exp();
                        let l = if rng.random_bool(0.1) {
                            None
                        } else if rng.random_bool((1.0 - s).clamp(0.05, 0.95)) {
                            Some(Bad)
                        } else {
                            Some(NotBad)
                        };
                        let d = (!rng.random_bool(0.05)).then(|| rng.random_range(0.5..9.0));
                        fr(&((b'A' + i as u8) as char).to_string(), s, d, l)
                    })
                    .collect();
                let cat = ["x", "y", "z"][e % 3];
                steps.push(st(&format!("ep{e:03}"), t, Some(cat), frontiers));
            }
        }
        steps
    }

    #[test]
    fn counts_agree_with_the_policy_pool() {
        let steps = synthetic(30);
        let p = Prepared::new(&steps, Policy::Both, 5, 1).unwrap();
        let pool = policy_pool(&steps, Policy::Both);
        assert_eq!(p.counts().labelled, pool.labelled);
        assert_eq!(p.counts().pool_n, pool.scores.len());
        assert_eq!(p.counts().excluded_argmax, pool.excluded.len());
        let mut want = pool.scores.clone();
        want.sort_by(f64::total_cmp);
        assert_eq!(p.pool_scores(None), want);
    }

    #[test]
    fn folds_are_balanced_and_seeded() {
        let steps = synthetic(23);
        let a = Prepared::new(&steps, Policy::Both, 5, 1).unwrap();
        let b = Prepared::new(&steps, Policy::Both, 5, 1).unwrap();
        let c = Prepared::new(&steps, Policy::Both, 5, 2).unwrap();
        let folds = |p: &Prepared| (0..23).map(|e| p.fold_of_episode(e)).collect::<Vec<_>>();
        assert_eq!(folds(&a), folds(&b));
        assert_ne!(folds(&a), folds(&c));
        for f in 0..5 {
            let n = folds(&a).iter().filter(|x| **x == f).count();
            assert!(n == 4 || n == 5, "fold {f} has {n}");
        }
        assert!(Prepared::new(&steps, Policy::Both, 1, 1).is_err());
    }

    #[test]
    fn hand_built_replay() {
        // Three episodes, three folds (one episode each), α = 0.5, K = 3.
        // Pool of fold(e1) = bad s<1 from e2, e3 = {0.1, 0.2}; etc.
        let steps = vec![
            st(
                "e1",
                0,
                Some("c"),
                vec![
                    fr("A", 1.0, Some(5.0), Some(NotBad)),
                    fr("B", 0.3, Some(1.0), Some(NotBad)),
                    fr("C", 0.05, Some(0.5), Some(Bad)),
                ],
            ),
            st(
                "e2",
                0,
                Some("c"),
                vec![
                    fr("A", 1.0, Some(2.0), Some(Bad)),
                    fr("B", 0.1, Some(1.0), Some(Bad)),
                ],
            ),
            st(
                "e3",
                0,
                Some("d"),
                vec![
                    fr("A", 1.0, Some(3.0), Some(NotBad)),
                    fr("B", 0.2, None, Some(Bad)),
                    fr("C", 0.9, Some(4.0), None),
                ],
            ),
        ];
        let p = Prepared::new(&steps, Policy::Both, 3, 0).unwrap();
        assert_eq!(p.counts().labelled, 7);
        assert_eq!(p.counts().bad, 4);
        assert_eq!(p.counts().excluded_argmax, 1);
        assert_eq!(p.counts().pool_n, 3);
        let r = p.replay(settings(0.5), EcdfMode::Pooled).unwrap();
        assert_eq!(r.records.len(), 3);
        // e1: pool {0.1, 0.2}, N = 2. p(1.0) = 1/3, p(0.3) = 1/3, p(0.05) = 1.
        // Holm α = 0.5: sorted 1/3 ≤ 0.5/3? no → m = 0 → fallback keep all → closest C (0.5 m).
        let j = &r.records[0];
        assert_eq!((j.k, j.kept, j.fallback), (3, 3, true));
        assert_eq!(j.chosen, Some(2));
        assert_eq!(j.chosen_bad, Some(true));
        assert_eq!(j.bad_pruned, Some(0.0));
        assert_eq!(j.good_kept, Some(1.0));
        assert_eq!((j.closest, j.argmax), (Some(2), Some(0)));
        // e2: pool {0.05, 0.2}. p(1) = 1/3, p(0.1) = 2/3. thresholds 0.25, 0.5 → 1/3 > 0.25:
        // fallback, keep all, closest B (1 m), bad.
        let j = &r.records[1];
        assert_eq!((j.kept, j.fallback, j.chosen), (2, true, Some(1)));
        assert_eq!(j.chosen_bad, Some(true));
        assert_eq!(j.bad_pruned, Some(0.0));
        assert_eq!(j.good_kept, None);
        // e3: pool {0.05, 0.1}. p(1) = 1/3, p(0.2) = 1/3, p(0.9) = 1/3: all ≤ 0.5/3? no.
        // fallback; reachable A (3) and C (4): closest A, not bad.
        let j = &r.records[2];
        assert_eq!((j.kept, j.chosen, j.chosen_bad), (3, Some(0), Some(false)));
        assert_eq!(j.argmax, Some(0));
        let all = &r.summaries[0];
        assert_eq!(all.steps, 3);
        let close = |m: Metric, want: f64| {
            let got = all.mean(m).unwrap();
            assert!((got - want).abs() < 1e-12, "{m:?}: {got} vs {want}");
        };
        close(Metric::KeptMean, 8.0 / 3.0);
        close(Metric::ChosenBadRate, 2.0 / 3.0);
        close(Metric::SameAsClosestRate, 1.0);
        close(Metric::SameAsArgmaxRate, 1.0 / 3.0);
        assert_eq!(all.stat(Metric::GoodKeptRate).n(), 2);
        // Category rows: c = e1, e2; d = e3.
        assert_eq!(p.categories(), &["c".to_string(), "d".to_string()]);
        assert_eq!(r.summaries[1].steps, 2);
        assert_eq!(r.summaries[2].mean(Metric::ChosenBadRate), Some(0.0));

        // α = 1: e1 thresholds 1/3, 1/2, 1 → p sorted 1/3, 1/3, 1 → all kept, no fallback.
        let r = p.replay(settings(1.0), EcdfMode::Pooled).unwrap();
        assert!(!r.records[0].fallback);
        // e3 with the pooled ECDF vs by category: d's pool from other folds is empty → skipped.
        let rc = p.replay(settings(0.5), EcdfMode::ByCategory).unwrap();
        assert_eq!(rc.skipped.len(), 1);
        assert_eq!(rc.skipped[0].step, 2);
        assert_eq!(rc.summaries[0].skipped, 1);
        assert_eq!(rc.summaries[2].skipped, 1);
        // e1 judged with category c's other-fold pool = {0.1} (e2 only).
        assert_eq!(
            rc.records[0].pool,
            PoolId {
                fold: p.fold_of_episode(0),
                category: Some(0)
            }
        );
        assert_eq!(rc.pool_n, vec![3, 2, 1]);
    }

    #[test]
    fn no_step_is_judged_with_its_own_episode() {
        let steps = synthetic(40);
        let p = Prepared::new(&steps, Policy::Both, 5, 3).unwrap();
        for mode in [EcdfMode::Pooled, EcdfMode::ByCategory] {
            let pools = p.fold_pools(None, mode);
            let r = p.judge(&pools, settings(0.3)).unwrap();
            assert!(!r.records.is_empty());
            for j in &r.records {
                assert_eq!(steps[j.step].episode_id, p.episodes()[j.episode]);
                let who = pools.contributors(j.pool);
                assert!(!who.contains(&j.episode), "{mode:?}: own episode in pool");
                // Every other-fold episode with a pooled frontier is there.
                for &e in who {
                    assert_ne!(p.fold_of_episode(e), p.fold_of_episode(j.episode));
                }
                // The pool is exactly the other episodes' bad s<1 scores.
                let want = build_pool(
                    &steps,
                    |s| {
                        let ep = p.episodes().binary_search(&steps[s].episode_id);
                        ep.is_ok_and(|e| {
                            p.fold_of_episode(e) != j.pool.fold
                                && j.pool.category.is_none_or(|c| {
                                    steps[s].category.as_deref() == Some(&p.categories()[c])
                                })
                        })
                    },
                    |s, f| steps[s].frontiers[f].final_label(Policy::Both),
                );
                let mut want = want.scores;
                want.sort_by(f64::total_cmp);
                assert_eq!(pools.ecdf(j.pool).unwrap().scores(), &want[..]);
            }
        }
    }

    #[test]
    fn level_zero_is_the_clean_replay_and_one_the_complement() {
        let steps = synthetic(30);
        let p = Prepared::new(&steps, Policy::Both, 5, 1).unwrap();
        let s = settings(0.4);
        let spec = NoiseSpec {
            levels: vec![0.0, 0.1, 1.0],
            reps: 3,
            seed: 5,
        };
        let a = p.ablate(s, &spec, &|| {}).unwrap();
        for r in a.reps.iter().filter(|r| r.level == 0) {
            assert_eq!(r.summaries, {
                let mut c = a.clean.summaries.clone();
                // The clean replay has no same_as_clean; level 0 has it at 1.
                for (cs, rs) in c.iter_mut().zip(&r.summaries) {
                    assert_eq!(rs.mean(Metric::SameAsCleanRate).unwrap_or(1.0), 1.0);
                    cs.stats[Metric::SameAsCleanRate.index()] =
                        rs.stats[Metric::SameAsCleanRate.index()];
                }
                c
            });
            assert_eq!(r.ks, Some(0.0));
            assert_eq!(r.pool_n, p.counts().pool_n);
            assert_eq!(r.n_inverted, 0);
        }
        let n = p.counts().labelled;
        for r in &a.reps {
            assert_eq!(r.n_inverted, n_inverted(spec.levels[r.level], n));
        }
        // Level 1: every label inverted → the complement pool.
        let flips = vec![true; n];
        let inv = build_pool(
            &steps,
            |_| true,
            |s, f| {
                steps[s].frontiers[f]
                    .final_label(Policy::Both)
                    .map(Label::inverted)
            },
        );
        let mut want = inv.scores;
        want.sort_by(f64::total_cmp);
        assert_eq!(p.pool_scores(Some(&flips)), want);
        assert_eq!(p.inversions(1.0, 5, 0).len(), n);
        // At level 1 the judging pools are the complement ones, and judging still uses the
        // clean labels: the same as judging with those pools directly.
        let direct = p
            .judge(&p.fold_pools(Some(&flips), EcdfMode::Pooled), s)
            .unwrap();
        for r in a.reps.iter().filter(|r| r.level == 2) {
            assert_eq!(r.pool_n, want.len());
            for (got, want) in r.summaries.iter().zip(&direct.summaries) {
                for m in Metric::ALL
                    .iter()
                    .filter(|m| **m != Metric::SameAsCleanRate)
                {
                    assert_eq!(got.stat(*m), want.stat(*m), "{m:?}");
                }
            }
        }
        assert_ne!(
            direct.summaries[0].mean(Metric::KeptMean),
            a.clean.summaries[0].mean(Metric::KeptMean)
        );
    }

    #[test]
    fn inversions_are_distinct_seeded_and_sized() {
        let steps = synthetic(30);
        let p = Prepared::new(&steps, Policy::Both, 5, 1).unwrap();
        let n = p.counts().labelled;
        for level in [0.0, 0.05, 0.1, 0.333, 0.5, 1.0] {
            let v = p.inversions(level, 1, 0);
            assert_eq!(v.len(), (level * n as f64).round() as usize);
            assert!(v.windows(2).all(|w| w[0] < w[1]));
        }
        assert_eq!(p.inversions(0.1, 1, 0), p.inversions(0.1, 1, 0));
        assert_ne!(p.inversions(0.1, 1, 0), p.inversions(0.1, 2, 0));
        assert_ne!(p.inversions(0.1, 1, 0), p.inversions(0.1, 1, 1));
        let bad = |levels: Vec<f64>, reps| {
            let spec = NoiseSpec {
                levels,
                reps,
                seed: 0,
            };
            p.ablate(settings(0.5), &spec, &|| {})
                .unwrap_err()
                .to_string()
        };
        assert!(bad(vec![1.5], 2).contains("[0, 1]"));
        assert!(bad(vec![f64::NAN], 2).contains("[0, 1]"));
        assert!(bad(vec![0.1], 0).contains("reps"));
        assert!(bad(vec![], 2).contains("level"));
    }

    #[test]
    fn ablation_is_thread_count_independent() {
        let steps = synthetic(30);
        let p = Prepared::new(&steps, Policy::Both, 4, 1).unwrap();
        let spec = NoiseSpec {
            levels: vec![0.0, 0.2],
            reps: 8,
            seed: 11,
        };
        let run = |threads| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap()
                .install(|| p.ablate(settings(0.5), &spec, &|| {}).unwrap())
        };
        assert_eq!(run(1), run(3));
    }

    #[test]
    fn ks_distance_hand_checked() {
        let a = Ecdf::from_scores(vec![0.1, 0.2, 0.3, 0.4]).unwrap();
        let b = Ecdf::from_scores(vec![0.25, 0.35]).unwrap();
        assert_eq!(a.ks_distance(&a.clone()), 0.0);
        // At x = 0.2: F_a = 0.5, F_b = 0 → 0.5; at 0.3: 0.75 vs 0.5; at 0.35: 0.75 vs 1.
        assert_eq!(a.ks_distance(&b), 0.5);
        assert_eq!(b.ks_distance(&a), 0.5);
    }

    #[test]
    fn argmax_and_closest_ties() {
        // Two argmax ties: the closer wins; equal distance: the earlier.
        assert_eq!(
            argmax_choice(&[1.0, 1.0, 0.2], &[Some(3.0), Some(3.0), Some(1.0)]),
            Some(0)
        );
        assert_eq!(
            argmax_choice(&[0.4, 1.0, 1.0], &[Some(3.0), Some(5.0), Some(2.0)]),
            Some(2)
        );
    }
}
