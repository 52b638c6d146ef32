//! `hexgait tfm sample` and `hexgait tfm check`: the transition feasibility model on JSON lines.

use std::io::{BufWriter, Write};

use anyhow::Result;
use clap::{Args, Subcommand};
use hexgait_core::tfm::GaitMode;
use hexgait_core::ModelConfig;

use super::args::FieldArgs;

/// The transition feasibility model.
#[derive(Args)]
pub struct TfmArgs {
    #[command(subcommand)]
    command: TfmCommand,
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

impl TfmArgs {
    /// Samples transitions to stdout, or checks those on stdin (exit 1 when a line was not one).
    pub fn run(self, cfg: &ModelConfig) -> Result<()> {
        let stdout = std::io::stdout();
        match self.command {
            TfmCommand::Sample {
                field,
                count,
                gait,
                policy_seed,
            } => {
                let t = crate::field(cfg, &field.one_field()?)?;
                let mut out = BufWriter::new(stdout.lock());
                crate::tfm_sample(cfg, t, gait, count, policy_seed, &mut out)?;
                out.flush()?;
            }
            TfmCommand::Check { gait } => {
                let stdin = std::io::stdin();
                let mut out = BufWriter::new(stdout.lock());
                let bad = crate::tfm_check(cfg, gait, &mut stdin.lock(), &mut out)?;
                out.flush()?;
                if bad > 0 {
                    eprintln!(
                        "hexgait: {bad} input line(s) were not valid transitions (see the error lines)"
                    );
                    std::process::exit(1);
                }
            }
        }
        Ok(())
    }
}
