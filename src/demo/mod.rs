//! The demo dataset: a realistic run folder with real OpenEQA questions
//! (the A-EQA subset, MIT, see `src/demo/openeqa/`) asked in procedurally generated houses.
//!
//! Each episode is a simulated exploration: the agent starts in a room that is not the one the
//! question is about and sees a little around it (line of sight through free cells); at each
//! step the frontiers are the clusters of seen free cells next to unseen ones; each gets a
//! snapshot of the room that lies beyond it; a simulated VLM gives every frontier a logit that
//! is higher when that room is the question's room, plus noise; the agent walks towards the
//! frontier its [`Planner`] picks on the step as logged — the VLM's favourite (the default),
//! Prune-Then-Plan's choice, or the closest frontier — and the map grows. A frontier that did
//! not move keeps its snapshot file, as in 3D-Mem, so the import's de-duplication is exercised.
//!
//! The same seed writes byte-identical files: one ChaCha stream per episode, no clocks, sorted
//! iteration only.

pub mod house;
pub mod labels;
pub mod snapshot;

use crate::atomic::AtomicDir;
use crate::calib::ecdf::Ecdf;
use crate::calib::grid::{CellKind, Grid};
use crate::calib::holm::{Alpha, OnEmpty};
use crate::calib::prune::{choose, prune_step};
use crate::calib::score::{Signal, step_scores};
use crate::images;
use crate::run_format::Key;
use crate::run_format::wire::{EpisodeFile, FrontierFile, OccupancyFile, RunFile, StepFile};
use anyhow::Context;
use house::{House, ROOM_TYPES, RoomType};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::Deserialize;
use std::collections::HashMap;
use std::path::Path;

/// The OpenEQA A-EQA questions shipped with the demo.
const QUESTIONS_JSON: &str = include_str!("openeqa/questions.json");
/// Per episode, the simulation's ground truth: the question's room and, per step, the room
/// beyond each frontier (in frontier order). Not part of the run format; `import` ignores it.
pub const TRUTH_FILE: &str = "demo_truth.json";
/// Metres per occupancy cell (3D-Mem's voxel size).
pub const RESOLUTION_M: f64 = 0.1;

/// One OpenEQA question.
#[derive(Debug, Clone, Deserialize)]
pub struct Question {
    /// OpenEQA's id, used as the episode id.
    pub question_id: String,
    /// The question.
    pub question: String,
    /// The reference answer.
    pub answer: String,
    /// One of the seven OpenEQA categories.
    pub category: String,
    /// `hm3d-v0/<scene>`.
    pub episode_history: String,
}

/// The shipped questions, in file order.
pub fn questions() -> Vec<Question> {
    serde_json::from_str(QUESTIONS_JSON).expect("the shipped question file is valid")
}

/// How the simulated agent picks the frontier it walks to, on the step exactly as it is logged
/// (its logits, the frontiers' cells, its occupancy grid and the agent's cell).
#[derive(Debug, Clone, Default)]
pub enum Planner {
    /// The simulated VLM's favourite: the highest logit (the first of equal ones).
    #[default]
    Vlm,
    /// Prune-Then-Plan: the core's `prune` at α with this ECDF (nothing rejected keeps every
    /// frontier), then the closest kept frontier.
    Ptp {
        /// The bad pool.
        ecdf: Ecdf,
        /// The family-wise level.
        alpha: Alpha,
        /// SHA-256 of the ECDF file, recorded in `run.json`'s notes.
        ecdf_sha256: String,
    },
    /// The closest frontier (every frontier kept; ties to the higher score, then the earlier).
    Closest,
}

impl Planner {
    /// `vlm`, `ptp` or `closest`.
    pub fn name(&self) -> &'static str {
        match self {
            Planner::Vlm => "vlm",
            Planner::Ptp { .. } => "ptp",
            Planner::Closest => "closest",
        }
    }

    /// The frontier (index) to walk to at a step: `best` is the VLM's favourite, `logits` and
    /// `cells` the frontiers' as logged, `grid` the step's occupancy grid, `agent` its cell.
    /// `None` when no frontier the planner keeps is reachable.
    fn pick(
        &self,
        best: usize,
        logits: &[f64],
        cells: &[(usize, usize)],
        grid: &Grid,
        agent: (usize, usize),
    ) -> anyhow::Result<Option<usize>> {
        if let Planner::Vlm = self {
            return Ok(Some(best));
        }
        // The distances `prune` computes for this step: the geodesic on the logged grid with
        // the boundary rule.
        let field = grid.geodesic_from(agent);
        let distances: Vec<Option<f64>> = cells
            .iter()
            .map(|c| field.as_ref().and_then(|f| f.frontier_distance_m(*c)))
            .collect();
        let signal = Signal::Logits(logits);
        Ok(match self {
            Planner::Vlm => Some(best),
            Planner::Closest => {
                let scores = step_scores(signal).map_err(|e| anyhow::anyhow!("{e}"))?;
                choose(&vec![true; logits.len()], &scores, &distances)
            }
            Planner::Ptp { ecdf, alpha, .. } => {
                prune_step(ecdf, signal, &distances, *alpha, OnEmpty::KeepAll)
                    .map_err(|e| anyhow::anyhow!("{e}"))?
                    .chosen
            }
        })
    }
}

/// What to generate.
#[derive(Debug, Clone)]
pub struct DemoOptions {
    /// Episodes.
    pub episodes: u32,
    /// Seed.
    pub seed: u64,
    /// Steps per episode (fewer when the house is explored earlier).
    pub steps: u32,
    /// Frontiers per step at most.
    pub frontiers: u32,
    /// Snapshot size in pixels (width, height).
    pub snapshot: (u32, u32),
    /// How the agent picks where to go.
    pub planner: Planner,
}

impl Default for DemoOptions {
    fn default() -> Self {
        DemoOptions {
            episodes: 12,
            seed: 7,
            steps: 8,
            frontiers: 6,
            snapshot: (480, 360),
            planner: Planner::Vlm,
        }
    }
}

/// Writes the default demo (8 steps, up to 6 frontiers, 480 × 360 snapshots) to `out`, which
/// must not exist or be an empty folder.
pub fn write_demo(out: &Path, episodes: u32, seed: u64) -> anyhow::Result<()> {
    write_demo_with(
        out,
        &DemoOptions {
            episodes,
            seed,
            ..DemoOptions::default()
        },
    )
}

/// Writes a demo run folder with the given options; the folder appears whole or not at all.
pub fn write_demo_with(out: &Path, opts: &DemoOptions) -> anyhow::Result<()> {
    if opts.episodes == 0 {
        anyhow::bail!("--episodes must be at least 1");
    }
    if out.is_dir() {
        let empty = std::fs::read_dir(out)
            .with_context(|| format!("cannot read {}", out.display()))?
            .next()
            .is_none();
        if !empty {
            anyhow::bail!(
                "{}: exists and is not empty; choose a new folder",
                out.display()
            );
        }
        std::fs::remove_dir(out).with_context(|| format!("cannot replace {}", out.display()))?;
    }
    let dir = AtomicDir::create(out)?;
    let qs = questions();
    // The question order is a seeded shuffle; episode i asks question order[i % n].
    let mut master = ChaCha8Rng::seed_from_u64(opts.seed);
    let mut order: Vec<usize> = (0..qs.len()).collect();
    for i in (1..order.len()).rev() {
        let j = master.random_range(0..=i);
        order.swap(i, j);
    }
    let run = RunFile {
        format: crate::run_format::FORMAT_TAG.into(),
        version: crate::run_format::FORMAT_VERSION,
        source: Some("ptp-calib demo".into()),
        dataset: Some("OpenEQA A-EQA questions (MIT, Meta Platforms) in generated houses".into()),
        notes: Some(match &opts.planner {
            Planner::Vlm => format!(
                "ptp-calib demo --episodes {} --seed {}: synthetic houses, snapshots and VLM logits",
                opts.episodes, opts.seed
            ),
            Planner::Closest => format!(
                "ptp-calib demo --episodes {} --seed {} --planner closest: synthetic houses, snapshots and VLM logits; the agent walks to the closest frontier",
                opts.episodes, opts.seed
            ),
            Planner::Ptp {
                alpha, ecdf_sha256, ..
            } => format!(
                "ptp-calib demo --episodes {} --seed {} --planner ptp --alpha {} (ECDF sha256 {ecdf_sha256}): synthetic houses, snapshots and VLM logits; the agent walks to the closest frontier Prune-Then-Plan keeps",
                opts.episodes,
                opts.seed,
                alpha.get()
            ),
        }),
    };
    let mut run_json = serde_json::to_vec_pretty(&run)?;
    run_json.push(b'\n');
    std::fs::write(dir.join("run.json"), run_json)?;
    std::fs::create_dir(dir.join("episodes"))?;
    let root = dir.path().join("episodes");
    (0..opts.episodes)
        .into_par_iter()
        .try_for_each(|i| -> anyhow::Result<()> {
            let q = &qs[order[i as usize % qs.len()]];
            let round = i as usize / qs.len();
            let id = if round == 0 {
                q.question_id.clone()
            } else {
                format!("{}-{round}", q.question_id)
            };
            let mut rng = ChaCha8Rng::seed_from_u64(opts.seed);
            rng.set_stream(1 + i as u64);
            write_episode(&root.join(&id), &id, q, opts, &mut rng)
                .with_context(|| format!("cannot write demo episode {id}"))
        })?;
    dir.commit()?;
    Ok(())
}

/// Line of sight from `from`, marking every cell seen within `range` cells.
fn look(house: &House, known: &mut [bool], from: (usize, usize), range: f64) {
    let rays = 240;
    for k in 0..rays {
        let t = std::f64::consts::TAU * k as f64 / rays as f64;
        let (dr, dc) = (t.sin(), t.cos());
        let mut d = 0.0;
        while d <= range {
            let r = (from.0 as f64 + 0.5 + dr * d).floor();
            let c = (from.1 as f64 + 0.5 + dc * d).floor();
            if r < 0.0 || c < 0.0 || r >= house.rows as f64 || c >= house.cols as f64 {
                break;
            }
            let i = house.idx(r as usize, c as usize);
            known[i] = true;
            if !house.free[i] {
                break;
            }
            d += 0.5;
        }
    }
}

const NEIGH8: [(i64, i64); 8] = [
    (-1, 0),
    (1, 0),
    (0, -1),
    (0, 1),
    (-1, -1),
    (-1, 1),
    (1, -1),
    (1, 1),
];

/// The in-bounds 8-neighbours of cell `i` (row-major, `cols` wide) with, for a diagonal step,
/// the two side cells it passes between (for the no-corner-cutting rule).
fn neighbours8(
    rows: usize,
    cols: usize,
    i: usize,
) -> impl Iterator<Item = (usize, Option<[usize; 2]>)> {
    let (r, c) = ((i / cols) as i64, (i % cols) as i64);
    NEIGH8.into_iter().filter_map(move |(dr, dc)| {
        let (nr, nc) = (r + dr, c + dc);
        if nr < 0 || nc < 0 || nr >= rows as i64 || nc >= cols as i64 {
            return None;
        }
        let at = |r: i64, c: i64| r as usize * cols + c as usize;
        let sides = (dr != 0 && dc != 0).then(|| [at(r, nc), at(nr, c)]);
        Some((at(nr, nc), sides))
    })
}

/// Shortest 8-connected path (no corner cutting) over seen free cells; `None` if unreachable.
fn path_to(
    house: &House,
    known: &[bool],
    from: (usize, usize),
    to: (usize, usize),
) -> Option<Vec<(usize, usize)>> {
    let walk = |i: usize| known[i] && house.free[i];
    let n = house.rows * house.cols;
    let mut prev = vec![usize::MAX; n];
    let start = house.idx(from.0, from.1);
    let goal = house.idx(to.0, to.1);
    let mut queue = std::collections::VecDeque::from([start]);
    prev[start] = start;
    while let Some(i) = queue.pop_front() {
        if i == goal {
            break;
        }
        for (j, sides) in neighbours8(house.rows, house.cols, i) {
            if prev[j] != usize::MAX || !walk(j) {
                continue;
            }
            if sides.is_some_and(|[a, b]| !walk(a) || !walk(b)) {
                continue;
            }
            prev[j] = i;
            queue.push_back(j);
        }
    }
    if prev[goal] == usize::MAX {
        return None;
    }
    let mut path = vec![goal];
    let mut i = goal;
    while i != start {
        i = prev[i];
        path.push(i);
    }
    path.reverse();
    Some(
        path.into_iter()
            .map(|i| (i / house.cols, i % house.cols))
            .collect(),
    )
}

/// Stable frontier keys across the steps of an episode, as 3D-Mem's `frontier_id`: a frontier
/// keeps its key while its cluster overlaps the one of the step before; a new region gets a new
/// key.
#[derive(Default)]
struct FrontierKeys {
    /// The previous step's clusters (sorted cells) with their keys.
    previous: Vec<(i64, Vec<usize>)>,
    next: i64,
}

impl FrontierKeys {
    /// The keys of this step's clusters (in their order): the largest overlaps are matched
    /// first, each previous key at most once.
    fn assign(&mut self, clusters: &[Vec<usize>]) -> Vec<i64> {
        let mut pairs: Vec<(usize, usize, usize)> = Vec::new();
        for (n, cl) in clusters.iter().enumerate() {
            for (o, (_, cells)) in self.previous.iter().enumerate() {
                let shared = cl.iter().filter(|c| cells.binary_search(c).is_ok()).count();
                if shared > 0 {
                    pairs.push((shared, n, o));
                }
            }
        }
        pairs.sort_by(|a, b| b.0.cmp(&a.0).then(a.1.cmp(&b.1)).then(a.2.cmp(&b.2)));
        let mut keys: Vec<Option<i64>> = vec![None; clusters.len()];
        let mut taken = vec![false; self.previous.len()];
        for (_, n, o) in pairs {
            if keys[n].is_none() && !taken[o] {
                keys[n] = Some(self.previous[o].0);
                taken[o] = true;
            }
        }
        let keys: Vec<i64> = keys
            .into_iter()
            .map(|k| {
                k.unwrap_or_else(|| {
                    self.next += 1;
                    self.next
                })
            })
            .collect();
        self.previous = keys.iter().copied().zip(clusters.iter().cloned()).collect();
        keys
    }
}

/// A frontier of one step.
struct FrontierPick {
    cell: (usize, usize),
    beyond: RoomType,
}

/// Frontier clusters: seen free cells with an unseen 4-neighbour, grouped 8-connected, large
/// ones split until there are `k` (or no cluster can be split), the `k` largest kept.
fn frontiers(house: &House, known: &[bool], reach: &[bool], k: usize) -> Vec<Vec<usize>> {
    let (rows, cols) = (house.rows, house.cols);
    let is_f = |i: usize| {
        if !(known[i] && house.free[i] && reach[i]) {
            return false;
        }
        let (r, c) = (i / cols, i % cols);
        [(-1i64, 0i64), (1, 0), (0, -1), (0, 1)]
            .iter()
            .any(|(dr, dc)| {
                let (nr, nc) = (r as i64 + dr, c as i64 + dc);
                nr >= 0
                    && nc >= 0
                    && nr < rows as i64
                    && nc < cols as i64
                    && !known[nr as usize * cols + nc as usize]
            })
    };
    let mut seen = vec![false; rows * cols];
    let mut clusters: Vec<Vec<usize>> = Vec::new();
    for s in 0..rows * cols {
        if seen[s] || !is_f(s) {
            continue;
        }
        seen[s] = true;
        let mut stack = vec![s];
        let mut cl = Vec::new();
        while let Some(i) = stack.pop() {
            cl.push(i);
            for (j, _) in neighbours8(rows, cols, i) {
                if !seen[j] && is_f(j) {
                    seen[j] = true;
                    stack.push(j);
                }
            }
        }
        cl.sort_unstable();
        if cl.len() >= 2 {
            clusters.push(cl);
        }
    }
    // Split the largest cluster along its longer axis until there are k.
    while clusters.len() < k {
        let (li, _) = match clusters
            .iter()
            .enumerate()
            .max_by_key(|(i, c)| (c.len(), usize::MAX - i))
        {
            Some(x) => x,
            None => break,
        };
        if clusters[li].len() < 4 {
            break;
        }
        let cl = clusters.swap_remove(li);
        let rs: Vec<usize> = cl.iter().map(|i| i / cols).collect();
        let cs: Vec<usize> = cl.iter().map(|i| i % cols).collect();
        let span_r = rs.iter().max().unwrap() - rs.iter().min().unwrap();
        let span_c = cs.iter().max().unwrap() - cs.iter().min().unwrap();
        let mut keyed: Vec<(usize, usize)> = cl
            .iter()
            .map(|&i| (if span_r >= span_c { i / cols } else { i % cols }, i))
            .collect();
        keyed.sort_unstable();
        let half = keyed.len() / 2;
        let mut a: Vec<usize> = keyed[..half].iter().map(|x| x.1).collect();
        let mut b: Vec<usize> = keyed[half..].iter().map(|x| x.1).collect();
        a.sort_unstable();
        b.sort_unstable();
        clusters.push(a);
        clusters.push(b);
    }
    clusters.sort_by(|a, b| b.len().cmp(&a.len()).then(a[0].cmp(&b[0])));
    clusters.truncate(k);
    // Present them in a stable spatial order (by their first cell), as a logger would list them.
    clusters.sort_by_key(|c| c[0]);
    clusters
}

/// The cell of a cluster closest to its centroid.
fn representative(cols: usize, cl: &[usize]) -> (usize, usize) {
    let n = cl.len() as f64;
    let mr = cl.iter().map(|i| (i / cols) as f64).sum::<f64>() / n;
    let mc = cl.iter().map(|i| (i % cols) as f64).sum::<f64>() / n;
    let best = cl
        .iter()
        .min_by(|a, b| {
            let da = ((*a / cols) as f64 - mr).powi(2) + ((*a % cols) as f64 - mc).powi(2);
            let db = ((*b / cols) as f64 - mr).powi(2) + ((*b % cols) as f64 - mc).powi(2);
            da.total_cmp(&db).then(a.cmp(b))
        })
        .expect("clusters are not empty");
    (best / cols, best % cols)
}

/// The room type that lies beyond a frontier: the most common room among the unseen free
/// cells near it (ties to the lower room index), else the frontier's own room.
fn beyond(house: &House, known: &[bool], cell: (usize, usize)) -> RoomType {
    let mut counts: HashMap<usize, usize> = HashMap::new();
    let rad = 10i64;
    for dr in -rad..=rad {
        for dc in -rad..=rad {
            let (r, c) = (cell.0 as i64 + dr, cell.1 as i64 + dc);
            if r < 0 || c < 0 || r >= house.rows as i64 || c >= house.cols as i64 {
                continue;
            }
            let i = house.idx(r as usize, c as usize);
            if !known[i] && house.free[i] {
                *counts.entry(house.room[i]).or_default() += 1;
            }
        }
    }
    let own = house.room[house.idx(cell.0, cell.1)];
    let best = counts
        .into_iter()
        .max_by(|a, b| a.1.cmp(&b.1).then(b.0.cmp(&a.0)))
        .map(|x| x.0)
        .unwrap_or(own);
    house.rooms[best].kind
}

/// A standard normal deviate (Box–Muller).
fn normal(rng: &mut ChaCha8Rng) -> f64 {
    let u1: f64 = rng.random_range(f64::EPSILON..1.0);
    let u2: f64 = rng.random();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

fn write_png(path: &Path, img: &image::RgbImage) -> anyhow::Result<()> {
    std::fs::write(path, images::png_rgb(img))
        .with_context(|| format!("cannot write {}", path.display()))
}

fn write_episode(
    dir: &Path,
    id: &str,
    q: &Question,
    opts: &DemoOptions,
    rng: &mut ChaCha8Rng,
) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir.join("maps"))?;
    std::fs::create_dir_all(dir.join("frontier"))?;
    // The room the question is about; questions naming no room get a random one.
    let target = RoomType::for_question(&q.question)
        .unwrap_or_else(|| ROOM_TYPES[rng.random_range(0..ROOM_TYPES.len())]);
    let house = House::generate(rng, Some(target));
    // Start in a room that is not the target (the hallway if need be).
    let starts: Vec<usize> = (0..house.rooms.len())
        .filter(|&k| {
            house.rooms[k].kind != target
                && house
                    .room
                    .iter()
                    .zip(&house.free)
                    .any(|(r, f)| *f && *r == k)
        })
        .collect();
    let start_room = if starts.is_empty() {
        0
    } else {
        starts[rng.random_range(0..starts.len())]
    };
    let mut agent = house.random_cell_in(rng, start_room);
    let mut known = vec![false; house.rows * house.cols];
    look(&house, &mut known, agent, 16.0);
    let mut trajectory: Vec<(usize, usize)> = Vec::new();
    // Snapshot files by (cell, room beyond): an unchanged frontier keeps its image.
    let mut snapshots: HashMap<((usize, usize), RoomType), String> = HashMap::new();
    let letters: Vec<String> = (0..opts.frontiers.max(1))
        .map(|k| {
            if k < 26 {
                ((b'A' + k as u8) as char).to_string()
            } else {
                format!("F{k}")
            }
        })
        .collect();
    let mut steps = Vec::new();
    let mut truth_steps = Vec::new();
    let mut keys = FrontierKeys::default();
    for t in 0..opts.steps {
        // Cells reachable by the agent over seen free cells.
        let mut reach = vec![false; known.len()];
        {
            let s = house.idx(agent.0, agent.1);
            reach[s] = true;
            let mut stack = vec![s];
            while let Some(i) = stack.pop() {
                for (j, _) in neighbours8(house.rows, house.cols, i) {
                    if !reach[j] && known[j] && house.free[j] {
                        reach[j] = true;
                        stack.push(j);
                    }
                }
            }
        }
        let clusters = frontiers(&house, &known, &reach, opts.frontiers as usize);
        if clusters.is_empty() {
            break;
        }
        let step_keys = keys.assign(&clusters);
        let picks: Vec<FrontierPick> = clusters
            .iter()
            .map(|cl| {
                let cell = representative(house.cols, cl);
                FrontierPick {
                    cell,
                    beyond: beyond(&house, &known, cell),
                }
            })
            .collect();
        // The simulated VLM: favours the question's room, mildly prefers near frontiers, noisy.
        let mut files = Vec::new();
        let mut best = (f64::NEG_INFINITY, 0usize);
        for (k, p) in picks.iter().enumerate() {
            let dist = path_to(&house, &known, agent, p.cell)
                .map(|v| v.len())
                .unwrap_or(200) as f64;
            let hit = if p.beyond == target { 2.4 } else { 0.0 };
            let z = 9.0 + hit - 0.02 * dist + 1.1 * normal(rng);
            let z = (z * 1e4).round() / 1e4;
            if z > best.0 {
                best = (z, k);
            }
            let image = match snapshots.get(&(p.cell, p.beyond)) {
                Some(f) => f.clone(),
                None => {
                    let f = format!("frontier/{t}_{k}.png");
                    let img = snapshot::draw(p.beyond, opts.snapshot.0, opts.snapshot.1, rng);
                    write_png(&dir.join(&f), &img)?;
                    snapshots.insert((p.cell, p.beyond), f.clone());
                    f
                }
            };
            files.push(FrontierFile {
                id: letters[k].clone(),
                image,
                cell: Some([p.cell.0, p.cell.1]),
                logit: Some(z),
                confidence: None,
                distance_m: None,
                score: None,
                key: Some(Key::Int(step_keys[k])),
            });
        }
        truth_steps.push(serde_json::json!({
            "step": t,
            "beyond": picks.iter().map(|p| p.beyond.name()).collect::<Vec<_>>(),
        }));
        // The occupancy grid as seen now.
        let cells: Vec<CellKind> = (0..known.len())
            .map(|i| match (known[i], house.free[i]) {
                (false, _) => CellKind::Unknown,
                (true, true) => CellKind::Free,
                (true, false) => CellKind::Occupied,
            })
            .collect();
        let grid = Grid::new(house.rows, house.cols, cells, RESOLUTION_M).expect("valid grid");
        let map = format!("maps/{t}.png");
        std::fs::write(dir.join(&map), images::grid_to_png(&grid))?;
        let logits: Vec<f64> = files.iter().filter_map(|f| f.logit).collect();
        let cells: Vec<(usize, usize)> = picks.iter().map(|p| p.cell).collect();
        let choice = opts.planner.pick(best.1, &logits, &cells, &grid, agent)?;
        steps.push(StepFile {
            step: t,
            agent: Some([agent.0, agent.1]),
            trajectory: (!trajectory.is_empty())
                .then(|| trajectory.iter().map(|&(r, c)| [r, c]).collect()),
            occupancy: Some(OccupancyFile {
                image: Some(map),
                rows: None,
                resolution_m: RESOLUTION_M,
            }),
            map_image: None,
            frontiers: files,
            // The agent walks towards the planner's choice (below); null: nothing it keeps is
            // reachable, and the agent stops.
            chosen: Some(choice.map(|k| letters[k].clone())),
        });
        let Some(choice) = choice else {
            break;
        };
        // Walk towards the planner's choice, up to 14 cells, looking around on the way.
        let goal = picks[choice].cell;
        let Some(path) = path_to(&house, &known, agent, goal) else {
            break;
        };
        trajectory.push(agent);
        for (n, &c) in path.iter().enumerate().skip(1).take(14) {
            if n % 4 == 0 {
                look(&house, &mut known, c, 16.0);
            }
            agent = c;
        }
        look(&house, &mut known, agent, 16.0);
    }
    if steps.is_empty() {
        anyhow::bail!("the generated house had no frontier to explore");
    }
    let scene = q
        .episode_history
        .rsplit('/')
        .next()
        .unwrap_or(&q.episode_history)
        .to_string();
    let ep = EpisodeFile {
        episode_id: id.to_string(),
        scene_id: Some(scene),
        question: q.question.clone(),
        answer: Some(q.answer.clone()),
        category: Some(q.category.clone()),
        scene_area_m2: None,
        steps,
    };
    let mut json = serde_json::to_vec_pretty(&ep)?;
    json.push(b'\n');
    std::fs::write(dir.join("episode.json"), json)?;
    // Ground truth of the simulation, for tests and for judging labels; import ignores it.
    let truth = serde_json::json!({"target_room": target.name(), "steps": truth_steps});
    let mut json = serde_json::to_vec_pretty(&truth)?;
    json.push(b'\n');
    std::fs::write(dir.join(TRUTH_FILE), json)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shipped_questions_cover_all_categories() {
        let qs = questions();
        assert_eq!(qs.len(), 184);
        let mut cats: Vec<&str> = qs.iter().map(|q| q.category.as_str()).collect();
        cats.sort();
        cats.dedup();
        assert_eq!(cats.len(), 7);
    }

    #[test]
    fn frontier_keys_follow_overlapping_clusters() {
        let mut k = FrontierKeys::default();
        assert_eq!(k.assign(&[vec![1, 2, 3], vec![10, 11]]), [1, 2]);
        // The first region moved a little, the second is gone, a third appears.
        assert_eq!(k.assign(&[vec![3, 4, 5], vec![20, 21]]), [1, 3]);
        // Two clusters overlap key 1: the larger overlap keeps it, the other is new; key 3's
        // region was explored.
        assert_eq!(k.assign(&[vec![5], vec![3, 4]]), [4, 1]);
    }

    #[test]
    fn frontiers_lie_on_the_seen_free_unknown_boundary() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let house = House::generate(&mut rng, Some(RoomType::Kitchen));
        let start = house.random_cell_in(&mut rng, 0);
        let mut known = vec![false; house.rows * house.cols];
        look(&house, &mut known, start, 16.0);
        let reach: Vec<bool> = known
            .iter()
            .zip(&house.free)
            .map(|(k, f)| *k && *f)
            .collect();
        let cl = frontiers(&house, &known, &reach, 6);
        assert!(!cl.is_empty());
        for c in &cl {
            let (r, col) = representative(house.cols, c);
            let i = house.idx(r, col);
            assert!(known[i] && house.free[i]);
            let touches_unknown =
                [(-1i64, 0i64), (1, 0), (0, -1), (0, 1)]
                    .iter()
                    .any(|(dr, dc)| {
                        let (nr, nc) = (r as i64 + dr, col as i64 + dc);
                        !known[nr as usize * house.cols + nc as usize]
                    });
            assert!(
                touches_unknown,
                "representative {r},{col} is inside the seen area"
            );
        }
    }
}
