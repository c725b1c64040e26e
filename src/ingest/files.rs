//! Files of one import: the staging folder, paths resolved inside the run folder, writes synced
//! on I/O threads, and moves into the content-addressed store.

use crate::store::DataDir;
use anyhow::Context;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// The staging folder of one import, inside the data folder; removed when dropped.
pub(super) struct Staging {
    pub(super) dir: PathBuf,
}

impl Staging {
    /// A new folder, its own even for imports of one process in the same millisecond.
    pub(super) fn create(data: &DataDir, now_ms: i64) -> anyhow::Result<Self> {
        static NEXT: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
        let k = NEXT.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let dir = data
            .root()
            .join("staging")
            .join(format!("import-{}-{now_ms}-{k}", std::process::id()));
        let parent = dir.parent().expect("inside staging/");
        std::fs::create_dir_all(parent)
            .with_context(|| format!("cannot create {}", parent.display()))?;
        std::fs::create_dir(&dir).with_context(|| format!("cannot create {}", dir.display()))?;
        Ok(Staging { dir })
    }
}

impl Drop for Staging {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.dir);
        if let Some(parent) = self.dir.parent() {
            let _ = std::fs::remove_dir(parent); // only if empty
        }
    }
}

/// The data folder's import lock: one import at a time compares with the store, places files
/// and writes, so two imports never race for the same run or episode, and a failed import
/// removes only files no other import can have relied on. Held until dropped (also across
/// processes: an OS file lock on `import.lock`).
pub(super) struct ImportLock {
    _file: std::fs::File,
}

impl ImportLock {
    /// Waits for the lock (blocking: call it off the async workers).
    pub(super) fn acquire(data: &DataDir) -> anyhow::Result<Self> {
        let path = data.root().join("import.lock");
        let file = match try_lock(&path)? {
            Ok(held) => held,
            Err(file) => {
                tracing::warn!("another import is writing to this data folder; waiting for it");
                flock(&file, true).with_context(|| format!("cannot lock {}", path.display()))?;
                file
            }
        };
        Ok(ImportLock { _file: file })
    }
}

/// Opens (creating it) the lock file at `path` and takes its exclusive lock if it is free:
/// `Ok(file)` holding it (until the file is closed), `Err(file)` when another holder has it.
pub(crate) fn try_lock(path: &Path) -> anyhow::Result<Result<std::fs::File, std::fs::File>> {
    let file = std::fs::OpenOptions::new()
        .create(true)
        .truncate(false)
        .write(true)
        .open(path)
        .with_context(|| format!("cannot open {}", path.display()))?;
    Ok(
        if flock(&file, false).with_context(|| format!("cannot lock {}", path.display()))? {
            Ok(file)
        } else {
            Err(file)
        },
    )
}

/// An exclusive `flock(2)` on `file`, released when the file is closed; false when `wait` is
/// false and another process (or import) holds it.
#[cfg(unix)]
fn flock(file: &std::fs::File, wait: bool) -> std::io::Result<bool> {
    use std::os::fd::AsRawFd;
    let op = libc::LOCK_EX | if wait { 0 } else { libc::LOCK_NB };
    loop {
        // SAFETY: the descriptor is open for as long as `file` lives; flock has no other
        // preconditions.
        if unsafe { libc::flock(file.as_raw_fd(), op) } == 0 {
            return Ok(true);
        }
        let e = std::io::Error::last_os_error();
        match e.raw_os_error() {
            Some(libc::EINTR) => continue,
            Some(libc::EWOULDBLOCK) if !wait => return Ok(false),
            _ => return Err(e),
        }
    }
}

/// Elsewhere imports are not serialised across processes (ptp-calib targets Unix).
#[cfg(not(unix))]
fn flock(_file: &std::fs::File, _wait: bool) -> std::io::Result<bool> {
    Ok(true)
}

/// The canonical file a path written in an episode points to, refusing links out of the run
/// folder. Errors complete a sentence whose subject is the path.
pub(super) fn resolve_path(root: &Path, episode_dir: &Path, rel: &str) -> Result<PathBuf, String> {
    let joined = episode_dir.join(rel);
    let canon = match std::fs::canonicalize(&joined) {
        Ok(c) => c,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            return Err(if std::fs::symlink_metadata(&joined).is_ok() {
                "is a broken link".to_string()
            } else {
                "does not exist".to_string()
            });
        }
        Err(e) => return Err(format!("cannot be opened: {e}")),
    };
    if !canon.starts_with(root) {
        return Err("leads outside the run folder through a link".into());
    }
    if !canon.is_file() {
        return Err("is not a file".into());
    }
    Ok(canon)
}

/// Writes `bytes` to `path` (not yet synced: see [`Syncer`]).
pub(super) fn write_file(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let mut f = std::fs::File::create(path)?;
    f.write_all(bytes)
}

/// Moves a staged (already synced) file into the store unless it is there; true when it was
/// created.
pub(super) fn place(dest: &Path, staged: &Path) -> anyhow::Result<bool> {
    if dest.exists() {
        return Ok(false);
    }
    let parent = dest.parent().expect("store paths have a parent");
    std::fs::create_dir_all(parent)
        .with_context(|| format!("cannot create {}", parent.display()))?;
    std::fs::rename(staged, dest)
        .with_context(|| format!("cannot move an image into {}", dest.display()))?;
    Ok(true)
}

/// Syncs files (and folders) to disk on a few I/O threads.
///
/// Every file must be durable before the database refers to it, but an fsync inside a decode
/// worker leaves a core idle while the disk works (it cost ~25 % of the import time). Handing
/// the paths to I/O threads lets the disk and the cores work at the same time.
pub(super) struct Syncer {
    tx: Option<std::sync::mpsc::Sender<PathBuf>>,
    threads: Vec<std::thread::JoinHandle<Result<(), String>>>,
}

impl Syncer {
    pub(super) fn new(threads: usize) -> Self {
        let (tx, rx) = std::sync::mpsc::channel::<PathBuf>();
        let rx = Arc::new(std::sync::Mutex::new(rx));
        let threads = (0..threads)
            .map(|_| {
                let rx = rx.clone();
                std::thread::spawn(move || {
                    let mut err = None;
                    loop {
                        let next = rx.lock().map_err(|_| "sync queue poisoned")?.recv();
                        let Ok(p) = next else { break };
                        if err.is_none() {
                            if let Err(e) = std::fs::File::open(&p).and_then(|f| f.sync_all()) {
                                err = Some(format!("cannot sync {}: {e}", p.display()));
                            }
                        }
                    }
                    err.map_or(Ok(()), Err)
                })
            })
            .collect();
        Syncer {
            tx: Some(tx),
            threads,
        }
    }

    pub(super) fn push(&self, path: PathBuf) {
        if let Some(tx) = &self.tx {
            let _ = tx.send(path);
        }
    }

    /// Waits until everything pushed is on disk.
    pub(super) fn finish(mut self) -> anyhow::Result<()> {
        drop(self.tx.take());
        for t in self.threads.drain(..) {
            t.join()
                .map_err(|_| anyhow::anyhow!("a sync thread panicked"))?
                .map_err(anyhow::Error::msg)?;
        }
        Ok(())
    }
}
