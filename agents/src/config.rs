//! An agent's configuration, plain data, validated: the learner's hyperparameters
//! ([`SacConfig`]), the training schedule ([`TrainConfig`]), both together ([`AgentConfig`], the
//! `--agent-config` file) and which weights an evaluation plays ([`EvalWeights`]). Known to the
//! learner, the acting policy, the rollout and the trainer alike, and importing none of them.

use serde::{Deserialize, Serialize};

use crate::error::AgentError;

/// Hyperparameters of the learner. Defaults: Table 4 where it speaks (discount 0.95, batch 1024,
/// tau 1e-2, entropy targets 0.25 / -0.25), except the learning rate (Table 4: 1e-2; 3e-3 here,
/// measured, docs/decisions.md); our choices elsewhere.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SacConfig {
    /// Adam learning rate of the policy, the critics and the temperatures. Table 4 has 1e-2; 3e-3
    /// by default: with `train.update_ratio` 0.02 it took E3/150 from ASR 40% to 70% in 30
    /// minutes on two cores, and the trained weights close to their Polyak average
    /// (docs/history/learning.md).
    pub lr: f64,
    /// Updates over which the learning rate falls linearly from `lr` to `lr * lr_final`, after
    /// which it stays there (0: a constant `lr`, the paper's and the default). The schedule
    /// counts the learner's updates, so a resumed run goes on where it stopped and a fine-tune
    /// (whose count starts at 0) starts again from its own `lr`. Every optimiser (policy,
    /// critics, temperatures) follows it. Our addition: linear decay as in PPO's reference
    /// implementation (Schulman et al. 2017, OpenAI baselines); the paper's Table 4 has one
    /// constant rate.
    pub lr_decay_updates: u64,
    /// The learning rate at the end of the decay, as a fraction of `lr` (in (0, 1]; 0.1).
    pub lr_final: f64,
    /// Discount `gamma` (Table 4: 0.95).
    pub gamma: f64,
    /// Target smoothing `tau` (Table 4: 1e-2).
    pub tau: f64,
    /// Polyak rate of a second, slower average of the policy's weights (1e-3: about the last
    /// thousand updates), kept for evaluation only (`--weights slow-averaged`): no loss reads
    /// it, so it changes nothing the run learns. Our addition (Polyak and Juditsky 1992; the
    /// weight averages of SWA, Izmailov et al. 2018): in our runs the target policy (`tau`)
    /// played better than the trained weights (docs/history/learning.md).
    pub slow_average_tau: f64,
    /// Minibatch size (Table 4: 1024).
    pub batch_size: usize,
    /// Target entropy of the discrete policies `H^d` (eq. 10; 0.25).
    pub target_entropy_discrete: f64,
    /// Target entropy of the continuous policies `H^c` (eq. 11; -0.25).
    pub target_entropy_continuous: f64,
    /// Initial temperatures `alpha^d = alpha^c`.
    pub init_alpha: f64,
    /// Hidden width of the policy and of the critic's `f_i`.
    pub hidden: i64,
    /// Feature width of the critic's `g_i`.
    pub features: i64,
    /// Width of the attention keys and queries.
    pub attention: i64,
    /// Two critics and the minimum of both (true), or one.
    pub twin_critics: bool,
    /// Global gradient-norm clip for every optimiser (0: none).
    pub grad_clip: f64,
    /// Target value with the target policy `phi-bar` (true, as under eq. 8) or the current one.
    pub target_policy: bool,
    /// The critics see each agent's continuous action only in the dimensions of the option it
    /// takes (true), or every option's (false; the other option's numbers are then noise that
    /// the game never uses).
    pub critic_mask: bool,
    /// Steps of the critic's return (1: Algorithm 1's one-step target). With `n > 1` the rollout
    /// folds each game's transitions into n-step ones ([`crate::returns`]) and the target
    /// bootstraps with `gamma^n`. Our addition, not the paper's.
    pub n_step: usize,
    /// On the CPU, run the update on the CPU path (`agents/src/sac_cpu/`: the same networks
    /// and losses with the forward and backward passes written out on the `gemm` crate, agents
    /// and blocks of rows as parallel tasks) instead of libtorch's autograd (false). The two
    /// agree to rounding (`agents/tests/cpu_path.rs`); ignored on a GPU. Default true: on two
    /// cores 1.5x the updates a second of single-process training and 2.3x those of the main
    /// command's service (`docs/results/benchmarks/main-command-*updates-ab.json`). Our
    /// addition (issue 45).
    pub cpu_kernels: bool,
}

impl Default for SacConfig {
    fn default() -> Self {
        Self {
            lr: 3e-3,
            lr_decay_updates: 0,
            lr_final: 0.1,
            gamma: 0.95,
            tau: 1e-2,
            slow_average_tau: 1e-3,
            batch_size: 1024,
            target_entropy_discrete: 0.25,
            target_entropy_continuous: -0.25,
            init_alpha: 0.1,
            hidden: 64,
            features: 32,
            attention: 16,
            twin_critics: true,
            grad_clip: 10.0,
            target_policy: true,
            critic_mask: true,
            n_step: 1,
            cpu_kernels: true,
        }
    }
}

impl SacConfig {
    /// Checks ranges.
    pub fn validate(&self) -> Result<(), AgentError> {
        let bad = |f: &str, why: &str| Err(AgentError::config(format!("sac.{f}"), why));
        if !(self.lr > 0.0 && self.lr.is_finite()) {
            return bad("lr", "must be positive");
        }
        if !(self.lr_final > 0.0 && self.lr_final <= 1.0) {
            return bad("lr_final", "must be in (0, 1] (a fraction of sac.lr)");
        }
        if !(0.0..=1.0).contains(&self.gamma) {
            return bad("gamma", "must be in [0, 1]");
        }
        if !(self.tau > 0.0 && self.tau <= 1.0) {
            return bad("tau", "must be in (0, 1]");
        }
        if !(self.slow_average_tau > 0.0 && self.slow_average_tau <= 1.0) {
            return bad("slow_average_tau", "must be in (0, 1]");
        }
        if self.batch_size == 0 {
            return bad("batch_size", "must be positive");
        }
        if !(1..=crate::returns::MAX_N_STEP).contains(&self.n_step) {
            return bad(
                "n_step",
                &format!("must be in 1..={}", crate::returns::MAX_N_STEP),
            );
        }
        if !(self.init_alpha > 0.0 && self.init_alpha.is_finite()) {
            return bad("init_alpha", "must be positive");
        }
        if self.hidden < 1 || self.features < 1 || self.attention < 1 {
            return bad("hidden/features/attention", "must be positive");
        }
        if self.grad_clip.is_nan() || self.grad_clip < 0.0 {
            return bad("grad_clip", "must be >= 0");
        }
        if !self.target_entropy_discrete.is_finite() || !self.target_entropy_continuous.is_finite()
        {
            return bad("target_entropy_*", "must be finite");
        }
        Ok(())
    }
}

/// Which weights an evaluation plays: the policy as trained, its Polyak average `phi-bar`
/// (the target policy, an exponential moving average with the learner's `tau` per update), or
/// a slower average of it (`sac.slow_average_tau`, kept for evaluation only). Our addition: the
/// paper evaluates the trained policy.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum EvalWeights {
    /// The policy's own weights, as the rollout acts with them.
    #[default]
    Current,
    /// The target policy's weights.
    Averaged,
    /// The slow average's weights.
    SlowAveraged,
}

impl EvalWeights {
    /// Name on the command line and in files.
    pub fn name(self) -> &'static str {
        match self {
            Self::Current => "current",
            Self::Averaged => "averaged",
            Self::SlowAveraged => "slow-averaged",
        }
    }

    /// Parses [`EvalWeights::name`].
    pub fn parse(s: &str) -> Result<Self, AgentError> {
        match s {
            "current" => Ok(Self::Current),
            "averaged" => Ok(Self::Averaged),
            "slow-averaged" => Ok(Self::SlowAveraged),
            _ => Err(AgentError::config(
                "weights",
                format!("unknown evaluation weights {s:?}: current, averaged or slow-averaged"),
            )),
        }
    }
}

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
    /// libtorch intra-op threads (0: libtorch's default); as many run the update's CPU path
    /// (`sac.cpu_kernels`), during which libtorch's own operations run on one.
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
    /// appendix D draw from the first episode; [`crate::rollout::Curriculum`]).
    pub curriculum_episodes: u64,
    /// The curriculum's shortest start-target distance at its first episode [m].
    pub curriculum_min_distance: f64,
    /// The curriculum's longest start-target distance at its first episode [m].
    pub curriculum_max_distance: f64,
    /// The learner process's back-pressure: while it owes more updates than this (earned by
    /// `update_ratio` and not done yet), it takes no more batches, so its actors wait for
    /// acknowledgements instead of outrunning it. 200 by default (about 20 s of batch-1024
    /// updates on two cores); the single-process trainer never owes one.
    pub max_owed_updates: f64,
    /// A folder of demonstrations (`hexgait demos`) the learner draws `demo_share` of every
    /// minibatch from (RLPD's symmetric sampling; issue 42). `null`: none, the paper's training.
    /// A relative path is taken from the folder the run starts (or resumes) in.
    pub demos: Option<String>,
    /// The share of each minibatch drawn from `demos` (0 to 1; 0.5 is RLPD's half).
    pub demo_share: f64,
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
            max_owed_updates: 200.0,
            demos: None,
            demo_share: 0.5,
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
        if !(1.0..=1e9).contains(&self.max_owed_updates) {
            return bad("max_owed_updates", "must be in [1, 1e9]");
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
        if !(self.demo_share.is_finite() && (0.0..=1.0).contains(&self.demo_share)) {
            return bad("demo_share", "must be in [0, 1]");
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
