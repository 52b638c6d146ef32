//! Error types of the domain library, one enum per area.
//!
//! An infeasible transition is not an error (it is a [`crate::tfm::Verdict`]); errors are kept for
//! bad input: non-finite numbers, malformed transitions, invalid configuration or terrain.

use thiserror::Error;

/// A configuration value that failed validation.
#[derive(Debug, Clone, PartialEq, Error)]
#[non_exhaustive]
pub enum ConfigError {
    /// A named field has a value outside its documented domain.
    #[error("invalid {field}: {reason}")]
    Invalid {
        /// Dotted path of the field, for example `tfm.friction`.
        field: String,
        /// What is wrong with it.
        reason: String,
    },
}

impl ConfigError {
    /// Shorthand for [`ConfigError::Invalid`].
    pub fn invalid(field: impl Into<String>, reason: impl Into<String>) -> Self {
        Self::Invalid {
            field: field.into(),
            reason: reason.into(),
        }
    }
}

/// A terrain that cannot be generated or loaded.
#[derive(Debug, Clone, PartialEq, Error)]
#[non_exhaustive]
pub enum TerrainError {
    /// The requested piles do not fit the field at the minimum spacing.
    #[error("cannot place {requested} piles at a minimum spacing of {spacing} m on a {size} m field (placed {placed})")]
    TooDense {
        /// Piles asked for.
        requested: usize,
        /// Piles placed before giving up.
        placed: usize,
        /// Minimum spacing [m].
        spacing: f64,
        /// Field side [m].
        size: f64,
    },
    /// More piles than could ever fit at the minimum spacing ([`crate::terrain::TerrainParams::max_piles`]).
    #[error("{requested} piles cannot fit at a minimum spacing of {spacing} m on a {size} m field: at most {max} could")]
    CannotFit {
        /// Piles asked for.
        requested: usize,
        /// The most that could fit.
        max: usize,
        /// Minimum spacing [m].
        spacing: f64,
        /// Field side [m].
        size: f64,
    },
    /// A field has no piles.
    #[error("a terrain needs at least one pile")]
    Empty,
    /// A pile coordinate is NaN or infinite.
    #[error("pile {index} has a non-finite coordinate")]
    NonFinite {
        /// Index of the pile.
        index: usize,
    },
    /// A parameter of the generator is invalid.
    #[error(transparent)]
    Config(#[from] ConfigError),
}

/// Bad input to the transition feasibility model.
#[derive(Debug, Clone, PartialEq, Error)]
#[non_exhaustive]
pub enum TfmError {
    /// A number in the transition is NaN or infinite.
    #[error("non-finite value in {field}")]
    NonFinite {
        /// Which part of the transition.
        field: &'static str,
    },
    /// A support leg's foot is not at the same place at the start and the end.
    #[error("support leg {leg} moves its foot by {distance} m")]
    SupportFootMoved {
        /// The leg.
        leg: u8,
        /// How far [m].
        distance: f64,
    },
    /// A contact normal has zero length.
    #[error("contact normal of leg {leg} has zero length")]
    ZeroNormal {
        /// The leg.
        leg: u8,
    },
    /// The body yaw changes; yaw is fixed along a plan.
    #[error("the body yaw changes from {from} to {to} rad; yaw is fixed")]
    YawChanged {
        /// Start yaw [rad].
        from: f64,
        /// End yaw [rad].
        to: f64,
    },
}

/// Bad input to the Markov game.
#[derive(Debug, Clone, PartialEq, Error)]
#[non_exhaustive]
pub enum GameError {
    /// An action component is NaN or infinite.
    #[error("non-finite action component for leg {leg}")]
    NonFiniteAction {
        /// The leg.
        leg: u8,
    },
    /// A flat action vector has the wrong length for its layout.
    #[error("action vector has {got} values, the {layout} layout needs {want}")]
    ActionLength {
        /// Layout name.
        layout: &'static str,
        /// Expected length.
        want: usize,
        /// Given length.
        got: usize,
    },
    /// No valid initial stance was found.
    #[error("no valid start and target found in {attempts} attempts: the field is too sparse or too small")]
    NoValidStart {
        /// Attempts made.
        attempts: usize,
    },
    /// The episode is over; call reset.
    #[error("the episode is over; reset first")]
    EpisodeOver,
    /// The transition feasibility model rejected the input.
    #[error(transparent)]
    Tfm(#[from] TfmError),
}

/// A failure of a feasibility oracle itself (transport, worker, bookkeeping): never a verdict.
/// An infeasible transition is an answer ([`crate::tfm::Verdict`]); this is the absence of one,
/// and the caller must not turn it into a reward.
#[derive(Debug, Clone, PartialEq, Error)]
#[non_exhaustive]
pub enum OracleError {
    /// Sending a batch to a worker or reading its answer failed.
    #[error("feasibility transport failed: {0}")]
    Transport(String),
    /// A worker failed while solving (it panicked, died or sent a malformed answer).
    #[error("feasibility worker {worker} failed: {reason}")]
    Worker {
        /// Which worker.
        worker: String,
        /// What happened.
        reason: String,
    },
    /// No worker is there to solve the batch.
    #[error("no feasibility worker is available: {0}")]
    Unavailable(String),
    /// The answers do not match the batch.
    #[error("the feasibility oracle answered {got} of {want} transitions")]
    Count {
        /// Transitions sent.
        want: usize,
        /// Answers received.
        got: usize,
    },
    /// A ticket that was never issued or was already collected.
    #[error("unknown feasibility ticket {0}")]
    UnknownTicket(u64),
}
