//! Flag groups and value parsers that several subcommands share: the field, the evaluation
//! pairs.

use std::ffi::OsString;
use std::path::PathBuf;

use crate::{positive, EnvChoice, FieldSpec};
use anyhow::Result;
use clap::Args;
use hexgait_core::metrics::EvalPolicy;
use hexgait_core::terrain::EnvKind;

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

/// How a client reaches a server (`plan`, `status`, `health`): its address and, for TLS, the CA
/// to check it with and the name its certificate carries.
#[derive(Args, Clone, Debug, PartialEq)]
pub struct ServerFlags {
    /// Server address, HOST:PORT (a learner, or `hexgait serve` for `plan` and `health`).
    #[arg(long, default_value = "127.0.0.1:50051")]
    pub server: String,
    /// The CA certificate (PEM) to check a TLS server with; the address then uses TLS.
    #[arg(long, value_name = "FILE")]
    pub tls_ca: Option<PathBuf>,
    /// The name the server's certificate must carry (default: the address's host).
    #[arg(long)]
    pub tls_domain: Option<String>,
}

impl ServerFlags {
    /// The TLS settings of `--tls-ca` and `--tls-domain` (`None`: plain text), the CA read and
    /// checked.
    pub fn tls(&self) -> Result<Option<hexgait_proto::client::ClientTls>> {
        crate::client::client_tls(self.tls_ca.as_deref(), self.tls_domain.clone())
    }
}

/// The bearer token a client sends (`plan`, `status`): the read token when given, else the
/// write token.
#[derive(Args, Clone, derive_more::Debug, PartialEq)]
pub struct ClientTokenFlags {
    /// Bearer token, when the server requires one (or set HEXGAIT_TOKEN): the write token or
    /// the read token.
    #[arg(long, env = "HEXGAIT_TOKEN", hide_env_values = true)]
    #[debug("{}", hexgait_proto::client::redacted(token))]
    pub token: Option<String>,
    /// The read token (or set HEXGAIT_READ_TOKEN; empty: none): sent instead of --token.
    #[arg(long, env = "HEXGAIT_READ_TOKEN", hide_env_values = true)]
    #[debug("{}", hexgait_proto::client::redacted(read_token))]
    pub read_token: Option<String>,
}

impl ClientTokenFlags {
    /// The token to send, if any.
    pub fn token(self) -> Option<String> {
        crate::read_token(self.read_token).or(self.token)
    }
}

/// The start/target pairs of an evaluation and its policy.
#[derive(Args, Clone, Copy, Debug, PartialEq)]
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

impl ToArgv for PairArgs {
    fn to_argv(&self) -> Vec<OsString> {
        let Self {
            pairs,
            pair_seed,
            policy,
        } = self;
        Argv::default()
            .value("--pairs", pairs)
            .value("--pair-seed", pair_seed)
            .value("--policy", policy.name())
            .finish()
    }
}

fn parse_policy(s: &str) -> std::result::Result<EvalPolicy, String> {
    EvalPolicy::parse(s).map_err(|e| e.to_string())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::commands::argv::parse_back;

    #[test]
    fn field_flags_read_back() {
        let f = FieldArgs {
            env: Some(EnvChoice::Mixed),
            fields: Some(6),
            piles: Some(200),
            seed: Some(3),
            field_seed: Some(40),
            terrain: Some("t.json".into()),
        };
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
    fn pair_flags_read_back() {
        let p = PairArgs {
            pairs: 7,
            pair_seed: 21,
            policy: EvalPolicy::Deterministic,
        };
        assert_eq!(parse_back::<PairArgs>(&p.to_argv()), p);
    }
}
