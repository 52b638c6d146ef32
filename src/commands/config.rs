//! `hexgait config` and `hexgait agent-config`: every parameter with its value, as JSON.

use anyhow::Result;
use clap::Args;

pub use hexgait_cli::commands::config::ConfigArgs;

/// Print every learner and schedule parameter (Table 4 and our choices) as JSON.
#[derive(Args)]
pub struct AgentConfigArgs {}

impl AgentConfigArgs {
    /// Prints the default agent configuration.
    pub fn run(self) -> Result<()> {
        println!(
            "{}",
            serde_json::to_string_pretty(&hexgait_agents::config::AgentConfig::default())?
        );
        Ok(())
    }
}
