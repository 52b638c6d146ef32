//! Same seed twice, results compared bit for bit (its own process: libtorch's generator is global).

mod common;

use hexgait_agents::checkpoint::CHECKPOINT_FILE;
use hexgait_agents::train::Budget;
use hexgait_agents::Method;
use tch::Tensor;

fn run(
    dir: &std::path::Path,
    seed: u64,
) -> (
    Vec<hexgait_agents::checkpoint::CurvePoint>,
    Vec<(String, Tensor)>,
) {
    // With periodic evaluations (every 10 updates on 2 pairs): they must not disturb the run.
    let mut agent = common::tiny_agent();
    agent.train.eval_every_updates = 10;
    agent.train.eval_pairs = 2;
    let mut sut = hexgait_agents::train::Trainer::new(
        Method::HybridMasac,
        hexgait_core::ModelConfig::default(),
        agent,
        common::field(),
        seed,
        dir,
    )
    .unwrap();
    sut.run(
        Budget {
            seconds: None,
            episodes: Some(3),
            transitions: None,
        },
        &mut |_| {},
    )
    .unwrap();
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join(CHECKPOINT_FILE)).unwrap()).unwrap();
    let w = Tensor::load_multi(dir.join(meta["weights"].as_str().unwrap())).unwrap();
    (sut.curve().to_vec(), w)
}

#[test]
fn same_seed_gives_the_same_curve_weights_and_periodic_evaluations() {
    let (a, b, c) = (
        common::scratch("det-a"),
        common::scratch("det-b"),
        common::scratch("det-c"),
    );
    let (curve_a, w_a) = run(&a, 5);
    let (curve_b, w_b) = run(&b, 5);
    assert!(
        curve_a.iter().any(|p| p.updates > 0),
        "the run must reach the learning phase"
    );
    let strip = |c: &[hexgait_agents::checkpoint::CurvePoint]| {
        c.iter()
            .map(|p| {
                (
                    p.episode,
                    p.transitions,
                    p.updates,
                    p.steps,
                    p.reward_per_step.to_bits(),
                    p.success,
                )
            })
            .collect::<Vec<_>>()
    };
    assert_eq!(strip(&curve_a), strip(&curve_b));
    // The evaluations at the same points with the same results (their seconds differ).
    let evals = |d: &std::path::Path| -> Vec<(u64, u64, u64, u64, bool)> {
        std::fs::read_to_string(d.join(hexgait_agents::periodic::EVALS_FILE))
            .unwrap()
            .lines()
            .map(|l| {
                let e: hexgait_agents::periodic::EvalRecord = serde_json::from_str(l).unwrap();
                (
                    e.updates,
                    e.asr.to_bits(),
                    e.aer.to_bits(),
                    e.aes.to_bits(),
                    e.best,
                )
            })
            .collect()
    };
    assert!(!evals(&a).is_empty(), "the run evaluated");
    assert_eq!(evals(&a), evals(&b));
    assert_eq!(w_a.len(), w_b.len());
    for ((na, ta), (nb, tb)) in w_a.iter().zip(&w_b) {
        assert_eq!(na, nb);
        assert!(ta.equal(tb), "{na} differs between two runs of one seed");
    }
    // Another seed gives another run.
    let (curve_c, _) = run(&c, 6);
    assert_ne!(strip(&curve_a), strip(&curve_c));
}
