//! `hexgait config`: every model parameter with its value, as JSON.

use anyhow::Result;
use clap::Args;
use hexgait_core::ModelConfig;

/// Print every model parameter (robot, terrain, TFM, reward, game, A*) as JSON.
#[derive(Args)]
pub struct ConfigArgs {}

impl ConfigArgs {
    /// Prints `cfg` and the derived robot quantities.
    pub fn run(self, cfg: &ModelConfig) -> Result<()> {
        println!("{}", crate::config_json(cfg)?);
        Ok(())
    }
}
