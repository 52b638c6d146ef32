//! The newest policy weights, broadcast in the learner.
//!
//! The learner publishes each version once into a `tokio::sync::watch` channel: a subscriber
//! always sees the newest value, a slow one skips the versions it missed, and publishing never
//! waits for anyone. On the wire a version goes as chunks ([`hexgait_proto::weights`]).

use std::sync::Arc;

use hexgait_proto::weights::Weights;

/// The receiving end of the broadcast: `None` until the first version.
pub type WeightsRx = tokio::sync::watch::Receiver<Option<Arc<Weights>>>;
/// The sending end of the broadcast.
pub type WeightsTx = tokio::sync::watch::Sender<Option<Arc<Weights>>>;

/// A broadcast with nothing in it yet.
pub fn channel() -> (WeightsTx, WeightsRx) {
    tokio::sync::watch::channel(None)
}
