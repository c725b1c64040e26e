//! Reading a run folder: `run.json` and every `episodes/<id>/episode.json`, validated by
//! [`crate::run_format`], every problem of every file collected.

use super::budget::Budget;
use super::decode::read_bounded;
use super::files::resolve_path;
use crate::run_format::limits::{MAX_EPISODE_JSON_BYTES, MAX_RUN_JSON_BYTES};
use crate::run_format::{self, Episode, Problem, RunMeta};
use crate::store::import::RunRow;
use anyhow::Context;
use rayon::prelude::*;
use std::path::Path;

/// Parsing holds the text and its JSON value: estimated at this many times the file's size.
const PARSE_MEMORY_FACTOR: u64 = 8;

/// The bytes of a JSON file of the run, as image links are treated: the file (or the link it
/// is) must lie inside the run folder, and be at most `max` bytes. Errors complete a sentence
/// whose subject is the file.
pub(super) fn read_json_file(
    root: &Path,
    dir: &Path,
    name: &str,
    max: u64,
    what: &str,
) -> Result<Vec<u8>, String> {
    let path = resolve_path(root, dir, name).map_err(|e| match e.as_str() {
        "does not exist" => "is missing".to_string(),
        _ => e,
    })?;
    read_bounded(&path, max, what)
}

/// What the folder holds, as far as it could be read.
pub(super) struct Folder {
    /// The `runs` row (its name is the folder name).
    pub(super) run: RunRow,
    /// The episodes that passed validation, by folder name.
    pub(super) episodes: Vec<Episode>,
}

/// Reads `root` (canonical); problems go to `problems`.
pub(super) fn read(
    root: &Path,
    budget: &Budget,
    problems: &mut Vec<Problem>,
) -> anyhow::Result<Folder> {
    let name = root
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "run".into());
    let (meta, run_json_sha256) = read_run_json(root, problems);
    let folders = episode_folders(root, problems)?;
    let parsed: Vec<Result<Episode, Vec<Problem>>> = folders
        .par_iter()
        .map(|f| read_episode(root, f, budget))
        .collect();
    let mut episodes = Vec::new();
    for r in parsed {
        match r {
            Ok(e) => episodes.push(e),
            Err(p) => problems.extend(p),
        }
    }
    Ok(Folder {
        run: RunRow {
            name,
            source: meta.source,
            dataset: meta.dataset,
            notes: meta.notes,
            run_json_sha256,
        },
        episodes,
    })
}

/// `run.json`'s meaning and the hash of its bytes (empty when it cannot be read).
pub(super) fn read_run_json(root: &Path, problems: &mut Vec<Problem>) -> (RunMeta, String) {
    match read_json_file(root, root, "run.json", MAX_RUN_JSON_BYTES, "a run.json") {
        Ok(bytes) => {
            let sha = super::sha256_hex(&bytes);
            match std::str::from_utf8(&bytes) {
                Ok(text) => match run_format::parse_run_json(text) {
                    Ok(m) => (m, sha),
                    Err(p) => {
                        problems.extend(p);
                        (RunMeta::default(), sha)
                    }
                },
                Err(_) => {
                    problems.push(Problem::at("run.json", "", "is not UTF-8 text"));
                    (RunMeta::default(), sha)
                }
            }
        }
        Err(e) if e == "is missing" => {
            problems.push(Problem::at(
                "run.json",
                "",
                "is missing; a run folder holds run.json and episodes/<episode_id>/episode.json",
            ));
            (RunMeta::default(), String::new())
        }
        Err(e) => {
            problems.push(Problem::at("run.json", "", e));
            (RunMeta::default(), String::new())
        }
    }
}

/// The episode folders, sorted by name for a deterministic order.
pub(super) fn episode_folders(
    root: &Path,
    problems: &mut Vec<Problem>,
) -> anyhow::Result<Vec<String>> {
    let mut folders: Vec<String> = Vec::new();
    match std::fs::read_dir(root.join("episodes")) {
        Ok(rd) => {
            for entry in rd {
                let entry = entry.context("cannot list episodes/")?;
                let name = entry.file_name();
                let Some(name) = name.to_str() else {
                    problems.push(Problem::at(
                        format!("episodes/{}", name.to_string_lossy()),
                        "",
                        "folder name is not UTF-8",
                    ));
                    continue;
                };
                if name.starts_with('.') || !entry.path().is_dir() {
                    continue;
                }
                let inside = std::fs::canonicalize(entry.path())
                    .map(|c| c.starts_with(root))
                    .unwrap_or(false);
                if !inside {
                    problems.push(Problem::at(
                        format!("episodes/{name}"),
                        "",
                        "leads outside the run folder through a link",
                    ));
                    continue;
                }
                folders.push(name.to_string());
            }
        }
        Err(_) => problems.push(Problem::at(
            "episodes/",
            "",
            "is missing; a run folder holds run.json and episodes/<episode_id>/episode.json",
        )),
    }
    folders.sort();
    if folders.is_empty() && root.join("episodes").is_dir() {
        problems.push(Problem::at("episodes/", "", "holds no episode folder"));
    }
    Ok(folders)
}

pub(super) fn read_episode(
    root: &Path,
    folder: &str,
    budget: &Budget,
) -> Result<Episode, Vec<Problem>> {
    let file = format!("episodes/{folder}/episode.json");
    let dir = root.join("episodes").join(folder);
    let size = std::fs::metadata(dir.join("episode.json")).map_or(0, |m| m.len());
    let _lease = budget.take(size.min(MAX_EPISODE_JSON_BYTES) * PARSE_MEMORY_FACTOR);
    let bytes = read_json_file(
        root,
        &dir,
        "episode.json",
        MAX_EPISODE_JSON_BYTES,
        "an episode.json",
    )
    .map_err(|e| vec![Problem::at(file.clone(), "", e)])?;
    let text = std::str::from_utf8(&bytes)
        .map_err(|_| vec![Problem::at(file.clone(), "", "is not UTF-8 text")])?;
    run_format::parse_episode(folder, text)
}
