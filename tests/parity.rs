//! One loop, two wirings (issue 32): on the same run, the single-process trainer and a one-actor
//! service (`hexgait learner` + `hexgait actor --stream-salt 0`, real gRPC on 127.0.0.1) call the
//! same acting and learning steps (`hexgait_agents::steps`): they derive the same streams and the
//! same warm-up rule, so they play the same warm-up transitions, bit for bit, and the same
//! transitions earn the same updates, so they start updating at the same transition count.

mod common;

use std::process::{Command, Stdio};
use std::sync::Arc;

use hexgait_agents::checkpoint::{read_checkpoint_meta, CheckpointMeta};
use hexgait_agents::steps::RunStart;
use hexgait_agents::train::{Budget, Trainer};
use hexgait_core::terrain::Terrain;
use hexgait_learner::replay_log::{LogOptions, ReplayLog};
use hexgait_proto::v1 as pb;
use hexgait_proto::wire::f32s;

/// The warm-up rows the learner logged from the one actor: (obs, option, action) per row, in
/// the actor's order.
fn logged_rows(dir: &std::path::Path) -> Vec<(Vec<u32>, Vec<i64>, Vec<u32>)> {
    let mut batches = Vec::new();
    ReplayLog::open(
        &dir.join("run").join("replay"),
        LogOptions::default(),
        |_, b| batches.push(b),
    )
    .unwrap();
    batches.sort_by_key(|b| b.sequence);
    let mut rows = Vec::new();
    for b in batches {
        let (n, o, c) = (b.agents as usize, b.obs_dim as usize, b.action_dim as usize);
        let (obs, action) = (f32s(&b.obs), f32s(&b.action));
        for t in 0..b.count as usize {
            rows.push((
                obs[t * n * o..(t + 1) * n * o]
                    .iter()
                    .map(|x| x.to_bits())
                    .collect(),
                b.option[t * n..(t + 1) * n]
                    .iter()
                    .map(|&x| i64::from(x))
                    .collect(),
                action[t * n * c..(t + 1) * n * c]
                    .iter()
                    .map(|x| x.to_bits())
                    .collect(),
            ));
        }
    }
    rows
}

/// `hexgait learner` on a new run of seed `seed` in `dir/run`: the process, its address and the
/// run's description.
fn new_learner(dir: &std::path::Path, seed: u64) -> (common::Proc, String, CheckpointMeta) {
    let mut child =
        common::learner_command(dir, "127.0.0.1:0", false, &["--seed", &seed.to_string()])
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
    let addr = common::listening_address(&mut child);
    let learner = common::Proc(child);
    (
        learner,
        addr,
        read_checkpoint_meta(&dir.join("run")).unwrap(),
    )
}

/// The single-process trainer of the run `meta` describes, writing to `out`.
fn same_run(meta: &CheckpointMeta, out: &std::path::Path) -> Trainer {
    let terrain = Arc::new(Terrain::from_data(meta.terrain.clone()).unwrap());
    let (model, agent) = (meta.model.clone(), meta.agent.clone());
    Trainer::new(meta.method, model, agent, terrain, meta.seed, out).unwrap()
}

#[test]
fn the_trainer_and_a_one_actor_service_on_one_seed_play_the_same_warm_up_transitions() {
    let dir = common::tiny_run_dir("parity", "warmup");
    let (learner, addr, meta) = new_learner(&dir, 3);
    let warmup = meta.agent.train.warmup as u64;
    // The trainer's games (`train.envs`), salt 0, the warm-up and no further.
    actor_plays(&addr, &dir, meta.agent.train.envs, 16, warmup);
    common::stop(learner);
    let service = logged_rows(&dir);
    assert!(!service.is_empty(), "the actor delivered its warm-up");

    // The same run in one process: the learner's own description of it, trained a little.
    let mut trainer = same_run(&meta, &dir.join("trainer"));
    trainer
        .run(
            Budget {
                seconds: None,
                episodes: Some(1),
                transitions: None,
            },
            &mut |_| {},
        )
        .unwrap();
    let buffer = trainer.buffer();
    assert!(
        buffer.len() >= service.len(),
        "the trainer ran past the warm-up: {} rows, the actor's {}",
        buffer.len(),
        service.len()
    );
    for (i, row) in service.iter().enumerate() {
        let e = buffer.get(i).unwrap();
        let mine = (
            e.obs.iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
            e.option.clone(),
            e.action.iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
        );
        assert!(&mine == row, "row {i} of the warm-up differs");
    }
}

/// `hexgait actor --stream-salt 0` with `envs` games on the learner at `addr` until it has
/// played `n` transitions, in batches of `batch`; its spool in `dir/spool` (a second life goes on
/// with the next sequence).
fn actor_plays(addr: &str, dir: &std::path::Path, envs: usize, batch: usize, n: u64) {
    let out = Command::new(env!("CARGO_BIN_EXE_hexgait"))
        .args(["actor", "--learner", addr, "--id", "parity"])
        .args(["--envs", &envs.to_string(), "--batch", &batch.to_string()])
        .args(["--tfm-threads", "1", "--stream-salt", "0"])
        .args(["--max-transitions", &n.to_string()])
        .args(["--spool", dir.join("spool").to_str().unwrap()])
        .env_remove("HEXGAIT_TOKEN")
        .stdout(Stdio::null())
        .stderr(Stdio::inherit())
        .status()
        .unwrap();
    assert!(out.success(), "the actor failed: {out:?}");
}

/// The learner's (replay size, updates) once it holds `replay` transitions and owes no update.
fn learner_settled(addr: &str, replay: u64) -> (u64, u64) {
    let rt = common::rt();
    rt.block_on(async {
        let mut c = pb::learner_client::LearnerClient::connect(format!("http://{addr}"))
            .await
            .unwrap();
        let t0 = std::time::Instant::now();
        loop {
            let s = c.status(pb::StatusRequest {}).await.unwrap().into_inner();
            if s.replay_size >= replay && s.owed_updates < 1.0 {
                return (s.replay_size, s.updates);
            }
            assert!(
                t0.elapsed() < std::time::Duration::from_secs(60),
                "the learner did not settle at {replay}: {s:?}"
            );
            tokio::time::sleep(std::time::Duration::from_millis(50)).await;
        }
    })
}

#[test]
fn the_trainer_and_a_one_actor_service_on_one_seed_start_updating_at_the_same_transition_count() {
    let dir = common::tiny_run_dir("parity", "first-update");
    let (learner, addr, meta) = new_learner(&dir, 4);
    let t = &meta.agent.train;
    let envs = t.envs as u64;
    // Whole steps of the games, below the first update, just past it, and well past it.
    let first = RunStart::Fresh.first_update_at(t, meta.agent.sac.batch_size) as u64;
    let per_update = (1.0 / t.update_ratio).ceil() as u64;
    let below = first / envs * envs;
    let marks = [below, below + envs, first + 10 * per_update];
    let marks = marks.map(|m| m.div_ceil(envs) * envs);
    assert!(
        marks[0] < first && marks[1] + 1 >= first,
        "{marks:?} around {first}"
    );
    let mut service = Vec::new();
    let mut played = 0;
    for m in marks {
        // In batches of 5, not a divisor of the games' steps: the learner inserts in other
        // groups than the trainer.
        actor_plays(&addr, &dir, t.envs, 5, m - played);
        played = m;
        service.push(learner_settled(&addr, m));
    }
    common::stop(learner);

    let mut trainer = same_run(&meta, &dir.join("trainer"));
    let mut single = Vec::new();
    for m in marks {
        let budget = Budget {
            seconds: None,
            episodes: None,
            transitions: Some(m),
        };
        trainer.run(budget, &mut |_| {}).unwrap();
        let c = trainer.meta().counters;
        single.push((trainer.buffer().len() as u64, c.updates));
    }
    assert_eq!(
        single, service,
        "(replay size, updates) at {marks:?} transitions"
    );
    // The rule both follow: every transition from the `first`th on earns `update_ratio`.
    let earned = |m: u64| ((m + 1).saturating_sub(first) as f64 * t.update_ratio).floor() as u64;
    assert_eq!(
        single.iter().map(|s| s.1).collect::<Vec<_>>(),
        marks.map(earned).to_vec(),
        "updates at {marks:?} transitions, the first earned at {first}"
    );
    assert!(single[0].1 == 0 && single[1].1 >= 1, "{single:?}");
}
