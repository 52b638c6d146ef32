//! `hexgait status` and `hexgait health`: questions to a running server.

use std::path::PathBuf;

use anyhow::Result;
use clap::Args;

/// Ask a running learner for its Status: updates, transitions, replay, every actor.
#[derive(Args)]
pub struct StatusArgs {
    /// Learner address, HOST:PORT.
    #[arg(long, default_value = "127.0.0.1:50051")]
    server: String,
    /// Bearer token, when the learner requires one (or set HEXGAIT_TOKEN): the write token or
    /// the read token.
    #[arg(long, env = "HEXGAIT_TOKEN", hide_env_values = true)]
    token: Option<String>,
    /// The read token (or set HEXGAIT_READ_TOKEN; empty: none): sent instead of --token.
    #[arg(long, env = "HEXGAIT_READ_TOKEN", hide_env_values = true)]
    read_token: Option<String>,
    /// Print one JSON object.
    #[arg(long)]
    json: bool,
    /// The CA certificate (PEM) to check a TLS server with; the address then uses TLS.
    #[arg(long, value_name = "FILE")]
    tls_ca: Option<PathBuf>,
    /// The name the server's certificate must carry (default: the address's host).
    #[arg(long)]
    tls_domain: Option<String>,
}

impl StatusArgs {
    /// Prints the learner's Status.
    pub fn run(self) -> Result<()> {
        crate::client::status(
            &self.server,
            crate::read_token(self.read_token).or(self.token).as_deref(),
            crate::client::client_tls(self.tls_ca.as_deref(), self.tls_domain)?.as_ref(),
            self.json,
        )
    }
}

/// Check a learner's or `hexgait serve`'s gRPC health (`grpc.health.v1`, no token needed):
/// exit 0 when serving, 1 otherwise. For container health checks.
#[derive(Args)]
pub struct HealthArgs {
    /// Server address, HOST:PORT.
    #[arg(long, default_value = "127.0.0.1:50051")]
    server: String,
    /// The service to ask about ("" : the whole server), e.g. hexgait.v1.Learner.
    #[arg(long, default_value = "")]
    service: String,
    /// The CA certificate (PEM) to check a TLS server with; the address then uses TLS.
    #[arg(long, value_name = "FILE")]
    tls_ca: Option<PathBuf>,
    /// The name the server's certificate must carry (default: the address's host).
    #[arg(long)]
    tls_domain: Option<String>,
}

impl HealthArgs {
    /// Asks once; an error (exit 1) unless the server is serving.
    pub fn run(self) -> Result<()> {
        crate::client::health(
            &self.server,
            &self.service,
            crate::client::client_tls(self.tls_ca.as_deref(), self.tls_domain)?.as_ref(),
        )
    }
}
