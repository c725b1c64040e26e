//! The integration test binary: one module per area, sharing the helpers below.

mod eval;
mod helpers;
mod prune_cli;
mod store_dataset;
