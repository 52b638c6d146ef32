//! `hexgait-learner`: the service roles over gRPC (package `hexgait.v1` of `hexgait-proto`).
//!
//! - [`planner`]: the `Planner` service, a trained policy walked on a field, for `hexgait serve`
//!   and the learner;
//! - [`weights`]: the newest policy weights, broadcast with `tokio::sync::watch` (a slow reader
//!   skips versions and never stalls the writer), cut into chunks for the wire;
//! - [`server`]: one gRPC server with health checking (`grpc.health.v1`), reflection, message
//!   limits and an optional bearer token, bound where it is told (127.0.0.1 by default) and
//!   stopped by a shutdown signal.
//!
//! The domain (game, TFM, policy, rollout) comes from `hexgait-core` and `hexgait-agents`; this
//! crate only moves messages and calls them.

pub mod planner;
pub mod server;
pub mod weights;

pub use planner::{PlannerCore, PlannerService, PolicySource};
