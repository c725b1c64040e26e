//! A decoder for the one kind of PNG an occupancy grid is: 8-bit grey, not interlaced, its chunks
//! `IHDR`, one or more `IDAT` and `IEND`, in that order, and nothing else.
//!
//! A run reader decodes one small grid per step (100,000 of them when `compare-runs` reads two
//! runs of 1,000 episodes). For a 120 × 120 grid the `png` crate spends about a fifth of its time
//! building a decoder and its buffers, and its inflate builds a 4,096-entry table for every
//! stream. This decoder keeps its buffers and its inflate state (zlib-rs, reset per grid) from
//! grid to grid and writes the pixels straight into the caller's.
//!
//! It is strict on purpose. Any other chunk, a wrong checksum (a chunk's CRC or the zlib
//! stream's Adler-32), bytes after `IEND`, or a zlib stream that gives more or fewer bytes than
//! the image holds is `None`: the caller then decodes the file with the `png` crate, whose
//! verdict and wording stand. Whatever it accepts, the `png` crate decodes to the same pixels
//! (the tests hold it to that on generated grids and on damaged copies of them).

/// The eight bytes every PNG starts with.
const SIGNATURE: [u8; 8] = [0x89, b'P', b'N', b'G', 0x0d, 0x0a, 0x1a, 0x0a];

/// Buffers kept from one grid to the next.
#[derive(Default)]
pub struct GreyPngDecoder {
    /// The inflate state, made on the first grid and reset for each.
    inflate: Option<zlib_rs::Inflate>,
    /// The zlib stream, when it is split over several `IDAT` chunks.
    joined: Vec<u8>,
    /// The inflated rows, each with its filter byte.
    inflated: Vec<u8>,
    /// A row of zeros: the row "above" the first.
    zeros: Vec<u8>,
}

fn be32(b: &[u8]) -> u32 {
    u32::from_be_bytes([b[0], b[1], b[2], b[3]])
}

/// The chunks of a PNG the decoder takes: its size and where its zlib stream lies.
struct Layout {
    cols: usize,
    rows: usize,
    /// `(start, len)` of each `IDAT` chunk's data in the file.
    idat: Vec<(usize, usize)>,
}

/// The chunk layout of `bytes`, or `None` unless it is exactly signature, `IHDR` (8-bit grey,
/// not interlaced, at most `max_side` a side), `IDAT`s, `IEND`, every CRC right.
fn layout(bytes: &[u8], max_side: usize) -> Option<Layout> {
    let mut at = SIGNATURE.len();
    if bytes.get(..at)? != SIGNATURE {
        return None;
    }
    let mut size = None;
    let mut idat = Vec::new();
    loop {
        let head = bytes.get(at..at.checked_add(8)?)?;
        let len = be32(head) as usize;
        let kind = &head[4..8];
        let data_at = at + 8;
        let end = data_at.checked_add(len)?;
        let data = bytes.get(data_at..end)?;
        let crc = be32(bytes.get(end..end.checked_add(4)?)?);
        let mut h = crc32fast::Hasher::new();
        h.update(kind);
        h.update(data);
        if h.finalize() != crc {
            return None;
        }
        match (kind, size.is_some(), idat.is_empty()) {
            (b"IHDR", false, true) if len == 13 => {
                let (cols, rows) = (be32(data) as usize, be32(&data[4..]) as usize);
                // Bit depth 8, colour type 0 (grey), compression, filter method, no interlace.
                if data[8..13] != [8, 0, 0, 0, 0] {
                    return None;
                }
                if !(1..=max_side).contains(&cols) || !(1..=max_side).contains(&rows) {
                    return None;
                }
                size = Some((cols, rows));
            }
            (b"IDAT", true, _) => idat.push((data_at, len)),
            (b"IEND", true, false) if len == 0 => {
                let end = end + 4;
                let (cols, rows) = size?;
                return (end == bytes.len()).then_some(Layout { cols, rows, idat });
            }
            _ => return None,
        }
        // Only IEND may follow an IDAT (any other chunk was refused above), so the IDATs follow
        // each other.
        at = end + 4;
    }
}

impl GreyPngDecoder {
    /// Decodes `bytes` into `pixels` (one byte per pixel, row by row) and gives `(rows, cols)`,
    /// or `None` when the file is not of the one kind this decoder takes (see the module docs);
    /// `pixels` is then unspecified. Sides above `max_side` are `None`.
    pub fn decode(
        &mut self,
        bytes: &[u8],
        max_side: usize,
        pixels: &mut Vec<u8>,
    ) -> Option<(usize, usize)> {
        let Layout { cols, rows, idat } = layout(bytes, max_side)?;
        let stream: &[u8] = match idat[..] {
            [(at, len)] => &bytes[at..at + len],
            _ => {
                self.joined.clear();
                for &(at, len) in &idat {
                    self.joined.extend_from_slice(&bytes[at..at + len]);
                }
                &self.joined
            }
        };
        let stride = cols + 1;
        let total = stride.checked_mul(rows)?;
        // Every byte is overwritten below (the whole stream must fill it): a buffer already the
        // right length is not cleared first.
        resize(&mut self.inflated, total);
        // A zlib stream (header and Adler-32 checked) that ends exactly where the data does and
        // fills exactly the rows.
        let inflate = self
            .inflate
            .get_or_insert_with(|| zlib_rs::Inflate::new(true, 15));
        inflate.reset(true);
        let status = inflate
            .decompress(stream, &mut self.inflated, zlib_rs::InflateFlush::Finish)
            .ok()?;
        let (used, wrote) = (inflate.total_in(), inflate.total_out());
        if status != zlib_rs::Status::StreamEnd
            || used != stream.len() as u64
            || wrote != total as u64
        {
            return None;
        }
        resize(pixels, cols * rows);
        if self.zeros.len() != cols {
            self.zeros.clear();
            self.zeros.resize(cols, 0);
        }
        for r in 0..rows {
            let row = &self.inflated[r * stride..(r + 1) * stride];
            let (done, rest) = pixels.split_at_mut(r * cols);
            let above = if r == 0 {
                &self.zeros[..]
            } else {
                &done[(r - 1) * cols..]
            };
            unfilter(row[0], &row[1..], above, &mut rest[..cols])?;
        }
        Some((rows, cols))
    }
}

/// `v` at length `n`, its bytes left as they are when it already is.
fn resize(v: &mut Vec<u8>, n: usize) {
    if v.len() != n {
        v.clear();
        v.resize(n, 0);
    }
}

/// One row of one byte per pixel: `filtered` undone into `out` with the row `above` (zeros for
/// the first), by the PNG filter type `kind`; `None` for an unknown type.
fn unfilter(kind: u8, filtered: &[u8], above: &[u8], out: &mut [u8]) -> Option<()> {
    let rows = out.iter_mut().zip(filtered).zip(above);
    match kind {
        0 => out.copy_from_slice(filtered),
        1 => {
            let mut left = 0u8;
            for (o, &x) in out.iter_mut().zip(filtered) {
                left = left.wrapping_add(x);
                *o = left;
            }
        }
        2 => {
            for ((o, &x), &b) in rows {
                *o = x.wrapping_add(b);
            }
        }
        3 => {
            let mut left = 0u16;
            for ((o, &x), &b) in rows {
                let v = x.wrapping_add(((left + u16::from(b)) >> 1) as u8);
                *o = v;
                left = u16::from(v);
            }
        }
        4 => {
            // The Paeth predictor in the form with the shortest dependency on the pixel to the
            // left (as stb_image writes it): the nearest of left, above and upper left to
            // left + above - upper left.
            let (mut a, mut c) = (0i16, 0i16);
            for ((o, &x), &b) in rows {
                let b = i16::from(b);
                let thresh = c * 3 - (a + b);
                let (lo, hi) = (a.min(b), a.max(b));
                let t0 = if hi <= thresh { lo } else { c };
                let predicted = if thresh <= lo { hi } else { t0 };
                let v = x.wrapping_add(predicted as u8);
                *o = v;
                a = i16::from(v);
                c = b;
            }
        }
        _ => return None,
    }
    Some(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;
    use std::io::Cursor;

    /// What the `png` crate makes of `bytes` as 8-bit grey: `(rows, cols, pixels)`.
    fn by_png_crate(bytes: &[u8]) -> Option<(usize, usize, Vec<u8>)> {
        let mut decoder = png::Decoder::new(Cursor::new(bytes));
        decoder.set_transformations(png::Transformations::EXPAND);
        let mut reader = decoder.read_info().ok()?;
        if reader.output_color_type() != (png::ColorType::Grayscale, png::BitDepth::Eight) {
            return None;
        }
        let mut buf = vec![0; reader.output_buffer_size()?];
        let info = reader.next_frame(&mut buf).ok()?;
        Some((info.height as usize, info.width as usize, buf))
    }

    /// A grey PNG of `pixels` (`cols` wide) with this filter and compression, its zlib stream
    /// cut into IDAT chunks of at most `chunk` bytes.
    fn encode(
        pixels: &[u8],
        cols: usize,
        filter: png::Filter,
        compression: png::Compression,
        chunk: usize,
    ) -> Vec<u8> {
        let rows = pixels.len() / cols;
        let mut out = Vec::new();
        {
            let mut e = png::Encoder::new(&mut out, cols as u32, rows as u32);
            e.set_color(png::ColorType::Grayscale);
            e.set_depth(png::BitDepth::Eight);
            // The compression sets a filter of its own: the one asked for comes after it.
            e.set_compression(compression);
            e.set_filter(filter);
            let mut w = e.write_header().unwrap();
            let mut s = w.stream_writer_with_size(chunk).unwrap();
            std::io::Write::write_all(&mut s, pixels).unwrap();
            s.finish().unwrap();
        }
        out
    }

    const FILTERS: [png::Filter; 7] = [
        png::Filter::NoFilter,
        png::Filter::Sub,
        png::Filter::Up,
        png::Filter::Avg,
        png::Filter::Paeth,
        png::Filter::Adaptive,
        png::Filter::MinEntropy,
    ];

    /// Grid-like pixels (runs of 0, 127 and 255) or any bytes at all.
    fn pixels() -> impl Strategy<Value = (usize, Vec<u8>)> {
        (1usize..40, 1usize..40, any::<bool>()).prop_flat_map(|(rows, cols, grid)| {
            let cell = if grid {
                prop::sample::select(vec![0u8, 127, 255]).boxed()
            } else {
                any::<u8>().boxed()
            };
            (Just(cols), prop::collection::vec(cell, rows * cols))
        })
    }

    proptest! {
        #[test]
        fn decodes_what_the_png_crate_decodes(
            (cols, px) in pixels(),
            filter in prop::sample::select(FILTERS.to_vec()),
            fast in any::<bool>(),
            chunk in prop::sample::select(vec![7usize, 64, 1 << 16]),
        ) {
            let compression = if fast { png::Compression::Fastest } else { png::Compression::Balanced };
            let bytes = encode(&px, cols, filter, compression, chunk);
            let mut d = GreyPngDecoder::default();
            let mut out = vec![9; 3];
            let got = d.decode(&bytes, 1 << 12, &mut out);
            prop_assert_eq!(got, Some((px.len() / cols, cols)));
            prop_assert_eq!(&out, &px);
            prop_assert_eq!(by_png_crate(&bytes), Some((px.len() / cols, cols, px.clone())));
            // The same buffers again, for a grid of another size.
            let other = encode(&[255, 0, 127, 127], 2, filter, compression, chunk);
            prop_assert_eq!(d.decode(&other, 1 << 12, &mut out), Some((2, 2)));
            prop_assert_eq!(out, vec![255, 0, 127, 127]);
        }

        #[test]
        fn a_damaged_file_is_refused_or_decoded_as_the_png_crate_decodes_it(
            (cols, px) in pixels(),
            filter in prop::sample::select(FILTERS.to_vec()),
            edits in prop::collection::vec((any::<prop::sample::Index>(), any::<u8>()), 1..4),
            cut in prop::option::of(any::<prop::sample::Index>()),
        ) {
            let mut bytes = encode(&px, cols, filter, png::Compression::Balanced, 1 << 16);
            for (at, v) in &edits {
                let i = at.index(bytes.len());
                bytes[i] = *v;
            }
            if let Some(cut) = cut {
                bytes.truncate(cut.index(bytes.len()));
            }
            let mut out = Vec::new();
            if let Some((rows, c)) = GreyPngDecoder::default().decode(&bytes, 1 << 12, &mut out) {
                prop_assert_eq!(by_png_crate(&bytes), Some((rows, c, out)));
            }
        }
    }

    #[test]
    fn refuses_what_it_does_not_take() {
        let px = [0u8, 127, 255, 255, 127, 0];
        let good = encode(&px, 3, png::Filter::Paeth, png::Compression::Balanced, 1 << 16);
        let mut d = GreyPngDecoder::default();
        let mut out = Vec::new();
        assert_eq!(d.decode(&good, 8, &mut out), Some((2, 3)));
        // Wider than allowed.
        assert_eq!(d.decode(&good, 2, &mut out), None);
        // A byte after IEND.
        let mut longer = good.clone();
        longer.push(0);
        assert_eq!(d.decode(&longer, 8, &mut out), None);
        // IEND missing.
        assert_eq!(d.decode(&good[..good.len() - 12], 8, &mut out), None);
        // A wrong CRC on IHDR (the png crate refuses it too).
        let mut crc = good.clone();
        crc[29] ^= 1;
        assert_eq!(d.decode(&crc, 8, &mut out), None);
        // An ancillary chunk (a tEXt) before the image data: left to the png crate.
        let mut text = Vec::new();
        {
            let mut e = png::Encoder::new(&mut text, 3, 2);
            e.set_color(png::ColorType::Grayscale);
            e.add_text_chunk("k".into(), "v".into()).unwrap();
            e.write_header().unwrap().write_image_data(&px).unwrap();
        }
        assert_eq!(d.decode(&text, 8, &mut out), None);
        assert_eq!(by_png_crate(&text).map(|t| t.2), Some(px.to_vec()));
        // Not grey: RGB.
        let mut rgb = Vec::new();
        {
            let mut e = png::Encoder::new(&mut rgb, 1, 2);
            e.set_color(png::ColorType::Rgb);
            e.write_header().unwrap().write_image_data(&px).unwrap();
        }
        assert_eq!(d.decode(&rgb, 8, &mut out), None);
        // An unknown filter type byte in an otherwise valid stream.
        let mut raw = vec![5u8, 1, 2, 3];
        raw.extend([0u8, 4, 5, 6]);
        let mut z = [0u8; 64];
        let (z, rc) = zlib_rs::compress_slice(&mut z, &raw, zlib_rs::DeflateConfig::default());
        assert_eq!(rc, zlib_rs::ReturnCode::Ok);
        let mut bad = good[..33].to_vec();
        let mut chunk = |kind: &[u8], data: &[u8]| {
            bad.extend((data.len() as u32).to_be_bytes());
            bad.extend(kind);
            bad.extend(data);
            let mut h = crc32fast::Hasher::new();
            h.update(kind);
            h.update(data);
            bad.extend(h.finalize().to_be_bytes());
        };
        chunk(b"IDAT", z);
        chunk(b"IEND", &[]);
        assert_eq!(by_png_crate(&bad[..]), None);
        assert_eq!(d.decode(&bad, 8, &mut out), None);
    }
}
