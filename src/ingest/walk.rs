//! Reading a run folder in place, without importing it (`compare-runs`, `demo-labels`): the
//! import's own reader and checks — `run.json`, the episode folders, every `episode.json`
//! ([`crate::run_format`]), image paths resolved inside the run folder, occupancy grids read
//! within their limits and decoded, cells checked against their grid — one episode at a time
//! and, within it, one step's grid at a time, so memory does not grow with the run.
//!
//! What differs from `import`: snapshots and logged maps are checked to exist inside the run
//! folder and to carry a PNG or JPEG header within the size limits, but their pixels are not
//! decoded (nothing here looks at them; `import` decodes every one).

use super::budget::{self, Budget};
use super::decode::{checked_head, read_bounded};
use super::files::resolve_path;
use super::folder;
use super::steps::check_cells;
use crate::calib::grid::Grid;
use crate::images;
use crate::run_format::limits::{MAX_EPISODE_JSON_BYTES, MAX_IMAGE_BYTES};
use crate::run_format::{Episode, ImageRef, Occupancy, Problem, RunMeta, Step};
use anyhow::Context;
use std::borrow::Cow;
use std::collections::{HashMap, HashSet};
use std::fmt;
use std::path::{Path, PathBuf};

/// Occupancy files larger than this have their header checked before they are read.
const HEADER_FIRST_BYTES: u64 = 1 << 20;

/// How many problems a refusal lists before summarising the rest.
const MAX_LISTED: usize = 50;

/// A run folder refused by the reader: every problem found.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Refused {
    /// The folder as given.
    pub run: PathBuf,
    /// The problems, by file.
    pub problems: Vec<Problem>,
}

impl fmt::Display for Refused {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let n = self.problems.len();
        write!(
            f,
            "{}: the run folder was refused: {n} problem{} found",
            self.run.display(),
            if n == 1 { "" } else { "s" }
        )?;
        for p in self.problems.iter().take(MAX_LISTED) {
            write!(f, "\n  {p}")?;
        }
        if n > MAX_LISTED {
            write!(f, "\n  ... and {} more", n - MAX_LISTED)?;
        }
        Ok(())
    }
}

impl std::error::Error for Refused {}

/// An open run folder: `run.json` read and checked, its episode folders listed.
pub struct RunReader {
    given: PathBuf,
    root: PathBuf,
    name: String,
    meta: RunMeta,
    folders: Vec<String>,
    budget: Budget,
}

/// One step as visited: the step, its grid (decoded, when it logs occupancy and the grid could
/// be read) and, when asked for, the SHA-256 of each frontier's image.
pub struct Visit<'a> {
    /// The step.
    pub step: &'a Step,
    /// Its occupancy grid.
    pub grid: Option<&'a Grid>,
    /// Per frontier, the SHA-256 of its image file (`None` when not asked for or unreadable).
    pub images: Vec<Option<String>>,
}

impl RunReader {
    /// Opens `run`: `run.json` and the list of episode folders, checked as `import` checks them.
    pub fn open(run: &Path) -> anyhow::Result<RunReader> {
        if !run.is_dir() {
            anyhow::bail!("{}: not a folder (expected a run folder)", run.display());
        }
        let root = std::fs::canonicalize(run)
            .with_context(|| format!("cannot open run folder {}", run.display()))?;
        let mut problems = Vec::new();
        let (meta, _) = folder::read_run_json(&root, &mut problems);
        let folders = folder::episode_folders(&root, &mut problems)?;
        if !problems.is_empty() {
            return Err(Refused {
                run: run.to_path_buf(),
                problems,
            }
            .into());
        }
        let name = root
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_else(|| "run".into());
        Ok(RunReader {
            given: run.to_path_buf(),
            root,
            name,
            meta,
            folders,
            budget: Budget::new(budget::IMPORT_BUDGET_BYTES),
        })
    }

    /// The folder's base name (what `import` calls the run).
    pub fn name(&self) -> &str {
        &self.name
    }

    /// The folder as given.
    pub fn path(&self) -> &Path {
        &self.given
    }

    /// `run.json`.
    pub fn meta(&self) -> &RunMeta {
        &self.meta
    }

    /// The episode folders, sorted by name.
    pub fn episodes(&self) -> &[String] {
        &self.folders
    }

    /// A refusal of this run with these problems.
    pub fn refuse(&self, problems: Vec<Problem>) -> Refused {
        Refused {
            run: self.given.clone(),
            problems,
        }
    }

    /// Reads and checks one `episode.json` (the JSON checks of the run format).
    pub fn episode(&self, folder: &str) -> Result<Episode, Vec<Problem>> {
        folder::read_episode(&self.root, folder, &self.budget)
    }

    /// The bytes of a JSON file `name` beside `episode.json` in an episode folder (e.g. the
    /// demo's ground truth), read as `episode.json` is: inside the run folder, within its size
    /// limit.
    pub fn episode_file(&self, folder: &str, name: &str) -> Result<Vec<u8>, Problem> {
        let dir = self.root.join("episodes").join(folder);
        folder::read_json_file(
            &self.root,
            &dir,
            name,
            MAX_EPISODE_JSON_BYTES,
            "a JSON file",
        )
        .map_err(|m| Problem::at(format!("episodes/{folder}/{name}"), "", m))
    }

    /// The file an image path of `ep` names, resolved inside the run folder as `import` does,
    /// with the file's size when it was read on the way; errors name the path as `import` does. A path of plain folders and a plain file in a plain episode folder is
    /// walked with one `lstat` per component (a step's grid is located at every step); anything
    /// else (a link, a missing file, `.` components) is resolved by `import`'s own rule.
    /// `dirs` remembers the folders already found plain.
    fn locate(
        &self,
        ep: &Episode,
        rel: &str,
        dirs: &mut HashSet<PathBuf>,
    ) -> Result<(PathBuf, Option<u64>), String> {
        let dir = self.root.join("episodes").join(&ep.episode_id);
        if let Some((p, size)) = self.plain_file(&dir, rel, dirs) {
            return Ok((p, Some(size)));
        }
        resolve_path(&self.root, &dir, rel)
            .map(|p| (p, None))
            .map_err(|m| format!("{rel:?} {m}"))
    }

    fn plain_file(
        &self,
        dir: &Path,
        rel: &str,
        dirs: &mut HashSet<PathBuf>,
    ) -> Option<(PathBuf, u64)> {
        let mut plain_dir = |p: &Path| {
            dirs.contains(p)
                || (std::fs::symlink_metadata(p).is_ok_and(|m| m.is_dir())
                    && dirs.insert(p.to_path_buf()))
        };
        let names: Vec<&str> = rel.split('/').collect();
        if names
            .iter()
            .any(|n| n.is_empty() || *n == "." || *n == "..")
        {
            return None;
        }
        if !plain_dir(&self.root.join("episodes")) || !plain_dir(dir) {
            return None;
        }
        let mut p = dir.to_path_buf();
        for (i, n) in names.iter().enumerate() {
            p.push(n);
            if i + 1 == names.len() {
                let m = std::fs::symlink_metadata(&p).ok()?;
                return m.is_file().then_some((p, m.len()));
            }
            if !plain_dir(&p) {
                return None;
            }
        }
        None
    }

    /// Visits the steps of `ep` in step order, one grid in memory at a time, checking each
    /// step's files and cells as `import` does; `hashes` asks for the frontiers' image hashes.
    /// Every step is visited, problems or not; all problems are returned at the end.
    pub fn visit(
        &self,
        ep: &Episode,
        hashes: bool,
        mut f: impl FnMut(Visit<'_>),
    ) -> Result<(), Vec<Problem>> {
        let mut problems = Vec::new();
        let mut order: Vec<usize> = (0..ep.steps.len()).collect();
        order.sort_by_key(|&i| ep.steps[i].step);
        // A snapshot file reused by later steps is checked (and hashed) once.
        let mut seen: HashMap<String, Result<Option<String>, String>> = HashMap::new();
        let mut dirs = HashSet::new();
        for si in order {
            let st = &ep.steps[si];
            let path = format!("steps[{si}]");
            let grid: Option<Cow<'_, Grid>> = match &st.occupancy {
                None => None,
                Some(Occupancy::Rows { grid }) => Some(Cow::Borrowed(grid)),
                Some(Occupancy::Image {
                    image,
                    resolution_m,
                }) => match self.read_grid(ep, image, *resolution_m, &mut dirs) {
                    Ok(g) => Some(Cow::Owned(g)),
                    Err(p) => {
                        problems.push(p);
                        None
                    }
                },
            };
            if let Some(g) = &grid {
                let cells = (st.agent, st.trajectory.as_slice(), st.frontiers.as_slice());
                check_cells(cells, (g.rows(), g.cols()), &ep.file, &path, &mut problems);
            }
            let mut check_image = |r: &ImageRef, hash: bool| -> Option<String> {
                let known = seen.get(r.rel.as_str());
                let result = match known {
                    Some(Ok(Some(sha))) => Ok(Some(sha.clone())),
                    Some(Ok(None)) if !hash => Ok(None),
                    Some(Err(m)) => Err(m.clone()),
                    _ => self.check_image(ep, r, hash, &mut dirs),
                };
                if known.is_none() || matches!(known, Some(Ok(None)) if hash) {
                    seen.insert(r.rel.clone(), result.clone());
                }
                match result {
                    Ok(sha) => sha,
                    Err(m) => {
                        problems.push(Problem::at(ep.file.clone(), r.json_path.clone(), m));
                        None
                    }
                }
            };
            if let Some(m) = &st.map_image {
                check_image(m, false);
            }
            let images: Vec<Option<String>> = st
                .frontiers
                .iter()
                .map(|fr| check_image(&fr.image, hashes))
                .collect();
            f(Visit {
                step: st,
                grid: grid.as_deref(),
                images,
            });
        }
        if problems.is_empty() {
            Ok(())
        } else {
            Err(problems)
        }
    }

    /// An occupancy PNG: resolved, read within the limits, decoded and checked as a grid. A
    /// large file's header is checked before it is read; a small one is read once and its
    /// header checked from the bytes (a grid is read at every step: two opens fewer).
    fn read_grid(
        &self,
        ep: &Episode,
        r: &ImageRef,
        resolution_m: f64,
        dirs: &mut HashSet<PathBuf>,
    ) -> Result<Grid, Problem> {
        let (file, size) = self
            .locate(ep, &r.rel, dirs)
            .map_err(|m| Problem::at(ep.file.clone(), r.json_path.clone(), m))?;
        let problem = |m: String| {
            Problem::at(
                ep.file.clone(),
                r.json_path.clone(),
                format!("{:?}: {m}", r.rel),
            )
        };
        if size.is_none_or(|n| n > HEADER_FIRST_BYTES) {
            checked_head(&file, true).map_err(problem)?;
        }
        let bytes = read_bounded(&file, MAX_IMAGE_BYTES, "an image file").map_err(problem)?;
        // The decoded pixels and the grid's cells; `grid_from_png` refuses an oversized grid
        // from its header before decoding.
        let cells = images::grid_size(&bytes).map_or(0, |(r, c)| r as u64 * c as u64);
        let _lease = self.budget.take(bytes.len() as u64 + cells * 2);
        images::grid_from_png(&bytes, resolution_m).map_err(problem)
    }

    /// A snapshot or map file: inside the run folder, within the size limits, a PNG or JPEG
    /// header; with `hash`, the SHA-256 of its bytes. Errors are worded as `import` words them.
    fn check_image(
        &self,
        ep: &Episode,
        r: &ImageRef,
        hash: bool,
        dirs: &mut HashSet<PathBuf>,
    ) -> Result<Option<String>, String> {
        let (file, _) = self.locate(ep, &r.rel, dirs)?;
        check_file(&file, hash).map_err(|m| format!("{:?}: {m}", r.rel))
    }
}

/// A resolved snapshot or map file checked (see [`RunReader::check_image`]); errors complete a
/// sentence whose subject is the file.
fn check_file(file: &Path, hash: bool) -> Result<Option<String>, String> {
    checked_head(file, false)?;
    if !hash {
        return Ok(None);
    }
    let bytes = read_bounded(file, MAX_IMAGE_BYTES, "an image file")?;
    Ok(Some(super::sha256_hex(&bytes)))
}
