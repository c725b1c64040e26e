//! The integration test binary: one module per area, sharing the helpers below.

mod agreement;
mod browser;
mod browser_offline;
mod browser_page;
mod closed_loop;
mod concurrency;
mod demo;
mod eval;
mod export;
mod helpers;
mod import;
mod labels_csv;
mod layout;
mod maintenance;
mod page;
mod prune_cli;
mod python_agent;
mod reliability;
mod review;
mod run_format_props;
mod store_dataset;
mod suite;
mod web;
