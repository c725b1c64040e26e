//! Phase 2 of an import: every distinct image file referenced by the run is hashed, decoded
//! fully (so a truncated file is caught), thumbnailed when it is a snapshot, checked as an
//! occupancy grid when a step uses it as one, and staged.

use super::budget::Budget;
use super::files::{Syncer, write_file};
use crate::images::{self, ImageInfo, THUMB_MAX};
use crate::run_format::limits::{MAX_GRID_SIDE, MAX_IMAGE_BYTES, MAX_IMAGE_SIDE, mib};
use std::collections::HashSet;
use std::io::Read;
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

/// The memory a job needs at most: the file, the decoded pixels (4 bytes each at most), a grid's
/// cells and their decoded grey pixels, the thumbnail.
fn estimate(size: u64, info: &ImageInfo, grid: bool) -> u64 {
    let px = info.width as u64 * info.height as u64;
    let thumb = (THUMB_MAX as u64).pow(2) * 3;
    size + px * 4 + if grid { px * 2 } else { 0 } + thumb
}

/// Reads a file of at most `max` bytes (checked before reading, and while reading in case it
/// grows).
pub(super) fn read_bounded(path: &Path, max: u64, what: &str) -> Result<Vec<u8>, String> {
    let file = std::fs::File::open(path).map_err(|e| format!("cannot be read: {e}"))?;
    let size = file
        .metadata()
        .map_err(|e| format!("cannot be read: {e}"))?
        .len();
    let too_big = |n: u64| format!("is {}; {what} has at most {}", mib(n), mib(max));
    if size > max {
        return Err(too_big(size));
    }
    let mut bytes = Vec::with_capacity(size as usize);
    file.take(max + 1)
        .read_to_end(&mut bytes)
        .map_err(|e| format!("cannot be read: {e}"))?;
    if bytes.len() as u64 > max {
        return Err(too_big(bytes.len() as u64));
    }
    Ok(bytes)
}

/// An image file's size and header, checked against the limits before anything large is read
/// or decoded (a grid's side against the grid limit, a picture's against the image limit);
/// errors complete a sentence whose subject is the image's path.
pub(super) fn checked_head(path: &Path, grid: bool) -> Result<(u64, ImageInfo), String> {
    let size = std::fs::metadata(path)
        .map_err(|e| format!("cannot be read: {e}"))?
        .len();
    size_within(size)?;
    let head = images::file_header(path)?;
    head_within(&head, grid)?;
    Ok((size, head))
}

/// [`checked_head`] of an opened file of `size` bytes.
pub(super) fn checked_opened_head(
    file: &mut std::fs::File,
    size: u64,
    grid: bool,
) -> Result<ImageInfo, String> {
    size_within(size)?;
    let head = images::opened_header(file)?;
    head_within(&head, grid)?;
    Ok(head)
}

fn size_within(size: u64) -> Result<(), String> {
    if size > MAX_IMAGE_BYTES {
        return Err(format!(
            "is {}; an image file has at most {}",
            mib(size),
            mib(MAX_IMAGE_BYTES)
        ));
    }
    Ok(())
}

fn head_within(head: &ImageInfo, grid: bool) -> Result<(), String> {
    if grid {
        images::within(head, MAX_GRID_SIDE as u32, "an occupancy grid")
    } else {
        images::within(head, MAX_IMAGE_SIDE, "an image")
    }
}

/// Runs job `i`; errors complete a sentence whose subject is the image's path.
pub(super) fn process_image(
    i: usize,
    job: &ImgJob,
    known: &HashSet<String>,
    staging: &Path,
    syncer: &Syncer,
    budget: &Budget,
) -> Result<ImgDone, String> {
    let (size, head) = checked_head(&job.path, job.grid)?;
    let _lease = budget.take(estimate(size, &head, job.grid));
    let bytes = read_bounded(&job.path, MAX_IMAGE_BYTES, "an image file")?;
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
    let max_side = if job.grid {
        MAX_GRID_SIDE as u32
    } else {
        MAX_IMAGE_SIDE
    };
    let (info, img) = images::decode(&bytes, max_side)?;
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
