//! Criterion benches of the pruning core (figures: docs/src/benchmarks.md).
//!
//! `cargo bench --bench core`

use criterion::{Criterion, criterion_group, criterion_main};
use ptp_calib::calib::ecdf::Ecdf;
use ptp_calib::calib::grid::Grid;
use ptp_calib::calib::holm::{Alpha, OnEmpty};
use ptp_calib::calib::prune::{StepOutcome, prune_step, prune_step_into};
use ptp_calib::calib::score::Signal;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::hint::black_box;

fn pool(n: usize) -> Ecdf {
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    Ecdf::from_scores(
        (0..n)
            .map(|_| rng.random_range(0.001..0.999f64).powi(2))
            .collect(),
    )
    .unwrap()
}

fn bench_prune_step(c: &mut Criterion) {
    let ecdf = pool(3600);
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let logits: Vec<f64> = (0..10).map(|_| rng.random_range(-3.0..3.0)).collect();
    let dist: Vec<Option<f64>> = (0..10).map(|_| Some(rng.random_range(0.5..10.0))).collect();
    let alpha = Alpha::new(0.5).unwrap();
    c.bench_function("prune_step K=10 N=3600", |b| {
        b.iter(|| {
            prune_step(
                &ecdf,
                Signal::Logits(black_box(&logits)),
                &dist,
                alpha,
                OnEmpty::KeepAll,
            )
            .unwrap()
        })
    });
    let mut out = StepOutcome::default();
    c.bench_function("prune_step_into K=10 N=3600 (reused buffers)", |b| {
        b.iter(|| {
            prune_step_into(
                &ecdf,
                Signal::Logits(black_box(&logits)),
                &dist,
                alpha,
                OnEmpty::KeepAll,
                &mut out,
            )
            .unwrap();
            out.chosen
        })
    });
}

/// A 600 × 600 house at 0.1 m: rooms separated by walls with doors, some unknown space.
fn house(n: usize) -> Grid {
    let mut rows = vec![vec!['.'; n]; n];
    for (r, row) in rows.iter_mut().enumerate() {
        for (c, cell) in row.iter_mut().enumerate() {
            let wall = (r % 100 == 0 && c % 100 > 12) || (c % 100 == 0 && r % 100 > 12);
            if wall {
                *cell = '#';
            }
            if r > n * 3 / 4 && c > n * 3 / 4 {
                *cell = '?';
            }
        }
    }
    let rows: Vec<String> = rows.into_iter().map(|r| r.into_iter().collect()).collect();
    Grid::from_rows(&rows, 0.1).unwrap()
}

fn bench_geodesic(c: &mut Criterion) {
    let g = house(600);
    c.bench_function("geodesic 600x600", |b| {
        b.iter(|| g.geodesic_from(black_box((50, 50))).unwrap())
    });
}

criterion_group!(benches, bench_prune_step, bench_geodesic);
criterion_main!(benches);
