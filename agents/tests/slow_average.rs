//! The slow average of the policy's weights (`sac.slow_average_tau`, `--weights
//! slow-averaged`): a copy of the policy at the start, a slower average than the target policy's
//! after updates, read by no loss, and started from the target policy when a checkpoint from
//! before it has none. The tests take one lock: they draw from libtorch's global generator,
//! which tests running beside them in this binary would also draw from.

mod common;

use std::sync::Mutex;

use hexgait_agents::policy::Draw;
use hexgait_agents::rollout::EvalWeights;
use hexgait_agents::sac::{Learner, SacConfig};
use hexgait_agents::Method;
use tch::{Device, Kind, Tensor};

static TORCH_GENERATOR: Mutex<()> = Mutex::new(());

const METHOD: Method = Method::HybridMasac;

fn dims() -> (i64, i64, i64) {
    let game = hexgait_core::game::GameParams::default();
    (
        METHOD.agents() as i64,
        METHOD.obs_dim(&game) as i64,
        METHOD.action_dim() as i64,
    )
}

/// A tiny learner from seed 0, then `updates` updates on batches from seed 7.
fn trained(cfg: SacConfig, updates: usize) -> Learner {
    let game = hexgait_core::game::GameParams::default();
    tch::manual_seed(0);
    let mut sut = Learner::new(METHOD.net_shape(&game), cfg, Device::Cpu).unwrap();
    tch::manual_seed(7);
    let (n, od, c) = dims();
    for _ in 0..updates {
        sut.update(&common::random_batch(n, 8, od, c)).unwrap();
    }
    sut
}

fn mean_actions(l: &Learner, w: EvalWeights, obs: &Tensor) -> Tensor {
    l.policy_of(w).act(obs, Draw::Mean).unwrap().1
}

fn distance(a: &Tensor, b: &Tensor) -> f64 {
    f64::try_from((a - b).abs().sum(Kind::Double)).unwrap()
}

fn probe() -> Tensor {
    let (n, od, _) = dims();
    Tensor::randn([n, 5, od], (Kind::Float, Device::Cpu))
}

#[test]
fn the_slow_average_starts_as_the_policy_and_trails_it_more_slowly_than_the_target_policy() {
    let _lock = TORCH_GENERATOR.lock().unwrap_or_else(|e| e.into_inner());
    let cfg = SacConfig {
        tau: 0.05,
        slow_average_tau: 0.005,
        ..common::tiny_sac()
    };
    let fresh = trained(cfg.clone(), 0);
    let obs = probe();
    let start = mean_actions(&fresh, EvalWeights::Current, &obs);
    assert!(
        distance(
            &start,
            &mean_actions(&fresh, EvalWeights::SlowAveraged, &obs)
        ) < 1e-6,
        "the slow average starts as a copy of the policy"
    );
    let sut = trained(cfg, 5);
    let moved = |w| distance(&mean_actions(&sut, w, &obs), &start);
    let (policy, averaged, slow) = (
        moved(EvalWeights::Current),
        moved(EvalWeights::Averaged),
        moved(EvalWeights::SlowAveraged),
    );
    assert!(policy > 1e-4, "five updates moved the policy ({policy})");
    assert!(
        slow > 0.0 && slow < 0.5 * averaged && averaged < policy,
        "policy moved {policy}, its average (tau 0.05) {averaged}, the slow one (0.005) {slow}"
    );
    // With a rate of 1 the slow average is the policy itself.
    let one = trained(
        SacConfig {
            slow_average_tau: 1.0,
            ..common::tiny_sac()
        },
        3,
    );
    assert!(
        distance(
            &mean_actions(&one, EvalWeights::Current, &obs),
            &mean_actions(&one, EvalWeights::SlowAveraged, &obs)
        ) < 1e-5,
        "rate 1: the slow average is the policy"
    );
}

#[test]
fn the_slow_average_rate_changes_no_other_variable_or_optimiser_moment() {
    let _lock = TORCH_GENERATOR.lock().unwrap_or_else(|e| e.into_inner());
    let state = |rate: f64| {
        let sut = trained(
            SacConfig {
                slow_average_tau: rate,
                ..common::tiny_sac()
            },
            3,
        );
        let (mut v, steps) = sut.state();
        v.sort_by(|a, b| a.0.cmp(&b.0));
        (v, steps)
    };
    let (a, steps_a) = state(1e-3);
    let (b, steps_b) = state(0.5);
    assert_eq!(steps_a, steps_b);
    assert_eq!(a.len(), b.len());
    let mut slow_differs = false;
    for ((name, x), (other, y)) in a.iter().zip(&b) {
        assert_eq!(name, other);
        if name.starts_with("var.slow_policy.") {
            slow_differs |= !x.equal(y);
        } else {
            assert!(x.equal(y), "{name} depends on the slow average's rate");
        }
    }
    assert!(slow_differs, "the slow average itself follows its rate");
}

#[test]
fn a_checkpoint_state_without_the_slow_average_loads_it_from_the_target_policy() {
    let _lock = TORCH_GENERATOR.lock().unwrap_or_else(|e| e.into_inner());
    let src = trained(common::tiny_sac(), 3);
    let (all, steps) = src.state();
    let before: Vec<(String, Tensor)> = all
        .into_iter()
        .filter(|(k, _)| !k.starts_with("var.slow_policy."))
        .collect();
    let mut sut = trained(common::tiny_sac(), 0);
    sut.load_state(before, steps, true).unwrap();
    let obs = probe();
    let averaged = mean_actions(&src, EvalWeights::Averaged, &obs);
    assert!(
        distance(
            &mean_actions(&sut, EvalWeights::SlowAveraged, &obs),
            &averaged
        ) < 1e-6
    );
    assert!(distance(&mean_actions(&sut, EvalWeights::Averaged, &obs), &averaged) < 1e-6);
    // A state that has some other variable missing is still refused, naming it.
    let (all, steps) = src.state();
    let holed: Vec<(String, Tensor)> = all
        .into_iter()
        .filter(|(k, _)| k != "var.policy.l1.w")
        .collect();
    let e = sut.load_state(holed, steps, true).unwrap_err().to_string();
    assert!(e.contains("policy.l1.w") && e.contains("missing"), "{e}");
}

#[test]
fn a_slow_average_rate_outside_0_1_is_refused_and_the_weights_name_parses() {
    for rate in [0.0, -0.1, 1.5, f64::NAN] {
        let cfg = SacConfig {
            slow_average_tau: rate,
            ..SacConfig::default()
        };
        let e = cfg.validate().unwrap_err().to_string();
        assert!(e.contains("sac.slow_average_tau"), "{rate}: {e}");
    }
    assert_eq!(
        EvalWeights::parse("slow-averaged").unwrap(),
        EvalWeights::SlowAveraged
    );
    assert_eq!(EvalWeights::SlowAveraged.name(), "slow-averaged");
    let e = EvalWeights::parse("slow").unwrap_err().to_string();
    assert!(e.contains("slow-averaged"), "{e}");
}
