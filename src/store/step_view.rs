//! What an annotator may see of a step, and everything the step page reads with it: the blind
//! view (the step's header, its grid, its frontiers with this annotator's own labels and what
//! they saw of each before), where `Backspace` goes, the annotator's own history on the step and
//! their progress, in one snapshot. Blind by construction: nothing here reads logits, scores,
//! distances, the answer or another annotator's labels. The store returns data; the pages turn
//! it into text.

use super::progress::{INLINE_PROGRESS_WALK, MyProgress, my_progress_within};
use super::queue::{self, Access};
use super::{Store, StoreError};
use crate::calib::policy::Label;
use rusqlite::{Connection, OptionalExtension};
use std::collections::{BTreeMap, BTreeSet};

/// What both views of a step start with (the annotator's, [`AnnotatorView`], and the
/// adjudicator's, [`super::adjudication::AdjudicatorView`]): which step it is and what was asked.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct StepHeader {
    /// `steps.id`.
    pub step_id: i64,
    /// The logger's episode id.
    pub episode_id: String,
    /// Step number within the episode.
    pub step: i64,
    /// The question.
    pub question: String,
    /// The episode's category.
    pub category: Option<String>,
    /// SHA-256 of the rendered map, if any.
    pub map_sha256: Option<String>,
}

/// The columns [`StepHeader::from_row`] reads, in its order, for a query over `steps s JOIN
/// episodes e`.
pub(super) const HEADER_COLUMNS: &str =
    "s.id, e.episode_id, s.step, e.question, e.category, s.map_sha256";

impl StepHeader {
    /// Reads [`HEADER_COLUMNS`] from the first six columns of a row.
    pub(super) fn from_row(r: &rusqlite::Row<'_>) -> rusqlite::Result<StepHeader> {
        Ok(StepHeader {
            step_id: r.get(0)?,
            episode_id: r.get(1)?,
            step: r.get(2)?,
            question: r.get(3)?,
            category: r.get(4)?,
            map_sha256: r.get(5)?,
        })
    }
}

/// A step as its annotator may see it.
#[derive(Debug, Clone)]
pub struct AnnotatorView {
    /// Which step, and what was asked.
    pub header: StepHeader,
    /// What the page draws its map from, when the step logged an occupancy grid.
    pub grid: Option<GridView>,
    /// Frontiers in position (letter) order.
    pub frontiers: Vec<FrontierView>,
    /// This annotator's own labels, by letter.
    pub labels: BTreeMap<String, Label>,
    /// Letters this annotator marked unsure.
    pub unsure: BTreeSet<String>,
    /// This annotator is unsure about the step as a whole.
    pub step_unsure: bool,
    /// This annotator's note on the step.
    pub note: Option<String>,
    /// This annotator's flag reason, if flagged.
    pub flag: Option<String>,
    /// Position of the step in its episode: `(t, T)`, step t of T (1-based, by step number).
    pub position: (i64, i64),
}

/// The occupancy grid of a step and what is drawn over it (cells are `(row, col)`).
#[derive(Debug, Clone)]
pub struct GridView {
    /// SHA-256 of the grid's 8-bit grey PNG (one pixel per cell) in the image store.
    pub sha256: String,
    /// Rows and columns of the grid.
    pub size: (i64, i64),
    /// Metres per cell.
    pub resolution_m: f64,
    /// The agent's cell.
    pub agent: Option<(i64, i64)>,
    /// Past agent cells, oldest first.
    pub trajectory: Vec<(i64, i64)>,
}

/// One frontier card.
#[derive(Debug, Clone)]
pub struct FrontierView {
    /// `frontiers.id`.
    pub id: i64,
    /// Letter shown to the VLM.
    pub letter: String,
    /// Snapshot image hash.
    pub image_sha256: String,
    /// Whether a thumbnail exists.
    pub has_thumb: bool,
    /// The frontier's cell, when logged.
    pub cell: Option<(i64, i64)>,
    /// Continuity with this annotator's earlier steps of the episode.
    pub seen: Continuity,
}

/// What this annotator saw of a frontier before, in earlier steps of the same episode (matched
/// by `key`, else by snapshot; their own labels only).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Continuity {
    /// Not in this annotator's previous step of the episode (`false` when there is none).
    pub new: bool,
    /// The latest earlier step (that they were shown) with the same frontier.
    pub before: Option<SeenBefore>,
}

/// The same frontier in an earlier step this annotator was shown.
#[derive(Debug, Clone, PartialEq)]
pub struct SeenBefore {
    /// `steps.id` of that step.
    pub step_id: i64,
    /// Its position in the episode (1-based: "step 3 of 8"), as the step page numbers steps.
    pub step: i64,
    /// The frontier's letter there.
    pub letter: String,
    /// This annotator's label there (`None`: not saved).
    pub label: Option<Label>,
}

/// A step's occupancy grid as the map draws it, from its columns (`None` without a grid: any of
/// the file, its size or the resolution missing).
pub(super) fn grid_view(
    sha256: Option<String>,
    width: Option<i64>,
    height: Option<i64>,
    resolution_m: Option<f64>,
    agent: Option<(i64, i64)>,
    trajectory_json: Option<String>,
) -> Option<GridView> {
    let (Some(sha256), Some(w), Some(h), Some(resolution_m)) = (sha256, width, height, resolution_m)
    else {
        return None;
    };
    Some(GridView {
        sha256,
        size: (h, w),
        resolution_m,
        agent,
        trajectory: trajectory_json
            .and_then(|t| serde_json::from_str::<Vec<(i64, i64)>>(&t).ok())
            .unwrap_or_default(),
    })
}

/// A step's frontiers in position order, with their snapshots and cells (no annotator's
/// continuity).
pub(super) fn step_frontiers(c: &Connection, step_id: i64) -> rusqlite::Result<Vec<FrontierView>> {
    c.prepare_cached(
        "SELECT f.id, f.letter, f.image_sha256, (i.thumb_sha256 IS NOT NULL) AS has_thumb, \
           f.cell_row, f.cell_col \
         FROM frontiers f LEFT JOIN images i ON i.sha256 = f.image_sha256 \
         WHERE f.step_id = ? ORDER BY f.position",
    )?
    .query_map([step_id], |r| {
        Ok(FrontierView {
            id: r.get(0)?,
            letter: r.get(1)?,
            image_sha256: r.get(2)?,
            has_thumb: r.get(3)?,
            cell: pair(r.get(4)?, r.get(5)?),
            seen: Continuity::default(),
        })
    })?
    .collect()
}

pub(super) fn pair(a: Option<i64>, b: Option<i64>) -> Option<(i64, i64)> {
    Some((a?, b?))
}

/// Loads the blind view of a step for one annotator (no access check: see
/// `Store::open_and_load`).
fn annotator_view(
    c: &Connection,
    step_id: i64,
    annotator: i64,
) -> rusqlite::Result<Option<AnnotatorView>> {
    type Head = (
        AnnotatorView,
        Option<String>,
        Option<i64>,
        Option<i64>,
        Option<f64>,
        Option<(i64, i64)>,
        Option<String>,
    );
    let Some((mut view, grid_sha, w, h, res, agent, trajectory)): Option<Head> = c
        .prepare_cached(
            "SELECT s.id, e.episode_id, s.step, e.question, e.category, s.map_sha256, \
               s.occupancy_sha256, o.width, o.height, s.resolution_m, s.agent_row, s.agent_col, \
               s.trajectory_json, \
               (SELECT count(*) FROM steps p WHERE p.episode_id = s.episode_id AND p.step <= s.step), \
               (SELECT count(*) FROM steps p WHERE p.episode_id = s.episode_id) \
             FROM steps s JOIN episodes e ON e.id = s.episode_id \
             LEFT JOIN images o ON o.sha256 = s.occupancy_sha256 WHERE s.id = ?",
        )?
        .query_row([step_id], |r| {
            Ok((
                AnnotatorView {
                    header: StepHeader::from_row(r)?,
                    grid: None,
                    frontiers: Vec::new(),
                    labels: BTreeMap::new(),
                    unsure: BTreeSet::new(),
                    step_unsure: false,
                    note: None,
                    flag: None,
                    position: (r.get(13)?, r.get(14)?),
                },
                r.get(6)?,
                r.get(7)?,
                r.get(8)?,
                r.get(9)?,
                pair(r.get(10)?, r.get(11)?),
                r.get(12)?,
            ))
        })
        .optional()?
    else {
        return Ok(None);
    };
    view.grid = grid_view(grid_sha, w, h, res, agent, trajectory);
    view.frontiers = step_frontiers(c, step_id)?;
    let mine: Vec<(String, Label, bool)> = c
        .prepare_cached(
            // CROSS JOIN keeps the step's frontiers as the outer loop: the planner would otherwise
            // walk every label of the annotator (O(their work) per page instead of O(frontiers)).
            "SELECT f.letter, l.label, l.unsure FROM frontiers f CROSS JOIN labels l \
             ON l.frontier_id = f.id WHERE f.step_id = ? AND l.annotator_id = ?",
        )?
        .query_map([step_id, annotator], |r| {
            Ok((r.get(0)?, r.get(1)?, r.get(2)?))
        })?
        .collect::<rusqlite::Result<_>>()?;
    for (letter, label, unsure) in mine {
        if unsure {
            view.unsure.insert(letter.clone());
        }
        view.labels.insert(letter, label);
    }
    view.flag = c
        .prepare_cached(
            "SELECT reason FROM flags WHERE step_id = ? AND annotator_id = ? \
             AND resolved_at_ms IS NULL",
        )?
        .query_row([step_id, annotator], |r| r.get(0))
        .optional()?;
    if let Some((unsure, note)) = c
        .prepare_cached(
            "SELECT unsure, note FROM step_notes WHERE step_id = ? AND annotator_id = ?",
        )?
        .query_row([step_id, annotator], |r| Ok((r.get(0)?, r.get(1)?)))
        .optional()?
    {
        view.step_unsure = unsure;
        view.note = note;
    }
    continuity(c, &mut view, annotator)?;
    Ok(Some(view))
}

/// Fills each frontier's [`Continuity`]: the same frontier (same `key`, or the same snapshot
/// when it has no key) in earlier steps of the episode that this annotator was shown, with
/// their own label there. Nothing of another annotator is read.
fn continuity(c: &Connection, view: &mut AnnotatorView, annotator: i64) -> rusqlite::Result<()> {
    let previous: Option<i64> = c
        .prepare_cached(
            "SELECT p.id FROM steps s JOIN steps p ON p.episode_id = s.episode_id AND p.step < s.step \
             JOIN step_work w ON w.step_id = p.id AND w.annotator_id = ?2 \
             WHERE s.id = ?1 ORDER BY p.step DESC LIMIT 1",
        )?
        .query_row([view.header.step_id, annotator], |r| r.get(0))
        .optional()?;
    let Some(previous) = previous else {
        return Ok(());
    };
    // Every match, latest earlier step first for each frontier.
    let rows: Vec<(String, SeenBefore)> = c
        .prepare_cached(
            "SELECT f.letter, p.id, \
               (SELECT count(*) FROM steps q WHERE q.episode_id = p.episode_id AND q.step <= p.step), \
               g.letter, l.label \
             FROM frontiers f JOIN steps s ON s.id = f.step_id \
             JOIN steps p ON p.episode_id = s.episode_id AND p.step < s.step \
             JOIN step_work w ON w.step_id = p.id AND w.annotator_id = ?2 \
             JOIN frontiers g ON g.step_id = p.id \
               AND ((f.key_json IS NOT NULL AND g.key_json = f.key_json) \
                    OR (f.key_json IS NULL AND g.image_sha256 = f.image_sha256)) \
             LEFT JOIN labels l ON l.frontier_id = g.id AND l.annotator_id = ?2 \
             WHERE f.step_id = ?1 ORDER BY f.position, p.step DESC",
        )?
        .query_map([view.header.step_id, annotator], |r| {
            Ok((
                r.get(0)?,
                SeenBefore {
                    step_id: r.get(1)?,
                    step: r.get(2)?,
                    letter: r.get(3)?,
                    label: r.get(4)?,
                },
            ))
        })?
        .collect::<rusqlite::Result<_>>()?;
    for f in &mut view.frontiers {
        let mut matches = rows.iter().filter(|(l, _)| *l == f.letter).map(|(_, s)| s);
        let in_previous = rows
            .iter()
            .any(|(l, s)| *l == f.letter && s.step_id == previous);
        f.seen = Continuity {
            new: !in_previous,
            before: matches.next().cloned(),
        };
    }
    Ok(())
}

/// The annotator's step saved just before `current` (or their latest one when `current` is not
/// saved yet): where `Backspace` goes.
fn previous_step(c: &Connection, annotator: i64, current: i64) -> rusqlite::Result<Option<i64>> {
    c.prepare_cached(
        "SELECT w.step_id FROM step_work w \
         WHERE w.annotator_id = ?1 AND w.step_id <> ?2 AND w.last_saved_at_ms IS NOT NULL \
           AND w.last_saved_at_ms <= COALESCE((SELECT last_saved_at_ms FROM step_work \
               WHERE annotator_id = ?1 AND step_id = ?2), 9223372036854775807) \
         ORDER BY w.last_saved_at_ms DESC, w.step_id DESC LIMIT 1",
    )?
    .query_row([annotator, current], |r| r.get(0))
    .optional()
}

/// One row of an annotator's own history of a step: a label change, or a change of the step's
/// unsure mark or note.
#[derive(Debug, Clone, PartialEq)]
pub struct HistoryRow {
    /// What changed.
    pub change: Change,
    /// `web`, `api` or `import`.
    pub source: String,
    /// When (Unix ms).
    pub changed_at_ms: i64,
    /// Made after this annotator had been shown a later step of the episode.
    pub after_later: bool,
}

/// What a [`HistoryRow`] changed.
#[derive(Debug, Clone, PartialEq)]
pub enum Change {
    /// A frontier's label and unsure mark.
    Label {
        /// The frontier's letter.
        letter: String,
        /// Before: the label and whether it was marked unsure (`None`: no label yet).
        old: Option<(Label, bool)>,
        /// After.
        new: (Label, bool),
    },
    /// The step's own unsure mark and note; each `Some` when it changed.
    Step {
        /// The new unsure mark.
        unsure: Option<bool>,
        /// The note before and after (`None`: no note).
        note: Option<(Option<String>, Option<String>)>,
    },
}

/// The annotator's own history on one step, newest first.
fn my_history(c: &Connection, step_id: i64, annotator: i64) -> rusqlite::Result<Vec<HistoryRow>> {
    // (time, id) orders the two tables' rows together.
    let mut rows: Vec<(i64, i64, HistoryRow)> = c
        .prepare_cached(
            // Frontiers of the step first (CROSS JOIN fixes the order), as in `annotator_view`.
            "SELECT f.letter, h.old_label, h.old_unsure, h.new_label, h.new_unsure, h.source, \
               h.changed_at_ms, h.after_later, h.id \
             FROM frontiers f CROSS JOIN label_history h ON h.frontier_id = f.id \
             WHERE f.step_id = ? AND h.annotator_id = ? ORDER BY h.id DESC",
        )?
        .query_map([step_id, annotator], |r| {
            let old: Option<Label> = r.get(1)?;
            let old_unsure: Option<bool> = r.get(2)?;
            let at: i64 = r.get(6)?;
            Ok((
                at,
                r.get(8)?,
                HistoryRow {
                    change: Change::Label {
                        letter: r.get(0)?,
                        old: old.map(|l| (l, old_unsure.unwrap_or(false))),
                        new: (r.get(3)?, r.get(4)?),
                    },
                    source: r.get(5)?,
                    changed_at_ms: at,
                    after_later: r.get(7)?,
                },
            ))
        })?
        .collect::<rusqlite::Result<_>>()?;
    let notes = c
        .prepare_cached(
            "SELECT old_unsure, new_unsure, old_note, new_note, source, changed_at_ms, \
               after_later, id FROM step_note_history \
             WHERE step_id = ? AND annotator_id = ? ORDER BY id DESC",
        )?
        .query_map([step_id, annotator], |r| {
            let (old_u, new_u): (Option<bool>, bool) = (r.get(0)?, r.get(1)?);
            let (old_n, new_n): (Option<String>, Option<String>) = (r.get(2)?, r.get(3)?);
            let at: i64 = r.get(5)?;
            Ok((
                at,
                r.get::<_, i64>(7)?,
                HistoryRow {
                    change: Change::Step {
                        unsure: (old_u.unwrap_or(false) != new_u).then_some(new_u),
                        note: (old_n != new_n).then_some((old_n, new_n)),
                    },
                    source: r.get(4)?,
                    changed_at_ms: at,
                    after_later: r.get(6)?,
                },
            ))
        })?
        .collect::<rusqlite::Result<Vec<_>>>()?;
    rows.extend(notes);
    rows.sort_by_key(|r| std::cmp::Reverse((r.0, r.1)));
    Ok(rows.into_iter().map(|(_, _, r)| r).collect())
}

/// The images of a step's page ([`Store::step_images`]).
#[derive(Debug, Clone)]
pub struct StepImages {
    /// The occupancy grid (the page draws its map from it).
    pub grid_sha256: Option<String>,
    /// The map rendered at import.
    pub map_sha256: Option<String>,
    /// The frontiers' snapshots, in card order.
    pub frontiers: Vec<String>,
}

/// Everything the step page shows, read in one snapshot.
#[derive(Debug, Clone)]
pub struct StepBundle {
    /// The blind view of the step.
    pub view: AnnotatorView,
    /// Where `Backspace` goes: the annotator's step saved before this one.
    pub previous: Option<i64>,
    /// The annotator's own history on the step, newest first.
    pub history: Vec<HistoryRow>,
    /// The annotator's progress.
    pub mine: MyProgress,
}

/// The step page and the JSON API's view of a step (all on the engine).
impl Store {
    /// Opens a step for an annotator (the step page or `GET /api/steps/{id}`) and, when they may
    /// work on it, loads what `load` reads of it; a leased step's view served for the first
    /// time is recorded as shown. In the common case (their own step, or one
    /// `next` leased them) the check and the load are one read, one snapshot; a step with a free
    /// slot that the queue gave them before, whose lease lapsed, is leased again through the
    /// group commit first ([`queue::open_in`]), and one it did not give them is not loaded.
    async fn open_and_load<T: Send + 'static>(
        &self,
        step_id: i64,
        annotator: i64,
        per_step: u32,
        load: impl Fn(&Connection) -> rusqlite::Result<Option<T>> + Send + Clone + 'static,
    ) -> Result<(Access, Option<T>), StoreError> {
        let now = super::now_ms();
        let first = load.clone();
        let (a, loaded, shown) = self.read_inline(move |c| {
            let a = queue::access(c, step_id, annotator, per_step, now)?;
            let loaded = match a {
                Access::Mine | Access::Leased => first(c)?,
                Access::Free | Access::Waiting | Access::Full | Access::Missing => None,
            };
            let shown = a != Access::Leased || queue::given_before(c, step_id, annotator)?;
            Ok((a, loaded, shown))
        })?;
        if !shown {
            // Its view is served now: that is a showing (what "seen a later step" looks up).
            self.write_soft(move |c, now| queue::mark_seen(c, step_id, annotator, now))
                .await?;
        }
        if a != Access::Free {
            return Ok((a, loaded));
        }
        let a = self
            .write_soft(move |c, now| queue::open_in(c, step_id, annotator, per_step, now))
            .await?;
        let loaded = match a {
            Access::Mine | Access::Leased => self.read(load).await?,
            Access::Free | Access::Waiting | Access::Full | Access::Missing => None,
        };
        Ok((a, loaded))
    }

    /// Opens a step for an annotator ([`Store::open_and_load`]) and loads everything the step page
    /// shows when they may work on it (`None` otherwise, or when the step has vanished).
    pub async fn open_step_page(
        &self,
        step_id: i64,
        annotator: i64,
        per_step: u32,
    ) -> Result<(Access, Option<StepBundle>), StoreError> {
        let (access, page) = self
            .open_and_load(step_id, annotator, per_step, move |c| {
                let Some(view) = annotator_view(c, step_id, annotator)? else {
                    return Ok(None);
                };
                let mine = my_progress_within(c, annotator, per_step, INLINE_PROGRESS_WALK)?;
                Ok(Some((
                    StepBundle {
                        view,
                        previous: previous_step(c, annotator, step_id)?,
                        history: my_history(c, step_id, annotator)?,
                        mine: mine.unwrap_or(MyProgress { done: 0, left: 0 }),
                    },
                    mine.is_none(),
                )))
            })
            .await?;
        let Some((mut page, walk_needed)) = page else {
            return Ok((access, None));
        };
        if walk_needed {
            // An annotator far ahead of the others: the count walks thousands of her steps, on
            // the read pool rather than this request's thread.
            page.mine = self.my_progress(annotator, per_step).await?;
        }
        Ok((access, Some(page)))
    }

    /// Opens a step for an annotator ([`Store::open_and_load`]) and loads its blind view when they
    /// may work on it (`GET /api/steps/{id}`).
    pub async fn open_step_view(
        &self,
        step_id: i64,
        annotator: i64,
        per_step: u32,
    ) -> Result<(Access, Option<AnnotatorView>), StoreError> {
        self.open_and_load(step_id, annotator, per_step, move |c| {
            annotator_view(c, step_id, annotator)
        })
        .await
    }

    /// The images a step's page shows, by hash — its occupancy grid when it has one, else its
    /// rendered map, then its frontiers' snapshots in card order — and nothing else of it: what
    /// the page prefetches for the step after the one on screen, whose view is not served yet.
    pub async fn step_images(&self, step_id: i64) -> Result<Option<StepImages>, StoreError> {
        self.read(move |c| {
            let Some((grid, map)) = c
                .prepare_cached(
                    "SELECT CASE WHEN s.resolution_m IS NOT NULL THEN s.occupancy_sha256 END, \
                       s.map_sha256 FROM steps s WHERE s.id = ?",
                )?
                .query_row([step_id], |r| Ok((r.get(0)?, r.get(1)?)))
                .optional()?
            else {
                return Ok(None);
            };
            let frontiers = c
                .prepare_cached(
                    "SELECT image_sha256 FROM frontiers WHERE step_id = ? ORDER BY position",
                )?
                .query_map([step_id], |r| r.get(0))?
                .collect::<rusqlite::Result<_>>()?;
            Ok(Some(StepImages {
                grid_sha256: grid,
                map_sha256: map,
                frontiers,
            }))
        })
        .await
    }

    /// The MIME type of a stored image, `None` when no image has this hash.
    pub async fn image_mime(&self, sha256: &str) -> Result<Option<String>, StoreError> {
        self.read_inline(|c| {
            c.prepare_cached("SELECT mime FROM images WHERE sha256 = ?")?
                .query_row([sha256], |r| r.get(0))
                .optional()
        })
    }

    /// Whether the image with this hash has a stored thumbnail.
    pub async fn has_thumb(&self, sha256: &str) -> Result<bool, StoreError> {
        self.read_inline(|c| {
            let t: Option<Option<String>> = c
                .prepare_cached("SELECT thumb_sha256 FROM images WHERE sha256 = ?")?
                .query_row([sha256], |r| r.get(0))
                .optional()?;
            Ok(matches!(t, Some(Some(_))))
        })
    }
}
