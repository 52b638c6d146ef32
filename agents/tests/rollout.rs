//! The rollout against its feasibility oracle: failures are errors, resets go through the oracle,
//! several environments can be in flight at once, and candidate steps play the first feasible.

mod common;

use hexgait_agents::policy::Draw;
use hexgait_agents::rollout::{
    evaluate, Acting, Curriculum, EvalPolicy, ThreadedTfm, VecEnv, MAX_CANDIDATES,
};
use hexgait_agents::Method;
use hexgait_core::game::{Answers, EpisodeStart, FeasibilityOracle, Ticket};
use hexgait_core::metrics::evaluation_pairs;
use hexgait_core::tfm::{GaitMode, Transition};
use hexgait_core::{ModelConfig, OracleError};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// The in-process pool, keeping every batch it was sent and the verdicts it gave back, and
/// failing every batch once `fail` is set.
struct Recording {
    inner: ThreadedTfm,
    sent: Vec<Vec<Transition>>,
    feasible: Vec<Vec<bool>>,
    fail: bool,
}

impl FeasibilityOracle for Recording {
    fn submit(
        &mut self,
        mode: GaitMode,
        transitions: Vec<Transition>,
    ) -> Result<Ticket, OracleError> {
        self.sent.push(transitions.clone());
        if self.fail {
            return Err(OracleError::Transport("the link is down".into()));
        }
        self.inner.submit(mode, transitions)
    }

    fn poll(&mut self, ticket: Ticket, wait: bool) -> Result<Option<Answers>, OracleError> {
        let got = self.inner.poll(ticket, wait)?;
        if let Some(a) = &got {
            self.feasible.push(
                a.iter()
                    .map(|v| v.as_ref().is_ok_and(|v| v.feasible))
                    .collect(),
            );
        }
        Ok(got)
    }
}

/// A [`Recording`] over Hybrid-MASAC's TFM on `threads` threads.
fn recording(threads: usize) -> Recording {
    let tfm = ModelConfig::default()
        .build_tfm(Method::HybridMasac.gait())
        .unwrap();
    Recording {
        inner: ThreadedTfm::new(tfm, threads),
        sent: Vec::new(),
        feasible: Vec::new(),
        fail: false,
    }
}

fn env(seed: u64) -> VecEnv {
    VecEnv::training(
        Method::HybridMasac,
        &ModelConfig::default(),
        vec![common::field()],
        4,
        seed,
        None,
        0,
    )
    .unwrap()
}

#[test]
fn new_games_are_started_through_the_oracle_not_in_the_callers_thread() {
    let mut sut = env(3);
    let mut oracle = recording(1);
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    // Nothing is playing before the oracle has accepted the starts: the first batch holds only
    // the four standing checks, and no transition comes out of it.
    let first = sut.step(Acting::Random(&mut rng), &mut oracle).unwrap();
    assert!(first.is_empty());
    assert_eq!(
        oracle.sent.iter().map(Vec::len).collect::<Vec<_>>(),
        vec![4]
    );
    // Within a few batches the games are playing and stepping.
    let mut stepped = 0;
    for _ in 0..10 {
        stepped += sut
            .step(Acting::Random(&mut rng), &mut oracle)
            .unwrap()
            .len();
    }
    assert!(stepped >= 4, "games must start playing: {stepped} steps");
}

#[test]
fn an_oracle_failure_is_an_error_and_no_game_moves() {
    let mut sut = env(4);
    let mut oracle = recording(1);
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    for _ in 0..5 {
        sut.step(Acting::Random(&mut rng), &mut oracle).unwrap();
    }
    let before: Vec<_> = sut.games().iter().map(|g| *g.state()).collect();
    oracle.fail = true;
    let err = sut.step(Acting::Random(&mut rng), &mut oracle).unwrap_err();
    assert!(err.to_string().contains("the link is down"), "{err}");
    let after: Vec<_> = sut.games().iter().map(|g| *g.state()).collect();
    assert_eq!(before, after, "a failed batch must not move any game");
    // The oracle back, the environment goes on.
    oracle.fail = false;
    sut.step(Acting::Random(&mut rng), &mut oracle).unwrap();
}

#[test]
fn two_environments_in_flight_give_what_stepping_them_in_turn_gives() {
    let tfm = ModelConfig::default()
        .build_tfm(Method::HybridMasac.gait())
        .unwrap();
    tch::manual_seed(0);
    let learner = hexgait_agents::sac::Learner::new(
        Method::HybridMasac.net_shape(&hexgait_core::game::GameParams::default()),
        common::tiny_agent().sac,
        tch::Device::Cpu,
    )
    .unwrap();
    let play = |interleave: bool| {
        let mut oracle = ThreadedTfm::new(tfm.clone(), 2);
        let (mut a, mut b) = (env(5), env(6));
        let (mut ra, mut rb) = (ChaCha8Rng::seed_from_u64(7), ChaCha8Rng::seed_from_u64(8));
        let mut out = Vec::new();
        for _ in 0..12 {
            if interleave {
                a.submit(
                    Acting::Policy(learner.policy(), Draw::Sample(&mut ra)),
                    &mut oracle,
                )
                .unwrap();
                b.submit(
                    Acting::Policy(learner.policy(), Draw::Sample(&mut rb)),
                    &mut oracle,
                )
                .unwrap();
                assert!(a.in_flight() && b.in_flight());
                let sb = b.poll(&mut oracle, true).unwrap().unwrap();
                let sa = a.poll(&mut oracle, true).unwrap().unwrap();
                out.push((sa.len(), sb.len()));
                out.extend(
                    sa.iter()
                        .chain(&sb)
                        .map(|s| (s.game, usize::from(s.feasible))),
                );
            } else {
                let sa = a
                    .step(
                        Acting::Policy(learner.policy(), Draw::Sample(&mut ra)),
                        &mut oracle,
                    )
                    .unwrap();
                let sb = b
                    .step(
                        Acting::Policy(learner.policy(), Draw::Sample(&mut rb)),
                        &mut oracle,
                    )
                    .unwrap();
                out.push((sa.len(), sb.len()));
                out.extend(
                    sa.iter()
                        .chain(&sb)
                        .map(|s| (s.game, usize::from(s.feasible))),
                );
            }
        }
        let states: Vec<_> = a
            .games()
            .iter()
            .chain(b.games())
            .map(|g| *g.state())
            .collect();
        (out, states)
    };
    let (seq, seq_states) = play(false);
    let (par, par_states) = play(true);
    assert!(seq.iter().skip(2).any(|&(x, _)| x > 0));
    assert_eq!(seq, par);
    assert_eq!(seq_states, par_states);
}

#[test]
fn polling_with_nothing_in_flight_returns_no_steps() {
    let mut sut = env(9);
    let mut oracle = recording(1);
    assert!(sut.poll(&mut oracle, false).unwrap().unwrap().is_empty());
    assert!(oracle.sent.is_empty());
}

fn distances(env: &VecEnv) -> Vec<f64> {
    env.games().iter().map(|g| g.start().distance()).collect()
}

#[test]
fn a_curriculum_starts_training_pairs_close_and_ends_in_appendix_d_pairs() {
    let model = ModelConfig::default();
    let ring = Curriculum {
        episodes: 1000,
        min_distance: 0.2,
        max_distance: 0.25,
    };
    let make = |curriculum, before| {
        VecEnv::training(
            Method::HybridMasac,
            &model,
            vec![common::field()],
            6,
            9,
            curriculum,
            before,
        )
        .unwrap()
    };
    // The first episodes: the ring is still about [0.2, 0.25] m.
    for d in distances(&make(Some(ring), 0)) {
        assert!(
            (0.19..=0.27).contains(&d),
            "distance {d} m at the curriculum's start"
        );
    }
    // Past its episodes, the draw is appendix D's, draw for draw.
    let over = distances(&make(Some(ring), 1000));
    assert_eq!(over, distances(&make(None, 0)));
    assert!(over.iter().all(|&d| d > model.game.min_distance - 0.01));
    assert!(over.iter().any(|&d| d > 0.3), "appendix D pairs: {over:?}");
}

#[test]
fn a_curriculum_ring_widens_to_appendix_d_bounds() {
    let game = ModelConfig::default().game;
    let c = Curriculum {
        episodes: 100,
        min_distance: 0.2,
        max_distance: 0.35,
    };
    let size = 2.0;
    let diagonal = (size - 2.0 * game.field_margin) * std::f64::consts::SQRT_2;
    let (lo0, hi0) = c.ring(0, &game, size).unwrap();
    assert_eq!((lo0, hi0), (0.2, 0.35));
    let (lo, hi) = c.ring(50, &game, size).unwrap();
    assert!((lo - (0.2 + game.min_distance) / 2.0).abs() < 1e-12);
    assert!((hi - (0.35 + diagonal) / 2.0).abs() < 1e-12);
    assert_eq!(c.ring(100, &game, size), None);
    // Never inside the target circle.
    let tight = Curriculum {
        min_distance: 0.0,
        ..c
    };
    assert!(tight.ring(0, &game, size).unwrap().0 > game.target_radius);
}

/// Each game's one-step transitions, split into episodes (with whether each ended at the target).
type Episodes = Vec<Vec<(Vec<hexgait_agents::buffer::Experience>, bool)>>;

#[test]
fn n_step_returns_fold_each_games_own_steps_and_flush_only_at_the_target() {
    let mut model = ModelConfig::default();
    model.game.max_steps = 12;
    // Pairs 1-2 cm outside the target circle, so some random episodes end there.
    let near = Curriculum {
        episodes: 1_000_000,
        min_distance: 0.16,
        max_distance: 0.17,
    };
    let (n, gamma) = (3, 0.5f32);
    let play = |steps: usize| {
        let mut sut = VecEnv::training(
            Method::HybridMasac,
            &model,
            vec![common::field()],
            4,
            11,
            Some(near),
            0,
        )
        .unwrap()
        .with_returns(steps, f64::from(gamma))
        .unwrap();
        let mut oracle = ThreadedTfm::new(model.build_tfm(Method::HybridMasac.gait()).unwrap(), 2);
        let mut rng = ChaCha8Rng::seed_from_u64(12);
        let mut out = Vec::new();
        for _ in 0..120 {
            out.extend(sut.step(Acting::Random(&mut rng), &mut oracle).unwrap());
        }
        out
    };
    let one = play(1);
    let folded = play(n);
    // The one-step run, by game and episode.
    let mut episodes: Episodes = vec![vec![(Vec::new(), false)]; 4];
    for s in &one {
        assert_eq!(
            s.experiences.len(),
            1,
            "one-step returns give each step's own"
        );
        let current = episodes[s.game].last_mut().unwrap();
        current.0.push(s.experiences[0].clone());
        if let Some(r) = s.finished {
            current.1 = r.success;
            episodes[s.game].push((Vec::new(), false));
        }
    }
    let successes = episodes.iter().flatten().filter(|e| e.1).count();
    let cuts = one.iter().filter(|s| s.finished.is_some()).count() - successes;
    assert!(
        successes > 0 && cuts > 0,
        "{successes} at the target, {cuts} cut"
    );
    for (g, eps) in episodes.iter().enumerate() {
        let mut want = Vec::new();
        for (steps, at_target) in eps {
            for t in 0..steps.len() {
                let end = (t + n).min(steps.len());
                if end - t < n && !at_target {
                    continue;
                }
                let mut reward = vec![0.0f32; steps[t].reward.len()];
                let mut d = 1.0f32;
                for e in &steps[t..end] {
                    for (r, x) in reward.iter_mut().zip(&e.reward) {
                        *r += d * x;
                    }
                    d *= gamma;
                }
                want.push((
                    steps[t].obs.clone(),
                    steps[t].action.clone(),
                    reward,
                    steps[end - 1].next_obs.clone(),
                    steps[end - 1].terminal,
                ));
            }
        }
        let got: Vec<_> = folded
            .iter()
            .filter(|s| s.game == g)
            .flat_map(|s| s.experiences.iter())
            .map(|e| {
                (
                    e.obs.clone(),
                    e.action.clone(),
                    e.reward.clone(),
                    e.next_obs.clone(),
                    e.terminal,
                )
            })
            .collect();
        assert_eq!(got, want, "game {g}");
    }
}

/// Four evaluation games on the default field, each played once.
fn fixed_env(candidates: usize) -> VecEnv {
    let model = ModelConfig::default();
    let tfm = model.build_tfm(GaitMode::Free).unwrap();
    let starts = evaluation_pairs(&tfm, &common::field(), &model.game, 4, 3).unwrap();
    VecEnv::fixed(Method::HybridMasac, &model, common::field(), &starts)
        .unwrap()
        .with_candidates(candidates)
        .unwrap()
}

#[test]
fn with_candidates_each_game_plays_the_first_of_its_draws_the_tfm_accepts() {
    const M: usize = 4;
    let mut sut = fixed_env(M);
    let mut oracle = recording(1);
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let (mut accepted, mut rescued) = (0, 0);
    let (n, c) = (
        Method::HybridMasac.agents(),
        Method::HybridMasac.action_dim(),
    );
    for step in 0..15 {
        let before: Vec<_> = sut.games().iter().map(|g| g.state().stance).collect();
        // The draws the step will make, game-major, `M` rows a game: options, then actions.
        let mut twin = rng.clone();
        let rows = M * sut.games().iter().filter(|g| !g.finished().0).count();
        let options: Vec<i64> = (0..rows * n).map(|_| twin.random_range(0..2)).collect();
        let actions: Vec<f32> = (0..rows * n * c)
            .map(|_| twin.random_range(-1.0f32..1.0))
            .collect();
        let out = sut.step(Acting::Random(&mut rng), &mut oracle).unwrap();
        // One batch a step, `M` candidates for every game still playing, game after game.
        let (sent, feasible) = (&oracle.sent[step], &oracle.feasible[step]);
        assert_eq!(sent.len(), M * out.len(), "step {step}");
        assert_eq!(rows, sent.len(), "step {step}");
        for (i, s) in out.iter().enumerate() {
            let tried = &feasible[i * M..(i + 1) * M];
            let first = tried.iter().position(|&f| f);
            assert_eq!(s.feasible, first.is_some(), "step {step}, game {}", s.game);
            // The replay buffer gets the draw that was played.
            let row = i * M + first.unwrap_or(0);
            let e = &s.experiences[0];
            assert_eq!(e.option, options[row * n..(row + 1) * n], "step {step}");
            assert_eq!(
                e.action,
                actions[row * n * c..(row + 1) * n * c],
                "step {step}"
            );
            let stance = sut.games()[s.game].state().stance;
            for t in &sent[i * M..(i + 1) * M] {
                assert_eq!(
                    t.from, before[s.game],
                    "every candidate starts from the state"
                );
            }
            match first {
                Some(j) => {
                    assert_eq!(stance, sent[i * M + j].to, "step {step}, game {}", s.game);
                    accepted += 1;
                    rescued += usize::from(j > 0);
                }
                None => assert_eq!(stance, before[s.game], "a refused step stays put"),
            }
        }
    }
    // Random steps are refused often enough that later candidates must have been played.
    assert!(
        accepted > 0 && rescued > 0,
        "{accepted} accepted, {rescued} by a later draw"
    );
}

#[test]
fn each_games_candidates_are_drawn_from_its_own_observation() {
    // At the policy's mean every draw of a game is the same step: the `M` candidates of each
    // game must all be the one step that game proposes with one candidate.
    const M: usize = 3;
    let (_, _, learner) = evaluation_setup(1);
    let first_batch = |candidates: usize| {
        let mut sut = fixed_env(candidates);
        let mut oracle = recording(1);
        sut.step(Acting::Policy(learner.policy(), Draw::Mean), &mut oracle)
            .unwrap();
        oracle.sent.remove(0)
    };
    // The same step up to the rounding of a larger batch's products.
    let same = |a: &Transition, b: &Transition| {
        let (p, q) = (&a.to.pose, &b.to.pose);
        a.support == b.support
            && a.from == b.from
            && (p.position - q.position).norm() < 1e-5
            && (p.roll - q.roll).abs() < 1e-5
            && (p.pitch - q.pitch).abs() < 1e-5
            && a.to
                .feet
                .iter()
                .zip(&b.to.feet)
                .all(|(x, y)| (x - y).norm() < 1e-5)
    };
    let one = first_batch(1);
    let many = first_batch(M);
    assert_eq!(many.len(), M * one.len());
    assert!(
        one.windows(2).any(|w| !same(&w[0], &w[1])),
        "the games must propose different steps for the check to mean anything"
    );
    for (g, t) in one.iter().enumerate() {
        for j in 0..M {
            assert!(same(&many[g * M + j], t), "game {g}, candidate {j}");
        }
    }
}

/// The default model, `pairs` evaluation starts on the default field, and an untrained tiny
/// Hybrid-MASAC learner.
fn evaluation_setup(
    pairs: usize,
) -> (ModelConfig, Vec<EpisodeStart>, hexgait_agents::sac::Learner) {
    let model = ModelConfig::default();
    let tfm = model.build_tfm(GaitMode::Free).unwrap();
    let starts = evaluation_pairs(&tfm, &common::field(), &model.game, pairs, 3).unwrap();
    tch::manual_seed(0);
    let learner = hexgait_agents::sac::Learner::new(
        Method::HybridMasac.net_shape(&model.game),
        common::tiny_agent().sac,
        tch::Device::Cpu,
    )
    .unwrap();
    (model, starts, learner)
}

#[test]
fn candidates_outside_one_to_the_maximum_are_refused_with_a_clear_error() {
    let (model, starts, _) = evaluation_setup(1);
    for m in [0, MAX_CANDIDATES + 1] {
        let err = VecEnv::fixed(Method::HybridMasac, &model, common::field(), &starts)
            .unwrap()
            .with_candidates(m)
            .unwrap_err();
        assert!(err.to_string().contains("candidate steps"), "{err}");
    }
}

#[test]
fn several_candidates_with_the_deterministic_policy_are_refused() {
    let (model, starts, learner) = evaluation_setup(2);
    let mut oracle = ThreadedTfm::new(model.build_tfm(GaitMode::Free).unwrap(), 1);
    let err = evaluate(
        learner.policy(),
        Method::HybridMasac,
        &model,
        common::field(),
        &starts,
        EvalPolicy::Deterministic,
        4,
        2,
        &mut oracle,
    )
    .unwrap_err();
    assert!(err.to_string().contains("stochastic"), "{err}");
}

#[test]
fn an_evaluation_with_candidates_repeats_with_its_seed_and_accepts_more_steps() {
    let (mut model, starts, learner) = evaluation_setup(4);
    model.game.max_steps = 12;
    let play = |candidates: usize| {
        let mut oracle = ThreadedTfm::new(model.build_tfm(GaitMode::Free).unwrap(), 2);
        let done = evaluate(
            learner.policy(),
            Method::HybridMasac,
            &model,
            common::field(),
            &starts,
            EvalPolicy::Stochastic,
            candidates,
            5,
            &mut oracle,
        )
        .unwrap();
        let accepted: usize = done.iter().map(|e| e.plan.phases.len()).sum();
        let steps: usize = done.iter().map(|e| e.record.steps).sum();
        (
            done.iter().map(|e| e.plan.clone()).collect::<Vec<_>>(),
            accepted,
            steps,
        )
    };
    let (once, accepted_once, steps_once) = play(1);
    let (a, accepted, steps) = play(8);
    let (b, ..) = play(8);
    assert_eq!(a, b, "the same seed must give the same plans");
    // An untrained policy's draws are mostly refused; trying eight a step must accept several
    // times as many (playing the first draw of eight would accept about as few).
    assert!(
        accepted * steps_once >= 3 * accepted_once.max(1) * steps,
        "accepted {accepted}/{steps} with 8 candidates, {accepted_once}/{steps_once} with 1; {once:?}"
    );
}

#[test]
fn training_over_a_family_plays_each_episode_on_a_field_drawn_from_it() {
    let mut model = ModelConfig::default();
    model.game.max_steps = 3;
    let family = hexgait_core::terrain::FieldFamily::mixed(150, 40, 6);
    let fields: Vec<std::sync::Arc<hexgait_core::terrain::Terrain>> = family
        .generate_all(&model.terrain)
        .unwrap()
        .into_iter()
        .map(std::sync::Arc::new)
        .collect();
    let mut sut =
        VecEnv::training(Method::HybridMasac, &model, fields.clone(), 4, 5, None, 0).unwrap();
    let mut oracle = recording(2);
    let mut rng = ChaCha8Rng::seed_from_u64(6);
    let mut seen = std::collections::BTreeSet::new();
    for _ in 0..150 {
        for s in sut.step(Acting::Random(&mut rng), &mut oracle).unwrap() {
            let t = sut.games()[s.game].terrain();
            // A game plays on one of the family's fields, and its start is on that field.
            let i = fields.iter().position(|f| std::sync::Arc::ptr_eq(f, t));
            assert!(i.is_some(), "a game left the family");
            seen.insert(t.data().seed.unwrap());
        }
    }
    assert!(
        seen.len() >= 4,
        "episodes must be spread over the family: fields {seen:?}"
    );
    assert!(seen.iter().all(|s| family.holds_layout(*s)));
}

#[test]
fn training_refuses_no_fields_and_fields_of_different_sizes() {
    let model = ModelConfig::default();
    let make = |fields| VecEnv::training(Method::HybridMasac, &model, fields, 2, 1, None, 0);
    assert!(make(Vec::new()).is_err());
    let mut small = model.terrain.clone();
    small.size = 1.0;
    let other = std::sync::Arc::new(
        hexgait_core::terrain::Terrain::generate(
            hexgait_core::terrain::EnvKind::E1,
            100,
            2,
            &small,
        )
        .unwrap(),
    );
    let err = make(vec![common::field(), other]).unwrap_err();
    assert!(err.to_string().contains("size"), "{err}");
}

#[test]
fn an_evaluation_counts_each_refused_step_once_by_the_tfm_check_that_refused_it() {
    let (mut model, starts, learner) = evaluation_setup(4);
    model.game.max_steps = 15;
    let tfm = model.build_tfm(GaitMode::Free).unwrap();
    let mut oracle = ThreadedTfm::new(tfm.clone(), 2);
    let done = evaluate(
        learner.policy(),
        Method::HybridMasac,
        &model,
        common::field(),
        &starts,
        EvalPolicy::Stochastic,
        1,
        5,
        &mut oracle,
    )
    .unwrap();
    let mut refused_total = 0;
    for e in &done {
        let r = e.refusals;
        // Every step played is counted once; the refused ones are those the plan lacks.
        assert_eq!(r.steps, e.record.steps as u64, "{r:?}");
        assert_eq!(r.refused, r.steps - e.plan.phases.len() as u64, "{r:?}");
        assert_eq!(
            r.refused,
            r.phase + r.kinematics_start + r.kinematics_path + r.kinematics_end + r.dynamics,
            "{r:?}"
        );
        assert!(r.known_without_tfm <= r.refused, "{r:?}");
        refused_total += r.refused;
    }
    // An untrained policy on 4 pairs of 15 steps is refused somewhere.
    assert!(refused_total > 0);
}
