//! Image decoding and validation, thumbnails, occupancy grids from and to PNG, and the maps
//! rendered for annotators.

use crate::calib::grid::{CellKind, Grid};
use crate::run_format::limits::MAX_GRID_SIDE;
use image::codecs::jpeg::JpegEncoder;
use image::codecs::png::{CompressionType, FilterType, PngEncoder};
use image::{DynamicImage, ImageEncoder, ImageFormat, ImageReader, Limits, RgbImage};
use std::io::Cursor;

pub mod font;
pub mod grey_png;
pub mod grid_colour;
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

/// What a PNG or JPEG is, read from its header alone (nothing is decoded).
///
/// ```
/// let mut png = Vec::new();
/// image::RgbImage::new(3, 2)
///     .write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
///     .unwrap();
/// let info = ptp_calib::images::header(&png).unwrap();
/// assert_eq!((info.mime, info.width, info.height), ("image/png", 3, 2));
/// ```
pub fn header(bytes: &[u8]) -> Result<ImageInfo, String> {
    let (format, mime) = sniff(bytes)?;
    dimensions(Cursor::new(bytes), format, mime)
}

/// [`header`] of an image file, reading no more of it than the header.
pub fn file_header(path: &std::path::Path) -> Result<ImageInfo, String> {
    let mut file = std::fs::File::open(path).map_err(|e| format!("cannot be read: {e}"))?;
    opened_header(&mut file)
}

/// [`header`] of an opened image file, reading no more of it than the header (from its start,
/// wherever the handle stood).
pub fn opened_header(file: &mut std::fs::File) -> Result<ImageInfo, String> {
    use std::io::{Read, Seek};
    let mut start = Vec::with_capacity(16);
    let read = |e: std::io::Error| format!("cannot be read: {e}");
    file.rewind().map_err(read)?;
    file.by_ref()
        .take(16)
        .read_to_end(&mut start)
        .map_err(read)?;
    let (format, mime) = sniff(&start)?;
    file.rewind().map_err(read)?;
    dimensions(std::io::BufReader::new(file), format, mime)
}

fn dimensions<R: std::io::BufRead + std::io::Seek>(
    reader: R,
    format: ImageFormat,
    mime: &'static str,
) -> Result<ImageInfo, String> {
    let (width, height) = ImageReader::with_format(reader, format)
        .into_dimensions()
        .map_err(|e| format!("cannot be decoded as {}: {e}", &mime[6..]))?;
    Ok(ImageInfo {
        mime,
        width,
        height,
    })
}

/// Decodes a PNG or JPEG fully (so a truncated file is caught), returning the image; an image
/// wider or taller than `max_side` pixels is refused from its header, before anything is
/// decoded.
///
/// ```
/// let mut png = Vec::new();
/// image::RgbImage::new(3, 2)
///     .write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
///     .unwrap();
/// let (info, _) = ptp_calib::images::decode(&png, 8).unwrap();
/// assert_eq!((info.mime, info.width, info.height), ("image/png", 3, 2));
/// assert!(ptp_calib::images::decode(&png[..png.len() - 20], 8).is_err());
/// assert!(ptp_calib::images::decode(b"hello", 8).is_err());
/// let e = ptp_calib::images::decode(&png, 2).unwrap_err();
/// assert_eq!(e, "is 3 × 2 pixels; an image has at most 2 × 2");
/// ```
pub fn decode(bytes: &[u8], max_side: u32) -> Result<(ImageInfo, DynamicImage), String> {
    let info = header(bytes)?;
    within(&info, max_side, "an image")?;
    let format = sniff(bytes)?.0;
    if format == ImageFormat::Jpeg {
        jpeg_complete(bytes)?;
    }
    let mut reader = ImageReader::with_format(Cursor::new(bytes), format);
    let mut limits = Limits::default();
    limits.max_image_width = Some(max_side);
    limits.max_image_height = Some(max_side);
    reader.limits(limits);
    let img = reader
        .decode()
        .map_err(|e| format!("cannot be decoded as {}: {e}", &info.mime[6..]))?;
    Ok((info, img))
}

/// Refuses an image larger than `max_side` on either side, naming it `what`.
pub fn within(info: &ImageInfo, max_side: u32, what: &str) -> Result<(), String> {
    if info.width > max_side || info.height > max_side {
        return Err(format!(
            "is {} × {} pixels; {what} has at most {max_side} × {max_side}",
            info.width, info.height
        ));
    }
    Ok(())
}

/// Checks that a JPEG's data runs to its end-of-image marker.
///
/// The `image` crate's JPEG decoder (zune-jpeg, which `image` runs in its lenient mode) fills
/// the rows a truncated file lacks with grey and succeeds; Pillow refuses such a file ("image
/// file is truncated"). This walks the marker segments (skipping each by its length, so an
/// embedded EXIF thumbnail is not mistaken for the image) and the entropy-coded data of each
/// scan, where a 0xFF byte is always followed by a stuffed 0x00 or a restart marker, up to EOI.
///
/// ```
/// let mut jpg = Vec::new();
/// image::RgbImage::new(64, 48)
///     .write_to(&mut std::io::Cursor::new(&mut jpg), image::ImageFormat::Jpeg)
///     .unwrap();
/// assert!(ptp_calib::images::jpeg_complete(&jpg).is_ok());
/// let cut = &jpg[..jpg.len() * 3 / 10];
/// assert!(ptp_calib::images::jpeg_complete(cut).unwrap_err().starts_with("is truncated"));
/// ```
pub fn jpeg_complete(b: &[u8]) -> Result<(), String> {
    let truncated =
        || "is truncated: the JPEG data ends before its end-of-image marker".to_string();
    if !b.starts_with(&[0xFF, 0xD8]) {
        return Err("is not a JPEG image (no start-of-image marker)".into());
    }
    let mut i = 2;
    loop {
        // A marker: 0xFF (fill bytes allowed), then its code. Stray bytes between segments are
        // skipped, as lenient decoders do.
        while i < b.len() && b[i] != 0xFF {
            i += 1;
        }
        while i < b.len() && b[i] == 0xFF {
            i += 1;
        }
        let Some(&code) = b.get(i) else {
            return Err(truncated());
        };
        i += 1;
        match code {
            0xD9 => return Ok(()),
            // Standalone markers carry no length.
            0x01 | 0xD0..=0xD8 => continue,
            _ => {}
        }
        let len = match b.get(i..i + 2) {
            Some(l) => u16::from_be_bytes([l[0], l[1]]) as usize,
            None => return Err(truncated()),
        };
        if len < 2 {
            return Err(format!("is not a valid JPEG: a segment of length {len}"));
        }
        i += len;
        if i > b.len() {
            return Err(truncated());
        }
        if code == 0xDA {
            // Entropy-coded data up to the next marker that is not a stuffed byte or a restart.
            loop {
                let Some(at) = memchr::memchr(0xFF, &b[i..]) else {
                    return Err(truncated());
                };
                let j = i + at;
                match b.get(j + 1) {
                    None => return Err(truncated()),
                    Some(0x00) | Some(0xD0..=0xD7) => i = j + 2,
                    Some(_) => {
                        i = j;
                        break;
                    }
                }
            }
        }
    }
}

/// The `(rows, cols)` of an occupancy PNG from its header alone, refusing a grid larger than
/// [`MAX_GRID_SIDE`] cells a side.
///
/// ```
/// use ptp_calib::calib::grid::Grid;
/// use ptp_calib::images::{grid_size, grid_to_png};
/// let g = Grid::from_rows(&[".#?", "..."], 0.1).unwrap();
/// assert_eq!(grid_size(&grid_to_png(&g)).unwrap(), (2, 3));
/// ```
pub fn grid_size(bytes: &[u8]) -> Result<(usize, usize), String> {
    let format = image::guess_format(bytes).map_err(|_| "not a PNG image".to_string())?;
    if format != image::ImageFormat::Png {
        return Err(format!("must be a PNG image, got {format:?}"));
    }
    // A PNG's first chunk is its IHDR: width and height are read from it directly (a grid is
    // read at every step of a run); anything else gets the decoder's own word.
    let info = match bytes.get(8..24) {
        Some(h) if &h[4..8] == b"IHDR" => ImageInfo {
            mime: "image/png",
            width: u32::from_be_bytes([h[8], h[9], h[10], h[11]]),
            height: u32::from_be_bytes([h[12], h[13], h[14], h[15]]),
        },
        _ => header(bytes)?,
    };
    within(&info, MAX_GRID_SIDE as u32, "an occupancy grid")?;
    Ok((info.height as usize, info.width as usize))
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
/// A grid larger than [`MAX_GRID_SIDE`] cells a side is refused from its header.
pub fn grid_from_png(bytes: &[u8], resolution_m: f64) -> Result<Grid, String> {
    grid_size(bytes)?;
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

/// What an occupancy PNG gives without its grid being built: its size and how many of its
/// cells are known (free or occupied).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct GridCount {
    /// Rows (the image's height).
    pub rows: usize,
    /// Columns (the image's width).
    pub cols: usize,
    /// Cells that are not unknown.
    pub known_cells: u64,
}

/// Decoder memory allowed, as `image`'s default limits allow it (the quick path of
/// [`grid_count`] takes no file [`grid_from_png`] would refuse).
const DECODE_LIMIT_BYTES: usize = 512 << 20;

/// Buffers [`grid_count`] reuses from one grid to the next (a grid is read at every step of a
/// run): the pixels and the grid decoder's own.
#[derive(Default)]
pub struct GridScratch {
    pixels: Vec<u8>,
    grey: grey_png::GreyPngDecoder,
}

/// An occupancy PNG's size and known cells, with every pixel checked as [`grid_from_png`]
/// checks it, decoded with `scratch`'s buffers. Only an 8-bit grey PNG whose pixels are all 0,
/// 127 or 255 takes the quick path; anything else is decoded by [`grid_from_png`], so a refusal
/// is worded exactly as there.
///
/// ```
/// use ptp_calib::calib::grid::Grid;
/// use ptp_calib::images::{grid_count, grid_to_png, GridScratch};
/// let png = grid_to_png(&Grid::from_rows(&[".#?", "?.."], 0.1).unwrap());
/// let count = grid_count(&png, 0.1, &mut GridScratch::default()).unwrap();
/// assert_eq!((count.rows, count.cols, count.known_cells), (2, 3, 4));
/// ```
pub fn grid_count(
    bytes: &[u8],
    resolution_m: f64,
    scratch: &mut GridScratch,
) -> Result<GridCount, String> {
    let (rows, cols) = grid_size(bytes)?;
    let resolution_ok = resolution_m.is_finite() && resolution_m > 0.0;
    if resolution_ok && rows > 0 && cols > 0 && decode_grey8(bytes, scratch) {
        let buf = &scratch.pixels;
        if buf.len() != rows * cols {
            return grid_count_slowly(bytes, resolution_m);
        }
        if let Some(known_cells) = known_grey_cells(buf) {
            return Ok(GridCount {
                rows,
                cols,
                known_cells,
            });
        }
    }
    grid_count_slowly(bytes, resolution_m)
}

/// [`grid_count`] through the grid itself, by [`grid_from_png`].
fn grid_count_slowly(bytes: &[u8], resolution_m: f64) -> Result<GridCount, String> {
    let grid = grid_from_png(bytes, resolution_m)?;
    Ok(GridCount {
        rows: grid.rows(),
        cols: grid.cols(),
        known_cells: grid.known_cells(),
    })
}

/// Decodes a PNG into `scratch.pixels`, true when that gave 8-bit grey pixels: by the grid
/// decoder when the file is of the one kind it takes (it then gives what `image` would), else as
/// `image` does (the same decoder, limits and expansion of low bit depths).
fn decode_grey8(bytes: &[u8], scratch: &mut GridScratch) -> bool {
    if scratch
        .grey
        .decode(bytes, MAX_GRID_SIDE, &mut scratch.pixels)
        .is_some()
    {
        return true;
    }
    let buf = &mut scratch.pixels;
    let mut decoder = png::Decoder::new_with_limits(
        Cursor::new(bytes),
        png::Limits {
            bytes: DECODE_LIMIT_BYTES,
        },
    );
    decoder.set_ignore_text_chunk(false);
    decoder.set_transformations(png::Transformations::EXPAND);
    let Ok(mut reader) = decoder.read_info() else {
        return false;
    };
    if reader.output_color_type() != (png::ColorType::Grayscale, png::BitDepth::Eight) {
        return false;
    }
    let Some(n) = reader.output_buffer_size() else {
        return false;
    };
    // The frame overwrites every byte: a buffer already that long is not cleared first (a run
    // reader decodes one small grid per step into the same buffer).
    if buf.len() != n {
        buf.clear();
        buf.resize(n, 0);
    }
    reader.next_frame(buf).is_ok()
}

/// The pixels that are not 127 (unknown), or `None` when one is not 0, 127 or 255. Counted a
/// block at a time into bytes, without a branch per pixel (the loop vectorises).
fn known_grey_cells(pixels: &[u8]) -> Option<u64> {
    let mut known = 0u64;
    for block in pixels.chunks(255) {
        let (mut odd, mut n) = (0u8, 0u8);
        for &v in block {
            odd |= crate::calib::grid::odd_grey(v) as u8;
            n += (v != 127) as u8;
        }
        if odd != 0 {
            return None;
        }
        known += n as u64;
    }
    Some(known)
}

/// The occupancy grid as the 8-bit grey PNG of the run folder format (the inverse of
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
            CellKind::Free => 255,
            CellKind::Occupied => 0,
            CellKind::Unknown => 127,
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
        let (info, _) = decode(&t, 8192).unwrap();
        assert_eq!(
            (info.mime, info.width, info.height),
            ("image/jpeg", 384, 288)
        );
        let small = DynamicImage::ImageRgb8(RgbImage::new(100, 50));
        let (info, _) = decode(&thumbnail_jpeg(&small), 8192).unwrap();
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

    /// `grid_count` answers what `grid_from_png` answers, grid or refusal, for every kind of
    /// PNG: the quick path takes only what the full decode takes.
    #[test]
    fn grid_count_agrees_with_the_full_decode() {
        use png::{BitDepth, ColorType};
        let encode = |colour: ColorType, depth: BitDepth, trns: Option<Vec<u8>>, data: &[u8]| {
            let mut out = Vec::new();
            let mut e = png::Encoder::new(&mut out, 4, 2);
            e.set_color(colour);
            e.set_depth(depth);
            if let Some(t) = trns {
                e.set_trns(t);
            }
            if colour == ColorType::Indexed {
                e.set_palette(vec![0, 0, 0, 255, 255, 255]);
            }
            let mut w = e.write_header().unwrap();
            w.write_image_data(data).unwrap();
            w.finish().unwrap();
            out
        };
        let grey = [255, 0, 127, 127, 0, 0, 255, 127];
        let good = encode(ColorType::Grayscale, BitDepth::Eight, None, &grey);
        let cases = [
            good.clone(),
            encode(ColorType::Grayscale, BitDepth::Eight, None, &[255, 37, 0, 0, 0, 0, 0, 0]),
            encode(ColorType::Grayscale, BitDepth::Eight, Some(vec![0, 0]), &grey),
            encode(ColorType::Grayscale, BitDepth::One, None, &[0b1010_0000, 0b0110_0000]),
            encode(ColorType::Grayscale, BitDepth::Two, None, &[0b1100_0100, 0]),
            encode(ColorType::Grayscale, BitDepth::Sixteen, None, &[255; 16]),
            encode(ColorType::Rgb, BitDepth::Eight, None, &[255; 24]),
            encode(ColorType::GrayscaleAlpha, BitDepth::Eight, None, &[255; 16]),
            encode(ColorType::Indexed, BitDepth::Eight, None, &[0, 1, 0, 1, 0, 1, 0, 1]),
            good[..good.len() - 16].to_vec(),
            b"not a png".to_vec(),
        ];
        let mut buf = GridScratch::default();
        for (i, png) in cases.iter().enumerate() {
            let full = grid_from_png(png, 0.1).map(|g| GridCount {
                rows: g.rows(),
                cols: g.cols(),
                known_cells: g.known_cells(),
            });
            assert_eq!(grid_count(png, 0.1, &mut buf), full, "case {i}");
        }
        let count = grid_count(&good, 0.1, &mut buf).unwrap();
        assert_eq!((count.rows, count.cols, count.known_cells), (2, 4, 5));
        // A resolution the grid refuses is refused here too.
        assert_eq!(
            grid_count(&good, 0.0, &mut buf),
            Err(grid_from_png(&good, 0.0).unwrap_err())
        );
    }
}
