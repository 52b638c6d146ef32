//! Behaviour and invariants of the transition feasibility model.

mod common;

use common::{nominal_stance, tfm, transition};
use hexgait_core::robot::{LegId, LEGS};
use hexgait_core::tfm::{
    phase_check, Check, DynamicOutcome, GaitMode, Transition, Verdict, ADJACENT_TRIPLES, TRIPODS,
};
use hexgait_core::TfmError;
use nalgebra::{Point3, Vector3};
use proptest::prelude::*;

const TRIPOD_A: [bool; LEGS] = TRIPODS[0];

#[test]
fn a_nominal_stance_on_flat_ground_is_feasible_standing_and_walking() {
    let sut = tfm(GaitMode::Free);
    let s = nominal_stance(&sut, 0.6, 0.6);
    let stand = transition(s, [true; LEGS], Vector3::zeros(), Vector3::zeros());
    let v = sut.check(&stand).unwrap();
    assert!(v.feasible, "{v:?}");
    assert!(v.margins.dynamic.unwrap() > 0.0);
    let step = transition(
        s,
        TRIPOD_A,
        Vector3::new(0.02, 0.0, 0.0),
        Vector3::new(0.04, 0.0, 0.0),
    );
    let v = sut.check(&step).unwrap();
    assert!(v.feasible, "{v:?}");
    // The fixed-gait model accepts the tripod step too.
    assert!(tfm(GaitMode::Tripod).check(&step).unwrap().feasible);
}

#[test]
fn a_nominal_stance_on_a_dense_flat_field_is_feasible() {
    use hexgait_core::game::stance_at;
    use hexgait_core::terrain::{EnvKind, Terrain, TerrainParams};
    let sut = tfm(GaitMode::Free);
    let params = TerrainParams {
        min_spacing: 0.02,
        ..TerrainParams::default()
    };
    let field = Terrain::generate(EnvKind::E1, 1500, 4, &params).unwrap();
    let mut feasible = 0;
    for k in 0..20 {
        let xy = nalgebra::Point2::new(0.35 + 0.025 * k as f64, 0.6);
        let s = stance_at(sut.robot(), &field, xy, 0.0, 4, 0.005)
            .expect("a dense field always has a stance");
        let v = sut
            .check(&transition(
                s,
                [true; LEGS],
                Vector3::zeros(),
                Vector3::zeros(),
            ))
            .unwrap();
        feasible += usize::from(v.feasible);
    }
    assert_eq!(feasible, 20);
}

#[test]
fn the_fixed_gait_rejects_every_non_tripod_pattern() {
    for bits in 0u8..64 {
        let support: [bool; LEGS] = std::array::from_fn(|i| bits & (1 << i) != 0);
        let (ok, _, _) = phase_check(GaitMode::Tripod, &support);
        assert_eq!(ok, TRIPODS.contains(&support), "{support:?}");
    }
}

#[test]
fn a_foot_outside_its_polyhedron_is_rejected_by_kinematics_with_its_leg() {
    let sut = tfm(GaitMode::Free);
    let s = nominal_stance(&sut, 0.6, 0.6);
    for leg in LegId::ALL {
        // Leg `leg` swings 25 cm straight out: far outside its workspace at the end.
        let mut support = [true; LEGS];
        support[leg.index()] = false;
        let mut t = transition(s, support, Vector3::zeros(), Vector3::zeros());
        let out = (t.to.feet[leg.index()] - t.to.pose.position)
            .xy()
            .normalize()
            * 0.25;
        t.to.feet[leg.index()] += Vector3::new(out.x, out.y, 0.0);
        let v = sut.check(&t).unwrap();
        assert_eq!(v.failed, Some(Check::Kinematics), "{v:?}");
        assert_eq!(v.leg, Some(leg));
        assert!(v.margin < 0.0);
    }
}

#[test]
fn moving_the_body_far_outside_the_support_polygon_is_rejected_by_dynamics() {
    let sut = tfm(GaitMode::Free);
    let s = nominal_stance(&sut, 0.6, 0.6);
    for shift in [
        Vector3::new(0.5, 0.0, 0.0),
        Vector3::new(0.0, -0.6, 0.0),
        Vector3::new(-0.4, 0.4, 0.0),
    ] {
        let t = transition(s, [true; LEGS], shift, Vector3::zeros());
        match sut.dynamics(&t).unwrap() {
            DynamicOutcome::Margin(m) => assert!(
                m < sut.params().min_dynamic_margin,
                "margin {m} for {shift:?}"
            ),
            DynamicOutcome::Infeasible => {}
            other => panic!("{other:?}"),
        }
        // And the full check says it failed (kinematics or dynamics), never feasible.
        assert!(!sut.check(&t).unwrap().feasible);
    }
    // The same tripod with the body kept inside its triangle is fine.
    let t = transition(s, TRIPOD_A, Vector3::new(0.0, 0.0, 0.0), Vector3::zeros());
    assert!(matches!(sut.dynamics(&t).unwrap(), DynamicOutcome::Margin(m) if m > 0.0));
}

#[test]
fn non_finite_input_is_an_error() {
    let sut = tfm(GaitMode::Free);
    let s = nominal_stance(&sut, 0.6, 0.6);
    let mut t = transition(s, [true; LEGS], Vector3::zeros(), Vector3::zeros());
    t.to.pose.position.x = f64::NAN;
    assert!(matches!(sut.check(&t), Err(TfmError::NonFinite { .. })));
    let mut t = transition(s, [true; LEGS], Vector3::zeros(), Vector3::zeros());
    t.from.feet[2].z = f64::INFINITY;
    t.to.feet[2].z = f64::INFINITY;
    assert!(sut.check(&t).is_err());
    let mut t = transition(s, [true; LEGS], Vector3::zeros(), Vector3::zeros());
    t.normals[0] = Vector3::zeros();
    assert!(matches!(
        sut.check(&t),
        Err(TfmError::ZeroNormal { leg: 0 })
    ));
    let mut t = transition(s, [true; LEGS], Vector3::zeros(), Vector3::zeros());
    t.to.feet[3].x += 0.01;
    assert!(matches!(
        sut.check(&t),
        Err(TfmError::SupportFootMoved { leg: 3, .. })
    ));
}

#[test]
fn the_batch_interface_answers_each_transition_in_order() {
    let sut = tfm(GaitMode::Free);
    let s = nominal_stance(&sut, 0.6, 0.6);
    let mut bad = transition(s, [true; LEGS], Vector3::zeros(), Vector3::zeros());
    bad.to.pose.roll = f64::NAN;
    let batch = vec![
        transition(s, [true; LEGS], Vector3::zeros(), Vector3::zeros()),
        transition(s, [false; LEGS], Vector3::zeros(), Vector3::zeros()),
        bad,
        transition(
            s,
            TRIPOD_A,
            Vector3::new(0.01, 0.0, 0.0),
            Vector3::new(0.03, 0.0, 0.0),
        ),
    ];
    let out = sut.check_batch(&batch);
    assert_eq!(out.len(), 4);
    for (t, r) in batch.iter().zip(&out) {
        assert_eq!(&sut.check(t), r);
    }
    assert_eq!(out[1].as_ref().unwrap().failed, Some(Check::Phase));
    assert!(out[2].is_err());
}

fn mirror(t: &Transition) -> Transition {
    let m = |p: Point3<f64>| Point3::new(p.x, -p.y, p.z);
    let mut out = *t;
    for (dst, src) in [(&mut out.from, &t.from), (&mut out.to, &t.to)] {
        dst.pose.position = m(src.pose.position);
        dst.pose.roll = -src.pose.roll;
        dst.pose.yaw = -src.pose.yaw;
        for leg in LegId::ALL {
            dst.feet[leg.mirrored().index()] = m(src.feet[leg.index()]);
        }
    }
    for leg in LegId::ALL {
        out.support[leg.mirrored().index()] = t.support[leg.index()];
        let n = t.normals[leg.index()];
        out.normals[leg.mirrored().index()] = Vector3::new(n.x, -n.y, n.z);
    }
    out
}

fn same_verdict(a: &Verdict, b: &Verdict, leg_map: impl Fn(LegId) -> LegId) {
    assert_eq!(a.feasible, b.feasible, "{a:?} vs {b:?}");
    assert_eq!(a.failed, b.failed, "{a:?} vs {b:?}");
    if a.failed == Some(Check::Kinematics) {
        assert_eq!(a.leg.map(&leg_map), b.leg, "{a:?} vs {b:?}");
    }
    assert!((a.margins.phase - b.margins.phase).abs() < 1e-12);
    if let (Some(x), Some(y)) = (a.margins.kinematic, b.margins.kinematic) {
        assert!((x - y).abs() < 1e-9, "{x} vs {y}");
    }
    if let (Some(x), Some(y)) = (a.margins.dynamic, b.margins.dynamic) {
        assert!((x - y).abs() < 1e-4 * (1.0 + x.abs()), "{x} vs {y}");
    }
}

fn arb_transition() -> impl Strategy<Value = Transition> {
    (
        prop::array::uniform6(any::<bool>()),
        prop::array::uniform3(-0.04..0.04f64),
        prop::array::uniform3(-0.06..0.06f64),
        prop::array::uniform2(-0.08..0.08f64),
        prop::array::uniform6(prop::array::uniform2(-0.02..0.02f64)),
    )
        .prop_map(|(support, body, swing, tilt, jitter)| {
            let sut = tfm(GaitMode::Free);
            let mut s = nominal_stance(&sut, 0.6, 0.6);
            for i in 0..LEGS {
                s.feet[i].x += jitter[i][0];
                s.feet[i].y += jitter[i][1];
            }
            let mut t = transition(s, support, Vector3::from(body), Vector3::from(swing));
            t.to.pose.roll = tilt[0];
            t.to.pose.pitch = tilt[1];
            t
        })
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 96, .. ProptestConfig::default() })]

    #[test]
    fn any_pattern_with_fewer_than_three_supports_or_three_adjacent_swings_fails_the_phase_check(t in arb_transition()) {
        let sut = tfm(GaitMode::Free);
        let n_c = t.support.iter().filter(|s| **s).count();
        let adjacent_swing = ADJACENT_TRIPLES.iter().any(|tr| tr.iter().all(|&i| !t.support[i]));
        let v = sut.check(&t).unwrap();
        if n_c < 3 || adjacent_swing {
            prop_assert_eq!(v.failed, Some(Check::Phase));
            prop_assert!(!v.feasible);
            prop_assert!(v.margin < 0.0);
        } else {
            prop_assert_ne!(v.failed, Some(Check::Phase));
        }
    }

    #[test]
    fn the_verdict_is_unchanged_by_translating_the_scene(t in arb_transition(), dx in -5.0..5.0f64, dy in -5.0..5.0f64) {
        let sut = tfm(GaitMode::Free);
        let mut moved = t;
        let d = Vector3::new(dx, dy, 0.0);
        for s in [&mut moved.from, &mut moved.to] {
            s.pose.position += d;
            for f in s.feet.iter_mut() {
                *f += d;
            }
        }
        same_verdict(&sut.check(&t).unwrap(), &sut.check(&moved).unwrap(), |l| l);
    }

    #[test]
    fn the_verdict_is_unchanged_by_mirroring_left_and_right(t in arb_transition()) {
        let sut = tfm(GaitMode::Free);
        same_verdict(&sut.check(&t).unwrap(), &sut.check(&mirror(&t)).unwrap(), LegId::mirrored);
    }

    #[test]
    fn the_verdict_is_deterministic(t in arb_transition()) {
        let sut = tfm(GaitMode::Free);
        let a = sut.check(&t).unwrap();
        let b = sut.check(&t).unwrap();
        prop_assert_eq!(a.margin.to_bits(), b.margin.to_bits());
        prop_assert_eq!(a, b);
    }

    #[test]
    fn any_finite_input_gets_an_answer_without_panicking(
        raw in prop::collection::vec(-1.0e6..1.0e6f64, 3 * 2 * 7 + 4),
        support in prop::array::uniform6(any::<bool>()),
    ) {
        let sut = tfm(GaitMode::Free);
        let mut t = transition(nominal_stance(&sut, 0.0, 0.0), support, Vector3::zeros(), Vector3::zeros());
        let mut k = 0;
        let mut next = || { k += 1; raw[k - 1] };
        t.from.pose.position = Point3::new(next(), next(), next());
        t.to.pose.position = Point3::new(next(), next(), next());
        t.from.pose.roll = next();
        t.to.pose.pitch = next();
        for i in 0..LEGS {
            t.from.feet[i] = Point3::new(next(), next(), next());
            t.to.feet[i] = if support[i] { t.from.feet[i] } else { Point3::new(next(), next(), next()) };
        }
        // Either an answer or a clean error; never a panic.
        let _ = sut.check(&t);
        let _ = sut.dynamics(&t);
    }
}

/// The default model with `intervals` collocation intervals.
fn tfm_with_intervals(intervals: usize) -> hexgait_core::tfm::Tfm {
    let mut c = hexgait_core::ModelConfig::default();
    c.tfm.intervals = intervals;
    c.build_tfm(GaitMode::Free).unwrap()
}

/// The tripod-A stance with the body shifted `offset` [m] outward (positive) or inward (negative)
/// across the nearest edge of its support triangle, and the unit outward normal of that edge.
fn body_across_the_nearest_edge(
    sut: &hexgait_core::tfm::Tfm,
    offset: f64,
) -> (hexgait_core::tfm::Stance, Vector3<f64>) {
    let mut s = nominal_stance(sut, 0.6, 0.6);
    let feet: Vec<_> = (0..LEGS)
        .filter(|&i| TRIPOD_A[i])
        .map(|i| s.feet[i].xy())
        .collect();
    let c = s.pose.position.xy();
    let mut best = (f64::INFINITY, Vector3::zeros());
    for e in 0..3 {
        let (p, q) = (feet[e], feet[(e + 1) % 3]);
        let d = (q - p).normalize();
        let mut nrm = nalgebra::Vector2::new(d.y, -d.x);
        if nrm.dot(&(c - p)) > 0.0 {
            nrm = -nrm;
        }
        let dist = -nrm.dot(&(c - p));
        if dist < best.0 {
            best = (dist, Vector3::new(nrm.x, nrm.y, 0.0));
        }
    }
    s.pose.position += best.1 * (best.0 + offset);
    (s, best.1)
}

fn dynamically_feasible(sut: &hexgait_core::tfm::Tfm, t: &Transition) -> bool {
    match sut.dynamics(t).unwrap() {
        DynamicOutcome::Margin(m) => m >= sut.params().min_dynamic_margin,
        DynamicOutcome::Infeasible => false,
        other => panic!("inconclusive: {other:?}"),
    }
}

#[test]
fn a_body_at_rest_just_outside_its_support_polygon_is_rejected_at_every_interval_count() {
    for intervals in 1..=8 {
        let sut = tfm_with_intervals(intervals);
        for outside in [0.003, 0.006, 0.012] {
            let (s, _) = body_across_the_nearest_edge(&sut, outside);
            // At rest the whole transition: the body stays where it is.
            let rest = transition(s, TRIPOD_A, Vector3::zeros(), Vector3::zeros());
            assert!(
                !dynamically_feasible(&sut, &rest),
                "K={intervals}: at rest {outside} m outside was accepted"
            );
            // Starting outside and moving back to the middle of the triangle: the start is at rest.
            let (inside, _) = body_across_the_nearest_edge(&sut, -0.04);
            let back = transition(
                s,
                TRIPOD_A,
                inside.pose.position - s.pose.position,
                Vector3::zeros(),
            );
            assert!(
                !dynamically_feasible(&sut, &back),
                "K={intervals}: a start {outside} m outside was accepted"
            );
            // Ending outside, from the middle.
            let out = transition(
                inside,
                TRIPOD_A,
                s.pose.position - inside.pose.position,
                Vector3::zeros(),
            );
            assert!(
                !dynamically_feasible(&sut, &out),
                "K={intervals}: an end {outside} m outside was accepted"
            );
        }
        // 10 mm inside, at rest, is balanced.
        let (s, _) = body_across_the_nearest_edge(&sut, -0.010);
        let rest = transition(s, TRIPOD_A, Vector3::zeros(), Vector3::zeros());
        assert!(
            dynamically_feasible(&sut, &rest),
            "K={intervals}: at rest 10 mm inside was rejected"
        );
    }
}

#[test]
fn a_negative_minimum_dynamic_margin_is_refused_by_validation() {
    let mut c = hexgait_core::ModelConfig::default();
    c.tfm.min_dynamic_margin = -0.01;
    let err = c.build_tfm(GaitMode::Free).unwrap_err();
    assert!(err.to_string().contains("tfm.min_dynamic_margin"), "{err}");
}

/// The default model (a reused Clarabel solver, `tfm.reuse_solver`, and the closed-form accept,
/// `tfm.closed_form_accept`) gives the verdicts of the model before them (a fresh solver per
/// check, Clarabel for every transition that reaches the dynamics), on 100 000 transitions as the
/// game produces them under a random policy: three kinds of field, several seeds, both gaits.
/// The game goes on with the old model's verdict, so every model sees the same transitions.
/// Margins: the reused solver's within Clarabel's tolerance of the fresh one's; the closed form's
/// a lower bound of Clarabel's optimum that clears the threshold.
#[test]
fn the_default_model_gives_the_verdicts_of_a_fresh_solver_for_every_check_on_100000_sampled_transitions(
) {
    use hexgait_core::game::{random_action, sample_start, Game};
    use hexgait_core::terrain::{EnvKind, Terrain};
    use hexgait_core::ModelConfig;
    use rand::SeedableRng;
    use std::sync::Arc;

    const PER_RUN: usize = 12_500;
    let runs: Vec<(EnvKind, u64, GaitMode)> = vec![
        (EnvKind::E1, 11, GaitMode::Free),
        (EnvKind::E2, 12, GaitMode::Free),
        (EnvKind::E3, 1, GaitMode::Free),
        (EnvKind::E3, 13, GaitMode::Free),
        (EnvKind::E3, 30_001, GaitMode::Free),
        (EnvKind::E2, 14, GaitMode::Free),
        (EnvKind::E1, 15, GaitMode::Tripod),
        (EnvKind::E3, 16, GaitMode::Tripod),
    ];
    #[derive(Default)]
    struct Seen {
        dynamics: usize,
        closed_form: usize,
        worst_reused: f64,
    }
    let compare = |&(kind, seed, mode): &(EnvKind, u64, GaitMode)| {
        let mut cfg = ModelConfig::default();
        let default = cfg.build_tfm(mode).unwrap();
        cfg.tfm.closed_form_accept = false;
        let reused = cfg.build_tfm(mode).unwrap();
        cfg.tfm.reuse_solver = false;
        let old = cfg.build_tfm(mode).unwrap();
        let s_min = cfg.tfm.min_dynamic_margin;
        let terrain = Arc::new(Terrain::generate(kind, 150, seed, &cfg.terrain).unwrap());
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let start = sample_start(&old, &terrain, &cfg.game, &mut rng).unwrap();
        let mut game = Game::new(
            old.robot().clone(),
            terrain.clone(),
            cfg.game.clone(),
            start,
        )
        .unwrap();
        let mut seen = Seen::default();
        for n in 0..PER_RUN {
            if game.finished().0 {
                game.reset_to(sample_start(&old, &terrain, &cfg.game, &mut rng).unwrap());
            }
            let mut action = random_action(&mut rng, &cfg.game.bounds, 0.7);
            if mode == GaitMode::Tripod {
                let tripod = TRIPODS[1 - game.next_swing_tripod() % 2];
                for (leg, support) in action.legs.iter_mut().zip(tripod) {
                    leg.phase = hexgait_core::game::Phase::from_support(support);
                }
            }
            let p = game.propose(&action).unwrap();
            let a = old.check(&p.transition).unwrap();
            let what = format!("{kind} seed {seed} {mode:?}, transition {n}");
            let b = reused.check(&p.transition).unwrap();
            let c = default.check(&p.transition).unwrap();
            for b in [&b, &c] {
                assert_eq!(
                    (a.feasible, a.failed, a.leg, a.stage),
                    (b.feasible, b.failed, b.leg, b.stage),
                    "{what}: {a:?} against {b:?}"
                );
                assert_eq!(a.margins.phase, b.margins.phase, "{what}");
                assert_eq!(a.margins.kinematic, b.margins.kinematic, "{what}");
                assert_eq!(
                    a.margins.dynamic.is_some(),
                    b.margins.dynamic.is_some(),
                    "{what}"
                );
            }
            assert_eq!(a.solver_status, b.solver_status, "{what}");
            if let (Some(x), Some(y)) = (a.margins.dynamic, b.margins.dynamic) {
                seen.dynamics += 1;
                seen.worst_reused = seen.worst_reused.max((x - y).abs());
                // Clarabel's own tolerance on the margin is 1e-4 (its gap).
                assert!((x - y).abs() <= 1e-4, "{what}: margin {x} against {y}");
            }
            if let (Some(x), Some(z)) = (a.margins.dynamic, c.margins.dynamic) {
                if (x - z).abs() > 1e-4 {
                    // Settled by the closed form: a lower bound that clears the threshold.
                    seen.closed_form += 1;
                    assert!(z < x && z >= s_min && c.feasible, "{what}: {z} against {x}");
                }
            }
            game.apply(&p, &a);
        }
        seen
    };
    let results: Vec<Seen> = std::thread::scope(|s| {
        let (first, second) = runs.split_at(runs.len() / 2);
        let h = s.spawn(|| first.iter().map(compare).collect::<Vec<_>>());
        let mut r: Vec<_> = second.iter().map(compare).collect();
        let mut all = h.join().unwrap();
        all.append(&mut r);
        all
    });
    let dynamics: usize = results.iter().map(|r| r.dynamics).sum();
    let closed: usize = results.iter().map(|r| r.closed_form).sum();
    let worst = results.iter().map(|r| r.worst_reused).fold(0.0, f64::max);
    eprintln!(
        "{} transitions, {dynamics} decided by the dynamics, {closed} of them visibly by the closed form; \
         largest margin difference of the reused solver {worst:.2e} N",
        PER_RUN * runs.len()
    );
    // Enough of them reach the dynamics, and the closed form, for the comparison to mean
    // something.
    assert!(dynamics > 10_000, "only {dynamics} reached the dynamics");
    assert!(
        closed > 1_000,
        "only {closed} were settled by the closed form"
    );
}
