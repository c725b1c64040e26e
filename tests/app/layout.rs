//! The storage boundary holds: no file outside `src/store/` names either SQLite library, the
//! tests reach the database only through the store, and inside the store one library runs the
//! statements (sqlx only migrates the schema).

use std::path::{Path, PathBuf};

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for entry in std::fs::read_dir(dir).unwrap() {
        let p = entry.unwrap().path();
        if p.is_dir() {
            rust_files(&p, out);
        } else if p.extension().is_some_and(|e| e == "rs") {
            out.push(p);
        }
    }
}

#[test]
fn sql_libraries_are_named_only_inside_src_store() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let store = root.join("src").join("store");
    let mut files = Vec::new();
    rust_files(&root.join("src"), &mut files);
    rust_files(&root.join("tests"), &mut files);
    rust_files(&root.join("benches"), &mut files);
    assert!(files.len() > 50, "found only {} files", files.len());
    // Spelt in two halves so this file does not match itself.
    let names = [["sq", "lx::"].concat(), ["rusq", "lite::"].concat()];
    let mut offenders = Vec::new();
    for f in files.iter().filter(|f| !f.starts_with(&store)) {
        let text = std::fs::read_to_string(f).unwrap();
        for (i, line) in text.lines().enumerate() {
            if names.iter().any(|n| line.contains(n.as_str())) {
                offenders.push(format!("{}:{}: {line}", f.display(), i + 1));
            }
        }
    }
    assert!(offenders.is_empty(), "{}", offenders.join("\n"));
}

/// One way to the database: the migration code (`src/store/migrate.rs`) is the only file whose
/// code names sqlx, and it does not name rusqlite; no file's code names both. Comments may
/// mention either (they explain the choice).
#[test]
fn sqlx_is_named_only_by_the_migration_code_and_never_beside_rusqlite() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let migrations = root.join("src").join("store").join("migrate.rs");
    let mut files = Vec::new();
    rust_files(&root.join("src"), &mut files);
    rust_files(&root.join("tests"), &mut files);
    rust_files(&root.join("benches"), &mut files);
    assert!(files.contains(&migrations), "no {}", migrations.display());
    let (one, other) = (["sq", "lx"].concat(), ["rusq", "lite"].concat());
    let this = root.join("tests").join("app").join("layout.rs");
    let mut offenders = Vec::new();
    for f in files.iter().filter(|f| **f != this) {
        let text = std::fs::read_to_string(f).unwrap();
        let code: Vec<(usize, &str)> = text
            .lines()
            .enumerate()
            .filter(|(_, l)| !l.trim_start().starts_with("//"))
            .collect();
        let names = |word: &str| {
            code.iter()
                .filter(|(_, l)| {
                    l.match_indices(word).any(|(i, _)| {
                        let before = l[..i].chars().next_back();
                        let after = l[i + word.len()..].chars().next();
                        !before.is_some_and(|c| c.is_alphanumeric())
                            && !after.is_some_and(|c| c.is_alphanumeric())
                    })
                })
                .map(|(i, l)| format!("{}:{}: {l}", f.display(), i + 1))
                .collect::<Vec<_>>()
        };
        let (s, r) = (names(&one), names(&other));
        if *f == migrations {
            assert!(!s.is_empty(), "the migration code no longer names sqlx?");
            offenders.extend(r);
        } else {
            offenders.extend(s);
        }
    }
    assert!(offenders.is_empty(), "{}", offenders.join("\n"));
}

/// The store's functions answer with the store's own error types: no code in `src/store/`
/// names anyhow (which stays in the commands and `main.rs`).
#[test]
fn the_store_returns_its_own_errors_never_anyhow() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut files = Vec::new();
    rust_files(&root.join("src").join("store"), &mut files);
    assert!(files.len() > 10, "found only {} files", files.len());
    let word = ["any", "how"].concat();
    let mut offenders = Vec::new();
    for f in &files {
        let text = std::fs::read_to_string(f).unwrap();
        for (i, line) in text.lines().enumerate() {
            if !line.trim_start().starts_with("//") && line.contains(word.as_str()) {
                offenders.push(format!("{}:{}: {line}", f.display(), i + 1));
            }
        }
    }
    assert!(offenders.is_empty(), "{}", offenders.join("\n"));
}
