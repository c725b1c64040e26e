//! The validating reader: one pass over the JSON value, every problem collected.

use super::json::{self, Fields, Json, NONFINITE};
use super::limits::{
    self, MAX_ANSWER_CHARS, MAX_CATEGORY_CHARS, MAX_DATASET_CHARS, MAX_EPISODE_ID_CHARS,
    MAX_FRONTIERS, MAX_GRID_SIDE, MAX_ID_CHARS, MAX_KEY_CHARS, MAX_NOTES_CHARS, MAX_QUESTION_CHARS,
    MAX_RESOLUTION_M, MAX_SCENE_ID_CHARS, MAX_TRAJECTORY_POINTS,
};
use super::{
    Episode, FORMAT_TAG, FORMAT_VERSION, Frontier, ImageAt, ImageRef, Key, Occupancy, Problem,
    RunMeta, SCORE_TOLERANCE, Signal, Step,
};
use crate::calib::grid::Grid;
use crate::calib::score;
use std::collections::HashMap;
use std::fmt;

/// Collects problems of one file.
struct Problems {
    file: String,
    list: Vec<Problem>,
}

impl Problems {
    fn new(file: String) -> Self {
        Problems {
            file,
            list: Vec::new(),
        }
    }
    /// A problem at `path` (an [`At`], or a field of the top level by name): the path is
    /// written out only here, when there is something to report.
    fn add(&mut self, path: impl fmt::Display, message: impl Into<String>) {
        self.list
            .push(Problem::at(self.file.clone(), path.to_string(), message));
    }
}

/// Where a value sits in its file: `steps[3].frontiers[1].logit` as a chain of keys and
/// indices borrowed from the caller, so that no text is made for a value that is fine.
#[derive(Clone, Copy)]
enum At<'a> {
    /// The file's top-level value (written as nothing).
    Root,
    /// A field of the value at the parent path.
    Key(&'a At<'a>, &'a str),
    /// An element of the array at the parent path.
    Index(&'a At<'a>, usize),
}

/// The top-level value.
const ROOT: At<'static> = At::Root;

impl<'a> At<'a> {
    /// Field `key` of a top-level object.
    fn top(key: &'a str) -> At<'a> {
        At::Key(&ROOT, key)
    }
    /// Field `key` of the object here.
    fn key(&'a self, key: &'a str) -> At<'a> {
        At::Key(self, key)
    }
    /// Element `i` of the array here.
    fn index(&'a self, i: usize) -> At<'a> {
        At::Index(self, i)
    }
}

impl fmt::Display for At<'_> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            At::Root => Ok(()),
            At::Key(At::Root, key) => f.write_str(key),
            At::Key(parent, key) => write!(f, "{parent}.{key}"),
            At::Index(parent, i) => write!(f, "{parent}[{i}]"),
        }
    }
}

fn kind(v: &Json<'_>) -> String {
    match v {
        Json::Null => "null".into(),
        Json::Bool(_) => "a boolean".into(),
        Json::Number(_) => "a number".into(),
        Json::String(s) if s.starts_with(NONFINITE) => s[1..].to_string(),
        Json::String(_) => "a string".into(),
        Json::Array(_) => "an array".into(),
        Json::Object(_) => "an object".into(),
    }
}

/// A finite number, or a problem.
fn number(v: &Json<'_>, path: &At<'_>, p: &mut Problems) -> Option<f64> {
    match v {
        Json::Number(n) => match n.as_f64() {
            Some(x) if x.is_finite() => Some(x),
            _ => {
                p.add(path, format!("must be a finite number, got {n}"));
                None
            }
        },
        Json::String(s) if s.starts_with(NONFINITE) => {
            p.add(path, format!("must be a finite number, got {}", &s[1..]));
            None
        }
        other => {
            p.add(path, format!("must be a number, got {}", kind(other)));
            None
        }
    }
}

/// A finite number that must also satisfy `ok`; `rule` completes "must be …, got x".
fn number_in(
    v: &Json<'_>,
    path: &At<'_>,
    p: &mut Problems,
    ok: impl Fn(f64) -> bool,
    rule: &str,
) -> Option<f64> {
    let x = number(v, path, p)?;
    if ok(x) {
        Some(x)
    } else {
        p.add(path, format!("must be {rule}, got {x}"));
        None
    }
}

/// A non-negative integer (integral floats such as `12.0` are accepted, as numpy writes them).
fn index(v: &Json<'_>, path: &At<'_>, p: &mut Problems) -> Option<u64> {
    if let Some(u) = v.as_u64() {
        return Some(u);
    }
    if let Some(f) = v.as_f64() {
        if f.is_finite() && f >= 0.0 && f.fract() == 0.0 && f < 9.0e15 {
            return Some(f as u64);
        }
    }
    p.add(path, format!("must be an integer >= 0, got {}", show(v)));
    None
}

fn show(v: &Json<'_>) -> String {
    match v {
        Json::Number(n) => n.to_string(),
        Json::String(s) if s.starts_with(NONFINITE) => s[1..].to_string(),
        Json::String(s) if s.chars().count() <= 40 => format!("{s:?}"),
        other => kind(other),
    }
}

/// A `[row, col]` pair.
fn cell(v: &Json<'_>, path: &At<'_>, p: &mut Problems) -> Option<(usize, usize)> {
    let Some(a) = v.as_array().filter(|a| a.len() == 2) else {
        p.add(
            path,
            format!("must be a [row, col] pair of integers, got {}", show(v)),
        );
        return None;
    };
    fn coordinate(v: &Json<'_>, at: &At<'_>, p: &mut Problems) -> Option<usize> {
        let x = index(v, at, p)?;
        if x >= MAX_GRID_SIDE as u64 {
            p.add(
                at,
                format!("{x} is beyond the largest grid ({MAX_GRID_SIDE} cells a side)"),
            );
            return None;
        }
        Some(x as usize)
    }
    let r = coordinate(&a[0], &path.index(0), p);
    let c = coordinate(&a[1], &path.index(1), p);
    Some((r?, c?))
}

fn string(v: &Json<'_>, path: &At<'_>, p: &mut Problems) -> Option<String> {
    match v {
        Json::String(s) if !s.starts_with(NONFINITE) => Some(s.to_string()),
        other => {
            p.add(path, format!("must be a string, got {}", kind(other)));
            None
        }
    }
}

fn optional_string(obj: &Fields<'_>, key: &str, path: &At<'_>, p: &mut Problems) -> Option<String> {
    match obj.get(key) {
        None | Some(Json::Null) => None,
        Some(v) => string(v, &path.key(key), p),
    }
}

fn required_string(obj: &Fields<'_>, key: &str, path: &At<'_>, p: &mut Problems) -> Option<String> {
    match obj.get(key) {
        None | Some(Json::Null) => {
            p.add(path.key(key), "is required");
            None
        }
        Some(v) => {
            let s = string(v, &path.key(key), p)?;
            if s.trim().is_empty() {
                p.add(path.key(key), "must not be empty");
                return None;
            }
            Some(s)
        }
    }
}

/// `s` when it has at most `max` characters; else a problem at `path` ("is N characters long;
/// {subject} at most MAX", e.g. subject "a question has").
fn bounded(
    s: Option<String>,
    path: &At<'_>,
    max: usize,
    subject: &str,
    p: &mut Problems,
) -> Option<String> {
    let s = s?;
    // Counting stops past the bound: a ten-million-character field costs no more than that.
    let n = s.chars().take(max + 1).count();
    if n > max {
        let n = s.chars().count();
        p.add(
            path,
            format!("is {n} characters long; {subject} at most {max}"),
        );
        return None;
    }
    Some(s)
}

/// The first control or direction-changing character of `s`, as a problem.
fn control_in(s: &str) -> Option<String> {
    s.chars()
        .find(|&c| limits::is_control(c))
        .map(|c| format!("contains a control character (U+{:04X})", c as u32))
}

/// Why an `episode_id` cannot name a folder (see [`MAX_EPISODE_ID_CHARS`]).
fn episode_id_problem(id: &str) -> Option<String> {
    let n = id.chars().count();
    if n > MAX_EPISODE_ID_CHARS {
        return Some(format!(
            "is {n} characters long; an episode id has at most {MAX_EPISODE_ID_CHARS}"
        ));
    }
    if let Some(m) = control_in(id) {
        return Some(m);
    }
    if id.contains(['/', '\\']) {
        return Some("must not contain '/' or '\\' (it names a folder)".into());
    }
    if id == "." || id == ".." {
        return Some("must not be \".\" or \"..\"".into());
    }
    if id.trim() != id {
        return Some("must not start or end with whitespace".into());
    }
    None
}

/// Why a frontier `id` cannot be the letters on a card (see [`MAX_ID_CHARS`]).
fn frontier_id_problem(id: &str) -> Option<String> {
    let n = id.chars().count();
    if n > MAX_ID_CHARS {
        return Some(format!(
            "is {n} characters long; an id has at most {MAX_ID_CHARS} (the letters shown to the VLM)"
        ));
    }
    if let Some(m) = control_in(id) {
        return Some(m);
    }
    if id.contains(['/', '\\']) {
        return Some("must not contain '/' or '\\'".into());
    }
    if id.chars().any(char::is_whitespace) {
        return Some("must not contain whitespace".into());
    }
    None
}

/// Checks that an image path is relative and stays inside the episode folder by its text
/// (links are checked by the importer against the file system).
pub(crate) fn check_relative(rel: &str) -> Result<(), String> {
    if rel.is_empty() {
        return Err("must not be empty".into());
    }
    let bytes = rel.as_bytes();
    let drive = bytes.len() >= 2 && bytes[1] == b':' && bytes[0].is_ascii_alphabetic();
    if rel.starts_with('/') || rel.starts_with('\\') || drive {
        return Err(format!(
            "{rel:?} is an absolute path; image paths must be relative to the episode folder"
        ));
    }
    if rel.split(['/', '\\']).any(|c| c == "..") {
        return Err(format!(
            "{rel:?} contains '..'; image paths must stay inside the episode folder"
        ));
    }
    Ok(())
}

fn image_ref(v: &Json<'_>, path: &At<'_>, at: ImageAt, p: &mut Problems) -> Option<ImageRef> {
    let s = string(v, path, p)?;
    match check_relative(&s) {
        Ok(()) => Some(ImageRef {
            rel: s,
            json_path: at,
        }),
        Err(m) => {
            p.add(path, m);
            None
        }
    }
}

fn parse_json<'a>(text: &'a str, p: &mut Problems) -> Option<Fields<'a>> {
    match json::parse(text) {
        Ok(Json::Object(m)) => Some(m),
        Ok(other) => {
            p.add(ROOT, format!("must be a JSON object, got {}", kind(&other)));
            None
        }
        Err(e) => {
            p.add(ROOT, format!("invalid JSON: {e}"));
            None
        }
    }
}

/// Validates `run.json`.
///
/// ```
/// use ptp_calib::run_format::parse_run_json;
/// let meta = parse_run_json(r#"{"format": "ptp-run", "version": 1, "source": "3d-mem"}"#).unwrap();
/// assert_eq!(meta.source.as_deref(), Some("3d-mem"));
/// let e = parse_run_json(r#"{"format": "ptp-run", "version": 2}"#).unwrap_err();
/// assert_eq!(e[0].to_string(), "run.json: version: unsupported version 2 (this build reads version 1)");
/// ```
pub fn parse_run_json(text: &str) -> Result<RunMeta, Vec<Problem>> {
    let mut p = Problems::new("run.json".into());
    let Some(obj) = parse_json(text, &mut p) else {
        return Err(p.list);
    };
    match obj.get("format") {
        None => p.add("format", format!("is required (must be {FORMAT_TAG:?})")),
        Some(Json::String(s)) if s == FORMAT_TAG => {}
        Some(v) => p.add("format", format!("must be {FORMAT_TAG:?}, got {}", show(v))),
    }
    match obj.get("version") {
        None => p.add("version", format!("is required (must be {FORMAT_VERSION})")),
        Some(v) => match v.as_u64() {
            Some(FORMAT_VERSION) => {}
            Some(n) => p.add(
                "version",
                format!("unsupported version {n} (this build reads version {FORMAT_VERSION})"),
            ),
            None => p.add(
                "version",
                format!("must be the integer {FORMAT_VERSION}, got {}", show(v)),
            ),
        },
    }
    let dataset = optional_string(&obj, "dataset", &ROOT, &mut p);
    let notes = optional_string(&obj, "notes", &ROOT, &mut p);
    let meta = RunMeta {
        source: optional_string(&obj, "source", &ROOT, &mut p),
        dataset: bounded(
            dataset,
            &At::top("dataset"),
            MAX_DATASET_CHARS,
            "a dataset name has",
            &mut p,
        ),
        notes: bounded(
            notes,
            &At::top("notes"),
            MAX_NOTES_CHARS,
            "notes have",
            &mut p,
        ),
    };
    if p.list.is_empty() {
        Ok(meta)
    } else {
        Err(p.list)
    }
}

/// Validates one `episode.json` found in `episodes/<folder>/`. Returns every problem found.
pub fn parse_episode(folder: &str, text: &str) -> Result<Episode, Vec<Problem>> {
    let file = format!("episodes/{folder}/episode.json");
    let mut p = Problems::new(file.clone());
    let Some(obj) = parse_json(text, &mut p) else {
        return Err(p.list);
    };
    let episode_id = required_string(&obj, "episode_id", &ROOT, &mut p).filter(|id| {
        match episode_id_problem(id) {
            Some(m) => {
                p.add("episode_id", m);
                false
            }
            None => true,
        }
    });
    if let Some(id) = &episode_id {
        if id != folder {
            p.add(
                "episode_id",
                format!("{id:?} differs from its folder name {folder:?}"),
            );
        }
    }
    let question = required_string(&obj, "question", &ROOT, &mut p);
    let question = bounded(
        question,
        &At::top("question"),
        MAX_QUESTION_CHARS,
        "a question has",
        &mut p,
    );
    let scene_id = optional_string(&obj, "scene_id", &ROOT, &mut p);
    let scene_id = bounded(
        scene_id,
        &At::top("scene_id"),
        MAX_SCENE_ID_CHARS,
        "a scene id has",
        &mut p,
    );
    let answer = optional_string(&obj, "answer", &ROOT, &mut p);
    let answer = bounded(
        answer,
        &At::top("answer"),
        MAX_ANSWER_CHARS,
        "an answer has",
        &mut p,
    );
    let category = optional_string(&obj, "category", &ROOT, &mut p);
    let category = bounded(
        category,
        &At::top("category"),
        MAX_CATEGORY_CHARS,
        "a category has",
        &mut p,
    );
    // The scene's floor area, the denominator of coverage as a fraction (compare-runs).
    let scene_area_m2 = match obj.get("scene_area_m2") {
        None | Some(Json::Null) => None,
        Some(v) => number_in(
            v,
            &At::top("scene_area_m2"),
            &mut p,
            |a| a > 0.0,
            "> 0 square metres",
        ),
    };
    // The overall row of the evaluation tables is named `all`: a category of that name would
    // be indistinguishable from it.
    if category.as_deref() == Some(crate::calib::eval::ALL) {
        p.add(
            "category",
            format!(
                "{:?} is reserved: it names the overall row of the evaluation \
                 tables (docs/src/formats/evaluation.md); use another name",
                crate::calib::eval::ALL
            ),
        );
    }
    let mut steps = Vec::new();
    match obj.get("steps") {
        None | Some(Json::Null) => p.add("steps", "is required"),
        Some(Json::Array(a)) if a.is_empty() => p.add("steps", "must hold at least one step"),
        Some(Json::Array(a)) => {
            let mut seen: HashMap<u64, usize> = HashMap::new();
            let steps_at = At::top("steps");
            for (i, v) in a.iter().enumerate() {
                let path = steps_at.index(i);
                if let Some(s) = parse_step(v, &path, &mut p, &mut seen, i) {
                    steps.push(s);
                }
            }
        }
        Some(v) => p.add("steps", format!("must be an array, got {}", kind(v))),
    }
    if !p.list.is_empty() {
        return Err(p.list);
    }
    Ok(Episode {
        file,
        episode_id: episode_id.unwrap_or_default(),
        scene_id,
        question: question.unwrap_or_default(),
        answer,
        category,
        scene_area_m2,
        steps,
    })
}

fn parse_step(
    v: &Json<'_>,
    path: &At<'_>,
    p: &mut Problems,
    seen: &mut HashMap<u64, usize>,
    i: usize,
) -> Option<Step> {
    let Some(obj) = v.as_object() else {
        p.add(path, format!("must be an object, got {}", kind(v)));
        return None;
    };
    let before = p.list.len();
    let step = match obj.get("step") {
        None | Some(Json::Null) => {
            p.add(path.key("step"), "is required");
            None
        }
        Some(v) => index(v, &path.key("step"), p).and_then(|n| {
            if n > u32::MAX as u64 {
                p.add(path.key("step"), format!("{n} is too large"));
                return None;
            }
            if let Some(first) = seen.get(&n) {
                p.add(
                    path.key("step"),
                    format!("step {n} appears twice (also at steps[{first}])"),
                );
            } else {
                seen.insert(n, i);
            }
            Some(n as u32)
        }),
    };
    let agent = match obj.get("agent") {
        None | Some(Json::Null) => None,
        Some(v) => cell(v, &path.key("agent"), p),
    };
    let mut trajectory = Vec::new();
    match obj.get("trajectory") {
        None | Some(Json::Null) => {}
        Some(Json::Array(a)) if a.len() > MAX_TRAJECTORY_POINTS => p.add(
            path.key("trajectory"),
            format!(
                "has {} points; a trajectory has at most {MAX_TRAJECTORY_POINTS}",
                a.len()
            ),
        ),
        Some(Json::Array(a)) => {
            trajectory.reserve(a.len());
            for (k, c) in a.iter().enumerate() {
                if let Some(c) = cell(c, &path.key("trajectory").index(k), p) {
                    trajectory.push(c);
                }
            }
        }
        Some(v) => p.add(
            path.key("trajectory"),
            format!("must be an array of [row, col] pairs, got {}", kind(v)),
        ),
    }
    let occupancy = match obj.get("occupancy") {
        None | Some(Json::Null) => None,
        Some(v) => parse_occupancy(v, &path.key("occupancy"), i, p),
    };
    let map_image = match obj.get("map_image") {
        None | Some(Json::Null) => None,
        Some(v) => image_ref(v, &path.key("map_image"), ImageAt::Map { step: i }, p),
    };
    let mut frontiers = Vec::new();
    let fpath = path.key("frontiers");
    // A step has at most MAX_FRONTIERS frontiers: their ids and keys are looked up in lists.
    let mut ids: Vec<String> = Vec::new();
    // Whether the frontiers were read, so `chosen` can be checked against their ids.
    let mut listed = false;
    match obj.get("frontiers") {
        None | Some(Json::Null) => p.add(fpath, "is required"),
        Some(Json::Array(a)) if a.is_empty() => p.add(fpath, "must hold at least one frontier"),
        Some(Json::Array(a)) if a.len() > MAX_FRONTIERS => p.add(
            fpath,
            format!(
                "has {} frontiers; a step has at most {MAX_FRONTIERS}",
                a.len()
            ),
        ),
        Some(Json::Array(a)) => {
            listed = true;
            let mut keys: Vec<(Key, usize)> = Vec::new();
            let mut parsed: Vec<(Option<Frontier>, Option<f64>)> = Vec::with_capacity(a.len());
            for (j, f) in a.iter().enumerate() {
                let at = fpath.index(j);
                parsed.push(parse_frontier(f, &at, p, (&mut ids, &mut keys), (i, j)));
            }
            if parsed.iter().all(|(f, _)| f.is_some()) {
                let fs: Vec<(Frontier, Option<f64>)> =
                    parsed.into_iter().map(|(f, s)| (f.unwrap(), s)).collect();
                frontiers = score_step(fs, &fpath, path, p);
            }
        }
        Some(v) => p.add(fpath, format!("must be an array, got {}", kind(v))),
    }
    let chosen = match obj.get("chosen") {
        None => None,
        Some(Json::Null) => Some(None),
        Some(Json::String(id)) if !id.starts_with(NONFINITE) => {
            if listed && !ids.iter().any(|known| known == id) {
                p.add(
                    path.key("chosen"),
                    format!(
                        "{} is not the id of a frontier of this step",
                        show(&Json::String(id.clone()))
                    ),
                );
            }
            Some(Some(id.to_string()))
        }
        Some(v) => {
            p.add(
                path.key("chosen"),
                format!(
                    "must be the id of a frontier of this step or null, got {}",
                    kind(v)
                ),
            );
            None
        }
    };
    if p.list.len() > before {
        return None;
    }
    Some(Step {
        step: step?,
        agent,
        trajectory,
        occupancy,
        map_image,
        frontiers,
        chosen,
    })
}

fn parse_occupancy(
    v: &Json<'_>,
    path: &At<'_>,
    step: usize,
    p: &mut Problems,
) -> Option<Occupancy> {
    let Some(obj) = v.as_object() else {
        p.add(path, format!("must be an object, got {}", kind(v)));
        return None;
    };
    let resolution_m = match obj.get("resolution_m") {
        None | Some(Json::Null) => {
            p.add(path.key("resolution_m"), "is required");
            None
        }
        Some(v) => number_in(
            v,
            &path.key("resolution_m"),
            p,
            |r| r > 0.0,
            "> 0 metres per cell",
        )
        .and_then(|r| {
            if r > MAX_RESOLUTION_M {
                p.add(
                    path.key("resolution_m"),
                    format!("must be at most {MAX_RESOLUTION_M} metres per cell, got {r}"),
                );
                return None;
            }
            Some(r)
        }),
    };
    let image = obj.get("image").filter(|v| !v.is_null());
    let rows = obj.get("rows").filter(|v| !v.is_null());
    match (image, rows) {
        (Some(_), Some(_)) => {
            p.add(path, "needs exactly one of image, rows (has both)");
            None
        }
        (None, None) => {
            p.add(path, "needs exactly one of image, rows (has neither)");
            None
        }
        (Some(img), None) => {
            let image = image_ref(img, &path.key("image"), ImageAt::Occupancy { step }, p)?;
            Some(Occupancy::Image {
                image,
                resolution_m: resolution_m?,
            })
        }
        (None, Some(rows)) => {
            let Some(a) = rows.as_array() else {
                p.add(
                    path.key("rows"),
                    format!("must be an array of strings, got {}", kind(rows)),
                );
                return None;
            };
            if a.len() > MAX_GRID_SIDE {
                p.add(
                    path.key("rows"),
                    format!("has {} rows; a grid has at most {MAX_GRID_SIDE}", a.len()),
                );
                return None;
            }
            let mut lines = Vec::with_capacity(a.len());
            for (k, r) in a.iter().enumerate() {
                let line = string(r, &path.key("rows").index(k), p)?;
                let n = line.chars().count();
                if n > MAX_GRID_SIDE {
                    p.add(
                        path.key("rows").index(k),
                        format!("has {n} cells; a grid row has at most {MAX_GRID_SIDE}"),
                    );
                    return None;
                }
                lines.push(line);
            }
            let res = resolution_m?;
            match Grid::from_rows(&lines, res) {
                Ok(grid) => Some(Occupancy::Rows { grid }),
                Err(e) => {
                    // GridError's text starts with the field it is about (`rows[3]: ...`).
                    let msg = e.to_string();
                    match msg.split_once(": ") {
                        Some((field, rest)) if field.starts_with("rows[") => {
                            p.add(path.key(field), rest)
                        }
                        _ => p.add(path.key("rows"), msg),
                    }
                    None
                }
            }
        }
    }
}

/// A frontier's `key`: a string or a 64-bit integer.
fn parse_key(v: &Json<'_>, path: &At<'_>, p: &mut Problems) -> Option<Key> {
    match v {
        Json::String(s) if !s.starts_with(NONFINITE) => {
            let n = s.chars().count();
            if s.is_empty() {
                p.add(path, "must not be empty");
                None
            } else if n > MAX_KEY_CHARS {
                p.add(
                    path,
                    format!("is {n} characters long; a key has at most {MAX_KEY_CHARS}"),
                );
                None
            } else {
                Some(Key::Text(s.to_string()))
            }
        }
        Json::Number(n) => match n.as_i64() {
            Some(i) => Some(Key::Int(i)),
            None => {
                p.add(
                    path,
                    format!("must be a string or a 64-bit integer, got {n}"),
                );
                None
            }
        },
        other => {
            p.add(
                path,
                format!("must be a string or an integer, got {}", kind(other)),
            );
            None
        }
    }
}

fn parse_frontier(
    v: &Json<'_>,
    path: &At<'_>,
    p: &mut Problems,
    (ids, keys): (&mut Vec<String>, &mut Vec<(Key, usize)>),
    (step, j): (usize, usize),
) -> (Option<Frontier>, Option<f64>) {
    let Some(obj) = v.as_object() else {
        p.add(path, format!("must be an object, got {}", kind(v)));
        return (None, None);
    };
    let before = p.list.len();
    let id = required_string(obj, "id", path, p).filter(|id| match frontier_id_problem(id) {
        Some(m) => {
            p.add(path.key("id"), m);
            false
        }
        None => true,
    });
    if let Some(id) = &id {
        if ids.contains(id) {
            p.add(path.key("id"), format!("{id:?} is used twice in this step"));
        } else {
            ids.push(id.clone());
        }
    }
    let image = match obj.get("image") {
        None | Some(Json::Null) => {
            p.add(path.key("image"), "is required");
            None
        }
        Some(v) => image_ref(
            v,
            &path.key("image"),
            ImageAt::Frontier { step, frontier: j },
            p,
        ),
    };
    let logit = obj.get("logit").filter(|v| !v.is_null());
    let confidence = obj.get("confidence").filter(|v| !v.is_null());
    let signal = match (logit, confidence) {
        (Some(_), Some(_)) => {
            p.add(path, "needs exactly one of logit, confidence (has both)");
            None
        }
        (None, None) => {
            p.add(path, "needs exactly one of logit, confidence (has neither)");
            None
        }
        (Some(z), None) => number(z, &path.key("logit"), p).map(Signal::Logit),
        (None, Some(c)) => number_in(
            c,
            &path.key("confidence"),
            p,
            |c| c > 0.0 && c <= 1.0,
            "in (0, 1]",
        )
        .map(Signal::Confidence),
    };
    let cell_v = match obj.get("cell") {
        None | Some(Json::Null) => None,
        Some(v) => cell(v, &path.key("cell"), p),
    };
    let distance_m = match obj.get("distance_m") {
        None | Some(Json::Null) => None,
        Some(v) => number_in(v, &path.key("distance_m"), p, |d| d >= 0.0, ">= 0 metres"),
    };
    let score = match obj.get("score") {
        None | Some(Json::Null) => None,
        Some(v) => number(v, &path.key("score"), p),
    };
    let key = match obj.get("key") {
        None | Some(Json::Null) => None,
        Some(v) => parse_key(v, &path.key("key"), p),
    };
    if let Some(k) = &key {
        match keys.iter().find(|(known, _)| known == k).map(|(_, j)| j) {
            Some(first) => p.add(
                path.key("key"),
                format!(
                    "{} is used twice in this step (also at frontiers[{first}])",
                    k.canonical_json()
                ),
            ),
            None => keys.push((k.clone(), j)),
        }
    }
    if p.list.len() > before {
        return (None, None);
    }
    (
        Some(Frontier {
            id: id.unwrap_or_default(),
            image: image.expect("checked above"),
            cell: cell_v,
            signal: signal.expect("checked above"),
            score: f64::NAN,
            distance_m,
            key,
        }),
        score,
    )
}

/// Recomputes the step scores and checks any logged `score` against them.
fn score_step(
    fs: Vec<(Frontier, Option<f64>)>,
    fpath: &At<'_>,
    step_path: &At<'_>,
    p: &mut Problems,
) -> Vec<Frontier> {
    let logits: Vec<f64> = fs
        .iter()
        .filter_map(|(f, _)| match f.signal {
            Signal::Logit(z) => Some(z),
            Signal::Confidence(_) => None,
        })
        .collect();
    let confs: Vec<f64> = fs
        .iter()
        .filter_map(|(f, _)| match f.signal {
            Signal::Confidence(c) => Some(c),
            Signal::Logit(_) => None,
        })
        .collect();
    let signal = if confs.is_empty() {
        score::Signal::Logits(&logits)
    } else if logits.is_empty() {
        score::Signal::Confidences(&confs)
    } else {
        p.add(
            step_path,
            "mixes logits and confidences; a step's frontiers must all give the same kind",
        );
        return Vec::new();
    };
    let scores = match score::step_scores(signal) {
        Ok(s) => s,
        Err(e) => {
            p.add(fpath, e.to_string());
            return Vec::new();
        }
    };
    let mut out = Vec::with_capacity(fs.len());
    for (j, ((mut f, logged), s)) in fs.into_iter().zip(scores).enumerate() {
        if let Some(l) = logged {
            if (l - s).abs() > SCORE_TOLERANCE {
                p.add(
                    fpath.index(j).key("score"),
                    format!(
                        "{l} does not match the recomputed step score {s:.9} (tolerance {SCORE_TOLERANCE:e})"
                    ),
                );
            }
        }
        f.score = s;
        out.push(f);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn errs(text: &str) -> Vec<String> {
        parse_episode("e", text)
            .unwrap_err()
            .into_iter()
            .map(|p| format!("{}: {}", p.path, p.message))
            .collect()
    }

    fn ep(frontiers: &str) -> String {
        format!(
            r#"{{"episode_id": "e", "question": "q?", "steps": [{{"step": 0, "frontiers": {frontiers}}}]}}"#
        )
    }

    #[test]
    fn good_episode_scores_recomputed() {
        let e = parse_episode(
            "e",
            &ep(r#"[{"id":"A","image":"a.png","logit":2.0,"score":1.0},
                    {"id":"B","image":"b.png","logit":1.0,"distance_m":3.5,"cell":[1,2]}]"#),
        )
        .unwrap();
        let f = &e.steps[0].frontiers;
        assert_eq!(f[0].score, 1.0);
        assert!((f[1].score - (-1.0f64).exp()).abs() < 1e-15);
        assert_eq!(f[1].cell, Some((1, 2)));
        assert_eq!(f[1].distance_m, Some(3.5));
    }

    #[test]
    fn all_problems_are_reported_with_paths() {
        let text = r#"{"episode_id": "x", "steps": [
            {"step": 0, "frontiers": [{"id":"A","image":"/abs.png","logit":1}]},
            {"step": 0, "frontiers": []},
            {"step": -1, "frontiers": [{"id":"A","image":"../a.png","confidence":0},
                                        {"id":"B","image":"b.png","confidence":1.5}]}
        ]}"#;
        assert_eq!(
            errs(text),
            [
                "episode_id: \"x\" differs from its folder name \"e\"",
                "question: is required",
                "steps[0].frontiers[0].image: \"/abs.png\" is an absolute path; image paths must be relative to the episode folder",
                "steps[1].step: step 0 appears twice (also at steps[0])",
                "steps[1].frontiers: must hold at least one frontier",
                "steps[2].step: must be an integer >= 0, got -1",
                "steps[2].frontiers[0].image: \"../a.png\" contains '..'; image paths must stay inside the episode folder",
                "steps[2].frontiers[0].confidence: must be in (0, 1], got 0",
                "steps[2].frontiers[1].confidence: must be in (0, 1], got 1.5",
            ]
        );
    }

    /// A step whose frontiers are refused as a whole (none, or too many) gets that one problem,
    /// not a second one saying its `chosen` names no frontier.
    #[test]
    fn chosen_is_checked_only_against_frontiers_that_were_read() {
        let text = r#"{"episode_id": "e", "question": "q?",
            "steps": [{"step": 0, "frontiers": [], "chosen": "A"}]}"#;
        assert_eq!(
            errs(text),
            ["steps[0].frontiers: must hold at least one frontier"]
        );
        let text = r#"{"episode_id": "e", "question": "q?",
            "steps": [{"step": 0, "frontiers": [{"id":"A","image":"a.png","logit":1}],
                       "chosen": "B"}]}"#;
        assert_eq!(
            errs(text),
            ["steps[0].chosen: \"B\" is not the id of a frontier of this step"]
        );
    }

    #[test]
    fn the_overall_category_name_is_reserved() {
        let text = r#"{"episode_id": "e", "question": "q?", "category": "all",
            "steps": [{"step": 0, "frontiers": [{"id":"A","image":"a.png","logit":1}]}]}"#;
        assert_eq!(
            errs(text),
            [
                "category: \"all\" is reserved: it names the overall row of the evaluation tables (docs/src/formats/evaluation.md); use another name"
            ]
        );
        let ok = text.replace(r#""all""#, r#""All rooms""#);
        assert!(parse_episode("e", &ok).is_ok());
    }

    #[test]
    fn scene_area_is_optional_and_positive() {
        let text = |area: &str| {
            format!(
                r#"{{"episode_id": "e", "question": "q?", "scene_area_m2": {area},
                "steps": [{{"step": 0, "frontiers": [{{"id":"A","image":"a.png","logit":1}}]}}]}}"#
            )
        };
        assert_eq!(
            parse_episode("e", &text("82.5")).unwrap().scene_area_m2,
            Some(82.5)
        );
        assert_eq!(
            parse_episode("e", &text("null")).unwrap().scene_area_m2,
            None
        );
        assert_eq!(
            errs(&text("0")),
            ["scene_area_m2: must be > 0 square metres, got 0"]
        );
        assert_eq!(
            errs(&text("\"big\"")),
            ["scene_area_m2: must be a number, got a string"]
        );
        assert_eq!(
            errs(&text("NaN")),
            ["scene_area_m2: must be a finite number, got NaN"]
        );
    }

    #[test]
    fn logged_score_must_match() {
        let e = errs(&ep(r#"[{"id":"A","image":"a.png","logit":2.0},
                            {"id":"B","image":"b.png","logit":1.0,"score":0.5}]"#));
        assert_eq!(e.len(), 1);
        assert!(
            e[0].starts_with("steps[0].frontiers[1].score: 0.5 does not match the recomputed step score 0.367879441"),
            "{e:?}"
        );
        // within tolerance passes
        let s = (-1.0f64).exp() + 5e-7;
        parse_episode(
            "e",
            &ep(&format!(
                r#"[{{"id":"A","image":"a.png","logit":2.0}},{{"id":"B","image":"b.png","logit":1.0,"score":{s}}}]"#
            )),
        )
        .unwrap();
    }

    #[test]
    fn nonfinite_and_both_signals() {
        assert_eq!(
            errs(&ep(r#"[{"id":"A","image":"a.png","logit":Infinity},
                        {"id":"B","image":"b.png","logit":1,"confidence":0.5},
                        {"id":"C","image":"c.png","logit":-Infinity}]"#)),
            [
                "steps[0].frontiers[0].logit: must be a finite number, got Infinity",
                "steps[0].frontiers[1]: needs exactly one of logit, confidence (has both)",
                "steps[0].frontiers[2].logit: must be a finite number, got -Infinity",
            ]
        );
    }

    #[test]
    fn occupancy_rows_checked() {
        let text = r#"{"episode_id": "e", "question": "q", "steps": [{"step": 0,
            "occupancy": {"rows": ["...", ".."], "resolution_m": 0.1},
            "frontiers": [{"id":"A","image":"a.png","logit":1}]},
            {"step": 1, "occupancy": {"rows": ["..x"], "resolution_m": 0},
            "frontiers": [{"id":"A","image":"a.png","logit":1}]},
            {"step": 2, "occupancy": {"resolution_m": 0.1},
            "frontiers": [{"id":"A","image":"a.png","logit":1}]}]}"#;
        assert_eq!(
            errs(text),
            [
                "steps[0].occupancy.rows[1]: has 2 cells but rows[0] has 3 (rows must be of equal length)",
                "steps[1].occupancy.resolution_m: must be > 0 metres per cell, got 0",
                "steps[2].occupancy: needs exactly one of image, rows (has neither)",
            ]
        );
    }

    #[test]
    fn mixed_signals_refused() {
        assert_eq!(
            errs(&ep(
                r#"[{"id":"A","image":"a.png","logit":1},{"id":"B","image":"b.png","confidence":0.5}]"#
            )),
            [
                "steps[0]: mixes logits and confidences; a step's frontiers must all give the same kind"
            ]
        );
    }

    #[test]
    fn invalid_json_and_wrong_types() {
        let e = errs("{\"episode_id\": ");
        assert!(e[0].starts_with(": invalid JSON: EOF"), "{e:?}");
        assert_eq!(errs("[1]"), [": must be a JSON object, got an array"]);
        assert_eq!(
            errs(r#"{"episode_id": "e", "question": 3, "steps": {}}"#),
            [
                "question: must be a string, got a number",
                "steps: must be an array, got an object"
            ]
        );
    }

    #[test]
    fn run_json_checks() {
        let e = parse_run_json(r#"{"format": "other", "version": "1"}"#).unwrap_err();
        let t: Vec<String> = e.iter().map(|p| p.to_string()).collect();
        assert_eq!(
            t,
            [
                "run.json: format: must be \"ptp-run\", got \"other\"",
                "run.json: version: must be the integer 1, got \"1\"",
            ]
        );
        assert!(
            parse_run_json("{").unwrap_err()[0]
                .to_string()
                .starts_with("run.json: invalid JSON")
        );
    }

    #[test]
    fn limits_are_checked_with_the_field_named() {
        let long_id = "W".repeat(17);
        assert_eq!(
            errs(&ep(&format!(
                r#"[{{"id":"{long_id}","image":"a.png","logit":1}}]"#
            ))),
            [
                "steps[0].frontiers[0].id: is 17 characters long; an id has at most 16 (the letters shown to the VLM)"
            ]
        );
        let many: Vec<String> = (0..257)
            .map(|i| format!(r#"{{"id":"F{i}","image":"a.png","logit":1}}"#))
            .collect();
        assert_eq!(
            errs(&ep(&format!("[{}]", many.join(",")))),
            ["steps[0].frontiers: has 257 frontiers; a step has at most 256"]
        );
        let step = |extra: &str| {
            format!(
                r#"{{"episode_id": "e", "question": "q", "steps": [{{"step": 0, {extra},
                "frontiers": [{{"id":"A","image":"a.png","logit":1,"cell":[0,4096]}}]}}]}}"#
            )
        };
        let points = vec!["[1,1]"; 100_001].join(",");
        assert_eq!(
            errs(&step(&format!(r#""trajectory": [{points}]"#))),
            [
                "steps[0].trajectory: has 100001 points; a trajectory has at most 100000",
                "steps[0].frontiers[0].cell[1]: 4096 is beyond the largest grid (4096 cells a side)",
            ]
        );
        let rows = vec![r#"".""#; 4097].join(",");
        let wide = ".".repeat(4097);
        assert_eq!(
            errs(&step(&format!(
                r#""occupancy": {{"rows": [{rows}], "resolution_m": 0.1}}, "agent": [18446744073709551615, 0]"#
            ))),
            [
                "steps[0].agent[0]: 18446744073709551615 is beyond the largest grid (4096 cells a side)",
                "steps[0].occupancy.rows: has 4097 rows; a grid has at most 4096",
                "steps[0].frontiers[0].cell[1]: 4096 is beyond the largest grid (4096 cells a side)",
            ]
        );
        assert_eq!(
            errs(&step(&format!(
                r#""occupancy": {{"rows": ["{wide}"], "resolution_m": 1000}}"#
            )))[..2],
            [
                "steps[0].occupancy.resolution_m: must be at most 100 metres per cell, got 1000",
                "steps[0].occupancy.rows[0]: has 4097 cells; a grid row has at most 4096",
            ]
        );
    }

    /// The problems of an episode with `episode_id` (its folder of the same name), the text
    /// fields `extra` and one frontier of id `id`.
    fn text_errs(episode_id: &str, extra: serde_json::Value, id: &str) -> Vec<String> {
        let mut v = serde_json::json!({
            "episode_id": episode_id, "question": "Where is the sink?",
            "steps": [{"step": 0, "frontiers": [{"id": id, "image": "a.png", "logit": 1}]}]
        });
        for (k, x) in extra.as_object().unwrap() {
            v[k] = x.clone();
        }
        match parse_episode(episode_id, &v.to_string()) {
            Ok(_) => Vec::new(),
            Err(e) => e
                .into_iter()
                .map(|p| format!("{}: {}", p.path, p.message))
                .collect(),
        }
    }

    /// Episode ids name folders and frontier ids are letters on a map: both were taken with NUL,
    /// `/`, `../x` and leading spaces (" A" beside "A"), and a question of ten million
    /// characters was stored whole. Every text field is bounded, each refusal naming its field.
    #[test]
    fn text_fields_are_bounded_with_the_field_named() {
        let none = serde_json::json!({});
        assert!(text_errs("ep-1", none.clone(), "A").is_empty());
        assert!(text_errs(&"e".repeat(128), none.clone(), &"W".repeat(16)).is_empty());
        let one = |id: &str, extra: serde_json::Value, fid: &str| {
            let e = text_errs(id, extra, fid);
            assert_eq!(e.len(), 1, "{e:?}");
            e.into_iter().next().unwrap()
        };
        assert_eq!(
            one(&"e".repeat(129), none.clone(), "A"),
            "episode_id: is 129 characters long; an episode id has at most 128"
        );
        for (id, why) in [
            ("a\u{0}b", "contains a control character (U+0000)"),
            ("a\u{7}", "contains a control character (U+0007)"),
            ("a/b", "must not contain '/' or '\\' (it names a folder)"),
            ("a\\b", "must not contain '/' or '\\' (it names a folder)"),
            (".", "must not be \".\" or \"..\""),
            ("..", "must not be \".\" or \"..\""),
            (" a", "must not start or end with whitespace"),
            ("a\t", "contains a control character (U+0009)"),
            ("a ", "must not start or end with whitespace"),
        ] {
            assert_eq!(
                one(id, none.clone(), "A"),
                format!("episode_id: {why}"),
                "{id:?}"
            );
        }
        let fid = "steps[0].frontiers[0].id";
        for (id, why) in [
            ("A\u{0}", "contains a control character (U+0000)"),
            ("../x", "must not contain '/' or '\\'"),
            ("a\\b", "must not contain '/' or '\\'"),
            (" A", "must not contain whitespace"),
            ("A B", "must not contain whitespace"),
            ("A\u{00A0}", "must not contain whitespace"),
            ("A\u{202E}", "contains a control character (U+202E)"),
        ] {
            assert_eq!(
                one("e", none.clone(), id),
                format!("{fid}: {why}"),
                "{id:?}"
            );
        }
        for (field, max, what) in [
            ("question", 4096, "a question"),
            ("answer", 4096, "an answer"),
            ("category", 128, "a category"),
            ("scene_id", 256, "a scene id"),
        ] {
            let ok = serde_json::json!({ field: "q".repeat(max) });
            assert!(text_errs("e", ok, "A").is_empty(), "{field} at {max}");
            let long = serde_json::json!({ field: "q".repeat(max + 1) });
            assert_eq!(
                one("e", long, "A"),
                format!(
                    "{field}: is {} characters long; {what} has at most {max}",
                    max + 1
                )
            );
        }
        // Characters, not bytes: 4,096 two-byte characters are a question.
        let wide = serde_json::json!({"question": "é".repeat(4096)});
        assert!(text_errs("e", wide, "A").is_empty());
        let ten_million = serde_json::json!({"question": "q".repeat(10_000_000)});
        assert_eq!(
            one("e", ten_million, "A"),
            "question: is 10000000 characters long; a question has at most 4096"
        );
        let run = |k: &str, n: usize| {
            let v = serde_json::json!({"format": "ptp-run", "version": 1, k: "d".repeat(n)});
            parse_run_json(&v.to_string())
                .map(|_| ())
                .map_err(|e| e.iter().map(|p| p.to_string()).collect::<Vec<_>>())
        };
        assert!(run("dataset", 256).is_ok() && run("notes", 65_536).is_ok());
        assert_eq!(
            run("dataset", 257).unwrap_err(),
            ["run.json: dataset: is 257 characters long; a dataset name has at most 256"]
        );
        assert_eq!(
            run("notes", 65_537).unwrap_err(),
            ["run.json: notes: is 65537 characters long; notes have at most 65536"]
        );
    }

    #[test]
    fn relative_path_rules() {
        assert!(check_relative("frontier/0_1.png").is_ok());
        assert!(check_relative("./a.png").is_ok());
        assert!(check_relative("a/../b.png").is_err());
        assert!(check_relative("C:/x.png").is_err());
        assert!(check_relative("").is_err());
    }
}
