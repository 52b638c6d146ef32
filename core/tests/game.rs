//! Behaviour of the Markov game and the A* planners.

mod common;

use std::sync::Arc;

use hexgait_core::astar::{AstarParams, Planner};
use hexgait_core::game::{
    candidate_start_within, random_action, sample_start, ActionLayout, FootholdRule, Game,
    HybridAction, KinematicShare, LegAction, Phase, SwingReference, OBS_DIM,
};
use hexgait_core::metrics::evaluation_pairs;
use hexgait_core::robot::{LegId, LEGS};
use hexgait_core::terrain::{EnvKind, Terrain};
use hexgait_core::tfm::{GaitMode, Transition};
use hexgait_core::{GameError, ModelConfig};
use nalgebra::Vector3;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

fn setup(
    kind: EnvKind,
    piles: usize,
    seed: u64,
) -> (ModelConfig, hexgait_core::tfm::Tfm, Arc<Terrain>) {
    let cfg = ModelConfig::default();
    let tfm = cfg.build_tfm(GaitMode::Free).unwrap();
    let terrain = Arc::new(Terrain::generate(kind, piles, seed, &cfg.terrain).unwrap());
    (cfg, tfm, terrain)
}

/// Runs one seeded episode with random actions; returns every state and reward bit for bit.
fn episode_bits(seed: u64) -> Vec<u64> {
    let (cfg, tfm, terrain) = setup(EnvKind::E3, 150, 1);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let start = sample_start(&tfm, &terrain, &cfg.game, &mut rng).unwrap();
    let mut game = Game::new(tfm.robot().clone(), terrain, cfg.game.clone(), start).unwrap();
    let mut bits = Vec::new();
    loop {
        let a = random_action(&mut rng, &cfg.game.bounds, 0.7);
        let out = game.step(&a, &tfm).unwrap();
        bits.extend(out.rewards.iter().map(|r| r.to_bits()));
        bits.extend(game.observations().iter().flatten().map(|v| v.to_bits()));
        if out.done {
            break;
        }
    }
    bits
}

#[test]
fn the_same_seed_gives_bit_identical_episodes() {
    let a = episode_bits(5);
    assert_eq!(a, episode_bits(5));
    assert_ne!(a, episode_bits(6));
}

#[test]
fn starts_and_targets_follow_appendix_d_and_stand_on_piles() {
    let (cfg, tfm, terrain) = setup(EnvKind::E2, 200, 3);
    let pairs = evaluation_pairs(&tfm, &terrain, &cfg.game, 30, 8).unwrap();
    assert_eq!(
        pairs,
        evaluation_pairs(&tfm, &terrain, &cfg.game, 30, 8).unwrap()
    );
    for p in &pairs {
        assert!(p.distance() > cfg.game.min_distance);
        for (i, f) in p.stance.feet.iter().enumerate() {
            let (_, d) = terrain.nearest(f);
            assert!(d < 1e-12, "foot {i} is not on a pile");
            assert!(tfm.robot().foot_margin(LegId(i as u8), &p.stance.pose, f) > 0.0);
        }
    }
}

#[test]
fn an_infeasible_transition_leaves_the_state_unchanged_and_is_penalised() {
    let (cfg, tfm, terrain) = setup(EnvKind::E1, 300, 2);
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let start = sample_start(&tfm, &terrain, &cfg.game, &mut rng).unwrap();
    let mut game = Game::new(tfm.robot().clone(), terrain, cfg.game.clone(), start).unwrap();
    let before = *game.state();
    // Everyone swings: illegal phases.
    let mut a = HybridAction {
        legs: [LegAction::stay(); LEGS],
    };
    for l in a.legs.iter_mut() {
        l.phase = Phase::Swing;
    }
    let out = game.step(&a, &tfm).unwrap();
    assert!(!out.verdict.feasible);
    assert_eq!(game.state().stance, before.stance);
    assert_eq!(game.state().history, before.history);
    assert_eq!(game.state().step, 1);
    let r = &cfg.game.reward;
    assert_eq!(out.terms.phase, r.phase);
    assert_eq!(out.terms.infeasible, r.infeasible);
    assert_eq!(out.terms.step, r.step);
    assert_eq!(out.terms.progress, [0.0; LEGS]);
    assert_eq!(out.terms.goal, 0.0);
    for (i, v) in out.rewards.iter().enumerate() {
        let want =
            r.phase + out.terms.kinematic[i] + r.infeasible + r.step + out.terms.same_phase[i];
        assert!((v - want).abs() < 1e-12);
    }
}

#[test]
fn the_kinematic_penalty_goes_to_the_legs_outside_or_to_everyone() {
    let (mut cfg, tfm, terrain) = setup(EnvKind::E3, 150, 1);
    let mut rng = ChaCha8Rng::seed_from_u64(8);
    let start = sample_start(&tfm, &terrain, &cfg.game, &mut rng).unwrap();
    let game = Game::new(
        tfm.robot().clone(),
        terrain.clone(),
        cfg.game.clone(),
        start,
    )
    .unwrap();
    // A seeded search for a step with some legs, not all, outside their polyhedra.
    let (a, p) = (0..1000)
        .map(|_| {
            let a = random_action(&mut rng, &cfg.game.bounds, 0.7);
            let p = game.propose(&a).unwrap();
            (a, p)
        })
        .find(|(_, p)| (1..LEGS).contains(&p.kinematic_violations()))
        .expect("a partly violating step");
    let k = cfg.game.reward.kinematic;
    for share in [KinematicShare::Own, KinematicShare::Shared] {
        cfg.game.reward.kinematic_share = share;
        let mut g = Game::new(
            tfm.robot().clone(),
            terrain.clone(),
            cfg.game.clone(),
            start,
        )
        .unwrap();
        let p2 = g.propose(&a).unwrap();
        assert_eq!(p2, p);
        let v = tfm.check(&p.transition).unwrap();
        let out = g.apply(&p, &v);
        for i in 0..LEGS {
            let want = match share {
                KinematicShare::Own if p.kinematic_legs[i] => k,
                KinematicShare::Own => 0.0,
                KinematicShare::Shared => k * p.kinematic_violations() as f64,
            };
            assert_eq!(out.terms.kinematic[i], want, "leg {i}, {share:?}");
        }
    }
}

#[test]
fn standing_still_is_feasible_and_four_equal_phases_are_penalised() {
    let (cfg, tfm, terrain) = setup(EnvKind::E1, 300, 2);
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let start = sample_start(&tfm, &terrain, &cfg.game, &mut rng).unwrap();
    let mut game = Game::new(tfm.robot().clone(), terrain, cfg.game.clone(), start).unwrap();
    let stay = HybridAction {
        legs: [LegAction::stay(); LEGS],
    };
    // History starts all-support, so a fourth support step in a row is penalised at once.
    let out = game.step(&stay, &tfm).unwrap();
    assert!(out.verdict.feasible, "{:?}", out.verdict);
    assert_eq!(out.terms.same_phase, [cfg.game.reward.same_phase; LEGS]);
    assert_eq!(game.state().history[0], [Phase::Support; 3]);
}

#[test]
fn moving_the_body_towards_the_target_is_rewarded_per_leg() {
    let (cfg, tfm, terrain) = setup(EnvKind::E1, 300, 2);
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let start = sample_start(&tfm, &terrain, &cfg.game, &mut rng).unwrap();
    let mut game = Game::new(tfm.robot().clone(), terrain, cfg.game.clone(), start).unwrap();
    let dir = (start.target - start.stance.pose.position.xy()).normalize() * 0.01;
    let mut a = HybridAction {
        legs: [LegAction::stay(); LEGS],
    };
    for l in a.legs.iter_mut() {
        l.body = Vector3::new(dir.x, dir.y, 0.0);
    }
    let out = game.step(&a, &tfm).unwrap();
    assert!(out.verdict.feasible, "{:?}", out.verdict);
    for p in out.terms.progress {
        assert!(p > 0.0);
    }
    let moved = game.state().stance.pose.position - start.stance.pose.position;
    assert!(
        (moved.xy() - dir).norm() < 1e-12,
        "the body moves by the mean of the support actions"
    );
}

#[test]
fn a_reachable_foothold_is_the_nearest_candidate_inside_the_workspace_and_nearest_is_the_paper() {
    let (mut cfg, tfm, terrain) = setup(EnvKind::E3, 150, 1);
    let robot = tfm.robot().clone();
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let (mut moved, mut out_of_reach_kept) = (0, 0);
    for _ in 0..40 {
        let start = sample_start(&tfm, &terrain, &cfg.game, &mut rng).unwrap();
        let a = random_action(&mut rng, &cfg.game.bounds, 0.5);
        cfg.game.foothold = FootholdRule::Nearest;
        let nearest = Game::new(robot.clone(), terrain.clone(), cfg.game.clone(), start).unwrap();
        cfg.game.foothold = FootholdRule::Reachable;
        let reachable = Game::new(robot.clone(), terrain.clone(), cfg.game.clone(), start).unwrap();
        let (pn, pr) = (nearest.propose(&a).unwrap(), reachable.propose(&a).unwrap());
        // The rule changes where a swing foot lands, nothing else.
        assert_eq!(pn.transition.to.pose, pr.transition.to.pose);
        let pose = pr.transition.to.pose;
        for i in 0..LEGS {
            let leg = LegId(i as u8);
            if a.legs[i].phase == Phase::Support {
                assert_eq!(pn.transition.to.feet[i], pr.transition.to.feet[i]);
                continue;
            }
            let aim = pr.transition.to.feet[i];
            let near = terrain.nearest_n(
                &(reachable.swing_base(i, &pose) + a.legs[i].swing),
                cfg.game.foothold_candidates,
            );
            assert_eq!(pn.transition.to.feet[i], terrain.top(near[0].0), "leg {i}");
            let inside = near
                .iter()
                .find(|(p, _)| robot.foot_margin(leg, &pose, &terrain.top(*p)) > 0.0);
            match inside {
                Some((p, _)) => assert_eq!(aim, terrain.top(*p), "leg {i}"),
                None => {
                    assert_eq!(aim, terrain.top(near[0].0), "leg {i}");
                    out_of_reach_kept += 1;
                }
            }
            if aim != pn.transition.to.feet[i] {
                moved += 1;
                assert!(robot.foot_margin(leg, &pose, &aim) > 0.0);
                assert!(robot.foot_margin(leg, &pose, &pn.transition.to.feet[i]) <= 0.0);
                assert!(!pr.kinematic_legs[i] && pn.kinematic_legs[i]);
            }
        }
    }
    assert!(moved > 0, "no swing foot was moved to a reachable pile");
    assert!(
        out_of_reach_kept > 0,
        "every aimed foot had a reachable candidate"
    );
    // The paper's rule is the default; a candidate count outside 1..=16 is refused.
    assert_eq!(ModelConfig::default().game.foothold, FootholdRule::Nearest);
    for bad in [0, 17] {
        cfg.game.foothold_candidates = bad;
        let e = cfg.game.validate().unwrap_err().to_string();
        assert!(e.contains("game.foothold_candidates"), "{e}");
    }
}

#[test]
fn a_swing_action_is_a_change_of_the_nominal_foot_at_the_pending_pose_or_of_the_foot() {
    let (mut cfg, tfm, terrain) = setup(EnvKind::E1, 300, 2);
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let start = sample_start(&tfm, &terrain, &cfg.game, &mut rng).unwrap();
    let robot = tfm.robot().clone();
    // Legs 0, 2, 4 swing with a zero action while the supports carry the body 40 mm along x.
    let mut a = HybridAction {
        legs: [LegAction::stay(); LEGS],
    };
    for (i, l) in a.legs.iter_mut().enumerate() {
        l.body = Vector3::new(0.04, 0.0, 0.0);
        if i % 2 == 0 {
            l.phase = Phase::Swing;
        }
    }
    for reference in [SwingReference::Nominal, SwingReference::Foot] {
        cfg.game.swing_reference = reference;
        let game = Game::new(robot.clone(), terrain.clone(), cfg.game.clone(), start).unwrap();
        let p = game.propose(&a).unwrap();
        let pending = p.transition.to.pose;
        assert!((pending.position.x - start.stance.pose.position.x - 0.04).abs() < 1e-12);
        for i in [0, 2, 4] {
            let base = match reference {
                SwingReference::Nominal => pending.to_world(&robot.nominal_foot(LegId(i as u8))),
                SwingReference::Foot => start.stance.feet[i],
            };
            assert_eq!(game.swing_base(i, &pending), base);
            let (pile, _) = terrain.nearest(&base);
            assert_eq!(
                p.transition.to.feet[i],
                terrain.top(pile),
                "leg {i}, {reference:?}"
            );
        }
        for i in [1, 3, 5] {
            assert_eq!(p.transition.to.feet[i], start.stance.feet[i]);
        }
    }
    // With the body moved, the nominal reference lands somewhere else than the foot reference.
    assert_ne!(
        {
            cfg.game.swing_reference = SwingReference::Nominal;
            Game::new(robot.clone(), terrain.clone(), cfg.game.clone(), start)
                .unwrap()
                .propose(&a)
                .unwrap()
                .transition
                .to
                .feet
        },
        start.stance.feet
    );
}

#[test]
fn observations_have_the_layout_of_eq_12() {
    let (cfg, tfm, terrain) = setup(EnvKind::E3, 200, 2);
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let start = sample_start(&tfm, &terrain, &cfg.game, &mut rng).unwrap();
    let game = Game::new(tfm.robot().clone(), terrain, cfg.game.clone(), start).unwrap();
    let obs = game.observations();
    assert_eq!(obs[0].len(), OBS_DIM);
    let s = &game.state().stance;
    for (i, o) in obs.iter().enumerate() {
        assert_eq!(o[0], s.pose.position.x);
        assert_eq!(o[5 + 3 * 2 + 1], s.feet[2].y);
        assert_eq!(&o[23..26], &[1.0, 1.0, 1.0]);
        let pr = s.feet[i] - game.goal_feet()[i];
        assert_eq!(o[28], pr.z);
    }
}

#[test]
fn the_baseline_action_layouts_decode_onto_the_same_game() {
    let b = ModelConfig::default().game.bounds;
    assert_eq!(ActionLayout::Masac.len() / LEGS, 10);
    assert_eq!(ActionLayout::SacFree.len(), 35);
    assert_eq!(ActionLayout::SacTripod.len(), 14);
    let err = ActionLayout::SacFree.decode(&[0.0; 34], 0, &b).unwrap_err();
    assert!(matches!(
        err,
        GameError::ActionLength {
            want: 35,
            got: 34,
            ..
        }
    ));
    assert!(ActionLayout::Masac.decode(&[f64::NAN; 60], 0, &b).is_err());
    for swing in 0..2 {
        let a = ActionLayout::SacTripod
            .decode(&[0.5; 14], swing, &b)
            .unwrap();
        let support: Vec<bool> = a.legs.iter().map(|l| l.phase == Phase::Support).collect();
        assert_eq!(support, hexgait_core::tfm::TRIPODS[1 - swing].to_vec());
    }
    let mut v = vec![0.0; 35];
    v[1] = 1.0; // leg 0: support logit larger
    v[30] = 1.0; // body x full forward
    let a = ActionLayout::SacFree.decode(&v, 0, &b).unwrap();
    assert_eq!(a.legs[0].phase, Phase::Support);
    assert_eq!(a.legs[1].phase, Phase::Swing);
    assert_eq!(a.legs[3].body.x, b.body_xy);
}

#[test]
fn astar_free_plans_are_chains_of_feasible_transitions() {
    let (cfg, tfm, terrain) = setup(EnvKind::E1, 300, 7);
    let pairs = evaluation_pairs(&tfm, &terrain, &cfg.game, 4, 3).unwrap();
    let mut planner = Planner::new(
        tfm.clone(),
        &terrain,
        cfg.game.clone(),
        &AstarParams::default(),
    )
    .unwrap();
    let mut found = 0;
    for p in &pairs {
        let r = planner.plan(p);
        if let Some(plan) = r.plan {
            found += 1;
            assert_eq!(plan.steps(), r.steps);
            assert!(r.steps <= cfg.game.max_steps as usize);
            let end = plan.stances.last().unwrap().pose.position.xy();
            assert!((end - p.target).norm() <= cfg.game.target_radius + 1e-12);
            for (k, w) in plan.stances.windows(2).enumerate() {
                let t = Transition {
                    from: w[0],
                    to: w[1],
                    support: plan.phases[k],
                    normals: [Vector3::z(); LEGS],
                };
                assert!(
                    tfm.check(&t).unwrap().feasible,
                    "step {k} of a plan is infeasible"
                );
            }
        }
    }
    assert!(
        found >= 2,
        "A*-Free found only {found} of 4 plans on a dense flat field"
    );
}

/// Plays up to five random steps from a seeded start and, before each, calls `check` with every
/// leg's index, swing reference, the body yaw and the leg's `local_piles()` view.
fn walk_with_local_views(
    cfg: &ModelConfig,
    tfm: &hexgait_core::tfm::Tfm,
    terrain: &Arc<Terrain>,
    seed: u64,
    mut check: impl FnMut(usize, nalgebra::Point3<f64>, f64, &[Vector3<f64>]),
) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let start = sample_start(tfm, terrain, &cfg.game, &mut rng).unwrap();
    let mut game = Game::new(
        tfm.robot().clone(),
        terrain.clone(),
        cfg.game.clone(),
        start,
    )
    .unwrap();
    for _ in 0..5 {
        let pose = game.state().stance.pose;
        for (i, offsets) in game.local_piles().iter().enumerate() {
            check(i, game.swing_base(i, &pose), pose.yaw, offsets);
        }
        let a = random_action(&mut rng, &cfg.game.bounds, 0.7);
        if game.step(&a, tfm).unwrap().done {
            break;
        }
    }
}

#[test]
fn local_piles_are_the_k_nearest_tops_to_each_legs_swing_reference_nearest_first() {
    use hexgait_core::game::ObservationMode;
    let (mut cfg, tfm, terrain) = setup(EnvKind::E3, 150, 1);
    cfg.game.observation = ObservationMode::Local;
    cfg.game.local_piles = 5;
    assert_eq!(cfg.game.local_obs_len(), 15);
    walk_with_local_views(&cfg, &tfm, &terrain, 3, |i, base, _, offsets| {
        assert_eq!(offsets.len(), 5);
        // Brute force: every pile's distance from the reference, sorted.
        let mut all: Vec<f64> = terrain
            .piles()
            .iter()
            .map(|p| (p.top - base).norm())
            .collect();
        all.sort_by(|a, b| a.total_cmp(b));
        for (k, d) in offsets.iter().enumerate() {
            assert!((d.norm() - all[k]).abs() < 1e-12, "leg {i}, pile {k}");
            let top = base + d;
            assert!(terrain.piles().iter().any(|p| (p.top - top).norm() < 1e-12));
        }
    });
    // The paper's mode adds nothing; a count outside 1..=16 is refused.
    assert_eq!(ModelConfig::default().game.local_obs_len(), 0);
    cfg.game.local_piles = 0;
    assert!(cfg.game.validate().is_err());
    assert_eq!(
        ObservationMode::parse("local").unwrap(),
        ObservationMode::Local
    );
    assert!(ObservationMode::parse("both")
        .unwrap_err()
        .contains("paper"));
}

#[test]
fn sector_piles_hold_the_nearest_pile_of_each_direction_sector_in_sector_order() {
    use hexgait_core::game::{sector_of, ObservationMode};
    use std::f64::consts::{FRAC_PI_2, PI, TAU};
    // Sector 0 is ahead of the body, the rest counter-clockwise, in the body frame.
    let v = |x: f64, y: f64| Vector3::new(x, y, 0.3);
    assert_eq!(
        [v(1.0, 0.1), v(0.1, 1.0), v(-1.0, -0.1), v(0.1, -1.0)].map(|d| sector_of(&d, 4, 0.0)),
        [0, 1, 2, 3]
    );
    assert_eq!(sector_of(&v(0.0, 1.0), 4, FRAC_PI_2), 0);
    assert_eq!(sector_of(&v(1.0, -0.01), 3, 0.0), 0);

    let (mut cfg, tfm, terrain) = setup(EnvKind::E3, 150, 1);
    cfg.game.observation = ObservationMode::Sectors;
    cfg.game.local_piles = 6;
    assert_eq!(cfg.game.local_obs_len(), 18);
    assert_eq!(
        ObservationMode::parse("sectors").unwrap(),
        ObservationMode::Sectors
    );
    let k = cfg.game.local_piles;
    let width = TAU / k as f64;
    let mut markers = 0;
    walk_with_local_views(&cfg, &tfm, &terrain, 4, |i, base, yaw, offsets| {
        assert_eq!(offsets.len(), k);
        // Brute force: the 4k piles nearest in 3-D, then the first of them in each sector,
        // the sector found from the angle against the body's forward axis.
        let mut all: Vec<_> = terrain.piles().iter().map(|p| p.top - base).collect();
        all.sort_by(|a, b| a.norm().total_cmp(&b.norm()));
        all.truncate(4 * k);
        let reach = all.iter().map(|d| d.xy().norm()).fold(0.0, f64::max);
        for (j, got) in offsets.iter().enumerate() {
            let in_sector = |d: &&Vector3<f64>| {
                let off = (d.y.atan2(d.x) - yaw - j as f64 * width + PI).rem_euclid(TAU) - PI;
                off.abs() < width / 2.0
            };
            match all.iter().find(in_sector) {
                Some(want) => assert!((got - want).norm() < 1e-12, "leg {i}, sector {j}"),
                None => {
                    markers += 1;
                    let a = yaw + j as f64 * width;
                    let want = Vector3::new(reach * a.cos(), reach * a.sin(), 0.0);
                    assert!((got - want).norm() < 1e-12, "leg {i}, empty sector {j}");
                }
            }
        }
    });
    // Six sectors of 24 piles on these sparse stairs: the empty-sector marker was checked too.
    assert!(
        markers > 0,
        "no empty sector met; the marker went unchecked"
    );
}

#[test]
fn a_curriculum_ring_keeps_the_start_target_distance_in_it_and_the_target_on_the_field() {
    let (cfg, tfm, terrain) = setup(EnvKind::E3, 150, 1);
    let p = &cfg.game;
    let (lo, hi) = (0.2, 0.27);
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let mut got = 0;
    for _ in 0..400 {
        let Some(s) = candidate_start_within(tfm.robot(), &terrain, p, Some((lo, hi)), &mut rng)
        else {
            continue;
        };
        got += 1;
        // The body is placed on the piles near the drawn start, so measure from the draw's
        // centre as the game does: the distance the episode starts with.
        let d = s.distance();
        assert!(
            d >= lo - 0.05 && d <= hi + 0.05,
            "distance {d} outside the ring"
        );
        for v in [s.target.x, s.target.y] {
            assert!(v >= p.field_margin - 1e-12 && v <= terrain.size() - p.field_margin + 1e-12);
        }
    }
    assert!(got > 100, "only {got} of 400 draws found a stance");
}

#[test]
fn a_ring_from_min_distance_to_the_diagonal_draws_pairs_as_appendix_d_does() {
    let (cfg, tfm, terrain) = setup(EnvKind::E1, 300, 1);
    let p = &cfg.game;
    let diagonal = (terrain.size() - 2.0 * p.field_margin) * std::f64::consts::SQRT_2;
    let distances = |ring: Option<(f64, f64)>, seed: u64| {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut d: Vec<f64> = (0..3000)
            .filter_map(|_| candidate_start_within(tfm.robot(), &terrain, p, ring, &mut rng))
            .map(|s| s.distance())
            .collect();
        d.sort_by(f64::total_cmp);
        d
    };
    let plain = distances(None, 11);
    let ring = distances(Some((p.min_distance, diagonal)), 12);
    assert!(plain.len() > 500 && ring.len() > 500);
    for q in [0.1, 0.25, 0.5, 0.75, 0.9] {
        let a = plain[(q * plain.len() as f64) as usize];
        let b = ring[(q * ring.len() as f64) as usize];
        assert!(
            (a - b).abs() < 0.03,
            "quantile {q}: appendix D {a:.3} m, ring {b:.3} m"
        );
    }
    // And the plain draw is the ring-less one, draw for draw.
    let mut r1 = ChaCha8Rng::seed_from_u64(3);
    let mut r2 = ChaCha8Rng::seed_from_u64(3);
    for _ in 0..50 {
        let a = hexgait_core::game::candidate_start(tfm.robot(), &terrain, p, &mut r1);
        let b = candidate_start_within(tfm.robot(), &terrain, p, None, &mut r2);
        assert_eq!(a.map(|s| s.target), b.map(|s| s.target));
    }
}
