//! The subcommands: one file each, its flags (`XArgs`, whose doc comments are its `--help`) and
//! its `run`; the flag groups several share are in [`args`].

pub mod actor;
pub mod args;
pub mod astar;
pub mod config;
pub mod dashboard;
pub mod eval;
pub mod export;
pub mod learner;
pub mod plan;
pub mod report;
pub mod run;
pub mod serve;
pub mod status;
pub mod terrain;
pub mod tfm;
pub mod train;
pub mod up;
