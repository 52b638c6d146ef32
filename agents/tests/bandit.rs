//! The algorithm solves a tiny hybrid-action task within a small budget: the two-phase bandit of
//! `hexgait_agents::bandit` (best option and continuous optimum per agent). One test function on
//! purpose: libtorch's generator is global, and tests of one binary run in parallel threads.

use hexgait_agents::bandit::{train_bandit, BEST};

#[test]
fn hybrid_masac_solves_a_two_phase_bandit_and_an_untrained_learner_does_not() {
    // The check can fail: with no updates the policy is the random initial one.
    let untrained = train_bandit(3e-3, 1, 0).unwrap();
    assert!(!untrained.solved(0.05), "{untrained:?}");
    let r = train_bandit(3e-3, 1, 400).unwrap();
    for (agent, (best, x)) in BEST.iter().enumerate() {
        assert_eq!(
            r.options[agent], *best,
            "agent {agent} picked option {}",
            r.options[agent]
        );
        let a = r.actions[agent];
        assert!(
            (a - f64::from(*x)).abs() < 0.15,
            "agent {agent}: action {a}, optimum {x}"
        );
    }
    assert!(r.alpha_discrete.iter().all(|a| a.is_finite() && *a > 0.0));
}
