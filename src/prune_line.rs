//! The JSON contract of one pruning step (docs: prune), shared by `ptp-calib prune` (JSON
//! Lines on stdin/stdout) and `POST /api/prune`.

use crate::calib::ecdf::Ecdf;
use crate::calib::grid::{DistanceField, Grid};
use crate::calib::holm::{Alpha, OnEmpty};
use crate::calib::prune::{StepOutcome, prune_step_into};
use crate::calib::score::Signal;
use serde::{Deserialize, Serialize};
use serde_json::value::RawValue;
use std::borrow::Cow;
use std::collections::HashSet;
use std::fmt;
use std::path::Path;

/// The most frontiers one step may hold: a VLM is shown a handful, and the bound keeps the
/// work of one line or request small whatever a client sends (the run format's bound too).
pub use crate::run_format::limits::MAX_FRONTIERS;

/// The deepest nesting of arrays and objects a step may have. A step itself needs three levels
/// (step → frontiers → frontier); the rest is room for the echoed `step` value.
pub const MAX_DEPTH: usize = 64;

/// One input step, borrowing from the JSON text it was parsed from.
#[derive(Debug, Deserialize)]
pub struct StepIn<'a> {
    /// Any JSON value, echoed verbatim in the answer (null when absent).
    #[serde(default, borrow)]
    pub step: Option<&'a RawValue>,
    /// The frontiers, in the agent's order (at most [`MAX_FRONTIERS`]).
    #[serde(borrow, deserialize_with = "bounded_frontiers")]
    pub frontiers: Vec<FrontierIn<'a>>,
    /// Occupancy grid, needed when a frontier gives a `cell` instead of `distance_m`.
    #[serde(default)]
    pub occupancy: Option<OccupancyIn>,
    /// The agent's cell `[row, col]`, needed with `occupancy`.
    #[serde(default)]
    pub agent: Option<[i64; 2]>,
}

/// Deserialises the frontiers, refusing the array as soon as it holds more than
/// [`MAX_FRONTIERS`] (before the rest of it is read into memory).
fn bounded_frontiers<'de: 'a, 'a, D>(de: D) -> Result<Vec<FrontierIn<'a>>, D::Error>
where
    D: serde::Deserializer<'de>,
{
    struct Bounded<'a>(std::marker::PhantomData<&'a ()>);
    impl<'de: 'a, 'a> serde::de::Visitor<'de> for Bounded<'a> {
        type Value = Vec<FrontierIn<'a>>;
        fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
            write!(f, "an array of at most {MAX_FRONTIERS} frontiers")
        }
        fn visit_seq<A: serde::de::SeqAccess<'de>>(
            self,
            mut seq: A,
        ) -> Result<Self::Value, A::Error> {
            let mut out = Vec::with_capacity(seq.size_hint().unwrap_or(0).min(MAX_FRONTIERS));
            while let Some(f) = seq.next_element()? {
                if out.len() == MAX_FRONTIERS {
                    return Err(serde::de::Error::custom(format!(
                        "more than {MAX_FRONTIERS} frontiers in one step (the limit)"
                    )));
                }
                out.push(f);
            }
            Ok(out)
        }
    }
    de.deserialize_seq(Bounded(std::marker::PhantomData))
}

/// One input frontier.
#[derive(Debug, Deserialize)]
pub struct FrontierIn<'a> {
    /// The frontier's letter.
    #[serde(borrow)]
    pub id: Cow<'a, str>,
    /// Next-token logit (exactly one of logit / confidence).
    #[serde(default)]
    pub logit: Option<f64>,
    /// Confidence in (0, 1].
    #[serde(default)]
    pub confidence: Option<f64>,
    /// Geodesic distance in metres, used as given.
    #[serde(default)]
    pub distance_m: Option<f64>,
    /// Cell `[row, col]` on the occupancy grid.
    #[serde(default)]
    pub cell: Option<[i64; 2]>,
}

/// An occupancy grid in either form of the run folder format.
#[derive(Debug, Deserialize)]
pub struct OccupancyIn {
    /// Text rows: `.` free, `#` occupied, `?` unknown.
    #[serde(default)]
    pub rows: Option<Vec<String>>,
    /// Path of an 8-bit grey PNG.
    #[serde(default)]
    pub image: Option<String>,
    /// Metres per cell.
    pub resolution_m: f64,
}

/// One answer line, arrays in the input's frontier order.
#[derive(Debug, Serialize)]
pub struct StepOut<'a> {
    /// The input's `step`, echoed.
    pub step: &'a RawValue,
    /// Softmax of logits, or the given confidences.
    pub confidences: &'a [f64],
    /// Step scores.
    pub scores: &'a [f64],
    /// p-values against the bad pool.
    pub p_values: &'a [f64],
    /// Distances in metres, null when unreachable.
    pub distances: &'a [Option<f64>],
    /// Kept frontier ids.
    pub kept: Vec<&'a str>,
    /// Pruned frontier ids.
    pub pruned: Vec<&'a str>,
    /// The chosen frontier id, null when no kept frontier is reachable.
    pub chosen: Option<&'a str>,
    /// Whether the empty-set policy decided what is kept.
    pub fallback: bool,
}

/// A malformed step: the JSON path of the field and what is wrong with it.
#[derive(Debug, Clone, PartialEq)]
pub struct FieldError {
    /// JSON path such as `frontiers[1].logit`, or empty for the whole line.
    pub field: String,
    /// What is wrong.
    pub message: String,
}

impl FieldError {
    fn new(field: impl Into<String>, message: impl Into<String>) -> Self {
        FieldError {
            field: field.into(),
            message: message.into(),
        }
    }
}

impl fmt::Display for FieldError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if self.field.is_empty() {
            write!(f, "{}", self.message)
        } else {
            write!(f, "{}: {}", self.field, self.message)
        }
    }
}

impl std::error::Error for FieldError {}

fn null_raw() -> &'static RawValue {
    static NULL: std::sync::OnceLock<Box<RawValue>> = std::sync::OnceLock::new();
    NULL.get_or_init(|| RawValue::from_string("null".to_string()).expect("valid JSON"))
}

/// Refuses JSON text nested deeper than [`MAX_DEPTH`], naming the top-level field it is in.
///
/// serde skips and borrows raw values without a depth limit, and re-parsing an echoed value of
/// 128+ levels (to build a JSON answer) fails; bounding the input keeps every later step safe.
fn check_depth(json: &str) -> Result<(), FieldError> {
    let bytes = json.as_bytes();
    // Fast path: fewer opening brackets than the limit cannot nest deeper than it.
    if memchr::memchr2_iter(b'[', b'{', bytes).count() <= MAX_DEPTH {
        return Ok(());
    }
    let (mut depth, mut in_string, mut escaped) = (0usize, false, false);
    // The last string seen at depth 1 (a key once a ':' follows it) and the current key.
    let (mut string_start, mut last_string, mut key) = (0usize, (0usize, 0usize), None);
    for (i, &b) in bytes.iter().enumerate() {
        if in_string {
            if escaped {
                escaped = false;
            } else if b == b'\\' {
                escaped = true;
            } else if b == b'"' {
                in_string = false;
                if depth == 1 {
                    last_string = (string_start, i);
                }
            }
            continue;
        }
        match b {
            b'"' => {
                in_string = true;
                string_start = i + 1;
            }
            b':' if depth == 1 => key = Some(last_string),
            b'[' | b'{' => {
                depth += 1;
                if depth > MAX_DEPTH {
                    let field = key.map(|(a, z)| json[a..z].to_string()).unwrap_or_default();
                    return Err(FieldError::new(
                        field,
                        format!(
                            "nested deeper than {MAX_DEPTH} levels of arrays and objects (the limit)"
                        ),
                    ));
                }
            }
            b']' | b'}' => depth = depth.saturating_sub(1),
            _ => {}
        }
    }
    Ok(())
}

/// Parses one step from JSON text, naming the field on failure.
pub fn parse_step(json: &str) -> Result<StepIn<'_>, FieldError> {
    check_depth(json)?;
    // Fast path without path tracking; on failure parse again to name the field.
    if let Ok(step) = serde_json::from_str(json) {
        return Ok(step);
    }
    let de = &mut serde_json::Deserializer::from_str(json);
    serde_path_to_error::deserialize(de).map_err(|e| {
        let path = e.path().to_string();
        let inner = e.into_inner();
        let field = if path == "." { String::new() } else { path };
        let message = if inner.is_syntax() || inner.is_eof() {
            format!("invalid JSON: {inner}")
        } else {
            inner.to_string()
        };
        FieldError::new(field, message)
    })
}

/// Where occupancy PNG paths may be read from.
#[derive(Debug, Clone, Copy)]
pub enum ImageAccess<'a> {
    /// Relative paths resolve against this folder (the CLI uses the working directory).
    Files(&'a Path),
    /// Refused: the HTTP endpoint never reads server files named by a client.
    Refused,
}

/// Reusable buffers for a stream of steps.
#[derive(Debug, Default)]
pub struct Scratch {
    values: Vec<f64>,
    distances: Vec<Option<f64>>,
    outcome: StepOutcome,
}

/// Validates a parsed step, prunes it, and hands the answer to `emit`.
pub fn answer<R>(
    ecdf: &Ecdf,
    alpha: Alpha,
    on_empty: OnEmpty,
    step: &StepIn<'_>,
    images: ImageAccess<'_>,
    scratch: &mut Scratch,
    emit: impl FnOnce(&StepOut<'_>) -> R,
) -> Result<R, FieldError> {
    if step.frontiers.is_empty() {
        return Err(FieldError::new("frontiers", "needs at least one frontier"));
    }
    let mut uses_logits = None;
    scratch.values.clear();
    let mut needs_grid = None;
    if let Some(i) = first_duplicate(&step.frontiers) {
        return Err(FieldError::new(
            format!("frontiers[{i}].id"),
            format!("duplicate id {:?}", step.frontiers[i].id),
        ));
    }
    for (i, f) in step.frontiers.iter().enumerate() {
        let (is_logit, v) = match (f.logit, f.confidence) {
            (Some(z), None) => (true, z),
            (None, Some(c)) => (false, c),
            _ => {
                return Err(FieldError::new(
                    format!("frontiers[{i}]"),
                    "needs exactly one of logit, confidence",
                ));
            }
        };
        match uses_logits {
            None => uses_logits = Some(is_logit),
            Some(u) if u != is_logit => {
                return Err(FieldError::new(
                    format!("frontiers[{i}]"),
                    "mixes logit and confidence within one step; use one kind for every frontier",
                ));
            }
            _ => {}
        }
        if is_logit && !v.is_finite() {
            return Err(FieldError::new(
                format!("frontiers[{i}].logit"),
                "must be a finite number",
            ));
        }
        let in_unit = v > 0.0 && v <= 1.0;
        if !is_logit && !in_unit {
            return Err(FieldError::new(
                format!("frontiers[{i}].confidence"),
                format!("must be in (0, 1], got {v}"),
            ));
        }
        scratch.values.push(v);
        match (f.distance_m, f.cell) {
            (Some(d), _) => {
                if !(d.is_finite() && d >= 0.0) {
                    return Err(FieldError::new(
                        format!("frontiers[{i}].distance_m"),
                        format!("must be ≥ 0, got {d}"),
                    ));
                }
            }
            (None, Some(_)) => needs_grid = needs_grid.or(Some(i)),
            (None, None) => {
                return Err(FieldError::new(
                    format!("frontiers[{i}]"),
                    "needs distance_m or cell",
                ));
            }
        }
    }
    let field = match needs_grid {
        Some(i) => Some(distance_field(step, i, images)?),
        None => None,
    };
    scratch.distances.clear();
    for (i, f) in step.frontiers.iter().enumerate() {
        let d = match (f.distance_m, f.cell, &field) {
            (Some(d), _, _) => Some(d),
            (None, Some([r, c]), Some((grid, field))) => {
                if !grid.contains(r, c) {
                    return Err(FieldError::new(
                        format!("frontiers[{i}].cell"),
                        format!(
                            "[{r}, {c}] is outside the {}×{} grid",
                            grid.rows(),
                            grid.cols()
                        ),
                    ));
                }
                field.frontier_distance_m_signed(r, c)
            }
            _ => unreachable!("validated above"),
        };
        scratch.distances.push(d);
    }
    let signal = if uses_logits == Some(true) {
        Signal::Logits(&scratch.values)
    } else {
        Signal::Confidences(&scratch.values)
    };
    prune_step_into(
        ecdf,
        signal,
        &scratch.distances,
        alpha,
        on_empty,
        &mut scratch.outcome,
    )
    .map_err(|e| FieldError::new("frontiers", e.to_string()))?;
    let o = &scratch.outcome;
    let ids = |want: bool| -> Vec<&str> {
        step.frontiers
            .iter()
            .zip(&o.kept)
            .filter(|(_, k)| **k == want)
            .map(|(f, _)| f.id.as_ref())
            .collect()
    };
    let out = StepOut {
        step: match step.step {
            Some(raw) => raw,
            None => null_raw(),
        },
        confidences: &o.confidences,
        scores: &o.scores,
        p_values: &o.p_values,
        distances: &scratch.distances,
        kept: ids(true),
        pruned: ids(false),
        chosen: o.chosen.map(|i| step.frontiers[i].id.as_ref()),
        fallback: o.fallback,
    };
    Ok(emit(&out))
}

/// The index of the first frontier whose id an earlier one has: O(K) with a hash set (a few
/// pairwise comparisons for the usual handful, where hashing costs more than it saves).
fn first_duplicate(frontiers: &[FrontierIn<'_>]) -> Option<usize> {
    if frontiers.len() <= 8 {
        return (1..frontiers.len())
            .find(|&i| frontiers[..i].iter().any(|g| g.id == frontiers[i].id));
    }
    let mut seen = HashSet::with_capacity(frontiers.len());
    frontiers.iter().position(|f| !seen.insert(f.id.as_ref()))
}

fn distance_field(
    step: &StepIn,
    first: usize,
    images: ImageAccess<'_>,
) -> Result<(Grid, DistanceField), FieldError> {
    let Some(occ) = &step.occupancy else {
        return Err(FieldError::new(
            "occupancy",
            format!("needed because frontiers[{first}] gives a cell, not distance_m"),
        ));
    };
    let Some([ar, ac]) = step.agent else {
        return Err(FieldError::new(
            "agent",
            format!("needed because frontiers[{first}] gives a cell, not distance_m"),
        ));
    };
    let grid = match (&occ.rows, &occ.image) {
        (Some(rows), None) => Grid::from_rows(rows, occ.resolution_m).map_err(|e| match e {
            crate::calib::grid::GridError::BadResolution(_) => FieldError::new(
                "occupancy.resolution_m",
                e.to_string().replace("resolution_m: ", ""),
            ),
            _ => FieldError::new("occupancy", e.to_string()),
        })?,
        (None, Some(path)) => {
            let ImageAccess::Files(base) = images else {
                return Err(FieldError::new(
                    "occupancy.image",
                    "not accepted here; send the grid as rows",
                ));
            };
            let full = base.join(path);
            let bytes = std::fs::read(&full).map_err(|e| {
                FieldError::new(
                    "occupancy.image",
                    format!("cannot read {}: {e}", full.display()),
                )
            })?;
            crate::images::grid_from_png(&bytes, occ.resolution_m).map_err(|e| {
                FieldError::new("occupancy.image", format!("{}: {e}", full.display()))
            })?
        }
        _ => {
            return Err(FieldError::new(
                "occupancy",
                "needs exactly one of rows, image",
            ));
        }
    };
    if !grid.contains(ar, ac) {
        return Err(FieldError::new(
            "agent",
            format!(
                "[{ar}, {ac}] is outside the {}×{} grid",
                grid.rows(),
                grid.cols()
            ),
        ));
    }
    let field = grid
        .geodesic_from((ar as usize, ac as usize))
        .expect("agent checked inside");
    Ok((grid, field))
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn run(json: &str) -> Result<String, FieldError> {
        let ecdf = Ecdf::from_scores(vec![0.1, 0.5, 0.9]).unwrap();
        let step = parse_step(json)?;
        answer(
            &ecdf,
            Alpha::new(0.5).unwrap(),
            OnEmpty::KeepAll,
            &step,
            ImageAccess::Refused,
            &mut Scratch::default(),
            |o| serde_json::to_string(o).unwrap(),
        )
    }

    fn json_value() -> impl Strategy<Value = serde_json::Value> {
        let leaf = prop_oneof![
            Just(serde_json::Value::Null),
            any::<bool>().prop_map(serde_json::Value::from),
            (-1e6f64..1e6).prop_map(serde_json::Value::from),
            prop::sample::select(vec![0.0, 1.0, -1.0, 1e308, 0.5, 2.0])
                .prop_map(serde_json::Value::from),
            "[A-C.#?]{0,4}".prop_map(serde_json::Value::from),
        ];
        leaf.prop_recursive(3, 24, 4, |inner| {
            prop_oneof![
                prop::collection::vec(inner.clone(), 0..4).prop_map(serde_json::Value::from),
                prop::collection::btree_map(
                    prop::sample::select(vec![
                        "id",
                        "logit",
                        "confidence",
                        "distance_m",
                        "cell",
                        "frontiers",
                        "occupancy",
                        "rows",
                        "resolution_m",
                        "agent",
                        "image",
                        "step",
                    ])
                    .prop_map(String::from),
                    inner,
                    0..6
                )
                .prop_map(|m| serde_json::Value::Object(m.into_iter().collect())),
            ]
        })
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 2000, ..ProptestConfig::default() })]

        #[test]
        fn arbitrary_text_never_panics(s in "\\PC{0,200}") {
            let _ = run(&s);
        }

        #[test]
        fn arbitrary_json_never_panics_and_refusals_name_a_field(v in json_value()) {
            match run(&v.to_string()) {
                Ok(out) => prop_assert!(out.starts_with('{'), "answer is an object: {}", out),
                Err(e) => {
                    prop_assert!(!e.message.is_empty());
                    // The field named is where the input is: every step of its path but the
                    // last (which may be the missing one) exists in the value sent.
                    let path = segments(&e.field);
                    let parent = &path[..path.len().saturating_sub(1)];
                    prop_assert!(
                        resolve(&v, parent).is_some(),
                        "{:?} names {:?}, which is not in {}", e.message, e.field, v
                    );
                }
            }
        }

        /// A valid step with one field of one frontier broken: the refusal names exactly that
        /// field (not just a non-empty message).
        #[test]
        fn a_broken_field_is_named_exactly(
            k in 1usize..8,
            at in 0usize..8,
            kind in 0usize..CORRUPTIONS.len(),
        ) {
            let i = at % k;
            let (what, expect) = CORRUPTIONS[kind];
            let mut frontiers: Vec<serde_json::Value> = (0..k)
                .map(|j| serde_json::json!({"id": format!("F{j}"), "logit": j as f64, "distance_m": 1.0 + j as f64}))
                .collect();
            let f = frontiers[i].as_object_mut().unwrap();
            match what {
                "logit is text" => { f.insert("logit".into(), "x".into()); }
                "logit is a list" => { f.insert("logit".into(), serde_json::json!([1])); }
                "distance_m negative" => { f.insert("distance_m".into(), (-1.5).into()); }
                "distance_m is text" => { f.insert("distance_m".into(), "far".into()); }
                "id is a number" => { f.insert("id".into(), 7.into()); }
                "cell is text" => { f.remove("distance_m"); f.insert("cell".into(), "x".into()); }
                "no score" => { f.remove("logit"); }
                "logit and confidence" => { f.insert("confidence".into(), 0.5.into()); }
                "no distance" => { f.remove("distance_m"); }
                other => unreachable!("{other}"),
            }
            let line = serde_json::json!({"step": 1, "frontiers": frontiers}).to_string();
            let e = run(&line).unwrap_err();
            prop_assert_eq!(e.field, expect.replace("{i}", &i.to_string()), "{}: {}", what, e.message);
        }
    }

    /// Corruptions of frontier `i` and the field their refusal must name.
    const CORRUPTIONS: [(&str, &str); 9] = [
        ("logit is text", "frontiers[{i}].logit"),
        ("logit is a list", "frontiers[{i}].logit"),
        ("distance_m negative", "frontiers[{i}].distance_m"),
        ("distance_m is text", "frontiers[{i}].distance_m"),
        ("id is a number", "frontiers[{i}].id"),
        ("cell is text", "frontiers[{i}].cell"),
        ("no score", "frontiers[{i}]"),
        ("logit and confidence", "frontiers[{i}]"),
        ("no distance", "frontiers[{i}]"),
    ];

    /// `frontiers[1].logit` → `["frontiers", "[1]", "logit"]`; empty for the whole line.
    fn segments(path: &str) -> Vec<String> {
        let mut out = Vec::new();
        for part in path.split('.').filter(|p| !p.is_empty()) {
            let (name, rest) = part.split_at(part.find('[').unwrap_or(part.len()));
            if !name.is_empty() {
                out.push(name.to_string());
            }
            for idx in rest.split_inclusive(']') {
                out.push(idx.to_string());
            }
        }
        out
    }

    /// The value at `path` (segments of [`segments`]) in `v`, if there is one.
    fn resolve<'a>(v: &'a serde_json::Value, path: &[String]) -> Option<&'a serde_json::Value> {
        path.iter()
            .try_fold(v, |v, seg| match seg.strip_prefix('[') {
                Some(i) => v.get(i.trim_end_matches(']').parse::<usize>().ok()?),
                None => v.get(seg.as_str()),
            })
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 2000, ..ProptestConfig::default() })]

        #[test]
        fn well_formed_steps_always_answer(
            z in prop::collection::vec(-50.0f64..50.0, 1..8),
            d in prop::collection::vec(0.0f64..30.0, 8),
        ) {
            let frontiers: Vec<serde_json::Value> = z.iter().enumerate()
                .map(|(i, z)| serde_json::json!({"id": format!("F{i}"), "logit": z, "distance_m": d[i]}))
                .collect();
            let line = serde_json::json!({"step": 1, "frontiers": frontiers}).to_string();
            let out: serde_json::Value = serde_json::from_str(&run(&line).unwrap()).unwrap();
            let kept = out["kept"].as_array().unwrap().len();
            let pruned = out["pruned"].as_array().unwrap().len();
            prop_assert_eq!(kept + pruned, z.len());
            prop_assert!(kept >= 1);
            prop_assert!(!out["chosen"].is_null());
        }
    }
}
