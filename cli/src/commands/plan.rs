//! `hexgait plan`: a plan asked of a running learner or `hexgait serve`.

use std::path::PathBuf;

use anyhow::Result;
use clap::Args;
use hexgait_core::ModelConfig;

use super::args::{ClientTokenFlags, FieldArgs, ServerFlags};

/// Ask a running learner or `hexgait serve` for a plan; print it (or --json) and draw it (--svg).
#[derive(Args)]
pub struct PlanArgs {
    /// `--server`, `--tls-ca`, `--tls-domain`.
    #[command(flatten)]
    server: ServerFlags,
    #[command(flatten)]
    field: FieldArgs,
    /// Start of the centre of mass, X,Y [m].
    #[arg(long, value_parser = crate::client::parse_xy, allow_hyphen_values = true)]
    start: (f64, f64),
    /// Target centre, X,Y [m].
    #[arg(long, value_parser = crate::client::parse_xy, allow_hyphen_values = true)]
    target: (f64, f64),
    /// Step limit (default: the server's model, 100).
    #[arg(long)]
    max_steps: Option<u32>,
    /// stochastic (seeded draws) or deterministic.
    #[arg(long, default_value = "stochastic")]
    policy: String,
    /// Seed of a stochastic policy's draws.
    #[arg(long, default_value_t = 0)]
    policy_seed: u64,
    /// With --method learned: candidate steps drawn per step, the first the TFM accepts played
    /// (1 to 64, with the stochastic policy). Default 1, the paper's game (docs/decisions.md).
    #[arg(long)]
    candidates: Option<u32>,
    /// Planner: learned (the served policy, the default), search (a best-first search over
    /// the policy's proposed steps, each checked by the TFM, with backtracking), astar-free,
    /// astar-tripod, or auto (search, then A*-Free where it does not reach the target). The
    /// reply names the planner that produced the plan.
    #[arg(long, default_value = "learned", value_parser = ["learned", "search", "astar-free", "astar-tripod", "auto"])]
    method: String,
    /// With --method search or auto: the most nodes the search expands (default the server's,
    /// 300).
    #[arg(long)]
    search_expansions: Option<u32>,
    /// With --method search or auto: steps asked of the policy per node (default the server's,
    /// 16).
    #[arg(long)]
    search_samples: Option<u32>,
    /// With --method search or auto: give up the search after this many milliseconds.
    #[arg(long)]
    deadline_ms: Option<u32>,
    /// `--token`, `--read-token`.
    #[command(flatten)]
    token: ClientTokenFlags,
    /// Print the plan as JSON.
    #[arg(long)]
    json: bool,
    /// Draw the plan on its field as SVG (the field is made here with --config's parameters).
    #[arg(long, value_name = "FILE")]
    svg: Option<PathBuf>,
}

impl PlanArgs {
    /// Asks for the plan and prints (and draws) it; `cfg` makes the field for the drawing.
    pub fn run(self, cfg: &ModelConfig) -> Result<()> {
        crate::client::plan(
            cfg,
            &crate::client::PlanQuery {
                tls: self.server.tls()?,
                server: self.server.server,
                field: self.field.one_field()?,
                start: self.start,
                target: self.target,
                max_steps: self.max_steps,
                policy: self.policy,
                policy_seed: self.policy_seed,
                candidates: self.candidates,
                method: self.method,
                search_expansions: self.search_expansions,
                search_samples: self.search_samples,
                deadline_ms: self.deadline_ms,
                token: self.token.token(),
                json: self.json,
                svg: self.svg,
            },
        )
    }
}
