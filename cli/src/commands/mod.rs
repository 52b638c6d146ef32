//! The subcommands that need no libtorch: one file each, its flags (`XArgs`, whose doc comments
//! are its `--help`) and its `run`; the flag groups several share are in [`args`]; how the flags of
//! a role that `hexgait up` starts become its command line again, in [`argv`].

pub mod args;
pub mod argv;
pub mod astar;
pub mod config;
pub mod plan;
pub mod status;
pub mod terrain;
pub mod tfm;
pub mod tfm_worker;
