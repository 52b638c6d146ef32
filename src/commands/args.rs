//! Flag groups and value parsers that several subcommands share. The field and the evaluation
//! pairs are `hexgait-cli`'s (the commands that need no libtorch take them too).

use std::path::PathBuf;

use std::ffi::OsString;

use anyhow::{Context, Result};
use clap::Args;
use hexgait_agents::rollout::{EvalPolicy, EvalWeights};
use hexgait_cli::EnvChoice;
use hexgait_core::game::{FootholdRule, ObservationMode};
use hexgait_core::ModelConfig;
use hexgait_learner::server::TlsIdentity;

pub use hexgait_cli::commands::args::{FieldArgs, PairArgs};

use hexgait_cli::commands::argv::{Argv, ToArgv};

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
                field: given(&self.field),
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

/// What was given on the command line, for `--resume` to hold against the checkpoint.
fn given(f: &FieldArgs) -> crate::learn::GivenField {
    crate::learn::GivenField {
        env: match f.env {
            Some(EnvChoice::One(k)) => Some(k),
            _ => None,
        },
        fields: f.fields,
        mixed: f.env == Some(EnvChoice::Mixed),
        piles: f.piles,
        seed: f.seed,
        field_seed: f.field_seed,
        terrain: f.terrain.clone(),
    }
}

/// `--weights`: current, averaged or slow-averaged.
pub fn parse_weights(s: &str) -> std::result::Result<EvalWeights, String> {
    EvalWeights::parse(s).map_err(|e| e.to_string())
}

/// How long `train` and `up` train: `--minutes` and `--episodes`, the first reached stops.
#[derive(Args, Clone, Copy, Debug, Default, PartialEq)]
pub struct BudgetFlags {
    /// Wall-clock budget of this invocation [minutes].
    #[arg(long)]
    pub minutes: Option<f64>,
    /// Budget in training episodes (totals, counting earlier invocations of a resumed run).
    #[arg(long)]
    pub episodes: Option<u64>,
}

impl BudgetFlags {
    /// The budget, `--minutes` checked ([`positive_minutes`]); neither flag: no limit.
    pub fn budget(self) -> Result<hexgait_agents::train::Budget> {
        self.minutes.map(positive_minutes).transpose()?;
        Ok(hexgait_agents::train::Budget {
            seconds: self.minutes.map(|m| m * 60.0),
            episodes: self.episodes,
            transitions: None,
        })
    }

    /// Whether either flag was given.
    pub fn given(self) -> bool {
        self.minutes.is_some() || self.episodes.is_some()
    }
}

/// `--tls-cert` and `--tls-key` of the servers (`learner`, `serve`): both or neither.
#[derive(Args, Clone, Debug, Default, PartialEq)]
pub struct TlsServerFlags {
    /// TLS certificate chain (PEM); with --tls-key the server speaks TLS.
    #[arg(long, value_name = "FILE")]
    pub tls_cert: Option<PathBuf>,
    /// TLS private key (PEM).
    #[arg(long, value_name = "FILE")]
    pub tls_key: Option<PathBuf>,
}

impl TlsServerFlags {
    /// Reads both files and checks that a server can use them ([`TlsIdentity::check`]), before
    /// anything starts; `None` with neither flag.
    pub fn identity(&self) -> Result<Option<TlsIdentity>> {
        match (self.tls_cert.as_deref(), self.tls_key.as_deref()) {
            (None, None) => Ok(None),
            (Some(c), Some(k)) => {
                let id = TlsIdentity {
                    cert_pem: std::fs::read(c)
                        .with_context(|| format!("reading --tls-cert {}", c.display()))?,
                    key_pem: std::fs::read(k)
                        .with_context(|| format!("reading --tls-key {}", k.display()))?,
                };
                id.check().with_context(|| {
                    format!(
                        "--tls-cert {} with --tls-key {} is unusable",
                        c.display(),
                        k.display()
                    )
                })?;
                Ok(Some(id))
            }
            _ => anyhow::bail!("give both --tls-cert and --tls-key, or neither"),
        }
    }
}

impl ToArgv for TlsServerFlags {
    fn to_argv(&self) -> Vec<OsString> {
        let Self { tls_cert, tls_key } = self;
        Argv::default()
            .opt_path("--tls-cert", tls_cert.as_deref())
            .opt_path("--tls-key", tls_key.as_deref())
            .finish()
    }
}

/// `--candidates` checked by the rule that owns it
/// ([`hexgait_agents::rollout::check_candidates`]: `1..=MAX_CANDIDATES`, above 1 only with the
/// stochastic policy); the error names the flags given.
pub fn candidates_flag(m: usize, policy: EvalPolicy) -> Result<usize> {
    hexgait_agents::rollout::check_candidates(m, policy)
        .with_context(|| format!("--candidates {m} with --policy {}", policy.name()))?;
    Ok(m)
}

/// Fails with a clear message unless `--minutes` is a positive finite number.
pub fn positive_minutes(m: f64) -> Result<f64> {
    if !(m > 0.0 && m.is_finite()) {
        anyhow::bail!("--minutes must be a positive number");
    }
    Ok(m)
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
    use hexgait_cli::commands::argv::parse_back;
    use hexgait_core::terrain::EnvKind;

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
