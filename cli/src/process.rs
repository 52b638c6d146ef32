//! A role's life as a process: its tokio runtime, the signals that stop it, and the watch on the
//! `hexgait up` that started it. Below every role and the live view, importing none of them.

use anyhow::{Context, Result};

/// A multi-threaded tokio runtime for a command.
pub fn runtime() -> Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("starting the async runtime")
}

/// A signal [`signal`] sends.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Signal {
    /// SIGTERM: stop as on Ctrl-C.
    Term,
    /// SIGKILL.
    Kill,
    /// SIGSTOP: freeze (tests of a hung peer).
    Stop,
    /// SIGCONT: thaw.
    Cont,
}

/// Sends `sig` to process `pid` with `kill(2)`, needing no `kill` program (the image, Debian's
/// bookworm-slim, has none: procps is not installed).
pub fn signal(pid: u32, sig: Signal) -> std::io::Result<()> {
    use rustix::process::{kill_process, Pid};
    let pid = i32::try_from(pid)
        .ok()
        .and_then(Pid::from_raw)
        .ok_or_else(|| std::io::Error::other(format!("{pid} is not a process id")))?;
    let sig = match sig {
        Signal::Term => rustix::process::Signal::TERM,
        Signal::Kill => rustix::process::Signal::KILL,
        Signal::Stop => rustix::process::Signal::STOP,
        Signal::Cont => rustix::process::Signal::CONT,
    };
    kill_process(pid, sig).map_err(std::io::Error::from)
}

/// Set by `hexgait up` on the roles it starts: its pid.
pub const PARENT_ENV: &str = "HEXGAIT_UP_PID";

/// In a role started by `hexgait up` ([`PARENT_ENV`] set): a thread that sends this process
/// SIGTERM once `up` is gone (its parent changes), so a role never outlives an `up` that was
/// killed; the role then stops as on Ctrl-C (an actor delivers what it spooled).
pub fn watch_parent() {
    let Some(up) = std::env::var(PARENT_ENV)
        .ok()
        .and_then(|v| v.parse::<u32>().ok())
    else {
        return;
    };
    let _ = std::thread::Builder::new()
        .name("watch-up".into())
        .spawn(move || loop {
            if std::os::unix::process::parent_id() != up {
                tracing::warn!("hexgait up (pid {up}) is gone; stopping");
                if let Err(e) = signal(std::process::id(), Signal::Term) {
                    tracing::error!("stopping myself with SIGTERM: {e}");
                }
                return;
            }
            std::thread::sleep(std::time::Duration::from_millis(500));
        });
}

/// Resolves when the process gets Ctrl-C or SIGTERM.
pub async fn stop_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        _ = ctrl_c => {},
        _ = term => {},
    }
}

/// A line on standard output that never panics (`println!` does when the pipe is closed): a role
/// whose `hexgait up` is gone may have nobody reading its output, and must still stop cleanly
/// (its parent watch, [`watch_parent`], stops it), not die of a panic. A line nobody reads is
/// dropped.
#[macro_export]
macro_rules! outln {
    ($($arg:tt)*) => {{
        use std::io::Write as _;
        let _ = writeln!(std::io::stdout(), $($arg)*);
    }};
}

/// [`outln!`] for standard error.
#[macro_export]
macro_rules! errln {
    ($($arg:tt)*) => {{
        use std::io::Write as _;
        let _ = writeln!(std::io::stderr(), $($arg)*);
    }};
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn signal_stops_a_child_with_sigterm_without_a_kill_program_on_path() {
        use std::os::unix::process::ExitStatusExt;
        let mut child = std::process::Command::new("/bin/sleep")
            .arg("30")
            .spawn()
            .unwrap();
        // No `kill` program can be found: only kill(2) can deliver the signal.
        let empty = std::env::temp_dir().join(format!("hexgait-no-path-{}", std::process::id()));
        std::fs::create_dir_all(&empty).unwrap();
        let path = std::env::var_os("PATH");
        std::env::set_var("PATH", &empty);
        let sent = signal(child.id(), Signal::Term);
        if let Some(p) = path {
            std::env::set_var("PATH", p);
        }
        sent.unwrap();
        let status = child.wait().unwrap();
        assert_eq!(status.signal(), Some(15), "{status:?}");
        assert!(signal(u32::MAX, Signal::Term).is_err());
    }
}
