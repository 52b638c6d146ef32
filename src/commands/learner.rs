//! `hexgait learner`: the learner role, its flags and its body: the run opened (new or resumed),
//! the port bound, the learner process started, served until Ctrl-C, SIGTERM or the budget, a
//! status line every 10 s on stderr, a checkpoint at the end.

use std::ffi::OsString;
use std::net::SocketAddr;
use std::path::Path;
use std::sync::Arc;

use anyhow::{bail, Context, Result};
use clap::Args;
use hexgait_cli::process::{runtime, stop_signal};
use hexgait_cli::{errln, outln};
use hexgait_core::ModelConfig;
use hexgait_learner::learner::{LearnerOptions, LearnerProcess, RunOpening};
use hexgait_learner::server::{self, ServerOptions, TlsIdentity};

use super::args::{positive_minutes, RunFlags, TlsServerFlags};
use crate::dashboard::{self, LiveStatus, ViewAccess};
use crate::learn::TrainJob;
use crate::token::{open_to_network_warning, usable_tokens};
use hexgait_cli::commands::argv::{Argv, RoleArgs, ToArgv};

/// Updates between two published policy versions, unless `--publish-every` says.
pub const DEFAULT_PUBLISH_EVERY: u64 = 25;

/// How long the open streams may take to end once the learner stops.
const CLOSE_GRACE: std::time::Duration = std::time::Duration::from_secs(15);

/// The learner role: replay buffer with a durable log, updates, weight broadcast, Status and
/// Plan over gRPC; actors (`hexgait actor`, or any client of proto/) push transitions to it.
#[derive(Args, Clone, derive_more::Debug, PartialEq)]
pub struct LearnerArgs {
    /// The run.
    #[command(flatten)]
    pub flags: RunFlags,
    /// Address to listen on (port 0: a free port, printed on the first line).
    #[arg(long, default_value = "127.0.0.1:50051")]
    pub listen: SocketAddr,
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
    /// `--tls-cert` and `--tls-key`.
    #[command(flatten)]
    pub tls: TlsServerFlags,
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
    /// The flags `hexgait up` gives its learner for `flags` on `listen`: the defaults, the
    /// tokens in the environment (never on a command line).
    pub fn for_cluster(flags: RunFlags, listen: SocketAddr) -> Self {
        Self {
            flags,
            listen,
            token: None,
            read_token: None,
            max_updates: None,
            minutes: None,
            publish_every: DEFAULT_PUBLISH_EVERY,
            tls: TlsServerFlags::default(),
            log_segment_bytes: DEFAULT_LOG_SEGMENT_BYTES,
            fault_diverge_at_update: None,
            fault_diverge_repeats: false,
        }
    }

    /// Serves the learner with `cfg` (`config`: the `--config` file it came from, if any) until
    /// it is stopped or its budget is spent. Prints `listening on ADDR` once it accepts calls.
    pub fn run(mut self, cfg: &ModelConfig, config: Option<&Path>) -> Result<()> {
        self.minutes.map(positive_minutes).transpose()?;
        let run = self
            .flags
            .clone()
            .train_args(config.is_some(), hexgait_agents::train::Budget::default())?;
        self.read_token = hexgait_cli::read_token(self.read_token.take());
        let tls = self.tls.identity()?;
        usable_tokens(self.token.as_deref(), self.read_token.as_deref())?;
        let opening = open_run(cfg, &run)?;
        // Bind first: a port in use must not leave a new run folder behind.
        let rt = runtime()?;
        let (listener, addr) = rt.block_on(server::bind(self.listen))?;
        let (live, _dashboard) = dashboard::start_live(
            run.dashboard,
            &run.out,
            ViewAccess::learner(self.token.as_deref(), self.read_token.as_deref()),
        )?;
        let process = LearnerProcess::start(opening, self.options(&run.out))
            .with_context(|| format!("starting the learner in {}", run.out.display()))?;
        let served = rt.block_on(self.serve(&process, listener, addr, &live, tls));
        let stopped = process.shutdown();
        served?;
        if let Err(why) = stopped {
            bail!("the learner stopped on a failure: {why}");
        }
        errln!(
            "hexgait learner: stopped; checkpoint in {}",
            run.out.display()
        );
        Ok(())
    }

    /// The learner's options from these flags, its run in `out`.
    fn options(&self, out: &Path) -> LearnerOptions {
        let mut opts = LearnerOptions::new(out);
        opts.max_updates = self.max_updates;
        opts.publish_every = self.publish_every.max(1);
        opts.log.segment_bytes = self.log_segment_bytes.max(1);
        opts.fault_diverge_at = self.fault_diverge_at_update;
        opts.fault_diverge_repeats = self.fault_diverge_repeats;
        opts
    }

    /// Serves `process` on `listener` until a signal, the budget, or the process stops; then
    /// stops taking batches, ends the open streams and lets the server close.
    async fn serve(
        &self,
        process: &LearnerProcess,
        listener: tokio::net::TcpListener,
        addr: SocketAddr,
        live: &LiveStatus,
        tls: Option<TlsIdentity>,
    ) -> Result<()> {
        let s = process.status();
        if let Some(w) = open_to_network_warning(addr, self.token.as_deref()) {
            errln!("hexgait learner: {w}");
        }
        outln!(
            "hexgait learner: listening on {addr} ({}, {} transitions in the replay, policy version {}{})",
            s.method,
            s.replay_size,
            s.policy_version,
            if self.token.is_some() { ", token required" } else { "" }
        );
        use std::io::Write;
        std::io::stdout().flush().ok();
        let minutes = self.minutes;
        let stop = async {
            let budget = async {
                match minutes {
                    Some(m) => {
                        tokio::time::sleep(std::time::Duration::from_secs_f64(m * 60.0)).await
                    }
                    None => std::future::pending::<()>().await,
                }
            };
            tokio::select! {
                _ = stop_signal() => {},
                _ = budget => {},
                _ = process.stopped() => {},
            }
        };
        let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
        let opts = ServerOptions {
            token: self.token.clone(),
            read_token: self.read_token.clone(),
            tls,
            plan_limits: None,
            accept: None,
            ingest: None,
        };
        let serve = server::serve_learner(listener, process, opts, async {
            let _ = stop_rx.await;
        });
        tokio::pin!(serve);
        tokio::select! {
            r = &mut serve => return r.map_err(anyhow::Error::from),
            _ = stop => {},
            _ = report_status(process, live) => {},
        }
        // Stop taking batches and end the open streams, then let the server close.
        process.close();
        let _ = stop_tx.send(());
        match tokio::time::timeout(CLOSE_GRACE, serve).await {
            Ok(r) => r.map_err(anyhow::Error::from),
            Err(_) => {
                errln!(
                    "hexgait learner: connections still open after {} s; closing anyway",
                    CLOSE_GRACE.as_secs()
                );
                Ok(())
            }
        }
    }
}

/// How the learner opens `run` with `model`: resumed from its checkpoint (the flags held
/// against it), or new on its field (generated here) with its agent configuration.
fn open_run(model: &ModelConfig, run: &TrainJob) -> Result<RunOpening> {
    if run.resume {
        let meta = hexgait_agents::checkpoint::read_checkpoint_meta(&run.out)
            .with_context(|| format!("resuming from {}", run.out.display()))?;
        crate::learn::check_resume_flags(&meta, model, run)?;
        return Ok(RunOpening::Resume);
    }
    let terrain = Arc::new(hexgait_cli::field(model, &run.field)?);
    let family = run.field.family();
    if let Some(f) = &family {
        crate::learn::check_family_observes(model, f)?;
    }
    Ok(RunOpening::New {
        method: run.method,
        model: model.clone(),
        agent: crate::learn::load_agent_config(run.agent.as_deref())?,
        terrain,
        family,
        seed: run.seed,
    })
}

/// The live view's status every second, and a status line on stderr every 10 s; never ends.
async fn report_status(process: &LearnerProcess, live: &LiveStatus) {
    let mut tick = tokio::time::interval(std::time::Duration::from_secs(1));
    let mut n = 0u64;
    loop {
        tick.tick().await;
        let s = process.status();
        dashboard::set_status(live, dashboard::status_view(&s, None));
        n += 1;
        if !n.is_multiple_of(10) {
            continue;
        }
        errln!(
            "learner: replay {} | updates {} ({:.1}/s, owed {:.0}) | transitions {} ({:.0}/s) | episodes {} | ASR(200) {:.0}% | policy v{} | actors {}",
            s.replay_size, s.updates, s.updates_per_sec, s.owed_updates,
            s.transitions_received, s.transitions_per_sec, s.episodes,
            100.0 * s.train_asr, s.policy_version, s.actors_connected
        );
        if !s.storage_error.is_empty() {
            errln!("learner: {}", s.storage_error);
        }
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
            tls,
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
            .extend(tls)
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
    use hexgait_cli::commands::argv::{holds, parse_back};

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
            tls: TlsServerFlags {
                tls_cert: Some("c.pem".into()),
                tls_key: Some("k.pem".into()),
            },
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
