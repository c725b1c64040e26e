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
use super::decode::{checked_head, checked_opened_head, read_bounded};
use super::files::resolve_path;
use super::folder;
use super::steps::check_cells;
use crate::calib::grid::Grid;
use crate::images;
use crate::run_format::limits::{MAX_EPISODE_JSON_BYTES, MAX_IMAGE_BYTES};
use crate::run_format::{Episode, ImageRef, Occupancy, Problem, RunMeta, Step};
use anyhow::Context;
use std::collections::{HashMap, HashSet};
use std::fmt;
use std::io::{Read, Seek};
use std::path::{Path, PathBuf};

/// Occupancy files larger than this have their header checked before they are read.
const HEADER_FIRST_BYTES: u64 = 1 << 20;

/// What one episode's visit has learnt of its folders.
#[derive(Default)]
struct Folders {
    /// Folders found plain (not links).
    plain: HashSet<PathBuf>,
    /// Per folder of an image path (the path up to its last `/`, empty for the episode folder
    /// itself): that folder opened, when every folder on the way is plain.
    #[cfg(unix)]
    opened: HashMap<String, Option<std::fs::File>>,
}

/// An image path split into its folder (empty for none) and its file name, when the file name
/// is plain and the path does not start with `/`.
fn split_rel(rel: &str) -> Option<(&str, &str)> {
    let (folder, name) = match rel.rsplit_once('/') {
        Some(("", _)) => return None,
        Some(split) => split,
        None => ("", rel),
    };
    plain_name(name).then_some((folder, name))
}

/// A name in an image path that is walked as it is: not empty, `.` or `..`.
fn plain_name(n: &str) -> bool {
    !n.is_empty() && n != "." && n != ".."
}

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

/// One step as visited: the step, what its grid holds (when it logs occupancy and the grid could
/// be read) and, when asked for, the SHA-256 of each frontier's image.
pub struct Visit<'a> {
    /// The step.
    pub step: &'a Step,
    /// Its occupancy grid's size, resolution and known cells.
    pub grid: Option<GridFacts>,
    /// Per frontier, the SHA-256 of its image file (`None` when not asked for or unreadable).
    pub images: Vec<Option<String>>,
}

/// What a visited step's occupancy grid holds: every pixel was decoded and checked, every cell
/// of the step checked against its size; the grid itself is not kept.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GridFacts {
    /// Rows.
    pub rows: usize,
    /// Columns.
    pub cols: usize,
    /// Metres per cell.
    pub resolution_m: f64,
    /// Cells that are not unknown (free or occupied).
    pub known_cells: u64,
}

impl GridFacts {
    fn of(grid: &Grid) -> GridFacts {
        GridFacts {
            rows: grid.rows(),
            cols: grid.cols(),
            resolution_m: grid.resolution_m(),
            known_cells: grid.known_cells(),
        }
    }
}

/// Buffers a visit reuses from step to step: an occupancy file's bytes and its decoding's.
#[derive(Default)]
struct Buffers {
    file: Vec<u8>,
    grid: images::GridScratch,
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

    /// The file an image path names (`rel`, in the episode folder `dir`), resolved inside the
    /// run folder as `import` does, with the file's size when it was read on the way; errors
    /// name the path as `import` does. A path of plain folders and a plain file in a plain
    /// episode folder is walked with one `lstat` per component (a step's grid is located at every step); anything
    /// else (a link, a missing file, `.` components) is resolved by `import`'s own rule.
    /// `dirs` remembers the folders already found plain.
    fn locate(
        &self,
        dir: &Path,
        rel: &str,
        dirs: &mut Folders,
    ) -> Result<(PathBuf, Option<u64>), String> {
        if let Some((p, size)) = self.plain_file(dir, rel, dirs) {
            return Ok((p, Some(size)));
        }
        resolve_path(&self.root, dir, rel)
            .map(|p| (p, None))
            .map_err(|m| format!("{rel:?} {m}"))
    }

    /// The episode folder of `ep`.
    fn episode_dir(&self, ep: &Episode) -> PathBuf {
        self.root.join("episodes").join(&ep.episode_id)
    }

    fn plain_file(
        &self,
        dir: &Path,
        rel: &str,
        dirs: &mut Folders,
    ) -> Option<(PathBuf, u64)> {
        let p = self.plain_path(dir, rel, dirs)?;
        let m = std::fs::symlink_metadata(&p).ok()?;
        m.is_file().then_some((p, m.len()))
    }

    /// The file `rel` of `dir` opened as a plain file (see [`RunReader::locate`]): the folder
    /// it is in is opened once per episode, when every folder on the way is plain, and the file
    /// is opened relative to it (no walk of the whole path per file); the open follows no link
    /// in the last component (`O_NOFOLLOW`; the folders before it were found plain and the
    /// folder itself is opened with `O_NOFOLLOW` too), does not wait on a FIFO (`O_NONBLOCK`),
    /// and the handle is checked to be a regular file. `None` sends the caller to
    /// [`RunReader::locate`].
    #[cfg(unix)]
    fn open_plain(
        &self,
        dir: &Path,
        rel: &str,
        dirs: &mut Folders,
    ) -> Option<(std::fs::File, u64)> {
        use std::os::fd::{AsRawFd, FromRawFd};
        use std::os::unix::fs::OpenOptionsExt;
        let (folder, name) = split_rel(rel)?;
        if !dirs.opened.contains_key(folder) {
            let opened = self.plain_folder(dir, folder, dirs).and_then(|p| {
                std::fs::OpenOptions::new()
                    .read(true)
                    .custom_flags(libc::O_DIRECTORY | libc::O_NOFOLLOW)
                    .open(p)
                    .ok()
            });
            dirs.opened.insert(folder.to_string(), opened);
        }
        let parent = dirs.opened.get(folder)?.as_ref()?;
        // The name with its terminating NUL, on the stack (a name is at most 255 bytes).
        let mut c_name = [0u8; 256];
        c_name.get_mut(..name.len())?.copy_from_slice(name.as_bytes());
        let c_name = std::ffi::CStr::from_bytes_until_nul(&c_name).ok()?;
        if c_name.to_bytes().len() != name.len() {
            return None; // a NUL inside the name
        }
        // SAFETY: `parent` is an open folder for the whole call and `c_name` a NUL-terminated
        // string; the descriptor returned, if any, is owned by nothing else.
        let fd = unsafe {
            libc::openat(
                parent.as_raw_fd(),
                c_name.as_ptr(),
                libc::O_RDONLY | libc::O_NOFOLLOW | libc::O_NONBLOCK | libc::O_CLOEXEC,
            )
        };
        if fd < 0 {
            return None;
        }
        // SAFETY: `fd` was just opened and is owned by this `File` alone.
        let file = unsafe { std::fs::File::from_raw_fd(fd) };
        let m = file.metadata().ok()?;
        m.is_file().then_some((file, m.len()))
    }

    #[cfg(not(unix))]
    fn open_plain(
        &self,
        _dir: &Path,
        _rel: &str,
        _dirs: &mut Folders,
    ) -> Option<(std::fs::File, u64)> {
        None
    }

    /// The path of `rel` in `dir` when its names are plain (no `.`, `..` or empty one) and every
    /// folder on the way, `dir` and `episodes/` included, is a plain folder (not a link).
    fn plain_path(&self, dir: &Path, rel: &str, dirs: &mut Folders) -> Option<PathBuf> {
        let (folder, name) = split_rel(rel)?;
        Some(self.plain_folder(dir, folder, dirs)?.join(name))
    }

    /// The folder `folder` (names joined by `/`; empty for `dir` itself) of `dir` when its names
    /// are plain and it and every folder on the way, `dir` and `episodes/` included, is a plain
    /// folder (not a link).
    fn plain_folder(&self, dir: &Path, folder: &str, dirs: &mut Folders) -> Option<PathBuf> {
        let mut plain_dir = |p: &Path| {
            dirs.plain.contains(p)
                || (std::fs::symlink_metadata(p).is_ok_and(|m| m.is_dir())
                    && dirs.plain.insert(p.to_path_buf()))
        };
        let names: Vec<&str> = if folder.is_empty() {
            Vec::new()
        } else {
            folder.split('/').collect()
        };
        if !names.iter().all(|n| plain_name(n)) {
            return None;
        }
        if !plain_dir(&self.root.join("episodes")) || !plain_dir(dir) {
            return None;
        }
        let mut p = dir.to_path_buf();
        for n in names {
            p.push(n);
            if !plain_dir(&p) {
                return None;
            }
        }
        Some(p)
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
        let mut dirs = Folders::default();
        let dir = self.episode_dir(ep);
        let mut buffers = Buffers::default();
        for si in order {
            let st = &ep.steps[si];
            let grid = match &st.occupancy {
                None => None,
                Some(Occupancy::Rows { grid }) => Some(GridFacts::of(grid)),
                Some(Occupancy::Image {
                    image,
                    resolution_m,
                }) => match self.read_grid(ep, &dir, image, *resolution_m, &mut dirs, &mut buffers)
                {
                    Ok(g) => Some(g),
                    Err(p) => {
                        problems.push(p);
                        None
                    }
                },
            };
            if let Some(g) = &grid {
                let cells = (st.agent, st.trajectory.as_slice(), st.frontiers.as_slice());
                check_cells(cells, (g.rows, g.cols), &ep.file, si, &mut problems);
            }
            let mut check_image = |r: &ImageRef, hash: bool| -> Option<String> {
                let known = seen.get(r.rel.as_str());
                let result = match known {
                    Some(Ok(Some(sha))) => Ok(Some(sha.clone())),
                    Some(Ok(None)) if !hash => Ok(None),
                    Some(Err(m)) => Err(m.clone()),
                    _ => self.check_image(&dir, r, hash, &mut dirs),
                };
                if known.is_none() || matches!(known, Some(Ok(None)) if hash) {
                    seen.insert(r.rel.clone(), result.clone());
                }
                match result {
                    Ok(sha) => sha,
                    Err(m) => {
                        problems.push(Problem::at(ep.file.clone(), r.json_path.to_string(), m));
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
                grid,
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
    /// large file's header is checked before it is read; a small plain one is opened once, read
    /// into `buffers` and its header checked from the bytes (a grid is read at every step).
    fn read_grid(
        &self,
        ep: &Episode,
        dir: &Path,
        r: &ImageRef,
        resolution_m: f64,
        dirs: &mut Folders,
        buffers: &mut Buffers,
    ) -> Result<GridFacts, Problem> {
        let problem = |m: String| {
            Problem::at(
                ep.file.clone(),
                r.json_path.to_string(),
                format!("{:?}: {m}", r.rel),
            )
        };
        match self.open_plain(dir, &r.rel, dirs) {
            Some((mut file, size)) if size <= HEADER_FIRST_BYTES => {
                read_opened(&mut file, size, &mut buffers.file).map_err(problem)?
            }
            _ => {
                let (file, size) = self
                    .locate(dir, &r.rel, dirs)
                    .map_err(|m| Problem::at(ep.file.clone(), r.json_path.to_string(), m))?;
                if size.is_none_or(|n| n > HEADER_FIRST_BYTES) {
                    checked_head(&file, true).map_err(problem)?;
                }
                buffers.file =
                    read_bounded(&file, MAX_IMAGE_BYTES, "an image file").map_err(problem)?;
            }
        }
        let bytes = &buffers.file;
        // The decoded pixels and the grid's cells; `grid_count` refuses an oversized grid from
        // its header before decoding.
        let cells = images::grid_size(bytes).map_or(0, |(r, c)| r as u64 * c as u64);
        let _lease = self.budget.take(bytes.len() as u64 + cells * 2);
        let count = images::grid_count(bytes, resolution_m, &mut buffers.grid).map_err(problem)?;
        Ok(GridFacts {
            rows: count.rows,
            cols: count.cols,
            resolution_m,
            known_cells: count.known_cells,
        })
    }

    /// A snapshot or map file: inside the run folder, within the size limits, a PNG or JPEG
    /// header; with `hash`, the SHA-256 of its bytes. Errors are worded as `import` words them.
    fn check_image(
        &self,
        dir: &Path,
        r: &ImageRef,
        hash: bool,
        dirs: &mut Folders,
    ) -> Result<Option<String>, String> {
        if let Some((mut file, size)) = self.open_plain(dir, &r.rel, dirs) {
            return check_opened(&mut file, size, hash).map_err(|m| format!("{:?}: {m}", r.rel));
        }
        let (file, _) = self.locate(dir, &r.rel, dirs)?;
        check_file(&file, hash).map_err(|m| format!("{:?}: {m}", r.rel))
    }
}

/// [`check_file`] of a plain file opened by [`RunReader::open_plain`], `size` bytes long.
fn check_opened(file: &mut std::fs::File, size: u64, hash: bool) -> Result<Option<String>, String> {
    checked_opened_head(file, size, false)?;
    if !hash {
        return Ok(None);
    }
    file.rewind().map_err(|e| format!("cannot be read: {e}"))?;
    let mut bytes = Vec::new();
    read_opened(file, size, &mut bytes)?;
    Ok(Some(super::sha256_hex(&bytes)))
}

/// The `size` bytes of an opened file into `buf` (fewer if it shrank; never more, so memory stays
/// within the size its handle gave). Errors complete a sentence whose subject is the file.
fn read_opened(file: &mut std::fs::File, size: u64, buf: &mut Vec<u8>) -> Result<(), String> {
    let want = usize::try_from(size).map_err(|_| "cannot be read: too large".to_string())?;
    buf.clear();
    buf.reserve_exact(want);
    // `take` stops at `size` without asking the file for more.
    file.take(size)
        .read_to_end(buf)
        .map_err(|e| format!("cannot be read: {e}"))?;
    Ok(())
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

#[cfg(all(test, unix))]
mod tests {
    use super::*;
    use std::os::unix::fs::symlink;

    /// A run folder with one episode folder `ep` holding `maps/0.png`, `top.png`, a folder
    /// that is a link (`linked` → `maps`), a link to a file (`maps/link.png` → `0.png`) and a
    /// FIFO (`maps/fifo.png`).
    fn run() -> (tempfile::TempDir, RunReader, PathBuf) {
        let t = tempfile::tempdir().unwrap();
        let root = t.path().join("run");
        let ep = root.join("episodes/ep");
        std::fs::create_dir_all(ep.join("maps")).unwrap();
        std::fs::write(root.join("run.json"), r#"{"format": "ptp-run", "version": 1}"#).unwrap();
        std::fs::write(ep.join("maps/0.png"), b"grid bytes").unwrap();
        std::fs::write(ep.join("top.png"), b"top").unwrap();
        symlink("maps", ep.join("linked")).unwrap();
        symlink("0.png", ep.join("maps/link.png")).unwrap();
        let fifo = std::ffi::CString::new(ep.join("maps/fifo.png").to_str().unwrap()).unwrap();
        // SAFETY: a NUL-terminated path.
        assert_eq!(unsafe { libc::mkfifo(fifo.as_ptr(), 0o600) }, 0);
        let reader = RunReader::open(&root).unwrap();
        let dir = reader.root.join("episodes/ep");
        (t, reader, dir)
    }

    #[test]
    fn only_plain_paths_of_plain_folders_are_opened_directly() {
        let (_t, reader, dir) = run();
        let mut folders = Folders::default();
        let mut open = |rel: &str| reader.open_plain(&dir, rel, &mut folders).map(|(_, n)| n);
        assert_eq!(open("maps/0.png"), Some(10));
        assert_eq!(open("top.png"), Some(3));
        // The folder is opened once and kept for the episode's later files.
        assert_eq!(open("maps/0.png"), Some(10));
        // Everything else goes to `locate`, which resolves it by the import's rule.
        for rel in [
            "/top.png",
            "/maps/0.png",
            "maps//0.png",
            "maps/./0.png",
            "./maps/0.png",
            "maps/../maps/0.png",
            "maps/",
            "linked/0.png",
            "maps/link.png",
            "maps/fifo.png",
            "maps/missing.png",
            "maps",
            "maps/0.png\0x",
        ] {
            assert_eq!(open(rel), None, "{rel:?} was opened directly");
        }
        // And the plain path agrees on what is plain.
        assert_eq!(
            reader.plain_path(&dir, "maps/0.png", &mut folders),
            Some(dir.join("maps/0.png"))
        );
        for rel in ["/top.png", "/maps/0.png", "maps//0.png", "linked/0.png", "maps/.."] {
            assert_eq!(reader.plain_path(&dir, rel, &mut folders), None, "{rel:?}");
        }
    }
}
