//! The step page's map, drawn as SVG over the occupancy grid: the grid itself (one pixel per
//! cell, coloured on the server and scaled up crisp by the browser), cropped to the explored
//! area with a margin; the trajectory; the agent as a heading arrow; every frontier as a
//! lettered badge in the cards' style, moved off its cell (with a leader line) when it would
//! cover another; and a scale bar. Everything is in SVG attributes (the CSP allows no inline
//! style), in grid cells as user units, sized for a nominal display width so that a badge is at
//! least 24 px wide from a 360 px wide map upwards.
//!
//! The grid is served coloured (`/grids/{sha}`: free, occupied and unknown in the map's palette,
//! still one pixel per cell, by [`crate::images::grid_colour`]), so the browser only scales it:
//! an SVG colour filter would be redrawn on every paint. A grid is coloured once per hash and
//! kept by the [`GridCache`], with its explored area, which the page crops to.

use crate::images::grid_colour::{self, ColourError, Extent};
use crate::run_format::limits::MAX_GRID_SIDE;
use crate::store::step_view::{FrontierView, GridView};
use axum::body::Bytes;
use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

/// Display width (CSS px) the sizes below are chosen for; the map is drawn at most this wide.
pub const NOMINAL_PX: f64 = 640.0;
/// A badge's side at [`NOMINAL_PX`]: 24.75 px when the map is 360 px wide (a phone), 48 px at
/// 700 px (the map's width at 1440 px).
pub const BADGE_PX: f64 = 44.0;

/// Bytes of coloured grids the [`GridCache`] of a server keeps. A coloured 4,096² grid (the
/// import limit) is at most about 4 MiB (two bits a cell) and a real map a few hundred KiB.
pub const GRID_CACHE_BYTES: usize = 64 << 20;
/// Grids coloured at once; more wait their turn (each holds a core while it runs).
pub const RENDERS_AT_ONCE: usize = 2;
/// Explored areas kept (a few dozen bytes each) before the oldest half is dropped.
const EXTENTS_MAX: usize = 16_384;

/// A coloured grid as served.
#[derive(Debug, Clone)]
pub struct ColouredGrid {
    /// The PNG.
    pub png: Bytes,
    /// Its explored area.
    pub explored: Option<Extent>,
}

/// Why a grid cannot be served.
#[derive(Debug, thiserror::Error)]
pub enum GridError {
    /// No such file, or not an occupancy grid.
    #[error("not an occupancy grid: {0}")]
    NotAGrid(String),
    /// The colouring task failed.
    #[error("colouring the grid failed: {0}")]
    Failed(String),
}

/// What the cache holds.
#[derive(Default)]
struct Held {
    /// Coloured PNGs by hash, with their last use.
    pngs: HashMap<String, (Bytes, u64)>,
    bytes: usize,
    /// Explored areas by hash (kept longer than the PNGs: they are small).
    extents: HashMap<String, (Option<Extent>, u64)>,
    /// One colouring at a time per hash: the others wait on it and then read the cache.
    flights: HashMap<String, Arc<tokio::sync::Mutex<()>>>,
    tick: u64,
}

/// Counts of the cache's work, for tests and the bench.
#[derive(Debug, Default)]
pub struct GridStats {
    /// Colourings started.
    pub started: AtomicU64,
    /// Colourings finished.
    pub finished: AtomicU64,
    /// Colourings stopped because every client waiting for them had gone.
    pub cancelled: AtomicU64,
}

/// Coloured grids by content hash: each coloured once ([`RENDERS_AT_ONCE`] at a time, one per
/// hash), kept within a bound on bytes (least recently used out first), and stopped when the
/// request waiting for it goes away (a client that disconnects drops its request).
pub struct GridCache {
    budget: usize,
    held: Mutex<Held>,
    renders: tokio::sync::Semaphore,
    stats: Arc<GridStats>,
}

/// Raises the cancel flag of a colouring when its waiter is dropped.
struct CancelOnDrop(Arc<AtomicBool>);

impl Drop for CancelOnDrop {
    fn drop(&mut self) {
        self.0.store(true, Ordering::Relaxed);
    }
}

/// A request's place in the one colouring of a hash: the hash's turn lock, shared by every
/// request waiting for it; the last one out (finished or dropped) removes it from the cache.
struct Flight<'a> {
    cache: &'a GridCache,
    sha: &'a str,
    turn: Arc<tokio::sync::Mutex<()>>,
}

impl<'a> Flight<'a> {
    fn join(cache: &'a GridCache, sha: &'a str) -> Flight<'a> {
        let turn = cache
            .lock()
            .flights
            .entry(sha.to_string())
            .or_default()
            .clone();
        Flight { cache, sha, turn }
    }
}

impl Drop for Flight<'_> {
    fn drop(&mut self) {
        let mut h = self.cache.lock();
        // Held by the map and by this request only: nobody else waits for this hash.
        if Arc::strong_count(&self.turn) <= 2
            && h.flights
                .get(self.sha)
                .is_some_and(|f| Arc::ptr_eq(f, &self.turn))
        {
            h.flights.remove(self.sha);
        }
    }
}

impl GridCache {
    /// A cache keeping at most `budget` bytes of coloured PNGs.
    pub fn new(budget: usize) -> GridCache {
        GridCache {
            budget,
            held: Mutex::new(Held::default()),
            renders: tokio::sync::Semaphore::new(RENDERS_AT_ONCE),
            stats: Arc::default(),
        }
    }

    /// What the cache has done so far.
    pub fn stats(&self) -> &GridStats {
        &self.stats
    }

    /// Bytes of coloured PNGs held now.
    pub fn bytes(&self) -> usize {
        self.lock().bytes
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Held> {
        // A panic while holding the lock leaves plain maps behind: still usable.
        self.held.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// The coloured grid of `sha` if the cache holds it (marked as just used).
    pub fn cached(&self, sha: &str) -> Option<ColouredGrid> {
        let mut h = self.lock();
        h.tick += 1;
        let tick = h.tick;
        let explored = h.extents.get(sha).map(|e| e.0);
        let (png, used) = h.pngs.get_mut(sha)?;
        *used = tick;
        Some(ColouredGrid {
            png: png.clone(),
            explored: explored.flatten(),
        })
    }

    fn keep(&self, sha: &str, grid: &ColouredGrid) {
        let mut h = self.lock();
        h.tick += 1;
        let tick = h.tick;
        if h.extents.len() >= EXTENTS_MAX {
            let mut ticks: Vec<u64> = h.extents.values().map(|e| e.1).collect();
            ticks.sort_unstable();
            let cut = ticks[ticks.len() / 2];
            h.extents.retain(|_, e| e.1 > cut);
        }
        h.extents.insert(sha.to_string(), (grid.explored, tick));
        if grid.png.len() > self.budget {
            return;
        }
        if let Some((old, _)) = h.pngs.insert(sha.to_string(), (grid.png.clone(), tick)) {
            h.bytes -= old.len();
        }
        h.bytes += grid.png.len();
        while h.bytes > self.budget {
            let Some(oldest) = h
                .pngs
                .iter()
                .min_by_key(|(_, (_, used))| *used)
                .map(|(k, _)| k.clone())
            else {
                break;
            };
            if let Some((png, _)) = h.pngs.remove(&oldest) {
                h.bytes -= png.len();
            }
        }
    }

    /// The grid stored under `sha` at `path`, coloured: from the cache, or coloured now (one
    /// colouring per hash at a time, [`RENDERS_AT_ONCE`] in all). Dropping the future stops a
    /// colouring it started at the next row.
    pub async fn get(&self, sha: &str, path: PathBuf) -> Result<ColouredGrid, GridError> {
        if let Some(g) = self.cached(sha) {
            return Ok(g);
        }
        let flight = Flight::join(self, sha);
        let _turn = flight.turn.lock().await;
        if let Some(g) = self.cached(sha) {
            return Ok(g);
        }
        let _permit = self
            .renders
            .acquire()
            .await
            .expect("the semaphore is never closed");
        self.stats.started.fetch_add(1, Ordering::Relaxed);
        let cancel = Arc::new(AtomicBool::new(false));
        let _cancel_on_drop = CancelOnDrop(cancel.clone());
        let stats = self.stats.clone();
        let coloured = tokio::task::spawn_blocking(move || {
            let file = std::fs::File::open(&path)
                .map_err(|e| ColourError::NotAGrid(format!("cannot be read: {e}")))?;
            let c =
                grid_colour::colour(std::io::BufReader::new(file), MAX_GRID_SIDE as u32, &cancel);
            // Counted here: when every waiter has gone, nobody is left to count it.
            match &c {
                Ok(_) => stats.finished.fetch_add(1, Ordering::Relaxed),
                Err(ColourError::Cancelled) => stats.cancelled.fetch_add(1, Ordering::Relaxed),
                Err(ColourError::NotAGrid(_)) => 0,
            };
            c
        })
        .await;
        let grid = match coloured {
            Ok(Ok(c)) => ColouredGrid {
                png: Bytes::from(c.png),
                explored: c.explored,
            },
            Ok(Err(ColourError::Cancelled)) => return Err(GridError::Failed("cancelled".into())),
            Ok(Err(ColourError::NotAGrid(m))) => return Err(GridError::NotAGrid(m)),
            Err(e) => return Err(GridError::Failed(e.to_string())),
        };
        self.keep(sha, &grid);
        Ok(grid)
    }

    /// The explored area of the grid stored under `sha` (`None`: nothing explored, or not a
    /// grid): kept after the grid is coloured, else colouring it now (the page is followed by a
    /// request for the grid itself, which then comes from the cache).
    pub async fn explored(&self, sha: &str, path: PathBuf) -> Option<Extent> {
        if let Some(e) = self.lock().extents.get(sha).map(|e| e.0) {
            return e;
        }
        match self.get(sha, path).await {
            Ok(g) => g.explored,
            Err(e) => {
                tracing::warn!(sha, "occupancy grid: {e}");
                None
            }
        }
    }
}

/// `GET /grids/{sha}`: the occupancy grid stored under `sha`, coloured (see [`GridCache`]);
/// 404 for any other image.
pub async fn grid_png(
    axum::extract::State(state): axum::extract::State<super::AppState>,
    _: super::auth::AnyUser,
    axum::extract::Path(sha): axum::extract::Path<String>,
) -> Result<axum::response::Response, super::AppError> {
    use axum::response::IntoResponse;
    if !super::assets::valid_sha(&sha) {
        return Err(super::AppError::NotFound);
    }
    // A grid coloured before is served from the cache; another hash must name a stored PNG.
    let cached = state.grids().cached(&sha);
    if cached.is_none() && state.store().image_mime(&sha).await?.as_deref() != Some("image/png") {
        return Err(super::AppError::NotFound);
    }
    let grid = match cached {
        Some(g) => Ok(g),
        None => state.grids().get(&sha, state.data().image_path(&sha)).await,
    };
    let grid = match grid {
        Ok(g) => g,
        Err(GridError::NotAGrid(_)) => return Err(super::AppError::NotFound),
        Err(e @ GridError::Failed(_)) => return Err(super::AppError::Internal(e.into())),
    };
    Ok((
        [
            (axum::http::header::CONTENT_TYPE, "image/png"),
            // Content-addressed: the grid behind a hash never changes.
            (
                axum::http::header::CACHE_CONTROL,
                "private, max-age=31536000, immutable",
            ),
        ],
        grid.png,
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

    /// A grey PNG of `w × h` cells all `v` in a temporary folder.
    fn grid_file(dir: &std::path::Path, name: &str, w: u32, h: u32, v: u8) -> PathBuf {
        use image::ImageEncoder;
        let mut png = Vec::new();
        image::codecs::png::PngEncoder::new(&mut png)
            .write_image(
                &vec![v; (w * h) as usize],
                w,
                h,
                image::ExtendedColorType::L8,
            )
            .unwrap();
        let p = dir.join(name);
        std::fs::write(&p, png).unwrap();
        p
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn one_colouring_per_hash_however_many_ask() {
        let dir = tempfile::tempdir().unwrap();
        let path = grid_file(dir.path(), "g.png", 300, 200, 255);
        let cache = Arc::new(GridCache::new(GRID_CACHE_BYTES));
        let asks: Vec<_> = (0..8)
            .map(|_| {
                let (cache, path) = (cache.clone(), path.clone());
                tokio::spawn(async move { cache.get("g", path).await.unwrap() })
            })
            .collect();
        let mut pngs = Vec::new();
        for a in asks {
            pngs.push(a.await.unwrap());
        }
        assert!(pngs.iter().all(|g| g.png == pngs[0].png));
        assert_eq!(
            pngs[0].explored,
            Some(Extent {
                r0: 0,
                r1: 200,
                c0: 0,
                c1: 300
            })
        );
        assert_eq!(cache.stats().started.load(Ordering::Relaxed), 1);
        assert_eq!(cache.stats().finished.load(Ordering::Relaxed), 1);
        assert_eq!(cache.lock().flights.len(), 0, "no flight left behind");
        // The explored area comes from the cache too.
        assert_eq!(cache.explored("g", path).await, pngs[0].explored);
        assert_eq!(cache.stats().started.load(Ordering::Relaxed), 1);
    }

    /// A colouring whose only waiter goes (a client that disconnected) stops at the next row
    /// instead of running on; the next request colours the grid again.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_colouring_nobody_waits_for_stops() {
        let dir = tempfile::tempdir().unwrap();
        let side = MAX_GRID_SIDE as u32;
        let path = grid_file(dir.path(), "big.png", side, side, 255);
        let cache = GridCache::new(GRID_CACHE_BYTES);
        let gone = tokio::time::timeout(
            std::time::Duration::from_millis(20),
            cache.get("big", path.clone()),
        )
        .await;
        assert!(
            gone.is_err(),
            "a 4096² grid coloured in 20 ms: make the test bigger"
        );
        let t = std::time::Instant::now();
        while cache.stats().cancelled.load(Ordering::Relaxed) == 0 {
            assert!(t.elapsed().as_secs() < 30, "the colouring ran on");
            tokio::time::sleep(std::time::Duration::from_millis(5)).await;
        }
        assert_eq!(cache.stats().finished.load(Ordering::Relaxed), 0);
        assert_eq!(cache.bytes(), 0);
        assert_eq!(cache.lock().flights.len(), 0);
        let g = cache.get("big", path).await.unwrap();
        assert_eq!(cache.stats().finished.load(Ordering::Relaxed), 1);
        assert_eq!(cache.bytes(), g.png.len());
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn the_cache_keeps_within_its_bytes_least_recently_used_out() {
        let dir = tempfile::tempdir().unwrap();
        // Four hashes of one size (the same grid under four names).
        let one_grid = grid_file(dir.path(), "g.png", 64, 64, 0);
        let paths = vec![one_grid; 4];
        let one = GridCache::new(usize::MAX)
            .get("0", paths[0].clone())
            .await
            .unwrap()
            .png
            .len();
        // Room for about two.
        let cache = GridCache::new(one * 2 + one / 2);
        for (i, p) in paths.iter().enumerate().take(3) {
            cache.get(&i.to_string(), p.clone()).await.unwrap();
            if i == 1 {
                // "0" used again: "1" is now the least recently used.
                cache.get("0", paths[0].clone()).await.unwrap();
            }
        }
        assert!(cache.bytes() <= one * 2 + one / 2);
        let started = cache.stats().started.load(Ordering::Relaxed);
        cache.get("0", paths[0].clone()).await.unwrap();
        cache.get("2", paths[2].clone()).await.unwrap();
        assert_eq!(
            cache.stats().started.load(Ordering::Relaxed),
            started,
            "0 and 2 kept"
        );
        cache.get("1", paths[1].clone()).await.unwrap();
        assert_eq!(
            cache.stats().started.load(Ordering::Relaxed),
            started + 1,
            "1 went first"
        );
        // A grid larger than the whole budget is served, not kept.
        let tiny = GridCache::new(8);
        assert!(tiny.get("3", paths[3].clone()).await.is_ok());
        assert_eq!(tiny.bytes(), 0);
        // Not a grid: refused, nothing kept.
        std::fs::write(dir.path().join("x.png"), b"not a png").unwrap();
        assert!(matches!(
            cache.get("x", dir.path().join("x.png")).await,
            Err(GridError::NotAGrid(_))
        ));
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
