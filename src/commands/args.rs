//! Flag groups and value parsers that several subcommands share.

use std::path::PathBuf;

use anyhow::Result;
use clap::Args;
use hexgait::{positive, EnvChoice, FieldSpec};
use hexgait_agents::rollout::{EvalPolicy, EvalWeights};
use hexgait_core::game::{FootholdRule, ObservationMode};
use hexgait_core::terrain::EnvKind;
use hexgait_core::ModelConfig;

#[derive(Args, Clone)]
pub struct FieldArgs {
    /// Environment: e1 (flat), e2 (random heights), e3 (stairs) [default: e3]; with --fields
    /// also mixed (E1, E2 and E3 in turn).
    #[arg(long, value_parser = EnvChoice::parse)]
    env: Option<EnvChoice>,
    /// Train over a family of this many fields (train, learner, up, run): field i has seed
    /// --field-seed + i (kinds in turn with --env mixed), and each episode plays a field drawn
    /// from the family (docs/results/protocol.md gives the seed ranges) [default: 1, one field].
    #[arg(long)]
    fields: Option<usize>,
    /// Number of piles [default: 150].
    #[arg(long)]
    piles: Option<usize>,
    /// Seed [default: 1]: of the field, and with `train` also of the run (networks, episode
    /// starts, warm-up, minibatches).
    #[arg(long)]
    seed: Option<u64>,
    /// Seed of the field when it differs from --seed, so several training seeds share one field.
    #[arg(long)]
    field_seed: Option<u64>,
    /// A terrain JSON file (as `hexgait terrain --json` writes) instead of a generated field.
    #[arg(long, value_name = "FILE")]
    terrain: Option<PathBuf>,
}

impl FieldArgs {
    /// The field or family given (train, learner, up, run).
    pub fn spec(&self) -> Result<FieldSpec> {
        let piles = positive("piles", self.piles.unwrap_or(150))?;
        let fields = positive("fields", self.fields.unwrap_or(1))?;
        let mixed = self.env == Some(EnvChoice::Mixed);
        if mixed && self.fields.is_none() {
            anyhow::bail!("--env mixed is a family of fields: give --fields N (3 or more)");
        }
        if (fields > 1 || mixed) && self.terrain.is_some() {
            anyhow::bail!("--terrain names one field: it excludes --fields and --env mixed");
        }
        Ok(FieldSpec {
            env: match self.env {
                Some(EnvChoice::One(k)) => k,
                Some(EnvChoice::Mixed) => EnvKind::E1,
                None => EnvKind::E3,
            },
            piles,
            seed: self.field_seed.unwrap_or(self.run_seed()),
            file: self.terrain.clone(),
            fields,
            mixed,
        })
    }

    /// One field (terrain, tfm sample, astar, serve, plan): --fields and --env mixed refused.
    pub fn one_field(&self) -> Result<FieldSpec> {
        if self.fields.is_some() || self.env == Some(EnvChoice::Mixed) {
            anyhow::bail!(
                "this command takes one field: drop --fields and --env mixed (they are for train, learner, up and run)"
            );
        }
        self.spec()
    }

    /// The run's seed (`--seed`, default 1).
    pub fn run_seed(&self) -> u64 {
        self.seed.unwrap_or(1)
    }

    /// What was given on the command line, for `--resume` to hold against the checkpoint.
    fn given(&self) -> hexgait::learn::GivenField {
        hexgait::learn::GivenField {
            env: match self.env {
                Some(EnvChoice::One(k)) => Some(k),
                _ => None,
            },
            fields: self.fields,
            mixed: self.env == Some(EnvChoice::Mixed),
            piles: self.piles,
            seed: self.seed,
            field_seed: self.field_seed,
            terrain: self.terrain.clone(),
        }
    }
}

/// What names a training run: `train`, `learner` and `up` take the same flags.
#[derive(Args, Clone)]
pub struct RunFlags {
    /// hybrid-masac, masac, sac-free, sac-tripod or hfg-drl [default: hybrid-masac].
    #[arg(long)]
    method: Option<String>,
    #[command(flatten)]
    field: FieldArgs,
    /// Run folder: checkpoint.json, weights, curve.json (and eval.json after `train`; replay/
    /// and spool/ of the service).
    #[arg(long)]
    out: PathBuf,
    /// Continue the run saved in --out (flags that would change it are refused).
    #[arg(long)]
    resume: bool,
    /// Learner and schedule parameters (JSON, any subset of `hexgait agent-config`).
    #[arg(long, value_name = "FILE")]
    agent_config: Option<PathBuf>,
    /// What each leg agent observes: paper (eq. 12, the default), local (eq. 12 and the piles
    /// nearest each foot, nearest first) or sectors (eq. 12 and the nearest pile in each
    /// direction from each foot; docs/decisions.md). Sets `game.observation` of the model
    /// configuration.
    #[arg(long, value_name = "MODE", value_parser = hexgait_core::game::ObservationMode::parse)]
    obs: Option<hexgait_core::game::ObservationMode>,
    /// Which pile a swing foot lands on: nearest (the paper, the default: the pile nearest the
    /// aimed point) or reachable (the nearest of `game.foothold_candidates` piles inside the
    /// leg's workspace; beyond the paper, docs/decisions.md). Sets `game.foothold` of the model
    /// configuration.
    #[arg(long, value_name = "RULE", value_parser = hexgait_core::game::FootholdRule::parse)]
    foothold: Option<hexgait_core::game::FootholdRule>,
    /// Serve the live view (web page: curves, counters, the newest evaluation plan) on PORT of
    /// 127.0.0.1, or on HOST:PORT; port 0 picks a free one. Off unless given.
    #[arg(long, value_name = "PORT", value_parser = hexgait::dashboard::parse_listen)]
    dashboard: Option<std::net::SocketAddr>,
}

impl RunFlags {
    /// The run as `hexgait::learn::train` takes it, with no evaluation and no progress bar.
    pub fn train_args(
        self,
        model_config: bool,
        budget: hexgait_agents::train::Budget,
    ) -> Result<hexgait::learn::TrainArgs> {
        let given_method = self
            .method
            .as_deref()
            .map(hexgait_agents::Method::parse)
            .transpose()?;
        Ok(hexgait::learn::TrainArgs {
            method: given_method.unwrap_or(hexgait_agents::Method::HybridMasac),
            field: self.field.spec()?,
            seed: self.field.run_seed(),
            given: hexgait::learn::Given {
                method: given_method,
                field: self.field.given(),
                model_config,
                obs: self.obs,
                foothold: self.foothold,
            },
            budget,
            out: self.out,
            resume: self.resume,
            init: None,
            agent: self.agent_config,
            pairs: 0,
            pair_seed: 0,
            policy: EvalPolicy::Stochastic,
            progress: false,
            dashboard: self.dashboard,
        })
    }

    /// Its `--obs` and `--foothold`.
    pub fn game(&self) -> GameOverrides {
        GameOverrides {
            obs: self.obs,
            foothold: self.foothold,
        }
    }
}

/// The `--obs` and `--foothold` of train, learner, up and run: they set `game.observation` and
/// `game.foothold` of the model configuration that the command then uses.
#[derive(Clone, Copy, Default)]
pub struct GameOverrides {
    /// `--obs`.
    pub obs: Option<ObservationMode>,
    /// `--foothold`.
    pub foothold: Option<FootholdRule>,
}

impl GameOverrides {
    /// Sets what was given in `cfg.game`.
    pub fn apply(self, cfg: &mut ModelConfig) {
        if let Some(o) = self.obs {
            cfg.game.observation = o;
        }
        if let Some(f) = self.foothold {
            cfg.game.foothold = f;
        }
    }
}

#[derive(Args, Clone)]
pub struct PairArgs {
    /// Start/target pairs.
    #[arg(long, default_value_t = 100)]
    pub pairs: usize,
    /// Seed of the start/target pairs (and of a stochastic policy's draws).
    #[arg(long, default_value_t = 2)]
    pub pair_seed: u64,
    /// Policy of the evaluation: stochastic (draws, seeded) or deterministic (most likely phase,
    /// mean action). A* ignores it.
    #[arg(long, default_value = "stochastic", value_parser = parse_policy)]
    pub policy: EvalPolicy,
}

fn parse_policy(s: &str) -> std::result::Result<EvalPolicy, String> {
    EvalPolicy::parse(s).map_err(|e| e.to_string())
}

/// `--weights`: current, averaged or slow-averaged.
pub fn parse_weights(s: &str) -> std::result::Result<EvalWeights, String> {
    EvalWeights::parse(s).map_err(|e| e.to_string())
}

/// `--tfm-workers` within what one pool takes.
pub fn tfm_worker_count(n: u32) -> Result<()> {
    let max = hexgait_tfm_worker::ipc::MAX_WORKERS_NOTIFYING;
    if n as usize > max {
        anyhow::bail!("--tfm-workers must be at most {max}");
    }
    Ok(())
}
