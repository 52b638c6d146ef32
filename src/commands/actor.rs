//! `hexgait actor`: the actor role, its flags and its body: its TFM workers started as child
//! processes where asked, the rollout streamed to the learner until stopped, a counters line
//! every 10 s on stderr.

use std::ffi::OsString;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use anyhow::{bail, Result};
use clap::Args;
use hexgait_actor::{run_actor, ActorCounters, ActorOptions};
use hexgait_cli::process::{runtime, stop_signal};
use hexgait_cli::{errln, outln, positive};

use crate::role::{worker_roles, RoleTokens};

use super::args::tfm_worker_count;
use hexgait_cli::commands::argv::{Argv, RoleArgs, ToArgv};

/// Batches that may wait for acknowledgement, unless `--max-unacked` says.
pub const DEFAULT_MAX_UNACKED: usize = 8;

/// The actor role: plays the learner's run (many games, the newest policy) and streams the
/// transitions to it; unacknowledged batches wait in a spool and are resent after a restart.
#[derive(Args, Clone, derive_more::Debug, PartialEq)]
pub struct ActorArgs {
    /// The learner's address, HOST:PORT.
    #[arg(long, default_value = "127.0.0.1:50051")]
    pub learner: String,
    /// This actor's id: stable across restarts (it names the spool and the sequence stream).
    #[arg(long)]
    pub id: String,
    /// Games stepped together.
    #[arg(long, default_value_t = 16)]
    pub envs: usize,
    /// Transitions per batch sent.
    #[arg(long, default_value_t = 256)]
    pub batch: usize,
    /// Batches that may wait for acknowledgement before the rollout waits (small keeps the
    /// actor's data fresh when the learner paces it).
    #[arg(long, default_value_t = DEFAULT_MAX_UNACKED)]
    pub max_unacked: usize,
    /// Spool folder (unacknowledged batches, per actor id).
    #[arg(long, default_value = "spool")]
    pub spool: PathBuf,
    /// Solver threads of the feasibility model (with --tfm-workers 0).
    #[arg(long, default_value_t = 2)]
    pub tfm_threads: usize,
    /// Use TFM workers `0..N` of --tfm-group on this machine (`hexgait tfm-worker`, over
    /// iceoryx2 shared memory) instead of solver threads; 0: threads.
    #[arg(long, default_value_t = 0)]
    pub tfm_workers: u32,
    /// The TFM workers' group (their `--group`).
    #[arg(long, default_value = "default")]
    pub tfm_group: String,
    /// The TFM workers' iceoryx2 folder (their `--ipc-root`; default: iceoryx2's own).
    #[arg(long, value_name = "DIR", env = "HEXGAIT_IPC_ROOT")]
    pub ipc_root: Option<PathBuf>,
    /// Start the --tfm-workers workers as this actor's own child processes (restarted when
    /// one dies, stopped with the actor): one container then holds an actor and its workers.
    #[arg(long)]
    pub spawn_tfm_workers: bool,
    /// Stop after this many transitions.
    #[arg(long)]
    pub max_transitions: Option<u64>,
    /// Mixed into the run seed for this actor's random streams (default: a hash of --id);
    /// 0 plays the single-process trainer's streams (`hexgait up` gives actor i salt i).
    #[arg(long)]
    pub stream_salt: Option<u64>,
    /// Bearer token the learner requires (or set HEXGAIT_TOKEN).
    #[arg(long, env = "HEXGAIT_TOKEN", hide_env_values = true)]
    #[debug("{}", hexgait_proto::client::redacted(token))]
    pub token: Option<String>,
    /// The CA certificate (PEM) to check a TLS server with; the address then uses TLS.
    #[arg(long, value_name = "FILE")]
    pub tls_ca: Option<PathBuf>,
    /// The name the server's certificate must carry (default: the address's host).
    #[arg(long)]
    pub tls_domain: Option<String>,
}

impl ActorArgs {
    /// Plays and streams until stopped or `--max-transitions`.
    pub fn run(self) -> Result<()> {
        let Self {
            learner,
            id,
            envs,
            batch,
            max_unacked,
            spool,
            tfm_threads,
            tfm_workers,
            tfm_group,
            ipc_root,
            spawn_tfm_workers,
            max_transitions,
            stream_salt,
            token,
            tls_ca,
            tls_domain,
        } = self;
        hexgait_tfm_worker::ipc::check_group(&tfm_group).map_err(anyhow::Error::msg)?;
        tfm_worker_count(tfm_workers)?;
        positive("envs", envs)?;
        positive("batch", batch)?;
        positive("max-unacked", max_unacked)?;
        if batch > hexgait_proto::wire::MAX_BATCH as usize {
            anyhow::bail!("--batch must be at most {}", hexgait_proto::wire::MAX_BATCH);
        }
        let max_id = hexgait_proto::wire::MAX_ACTOR_ID;
        if id.is_empty() || id.len() > max_id {
            anyhow::bail!("--id must have 1 to {max_id} bytes");
        }
        run_with_workers(
            ActorOptions {
                learner,
                id,
                envs,
                batch,
                max_unacked,
                token,
                spool,
                tfm_threads,
                tfm_workers: (tfm_workers > 0).then(|| hexgait_tfm_worker::PoolOptions {
                    ipc_root,
                    ..hexgait_tfm_worker::PoolOptions::new(tfm_group, tfm_workers)
                }),
                max_transitions,
                stream_salt,
                tls: hexgait_cli::client::client_tls(tls_ca.as_deref(), tls_domain)?,
            },
            spawn_tfm_workers,
        )
    }
}

/// Plays and streams with `opts`. With `spawn_workers`, first starts its TFM workers
/// (`--tfm-workers`, of its `--tfm-group` and `--ipc-root`) as child processes, starts again one
/// that dies, and stops them once it is done: one container or machine then holds an actor and
/// only its own workers (`deploy/compose.yaml`).
fn run_with_workers(opts: ActorOptions, spawn_workers: bool) -> Result<()> {
    let mut workers = match (&opts.tfm_workers, spawn_workers) {
        (Some(p), true) => worker_roles(&p.group, p.workers, p.ipc_root.as_deref(), None),
        (None, true) => bail!("--spawn-tfm-workers needs --tfm-workers N (N > 0)"),
        (_, false) => Vec::new(),
    };
    for w in &mut workers {
        w.spawn(&RoleTokens::default())?;
    }
    let done = Arc::new(AtomicBool::new(false));
    let supervisor = (!workers.is_empty()).then(|| {
        let done = done.clone();
        std::thread::spawn(move || {
            while !done.load(Ordering::SeqCst) {
                for w in &mut workers {
                    if let Err(e) = w.revive_worker("actor") {
                        errln!("actor: {}: {e:#}", w.name);
                    }
                }
                std::thread::sleep(Duration::from_millis(500));
            }
            for w in &mut workers {
                w.stop(Duration::from_secs(5));
            }
        })
    });
    let r = play(opts);
    done.store(true, Ordering::SeqCst);
    if let Some(t) = supervisor {
        let _ = t.join();
    }
    r
}

/// Plays and streams until Ctrl-C, SIGTERM or `--max-transitions`; then delivers what is spooled
/// (up to 30 s) and prints what it did.
fn play(opts: ActorOptions) -> Result<()> {
    let stop = Arc::new(AtomicBool::new(false));
    let counters = Arc::new(ActorCounters::default());
    let rt = runtime()?;
    let id = opts.id.clone();
    rt.block_on(async {
        let s = stop.clone();
        tokio::spawn(async move {
            stop_signal().await;
            s.store(true, Ordering::SeqCst);
        });
        let c = counters.clone();
        let report = tokio::spawn(async move {
            let mut tick = tokio::time::interval(Duration::from_secs(10));
            tick.tick().await;
            loop {
                tick.tick().await;
                errln!(
                    "actor {}: transitions {} | acknowledged {} | duplicates {} | policy v{} | reconnects {}",
                    id,
                    c.transitions.load(Ordering::Relaxed),
                    c.acknowledged.load(Ordering::Relaxed),
                    c.duplicates.load(Ordering::Relaxed),
                    c.policy_version.load(Ordering::Relaxed),
                    c.reconnects.load(Ordering::Relaxed),
                );
            }
        });
        let r = run_actor(opts, stop, counters.clone(), Duration::from_secs(30)).await;
        report.abort();
        r
    })?;
    outln!(
        "actor done: {} transitions made, {} acknowledged, {} duplicate batches, policy version {}, {} reconnects",
        counters.transitions.load(Ordering::Relaxed),
        counters.acknowledged.load(Ordering::Relaxed),
        counters.duplicates.load(Ordering::Relaxed),
        counters.policy_version.load(Ordering::Relaxed),
        counters.reconnects.load(Ordering::Relaxed)
    );
    Ok(())
}

impl ToArgv for ActorArgs {
    fn to_argv(&self) -> Vec<OsString> {
        let Self {
            learner,
            id,
            envs,
            batch,
            max_unacked,
            spool,
            tfm_threads,
            tfm_workers,
            tfm_group,
            ipc_root,
            spawn_tfm_workers,
            max_transitions,
            stream_salt,
            token: _, // in the environment (HEXGAIT_TOKEN), never on a command line
            tls_ca,
            tls_domain,
        } = self;
        Argv::default()
            .value("--learner", learner)
            .value("--id", id)
            .path("--spool", spool)
            .value("--envs", envs)
            .value("--batch", batch)
            .value("--max-unacked", max_unacked)
            .value("--tfm-threads", tfm_threads)
            .value("--tfm-workers", tfm_workers)
            .value("--tfm-group", tfm_group)
            .opt_path("--ipc-root", ipc_root.as_deref())
            .switch("--spawn-tfm-workers", *spawn_tfm_workers)
            .opt("--max-transitions", *max_transitions)
            .opt("--stream-salt", *stream_salt)
            .opt_path("--tls-ca", tls_ca.as_deref())
            .opt("--tls-domain", tls_domain.as_deref())
            .finish()
    }
}

impl RoleArgs for ActorArgs {
    const SUBCOMMAND: &'static str = "actor";
}

#[cfg(test)]
mod tests {
    use super::*;
    use hexgait_cli::commands::argv::{holds, parse_back};

    #[test]
    fn the_actor_reads_back_its_flags() {
        let a = ActorArgs {
            learner: "10.0.0.2:50051".into(),
            id: "actor-3".into(),
            envs: 4,
            batch: 64,
            max_unacked: 2,
            spool: "run/spool".into(),
            tfm_threads: 3,
            tfm_workers: 2,
            tfm_group: "up-12".into(),
            ipc_root: Some("/tmp/ipc".into()),
            spawn_tfm_workers: true,
            max_transitions: Some(1000),
            stream_salt: Some(0),
            token: None,
            tls_ca: Some("ca.pem".into()),
            tls_domain: Some("learner.example".into()),
        };
        assert_eq!(parse_back::<ActorArgs>(&a.to_argv()), a);
        let plain = ActorArgs {
            spawn_tfm_workers: false,
            max_transitions: None,
            stream_salt: None,
            tls_ca: None,
            tls_domain: None,
            ..a.clone()
        };
        assert_eq!(parse_back::<ActorArgs>(&plain.to_argv()), plain);
        let secret = ActorArgs {
            token: Some("a-token-of-sixteen-chars".into()),
            ..a
        };
        assert!(!holds(&secret.to_argv(), "a-token-of-sixteen-chars"));
    }
}
