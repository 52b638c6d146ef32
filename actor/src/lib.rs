//! `hexgait-actor`, the actor process: the run's acting step ([`ActingStep`], many games at once)
//! on the learner's run, batched policy inference on the newest weights, transitions streamed to
//! the learner, nothing lost and nothing counted twice.
//!
//! - **The run**: the actor asks the learner what it trains (`Describe`: method, model, field), so
//!   both play the same game; its own streams are the trainer's
//!   ([`hexgait_agents::steps::StreamSeeds`]) mixed with its stream salt (a hash of its id by default; salt 0 plays the single-process trainer's).
//! - **Acting**: the trainer's warm-up rule ([`RunStart::acts_randomly`]): on a run the learner
//!   has not updated yet, uniform random actions for the actor's first `train.warmup`
//!   transitions, then draws of the newest policy (`SubscribeWeights`; a version is loaded
//!   between two steps; version 1 is the initial networks, as the trainer plays them). All
//!   randomness is ChaCha8, seeded.
//! - **Feasibility**: the in-process [`ThreadedTfm`] pool, or TFM worker processes over iceoryx2
//!   ([`hexgait_tfm_worker::TfmPool`], `tfm_workers`); the rollout never solves in its own thread.
//! - **Delivery**: transitions are sealed into batches of `batch` with the next sequence number,
//!   written to the spool folder (`spool/<actor>/`, atomically, fsync) and only then sent. A batch
//!   leaves the spool when the learner acknowledges it (durable there). On a lost connection the
//!   actor reconnects with exponential backoff (100 ms doubling to 5 s; reset by an
//!   acknowledgement, not by a stream that opens) and resends every spooled batch in order; the learner deduplicates by actor id and sequence. A restarted actor (same
//!   id, same spool) resends what its previous life had not seen acknowledged and goes on with the
//!   next sequence number. At most `max_unacked` batches wait: then the rollout waits too.
//!
//! **Where each job lives**: this file holds the options, the errors, the counters, the
//! connection and `run_actor`, which wires the rest: `spool.rs` (the batches on disk),
//! `rollout.rs` (the games and the sealing of batches), `delivery.rs` (the push stream),
//! `weights.rs` (the weight subscription).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use prost::Message;
use tonic::transport::Channel;

use hexgait_agents::buffer::{Experience, ExperienceBounds, ExperienceShape};
use hexgait_agents::checkpoint::CheckpointMeta;
use hexgait_agents::policy::ActingPolicy;
use hexgait_agents::rollout::ThreadedTfm;
use hexgait_agents::steps::{actor_salt, ActingStep, RunStart};
use hexgait_agents::AgentError;
use hexgait_core::game::FeasibilityOracle;
use hexgait_core::terrain::Terrain;
use hexgait_proto::client::{endpoint_for, Backoff, ClientTls, TokenHeader};
use hexgait_proto::v1 as pb;
use hexgait_proto::weights::{Reassembler, Weights};
use hexgait_proto::wire::{encode_batch, validate_batch, BatchShape, MAX_MESSAGE_BYTES};

/// How an actor runs.
#[derive(derive_more::Debug, Clone)]
pub struct ActorOptions {
    /// The learner's address (`HOST:PORT` or a URI).
    pub learner: String,
    /// This actor's id (stable across restarts: it names the spool and the sequence stream).
    pub id: String,
    /// Games stepped together.
    pub envs: usize,
    /// Transitions per batch.
    pub batch: usize,
    /// Batches that may wait for acknowledgement before the rollout waits.
    pub max_unacked: usize,
    /// Bearer token.
    #[debug("{}", hexgait_proto::client::redacted(token))]
    pub token: Option<String>,
    /// Spool folder (batches not yet acknowledged); `spool/<id>/` below it.
    pub spool: PathBuf,
    /// Solver threads of the in-process TFM pool (when `tfm_workers` is `None`).
    pub tfm_threads: usize,
    /// TFM worker processes over iceoryx2 to use instead of in-process threads.
    pub tfm_workers: Option<hexgait_tfm_worker::PoolOptions>,
    /// Stop after this many transitions (`None`: until stopped).
    pub max_transitions: Option<u64>,
    /// Mixed into the run seed for this actor's streams
    /// ([`hexgait_agents::steps::StreamSeeds`]); `None`: a hash of the id
    /// ([`hexgait_agents::steps::actor_salt`]). Salt 0 plays the single-process trainer's streams.
    pub stream_salt: Option<u64>,
    /// TLS to the learner (`None`: plain text).
    pub tls: Option<ClientTls>,
}

/// What went wrong in an actor.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ActorError {
    /// The rollout failed.
    #[error(transparent)]
    Agent(#[from] AgentError),
    /// The spool could not be read or written.
    #[error("spool {path}: {source}")]
    Spool {
        /// The file.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// The learner's address, TLS or token is unusable.
    #[error(transparent)]
    Client(#[from] hexgait_proto::client::ClientError),
    /// The learner's description of the run is unusable.
    #[error("the learner's run: {0}")]
    Run(String),
    /// `--batch` is more than one message can carry for this run's transitions.
    #[error(
        "--batch {batch}: a batch of this run's transitions ({bytes} bytes each) would not fit \
         in one message; use --batch {max} or less"
    )]
    BatchTooLarge {
        /// As asked.
        batch: usize,
        /// Bytes of one transition.
        bytes: usize,
        /// The largest that fits.
        max: usize,
    },
    /// The learner refused a batch (a bug, a version mismatch, or its sequence number used
    /// before for another batch: it will not accept it later).
    #[error("the learner refused batch {sequence}: {message}")]
    Refused {
        /// The batch.
        sequence: u64,
        /// The learner's message.
        message: String,
    },
}

mod delivery;
mod rollout;
mod spool;
mod weights;

use delivery::deliver;
pub use delivery::ID_IN_USE_PATIENCE;
pub use rollout::batch_of;
use rollout::rollout;
pub use spool::Spool;
use weights::follow_weights;

/// Counters of an actor.
#[derive(Debug, Default)]
pub struct ActorCounters {
    /// Transitions the rollout made.
    pub transitions: AtomicU64,
    /// Transitions the learner acknowledged (new, not duplicates).
    pub acknowledged: AtomicU64,
    /// Batches acknowledged as duplicates (resends of what was stored already).
    pub duplicates: AtomicU64,
    /// The policy version acted with.
    pub policy_version: AtomicU64,
    /// Reconnections to the learner.
    pub reconnects: AtomicU64,
}

/// A connected client with the token.
pub type LearnerClient = pb::learner_client::LearnerClient<
    tonic::service::interceptor::InterceptedService<Channel, TokenHeader>,
>;

/// Connects to the learner, retrying with backoff until `stop` is set.
pub async fn connect(
    addr: &str,
    token: Option<&str>,
    tls: Option<&ClientTls>,
    stop: &AtomicBool,
) -> Result<LearnerClient, ActorError> {
    let header = TokenHeader::new(token)?;
    let mut backoff = Backoff::new();
    loop {
        let ch = endpoint_for(addr, tls)?;
        match ch.connect().await {
            Ok(ch) => {
                return Ok(
                    pb::learner_client::LearnerClient::with_interceptor(ch, header)
                        .max_decoding_message_size(MAX_MESSAGE_BYTES)
                        .max_encoding_message_size(MAX_MESSAGE_BYTES),
                )
            }
            Err(e) => {
                if stop.load(Ordering::SeqCst) {
                    return Err(ActorError::Run(format!("stopped before connecting: {e}")));
                }
                let wait = backoff.next_wait();
                tracing::info!("learner at {addr} not reachable ({e}); retrying in {wait:?}");
                tokio::time::sleep(wait).await;
            }
        }
    }
}

/// Asks the learner for its run.
pub async fn describe(c: &mut LearnerClient) -> Result<CheckpointMeta, ActorError> {
    let d = c
        .describe(pb::DescribeRequest {})
        .await
        .map_err(|s| ActorError::Run(format!("Describe: {:?}: {}", s.code(), s.message())))?
        .into_inner();
    serde_json::from_str(&d.checkpoint_json).map_err(|e| ActorError::Run(e.to_string()))
}

/// What the delivery task and the rollout share.
#[derive(Debug)]
struct Outbox {
    spool: Mutex<Spool>,
    wake: tokio::sync::Notify,
    space: std::sync::Condvar,
    space_lock: Mutex<()>,
    /// Set once the rollout has returned: no batch comes after it. Delivery ends on this with
    /// the spool empty, not on `stop`: a stopping rollout still seals its last, partial batch
    /// after `stop` is set, and that batch is delivered too.
    sealed: AtomicBool,
}

/// Runs an actor until `stop` is set (or its budget is used), then delivers what is spooled
/// (giving up after `drain` when the learner is gone; the spool keeps it for the next run).
pub async fn run_actor(
    opts: ActorOptions,
    stop: Arc<AtomicBool>,
    counters: Arc<ActorCounters>,
    drain: Duration,
) -> Result<(), ActorError> {
    let mut client = connect(
        &opts.learner,
        opts.token.as_deref(),
        opts.tls.as_ref(),
        &stop,
    )
    .await?;
    let meta = describe(&mut client).await?;
    let spool = Spool::open(&opts.spool.join(&opts.id))?;
    tracing::info!(
        "actor {}: {} on {}/{}, {} batches to resend, next sequence {}",
        opts.id,
        meta.method,
        meta.field.env,
        meta.field.piles,
        spool.len(),
        spool.next_sequence()
    );
    let outbox = Arc::new(Outbox {
        spool: Mutex::new(spool),
        wake: tokio::sync::Notify::new(),
        space: std::sync::Condvar::new(),
        space_lock: Mutex::new(()),
        sealed: AtomicBool::new(false),
    });
    let newest: Arc<Mutex<Option<Arc<Weights>>>> = Arc::new(Mutex::new(None));
    let weights_task = tokio::spawn(follow_weights(
        client.clone(),
        opts.id.clone(),
        newest.clone(),
        stop.clone(),
    ));
    let delivery = {
        let (client, opts, outbox, stop, counters) = (
            client.clone(),
            opts.clone(),
            outbox.clone(),
            stop.clone(),
            counters.clone(),
        );
        tokio::spawn(async move {
            let r = deliver(client, opts, outbox, counters).await;
            if let Err(e) = &r {
                // Delivery cannot go on: the rollout must stop too, not wait for room forever.
                tracing::error!("delivery stopped: {e}");
                stop.store(true, Ordering::SeqCst);
            }
            r
        })
    };
    let rollout = {
        let (opts, outbox, stop, counters) =
            (opts.clone(), outbox.clone(), stop.clone(), counters.clone());
        tokio::task::spawn_blocking(move || {
            rollout(&opts, &meta, &outbox, &newest, &stop, &counters)
        })
    };
    let rolled = rollout
        .await
        .map_err(|e| ActorError::Run(format!("the rollout thread failed: {e}")))?;
    stop.store(true, Ordering::SeqCst);
    outbox.sealed.store(true, Ordering::SeqCst);
    outbox.wake.notify_one();
    // Deliver what is left, for at most `drain`.
    let delivered = tokio::time::timeout(drain, delivery).await;
    weights_task.abort();
    rolled?;
    match delivered {
        Ok(Ok(r)) => r,
        Ok(Err(e)) => Err(ActorError::Run(format!("the delivery task failed: {e}"))),
        Err(_) => {
            tracing::warn!("learner unreachable at exit; the spool keeps the undelivered batches");
            Ok(())
        }
    }
}

// The tests' scratch folders, one copy for every crate (the root crate's `tests/common`).
#[cfg(test)]
#[path = "../../tests/common/scratch.rs"]
mod scratch;

#[cfg(test)]
mod tests {
    use super::*;

    use crate::scratch;

    #[test]
    fn a_batch_larger_than_one_message_is_refused_naming_the_largest_that_fits() {
        let wide = BatchShape::new("hybrid-masac", 6, 400, 3, 2);
        let max = wide.max_batch();
        rollout::batch_fits(max, &wide).unwrap();
        let e = rollout::batch_fits(max + 1, &wide).unwrap_err();
        assert!(
            e.to_string()
                .contains(&format!("use --batch {max} or less")),
            "{e}"
        );
    }

    #[test]
    fn an_unreadable_spool_file_is_moved_aside_and_its_sequence_is_not_reused() {
        let d = scratch::Scratch::new("spool-damaged");
        drop(Spool::open(&d).unwrap());
        std::fs::write(d.join("batch-00000007.pb"), b"\xff\xff not a batch").unwrap();
        let sut = Spool::open(&d).unwrap();
        assert!(sut.is_empty());
        assert!(sut.next_sequence() >= 8, "{}", sut.next_sequence());
        assert!(!d.join("batch-00000007.pb").exists(), "left in the spool");
        let kept = d.join(spool::DAMAGED_DIR).join("batch-00000007.pb");
        assert_eq!(
            std::fs::read(&kept).unwrap(),
            b"\xff\xff not a batch",
            "the damaged file is kept as it was"
        );
        drop(sut);
        // Reopened: nothing to move again, and the number stays taken (the next-sequence file).
        let again = Spool::open(&d).unwrap();
        assert!(again.next_sequence() >= 8);
    }

    #[test]
    fn a_spool_keeps_unacknowledged_batches_and_the_next_sequence_across_reopening() {
        let d = scratch::Scratch::new("spool");
        let mut sut = Spool::open(&d).unwrap();
        assert_eq!(sut.next_sequence(), 0);
        for seq in 0..3 {
            sut.add(pb::TransitionBatch {
                actor_id: "a".into(),
                sequence: seq,
                count: 1,
                ..Default::default()
            })
            .unwrap();
        }
        sut.acknowledged(1).unwrap();
        drop(sut);
        let sut = Spool::open(&d).unwrap();
        let left: Vec<u64> = sut.batches().map(|b| b.sequence).collect();
        assert_eq!(left, vec![0, 2]);
        assert_eq!(sut.next_sequence(), 3);
        // With every batch acknowledged the next sequence still goes on.
        let mut sut = sut;
        sut.acknowledged(0).unwrap();
        sut.acknowledged(2).unwrap();
        drop(sut);
        assert_eq!(Spool::open(&d).unwrap().next_sequence(), 3);
    }
}
