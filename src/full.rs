//! `hexgait-full`: every command of the command line, those that need libtorch among them. Parses
//! flags and dispatches to [`hexgait::commands`], one module a subcommand. The `hexgait` binary
//! (`main.rs`) runs the commands that need no libtorch itself and hands the rest to this one.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use hexgait::commands::args::GameOverrides;
use hexgait::commands::*;
use hexgait_agents::device::DeviceChoice;
use hexgait_cli::front::LightCommand;

/// Free-gait motion planning for a hexapod on plum blossom piles.
#[derive(Parser)]
#[command(name = "hexgait", version, about)]
struct Cli {
    /// JSON file with model parameters (any subset of `hexgait config`; the rest are defaults).
    #[arg(long, global = true, value_name = "FILE")]
    config: Option<PathBuf>,
    /// Where the networks live and the updates run: cpu, cuda (an error where libtorch sees no
    /// CUDA device) or auto (cuda where there is one). `hexgait up` gives its roles the same.
    #[arg(long, global = true, env = hexgait_agents::device::DEVICE_ENV, default_value = "cpu", value_parser = parse_device)]
    device: DeviceChoice,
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
    Dashboard(dashboard::DashboardArgs),
    Learner(learner::LearnerArgs),
    Up(up::UpArgs),
    Actor(actor::ActorArgs),
    Serve(serve::ServeArgs),
    Demos(demos::DemosArgs),
    /// Those that need no libtorch (the `hexgait` binary runs them without loading it).
    #[command(flatten)]
    Light(LightCommand),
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
            Command::Demos(a) => a.game(),
            _ => GameOverrides::default(),
        }
    }
}

fn parse_device(s: &str) -> std::result::Result<DeviceChoice, String> {
    DeviceChoice::parse(s).map_err(|e| e.to_string())
}

fn main() -> Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::from_default_env())
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    hexgait_agents::device::select(cli.device).context("--device")?;
    hexgait_cli::process::watch_parent();
    let mut cfg = hexgait_cli::load_config(cli.config.as_deref())?;
    cli.command.game_overrides().apply(&mut cfg);
    let config = cli.config.as_deref();
    match cli.command {
        Command::Train(a) => a.run(&cfg, config),
        Command::Eval(a) => a.run(&cfg),
        Command::Report(a) => a.run(),
        Command::AgentConfig(a) => a.run(),
        Command::Export(a) => a.run(),
        Command::Run(a) => a.run(&cfg, config),
        Command::Dashboard(a) => a.run(),
        Command::Learner(a) => a.run(&cfg, config),
        Command::Up(a) => a.run(config),
        Command::Actor(a) => a.run(),
        Command::Serve(a) => a.run(),
        Command::Demos(a) => a.run(&cfg),
        Command::Light(a) => a.run(&cfg),
    }
}

#[cfg(test)]
#[path = "full_tests.rs"]
mod tests;
