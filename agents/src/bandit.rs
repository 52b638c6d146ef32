//! A tiny hybrid-action task for checking the learner: a two-phase bandit with a continuous optimum
//! per agent. Agent 0 is paid most for option 0 with its action at 0.5, agent 1 for option 1 with
//! its action at -0.3; the other option pays 0.8 less everywhere. Episodes are one step long.
//! Used by the test `tests/bandit.rs` and the learning-rate record `examples/lr_bandit.rs`.

use rand::SeedableRng;
use tch::{Device, Tensor};

use crate::buffer::{Experience, ExperienceShape, ReplayBuffer};
use crate::error::AgentError;
use crate::nets::NetShape;
use crate::policy::Draw;
use crate::sac::{Learner, SacConfig};

/// `(best option, its optimum)` per agent.
pub const BEST: [(i64, f32); 2] = [(0, 0.5), (1, -0.3)];

fn reward(agent: usize, option: i64, a: &[f32]) -> f32 {
    let (best, x) = BEST[agent];
    let v = a[option as usize];
    let base = if option == best { 1.0 } else { 0.2 };
    base - 4.0 * (v - x).powi(2)
}

/// What the deterministic policy does after training.
#[derive(Debug, Clone, PartialEq)]
pub struct BanditOutcome {
    /// Option chosen by each agent.
    pub options: [i64; 2],
    /// Each agent's action for its chosen option.
    pub actions: [f64; 2],
    /// Final discrete temperatures.
    pub alpha_discrete: Vec<f64>,
}

impl BanditOutcome {
    /// Both agents chose their best option with the action within `tol` of its optimum.
    pub fn solved(&self, tol: f64) -> bool {
        (0..2).all(|i| {
            self.options[i] == BEST[i].0 && (self.actions[i] - f64::from(BEST[i].1)).abs() < tol
        })
    }
}

/// Trains a two-agent learner (seeded with `seed`, one torch thread) for `updates` updates of
/// batch 128, eight new experiences each, at learning rate `lr`.
pub fn train_bandit(lr: f64, seed: i64, updates: usize) -> Result<BanditOutcome, AgentError> {
    tch::manual_seed(seed);
    tch::set_num_threads(1);
    let cfg = SacConfig {
        lr,
        hidden: 32,
        features: 16,
        attention: 8,
        batch_size: 128,
        init_alpha: 0.05,
        ..SacConfig::default()
    };
    let shape = NetShape {
        agents: 2,
        obs: 2,
        option_dims: vec![1, 1],
        hidden: 0,
        features: 0,
        attention: 0,
    };
    let mut sut = Learner::new(shape, cfg, Device::Cpu)?;
    let es = ExperienceShape {
        agents: 2,
        obs: 2,
        action: 2,
        options: 2,
    };
    let mut buffer = ReplayBuffer::new(es, 10_000)?;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed as u64);
    let mut act_rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed as u64 ^ 0xac75);
    let o = [0.3f32, -0.2, 0.3, -0.2];
    let obs = Tensor::from_slice(&o).view([2, 1, 2]);
    for _ in 0..updates {
        let (opt, act) = sut
            .policy()
            .act(&obs.repeat([1, 8, 1]), Draw::Sample(&mut act_rng))?;
        let opt: Vec<i64> = Vec::try_from(opt.permute([1, 0]).contiguous().view([-1]))?;
        let act: Vec<f32> = Vec::try_from(act.permute([1, 0, 2]).contiguous().view([-1]))?;
        for row in 0..8 {
            let op = &opt[2 * row..2 * row + 2];
            let a = &act[4 * row..4 * row + 4];
            buffer.push(&Experience {
                obs: o.to_vec(),
                option: op.to_vec(),
                action: a.to_vec(),
                reward: vec![reward(0, op[0], &a[0..2]), reward(1, op[1], &a[2..4])],
                next_obs: o.to_vec(),
                terminal: true,
            })?;
        }
        let b = buffer.sample(&mut rng, 128, Device::Cpu)?;
        sut.update(&b)?;
    }
    let (opt, act) = sut.policy().act(&obs, Draw::Mean)?;
    let options = [opt.int64_value(&[0, 0]), opt.int64_value(&[1, 0])];
    let actions = [
        act.double_value(&[0, 0, options[0]]),
        act.double_value(&[1, 0, options[1]]),
    ];
    Ok(BanditOutcome {
        options,
        actions,
        alpha_discrete: sut.temperatures().0,
    })
}
