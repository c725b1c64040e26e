//! Labels as CSV (docs: labels CSV): `episode_id,step,frontier,annotator,label`, one row per
//! annotator per frontier, `label` in {`bad`, `not_bad`}.
//!
//! Import validates every row before touching anything (unknown episode, step, frontier or
//! annotator, a malformed step or label, a repeated row) and reports every problem with its CSV
//! line number; then it applies all rows in one transaction or none. Each new or changed label
//! gets a `label_history` row with source `import`; rows equal to the current label change
//! nothing. Only accounts with the `annotator` role can be named (adjudicators' decisions are
//! adjudications, not labels); revoked annotators' historical labels can still be imported.
//! Line numbers are physical lines of the file (1 is the header; quoted fields spanning lines
//! and blank lines are counted). Export writes every current label, sorted by episode id, step number, frontier
//! position and annotator name, so `export` → `import` on the same store is a no-op.

use super::sql_types::columns;
use super::{Store, StoreError};
use crate::calib::policy::Label;
use crate::csv_cell::{restore, text};
use crate::store::Role;
use rusqlite::{Connection, params};
use std::collections::{HashMap, HashSet};
use std::fmt;

/// The CSV header, in this order on export (any order is accepted on import).
pub const HEADER: [&str; 5] = ["episode_id", "step", "frontier", "annotator", "label"];

/// How many problems an import error lists before summarising the rest.
const MAX_LISTED: usize = 50;

/// One problem of a labels CSV, at a line of the file (1 is the header).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Problem {
    /// 1-based line number in the file.
    pub line: u64,
    /// What is wrong.
    pub message: String,
}

/// Why an import did not happen (nothing was written).
#[derive(Debug, thiserror::Error)]
pub enum ImportError {
    /// The file has problems; every one found is listed (in line order).
    #[error("{}", format_problems(.0))]
    Invalid(Vec<Problem>),
    /// The database failed.
    #[error("database error: {0}")]
    Db(#[from] StoreError),
}

impl From<rusqlite::Error> for ImportError {
    fn from(e: rusqlite::Error) -> Self {
        ImportError::Db(e.into())
    }
}

fn format_problems(problems: &[Problem]) -> String {
    let mut s = format!(
        "labels CSV refused, nothing imported ({} problem{}):",
        problems.len(),
        if problems.len() == 1 { "" } else { "s" }
    );
    for p in problems.iter().take(MAX_LISTED) {
        s.push_str(&format!("\n  line {}: {}", p.line, p.message));
    }
    if problems.len() > MAX_LISTED {
        s.push_str(&format!("\n  ... and {} more", problems.len() - MAX_LISTED));
    }
    s
}

/// What an import did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct ImportSummary {
    /// Data rows read.
    pub rows: usize,
    /// Labels that did not exist before.
    pub inserted: usize,
    /// Labels whose value changed.
    pub changed: usize,
    /// Rows equal to the current label (nothing written).
    pub unchanged: usize,
    /// (step, annotator) pairs touched by the file where the annotator still lacks a label for
    /// some frontier of the step (such steps do not count as labelled by that annotator).
    pub partial_steps: usize,
}

/// A validated row.
struct Row {
    frontier_id: i64,
    step_id: i64,
    annotator_id: i64,
    label: Label,
}

struct FrontierKey {
    episode_id: String,
    step: i64,
    letter: String,
    frontier_id: i64,
    step_id: i64,
}

struct AnnotatorRow {
    id: i64,
    name: String,
    role: Role,
}

struct CurrentLabel {
    frontier_id: i64,
    annotator_id: i64,
    label: Label,
}

/// Checks every row against the store's episodes, steps, frontiers and annotators.
fn validate(
    bytes: &[u8],
    frontiers: &[FrontierKey],
    annotators: &[AnnotatorRow],
) -> Result<Vec<Row>, Vec<Problem>> {
    let mut problems = Vec::new();
    let mut rdr = csv::ReaderBuilder::new()
        .flexible(true)
        .trim(csv::Trim::All)
        .from_reader(bytes);
    let headers = match rdr.headers() {
        Ok(h) => h.clone(),
        Err(e) => {
            return Err(vec![Problem {
                line: 1,
                message: format!("cannot read the header: {e}"),
            }]);
        }
    };
    if headers.is_empty() || (headers.len() == 1 && headers[0].is_empty()) {
        return Err(vec![Problem {
            line: 1,
            message: format!(
                "the file is empty; expected the header {}",
                HEADER.join(",")
            ),
        }]);
    }
    let mut col = [usize::MAX; 5];
    for (i, h) in headers.iter().enumerate() {
        match HEADER.iter().position(|x| *x == h) {
            Some(k) if col[k] == usize::MAX => col[k] = i,
            Some(_) => problems.push(Problem {
                line: 1,
                message: format!("column {h:?} appears twice in the header"),
            }),
            None => problems.push(Problem {
                line: 1,
                message: format!(
                    "unknown column {h:?}; the header must be {}",
                    HEADER.join(",")
                ),
            }),
        }
    }
    for (k, c) in col.iter().enumerate() {
        if *c == usize::MAX {
            problems.push(Problem {
                line: 1,
                message: format!("the header has no {:?} column", HEADER[k]),
            });
        }
    }
    if !problems.is_empty() {
        return Err(problems);
    }

    let episodes: HashSet<&str> = frontiers.iter().map(|f| f.episode_id.as_str()).collect();
    let steps: HashSet<(&str, i64)> = frontiers
        .iter()
        .map(|f| (f.episode_id.as_str(), f.step))
        .collect();
    let by_key: HashMap<(&str, i64, &str), &FrontierKey> = frontiers
        .iter()
        .map(|f| ((f.episode_id.as_str(), f.step, f.letter.as_str()), f))
        .collect();
    let people: HashMap<&str, &AnnotatorRow> =
        annotators.iter().map(|a| (a.name.as_str(), a)).collect();

    // Physical line numbers from byte offsets: the csv crate's own line count skips blank lines.
    let newlines: Vec<usize> = bytes
        .iter()
        .enumerate()
        .filter(|(_, b)| **b == b'\n')
        .map(|(i, _)| i)
        .collect();
    let line_of = |byte: u64| -> u64 {
        let mut b = byte as usize;
        while b < bytes.len() && (bytes[b] == b'\n' || bytes[b] == b'\r') {
            b += 1;
        }
        1 + newlines.partition_point(|n| *n < b) as u64
    };
    let mut rows = Vec::new();
    let mut seen: HashMap<(i64, i64), u64> = HashMap::new();
    let mut last_line = 1;
    for rec in rdr.records() {
        let rec = match rec {
            Ok(r) => r,
            Err(e) => {
                let line = e
                    .position()
                    .map(|p| line_of(p.byte()))
                    .unwrap_or(last_line + 1);
                problems.push(Problem {
                    line,
                    message: format!("cannot read the row: {e}"),
                });
                continue;
            }
        };
        let line = rec
            .position()
            .map(|p| line_of(p.byte()))
            .unwrap_or(last_line + 1);
        last_line = line;
        if rec.len() != HEADER.len() {
            problems.push(Problem {
                line,
                message: format!("expected {} fields, found {}", HEADER.len(), rec.len()),
            });
            continue;
        }
        let field = |k: usize| rec.get(col[k]).unwrap_or("");
        // Text cells as exported (a formula-looking cell carries a `'`: see `csv_cell`).
        let (episode, step_raw, letter, who, label_raw) = (
            restore(field(0)),
            field(1),
            restore(field(2)),
            restore(field(3)),
            field(4),
        );
        let mut problem = |message: String| {
            problems.push(Problem { line, message });
        };
        let label = Label::parse(label_raw);
        if label.is_none() {
            problem(format!(
                "label {label_raw:?} is not one of \"bad\", \"not_bad\""
            ));
        }
        let annotator = match people.get(who) {
            None => {
                problem(format!(
                    "unknown annotator {who:?} (create the account with `ptp-calib annotators add`)"
                ));
                None
            }
            Some(a) if a.role != Role::Annotator => {
                problem(format!(
                    "{who:?} is an {} account, not an annotator; only annotators' labels are imported",
                    a.role
                ));
                None
            }
            Some(a) => Some(a.id),
        };
        let step: Option<i64> = step_raw.parse().ok().filter(|s: &i64| *s >= 0);
        let frontier = match step {
            None => {
                problem(format!(
                    "step {step_raw:?} is not a step number (an integer ≥ 0)"
                ));
                None
            }
            Some(_) if !episodes.contains(episode) => {
                problem(format!("unknown episode {episode:?}"));
                None
            }
            Some(s) if !steps.contains(&(episode, s)) => {
                problem(format!("episode {episode:?} has no step {s}"));
                None
            }
            Some(s) => match by_key.get(&(episode, s, letter)) {
                None => {
                    problem(format!(
                        "step {s} of episode {episode:?} has no frontier {letter:?}"
                    ));
                    None
                }
                Some(f) => Some(*f),
            },
        };
        let (Some(label), Some(annotator_id), Some(f)) = (label, annotator, frontier) else {
            continue;
        };
        if let Some(first) = seen.insert((f.frontier_id, annotator_id), line) {
            seen.insert((f.frontier_id, annotator_id), first);
            problem(format!(
                "duplicate row: {who:?} already labels frontier {letter:?} of step {} of episode {episode:?} on line {first}",
                f.step
            ));
            continue;
        }
        rows.push(Row {
            frontier_id: f.frontier_id,
            step_id: f.step_id,
            annotator_id,
            label,
        });
    }
    if problems.is_empty() {
        Ok(rows)
    } else {
        problems.sort_by_key(|p| p.line);
        Err(problems)
    }
}

/// Imports a labels CSV (its bytes), all or nothing, inside the caller's write transaction.
///
/// Runs as one write of the engine (one `BEGIN IMMEDIATE` transaction), so the checks and the
/// writes see the same store even while the web app is saving labels.
fn import(c: &Connection, bytes: &[u8], now: i64) -> Result<ImportSummary, ImportError> {
    let frontiers: Vec<FrontierKey> = c
        .prepare(
            "SELECT e.episode_id, s.step, f.letter, f.id AS frontier_id, s.id AS step_id
         FROM frontiers f JOIN steps s ON s.id = f.step_id JOIN episodes e ON e.id = s.episode_id",
        )?
        .query_map(
            [],
            columns!(FrontierKey {
                episode_id,
                step,
                letter,
                frontier_id,
                step_id
            }),
        )?
        .collect::<rusqlite::Result<_>>()?;
    let annotators: Vec<AnnotatorRow> = c
        .prepare("SELECT id, name, role FROM annotators")?
        .query_map([], columns!(AnnotatorRow { id, name, role }))?
        .collect::<rusqlite::Result<_>>()?;
    let rows = validate(bytes, &frontiers, &annotators).map_err(ImportError::Invalid)?;

    let current: Vec<CurrentLabel> = c
        .prepare("SELECT frontier_id, annotator_id, label FROM labels")?
        .query_map(
            [],
            columns!(CurrentLabel {
                frontier_id,
                annotator_id,
                label
            }),
        )?
        .collect::<rusqlite::Result<_>>()?;
    let mut current: HashMap<(i64, i64), Option<Label>> = current
        .into_iter()
        .map(|c| ((c.frontier_id, c.annotator_id), Some(c.label)))
        .collect();
    let mut summary = ImportSummary {
        rows: rows.len(),
        ..Default::default()
    };
    let mut insert = c.prepare_cached(
        "INSERT INTO labels (frontier_id, annotator_id, label, updated_at_ms) VALUES (?, ?, ?, ?)",
    )?;
    let mut update = c.prepare_cached(
        "UPDATE labels SET label = ?, updated_at_ms = ? WHERE frontier_id = ? AND annotator_id = ?",
    )?;
    let mut history = c.prepare_cached(
        "INSERT INTO label_history (frontier_id, annotator_id, old_label, new_label, source, changed_at_ms)
         VALUES (?, ?, ?, ?, 'import', ?)",
    )?;
    let mut touched: HashSet<(i64, i64)> = HashSet::new();
    for r in &rows {
        touched.insert((r.step_id, r.annotator_id));
        let key = (r.frontier_id, r.annotator_id);
        let old = current.get(&key).copied();
        match old {
            Some(Some(l)) if l == r.label => {
                summary.unchanged += 1;
                continue;
            }
            None => {
                insert.execute(params![r.frontier_id, r.annotator_id, r.label, now])?;
                summary.inserted += 1;
            }
            Some(_) => {
                update.execute(params![r.label, now, r.frontier_id, r.annotator_id])?;
                summary.changed += 1;
            }
        }
        history.execute(params![
            r.frontier_id,
            r.annotator_id,
            old.flatten(),
            r.label,
            now
        ])?;
        current.insert(key, Some(r.label));
    }

    // Which touched (step, annotator) pairs still miss a frontier.
    let mut per_step: HashMap<i64, Vec<i64>> = HashMap::new();
    for f in &frontiers {
        per_step.entry(f.step_id).or_default().push(f.frontier_id);
    }
    summary.partial_steps = touched
        .iter()
        .filter(|(step_id, annotator_id)| {
            per_step[step_id]
                .iter()
                .any(|fid| !current.contains_key(&(*fid, *annotator_id)))
        })
        .count();
    Ok(summary)
}

/// One current label, as exported.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LabelRow {
    /// The logger's episode id.
    pub episode_id: String,
    /// Step number.
    pub step: i64,
    /// The frontier's letter.
    pub frontier: String,
    /// The annotator's name.
    pub annotator: String,
    /// The label.
    pub label: Label,
}

/// Every current label, sorted by episode id (bytes), step number, frontier position and
/// annotator name (inside the caller's read transaction).
fn current_labels(c: &Connection) -> rusqlite::Result<Vec<LabelRow>> {
    c.prepare(
        "SELECT e.episode_id, s.step, f.letter AS frontier, an.name AS annotator, l.label
         FROM labels l
         JOIN frontiers f ON f.id = l.frontier_id
         JOIN steps s ON s.id = f.step_id
         JOIN episodes e ON e.id = s.episode_id
         JOIN annotators an ON an.id = l.annotator_id
         ORDER BY e.episode_id, s.step, f.position, an.name",
    )?
    .query_map(
        [],
        columns!(LabelRow {
            episode_id,
            step,
            frontier,
            annotator,
            label
        }),
    )?
    .collect()
}

/// Serialises rows as the labels CSV (header first, LF line endings).
pub fn to_csv(rows: &[LabelRow]) -> Vec<u8> {
    let mut w = csv::WriterBuilder::new()
        .terminator(csv::Terminator::Any(b'\n'))
        .from_writer(Vec::new());
    w.write_record(HEADER).expect("write to memory");
    for r in rows {
        let step = r.step.to_string();
        w.write_record([
            &*text(&r.episode_id),
            step.as_str(),
            &text(&r.frontier),
            &text(&r.annotator),
            r.label.as_str(),
        ])
        .expect("write to memory");
    }
    w.into_inner().expect("flush to memory")
}

/// Labels as CSV.
impl Store {
    /// Imports a labels CSV (its bytes), all or nothing; see the module docs.
    pub async fn import_labels(&self, bytes: &[u8]) -> Result<ImportSummary, ImportError> {
        let bytes = bytes.to_vec();
        self.engine()
            .write(move |c, now| import(c, &bytes, now))
            .await
    }

    /// The labels CSV of every current label (for `labels export` and a download link), with
    /// the number of rows.
    pub async fn labels_csv(&self) -> Result<(Vec<u8>, usize), StoreError> {
        let rows = self.read(current_labels).await?;
        Ok((to_csv(&rows), rows.len()))
    }
}

impl fmt::Display for ImportSummary {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "{} rows: {} new, {} changed, {} unchanged",
            self.rows, self.inserted, self.changed, self.unchanged
        )?;
        if self.partial_steps > 0 {
            write!(
                f,
                "; {} (step, annotator) pairs still lack a label for some frontier",
                self.partial_steps
            )?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod fuzz {
    use super::*;
    use proptest::prelude::*;

    fn catalog() -> (Vec<FrontierKey>, Vec<AnnotatorRow>) {
        let frontiers = (0..3)
            .flat_map(|s| {
                ["A", "B"]
                    .into_iter()
                    .enumerate()
                    .map(move |(i, l)| FrontierKey {
                        episode_id: "ep1".into(),
                        step: s,
                        letter: l.into(),
                        frontier_id: s * 2 + i as i64 + 1,
                        step_id: s + 1,
                    })
            })
            .collect();
        let annotators = vec![
            AnnotatorRow {
                id: 1,
                name: "ana".into(),
                role: Role::Annotator,
            },
            AnnotatorRow {
                id: 2,
                name: "boss".into(),
                role: Role::Admin,
            },
        ];
        (frontiers, annotators)
    }

    fn field() -> impl Strategy<Value = String> {
        prop_oneof![
            Just("ep1".to_string()),
            Just("ana".to_string()),
            Just("boss".to_string()),
            Just("bad".to_string()),
            Just("not_bad".to_string()),
            Just("A".to_string()),
            Just("0".to_string()),
            Just("-1".to_string()),
            Just("\"q,\nx\"".to_string()),
            "\\PC{0,6}",
        ]
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 3000, ..ProptestConfig::default() })]

        #[test]
        fn arbitrary_bytes_never_panic(bytes in prop::collection::vec(any::<u8>(), 0..400)) {
            let (f, a) = catalog();
            if let Err(problems) = validate(&bytes, &f, &a) {
                prop_assert!(problems.iter().all(|p| !p.message.is_empty() && p.line >= 1));
            }
        }

        #[test]
        fn csv_shaped_input_never_panics_and_refusals_name_a_line(
            rows in prop::collection::vec(prop::collection::vec(field(), 0..7), 0..8),
        ) {
            let (f, a) = catalog();
            let mut text = String::from("episode_id,step,frontier,annotator,label\n");
            for r in &rows {
                text.push_str(&r.join(","));
                text.push('\n');
            }
            match validate(text.as_bytes(), &f, &a) {
                Ok(valid) => prop_assert!(valid.len() <= rows.len()),
                Err(problems) => {
                    prop_assert!(!problems.is_empty());
                    prop_assert!(problems.iter().all(|p| !p.message.is_empty() && p.line >= 1));
                }
            }
        }
    }
}
