//! The `hexgait` binary: it runs the commands that need no libtorch here, and hands every other
//! one to `hexgait-full`, the binary that links libtorch, by `exec` (same process, same
//! arguments, same environment, so signals, exit status and standard streams are the command's
//! own).
//!
//! Why two binaries: libtorch's static initialisers take about half a second at every start
//! (the dynamic loader itself takes 3 ms of it), so a binary that links libtorch cannot start in
//! the tens of milliseconds that `hexgait terrain` or a one-line `hexgait tfm check` should take.
//! `hexgait-full` still takes every command, these included.

use std::ffi::OsString;
use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand};
use hexgait_core::ModelConfig;

use crate::commands::{astar, config, plan, status, terrain, tfm};

/// The file name of the binary that takes the commands that need libtorch.
pub const FULL_NAME: &str = "hexgait-full";

/// Names `hexgait-full` when it is not beside `hexgait` (a path).
pub const FULL_ENV: &str = "HEXGAIT_FULL";

/// Free-gait motion planning for a hexapod on plum blossom piles.
#[derive(Parser)]
#[command(name = "hexgait", version, about)]
struct Cli {
    /// JSON file with model parameters (any subset of `hexgait config`; the rest are defaults).
    #[arg(long, global = true, value_name = "FILE")]
    config: Option<PathBuf>,
    #[command(subcommand)]
    command: LightCommand,
}

/// The subcommands that need no libtorch; `hexgait-full` takes them too, flattened into its own.
/// Each one's help is its `Args` struct's doc comment, so the variants carry none (a variant's
/// doc comment would replace it).
#[derive(Subcommand)]
#[allow(missing_docs)]
pub enum LightCommand {
    Terrain(terrain::TerrainArgs),
    Config(config::ConfigArgs),
    Tfm(tfm::TfmArgs),
    /// The TFM worker role: serves the free-gait and fixed-gait feasibility model over iceoryx2
    /// shared memory to the actors of this machine that name its group (`--tfm-group`).
    TfmWorker(hexgait_tfm_worker::cli::WorkerArgs),
    Status(status::StatusArgs),
    Health(status::HealthArgs),
    Plan(Box<plan::PlanArgs>),
    Astar(astar::AstarArgs),
}

/// The names of [`LightCommand`]'s subcommands, as typed.
pub const LIGHT: &[&str] = &[
    "terrain",
    "config",
    "tfm",
    "tfm-worker",
    "status",
    "health",
    "plan",
    "astar",
];

impl LightCommand {
    /// Runs the command with the model configuration `cfg`.
    pub fn run(self, cfg: &ModelConfig) -> Result<()> {
        match self {
            Self::Terrain(a) => a.run(cfg),
            Self::Config(a) => a.run(cfg),
            Self::Tfm(a) => a.run(cfg),
            Self::TfmWorker(a) => Ok(hexgait_tfm_worker::cli::run(&a)?),
            Self::Status(a) => a.run(),
            Self::Health(a) => a.run(),
            Self::Plan(a) => a.run(cfg),
            Self::Astar(a) => a.run(cfg),
        }
    }
}

/// Which binary runs a command line.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Route {
    /// This one: a [`LightCommand`], or `--version`.
    Here,
    /// `hexgait-full`: every other command, `--help` and no command at all (whose help lists
    /// every command).
    Full,
}

/// Where `args` (without the program name) go: the first word that is not a flag names the
/// subcommand (`--config FILE`, the one global flag, may stand before it).
pub fn route(args: &[OsString]) -> Route {
    let mut words = args.iter().map(OsString::as_os_str);
    while let Some(w) = words.next() {
        match w.to_str() {
            Some("--config") => {
                words.next();
            }
            Some(s) if s.starts_with("--config=") => {}
            Some("-V" | "--version") => return Route::Here,
            Some(s) if s.starts_with('-') => return Route::Full,
            Some(s) if LIGHT.contains(&s) => return Route::Here,
            _ => return Route::Full,
        }
    }
    Route::Full
}

/// Where `hexgait-full` is: [`FULL_ENV`] when set, else beside this binary.
pub fn full_binary() -> Result<PathBuf> {
    if let Some(p) = std::env::var_os(FULL_ENV) {
        let p = PathBuf::from(p);
        if !p.is_file() {
            bail!("{FULL_ENV}={} is not a file", p.display());
        }
        return Ok(p);
    }
    let exe = std::env::current_exe().context("finding this binary's own path")?;
    let full = exe.with_file_name(FULL_NAME);
    if !full.is_file() {
        bail!(
            "this command needs {FULL_NAME} (the commands that use libtorch), and there is none \
             at {} beside {}: build both with `cargo build --release` (the hexgait package), \
             or set {FULL_ENV} to its path",
            full.display(),
            exe.display()
        );
    }
    Ok(full)
}

/// Replaces this process with `hexgait-full ARGS`; returns only on failure.
#[cfg(unix)]
fn exec_full(args: &[OsString]) -> Result<()> {
    use std::os::unix::process::CommandExt;
    let full = full_binary()?;
    let err = std::process::Command::new(&full).args(args).exec();
    Err(err).with_context(|| format!("starting {}", full.display()))
}

/// Where `exec` is missing: runs `hexgait-full ARGS` as a child and exits with its status.
#[cfg(not(unix))]
fn exec_full(args: &[OsString]) -> Result<()> {
    let full = full_binary()?;
    let status = std::process::Command::new(&full)
        .args(args)
        .status()
        .with_context(|| format!("starting {}", full.display()))?;
    std::process::exit(status.code().unwrap_or(1));
}

/// The `hexgait` binary's `main`: a light command runs here, any other is handed on.
pub fn main() -> Result<()> {
    let argv: Vec<OsString> = std::env::args_os().collect();
    let args = argv.get(1..).unwrap_or_default();
    if route(args) == Route::Full {
        return exec_full(args);
    }
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::from_default_env())
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse_from(&argv);
    crate::process::watch_parent();
    let cfg = crate::load_config(cli.config.as_deref())?;
    cli.command.run(&cfg)
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::CommandFactory;

    fn route_of(args: &[&str]) -> Route {
        route(&args.iter().map(OsString::from).collect::<Vec<_>>())
    }

    #[test]
    fn light_commands_stay_here_and_the_rest_go_to_the_full_binary() {
        assert_eq!(route_of(&["terrain", "--json"]), Route::Here);
        assert_eq!(
            route_of(&["--config", "m.json", "tfm", "check"]),
            Route::Here
        );
        assert_eq!(route_of(&["--config=m.json", "astar"]), Route::Here);
        assert_eq!(route_of(&["--version"]), Route::Here);
        assert_eq!(route_of(&["train", "--out", "o"]), Route::Full);
        assert_eq!(route_of(&["--config", "terrain", "train"]), Route::Full);
        assert_eq!(route_of(&["--help"]), Route::Full);
        assert_eq!(route_of(&["help", "terrain"]), Route::Full);
        assert_eq!(route_of(&[]), Route::Full);
    }

    #[test]
    fn the_light_list_names_every_light_subcommand() {
        let cmd = Cli::command();
        let mut names: Vec<&str> = cmd
            .get_subcommands()
            .map(|c| c.get_name())
            .filter(|n| *n != "help")
            .collect();
        names.sort_unstable();
        let mut light = LIGHT.to_vec();
        light.sort_unstable();
        assert_eq!(names, light);
        Cli::command().debug_assert();
    }

    #[test]
    fn each_light_subcommand_is_described_by_its_own_flags_doc_comment() {
        let cmd = Cli::command();
        let about = |name: &str| {
            cmd.find_subcommand(name)
                .and_then(|c| c.get_about())
                .map(|a| a.to_string())
                .unwrap_or_default()
        };
        assert!(
            about("terrain").starts_with("Generate a field"),
            "{}",
            about("terrain")
        );
        assert!(
            about("astar").starts_with("A*-Tripod or A*-Free"),
            "{}",
            about("astar")
        );
        assert!(
            about("plan").starts_with("Ask a running learner"),
            "{}",
            about("plan")
        );
        assert!(about("status").starts_with("Ask a running learner for its Status"));
        assert!(about("config").starts_with("Print every model parameter"));
        assert!(about("tfm").starts_with("The transition feasibility model"));
    }
}
