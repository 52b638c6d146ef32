//! The Markov game of section 2 and appendix B: six leg agents on a pile field.
//!
//! - **State** `s_t = <psi_t, p^r_t>`, `psi_t = <r_B, theta_B, p^c, c>`: body position, roll and pitch
//!   (yaw fixed at [`GameParams::yaw`]), the six feet, and each leg's phases over the last three steps.
//! - **Observation** of leg `i` (eq. 12): `o_i = <r_B (3), theta_B (2), p^c (18), c_i (3), p^r_i (3)>`,
//!   29 numbers in SI units, phases as 0 (swing) / 1 (support), most recent first.
//!   `p^r_i = p^c_i - p^g_i` with `p^g_i` leg `i`'s nominal foot position with the body at the target.
//! - **Action** of leg `i` (eq. 13): `<a_d, a_cs, a_cc>`; `a_d` 0 swing / 1 support; `a_cs = Delta r_F`
//!   (3) moves a swing foot from its nominal position at the pending body pose (or from where it is:
//!   [`SwingReference`]), then the foot snaps to the pile nearest in 3-D (section 3.1);
//!   `a_cc = <Delta r_Bi (3), Delta theta_Bi (2)>`. The body moves by the mean of the support legs'
//!   `a_cc` (B.2). Bounds: [`ActionBounds`]; physical actions outside them are clamped.
//! - **Transition**: the pending stance goes to the feasibility model; infeasible leaves the state
//!   unchanged (the phase history too), feasible moves to it.
//! - **Reward** (eq. 14): seven terms, constants in [`RewardParams`].
//! - **Episode**: start and target drawn at random, target radius 150 mm, distance > 300 mm
//!   (appendix D); ends when the centre of mass is within the target radius (x-y) after a feasible
//!   step, or after [`GameParams::max_steps`] steps.
//!
//! The step is split into [`Game::propose`] and [`Game::apply`] so that many games can send their
//! transitions to a feasibility model in one batch (another process may serve it); [`Game::step`]
//! does both with a local [`Tfm`]. The rollout of `hexgait-agents` sends batches to any
//! [`FeasibilityOracle`] (submit, then poll), episode resets included ([`candidate_start`]).

use std::sync::Arc;

use nalgebra::{Point2, Point3, Vector3};
use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::error::{ConfigError, GameError, OracleError, TfmError};
use crate::robot::{BodyPose, LegId, Robot, LEGS};
use crate::terrain::Terrain;
use crate::tfm::{phase_check, GaitMode, Stance, Tfm, Transition, Verdict, TRIPODS};

/// Length of one leg's observation (eq. 12).
pub const OBS_DIM: usize = 29;

/// Phase of a leg.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Phase {
    /// `a_d = 0`.
    Swing,
    /// `a_d = 1`.
    Support,
}

impl Phase {
    /// `a_d` as a number.
    pub fn value(self) -> f64 {
        match self {
            Phase::Swing => 0.0,
            Phase::Support => 1.0,
        }
    }

    /// From a support flag.
    pub fn from_support(support: bool) -> Self {
        if support {
            Phase::Support
        } else {
            Phase::Swing
        }
    }
}

/// What a swing action `a_cs = Delta r_F` is a change of (the paper says "the coordinate change of
/// the swing phase" and no more).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SwingReference {
    /// The foot's nominal position at the pending body pose: a zero action puts the foot on the
    /// pile nearest its nominal position, wherever the support legs carry the body. The default,
    /// because a swing leg (decentralised, eq. 12) cannot know how the other legs move the body.
    #[default]
    Nominal,
    /// The foot's current position.
    Foot,
}

/// Bounds of the continuous actions (our choice; the paper gives none).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ActionBounds {
    /// `|Delta r_F.x|, |Delta r_F.y|` [m].
    pub swing_xy: f64,
    /// `|Delta r_F.z|` [m].
    pub swing_z: f64,
    /// `|Delta r_B.x|, |Delta r_B.y|` per support leg [m].
    pub body_xy: f64,
    /// `|Delta r_B.z|` per support leg [m].
    pub body_z: f64,
    /// `|Delta roll|, |Delta pitch|` per support leg [rad].
    pub body_angle: f64,
}

impl Default for ActionBounds {
    fn default() -> Self {
        Self {
            swing_xy: 0.10,
            swing_z: 0.05,
            body_xy: 0.05,
            body_z: 0.02,
            body_angle: 5.0f64.to_radians(),
        }
    }
}

/// Constants of the reward (eq. 14; our choice, the paper names the terms only).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RewardParams {
    /// `r_w`: illegal phase combination (`N_c <= 2` or three adjacent legs swinging).
    pub phase: f64,
    /// `r_k`: per leg whose pending foot is outside its workspace polyhedron.
    pub kinematic: f64,
    /// Who pays `r_k` (the paper: "penalizes the hexapod robot for any leg that does not meet the
    /// kinematics constraint").
    pub kinematic_share: KinematicShare,
    /// `r_f`: the feasibility model rejected the transition.
    pub infeasible: f64,
    /// `r_s`: every step.
    pub step: f64,
    /// `r_hi`: leg `i` in the same phase for more than three consecutive steps.
    pub same_phase: f64,
    /// `r_di`, part 1: per metre the centre of mass gets closer to the target centre (x-y).
    /// Default 100 (+1 per centimetre, so that a 5 cm body step outweighs a failed step's -1):
    /// with 20 the agents learned to stay feasible and not to travel (docs/history/learning.md,
    /// the reward-scale A/B).
    pub progress_body: f64,
    /// `r_di`, part 2: per metre foot `i` gets closer to its target foot position `p^g_i`.
    pub progress_foot: f64,
    /// `r_g`: reaching the target area.
    pub goal: f64,
}

impl Default for RewardParams {
    fn default() -> Self {
        Self {
            phase: -1.0,
            kinematic: -0.2,
            kinematic_share: KinematicShare::default(),
            infeasible: -1.0,
            step: -0.1,
            same_phase: -0.2,
            progress_body: 100.0,
            progress_foot: 25.0,
            goal: 10.0,
        }
    }
}

/// How large the values the game produces can be on a field whose points are all within
/// `extent` [m] of one another (and of the origin): what a receiver of transitions checks them
/// against ([`GameParams::value_bounds`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ValueBounds {
    /// Every observation value (positions, angles, offsets [m, rad], phase history) at most
    /// this in magnitude.
    pub observation: f64,
    /// One leg's reward of one step at most this in magnitude.
    pub reward: f64,
    /// Steps of an episode at most this.
    pub max_steps: u32,
}

impl GameParams {
    /// The bounds of eq. 12's observations and eq. 14's rewards on a field of `extent`: a
    /// position or an offset is within the field (`extent`, plus a metre for the body's height
    /// and angles); a reward is at most every penalty at once (the kinematic one for every
    /// leg), the goal, and the progress terms for the body and a foot each crossing the whole
    /// field in one step.
    pub fn value_bounds(&self, extent: f64) -> ValueBounds {
        let r = &self.reward;
        let penalties = r.phase.abs()
            + r.kinematic.abs() * LEGS as f64
            + r.infeasible.abs()
            + r.step.abs()
            + r.same_phase.abs();
        ValueBounds {
            observation: extent + 1.0,
            reward: penalties
                + (r.progress_body.abs() + r.progress_foot.abs()) * extent
                + r.goal.abs(),
            max_steps: self.max_steps,
        }
    }
}

/// What each leg agent observes (`--obs`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ObservationMode {
    /// Eq. 12 only: the paper's observation, used for the reproduction tables. The default.
    #[default]
    Paper,
    /// Eq. 12 and, per leg, the offsets from where a zero swing action would land the foot now
    /// (its swing reference at the current pose) to the tops of the `game.local_piles` nearest
    /// piles, nearest first: what a leg needs to pick a foothold, and the same on any field.
    /// Beyond the paper (docs/decisions.md).
    Local,
    /// Like `local`, but in a fixed order: slot `j` of the `game.local_piles` holds the offset to
    /// the nearest pile whose planar direction from the swing reference lies in the `j`-th of
    /// `local_piles` equal sectors of the body frame, sector 0 centred on the body's forward
    /// axis and the rest counter-clockwise (for 4: ahead, left, behind, right). A sector with no
    /// pile among the `4 * local_piles` nearest gets a pile-less marker: its centre direction at
    /// the farthest of those distances, at the reference's height. The nearest-first order of
    /// `local` swaps two slots whenever two piles pass each other in distance; this order
    /// changes a slot only when the nearest pile in its direction changes. Beyond the paper
    /// (docs/decisions.md).
    Sectors,
}

impl ObservationMode {
    /// `paper`, `local` or `sectors`.
    pub fn name(self) -> &'static str {
        match self {
            Self::Paper => "paper",
            Self::Local => "local",
            Self::Sectors => "sectors",
        }
    }

    /// Parses `paper`, `local` or `sectors`.
    pub fn parse(s: &str) -> Result<Self, String> {
        match s {
            "paper" => Ok(Self::Paper),
            "local" => Ok(Self::Local),
            "sectors" => Ok(Self::Sectors),
            _ => Err(format!(
                "observation {s:?}: use paper (eq. 12), local (nearest piles, nearest first) or \
                 sectors (nearest pile per direction)"
            )),
        }
    }
}

/// Which pile a swing foot lands on (`game.foothold`). The paper: the pile nearest to where the
/// swing action aims (section 3.1).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum FootholdRule {
    /// The pile top nearest in 3-D to the aimed point, reachable or not: the paper's rule and the
    /// default.
    #[default]
    Nearest,
    /// The nearest of the `game.foothold_candidates` pile tops nearest to the aimed point that
    /// lies inside the leg's workspace polyhedron at the pending body pose; the nearest pile when
    /// none does (the feasibility model then refuses the step as before). What A*-Tripod's stances
    /// do with `game.stance_candidates`. Beyond the paper (docs/decisions.md): a fixed gait cannot
    /// keep a leg in support when the nearest pile is out of reach.
    Reachable,
}

impl FootholdRule {
    /// `nearest` or `reachable`.
    pub fn name(self) -> &'static str {
        match self {
            Self::Nearest => "nearest",
            Self::Reachable => "reachable",
        }
    }

    /// Parses `nearest` or `reachable`.
    pub fn parse(s: &str) -> Result<Self, String> {
        match s {
            "nearest" => Ok(Self::Nearest),
            "reachable" => Ok(Self::Reachable),
            _ => Err(format!(
                "foothold rule {s:?}: use nearest (the paper: the pile nearest the aimed point) or \
                 reachable (the nearest of game.foothold_candidates piles inside the workspace)"
            )),
        }
    }
}

/// Who pays the kinematic penalty `r_k`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum KinematicShare {
    /// Every leg pays `kinematic` times the number of legs outside: the robot is penalised, as
    /// the paper words it. The default.
    #[default]
    Shared,
    /// Leg `i` pays `kinematic` when its own pending foot is outside its polyhedron: the agent
    /// that could have swung the foot (or put it elsewhere) hears about it.
    Own,
}

/// Episode parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GameParams {
    /// Steps before the episode is cut (Table 4: 100).
    pub max_steps: u32,
    /// Target radius [m] (appendix D: 150 mm).
    pub target_radius: f64,
    /// Smallest start-target distance [m] (appendix D: 300 mm).
    pub min_distance: f64,
    /// Distance of start and target from the field edges [m] (our choice: 150 mm).
    pub field_margin: f64,
    /// Fixed body yaw [rad] (our choice: 0, body x along world x).
    pub yaw: f64,
    /// Candidate piles per leg when placing a stance.
    pub stance_candidates: usize,
    /// Smallest kinematic margin of a foot in an initial stance [m].
    pub stance_margin: f64,
    /// Attempts at drawing a valid start and target before giving up.
    pub reset_attempts: usize,
    /// Continuous action bounds.
    pub bounds: ActionBounds,
    /// What a swing action is relative to.
    pub swing_reference: SwingReference,
    /// Reward constants.
    pub reward: RewardParams,
    /// What each leg agent observes.
    pub observation: ObservationMode,
    /// Piles each leg sees with `observation: local` or `sectors` (1..=16).
    pub local_piles: usize,
    /// Which pile a swing foot lands on.
    pub foothold: FootholdRule,
    /// Piles, nearest first, that `foothold: reachable` looks through (1..=16; default 8, which
    /// learned faster and transferred better than 4 in docs/history/learning.md).
    pub foothold_candidates: usize,
}

impl Default for GameParams {
    fn default() -> Self {
        Self {
            max_steps: 100,
            target_radius: 0.15,
            min_distance: 0.30,
            field_margin: 0.15,
            yaw: 0.0,
            stance_candidates: 4,
            stance_margin: 0.005,
            reset_attempts: 2000,
            bounds: ActionBounds::default(),
            swing_reference: SwingReference::default(),
            reward: RewardParams::default(),
            observation: ObservationMode::default(),
            local_piles: 4,
            foothold: FootholdRule::default(),
            foothold_candidates: 8,
        }
    }
}

impl GameParams {
    /// Values each leg observes beyond eq. 12: three per local pile with `observation: local`
    /// or `sectors`.
    pub fn local_obs_len(&self) -> usize {
        match self.observation {
            ObservationMode::Paper => 0,
            ObservationMode::Local | ObservationMode::Sectors => 3 * self.local_piles,
        }
    }

    /// Checks every value.
    pub fn validate(&self) -> Result<(), ConfigError> {
        if self.max_steps == 0 {
            return Err(ConfigError::invalid("game.max_steps", "must be at least 1"));
        }
        for (name, v) in [
            ("game.target_radius", self.target_radius),
            ("game.bounds.swing_xy", self.bounds.swing_xy),
            ("game.bounds.body_xy", self.bounds.body_xy),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(ConfigError::invalid(name, "must be finite and positive"));
            }
        }
        for (name, v) in [
            ("game.min_distance", self.min_distance),
            ("game.field_margin", self.field_margin),
            ("game.stance_margin", self.stance_margin),
            ("game.bounds.swing_z", self.bounds.swing_z),
            ("game.bounds.body_z", self.bounds.body_z),
            ("game.bounds.body_angle", self.bounds.body_angle),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(ConfigError::invalid(name, "must be finite and >= 0"));
            }
        }
        if !self.yaw.is_finite() {
            return Err(ConfigError::invalid("game.yaw", "must be finite"));
        }
        if !(1..=16).contains(&self.local_piles) {
            return Err(ConfigError::invalid(
                "game.local_piles",
                "must be in 1..=16",
            ));
        }
        if !(1..=16).contains(&self.foothold_candidates) {
            return Err(ConfigError::invalid(
                "game.foothold_candidates",
                "must be in 1..=16",
            ));
        }
        if self.stance_candidates == 0 || self.reset_attempts == 0 {
            return Err(ConfigError::invalid(
                "game.stance_candidates/reset_attempts",
                "must be at least 1",
            ));
        }
        let r = &self.reward;
        if [
            r.phase,
            r.kinematic,
            r.infeasible,
            r.step,
            r.same_phase,
            r.progress_body,
            r.progress_foot,
            r.goal,
        ]
        .iter()
        .any(|v| !v.is_finite())
        {
            return Err(ConfigError::invalid("game.reward", "must be finite"));
        }
        Ok(())
    }
}

/// One leg's hybrid action in physical units (eq. 13).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LegAction {
    /// `a_d`.
    pub phase: Phase,
    /// `a_cs = Delta r_F` [m], used in swing.
    pub swing: Vector3<f64>,
    /// `Delta r_Bi` [m], used in support.
    pub body: Vector3<f64>,
    /// `Delta theta_Bi = (Delta roll, Delta pitch)` [rad], used in support.
    pub tilt: [f64; 2],
}

impl LegAction {
    /// A support leg that asks for no body motion.
    pub fn stay() -> Self {
        Self {
            phase: Phase::Support,
            swing: Vector3::zeros(),
            body: Vector3::zeros(),
            tilt: [0.0; 2],
        }
    }

    /// Builds an action from normalised values in `[-1, 1]` (what a squashed policy outputs):
    /// `cs` = swing `(x, y, z)`, `cc` = body `(x, y, z, roll, pitch)`. Values are clamped.
    pub fn from_normalized(phase: Phase, cs: [f64; 3], cc: [f64; 5], b: &ActionBounds) -> Self {
        let c = |v: f64| v.clamp(-1.0, 1.0);
        Self {
            phase,
            swing: Vector3::new(
                c(cs[0]) * b.swing_xy,
                c(cs[1]) * b.swing_xy,
                c(cs[2]) * b.swing_z,
            ),
            body: Vector3::new(
                c(cc[0]) * b.body_xy,
                c(cc[1]) * b.body_xy,
                c(cc[2]) * b.body_z,
            ),
            tilt: [c(cc[3]) * b.body_angle, c(cc[4]) * b.body_angle],
        }
    }
}

/// A uniformly random action: each leg supports with probability `support_probability`, the
/// continuous parts are uniform within the bounds. The random policy of `hexgait tfm sample`, the
/// tests and the benches.
pub fn random_action(
    rng: &mut impl Rng,
    bounds: &ActionBounds,
    support_probability: f64,
) -> HybridAction {
    HybridAction {
        legs: std::array::from_fn(|_| {
            let phase = Phase::from_support(rng.random_bool(support_probability.clamp(0.0, 1.0)));
            let cs = std::array::from_fn(|_| rng.random_range(-1.0..1.0));
            let cc = std::array::from_fn(|_| rng.random_range(-1.0..1.0));
            LegAction::from_normalized(phase, cs, cc, bounds)
        }),
    }
}

/// The six legs' actions.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct HybridAction {
    /// Ring order.
    pub legs: [LegAction; LEGS],
}

/// Flat action layouts of the learned methods (appendix D), decoded onto the same game.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ActionLayout {
    /// Hybrid-MASAC, per agent: `[a_d, cs (3), cc (5)]`, 9 values, `a_d` in {0, 1}.
    Hybrid,
    /// MASAC, per agent: 10 continuous values `[phase logits (2), swing (3), body (3), tilt (2)]`;
    /// the phase is the larger logit (second larger: support).
    Masac,
    /// SAC-Free, one agent, 35 values: `6 x phase logits (2), 6 x swing (3), body (3), tilt (2)`.
    SacFree,
    /// SAC-Tripod, one agent, 14 values: `body (3), tilt (2), 3 x swing (3)` for the swinging tripod;
    /// the tripods alternate every step.
    SacTripod,
}

impl ActionLayout {
    /// Values in one action vector of this layout (all agents together).
    pub fn len(self) -> usize {
        match self {
            Self::Hybrid => 9 * LEGS,
            Self::Masac => 10 * LEGS,
            Self::SacFree => 35,
            Self::SacTripod => 14,
        }
    }

    /// Whether the vector is empty (never).
    pub fn is_empty(self) -> bool {
        false
    }

    /// Name for messages.
    pub fn name(self) -> &'static str {
        match self {
            Self::Hybrid => "hybrid",
            Self::Masac => "masac",
            Self::SacFree => "sac-free",
            Self::SacTripod => "sac-tripod",
        }
    }

    /// Decodes a flat vector of normalised values (`[-1, 1]` for continuous parts) into a hybrid
    /// action. `swing_tripod` (0 or 1) says which tripod swings, for SAC-Tripod.
    pub fn decode(
        self,
        v: &[f64],
        swing_tripod: usize,
        b: &ActionBounds,
    ) -> Result<HybridAction, GameError> {
        if v.len() != self.len() {
            return Err(GameError::ActionLength {
                layout: self.name(),
                want: self.len(),
                got: v.len(),
            });
        }
        if let Some(i) = v.iter().position(|x| !x.is_finite()) {
            let per = match self {
                Self::Hybrid => 9,
                Self::Masac => 10,
                _ => self.len(),
            };
            return Err(GameError::NonFiniteAction {
                leg: (i / per).min(LEGS - 1) as u8,
            });
        }
        let logit = |a: f64, b: f64| Phase::from_support(b > a);
        let legs: [LegAction; LEGS] = match self {
            Self::Hybrid => std::array::from_fn(|i| {
                let x = &v[9 * i..9 * i + 9];
                LegAction::from_normalized(
                    Phase::from_support(x[0] >= 0.5),
                    [x[1], x[2], x[3]],
                    [x[4], x[5], x[6], x[7], x[8]],
                    b,
                )
            }),
            Self::Masac => std::array::from_fn(|i| {
                let x = &v[10 * i..10 * i + 10];
                LegAction::from_normalized(
                    logit(x[0], x[1]),
                    [x[2], x[3], x[4]],
                    [x[5], x[6], x[7], x[8], x[9]],
                    b,
                )
            }),
            Self::SacFree => {
                let body = [v[30], v[31], v[32], v[33], v[34]];
                std::array::from_fn(|i| {
                    let s = 12 + 3 * i;
                    LegAction::from_normalized(
                        logit(v[2 * i], v[2 * i + 1]),
                        [v[s], v[s + 1], v[s + 2]],
                        body,
                        b,
                    )
                })
            }
            Self::SacTripod => {
                let body = [v[0], v[1], v[2], v[3], v[4]];
                let support = TRIPODS[1 - (swing_tripod % 2)];
                let mut k = 0;
                std::array::from_fn(|i| {
                    if support[i] {
                        LegAction::from_normalized(Phase::Support, [0.0; 3], body, b)
                    } else {
                        let s = 5 + 3 * k;
                        k += 1;
                        LegAction::from_normalized(
                            Phase::Swing,
                            [v[s], v[s + 1], v[s + 2]],
                            body,
                            b,
                        )
                    }
                })
            }
        };
        Ok(HybridAction { legs })
    }
}

/// The answers to one batch: one per transition, in order. An `Err` inside is malformed input
/// (the transition itself is bad), not a failure of the oracle.
pub type Answers = Vec<Result<Verdict, TfmError>>;

/// A batch submitted to a [`FeasibilityOracle`] and not collected yet.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct Ticket(pub u64);

/// An oracle that counts the transitions it is asked to check (the TFM solves a plan costs),
/// over another.
#[derive(Debug)]
pub struct Counted<O> {
    /// The oracle that answers.
    pub inner: O,
    /// Transitions submitted so far.
    pub submitted: u64,
}

impl<O> Counted<O> {
    /// Counts what `inner` is asked, from 0.
    pub fn new(inner: O) -> Self {
        Self {
            inner,
            submitted: 0,
        }
    }
}

/// A borrowed oracle answers as the oracle does (so a [`Counted`] can count over a borrowed one).
impl<O: FeasibilityOracle + ?Sized> FeasibilityOracle for &mut O {
    fn submit(
        &mut self,
        mode: GaitMode,
        transitions: Vec<Transition>,
    ) -> Result<Ticket, OracleError> {
        (**self).submit(mode, transitions)
    }

    fn poll(&mut self, ticket: Ticket, wait: bool) -> Result<Option<Answers>, OracleError> {
        (**self).poll(ticket, wait)
    }
}

impl<O: FeasibilityOracle> FeasibilityOracle for Counted<O> {
    fn submit(
        &mut self,
        mode: GaitMode,
        transitions: Vec<Transition>,
    ) -> Result<Ticket, OracleError> {
        self.submitted += transitions.len() as u64;
        self.inner.submit(mode, transitions)
    }

    fn poll(&mut self, ticket: Ticket, wait: bool) -> Result<Option<Answers>, OracleError> {
        self.inner.poll(ticket, wait)
    }
}

/// Anything that answers feasibility questions in batches, without blocking the caller: the
/// in-process thread pool of `hexgait-agents`, or a client of TFM workers in other processes.
///
/// Submit a batch, do other work (step other games), poll for the answers. A failure of the
/// oracle itself is an [`OracleError`], never an infeasible verdict.
pub trait FeasibilityOracle {
    /// Starts checking `transitions` with the free-gait or the fixed-gait model; returns at once
    /// with a ticket for [`FeasibilityOracle::poll`].
    fn submit(
        &mut self,
        mode: GaitMode,
        transitions: Vec<Transition>,
    ) -> Result<Ticket, OracleError>;

    /// The answers to `ticket` once they are all in (`None`: not yet). With `wait`, blocks until
    /// they are (or the oracle fails). A ticket's answers are returned once.
    fn poll(&mut self, ticket: Ticket, wait: bool) -> Result<Option<Answers>, OracleError>;

    /// Submits and waits: one answer per transition, in order.
    fn check_batch(
        &mut self,
        mode: GaitMode,
        transitions: &[Transition],
    ) -> Result<Answers, OracleError> {
        let want = transitions.len();
        let ticket = self.submit(mode, transitions.to_vec())?;
        loop {
            if let Some(a) = self.poll(ticket, true)? {
                if a.len() != want {
                    return Err(OracleError::Count { want, got: a.len() });
                }
                return Ok(a);
            }
        }
    }
}

/// The dynamic part of the state.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct GameState {
    /// Body pose and feet.
    pub stance: Stance,
    /// Each leg's phases in the last three steps, most recent first (`c`).
    pub history: [[Phase; 3]; LEGS],
    /// Steps taken in this episode.
    pub step: u32,
}

/// A start and a target: one episode's draw, or one evaluation pair.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EpisodeStart {
    /// Initial stance (feet on piles, valid).
    pub stance: Stance,
    /// Target centre in x-y [m].
    pub target: Point2<f64>,
}

impl EpisodeStart {
    /// Start-target distance in x-y [m].
    pub fn distance(&self) -> f64 {
        (self.stance.pose.position.xy() - self.target).norm()
    }
}

/// The pending transition of one step, before the feasibility model has answered.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Proposal {
    /// What to ask the feasibility model.
    pub transition: Transition,
    /// Legs whose pending foot is outside its polyhedron (for `r_k`).
    pub kinematic_legs: [bool; LEGS],
    /// Whether the phase combination is illegal for the free gait (for `r_w`).
    pub phase_illegal: bool,
}

impl Proposal {
    /// Number of legs whose pending foot is outside its polyhedron.
    pub fn kinematic_violations(&self) -> usize {
        self.kinematic_legs.iter().filter(|v| **v).count()
    }
}

/// The seven reward terms of one step; `r_hi` and `r_di` per leg.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RewardTerms {
    /// `r_w`.
    pub phase: f64,
    /// `r_k`, per leg.
    pub kinematic: [f64; LEGS],
    /// `r_f`.
    pub infeasible: f64,
    /// `r_s`.
    pub step: f64,
    /// `r_hi`.
    pub same_phase: [f64; LEGS],
    /// `r_di`.
    pub progress: [f64; LEGS],
    /// `r_g`.
    pub goal: f64,
}

impl RewardTerms {
    /// `r_i` of eq. 14 for each leg.
    pub fn per_leg(&self) -> [f64; LEGS] {
        std::array::from_fn(|i| {
            self.phase
                + self.kinematic[i]
                + self.infeasible
                + self.step
                + self.same_phase[i]
                + self.progress[i]
                + self.goal
        })
    }
}

/// What one step did.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StepOutcome {
    /// `r_i` per leg.
    pub rewards: [f64; LEGS],
    /// The terms.
    pub terms: RewardTerms,
    /// The feasibility model's verdict.
    pub verdict: Verdict,
    /// Whether the episode ended.
    pub done: bool,
    /// Whether it ended at the target.
    pub success: bool,
}

/// Where a swing action of leg `i` starts from, standing at `current` with the body about to be
/// at `pending` ([`SwingReference`]; [`Game::swing_base`] of a game at `current`).
pub fn swing_base(
    params: &GameParams,
    robot: &Robot,
    current: &Stance,
    i: usize,
    pending: &BodyPose,
) -> Point3<f64> {
    match params.swing_reference {
        SwingReference::Nominal => pending.to_world(&robot.nominal_foot(LegId(i as u8))),
        SwingReference::Foot => current.feet[i],
    }
}

/// Which of the action bounds a transition needs more than one step may ask for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum BoundExceeded {
    /// The body moves further in x, y (`body_xy`) or z (`body_z`).
    BodyStep,
    /// The body turns further in roll or pitch (`body_angle`).
    Tilt,
    /// A swing foot lands further from its swing reference in x or y (`swing_xy`).
    SwingReach,
    /// A swing foot lands higher or lower than its swing reference allows (`swing_z`).
    SwingHeight,
}

/// Each support leg's normalised body ask `(x, y, z, roll, pitch)` and each swing leg's
/// normalised aim `(x, y, z)` (in `[-1, 1]` when within the bounds) for the action that moves
/// `t.from` to `t.to`: every support leg asks the whole body step (the game averages them), each
/// swing leg aims at its new foot from its swing reference at the new pose. The first bound
/// exceeded, if any. The one place the action bounds are inverted: demonstrations
/// (`hexgait_agents::demos`) and A* with `astar.action_bounds` use it.
pub fn normalised_action(
    params: &GameParams,
    robot: &Robot,
    t: &Transition,
) -> Result<([f64; 5], [[f64; 3]; LEGS]), BoundExceeded> {
    let b = &params.bounds;
    let (from, to) = (&t.from.pose, &t.to.pose);
    let d = to.position - from.position;
    let body = [
        d.x / b.body_xy,
        d.y / b.body_xy,
        d.z / b.body_z,
        (to.roll - from.roll) / b.body_angle,
        (to.pitch - from.pitch) / b.body_angle,
    ];
    let within = |v: &[f64]| v.iter().all(|x| x.abs() <= 1.0);
    if !within(&body[..3]) {
        return Err(BoundExceeded::BodyStep);
    }
    if !within(&body[3..]) {
        return Err(BoundExceeded::Tilt);
    }
    let mut aims = [[0.0; 3]; LEGS];
    for (i, aim) in aims.iter_mut().enumerate() {
        if t.support[i] {
            continue;
        }
        let off = t.to.feet[i] - swing_base(params, robot, &t.from, i, to);
        *aim = [off.x / b.swing_xy, off.y / b.swing_xy, off.z / b.swing_z];
        if !within(&aim[..2]) {
            return Err(BoundExceeded::SwingReach);
        }
        if !within(&aim[2..]) {
            return Err(BoundExceeded::SwingHeight);
        }
    }
    Ok((body, aims))
}

/// Places a stance with the body at `xy`: for each leg, the first of the nearest piles to its nominal
/// foot position that lies inside its polyhedron with `margin`; the body height is then the mean
/// foot height plus the nominal height, and every foot must still be inside.
pub fn stance_at(
    robot: &Robot,
    terrain: &Terrain,
    xy: Point2<f64>,
    yaw: f64,
    candidates: usize,
    margin: f64,
) -> Option<Stance> {
    let (near, _) = terrain.nearest_planar(&xy);
    let h = robot.nominal_height();
    let pose0 = BodyPose::level(Point3::new(xy.x, xy.y, terrain.top(near).z + h), yaw);
    let mut feet = [Point3::origin(); LEGS];
    for leg in LegId::ALL {
        let nominal = pose0.to_world(&robot.nominal_foot(leg));
        let pick = terrain
            .nearest_n(&nominal, candidates)
            .into_iter()
            .map(|(i, _)| terrain.top(i))
            .find(|top| robot.foot_margin(leg, &pose0, top) >= margin)?;
        feet[leg.index()] = pick;
    }
    let z = feet.iter().map(|p| p.z).sum::<f64>() / LEGS as f64 + h;
    let pose = BodyPose::level(Point3::new(xy.x, xy.y, z), yaw);
    LegId::ALL
        .iter()
        .all(|&leg| robot.foot_margin(leg, &pose, &feet[leg.index()]) > 0.0)
        .then_some(Stance { pose, feet })
}

/// Whether a stance can stand still: the all-support, zero-motion transition is feasible.
pub fn stance_is_valid(tfm: &Tfm, stance: &Stance) -> bool {
    tfm.with_mode(GaitMode::Free)
        .check(&standing(stance))
        .map(|v| v.feasible)
        .unwrap_or(false)
}

/// The transition that checks a stance can stand still: all legs support, no motion. A stance is
/// a valid start when the free-gait model accepts it ([`stance_is_valid`]).
pub fn standing(stance: &Stance) -> Transition {
    Transition {
        from: *stance,
        to: *stance,
        support: [true; LEGS],
        normals: [Vector3::z(); LEGS],
    }
}

/// One candidate start of [`sample_start`] from geometry alone (no feasibility solve): a start and
/// target at least `min_distance` apart and a stance placed on the piles; `None` when this draw
/// found no stance (draw again). Its standing transition ([`standing`]) still has to be accepted by
/// the free-gait model; the rollout sends it through its oracle.
pub fn candidate_start(
    robot: &Robot,
    terrain: &Terrain,
    p: &GameParams,
    rng: &mut impl Rng,
) -> Option<EpisodeStart> {
    candidate_start_within(robot, terrain, p, None, rng)
}

/// Tries for a target in a training curriculum's ring before the draw counts as failed.
const RING_TRIES: usize = 64;

/// [`candidate_start`], optionally with the start-target distance in `ring = (lo, hi)` [m] (a
/// training curriculum's; evaluation pairs never use one). In the ring the target is drawn
/// uniformly by area around the start and redrawn while it falls off the field, so it is uniform
/// over the part of the field in the ring: with `lo = min_distance` and `hi` at least the field's
/// diagonal this is appendix D's distribution again. `None` keeps appendix D's draw and its random
/// stream exactly.
pub fn candidate_start_within(
    robot: &Robot,
    terrain: &Terrain,
    p: &GameParams,
    ring: Option<(f64, f64)>,
    rng: &mut impl Rng,
) -> Option<EpisodeStart> {
    let size = terrain.size();
    let lo = p.field_margin.min(size / 2.0);
    let hi = (size - p.field_margin).max(lo + 1e-9);
    let s = Point2::new(rng.random_range(lo..hi), rng.random_range(lo..hi));
    let t = match ring {
        None => {
            let t = Point2::new(rng.random_range(lo..hi), rng.random_range(lo..hi));
            if (s - t).norm() <= p.min_distance {
                return None;
            }
            t
        }
        Some((r_lo, r_hi)) => {
            let (r_lo, r_hi) = (r_lo.max(0.0), r_hi.max(r_lo.max(0.0) + 1e-9));
            let inside = |x: f64| (lo..=hi).contains(&x);
            (0..RING_TRIES).find_map(|_| {
                let u: f64 = rng.random_range(0.0..1.0);
                let r = (r_lo * r_lo + u * (r_hi * r_hi - r_lo * r_lo)).sqrt();
                let a: f64 = rng.random_range(0.0..std::f64::consts::TAU);
                let t = Point2::new(s.x + r * a.cos(), s.y + r * a.sin());
                (inside(t.x) && inside(t.y)).then_some(t)
            })?
        }
    };
    let stance = stance_at(
        robot,
        terrain,
        s,
        p.yaw,
        p.stance_candidates,
        p.stance_margin,
    )?;
    Some(EpisodeStart { stance, target: t })
}

/// Transitions met in random play on `terrain` (seeded): the games' own proposals, checked with
/// `tfm` to play on. With `full_only`, only those that reach `T_d` (legal phases, reachable
/// feet), the expensive check. For benches and tests that need realistic batches.
pub fn sample_transitions(
    tfm: &Tfm,
    terrain: &Arc<Terrain>,
    params: &GameParams,
    n: usize,
    seed: u64,
    full_only: bool,
) -> Result<Vec<Transition>, Box<dyn std::error::Error + Send + Sync>> {
    use rand::SeedableRng;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let start = sample_start(tfm, terrain, params, &mut rng)?;
    let mut game = Game::new(tfm.robot().clone(), terrain.clone(), params.clone(), start)?;
    let mut out = Vec::with_capacity(n);
    while out.len() < n {
        if game.finished().0 {
            game.reset_to(sample_start(tfm, terrain, params, &mut rng)?);
        }
        let p = game.propose(&random_action(&mut rng, &params.bounds, 0.7))?;
        let v = tfm.check(&p.transition)?;
        if !full_only || v.margins.kinematic.is_some_and(|k| k > 0.0) {
            out.push(p.transition);
        }
        game.apply(&p, &v);
    }
    Ok(out)
}

/// Draws a valid start stance and a target (appendix D): [`candidate_start`] until one stands
/// ([`stance_is_valid`]), at most `reset_attempts` draws.
pub fn sample_start(
    tfm: &Tfm,
    terrain: &Terrain,
    p: &GameParams,
    rng: &mut impl Rng,
) -> Result<EpisodeStart, GameError> {
    for _ in 0..p.reset_attempts {
        if let Some(start) = candidate_start(tfm.robot(), terrain, p, rng) {
            if stance_is_valid(tfm, &start.stance) {
                return Ok(start);
            }
        }
    }
    Err(GameError::NoValidStart {
        attempts: p.reset_attempts,
    })
}

/// One Markov game on one field.
#[derive(Debug, Clone)]
pub struct Game {
    robot: Robot,
    terrain: Arc<Terrain>,
    params: GameParams,
    start: EpisodeStart,
    goal_feet: [Point3<f64>; LEGS],
    state: GameState,
    done: bool,
    success: bool,
    total_reward: f64,
}

/// The direction sector (`0..k`) of a planar offset in the body frame of a body at `yaw`: `k`
/// equal sectors, sector 0 centred on the body's forward axis, the rest counter-clockwise
/// (`observation: sectors`).
pub fn sector_of(offset: &Vector3<f64>, k: usize, yaw: f64) -> usize {
    let width = std::f64::consts::TAU / k as f64;
    let angle = (offset.y.atan2(offset.x) - yaw + width / 2.0).rem_euclid(std::f64::consts::TAU);
    ((angle / width) as usize).min(k - 1)
}

/// `observation: sectors`: from offsets nearest first, the nearest in each of `k` sectors, in
/// sector order; an empty sector gets its centre direction at the farthest offset's planar
/// distance, at height 0 (no pile there within that distance).
fn sector_offsets(nearest_first: Vec<Vector3<f64>>, k: usize, yaw: f64) -> Vec<Vector3<f64>> {
    let mut slots: Vec<Option<Vector3<f64>>> = vec![None; k];
    for d in &nearest_first {
        let slot = &mut slots[sector_of(d, k, yaw)];
        if slot.is_none() {
            *slot = Some(*d);
        }
    }
    let reach = nearest_first
        .iter()
        .map(|d| d.xy().norm())
        .fold(0.0, f64::max);
    let width = std::f64::consts::TAU / k as f64;
    slots
        .into_iter()
        .enumerate()
        .map(|(j, d)| {
            d.unwrap_or_else(|| {
                let a = yaw + j as f64 * width;
                Vector3::new(reach * a.cos(), reach * a.sin(), 0.0)
            })
        })
        .collect()
}

impl Game {
    /// A game at a given start (see [`sample_start`]).
    pub fn new(
        robot: Robot,
        terrain: Arc<Terrain>,
        params: GameParams,
        start: EpisodeStart,
    ) -> Result<Self, ConfigError> {
        params.validate()?;
        let mut g = Self {
            robot,
            terrain,
            params,
            start,
            goal_feet: [Point3::origin(); LEGS],
            state: GameState {
                stance: start.stance,
                history: [[Phase::Support; 3]; LEGS],
                step: 0,
            },
            done: false,
            success: false,
            total_reward: 0.0,
        };
        g.reset_to(start);
        Ok(g)
    }

    /// Restarts on another field at a given start and target (a start drawn on `terrain`):
    /// training over a field family moves each game to the field its episode drew.
    pub fn reset_on(&mut self, terrain: Arc<Terrain>, start: EpisodeStart) {
        self.terrain = terrain;
        self.reset_to(start);
    }

    /// Restarts at a given start and target.
    pub fn reset_to(&mut self, start: EpisodeStart) {
        let (near, _) = self.terrain.nearest_planar(&start.target);
        let z = self.terrain.top(near).z + self.robot.nominal_height();
        let goal = BodyPose::level(
            Point3::new(start.target.x, start.target.y, z),
            self.params.yaw,
        );
        self.goal_feet =
            std::array::from_fn(|i| goal.to_world(&self.robot.nominal_foot(LegId(i as u8))));
        self.start = start;
        self.state = GameState {
            stance: start.stance,
            history: [[Phase::Support; 3]; LEGS],
            step: 0,
        };
        self.done = false;
        self.success = false;
        self.total_reward = 0.0;
    }

    /// The current state.
    pub fn state(&self) -> &GameState {
        &self.state
    }

    /// This episode's start and target.
    pub fn start(&self) -> &EpisodeStart {
        &self.start
    }

    /// The field.
    pub fn terrain(&self) -> &Arc<Terrain> {
        &self.terrain
    }

    /// The robot.
    pub fn robot(&self) -> &Robot {
        &self.robot
    }

    /// The parameters.
    pub fn params(&self) -> &GameParams {
        &self.params
    }

    /// Target foot positions `p^g`.
    pub fn goal_feet(&self) -> &[Point3<f64>; LEGS] {
        &self.goal_feet
    }

    /// Whether the episode is over, and whether at the target.
    pub fn finished(&self) -> (bool, bool) {
        (self.done, self.success)
    }

    /// Sum over steps of the mean over legs of `r_i` (for AER).
    pub fn total_reward(&self) -> f64 {
        self.total_reward
    }

    /// Which tripod swings next under the fixed gait: the one that did not swing last.
    pub fn next_swing_tripod(&self) -> usize {
        // Tripod 0 = {0, 2, 4}. If leg 0 swung most recently, tripod 1 swings next.
        usize::from(self.state.history[0][0] == Phase::Swing)
    }

    /// The local observations `o_1..o_6` (eq. 12).
    pub fn observations(&self) -> [[f64; OBS_DIM]; LEGS] {
        let s = &self.state.stance;
        std::array::from_fn(|i| {
            let mut o = [0.0; OBS_DIM];
            o[0..3].copy_from_slice(s.pose.position.coords.as_slice());
            o[3] = s.pose.roll;
            o[4] = s.pose.pitch;
            for (j, f) in s.feet.iter().enumerate() {
                o[5 + 3 * j..8 + 3 * j].copy_from_slice(f.coords.as_slice());
            }
            for k in 0..3 {
                o[23 + k] = self.state.history[i][k].value();
            }
            let pr = s.feet[i] - self.goal_feet[i];
            o[26..29].copy_from_slice(pr.as_slice());
            o
        })
    }

    /// Per leg, the offsets [m] from its swing reference at the current pose to the tops of
    /// `game.local_piles` piles: the nearest (in 3-D, as a swing foot snaps), nearest first
    /// (`observation: local`; on a field with fewer piles the farthest is repeated), or the
    /// nearest per direction sector (`observation: sectors`, [`ObservationMode::Sectors`]).
    /// Always `local_piles` offsets.
    pub fn local_piles(&self) -> [Vec<Vector3<f64>>; LEGS] {
        let pose = self.state.stance.pose;
        let k = self.params.local_piles;
        let sectors = self.params.observation == ObservationMode::Sectors;
        std::array::from_fn(|i| {
            let base = self.swing_base(i, &pose);
            let found = self
                .terrain
                .nearest_n(&base, if sectors { 4 * k } else { k });
            let offsets = found.into_iter().map(|(p, _)| self.terrain.top(p) - base);
            if sectors {
                sector_offsets(offsets.collect(), k, pose.yaw)
            } else {
                let mut v: Vec<Vector3<f64>> = offsets.collect();
                let last = v.last().copied().unwrap_or_else(Vector3::zeros);
                v.resize(k, last);
                v
            }
        })
    }

    /// Where a swing action of leg `i` starts from when the body is about to be at `pending`
    /// ([`SwingReference`]): the pile a swing foot lands on is the one nearest this plus `a_cs`.
    pub fn swing_base(&self, i: usize, pending: &BodyPose) -> Point3<f64> {
        swing_base(&self.params, &self.robot, &self.state.stance, i, pending)
    }

    /// The pile leg `i`'s swing foot lands on when it aims at `aim` with the body about to be at
    /// `pending` ([`FootholdRule`]).
    pub fn foothold(&self, i: usize, pending: &BodyPose, aim: &Point3<f64>) -> usize {
        match self.params.foothold {
            FootholdRule::Nearest => self.terrain.nearest(aim).0,
            FootholdRule::Reachable => {
                let near = self.terrain.nearest_n(aim, self.params.foothold_candidates);
                let leg = LegId(i as u8);
                near.iter()
                    .map(|(p, _)| *p)
                    .find(|p| self.robot.foot_margin(leg, pending, &self.terrain.top(*p)) > 0.0)
                    .unwrap_or(near[0].0)
            }
        }
    }

    /// Builds the pending stance for an action (no feasibility check yet).
    pub fn propose(&self, action: &HybridAction) -> Result<Proposal, GameError> {
        if self.done {
            return Err(GameError::EpisodeOver);
        }
        let b = &self.params.bounds;
        for (i, a) in action.legs.iter().enumerate() {
            let finite = a
                .swing
                .iter()
                .chain(a.body.iter())
                .chain(a.tilt.iter())
                .all(|v| v.is_finite());
            if !finite {
                return Err(GameError::NonFiniteAction { leg: i as u8 });
            }
        }
        let cur = &self.state.stance;
        let support: [bool; LEGS] = std::array::from_fn(|i| action.legs[i].phase == Phase::Support);
        let n_c = support.iter().filter(|s| **s).count();
        let mut d_body = Vector3::zeros();
        let mut d_tilt = [0.0; 2];
        for a in action.legs.iter().filter(|a| a.phase == Phase::Support) {
            d_body += Vector3::new(
                a.body.x.clamp(-b.body_xy, b.body_xy),
                a.body.y.clamp(-b.body_xy, b.body_xy),
                a.body.z.clamp(-b.body_z, b.body_z),
            );
            d_tilt[0] += a.tilt[0].clamp(-b.body_angle, b.body_angle);
            d_tilt[1] += a.tilt[1].clamp(-b.body_angle, b.body_angle);
        }
        if n_c > 0 {
            d_body /= n_c as f64;
            d_tilt[0] /= n_c as f64;
            d_tilt[1] /= n_c as f64;
        }
        let pose = BodyPose {
            position: cur.pose.position + d_body,
            roll: cur.pose.roll + d_tilt[0],
            pitch: cur.pose.pitch + d_tilt[1],
            yaw: cur.pose.yaw,
        };
        let mut feet = cur.feet;
        let mut normals = [Vector3::z(); LEGS];
        for i in 0..LEGS {
            let a = &action.legs[i];
            if a.phase == Phase::Swing {
                let d = Vector3::new(
                    a.swing.x.clamp(-b.swing_xy, b.swing_xy),
                    a.swing.y.clamp(-b.swing_xy, b.swing_xy),
                    a.swing.z.clamp(-b.swing_z, b.swing_z),
                );
                let pile = self.foothold(i, &pose, &(self.swing_base(i, &pose) + d));
                feet[i] = self.terrain.top(pile);
                normals[i] = self.terrain.normal(pile);
            } else {
                let (pile, _) = self.terrain.nearest(&cur.feet[i]);
                normals[i] = self.terrain.normal(pile);
            }
        }
        let to = Stance { pose, feet };
        let kinematic_legs: [bool; LEGS] =
            std::array::from_fn(|i| self.robot.foot_margin(LegId(i as u8), &pose, &feet[i]) <= 0.0);
        let (legal, _, _) = phase_check(GaitMode::Free, &support);
        Ok(Proposal {
            transition: Transition {
                from: *cur,
                to,
                support,
                normals,
            },
            kinematic_legs,
            phase_illegal: !legal,
        })
    }

    /// Applies the verdict on a proposal made from the current state: moves (or not), rewards,
    /// and checks for the end of the episode.
    pub fn apply(&mut self, proposal: &Proposal, verdict: &Verdict) -> StepOutcome {
        let r = &self.params.reward;
        let before = self.state.stance;
        let t = &proposal.transition;
        let phases: [Phase; LEGS] = std::array::from_fn(|i| Phase::from_support(t.support[i]));
        let mut terms = RewardTerms {
            phase: if proposal.phase_illegal { r.phase } else { 0.0 },
            kinematic: std::array::from_fn(|i| match r.kinematic_share {
                KinematicShare::Own if proposal.kinematic_legs[i] => r.kinematic,
                KinematicShare::Own => 0.0,
                KinematicShare::Shared => r.kinematic * proposal.kinematic_violations() as f64,
            }),
            infeasible: if verdict.feasible { 0.0 } else { r.infeasible },
            step: r.step,
            same_phase: std::array::from_fn(|i| {
                let h = &self.state.history[i];
                if h.iter().all(|p| *p == phases[i]) {
                    r.same_phase
                } else {
                    0.0
                }
            }),
            progress: [0.0; LEGS],
            goal: 0.0,
        };
        if verdict.feasible {
            let after = t.to;
            let target = self.start.target;
            let d0 = (before.pose.position.xy() - target).norm();
            let d1 = (after.pose.position.xy() - target).norm();
            for i in 0..LEGS {
                let f0 = (before.feet[i] - self.goal_feet[i]).norm();
                let f1 = (after.feet[i] - self.goal_feet[i]).norm();
                terms.progress[i] = r.progress_body * (d0 - d1) + r.progress_foot * (f0 - f1);
            }
            self.state.stance = after;
            for i in 0..LEGS {
                let h = &mut self.state.history[i];
                *h = [phases[i], h[0], h[1]];
            }
            if d1 <= self.params.target_radius {
                self.success = true;
                terms.goal = r.goal;
            }
        }
        self.state.step += 1;
        self.done = self.success || self.state.step >= self.params.max_steps;
        let rewards = terms.per_leg();
        self.total_reward += rewards.iter().sum::<f64>() / LEGS as f64;
        StepOutcome {
            rewards,
            terms,
            verdict: verdict.clone(),
            done: self.done,
            success: self.success,
        }
    }

    /// Proposes, checks with `tfm` in this thread, applies (tests and tools; the rollout goes
    /// through a [`FeasibilityOracle`]).
    pub fn step(&mut self, action: &HybridAction, tfm: &Tfm) -> Result<StepOutcome, GameError> {
        let p = self.propose(action)?;
        let verdict = tfm.check(&p.transition)?;
        Ok(self.apply(&p, &verdict))
    }
}
