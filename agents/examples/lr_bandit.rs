//! The bandit of `tests/bandit.rs` at three learning rates, five seeds each (the learning-rate
//! record of docs/decisions.md). `cargo run --release -p hexgait-agents --example lr_bandit`.
//! A tiny hybrid-action task: a two-phase bandit
//! with a continuous optimum per agent. Agent 0 is paid most for option 0 with its action at 0.5,
//! agent 1 for option 1 with its action at -0.3; the other option pays less everywhere.

use rand::SeedableRng;
use tch::{Device, Kind, Tensor};

use hexgait_agents::buffer::{Experience, ExperienceShape, ReplayBuffer};
use hexgait_agents::nets::NetShape;
use hexgait_agents::sac::{Learner, SacConfig};

/// `(best option, its optimum)` per agent.
const BEST: [(i64, f32); 2] = [(0, 0.5), (1, -0.3)];

fn reward(agent: usize, option: i64, a: &[f32]) -> f32 {
    let (best, x) = BEST[agent];
    let v = a[option as usize];
    if option == best {
        1.0 - 4.0 * (v - x).powi(2)
    } else {
        0.2 - 4.0 * (v - x).powi(2)
    }
}

fn run(lr: f64, seed: i64, updates: usize) -> (bool, f64) {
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
    let mut sut = Learner::new(shape, cfg, Device::Cpu).unwrap();
    let es = ExperienceShape {
        agents: 2,
        obs: 2,
        action: 2,
        options: 2,
    };
    let mut buffer = ReplayBuffer::new(es, 10_000).unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let obs = Tensor::from_slice(&[0.3f32, -0.2, 0.3, -0.2]).view([2, 1, 2]);
    for _ in 0..updates {
        let (opt, act) = sut.act(&obs.repeat([1, 8, 1]), false);
        let opt: Vec<i64> = Vec::try_from(opt.permute([1, 0]).contiguous().view([-1])).unwrap();
        let act: Vec<f32> = Vec::try_from(act.permute([1, 0, 2]).contiguous().view([-1])).unwrap();
        for row in 0..8 {
            let o = &opt[2 * row..2 * row + 2];
            let a = &act[4 * row..4 * row + 4];
            let e = Experience {
                obs: vec![0.3, -0.2, 0.3, -0.2],
                option: o.to_vec(),
                action: a.to_vec(),
                reward: vec![reward(0, o[0], &a[0..2]), reward(1, o[1], &a[2..4])],
                next_obs: vec![0.3, -0.2, 0.3, -0.2],
                terminal: true,
            };
            buffer.push(&e).unwrap();
        }
        let b = buffer.sample(&mut rng, 128, Device::Cpu).unwrap();
        sut.update(&b).unwrap();
    }
    let (opt, act) = sut.act(&obs, true);
    let mut ok = true;
    let mut err = 0.0f64;
    for (agent, (best, x)) in BEST.iter().enumerate() {
        let o = opt.int64_value(&[agent as i64, 0]);
        let a = act.double_value(&[agent as i64, 0, o]);
        ok &= o == *best && (a - f64::from(*x)).abs() < 0.15;
        err = err.max((a - f64::from(*x)).abs());
    }
    let _ = Kind::Float;
    (ok, err)
}

fn main() {
    for lr in [3e-4, 3e-3, 1e-2] {
        let mut wins = 0;
        for seed in 0..5 {
            let (ok, _) = run(lr, seed, 400);
            wins += usize::from(ok);
        }
        println!("lr {lr:e}: solved {wins}/5 seeds in 400 updates");
    }
}
