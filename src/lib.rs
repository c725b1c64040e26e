//! ptp-calib: the human-calibration stage of Prune-Then-Plan.
//!
//! Data flows one way: run folder → `run_format` → [`store`] → `web` (annotators label) →
//! [`store`] → [`calib`] (agreement, pool, ECDF, prune, replay) → `exports/`.
//!
//! The library's public API is the pure core ([`calib`]), the run folder format
//! ([`run_format`]), the `prune` line protocol ([`prune_line`]), the web app ([`web::router`])
//! and the command line ([`commands`], for the binary). The other modules are the crate's own;
//! the `test-support` feature, which the integration tests and benches enable, makes them public
//! to those.

/// Declares a module public with the `test-support` feature and crate-private without it.
macro_rules! internal {
    ($(#[$doc:meta])* mod $name:ident;) => {
        $(#[$doc])*
        #[cfg(feature = "test-support")]
        pub mod $name;
        $(#[$doc])*
        #[cfg(not(feature = "test-support"))]
        pub(crate) mod $name;
    };
}

internal! {
    /// Files and folders written all at once (temporary name, then a rename).
    mod atomic;
}
/// The pure core: scores, ECDF, Holm, geodesics, pruning, policies, agreement, evaluation.
pub mod calib;
/// The command line: the clap command tree and one module per subcommand.
pub mod commands;
internal! {
    /// Text cells of written CSV files, neutralised against spreadsheet formulas (and read back).
    mod csv_cell;
}
internal! {
    /// The demo run generator (OpenEQA questions in generated houses).
    mod demo;
}
internal! {
    /// The offline evaluation's tables, reports and plots.
    mod eval_report;
}
internal! {
    /// The calibration export (docs: export folder): one path for the CLI and the web page.
    mod export;
}
internal! {
    /// Image decoding, thumbnails and map rendering.
    mod images;
}
internal! {
    /// Run folder → staged images, thumbnails, maps, distances → one store transaction.
    mod ingest;
}
internal! {
    /// Tool name and version, the clock and RFC 3339 formatting (injectable for reproducible outputs).
    mod provenance;
}
/// The `prune` line protocol (docs: prune, JSON Lines).
pub mod prune_line;
/// The run folder format (docs: run folder format): types and validation.
pub mod run_format;
internal! {
    /// The only place with SQL: one `Store`, every statement on its engine.
    mod store;
}
/// The annotation web app and the JSON API.
pub mod web;
