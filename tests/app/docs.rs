//! The docs hold to the code (see CONTRIBUTING.md, "Docs"):
//!
//! - every relative link and `#anchor` in `README.md`, `ARCHITECTURE.md`, `CONTRIBUTING.md`,
//!   `docs/**/*.md` and `python/README.md` resolves, anchors by the heading slug rule of mdBook
//!   and GitHub;
//! - every command in a fenced `sh` block of `docs/src/quick-start.md` runs against a fresh data
//!   folder in a temporary directory, unless the line before the block is
//!   `<!-- not run: REASON -->`;
//! - the examples of the format pages, each marked `<!-- example: KIND ... -->` on the line
//!   before its fence, parse with the project's own readers (or, for outputs, have the shape of
//!   what the binary writes): [`check_example`] lists what each kind checks.

use crate::helpers::bin;
use crate::reliability::{Server, add_account};
use ptp_calib::calib::ecdf::Ecdf;
use ptp_calib::calib::holm::{Alpha, OnEmpty};
use ptp_calib::prune_line::{ImageAccess, Scratch, answer, parse_step};
use ptp_calib::run_format::{parse_episode, parse_run_json};
use serde_json::Value;
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::process::Command;

fn repo() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

/// Files that other work in progress is writing: a link to one may dangle until it lands (its
/// anchors are checked once it exists). Empty this list when they have landed.
const PENDING: &[&str] = &[];

/// Pages whose every `json` and `csv` block must be a marked example (or say why not with
/// `<!-- not checked: REASON -->`).
const EXAMPLE_PAGES: &[&str] = &[
    "docs/src/method.md",
    "docs/src/guide/admin.md",
    "docs/src/formats/run-folder.md",
    "docs/src/formats/ecdf.md",
    "docs/src/formats/prune.md",
    "docs/src/formats/labels-csv.md",
    "docs/src/formats/export.md",
    "docs/src/formats/http-api.md",
    "docs/src/formats/evaluation.md",
    "docs/src/formats/compare-runs.md",
];

// ---------------------------------------------------------------------------------------------
// Markdown, as far as the checks need it.

/// A fenced code block.
#[derive(Debug)]
struct Block {
    /// 1-based line of the opening fence.
    line: usize,
    /// The info string (`sh`, `json`, …).
    info: String,
    /// The lines between the fences, each ending in `\n`.
    text: String,
    /// The HTML comment on the closest non-blank line before the fence, without `<!--`/`-->`.
    marker: Option<String>,
}

/// The fenced blocks of a page, and its other lines (with their 1-based numbers).
fn parse_markdown(md: &str) -> (Vec<Block>, Vec<(usize, &str)>) {
    let mut blocks = Vec::new();
    let mut prose = Vec::new();
    // The fence of the block being read, and the block so far.
    let mut open: Option<(String, Block)> = None;
    let mut last_nonblank: Option<&str> = None;
    for (i, line) in md.lines().enumerate() {
        let t = line.trim_start();
        let run: String = t.chars().take_while(|c| *c == '`' || *c == '~').collect();
        let fence_like = run.len() >= 3 && run.chars().all(|c| run.starts_with(c));
        match open.take() {
            Some((fence, block))
                if fence_like && run.starts_with(&fence) && t.trim_end() == run =>
            {
                blocks.push(block);
                last_nonblank = None;
            }
            Some((fence, mut block)) => {
                block.text.push_str(line);
                block.text.push('\n');
                open = Some((fence, block));
            }
            None if fence_like => {
                let marker = last_nonblank
                    .map(str::trim)
                    .and_then(|l| l.strip_prefix("<!--"))
                    .and_then(|l| l.strip_suffix("-->"))
                    .map(|l| l.trim().to_string());
                let block = Block {
                    line: i + 1,
                    info: t[run.len()..].trim().to_string(),
                    text: String::new(),
                    marker,
                };
                open = Some((run, block));
            }
            None => {
                prose.push((i + 1, line));
                if !t.is_empty() {
                    last_nonblank = Some(line);
                }
            }
        }
    }
    (blocks, prose)
}

/// `line` with its inline code spans blanked out (a link inside backticks is not a link).
fn without_code_spans(line: &str) -> String {
    let chars: Vec<char> = line.chars().collect();
    let mut out = String::with_capacity(line.len());
    let mut i = 0;
    while i < chars.len() {
        if chars[i] == '`' {
            let run = chars[i..].iter().take_while(|c| **c == '`').count();
            // The span ends at the next run of exactly as many backticks.
            let mut j = i + run;
            let mut end = None;
            while j < chars.len() {
                if chars[j] == '`' {
                    let r = chars[j..].iter().take_while(|c| **c == '`').count();
                    if r == run {
                        end = Some(j + r);
                        break;
                    }
                    j += r;
                } else {
                    j += 1;
                }
            }
            match end {
                Some(e) => {
                    out.extend(std::iter::repeat_n(' ', e - i));
                    i = e;
                }
                None => {
                    out.extend(&chars[i..i + run]);
                    i += run;
                }
            }
        } else {
            out.push(chars[i]);
            i += 1;
        }
    }
    out
}

/// The link targets of a line of prose: inline links and images `[text](target "title")`,
/// and reference definitions `[id]: target`.
fn link_targets(line: &str) -> Vec<String> {
    let line = without_code_spans(line);
    let mut out = Vec::new();
    let mut rest = line.as_str();
    while let Some(i) = rest.find("](") {
        let after = &rest[i + 2..];
        let end = after.find(')').unwrap_or(after.len());
        let target = after[..end].trim();
        let target = target
            .strip_prefix('<')
            .and_then(|t| t.split_once('>').map(|(t, _)| t))
            .unwrap_or_else(|| target.split_whitespace().next().unwrap_or(""));
        out.push(target.to_string());
        rest = &after[end.min(after.len())..];
    }
    let t = line.trim_start();
    if t.starts_with('[') {
        if let Some((label, target)) = t.split_once("]:") {
            if !label.contains('(') {
                if let Some(target) = target.split_whitespace().next() {
                    out.push(target.to_string());
                }
            }
        }
    }
    out
}

/// The anchor of a heading, as mdBook and GitHub make it: markup dropped, lowercase, letters,
/// digits, `-` and `_` kept, whitespace to `-`, everything else dropped.
fn slug(heading: &str) -> String {
    // Link text stands for the link: `[text](target)` → `text`.
    let mut text = String::new();
    let mut rest = heading;
    while let Some(i) = rest.find("](") {
        let (before, after) = rest.split_at(i);
        text.push_str(&before.replace('[', ""));
        rest = after[2..].split_once(')').map_or("", |(_, r)| r);
    }
    text.push_str(rest);
    text.trim()
        .chars()
        .filter_map(|c| {
            if c.is_alphanumeric() || c == '-' || c == '_' {
                Some(c.to_lowercase().next().unwrap_or(c))
            } else if c.is_whitespace() {
                Some('-')
            } else {
                None
            }
        })
        .collect()
}

/// Every anchor of a page: its headings' slugs (a repeated one gets `-1`, `-2` …) and any
/// `id="…"` of inline HTML.
fn anchors(md: &str) -> BTreeSet<String> {
    let (_, prose) = parse_markdown(md);
    let mut seen: BTreeMap<String, usize> = BTreeMap::new();
    let mut out = BTreeSet::new();
    for (_, line) in prose {
        let t = line.trim_start();
        let hashes = t.chars().take_while(|c| *c == '#').count();
        if (1..=6).contains(&hashes) && t[hashes..].starts_with(' ') {
            let base = slug(t[hashes..].trim().trim_end_matches('#').trim());
            let n = seen.entry(base.clone()).or_insert(0);
            out.insert(if *n == 0 {
                base.clone()
            } else {
                format!("{base}-{n}")
            });
            *n += 1;
        }
        let mut rest = t;
        while let Some(i) = rest.find("id=\"") {
            let after = &rest[i + 4..];
            if let Some(end) = after.find('"') {
                out.insert(after[..end].to_string());
            }
            rest = after;
        }
    }
    out
}

#[test]
fn slugs_follow_the_heading_rule() {
    assert_eq!(slug("The bad pool"), "the-bad-pool");
    assert_eq!(
        slug("Adjudication decisions: `adjudications export`"),
        "adjudication-decisions-adjudications-export"
    );
    assert_eq!(slug("`labels_sha256`"), "labels_sha256");
    assert_eq!(slug("`POST /api/prune`"), "post-apiprune");
    assert_eq!(
        slug("Streaming, errors and limits"),
        "streaming-errors-and-limits"
    );
    assert_eq!(
        slug("See [the method](method.md) now"),
        "see-the-method-now"
    );
    let page = "# A\n## Same\n```sh\n# not a heading\n```\n## Same\n<a id=\"x\"></a>\n";
    let a = anchors(page);
    assert_eq!(a, ["a", "same", "same-1", "x"].map(String::from).into());
    assert_eq!(
        link_targets("see [a](b.md#c) and `[d](e.md)` and ![i](img.png \"t\")"),
        ["b.md#c", "img.png"]
    );
}

// ---------------------------------------------------------------------------------------------
// Links and anchors.

fn md_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for entry in std::fs::read_dir(dir).unwrap() {
        let p = entry.unwrap().path();
        if p.is_dir() {
            md_files(&p, out);
        } else if p.extension().is_some_and(|e| e == "md") {
            out.push(p);
        }
    }
}

/// The files whose links are checked.
fn linked_files() -> Vec<PathBuf> {
    let mut files: Vec<PathBuf> = [
        "README.md",
        "ARCHITECTURE.md",
        "CONTRIBUTING.md",
        "python/README.md",
    ]
    .iter()
    .map(|f| repo().join(f))
    .collect();
    md_files(&repo().join("docs"), &mut files);
    files
}

/// `path` made relative to the repository, with `/` separators and `.`/`..` resolved.
fn repo_relative(path: &Path) -> Option<String> {
    let mut parts: Vec<String> = Vec::new();
    let rel = path.strip_prefix(repo()).ok()?;
    for c in rel.components() {
        match c {
            std::path::Component::ParentDir => {
                parts.pop()?;
            }
            std::path::Component::Normal(s) => parts.push(s.to_string_lossy().into_owned()),
            _ => {}
        }
    }
    Some(parts.join("/"))
}

#[test]
fn links_and_anchors_resolve() {
    let mut problems = Vec::new();
    let mut checked = 0;
    let mut anchors_checked = 0;
    for file in linked_files() {
        let md = std::fs::read_to_string(&file).unwrap();
        let (_, prose) = parse_markdown(&md);
        let name = repo_relative(&file).unwrap();
        for (line, text) in prose {
            for target in link_targets(text) {
                if target.is_empty() || target.contains("://") || target.starts_with("mailto:") {
                    continue;
                }
                checked += 1;
                let (path, anchor) = match target.split_once('#') {
                    Some((p, a)) => (p, Some(a)),
                    None => (target.as_str(), None),
                };
                let resolved = if path.is_empty() {
                    file.clone()
                } else {
                    file.parent().unwrap().join(path)
                };
                let Some(rel) = repo_relative(&resolved) else {
                    problems.push(format!("{name}:{line}: {target}: leaves the repository"));
                    continue;
                };
                if !resolved.exists() {
                    if !PENDING.contains(&rel.as_str()) {
                        problems.push(format!("{name}:{line}: {target}: {rel} does not exist"));
                    }
                    continue;
                }
                if let Some(anchor) = anchor {
                    if !rel.ends_with(".md") {
                        problems.push(format!(
                            "{name}:{line}: {target}: an anchor into a file that is not Markdown"
                        ));
                        continue;
                    }
                    anchors_checked += 1;
                    let there = anchors(&std::fs::read_to_string(&resolved).unwrap());
                    if !there.contains(anchor) {
                        problems.push(format!(
                            "{name}:{line}: {target}: {rel} has no heading with the anchor #{anchor}"
                        ));
                    }
                }
            }
        }
    }
    assert!(
        problems.is_empty(),
        "broken links:\n{}",
        problems.join("\n")
    );
    // The docs link a lot; a handful would mean the scan is broken.
    assert!(
        checked > 100 && anchors_checked > 10,
        "only {checked} links and {anchors_checked} anchors found"
    );
}

// ---------------------------------------------------------------------------------------------
// The quick start.

fn marker_reason<'a>(marker: &'a Option<String>, prefix: &str) -> Option<&'a str> {
    marker.as_deref()?.strip_prefix(prefix).map(str::trim)
}

#[test]
#[cfg_attr(
    ptp_no_python,
    ignore = "needs python3 with numpy and Pillow (pip install numpy Pillow)"
)]
fn quick_start_commands_run() {
    // The blocks run Python (the package from the quick start): fails here, with the reason,
    // when python3 lacks numpy or Pillow and the test was not compiled as ignored.
    let _ = crate::helpers::python3(&["numpy", "PIL"]);
    let page = repo().join("docs/src/quick-start.md");
    let (blocks, _) = parse_markdown(&std::fs::read_to_string(&page).unwrap());
    // The temporary folder stands for a fresh clone: the repository's scripts and Python package
    // beside an empty data folder, the binary this test run built on PATH.
    let dir = tempfile::tempdir().unwrap();
    for d in ["scripts", "python"] {
        std::os::unix::fs::symlink(repo().join(d), dir.path().join(d)).unwrap();
    }
    let bin_dir = bin().parent().unwrap().to_path_buf();
    let path = std::env::join_paths(std::iter::once(bin_dir).chain(std::env::split_paths(
        &std::env::var_os("PATH").unwrap_or_default(),
    )))
    .unwrap();
    let (mut ran, mut skipped) = (0, 0);
    for b in blocks
        .iter()
        .filter(|b| b.info.split_whitespace().next() == Some("sh"))
    {
        if let Some(reason) = marker_reason(&b.marker, "not run:") {
            assert!(
                !reason.is_empty(),
                "quick-start.md:{}: `not run:` needs a reason",
                b.line
            );
            skipped += 1;
            continue;
        }
        let out = Command::new("bash")
            .args(["-e", "-o", "pipefail", "-c", &b.text])
            .current_dir(dir.path())
            .env("PATH", &path)
            .env("PYTHONPATH", repo().join("python"))
            .env_remove("PTP_DATA")
            .env_remove("PTP_EXPORTS")
            .env("PTP_LOG", "warn")
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "quick-start.md:{}: the block failed ({}):\n{}\n--- stdout\n{}\n--- stderr\n{}",
            b.line,
            out.status,
            b.text,
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
        ran += 1;
    }
    assert!(
        ran >= 6 && skipped >= 1,
        "ran {ran} blocks, skipped {skipped}"
    );
    // The walk really went from a demo run to an export, a replay and a closed-loop comparison.
    for f in [
        "ptp-data/ptp.sqlite",
        "exports/demo-v1/ecdf.json",
        "exports/replay-demo/summary.json",
        "backups/demo/manifest.json",
        "exports/compare-demo/summary.json",
    ] {
        assert!(
            dir.path().join(f).exists(),
            "the quick start did not write {f}"
        );
    }
}

// ---------------------------------------------------------------------------------------------
// The examples of the format pages.

/// What the checks compare the examples with: a small demo store and what the binary wrote
/// from it.
struct Fixture {
    dir: tempfile::TempDir,
    import: Value,
    status: Value,
    agreement: Value,
    manifest: Value,
    pool_header: String,
    excluded_header: String,
    adjudications_header: String,
    /// The folder `replay --alpha 0.5` wrote from the fixture's labels.
    replay: PathBuf,
    /// The folder `ablate-noise --levels 0,0.1 --reps 2` wrote.
    ablate: PathBuf,
    /// The folder `compare-runs` wrote for the demo run (`vlm`) and a `--planner ptp` run.
    compare: PathBuf,
    server: Server,
    /// An annotator's token (`dora`).
    token: String,
    /// An adjudicator's token (`cleo`).
    reviewer_token: String,
}

fn ptp(dir: &Path, args: &[&str]) -> std::process::Output {
    let out = Command::new(bin())
        .args(args)
        .current_dir(dir)
        .env("PTP_LOG", "warn")
        .env_remove("PTP_DATA")
        .output()
        .expect("run ptp-calib");
    assert!(
        out.status.success(),
        "ptp-calib {args:?} failed:\n{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

fn json_out(dir: &Path, args: &[&str]) -> Value {
    serde_json::from_slice(&ptp(dir, args).stdout).expect("JSON on stdout")
}

fn first_line(path: &Path) -> String {
    std::fs::read_to_string(path)
        .unwrap()
        .lines()
        .next()
        .unwrap_or("")
        .to_string()
}

impl Fixture {
    /// Two demo episodes (seed 7, so the pages can name their episode ids), annotators `ana`
    /// and `ben` labelling every frontier with some disagreement, the adjudicator `cleo`, an
    /// export by category, and a server with an ECDF for the API.
    fn new() -> Fixture {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        ptp(d, &["demo", "--out", "run", "--episodes", "2"]);
        let import = json_out(d, &["import", "run", "--json"]);
        for (name, role) in [("ana", "annotator"), ("ben", "annotator")] {
            add_account(&d.join("ptp-data"), name, role);
        }
        let reviewer_token = add_account(&d.join("ptp-data"), "cleo", "adjudicator");
        let mut csv = String::from("episode_id,step,frontier,annotator,label\n");
        for entry in std::fs::read_dir(d.join("run/episodes")).unwrap() {
            let ep: Value = serde_json::from_str(
                &std::fs::read_to_string(entry.unwrap().path().join("episode.json")).unwrap(),
            )
            .unwrap();
            for s in ep["steps"].as_array().unwrap() {
                for (i, f) in s["frontiers"].as_array().unwrap().iter().enumerate() {
                    for (who, bad) in [("ana", i % 2 == 0), ("ben", i % 3 != 1)] {
                        csv.push_str(&format!(
                            "{},{},{},{who},{}\n",
                            ep["episode_id"].as_str().unwrap(),
                            s["step"],
                            f["id"].as_str().unwrap(),
                            if bad { "bad" } else { "not_bad" }
                        ));
                    }
                }
            }
        }
        std::fs::write(d.join("fixture-labels.csv"), csv).unwrap();
        ptp(d, &["labels", "import", "fixture-labels.csv"]);
        let status = json_out(d, &["status", "--json"]);
        let agreement = json_out(d, &["agreement", "--json", "--bootstrap", "50"]);
        let manifest = json_out(d, &["export", "--out", "export", "--by-category", "--json"]);
        ptp(d, &["adjudications", "export", "adjudications.csv"]);
        // The evaluation outputs of those labels, and the closed loop: the demo's default run
        // (the VLM's pick) against the same houses explored by Prune-Then-Plan with the export.
        ptp(d, &["replay", "--alpha", "0.5", "--out", "replay"]);
        ptp(
            d,
            &[
                "ablate-noise",
                "--levels",
                "0,0.1",
                "--reps",
                "2",
                "--out",
                "ablate",
            ],
        );
        ptp(
            d,
            &[
                "demo",
                "--out",
                "run-ptp",
                "--episodes",
                "2",
                "--planner",
                "ptp",
                "--ecdf",
                "export/ecdf.json",
                "--alpha",
                "0.5",
            ],
        );
        ptp(
            d,
            &[
                "compare-runs",
                "run",
                "run-ptp",
                "--names",
                "vlm,ptp",
                "--reps",
                "50",
                "--out",
                "compare",
            ],
        );
        let server = Server::start(
            &d.join("ptp-data"),
            &[
                "--per-step",
                "3",
                "--ecdf",
                d.join("export/ecdf.json").to_str().unwrap(),
            ],
        );
        let token = add_account(&d.join("ptp-data"), "dora", "annotator");
        Fixture {
            pool_header: first_line(&d.join("export/pool.csv")),
            excluded_header: first_line(&d.join("export/excluded.csv")),
            adjudications_header: first_line(&d.join("adjudications.csv")),
            replay: d.join("replay"),
            ablate: d.join("ablate"),
            compare: d.join("compare"),
            dir,
            import,
            status,
            agreement,
            manifest,
            server,
            token,
            reviewer_token,
        }
    }

    /// A file the fixture's commands wrote, as text.
    fn written(&self, folder: &Path, file: &str) -> String {
        std::fs::read_to_string(folder.join(file)).unwrap()
    }

    /// A JSON file the fixture's commands wrote.
    fn written_json(&self, folder: &Path, file: &str) -> Value {
        serde_json::from_str(&self.written(folder, file)).expect("the binary writes JSON")
    }

    async fn api(&self, method: reqwest::Method, path: &str, body: Option<&str>) -> (u16, Value) {
        self.api_as(&self.token, method, path, body).await
    }

    async fn api_as(
        &self,
        token: &str,
        method: reqwest::Method,
        path: &str,
        body: Option<&str>,
    ) -> (u16, Value) {
        let mut req = reqwest::Client::new()
            .request(method, format!("{}{path}", self.server.base))
            .bearer_auth(token);
        if let Some(b) = body {
            req = req
                .header("Content-Type", "application/json")
                .body(b.to_string());
        }
        let res = req.send().await.expect("request");
        let status = res.status().as_u16();
        let text = res.text().await.unwrap();
        (
            status,
            serde_json::from_str(&text).unwrap_or(Value::String(text)),
        )
    }
}

/// The key paths of a JSON value (`a.b`, `list[].c`); the objects at `maps` (paths) are maps
/// keyed by data, so their keys become `*`.
fn shape(v: &Value, path: &str, maps: &[&str], out: &mut BTreeSet<String>) {
    match v {
        Value::Object(m) => {
            let is_map = maps.contains(&path);
            for (k, v) in m {
                let p = match (path.is_empty(), is_map) {
                    (_, true) => format!("{path}.*"),
                    (true, false) => k.clone(),
                    (false, false) => format!("{path}.{k}"),
                };
                out.insert(p.clone());
                shape(v, &p, maps, out);
            }
        }
        Value::Array(a) => {
            for v in a {
                shape(v, &format!("{path}[]"), maps, out);
            }
        }
        _ => {}
    }
}

/// `Ok` when the example has exactly the key paths of what the binary wrote.
fn same_shape(example: &Value, real: &Value, maps: &[&str]) -> Result<(), String> {
    let (mut a, mut b) = (BTreeSet::new(), BTreeSet::new());
    shape(example, "", maps, &mut a);
    shape(real, "", maps, &mut b);
    if a == b {
        return Ok(());
    }
    Err(format!(
        "not the shape the binary writes: only in the example {:?}; missing from it {:?}",
        a.difference(&b).collect::<Vec<_>>(),
        b.difference(&a).collect::<Vec<_>>()
    ))
}

/// `Ok` when every key path of the example is one the binary writes and the example has every
/// top-level key: for outputs too long to show whole, so a cut example still cannot name a
/// field that does not exist, or leave out a section.
fn shape_within(example: &Value, real: &Value) -> Result<(), String> {
    let (mut a, mut b) = (BTreeSet::new(), BTreeSet::new());
    shape(example, "", &[], &mut a);
    shape(real, "", &[], &mut b);
    let unknown: Vec<&String> = a.difference(&b).collect();
    let top_missing: Vec<&String> = b
        .iter()
        .filter(|p| !p.contains(['.', '[']) && !a.contains(*p))
        .collect();
    if unknown.is_empty() && top_missing.is_empty() {
        return Ok(());
    }
    Err(format!(
        "not within what the binary writes: unknown key paths {unknown:?}; top-level keys missing {top_missing:?}"
    ))
}

/// `Ok` when the block's header names columns of `real_header` in the file's order (a cut of
/// the file's columns) and each row has as many fields as that header.
fn columns_within(text: &str, real_header: &str) -> Result<(), String> {
    let real: Vec<&str> = real_header.split(',').collect();
    let header = text.lines().next().unwrap_or("");
    let mut at = 0;
    for col in header.split(',') {
        match real[at..].iter().position(|c| *c == col) {
            Some(i) => at += i + 1,
            None if real.contains(&col) => {
                return Err(format!("column {col:?} is out of the file's order"));
            }
            None => return Err(format!("the binary writes no column {col:?}")),
        }
    }
    let n = header.split(',').count();
    let mut r = csv::ReaderBuilder::new().from_reader(text.as_bytes());
    for rec in r.records() {
        let rec = rec.map_err(|e| e.to_string())?;
        if rec.len() != n {
            return Err(format!("a row of {} fields: {rec:?}", rec.len()));
        }
    }
    Ok(())
}

/// The JSON values of a block, one after the other (one per line, or wrapped over lines), as
/// the text slices they were read from.
fn json_values(text: &str) -> Result<Vec<&str>, String> {
    let mut out = Vec::new();
    let mut stream = serde_json::Deserializer::from_str(text).into_iter::<serde::de::IgnoredAny>();
    let mut start = 0;
    while let Some(v) = stream.next() {
        v.map_err(|e| format!("not JSON: {e}"))?;
        let end = stream.byte_offset();
        out.push(text[start..end].trim());
        start = end;
    }
    Ok(out)
}

/// `key=value` attributes after an example's kind.
fn attrs(rest: &str) -> BTreeMap<&str, &str> {
    rest.split_whitespace()
        .filter_map(|a| a.split_once('='))
        .collect()
}

/// Input lines each followed by the `→ ` lines of what the reader says about them.
fn refusal_pairs(text: &str) -> Result<Vec<(String, Vec<String>)>, String> {
    let mut pairs: Vec<(String, Vec<String>)> = Vec::new();
    for line in text.lines().filter(|l| !l.trim().is_empty()) {
        match line.strip_prefix("→ ") {
            Some(m) => pairs
                .last_mut()
                .ok_or("a `→` line before any input")?
                .1
                .push(m.to_string()),
            None => pairs.push((line.to_string(), Vec::new())),
        }
    }
    if let Some((input, _)) = pairs.iter().find(|(_, m)| m.is_empty()) {
        return Err(format!("no `→` message after {input}"));
    }
    Ok(pairs)
}

/// Every input of a refusal list whose messages differ from what `refuse` says about it.
fn check_refusals(text: &str, refuse: impl Fn(&str) -> Vec<String>) -> Result<(), String> {
    let mut wrong = Vec::new();
    for (input, want) in refusal_pairs(text)? {
        let got = refuse(&input);
        if got != want {
            wrong.push(format!(
                "{input}\n    the code says:\n      {}\n    the page says:\n      {}",
                got.join("\n      "),
                want.join("\n      ")
            ));
        }
    }
    if wrong.is_empty() {
        Ok(())
    } else {
        Err(wrong.join("\n"))
    }
}

/// What one page's examples carry from block to block.
#[derive(Default)]
struct PageState {
    ecdf: Option<Ecdf>,
    answers: Option<Vec<(String, Value)>>,
    refused_labels: Option<String>,
    put_answer: Option<Value>,
}

fn pool_of(a: &BTreeMap<&str, &str>, state: &PageState) -> Result<Ecdf, String> {
    match a.get("pool") {
        Some(p) => {
            let scores: Result<Vec<f64>, _> = p.split(',').map(str::parse).collect();
            Ecdf::from_scores(scores.map_err(|_| format!("pool={p}: not numbers"))?)
                .map_err(|e| e.to_string())
        }
        None => state
            .ecdf
            .clone()
            .ok_or_else(|| "no pool=… and no ecdf.json example before it on the page".to_string()),
    }
}

fn prune_one(ecdf: &Ecdf, alpha: Alpha, on_empty: OnEmpty, line: &str) -> Result<String, String> {
    let step = parse_step(line).map_err(|e| e.to_string())?;
    answer(
        ecdf,
        alpha,
        on_empty,
        &step,
        ImageAccess::Files(Path::new(".")),
        &mut Scratch::default(),
        |o| serde_json::to_string(o).expect("an answer serialises"),
    )
    .map_err(|e| e.to_string())
}

/// Checks one marked example block. The kinds:
///
/// - `run.json`, `episode.json`, `ecdf.json`: the run format's and the ECDF's readers accept it
///   (an `ecdf.json` is also the pool of the page's later `prune-line`s);
/// - `occupancy`: each value is a step's `occupancy` the run format accepts;
/// - `prune-line [pool=…] [alpha=…] [on-empty=…]`: each value is a step `prune` answers;
///   `prune-answer`: the answers to the `prune-line` before it, exactly;
/// - `prune-refusals`, `ecdf-refusals`, `run.json-refusals`, `episode-refusals` (as a folder
///   `e1`): each input line is refused with exactly the `→` lines under it;
/// - `labels.csv`: `ptp-calib labels import` takes it; `labels.csv refused`: it refuses it with
///   exactly the next block's `problems`;
/// - `pool.csv`, `excluded.csv`, `adjudications.csv`: the header the binary writes, and every
///   row as many fields;
/// - `import.json`, `status.json`, `agreement.json`, `manifest.json`: the key paths of what the
///   binary prints;
/// - `replay-steps.csv`, `ablate-results.csv`, `compare-results.csv`, `compare-episodes.csv`: the
///   header of the file the command wrote on the fixture, and every row as many fields;
///   `replay-results.csv columns`: a cut of that file's columns, in its order;
/// - `compare-summary.json`: the key paths of the `summary.json` `compare-runs` wrote;
///   `eval-summary.json`: only key paths `replay`'s `summary.json` has, and all its top-level
///   keys (a cut example);
/// - `api-next`, `api-step`, `api-progress` (an annotator), `api-progress-reviewer` (an
///   adjudicator): the key paths of the server's answers;
///   `api-labels`: the server saves it (200), and `api-put` has the key paths of that answer;
///   `api-error`: an `error` sentence and at most a `field`.
async fn check_example(
    kind: &str,
    rest: &str,
    text: &str,
    fx: &Fixture,
    state: &mut PageState,
) -> Result<(), String> {
    let a = attrs(rest);
    let csv_header = |want: &str| -> Result<(), String> {
        let mut lines = text.lines();
        let header = lines.next().unwrap_or("");
        if header != want {
            return Err(format!("header {header:?}, the binary writes {want:?}"));
        }
        let n = want.split(',').count();
        let mut r = csv::ReaderBuilder::new().from_reader(text.as_bytes());
        for rec in r.records() {
            let rec = rec.map_err(|e| e.to_string())?;
            if rec.len() != n {
                return Err(format!("a row of {} fields: {rec:?}", rec.len()));
            }
        }
        Ok(())
    };
    let parse = || serde_json::from_str::<Value>(text).map_err(|e| format!("not JSON: {e}"));
    match kind {
        "run.json" => parse_run_json(text)
            .map(|_| ())
            .map_err(|p| format!("{p:?}")),
        "episode.json" => {
            let id = parse()?["episode_id"].as_str().unwrap_or("e1").to_string();
            parse_episode(&id, text).map(|_| ()).map_err(|p| {
                p.iter()
                    .map(|p| p.to_string())
                    .collect::<Vec<_>>()
                    .join("\n")
            })
        }
        "occupancy" => {
            for v in json_values(text)? {
                let ep = format!(
                    r#"{{"episode_id": "e1", "question": "q", "steps": [{{"step": 0, "occupancy": {v},
                       "frontiers": [{{"id": "A", "image": "a.png", "logit": 1}}]}}]}}"#
                );
                parse_episode("e1", &ep).map_err(|p| format!("{v}: {p:?}"))?;
            }
            Ok(())
        }
        "ecdf.json" => {
            let (e, _) = Ecdf::from_artifact_json(text).map_err(|e| e.to_string())?;
            state.ecdf = Some(e);
            Ok(())
        }
        "prune-line" => {
            let ecdf = pool_of(&a, state)?;
            let alpha = Alpha::new(
                a.get("alpha")
                    .map_or(Ok(0.5), |x| x.parse())
                    .map_err(|_| "alpha=?")?,
            )
            .map_err(|e| e.to_string())?;
            let on_empty: OnEmpty = a.get("on-empty").copied().unwrap_or("keep-all").parse()?;
            let mut answers = Vec::new();
            for line in json_values(text)? {
                let out =
                    prune_one(&ecdf, alpha, on_empty, line).map_err(|e| format!("{line}: {e}"))?;
                let v = serde_json::from_str(&out).expect("an answer is JSON");
                answers.push((out, v));
            }
            state.answers = Some(answers);
            Ok(())
        }
        "prune-answer" => {
            let want = state
                .answers
                .take()
                .ok_or("no prune-line example before it")?;
            let got: Vec<Value> = json_values(text)?
                .into_iter()
                .map(|v| serde_json::from_str(v).expect("read as JSON above"))
                .collect();
            if got.iter().eq(want.iter().map(|(_, v)| v)) {
                Ok(())
            } else {
                let lines: Vec<&str> = want.iter().map(|(s, _)| s.as_str()).collect();
                Err(format!("the code answers:\n{}", lines.join("\n")))
            }
        }
        "prune-refusals" => {
            let ecdf = pool_of(&a, state)
                .unwrap_or_else(|_| Ecdf::from_scores(vec![0.1, 0.5]).expect("a pool"));
            check_refusals(text, |input| {
                match prune_one(&ecdf, Alpha::new(0.5).expect("α"), OnEmpty::KeepAll, input) {
                    Ok(out) => vec![format!("(answered) {out}")],
                    Err(e) => vec![e],
                }
            })
        }
        "ecdf-refusals" => check_refusals(text, |input| match Ecdf::from_artifact_json(input) {
            Ok(_) => vec!["(accepted)".to_string()],
            Err(e) => vec![e.to_string()],
        }),
        "run.json-refusals" => check_refusals(text, |input| match parse_run_json(input) {
            Ok(_) => vec!["(accepted)".to_string()],
            Err(p) => p.iter().map(|p| p.to_string()).collect(),
        }),
        "episode-refusals" => check_refusals(text, |input| match parse_episode("e1", input) {
            Ok(_) => vec!["(accepted)".to_string()],
            Err(p) => p.iter().map(|p| p.to_string()).collect(),
        }),
        "labels.csv" => {
            // `labels import` of the block, as `labels.csv` in the fixture's folder (so its
            // messages name the file as the page does).
            std::fs::write(fx.dir.path().join("labels.csv"), text).unwrap();
            let out = Command::new(bin())
                .args(["labels", "import", "labels.csv"])
                .current_dir(fx.dir.path())
                .env_remove("PTP_DATA")
                .output()
                .unwrap();
            let said = String::from_utf8_lossy(&out.stderr).trim_end().to_string();
            match (rest.trim() == "refused", out.status.success()) {
                (false, true) => Ok(()),
                (false, false) => Err(said),
                (true, true) => Err("imported; the page says it is refused".into()),
                (true, false) => {
                    state.refused_labels = Some(said);
                    Ok(())
                }
            }
        }
        "problems" => {
            let got = state
                .refused_labels
                .take()
                .ok_or("no refused example before it")?;
            if got == text.trim_end() {
                Ok(())
            } else {
                Err(format!("the binary says:\n{got}"))
            }
        }
        "pool.csv" => csv_header(&fx.pool_header),
        "excluded.csv" => csv_header(&fx.excluded_header),
        "adjudications.csv" => csv_header(&fx.adjudications_header),
        "agreement.csv" => csv_header(&ptp_calib::web::agreement::CSV_HEADER.join(",")),
        "replay-results.csv" if rest.trim() == "columns" => {
            columns_within(text, &first_line(&fx.replay.join("results.csv")))
        }
        "replay-steps.csv" => csv_header(&first_line(&fx.replay.join("steps.csv"))),
        "ablate-results.csv" => csv_header(&first_line(&fx.ablate.join("results.csv"))),
        "eval-summary.json" => {
            shape_within(&parse()?, &fx.written_json(&fx.replay, "summary.json"))
        }
        "compare-results.csv" => csv_header(&first_line(&fx.compare.join("results.csv"))),
        "compare-episodes.csv" => csv_header(&first_line(&fx.compare.join("episodes.csv"))),
        "compare-summary.json" => same_shape(
            &parse()?,
            &fx.written_json(&fx.compare, "summary.json"),
            &[],
        ),
        "import.json" => same_shape(&parse()?, &fx.import, &[]),
        "status.json" => same_shape(&parse()?, &fx.status, &[]),
        "agreement.json" => same_shape(&parse()?, &fx.agreement, &["by_category"]),
        "manifest.json" => same_shape(&parse()?, &fx.manifest, &[]),
        "api-next" => {
            let (code, real) = fx.api(reqwest::Method::GET, "/api/next", None).await;
            if code != 200 || real["step_id"].is_null() {
                return Err(format!("the server answered {code} {real}"));
            }
            same_shape(&parse()?, &real, &[])
        }
        "api-step" => {
            // Saved once, so that `labels` has entries as in the example.
            let (_, next) = fx.api(reqwest::Method::GET, "/api/next", None).await;
            let put = format!("/api/steps/{}/labels", next["step_id"]);
            let (code, saved) = fx
                .api(
                    reqwest::Method::PUT,
                    &put,
                    Some(r#"{"bad": ["A"], "unsure": ["A"]}"#),
                )
                .await;
            if code != 200 {
                return Err(format!("the server answered {code} {saved} to a save"));
            }
            let (code, real) = fx
                .api(
                    reqwest::Method::GET,
                    &format!("/api/steps/{}", next["step_id"]),
                    None,
                )
                .await;
            if code != 200 {
                return Err(format!("the server answered {code} {real}"));
            }
            same_shape(&parse()?, &real, &["labels"])
        }
        "api-labels" => {
            let (_, next) = fx.api(reqwest::Method::GET, "/api/next", None).await;
            let (code, real) = fx
                .api(
                    reqwest::Method::PUT,
                    &format!("/api/steps/{}/labels", next["step_id"]),
                    Some(text),
                )
                .await;
            if code != 200 {
                return Err(format!("the server answered {code} {real}"));
            }
            state.put_answer = Some(real);
            Ok(())
        }
        "api-put" => {
            let real = state
                .put_answer
                .take()
                .ok_or("no api-labels example before it")?;
            same_shape(&parse()?, &real, &["labels"])
        }
        "api-progress" | "api-progress-reviewer" => {
            let token = if kind == "api-progress" {
                &fx.token
            } else {
                &fx.reviewer_token
            };
            let (code, real) = fx
                .api_as(token, reqwest::Method::GET, "/api/progress", None)
                .await;
            if code != 200 {
                return Err(format!("the server answered {code} {real}"));
            }
            same_shape(&parse()?, &real, &[])
        }
        "api-error" => {
            let v = parse()?;
            let o = v.as_object().ok_or("not an object")?;
            let ok = o
                .get("error")
                .and_then(Value::as_str)
                .is_some_and(|e| !e.is_empty())
                && o.keys().all(|k| k == "error" || k == "field");
            if ok {
                Ok(())
            } else {
                Err("an error body is {\"error\": \"…\"} with at most a \"field\"".into())
            }
        }
        other => Err(format!("unknown example kind {other:?}")),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn format_examples_parse_with_the_readers() {
    let fx = Fixture::new();
    let mut files = Vec::new();
    md_files(&repo().join("docs/src"), &mut files);
    files.sort();
    let mut problems = Vec::new();
    let mut checked: BTreeMap<String, usize> = BTreeMap::new();
    for file in &files {
        let name = repo_relative(file).unwrap();
        let (blocks, _) = parse_markdown(&std::fs::read_to_string(file).unwrap());
        let mut state = PageState::default();
        for b in &blocks {
            let example = marker_reason(&b.marker, "example:");
            let Some(example) = example else {
                let first = b.info.split_whitespace().next().unwrap_or("");
                if EXAMPLE_PAGES.contains(&name.as_str())
                    && matches!(first, "json" | "csv")
                    && marker_reason(&b.marker, "not checked:").is_none_or(str::is_empty)
                {
                    problems.push(format!(
                        "{name}:{}: a {first} block without `<!-- example: KIND -->` (or `<!-- not checked: REASON -->`)",
                        b.line
                    ));
                }
                continue;
            };
            let (kind, rest) = example.split_once(' ').unwrap_or((example, ""));
            *checked.entry(kind.to_string()).or_default() += 1;
            if let Err(e) = check_example(kind, rest, &b.text, &fx, &mut state).await {
                problems.push(format!("{name}:{}: example {kind}: {e}", b.line));
            }
        }
        if state.answers.is_some() && name.ends_with("method.md") {
            // Every worked prune example of the method page is followed by its answer.
            problems.push(format!(
                "{name}: a prune-line example without its prune-answer"
            ));
        }
    }
    assert!(problems.is_empty(), "{}", problems.join("\n\n"));
    for kind in [
        "episode.json",
        "ecdf.json",
        "prune-line",
        "prune-answer",
        "prune-refusals",
        "labels.csv",
        "manifest.json",
        "api-labels",
        "api-progress-reviewer",
        "replay-steps.csv",
        "eval-summary.json",
        "compare-summary.json",
        "compare-results.csv",
    ] {
        assert!(
            checked.contains_key(kind),
            "no {kind} example was checked: {checked:?}"
        );
    }
}
