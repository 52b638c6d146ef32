//! The algorithm solves a tiny hybrid-action task within a small budget: the two-phase bandit of
//! `hexgait_agents::bandit` (best option and continuous optimum per agent).

use hexgait_agents::bandit::{train_bandit, BEST};

#[test]
fn hybrid_masac_solves_a_two_phase_bandit() {
    let r = train_bandit(3e-3, 7, 400).unwrap();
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
    assert!(r.solved(0.15));
    assert!(r.alpha_discrete.iter().all(|a| a.is_finite() && *a > 0.0));
}

#[test]
fn a_learner_that_does_not_train_does_not_solve_it() {
    // The check can fail: with no updates the policy is the random initial one.
    let r = train_bandit(3e-3, 7, 0).unwrap();
    assert!(!r.solved(0.05), "{r:?}");
}
