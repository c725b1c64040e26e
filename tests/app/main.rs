//! The integration test binary: one module per area, sharing the helpers below.

mod browser;
mod concurrency;
mod helpers;
mod prune_cli;
mod store_dataset;
mod web;
