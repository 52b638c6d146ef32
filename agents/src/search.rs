//! `search`: a best-first search over the policy's own proposed steps, each checked by the TFM,
//! with backtracking, under a node budget and a deadline (issue 42, item 3).
//!
//! The policy alone plays one step at a time and never goes back; A* of appendix D searches a
//! grid of body positions with no idea which steps a robot would take. This planner searches
//! what the policy proposes:
//!
//! 1. The open list starts with the start state. The node of least `f = g + w * h` is expanded:
//!    `g` the feasible steps from the start, `h` the distance left beyond the target radius over
//!    the longest body step the action bounds allow (`sqrt(2) * body_xy`, so `h` never
//!    overestimates the steps left), `w` [`SearchParams::weight`] (1 is A*'s ordering; more is
//!    greedier). Ties go to the node of least `h`, then to the oldest.
//! 2. Expanding a node asks the policy for [`SearchParams::samples`] steps from its state: its
//!    most likely step ([`Draw::Mean`]) and `samples - 1` draws ([`Draw::Sample`], from one
//!    generator seeded with the request's seed), in one forward pass.
//! 3. A proposal the game already shows infeasible (a phase combination the free gait forbids,
//!    or a foot outside its workspace at the end stance: more than nine in ten of the policy's
//!    refused steps, `docs/results/refusals.md`) is dropped without a solve, as is one that lands
//!    where a node already stands (the same footholds and body position, to the millimetre) or
//!    repeats another of the expansion's (the same end stance and support pattern).
//!    Dropping is always sound: no step enters a plan without the TFM's yes.
//! 4. The rest go to the oracle in one batch; each feasible one is a child. A child at the
//!    target ends the search with its path. A node that was expanded goes back on the open list
//!    with its `f` raised by one, up to [`SearchParams::visits`] expansions, so a node whose
//!    draws all failed can be drawn again later (stochastic draws differ).
//! 5. When the open list empties, the budget of expansions is spent or the deadline passes, the
//!    search fails and returns the path to the node nearest the target.
//!
//! Deterministic with its seed: the same policy, field, start, parameters and seed give the same
//! plan (the deadline aside: a search the deadline stops depends on the machine's speed).

use std::cmp::Ordering;
use std::collections::{BinaryHeap, HashSet};
use std::time::{Duration, Instant};

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use tch::Tensor;

use hexgait_core::astar::Plan;
use hexgait_core::game::{EpisodeStart, FeasibilityOracle, Game, Proposal};
use hexgait_core::metrics::EpisodeRecord;
use hexgait_core::robot::LEGS;
use hexgait_core::terrain::Terrain;
use hexgait_core::tfm::Stance;
use hexgait_core::ModelConfig;

use crate::error::AgentError;
use crate::policy::{Draw, PolicyRef};
use crate::rollout::game_major;
use crate::spec::Method;

/// How `search` searches. Defaults chosen on the tuning set (`docs/results/search.md`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SearchParams {
    /// Steps asked of the policy per expansion (its most likely step and `samples - 1` draws).
    pub samples: usize,
    /// Most expansions a search makes (the node budget).
    pub max_expansions: usize,
    /// Weight of the distance left in a node's order (1: A*'s `g + h`; more: greedier).
    pub weight: f64,
    /// Expansions of one node at most (each with new draws).
    pub visits: usize,
    /// Drop, without a solve, proposals the game shows infeasible (phase rule, workspace).
    pub prefilter: bool,
}

impl Default for SearchParams {
    fn default() -> Self {
        Self {
            samples: 16,
            max_expansions: 300,
            weight: 10.0,
            visits: 2,
            prefilter: true,
        }
    }
}

/// The most steps asked of the policy per expansion.
pub const MAX_SAMPLES: usize = 64;
/// The largest node budget a search takes.
pub const MAX_EXPANSIONS: usize = 100_000;

impl SearchParams {
    /// Checks every value.
    pub fn validate(&self) -> Result<(), AgentError> {
        if !(1..=MAX_SAMPLES).contains(&self.samples) {
            return Err(AgentError::config(
                "search.samples",
                format!("{}: must be 1 to {MAX_SAMPLES}", self.samples),
            ));
        }
        if !(1..=MAX_EXPANSIONS).contains(&self.max_expansions) {
            return Err(AgentError::config(
                "search.max_expansions",
                format!("{}: must be 1 to {MAX_EXPANSIONS}", self.max_expansions),
            ));
        }
        if !(self.weight.is_finite() && (0.0..=100.0).contains(&self.weight)) {
            return Err(AgentError::config(
                "search.weight",
                format!("{}: must be a number from 0 to 100", self.weight),
            ));
        }
        if !(1..=16).contains(&self.visits) {
            return Err(AgentError::config(
                "search.visits",
                format!("{}: must be 1 to 16", self.visits),
            ));
        }
        Ok(())
    }
}

/// Why a search stopped.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Stop {
    /// A node reached the target.
    Reached,
    /// Nothing left to expand.
    Exhausted,
    /// The node budget was spent.
    Budget,
    /// The deadline passed.
    Deadline,
}

impl Stop {
    /// The name in replies and files.
    pub fn name(self) -> &'static str {
        match self {
            Self::Reached => "reached",
            Self::Exhausted => "exhausted",
            Self::Budget => "budget",
            Self::Deadline => "deadline",
        }
    }
}

/// One search's outcome.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Searched {
    /// Steps (of the plan when it reached the target; the step budget when not, as an episode
    /// that timed out), distance, success. No reward: the search is not an episode.
    pub record: EpisodeRecord,
    /// The path to the target, or to the node nearest it.
    pub plan: Plan,
    /// Why it stopped.
    pub stop: Stop,
    /// Nodes expanded.
    pub expansions: usize,
    /// Proposals dropped without a solve (infeasible as proposed, or a repeat).
    pub dropped: u64,
}

/// A node: a game state reached by feasible steps, and how.
struct Node {
    game: Game,
    parent: Option<usize>,
    /// Support pattern of the step that led here.
    support: [bool; LEGS],
    g: u32,
    h: f64,
    visits: usize,
}

/// An open-list entry (a max-heap, so ordered in reverse).
#[derive(Debug, Clone, Copy)]
struct Open {
    f: f64,
    h: f64,
    order: u64,
    node: usize,
}

impl PartialEq for Open {
    fn eq(&self, o: &Self) -> bool {
        self.cmp(o) == Ordering::Equal
    }
}
impl Eq for Open {}
impl PartialOrd for Open {
    fn partial_cmp(&self, o: &Self) -> Option<Ordering> {
        Some(self.cmp(o))
    }
}
impl Ord for Open {
    fn cmp(&self, o: &Self) -> Ordering {
        o.f.total_cmp(&self.f)
            .then(o.h.total_cmp(&self.h))
            .then(o.order.cmp(&self.order))
    }
}

/// Where a stance stands, to the millimetre: its feet and body position.
fn key(s: &Stance) -> [i32; 3 * LEGS + 3] {
    let mm = |v: f64| (v * 1000.0).round() as i32;
    let mut k = [0; 3 * LEGS + 3];
    for (i, f) in s.feet.iter().enumerate() {
        k[3 * i] = mm(f.x);
        k[3 * i + 1] = mm(f.y);
        k[3 * i + 2] = mm(f.z);
    }
    let p = s.pose.position;
    k[3 * LEGS] = mm(p.x);
    k[3 * LEGS + 1] = mm(p.y);
    k[3 * LEGS + 2] = mm(p.z);
    k
}

/// Plans from `start` on `terrain` by searching the policy's proposed steps (the module's
/// description); the oracle checks every step that enters a plan. `deadline`: the search stops
/// when it passes (checked before each expansion).
#[allow(clippy::too_many_arguments)]
pub fn search(
    policy: PolicyRef<'_>,
    method: Method,
    model: &ModelConfig,
    terrain: std::sync::Arc<Terrain>,
    start: &EpisodeStart,
    params: &SearchParams,
    seed: u64,
    deadline: Option<Duration>,
    oracle: &mut dyn FeasibilityOracle,
) -> Result<Searched, AgentError> {
    params.validate()?;
    let t0 = Instant::now();
    let tfm = model.build_tfm(method.gait())?;
    let root = Game::new(tfm.robot().clone(), terrain, model.game.clone(), *start)?;
    let radius = model.game.target_radius;
    let stride = std::f64::consts::SQRT_2 * model.game.bounds.body_xy;
    let left = |g: &Game| {
        let d = (g.state().stance.pose.position.xy() - start.target).norm();
        ((d - radius).max(0.0)) / stride
    };
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x7365_6172_6368);
    let mut nodes: Vec<Node> = Vec::new();
    let mut seen: HashSet<[i32; 3 * LEGS + 3]> = HashSet::new();
    let mut open = BinaryHeap::new();
    let mut order = 0u64;
    let h0 = left(&root);
    seen.insert(key(&root.state().stance));
    nodes.push(Node {
        game: root,
        parent: None,
        support: [true; LEGS],
        g: 0,
        h: h0,
        visits: 0,
    });
    open.push(Open {
        f: params.weight * h0,
        h: h0,
        order,
        node: 0,
    });
    let (n_agents, c) = (method.agents(), method.action_dim());
    let od = method.obs_dim(&model.game);
    let mut expansions = 0;
    let mut dropped = 0u64;
    let mut nearest = 0usize;
    let stop = loop {
        if expansions >= params.max_expansions {
            break Stop::Budget;
        }
        if deadline.is_some_and(|d| t0.elapsed() >= d) {
            break Stop::Deadline;
        }
        let Some(top) = open.pop() else {
            break Stop::Exhausted;
        };
        let at = top.node;
        expansions += 1;
        nodes[at].visits += 1;
        // The policy's steps from this state: its most likely, then draws.
        let mut flat = Vec::with_capacity(n_agents * od);
        method.observe(&nodes[at].game, &mut flat);
        let obs = Tensor::from_slice(&flat)
            .view([1, n_agents as i64, od as i64])
            .permute([1, 0, 2])
            .contiguous();
        let (mo, ma) = policy.act(&obs, Draw::Mean)?;
        let (mut options, mut actions) = game_major(&mo, &ma)?;
        if params.samples > 1 {
            let each = obs.repeat_interleave_self_int((params.samples - 1) as i64, 1, None);
            let (so, sa) = policy.act(&each, Draw::Sample(&mut rng))?;
            let (o, a) = game_major(&so, &sa)?;
            options.extend(o);
            actions.extend(a);
        }
        let mut proposals: Vec<Proposal> = Vec::with_capacity(params.samples);
        // What this expansion asks already: the end stance and the support pattern (one end
        // stance may be reached by a legal and an illegal pattern).
        let mut asked: HashSet<([i32; 3 * LEGS + 3], [bool; LEGS])> = HashSet::new();
        for row in 0..params.samples {
            let game = &nodes[at].game;
            let act = method.decode(
                game,
                &options[row * n_agents..(row + 1) * n_agents],
                &actions[row * n_agents * c..(row + 1) * n_agents * c],
            )?;
            let p = game.propose(&act)?;
            let k = key(&p.transition.to);
            let shown = params.prefilter && (p.phase_illegal || p.kinematic_violations() > 0);
            if shown || seen.contains(&k) || !asked.insert((k, p.transition.support)) {
                dropped += 1;
                continue;
            }
            proposals.push(p);
        }
        if !proposals.is_empty() {
            let transitions: Vec<_> = proposals.iter().map(|p| p.transition).collect();
            let verdicts = oracle.check_batch(method.gait(), &transitions)?;
            for (p, v) in proposals.iter().zip(verdicts) {
                let v = v.map_err(hexgait_core::GameError::from)?;
                if !v.feasible {
                    continue;
                }
                let mut child = nodes[at].game.clone();
                child.apply(p, &v);
                seen.insert(key(&child.state().stance));
                let (done, success) = child.finished();
                let h = left(&child);
                let g = nodes[at].g + 1;
                let id = nodes.len();
                nodes.push(Node {
                    game: child,
                    parent: Some(at),
                    support: p.transition.support,
                    g,
                    h,
                    visits: 0,
                });
                if h < nodes[nearest].h {
                    nearest = id;
                }
                if success {
                    nearest = id;
                    break;
                }
                if !done {
                    order += 1;
                    open.push(Open {
                        f: f64::from(g) + params.weight * h,
                        h,
                        order,
                        node: id,
                    });
                }
            }
            if nodes[nearest].game.finished().1 {
                break Stop::Reached;
            }
        }
        if nodes[at].visits < params.visits {
            order += 1;
            open.push(Open {
                f: top.f + 1.0,
                h: top.h,
                order,
                node: at,
            });
        }
    };
    // The path to the target, or to the node nearest it.
    let mut path = vec![nearest];
    while let Some(p) = nodes[*path.last().expect("never empty")].parent {
        path.push(p);
    }
    path.reverse();
    let plan = Plan {
        stances: path.iter().map(|&i| nodes[i].game.state().stance).collect(),
        phases: path[1..].iter().map(|&i| nodes[i].support).collect(),
    };
    let success = stop == Stop::Reached;
    Ok(Searched {
        record: EpisodeRecord {
            steps: if success {
                plan.steps()
            } else {
                model.game.max_steps as usize
            },
            distance_mm: start.distance() * 1000.0,
            total_reward: None,
            success,
        },
        plan,
        stop,
        expansions,
        dropped,
    })
}
