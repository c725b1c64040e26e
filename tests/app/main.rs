//! The integration test binary: one module per area, sharing the helpers below.

mod eval;
mod helpers;
mod maintenance;
mod prune_cli;
mod python_agent;
mod store_dataset;
