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
                let _ = std::process::Command::new("kill")
                    .args(["-TERM", &std::process::id().to_string()])
                    .status();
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
