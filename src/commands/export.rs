//! `hexgait export`: a checkpoint's policy alone, for `hexgait serve`.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;
use hexgait_agents::rollout::EvalWeights;

use super::args::parse_weights;

/// Write a checkpoint's policy alone (no critics, temperatures or optimiser state), with the
/// game it plays, into a folder `hexgait serve --checkpoint` takes (docs/cli.md).
#[derive(Args)]
pub struct ExportArgs {
    /// Run folder written by `hexgait train` (or the service).
    #[arg(long, value_name = "DIR")]
    checkpoint: PathBuf,
    /// Weights to keep: current, averaged or slow-averaged. Default: the run's
    /// `train.eval_weights`.
    #[arg(long, value_parser = parse_weights)]
    weights: Option<EvalWeights>,
    /// The folder to write (`policy.json`, `policy.ot`).
    #[arg(long, value_name = "DIR")]
    out: PathBuf,
}

impl ExportArgs {
    /// Writes the export and prints one line about it.
    pub fn run(self) -> Result<()> {
        let Self {
            checkpoint,
            weights,
            out,
        } = self;
        let weights = match weights {
            Some(w) => w,
            None => {
                hexgait_agents::checkpoint::read_checkpoint_meta(&checkpoint)
                    .with_context(|| format!("loading checkpoint {}", checkpoint.display()))?
                    .agent
                    .train
                    .eval_weights
            }
        };
        let e = hexgait_agents::export::export_policy(&checkpoint, weights, &out)
            .with_context(|| format!("exporting {}", checkpoint.display()))?;
        let bytes = std::fs::metadata(out.join(&e.tensors))
            .map(|m| m.len())
            .unwrap_or(0);
        println!(
            "{}: {} policy ({} weights, trained on {}, {} updates), {:.0} KiB",
            out.display(),
            e.method,
            e.weights.name(),
            e.trained_on,
            e.counters.updates,
            bytes as f64 / 1024.0
        );
        Ok(())
    }
}
