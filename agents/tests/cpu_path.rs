//! The update's CPU path (`sac.cpu_kernels`, `agents/src/sac_cpu/`) held equal to libtorch's
//! autograd: the gradients of one update, and the losses and weights over a hundred updates.
//!
//! Both paths draw their noise from libtorch's one global generator, so these tests live in a
//! process of their own and take turns (`SERIAL`): a test drawing beside them would shift the
//! draws of one path and not the other's.

use std::sync::Mutex;

use tch::{Device, Kind, Tensor};

use hexgait_agents::nets::NetShape;
use hexgait_agents::sac::{Batch, Learner, SacConfig};

static SERIAL: Mutex<()> = Mutex::new(());

/// A learner of `agents` agents with options of `dims`, at small widths, from seed 0.
fn learner(agents: i64, dims: Vec<i64>, cpu_kernels: bool, twin_critics: bool) -> Learner {
    tch::manual_seed(0);
    let cfg = SacConfig {
        hidden: 16,
        features: 8,
        attention: 4,
        twin_critics,
        cpu_kernels,
        ..SacConfig::default()
    };
    Learner::new(
        NetShape {
            agents,
            obs: 5,
            option_dims: dims,
            hidden: 0,
            features: 0,
            attention: 0,
        },
        cfg,
        Device::Cpu,
    )
    .unwrap()
}

/// A minibatch drawn from `seed`, about a fifth of it terminal.
fn batch(l: &Learner, b: i64, seed: i64) -> Batch {
    tch::manual_seed(seed);
    let s = l.shape();
    let (n, c, k) = (s.agents, s.continuous(), s.options());
    let f = (Kind::Float, Device::Cpu);
    Batch {
        obs: Tensor::randn([n, b, s.obs], f),
        option: Tensor::randint(k, [n, b], (Kind::Int64, Device::Cpu)),
        action: Tensor::rand([n, b, c], f) * 2.0 - 1.0,
        reward: Tensor::randn([n, b], f),
        next_obs: Tensor::randn([n, b, s.obs], f),
        terminal: Tensor::rand([b], f).ge(0.8).to_kind(Kind::Float),
    }
}

/// The largest difference relative to the largest magnitude of `want`.
fn relative(got: &[f32], want: &[f32]) -> f32 {
    assert_eq!(got.len(), want.len());
    let scale = want.iter().fold(0f32, |m, x| m.max(x.abs())).max(1e-12);
    got.iter()
        .zip(want)
        .fold(0f32, |m, (a, b)| m.max((a - b).abs()))
        / scale
}

fn weights(l: &Learner) -> Vec<f32> {
    let (state, _) = l.state();
    state
        .into_iter()
        .filter(|(name, _)| name.starts_with("var."))
        .flat_map(|(_, t)| Vec::<f32>::try_from(t.contiguous().view([-1])).unwrap())
        .collect()
}

/// One update's critic and policy gradients, both ways from the same weights, batch and
/// noise: six agents with two options (Hybrid-MASAC), six with one (MASAC), one agent (the
/// single-agent baselines), with twin critics and with one, the critic masked and not.
#[test]
fn the_cpu_paths_gradients_equal_libtorchs_in_one_update() {
    let _turn = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    for (agents, dims, twins, masked) in [
        (6, vec![3, 5], true, true),
        (6, vec![3, 5], true, false),
        (6, vec![10], true, true),
        (1, vec![14], true, true),
        (6, vec![3, 5], false, true),
    ] {
        let tag = format!("{agents} agents, options {dims:?}, twins {twins}, masked {masked}");
        let sut = learner(agents, dims, false, twins);
        let mut cfg = sut.config().clone();
        cfg.critic_mask = masked;
        let mut sut = if masked {
            sut
        } else {
            tch::manual_seed(0);
            Learner::new(sut.shape().clone(), cfg, Device::Cpu).unwrap()
        };
        let b = batch(&sut, 33, 4);
        let [(torch_critic, cpu_critic), (torch_policy, cpu_policy)] =
            sut.gradients_both_ways(&b, 9).unwrap();
        let largest = |v: &[f32]| v.iter().fold(0f32, |m, x| m.max(x.abs()));
        assert!(
            largest(&torch_critic) > 1e-3,
            "{tag}: a critic gradient to compare"
        );
        assert!(
            largest(&torch_policy) > 1e-3,
            "{tag}: a policy gradient to compare"
        );
        let e = relative(&cpu_critic, &torch_critic);
        assert!(
            e < 1e-4,
            "{tag}: critic gradient off by {e} of its largest entry"
        );
        let e = relative(&cpu_policy, &torch_policy);
        assert!(
            e < 1e-4,
            "{tag}: policy gradient off by {e} of its largest entry"
        );
    }
}

/// Issue 45's equal-results target at test size: a hundred updates from one seed on either
/// path give the same statistics and weights, to what rounding amplified by a hundred Adam
/// steps leaves: stated here as 1e-5 relative (measured: about 2e-7 for both).
#[test]
fn a_hundred_updates_on_the_cpu_path_track_libtorchs_losses_and_weights() {
    let _turn = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let mut torch = learner(6, vec![3, 5], false, true);
    let mut cpu = learner(6, vec![3, 5], true, true);
    let start = weights(&cpu);
    let mut worst = 0f64;
    for step in 0..100 {
        let b = batch(&torch, 64, 100 + step);
        tch::manual_seed(1000 + step);
        let want = torch.update(&b).unwrap();
        tch::manual_seed(1000 + step);
        let got = cpu.update(&b).unwrap();
        for (g, w) in [
            (got.critic_loss, want.critic_loss),
            (got.policy_loss, want.policy_loss),
            (got.q_mean, want.q_mean),
            (got.alpha_discrete, want.alpha_discrete),
            (got.alpha_continuous, want.alpha_continuous),
            (got.entropy_discrete, want.entropy_discrete),
            (got.entropy_continuous, want.entropy_continuous),
        ] {
            worst = worst.max((g - w).abs() / w.abs().max(1.0));
        }
    }
    let (w_torch, w_cpu) = (weights(&torch), weights(&cpu));
    let drift = relative(&w_cpu, &w_torch);
    eprintln!("after 100 updates: statistics within {worst:e}, weights within {drift:e}");
    assert!(worst < 1e-5, "a statistic drifted by {worst} (relative)");
    assert!(drift < 1e-5, "a weight drifted by {drift} of the largest");
    // And both trained: the weights moved from their start.
    let moved = relative(&w_cpu, &start);
    assert!(moved > 1e-2, "the weights barely moved: {moved}");
}
