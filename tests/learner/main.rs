//! `hexgait learner` as a real process on 127.0.0.1 (port 0), driven over real gRPC: durable,
//! deduplicated acknowledgements across `kill -9`, the weight broadcast, bad batches, the token.
//! The batches are random but valid transitions of Hybrid-MASAC's shape. One module a concern
//! (`ingest`, `access`, `storage`, `weights`); the shared helpers here.

#[path = "../common/mod.rs"]
mod common;

mod access;
mod ingest;
mod storage;
mod weights;

use std::path::Path;
use std::process::{Child, Command, Stdio};

use hexgait_actor::batch_of;
use hexgait_agents::buffer::Experience;
use hexgait_agents::Method;
use hexgait_proto::v1 as pb;
use pb::learner_client::LearnerClient;
use rand::SeedableRng;
use tonic::transport::Channel;
use tonic::Code;

fn root(name: &str) -> common::Scratch {
    let d = common::Scratch::new(&format!("learner-{name}"));
    std::fs::write(
        d.join("agent.json"),
        r#"{"sac": {"hidden": 16, "features": 8, "attention": 4, "batch_size": 32},
            "train": {"envs": 2, "warmup": 64, "update_ratio": 0.25, "buffer_size": 100000,
                      "torch_threads": 1, "tfm_threads": 1}}"#,
    )
    .unwrap();
    d
}

/// A running `hexgait learner`.
struct Learner {
    child: Child,
    addr: String,
}

impl Learner {
    fn start(dir: &Path, resume: bool, extra: &[&str]) -> Self {
        let mut child = common::learner_command(dir, "127.0.0.1:0", resume, extra)
            .stderr(Stdio::inherit())
            .spawn()
            .unwrap();
        let addr = common::listening_address(&mut child);
        Self { child, addr }
    }

    fn kill9(&mut self) {
        self.child.kill().unwrap();
        self.child.wait().unwrap();
    }

    fn alive(&mut self) -> bool {
        self.child.try_wait().unwrap().is_none()
    }
}

impl Drop for Learner {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

use common::rt;

/// A learner client; with a token, it sends `authorization: Bearer TOKEN` on every call.
type Client = LearnerClient<
    tonic::service::interceptor::InterceptedService<Channel, hexgait_proto::client::TokenHeader>,
>;

async fn client(addr: &str) -> Client {
    client_token(addr, None).await
}

async fn client_with(addr: &str, token: &str) -> Client {
    client_token(addr, Some(token)).await
}

async fn client_token(addr: &str, token: Option<&str>) -> Client {
    let channel = Channel::from_shared(format!("http://{addr}"))
        .unwrap()
        .connect()
        .await
        .unwrap();
    let auth = hexgait_proto::client::TokenHeader::new(token).unwrap();
    LearnerClient::with_interceptor(channel, auth)
        .max_decoding_message_size(64 << 20)
        .max_encoding_message_size(64 << 20)
}

/// `n` random valid Hybrid-MASAC transitions.
fn rows(seed: u64, n: usize) -> Vec<Experience> {
    let shape = hexgait_agents::buffer::ExperienceShape::of(
        Method::HybridMasac,
        &hexgait_core::game::GameParams::default(),
    );
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    (0..n)
        .map(|_| Experience::random(shape, &mut rng))
        .collect()
}

fn batch(actor: &str, seq: u64, n: usize) -> pb::TransitionBatch {
    let episodes = vec![pb::EpisodeSummary {
        steps: 100,
        distance_mm: 500.0,
        total_reward: -20.0,
        success: seq.is_multiple_of(2),
        // As the game ends an episode: within the target radius (150 mm) on success.
        remaining_mm: if seq.is_multiple_of(2) { 100.0 } else { 300.0 },
        feasible_share: 0.5,
    }];
    batch_of(
        actor,
        seq,
        (
            Method::HybridMasac,
            hexgait_agents::buffer::ExperienceShape::of(
                Method::HybridMasac,
                &hexgait_core::game::GameParams::default(),
            ),
        ),
        0,
        &rows(seq, n),
        episodes,
    )
}

/// Pushes `batches` on one stream; the acknowledgements (or the status that ended the stream).
async fn push(
    c: &mut Client,
    batches: Vec<pb::TransitionBatch>,
) -> (Vec<pb::PushAck>, Option<tonic::Status>) {
    let n = batches.len();
    let mut acks = Vec::new();
    let mut stream = match c.push_transitions(tokio_stream::iter(batches)).await {
        Ok(r) => r.into_inner(),
        Err(s) => return (acks, Some(s)),
    };
    while acks.len() < n {
        match stream.message().await {
            Ok(Some(a)) => acks.push(a),
            Ok(None) => break,
            Err(s) => return (acks, Some(s)),
        }
    }
    (acks, None)
}

async fn status(c: &mut Client) -> pb::StatusReply {
    c.status(pb::StatusRequest {}).await.unwrap().into_inner()
}

/// The status once the trainer has inserted `replay` transitions (acknowledged batches are
/// durable at once and inserted into the buffer just after).
async fn status_at(c: &mut Client, replay: u64) -> pb::StatusReply {
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(20);
    loop {
        let s = status(c).await;
        if s.replay_size >= replay || std::time::Instant::now() > deadline {
            return s;
        }
        tokio::time::sleep(std::time::Duration::from_millis(20)).await;
    }
}
