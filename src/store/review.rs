//! What the reviewers' pages read besides the labelled dataset: every annotator's finished
//! steps with their times (the pace and the drift by day), the work still to do, and what the
//! adjudication page draws its map from. Reviewers and admins only: nothing here is shown to an
//! annotator.

use super::step_view::{FrontierView, GridView, grid_view, pair, step_frontiers};
use super::{Store, StoreError};
use crate::calib::throughput::WorkRecord;
use rusqlite::{Connection, OptionalExtension};
use std::collections::HashMap;

/// Every step an annotator finished, by name then first save.
fn work_log(c: &Connection) -> rusqlite::Result<Vec<WorkRecord>> {
    c.prepare_cached(
        "SELECT a.name, w.step_id, w.first_saved_at_ms, w.seconds_spent \
         FROM step_work w JOIN annotators a ON a.id = w.annotator_id \
         WHERE w.first_saved_at_ms IS NOT NULL AND a.role = 'annotator' \
         ORDER BY a.name, w.first_saved_at_ms, w.step_id",
    )?
    .query_map([], |r| {
        Ok(WorkRecord {
            annotator: r.get(0)?,
            step_id: r.get(1)?,
            first_saved_at_ms: r.get(2)?,
            seconds: r.get(3)?,
        })
    })?
    .collect()
}

/// Annotators still needed, summed over the steps that are not set aside.
fn remaining(c: &Connection, per_step: u32) -> rusqlite::Result<i64> {
    c.prepare_cached(
        "SELECT COALESCE(sum(max(0, ?1 - sf.done)), 0) FROM step_fill sf \
         WHERE NOT EXISTS (SELECT 1 FROM set_aside_steps x WHERE x.step_id = sf.step_id)",
    )?
    .query_row([i64::from(per_step)], |r| r.get(0))
}

/// What the adjudication page draws a step's map from.
#[derive(Debug, Clone)]
pub struct StepMap {
    /// The occupancy grid, when the step logged one.
    pub grid: Option<GridView>,
    /// The frontiers in position order, with their cells (no annotator's continuity).
    pub frontiers: Vec<FrontierView>,
    /// Step t of T of its episode (1-based, by step number).
    pub position: (i64, i64),
}

fn step_map(c: &Connection, step_id: i64) -> rusqlite::Result<Option<StepMap>> {
    type Head = (
        Option<String>,
        Option<i64>,
        Option<i64>,
        Option<f64>,
        Option<(i64, i64)>,
        Option<String>,
        (i64, i64),
    );
    let head: Option<Head> = c
        .prepare_cached(
            "SELECT s.occupancy_sha256, o.width, o.height, s.resolution_m, s.agent_row, \
               s.agent_col, s.trajectory_json, \
               (SELECT count(*) FROM steps p WHERE p.episode_id = s.episode_id AND p.step <= s.step), \
               (SELECT count(*) FROM steps p WHERE p.episode_id = s.episode_id) \
             FROM steps s LEFT JOIN images o ON o.sha256 = s.occupancy_sha256 WHERE s.id = ?",
        )?
        .query_row([step_id], |r| {
            Ok((
                r.get(0)?,
                r.get(1)?,
                r.get(2)?,
                r.get(3)?,
                pair(r.get(4)?, r.get(5)?),
                r.get(6)?,
                (r.get(7)?, r.get(8)?),
            ))
        })
        .optional()?;
    let Some((sha, w, h, res, agent, trajectory, position)) = head else {
        return Ok(None);
    };
    let grid = grid_view(sha, w, h, res, agent, trajectory);
    let frontiers = step_frontiers(c, step_id)?;
    Ok(Some(StepMap {
        grid,
        frontiers,
        position,
    }))
}

/// Every step's place in its episode: step id → (t, T), step t of T (1-based, by step number).
fn step_positions(c: &Connection) -> rusqlite::Result<HashMap<i64, (i64, i64)>> {
    c.prepare_cached(
        "SELECT id, row_number() OVER (PARTITION BY episode_id ORDER BY step),            count(*) OVER (PARTITION BY episode_id) FROM steps",
    )?
    .query_map([], |r| Ok((r.get(0)?, (r.get(1)?, r.get(2)?))))?
    .collect()
}

/// The reviewers' reads.
impl Store {
    /// Every step's place in its episode (step t of T, from 1), as the pages number steps.
    pub async fn step_positions(&self) -> Result<HashMap<i64, (i64, i64)>, StoreError> {
        self.read(step_positions).await
    }

    /// Every step each annotator finished, with when they first saved it and how long it took
    /// them: by name, then first save.
    pub async fn work_log(&self) -> Result<Vec<WorkRecord>, StoreError> {
        self.read(work_log).await
    }

    /// Steps of work left: for every step that is not set aside, the annotators it still needs
    /// (`per_step` less those who finished it), summed.
    pub async fn remaining_work(&self, per_step: u32) -> Result<u64, StoreError> {
        let n = self.read(move |c| remaining(c, per_step)).await?;
        Ok(u64::try_from(n).unwrap_or(0))
    }

    /// The map of a step as the adjudication page draws it (`None`: no such step).
    pub async fn step_map(&self, step_id: i64) -> Result<Option<StepMap>, StoreError> {
        self.read(move |c| step_map(c, step_id)).await
    }
}
