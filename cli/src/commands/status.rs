//! `hexgait status` and `hexgait health`: questions to a running server.

use anyhow::Result;
use clap::Args;

use super::args::{ClientTokenFlags, ServerFlags};

/// Ask a running learner for its Status: updates, transitions, replay, every actor.
#[derive(Args)]
pub struct StatusArgs {
    /// `--server`, `--tls-ca`, `--tls-domain`.
    #[command(flatten)]
    server: ServerFlags,
    /// `--token`, `--read-token`.
    #[command(flatten)]
    token: ClientTokenFlags,
    /// Print one JSON object.
    #[arg(long)]
    json: bool,
}

impl StatusArgs {
    /// Prints the learner's Status.
    pub fn run(self) -> Result<()> {
        crate::client::status(
            &self.server.server,
            self.token.token().as_deref(),
            self.server.tls()?.as_ref(),
            self.json,
        )
    }
}

/// Check a learner's or `hexgait serve`'s gRPC health (`grpc.health.v1`, no token needed):
/// exit 0 when serving, 1 otherwise. For container health checks.
#[derive(Args)]
pub struct HealthArgs {
    /// `--server`, `--tls-ca`, `--tls-domain`.
    #[command(flatten)]
    server: ServerFlags,
    /// The service to ask about ("" : the whole server), e.g. hexgait.v1.Learner.
    #[arg(long, default_value = "")]
    service: String,
}

impl HealthArgs {
    /// Asks once; an error (exit 1) unless the server is serving.
    pub fn run(self) -> Result<()> {
        crate::client::health(
            &self.server.server,
            &self.service,
            self.server.tls()?.as_ref(),
        )
    }
}
