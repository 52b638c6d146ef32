//! The learned methods (section 4.2, appendix D) and how each one sees and drives the same game.
//!
//! | method | agents | observation | options `K` | continuous per option | TFM |
//! |---|---|---|---|---|---|
//! | Hybrid-MASAC | 6 legs | `o_i` (29) | 2 (swing, support) | swing `Delta r_F` (3), support `<Delta r_B, Delta theta_B>` (5) | free |
//! | MASAC | 6 legs | `o_i` (29) | 1 | 10: phase scores (2), swing (3), body (3), tilt (2) | free |
//! | SAC-Free | 1 | state (59) | 1 | 35 (appendix D) | free |
//! | SAC-Tripod | 1 | state (59) | 1 | 14 (appendix D) | tripod |
//! | HFG-DRL | 1 | state (59) | 1 | 5: body `(x, y, z, roll, pitch)`, gait and footholds by rules | free |
//!
//! **Observation scaling** (our choice; the paper gives raw eq. 12): an invertible affine map of
//! `o_i`, so the information is the paper's: body x-y relative to the field centre over half the
//! field, body height `(z - 0.2 m) / 0.1 m`, roll and pitch over 0.2 rad, feet relative to the body
//! over 0.2 m, phases as -1 (swing) / +1 (support), `p^r_i` over 0.5 m. The single-agent state is
//! body (5), feet (18), the six phase histories (18) and the six `p^r_i` (18).
//!
//! **HFG-DRL's lower layer** (our reading of [24]: "selecting gait types based on some rules"): the
//! learned upper layer moves the body; the legs whose feet have the least workspace margin at the
//! new pose swing first, each to the pile (of the eight nearest its nominal position two full
//! steps ahead, within one swing, inside the workspace now) deepest inside the workspace two steps
//! ahead. Gaits are tried in the order: tripod (the one
//! that did not swing last, then the other), quadruped (a leg and the one opposite, the three
//! legs of least margin first), wave (one leg, least margin first); the first with a legal phase
//! pattern and every foot inside its polyhedron is taken. When none is, the body step is shortened
//! (1, 1/2, 1/4, 0) and the gaits tried again; else the first tripod.

use serde::{Deserialize, Serialize};

use hexgait_core::game::{ActionLayout, Game, GameParams, HybridAction, LegAction, Phase, OBS_DIM};
use hexgait_core::robot::{LegId, LEGS};
use hexgait_core::tfm::{GaitMode, TRIPODS};

use crate::error::AgentError;
use crate::nets::NetShape;

/// A learned method.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Method {
    /// Hybrid-MASAC (ours, section 3.2).
    HybridMasac,
    /// MASAC [30]: six agents, continuous actions only.
    Masac,
    /// SAC-Free [26]: one agent, free gait.
    SacFree,
    /// SAC-Tripod [23]: one agent, tripod gait.
    SacTripod,
    /// HFG-DRL [24]: learned body path, rule-based gait and footholds.
    HfgDrl,
}

/// Single-agent state length.
pub const STATE_DIM: usize = 5 + 3 * LEGS + 3 * LEGS + 3 * LEGS;

impl Method {
    /// Every method, in the order of Table 2.
    pub const ALL: [Method; 5] = [
        Method::Masac,
        Method::SacFree,
        Method::SacTripod,
        Method::HfgDrl,
        Method::HybridMasac,
    ];

    /// The name used on the command line and in files.
    pub fn name(self) -> &'static str {
        match self {
            Self::HybridMasac => "hybrid-masac",
            Self::Masac => "masac",
            Self::SacFree => "sac-free",
            Self::SacTripod => "sac-tripod",
            Self::HfgDrl => "hfg-drl",
        }
    }

    /// The name in the paper's tables.
    pub fn label(self) -> &'static str {
        match self {
            Self::HybridMasac => "Hybrid-MASAC (ours)",
            Self::Masac => "MASAC",
            Self::SacFree => "SAC-Free",
            Self::SacTripod => "SAC-Tripod",
            Self::HfgDrl => "HFG-DRL",
        }
    }

    /// Parses [`Method::name`].
    pub fn parse(s: &str) -> Result<Self, AgentError> {
        Self::ALL
            .into_iter()
            .find(|m| m.name() == s)
            .ok_or_else(|| {
                AgentError::config(
                    "method",
                    format!("unknown method {s:?}: hybrid-masac, masac, sac-free, sac-tripod or hfg-drl"),
                )
            })
    }

    /// The feasibility model the method is trained and evaluated with.
    pub fn gait(self) -> GaitMode {
        match self {
            Self::SacTripod => GaitMode::Tripod,
            _ => GaitMode::Free,
        }
    }

    /// Agents.
    pub fn agents(self) -> usize {
        match self {
            Self::HybridMasac | Self::Masac => LEGS,
            _ => 1,
        }
    }

    /// Observation length per agent under the game's observation mode: eq. 12 (or the single
    /// agent's state), then the local piles of `observation: local` (each leg's for a leg agent,
    /// all six legs' for a single agent).
    pub fn obs_dim(self, game: &GameParams) -> usize {
        let local = game.local_obs_len();
        match self {
            Self::HybridMasac | Self::Masac => OBS_DIM + local,
            _ => STATE_DIM + LEGS * local,
        }
    }

    /// Continuous length of each option.
    pub fn option_dims(self) -> Vec<i64> {
        match self {
            Self::HybridMasac => vec![3, 5],
            Self::Masac => vec![10],
            Self::SacFree => vec![ActionLayout::SacFree.len() as i64],
            Self::SacTripod => vec![ActionLayout::SacTripod.len() as i64],
            Self::HfgDrl => vec![5],
        }
    }

    /// Continuous length per agent (all options).
    pub fn action_dim(self) -> usize {
        self.option_dims().iter().sum::<i64>() as usize
    }

    /// Network shape under the game's observation mode (widths are filled in from the
    /// learner's config).
    pub fn net_shape(self, game: &GameParams) -> NetShape {
        NetShape {
            agents: self.agents() as i64,
            obs: self.obs_dim(game) as i64,
            option_dims: self.option_dims(),
            hidden: 0,
            features: 0,
            attention: 0,
        }
    }

    /// Writes the scaled observations of every agent (agent-major) to `out`.
    pub fn observe(self, game: &Game, out: &mut Vec<f32>) {
        let size = game.terrain().size();
        let obs = game.observations();
        let scaled: [[f32; OBS_DIM]; LEGS] = std::array::from_fn(|i| scale(&obs[i], size));
        let local = (game.params().local_obs_len() > 0).then(|| game.local_piles());
        let push_local = |out: &mut Vec<f32>, i: usize| {
            if let Some(near) = &local {
                out.extend(
                    near[i]
                        .iter()
                        .flat_map(|d| d.iter().map(|v| (v / LOCAL_SCALE) as f32)),
                );
            }
        };
        match self {
            Self::HybridMasac | Self::Masac => {
                for (i, o) in scaled.iter().enumerate() {
                    out.extend_from_slice(o);
                    push_local(out, i);
                }
            }
            _ => {
                out.extend_from_slice(&scaled[0][..23]);
                for o in &scaled {
                    out.extend_from_slice(&o[23..26]);
                }
                for o in &scaled {
                    out.extend_from_slice(&o[26..29]);
                }
                for i in 0..LEGS {
                    push_local(out, i);
                }
            }
        }
    }

    /// Per-agent rewards from the legs' `r_i`: the legs' own for multi-agent methods, their mean
    /// for one agent.
    pub fn rewards(self, legs: &[f64; LEGS]) -> Vec<f32> {
        if self.agents() == LEGS {
            legs.iter().map(|&r| r as f32).collect()
        } else {
            vec![(legs.iter().sum::<f64>() / LEGS as f64) as f32]
        }
    }

    /// Turns network outputs (each agent's option and its continuous vector in `[-1, 1]`) into the
    /// game's action.
    pub fn decode(
        self,
        game: &Game,
        option: &[i64],
        action: &[f32],
    ) -> Result<HybridAction, AgentError> {
        let b = &game.params().bounds;
        let v: Vec<f64> = action.iter().map(|&x| f64::from(x)).collect();
        let act = match self {
            Self::HybridMasac => {
                // The game's one decoder of hybrid actions: per leg `[a_d, cs (3), cc (5)]`.
                if option.len() != LEGS || v.len() != 8 * LEGS {
                    return Err(AgentError::Batch(format!(
                        "hybrid-masac acts with {LEGS} options and {} values, got {} and {}",
                        8 * LEGS,
                        option.len(),
                        v.len()
                    )));
                }
                let flat: Vec<f64> = (0..LEGS)
                    .flat_map(|i| {
                        std::iter::once(if option[i] == 1 { 1.0 } else { 0.0 })
                            .chain(v[8 * i..8 * i + 8].iter().copied())
                    })
                    .collect();
                ActionLayout::Hybrid.decode(&flat, 0, b)?
            }
            Self::Masac => ActionLayout::Masac.decode(&v, 0, b)?,
            Self::SacFree => ActionLayout::SacFree.decode(&v, 0, b)?,
            Self::SacTripod => ActionLayout::SacTripod.decode(&v, game.next_swing_tripod(), b)?,
            Self::HfgDrl => hfg_lower_layer(game, [v[0], v[1], v[2], v[3], v[4]]),
        };
        Ok(act)
    }
}

impl std::fmt::Display for Method {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// Local pile offsets are divided by this [m] (a swing reaches about this far).
const LOCAL_SCALE: f64 = 0.1;

fn scale(o: &[f64; OBS_DIM], size: f64) -> [f32; OBS_DIM] {
    let c = size / 2.0;
    let mut s = [0f32; OBS_DIM];
    s[0] = ((o[0] - c) / c) as f32;
    s[1] = ((o[1] - c) / c) as f32;
    s[2] = ((o[2] - 0.2) / 0.1) as f32;
    s[3] = (o[3] / 0.2) as f32;
    s[4] = (o[4] / 0.2) as f32;
    for j in 0..LEGS {
        for k in 0..3 {
            s[5 + 3 * j + k] = ((o[5 + 3 * j + k] - o[k]) / 0.2) as f32;
        }
    }
    for k in 23..26 {
        s[k] = (2.0 * o[k] - 1.0) as f32;
    }
    for k in 26..29 {
        s[k] = (o[k] / 0.5) as f32;
    }
    s
}

/// HFG-DRL's rule-based lower layer (see the module docs). `body`: normalised
/// `(x, y, z, roll, pitch)`.
pub fn hfg_lower_layer(game: &Game, body: [f64; 5]) -> HybridAction {
    let b = &game.params().bounds;
    let robot = game.robot();
    let terrain = game.terrain();
    let cur = game.state().stance;
    let mut fallback = None;
    // Swing feet aim at their nominal places under the full step, even when the body moves less.
    let full = LegAction::from_normalized(Phase::Support, [0.0; 3], body, b);
    let mut aim = cur.pose;
    aim.position += full.body * 2.0;
    aim.roll += full.tilt[0];
    aim.pitch += full.tilt[1];
    // Full body step first, then shorter ones: a step the legs cannot follow is shortened.
    for scale in [1.0, 0.5, 0.25, 0.0] {
        let scaled = body.map(|v| v * scale);
        let support_action = LegAction::from_normalized(Phase::Support, [0.0; 3], scaled, b);
        let mut pose = cur.pose;
        pose.position += support_action.body;
        pose.roll += support_action.tilt[0];
        pose.pitch += support_action.tilt[1];
        let margins: [f64; LEGS] =
            std::array::from_fn(|i| robot.foot_margin(LegId(i as u8), &pose, &cur.feet[i]));
        let mut order: Vec<usize> = (0..LEGS).collect();
        order.sort_by(|&a, &c| margins[a].total_cmp(&margins[c]));
        let next = game.next_swing_tripod();
        let mut candidates: Vec<[bool; LEGS]> = vec![TRIPODS[1 - next], TRIPODS[next]]
            .into_iter()
            .map(|support| support.map(|x| !x))
            .collect();
        for &leg in order.iter().take(3) {
            let mut quad = [false; LEGS];
            quad[leg] = true;
            quad[(leg + 3) % LEGS] = true;
            candidates.push(quad);
        }
        for &leg in &order {
            let mut wave = [false; LEGS];
            wave[leg] = true;
            candidates.push(wave);
        }
        // Foothold: of the piles nearest the nominal foot at the new pose and within one swing,
        // the one deepest inside the workspace.
        let foothold = |i: usize| {
            let leg = LegId(i as u8);
            let nominal = aim.to_world(&robot.nominal_foot(leg));
            terrain
                .nearest_n(&nominal, 8)
                .into_iter()
                .map(|(p, _)| terrain.top(p))
                .filter(|top| {
                    let d = top - game.swing_base(i, &pose);
                    d.x.abs() <= b.swing_xy && d.y.abs() <= b.swing_xy && d.z.abs() <= b.swing_z
                })
                .filter(|top| robot.foot_margin(leg, &pose, top) > 0.0)
                .max_by(|p, q| {
                    robot
                        .foot_margin(leg, &aim, p)
                        .total_cmp(&robot.foot_margin(leg, &aim, q))
                })
                .unwrap_or(cur.feet[i])
        };
        let build = |swing: &[bool; LEGS]| HybridAction {
            legs: std::array::from_fn(|i| {
                if swing[i] {
                    let mut a = support_action;
                    a.phase = Phase::Swing;
                    a.swing = foothold(i) - game.swing_base(i, &pose);
                    a
                } else {
                    support_action
                }
            }),
        };
        for swing in &candidates {
            let act = build(swing);
            if let Ok(p) = game.propose(&act) {
                if !p.phase_illegal && p.kinematic_violations() == 0 {
                    return act;
                }
            }
        }
        fallback.get_or_insert_with(|| build(&candidates[0]));
    }
    fallback.unwrap_or(HybridAction {
        legs: [LegAction::stay(); LEGS],
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn methods_parse_their_names() {
        for m in Method::ALL {
            assert_eq!(Method::parse(m.name()).unwrap(), m);
        }
        assert!(Method::parse("ppo").is_err());
    }

    #[test]
    fn shapes_follow_appendix_d() {
        assert_eq!(Method::HybridMasac.action_dim(), 8);
        assert_eq!(Method::Masac.action_dim(), 10);
        assert_eq!(Method::SacFree.action_dim(), 35);
        assert_eq!(Method::SacTripod.action_dim(), 14);
        assert_eq!(STATE_DIM, 59);
    }
}
