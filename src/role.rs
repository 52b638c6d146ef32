//! A role as a child process of this binary: started with its command line, watched, started
//! again when it dies, stopped with SIGTERM. `hexgait up` (its `Cluster`) runs its
//! learner, actors and TFM workers as roles; an actor runs the TFM workers it starts itself
//! (`hexgait actor --spawn-tfm-workers`) as roles too.

use std::ffi::OsString;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};

use hexgait_cli::commands::argv::RoleArgs;
use hexgait_cli::commands::tfm_worker::worker_args;
use hexgait_cli::process::{signal, Signal, PARENT_ENV};

/// One role: a child process of this binary (`hexgait ROLE ...`), started again when it dies.
pub(crate) struct Role {
    pub(crate) name: String,
    args: Vec<OsString>,
    pub(crate) child: Option<std::process::Child>,
    pub(crate) restarts: u32,
    /// When it was last started.
    started: Option<std::time::Instant>,
    /// Deaths in a row that came within [`SHORT_LIFE`] of a start.
    quick_deaths: u32,
    /// When a role found dead is to be started again.
    due: Option<std::time::Instant>,
}

/// A role that dies sooner than this after its start counts as failing to start
/// ([`restart_delay`]).
pub(crate) const SHORT_LIFE: std::time::Duration = std::time::Duration::from_secs(60);

/// How long a role that died waits before it is started again, after `quick_deaths` deaths in
/// a row within [`SHORT_LIFE`] of their start: at once after a long life, then 1 s doubling to
/// 32 s, so a role that cannot start (an id held by another process, a learner that refuses it)
/// is not restarted every half second without end.
pub(crate) fn restart_delay(quick_deaths: u32) -> std::time::Duration {
    match quick_deaths {
        0 => std::time::Duration::ZERO,
        n => std::time::Duration::from_secs(1 << (n - 1).min(5)),
    }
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
            started: None,
            quick_deaths: 0,
            due: None,
        }
    }

    /// Starts a role found dead again, after [`restart_delay`]: the first call after its death
    /// schedules the start (and says so), a later one starts it once it is due. Returns whether
    /// it started it now.
    pub(crate) fn revive_after_backoff(
        &mut self,
        who: &str,
        tokens: &RoleTokens<'_>,
    ) -> Result<bool> {
        let now = std::time::Instant::now();
        let due = match self.due {
            Some(d) => d,
            None => {
                let short = self
                    .started
                    .is_some_and(|t| now.duration_since(t) < SHORT_LIFE);
                self.quick_deaths = if short { self.quick_deaths + 1 } else { 0 };
                let wait = restart_delay(self.quick_deaths);
                hexgait_cli::errln!("{who}: {} died; restarting it in {wait:?}", self.name);
                *self.due.insert(now + wait)
            }
        };
        if now < due {
            return Ok(false);
        }
        self.due = None;
        self.restarts += 1;
        self.spawn(tokens)?;
        Ok(true)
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
        // ([`hexgait_cli::process::watch_parent`]).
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
        self.started = Some(std::time::Instant::now());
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
            hexgait_cli::errln!(
                "{who}: {} died {WORKER_RESTARTS} times; not starting it again",
                self.name
            );
            self.child = None;
            return Ok(());
        }
        self.restarts += 1;
        hexgait_cli::errln!("{who}: {} died; restarting it", self.name);
        self.spawn(&RoleTokens::default())
    }

    /// Sends SIGTERM.
    pub(crate) fn signal_term(&mut self) {
        if let Some(c) = self.child.as_mut() {
            let _ = signal(c.id(), Signal::Term);
        }
    }

    /// SIGTERM, then wait up to `grace` (SIGKILL after).
    pub(crate) fn stop(&mut self, grace: std::time::Duration) {
        let Some(c) = self.child.as_mut() else {
            return;
        };
        let _ = signal(c.id(), Signal::Term);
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

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    #[test]
    fn a_role_that_keeps_dying_at_start_waits_longer_each_time_up_to_32_s() {
        assert_eq!(restart_delay(0), Duration::ZERO);
        let waits: Vec<u64> = (1..=8).map(|n| restart_delay(n).as_secs()).collect();
        assert_eq!(waits, [1, 2, 4, 8, 16, 32, 32, 32]);
    }
}
