//! Occupancy grids and the geodesic distance on them (SPEC section 1).
//!
//! Cells are free, occupied or unknown; only free cells (and the agent's own cell) are walkable.
//! Moves are 8-connected: orthogonal cost 1, diagonal cost √2, and a diagonal move is allowed
//! only when both orthogonal cells it cuts past are walkable (no corner cutting). Distance in
//! metres is the cell cost times the grid's resolution.

use std::collections::VecDeque;
use std::fmt;

/// One occupancy cell.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Cell {
    /// Walkable.
    Free,
    /// An obstacle.
    Occupied,
    /// Not yet observed; not walkable.
    Unknown,
}

/// Why an occupancy grid cannot be built.
#[derive(Debug, Clone, PartialEq)]
pub enum GridError {
    /// No rows or no columns.
    Empty,
    /// `rows[row]` is not as long as `rows[0]`.
    RaggedRow {
        /// The offending row.
        row: usize,
        /// Its length in characters.
        len: usize,
        /// The first row's length.
        expected: usize,
    },
    /// `rows[row]` holds a character other than `.`, `#`, `?`.
    BadChar {
        /// Row index.
        row: usize,
        /// Column index (in characters).
        col: usize,
        /// The character.
        ch: char,
    },
    /// A PNG pixel is not 255, 0 or 127.
    BadPixel {
        /// Row (y) of the pixel.
        row: usize,
        /// Column (x) of the pixel.
        col: usize,
        /// Its grey value.
        value: u8,
    },
    /// The pixel buffer does not hold `width × height` bytes.
    BadBuffer,
    /// The resolution is not a finite positive number of metres.
    BadResolution(f64),
}

impl fmt::Display for GridError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            GridError::Empty => write!(f, "the occupancy grid is empty"),
            GridError::RaggedRow { row, len, expected } => write!(
                f,
                "rows[{row}]: has {len} cells but rows[0] has {expected} (rows must be of equal length)"
            ),
            GridError::BadChar { row, col, ch } => write!(
                f,
                "rows[{row}]: column {col} is {ch:?}; use '.' free, '#' occupied, '?' unknown"
            ),
            GridError::BadPixel { row, col, value } => write!(
                f,
                "pixel (row {row}, col {col}) has grey value {value}; use 255 free, 0 occupied, 127 unknown"
            ),
            GridError::BadBuffer => write!(f, "pixel buffer size does not match width × height"),
            GridError::BadResolution(r) => {
                write!(f, "resolution_m: must be a finite number > 0, got {r}")
            }
        }
    }
}

impl std::error::Error for GridError {}

/// A rectangular occupancy grid, row 0 at the top.
#[derive(Debug, Clone, PartialEq)]
pub struct Grid {
    rows: usize,
    cols: usize,
    cells: Vec<Cell>,
    resolution_m: f64,
}

impl Grid {
    /// Builds a grid from cells in row-major order.
    ///
    /// ```
    /// use ptp_calib::calib::grid::{Cell, Grid};
    /// let g = Grid::new(1, 2, vec![Cell::Free, Cell::Occupied], 0.1).unwrap();
    /// assert_eq!(g.cell(0, 1), Some(Cell::Occupied));
    /// ```
    pub fn new(
        rows: usize,
        cols: usize,
        cells: Vec<Cell>,
        resolution_m: f64,
    ) -> Result<Self, GridError> {
        if !(resolution_m.is_finite() && resolution_m > 0.0) {
            return Err(GridError::BadResolution(resolution_m));
        }
        if rows == 0 || cols == 0 {
            return Err(GridError::Empty);
        }
        if cells.len() != rows * cols {
            return Err(GridError::BadBuffer);
        }
        Ok(Grid {
            rows,
            cols,
            cells,
            resolution_m,
        })
    }

    /// Parses the `rows` text form: `.` free, `#` occupied, `?` unknown.
    ///
    /// ```
    /// use ptp_calib::calib::grid::Grid;
    /// let g = Grid::from_rows(&["..#", "?.."], 0.1).unwrap();
    /// assert_eq!((g.rows(), g.cols()), (2, 3));
    /// assert!(Grid::from_rows(&["..", "."], 0.1).is_err());
    /// ```
    pub fn from_rows<S: AsRef<str>>(rows: &[S], resolution_m: f64) -> Result<Self, GridError> {
        let expected = rows
            .first()
            .map(|r| r.as_ref().chars().count())
            .unwrap_or(0);
        let mut cells = Vec::with_capacity(rows.len() * expected);
        for (r, line) in rows.iter().enumerate() {
            let line = line.as_ref();
            let len = line.chars().count();
            if len != expected {
                return Err(GridError::RaggedRow {
                    row: r,
                    len,
                    expected,
                });
            }
            for (c, ch) in line.chars().enumerate() {
                cells.push(match ch {
                    '.' => Cell::Free,
                    '#' => Cell::Occupied,
                    '?' => Cell::Unknown,
                    _ => return Err(GridError::BadChar { row: r, col: c, ch }),
                });
            }
        }
        Grid::new(rows.len(), expected, cells, resolution_m)
    }

    /// Parses 8-bit grey pixels (one per cell, row-major): 255 free, 0 occupied, 127 unknown.
    ///
    /// ```
    /// use ptp_calib::calib::grid::{Cell, Grid};
    /// let g = Grid::from_gray(2, 1, &[255, 127], 0.05).unwrap();
    /// assert_eq!(g.cell(0, 1), Some(Cell::Unknown));
    /// assert!(Grid::from_gray(1, 1, &[37], 0.05).is_err());
    /// ```
    pub fn from_gray(
        width: usize,
        height: usize,
        pixels: &[u8],
        resolution_m: f64,
    ) -> Result<Self, GridError> {
        if pixels.len() != width * height {
            return Err(GridError::BadBuffer);
        }
        let mut cells = Vec::with_capacity(pixels.len());
        for (i, &v) in pixels.iter().enumerate() {
            cells.push(match v {
                255 => Cell::Free,
                0 => Cell::Occupied,
                127 => Cell::Unknown,
                _ => {
                    return Err(GridError::BadPixel {
                        row: i / width.max(1),
                        col: i % width.max(1),
                        value: v,
                    });
                }
            });
        }
        Grid::new(height, width, cells, resolution_m)
    }

    /// Number of rows.
    ///
    /// ```
    /// # use ptp_calib::calib::grid::Grid;
    /// assert_eq!(Grid::from_rows(&["..", ".."], 1.0).unwrap().rows(), 2);
    /// ```
    pub fn rows(&self) -> usize {
        self.rows
    }

    /// Number of columns.
    ///
    /// ```
    /// # use ptp_calib::calib::grid::Grid;
    /// assert_eq!(Grid::from_rows(&["..."], 1.0).unwrap().cols(), 3);
    /// ```
    pub fn cols(&self) -> usize {
        self.cols
    }

    /// Metres per cell side.
    ///
    /// ```
    /// # use ptp_calib::calib::grid::Grid;
    /// assert_eq!(Grid::from_rows(&["."], 0.1).unwrap().resolution_m(), 0.1);
    /// ```
    pub fn resolution_m(&self) -> f64 {
        self.resolution_m
    }

    /// The cell at `[row, col]`, or `None` outside the grid.
    ///
    /// ```
    /// # use ptp_calib::calib::grid::{Cell, Grid};
    /// let g = Grid::from_rows(&[".#"], 1.0).unwrap();
    /// assert_eq!(g.cell(0, 0), Some(Cell::Free));
    /// assert_eq!(g.cell(1, 0), None);
    /// ```
    pub fn cell(&self, row: usize, col: usize) -> Option<Cell> {
        (row < self.rows && col < self.cols).then(|| self.cells[row * self.cols + col])
    }

    /// All cells in row-major order.
    ///
    /// ```
    /// # use ptp_calib::calib::grid::{Cell, Grid};
    /// assert_eq!(Grid::from_rows(&["?"], 1.0).unwrap().cells(), &[Cell::Unknown]);
    /// ```
    pub fn cells(&self) -> &[Cell] {
        &self.cells
    }

    /// True when `[row, col]` (signed, may be outside) lies in the grid.
    ///
    /// ```
    /// # use ptp_calib::calib::grid::Grid;
    /// let g = Grid::from_rows(&[".."], 1.0).unwrap();
    /// assert!(g.contains(0, 1) && !g.contains(0, 2) && !g.contains(-1, 0));
    /// ```
    pub fn contains(&self, row: i64, col: i64) -> bool {
        row >= 0 && col >= 0 && (row as usize) < self.rows && (col as usize) < self.cols
    }

    /// Single-source geodesic search from the agent's cell: the distance to every cell at once.
    ///
    /// Returns `None` when `agent` lies outside the grid.
    ///
    /// ```
    /// use ptp_calib::calib::grid::Grid;
    /// let g = Grid::from_rows(&["...", ".#.", "..."], 0.5).unwrap();
    /// let d = g.geodesic_from((0, 0)).unwrap();
    /// assert_eq!(d.distance_m((0, 2)), Some(1.0));       // two steps along the top row
    /// assert_eq!(d.distance_m((1, 1)), None);            // occupied
    /// // (2, 2): every diagonal would cut past the obstacle, so four orthogonal steps × 0.5 m
    /// assert_eq!(d.distance_m((2, 2)), Some(2.0));
    /// ```
    pub fn geodesic_from(&self, agent: (usize, usize)) -> Option<DistanceField> {
        if agent.0 >= self.rows || agent.1 >= self.cols {
            return None;
        }
        let (rows, cols) = (self.rows, self.cols);
        // Work on a copy padded with one non-walkable cell on every side: neighbour offsets are
        // then fixed and no move needs a bounds check.
        let w = cols + 2;
        let mut walkable = vec![false; (rows + 2) * w];
        for r in 0..rows {
            let src = &self.cells[r * cols..(r + 1) * cols];
            for (c, cell) in src.iter().enumerate() {
                walkable[(r + 1) * w + c + 1] = *cell == Cell::Free;
            }
        }
        let start = (agent.0 + 1) * w + agent.1 + 1;
        walkable[start] = true;
        let mut dist = vec![f64::INFINITY; (rows + 2) * w];
        // Only two edge weights exist (1 and √2), so Dijkstra needs no heap: one FIFO queue per
        // weight stays sorted, because nodes settle in non-decreasing order of distance and each
        // queue only ever receives "settled distance + its own weight". Pop the smaller front.
        // An entry is stale when a shorter distance was found after it was queued.
        let mut q1: VecDeque<(f64, u32)> = VecDeque::with_capacity(4 * (rows + cols));
        let mut q2: VecDeque<(f64, u32)> = VecDeque::with_capacity(4 * (rows + cols));
        dist[start] = 0.0;
        q1.push_back((0.0, start as u32));
        let diag = std::f64::consts::SQRT_2;
        loop {
            let take1 = match (q1.front(), q2.front()) {
                (None, None) => break,
                (Some(_), None) => true,
                (None, Some(_)) => false,
                (Some(a), Some(b)) => a.0 <= b.0,
            };
            let (d, u) = if take1 {
                q1.pop_front()
            } else {
                q2.pop_front()
            }
            .expect("non-empty");
            let u = u as usize;
            if d > dist[u] {
                continue;
            }
            let (up, down, left, right) = (u - w, u + w, u - 1, u + 1);
            let (wu, wd, wl, wr) = (
                walkable[up],
                walkable[down],
                walkable[left],
                walkable[right],
            );
            let mut relax = |v: usize, nd: f64, q: &mut VecDeque<(f64, u32)>| {
                if nd < dist[v] {
                    dist[v] = nd;
                    q.push_back((nd, v as u32));
                }
            };
            let d1 = d + 1.0;
            if wu {
                relax(up, d1, &mut q1);
            }
            if wd {
                relax(down, d1, &mut q1);
            }
            if wl {
                relax(left, d1, &mut q1);
            }
            if wr {
                relax(right, d1, &mut q1);
            }
            // Diagonals: the target and both cells cut past must be walkable.
            let d2 = d + diag;
            if wu && wl && walkable[up - 1] {
                relax(up - 1, d2, &mut q2);
            }
            if wu && wr && walkable[up + 1] {
                relax(up + 1, d2, &mut q2);
            }
            if wd && wl && walkable[down - 1] {
                relax(down - 1, d2, &mut q2);
            }
            if wd && wr && walkable[down + 1] {
                relax(down + 1, d2, &mut q2);
            }
        }
        Some(DistanceField {
            cols,
            rows,
            dist,
            resolution_m: self.resolution_m,
        })
    }
}

/// Geodesic distances from one agent cell to every cell of a grid.
#[derive(Debug, Clone)]
pub struct DistanceField {
    rows: usize,
    cols: usize,
    /// Padded with one cell on every side, `(rows + 2) × (cols + 2)`.
    dist: Vec<f64>,
    resolution_m: f64,
}

impl DistanceField {
    /// Distance in cell units (1 per orthogonal step, √2 per diagonal), `None` if unreachable
    /// or outside the grid.
    ///
    /// ```
    /// # use ptp_calib::calib::grid::Grid;
    /// let d = Grid::from_rows(&["..", ".."], 0.1).unwrap().geodesic_from((0, 0)).unwrap();
    /// assert_eq!(d.cost((1, 1)), Some(std::f64::consts::SQRT_2));
    /// ```
    pub fn cost(&self, cell: (usize, usize)) -> Option<f64> {
        if cell.0 >= self.rows || cell.1 >= self.cols {
            return None;
        }
        let d = self.dist[(cell.0 + 1) * (self.cols + 2) + cell.1 + 1];
        d.is_finite().then_some(d)
    }

    /// Distance in metres (cost × resolution), `None` if unreachable or outside the grid.
    ///
    /// ```
    /// # use ptp_calib::calib::grid::Grid;
    /// let d = Grid::from_rows(&["...."], 0.1).unwrap().geodesic_from((0, 0)).unwrap();
    /// assert!((d.distance_m((0, 3)).unwrap() - 0.3).abs() < 1e-12);
    /// ```
    pub fn distance_m(&self, cell: (usize, usize)) -> Option<f64> {
        self.cost(cell).map(|c| c * self.resolution_m)
    }

    /// Distance in metres to a signed cell (`None` if outside, unreachable).
    ///
    /// ```
    /// # use ptp_calib::calib::grid::Grid;
    /// let d = Grid::from_rows(&[".."], 1.0).unwrap().geodesic_from((0, 0)).unwrap();
    /// assert_eq!(d.distance_m_signed(-1, 0), None);
    /// ```
    pub fn distance_m_signed(&self, row: i64, col: i64) -> Option<f64> {
        if row < 0 || col < 0 {
            return None;
        }
        self.distance_m((row as usize, col as usize))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn path_goes_round_a_wall() {
        // The straight line from (0,0) to (0,4) is blocked by the wall in column 2;
        // the gap is at the bottom row.
        let g = Grid::from_rows(&["..#..", "..#..", "....."], 1.0).unwrap();
        let d = g.geodesic_from((0, 0)).unwrap();
        // (0,0) → (2,2) costs √2 + 2: the diagonal (1,1) → (2,2) would cut past the wall at
        // (1,2), so the last metre is orthogonal. By symmetry (2,2) → (0,4) is 2 + √2.
        let want = 2.0 * std::f64::consts::SQRT_2 + 4.0;
        assert!(
            (d.cost((0, 4)).unwrap() - want).abs() < 1e-12,
            "{:?}",
            d.cost((0, 4))
        );
        assert!(d.cost((0, 4)).unwrap() > 4.0);
    }

    #[test]
    fn corner_cutting_refused() {
        // Only a diagonal gap between (0,0) and (1,1): both cut-past cells are occupied.
        let g = Grid::from_rows(&[".#", "#."], 1.0).unwrap();
        let d = g.geodesic_from((0, 0)).unwrap();
        assert_eq!(d.cost((1, 1)), None);
        // One cut-past cell free is not enough either.
        let g = Grid::from_rows(&["..", "#."], 1.0).unwrap();
        let d = g.geodesic_from((0, 0)).unwrap();
        assert_eq!(d.cost((1, 1)), Some(2.0));
    }

    #[test]
    fn unreachable_frontier() {
        let g = Grid::from_rows(&["..#..", "..#..", "..#.."], 0.1).unwrap();
        let d = g.geodesic_from((1, 0)).unwrap();
        assert_eq!(d.distance_m((1, 4)), None);
        assert_eq!(d.distance_m((1, 2)), None);
        assert_eq!(d.distance_m((9, 9)), None);
    }

    #[test]
    fn unknown_cells_are_not_walkable_but_agent_cell_is() {
        let g = Grid::from_rows(&["#?..."], 1.0).unwrap();
        assert_eq!(g.geodesic_from((0, 2)).unwrap().cost((0, 1)), None);
        // Agent stands on an occupied cell (mapping noise): it can still walk off it.
        let d = g.geodesic_from((0, 0)).unwrap();
        assert_eq!(d.cost((0, 0)), Some(0.0));
        assert_eq!(d.cost((0, 2)), None); // (0,1) unknown blocks
        assert!(g.geodesic_from((1, 0)).is_none());
    }

    #[test]
    fn grid_errors_name_the_place() {
        let e = Grid::from_rows(&["...", "..", "..."], 1.0).unwrap_err();
        assert_eq!(
            e,
            GridError::RaggedRow {
                row: 1,
                len: 2,
                expected: 3
            }
        );
        assert!(e.to_string().contains("rows[1]"));
        let e = Grid::from_rows(&["..x"], 1.0).unwrap_err();
        assert!(e.to_string().contains("rows[0]: column 2"));
        let e = Grid::from_gray(3, 2, &[255, 255, 255, 255, 37, 0], 1.0).unwrap_err();
        assert_eq!(
            e,
            GridError::BadPixel {
                row: 1,
                col: 1,
                value: 37
            }
        );
        assert!(Grid::from_rows(&["."], 0.0).is_err());
        assert!(Grid::from_rows::<&str>(&[], 0.1).is_err());
    }

    fn grid_strategy() -> impl Strategy<Value = (Vec<String>, (usize, usize))> {
        (2usize..14, 2usize..14).prop_flat_map(|(r, c)| {
            (
                prop::collection::vec(
                    prop::collection::vec(prop::sample::select(vec!['.', '.', '.', '#', '?']), c)
                        .prop_map(|v| v.into_iter().collect::<String>()),
                    r,
                ),
                (0..r, 0..c),
            )
        })
    }

    /// Obviously-correct reference: relax every allowed move until nothing changes.
    fn reference(g: &Grid, agent: (usize, usize)) -> Vec<f64> {
        let (rows, cols) = (g.rows(), g.cols());
        let walk = |r: i64, c: i64| {
            g.contains(r, c)
                && ((r as usize, c as usize) == agent
                    || g.cell(r as usize, c as usize) == Some(Cell::Free))
        };
        let mut d = vec![f64::INFINITY; rows * cols];
        d[agent.0 * cols + agent.1] = 0.0;
        loop {
            let mut changed = false;
            for r in 0..rows as i64 {
                for c in 0..cols as i64 {
                    let du = d[r as usize * cols + c as usize];
                    if !du.is_finite() {
                        continue;
                    }
                    for (dr, dc) in [
                        (-1i64, -1i64),
                        (-1, 0),
                        (-1, 1),
                        (0, -1),
                        (0, 1),
                        (1, -1),
                        (1, 0),
                        (1, 1),
                    ] {
                        let (nr, nc) = (r + dr, c + dc);
                        if !walk(nr, nc) {
                            continue;
                        }
                        let diagonal = dr != 0 && dc != 0;
                        if diagonal && !(walk(r + dr, c) && walk(r, c + dc)) {
                            continue;
                        }
                        let nd = du
                            + if diagonal {
                                std::f64::consts::SQRT_2
                            } else {
                                1.0
                            };
                        let v = &mut d[nr as usize * cols + nc as usize];
                        if nd < *v - 1e-12 {
                            *v = nd;
                            changed = true;
                        }
                    }
                }
            }
            if !changed {
                return d;
            }
        }
    }

    proptest! {
        #[test]
        fn geodesic_at_least_euclidean((rows, agent) in grid_strategy(), res in 1u32..10) {
            let res = res as f64 / 10.0;
            let g = Grid::from_rows(&rows, res).unwrap();
            let d = g.geodesic_from(agent).unwrap();
            for r in 0..g.rows() {
                for c in 0..g.cols() {
                    if let Some(m) = d.distance_m((r, c)) {
                        let dr = r as f64 - agent.0 as f64;
                        let dc = c as f64 - agent.1 as f64;
                        let e = (dr * dr + dc * dc).sqrt() * res;
                        prop_assert!(m >= e - 1e-9, "geodesic {m} < euclid {e}");
                    }
                }
            }
        }

        #[test]
        fn two_queue_search_equals_reference((rows, agent) in grid_strategy()) {
            let g = Grid::from_rows(&rows, 1.0).unwrap();
            let d = g.geodesic_from(agent).unwrap();
            let want = reference(&g, agent);
            for r in 0..g.rows() {
                for c in 0..g.cols() {
                    let w = want[r * g.cols() + c];
                    match d.cost((r, c)) {
                        None => prop_assert!(w.is_infinite(), "({r},{c}) unreachable but reference says {w}"),
                        Some(x) => prop_assert!((x - w).abs() < 1e-9, "({r},{c}): {x} vs {w}"),
                    }
                }
            }
        }

        #[test]
        fn empty_grid_along_a_row_equals_euclidean(cols in 2usize..60, a in 0usize..60, b in 0usize..60, res in 1u32..10) {
            let (a, b) = (a % cols, b % cols);
            let res = res as f64 / 10.0;
            let row = ".".repeat(cols);
            let g = Grid::from_rows(&[row.clone(), row.clone(), row], res).unwrap();
            let d = g.geodesic_from((1, a)).unwrap();
            let want = (a as f64 - b as f64).abs() * res;
            prop_assert!((d.distance_m((1, b)).unwrap() - want).abs() < 1e-9);
        }
    }
}
