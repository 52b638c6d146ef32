//! Evaluation on fixed pairs while a run trains, and the best checkpoint.
//!
//! Every `train.eval_every_updates` updates (default 2000; 0: never) the policy (its own weights
//! or their Polyak average, `train.eval_weights`) plays `train.eval_pairs` start/target pairs
//! (appendix D's rules, drawn once from `train.eval_seed`) with the same [`evaluate`] as
//! `hexgait eval`, stochastic as there. Each evaluation appends an
//! [`EvalRecord`] to `DIR/evals.jsonl`, writes the first pair's plan to `DIR/plan.json` (a
//! [`PlanView`], the live view's top view) and, when it is the best so far (higher ASR, then higher
//! AER), saves the run's checkpoint into `DIR/best/` beside the newest one in `DIR`.
//!
//! The schedule counts updates, not seconds, so a seeded run evaluates at the same points every
//! time; the evaluation draws from its own generators and never touches the training's. The
//! seconds it takes count as training seconds (the budget is wall-clock).

use std::path::{Path, PathBuf};
use std::sync::Arc;

use serde::{Deserialize, Serialize};

use hexgait_core::game::EpisodeStart;
use hexgait_core::metrics::{evaluation_pairs, Summary};
use hexgait_core::robot::Robot;
use hexgait_core::terrain::Terrain;

use crate::checkpoint::{read_checkpoint_meta, save_checkpoint, CheckpointMeta, CurvePoint};
use crate::durable::write_atomic;
use crate::error::AgentError;
use crate::rollout::{evaluate, EvalPolicy, EvalWeights, Evaluated, ThreadedTfm};
use crate::sac::Learner;

/// One line per periodic evaluation.
pub const EVALS_FILE: &str = "evals.jsonl";
/// The newest periodic evaluation's first plan.
pub const PLAN_FILE: &str = "plan.json";
/// The folder of the best checkpoint so far.
pub const BEST_DIR: &str = "best";

/// One periodic evaluation (a line of `evals.jsonl`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EvalRecord {
    /// Training seconds when it ran.
    pub secs: f64,
    /// Updates behind the policy evaluated.
    pub updates: u64,
    /// Training episodes so far.
    pub episodes: u64,
    /// Pairs played.
    pub pairs: usize,
    /// Success rate, in `[0, 1]`.
    pub asr: f64,
    /// Average episode reward per step (0 when no pair has one).
    pub aer: f64,
    /// Average steps per millimetre (a failed pair counts its step budget).
    pub aes: f64,
    /// Whether it is the best so far (its checkpoint is in `best/`).
    pub best: bool,
    /// The weights played (`train.eval_weights`; lines from before it was recorded played the
    /// policy's own).
    #[serde(default)]
    pub weights: EvalWeights,
}

/// A plan drawn from above (Fig. 4b): the field, the target, and every stance's centre of mass,
/// feet and body outline, all in the field's frame [m].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlanView {
    /// Updates behind the policy that walked it.
    pub updates: u64,
    /// Training seconds when it was walked.
    pub secs: f64,
    /// Side of the square field [m].
    pub field_size: f64,
    /// Pile tops `[x, y, z]`.
    pub piles: Vec<[f64; 3]>,
    /// Target centre `[x, y]`.
    pub target: [f64; 2],
    /// Target radius (appendix D: 0.15 m).
    pub target_radius: f64,
    /// Whether the pair reached its target.
    pub success: bool,
    /// The start stance, then one per feasible step.
    pub stances: Vec<StanceView>,
}

/// One stance of a [`PlanView`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StanceView {
    /// Body centre `[x, y]`.
    pub com: [f64; 2],
    /// Feet `[x, y]` in ring order.
    pub feet: Vec<[f64; 2]>,
    /// The hips in ring order, the first repeated: the body's outline.
    pub outline: Vec<[f64; 2]>,
    /// The support pattern of the step that leaves this stance (none after the last).
    pub support: Option<Vec<bool>>,
}

impl PlanView {
    /// The view of one evaluated pair.
    pub fn of(e: &Evaluated, robot: &Robot, terrain: &Terrain, target_radius: f64) -> Self {
        let stances = e
            .plan
            .stances
            .iter()
            .enumerate()
            .map(|(k, st)| StanceView {
                com: [st.pose.position.x, st.pose.position.y],
                feet: st.feet.iter().map(|f| [f.x, f.y]).collect(),
                outline: robot.outline(&st.pose).iter().map(|p| [p.x, p.y]).collect(),
                support: e.plan.phases.get(k).map(|p| p.to_vec()),
            })
            .collect();
        Self {
            updates: 0,
            secs: 0.0,
            field_size: terrain.size(),
            piles: terrain
                .piles()
                .iter()
                .map(|p| [p.top.x, p.top.y, p.top.z])
                .collect(),
            target: [e.start.target.x, e.start.target.y],
            target_radius,
            success: e.record.success,
            stances,
        }
    }
}

/// The evaluations of one run.
#[derive(Debug)]
pub struct PeriodicEval {
    every: u64,
    robot: Robot,
    starts: Vec<EpisodeStart>,
    seed: u64,
    oracle: ThreadedTfm,
    next_at: u64,
    best: Option<(f64, f64)>,
    out: PathBuf,
}

fn io_err(path: &Path) -> impl Fn(std::io::Error) -> AgentError + '_ {
    move |e| AgentError::io(path, e)
}

impl PeriodicEval {
    /// The evaluations of the run in `out` (none when `eval_every_updates` is 0). A resumed run
    /// keeps the lines of `evals.jsonl` up to its checkpoint's updates and their best.
    pub fn open(
        meta: &CheckpointMeta,
        terrain: &Terrain,
        out: &Path,
    ) -> Result<Option<Self>, AgentError> {
        let t = &meta.agent.train;
        if t.eval_every_updates == 0 || t.eval_pairs == 0 {
            return Ok(None);
        }
        // The pairs as `hexgait eval` draws them (with the free gait's model, for every method).
        let free = meta.model.build_tfm(hexgait_core::tfm::GaitMode::Free)?;
        let starts = evaluation_pairs(&free, terrain, &meta.model.game, t.eval_pairs, t.eval_seed)?;
        let tfm = meta.model.build_tfm(meta.method.gait())?;
        let updates = meta.counters.updates;
        let path = out.join(EVALS_FILE);
        let kept: Vec<EvalRecord> = match std::fs::read_to_string(&path) {
            Ok(text) => text
                .lines()
                .filter_map(|l| serde_json::from_str::<EvalRecord>(l).ok())
                .filter(|r| r.updates <= updates)
                .collect(),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Vec::new(),
            Err(e) => return Err(AgentError::io(&path, e)),
        };
        let mut text = String::new();
        for r in &kept {
            text.push_str(
                &serde_json::to_string(r).map_err(|e| AgentError::Checkpoint(e.to_string()))?,
            );
            text.push('\n');
        }
        write_atomic(&path, text.as_bytes())?;
        let newest_best = kept.iter().rev().find(|r| r.best);
        let best = newest_best.map(|r| (r.asr, r.aer));
        // `best/` must be the checkpoint of the newest best line kept: one written after the
        // checkpoint by a run that then died (or left by another run) goes.
        let best_dir = out.join(BEST_DIR);
        if best_dir.exists() {
            let matches = read_checkpoint_meta(&best_dir)
                .is_ok_and(|b| newest_best.is_some_and(|r| r.updates == b.counters.updates));
            if !matches {
                std::fs::remove_dir_all(&best_dir).map_err(io_err(&best_dir))?;
            }
        }
        if kept.is_empty() {
            let plan = out.join(PLAN_FILE);
            if plan.exists() {
                std::fs::remove_file(&plan).map_err(io_err(&plan))?;
            }
        }
        let every = t.eval_every_updates;
        Ok(Some(Self {
            every,
            robot: tfm.robot().clone(),
            starts,
            seed: t.eval_seed,
            // One solver thread: the evaluation runs beside the training's own threads.
            oracle: ThreadedTfm::new(tfm, 1),
            next_at: (updates / every + 1) * every,
            best,
            out: out.to_path_buf(),
        }))
    }

    /// Whether an evaluation is due at `updates`.
    pub fn due(&self, updates: u64) -> bool {
        updates >= self.next_at
    }

    /// Evaluates the weights of `learner` that `meta`'s `train.eval_weights` names, writes the
    /// record and the plan, and saves the best checkpoint (of `learner`, described by `meta`)
    /// when it is one. Returns the record.
    pub fn run(
        &mut self,
        learner: &Learner,
        meta: &CheckpointMeta,
        terrain: &Arc<Terrain>,
        curve: &[CurvePoint],
    ) -> Result<EvalRecord, AgentError> {
        let c = meta.counters;
        self.next_at = (c.updates / self.every + 1) * self.every;
        let weights = meta.agent.train.eval_weights;
        let done = evaluate(
            learner.policy_of(weights),
            meta.method,
            &meta.model,
            terrain.clone(),
            &self.starts,
            EvalPolicy::Stochastic,
            1,
            self.seed,
            &mut self.oracle,
        )?;
        let records: Vec<_> = done.iter().map(|e| e.record).collect();
        let s = Summary::of(&records);
        let aer = s.aer.unwrap_or(0.0);
        let best = self.best.is_none_or(|(asr, a)| (s.asr, aer) > (asr, a));
        let rec = EvalRecord {
            secs: c.train_secs,
            updates: c.updates,
            episodes: c.episodes,
            pairs: records.len(),
            asr: s.asr,
            aer,
            aes: s.aes,
            best,
            weights,
        };
        if best {
            self.best = Some((s.asr, aer));
            save_best(&self.out, meta, learner, curve)?;
        }
        if let Some(first) = done.first() {
            let mut view = PlanView::of(first, &self.robot, terrain, meta.model.game.target_radius);
            view.updates = c.updates;
            view.secs = c.train_secs;
            let json =
                serde_json::to_vec(&view).map_err(|e| AgentError::Checkpoint(e.to_string()))?;
            write_atomic(&self.out.join(PLAN_FILE), &json)?;
        }
        let path = self.out.join(EVALS_FILE);
        let line =
            serde_json::to_string(&rec).map_err(|e| AgentError::Checkpoint(e.to_string()))?;
        use std::io::Write;
        let mut f = std::fs::OpenOptions::new()
            .append(true)
            .create(true)
            .open(&path)
            .map_err(io_err(&path))?;
        writeln!(f, "{line}").map_err(io_err(&path))?;
        Ok(rec)
    }
}

/// Saves the checkpoint of `learner` into `dir/best/`, replacing the one there.
fn save_best(
    dir: &Path,
    meta: &CheckpointMeta,
    learner: &Learner,
    curve: &[CurvePoint],
) -> Result<(), AgentError> {
    let best = dir.join(BEST_DIR);
    std::fs::create_dir_all(&best).map_err(io_err(&best))?;
    let mut m = meta.clone();
    // The weights file to replace is the one `best/` holds, not the newest checkpoint's.
    m.weights = read_checkpoint_meta(&best)
        .map(|b| b.weights)
        .unwrap_or_default();
    save_checkpoint(&best, &mut m, learner, curve)
}
