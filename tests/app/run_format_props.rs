//! Property tests of the run-format reader (`parse_episode`, `parse_run_json`), the parser that
//! takes a lab's files: arbitrary text and JSON-shaped documents never panic, every refusal
//! names its file and a well-formed JSON path that exists in the document (or whose last
//! segment is a field the reader requires there and the document lacks), a single bad value
//! planted in a valid episode is refused at exactly its path, with no other problem, and
//! episode and frontier ids are admitted exactly by their rules.

use proptest::prelude::*;
use ptp_calib::run_format::{Problem, parse_episode, parse_run_json};
use serde_json::{Value, json};

const FILE: &str = "episodes/e1/episode.json";

/// One segment of a problem's path: a field name or an array index.
type Seg = Result<String, usize>;

/// `steps[3].frontiers[1].logit` → ["steps", 3, "frontiers", 1, "logit"]; `None` for a path
/// that is not well formed (an empty name, as in `steps[0].` or `.x`, or a bad index).
fn segments(path: &str) -> Option<Vec<Seg>> {
    let mut out = Vec::new();
    for part in path.split('.') {
        let (name, rest) = part.split_once('[').unwrap_or((part, ""));
        if name.is_empty() {
            return None;
        }
        out.push(Ok(name.to_string()));
        if !rest.is_empty() {
            for idx in format!("[{rest}").split('[').skip(1) {
                out.push(Err(idx.strip_suffix(']')?.parse().ok()?));
            }
        }
    }
    Some(out)
}

/// The fields the reader requires in the object at `parent` of `file`: a problem may name one
/// of them though the document lacks it ("is required").
fn required_at(parent: &[Seg], file: &str) -> &'static [&'static str] {
    let name = |s: &Seg, n: &str| matches!(s, Ok(k) if k == n);
    match parent {
        [] if file == "run.json" => &["format", "version"],
        [] => &["episode_id", "question", "steps"],
        [s, Err(_)] if name(s, "steps") => &["step", "frontiers"],
        [s, Err(_), f, Err(_)] if name(s, "steps") && name(f, "frontiers") => &["id", "image"],
        [s, Err(_), o] if name(s, "steps") && name(o, "occupancy") => &["resolution_m"],
        _ => &[],
    }
}

/// Whether `path` names a place in `doc`: every segment exists, or all but the last, which is
/// then a field the reader requires in that object (the document lacks it).
fn path_resolves(doc: &Value, path: &str, file: &str) -> bool {
    let Some(segs) = segments(path) else {
        return false;
    };
    let mut here = doc;
    for (i, s) in segs.iter().enumerate() {
        let next = match s {
            Ok(k) => here.get(k),
            Err(n) => here.get(n),
        };
        match next {
            Some(v) => here = v,
            None => {
                return i + 1 == segs.len()
                    && here.is_object()
                    && matches!(s, Ok(k) if required_at(&segs[..i], file).contains(&k.as_str()));
            }
        }
    }
    true
}

/// Mutations checked: the reader naming a missing `steps` at `occupancy` (a field name, but not
/// the missing one), or at `steps.` (an empty segment), fails the JSON-shaped property.
fn check_refusal(
    doc: Option<&Value>,
    problems: &[Problem],
    file: &str,
) -> Result<(), TestCaseError> {
    prop_assert!(!problems.is_empty(), "a refusal lists its problems");
    for p in problems {
        prop_assert_eq!(&p.file, file);
        prop_assert!(!p.message.is_empty());
        match doc {
            // Not a JSON object: the problem is the file itself.
            None => prop_assert_eq!(&p.path, ""),
            Some(d) => {
                if d.is_object() {
                    prop_assert!(!p.path.is_empty(), "problem without a path: {}", p);
                }
                prop_assert!(
                    path_resolves(d, &p.path, file),
                    "path {:?} not in the document: {}",
                    p.path,
                    p
                );
            }
        }
    }
    Ok(())
}

fn json_value() -> impl Strategy<Value = Value> {
    let leaf = prop_oneof![
        Just(Value::Null),
        any::<bool>().prop_map(Value::from),
        (-1e6f64..1e6).prop_map(Value::from),
        prop::sample::select(vec![0.0, 1.0, -1.0, 1e308, 0.5, 2.0, 3.0]).prop_map(Value::from),
        (0u64..4).prop_map(Value::from),
        "[A-C.#?a-z/]{0,6}".prop_map(Value::from),
        Just(Value::from("e1")),
        Just(Value::from("a.png")),
    ];
    leaf.prop_recursive(4, 40, 5, |inner| {
        prop_oneof![
            prop::collection::vec(inner.clone(), 0..4).prop_map(Value::from),
            prop::collection::btree_map(
                prop::sample::select(vec![
                    "episode_id",
                    "question",
                    "steps",
                    "step",
                    "frontiers",
                    "id",
                    "image",
                    "logit",
                    "confidence",
                    "score",
                    "distance_m",
                    "cell",
                    "agent",
                    "trajectory",
                    "occupancy",
                    "rows",
                    "resolution_m",
                    "map_image",
                    "category",
                    "answer",
                    "scene_id",
                    "key",
                    "chosen",
                    "format",
                    "version",
                    "source",
                ])
                .prop_map(String::from),
                inner,
                0..7
            )
            .prop_map(|m| Value::Object(m.into_iter().collect())),
        ]
    })
}

/// A valid episode with `steps` steps of `k` frontiers each.
fn valid_episode(steps: usize, k: usize) -> Value {
    let steps: Vec<Value> = (0..steps)
        .map(|t| {
            let frontiers: Vec<Value> = (0..k)
                .map(|i| {
                    json!({"id": ((b'A' + i as u8) as char).to_string(),
                           "image": format!("f/{t}_{i}.png"), "logit": i as f64 * 0.5})
                })
                .collect();
            json!({"step": t, "frontiers": frontiers})
        })
        .collect();
    json!({"episode_id": "e1", "question": "Where is the sink?", "steps": steps})
}

/// One bad value and the path at which it must be refused.
fn planted() -> impl Strategy<Value = (Value, String)> {
    (1usize..4, 1usize..5)
        .prop_flat_map(|(n, k)| (Just(n), Just(k), 0..n, 0..k, 0usize..9))
        .prop_map(|(n, k, t, i, what)| {
            let mut doc = valid_episode(n, k);
            let f = &mut doc["steps"][t]["frontiers"][i];
            let field = match what {
                0 => {
                    f["logit"] = json!("high");
                    "logit"
                }
                1 => {
                    f.as_object_mut().unwrap().remove("logit");
                    f["confidence"] = json!(1.5);
                    "confidence"
                }
                2 => {
                    f["distance_m"] = json!(-1.0);
                    "distance_m"
                }
                3 => {
                    f["image"] = json!("../outside.png");
                    "image"
                }
                4 => {
                    f["image"] = json!(7);
                    "image"
                }
                5 => {
                    f["cell"] = json!([1]);
                    "cell"
                }
                6 => {
                    f["id"] = json!("");
                    "id"
                }
                7 => {
                    f["score"] = json!(2.0);
                    "score"
                }
                _ => {
                    doc["steps"][t]["step"] = json!(-3);
                    return (doc, format!("steps[{t}].step"));
                }
            };
            (doc, format!("steps[{t}].frontiers[{i}].{field}"))
        })
}

/// Strings of the characters the id rules are about: letters, digits, `.`, `/`, `\`, spaces of
/// several kinds, control and direction-changing characters, a non-ASCII letter.
fn id_like(max: usize) -> impl Strategy<Value = String> {
    let pool: Vec<char> = vec![
        'A', 'b', 'Z', '7', '-', '_', '.', '/', '\\', ' ', '\t', '\u{a0}', '\u{0}', '\u{7}',
        '\u{202e}', '\u{2066}', '\u{200f}', 'é', '字',
    ];
    prop::collection::vec(prop::sample::select(pool), 0..=max)
        .prop_map(|cs| cs.into_iter().collect())
}

fn direction_changing(c: char) -> bool {
    matches!(c, '\u{200E}' | '\u{200F}' | '\u{202A}'..='\u{202E}' | '\u{2066}'..='\u{2069}')
}

/// The frontier id rule, written out independently of the reader.
fn frontier_id_ok(s: &str) -> bool {
    (1..=16).contains(&s.chars().count())
        && !s.chars().any(|c| {
            c.is_whitespace() || c.is_control() || direction_changing(c) || c == '/' || c == '\\'
        })
}

/// The episode id rule, written out independently of the reader.
fn episode_id_ok(s: &str) -> bool {
    (1..=128).contains(&s.chars().count())
        && s.trim() == s
        && s != "."
        && s != ".."
        && !s
            .chars()
            .any(|c| c.is_control() || direction_changing(c) || c == '/' || c == '\\')
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 2000, ..ProptestConfig::default() })]

    /// Any frontier id is accepted exactly when the rule admits it, and otherwise refused with
    /// one problem, at the id.
    #[test]
    fn frontier_ids_are_bounded_at_their_path(id in id_like(20)) {
        let mut doc = valid_episode(1, 1);
        doc["steps"][0]["frontiers"][0]["id"] = json!(id);
        match parse_episode("e1", &doc.to_string()) {
            Ok(e) => {
                prop_assert!(frontier_id_ok(&id), "{:?} accepted", id);
                prop_assert_eq!(&e.steps[0].frontiers[0].id, &id);
            }
            Err(problems) => {
                prop_assert!(!frontier_id_ok(&id), "{:?} refused: {:?}", id, problems);
                prop_assert_eq!(problems.len(), 1, "{:?}", problems);
                prop_assert_eq!(&problems[0].path, "steps[0].frontiers[0].id");
            }
        }
    }

    /// Any episode id (its folder named alike) is accepted exactly when the rule admits it, and
    /// otherwise refused with one problem, at `episode_id`.
    #[test]
    fn episode_ids_are_bounded_at_their_path(id in id_like(130)) {
        let mut doc = valid_episode(1, 1);
        doc["episode_id"] = json!(id);
        match parse_episode(&id, &doc.to_string()) {
            Ok(e) => {
                prop_assert!(episode_id_ok(&id), "{:?} accepted", id);
                prop_assert_eq!(&e.episode_id, &id);
            }
            Err(problems) => {
                prop_assert!(!episode_id_ok(&id), "{:?} refused: {:?}", id, problems);
                prop_assert_eq!(problems.len(), 1, "{:?}", problems);
                prop_assert_eq!(&problems[0].path, "episode_id");
            }
        }
    }

    #[test]
    fn arbitrary_text_never_panics_and_names_the_file(s in "\\PC{0,300}") {
        if let Err(problems) = parse_episode("e1", &s) {
            let doc: Option<Value> = serde_json::from_str(&s).ok();
            check_refusal(doc.as_ref().filter(|d| d.is_object()), &problems, FILE)?;
        }
        if let Err(problems) = parse_run_json(&s) {
            let doc: Option<Value> = serde_json::from_str(&s).ok();
            check_refusal(doc.as_ref().filter(|d| d.is_object()), &problems, "run.json")?;
        }
    }

    #[test]
    fn json_shaped_documents_never_panic_and_refusals_name_real_paths(v in json_value()) {
        let text = v.to_string();
        if let Err(problems) = parse_episode("e1", &text) {
            check_refusal(Some(&v).filter(|d| d.is_object()), &problems, FILE)?;
        }
        if let Err(problems) = parse_run_json(&text) {
            check_refusal(Some(&v).filter(|d| d.is_object()), &problems, "run.json")?;
        }
    }

    /// One bad value planted in a valid episode is refused at its path and nowhere else.
    /// Mutation checked: the reader adding a second, spurious problem beside a type error (at
    /// `question`) fails it.
    #[test]
    fn a_planted_bad_value_is_refused_at_its_path((doc, path) in planted()) {
        let problems = parse_episode("e1", &doc.to_string()).expect_err("planted value refused");
        check_refusal(Some(&doc), &problems, FILE)?;
        prop_assert!(
            problems.iter().all(|p| p.path == path),
            "expected problems at {} only, got {:?}", path,
            problems.iter().map(|p| p.to_string()).collect::<Vec<_>>()
        );
    }
}

#[test]
fn paths_are_read_strictly() {
    let doc = json!({"episode_id": "e1", "steps": [{"step": 0, "frontiers": [{"id": "A"}]}]});
    for ok in [
        "question",
        "steps",
        "steps[0].step",
        "steps[0].frontiers[0].image",
        "steps[0].frontiers[0].id",
    ] {
        assert!(path_resolves(&doc, ok, FILE), "{ok}");
    }
    for bad in [
        "",
        ".",
        "occupancy",
        "steps[0].",
        "steps[0].occupancy",
        "steps[1]",
        "steps[0].frontiers[0].logit",
        "steps[x]",
        "format",
    ] {
        assert!(!path_resolves(&doc, bad, FILE), "{bad:?}");
    }
    assert!(path_resolves(&json!({}), "version", "run.json"));
}

#[test]
fn the_valid_episode_is_valid() {
    for (n, k) in [(1, 1), (3, 4)] {
        parse_episode("e1", &valid_episode(n, k).to_string()).expect("valid");
    }
}
