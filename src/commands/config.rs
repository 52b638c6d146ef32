//! `hexgait config` and `hexgait agent-config`: every parameter with its value, as JSON.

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

/// Print every learner and schedule parameter (Table 4 and our choices) as JSON.
#[derive(Args)]
pub struct AgentConfigArgs {}

impl AgentConfigArgs {
    /// Prints the default agent configuration.
    pub fn run(self) -> Result<()> {
        println!(
            "{}",
            serde_json::to_string_pretty(&hexgait_agents::train::AgentConfig::default())?
        );
        Ok(())
    }
}
