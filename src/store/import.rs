//! The storage side of `import` (the pipeline is [`crate::ingest`]): what is already stored
//! (image hashes, a run, an episode's content hash and its rows), and the write of a run's new
//! episodes, all or nothing.
//!
//! The records here are the rows of `episodes`, `steps` and `frontiers` as plain values: ingest
//! builds them from a run folder, this module writes them, and reads them back for the
//! comparison with a re-imported episode.
//!
//! **The write never holds the writer for long.** An import is one logical transaction, but not
//! one turn of the engine's single writer: label saves would queue behind it for as long as it
//! takes. Its rows are first *staged*, a few thousand per turn, into `TEMP` tables of the writer's
//! connection (outside the database file: nothing to sync, invisible to every reader and to any
//! other connection); a last turn moves them into the real tables with one `INSERT ... SELECT`
//! per table (ids assigned in the order the rows were staged) and drops the staging tables, in
//! one transaction. Killed or failed at any point before that last commit, the store holds
//! nothing of the import (the staging tables die with the connection, or are dropped).

use super::sql_types::columns;
use super::{Store, StoreError};
use crate::store::engine::Durability;
use rusqlite::{Connection, OptionalExtension, params};
use std::collections::HashSet;

/// Where a frontier's distance came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DistanceSource {
    /// Logged by the agent (`distance_m` in the run), used as is.
    Logged,
    /// Computed at import from the occupancy grid (a NULL distance: unreachable).
    Computed,
}

impl DistanceSource {
    /// The value of the `frontiers.distance_source` column.
    pub fn as_str(self) -> &'static str {
        match self {
            DistanceSource::Logged => "logged",
            DistanceSource::Computed => "computed",
        }
    }

    fn parse(s: &str) -> Option<Self> {
        match s {
            "logged" => Some(DistanceSource::Logged),
            "computed" => Some(DistanceSource::Computed),
            _ => None,
        }
    }
}

/// An episode as stored: a row of `episodes` with its steps.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeRecord {
    /// The logger's episode id (globally unique).
    pub episode_id: String,
    /// The scene.
    pub scene_id: Option<String>,
    /// The question.
    pub question: String,
    /// The reference answer (never shown to annotators).
    pub answer: Option<String>,
    /// The category.
    pub category: Option<String>,
    /// The steps, by step number.
    pub steps: Vec<StepRecord>,
}

/// A row of `steps` with its frontiers.
#[derive(Debug, Clone, PartialEq)]
pub struct StepRecord {
    /// The step number.
    pub step: u32,
    /// The agent's cell `[row, col]`.
    pub agent: Option<[usize; 2]>,
    /// Past agent cells (empty: none logged).
    pub trajectory: Vec<[usize; 2]>,
    /// Metres per occupancy cell.
    pub resolution_m: Option<f64>,
    /// The occupancy grid as an 8-bit grey PNG.
    pub occupancy_sha256: Option<String>,
    /// The map rendered for annotators.
    pub map_sha256: Option<String>,
    /// The logger's own map.
    pub logged_map_sha256: Option<String>,
    /// The frontier the logged agent went to: `None` when not logged, `Some(None)` when logged
    /// as `null`, else its letter (`steps.chosen_logged`, `steps.chosen`). Never shown to
    /// annotators.
    pub chosen: Option<Option<String>>,
    /// The frontiers, in the logger's order.
    pub frontiers: Vec<FrontierRecord>,
}

/// A row of `frontiers`.
#[derive(Debug, Clone, PartialEq)]
pub struct FrontierRecord {
    /// The id shown to the VLM.
    pub letter: String,
    /// The snapshot.
    pub image_sha256: String,
    /// The cell `[row, col]`.
    pub cell: Option<[usize; 2]>,
    /// The logit, when the step logged logits.
    pub logit: Option<f64>,
    /// The confidence, when the step logged confidences.
    pub confidence: Option<f64>,
    /// The step score, in (0, 1].
    pub score: f64,
    /// The distance in metres (NULL: unknown or unreachable).
    pub distance_m: Option<f64>,
    /// Where the distance came from (NULL: no distance could be had).
    pub distance_source: Option<DistanceSource>,
    /// The logger's key as canonical JSON text (`7`, `"f7"`), when logged.
    pub key_json: Option<String>,
}

impl EpisodeRecord {
    /// True when any step logged `chosen` or any frontier a `key`.
    pub fn has_identity(&self) -> bool {
        self.steps
            .iter()
            .any(|s| s.chosen.is_some() || s.frontiers.iter().any(|f| f.key_json.is_some()))
    }
}

/// A row of `images`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ImageRow {
    /// SHA-256 of the file (hex).
    pub sha256: String,
    /// `image/png` or `image/jpeg`.
    pub mime: &'static str,
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// File size in bytes.
    pub size_bytes: u64,
    /// SHA-256 of its thumbnail, when it has one.
    pub thumb_sha256: Option<String>,
}

/// A run folder's `runs` row.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RunRow {
    /// The run's name (its folder name).
    pub name: String,
    /// `run.json`'s `source`.
    pub source: Option<String>,
    /// `run.json`'s `dataset`.
    pub dataset: Option<String>,
    /// `run.json`'s `notes`.
    pub notes: Option<String>,
    /// SHA-256 of `run.json`.
    pub run_json_sha256: String,
}

/// Everything one import writes.
#[derive(Debug, Clone, Copy)]
pub struct ImportWrite<'a> {
    /// The run; inserted unless `existing_run` names its row.
    pub run: &'a RunRow,
    /// The row id of the run when it was imported before.
    pub existing_run: Option<i64>,
    /// When, as Unix milliseconds (the new run's `imported_at_ms`).
    pub imported_at_ms: i64,
    /// Images the new episodes use (already in place as files); stored ones are skipped.
    pub images: &'a [ImageRow],
    /// The new episodes with their content hashes.
    pub episodes: &'a [(EpisodeRecord, String)],
    /// Stored episodes whose `key` and `chosen` are recorded now (imported before this build
    /// read them), with their new content hashes.
    pub identities: &'a [(EpisodeRecord, String)],
    /// Computed distances of stored frontiers to rewrite (`import --recompute-distances`).
    pub distances: &'a [DistanceUpdate],
}

/// A stored frontier's computed distance, computed again.
#[derive(Debug, Clone, PartialEq)]
pub struct DistanceUpdate {
    /// The episode.
    pub episode_id: String,
    /// The step number.
    pub step: u32,
    /// The frontier's letter.
    pub letter: String,
    /// The new distance (`None`: unreachable).
    pub distance_m: Option<f64>,
}

/// A stored episode's content hash and when its run was first imported.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct StoredHash {
    /// `episodes.content_sha256`.
    pub content_sha256: String,
    /// `runs.imported_at_ms` of its run.
    pub imported_at_ms: i64,
}

/// The SHA-256 of every stored image.
pub async fn image_hashes(store: &Store) -> Result<HashSet<String>, StoreError> {
    store
        .read(|c| {
            c.prepare("SELECT sha256 FROM images")?
                .query_map([], |r| r.get(0))?
                .collect()
        })
        .await
        .map_err(|e| e.context("cannot read the image store"))
}

/// The row id and `run.json` hash of the run of this name, if stored.
pub async fn stored_run(store: &Store, name: &str) -> Result<Option<(i64, String)>, StoreError> {
    let name = name.to_string();
    store
        .read(move |c| {
            c.prepare_cached("SELECT id, run_json_sha256 FROM runs WHERE name = ?")?
                .query_row([name], |r| Ok((r.get(0)?, r.get(1)?)))
                .optional()
        })
        .await
}

/// The content hash of the stored episode with this id, if any.
pub async fn stored_content_sha(
    store: &Store,
    episode_id: &str,
) -> Result<Option<StoredHash>, StoreError> {
    let episode_id = episode_id.to_string();
    store
        .read(move |c| {
            c.prepare_cached(
                "SELECT e.content_sha256, r.imported_at_ms FROM episodes e \
                 JOIN runs r ON r.id = e.run_id WHERE e.episode_id = ?",
            )?
            .query_row(
                [episode_id],
                columns!(StoredHash {
                    content_sha256,
                    imported_at_ms
                }),
            )
            .optional()
        })
        .await
}

/// When this store started keeping `key` and `chosen` (migration 0005), as Unix milliseconds
/// (whole seconds, as SQLite records it); read from the migration history when the store was
/// opened.
pub async fn identity_kept_since_ms(store: &Store) -> Result<i64, StoreError> {
    store
        .inner
        .identity_since_ms
        .ok_or_else(|| StoreError::refused("the store's schema lacks migration 0005"))
}

struct StepRow {
    id: i64,
    step: i64,
    agent_row: Option<i64>,
    agent_col: Option<i64>,
    trajectory_json: Option<String>,
    resolution_m: Option<f64>,
    occupancy_sha256: Option<String>,
    map_sha256: Option<String>,
    logged_map_sha256: Option<String>,
    chosen_logged: bool,
    chosen: Option<String>,
}

struct FrontierRow {
    letter: String,
    image_sha256: String,
    cell_row: Option<i64>,
    cell_col: Option<i64>,
    logit: Option<f64>,
    confidence: Option<f64>,
    score: f64,
    distance_m: Option<f64>,
    distance_source: Option<String>,
    key_json: Option<String>,
}

fn pair(r: Option<i64>, c: Option<i64>) -> Option<[usize; 2]> {
    Some([r? as usize, c? as usize])
}

/// The stored episode with this id (which must exist), steps by number.
pub async fn stored_episode(store: &Store, episode_id: &str) -> Result<EpisodeRecord, StoreError> {
    let episode_id = episode_id.to_string();
    store.read(move |c| episode_in(c, episode_id)).await
}

/// [`stored_episode`] inside the caller's read transaction (one snapshot for all its rows).
fn episode_in(c: &Connection, episode_id: String) -> rusqlite::Result<EpisodeRecord> {
    type Head = (i64, Option<String>, String, Option<String>, Option<String>);
    let (id, scene_id, question, answer, category): Head = c
        .prepare_cached(
            "SELECT id, scene_id, question, answer, category FROM episodes WHERE episode_id = ?",
        )?
        .query_row([&episode_id], |r| {
            Ok((r.get(0)?, r.get(1)?, r.get(2)?, r.get(3)?, r.get(4)?))
        })?;
    let rows: Vec<StepRow> = c
        .prepare_cached(
            "SELECT id, step, agent_row, agent_col, trajectory_json, resolution_m, \
             occupancy_sha256, map_sha256, logged_map_sha256, chosen_logged, chosen \
             FROM steps WHERE episode_id = ? ORDER BY step",
        )?
        .query_map(
            [id],
            columns!(StepRow {
                id,
                step,
                agent_row,
                agent_col,
                trajectory_json,
                resolution_m,
                occupancy_sha256,
                map_sha256,
                logged_map_sha256,
                chosen_logged,
                chosen
            }),
        )?
        .collect::<rusqlite::Result<_>>()?;
    let mut frontiers = c.prepare_cached(
        "SELECT letter, image_sha256, cell_row, cell_col, logit, confidence, score, \
         distance_m, distance_source, key_json FROM frontiers WHERE step_id = ? \
         ORDER BY position",
    )?;
    let mut steps = Vec::with_capacity(rows.len());
    for s in rows {
        let fs: Vec<FrontierRow> = frontiers
            .query_map(
                [s.id],
                columns!(FrontierRow {
                    letter,
                    image_sha256,
                    cell_row,
                    cell_col,
                    logit,
                    confidence,
                    score,
                    distance_m,
                    distance_source,
                    key_json
                }),
            )?
            .collect::<rusqlite::Result<_>>()?;
        steps.push(StepRecord {
            step: s.step as u32,
            agent: pair(s.agent_row, s.agent_col),
            trajectory: s
                .trajectory_json
                .as_deref()
                .and_then(|t| serde_json::from_str(t).ok())
                .unwrap_or_default(),
            resolution_m: s.resolution_m,
            occupancy_sha256: s.occupancy_sha256,
            map_sha256: s.map_sha256,
            logged_map_sha256: s.logged_map_sha256,
            chosen: s.chosen_logged.then_some(s.chosen),
            frontiers: fs
                .into_iter()
                .map(|f| FrontierRecord {
                    letter: f.letter,
                    image_sha256: f.image_sha256,
                    cell: pair(f.cell_row, f.cell_col),
                    logit: f.logit,
                    confidence: f.confidence,
                    score: f.score,
                    distance_m: f.distance_m,
                    distance_source: f.distance_source.as_deref().and_then(DistanceSource::parse),
                    key_json: f.key_json,
                })
                .collect(),
        });
    }
    Ok(EpisodeRecord {
        episode_id,
        scene_id,
        question,
        answer,
        category,
        steps,
    })
}

/// The environment variable naming the import phase [`test_pause`] stops at (debug builds only).
#[cfg_attr(not(debug_assertions), allow(dead_code))]
pub const TEST_PAUSE_VAR: &str = "PTP_TEST_PAUSE_AT";

/// A test-only pause point: in a debug build, when `PTP_TEST_PAUSE_AT` names `phase`, prints
/// `ptp-test: import paused at PHASE` on stderr and waits to be killed, so the reliability
/// suite kills an import deliberately in that phase (`staged`: files in place, nothing written
/// yet; `write`: the first rows staged, the run not in the database; `commit`: every row written
/// inside the last transaction, the commit next; `committed`: just after the commit). Release
/// builds compile it to nothing.
pub fn test_pause(phase: &str) {
    #[cfg(debug_assertions)]
    if std::env::var(TEST_PAUSE_VAR).as_deref() == Ok(phase) {
        eprintln!("ptp-test: import paused at {phase}");
        loop {
            std::thread::sleep(std::time::Duration::from_secs(3600));
        }
    }
    #[cfg(not(debug_assertions))]
    let _ = phase;
}

/// Rows staged per turn of the writer: a few milliseconds of it each.
const STAGE_ROWS: usize = 2_000;

/// The staging tables, on the writer's connection (`TEMP`: invisible to every other connection,
/// never in the database file). `seq` keeps the order rows were staged in, which is the order
/// they get their ids in.
const STAGE_TABLES: &str = "
    DROP TABLE IF EXISTS temp.import_images;
    DROP TABLE IF EXISTS temp.import_episodes;
    DROP TABLE IF EXISTS temp.import_steps;
    DROP TABLE IF EXISTS temp.import_frontiers;
    CREATE TEMP TABLE import_images (seq INTEGER PRIMARY KEY, sha256, mime, width, height,
        size_bytes, thumb_sha256);
    CREATE TEMP TABLE import_episodes (seq INTEGER PRIMARY KEY, episode_id, scene_id, question,
        answer, category, content_sha256);
    CREATE TEMP TABLE import_steps (seq INTEGER PRIMARY KEY, episode_id, step, agent_row,
        agent_col, trajectory_json, resolution_m, occupancy_sha256, map_sha256,
        logged_map_sha256, chosen_logged, chosen);
    CREATE TEMP TABLE import_frontiers (seq INTEGER PRIMARY KEY, episode_id, step, position,
        letter, image_sha256, cell_row, cell_col, logit, confidence, score, distance_m,
        distance_source, key_json);";

const DROP_STAGE_TABLES: &str = "
    DROP TABLE IF EXISTS temp.import_images;
    DROP TABLE IF EXISTS temp.import_episodes;
    DROP TABLE IF EXISTS temp.import_steps;
    DROP TABLE IF EXISTS temp.import_frontiers;";

/// The staging tables of one import: dropped by a last write when the import does not finish
/// (an error, or the import's task dropped), so they never outlive it.
struct Staging<'a> {
    store: &'a Store,
    done: bool,
}

impl Drop for Staging<'_> {
    fn drop(&mut self) {
        if !self.done {
            // Queued at once (the answer is not awaited): the writer drops the tables next.
            drop(self.store.engine().write_as(Durability::Soft, |c, _| {
                c.execute_batch(DROP_STAGE_TABLES).map_err(StoreError::from)
            }));
        }
    }
}

/// One turn's worth of rows to stage.
#[derive(Default)]
struct Chunk {
    images: Vec<ImageRow>,
    episodes: Vec<(EpisodeRecord, String)>,
    rows: usize,
}

/// Stages a chunk inside a write of the engine (staging tables only).
fn stage_in(c: &Connection, chunk: &Chunk) -> rusqlite::Result<()> {
    let mut image = c.prepare_cached(
        "INSERT INTO temp.import_images (sha256, mime, width, height, size_bytes, thumb_sha256) \
         VALUES (?, ?, ?, ?, ?, ?)",
    )?;
    for img in &chunk.images {
        image.execute(params![
            img.sha256,
            img.mime,
            i64::from(img.width),
            i64::from(img.height),
            img.size_bytes as i64,
            img.thumb_sha256
        ])?;
    }
    let mut episode = c.prepare_cached(
        "INSERT INTO temp.import_episodes (episode_id, scene_id, question, answer, category, \
         content_sha256) VALUES (?, ?, ?, ?, ?, ?)",
    )?;
    let mut step = c.prepare_cached(
        "INSERT INTO temp.import_steps (episode_id, step, agent_row, agent_col, trajectory_json, \
         resolution_m, occupancy_sha256, map_sha256, logged_map_sha256, chosen_logged, chosen) \
         VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
    )?;
    let mut frontier = c.prepare_cached(
        "INSERT INTO temp.import_frontiers (episode_id, step, position, letter, image_sha256, \
         cell_row, cell_col, logit, confidence, score, distance_m, distance_source, key_json) \
         VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
    )?;
    for (ep, content_sha) in &chunk.episodes {
        episode.execute(params![
            ep.episode_id,
            ep.scene_id,
            ep.question,
            ep.answer,
            ep.category,
            content_sha
        ])?;
        for st in &ep.steps {
            let traj = (!st.trajectory.is_empty())
                .then(|| serde_json::to_string(&st.trajectory).expect("serialisable"));
            step.execute(params![
                ep.episode_id,
                i64::from(st.step),
                st.agent.map(|a| a[0] as i64),
                st.agent.map(|a| a[1] as i64),
                traj,
                st.resolution_m,
                st.occupancy_sha256,
                st.map_sha256,
                st.logged_map_sha256,
                st.chosen.is_some(),
                st.chosen.as_ref().and_then(Option::as_ref)
            ])?;
            for (pos, f) in st.frontiers.iter().enumerate() {
                frontier.execute(params![
                    ep.episode_id,
                    i64::from(st.step),
                    pos as i64,
                    f.letter,
                    f.image_sha256,
                    f.cell.map(|c| c[0] as i64),
                    f.cell.map(|c| c[1] as i64),
                    f.logit,
                    f.confidence,
                    f.score,
                    f.distance_m,
                    f.distance_source.map(DistanceSource::as_str),
                    f.key_json
                ])?;
            }
        }
    }
    Ok(())
}

/// What the last turn writes besides the staged rows.
struct Finish {
    run: RunRow,
    existing_run: Option<i64>,
    imported_at_ms: i64,
    any_episode: bool,
    identities: Vec<(EpisodeRecord, String)>,
    distances: Vec<DistanceUpdate>,
}

/// The last turn: the staged rows into the real tables, the stored episodes' updates, the
/// staging tables dropped; one transaction. Returns how many image rows were added.
fn finish_in(c: &Connection, f: &Finish) -> Result<u64, StoreError> {
    let run_id = match f.existing_run {
        Some(id) => id,
        // Only stored episodes updated (e.g. from a copy of a stored run): no run to add.
        None if !f.any_episode => 0,
        None => c
            .prepare_cached(
                "INSERT INTO runs (name, source, dataset, notes, run_json_sha256, \
                 imported_at_ms) VALUES (?, ?, ?, ?, ?, ?) RETURNING id",
            )?
            .query_row(
                params![
                    f.run.name,
                    f.run.source,
                    f.run.dataset,
                    f.run.notes,
                    f.run.run_json_sha256,
                    f.imported_at_ms
                ],
                |r| r.get(0),
            )?,
    };
    let images_stored = c.execute(
        "INSERT OR IGNORE INTO images (sha256, mime, width, height, size_bytes, thumb_sha256) \
         SELECT sha256, mime, width, height, size_bytes, thumb_sha256 FROM temp.import_images \
         ORDER BY seq",
        [],
    )?;
    c.execute(
        "INSERT INTO episodes (run_id, episode_id, scene_id, question, answer, category, \
         content_sha256) SELECT ?, episode_id, scene_id, question, answer, category, \
         content_sha256 FROM temp.import_episodes ORDER BY seq",
        [run_id],
    )?;
    c.execute(
        "INSERT INTO steps (episode_id, step, agent_row, agent_col, trajectory_json, \
         resolution_m, occupancy_sha256, map_sha256, logged_map_sha256, chosen_logged, chosen) \
         SELECT e.id, s.step, s.agent_row, s.agent_col, s.trajectory_json, s.resolution_m, \
         s.occupancy_sha256, s.map_sha256, s.logged_map_sha256, s.chosen_logged, s.chosen \
         FROM temp.import_steps s JOIN main.episodes e ON e.episode_id = s.episode_id \
         ORDER BY s.seq",
        [],
    )?;
    c.execute(
        "INSERT INTO frontiers (step_id, position, letter, image_sha256, cell_row, cell_col, \
         logit, confidence, score, distance_m, distance_source, key_json) \
         SELECT st.id, f.position, f.letter, f.image_sha256, f.cell_row, f.cell_col, f.logit, \
         f.confidence, f.score, f.distance_m, f.distance_source, f.key_json \
         FROM temp.import_frontiers f JOIN main.episodes e ON e.episode_id = f.episode_id \
         JOIN main.steps st ON st.episode_id = e.id AND st.step = f.step ORDER BY f.seq",
        [],
    )?;
    for (ep, content_sha) in &f.identities {
        record_identity(c, ep, content_sha)?;
    }
    let mut distance = c.prepare_cached(
        // Only computed distances: a logged one is the agent's and is never rewritten. Labels
        // live in their own table and are not touched.
        "UPDATE frontiers SET distance_m = ? WHERE distance_source = 'computed' AND letter = ? \
           AND step_id = (SELECT s.id FROM steps s JOIN episodes e ON e.id = s.episode_id \
                           WHERE e.episode_id = ? AND s.step = ?)",
    )?;
    for d in &f.distances {
        distance.execute(params![
            d.distance_m,
            d.letter,
            d.episode_id,
            i64::from(d.step)
        ])?;
    }
    c.execute_batch(DROP_STAGE_TABLES)?;
    test_pause("commit");
    Ok(images_stored as u64)
}

/// Writes a run's new episodes, all or nothing (see the module docs: staged in several short
/// turns of the writer, made visible by one last transaction); returns how many image rows were
/// added.
///
/// Everything the schema checks was validated before; the one constraint left to fire is a
/// UNIQUE one when another import stored the same run or episode since this one compared, which
/// is reported as such (never as a raw database error).
pub async fn write(store: &Store, w: &ImportWrite<'_>) -> Result<u64, StoreError> {
    // The staging tables are the writer's: one import at a time stages into them.
    let _slot = store.inner.import_slot.lock().await;
    let mut staging = Staging { store, done: false };
    store
        .write_soft(|c, _| c.execute_batch(STAGE_TABLES))
        .await
        .map_err(|e| e.context("cannot stage the import"))?;
    let mut chunk = Chunk::default();
    let mut turns = 0usize;
    for img in w.images {
        chunk.images.push(img.clone());
        chunk.rows += 1;
        if chunk.rows >= STAGE_ROWS {
            stage(store, std::mem::take(&mut chunk), &mut turns).await?;
        }
    }
    for (ep, sha) in w.episodes {
        chunk.rows += 1 + ep
            .steps
            .iter()
            .map(|s| 1 + s.frontiers.len())
            .sum::<usize>();
        chunk.episodes.push((ep.clone(), sha.clone()));
        if chunk.rows >= STAGE_ROWS {
            stage(store, std::mem::take(&mut chunk), &mut turns).await?;
        }
    }
    if chunk.rows > 0 {
        stage(store, chunk, &mut turns).await?;
    }
    let finish = Finish {
        run: w.run.clone(),
        existing_run: w.existing_run,
        imported_at_ms: w.imported_at_ms,
        any_episode: !w.episodes.is_empty(),
        identities: w.identities.to_vec(),
        distances: w.distances.to_vec(),
    };
    let name = w.run.name.clone();
    let written = store
        .engine()
        .write(move |c, _| finish_in(c, &finish))
        .await;
    staging.done = written.is_ok();
    match written {
        Err(e) if e.is_unique_violation() => Err(StoreError::refused(format!(
            "another import stored run {name:?} or some of its episodes while this one ran; \
             nothing was imported by this one (import again: what the other stored is then \
             found unchanged)"
        ))),
        Err(e) => Err(e.context("cannot commit the import")),
        Ok(n) => {
            test_pause("committed");
            Ok(n)
        }
    }
}

/// Stages one chunk as one turn of the writer (after the first, the `write` pause point).
async fn stage(store: &Store, chunk: Chunk, turns: &mut usize) -> Result<(), StoreError> {
    store
        .write_soft(move |c, _| stage_in(c, &chunk))
        .await
        .map_err(|e| e.context("cannot stage the import"))?;
    *turns += 1;
    if *turns == 1 {
        test_pause("write");
    }
    Ok(())
}

/// Records the `key`s and `chosen`s of a stored episode that has none, and its new content
/// hash (inside the last turn of the import).
fn record_identity(c: &Connection, ep: &EpisodeRecord, content_sha: &str) -> rusqlite::Result<()> {
    let eid: i64 = c
        .prepare_cached("SELECT id FROM episodes WHERE episode_id = ?")?
        .query_row([&ep.episode_id], |r| r.get(0))?;
    for st in &ep.steps {
        let sid: i64 = c
            .prepare_cached("SELECT id FROM steps WHERE episode_id = ? AND step = ?")?
            .query_row(params![eid, i64::from(st.step)], |r| r.get(0))?;
        c.prepare_cached("UPDATE steps SET chosen_logged = ?, chosen = ? WHERE id = ?")?
            .execute(params![
                st.chosen.is_some(),
                st.chosen.as_ref().and_then(Option::as_ref),
                sid
            ])?;
        for f in &st.frontiers {
            c.prepare_cached("UPDATE frontiers SET key_json = ? WHERE step_id = ? AND letter = ?")?
                .execute(params![f.key_json, sid, f.letter])?;
        }
    }
    c.prepare_cached("UPDATE episodes SET content_sha256 = ? WHERE id = ?")?
        .execute(params![content_sha, eid])?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::store::DataDir;

    /// An import of `episodes` × 10 steps × 8 frontiers (all on one image), about 90 rows per
    /// episode.
    fn episodes(n: usize) -> Vec<(EpisodeRecord, String)> {
        (0..n)
            .map(|e| {
                let steps = (0..10)
                    .map(|s| StepRecord {
                        step: s,
                        agent: Some([1, 2]),
                        trajectory: vec![[1, 1], [1, 2]],
                        resolution_m: Some(0.1),
                        occupancy_sha256: None,
                        map_sha256: None,
                        logged_map_sha256: None,
                        chosen: Some(Some("A".into())),
                        frontiers: (0..8)
                            .map(|f| FrontierRecord {
                                letter: ((b'A' + f) as char).to_string(),
                                image_sha256: "aa".into(),
                                cell: Some([3, usize::from(f)]),
                                logit: Some(f64::from(f)),
                                confidence: None,
                                score: 1.0 / (1.0 + f64::from(f)),
                                distance_m: Some(2.5),
                                distance_source: Some(DistanceSource::Logged),
                                key_json: Some(format!("{f}")),
                            })
                            .collect(),
                    })
                    .collect();
                let ep = EpisodeRecord {
                    episode_id: format!("ep{e:03}"),
                    scene_id: None,
                    question: "where?".into(),
                    answer: None,
                    category: None,
                    steps,
                };
                (ep, format!("sha{e}"))
            })
            .collect()
    }

    /// A long import is staged in many short turns of the writer: other writes keep committing
    /// between them, and no reader sees part of the run.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_long_import_takes_turns_with_other_writes_and_appears_whole() {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(&DataDir::new(dir.path().join("data")))
            .await
            .unwrap();
        store
            .raw_execute("CREATE TABLE kv (k INTEGER PRIMARY KEY)", ())
            .await
            .unwrap();
        let run = RunRow {
            name: "long".into(),
            source: None,
            dataset: None,
            notes: None,
            run_json_sha256: "x".into(),
        };
        let images = [ImageRow {
            sha256: "aa".into(),
            mime: "image/png",
            width: 1,
            height: 1,
            size_bytes: 1,
            thumb_sha256: None,
        }];
        let eps = episodes(300);
        let importing = {
            let store = store.clone();
            tokio::spawn(async move {
                let w = ImportWrite {
                    run: &run,
                    existing_run: None,
                    imported_at_ms: 1,
                    images: &images,
                    episodes: &eps,
                    identities: &[],
                    distances: &[],
                };
                write(&store, &w).await
            })
        };
        // A reader watching the store, and a writer writing, while the import runs.
        let reading = {
            let store = store.clone();
            let importing = importing.abort_handle();
            tokio::spawn(async move {
                let mut partial = 0;
                while !importing.is_finished() {
                    let seen: i64 = store
                        .read(|c| c.query_row("SELECT count(*) FROM frontiers", [], |r| r.get(0)))
                        .await
                        .unwrap();
                    if seen != 0 && seen != 300 * 10 * 8 {
                        partial += 1;
                    }
                }
                partial
            })
        };
        // Each of these writes runs on the writer's connection, which holds the staging tables:
        // it sees how many frontiers are staged at that moment.
        let mut staged_seen = Vec::new();
        while !importing.is_finished() {
            let staged = store
                .write(|c, _| {
                    let staging: bool = c.query_row(
                        "SELECT count(*) > 0 FROM temp.sqlite_master WHERE name = 'import_frontiers'",
                        [],
                        |r| r.get(0),
                    )?;
                    c.execute("INSERT INTO kv (k) VALUES (NULL)", [])?;
                    if !staging {
                        return Ok(None);
                    }
                    c.query_row("SELECT count(*) FROM temp.import_frontiers", [], |r| {
                        r.get::<_, i64>(0)
                    })
                    .map(Some)
                })
                .await
                .unwrap();
            staged_seen.extend(staged);
        }
        let partial = reading.await.unwrap();
        assert_eq!(importing.await.unwrap().unwrap(), 1);
        // Other writes committed while the import was part-way staged: it never held the
        // writer for all of its rows at once.
        let total = 300 * 10 * 8;
        assert!(
            staged_seen.iter().any(|n| *n > 0 && *n < total),
            "no write ran between the import's staging turns: {staged_seen:?}"
        );
        assert_eq!(partial, 0, "a reader saw part of the import");
        let s = store.status(2).await.unwrap();
        assert_eq!(
            (s.runs, s.episodes, s.steps, s.frontiers),
            (1, 300, 3000, 24000)
        );
        let staged: i64 = store
            .raw_scalar("SELECT count(*) FROM temp.sqlite_master", ())
            .await
            .unwrap();
        assert_eq!(staged, 0, "the staging tables are dropped");
    }
}
