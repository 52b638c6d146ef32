//! How long a learner takes to resume against how long its run was: a replay log of `N`
//! Hybrid-MASAC transitions (batches of 256), a replay buffer of 20 000, resumed with the whole
//! log kept (as before retention) and with the segments retention removes gone (segments of
//! 8 MiB, the checkpoint counting every record). Retention bounds the resume by the buffer's
//! size, not the run's length.
//!
//! `cargo bench -p hexgait-learner --bench resume` prints one line per (N, log) with the median
//! of 3 resumes; `HEXGAIT_BENCH_SIZES` (comma list, default 20000,160000,1280000) sets the Ns.
//! `HEXGAIT_BENCH_COLD=1` drops the page cache before each resume (as a restarted machine
//! reads its disk; needs root), so the log is read from the disk, not from memory.
#![allow(missing_docs)]

use std::sync::Arc;
use std::time::Instant;

use hexgait_agents::buffer::ExperienceShape;
use hexgait_agents::config::{AgentConfig, TrainConfig};
use hexgait_agents::Method;
use hexgait_core::terrain::{EnvKind, Terrain};
use hexgait_core::ModelConfig;
use hexgait_learner::learner::{LearnerOptions, LearnerProcess, RunOpening};
use hexgait_learner::replay_log::{LogOptions, ReplayLog};
use hexgait_proto::wire::{encode_batch, BatchShape};
use rand::SeedableRng;

const BUFFER: usize = 20_000;
const PER_BATCH: usize = 256;

fn main() {
    let sizes: Vec<usize> = std::env::var("HEXGAIT_BENCH_SIZES")
        .unwrap_or_else(|_| "20000,160000,1280000".into())
        .split(',')
        .map(|v| v.trim().parse().expect("HEXGAIT_BENCH_SIZES=n,n,..."))
        .collect();
    let m = Method::HybridMasac;
    let game = hexgait_core::game::GameParams::default();
    let shape = ExperienceShape::of(m, &game);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    let rows: Vec<hexgait_agents::buffer::Experience> = (0..PER_BATCH)
        .map(|_| hexgait_agents::buffer::Experience::random(shape, &mut rng))
        .collect();
    let wire = BatchShape::new(
        m.name(),
        shape.agents,
        shape.obs,
        shape.action,
        shape.options,
    );
    let batch = |s: u64| {
        let rows = rows.iter().map(|e| hexgait_core::transition::Row {
            obs: &e.obs,
            next_obs: &e.next_obs,
            action: &e.action,
            reward: &e.reward,
            option: &e.option,
            terminal: e.terminal,
        });
        encode_batch("bench", s, wire, 0, rows, Vec::new())
    };
    let model = ModelConfig::default();
    let terrain = Arc::new(Terrain::generate(EnvKind::E1, 300, 1, &model.terrain).unwrap());
    let agent = AgentConfig {
        train: TrainConfig {
            update_ratio: 0.0,
            buffer_size: BUFFER,
            checkpoint_secs: 1e9,
            torch_threads: 1,
            ..TrainConfig::default()
        },
        ..AgentConfig::default()
    };
    for &n in &sizes {
        for retained in [false, true] {
            let dir = std::env::temp_dir().join(format!(
                "hexgait-resume-{}-{n}-{retained}",
                std::process::id()
            ));
            let _ = std::fs::remove_dir_all(&dir);
            LearnerProcess::start(
                RunOpening::New {
                    method: m,
                    model: model.clone(),
                    agent: agent.clone(),
                    terrain: terrain.clone(),
                    family: None,
                    seed: 1,
                },
                LearnerOptions::new(&dir),
            )
            .unwrap()
            .shutdown()
            .unwrap();
            // The run's log, as if the learner had taken it all and checkpointed after it.
            let opts = LogOptions {
                segment_bytes: 8 << 20,
                sync: false,
            };
            let mut log = ReplayLog::open(&dir.join("replay"), opts.clone(), |_, _| {}).unwrap();
            let batches = n / PER_BATCH;
            for s in 0..batches as u64 {
                log.append(&[batch(s)]).unwrap();
            }
            if retained {
                log.retire(batches as u64, BUFFER as u64).unwrap();
            }
            let (bytes, records) = (log.bytes(), log.records() - log.retired_records());
            drop(log);
            let ckpt = dir.join(hexgait_agents::checkpoint::CHECKPOINT_FILE);
            let mut meta: serde_json::Value =
                serde_json::from_slice(&std::fs::read(&ckpt).unwrap()).unwrap();
            meta["replay_log_records"] = serde_json::json!(batches);
            std::fs::write(&ckpt, serde_json::to_vec(&meta).unwrap()).unwrap();
            // A resume removes what retention may (the whole-log case too, once it is checkpointed):
            // every run starts from hard links to the log as it was built.
            let replay = dir.join("replay");
            let pristine = dir.join("replay-built");
            std::fs::rename(&replay, &pristine).unwrap();
            let relink = || {
                let _ = std::fs::remove_dir_all(&replay);
                std::fs::create_dir_all(&replay).unwrap();
                for e in std::fs::read_dir(&pristine).unwrap() {
                    let e = e.unwrap();
                    std::fs::hard_link(e.path(), replay.join(e.file_name())).unwrap();
                }
            };
            let mut secs = Vec::new();
            let cold = std::env::var("HEXGAIT_BENCH_COLD").is_ok();
            for _ in 0..3 {
                relink();
                if cold {
                    let ok = std::process::Command::new("sh")
                        .args(["-c", "sync && echo 3 > /proc/sys/vm/drop_caches"])
                        .status()
                        .is_ok_and(|s| s.success());
                    assert!(ok, "HEXGAIT_BENCH_COLD needs root to drop the page cache");
                }
                let t0 = Instant::now();
                let p =
                    LearnerProcess::start(RunOpening::Resume, LearnerOptions::new(&dir)).unwrap();
                secs.push(t0.elapsed().as_secs_f64());
                assert_eq!(
                    p.status().transitions_received,
                    0,
                    "counted by the checkpoint"
                );
                assert_eq!(
                    p.status().replay_size as usize,
                    (batches * PER_BATCH).min(BUFFER)
                );
                p.shutdown().unwrap();
            }
            secs.sort_by(f64::total_cmp);
            println!(
                "resume/log_{n}_transitions/{}{}: median {:.3} s over 3 (min {:.3}, max {:.3}); {records} records, {} MB read",
                if retained { "retained" } else { "whole_log" },
                if cold { "/cold" } else { "" },
                secs[1],
                secs[0],
                secs[2],
                bytes >> 20
            );
            let _ = std::fs::remove_dir_all(&dir);
        }
    }
}
