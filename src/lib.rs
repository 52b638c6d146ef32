//! # hexgait
//!
//! The user-facing command line of hexgait: what each subcommand does lives here so that tests can
//! call it; `main.rs` only parses flags and dispatches. The model itself is in `hexgait-core`.
//!
//! Output formats are documented in `docs/cli.md`.

pub mod charts;
pub mod commands;
pub mod dashboard;
pub mod draw;
pub mod fields_eval;
pub mod figures;
pub mod learn;
pub mod process;
pub mod report;
pub mod role;
pub mod service;
pub mod supervisor;
pub mod token;

use std::io::{BufRead, Write};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use hexgait_agents::train::write_atomic;
use hexgait_core::astar::{PairResult, Planner};
use hexgait_core::config::Derived;
use hexgait_core::game::{self, sample_start, EpisodeStart, Game, HybridAction, Phase};
use hexgait_core::metrics::{evaluation_pairs, EpisodeRecord, Summary};
use hexgait_core::robot::Robot;
use hexgait_core::terrain::{EnvKind, FieldFamily, Terrain};
use hexgait_core::tfm::{GaitMode, Transition};
use hexgait_core::ModelConfig;
use indicatif::{ProgressBar, ProgressStyle};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

/// Which field to use.
#[derive(Debug, Clone)]
pub struct FieldSpec {
    /// Kind.
    pub env: EnvKind,
    /// Number of piles.
    pub piles: usize,
    /// Seed of the field.
    pub seed: u64,
    /// A JSON terrain file that replaces the generated field.
    pub file: Option<PathBuf>,
    /// Fields of the family (`--fields`): 1 is the one field `seed`; more train over the
    /// family of `fields` fields from `seed` ([`FieldFamily`]).
    pub fields: usize,
    /// `--env mixed`: the family's fields are E1, E2 and E3 in turn (`env` is then E1, the kind
    /// of field 0).
    pub mixed: bool,
}

impl FieldSpec {
    /// One generated field of `env` with `piles` piles from `seed`.
    pub fn one(env: EnvKind, piles: usize, seed: u64) -> Self {
        Self {
            env,
            piles,
            seed,
            file: None,
            fields: 1,
            mixed: false,
        }
    }

    /// The family to train or evaluate over, when `--fields` is above 1 or `--env mixed`.
    pub fn family(&self) -> Option<FieldFamily> {
        if self.fields <= 1 && !self.mixed {
            return None;
        }
        Some(if self.mixed {
            FieldFamily::mixed(self.piles, self.seed, self.fields)
        } else {
            FieldFamily::of_kind(self.env, self.piles, self.seed, self.fields)
        })
    }
}

/// `--env`: one kind of field, or `mixed` (a family of all three kinds in turn, with `--fields`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EnvChoice {
    /// `e1`, `e2` or `e3`.
    One(EnvKind),
    /// `mixed`.
    Mixed,
}

impl EnvChoice {
    /// Parses `e1`, `e2`, `e3` or `mixed`.
    pub fn parse(s: &str) -> std::result::Result<Self, String> {
        if s.eq_ignore_ascii_case("mixed") {
            return Ok(Self::Mixed);
        }
        s.parse::<EnvKind>()
            .map(Self::One)
            .map_err(|e| format!("{e} (or mixed, with --fields)"))
    }
}

/// The name [`EnvChoice::parse`] reads.
impl std::fmt::Display for EnvChoice {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::One(k) => k.fmt(f),
            Self::Mixed => f.write_str("mixed"),
        }
    }
}

/// Reads and validates a model configuration file, or the defaults.
pub fn load_config(path: Option<&Path>) -> Result<ModelConfig> {
    match path {
        None => Ok(ModelConfig::default()),
        Some(p) => {
            let text = std::fs::read_to_string(p)
                .with_context(|| format!("reading config {}", p.display()))?;
            ModelConfig::from_json(&text).with_context(|| format!("in config {}", p.display()))
        }
    }
}

/// Builds or loads the field.
/// With a family ([`FieldSpec::family`]), its field 0.
pub fn field(cfg: &ModelConfig, spec: &FieldSpec) -> Result<Terrain> {
    if let Some(family) = spec.family() {
        if spec.file.is_some() {
            bail!("--terrain names one field: it excludes --fields and --env mixed");
        }
        family.validate()?;
        return family
            .generate(0, &cfg.terrain)
            .with_context(|| format!("generating field 0 of {}", family.label()));
    }
    if let Some(p) = &spec.file {
        let text = std::fs::read_to_string(p)
            .with_context(|| format!("reading terrain {}", p.display()))?;
        return serde_json::from_str(&text).with_context(|| format!("in terrain {}", p.display()));
    }
    Terrain::generate(spec.env, spec.piles, spec.seed, &cfg.terrain).with_context(|| {
        format!(
            "generating {} with {} piles, seed {}",
            spec.env, spec.piles, spec.seed
        )
    })
}

/// `hexgait config`: every model parameter plus the derived robot quantities.
pub fn config_json(cfg: &ModelConfig) -> Result<String> {
    #[derive(Serialize)]
    struct Dump<'a> {
        #[serde(flatten)]
        config: &'a ModelConfig,
        derived: Derived,
    }
    let robot = Robot::new(cfg.robot.clone())?;
    Ok(serde_json::to_string_pretty(&Dump {
        config: cfg,
        derived: Derived::of(&robot),
    })?)
}

/// `hexgait tfm sample`: candidate transitions as the game produces them under a random policy
/// (phases support with probability 0.7, continuous actions uniform within the bounds), one JSON
/// object per line. The game advances with the model's verdicts, episodes restart when they end.
pub fn tfm_sample(
    cfg: &ModelConfig,
    terrain: Terrain,
    mode: GaitMode,
    count: usize,
    seed: u64,
    out: &mut dyn Write,
) -> Result<()> {
    let tfm = cfg.build_tfm(mode)?;
    let terrain = Arc::new(terrain);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let start = sample_start(&tfm, &terrain, &cfg.game, &mut rng)?;
    let mut game = Game::new(
        tfm.robot().clone(),
        terrain.clone(),
        cfg.game.clone(),
        start,
    )?;
    for _ in 0..count {
        if game.finished().0 {
            game.reset_to(sample_start(&tfm, &terrain, &cfg.game, &mut rng)?);
        }
        let action = random_action(&mut rng, cfg, mode, game.next_swing_tripod());
        let p = game.propose(&action)?;
        serde_json::to_writer(&mut *out, &p.transition)?;
        out.write_all(b"\n")?;
        let verdict = tfm.check(&p.transition)?;
        game.apply(&p, &verdict);
    }
    Ok(())
}

fn random_action(
    rng: &mut ChaCha8Rng,
    cfg: &ModelConfig,
    mode: GaitMode,
    swing_tripod: usize,
) -> HybridAction {
    let mut a = game::random_action(rng, &cfg.game.bounds, 0.7);
    if mode == GaitMode::Tripod {
        let tripod = hexgait_core::tfm::TRIPODS[1 - swing_tripod % 2];
        for (leg, support) in a.legs.iter_mut().zip(tripod) {
            leg.phase = Phase::from_support(support);
        }
    }
    a
}

/// `hexgait tfm check`: one verdict per input line. A line that is not a valid transition gets
/// `{"error": "..."}` and the rest go on; returns the number of such lines.
pub fn tfm_check(
    cfg: &ModelConfig,
    mode: GaitMode,
    input: &mut dyn BufRead,
    out: &mut dyn Write,
) -> Result<usize> {
    let tfm = cfg.build_tfm(mode)?;
    let mut bad = 0;
    let mut line = String::new();
    let mut n = 0usize;
    loop {
        line.clear();
        if input.read_line(&mut line)? == 0 {
            break;
        }
        n += 1;
        if line.trim().is_empty() {
            continue;
        }
        let answer = match serde_json::from_str::<Transition>(&line) {
            Err(e) => Err(format!("line {n}: not a transition: {e}")),
            Ok(t) => tfm.check(&t).map_err(|e| format!("line {n}: {e}")),
        };
        match answer {
            Ok(v) => serde_json::to_writer(&mut *out, &v)?,
            Err(e) => {
                bad += 1;
                serde_json::to_writer(&mut *out, &serde_json::json!({ "error": e }))?;
            }
        }
        out.write_all(b"\n")?;
    }
    Ok(bad)
}

/// What one A* evaluation produced.
#[derive(Debug, Clone, Serialize)]
pub struct AstarReport {
    /// `a*-tripod` or `a*-free`.
    pub method: String,
    /// Field.
    pub env: String,
    /// Piles.
    pub piles: usize,
    /// Field seed.
    pub seed: Option<u64>,
    /// Pair seed.
    pub pair_seed: u64,
    /// AES, ASR (AER is `null`: A* has no reward).
    #[serde(flatten)]
    pub summary: Summary,
    /// Mean planning time per pair [s] (first pairs also fill the edge cache).
    pub mean_plan_seconds: f64,
    /// Median planning time per pair [s].
    pub median_plan_seconds: f64,
    /// Per-pair results (plans omitted).
    #[serde(skip)]
    pub results: Vec<PairResult>,
    /// The start/target pairs, in the order of `results`.
    #[serde(skip)]
    pub starts: Vec<EpisodeStart>,
}

impl AstarReport {
    /// Draws the first successful plan; returns its pair index, or `None` when no pair succeeded.
    pub fn draw_first_plan(
        &self,
        terrain: &Terrain,
        robot: &Robot,
        target_radius: f64,
        path: &Path,
    ) -> Result<Option<usize>> {
        let Some((i, plan)) = self
            .results
            .iter()
            .enumerate()
            .find_map(|(i, x)| x.plan.as_ref().map(|p| (i, p)))
        else {
            return Ok(None);
        };
        draw::plan_svg(terrain, robot, plan, &self.starts[i], target_radius, path)?;
        Ok(Some(i))
    }
}

/// Whether long work draws a progress bar on the terminal.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ProgressView {
    /// A bar on stderr.
    Bar,
    /// Nothing (machine-readable output, or work running beside other work).
    Silent,
}

/// Runs A* with one gait on `pairs` seeded pairs.
pub fn run_astar(
    cfg: &ModelConfig,
    terrain: &Terrain,
    mode: GaitMode,
    pairs: usize,
    pair_seed: u64,
    progress: ProgressView,
) -> Result<AstarReport> {
    let tfm = cfg.build_tfm(GaitMode::Free)?;
    let starts = evaluation_pairs(&tfm, terrain, &cfg.game, pairs, pair_seed)?;
    let mut planner = Planner::new(tfm.with_mode(mode), terrain, cfg.game.clone(), &cfg.astar)?;
    let method = match mode {
        GaitMode::Free => "a*-free",
        GaitMode::Tripod => "a*-tripod",
    };
    let bar = match progress {
        ProgressView::Bar => ProgressBar::new(pairs as u64),
        ProgressView::Silent => ProgressBar::hidden(),
    };
    bar.set_style(
        ProgressStyle::with_template(
            "{prefix:>10} [{bar:30}] {pos}/{len} pairs {elapsed_precise} {msg}",
        )
        .expect("static template")
        .progress_chars("=> "),
    );
    bar.set_prefix(method);
    let mut results = Vec::with_capacity(pairs);
    let mut times = Vec::with_capacity(pairs);
    let mut wins = 0;
    for s in &starts {
        let t0 = Instant::now();
        let r = planner.plan(s);
        times.push(t0.elapsed().as_secs_f64());
        wins += usize::from(r.success);
        results.push(r);
        bar.inc(1);
        bar.set_message(format!(
            "ASR {:.0}%",
            100.0 * wins as f64 / results.len() as f64
        ));
    }
    bar.finish_and_clear();
    let records: Vec<EpisodeRecord> = results.iter().map(PairResult::record).collect();
    let mut sorted = times.clone();
    sorted.sort_by(f64::total_cmp);
    Ok(AstarReport {
        method: method.into(),
        env: terrain.kind().to_string(),
        piles: terrain.piles().len(),
        seed: terrain.data().seed,
        pair_seed,
        summary: Summary::of(&records),
        mean_plan_seconds: times.iter().sum::<f64>() / times.len().max(1) as f64,
        median_plan_seconds: sorted.get(sorted.len() / 2).copied().unwrap_or(0.0),
        results,
        starts,
    })
}

/// The reporting set's first E3 field seed and pair seed (docs/results/protocol.md): fields
/// `REPORT_FIELD_SEED..REPORT_FIELD_SEED + 100` and pair seed [`REPORT_PAIR_SEED`] are for
/// reported figures only; no setting is chosen on them and no training family reaches them.
pub const REPORT_FIELD_SEED: u64 = 30_001;
/// The reporting set's pair seed.
pub const REPORT_PAIR_SEED: u64 = 21;
/// The tuning set's first field seed (A/B choices of settings; docs/results/protocol.md).
pub const TUNE_FIELD_SEED: u64 = 20_001;
/// The tuning set's pair seed.
pub const TUNE_PAIR_SEED: u64 = 11;
/// Training families stay below this seed, so that neither set shares a layout with them.
pub const TRAIN_SEEDS_BELOW: u64 = 20_001;

/// The main job's evaluation on fields the policy never saw (`hexgait run --eval-fields`).
#[derive(Debug, Clone, Copy)]
pub struct HeldOut {
    /// Fields (0: none).
    pub fields: usize,
    /// Seed of the first.
    pub first_seed: u64,
    /// Pairs per field.
    pub pairs: usize,
    /// Their seed.
    pub pair_seed: u64,
    /// Fields (from `first_seed`) of each of Table 1's nine environments to evaluate on, into
    /// `RUN/table1/` (0: none).
    pub table1_fields: usize,
}

/// Name of the main job's held-out evaluation in the run folder (and with candidates,
/// `eval-fields-candidates-M.json`).
pub const FIELDS_EVAL_FILE: &str = "eval-fields.json";
/// Prefix of the main job's held-out evaluation with candidate steps.
pub const FIELDS_CANDIDATES_PREFIX: &str = "eval-fields-candidates-";

/// The policy `hexgait serve` plans with when no `--checkpoint` is given: `$HEXGAIT_POLICY`,
/// else `policies/default/` of the source tree this binary was built from (a policy export,
/// committed: the best general policy trained so far, `policies/README.md`). A missing folder is
/// an error that says what to pass instead.
pub fn default_policy_dir() -> Result<PathBuf> {
    let dir = match std::env::var_os("HEXGAIT_POLICY") {
        Some(p) => PathBuf::from(p),
        None => Path::new(env!("CARGO_MANIFEST_DIR")).join("policies/default"),
    };
    if !hexgait_agents::export::is_export(&dir) {
        bail!(
            "no --checkpoint given, and the default policy {} holds no policy.json: pass --checkpoint DIR (a run folder or a `hexgait export` folder), or set HEXGAIT_POLICY",
            dir.display()
        );
    }
    Ok(dir)
}

/// How `hexgait run --actors N` trains: through the service (`hexgait up`).
#[derive(Debug, Clone)]
pub struct MainJobService {
    /// Actor processes.
    pub actors: usize,
    /// TFM worker processes the actors share (0: solver threads in each actor).
    pub tfm_workers: u32,
    /// The `--config` file, passed on to the roles.
    pub config: Option<PathBuf>,
}

/// `hexgait run`: the main job on one machine. Both A* baselines on the field (E3, 150 piles by
/// default) into `DIR/astar.json`; Hybrid-MASAC trained for `minutes` into
/// `DIR/hybrid-masac-<env>-<piles>-s<seed>` (`-f<field seed>-s<seed>` when the field seed differs
/// from the run's; `-local` or `-sectors` added for those observations, `-reachable` for that
/// foothold rule) and evaluated;
/// `DIR/report.md` with the figures; `DIR/metrics.json` with the headline numbers for other tools
/// (see `docs/cli.md`). The evaluation plays `weights`
/// (`None`: the run's `train.eval_weights`, the trained policy by default).
/// With `candidates` above 1 the run is also evaluated trying that many candidate steps a step
/// (beyond the paper; docs/decisions.md) into `RUN/eval-candidates-M.json`, a variant of its own
/// in the report; `eval.json` is always the paper's game.
/// Rerunning is safe: A* results and a finished run are reused, an unfinished run is resumed for
/// the minutes it still has, and a finished run whose evaluation was of other pairs, another
/// policy or other weights is evaluated again (not trained again).
#[allow(clippy::too_many_arguments)]
pub fn run_main_job(
    cfg: &ModelConfig,
    spec: &FieldSpec,
    seed: u64,
    pairs: usize,
    pair_seed: u64,
    policy: hexgait_agents::rollout::EvalPolicy,
    weights: Option<hexgait_agents::rollout::EvalWeights>,
    candidates: usize,
    minutes: f64,
    out_dir: &Path,
    service: Option<&MainJobService>,
    dashboard: Option<std::net::SocketAddr>,
    held_out: HeldOut,
) -> Result<Vec<AstarReport>> {
    candidates_flag(candidates, policy)?;
    if let Some(f) = spec.family() {
        f.validate()?;
        if f.seeds().end > TRAIN_SEEDS_BELOW {
            bail!(
                "the training family {} reaches seed {TRAIN_SEEDS_BELOW} or above, the tuning and reporting fields (docs/results/protocol.md): lower --field-seed or --fields",
                f.label()
            );
        }
    }
    std::fs::create_dir_all(out_dir).with_context(|| format!("creating {}", out_dir.display()))?;
    let terrain = field(cfg, spec)?;
    let mut reports = Vec::new();
    for mode in [GaitMode::Tripod, GaitMode::Free] {
        reports.push(run_astar(
            cfg,
            &terrain,
            mode,
            pairs,
            pair_seed,
            ProgressView::Bar,
        )?);
    }
    let astar = out_dir.join("astar.json");
    write_atomic(&astar, serde_json::to_string_pretty(&reports)?.as_bytes())?;
    draw::terrain_svg(&terrain, &out_dir.join("terrain.svg"))?;
    let seeds = if spec.seed == seed {
        format!("s{seed}")
    } else {
        format!("f{}-s{seed}", spec.seed)
    };
    let obs = match cfg.game.observation {
        hexgait_core::game::ObservationMode::Paper => "",
        hexgait_core::game::ObservationMode::Local => "-local",
        hexgait_core::game::ObservationMode::Sectors => "-sectors",
    };
    let foothold = match cfg.game.foothold {
        hexgait_core::game::FootholdRule::Nearest => "",
        hexgait_core::game::FootholdRule::Reachable => "-reachable",
    };
    let run = match spec.family() {
        Some(f) => out_dir.join(format!(
            "hybrid-masac-{}-{}-fields{}-{seeds}{obs}{foothold}",
            if f.is_mixed() {
                "mixed".to_string()
            } else {
                spec.env.to_string()
            },
            spec.piles,
            f.count,
        )),
        None => out_dir.join(format!(
            "hybrid-masac-{}-{}-{seeds}{obs}{foothold}",
            terrain.kind(),
            terrain.piles().len(),
        )),
    };
    let eval_path = run.join(learn::EVAL_FILE);
    // Training is finished once the evaluation is written.
    if !eval_path.exists() {
        let resume = run.join(hexgait_agents::train::CHECKPOINT_FILE).exists();
        let left = if resume {
            let meta = hexgait_agents::train::read_checkpoint_meta(&run)?;
            (minutes * 60.0 - meta.counters.train_secs).max(1.0)
        } else {
            minutes * 60.0
        };
        let args = learn::TrainJob {
            method: hexgait_agents::Method::HybridMasac,
            field: spec.clone(),
            seed,
            given: learn::Given {
                obs: Some(cfg.game.observation),
                foothold: Some(cfg.game.foothold),
                ..learn::Given::default()
            },
            budget: hexgait_agents::train::Budget {
                seconds: Some(left),
                episodes: None,
                transitions: None,
            },
            out: run.clone(),
            resume,
            init: None,
            agent: None,
            // Evaluated below, the same way for both paths.
            pairs: 0,
            pair_seed,
            policy,
            progress: true,
            dashboard,
        };
        match service {
            None => {
                learn::train(cfg, &args)?;
            }
            Some(sv) => {
                // The same run through the service: the learner and actors as processes.
                supervisor::up(&supervisor::UpOptions {
                    run: learn::TrainJob {
                        progress: false,
                        ..args
                    },
                    config: sv.config.clone(),
                    actors: sv.actors,
                    listen: "127.0.0.1:0".parse().expect("a valid address"),
                    envs: 16,
                    batch: 256,
                    tfm_threads: 1,
                    tfm_workers: sv.tfm_workers,
                    token: None,
                    read_token: None,
                })?;
            }
        }
    }
    let want = match weights {
        Some(w) => w,
        None => {
            hexgait_agents::train::read_checkpoint_meta(&run)?
                .agent
                .train
                .eval_weights
        }
    };
    // The paper's game always; with candidates, that evaluation too.
    let mut evals = vec![(eval_path, 1)];
    if candidates > 1 {
        let name = format!("{}{candidates}.json", report::CANDIDATES_PREFIX);
        evals.push((run.join(name), candidates));
    }
    for (path, m) in &evals {
        let (path, m) = (path.as_path(), *m);
        let current = path.exists() && {
            let r: learn::EvalReport = report::read_json(path)?;
            r.summary.episodes == pairs
                && r.pair_seed == pair_seed
                && r.policy == policy
                && r.weights == want
                && r.candidates == m
        };
        if !current {
            let r = learn::eval_checkpoint(&run, None, pairs, pair_seed, policy, m, Some(want))?;
            write_atomic(path, serde_json::to_string(&r)?.as_bytes())?;
            println!("{}", learn::eval_line(&r));
        }
    }
    // One file of candidate steps in the run folder, this job's: older ones (another M, or
    // from before `--candidates 1`) would stand in the report beside it.
    let with_candidates: Vec<PathBuf> = evals.into_iter().skip(1).map(|e| e.0).collect();
    for p in report::prefixed_json(&run, report::CANDIDATES_PREFIX)? {
        if !with_candidates.contains(&p) {
            std::fs::remove_file(&p).with_context(|| format!("removing {}", p.display()))?;
        }
    }
    // The held-out fields, with A* on the same pairs: the one-try figure, and with candidates.
    let mut fields_evals = Vec::new();
    let updates = hexgait_agents::train::read_checkpoint_meta(&run)?
        .counters
        .updates;
    if held_out.fields > 0 {
        let family = hexgait_core::terrain::FieldFamily::of_kind(
            spec.env,
            spec.piles,
            held_out.first_seed,
            held_out.fields,
        );
        let mut tries = vec![(run.join(FIELDS_EVAL_FILE), 1)];
        if candidates > 1 {
            tries.push((
                run.join(format!("{FIELDS_CANDIDATES_PREFIX}{candidates}.json")),
                candidates,
            ));
        }
        for (path, m) in tries {
            let args = fields_eval::FieldsEvalArgs {
                family: family.clone(),
                pairs: held_out.pairs,
                pair_seed: held_out.pair_seed,
                policy,
                candidates: m,
                weights: Some(want),
                astar: true,
                progress: true,
            };
            eval_fields_unless_current(&run, &path, &args, updates)?;
            fields_evals.push(path);
        }
    }
    {
        // Table 1 on held-out fields: the first `table1_fields` of the reporting set in each of
        // the paper's nine environments, one try a step. None: an earlier job's go too, as
        // with `eval-candidates-*`, so that the report shows this job's alone.
        let dir = run.join(report::TABLE1_DIR);
        if held_out.table1_fields == 0 && dir.is_dir() {
            std::fs::remove_dir_all(&dir).with_context(|| format!("removing {}", dir.display()))?;
        }
        if held_out.table1_fields > 0 {
            std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
            for (kind, piles) in report::TABLE1_ENVS {
                let args = fields_eval::FieldsEvalArgs {
                    family: hexgait_core::terrain::FieldFamily::of_kind(
                        kind,
                        piles,
                        held_out.first_seed,
                        held_out.table1_fields,
                    ),
                    pairs: held_out.pairs,
                    pair_seed: held_out.pair_seed,
                    policy,
                    candidates: 1,
                    weights: Some(want),
                    astar: true,
                    progress: false,
                };
                eval_fields_unless_current(
                    &run,
                    &dir.join(format!("{kind}-{piles}.json")),
                    &args,
                    updates,
                )?;
            }
        }
    }
    // As with `eval-candidates-*`: only this job's file of candidate steps stays.
    for p in report::prefixed_json(&run, FIELDS_CANDIDATES_PREFIX)? {
        if !fields_evals.contains(&p) {
            std::fs::remove_file(&p).with_context(|| format!("removing {}", p.display()))?;
        }
    }
    let runs = report::collect_runs(std::slice::from_ref(&run))?;
    let actors = match service {
        Some(s) => format!(" --actors {} --tfm-workers {}", s.actors, s.tfm_workers),
        None => " --actors 0".to_string(),
    };
    let family_flags = match spec.family() {
        Some(f) => format!(
            " --fields {}{}",
            f.count,
            if f.is_mixed() { " (--env mixed)" } else { "" }
        ),
        None => String::new(),
    };
    let commands = format!(
        "hexgait run --env {} --piles {} --seed {seed} --field-seed {}{family_flags} --eval-fields {} --eval-field-seed {} --eval-pairs {} --eval-pair-seed {} --table1-fields {} --pairs {pairs} --pair-seed {pair_seed} --policy {} --weights {} --candidates {candidates} --minutes {minutes}{actors} --obs {} --foothold {} --out {}",
        spec.env, spec.piles, spec.seed, held_out.fields, held_out.first_seed, held_out.pairs, held_out.pair_seed, held_out.table1_fields, policy.name(), want.name(), cfg.game.observation.name(), cfg.game.foothold.name(), out_dir.display()
    );
    let report_md = out_dir.join("report.md");
    report::write_report(&runs, std::slice::from_ref(&astar), &report_md, &commands)?;
    if !fields_evals.is_empty() {
        held_out_first(&report_md, &fields_evals)?;
    }
    write_metrics(out_dir, &run, &with_candidates, &reports, &fields_evals)?;
    Ok(reports)
}

/// Evaluates the run in `run` on many fields into `path` ([`fields_eval::eval_fields`]), unless
/// `path` already holds that evaluation of these weights after `updates` updates.
fn eval_fields_unless_current(
    run: &Path,
    path: &Path,
    a: &fields_eval::FieldsEvalArgs,
    updates: u64,
) -> Result<()> {
    if path.exists() {
        let e: fields_eval::FieldsEval = report::read_json(path)?;
        if e.family == a.family
            && e.pairs == a.pairs
            && e.pair_seed == a.pair_seed
            && e.policy == a.policy
            && Some(e.weights) == a.weights
            && e.candidates == a.candidates
            && e.trained_updates == updates
        {
            return Ok(());
        }
    }
    eprintln!(
        "evaluating on {} held-out fields ({}), {} pairs each{}",
        a.family.count,
        a.family.label(),
        a.pairs,
        if a.candidates > 1 {
            format!(", {} candidates a step", a.candidates)
        } else {
            String::new()
        }
    );
    let e = fields_eval::eval_fields(run, a)?;
    write_atomic(path, serde_json::to_string_pretty(&e)?.as_bytes())?;
    println!("{}", fields_eval::fields_eval_line(&e));
    Ok(())
}

/// Puts the held-out evaluations (the figures to quote, docs/results/protocol.md) at the top of
/// the main job's report, before its tables of the run's own field, which for a family is one of
/// the fields it trained on.
fn held_out_first(report_md: &Path, fields_evals: &[PathBuf]) -> Result<()> {
    let mut head = String::from(
        "# Held-out fields: the figures to quote\n\nFields and pairs that chose nothing and that the policy never trained on (docs/results/protocol.md). Table 1 below is on held-out fields too (the first fields of the same set in each environment); Tables 2 and 5 are on the run's own field (with a family, field 0 of it: a training field), not held out.\n\n",
    );
    for p in fields_evals {
        let e: fields_eval::FieldsEval = report::read_json(p)?;
        head += &format!(
            "## `{}`\n\n",
            p.file_name().and_then(|n| n.to_str()).unwrap_or("")
        );
        head += &figures::render_fields_eval(&e, "summary")?;
        head += "\n";
    }
    let body = std::fs::read_to_string(report_md)
        .with_context(|| format!("reading {}", report_md.display()))?;
    Ok(write_atomic(report_md, (head + &body).as_bytes())?)
}

/// The main job's headline numbers, `DIR/metrics.json`: the run folder, Hybrid-MASAC's evaluation
/// summary (`eval.json` without its plans), those with candidate steps, and the A* summaries.
fn write_metrics(
    out_dir: &Path,
    run: &Path,
    with_candidates: &[PathBuf],
    astar: &[AstarReport],
    fields_evals: &[PathBuf],
) -> Result<()> {
    let summary = |p: &Path| -> Result<learn::EvalReport> {
        let mut e: learn::EvalReport = report::read_json(p)?;
        e.pairs.clear();
        Ok(e)
    };
    let eval = summary(&run.join(learn::EVAL_FILE))?;
    let candidates = with_candidates
        .iter()
        .map(|p| summary(p))
        .collect::<Result<Vec<_>>>()?;
    let metrics = serde_json::json!({
        "run": run.display().to_string(),
        "hybrid_masac": eval,
        "hybrid_masac_with_candidates": candidates,
        "astar": astar,
        "held_out": fields_evals
            .iter()
            .map(|p| report::read_json::<fields_eval::FieldsEval>(p))
            .collect::<Result<Vec<_>>>()?,
    });
    Ok(write_atomic(
        &out_dir.join("metrics.json"),
        serde_json::to_string_pretty(&metrics)?.as_bytes(),
    )?)
}

/// `--candidates` checked by the rule that owns it
/// ([`hexgait_agents::rollout::check_candidates`]: `1..=MAX_CANDIDATES`, above 1 only with the
/// stochastic policy); the error names the flags given.
pub fn candidates_flag(m: usize, policy: hexgait_agents::rollout::EvalPolicy) -> Result<usize> {
    hexgait_agents::rollout::check_candidates(m, policy)
        .with_context(|| format!("--candidates {m} with --policy {}", policy.name()))?;
    Ok(m)
}

/// Fails with a clear message unless `--minutes` is a positive finite number.
pub fn positive_minutes(m: f64) -> Result<f64> {
    if !(m > 0.0 && m.is_finite()) {
        bail!("--minutes must be a positive number");
    }
    Ok(m)
}

/// Fails with a clear message when a count flag is zero.
pub fn positive(name: &str, v: usize) -> Result<usize> {
    if v == 0 {
        bail!("--{name} must be at least 1");
    }
    Ok(v)
}
