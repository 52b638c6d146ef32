//! `hexgait serve`: a policy behind the gRPC `Planner` service, its flags and its body.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{bail, Context, Result};
use clap::Args;
use hexgait_cli::process::{runtime, stop_signal};
use hexgait_cli::{errln, outln};
use hexgait_learner::server::{self, ServerOptions};
use hexgait_learner::PlannerCore;

use super::args::TlsServerFlags;
use crate::token::{open_to_network_warning, usable_tokens};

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
    listen: SocketAddr,
    /// Require this bearer token from clients (or set HEXGAIT_TOKEN).
    #[arg(long, env = "HEXGAIT_TOKEN", hide_env_values = true)]
    token: Option<String>,
    /// A second token that opens Plan as well (or set HEXGAIT_READ_TOKEN; empty: none); needs
    /// --token. (Plan is all `serve` has: the two differ only in name here.)
    #[arg(long, env = "HEXGAIT_READ_TOKEN", hide_env_values = true)]
    read_token: Option<String>,
    /// `--tls-cert` and `--tls-key`.
    #[command(flatten)]
    tls: TlsServerFlags,
    /// Plans computed at once (default: one per core, at least 2).
    #[arg(long)]
    max_running_plans: Option<usize>,
    /// Plans that may wait beyond those; one more gets RESOURCE_EXHAUSTED.
    #[arg(long, default_value_t = hexgait_learner::planner::MAX_WAITING_PLANS)]
    max_waiting_plans: usize,
}

impl ServeArgs {
    /// Serves the checkpoint's policy behind the `Planner` service until Ctrl-C or SIGTERM.
    /// Prints `listening on ADDR` (the real port when `--listen` has port 0) once it accepts
    /// calls.
    pub fn run(self) -> Result<()> {
        if self.max_running_plans == Some(0) {
            bail!("--max-running-plans must be at least 1");
        }
        let running = self
            .max_running_plans
            .unwrap_or_else(hexgait_learner::planner::default_running_plans);
        let checkpoint = match self.checkpoint {
            Some(c) => c,
            None => default_policy_dir()?,
        };
        let token = self.token;
        let read_token = hexgait_cli::read_token(self.read_token);
        let tls = self.tls.identity()?;
        usable_tokens(token.as_deref(), read_token.as_deref())?;
        // One copy of the policy for each plan that may run at once.
        let core = PlannerCore::from_checkpoint(&checkpoint)
            .and_then(|c| c.with_copies(running))
            .with_context(|| format!("loading checkpoint {}", checkpoint.display()))?;
        let version = core.policy_version();
        let core = Arc::new(core);
        let rt = runtime()?;
        rt.block_on(async move {
            let (listener, addr) = server::bind(self.listen).await?;
            if let Some(w) = open_to_network_warning(addr, token.as_deref()) {
                errln!("hexgait serve: {w}");
            }
            outln!(
                "hexgait serve: listening on {addr} (checkpoint {}, policy version {version}{}{})",
                checkpoint.display(),
                if token.is_some() {
                    ", token required"
                } else {
                    ""
                },
                if tls.is_some() { ", TLS" } else { "" }
            );
            use std::io::Write;
            std::io::stdout().flush().ok();
            let opts = ServerOptions {
                token,
                read_token,
                tls,
                plan_limits: Some((running, self.max_waiting_plans)),
                accept: None,
                ingest: None,
            };
            server::serve_planner(listener, core, opts, stop_signal()).await?;
            errln!("hexgait serve: stopped");
            anyhow::Ok(())
        })
    }
}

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
