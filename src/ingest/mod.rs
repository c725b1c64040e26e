//! Ingest: a run folder (docs: run folder format) into the store, all or nothing.
//!
//! The phases, and why they are in this order:
//!
//! 1. **Read** `run.json` and every `episode.json` ([`crate::run_format`]), collecting every
//!    problem of every file.
//! 2. **Images**: resolve each referenced path (relative, no `..`, no link out of the run), then
//!    on all cores hash, fully decode, and thumbnail each distinct file ([`crate::images`]).
//!    Originals and thumbnails go to a staging folder inside the data folder, so a refused run
//!    leaves nothing behind and nothing large is held in memory. Images whose hash is already
//!    stored are not decoded again (they were checked when first stored). Cells are checked
//!    against their grid and each episode's content is hashed.
//! 3. **Compare** each episode's content (its JSON meaning plus image hashes) with the store:
//!    identical → unchanged, different → refused with what differs.
//! 4. If anything was wrong, report all of it and stop: the staging folder is removed, the
//!    database is untouched.
//! 5. **Finish** the new episodes: geodesic distances ([`crate::calib::grid`]) and the
//!    annotators' maps from each step's grid; move staged files to their content-addressed
//!    places; then the store writes the run, images, episodes, steps and frontiers in ONE
//!    transaction ([`crate::store::import`]). A failed transaction removes the files this import
//!    created.
//!
//! Progress is reported through [`Options::progress`]; drawing it is the caller's business.

mod budget;
mod content;
mod decode;
mod files;
mod folder;
mod pool;
mod steps;
pub mod walk;

/// The exclusive file lock imports take turns on (`serve` holds one too).
pub(crate) use files::try_lock;

use crate::provenance::Clock;
use crate::run_format::{Occupancy, Problem, RunErrors};
use crate::store::import::{
    self as stored, DistanceSource, DistanceUpdate, EpisodeRecord, ImageRow, ImportWrite,
};
use crate::store::{DataDir, Store};
use anyhow::Context;
use budget::Budget;
use decode::{ImgDone, ImgJob, StagedImage};
use files::{Staging, Syncer};
use rayon::prelude::*;
use serde::Serialize;
use sha2::{Digest, Sha256};
use std::collections::{HashMap, HashSet};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use steps::{Checked, Generated, StepRefs};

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
    /// Unchanged episodes, imported before `key` and `chosen` were read, whose logged `key`s
    /// and `chosen`s were recorded now (counted in `episodes_unchanged` too).
    pub episodes_identity_recorded: u64,
    /// Computed distances of unchanged episodes rewritten with the current geodesic
    /// (`--recompute-distances`; only those whose value changed).
    pub distances_recomputed: u64,
}

/// What an import reports while it works.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Progress {
    /// A phase starts with `total` units of work (`what` names the unit: `images`, `maps`).
    Begin {
        /// The unit of work.
        what: &'static str,
        /// How many there are.
        total: u64,
    },
    /// One unit of the current phase is done (called from worker threads).
    Advance,
    /// The current phase is over.
    End,
}

/// Receives [`Progress`] from any thread.
pub type ProgressFn = Arc<dyn Fn(Progress) + Send + Sync>;

/// How to import.
#[derive(Clone, Default)]
pub struct Options {
    /// Where the import's time (`runs.imported_at_ms`) comes from.
    pub clock: Clock,
    /// Told how far the import has come; `None` reports nothing.
    pub progress: Option<ProgressFn>,
    /// Compute the distances of already stored (unchanged) episodes again from their grids and
    /// rewrite the computed ones that differ, in the import's transaction. Logged distances,
    /// labels and everything else stay as they are.
    pub recompute_distances: bool,
}

impl Options {
    fn report(&self, p: Progress) {
        if let Some(f) = &self.progress {
            f(p);
        }
    }
}

/// Hex SHA-256 of `bytes`: the name of an image in the content-addressed store.
pub fn sha256_hex(bytes: &[u8]) -> String {
    hex::encode(Sha256::digest(bytes))
}

/// Imports the run folder `run` into the store; all or nothing.
///
/// On validation problems the error is a [`RunErrors`] (downcast it to read every problem) and
/// nothing is written. Importing the same content again is a no-op; changed content for an
/// already imported episode is refused with what differs.
pub async fn import_run(
    store: &Store,
    run: &Path,
    options: &Options,
) -> anyhow::Result<ImportSummary> {
    let data = store.data();
    let t0 = std::time::Instant::now();
    if !run.is_dir() {
        anyhow::bail!("{}: not a folder (expected a run folder)", run.display());
    }
    let known = Arc::new(stored::image_hashes(store).await?);
    let (run_owned, data_owned, known2, opts) = (
        run.to_path_buf(),
        data.clone(),
        known.clone(),
        options.clone(),
    );
    let prepared =
        tokio::task::spawn_blocking(move || {
            pool::run(|| prepare(&run_owned, &data_owned, &known2, &opts))
        })
            .await
            .context("import worker panicked")??;
    tracing::debug!("import: read, validated and staged in {:?}", t0.elapsed());

    // Phase 3: compare with what is stored; from here to the commit, one import at a time.
    let data2 = data.clone();
    let _lock = tokio::task::spawn_blocking(move || files::ImportLock::acquire(&data2))
        .await
        .context("import worker panicked")??;
    let mut problems = Vec::new();
    let existing_run = stored::stored_run(store, &prepared.run.name).await?;
    if let Some((_, sha)) = &existing_run {
        if *sha != prepared.run.run_json_sha256 {
            problems.push(Problem::at(
                "run.json",
                "",
                format!(
                    "differs from run.json of the run {:?} imported before; a run's run.json cannot change",
                    prepared.run.name
                ),
            ));
        }
    }
    let identity_since = stored::identity_kept_since_ms(store).await?;
    let mut new_eps = Vec::new();
    let mut identities = Vec::new();
    let mut unchanged = 0u64;
    let mut recompute = Vec::new();
    for ep in prepared.episodes {
        match stored::stored_content_sha(store, &ep.record.episode_id).await? {
            None => new_eps.push(ep),
            Some(h) if h.content_sha256 == ep.content_sha => {
                unchanged += 1;
                if options.recompute_distances {
                    recompute.push(ep);
                }
            }
            // Stored by a build that did not read `key` and `chosen`, from this very content:
            // not a change; the identity fields are recorded now.
            Some(h)
                if h.imported_at_ms < identity_since
                    && ep.record.has_identity()
                    && h.content_sha256 == content::legacy_sha(&ep.record) =>
            {
                unchanged += 1;
                identities.push((ep.record.clone(), ep.content_sha.clone()));
                if options.recompute_distances {
                    recompute.push(ep);
                }
            }
            Some(_) => {
                let old = stored::stored_episode(store, &ep.record.episode_id).await?;
                problems.push(changed(&ep, &old));
            }
        }
    }
    if !problems.is_empty() {
        return Err(refuse(problems));
    }
    let distances = if recompute.is_empty() {
        Vec::new()
    } else {
        let mut was = Vec::with_capacity(recompute.len());
        for ep in &recompute {
            was.push(stored::stored_episode(store, &ep.record.episode_id).await?);
        }
        let data2 = data.clone();
        tokio::task::spawn_blocking(move || pool::run(|| recomputed_distances(&data2, recompute, &was)))
            .await
            .context("import worker panicked")??
    };
    let mut summary = ImportSummary {
        run: prepared.run.name.clone(),
        episodes_unchanged: unchanged,
        episodes_identity_recorded: identities.len() as u64,
        distances_recomputed: distances.len() as u64,
        ..Default::default()
    };
    if new_eps.is_empty() && identities.is_empty() && distances.is_empty() {
        // Nothing new (also for a copy of an imported run under another folder name).
        return Ok(summary);
    }

    // Phase 5: distances and maps, files in place, one transaction.
    let (data2, staging, staged, known3, opts) = (
        data.clone(),
        prepared.staging,
        prepared.images,
        known.clone(),
        options.clone(),
    );
    let finished = tokio::task::spawn_blocking(move || {
        let r = pool::run(|| finish(&data2, &staging.dir, new_eps, staged, &known3, &opts));
        drop(staging);
        r
    })
    .await
    .context("import worker panicked")??;
    tracing::debug!(
        "import: maps rendered and files placed at {:?}",
        t0.elapsed()
    );

    let write = ImportWrite {
        run: &prepared.run,
        existing_run: existing_run.map(|r| r.0),
        imported_at_ms: options.clock.now_ms(),
        images: &finished.images,
        episodes: &finished.episodes,
        identities: &identities,
        distances: &distances,
    };
    stored::test_pause("staged");
    match stored::write(store, &write).await {
        Ok(images_stored) => summary.images_stored = images_stored,
        Err(e) => {
            for p in &finished.created {
                let _ = std::fs::remove_file(p);
            }
            return Err(anyhow::Error::from(e)
                .context("the import transaction failed; nothing was imported"));
        }
    }
    count(&mut summary, &finished);
    tracing::debug!("import: committed at {:?}", t0.elapsed());
    Ok(summary)
}

/// The refusal of an episode imported before with other content.
fn changed(new: &Checked, old: &EpisodeRecord) -> Problem {
    let diffs = content::diff(old, &new.record);
    Problem::at(
        new.file.clone(),
        "",
        format!(
            "episode {:?} was imported before with different content, refusing to change it: {}",
            new.record.episode_id,
            if diffs.is_empty() {
                "(content hash differs)".to_string()
            } else {
                diffs.join("; ")
            }
        ),
    )
}

/// The refusal: every problem, `run.json` first, then by file (stable within a file).
fn refuse(mut problems: Vec<Problem>) -> anyhow::Error {
    problems.sort_by(|a, b| (a.file != "run.json", &a.file).cmp(&(b.file != "run.json", &b.file)));
    RunErrors { problems }.into()
}

/// The counts of a written import.
fn count(summary: &mut ImportSummary, finished: &Finished) {
    for (ep, _) in &finished.episodes {
        summary.episodes_new += 1;
        for st in &ep.steps {
            summary.steps += 1;
            for f in &st.frontiers {
                summary.frontiers += 1;
                match (f.distance_source, f.distance_m) {
                    (Some(DistanceSource::Logged), _) => summary.distances_logged += 1,
                    (Some(DistanceSource::Computed), Some(_)) => summary.distances_computed += 1,
                    (Some(DistanceSource::Computed), None) => summary.distances_unreachable += 1,
                    (None, _) => {}
                }
            }
        }
    }
    summary.images_deduplicated = finished.refs.saturating_sub(summary.images_stored);
}

/// The computed distances of stored episodes (`was`, in the order of `eps`) that the current
/// geodesic puts elsewhere.
fn recomputed_distances(
    data: &DataDir,
    eps: Vec<Checked>,
    was: &[EpisodeRecord],
) -> anyhow::Result<Vec<DistanceUpdate>> {
    let file_of = |sha: &str| data.image_path(sha);
    let budget = Budget::new(budget::IMPORT_BUDGET_BYTES);
    let per_episode: Vec<anyhow::Result<Vec<DistanceUpdate>>> = eps
        .into_par_iter()
        .zip(was)
        .map(|(mut ep, old)| {
            let mut updates = Vec::new();
            for (step, src) in ep.record.steps.iter_mut().zip(&ep.grids) {
                let Some(src) = src else { continue };
                let _lease = budget.take(src.estimate());
                let grid = steps::load_grid(src, &file_of)?;
                steps::compute_distances(step, &grid);
                let Some(old_step) = old.steps.iter().find(|s| s.step == step.step) else {
                    continue;
                };
                for (f, o) in step.frontiers.iter().zip(&old_step.frontiers) {
                    let computed = o.distance_source == Some(DistanceSource::Computed)
                        && f.distance_source == Some(DistanceSource::Computed);
                    if computed && f.distance_m != o.distance_m {
                        updates.push(DistanceUpdate {
                            episode_id: ep.record.episode_id.clone(),
                            step: step.step,
                            letter: f.letter.clone(),
                            distance_m: f.distance_m,
                        });
                    }
                }
            }
            Ok(updates)
        })
        .collect();
    let mut out = Vec::new();
    for u in per_episode {
        out.extend(u?);
    }
    Ok(out)
}

// ---------------------------------------------------------------------------------------------
// Phases 1 and 2: read, validate, hash and decode.

/// A run read, validated and staged.
struct Prepared {
    run: stored::RunRow,
    episodes: Vec<Checked>,
    images: HashMap<String, StagedImage>,
    staging: Staging,
}

fn prepare(
    run: &Path,
    data: &DataDir,
    known: &HashSet<String>,
    options: &Options,
) -> anyhow::Result<Prepared> {
    let root = std::fs::canonicalize(run)
        .with_context(|| format!("cannot open run folder {}", run.display()))?;
    let mut problems = Vec::new();
    let budget = Budget::new(budget::IMPORT_BUDGET_BYTES);
    let folder = folder::read(&root, &budget, &mut problems)?;
    let episodes = folder.episodes;

    // Resolve image references: one job per distinct file.
    let mut jobs: Vec<ImgJob> = Vec::new();
    let mut job_of_path: HashMap<PathBuf, usize> = HashMap::new();
    let mut refs: Vec<Vec<StepRefs>> = Vec::new();
    for ep in &episodes {
        let dir = root.join("episodes").join(&ep.episode_id);
        let mut ep_refs = Vec::new();
        for st in &ep.steps {
            let mut sr = StepRefs::default();
            let mut resolve =
                |r: &crate::run_format::ImageRef, thumb: bool, grid: bool| -> Option<usize> {
                    match files::resolve_path(&root, &dir, &r.rel) {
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
                                r.json_path.to_string(),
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

    let staging = Staging::create(data, options.clock.now_ms())?;
    options.report(Progress::Begin {
        what: "images",
        total: jobs.len() as u64,
    });
    let syncer = Syncer::new(8);
    let results: Vec<Result<ImgDone, String>> = jobs
        .par_iter()
        .enumerate()
        .map(|(i, job)| {
            let r = decode::process_image(i, job, known, &staging.dir, &syncer, &budget);
            options.report(Progress::Advance);
            r
        })
        .collect();
    options.report(Progress::End);
    syncer.finish().context("cannot stage the images")?;

    // Report image problems at every JSON path that uses the image.
    for (ep, ep_refs) in episodes.iter().zip(&refs) {
        for (st, sr) in ep.steps.iter().zip(ep_refs) {
            let mut check = |job: Option<usize>, r: &crate::run_format::ImageRef| {
                if let Some(Err(m)) = job.map(|j| &results[j]) {
                    problems.push(Problem::at(
                        ep.file.clone(),
                        r.json_path.to_string(),
                        format!("{:?}: {m}", r.rel),
                    ));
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

    // The records (cells checked against their grid, content hashed).
    let mut checked = Vec::new();
    for (ep, ep_refs) in episodes.into_iter().zip(&refs) {
        match steps::check_episode(ep, ep_refs, &results) {
            Ok(c) => checked.push(c),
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
        run: folder.run,
        episodes: checked,
        images,
        staging,
    })
}

// ---------------------------------------------------------------------------------------------
// Phase 5: distances, maps, files.

/// New episodes ready for the transaction, with the files they need in place.
struct Finished {
    episodes: Vec<(EpisodeRecord, String)>,
    images: Vec<ImageRow>,
    /// Files this import created in the store (removed if the transaction fails).
    created: Vec<PathBuf>,
    /// Image references of the new episodes.
    refs: u64,
}

/// What one step's finishing produced.
struct StepFiles {
    map: Option<Generated>,
    occupancy: Option<Generated>,
}

fn finish(
    data: &DataDir,
    staging: &Path,
    mut eps: Vec<Checked>,
    staged: HashMap<String, StagedImage>,
    known: &HashSet<String>,
    options: &Options,
) -> anyhow::Result<Finished> {
    // Every step's grid work on all cores: distances, then the map.
    let file_of = |sha: &str| match staged.get(sha) {
        Some(s) => s.original.clone(),
        None => data.image_path(sha),
    };
    let total = eps
        .iter()
        .map(|e| e.grids.iter().flatten().count())
        .sum::<usize>();
    let budget = Budget::new(budget::IMPORT_BUDGET_BYTES);
    options.report(Progress::Begin {
        what: "maps",
        total: total as u64,
    });
    let syncer = Syncer::new(8);
    let outputs: Vec<anyhow::Result<Vec<StepFiles>>> = eps
        .par_iter_mut()
        .enumerate()
        .map(|(e, ep)| {
            ep.record
                .steps
                .iter_mut()
                .zip(&ep.grids)
                .enumerate()
                .map(|(s, (step, src))| {
                    let Some(src) = src else {
                        return Ok(StepFiles {
                            map: None,
                            occupancy: None,
                        });
                    };
                    let _lease = budget.take(src.estimate());
                    let grid = steps::load_grid(src, &file_of)?;
                    steps::compute_distances(step, &grid);
                    let (info, png) = steps::render_map(step, &grid);
                    drop(grid);
                    let map =
                        steps::stage(staging, &format!("map-{e}-{s}.png"), &png, info, &syncer)?;
                    step.map_sha256 = Some(map.sha.clone());
                    let occupancy = match src {
                        steps::GridSource::Rows(g) => Some(steps::stage(
                            staging,
                            &format!("occ-{e}-{s}.png"),
                            &crate::images::grid_to_png(g),
                            crate::images::ImageInfo {
                                mime: "image/png",
                                width: g.cols() as u32,
                                height: g.rows() as u32,
                            },
                            &syncer,
                        )?),
                        steps::GridSource::Png { .. } => None,
                    };
                    options.report(Progress::Advance);
                    Ok(StepFiles {
                        map: Some(map),
                        occupancy,
                    })
                })
                .collect()
        })
        .collect();
    options.report(Progress::End);
    syncer.finish()?;
    let outputs = outputs.into_iter().collect::<anyhow::Result<Vec<_>>>()?;

    let (mut created, mut refs) = (Vec::new(), 0u64);
    let mut shards: HashSet<PathBuf> = HashSet::new();
    let mut placed: HashSet<String> = HashSet::new();
    let mut put = |sha: &str, staged_file: &Path, thumb: Option<&Path>| {
        let dest = data.image_path(sha);
        if files::place(&dest, staged_file)? {
            created.push(dest.clone());
        }
        shards.extend(dest.parent().map(Path::to_path_buf));
        if let Some(tpath) = thumb {
            let tdest = data.thumb_path(sha);
            if files::place(&tdest, tpath)? {
                created.push(tdest.clone());
            }
            shards.extend(tdest.parent().map(Path::to_path_buf));
        }
        anyhow::Ok(())
    };
    let mut rows: Vec<ImageRow> = Vec::new();
    // Staged images used by the new episodes (unchanged episodes' images are already stored).
    for ep in &eps {
        for st in &ep.record.steps {
            let used = st
                .frontiers
                .iter()
                .map(|f| &f.image_sha256)
                .chain(&st.occupancy_sha256)
                .chain(&st.logged_map_sha256);
            for sha in used {
                refs += 1;
                let Some(img) = staged.get(sha) else { continue };
                if !placed.insert(sha.clone()) {
                    continue;
                }
                let thumb = img.thumb.as_ref().map(|t| t.1.as_path());
                put(sha, &img.original, thumb)?;
                rows.push(ImageRow {
                    sha256: sha.clone(),
                    mime: img.info.mime,
                    width: img.info.width,
                    height: img.info.height,
                    size_bytes: img.size,
                    thumb_sha256: img.thumb.as_ref().map(|t| t.0.clone()),
                });
            }
        }
    }
    // Generated images: rendered maps and the PNGs of `rows` grids.
    for step_files in outputs.iter().flatten() {
        refs += step_files.map.is_some() as u64;
        for g in step_files.map.iter().chain(&step_files.occupancy) {
            if known.contains(&g.sha) || !placed.insert(g.sha.clone()) {
                continue;
            }
            put(&g.sha, &g.path, None)?;
            rows.push(ImageRow {
                sha256: g.sha.clone(),
                mime: g.info.mime,
                width: g.info.width,
                height: g.info.height,
                size_bytes: g.size,
                thumb_sha256: None,
            });
        }
    }
    // Make the renames durable before the database points at the files.
    let syncer = Syncer::new(8);
    for dir in shards {
        syncer.push(dir);
    }
    syncer.finish()?;
    rows.sort_by(|a, b| a.sha256.cmp(&b.sha256));
    Ok(Finished {
        episodes: eps.into_iter().map(|c| (c.record, c.content_sha)).collect(),
        images: rows,
        created,
        refs,
    })
}
