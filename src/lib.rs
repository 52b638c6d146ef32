//! # hexgait
//!
//! The user-facing command line of hexgait: what each subcommand does lives here so that tests can
//! call it; `full.rs` (the `hexgait-full` binary) only parses flags and dispatches, and
//! `main.rs` (the `hexgait` binary) runs the commands that need no libtorch itself
//! ([`hexgait_cli::front`]) and hands the rest to `hexgait-full`. The model itself is in `hexgait-core`.
//!
//! Output formats are documented in `docs/cli.md`.

pub mod charts;
pub mod commands;
pub mod dashboard;
pub mod fields_eval;
pub mod figures;
pub mod learn;
pub mod report;
pub mod role;
pub mod service;
pub mod supervisor;
pub mod token;

// The commands that need no libtorch are in `hexgait-cli` (the `hexgait` binary runs them
// without loading libtorch); the rest of this crate names them as before.
pub use hexgait_cli::{
    config_json, draw, errln, field, load_config, outln, positive, process, read_token, run_astar,
    tfm_check, tfm_sample, AstarReport, EdgeCache, EnvChoice, FieldSpec, ProgressView, Provenance,
};

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use hexgait_agents::train::write_atomic;
use hexgait_core::tfm::GaitMode;
use hexgait_core::ModelConfig;

/// The reporting set's first E3 field seed and pair seed (docs/results/protocol.md): fields
/// `REPORT_FIELD_SEED..REPORT_FIELD_SEED + 100` and pair seed [`REPORT_PAIR_SEED`] are for
/// reported figures only; no setting is chosen on them and no training family reaches them.
pub const REPORT_FIELD_SEED: u64 = 30_001;
/// The reporting set's pair seed.
pub const REPORT_PAIR_SEED: u64 = 21;
/// The tuning set's first field seed (A/B choices of settings, pair seed 11;
/// docs/results/protocol.md).
pub const TUNE_FIELD_SEED: u64 = 20_001;
/// Training families stay below the tuning set's first seed, so that neither set shares a
/// layout with them.
pub const TRAIN_SEEDS_BELOW: u64 = TUNE_FIELD_SEED;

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
    /// Run `search` (its default settings) on the one-try file's pairs too, and with A*
    /// `auto` (search, then A*-Free).
    pub search: bool,
    /// Run A*-Free on an `N x N` grid too on the one-try file's pairs (the strongest classical
    /// planner beside the paper's 20 x 20).
    pub astar_fine_grid: Option<usize>,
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
            hexgait_cli::EdgeCache::Warm,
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
            // `search` and the fine grid once, beside the paper's game.
            let first = m == 1;
            let args = fields_eval::FieldsEvalArgs {
                family: family.clone(),
                pairs: held_out.pairs,
                pair_seed: held_out.pair_seed,
                policy,
                candidates: m,
                weights: Some(want),
                astar: true,
                search: (first && held_out.search)
                    .then(hexgait_agents::search::SearchParams::default),
                astar_fine_grid: held_out.astar_fine_grid.filter(|_| first),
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
                    search: None,
                    astar_fine_grid: None,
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
        "hexgait run --env {} --piles {} --seed {seed} --field-seed {}{family_flags} --eval-fields {} --eval-field-seed {} --eval-pairs {} --eval-pair-seed {} --table1-fields {}{} --eval-astar-fine-grid {} --pairs {pairs} --pair-seed {pair_seed} --policy {} --weights {} --candidates {candidates} --minutes {minutes}{actors} --obs {} --foothold {} --out {}",
        spec.env, spec.piles, spec.seed, held_out.fields, held_out.first_seed, held_out.pairs, held_out.pair_seed, held_out.table1_fields, if held_out.search { "" } else { " --eval-no-search" }, held_out.astar_fine_grid.unwrap_or(0), policy.name(), want.name(), cfg.game.observation.name(), cfg.game.foothold.name(), out_dir.display()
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
