//! `hexgait`: the one user-facing binary. Parses flags and dispatches to the library.

use std::io::{BufWriter, Write};
use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::{Args, Parser, Subcommand};
use hexgait::{positive, FieldSpec};
use hexgait_core::terrain::EnvKind;
use hexgait_core::tfm::GaitMode;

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

#[derive(Args, Clone)]
struct FieldArgs {
    /// Environment: e1 (flat), e2 (random heights), e3 (stairs).
    #[arg(long, default_value = "e3")]
    env: EnvKind,
    /// Number of piles.
    #[arg(long, default_value_t = 150)]
    piles: usize,
    /// Seed of the field.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// A terrain JSON file (as `hexgait terrain --json` writes) instead of a generated field.
    #[arg(long, value_name = "FILE")]
    terrain: Option<PathBuf>,
}

impl FieldArgs {
    fn spec(&self) -> Result<FieldSpec> {
        positive("piles", self.piles)?;
        Ok(FieldSpec {
            env: self.env,
            piles: self.piles,
            seed: self.seed,
            file: self.terrain.clone(),
        })
    }
}

#[derive(Args, Clone)]
struct PairArgs {
    /// Start/target pairs.
    #[arg(long, default_value_t = 100)]
    pairs: usize,
    /// Seed of the start/target pairs.
    #[arg(long, default_value_t = 2)]
    pair_seed: u64,
}

#[derive(Subcommand)]
enum Command {
    /// The main job on one machine: the A* baselines on the default field, metrics and a report.
    Run {
        #[command(flatten)]
        field: FieldArgs,
        #[command(flatten)]
        pairs: PairArgs,
        /// Output folder for report.md, metrics.json and the pictures.
        #[arg(long, default_value = "out")]
        out: PathBuf,
    },
    /// Generate a field: a summary, `--json` for the piles, `--svg FILE` for a top view.
    Terrain {
        #[command(flatten)]
        field: FieldArgs,
        /// Print the terrain as JSON.
        #[arg(long)]
        json: bool,
        /// Write a top view as SVG.
        #[arg(long, value_name = "FILE")]
        svg: Option<PathBuf>,
    },
    /// Print every model parameter (robot, terrain, TFM, reward, game, A*) as JSON.
    Config,
    /// The transition feasibility model.
    Tfm {
        #[command(subcommand)]
        command: TfmCommand,
    },
    /// A*-Tripod or A*-Free on seeded start/target pairs: AES and ASR.
    Astar {
        /// tripod or free.
        #[arg(long, default_value = "free")]
        gait: GaitMode,
        #[command(flatten)]
        field: FieldArgs,
        #[command(flatten)]
        pairs: PairArgs,
        /// Print JSON.
        #[arg(long)]
        json: bool,
        /// Write the first successful plan as SVG.
        #[arg(long, value_name = "FILE")]
        svg: Option<PathBuf>,
    },
}

#[derive(Subcommand)]
enum TfmCommand {
    /// Write candidate transitions as the game produces them, one JSON object per line.
    Sample {
        #[command(flatten)]
        field: FieldArgs,
        /// Number of transitions.
        #[arg(long, default_value_t = 1000)]
        count: usize,
        /// free (random phases) or tripod (alternating tripods).
        #[arg(long, default_value = "free")]
        gait: GaitMode,
        /// Seed of the random policy and the starts.
        #[arg(long, default_value_t = 0)]
        policy_seed: u64,
    },
    /// Read transitions (JSON lines) on stdin, write one verdict per line.
    Check {
        /// free or tripod.
        #[arg(long, default_value = "free")]
        gait: GaitMode,
    },
}

fn main() -> Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::from_default_env())
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    let cfg = hexgait::load_config(cli.config.as_deref())?;
    let stdout = std::io::stdout();
    match cli.command {
        Command::Config => println!("{}", hexgait::config_json(&cfg)?),
        Command::Terrain { field, json, svg } => {
            let t = hexgait::field(&cfg, &field.spec()?)?;
            if let Some(p) = svg {
                hexgait::draw::terrain_svg(&t, &p)?;
            }
            if json {
                println!("{}", serde_json::to_string(&t)?);
            } else {
                let zs: Vec<f64> = t.piles().iter().map(|p| p.top.z).collect();
                println!(
                    "{} piles on {} ({} m square), heights {:.3}..{:.3} m",
                    t.piles().len(),
                    t.kind(),
                    t.size(),
                    zs.iter().copied().fold(f64::INFINITY, f64::min),
                    zs.iter().copied().fold(f64::NEG_INFINITY, f64::max)
                );
            }
        }
        Command::Tfm {
            command:
                TfmCommand::Sample {
                    field,
                    count,
                    gait,
                    policy_seed,
                },
        } => {
            let t = hexgait::field(&cfg, &field.spec()?)?;
            let mut out = BufWriter::new(stdout.lock());
            hexgait::tfm_sample(&cfg, t, gait, count, policy_seed, &mut out)?;
            out.flush()?;
        }
        Command::Tfm {
            command: TfmCommand::Check { gait },
        } => {
            let stdin = std::io::stdin();
            let mut out = BufWriter::new(stdout.lock());
            let bad = hexgait::tfm_check(&cfg, gait, &mut stdin.lock(), &mut out)?;
            out.flush()?;
            if bad > 0 {
                eprintln!(
                    "hexgait: {bad} input line(s) were not valid transitions (see the error lines)"
                );
                std::process::exit(1);
            }
        }
        Command::Astar {
            gait,
            field,
            pairs: PairArgs { pairs, pair_seed },
            json,
            svg,
        } => {
            positive("pairs", pairs)?;
            let t = hexgait::field(&cfg, &field.spec()?)?;
            let r = hexgait::run_astar(&cfg, &t, gait, pairs, pair_seed, !json)?;
            if let Some(p) = svg {
                let robot = hexgait_core::robot::Robot::new(cfg.robot.clone())?;
                if r.draw_first_plan(&t, &robot, cfg.game.target_radius, &p)?
                    .is_none()
                {
                    eprintln!("hexgait: no successful plan to draw");
                }
            }
            if json {
                println!("{}", serde_json::to_string(&r)?);
            } else {
                println!(
                    "{}: AES {:.3}, ASR {:.0}% over {} pairs",
                    r.method,
                    r.summary.aes,
                    100.0 * r.summary.asr,
                    pairs
                );
            }
        }
        Command::Run {
            field,
            pairs: PairArgs { pairs, pair_seed },
            out,
        } => {
            positive("pairs", pairs)?;
            let reports = hexgait::run_main_job(&cfg, &field.spec()?, pairs, pair_seed, &out)
                .with_context(|| format!("main job into {}", out.display()))?;
            println!(
                "{:<10} {:>7} {:>6} {:>12}",
                "method", "AES", "ASR", "s/pair"
            );
            for r in &reports {
                println!(
                    "{:<10} {:>7.3} {:>5.0}% {:>12.3}",
                    r.method,
                    r.summary.aes,
                    100.0 * r.summary.asr,
                    r.mean_plan_seconds
                );
            }
            println!("report: {}", out.join("report.md").display());
        }
    }
    Ok(())
}
