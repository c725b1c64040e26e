//! Occupancy grids and the geodesic distance on them (docs: the method).
//!
//! Cells are free, occupied or unknown; only free cells (and the agent's own cell) are walkable.
//! Moves are 8-connected: orthogonal cost 1, diagonal cost √2, and a diagonal move is allowed
//! only when both orthogonal cells it cuts past are walkable (no corner cutting). Distance in
//! metres is the cell cost times the grid's resolution.
//!
//! A frontier lies where explored meets unexplored space, so a logger may put it on an unknown
//! or occupied cell. [`DistanceField::frontier_cost`] is the one place of the boundary rule: a
//! frontier on a walkable cell is reached at it; otherwise from the best reachable walkable
//! 8-neighbour (+1 orthogonal, +√2 diagonal, no corner rule on this last step); it is
//! unreachable only when no neighbour is reachable. `prune`, import, `POST /api/prune` and the
//! Python package all ask it.

use std::collections::VecDeque;
use std::fmt;

/// What one occupancy cell holds: free, occupied or unknown.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CellKind {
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
    cells: Vec<CellKind>,
    resolution_m: f64,
}

/// True for a grey value an occupancy PNG may not hold: anything but 0 (occupied), 127
/// (unknown) and 255 (free). Branch-free, so loops over a grid's pixels vectorise.
#[inline]
pub fn odd_grey(v: u8) -> bool {
    (v != 0) & (v != 127) & (v != 255)
}

impl Grid {
    /// Builds a grid from cells in row-major order.
    ///
    /// ```
    /// use ptp_calib::calib::grid::{CellKind, Grid};
    /// let g = Grid::new(1, 2, vec![CellKind::Free, CellKind::Occupied], 0.1).unwrap();
    /// assert_eq!(g.cell(0, 1), Some(CellKind::Occupied));
    /// ```
    pub fn new(
        rows: usize,
        cols: usize,
        cells: Vec<CellKind>,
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
                    '.' => CellKind::Free,
                    '#' => CellKind::Occupied,
                    '?' => CellKind::Unknown,
                    _ => return Err(GridError::BadChar { row: r, col: c, ch }),
                });
            }
        }
        Grid::new(rows.len(), expected, cells, resolution_m)
    }

    /// Parses 8-bit grey pixels (one per cell, row-major): 255 free, 0 occupied, 127 unknown.
    ///
    /// ```
    /// use ptp_calib::calib::grid::{CellKind, Grid};
    /// let g = Grid::from_gray(2, 1, &[255, 127], 0.05).unwrap();
    /// assert_eq!(g.cell(0, 1), Some(CellKind::Unknown));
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
        // Checked first, a block at a time without a branch per pixel, then mapped in one pass
        // (both loops vectorise; grids are read at every step of a run).
        let odd = |v: u8| odd_grey(v) as u8;
        let bad_block = pixels
            .chunks(64)
            .position(|b| b.iter().fold(0u8, |acc, v| acc | odd(*v)) != 0);
        if let Some(block) = bad_block {
            let i = block * 64
                + pixels[block * 64..]
                    .iter()
                    .position(|v| odd(*v) != 0)
                    .expect("the block holds one");
            return Err(GridError::BadPixel {
                row: i / width.max(1),
                col: i % width.max(1),
                value: pixels[i],
            });
        }
        let cells = pixels
            .iter()
            .map(|v| match v {
                255 => CellKind::Free,
                0 => CellKind::Occupied,
                _ => CellKind::Unknown,
            })
            .collect();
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
    /// # use ptp_calib::calib::grid::{CellKind, Grid};
    /// let g = Grid::from_rows(&[".#"], 1.0).unwrap();
    /// assert_eq!(g.cell(0, 0), Some(CellKind::Free));
    /// assert_eq!(g.cell(1, 0), None);
    /// ```
    pub fn cell(&self, row: usize, col: usize) -> Option<CellKind> {
        (row < self.rows && col < self.cols).then(|| self.cells[row * self.cols + col])
    }

    /// All cells in row-major order.
    ///
    /// ```
    /// # use ptp_calib::calib::grid::{CellKind, Grid};
    /// assert_eq!(Grid::from_rows(&["?"], 1.0).unwrap().cells(), &[CellKind::Unknown]);
    /// ```
    pub fn cells(&self) -> &[CellKind] {
        &self.cells
    }

    /// The cells that are not unknown (free or occupied).
    ///
    /// ```
    /// # use ptp_calib::calib::grid::Grid;
    /// assert_eq!(Grid::from_rows(&[".#?", "??."], 1.0).unwrap().known_cells(), 3);
    /// ```
    pub fn known_cells(&self) -> u64 {
        // Counted in blocks of 255 into bytes: one vectorised pass.
        self.cells
            .chunks(255)
            .map(|b| {
                b.iter()
                    .map(|c| (*c != CellKind::Unknown) as u8)
                    .sum::<u8>() as u64
            })
            .sum()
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
                walkable[(r + 1) * w + c + 1] = *cell == CellKind::Free;
            }
        }
        let start = (agent.0 + 1) * w + agent.1 + 1;
        walkable[start] = true;
        // Per cell the move counts (a orthogonal, b diagonal) of the shortest path found so far;
        // `UNREACHED` in `a` until one is found. Its cost is `cost_of(a, b)`, computed when
        // needed: the same 8 bytes per cell a distance would take.
        let mut moves = vec![[UNREACHED, 0u32]; (rows + 2) * w];
        // Only two edge weights exist (1 and √2), so Dijkstra needs no heap: one FIFO queue per
        // weight stays sorted, because nodes settle in non-decreasing order of distance and each
        // queue only ever receives "settled distance + its own weight". Pop the smaller front.
        // An entry is stale when a shorter distance was found after it was queued.
        //
        // Every path costs a + b·√2, and distinct (a, b) differ by far more than rounding, so
        // the shortest (a, b) of a cell is unique. Distances are kept in that canonical form
        // instead of as sums in path order, so any correct search, such as the Python
        // package's, gives bit-identical numbers.
        let mut q1: VecDeque<(f64, u32)> = VecDeque::with_capacity(4 * (rows + cols));
        let mut q2: VecDeque<(f64, u32)> = VecDeque::with_capacity(4 * (rows + cols));
        moves[start] = [0, 0];
        q1.push_back((0.0, start as u32));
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
            let [a, b] = moves[u];
            if d > cost_of(a, b) {
                continue;
            }
            let (up, down, left, right) = (u - w, u + w, u - 1, u + 1);
            let (wu, wd, wl, wr) = (
                walkable[up],
                walkable[down],
                walkable[left],
                walkable[right],
            );
            let mut relax = |v: usize, nd: f64, m: [u32; 2], q: &mut VecDeque<(f64, u32)>| {
                let [va, vb] = moves[v];
                if va == UNREACHED || nd < cost_of(va, vb) {
                    moves[v] = m;
                    q.push_back((nd, v as u32));
                }
            };
            let (m1, d1) = ([a + 1, b], cost_of(a + 1, b));
            if wu {
                relax(up, d1, m1, &mut q1);
            }
            if wd {
                relax(down, d1, m1, &mut q1);
            }
            if wl {
                relax(left, d1, m1, &mut q1);
            }
            if wr {
                relax(right, d1, m1, &mut q1);
            }
            // Diagonals: the target and both cells cut past must be walkable.
            let (m2, d2) = ([a, b + 1], cost_of(a, b + 1));
            if wu && wl && walkable[up - 1] {
                relax(up - 1, d2, m2, &mut q2);
            }
            if wu && wr && walkable[up + 1] {
                relax(up + 1, d2, m2, &mut q2);
            }
            if wd && wl && walkable[down - 1] {
                relax(down - 1, d2, m2, &mut q2);
            }
            if wd && wr && walkable[down + 1] {
                relax(down + 1, d2, m2, &mut q2);
            }
        }
        Some(DistanceField {
            cols,
            rows,
            moves,
            walkable,
            resolution_m: self.resolution_m,
        })
    }
}

/// `a` of a cell no path has reached yet.
const UNREACHED: u32 = u32::MAX;

/// The cost of `a` orthogonal and `b` diagonal moves, `a + b·√2`, rounded the one canonical way
/// (the product first, then the sum; no fused multiply-add).
///
/// ```
/// use ptp_calib::calib::grid::cost_of;
/// assert_eq!(cost_of(3, 0), 3.0);
/// assert_eq!(cost_of(1, 2), 1.0 + 2.0 * std::f64::consts::SQRT_2);
/// ```
pub fn cost_of(orthogonal: u32, diagonal: u32) -> f64 {
    orthogonal as f64 + diagonal as f64 * std::f64::consts::SQRT_2
}

/// Geodesic distances from one agent cell to every cell of a grid.
#[derive(Debug, Clone)]
pub struct DistanceField {
    rows: usize,
    cols: usize,
    /// Orthogonal and diagonal moves of a shortest path to each cell (cost: [`cost_of`]),
    /// `[UNREACHED, _]` when unreachable; padded with one cell on every side,
    /// `(rows + 2) × (cols + 2)`, like `walkable`.
    moves: Vec<[u32; 2]>,
    /// Free cells and the agent's own cell.
    walkable: Vec<bool>,
    resolution_m: f64,
}

impl DistanceField {
    fn index(&self, cell: (usize, usize)) -> Option<usize> {
        (cell.0 < self.rows && cell.1 < self.cols)
            .then(|| (cell.0 + 1) * (self.cols + 2) + cell.1 + 1)
    }

    /// Distance in cell units (1 per orthogonal step, √2 per diagonal) to the cell itself, `None`
    /// if unreachable, not walkable or outside the grid.
    ///
    /// ```
    /// # use ptp_calib::calib::grid::Grid;
    /// let d = Grid::from_rows(&["..", ".."], 0.1).unwrap().geodesic_from((0, 0)).unwrap();
    /// assert_eq!(d.cost((1, 1)), Some(std::f64::consts::SQRT_2));
    /// ```
    pub fn cost(&self, cell: (usize, usize)) -> Option<f64> {
        let [a, b] = self.moves[self.index(cell)?];
        (a != UNREACHED).then(|| cost_of(a, b))
    }

    /// Distance in metres (cost × resolution) to the cell itself, `None` if unreachable, not
    /// walkable or outside the grid.
    ///
    /// ```
    /// # use ptp_calib::calib::grid::Grid;
    /// let d = Grid::from_rows(&["...."], 0.1).unwrap().geodesic_from((0, 0)).unwrap();
    /// assert!((d.distance_m((0, 3)).unwrap() - 0.3).abs() < 1e-12);
    /// ```
    pub fn distance_m(&self, cell: (usize, usize)) -> Option<f64> {
        self.cost(cell).map(|c| c * self.resolution_m)
    }

    /// The cost of reaching a frontier at `cell` (docs: the method, "Frontier cells on the
    /// boundary"): at the cell itself when it is walkable (free, or the agent's own); otherwise
    /// from the best reachable walkable 8-neighbour, plus 1 for an orthogonal neighbour or √2
    /// for a diagonal one (no corner rule on this last step). `None` when unreachable or outside.
    ///
    /// ```
    /// # use ptp_calib::calib::grid::Grid;
    /// // The frontier sits on the unknown cell (0, 2), beside the free cell (0, 1).
    /// let d = Grid::from_rows(&["..?"], 0.1).unwrap().geodesic_from((0, 0)).unwrap();
    /// assert_eq!(d.cost((0, 2)), None);
    /// assert_eq!(d.frontier_cost((0, 2)), Some(2.0));
    /// ```
    pub fn frontier_cost(&self, cell: (usize, usize)) -> Option<f64> {
        let i = self.index(cell)?;
        if self.walkable[i] {
            return self.cost(cell);
        }
        let w = self.cols + 2;
        let mut best = f64::INFINITY;
        for (j, diagonal) in [
            (i - w, false),
            (i + w, false),
            (i - 1, false),
            (i + 1, false),
            (i - w - 1, true),
            (i - w + 1, true),
            (i + w - 1, true),
            (i + w + 1, true),
        ] {
            let [a, b] = self.moves[j];
            if a == UNREACHED {
                continue;
            }
            let c = if diagonal {
                cost_of(a, b + 1)
            } else {
                cost_of(a + 1, b)
            };
            best = best.min(c);
        }
        best.is_finite().then_some(best)
    }

    /// [`Self::frontier_cost`] in metres (cost × resolution).
    ///
    /// ```
    /// # use ptp_calib::calib::grid::Grid;
    /// let d = Grid::from_rows(&["..#"], 0.5).unwrap().geodesic_from((0, 0)).unwrap();
    /// assert_eq!(d.frontier_distance_m((0, 2)), Some(1.0)); // reached from (0, 1)
    /// ```
    pub fn frontier_distance_m(&self, cell: (usize, usize)) -> Option<f64> {
        self.frontier_cost(cell).map(|c| c * self.resolution_m)
    }

    /// [`Self::frontier_distance_m`] of a signed cell (`None` if outside).
    ///
    /// ```
    /// # use ptp_calib::calib::grid::Grid;
    /// let d = Grid::from_rows(&[".."], 1.0).unwrap().geodesic_from((0, 0)).unwrap();
    /// assert_eq!(d.frontier_distance_m_signed(-1, 0), None);
    /// assert_eq!(d.frontier_distance_m_signed(0, 1), Some(1.0));
    /// ```
    pub fn frontier_distance_m_signed(&self, row: i64, col: i64) -> Option<f64> {
        if row < 0 || col < 0 {
            return None;
        }
        self.frontier_distance_m((row as usize, col as usize))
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

    const R2: f64 = std::f64::consts::SQRT_2;

    #[test]
    fn boundary_frontier_on_unknown_cell_beside_free_space() {
        let g = Grid::from_rows(&["...?", "...?"], 0.1).unwrap();
        let d = g.geodesic_from((0, 0)).unwrap();
        // (0, 3) is unknown: reached from (0, 2) (cost 2) plus one orthogonal step; the
        // diagonal neighbour (1, 2) would give 1 + √2 + √2.
        assert_eq!(d.cost((0, 3)), None);
        assert_eq!(d.frontier_cost((0, 3)), Some(3.0));
        assert_eq!(d.frontier_distance_m((0, 3)), Some(3.0 * 0.1));
        // A frontier on a free cell is reached at the cell itself.
        assert_eq!(d.frontier_cost((1, 2)), d.cost((1, 2)));
        assert_eq!(d.frontier_cost((1, 2)), Some(1.0 + R2));
    }

    #[test]
    fn boundary_frontier_beside_a_wall_only() {
        // On an occupied cell with a free neighbour: reached from that neighbour.
        let g = Grid::from_rows(&["..#", "..."], 1.0).unwrap();
        let d = g.geodesic_from((0, 0)).unwrap();
        assert_eq!(d.frontier_cost((0, 2)), Some(2.0));
        // On an unknown cell whose neighbours are walls and unknown cells only: unreachable.
        let g = Grid::from_rows(&["..#?", "..#?", "..##"], 1.0).unwrap();
        let d = g.geodesic_from((0, 0)).unwrap();
        assert_eq!(d.frontier_cost((0, 3)), None);
        assert_eq!(d.frontier_cost((1, 3)), None);
        // The wall cell itself touches free space: reached from (0, 1).
        assert_eq!(d.frontier_cost((0, 2)), Some(2.0));
    }

    #[test]
    fn boundary_frontier_with_a_diagonal_only_neighbour() {
        // (0, 2) is unknown; its only free neighbour is the diagonal (1, 1), and both cells that
        // step cuts past are walls: no corner rule on the last step, so it still counts.
        let g = Grid::from_rows(&[".#?", "..#"], 1.0).unwrap();
        let d = g.geodesic_from((0, 0)).unwrap();
        assert_eq!(d.cost((1, 1)), Some(2.0)); // (0,0) → (1,0) → (1,1): the diagonal cuts (0,1)
        assert_eq!(d.frontier_cost((0, 2)), Some(2.0 + R2));
    }

    #[test]
    fn boundary_frontier_in_an_unreachable_pocket() {
        // The frontier's free neighbours lie behind the wall in column 2: nothing reaches them.
        let g = Grid::from_rows(&["..#..?", "..#...", "..#..."], 1.0).unwrap();
        let d = g.geodesic_from((0, 0)).unwrap();
        assert_eq!(d.frontier_cost((0, 5)), None);
        assert_eq!(d.frontier_cost((1, 4)), None);
        // A free frontier cell is reached at the cell or not at all, even with a reachable
        // diagonal neighbour: here (1, 1) is free but cut off by the corner rule.
        let g = Grid::from_rows(&[".#", "#."], 1.0).unwrap();
        let d = g.geodesic_from((0, 0)).unwrap();
        assert_eq!(d.frontier_cost((1, 1)), None);
        // The agent's own cell is walkable even when unknown: a frontier there is at 0.
        let g = Grid::from_rows(&["?.."], 1.0).unwrap();
        let d = g.geodesic_from((0, 0)).unwrap();
        assert_eq!(d.frontier_cost((0, 0)), Some(0.0));
        assert_eq!(d.frontier_cost((0, 2)), Some(2.0));
        assert_eq!(d.frontier_cost((5, 5)), None);
    }

    #[test]
    fn costs_are_canonical_sums() {
        // a + b·√2 computed once, never a running sum in path order: seven diagonal steps
        // summed one by one give 9.899494936611667, the canonical form 9.899494936611665.
        let rows = vec!["........"; 8];
        let g = Grid::from_rows(&rows, 1.0).unwrap();
        let d = g.geodesic_from((0, 0)).unwrap();
        let running = (0..7).fold(0.0, |s, _| s + R2);
        assert_ne!(running, cost_of(0, 7));
        assert_eq!(d.cost((7, 7)), Some(cost_of(0, 7)));
        assert_eq!(d.cost((2, 3)), Some(cost_of(1, 2)));
        assert_eq!(d.frontier_cost((2, 3)), Some(cost_of(1, 2)));
        let g = Grid::from_rows(&["....", "....", "...?"], 1.0).unwrap();
        let d = g.geodesic_from((0, 0)).unwrap();
        assert_eq!(d.frontier_cost((2, 3)), Some(cost_of(1, 2)));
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

    /// The 8 moves of the references below.
    const NEIGHBOURS: [(i64, i64); 8] = [
        (-1, -1),
        (-1, 0),
        (-1, 1),
        (0, -1),
        (0, 1),
        (1, -1),
        (1, 0),
        (1, 1),
    ];

    /// Free cells and the agent's own, by signed position (false outside the grid).
    fn walkable(g: &Grid, agent: (usize, usize)) -> impl Fn(i64, i64) -> bool + '_ {
        move |r, c| {
            g.contains(r, c)
                && ((r as usize, c as usize) == agent
                    || g.cell(r as usize, c as usize) == Some(CellKind::Free))
        }
    }

    /// Obviously-correct reference: relax every allowed move until nothing changes.
    fn reference(g: &Grid, agent: (usize, usize)) -> Vec<f64> {
        let (rows, cols) = (g.rows(), g.cols());
        let walk = walkable(g, agent);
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
                    for (dr, dc) in NEIGHBOURS {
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

    /// A plain Dijkstra (binary heap) from the agent on a graph of walkable cells plus one sink
    /// node for the frontier: a walkable frontier cell is joined to the sink at cost 0; any
    /// other is joined from each walkable 8-neighbour at 1 or √2 (no corner rule on that edge).
    fn plain_dijkstra_to_frontier(
        g: &Grid,
        agent: (usize, usize),
        frontier: (usize, usize),
    ) -> Option<f64> {
        use std::cmp::Reverse;
        use std::collections::BinaryHeap;
        let (rows, cols) = (g.rows(), g.cols());
        let walk = walkable(g, agent);
        let sink = rows * cols;
        let mut dist = vec![f64::INFINITY; rows * cols + 1];
        let mut heap = BinaryHeap::new();
        let key = |d: f64| Reverse((d * 1e9).round() as u64);
        dist[agent.0 * cols + agent.1] = 0.0;
        heap.push((key(0.0), agent.0 * cols + agent.1));
        let f_walkable = walk(frontier.0 as i64, frontier.1 as i64);
        while let Some((Reverse(k), u)) = heap.pop() {
            let du = dist[u];
            if (du * 1e9).round() as u64 != k || u == sink {
                continue;
            }
            let (r, c) = ((u / cols) as i64, (u % cols) as i64);
            let mut edges: Vec<(usize, f64)> = Vec::new();
            for (dr, dc) in NEIGHBOURS {
                let (nr, nc) = (r + dr, c + dc);
                if !g.contains(nr, nc) {
                    continue;
                }
                let diagonal = dr != 0 && dc != 0;
                let w = if diagonal {
                    std::f64::consts::SQRT_2
                } else {
                    1.0
                };
                if (nr as usize, nc as usize) == frontier && !f_walkable {
                    edges.push((sink, w));
                }
                if walk(nr, nc) && (!diagonal || (walk(r + dr, c) && walk(r, c + dc))) {
                    edges.push((nr as usize * cols + nc as usize, w));
                }
            }
            if f_walkable && (r as usize, c as usize) == frontier {
                edges.push((sink, 0.0));
            }
            for (v, w) in edges {
                if du + w < dist[v] - 1e-12 {
                    dist[v] = du + w;
                    heap.push((key(du + w), v));
                }
            }
        }
        dist[sink].is_finite().then_some(dist[sink])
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
        fn boundary_rule_equals_plain_dijkstra((rows, agent) in grid_strategy(), f in (0usize..14, 0usize..14)) {
            let g = Grid::from_rows(&rows, 1.0).unwrap();
            let frontier = (f.0 % g.rows(), f.1 % g.cols());
            let d = g.geodesic_from(agent).unwrap();
            let want = plain_dijkstra_to_frontier(&g, agent, frontier);
            match (d.frontier_cost(frontier), want) {
                (None, None) => {}
                (Some(x), Some(w)) => prop_assert!((x - w).abs() < 1e-9, "{frontier:?}: {x} vs {w}"),
                (x, w) => prop_assert!(false, "{frontier:?}: {x:?} vs {w:?}"),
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
