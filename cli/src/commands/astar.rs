//! `hexgait astar`: A*-Tripod or A*-Free on seeded start/target pairs.

use std::path::PathBuf;

use crate::positive;
use anyhow::Result;
use clap::Args;
use hexgait_core::tfm::GaitMode;
use hexgait_core::ModelConfig;

use super::args::{FieldArgs, PairArgs};

/// A*-Tripod or A*-Free on seeded start/target pairs: AES and ASR.
#[derive(Args)]
pub struct AstarArgs {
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
    /// Plan each pair with a new planner, its edge cache empty (a user's first query on a
    /// field; the time a `Plan` request takes). Default: one planner for every pair, so later
    /// pairs reuse the edges earlier ones checked. The plans are the same either way.
    #[arg(long)]
    cold_cache: bool,
}

impl AstarArgs {
    /// Plans every pair and prints the summary line (or JSON).
    pub fn run(self, cfg: &ModelConfig) -> Result<()> {
        let PairArgs {
            pairs, pair_seed, ..
        } = self.pairs;
        positive("pairs", pairs)?;
        let t = crate::field(cfg, &self.field.one_field()?)?;
        let view = if self.json {
            crate::ProgressView::Silent
        } else {
            crate::ProgressView::Bar
        };
        let r = crate::run_astar(
            cfg,
            &t,
            self.gait,
            pairs,
            pair_seed,
            view,
            if self.cold_cache {
                crate::EdgeCache::Cold
            } else {
                crate::EdgeCache::Warm
            },
        )?;
        if let Some(p) = self.svg {
            let robot = hexgait_core::robot::Robot::new(cfg.robot.clone())?;
            if r.draw_first_plan(&t, &robot, cfg.game.target_radius, &p)?
                .is_none()
            {
                eprintln!("hexgait: no successful plan to draw");
            }
        }
        if self.json {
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
        Ok(())
    }
}
