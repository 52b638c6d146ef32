//! Rollouts: many games stepped in lockstep, with one batched policy call and one batched
//! feasibility call per step (Algorithm 1 lines 6-18).
//!
//! The feasibility model is reached only through [`FeasibilityOracle`], so the same rollout runs
//! against the in-process [`ThreadedTfm`] or a pool of TFM workers in other processes. A step is
//! split in two: [`VecEnv::submit`] chooses the actions, proposes every game's transition and sends
//! them in one batch; [`VecEnv::poll`] applies the answers once they are in. In between the caller
//! may step other `VecEnv`s, so one actor keeps many games in flight. [`VecEnv::step`] does both.
//!
//! No feasibility solve runs in the caller's thread: episode resets send their candidate start's
//! standing check ([`hexgait_core::game::standing`]) in the same batch as the other games' steps,
//! and a game sits out the steps until a candidate is accepted. A failure of the oracle is an
//! error of the step, never an infeasible verdict: nothing reaches the replay buffer from a batch
//! that was not answered.

use std::collections::HashMap;
use std::sync::mpsc;
use std::sync::{Arc, Mutex};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use tch::{Kind, Tensor};

use hexgait_core::astar::Plan;
use hexgait_core::error::{GameError, OracleError};
use hexgait_core::game::GameParams;
use hexgait_core::game::{
    candidate_start_within, standing, Answers, EpisodeStart, FeasibilityOracle, Game, Proposal,
    Ticket,
};
use hexgait_core::metrics::EpisodeRecord;
use hexgait_core::terrain::Terrain;
use hexgait_core::tfm::{GaitMode, Tfm, Transition};
use hexgait_core::ModelConfig;

use crate::buffer::Experience;
use crate::error::AgentError;
use crate::policy::{Draw, PolicyRef};
use crate::returns::NStepReturns;
use crate::spec::Method;

/// How the games' actions are chosen in one [`VecEnv::submit`].
#[derive(Debug)]
pub enum Acting<'a> {
    /// Uniform random options and continuous values (the warm-up).
    Random(&'a mut ChaCha8Rng),
    /// The policy, drawn or at its mean (see [`Draw`]).
    Policy(PolicyRef<'a>, Draw<'a>),
}

pub use crate::config::EvalWeights;
pub use hexgait_core::metrics::EvalPolicy;

/// The curriculum of a schedule (here, beside [`Curriculum`], so that the schedule's own module
/// does not depend on the rollout).
impl crate::config::TrainConfig {
    /// The start-target distance curriculum, when one is set.
    pub fn curriculum(&self) -> Option<Curriculum> {
        (self.curriculum_episodes > 0).then_some(Curriculum {
            episodes: self.curriculum_episodes,
            min_distance: self.curriculum_min_distance,
            max_distance: self.curriculum_max_distance,
        })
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

/// One part of a submitted batch, for a pool thread.
struct Job {
    ticket: u64,
    mode: GaitMode,
    offset: usize,
    transitions: Vec<Transition>,
}

/// A part's answers, or the panic message of the thread that solved it.
struct Done {
    ticket: u64,
    offset: usize,
    answers: Result<Answers, String>,
}

/// A batch whose parts are not all in.
#[derive(Debug)]
struct InFlight {
    len: usize,
    parts_left: usize,
    answers: Vec<Option<Result<hexgait_core::tfm::Verdict, hexgait_core::TfmError>>>,
    failed: Option<String>,
}

/// The in-process feasibility model (both gaits): a pool of `threads` OS threads that solve the
/// parts of each submitted batch. Answers keep their order, so they do not depend on the thread count. A thread
/// that panics fails its batch with [`OracleError::Worker`] and the pool goes on.
#[derive(Debug)]
pub struct ThreadedTfm {
    tfm: Tfm,
    threads: usize,
    jobs: Option<mpsc::Sender<Job>>,
    done: mpsc::Receiver<Done>,
    workers: Vec<std::thread::JoinHandle<()>>,
    in_flight: HashMap<u64, InFlight>,
    next: u64,
}

impl std::fmt::Debug for Job {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Job({}, {})", self.ticket, self.offset)
    }
}

impl std::fmt::Debug for Done {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Done({}, {})", self.ticket, self.offset)
    }
}

impl ThreadedTfm {
    /// Starts `threads` (at least 1) solver threads for `tfm`.
    pub fn new(tfm: Tfm, threads: usize) -> Self {
        let threads = threads.max(1);
        let (job_tx, job_rx) = mpsc::channel::<Job>();
        let (done_tx, done_rx) = mpsc::channel::<Done>();
        let job_rx = Arc::new(Mutex::new(job_rx));
        let workers = (0..threads)
            .map(|i| {
                let (rx, tx) = (job_rx.clone(), done_tx.clone());
                let (free, tripod) = (
                    tfm.with_mode(GaitMode::Free),
                    tfm.with_mode(GaitMode::Tripod),
                );
                std::thread::Builder::new()
                    .name(format!("tfm-{i}"))
                    .spawn(move || loop {
                        let job = match rx.lock() {
                            Ok(r) => r.recv(),
                            Err(_) => return,
                        };
                        let Ok(job) = job else { return };
                        let tfm = match job.mode {
                            GaitMode::Free => &free,
                            GaitMode::Tripod => &tripod,
                        };
                        let answers =
                            std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                                tfm.check_batch(&job.transitions)
                            }))
                            .map_err(|p| panic_message(p.as_ref()));
                        let msg = Done {
                            ticket: job.ticket,
                            offset: job.offset,
                            answers,
                        };
                        if tx.send(msg).is_err() {
                            return;
                        }
                    })
                    .expect("spawning a TFM thread")
            })
            .collect();
        Self {
            tfm,
            threads,
            jobs: Some(job_tx),
            done: done_rx,
            workers,
            in_flight: HashMap::new(),
            next: 0,
        }
    }

    /// The model (in the gait it was made with).
    pub fn tfm(&self) -> &Tfm {
        &self.tfm
    }

    fn absorb(&mut self, d: Done) {
        let Some(f) = self.in_flight.get_mut(&d.ticket) else {
            return;
        };
        f.parts_left -= 1;
        match d.answers {
            Ok(a) => {
                for (k, v) in a.into_iter().enumerate() {
                    if let Some(slot) = f.answers.get_mut(d.offset + k) {
                        *slot = Some(v);
                    }
                }
            }
            Err(m) => f.failed = Some(m),
        }
    }
}

fn panic_message(p: &(dyn std::any::Any + Send)) -> String {
    if let Some(s) = p.downcast_ref::<&str>() {
        format!("panicked: {s}")
    } else if let Some(s) = p.downcast_ref::<String>() {
        format!("panicked: {s}")
    } else {
        "panicked".into()
    }
}

impl Drop for ThreadedTfm {
    fn drop(&mut self) {
        self.jobs = None;
        for w in self.workers.drain(..) {
            let _ = w.join();
        }
    }
}

impl FeasibilityOracle for ThreadedTfm {
    fn submit(
        &mut self,
        mode: GaitMode,
        transitions: Vec<Transition>,
    ) -> Result<Ticket, OracleError> {
        let ticket = self.next;
        self.next += 1;
        let len = transitions.len();
        let chunk = len.div_ceil(self.threads).max(1);
        let parts: Vec<Vec<Transition>> = transitions.chunks(chunk).map(<[_]>::to_vec).collect();
        self.in_flight.insert(
            ticket,
            InFlight {
                len,
                parts_left: parts.len(),
                answers: vec![None; len],
                failed: None,
            },
        );
        let jobs = self
            .jobs
            .as_ref()
            .ok_or_else(|| OracleError::Unavailable("the pool is shut down".into()))?;
        for (k, part) in parts.into_iter().enumerate() {
            jobs.send(Job {
                ticket,
                mode,
                offset: k * chunk,
                transitions: part,
            })
            .map_err(|_| OracleError::Unavailable("every TFM thread has exited".into()))?;
        }
        Ok(Ticket(ticket))
    }

    fn poll(&mut self, ticket: Ticket, wait: bool) -> Result<Option<Answers>, OracleError> {
        let t = ticket.0;
        if !self.in_flight.contains_key(&t) {
            return Err(OracleError::UnknownTicket(t));
        }
        loop {
            while let Ok(d) = self.done.try_recv() {
                self.absorb(d);
            }
            let f = &self.in_flight[&t];
            if f.parts_left == 0 {
                break;
            }
            if !wait {
                return Ok(None);
            }
            match self.done.recv() {
                Ok(d) => self.absorb(d),
                Err(_) => {
                    self.in_flight.remove(&t);
                    return Err(OracleError::Unavailable(
                        "every TFM thread has exited".into(),
                    ));
                }
            }
        }
        let f = self.in_flight.remove(&t).expect("checked above");
        if let Some(reason) = f.failed {
            return Err(OracleError::Worker {
                worker: "in-process".into(),
                reason,
            });
        }
        let got = f.answers.iter().filter(|a| a.is_some()).count();
        let answers: Option<Answers> = f.answers.into_iter().collect();
        answers
            .map(Some)
            .ok_or(OracleError::Count { want: f.len, got })
    }
}

/// A training curriculum of start-target distances (issue 9, lever 2; off by default, as in the
/// paper). Over the run's first `episodes` episodes the distance of a training pair is drawn from a
/// ring around the start whose bounds move linearly from `[min_distance, max_distance]` to
/// `[game.min_distance, the field's diagonal]`; from then on pairs follow appendix D. The ring
/// never reaches into the target circle (its inner bound stays 1 cm beyond `game.target_radius`).
/// Evaluation pairs never use it. The count is of episodes started by this rollout plus the run's
/// total when the rollout began, so a resumed run goes on where it was; in the service every actor
/// walks its own schedule from the learner's total at its start (docs/decisions.md).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Curriculum {
    /// Episodes until pairs follow appendix D (0: no curriculum).
    pub episodes: u64,
    /// The ring's inner bound at the first episode [m].
    pub min_distance: f64,
    /// The ring's outer bound at the first episode [m].
    pub max_distance: f64,
}

impl Curriculum {
    /// The ring of distances for a pair drawn after `episode` episodes, on a square field of side
    /// `size`; `None` once the curriculum is over (appendix D's draw).
    pub fn ring(&self, episode: u64, game: &GameParams, size: f64) -> Option<(f64, f64)> {
        if episode >= self.episodes {
            return None;
        }
        let f = episode as f64 / self.episodes as f64;
        let side = (size - 2.0 * game.field_margin).max(0.0);
        let diagonal = side * std::f64::consts::SQRT_2;
        let lo = self.min_distance + f * (game.min_distance - self.min_distance);
        let hi = self.max_distance + f * (diagonal - self.max_distance);
        let lo = lo.max(game.target_radius + 0.01);
        Some((lo, hi.max(lo)))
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

/// What a game is doing.
#[derive(Debug, Clone, Copy)]
#[allow(clippy::large_enum_variant)] // a few hundred bytes per game, and no allocation per reset
enum Slot {
    /// Playing an episode.
    Playing,
    /// Waiting for the oracle to accept `candidate` on field `field` as its next start (`draws`
    /// so far).
    Resetting {
        candidate: EpisodeStart,
        draws: usize,
        field: usize,
    },
    /// Done for good (evaluation).
    Finished,
}

/// What one game's step gave.
#[derive(Debug, Clone)]
pub struct EnvStep {
    /// Index of the game.
    pub game: usize,
    /// The transitions this step completed, for the replay buffer: with one-step returns the
    /// step's own; with n-step returns ([`VecEnv::with_returns`]) the one from `n - 1` steps
    /// back, none yet, or at the target the rest of the episode's.
    pub experiences: Vec<Experience>,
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

/// A submitted step whose answers are not in yet.
#[derive(Debug)]
struct Pending {
    /// The steps' batch (the method's gait) and its answers once in.
    steps: Option<(Ticket, Option<Answers>)>,
    /// The candidate starts' standing checks (free gait: standing on six legs is no tripod) and
    /// their answers once in.
    starts: Option<(Ticket, Option<Answers>)>,
    /// Games that stepped, in batch order.
    rows: Vec<usize>,
    proposals: Vec<Proposal>,
    options: Vec<i64>,
    actions: Vec<f32>,
    obs: Vec<f32>,
    /// Games whose candidate start was sent, in batch order.
    resets: Vec<usize>,
    /// Candidate steps per game (see [`VecEnv::with_candidates`]): the proposals, options and
    /// actions hold `candidates` rows per game in `rows`, game-major.
    candidates: usize,
}

/// Why the steps a game played were refused: the TFM's first failed check for each refused
/// step (appendix C: phase `T_c`, kinematics `T_k` at the start stance, along the body path or
/// at the end stance, dynamics `T_d`, an unconverged solve counted as dynamics), and how many of
/// the refusals the game's proposal already showed before the TFM was asked (an illegal phase
/// combination, or a foot outside its workspace at the end stance: what a mask could remove
/// without a solve). With candidate steps, the step played is counted, not every candidate.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize, derive_more::Add)]
pub struct Refusals {
    /// Steps played.
    pub steps: u64,
    /// Of which refused.
    pub refused: u64,
    /// Refused by the phase rule.
    pub phase: u64,
    /// Refused by kinematics at the start stance.
    pub kinematics_start: u64,
    /// Refused by kinematics along the body path.
    pub kinematics_path: u64,
    /// Refused by kinematics at the end stance.
    pub kinematics_end: u64,
    /// Refused by the dynamics (or an unconverged solve).
    pub dynamics: u64,
    /// Refused steps the proposal showed infeasible before the TFM was asked.
    pub known_without_tfm: u64,
}

impl Refusals {
    /// Counts one played step: `proposal` and the TFM's `verdict` on it.
    pub fn count(&mut self, proposal: &Proposal, verdict: &hexgait_core::tfm::Verdict) {
        use hexgait_core::tfm::{Check, KinStage};
        self.steps += 1;
        if verdict.feasible {
            return;
        }
        self.refused += 1;
        match (verdict.failed, verdict.stage) {
            (Some(Check::Phase), _) => self.phase += 1,
            (Some(Check::Kinematics), Some(KinStage::Start)) => self.kinematics_start += 1,
            (Some(Check::Kinematics), Some(KinStage::Path)) => self.kinematics_path += 1,
            (Some(Check::Kinematics), _) => self.kinematics_end += 1,
            (Some(Check::Dynamics), _) | (None, _) => self.dynamics += 1,
        }
        if proposal.phase_illegal || proposal.kinematic_violations() > 0 {
            self.known_without_tfm += 1;
        }
    }
}

/// Games stepped together.
#[derive(Debug)]
pub struct VecEnv {
    method: Method,
    games: Vec<Game>,
    slots: Vec<Slot>,
    plans: Vec<Plan>,
    starts: Starts,
    model: ModelConfig,
    /// The fields games play on: one, or a family ([`VecEnv::training`]); evaluation plays the
    /// first.
    fields: Vec<Arc<Terrain>>,
    pending: Option<Pending>,
    /// The training curriculum, if any, and the episodes started under it so far (the run's
    /// total at the start included).
    curriculum: Option<Curriculum>,
    started: u64,
    /// Each game's window of n-step returns.
    returns: Vec<NStepReturns>,
    /// Candidate steps drawn per game and step ([`VecEnv::with_candidates`]).
    candidates: usize,
    /// Why each game's current or last episode's steps were refused.
    refusals: Vec<Refusals>,
}

/// The most candidate steps [`VecEnv::with_candidates`] takes per game and step.
pub const MAX_CANDIDATES: usize = 64;

/// Checks `m` candidate steps a step (see [`VecEnv::with_candidates`]) for an evaluation or a
/// plan that plays `policy`: `m` in `1..=MAX_CANDIDATES`, and above 1 only with the stochastic
/// policy, whose draws differ.
pub fn check_candidates(m: usize, policy: EvalPolicy) -> Result<(), AgentError> {
    if !(1..=MAX_CANDIDATES).contains(&m) {
        return Err(AgentError::config(
            "candidates",
            format!("{m} candidate steps: must be 1 to {MAX_CANDIDATES}"),
        ));
    }
    if m > 1 && policy == EvalPolicy::Deterministic {
        return Err(AgentError::config(
            "candidates",
            format!(
                "{m} candidate steps need the stochastic policy: the deterministic one proposes \
                 the same step every time"
            ),
        ));
    }
    Ok(())
}

impl VecEnv {
    /// `n` games on `fields`, started (and restarted when they end) at random starts from `seed`.
    /// With more than one field, each episode's field is drawn uniformly from `fields` (from the
    /// same stream, before its start); with one, no draw is made, so a one-field run is what it
    /// was before families existed. The starts are checked through the oracle on the first
    /// steps. With a `curriculum`, pairs are drawn from its ring; `episodes_before` is the run's
    /// episode total so far. The fields must share one size.
    pub fn training(
        method: Method,
        model: &ModelConfig,
        fields: Vec<Arc<Terrain>>,
        n: usize,
        seed: u64,
        curriculum: Option<Curriculum>,
        episodes_before: u64,
    ) -> Result<Self, AgentError> {
        let Some(first) = fields.first().cloned() else {
            return Err(AgentError::config(
                "fields",
                "training needs at least one field",
            ));
        };
        if fields.iter().any(|t| t.size() != first.size()) {
            return Err(AgentError::config(
                "fields",
                "the fields of one run must share one size",
            ));
        }
        let tfm = model.build_tfm(method.gait())?;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut started = episodes_before;
        let mut slots = Vec::with_capacity(n.max(1));
        for _ in 0..n.max(1) {
            let ring = curriculum.and_then(|c| c.ring(started, &model.game, first.size()));
            let field = draw_field(fields.len(), &mut rng);
            let (candidate, draws) =
                draw_candidate(tfm.robot(), &fields[field], model, ring, &mut rng, 0)?;
            slots.push(Slot::Resetting {
                candidate,
                draws,
                field,
            });
            started += 1;
        }
        let firsts: Vec<EpisodeStart> = slots
            .iter()
            .map(|s| match s {
                Slot::Resetting { candidate, .. } => *candidate,
                _ => unreachable!("every slot starts resetting"),
            })
            .collect();
        let random = Starts::Random(Box::new(rng));
        let mut env = Self::assemble(method, model, fields, &tfm, &firsts, random)?;
        env.slots = slots;
        env.curriculum = curriculum;
        env.started = started;
        Ok(env)
    }

    /// One game per start, each played once (evaluation). The starts must already be valid (as
    /// [`hexgait_core::metrics::evaluation_pairs`] makes them).
    pub fn fixed(
        method: Method,
        model: &ModelConfig,
        terrain: Arc<Terrain>,
        starts: &[EpisodeStart],
    ) -> Result<Self, AgentError> {
        let tfm = model.build_tfm(method.gait())?;
        Self::assemble(method, model, vec![terrain], &tfm, starts, Starts::Fixed)
    }

    /// Games start on `fields[0]`; a training slot moves to its drawn field when its first start
    /// is accepted.
    fn assemble(
        method: Method,
        model: &ModelConfig,
        fields: Vec<Arc<Terrain>>,
        tfm: &Tfm,
        starts: &[EpisodeStart],
        source: Starts,
    ) -> Result<Self, AgentError> {
        let games = starts
            .iter()
            .map(|s| {
                Game::new(
                    tfm.robot().clone(),
                    fields[0].clone(),
                    model.game.clone(),
                    *s,
                )
            })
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
            slots: vec![Slot::Playing; games.len()],
            games,
            plans,
            starts: source,
            model: model.clone(),
            fields,
            pending: None,
            curriculum: None,
            started: 0,
            returns: vec![NStepReturns::new(1, 1.0)?; starts.len()],
            candidates: 1,
            refusals: vec![Refusals::default(); starts.len()],
        })
    }

    /// Draws `m` candidate steps per game and step instead of one, all sent in the step's one
    /// batch, and plays the first the feasibility model accepts (the first drawn if it accepts
    /// none, refused as usual). With a stochastic policy this plays the policy conditioned on
    /// feasibility, by rejection sampling, at up to `m` times the solves; a step still counts
    /// once. Beyond the paper, whose robot tries one transition per step and reverts when it is
    /// infeasible (docs/decisions.md); `m = 1`, the default, is the paper's game. `m` is in
    /// `1..=MAX_CANDIDATES`.
    pub fn with_candidates(mut self, m: usize) -> Result<Self, AgentError> {
        // The range only: which policy draws them is the caller's.
        check_candidates(m, EvalPolicy::Stochastic)?;
        self.candidates = m;
        Ok(self)
    }

    /// Gives every game's transitions as `n`-step returns with discount `gamma`
    /// ([`crate::returns`]); `n = 1`, the default, gives each step's own transition.
    pub fn with_returns(mut self, n: usize, gamma: f64) -> Result<Self, AgentError> {
        let r = NStepReturns::new(n, gamma)?;
        self.returns = vec![r; self.games.len()];
        Ok(self)
    }

    /// The games.
    pub fn games(&self) -> &[Game] {
        &self.games
    }

    /// Whether any game is still playing or waiting for a start.
    pub fn any_active(&self) -> bool {
        self.slots.iter().any(|s| !matches!(s, Slot::Finished))
    }

    /// Whether a submitted step waits for its answers.
    pub fn in_flight(&self) -> bool {
        self.pending.is_some()
    }

    /// The plan (stances and support patterns of feasible steps) of each game's current or last
    /// episode.
    pub fn plans(&self) -> &[Plan] {
        &self.plans
    }

    /// Why the steps of each game's current or last episode were refused.
    pub fn refusals(&self) -> &[Refusals] {
        &self.refusals
    }

    fn playing(&self) -> Vec<usize> {
        (0..self.games.len())
            .filter(|&i| matches!(self.slots[i], Slot::Playing))
            .collect()
    }

    /// Scaled observations of the playing games as `[N, B, obs]`, and their indices.
    pub fn observe(&self) -> (Tensor, Vec<usize>) {
        let idx = self.playing();
        let m = self.method;
        let od = m.obs_dim(&self.model.game);
        let mut flat = Vec::with_capacity(idx.len() * m.agents() * od);
        for &i in &idx {
            m.observe(&self.games[i], &mut flat);
        }
        let t = Tensor::from_slice(&flat)
            .view([idx.len() as i64, m.agents() as i64, od as i64])
            .permute([1, 0, 2])
            .contiguous();
        (t, idx)
    }

    /// Chooses every playing game's action as `acting` says, proposes the transitions and sends
    /// them (with the standing checks of candidate starts) to `oracle` in one batch. Returns
    /// `false` when there was nothing to send. Collect the answers with [`VecEnv::poll`].
    pub fn submit(
        &mut self,
        acting: Acting<'_>,
        oracle: &mut dyn FeasibilityOracle,
    ) -> Result<bool, AgentError> {
        if self.pending.is_some() {
            return Err(AgentError::Batch(
                "a step is already in flight: poll it first".into(),
            ));
        }
        let m = self.method;
        let (n, c) = (m.agents(), m.action_dim());
        let k = m.option_dims().len();
        let (obs, rows) = self.observe();
        let resets: Vec<usize> = (0..self.games.len())
            .filter(|&i| matches!(self.slots[i], Slot::Resetting { .. }))
            .collect();
        if rows.is_empty() && resets.is_empty() {
            return Ok(false);
        }
        let b = rows.len();
        let cand = self.candidates;
        // `cand` rows per game, game-major: row `r` proposes for game `rows[r / cand]`.
        let (options, actions): (Vec<i64>, Vec<f32>) = if b == 0 {
            (Vec::new(), Vec::new())
        } else {
            match acting {
                Acting::Random(rng) => (
                    (0..b * cand * n)
                        .map(|_| rng.random_range(0..k as i64))
                        .collect(),
                    (0..b * cand * n * c)
                        .map(|_| rng.random_range(-1.0f32..1.0))
                        .collect(),
                ),
                Acting::Policy(policy, draw) => {
                    let (o, a) = if cand > 1 {
                        let each = obs.repeat_interleave_self_int(cand as i64, 1, None);
                        policy.act(&each, draw)?
                    } else {
                        policy.act(&obs, draw)?
                    };
                    game_major(&o, &a)?
                }
            }
        };
        let obs_flat = if b == 0 {
            Vec::new()
        } else {
            Vec::<f32>::try_from(obs.permute([1, 0, 2]).contiguous().view([-1]))?
        };
        let mut proposals: Vec<Proposal> = Vec::with_capacity(b * cand);
        for row in 0..b * cand {
            let game = &self.games[rows[row / cand]];
            let act = m.decode(
                game,
                &options[row * n..(row + 1) * n],
                &actions[row * n * c..(row + 1) * n * c],
            )?;
            proposals.push(game.propose(&act)?);
        }
        let steps = if b > 0 {
            let transitions: Vec<Transition> = proposals.iter().map(|p| p.transition).collect();
            Some((oracle.submit(m.gait(), transitions)?, None))
        } else {
            None
        };
        let starts = if resets.is_empty() {
            None
        } else {
            let checks: Vec<Transition> = resets
                .iter()
                .filter_map(|&g| match self.slots[g] {
                    Slot::Resetting { candidate, .. } => Some(standing(&candidate.stance)),
                    _ => None,
                })
                .collect();
            Some((oracle.submit(GaitMode::Free, checks)?, None))
        };
        self.pending = Some(Pending {
            steps,
            starts,
            rows,
            proposals,
            options,
            actions,
            obs: obs_flat,
            resets,
            candidates: cand,
        });
        Ok(true)
    }

    /// The submitted step's outcome once the oracle has answered (`None`: not yet; with `wait`,
    /// blocks). Games apply their verdicts; games that end are restarted (training: a candidate
    /// start is drawn and checked in the next batch) or left (evaluation). With nothing in flight,
    /// an empty list. On an oracle error the step is dropped: no game moves.
    pub fn poll(
        &mut self,
        oracle: &mut dyn FeasibilityOracle,
        wait: bool,
    ) -> Result<Option<Vec<EnvStep>>, AgentError> {
        let Some(mut p) = self.pending.take() else {
            return Ok(Some(Vec::new()));
        };
        for part in [&mut p.steps, &mut p.starts].into_iter().flatten() {
            if part.1.is_none() {
                match oracle.poll(part.0, wait) {
                    Ok(a) => part.1 = a,
                    // The step is dropped whole: the other part's answers are not applied either.
                    Err(e) => return Err(e.into()),
                }
            }
        }
        let ready =
            |x: &Option<(Ticket, Option<Answers>)>| x.as_ref().is_none_or(|t| t.1.is_some());
        if !(ready(&p.steps) && ready(&p.starts)) {
            self.pending = Some(p);
            return Ok(None);
        }
        let step_answers = p.steps.take().and_then(|t| t.1).unwrap_or_default();
        let start_answers = p.starts.take().and_then(|t| t.1).unwrap_or_default();
        let cand = p.candidates;
        for (want, got) in [
            (p.rows.len() * cand, step_answers.len()),
            (p.resets.len(), start_answers.len()),
        ] {
            if want != got {
                return Err(OracleError::Count { want, got }.into());
            }
        }
        let m = self.method;
        let (n, c) = (m.agents(), m.action_dim());
        let per_obs = n * m.obs_dim(&self.model.game);
        let mut out = Vec::with_capacity(p.rows.len());
        // Every verdict first: a failed solve anywhere in the batch moves no game.
        let verdicts = step_answers
            .into_iter()
            .collect::<Result<Vec<_>, _>>()
            .map_err(GameError::from)?;
        let start_verdicts = start_answers
            .into_iter()
            .collect::<Result<Vec<_>, _>>()
            .map_err(GameError::from)?;
        for (i, &g) in p.rows.iter().enumerate() {
            // The first accepted of the game's candidates, else its first.
            let tried = &verdicts[i * cand..(i + 1) * cand];
            let row = i * cand + tried.iter().position(|v| v.feasible).unwrap_or(0);
            let verdict = &verdicts[row];
            self.refusals[g].count(&p.proposals[row], verdict);
            let outcome = self.games[g].apply(&p.proposals[row], verdict);
            if verdict.feasible {
                let plan = &mut self.plans[g];
                plan.stances.push(self.games[g].state().stance);
                plan.phases.push(p.proposals[row].transition.support);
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
            let experience = Experience {
                obs: p.obs[i * per_obs..(i + 1) * per_obs].to_vec(),
                option: p.options[row * n..(row + 1) * n].to_vec(),
                action: p.actions[row * n * c..(row + 1) * n * c].to_vec(),
                reward: m.rewards(&outcome.rewards),
                next_obs,
                terminal: outcome.success,
            };
            let mut experiences = Vec::with_capacity(1);
            self.returns[g].push(experience, outcome.done, &mut experiences);
            out.push(EnvStep {
                game: g,
                experiences,
                finished,
                feasible: verdict.feasible,
                end,
            });
            if outcome.done {
                self.end_episode(g)?;
            }
        }
        for (&g, verdict) in p.resets.iter().zip(start_verdicts) {
            let Slot::Resetting {
                candidate,
                draws,
                field,
            } = self.slots[g]
            else {
                continue;
            };
            if verdict.feasible {
                self.games[g].reset_on(self.fields[field].clone(), candidate);
                self.plans[g] = Plan {
                    stances: vec![candidate.stance],
                    phases: Vec::new(),
                };
                self.refusals[g] = Refusals::default();
                self.slots[g] = Slot::Playing;
            } else {
                self.slots[g] = self.redraw(draws, Some(field))?;
            }
        }
        Ok(Some(out))
    }

    /// [`VecEnv::submit`], then [`VecEnv::poll`] until the answers are in.
    pub fn step(
        &mut self,
        acting: Acting<'_>,
        oracle: &mut dyn FeasibilityOracle,
    ) -> Result<Vec<EnvStep>, AgentError> {
        if !self.submit(acting, oracle)? {
            return Ok(Vec::new());
        }
        loop {
            if let Some(steps) = self.poll(oracle, true)? {
                return Ok(steps);
            }
        }
    }

    fn end_episode(&mut self, g: usize) -> Result<(), AgentError> {
        self.slots[g] = match self.starts {
            Starts::Fixed => Slot::Finished,
            Starts::Random(_) => {
                self.started += 1;
                self.redraw(0, None)?
            }
        };
        Ok(())
    }

    /// A new candidate start after `draws` draws, on `field` (a start of the same episode drawn
    /// again), or on a newly drawn field (`None`: a new episode).
    fn redraw(&mut self, draws: usize, field: Option<usize>) -> Result<Slot, AgentError> {
        let Starts::Random(rng) = &mut self.starts else {
            return Ok(Slot::Finished);
        };
        let robot = self.games[0].robot().clone();
        // The episode this draw starts is number `started` (counted when the last one ended).
        let ring = self.curriculum.and_then(|c| {
            c.ring(
                self.started.saturating_sub(1),
                &self.model.game,
                self.fields[0].size(),
            )
        });
        let field = field.unwrap_or_else(|| draw_field(self.fields.len(), rng));
        let (candidate, draws) =
            draw_candidate(&robot, &self.fields[field], &self.model, ring, rng, draws)?;
        Ok(Slot::Resetting {
            candidate,
            draws,
            field,
        })
    }
}

/// The field of a new episode among `n`: uniform, from `rng`; with one field no number is drawn
/// (so a one-field run keeps its stream).
fn draw_field(n: usize, rng: &mut ChaCha8Rng) -> usize {
    if n > 1 {
        rng.random_range(0..n)
    } else {
        0
    }
}

/// Draws candidate starts until one has a stance; counts draws against `game.reset_attempts`.
fn draw_candidate(
    robot: &hexgait_core::robot::Robot,
    terrain: &Terrain,
    model: &ModelConfig,
    ring: Option<(f64, f64)>,
    rng: &mut ChaCha8Rng,
    mut draws: usize,
) -> Result<(EpisodeStart, usize), AgentError> {
    let limit = model.game.reset_attempts;
    while draws < limit {
        draws += 1;
        if let Some(s) = candidate_start_within(robot, terrain, &model.game, ring, rng) {
            return Ok((s, draws));
        }
    }
    Err(GameError::NoValidStart { attempts: limit }.into())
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
    /// Why its refused steps were refused.
    pub refusals: Refusals,
}

/// Plays every start once with `policy`; a stochastic policy draws from a generator seeded with
/// `seed`. `candidates`: draws tried per step, the first feasible played
/// ([`VecEnv::with_candidates`]; 1 is the paper's game); more than one needs the stochastic
/// policy, whose draws differ.
#[allow(clippy::too_many_arguments)]
pub fn evaluate(
    policy: PolicyRef<'_>,
    method: Method,
    model: &ModelConfig,
    terrain: Arc<Terrain>,
    starts: &[EpisodeStart],
    eval_policy: EvalPolicy,
    candidates: usize,
    seed: u64,
    oracle: &mut dyn FeasibilityOracle,
) -> Result<Vec<Evaluated>, AgentError> {
    check_candidates(candidates, eval_policy)?;
    let mut env = VecEnv::fixed(method, model, terrain, starts)?.with_candidates(candidates)?;
    let mut records: Vec<Option<EpisodeRecord>> = vec![None; starts.len()];
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x6576_616c);
    while env.any_active() {
        let draw = match eval_policy {
            EvalPolicy::Stochastic => Draw::Sample(&mut rng),
            EvalPolicy::Deterministic => Draw::Mean,
        };
        for s in env.step(Acting::Policy(policy, draw), oracle)? {
            if let Some(r) = s.finished {
                records[s.game] = Some(r);
            }
        }
    }
    Ok(starts
        .iter()
        .zip(records)
        .zip(env.plans().iter().cloned())
        .zip(env.refusals().iter().copied())
        .map(|(((s, r), plan), refusals)| Evaluated {
            start: *s,
            record: r.unwrap_or(EpisodeRecord {
                steps: 0,
                distance_mm: s.distance() * 1000.0,
                total_reward: None,
                success: false,
            }),
            plan,
            refusals,
        })
        .collect())
}
