//! `hexgait run`: the main job on one machine, its flags and its body ([`MainJob`], one method
//! a stage): both A* baselines on the field, Hybrid-MASAC trained (in this process or through
//! the service), evaluated on its field and on held-out fields beside A*, the report and the
//! headline numbers written.

use std::ffi::OsString;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use clap::Args;
use hexgait_agents::checkpoint::{read_checkpoint_meta, CHECKPOINT_FILE};
use hexgait_agents::durable::write_atomic;
use hexgait_agents::rollout::{EvalPolicy, EvalWeights};
use hexgait_cli::{positive, AstarReport, FieldSpec, ProgressView};
use hexgait_core::terrain::{FieldFamily, Terrain};
use hexgait_core::tfm::GaitMode;
use hexgait_core::ModelConfig;

use super::args::{
    candidates_flag, parse_weights, positive_minutes, tfm_worker_count, FieldArgs, GameOverrides,
    PairArgs,
};
use crate::learn::{self, EvalReport, TrainJob};
use crate::{doc_blocks, fields_eval, report};
use hexgait_cli::commands::argv::{Argv, ToArgv};

/// Name of the main job's held-out evaluation in the run folder (and with candidates,
/// `eval-fields-candidates-M.json`).
pub const FIELDS_EVAL_FILE: &str = "eval-fields.json";
/// Prefix of the main job's held-out evaluation with candidate steps.
pub const FIELDS_CANDIDATES_PREFIX: &str = "eval-fields-candidates-";
/// Candidate steps a step of the main job's second evaluation unless `--candidates` says (with
/// the stochastic policy; 1 with the deterministic one, whose draws do not differ).
pub const DEFAULT_CANDIDATES: usize = 4;

/// The main job on one machine: train Hybrid-MASAC on the default field (E3, 150 piles), evaluate
/// it and both A* baselines, write the report. Rerunning continues or reuses what is there.
#[derive(Args, Clone, Debug, PartialEq)]
pub struct RunArgs {
    #[command(flatten)]
    field: FieldArgs,
    #[command(flatten)]
    pairs: PairArgs,
    /// Weights the evaluation after training plays, and the report shows: current (the policy
    /// as trained), averaged (its Polyak average) or slow-averaged (`sac.slow_average_tau`;
    /// docs/decisions.md). Default: the run's `train.eval_weights` (current);
    /// `scripts/run.sh` passes slow-averaged. Another choice on a finished run evaluates it
    /// again without training.
    #[arg(long, value_parser = parse_weights)]
    weights: Option<EvalWeights>,
    /// Also evaluate trying this many candidate steps a step, the first the TFM accepts
    /// played (beyond the paper; docs/decisions.md), into `RUN/eval-candidates-M.json` and a
    /// variant of its own in the report. 1: the paper's game only. `eval.json` is always the
    /// paper's game. Default 4 (1 with `--policy deterministic`, whose draws do not differ).
    #[arg(long)]
    candidates: Option<usize>,
    /// Training budget [minutes].
    #[arg(long, default_value_t = 30.0)]
    minutes: f64,
    /// Train through the service with this many actor processes (`hexgait up`: the learner
    /// and the actors as processes on 127.0.0.1); 0 trains in this process (`hexgait train`).
    #[arg(long, default_value_t = 1)]
    actors: usize,
    /// With --actors: TFM worker processes the actors share over iceoryx2 (0: threads).
    #[arg(long, default_value_t = 2)]
    tfm_workers: u32,
    /// Output folder for report.md, metrics.json, astar.json, the run folder and the pictures.
    #[arg(long, default_value = "out")]
    out: PathBuf,
    #[command(flatten)]
    game: GameOverrides,
    /// Serve the live view of the training on PORT of 127.0.0.1 (or HOST:PORT).
    #[arg(long, value_name = "PORT", value_parser = crate::dashboard::parse_listen)]
    dashboard: Option<std::net::SocketAddr>,
    /// Also evaluate on this many held-out fields of the kind (the reporting set,
    /// docs/results/protocol.md), A*-Free and A*-Tripod on the same pairs, into
    /// `RUN/eval-fields.json` (and with candidates `eval-fields-candidates-M.json`). 0: none.
    #[arg(long, default_value_t = 20)]
    eval_fields: usize,
    /// Seed of the first held-out field.
    #[arg(long, default_value_t = crate::protocol::REPORT_FIELD_SEED)]
    eval_field_seed: u64,
    /// Pairs on each held-out field.
    #[arg(long, default_value_t = 100)]
    eval_pairs: usize,
    /// Seed of the held-out pairs.
    #[arg(long, default_value_t = crate::protocol::REPORT_PAIR_SEED)]
    eval_pair_seed: u64,
    /// Table 1 on held-out fields: evaluate on this many fields (from --eval-field-seed,
    /// --eval-pairs pairs each) of each of the paper's nine environments (E1-E3 with 300,
    /// 200, 150 piles), one try a step, A*-Free beside, into `RUN/table1/`. 0: none.
    #[arg(long, default_value_t = 10)]
    table1_fields: usize,
    /// Leave `search` (and so `auto`) out of the held-out evaluation (by default it plans the
    /// one-try file's pairs too, with its default settings).
    #[arg(long)]
    eval_no_search: bool,
    /// A*-Free once more on an N x N grid on the held-out pairs (the strongest classical planner
    /// beside the paper's 20 x 20). 0: none.
    #[arg(long, default_value_t = 80)]
    eval_astar_fine_grid: usize,
}

impl RunArgs {
    /// Its `--obs` and `--foothold`.
    pub fn game(&self) -> GameOverrides {
        self.game
    }

    /// Runs the main job with `cfg` (`config`: its `--config` file, passed on to the service's
    /// roles) and prints the table of methods.
    pub fn run(self, cfg: &ModelConfig, config: Option<&Path>) -> Result<()> {
        let out = self.out.clone();
        let reports = MainJob::new(cfg, self, config)?
            .run()
            .with_context(|| format!("main job into {}", out.display()))?;
        println!(
            "{:<10} {:>7} {:>6} {:>12}",
            "method", "AES", "ASR", "s/pair"
        );
        for r in &reports {
            println!(
                "{:<10} {:>7.3} {:>5.0}% {:>12.3}",
                r.method,
                r.summary.aes,
                100.0 * r.summary.asr,
                r.mean_plan_seconds
            );
        }
        println!("report: {}", out.join("report.md").display());
        Ok(())
    }
}

impl ToArgv for RunArgs {
    fn to_argv(&self) -> Vec<OsString> {
        let Self {
            field,
            pairs,
            weights,
            candidates,
            minutes,
            actors,
            tfm_workers,
            out,
            game,
            dashboard,
            eval_fields,
            eval_field_seed,
            eval_pairs,
            eval_pair_seed,
            table1_fields,
            eval_no_search,
            eval_astar_fine_grid,
        } = self;
        Argv::default()
            .extend(field)
            .extend(pairs)
            .opt("--weights", weights.map(EvalWeights::name))
            .opt("--candidates", *candidates)
            .value("--minutes", minutes)
            .value("--actors", actors)
            .value("--tfm-workers", tfm_workers)
            .path("--out", out)
            .extend(game)
            .opt("--dashboard", *dashboard)
            .value("--eval-fields", eval_fields)
            .value("--eval-field-seed", eval_field_seed)
            .value("--eval-pairs", eval_pairs)
            .value("--eval-pair-seed", eval_pair_seed)
            .value("--table1-fields", table1_fields)
            .switch("--eval-no-search", *eval_no_search)
            .value("--eval-astar-fine-grid", eval_astar_fine_grid)
            .finish()
    }
}

/// `hexgait run`: the main job on one machine, its flags checked and resolved. Both A*
/// baselines on the field (E3, 150 piles by default) into `DIR/astar.json`; Hybrid-MASAC trained
/// for `--minutes` into `DIR/hybrid-masac-<env>-<piles>-s<seed>` (`-f<field seed>-s<seed>` when
/// the field seed differs from the run's; `-local` or `-sectors` added for those observations,
/// `-reachable` for that foothold rule) and evaluated; `DIR/report.md` with the figures;
/// `DIR/metrics.json` with the headline numbers for other tools (see `docs/cli.md`). The
/// evaluation plays `--weights` (default: the run's `train.eval_weights`, the trained policy).
/// With candidates above 1 the run is also evaluated trying that many candidate steps a step
/// (beyond the paper; docs/decisions.md) into `RUN/eval-candidates-M.json`, a variant of its own
/// in the report; `eval.json` is always the paper's game.
///
/// Rerunning is safe: A* results and a finished run are reused, an unfinished run is resumed for
/// the minutes it still has, and a finished run whose evaluation was of other pairs, another
/// policy or other weights is evaluated again (not trained again).
pub struct MainJob<'a> {
    cfg: &'a ModelConfig,
    /// The flags, `--candidates` resolved.
    args: RunArgs,
    /// The field or family.
    spec: FieldSpec,
    /// The run's seed.
    seed: u64,
    /// The `--config` file, passed on to the service's roles.
    config: Option<PathBuf>,
}

impl<'a> MainJob<'a> {
    /// Checks the flags (every refusal before anything is written) and resolves them.
    pub fn new(cfg: &'a ModelConfig, mut args: RunArgs, config: Option<&Path>) -> Result<Self> {
        let policy = args.pairs.policy;
        positive("eval-pairs", args.eval_pairs)?;
        positive("pairs", args.pairs.pairs)?;
        let candidates = match (args.candidates, policy) {
            (Some(m), _) => m,
            (None, EvalPolicy::Stochastic) => DEFAULT_CANDIDATES,
            (None, EvalPolicy::Deterministic) => 1,
        };
        candidates_flag(candidates, policy)?;
        args.candidates = Some(candidates);
        positive_minutes(args.minutes)?;
        if args.eval_astar_fine_grid > 0 {
            hexgait_core::astar::AstarParams {
                grid: args.eval_astar_fine_grid,
                ..Default::default()
            }
            .validate()
            .context("--eval-astar-fine-grid")?;
        }
        tfm_worker_count(args.tfm_workers)?;
        let spec = args.field.spec()?;
        if let Some(f) = spec.family() {
            f.validate()?;
            let below = crate::protocol::TRAIN_SEEDS_BELOW;
            if f.seeds().end > below {
                bail!(
                    "the training family {} reaches seed {below} or above, the tuning and reporting fields (docs/results/protocol.md): lower --field-seed or --fields",
                    f.label()
                );
            }
        }
        Ok(Self {
            cfg,
            seed: args.field.run_seed(),
            args,
            spec,
            config: config.map(Path::to_path_buf),
        })
    }

    /// Candidate steps a step of the second evaluation (1: none), resolved by [`Self::new`].
    fn candidates(&self) -> usize {
        self.args.candidates.unwrap_or(1)
    }

    /// Every stage in turn; the A* reports of the run's field.
    pub fn run(&self) -> Result<Vec<AstarReport>> {
        let out = &self.args.out;
        std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
        let terrain = hexgait_cli::field(self.cfg, &self.spec)?;
        let astar = self.astar(&terrain)?;
        let run = self.run_dir(&terrain);
        let eval_path = run.join(learn::EVAL_FILE);
        // Training is finished once the evaluation is written.
        if !eval_path.exists() {
            self.train(&run)?;
        }
        let want = match self.args.weights {
            Some(w) => w,
            None => read_checkpoint_meta(&run)?.agent.train.eval_weights,
        };
        let with_candidates = self.evaluate(&run, want)?;
        let updates = read_checkpoint_meta(&run)?.counters.updates;
        let fields_evals = self.held_out(&run, want, updates)?;
        self.table1(&run, want, updates)?;
        self.report(&run, want, &astar, &with_candidates, &fields_evals)?;
        Ok(astar)
    }

    /// Stage 1: A*-Tripod and A*-Free on the run's field into `DIR/astar.json`, and its picture.
    fn astar(&self, terrain: &Terrain) -> Result<Vec<AstarReport>> {
        let mut reports = Vec::new();
        for mode in [GaitMode::Tripod, GaitMode::Free] {
            reports.push(hexgait_cli::run_astar(
                self.cfg,
                terrain,
                mode,
                self.args.pairs.pairs,
                self.args.pairs.pair_seed,
                ProgressView::Bar,
                hexgait_cli::EdgeCache::Warm,
            )?);
        }
        let out = &self.args.out;
        write_atomic(
            &out.join("astar.json"),
            serde_json::to_string_pretty(&reports)?.as_bytes(),
        )?;
        hexgait_cli::draw::terrain_svg(terrain, &out.join("terrain.svg"))?;
        Ok(reports)
    }

    /// The run folder: named by the method, the field (or family), the seeds, and the
    /// observation and foothold rule where they are not the paper's.
    fn run_dir(&self, terrain: &Terrain) -> PathBuf {
        let (spec, seed, game) = (&self.spec, self.seed, &self.cfg.game);
        let seeds = if spec.seed == seed {
            format!("s{seed}")
        } else {
            format!("f{}-s{seed}", spec.seed)
        };
        let obs = match game.observation {
            hexgait_core::game::ObservationMode::Paper => "",
            hexgait_core::game::ObservationMode::Local => "-local",
            hexgait_core::game::ObservationMode::Sectors => "-sectors",
        };
        let foothold = match game.foothold {
            hexgait_core::game::FootholdRule::Nearest => "",
            hexgait_core::game::FootholdRule::Reachable => "-reachable",
        };
        let name = match spec.family() {
            Some(f) => format!(
                "hybrid-masac-{}-{}-fields{}-{seeds}{obs}{foothold}",
                if f.is_mixed() {
                    "mixed".to_string()
                } else {
                    spec.env.to_string()
                },
                spec.piles,
                f.count,
            ),
            None => format!(
                "hybrid-masac-{}-{}-{seeds}{obs}{foothold}",
                terrain.kind(),
                terrain.piles().len(),
            ),
        };
        self.args.out.join(name)
    }

    /// Stage 2: trains (or resumes for the minutes left) in this process, or through the
    /// service with `--actors N` (`hexgait up`'s cluster: the learner and actors as processes).
    fn train(&self, run: &Path) -> Result<()> {
        let cfg = self.cfg;
        let resume = run.join(CHECKPOINT_FILE).exists();
        let minutes = self.args.minutes;
        let left = if resume {
            let meta = read_checkpoint_meta(run)?;
            (minutes * 60.0 - meta.counters.train_secs).max(1.0)
        } else {
            minutes * 60.0
        };
        let job = TrainJob {
            method: hexgait_agents::Method::HybridMasac,
            field: self.spec.clone(),
            seed: self.seed,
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
            out: run.to_path_buf(),
            resume,
            init: None,
            agent: None,
            // Evaluated after, the same way for both paths.
            pairs: 0,
            pair_seed: self.args.pairs.pair_seed,
            policy: self.args.pairs.policy,
            progress: true,
            dashboard: self.args.dashboard,
        };
        if self.args.actors == 0 {
            learn::train(cfg, &job)?;
            return Ok(());
        }
        super::up::Cluster::run(&super::up::ClusterPlan {
            run: TrainJob {
                progress: false,
                ..job
            },
            config: self.config.clone(),
            actors: self.args.actors,
            listen: "127.0.0.1:0".parse().expect("a valid address"),
            envs: super::up::DEFAULT_ENVS,
            batch: super::up::DEFAULT_BATCH,
            tfm_threads: 1,
            tfm_workers: self.args.tfm_workers,
            token: None,
            read_token: None,
        })
    }

    /// Stage 3: the paper's game on the run's field (`eval.json`), and with candidates that
    /// evaluation too, each unless already of these pairs, policy and weights; the files of
    /// candidate steps of this job (only they stay in the run folder).
    fn evaluate(&self, run: &Path, want: EvalWeights) -> Result<Vec<PathBuf>> {
        let PairArgs {
            pairs,
            pair_seed,
            policy,
        } = self.args.pairs;
        let mut evals = vec![(run.join(learn::EVAL_FILE), 1)];
        if self.candidates() > 1 {
            let name = format!("{}{}.json", report::CANDIDATES_PREFIX, self.candidates());
            evals.push((run.join(name), self.candidates()));
        }
        for (path, m) in &evals {
            let (path, m) = (path.as_path(), *m);
            let current = path.exists() && {
                let r: EvalReport = report::read_json(path)?;
                r.summary.episodes == pairs
                    && r.pair_seed == pair_seed
                    && r.policy == policy
                    && r.weights == want
                    && r.candidates == m
            };
            if !current {
                let r = learn::eval_checkpoint(run, None, pairs, pair_seed, policy, m, Some(want))?;
                write_atomic(path, serde_json::to_string(&r)?.as_bytes())?;
                println!("{}", learn::eval_line(&r));
            }
        }
        // One file of candidate steps in the run folder, this job's: older ones (another M, or
        // from before `--candidates 1`) would stand in the report beside it.
        let with_candidates: Vec<PathBuf> = evals.into_iter().skip(1).map(|e| e.0).collect();
        remove_others(run, report::CANDIDATES_PREFIX, &with_candidates)?;
        Ok(with_candidates)
    }

    /// Stage 4: the held-out fields, with A* on the same pairs: the one-try figure (with
    /// `search`, `auto` and the fine grid beside it), and with candidates; the files written.
    fn held_out(&self, run: &Path, want: EvalWeights, updates: u64) -> Result<Vec<PathBuf>> {
        let a = &self.args;
        let mut fields_evals = Vec::new();
        if a.eval_fields > 0 {
            let family = FieldFamily::of_kind(
                self.spec.env,
                self.spec.piles,
                a.eval_field_seed,
                a.eval_fields,
            );
            let mut tries = vec![(run.join(FIELDS_EVAL_FILE), 1)];
            if self.candidates() > 1 {
                tries.push((
                    run.join(format!(
                        "{FIELDS_CANDIDATES_PREFIX}{}.json",
                        self.candidates()
                    )),
                    self.candidates(),
                ));
            }
            for (path, m) in tries {
                // `search` and the fine grid once, beside the paper's game.
                let first = m == 1;
                let args = fields_eval::FieldsEvalArgs {
                    family: family.clone(),
                    pairs: a.eval_pairs,
                    pair_seed: a.eval_pair_seed,
                    policy: a.pairs.policy,
                    candidates: m,
                    weights: Some(want),
                    astar: true,
                    search: (first && !a.eval_no_search)
                        .then(hexgait_agents::search::SearchParams::default),
                    astar_fine_grid: (first && a.eval_astar_fine_grid > 0)
                        .then_some(a.eval_astar_fine_grid),
                    progress: true,
                };
                eval_fields_unless_current(run, &path, &args, updates)?;
                fields_evals.push(path);
            }
        }
        // As with `eval-candidates-*`: only this job's file of candidate steps stays.
        remove_others(run, FIELDS_CANDIDATES_PREFIX, &fields_evals)?;
        Ok(fields_evals)
    }

    /// Stage 5: Table 1 on held-out fields: the first `--table1-fields` of the reporting set in
    /// each of the paper's nine environments, one try a step. None: an earlier job's go too, as
    /// with `eval-candidates-*`, so that the report shows this job's alone.
    fn table1(&self, run: &Path, want: EvalWeights, updates: u64) -> Result<()> {
        let a = &self.args;
        let dir = run.join(report::TABLE1_DIR);
        if a.table1_fields == 0 {
            if dir.is_dir() {
                std::fs::remove_dir_all(&dir)
                    .with_context(|| format!("removing {}", dir.display()))?;
            }
            return Ok(());
        }
        std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
        for (kind, piles) in report::TABLE1_ENVS {
            let args = fields_eval::FieldsEvalArgs {
                family: FieldFamily::of_kind(kind, piles, a.eval_field_seed, a.table1_fields),
                pairs: a.eval_pairs,
                pair_seed: a.eval_pair_seed,
                policy: a.pairs.policy,
                candidates: 1,
                weights: Some(want),
                astar: true,
                search: None,
                astar_fine_grid: None,
                progress: false,
            };
            let path = dir.join(format!("{kind}-{piles}.json"));
            eval_fields_unless_current(run, &path, &args, updates)?;
        }
        Ok(())
    }

    /// The command line that gives this job again, every setting resolved (the field, the
    /// observation and foothold rule, the candidates, the weights played).
    pub fn command_line(&self, want: EvalWeights) -> String {
        let resolved = RunArgs {
            field: FieldArgs::of_spec(&self.spec, self.seed),
            weights: Some(want),
            game: GameOverrides {
                obs: Some(self.cfg.game.observation),
                foothold: Some(self.cfg.game.foothold),
            },
            ..self.args.clone()
        };
        let argv = resolved.to_argv();
        let words = std::iter::once("hexgait run".into()).chain(argv.iter().map(|w| {
            let w = w.to_string_lossy();
            shlex::try_quote(&w).map_or_else(|_| w.to_string(), |q| q.into_owned())
        }));
        words.collect::<Vec<String>>().join(" ")
    }

    /// Stage 6: `DIR/report.md` (the held-out figures first) and `DIR/metrics.json`.
    fn report(
        &self,
        run: &Path,
        want: EvalWeights,
        astar: &[AstarReport],
        with_candidates: &[PathBuf],
        fields_evals: &[PathBuf],
    ) -> Result<()> {
        let out = &self.args.out;
        let runs = report::collect_runs(std::slice::from_ref(&run.to_path_buf()))?;
        let report_md = out.join("report.md");
        let astar_json = out.join("astar.json");
        report::write_report(
            &runs,
            std::slice::from_ref(&astar_json),
            &report_md,
            &self.command_line(want),
        )?;
        if !fields_evals.is_empty() {
            held_out_first(&report_md, fields_evals)?;
        }
        write_metrics(out, run, with_candidates, astar, fields_evals)
    }
}

/// Removes the files of `dir` named `prefix*.json` that are not in `keep`.
fn remove_others(dir: &Path, prefix: &str, keep: &[PathBuf]) -> Result<()> {
    for p in report::prefixed_json(dir, prefix)? {
        if !keep.contains(&p) {
            std::fs::remove_file(&p).with_context(|| format!("removing {}", p.display()))?;
        }
    }
    Ok(())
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
        let e: fields_eval::record::FieldsEval = report::read_json(path)?;
        if e.family == a.family
            && e.pairs == a.pairs
            && e.pair_seed == a.pair_seed
            && e.policy == a.policy
            && Some(e.weights) == a.weights
            && e.candidates == a.candidates
            && e.trained_updates == updates
            && e.search_params == a.search
            && e.astar_fine_grid == a.astar_fine_grid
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
    println!("{}", fields_eval::record::fields_eval_line(&e));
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
        let e: fields_eval::record::FieldsEval = report::read_json(p)?;
        head += &format!(
            "## `{}`\n\n",
            p.file_name().and_then(|n| n.to_str()).unwrap_or("")
        );
        head += &doc_blocks::views::render_fields_eval(&e, "summary")?;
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
    let summary = |p: &Path| -> Result<EvalReport> {
        let mut e: EvalReport = report::read_json(p)?;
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
            .map(|p| report::read_json::<fields_eval::record::FieldsEval>(p))
            .collect::<Result<Vec<_>>>()?,
    });
    Ok(write_atomic(
        &out_dir.join("metrics.json"),
        serde_json::to_string_pretty(&metrics)?.as_bytes(),
    )?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use hexgait_cli::commands::argv::parse_back;

    fn flags(extra: &[&str]) -> RunArgs {
        let argv: Vec<OsString> = extra.iter().map(OsString::from).collect();
        parse_back::<RunArgs>(&argv)
    }

    #[test]
    fn the_reports_command_line_gives_the_same_job_every_setting_resolved() {
        let cfg = ModelConfig::default();
        let given = flags(&[
            "--piles",
            "120",
            "--field-seed",
            "9",
            "--minutes",
            "2.5",
            "--actors",
            "0",
            "--eval-no-search",
            "--out",
            "runs/a b",
        ]);
        let job = MainJob::new(&cfg, given.clone(), None).unwrap();
        let line = job.command_line(EvalWeights::SlowAveraged);
        let words = shlex::split(&line).expect("a line a shell reads");
        assert_eq!(&words[..2], ["hexgait", "run"], "{line}");
        let argv: Vec<OsString> = words[2..].iter().map(OsString::from).collect();
        let again = parse_back::<RunArgs>(&argv);
        // Every setting stands on the line, resolved: the same job, with nothing left to a
        // default that could change.
        assert_eq!(again.out, PathBuf::from("runs/a b"));
        assert_eq!(again.weights, Some(EvalWeights::SlowAveraged));
        assert_eq!(again.candidates, Some(DEFAULT_CANDIDATES));
        let spec = |f: &FieldArgs| format!("{:?}", f.spec().unwrap());
        assert_eq!(spec(&again.field), spec(&given.field));
        assert_eq!(again.field.run_seed(), given.field.run_seed());
        assert!(again.field.env.is_some() && again.field.piles == Some(120));
        assert_eq!(again.game.obs, Some(cfg.game.observation));
        assert_eq!(again.game.foothold, Some(cfg.game.foothold));
        let rest = RunArgs {
            field: given.field.clone(),
            weights: None,
            candidates: None,
            game: given.game,
            ..again
        };
        assert_eq!(rest, given);
    }

    #[test]
    fn a_training_family_into_the_tuning_fields_is_refused_before_anything_is_written() {
        let cfg = ModelConfig::default();
        let dir = std::env::temp_dir().join(format!("hexgait-main-job-{}", std::process::id()));
        let out = dir.to_string_lossy().into_owned();
        let given = flags(&["--fields", "30", "--field-seed", "19990", "--out", &out]);
        let err = MainJob::new(&cfg, given, None).err().expect("refused");
        assert!(
            format!("{err:#}").contains("tuning and reporting fields"),
            "{err:#}"
        );
        assert!(!dir.exists());
    }
}
