//! The hexapod: geometry (Table 3), leg kinematics and the foot workspace polyhedra (appendix C.2).
//!
//! # Frames and conventions
//! - World frame `W`: x-y is the field plane, z up, metres.
//! - Body frame `B`: origin at the centre of mass `r_B`, x forward, y left, z up. The body pose is
//!   `r_B` plus roll, pitch and a fixed yaw; `^W R_B = R_z(yaw) R_y(pitch) R_x(roll)`.
//! - Leg frame (coxa frame) of leg `i`: origin at the coxa joint (the mount point), rotated about z by
//!   the yaw offset `alpha_i` (eq. 15's `R_Z(alpha_i)`), x pointing away from the body.
//!
//! # Legs
//! Legs are numbered around the body, counter-clockwise seen from above, starting at the left front:
//! `0 LF, 1 LM, 2 LR, 3 RR, 4 RM, 5 RF`. Neighbours on this ring are "adjacent" for the phase check
//! (C.1); the two tripods are `{0, 2, 4}` and `{1, 3, 5}`.
//!
//! # Joints (Table 3)
//! Coxa `q1` about the leg frame's z axis, femur `q2` and tibia `q3` about the horizontal axis
//! perpendicular to the leg plane; with `rho` the horizontal distance from the coxa axis:
//! `rho = L1 + L2 cos q2 + L3 cos(q2 + q3)`, `z = L2 sin q2 + L3 sin(q2 + q3)`,
//! foot `= (rho cos q1, rho sin q1, z)` in the leg frame. `q2 = 0, q3 = -90 deg` is a vertical tibia.
//!
//! # Workspace polyhedron (Fig. 6, eq. 15)
//! The reachable set is sampled into a point cloud ([`Robot::workspace_point_cloud`]); the polyhedron
//! is the wedge `|atan2(y, x)| <= phi` (2 planes, `phi` = the coxa limit less a margin), a height band
//! `z_lo <= z <= z_hi` (2 planes), an inner plane `x >= rho_lo` (1 plane) and 7 chords inscribed in the
//! circle `rho = rho_hi` (7 planes): 12 planes. `[rho_lo, rho_hi] x [z_lo, z_hi]` is the largest
//! rectangle of the leg plane whose every point the planar inverse kinematics reaches within the joint
//! limits, shrunk by a margin. Every point of the polyhedron then has `rho` in `[rho_lo, rho_hi]`,
//! `z` in `[z_lo, z_hi]` and coxa angle within the limit, so it is reachable: the polyhedron is
//! conservative by construction, and a test checks it by sampling.

use nalgebra::{Point3, Rotation3, Vector3};
use serde::{Deserialize, Serialize};

use crate::error::ConfigError;

/// Number of legs.
pub const LEGS: usize = 6;

/// A leg's index on the ring `0 LF, 1 LM, 2 LR, 3 RR, 4 RM, 5 RF`.
#[repr(transparent)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub struct LegId(pub u8);

impl LegId {
    /// All six legs in ring order.
    pub const ALL: [LegId; LEGS] = [LegId(0), LegId(1), LegId(2), LegId(3), LegId(4), LegId(5)];

    /// The index as a `usize`, for arrays.
    pub fn index(self) -> usize {
        self.0 as usize
    }

    /// Short name, `LF`, `LM`, `LR`, `RR`, `RM` or `RF`.
    pub fn name(self) -> &'static str {
        ["LF", "LM", "LR", "RR", "RM", "RF"][self.index() % LEGS]
    }

    /// The leg mirrored left/right (`LF <-> RF`, `LM <-> RM`, `LR <-> RR`).
    pub fn mirrored(self) -> LegId {
        LegId(((LEGS - 1) - self.index()) as u8)
    }
}

impl std::fmt::Display for LegId {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{} ({})", self.0, self.name())
    }
}

/// Geometry and joint limits of the robot (Table 3 plus the choices the paper leaves open).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RobotParams {
    /// Coxa length `L1` [m] (Table 3: 60 mm).
    pub coxa_length: f64,
    /// Femur length `L2` [m] (Table 3: 120 mm).
    pub femur_length: f64,
    /// Tibia length `L3` [m] (Table 3: 145 mm).
    pub tibia_length: f64,
    /// Coxa joint range [rad] (Table 3: [-45, 45] deg).
    pub coxa_range: [f64; 2],
    /// Femur joint range [rad] (Table 3: [-45, 45] deg).
    pub femur_range: [f64; 2],
    /// Tibia joint range [rad] (Table 3: [-135, -45] deg).
    pub tibia_range: [f64; 2],
    /// Body length, front to rear mount points [m] (Table 3: 240 mm).
    pub body_length: f64,
    /// Body width at the front and rear mount points [m] (our choice: 120 mm).
    pub body_width_ends: f64,
    /// Body width at the middle mount points [m] (our choice: 200 mm).
    pub body_width_middle: f64,
    /// Yaw offsets `alpha_i` of the coxa frames [rad], ring order (our choice: +-45, +-90, +-135 deg).
    pub yaw_offsets: [f64; LEGS],
    /// Mass `m` [kg] (our choice: 2.5 kg).
    pub mass: f64,
    /// Principal moments of inertia `I_B` in the body frame [kg m^2] (our choice).
    pub inertia: [f64; 3],
    /// Margin kept inside the reachable rectangle and the coxa limit when building the polyhedra [m]
    /// (the same number is used in radians for the coxa wedge, scaled by 1/0.1 m).
    pub workspace_margin: f64,
    /// Grid step for the reachable-rectangle search [m].
    pub workspace_grid: f64,
}

impl Default for RobotParams {
    fn default() -> Self {
        let d = std::f64::consts::PI / 180.0;
        Self {
            coxa_length: 0.060,
            femur_length: 0.120,
            tibia_length: 0.145,
            coxa_range: [-45.0 * d, 45.0 * d],
            femur_range: [-45.0 * d, 45.0 * d],
            tibia_range: [-135.0 * d, -45.0 * d],
            body_length: 0.240,
            body_width_ends: 0.120,
            body_width_middle: 0.200,
            yaw_offsets: [
                45.0 * d,
                90.0 * d,
                135.0 * d,
                -135.0 * d,
                -90.0 * d,
                -45.0 * d,
            ],
            mass: 2.5,
            inertia: [0.012, 0.020, 0.028],
            workspace_margin: 0.003,
            workspace_grid: 0.002,
        }
    }
}

impl RobotParams {
    /// Checks that every value is finite and physically meaningful.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let positive = [
            ("robot.coxa_length", self.coxa_length),
            ("robot.femur_length", self.femur_length),
            ("robot.tibia_length", self.tibia_length),
            ("robot.body_length", self.body_length),
            ("robot.body_width_ends", self.body_width_ends),
            ("robot.body_width_middle", self.body_width_middle),
            ("robot.mass", self.mass),
            ("robot.workspace_grid", self.workspace_grid),
        ];
        for (name, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                return Err(ConfigError::invalid(name, "must be finite and positive"));
            }
        }
        if !(self.workspace_margin.is_finite() && self.workspace_margin >= 0.0) {
            return Err(ConfigError::invalid(
                "robot.workspace_margin",
                "must be finite and >= 0",
            ));
        }
        for (name, r) in [
            ("robot.coxa_range", self.coxa_range),
            ("robot.femur_range", self.femur_range),
            ("robot.tibia_range", self.tibia_range),
        ] {
            if !(r[0].is_finite() && r[1].is_finite() && r[0] < r[1]) {
                return Err(ConfigError::invalid(name, "must be finite with min < max"));
            }
        }
        if self.coxa_range[0] > -0.05 || self.coxa_range[1] < 0.05 {
            return Err(ConfigError::invalid(
                "robot.coxa_range",
                "must contain 0 with room on both sides",
            ));
        }
        if self.coxa_range[1] >= std::f64::consts::FRAC_PI_2
            || self.coxa_range[0] <= -std::f64::consts::FRAC_PI_2
        {
            return Err(ConfigError::invalid(
                "robot.coxa_range",
                "must lie within (-90, 90) deg",
            ));
        }
        if self.yaw_offsets.iter().any(|a| !a.is_finite()) {
            return Err(ConfigError::invalid("robot.yaw_offsets", "must be finite"));
        }
        if self.inertia.iter().any(|v| !(v.is_finite() && *v > 0.0)) {
            return Err(ConfigError::invalid(
                "robot.inertia",
                "must be finite and positive",
            ));
        }
        Ok(())
    }
}

/// Joint angles of one leg [rad]: coxa, femur, tibia.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct JointAngles {
    /// Coxa angle `q1` [rad].
    pub coxa: f64,
    /// Femur angle `q2` [rad].
    pub femur: f64,
    /// Tibia angle `q3` [rad].
    pub tibia: f64,
}

/// Why inverse kinematics found no solution.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum IkFailure {
    /// The point is out of reach of the femur and tibia whatever the limits.
    OutOfReach,
    /// The (unique) solution exists but a joint is outside its range.
    JointLimit,
}

/// A plane `n . p <= d` with unit normal `n`; inside is the side the normal points away from.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Plane {
    /// Outward unit normal.
    pub normal: Vector3<f64>,
    /// Offset [m]: the plane is `{p : normal . p = offset}`.
    pub offset: f64,
}

impl Plane {
    /// Signed distance of `p` inside the half-space [m] (positive inside).
    pub fn margin(&self, p: &Point3<f64>) -> f64 {
        self.offset - self.normal.dot(&p.coords)
    }
}

/// A convex polyhedron as an intersection of half-spaces.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Polyhedron {
    /// The bounding planes (12 for a foot workspace).
    pub planes: Vec<Plane>,
}

impl Polyhedron {
    /// The smallest signed distance to any plane [m]: positive strictly inside (eq. 15 for all planes).
    pub fn margin(&self, p: &Point3<f64>) -> f64 {
        self.planes
            .iter()
            .map(|pl| pl.margin(p))
            .fold(f64::INFINITY, f64::min)
    }

    /// Whether `p` is strictly inside.
    pub fn contains(&self, p: &Point3<f64>) -> bool {
        self.margin(p) > 0.0
    }
}

/// The reachable rectangle of the leg plane that the polyhedra are built from.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct WorkspaceBox {
    /// Smallest horizontal distance from the coxa axis [m].
    pub rho_lo: f64,
    /// Largest horizontal distance from the coxa axis [m].
    pub rho_hi: f64,
    /// Lowest foot height relative to the coxa joint [m].
    pub z_lo: f64,
    /// Highest foot height relative to the coxa joint [m].
    pub z_hi: f64,
    /// Half opening of the coxa wedge [rad].
    pub phi: f64,
}

/// The body pose: centre of mass, roll and pitch; the yaw is fixed during a plan (appendix B.2).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct BodyPose {
    /// Centre of mass `r_B` in the world frame [m].
    pub position: Point3<f64>,
    /// Roll [rad].
    pub roll: f64,
    /// Pitch [rad].
    pub pitch: f64,
    /// Yaw [rad]; fixed along a plan.
    pub yaw: f64,
}

impl BodyPose {
    /// A level pose at `position` with the given yaw.
    pub fn level(position: Point3<f64>, yaw: f64) -> Self {
        Self {
            position,
            roll: 0.0,
            pitch: 0.0,
            yaw,
        }
    }

    /// `^W R_B = R_z(yaw) R_y(pitch) R_x(roll)`.
    pub fn rotation(&self) -> Rotation3<f64> {
        Rotation3::from_euler_angles(self.roll, self.pitch, self.yaw)
    }

    /// A world point expressed in the body frame (`^B_W R (p - r_B)`).
    pub fn to_body(&self, p: &Point3<f64>) -> Point3<f64> {
        Point3::from(self.rotation().inverse() * (p - self.position))
    }

    /// A body-frame point expressed in the world frame.
    pub fn to_world(&self, p: &Point3<f64>) -> Point3<f64> {
        self.position + self.rotation() * p.coords
    }

    /// Whether every component is finite.
    pub fn is_finite(&self) -> bool {
        self.position.iter().all(|v| v.is_finite())
            && self.roll.is_finite()
            && self.pitch.is_finite()
            && self.yaw.is_finite()
    }
}

/// The robot: parameters plus what is derived from them once (mount points, polyhedra, nominal stance).
#[derive(Debug, Clone, PartialEq)]
pub struct Robot {
    params: RobotParams,
    mounts: [Point3<f64>; LEGS],
    workspace: WorkspaceBox,
    /// Polyhedra in the leg frames.
    leg_polyhedra: [Polyhedron; LEGS],
    /// Polyhedra in the body frame.
    body_polyhedra: [Polyhedron; LEGS],
    nominal_feet: [Point3<f64>; LEGS],
}

impl Robot {
    /// Builds the robot, its workspace polyhedra and its nominal stance from validated parameters.
    pub fn new(params: RobotParams) -> Result<Self, ConfigError> {
        params.validate()?;
        let (hl, we, wm) = (
            params.body_length / 2.0,
            params.body_width_ends / 2.0,
            params.body_width_middle / 2.0,
        );
        let mounts = [
            Point3::new(hl, we, 0.0),
            Point3::new(0.0, wm, 0.0),
            Point3::new(-hl, we, 0.0),
            Point3::new(-hl, -we, 0.0),
            Point3::new(0.0, -wm, 0.0),
            Point3::new(hl, -we, 0.0),
        ];
        let workspace = reachable_box(&params)?;
        let leg_poly = leg_polyhedron(&workspace);
        let mut leg_polyhedra: [Polyhedron; LEGS] = std::array::from_fn(|_| leg_poly.clone());
        let mut body_polyhedra = leg_polyhedra.clone();
        let mut nominal_feet = [Point3::origin(); LEGS];
        let nominal_leg = Point3::new(
            (workspace.rho_lo.max(0.0) + workspace.rho_hi) / 2.0,
            0.0,
            (workspace.z_lo + workspace.z_hi) / 2.0,
        );
        for i in 0..LEGS {
            let rot = Rotation3::from_axis_angle(&Vector3::z_axis(), params.yaw_offsets[i]);
            let planes = leg_poly
                .planes
                .iter()
                .map(|pl| {
                    let n = rot * pl.normal;
                    Plane {
                        normal: n,
                        offset: pl.offset + n.dot(&mounts[i].coords),
                    }
                })
                .collect();
            body_polyhedra[i] = Polyhedron { planes };
            leg_polyhedra[i] = leg_poly.clone();
            nominal_feet[i] = mounts[i] + rot * nominal_leg.coords;
        }
        Ok(Self {
            params,
            mounts,
            workspace,
            leg_polyhedra,
            body_polyhedra,
            nominal_feet,
        })
    }

    /// The parameters the robot was built from.
    pub fn params(&self) -> &RobotParams {
        &self.params
    }

    /// Mount point (coxa joint) of a leg in the body frame [m].
    pub fn mount(&self, leg: LegId) -> Point3<f64> {
        self.mounts[leg.index()]
    }

    /// The body's outline at `pose` in the world frame: the mounts in ring order, the first
    /// repeated (a closed polygon to draw).
    pub fn outline(&self, pose: &BodyPose) -> Vec<Point3<f64>> {
        LegId::ALL
            .iter()
            .chain(std::iter::once(&LegId(0)))
            .map(|&l| pose.to_world(&self.mount(l)))
            .collect()
    }

    /// The reachable rectangle the polyhedra were built from.
    pub fn workspace_box(&self) -> WorkspaceBox {
        self.workspace
    }

    /// The 12-plane workspace polyhedron of a leg in the body frame.
    pub fn polyhedron(&self, leg: LegId) -> &Polyhedron {
        &self.body_polyhedra[leg.index()]
    }

    /// The 12-plane workspace polyhedron of a leg in its own coxa frame.
    pub fn leg_polyhedron(&self, leg: LegId) -> &Polyhedron {
        &self.leg_polyhedra[leg.index()]
    }

    /// Nominal foot position of a leg in the body frame: the centre of its workspace rectangle at
    /// zero coxa angle. The nominal body height above the feet is `-nominal_foot.z`.
    pub fn nominal_foot(&self, leg: LegId) -> Point3<f64> {
        self.nominal_feet[leg.index()]
    }

    /// Height of the centre of mass above the feet in the nominal stance [m].
    pub fn nominal_height(&self) -> f64 {
        -(self.workspace.z_lo + self.workspace.z_hi) / 2.0
    }

    /// Kinematic margin of a foot given in the world frame, for a body pose [m] (eq. 15).
    pub fn foot_margin(&self, leg: LegId, pose: &BodyPose, foot_world: &Point3<f64>) -> f64 {
        self.polyhedron(leg).margin(&pose.to_body(foot_world))
    }

    /// Forward kinematics: foot position of a leg in its coxa frame [m].
    pub fn fk_leg(&self, q: &JointAngles) -> Point3<f64> {
        let p = &self.params;
        let rho = p.coxa_length
            + p.femur_length * q.femur.cos()
            + p.tibia_length * (q.femur + q.tibia).cos();
        let z = p.femur_length * q.femur.sin() + p.tibia_length * (q.femur + q.tibia).sin();
        Point3::new(rho * q.coxa.cos(), rho * q.coxa.sin(), z)
    }

    /// Forward kinematics: foot position of a leg in the body frame [m].
    pub fn fk_body(&self, leg: LegId, q: &JointAngles) -> Point3<f64> {
        let rot =
            Rotation3::from_axis_angle(&Vector3::z_axis(), self.params.yaw_offsets[leg.index()]);
        self.mounts[leg.index()] + rot * self.fk_leg(q).coords
    }

    /// Inverse kinematics of a foot given in the body frame, checked against the joint ranges.
    pub fn ik_body(&self, leg: LegId, foot_body: &Point3<f64>) -> Result<JointAngles, IkFailure> {
        let rot =
            Rotation3::from_axis_angle(&Vector3::z_axis(), self.params.yaw_offsets[leg.index()]);
        let p = rot.inverse() * (foot_body - self.mounts[leg.index()]);
        self.ik_leg(&Point3::from(p))
    }

    /// Inverse kinematics of a foot given in the coxa frame, checked against the joint ranges.
    pub fn ik_leg(&self, foot: &Point3<f64>) -> Result<JointAngles, IkFailure> {
        let rho = (foot.x * foot.x + foot.y * foot.y).sqrt();
        let coxa = foot.y.atan2(foot.x);
        let (femur, tibia) = planar_ik(&self.params, rho, foot.z)?;
        let q = JointAngles { coxa, femur, tibia };
        if within(&self.params, &q) {
            Ok(q)
        } else {
            Err(IkFailure::JointLimit)
        }
    }

    /// Samples the joint ranges on a regular grid of `n` values per joint into foot positions in the
    /// coxa frame: the point cloud of the original foot workspace (Fig. 6a).
    pub fn workspace_point_cloud(&self, n: usize) -> Vec<Point3<f64>> {
        let p = &self.params;
        let n = n.max(2);
        let lin = |r: [f64; 2], k: usize| r[0] + (r[1] - r[0]) * k as f64 / (n - 1) as f64;
        let mut out = Vec::with_capacity(n * n * n);
        for a in 0..n {
            for b in 0..n {
                for c in 0..n {
                    let q = JointAngles {
                        coxa: lin(p.coxa_range, a),
                        femur: lin(p.femur_range, b),
                        tibia: lin(p.tibia_range, c),
                    };
                    out.push(self.fk_leg(&q));
                }
            }
        }
        out
    }
}

fn within(p: &RobotParams, q: &JointAngles) -> bool {
    let ok = |v: f64, r: [f64; 2]| v >= r[0] - 1e-12 && v <= r[1] + 1e-12;
    ok(q.coxa, p.coxa_range) && ok(q.femur, p.femur_range) && ok(q.tibia, p.tibia_range)
}

/// Planar inverse kinematics of the femur-tibia pair in the leg plane; returns `(q2, q3)` with the
/// knee solution `q3 <= 0` (the only one Table 3's tibia range admits).
fn planar_ik(p: &RobotParams, rho: f64, z: f64) -> Result<(f64, f64), IkFailure> {
    let u = rho - p.coxa_length;
    let (l2, l3) = (p.femur_length, p.tibia_length);
    let d = (u * u + z * z - l2 * l2 - l3 * l3) / (2.0 * l2 * l3);
    if !(-1.0..=1.0).contains(&d) || !d.is_finite() {
        return Err(IkFailure::OutOfReach);
    }
    let q3 = -d.acos();
    let q2 = z.atan2(u) - (l3 * q3.sin()).atan2(l2 + l3 * q3.cos());
    // Keep q2 in (-pi, pi].
    let q2 =
        (q2 + std::f64::consts::PI).rem_euclid(2.0 * std::f64::consts::PI) - std::f64::consts::PI;
    Ok((q2, q3))
}

/// The largest rectangle `[rho_lo, rho_hi] x [z_lo, z_hi]` of the leg plane that planar inverse
/// kinematics reaches within the femur and tibia ranges, found on a grid and shrunk by the margin.
fn reachable_box(p: &RobotParams) -> Result<WorkspaceBox, ConfigError> {
    let reach = p.coxa_length + p.femur_length + p.tibia_length;
    let h = p.workspace_grid;
    let nr = (reach / h).ceil() as usize + 1;
    let nz = (2.0 * reach / h).ceil() as usize + 1;
    if nr.saturating_mul(nz) > 4_000_000 {
        return Err(ConfigError::invalid(
            "robot.workspace_grid",
            "too fine for the leg size",
        ));
    }
    let ok = |i: usize, j: usize| {
        let rho = i as f64 * h;
        let z = -reach + j as f64 * h;
        planar_ik(p, rho, z)
            .map(|(q2, q3)| {
                q2 >= p.femur_range[0]
                    && q2 <= p.femur_range[1]
                    && q3 >= p.tibia_range[0]
                    && q3 <= p.tibia_range[1]
            })
            .unwrap_or(false)
    };
    // Largest all-true rectangle (histogram method): rows are z, columns are rho.
    let mut heights = vec![0usize; nr];
    let mut best = (0usize, 0usize, 0usize, 0usize, 0usize); // area, i0, i1, j0, j1 (inclusive)
    for j in 0..nz {
        for (i, hgt) in heights.iter_mut().enumerate() {
            *hgt = if ok(i, j) { *hgt + 1 } else { 0 };
        }
        let mut stack: Vec<usize> = Vec::new();
        for i in 0..=nr {
            let cur = if i < nr { heights[i] } else { 0 };
            while let Some(&top) = stack.last() {
                if heights[top] <= cur {
                    break;
                }
                stack.pop();
                let left = stack.last().map(|&s| s + 1).unwrap_or(0);
                let hh = heights[top];
                let area = hh * (i - left);
                if area > best.0 {
                    best = (area, left, i - 1, j + 1 - hh, j);
                }
            }
            stack.push(i);
        }
    }
    if best.0 == 0 {
        return Err(ConfigError::invalid(
            "robot",
            "the legs reach no rectangle of the leg plane",
        ));
    }
    // Shrink by one grid step (the grid only checks cell corners) plus the margin.
    let shrink = h + p.workspace_margin;
    let wb = WorkspaceBox {
        rho_lo: best.1 as f64 * h + shrink,
        rho_hi: best.2 as f64 * h - shrink,
        z_lo: -reach + best.3 as f64 * h + shrink,
        z_hi: -reach + best.4 as f64 * h - shrink,
        phi: p.coxa_range[1].min(-p.coxa_range[0]) - p.workspace_margin / 0.1,
    };
    if !(wb.rho_hi > wb.rho_lo && wb.z_hi > wb.z_lo && wb.phi > 0.0 && wb.rho_lo > 0.0) {
        return Err(ConfigError::invalid(
            "robot.workspace_margin",
            "leaves an empty workspace",
        ));
    }
    Ok(wb)
}

/// The 12-plane polyhedron of a workspace rectangle, in the coxa frame.
fn leg_polyhedron(wb: &WorkspaceBox) -> Polyhedron {
    let mut planes = Vec::with_capacity(12);
    planes.push(Plane {
        normal: Vector3::z(),
        offset: wb.z_hi,
    });
    planes.push(Plane {
        normal: -Vector3::z(),
        offset: -wb.z_lo,
    });
    let (s, c) = wb.phi.sin_cos();
    // Wedge: y cos(phi) - x sin(phi) <= 0 and -y cos(phi) - x sin(phi) <= 0.
    planes.push(Plane {
        normal: Vector3::new(-s, c, 0.0),
        offset: 0.0,
    });
    planes.push(Plane {
        normal: Vector3::new(-s, -c, 0.0),
        offset: 0.0,
    });
    // Inner plane x >= rho_lo.
    planes.push(Plane {
        normal: -Vector3::x(),
        offset: -wb.rho_lo,
    });
    // Seven chords inscribed in the circle rho = rho_hi between -phi and phi.
    const CHORDS: usize = 7;
    let step = 2.0 * wb.phi / CHORDS as f64;
    for k in 0..CHORDS {
        let mid = -wb.phi + (k as f64 + 0.5) * step;
        let n = Vector3::new(mid.cos(), mid.sin(), 0.0);
        planes.push(Plane {
            normal: n,
            offset: wb.rho_hi * (step / 2.0).cos(),
        });
    }
    Polyhedron { planes }
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;
    use rand::{Rng, SeedableRng};

    fn sut() -> Robot {
        Robot::new(RobotParams::default()).unwrap()
    }

    #[test]
    fn each_polyhedron_has_twelve_planes_with_unit_normals() {
        let robot = sut();
        for leg in LegId::ALL {
            let poly = robot.polyhedron(leg);
            assert_eq!(poly.planes.len(), 12);
            for pl in &poly.planes {
                assert_relative_eq!(pl.normal.norm(), 1.0, epsilon = 1e-12);
            }
        }
    }

    #[test]
    fn inverse_kinematics_inverts_forward_kinematics_within_limits() {
        let robot = sut();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let p = robot.params().clone();
        for _ in 0..2000 {
            let q = JointAngles {
                coxa: rng.random_range(p.coxa_range[0]..p.coxa_range[1]),
                femur: rng.random_range(p.femur_range[0]..p.femur_range[1]),
                tibia: rng.random_range(p.tibia_range[0]..p.tibia_range[1]),
            };
            for leg in LegId::ALL {
                let foot = robot.fk_body(leg, &q);
                // Near rho = 0 the coxa angle is ill-defined; the workspace never goes there.
                let local = robot.fk_leg(&q);
                if (local.x * local.x + local.y * local.y).sqrt() < 0.02 {
                    continue;
                }
                let back = robot
                    .ik_body(leg, &foot)
                    .expect("a forward-kinematics point is reachable");
                assert_relative_eq!(back.coxa, q.coxa, epsilon = 1e-7);
                assert_relative_eq!(back.femur, q.femur, epsilon = 1e-7);
                assert_relative_eq!(back.tibia, q.tibia, epsilon = 1e-7);
            }
        }
    }

    #[test]
    fn every_point_inside_each_polyhedron_is_reachable_within_the_joint_limits() {
        let robot = sut();
        let wb = robot.workspace_box();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let r = wb.rho_hi + 0.01;
        for leg in LegId::ALL {
            let poly = robot.polyhedron(leg);
            let rot = Rotation3::from_axis_angle(
                &Vector3::z_axis(),
                robot.params().yaw_offsets[leg.index()],
            );
            let mut inside = 0;
            while inside < 20_000 {
                // Sample a bounding box of the polyhedron in the leg frame, map to the body frame.
                let local = Point3::new(
                    rng.random_range(0.0..r),
                    rng.random_range(-r..r),
                    rng.random_range(wb.z_lo - 0.01..wb.z_hi + 0.01),
                );
                let body = robot.mount(leg) + rot * local.coords;
                if !poly.contains(&body) {
                    continue;
                }
                inside += 1;
                assert!(
                    robot.ik_body(leg, &body).is_ok(),
                    "leg {leg}: {body:?} inside but unreachable"
                );
            }
        }
    }

    #[test]
    fn the_point_cloud_covers_the_polyhedron_and_more() {
        let robot = sut();
        let cloud = robot.workspace_point_cloud(15);
        assert_eq!(cloud.len(), 15 * 15 * 15);
        let poly = robot.leg_polyhedron(LegId(0));
        let inside = cloud.iter().filter(|p| poly.contains(p)).count();
        assert!(inside > 0 && inside < cloud.len(), "inside {inside}");
    }

    #[test]
    fn the_nominal_stance_is_deep_inside_every_polyhedron() {
        let robot = sut();
        for leg in LegId::ALL {
            let m = robot.polyhedron(leg).margin(&robot.nominal_foot(leg));
            assert!(m > 0.02, "leg {leg} margin {m}");
        }
    }

    #[test]
    fn a_foot_far_outside_is_outside_its_polyhedron() {
        let robot = sut();
        for leg in LegId::ALL {
            let far = robot.nominal_foot(leg) + Vector3::new(0.0, 0.0, 0.3);
            assert!(!robot.polyhedron(leg).contains(&far));
        }
    }

    #[test]
    fn polyhedra_mirror_left_right() {
        let robot = sut();
        for leg in LegId::ALL {
            let n = robot.nominal_foot(leg);
            let m = robot.nominal_foot(leg.mirrored());
            assert_relative_eq!(n.x, m.x, epsilon = 1e-12);
            assert_relative_eq!(n.y, -m.y, epsilon = 1e-12);
        }
    }
}
