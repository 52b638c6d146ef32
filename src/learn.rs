//! `hexgait train` and `hexgait eval`: the learned methods on one machine.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use indicatif::{ProgressBar, ProgressStyle};
use serde::{Deserialize, Serialize};

use hexgait_agents::checkpoint::{
    load_checkpoint, read_checkpoint_meta, CheckpointMeta, CHECKPOINT_FILE,
};
use hexgait_agents::config::AgentConfig;
use hexgait_agents::rollout::{evaluate, EvalPolicy, EvalWeights, Evaluated, ThreadedTfm};
use hexgait_agents::train::{Budget, Progress, Trainer};
use hexgait_agents::Method;
use hexgait_core::astar::Plan;
use hexgait_core::metrics::{evaluation_pairs, EpisodeRecord, Summary};
use hexgait_core::terrain::{EnvKind, Terrain};
use hexgait_core::tfm::{GaitMode, TRIPODS};
use hexgait_core::ModelConfig;

use hexgait_agents::durable::write_atomic;
use hexgait_cli::{field, FieldSpec};

/// Name of the evaluation file `hexgait train` writes into its folder.
pub const EVAL_FILE: &str = "eval.json";

/// Share of steps by gait type (Fig. 7), from the number of swinging legs.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct GaitStats {
    /// Three legs swing, alternating (a tripod).
    pub tripod: f64,
    /// Two legs swing.
    pub quadruped: f64,
    /// One leg swings.
    pub wave: f64,
    /// Anything else (no leg or three non-alternating legs).
    pub other: f64,
    /// Steps counted.
    pub steps: usize,
}

impl GaitStats {
    /// Counts the feasible steps of `plans`.
    pub fn of<'a>(plans: impl IntoIterator<Item = &'a Plan>) -> Self {
        let mut c = [0usize; 4];
        for p in plans {
            for s in &p.phases {
                let swing = s.iter().filter(|x| !**x).count();
                let k = match swing {
                    3 if TRIPODS.contains(s) => 0,
                    2 => 1,
                    1 => 2,
                    _ => 3,
                };
                c[k] += 1;
            }
        }
        let n: usize = c.iter().sum();
        let f = |k: usize| c[k] as f64 / n.max(1) as f64;
        Self {
            tripod: f(0),
            quadruped: f(1),
            wave: f(2),
            other: f(3),
            steps: n,
        }
    }
}

/// What `hexgait eval` prints with `--json` and `hexgait train` writes to `eval.json`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct EvalReport {
    /// Method name.
    pub method: String,
    /// Checkpoint folder.
    pub checkpoint: String,
    /// Field evaluated on.
    pub env: String,
    /// Piles.
    pub piles: usize,
    /// Field seed.
    pub seed: Option<u64>,
    /// Whether the field is the one the policy was trained on.
    pub same_field: bool,
    /// Pair seed.
    pub pair_seed: u64,
    /// The policy played (files from before it was recorded were deterministic).
    #[serde(default = "deterministic")]
    pub policy: EvalPolicy,
    /// The weights played: the policy's own, or their Polyak average (files from before it was
    /// recorded played the policy's own).
    #[serde(default)]
    pub weights: EvalWeights,
    /// Candidate steps drawn per step, the first feasible played (`hexgait eval --candidates`;
    /// 1, the paper's game, in files from before it was recorded).
    #[serde(default = "one")]
    pub candidates: usize,
    /// AER, AES, ASR.
    #[serde(flatten)]
    pub summary: Summary,
    /// Gait types of the successful and failed plans together.
    pub gaits: GaitStats,
    /// Training episodes behind the policy.
    pub trained_episodes: u64,
    /// Training seconds behind the policy.
    pub trained_secs: f64,
    /// Mean wall time of one policy step for all pairs at once [ms].
    pub step_ms: f64,
    /// Every pair: start, record, plan.
    pub pairs: Vec<Evaluated>,
}

fn deterministic() -> EvalPolicy {
    EvalPolicy::Deterministic
}

fn one() -> usize {
    1
}

/// Evaluates the checkpoint in `dir` on `pairs` pairs of `terrain` (its own field when `None`),
/// playing `policy` (a stochastic one draws from a generator seeded with `pair_seed`) with
/// `weights` (`None`: the checkpoint's `train.eval_weights`), trying `candidates` draws per step
/// (1: the paper's game; [`hexgait_agents::rollout::VecEnv::with_candidates`]).
pub fn eval_checkpoint(
    dir: &Path,
    terrain: Option<Terrain>,
    pairs: usize,
    pair_seed: u64,
    policy: EvalPolicy,
    candidates: usize,
    weights: Option<EvalWeights>,
) -> Result<EvalReport> {
    let l = load_checkpoint(dir, hexgait_agents::device::device())
        .with_context(|| format!("loading checkpoint {}", dir.display()))?;
    let weights = weights.unwrap_or(l.meta.agent.train.eval_weights);
    let same_field = terrain.is_none();
    let terrain = Arc::new(terrain.unwrap_or_else(|| (*l.terrain).clone()));
    let m = l.meta.method;
    let model = &l.meta.model;
    let tfm = model.build_tfm(GaitMode::Free)?;
    let starts = evaluation_pairs(&tfm, &terrain, &model.game, pairs, pair_seed)?;
    let mut oracle = ThreadedTfm::new(model.build_tfm(m.gait())?, l.meta.agent.train.tfm_threads);
    let t0 = Instant::now();
    let done = evaluate(
        l.learner.policy_of(weights),
        m,
        model,
        terrain.clone(),
        &starts,
        policy,
        candidates,
        pair_seed,
        &mut oracle,
    )?;
    let secs = t0.elapsed().as_secs_f64();
    let records: Vec<EpisodeRecord> = done.iter().map(|e| e.record).collect();
    let max_steps = records.iter().map(|r| r.steps).max().unwrap_or(1).max(1);
    Ok(EvalReport {
        method: m.name().into(),
        checkpoint: dir.display().to_string(),
        env: terrain.kind().to_string(),
        piles: terrain.piles().len(),
        seed: terrain.data().seed,
        same_field,
        pair_seed,
        policy,
        weights,
        candidates,
        summary: Summary::of(&records),
        gaits: GaitStats::of(done.iter().map(|e| &e.plan)),
        trained_episodes: l.meta.counters.episodes,
        trained_secs: l.meta.counters.train_secs,
        step_ms: 1000.0 * secs / max_steps as f64,
        pairs: done,
    })
}

/// The field flags given on the command line (not their defaults).
#[derive(Debug, Clone, Default)]
pub struct GivenField {
    /// `--env`.
    pub env: Option<EnvKind>,
    /// `--piles`.
    pub piles: Option<usize>,
    /// `--seed` (the run's seed).
    pub seed: Option<u64>,
    /// `--field-seed`.
    pub field_seed: Option<u64>,
    /// `--terrain`.
    pub terrain: Option<PathBuf>,
    /// `--fields`.
    pub fields: Option<usize>,
    /// `--env mixed`.
    pub mixed: bool,
}

/// What the command line set explicitly, so that `--resume` can refuse what it would not apply.
#[derive(Debug, Clone, Default)]
pub struct Given {
    /// `--method`.
    pub method: Option<Method>,
    /// The field flags.
    pub field: GivenField,
    /// Whether `--config` was given.
    pub model_config: bool,
    /// `--obs` (already applied to the model configuration).
    pub obs: Option<hexgait_core::game::ObservationMode>,
    /// `--foothold` (already applied to the model configuration).
    pub foothold: Option<hexgait_core::game::FootholdRule>,
}

/// Options of `hexgait train`.
#[derive(Debug, Clone)]
pub struct TrainJob {
    /// Method.
    pub method: Method,
    /// Field (ignored with `resume`).
    pub field: FieldSpec,
    /// Seed of the run: networks, episode starts, warm-up, minibatches (ignored with `resume`).
    pub seed: u64,
    /// The flags given explicitly (checked against the checkpoint with `resume`).
    pub given: Given,
    /// Budget.
    pub budget: Budget,
    /// Folder.
    pub out: PathBuf,
    /// Continue the run in `out`.
    pub resume: bool,
    /// Fine-tune from this checkpoint on `field`.
    pub init: Option<PathBuf>,
    /// Learner/schedule overrides (JSON file).
    pub agent: Option<PathBuf>,
    /// Evaluation pairs after training (0: none).
    pub pairs: usize,
    /// Their seed.
    pub pair_seed: u64,
    /// The evaluation's policy.
    pub policy: EvalPolicy,
    /// Show a progress bar.
    pub progress: bool,
    /// Serve the live view here.
    pub dashboard: Option<std::net::SocketAddr>,
}

/// Reads an agent configuration file (any subset of `hexgait agent-config`).
pub fn load_agent_config(path: Option<&Path>) -> Result<AgentConfig> {
    let Some(p) = path else {
        return Ok(AgentConfig::default());
    };
    let text = std::fs::read_to_string(p)
        .with_context(|| format!("reading agent config {}", p.display()))?;
    let c: AgentConfig =
        serde_json::from_str(&text).with_context(|| format!("in agent config {}", p.display()))?;
    c.validate()
        .with_context(|| format!("in agent config {}", p.display()))?;
    Ok(c)
}

/// The game flags given (`--obs`, `--foothold`) that differ from a checkpoint's game, each as
/// `--flag value (the run's value)`, compared by name (each name is one value).
fn game_flag_diffs(g: &Given, game: &hexgait_core::game::GameParams) -> Vec<String> {
    [
        (
            "--obs",
            g.obs.map(|o| o.name()),
            game.observation.name(),
            "the run observes",
        ),
        (
            "--foothold",
            g.foothold.map(|f| f.name()),
            game.foothold.name(),
            "the run's foothold rule is",
        ),
    ]
    .into_iter()
    .filter_map(|(flag, given, had, says)| {
        given
            .filter(|v| *v != had)
            .map(|v| format!("{flag} {v} ({says} {had})"))
    })
    .collect()
}

/// With `--resume` a run goes on exactly as saved: every flag that would change it (method, field,
/// seeds, model or agent configuration) must be absent or equal to the checkpoint's. A differing
/// one is an error naming each difference, so nothing is dropped silently.
pub fn check_resume_flags(meta: &CheckpointMeta, model: &ModelConfig, a: &TrainJob) -> Result<()> {
    let g = &a.given;
    let mut diffs = Vec::new();
    if let Some(m) = g.method {
        if m != meta.method {
            diffs.push(format!("--method {m} (the run is {})", meta.method));
        }
    }
    if let Some(e) = g.field.env {
        if e.to_string() != meta.field.env {
            diffs.push(format!("--env {e} (the run's field is {})", meta.field.env));
        }
    }
    if let Some(p) = g.field.piles {
        if p != meta.field.piles {
            diffs.push(format!(
                "--piles {p} (the run's field has {})",
                meta.field.piles
            ));
        }
    }
    if let Some(s) = g.field.seed {
        if s != meta.seed {
            diffs.push(format!("--seed {s} (the run's seed is {})", meta.seed));
        }
    }
    if let Some(s) = g.field.field_seed {
        if Some(s) != meta.field.seed {
            let had = meta
                .field
                .seed
                .map_or("none".to_string(), |v| v.to_string());
            diffs.push(format!("--field-seed {s} (the run's field seed is {had})"));
        }
    }
    if let Some(p) = &g.field.terrain {
        let t = field(
            model,
            &FieldSpec {
                file: Some(p.clone()),
                ..a.field.clone()
            },
        )?;
        if *t.data() != meta.terrain {
            diffs.push(format!("--terrain {} (not the run's field)", p.display()));
        }
    }
    if g.field.fields.is_some() || g.field.mixed {
        let had = meta.family.as_ref().map(|f| f.label());
        let want = a.field.family().map(|f| f.label());
        if want != had {
            diffs.push(format!(
                "--fields {}{} (the run trains on {})",
                a.field.fields,
                if g.field.mixed { " --env mixed" } else { "" },
                had.unwrap_or_else(|| "one field".into())
            ));
        }
    }
    diffs.extend(game_flag_diffs(g, &meta.model.game));
    if g.model_config && *model != meta.model {
        diffs.push("--config (differs from the run's model parameters)".into());
    }
    if let Some(p) = &a.agent {
        if load_agent_config(Some(p))? != meta.agent {
            diffs.push(format!(
                "--agent-config {} (differs from the run's learner and schedule)",
                p.display()
            ));
        }
    }
    if !diffs.is_empty() {
        bail!(
            "--resume continues {} as it was saved; these flags differ from it: {}. Drop them, or start a new run with another --out",
            a.out.display(),
            diffs.join("; ")
        );
    }
    Ok(())
}

/// `hexgait train`: trains, checkpoints, then evaluates into `out/eval.json`.
pub fn train(model: &ModelConfig, a: &TrainJob) -> Result<Option<EvalReport>> {
    if a.budget.seconds.is_none() && a.budget.episodes.is_none() {
        bail!("give a budget: --minutes and/or --episodes");
    }
    let ckpt = a.out.join(CHECKPOINT_FILE);
    let mut trainer = open_trainer(model, a)?;
    let bar = if a.progress {
        ProgressBar::new(1000)
    } else {
        ProgressBar::hidden()
    };
    bar.set_style(
        ProgressStyle::with_template("{prefix} [{bar:25}] {elapsed_precise} {msg}")
            .expect("static template")
            .progress_chars("=> "),
    );
    bar.set_prefix(trainer.meta().method.name().to_string());
    // Without a terminal the bar is hidden; a line every 30 s goes to stderr instead.
    let tty = std::io::IsTerminal::is_terminal(&std::io::stderr());
    let mut last_line = Instant::now();
    let (live, _dashboard) = crate::dashboard::start_live(a.dashboard, &a.out, Default::default())?;
    let mut rate = crate::dashboard::Rate::new();
    let mut report = |p: &Progress| {
        let tps = rate.of(p.counters.transitions);
        crate::dashboard::set_status(&live, crate::dashboard::train_status(p, tps));
        if let Some(f) = p.fraction {
            bar.set_position((f * 1000.0) as u64);
        }
        let msg = format!(
            "ep {} | ASR(200) {:.0}% | AER {:.2} | AES {:.3} | feasible {:.0}% | left {:.0} mm | {:.1} upd/s | alpha {:.3}/{:.3} | Q {:.2} | J_Q {:.3}",
            p.counters.episodes,
            100.0 * p.recent.asr,
            p.recent.aer.unwrap_or(0.0),
            p.recent.aes,
            100.0 * p.feasible_share,
            p.remaining_mm,
            p.updates_per_sec,
            p.last.alpha_discrete,
            p.last.alpha_continuous,
            p.last.q_mean,
            p.last.critic_loss,
        );
        if a.progress && !tty && last_line.elapsed().as_secs_f64() >= 30.0 {
            last_line = Instant::now();
            eprintln!("[{:>6.0} s] {msg}", p.counters.train_secs);
        }
        bar.set_message(msg);
    };
    let res = trainer.run(a.budget, &mut report);
    bar.finish();
    res.with_context(|| format!("training into {}", a.out.display()))?;
    let c = trainer.meta().counters;
    eprintln!(
        "trained {} episodes, {} transitions, {} updates in {:.0} s; checkpoint {}",
        c.episodes,
        c.transitions,
        c.updates,
        c.train_secs,
        ckpt.display()
    );
    drop(trainer);
    if a.pairs == 0 {
        return Ok(None);
    }
    let r = eval_checkpoint(&a.out, None, a.pairs, a.pair_seed, a.policy, 1, None)?;
    write_atomic(
        &a.out.join(EVAL_FILE),
        serde_json::to_string(&r)?.as_bytes(),
    )?;
    Ok(Some(r))
}

/// The trainer of `a`: its run resumed from its checkpoint (the flags held against it), or new
/// on its field or family, or fine-tuning another run's policy (`--init`); refused where the
/// run folder already holds a checkpoint and `--resume` was not given.
fn open_trainer(model: &ModelConfig, a: &TrainJob) -> Result<Trainer> {
    let ckpt = a.out.join(CHECKPOINT_FILE);
    Ok(if a.resume {
        if a.init.is_some() {
            bail!("--resume and --init exclude each other");
        }
        let meta = read_checkpoint_meta(&a.out)
            .with_context(|| format!("resuming from {}", a.out.display()))?;
        check_resume_flags(&meta, model, a)?;
        Trainer::resume(&a.out).with_context(|| format!("resuming from {}", a.out.display()))?
    } else {
        if ckpt.exists() {
            bail!(
                "{} already holds a checkpoint: pass --resume to continue it, or choose another --out",
                a.out.display()
            );
        }
        let terrain = Arc::new(field(model, &a.field)?);
        let seed = a.seed;
        match &a.init {
            Some(from) => fine_tuned(a, from, terrain, seed)?,
            None => {
                let agent = load_agent_config(a.agent.as_deref())?;
                match a.field.family() {
                    Some(family) => {
                        check_family_observes(model, &family)?;
                        Trainer::new_on_family(
                            a.method,
                            model.clone(),
                            agent,
                            family,
                            seed,
                            &a.out,
                        )?
                    }
                    None => Trainer::new(a.method, model.clone(), agent, terrain, seed, &a.out)?,
                }
            }
        }
    })
}

/// Fine-tuning (`--init FROM`) on the one field `terrain`: the model of `from` is kept, its
/// observation and foothold rule included, so flags that would change it are refused.
fn fine_tuned(a: &TrainJob, from: &Path, terrain: Arc<Terrain>, seed: u64) -> Result<Trainer> {
    if a.field.family().is_some() {
        bail!("fine-tuning (--init) takes one field: drop --fields and --env mixed");
    }
    // Fine-tuning keeps the model of the checkpoint, its observation and foothold
    // rule included.
    let game = read_checkpoint_meta(from)
        .with_context(|| format!("fine-tuning from {}", from.display()))?
        .model
        .game;
    let diffs = game_flag_diffs(&a.given, &game);
    if !diffs.is_empty() {
        bail!(
            "fine-tuning keeps the model of {}, so drop: {}",
            from.display(),
            diffs.join(", ")
        );
    }
    let agent = a
        .agent
        .as_deref()
        .map(|p| load_agent_config(Some(p)))
        .transpose()?;
    Trainer::fine_tune(from, terrain, seed, &a.out, agent)
        .with_context(|| format!("fine-tuning from {}", from.display()))
}

/// A policy trained over many fields must see the piles: `--obs paper` (eq. 12, blind to the
/// field) is refused with `--fields`.
pub fn check_family_observes(
    model: &ModelConfig,
    family: &hexgait_core::terrain::FieldFamily,
) -> Result<()> {
    if model.game.observation == hexgait_core::game::ObservationMode::Paper {
        bail!(
            "training over {} needs an observation that sees the piles: add --obs local (or sectors); the paper's observation is blind to the field",
            family.label()
        );
    }
    Ok(())
}

/// The one-line summary of an evaluation.
pub fn eval_line(r: &EvalReport) -> String {
    format!(
        "{} on {} ({} piles, seed {}): AER {:.3}, AES {:.3}, ASR {:.0}% over {} pairs; gaits tripod {:.0}% quadruped {:.0}% wave {:.0}%",
        r.method,
        r.env,
        r.piles,
        r.seed.map(|s| s.to_string()).unwrap_or_else(|| "-".into()),
        r.summary.aer.unwrap_or(f64::NAN),
        r.summary.aes,
        100.0 * r.summary.asr,
        r.summary.episodes,
        100.0 * r.gaits.tripod,
        100.0 * r.gaits.quadruped,
        100.0 * r.gaits.wave,
    ) + match r.weights {
        EvalWeights::Current => "",
        EvalWeights::Averaged => " (averaged weights)",
        EvalWeights::SlowAveraged => " (slow-averaged weights)",
    } + &if r.candidates > 1 {
        format!(" ({} candidates a step)", r.candidates)
    } else {
        String::new()
    }
}
