//! The integration test binary: one module per area, sharing the helpers below.

mod agreement;
mod browser;
mod concurrency;
mod eval;
mod export;
mod helpers;
mod labels_csv;
mod maintenance;
mod prune_cli;
mod python_agent;
mod review;
mod store_dataset;
mod web;
