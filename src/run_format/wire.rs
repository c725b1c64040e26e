//! Serde types of the run folder's files, for writers (the demo generator, tests). Readers use
//! [`super::parse_episode`], which validates and reports every problem.

use serde::{Deserialize, Serialize};

/// `run.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunFile {
    /// Always `ptp-run`.
    pub format: String,
    /// Always 1.
    pub version: u64,
    /// Who logged the run.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub source: Option<String>,
    /// The dataset.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub dataset: Option<String>,
    /// Free text.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub notes: Option<String>,
}

/// `episodes/<id>/episode.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeFile {
    /// Equal to the folder name.
    pub episode_id: String,
    /// The scene.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub scene_id: Option<String>,
    /// The question.
    pub question: String,
    /// The reference answer (never shown to annotators).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub answer: Option<String>,
    /// The category.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub category: Option<String>,
    /// The scene's floor area in m² (> 0), the denominator of coverage as a fraction.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub scene_area_m2: Option<f64>,
    /// The steps.
    pub steps: Vec<StepFile>,
}

/// One step.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StepFile {
    /// Step number.
    pub step: u32,
    /// Agent cell `[row, col]`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub agent: Option<[usize; 2]>,
    /// Past agent cells.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub trajectory: Option<Vec<[usize; 2]>>,
    /// Occupancy grid.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub occupancy: Option<OccupancyFile>,
    /// The logger's rendered map.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub map_image: Option<String>,
    /// Frontiers.
    pub frontiers: Vec<FrontierFile>,
    /// The `id` of the frontier the agent went to: absent (`None`), `null` (`Some(None)`: a
    /// memory snapshot, or it stopped), or an id.
    #[serde(
        default,
        skip_serializing_if = "Option::is_none",
        deserialize_with = "logged_option"
    )]
    pub chosen: Option<Option<String>>,
}

/// `Some(value)` for a field that is present, `null` included (serde's default maps `null` to
/// `None`, which would lose "logged as null").
fn logged_option<'de, D, T>(d: D) -> Result<Option<Option<T>>, D::Error>
where
    D: serde::Deserializer<'de>,
    T: Deserialize<'de>,
{
    Option::<T>::deserialize(d).map(Some)
}

/// Occupancy in one of the two forms.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct OccupancyFile {
    /// PNG path.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub image: Option<String>,
    /// Text rows.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rows: Option<Vec<String>>,
    /// Metres per cell.
    pub resolution_m: f64,
}

/// One frontier.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FrontierFile {
    /// Letter shown to the VLM.
    pub id: String,
    /// Snapshot path.
    pub image: String,
    /// Cell `[row, col]`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cell: Option<[usize; 2]>,
    /// Next-token logit.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub logit: Option<f64>,
    /// Confidence.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub confidence: Option<f64>,
    /// Logged geodesic distance.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub distance_m: Option<f64>,
    /// Logged step score.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub score: Option<f64>,
    /// The frontier's name across the steps of its episode.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub key: Option<super::Key>,
}
