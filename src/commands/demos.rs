//! `hexgait demos`: A*-Free plans on training fields, turned into Hybrid-MASAC's own actions and
//! written once as demonstrations ([`hexgait_agents::demos`]).

use std::path::PathBuf;
use std::sync::Arc;

use anyhow::{bail, Context, Result};
use clap::Args;
use hexgait_agents::demos::{
    demonstrate_all, read_demos_meta, reasons, save_demos, DemosMeta, Expressed, DEMOS_VERSION,
};
use hexgait_agents::Method;
use hexgait_core::game::Game;
use hexgait_core::metrics::evaluation_pairs;
use hexgait_core::terrain::{EnvKind, FieldFamily};
use hexgait_core::tfm::GaitMode;
use hexgait_core::ModelConfig;

use super::args::GameOverrides;
use crate::protocol::TRAIN_SEEDS_BELOW;
use hexgait_cli::positive;

/// Plan seeded pairs on training fields with A*-Free, express every plan step as Hybrid-MASAC's
/// hybrid action, and write the steps as demonstrations (`DIR/demos.json`, `DIR/demos.ot`),
/// saying how many steps became actions and why not the rest.
#[derive(Args)]
pub struct DemosArgs {
    /// Kind of the fields.
    #[arg(long, default_value = "e3")]
    env: EnvKind,
    /// Piles of each field.
    #[arg(long, default_value_t = 150)]
    piles: usize,
    /// Fields, seeds --field-seed on (training seeds only: below 20 001).
    #[arg(long, default_value_t = 100)]
    fields: usize,
    /// Seed of the first field.
    #[arg(long, default_value_t = 1)]
    field_seed: u64,
    /// Pairs planned on each field.
    #[arg(long, default_value_t = 10)]
    pairs: usize,
    /// Seed of the pairs.
    #[arg(long, default_value_t = 3)]
    pair_seed: u64,
    /// A*-Free's grid cells per side (the paper's is 20; finer plans take shorter steps).
    #[arg(long, default_value_t = 80)]
    grid: usize,
    /// Plan with A* held to the policy's action bounds (`astar.action_bounds`), so that every
    /// step of its plans can be expressed; by default appendix D's A*, which knows only the TFM.
    #[arg(long)]
    bounded: bool,
    #[command(flatten)]
    game: GameOverrides,
    /// Folder to write (a folder holding these demonstrations already is reused as it is).
    #[arg(long, value_name = "DIR")]
    out: PathBuf,
}

impl DemosArgs {
    /// Its `--obs` and `--foothold` (applied to the model configuration before [`Self::run`]).
    pub fn game(&self) -> GameOverrides {
        self.game
    }

    /// Makes (or reuses) the demonstrations with `cfg` (its `game` already set from `--obs` and
    /// `--foothold`) and prints what they hold.
    pub fn run(self, cfg: &ModelConfig) -> Result<()> {
        positive("fields", self.fields)?;
        positive("pairs", self.pairs)?;
        // Taken before the work: the tree as it was when the command began.
        let prov = hexgait_cli::Provenance::here();
        let mut model = cfg.clone();
        model.astar.grid = self.grid;
        model.astar.action_bounds = self.bounded;
        model.validate().context("--grid")?;
        let family = FieldFamily::of_kind(
            self.env,
            positive("piles", self.piles)?,
            self.field_seed,
            self.fields,
        );
        family.validate()?;
        if family.seeds().end > TRAIN_SEEDS_BELOW {
            bail!(
                "the fields {} reach seed {TRAIN_SEEDS_BELOW} or above, the tuning and reporting fields (docs/results/protocol.md): demonstrations come from training fields",
                family.label()
            );
        }
        let method = Method::HybridMasac;
        if let Ok(m) = read_demos_meta(&self.out) {
            if (
                &m.family,
                m.pairs,
                m.pair_seed,
                &m.model.astar,
                &m.model.game,
            ) == (
                &family,
                self.pairs,
                self.pair_seed,
                &model.astar,
                &model.game,
            ) {
                println!(
                    "{}: these demonstrations are there already; reused",
                    self.out.display()
                );
                println!("{}", line(&m.expressed, m.reached, m.experiences));
                return Ok(());
            }
            bail!(
                "{} holds other demonstrations ({}, {} pairs, grid {}): give another --out",
                self.out.display(),
                m.family.label(),
                m.pairs,
                m.grid
            );
        }
        let tfm = model.build_tfm(GaitMode::Free)?;
        let robot = tfm.robot().clone();
        let mut demos = Vec::new();
        let mut total = Expressed::default();
        let mut reached = 0u64;
        for i in 0..family.count {
            let (_, seed) = family.member(i);
            let terrain = Arc::new(
                family
                    .generate(i, &model.terrain)
                    .with_context(|| format!("generating field {i} of {}", family.label()))?,
            );
            let starts = evaluation_pairs(&tfm, &terrain, &model.game, self.pairs, self.pair_seed)?;
            let mut planner = hexgait_core::astar::Planner::new(
                tfm.with_mode(GaitMode::Free),
                &terrain,
                model.game.clone(),
                &model.astar,
            )?;
            let plans: Vec<_> = starts
                .iter()
                .filter_map(|s| planner.plan(s).plan.map(|p| (s, p)))
                .collect();
            reached += plans.len() as u64;
            let mut game = Game::new(
                robot.clone(),
                terrain.clone(),
                model.game.clone(),
                starts[0],
            )?;
            let c = demonstrate_all(
                method,
                &mut game,
                &tfm,
                plans.iter().map(|(s, p)| (*s, p)),
                &mut demos,
            )?;
            total = total + c;
            eprintln!(
                "field {}/{} (seed {seed}): A*-Free reached {} of {} pairs; {} of {} plan steps expressed",
                i + 1,
                family.count,
                plans.len(),
                starts.len(),
                c.expressed,
                c.steps
            );
        }
        let meta = DemosMeta {
            version: DEMOS_VERSION,
            method,
            model,
            family,
            pairs: self.pairs,
            pair_seed: self.pair_seed,
            grid: self.grid,
            reached,
            expressed: total,
            experiences: demos.len(),
            commit: prov.commit,
            command: prov.command,
        };
        save_demos(&self.out, &meta, &demos)
            .with_context(|| format!("writing {}", self.out.display()))?;
        println!("{}", line(&total, reached, demos.len()));
        Ok(())
    }
}

/// The summary line: steps expressed, plans whole, and why the rest stopped.
fn line(c: &Expressed, reached: u64, experiences: usize) -> String {
    let pct = |n: u64, d: u64| 100.0 * n as f64 / d.max(1) as f64;
    let why: Vec<String> = reasons(c)
        .iter()
        .filter(|(_, n)| *n > 0)
        .map(|(name, n)| format!("{name} {n}"))
        .collect();
    format!(
        "{} demonstrations: {} of {} plan steps expressed ({:.1}%), {} of {} plans whole ({:.1}%; A*-Free reached {reached} pairs); plans stopped by: {}",
        experiences,
        c.expressed,
        c.steps,
        pct(c.expressed, c.steps),
        c.whole,
        c.plans,
        pct(c.whole, c.plans),
        if why.is_empty() { "nothing".to_string() } else { why.join(", ") }
    )
}
