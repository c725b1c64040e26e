//! The run folder (docs: run folder format): serde types for writing it, and a validating reader
//! that reports every problem with the file and the JSON path it sits at.
//!
//! Reading is done on a `serde_json::Value` rather than through `#[derive(Deserialize)]` so that
//! one pass can collect *all* problems of an episode (serde stops at the first), and so that the
//! `NaN` / `Infinity` tokens Python's `json` module writes can be named as "must be finite"
//! instead of surfacing as a syntax error.
//!
//! ```
//! use ptp_calib::run_format::parse_episode;
//! let text = r#"{"episode_id": "e1", "question": "Where is the sink?",
//!   "steps": [{"step": 0, "frontiers": [{"id": "A", "image": "a.png", "logit": NaN},
//!                                       {"id": "A", "image": "b.png"}]}]}"#;
//! let problems = parse_episode("e1", text).unwrap_err();
//! let texts: Vec<String> = problems.iter().map(|p| p.to_string()).collect();
//! assert_eq!(texts, [
//!     "episodes/e1/episode.json: steps[0].frontiers[0].logit: must be a finite number, got NaN",
//!     "episodes/e1/episode.json: steps[0].frontiers[1].id: \"A\" is used twice in this step",
//!     "episodes/e1/episode.json: steps[0].frontiers[1]: needs exactly one of logit, confidence (has neither)",
//! ]);
//! ```

mod json;
pub mod limits;
mod read;
pub mod wire;

pub use read::{parse_episode, parse_run_json};

use std::fmt;

/// Version of the run format this build reads and writes.
pub const FORMAT_VERSION: u64 = 1;
/// The `format` tag of `run.json`.
pub const FORMAT_TAG: &str = "ptp-run";
/// Tolerance of a logged `score` against the recomputed step score.
pub const SCORE_TOLERANCE: f64 = 1e-6;

/// One problem found in a run folder: the file (relative to the run folder), the JSON path
/// inside it (empty for file-level problems) and what is wrong.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Problem {
    /// File relative to the run folder, with `/` separators (`episodes/X/episode.json`).
    pub file: String,
    /// JSON path inside the file (`steps[3].frontiers[1].logit`), empty when none applies.
    pub path: String,
    /// What is wrong, as a sentence fragment.
    pub message: String,
}

impl Problem {
    /// A problem at a JSON path of a file.
    pub fn at(
        file: impl Into<String>,
        path: impl Into<String>,
        message: impl Into<String>,
    ) -> Self {
        Problem {
            file: file.into(),
            path: path.into(),
            message: message.into(),
        }
    }
}

impl fmt::Display for Problem {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if self.path.is_empty() {
            write!(f, "{}: {}", self.file, self.message)
        } else {
            write!(f, "{}: {}: {}", self.file, self.path, self.message)
        }
    }
}

/// Every problem of a refused run. Its `Display` lists them all, one per line.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RunErrors {
    /// The problems, in file order.
    pub problems: Vec<Problem>,
}

impl fmt::Display for RunErrors {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let n = self.problems.len();
        write!(
            f,
            "the run was refused and nothing was imported: {n} problem{} found",
            if n == 1 { "" } else { "s" }
        )?;
        for p in &self.problems {
            write!(f, "\n  {p}")?;
        }
        Ok(())
    }
}

impl std::error::Error for RunErrors {}

/// `run.json`, validated.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct RunMeta {
    /// Who logged the run (e.g. `3d-mem`).
    pub source: Option<String>,
    /// The dataset the questions come from.
    pub dataset: Option<String>,
    /// Free text.
    pub notes: Option<String>,
}

/// A validated episode: JSON-level checks passed (types, ranges, uniqueness, scores). Images
/// are still paths; whether they exist and decode is checked by the importer.
#[derive(Debug, Clone, PartialEq)]
pub struct Episode {
    /// `episode.json` relative to the run folder, for error messages.
    pub file: String,
    /// The episode id (equal to its folder name).
    pub episode_id: String,
    /// The scene.
    pub scene_id: Option<String>,
    /// The question shown to annotators.
    pub question: String,
    /// The reference answer (never shown to annotators).
    pub answer: Option<String>,
    /// The question category.
    pub category: Option<String>,
    /// The scene's floor area in m² (> 0), when logged: coverage is then a fraction of it.
    pub scene_area_m2: Option<f64>,
    /// The steps, in file order.
    pub steps: Vec<Step>,
}

/// A validated step.
#[derive(Debug, Clone, PartialEq)]
pub struct Step {
    /// The step number (unique in the episode).
    pub step: u32,
    /// The agent's cell `(row, col)`.
    pub agent: Option<(usize, usize)>,
    /// Past agent cells, oldest first.
    pub trajectory: Vec<(usize, usize)>,
    /// The occupancy grid.
    pub occupancy: Option<Occupancy>,
    /// The logger's own rendered map.
    pub map_image: Option<ImageRef>,
    /// The candidate frontiers, in the logger's order.
    pub frontiers: Vec<Frontier>,
    /// The frontier the logged agent went to: `None` when the step does not say,
    /// `Some(None)` for a logged `null` (a memory snapshot, or it stopped), else the frontier's
    /// `id` (checked to be one of this step's). Never shown to annotators.
    pub chosen: Option<Option<String>>,
}

/// A step's occupancy grid, as logged.
#[derive(Debug, Clone, PartialEq)]
pub enum Occupancy {
    /// An 8-bit grey PNG (255 free, 0 occupied, 127 unknown).
    Image {
        /// The PNG.
        image: ImageRef,
        /// Metres per cell.
        resolution_m: f64,
    },
    /// Text rows, already parsed into a grid.
    Rows {
        /// The grid.
        grid: crate::calib::grid::Grid,
    },
}

/// An image path as written in `episode.json`, with the JSON path it was found at.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ImageRef {
    /// The path relative to the episode folder, as written (already checked to be relative and
    /// free of `..`).
    pub rel: String,
    /// Where it was written (`steps[0].frontiers[1].image`).
    pub json_path: ImageAt,
}

/// Where in `episode.json` an image path was written: the step (its index in the file) and the
/// field. Its `Display` is the JSON path.
///
/// ```
/// use ptp_calib::run_format::ImageAt;
/// assert_eq!(ImageAt::Frontier { step: 3, frontier: 1 }.to_string(), "steps[3].frontiers[1].image");
/// assert_eq!(ImageAt::Occupancy { step: 0 }.to_string(), "steps[0].occupancy.image");
/// assert_eq!(ImageAt::Map { step: 2 }.to_string(), "steps[2].map_image");
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ImageAt {
    /// A step's `map_image`.
    Map {
        /// The step's index in `steps`.
        step: usize,
    },
    /// A step's `occupancy.image`.
    Occupancy {
        /// The step's index in `steps`.
        step: usize,
    },
    /// A frontier's `image`.
    Frontier {
        /// The step's index in `steps`.
        step: usize,
        /// The frontier's index in the step's `frontiers`.
        frontier: usize,
    },
}

impl fmt::Display for ImageAt {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ImageAt::Map { step } => write!(f, "steps[{step}].map_image"),
            ImageAt::Occupancy { step } => write!(f, "steps[{step}].occupancy.image"),
            ImageAt::Frontier { step, frontier } => {
                write!(f, "steps[{step}].frontiers[{frontier}].image")
            }
        }
    }
}

/// The VLM's signal for a frontier, exactly as logged.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Signal {
    /// A next-token logit.
    Logit(f64),
    /// A confidence in (0, 1].
    Confidence(f64),
}

/// A validated frontier.
#[derive(Debug, Clone, PartialEq)]
pub struct Frontier {
    /// The letter shown to the VLM.
    pub id: String,
    /// The snapshot.
    pub image: ImageRef,
    /// Cell `(row, col)` on the occupancy grid.
    pub cell: Option<(usize, usize)>,
    /// Logit or confidence.
    pub signal: Signal,
    /// The recomputed step score (equal to a logged `score` within [`SCORE_TOLERANCE`]).
    pub score: f64,
    /// The logged geodesic distance, used as is.
    pub distance_m: Option<f64>,
    /// The logger's name for this frontier across the steps of its episode (unique in its
    /// step).
    pub key: Option<Key>,
}

/// A frontier's `key`: a string or an integer. The integer 7 and the string
/// `"7"` are different keys.
///
/// ```
/// use ptp_calib::run_format::Key;
/// assert_eq!(Key::Int(7).canonical_json(), "7");
/// assert_eq!(Key::Text("f7".into()).canonical_json(), "\"f7\"");
/// let k: Key = serde_json::from_str("\"f7\"").unwrap();
/// assert_eq!(k, Key::Text("f7".into()));
/// ```
#[derive(Debug, Clone, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(untagged)]
pub enum Key {
    /// An integer key (3D-Mem's `Frontier.frontier_id`).
    Int(i64),
    /// A string key.
    Text(String),
}

impl Key {
    /// The key as canonical JSON text (`7`, `"f7"`): how the store keeps it
    /// (`frontiers.key_json`).
    pub fn canonical_json(&self) -> String {
        serde_json::to_string(self).expect("a key serialises")
    }
}
