//! `hexgait run`: the main job on one machine (train, evaluate beside both A*, report).

use std::path::{Path, PathBuf};

use crate::positive;
use anyhow::{Context, Result};
use clap::Args;
use hexgait_agents::rollout::{EvalPolicy, EvalWeights};
use hexgait_core::ModelConfig;

use super::args::{parse_weights, tfm_worker_count, FieldArgs, GameOverrides, PairArgs};

/// The main job on one machine: train Hybrid-MASAC on the default field (E3, 150 piles), evaluate
/// it and both A* baselines, write the report. Rerunning continues or reuses what is there.
#[derive(Args)]
pub struct RunArgs {
    #[command(flatten)]
    field: FieldArgs,
    #[command(flatten)]
    pairs: PairArgs,
    /// Weights the evaluation after training plays, and the report shows: current (the policy
    /// as trained), averaged (its Polyak average) or slow-averaged (`sac.slow_average_tau`;
    /// docs/decisions.md). Default: the run's `train.eval_weights` (current);
    /// `scripts/run.sh` passes slow-averaged. Another choice on a finished run evaluates it
    /// again without training.
    #[arg(long, value_parser = parse_weights)]
    weights: Option<EvalWeights>,
    /// Also evaluate trying this many candidate steps a step, the first the TFM accepts
    /// played (beyond the paper; docs/decisions.md), into `RUN/eval-candidates-M.json` and a
    /// variant of its own in the report. 1: the paper's game only. `eval.json` is always the
    /// paper's game. Default 4 (1 with `--policy deterministic`, whose draws do not differ).
    #[arg(long)]
    candidates: Option<usize>,
    /// Training budget [minutes].
    #[arg(long, default_value_t = 30.0)]
    minutes: f64,
    /// Train through the service with this many actor processes (`hexgait up`: the learner
    /// and the actors as processes on 127.0.0.1); 0 trains in this process (`hexgait train`).
    #[arg(long, default_value_t = 1)]
    actors: usize,
    /// With --actors: TFM worker processes the actors share over iceoryx2 (0: threads).
    #[arg(long, default_value_t = 2)]
    tfm_workers: u32,
    /// Output folder for report.md, metrics.json, astar.json, the run folder and the pictures.
    #[arg(long, default_value = "out")]
    out: PathBuf,
    #[command(flatten)]
    game: GameOverrides,
    /// Serve the live view of the training on PORT of 127.0.0.1 (or HOST:PORT).
    #[arg(long, value_name = "PORT", value_parser = crate::dashboard::parse_listen)]
    dashboard: Option<std::net::SocketAddr>,
    /// Also evaluate on this many held-out fields of the kind (the reporting set,
    /// docs/results/protocol.md), A*-Free and A*-Tripod on the same pairs, into
    /// `RUN/eval-fields.json` (and with candidates `eval-fields-candidates-M.json`). 0: none.
    #[arg(long, default_value_t = 20)]
    eval_fields: usize,
    /// Seed of the first held-out field.
    #[arg(long, default_value_t = crate::REPORT_FIELD_SEED)]
    eval_field_seed: u64,
    /// Pairs on each held-out field.
    #[arg(long, default_value_t = 100)]
    eval_pairs: usize,
    /// Seed of the held-out pairs.
    #[arg(long, default_value_t = crate::REPORT_PAIR_SEED)]
    eval_pair_seed: u64,
    /// Table 1 on held-out fields: evaluate on this many fields (from --eval-field-seed,
    /// --eval-pairs pairs each) of each of the paper's nine environments (E1-E3 with 300,
    /// 200, 150 piles), one try a step, A*-Free beside, into `RUN/table1/`. 0: none.
    #[arg(long, default_value_t = 10)]
    table1_fields: usize,
    /// Leave `search` (and so `auto`) out of the held-out evaluation (by default it plans the
    /// one-try file's pairs too, with its default settings).
    #[arg(long)]
    eval_no_search: bool,
    /// A*-Free once more on an N x N grid on the held-out pairs (the strongest classical planner
    /// beside the paper's 20 x 20). 0: none.
    #[arg(long, default_value_t = 80)]
    eval_astar_fine_grid: usize,
}

impl RunArgs {
    /// Its `--obs` and `--foothold`.
    pub fn game(&self) -> GameOverrides {
        self.game
    }

    /// Runs the main job with `cfg` (`config`: its `--config` file, passed on to the service's
    /// roles) and prints the table of methods.
    pub fn run(self, cfg: &ModelConfig, config: Option<&Path>) -> Result<()> {
        let PairArgs {
            pairs,
            pair_seed,
            policy,
        } = self.pairs;
        positive("eval-pairs", self.eval_pairs)?;
        positive("pairs", pairs)?;
        let candidates = match (self.candidates, policy) {
            (Some(m), _) => m,
            (None, EvalPolicy::Stochastic) => 4,
            (None, EvalPolicy::Deterministic) => 1,
        };
        crate::candidates_flag(candidates, policy)?;
        crate::positive_minutes(self.minutes)?;
        if self.eval_astar_fine_grid > 0 {
            hexgait_core::astar::AstarParams {
                grid: self.eval_astar_fine_grid,
                ..Default::default()
            }
            .validate()
            .context("--eval-astar-fine-grid")?;
        }
        tfm_worker_count(self.tfm_workers)?;
        let service = (self.actors > 0).then(|| crate::MainJobService {
            actors: self.actors,
            tfm_workers: self.tfm_workers,
            config: config.map(Path::to_path_buf),
        });
        let out = &self.out;
        let reports = crate::run_main_job(
            cfg,
            &self.field.spec()?,
            self.field.run_seed(),
            pairs,
            pair_seed,
            policy,
            self.weights,
            candidates,
            self.minutes,
            out,
            service.as_ref(),
            self.dashboard,
            crate::HeldOut {
                fields: self.eval_fields,
                first_seed: self.eval_field_seed,
                pairs: self.eval_pairs,
                pair_seed: self.eval_pair_seed,
                table1_fields: self.table1_fields,
                search: !self.eval_no_search,
                astar_fine_grid: (self.eval_astar_fine_grid > 0)
                    .then_some(self.eval_astar_fine_grid),
            },
        )
        .with_context(|| format!("main job into {}", out.display()))?;
        println!(
            "{:<10} {:>7} {:>6} {:>12}",
            "method", "AES", "ASR", "s/pair"
        );
        for r in &reports {
            println!(
                "{:<10} {:>7.3} {:>5.0}% {:>12.3}",
                r.method,
                r.summary.aes,
                100.0 * r.summary.asr,
                r.mean_plan_seconds
            );
        }
        println!("report: {}", out.join("report.md").display());
        Ok(())
    }
}
