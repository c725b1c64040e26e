//! The step page's map, drawn as SVG over the occupancy grid: the grid itself (one pixel per
//! cell, scaled up crisp by the browser and coloured by an SVG filter), cropped to the explored
//! area with a margin; the trajectory; the agent as a heading arrow; every frontier as a
//! lettered badge in the cards' style, moved off its cell (with a leader line) when it would
//! cover another; and a scale bar. Everything is in SVG attributes (the CSP allows no inline
//! style), in grid cells as user units, sized for a nominal display width so that a badge is at
//! least 24 px wide from a 360 px wide map upwards.
//!
//! The explored area is read from the grid's PNG once per grid (content-addressed, so the
//! answer never changes) and kept in a small in-process cache. The grid is served coloured
//! (`/grids/{sha}`: free, occupied and unknown in the map's palette, still one pixel per cell),
//! so the browser only scales it: an SVG colour filter would be redrawn on every paint.

use crate::calib::grid::CellKind;
use crate::store::step_view::{FrontierView, GridView};
use std::collections::HashMap;
use std::sync::{Mutex, OnceLock};

/// Display width (CSS px) the sizes below are chosen for; the map is drawn at most this wide.
pub const NOMINAL_PX: f64 = 640.0;
/// A badge's side at [`NOMINAL_PX`]: 24.75 px when the map is 360 px wide (a phone), 48 px at
/// 700 px (the map's width at 1440 px).
pub const BADGE_PX: f64 = 44.0;
/// Entries kept in the explored-area cache before it is emptied.
const CACHE_MAX: usize = 4096;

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

fn cache() -> &'static Mutex<HashMap<String, Option<Extent>>> {
    static CACHE: OnceLock<Mutex<HashMap<String, Option<Extent>>>> = OnceLock::new();
    CACHE.get_or_init(|| Mutex::new(HashMap::new()))
}

/// The explored area of a grid PNG (`None`: nothing explored, or not a grid).
pub fn explored(png: &[u8]) -> Option<Extent> {
    let grid = crate::images::grid_from_png(png, 1.0).ok()?;
    let cols = grid.cols();
    let mut e: Option<Extent> = None;
    for (i, c) in grid.cells().iter().enumerate() {
        if *c == CellKind::Unknown {
            continue;
        }
        let (r, c) = ((i / cols) as i64, (i % cols) as i64);
        e = Some(match e {
            None => Extent {
                r0: r,
                r1: r + 1,
                c0: c,
                c1: c + 1,
            },
            Some(e) => Extent {
                r0: e.r0.min(r),
                r1: e.r1.max(r + 1),
                c0: e.c0.min(c),
                c1: e.c1.max(c + 1),
            },
        });
    }
    e
}

/// The explored area of the grid stored under `sha256` at `path`, cached; read and decoded
/// off the async workers.
pub async fn explored_cached(sha256: &str, path: std::path::PathBuf) -> Option<Extent> {
    if let Some(e) = cache().lock().ok().and_then(|c| c.get(sha256).copied()) {
        return e;
    }
    let e = tokio::task::spawn_blocking(move || {
        let bytes = std::fs::read(path).ok()?;
        explored(&bytes)
    })
    .await
    .ok()
    .flatten();
    if let Ok(mut c) = cache().lock() {
        if c.len() >= CACHE_MAX {
            c.clear();
        }
        c.insert(sha256.to_string(), e);
    }
    e
}

/// The palette: free, occupied, unknown (as on the rendered map and the legend).
const FREE: [u8; 3] = [246, 243, 233];
const OCCUPIED: [u8; 3] = [31, 38, 51];
const UNKNOWN: [u8; 3] = [123, 132, 148];

/// A grid PNG (8-bit grey, one pixel per cell) in the map's colours, one pixel per cell.
pub fn coloured(png: &[u8]) -> Option<Vec<u8>> {
    let grid = crate::images::grid_from_png(png, 1.0).ok()?;
    let mut img = image::RgbImage::new(grid.cols() as u32, grid.rows() as u32);
    for (px, c) in img.pixels_mut().zip(grid.cells()) {
        *px = image::Rgb(match c {
            CellKind::Free => FREE,
            CellKind::Occupied => OCCUPIED,
            CellKind::Unknown => UNKNOWN,
        });
    }
    Some(crate::images::png_rgb(&img))
}

/// `GET /grids/{sha}`: the occupancy grid stored under `sha`, coloured ([`coloured`]); 404 for
/// any other image.
pub async fn grid_png(
    axum::extract::State(state): axum::extract::State<super::AppState>,
    _: super::auth::AnyUser,
    axum::extract::Path(sha): axum::extract::Path<String>,
) -> Result<axum::response::Response, super::AppError> {
    use axum::response::IntoResponse;
    if !super::assets::valid_sha(&sha) || state.store().image_mime(&sha).await?.is_none() {
        return Err(super::AppError::NotFound);
    }
    let path = state.data().image_path(&sha);
    let png = tokio::task::spawn_blocking(move || coloured(&std::fs::read(path).ok()?))
        .await
        .map_err(|e| super::AppError::Internal(e.into()))?
        .ok_or(super::AppError::NotFound)?;
    Ok((
        [
            (axum::http::header::CONTENT_TYPE, "image/png"),
            // Content-addressed: the grid behind a hash never changes.
            (
                axum::http::header::CACHE_CONTROL,
                "private, max-age=31536000, immutable",
            ),
        ],
        png,
    )
        .into_response())
}

/// A frontier's badge on the map.
#[derive(Debug, Clone)]
pub struct MarkerView {
    /// The letter (ids over three characters are cut, as on the rendered map).
    pub letter: String,
    /// The text drawn (at most four characters, `…` included).
    pub text: String,
    /// Badge centre, in cells (x = column, y = row).
    pub x: f64,
    /// See `x`.
    pub y: f64,
    /// The frontier cell's centre.
    pub ax: f64,
    /// See `ax`.
    pub ay: f64,
    /// Drawn away from its cell (a leader line joins them).
    pub moved: bool,
}

/// Everything the template draws, in cells.
#[derive(Debug, Clone)]
pub struct MapView {
    /// `viewBox` of the SVG: x, y, width, height.
    pub view_box: String,
    /// The grid image's URL and its size in cells (columns, rows).
    pub grid_url: String,
    /// Columns.
    pub cols: i64,
    /// Rows.
    pub rows: i64,
    /// Trajectory as SVG `points`.
    pub trajectory: String,
    /// The agent: centre and heading in degrees (0 = towards +x, clockwise), if logged.
    pub agent: Option<(f64, f64, f64)>,
    /// Badge side, corner radius, font size, stroke widths, all in cells.
    pub badge: f64,
    /// See `badge`.
    pub radius: f64,
    /// See `badge`.
    pub font: f64,
    /// A thin line (1.5 px) in cells.
    pub thin: f64,
    /// The agent arrow's length in cells.
    pub arrow: f64,
    /// Frontier badges, in card order.
    pub markers: Vec<MarkerView>,
    /// The scale bar: left end x, y, length (cells) and its label (`1 m`).
    pub scale: (f64, f64, f64, String),
    /// Frontiers without a cell (no badge): their letters.
    pub unplaced: Vec<String>,
}

/// A number however the template passes it (by value or by reference).
pub trait Num {
    /// The number.
    fn value(&self) -> f64;
}

impl Num for f64 {
    fn value(&self) -> f64 {
        *self
    }
}

impl<T: Num> Num for &T {
    fn value(&self) -> f64 {
        (**self).value()
    }
}

fn fmt(v: f64) -> String {
    let s = format!("{v:.2}");
    let s = s.trim_end_matches('0').trim_end_matches('.');
    if s == "-0" { "0".into() } else { s.to_string() }
}

impl MapView {
    /// `x y` of a badge's top-left corner, for the template.
    pub fn corner(&self, m: &MarkerView) -> (String, String) {
        (fmt(m.x - self.badge / 2.0), fmt(m.y - self.badge / 2.0))
    }
    /// A number as the SVG gets it.
    pub fn n(&self, v: impl Num) -> String {
        fmt(v.value())
    }
    /// The agent arrow's polygon points (a chevron pointing along the heading).
    pub fn arrow_points(&self) -> String {
        let Some((x, y, deg)) = self.agent else {
            return String::new();
        };
        let (s, c) = deg.to_radians().sin_cos();
        let l = self.arrow;
        let pts = [
            (0.6 * l, 0.0),
            (-0.4 * l, 0.45 * l),
            (-0.15 * l, 0.0),
            (-0.4 * l, -0.45 * l),
        ];
        pts.iter()
            .map(|(px, py)| format!("{},{}", fmt(x + px * c - py * s), fmt(y + px * s + py * c)))
            .collect::<Vec<_>>()
            .join(" ")
    }
}

/// The text on a badge: the id, cut to four characters with `…` beyond three.
fn badge_text(id: &str) -> String {
    if id.chars().count() <= 3 {
        id.to_string()
    } else {
        let cut: String = id.chars().take(2).collect();
        format!("{cut}…")
    }
}

/// Lays out the map of a step: crop, badges, scale. `explored` is the grid's explored area.
pub fn layout(grid: &GridView, frontiers: &[FrontierView], explored: Option<Extent>) -> MapView {
    let (rows, cols) = grid.size;
    let centre = |(r, c): (i64, i64)| (c as f64 + 0.5, r as f64 + 0.5);
    // What must be in view: the explored cells, the trajectory, the agent, every frontier cell.
    let mut pts: Vec<(f64, f64)> = Vec::new();
    if let Some(e) = explored {
        pts.push((e.c0 as f64, e.r0 as f64));
        pts.push((e.c1 as f64, e.r1 as f64));
    }
    pts.extend(grid.trajectory.iter().map(|&p| centre(p)));
    pts.extend(grid.agent.map(centre));
    pts.extend(frontiers.iter().filter_map(|f| f.cell).map(centre));
    if pts.is_empty() {
        pts.push((0.0, 0.0));
        pts.push((cols as f64, rows as f64));
    }
    let (mut x0, mut y0, mut x1, mut y1) = pts.iter().fold(
        (f64::MAX, f64::MAX, f64::MIN, f64::MIN),
        |(a, b, c, d), &(x, y)| (a.min(x), b.min(y), c.max(x), d.max(y)),
    );
    // A margin of 8 % a side (at least 3 cells), then no thinner than 3 : 4 either way.
    let m = ((x1 - x0).max(y1 - y0) * 0.08).max(3.0);
    x0 -= m;
    y0 -= m;
    x1 += m;
    y1 += m;
    let (w, h) = (x1 - x0, y1 - y0);
    if w < h * 0.75 {
        let grow = h * 0.75 - w;
        x0 -= grow / 2.0;
        x1 += grow / 2.0;
    } else if h < w * 0.75 {
        let grow = w * 0.75 - h;
        y0 -= grow / 2.0;
        y1 += grow / 2.0;
    }
    let (w, h) = (x1 - x0, y1 - y0);
    // Cells per CSS pixel at the nominal width.
    let per_px = w / NOMINAL_PX;
    let badge = BADGE_PX * per_px;
    let agent = grid.agent.map(|a| {
        let (x, y) = centre(a);
        let from = grid
            .trajectory
            .iter()
            .rev()
            .map(|&p| centre(p))
            .find(|&(px, py)| (px - x).abs() + (py - y).abs() > 0.0);
        let deg = from.map_or(-90.0, |(px, py)| (y - py).atan2(x - px).to_degrees());
        (x, y, deg)
    });
    // Badges: at their cell when it is clear, else on the nearest clear spot around it.
    let clear = badge * 1.1;
    let mut taken: Vec<(f64, f64)> = agent.iter().map(|a| (a.0, a.1)).collect();
    let mut markers = Vec::new();
    let mut unplaced = Vec::new();
    for f in frontiers {
        let Some(cell) = f.cell else {
            unplaced.push(f.letter.clone());
            continue;
        };
        let (ax, ay) = centre(cell);
        let free = |x: f64, y: f64, taken: &[(f64, f64)]| {
            taken
                .iter()
                .all(|&(tx, ty)| (tx - x).abs() >= clear || (ty - y).abs() >= clear)
        };
        let mut at = (ax, ay);
        if !free(ax, ay, &taken) {
            'search: for ring in 1..=6 {
                let r = clear * ring as f64;
                for k in 0..16 {
                    let t = std::f64::consts::TAU * k as f64 / 16.0 - std::f64::consts::FRAC_PI_2;
                    let (x, y) = (ax + r * t.cos(), ay + r * t.sin());
                    if free(x, y, &taken) {
                        at = (x, y);
                        break 'search;
                    }
                }
            }
        }
        taken.push(at);
        markers.push(MarkerView {
            letter: f.letter.clone(),
            text: badge_text(&f.letter),
            x: at.0,
            y: at.1,
            ax,
            ay,
            moved: at != (ax, ay),
        });
    }
    // The scale bar: 1 m, or the next round length that is at least 40 px long.
    let res = grid.resolution_m.max(f64::MIN_POSITIVE);
    let metres = [1.0, 2.0, 5.0, 10.0, 20.0, 50.0, 100.0]
        .into_iter()
        .find(|m| m / res >= 40.0 * per_px)
        .unwrap_or(100.0);
    let label = format!("{} m", fmt(metres));
    MapView {
        view_box: format!("{} {} {} {}", fmt(x0), fmt(y0), fmt(w), fmt(h)),
        grid_url: format!("/grids/{}", grid.sha256),
        cols,
        rows,
        trajectory: grid
            .trajectory
            .iter()
            .chain(grid.agent.as_ref())
            .map(|&p| {
                let (x, y) = centre(p);
                format!("{},{}", fmt(x), fmt(y))
            })
            .collect::<Vec<_>>()
            .join(" "),
        agent,
        badge,
        radius: badge * 0.18,
        font: badge * 0.62,
        thin: 1.5 * per_px,
        arrow: 34.0 * per_px,
        markers,
        scale: (x0 + 12.0 * per_px, y1 - 14.0 * per_px, metres / res, label),
        unplaced,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::store::step_view::Continuity;

    fn frontier(letter: &str, cell: Option<(i64, i64)>) -> FrontierView {
        FrontierView {
            id: 0,
            letter: letter.into(),
            image_sha256: String::new(),
            has_thumb: false,
            cell,
            seen: Continuity::default(),
        }
    }

    #[test]
    fn the_grid_in_the_map_palette() {
        let g = crate::calib::grid::Grid::from_rows(&[".#?"], 0.1).unwrap();
        let png = coloured(&crate::images::grid_to_png(&g)).unwrap();
        let img = image::load_from_memory(&png).unwrap().to_rgb8();
        let px: Vec<[u8; 3]> = img.pixels().map(|p| p.0).collect();
        assert_eq!(px, [FREE, OCCUPIED, UNKNOWN]);
        assert_eq!(coloured(b"not a png"), None);
    }

    #[test]
    fn explored_area_of_a_grid() {
        let g =
            crate::calib::grid::Grid::from_rows(&["????", "?..?", "?#??", "????"], 0.1).unwrap();
        let e = explored(&crate::images::grid_to_png(&g)).unwrap();
        assert_eq!(
            e,
            Extent {
                r0: 1,
                r1: 3,
                c0: 1,
                c1: 3
            }
        );
        let unknown = crate::calib::grid::Grid::from_rows(&["??", "??"], 0.1).unwrap();
        assert_eq!(explored(&crate::images::grid_to_png(&unknown)), None);
        assert_eq!(explored(b"not a png"), None);
    }

    #[test]
    fn crops_to_the_explored_area_keeps_badges_apart_and_scales_one_metre() {
        let grid = GridView {
            sha256: "0".repeat(64),
            size: (400, 400),
            resolution_m: 0.05,
            agent: Some((110, 110)),
            trajectory: vec![(100, 100), (105, 105)],
        };
        let fs = [
            frontier("A", Some((120, 120))),
            frontier("B", Some((120, 121))),
            frontier("C", None),
        ];
        let explored = Some(Extent {
            r0: 90,
            r1: 140,
            c0: 95,
            c1: 150,
        });
        let m = layout(&grid, &fs, explored);
        let v: Vec<f64> = m.view_box.split(' ').map(|s| s.parse().unwrap()).collect();
        // The explored 55 × 50 cells with a margin, not the 400 × 400 grid.
        assert!(v[0] < 95.0 && v[0] > 80.0 && v[2] < 80.0, "{v:?}");
        assert!(v[1] < 90.0 && v[3] < 80.0, "{v:?}");
        // Badges never overlap (A and B are on neighbouring cells) and B has a leader line.
        let (a, b) = (&m.markers[0], &m.markers[1]);
        assert!(!a.moved && b.moved);
        assert!((a.x - b.x).abs() >= m.badge || (a.y - b.y).abs() >= m.badge);
        assert_eq!(m.unplaced, ["C"]);
        // 1 m = 20 cells at 5 cm a cell; the badge is BADGE_PX at the nominal width.
        assert_eq!(m.scale.3, "1 m");
        assert!((m.scale.2 - 20.0).abs() < 1e-9);
        assert!((m.badge / v[2] * NOMINAL_PX - BADGE_PX).abs() < 1e-9);
        // The agent came from (105, 105): heading down-right, 45°.
        let (_, _, deg) = m.agent.unwrap();
        assert!((deg - 45.0).abs() < 1e-9, "{deg}");
        assert_eq!(badge_text("ABCDEF"), "AB…");
    }
}
