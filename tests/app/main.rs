//! The integration test binary: one module per area, sharing the helpers below.

mod agreement;
mod export;
mod helpers;
mod labels_csv;
mod prune_cli;
mod store_dataset;
