//! Freezing the critics in the policy step changes no number. Alone in its own test binary: it
//! compares two runs that draw from libtorch's global generator, which a test running beside it
//! in the same process would also draw from.

mod common;

use hexgait_agents::sac::Learner;
use hexgait_agents::Method;
use tch::Device;

#[test]
fn freezing_the_critics_in_the_policy_step_changes_no_weight_and_leaves_them_trainable() {
    let m = Method::HybridMasac;
    let run = |freeze: bool| {
        tch::manual_seed(0);
        // Freezing is a matter of libtorch's autograd: its path, not the CPU path's.
        let cfg = hexgait_agents::sac::SacConfig {
            cpu_kernels: false,
            ..common::tiny_sac()
        };
        let mut sut = Learner::new(
            m.net_shape(&hexgait_core::game::GameParams::default()),
            cfg,
            Device::Cpu,
        )
        .unwrap();
        sut.set_freeze_critics(freeze);
        tch::manual_seed(7);
        let (n, obs, c) = (
            m.agents() as i64,
            m.obs_dim(&hexgait_core::game::GameParams::default()) as i64,
            m.action_dim() as i64,
        );
        for _ in 0..3 {
            sut.update(&common::random_batch(n, 8, obs, c)).unwrap();
        }
        let (mut v, _) = sut.state();
        v.sort_by(|a, b| a.0.cmp(&b.0));
        v
    };
    let a = run(true);
    let b = run(false);
    assert_eq!(a.len(), b.len());
    assert!(
        a.iter().any(|(n, _)| n.starts_with("var.q0.")),
        "the critics are in the state"
    );
    // Every variable and every optimiser moment, bit for bit.
    for ((name, x), (_, y)) in a.iter().zip(&b) {
        assert!(x.equal(y), "{name} differs");
        if name.starts_with("var.q") {
            assert!(x.requires_grad(), "{name} is left frozen");
        }
    }
}
