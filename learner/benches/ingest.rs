//! Learner ingest over gRPC on loopback with durable acknowledgements (`fsync` group commit on),
//! the learner and the client in one process on 127.0.0.1, the rate limiter off
//! (`update_ratio` 0: no updates compete for the two cores, so this is the ingest path alone).
//!
//! `cargo bench -p hexgait-learner --bench ingest` prints the median of 5 rounds of 40 000
//! Hybrid-MASAC transitions in batches of `HEXGAIT_BENCH_BATCH` (default 256), 8 batches in flight.
#![allow(missing_docs)]

use std::sync::Arc;
use std::time::Instant;

use hexgait_agents::buffer::Experience;
use hexgait_agents::config::{AgentConfig, TrainConfig};
use hexgait_agents::Method;
use hexgait_core::terrain::{EnvKind, Terrain};
use hexgait_core::ModelConfig;
use hexgait_learner::learner::{LearnerOptions, LearnerProcess, RunOpening};
use hexgait_learner::server::{self, ServerOptions};
use hexgait_proto::v1 as pb;
use hexgait_proto::wire::{encode_batch, BatchShape};
use rand::SeedableRng;

fn main() {
    let per_batch: usize = std::env::var("HEXGAIT_BENCH_BATCH")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(256);
    let total = 40_000usize;
    let m = Method::HybridMasac;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    let shape =
        hexgait_agents::buffer::ExperienceShape::of(m, &hexgait_core::game::GameParams::default());
    let rows: Vec<Experience> = (0..per_batch)
        .map(|_| Experience::random(shape, &mut rng))
        .collect();
    let model = ModelConfig::default();
    let terrain = Arc::new(Terrain::generate(EnvKind::E1, 300, 1, &model.terrain).unwrap());
    let agent = AgentConfig {
        train: TrainConfig {
            update_ratio: 0.0,
            buffer_size: 1_000_000,
            checkpoint_secs: 1e9,
            torch_threads: 1,
            ..TrainConfig::default()
        },
        ..AgentConfig::default()
    };
    let dir = std::env::temp_dir().join(format!("hexgait-ingest-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let process = LearnerProcess::start(
        RunOpening::New {
            method: m,
            model,
            agent,
            terrain,
            family: None,
            seed: 1,
        },
        {
            let mut o = LearnerOptions::new(&dir);
            // Diagnosis only: HEXGAIT_BENCH_NOSYNC=1 shows what fsync costs.
            o.log.sync = std::env::var("HEXGAIT_BENCH_NOSYNC").is_err();
            o
        },
    )
    .unwrap();
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .unwrap();
    let mut rates = Vec::new();
    rt.block_on(async {
        let (listener, addr) = server::bind("127.0.0.1:0".parse().unwrap()).await.unwrap();
        let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
        let serve = server::serve_learner(listener, &process, ServerOptions::default(), async {
            let _ = stop_rx.await;
        });
        let bench = async {
            let mut client = pb::learner_client::LearnerClient::connect(format!("http://{addr}"))
                .await
                .unwrap()
                .max_encoding_message_size(64 << 20)
                .max_decoding_message_size(64 << 20);
            let batches = total / per_batch;
            let mut seq = 0u64;
            for round in 0..6 {
                let (tx, rx) = tokio::sync::mpsc::channel(8);
                let t0 = Instant::now();
                let mut acks = client
                    .push_transitions(tokio_stream::wrappers::ReceiverStream::new(rx))
                    .await
                    .unwrap()
                    .into_inner();
                let rows = rows.clone();
                let start = seq;
                let feeder = tokio::spawn(async move {
                    for s in start..start + batches as u64 {
                        let shape = hexgait_agents::buffer::ExperienceShape::of(m, &hexgait_core::game::GameParams::default());
                        let rows = rows.iter().map(|e| hexgait_core::transition::Row { obs: &e.obs, next_obs: &e.next_obs, action: &e.action, reward: &e.reward, option: &e.option, terminal: e.terminal });
                        let wire = BatchShape::new(m.name(), shape.agents, shape.obs, shape.action, shape.options);
                        let b = encode_batch("bench", s, wire, 0, rows, Vec::new());
                        if tx.send(b).await.is_err() {
                            return;
                        }
                    }
                });
                seq += batches as u64;
                let mut n = 0;
                while n < batches {
                    let a = acks.message().await.unwrap().unwrap();
                    assert!(!a.duplicate);
                    n += 1;
                }
                feeder.await.unwrap();
                let secs = t0.elapsed().as_secs_f64();
                let rate = (batches * per_batch) as f64 / secs;
                if round > 0 {
                    rates.push(rate);
                }
                eprintln!("round {round}: {:.0} transitions/s ({batches} batches of {per_batch}, {secs:.2} s)", rate);
            }
        };
        tokio::pin!(serve);
        tokio::select! {
            r = &mut serve => panic!("server ended: {r:?}"),
            _ = bench => {},
        }
        let _ = stop_tx.send(());
        let _ = serve.await;
    });
    let _ = process.shutdown();
    rates.sort_by(f64::total_cmp);
    println!(
        "ingest/grpc_durable_batch_{per_batch}: median {:.0} transitions/s over {} rounds of {total} (min {:.0}, max {:.0})",
        rates[rates.len() / 2],
        rates.len(),
        rates[0],
        rates[rates.len() - 1]
    );
    let _ = std::fs::remove_dir_all(&dir);
}
