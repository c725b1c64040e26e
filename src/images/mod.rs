//! Image decoding and validation, thumbnails, occupancy grids from and to PNG, and the maps
//! rendered for annotators.

use crate::calib::grid::{Cell, Grid};
use image::codecs::jpeg::JpegEncoder;
use image::codecs::png::{CompressionType, FilterType, PngEncoder};
use image::{DynamicImage, ImageEncoder, ImageFormat, RgbImage};

pub mod font;
pub mod render;

/// Longest side of a thumbnail, in pixels.
pub const THUMB_MAX: u32 = 384;
/// JPEG quality of thumbnails.
pub const THUMB_QUALITY: u8 = 80;

/// What a decoded image is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ImageInfo {
    /// `image/png` or `image/jpeg`.
    pub mime: &'static str,
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
}

/// The format of `bytes` if it is a PNG or a JPEG, judged by content (not by file name).
pub fn sniff(bytes: &[u8]) -> Result<(ImageFormat, &'static str), String> {
    if bytes.is_empty() {
        return Err("is an empty file, not an image".into());
    }
    match image::guess_format(bytes) {
        Ok(ImageFormat::Png) => Ok((ImageFormat::Png, "image/png")),
        Ok(ImageFormat::Jpeg) => Ok((ImageFormat::Jpeg, "image/jpeg")),
        Ok(other) => Err(format!(
            "is a {other:?} image; only PNG and JPEG are accepted"
        )),
        Err(_) => Err("is not a PNG or JPEG image".into()),
    }
}

/// Decodes a PNG or JPEG fully (so a truncated file is caught), returning the image.
///
/// ```
/// let mut png = Vec::new();
/// image::RgbImage::new(3, 2)
///     .write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
///     .unwrap();
/// let (info, _) = ptp_calib::images::decode(&png).unwrap();
/// assert_eq!((info.mime, info.width, info.height), ("image/png", 3, 2));
/// assert!(ptp_calib::images::decode(&png[..png.len() - 20]).is_err());
/// assert!(ptp_calib::images::decode(b"hello").is_err());
/// ```
pub fn decode(bytes: &[u8]) -> Result<(ImageInfo, DynamicImage), String> {
    let (format, mime) = sniff(bytes)?;
    let img = image::load_from_memory_with_format(bytes, format)
        .map_err(|e| format!("cannot be decoded as {}: {e}", &mime[6..]))?;
    Ok((
        ImageInfo {
            mime,
            width: img.width(),
            height: img.height(),
        },
        img,
    ))
}

/// A JPEG thumbnail whose longest side is at most [`THUMB_MAX`] (never enlarged).
pub fn thumbnail_jpeg(img: &DynamicImage) -> Vec<u8> {
    let small = if img.width().max(img.height()) > THUMB_MAX {
        img.thumbnail(THUMB_MAX, THUMB_MAX)
    } else {
        img.clone()
    };
    let rgb = small.to_rgb8();
    let mut out = Vec::with_capacity(32 * 1024);
    JpegEncoder::new_with_quality(&mut out, THUMB_QUALITY)
        .write_image(
            rgb.as_raw(),
            rgb.width(),
            rgb.height(),
            image::ExtendedColorType::Rgb8,
        )
        .expect("encoding a JPEG into memory cannot fail");
    out
}

/// Encodes an RGB image as PNG with fast compression (maps are flat colours; speed matters
/// more than the last few percent of size).
pub fn png_rgb(img: &RgbImage) -> Vec<u8> {
    let mut out = Vec::new();
    PngEncoder::new_with_quality(&mut out, CompressionType::Fast, FilterType::Sub)
        .write_image(
            img.as_raw(),
            img.width(),
            img.height(),
            image::ExtendedColorType::Rgb8,
        )
        .expect("encoding a PNG into memory cannot fail");
    out
}

/// Decodes an occupancy PNG (8-bit grey, one pixel per cell: 255 free, 0 occupied, 127 unknown).
///
/// Errors are plain sentences; callers prefix the file or field they came from.
pub fn grid_from_png(bytes: &[u8], resolution_m: f64) -> Result<Grid, String> {
    let format = image::guess_format(bytes).map_err(|_| "not a PNG image".to_string())?;
    if format != image::ImageFormat::Png {
        return Err(format!("must be a PNG image, got {format:?}"));
    }
    let img = image::load_from_memory_with_format(bytes, image::ImageFormat::Png)
        .map_err(|e| format!("cannot decode PNG: {e}"))?;
    let image::DynamicImage::ImageLuma8(grey) = img else {
        return Err(format!(
            "must be an 8-bit greyscale PNG, got {:?}",
            img.color()
        ));
    };
    let (w, h) = grey.dimensions();
    Grid::from_gray(w as usize, h as usize, grey.as_raw(), resolution_m).map_err(|e| e.to_string())
}

/// The occupancy grid as the 8-bit grey PNG of SPEC section 2 (the inverse of
/// [`grid_from_png`]); deterministic bytes for equal grids.
///
/// ```
/// use ptp_calib::calib::grid::Grid;
/// use ptp_calib::images::{grid_from_png, grid_to_png};
/// let g = Grid::from_rows(&[".#?", "..."], 0.1).unwrap();
/// assert_eq!(grid_from_png(&grid_to_png(&g), 0.1).unwrap(), g);
/// ```
pub fn grid_to_png(grid: &Grid) -> Vec<u8> {
    let pixels: Vec<u8> = grid
        .cells()
        .iter()
        .map(|c| match c {
            Cell::Free => 255,
            Cell::Occupied => 0,
            Cell::Unknown => 127,
        })
        .collect();
    let mut out = Vec::new();
    PngEncoder::new_with_quality(&mut out, CompressionType::Default, FilterType::Adaptive)
        .write_image(
            &pixels,
            grid.cols() as u32,
            grid.rows() as u32,
            image::ExtendedColorType::L8,
        )
        .expect("encoding a PNG into memory cannot fail");
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn thumbnails_are_small_jpegs_never_enlarged() {
        let big = DynamicImage::ImageRgb8(RgbImage::from_pixel(640, 480, image::Rgb([9, 99, 199])));
        let t = thumbnail_jpeg(&big);
        let (info, _) = decode(&t).unwrap();
        assert_eq!(
            (info.mime, info.width, info.height),
            ("image/jpeg", 384, 288)
        );
        let small = DynamicImage::ImageRgb8(RgbImage::new(100, 50));
        let (info, _) = decode(&thumbnail_jpeg(&small)).unwrap();
        assert_eq!((info.width, info.height), (100, 50));
    }

    #[test]
    fn occupancy_pixel_values_checked() {
        let img = image::GrayImage::from_raw(2, 1, vec![255, 37]).unwrap();
        let mut png = Vec::new();
        img.write_to(&mut std::io::Cursor::new(&mut png), ImageFormat::Png)
            .unwrap();
        let e = grid_from_png(&png, 0.1).unwrap_err();
        assert!(e.contains("grey value 37"), "{e}");
    }
}
