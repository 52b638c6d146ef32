//! Single-process training (Algorithm 1): a [`VecEnv`] feeds a [`ReplayBuffer`], the [`Learner`]
//! updates from batches of it, checkpoints are written atomically and can be resumed.
//!
//! **Schedule** (our choice; Algorithm 1 updates once per episode, which is too few on one
//! machine): `envs` games step together; the first `warmup` transitions use uniform random actions;
//! after that the learner does `update_ratio` updates per transition collected.
//!
//! **Determinism**: the field, the episode starts, the random warm-up, the policy's draws, the
//! minibatch indices (all ChaCha8 from the run's seed) and libtorch's generator (`tch::manual_seed`,
//! used only by the update's reparameterised samples) are seeded, and torch
//! runs with a fixed number of threads, so the same seed and budget in episodes give the same
//! weights. A resumed run is reproducible from its checkpoint, but is not bit-identical to a run
//! that never stopped: the replay buffer is not saved (it would be up to 1.6 GB) and the streams
//! are reseeded from `(seed, episodes done)`.
//!
//! **Checkpoints** and the configuration live in [`crate::checkpoint`] and [`crate::config`]; their
//! names are re-exported here, where the callers have always found them.

use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use tch::Device;

use hexgait_core::metrics::{EpisodeRecord, Summary};
use hexgait_core::terrain::{FieldFamily, Terrain};
use hexgait_core::ModelConfig;

use crate::buffer::{ExperienceShape, ReplayBuffer};
use crate::checkpoint::threads;
use crate::error::AgentError;
use crate::periodic::PeriodicEval;
use crate::policy::Draw;
use crate::rollout::{Acting, EpisodeEnd, ThreadedTfm, VecEnv};
use crate::sac::{Learner, UpdateStats};
use crate::spec::Method;

pub use crate::checkpoint::{
    load_checkpoint, new_run, read_checkpoint_meta, resume_run, save_checkpoint,
    seed_torch_on_resume, training_fields, write_atomic, CheckpointMeta, Counters, CurvePoint,
    FieldInfo, Loaded, CHECKPOINT_FILE, CURVE_FILE,
};
pub use crate::config::{AgentConfig, TrainConfig};

/// How long to train; the first limit reached stops the run. Counts are totals over resumes.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Budget {
    /// Wall-clock seconds of this invocation.
    pub seconds: Option<f64>,
    /// Total episodes.
    pub episodes: Option<u64>,
}

/// What the trainer reports while it runs.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Progress {
    /// Counters.
    pub counters: Counters,
    /// Over the last `window` episodes.
    pub recent: Summary,
    /// Updates per second in this invocation.
    pub updates_per_sec: f64,
    /// Last update's statistics.
    pub last: UpdateStats,
    /// Fraction of the budget used, when it is known.
    pub fraction: Option<f64>,
    /// Mean share of feasible steps over the last `window` episodes.
    pub feasible_share: f64,
    /// Mean distance left at the end over the last `window` episodes [mm].
    pub remaining_mm: f64,
    /// Transitions in the replay buffer.
    pub replay_size: usize,
    /// Its capacity.
    pub replay_capacity: usize,
}

/// The update-to-data ratio, as in DeepMind's Reverb rate limiter (`SampleToInsertRatio`): once the
/// replay holds `min_size` transitions, every inserted transition earns `ratio` updates, and an
/// update spends one. The single-process trainer and the learner process both ask it, so the ratio
/// is the same whatever the number of actors. It governs both sides, as Reverb's does: the
/// updating side spends what is earned ([`RateLimiter::try_update`]), and the inserting side asks
/// [`RateLimiter::insert_allowed`] before it takes more, so that no more than `max_owed` updates
/// are ever owed (the learner's writer: its actors then wait for acknowledgements). In one thread
/// (the single-process trainer) inserts and updates alternate and nothing is held back;
/// [`RateLimiter::owed`] says how far the updates are behind.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RateLimiter {
    ratio: f64,
    min_size: usize,
    credit: f64,
    /// Most updates owed before [`RateLimiter::insert_allowed`] says no (`f64::INFINITY`: never).
    #[serde(default = "unbounded")]
    max_owed: f64,
    /// Transitions acknowledged to their senders and not inserted yet (the learner's writer).
    #[serde(default)]
    pending: u64,
    /// The replay's size at the last insert.
    #[serde(default)]
    size: usize,
}

fn unbounded() -> f64 {
    f64::INFINITY
}

impl RateLimiter {
    /// `ratio` updates per inserted transition once the replay holds `min_size`; inserts are
    /// never held back ([`RateLimiter::with_max_owed`] bounds them).
    pub fn new(ratio: f64, min_size: usize) -> Self {
        Self {
            ratio,
            min_size,
            credit: 0.0,
            max_owed: f64::INFINITY,
            pending: 0,
            size: 0,
        }
    }

    /// Holds inserts back while more than `max_owed` updates would be owed
    /// ([`RateLimiter::insert_allowed`]).
    pub fn with_max_owed(mut self, max_owed: f64) -> Self {
        self.max_owed = max_owed;
        self
    }

    /// `n` transitions were inserted; the replay now holds `size`.
    pub fn inserted(&mut self, n: usize, size: usize) {
        if size >= self.min_size {
            self.credit += n as f64 * self.ratio;
        }
        self.size = size;
        self.pending = self.pending.saturating_sub(n as u64);
    }

    /// `n` transitions were taken from a sender (acknowledged) and will be inserted later: the
    /// inserting side's half of the limiter, which the learner's writer asks before it takes
    /// more ([`RateLimiter::insert_allowed`]).
    pub fn acknowledged(&mut self, n: u64) {
        self.pending += n;
    }

    /// Whether `extra` more transitions may be taken: the updates owed once they and those
    /// taken before ([`RateLimiter::acknowledged`]) are inserted stay at most `max_owed`.
    /// Counted from what was taken, not from what has been inserted, so a burst is held back
    /// before it is taken.
    pub fn insert_allowed(&self, extra: u64) -> bool {
        let coming = self.pending + extra;
        let before_min = self.min_size.saturating_sub(self.size) as u64;
        let earning = coming.saturating_sub(before_min);
        self.credit + earning as f64 * self.ratio <= self.max_owed
    }

    /// Takes one update if one is earned.
    pub fn try_update(&mut self) -> bool {
        if self.credit >= 1.0 {
            self.credit -= 1.0;
            true
        } else {
            false
        }
    }

    /// Updates earned and not done yet.
    pub fn owed(&self) -> f64 {
        self.credit
    }

    /// The replay size below which nothing is earned.
    pub fn min_size(&self) -> usize {
        self.min_size
    }
}

/// The learning curve and the moving window of the last episodes (section 4.1's ASR over 200).
#[derive(Debug, Clone, Default)]
pub struct EpisodeStats {
    window: usize,
    recent: VecDeque<EpisodeRecord>,
    curve: Vec<CurvePoint>,
}

impl EpisodeStats {
    /// Statistics that go on from a saved curve.
    pub fn from_curve(curve: Vec<CurvePoint>, window: usize) -> Self {
        let recent = curve
            .iter()
            .rev()
            .take(window)
            .rev()
            .map(|p| EpisodeRecord {
                steps: p.steps,
                distance_mm: p.steps as f64 / p.steps_per_mm.max(1e-12),
                total_reward: Some(p.reward_per_step * p.steps as f64),
                success: p.success,
            })
            .collect();
        Self {
            window,
            recent,
            curve,
        }
    }

    /// Records a finished episode; `counters` already count it.
    pub fn finish(
        &mut self,
        counters: &Counters,
        r: EpisodeRecord,
        end: Option<EpisodeEnd>,
        secs: f64,
    ) {
        self.recent.push_back(r);
        while self.recent.len() > self.window {
            self.recent.pop_front();
        }
        self.curve.push(CurvePoint {
            episode: counters.episodes,
            transitions: counters.transitions,
            updates: counters.updates,
            secs,
            steps: r.steps,
            reward_per_step: r.total_reward.unwrap_or(0.0) / r.steps.max(1) as f64,
            steps_per_mm: r.steps as f64 / r.distance_mm.max(1e-9),
            success: r.success,
            remaining_mm: end.map_or(0.0, |e| e.remaining_mm),
            feasible_share: end.map_or(0.0, |e| e.feasible_share),
        });
    }

    /// AER/AES/ASR over the window.
    pub fn summary(&self) -> Summary {
        Summary::of(&self.recent.iter().copied().collect::<Vec<_>>())
    }

    /// The curve, one point per finished episode.
    pub fn curve(&self) -> &[CurvePoint] {
        &self.curve
    }

    /// Mean of `f` over the window's curve points.
    fn tail_mean(&self, f: fn(&CurvePoint) -> f64) -> f64 {
        let tail: Vec<&CurvePoint> = self.curve.iter().rev().take(self.window).collect();
        tail.iter().map(|p| f(p)).sum::<f64>() / tail.len().max(1) as f64
    }

    /// Mean share of feasible steps over the window.
    pub fn feasible_share(&self) -> f64 {
        self.tail_mean(|p| p.feasible_share)
    }

    /// Mean distance left at the end over the window [mm].
    pub fn remaining_mm(&self) -> f64 {
        self.tail_mean(|p| p.remaining_mm)
    }
}

/// How a run begins: what it waits for before its first update, and whether it acts at random
/// first. One rule for the single-process [`Trainer`], the learner process (its first update) and
/// the actor (its warm-up actions).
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

/// A training run on one field.
#[derive(Debug)]
pub struct Trainer {
    meta: CheckpointMeta,
    terrain: Arc<Terrain>,
    learner: Learner,
    buffer: ReplayBuffer,
    env: VecEnv,
    oracle: ThreadedTfm,
    warmup_rng: ChaCha8Rng,
    act_rng: ChaCha8Rng,
    batch_rng: ChaCha8Rng,
    stats: EpisodeStats,
    limiter: RateLimiter,
    out: PathBuf,
    start: RunStart,
    last: UpdateStats,
    scalars: ScalarLog,
    eval: Option<PeriodicEval>,
}

impl Trainer {
    /// A new run of `method` on `terrain`, writing to `out`.
    pub fn new(
        method: Method,
        model: ModelConfig,
        agent: AgentConfig,
        terrain: Arc<Terrain>,
        seed: u64,
        out: &Path,
    ) -> Result<Self, AgentError> {
        let (meta, learner) = new_run(method, model, agent, &terrain, seed)?;
        Self::assemble(meta, terrain, learner, out, Vec::new(), RunStart::Fresh)
    }

    /// A new run of `method` over the fields of `family` (each episode on a field drawn from it),
    /// writing to `out`; the checkpoint records the family.
    pub fn new_on_family(
        method: Method,
        model: ModelConfig,
        agent: AgentConfig,
        family: FieldFamily,
        seed: u64,
        out: &Path,
    ) -> Result<Self, AgentError> {
        family.validate()?;
        let terrain = Arc::new(family.generate(0, &model.terrain)?);
        let (mut meta, learner) = new_run(method, model, agent, &terrain, seed)?;
        meta.family = Some(family);
        Self::assemble(meta, terrain, learner, out, Vec::new(), RunStart::Fresh)
    }

    /// Continues the run saved in `dir` (written back to `dir`).
    pub fn resume(dir: &Path) -> Result<Self, AgentError> {
        let (l, curve) = resume_run(dir)?;
        Self::assemble(l.meta, l.terrain, l.learner, dir, curve, RunStart::Resumed)
    }

    /// Fine-tunes the policy saved in `from` on another field (Table 5): weights and optimiser
    /// state are kept, counters start at zero, the buffer starts empty and the first update waits
    /// for `train.fine_tune_warmup` transitions of the loaded policy. `agent`, when given,
    /// replaces the checkpoint's agent config, its learner hyperparameters included
    /// ([`Learner::retune`]); one that changes the networks' shape is refused. The optimisers step
    /// with `train.fine_tune_lr` (when set), which the new run's `sac.lr` records.
    pub fn fine_tune(
        from: &Path,
        terrain: Arc<Terrain>,
        seed: u64,
        out: &Path,
        agent: Option<AgentConfig>,
    ) -> Result<Self, AgentError> {
        let l = load_checkpoint(from, Device::cuda_if_available())?;
        let mut meta = l.meta;
        if let Some(a) = agent {
            a.validate()?;
            meta.agent = a;
        }
        if let Some(lr) = meta.agent.train.fine_tune_lr {
            meta.agent.sac.lr = lr;
        }
        threads(&meta.agent.train);
        tch::manual_seed(seed as i64);
        meta.seed = seed;
        meta.field = FieldInfo::of(&terrain);
        meta.terrain = terrain.data().clone();
        meta.family = None;
        meta.counters = Counters::default();
        meta.init_from = Some(from.display().to_string());
        let mut learner = l.learner;
        learner.retune(&meta.agent.sac)?;
        learner.updates = 0;
        Self::assemble(meta, terrain, learner, out, Vec::new(), RunStart::FineTune)
    }

    fn assemble(
        meta: CheckpointMeta,
        terrain: Arc<Terrain>,
        learner: Learner,
        out: &Path,
        curve: Vec<CurvePoint>,
        start: RunStart,
    ) -> Result<Self, AgentError> {
        let m = meta.method;
        let t = &meta.agent.train;
        let seeds = StreamSeeds::of(meta.seed, meta.counters.episodes, 0);
        let env = VecEnv::training(
            m,
            &meta.model,
            training_fields(&meta, &terrain)?,
            t.envs,
            seeds.env,
            t.curriculum(),
            meta.counters.episodes,
        )?
        .with_returns(meta.agent.sac.n_step, meta.agent.sac.gamma)?;
        let oracle = ThreadedTfm::new(meta.model.build_tfm(m.gait())?, t.tfm_threads);
        let buffer = ReplayBuffer::new(ExperienceShape::of(m, &meta.model.game), t.buffer_size)?;
        std::fs::create_dir_all(out).map_err(|e| AgentError::io(out, e))?;
        let stats = EpisodeStats::from_curve(curve, t.window);
        let batch = meta.agent.sac.batch_size;
        let limiter = start.rate_limiter(t, batch);
        let scalars = ScalarLog::open(out, meta.counters.updates, SCALARS_EVERY)?;
        let eval = PeriodicEval::open(&meta, &terrain, out)?;
        Ok(Self {
            scalars,
            eval,
            warmup_rng: ChaCha8Rng::seed_from_u64(seeds.warmup),
            act_rng: ChaCha8Rng::seed_from_u64(seeds.act),
            batch_rng: ChaCha8Rng::seed_from_u64(seeds.batch),
            meta,
            terrain,
            learner,
            buffer,
            env,
            oracle,
            stats,
            limiter,
            out: out.to_path_buf(),
            start,
            last: UpdateStats::default(),
        })
    }

    /// The learner.
    pub fn learner(&self) -> &Learner {
        &self.learner
    }

    /// The checkpoint description (counters are current).
    pub fn meta(&self) -> &CheckpointMeta {
        &self.meta
    }

    /// The field.
    pub fn terrain(&self) -> &Arc<Terrain> {
        &self.terrain
    }

    /// The learning curve so far.
    pub fn curve(&self) -> &[CurvePoint] {
        self.stats.curve()
    }

    /// The replay buffer.
    pub fn buffer(&self) -> &ReplayBuffer {
        &self.buffer
    }

    /// AER/AES/ASR over the last `window` episodes.
    pub fn recent(&self) -> Summary {
        self.stats.summary()
    }

    /// Trains until the budget is used, calling `progress` about twice a second and writing a
    /// checkpoint every `checkpoint_secs` and at the end.
    pub fn run(
        &mut self,
        budget: Budget,
        progress: &mut dyn FnMut(&Progress),
    ) -> Result<(), AgentError> {
        let t0 = Instant::now();
        let secs0 = self.meta.counters.train_secs;
        let updates0 = self.meta.counters.updates;
        let mut last_report = Instant::now();
        let mut last_ckpt = Instant::now();
        let cfg = self.meta.agent.train.clone();
        let batch = self.meta.agent.sac.batch_size;
        let device = self.learner.device();
        loop {
            let elapsed = t0.elapsed().as_secs_f64();
            let done_time = budget.seconds.is_some_and(|s| elapsed >= s);
            let done_eps = budget
                .episodes
                .is_some_and(|e| self.meta.counters.episodes >= e);
            if done_time || done_eps {
                break;
            }
            let acting = if self
                .start
                .acts_randomly(self.meta.counters.transitions, &cfg)
            {
                Acting::Random(&mut self.warmup_rng)
            } else {
                Acting::Policy(self.learner.policy(), Draw::Sample(&mut self.act_rng))
            };
            let steps = self.env.step(acting, &mut self.oracle)?;
            for s in &steps {
                for e in &s.experiences {
                    self.buffer.push(e)?;
                }
                self.meta.counters.transitions += 1;
                if let Some(r) = s.finished {
                    self.finish_episode(r, s.end, secs0 + t0.elapsed().as_secs_f64());
                    if budget
                        .episodes
                        .is_some_and(|e| self.meta.counters.episodes >= e)
                    {
                        break;
                    }
                }
            }
            self.limiter.inserted(steps.len(), self.buffer.len());
            while self.limiter.try_update() {
                let b = self.buffer.sample(&mut self.batch_rng, batch, device)?;
                self.last = match self.learner.update(&b) {
                    Ok(s) => s,
                    // Nothing changed: go on with the next minibatch.
                    Err(AgentError::UpdateRefused(why)) => {
                        tracing::warn!("{why}: not applied");
                        continue;
                    }
                    Err(e) => return Err(e),
                };
                self.meta.counters.updates += 1;
                self.meta.counters.train_secs = secs0 + t0.elapsed().as_secs_f64();
                let stats = &self.stats;
                self.scalars
                    .record(&self.meta.counters, || stats.summary(), &self.last)?;
            }
            self.meta.counters.train_secs = secs0 + t0.elapsed().as_secs_f64();
            if let Some(eval) = self
                .eval
                .as_mut()
                .filter(|e| e.due(self.meta.counters.updates))
            {
                // A side job: its failure is reported, and training goes on.
                if let Err(e) =
                    eval.run(&self.learner, &self.meta, &self.terrain, self.stats.curve())
                {
                    tracing::error!(
                        "periodic evaluation at {} updates: {e}",
                        self.meta.counters.updates
                    );
                }
                self.meta.counters.train_secs = secs0 + t0.elapsed().as_secs_f64();
            }
            if last_report.elapsed().as_secs_f64() >= 0.5 {
                last_report = Instant::now();
                progress(&self.progress(&budget, t0, updates0));
            }
            if last_ckpt.elapsed().as_secs_f64() >= cfg.checkpoint_secs {
                last_ckpt = Instant::now();
                self.save()?;
            }
        }
        self.meta.counters.train_secs = secs0 + t0.elapsed().as_secs_f64();
        progress(&self.progress(&budget, t0, updates0));
        self.save()
    }

    fn progress(&self, budget: &Budget, t0: Instant, updates0: u64) -> Progress {
        let el = t0.elapsed().as_secs_f64();
        let f_time = budget.seconds.map(|s| el / s.max(1e-9));
        let f_eps = budget
            .episodes
            .map(|e| self.meta.counters.episodes as f64 / e.max(1) as f64);
        let fraction = match (f_time, f_eps) {
            (Some(a), Some(b)) => Some(a.max(b)),
            (a, b) => a.or(b),
        };
        Progress {
            feasible_share: self.stats.feasible_share(),
            remaining_mm: self.stats.remaining_mm(),
            counters: self.meta.counters,
            recent: self.recent(),
            updates_per_sec: (self.meta.counters.updates - updates0) as f64 / el.max(1e-9),
            last: self.last,
            fraction: fraction.map(|f| f.min(1.0)),
            replay_size: self.buffer.len(),
            replay_capacity: self.buffer.capacity(),
        }
    }

    fn finish_episode(&mut self, r: EpisodeRecord, end: Option<EpisodeEnd>, secs: f64) {
        self.meta.counters.episodes += 1;
        self.stats.finish(&self.meta.counters, r, end, secs);
    }

    /// Writes the checkpoint and the learning curve (atomically, see the module docs).
    pub fn save(&mut self) -> Result<(), AgentError> {
        self.scalars.flush()?;
        save_checkpoint(&self.out, &mut self.meta, &self.learner, self.stats.curve())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_rate_limiter_earns_nothing_below_its_minimum_size_and_ratio_updates_above() {
        let mut sut = RateLimiter::new(0.25, 100);
        sut.inserted(80, 80);
        assert!(
            !sut.try_update(),
            "below the minimum size nothing is earned"
        );
        sut.inserted(20, 100);
        let mut n = 0;
        while sut.try_update() {
            n += 1;
        }
        assert_eq!(n, 5, "20 transitions at 0.25 earn 5 updates");
        // Many small inserts from several actors earn the same as one large one.
        for _ in 0..40 {
            sut.inserted(1, 200);
        }
        let mut m = 0;
        while sut.try_update() {
            m += 1;
        }
        assert_eq!(m, 10);
        assert!(sut.owed() < 1.0);
    }

    #[test]
    fn the_inserting_side_is_held_back_once_what_it_took_would_owe_more_than_max_owed() {
        // 0.5 updates a transition from 100 transitions on, at most 10 owed.
        let mut sut = RateLimiter::new(0.5, 100).with_max_owed(10.0);
        // Below the minimum size nothing is earned: 100 transitions may come at once, and 20
        // more (10 updates) on top of them.
        assert!(sut.insert_allowed(120));
        assert!(!sut.insert_allowed(121));
        sut.acknowledged(110);
        // Taken, not inserted yet: 10 earning transitions are on their way, 5 updates.
        assert!(sut.insert_allowed(10));
        assert!(!sut.insert_allowed(11));
        // The batch that reaches the minimum size earns for all its transitions, as the
        // trainer's limiter always has: more than 10 owed, nothing more may come.
        sut.inserted(110, 110);
        assert_eq!(sut.owed(), 55.0);
        assert!(!sut.insert_allowed(0));
        while sut.try_update() {}
        // Updates done free room again.
        assert!(sut.insert_allowed(20) && !sut.insert_allowed(21));
        // The single-process trainer's limiter never holds an insert back.
        let free = RateLimiter::new(0.5, 0);
        assert!(free.insert_allowed(u64::MAX / 4));
    }

    #[test]
    fn episode_stats_keep_the_window_and_go_on_from_a_saved_curve() {
        let mut sut = EpisodeStats::from_curve(Vec::new(), 2);
        let mut c = Counters::default();
        for (i, success) in [false, true, true].into_iter().enumerate() {
            c.episodes += 1;
            let r = EpisodeRecord {
                steps: 10 + i,
                distance_mm: 400.0,
                total_reward: Some(1.0),
                success,
            };
            sut.finish(&c, r, None, i as f64);
        }
        assert_eq!(sut.curve().len(), 3);
        assert_eq!(sut.summary().asr, 1.0, "the window holds the last two");
        let again = EpisodeStats::from_curve(sut.curve().to_vec(), 2);
        assert_eq!(again.summary().asr, 1.0);
        assert_eq!(again.summary().episodes, 2);
    }
}

/// Name of the learner's scalar log in a run folder.
pub const SCALARS_FILE: &str = "scalars.jsonl";

/// Updates between two lines of [`SCALARS_FILE`].
pub const SCALARS_EVERY: u64 = 10;

/// One line of [`SCALARS_FILE`]: the learner's state after `updates` updates. Schema in
/// `docs/cli.md`; every number is finite or the line is not written.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ScalarRecord {
    /// Training seconds so far (over all invocations).
    pub secs: f64,
    /// Updates so far.
    pub updates: u64,
    /// Transitions so far.
    pub transitions: u64,
    /// Finished episodes so far.
    pub episodes: u64,
    /// Success rate over the last window of episodes, in `[0, 1]`.
    pub train_asr: f64,
    /// Average episode reward per step over the window (0 before any).
    pub train_aer: f64,
    /// Average steps per millimetre over the window.
    pub train_aes: f64,
    /// The last update's statistics (losses, temperatures, entropies, mean Q).
    #[serde(flatten)]
    pub last: UpdateStats,
}

/// Appends a [`ScalarRecord`] every `every` updates to `DIR/scalars.jsonl`, so other tools can
/// read a run as it goes. Opening for a resumed run drops the lines past the checkpoint's update
/// count (a run killed after its last checkpoint wrote them; the resumed run writes them again),
/// so each update count appears once. Each line is flushed as it is written (a live view reads
/// the file as it grows).
#[derive(Debug)]
pub struct ScalarLog {
    out: std::io::BufWriter<std::fs::File>,
    path: PathBuf,
    every: u64,
    last: u64,
}

impl ScalarLog {
    /// Opens (or creates) the log of the run in `dir`, keeping the lines up to `updates`.
    pub fn open(dir: &Path, updates: u64, every: u64) -> Result<Self, AgentError> {
        let path = dir.join(SCALARS_FILE);
        let err = |e: std::io::Error| AgentError::Checkpoint(format!("{}: {e}", path.display()));
        let kept: String = match std::fs::read_to_string(&path) {
            Ok(text) => text
                .lines()
                .filter(|l| {
                    serde_json::from_str::<ScalarRecord>(l).is_ok_and(|r| r.updates <= updates)
                })
                .map(|l| format!("{l}\n"))
                .collect(),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => String::new(),
            Err(e) => return Err(err(e)),
        };
        // Rewritten whole through a rename, so a crash here leaves the old file.
        let tmp = dir.join(format!("{SCALARS_FILE}.tmp"));
        std::fs::write(&tmp, kept).map_err(err)?;
        std::fs::rename(&tmp, &path).map_err(err)?;
        let file = std::fs::OpenOptions::new()
            .append(true)
            .open(&path)
            .map_err(err)?;
        Ok(Self {
            out: std::io::BufWriter::new(file),
            path,
            every: every.max(1),
            last: updates,
        })
    }

    /// Writes a line when `every` updates have passed since the last one; `recent` (the window's
    /// summary) is computed only then.
    pub fn record(
        &mut self,
        counters: &Counters,
        recent: impl FnOnce() -> Summary,
        last: &UpdateStats,
    ) -> Result<(), AgentError> {
        if counters.updates < self.last + self.every {
            return Ok(());
        }
        self.last = counters.updates;
        let recent = recent();
        let r = ScalarRecord {
            secs: counters.train_secs,
            updates: counters.updates,
            transitions: counters.transitions,
            episodes: counters.episodes,
            train_asr: recent.asr,
            train_aer: recent.aer.unwrap_or(0.0),
            train_aes: recent.aes,
            last: *last,
        };
        let l = &r.last;
        let finite = [
            r.secs,
            r.train_asr,
            r.train_aer,
            r.train_aes,
            l.critic_loss,
            l.policy_loss,
            l.alpha_discrete,
            l.alpha_continuous,
            l.entropy_discrete,
            l.entropy_continuous,
            l.q_mean,
        ]
        .iter()
        .all(|v| v.is_finite());
        // A non-finite number has no JSON form; the update itself reports it.
        let line = match serde_json::to_string(&r) {
            Ok(line) if finite => line,
            _ => return Ok(()),
        };
        use std::io::Write;
        writeln!(self.out, "{line}")
            .map_err(|e| AgentError::Checkpoint(format!("{}: {e}", self.path.display())))?;
        // Every line reaches the file (one every 10 updates: cheap), so a live view sees it.
        self.flush()
    }

    /// Writes what is buffered to the file.
    pub fn flush(&mut self) -> Result<(), AgentError> {
        use std::io::Write;
        self.out
            .flush()
            .map_err(|e| AgentError::Checkpoint(format!("{}: {e}", self.path.display())))
    }
}
