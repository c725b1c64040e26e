//! Simulated annotators for a demo run (`demo-labels`), so the method's loop closes without a
//! person: the demo's ground truth (each episode's `demo_truth.json`: the question's room and
//! the room beyond each frontier) says which frontiers are bad, and each simulated annotator
//! reports it with a share of their labels inverted.
//!
//! - **Truly bad**: the room beyond the frontier is not the question's room, and the frontier
//!   is not the only way on (its step has another frontier: a step's only frontier is where
//!   the agent must go, whatever lies beyond it).
//! - **Noise**: annotator a (in the order given) inverts exactly `round(X_a · n)` of their n
//!   labels (half away from zero), drawn uniformly without replacement from their own ChaCha8
//!   stream seeded with `SHA-256("ptp-demo-labels" ‖ seed ‖ a)`, independently of the others.
//!   X_a is one level for every annotator, or one level per annotator.
//!
//! The labels CSV has one row per annotator per frontier, episodes by id, steps in step order,
//! frontiers in their order, annotators in the order given: the same run, noise and seed write
//! the same bytes.

use crate::calib::eval::n_inverted;
use crate::ingest::walk::RunReader;
use crate::run_format::Problem;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Deserialize;
use sha2::{Digest, Sha256};

/// The default simulated annotators.
pub const ANNOTATORS: [&str; 2] = ["ana", "ben"];

/// One frontier of the run with its ground truth.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Truth {
    /// The episode.
    pub episode_id: String,
    /// The step number.
    pub step: u32,
    /// The frontier's id.
    pub frontier: String,
    /// Truly bad.
    pub bad: bool,
}

#[derive(Deserialize)]
struct TruthFile {
    target_room: String,
    steps: Vec<TruthStep>,
}

#[derive(Deserialize)]
struct TruthStep {
    step: u32,
    beyond: Vec<String>,
}

/// The ground truth of every frontier of a demo run folder, in CSV order. The run is read and
/// checked by the run reader; an episode without its `demo_truth.json`, or whose truth does not
/// match its steps and frontiers, is a problem naming the file.
pub fn truth(reader: &RunReader) -> anyhow::Result<Vec<Truth>> {
    let mut problems = Vec::new();
    let mut out = Vec::new();
    for folder in reader.episodes() {
        let ep = match reader.episode(folder) {
            Ok(ep) => ep,
            Err(p) => {
                problems.extend(p);
                continue;
            }
        };
        let file = format!("episodes/{folder}/{}", super::TRUTH_FILE);
        let bytes = match reader.episode_file(folder, super::TRUTH_FILE) {
            Ok(b) => b,
            Err(p) => {
                problems.push(Problem::at(
                    p.file,
                    "",
                    format!(
                        "{}; demo-labels reads the ground truth `ptp-calib demo` writes beside each episode",
                        p.message
                    ),
                ));
                continue;
            }
        };
        let t: TruthFile = match serde_json::from_slice(&bytes) {
            Ok(t) => t,
            Err(e) => {
                problems.push(Problem::at(
                    file,
                    "",
                    format!("is not the demo's ground truth: {e}"),
                ));
                continue;
            }
        };
        let mut steps: Vec<&crate::run_format::Step> = ep.steps.iter().collect();
        steps.sort_by_key(|s| s.step);
        for st in steps {
            let Some((ti, ts)) = t.steps.iter().enumerate().find(|(_, s)| s.step == st.step) else {
                problems.push(Problem::at(
                    file.clone(),
                    "steps",
                    format!("has no entry for step {}", st.step),
                ));
                continue;
            };
            if ts.beyond.len() != st.frontiers.len() {
                problems.push(Problem::at(
                    file.clone(),
                    format!("steps[{ti}].beyond"),
                    format!(
                        "names {} rooms for the {} frontiers of step {}",
                        ts.beyond.len(),
                        st.frontiers.len(),
                        st.step
                    ),
                ));
                continue;
            }
            let only = st.frontiers.len() == 1;
            for (f, room) in st.frontiers.iter().zip(&ts.beyond) {
                out.push(Truth {
                    episode_id: ep.episode_id.clone(),
                    step: st.step,
                    frontier: f.id.clone(),
                    bad: *room != t.target_room && !only,
                });
            }
        }
    }
    if !problems.is_empty() {
        return Err(reader.refuse(problems).into());
    }
    Ok(out)
}

/// The scores (s < 1) of a demo run's truly bad frontiers: the pool two annotators who never
/// err would give `export` (the argmax frontiers, s = 1, are left out as the method says).
pub fn truth_scores(reader: &RunReader) -> anyhow::Result<Vec<f64>> {
    let truth = truth(reader)?;
    let mut t = truth.iter();
    let mut scores = Vec::new();
    for folder in reader.episodes() {
        let ep = reader.episode(folder).map_err(|p| reader.refuse(p))?;
        let mut steps: Vec<&crate::run_format::Step> = ep.steps.iter().collect();
        steps.sort_by_key(|s| s.step);
        for st in steps {
            for f in &st.frontiers {
                let tr = t
                    .next()
                    .ok_or_else(|| anyhow::anyhow!("the ground truth and the run disagree"))?;
                if tr.bad && f.score < 1.0 {
                    scores.push(f.score);
                }
            }
        }
    }
    Ok(scores)
}

/// The stream of annotator `a`'s inversions.
fn stream(seed: u64, a: usize) -> ChaCha8Rng {
    let mut h = Sha256::new();
    h.update(b"ptp-demo-labels");
    h.update(seed.to_le_bytes());
    h.update((a as u64).to_le_bytes());
    ChaCha8Rng::from_seed(h.finalize().into())
}

/// Which of `n` labels annotator `a` inverts at noise `noise`: `round(noise · n)` distinct
/// indices (partial Fisher–Yates on their own stream), as flags.
///
/// ```
/// use ptp_calib::demo::labels::inverted;
/// let f = inverted(1000, 0.1, 7, 0);
/// assert_eq!(f.iter().filter(|x| **x).count(), 100);
/// assert_eq!(f, inverted(1000, 0.1, 7, 0));
/// assert_ne!(f, inverted(1000, 0.1, 7, 1)); // the other annotator errs elsewhere
/// assert!(inverted(5, 0.0, 7, 0).iter().all(|x| !x));
/// ```
pub fn inverted(n: usize, noise: f64, seed: u64, a: usize) -> Vec<bool> {
    let m = n_inverted(noise, n);
    let mut rng = stream(seed, a);
    let mut idx: Vec<usize> = (0..n).collect();
    let mut flips = vec![false; n];
    for i in 0..m {
        let j = rng.random_range(i as u64..n as u64) as usize;
        idx.swap(i, j);
        flips[idx[i]] = true;
    }
    flips
}

/// The labels CSV of `annotators` for `truth`; `noise` holds one level in [0, 1] for every
/// annotator, or one per annotator.
pub fn labels_csv(
    truth: &[Truth],
    annotators: &[String],
    noise: &[f64],
    seed: u64,
) -> anyhow::Result<Vec<u8>> {
    anyhow::ensure!(
        noise.len() == 1 || noise.len() == annotators.len(),
        "--noise gives {} levels for {} annotators; give one for all, or one each",
        noise.len(),
        annotators.len()
    );
    for x in noise {
        anyhow::ensure!(
            x.is_finite() && (0.0..=1.0).contains(x),
            "--noise must be in [0, 1], got {x}"
        );
    }
    let flips: Vec<Vec<bool>> = (0..annotators.len())
        .map(|a| inverted(truth.len(), noise[a.min(noise.len() - 1)], seed, a))
        .collect();
    let mut w = csv::Writer::from_writer(Vec::new());
    w.write_record(crate::store::labels_csv::HEADER)?;
    for (i, t) in truth.iter().enumerate() {
        for (a, name) in annotators.iter().enumerate() {
            let bad = t.bad != flips[a][i];
            w.write_record([
                crate::csv_cell::text(&t.episode_id).as_ref(),
                &t.step.to_string(),
                crate::csv_cell::text(&t.frontier).as_ref(),
                crate::csv_cell::text(name).as_ref(),
                if bad { "bad" } else { "not_bad" },
            ])?;
        }
    }
    Ok(w.into_inner()?)
}
