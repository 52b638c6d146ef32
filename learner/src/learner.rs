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

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::pin::Pin;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{mpsc, Arc, Mutex};
use std::time::{Duration, Instant};

use tokio_stream::wrappers::ReceiverStream;
use tokio_stream::Stream;
use tonic::{Request, Response, Status, Streaming};

use hexgait_agents::buffer::{ExperienceBounds, ExperienceShape, Row};
use hexgait_agents::policy::ActingPolicy;
use hexgait_agents::rollout::EpisodeEnd;
use hexgait_agents::steps::{lock_limiter, LearningStep, RunStart};
use hexgait_agents::train::{new_run, resume_run, AgentConfig, Loaded, RateLimiter};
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

/// Takes the run folder's lock, or says another learner holds it.
fn lock_run_folder(out: &std::path::Path) -> Result<std::fs::File, LearnerError> {
    let path = out.join(LOCK_FILE);
    let f = std::fs::OpenOptions::new()
        .create(true)
        .truncate(false)
        .write(true)
        .open(&path)
        .map_err(|e| AgentError::io(&path, e))?;
    match f.try_lock() {
        Ok(()) => Ok(f),
        Err(std::fs::TryLockError::WouldBlock) => {
            Err(LearnerError::Busy(out.display().to_string()))
        }
        Err(std::fs::TryLockError::Error(e)) => Err(AgentError::io(&path, e).into()),
    }
}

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

impl TrainerThread {
    /// Inserts a batch into the learning step.
    fn insert(&mut self, b: &pb::TransitionBatch, origin: Origin) -> Result<(), AgentError> {
        let d = DecodedBatch::of(b);
        let (n, o, c) = (b.agents as usize, b.obs_dim as usize, b.action_dim as usize);
        for t in 0..b.count as usize {
            self.step.push_row(&Row {
                obs: &d.obs[t * n * o..(t + 1) * n * o],
                option: &d.option[t * n..(t + 1) * n],
                action: &d.action[t * n * c..(t + 1) * n * c],
                reward: &d.reward[t * n..(t + 1) * n],
                next_obs: &d.next_obs[t * n * o..(t + 1) * n * o],
                terminal: d.terminal[t],
            })?;
        }
        if origin == Origin::Counted {
            return Ok(());
        }
        if origin == Origin::Live {
            if self.actors.len() >= MAX_ACTORS_REMEMBERED && !self.actors.contains_key(&b.actor_id)
            {
                // The one heard from longest ago makes room.
                if let Some(oldest) = self
                    .actors
                    .iter()
                    .min_by_key(|(_, a)| a.at)
                    .map(|(id, _)| id.clone())
                {
                    self.actors.remove(&oldest);
                }
            }
            let a = self.actors.entry(b.actor_id.clone()).or_insert(ActorSeen {
                transitions: 0,
                policy_version: 0,
                at: Instant::now(),
            });
            *a = ActorSeen {
                transitions: a.transitions + u64::from(b.count),
                policy_version: b.policy_version,
                at: Instant::now(),
            };
        }
        self.step.inserted(b.count as usize);
        for e in &b.episodes {
            let r = EpisodeRecord {
                steps: e.steps as usize,
                distance_mm: e.distance_mm,
                total_reward: Some(e.total_reward),
                success: e.success,
            };
            let end = EpisodeEnd {
                remaining_mm: e.remaining_mm,
                feasible_share: e.feasible_share,
            };
            self.step.finish_episode(r, Some(end));
        }
        Ok(())
    }

    /// Writes the counters into a status snapshot.
    fn fill_status(&self, s: &mut StatusSnapshot, wtx: &WeightsTx, rates: Rates) {
        let sum = self.step.recent();
        let buffer = self.step.buffer();
        let counters = self.step.meta().counters;
        let last = self.step.last();
        s.replay_size = buffer.len() as u64;
        s.replay_capacity = buffer.capacity() as u64;
        s.replay_bytes = buffer.memory_bytes();
        s.updates = counters.updates;
        s.policy_version = wtx.borrow().as_ref().map_or(0, |w| w.version);
        s.episodes = counters.episodes;
        s.train_asr = sum.asr;
        s.train_aer = sum.aer.unwrap_or(0.0);
        s.train_aes = sum.aes;
        s.updates_per_sec = rates.updates;
        s.transitions_per_sec = rates.transitions;
        s.owed_updates = self.step.owed();
        s.alpha_discrete = last.alpha_discrete;
        s.alpha_continuous = last.alpha_continuous;
        s.rollbacks = self.step.rollbacks();
        let mut actors: Vec<pb::ActorStatus> = self
            .actors
            .iter()
            .map(|(id, a)| pb::ActorStatus {
                actor_id: id.clone(),
                transitions: a.transitions,
                policy_version: a.policy_version,
                seconds_since_batch: a.at.elapsed().as_secs_f64(),
                connected: false,
            })
            .collect();
        actors.sort_by(|a, b| a.actor_id.cmp(&b.actor_id));
        s.actors = actors;
    }

    fn save(&mut self) -> Result<(), AgentError> {
        self.step.meta_mut().replay_log_records = Some(self.log_records);
        self.step.save()
    }

    fn publish(&self, tx: &WeightsTx) -> Result<(), AgentError> {
        let bytes = self.step.learner().policy_weights()?;
        let meta = self.step.meta();
        tx.send_replace(Some(Arc::new(Weights {
            version: meta.counters.updates + 1,
            method: meta.method.name().into(),
            bytes,
        })));
        Ok(())
    }
}

/// Updates and transitions a second, over the last second or so.
#[derive(Debug, Clone, Copy, Default)]
struct Rates {
    updates: f64,
    transitions: f64,
}

impl LearnerProcess {
    /// Opens the run (new or resumed), replays the log and starts the writer and trainer threads.
    pub fn start(start: RunOpening, opts: LearnerOptions) -> Result<Self, LearnerError> {
        let out = &opts.out;
        std::fs::create_dir_all(out).map_err(|e| AgentError::io(out, e))?;
        let lock = lock_run_folder(out)?;
        let ckpt = out.join(hexgait_agents::train::CHECKPOINT_FILE);
        let (meta, learner, curve, terrain) = match start {
            RunOpening::New {
                method,
                model,
                agent,
                terrain,
                family,
                seed,
            } => {
                if ckpt.exists() {
                    return Err(LearnerError::Exists(out.display().to_string()));
                }
                let (mut meta, learner) = new_run(method, model, agent, &terrain, seed)?;
                meta.family = family;
                (meta, learner, Vec::new(), terrain)
            }
            RunOpening::Resume => {
                // The trainer's resume: libtorch re-seeded from (seed, episodes) as well.
                let (l, curve) = resume_run(out)?;
                (l.meta, l.learner, curve, l.terrain)
            }
        };
        let mut meta = meta;
        if meta.run_id.is_empty() {
            // A run from before run ids: it gets one now (saved with the first checkpoint).
            meta.run_id = hexgait_agents::checkpoint::new_run_id();
        }
        let method = meta.method;
        let shape = ExperienceShape::of(method, &meta.model.game);
        let bounds = ExperienceBounds::of(&meta.model.game, &terrain, meta.agent.sac.n_step);
        // The rule of every wiring: a run not updated yet waits for its warm-up, one continued
        // from an update for a batch.
        let run_start = RunStart::of(&meta);
        let counted = meta.replay_log_records.unwrap_or(0);
        let run = Loaded::new_run(meta, learner, terrain);
        let mut step = LearningStep::new(run, out, curve, run_start)?;
        step.diverge_at(opts.fault_diverge_at);
        let mut trainer = TrainerThread {
            step,
            log_records: 0,
            actors: HashMap::new(),
        };
        // Refill the buffer from the log; records after the checkpoint count again.
        let mut replay_err = None;
        let log = ReplayLog::open(&out.join("replay"), opts.log.clone(), |index, b| {
            if replay_err.is_some() {
                return;
            }
            if let Err(e) = validate_batch(&b, wire_shape(method, shape, bounds)) {
                replay_err = Some(e);
                return;
            }
            let origin = if index >= counted {
                Origin::Replayed
            } else {
                Origin::Counted
            };
            if let Err(e) = trainer.insert(&b, origin) {
                replay_err = Some(e.to_string());
            }
        })?;
        if let Some(e) = replay_err {
            return Err(LearnerError::Mismatch(e));
        }
        if log.retired_records() > counted {
            // Retention removed records this checkpoint does not count: an older checkpoint
            // than the log's (put back by hand); its counters cannot be made to match.
            return Err(LearnerError::Mismatch(format!(
                "the log removed {} records, but the checkpoint counts only {counted}: the \
                 checkpoint is older than the log",
                log.retired_records()
            )));
        }
        trainer.log_records = log.records();
        let (wtx, wrx) = weights::channel();
        trainer.publish(&wtx)?;
        trainer.save()?;
        let checkpointed = trainer.log_records;
        let capacity = trainer.step.buffer().capacity() as u64;
        let (log_bytes, log_retired) = (log.bytes(), log.retired_records());
        let meta = trainer.step.meta();
        let run_id = meta.run_id.clone();
        let meta_json =
            serde_json::to_string(meta).map_err(|e| AgentError::Checkpoint(e.to_string()))?;
        let model = meta.model.clone();
        let agent = meta.agent.clone();
        let received = meta.counters.transitions;
        let updates0 = meta.counters.updates;
        let limiter = trainer.step.limiter();
        let mut first = StatusSnapshot {
            method: method.name().into(),
            ..Default::default()
        };
        trainer.fill_status(&mut first, &wtx, Rates::default());
        let shared = Arc::new(LearnerState {
            status: Mutex::new(first),
            actors: Mutex::new(HashMap::new()),
            received: AtomicU64::new(received),
            updates: AtomicU64::new(updates0),
            stop: AtomicBool::new(false),
            failed: Mutex::new(None),
            log_refusing: Mutex::new(None),
            save_failing: Mutex::new(None),
            checkpointed: AtomicU64::new(checkpointed),
            log_bytes: AtomicU64::new(log_bytes),
            log_retired: AtomicU64::new(log_retired),
            closing: tokio::sync::watch::channel(false).0,
        });
        let (writer_tx, writer_rx) = mpsc::channel::<Incoming>();
        let (train_tx, train_rx) = mpsc::channel::<pb::TransitionBatch>();
        let stopped = Arc::new(tokio::sync::Notify::new());
        let w = {
            let shared = shared.clone();

            std::thread::Builder::new()
                .name("replay-writer".into())
                .spawn(move || writer_loop(log, writer_rx, train_tx, &shared, &limiter, capacity))
                .map_err(|e| AgentError::io(out, e))?
        };
        let tr = {
            let shared = shared.clone();
            let opts = opts.clone();
            let stopped = stopped.clone();
            std::thread::Builder::new()
                .name("trainer".into())
                .spawn(move || {
                    /// Whatever ends the trainer (a return or a panic) stops the learner.
                    struct Ended(Arc<LearnerState>, Arc<tokio::sync::Notify>);
                    impl Drop for Ended {
                        fn drop(&mut self) {
                            if std::thread::panicking() {
                                self.0.fail("the trainer thread panicked".into());
                            }
                            self.0.close();
                            self.1.notify_waiters();
                            self.1.notify_one();
                        }
                    }
                    let _ended = Ended(shared.clone(), stopped);
                    trainer_loop(trainer, train_rx, &wtx, &shared, &opts);
                })
                .map_err(|e| AgentError::io(out, e))?
        };
        Ok(Self {
            shared,
            writer_tx: Some(writer_tx),
            queue_budget: Arc::new(tokio::sync::Semaphore::new(WRITER_QUEUE_BYTES)),
            threads: vec![w, tr],
            weights: wrx,
            method,
            meta_json,
            run_id,
            model,
            agent,
            bounds,
            stopped,
            _lock: lock,
        })
    }

    /// The newest weights.
    pub fn weights(&self) -> WeightsRx {
        self.weights.clone()
    }

    /// A snapshot of the counters.
    pub fn status(&self) -> StatusSnapshot {
        self.shared.snapshot(&self.weights)
    }

    /// The planner over the newest weights.
    pub fn planner(&self) -> Result<crate::PlannerCore, AgentError> {
        let policy = ActingPolicy::new(
            self.method.net_shape(&self.model.game),
            &self.agent.sac,
            tch::Device::Cpu,
        )?;
        Ok(crate::PlannerCore::new(
            policy,
            self.method,
            self.model.clone(),
            crate::PolicySource::Watch(self.weights.clone()),
        )?)
    }

    /// Resolves when the learner has stopped or is stopping (told to, a budget reached, or a
    /// failure in any of its threads).
    pub async fn stopped(&self) {
        loop {
            if self.threads.iter().any(|t| t.is_finished())
                || self.shared.stop.load(Ordering::SeqCst)
            {
                return;
            }
            tokio::select! {
                _ = self.stopped.notified() => {},
                _ = tokio::time::sleep(Duration::from_millis(200)) => {},
            }
        }
    }

    /// Begins to stop: no new batches, every open stream ends (acknowledgements still owed are
    /// sent first), so the gRPC server can close. [`LearnerProcess::shutdown`] then waits.
    pub fn close(&self) {
        self.shared.close();
    }

    /// Stops: no new batches, the queued ones logged and inserted, a final checkpoint. Returns the
    /// failure that stopped the learner, if one did.
    pub fn shutdown(mut self) -> Result<(), String> {
        self.writer_tx = None;
        self.shared.close();
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
        match self.shared.failed.lock().map(|f| f.clone()) {
            Ok(Some(why)) => Err(why),
            _ => Ok(()),
        }
    }

    /// The tonic service of `Learner`.
    pub fn service(&self) -> LearnerService {
        LearnerService {
            shared: self.shared.clone(),
            writer: Arc::new(Mutex::new(self.writer_tx.clone())),
            queue_budget: self.queue_budget.clone(),
            weights: self.weights.clone(),
            method: self.method,
            shape: ExperienceShape::of(self.method, &self.model.game),
            bounds: self.bounds,
            meta_json: self.meta_json.clone(),
            run_id: self.run_id.clone(),
        }
    }
}

/// Removes the log segments the newest durable checkpoint and the replay buffer no longer need
/// ([`ReplayLog::retire`]); a failure is reported and changes nothing.
fn retire(log: &mut ReplayLog, shared: &LearnerState, capacity: u64, done: &mut u64) {
    let counted = shared.checkpointed.load(Ordering::SeqCst);
    if counted > *done {
        *done = counted;
        match log.retire(counted, capacity) {
            Ok(r) if r.segments > 0 => tracing::info!(
                "replay log: removed {} old segments ({} records, {} transitions): the \
                 checkpoint counts them and the buffer holds newer ones",
                r.segments,
                r.records,
                r.transitions
            ),
            Ok(_) => {}
            Err(e) => tracing::warn!("replay log: old segments kept: {e}"),
        }
    }
    shared.log_bytes.store(log.bytes(), Ordering::SeqCst);
    shared
        .log_retired
        .store(log.retired_records(), Ordering::SeqCst);
}

fn writer_loop(
    mut log: ReplayLog,
    rx: mpsc::Receiver<Incoming>,
    train: mpsc::Sender<pb::TransitionBatch>,
    shared: &LearnerState,
    limiter: &Mutex<RateLimiter>,
    capacity: u64,
) {
    let mut waiting = Waiting::default();
    let stopping = || shared.stop.load(Ordering::SeqCst);
    let mut retired_at = 0;
    loop {
        retire(&mut log, shared, capacity, &mut retired_at);
        // Back-pressure: while the learner is far behind, do not take more.
        while !lock_limiter(limiter).insert_allowed(0) && !stopping() {
            std::thread::sleep(Duration::from_millis(5));
        }
        rx.try_iter().for_each(|i| waiting.push(i));
        if stopping() {
            // What is queued now is logged and acknowledged; then the writer ends.
            let rest = waiting.drain();
            if !rest.is_empty() {
                commit(&mut log, rest, &train, shared, limiter);
            }
            return;
        }
        if waiting.is_empty() {
            match rx.recv_timeout(Duration::from_millis(100)) {
                Ok(i) => waiting.push(i),
                Err(mpsc::RecvTimeoutError::Timeout) => continue,
                Err(mpsc::RecvTimeoutError::Disconnected) => {
                    let rest = waiting.drain();
                    if !rest.is_empty() {
                        commit(&mut log, rest, &train, shared, limiter);
                    }
                    return;
                }
            }
        }
        let Some(first) = waiting.pop() else {
            continue;
        };
        let mut extra = u64::from(first.batch.count);
        let mut bytes = first.batch.obs.len() * 2;
        let mut group = vec![first];
        // A group holds what waits, each actor in turn, up to 32 MB and what the pace allows.
        while bytes < (32 << 20) && lock_limiter(limiter).insert_allowed(extra) {
            let Some(i) = waiting.pop() else { break };
            bytes += i.batch.obs.len() * 2;
            extra += u64::from(i.batch.count);
            group.push(i);
        }
        commit(&mut log, group, &train, shared, limiter);
    }
}

fn commit(
    log: &mut ReplayLog,
    group: Vec<Incoming>,
    train: &mpsc::Sender<pb::TransitionBatch>,
    shared: &LearnerState,
    limiter: &Mutex<RateLimiter>,
) {
    // The batches' room in the writer's budget is given back once they are logged.
    let mut rooms = Vec::with_capacity(group.len());
    let (batches, acks): (Vec<pb::TransitionBatch>, Vec<_>) = group
        .into_iter()
        .map(|i| {
            rooms.push(i.room);
            (i.batch, i.ack)
        })
        .unzip();
    match log.append(&batches) {
        Ok(results) => {
            for ((ack_tx, res), batch) in acks.into_iter().zip(results).zip(batches) {
                if res == Appended::Reused {
                    let _ = ack_tx.send(Err(Status::failed_precondition(format!(
                        "sequence reused: actor {:?} sent batch {} before with other content \
                         (two actors with one id, or an actor that lost its spool); nothing stored",
                        batch.actor_id, batch.sequence
                    ))));
                    continue;
                }
                let duplicate = res == Appended::Duplicate;
                let ack = pb::PushAck {
                    actor_id: batch.actor_id.clone(),
                    sequence: batch.sequence,
                    accepted: if duplicate { 0 } else { batch.count },
                    duplicate,
                };
                if !duplicate {
                    shared
                        .received
                        .fetch_add(u64::from(batch.count), Ordering::SeqCst);
                    // Taken: the limiter counts it before the trainer inserts it.
                    lock_limiter(limiter).acknowledged(u64::from(batch.count));
                }
                if !duplicate && train.send(batch).is_err() {
                    shared.fail("the trainer thread has stopped".into());
                }
                let _ = ack_tx.send(Ok(ack));
            }
        }
        Err(e @ LogError::NotWritten { .. }) => {
            // Nothing stored, the log as it was: refuse these (their actors keep them and send
            // them again) and go on; Status says why until a group is stored again.
            let why = format!("the replay log cannot store batches now: {e}");
            if shared.log_refusing.lock().is_ok_and(|r| r.is_none()) {
                tracing::error!("{why}; the learner takes batches again once they can be stored");
            }
            LearnerState::set(&shared.log_refusing, Some(why.clone()));
            for ack_tx in acks {
                let _ = ack_tx.send(Err(Status::unavailable(format!(
                    "{why}; send it again later"
                ))));
            }
            // Not at once: a full disk does not empty itself in a moment.
            std::thread::sleep(Duration::from_millis(250));
            return;
        }
        Err(e) => {
            let why = format!("replay log: {e}");
            for ack_tx in acks {
                let _ = ack_tx.send(Err(Status::unavailable(why.clone())));
            }
            shared.fail(why);
            return;
        }
    }
    if shared.log_refusing.lock().is_ok_and(|r| r.is_some()) {
        tracing::info!("the replay log stores batches again");
        LearnerState::set(&shared.log_refusing, None);
    }
}

fn trainer_loop(
    mut t: TrainerThread,
    rx: mpsc::Receiver<pb::TransitionBatch>,
    wtx: &WeightsTx,
    shared: &LearnerState,
    opts: &LearnerOptions,
) {
    let updates = |t: &TrainerThread| t.step.meta().counters.updates;
    let transitions = |t: &TrainerThread| t.step.meta().counters.transitions;
    // Updates this learner may still do (`--max-updates`).
    let room = |t: &TrainerThread| {
        opts.max_updates
            .map_or(u64::MAX, |m| m.saturating_sub(updates(t)))
    };
    let mut last_rate = (Instant::now(), updates(&t), transitions(&t));
    let mut rates = Rates::default();
    let mut since_publish = 0u64;
    t.step.begin();
    let result = (|| -> Result<(), AgentError> {
        loop {
            // Take every batch waiting; block briefly when nothing is owed.
            let wait = if t.step.owed() >= 1.0 && room(&t) > 0 {
                Duration::ZERO
            } else {
                Duration::from_millis(50)
            };
            let mut got = match rx.recv_timeout(wait) {
                Ok(b) => vec![b],
                Err(mpsc::RecvTimeoutError::Timeout) => Vec::new(),
                // The writer has ended (it drains its queue first when stopping).
                Err(mpsc::RecvTimeoutError::Disconnected) => return Ok(()),
            };
            got.extend(rx.try_iter());
            for b in &got {
                t.insert(b, Origin::Live)?;
                t.log_records += 1;
            }
            // A few updates at a time, so new batches go in between.
            let done = t.step.update(room(&t).min(4) as usize)?;
            shared.updates.store(updates(&t), Ordering::SeqCst);
            since_publish += done as u64;
            if since_publish >= opts.publish_every {
                t.publish(wtx)?;
                since_publish = 0;
            }
            t.step.tick();
            t.step.evaluate_if_due();
            let dt = last_rate.0.elapsed().as_secs_f64();
            if dt >= 1.0 {
                rates = Rates {
                    updates: (updates(&t) - last_rate.1) as f64 / dt,
                    transitions: (transitions(&t) - last_rate.2) as f64 / dt,
                };
                last_rate = (Instant::now(), updates(&t), transitions(&t));
            }
            if let Ok(mut s) = shared.status.lock() {
                t.fill_status(&mut s, wtx, rates);
            }
            if t.step.checkpoint_due() {
                saved(t.save(), &t, shared)?;
            }
            if room(&t) == 0 {
                shared.stop.store(true, Ordering::SeqCst);
            }
        }
    })();
    if since_publish > 0 {
        let _ = t.publish(wtx);
    }
    let saved = t.save();
    match result.and(saved) {
        Ok(()) => {}
        Err(e) => shared.fail(format!("trainer: {e}")),
    }
}

/// What a periodic checkpoint's outcome means: written, the log records it counts may be
/// retired; not written for want of disk (or any I/O), the previous checkpoint stands, Status
/// says why and training goes on (the next one is tried when due); any other failure stops.
fn saved(
    r: Result<(), AgentError>,
    t: &TrainerThread,
    shared: &LearnerState,
) -> Result<(), AgentError> {
    match r {
        Ok(()) => {
            shared.checkpointed.store(t.log_records, Ordering::SeqCst);
            if shared.save_failing.lock().is_ok_and(|f| f.is_some()) {
                tracing::info!("checkpoints are written again");
                LearnerState::set(&shared.save_failing, None);
            }
            Ok(())
        }
        Err(e @ (AgentError::Io { .. } | AgentError::Torch(_))) => {
            let why = format!(
                "the checkpoint at update {} could not be written ({e}); the previous one is kept",
                t.step.meta().counters.updates,
            );
            tracing::error!("{why}");
            LearnerState::set(&shared.save_failing, Some(why));
            Ok(())
        }
        Err(e) => Err(e),
    }
}

/// Counts an actor's open streams for `actors_connected`.
struct ActorGuard {
    shared: Arc<LearnerState>,
    id: String,
    /// The actor's share of the writer's budget.
    queue: Arc<tokio::sync::Semaphore>,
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

impl ActorGuard {
    /// Counts a stream of actor `id` (its batches of `incarnation`), unless another process
    /// streams as `id` now: a live stream of another incarnation of it (two processes given one
    /// `--id`: the later is told).
    fn claim(shared: Arc<LearnerState>, id: String, incarnation: u64) -> Result<Self, Status> {
        let queue;
        {
            let mut a = shared
                .actors
                .lock()
                .map_err(|_| Status::internal("actors lock"))?;
            let open = a.entry(id.clone()).or_default();
            if open.streams > 0
                && incarnation != 0
                && open.incarnation != 0
                && open.incarnation != incarnation
            {
                // ABORTED: it may pass (the other process's stream closes once it is gone),
                // so an actor retries rather than stops.
                return Err(Status::aborted(format!(
                    "actor id {id:?} is in use by another process (incarnation {:x}; this one's \
                     {incarnation:x}): give each actor its own --id (if that process is gone, \
                     its stream closes within about 40 s: try again then)",
                    open.incarnation
                )));
            }
            open.streams += 1;
            if incarnation != 0 {
                open.incarnation = incarnation;
            }
            queue = open.queue.clone();
        }
        Ok(Self { shared, id, queue })
    }
}

impl Drop for ActorGuard {
    fn drop(&mut self) {
        if let Ok(mut a) = self.shared.actors.lock() {
            if let Some(open) = a.get_mut(&self.id) {
                open.streams = open.streams.saturating_sub(1);
                if open.streams == 0 {
                    a.remove(&self.id);
                }
            }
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

type AckStream = Pin<Box<dyn Stream<Item = Result<pb::PushAck, Status>> + Send>>;
type WeightsStream = Pin<Box<dyn Stream<Item = Result<pb::PolicyWeights, Status>> + Send>>;

#[tonic::async_trait]
impl pb::learner_server::Learner for LearnerService {
    type PushTransitionsStream = AckStream;
    type SubscribeWeightsStream = WeightsStream;

    async fn push_transitions(
        &self,
        request: Request<Streaming<pb::TransitionBatch>>,
    ) -> Result<Response<AckStream>, Status> {
        let mut inbound = request.into_inner();
        let writer = self
            .writer
            .lock()
            .map_err(|_| Status::internal("writer lock"))?
            .clone()
            .ok_or_else(|| Status::unavailable("the learner is stopping"))?;
        let (out_tx, out_rx) = tokio::sync::mpsc::channel::<Result<pb::PushAck, Status>>(256);
        let (pend_tx, mut pend_rx) = tokio::sync::mpsc::channel::<
            tokio::sync::oneshot::Receiver<Result<pb::PushAck, Status>>,
        >(MAX_UNACKED_PER_STREAM);
        let budget = self.queue_budget.clone();
        let (shared, method, shape, bounds) =
            (self.shared.clone(), self.method, self.shape, self.bounds);
        let run_id = self.run_id.clone();
        // Acknowledgements in the order the batches came.
        let acks_out = out_tx.clone();
        tokio::spawn(async move {
            while let Some(rx) = pend_rx.recv().await {
                let ack = rx
                    .await
                    .unwrap_or_else(|_| Err(Status::unavailable("the learner is stopping")));
                let failed = ack.is_err();
                if acks_out.send(ack).await.is_err() || failed {
                    return;
                }
            }
        });
        let mut closing = shared.closing.subscribe();
        tokio::spawn(async move {
            let mut guard: Option<ActorGuard> = None;
            loop {
                let next = tokio::select! {
                    m = inbound.message() => m,
                    // Stopping: read no more; the acknowledgements owed still go out.
                    _ = closing.wait_for(|c| *c) => return,
                };
                let batch = match next {
                    Ok(Some(b)) => b,
                    Ok(None) => return,
                    Err(e) => {
                        tracing::debug!("push stream ended: {e}");
                        return;
                    }
                };
                if let Err(why) = validate_batch(&batch, wire_shape(method, shape, bounds)) {
                    // In order: the acknowledgements of the batches before it go out first.
                    let (tx, rx) = tokio::sync::oneshot::channel();
                    let _ = tx.send(Err(Status::invalid_argument(format!(
                        "batch {} of {:?}: {why}",
                        batch.sequence, batch.actor_id
                    ))));
                    let _ = pend_tx.send(rx).await;
                    return;
                }
                // A batch of another run (a spool left from it) is refused, never stored.
                let refusal = if !batch.run_id.is_empty() && batch.run_id != run_id {
                    Some(Status::failed_precondition(format!(
                        "batch {} of {:?} was played for run {}; this learner trains run {}: a \
                         spool left from another run (move it away or give the actor another \
                         --spool)",
                        batch.sequence, batch.actor_id, batch.run_id, run_id
                    )))
                } else if guard.as_ref().is_none_or(|g| g.id != batch.actor_id) {
                    match ActorGuard::claim(
                        shared.clone(),
                        batch.actor_id.clone(),
                        batch.incarnation,
                    ) {
                        Ok(g) => {
                            guard = Some(g);
                            None
                        }
                        Err(s) => Some(s),
                    }
                } else {
                    None
                };
                if let Some(status) = refusal {
                    // In order: the acknowledgements of the batches before it go out first.
                    let (tx, rx) = tokio::sync::oneshot::channel();
                    let _ = tx.send(Err(status));
                    let _ = pend_tx.send(rx).await;
                    return;
                }
                // Room in the actor's share first, then in the writer's budget (a batch larger
                // than either takes all of it).
                let size = prost::Message::encoded_len(&batch).max(1);
                let Some(share) = guard.as_ref().map(|g| g.queue.clone()) else {
                    return;
                };
                let room = tokio::select! {
                    r = async {
                        let own = share
                            .acquire_many_owned(size.min(ACTOR_QUEUE_BYTES) as u32)
                            .await?;
                        let all = budget
                            .clone()
                            .acquire_many_owned(size.min(WRITER_QUEUE_BYTES) as u32)
                            .await?;
                        Ok::<_, tokio::sync::AcquireError>((all, own))
                    } => r,
                    _ = closing.wait_for(|c| *c) => return,
                };
                let Ok(room) = room else { return };
                let (ack_tx, ack_rx) = tokio::sync::oneshot::channel();
                let incoming = Incoming {
                    batch,
                    ack: ack_tx,
                    room,
                };
                if writer.send(incoming).is_err() || pend_tx.send(ack_rx).await.is_err() {
                    let _ = out_tx
                        .send(Err(Status::unavailable("the learner is stopping")))
                        .await;
                    return;
                }
            }
        });
        Ok(Response::new(Box::pin(ReceiverStream::new(out_rx))))
    }

    async fn subscribe_weights(
        &self,
        request: Request<pb::SubscribeWeightsRequest>,
    ) -> Result<Response<WeightsStream>, Status> {
        let req = request.into_inner();
        if req.actor_id.len() > MAX_ACTOR_ID {
            return Err(Status::invalid_argument(format!(
                "actor_id must have at most {MAX_ACTOR_ID} bytes"
            )));
        }
        let mut rx = self.weights.clone();
        let (tx, out) = tokio::sync::mpsc::channel(4);
        // Counted as connected; it carries no incarnation, so it claims none.
        let guard = (!req.actor_id.is_empty())
            .then(|| ActorGuard::claim(self.shared.clone(), req.actor_id.clone(), 0))
            .transpose()?;
        let mut closing = self.shared.closing.subscribe();
        tokio::spawn(async move {
            let _guard = guard;
            let mut have = req.have_version;
            loop {
                let newest = rx.borrow_and_update().clone();
                // Any other version than the subscriber's: after a learner restart the versions
                // go on from its checkpoint and may be lower than what an actor holds.
                if let Some(w) = newest.filter(|w| w.version != have) {
                    for c in chunks(&w) {
                        if tx.send(Ok(c)).await.is_err() {
                            return;
                        }
                    }
                    have = w.version;
                }
                tokio::select! {
                    changed = rx.changed() => if changed.is_err() { return },
                    _ = tx.closed() => return,
                    _ = closing.wait_for(|c| *c) => return,
                }
            }
        });
        Ok(Response::new(Box::pin(ReceiverStream::new(out))))
    }

    async fn status(
        &self,
        _request: Request<pb::StatusRequest>,
    ) -> Result<Response<pb::StatusReply>, Status> {
        Ok(Response::new(self.shared.snapshot(&self.weights)))
    }

    async fn describe(
        &self,
        _request: Request<pb::DescribeRequest>,
    ) -> Result<Response<pb::RunDescription>, Status> {
        Ok(Response::new(pb::RunDescription {
            method: self.method.name().into(),
            checkpoint_json: self.meta_json.clone(),
        }))
    }
}
