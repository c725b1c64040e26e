//! The calibration export (docs: export folder): from the labelled steps to the folder the agent
//! uses.
//!
//! `exports/NAME/` holds
//!
//! - `pool.csv` — `episode_id,step,frontier,score,category`, one row per pooled bad frontier;
//! - `ecdf.json` — the ECDF artifact built from exactly those scores, with provenance;
//! - `excluded.csv` — `episode_id,step,frontier,score,category,reason`, the bad frontiers left
//!   out because s = 1 (a per-step argmax, ties included);
//! - `ecdf.svg` — the pool's ECDF as a step plot with its 95 % DKW band, N and the policy in the
//!   title;
//! - with `--by-category`, `ecdf-<slug>.json` for each category with at least one score;
//! - `manifest.json` — every count (including the flagged and the set-aside steps left out) and
//!   the file list.
//!
//! The folder is written under a temporary name and renamed into place ([`AtomicDir`]), so a
//! failed export (empty pool, unwritable or existing folder, a write error) leaves nothing. A
//! process killed mid-export cannot clean up after itself: its `.NAME.partial-PID` folder is
//! removed by [`remove_stale_partials`], which every export and every server start run on the
//! exports folder.
//!
//! [`export`] is the one export path, used by `ptp-calib export` and the admin calibration
//! page alike: the store is read on the async side, then building the files and the atomic write
//! (file syncs, a rename) run on the blocking pool, so a slow disk never stalls a server worker.
//!
//! ## `labels_sha256`: the annotator-labels hash
//!
//! (Written under the documented field name `labels_sha256`; computed by
//! [`annotator_labels_sha256`]. Not the offline evaluation's final-labels hash, which hashes
//! the labels after the merge policy.) The SHA-256 (lowercase hex) of a canonical serialisation of the labels the pool was built
//! from: the labels CSV (docs: labels CSV; header `episode_id,step,frontier,annotator,label`,
//! LF line endings, quoting as the `csv` crate writes it) holding every annotator label of every
//! frontier that has a final label under the policy in a non-flagged step; under `adjudicated`
//! each adjudication of such a frontier adds a row whose annotator is `@adjudication`. Rows are
//! sorted by episode id (bytes), step number, frontier letter (bytes), annotator (bytes). The
//! same labels give the same hash whatever the database's row order or ids; a category's
//! artifact hashes only that category's rows.

use crate::atomic::AtomicDir;
use crate::calib::ecdf::{Ecdf, EcdfArtifact, dkw_epsilon, dkw_n_for};
use crate::calib::labelled::{Pool, StepRecord, build_pool};
use crate::calib::policy::Policy;
use crate::csv_cell::text;
use crate::store::Store;
use serde::Serialize;
use sha2::{Digest, Sha256};
use std::collections::BTreeSet;
use std::io::Write;
use std::path::{Path, PathBuf};

/// The `format` tag of `manifest.json`.
pub const MANIFEST_FORMAT: &str = "ptp-export";

/// The default target half-width of the DKW band ("how much labelling is enough").
pub const DEFAULT_TARGET_EPSILON: f64 = 0.02;

/// Most points drawn for the ECDF curve; larger pools are thinned by a fixed stride, which moves
/// the curve by at most 1/`MAX_PLOT_POINTS` of its height (under a pixel).
const MAX_PLOT_POINTS: usize = 2000;

/// How precise the calibration is and how much more labelling a target needs.
///
/// ```
/// use ptp_calib::export::precision;
/// let p = precision(3600, 600, 0.02).unwrap();
/// assert!((p.epsilon.unwrap() - 0.02263).abs() < 1e-5);
/// assert_eq!(p.n_needed, 4612);
/// assert_eq!(p.more_needed, 1012);
/// assert_eq!(p.more_steps, Some(169)); // 6 pooled scores per labelled step
/// ```
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Precision {
    /// Pool size N (bad, non-argmax frontiers under the policy).
    pub n: usize,
    /// Half-width of the 95 % DKW band, √(ln(2/0.05) / 2N); null when N = 0.
    pub epsilon: Option<f64>,
    /// The target half-width.
    pub target: f64,
    /// Smallest N whose ε is at most the target.
    pub n_needed: usize,
    /// How many more pooled bad labels reach the target (0 when reached).
    pub more_needed: usize,
    /// Pooled scores per step with a final label, so far; null before any.
    pub pool_per_step: Option<f64>,
    /// At that rate, about how many more steps to label; null when the rate is unknown or 0.
    pub more_steps: Option<usize>,
}

/// [`Precision`] of a pool of `n` scores drawn from `labelled_steps` steps, for a target ε in
/// (0, 1]; `None` for a target outside it.
///
/// ```
/// use ptp_calib::export::precision;
/// let p = precision(0, 0, 0.02).unwrap();
/// assert_eq!((p.epsilon, p.more_needed, p.more_steps), (None, 4612, None));
/// assert_eq!(precision(5000, 10, 0.02).unwrap().more_needed, 0);
/// assert!(precision(10, 1, 0.0).is_none());
/// ```
pub fn precision(n: usize, labelled_steps: usize, target: f64) -> Option<Precision> {
    if !(target > 0.0 && target <= 1.0) {
        return None;
    }
    let n_needed = dkw_n_for(target);
    let more_needed = n_needed.saturating_sub(n);
    let pool_per_step = (labelled_steps > 0).then(|| n as f64 / labelled_steps as f64);
    let more_steps = pool_per_step
        .filter(|r| *r > 0.0)
        .map(|r| (more_needed as f64 / r).ceil() as usize);
    Some(Precision {
        n,
        epsilon: (n > 0).then(|| dkw_epsilon(n)),
        target,
        n_needed,
        more_needed,
        pool_per_step,
        more_steps,
    })
}

/// [`precision`] of the pool under `policy` (what the admin page shows live).
///
/// ```
/// use ptp_calib::calib::policy::Policy;
/// use ptp_calib::export::policy_precision;
/// let p = policy_precision(&[], Policy::Both, 0.02).unwrap();
/// assert_eq!(p.n, 0);
/// ```
pub fn policy_precision(steps: &[StepRecord], policy: Policy, target: f64) -> Option<Precision> {
    let pool = policy_pool_of(steps, policy, |_| true);
    precision(pool.scores.len(), labelled_steps(steps, policy), target)
}

/// Steps (unflagged) with at least one frontier labelled under the policy.
fn labelled_steps(steps: &[StepRecord], policy: Policy) -> usize {
    steps
        .iter()
        .filter(|s| !s.left_out() && s.frontiers.iter().any(|f| f.final_label(policy).is_some()))
        .count()
}

fn policy_pool_of(steps: &[StepRecord], policy: Policy, include: impl Fn(usize) -> bool) -> Pool {
    build_pool(steps, include, |s, f| {
        steps[s].frontiers[f].final_label(policy)
    })
}

/// A file-name slug of a category: lowercase ASCII letters and digits, every other run of
/// characters one `-`, no leading or trailing `-`; `category` when nothing is left.
///
/// ```
/// use ptp_calib::export::slug;
/// assert_eq!(slug("Object localization"), "object-localization");
/// assert_eq!(slug("  what/where?? "), "what-where");
/// assert_eq!(slug("???"), "category");
/// ```
pub fn slug(category: &str) -> String {
    let mut s = String::new();
    for c in category.chars() {
        if c.is_ascii_alphanumeric() {
            s.push(c.to_ascii_lowercase());
        } else if !s.is_empty() && !s.ends_with('-') {
            s.push('-');
        }
    }
    while s.ends_with('-') {
        s.pop();
    }
    if s.is_empty() { "category".into() } else { s }
}

/// The canonical labels serialisation of the module docs, over the steps `include` selects.
fn labels_canonical(
    steps: &[StepRecord],
    policy: Policy,
    include: impl Fn(usize) -> bool,
) -> Vec<u8> {
    let mut rows: Vec<(&str, i64, &str, &str, &str)> = Vec::new();
    for (si, s) in steps.iter().enumerate() {
        if s.left_out() || !include(si) {
            continue;
        }
        for f in &s.frontiers {
            if f.final_label(policy).is_none() {
                continue;
            }
            for (who, l) in &f.labels {
                rows.push((&s.episode_id, s.step, &f.letter, who, l.as_str()));
            }
            if policy == Policy::Adjudicated {
                if let Some(l) = f.adjudication {
                    rows.push((
                        &s.episode_id,
                        s.step,
                        &f.letter,
                        "@adjudication",
                        l.as_str(),
                    ));
                }
            }
        }
    }
    rows.sort_unstable();
    let mut w = csv::WriterBuilder::new()
        .terminator(csv::Terminator::Any(b'\n'))
        .from_writer(Vec::new());
    w.write_record(crate::store::labels_csv::HEADER)
        .expect("write to memory");
    for (e, step, f, who, l) in rows {
        let step = step.to_string();
        w.write_record([e, step.as_str(), f, who, l])
            .expect("write to memory");
    }
    w.into_inner().expect("flush to memory")
}

/// The annotator-labels hash of the module docs (an export's `labels_sha256`) over every step.
///
/// ```
/// use ptp_calib::calib::policy::Policy;
/// use ptp_calib::export::annotator_labels_sha256;
/// // No labels: the hash of the header line alone.
/// assert_eq!(annotator_labels_sha256(&[], Policy::Both).len(), 64);
/// ```
pub fn annotator_labels_sha256(steps: &[StepRecord], policy: Policy) -> String {
    hex::encode(Sha256::digest(labels_canonical(steps, policy, |_| true)))
}

/// Why an export was not written (nothing was left behind).
#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    /// No bad, non-argmax frontier under the policy: an ECDF needs N ≥ 1.
    #[error(
        "the pool under policy {policy} is empty ({labelled} frontiers labelled, {bad} bad, {excluded} of them argmax with s = 1): nothing to export"
    )]
    EmptyPool {
        /// The policy.
        policy: &'static str,
        /// Frontiers labelled under it.
        labelled: usize,
        /// Of those, bad.
        bad: usize,
        /// Bad but excluded as argmax.
        excluded: usize,
    },
    /// The output folder exists already.
    #[error("{0}: already exists; choose a new output folder")]
    Exists(PathBuf),
    /// Reading the store failed.
    #[error("cannot read the store: {0}")]
    Store(#[source] anyhow::Error),
    /// Writing the folder failed.
    #[error("cannot write the export: {0:#}")]
    Write(#[source] anyhow::Error),
}

/// One per-category artifact in the manifest.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CategoryEntry {
    /// The category as logged.
    pub category: String,
    /// Its file, `ecdf-<slug>.json`.
    pub file: String,
    /// Pool size.
    pub n: usize,
    /// Frontiers labelled under the policy in the category.
    pub labelled_frontiers: usize,
    /// Of those, bad.
    pub bad: usize,
    /// Bad frontiers left out as argmax.
    pub excluded_argmax: usize,
}

/// `manifest.json`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Manifest {
    /// Always `ptp-export`.
    pub format: &'static str,
    /// Always 1.
    pub version: u32,
    /// The merge policy.
    pub policy: &'static str,
    /// When the export was made (RFC 3339, UTC).
    pub created_at: String,
    /// `ptp-calib <version>`.
    pub tool: String,
    /// Runs contributing labelled frontiers, by name.
    pub runs: Vec<String>,
    /// The annotator-labels hash (see the module docs), written as `labels_sha256`.
    #[serde(rename = "labels_sha256")]
    pub annotator_labels_sha256: String,
    /// Steps in the store.
    pub steps: usize,
    /// Steps left out because an annotator flagged them (unresolved).
    pub flagged_steps: usize,
    /// Steps left out because a reviewer set them aside (their flags resolved as broken).
    pub set_aside_steps: usize,
    /// Unflagged steps with at least one frontier labelled under the policy.
    pub labelled_steps: usize,
    /// Frontiers labelled under the policy.
    pub labelled_frontiers: usize,
    /// Of those, bad.
    pub bad: usize,
    /// Bad frontiers left out because s = 1.
    pub excluded_argmax: usize,
    /// Pool size N (rows of `pool.csv`, scores of `ecdf.json`).
    pub n: usize,
    /// Precision of the pool against the default target ε = 0.02.
    pub precision: Precision,
    /// Per-category artifacts (with `--by-category`).
    pub categories: Vec<CategoryEntry>,
    /// Pooled scores of episodes without a category (in no per-category artifact).
    pub uncategorised_scores: usize,
    /// Every file of the folder, manifest included.
    pub files: Vec<String>,
}

/// A built export: the files' bytes, ready to write.
#[derive(Debug, Clone)]
pub struct Export {
    /// The manifest (also among `files` as `manifest.json`).
    pub manifest: Manifest,
    /// `(file name, bytes)` in write order.
    pub files: Vec<(String, Vec<u8>)>,
}

fn csv_writer() -> csv::Writer<Vec<u8>> {
    csv::WriterBuilder::new()
        .terminator(csv::Terminator::Any(b'\n'))
        .from_writer(Vec::new())
}

fn source_json(
    policy: Policy,
    pool: &Pool,
    category: Option<&str>,
    runs: &[String],
    labels_sha: &str,
    created_at: &str,
    tool: &str,
) -> serde_json::Value {
    serde_json::json!({
        "policy": policy.as_str(),
        "runs": runs,
        "labels_sha256": labels_sha,
        "created_at": created_at,
        "tool": tool,
        "labelled_frontiers": pool.labelled,
        "bad": pool.bad,
        "excluded_argmax": pool.excluded.len(),
        "flagged_steps": pool.flagged_steps,
        "set_aside_steps": pool.set_aside_steps,
        "category": category,
    })
}

/// Builds every file of an export from the loaded steps; pure (the time and tool name are
/// passed in), so the same inputs give the same bytes.
pub fn build(
    steps: &[StepRecord],
    policy: Policy,
    by_category: bool,
    created_at: &str,
    tool: &str,
) -> Result<Export, ExportError> {
    let pool = policy_pool_of(steps, policy, |_| true);
    let empty = || ExportError::EmptyPool {
        policy: policy.as_str(),
        labelled: pool.labelled,
        bad: pool.bad,
        excluded: pool.excluded.len(),
    };
    let ecdf = Ecdf::from_scores(pool.scores.clone()).map_err(|_| empty())?;
    let category_of = |si: usize| steps[si].category.as_deref().unwrap_or("");

    let mut pool_csv = csv_writer();
    pool_csv
        .write_record(["episode_id", "step", "frontier", "score", "category"])
        .expect("write to memory");
    for &(si, fi) in &pool.members {
        let (s, f) = (&steps[si], &steps[si].frontiers[fi]);
        pool_csv
            .write_record([
                &*text(&s.episode_id),
                &s.step.to_string(),
                &text(&f.letter),
                &f.score.to_string(),
                &text(category_of(si)),
            ])
            .expect("write to memory");
    }
    let mut excluded_csv = csv_writer();
    excluded_csv
        .write_record([
            "episode_id",
            "step",
            "frontier",
            "score",
            "category",
            "reason",
        ])
        .expect("write to memory");
    for e in &pool.excluded {
        let (s, f) = (&steps[e.step], &steps[e.step].frontiers[e.frontier]);
        excluded_csv
            .write_record([
                &*text(&s.episode_id),
                &s.step.to_string(),
                &text(&f.letter),
                &f.score.to_string(),
                &text(category_of(e.step)),
                e.reason,
            ])
            .expect("write to memory");
    }

    let runs: Vec<String> = steps
        .iter()
        .filter(|s| !s.left_out() && s.frontiers.iter().any(|f| f.final_label(policy).is_some()))
        .map(|s| s.run.clone())
        .collect::<BTreeSet<_>>()
        .into_iter()
        .collect();
    let labels_sha = annotator_labels_sha256(steps, policy);
    let artifact = EcdfArtifact::new(
        &ecdf,
        source_json(policy, &pool, None, &runs, &labels_sha, created_at, tool),
    );
    let svg = ecdf_svg(ecdf.scores(), policy).map_err(ExportError::Write)?;

    let mut files: Vec<(String, Vec<u8>)> = vec![
        (
            "pool.csv".into(),
            pool_csv.into_inner().expect("flush to memory"),
        ),
        ("ecdf.json".into(), artifact_bytes(&artifact)),
        (
            "excluded.csv".into(),
            excluded_csv.into_inner().expect("flush to memory"),
        ),
        ("ecdf.svg".into(), svg.into_bytes()),
    ];

    let mut categories = Vec::new();
    let uncategorised_scores = pool
        .members
        .iter()
        .filter(|(si, _)| steps[*si].category.is_none())
        .count();
    if by_category {
        let names: BTreeSet<&str> = steps.iter().filter_map(|s| s.category.as_deref()).collect();
        let mut used: BTreeSet<String> = BTreeSet::new();
        for cat in names {
            let in_cat = |si: usize| steps[si].category.as_deref() == Some(cat);
            let cpool = policy_pool_of(steps, policy, in_cat);
            let Ok(cecdf) = Ecdf::from_scores(cpool.scores.clone()) else {
                continue;
            };
            let base = slug(cat);
            let mut file = format!("ecdf-{base}.json");
            let mut k = 2;
            while used.contains(&file) {
                file = format!("ecdf-{base}-{k}.json");
                k += 1;
            }
            used.insert(file.clone());
            let csha = hex::encode(Sha256::digest(labels_canonical(steps, policy, in_cat)));
            let cruns: Vec<String> = steps
                .iter()
                .filter(|s| {
                    !s.left_out()
                        && s.category.as_deref() == Some(cat)
                        && s.frontiers.iter().any(|f| f.final_label(policy).is_some())
                })
                .map(|s| s.run.clone())
                .collect::<BTreeSet<_>>()
                .into_iter()
                .collect();
            let cart = EcdfArtifact::new(
                &cecdf,
                source_json(policy, &cpool, Some(cat), &cruns, &csha, created_at, tool),
            );
            categories.push(CategoryEntry {
                category: cat.to_string(),
                file: file.clone(),
                n: cecdf.n(),
                labelled_frontiers: cpool.labelled,
                bad: cpool.bad,
                excluded_argmax: cpool.excluded.len(),
            });
            files.push((file, artifact_bytes(&cart)));
        }
    }

    let mut names: Vec<String> = files.iter().map(|(n, _)| n.clone()).collect();
    names.push("manifest.json".into());
    let lsteps = labelled_steps(steps, policy);
    let manifest = Manifest {
        format: MANIFEST_FORMAT,
        version: 1,
        policy: policy.as_str(),
        created_at: created_at.to_string(),
        tool: tool.to_string(),
        runs,
        annotator_labels_sha256: labels_sha,
        steps: steps.len(),
        flagged_steps: pool.flagged_steps,
        set_aside_steps: pool.set_aside_steps,
        labelled_steps: lsteps,
        labelled_frontiers: pool.labelled,
        bad: pool.bad,
        excluded_argmax: pool.excluded.len(),
        n: ecdf.n(),
        precision: precision(ecdf.n(), lsteps, DEFAULT_TARGET_EPSILON).expect("valid target"),
        categories,
        uncategorised_scores,
        files: names,
    };
    let mut mbytes = serde_json::to_vec_pretty(&manifest).expect("serialise manifest");
    mbytes.push(b'\n');
    files.push(("manifest.json".into(), mbytes));
    Ok(Export { manifest, files })
}

/// An ECDF artifact's bytes as this tool writes them: compact JSON and a trailing newline.
pub fn artifact_bytes(a: &EcdfArtifact) -> Vec<u8> {
    let mut bytes = serde_json::to_vec(a).expect("serialise artifact");
    bytes.push(b'\n');
    bytes
}

/// Writes files into a new folder `out` atomically: a temporary sibling, each file synced, then
/// one rename. On any error the temporary folder is removed and `out` does not exist.
pub fn write_files(files: &[(String, Vec<u8>)], out: &Path) -> Result<PathBuf, ExportError> {
    if out.exists() {
        return Err(ExportError::Exists(out.to_path_buf()));
    }
    let dir = AtomicDir::create(out).map_err(ExportError::Write)?;
    for (name, bytes) in files {
        let path = dir.join(name);
        let write = || -> std::io::Result<()> {
            let mut f = std::fs::File::create(&path)?;
            f.write_all(bytes)?;
            f.sync_all()
        };
        write().map_err(|e| {
            ExportError::Write(anyhow::anyhow!("{}: {e}", out.join(name).display()))
        })?;
    }
    dir.commit().map_err(ExportError::Write)
}

/// Loads the store, builds the export and writes it to `out` (see the module docs): the one
/// export path of the CLI and the web page.
pub async fn export(
    store: &Store,
    policy: Policy,
    out: &Path,
    by_category: bool,
) -> Result<Manifest, ExportError> {
    if out.exists() {
        return Err(ExportError::Exists(out.to_path_buf()));
    }
    let steps = store
        .load_dataset()
        .await
        .map_err(|e| ExportError::Store(e.into()))?;
    let out = out.to_path_buf();
    tokio::task::spawn_blocking(move || {
        if let Some(parent) = out.parent().filter(|p| !p.as_os_str().is_empty()) {
            remove_stale_partials(parent);
        }
        let export = build_now(&steps, policy, by_category)?;
        write_files(&export.files, &out)?;
        Ok(export.manifest)
    })
    .await
    .map_err(|e| ExportError::Write(anyhow::anyhow!("export task failed: {e}")))?
}

/// How much later than a partial folder's last write its PID's process must have started for
/// the folder to count as another (dead) process's: process start times are known to about a
/// second (the boot time is whole seconds).
const PID_REUSE_MARGIN: std::time::Duration = std::time::Duration::from_secs(2);

/// Removes the `.NAME.partial-PID` folders in `dir` that no running export will finish: those
/// whose process is gone, and those whose PID now belongs to a process started after the folder
/// was last written (the PID was reused, as in a container where the server is always the same
/// PID). A folder of a live export — in this process or another — is left alone. Returns how
/// many were removed; a folder that cannot be removed is logged and left.
pub fn remove_stale_partials(dir: &Path) -> usize {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return 0;
    };
    let mut removed = 0;
    for e in entries.flatten() {
        let Some(pid) = e.file_name().to_str().and_then(partial_pid) else {
            continue;
        };
        // Not following links: only a real folder of ours is removed.
        let Ok(meta) = std::fs::symlink_metadata(e.path()) else {
            continue;
        };
        let Ok(written) = meta.modified() else {
            continue;
        };
        if !meta.is_dir() || !stale(pid, written) {
            continue;
        }
        match std::fs::remove_dir_all(e.path()) {
            Ok(()) => {
                tracing::info!(folder = %e.path().display(), "removed a stale partial export");
                removed += 1;
            }
            Err(err) => tracing::warn!(
                folder = %e.path().display(),
                "cannot remove a stale partial export: {err}"
            ),
        }
    }
    removed
}

/// The PID in a partial folder's name `.NAME.partial-PID`.
fn partial_pid(name: &str) -> Option<u32> {
    let (stem, pid) = name.rsplit_once(".partial-")?;
    if stem.len() < 2 || !stem.starts_with('.') || !pid.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    pid.parse().ok()
}

fn stale(pid: u32, written: std::time::SystemTime) -> bool {
    match process_start(pid) {
        None => true,
        Some(started) => started > written + PID_REUSE_MARGIN,
    }
}

/// When the process `pid` started (`None`: there is none). Where that cannot be read, a live
/// process counts as older than anything (its folders are kept).
fn process_start(pid: u32) -> Option<std::time::SystemTime> {
    #[cfg(target_os = "linux")]
    if let Some(started) = linux_process_start(pid) {
        return started;
    }
    #[cfg(unix)]
    {
        let Ok(pid) = libc::pid_t::try_from(pid) else {
            return None;
        };
        // SAFETY: kill with signal 0 only checks whether the process exists.
        let alive = unsafe { libc::kill(pid, 0) } == 0
            || std::io::Error::last_os_error().raw_os_error() == Some(libc::EPERM);
        alive.then_some(std::time::UNIX_EPOCH)
    }
    #[cfg(not(unix))]
    {
        let _ = pid;
        Some(std::time::UNIX_EPOCH)
    }
}

/// A process's start from `/proc`: `Some(None)` when it does not exist, `None` when `/proc`
/// cannot tell.
#[cfg(target_os = "linux")]
fn linux_process_start(pid: u32) -> Option<Option<std::time::SystemTime>> {
    let stat = match std::fs::read_to_string(format!("/proc/{pid}/stat")) {
        Ok(s) => s,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Some(None),
        Err(_) => return None,
    };
    // Field 22, counted after the command name (which may hold spaces and parentheses).
    let rest = &stat[stat.rfind(')')? + 1..];
    let ticks: u64 = rest.split_whitespace().nth(19)?.parse().ok()?;
    let boot: u64 = std::fs::read_to_string("/proc/stat")
        .ok()?
        .lines()
        .find_map(|l| l.strip_prefix("btime "))?
        .trim()
        .parse()
        .ok()?;
    // SAFETY: sysconf has no preconditions.
    let hz = u64::try_from(unsafe { libc::sysconf(libc::_SC_CLK_TCK) })
        .ok()
        .filter(|&h| h > 0)?;
    let since_boot = std::time::Duration::from_millis(ticks.saturating_mul(1000) / hz);
    Some(Some(
        std::time::UNIX_EPOCH + std::time::Duration::from_secs(boot) + since_boot,
    ))
}

/// [`build`] stamped with the clock's time and this tool's name: what `export` writes and the
/// web page serves.
pub fn build_now(
    steps: &[StepRecord],
    policy: Policy,
    by_category: bool,
) -> Result<Export, ExportError> {
    build(
        steps,
        policy,
        by_category,
        &crate::provenance::now_rfc3339(),
        &crate::provenance::tool_name(),
    )
}

/// Loads the store and computes [`precision`] under `policy` (the admin page's live figures).
///
/// The store is read on a blocking thread (see `Store::load_dataset`) and the pool counted on
/// the blocking pool, so neither runs on an async worker.
pub async fn store_precision(
    store: &Store,
    policy: Policy,
    target: f64,
) -> anyhow::Result<Precision> {
    let steps = store.load_dataset().await?;
    tokio::task::spawn_blocking(move || policy_precision(&steps, policy, target))
        .await
        .map_err(|e| anyhow::anyhow!("precision task failed: {e}"))?
        .ok_or_else(|| anyhow::anyhow!("target ε must be in (0, 1], got {target}"))
}

/// Step-function points of an ECDF over sorted scores: from (0, 0) right to each jump, up,
/// and on to (1, 1); pools above [`MAX_PLOT_POINTS`] are thinned by a fixed stride.
fn step_points(sorted: &[f64]) -> Vec<(f64, f64)> {
    let n = sorted.len();
    let stride = n.div_ceil(MAX_PLOT_POINTS).max(1);
    let mut pts = vec![(0.0, 0.0)];
    let mut y = 0.0;
    let mut i = 0;
    while i < n {
        // Jump at sorted[i] to the ECDF value after every copy of it (and after the stride).
        let mut j = (i + stride).min(n);
        while j < n && sorted[j] == sorted[j - 1] {
            j += 1;
        }
        let x = sorted[j - 1];
        pts.push((sorted[i], y));
        y = j as f64 / n as f64;
        pts.push((x, y));
        i = j;
    }
    pts.push((1.0, 1.0));
    pts
}

/// The pool's ECDF as an SVG step plot with the 95 % DKW band, N, ε and the policy in the title.
///
/// Text is drawn as SVG `<text>` by plotters' SVG backend (no font files needed: without the
/// `ttf` feature plotters only estimates text extents for layout).
fn ecdf_svg(sorted: &[f64], policy: Policy) -> anyhow::Result<String> {
    use plotters::prelude::*;
    let n = sorted.len();
    let eps = dkw_epsilon(n);
    let pts = step_points(sorted);
    let mut buf = String::new();
    {
        let root = SVGBackend::with_string(&mut buf, (820, 580)).into_drawing_area();
        root.fill(&WHITE)?;
        let title = format!("Bad-frontier ECDF, policy {}, N = {n}", policy.as_str());
        let mut chart = ChartBuilder::on(&root)
            .caption(title, ("sans-serif", 22))
            .margin(18)
            .x_label_area_size(44)
            .y_label_area_size(56)
            .build_cartesian_2d(0f64..1f64, 0f64..1f64)?;
        chart
            .configure_mesh()
            .x_desc("step score s")
            .y_desc("F(s) = share of pooled bad scores ≤ s")
            .draw()?;
        let band = RGBColor(70, 130, 180).mix(0.22);
        let mut poly: Vec<(f64, f64)> = pts.iter().map(|(x, y)| (*x, (y + eps).min(1.0))).collect();
        poly.extend(pts.iter().rev().map(|(x, y)| (*x, (y - eps).max(0.0))));
        chart
            .draw_series(std::iter::once(Polygon::new(poly, band.filled())))?
            .label(format!("95% DKW band, ε = {eps:.4}"))
            .legend(move |(x, y)| Rectangle::new([(x, y - 5), (x + 18, y + 5)], band.filled()));
        chart
            .draw_series(LineSeries::new(pts, RGBColor(20, 60, 140).stroke_width(2)))?
            .label(format!("ECDF (N = {n})"))
            .legend(|(x, y)| {
                PathElement::new(
                    vec![(x, y), (x + 18, y)],
                    RGBColor(20, 60, 140).stroke_width(2),
                )
            });
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::LowerRight)
            .background_style(WHITE.mix(0.9))
            .border_style(BLACK.mix(0.4))
            .draw()?;
        root.present()?;
    }
    Ok(buf)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn step_points_small_pool_is_exact() {
        let p = step_points(&[0.2, 0.2, 0.5]);
        assert_eq!(
            p,
            vec![
                (0.0, 0.0),
                (0.2, 0.0),
                (0.2, 2.0 / 3.0),
                (0.5, 2.0 / 3.0),
                (0.5, 1.0),
                (1.0, 1.0)
            ]
        );
    }

    #[test]
    fn step_points_thin_large_pools_within_a_stride() {
        let sorted: Vec<f64> = (1..=10_000).map(|i| i as f64 / 10_000.0).collect();
        let p = step_points(&sorted);
        assert!(p.len() <= 2 * MAX_PLOT_POINTS + 2, "{}", p.len());
        // Every drawn level is a true ECDF value at its x.
        let e = Ecdf::from_sorted(sorted.clone()).unwrap();
        for w in p.windows(2) {
            if w[0].0 == w[1].0 && w[1].1 > w[0].1 {
                assert_eq!(e.cdf(w[1].0), w[1].1);
            }
        }
        assert_eq!(p.last(), Some(&(1.0, 1.0)));
    }

    #[test]
    fn partial_folder_names() {
        assert_eq!(partial_pid(".run-1.partial-4242"), Some(4242));
        assert_eq!(partial_pid(".a.b.partial-7"), Some(7));
        for not in [
            "run-1",
            ".run.partial-",
            ".run.partial-12x",
            "run.partial-12",
            "..partial-3",
            ".run.tmp-12",
        ] {
            assert_eq!(partial_pid(not), None, "{not}");
        }
    }

    /// This process is alive and started before now: its folders are kept; a PID that cannot
    /// exist is dead; a folder last written long before this process started is stale.
    #[test]
    fn stale_means_dead_or_reused() {
        let now = std::time::SystemTime::now();
        assert!(!stale(std::process::id(), now));
        assert!(stale(4_194_305, now));
        let long_ago = now - std::time::Duration::from_secs(10 * 365 * 86_400);
        assert!(stale(std::process::id(), long_ago));
        let dir = tempfile::tempdir().unwrap();
        let dead = dir.path().join(".x.partial-4194305");
        let mine = dir
            .path()
            .join(format!(".y.partial-{}", std::process::id()));
        let file = dir.path().join(".z.partial-4194305");
        std::fs::create_dir_all(dead.join("inner")).unwrap();
        std::fs::create_dir_all(&mine).unwrap();
        std::fs::write(&file, "a file, not an export folder").unwrap();
        assert_eq!(remove_stale_partials(dir.path()), 1);
        assert!(!dead.exists() && mine.exists() && file.exists());
        assert_eq!(remove_stale_partials(&dir.path().join("absent")), 0);
    }

    #[test]
    fn slug_collisions_and_shapes() {
        assert_eq!(slug("World Knowledge"), "world-knowledge");
        assert_eq!(slug("a--b"), "a-b");
        assert_eq!(slug("Ünïcode"), "n-code");
    }
}
