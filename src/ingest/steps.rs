//! Steps: from a validated episode and its images to the records the store writes (phase 2:
//! cells checked against the grid, content hashed), and for new episodes the work that needs
//! the grid itself (phase 5: geodesic distances and the annotators' map).

use super::decode::ImgDone;
use super::files::{Syncer, write_file};
use crate::calib::grid::Grid;
use crate::images::{self, ImageInfo, render};
use crate::run_format::{Episode, Frontier, Occupancy, Problem, Signal};
use crate::store::import::{DistanceSource, EpisodeRecord, FrontierRecord, StepRecord};
use std::path::{Path, PathBuf};

/// Where a step's occupancy grid comes from when it is needed again.
pub(super) enum GridSource {
    /// Logged as text rows (already parsed).
    Rows(Grid),
    /// Logged as a PNG: the file with these bytes, decoded at this resolution.
    Png {
        sha: String,
        resolution_m: f64,
        size: (usize, usize),
    },
}

impl GridSource {
    /// See [`estimate`].
    pub(super) fn estimate(&self) -> u64 {
        match self {
            GridSource::Rows(g) => estimate(g.rows(), g.cols()),
            GridSource::Png { size, .. } => estimate(size.0, size.1),
        }
    }
}

/// A validated episode with its images resolved: ready to compare and, if new, to finish.
pub(super) struct Checked {
    /// `episode.json` relative to the run folder.
    pub(super) file: String,
    /// The rows; distances computed and maps rendered only by [`finish_step`].
    pub(super) record: EpisodeRecord,
    /// See [`super::content`].
    pub(super) content_sha: String,
    /// Per step of `record`: its grid.
    pub(super) grids: Vec<Option<GridSource>>,
}

/// Per step, the job indices of its images.
#[derive(Default)]
pub(super) struct StepRefs {
    pub(super) occupancy: Option<usize>,
    pub(super) map: Option<usize>,
    pub(super) frontiers: Vec<Option<usize>>,
}

/// A step's cells: the agent's, the trajectory's and the frontiers'.
pub(super) type StepCells<'a> = (Option<(usize, usize)>, &'a [(usize, usize)], &'a [Frontier]);

/// Problems of the cells of step `si` of `file` (at JSON path `steps[si]`) that lie outside its
/// grid of `size` (rows, cols): the agent, the trajectory, the frontiers. A cell's path is
/// written only for a problem.
pub(super) fn check_cells(
    (agent, trajectory, frontiers): StepCells<'_>,
    size: (usize, usize),
    file: &str,
    si: usize,
    problems: &mut Vec<Problem>,
) {
    let mut check = |cell: (usize, usize), at: &dyn Fn() -> String| {
        if let Some(m) = outside(cell, size) {
            problems.push(Problem::at(file, at(), m));
        }
    };
    if let Some(a) = agent {
        check(a, &|| format!("steps[{si}].agent"));
    }
    for (k, c) in trajectory.iter().enumerate() {
        check(*c, &|| format!("steps[{si}].trajectory[{k}]"));
    }
    for (j, f) in frontiers.iter().enumerate() {
        if let Some(c) = f.cell {
            check(c, &|| format!("steps[{si}].frontiers[{j}].cell"));
        }
    }
}

fn outside(cell: (usize, usize), (rows, cols): (usize, usize)) -> Option<String> {
    (cell.0 >= rows || cell.1 >= cols).then(|| {
        format!(
            "[{}, {}] is outside the occupancy grid ({rows} rows × {cols} cols)",
            cell.0, cell.1
        )
    })
}

/// Builds the records of an episode whose images all passed; cells outside the grid are
/// problems.
pub(super) fn check_episode(
    ep: Episode,
    refs: &[StepRefs],
    results: &[Result<ImgDone, String>],
) -> Result<Checked, Vec<Problem>> {
    let mut problems = Vec::new();
    let sha_of = |j: Option<usize>| -> Option<String> {
        j.and_then(|j| results[j].as_ref().ok())
            .map(|d| d.sha.clone())
    };
    let mut order: Vec<usize> = (0..ep.steps.len()).collect();
    order.sort_by_key(|&i| ep.steps[i].step);
    let mut steps = Vec::with_capacity(order.len());
    let mut grids = Vec::with_capacity(order.len());
    let mut by_index: Vec<Option<_>> = ep.steps.into_iter().map(Some).collect();
    for &si in &order {
        let st = by_index[si].take().expect("each step once");
        let sr = &refs[si];
        let (grid, size, resolution, occ_sha) = match st.occupancy {
            None => (None, None, None, None),
            Some(Occupancy::Rows { grid }) => {
                let sha = super::sha256_hex(&images::grid_to_png(&grid));
                let (size, res) = ((grid.rows(), grid.cols()), grid.resolution_m());
                (
                    Some(GridSource::Rows(grid)),
                    Some(size),
                    Some(res),
                    Some(sha),
                )
            }
            Some(Occupancy::Image { resolution_m, .. }) => {
                let done = sr.occupancy.and_then(|j| results[j].as_ref().ok());
                let sha = done.map(|d| d.sha.clone());
                let size = done.and_then(|d| d.grid_size);
                let grid = sha.clone().zip(size).map(|(sha, size)| GridSource::Png {
                    sha,
                    resolution_m,
                    size,
                });
                (grid, size, Some(resolution_m), sha)
            }
        };
        if let Some(size) = size {
            let cells = (st.agent, st.trajectory.as_slice(), st.frontiers.as_slice());
            check_cells(cells, size, &ep.file, si, &mut problems);
        }
        let frontiers = st
            .frontiers
            .iter()
            .zip(&sr.frontiers)
            .map(|(f, j)| FrontierRecord {
                letter: f.id.clone(),
                image_sha256: sha_of(*j).unwrap_or_default(),
                cell: f.cell.map(|(r, c)| [r, c]),
                logit: match f.signal {
                    Signal::Logit(z) => Some(z),
                    Signal::Confidence(_) => None,
                },
                confidence: match f.signal {
                    Signal::Confidence(c) => Some(c),
                    Signal::Logit(_) => None,
                },
                score: f.score,
                distance_m: f.distance_m,
                distance_source: f.distance_m.map(|_| DistanceSource::Logged),
                key_json: f.key.as_ref().map(|k| k.canonical_json()),
            })
            .collect();
        steps.push(StepRecord {
            step: st.step,
            agent: st.agent.map(|(r, c)| [r, c]),
            trajectory: st.trajectory.iter().map(|&(r, c)| [r, c]).collect(),
            resolution_m: resolution,
            occupancy_sha256: occ_sha,
            map_sha256: None,
            logged_map_sha256: sha_of(sr.map),
            chosen: st.chosen,
            frontiers,
        });
        grids.push(grid);
    }
    if !problems.is_empty() {
        return Err(problems);
    }
    let record = EpisodeRecord {
        episode_id: ep.episode_id,
        scene_id: ep.scene_id,
        question: ep.question,
        answer: ep.answer,
        category: ep.category,
        steps,
    };
    Ok(Checked {
        file: ep.file,
        content_sha: super::content::content_sha(&record),
        record,
        grids,
    })
}

/// Fills in the computed distances of a step from its grid.
pub(super) fn compute_distances(step: &mut StepRecord, grid: &Grid) {
    let field = step.agent.and_then(|[r, c]| grid.geodesic_from((r, c)));
    for f in &mut step.frontiers {
        if f.distance_source == Some(DistanceSource::Logged) {
            continue;
        }
        if let (Some(cell), Some(field)) = (f.cell, &field) {
            // The core's rule, the same function `prune` uses (docs: the method).
            f.distance_m = field.frontier_distance_m((cell[0], cell[1]));
            f.distance_source = Some(DistanceSource::Computed);
        }
    }
}

/// The grid of a step: borrowed when logged as rows, decoded again from the stored or staged
/// bytes when logged as a PNG.
pub(super) fn load_grid<'a>(
    src: &'a GridSource,
    file_of: &dyn Fn(&str) -> PathBuf,
) -> anyhow::Result<std::borrow::Cow<'a, Grid>> {
    match src {
        GridSource::Rows(g) => Ok(std::borrow::Cow::Borrowed(g)),
        GridSource::Png {
            sha, resolution_m, ..
        } => {
            let path = file_of(sha);
            let bytes = std::fs::read(&path)
                .map_err(|e| anyhow::anyhow!("cannot read {}: {e}", path.display()))?;
            images::grid_from_png(&bytes, *resolution_m)
                .map(std::borrow::Cow::Owned)
                .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))
        }
    }
}

/// A generated image (rendered map, occupancy PNG of a `rows` grid) staged and queued for sync.
pub(super) struct Generated {
    pub(super) sha: String,
    pub(super) info: ImageInfo,
    pub(super) size: u64,
    pub(super) path: PathBuf,
}

/// Stages `bytes` as `staging/<name>`.
pub(super) fn stage(
    staging: &Path,
    name: &str,
    bytes: &[u8],
    info: ImageInfo,
    syncer: &Syncer,
) -> anyhow::Result<Generated> {
    let path = staging.join(name);
    write_file(&path, bytes)
        .map_err(|e| anyhow::anyhow!("cannot write {}: {e}", path.display()))?;
    syncer.push(path.clone());
    Ok(Generated {
        sha: super::sha256_hex(bytes),
        info,
        size: bytes.len() as u64,
        path,
    })
}

/// The memory a step's grid work needs at most: the grid and its distance field (about 32
/// bytes a cell), the map's pixels and their PNG.
pub(super) fn estimate(rows: usize, cols: usize) -> u64 {
    let cells = (rows * cols) as u64;
    let scale = (render::TARGET_PX / rows.max(cols).max(1)).clamp(1, 8) as u64;
    let map_px = (rows as u64 * scale + 256) * (cols as u64 * scale + 256);
    cells * 32 + map_px * 3 * 2
}

/// The map annotators see for a step, as PNG bytes.
pub(super) fn render_map(step: &StepRecord, grid: &Grid) -> (ImageInfo, Vec<u8>) {
    let fs: Vec<render::MapFrontier> = step
        .frontiers
        .iter()
        .map(|f| render::MapFrontier {
            id: &f.letter,
            cell: f.cell.map(|[r, c]| (r, c)),
        })
        .collect();
    let traj: Vec<(usize, usize)> = step.trajectory.iter().map(|&[r, c]| (r, c)).collect();
    let m = render::render_map(&render::MapInput {
        grid,
        agent: step.agent.map(|[r, c]| (r, c)),
        trajectory: &traj,
        frontiers: &fs,
    });
    let info = ImageInfo {
        mime: "image/png",
        width: m.image.width(),
        height: m.image.height(),
    };
    (info, images::png_rgb(&m.image))
}
