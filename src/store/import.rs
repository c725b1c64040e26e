//! Importing a run folder (SPEC section 2): validate everything, then write it in one
//! transaction.
//!
//! The phases, and why they are in this order:
//!
//! 1. **Read** `run.json` and every `episode.json` ([`crate::run_format`]), collecting every
//!    problem of every file.
//! 2. **Images**: resolve each referenced path (relative, no `..`, no link out of the run), then
//!    on all cores hash, fully decode, and thumbnail each distinct file. Originals and
//!    thumbnails go to a staging folder inside the data folder, so a refused run leaves nothing
//!    behind and nothing large is held in memory. Images whose hash is already stored are not
//!    decoded again (they were checked when first stored).
//! 3. **Compare** each episode's normalised content (its JSON meaning plus image hashes) with
//!    the store: identical → unchanged, different → refused with what differs.
//! 4. If anything was wrong, report all of it and stop: the staging folder is removed, the
//!    database is untouched.
//! 5. **Write**: render the annotators' maps, move staged files to their content-addressed
//!    places, then insert the run, images, episodes, steps and frontiers in ONE transaction. A
//!    failed transaction removes the files this import created.

use super::DataDir;
use crate::calib::grid::Grid;
use crate::images::{self, ImageInfo, render};
use crate::run_format::{self, Episode, Occupancy, Problem, RunErrors, RunMeta, Signal, Step};
use anyhow::Context;
use rayon::prelude::*;
use serde::Serialize;
use sha2::{Digest, Sha256};
use sqlx::SqlitePool;
use std::collections::{BTreeMap, HashMap, HashSet};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// What an import did.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize)]
pub struct ImportSummary {
    /// The run's name (its folder name).
    pub run: String,
    /// Episodes written by this import.
    pub episodes_new: u64,
    /// Episodes already stored with identical content (left as they were).
    pub episodes_unchanged: u64,
    /// Steps written.
    pub steps: u64,
    /// Frontiers written.
    pub frontiers: u64,
    /// Distinct images added to the store (snapshots, occupancy grids, logged and rendered maps).
    pub images_stored: u64,
    /// Image references of the new episodes served by an image stored once (already in the
    /// store, or the same content used again).
    pub images_deduplicated: u64,
    /// Frontier distances taken as logged.
    pub distances_logged: u64,
    /// Frontier distances computed from the occupancy grid.
    pub distances_computed: u64,
    /// Frontiers found unreachable from the agent (computed distance NULL).
    pub distances_unreachable: u64,
}

/// Hex SHA-256 of `bytes`.
pub fn sha256_hex(bytes: &[u8]) -> String {
    hex::encode(Sha256::digest(bytes))
}

/// Imports the run folder `run` into the store; all or nothing.
///
/// On validation problems the error is a [`RunErrors`] (downcast it to read every problem) and
/// nothing is written. Importing the same content again is a no-op; changed content for an
/// already imported episode is refused with what differs.
pub async fn import_run(
    pool: &SqlitePool,
    data: &DataDir,
    run: &Path,
    progress: bool,
) -> anyhow::Result<ImportSummary> {
    let t0 = std::time::Instant::now();
    if !run.is_dir() {
        anyhow::bail!("{}: not a folder (expected a run folder)", run.display());
    }
    let known: HashSet<String> = sqlx::query_scalar::<_, String>("SELECT sha256 FROM images")
        .fetch_all(pool)
        .await
        .context("cannot read the image store")?
        .into_iter()
        .collect();
    let known = Arc::new(known);
    let (run_owned, data_owned, known2) = (run.to_path_buf(), data.clone(), known.clone());
    let prepared =
        tokio::task::spawn_blocking(move || prepare(&run_owned, &data_owned, &known2, progress))
            .await
            .context("import worker panicked")??;

    tracing::debug!("import: read, validated and staged in {:?}", t0.elapsed());
    // Phase 3: compare with what is stored.
    let mut problems = Vec::new();
    let existing_run: Option<(i64, String)> =
        sqlx::query_as("SELECT id, run_json_sha256 FROM runs WHERE name = ?")
            .bind(&prepared.run_name)
            .fetch_optional(pool)
            .await?;
    if let Some((_, sha)) = &existing_run {
        if *sha != prepared.run_json_sha {
            problems.push(Problem::at(
                "run.json",
                "",
                format!(
                    "differs from run.json of the run {:?} imported before; a run's run.json cannot change",
                    prepared.run_name
                ),
            ));
        }
    }
    let mut new_eps = Vec::new();
    let mut unchanged = 0u64;
    for ep in prepared.episodes {
        let stored: Option<String> =
            sqlx::query_scalar("SELECT content_sha256 FROM episodes WHERE episode_id = ?")
                .bind(&ep.norm.episode_id)
                .fetch_optional(pool)
                .await?;
        match stored {
            None => new_eps.push(ep),
            Some(sha) if sha == ep.content_sha => unchanged += 1,
            Some(_) => {
                let old = load_norm(pool, &ep.norm.episode_id).await?;
                let diffs = diff(&old, &ep.norm);
                problems.push(Problem::at(
                    ep.file.clone(),
                    "",
                    format!(
                        "episode {:?} was imported before with different content, refusing to change it: {}",
                        ep.norm.episode_id,
                        if diffs.is_empty() {
                            "(content hash differs)".to_string()
                        } else {
                            diffs.join("; ")
                        }
                    ),
                ));
            }
        }
    }
    if !problems.is_empty() {
        return Err(refuse(problems));
    }
    let mut summary = ImportSummary {
        run: prepared.run_name.clone(),
        episodes_unchanged: unchanged,
        ..Default::default()
    };
    if new_eps.is_empty() {
        // Nothing new (also for a copy of an imported run under another folder name).
        return Ok(summary);
    }

    // Phase 5: render maps, place files, one transaction.
    let staged = prepared.images;
    let data2 = data.clone();
    let staging = prepared.staging;
    let known3 = known.clone();
    let (new_eps, placed) = tokio::task::spawn_blocking(move || {
        let r = place_files(&data2, &staging.dir, new_eps, staged, &known3);
        drop(staging);
        r
    })
    .await
    .context("import worker panicked")??;

    tracing::debug!(
        "import: maps rendered and files placed at {:?}",
        t0.elapsed()
    );
    let result = write_db(
        pool,
        &prepared.run_name,
        &prepared.meta,
        &prepared.run_json_sha,
        existing_run.map(|r| r.0),
        &new_eps,
        &placed,
        &mut summary,
    )
    .await;
    if let Err(e) = result {
        for p in &placed.created {
            let _ = std::fs::remove_file(p);
        }
        return Err(e.context("the import transaction failed; nothing was imported"));
    }
    tracing::debug!("import: committed at {:?}", t0.elapsed());
    Ok(summary)
}

// ---------------------------------------------------------------------------------------------
// Phase 1 and 2: read, validate, hash and decode.

/// The staging folder of one import; removed when dropped.
struct Staging {
    dir: PathBuf,
}

impl Staging {
    fn create(data: &DataDir) -> anyhow::Result<Self> {
        let dir = data.root().join("staging").join(format!(
            "import-{}-{}",
            std::process::id(),
            super::now_ms()
        ));
        std::fs::create_dir_all(&dir)
            .with_context(|| format!("cannot create {}", dir.display()))?;
        Ok(Staging { dir })
    }
}

impl Drop for Staging {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.dir);
        if let Some(parent) = self.dir.parent() {
            let _ = std::fs::remove_dir(parent); // only if empty
        }
    }
}

/// A distinct image file and what it is used as.
struct ImgJob {
    path: PathBuf,
    thumb: bool,
    grid: bool,
}

/// A decoded image waiting to be placed in the store.
struct StagedImage {
    info: ImageInfo,
    size: u64,
    original: PathBuf,
    thumb: Option<(String, PathBuf)>,
}

/// What a job produced.
struct ImgDone {
    sha: String,
    grid: Option<Grid>,
    staged: Option<StagedImage>,
}

/// Generated image bytes (occupancy from `rows`, rendered maps) waiting to be placed.
struct MemImage {
    info: ImageInfo,
    bytes: Vec<u8>,
}

/// The normalised meaning of an episode: what "same content" compares. JSON formatting,
/// key order, file names of images and computed values do not enter it; image hashes do.
#[derive(Debug, Clone, PartialEq, Serialize)]
struct NormEpisode {
    episode_id: String,
    scene_id: Option<String>,
    question: String,
    answer: Option<String>,
    category: Option<String>,
    steps: Vec<NormStep>,
}

#[derive(Debug, Clone, PartialEq, Serialize)]
struct NormStep {
    step: u32,
    agent: Option<[usize; 2]>,
    trajectory: Vec<[usize; 2]>,
    resolution_m: Option<f64>,
    occupancy_sha256: Option<String>,
    logged_map_sha256: Option<String>,
    frontiers: Vec<NormFrontier>,
}

#[derive(Debug, Clone, PartialEq, Serialize)]
struct NormFrontier {
    id: String,
    image_sha256: String,
    cell: Option<[usize; 2]>,
    logit: Option<f64>,
    confidence: Option<f64>,
    logged_distance_m: Option<f64>,
}

/// An episode ready to write.
struct ReadyEpisode {
    file: String,
    norm: NormEpisode,
    content_sha: String,
    /// Per step (in `norm.steps` order): grid and rows-form occupancy PNG, map input.
    steps: Vec<ReadyStep>,
}

struct ReadyStep {
    grid: Option<Arc<Grid>>,
    occupancy_png: Option<MemImage>,
    distances: Vec<(Option<f64>, Option<&'static str>)>,
    map_sha: Option<String>,
}

struct Prepared {
    run_name: String,
    meta: RunMeta,
    run_json_sha: String,
    episodes: Vec<ReadyEpisode>,
    images: HashMap<String, StagedImage>,
    staging: Staging,
}

/// The refusal: every problem, `run.json` first, then by file (stable within a file).
fn refuse(mut problems: Vec<Problem>) -> anyhow::Error {
    problems.sort_by(|a, b| (a.file != "run.json", &a.file).cmp(&(b.file != "run.json", &b.file)));
    RunErrors { problems }.into()
}

fn prepare(
    run: &Path,
    data: &DataDir,
    known: &HashSet<String>,
    progress: bool,
) -> anyhow::Result<Prepared> {
    let root = std::fs::canonicalize(run)
        .with_context(|| format!("cannot open run folder {}", run.display()))?;
    let run_name = root
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "run".into());
    let mut problems = Vec::new();

    let run_json_path = root.join("run.json");
    let (meta, run_json_sha) = match std::fs::read(&run_json_path) {
        Ok(bytes) => {
            let sha = sha256_hex(&bytes);
            match std::str::from_utf8(&bytes) {
                Ok(text) => match run_format::parse_run_json(text) {
                    Ok(m) => (m, sha),
                    Err(p) => {
                        problems.extend(p);
                        (RunMeta::default(), sha)
                    }
                },
                Err(_) => {
                    problems.push(Problem::at("run.json", "", "is not UTF-8 text"));
                    (RunMeta::default(), sha)
                }
            }
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            problems.push(Problem::at(
                "run.json",
                "",
                "is missing; a run folder holds run.json and episodes/<episode_id>/episode.json",
            ));
            (RunMeta::default(), String::new())
        }
        Err(e) => {
            problems.push(Problem::at("run.json", "", format!("cannot be read: {e}")));
            (RunMeta::default(), String::new())
        }
    };

    // Episode folders, sorted by name for a deterministic order.
    let mut folders: Vec<String> = Vec::new();
    match std::fs::read_dir(root.join("episodes")) {
        Ok(rd) => {
            for entry in rd {
                let entry = entry.context("cannot list episodes/")?;
                let name = entry.file_name();
                let Some(name) = name.to_str() else {
                    problems.push(Problem::at(
                        format!("episodes/{}", name.to_string_lossy()),
                        "",
                        "folder name is not UTF-8",
                    ));
                    continue;
                };
                if name.starts_with('.') || !entry.path().is_dir() {
                    continue;
                }
                let inside = std::fs::canonicalize(entry.path())
                    .map(|c| c.starts_with(&root))
                    .unwrap_or(false);
                if !inside {
                    problems.push(Problem::at(
                        format!("episodes/{name}"),
                        "",
                        "leads outside the run folder through a link",
                    ));
                    continue;
                }
                folders.push(name.to_string());
            }
        }
        Err(_) => problems.push(Problem::at(
            "episodes/",
            "",
            "is missing; a run folder holds run.json and episodes/<episode_id>/episode.json",
        )),
    }
    folders.sort();
    if folders.is_empty() && root.join("episodes").is_dir() {
        problems.push(Problem::at("episodes/", "", "holds no episode folder"));
    }

    let parsed: Vec<Result<Episode, Vec<Problem>>> = folders
        .par_iter()
        .map(|f| {
            let file = format!("episodes/{f}/episode.json");
            let path = root.join("episodes").join(f).join("episode.json");
            let bytes = std::fs::read(&path).map_err(|e| {
                vec![Problem::at(
                    file.clone(),
                    "",
                    if e.kind() == std::io::ErrorKind::NotFound {
                        "is missing".to_string()
                    } else {
                        format!("cannot be read: {e}")
                    },
                )]
            })?;
            let text = std::str::from_utf8(&bytes)
                .map_err(|_| vec![Problem::at(file.clone(), "", "is not UTF-8 text")])?;
            run_format::parse_episode(f, text)
        })
        .collect();
    let mut episodes = Vec::new();
    for r in parsed {
        match r {
            Ok(e) => episodes.push(e),
            Err(p) => problems.extend(p),
        }
    }

    // Resolve image references.
    let mut jobs: Vec<ImgJob> = Vec::new();
    let mut job_of_path: HashMap<PathBuf, usize> = HashMap::new();
    // (episode index, step index, role) -> job
    let mut refs: Vec<Vec<StepRefs>> = Vec::new();
    for ep in &episodes {
        let dir = root.join("episodes").join(&ep.episode_id);
        let mut ep_refs = Vec::new();
        for st in &ep.steps {
            let mut sr = StepRefs::default();
            let mut resolve =
                |r: &run_format::ImageRef, thumb: bool, grid: bool| -> Option<usize> {
                    match resolve_path(&root, &dir, &r.rel) {
                        Ok(p) => {
                            let idx = *job_of_path.entry(p.clone()).or_insert_with(|| {
                                jobs.push(ImgJob {
                                    path: p,
                                    thumb: false,
                                    grid: false,
                                });
                                jobs.len() - 1
                            });
                            jobs[idx].thumb |= thumb;
                            jobs[idx].grid |= grid;
                            Some(idx)
                        }
                        Err(m) => {
                            problems.push(Problem::at(
                                ep.file.clone(),
                                r.json_path.clone(),
                                format!("{:?} {m}", r.rel),
                            ));
                            None
                        }
                    }
                };
            if let Some(Occupancy::Image { image, .. }) = &st.occupancy {
                sr.occupancy = resolve(image, false, true);
            }
            if let Some(m) = &st.map_image {
                sr.map = resolve(m, false, false);
            }
            for f in &st.frontiers {
                sr.frontiers.push(resolve(&f.image, true, false));
            }
            ep_refs.push(sr);
        }
        refs.push(ep_refs);
    }

    let staging = Staging::create(data)?;
    let bar = if progress {
        let b = indicatif::ProgressBar::new(jobs.len() as u64);
        if let Ok(style) = indicatif::ProgressStyle::with_template(
            "{msg} [{bar:40}] {pos}/{len} images ({per_sec}, eta {eta})",
        ) {
            b.set_style(style.progress_chars("=> "));
        }
        b.set_message("importing");
        b
    } else {
        indicatif::ProgressBar::hidden()
    };
    let syncer = Syncer::new(8);
    let results: Vec<Result<ImgDone, String>> = jobs
        .par_iter()
        .enumerate()
        .map(|(i, job)| {
            let r = process_image(i, job, known, &staging.dir, &syncer);
            bar.inc(1);
            r
        })
        .collect();
    bar.finish_and_clear();
    syncer.finish().context("cannot stage the images")?;

    // Report image problems at every JSON path that uses the image.
    for (ei, ep) in episodes.iter().enumerate() {
        for (si, st) in ep.steps.iter().enumerate() {
            let sr = &refs[ei][si];
            let mut check = |job: Option<usize>, r: &run_format::ImageRef| {
                if let Some(j) = job {
                    if let Err(m) = &results[j] {
                        problems.push(Problem::at(
                            ep.file.clone(),
                            r.json_path.clone(),
                            format!("{:?}: {m}", r.rel),
                        ));
                    }
                }
            };
            if let Some(Occupancy::Image { image, .. }) = &st.occupancy {
                check(sr.occupancy, image);
            }
            if let Some(m) = &st.map_image {
                check(sr.map, m);
            }
            for (f, j) in st.frontiers.iter().zip(&sr.frontiers) {
                check(*j, &f.image);
            }
        }
    }

    // Build the ready episodes (grids, bounds, distances, normalised content).
    let mut ready = Vec::new();
    for (ei, ep) in episodes.iter().enumerate() {
        match ready_episode(ep, &refs[ei], &results) {
            Ok(r) => ready.push(r),
            Err(p) => problems.extend(p),
        }
    }
    if !problems.is_empty() {
        return Err(refuse(problems));
    }
    let mut images = HashMap::new();
    for r in results {
        let done = r.expect("errors returned above");
        if let Some(s) = done.staged {
            images.entry(done.sha).or_insert(s);
        }
    }
    Ok(Prepared {
        run_name,
        meta,
        run_json_sha,
        episodes: ready,
        images,
        staging,
    })
}

#[derive(Default)]
struct StepRefs {
    occupancy: Option<usize>,
    map: Option<usize>,
    frontiers: Vec<Option<usize>>,
}

/// The canonical file an image reference points to, refusing links out of the run folder.
fn resolve_path(root: &Path, episode_dir: &Path, rel: &str) -> Result<PathBuf, String> {
    let joined = episode_dir.join(rel);
    let canon = match std::fs::canonicalize(&joined) {
        Ok(c) => c,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            return Err(if std::fs::symlink_metadata(&joined).is_ok() {
                "is a broken link".to_string()
            } else {
                "does not exist".to_string()
            });
        }
        Err(e) => return Err(format!("cannot be opened: {e}")),
    };
    if !canon.starts_with(root) {
        return Err("leads outside the run folder through a link".into());
    }
    if !canon.is_file() {
        return Err("is not a file".into());
    }
    Ok(canon)
}

/// Writes `bytes` to `path` (not yet synced: see [`Syncer`]).
fn write_file(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let mut f = std::fs::File::create(path)?;
    f.write_all(bytes)
}

/// Syncs files (and folders) to disk on a few I/O threads.
///
/// Every file must be durable before the database refers to it, but an fsync inside a decode
/// worker leaves a core idle while the disk works (it cost ~25 % of the import time). Handing
/// the paths to I/O threads lets the disk and the cores work at the same time.
struct Syncer {
    tx: Option<std::sync::mpsc::Sender<PathBuf>>,
    threads: Vec<std::thread::JoinHandle<Result<(), String>>>,
}

impl Syncer {
    fn new(threads: usize) -> Self {
        let (tx, rx) = std::sync::mpsc::channel::<PathBuf>();
        let rx = Arc::new(std::sync::Mutex::new(rx));
        let threads = (0..threads)
            .map(|_| {
                let rx = rx.clone();
                std::thread::spawn(move || {
                    let mut err = None;
                    loop {
                        let next = rx.lock().map_err(|_| "sync queue poisoned")?.recv();
                        let Ok(p) = next else { break };
                        if err.is_none() {
                            if let Err(e) = std::fs::File::open(&p).and_then(|f| f.sync_all()) {
                                err = Some(format!("cannot sync {}: {e}", p.display()));
                            }
                        }
                    }
                    err.map_or(Ok(()), Err)
                })
            })
            .collect();
        Syncer {
            tx: Some(tx),
            threads,
        }
    }

    fn push(&self, path: PathBuf) {
        if let Some(tx) = &self.tx {
            let _ = tx.send(path);
        }
    }

    /// Waits until everything pushed is on disk.
    fn finish(mut self) -> anyhow::Result<()> {
        drop(self.tx.take());
        for t in self.threads.drain(..) {
            t.join()
                .map_err(|_| anyhow::anyhow!("a sync thread panicked"))?
                .map_err(anyhow::Error::msg)?;
        }
        Ok(())
    }
}

fn process_image(
    i: usize,
    job: &ImgJob,
    known: &HashSet<String>,
    staging: &Path,
    syncer: &Syncer,
) -> Result<ImgDone, String> {
    let bytes = std::fs::read(&job.path).map_err(|e| format!("cannot be read: {e}"))?;
    let sha = sha256_hex(&bytes);
    let grid = if job.grid {
        // Resolution is per step; decode the cells once at 1 m and rescale per step.
        Some(images::grid_from_png(&bytes, 1.0)?)
    } else {
        None
    };
    if known.contains(&sha) {
        return Ok(ImgDone {
            sha,
            grid,
            staged: None,
        });
    }
    let (info, img) = images::decode(&bytes)?;
    let thumb = if job.thumb {
        let t = images::thumbnail_jpeg(&img);
        let tp = staging.join(format!("{i}.thumb"));
        write_file(&tp, &t).map_err(|e| format!("cannot stage a thumbnail: {e}"))?;
        syncer.push(tp.clone());
        Some((sha256_hex(&t), tp))
    } else {
        None
    };
    drop(img);
    let original = staging.join(format!("{i}.img"));
    write_file(&original, &bytes).map_err(|e| format!("cannot stage the image: {e}"))?;
    syncer.push(original.clone());
    Ok(ImgDone {
        sha,
        grid,
        staged: Some(StagedImage {
            info,
            size: bytes.len() as u64,
            original,
            thumb,
        }),
    })
}

fn outside(cell: (usize, usize), g: &Grid) -> Option<String> {
    (cell.0 >= g.rows() || cell.1 >= g.cols()).then(|| {
        format!(
            "[{}, {}] is outside the occupancy grid ({} rows × {} cols)",
            cell.0,
            cell.1,
            g.rows(),
            g.cols()
        )
    })
}

fn ready_episode(
    ep: &Episode,
    refs: &[StepRefs],
    results: &[Result<ImgDone, String>],
) -> Result<ReadyEpisode, Vec<Problem>> {
    let mut problems = Vec::new();
    let sha_of = |j: Option<usize>| -> Option<String> {
        j.and_then(|j| results[j].as_ref().ok())
            .map(|d| d.sha.clone())
    };
    let mut order: Vec<usize> = (0..ep.steps.len()).collect();
    order.sort_by_key(|&i| ep.steps[i].step);
    let mut norm_steps = Vec::new();
    let mut ready_steps = Vec::new();
    for &si in &order {
        let st: &Step = &ep.steps[si];
        let sr = &refs[si];
        let path = format!("steps[{si}]");
        let mut occupancy_png = None;
        let (grid, resolution, occ_sha) = match &st.occupancy {
            None => (None, None, None),
            Some(Occupancy::Rows { grid }) => {
                let png = images::grid_to_png(grid);
                let sha = sha256_hex(&png);
                occupancy_png = Some(MemImage {
                    info: ImageInfo {
                        mime: "image/png",
                        width: grid.cols() as u32,
                        height: grid.rows() as u32,
                    },
                    bytes: png,
                });
                (
                    Some(Arc::new(grid.clone())),
                    Some(grid.resolution_m()),
                    Some(sha),
                )
            }
            Some(Occupancy::Image { resolution_m, .. }) => {
                let done = sr.occupancy.and_then(|j| results[j].as_ref().ok());
                let grid = done.and_then(|d| d.grid.as_ref()).map(|g| {
                    Arc::new(
                        Grid::new(g.rows(), g.cols(), g.cells().to_vec(), *resolution_m)
                            .expect("resolution checked by the reader"),
                    )
                });
                (grid, Some(*resolution_m), done.map(|d| d.sha.clone()))
            }
        };
        if let Some(g) = &grid {
            if let Some(a) = st.agent {
                if let Some(m) = outside(a, g) {
                    problems.push(Problem::at(ep.file.clone(), format!("{path}.agent"), m));
                }
            }
            for (k, c) in st.trajectory.iter().enumerate() {
                if let Some(m) = outside(*c, g) {
                    problems.push(Problem::at(
                        ep.file.clone(),
                        format!("{path}.trajectory[{k}]"),
                        m,
                    ));
                }
            }
            for (j, f) in st.frontiers.iter().enumerate() {
                if let Some(c) = f.cell {
                    if let Some(m) = outside(c, g) {
                        problems.push(Problem::at(
                            ep.file.clone(),
                            format!("{path}.frontiers[{j}].cell"),
                            m,
                        ));
                    }
                }
            }
        }
        if !problems.is_empty() {
            continue;
        }
        let field = match (&grid, st.agent) {
            (Some(g), Some(a)) => g.geodesic_from(a),
            _ => None,
        };
        let distances = st
            .frontiers
            .iter()
            .map(|f| match (f.distance_m, f.cell, &field) {
                (Some(d), _, _) => (Some(d), Some("logged")),
                (None, Some(c), Some(df)) => (df.frontier_distance_m(c), Some("computed")),
                _ => (None, None),
            })
            .collect();
        let frontiers = st
            .frontiers
            .iter()
            .zip(&sr.frontiers)
            .map(|(f, j)| NormFrontier {
                id: f.id.clone(),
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
                logged_distance_m: f.distance_m,
            })
            .collect();
        norm_steps.push(NormStep {
            step: st.step,
            agent: st.agent.map(|(r, c)| [r, c]),
            trajectory: st.trajectory.iter().map(|&(r, c)| [r, c]).collect(),
            resolution_m: resolution,
            occupancy_sha256: occ_sha,
            logged_map_sha256: sha_of(sr.map),
            frontiers,
        });
        ready_steps.push(ReadyStep {
            grid,
            occupancy_png,
            distances,
            map_sha: None,
        });
    }
    if !problems.is_empty() {
        return Err(problems);
    }
    let norm = NormEpisode {
        episode_id: ep.episode_id.clone(),
        scene_id: ep.scene_id.clone(),
        question: ep.question.clone(),
        answer: ep.answer.clone(),
        category: ep.category.clone(),
        steps: norm_steps,
    };
    let content_sha = sha256_hex(&serde_json::to_vec(&norm).expect("serialisable"));
    Ok(ReadyEpisode {
        file: ep.file.clone(),
        norm,
        content_sha,
        steps: ready_steps,
    })
}

// ---------------------------------------------------------------------------------------------
// Phase 3 helpers: the stored episode, and what differs.

#[derive(sqlx::FromRow)]
struct StepRow {
    id: i64,
    step: i64,
    agent_row: Option<i64>,
    agent_col: Option<i64>,
    trajectory_json: Option<String>,
    resolution_m: Option<f64>,
    occupancy_sha256: Option<String>,
    logged_map_sha256: Option<String>,
}

#[derive(sqlx::FromRow)]
struct FrontierRow {
    letter: String,
    image_sha256: String,
    cell_row: Option<i64>,
    cell_col: Option<i64>,
    logit: Option<f64>,
    confidence: Option<f64>,
    distance_m: Option<f64>,
    distance_source: Option<String>,
}

fn pair(r: Option<i64>, c: Option<i64>) -> Option<[usize; 2]> {
    Some([r? as usize, c? as usize])
}

async fn load_norm(pool: &SqlitePool, episode_id: &str) -> anyhow::Result<NormEpisode> {
    let (id, scene_id, question, answer, category): (
        i64,
        Option<String>,
        String,
        Option<String>,
        Option<String>,
    ) = sqlx::query_as(
        "SELECT id, scene_id, question, answer, category FROM episodes WHERE episode_id = ?",
    )
    .bind(episode_id)
    .fetch_one(pool)
    .await?;
    let steps: Vec<StepRow> = sqlx::query_as(
        "SELECT id, step, agent_row, agent_col, trajectory_json, resolution_m, occupancy_sha256, \
         logged_map_sha256 FROM steps WHERE episode_id = ? ORDER BY step",
    )
    .bind(id)
    .fetch_all(pool)
    .await?;
    let mut norm_steps = Vec::new();
    for s in steps {
        let fs: Vec<FrontierRow> = sqlx::query_as(
            "SELECT letter, image_sha256, cell_row, cell_col, logit, confidence, distance_m, \
             distance_source FROM frontiers WHERE step_id = ? ORDER BY position",
        )
        .bind(s.id)
        .fetch_all(pool)
        .await?;
        norm_steps.push(NormStep {
            step: s.step as u32,
            agent: pair(s.agent_row, s.agent_col),
            trajectory: s
                .trajectory_json
                .as_deref()
                .and_then(|t| serde_json::from_str(t).ok())
                .unwrap_or_default(),
            resolution_m: s.resolution_m,
            occupancy_sha256: s.occupancy_sha256,
            logged_map_sha256: s.logged_map_sha256,
            frontiers: fs
                .into_iter()
                .map(|f| NormFrontier {
                    id: f.letter,
                    image_sha256: f.image_sha256,
                    cell: pair(f.cell_row, f.cell_col),
                    logit: f.logit,
                    confidence: f.confidence,
                    logged_distance_m: if f.distance_source.as_deref() == Some("logged") {
                        f.distance_m
                    } else {
                        None
                    },
                })
                .collect(),
        });
    }
    Ok(NormEpisode {
        episode_id: episode_id.to_string(),
        scene_id,
        question,
        answer,
        category,
        steps: norm_steps,
    })
}

fn show<T: Serialize>(v: &T) -> String {
    let s = serde_json::to_string(v).unwrap_or_default();
    if s.chars().count() > 60 {
        let cut: String = s.chars().take(57).collect();
        format!("{cut}...")
    } else {
        s
    }
}

/// Human-readable differences between the stored and the new content (at most 12).
fn diff(old: &NormEpisode, new: &NormEpisode) -> Vec<String> {
    let mut out = Vec::new();
    let mut field = |name: String, a: String, b: String| {
        if a != b {
            out.push(format!("{name}: was {a}, now {b}"));
        }
    };
    field("scene_id".into(), show(&old.scene_id), show(&new.scene_id));
    field("question".into(), show(&old.question), show(&new.question));
    field("answer".into(), show(&old.answer), show(&new.answer));
    field("category".into(), show(&old.category), show(&new.category));
    let olds: BTreeMap<u32, &NormStep> = old.steps.iter().map(|s| (s.step, s)).collect();
    let news: BTreeMap<u32, &NormStep> = new.steps.iter().map(|s| (s.step, s)).collect();
    for (n, a) in &olds {
        let Some(b) = news.get(n) else {
            field(format!("step {n}"), "present".into(), "missing".into());
            continue;
        };
        let p = format!("step {n}");
        field(format!("{p} agent"), show(&a.agent), show(&b.agent));
        field(
            format!("{p} trajectory"),
            show(&a.trajectory),
            show(&b.trajectory),
        );
        field(
            format!("{p} resolution_m"),
            show(&a.resolution_m),
            show(&b.resolution_m),
        );
        field(
            format!("{p} occupancy"),
            show(&a.occupancy_sha256),
            show(&b.occupancy_sha256),
        );
        field(
            format!("{p} map_image"),
            show(&a.logged_map_sha256),
            show(&b.logged_map_sha256),
        );
        let ids_a: Vec<&str> = a.frontiers.iter().map(|f| f.id.as_str()).collect();
        let ids_b: Vec<&str> = b.frontiers.iter().map(|f| f.id.as_str()).collect();
        if ids_a != ids_b {
            field(format!("{p} frontiers"), show(&ids_a), show(&ids_b));
            continue;
        }
        for (fa, fb) in a.frontiers.iter().zip(&b.frontiers) {
            let q = format!("{p} frontier {}", fa.id);
            field(
                format!("{q} image"),
                show(&fa.image_sha256),
                show(&fb.image_sha256),
            );
            field(format!("{q} cell"), show(&fa.cell), show(&fb.cell));
            field(format!("{q} logit"), show(&fa.logit), show(&fb.logit));
            field(
                format!("{q} confidence"),
                show(&fa.confidence),
                show(&fb.confidence),
            );
            field(
                format!("{q} distance_m"),
                show(&fa.logged_distance_m),
                show(&fb.logged_distance_m),
            );
        }
    }
    for n in news.keys() {
        if !olds.contains_key(n) {
            field(format!("step {n}"), "missing".into(), "present".into());
        }
    }
    if out.len() > 12 {
        let more = out.len() - 12;
        out.truncate(12);
        out.push(format!("and {more} more differences"));
    }
    out
}

// ---------------------------------------------------------------------------------------------
// Phase 5: maps, files, transaction.

/// Images the transaction must have rows for, and files this import created.
struct Placed {
    rows: Vec<(String, ImageInfo, u64, Option<String>)>,
    created: Vec<PathBuf>,
    refs: u64,
}

/// Moves a staged (already synced) file into the store unless it is there; true when it was
/// created.
fn place(dest: &Path, staged: &Path) -> anyhow::Result<bool> {
    if dest.exists() {
        return Ok(false);
    }
    let parent = dest.parent().expect("store paths have a parent");
    std::fs::create_dir_all(parent)
        .with_context(|| format!("cannot create {}", parent.display()))?;
    std::fs::rename(staged, dest)
        .with_context(|| format!("cannot move an image into {}", dest.display()))?;
    Ok(true)
}

fn place_files(
    data: &DataDir,
    staging: &Path,
    mut eps: Vec<ReadyEpisode>,
    staged: HashMap<String, StagedImage>,
    known: &HashSet<String>,
) -> anyhow::Result<(Vec<ReadyEpisode>, Placed)> {
    // Render the annotators' maps on all cores.
    let maps: Vec<Vec<Option<MemImage>>> = eps
        .par_iter()
        .map(|ep| {
            ep.norm
                .steps
                .iter()
                .zip(&ep.steps)
                .map(|(ns, rs)| {
                    let grid = rs.grid.as_ref()?;
                    let fs: Vec<render::MapFrontier> = ns
                        .frontiers
                        .iter()
                        .map(|f| render::MapFrontier {
                            id: &f.id,
                            cell: f.cell.map(|[r, c]| (r, c)),
                        })
                        .collect();
                    let traj: Vec<(usize, usize)> =
                        ns.trajectory.iter().map(|&[r, c]| (r, c)).collect();
                    let m = render::render_map(&render::MapInput {
                        grid,
                        agent: ns.agent.map(|[r, c]| (r, c)),
                        trajectory: &traj,
                        frontiers: &fs,
                    });
                    Some(MemImage {
                        info: ImageInfo {
                            mime: "image/png",
                            width: m.image.width(),
                            height: m.image.height(),
                        },
                        bytes: images::png_rgb(&m.image),
                    })
                })
                .collect()
        })
        .collect();

    let mut placed = Placed {
        rows: Vec::new(),
        created: Vec::new(),
        refs: 0,
    };
    let mut seen: HashSet<String> = HashSet::new();
    let mut mem: Vec<(String, MemImage)> = Vec::new();
    for (ep, ep_maps) in eps.iter_mut().zip(maps) {
        for ((ns, rs), map) in ep.norm.steps.iter().zip(ep.steps.iter_mut()).zip(ep_maps) {
            placed.refs += ns.frontiers.len() as u64
                + ns.occupancy_sha256.is_some() as u64
                + ns.logged_map_sha256.is_some() as u64;
            if let (Some(sha), Some(png)) = (&ns.occupancy_sha256, rs.occupancy_png.take()) {
                if !known.contains(sha) && seen.insert(sha.clone()) {
                    mem.push((sha.clone(), png));
                }
            }
            if let Some(m) = map {
                placed.refs += 1;
                let sha = sha256_hex(&m.bytes);
                rs.map_sha = Some(sha.clone());
                if !known.contains(&sha) && seen.insert(sha.clone()) {
                    mem.push((sha, m));
                }
            }
        }
    }
    // Staged images used by the new episodes (unchanged episodes' images are already stored).
    let mut used: HashSet<&str> = HashSet::new();
    for ep in &eps {
        for s in &ep.norm.steps {
            for f in &s.frontiers {
                used.insert(&f.image_sha256);
            }
            if let Some(x) = &s.occupancy_sha256 {
                used.insert(x);
            }
            if let Some(x) = &s.logged_map_sha256 {
                used.insert(x);
            }
        }
    }
    let mut shards: HashSet<PathBuf> = HashSet::new();
    for (sha, img) in &staged {
        if !used.contains(sha.as_str()) {
            continue;
        }
        let dest = data.image_path(sha);
        if place(&dest, &img.original)? {
            placed.created.push(dest.clone());
        }
        shards.extend(dest.parent().map(Path::to_path_buf));
        let mut thumb_sha = None;
        if let Some((tsha, tpath)) = &img.thumb {
            let tdest = data.thumb_path(sha);
            if place(&tdest, tpath)? {
                placed.created.push(tdest.clone());
            }
            shards.extend(tdest.parent().map(Path::to_path_buf));
            thumb_sha = Some(tsha.clone());
        }
        placed
            .rows
            .push((sha.clone(), img.info, img.size, thumb_sha));
    }
    // Generated images: staged and synced like the others, then moved in.
    let syncer = Syncer::new(8);
    let staged_mem: Vec<anyhow::Result<PathBuf>> = mem
        .par_iter()
        .enumerate()
        .map(|(k, (_, m))| {
            let p = staging.join(format!("gen-{k}.img"));
            write_file(&p, &m.bytes).with_context(|| format!("cannot write {}", p.display()))?;
            syncer.push(p.clone());
            Ok(p)
        })
        .collect();
    syncer.finish()?;
    for ((sha, m), p) in mem.into_iter().zip(staged_mem) {
        let dest = data.image_path(&sha);
        if place(&dest, &p?)? {
            shards.extend(dest.parent().map(Path::to_path_buf));
            placed.created.push(dest);
        }
        placed.rows.push((sha, m.info, m.bytes.len() as u64, None));
    }
    // Make the renames durable before the database points at the files.
    let syncer = Syncer::new(8);
    for dir in shards {
        syncer.push(dir);
    }
    syncer.finish()?;
    placed.rows.sort_by(|a, b| a.0.cmp(&b.0));
    Ok((eps, placed))
}

#[allow(clippy::too_many_arguments)]
async fn write_db(
    pool: &SqlitePool,
    run_name: &str,
    meta: &RunMeta,
    run_json_sha: &str,
    existing_run: Option<i64>,
    eps: &[ReadyEpisode],
    placed: &Placed,
    summary: &mut ImportSummary,
) -> anyhow::Result<()> {
    let mut tx = pool.begin().await?;
    let run_id = match existing_run {
        Some(id) => id,
        None => sqlx::query(
            "INSERT INTO runs (name, source, dataset, notes, run_json_sha256, imported_at_ms) \
             VALUES (?, ?, ?, ?, ?, ?)",
        )
        .bind(run_name)
        .bind(&meta.source)
        .bind(&meta.dataset)
        .bind(&meta.notes)
        .bind(run_json_sha)
        .bind(super::now_ms())
        .execute(&mut *tx)
        .await
        .context("cannot insert the run")?
        .last_insert_rowid(),
    };
    for (sha, info, size, thumb) in &placed.rows {
        let r = sqlx::query(
            "INSERT OR IGNORE INTO images (sha256, mime, width, height, size_bytes, thumb_sha256) \
             VALUES (?, ?, ?, ?, ?, ?)",
        )
        .bind(sha)
        .bind(info.mime)
        .bind(info.width as i64)
        .bind(info.height as i64)
        .bind(*size as i64)
        .bind(thumb)
        .execute(&mut *tx)
        .await
        .context("cannot insert an image")?;
        summary.images_stored += r.rows_affected();
    }
    for ep in eps {
        let n = &ep.norm;
        let eid = sqlx::query(
            "INSERT INTO episodes (run_id, episode_id, scene_id, question, answer, category, \
             content_sha256) VALUES (?, ?, ?, ?, ?, ?, ?)",
        )
        .bind(run_id)
        .bind(&n.episode_id)
        .bind(&n.scene_id)
        .bind(&n.question)
        .bind(&n.answer)
        .bind(&n.category)
        .bind(&ep.content_sha)
        .execute(&mut *tx)
        .await
        .with_context(|| format!("cannot insert episode {}", n.episode_id))?
        .last_insert_rowid();
        summary.episodes_new += 1;
        for (ns, rs) in n.steps.iter().zip(&ep.steps) {
            let traj = (!ns.trajectory.is_empty())
                .then(|| serde_json::to_string(&ns.trajectory).expect("serialisable"));
            let sid = sqlx::query(
                "INSERT INTO steps (episode_id, step, agent_row, agent_col, trajectory_json, \
                 resolution_m, occupancy_sha256, map_sha256, logged_map_sha256) \
                 VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
            )
            .bind(eid)
            .bind(ns.step as i64)
            .bind(ns.agent.map(|a| a[0] as i64))
            .bind(ns.agent.map(|a| a[1] as i64))
            .bind(traj)
            .bind(ns.resolution_m)
            .bind(&ns.occupancy_sha256)
            .bind(&rs.map_sha)
            .bind(&ns.logged_map_sha256)
            .execute(&mut *tx)
            .await?
            .last_insert_rowid();
            summary.steps += 1;
            let scores = step_scores(ns);
            for (pos, ((f, s), (d, src))) in ns
                .frontiers
                .iter()
                .zip(scores)
                .zip(&rs.distances)
                .enumerate()
            {
                sqlx::query(
                    "INSERT INTO frontiers (step_id, position, letter, image_sha256, cell_row, \
                     cell_col, logit, confidence, score, distance_m, distance_source) \
                     VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                )
                .bind(sid)
                .bind(pos as i64)
                .bind(&f.id)
                .bind(&f.image_sha256)
                .bind(f.cell.map(|c| c[0] as i64))
                .bind(f.cell.map(|c| c[1] as i64))
                .bind(f.logit)
                .bind(f.confidence)
                .bind(s)
                .bind(d)
                .bind(src)
                .execute(&mut *tx)
                .await?;
                summary.frontiers += 1;
                match (src, d) {
                    (Some("logged"), _) => summary.distances_logged += 1,
                    (Some(_), Some(_)) => summary.distances_computed += 1,
                    (Some(_), None) => summary.distances_unreachable += 1,
                    _ => {}
                }
            }
        }
    }
    summary.images_deduplicated = placed.refs.saturating_sub(summary.images_stored);
    tx.commit().await.context("cannot commit the import")?;
    Ok(())
}

/// The step scores of a normalised step (validated by the reader, so this cannot fail).
fn step_scores(ns: &NormStep) -> Vec<f64> {
    use crate::calib::score;
    let z: Vec<f64> = ns.frontiers.iter().filter_map(|f| f.logit).collect();
    let c: Vec<f64> = ns.frontiers.iter().filter_map(|f| f.confidence).collect();
    let sig = if c.is_empty() {
        score::Signal::Logits(&z)
    } else {
        score::Signal::Confidences(&c)
    };
    score::step_scores(sig).expect("scores validated when read")
}
