//! Phase 2 of an import: every distinct image file referenced by the run is hashed, decoded
//! fully (so a truncated file is caught), thumbnailed when it is a snapshot, checked as an
//! occupancy grid when a step uses it as one, and staged.

use super::files::{Syncer, write_file};
use crate::images::{self, ImageInfo};
use std::collections::HashSet;
use std::path::{Path, PathBuf};

/// A distinct image file and what it is used as.
pub(super) struct ImgJob {
    pub(super) path: PathBuf,
    pub(super) thumb: bool,
    pub(super) grid: bool,
}

/// A decoded image waiting to be placed in the store.
pub(super) struct StagedImage {
    pub(super) info: ImageInfo,
    pub(super) size: u64,
    pub(super) original: PathBuf,
    pub(super) thumb: Option<(String, PathBuf)>,
}

/// What a job produced.
pub(super) struct ImgDone {
    pub(super) sha: String,
    /// `(rows, cols)` of the occupancy grid, for a job used as one.
    pub(super) grid_size: Option<(usize, usize)>,
    /// The staged files, unless the image is already stored.
    pub(super) staged: Option<StagedImage>,
}

/// Runs job `i`; errors complete a sentence whose subject is the image's path.
pub(super) fn process_image(
    i: usize,
    job: &ImgJob,
    known: &HashSet<String>,
    staging: &Path,
    syncer: &Syncer,
) -> Result<ImgDone, String> {
    let bytes = std::fs::read(&job.path).map_err(|e| format!("cannot be read: {e}"))?;
    let sha = super::sha256_hex(&bytes);
    // A stored image was checked as a picture when first stored, but maybe not as a grid.
    let grid_size = if job.grid {
        let g = images::grid_from_png(&bytes, 1.0)?;
        Some((g.rows(), g.cols()))
    } else {
        None
    };
    if known.contains(&sha) {
        return Ok(ImgDone {
            sha,
            grid_size,
            staged: None,
        });
    }
    let (info, img) = images::decode(&bytes)?;
    let thumb = if job.thumb {
        let t = images::thumbnail_jpeg(&img);
        let tp = staging.join(format!("{i}.thumb"));
        write_file(&tp, &t).map_err(|e| format!("cannot stage a thumbnail: {e}"))?;
        syncer.push(tp.clone());
        Some((super::sha256_hex(&t), tp))
    } else {
        None
    };
    drop(img);
    let original = staging.join(format!("{i}.img"));
    write_file(&original, &bytes).map_err(|e| format!("cannot stage the image: {e}"))?;
    syncer.push(original.clone());
    Ok(ImgDone {
        sha,
        grid_size,
        staged: Some(StagedImage {
            info,
            size: bytes.len() as u64,
            original,
            thumb,
        }),
    })
}
