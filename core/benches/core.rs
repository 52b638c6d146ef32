//! Criterion benches of the hot paths: the full free-gait TFM check on transitions the game
//! produces, one environment step without the TFM, nearest-pile lookup, and A*-Free per pair.
//!
//! Run with `cargo bench -p hexgait-core`. The p99 of the TFM check is printed separately
//! (`tfm_check_distribution`), since criterion reports means and medians, and so are the checks
//! the dynamics decide (`tfm_check_reaching_dynamics`, issue 34's unit) and the ones settled
//! before them.

#![allow(missing_docs)]

use std::hint::black_box;
use std::sync::Arc;
use std::time::Instant;

use criterion::{criterion_group, criterion_main, Criterion};
use hexgait_core::astar::Planner;
use hexgait_core::game::{random_action, sample_start, sample_transitions, Game, HybridAction};
use hexgait_core::metrics::evaluation_pairs;
use hexgait_core::terrain::{EnvKind, Terrain};
use hexgait_core::tfm::GaitMode;
use hexgait_core::ModelConfig;
use nalgebra::Point3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn action(rng: &mut ChaCha8Rng, cfg: &ModelConfig) -> HybridAction {
    random_action(rng, &cfg.game.bounds, 0.7)
}

fn benches(c: &mut Criterion) {
    let cfg = ModelConfig::default();
    let tfm = cfg.build_tfm(GaitMode::Free).unwrap();
    let terrain = Arc::new(Terrain::generate(EnvKind::E3, 150, 1, &cfg.terrain).unwrap());
    let transitions = sample_transitions(&tfm, &terrain, &cfg.game, 200, 1, true).unwrap();

    let mut i = 0;
    c.bench_function("tfm_full_free_gait_check", |b| {
        b.iter(|| {
            i = (i + 1) % transitions.len();
            black_box(tfm.check(black_box(&transitions[i])).unwrap())
        })
    });

    // p99 over many single checks (criterion's samples are batches).
    let mut times: Vec<f64> = Vec::with_capacity(4000);
    for k in 0..4000 {
        let t0 = Instant::now();
        black_box(tfm.check(&transitions[k % transitions.len()]).unwrap());
        times.push(t0.elapsed().as_secs_f64() * 1e6);
    }
    times.sort_by(f64::total_cmp);
    println!(
        "tfm_check_distribution: median {:.1} us, p90 {:.1} us, p99 {:.1} us, max {:.1} us over {} checks",
        times[times.len() / 2],
        times[times.len() * 9 / 10],
        times[times.len() * 99 / 100],
        times[times.len() - 1],
        times.len()
    );

    // The same, split by how far a check goes: the transitions the dynamics (Clarabel) decide
    // (feasible, or failed there), and those the phase or kinematic checks settle before.
    let reaches: Vec<bool> = transitions
        .iter()
        .map(|t| {
            let v = tfm.check(t).unwrap();
            v.feasible || v.failed == Some(hexgait_core::tfm::Check::Dynamics)
        })
        .collect();
    // The steps of issue 34's target 1, each beside the default: Clarabel for every transition
    // (no closed-form accept) with a reused solver, and the model before both (a fresh solver).
    let reused = {
        let mut c = cfg.clone();
        c.tfm.closed_form_accept = false;
        c.build_tfm(GaitMode::Free).unwrap()
    };
    let fresh = {
        let mut c = cfg.clone();
        c.tfm.closed_form_accept = false;
        c.tfm.reuse_solver = false;
        c.build_tfm(GaitMode::Free).unwrap()
    };
    let closed_form = transitions
        .iter()
        .filter(|t| {
            let (a, b) = (tfm.check(t).unwrap(), fresh.check(t).unwrap());
            (a.margin - b.margin).abs() > 1e-4
        })
        .count();
    println!(
        "tfm_closed_form_accept: {closed_form} of the {} sampled transitions accepted without Clarabel",
        transitions.len()
    );
    for (name, want, model) in [
        ("reaching_dynamics", true, &tfm),
        ("reaching_dynamics_clarabel_reused", true, &reused),
        ("reaching_dynamics_fresh_solver", true, &fresh),
        ("settled_before_dynamics", false, &tfm),
    ] {
        let picked: Vec<&_> = transitions
            .iter()
            .zip(&reaches)
            .filter(|(_, r)| **r == want)
            .map(|(t, _)| t)
            .collect();
        if picked.is_empty() {
            continue;
        }
        let mut times: Vec<f64> = (0..4000)
            .map(|k| {
                let t0 = Instant::now();
                black_box(model.check(picked[k % picked.len()]).unwrap());
                t0.elapsed().as_secs_f64() * 1e6
            })
            .collect();
        let mean = times.iter().sum::<f64>() / times.len() as f64;
        times.sort_by(f64::total_cmp);
        println!(
            "tfm_check_{name}: mean {mean:.1} us, median {:.1} us, p99 {:.1} us over 4000 checks of {} of the {} sampled transitions",
            times[times.len() / 2],
            times[times.len() * 99 / 100],
            picked.len(),
            transitions.len()
        );
    }

    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let start = sample_start(&tfm, &terrain, &cfg.game, &mut rng).unwrap();
    let game = Game::new(
        tfm.robot().clone(),
        terrain.clone(),
        cfg.game.clone(),
        start,
    )
    .unwrap();
    let actions: Vec<HybridAction> = (0..256).map(|_| action(&mut rng, &cfg)).collect();
    let verdict = tfm.check(&transitions[0]).unwrap();
    let mut j = 0;
    c.bench_function("env_step_without_tfm", |b| {
        b.iter_batched_ref(
            || game.clone(),
            |g| {
                j = (j + 1) % actions.len();
                let p = g.propose(&actions[j]).unwrap();
                let out = g.apply(&p, &verdict);
                black_box((g.observations(), out.rewards))
            },
            criterion::BatchSize::SmallInput,
        )
    });

    let queries: Vec<Point3<f64>> = (0..1024)
        .map(|_| {
            Point3::new(
                rng.random_range(0.0..1.2),
                rng.random_range(0.0..1.2),
                rng.random_range(0.0..0.08),
            )
        })
        .collect();
    let mut q = 0;
    c.bench_function("nearest_pile_lookup", |b| {
        b.iter(|| {
            q = (q + 1) % queries.len();
            black_box(terrain.nearest(black_box(&queries[q])))
        })
    });

    let pairs = evaluation_pairs(&tfm, &terrain, &cfg.game, 100, 2).unwrap();
    let mut group = c.benchmark_group("astar_per_pair");
    group.sample_size(10);
    for mode in [GaitMode::Free, GaitMode::Tripod] {
        // Cold: a fresh planner per pair (no edge cache), the cost of one query on a new field.
        group.bench_function(format!("{mode:?}_cold").to_lowercase(), |b| {
            let mut k = 0;
            b.iter(|| {
                k = (k + 1) % pairs.len();
                let mut planner =
                    Planner::new(tfm.with_mode(mode), &terrain, cfg.game.clone(), &cfg.astar)
                        .unwrap();
                black_box(planner.plan(&pairs[k]).success)
            })
        });
    }
    group.finish();
}

criterion_group!(core, benches);
criterion_main!(core);
