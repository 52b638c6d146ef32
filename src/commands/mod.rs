//! The subcommands: one file each, its flags (`XArgs`, whose doc comments are its `--help`) and
//! its body (`XArgs::run` and what it calls); the flag groups several share are in [`args`]; how
//! the flags of a role that `hexgait up` starts become its command line again is
//! [`hexgait_cli::commands::argv`]. The commands that need no libtorch are `hexgait-cli`'s.

pub mod actor;
pub mod args;
pub mod config;
pub mod dashboard;
pub mod demos;
pub mod eval;
pub mod export;
pub mod learner;
pub mod report;
pub mod run;
pub mod serve;
pub mod train;
pub mod up;
