//! Flag groups and value parsers that several subcommands share.

use std::path::PathBuf;

use std::ffi::OsString;

use crate::{positive, EnvChoice, FieldSpec};
use anyhow::Result;
use clap::Args;
use hexgait_agents::rollout::{EvalPolicy, EvalWeights};
use hexgait_core::game::{FootholdRule, ObservationMode};
use hexgait_core::terrain::EnvKind;
use hexgait_core::ModelConfig;

use super::argv::{Argv, ToArgv};

/// The field or family of fields of a command.
#[derive(Args, Clone, Debug, PartialEq)]
pub struct FieldArgs {
    /// Environment: e1 (flat), e2 (random heights), e3 (stairs) [default: e3]; with --fields
    /// also mixed (E1, E2 and E3 in turn).
    #[arg(long, value_parser = EnvChoice::parse)]
    pub env: Option<EnvChoice>,
    /// Train over a family of this many fields (train, learner, up, run): field i has seed
    /// --field-seed + i (kinds in turn with --env mixed), and each episode plays a field drawn
    /// from the family (docs/results/protocol.md gives the seed ranges) [default: 1, one field].
    #[arg(long)]
    pub fields: Option<usize>,
    /// Number of piles [default: 150].
    #[arg(long)]
    pub piles: Option<usize>,
    /// Seed [default: 1]: of the field, and with `train` also of the run (networks, episode
    /// starts, warm-up, minibatches).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Seed of the field when it differs from --seed, so several training seeds share one field.
    #[arg(long)]
    pub field_seed: Option<u64>,
    /// A terrain JSON file (as `hexgait terrain --json` writes) instead of a generated field.
    #[arg(long, value_name = "FILE")]
    pub terrain: Option<PathBuf>,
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
    fn given(&self) -> crate::learn::GivenField {
        crate::learn::GivenField {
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

impl FieldArgs {
    /// The flags that give `spec` and the run seed `seed` (each one given, none left to a
    /// default), as `hexgait up` passes a run to its learner.
    pub fn of_spec(spec: &FieldSpec, seed: u64) -> Self {
        Self {
            env: Some(if spec.mixed {
                EnvChoice::Mixed
            } else {
                EnvChoice::One(spec.env)
            }),
            fields: spec.family().map(|_| spec.fields),
            piles: Some(spec.piles),
            seed: Some(seed),
            field_seed: Some(spec.seed),
            terrain: spec.file.clone(),
        }
    }
}

impl ToArgv for FieldArgs {
    fn to_argv(&self) -> Vec<OsString> {
        let Self {
            env,
            fields,
            piles,
            seed,
            field_seed,
            terrain,
        } = self;
        Argv::default()
            .opt("--env", *env)
            .opt("--fields", *fields)
            .opt("--piles", *piles)
            .opt("--seed", *seed)
            .opt("--field-seed", *field_seed)
            .opt_path("--terrain", terrain.as_deref())
            .finish()
    }
}

/// What names a training run: `train`, `learner` and `up` take the same flags.
#[derive(Args, Clone, Debug, PartialEq)]
pub struct RunFlags {
    /// hybrid-masac, masac, sac-free, sac-tripod or hfg-drl [default: hybrid-masac].
    #[arg(long)]
    pub method: Option<String>,
    /// The field or family.
    #[command(flatten)]
    pub field: FieldArgs,
    /// Run folder: checkpoint.json, weights, curve.json (and eval.json after `train`; replay/
    /// and spool/ of the service).
    #[arg(long)]
    pub out: PathBuf,
    /// Continue the run saved in --out (flags that would change it are refused).
    #[arg(long)]
    pub resume: bool,
    /// Learner and schedule parameters (JSON, any subset of `hexgait agent-config`).
    #[arg(long, value_name = "FILE")]
    pub agent_config: Option<PathBuf>,
    /// `--obs` and `--foothold`.
    #[command(flatten)]
    pub game: GameOverrides,
    /// Serve the live view (web page: curves, counters, the newest evaluation plan) on PORT of
    /// 127.0.0.1, or on HOST:PORT; port 0 picks a free one. Off unless given.
    #[arg(long, value_name = "PORT", value_parser = crate::dashboard::parse_listen)]
    pub dashboard: Option<std::net::SocketAddr>,
}

impl RunFlags {
    /// The run as `crate::learn::train` takes it, with no evaluation and no progress bar.
    pub fn train_args(
        self,
        model_config: bool,
        budget: hexgait_agents::train::Budget,
    ) -> Result<crate::learn::TrainJob> {
        let given_method = self
            .method
            .as_deref()
            .map(hexgait_agents::Method::parse)
            .transpose()?;
        Ok(crate::learn::TrainJob {
            method: given_method.unwrap_or(hexgait_agents::Method::HybridMasac),
            field: self.field.spec()?,
            seed: self.field.run_seed(),
            given: crate::learn::Given {
                method: given_method,
                field: self.field.given(),
                model_config,
                obs: self.game.obs,
                foothold: self.game.foothold,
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

    /// The flags that give the run `run` (method, field, seeds, folder, resume, agent config,
    /// observation, foothold rule; each one given, as `hexgait up` passes its run to the
    /// learner). No `--dashboard`: the live view is the caller's. A resumed run takes no
    /// `--agent-config`: its agent configuration is the checkpoint's.
    pub fn of_run(run: &crate::learn::TrainJob) -> Self {
        Self {
            method: Some(run.method.name().to_string()),
            field: FieldArgs::of_spec(&run.field, run.seed),
            out: run.out.clone(),
            resume: run.resume,
            agent_config: if run.resume { None } else { run.agent.clone() },
            game: GameOverrides {
                obs: run.given.obs,
                foothold: run.given.foothold,
            },
            dashboard: None,
        }
    }

    /// The same run continued: `--resume`, and no `--agent-config` (the checkpoint's).
    pub fn resumed(self) -> Self {
        Self {
            resume: true,
            agent_config: None,
            ..self
        }
    }

    /// Its `--obs` and `--foothold`.
    pub fn game(&self) -> GameOverrides {
        self.game
    }
}

impl ToArgv for RunFlags {
    fn to_argv(&self) -> Vec<OsString> {
        let Self {
            method,
            field,
            out,
            resume,
            agent_config,
            game,
            dashboard,
        } = self;
        Argv::default()
            .opt("--method", method.as_deref())
            .extend(field)
            .path("--out", out)
            .switch("--resume", *resume)
            .opt_path("--agent-config", agent_config.as_deref())
            .extend(game)
            .opt("--dashboard", *dashboard)
            .finish()
    }
}

/// The `--obs` and `--foothold` of train, learner, up and run: they set `game.observation` and
/// `game.foothold` of the model configuration that the command then uses.
#[derive(Args, Clone, Copy, Default, Debug, PartialEq)]
pub struct GameOverrides {
    /// What each leg agent observes: paper (eq. 12, the default), local (eq. 12 and the piles
    /// nearest each foot, nearest first) or sectors (eq. 12 and the nearest pile in each
    /// direction from each foot; docs/decisions.md). Sets `game.observation` of the model
    /// configuration; a `hexgait run` folder then ends in `-local` or `-sectors`.
    #[arg(long, value_name = "MODE", value_parser = ObservationMode::parse)]
    pub obs: Option<ObservationMode>,
    /// Which pile a swing foot lands on: nearest (the paper, the default: the pile nearest the
    /// aimed point) or reachable (the nearest of `game.foothold_candidates` piles inside the
    /// leg's workspace; beyond the paper, docs/decisions.md). Sets `game.foothold` of the model
    /// configuration; a `hexgait run` folder then ends in `-reachable`.
    #[arg(long, value_name = "RULE", value_parser = FootholdRule::parse)]
    pub foothold: Option<FootholdRule>,
}

impl ToArgv for GameOverrides {
    fn to_argv(&self) -> Vec<OsString> {
        let Self { obs, foothold } = self;
        Argv::default()
            .opt("--obs", obs.map(ObservationMode::name))
            .opt("--foothold", foothold.map(FootholdRule::name))
            .finish()
    }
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

/// The start/target pairs of an evaluation and its policy.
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::commands::argv::parse_back;

    fn field() -> FieldArgs {
        FieldArgs {
            env: Some(EnvChoice::Mixed),
            fields: Some(6),
            piles: Some(200),
            seed: Some(3),
            field_seed: Some(40),
            terrain: Some("t.json".into()),
        }
    }

    #[test]
    fn field_flags_read_back() {
        let f = field();
        assert_eq!(parse_back::<FieldArgs>(&f.to_argv()), f);
        let one = FieldArgs {
            env: Some(EnvChoice::One(EnvKind::E2)),
            fields: None,
            piles: None,
            seed: None,
            field_seed: None,
            terrain: None,
        };
        assert_eq!(parse_back::<FieldArgs>(&one.to_argv()), one);
    }

    #[test]
    fn run_flags_read_back() {
        let r = RunFlags {
            method: Some("masac".into()),
            field: field(),
            out: "runs/a b".into(),
            resume: true,
            agent_config: Some("agent.json".into()),
            game: GameOverrides {
                obs: Some(ObservationMode::Sectors),
                foothold: Some(FootholdRule::Reachable),
            },
            dashboard: Some("127.0.0.1:8080".parse().unwrap()),
        };
        assert_eq!(parse_back::<RunFlags>(&r.to_argv()), r);
        let bare = parse_back::<RunFlags>(&["--out".into(), "o".into()]);
        assert_eq!(parse_back::<RunFlags>(&bare.to_argv()), bare);
    }

    #[test]
    fn a_run_turns_back_into_the_flags_that_give_it() {
        let given = RunFlags {
            method: Some("sac-free".into()),
            field: FieldArgs {
                env: Some(EnvChoice::One(EnvKind::E1)),
                fields: Some(3),
                piles: Some(300),
                seed: Some(5),
                field_seed: None,
                terrain: None,
            },
            out: "o".into(),
            resume: false,
            agent_config: Some("a.json".into()),
            game: GameOverrides {
                obs: Some(ObservationMode::Local),
                foothold: None,
            },
            dashboard: None,
        };
        let budget = hexgait_agents::train::Budget::default();
        let run = given.clone().train_args(false, budget).unwrap();
        let flags = RunFlags::of_run(&run);
        let again = flags.clone().train_args(false, budget).unwrap();
        assert_eq!(format!("{:?}", again.field), format!("{:?}", run.field));
        assert_eq!((again.method, again.seed), (run.method, run.seed));
        assert_eq!(again.agent, run.agent);
        assert_eq!(flags.field.field_seed, Some(5));
        let resumed = flags.resumed();
        assert!(resumed.resume && resumed.agent_config.is_none());
    }
}
