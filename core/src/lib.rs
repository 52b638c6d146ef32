//! # hexgait-core
//!
//! The domain library of hexgait: the hexapod robot ([`robot`]), plum blossom pile fields
//! ([`terrain`]), the Markov game of the paper's section 2 and appendix B ([`game`]), the Transition
//! Feasibility Model of appendix C ([`tfm`]), the A* baselines of appendix D ([`astar`]) and the
//! metrics of section 4.1 ([`metrics`]). All parameters live in [`config::ModelConfig`].
//!
//! It does no I/O and knows nothing of gRPC, shared memory or libtorch: services build on it.
//! Units are SI throughout (metres, radians, seconds, kilograms, newtons).

pub mod astar;
pub mod config;
pub mod error;
pub mod game;
pub mod metrics;
pub mod robot;
pub mod terrain;
pub mod tfm;
pub mod transition;

pub use config::ModelConfig;
pub use error::{ConfigError, GameError, OracleError, TerrainError, TfmError};
