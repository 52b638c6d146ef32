//! `hexgait learner`: the learner role.

use std::path::{Path, PathBuf};

use anyhow::Result;
use clap::Args;
use hexgait_core::ModelConfig;

use super::args::RunFlags;

/// The learner role: replay buffer with a durable log, updates, weight broadcast, Status and
/// Plan over gRPC; actors (`hexgait actor`, or any client of proto/) push transitions to it.
#[derive(Args)]
pub struct LearnerArgs {
    #[command(flatten)]
    pub flags: RunFlags,
    /// Address to listen on (port 0: a free port, printed on the first line).
    #[arg(long, default_value = "127.0.0.1:50051")]
    listen: std::net::SocketAddr,
    /// Require this bearer token from actors and clients (or set HEXGAIT_TOKEN).
    #[arg(long, env = "HEXGAIT_TOKEN", hide_env_values = true)]
    token: Option<String>,
    /// Stop after this many updates in total.
    #[arg(long)]
    max_updates: Option<u64>,
    /// Stop after this many minutes.
    #[arg(long)]
    minutes: Option<f64>,
    /// Updates between two published policy versions.
    #[arg(long, default_value_t = 25)]
    publish_every: u64,
    /// TLS certificate chain (PEM); with --tls-key the server speaks TLS.
    #[arg(long, value_name = "FILE")]
    tls_cert: Option<PathBuf>,
    /// TLS private key (PEM).
    #[arg(long, value_name = "FILE")]
    tls_key: Option<PathBuf>,
}

impl LearnerArgs {
    /// Serves the learner with `cfg` (`config`: the `--config` file it came from, if any) until
    /// it is stopped or its budget is spent.
    pub fn run(self, cfg: &ModelConfig, config: Option<&Path>) -> Result<()> {
        self.minutes.map(hexgait::positive_minutes).transpose()?;
        let run = self
            .flags
            .train_args(config.is_some(), hexgait_agents::train::Budget::default())?;
        hexgait::service::learner(
            cfg,
            &hexgait::service::LearnerArgs {
                run,
                listen: self.listen,
                token: self.token,
                max_updates: self.max_updates,
                minutes: self.minutes,
                publish_every: self.publish_every,
                tls: hexgait::service::tls_identity(
                    self.tls_cert.as_deref(),
                    self.tls_key.as_deref(),
                )?,
            },
        )
    }
}
