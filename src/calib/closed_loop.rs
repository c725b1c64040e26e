//! Runs compared, closed loop (`compare-runs`): the figures of the path the agent really walked,
//! one run folder per planner over the same questions — path length, turning angles (the
//! paper's *curvature*), scene coverage against steps (its *coverage AUC*), switches and
//! A → B → A oscillations of the logged choices, steps and the answered rate — per episode, then
//! per run and category with percentile bootstrap intervals over episodes, and paired
//! differences against the first run. Pure: the command reads the folders and feeds plain
//! values ([`StepObs`]) in; nothing here touches a file.
//!
//! The rules (docs: `docs/src/formats/compare-runs.md`):
//!
//! - An episode's steps are taken in step order; t counts positions (0, 1, 2 …), not step
//!   numbers.
//! - **Path**: the `agent` cells of the steps that log one, p_0 … p_n; a move d = p_{i+1} − p_i.
//!   `path_m` = Σ |d| × the `resolution_m` of the step the move ends at (that step's occupancy;
//!   when it logs none, the nearest earlier step's, else the episode's first). No moves: 0. An
//!   episode without any `agent` has no path; one whose moves have no resolution anywhere has
//!   no `path_m`.
//! - **Turning angles**: zero moves are dropped, then the angle in [0, 180] degrees between each
//!   two successive moves ([`angle_deg`]: exact at 0°, 90° and 180°). A run's `curvature_deg`
//!   pools every angle of every episode; an episode's is the mean of its own.
//! - **Coverage** at t: (cells of the step's occupancy that are not unknown) × `resolution_m`²;
//!   a step without occupancy keeps the previous value (0 before any). A run whose every episode
//!   logs `scene_area_m2` reports the fraction of that area instead ([`CoverageUnit`]). The
//!   curve c(0) … c(B−1) for the budget B carries an episode's last value forward;
//!   `coverage_auc` = (1/B) Σ c(t), `coverage_at_budget` = c(B−1).
//! - **Switches and A → B → A** over consecutive steps, with the offline evaluation's frontier
//!   matching and rules ([`match_frontiers`], [`switch`], [`oscillation`]), pooled over pairs and
//!   triples.
//! - **Answered**: the last step's `chosen` is null (the agent went to a snapshot to answer);
//!   undefined when the last step does not log `chosen`.
//! - An undefined figure (no denominator) is `None`.
//!
//! Every run figure is a ratio of sums over episodes ([`EpisodeRow::part`]): means of
//! per-episode values (steps, path, coverage) and pooled rates (curvature, switches,
//! oscillations) alike, so a bootstrap resample recomputes each the same way.
//!
//! ```
//! use ptp_calib::calib::closed_loop::{episode_figures, Choice, Seen, StepObs};
//! let step = |agent: [i64; 2]| StepObs {
//!     agent: Some(agent),
//!     seen: Some(Seen { resolution_m: 0.5, known_cells: 8 }),
//!     choice: Choice::NotLogged,
//!     keys: vec![],
//!     images: vec![],
//! };
//! // Right 2 cells, then down 2: one 90° turn; 4 cells × 0.5 m.
//! let e = episode_figures("e1", None, None, &[step([0, 0]), step([0, 2]), step([2, 2])]);
//! assert_eq!(e.path_m, Some(2.0));
//! assert_eq!(e.curvature_deg(), Some(90.0));
//! assert_eq!(e.coverage_m2, vec![2.0, 2.0, 2.0]); // 8 cells × 0.25 m²
//! ```

use super::eval::Spread;
use super::eval::stability::{angle_deg, match_frontiers, oscillation, switch};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use sha2::{Digest, Sha256};
use std::collections::BTreeMap;
use std::fmt;

pub use super::eval::{ALL, UNCATEGORIZED};

/// The most bootstrap resamples (`--reps`).
pub const MAX_REPS: u32 = 100_000;
/// The largest coverage budget in steps (`--budget`).
pub const MAX_BUDGET: usize = 100_000;

/// What a step's occupancy grid gives the figures.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Seen {
    /// Metres per cell.
    pub resolution_m: f64,
    /// Cells that are not unknown (free or occupied).
    pub known_cells: u64,
}

/// What the logged agent chose at a step (`chosen`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Choice {
    /// The step does not log `chosen`.
    NotLogged,
    /// Logged as null: the agent went to a memory snapshot (to answer) or stopped.
    Null,
    /// The frontier at this index of the step.
    Frontier(usize),
}

impl Choice {
    fn frontier(self) -> Option<usize> {
        match self {
            Choice::Frontier(i) => Some(i),
            Choice::NotLogged | Choice::Null => None,
        }
    }
}

/// A frontier's `key` as the figures compare it across steps: an integer key never equals a
/// text one.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum FrontierKey {
    /// An integer key (3D-Mem's frontier id).
    Int(i64),
    /// A text key.
    Text(String),
}

impl From<&str> for FrontierKey {
    fn from(t: &str) -> Self {
        FrontierKey::Text(t.to_string())
    }
}

/// One logged step, as the figures read it.
#[derive(Debug, Clone, PartialEq)]
pub struct StepObs {
    /// The agent's cell `[row, col]`, if logged.
    pub agent: Option<[i64; 2]>,
    /// The occupancy grid's resolution and seen cells, if logged.
    pub seen: Option<Seen>,
    /// The logged choice.
    pub choice: Choice,
    /// Per frontier, its `key`, if logged.
    pub keys: Vec<Option<FrontierKey>>,
    /// Per frontier, the SHA-256 of its image, when read (needed only where keys are missing).
    pub images: Vec<Option<String>>,
}

/// The figures of one episode (before the run's coverage unit and budget are applied).
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeFigures {
    /// The episode id.
    pub episode_id: String,
    /// Its category, [`UNCATEGORIZED`] when it logs none.
    pub category: String,
    /// Its step count.
    pub steps: usize,
    /// Steps that log `agent`.
    pub agent_steps: usize,
    /// Path length in metres (`None`: no `agent`, or moves without any resolution).
    pub path_m: Option<f64>,
    /// Sum of the turning angles, degrees.
    pub angle_sum: f64,
    /// Number of turning angles.
    pub angles: usize,
    /// Coverage in m² at each position, carried forward over steps without occupancy.
    pub coverage_m2: Vec<f64>,
    /// The logged `scene_area_m2`.
    pub scene_area_m2: Option<f64>,
    /// Switches, and the pairs that count.
    pub switches: usize,
    /// Consecutive pairs that count for switches.
    pub pairs: usize,
    /// A → B → A oscillations.
    pub oscillations: usize,
    /// Consecutive triples that count for oscillations.
    pub triples: usize,
    /// Whether the last step's `chosen` is null (`None`: not logged).
    pub answered: Option<bool>,
}

fn ratio(num: f64, den: usize) -> Option<f64> {
    (den > 0).then(|| num / den as f64)
}

impl EpisodeFigures {
    /// The mean of the episode's turning angles.
    pub fn curvature_deg(&self) -> Option<f64> {
        ratio(self.angle_sum, self.angles)
    }

    /// Switches over the pairs that count.
    pub fn switch_rate(&self) -> Option<f64> {
        ratio(self.switches as f64, self.pairs)
    }

    /// Oscillations over the triples that count.
    pub fn oscillation_rate(&self) -> Option<f64> {
        ratio(self.oscillations as f64, self.triples)
    }
}

/// The figures of one episode from its steps in step order. `keys` and `images` of a step
/// have one entry per frontier (images may be `None` when every frontier has a key).
pub fn episode_figures(
    episode_id: &str,
    category: Option<&str>,
    scene_area_m2: Option<f64>,
    steps: &[StepObs],
) -> EpisodeFigures {
    // Path: the agent's cells, a move's length at the resolution of the step it ends at.
    let first_res = steps.iter().find_map(|s| s.seen.map(|o| o.resolution_m));
    let mut res_here: Option<f64> = None;
    let mut last: Option<[i64; 2]> = None;
    let mut path = Some(0.0);
    let mut moves: Vec<[i64; 2]> = Vec::new();
    let mut agent_steps = 0;
    for s in steps {
        if let Some(o) = s.seen {
            res_here = Some(o.resolution_m);
        }
        let Some(p) = s.agent else { continue };
        agent_steps += 1;
        if let Some(q) = last {
            let d = [p[0].saturating_sub(q[0]), p[1].saturating_sub(q[1])];
            if d != [0, 0] {
                moves.push(d);
                let len = ((d[0] as f64).powi(2) + (d[1] as f64).powi(2)).sqrt();
                path = match (path, res_here.or(first_res)) {
                    (Some(sum), Some(r)) => Some(sum + len * r),
                    _ => None,
                };
            }
        }
        last = Some(p);
    }
    let path_m = if agent_steps == 0 { None } else { path };
    let (mut angle_sum, mut angles) = (0.0, 0);
    for w in moves.windows(2) {
        if let Some(a) = angle_deg(w[0], w[1]) {
            angle_sum += a;
            angles += 1;
        }
    }
    // Coverage, carried forward.
    let mut c = 0.0;
    let coverage_m2: Vec<f64> = steps
        .iter()
        .map(|s| {
            if let Some(o) = s.seen {
                c = o.known_cells as f64 * o.resolution_m * o.resolution_m;
            }
            c
        })
        .collect();
    // Switches and oscillations over consecutive steps.
    let mut next: Vec<Vec<Option<usize>>> = Vec::with_capacity(steps.len().saturating_sub(1));
    for w in steps.windows(2) {
        let mut out = Vec::new();
        match_frontiers(&w[0].keys, &w[0].images, &w[1].keys, &w[1].images, &mut out);
        next.push(out);
    }
    let next_of = |t: usize, i: usize| next[t].get(i).copied().flatten();
    let (mut switches, mut pairs, mut oscillations, mut triples) = (0, 0, 0, 0);
    for t in 1..steps.len() {
        let (Some(c1), Some(c2)) = (steps[t - 1].choice.frontier(), steps[t].choice.frontier())
        else {
            continue;
        };
        if let Some(sw) = switch(next_of(t - 1, c1), c2) {
            pairs += 1;
            switches += sw as usize;
        }
        if t >= 2 {
            if let Some(c0) = steps[t - 2].choice.frontier() {
                if let Some(o) =
                    oscillation(c0, c1, c2, |i| next_of(t - 2, i), |i| next_of(t - 1, i))
                {
                    triples += 1;
                    oscillations += o as usize;
                }
            }
        }
    }
    let answered = steps.last().and_then(|s| match s.choice {
        Choice::NotLogged => None,
        Choice::Null => Some(true),
        Choice::Frontier(_) => Some(false),
    });
    EpisodeFigures {
        episode_id: episode_id.to_string(),
        category: category.unwrap_or(UNCATEGORIZED).to_string(),
        steps: steps.len(),
        agent_steps,
        path_m,
        angle_sum,
        angles,
        coverage_m2,
        scene_area_m2,
        switches,
        pairs,
        oscillations,
        triples,
        answered,
    }
}

/// The unit of a run's coverage figures.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CoverageUnit {
    /// Square metres seen (some episode lacks `scene_area_m2`).
    SquareMetres,
    /// The fraction of `scene_area_m2` seen (every episode logs it).
    Fraction,
}

impl CoverageUnit {
    /// `m2` or `fraction`, as written in `summary.json`.
    pub fn as_str(self) -> &'static str {
        match self {
            CoverageUnit::SquareMetres => "m2",
            CoverageUnit::Fraction => "fraction",
        }
    }

    /// How the report names it.
    pub fn label(self) -> &'static str {
        match self {
            CoverageUnit::SquareMetres => "m² seen",
            CoverageUnit::Fraction => "fraction of scene_area_m2 seen",
        }
    }
}

/// The figures of a run, in column order.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Figure {
    /// Mean step count per episode.
    Steps,
    /// Mean path length per episode, metres.
    PathM,
    /// Mean turning angle, pooled over every angle, degrees.
    Curvature,
    /// Mean coverage AUC per episode.
    CoverageAuc,
    /// Mean coverage at the budget per episode.
    CoverageAtBudget,
    /// Switches over the pairs that count, pooled.
    SwitchRate,
    /// Oscillations over the triples that count, pooled.
    OscillationRate,
    /// Share of episodes (whose last step logs `chosen`) that ended answering.
    AnsweredRate,
}

impl Figure {
    /// Every figure, in column order.
    pub const ALL: [Figure; 8] = [
        Figure::Steps,
        Figure::PathM,
        Figure::Curvature,
        Figure::CoverageAuc,
        Figure::CoverageAtBudget,
        Figure::SwitchRate,
        Figure::OscillationRate,
        Figure::AnsweredRate,
    ];

    /// The per-episode figures whose paired differences are reported.
    pub const PAIRED: [Figure; 4] = [
        Figure::Steps,
        Figure::PathM,
        Figure::CoverageAuc,
        Figure::CoverageAtBudget,
    ];

    /// The column name in `results.csv`.
    pub fn name(self) -> &'static str {
        match self {
            Figure::Steps => "steps_mean",
            Figure::PathM => "path_m_mean",
            Figure::Curvature => "curvature_deg",
            Figure::CoverageAuc => "coverage_auc",
            Figure::CoverageAtBudget => "coverage_at_budget",
            Figure::SwitchRate => "switch_rate",
            Figure::OscillationRate => "oscillation_rate",
            Figure::AnsweredRate => "answered_rate",
        }
    }

    /// The per-episode column name in `episodes.csv` (and the paired figure's name).
    pub fn episode_name(self) -> &'static str {
        match self {
            Figure::Steps => "steps",
            Figure::PathM => "path_m",
            Figure::AnsweredRate => "answered",
            other => other.name(),
        }
    }

    /// A short label for tables and plots.
    pub fn label(self) -> &'static str {
        match self {
            Figure::Steps => "steps",
            Figure::PathM => "path (m)",
            Figure::Curvature => "curvature (°) ↓",
            Figure::CoverageAuc => "coverage AUC ↑",
            Figure::CoverageAtBudget => "coverage at budget",
            Figure::SwitchRate => "switch",
            Figure::OscillationRate => "A → B → A",
            Figure::AnsweredRate => "answered",
        }
    }

    /// Whether the figure is in the run's coverage unit.
    pub fn is_coverage(self) -> bool {
        matches!(self, Figure::CoverageAuc | Figure::CoverageAtBudget)
    }

    fn index(self) -> usize {
        self as usize
    }
}

/// One episode in its run: its figures and, in the run's coverage unit at the budget, its
/// coverage AUC and coverage at the budget.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeRow {
    /// The episode's own figures.
    pub figures: EpisodeFigures,
    /// (1/B) Σ c(t) in the run's unit.
    pub coverage_auc: f64,
    /// c(B−1) in the run's unit.
    pub coverage_at_budget: f64,
    parts: [(f64, f64); 8],
}

impl EpisodeRow {
    fn new(figures: EpisodeFigures, unit: CoverageUnit, budget: usize) -> Self {
        let scale = match (unit, figures.scene_area_m2) {
            (CoverageUnit::Fraction, Some(a)) => 1.0 / a,
            _ => 1.0,
        };
        let at = |t: usize| match figures.coverage_m2.get(t).or(figures.coverage_m2.last()) {
            Some(c) => c * scale,
            None => 0.0,
        };
        let coverage_auc = (0..budget).map(at).sum::<f64>() / budget as f64;
        let coverage_at_budget = at(budget - 1);
        let one = |x: Option<f64>| x.map_or((0.0, 0.0), |v| (v, 1.0));
        let mut parts = [(0.0, 0.0); 8];
        parts[Figure::Steps.index()] = (figures.steps as f64, 1.0);
        parts[Figure::PathM.index()] = one(figures.path_m);
        parts[Figure::Curvature.index()] = (figures.angle_sum, figures.angles as f64);
        parts[Figure::CoverageAuc.index()] = (coverage_auc, 1.0);
        parts[Figure::CoverageAtBudget.index()] = (coverage_at_budget, 1.0);
        parts[Figure::SwitchRate.index()] = (figures.switches as f64, figures.pairs as f64);
        parts[Figure::OscillationRate.index()] =
            (figures.oscillations as f64, figures.triples as f64);
        parts[Figure::AnsweredRate.index()] =
            one(figures.answered.map(|a| if a { 1.0 } else { 0.0 }));
        EpisodeRow {
            figures,
            coverage_auc,
            coverage_at_budget,
            parts,
        }
    }

    /// The (numerator, denominator) this episode adds to a run figure: a run's figure over a
    /// set of episodes is Σ numerators / Σ denominators.
    pub fn part(&self, f: Figure) -> (f64, f64) {
        self.parts[f.index()]
    }

    /// The episode's own value of a figure (its `episodes.csv` cell).
    pub fn value(&self, f: Figure) -> Option<f64> {
        let (num, den) = self.part(f);
        (den > 0.0).then(|| num / den)
    }

    /// The episode's coverage c(t) in the run's unit, t < `budget` (its last value carried
    /// forward).
    pub fn coverage_at(&self, t: usize, unit: CoverageUnit) -> f64 {
        let scale = match (unit, self.figures.scene_area_m2) {
            (CoverageUnit::Fraction, Some(a)) => 1.0 / a,
            _ => 1.0,
        };
        self.figures
            .coverage_m2
            .get(t)
            .or(self.figures.coverage_m2.last())
            .map_or(0.0, |c| c * scale)
    }
}

/// A figure with its 95 % percentile bootstrap interval.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Estimate {
    /// The figure over the episodes (`None`: no denominator).
    pub value: Option<f64>,
    /// The interval (`None` when the value is).
    pub interval: Option<(f64, f64)>,
}

/// One row of `results.csv`: a run's figures over one category's episodes.
#[derive(Debug, Clone, PartialEq)]
pub struct CategoryRow {
    /// `all` or the category.
    pub category: String,
    /// Episodes in it.
    pub episodes: usize,
    /// One per [`Figure::ALL`].
    pub figures: [Estimate; 8],
}

impl CategoryRow {
    /// One figure's estimate.
    pub fn get(&self, f: Figure) -> Estimate {
        self.figures[f.index()]
    }
}

/// Why a run's path figures are empty.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PathGap {
    /// No step of any episode logs `agent`.
    NoAgent,
    /// The agent moved, but no step logs `occupancy`: a cell has no size in metres.
    NoResolution,
    /// No episode has two successive non-zero moves: there is no turning angle.
    NoTurn,
}

impl PathGap {
    /// A sentence for the report.
    pub fn sentence(self) -> &'static str {
        match self {
            PathGap::NoAgent => {
                "no step of any episode logs `agent`, so the run has no path: path length and curvature are empty"
            }
            PathGap::NoResolution => {
                "its moves have no length in metres (no step of those episodes logs `occupancy`, whose `resolution_m` sizes a cell): path length is empty"
            }
            PathGap::NoTurn => {
                "no episode has two successive non-zero moves of the agent, so there is no turning angle: curvature is empty"
            }
        }
    }

    /// A short name for `summary.json`.
    pub fn as_str(self) -> &'static str {
        match self {
            PathGap::NoAgent => "no_agent",
            PathGap::NoResolution => "no_resolution",
            PathGap::NoTurn => "no_turn",
        }
    }
}

/// One compared run.
#[derive(Debug, Clone, PartialEq)]
pub struct RunResult {
    /// Its name.
    pub name: String,
    /// Its coverage unit.
    pub unit: CoverageUnit,
    /// Its episodes, in the order given.
    pub episodes: Vec<EpisodeRow>,
    /// `all` first, then each category of its episodes (sorted).
    pub rows: Vec<CategoryRow>,
    /// The mean coverage c(t) over its episodes, t = 0 … B−1, in its unit.
    pub mean_curve: Vec<f64>,
    /// Why path figures are empty, if they are.
    pub gaps: Vec<PathGap>,
}

/// A paired difference (run − baseline) of one per-episode figure over the shared episodes.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PairedFigure {
    /// Mean difference over the shared episodes where both values are defined.
    pub mean: Option<f64>,
    /// Its 95 % percentile bootstrap interval.
    pub interval: Option<(f64, f64)>,
    /// Shared episodes where both values are defined.
    pub n: usize,
    /// The two runs' coverage units differ: no coverage difference is taken.
    pub units_differ: bool,
}

/// A run against the baseline (the first run).
#[derive(Debug, Clone, PartialEq)]
pub struct Paired {
    /// The run.
    pub run: String,
    /// The baseline.
    pub baseline: String,
    /// Episodes both have.
    pub episodes: usize,
    /// One per [`Figure::PAIRED`].
    pub figures: Vec<(Figure, PairedFigure)>,
}

/// What `compare-runs` computes.
#[derive(Debug, Clone, PartialEq)]
pub struct Comparison {
    /// The coverage budget B in steps.
    pub budget: usize,
    /// Whether B is the default (the largest step count of any episode).
    pub budget_default: bool,
    /// Bootstrap resamples.
    pub reps: u32,
    /// Seed of the resampling.
    pub seed: u64,
    /// The runs, in the order given (the first is the baseline).
    pub runs: Vec<RunResult>,
    /// Every run after the first against it.
    pub paired: Vec<Paired>,
}

/// Why runs cannot be compared.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CompareError(String);

impl fmt::Display for CompareError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for CompareError {}

/// The resampling stream of one run's category rows (or, `paired`, of its paired
/// differences): `SHA-256("ptp-compare-runs" ‖ tag ‖ seed ‖ run index ‖ category)`, so a row's
/// interval does not depend on the other runs or categories listed.
fn stream(seed: u64, tag: &str, run: usize, category: &str) -> ChaCha8Rng {
    let mut h = Sha256::new();
    h.update(b"ptp-compare-runs");
    h.update(tag.as_bytes());
    h.update(seed.to_le_bytes());
    h.update((run as u64).to_le_bytes());
    h.update(category.as_bytes());
    ChaCha8Rng::from_seed(h.finalize().into())
}

fn figure_of(num: &[f64; 8], den: &[f64; 8], f: Figure) -> Option<f64> {
    let i = f.index();
    (den[i] > 0.0).then(|| num[i] / den[i])
}

fn category_row(
    category: &str,
    episodes: &[&EpisodeRow],
    reps: u32,
    rng: &mut ChaCha8Rng,
) -> CategoryRow {
    let sums = |pick: &mut dyn FnMut() -> usize, n: usize| {
        let (mut num, mut den) = ([0.0; 8], [0.0; 8]);
        for _ in 0..n {
            let e = episodes[pick()];
            for f in Figure::ALL {
                let (a, b) = e.part(f);
                num[f.index()] += a;
                den[f.index()] += b;
            }
        }
        (num, den)
    };
    let n = episodes.len();
    let mut k = 0;
    let (num, den) = sums(
        &mut || {
            k += 1;
            k - 1
        },
        n,
    );
    let mut resampled: Vec<Vec<f64>> = (0..8).map(|_| Vec::with_capacity(reps as usize)).collect();
    for _ in 0..reps {
        let (rn, rd) = sums(&mut || rng.random_range(0..n as u64) as usize, n);
        for f in Figure::ALL {
            if let Some(v) = figure_of(&rn, &rd, f) {
                resampled[f.index()].push(v);
            }
        }
    }
    let mut figures = [Estimate::default(); 8];
    for f in Figure::ALL {
        let value = figure_of(&num, &den, f);
        figures[f.index()] = Estimate {
            value,
            interval: value
                .and(Spread::of(&resampled[f.index()]))
                .map(|s| (s.lo, s.hi)),
        };
    }
    CategoryRow {
        category: category.to_string(),
        episodes: n,
        figures,
    }
}

fn run_result(
    index: usize,
    name: String,
    episodes: Vec<EpisodeFigures>,
    budget: usize,
    reps: u32,
    seed: u64,
) -> RunResult {
    let unit = if episodes.iter().all(|e| e.scene_area_m2.is_some()) {
        CoverageUnit::Fraction
    } else {
        CoverageUnit::SquareMetres
    };
    let episodes: Vec<EpisodeRow> = episodes
        .into_iter()
        .map(|e| EpisodeRow::new(e, unit, budget))
        .collect();
    let mut groups: BTreeMap<&str, Vec<&EpisodeRow>> = BTreeMap::new();
    for e in &episodes {
        groups.entry(&e.figures.category).or_default().push(e);
    }
    let all: Vec<&EpisodeRow> = episodes.iter().collect();
    // `all` first, then the categories in name order. Each row resamples from its own stream,
    // so the rows are computed in parallel with the same bytes as one after the other.
    let parts: Vec<(&str, &[&EpisodeRow])> = std::iter::once((ALL, &all[..]))
        .chain(groups.iter().map(|(c, eps)| (*c, &eps[..])))
        .collect();
    let rows: Vec<CategoryRow> = parts
        .par_iter()
        .with_max_len(1)
        .map(|&(c, eps)| category_row(c, eps, reps, &mut stream(seed, "row", index, c)))
        .collect();
    let mean_curve: Vec<f64> = (0..budget)
        .map(|t| {
            episodes.iter().map(|e| e.coverage_at(t, unit)).sum::<f64>() / episodes.len() as f64
        })
        .collect();
    let overall = &rows[0];
    let mut gaps = Vec::new();
    if episodes.iter().all(|e| e.figures.agent_steps == 0) {
        gaps.push(PathGap::NoAgent);
    } else {
        if overall.get(Figure::PathM).value.is_none() {
            gaps.push(PathGap::NoResolution);
        }
        if overall.get(Figure::Curvature).value.is_none() {
            gaps.push(PathGap::NoTurn);
        }
    }
    RunResult {
        name,
        unit,
        episodes,
        rows,
        mean_curve,
        gaps,
    }
}

fn paired(index: usize, base: &RunResult, run: &RunResult, reps: u32, seed: u64) -> Paired {
    let by_id: BTreeMap<&str, &EpisodeRow> = base
        .episodes
        .iter()
        .map(|e| (e.figures.episode_id.as_str(), e))
        .collect();
    let mut shared: Vec<(&EpisodeRow, &EpisodeRow)> = run
        .episodes
        .iter()
        .filter_map(|e| by_id.get(e.figures.episode_id.as_str()).map(|b| (*b, e)))
        .collect();
    shared.sort_by(|a, b| a.0.figures.episode_id.cmp(&b.0.figures.episode_id));
    let units_differ = base.unit != run.unit;
    let diffs: Vec<Vec<Option<f64>>> = Figure::PAIRED
        .iter()
        .map(|f| {
            shared
                .iter()
                .map(|(b, r)| {
                    if f.is_coverage() && units_differ {
                        return None;
                    }
                    Some(r.value(*f)? - b.value(*f)?)
                })
                .collect()
        })
        .collect();
    let mean_of = |d: &[Option<f64>], pick: &mut dyn FnMut() -> usize| {
        let (mut s, mut n) = (0.0, 0usize);
        for _ in 0..d.len() {
            if let Some(x) = d[pick()] {
                s += x;
                n += 1;
            }
        }
        (n > 0).then(|| s / n as f64)
    };
    let m = shared.len();
    let mut rng = stream(seed, "paired", index, "");
    let mut resampled: Vec<Vec<f64>> = vec![Vec::with_capacity(reps as usize); diffs.len()];
    if m > 0 {
        for _ in 0..reps {
            let draw: Vec<usize> = (0..m)
                .map(|_| rng.random_range(0..m as u64) as usize)
                .collect();
            for (d, out) in diffs.iter().zip(&mut resampled) {
                let mut k = 0;
                if let Some(v) = mean_of(d, &mut || {
                    k += 1;
                    draw[k - 1]
                }) {
                    out.push(v);
                }
            }
        }
    }
    let figures = Figure::PAIRED
        .iter()
        .zip(&diffs)
        .zip(&resampled)
        .map(|((f, d), r)| {
            let mut k = 0;
            let mean = mean_of(d, &mut || {
                k += 1;
                k - 1
            });
            (
                *f,
                PairedFigure {
                    mean,
                    interval: mean.and(Spread::of(r)).map(|s| (s.lo, s.hi)),
                    n: d.iter().flatten().count(),
                    units_differ: f.is_coverage() && units_differ,
                },
            )
        })
        .collect();
    Paired {
        run: run.name.clone(),
        baseline: base.name.clone(),
        episodes: m,
        figures,
    }
}

/// Compares runs: `runs` are `(name, episodes)` in the order given (the first is the
/// baseline); `budget` is B (`None`: the largest step count of any episode of any run).
///
/// ```
/// use ptp_calib::calib::closed_loop::{compare, episode_figures, Choice, Figure, Seen, StepObs};
/// let walk = |cells: &[[i64; 2]]| -> Vec<StepObs> {
///     cells.iter().map(|c| StepObs { agent: Some(*c),
///         seen: Some(Seen { resolution_m: 1.0, known_cells: 10 }),
///         choice: Choice::NotLogged, keys: vec![], images: vec![] }).collect()
/// };
/// let zigzag = episode_figures("e1", None, None, &walk(&[[0, 0], [0, 1], [0, 0]]));
/// let straight = episode_figures("e1", None, None, &walk(&[[0, 0], [0, 1], [0, 2]]));
/// let c = compare(vec![("vlm".into(), vec![zigzag]), ("ptp".into(), vec![straight])],
///                 None, 100, 0).unwrap();
/// assert_eq!(c.runs[0].rows[0].get(Figure::Curvature).value, Some(180.0));
/// assert_eq!(c.runs[1].rows[0].get(Figure::Curvature).value, Some(0.0));
/// assert_eq!(c.paired[0].figures[1].1.mean, Some(0.0)); // path: 2 m each
/// ```
pub fn compare(
    runs: Vec<(String, Vec<EpisodeFigures>)>,
    budget: Option<usize>,
    reps: u32,
    seed: u64,
) -> Result<Comparison, CompareError> {
    if runs.is_empty() {
        return Err(CompareError("give at least one run folder".into()));
    }
    if !(1..=MAX_REPS).contains(&reps) {
        return Err(CompareError(format!(
            "--reps must be between 1 and {MAX_REPS}, got {reps}"
        )));
    }
    for (i, (name, eps)) in runs.iter().enumerate() {
        if runs[..i].iter().any(|(n, _)| n == name) {
            return Err(CompareError(format!(
                "two runs are named {name:?}; name them apart with --names"
            )));
        }
        if eps.is_empty() {
            return Err(CompareError(format!("run {name:?} has no episode")));
        }
    }
    let longest = runs
        .iter()
        .flat_map(|(_, eps)| eps.iter().map(|e| e.steps))
        .max()
        .unwrap_or(1)
        .max(1);
    let budget_default = budget.is_none();
    let budget = budget.unwrap_or(longest);
    if !(1..=MAX_BUDGET).contains(&budget) {
        return Err(CompareError(format!(
            "--budget must be between 1 and {MAX_BUDGET} steps, got {budget}"
        )));
    }
    // Every run and every pair resamples from streams of its own: computed in parallel, the
    // same bytes as in order.
    let runs: Vec<RunResult> = runs
        .into_par_iter()
        .with_max_len(1)
        .enumerate()
        .map(|(i, (name, eps))| run_result(i, name, eps, budget, reps, seed))
        .collect();
    let paired = (1..runs.len())
        .into_par_iter()
        .with_max_len(1)
        .map(|i| paired(i, &runs[0], &runs[i], reps, seed))
        .collect();
    Ok(Comparison {
        budget,
        budget_default,
        reps,
        seed,
        runs,
        paired,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn step(agent: Option<[i64; 2]>, seen: Option<(f64, u64)>, choice: Choice) -> StepObs {
        StepObs {
            agent,
            seen: seen.map(|(r, k)| Seen {
                resolution_m: r,
                known_cells: k,
            }),
            choice,
            keys: vec![Some("1".into()), Some("2".into())],
            images: vec![None, None],
        }
    }

    #[test]
    fn path_angles_and_zero_moves() {
        let s = [
            step(Some([0, 0]), Some((0.1, 100)), Choice::NotLogged),
            step(Some([0, 3]), Some((0.1, 100)), Choice::NotLogged),
            // zero move: dropped before angles
            step(Some([0, 3]), None, Choice::NotLogged),
            // a step without agent is left out of the path
            step(None, Some((0.2, 100)), Choice::NotLogged),
            // a move of 4 cells ending at a step of resolution 0.2 (its own)
            step(Some([4, 3]), Some((0.2, 100)), Choice::NotLogged),
            // straight back: 180°
            step(Some([0, 3]), None, Choice::NotLogged),
        ];
        let e = episode_figures("e", Some("kitchen"), None, &s);
        // 3 × 0.1 + 4 × 0.2 + 4 × 0.2 (the last step has no occupancy: the previous resolution)
        assert!((e.path_m.unwrap() - (0.3 + 0.8 + 0.8)).abs() < 1e-12);
        assert_eq!((e.angles, e.angle_sum), (2, 270.0));
        assert_eq!(e.agent_steps, 5);
        assert_eq!(e.category, "kitchen");
    }

    #[test]
    fn coverage_carries_forward_and_starts_at_zero() {
        let s = [
            step(None, None, Choice::NotLogged),
            step(None, Some((0.5, 4)), Choice::NotLogged),
            step(None, None, Choice::NotLogged),
        ];
        let e = episode_figures("e", None, None, &s);
        assert_eq!(e.coverage_m2, vec![0.0, 1.0, 1.0]);
        assert_eq!(e.path_m, None);
        assert_eq!(e.category, UNCATEGORIZED);
        let row = EpisodeRow::new(e, CoverageUnit::SquareMetres, 5);
        // 0, 1, 1, then carried: 1, 1 → 4/5
        assert_eq!(row.coverage_auc, 0.8);
        assert_eq!(row.coverage_at_budget, 1.0);
    }

    #[test]
    fn switches_and_oscillations_by_key() {
        let f = Choice::Frontier;
        // A(key 1) → B(key 2) → A(key 1): keys at the same positions every step.
        let s = [
            step(None, None, f(0)),
            step(None, None, f(1)),
            step(None, None, f(0)),
            step(None, None, f(0)),
            step(None, None, Choice::Null),
        ];
        let e = episode_figures("e", None, None, &s);
        assert_eq!((e.switches, e.pairs), (2, 3));
        assert_eq!((e.oscillations, e.triples), (1, 2));
        assert_eq!(e.answered, Some(true));
    }

    #[test]
    fn an_integer_key_is_not_the_text_of_its_digits() {
        // Step 1 keys its frontiers 1 and 2, step 2 "1" and "2": the first choice has no
        // match in the second step, so the pair of steps is not compared at all; with the same
        // keys it is, and choosing the first frontier both times is no switch.
        let mut second = step(None, None, Choice::Frontier(0));
        let mut first = second.clone();
        first.keys = vec![Some(FrontierKey::Int(1)), Some(FrontierKey::Int(2))];
        let e = episode_figures("e", None, None, &[first.clone(), second.clone()]);
        assert_eq!((e.switches, e.pairs), (0, 0));
        second.keys = first.keys.clone();
        let e = episode_figures("e", None, None, &[first, second]);
        assert_eq!((e.switches, e.pairs), (0, 1));
    }

    #[test]
    fn units_paired_and_undefined_figures() {
        let walk = |area: Option<f64>, n: usize| {
            let s: Vec<StepObs> = (0..n)
                .map(|i| step(Some([0, i as i64]), Some((1.0, 10)), Choice::NotLogged))
                .collect();
            episode_figures("e1", None, area, &s)
        };
        let c = compare(
            vec![
                ("a".into(), vec![walk(Some(20.0), 2)]),
                ("b".into(), vec![walk(None, 3)]),
            ],
            None,
            50,
            3,
        )
        .unwrap();
        assert_eq!(c.budget, 3);
        assert_eq!(c.runs[0].unit, CoverageUnit::Fraction);
        assert_eq!(c.runs[1].unit, CoverageUnit::SquareMetres);
        assert_eq!(c.runs[0].mean_curve, vec![0.5, 0.5, 0.5]);
        let all = &c.runs[0].rows[0];
        assert_eq!(all.get(Figure::SwitchRate), Estimate::default());
        assert_eq!(all.get(Figure::AnsweredRate).value, None);
        // One move: no turning angle; three cells in a line: 0°.
        assert_eq!(all.get(Figure::Curvature).value, None);
        assert_eq!(c.runs[1].rows[0].get(Figure::Curvature).value, Some(0.0));
        let p = &c.paired[0];
        assert_eq!(p.episodes, 1);
        assert_eq!(p.figures[0].1.mean, Some(1.0)); // one more step
        assert!(p.figures[2].1.units_differ && p.figures[2].1.mean.is_none());
        assert!(matches!(
            compare(vec![("a".into(), vec![walk(None, 1)])], Some(0), 10, 0),
            Err(CompareError(_))
        ));
    }

    #[test]
    fn no_agent_is_a_gap_not_an_error() {
        let s = [step(None, Some((0.1, 5)), Choice::NotLogged)];
        let c = compare(
            vec![("r".into(), vec![episode_figures("e", None, None, &s)])],
            None,
            10,
            0,
        )
        .unwrap();
        assert_eq!(c.runs[0].gaps, vec![PathGap::NoAgent]);
        assert_eq!(c.runs[0].rows[0].get(Figure::PathM).value, None);
    }

    #[test]
    fn intervals_are_seeded_and_cover_the_value() {
        let eps: Vec<EpisodeFigures> = (0..30)
            .map(|i| {
                let s: Vec<StepObs> = (0..(1 + i % 5))
                    .map(|t| step(Some([t as i64, 0]), Some((0.1, 10 + i)), Choice::NotLogged))
                    .collect();
                episode_figures(&format!("e{i}"), None, None, &s)
            })
            .collect();
        let a = compare(vec![("r".into(), eps.clone())], None, 200, 1).unwrap();
        let b = compare(vec![("r".into(), eps.clone())], None, 200, 1).unwrap();
        let c = compare(vec![("r".into(), eps)], None, 200, 2).unwrap();
        assert_eq!(a, b);
        let est = a.runs[0].rows[0].get(Figure::Steps);
        let (lo, hi) = est.interval.unwrap();
        assert!(
            lo < est.value.unwrap() && est.value.unwrap() < hi,
            "{est:?}"
        );
        assert_ne!(
            a.runs[0].rows[0].get(Figure::Steps).interval,
            c.runs[0].rows[0].get(Figure::Steps).interval
        );
    }
}
