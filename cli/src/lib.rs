//! # hexgait-cli
//!
//! The commands of the `hexgait` command line that need no libtorch: fields (`terrain`), the
//! transition feasibility model on JSON lines (`tfm`), A* (`astar`), questions to a running server
//! (`plan`, `status`, `health`), the model configuration (`config`) and the TFM worker role. The
//! `hexgait` binary runs these itself, in a few milliseconds, and hands every other command to
//! `hexgait-full`, the binary that links libtorch ([`front`]). The `hexgait` package builds both
//! and calls the same code from here, so each command exists once.
//!
//! Output formats are documented in `docs/cli.md`.

pub mod client;
pub mod commands;
pub mod draw;
pub mod front;
pub mod process;

use std::io::{BufRead, Write};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use anyhow::{bail, Context, Result};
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
    /// Each pair's planning time [s], in the order of `results`.
    #[serde(skip)]
    pub plan_seconds: Vec<f64>,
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

/// How A* keeps what it learned of a field between the pairs of one evaluation.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EdgeCache {
    /// One planner for every pair: a pair reuses the edges earlier pairs checked (what a
    /// long-lived planner on one field does).
    Warm,
    /// A new planner for each pair: each plan pays for every edge it checks (a user's first
    /// query on a field; what the `Plan` RPC does, each request bringing its field). The plans
    /// are the same either way; only the time and the solves differ.
    Cold,
}

/// Runs A* with one gait on `pairs` seeded pairs.
pub fn run_astar(
    cfg: &ModelConfig,
    terrain: &Terrain,
    mode: GaitMode,
    pairs: usize,
    pair_seed: u64,
    progress: ProgressView,
    cache: EdgeCache,
) -> Result<AstarReport> {
    let tfm = cfg.build_tfm(GaitMode::Free)?;
    let starts = evaluation_pairs(&tfm, terrain, &cfg.game, pairs, pair_seed)?;
    let new_planner = || Planner::new(tfm.with_mode(mode), terrain, cfg.game.clone(), &cfg.astar);
    let mut planner = new_planner()?;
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
        if cache == EdgeCache::Cold {
            planner = new_planner()?;
        }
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
        plan_seconds: times,
        results,
        starts,
    })
}

/// Fails with a clear message when a count flag is zero.
pub fn positive(name: &str, v: usize) -> Result<usize> {
    if v == 0 {
        bail!("--{name} must be at least 1");
    }
    Ok(v)
}

/// The read token of a flag or `HEXGAIT_READ_TOKEN`; an empty one is none (a compose file passes
/// `HEXGAIT_READ_TOKEN=` when it is not set).
pub fn read_token(given: Option<String>) -> Option<String> {
    given.filter(|t| !t.is_empty())
}

/// Where a result came from: the commit of the working tree the command ran in and the command
/// line, recorded in every result JSON.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, serde::Deserialize)]
pub struct Provenance {
    /// `git rev-parse --short HEAD` of the current folder, `-dirty` when tracked files differ
    /// from it; `None` outside a git checkout (or without git).
    pub commit: Option<String>,
    /// The command line, its words joined by spaces.
    pub command: String,
}

impl Provenance {
    /// This process's.
    pub fn here() -> Self {
        let git = |args: &[&str]| {
            std::process::Command::new("git")
                .args(args)
                .stderr(std::process::Stdio::null())
                .output()
                .ok()
                .filter(|o| o.status.success())
                .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
        };
        let commit = git(&["rev-parse", "--short", "HEAD"]).map(|c| {
            match git(&["status", "--porcelain", "--untracked-files=no"]) {
                Some(s) if s.is_empty() => c,
                _ => format!("{c}-dirty"),
            }
        });
        Self {
            commit,
            command: std::env::args().collect::<Vec<_>>().join(" "),
        }
    }
}
