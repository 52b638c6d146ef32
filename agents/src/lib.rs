//! `hexgait-agents`: Hybrid-MASAC (section 3.2, Algorithm 1) and the learned baselines of
//! appendix D (MASAC, SAC-Free, SAC-Tripod, HFG-DRL) on libtorch through `tch`.
//!
//! One library for training and inference, so there is one definition of a policy:
//! - [`nets`]: per-agent hybrid policies and the attention critic (eq. 1-3, 5-7);
//! - [`policy`]: the acting policy on its own (an actor's, the planner's) and the one seeded way
//!   of drawing actions;
//! - [`sac`]: the [`sac::Learner`], its losses (eq. 4, 8-11) and target networks;
//! - [`config`]: an agent's configuration (learner, schedule, evaluation weights);
//! - [`device`]: the process's device (`--device cpu|cuda|auto`);
//! - [`checkpoint`]: runs on disk: checkpoints, the curve, new runs and resumes;
//! - [`buffer`]: the replay buffer, plain data in and tensor batches out;
//! - [`spec`]: each [`spec::Method`]'s observations and how its outputs drive the game;
//! - [`returns`]: n-step returns folded from one game's transitions;
//! - [`rollout`]: games stepped in lockstep against any [`hexgait_core::game::FeasibilityOracle`];
//! - [`search`]: the `search` planner, a best-first search over the policy's proposed steps;
//! - [`steps`]: the two halves of the training loop, the acting step and the learning step, each
//!   written once for the single-process trainer and the service's actor and learner;
//! - [`limiter`]: the update-to-data rate limiter both sides ask;
//! - [`stats`]: a run's curve, its window of episodes and its scalar log;
//! - [`train`]: the single-process trainer (the two steps in one thread), resume and fine-tuning;
//! - [`demos`]: demonstrations from A*-Free plans, in the policy's own hybrid actions;
//! - [`export`]: policy-only exports (the policy and its game, no critics or optimiser state).
//!
//! The learner's update takes a batch from a buffer it does not own, and the rollout reaches the
//! feasibility model only through the batched oracle trait, so the distributed service (actor
//! processes, TFM workers, one learner) reuses this code as it is.

pub mod adam;
pub mod bandit;
pub mod buffer;
pub mod checkpoint;
pub mod config;
pub mod demos;
pub mod device;
pub mod durable;
pub mod error;
pub mod export;
pub mod kernels;
pub mod limiter;
pub mod nets;
pub mod periodic;
pub mod policy;
pub mod returns;
pub mod rollout;
pub mod sac;
mod sac_cpu;
pub mod search;
pub mod spec;
pub mod stats;
pub mod steps;
pub mod train;

pub use error::AgentError;
pub use spec::Method;
