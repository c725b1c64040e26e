//! ptp-calib: the human-calibration stage of Prune-Then-Plan.
//!
//! Data flows one way: run folder → `run_format` → [`store`] → `web` (annotators label) →
//! [`store`] → [`calib`] (agreement, pool, ECDF, prune, replay) → `exports/`.

pub mod atomic;
pub mod calib;
pub mod cli;
pub mod commands;
pub mod demo;
pub mod eval_report;
pub mod export;
pub mod images;
pub mod ingest;
pub mod provenance;
pub mod prune_line;
pub mod run_format;
pub mod store;
pub mod web;
