//! The subcommands: one file each, its flags (`XArgs`, whose doc comments are its `--help`) and
//! its `run`; the flag groups several share are in [`args`]; how the flags of a role that
//! `hexgait up` starts become its command line again, in [`argv`].

pub mod actor;
pub mod args;
pub mod argv;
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
pub mod tfm_worker;
pub mod train;
pub mod up;
