//! `hexgait train`: one learned method trained in this process, then evaluated.

use std::path::{Path, PathBuf};

use anyhow::Result;
use clap::Args;
use hexgait_core::ModelConfig;

use super::args::{BudgetFlags, PairArgs, RunFlags};

/// Train a learned method (Hybrid-MASAC by default) on one field, checkpoint, then evaluate.
#[derive(Args)]
pub struct TrainArgs {
    /// The run.
    #[command(flatten)]
    pub flags: RunFlags,
    /// `--minutes`, `--episodes`.
    #[command(flatten)]
    budget: BudgetFlags,
    /// Fine-tune the policy of this checkpoint on the field given (Table 5).
    #[arg(long, value_name = "DIR")]
    init: Option<PathBuf>,
    #[command(flatten)]
    pairs: PairArgs,
    /// Skip the evaluation after training.
    #[arg(long)]
    no_eval: bool,
}

impl TrainArgs {
    /// Trains with `cfg` (`config`: the `--config` file it came from, if any) and prints the
    /// evaluation line.
    pub fn run(self, cfg: &ModelConfig, config: Option<&Path>) -> Result<()> {
        let PairArgs {
            pairs,
            pair_seed,
            policy,
        } = self.pairs;
        let budget = self.budget.budget()?;
        let args = crate::learn::TrainJob {
            init: self.init,
            pairs: if self.no_eval { 0 } else { pairs },
            pair_seed,
            policy,
            progress: true,
            ..self.flags.train_args(config.is_some(), budget)?
        };
        if let Some(r) = crate::learn::train(cfg, &args)? {
            println!("{}", crate::learn::eval_line(&r));
        }
        Ok(())
    }
}
