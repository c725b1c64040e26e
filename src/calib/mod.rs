//! The pure core of Prune-Then-Plan: step scores, the bad-pool ECDF, Holm step-down, the
//! occupancy grid with its geodesic search, and one pruning step; and the figures the review
//! pages show (agreement, drift, the labelling pace, score distributions). No I/O, no async.
//!
//! ```
//! use ptp_calib::calib::{ecdf::Ecdf, holm::{Alpha, OnEmpty}, prune::prune_step, score::Signal};
//! let pool = Ecdf::from_scores(vec![0.02, 0.05, 0.1, 0.1, 0.2]).unwrap();
//! let out = prune_step(&pool, Signal::Logits(&[2.0, 1.9, -3.0]),
//!                      &[Some(5.0), Some(2.0), Some(1.0)],
//!                      Alpha::new(0.9).unwrap(), OnEmpty::KeepAll).unwrap();
//! assert_eq!(out.kept, vec![true, true, false]); // the low-scoring frontier looks bad
//! assert_eq!(out.chosen, Some(1));               // the closest survivor
//! ```
#![deny(missing_docs)]

pub mod agreement;
pub mod closed_loop;
pub mod distribution;
pub mod drift;
pub mod ecdf;
pub mod eval;
pub mod grid;
pub mod holm;
pub mod labelled;
pub mod policy;
pub mod prune;
pub mod score;
pub mod throughput;
