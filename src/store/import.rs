//! The storage side of `import` (the pipeline is [`crate::ingest`]): what is already stored
//! (image hashes, a run, an episode's content hash and its rows), and the ONE transaction that
//! writes a run's new episodes.
//!
//! The records here are the rows of `episodes`, `steps` and `frontiers` as plain values: ingest
//! builds them from a run folder, this module writes them, and reads them back for the
//! comparison with a re-imported episode.

use super::Store;
use anyhow::Context;
use sqlx::SqlitePool;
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
#[derive(Debug, Clone, PartialEq, Eq, sqlx::FromRow)]
pub struct StoredHash {
    /// `episodes.content_sha256`.
    pub content_sha256: String,
    /// `runs.imported_at_ms` of its run.
    pub imported_at_ms: i64,
}

/// The SHA-256 of every stored image.
pub async fn image_hashes(store: &Store) -> anyhow::Result<HashSet<String>> {
    let pool = store.pool();
    Ok(sqlx::query_scalar::<_, String>("SELECT sha256 FROM images")
        .fetch_all(pool)
        .await
        .context("cannot read the image store")?
        .into_iter()
        .collect())
}

/// The row id and `run.json` hash of the run of this name, if stored.
pub async fn stored_run(store: &Store, name: &str) -> anyhow::Result<Option<(i64, String)>> {
    let pool = store.pool();
    Ok(
        sqlx::query_as("SELECT id, run_json_sha256 FROM runs WHERE name = ?")
            .bind(name)
            .fetch_optional(pool)
            .await?,
    )
}

/// The content hash of the stored episode with this id, if any.
pub async fn stored_content_sha(
    store: &Store,
    episode_id: &str,
) -> anyhow::Result<Option<StoredHash>> {
    let pool = store.pool();
    Ok(sqlx::query_as(
        "SELECT e.content_sha256, r.imported_at_ms FROM episodes e JOIN runs r ON r.id = e.run_id \
          WHERE e.episode_id = ?",
    )
    .bind(episode_id)
    .fetch_optional(pool)
    .await?)
}

/// When this store started keeping `key` and `chosen` (migration 0005), as Unix milliseconds
/// (whole seconds, as SQLite records it).
pub async fn identity_kept_since_ms(store: &Store) -> anyhow::Result<i64> {
    let pool = store.pool();
    let at: Option<i64> = sqlx::query_scalar(
        "SELECT CAST(strftime('%s', installed_on) AS INTEGER) * 1000 FROM _sqlx_migrations \
          WHERE version = 5",
    )
    .fetch_optional(pool)
    .await?
    .flatten();
    at.context("the store's schema lacks migration 0005")
}

#[derive(sqlx::FromRow)]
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

#[derive(sqlx::FromRow)]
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
pub async fn stored_episode(store: &Store, episode_id: &str) -> anyhow::Result<EpisodeRecord> {
    let pool = store.pool();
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
    let rows: Vec<StepRow> = sqlx::query_as(
        "SELECT id, step, agent_row, agent_col, trajectory_json, resolution_m, occupancy_sha256, \
         map_sha256, logged_map_sha256, chosen_logged, chosen FROM steps WHERE episode_id = ? \
         ORDER BY step",
    )
    .bind(id)
    .fetch_all(pool)
    .await?;
    let mut steps = Vec::with_capacity(rows.len());
    for s in rows {
        let fs: Vec<FrontierRow> = sqlx::query_as(
            "SELECT letter, image_sha256, cell_row, cell_col, logit, confidence, score, \
             distance_m, distance_source, key_json FROM frontiers WHERE step_id = ? \
             ORDER BY position",
        )
        .bind(s.id)
        .fetch_all(pool)
        .await?;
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
        episode_id: episode_id.to_string(),
        scene_id,
        question,
        answer,
        category,
        steps,
    })
}

/// Writes a run's new episodes in ONE transaction; returns how many image rows were added.
///
/// Everything the schema checks was validated before; the one constraint left to fire is a
/// UNIQUE one when another import stored the same run or episode since this one compared, which
/// is reported as such (never as a raw database error).
pub async fn write(store: &Store, w: &ImportWrite<'_>) -> anyhow::Result<u64> {
    let pool = store.pool();
    match write_tx(pool, w).await {
        Err(e) if is_unique_violation(&e) => Err(anyhow::anyhow!(
            "another import stored run {:?} or some of its episodes while this one ran; \
             nothing was imported by this one (import again: what the other stored is then \
             found unchanged)",
            w.run.name
        )),
        r => r,
    }
}

fn is_unique_violation(e: &anyhow::Error) -> bool {
    e.chain().any(|c| {
        c.downcast_ref::<sqlx::Error>()
            .and_then(|e| e.as_database_error())
            .is_some_and(|d| d.is_unique_violation())
    })
}

/// The environment variable naming the import phase [`test_pause`] stops at (debug builds only).
pub const TEST_PAUSE_VAR: &str = "PTP_TEST_PAUSE_AT";

/// A test-only pause point: in a debug build, when `PTP_TEST_PAUSE_AT` names `phase`, prints
/// `ptp-test: import paused at PHASE` on stderr and waits to be killed, so the reliability
/// suite kills an import deliberately in that phase (`staged`: files in place, nothing written
/// yet; `write`: inside the transaction, rows written; `commit`: every row written, the commit
/// next; `committed`: just after the commit). Release builds compile it to nothing.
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

async fn write_tx(pool: &SqlitePool, w: &ImportWrite<'_>) -> anyhow::Result<u64> {
    let mut tx = pool.begin().await?;
    let run_id = match w.existing_run {
        Some(id) => id,
        // Only stored episodes updated (e.g. from a copy of a stored run): no run to add.
        None if w.episodes.is_empty() => 0,
        None => sqlx::query(
            "INSERT INTO runs (name, source, dataset, notes, run_json_sha256, imported_at_ms) \
             VALUES (?, ?, ?, ?, ?, ?)",
        )
        .bind(&w.run.name)
        .bind(&w.run.source)
        .bind(&w.run.dataset)
        .bind(&w.run.notes)
        .bind(&w.run.run_json_sha256)
        .bind(w.imported_at_ms)
        .execute(&mut *tx)
        .await
        .context("cannot insert the run")?
        .last_insert_rowid(),
    };
    let mut images_stored = 0;
    for img in w.images {
        let r = sqlx::query(
            "INSERT OR IGNORE INTO images (sha256, mime, width, height, size_bytes, thumb_sha256) \
             VALUES (?, ?, ?, ?, ?, ?)",
        )
        .bind(&img.sha256)
        .bind(img.mime)
        .bind(img.width as i64)
        .bind(img.height as i64)
        .bind(img.size_bytes as i64)
        .bind(&img.thumb_sha256)
        .execute(&mut *tx)
        .await
        .context("cannot insert an image")?;
        images_stored += r.rows_affected();
    }
    for (i, (ep, content_sha)) in w.episodes.iter().enumerate() {
        if i == 1 {
            test_pause("write");
        }
        let eid = sqlx::query(
            "INSERT INTO episodes (run_id, episode_id, scene_id, question, answer, category, \
             content_sha256) VALUES (?, ?, ?, ?, ?, ?, ?)",
        )
        .bind(run_id)
        .bind(&ep.episode_id)
        .bind(&ep.scene_id)
        .bind(&ep.question)
        .bind(&ep.answer)
        .bind(&ep.category)
        .bind(content_sha)
        .execute(&mut *tx)
        .await
        .with_context(|| format!("cannot insert episode {}", ep.episode_id))?
        .last_insert_rowid();
        for st in &ep.steps {
            let traj = (!st.trajectory.is_empty())
                .then(|| serde_json::to_string(&st.trajectory).expect("serialisable"));
            let sid = sqlx::query(
                "INSERT INTO steps (episode_id, step, agent_row, agent_col, trajectory_json, \
                 resolution_m, occupancy_sha256, map_sha256, logged_map_sha256, chosen_logged, \
                 chosen) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
            )
            .bind(eid)
            .bind(st.step as i64)
            .bind(st.agent.map(|a| a[0] as i64))
            .bind(st.agent.map(|a| a[1] as i64))
            .bind(traj)
            .bind(st.resolution_m)
            .bind(&st.occupancy_sha256)
            .bind(&st.map_sha256)
            .bind(&st.logged_map_sha256)
            .bind(st.chosen.is_some())
            .bind(st.chosen.as_ref().and_then(Option::as_ref))
            .execute(&mut *tx)
            .await?
            .last_insert_rowid();
            for (pos, f) in st.frontiers.iter().enumerate() {
                sqlx::query(
                    "INSERT INTO frontiers (step_id, position, letter, image_sha256, cell_row, \
                     cell_col, logit, confidence, score, distance_m, distance_source, key_json) \
                     VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                )
                .bind(sid)
                .bind(pos as i64)
                .bind(&f.letter)
                .bind(&f.image_sha256)
                .bind(f.cell.map(|c| c[0] as i64))
                .bind(f.cell.map(|c| c[1] as i64))
                .bind(f.logit)
                .bind(f.confidence)
                .bind(f.score)
                .bind(f.distance_m)
                .bind(f.distance_source.map(DistanceSource::as_str))
                .bind(&f.key_json)
                .execute(&mut *tx)
                .await?;
            }
        }
    }
    for (ep, content_sha) in w.identities {
        record_identity(&mut tx, ep, content_sha).await?;
    }
    for d in w.distances {
        // Only computed distances: a logged one is the agent's and is never rewritten. Labels
        // live in their own table and are not touched.
        sqlx::query(
            "UPDATE frontiers SET distance_m = ? WHERE distance_source = 'computed' AND letter = ? \
               AND step_id = (SELECT s.id FROM steps s JOIN episodes e ON e.id = s.episode_id \
                               WHERE e.episode_id = ? AND s.step = ?)",
        )
        .bind(d.distance_m)
        .bind(&d.letter)
        .bind(&d.episode_id)
        .bind(d.step as i64)
        .execute(&mut *tx)
        .await?;
    }
    test_pause("commit");
    tx.commit().await.context("cannot commit the import")?;
    test_pause("committed");
    Ok(images_stored)
}

/// Records the `key`s and `chosen`s of a stored episode that has none, and its new content
/// hash.
async fn record_identity(
    tx: &mut sqlx::SqliteConnection,
    ep: &EpisodeRecord,
    content_sha: &str,
) -> anyhow::Result<()> {
    let eid: i64 = sqlx::query_scalar("SELECT id FROM episodes WHERE episode_id = ?")
        .bind(&ep.episode_id)
        .fetch_one(&mut *tx)
        .await?;
    for st in &ep.steps {
        let sid: i64 = sqlx::query_scalar("SELECT id FROM steps WHERE episode_id = ? AND step = ?")
            .bind(eid)
            .bind(st.step as i64)
            .fetch_one(&mut *tx)
            .await?;
        sqlx::query("UPDATE steps SET chosen_logged = ?, chosen = ? WHERE id = ?")
            .bind(st.chosen.is_some())
            .bind(st.chosen.as_ref().and_then(Option::as_ref))
            .bind(sid)
            .execute(&mut *tx)
            .await?;
        for f in &st.frontiers {
            sqlx::query("UPDATE frontiers SET key_json = ? WHERE step_id = ? AND letter = ?")
                .bind(&f.key_json)
                .bind(sid)
                .bind(&f.letter)
                .execute(&mut *tx)
                .await?;
        }
    }
    sqlx::query("UPDATE episodes SET content_sha256 = ? WHERE id = ?")
        .bind(content_sha)
        .bind(eid)
        .execute(&mut *tx)
        .await?;
    Ok(())
}
