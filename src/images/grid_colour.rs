//! An occupancy grid's PNG in the map's palette, for the browser to scale up crisp: free,
//! occupied and unknown as on the rendered map and the legend, still one pixel per cell.
//!
//! The grid is read and written a row at a time (a non-interlaced PNG; an interlaced one is
//! decoded whole first, at most one byte a cell), into a 2-bit indexed PNG with a three-colour
//! palette: a 4,096² grid (the import limit) costs a few MiB while it is coloured, not the
//! hundreds of a decoded grid and an RGB image. The explored (not unknown) area is found in
//! the same pass. A caller that no longer wants the answer raises `cancel`, and the work stops
//! at the next row.

use crate::calib::grid::CellKind as Cell;
use std::io::{BufRead, Seek};
use std::sync::atomic::{AtomicBool, Ordering};

/// The palette, in the order of its indices: free, occupied, unknown.
pub const PALETTE: [[u8; 3]; 3] = [FREE, OCCUPIED, UNKNOWN];
/// A free cell's colour.
pub const FREE: [u8; 3] = [246, 243, 233];
/// An occupied cell's colour.
pub const OCCUPIED: [u8; 3] = [31, 38, 51];
/// An unknown cell's colour.
pub const UNKNOWN: [u8; 3] = [123, 132, 148];

/// Rows and columns `[r0, r1) × [c0, c1)` of the explored (not unknown) cells.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Extent {
    /// First row.
    pub r0: i64,
    /// One past the last row.
    pub r1: i64,
    /// First column.
    pub c0: i64,
    /// One past the last column.
    pub c1: i64,
}

impl Extent {
    fn add_row(e: Option<Extent>, r: i64, c0: i64, c1: i64) -> Extent {
        match e {
            None => Extent {
                r0: r,
                r1: r + 1,
                c0,
                c1,
            },
            Some(e) => Extent {
                r0: e.r0.min(r),
                r1: e.r1.max(r + 1),
                c0: e.c0.min(c0),
                c1: e.c1.max(c1),
            },
        }
    }
}

/// A grid coloured by [`colour`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Coloured {
    /// The 2-bit indexed PNG, one pixel per cell.
    pub png: Vec<u8>,
    /// The explored area (`None`: nothing explored).
    pub explored: Option<Extent>,
}

/// Why a grid was not coloured.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ColourError {
    /// The caller raised `cancel`.
    #[error("cancelled")]
    Cancelled,
    /// Not an occupancy grid PNG (the sentence says why).
    #[error("{0}")]
    NotAGrid(String),
}

/// The cell a grey value stands for (255 free, 0 occupied, anything else unknown: the import
/// admits only 127 besides those two).
fn cell(v: u8) -> Cell {
    match v {
        255 => Cell::Free,
        0 => Cell::Occupied,
        _ => Cell::Unknown,
    }
}

fn index(c: Cell) -> u8 {
    match c {
        Cell::Free => 0,
        Cell::Occupied => 1,
        Cell::Unknown => 2,
    }
}

/// Colours one row of 8-bit grey values into 2-bit palette indices (`out` holds
/// `ceil(row.len() / 4)` bytes), and returns the explored columns `[c0, c1)` of the row.
fn colour_row(row: &[u8], out: &mut [u8]) -> Option<(i64, i64)> {
    out.fill(0);
    let mut explored: Option<(i64, i64)> = None;
    for (i, &v) in row.iter().enumerate() {
        let c = cell(v);
        out[i / 4] |= index(c) << (6 - 2 * (i % 4));
        if c != Cell::Unknown {
            let i = i as i64;
            explored = Some(explored.map_or((i, i + 1), |(a, _)| (a, i + 1)));
        }
    }
    explored
}

/// Colours the occupancy PNG read from `src` (8-bit grey, or grey of fewer bits, one pixel per
/// cell, at most `max_side` cells a side) into the map's palette (see the module docs).
pub fn colour<R: BufRead + Seek>(
    src: R,
    max_side: u32,
    cancel: &AtomicBool,
) -> Result<Coloured, ColourError> {
    let bad = |e: png::DecodingError| ColourError::NotAGrid(format!("cannot decode PNG: {e}"));
    let mut decoder = png::Decoder::new(src);
    decoder.set_transformations(png::Transformations::EXPAND | png::Transformations::STRIP_16);
    let mut reader = decoder.read_info().map_err(bad)?;
    let (w, h) = (reader.info().width, reader.info().height);
    if w > max_side || h > max_side {
        return Err(ColourError::NotAGrid(format!(
            "is {w} × {h} pixels; an occupancy grid has at most {max_side} × {max_side}"
        )));
    }
    let (colour_type, depth) = reader.output_color_type();
    if colour_type != png::ColorType::Grayscale || depth != png::BitDepth::Eight {
        return Err(ColourError::NotAGrid(format!(
            "must be a greyscale PNG, got {colour_type:?} {depth:?}"
        )));
    }
    let interlaced = reader.info().interlaced;
    let mut out = Vec::new();
    let mut encoder = png::Encoder::new(&mut out, w, h);
    encoder.set_color(png::ColorType::Indexed);
    encoder.set_depth(png::BitDepth::Two);
    encoder.set_palette(PALETTE.concat());
    // Coloured once per grid and then served many times: compressed well rather than fast
    // (the bench's 4,096² grid: 190 KB in about 0.2 s, against 2.9 MB with the fast level).
    encoder.set_compression(png::Compression::Balanced);
    encoder.set_filter(png::Filter::NoFilter);
    let encoding = |e: png::EncodingError| {
        ColourError::NotAGrid(format!("cannot encode the coloured grid: {e}"))
    };
    let mut writer = encoder.write_header().map_err(encoding)?;
    let mut stream = writer.stream_writer().map_err(encoding)?;
    let mut packed = vec![0u8; (w as usize).div_ceil(4)];
    let mut explored = None;
    let mut put = |r: usize, row: &[u8], stream: &mut png::StreamWriter<'_, &mut Vec<u8>>| {
        if cancel.load(Ordering::Relaxed) {
            return Err(ColourError::Cancelled);
        }
        if let Some((c0, c1)) = colour_row(row, &mut packed) {
            explored = Some(Extent::add_row(explored, r as i64, c0, c1));
        }
        std::io::Write::write_all(stream, &packed)
            .map_err(|e| ColourError::NotAGrid(format!("cannot encode the coloured grid: {e}")))
    };
    if interlaced {
        // Adam7 rows come pass by pass: decode the whole grid (one byte a cell) first.
        let size = reader
            .output_buffer_size()
            .ok_or_else(|| ColourError::NotAGrid("is too large to decode".to_string()))?;
        let mut whole = vec![0u8; size];
        reader.next_frame(&mut whole).map_err(bad)?;
        for (r, row) in whole.chunks_exact(w as usize).take(h as usize).enumerate() {
            put(r, row, &mut stream)?;
        }
    } else {
        let mut r = 0;
        while let Some(row) = reader.next_row().map_err(bad)? {
            put(r, row.data(), &mut stream)?;
            r += 1;
        }
        if r != h as usize {
            return Err(ColourError::NotAGrid(format!(
                "has {r} rows of the {h} its header gives"
            )));
        }
    }
    stream.finish().map_err(encoding)?;
    writer.finish().map_err(encoding)?;
    Ok(Coloured { png: out, explored })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::calib::grid::Grid;

    fn never() -> AtomicBool {
        AtomicBool::new(false)
    }

    fn decoded(png: &[u8]) -> Vec<[u8; 3]> {
        image::load_from_memory(png)
            .unwrap()
            .to_rgb8()
            .pixels()
            .map(|p| p.0)
            .collect()
    }

    #[test]
    fn the_grid_in_the_map_palette_with_its_explored_area() {
        let g = Grid::from_rows(&["?????", "?.#??", "??.??", "?????"], 0.1).unwrap();
        let png = crate::images::grid_to_png(&g);
        let c = colour(std::io::Cursor::new(&png), 4096, &never()).unwrap();
        let (f, o, u) = (FREE, OCCUPIED, UNKNOWN);
        assert_eq!(
            decoded(&c.png),
            [
                [u, u, u, u, u],
                [u, f, o, u, u],
                [u, u, f, u, u],
                [u, u, u, u, u]
            ]
            .concat()
        );
        assert_eq!(
            c.explored,
            Some(Extent {
                r0: 1,
                r1: 3,
                c0: 1,
                c1: 3
            })
        );
        let all_unknown = Grid::from_rows(&["??", "??"], 0.1).unwrap();
        let c = colour(
            std::io::Cursor::new(crate::images::grid_to_png(&all_unknown)),
            4096,
            &never(),
        )
        .unwrap();
        assert_eq!(c.explored, None);
    }

    /// Widths that do not fill the last byte of a packed row, interlaced and low-bit-depth
    /// greys (as the import admits them): the same colours as the decoded grid.
    #[test]
    fn every_admitted_png_colours_as_its_grid() {
        use image::ImageEncoder;
        let (w, h) = (13u32, 7u32);
        let px: Vec<u8> = (0..w * h)
            .map(|i| [255u8, 0, 127][(i * 7 % 11 % 3) as usize])
            .collect();
        let want: Vec<[u8; 3]> = px
            .iter()
            .map(|&v| PALETTE[index(cell(v)) as usize])
            .collect();
        let mut plain = Vec::new();
        image::codecs::png::PngEncoder::new(&mut plain)
            .write_image(&px, w, h, image::ExtendedColorType::L8)
            .unwrap();
        let c = colour(std::io::Cursor::new(&plain), 4096, &never()).unwrap();
        assert_eq!(decoded(&c.png), want);
        let interlaced = adam7_grey_png(w, h, &px);
        assert_eq!(
            image::load_from_memory(&interlaced)
                .unwrap()
                .to_luma8()
                .into_raw(),
            px,
            "the hand-made interlaced PNG decodes"
        );
        let c = colour(std::io::Cursor::new(&interlaced), 4096, &never()).unwrap();
        assert_eq!(decoded(&c.png), want);
        // 1-bit grey: 0 occupied, 1 free.
        let mut one_bit = Vec::new();
        {
            let mut e = png::Encoder::new(&mut one_bit, 8, 1);
            e.set_color(png::ColorType::Grayscale);
            e.set_depth(png::BitDepth::One);
            let mut wr = e.write_header().unwrap();
            wr.write_image_data(&[0b1010_0000]).unwrap();
        }
        let c = colour(std::io::Cursor::new(&one_bit), 4096, &never()).unwrap();
        assert_eq!(
            decoded(&c.png),
            [
                FREE, OCCUPIED, FREE, OCCUPIED, OCCUPIED, OCCUPIED, OCCUPIED, OCCUPIED
            ]
        );
    }

    /// An interlaced (Adam7) 8-bit grey PNG of `px`, written by hand (no encoder here writes
    /// one): each pass's rows unfiltered, in stored (uncompressed) deflate blocks.
    fn adam7_grey_png(w: u32, h: u32, px: &[u8]) -> Vec<u8> {
        fn crc32(bytes: &[u8]) -> u32 {
            let mut c = !0u32;
            for &b in bytes {
                c ^= u32::from(b);
                for _ in 0..8 {
                    c = if c & 1 == 1 {
                        0xEDB8_8320 ^ (c >> 1)
                    } else {
                        c >> 1
                    };
                }
            }
            !c
        }
        fn chunk(out: &mut Vec<u8>, kind: &[u8; 4], data: &[u8]) {
            out.extend_from_slice(&(data.len() as u32).to_be_bytes());
            let start = out.len();
            out.extend_from_slice(kind);
            out.extend_from_slice(data);
            let crc = crc32(&out[start..]);
            out.extend_from_slice(&crc.to_be_bytes());
        }
        let mut raw = Vec::new();
        for (x0, y0, dx, dy) in [
            (0, 0, 8, 8),
            (4, 0, 8, 8),
            (0, 4, 4, 8),
            (2, 0, 4, 4),
            (0, 2, 2, 4),
            (1, 0, 2, 2),
            (0, 1, 1, 2),
        ] {
            if x0 >= w || y0 >= h {
                continue;
            }
            for y in (y0..h).step_by(dy) {
                raw.push(0);
                for x in (x0..w).step_by(dx) {
                    raw.push(px[(y * w + x) as usize]);
                }
            }
        }
        let (mut a, mut b) = (1u32, 0u32);
        for &x in &raw {
            a = (a + u32::from(x)) % 65521;
            b = (b + a) % 65521;
        }
        let mut z = vec![0x78, 0x01];
        let blocks: Vec<&[u8]> = raw.chunks(65535).collect();
        for (i, blk) in blocks.iter().enumerate() {
            z.push(u8::from(i + 1 == blocks.len()));
            let n = blk.len() as u16;
            z.extend_from_slice(&n.to_le_bytes());
            z.extend_from_slice(&(!n).to_le_bytes());
            z.extend_from_slice(blk);
        }
        z.extend_from_slice(&((b << 16) | a).to_be_bytes());
        let mut png = b"\x89PNG\r\n\x1a\n".to_vec();
        let mut ihdr = Vec::new();
        ihdr.extend_from_slice(&w.to_be_bytes());
        ihdr.extend_from_slice(&h.to_be_bytes());
        ihdr.extend_from_slice(&[8, 0, 0, 0, 1]);
        chunk(&mut png, b"IHDR", &ihdr);
        chunk(&mut png, b"IDAT", &z);
        chunk(&mut png, b"IEND", &[]);
        png
    }

    #[test]
    fn what_is_not_a_grid_is_refused_and_cancelling_stops() {
        let rgb = {
            let mut out = Vec::new();
            image::RgbImage::new(4, 4)
                .write_to(&mut std::io::Cursor::new(&mut out), image::ImageFormat::Png)
                .unwrap();
            out
        };
        assert!(matches!(
            colour(std::io::Cursor::new(&rgb), 4096, &never()),
            Err(ColourError::NotAGrid(m)) if m.contains("greyscale")
        ));
        assert!(matches!(
            colour(std::io::Cursor::new(b"not a png"), 4096, &never()),
            Err(ColourError::NotAGrid(_))
        ));
        let g = Grid::from_rows(&["....", "...."], 0.1).unwrap();
        let png = crate::images::grid_to_png(&g);
        assert!(matches!(
            colour(std::io::Cursor::new(&png), 3, &never()),
            Err(ColourError::NotAGrid(m)) if m.contains("at most 3 × 3")
        ));
        assert_eq!(
            colour(std::io::Cursor::new(&png), 4096, &AtomicBool::new(true)),
            Err(ColourError::Cancelled)
        );
    }
}
