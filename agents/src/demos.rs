//! Demonstrations from A*: A*-Free plans turned into the policy's own hybrid actions (issue 42,
//! item 1, its first part: the demonstrations, written once; training from them is not built
//! yet).
//!
//! A* plans stances: each transition says which legs support, where the body goes and where each
//! swing foot lands. [`express`] finds the Hybrid-MASAC action (each leg's option and its eight
//! squashed values) that the game decodes into that same transition:
//! - a support leg (option 1) asks for the whole body step, `(dx, dy, dz, droll, dpitch)` over the
//!   action bounds (the game averages the support legs' asks, so each asking the whole step gives
//!   it); a body step or a tilt beyond the bounds cannot be asked for ([`Inexpressible::BodyStep`],
//!   [`Inexpressible::Tilt`]);
//! - a swing leg (option 0) aims at the pile top A* put its foot on, from its swing reference at
//!   the new pose (`game.swing_reference`), over the bounds: beyond them
//!   [`Inexpressible::SwingReach`] in x-y, [`Inexpressible::SwingHeight`] in z; and the game's foothold rule must pick that pile for that aim
//!   ([`Inexpressible::Foothold`]; the nearest pile to a pile top is itself, so with `nearest`
//!   this fails only on a tie, with `reachable` when the pile is outside the leg's workspace);
//! - the game then decodes and proposes the action, and the proposal must be A*'s transition to
//!   the millimetre and the milliradian ([`Inexpressible::Mismatch`] otherwise).
//!
//! [`demonstrate`] plays a plan through the game with those actions, each step checked by the
//! TFM as in training (a step the TFM refuses ends the demonstration: [`Inexpressible::Refused`]),
//! and records each step as the [`Experience`] the policy's own rollout would have made: its
//! observation, options, actions, rewards, the next observation and whether it ended at the
//! target. A plan is used up to its first step that cannot be expressed.

use serde::{Deserialize, Serialize};

use hexgait_core::astar::Plan;
use hexgait_core::game::{normalised_action, EpisodeStart, Game, Phase};
use hexgait_core::robot::LEGS;
use hexgait_core::tfm::{Stance, Tfm, Transition};

use crate::buffer::Experience;
use crate::error::AgentError;
use crate::spec::Method;

/// Why a plan's step is not one of the policy's actions.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Inexpressible {
    /// The body moves further in x, y or z than one step may ask.
    BodyStep,
    /// The body turns (roll, pitch) further than one step may ask.
    Tilt,
    /// A swing foot lands further from its swing reference, in x or y, than a swing may reach.
    SwingReach,
    /// A swing foot lands higher or lower than a swing may reach (`swing_z`).
    SwingHeight,
    /// Aiming at the pile, the game's foothold rule picks another.
    Foothold,
    /// The decoded action proposes another transition (a numerical or rule difference).
    Mismatch,
    /// The TFM refuses the step as the game proposes it (the game's pile normals, not A*'s).
    Refused,
    /// The plan's steps were all expressed but the game does not see its end at the target (or
    /// its step limit came first).
    Short,
}

impl Inexpressible {
    /// Every reason, in the order of the counts.
    pub const ALL: [Inexpressible; 8] = [
        Self::BodyStep,
        Self::Tilt,
        Self::SwingReach,
        Self::SwingHeight,
        Self::Foothold,
        Self::Mismatch,
        Self::Refused,
        Self::Short,
    ];
}

/// How many of a set of plans' steps became demonstrations, and why not the rest; two sets' counts
/// add field by field.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize, derive_more::Add)]
pub struct Expressed {
    /// Plans offered (successful A* plans).
    pub plans: u64,
    /// Plans expressed whole (every step an action, the last reaching the target).
    pub whole: u64,
    /// Steps of the plans offered.
    pub steps: u64,
    /// Steps expressed (each a demonstration).
    pub expressed: u64,
    /// The first step a plan could not express, by reason (the rest of that plan is not tried).
    pub body_step: u64,
    /// As `body_step`.
    pub tilt: u64,
    /// As `body_step`.
    pub swing_reach: u64,
    /// As `body_step`.
    #[serde(default)]
    pub swing_height: u64,
    /// As `body_step`.
    pub foothold: u64,
    /// As `body_step`.
    pub mismatch: u64,
    /// As `body_step`.
    pub refused: u64,
    /// As `body_step`.
    pub short: u64,
}

impl Expressed {
    /// Counts a plan that stopped at `why` (`None`: expressed whole).
    fn stop(&mut self, why: Option<Inexpressible>) {
        match why {
            None => self.whole += 1,
            Some(Inexpressible::BodyStep) => self.body_step += 1,
            Some(Inexpressible::Tilt) => self.tilt += 1,
            Some(Inexpressible::SwingReach) => self.swing_reach += 1,
            Some(Inexpressible::SwingHeight) => self.swing_height += 1,
            Some(Inexpressible::Foothold) => self.foothold += 1,
            Some(Inexpressible::Mismatch) => self.mismatch += 1,
            Some(Inexpressible::Refused) => self.refused += 1,
            Some(Inexpressible::Short) => self.short += 1,
        }
    }
}

/// Options and squashed values of the Hybrid-MASAC action the game decodes into `t` from the
/// game's current state (which must stand at `t.from`).
pub fn express(game: &Game, t: &Transition) -> Result<(Vec<i64>, Vec<f32>), Inexpressible> {
    use hexgait_core::game::BoundExceeded;
    let (body, aims) = normalised_action(game.params(), game.robot(), t).map_err(|b| match b {
        BoundExceeded::BodyStep => Inexpressible::BodyStep,
        BoundExceeded::Tilt => Inexpressible::Tilt,
        BoundExceeded::SwingReach => Inexpressible::SwingReach,
        BoundExceeded::SwingHeight => Inexpressible::SwingHeight,
    })?;
    let mut options = Vec::with_capacity(LEGS);
    let mut values = Vec::with_capacity(8 * LEGS);
    for i in 0..LEGS {
        if t.support[i] {
            options.push(1);
            values.extend([0.0; 3]);
            values.extend(body.iter().map(|&x| x as f32));
        } else {
            let aim = t.to.feet[i];
            let pile = game.foothold(i, &t.to.pose, &aim);
            if (game.terrain().top(pile) - aim).norm() > 1e-6 {
                return Err(Inexpressible::Foothold);
            }
            options.push(0);
            values.extend(aims[i].iter().map(|&x| x as f32));
            values.extend([0.0; 5]);
        }
    }
    Ok((options, values))
}

/// Whether two stances are the same to a millimetre and a milliradian.
fn same(a: &Stance, b: &Stance) -> bool {
    let (p, q) = (&a.pose, &b.pose);
    (p.position - q.position).norm() <= 1e-3
        && (p.roll - q.roll).abs() <= 1e-3
        && (p.pitch - q.pitch).abs() <= 1e-3
        && a.feet
            .iter()
            .zip(&b.feet)
            .all(|(f, g)| (f - g).norm() <= 1e-3)
}

/// Plays `plan` from `start` through `game` (reset to it) with the actions [`express`] finds,
/// each step checked by `tfm`; returns the demonstrations up to the first step that cannot be
/// expressed, and why it stopped (`None`: the whole plan, the last step at the target).
pub fn demonstrate(
    method: Method,
    game: &mut Game,
    tfm: &Tfm,
    start: &EpisodeStart,
    plan: &Plan,
    out: &mut Vec<Experience>,
) -> Result<Option<Inexpressible>, AgentError> {
    if method != Method::HybridMasac {
        return Err(AgentError::config(
            "method",
            format!("demonstrations are made for hybrid-masac, not {method}"),
        ));
    }
    game.reset_to(*start);
    for (k, support) in plan.phases.iter().enumerate() {
        let t = Transition {
            from: game.state().stance,
            to: plan.stances[k + 1],
            support: *support,
            normals: [nalgebra::Vector3::z(); LEGS],
        };
        let (options, actions) = match express(game, &t) {
            Ok(x) => x,
            Err(why) => return Ok(Some(why)),
        };
        let act = method.decode(game, &options, &actions)?;
        let p = game.propose(&act)?;
        let phases_match = (0..LEGS).all(|i| {
            (act.legs[i].phase == Phase::Support) == t.support[i]
                && p.transition.support[i] == t.support[i]
        });
        if !phases_match || !same(&p.transition.to, &t.to) {
            return Ok(Some(Inexpressible::Mismatch));
        }
        let verdict = tfm
            .check(&p.transition)
            .map_err(hexgait_core::GameError::from)?;
        if !verdict.feasible {
            return Ok(Some(Inexpressible::Refused));
        }
        let mut obs = Vec::new();
        method.observe(game, &mut obs);
        let outcome = game.apply(&p, &verdict);
        let mut next_obs = Vec::new();
        method.observe(game, &mut next_obs);
        out.push(Experience {
            obs,
            option: options,
            action: actions,
            reward: method.rewards(&outcome.rewards),
            next_obs,
            terminal: outcome.success,
        });
        if outcome.done {
            return Ok((!outcome.success).then_some(Inexpressible::Short));
        }
    }
    Ok(Some(Inexpressible::Short))
}

/// [`demonstrate`] for each plan, with the counts.
pub fn demonstrate_all<'a>(
    method: Method,
    game: &mut Game,
    tfm: &Tfm,
    plans: impl IntoIterator<Item = (&'a EpisodeStart, &'a Plan)>,
    out: &mut Vec<Experience>,
) -> Result<Expressed, AgentError> {
    let mut c = Expressed::default();
    for (start, plan) in plans {
        let before = out.len();
        let why = demonstrate(method, game, tfm, start, plan, out)?;
        c.plans += 1;
        c.steps += plan.steps() as u64;
        c.expressed += (out.len() - before) as u64;
        c.stop(why);
    }
    Ok(c)
}

/// The reasons of `c` as `(name, count)`, in [`Inexpressible::ALL`]'s order.
pub fn reasons(c: &Expressed) -> [(&'static str, u64); 8] {
    [
        ("body-step", c.body_step),
        ("tilt", c.tilt),
        ("swing-reach", c.swing_reach),
        ("swing-height", c.swing_height),
        ("foothold", c.foothold),
        ("mismatch", c.mismatch),
        ("refused", c.refused),
        ("short", c.short),
    ]
}

/// Format version of [`DemosMeta`].
pub const DEMOS_VERSION: u32 = 1;
/// The metadata file of a demonstrations folder.
pub const DEMOS_META: &str = "demos.json";
/// The tensors of a demonstrations folder.
pub const DEMOS_TENSORS: &str = "demos.ot";

/// What a demonstrations folder holds, and how it was made.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DemosMeta {
    /// [`DEMOS_VERSION`].
    pub version: u32,
    /// The method whose actions they are.
    pub method: Method,
    /// The model they were played in (its game: observation, foothold rule, bounds).
    pub model: hexgait_core::ModelConfig,
    /// The fields.
    pub family: hexgait_core::terrain::FieldFamily,
    /// Pairs planned on each field, and their seed.
    pub pairs: usize,
    /// As `pairs`.
    pub pair_seed: u64,
    /// A*-Free's grid.
    pub grid: usize,
    /// Pairs A*-Free reached.
    pub reached: u64,
    /// How many plan steps became actions, and why not the rest.
    pub expressed: Expressed,
    /// Experiences in the tensors file.
    pub experiences: usize,
    /// The commit the command ran at (`None` outside a checkout).
    pub commit: Option<String>,
    /// The command line.
    pub command: String,
}

/// Writes `meta` and `demos` into `dir` (each file through a temporary file and a rename).
pub fn save_demos(
    dir: &std::path::Path,
    meta: &DemosMeta,
    demos: &[Experience],
) -> Result<(), AgentError> {
    use tch::Tensor;
    std::fs::create_dir_all(dir).map_err(|e| AgentError::io(dir, e))?;
    let n = demos.len() as i64;
    let cat_f = |f: &dyn Fn(&Experience) -> &[f32]| {
        let flat: Vec<f32> = demos.iter().flat_map(|e| f(e).iter().copied()).collect();
        let per = demos.first().map_or(0, |e| f(e).len()) as i64;
        Tensor::from_slice(&flat).view([n, per])
    };
    let flat_o: Vec<i64> = demos
        .iter()
        .flat_map(|e| e.option.iter().copied())
        .collect();
    let per_o = demos.first().map_or(0, |e| e.option.len()) as i64;
    let terminal: Vec<u8> = demos.iter().map(|e| u8::from(e.terminal)).collect();
    let tensors = [
        ("obs", cat_f(&|e| &e.obs)),
        ("option", Tensor::from_slice(&flat_o).view([n, per_o])),
        ("action", cat_f(&|e| &e.action)),
        ("reward", cat_f(&|e| &e.reward)),
        ("next_obs", cat_f(&|e| &e.next_obs)),
        ("terminal", Tensor::from_slice(&terminal)),
    ];
    let mut bytes = Vec::new();
    Tensor::save_multi_to_stream(&tensors, &mut bytes)?;
    crate::durable::write_atomic(&dir.join(DEMOS_TENSORS), &bytes)?;
    let json = serde_json::to_vec_pretty(meta)
        .map_err(|e| AgentError::config("demos", format!("encoding the metadata: {e}")))?;
    Ok(crate::durable::write_atomic(&dir.join(DEMOS_META), &json)?)
}

/// The metadata of the demonstrations in `dir`.
pub fn read_demos_meta(dir: &std::path::Path) -> Result<DemosMeta, AgentError> {
    let path = dir.join(DEMOS_META);
    let text = std::fs::read_to_string(&path).map_err(|e| AgentError::io(&path, e))?;
    let m: DemosMeta = serde_json::from_str(&text)
        .map_err(|e| AgentError::config("demos", format!("{}: {e}", path.display())))?;
    if m.version != DEMOS_VERSION {
        return Err(AgentError::config(
            "demos",
            format!(
                "{}: version {} (this build reads {DEMOS_VERSION})",
                path.display(),
                m.version
            ),
        ));
    }
    Ok(m)
}

/// The demonstrations in `dir` and their metadata; a tensors file that does not match the
/// metadata (count, shapes) is an error naming what differs.
pub fn load_demos(dir: &std::path::Path) -> Result<(DemosMeta, Vec<Experience>), AgentError> {
    let meta = read_demos_meta(dir)?;
    let path = dir.join(DEMOS_TENSORS);
    let bytes = std::fs::read(&path).map_err(|e| AgentError::io(&path, e))?;
    let named = tch::Tensor::load_multi_from_stream(std::io::Cursor::new(bytes))?;
    let bad = |why: String| AgentError::config("demos", format!("{}: {why}", path.display()));
    let get = |name: &str| {
        named
            .iter()
            .find(|(n, _)| n == name)
            .map(|(_, t)| t.shallow_clone())
            .ok_or_else(|| bad(format!("no tensor {name:?}")))
    };
    let n = meta.experiences as i64;
    let shape = meta.method.net_shape(&meta.model.game);
    let (agents, obs, c) = (shape.agents, shape.obs, meta.method.action_dim() as i64);
    let want = [
        ("obs", vec![n, agents * obs]),
        ("option", vec![n, agents]),
        ("action", vec![n, agents * c]),
        ("reward", vec![n, agents]),
        ("next_obs", vec![n, agents * obs]),
        ("terminal", vec![n]),
    ];
    for (name, dims) in &want {
        let got = get(name)?.size();
        if &got != dims {
            return Err(bad(format!(
                "{name} has shape {got:?}, the metadata says {dims:?}"
            )));
        }
    }
    let rows_f = |name: &str| -> Result<Vec<Vec<f32>>, AgentError> {
        let t = get(name)?;
        let per = t.size()[1] as usize;
        let flat = Vec::<f32>::try_from(t.contiguous().view([-1]))?;
        Ok(flat.chunks(per.max(1)).map(<[f32]>::to_vec).collect())
    };
    let (o, a, r, no) = (
        rows_f("obs")?,
        rows_f("action")?,
        rows_f("reward")?,
        rows_f("next_obs")?,
    );
    let opt = Vec::<i64>::try_from(get("option")?.contiguous().view([-1]))?;
    let term = Vec::<u8>::try_from(get("terminal")?)?;
    if let Some(v) = o
        .iter()
        .chain(&a)
        .chain(&r)
        .chain(&no)
        .flatten()
        .find(|v| !v.is_finite())
    {
        return Err(bad(format!("a value is not finite ({v})")));
    }
    let options = meta.method.option_dims().len() as i64;
    if let Some(x) = opt.iter().find(|&&x| !(0..options).contains(&x)) {
        return Err(bad(format!("option {x} is out of range")));
    }
    let demos = (0..n as usize)
        .map(|k| Experience {
            obs: o[k].clone(),
            option: opt[k * agents as usize..(k + 1) * agents as usize].to_vec(),
            action: a[k].clone(),
            reward: r[k].clone(),
            next_obs: no[k].clone(),
            terminal: term[k] != 0,
        })
        .collect();
    Ok((meta, demos))
}
