//! The learner process: one replay buffer, the updates, the weight broadcast, the `Learner` and
//! `Planner` services.
//!
//! Three parts, joined by channels:
//! - **gRPC handlers** (tokio): validate each incoming batch ([`validate_batch`]) and hand it to
//!   the writer with a one-shot for its acknowledgement; acknowledgements go back in order.
//! - **Writer thread**: takes every batch waiting (a group), appends the new ones to the
//!   [`ReplayLog`] with one `fsync`, acknowledges the group, then passes the new batches on. An
//!   acknowledgement therefore always means durable, and a batch sent twice is stored once.
//!   While the learner would owe more than `train.max_owed_updates` updates the writer waits
//!   before taking the next group: actors then wait for acknowledgements, so the update-to-data
//!   ratio holds whatever the number of actors. It asks the trainer's own [`RateLimiter`]
//!   (shared, [`RateLimiter::insert_allowed`]), which governs both sides as Reverb's does.
//! - **Trainer thread** (libtorch): the run's learning step ([`LearningStep`], the one the
//!   single-process trainer calls): it inserts each batch into the replay buffer, asks the
//!   [`RateLimiter`] for updates and does them, runs the periodic evaluation; the thread publishes
//!   the policy every `publish_every` updates (newest wins, `tokio::sync::watch`) and writes a
//!   checkpoint every `checkpoint_secs` and at the end (the same checkpoint as `hexgait train`).
//!
//! **Restart** (`--resume`): the checkpoint gives the networks, optimiser state and counters; the
//! replay log refills the buffer, and the records after the checkpoint's
//! `replay_log_records` are counted again (transitions, episodes), so the counters match the log.
//! Updates done after the last checkpoint are lost with the process; the policy version goes on
//! from the checkpoint's.
//!
//! **Where each job lives**: this file holds what the parts share (the options, the state the
//! handlers and threads share, the process and service types, the errors); `process.rs` opens
//! the run and starts and stops the threads, `writer.rs` is the writer thread, `trainer.rs` the
//! trainer thread, `service.rs` the gRPC handlers.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::pin::Pin;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{mpsc, Arc, Mutex};
use std::time::{Duration, Instant};

use tokio_stream::wrappers::ReceiverStream;
use tokio_stream::Stream;
use tonic::{Request, Response, Status, Streaming};

use hexgait_agents::buffer::{ExperienceBounds, ExperienceShape};
use hexgait_agents::checkpoint::{new_run, resume_run, Loaded};
use hexgait_agents::config::AgentConfig;
use hexgait_agents::limiter::RateLimiter;
use hexgait_agents::policy::ActingPolicy;
use hexgait_agents::rollout::EpisodeEnd;
use hexgait_agents::steps::{lock_limiter, LearningStep, RunStart};
use hexgait_agents::{AgentError, Method};
use hexgait_core::metrics::EpisodeRecord;
use hexgait_core::terrain::Terrain;
use hexgait_core::ModelConfig;
use hexgait_proto::v1 as pb;
use hexgait_proto::weights::{chunks, Weights};
use hexgait_proto::wire::{validate_batch, BatchShape, DecodedBatch, MAX_ACTOR_ID};

use crate::replay_log::{Appended, LogError, LogOptions, ReplayLog};
use crate::weights::{self, WeightsRx, WeightsTx};

/// How the learner runs (besides the run's own configuration).
#[derive(Debug, Clone)]
pub struct LearnerOptions {
    /// Run folder: checkpoint, curve, `replay/` log.
    pub out: PathBuf,
    /// Updates between two published policy versions.
    pub publish_every: u64,
    /// The replay log's settings.
    pub log: LogOptions,
    /// Updates after which the learner stops by itself (`None`: until told).
    pub max_updates: Option<u64>,
    /// Fault injection for tests: the weights become NaN after this update
    /// ([`LearningStep::diverge_at`]).
    pub fault_diverge_at: Option<u64>,
    /// With [`Self::fault_diverge_at`]: every time the run reaches that update, not once.
    pub fault_diverge_repeats: bool,
}

impl LearnerOptions {
    /// Defaults for a run folder.
    pub fn new(out: &Path) -> Self {
        Self {
            out: out.to_path_buf(),
            publish_every: 25,
            log: LogOptions::default(),
            max_updates: None,
            fault_diverge_at: None,
            fault_diverge_repeats: false,
        }
    }
}

/// A new run or the one in the folder.
#[derive(Debug, Clone)]
#[allow(clippy::large_enum_variant)] // made once per process
pub enum RunOpening {
    /// A new run.
    New {
        /// The method.
        method: Method,
        /// Model parameters.
        model: ModelConfig,
        /// Learner and schedule.
        agent: AgentConfig,
        /// The field (with a `family`, its field 0).
        terrain: Arc<Terrain>,
        /// The family of fields to train over, if any (`--fields N`).
        family: Option<hexgait_core::terrain::FieldFamily>,
        /// The run seed.
        seed: u64,
    },
    /// The run saved in the folder.
    Resume,
}

/// What the learner reports ([`pb::StatusReply`]'s fields).
pub type StatusSnapshot = pb::StatusReply;

/// State the gRPC handlers share with the threads.
#[derive(Debug)]
struct LearnerState {
    status: Mutex<StatusSnapshot>,
    actors: Mutex<HashMap<String, OpenActor>>,
    /// Transitions durably stored (the writer counts them when it acknowledges).
    received: AtomicU64,
    /// Updates done (the trainer counts them).
    updates: AtomicU64,
    stop: AtomicBool,
    failed: Mutex<Option<String>>,
    /// Why the writer refuses batches now (the log could not store the last group: a full
    /// disk); cleared by the next group stored.
    log_refusing: Mutex<Option<String>>,
    /// Why the newest checkpoint could not be written (the previous one is kept); cleared by
    /// the next one written.
    save_failing: Mutex<Option<String>>,
    /// Log records the newest durable checkpoint counts (what retention may remove).
    checkpointed: AtomicU64,
    /// Bytes of the log's segments on disk and records retention removed (the writer's).
    log_bytes: AtomicU64,
    log_retired: AtomicU64,
    /// Ends the handlers' streams when the learner stops (so the server can close).
    closing: tokio::sync::watch::Sender<bool>,
}

impl LearnerState {
    /// The trainer's last snapshot with the live counters: connected actors, transitions
    /// acknowledged, and the version the broadcast holds (not the trainer's last view of it).
    fn snapshot(&self, weights: &WeightsRx) -> StatusSnapshot {
        let mut s = self.status.lock().map(|s| s.clone()).unwrap_or_default();
        if let Ok(open) = self.actors.lock() {
            s.actors_connected = open.len() as u32;
            for a in &mut s.actors {
                a.connected = open.contains_key(&a.actor_id);
            }
        }
        s.transitions_received = self.received.load(Ordering::SeqCst);
        s.policy_version = weights.borrow().as_ref().map_or(0, |w| w.version);
        s.storage_error = [&self.log_refusing, &self.save_failing]
            .iter()
            .filter_map(|m| m.lock().ok().and_then(|e| e.clone()))
            .collect::<Vec<_>>()
            .join("; ");
        s.replay_log_bytes = self.log_bytes.load(Ordering::SeqCst);
        s.replay_log_records_retired = self.log_retired.load(Ordering::SeqCst);
        s
    }

    fn set(slot: &Mutex<Option<String>>, why: Option<String>) {
        if let Ok(mut e) = slot.lock() {
            *e = why;
        }
    }

    fn fail(&self, why: String) {
        tracing::error!("{why}");
        if let Ok(mut f) = self.failed.lock() {
            f.get_or_insert(why);
        }
        self.stop.store(true, Ordering::SeqCst);
    }

    /// Stops taking batches and ends every open stream.
    fn close(&self) {
        self.stop.store(true, Ordering::SeqCst);
        self.closing.send_replace(true);
    }
}

/// One batch waiting for the log, holding its share of [`WRITER_QUEUE_BYTES`] until it is
/// logged.
struct Incoming {
    batch: pb::TransitionBatch,
    ack: tokio::sync::oneshot::Sender<Result<pb::PushAck, Status>>,
    /// Its room in the writer's budget and in its actor's share of it.
    room: (
        tokio::sync::OwnedSemaphorePermit,
        tokio::sync::OwnedSemaphorePermit,
    ),
}

/// Bytes of batches that may wait for the log, all streams together: a handler takes its
/// batch's size from its actor's share ([`ACTOR_QUEUE_BYTES`]) and then from this budget before
/// it hands the batch on (waiting while either is spent), and the writer gives both back once
/// the batch is logged. With the HTTP/2
/// flow control beneath, what clients send beyond it waits in their own memory, not here.
pub const WRITER_QUEUE_BYTES: usize = 256 << 20;

/// Bytes of one actor's batches that may wait for the log (all its streams together): a
/// flooding actor's handlers wait on its own share, so the shared budget keeps room for the
/// others' batches (which the writer then serves in turn, [`Waiting`]).
pub const ACTOR_QUEUE_BYTES: usize = 64 << 20;

/// Batches one push stream may have read and not yet acknowledged: the handler reads no more
/// until the oldest is acknowledged.
pub const MAX_UNACKED_PER_STREAM: usize = 64;

/// Batches waiting for the log, one queue per actor, taken in turn (round robin), so an actor
/// with many batches waiting does not hold back another's acknowledgements.
#[derive(Debug, Default)]
struct Waiting {
    by_actor: HashMap<String, std::collections::VecDeque<Incoming>>,
    /// Actors with batches waiting, in the order they are served.
    turn: std::collections::VecDeque<String>,
}

impl Waiting {
    fn push(&mut self, i: Incoming) {
        let q = self.by_actor.entry(i.batch.actor_id.clone()).or_default();
        if q.is_empty() {
            self.turn.push_back(i.batch.actor_id.clone());
        }
        q.push_back(i);
    }

    /// The next actor's oldest batch.
    fn pop(&mut self) -> Option<Incoming> {
        let id = self.turn.pop_front()?;
        let q = self.by_actor.get_mut(&id)?;
        let i = q.pop_front();
        if q.is_empty() {
            self.by_actor.remove(&id);
        } else {
            self.turn.push_back(id);
        }
        i
    }

    fn is_empty(&self) -> bool {
        self.turn.is_empty()
    }

    /// Everything, each actor's in order.
    fn drain(&mut self) -> Vec<Incoming> {
        std::iter::from_fn(|| self.pop()).collect()
    }
}

/// A running learner: its threads and what the services need.
#[derive(Debug)]
pub struct LearnerProcess {
    shared: Arc<LearnerState>,
    writer_tx: Option<mpsc::Sender<Incoming>>,
    /// The writer's budget of waiting bytes, shared by every service made.
    queue_budget: Arc<tokio::sync::Semaphore>,
    threads: Vec<std::thread::JoinHandle<()>>,
    weights: WeightsRx,
    method: Method,
    meta_json: String,
    /// The run's id.
    run_id: String,
    model: ModelConfig,
    agent: AgentConfig,
    bounds: ExperienceBounds,
    stopped: Arc<tokio::sync::Notify>,
    /// The run folder's lock ([`LOCK_FILE`]), held while the process lives.
    _lock: std::fs::File,
}

impl std::fmt::Debug for Incoming {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "Incoming({}, {})",
            self.batch.actor_id, self.batch.sequence
        )
    }
}

/// The lock file of a run folder: one learner at a time (an advisory `flock`, let go when the
/// process ends however it ends).
pub const LOCK_FILE: &str = ".learner.lock";

/// Why the learner could not start.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum LearnerError {
    /// The run (checkpoint, configuration) is unusable.
    #[error(transparent)]
    Agent(#[from] AgentError),
    /// The replay log is unusable.
    #[error(transparent)]
    Log(#[from] LogError),
    /// The log holds batches of another shape than the run's.
    #[error("the replay log does not belong to this run: {0}")]
    Mismatch(String),
    /// Another learner holds the run folder.
    #[error("{0} is in use by another learner (it holds the lock on {0}/{LOCK_FILE}); stop it, or choose another --out")]
    Busy(String),
    /// The folder already holds a run and `--resume` was not given.
    #[error("{0} already holds a run: pass --resume to continue it, or choose another --out")]
    Exists(String),
    /// A new run's folder holds a replay log but no checkpoint (another run's, or one whose
    /// checkpoint was removed).
    #[error(
        "{0} is part of a replay log, but the folder has no checkpoint.json: a new run would take \
         in another run's transitions; move replay/ away, or put its checkpoint back and pass \
         --resume"
    )]
    StaleReplay(String),
}

/// The wire shape of `method`'s batches with the run's bounds
/// ([`hexgait_proto::wire::validate_batch`]).
pub fn wire_shape(method: Method, s: ExperienceShape, b: ExperienceBounds) -> BatchShape<'static> {
    BatchShape::new(method.name(), s.agents, s.obs, s.action, s.options)
        .with_bounds(b.obs, b.reward, b.max_steps)
        .with_target_radius_mm(b.target_radius_mm)
}

/// Actors the status lists (and the learner remembers): beyond it, the one heard from longest
/// ago is forgotten, so a client inventing ids cannot grow the learner's memory or its status.
pub const MAX_ACTORS_REMEMBERED: usize = 1024;

/// What the learner last heard from one actor (the status's `actors`).
#[derive(Debug, Clone, Copy)]
struct ActorSeen {
    /// Transitions it delivered since the learner started.
    transitions: u64,
    /// The policy version its newest batch was played with.
    policy_version: u64,
    /// When that batch came.
    at: Instant,
}

/// The trainer thread's state: the run's learning step ([`LearningStep`], the single-process
/// trainer's too) and what the service adds to it.
#[derive(Debug)]
struct TrainerThread {
    step: LearningStep,
    /// Replay-log records inserted (replayed at start, then live).
    log_records: u64,
    actors: HashMap<String, ActorSeen>,
}

/// Whether an inserted batch is new to the run's counters, and where it came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Origin {
    /// A log record the checkpoint already counts (replayed at start).
    Counted,
    /// A log record after the checkpoint (replayed at start).
    Replayed,
    /// A batch an actor just delivered.
    Live,
}

/// Updates and transitions a second, over the last second or so.
#[derive(Debug, Clone, Copy, Default)]
struct Rates {
    updates: f64,
    transitions: f64,
}

/// An actor id's open push streams, the incarnation they carry (0: not said) and its share of
/// the writer's budget ([`ACTOR_QUEUE_BYTES`]).
#[derive(Debug, Clone)]
struct OpenActor {
    streams: usize,
    incarnation: u64,
    queue: Arc<tokio::sync::Semaphore>,
}

impl Default for OpenActor {
    fn default() -> Self {
        Self {
            streams: 0,
            incarnation: 0,
            queue: Arc::new(tokio::sync::Semaphore::new(ACTOR_QUEUE_BYTES)),
        }
    }
}

/// The tonic service of `Learner`.
#[derive(Debug, Clone)]
pub struct LearnerService {
    shared: Arc<LearnerState>,
    writer: Arc<Mutex<Option<mpsc::Sender<Incoming>>>>,
    /// The writer's budget of waiting bytes ([`WRITER_QUEUE_BYTES`]).
    queue_budget: Arc<tokio::sync::Semaphore>,
    weights: WeightsRx,
    method: Method,
    shape: ExperienceShape,
    bounds: ExperienceBounds,
    meta_json: String,
    /// The run's id (`CheckpointMeta::run_id`).
    run_id: String,
}

mod process;
mod service;
mod trainer;
mod writer;
