//! The weights `--weights averaged` evaluates are the target policy `phi-bar`: a copy of the
//! policy before any update, its Polyak average after (with `tau = 1` the policy itself again).
//! Alone in its own test binary: it seeds libtorch's global generator, which a test running
//! beside it in the same process would also draw from.

mod common;

use hexgait_agents::policy::Draw;
use hexgait_agents::rollout::EvalWeights;
use hexgait_agents::sac::{Learner, SacConfig};
use hexgait_agents::Method;
use tch::{Device, Kind, Tensor};

fn mean_actions(l: &Learner, w: EvalWeights, obs: &Tensor) -> Tensor {
    l.policy_of(w).act(obs, Draw::Mean).unwrap().1
}

fn distance(a: &Tensor, b: &Tensor) -> f64 {
    f64::try_from((a - b).abs().sum(Kind::Double)).unwrap()
}

#[test]
fn averaged_weights_start_as_the_policy_and_trail_it_by_tau() {
    let m = Method::HybridMasac;
    let game = hexgait_core::game::GameParams::default();
    let (n, od, c) = (
        m.agents() as i64,
        m.obs_dim(&game) as i64,
        m.action_dim() as i64,
    );
    for tau in [0.01, 1.0] {
        tch::manual_seed(0);
        let cfg = SacConfig {
            tau,
            ..common::tiny_sac()
        };
        let mut sut = Learner::new(m.net_shape(&game), cfg, Device::Cpu).unwrap();
        let obs = Tensor::randn([n, 5, od], (Kind::Float, Device::Cpu));
        let start = mean_actions(&sut, EvalWeights::Current, &obs);
        let start_avg = mean_actions(&sut, EvalWeights::Averaged, &obs);
        assert!(
            distance(&start, &start_avg) < 1e-6,
            "tau {tau}: the averaged policy starts as a copy"
        );
        for _ in 0..3 {
            sut.update(&common::random_batch(n, 8, od, c)).unwrap();
        }
        let now = mean_actions(&sut, EvalWeights::Current, &obs);
        let avg = mean_actions(&sut, EvalWeights::Averaged, &obs);
        let moved = distance(&now, &start);
        assert!(moved > 1e-4, "tau {tau}: three updates moved the policy");
        if tau == 1.0 {
            assert!(
                distance(&now, &avg) < 1e-5,
                "tau 1: the average is the policy"
            );
        } else {
            let moved_avg = distance(&avg, &start);
            assert!(
                moved_avg > 0.0 && moved_avg < 0.2 * moved,
                "tau {tau}: the average moved {moved_avg}, the policy {moved}"
            );
        }
    }
}

#[test]
fn unknown_evaluation_weights_are_refused_with_the_choices() {
    assert_eq!(
        EvalWeights::parse("averaged").unwrap(),
        EvalWeights::Averaged
    );
    assert_eq!(EvalWeights::parse("current").unwrap(), EvalWeights::Current);
    let e = EvalWeights::parse("best").unwrap_err().to_string();
    assert!(e.contains("current, averaged or slow-averaged"), "{e}");
}
