//! Image decoding and validation, thumbnails, and occupancy grids from PNG.

use crate::calib::grid::Grid;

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
