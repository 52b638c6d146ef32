//! Metrics of section 4.1 and the seeded evaluation pairs.
//!
//! - AER: total reward / steps of an episode (the reward of a step is the mean over the six legs'
//!   `r_i`), averaged over episodes.
//! - AES: steps / start-target distance [mm] of an episode, averaged over episodes. A failed episode
//!   counts the steps it used (the step budget when it timed out or, for A*, when no path exists).
//! - ASR: fraction of successful episodes.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::error::{ConfigError, GameError};
use crate::game::{sample_start, EpisodeStart, GameParams};
use crate::terrain::Terrain;
use crate::tfm::Tfm;

/// One finished episode (or A* pair).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EpisodeRecord {
    /// Steps used.
    pub steps: usize,
    /// Start-target distance [mm].
    pub distance_mm: f64,
    /// Total reward (`None` for planners without a reward).
    pub total_reward: Option<f64>,
    /// Reached the target.
    pub success: bool,
}

/// AER, AES, ASR over a set of episodes.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    /// Average episode reward per step (`None` when no episode has a reward).
    pub aer: Option<f64>,
    /// Average steps per millimetre.
    pub aes: f64,
    /// Success rate in `[0, 1]`.
    pub asr: f64,
    /// Episodes.
    pub episodes: usize,
}

impl Summary {
    /// Summarises; an empty set gives zeros.
    pub fn of(records: &[EpisodeRecord]) -> Self {
        let n = records.len();
        if n == 0 {
            return Self {
                aer: None,
                aes: 0.0,
                asr: 0.0,
                episodes: 0,
            };
        }
        let aes = records
            .iter()
            .map(|r| r.steps as f64 / r.distance_mm.max(1e-9))
            .sum::<f64>()
            / n as f64;
        let asr = records.iter().filter(|r| r.success).count() as f64 / n as f64;
        let rewards: Vec<f64> = records
            .iter()
            .filter_map(|r| r.total_reward.map(|t| t / r.steps.max(1) as f64))
            .collect();
        let aer = (!rewards.is_empty()).then(|| rewards.iter().sum::<f64>() / rewards.len() as f64);
        Self {
            aer,
            aes,
            asr,
            episodes: n,
        }
    }
}

/// `count` start/target pairs drawn from `pair_seed` on a field: the same seed gives the same pairs.
pub fn evaluation_pairs(
    tfm: &Tfm,
    terrain: &Terrain,
    game: &GameParams,
    count: usize,
    pair_seed: u64,
) -> Result<Vec<EpisodeStart>, GameError> {
    let mut rng = ChaCha8Rng::seed_from_u64(pair_seed);
    (0..count)
        .map(|_| sample_start(tfm, terrain, game, &mut rng))
        .collect()
}

/// The policy an evaluation plays.
///
/// Stochastic is the default (our choice; the paper does not say): an infeasible transition leaves
/// the state, and so the observation, unchanged, so a deterministic policy that proposes one
/// infeasible step proposes it again until the episode is cut. A draw tries another step. The
/// draws are seeded (the pair seed), so an evaluation is repeatable.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum EvalPolicy {
    /// Draws from the policy, from a generator seeded for the evaluation.
    #[default]
    Stochastic,
    /// The most likely phase and `tanh(mean)`.
    Deterministic,
}

impl EvalPolicy {
    /// Name on the command line and in files.
    pub fn name(self) -> &'static str {
        match self {
            Self::Stochastic => "stochastic",
            Self::Deterministic => "deterministic",
        }
    }

    /// Parses [`EvalPolicy::name`].
    pub fn parse(s: &str) -> Result<Self, ConfigError> {
        match s {
            "stochastic" => Ok(Self::Stochastic),
            "deterministic" => Ok(Self::Deterministic),
            _ => Err(ConfigError::invalid(
                "policy",
                format!("unknown evaluation policy {s:?}: stochastic or deterministic"),
            )),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn summary_follows_the_definitions() {
        let r = [
            EpisodeRecord {
                steps: 10,
                distance_mm: 500.0,
                total_reward: Some(5.0),
                success: true,
            },
            EpisodeRecord {
                steps: 100,
                distance_mm: 400.0,
                total_reward: Some(-20.0),
                success: false,
            },
        ];
        let s = Summary::of(&r);
        assert!((s.aes - (0.02 + 0.25) / 2.0).abs() < 1e-12);
        assert!((s.asr - 0.5).abs() < 1e-12);
        assert!((s.aer.unwrap() - (0.5 - 0.2) / 2.0).abs() < 1e-12);
        assert_eq!(Summary::of(&[]).episodes, 0);
    }
}
