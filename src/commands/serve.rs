//! `hexgait serve`: a policy behind the gRPC `Planner` service.

use std::path::PathBuf;

use anyhow::Result;
use clap::Args;

/// Serve a checkpoint's policy over gRPC: the Planner service, health checking, reflection.
#[derive(Args)]
pub struct ServeArgs {
    /// Run folder written by `hexgait train`, or a policy export (`hexgait export`).
    /// Default: the committed general policy, `policies/default/` of the source tree this
    /// binary was built from (or $HEXGAIT_POLICY).
    #[arg(long, value_name = "DIR")]
    checkpoint: Option<PathBuf>,
    /// Address to listen on (port 0: a free port, printed on the first line).
    #[arg(long, default_value = "127.0.0.1:50051")]
    listen: std::net::SocketAddr,
    /// Require this bearer token from clients (or set HEXGAIT_TOKEN).
    #[arg(long, env = "HEXGAIT_TOKEN", hide_env_values = true)]
    token: Option<String>,
    /// A second token that opens Plan as well (or set HEXGAIT_READ_TOKEN; empty: none); needs
    /// --token. (Plan is all `serve` has: the two differ only in name here.)
    #[arg(long, env = "HEXGAIT_READ_TOKEN", hide_env_values = true)]
    read_token: Option<String>,
    /// TLS certificate chain (PEM); with --tls-key the server speaks TLS.
    #[arg(long, value_name = "FILE")]
    tls_cert: Option<PathBuf>,
    /// TLS private key (PEM).
    #[arg(long, value_name = "FILE")]
    tls_key: Option<PathBuf>,
    /// Plans computed at once (default: one per core, at least 2).
    #[arg(long)]
    max_running_plans: Option<usize>,
    /// Plans that may wait beyond those; one more gets RESOURCE_EXHAUSTED.
    #[arg(long, default_value_t = hexgait_learner::planner::MAX_WAITING_PLANS)]
    max_waiting_plans: usize,
}

impl ServeArgs {
    /// Serves until Ctrl-C or SIGTERM.
    pub fn run(self) -> Result<()> {
        if self.max_running_plans == Some(0) {
            anyhow::bail!("--max-running-plans must be at least 1");
        }
        let running = self
            .max_running_plans
            .unwrap_or_else(hexgait_learner::planner::default_running_plans);
        let checkpoint = match self.checkpoint {
            Some(c) => c,
            None => crate::default_policy_dir()?,
        };
        crate::service::serve(
            &checkpoint,
            self.listen,
            self.token,
            crate::token::read_token(self.read_token),
            crate::service::tls_identity(self.tls_cert.as_deref(), self.tls_key.as_deref())?,
            Some((running, self.max_waiting_plans)),
        )
    }
}
