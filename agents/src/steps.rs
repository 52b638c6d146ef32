//! The two halves of the training loop (Algorithm 1), each written once:
//!
//! - [`ActingStep`]: the games of a run stepped once, at random during the warm-up
//!   ([`RunStart::acts_randomly`]) and with the policy after, on the run's seeded streams
//!   ([`StreamSeeds`]), with n-step returns folded;
//! - [`LearningStep`]: what the transitions go into and what comes of them: the replay buffer,
//!   the run's [`RateLimiter`], the updates (sample, update, scalars), the periodic evaluation, the
//!   episode statistics, the checkpoint when it is due.
//!
//! The single-process trainer ([`crate::train::Trainer`]) calls both in one thread; a service
//! actor calls the first (and sends what it made over the wire), the learner process the second
//! (with what came over the wire). Both sides open a run with [`RunStart::of`] and derive their
//! streams with [`StreamSeeds::of`].

use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Instant;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use hexgait_core::game::FeasibilityOracle;
use hexgait_core::metrics::{EpisodeRecord, Summary};
use hexgait_core::terrain::Terrain;

use crate::buffer::{Experience, ExperienceShape, ReplayBuffer};
use crate::checkpoint::{save_checkpoint, training_fields, CheckpointMeta, CurvePoint, Loaded};
use crate::config::TrainConfig;
use crate::error::AgentError;
use crate::limiter::RateLimiter;
use crate::periodic::PeriodicEval;
use crate::policy::{Draw, PolicyRef};
use crate::rollout::{Acting, EnvStep, EpisodeEnd, VecEnv};
use crate::sac::{Learner, UpdateStats};
use crate::stats::{EpisodeStats, ScalarLog, SCALARS_EVERY};
use hexgait_core::transition::Row;

/// How a run begins: what it waits for before its first update, and whether it acts at random
/// first. One rule for the single-process trainer ([`crate::train::Trainer`]), the learner process
/// (its first update) and the actor (its warm-up actions).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RunStart {
    /// New networks: `warmup` transitions with random actions first.
    Fresh,
    /// A checkpoint continued on its field: a minibatch first.
    Resumed,
    /// A checkpoint on another field: `fine_tune_warmup` transitions of its policy first.
    FineTune,
}

impl RunStart {
    /// How the run `meta` describes goes on when it is opened again (a resumed trainer, a learner
    /// that starts on a run folder, an actor that the learner describes the run to): a run that
    /// has not updated yet is still in its warm-up ([`RunStart::Fresh`], counted over the run's
    /// transitions), any other goes on from a minibatch ([`RunStart::Resumed`]). The one rule of
    /// all three, so there is no hidden contract between them.
    pub fn of(meta: &CheckpointMeta) -> Self {
        if meta.counters.updates == 0 {
            Self::Fresh
        } else {
            Self::Resumed
        }
    }

    /// The replay size at which the first update is earned ([`RateLimiter::min_size`]): a
    /// fresh run's random warm-up, a fine-tune's warm-up of its policy, a resumed run's batch.
    pub fn first_update_at(self, t: &TrainConfig, batch: usize) -> usize {
        match self {
            Self::Fresh => t.warmup.max(batch),
            Self::FineTune => t.fine_tune_warmup.max(batch),
            Self::Resumed => batch,
        }
    }

    /// Whether the step after `transitions` transitions acts at random: only a fresh run, for
    /// its first `warmup` transitions (the step that crosses `warmup` is still random for every
    /// game it steps).
    pub fn acts_randomly(self, transitions: u64, t: &TrainConfig) -> bool {
        self == Self::Fresh && (transitions as usize) < t.warmup
    }

    /// The rate limiter of a run that starts this way.
    pub fn rate_limiter(self, t: &TrainConfig, batch: usize) -> RateLimiter {
        RateLimiter::new(t.update_ratio, self.first_update_at(t, batch))
            .with_max_owed(t.max_owed_updates)
    }
}

/// The seeds of a run's random streams after `episodes` episodes: the games' starts and targets
/// (`env`), the warm-up's random actions, the policy's draws (`act`) and the minibatches
/// (`batch`). The single-process trainer takes salt 0; an actor takes its `--stream-salt`
/// (default: a hash of its id, [`actor_salt`]), so actor salt 0 plays the trainer's streams.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StreamSeeds {
    /// The games (`VecEnv`).
    pub env: u64,
    /// Random warm-up actions.
    pub warmup: u64,
    /// The policy's draws.
    pub act: u64,
    /// Minibatch draws.
    pub batch: u64,
}

impl StreamSeeds {
    /// The streams of run seed `seed` after `episodes` episodes, mixed with `salt`.
    pub fn of(seed: u64, episodes: u64, salt: u64) -> Self {
        let base = seed ^ episodes.rotate_left(32) ^ salt;
        Self {
            env: base ^ 0x0e57,
            warmup: base ^ 0x3a2d,
            act: base ^ 0xac75,
            batch: base ^ 0xba7c,
        }
    }
}

/// An actor's default stream salt: FNV-1a of its id (distinct ids, distinct streams).
pub fn actor_salt(id: &str) -> u64 {
    id.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| {
        (h ^ u64::from(b)).wrapping_mul(0x100_0000_01b3)
    })
}

/// The acting half of the loop: a run's games, stepped together, and the streams they draw from.
#[derive(Debug)]
pub struct ActingStep {
    env: VecEnv,
    start: RunStart,
    train: TrainConfig,
    /// The run's transitions before this step's first, and those it played since.
    played: u64,
    warmup_rng: ChaCha8Rng,
    act_rng: ChaCha8Rng,
}

impl ActingStep {
    /// `envs` games of the run `meta` describes, on its fields (`terrain`, or its family's),
    /// started as `start` says, on the run's streams after its episodes mixed with `salt`
    /// ([`StreamSeeds::of`]; the single-process trainer's salt is 0).
    pub fn new(
        meta: &CheckpointMeta,
        terrain: &Arc<Terrain>,
        envs: usize,
        start: RunStart,
        salt: u64,
    ) -> Result<Self, AgentError> {
        let t = &meta.agent.train;
        let seeds = StreamSeeds::of(meta.seed, meta.counters.episodes, salt);
        let env = VecEnv::training(
            meta.method,
            &meta.model,
            training_fields(meta, terrain)?,
            envs,
            seeds.env,
            t.curriculum(),
            meta.counters.episodes,
        )?
        .with_returns(meta.agent.sac.n_step, meta.agent.sac.gamma)?;
        Ok(Self {
            env,
            start,
            train: t.clone(),
            played: meta.counters.transitions,
            warmup_rng: ChaCha8Rng::seed_from_u64(seeds.warmup),
            act_rng: ChaCha8Rng::seed_from_u64(seeds.act),
        })
    }

    /// Whether the next step acts at random (the warm-up rule, [`RunStart::acts_randomly`]).
    pub fn acts_randomly(&self) -> bool {
        self.start.acts_randomly(self.played, &self.train)
    }

    /// Steps every game once: at random during the warm-up, else with a draw of `policy`. Every
    /// step returned is one transition of the run.
    pub fn step(
        &mut self,
        policy: PolicyRef<'_>,
        oracle: &mut dyn FeasibilityOracle,
    ) -> Result<Vec<EnvStep>, AgentError> {
        let acting = if self.acts_randomly() {
            Acting::Random(&mut self.warmup_rng)
        } else {
            Acting::Policy(policy, Draw::Sample(&mut self.act_rng))
        };
        let steps = self.env.step(acting, oracle)?;
        self.played += steps.len() as u64;
        Ok(steps)
    }
}

/// The learning half of the loop: the run's state (its description and counters, the learner,
/// the replay buffer, the rate limiter, the statistics) and what is done with it.
#[derive(Debug)]
pub struct LearningStep {
    meta: CheckpointMeta,
    terrain: Arc<Terrain>,
    learner: Learner,
    buffer: ReplayBuffer,
    /// Demonstrations (`train.demos`), drawn `train.demo_share` of each minibatch.
    demos: Option<ReplayBuffer>,
    /// The run's one rate limiter; shared with the learner process's writer, which asks it before
    /// it takes more ([`LearningStep::limiter`]).
    limiter: Arc<Mutex<RateLimiter>>,
    batch_rng: ChaCha8Rng,
    stats: EpisodeStats,
    scalars: ScalarLog,
    eval: Option<PeriodicEval>,
    out: PathBuf,
    last: UpdateStats,
    /// Training seconds at `since` ([`LearningStep::begin`]).
    secs0: f64,
    since: Instant,
    last_checkpoint: Instant,
    /// Times the learner went back to the last checkpoint (weights not finite), in all and
    /// since the run last got past the update where it diverged (a checkpoint written before it
    /// gets there again does not count as recovery).
    rollbacks: u64,
    rollbacks_since_save: u32,
    /// The update count at which the weights were last found not finite.
    diverged_at: Option<u64>,
    /// Fault injection: the update after which the weights are made NaN (a test's hook), and
    /// whether every time the run reaches it (else once).
    diverge_at: Option<u64>,
    diverge_repeats: bool,
}

/// The demonstrations in `dir` as a buffer for the run `meta`: they must be of its method and
/// of its game (observation, foothold rule, bounds, rewards), else they would teach another
/// game's actions; an error names what differs.
fn load_demos_for(meta: &CheckpointMeta, dir: &Path) -> Result<ReplayBuffer, AgentError> {
    let (m, demos) = crate::demos::load_demos(dir)?;
    let bad = |why: String| AgentError::config("train.demos", format!("{}: {why}", dir.display()));
    if m.method != meta.method {
        return Err(bad(format!(
            "demonstrations of {}, the run is of {}",
            m.method, meta.method
        )));
    }
    if m.model.game != meta.model.game {
        return Err(bad(format!(
            "demonstrations played in another game (observation {}, foothold {}; the run's: {}, {})",
            m.model.game.observation.name(),
            m.model.game.foothold.name(),
            meta.model.game.observation.name(),
            meta.model.game.foothold.name()
        )));
    }
    if demos.is_empty() {
        return Err(bad("no demonstrations in it".into()));
    }
    let mut buffer = ReplayBuffer::new(
        ExperienceShape::of(meta.method, &meta.model.game),
        demos.len(),
    )?;
    for e in &demos {
        buffer.push(e)?;
    }
    tracing::info!(
        "{} demonstrations from {} ({} of each minibatch)",
        demos.len(),
        dir.display(),
        meta.agent.train.demo_share
    );
    Ok(buffer)
}

/// Rollbacks to the last checkpoint in a row (no checkpoint written between) after which a
/// diverging run stops instead: its data, not one unlucky minibatch, makes it diverge.
pub const MAX_ROLLBACKS_IN_A_ROW: u32 = 3;

/// Locks a limiter, whatever a panic elsewhere left it as (it holds plain numbers).
pub fn lock_limiter(l: &Mutex<RateLimiter>) -> MutexGuard<'_, RateLimiter> {
    l.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
}

impl LearningStep {
    /// The learning side of `run` (a new one, or one loaded from its checkpoint), writing to
    /// `out`, its curve so far `curve`, started as `start` says (its first update,
    /// [`RunStart::rate_limiter`]).
    pub fn new(
        run: Loaded,
        out: &Path,
        curve: Vec<CurvePoint>,
        start: RunStart,
    ) -> Result<Self, AgentError> {
        let Loaded {
            meta,
            learner,
            terrain,
        } = run;
        let t = &meta.agent.train;
        let batch = meta.agent.sac.batch_size;
        let buffer = ReplayBuffer::new(
            ExperienceShape::of(meta.method, &meta.model.game),
            t.buffer_size,
        )?;
        let demos = match &t.demos {
            Some(dir) => Some(load_demos_for(&meta, Path::new(dir))?),
            None => None,
        };
        std::fs::create_dir_all(out).map_err(|e| AgentError::io(out, e))?;
        let stats = EpisodeStats::from_curve(curve, t.window);
        let limiter = Arc::new(Mutex::new(start.rate_limiter(t, batch)));
        let scalars = ScalarLog::open(out, meta.counters.updates, SCALARS_EVERY)?;
        let eval = PeriodicEval::open(&meta, &terrain, out)?;
        let seeds = StreamSeeds::of(meta.seed, meta.counters.episodes, 0);
        Ok(Self {
            secs0: meta.counters.train_secs,
            batch_rng: ChaCha8Rng::seed_from_u64(seeds.batch),
            meta,
            terrain,
            learner,
            buffer,
            demos,
            limiter,
            stats,
            scalars,
            eval,
            out: out.to_path_buf(),
            last: UpdateStats::default(),
            since: Instant::now(),
            last_checkpoint: Instant::now(),
            rollbacks: 0,
            rollbacks_since_save: 0,
            diverged_at: None,
            diverge_at: None,
            diverge_repeats: false,
        })
    }

    /// Starts the clock of training seconds (and of checkpoints) from now.
    pub fn begin(&mut self) {
        self.secs0 = self.meta.counters.train_secs;
        self.since = Instant::now();
        self.last_checkpoint = Instant::now();
    }

    /// Training seconds so far, over all invocations.
    pub fn secs(&self) -> f64 {
        self.secs0 + self.since.elapsed().as_secs_f64()
    }

    /// Brings the counters' training seconds up to now.
    pub fn tick(&mut self) {
        self.meta.counters.train_secs = self.secs();
    }

    /// Adds one experience to the replay buffer.
    pub fn push(&mut self, e: &Experience) -> Result<(), AgentError> {
        self.buffer.push(e)
    }

    /// Adds one borrowed experience to the replay buffer.
    pub fn push_row(&mut self, r: &Row<'_>) -> Result<(), AgentError> {
        self.buffer.push_row(r)
    }

    /// `n` transitions went into the replay ([`LearningStep::push`]): they are counted and
    /// earn their updates ([`RateLimiter::inserted`]).
    pub fn inserted(&mut self, n: usize) {
        self.meta.counters.transitions += n as u64;
        lock_limiter(&self.limiter).inserted(n, self.buffer.len());
    }

    /// Counts a finished episode and records it in the statistics.
    pub fn finish_episode(&mut self, r: EpisodeRecord, end: Option<EpisodeEnd>) {
        self.meta.counters.episodes += 1;
        let secs = self.secs();
        self.stats.finish(&self.meta.counters, r, end, secs);
    }

    /// Updates owed by the rate limiter.
    pub fn owed(&self) -> f64 {
        lock_limiter(&self.limiter).owed()
    }

    /// Does up to `most` of the updates the rate limiter has earned: each samples a minibatch,
    /// updates, and records the scalars. An update the learner refuses (its loss not finite) has
    /// changed nothing and is not counted; it spends its credit. Weights that are not finite
    /// after the updates (a loss that became so after the optimisers stepped, or any other
    /// cause) are never kept: the learner goes back to the last checkpoint and training goes on
    /// from there ([`LearningStep::rollbacks`]); after [`MAX_ROLLBACKS_IN_A_ROW`] without a
    /// checkpoint written between, this is an error. Returns the updates done.
    pub fn update(&mut self, most: usize) -> Result<usize, AgentError> {
        let batch = self.meta.agent.sac.batch_size;
        let device = self.learner.device();
        let mut done = 0;
        for _ in 0..most {
            if !lock_limiter(&self.limiter).try_update() {
                break;
            }
            let b = match &self.demos {
                Some(d) => self.buffer.sample_mixed(
                    d,
                    self.meta.agent.train.demo_share,
                    &mut self.batch_rng,
                    batch,
                    device,
                )?,
                None => self.buffer.sample(&mut self.batch_rng, batch, device)?,
            };
            self.last = match self.learner.update(&b) {
                Ok(s) => s,
                // Nothing changed: go on with the next minibatch.
                Err(AgentError::UpdateRefused(why)) => {
                    tracing::warn!("{why}: not applied");
                    continue;
                }
                Err(AgentError::Diverged(why)) => {
                    self.roll_back(&why)?;
                    return Ok(done);
                }
                Err(e) => return Err(e),
            };
            done += 1;
            self.meta.counters.updates += 1;
            self.tick();
            let stats = &self.stats;
            self.scalars
                .record(&self.meta.counters, || stats.summary(), &self.last)?;
            if self.diverge_at == Some(self.meta.counters.updates) {
                if !self.diverge_repeats {
                    self.diverge_at = None;
                }
                self.learner.poison_weights();
            }
            // Checked after every update: the next one would sample from weights not finite.
            if let Some(name) = self.learner.first_non_finite() {
                let why = format!(
                    "after update {}: {name} is not finite",
                    self.meta.counters.updates
                );
                self.roll_back(&why)?;
                break;
            }
        }
        Ok(done)
    }

    /// Goes back to the checkpoint in the run folder: its weights, optimiser state and update
    /// count (the transitions and episodes stay: the data is not what is undone).
    fn roll_back(&mut self, why: &str) -> Result<(), AgentError> {
        if self.rollbacks_since_save >= MAX_ROLLBACKS_IN_A_ROW {
            return Err(AgentError::Diverged(format!(
                "{why}; {MAX_ROLLBACKS_IN_A_ROW} returns to the last checkpoint in a row did not help"
            )));
        }
        let saved = crate::checkpoint::read_checkpoint_meta(&self.out).map_err(|e| {
            AgentError::Diverged(format!("{why}; no checkpoint to go back to: {e}"))
        })?;
        crate::checkpoint::load_weights(&self.out, &saved, &mut self.learner)?;
        self.diverged_at = Some(self.meta.counters.updates);
        self.meta.counters.updates = saved.counters.updates;
        self.meta.weights = saved.weights;
        self.meta.optimiser_steps = saved.optimiser_steps;
        self.rollbacks += 1;
        self.rollbacks_since_save += 1;
        tracing::error!(
            "{why}: the weights are not kept; back to the checkpoint at update {} (rollback {}), \
             training goes on",
            saved.counters.updates,
            self.rollbacks
        );
        Ok(())
    }

    /// Times the learner went back to the last checkpoint because its weights were not finite.
    pub fn rollbacks(&self) -> u64 {
        self.rollbacks
    }

    /// Fault injection for tests: the weights become NaN after update `update` (once), as a
    /// diverging update would leave them.
    pub fn diverge_at(&mut self, update: Option<u64>) {
        self.diverge_at = update;
    }

    /// Fault injection for tests: as [`Self::diverge_at`], every time the run reaches `update`
    /// (a run whose data keeps diverging).
    pub fn diverge_every_time_at(&mut self, update: Option<u64>) {
        self.diverge_at = update;
        self.diverge_repeats = true;
    }

    /// Runs the periodic evaluation when it is due. A side job: its failure is reported, and
    /// training goes on.
    pub fn evaluate_if_due(&mut self) {
        let updates = self.meta.counters.updates;
        if let Some(eval) = self.eval.as_mut().filter(|e| e.due(updates)) {
            if let Err(e) = eval.run(&self.learner, &self.meta, &self.terrain, self.stats.curve()) {
                tracing::error!("periodic evaluation at {updates} updates: {e}");
            }
            self.tick();
        }
    }

    /// Whether `train.checkpoint_secs` have passed since the last checkpoint was due (the clock
    /// starts again when it says so).
    pub fn checkpoint_due(&mut self) -> bool {
        let due =
            self.last_checkpoint.elapsed().as_secs_f64() >= self.meta.agent.train.checkpoint_secs;
        if due {
            self.last_checkpoint = Instant::now();
        }
        due
    }

    /// Writes the checkpoint and the learning curve (atomically), the scalars flushed first.
    pub fn save(&mut self) -> Result<(), AgentError> {
        self.scalars.flush()?;
        save_checkpoint(&self.out, &mut self.meta, &self.learner, self.stats.curve())?;
        // Recovered only once past the update where it last diverged: a checkpoint written on
        // the way back there would otherwise let a run that keeps diverging roll back for ever.
        if self
            .diverged_at
            .is_none_or(|d| self.meta.counters.updates > d)
        {
            self.rollbacks_since_save = 0;
        }
        Ok(())
    }

    /// The learner.
    pub fn learner(&self) -> &Learner {
        &self.learner
    }

    /// The run's description; its counters are current.
    pub fn meta(&self) -> &CheckpointMeta {
        &self.meta
    }

    /// The run's description, for what a wiring records in it (the learner's replay-log count).
    pub fn meta_mut(&mut self) -> &mut CheckpointMeta {
        &mut self.meta
    }

    /// The field.
    pub fn terrain(&self) -> &Arc<Terrain> {
        &self.terrain
    }

    /// The replay buffer.
    pub fn buffer(&self) -> &ReplayBuffer {
        &self.buffer
    }

    /// The episode statistics.
    pub fn stats(&self) -> &EpisodeStats {
        &self.stats
    }

    /// AER/AES/ASR over the last `window` episodes.
    pub fn recent(&self) -> Summary {
        self.stats.summary()
    }

    /// The newest update's statistics.
    pub fn last(&self) -> &UpdateStats {
        &self.last
    }

    /// The run's rate limiter, to share with an inserting side that runs apart.
    pub fn limiter(&self) -> Arc<Mutex<RateLimiter>> {
        self.limiter.clone()
    }
}
