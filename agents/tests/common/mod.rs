//! Tiny budgets for tests that train.
#![allow(dead_code)]

use std::path::Path;
use std::sync::Arc;

#[path = "../../../tests/common/scratch.rs"]
mod scratch;
pub use scratch::Scratch;

use hexgait_agents::config::{AgentConfig, TrainConfig};
use hexgait_agents::sac::{Batch, SacConfig};
use hexgait_agents::train::Trainer;
use hexgait_agents::Method;
use hexgait_core::terrain::{EnvKind, Terrain};
use hexgait_core::ModelConfig;
use tch::{Device, Kind, Tensor};

/// Small networks and a short schedule.
pub fn tiny_agent() -> AgentConfig {
    AgentConfig {
        sac: SacConfig {
            hidden: 16,
            features: 8,
            attention: 4,
            batch_size: 32,
            ..SacConfig::default()
        },
        train: TrainConfig {
            envs: 2,
            warmup: 64,
            update_ratio: 0.5,
            buffer_size: 10_000,
            checkpoint_secs: 1e6,
            torch_threads: 1,
            tfm_threads: 1,
            window: 200,
            eval_every_updates: 0,
            ..TrainConfig::default()
        },
    }
}

/// The default field, E3 with 150 piles, seed 1.
pub fn field() -> Arc<Terrain> {
    let m = ModelConfig::default();
    Arc::new(Terrain::generate(EnvKind::E3, 150, 1, &m.terrain).unwrap())
}

/// A fresh trainer of `method` writing to `dir`.
pub fn trainer(method: Method, dir: &Path, seed: u64) -> Trainer {
    Trainer::new(
        method,
        ModelConfig::default(),
        tiny_agent(),
        field(),
        seed,
        dir,
    )
    .unwrap()
}

/// An empty [`Scratch`] folder `TMP/hexgait-test-NAME-PID`, removed when a passing test drops it.
pub fn scratch(name: &str) -> Scratch {
    Scratch::new(&format!("test-{name}"))
}

/// A random minibatch of `n` agents by `b` transitions (`obs` and `c` values per agent), from
/// libtorch's global generator; nothing terminal.
pub fn random_batch(n: i64, b: i64, obs: i64, c: i64) -> Batch {
    let f = (Kind::Float, Device::Cpu);
    Batch {
        obs: Tensor::randn([n, b, obs], f),
        option: Tensor::zeros([n, b], (Kind::Int64, Device::Cpu)),
        action: Tensor::rand([n, b, c], f) * 2.0 - 1.0,
        reward: Tensor::randn([n, b], f),
        next_obs: Tensor::randn([n, b, obs], f),
        terminal: Tensor::zeros([b], f),
    }
}

/// Small learner widths (16, 8, 4) at batch 8, the rest `SacConfig`'s defaults.
pub fn tiny_sac() -> SacConfig {
    SacConfig {
        hidden: 16,
        features: 8,
        attention: 4,
        batch_size: 8,
        ..SacConfig::default()
    }
}
