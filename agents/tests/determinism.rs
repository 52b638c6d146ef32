//! Same seed twice, results compared bit for bit (its own process: libtorch's generator is global).

mod common;

use hexgait_agents::train::{Budget, CHECKPOINT_FILE};
use hexgait_agents::Method;
use tch::Tensor;

fn run(
    dir: &std::path::Path,
    seed: u64,
) -> (
    Vec<hexgait_agents::train::CurvePoint>,
    Vec<(String, Tensor)>,
) {
    let mut sut = common::trainer(Method::HybridMasac, dir, seed);
    sut.run(
        Budget {
            seconds: None,
            episodes: Some(3),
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
fn same_seed_gives_the_same_curve_and_weights() {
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
    let strip = |c: &[hexgait_agents::train::CurvePoint]| {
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
    assert_eq!(w_a.len(), w_b.len());
    for ((na, ta), (nb, tb)) in w_a.iter().zip(&w_b) {
        assert_eq!(na, nb);
        assert!(ta.equal(tb), "{na} differs between two runs of one seed");
    }
    // Another seed gives another run.
    let (curve_c, _) = run(&c, 6);
    assert_ne!(strip(&curve_a), strip(&curve_c));
}
