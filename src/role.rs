//! A role as a child process of this binary: started with its command line, watched, started
//! again when it dies, stopped with SIGTERM. `hexgait up` ([`crate::supervisor`]) runs its
//! learner, actors and TFM workers as roles; an actor runs the TFM workers it starts itself
//! (`hexgait actor --spawn-tfm-workers`) as roles too.

use std::ffi::OsString;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};

use crate::commands::argv::RoleArgs;
use crate::commands::tfm_worker::worker_args;
use crate::process::PARENT_ENV;

/// One role: a child process of this binary (`hexgait ROLE ...`), started again when it dies.
pub(crate) struct Role {
    pub(crate) name: String,
    args: Vec<OsString>,
    pub(crate) child: Option<std::process::Child>,
    pub(crate) restarts: u32,
}

impl Role {
    /// `name` (for the log lines), to run as `hexgait SUBCOMMAND FLAGS` with `--config` when
    /// given; not started yet.
    pub(crate) fn new(name: String, flags: &impl RoleArgs, config: Option<&Path>) -> Self {
        Self {
            name,
            args: flags.command_line(config),
            child: None,
            restarts: 0,
        }
    }

    /// Its next start runs with these flags instead.
    pub(crate) fn set_flags(&mut self, flags: &impl RoleArgs, config: Option<&Path>) {
        self.args = flags.command_line(config);
    }

    /// Starts it, with `tokens` in its environment (`HEXGAIT_TOKEN`, `HEXGAIT_READ_TOKEN`; the
    /// ones not given removed from what it inherits).
    pub(crate) fn spawn(&mut self, tokens: &RoleTokens<'_>) -> Result<()> {
        use std::os::unix::process::CommandExt;
        let exe = std::env::current_exe().context("finding the hexgait binary")?;
        let mut cmd = std::process::Command::new(exe);
        cmd.args(&self.args)
            .stdin(std::process::Stdio::null())
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::inherit())
            // Its own process group: Ctrl-C reaches `up`, which stops the roles in order.
            .process_group(0);
        // If `up` dies without stopping its roles (SIGKILL), each stops as on SIGTERM
        // ([`crate::process::watch_parent`]).
        cmd.env(PARENT_ENV, std::process::id().to_string());
        // The device `up` was given, whether by flag or by the environment.
        let device = hexgait_agents::device::chosen();
        cmd.env(hexgait_agents::device::DEVICE_ENV, device.name());
        for (name, value) in [
            ("HEXGAIT_TOKEN", tokens.write),
            ("HEXGAIT_READ_TOKEN", tokens.read),
        ] {
            match value {
                Some(t) => cmd.env(name, t),
                None => cmd.env_remove(name),
            };
        }
        self.child = Some(
            cmd.spawn()
                .with_context(|| format!("starting the {}", self.name))?,
        );
        Ok(())
    }

    pub(crate) fn alive(&mut self) -> bool {
        self.child
            .as_mut()
            .is_some_and(|c| matches!(c.try_wait(), Ok(None)))
    }

    /// Starts a TFM worker role again when it died, up to [`WORKER_RESTARTS`] times; after
    /// that it stays down (its actors go on with the other workers, or fail as unavailable).
    /// `who` starts the log lines.
    pub(crate) fn revive_worker(&mut self, who: &str) -> Result<()> {
        if self.child.is_none() || self.alive() {
            return Ok(());
        }
        if self.restarts >= WORKER_RESTARTS {
            crate::errln!(
                "{who}: {} died {WORKER_RESTARTS} times; not starting it again",
                self.name
            );
            self.child = None;
            return Ok(());
        }
        self.restarts += 1;
        crate::errln!("{who}: {} died; restarting it", self.name);
        self.spawn(&RoleTokens::default())
    }

    /// Sends SIGTERM.
    pub(crate) fn signal_term(&mut self) {
        if let Some(c) = self.child.as_mut() {
            let _ = std::process::Command::new("kill")
                .args(["-TERM", &c.id().to_string()])
                .status();
        }
    }

    /// SIGTERM, then wait up to `grace` (SIGKILL after).
    pub(crate) fn stop(&mut self, grace: std::time::Duration) {
        let Some(c) = self.child.as_mut() else {
            return;
        };
        let _ = std::process::Command::new("kill")
            .args(["-TERM", &c.id().to_string()])
            .status();
        let t0 = std::time::Instant::now();
        while matches!(c.try_wait(), Ok(None)) && t0.elapsed() < grace {
            std::thread::sleep(std::time::Duration::from_millis(50));
        }
        let _ = c.kill();
        let _ = c.wait();
    }
}

/// The tokens a role gets in its environment, never on its command line.
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct RoleTokens<'a> {
    /// `HEXGAIT_TOKEN`: the write token.
    pub(crate) write: Option<&'a str>,
    /// `HEXGAIT_READ_TOKEN`: the read token.
    pub(crate) read: Option<&'a str>,
}

/// Restarts of one TFM worker before `up` or an actor leaves it down.
const WORKER_RESTARTS: u32 = 10;

/// Where TFM worker `i` writes its counters (`--stats`) under `dir`.
pub(crate) fn worker_stats_file(dir: &Path, i: u32) -> PathBuf {
    dir.join(format!("worker-{i}.json"))
}

/// TFM workers `0..n` of `group` as roles (`hexgait tfm-worker`), in the iceoryx2 folder
/// `ipc_root`, each writing its counters to `stats_dir/worker-K.json` when given.
pub(crate) fn worker_roles(
    group: &str,
    n: u32,
    ipc_root: Option<&Path>,
    stats_dir: Option<&Path>,
) -> Vec<Role> {
    (0..n)
        .map(|i| {
            let flags = hexgait_tfm_worker::cli::WorkerArgs {
                ipc_root: ipc_root.map(Path::to_path_buf),
                stats: stats_dir.map(|d| worker_stats_file(d, i)),
                ..worker_args(group, i)
            };
            Role::new(format!("tfm-worker-{i}"), &flags, None)
        })
        .collect()
}
