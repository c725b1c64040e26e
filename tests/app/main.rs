//! The integration test binary: one module per area, sharing the helpers below.

mod demo;
mod helpers;
mod import;
mod prune_cli;
