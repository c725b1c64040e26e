//! Reading a run folder: `run.json` and every `episodes/<id>/episode.json`, validated by
//! [`crate::run_format`], every problem of every file collected.

use crate::run_format::{self, Episode, Problem, RunMeta};
use crate::store::import::RunRow;
use anyhow::Context;
use rayon::prelude::*;
use std::path::Path;

/// What the folder holds, as far as it could be read.
pub(super) struct Folder {
    /// The `runs` row (its name is the folder name).
    pub(super) run: RunRow,
    /// The episodes that passed validation, by folder name.
    pub(super) episodes: Vec<Episode>,
}

/// Reads `root` (canonical); problems go to `problems`.
pub(super) fn read(root: &Path, problems: &mut Vec<Problem>) -> anyhow::Result<Folder> {
    let name = root
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "run".into());
    let (meta, run_json_sha256) = read_run_json(root, problems);
    let folders = episode_folders(root, problems)?;
    let parsed: Vec<Result<Episode, Vec<Problem>>> =
        folders.par_iter().map(|f| read_episode(root, f)).collect();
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
fn read_run_json(root: &Path, problems: &mut Vec<Problem>) -> (RunMeta, String) {
    match std::fs::read(root.join("run.json")) {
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
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            problems.push(Problem::at(
                "run.json",
                "",
                "is missing; a run folder holds run.json and episodes/<episode_id>/episode.json",
            ));
            (RunMeta::default(), String::new())
        }
        Err(e) => {
            problems.push(Problem::at("run.json", "", format!("cannot be read: {e}")));
            (RunMeta::default(), String::new())
        }
    }
}

/// The episode folders, sorted by name for a deterministic order.
fn episode_folders(root: &Path, problems: &mut Vec<Problem>) -> anyhow::Result<Vec<String>> {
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

fn read_episode(root: &Path, folder: &str) -> Result<Episode, Vec<Problem>> {
    let file = format!("episodes/{folder}/episode.json");
    let path = root.join("episodes").join(folder).join("episode.json");
    let bytes = std::fs::read(&path).map_err(|e| {
        vec![Problem::at(
            file.clone(),
            "",
            if e.kind() == std::io::ErrorKind::NotFound {
                "is missing".to_string()
            } else {
                format!("cannot be read: {e}")
            },
        )]
    })?;
    let text = std::str::from_utf8(&bytes)
        .map_err(|_| vec![Problem::at(file.clone(), "", "is not UTF-8 text")])?;
    run_format::parse_episode(folder, text)
}
