//! `hexgait terrain`: one field, summarised, as JSON or drawn.

use std::path::PathBuf;

use anyhow::Result;
use clap::Args;
use hexgait_core::ModelConfig;

use super::args::FieldArgs;

/// Generate a field: a summary, `--json` for the piles, `--svg FILE` for a top view.
#[derive(Args)]
pub struct TerrainArgs {
    #[command(flatten)]
    field: FieldArgs,
    /// Print the terrain as JSON.
    #[arg(long)]
    json: bool,
    /// Write a top view as SVG.
    #[arg(long, value_name = "FILE")]
    svg: Option<PathBuf>,
}

impl TerrainArgs {
    /// Makes the field with `cfg` and prints (and draws) it.
    pub fn run(self, cfg: &ModelConfig) -> Result<()> {
        let t = crate::field(cfg, &self.field.one_field()?)?;
        if let Some(p) = self.svg {
            crate::draw::terrain_svg(&t, &p)?;
        }
        if self.json {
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
        Ok(())
    }
}
