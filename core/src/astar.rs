//! A*-Tripod and A*-Free (appendix D): A* over a 20 x 20 grid of centre-of-mass positions whose
//! edges are checked by the fixed-gait or the free-gait feasibility model.
//!
//! # Our choices where the paper is silent
//! - Grid nodes are cell centres of an `n x n` grid over the field (`n = 20`: 60 mm cells). The stance
//!   at a node is [`stance_at`] of its centre (nearest piles to the nominal feet that are reachable);
//!   a node without a stance is blocked. The start node is the episode's real start stance; goal nodes
//!   are those whose centre is within the target radius of the target.
//! - Edges go to the 8 neighbours (from the start: the 9 nodes around it). An edge is a short
//!   sequence of transitions of the Markov game, each checked by the feasibility model; the body moves
//!   in equal parts along the straight line:
//!   - **A*-Tripod**: tripod `{0, 2, 4}` swings to its new footholds, then tripod `{1, 3, 5}`: two
//!     transitions, fixed-gait model.
//!   - **A*-Free**: only the legs whose foothold changes swing. The first feasible of: all of them at
//!     once; by tripods; by the pairs `{0, 3}, {1, 4}, {2, 5}` (quadruped); one at a time (wave).
//!     Empty groups are skipped; free-gait model.
//! - Edge cost = number of transitions (the game's steps), so AES is comparable with the learned
//!   methods. Heuristic: the remaining x-y distance to the target area over the longest edge per
//!   transition (`sqrt(2) cell / 1`), which is admissible.
//! - A pair fails when no path exists or the path needs more than the game's step budget (100).
//!   Failed pairs count `max_steps` steps in AES.
//! - Edge verdicts between grid nodes do not depend on the pair, so a [`Planner`] caches them across
//!   pairs on the same field.

use std::cmp::Ordering;
use std::collections::{BinaryHeap, HashMap};

use nalgebra::{Point2, Vector3};
use serde::{Deserialize, Serialize};

use crate::error::ConfigError;
use crate::game::{normalised_action, stance_at, stance_is_valid, EpisodeStart, GameParams};
use crate::metrics::EpisodeRecord;
use crate::robot::{BodyPose, LEGS};
use crate::terrain::Terrain;
use crate::tfm::{GaitMode, Stance, Tfm, Transition, TRIPODS};

/// A* parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AstarParams {
    /// Grid cells per side (appendix D: 20).
    pub grid: usize,
    /// Take only transitions one of the policy's actions can ask for (the game's action bounds:
    /// a body step within `body_xy`/`body_z`/`body_angle`, each swing within reach of its swing
    /// reference), so that every step of a plan is a demonstration (`hexgait demos --bounded`).
    /// Off by default: appendix D's A* knows only the TFM.
    pub action_bounds: bool,
}

impl Default for AstarParams {
    fn default() -> Self {
        Self {
            grid: 20,
            action_bounds: false,
        }
    }
}

impl AstarParams {
    /// Checks every value.
    pub fn validate(&self) -> Result<(), ConfigError> {
        if !(2..=200).contains(&self.grid) {
            return Err(ConfigError::invalid("astar.grid", "must be in 2..=200"));
        }
        Ok(())
    }
}

/// A planned path: the stances after each transition, and its phases.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Plan {
    /// Stances, starting with the start stance; one more than transitions.
    pub stances: Vec<Stance>,
    /// Support pattern of each transition.
    pub phases: Vec<[bool; LEGS]>,
}

impl Plan {
    /// Number of transitions (game steps).
    pub fn steps(&self) -> usize {
        self.phases.len()
    }
}

/// The result of one start/target pair.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PairResult {
    /// Whether a path within the step budget was found.
    pub success: bool,
    /// Steps of the path, or the step budget when it failed.
    pub steps: usize,
    /// Start-target distance [mm].
    pub distance_mm: f64,
    /// The plan, when found.
    pub plan: Option<Plan>,
    /// A* nodes expanded.
    pub expanded: usize,
    /// Transitions this plan checked with the TFM (edges already cached by an earlier plan on
    /// the field cost none).
    #[serde(default)]
    pub tfm_solves: u64,
}

impl PairResult {
    /// The pair as an episode record for the metrics (A* has no reward).
    pub fn record(&self) -> EpisodeRecord {
        EpisodeRecord {
            steps: self.steps,
            distance_mm: self.distance_mm,
            total_reward: None,
            success: self.success,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
enum Node {
    Start,
    Cell(u16, u16),
}

/// The stances after each transition of an edge, and their support patterns.
type Edge = Option<(Vec<Stance>, Vec<[bool; LEGS]>)>;
/// Cell pair to edge.
type EdgeCache = HashMap<((u16, u16), (u16, u16)), Edge>;
/// A* back-pointers: node to (previous node, stances, phases).
type Parents = HashMap<Node, (Node, Vec<Stance>, Vec<[bool; LEGS]>)>;

/// A* planner on one field with one gait, caching edges between grid cells across pairs.
pub struct Planner<'a> {
    tfm: Tfm,
    terrain: &'a Terrain,
    game: GameParams,
    grid: usize,
    cell: f64,
    action_bounds: bool,
    stances: HashMap<(u16, u16), Option<Stance>>,
    edges: EdgeCache,
    /// Transitions checked with the TFM so far (counted from `&self`).
    solves: std::sync::atomic::AtomicU64,
}

#[derive(PartialEq)]
struct Open {
    f: f64,
    g: usize,
    node: Node,
}
impl Eq for Open {}
impl Ord for Open {
    fn cmp(&self, o: &Self) -> Ordering {
        o.f.total_cmp(&self.f).then_with(|| self.g.cmp(&o.g))
    }
}
impl PartialOrd for Open {
    fn partial_cmp(&self, o: &Self) -> Option<Ordering> {
        Some(self.cmp(o))
    }
}

impl<'a> Planner<'a> {
    /// A planner; `tfm`'s mode picks A*-Free or A*-Tripod.
    pub fn new(
        tfm: Tfm,
        terrain: &'a Terrain,
        game: GameParams,
        params: &AstarParams,
    ) -> Result<Self, ConfigError> {
        params.validate()?;
        game.validate()?;
        let cell = terrain.size() / params.grid as f64;
        Ok(Self {
            tfm,
            terrain,
            game,
            grid: params.grid,
            cell,
            action_bounds: params.action_bounds,
            stances: HashMap::new(),
            edges: HashMap::new(),
            solves: std::sync::atomic::AtomicU64::new(0),
        })
    }

    fn centre(&self, c: (u16, u16)) -> Point2<f64> {
        Point2::new(
            (c.0 as f64 + 0.5) * self.cell,
            (c.1 as f64 + 0.5) * self.cell,
        )
    }

    fn cell_stance(&mut self, c: (u16, u16)) -> Option<Stance> {
        if let Some(s) = self.stances.get(&c) {
            return *s;
        }
        let xy = self.centre(c);
        let s = stance_at(
            self.tfm.robot(),
            self.terrain,
            xy,
            self.game.yaw,
            self.game.stance_candidates,
            self.game.stance_margin,
        )
        .filter(|s| stance_is_valid(&self.tfm, s));
        self.stances.insert(c, s);
        s
    }

    /// Tries to move from one stance to another; returns the intermediate stances and phases.
    fn connect(&self, a: &Stance, b: &Stance) -> Edge {
        let moving: [bool; LEGS] = std::array::from_fn(|i| (a.feet[i] - b.feet[i]).norm() > 1e-9);
        let groups: Vec<Vec<[bool; LEGS]>> = match self.tfm.mode() {
            GaitMode::Tripod => vec![TRIPODS.iter().map(|t| t.map(|s| !s)).collect()],
            GaitMode::Free => {
                let all = vec![moving];
                let tri: Vec<_> = TRIPODS
                    .iter()
                    .map(|t| std::array::from_fn(|i| moving[i] && !t[i]))
                    .collect();
                let quad: Vec<_> = (0..3)
                    .map(|k| std::array::from_fn(|i| moving[i] && (i == k || i == k + 3)))
                    .collect();
                let wave: Vec<_> = (0..LEGS)
                    .map(|k| std::array::from_fn(|i| moving[i] && i == k))
                    .collect();
                vec![all, tri, quad, wave]
            }
        };
        'pattern: for swing_sets in groups {
            let mut sets: Vec<[bool; LEGS]> = swing_sets;
            if self.tfm.mode() == GaitMode::Free {
                sets.retain(|s| s.iter().any(|x| *x));
                if sets.is_empty() {
                    sets.push([false; LEGS]);
                }
            }
            let n = sets.len();
            let mut cur = *a;
            let mut stances = Vec::with_capacity(n);
            let mut phases = Vec::with_capacity(n);
            for (k, swing) in sets.iter().enumerate() {
                let u = (k + 1) as f64 / n as f64;
                let pos = a.pose.position + (b.pose.position - a.pose.position) * u;
                let mut next = Stance {
                    pose: BodyPose {
                        position: pos,
                        ..b.pose
                    },
                    feet: cur.feet,
                };
                for i in 0..LEGS {
                    if swing[i] {
                        next.feet[i] = b.feet[i];
                    }
                }
                let support = swing.map(|s| !s);
                let t = Transition {
                    from: cur,
                    to: next,
                    support,
                    normals: [Vector3::z(); LEGS],
                };
                if self.action_bounds
                    && normalised_action(&self.game, self.tfm.robot(), &t).is_err()
                {
                    continue 'pattern;
                }
                self.solves
                    .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                match self.tfm.check(&t) {
                    Ok(v) if v.feasible => {}
                    _ => continue 'pattern,
                }
                stances.push(next);
                phases.push(support);
                cur = next;
            }
            return Some((stances, phases));
        }
        None
    }

    fn edge(&mut self, from: (u16, u16), to: (u16, u16)) -> Edge {
        if let Some(e) = self.edges.get(&(from, to)) {
            return e.clone();
        }
        let e = match (self.cell_stance(from), self.cell_stance(to)) {
            (Some(a), Some(b)) => self.connect(&a, &b),
            _ => None,
        };
        self.edges.insert((from, to), e.clone());
        e
    }

    /// Plans from a start stance to a target area.
    pub fn plan(&mut self, start: &EpisodeStart) -> PairResult {
        let solves = |p: &Self| p.solves.load(std::sync::atomic::Ordering::Relaxed);
        let solves_before = solves(self);
        let distance_mm = start.distance() * 1000.0;
        let budget = self.game.max_steps as usize;
        let target = start.target;
        let radius = self.game.target_radius;
        let per_step = self.cell * std::f64::consts::SQRT_2;
        let n = self.grid as i64;
        let h = |p: Point2<f64>| ((p - target).norm() - radius).max(0.0) / per_step;
        let mut open = BinaryHeap::new();
        let mut best: HashMap<Node, usize> = HashMap::new();
        let mut parent: Parents = HashMap::new();
        best.insert(Node::Start, 0);
        open.push(Open {
            f: h(start.stance.pose.position.xy()),
            g: 0,
            node: Node::Start,
        });
        let mut expanded = 0;
        let start_cell = (
            ((start.stance.pose.position.x / self.cell).floor() as i64).clamp(0, n - 1),
            ((start.stance.pose.position.y / self.cell).floor() as i64).clamp(0, n - 1),
        );
        while let Some(Open { g, node, .. }) = open.pop() {
            if best.get(&node).is_some_and(|&b| g > b) {
                continue;
            }
            let here = match node {
                Node::Start => start.stance.pose.position.xy(),
                Node::Cell(x, y) => self.centre((x, y)),
            };
            if node != Node::Start && (here - target).norm() <= radius {
                let plan = self.rebuild(start, node, &parent);
                return PairResult {
                    success: true,
                    steps: g,
                    distance_mm,
                    plan: Some(plan),
                    expanded,
                    tfm_solves: solves(self) - solves_before,
                };
            }
            expanded += 1;
            let (cx, cy) = match node {
                Node::Start => start_cell,
                Node::Cell(x, y) => (x as i64, y as i64),
            };
            for dx in -1..=1i64 {
                for dy in -1..=1i64 {
                    if node != Node::Start && dx == 0 && dy == 0 {
                        continue;
                    }
                    let (nx, ny) = (cx + dx, cy + dy);
                    if nx < 0 || ny < 0 || nx >= n || ny >= n {
                        continue;
                    }
                    let to = (nx as u16, ny as u16);
                    let edge = match node {
                        Node::Start => match self.cell_stance(to) {
                            Some(b) => self.connect(&start.stance, &b),
                            None => None,
                        },
                        Node::Cell(x, y) => self.edge((x, y), to),
                    };
                    let Some((stances, phases)) = edge else {
                        continue;
                    };
                    let ng = g + phases.len();
                    if ng > budget {
                        continue;
                    }
                    let next = Node::Cell(to.0, to.1);
                    if best.get(&next).is_none_or(|&b| ng < b) {
                        best.insert(next, ng);
                        parent.insert(next, (node, stances, phases));
                        open.push(Open {
                            f: ng as f64 + h(self.centre(to)),
                            g: ng,
                            node: next,
                        });
                    }
                }
            }
        }
        PairResult {
            success: false,
            steps: budget,
            distance_mm,
            plan: None,
            expanded,
            tfm_solves: solves(self) - solves_before,
        }
    }

    fn rebuild(&self, start: &EpisodeStart, goal: Node, parent: &Parents) -> Plan {
        let mut chunks = Vec::new();
        let mut node = goal;
        while let Some((prev, stances, phases)) = parent.get(&node) {
            chunks.push((stances.clone(), phases.clone()));
            node = *prev;
        }
        let mut plan = Plan {
            stances: vec![start.stance],
            phases: Vec::new(),
        };
        for (s, p) in chunks.into_iter().rev() {
            plan.stances.extend(s);
            plan.phases.extend(p);
        }
        plan
    }
}
