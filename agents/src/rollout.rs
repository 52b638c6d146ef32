//! Rollouts: many games stepped in lockstep, with one batched policy call and one batched
//! feasibility call per step (Algorithm 1 lines 6-18).
//!
//! The feasibility model is reached only through [`FeasibilityOracle`], so the same rollout runs
//! against the in-process [`ThreadedTfm`] or a pool of TFM workers in other processes: a step sends
//! every game's pending transition in one batch and no game waits on another's solve.

use std::sync::Arc;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use tch::{Kind, Tensor};

use hexgait_core::astar::Plan;
use hexgait_core::error::TfmError;
use hexgait_core::game::{sample_start, EpisodeStart, FeasibilityOracle, Game, Proposal};
use hexgait_core::metrics::EpisodeRecord;
use hexgait_core::terrain::Terrain;
use hexgait_core::tfm::{Margins, Tfm, Transition, Verdict};
use hexgait_core::ModelConfig;

use crate::buffer::Experience;
use crate::error::AgentError;
use crate::sac::Learner;
use crate::spec::Method;

/// How the games' actions are chosen in one [`VecEnv::step`].
#[derive(Debug)]
pub enum Acting<'a> {
    /// Uniform random options and continuous values (the warm-up).
    Random(&'a mut ChaCha8Rng),
    /// A draw from the policy with libtorch's generator (training).
    Sample,
    /// A draw from the policy with this generator (seeded evaluation).
    Seeded(&'a mut ChaCha8Rng),
    /// The most likely option and `tanh(mean)`.
    Mean,
}

/// The policy an evaluation plays.
///
/// Stochastic is the default (our choice; the paper does not say): an infeasible transition leaves
/// the state, and so the observation, unchanged, so a deterministic policy that proposes one
/// infeasible step proposes it again until the episode is cut. A draw tries another step. The
/// draws are seeded (the pair seed), so an evaluation is repeatable.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum EvalPolicy {
    /// Draws from the policy, from a generator seeded for the evaluation.
    #[default]
    Stochastic,
    /// The most likely phase and `tanh(mean)`.
    Deterministic,
}

impl EvalPolicy {
    /// Name on the command line and in files.
    pub fn name(self) -> &'static str {
        match self {
            Self::Stochastic => "stochastic",
            Self::Deterministic => "deterministic",
        }
    }

    /// Parses [`EvalPolicy::name`].
    pub fn parse(s: &str) -> Result<Self, AgentError> {
        match s {
            "stochastic" => Ok(Self::Stochastic),
            "deterministic" => Ok(Self::Deterministic),
            _ => Err(AgentError::config(
                "policy",
                format!("unknown evaluation policy {s:?}: stochastic or deterministic"),
            )),
        }
    }
}

/// What the learner acts, option `[N, B]` and continuous action `[N, B, C]`, as flat game-major
/// rows (`[B, N]`, `[B, N, C]`) for [`Method::decode`](crate::spec::Method::decode).
pub fn game_major(option: &Tensor, action: &Tensor) -> Result<(Vec<i64>, Vec<f32>), AgentError> {
    let o = Vec::<i64>::try_from(
        option
            .permute([1, 0])
            .contiguous()
            .view([-1])
            .to_kind(Kind::Int64)
            .to_device(tch::Device::Cpu),
    )?;
    let a = Vec::<f32>::try_from(
        action
            .permute([1, 0, 2])
            .contiguous()
            .view([-1])
            .to_kind(Kind::Float)
            .to_device(tch::Device::Cpu),
    )?;
    Ok((o, a))
}

/// The in-process feasibility model, its batches split over `threads` OS threads (results keep
/// their order, so the answer does not depend on the thread count).
#[derive(Debug, Clone)]
pub struct ThreadedTfm {
    tfm: Tfm,
    threads: usize,
}

impl ThreadedTfm {
    /// Wraps a model.
    pub fn new(tfm: Tfm, threads: usize) -> Self {
        Self {
            tfm,
            threads: threads.max(1),
        }
    }

    /// The model.
    pub fn tfm(&self) -> &Tfm {
        &self.tfm
    }
}

impl FeasibilityOracle for ThreadedTfm {
    fn check_batch(&mut self, transitions: &[Transition]) -> Vec<Result<Verdict, TfmError>> {
        if self.threads == 1 || transitions.len() < 2 {
            return self.tfm.check_batch(transitions);
        }
        let chunk = transitions.len().div_ceil(self.threads);
        let tfm = &self.tfm;
        std::thread::scope(|s| {
            let handles: Vec<_> = transitions
                .chunks(chunk)
                .map(|c| s.spawn(move || tfm.check_batch(c)))
                .collect();
            handles
                .into_iter()
                .flat_map(|h| h.join().unwrap_or_else(|_| Vec::new()))
                .collect()
        })
    }
}

/// Where new episodes come from.
#[derive(Debug, Clone)]
enum Starts {
    /// Drawn at random (training), from a seeded stream.
    Random(Box<ChaCha8Rng>),
    /// A fixed list (evaluation); a game that ends is not restarted.
    Fixed,
}

/// What one game's step gave.
#[derive(Debug, Clone)]
pub struct EnvStep {
    /// Index of the game.
    pub game: usize,
    /// The transition, for the replay buffer.
    pub experience: Experience,
    /// Set when the episode ended with this step.
    pub finished: Option<EpisodeRecord>,
    /// Whether the feasibility model accepted the transition.
    pub feasible: bool,
    /// When the episode ended: what was left of the start-target distance (x-y) [mm], and the
    /// share of its steps the feasibility model accepted.
    pub end: Option<EpisodeEnd>,
}

/// How far an episode got.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct EpisodeEnd {
    /// Distance left to the target centre (x-y) [mm].
    pub remaining_mm: f64,
    /// Share of steps that were feasible.
    pub feasible_share: f64,
}

/// Games stepped together.
#[derive(Debug)]
pub struct VecEnv {
    method: Method,
    games: Vec<Game>,
    active: Vec<bool>,
    plans: Vec<Plan>,
    tfm: Tfm,
    starts: Starts,
    model: ModelConfig,
    terrain: Arc<Terrain>,
}

impl VecEnv {
    /// `n` games on `terrain`, restarted at random starts from `seed` when they end.
    pub fn training(
        method: Method,
        model: &ModelConfig,
        terrain: Arc<Terrain>,
        n: usize,
        seed: u64,
    ) -> Result<Self, AgentError> {
        let tfm = model.build_tfm(method.gait())?;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let starts = (0..n.max(1))
            .map(|_| sample_start(&tfm, &terrain, &model.game, &mut rng))
            .collect::<Result<Vec<_>, _>>()?;
        let random = Starts::Random(Box::new(rng));
        Self::assemble(method, model, terrain, tfm, &starts, random)
    }

    /// One game per start, each played once (evaluation).
    pub fn fixed(
        method: Method,
        model: &ModelConfig,
        terrain: Arc<Terrain>,
        starts: &[EpisodeStart],
    ) -> Result<Self, AgentError> {
        let tfm = model.build_tfm(method.gait())?;
        Self::assemble(method, model, terrain, tfm, starts, Starts::Fixed)
    }

    fn assemble(
        method: Method,
        model: &ModelConfig,
        terrain: Arc<Terrain>,
        tfm: Tfm,
        starts: &[EpisodeStart],
        source: Starts,
    ) -> Result<Self, AgentError> {
        let games = starts
            .iter()
            .map(|s| Game::new(tfm.robot().clone(), terrain.clone(), model.game.clone(), *s))
            .collect::<Result<Vec<_>, _>>()?;
        let plans = games
            .iter()
            .map(|g| Plan {
                stances: vec![g.state().stance],
                phases: Vec::new(),
            })
            .collect();
        Ok(Self {
            method,
            active: vec![true; games.len()],
            games,
            plans,
            tfm,
            starts: source,
            model: model.clone(),
            terrain,
        })
    }

    /// The games.
    pub fn games(&self) -> &[Game] {
        &self.games
    }

    /// Whether any game is still playing.
    pub fn any_active(&self) -> bool {
        self.active.iter().any(|a| *a)
    }

    /// The plan (stances and support patterns of feasible steps) of each game's current or last
    /// episode.
    pub fn plans(&self) -> &[Plan] {
        &self.plans
    }

    fn active_indices(&self) -> Vec<usize> {
        (0..self.games.len()).filter(|&i| self.active[i]).collect()
    }

    /// Scaled observations of the active games as `[N, B, obs]`, and their indices.
    pub fn observe(&self) -> (Tensor, Vec<usize>) {
        let idx = self.active_indices();
        let m = self.method;
        let mut flat = Vec::with_capacity(idx.len() * m.agents() * m.obs_dim());
        for &i in &idx {
            m.observe(&self.games[i], &mut flat);
        }
        let t = Tensor::from_slice(&flat)
            .view([idx.len() as i64, m.agents() as i64, m.obs_dim() as i64])
            .permute([1, 0, 2])
            .contiguous();
        (t, idx)
    }

    /// One step of every active game: actions chosen as `acting` says, the oracle answers in one
    /// batch, the games move. Games that end are restarted (training) or left (evaluation).
    pub fn step(
        &mut self,
        learner: &Learner,
        acting: Acting<'_>,
        oracle: &mut dyn FeasibilityOracle,
    ) -> Result<Vec<EnvStep>, AgentError> {
        let m = self.method;
        let (n, c) = (m.agents(), m.action_dim());
        let k = m.option_dims().len();
        let (obs, idx) = self.observe();
        if idx.is_empty() {
            return Ok(Vec::new());
        }
        let b = idx.len();
        let (options, actions): (Vec<i64>, Vec<f32>) = match acting {
            Acting::Random(rng) => (
                (0..b * n).map(|_| rng.random_range(0..k as i64)).collect(),
                (0..b * n * c)
                    .map(|_| rng.random_range(-1.0f32..1.0))
                    .collect(),
            ),
            acting => {
                let obs = obs.to_device(learner.device());
                let (o, a) = match acting {
                    Acting::Seeded(rng) => learner.act_seeded(&obs, rng)?,
                    Acting::Mean => learner.act(&obs, true),
                    _ => learner.act(&obs, false),
                };
                game_major(&o, &a)?
            }
        };
        let obs_flat = Vec::<f32>::try_from(obs.permute([1, 0, 2]).contiguous().view([-1]))?;
        let per_obs = n * m.obs_dim();
        let mut proposals: Vec<Proposal> = Vec::with_capacity(b);
        for (row, &g) in idx.iter().enumerate() {
            let game = &self.games[g];
            let act = m.decode(
                game,
                &options[row * n..(row + 1) * n],
                &actions[row * n * c..(row + 1) * n * c],
            )?;
            proposals.push(game.propose(&act)?);
        }
        let transitions: Vec<Transition> = proposals.iter().map(|p| p.transition).collect();
        let verdicts = oracle.check_batch(&transitions);
        if verdicts.len() != b {
            return Err(AgentError::Batch(format!(
                "the feasibility oracle answered {} of {b} transitions",
                verdicts.len()
            )));
        }
        let mut out = Vec::with_capacity(b);
        for (row, (&g, verdict)) in idx.iter().zip(verdicts).enumerate() {
            let verdict = verdict.unwrap_or_else(|e| unjudged(&e));
            let outcome = self.games[g].apply(&proposals[row], &verdict);
            if verdict.feasible {
                let plan = &mut self.plans[g];
                plan.stances.push(self.games[g].state().stance);
                plan.phases.push(proposals[row].transition.support);
            }
            let mut next_obs = Vec::with_capacity(per_obs);
            m.observe(&self.games[g], &mut next_obs);
            let end = outcome.done.then(|| {
                let game = &self.games[g];
                EpisodeEnd {
                    remaining_mm: 1000.0
                        * (game.state().stance.pose.position.xy() - game.start().target).norm(),
                    feasible_share: self.plans[g].phases.len() as f64
                        / f64::from(game.state().step.max(1)),
                }
            });
            let finished = outcome.done.then(|| EpisodeRecord {
                steps: self.games[g].state().step as usize,
                distance_mm: self.games[g].start().distance() * 1000.0,
                total_reward: Some(self.games[g].total_reward()),
                success: outcome.success,
            });
            out.push(EnvStep {
                game: g,
                experience: Experience {
                    obs: obs_flat[row * per_obs..(row + 1) * per_obs].to_vec(),
                    option: options[row * n..(row + 1) * n].to_vec(),
                    action: actions[row * n * c..(row + 1) * n * c].to_vec(),
                    reward: m.rewards(&outcome.rewards),
                    next_obs,
                    terminal: outcome.success,
                },
                finished,
                feasible: verdict.feasible,
                end,
            });
            if outcome.done {
                self.restart(g)?;
            }
        }
        Ok(out)
    }

    fn restart(&mut self, g: usize) -> Result<(), AgentError> {
        match &mut self.starts {
            Starts::Fixed => self.active[g] = false,
            Starts::Random(rng) => {
                let s = sample_start(&self.tfm, &self.terrain, &self.model.game, rng)?;
                self.games[g].reset_to(s);
                self.plans[g] = Plan {
                    stances: vec![s.stance],
                    phases: Vec::new(),
                };
            }
        }
        Ok(())
    }
}

/// One evaluated pair: its record and the plan the policy walked.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct Evaluated {
    /// Start and target.
    pub start: EpisodeStart,
    /// Steps, distance, reward, success.
    pub record: EpisodeRecord,
    /// Feasible steps taken.
    pub plan: Plan,
}

/// Plays every start once with `policy`; a stochastic policy draws from a generator seeded with
/// `seed`.
#[allow(clippy::too_many_arguments)]
pub fn evaluate(
    learner: &Learner,
    method: Method,
    model: &ModelConfig,
    terrain: Arc<Terrain>,
    starts: &[EpisodeStart],
    policy: EvalPolicy,
    seed: u64,
    oracle: &mut dyn FeasibilityOracle,
) -> Result<Vec<Evaluated>, AgentError> {
    let mut env = VecEnv::fixed(method, model, terrain, starts)?;
    let mut records: Vec<Option<EpisodeRecord>> = vec![None; starts.len()];
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x6576_616c);
    while env.any_active() {
        let acting = match policy {
            EvalPolicy::Stochastic => Acting::Seeded(&mut rng),
            EvalPolicy::Deterministic => Acting::Mean,
        };
        for s in env.step(learner, acting, oracle)? {
            if let Some(r) = s.finished {
                records[s.game] = Some(r);
            }
        }
    }
    Ok(starts
        .iter()
        .zip(records)
        .zip(env.plans().iter().cloned())
        .map(|((s, r), plan)| Evaluated {
            start: *s,
            record: r.unwrap_or(EpisodeRecord {
                steps: 0,
                distance_mm: s.distance() * 1000.0,
                total_reward: None,
                success: false,
            }),
            plan,
        })
        .collect())
}

/// The verdict used when the model could not judge a transition (an error, not an answer): the
/// step is treated as infeasible and the state kept.
fn unjudged(e: &TfmError) -> Verdict {
    Verdict {
        feasible: false,
        failed: None,
        leg: None,
        stage: None,
        margin: 0.0,
        margins: Margins {
            phase: 0.0,
            kinematic: None,
            dynamic: None,
        },
        solver_status: Some(e.to_string()),
    }
}
