//! Backups, restores and integrity checks of a data folder (docs: operations).
//!
//! A backup is a folder: `ptp.sqlite` (a consistent online snapshot made with `VACUUM INTO`,
//! safe while the server writes), the image store (`images/`, `thumbs/`), and `manifest.json`
//! listing the SHA-256 of every file. Images are content-addressed and never change once
//! written, and a row only references an image whose file was written before the row's commit,
//! so copying the files after the snapshot always covers every image the snapshot references.

use crate::atomic::AtomicDir;
use crate::store::{DB_FILE, DataDir, Store, StoreError};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// `manifest.json` of a backup.
#[derive(Debug, Serialize, Deserialize)]
pub struct Manifest {
    /// Always `"ptp-backup"`.
    pub format: String,
    /// Always 1.
    pub version: u32,
    /// The tool that wrote it.
    pub tool: String,
    /// When it was written (RFC 3339).
    pub created_at: String,
    /// Relative path → SHA-256 of every file in the backup but the manifest.
    pub files: BTreeMap<String, String>,
}

/// An I/O error under a message naming what was done to which path.
fn io(what: &str, path: &Path) -> impl FnOnce(std::io::Error) -> StoreError {
    let what = format!("cannot {what} {}", path.display());
    move |e| StoreError::failed(what, e)
}

fn sha256_file(path: &Path) -> Result<String, StoreError> {
    let bytes = std::fs::read(path).map_err(io("read", path))?;
    Ok(hex::encode(Sha256::digest(&bytes)))
}

/// Copies `src` to `dst`, creating `dst`'s folder.
fn copy(src: &Path, dst: &Path) -> Result<(), StoreError> {
    let parent = dst.parent().expect("a file in a folder");
    std::fs::create_dir_all(parent).map_err(io("create", parent))?;
    std::fs::copy(src, dst).map_err(io("copy", src))?;
    Ok(())
}

fn files_under(root: &Path, sub: &str) -> Result<Vec<PathBuf>, StoreError> {
    let mut out = Vec::new();
    let dir = root.join(sub);
    if !dir.exists() {
        return Ok(out);
    }
    let mut stack = vec![dir];
    while let Some(d) = stack.pop() {
        for entry in std::fs::read_dir(&d).map_err(io("list", &d))? {
            let entry = entry.map_err(io("list", &d))?;
            let p = entry.path();
            if entry.file_type().map_err(io("read", &p))?.is_dir() {
                stack.push(p);
            } else {
                out.push(p);
            }
        }
    }
    out.sort();
    Ok(out)
}

/// Backups, restores and checks.
impl Store {
    /// Writes a backup of the open store into `out` (which must not exist), atomically.
    pub async fn backup(&self, out: &Path) -> Result<Manifest, StoreError> {
        backup(self, out).await
    }

    /// Restores a backup into `data` (absent or empty); see [`restore`].
    pub async fn restore(backup: &Path, data: &DataDir) -> Result<usize, StoreError> {
        restore(backup, data).await
    }

    /// Checks the database and every stored image; see [`check`].
    pub async fn check(&self) -> Result<Vec<Problem>, StoreError> {
        check(self).await
    }
}

/// Writes a backup of the open store into `out` (which must not exist), atomically.
async fn backup(store: &Store, out: &Path) -> Result<Manifest, StoreError> {
    let data = store.data();
    let dir = AtomicDir::create(out).map_err(StoreError::outside)?;
    let db = dir.join(DB_FILE);
    let db_str = db
        .to_str()
        .ok_or_else(|| {
            StoreError::refused(format!("{}: backup path is not valid UTF-8", db.display()))
        })?
        .to_string();
    // A read connection of the engine, outside a transaction: `VACUUM INTO` reads one
    // consistent snapshot of its own and never blocks the writer.
    store
        .engine()
        .read_unscoped(move |c| {
            c.execute("VACUUM INTO ?", [db_str])
                .map_err(StoreError::from)
        })
        .await
        .map_err(|e| e.context("VACUUM INTO failed"))?;
    let mut files = BTreeMap::new();
    files.insert(DB_FILE.to_string(), sha256_file(&db)?);
    for sub in ["images", "thumbs"] {
        for src in files_under(data.root(), sub)? {
            let rel = src
                .strip_prefix(data.root())
                .expect("under root")
                .to_string_lossy()
                .replace('\\', "/");
            let dst = dir.path().join(&rel);
            copy(&src, &dst)?;
            files.insert(rel, sha256_file(&dst)?);
        }
    }
    let manifest = Manifest {
        format: "ptp-backup".into(),
        version: 1,
        tool: crate::provenance::tool_name(),
        created_at: crate::provenance::now_rfc3339(),
        files,
    };
    let path = dir.join("manifest.json");
    let json = serde_json::to_vec_pretty(&manifest).expect("a manifest serialises");
    std::fs::write(&path, json).map_err(io("write", &path))?;
    dir.commit().map_err(StoreError::outside)?;
    Ok(manifest)
}

/// Restores a backup into `data`, which must be absent or an empty folder. Every file is
/// checked against the manifest first; nothing is written unless all match.
async fn restore(backup: &Path, data: &DataDir) -> Result<usize, StoreError> {
    let text = std::fs::read_to_string(backup.join("manifest.json")).map_err(|e| {
        StoreError::failed(
            format!(
                "{}: no manifest.json (not a ptp-calib backup?)",
                backup.display()
            ),
            e,
        )
    })?;
    let manifest: Manifest = serde_json::from_str(&text).map_err(|e| {
        StoreError::failed(
            format!("{}/manifest.json: not a backup manifest", backup.display()),
            e,
        )
    })?;
    if manifest.format != "ptp-backup" || manifest.version != 1 {
        return Err(StoreError::refused(format!(
            "{}/manifest.json: format {:?} version {} is not a ptp-calib backup v1",
            backup.display(),
            manifest.format,
            manifest.version
        )));
    }
    if !manifest.files.contains_key(DB_FILE) {
        return Err(StoreError::refused(format!(
            "{}/manifest.json: lists no {DB_FILE}",
            backup.display()
        )));
    }
    let root = data.root();
    if root.exists() {
        let empty = std::fs::read_dir(root)
            .map_err(io("read", root))?
            .next()
            .is_none();
        if !empty {
            return Err(StoreError::refused(format!(
                "{}: the data folder is not empty; restore only into an empty or new folder",
                root.display()
            )));
        }
        std::fs::remove_dir(root).map_err(io("replace empty", root))?;
    }
    let dir = AtomicDir::create(root).map_err(StoreError::outside)?;
    for (rel, sha) in &manifest.files {
        if rel.split('/').any(|p| p == ".." || p.is_empty()) || rel.starts_with('/') {
            return Err(StoreError::refused(format!(
                "{}/manifest.json: unsafe path {rel:?}",
                backup.display()
            )));
        }
        let src = backup.join(rel);
        let got = sha256_file(&src)?;
        if &got != sha {
            return Err(StoreError::refused(format!(
                "{}: SHA-256 {got} does not match the manifest's {sha}; the backup is damaged",
                src.display()
            )));
        }
        copy(&src, &dir.path().join(rel))?;
    }
    dir.commit().map_err(StoreError::outside)?;
    // Open once so the schema is brought up to date and WAL mode is set.
    let store = Store::open(data).await?;
    store.close().await;
    Ok(manifest.files.len())
}

/// One problem found by [`check`].
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Problem {
    /// What kind of problem (`integrity`, `foreign_key`, `image_missing`, `image_hash`, ...).
    pub kind: String,
    /// Human-readable detail.
    pub detail: String,
}

/// Checks the database (`integrity_check`, `foreign_key_check`) and every stored image and
/// thumbnail against its hash. An empty list means all is well.
async fn check(store: &Store) -> Result<Vec<Problem>, StoreError> {
    let data = store.data();
    let mut problems = Vec::new();
    // One read transaction: the checks and the image list see the same snapshot.
    type Rows = (
        Vec<String>,
        Vec<(String, i64, String, i64)>,
        Vec<(String, Option<String>)>,
    );
    let (rows, fk, images): Rows = store
        .read(|c| {
            let integrity = c
                .prepare("PRAGMA integrity_check")?
                .query_map([], |r| r.get(0))?
                .collect::<rusqlite::Result<_>>()?;
            let fk = c
                .prepare("PRAGMA foreign_key_check")?
                .query_map([], |r| Ok((r.get(0)?, r.get(1)?, r.get(2)?, r.get(3)?)))?
                .collect::<rusqlite::Result<_>>()?;
            let images = c
                .prepare("SELECT sha256, thumb_sha256 FROM images ORDER BY sha256")?
                .query_map([], |r| Ok((r.get(0)?, r.get(1)?)))?
                .collect::<rusqlite::Result<_>>()?;
            Ok((integrity, fk, images))
        })
        .await?;
    for r in rows {
        if r != "ok" {
            problems.push(Problem {
                kind: "integrity".into(),
                detail: r,
            });
        }
    }
    for (table, rowid, parent, _) in fk {
        problems.push(Problem {
            kind: "foreign_key".into(),
            detail: format!("{table} row {rowid} references a missing {parent} row"),
        });
    }
    for (sha, thumb) in images {
        let path = data.image_path(&sha);
        match std::fs::read(&path) {
            Err(_) => problems.push(Problem {
                kind: "image_missing".into(),
                detail: format!("{} is missing", path.display()),
            }),
            Ok(bytes) => {
                let got = hex::encode(Sha256::digest(&bytes));
                if got != sha {
                    problems.push(Problem {
                        kind: "image_hash".into(),
                        detail: format!("{} has SHA-256 {got}", path.display()),
                    });
                }
            }
        }
        if let Some(thumb) = thumb {
            let path = data.thumb_path(&sha);
            match std::fs::read(&path) {
                Err(_) => problems.push(Problem {
                    kind: "thumb_missing".into(),
                    detail: format!("{} is missing", path.display()),
                }),
                Ok(bytes) => {
                    let got = hex::encode(Sha256::digest(&bytes));
                    if got != thumb {
                        problems.push(Problem {
                            kind: "thumb_hash".into(),
                            detail: format!(
                                "{} has SHA-256 {got}, expected {thumb}",
                                path.display()
                            ),
                        });
                    }
                }
            }
        }
    }
    Ok(problems)
}
