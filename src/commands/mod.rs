//! The subcommands: one file each, its flags (`XArgs`, whose doc comments are its `--help`) and
//! its `run`; the flag groups several share are in [`args`]; how the flags of a role that
//! `hexgait up` starts become its command line again, in [`argv`].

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

pub use hexgait_cli::commands::{argv, astar, plan, status, terrain, tfm, tfm_worker};
