//! `hexgait dashboard`: the live view of run folders.

use std::path::PathBuf;

use anyhow::Result;
use clap::Args;

/// Serve the live view of run folders (finished or running), side by side, until Ctrl-C.
#[derive(Args)]
pub struct DashboardArgs {
    /// A run folder, or a folder holding run folders (two levels deep).
    #[arg(long, value_name = "DIR")]
    runs: PathBuf,
    /// PORT on 127.0.0.1, or HOST:PORT.
    #[arg(long, default_value = "6006", value_parser = crate::dashboard::parse_listen)]
    listen: std::net::SocketAddr,
    /// Require this token from the page (`?token=` in its address) and API clients.
    #[arg(long, env = "HEXGAIT_TOKEN", hide_env_values = true)]
    token: Option<String>,
}

impl DashboardArgs {
    /// Serves until Ctrl-C.
    pub fn run(self) -> Result<()> {
        crate::dashboard::serve_folders(&self.runs, self.listen, self.token)
    }
}
