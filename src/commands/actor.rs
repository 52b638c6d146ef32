//! `hexgait actor`: the actor role.

use std::path::PathBuf;

use anyhow::Result;
use clap::Args;
use hexgait::positive;

use super::args::tfm_worker_count;

/// The actor role: plays the learner's run (many games, the newest policy) and streams the
/// transitions to it; unacknowledged batches wait in a spool and are resent after a restart.
#[derive(Args)]
pub struct ActorArgs {
    /// The learner's address, HOST:PORT.
    #[arg(long, default_value = "127.0.0.1:50051")]
    learner: String,
    /// This actor's id: stable across restarts (it names the spool and the sequence stream).
    #[arg(long)]
    id: String,
    /// Games stepped together.
    #[arg(long, default_value_t = 16)]
    envs: usize,
    /// Transitions per batch sent.
    #[arg(long, default_value_t = 256)]
    batch: usize,
    /// Batches that may wait for acknowledgement before the rollout waits (small keeps the
    /// actor's data fresh when the learner paces it).
    #[arg(long, default_value_t = 8)]
    max_unacked: usize,
    /// Spool folder (unacknowledged batches, per actor id).
    #[arg(long, default_value = "spool")]
    spool: PathBuf,
    /// Solver threads of the feasibility model (with --tfm-workers 0).
    #[arg(long, default_value_t = 2)]
    tfm_threads: usize,
    /// Use TFM workers `0..N` of --tfm-group on this machine (`hexgait tfm-worker`, over
    /// iceoryx2 shared memory) instead of solver threads; 0: threads.
    #[arg(long, default_value_t = 0)]
    tfm_workers: u32,
    /// The TFM workers' group (their `--group`).
    #[arg(long, default_value = "default")]
    tfm_group: String,
    /// The TFM workers' iceoryx2 folder (their `--ipc-root`; default: iceoryx2's own).
    #[arg(long, value_name = "DIR", env = "HEXGAIT_IPC_ROOT")]
    ipc_root: Option<PathBuf>,
    /// Start the --tfm-workers workers as this actor's own child processes (restarted when
    /// one dies, stopped with the actor): one container then holds an actor and its workers.
    #[arg(long)]
    spawn_tfm_workers: bool,
    /// Stop after this many transitions.
    #[arg(long)]
    max_transitions: Option<u64>,
    /// Mixed into the run seed for this actor's random streams (default: a hash of --id);
    /// 0 plays the single-process trainer's streams (`hexgait up` gives actor i salt i).
    #[arg(long)]
    stream_salt: Option<u64>,
    /// Bearer token the learner requires (or set HEXGAIT_TOKEN).
    #[arg(long, env = "HEXGAIT_TOKEN", hide_env_values = true)]
    token: Option<String>,
    /// The CA certificate (PEM) to check a TLS server with; the address then uses TLS.
    #[arg(long, value_name = "FILE")]
    tls_ca: Option<PathBuf>,
    /// The name the server's certificate must carry (default: the address's host).
    #[arg(long)]
    tls_domain: Option<String>,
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
        hexgait::service::actor(
            hexgait_actor::ActorOptions {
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
                tls: hexgait::service::client_tls(tls_ca.as_deref(), tls_domain)?,
            },
            spawn_tfm_workers,
        )
    }
}
