//! # hexgait
//!
//! The user-facing command line of hexgait. Each subcommand is one file of [`commands`], its
//! flags and its body; `full.rs` (the `hexgait-full` binary) only parses flags and dispatches,
//! and `main.rs` (the `hexgait` binary) runs the commands that need no libtorch itself
//! ([`hexgait_cli::front`]) and hands the rest to `hexgait-full`. Below the commands: training
//! and evaluation on one machine ([`learn`], [`fields_eval`]), the report ([`report`],
//! [`charts`]), the docs' generated figure blocks ([`doc_blocks`]), the roles as child
//! processes ([`role`]), the live view ([`dashboard`]), tokens ([`token`]) and the sets of
//! fields ([`protocol`]). The model itself is in `hexgait-core`.
//!
//! Output formats are documented in `docs/cli.md`.

pub mod charts;
pub mod commands;
pub mod dashboard;
pub mod doc_blocks;
pub mod fields_eval;
pub mod learn;
pub mod protocol;
pub mod report;
pub mod role;
pub mod token;
