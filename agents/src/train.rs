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
//! **Checkpoint** (a folder): `checkpoint.json` (method, every parameter, the field, counters, the
//! name of the tensor file) and `weights-<updates>.ot` (networks, targets, temperatures, Adam
//! moments). The tensor file is written under a new name first, then `checkpoint.json` is replaced
//! by rename, then older tensor files are removed: a crash at any point leaves a loadable
//! checkpoint. `curve.json` holds one point per finished episode (Fig. 5).

use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use tch::{Device, Tensor};

use hexgait_core::metrics::{EpisodeRecord, Summary};
use hexgait_core::terrain::{FieldFamily, Terrain, TerrainData};
use hexgait_core::ModelConfig;

use crate::buffer::{ExperienceShape, ReplayBuffer};
use crate::error::AgentError;
use crate::periodic::PeriodicEval;
use crate::policy::Draw;
use crate::rollout::{Acting, Curriculum, EpisodeEnd, EvalWeights, ThreadedTfm, VecEnv};
use crate::sac::{Learner, SacConfig, UpdateStats};
use crate::spec::Method;

/// Schedule and bookkeeping of a training run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainConfig {
    /// Games stepped together.
    pub envs: usize,
    /// Transitions with uniform random actions before learning starts.
    pub warmup: usize,
    /// Transitions a fine-tune (`hexgait train --init`) collects with the loaded policy on its
    /// new field before its first update (at least a minibatch; 0 by default). The paper is
    /// silent; a warm-up of 5000 made no difference at `fine_tune_lr` 1e-3
    /// (docs/history/learning.md).
    pub fine_tune_warmup: usize,
    /// The learning rate of a fine-tune's optimisers (`null`: the source's `sac.lr`). 1e-3 by
    /// default: at Table 4's 1e-2 a fine-tune of 100 episodes fell below the direct transfer it
    /// started from, at 1e-3 it did not (docs/history/learning.md).
    pub fine_tune_lr: Option<f64>,
    /// Updates per transition collected, after the warm-up. 0.02 by default: on two cores the
    /// game and the TFM collect about 7 000 transitions a second while the learner does about 9
    /// batch-1024 updates, so fresh data is almost free; 0.05 learnt E3/150 to ASR 45% in 30
    /// minutes where 0.25 learnt 11%, and 0.02 with `sac.lr` 3e-3 to 70% (docs/history/learning.md).
    pub update_ratio: f64,
    /// Replay buffer capacity (Table 4: 1e6).
    pub buffer_size: usize,
    /// Seconds between checkpoints.
    pub checkpoint_secs: f64,
    /// libtorch intra-op threads (0: libtorch's default).
    pub torch_threads: usize,
    /// Threads that solve feasibility batches.
    pub tfm_threads: usize,
    /// Episodes in the moving success rate (section 4.1: 200).
    pub window: usize,
    /// Updates between two evaluations on fixed pairs during training (0: none). Counted in
    /// updates, not seconds, so a seeded run evaluates at the same points every time.
    pub eval_every_updates: u64,
    /// Start/target pairs of each periodic evaluation (appendix D's rules, drawn once).
    pub eval_pairs: usize,
    /// Seed of those pairs (and of the evaluation's stochastic draws).
    pub eval_seed: u64,
    /// Weights the periodic evaluations, `best/`, and the evaluation after `hexgait train` and
    /// `hexgait run` play, and `hexgait eval`'s default: `current` (the policy as trained, the
    /// paper's protocol), `averaged` (its Polyak average, the target policy) or `slow-averaged`
    /// (a slower average, `sac.slow_average_tau`); the averages are our addition,
    /// docs/decisions.md.
    pub eval_weights: EvalWeights,
    /// Training episodes of the start-target distance curriculum (0: none, the paper's
    /// appendix D draw from the first episode; [`Curriculum`]).
    pub curriculum_episodes: u64,
    /// The curriculum's shortest start-target distance at its first episode [m].
    pub curriculum_min_distance: f64,
    /// The curriculum's longest start-target distance at its first episode [m].
    pub curriculum_max_distance: f64,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            envs: 16,
            warmup: 5000,
            fine_tune_warmup: 0,
            fine_tune_lr: Some(1e-3),
            update_ratio: 0.02,
            buffer_size: 1_000_000,
            checkpoint_secs: 120.0,
            torch_threads: 2,
            tfm_threads: 2,
            window: 200,
            eval_every_updates: 2000,
            eval_pairs: 10,
            eval_seed: 2,
            eval_weights: EvalWeights::Current,
            curriculum_episodes: 0,
            curriculum_min_distance: 0.2,
            curriculum_max_distance: 0.35,
        }
    }
}

impl TrainConfig {
    /// Checks ranges.
    pub fn validate(&self) -> Result<(), AgentError> {
        let bad = |f: &str, why: &str| Err(AgentError::config(format!("train.{f}"), why));
        if self.envs == 0 || self.envs > 4096 {
            return bad("envs", "must be in 1..=4096");
        }
        if !(0.0..=64.0).contains(&self.update_ratio) {
            return bad("update_ratio", "must be in [0, 64]");
        }
        if self.buffer_size == 0 {
            return bad("buffer_size", "must be positive");
        }
        if self.checkpoint_secs.is_nan() || self.checkpoint_secs <= 0.0 {
            return bad("checkpoint_secs", "must be positive");
        }
        if self.window == 0 {
            return bad("window", "must be positive");
        }
        if self
            .fine_tune_lr
            .is_some_and(|lr| !(lr > 0.0 && lr.is_finite()))
        {
            return bad(
                "fine_tune_lr",
                "must be positive (or null: the source's sac.lr)",
            );
        }
        if self.eval_pairs > 1000 {
            return bad("eval_pairs", "must be at most 1000");
        }
        let (lo, hi) = (self.curriculum_min_distance, self.curriculum_max_distance);
        if !(lo.is_finite() && (0.0..=100.0).contains(&lo)) {
            return bad("curriculum_min_distance", "must be in [0, 100] m");
        }
        if !(hi.is_finite() && hi >= lo && hi <= 100.0) {
            return bad(
                "curriculum_max_distance",
                "must be at least curriculum_min_distance and at most 100 m",
            );
        }
        Ok(())
    }

    /// The start-target distance curriculum, when one is set.
    pub fn curriculum(&self) -> Option<Curriculum> {
        (self.curriculum_episodes > 0).then_some(Curriculum {
            episodes: self.curriculum_episodes,
            min_distance: self.curriculum_min_distance,
            max_distance: self.curriculum_max_distance,
        })
    }
}

/// Everything a learned method needs besides the model: learner and schedule.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AgentConfig {
    /// Learner hyperparameters.
    pub sac: SacConfig,
    /// Schedule.
    pub train: TrainConfig,
}

impl AgentConfig {
    /// Checks both parts.
    pub fn validate(&self) -> Result<(), AgentError> {
        self.sac.validate()?;
        self.train.validate()
    }
}

/// How long to train; the first limit reached stops the run. Counts are totals over resumes.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Budget {
    /// Wall-clock seconds of this invocation.
    pub seconds: Option<f64>,
    /// Total episodes.
    pub episodes: Option<u64>,
}

/// Counters kept across resumes.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Counters {
    /// Finished episodes.
    pub episodes: u64,
    /// Transitions collected.
    pub transitions: u64,
    /// Learner updates.
    pub updates: u64,
    /// Seconds spent training, over all invocations.
    pub train_secs: f64,
}

/// One point of the learning curve: a finished episode.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CurvePoint {
    /// Episode number (1-based).
    pub episode: u64,
    /// Transitions collected so far.
    pub transitions: u64,
    /// Updates so far.
    pub updates: u64,
    /// Training seconds so far.
    pub secs: f64,
    /// Steps of the episode.
    pub steps: usize,
    /// Reward per step of the episode (AER of one episode).
    pub reward_per_step: f64,
    /// Steps per millimetre of the episode (AES of one episode).
    pub steps_per_mm: f64,
    /// Reached the target.
    pub success: bool,
    /// Distance left to the target centre at the end [mm].
    #[serde(default)]
    pub remaining_mm: f64,
    /// Share of the episode's steps the feasibility model accepted.
    #[serde(default)]
    pub feasible_share: f64,
}

/// Where a run's field came from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FieldInfo {
    /// `e1`, `e2`, `e3` or `custom`.
    pub env: String,
    /// Piles.
    pub piles: usize,
    /// Field seed, when generated.
    pub seed: Option<u64>,
}

impl FieldInfo {
    /// Describes a terrain.
    pub fn of(t: &Terrain) -> Self {
        Self {
            env: t.kind().to_string(),
            piles: t.piles().len(),
            seed: t.data().seed,
        }
    }
}

/// The JSON part of a checkpoint.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CheckpointMeta {
    /// Format version (1).
    pub version: u32,
    /// The method.
    pub method: Method,
    /// Run seed.
    pub seed: u64,
    /// Model parameters.
    pub model: ModelConfig,
    /// Learner and schedule.
    pub agent: AgentConfig,
    /// The field's description.
    pub field: FieldInfo,
    /// The field itself: with a `family`, its field 0 (the field of the periodic evaluations and
    /// the default of `hexgait eval`).
    pub terrain: TerrainData,
    /// The family of fields the run trains on (`--fields N`), each episode on a field drawn from
    /// it; `None`: the one field `terrain`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub family: Option<FieldFamily>,
    /// Counters.
    pub counters: Counters,
    /// Adam steps of the policy, critic and temperature optimisers.
    pub optimiser_steps: [i64; 3],
    /// Tensor file, relative to the folder.
    pub weights: String,
    /// The checkpoint this run started from, if it was fine-tuned.
    #[serde(default)]
    pub init_from: Option<String>,
    /// The learner process: records of its replay log that the counters and the curve include
    /// (later records are counted again on resume). `None` for `hexgait train`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub replay_log_records: Option<u64>,
}

/// Name of the JSON file of a checkpoint folder.
pub const CHECKPOINT_FILE: &str = "checkpoint.json";
/// Name of the learning curve file.
pub const CURVE_FILE: &str = "curve.json";

/// Writes `bytes` to `path` through a temporary file and a rename.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), AgentError> {
    use std::io::Write;
    let tmp = path.with_extension("tmp");
    let mut f = std::fs::File::create(&tmp).map_err(|e| AgentError::io(&tmp, e))?;
    f.write_all(bytes).map_err(|e| AgentError::io(&tmp, e))?;
    f.sync_all().map_err(|e| AgentError::io(&tmp, e))?;
    std::fs::rename(&tmp, path).map_err(|e| AgentError::io(path, e))
}

/// A loaded checkpoint: its description and a learner with its weights.
#[derive(Debug)]
pub struct Loaded {
    /// The JSON part.
    pub meta: CheckpointMeta,
    /// The learner, weights and optimiser state restored.
    pub learner: Learner,
    /// The field.
    pub terrain: Arc<Terrain>,
}

/// Reads and checks a checkpoint's `checkpoint.json` only (no tensors). Every failure is an error
/// naming what is wrong; nothing is changed.
pub fn read_checkpoint_meta(dir: &Path) -> Result<CheckpointMeta, AgentError> {
    let path = dir.join(CHECKPOINT_FILE);
    let text = std::fs::read_to_string(&path).map_err(|e| AgentError::io(&path, e))?;
    let meta: CheckpointMeta = serde_json::from_str(&text)
        .map_err(|e| AgentError::Checkpoint(format!("{}: {e}", path.display())))?;
    if meta.version != 1 {
        return Err(AgentError::Checkpoint(format!(
            "version {} is not supported (1 is)",
            meta.version
        )));
    }
    meta.model.validate()?;
    meta.agent.validate()?;
    if meta.weights.contains('/') || meta.weights.contains("..") {
        return Err(AgentError::Checkpoint(format!(
            "weights file {:?} is not a plain name",
            meta.weights
        )));
    }
    Ok(meta)
}

/// Reads a checkpoint folder: its description and the learner with its weights. Every failure is
/// an error naming what is wrong; nothing is changed.
pub fn load_checkpoint(dir: &Path, device: Device) -> Result<Loaded, AgentError> {
    let meta = read_checkpoint_meta(dir)?;
    let terrain = Arc::new(Terrain::from_data(meta.terrain.clone())?);
    let mut learner = Learner::new(
        meta.method.net_shape(&meta.model.game),
        meta.agent.sac.clone(),
        device,
    )?;
    let wpath = dir.join(&meta.weights);
    let tensors = Tensor::load_multi(&wpath)
        .map_err(|e| AgentError::Checkpoint(format!("{}: {e}", wpath.display())))?;
    learner.load_state(tensors, meta.optimiser_steps, true)?;
    learner.updates = meta.counters.updates;
    Ok(Loaded {
        meta,
        learner,
        terrain,
    })
}

/// The description and fresh learner of a new run of `method` on `terrain` (networks initialised
/// from `seed`, libtorch threads set): shared by `hexgait train` and the learner process.
pub fn new_run(
    method: Method,
    model: ModelConfig,
    agent: AgentConfig,
    terrain: &Terrain,
    seed: u64,
) -> Result<(CheckpointMeta, Learner), AgentError> {
    model.validate()?;
    agent.validate()?;
    threads(&agent.train);
    tch::manual_seed(seed as i64);
    let learner = Learner::new(
        method.net_shape(&model.game),
        agent.sac.clone(),
        Device::cuda_if_available(),
    )?;
    let meta = CheckpointMeta {
        version: 1,
        method,
        seed,
        model,
        agent,
        field: FieldInfo::of(terrain),
        terrain: terrain.data().clone(),
        family: None,
        counters: Counters::default(),
        optimiser_steps: [0; 3],
        weights: String::new(),
        init_from: None,
        replay_log_records: None,
    };
    Ok((meta, learner))
}

/// The fields a run's episodes are played on: its family's, generated (field 0 must be the
/// recorded `terrain`), or the one field `terrain`. The single-process trainer and the actors
/// both take their fields from here.
pub fn training_fields(
    meta: &CheckpointMeta,
    terrain: &Arc<Terrain>,
) -> Result<Vec<Arc<Terrain>>, AgentError> {
    let Some(family) = &meta.family else {
        return Ok(vec![terrain.clone()]);
    };
    family.validate()?;
    let fields = family.generate_all(&meta.model.terrain)?;
    if fields[0].data() != terrain.data() {
        return Err(AgentError::Checkpoint(format!(
            "the run's field is not field 0 of its family {}",
            family.label()
        )));
    }
    Ok(std::iter::once(terrain.clone())
        .chain(fields.into_iter().skip(1).map(Arc::new))
        .collect())
}

/// Sets libtorch's intra-op threads from the schedule (0: libtorch's default).
pub fn set_threads(cfg: &TrainConfig) {
    threads(cfg);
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
/// is the same whatever the number of actors. It never blocks an insert: an actor that outruns
/// the learner only lowers the replay's average age, and [`RateLimiter::owed`] says by how much
/// the learner is behind.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RateLimiter {
    ratio: f64,
    min_size: usize,
    credit: f64,
}

impl RateLimiter {
    /// `ratio` updates per inserted transition once the replay holds `min_size`.
    pub fn new(ratio: f64, min_size: usize) -> Self {
        Self {
            ratio,
            min_size,
            credit: 0.0,
        }
    }

    /// `n` transitions were inserted; the replay now holds `size`.
    pub fn inserted(&mut self, n: usize, size: usize) {
        if size >= self.min_size {
            self.credit += n as f64 * self.ratio;
        }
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

/// Writes a checkpoint into `dir` (atomically, see the module docs): the learner's tensors under a
/// new name, then `checkpoint.json` (with `meta`'s counters) by rename, then the learning curve,
/// then the older tensor file is removed. `meta.weights` and `meta.optimiser_steps` are updated.
pub fn save_checkpoint(
    dir: &Path,
    meta: &mut CheckpointMeta,
    learner: &Learner,
    curve: &[CurvePoint],
) -> Result<(), AgentError> {
    let (tensors, steps) = learner.state();
    let name = format!("weights-{:08}.ot", meta.counters.updates);
    let wpath = dir.join(&name);
    let tmp = dir.join(format!("{name}.tmp"));
    Tensor::save_multi(&tensors, &tmp)?;
    std::fs::rename(&tmp, &wpath).map_err(|e| AgentError::io(&wpath, e))?;
    let old = std::mem::replace(&mut meta.weights, name.clone());
    meta.optimiser_steps = steps;
    let json =
        serde_json::to_vec_pretty(&*meta).map_err(|e| AgentError::Checkpoint(e.to_string()))?;
    write_atomic(&dir.join(CHECKPOINT_FILE), &json)?;
    let curve = serde_json::to_vec(curve).map_err(|e| AgentError::Checkpoint(e.to_string()))?;
    write_atomic(&dir.join(CURVE_FILE), &curve)?;
    if !old.is_empty() && old != name {
        let _ = std::fs::remove_file(dir.join(old));
    }
    Ok(())
}

/// How a [`Trainer`] begins: what it waits for before its first update.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Start {
    /// New networks: `warmup` transitions with random actions first.
    Fresh,
    /// A checkpoint continued on its field: a minibatch first.
    Resumed,
    /// A checkpoint on another field: `fine_tune_warmup` transitions of its policy first.
    FineTune,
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
    start: Start,
    last: UpdateStats,
    scalars: ScalarLog,
    eval: Option<PeriodicEval>,
}

fn threads(cfg: &TrainConfig) {
    if cfg.torch_threads > 0 {
        tch::set_num_threads(cfg.torch_threads as i32);
    }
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
        Self::assemble(meta, terrain, learner, out, Vec::new(), Start::Fresh)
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
        Self::assemble(meta, terrain, learner, out, Vec::new(), Start::Fresh)
    }

    /// Continues the run saved in `dir` (written back to `dir`).
    pub fn resume(dir: &Path) -> Result<Self, AgentError> {
        let l = load_checkpoint(dir, Device::cuda_if_available())?;
        threads(&l.meta.agent.train);
        tch::manual_seed((l.meta.seed ^ l.meta.counters.episodes.rotate_left(20)) as i64);
        let curve = std::fs::read_to_string(dir.join(CURVE_FILE))
            .ok()
            .and_then(|t| serde_json::from_str(&t).ok())
            .unwrap_or_default();
        Self::assemble(l.meta, l.terrain, l.learner, dir, curve, Start::Resumed)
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
        Self::assemble(meta, terrain, learner, out, Vec::new(), Start::FineTune)
    }

    fn assemble(
        meta: CheckpointMeta,
        terrain: Arc<Terrain>,
        learner: Learner,
        out: &Path,
        curve: Vec<CurvePoint>,
        start: Start,
    ) -> Result<Self, AgentError> {
        let m = meta.method;
        let t = &meta.agent.train;
        let stream = meta.seed ^ meta.counters.episodes.rotate_left(32);
        let env = VecEnv::training(
            m,
            &meta.model,
            training_fields(&meta, &terrain)?,
            t.envs,
            stream ^ 0x0e57,
            t.curriculum(),
            meta.counters.episodes,
        )?
        .with_returns(meta.agent.sac.n_step, meta.agent.sac.gamma)?;
        let oracle = ThreadedTfm::new(meta.model.build_tfm(m.gait())?, t.tfm_threads);
        let buffer = ReplayBuffer::new(ExperienceShape::of(m, &meta.model.game), t.buffer_size)?;
        std::fs::create_dir_all(out).map_err(|e| AgentError::io(out, e))?;
        let stats = EpisodeStats::from_curve(curve, t.window);
        let batch = meta.agent.sac.batch_size;
        // A fresh run learns once the random warm-up is in, a fine-tune once its policy's
        // warm-up is, a resumed run once a batch is.
        let min_size = match start {
            Start::Fresh => t.warmup.max(batch),
            Start::FineTune => t.fine_tune_warmup.max(batch),
            Start::Resumed => batch,
        };
        let limiter = RateLimiter::new(t.update_ratio, min_size);
        let scalars = ScalarLog::open(out, meta.counters.updates, SCALARS_EVERY)?;
        let eval = PeriodicEval::open(&meta, &terrain, out)?;
        Ok(Self {
            scalars,
            eval,
            warmup_rng: ChaCha8Rng::seed_from_u64(stream ^ 0x3a2d),
            act_rng: ChaCha8Rng::seed_from_u64(stream ^ 0xac75),
            batch_rng: ChaCha8Rng::seed_from_u64(stream ^ 0xba7c),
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
            let acting = if self.start == Start::Fresh
                && (self.meta.counters.transitions as usize) < cfg.warmup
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
                self.last = self.learner.update(&b)?;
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
