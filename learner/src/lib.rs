//! `hexgait-learner`: the learner role and the Planner over gRPC (package `hexgait.v1` of
//! `hexgait-proto`). The actor is its sibling, `hexgait-actor`; the two meet only in
//! `hexgait-proto`.
//!
//! - [`learner`]: the learner process: durable ingest, the updates, the broadcast, `Status`;
//! - [`planner`]: the `Planner` service, a trained policy walked on a field, for `hexgait serve`
//!   and the learner;
//! - [`replay_log`]: every acknowledged transition batch on disk exactly once (append-only
//!   segments, group commit, crash recovery);
//! - [`weights`]: the newest policy weights, broadcast with `tokio::sync::watch` (a slow reader
//!   skips versions and never stalls the writer), cut into chunks for the wire;
//! - [`server`]: one gRPC server with health checking (`grpc.health.v1`), reflection, message
//!   limits and an optional bearer token, bound where it is told (127.0.0.1 by default) and
//!   stopped by a shutdown signal.
//!
//! The domain (game, TFM, policy, rollout) comes from `hexgait-core` and `hexgait-agents`; this
//! crate only moves messages and calls them.

pub mod accept;
pub mod ingest;
pub mod learner;
pub mod planner;
pub mod replay_log;
pub mod server;
pub mod weights;

// The tests' scratch folders, one copy for every crate (the root crate's `tests/common`).
#[cfg(test)]
#[path = "../../tests/common/scratch.rs"]
mod scratch;

pub use planner::{PlannerCore, PlannerService, PolicySource};
