//! Tests of the suite and the repository itself (issue 16): a skipped test is reported as
//! ignored, never as passed; a landed migration is never edited.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

fn repo() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

fn on_path(names: &[&str]) -> bool {
    std::env::var_os("PATH").is_some_and(|p| {
        std::env::split_paths(&p).any(|d| names.iter().any(|n| d.join(n).is_file()))
    })
}

/// `build.rs` decided at compile time which outside tools exist; that decision must still be
/// true when the tests run (a stale one would silently ignore tests that could run, or let them
/// return early as "passed").
#[test]
fn tool_detection_matches_this_machine() {
    let browser =
        on_path(&["chromium", "chromium-browser", "google-chrome"]) && on_path(&["chromedriver"]);
    let required = |v: &str| std::env::var(v).as_deref() == Ok("required");
    if cfg!(ptp_no_browser) {
        assert!(
            !browser,
            "chromium and chromedriver are installed but build.rs did not see them: `touch build.rs`"
        );
        assert!(
            !required("PTP_BROWSER_TESTS"),
            "PTP_BROWSER_TESTS=required yet browser tests are ignored"
        );
    }
    if cfg!(ptp_no_python) {
        let numpy = std::process::Command::new("python3")
            .args(["-c", "import numpy"])
            .output()
            .is_ok_and(|o| o.status.success());
        assert!(
            !numpy,
            "numpy is installed but build.rs did not see it: `touch build.rs`"
        );
        assert!(
            !required("PTP_PYTHON_TESTS"),
            "PTP_PYTHON_TESTS=required yet python tests are ignored"
        );
    }
}

/// Every test that can skip for a missing tool carries the `cfg_attr(..., ignore)` that makes
/// cargo report the skip: a test calling `driver()` needs `ptp_no_browser`, one running
/// `python3` needs `ptp_no_python`.
#[test]
fn every_skippable_test_is_reported_as_ignored() {
    let dir = repo().join("tests/app");
    let mut missing = Vec::new();
    for entry in std::fs::read_dir(&dir).unwrap() {
        let path = entry.unwrap().path();
        // This file names the markers it looks for without being such a test.
        if path.extension().is_none_or(|e| e != "rs") || path.ends_with("suite.rs") {
            continue;
        }
        let text = std::fs::read_to_string(&path).unwrap();
        let lines: Vec<&str> = text.lines().collect();
        for (i, line) in lines.iter().enumerate() {
            let t = line.trim_start();
            if !(t.starts_with("fn ")
                || t.starts_with("async fn ")
                || t.starts_with("pub async fn "))
            {
                continue;
            }
            // The function's attributes: the lines above it up to the previous blank line.
            let attrs: Vec<&str> = lines[..i]
                .iter()
                .rev()
                .take_while(|l| !l.trim().is_empty() && !l.trim_start().starts_with("//"))
                .copied()
                .collect();
            if !attrs
                .iter()
                .any(|a| a.contains("#[test]") || a.contains("#[tokio::test"))
            {
                continue;
            }
            // The body: up to the next line that closes a function at this indentation.
            let indent = line.len() - t.len();
            let close = format!("{}}}", " ".repeat(indent));
            let body: Vec<&str> = lines[i..]
                .iter()
                .take_while(|l| **l != close)
                .copied()
                .collect();
            let body = body.join("\n");
            let attrs = attrs.join("\n");
            let name = t.split('(').next().unwrap_or(t);
            if body.contains("driver()") && !attrs.contains("ptp_no_browser") {
                missing.push(format!("{}: {name} (browser)", path.display()));
            }
            if body.contains("\"python3\"") && !attrs.contains("ptp_no_python") {
                missing.push(format!("{}: {name} (python)", path.display()));
            }
        }
    }
    assert!(
        missing.is_empty(),
        "tests that skip without being reported as ignored:\n{}",
        missing.join("\n")
    );
}

fn sha256_hex(bytes: &[u8]) -> String {
    use sha2::Digest;
    hex::encode(sha2::Sha256::digest(bytes))
}

/// Landed migrations are never edited: each one's SHA-256 is kept in
/// `tests/landed-migrations.sha256`; a new migration is numbered after every landed one and is
/// added to the list when it lands (the test names the line to add).
#[test]
fn landed_migrations_are_never_edited() {
    let list = std::fs::read_to_string(repo().join("tests/landed-migrations.sha256")).unwrap();
    let landed: BTreeMap<String, String> = list
        .lines()
        .filter(|l| !l.trim().is_empty())
        .map(|l| {
            let (hash, name) = l.split_once("  ").expect("`HASH  NAME` lines");
            (name.to_string(), hash.to_string())
        })
        .collect();
    let dir: PathBuf = repo().join("migrations");
    let mut present = BTreeMap::new();
    for entry in std::fs::read_dir(&dir).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().is_some_and(|e| e == "sql") {
            let name = path.file_name().unwrap().to_string_lossy().to_string();
            present.insert(name, sha256_hex(&std::fs::read(&path).unwrap()));
        }
    }
    for (name, hash) in &landed {
        match present.get(name) {
            None => panic!("landed migration {name} was removed"),
            Some(h) => assert_eq!(
                h, hash,
                "landed migration {name} was edited: put the change in a new numbered migration"
            ),
        }
    }
    let number = |n: &str| n.split('_').next().unwrap().parse::<u32>().unwrap();
    let last_landed = landed.keys().map(|n| number(n)).max().unwrap_or(0);
    if let Some((name, hash)) = present.iter().find(|(n, _)| !landed.contains_key(*n)) {
        assert!(
            number(name) > last_landed,
            "new migration {name} is numbered before a landed one ({last_landed})"
        );
        panic!(
            "migration {name} is not in tests/landed-migrations.sha256: when it lands, add\n{hash}  {name}"
        );
    }
}
