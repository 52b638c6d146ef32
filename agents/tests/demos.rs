//! Demonstrations from A*-Free ([`hexgait_agents::demos`]) with the real A*, game, TFM and
//! libtorch: expressed plans replay to A*'s own stances, what cannot be expressed says why, and
//! the files round-trip (a damaged one is refused).

mod common;

use std::sync::Arc;

use hexgait_agents::buffer::Experience;
use hexgait_agents::demos::{
    demonstrate, demonstrate_all, express, load_demos, save_demos, DemosMeta, Inexpressible,
    DEMOS_META, DEMOS_TENSORS, DEMOS_VERSION,
};
use hexgait_agents::Method;
use hexgait_core::astar::Planner;
use hexgait_core::game::Game;
use hexgait_core::metrics::evaluation_pairs;
use hexgait_core::terrain::{EnvKind, FieldFamily, Terrain};
use hexgait_core::tfm::{GaitMode, Transition};
use hexgait_core::ModelConfig;

/// The default model with A*-Free on an 80 x 80 grid, a training field (E3/150 seed 1), and the
/// successful plans of `n` pairs on it.
fn plans(
    n: usize,
) -> (
    ModelConfig,
    Arc<Terrain>,
    Vec<(hexgait_core::game::EpisodeStart, hexgait_core::astar::Plan)>,
) {
    let mut model = ModelConfig::default();
    model.astar.grid = 80;
    let field = common::field();
    let tfm = model.build_tfm(GaitMode::Free).unwrap();
    let starts = evaluation_pairs(&tfm, &field, &model.game, n, 3).unwrap();
    let mut planner = Planner::new(tfm, &field, model.game.clone(), &model.astar).unwrap();
    let found = starts
        .iter()
        .filter_map(|s| planner.plan(s).plan.map(|p| (*s, p)))
        .collect();
    (model, field, found)
}

fn game(
    model: &ModelConfig,
    field: &Arc<Terrain>,
    start: hexgait_core::game::EpisodeStart,
) -> Game {
    let tfm = model.build_tfm(GaitMode::Free).unwrap();
    Game::new(
        tfm.robot().clone(),
        field.clone(),
        model.game.clone(),
        start,
    )
    .unwrap()
}

#[test]
fn expressed_plans_replay_to_a_stars_own_stances_and_end_at_the_target() {
    let (model, field, found) = plans(6);
    assert!(
        found.len() >= 4,
        "A*-Free 80 x 80 reached {} of 6",
        found.len()
    );
    let tfm = model.build_tfm(GaitMode::Free).unwrap();
    let m = Method::HybridMasac;
    let mut whole = 0;
    for (start, plan) in &found {
        let mut g = game(&model, &field, *start);
        let mut out = Vec::new();
        let why = demonstrate(m, &mut g, &tfm, start, plan, &mut out).unwrap();
        assert!(out.len() <= plan.steps());
        // Played again from outside: each demonstration's action, decoded by the game, proposes
        // A*'s next stance, and the TFM accepts it.
        let mut replay = game(&model, &field, *start);
        for (k, e) in out.iter().enumerate() {
            let act = m.decode(&replay, &e.option, &e.action).unwrap();
            let p = replay.propose(&act).unwrap();
            let want = plan.stances[k + 1];
            assert!(
                (p.transition.to.pose.position - want.pose.position).norm() < 1e-3,
                "step {k}"
            );
            for (f, w) in p.transition.to.feet.iter().zip(&want.feet) {
                assert!((f - w).norm() < 1e-3, "step {k}");
            }
            assert_eq!(p.transition.support, plan.phases[k]);
            assert!(e.action.iter().all(|v| v.abs() <= 1.0));
            let v = tfm.check(&p.transition).unwrap();
            assert!(v.feasible, "step {k}");
            replay.apply(&p, &v);
        }
        if why.is_none() {
            whole += 1;
            assert_eq!(out.len(), plan.steps());
            assert!(
                out.last().unwrap().terminal,
                "a whole plan ends at the target"
            );
            assert!(out[..out.len() - 1].iter().all(|e| !e.terminal));
        }
    }
    let mut all = Vec::new();
    let mut g = game(&model, &field, found[0].0);
    let c = demonstrate_all(m, &mut g, &tfm, found.iter().map(|(s, p)| (s, p)), &mut all).unwrap();
    assert_eq!(c.plans, found.len() as u64);
    assert_eq!(c.whole, whole);
    assert_eq!(c.expressed, all.len() as u64);
    let stopped = c.body_step
        + c.tilt
        + c.swing_reach
        + c.swing_height
        + c.foothold
        + c.mismatch
        + c.refused
        + c.short;
    assert_eq!(
        c.whole + stopped,
        c.plans,
        "each plan is whole or stopped once"
    );
}

#[test]
fn steps_beyond_the_action_bounds_say_which_bound() {
    let (model, field, found) = plans(2);
    let (start, _) = found[0];
    let g = game(&model, &field, start);
    let from = start.stance;
    let stay = Transition {
        from,
        to: from,
        support: [true; 6],
        normals: [nalgebra::Vector3::z(); 6],
    };
    let (options, values) = express(&g, &stay).unwrap();
    assert_eq!(options, vec![1; 6]);
    assert!(
        values.iter().all(|v| *v == 0.0),
        "standing still asks for nothing"
    );
    let mut far = stay;
    far.to.pose.position.x += 0.2;
    assert_eq!(express(&g, &far), Err(Inexpressible::BodyStep));
    let mut turn = stay;
    turn.to.pose.roll += 0.5;
    assert_eq!(express(&g, &turn), Err(Inexpressible::Tilt));
    let mut reach = stay;
    reach.support[0] = false;
    reach.to.feet[0].x += 0.5;
    assert_eq!(express(&g, &reach), Err(Inexpressible::SwingReach));
    let mut high = stay;
    high.support[0] = false;
    high.to.feet[0].z += 0.3;
    assert_eq!(express(&g, &high), Err(Inexpressible::SwingHeight));
    // Only Hybrid-MASAC's actions are made.
    let mut g = g;
    let tfm = model.build_tfm(GaitMode::Free).unwrap();
    let e = demonstrate(
        Method::SacFree,
        &mut g,
        &tfm,
        &start,
        &found[0].1,
        &mut Vec::new(),
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("hybrid-masac"), "{e}");
}

#[test]
fn demonstrations_round_trip_through_their_files_and_a_damaged_file_is_refused() {
    let (meta, demos) = demonstrations(&plans(3).0);
    assert!(!demos.is_empty());
    let dir = common::scratch("demos");
    save_demos(&dir, &meta, &demos).unwrap();
    let (m2, back) = load_demos(&dir).unwrap();
    assert_eq!(m2, meta);
    assert_eq!(back, demos);
    // A metadata file that counts other experiences than the tensors hold is refused.
    let mut lying = meta.clone();
    lying.experiences += 1;
    std::fs::write(dir.join(DEMOS_META), serde_json::to_vec(&lying).unwrap()).unwrap();
    let e = load_demos(&dir).unwrap_err().to_string();
    assert!(e.contains("shape"), "{e}");
    // A truncated tensors file is refused, not read as fewer demonstrations.
    save_demos(&dir, &meta, &demos).unwrap();
    let path = dir.join(DEMOS_TENSORS);
    let bytes = std::fs::read(&path).unwrap();
    std::fs::write(&path, &bytes[..bytes.len() / 2]).unwrap();
    assert!(load_demos(&dir).is_err());
}

/// Demonstrations of the default game (E3/150 seed 1, A*-Free 80 x 80, 3 pairs) and their
/// metadata. `model` is the game's (its field and plans come from [`plans`]).
fn demonstrations(model: &ModelConfig) -> (DemosMeta, Vec<Experience>) {
    let (_, field, found) = plans(3);
    let tfm = model.build_tfm(GaitMode::Free).unwrap();
    let mut demos = Vec::new();
    let mut g = game(model, &field, found[0].0);
    let c = demonstrate_all(
        Method::HybridMasac,
        &mut g,
        &tfm,
        found.iter().map(|(s, p)| (s, p)),
        &mut demos,
    )
    .unwrap();
    let meta = DemosMeta {
        version: DEMOS_VERSION,
        method: Method::HybridMasac,
        model: model.clone(),
        family: FieldFamily::of_kind(EnvKind::E3, 150, 1, 1),
        pairs: 3,
        pair_seed: 3,
        grid: 80,
        reached: found.len() as u64,
        expressed: c,
        experiences: demos.len(),
        commit: None,
        command: "test".into(),
    };
    (meta, demos)
}

/// [`demonstrations`] written into `dir`; how many.
fn demos_folder(dir: &std::path::Path, model: &ModelConfig) -> usize {
    let (meta, demos) = demonstrations(model);
    save_demos(dir, &meta, &demos).unwrap();
    demos.len()
}

#[test]
fn a_run_with_demonstrations_trains_on_them_and_refuses_those_of_another_game() {
    use hexgait_agents::train::{Budget, Trainer};
    let dir = common::scratch("demos-train");
    let demos = dir.join("demos");
    assert!(demos_folder(&demos, &ModelConfig::default()) > 0);
    let mut agent = common::tiny_agent();
    agent.train.demos = Some(demos.display().to_string());
    agent.train.demo_share = 0.5;
    let run = dir.join("run");
    let mut t = Trainer::new(
        Method::HybridMasac,
        ModelConfig::default(),
        agent.clone(),
        common::field(),
        1,
        &run,
    )
    .unwrap();
    let budget = Budget {
        seconds: None,
        episodes: Some(2),
        transitions: None,
    };
    t.run(budget, &mut |_| {}).unwrap();
    assert!(t.meta().counters.updates > 0, "no update ran");
    assert_eq!(
        t.meta().agent.train.demos,
        agent.train.demos,
        "the run records them"
    );
    // Demonstrations played in another game (here the local observation) would teach its
    // actions: refused, naming the difference.
    let mut local = ModelConfig::default();
    local.game.observation = hexgait_core::game::ObservationMode::Local;
    let e = Trainer::new(
        Method::HybridMasac,
        local,
        agent,
        common::field(),
        1,
        &dir.join("run2"),
    )
    .unwrap_err()
    .to_string();
    assert!(
        e.contains("train.demos") && e.contains("another game"),
        "{e}"
    );
}

#[test]
fn a_star_held_to_the_action_bounds_gives_plans_expressed_whole() {
    let mut model = ModelConfig::default();
    model.astar.grid = 80;
    model.astar.action_bounds = true;
    let field = common::field();
    let tfm = model.build_tfm(GaitMode::Free).unwrap();
    let starts = evaluation_pairs(&tfm, &field, &model.game, 6, 3).unwrap();
    let mut planner = Planner::new(
        tfm.with_mode(GaitMode::Free),
        &field,
        model.game.clone(),
        &model.astar,
    )
    .unwrap();
    let found: Vec<_> = starts
        .iter()
        .filter_map(|s| planner.plan(s).plan.map(|p| (*s, p)))
        .collect();
    assert!(!found.is_empty(), "the bounded A* found no plan of 6");
    let mut g = game(&model, &field, found[0].0);
    let mut out = Vec::new();
    let c = demonstrate_all(
        Method::HybridMasac,
        &mut g,
        &tfm,
        found.iter().map(|(s, p)| (s, p)),
        &mut out,
    )
    .unwrap();
    assert_eq!(c.whole, c.plans, "{c:?}");
    assert_eq!(c.expressed, c.steps);
}
