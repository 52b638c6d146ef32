//! Errors of the learning library.

use hexgait_core::error::{ConfigError, GameError, TerrainError};

/// What can go wrong while building, training, saving or loading an agent.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum AgentError {
    /// A parameter is out of range.
    #[error("invalid parameter {field}: {reason}")]
    Config {
        /// The parameter.
        field: String,
        /// Why.
        reason: String,
    },
    /// A model parameter (robot, terrain, game) is invalid.
    #[error(transparent)]
    Model(#[from] ConfigError),
    /// The game refused an action or could not start an episode.
    #[error(transparent)]
    Game(#[from] GameError),
    /// A field could not be made.
    #[error(transparent)]
    Terrain(#[from] TerrainError),
    /// A batch does not fit the networks.
    #[error("bad batch: {0}")]
    Batch(String),
    /// A checkpoint is missing, unreadable or belongs to another model.
    #[error("bad checkpoint: {0}")]
    Checkpoint(String),
    /// Policy weights (a broadcast message or a checkpoint's policy) do not fit the network.
    #[error("bad policy weights: {0}")]
    Weights(String),
    /// The feasibility oracle failed (a transport or worker failure, not a verdict).
    #[error(transparent)]
    Oracle(#[from] hexgait_core::error::OracleError),
    /// Losses became NaN or infinite.
    #[error("training diverged: {0}")]
    Diverged(String),
    /// One update's critic loss was not finite: it was not applied (no optimiser stepped, no
    /// weight changed), and training may go on with the next minibatch.
    #[error("update not applied: {0}")]
    UpdateRefused(String),
    /// libtorch failed.
    #[error("libtorch: {0}")]
    Torch(#[from] tch::TchError),
    /// Reading or writing a file failed.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The cause.
        source: std::io::Error,
    },
}

impl AgentError {
    /// A [`AgentError::Config`].
    pub fn config(field: impl Into<String>, reason: impl Into<String>) -> Self {
        Self::Config {
            field: field.into(),
            reason: reason.into(),
        }
    }

    /// An [`AgentError::Io`] for `path`.
    pub fn io(path: &std::path::Path, source: std::io::Error) -> Self {
        Self::Io {
            path: path.display().to_string(),
            source,
        }
    }
}

impl From<crate::durable::WriteError> for AgentError {
    fn from(e: crate::durable::WriteError) -> Self {
        AgentError::io(&e.path, e.source)
    }
}
