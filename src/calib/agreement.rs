//! Inter-annotator agreement (docs: agreement JSON): percent agreement, Cohen's κ with a seeded
//! bootstrap 95 % interval over steps, Krippendorff's α (nominal, every annotator, missing labels
//! allowed), confusion counts, every pair, every category, and the prevalence of *bad* that κ
//! has to be read against.
//!
//! Everything here is pure: the store hands over [`StepRecord`]s, this module counts.
//! Steps flagged by an annotator (and not resolved) are left out and counted.
//!
//! ```
//! use ptp_calib::calib::agreement::{agreement, AgreementOptions};
//! use ptp_calib::calib::labelled::{FrontierRecord, StepRecord};
//! use ptp_calib::calib::policy::Label::{self, *};
//! let f = |a: Label, b: Label| FrontierRecord {
//!     frontier_id: 0, letter: "A".into(), score: 0.5, distance_m: None,
//!     labels: vec![("ana".into(), a), ("ben".into(), b)], adjudication: None,
//! };
//! let step = StepRecord { step_id: 1, run: "r".into(), episode_id: "e".into(), step: 0,
//!     category: Some("object localization".into()), flagged: false, set_aside: false,
//!     frontiers: vec![f(Bad, Bad), f(Bad, NotBad), f(NotBad, NotBad), f(NotBad, NotBad)] };
//! let report = agreement(&[step], &AgreementOptions::default());
//! assert_eq!(report.annotators, vec!["ana", "ben"]);
//! assert_eq!(report.items, 4);
//! assert_eq!(report.percent_agreement, Some(0.75));
//! // p_o = 3/4, p_e = 2/4·1/4 + 2/4·3/4 = 1/2, κ = (3/4 − 1/2) / (1 − 1/2)
//! assert_eq!(report.cohen_kappa, Some(0.5));
//! ```

use super::labelled::StepRecord;
use super::policy::Label;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use std::collections::{BTreeMap, HashMap};

/// Why a coefficient has no value.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Undefined {
    /// Fewer than two annotators have labels at all.
    FewerThanTwoAnnotators,
    /// The pair has no frontier that both labelled.
    NoSharedItems,
    /// Expected agreement is 1: both annotators used one and the same label for every item, so
    /// κ = (p_o − p_e) / (1 − p_e) divides by zero.
    ExpectedAgreementOne,
    /// No frontier has two or more labels, so no pair of values can be compared (α).
    NoPairableValues,
    /// Every pairable label has the same value, so the expected disagreement is 0 (α).
    OneValueOnly,
}

impl Undefined {
    /// The reason as a sentence, as written next to a null figure.
    ///
    /// ```
    /// use ptp_calib::calib::agreement::Undefined;
    /// assert!(Undefined::ExpectedAgreementOne.reason().contains("expected agreement is 1"));
    /// ```
    pub fn reason(self) -> &'static str {
        match self {
            Undefined::FewerThanTwoAnnotators => "fewer than two annotators have labels",
            Undefined::NoSharedItems => "no frontier is labelled by both annotators",
            Undefined::ExpectedAgreementOne => {
                "expected agreement is 1: both annotators gave every shared frontier the same single label"
            }
            Undefined::NoPairableValues => "no frontier has labels from two or more annotators",
            Undefined::OneValueOnly => {
                "every label of a multiply-labelled frontier has the same value, so there is no expected disagreement"
            }
        }
    }
}

impl std::fmt::Display for Undefined {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.reason())
    }
}

impl std::error::Error for Undefined {}

/// Confusion counts of an ordered pair of annotators (a, b): in `bad_not_bad`, a said bad and b
/// said not bad.
///
/// ```
/// use ptp_calib::calib::agreement::Confusion;
/// use ptp_calib::calib::policy::Label::*;
/// let mut c = Confusion::default();
/// c.add(Bad, NotBad);
/// c.add(Bad, Bad);
/// assert_eq!((c.bad_bad, c.bad_not_bad, c.items()), (1, 1, 2));
/// ```
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct Confusion {
    /// Both said bad.
    pub bad_bad: u64,
    /// a said bad, b not bad.
    pub bad_not_bad: u64,
    /// a said not bad, b bad.
    pub not_bad_bad: u64,
    /// Both said not bad.
    pub not_bad_not_bad: u64,
}

impl Confusion {
    /// Counts one shared item: `a`'s label, then `b`'s.
    ///
    /// ```
    /// # use ptp_calib::calib::agreement::Confusion;
    /// # use ptp_calib::calib::policy::Label::*;
    /// let mut c = Confusion::default();
    /// c.add(NotBad, Bad);
    /// assert_eq!(c.not_bad_bad, 1);
    /// ```
    pub fn add(&mut self, a: Label, b: Label) {
        match (a, b) {
            (Label::Bad, Label::Bad) => self.bad_bad += 1,
            (Label::Bad, Label::NotBad) => self.bad_not_bad += 1,
            (Label::NotBad, Label::Bad) => self.not_bad_bad += 1,
            (Label::NotBad, Label::NotBad) => self.not_bad_not_bad += 1,
        }
    }

    /// Adds another table's counts to this one.
    ///
    /// ```
    /// # use ptp_calib::calib::agreement::Confusion;
    /// let mut c = Confusion { bad_bad: 1, ..Default::default() };
    /// c.merge(&Confusion { bad_bad: 2, not_bad_bad: 1, ..Default::default() });
    /// assert_eq!((c.bad_bad, c.not_bad_bad), (3, 1));
    /// ```
    pub fn merge(&mut self, other: &Confusion) {
        self.bad_bad += other.bad_bad;
        self.bad_not_bad += other.bad_not_bad;
        self.not_bad_bad += other.not_bad_bad;
        self.not_bad_not_bad += other.not_bad_not_bad;
    }

    /// Number of shared items.
    ///
    /// ```
    /// # use ptp_calib::calib::agreement::Confusion;
    /// assert_eq!(Confusion { bad_bad: 2, not_bad_not_bad: 3, ..Default::default() }.items(), 5);
    /// ```
    pub fn items(&self) -> u64 {
        self.bad_bad + self.bad_not_bad + self.not_bad_bad + self.not_bad_not_bad
    }

    /// Share of shared items with the same label, `None` without items.
    ///
    /// ```
    /// # use ptp_calib::calib::agreement::Confusion;
    /// let c = Confusion { bad_bad: 2, bad_not_bad: 1, not_bad_bad: 0, not_bad_not_bad: 1 };
    /// assert_eq!(c.percent_agreement(), Some(0.75));
    /// assert_eq!(Confusion::default().percent_agreement(), None);
    /// ```
    pub fn percent_agreement(&self) -> Option<f64> {
        let n = self.items();
        (n > 0).then(|| (self.bad_bad + self.not_bad_not_bad) as f64 / n as f64)
    }

    /// Share of *bad* among both annotators' labels of the shared items (κ swings when a class is
    /// rare, so it is reported beside κ), `None` without items.
    ///
    /// ```
    /// # use ptp_calib::calib::agreement::Confusion;
    /// let c = Confusion { bad_bad: 1, bad_not_bad: 1, not_bad_bad: 0, not_bad_not_bad: 2 };
    /// assert_eq!(c.prevalence_bad(), Some(3.0 / 8.0));
    /// ```
    pub fn prevalence_bad(&self) -> Option<f64> {
        let n = self.items();
        (n > 0).then(|| {
            (2 * self.bad_bad + self.bad_not_bad + self.not_bad_bad) as f64 / (2 * n) as f64
        })
    }

    /// Cohen's κ = (p_o − p_e) / (1 − p_e), with p_e from each annotator's own label shares.
    ///
    /// Computed from integer counts as `(n·agree − Σ m_a·m_b) / (n² − Σ m_a·m_b)`, so the
    /// undefined case (p_e = 1) is detected exactly, not by a float comparison.
    ///
    /// ```
    /// use ptp_calib::calib::agreement::{Confusion, Undefined};
    /// let c = Confusion { bad_bad: 20, bad_not_bad: 5, not_bad_bad: 10, not_bad_not_bad: 15 };
    /// assert!((c.cohen_kappa().unwrap() - 0.4).abs() < 1e-12);
    /// let same = Confusion { bad_bad: 7, ..Default::default() };
    /// assert_eq!(same.cohen_kappa(), Err(Undefined::ExpectedAgreementOne));
    /// assert_eq!(Confusion::default().cohen_kappa(), Err(Undefined::NoSharedItems));
    /// ```
    pub fn cohen_kappa(&self) -> Result<f64, Undefined> {
        let n = self.items();
        if n == 0 {
            return Err(Undefined::NoSharedItems);
        }
        let a_bad = self.bad_bad + self.bad_not_bad;
        let b_bad = self.bad_bad + self.not_bad_bad;
        let chance =
            (a_bad as u128) * (b_bad as u128) + ((n - a_bad) as u128) * ((n - b_bad) as u128);
        let n2 = (n as u128) * (n as u128);
        if chance == n2 {
            return Err(Undefined::ExpectedAgreementOne);
        }
        let agree = (self.bad_bad + self.not_bad_not_bad) as u128 * n as u128;
        Ok((agree as f64 - chance as f64) / (n2 - chance) as f64)
    }
}

/// Krippendorff's α for nominal data with missing values, over units (items) each holding the
/// values given by whichever coders rated it.
///
/// Follows Krippendorff (2011), "Computing Krippendorff's Alpha-Reliability": units with fewer
/// than two values are not pairable and are dropped; the coincidence matrix counts, in each
/// unit u with m_u values, every ordered pair of values from different coders weighted
/// 1 / (m_u − 1); then α = 1 − (n − 1) · Σ_{c≠k} o_ck / Σ_{c≠k} n_c·n_k, n = Σ pairable values.
///
/// ```
/// use ptp_calib::calib::agreement::{krippendorff_alpha_nominal, Undefined};
/// // Krippendorff (2011), section A: binary data, two observers, no missing data → α = 0.095
/// let mary = [0, 1, 0, 0, 0, 0, 0, 0, 1, 0];
/// let dave = [1, 1, 1, 0, 0, 1, 0, 0, 0, 0];
/// let units: Vec<Vec<i32>> = mary.iter().zip(&dave).map(|(m, d)| vec![*m, *d]).collect();
/// let alpha = krippendorff_alpha_nominal(&units).unwrap();
/// assert!((alpha - (1.0 - 19.0 * 4.0 / (14.0 * 6.0))).abs() < 1e-12);
/// assert_eq!(krippendorff_alpha_nominal(&[vec![1, 1], vec![1]]), Err(Undefined::OneValueOnly));
/// ```
pub fn krippendorff_alpha_nominal<T: Ord>(units: &[Vec<T>]) -> Result<f64, Undefined> {
    let mut acc = AlphaAcc::default();
    let mut totals: BTreeMap<&T, u64> = BTreeMap::new();
    let mut sorted: Vec<&T> = Vec::new();
    let mut counts: Vec<u64> = Vec::new();
    for unit in units {
        if unit.len() < 2 {
            continue;
        }
        sorted.clear();
        sorted.extend(unit.iter());
        sorted.sort();
        counts.clear();
        let mut i = 0;
        while i < sorted.len() {
            let mut j = i;
            while j < sorted.len() && sorted[j] == sorted[i] {
                j += 1;
            }
            counts.push((j - i) as u64);
            *totals.entry(sorted[i]).or_default() += (j - i) as u64;
            i = j;
        }
        acc.unit(&counts);
    }
    acc.alpha(totals.values().copied())
}

/// Running sums of the α computation.
#[derive(Debug, Default)]
struct AlphaAcc {
    /// Σ pairable values.
    n: u64,
    /// Σ_{c≠k} o_ck.
    disagreement: f64,
}

impl AlphaAcc {
    /// One pairable unit, given the number of values of each distinct value in it.
    fn unit(&mut self, counts: &[u64]) {
        let m: u64 = counts.iter().sum();
        if m < 2 {
            return;
        }
        let same: u64 = counts.iter().map(|c| c * c).sum();
        self.n += m;
        // Ordered pairs of different values: m² − Σ c², each weighted 1 / (m − 1).
        self.disagreement += (m * m - same) as f64 / (m - 1) as f64;
    }

    /// α from the sums and each value's total n_c.
    fn alpha(&self, totals: impl Iterator<Item = u64>) -> Result<f64, Undefined> {
        if self.n < 2 {
            return Err(Undefined::NoPairableValues);
        }
        let same: u128 = totals.map(|c| (c as u128) * (c as u128)).sum();
        let expected = (self.n as u128) * (self.n as u128) - same;
        if expected == 0 {
            return Err(Undefined::OneValueOnly);
        }
        Ok(1.0 - (self.n - 1) as f64 * self.disagreement / expected as f64)
    }
}

/// Options of [`agreement`].
///
/// ```
/// use ptp_calib::calib::agreement::AgreementOptions;
/// let o = AgreementOptions::default();
/// assert_eq!((o.seed, o.bootstrap), (0, 1000));
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct AgreementOptions {
    /// Seed of the bootstrap's generator (ChaCha8): the same seed gives the same interval.
    pub seed: u64,
    /// Number of bootstrap resamples; 0 leaves the interval out (null).
    pub bootstrap: u32,
}

impl Default for AgreementOptions {
    fn default() -> Self {
        AgreementOptions {
            seed: 0,
            bootstrap: 1000,
        }
    }
}

/// How the κ interval was computed.
///
/// ```
/// use ptp_calib::calib::agreement::{agreement, AgreementOptions};
/// let r = agreement(&[], &AgreementOptions { seed: 3, bootstrap: 200 });
/// assert_eq!((r.bootstrap.seed, r.bootstrap.resamples, r.bootstrap.unit), (3, 200, "step"));
/// ```
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct BootstrapInfo {
    /// Resamples drawn.
    pub resamples: u32,
    /// The generator's seed.
    pub seed: u64,
    /// What is resampled: whole steps, since a step's frontiers are judged together.
    pub unit: &'static str,
    /// Resamples whose κ was undefined (left out of the percentiles).
    pub undefined: u32,
}

/// Agreement of one pair of annotators.
///
/// ```
/// use ptp_calib::calib::agreement::{agreement, AgreementOptions};
/// let r = agreement(&[], &AgreementOptions::default());
/// assert!(r.pairs.is_empty());
/// ```
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PairAgreement {
    /// First annotator (by name).
    pub a: String,
    /// Second annotator.
    pub b: String,
    /// Their figures over the frontiers both labelled (serialised inline).
    #[serde(flatten)]
    pub figures: PairFigures,
}

/// The figures of one pair of annotators over the items they share: a pair's whole, or the top
/// pair within one category.
///
/// ```
/// use ptp_calib::calib::agreement::{agreement, AgreementOptions};
/// assert!(agreement(&[], &AgreementOptions::default()).by_category.is_empty());
/// ```
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PairFigures {
    /// Shared items.
    pub items: u64,
    /// Share of items with the same label.
    pub percent_agreement: Option<f64>,
    /// Share of *bad* among the pair's labels of the shared items.
    pub prevalence_bad: Option<f64>,
    /// Cohen's κ, null when undefined.
    pub cohen_kappa: Option<f64>,
    /// Why κ is null.
    pub cohen_kappa_reason: Option<&'static str>,
    /// Bootstrap 95 % percentile interval of κ over whole steps (as the top-level one), null
    /// when κ is undefined or the bootstrap is off.
    pub cohen_kappa_ci95: Option<[f64; 2]>,
    /// The counts, the first annotator's label first.
    pub confusion: Confusion,
}

impl PairFigures {
    /// The figures of a confusion matrix (without an interval).
    pub fn of(c: Confusion) -> Self {
        let (cohen_kappa, cohen_kappa_reason) = kappa_parts(&c);
        PairFigures {
            items: c.items(),
            percent_agreement: c.percent_agreement(),
            prevalence_bad: c.prevalence_bad(),
            cohen_kappa,
            cohen_kappa_reason,
            cohen_kappa_ci95: None,
            confusion: c,
        }
    }

    /// The figures of the steps' confusions `units` summed, with κ's bootstrap interval over
    /// them.
    fn of_units(units: &[Confusion], opts: &AgreementOptions) -> Self {
        let mut sum = Confusion::default();
        for u in units {
            sum.merge(u);
        }
        let mut f = PairFigures::of(sum);
        if f.cohen_kappa.is_some() {
            f.cohen_kappa_ci95 = bootstrap_kappa(units, opts).0;
        }
        f
    }
}

/// One annotator against the adjudication: how often a decision on a frontier they labelled
/// took their side, and their labels against the adjudicated labels (the decision where there
/// is one, else the unanimous label of two or more annotators, as the `adjudicated` policy).
///
/// ```
/// use ptp_calib::calib::agreement::{agreement, AgreementOptions};
/// use ptp_calib::calib::labelled::{FrontierRecord, StepRecord};
/// use ptp_calib::calib::policy::Label::{self, *};
/// let f = |a: Label, b: Label, d: Option<Label>| FrontierRecord {
///     frontier_id: 0, letter: "A".into(), score: 0.5, distance_m: None,
///     labels: vec![("ana".into(), a), ("ben".into(), b)], adjudication: d,
/// };
/// let step = StepRecord { step_id: 1, run: "r".into(), episode_id: "e".into(), step: 0,
///     category: None, flagged: false, set_aside: false,
///     frontiers: vec![f(Bad, NotBad, Some(Bad)), f(Bad, Bad, None), f(NotBad, Bad, None)] };
/// let r = agreement(&[step], &AgreementOptions { seed: 0, bootstrap: 0 });
/// let ana = &r.versus_adjudicated[0];
/// assert_eq!((ana.annotator.as_str(), ana.decided, ana.upheld), ("ana", 1, 1));
/// // The third frontier has no adjudicated label: two items, both agreeing.
/// assert_eq!((ana.figures.items, ana.figures.percent_agreement), (2, Some(1.0)));
/// assert_eq!(r.versus_adjudicated[1].upheld, 0);
/// ```
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct VersusAdjudicated {
    /// The annotator.
    pub annotator: String,
    /// Frontiers they labelled that an adjudicator decided.
    pub decided: u64,
    /// Of those, how many decisions are their label.
    pub upheld: u64,
    /// `upheld / decided`, null without a decision.
    pub upheld_share: Option<f64>,
    /// Their labels (first) against the adjudicated labels, over the frontiers they labelled
    /// that have one (serialised inline).
    #[serde(flatten)]
    pub figures: PairFigures,
}

/// The full agreement report, serialised as the agreement JSON (docs: labels CSV).
///
/// The top-level figures (`items` … `confusion`, `by_category`) describe the pair named in
/// `annotators`: the pair with the most shared items (ties: the first by name). `pairs` holds
/// every pair; Krippendorff's α uses every annotator's labels.
///
/// ```
/// use ptp_calib::calib::agreement::{agreement, AgreementOptions};
/// let r = agreement(&[], &AgreementOptions::default());
/// assert_eq!(r.items, 0);
/// assert_eq!(r.cohen_kappa, None);
/// assert_eq!(r.cohen_kappa_reason, Some("fewer than two annotators have labels"));
/// ```
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Agreement {
    /// The pair the top-level figures describe (fewer names when fewer annotators exist).
    pub annotators: Vec<String>,
    /// Every annotator with at least one label in an unflagged step, by name.
    pub all_annotators: Vec<String>,
    /// Frontiers labelled by both annotators of the top pair.
    pub items: u64,
    /// Steps holding at least one of those items (the bootstrap's units).
    pub steps: u64,
    /// Steps left out because an annotator flagged them (an open flag).
    pub flagged_steps: u64,
    /// Steps left out because a reviewer set them aside.
    pub set_aside_steps: u64,
    /// Share of items with the same label.
    pub percent_agreement: Option<f64>,
    /// Share of *bad* among the pair's labels of the shared items.
    pub prevalence_bad: Option<f64>,
    /// Cohen's κ, null when undefined.
    pub cohen_kappa: Option<f64>,
    /// Why κ is null.
    pub cohen_kappa_reason: Option<&'static str>,
    /// Bootstrap 95 % percentile interval of κ over steps, null when κ is or no resample was
    /// defined, or with `bootstrap = 0`.
    pub cohen_kappa_ci95: Option<[f64; 2]>,
    /// How the interval was drawn.
    pub bootstrap: BootstrapInfo,
    /// Krippendorff's α, nominal, every annotator, missing labels allowed.
    pub krippendorff_alpha: Option<f64>,
    /// Why α is null.
    pub krippendorff_alpha_reason: Option<&'static str>,
    /// Frontiers with labels from two or more annotators (α's pairable units).
    pub krippendorff_units: u64,
    /// The top pair's counts, the first name's label first.
    pub confusion: Confusion,
    /// Every pair of annotators, by names.
    pub pairs: Vec<PairAgreement>,
    /// The top pair per category (frontiers of episodes without a category are counted only at
    /// the top level), each with its κ interval.
    pub by_category: BTreeMap<String, PairFigures>,
    /// Every annotator against the adjudication, by name.
    pub versus_adjudicated: Vec<VersusAdjudicated>,
}

fn kappa_parts(c: &Confusion) -> (Option<f64>, Option<&'static str>) {
    match c.cohen_kappa() {
        Ok(k) => (Some(k), None),
        Err(e) => (None, Some(e.reason())),
    }
}

/// Linear-interpolation quantile (type 7) of sorted values.
fn quantile(sorted: &[f64], p: f64) -> f64 {
    let h = (sorted.len() - 1) as f64 * p;
    let lo = h.floor() as usize;
    let hi = (lo + 1).min(sorted.len() - 1);
    sorted[lo] + (h - lo as f64) * (sorted[hi] - sorted[lo])
}

/// Bootstrap of κ: resample whole steps with replacement, `resamples` times, and take the 2.5 %
/// and 97.5 % quantiles of the defined κ values. Returns the interval and the undefined count.
fn bootstrap_kappa(units: &[Confusion], opts: &AgreementOptions) -> (Option<[f64; 2]>, u32) {
    if units.is_empty() || opts.bootstrap == 0 {
        return (None, 0);
    }
    let mut rng = ChaCha8Rng::seed_from_u64(opts.seed);
    let mut kappas = Vec::with_capacity(opts.bootstrap as usize);
    let mut undefined = 0;
    for _ in 0..opts.bootstrap {
        let mut sum = Confusion::default();
        for _ in 0..units.len() {
            sum.merge(&units[rng.random_range(0..units.len())]);
        }
        match sum.cohen_kappa() {
            Ok(k) => kappas.push(k),
            Err(_) => undefined += 1,
        }
    }
    if kappas.is_empty() {
        return (None, undefined);
    }
    kappas.sort_by(f64::total_cmp);
    (
        Some([quantile(&kappas, 0.025), quantile(&kappas, 0.975)]),
        undefined,
    )
}

/// Computes the report over every unflagged step (see [`Agreement`] for what each figure means).
///
/// An item is a frontier labelled by both annotators of a pair. Each annotator has at most one
/// label per frontier (the store guarantees it); a repeated name in a frontier's labels counts
/// once, the first one.
///
/// ```
/// use ptp_calib::calib::agreement::{agreement, AgreementOptions};
/// use ptp_calib::calib::labelled::{FrontierRecord, StepRecord};
/// use ptp_calib::calib::policy::Label::*;
/// let f = |labels: Vec<(&str, _)>| FrontierRecord {
///     frontier_id: 0, letter: "A".into(), score: 0.5, distance_m: None,
///     labels: labels.into_iter().map(|(n, l)| (n.to_string(), l)).collect(), adjudication: None,
/// };
/// let step = StepRecord { step_id: 1, run: "r".into(), episode_id: "e".into(), step: 0,
///     category: None, flagged: false, set_aside: false,
///     frontiers: vec![f(vec![("ana", Bad), ("ben", Bad), ("cy", NotBad)]),
///                     f(vec![("ana", NotBad), ("cy", NotBad)])] };
/// let r = agreement(&[step], &AgreementOptions { seed: 0, bootstrap: 0 });
/// assert_eq!(r.annotators, vec!["ana", "cy"]); // two shared items, more than any other pair
/// assert_eq!(r.pairs.len(), 3);
/// assert_eq!(r.krippendorff_units, 2);
/// ```
pub fn agreement(steps: &[StepRecord], opts: &AgreementOptions) -> Agreement {
    let counted: Vec<&StepRecord> = steps.iter().filter(|s| !s.left_out()).collect();
    let names = Names::of(&counted);
    let tally = Tally::of(&counted, &names);
    let pairs = tally.pairs(&names, opts);
    let top = tally.top_pair();
    let (annotators, confusion, cohen_kappa, cohen_kappa_reason, per_step) = match top {
        Some((a, b)) => {
            let confusion = tally.pair(a, b);
            let (kappa, reason) = kappa_parts(&confusion);
            let names_ab = vec![names.list[a].to_string(), names.list[b].to_string()];
            let per_step = PerStep::of(&counted, names.list[a], names.list[b]);
            (names_ab, confusion, kappa, reason, per_step)
        }
        None => (
            names.owned(),
            Confusion::default(),
            None,
            Some(Undefined::FewerThanTwoAnnotators.reason()),
            PerStep::default(),
        ),
    };
    let (cohen_kappa_ci95, undefined) = if cohen_kappa.is_some() {
        bootstrap_kappa(&per_step.units, opts)
    } else {
        (None, 0)
    };
    let (krippendorff_alpha, krippendorff_alpha_reason) = match tally.alpha() {
        Ok(a) => (Some(a), None),
        Err(e) => (None, Some(e.reason())),
    };
    Agreement {
        annotators,
        all_annotators: names.owned(),
        items: confusion.items(),
        steps: per_step.units.len() as u64,
        flagged_steps: steps.iter().filter(|s| s.flagged && !s.set_aside).count() as u64,
        set_aside_steps: steps.iter().filter(|s| s.set_aside).count() as u64,
        percent_agreement: confusion.percent_agreement(),
        prevalence_bad: confusion.prevalence_bad(),
        cohen_kappa,
        cohen_kappa_reason,
        cohen_kappa_ci95,
        bootstrap: BootstrapInfo {
            resamples: opts.bootstrap,
            seed: opts.seed,
            unit: "step",
            undefined,
        },
        krippendorff_alpha,
        krippendorff_alpha_reason,
        krippendorff_units: tally.alpha_units,
        confusion,
        pairs,
        by_category: per_step
            .categories
            .into_iter()
            .map(|(cat, units)| (cat, PairFigures::of_units(&units, opts)))
            .collect(),
        versus_adjudicated: versus_adjudicated(&counted, &names, opts),
    }
}

/// [`VersusAdjudicated`] for every annotator of `names`.
fn versus_adjudicated(
    steps: &[&StepRecord],
    names: &Names,
    opts: &AgreementOptions,
) -> Vec<VersusAdjudicated> {
    let k = names.list.len();
    let (mut decided, mut upheld) = (vec![0u64; k], vec![0u64; k]);
    let mut units: Vec<Vec<Confusion>> = vec![Vec::new(); k];
    let mut step_conf = vec![Confusion::default(); k];
    let mut labels: Vec<Label> = Vec::new();
    for s in steps {
        for f in &s.frontiers {
            labels.clear();
            labels.extend(f.labels.iter().map(|(_, l)| *l));
            let reference = super::policy::Policy::Adjudicated.final_label(&labels, f.adjudication);
            let mut seen: Vec<usize> = Vec::with_capacity(f.labels.len());
            for (n, l) in &f.labels {
                let i = names.index[n.as_str()];
                if seen.contains(&i) {
                    continue; // a repeated name counts once, the first label
                }
                seen.push(i);
                if let Some(d) = f.adjudication {
                    decided[i] += 1;
                    upheld[i] += u64::from(d == *l);
                }
                if let Some(r) = reference {
                    step_conf[i].add(*l, r);
                }
            }
        }
        for (i, c) in step_conf.iter_mut().enumerate() {
            if c.items() > 0 {
                units[i].push(std::mem::take(c));
            }
        }
    }
    (0..k)
        .map(|i| VersusAdjudicated {
            annotator: names.list[i].to_string(),
            decided: decided[i],
            upheld: upheld[i],
            upheld_share: (decided[i] > 0).then(|| upheld[i] as f64 / decided[i] as f64),
            figures: PairFigures::of_units(&units[i], opts),
        })
        .collect()
}

/// The annotators with labels in the counted steps, by name, as dense indices.
struct Names<'a> {
    list: Vec<&'a str>,
    index: HashMap<&'a str, usize>,
}

impl<'a> Names<'a> {
    fn of(steps: &[&'a StepRecord]) -> Self {
        let mut list: Vec<&str> = steps
            .iter()
            .flat_map(|s| &s.frontiers)
            .flat_map(|f| f.labels.iter().map(|(n, _)| n.as_str()))
            .collect();
        list.sort_unstable();
        list.dedup();
        let index = list.iter().enumerate().map(|(i, n)| (*n, i)).collect();
        Names { list, index }
    }

    fn owned(&self) -> Vec<String> {
        self.list.iter().map(|n| n.to_string()).collect()
    }
}

/// One pass over every counted frontier: every pair's confusion and Krippendorff's sums.
struct Tally {
    k: usize,
    /// Row-major `k × k`, the upper triangle used (`[i * k + j]`, `i < j`).
    pair_conf: Vec<Confusion>,
    /// Per pair (same index), its confusion in each step where it shares an item, in step
    /// order: the units of its bootstrap.
    pair_units: HashMap<usize, Vec<Confusion>>,
    alpha: AlphaAcc,
    /// Labels of α's pairable units, per value.
    totals: [u64; 2],
    /// Frontiers with labels from two or more annotators.
    alpha_units: u64,
}

impl Tally {
    fn of(steps: &[&StepRecord], names: &Names) -> Self {
        let k = names.list.len();
        let mut t = Tally {
            k,
            pair_conf: vec![Confusion::default(); k * k],
            pair_units: HashMap::new(),
            alpha: AlphaAcc::default(),
            totals: [0, 0],
            alpha_units: 0,
        };
        // A frontier's labels by annotator index (first label of a repeated name), and which
        // indices are set, kept between frontiers to avoid an allocation each.
        let mut row: Vec<Option<Label>> = vec![None; k];
        let mut touched: Vec<usize> = Vec::new();
        // This step's confusion per pair (a step has few annotators: a short list).
        let mut local: Vec<(usize, Confusion)> = Vec::new();
        for s in steps {
            for f in &s.frontiers {
                for i in touched.drain(..) {
                    row[i] = None;
                }
                for (n, l) in &f.labels {
                    let i = names.index[n.as_str()];
                    if row[i].is_none() {
                        row[i] = Some(*l);
                        touched.push(i);
                    }
                }
                touched.sort_unstable();
                t.frontier(&row, &touched);
                for (x, &i) in touched.iter().enumerate() {
                    for &j in &touched[x + 1..] {
                        let key = i * k + j;
                        let at = match local.iter().position(|(p, _)| *p == key) {
                            Some(at) => at,
                            None => {
                                local.push((key, Confusion::default()));
                                local.len() - 1
                            }
                        };
                        local[at].1.add(row[i].expect("set"), row[j].expect("set"));
                    }
                }
            }
            for (key, c) in local.drain(..) {
                t.pair_units.entry(key).or_default().push(c);
            }
        }
        t
    }

    /// Adds one frontier whose labels are `row[i]` for the annotators `touched` (ascending).
    fn frontier(&mut self, row: &[Option<Label>], touched: &[usize]) {
        let m = touched.len() as u64;
        if m >= 2 {
            let bad = touched
                .iter()
                .filter(|i| row[**i] == Some(Label::Bad))
                .count() as u64;
            self.alpha_units += 1;
            self.totals[0] += bad;
            self.totals[1] += m - bad;
            self.alpha.unit(&[bad, m - bad]);
        }
        for (x, &i) in touched.iter().enumerate() {
            for &j in &touched[x + 1..] {
                self.pair_conf[i * self.k + j].add(row[i].expect("set"), row[j].expect("set"));
            }
        }
    }

    fn pair(&self, i: usize, j: usize) -> Confusion {
        self.pair_conf[i * self.k + j]
    }

    /// Every pair, by names, with its κ interval.
    fn pairs(&self, names: &Names, opts: &AgreementOptions) -> Vec<PairAgreement> {
        let mut out = Vec::new();
        for i in 0..self.k {
            for j in i + 1..self.k {
                let mut figures = PairFigures::of(self.pair(i, j));
                if figures.cohen_kappa.is_some() {
                    let units = self.pair_units.get(&(i * self.k + j));
                    figures.cohen_kappa_ci95 =
                        bootstrap_kappa(units.map_or(&[][..], Vec::as_slice), opts).0;
                }
                out.push(PairAgreement {
                    a: names.list[i].to_string(),
                    b: names.list[j].to_string(),
                    figures,
                });
            }
        }
        out
    }

    /// The pair with the most shared items (ties: the first by name), if there are two names.
    fn top_pair(&self) -> Option<(usize, usize)> {
        let mut top: Option<(usize, usize)> = None;
        for i in 0..self.k {
            for j in i + 1..self.k {
                if top.is_none_or(|(a, b)| self.pair(i, j).items() > self.pair(a, b).items()) {
                    top = Some((i, j));
                }
            }
        }
        top
    }

    fn alpha(&self) -> Result<f64, Undefined> {
        self.alpha.alpha(self.totals.into_iter())
    }
}

/// The top pair's confusion per step holding a shared item (the bootstrap's units) and per
/// category.
#[derive(Default)]
struct PerStep {
    units: Vec<Confusion>,
    /// Per category, the units of its steps.
    categories: BTreeMap<String, Vec<Confusion>>,
}

impl PerStep {
    fn of(steps: &[&StepRecord], a: &str, b: &str) -> Self {
        let mut out = PerStep::default();
        for s in steps {
            let mut c = Confusion::default();
            for f in &s.frontiers {
                let label = |who: &str| f.labels.iter().find(|(n, _)| n == who).map(|(_, l)| *l);
                if let (Some(la), Some(lb)) = (label(a), label(b)) {
                    c.add(la, lb);
                }
            }
            if c.items() > 0 {
                out.units.push(c);
                if let Some(cat) = &s.category {
                    out.categories.entry(cat.clone()).or_default().push(c);
                }
            }
        }
        out
    }
}

/// A frontier on which annotators disagree, for the agreement page's list and the queue.
///
/// ```
/// use ptp_calib::calib::agreement::disagreements;
/// assert!(disagreements(&[]).is_empty());
/// ```
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Disagreement {
    /// Database id of the step.
    pub step_id: i64,
    /// Database id of the frontier.
    pub frontier_id: i64,
    /// The logger's episode id.
    pub episode_id: String,
    /// Step number.
    pub step: i64,
    /// The frontier's letter.
    pub frontier: String,
    /// The episode's category.
    pub category: Option<String>,
    /// Every annotator's label, by name (serialised as `{"ana": "bad", ...}`).
    #[serde(serialize_with = "ser_labels")]
    pub labels: Vec<(String, Label)>,
    /// The adjudicator's decision, if one was made.
    #[serde(serialize_with = "ser_opt_label")]
    pub adjudication: Option<Label>,
}

fn ser_labels<S: serde::Serializer>(labels: &[(String, Label)], s: S) -> Result<S::Ok, S::Error> {
    use serde::ser::SerializeMap;
    let mut m = s.serialize_map(Some(labels.len()))?;
    for (n, l) in labels {
        m.serialize_entry(n, l.as_str())?;
    }
    m.end()
}

fn ser_opt_label<S: serde::Serializer>(l: &Option<Label>, s: S) -> Result<S::Ok, S::Error> {
    match l {
        Some(l) => s.serialize_str(l.as_str()),
        None => s.serialize_none(),
    }
}

/// Every frontier of an unflagged step whose labels are not all the same, in input order.
///
/// ```
/// use ptp_calib::calib::agreement::disagreements;
/// use ptp_calib::calib::labelled::{FrontierRecord, StepRecord};
/// use ptp_calib::calib::policy::Label::{self, *};
/// let f = |letter: &str, a: Label, b: Label| FrontierRecord {
///     frontier_id: 0, letter: letter.into(), score: 0.5, distance_m: None,
///     labels: vec![("ana".into(), a), ("ben".into(), b)], adjudication: None,
/// };
/// let step = StepRecord { step_id: 1, run: "r".into(), episode_id: "e".into(), step: 0,
///     category: None, flagged: false, set_aside: false,
///     frontiers: vec![f("A", Bad, Bad), f("B", Bad, NotBad)] };
/// let d = disagreements(&[step]);
/// assert_eq!(d.len(), 1);
/// assert_eq!(d[0].frontier, "B");
/// ```
pub fn disagreements(steps: &[StepRecord]) -> Vec<Disagreement> {
    let mut out = Vec::new();
    for s in steps.iter().filter(|s| !s.left_out()) {
        for f in &s.frontiers {
            if f.labels.iter().any(|(_, l)| *l != f.labels[0].1) {
                out.push(Disagreement {
                    step_id: s.step_id,
                    frontier_id: f.frontier_id,
                    episode_id: s.episode_id.clone(),
                    step: s.step,
                    frontier: f.letter.clone(),
                    category: s.category.clone(),
                    labels: f.labels.clone(),
                    adjudication: f.adjudication,
                });
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::calib::labelled::FrontierRecord;
    use crate::calib::policy::Label::*;

    fn step(id: i64, category: Option<&str>, frontiers: Vec<Vec<(&str, Label)>>) -> StepRecord {
        StepRecord {
            step_id: id,
            run: "r".into(),
            episode_id: format!("e{id}"),
            step: 0,
            category: category.map(str::to_string),
            flagged: false,
            set_aside: false,
            frontiers: frontiers
                .into_iter()
                .enumerate()
                .map(|(i, labels)| FrontierRecord {
                    frontier_id: id * 100 + i as i64,
                    letter: ((b'A' + i as u8) as char).to_string(),
                    score: 0.5,
                    distance_m: None,
                    labels: labels
                        .into_iter()
                        .map(|(n, l)| (n.to_string(), l))
                        .collect(),
                    adjudication: None,
                })
                .collect(),
        }
    }

    /// Two annotators, one step per item, from parallel label lists.
    fn pair_steps(a: &[Label], b: &[Label]) -> Vec<StepRecord> {
        a.iter()
            .zip(b)
            .enumerate()
            .map(|(i, (x, y))| step(i as i64, None, vec![vec![("ana", *x), ("ben", *y)]]))
            .collect()
    }

    fn no_boot() -> AgreementOptions {
        AgreementOptions {
            seed: 0,
            bootstrap: 0,
        }
    }

    #[test]
    fn textbook_cohen_kappa() {
        // Worked example of the Wikipedia article "Cohen's kappa" (section "Simple example"):
        // 50 grant proposals read by A and B; both yes 20, A yes / B no 5, A no / B yes 10,
        // both no 15. By hand: p_o = (20 + 15) / 50 = 0.7; A says yes 25/50 = 0.5, B 30/50 =
        // 0.6; p_e = 0.5·0.6 + 0.5·0.4 = 0.5; κ = (0.7 − 0.5) / (1 − 0.5) = 0.4.
        let mut a = Vec::new();
        let mut b = Vec::new();
        for (n, x, y) in [
            (20, Bad, Bad),
            (5, Bad, NotBad),
            (10, NotBad, Bad),
            (15, NotBad, NotBad),
        ] {
            for _ in 0..n {
                a.push(x);
                b.push(y);
            }
        }
        let r = agreement(&pair_steps(&a, &b), &no_boot());
        assert_eq!(r.items, 50);
        assert_eq!(
            r.confusion,
            Confusion {
                bad_bad: 20,
                bad_not_bad: 5,
                not_bad_bad: 10,
                not_bad_not_bad: 15
            }
        );
        assert!((r.percent_agreement.unwrap() - 0.7).abs() < 1e-12);
        assert!((r.cohen_kappa.unwrap() - 0.4).abs() < 1e-12);
        // prevalence of bad among the 100 labels: (25 + 30) / 100
        assert!((r.prevalence_bad.unwrap() - 0.55).abs() < 1e-12);
    }

    #[test]
    fn krippendorff_binary_two_observers() {
        // Krippendorff (2011), "Computing Krippendorff's Alpha-Reliability", section A (binary
        // data, two observers, no missing data). Mary: 0100000010, Dave: 1110010000 (1 = bad).
        // Coincidences by hand: o00 = 10, o01 = o10 = 4, o11 = 2; n0 = 14, n1 = 6, n = 20.
        // α = 1 − (n − 1) · o01 / (n0 · n1) = 1 − 19 · 4 / 84 = 0.0952...
        let l = |v: u8| if v == 1 { Bad } else { NotBad };
        let mary: Vec<Label> = [0, 1, 0, 0, 0, 0, 0, 0, 1, 0].map(l).to_vec();
        let dave: Vec<Label> = [1, 1, 1, 0, 0, 1, 0, 0, 0, 0].map(l).to_vec();
        let r = agreement(&pair_steps(&mary, &dave), &no_boot());
        let expected = 1.0 - 19.0 * 4.0 / 84.0;
        assert!((r.krippendorff_alpha.unwrap() - expected).abs() < 1e-12);
        assert!((expected - 0.095).abs() < 0.001); // the paper's rounded figure
        // κ by hand: p_o = 6/10; Mary bad 2/10, Dave 4/10; p_e = .2·.4 + .8·.6 = .56;
        // κ = (.6 − .56) / .44 = 1/11.
        assert!((r.cohen_kappa.unwrap() - 1.0 / 11.0).abs() < 1e-12);
    }

    #[test]
    fn krippendorff_nominal_four_observers_missing_data() {
        // Krippendorff (2011), section C: nominal data, four observers, missing data, 12 units.
        // (0 = missing.)
        let obs: [[u8; 12]; 4] = [
            [1, 2, 3, 3, 2, 1, 4, 1, 2, 0, 0, 0],
            [1, 2, 3, 3, 2, 2, 4, 1, 2, 5, 0, 3],
            [0, 3, 3, 3, 2, 3, 4, 2, 2, 5, 1, 0],
            [1, 2, 3, 3, 2, 4, 4, 1, 2, 5, 1, 0],
        ];
        let units: Vec<Vec<u8>> = (0..12)
            .map(|u| obs.iter().map(|o| o[u]).filter(|v| *v != 0).collect())
            .collect();
        // By hand: unit 12 has one value and is dropped; n = 40 pairable values.
        // Off-diagonal coincidences: unit 2 (2,2,2,3): 6 ordered pairs / 3 = 2; unit 6
        // (1,2,3,4): 12 / 3 = 4; unit 8 (1,1,1,2): 6 / 3 = 2 → 8 in all.
        // n_c = 9, 13, 10, 5, 3 → Σ_{c≠k} n_c n_k = 40² − (81+169+100+25+9) = 1216.
        // α = 1 − 39 · 8 / 1216 = 0.743 (the paper's figure).
        let expected = 1.0 - 39.0 * 8.0 / 1216.0;
        let alpha = krippendorff_alpha_nominal(&units).unwrap();
        assert!((alpha - expected).abs() < 1e-12, "{alpha}");
        assert!((alpha - 0.743).abs() < 0.0005);
    }

    #[test]
    fn no_shared_items() {
        let steps = vec![step(
            1,
            None,
            vec![
                vec![("ana", Bad)],
                vec![("ben", NotBad)],
                vec![("ben", Bad)],
            ],
        )];
        let r = agreement(&steps, &AgreementOptions::default());
        assert_eq!(r.annotators, vec!["ana", "ben"]);
        assert_eq!(r.items, 0);
        assert_eq!(r.percent_agreement, None);
        assert_eq!(r.cohen_kappa, None);
        assert_eq!(
            r.cohen_kappa_reason,
            Some(Undefined::NoSharedItems.reason())
        );
        assert_eq!(r.cohen_kappa_ci95, None);
        assert_eq!(r.krippendorff_alpha, None);
        assert_eq!(
            r.krippendorff_alpha_reason,
            Some(Undefined::NoPairableValues.reason())
        );
        assert_eq!(r.pairs.len(), 1);
        assert_eq!(r.pairs[0].figures.items, 0);
    }

    #[test]
    fn one_class_only() {
        // Both annotators say bad everywhere: p_o = 1 but p_e = 1 too, κ undefined; α too.
        let r = agreement(
            &pair_steps(&[Bad; 6], &[Bad; 6]),
            &AgreementOptions::default(),
        );
        assert_eq!(r.percent_agreement, Some(1.0));
        assert_eq!(r.prevalence_bad, Some(1.0));
        assert_eq!(r.cohen_kappa, None);
        assert_eq!(
            r.cohen_kappa_reason,
            Some(Undefined::ExpectedAgreementOne.reason())
        );
        assert_eq!(r.cohen_kappa_ci95, None);
        assert_eq!(r.krippendorff_alpha, None);
        assert_eq!(
            r.krippendorff_alpha_reason,
            Some(Undefined::OneValueOnly.reason())
        );
        // One annotator always bad, the other always not bad: p_e = 0, p_o = 0, κ = 0.
        let r = agreement(&pair_steps(&[Bad; 4], &[NotBad; 4]), &no_boot());
        assert_eq!(r.cohen_kappa, Some(0.0));
        // α: n = 8, o_bn = o_nb = 4 → 1 − 7 · 8 / (2 · 4 · 4) = −0.75
        assert!((r.krippendorff_alpha.unwrap() + 0.75).abs() < 1e-12);
    }

    #[test]
    fn perfect_agreement_and_disagreement() {
        let a = [Bad, NotBad, Bad, NotBad, NotBad, NotBad];
        let r = agreement(&pair_steps(&a, &a), &AgreementOptions::default());
        assert_eq!(r.cohen_kappa, Some(1.0));
        assert_eq!(r.krippendorff_alpha, Some(1.0));
        assert_eq!(r.percent_agreement, Some(1.0));
        // Every resample of a perfect pair has κ = 1 or is undefined (one class drawn only).
        assert_eq!(r.cohen_kappa_ci95, Some([1.0, 1.0]));

        let b: Vec<Label> = a.iter().map(|l| l.inverted()).collect();
        let r = agreement(&pair_steps(&a, &b), &no_boot());
        assert_eq!(r.percent_agreement, Some(0.0));
        // Marginals 2/6 and 4/6: p_e = (2·4 + 4·2) / 36 = 4/9; κ = (0 − 4/9) / (5/9) = −0.8
        assert!((r.cohen_kappa.unwrap() + 0.8).abs() < 1e-12);
        // Balanced perfect disagreement reaches κ = −1.
        let r = agreement(
            &pair_steps(&[Bad, NotBad, Bad, NotBad], &[NotBad, Bad, NotBad, Bad]),
            &no_boot(),
        );
        assert_eq!(r.cohen_kappa, Some(-1.0));
        // α: n = 8, all 8 coincidences off-diagonal, n_bad = n_not = 4 → 1 − 7·8/32 = −0.75
        assert!((r.krippendorff_alpha.unwrap() + 0.75).abs() < 1e-12);
    }

    #[test]
    fn three_annotators_with_gaps() {
        let steps = vec![
            step(
                1,
                Some("x"),
                vec![
                    vec![("ana", Bad), ("ben", Bad), ("cy", Bad)],
                    vec![("ana", Bad), ("ben", NotBad)],
                    vec![("ben", NotBad), ("cy", NotBad)],
                ],
            ),
            step(
                2,
                Some("y"),
                vec![
                    vec![("ana", NotBad), ("cy", Bad)],
                    vec![("ana", NotBad), ("ben", NotBad), ("cy", NotBad)],
                    vec![("cy", Bad)],
                ],
            ),
        ];
        let r = agreement(&steps, &no_boot());
        assert_eq!(r.all_annotators, vec!["ana", "ben", "cy"]);
        let by: HashMap<(String, String), &PairAgreement> = r
            .pairs
            .iter()
            .map(|p| ((p.a.clone(), p.b.clone()), p))
            .collect();
        // ana–ben share frontiers 1A, 1B, 2B; ana–cy 1A, 2A, 2B; ben–cy 1A, 1C, 2B.
        assert_eq!(by[&("ana".into(), "ben".into())].figures.items, 3);
        assert_eq!(by[&("ana".into(), "cy".into())].figures.items, 3);
        assert_eq!(by[&("ben".into(), "cy".into())].figures.items, 3);
        // A tie in shared items goes to the first pair by name.
        assert_eq!(r.annotators, vec!["ana", "ben"]);
        assert_eq!(
            r.confusion,
            Confusion {
                bad_bad: 1,
                bad_not_bad: 1,
                not_bad_bad: 0,
                not_bad_not_bad: 1
            }
        );
        let ac = by[&("ana".into(), "cy".into())];
        assert_eq!(ac.figures.confusion.not_bad_bad, 1);
        assert_eq!(ac.figures.percent_agreement, Some(2.0 / 3.0));
        // α over every label, by hand. Pairable units (m ≥ 2) and their bad/not-bad counts:
        // 1A (3,0), 1B (1,1), 1C (0,2), 2A (1,1), 2B (0,3); 2C has one label and is dropped.
        // n = 3+2+2+2+3 = 12; off-diagonal coincidences: 1B 2/1 + 2A 2/1 = 4;
        // n_bad = 5, n_not = 7 → α = 1 − 11 · 4 / (2 · 5 · 7) = 1 − 44/70.
        assert_eq!(r.krippendorff_units, 5);
        assert!((r.krippendorff_alpha.unwrap() - (1.0 - 44.0 / 70.0)).abs() < 1e-12);
        let units: Vec<Vec<Label>> = steps
            .iter()
            .flat_map(|s| &s.frontiers)
            .map(|f| f.labels.iter().map(|(_, l)| *l).collect())
            .collect();
        assert_eq!(
            krippendorff_alpha_nominal(&units).unwrap(),
            r.krippendorff_alpha.unwrap()
        );
        // Per category, the top pair only: x holds 1A and 1B, y holds 2B.
        assert_eq!(r.by_category["x"].items, 2);
        assert_eq!(r.by_category["y"].items, 1);
        assert_eq!(
            r.by_category["y"].cohen_kappa_reason,
            Some(Undefined::ExpectedAgreementOne.reason())
        );
    }

    #[test]
    fn flagged_steps_are_left_out_and_counted() {
        let mut steps = pair_steps(&[Bad, NotBad, Bad], &[Bad, NotBad, NotBad]);
        steps[2].flagged = true;
        let r = agreement(&steps, &no_boot());
        assert_eq!(r.flagged_steps, 1);
        assert_eq!(r.items, 2);
        assert_eq!(r.cohen_kappa, Some(1.0));
        assert!(disagreements(&steps).is_empty());
        steps[2].flagged = false;
        assert_eq!(disagreements(&steps).len(), 1);
    }

    #[test]
    fn set_aside_steps_are_left_out_and_counted_apart_from_flagged_ones() {
        let mut steps = pair_steps(&[Bad, NotBad, Bad, Bad], &[Bad, NotBad, NotBad, Bad]);
        steps[2].set_aside = true;
        steps[3].flagged = true;
        let r = agreement(&steps, &no_boot());
        assert_eq!((r.flagged_steps, r.set_aside_steps), (1, 1));
        assert_eq!(r.items, 2);
        assert!(disagreements(&steps).is_empty());
        // Set aside with a new open flag on top: counted once, as set aside.
        steps[2].flagged = true;
        let r = agreement(&steps, &no_boot());
        assert_eq!((r.flagged_steps, r.set_aside_steps), (1, 1));
        steps[2] = StepRecord {
            set_aside: false,
            flagged: false,
            ..steps[2].clone()
        };
        assert_eq!(disagreements(&steps).len(), 1);
    }

    #[test]
    fn bootstrap_is_seeded_and_brackets_kappa() {
        let mut a = Vec::new();
        let mut b = Vec::new();
        for i in 0..300u32 {
            let x = if i % 3 == 0 { Bad } else { NotBad };
            a.push(x);
            b.push(if i % 7 == 0 { x.inverted() } else { x });
        }
        let steps = pair_steps(&a, &b);
        let opts = AgreementOptions {
            seed: 42,
            bootstrap: 500,
        };
        let r1 = agreement(&steps, &opts);
        let r2 = agreement(&steps, &opts);
        assert_eq!(r1.cohen_kappa_ci95, r2.cohen_kappa_ci95);
        let [lo, hi] = r1.cohen_kappa_ci95.unwrap();
        let k = r1.cohen_kappa.unwrap();
        assert!(lo < k && k < hi, "{lo} {k} {hi}");
        assert!(hi - lo < 0.3);
        let r3 = agreement(
            &steps,
            &AgreementOptions {
                seed: 43,
                bootstrap: 500,
            },
        );
        assert_ne!(r1.cohen_kappa_ci95, r3.cohen_kappa_ci95);
        assert_eq!(r1.bootstrap.undefined, 0);
    }

    #[test]
    fn bootstrap_resamples_whole_steps() {
        // Each step holds 10 items on which the pair agrees perfectly or disagrees on all: with
        // steps as units, a resample keeps that structure, so the interval is wide; 2 steps
        // only can give 3 distinct tables.
        let agree: Vec<Vec<(&str, Label)>> = (0..10)
            .map(|i| {
                let l = if i % 2 == 0 { Bad } else { NotBad };
                vec![("ana", l), ("ben", l)]
            })
            .collect();
        let differ: Vec<Vec<(&str, Label)>> = (0..10)
            .map(|i| {
                let l = if i % 2 == 0 { Bad } else { NotBad };
                vec![("ana", l), ("ben", l.inverted())]
            })
            .collect();
        let steps = vec![step(1, None, agree), step(2, None, differ)];
        let r = agreement(
            &steps,
            &AgreementOptions {
                seed: 1,
                bootstrap: 400,
            },
        );
        assert_eq!(r.steps, 2);
        assert_eq!(r.cohen_kappa, Some(0.0));
        // Resamples are {agree, agree} κ = 1, {differ, differ} κ = −1, or mixed κ = 0.
        assert_eq!(r.cohen_kappa_ci95, Some([-1.0, 1.0]));
    }

    #[test]
    fn every_pair_and_category_has_the_intervals_of_its_own_steps() {
        // Category x: 40 steps where ana and ben mostly agree; y: 40 where they mostly differ.
        let mut steps = Vec::new();
        for i in 0..80i64 {
            let cat = if i < 40 { "x" } else { "y" };
            let frontiers: Vec<Vec<(&str, Label)>> = (0..4)
                .map(|j| {
                    let l = if (i + j) % 3 == 0 { Bad } else { NotBad };
                    let flip = if i < 40 {
                        (i + j) % 9 == 0
                    } else {
                        (i + j) % 2 == 0
                    };
                    vec![("ana", l), ("ben", if flip { l.inverted() } else { l })]
                })
                .collect();
            steps.push(step(i + 1, Some(cat), frontiers));
        }
        let opts = AgreementOptions {
            seed: 7,
            bootstrap: 300,
        };
        let r = agreement(&steps, &opts);
        // The only pair's interval is the top-level one.
        assert_eq!(r.pairs[0].figures.cohen_kappa_ci95, r.cohen_kappa_ci95);
        for cat in ["x", "y"] {
            let c = &r.by_category[cat];
            let [lo, hi] = c.cohen_kappa_ci95.unwrap();
            let k = c.cohen_kappa.unwrap();
            assert!(lo <= k && k <= hi, "{cat}: {lo} {k} {hi}");
            // The same as the figures of that category's steps alone.
            let alone: Vec<StepRecord> = steps
                .iter()
                .filter(|s| s.category.as_deref() == Some(cat))
                .cloned()
                .collect();
            assert_eq!(
                agreement(&alone, &opts).cohen_kappa_ci95,
                c.cohen_kappa_ci95,
                "{cat}"
            );
        }
        let (x, y) = (&r.by_category["x"], &r.by_category["y"]);
        assert!(x.cohen_kappa_ci95.unwrap()[0] > y.cohen_kappa_ci95.unwrap()[1]);
        // Without a bootstrap, no interval anywhere.
        let r = agreement(&steps, &no_boot());
        assert_eq!(r.by_category["x"].cohen_kappa_ci95, None);
        assert_eq!(r.pairs[0].figures.cohen_kappa_ci95, None);
        // An undefined κ has no interval.
        let r = agreement(&pair_steps(&[Bad; 6], &[Bad; 6]), &opts);
        assert_eq!(r.pairs[0].figures.cohen_kappa_ci95, None);
    }

    #[test]
    fn three_pairs_each_with_an_interval_over_the_steps_they_share() {
        let mut steps = Vec::new();
        for i in 0..30i64 {
            let l = if i % 2 == 0 { Bad } else { NotBad };
            steps.push(step(
                i + 1,
                None,
                vec![
                    vec![
                        ("ana", l),
                        ("ben", l),
                        ("cy", if i % 5 == 0 { l.inverted() } else { l }),
                    ],
                    vec![
                        ("ana", l.inverted()),
                        ("ben", if i % 3 == 0 { l } else { l.inverted() }),
                    ],
                ],
            ));
        }
        let opts = AgreementOptions {
            seed: 3,
            bootstrap: 200,
        };
        let r = agreement(&steps, &opts);
        for p in &r.pairs {
            let two: Vec<StepRecord> = steps
                .iter()
                .map(|s| StepRecord {
                    frontiers: s
                        .frontiers
                        .iter()
                        .map(|f| FrontierRecord {
                            labels: f
                                .labels
                                .iter()
                                .filter(|(n, _)| *n == p.a || *n == p.b)
                                .cloned()
                                .collect(),
                            ..f.clone()
                        })
                        .collect(),
                    ..s.clone()
                })
                .collect();
            let alone = agreement(&two, &opts);
            assert_eq!(alone.annotators, [p.a.clone(), p.b.clone()]);
            assert_eq!(
                p.figures.cohen_kappa_ci95, alone.cohen_kappa_ci95,
                "{} – {}",
                p.a, p.b
            );
            assert!(p.figures.cohen_kappa_ci95.is_some());
        }
    }

    #[test]
    fn versus_adjudicated_counts_decisions_and_the_adjudicated_labels() {
        let f = |labels: Vec<(&str, Label)>, d: Option<Label>| FrontierRecord {
            frontier_id: 0,
            letter: "A".into(),
            score: 0.5,
            distance_m: None,
            labels: labels
                .into_iter()
                .map(|(n, l)| (n.to_string(), l))
                .collect(),
            adjudication: d,
        };
        let mk = |id: i64, flagged: bool, frontiers: Vec<FrontierRecord>| StepRecord {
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
            mk(
                1,
                false,
                vec![
                    // Disputed, decided for ana.
                    f(vec![("ana", Bad), ("ben", NotBad)], Some(Bad)),
                    // Disputed, decided for ben.
                    f(vec![("ana", Bad), ("ben", NotBad)], Some(NotBad)),
                    // Unanimous, not decided: the adjudicated label is theirs.
                    f(vec![("ana", NotBad), ("ben", NotBad)], None),
                    // Disputed, undecided: no adjudicated label.
                    f(vec![("ana", NotBad), ("ben", Bad)], None),
                    // ana alone: no adjudicated label.
                    f(vec![("ana", Bad)], None),
                ],
            ),
            // Flagged: left out.
            mk(
                2,
                true,
                vec![f(vec![("ana", Bad), ("ben", NotBad)], Some(NotBad))],
            ),
        ];
        let r = agreement(&steps, &no_boot());
        let by: HashMap<&str, &VersusAdjudicated> = r
            .versus_adjudicated
            .iter()
            .map(|v| (v.annotator.as_str(), v))
            .collect();
        let (ana, ben) = (by["ana"], by["ben"]);
        assert_eq!(
            (ana.decided, ana.upheld, ana.upheld_share),
            (2, 1, Some(0.5))
        );
        assert_eq!((ben.decided, ben.upheld), (2, 1));
        assert_eq!(ana.figures.items, 3);
        // ana's label first: bad/bad, bad/not bad, not bad/not bad.
        assert_eq!(
            ana.figures.confusion,
            Confusion {
                bad_bad: 1,
                bad_not_bad: 1,
                not_bad_bad: 0,
                not_bad_not_bad: 1
            }
        );
        assert_eq!(
            ben.figures.confusion,
            Confusion {
                bad_bad: 0,
                bad_not_bad: 0,
                not_bad_bad: 1,
                not_bad_not_bad: 2
            }
        );
        // No decision at all: no share.
        let r = agreement(&pair_steps(&[Bad, NotBad], &[Bad, Bad]), &no_boot());
        assert!(
            r.versus_adjudicated
                .iter()
                .all(|v| v.upheld_share.is_none())
        );
        assert_eq!(r.versus_adjudicated[0].figures.items, 1);
    }
}
