//! `hexgait learner`: the learner role.

use std::ffi::OsString;
use std::path::{Path, PathBuf};

use anyhow::Result;
use clap::Args;
use hexgait_core::ModelConfig;

use super::args::RunFlags;
use super::argv::{Argv, RoleArgs, ToArgv};

/// Updates between two published policy versions, unless `--publish-every` says.
pub const DEFAULT_PUBLISH_EVERY: u64 = 25;

/// The learner role: replay buffer with a durable log, updates, weight broadcast, Status and
/// Plan over gRPC; actors (`hexgait actor`, or any client of proto/) push transitions to it.
#[derive(Args, Clone, derive_more::Debug, PartialEq)]
pub struct LearnerArgs {
    /// The run.
    #[command(flatten)]
    pub flags: RunFlags,
    /// Address to listen on (port 0: a free port, printed on the first line).
    #[arg(long, default_value = "127.0.0.1:50051")]
    pub listen: std::net::SocketAddr,
    /// Require this bearer token from actors and clients (or set HEXGAIT_TOKEN): the write
    /// token, which opens every method.
    #[arg(long, env = "HEXGAIT_TOKEN", hide_env_values = true)]
    #[debug("{}", hexgait_proto::client::redacted(token))]
    pub token: Option<String>,
    /// A second token that opens only Status, Describe and Plan (and the live view), or set
    /// HEXGAIT_READ_TOKEN (empty: none); needs --token.
    #[arg(long, env = "HEXGAIT_READ_TOKEN", hide_env_values = true)]
    #[debug("{}", hexgait_proto::client::redacted(read_token))]
    pub read_token: Option<String>,
    /// Stop after this many updates in total.
    #[arg(long)]
    pub max_updates: Option<u64>,
    /// Stop after this many minutes.
    #[arg(long)]
    pub minutes: Option<f64>,
    /// Updates between two published policy versions.
    #[arg(long, default_value_t = DEFAULT_PUBLISH_EVERY)]
    pub publish_every: u64,
    /// TLS certificate chain (PEM); with --tls-key the server speaks TLS.
    #[arg(long, value_name = "FILE")]
    pub tls_cert: Option<PathBuf>,
    /// TLS private key (PEM).
    #[arg(long, value_name = "FILE")]
    pub tls_key: Option<PathBuf>,
    /// Size at which a replay-log segment is closed [bytes]; old segments are removed whole,
    /// so smaller segments keep the disk closer to what the buffer needs.
    #[arg(long, default_value_t = DEFAULT_LOG_SEGMENT_BYTES, value_parser = clap::value_parser!(u64).range(1..))]
    pub log_segment_bytes: u64,
    /// Fault injection for tests: make the weights NaN after this update, as a diverged update
    /// would (the learner must go back to its last checkpoint and go on).
    #[arg(long, hide = true, value_name = "UPDATE")]
    pub fault_diverge_at_update: Option<u64>,
    /// Fault injection for tests: with --fault-diverge-at-update, every time the run reaches
    /// that update (a run whose data keeps diverging: the learner must stop, not roll back for
    /// ever).
    #[arg(long, hide = true)]
    pub fault_diverge_repeats: bool,
}

/// The replay log's segment size unless `--log-segment-bytes` says (256 MiB).
pub const DEFAULT_LOG_SEGMENT_BYTES: u64 = 256 << 20;

impl LearnerArgs {
    /// Serves the learner with `cfg` (`config`: the `--config` file it came from, if any) until
    /// it is stopped or its budget is spent.
    pub fn run(self, cfg: &ModelConfig, config: Option<&Path>) -> Result<()> {
        self.minutes.map(crate::positive_minutes).transpose()?;
        let run = self
            .flags
            .train_args(config.is_some(), hexgait_agents::train::Budget::default())?;
        crate::service::learner(
            cfg,
            &crate::service::LearnerRole {
                run,
                listen: self.listen,
                token: self.token,
                read_token: crate::token::read_token(self.read_token),
                max_updates: self.max_updates,
                minutes: self.minutes,
                publish_every: self.publish_every,
                tls: crate::service::tls_identity(
                    self.tls_cert.as_deref(),
                    self.tls_key.as_deref(),
                )?,
                log_segment_bytes: self.log_segment_bytes,
                fault_diverge_at: self.fault_diverge_at_update,
                fault_diverge_repeats: self.fault_diverge_repeats,
            },
        )
    }
}

impl ToArgv for LearnerArgs {
    fn to_argv(&self) -> Vec<OsString> {
        let Self {
            flags,
            listen,
            token: _,      // in the environment (HEXGAIT_TOKEN), never on a command line
            read_token: _, // in the environment (HEXGAIT_READ_TOKEN)
            max_updates,
            minutes,
            publish_every,
            tls_cert,
            tls_key,
            log_segment_bytes,
            fault_diverge_at_update,
            fault_diverge_repeats,
        } = self;
        Argv::default()
            .extend(flags)
            .value("--listen", listen)
            .opt("--max-updates", *max_updates)
            .opt("--minutes", *minutes)
            .value("--publish-every", publish_every)
            .opt_path("--tls-cert", tls_cert.as_deref())
            .opt_path("--tls-key", tls_key.as_deref())
            .value("--log-segment-bytes", log_segment_bytes)
            .opt("--fault-diverge-at-update", *fault_diverge_at_update)
            .switch("--fault-diverge-repeats", *fault_diverge_repeats)
            .finish()
    }
}

impl RoleArgs for LearnerArgs {
    const SUBCOMMAND: &'static str = "learner";
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::commands::argv::{holds, parse_back};

    #[test]
    fn the_learner_reads_back_its_flags() {
        let flags = parse_back::<RunFlags>(&["--out".into(), "run".into(), "--resume".into()]);
        let a = LearnerArgs {
            flags,
            listen: "127.0.0.1:0".parse().unwrap(),
            token: None,
            read_token: None,
            max_updates: Some(7),
            minutes: Some(0.25),
            publish_every: 3,
            tls_cert: Some("c.pem".into()),
            tls_key: Some("k.pem".into()),
            log_segment_bytes: 4096,
            fault_diverge_at_update: Some(9),
            fault_diverge_repeats: true,
        };
        assert_eq!(parse_back::<LearnerArgs>(&a.to_argv()), a);
        let secret = LearnerArgs {
            token: Some("a-token-of-sixteen-chars".into()),
            read_token: Some("a-read-token-of-sixteen".into()),
            ..a
        };
        assert!(!holds(&secret.to_argv(), "a-token-of-sixteen-chars"));
        assert!(!holds(&secret.to_argv(), "a-read-token-of-sixteen"));
    }
}
