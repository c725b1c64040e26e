//! "Same content": what a re-import compares. An episode's content is its JSON meaning plus the
//! hashes of its images; JSON formatting, key order, image file names and everything computed
//! at import (scores, computed distances, rendered maps) do not enter it.
//!
//! The hash is SHA-256 of the serialisation below, unchanged since the first release: runs
//! imported by any version compare equal when their content is.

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
}

#[derive(Serialize)]
struct FrontierContent<'a> {
    id: &'a str,
    image_sha256: &'a str,
    cell: Option<[usize; 2]>,
    logit: Option<f64>,
    confidence: Option<f64>,
    logged_distance_m: Option<f64>,
}

/// The distance as logged (computed ones are not content).
fn logged_distance(f: &FrontierRecord) -> Option<f64> {
    (f.distance_source == Some(DistanceSource::Logged))
        .then_some(f.distance_m)
        .flatten()
}

/// The content hash of an episode (steps in step order).
pub(super) fn content_sha(ep: &EpisodeRecord) -> String {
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
                    })
                    .collect(),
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
