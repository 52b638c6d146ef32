//! `hexgait up`: the learner, actors and TFM workers as processes on one machine.

use std::path::Path;

use crate::positive;
use anyhow::Result;
use clap::Args;

use super::args::{tfm_worker_count, RunFlags};

/// One machine, one command: the learner and N actors as processes, one progress view,
/// restarts of a role that dies, Ctrl-C stops everything cleanly leaving a checkpoint.
#[derive(Args)]
pub struct UpArgs {
    /// Actor processes.
    #[arg(long, default_value_t = 1)]
    actors: usize,
    /// The learner's address (port 0: a free one).
    #[arg(long, default_value = "127.0.0.1:50051")]
    listen: std::net::SocketAddr,
    /// The run.
    #[command(flatten)]
    pub flags: RunFlags,
    /// Wall-clock budget [minutes].
    #[arg(long)]
    minutes: Option<f64>,
    /// Budget in training episodes (total).
    #[arg(long)]
    episodes: Option<u64>,
    /// Games per actor.
    #[arg(long, default_value_t = 16)]
    envs: usize,
    /// Transitions per batch.
    #[arg(long, default_value_t = 256)]
    batch: usize,
    /// Feasibility solver threads per actor (with --tfm-workers 0).
    #[arg(long, default_value_t = 1)]
    tfm_threads: usize,
    /// TFM worker processes (`hexgait tfm-worker`) the actors share over iceoryx2 shared
    /// memory; 0: each actor solves in its own threads (--tfm-threads).
    #[arg(long, default_value_t = 2)]
    tfm_workers: u32,
    /// The write token between the roles (or set HEXGAIT_TOKEN); default: a fresh one, which
    /// only the roles get.
    #[arg(long, env = "HEXGAIT_TOKEN", hide_env_values = true)]
    token: Option<String>,
    /// The read token: Status, Describe, Plan and the live view (or set HEXGAIT_READ_TOKEN);
    /// default: a fresh one, written to RUN/read-token (mode 0600).
    #[arg(long, env = "HEXGAIT_READ_TOKEN", hide_env_values = true)]
    read_token: Option<String>,
}

impl UpArgs {
    /// Supervises the roles until the budget is spent or Ctrl-C (`config`: the `--config` file,
    /// passed on to the roles).
    pub fn run(self, config: Option<&Path>) -> Result<()> {
        positive("actors", self.actors)?;
        tfm_worker_count(self.tfm_workers)?;
        positive("envs", self.envs)?;
        positive("batch", self.batch)?;
        self.minutes.map(crate::positive_minutes).transpose()?;
        if self.minutes.is_none() && self.episodes.is_none() {
            anyhow::bail!("give a budget: --minutes and/or --episodes");
        }
        let budget = hexgait_agents::train::Budget {
            seconds: self.minutes.map(|m| m * 60.0),
            episodes: self.episodes,
            transitions: None,
        };
        let run = self.flags.train_args(config.is_some(), budget)?;
        crate::supervisor::up(&crate::supervisor::UpOptions {
            run,
            config: config.map(Path::to_path_buf),
            actors: self.actors,
            listen: self.listen,
            envs: self.envs,
            batch: self.batch,
            tfm_threads: self.tfm_threads,
            tfm_workers: self.tfm_workers,
            token: self.token,
            read_token: crate::token::read_token(self.read_token),
        })
    }
}
