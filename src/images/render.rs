//! The occupancy map annotators see: free / occupied / unknown in the step page's palette, the
//! trajectory, the agent, and every frontier with a cell marked by a lettered disc carrying the
//! same letter as its snapshot card (ids longer than three characters in smaller type, longer
//! than six cut with `…`, so a marker's size never depends on its id).
//!
//! Markers never overlap: a marker that would touch an earlier one (or the agent) is moved to
//! the nearest free spot around its cell and joined to the cell by a leader line. The renderer
//! returns where it put each marker, and every marker has a ring of [`MARKER_RING`], a colour
//! used nowhere else, so tests can count markers in the pixels.

use super::{font, grid_colour};
use crate::calib::grid::{CellKind, Grid};
use image::{Rgb, RgbImage};

/// Free cells: the colour of the step page's map and legend (one palette for every map).
pub const FREE: Rgb<u8> = Rgb(grid_colour::FREE);
/// Occupied cells (walls, furniture).
pub const OCCUPIED: Rgb<u8> = Rgb(grid_colour::OCCUPIED);
/// Unknown cells and the margin.
pub const UNKNOWN: Rgb<u8> = Rgb(grid_colour::UNKNOWN);
/// The trajectory line.
pub const TRAJECTORY: Rgb<u8> = Rgb([37, 99, 235]);
/// The agent disc.
pub const AGENT: Rgb<u8> = Rgb([220, 38, 38]);
/// Fill of frontier markers, their leader lines and anchor dots.
pub const MARKER_FILL: Rgb<u8> = Rgb([126, 34, 206]);
/// Ring of frontier markers; appears nowhere else on a map.
pub const MARKER_RING: Rgb<u8> = Rgb([250, 204, 21]);
/// Letters on markers and the agent's outline.
pub const WHITE: Rgb<u8> = Rgb([255, 255, 255]);

/// Target length of the map's longer side; grids are scaled up by an integer factor towards it.
pub const TARGET_PX: usize = 640;
/// Scale of the marker letters (font pixels → image pixels).
const LETTER_SCALE: u32 = 2;
/// Ids up to this many characters are drawn at [`LETTER_SCALE`]; longer ones at half of it, up
/// to twice as many characters, and beyond that cut with `…`: a marker never grows with its id.
const FULL_LABEL_CHARS: usize = 3;

/// The text and scale of a frontier's marker.
fn label(id: &str) -> (String, u32) {
    let n = id.chars().count();
    if n <= FULL_LABEL_CHARS {
        (id.to_string(), LETTER_SCALE)
    } else if n <= 2 * FULL_LABEL_CHARS {
        (id.to_string(), LETTER_SCALE / 2)
    } else {
        let cut: String = id.chars().take(2 * FULL_LABEL_CHARS - 1).collect();
        (format!("{cut}…"), LETTER_SCALE / 2)
    }
}

/// A frontier to mark.
#[derive(Debug, Clone)]
pub struct MapFrontier<'a> {
    /// Its letter.
    pub id: &'a str,
    /// Its cell `(row, col)`; frontiers without a cell cannot be placed and get no marker.
    pub cell: Option<(usize, usize)>,
}

/// What to draw.
#[derive(Debug, Clone)]
pub struct MapInput<'a> {
    /// The occupancy grid.
    pub grid: &'a Grid,
    /// The agent's cell.
    pub agent: Option<(usize, usize)>,
    /// Past agent cells, oldest first (the line ends at the agent).
    pub trajectory: &'a [(usize, usize)],
    /// The frontiers, in the step's order.
    pub frontiers: &'a [MapFrontier<'a>],
}

/// Where a marker was drawn, in image pixels.
#[derive(Debug, Clone, PartialEq)]
pub struct Marker {
    /// The frontier's letter.
    pub id: String,
    /// Centre of the disc.
    pub center: (i64, i64),
    /// Radius of the disc (ring included).
    pub radius: i64,
    /// Centre of the frontier's cell.
    pub anchor: (i64, i64),
}

/// A rendered map.
#[derive(Debug, Clone)]
pub struct RenderedMap {
    /// The picture.
    pub image: RgbImage,
    /// One entry per frontier that has a cell, in the step's order.
    #[cfg_attr(not(feature = "test-support"), allow(dead_code))]
    pub markers: Vec<Marker>,
    /// Image pixels per grid cell.
    #[cfg_attr(not(feature = "test-support"), allow(dead_code))]
    pub scale: u32,
}

struct Canvas {
    img: RgbImage,
}

impl Canvas {
    fn put(&mut self, x: i64, y: i64, c: Rgb<u8>) {
        if x >= 0 && y >= 0 && (x as u32) < self.img.width() && (y as u32) < self.img.height() {
            self.img.put_pixel(x as u32, y as u32, c);
        }
    }
    fn disc(&mut self, cx: i64, cy: i64, r: i64, c: Rgb<u8>) {
        for dy in -r..=r {
            for dx in -r..=r {
                if dx * dx + dy * dy <= r * r {
                    self.put(cx + dx, cy + dy, c);
                }
            }
        }
    }
    /// A thick line: a disc stamped at every step of a Bresenham walk.
    fn line(&mut self, a: (i64, i64), b: (i64, i64), half: i64, c: Rgb<u8>) {
        let (mut x, mut y) = a;
        let dx = (b.0 - a.0).abs();
        let dy = -(b.1 - a.1).abs();
        let sx = if a.0 < b.0 { 1 } else { -1 };
        let sy = if a.1 < b.1 { 1 } else { -1 };
        let mut err = dx + dy;
        loop {
            self.disc(x, y, half, c);
            if (x, y) == b {
                break;
            }
            let e2 = 2 * err;
            if e2 >= dy {
                err += dy;
                x += sx;
            }
            if e2 <= dx {
                err += dx;
                y += sy;
            }
        }
    }
}

fn marker_radius(id: &str) -> i64 {
    let (text, scale) = label(id);
    let w = font::text_width(&text, scale) as i64;
    let h = font::text_height(scale) as i64;
    // The text box's half-diagonal plus room for the 2-pixel ring.
    let half_diag = (((w * w + h * h) as f64).sqrt() / 2.0).ceil() as i64;
    (half_diag + 3).max(11)
}

/// Renders the map of one step.
pub fn render_map(input: &MapInput<'_>) -> RenderedMap {
    let grid = input.grid;
    let (rows, cols) = (grid.rows(), grid.cols());
    let scale = (TARGET_PX / rows.max(cols)).clamp(1, 8) as i64;
    let max_r = input
        .frontiers
        .iter()
        .map(|f| marker_radius(f.id))
        .max()
        .unwrap_or(11);
    let margin = max_r + 4;
    let width = cols as i64 * scale + 2 * margin;
    let height = rows as i64 * scale + 2 * margin;
    let mut cv = Canvas {
        img: RgbImage::from_pixel(width as u32, height as u32, UNKNOWN),
    };
    for r in 0..rows {
        for c in 0..cols {
            let color = match grid.cell(r, c) {
                Some(CellKind::Free) => FREE,
                Some(CellKind::Occupied) => OCCUPIED,
                _ => continue,
            };
            let (x0, y0) = (margin + c as i64 * scale, margin + r as i64 * scale);
            for y in y0..y0 + scale {
                for x in x0..x0 + scale {
                    cv.img.put_pixel(x as u32, y as u32, color);
                }
            }
        }
    }
    let center = |(r, c): (usize, usize)| -> (i64, i64) {
        (
            margin + c as i64 * scale + scale / 2,
            margin + r as i64 * scale + scale / 2,
        )
    };
    let inside = |(r, c): &(usize, usize)| *r < rows && *c < cols;

    // Trajectory, ending at the agent.
    let mut path: Vec<(i64, i64)> = input
        .trajectory
        .iter()
        .filter(|p| inside(p))
        .map(|&p| center(p))
        .collect();
    if let Some(a) = input.agent.filter(inside) {
        path.push(center(a));
    }
    let half = (scale / 3).max(1);
    for w in path.windows(2) {
        cv.line(w[0], w[1], half, TRAJECTORY);
    }
    for p in &path {
        cv.disc(p.0, p.1, half + 1, TRAJECTORY);
    }
    let agent_r = (scale * 3 / 2).max(6);
    let agent_px = input.agent.filter(inside).map(center);

    // Place markers: at the cell when free, else the nearest free spot on rings around it.
    let mut placed: Vec<Marker> = Vec::new();
    let fits = |p: (i64, i64), r: i64, placed: &[Marker]| -> bool {
        if p.0 - r < 0 || p.1 - r < 0 || p.0 + r >= width || p.1 + r >= height {
            return false;
        }
        let clear = |q: (i64, i64), rq: i64| {
            let (dx, dy) = (p.0 - q.0, p.1 - q.1);
            let min = r + rq + 3;
            dx * dx + dy * dy >= min * min
        };
        placed.iter().all(|m| clear(m.center, m.radius))
            && agent_px.is_none_or(|a| clear(a, agent_r))
    };
    for f in input.frontiers {
        let Some(cell) = f.cell.filter(inside) else {
            continue;
        };
        let anchor = center(cell);
        let r = marker_radius(f.id);
        let mut spot = None;
        if fits(anchor, r, &placed) {
            spot = Some(anchor);
        }
        let mut ring = 1;
        while spot.is_none() && ring <= 12 {
            let dist = ring as f64 * (r as f64 + 2.0);
            let steps = 8 * ring;
            for k in 0..steps {
                let t = std::f64::consts::TAU * k as f64 / steps as f64;
                let p = (
                    anchor.0 + (dist * t.cos()).round() as i64,
                    anchor.1 + (dist * t.sin()).round() as i64,
                );
                if fits(p, r, &placed) {
                    spot = Some(p);
                    break;
                }
            }
            ring += 1;
        }
        placed.push(Marker {
            id: f.id.to_string(),
            center: spot.unwrap_or(anchor),
            radius: r,
            anchor,
        });
    }

    // Agent first, then leaders, then the markers on top so no line cuts a ring.
    if let Some(a) = agent_px {
        cv.disc(a.0, a.1, agent_r, WHITE);
        cv.disc(a.0, a.1, agent_r - 2, AGENT);
    }
    for m in &placed {
        if m.center != m.anchor {
            cv.line(m.anchor, m.center, 1, MARKER_FILL);
            cv.disc(m.anchor.0, m.anchor.1, 3, MARKER_FILL);
        }
    }
    for m in &placed {
        cv.disc(m.center.0, m.center.1, m.radius, MARKER_RING);
        cv.disc(m.center.0, m.center.1, m.radius - 2, MARKER_FILL);
        let (text, scale) = label(&m.id);
        let tw = font::text_width(&text, scale) as i64;
        let th = font::text_height(scale) as i64;
        font::draw_text(
            &mut cv.img,
            m.center.0 - tw / 2,
            m.center.1 - th / 2,
            &text,
            scale,
            WHITE,
        );
    }
    RenderedMap {
        image: cv.img,
        markers: placed,
        scale: scale as u32,
    }
}

/// Counts 8-connected blobs of exactly `color` with at least `min_pixels` pixels; used to count
/// markers in a rendered map.
#[cfg(any(test, feature = "test-support"))]
pub fn count_blobs(img: &RgbImage, color: Rgb<u8>, min_pixels: usize) -> usize {
    let (w, h) = (img.width() as usize, img.height() as usize);
    let mut seen = vec![false; w * h];
    let mut count = 0;
    let mut stack = Vec::new();
    for start in 0..w * h {
        if seen[start] || *img.get_pixel((start % w) as u32, (start / w) as u32) != color {
            continue;
        }
        seen[start] = true;
        stack.push(start);
        let mut size = 0;
        while let Some(i) = stack.pop() {
            size += 1;
            let (x, y) = ((i % w) as i64, (i / w) as i64);
            for dy in -1..=1 {
                for dx in -1..=1 {
                    let (nx, ny) = (x + dx, y + dy);
                    if nx < 0 || ny < 0 || nx >= w as i64 || ny >= h as i64 {
                        continue;
                    }
                    let j = ny as usize * w + nx as usize;
                    if !seen[j] && *img.get_pixel(nx as u32, ny as u32) == color {
                        seen[j] = true;
                        stack.push(j);
                    }
                }
            }
        }
        if size >= min_pixels {
            count += 1;
        }
    }
    count
}

#[cfg(test)]
mod tests {
    use super::*;

    fn open_grid(n: usize) -> Grid {
        let rows: Vec<String> = (0..n).map(|_| ".".repeat(n)).collect();
        Grid::from_rows(&rows, 0.1).unwrap()
    }

    #[test]
    fn crowded_frontiers_each_get_a_separate_marker() {
        let g = open_grid(40);
        let ids: Vec<String> = (0..12).map(|i| ((b'A' + i) as char).to_string()).collect();
        // All twelve on (almost) the same cell, next to the agent.
        let fs: Vec<MapFrontier> = ids
            .iter()
            .enumerate()
            .map(|(i, id)| MapFrontier {
                id,
                cell: Some((20, 20 + i % 2)),
            })
            .collect();
        let m = render_map(&MapInput {
            grid: &g,
            agent: Some((21, 21)),
            trajectory: &[(5, 5), (10, 12)],
            frontiers: &fs,
        });
        assert_eq!(m.markers.len(), 12);
        for (i, a) in m.markers.iter().enumerate() {
            for b in &m.markers[i + 1..] {
                let (dx, dy) = (a.center.0 - b.center.0, a.center.1 - b.center.1);
                assert!(dx * dx + dy * dy > (a.radius + b.radius).pow(2));
            }
        }
        assert_eq!(count_blobs(&m.image, MARKER_RING, 20), 12);
    }

    #[test]
    fn markers_show_their_letters_and_cells_outside_are_skipped() {
        let g = open_grid(30);
        let fs = [
            MapFrontier {
                id: "A",
                cell: Some((2, 2)),
            },
            MapFrontier {
                id: "B",
                cell: Some((27, 27)),
            },
            MapFrontier {
                id: "C",
                cell: None,
            },
            MapFrontier {
                id: "D",
                cell: Some((99, 0)),
            },
        ];
        let m = render_map(&MapInput {
            grid: &g,
            agent: None,
            trajectory: &[],
            frontiers: &fs,
        });
        assert_eq!(m.markers.len(), 2);
        assert_eq!(count_blobs(&m.image, MARKER_RING, 20), 2);
        // White letter pixels inside each disc.
        for mk in &m.markers {
            let white = (-mk.radius..=mk.radius)
                .flat_map(|dy| (-mk.radius..=mk.radius).map(move |dx| (dx, dy)))
                .filter(|(dx, dy)| {
                    *m.image
                        .get_pixel((mk.center.0 + dx) as u32, (mk.center.1 + dy) as u32)
                        == WHITE
                })
                .count();
            assert!(white > 20, "marker {} has {white} letter pixels", mk.id);
        }
        assert_eq!(m.scale, 8);
    }

    #[test]
    fn a_long_id_never_grows_the_marker_or_the_map() {
        let g = open_grid(30);
        let map = |id: &str| {
            let fs = [MapFrontier {
                id,
                cell: Some((10, 10)),
            }];
            render_map(&MapInput {
                grid: &g,
                agent: None,
                trajectory: &[],
                frontiers: &fs,
            })
        };
        let short = map("ABC");
        for id in ["ABCD", "ABCDEF", "ABCDEFGHIJKLMNOP", &"W".repeat(5000)] {
            let long = map(id);
            let ((w, h), (sw, sh)) = (long.image.dimensions(), short.image.dimensions());
            assert!(w <= sw && h <= sh, "{id}: {w}×{h} > {sw}×{sh}");
            assert!(long.markers[0].radius <= short.markers[0].radius, "{id}");
            assert_eq!(long.markers[0].id, id);
        }
        assert_eq!(label("ABCDEFG"), ("ABCDE…".to_string(), 1));
    }

    #[test]
    fn palette_marks_cell_kinds() {
        let g = Grid::from_rows(&[".#?"], 0.1).unwrap();
        let m = render_map(&MapInput {
            grid: &g,
            agent: None,
            trajectory: &[],
            frontiers: &[],
        });
        let s = m.scale;
        let margin = (m.image.width() - 3 * s) / 2;
        let y = m.image.height() / 2;
        // The step page's palette (its map, its legend): one set of colours for every map.
        let [free, occupied, unknown] = grid_colour::PALETTE.map(Rgb);
        assert_eq!(*m.image.get_pixel(margin + s / 2, y), free);
        assert_eq!(*m.image.get_pixel(margin + s + s / 2, y), occupied);
        assert_eq!(*m.image.get_pixel(margin + 2 * s + s / 2, y), unknown);
    }
}
