//! Atomic file and folder writes: write beside the target, sync, then rename, so a failure
//! leaves either the old state or the new one, never half a file.

use anyhow::Context;
use std::io::Write;
use std::path::{Path, PathBuf};

fn sibling(path: &Path, tag: &str) -> anyhow::Result<PathBuf> {
    let name = path
        .file_name()
        .with_context(|| format!("{}: not a file name", path.display()))?
        .to_string_lossy()
        .into_owned();
    let parent = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    Ok(parent.join(format!(".{name}.{tag}-{}", std::process::id())))
}

/// Writes `bytes` to `path` atomically (temporary sibling, fsync, rename).
pub fn write_file(path: &Path, bytes: &[u8]) -> anyhow::Result<()> {
    let tmp = sibling(path, "tmp")?;
    let result = (|| -> anyhow::Result<()> {
        let mut f = std::fs::File::create(&tmp)
            .with_context(|| format!("cannot create {}", tmp.display()))?;
        f.write_all(bytes)
            .with_context(|| format!("cannot write {}", tmp.display()))?;
        f.sync_all()
            .with_context(|| format!("cannot sync {}", tmp.display()))?;
        std::fs::rename(&tmp, path)
            .with_context(|| format!("cannot rename into {}", path.display()))?;
        Ok(())
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

/// A folder built under a temporary name and renamed into place by [`AtomicDir::commit`];
/// dropped without commit, it is removed.
#[derive(Debug)]
pub struct AtomicDir {
    tmp: PathBuf,
    target: PathBuf,
    done: bool,
}

impl AtomicDir {
    /// Starts a folder that will become `target`, which must not exist yet.
    pub fn create(target: &Path) -> anyhow::Result<Self> {
        if target.exists() {
            anyhow::bail!(
                "{}: already exists; choose a new output folder",
                target.display()
            );
        }
        let tmp = sibling(target, "partial")?;
        if tmp.exists() {
            std::fs::remove_dir_all(&tmp)
                .with_context(|| format!("cannot clear {}", tmp.display()))?;
        }
        std::fs::create_dir_all(&tmp)
            .with_context(|| format!("cannot create {}", tmp.display()))?;
        Ok(AtomicDir {
            tmp,
            target: target.to_path_buf(),
            done: false,
        })
    }

    /// The temporary folder to write into.
    pub fn path(&self) -> &Path {
        &self.tmp
    }

    /// Path of a file inside the temporary folder.
    pub fn join(&self, name: &str) -> PathBuf {
        self.tmp.join(name)
    }

    /// Renames the finished folder into place.
    pub fn commit(mut self) -> anyhow::Result<PathBuf> {
        std::fs::rename(&self.tmp, &self.target).with_context(|| {
            format!(
                "cannot rename {} to {}",
                self.tmp.display(),
                self.target.display()
            )
        })?;
        self.done = true;
        Ok(self.target.clone())
    }
}

impl Drop for AtomicDir {
    fn drop(&mut self) {
        if !self.done {
            let _ = std::fs::remove_dir_all(&self.tmp);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dropped_dir_leaves_nothing() {
        let base = tempfile::tempdir().unwrap();
        let target = base.path().join("out");
        {
            let d = AtomicDir::create(&target).unwrap();
            std::fs::write(d.join("a.txt"), "x").unwrap();
        }
        assert!(!target.exists());
        assert_eq!(std::fs::read_dir(base.path()).unwrap().count(), 0);
        let d = AtomicDir::create(&target).unwrap();
        std::fs::write(d.join("a.txt"), "x").unwrap();
        d.commit().unwrap();
        assert!(target.join("a.txt").exists());
        assert!(AtomicDir::create(&target).is_err());
    }

    #[test]
    fn write_file_replaces_whole() {
        let base = tempfile::tempdir().unwrap();
        let p = base.path().join("f.json");
        write_file(&p, b"one").unwrap();
        write_file(&p, b"two").unwrap();
        assert_eq!(std::fs::read(&p).unwrap(), b"two");
        assert_eq!(std::fs::read_dir(base.path()).unwrap().count(), 1);
    }
}
