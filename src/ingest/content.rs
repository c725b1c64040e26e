//! "Same content": what a re-import compares. An episode's content is its JSON meaning plus the
//! hashes of its images; JSON formatting, key order, image file names and everything computed
//! at import (scores, computed distances, rendered maps) do not enter it.
//!
//! The hash is SHA-256 of the serialisation below, unchanged since the first release for an
//! episode without `key` and `chosen` (they are left out when not logged): runs imported by any
//! version compare equal when their content is. An episode imported before `key` and `chosen`
//! were read was hashed without them: [`legacy_sha`] is its hash as it was then.

use crate::store::import::{DistanceSource, EpisodeRecord, FrontierRecord, StepRecord};
use serde::Serialize;
use std::collections::BTreeMap;

#[derive(Serialize)]
struct Content<'a> {
    episode_id: &'a str,
    scene_id: &'a Option<String>,
    question: &'a str,
    answer: &'a Option<String>,
    category: &'a Option<String>,
    steps: Vec<StepContent<'a>>,
}

#[derive(Serialize)]
struct StepContent<'a> {
    step: u32,
    agent: Option<[usize; 2]>,
    trajectory: &'a [[usize; 2]],
    resolution_m: Option<f64>,
    occupancy_sha256: &'a Option<String>,
    logged_map_sha256: &'a Option<String>,
    frontiers: Vec<FrontierContent<'a>>,
    #[serde(skip_serializing_if = "Option::is_none")]
    chosen: Option<&'a Option<String>>,
}

#[derive(Serialize)]
struct FrontierContent<'a> {
    id: &'a str,
    image_sha256: &'a str,
    cell: Option<[usize; 2]>,
    logit: Option<f64>,
    confidence: Option<f64>,
    logged_distance_m: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    key: Option<&'a str>,
}

/// The distance as logged (computed ones are not content).
fn logged_distance(f: &FrontierRecord) -> Option<f64> {
    (f.distance_source == Some(DistanceSource::Logged))
        .then_some(f.distance_m)
        .flatten()
}

/// The content hash of an episode (steps in step order).
pub(super) fn content_sha(ep: &EpisodeRecord) -> String {
    hash(ep, true)
}

/// The content hash the episode had when `key` and `chosen` were not read.
pub(super) fn legacy_sha(ep: &EpisodeRecord) -> String {
    hash(ep, false)
}

fn hash(ep: &EpisodeRecord, identity: bool) -> String {
    let c = Content {
        episode_id: &ep.episode_id,
        scene_id: &ep.scene_id,
        question: &ep.question,
        answer: &ep.answer,
        category: &ep.category,
        steps: ep
            .steps
            .iter()
            .map(|s| StepContent {
                step: s.step,
                agent: s.agent,
                trajectory: &s.trajectory,
                resolution_m: s.resolution_m,
                occupancy_sha256: &s.occupancy_sha256,
                logged_map_sha256: &s.logged_map_sha256,
                frontiers: s
                    .frontiers
                    .iter()
                    .map(|f| FrontierContent {
                        id: &f.letter,
                        image_sha256: &f.image_sha256,
                        cell: f.cell,
                        logit: f.logit,
                        confidence: f.confidence,
                        logged_distance_m: logged_distance(f),
                        key: f.key_json.as_deref().filter(|_| identity),
                    })
                    .collect(),
                chosen: s.chosen.as_ref().filter(|_| identity),
            })
            .collect(),
    };
    super::sha256_hex(&serde_json::to_vec(&c).expect("serialisable"))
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

/// `chosen` as written in the run (`absent` when the step does not say).
fn shown(chosen: &Option<Option<String>>) -> String {
    match chosen {
        None => "absent".into(),
        Some(c) => show(c),
    }
}

/// Human-readable differences between the stored and the new content (at most 12).
pub(super) fn diff(old: &EpisodeRecord, new: &EpisodeRecord) -> Vec<String> {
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
    let olds: BTreeMap<u32, &StepRecord> = old.steps.iter().map(|s| (s.step, s)).collect();
    let news: BTreeMap<u32, &StepRecord> = new.steps.iter().map(|s| (s.step, s)).collect();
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
        field(format!("{p} chosen"), shown(&a.chosen), shown(&b.chosen));
        let ids_a: Vec<&str> = a.frontiers.iter().map(|f| f.letter.as_str()).collect();
        let ids_b: Vec<&str> = b.frontiers.iter().map(|f| f.letter.as_str()).collect();
        if ids_a != ids_b {
            field(format!("{p} frontiers"), show(&ids_a), show(&ids_b));
            continue;
        }
        for (fa, fb) in a.frontiers.iter().zip(&b.frontiers) {
            let q = format!("{p} frontier {}", fa.letter);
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
                show(&logged_distance(fa)),
                show(&logged_distance(fb)),
            );
            field(
                format!("{q} key"),
                fa.key_json.clone().unwrap_or_else(|| "absent".into()),
                fb.key_json.clone().unwrap_or_else(|| "absent".into()),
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

#[cfg(test)]
mod tests {
    use super::*;

    /// The content types of the first release, copied: their serialisation is what episodes
    /// imported then were hashed with.
    #[derive(Serialize)]
    struct NormEpisode {
        episode_id: String,
        scene_id: Option<String>,
        question: String,
        answer: Option<String>,
        category: Option<String>,
        steps: Vec<NormStep>,
    }
    #[derive(Serialize)]
    struct NormStep {
        step: u32,
        agent: Option<[usize; 2]>,
        trajectory: Vec<[usize; 2]>,
        resolution_m: Option<f64>,
        occupancy_sha256: Option<String>,
        logged_map_sha256: Option<String>,
        frontiers: Vec<NormFrontier>,
    }
    #[derive(Serialize)]
    struct NormFrontier {
        id: String,
        image_sha256: String,
        cell: Option<[usize; 2]>,
        logit: Option<f64>,
        confidence: Option<f64>,
        logged_distance_m: Option<f64>,
    }

    fn frontier(letter: &str, logged: Option<f64>, key: Option<&str>) -> FrontierRecord {
        FrontierRecord {
            letter: letter.into(),
            image_sha256: format!("img-{letter}"),
            cell: Some([1, 2]),
            logit: Some(1.5),
            confidence: None,
            score: 0.25,
            distance_m: Some(logged.unwrap_or(9.0)),
            distance_source: Some(if logged.is_some() {
                DistanceSource::Logged
            } else {
                DistanceSource::Computed
            }),
            key_json: key.map(str::to_string),
        }
    }

    fn record(identity: bool) -> EpisodeRecord {
        EpisodeRecord {
            episode_id: "e1".into(),
            scene_id: Some("s".into()),
            question: "Where?".into(),
            answer: None,
            category: Some("c".into()),
            steps: vec![StepRecord {
                step: 3,
                agent: Some([0, 1]),
                trajectory: vec![[0, 0]],
                resolution_m: Some(0.1),
                occupancy_sha256: Some("occ".into()),
                map_sha256: Some("rendered".into()),
                logged_map_sha256: None,
                chosen: identity.then(|| Some("A".to_string())),
                frontiers: vec![
                    frontier("A", Some(2.5), identity.then_some("7")),
                    frontier("B", None, None),
                ],
            }],
        }
    }

    #[test]
    fn the_hash_of_an_episode_without_identity_is_the_first_releases() {
        let old = NormEpisode {
            episode_id: "e1".into(),
            scene_id: Some("s".into()),
            question: "Where?".into(),
            answer: None,
            category: Some("c".into()),
            steps: vec![NormStep {
                step: 3,
                agent: Some([0, 1]),
                trajectory: vec![[0, 0]],
                resolution_m: Some(0.1),
                occupancy_sha256: Some("occ".into()),
                logged_map_sha256: None,
                frontiers: ["A", "B"]
                    .into_iter()
                    .map(|l| NormFrontier {
                        id: l.into(),
                        image_sha256: format!("img-{l}"),
                        cell: Some([1, 2]),
                        logit: Some(1.5),
                        confidence: None,
                        logged_distance_m: (l == "A").then_some(2.5),
                    })
                    .collect(),
            }],
        };
        let old_sha = crate::ingest::sha256_hex(&serde_json::to_vec(&old).unwrap());
        assert_eq!(content_sha(&record(false)), old_sha);
        assert_eq!(legacy_sha(&record(true)), old_sha);
        assert_ne!(content_sha(&record(true)), old_sha);
    }

    #[test]
    fn computed_values_are_not_content() {
        let mut a = record(true);
        a.steps[0].frontiers[1].distance_m = Some(1.0);
        a.steps[0].frontiers[1].score = 1.0;
        a.steps[0].map_sha256 = None;
        assert_eq!(content_sha(&a), content_sha(&record(true)));
        assert!(diff(&record(true), &a).is_empty());
    }
}
