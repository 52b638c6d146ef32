//! Learner updates at Table 4's batch of 1024 and policy inference for one step of six legs.
//! `HEXGAIT_TORCH_THREADS` (default 2) and `HEXGAIT_BENCH_METHODS` (comma list) narrow it;
//! `HEXGAIT_BENCH_WIDTHS=hidden,features,attention` (default `SacConfig`'s 64,32,16) sets the widths;
//! `HEXGAIT_BENCH_BATCHES` (comma list, default none) adds `update_batch_<n>` at other batch sizes.
//!
//! - `update_batch_1024` times [`Learner::update`] alone: the minibatch is drawn in criterion's
//!   untimed setup (`iter_batched`); `update_batch_1024_unfrozen` the same with the critics'
//!   weight gradients computed in the policy step (as before they were frozen there);
//!   `update_batch_1024_cpu_kernels` the same update on the CPU path (`sac.cpu_kernels`);
//!   `sample_batch_1024` times the draw on its own.
//! - `act_one_step` times the seeded stochastic draw that evaluation and the rollout use
//!   (`Learner::policy().act` with `Draw::Sample`); `act_one_step_deterministic` the most likely option and `tanh(mean)`.
#![allow(missing_docs)] // criterion's macros generate undocumented items

use criterion::{criterion_group, criterion_main, BatchSize, Criterion};
use rand::SeedableRng;
use tch::{Device, Kind, Tensor};

use hexgait_agents::buffer::{Experience, ExperienceShape, ReplayBuffer};
use hexgait_agents::policy::Draw;
use hexgait_agents::sac::{Learner, SacConfig};
use hexgait_agents::Method;

fn filled_buffer(m: Method) -> ReplayBuffer {
    let shape = ExperienceShape {
        agents: m.agents(),
        obs: m.obs_dim(&hexgait_core::game::GameParams::default()),
        action: m.action_dim(),
        options: m.option_dims().len(),
    };
    let mut b = ReplayBuffer::new(shape, 10_000).unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    use rand::Rng;
    for _ in 0..5000 {
        let n = m.agents();
        let r = |k: usize, rng: &mut rand_chacha::ChaCha8Rng| {
            (0..k)
                .map(|_| rng.random_range(-1.0f32..1.0))
                .collect::<Vec<_>>()
        };
        b.push(&Experience {
            obs: r(
                n * m.obs_dim(&hexgait_core::game::GameParams::default()),
                &mut rng,
            ),
            option: (0..n)
                .map(|_| rng.random_range(0..m.option_dims().len() as i64))
                .collect(),
            action: r(n * m.action_dim(), &mut rng),
            reward: r(n, &mut rng),
            next_obs: r(
                n * m.obs_dim(&hexgait_core::game::GameParams::default()),
                &mut rng,
            ),
            terminal: false,
        })
        .unwrap();
    }
    b
}

fn bench(c: &mut Criterion) {
    let threads: i32 = std::env::var("HEXGAIT_TORCH_THREADS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(2);
    tch::set_num_threads(threads);
    tch::manual_seed(0);
    let only = std::env::var("HEXGAIT_BENCH_METHODS").unwrap_or_default();
    for m in [Method::HybridMasac, Method::Masac, Method::SacTripod] {
        if !only.is_empty() && !only.split(',').any(|x| x == m.name()) {
            continue;
        }
        let mut cfg = SacConfig::default();
        if let Ok(w) = std::env::var("HEXGAIT_BENCH_WIDTHS") {
            let v: Vec<i64> = w.split(',').map(|x| x.trim().parse().unwrap()).collect();
            assert_eq!(v.len(), 3, "HEXGAIT_BENCH_WIDTHS=hidden,features,attention");
            (cfg.hidden, cfg.features, cfg.attention) = (v[0], v[1], v[2]);
        }
        let mut learner = Learner::new(
            m.net_shape(&hexgait_core::game::GameParams::default()),
            cfg,
            Device::Cpu,
        )
        .unwrap();
        let buffer = filled_buffer(m);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        // Then the same update with the critics' weight gradients computed in the policy step
        // (the waste the default removes), back to back with the first.
        for (name, freeze, cpu_kernels) in [
            ("update_batch_1024", true, false),
            ("update_batch_1024_unfrozen", false, false),
            ("update_batch_1024_cpu_kernels", true, true),
        ] {
            learner.set_freeze_critics(freeze);
            learner.set_cpu_kernels(cpu_kernels);
            c.bench_function(&format!("{}/{name}", m.name()), |b| {
                b.iter_batched(
                    || buffer.sample(&mut rng, 1024, Device::Cpu).unwrap(),
                    |batch| learner.update(&batch).unwrap(),
                    BatchSize::PerIteration,
                )
            });
        }
        learner.set_freeze_critics(true);
        learner.set_cpu_kernels(false);
        let batches = std::env::var("HEXGAIT_BENCH_BATCHES").unwrap_or_default();
        for n in batches.split(',').filter(|x| !x.trim().is_empty()) {
            let n: usize = n.trim().parse().expect("HEXGAIT_BENCH_BATCHES=n,n,...");
            c.bench_function(&format!("{}/update_batch_{n}", m.name()), |b| {
                b.iter_batched(
                    || buffer.sample(&mut rng, n, Device::Cpu).unwrap(),
                    |batch| learner.update(&batch).unwrap(),
                    BatchSize::PerIteration,
                )
            });
        }
        c.bench_function(&format!("{}/sample_batch_1024", m.name()), |b| {
            b.iter(|| buffer.sample(&mut rng, 1024, Device::Cpu).unwrap())
        });
        let obs = Tensor::randn(
            [
                m.agents() as i64,
                1,
                m.obs_dim(&hexgait_core::game::GameParams::default()) as i64,
            ],
            (Kind::Float, Device::Cpu),
        );
        let mut draws = rand_chacha::ChaCha8Rng::seed_from_u64(2);
        c.bench_function(&format!("{}/act_one_step", m.name()), |b| {
            b.iter(|| {
                learner
                    .policy()
                    .act(&obs, Draw::Sample(&mut draws))
                    .unwrap()
            })
        });
        c.bench_function(&format!("{}/act_one_step_deterministic", m.name()), |b| {
            b.iter(|| learner.policy().act(&obs, Draw::Mean).unwrap())
        });
    }
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(20).measurement_time(std::time::Duration::from_secs(8));
    targets = bench
}
criterion_main!(benches);
