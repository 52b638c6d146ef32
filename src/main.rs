//! `hexgait`: the one user-facing binary. Parses flags and dispatches to [`hexgait::commands`],
//! one module a subcommand.

use std::path::PathBuf;

use anyhow::Result;
use clap::{Parser, Subcommand};
use hexgait::commands::args::GameOverrides;
use hexgait::commands::*;

/// Free-gait motion planning for a hexapod on plum blossom piles.
#[derive(Parser)]
#[command(name = "hexgait", version, about)]
struct Cli {
    /// JSON file with model parameters (any subset of `hexgait config`; the rest are defaults).
    #[arg(long, global = true, value_name = "FILE")]
    config: Option<PathBuf>,
    #[command(subcommand)]
    command: Command,
}

/// The subcommands; each one's `--help` is the doc comment of its `Args` struct.
#[derive(Subcommand)]
enum Command {
    Train(train::TrainArgs),
    Eval(eval::EvalArgs),
    Report(report::ReportArgs),
    AgentConfig(config::AgentConfigArgs),
    Export(export::ExportArgs),
    Run(run::RunArgs),
    Terrain(terrain::TerrainArgs),
    Config(config::ConfigArgs),
    Tfm(tfm::TfmArgs),
    Dashboard(dashboard::DashboardArgs),
    Learner(learner::LearnerArgs),
    Up(up::UpArgs),
    Actor(actor::ActorArgs),
    /// The TFM worker role: serves the free-gait and fixed-gait feasibility model over iceoryx2
    /// shared memory to the actors of this machine that name its group (`--tfm-group`).
    TfmWorker(hexgait_tfm_worker::cli::WorkerArgs),
    Serve(serve::ServeArgs),
    Status(status::StatusArgs),
    Health(status::HealthArgs),
    Plan(plan::PlanArgs),
    Astar(astar::AstarArgs),
}

impl Command {
    /// The `--obs` and `--foothold` given to train, learner, up or run: they set the model
    /// configuration's `game` before the command runs.
    fn game_overrides(&self) -> GameOverrides {
        match self {
            Command::Train(a) => a.flags.game(),
            Command::Learner(a) => a.flags.game(),
            Command::Up(a) => a.flags.game(),
            Command::Run(a) => a.game(),
            _ => GameOverrides::default(),
        }
    }
}

fn main() -> Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::from_default_env())
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    hexgait::service::watch_parent();
    let mut cfg = hexgait::load_config(cli.config.as_deref())?;
    cli.command.game_overrides().apply(&mut cfg);
    let config = cli.config.as_deref();
    match cli.command {
        Command::Train(a) => a.run(&cfg, config),
        Command::Eval(a) => a.run(&cfg),
        Command::Report(a) => a.run(),
        Command::AgentConfig(a) => a.run(),
        Command::Export(a) => a.run(),
        Command::Run(a) => a.run(&cfg, config),
        Command::Terrain(a) => a.run(&cfg),
        Command::Config(a) => a.run(&cfg),
        Command::Tfm(a) => a.run(&cfg),
        Command::Dashboard(a) => a.run(),
        Command::Learner(a) => a.run(&cfg, config),
        Command::Up(a) => a.run(config),
        Command::Actor(a) => a.run(),
        Command::TfmWorker(a) => Ok(hexgait_tfm_worker::cli::run(&a)?),
        Command::Serve(a) => a.run(),
        Command::Status(a) => a.run(),
        Command::Health(a) => a.run(),
        Command::Plan(a) => a.run(&cfg),
        Command::Astar(a) => a.run(&cfg),
    }
}

#[cfg(test)]
#[path = "main_tests.rs"]
mod tests;
