//! `hexgait eval`: a checkpoint on seeded start/target pairs, on its own field, another one, or
//! many fields beside A*.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use clap::Args;
use hexgait_agents::rollout::EvalWeights;
use hexgait_agents::search::SearchParams;
use hexgait_cli::{positive, FieldSpec};
use hexgait_core::terrain::EnvKind;
use hexgait_core::ModelConfig;

use super::args::{parse_weights, PairArgs};

/// Evaluate a checkpoint on seeded start/target pairs: AER, AES, ASR.
#[derive(Args)]
pub struct EvalArgs {
    /// Run folder written by `hexgait train`.
    #[arg(long, value_name = "DIR")]
    checkpoint: PathBuf,
    #[command(flatten)]
    pairs: PairArgs,
    #[command(flatten)]
    other: OtherField,
    /// Print JSON (aer, aes, asr, gaits, ...; `--full` adds every plan).
    #[arg(long)]
    json: bool,
    /// With --json: include every pair's plan.
    #[arg(long)]
    full: bool,
    /// Also write the full JSON to this file.
    #[arg(long, value_name = "FILE")]
    out: Option<PathBuf>,
    /// Weights to play: current (the policy as trained), averaged (its Polyak average, the
    /// target policy) or slow-averaged (a slower average, `sac.slow_average_tau`;
    /// docs/decisions.md). Default: the run's `train.eval_weights` (current
    /// unless its agent config says otherwise).
    #[arg(long, value_parser = parse_weights)]
    weights: Option<EvalWeights>,
    /// Candidate steps drawn per step (1 to 64, with the stochastic policy): all are checked
    /// by the feasibility model at once and the first it accepts is played, a step counting
    /// once. 1, the default, is the paper's game (one try a step, an infeasible one
    /// reverted); more plans with the TFM in the loop, beyond the paper
    /// (docs/decisions.md).
    #[arg(long, default_value_t = 1)]
    candidates: usize,
}

#[derive(Args, Clone)]
struct OtherField {
    /// Evaluate on another field (transfer): e1, e2 or e3. Default: the checkpoint's own field.
    #[arg(long)]
    env: Option<EnvKind>,
    /// Piles of the other field (default 150).
    #[arg(long)]
    piles: Option<usize>,
    /// Seed of the other field (default: the checkpoint's seed).
    #[arg(long)]
    seed: Option<u64>,
    /// A terrain JSON file to evaluate on.
    #[arg(long, value_name = "FILE")]
    terrain: Option<PathBuf>,
    /// Evaluate on this many fields of the kind (--env, default the checkpoint's), seeds
    /// --field-seed, --field-seed + 1, ..., with A*-Free and A*-Tripod on the same pairs, and
    /// write one JSON with every field and the mean ± standard deviation over them
    /// (docs/cli.md; the seed ranges for tuning and reporting: docs/results/protocol.md).
    #[arg(long, requires = "field_seed", conflicts_with_all = ["terrain", "seed"])]
    fields: Option<usize>,
    /// With --fields: the seed of the first field.
    #[arg(long, requires = "fields")]
    field_seed: Option<u64>,
    /// With --fields: the learned policy only, no A* beside it.
    #[arg(long, requires = "fields")]
    no_astar: bool,
    /// With --fields: A*-Free once more on an N x N grid (the strongest classical planner beside
    /// the paper's 20 x 20; 80 is the finest that stays within a second a plan here).
    #[arg(long, requires = "fields", value_name = "N")]
    astar_fine_grid: Option<usize>,
    #[command(flatten)]
    search: SearchArgs,
}

/// `search`, the policy-guided best-first search (docs/cli.md, `hexgait_agents::search`).
#[derive(Args, Clone)]
pub struct SearchArgs {
    /// With --fields: run `search` on the same pairs too.
    #[arg(long, requires = "fields")]
    search: bool,
    /// Steps asked of the policy per expanded node (its most likely and draws).
    #[arg(long, default_value_t = SearchParams::default().samples)]
    search_samples: usize,
    /// Most nodes a search expands.
    #[arg(long, default_value_t = SearchParams::default().max_expansions)]
    search_expansions: usize,
    /// Weight of the distance left in the order of nodes (1: A*'s; more: greedier).
    #[arg(long, default_value_t = SearchParams::default().weight)]
    search_weight: f64,
    /// Expansions of one node at most.
    #[arg(long, default_value_t = SearchParams::default().visits)]
    search_visits: usize,
    /// Ask the TFM about proposals the game already shows infeasible too (no prefilter).
    #[arg(long)]
    search_no_prefilter: bool,
}

impl SearchArgs {
    /// The settings, checked.
    pub fn params(&self) -> Result<SearchParams> {
        let p = SearchParams {
            samples: self.search_samples,
            max_expansions: self.search_expansions,
            weight: self.search_weight,
            visits: self.search_visits,
            prefilter: !self.search_no_prefilter,
        };
        p.validate()?;
        Ok(p)
    }
}

impl EvalArgs {
    /// Evaluates and prints the summary line (or JSON); with `--fields`, on many fields.
    pub fn run(self, cfg: &ModelConfig) -> Result<()> {
        positive("pairs", self.pairs.pairs)?;
        super::args::candidates_flag(self.candidates, self.pairs.policy)?;
        // The folder of --out made before the work, not found missing after it.
        if let Some(dir) = self.out.as_deref().and_then(Path::parent) {
            if !dir.as_os_str().is_empty() {
                std::fs::create_dir_all(dir)
                    .with_context(|| format!("--out: cannot make the folder {}", dir.display()))?;
            }
        }
        if let (Some(count), Some(first)) = (self.other.fields, self.other.field_seed) {
            return self.run_fields(count, first);
        }
        let Self {
            checkpoint,
            pairs:
                PairArgs {
                    pairs,
                    pair_seed,
                    policy,
                },
            other,
            json,
            full,
            out,
            weights,
            candidates,
        } = self;
        let terrain = if other.env.is_some()
            || other.terrain.is_some()
            || other.piles.is_some()
            || other.seed.is_some()
        {
            let meta = hexgait_agents::checkpoint::read_checkpoint_meta(&checkpoint)
                .with_context(|| format!("loading checkpoint {}", checkpoint.display()))?;
            let env = match other.env {
                Some(e) => e,
                None => meta.field.env.parse().map_err(anyhow::Error::msg)?,
            };
            let spec = FieldSpec {
                file: other.terrain,
                ..FieldSpec::one(
                    env,
                    positive("piles", other.piles.unwrap_or(meta.field.piles))?,
                    other.seed.or(meta.field.seed).unwrap_or(1),
                )
            };
            Some(hexgait_cli::field(cfg, &spec)?)
        } else {
            None
        };
        let mut r = crate::learn::eval_checkpoint(
            &checkpoint,
            terrain,
            pairs,
            pair_seed,
            policy,
            candidates,
            weights,
        )?;
        if let Some(p) = out {
            hexgait_agents::durable::write_atomic(&p, serde_json::to_string(&r)?.as_bytes())?;
        }
        if json {
            if !full {
                r.pairs.clear();
            }
            println!("{}", serde_json::to_string(&r)?);
        } else {
            println!("{}", crate::learn::eval_line(&r));
        }
        Ok(())
    }

    /// `--fields COUNT --field-seed FIRST`: the fields of the kind from seed `first`, beside A*.
    fn run_fields(self, count: usize, first: u64) -> Result<()> {
        let (other, checkpoint) = (&self.other, &self.checkpoint);
        let (env, piles) = match (other.env, other.piles) {
            (Some(e), Some(p)) => (e, p),
            (e, p) => {
                let (te, tp) = crate::fields_eval::trained_kind(checkpoint)?;
                (e.unwrap_or(te), p.unwrap_or(tp))
            }
        };
        let family = hexgait_core::terrain::FieldFamily::of_kind(
            env,
            positive("piles", piles)?,
            first,
            positive("fields", count)?,
        );
        let e = crate::fields_eval::eval_fields(
            checkpoint,
            &crate::fields_eval::FieldsEvalArgs {
                family,
                pairs: self.pairs.pairs,
                pair_seed: self.pairs.pair_seed,
                policy: self.pairs.policy,
                candidates: self.candidates,
                weights: self.weights,
                astar: !other.no_astar,
                search: other
                    .search
                    .search
                    .then(|| other.search.params())
                    .transpose()?,
                astar_fine_grid: other.astar_fine_grid,
                progress: true,
            },
        )?;
        if let Some(p) = &self.out {
            hexgait_agents::durable::write_atomic(p, serde_json::to_string_pretty(&e)?.as_bytes())?;
        }
        if self.json {
            println!("{}", serde_json::to_string(&e)?);
        } else {
            println!("{}", crate::fields_eval::record::fields_eval_line(&e));
        }
        Ok(())
    }
}
