//! Single-process training (Algorithm 1): the acting step ([`ActingStep`]) feeds the learning
//! step ([`LearningStep`]) in one thread; checkpoints are written atomically and can be resumed.
//! The service's actor and learner call the same two steps ([`crate::steps`]).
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
//! **Checkpoints** and the configuration live in [`crate::checkpoint`] and [`crate::config`].

use std::path::Path;
use std::sync::Arc;
use std::time::Instant;

use serde::{Deserialize, Serialize};

use hexgait_core::metrics::Summary;
use hexgait_core::terrain::{FieldFamily, Terrain};
use hexgait_core::ModelConfig;

use crate::buffer::ReplayBuffer;
use crate::checkpoint::threads;
use crate::checkpoint::{
    load_checkpoint, new_run, resume_run, CheckpointMeta, Counters, CurvePoint, FieldInfo, Loaded,
};
use crate::config::AgentConfig;
use crate::error::AgentError;
use crate::rollout::ThreadedTfm;
use crate::sac::{Learner, UpdateStats};
use crate::spec::Method;
use crate::steps::{ActingStep, LearningStep, RunStart};

/// How long to train; the first limit reached stops the run. Counts are totals over resumes.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Budget {
    /// Wall-clock seconds of this invocation.
    pub seconds: Option<f64>,
    /// Total episodes.
    pub episodes: Option<u64>,
    /// Total transitions (the replay's inserts; checked between two steps of the games, so a
    /// run may pass it by up to `train.envs - 1`).
    #[serde(default)]
    pub transitions: Option<u64>,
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

/// A training run on one field (or family of fields): the two halves of the loop
/// ([`ActingStep`], [`LearningStep`]) in one thread, with the feasibility model on a few threads.
#[derive(Debug)]
pub struct Trainer {
    acting: ActingStep,
    learning: LearningStep,
    oracle: ThreadedTfm,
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
        Self::assemble(
            Loaded::new_run(meta, learner, terrain),
            out,
            Vec::new(),
            RunStart::Fresh,
        )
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
        Self::assemble(
            Loaded::new_run(meta, learner, terrain),
            out,
            Vec::new(),
            RunStart::Fresh,
        )
    }

    /// Continues the run saved in `dir` (written back to `dir`).
    pub fn resume(dir: &Path) -> Result<Self, AgentError> {
        let (l, curve) = resume_run(dir)?;
        let start = RunStart::of(&l.meta);
        Self::assemble(l, dir, curve, start)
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
        let l = load_checkpoint(from, crate::device::device())?;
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
        let run = Loaded::new_run(meta, learner, terrain);
        Self::assemble(run, out, Vec::new(), RunStart::FineTune)
    }

    fn assemble(
        run: Loaded,
        out: &Path,
        curve: Vec<CurvePoint>,
        start: RunStart,
    ) -> Result<Self, AgentError> {
        let (m, t) = (&run.meta, &run.meta.agent.train);
        let acting = ActingStep::new(m, &run.terrain, t.envs, start, 0)?;
        let oracle = ThreadedTfm::new(m.model.build_tfm(m.method.gait())?, t.tfm_threads);
        let learning = LearningStep::new(run, out, curve, start)?;
        Ok(Self {
            acting,
            learning,
            oracle,
        })
    }

    /// The learner.
    pub fn learner(&self) -> &Learner {
        self.learning.learner()
    }

    /// The checkpoint description (counters are current).
    pub fn meta(&self) -> &CheckpointMeta {
        self.learning.meta()
    }

    /// The field.
    pub fn terrain(&self) -> &Arc<Terrain> {
        self.learning.terrain()
    }

    /// The learning curve so far.
    pub fn curve(&self) -> &[CurvePoint] {
        self.learning.stats().curve()
    }

    /// The replay buffer.
    pub fn buffer(&self) -> &ReplayBuffer {
        self.learning.buffer()
    }

    /// AER/AES/ASR over the last `window` episodes.
    pub fn recent(&self) -> Summary {
        self.learning.recent()
    }

    /// Trains until the budget is used, calling `progress` about twice a second and writing a
    /// checkpoint every `checkpoint_secs` and at the end.
    pub fn run(
        &mut self,
        budget: Budget,
        progress: &mut dyn FnMut(&Progress),
    ) -> Result<(), AgentError> {
        let t0 = Instant::now();
        let updates0 = self.meta().counters.updates;
        let mut last_report = Instant::now();
        let episodes_done = |l: &LearningStep| {
            budget
                .episodes
                .is_some_and(|e| l.meta().counters.episodes >= e)
        };
        self.learning.begin();
        loop {
            let done_time = budget
                .seconds
                .is_some_and(|s| t0.elapsed().as_secs_f64() >= s);
            let done_transitions = budget
                .transitions
                .is_some_and(|n| self.meta().counters.transitions >= n);
            if done_time || done_transitions || episodes_done(&self.learning) {
                break;
            }
            let steps = self
                .acting
                .step(self.learning.learner().policy(), &mut self.oracle)?;
            // What the learner process does with an actor's batch: the experiences go into the
            // replay, are counted and earn their updates; finished episodes are recorded. Those
            // after the budget's last episode are left out (the run ends here).
            let mut inserted = 0;
            for s in &steps {
                for e in &s.experiences {
                    self.learning.push(e)?;
                }
                inserted += s.experiences.len();
                if let Some(r) = s.finished {
                    self.learning.finish_episode(r, s.end);
                    if episodes_done(&self.learning) {
                        break;
                    }
                }
            }
            self.learning.inserted(inserted);
            self.learning.update(usize::MAX)?;
            self.learning.tick();
            self.learning.evaluate_if_due();
            if last_report.elapsed().as_secs_f64() >= 0.5 {
                last_report = Instant::now();
                progress(&self.progress(&budget, t0, updates0));
            }
            if self.learning.checkpoint_due() {
                self.save()?;
            }
        }
        self.learning.tick();
        progress(&self.progress(&budget, t0, updates0));
        self.save()
    }

    fn progress(&self, budget: &Budget, t0: Instant, updates0: u64) -> Progress {
        let el = t0.elapsed().as_secs_f64();
        let counters = self.meta().counters;
        let f_time = budget.seconds.map(|s| el / s.max(1e-9));
        let f_eps = budget
            .episodes
            .map(|e| counters.episodes as f64 / e.max(1) as f64);
        let fraction = match (f_time, f_eps) {
            (Some(a), Some(b)) => Some(a.max(b)),
            (a, b) => a.or(b),
        };
        let stats = self.learning.stats();
        Progress {
            feasible_share: stats.feasible_share(),
            remaining_mm: stats.remaining_mm(),
            counters,
            recent: self.recent(),
            updates_per_sec: (counters.updates - updates0) as f64 / el.max(1e-9),
            last: *self.learning.last(),
            fraction: fraction.map(|f| f.min(1.0)),
            replay_size: self.buffer().len(),
            replay_capacity: self.buffer().capacity(),
        }
    }

    /// Writes the checkpoint and the learning curve (atomically, see the module docs).
    pub fn save(&mut self) -> Result<(), AgentError> {
        self.learning.save()
    }
}
