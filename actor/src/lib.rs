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

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use prost::Message;
use tonic::transport::Channel;

use hexgait_agents::buffer::{Experience, ExperienceBounds, ExperienceShape};
use hexgait_agents::policy::ActingPolicy;
use hexgait_agents::rollout::ThreadedTfm;
use hexgait_agents::steps::{actor_salt, ActingStep, RunStart};
use hexgait_agents::train::CheckpointMeta;
use hexgait_agents::AgentError;
use hexgait_core::game::FeasibilityOracle;
use hexgait_core::terrain::Terrain;
use hexgait_proto::client::{endpoint_for, Backoff, ClientTls, TokenHeader};
use hexgait_proto::v1 as pb;
use hexgait_proto::weights::{Reassembler, Weights};
use hexgait_proto::wire::{encode_batch, validate_batch, BatchShape, Row, MAX_MESSAGE_BYTES};

/// How an actor runs.
#[derive(Debug, Clone)]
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
    /// ([`hexgait_agents::train::StreamSeeds`]); `None`: a hash of the id
    /// ([`hexgait_agents::train::actor_salt`]). Salt 0 plays the single-process trainer's streams.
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

fn spool_err(path: &Path) -> impl FnOnce(std::io::Error) -> ActorError + '_ {
    move |source| ActorError::Spool {
        path: path.to_path_buf(),
        source,
    }
}

/// The batches written and not yet acknowledged, on disk and in memory.
#[derive(Debug)]
pub struct Spool {
    dir: PathBuf,
    pending: BTreeMap<u64, pb::TransitionBatch>,
    next: u64,
    incarnation: u64,
}

/// A new spool's incarnation: from the clock and the process, never 0 (0 is "not said").
fn new_incarnation() -> u64 {
    hexgait_agents::checkpoint::clock_id().max(1)
}

impl Spool {
    /// Opens `dir`, reading the batches a previous run left.
    pub fn open(dir: &Path) -> Result<Self, ActorError> {
        std::fs::create_dir_all(dir).map_err(spool_err(dir))?;
        let mut pending = BTreeMap::new();
        // A missing `next` is a new spool; an unreadable one must not restart the numbering
        // (the learner would take the new batches for duplicates).
        let next_path = dir.join("next");
        let mut next = match std::fs::read_to_string(&next_path) {
            Ok(t) => t.trim().parse::<u64>().map_err(|e| ActorError::Spool {
                path: next_path.clone(),
                source: std::io::Error::new(std::io::ErrorKind::InvalidData, e),
            })?,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => 0,
            Err(e) => return Err(spool_err(&next_path)(e)),
        };
        for e in std::fs::read_dir(dir).map_err(spool_err(dir))? {
            let e = e.map_err(spool_err(dir))?;
            let name = e.file_name().to_string_lossy().to_string();
            let Some(seq) = name
                .strip_prefix("batch-")
                .and_then(|s| s.strip_suffix(".pb"))
                .and_then(|s| s.parse::<u64>().ok())
            else {
                continue;
            };
            let bytes = std::fs::read(e.path()).map_err(spool_err(&e.path()))?;
            match pb::TransitionBatch::decode(bytes.as_slice()) {
                Ok(b) if b.sequence == seq => {
                    next = next.max(seq + 1);
                    pending.insert(seq, b);
                }
                // A file cut short by a crash before its rename cannot be here (renamed only
                // when complete); anything else unreadable is skipped with a warning.
                _ => tracing::warn!("spool file {} is unreadable; skipped", e.path().display()),
            }
        }
        // The incarnation: a new spool draws one (so an actor whose spool was lost does not
        // reuse the numbers of its previous life); a spool from before incarnations keeps 0.
        let inc_path = dir.join("incarnation");
        let incarnation = match std::fs::read_to_string(&inc_path) {
            Ok(t) => t.trim().parse::<u64>().map_err(|e| ActorError::Spool {
                path: inc_path.clone(),
                source: std::io::Error::new(std::io::ErrorKind::InvalidData, e),
            })?,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                if next == 0 && pending.is_empty() {
                    let n = new_incarnation();
                    let tmp = dir.join("incarnation.tmp");
                    std::fs::write(&tmp, n.to_string())
                        .and_then(|()| std::fs::File::open(&tmp)?.sync_all())
                        .and_then(|()| std::fs::rename(&tmp, &inc_path))
                        .and_then(|()| std::fs::File::open(dir)?.sync_all())
                        .map_err(spool_err(&inc_path))?;
                    n
                } else {
                    0
                }
            }
            Err(e) => return Err(spool_err(&inc_path)(e)),
        };
        Ok(Self {
            dir: dir.to_path_buf(),
            pending,
            next,
            incarnation,
        })
    }

    /// The spool's incarnation (0: a spool from before incarnations).
    pub fn incarnation(&self) -> u64 {
        self.incarnation
    }

    /// The next sequence number.
    pub fn next_sequence(&self) -> u64 {
        self.next
    }

    /// Batches waiting.
    pub fn len(&self) -> usize {
        self.pending.len()
    }

    /// Whether nothing waits.
    pub fn is_empty(&self) -> bool {
        self.pending.is_empty()
    }

    /// Writes a sealed batch (its sequence is the next one) durably.
    pub fn add(&mut self, b: pb::TransitionBatch) -> Result<(), ActorError> {
        use std::io::Write;
        let seq = b.sequence;
        let path = self.dir.join(format!("batch-{seq:016}.pb"));
        let tmp = self.dir.join(format!("batch-{seq:016}.tmp"));
        let mut f = std::fs::File::create(&tmp).map_err(spool_err(&tmp))?;
        f.write_all(&b.encode_to_vec()).map_err(spool_err(&tmp))?;
        f.sync_all().map_err(spool_err(&tmp))?;
        std::fs::rename(&tmp, &path).map_err(spool_err(&path))?;
        self.next = seq + 1;
        let next = self.dir.join("next");
        let ntmp = self.dir.join("next.tmp");
        let mut nf = std::fs::File::create(&ntmp).map_err(spool_err(&ntmp))?;
        nf.write_all(self.next.to_string().as_bytes())
            .and_then(|_| nf.sync_all())
            .map_err(spool_err(&ntmp))?;
        std::fs::rename(&ntmp, &next).map_err(spool_err(&next))?;
        std::fs::File::open(&self.dir)
            .and_then(|d| d.sync_all())
            .map_err(spool_err(&self.dir))?;
        self.pending.insert(seq, b);
        Ok(())
    }

    /// Drops an acknowledged batch.
    pub fn acknowledged(&mut self, seq: u64) -> Result<(), ActorError> {
        if self.pending.remove(&seq).is_some() {
            let path = self.dir.join(format!("batch-{seq:016}.pb"));
            std::fs::remove_file(&path).map_err(spool_err(&path))?;
        }
        Ok(())
    }

    /// The waiting batches in order.
    pub fn batches(&self) -> impl Iterator<Item = &pb::TransitionBatch> {
        self.pending.values()
    }
}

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
            let r = deliver(client, opts, outbox, stop.clone(), counters).await;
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

/// Keeps `newest` at the learner's newest weights, reconnecting as needed.
async fn follow_weights(
    mut client: LearnerClient,
    id: String,
    newest: Arc<Mutex<Option<Arc<Weights>>>>,
    stop: Arc<AtomicBool>,
) {
    let mut backoff = Backoff::new();
    while !stop.load(Ordering::SeqCst) {
        let have = newest
            .lock()
            .ok()
            .and_then(|w| w.as_ref().map(|w| w.version))
            .unwrap_or(0);
        let req = pb::SubscribeWeightsRequest {
            actor_id: id.clone(),
            have_version: have,
        };
        match client.subscribe_weights(req).await {
            Ok(s) => {
                backoff.reset();
                let mut s = s.into_inner();
                let mut re = Reassembler::default();
                while let Ok(Some(chunk)) = s.message().await {
                    match re.push(chunk) {
                        Ok(Some(w)) => {
                            if let Ok(mut n) = newest.lock() {
                                *n = Some(Arc::new(w));
                            }
                        }
                        Ok(None) => {}
                        Err(e) => tracing::warn!("weights: {e}"),
                    }
                }
            }
            Err(e) => tracing::debug!("SubscribeWeights: {e}"),
        }
        backoff.wait().await;
    }
}

/// How long an actor waits for its id to be freed (the learner's `ABORTED`: another stream holds
/// it) before it stops: longer than a learner takes to drop the stream of a process that is gone
/// (about 40 s, its keepalive window).
pub const ID_IN_USE_PATIENCE: Duration = Duration::from_secs(90);

/// Sends spooled batches and takes acknowledgements, reconnecting and resending on failure.
async fn deliver(
    mut client: LearnerClient,
    opts: ActorOptions,
    outbox: Arc<Outbox>,
    stop: Arc<AtomicBool>,
    counters: Arc<ActorCounters>,
) -> Result<(), ActorError> {
    let mut backoff = Backoff::new();
    // When the learner first said this actor's id is in use by another stream (reset by an
    // acknowledgement).
    let mut aborted_since: Option<std::time::Instant> = None;
    loop {
        let (tx, rx) = tokio::sync::mpsc::channel::<pb::TransitionBatch>(opts.max_unacked.max(1));
        let resp = client
            .push_transitions(tokio_stream::wrappers::ReceiverStream::new(rx))
            .await;
        let mut acks = match resp {
            Ok(r) => r.into_inner(),
            Err(s) => {
                let wait = backoff.next_wait();
                tracing::info!("PushTransitions: {}; retrying in {wait:?}", s.message());
                if stop.load(Ordering::SeqCst)
                    && outbox.spool.lock().map(|s| s.is_empty()).unwrap_or(true)
                {
                    return Ok(());
                }
                tokio::time::sleep(wait).await;
                counters.reconnects.fetch_add(1, Ordering::Relaxed);
                continue;
            }
        };
        // The backoff is reset by an acknowledgement, not by an open stream: a learner that
        // opens streams and refuses what comes on them (a full disk) is not sent the whole spool
        // again at the shortest wait.
        // Everything spooled goes (again) first, in order; then new batches as they come.
        let mut sent_upto: Option<u64> = None;
        let result: Result<bool, tonic::Status> = loop {
            let to_send: Vec<pb::TransitionBatch> = outbox
                .spool
                .lock()
                .map(|s| {
                    s.batches()
                        .filter(|b| sent_upto.is_none_or(|u| b.sequence > u))
                        .cloned()
                        .collect()
                })
                .unwrap_or_default();
            for b in to_send {
                sent_upto = Some(b.sequence);
                if tx.send(b).await.is_err() {
                    break;
                }
            }
            let empty = outbox.spool.lock().map(|s| s.is_empty()).unwrap_or(true);
            if stop.load(Ordering::SeqCst) && empty {
                break Ok(true);
            }
            tokio::select! {
                _ = outbox.wake.notified() => {},
                _ = tokio::time::sleep(Duration::from_millis(200)) => {},
                ack = acks.message() => match ack {
                    Ok(Some(a)) => {
                        backoff.reset();
                        aborted_since = None;
                        let mut s = match outbox.spool.lock() {
                            Ok(s) => s,
                            Err(_) => break Ok(true),
                        };
                        s.acknowledged(a.sequence)?;
                        drop(s);
                        if a.duplicate {
                            counters.duplicates.fetch_add(1, Ordering::Relaxed);
                        } else {
                            counters.acknowledged.fetch_add(u64::from(a.accepted), Ordering::Relaxed);
                        }
                        let _g = outbox.space_lock.lock();
                        outbox.space.notify_all();
                    }
                    Ok(None) => break Err(tonic::Status::unavailable("the learner closed the stream")),
                    Err(s) => break Err(s),
                },
            }
        };
        match result {
            Ok(_) => return Ok(()),
            Err(s)
                if matches!(
                    s.code(),
                    tonic::Code::InvalidArgument | tonic::Code::FailedPrecondition
                ) =>
            {
                return Err(ActorError::Refused {
                    sequence: sent_upto.unwrap_or(0),
                    message: s.message().into(),
                })
            }
            Err(s) if s.code() == tonic::Code::Aborted => {
                // The id is held by another stream (another process, or this one's previous life
                // whose stream the learner has not dropped yet): it may pass, so the actor waits
                // with backoff, and stops only if it lasts ID_IN_USE_PATIENCE.
                let since = *aborted_since.get_or_insert_with(std::time::Instant::now);
                if since.elapsed() >= ID_IN_USE_PATIENCE {
                    return Err(ActorError::Refused {
                        sequence: sent_upto.unwrap_or(0),
                        message: format!(
                            "{} (still so after {:?})",
                            s.message(),
                            ID_IN_USE_PATIENCE
                        ),
                    });
                }
                tracing::warn!("{}; retrying", s.message());
                counters.reconnects.fetch_add(1, Ordering::Relaxed);
                backoff.wait().await;
            }
            Err(s) => {
                tracing::info!("the learner stream ended ({}); reconnecting", s.message());
                counters.reconnects.fetch_add(1, Ordering::Relaxed);
                backoff.wait().await;
            }
        }
    }
}

/// The rollout thread: steps the games, seals batches into the spool.
fn rollout(
    opts: &ActorOptions,
    meta: &CheckpointMeta,
    outbox: &Outbox,
    newest: &Mutex<Option<Arc<Weights>>>,
    stop: &Arc<AtomicBool>,
    counters: &ActorCounters,
) -> Result<(), ActorError> {
    let method = meta.method;
    let terrain = Arc::new(Terrain::from_data(meta.terrain.clone()).map_err(AgentError::from)?);
    // The actor's own streams: the trainer's, mixed with its salt (a hash of its id by default).
    // A restarted actor (its spool already past batch 0) must not replay its previous life's
    // episodes: the batches it has sealed are mixed in (nothing on a first start).
    let salt = opts.stream_salt.unwrap_or_else(|| actor_salt(&opts.id));
    let life = outbox.spool.lock().map_or(0, |s| s.next_sequence());
    // The trainer's acting step and warm-up rule: a run the learner has not updated yet plays
    // its first `warmup` transitions at random, then the policy the learner published.
    let mut acting = ActingStep::new(
        meta,
        &terrain,
        opts.envs.max(1),
        RunStart::of(meta),
        salt ^ life.wrapping_mul(0x9e37_79b9_7f4a_7c15),
    )?;
    let tfm = meta
        .model
        .build_tfm(method.gait())
        .map_err(AgentError::from)?;
    // Made on this thread: iceoryx2's ports stay on the thread that made them.
    let mut oracle: Box<dyn FeasibilityOracle> = match &opts.tfm_workers {
        None => Box::new(ThreadedTfm::new(tfm, opts.tfm_threads)),
        Some(pool) => Box::new(
            hexgait_tfm_worker::TfmPool::new(&tfm, pool.clone())
                .map_err(|e| ActorError::Run(format!("the TFM worker pool: {e}")))?
                .with_stop(stop.clone()),
        ),
    };
    let sealer = Sealer {
        opts,
        run_id: &meta.run_id,
        method,
        shape: ExperienceShape::of(method, &meta.model.game),
        bounds: ExperienceBounds::of(&meta.model.game, &terrain, meta.agent.sac.n_step),
        outbox,
        stop,
    };
    let mut policy = ActingPolicy::new(
        method.net_shape(&meta.model.game),
        &meta.agent.sac,
        tch::Device::Cpu,
    )?;
    let mut rows: Vec<Experience> = Vec::with_capacity(opts.batch);
    let mut episodes = Vec::new();
    let mut made = 0u64;
    loop {
        let ending = stop.load(Ordering::SeqCst) || opts.max_transitions.is_some_and(|m| made >= m);
        if ending {
            // What is left goes out as a last, shorter batch.
            if !rows.is_empty() {
                sealer.seal(&policy, &mut rows, &mut episodes)?;
            }
            return Ok(());
        }
        let latest = newest.lock().ok().and_then(|w| w.clone());
        if let Some(w) = latest.filter(|w| w.version != policy.version()) {
            policy.load_weights(w.version, &w.bytes)?;
            counters.policy_version.store(w.version, Ordering::Relaxed);
        }
        if !acting.acts_randomly() && policy.version() == 0 {
            // The warm-up is over and no weights have come yet (the learner publishes its
            // first version as soon as it starts).
            std::thread::sleep(Duration::from_millis(20));
            continue;
        }
        let steps = match acting.step(policy.as_ref(), oracle.as_mut()) {
            Ok(steps) => steps,
            // Told to stop while the TFM workers had not answered: the step is dropped whole
            // (none of its transitions was made); what was made goes out.
            Err(_) if stop.load(Ordering::SeqCst) => continue,
            Err(e) => return Err(e.into()),
        };
        for s in steps {
            if let (Some(r), Some(end)) = (s.finished, s.end) {
                episodes.push(pb::EpisodeSummary {
                    steps: r.steps as u32,
                    distance_mm: r.distance_mm,
                    total_reward: r.total_reward.unwrap_or(0.0),
                    success: r.success,
                    remaining_mm: end.remaining_mm,
                    feasible_share: end.feasible_share,
                });
            }
            rows.extend(s.experiences);
            made += 1;
            counters.transitions.fetch_add(1, Ordering::Relaxed);
            if rows.len() >= opts.batch {
                sealer.seal(&policy, &mut rows, &mut episodes)?;
            }
        }
    }
}

/// The wire shape of `method`'s batches with the run's bounds (what the learner checks).
fn wire_shape(
    method: hexgait_agents::Method,
    s: ExperienceShape,
    b: ExperienceBounds,
) -> BatchShape<'static> {
    BatchShape::new(method.name(), s.agents, s.obs, s.action, s.options)
        .with_bounds(b.obs, b.reward, b.max_steps)
        .with_target_radius_mm(b.target_radius_mm)
}

/// The batch of `rows` (experiences of `method` of `shape`) that the actor `id` sends as its
/// `sequence`th ([`hexgait_proto::wire::encode_batch`]).
pub fn batch_of(
    id: &str,
    sequence: u64,
    (method, shape): (hexgait_agents::Method, ExperienceShape),
    policy_version: u64,
    rows: &[Experience],
    episodes: Vec<pb::EpisodeSummary>,
) -> pb::TransitionBatch {
    encode_batch(
        id,
        sequence,
        BatchShape::new(
            method.name(),
            shape.agents,
            shape.obs,
            shape.action,
            shape.options,
        ),
        policy_version,
        rows.iter().map(|e| Row {
            obs: &e.obs,
            next_obs: &e.next_obs,
            action: &e.action,
            reward: &e.reward,
            option: &e.option,
            terminal: e.terminal,
        }),
        episodes,
    )
}

/// Seals the rollout's rows into the spool's next batch.
struct Sealer<'a> {
    opts: &'a ActorOptions,
    /// The run the batches are played for (the learner's `run_id`).
    run_id: &'a str,
    method: hexgait_agents::Method,
    shape: ExperienceShape,
    bounds: ExperienceBounds,
    outbox: &'a Outbox,
    stop: &'a AtomicBool,
}

impl Sealer<'_> {
    /// Waits for room in the spool (unless stopping), then seals `rows` and `episodes`, played
    /// by `policy`, into the next batch and wakes the delivery.
    fn seal(
        &self,
        policy: &ActingPolicy,
        rows: &mut Vec<Experience>,
        episodes: &mut Vec<pb::EpisodeSummary>,
    ) -> Result<(), ActorError> {
        let Self {
            opts,
            run_id,
            method,
            shape,
            bounds,
            outbox,
            stop,
        } = *self;
        // Wait for room (bounded unacknowledged batches), unless stopping.
        loop {
            let full = outbox
                .spool
                .lock()
                .map(|s| s.len() >= opts.max_unacked.max(1))
                .unwrap_or(false);
            if !full || stop.load(Ordering::SeqCst) {
                break;
            }
            let g = outbox
                .space_lock
                .lock()
                .map_err(|_| ActorError::Run("lock".into()))?;
            let _ = outbox.space.wait_timeout(g, Duration::from_millis(100));
        }
        let mut s = outbox
            .spool
            .lock()
            .map_err(|_| ActorError::Run("the spool lock is poisoned".into()))?;
        let mut b = batch_of(
            &opts.id,
            s.next_sequence(),
            (method, shape),
            policy.version(),
            rows,
            std::mem::take(episodes),
        );
        b.incarnation = s.incarnation();
        b.run_id = run_id.to_string();
        // A batch the learner would refuse must not enter the spool (it would be refused forever).
        validate_batch(&b, wire_shape(method, shape, bounds)).map_err(|message| {
            ActorError::Refused {
                sequence: b.sequence,
                message: format!("made an invalid batch: {message}"),
            }
        })?;
        s.add(b)?;
        drop(s);
        rows.clear();
        outbox.wake.notify_one();
        Ok(())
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
