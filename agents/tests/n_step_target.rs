//! The critic's target with n-step returns bootstraps with `gamma^n`. Alone in its own test
//! binary: it compares runs that draw from libtorch's global generator, which a test running
//! beside it in the same process would also draw from.

mod common;

use hexgait_agents::sac::{Learner, SacConfig};
use hexgait_agents::Method;
use tch::Device;

#[test]
fn an_n_step_target_bootstraps_with_gamma_to_the_n() {
    let m = Method::HybridMasac;
    let game = hexgait_core::game::GameParams::default();
    // The policy's weights after two updates: the second's policy step reads the critics the
    // first's target trained.
    let after = |gamma: f64, n_step: usize| {
        tch::manual_seed(0);
        let cfg = SacConfig {
            gamma,
            n_step,
            ..common::tiny_sac()
        };
        let mut sut = Learner::new(m.net_shape(&game), cfg, Device::Cpu).unwrap();
        tch::manual_seed(7);
        let b = common::random_batch(
            m.agents() as i64,
            8,
            m.obs_dim(&game) as i64,
            m.action_dim() as i64,
        );
        let first = sut.update(&b).unwrap();
        sut.update(&b).unwrap();
        (first.critic_loss, sut.policy_weights().unwrap())
    };
    let two_step = after(0.9, 2);
    assert_eq!(two_step, after(0.9f64.powi(2), 1));
    let one_step = after(0.9, 1);
    assert_ne!(two_step.0, one_step.0, "the discount must reach the loss");
    assert_ne!(two_step.1, one_step.1);
}
