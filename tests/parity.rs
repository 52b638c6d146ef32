//! One loop, two wirings (issue 32): on the same run, the single-process trainer and a one-actor
//! service (`hexgait learner` + `hexgait actor --stream-salt 0`, real gRPC on 127.0.0.1) derive
//! the same streams and the same warm-up rule from `hexgait_agents::train` (`StreamSeeds`,
//! `RunStart`), so they play the same warm-up transitions, bit for bit.

mod common;

use std::process::{Command, Stdio};
use std::sync::Arc;

use hexgait_agents::train::{read_checkpoint_meta, Budget, Trainer};
use hexgait_core::terrain::Terrain;
use hexgait_learner::replay_log::{LogOptions, ReplayLog};
use hexgait_proto::wire::f32s;

/// The warm-up rows the learner logged from the one actor: (obs, option, action) per row, in
/// the actor's order.
fn logged_rows(dir: &std::path::Path) -> Vec<(Vec<u32>, Vec<i64>, Vec<u32>)> {
    let mut batches = Vec::new();
    ReplayLog::open(
        &dir.join("run").join("replay"),
        LogOptions::default(),
        |b| batches.push(b),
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

#[test]
fn the_trainer_and_a_one_actor_service_on_one_seed_play_the_same_warm_up_transitions() {
    let dir = common::tiny_run_dir("parity", "warmup");
    let mut child = common::learner_command(&dir, "127.0.0.1:0", false, &["--seed", "3"])
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let addr = common::listening_address(&mut child);
    let learner = common::Proc(child);
    let meta = read_checkpoint_meta(&dir.join("run")).unwrap();
    let warmup = meta.agent.train.warmup as u64;
    // The trainer's games (`train.envs`), salt 0, the warm-up and no further.
    let out = Command::new(env!("CARGO_BIN_EXE_hexgait"))
        .args(["actor", "--learner", &addr, "--id", "parity"])
        .args([
            "--envs",
            &meta.agent.train.envs.to_string(),
            "--batch",
            "16",
        ])
        .args(["--tfm-threads", "1", "--stream-salt", "0"])
        .args(["--max-transitions", &warmup.to_string()])
        .args(["--spool", dir.join("spool").to_str().unwrap()])
        .env_remove("HEXGAIT_TOKEN")
        .stdout(Stdio::null())
        .stderr(Stdio::inherit())
        .status()
        .unwrap();
    assert!(out.success(), "the actor failed: {out:?}");
    common::stop(learner);
    let service = logged_rows(&dir);
    assert!(!service.is_empty(), "the actor delivered its warm-up");

    // The same run in one process: the learner's own description of it, trained a little.
    let terrain = Arc::new(Terrain::from_data(meta.terrain.clone()).unwrap());
    let trainer_dir = dir.join("trainer");
    let mut trainer = Trainer::new(
        meta.method,
        meta.model.clone(),
        meta.agent.clone(),
        terrain,
        meta.seed,
        &trainer_dir,
    )
    .unwrap();
    trainer
        .run(
            Budget {
                seconds: None,
                episodes: Some(1),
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
