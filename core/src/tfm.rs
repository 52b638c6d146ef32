//! The Transition Feasibility Model `T(s_t, a_t, s'_{t+1})` (appendix C), free gait and fixed
//! (tripod) gait.
//!
//! Three checks, in order; the first that fails decides the verdict:
//! - `T_c`, the phase check (C.1): at least 3 support legs, and no three ring-adjacent legs all in
//!   swing. The fixed gait accepts only the two tripods (`{0, 2, 4}` or `{1, 3, 5}` supporting).
//! - `T_k`, kinematics (C.2, eq. 15): every foot inside its leg's 12-plane polyhedron at the start and
//!   at the end pose, and every support foot at `kinematic_samples - 1` poses along the body path.
//!   Margin: the smallest signed distance to a plane [m].
//! - `T_d`, dynamics (C.3, eq. 16-20) as a convex second-order cone program solved by Clarabel.
//!
//! # How `T_d` is made convex
//! The paper optimises body trajectory and forces together with IPOPT (non-convex: the torques
//! `f_i x (r_B - p_i)` are bilinear, `I(theta)` and `C(theta)` are non-linear). We **fix the body
//! trajectory** to a smooth reference and keep only the contact forces (and a margin) as decision
//! variables:
//! - `r_B(t) = r_0 + (r_1 - r_0) s(t/T)` and `theta(t) = theta_0 + (theta_1 - theta_0) s(t/T)` with the
//!   quintic `s(u) = 10u^3 - 15u^4 + 6u^5` (zero velocity and acceleration at both ends: each
//!   transition starts and ends at rest), duration `T`, `K` intervals, knots `t_k = kT/K`.
//! - Accelerations `a_k = r_B''(t_k)` and the rate of angular momentum `dL/dt (t_k)` follow from the
//!   reference, with `omega = ^W R_B E(theta) theta_dot` (eq. 17's matrix `E`, used in its standard
//!   direction: Euler-angle rates to body angular velocity) and `L = I omega`, `I = R I_B R^T`.
//! - Newton-Euler (eq. 16a and 16b) is imposed **at every knot** with that reference motion:
//!   `sum_i f_{ik} = m (a_k - g)` and `sum_i (p_i - r_k) x f_{ik} = dL/dt (t_k)`: linear in the forces.
//!   The paper collocates eq. 16 with the trapezoidal rule (eq. 18) because its path is a decision
//!   variable; ours is known, and trapezoidal rows would constrain only `F_k + F_{k+1}`, which let
//!   the solver carry a body at rest outside its support polygon with the middle knot's forces (at
//!   `K = 2`, 3-12 mm outside was accepted). Per knot, the start and the end (both at rest) are
//!   exactly static balance, whatever `K`.
//! - Swing legs have no force variables (their forces are zero). Support forces lie in exact
//!   friction cones (eq. 19 and 20 together): `||(f.t1, f.t2)|| <= mu f.n - s`, a second-order cone.
//!   The exact cone is stricter than the paper's linearised pyramid (eq. 20), which admits tangential
//!   forces up to `sqrt(2) mu f.n` along its diagonals: a transition feasible only in the pyramid's
//!   corners is rejected here.
//! - Clarabel maximises the margin `s` (bounded by `mu m g`). `s* >= min_dynamic_margin` (validated
//!   `>= 0`) is feasible; the margin [N] is `s*` (or the closed form's lower bound of it, below).
//!   If no force distribution satisfies the equalities at all (for example fewer than three
//!   non-collinear supports), Clarabel reports primal infeasibility.
//!
//! Why `K = 2` by default: Clarabel's time grows about linearly with the knots (about 70 us per knot
//! with six supports on this 2-core machine), and the motion is slow (a 50 mm step in 1 s peaks at
//! 0.3 m/s^2 against g = 9.81), so the forces are dominated by statics. The support polygon is fixed
//! during a transition and the centre of mass moves on a straight segment, so static balance at the
//! two ends and the middle already implies it along the way; more knots mostly check the small
//! inertial terms more finely. `tfm.intervals` raises it. `T_k` samples the path more finely
//! (`tfm.kinematic_samples`), since the workspace constraints do depend on intermediate poses when
//! the body tilts.
//!
//! Before Clarabel, a closed form: at each knot the forces of least weighted norm that satisfy
//! the equalities (one 6 x 6 solve). They bound the optimum `s*` from below, so where their
//! smallest cone margin clears `min_dynamic_margin` at every knot the transition is feasible and
//! Clarabel is skipped (`tfm.closed_form_accept`; the margin reported is then that bound). Each
//! thread keeps one Clarabel solver per program shape and gives it each check's data
//! (`tfm.reuse_solver`), so a check pays for the interior-point iterations and not for the set-up.
//!
//! Cost in conservatism: a transition that needs a body path other than the straight smooth one
//! (for example swaying sideways to move over a support triangle) is rejected here although the
//! paper's free-trajectory problem could accept it; the quintic profile also fixes the timing.
//! Within the fixed path the cones are exact (no linearisation), so nothing else is lost.

#![allow(non_snake_case)]

use clarabel::algebra::CscMatrix;
use clarabel::solver::{
    DefaultSettingsBuilder, DefaultSolver, IPSolver, SolverStatus, SupportedConeT,
};
use nalgebra::{Matrix3, Matrix6, Point3, Rotation3, Vector3, Vector6};
use serde::{Deserialize, Serialize};
use std::cell::RefCell;

use crate::error::{ConfigError, TfmError};
use crate::robot::{BodyPose, LegId, Robot, LEGS};

/// Free gait (any legal phase combination) or the fixed tripod gait.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum GaitMode {
    /// The free gait TFM.
    Free,
    /// The fixed-gait (tripod) TFM of Fu et al.: only the two tripods.
    Tripod,
}

impl std::str::FromStr for GaitMode {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.to_ascii_lowercase().as_str() {
            "free" => Ok(Self::Free),
            "tripod" | "fixed" => Ok(Self::Tripod),
            other => Err(format!("unknown gait {other:?}: use free or tripod")),
        }
    }
}

/// Parameters of the feasibility model.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TfmParams {
    /// Duration `T` of one transition [s] (our choice: 1 s).
    pub duration: f64,
    /// Number of collocation intervals `K` of `T_d` (our choice: 2, so 3 knots; see the module docs).
    pub intervals: usize,
    /// Number of sub-intervals at which `T_k` checks the support feet along the body path (our
    /// choice: 8; the check is cheap, so it is finer than the dynamics grid).
    pub kinematic_samples: usize,
    /// Coulomb friction coefficient `mu` (our choice: 0.6).
    pub friction: f64,
    /// Gravity [m/s^2].
    pub gravity: f64,
    /// Smallest accepted dynamic margin `s*` [N] (our choice: 0.05 N).
    pub min_dynamic_margin: f64,
    /// Smallest accepted kinematic margin [m] (eq. 15 is strict: 0).
    pub min_kinematic_margin: f64,
    /// Clarabel iteration limit.
    pub max_iter: u32,
    /// Keep one Clarabel solver per problem shape (support count, knots) and thread, and give
    /// it each new transition's data, instead of building a solver per check (our choice: on).
    /// The program is the same; what is saved is the set-up (the KKT system's ordering and
    /// allocation). Its constraint matrix then keeps the entries that happen to be zero, so the
    /// arithmetic may differ from a fresh solver's in the last digits (`tests/tfm.rs` holds the
    /// verdicts equal on 100 000 sampled transitions).
    pub reuse_solver: bool,
    /// Accept without Clarabel a transition whose closed-form force distribution already clears
    /// `min_dynamic_margin` at every knot (our choice: on). At each knot the forces of least
    /// weighted norm that satisfy Newton-Euler are found from one 6 x 6 system; any forces that
    /// satisfy it bound the program's optimum from below, so such a transition is feasible, and
    /// its verdict is the one Clarabel gives. Its margin is then that lower bound, not the
    /// optimum. Transitions it does not clear go to Clarabel as before.
    pub closed_form_accept: bool,
    /// How much a tangential force counts against a normal one in that distribution's norm
    /// (our choice: 0.05, chosen on the tuning fields, `core/examples/closed_form_sweep.rs`):
    /// `f^T W f` with `W = n n^T + (I - n n^T) / share`, so the forces lean towards the cones'
    /// axes. In `(0, 1]`; it changes which transitions skip Clarabel, never a verdict.
    pub closed_form_tangent_share: f64,
}

impl Default for TfmParams {
    fn default() -> Self {
        Self {
            duration: 1.0,
            intervals: 2,
            kinematic_samples: 8,
            friction: 0.6,
            gravity: 9.81,
            min_dynamic_margin: 0.05,
            min_kinematic_margin: 0.0,
            max_iter: 50,
            reuse_solver: true,
            closed_form_accept: true,
            closed_form_tangent_share: 0.05,
        }
    }
}

impl TfmParams {
    /// Checks every value.
    pub fn validate(&self) -> Result<(), ConfigError> {
        if !(self.duration.is_finite() && self.duration > 0.0) {
            return Err(ConfigError::invalid(
                "tfm.duration",
                "must be finite and positive",
            ));
        }
        if !(1..=64).contains(&self.intervals) {
            return Err(ConfigError::invalid("tfm.intervals", "must be in 1..=64"));
        }
        if !(self.friction.is_finite() && self.friction > 0.0) {
            return Err(ConfigError::invalid(
                "tfm.friction",
                "must be finite and positive",
            ));
        }
        if !(self.gravity.is_finite() && self.gravity > 0.0) {
            return Err(ConfigError::invalid(
                "tfm.gravity",
                "must be finite and positive",
            ));
        }
        if !self.min_dynamic_margin.is_finite() || !self.min_kinematic_margin.is_finite() {
            return Err(ConfigError::invalid("tfm.min_*_margin", "must be finite"));
        }
        if self.min_dynamic_margin < 0.0 {
            // A negative margin would accept forces outside the friction cones.
            return Err(ConfigError::invalid(
                "tfm.min_dynamic_margin",
                "must be at least 0 (a negative margin accepts forces outside the friction cones)",
            ));
        }
        if !(1..=256).contains(&self.kinematic_samples) {
            return Err(ConfigError::invalid(
                "tfm.kinematic_samples",
                "must be in 1..=256",
            ));
        }
        if !(self.closed_form_tangent_share > 0.0 && self.closed_form_tangent_share <= 1.0) {
            return Err(ConfigError::invalid(
                "tfm.closed_form_tangent_share",
                "must be in (0, 1]",
            ));
        }
        if self.max_iter == 0 {
            return Err(ConfigError::invalid("tfm.max_iter", "must be at least 1"));
        }
        Ok(())
    }
}

/// Where the robot stands: body pose and the six feet in the world frame.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Stance {
    /// Body pose.
    pub pose: BodyPose,
    /// Feet in the world frame [m], ring order.
    pub feet: [Point3<f64>; LEGS],
}

impl Stance {
    /// Whether every number is finite.
    pub fn is_finite(&self) -> bool {
        self.pose.is_finite() && self.feet.iter().all(|p| p.iter().all(|v| v.is_finite()))
    }
}

/// A candidate transition: from one stance to the next with each leg's phase during it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Transition {
    /// Stance at the start (`s_t`).
    pub from: Stance,
    /// Pending stance at the end (`s'_{t+1}`).
    pub to: Stance,
    /// Phase of each leg during the transition: `true` support (`a_d = 1`), `false` swing.
    pub support: [bool; LEGS],
    /// Contact normal at each foot (unit after normalisation); flat pile tops give `+z`.
    #[serde(default = "up_normals")]
    pub normals: [Vector3<f64>; LEGS],
}

fn up_normals() -> [Vector3<f64>; LEGS] {
    [Vector3::z(); LEGS]
}

/// Which check failed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Check {
    /// `T_c`, phase combination (C.1).
    Phase,
    /// `T_k`, kinematics (C.2).
    Kinematics,
    /// `T_d`, dynamics (C.3).
    Dynamics,
}

/// Where along the transition a kinematic check failed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum KinStage {
    /// At the start stance.
    Start,
    /// At an interior knot of the body path (support legs only).
    Path,
    /// At the end stance.
    End,
}

/// Margins of the checks that ran.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Margins {
    /// Phase slack: `min(N_c - 3, min over adjacent triples of supports - 1)` (free gait); `>= 0` is
    /// legal. The fixed gait reports 0 for a tripod and -1 otherwise.
    pub phase: f64,
    /// Smallest signed distance of a foot inside its polyhedron [m], if `T_k` ran.
    pub kinematic: Option<f64>,
    /// Largest friction-cone margin `s*` [N], if `T_d` ran and the solver found one.
    pub dynamic: Option<f64>,
}

/// The answer of the feasibility model for one transition.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Verdict {
    /// `T = 1`.
    pub feasible: bool,
    /// The first check that failed, if any.
    pub failed: Option<Check>,
    /// The leg that failed it, where one leg is to blame (kinematics; phase for the lowest swing
    /// leg of a bad triple).
    pub leg: Option<LegId>,
    /// Where a kinematic failure happened.
    pub stage: Option<KinStage>,
    /// Margin of the deciding check: the failed check's margin, or the dynamic margin [N] when
    /// feasible. Units: phase count, metres or newtons.
    pub margin: f64,
    /// All margins computed.
    pub margins: Margins,
    /// Clarabel's status when it did not converge (`T_d` is then counted as failed: inconclusive).
    pub solver_status: Option<String>,
}

/// Ring-adjacent triples of legs (C.1).
pub const ADJACENT_TRIPLES: [[usize; 3]; LEGS] = [
    [0, 1, 2],
    [1, 2, 3],
    [2, 3, 4],
    [3, 4, 5],
    [4, 5, 0],
    [5, 0, 1],
];

/// The two tripods, as support patterns.
pub const TRIPODS: [[bool; LEGS]; 2] = [
    [true, false, true, false, true, false],
    [false, true, false, true, false, true],
];

/// `T_c` on its own: `(legal, slack, leg to blame)`.
pub fn phase_check(mode: GaitMode, support: &[bool; LEGS]) -> (bool, f64, Option<LegId>) {
    match mode {
        GaitMode::Tripod => {
            let ok = TRIPODS.contains(support);
            (ok, if ok { 0.0 } else { -1.0 }, None)
        }
        GaitMode::Free => {
            let n_c = support.iter().filter(|s| **s).count() as i64;
            let mut slack = n_c - 3;
            let mut blame = None;
            for t in ADJACENT_TRIPLES {
                let c = t.iter().filter(|&&i| support[i]).count() as i64;
                if c - 1 < slack {
                    slack = c - 1;
                }
                if c == 0 && blame.is_none() {
                    blame = Some(LegId(t[0] as u8));
                }
            }
            (slack >= 0, slack as f64, blame)
        }
    }
}

/// Quintic time scaling and its first two derivatives with respect to `u` in `[0, 1]`.
fn quintic(u: f64) -> (f64, f64, f64) {
    let (u2, u3) = (u * u, u * u * u);
    (
        10.0 * u3 - 15.0 * u3 * u + 6.0 * u3 * u2,
        30.0 * u2 - 60.0 * u3 + 30.0 * u3 * u,
        60.0 * u - 180.0 * u2 + 120.0 * u3,
    )
}

/// The body along the reference path at normalised time `u`.
fn pose_at(from: &BodyPose, to: &BodyPose, s: f64) -> BodyPose {
    BodyPose {
        position: from.position + (to.position - from.position) * s,
        roll: from.roll + (to.roll - from.roll) * s,
        pitch: from.pitch + (to.pitch - from.pitch) * s,
        yaw: from.yaw,
    }
}

fn skew(d: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -d.z, d.y, d.z, 0.0, -d.x, -d.y, d.x, 0.0)
}

/// The feasibility model: a robot plus parameters; cheap to clone, `Send + Sync`.
#[derive(Debug, Clone)]
pub struct Tfm {
    robot: Robot,
    params: TfmParams,
    mode: GaitMode,
}

impl Tfm {
    /// Builds the model from validated parameters.
    pub fn new(robot: Robot, params: TfmParams, mode: GaitMode) -> Result<Self, ConfigError> {
        params.validate()?;
        Ok(Self {
            robot,
            params,
            mode,
        })
    }

    /// The robot.
    pub fn robot(&self) -> &Robot {
        &self.robot
    }

    /// The parameters.
    pub fn params(&self) -> &TfmParams {
        &self.params
    }

    /// Free or fixed gait.
    pub fn mode(&self) -> GaitMode {
        self.mode
    }

    /// The same model with another gait mode.
    pub fn with_mode(&self, mode: GaitMode) -> Self {
        Self {
            mode,
            ..self.clone()
        }
    }

    /// Checks a batch of transitions; one result per input, in order.
    pub fn check_batch(&self, transitions: &[Transition]) -> Vec<Result<Verdict, TfmError>> {
        transitions.iter().map(|t| self.check(t)).collect()
    }

    /// Checks one transition. Deterministic; `Err` only for malformed input.
    pub fn check(&self, t: &Transition) -> Result<Verdict, TfmError> {
        let normals = validate(t)?;
        let (legal, slack, blame) = phase_check(self.mode, &t.support);
        let mut margins = Margins {
            phase: slack,
            kinematic: None,
            dynamic: None,
        };
        if !legal {
            return Ok(Verdict {
                feasible: false,
                failed: Some(Check::Phase),
                leg: blame,
                stage: None,
                margin: slack,
                margins,
                solver_status: None,
            });
        }
        let (kin, leg, stage) = self.kinematic_margin(t);
        margins.kinematic = Some(kin);
        if kin <= self.params.min_kinematic_margin {
            return Ok(Verdict {
                feasible: false,
                failed: Some(Check::Kinematics),
                leg: Some(leg),
                stage: Some(stage),
                margin: kin,
                margins,
                solver_status: None,
            });
        }
        let dynamic = self.dynamic_margin(t, &normals);
        match dynamic {
            DynamicOutcome::Margin(s) => {
                margins.dynamic = Some(s);
                let ok = s >= self.params.min_dynamic_margin;
                Ok(Verdict {
                    feasible: ok,
                    failed: (!ok).then_some(Check::Dynamics),
                    leg: None,
                    stage: None,
                    margin: s,
                    margins,
                    solver_status: None,
                })
            }
            DynamicOutcome::Infeasible => Ok(self.no_forces(margins, None)),
            DynamicOutcome::Inconclusive(status) => Ok(self.no_forces(margins, Some(status))),
        }
    }

    /// The verdict when `T_d` found no force distribution (or no answer).
    fn no_forces(&self, margins: Margins, solver_status: Option<String>) -> Verdict {
        Verdict {
            feasible: false,
            failed: Some(Check::Dynamics),
            leg: None,
            stage: None,
            margin: -self.s_max(),
            margins,
            solver_status,
        }
    }

    fn s_max(&self) -> f64 {
        self.params.friction * self.robot.params().mass * self.params.gravity
    }

    /// `T_k` on its own: `(margin [m], worst leg, where)`.
    pub fn kinematic_margin(&self, t: &Transition) -> (f64, LegId, KinStage) {
        let mut worst = (f64::INFINITY, LegId(0), KinStage::Start);
        let mut consider = |m: f64, leg: LegId, stage: KinStage| {
            if m < worst.0 {
                worst = (m, leg, stage);
            }
        };
        for (stance, stage) in [(&t.from, KinStage::Start), (&t.to, KinStage::End)] {
            for leg in LegId::ALL {
                consider(
                    self.robot
                        .foot_margin(leg, &stance.pose, &stance.feet[leg.index()]),
                    leg,
                    stage,
                );
            }
        }
        let k = self.params.kinematic_samples;
        for j in 1..k {
            let (s, _, _) = quintic(j as f64 / k as f64);
            let pose = pose_at(&t.from.pose, &t.to.pose, s);
            for leg in LegId::ALL {
                let i = leg.index();
                if t.support[i] {
                    consider(
                        self.robot.foot_margin(leg, &pose, &t.from.feet[i]),
                        leg,
                        KinStage::Path,
                    );
                }
            }
        }
        worst
    }

    /// `T_d` on its own (no phase or kinematic check first).
    pub fn dynamics(&self, t: &Transition) -> Result<DynamicOutcome, TfmError> {
        let normals = validate(t)?;
        Ok(self.dynamic_margin(t, &normals))
    }

    /// `T_d`'s margin: the reference path's loads at the `K + 1` knots ([`Self::reference_path`]);
    /// accepted in closed form where every knot clears the threshold
    /// ([`TfmParams::closed_form_accept`]); otherwise the largest margin `s` of the second-order
    /// cone program of eq. 16-20 ([`Self::margin_program`]), solved by Clarabel
    /// ([`Self::solve_margin`]).
    fn dynamic_margin(&self, t: &Transition, normals: &[Vector3<f64>; LEGS]) -> DynamicOutcome {
        let supports: Vec<usize> = (0..LEGS).filter(|&i| t.support[i]).collect();
        if supports.is_empty() {
            // Nothing can hold the body up against gravity.
            return DynamicOutcome::Infeasible;
        }
        let path = self.reference_path(t);
        if self.params.closed_form_accept {
            if let Some(accepted) = self.closed_form_margin(t, normals, &supports, &path) {
                return accepted;
            }
        }
        let program = self.margin_program(t, normals, &supports, &path);
        self.solve_margin(program, supports.len())
    }

    /// The reference path at each knot `k = 0..=K` (`u = k / K`): the body's position `r_k`, its
    /// linear acceleration `a_k`, and the rate of its angular momentum `dL/dt (t_k)`.
    fn reference_path(&self, t: &Transition) -> ReferencePath {
        let p = &self.params;
        let ib = self.robot.params().inertia;
        let I_B = Matrix3::from_diagonal(&Vector3::new(ib[0], ib[1], ib[2]));
        let K = p.intervals;
        let T = p.duration;
        let (from, to) = (&t.from.pose, &t.to.pose);
        let dr = to.position - from.position;
        let dth = Vector3::new(to.roll - from.roll, to.pitch - from.pitch, 0.0);

        // Angular momentum `L(u) = I_w(u) omega_w(u)` along the reference path, `u = t / T`.
        let momentum = |u: f64| {
            let (s, ds, _) = quintic(u);
            let pose = pose_at(from, to, s);
            let theta_dot = dth * ds / T;
            let (phi, th) = (pose.roll, pose.pitch);
            // Eq. 17's matrix E(theta): Euler rates -> body angular velocity (ZYX convention).
            let E = Matrix3::new(
                1.0,
                0.0,
                -th.sin(),
                0.0,
                phi.cos(),
                phi.sin() * th.cos(),
                0.0,
                -phi.sin(),
                phi.cos() * th.cos(),
            );
            let R: Rotation3<f64> = pose.rotation();
            let omega_w = R * (E * theta_dot);
            let I_w = R.matrix() * I_B * R.matrix().transpose();
            I_w * omega_w
        };

        // Reference path at each knot: position, linear acceleration, rate of angular momentum.
        // `dL/dt` by a central difference of the closed-form `L(u)` (step 1e-4 of the transition,
        // error O(1e-8) relative); it is exactly zero at both ends, where the path is at rest.
        const DU: f64 = 1e-4;
        let mut r = Vec::with_capacity(K + 1);
        let mut acc = Vec::with_capacity(K + 1);
        let mut L_dot = Vec::with_capacity(K + 1);
        for k in 0..=K {
            let u = k as f64 / K as f64;
            let (s, _, dds) = quintic(u);
            r.push(pose_at(from, to, s).position);
            acc.push(dr * dds / (T * T));
            L_dot.push(if k == 0 || k == K {
                Vector3::zeros()
            } else {
                (momentum(u + DU) - momentum(u - DU)) / (2.0 * DU * T)
            });
        }
        ReferencePath { r, acc, L_dot }
    }

    /// The closed-form accept ([`TfmParams::closed_form_accept`]): `Some` margin (the lowest of
    /// the knots) when every knot's closed-form forces clear `min_dynamic_margin`; `None` sends
    /// the transition to the program.
    fn closed_form_margin(
        &self,
        t: &Transition,
        normals: &[Vector3<f64>; LEGS],
        supports: &[usize],
        path: &ReferencePath,
    ) -> Option<DynamicOutcome> {
        let p = &self.params;
        let m = self.robot.params().mass;
        let g = Vector3::new(0.0, 0.0, -p.gravity);
        let K = p.intervals;
        let ReferencePath { r, acc, L_dot } = path;
        // Accepted only if every knot clears the threshold: the first that does not sends
        // the transition to Clarabel, and the knots after it are not looked at.
        let form = ClosedForm::new(supports, normals, p);
        let mut lowest = self.s_max();
        let cleared = (0..=K).all(|k| {
            let load = KnotLoad {
                r: r[k],
                force: (acc[k] - g) * m,
                moment: L_dot[k],
            };
            match form.margin(&t.from.feet, &load) {
                Some(s) if s >= p.min_dynamic_margin => {
                    lowest = lowest.min(s);
                    true
                }
                _ => false,
            }
        });
        if cleared {
            return Some(DynamicOutcome::Margin(lowest));
        }
        None
    }

    /// The program of eq. 16-20 with a margin `s` to maximise: the forces `f_{k,j}` of the
    /// supports at every knot (3 each, knot-major), then `s`; Newton-Euler imposed at each knot,
    /// each force in its friction cone less `s`, and `s <= s_max`.
    fn margin_program(
        &self,
        t: &Transition,
        normals: &[Vector3<f64>; LEGS],
        supports: &[usize],
        path: &ReferencePath,
    ) -> MarginProgram {
        let p = &self.params;
        let m = self.robot.params().mass;
        let g = Vector3::new(0.0, 0.0, -p.gravity);
        let K = p.intervals;
        let ns = supports.len();
        let ReferencePath { r, acc, L_dot } = path;
        // Decision variables: f_{k,j} (3 each, knot-major), then s.
        let n = 3 * ns * (K + 1) + 1;
        let var = |k: usize, j: usize, c: usize| 3 * (ns * k + j) + c;
        let s_idx = n - 1;
        let mut rows = Vec::new();
        let mut cols = Vec::new();
        let mut vals = Vec::new();
        let mut b = Vec::new();
        let mut row = 0usize;
        // A reused solver needs the same sparsity pattern for every transition of its shape, so
        // it keeps the entries that happen to be zero; a fresh one drops them.
        let keep_zeros = p.reuse_solver;
        let mut push = |r: usize, c: usize, x: f64| {
            if x != 0.0 || keep_zeros {
                rows.push(r);
                cols.push(c);
                vals.push(x);
            }
        };
        // Newton-Euler at every knot with the reference motion (eq. 16a and 16b, which eq. 18
        // collocates; the path is known, so each knot is imposed exactly):
        //   sum_i f_{ik} = m (a_k - g),    sum_i (p_i - r_k) x f_{ik} = dL/dt (t_k).
        for k in 0..=K {
            let lin = (acc[k] - g) * m;
            for c in 0..3 {
                for j in 0..ns {
                    push(row + c, var(k, j, c), 1.0);
                }
                b.push(lin[c]);
            }
            for (j, &i) in supports.iter().enumerate() {
                let S = skew(&(t.from.feet[i] - r[k]));
                for a in 0..3 {
                    for c in 0..3 {
                        // The diagonal of a cross product's matrix is zero in every transition.
                        if a != c {
                            push(row + 3 + a, var(k, j, c), S[(a, c)]);
                        }
                    }
                }
            }
            for a in 0..3 {
                b.push(L_dot[k][a]);
            }
            row += 6;
        }
        let n_eq = row;
        // Eq. 19-20 with a margin: (mu n.f - s, t1.f, t2.f) in SOC(3).
        let mu = p.friction;
        for k in 0..=K {
            for (j, &i) in supports.iter().enumerate() {
                let nrm = normals[i];
                let (t1, t2) = tangents(&nrm);
                for c in 0..3 {
                    push(row, var(k, j, c), -mu * nrm[c]);
                    push(row + 1, var(k, j, c), -t1[c]);
                    push(row + 2, var(k, j, c), -t2[c]);
                }
                push(row, s_idx, 1.0);
                b.extend_from_slice(&[0.0, 0.0, 0.0]);
                row += 3;
            }
        }
        // s <= s_max keeps the program bounded.
        push(row, s_idx, 1.0);
        b.push(self.s_max());
        row += 1;

        let A = CscMatrix::new_from_triplets(row, n, rows, cols, vals);
        let P = CscMatrix::zeros((n, n));
        let mut q = vec![0.0; n];
        q[s_idx] = -1.0;
        let mut cones = vec![SupportedConeT::ZeroConeT(n_eq)];
        cones.extend(std::iter::repeat_n(
            SupportedConeT::SecondOrderConeT(3),
            ns * (K + 1),
        ));
        cones.push(SupportedConeT::NonnegativeConeT(1));
        MarginProgram {
            P,
            q,
            A,
            b,
            cones,
            s_idx,
        }
    }

    /// Solves `program` (of `ns` supports) with Clarabel: a fresh solver, or with
    /// [`TfmParams::reuse_solver`] this thread's solver of the same shape with new `A` and `b`.
    fn solve_margin(&self, program: MarginProgram, ns: usize) -> DynamicOutcome {
        let p = &self.params;
        let K = p.intervals;
        let MarginProgram {
            P,
            q,
            A,
            b,
            cones,
            s_idx,
        } = program;
        let outcome = |solver: &DefaultSolver<f64>| match solver.solution.status {
            SolverStatus::Solved | SolverStatus::AlmostSolved => {
                DynamicOutcome::Margin(solver.solution.x[s_idx])
            }
            SolverStatus::PrimalInfeasible | SolverStatus::AlmostPrimalInfeasible => {
                DynamicOutcome::Infeasible
            }
            other => DynamicOutcome::Inconclusive(format!("{other:?}")),
        };
        let fresh = |P: &CscMatrix<f64>, q: &[f64], A: &CscMatrix<f64>, b: &[f64]| {
            let settings = DefaultSettingsBuilder::default()
                .verbose(false)
                .max_iter(p.max_iter)
                .presolve_enable(false)
                .equilibrate_enable(false)
                .tol_gap_abs(1e-4)
                .tol_gap_rel(1e-4)
                .tol_feas(1e-6)
                .iterative_refinement_enable(false)
                .build()
                .expect("static settings are valid");
            DefaultSolver::new(P, q, A, b, &cones, settings)
        };
        if !p.reuse_solver {
            return match fresh(&P, &q, &A, &b) {
                Ok(mut solver) => {
                    solver.solve();
                    outcome(&solver)
                }
                Err(e) => DynamicOutcome::Inconclusive(format!("setup: {e}")),
            };
        }
        // The problem's shape: everything but A's values and b is fixed by it (the cones, q,
        // P, the settings).
        let shape = (ns, K, p.max_iter);
        SOLVERS.with_borrow_mut(|solvers| {
            if let Some((_, solver)) = solvers.iter_mut().find(|(k, _)| *k == shape) {
                if solver.update_A(&A).is_ok() && solver.update_b(&b).is_ok() {
                    solver.solve();
                    return outcome(solver);
                }
            }
            solvers.retain(|(k, _)| *k != shape);
            match fresh(&P, &q, &A, &b) {
                Ok(mut solver) => {
                    solver.solve();
                    let out = outcome(&solver);
                    solvers.push((shape, solver));
                    out
                }
                Err(e) => DynamicOutcome::Inconclusive(format!("setup: {e}")),
            }
        })
    }
}

/// The reference path's loads at each knot `k = 0..=K`: `r_k`, `a_k` and `dL/dt (t_k)`.
struct ReferencePath {
    r: Vec<Point3<f64>>,
    acc: Vec<Vector3<f64>>,
    L_dot: Vec<Vector3<f64>>,
}

/// The margin program in Clarabel's form: maximise `s` (`min q^T x`, `P = 0`) subject to
/// `A x + slack = b`, the slack in `cones`; `x[s_idx]` is `s`.
struct MarginProgram {
    P: CscMatrix<f64>,
    q: Vec<f64>,
    A: CscMatrix<f64>,
    b: Vec<f64>,
    cones: Vec<SupportedConeT<f64>>,
    s_idx: usize,
}

/// What the supports must give at one knot: where the body is, the force and the moment about it.
struct KnotLoad {
    r: Point3<f64>,
    force: Vector3<f64>,
    moment: Vector3<f64>,
}

/// The closed-form force distribution of one transition's supports
/// ([`TfmParams::closed_form_accept`]): the support forces `f_j` of least weighted norm
/// (tangential components weighted `1 / share`, [`TfmParams::closed_form_tangent_share`]) with
/// `sum f_j = force` and `sum (p_j - r) x f_j = moment` at a knot. Those forces satisfy the
/// knot's equalities, so their smallest cone margin is at most the largest margin the program
/// can reach there.
struct ClosedForm {
    /// Each support leg, its normal `n` and its `W_j^-1 = c I + (1 - c) n n^T` (the same at
    /// every knot).
    legs: Vec<(usize, Vector3<f64>, Matrix3<f64>)>,
    mu: f64,
}

impl ClosedForm {
    fn new(supports: &[usize], normals: &[Vector3<f64>; LEGS], p: &TfmParams) -> Self {
        let c = p.closed_form_tangent_share;
        let legs = supports
            .iter()
            .map(|&i| {
                let n = normals[i];
                (
                    i,
                    n,
                    Matrix3::identity() * c + n * n.transpose() * (1.0 - c),
                )
            })
            .collect();
        Self {
            legs,
            mu: p.friction,
        }
    }

    /// The smallest `mu n_j.f_j - |(t1_j.f_j, t2_j.f_j)|` over the support legs at one knot.
    /// `None` when the supports cannot balance a moment (fewer than three, or collinear).
    fn margin(&self, feet: &[Point3<f64>; LEGS], load: &KnotLoad) -> Option<f64> {
        let KnotLoad { r, force, moment } = load;
        // G_j = [I; S_j] with S_j = skew(p_j - r), made once for both passes below.
        let mut skews = [Matrix3::zeros(); LEGS];
        for (j, (i, _, _)) in self.legs.iter().enumerate() {
            skews[j] = skew(&(feet[*i] - r));
        }
        // G W^-1 G^T, block by block.
        let (mut a, mut b, mut d) = (Matrix3::zeros(), Matrix3::zeros(), Matrix3::zeros());
        for ((_, _, w), sk) in self.legs.iter().zip(&skews) {
            let sw = sk * w;
            a += w;
            b += sw;
            d += sw * sk.transpose();
        }
        let mut m = Matrix6::zeros();
        m.fixed_view_mut::<3, 3>(0, 0).copy_from(&a);
        m.fixed_view_mut::<3, 3>(0, 3).copy_from(&b.transpose());
        m.fixed_view_mut::<3, 3>(3, 0).copy_from(&b);
        m.fixed_view_mut::<3, 3>(3, 3).copy_from(&d);
        let h = Vector6::new(force.x, force.y, force.z, moment.x, moment.y, moment.z);
        let y = m.cholesky()?.solve(&h);
        let (top, bot) = (y.fixed_rows::<3>(0), y.fixed_rows::<3>(3));
        let mut lowest = f64::INFINITY;
        for ((_, n, w), sk) in self.legs.iter().zip(&skews) {
            let f = w * (top + sk.transpose() * bot);
            let (t1, t2) = tangents(n);
            lowest = lowest.min(self.mu * n.dot(&f) - t1.dot(&f).hypot(t2.dot(&f)));
        }
        lowest.is_finite().then_some(lowest)
    }
}

/// What fixes a dynamics program's structure: support legs, intervals, iteration limit.
type Shape = (usize, usize, u32);

thread_local! {
    /// The reused Clarabel solvers of this thread ([`TfmParams::reuse_solver`]), by shape: at
    /// most 6 x the interval counts in use.
    static SOLVERS: RefCell<Vec<(Shape, DefaultSolver<f64>)>> = const { RefCell::new(Vec::new()) };
}

/// What `T_d` found.
#[derive(Debug, Clone, PartialEq)]
pub enum DynamicOutcome {
    /// The largest friction-cone margin `s*` [N] (feasible when at least `min_dynamic_margin`).
    Margin(f64),
    /// No force distribution satisfies the dynamics at all.
    Infeasible,
    /// The solver stopped without an answer; its status.
    Inconclusive(String),
}

/// Two unit tangents orthogonal to a unit normal.
fn tangents(n: &Vector3<f64>) -> (Vector3<f64>, Vector3<f64>) {
    let a = if n.x.abs() < 0.9 {
        Vector3::x()
    } else {
        Vector3::y()
    };
    let t1 = (a - n * n.dot(&a)).normalize();
    let t2 = n.cross(&t1);
    (t1, t2)
}

/// Checks a transition's numbers; returns the unit normals.
fn validate(t: &Transition) -> Result<[Vector3<f64>; LEGS], TfmError> {
    if !t.from.is_finite() {
        return Err(TfmError::NonFinite { field: "from" });
    }
    if !t.to.is_finite() {
        return Err(TfmError::NonFinite { field: "to" });
    }
    if t.normals.iter().any(|n| !n.iter().all(|v| v.is_finite())) {
        return Err(TfmError::NonFinite { field: "normals" });
    }
    if (t.from.pose.yaw - t.to.pose.yaw).abs() > 1e-9 {
        return Err(TfmError::YawChanged {
            from: t.from.pose.yaw,
            to: t.to.pose.yaw,
        });
    }
    let mut out = [Vector3::z(); LEGS];
    for i in 0..LEGS {
        if t.support[i] {
            let d = (t.to.feet[i] - t.from.feet[i]).norm();
            if d > 1e-9 {
                return Err(TfmError::SupportFootMoved {
                    leg: i as u8,
                    distance: d,
                });
            }
        }
        let len = t.normals[i].norm();
        if len < 1e-12 {
            return Err(TfmError::ZeroNormal { leg: i as u8 });
        }
        out[i] = t.normals[i] / len;
    }
    Ok(out)
}
