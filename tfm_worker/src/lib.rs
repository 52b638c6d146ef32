//! `hexgait-tfm-worker`: the transition feasibility model in worker processes over iceoryx2
//! shared memory, and the actor-side oracle over a pool of them.
//!
//! - [`worker`]: `hexgait tfm-worker`: one process, one service, one solver thread;
//! - [`pool`]: [`TfmPool`], a [`hexgait_core::game::FeasibilityOracle`] that spreads each batch
//!   over the workers, first ready first served, and resends a lost worker's part;
//! - [`wire`]: the bytes of requests and replies, read defensively;
//! - [`ipc`]: the services' names and limits, in one place for both sides.
//!
//! The model itself is `hexgait_core::tfm::Tfm`: a worker calls its `check_batch` and nothing
//! else, so a worker's verdict is the in-process verdict, bit for bit.

pub mod cli;
pub mod ipc;
pub mod pool;
pub mod wire;
pub mod worker;

pub use pool::{PoolOptions, PoolStats, TfmPool};
pub use worker::{serve, WorkerCounters, WorkerError, WorkerOptions};
