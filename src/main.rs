//! `hexgait`: the one user-facing binary. Parses flags and dispatches to the library.

use std::io::{BufWriter, Write};
use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::{Args, Parser, Subcommand};
use hexgait::{positive, EnvChoice, FieldSpec};
use hexgait_agents::rollout::{EvalPolicy, EvalWeights};
use hexgait_core::terrain::EnvKind;
use hexgait_core::tfm::GaitMode;

/// Free-gait motion planning for a hexapod on plum blossom piles.
#[derive(Parser)]
#[command(name = "hexgait", version, about)]
struct Cli {
    /// JSON file with model parameters (any subset of `hexgait config`; the rest are defaults).
    #[arg(long, global = true, value_name = "FILE")]
    config: Option<PathBuf>,
    #[command(subcommand)]
    command: Command,
}

#[derive(Args, Clone)]
struct FieldArgs {
    /// Environment: e1 (flat), e2 (random heights), e3 (stairs) [default: e3]; with --fields
    /// also mixed (E1, E2 and E3 in turn).
    #[arg(long, value_parser = EnvChoice::parse)]
    env: Option<EnvChoice>,
    /// Train over a family of this many fields (train, learner, up, run): field i has seed
    /// --field-seed + i (kinds in turn with --env mixed), and each episode plays a field drawn
    /// from the family (docs/results/protocol.md gives the seed ranges) [default: 1, one field].
    #[arg(long)]
    fields: Option<usize>,
    /// Number of piles [default: 150].
    #[arg(long)]
    piles: Option<usize>,
    /// Seed [default: 1]: of the field, and with `train` also of the run (networks, episode
    /// starts, warm-up, minibatches).
    #[arg(long)]
    seed: Option<u64>,
    /// Seed of the field when it differs from --seed, so several training seeds share one field.
    #[arg(long)]
    field_seed: Option<u64>,
    /// A terrain JSON file (as `hexgait terrain --json` writes) instead of a generated field.
    #[arg(long, value_name = "FILE")]
    terrain: Option<PathBuf>,
}

impl FieldArgs {
    /// The field or family given (train, learner, up, run).
    fn spec(&self) -> Result<FieldSpec> {
        let piles = positive("piles", self.piles.unwrap_or(150))?;
        let fields = positive("fields", self.fields.unwrap_or(1))?;
        let mixed = self.env == Some(EnvChoice::Mixed);
        if mixed && self.fields.is_none() {
            anyhow::bail!("--env mixed is a family of fields: give --fields N (3 or more)");
        }
        if (fields > 1 || mixed) && self.terrain.is_some() {
            anyhow::bail!("--terrain names one field: it excludes --fields and --env mixed");
        }
        Ok(FieldSpec {
            env: match self.env {
                Some(EnvChoice::One(k)) => k,
                Some(EnvChoice::Mixed) => EnvKind::E1,
                None => EnvKind::E3,
            },
            piles,
            seed: self.field_seed.unwrap_or(self.run_seed()),
            file: self.terrain.clone(),
            fields,
            mixed,
        })
    }

    /// One field (terrain, tfm sample, astar, serve, plan): --fields and --env mixed refused.
    fn one_field(&self) -> Result<FieldSpec> {
        if self.fields.is_some() || self.env == Some(EnvChoice::Mixed) {
            anyhow::bail!(
                "this command takes one field: drop --fields and --env mixed (they are for train, learner, up and run)"
            );
        }
        self.spec()
    }

    /// The run's seed (`--seed`, default 1).
    fn run_seed(&self) -> u64 {
        self.seed.unwrap_or(1)
    }

    /// What was given on the command line, for `--resume` to hold against the checkpoint.
    fn given(&self) -> hexgait::learn::GivenField {
        hexgait::learn::GivenField {
            env: match self.env {
                Some(EnvChoice::One(k)) => Some(k),
                _ => None,
            },
            fields: self.fields,
            mixed: self.env == Some(EnvChoice::Mixed),
            piles: self.piles,
            seed: self.seed,
            field_seed: self.field_seed,
            terrain: self.terrain.clone(),
        }
    }
}

/// What names a training run: `train`, `learner` and `up` take the same flags.
#[derive(Args, Clone)]
struct RunFlags {
    /// hybrid-masac, masac, sac-free, sac-tripod or hfg-drl [default: hybrid-masac].
    #[arg(long)]
    method: Option<String>,
    #[command(flatten)]
    field: FieldArgs,
    /// Run folder: checkpoint.json, weights, curve.json (and eval.json after `train`; replay/
    /// and spool/ of the service).
    #[arg(long)]
    out: PathBuf,
    /// Continue the run saved in --out (flags that would change it are refused).
    #[arg(long)]
    resume: bool,
    /// Learner and schedule parameters (JSON, any subset of `hexgait agent-config`).
    #[arg(long, value_name = "FILE")]
    agent_config: Option<PathBuf>,
    /// What each leg agent observes: paper (eq. 12, the default), local (eq. 12 and the piles
    /// nearest each foot, nearest first) or sectors (eq. 12 and the nearest pile in each
    /// direction from each foot; docs/decisions.md). Sets `game.observation` of the model
    /// configuration.
    #[arg(long, value_name = "MODE", value_parser = hexgait_core::game::ObservationMode::parse)]
    obs: Option<hexgait_core::game::ObservationMode>,
    /// Which pile a swing foot lands on: nearest (the paper, the default: the pile nearest the
    /// aimed point) or reachable (the nearest of `game.foothold_candidates` piles inside the
    /// leg's workspace; beyond the paper, docs/decisions.md). Sets `game.foothold` of the model
    /// configuration.
    #[arg(long, value_name = "RULE", value_parser = hexgait_core::game::FootholdRule::parse)]
    foothold: Option<hexgait_core::game::FootholdRule>,
    /// Serve the live view (web page: curves, counters, the newest evaluation plan) on PORT of
    /// 127.0.0.1, or on HOST:PORT; port 0 picks a free one. Off unless given.
    #[arg(long, value_name = "PORT", value_parser = hexgait::dashboard::parse_listen)]
    dashboard: Option<std::net::SocketAddr>,
}

impl RunFlags {
    /// The run as `hexgait::learn::train` takes it, with no evaluation and no progress bar.
    fn train_args(
        self,
        model_config: bool,
        budget: hexgait_agents::train::Budget,
    ) -> Result<hexgait::learn::TrainArgs> {
        let given_method = self
            .method
            .as_deref()
            .map(hexgait_agents::Method::parse)
            .transpose()?;
        Ok(hexgait::learn::TrainArgs {
            method: given_method.unwrap_or(hexgait_agents::Method::HybridMasac),
            field: self.field.spec()?,
            seed: self.field.run_seed(),
            given: hexgait::learn::Given {
                method: given_method,
                field: self.field.given(),
                model_config,
                obs: self.obs,
                foothold: self.foothold,
            },
            budget,
            out: self.out,
            resume: self.resume,
            init: None,
            agent: self.agent_config,
            pairs: 0,
            pair_seed: 0,
            policy: EvalPolicy::Stochastic,
            progress: false,
            dashboard: self.dashboard,
        })
    }
}

#[derive(Args, Clone)]
struct PairArgs {
    /// Start/target pairs.
    #[arg(long, default_value_t = 100)]
    pairs: usize,
    /// Seed of the start/target pairs (and of a stochastic policy's draws).
    #[arg(long, default_value_t = 2)]
    pair_seed: u64,
    /// Policy of the evaluation: stochastic (draws, seeded) or deterministic (most likely phase,
    /// mean action). A* ignores it.
    #[arg(long, default_value = "stochastic", value_parser = parse_policy)]
    policy: EvalPolicy,
}

fn parse_policy(s: &str) -> std::result::Result<EvalPolicy, String> {
    EvalPolicy::parse(s).map_err(|e| e.to_string())
}

fn parse_weights(s: &str) -> std::result::Result<EvalWeights, String> {
    EvalWeights::parse(s).map_err(|e| e.to_string())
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
}

#[derive(Subcommand)]
enum Command {
    /// Train a learned method (Hybrid-MASAC by default) on one field, checkpoint, then evaluate.
    Train {
        #[command(flatten)]
        run: RunFlags,
        /// Wall-clock budget of this invocation [minutes].
        #[arg(long)]
        minutes: Option<f64>,
        /// Budget in training episodes (totals, counting earlier invocations of a resumed run).
        #[arg(long)]
        episodes: Option<u64>,
        /// Fine-tune the policy of this checkpoint on the field given (Table 5).
        #[arg(long, value_name = "DIR")]
        init: Option<PathBuf>,
        #[command(flatten)]
        pairs: PairArgs,
        /// Skip the evaluation after training.
        #[arg(long)]
        no_eval: bool,
    },
    /// Evaluate a checkpoint on seeded start/target pairs: AER, AES, ASR.
    Eval {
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
    },
    /// Write Tables 1, 2 and 5 and the figures for recorded runs, beside the paper's numbers.
    Report {
        /// Run folders, or folders holding run folders (two levels deep).
        #[arg(long, required_unless_present = "docs", value_name = "DIR")]
        runs: Vec<PathBuf>,
        /// Instead of a report: rewrite the generated figure blocks of these Markdown files
        /// (`<!-- figures: JSON view=V -->`, docs/cli.md) from the JSON each names.
        #[arg(long, value_name = "FILE", num_args = 1.., conflicts_with = "runs")]
        docs: Vec<PathBuf>,
        /// With --docs: change nothing, list the blocks that differ from their JSON, and fail
        /// if any does.
        #[arg(long, requires = "docs")]
        check: bool,
        /// With --docs: the folder the blocks' JSON paths are relative to.
        #[arg(long, default_value = ".", requires = "docs")]
        root: PathBuf,
        /// A* results (`hexgait astar --json` output or `hexgait run`'s astar.json).
        #[arg(long, value_name = "FILE")]
        astar: Vec<PathBuf>,
        /// The Markdown file to write; figures go next to it.
        #[arg(long, default_value = "report/report.md")]
        out: PathBuf,
        /// A text file with the commands that made the runs, quoted in the report.
        #[arg(long, value_name = "FILE")]
        commands: Option<PathBuf>,
    },
    /// Print every learner and schedule parameter (Table 4 and our choices) as JSON.
    AgentConfig,
    /// Write a checkpoint's policy alone (no critics, temperatures or optimiser state), with the
    /// game it plays, into a folder `hexgait serve --checkpoint` takes (docs/cli.md).
    Export {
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
    },
    /// The main job on one machine: train Hybrid-MASAC on the default field (E3, 150 piles), evaluate
    /// it and both A* baselines, write the report. Rerunning continues or reuses what is there.
    Run {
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
        /// What each leg agent observes: paper (eq. 12, the default), local (with the piles
        /// nearest each foot) or sectors (the nearest pile per direction); such a run's folder
        /// ends in `-local` or `-sectors`.
        #[arg(long, value_name = "MODE", value_parser = hexgait_core::game::ObservationMode::parse)]
        obs: Option<hexgait_core::game::ObservationMode>,
        /// Which pile a swing foot lands on: nearest (the paper, the default) or reachable (the
        /// nearest pile inside the leg's workspace, beyond the paper); a reachable run's folder
        /// ends in `-reachable`.
        #[arg(long, value_name = "RULE", value_parser = hexgait_core::game::FootholdRule::parse)]
        foothold: Option<hexgait_core::game::FootholdRule>,
        /// Serve the live view of the training on PORT of 127.0.0.1 (or HOST:PORT).
        #[arg(long, value_name = "PORT", value_parser = hexgait::dashboard::parse_listen)]
        dashboard: Option<std::net::SocketAddr>,
        /// Also evaluate on this many held-out fields of the kind (the reporting set,
        /// docs/results/protocol.md), A*-Free and A*-Tripod on the same pairs, into
        /// `RUN/eval-fields.json` (and with candidates `eval-fields-candidates-M.json`). 0: none.
        #[arg(long, default_value_t = 20)]
        eval_fields: usize,
        /// Seed of the first held-out field.
        #[arg(long, default_value_t = hexgait::REPORT_FIELD_SEED)]
        eval_field_seed: u64,
        /// Pairs on each held-out field.
        #[arg(long, default_value_t = 100)]
        eval_pairs: usize,
        /// Seed of the held-out pairs.
        #[arg(long, default_value_t = hexgait::REPORT_PAIR_SEED)]
        eval_pair_seed: u64,
        /// Table 1 on held-out fields: evaluate on this many fields (from --eval-field-seed,
        /// --eval-pairs pairs each) of each of the paper's nine environments (E1-E3 with 300,
        /// 200, 150 piles), one try a step, A*-Free beside, into `RUN/table1/`. 0: none.
        #[arg(long, default_value_t = 10)]
        table1_fields: usize,
    },
    /// Generate a field: a summary, `--json` for the piles, `--svg FILE` for a top view.
    Terrain {
        #[command(flatten)]
        field: FieldArgs,
        /// Print the terrain as JSON.
        #[arg(long)]
        json: bool,
        /// Write a top view as SVG.
        #[arg(long, value_name = "FILE")]
        svg: Option<PathBuf>,
    },
    /// Print every model parameter (robot, terrain, TFM, reward, game, A*) as JSON.
    Config,
    /// The transition feasibility model.
    Tfm {
        #[command(subcommand)]
        command: TfmCommand,
    },
    /// Serve the live view of run folders (finished or running), side by side, until Ctrl-C.
    Dashboard {
        /// A run folder, or a folder holding run folders (two levels deep).
        #[arg(long, value_name = "DIR")]
        runs: PathBuf,
        /// PORT on 127.0.0.1, or HOST:PORT.
        #[arg(long, default_value = "6006", value_parser = hexgait::dashboard::parse_listen)]
        listen: std::net::SocketAddr,
        /// Require this token from the page (`?token=` in its address) and API clients.
        #[arg(long, env = "HEXGAIT_TOKEN", hide_env_values = true)]
        token: Option<String>,
    },
    /// The learner role: replay buffer with a durable log, updates, weight broadcast, Status and
    /// Plan over gRPC; actors (`hexgait actor`, or any client of proto/) push transitions to it.
    Learner {
        #[command(flatten)]
        run: RunFlags,
        /// Address to listen on (port 0: a free port, printed on the first line).
        #[arg(long, default_value = "127.0.0.1:50051")]
        listen: std::net::SocketAddr,
        /// Require this bearer token from actors and clients (or set HEXGAIT_TOKEN).
        #[arg(long, env = "HEXGAIT_TOKEN", hide_env_values = true)]
        token: Option<String>,
        /// Stop after this many updates in total.
        #[arg(long)]
        max_updates: Option<u64>,
        /// Stop after this many minutes.
        #[arg(long)]
        minutes: Option<f64>,
        /// Updates between two published policy versions.
        #[arg(long, default_value_t = 25)]
        publish_every: u64,
        /// TLS certificate chain (PEM); with --tls-key the server speaks TLS.
        #[arg(long, value_name = "FILE")]
        tls_cert: Option<PathBuf>,
        /// TLS private key (PEM).
        #[arg(long, value_name = "FILE")]
        tls_key: Option<PathBuf>,
    },
    /// One machine, one command: the learner and N actors as processes, one progress view,
    /// restarts of a role that dies, Ctrl-C stops everything cleanly leaving a checkpoint.
    Up {
        /// Actor processes.
        #[arg(long, default_value_t = 1)]
        actors: usize,
        /// The learner's address (port 0: a free one).
        #[arg(long, default_value = "127.0.0.1:50051")]
        listen: std::net::SocketAddr,
        #[command(flatten)]
        run: RunFlags,
        /// Wall-clock budget [minutes].
        #[arg(long)]
        minutes: Option<f64>,
        /// Budget in training episodes (total).
        #[arg(long)]
        episodes: Option<u64>,
        /// Games per actor.
        #[arg(long, default_value_t = 16)]
        envs: usize,
        /// Transitions per batch.
        #[arg(long, default_value_t = 256)]
        batch: usize,
        /// Feasibility solver threads per actor (with --tfm-workers 0).
        #[arg(long, default_value_t = 1)]
        tfm_threads: usize,
        /// TFM worker processes (`hexgait tfm-worker`) the actors share over iceoryx2 shared
        /// memory; 0: each actor solves in its own threads (--tfm-threads).
        #[arg(long, default_value_t = 2)]
        tfm_workers: u32,
        /// Bearer token between the roles (or set HEXGAIT_TOKEN).
        #[arg(long, env = "HEXGAIT_TOKEN", hide_env_values = true)]
        token: Option<String>,
    },
    /// The actor role: plays the learner's run (many games, the newest policy) and streams the
    /// transitions to it; unacknowledged batches wait in a spool and are resent after a restart.
    Actor {
        /// The learner's address, HOST:PORT.
        #[arg(long, default_value = "127.0.0.1:50051")]
        learner: String,
        /// This actor's id: stable across restarts (it names the spool and the sequence stream).
        #[arg(long)]
        id: String,
        /// Games stepped together.
        #[arg(long, default_value_t = 16)]
        envs: usize,
        /// Transitions per batch sent.
        #[arg(long, default_value_t = 256)]
        batch: usize,
        /// Batches that may wait for acknowledgement before the rollout waits (small keeps the
        /// actor's data fresh when the learner paces it).
        #[arg(long, default_value_t = 8)]
        max_unacked: usize,
        /// Spool folder (unacknowledged batches, per actor id).
        #[arg(long, default_value = "spool")]
        spool: PathBuf,
        /// Solver threads of the feasibility model (with --tfm-workers 0).
        #[arg(long, default_value_t = 2)]
        tfm_threads: usize,
        /// Use TFM workers `0..N` of --tfm-group on this machine (`hexgait tfm-worker`, over
        /// iceoryx2 shared memory) instead of solver threads; 0: threads.
        #[arg(long, default_value_t = 0)]
        tfm_workers: u32,
        /// The TFM workers' group (their `--group`).
        #[arg(long, default_value = "default")]
        tfm_group: String,
        /// The TFM workers' iceoryx2 folder (their `--ipc-root`; default: iceoryx2's own).
        #[arg(long, value_name = "DIR", env = "HEXGAIT_IPC_ROOT")]
        ipc_root: Option<PathBuf>,
        /// Start the --tfm-workers workers as this actor's own child processes (restarted when
        /// one dies, stopped with the actor): one container then holds an actor and its workers.
        #[arg(long)]
        spawn_tfm_workers: bool,
        /// Stop after this many transitions.
        #[arg(long)]
        max_transitions: Option<u64>,
        /// Mixed into the run seed for this actor's random streams (default: a hash of --id);
        /// 0 plays the single-process trainer's streams (`hexgait up` gives actor i salt i).
        #[arg(long)]
        stream_salt: Option<u64>,
        /// Bearer token the learner requires (or set HEXGAIT_TOKEN).
        #[arg(long, env = "HEXGAIT_TOKEN", hide_env_values = true)]
        token: Option<String>,
        /// The CA certificate (PEM) to check a TLS server with; the address then uses TLS.
        #[arg(long, value_name = "FILE")]
        tls_ca: Option<PathBuf>,
        /// The name the server's certificate must carry (default: the address's host).
        #[arg(long)]
        tls_domain: Option<String>,
    },
    /// The TFM worker role: serves the free-gait and fixed-gait feasibility model over iceoryx2
    /// shared memory to the actors of this machine that name its group (`--tfm-group`).
    TfmWorker(hexgait_tfm_worker::cli::WorkerArgs),
    /// Serve a checkpoint's policy over gRPC: the Planner service, health checking, reflection.
    Serve {
        /// Run folder written by `hexgait train`, or a policy export (`hexgait export`).
        /// Default: the committed general policy, `policies/default/` of the source tree this
        /// binary was built from (or $HEXGAIT_POLICY).
        #[arg(long, value_name = "DIR")]
        checkpoint: Option<PathBuf>,
        /// Address to listen on (port 0: a free port, printed on the first line).
        #[arg(long, default_value = "127.0.0.1:50051")]
        listen: std::net::SocketAddr,
        /// Require this bearer token from clients (or set HEXGAIT_TOKEN).
        #[arg(long, env = "HEXGAIT_TOKEN", hide_env_values = true)]
        token: Option<String>,
        /// TLS certificate chain (PEM); with --tls-key the server speaks TLS.
        #[arg(long, value_name = "FILE")]
        tls_cert: Option<PathBuf>,
        /// TLS private key (PEM).
        #[arg(long, value_name = "FILE")]
        tls_key: Option<PathBuf>,
        /// Plans computed at once (default: one per core, at least 2).
        #[arg(long)]
        max_running_plans: Option<usize>,
        /// Plans that may wait beyond those; one more gets RESOURCE_EXHAUSTED.
        #[arg(long, default_value_t = hexgait_learner::planner::MAX_WAITING_PLANS)]
        max_waiting_plans: usize,
    },
    /// Ask a running learner for its Status: updates, transitions, replay, every actor.
    Status {
        /// Learner address, HOST:PORT.
        #[arg(long, default_value = "127.0.0.1:50051")]
        server: String,
        /// Bearer token, when the learner requires one (or set HEXGAIT_TOKEN).
        #[arg(long, env = "HEXGAIT_TOKEN", hide_env_values = true)]
        token: Option<String>,
        /// Print one JSON object.
        #[arg(long)]
        json: bool,
        /// The CA certificate (PEM) to check a TLS server with; the address then uses TLS.
        #[arg(long, value_name = "FILE")]
        tls_ca: Option<PathBuf>,
        /// The name the server's certificate must carry (default: the address's host).
        #[arg(long)]
        tls_domain: Option<String>,
    },
    /// Check a learner's or `hexgait serve`'s gRPC health (`grpc.health.v1`, no token needed):
    /// exit 0 when serving, 1 otherwise. For container health checks.
    Health {
        /// Server address, HOST:PORT.
        #[arg(long, default_value = "127.0.0.1:50051")]
        server: String,
        /// The service to ask about ("" : the whole server), e.g. hexgait.v1.Learner.
        #[arg(long, default_value = "")]
        service: String,
        /// The CA certificate (PEM) to check a TLS server with; the address then uses TLS.
        #[arg(long, value_name = "FILE")]
        tls_ca: Option<PathBuf>,
        /// The name the server's certificate must carry (default: the address's host).
        #[arg(long)]
        tls_domain: Option<String>,
    },
    /// Ask a running learner or `hexgait serve` for a plan; print it (or --json) and draw it (--svg).
    Plan {
        /// Server address, HOST:PORT.
        #[arg(long, default_value = "127.0.0.1:50051")]
        server: String,
        #[command(flatten)]
        field: FieldArgs,
        /// Start of the centre of mass, X,Y [m].
        #[arg(long, value_parser = hexgait::service::parse_xy, allow_hyphen_values = true)]
        start: (f64, f64),
        /// Target centre, X,Y [m].
        #[arg(long, value_parser = hexgait::service::parse_xy, allow_hyphen_values = true)]
        target: (f64, f64),
        /// Step limit (default: the server's model, 100).
        #[arg(long)]
        max_steps: Option<u32>,
        /// stochastic (seeded draws) or deterministic.
        #[arg(long, default_value = "stochastic")]
        policy: String,
        /// Seed of a stochastic policy's draws.
        #[arg(long, default_value_t = 0)]
        policy_seed: u64,
        /// Candidate steps drawn per step, the first the TFM accepts played (1 to 64, with the
        /// stochastic policy). Default 1, the paper's game (docs/decisions.md); 4 with
        /// `--method auto`.
        #[arg(long)]
        candidates: Option<u32>,
        /// Planner: learned (the served policy, the default), astar-free, astar-tripod, or auto
        /// (the policy with candidate steps, then A*-Free where it does not reach the target).
        /// The reply names the planner that produced the plan.
        #[arg(long, default_value = "learned", value_parser = ["learned", "astar-free", "astar-tripod", "auto"])]
        method: String,
        /// Bearer token, when the server requires one (or set HEXGAIT_TOKEN).
        #[arg(long, env = "HEXGAIT_TOKEN", hide_env_values = true)]
        token: Option<String>,
        /// Print the plan as JSON.
        #[arg(long)]
        json: bool,
        /// Draw the plan on its field as SVG (the field is made here with --config's parameters).
        #[arg(long, value_name = "FILE")]
        svg: Option<PathBuf>,
        /// The CA certificate (PEM) to check a TLS server with; the address then uses TLS.
        #[arg(long, value_name = "FILE")]
        tls_ca: Option<PathBuf>,
        /// The name the server's certificate must carry (default: the address's host).
        #[arg(long)]
        tls_domain: Option<String>,
    },
    /// A*-Tripod or A*-Free on seeded start/target pairs: AES and ASR.
    Astar {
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
    },
}

#[derive(Subcommand)]
enum TfmCommand {
    /// Write candidate transitions as the game produces them, one JSON object per line.
    Sample {
        #[command(flatten)]
        field: FieldArgs,
        /// Number of transitions.
        #[arg(long, default_value_t = 1000)]
        count: usize,
        /// free (random phases) or tripod (alternating tripods).
        #[arg(long, default_value = "free")]
        gait: GaitMode,
        /// Seed of the random policy and the starts.
        #[arg(long, default_value_t = 0)]
        policy_seed: u64,
    },
    /// Read transitions (JSON lines) on stdin, write one verdict per line.
    Check {
        /// free or tripod.
        #[arg(long, default_value = "free")]
        gait: GaitMode,
    },
}

/// `--tfm-workers` within what one pool takes.
fn tfm_worker_count(n: u32) -> Result<()> {
    let max = hexgait_tfm_worker::ipc::MAX_WORKERS_NOTIFYING;
    if n as usize > max {
        anyhow::bail!("--tfm-workers must be at most {max}");
    }
    Ok(())
}

fn main() -> Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::from_default_env())
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    hexgait::service::watch_parent();
    let mut cfg = hexgait::load_config(cli.config.as_deref())?;
    let (obs, foothold) = match &cli.command {
        Command::Train { run, .. } | Command::Learner { run, .. } | Command::Up { run, .. } => {
            (run.obs, run.foothold)
        }
        Command::Run { obs, foothold, .. } => (*obs, *foothold),
        _ => (None, None),
    };
    if let Some(o) = obs {
        cfg.game.observation = o;
    }
    if let Some(f) = foothold {
        cfg.game.foothold = f;
    }
    let stdout = std::io::stdout();
    match cli.command {
        Command::Train {
            run,
            minutes,
            episodes,
            init,
            pairs:
                PairArgs {
                    pairs,
                    pair_seed,
                    policy,
                },
            no_eval,
        } => {
            minutes.map(hexgait::positive_minutes).transpose()?;
            let budget = hexgait_agents::train::Budget {
                seconds: minutes.map(|m| m * 60.0),
                episodes,
            };
            let args = hexgait::learn::TrainArgs {
                init,
                pairs: if no_eval { 0 } else { pairs },
                pair_seed,
                policy,
                progress: true,
                ..run.train_args(cli.config.is_some(), budget)?
            };
            if let Some(r) = hexgait::learn::train(&cfg, &args)? {
                println!("{}", hexgait::learn::eval_line(&r));
            }
        }
        Command::Eval {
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
        } => {
            positive("pairs", pairs)?;
            hexgait::check_candidates(candidates, policy)?;
            if let (Some(count), Some(first)) = (other.fields, other.field_seed) {
                let (env, piles) = match (other.env, other.piles) {
                    (Some(e), Some(p)) => (e, p),
                    (e, p) => {
                        let (te, tp) = hexgait::fields_eval::trained_kind(&checkpoint)?;
                        (e.unwrap_or(te), p.unwrap_or(tp))
                    }
                };
                let family = hexgait_core::terrain::FieldFamily::of_kind(
                    env,
                    positive("piles", piles)?,
                    first,
                    positive("fields", count)?,
                );
                let e = hexgait::fields_eval::eval_fields(
                    &checkpoint,
                    &hexgait::fields_eval::FieldsEvalArgs {
                        family,
                        pairs,
                        pair_seed,
                        policy,
                        candidates,
                        weights,
                        astar: !other.no_astar,
                        progress: true,
                    },
                )?;
                if let Some(p) = out {
                    hexgait::write_atomic(&p, serde_json::to_string_pretty(&e)?.as_bytes())?;
                }
                if json {
                    println!("{}", serde_json::to_string(&e)?);
                } else {
                    println!("{}", hexgait::fields_eval::fields_eval_line(&e));
                }
                return Ok(());
            }
            let terrain = if other.env.is_some()
                || other.terrain.is_some()
                || other.piles.is_some()
                || other.seed.is_some()
            {
                let meta = hexgait_agents::train::read_checkpoint_meta(&checkpoint)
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
                Some(hexgait::field(&cfg, &spec)?)
            } else {
                None
            };
            let mut r = hexgait::learn::eval_checkpoint(
                &checkpoint,
                terrain,
                pairs,
                pair_seed,
                policy,
                candidates,
                weights,
            )?;
            if let Some(p) = out {
                hexgait::write_atomic(&p, serde_json::to_string(&r)?.as_bytes())?;
            }
            if json {
                if !full {
                    r.pairs.clear();
                }
                println!("{}", serde_json::to_string(&r)?);
            } else {
                println!("{}", hexgait::learn::eval_line(&r));
            }
        }
        Command::Report {
            docs, check, root, ..
        } if !docs.is_empty() => {
            let mut stale = Vec::new();
            for f in &docs {
                if check {
                    stale.extend(hexgait::figures::check(&root, f)?);
                } else {
                    let n = hexgait::figures::update(&root, f)?;
                    println!("{}: {n} figure blocks from their JSON", f.display());
                }
            }
            if !stale.is_empty() {
                anyhow::bail!(
                    "figures differ from their JSON (run `hexgait report --docs FILE` to regenerate):\n{}",
                    stale.join("\n")
                );
            }
        }
        Command::Report {
            runs,
            astar,
            out,
            commands,
            ..
        } => {
            let found = hexgait::report::collect_runs(&runs)?;
            if found.is_empty() {
                anyhow::bail!("no run folders (with checkpoint.json) under the --runs given");
            }
            let cmds = match commands {
                Some(p) => std::fs::read_to_string(&p)
                    .with_context(|| format!("reading {}", p.display()))?,
                None => String::new(),
            };
            hexgait::report::write_report(&found, &astar, &out, &cmds)?;
            println!("{} runs; report: {}", found.len(), out.display());
        }
        Command::Export {
            checkpoint,
            weights,
            out,
        } => {
            let weights = match weights {
                Some(w) => w,
                None => {
                    hexgait_agents::train::read_checkpoint_meta(&checkpoint)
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
        }
        Command::AgentConfig => println!(
            "{}",
            serde_json::to_string_pretty(&hexgait_agents::train::AgentConfig::default())?
        ),
        Command::Config => println!("{}", hexgait::config_json(&cfg)?),
        Command::Terrain { field, json, svg } => {
            let t = hexgait::field(&cfg, &field.one_field()?)?;
            if let Some(p) = svg {
                hexgait::draw::terrain_svg(&t, &p)?;
            }
            if json {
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
        }
        Command::Tfm {
            command:
                TfmCommand::Sample {
                    field,
                    count,
                    gait,
                    policy_seed,
                },
        } => {
            let t = hexgait::field(&cfg, &field.one_field()?)?;
            let mut out = BufWriter::new(stdout.lock());
            hexgait::tfm_sample(&cfg, t, gait, count, policy_seed, &mut out)?;
            out.flush()?;
        }
        Command::Tfm {
            command: TfmCommand::Check { gait },
        } => {
            let stdin = std::io::stdin();
            let mut out = BufWriter::new(stdout.lock());
            let bad = hexgait::tfm_check(&cfg, gait, &mut stdin.lock(), &mut out)?;
            out.flush()?;
            if bad > 0 {
                eprintln!(
                    "hexgait: {bad} input line(s) were not valid transitions (see the error lines)"
                );
                std::process::exit(1);
            }
        }
        Command::Astar {
            gait,
            field,
            pairs: PairArgs {
                pairs, pair_seed, ..
            },
            json,
            svg,
        } => {
            positive("pairs", pairs)?;
            let t = hexgait::field(&cfg, &field.one_field()?)?;
            let r = hexgait::run_astar(&cfg, &t, gait, pairs, pair_seed, !json)?;
            if let Some(p) = svg {
                let robot = hexgait_core::robot::Robot::new(cfg.robot.clone())?;
                if r.draw_first_plan(&t, &robot, cfg.game.target_radius, &p)?
                    .is_none()
                {
                    eprintln!("hexgait: no successful plan to draw");
                }
            }
            if json {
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
        }
        Command::Serve {
            checkpoint,
            listen,
            token,
            tls_cert,
            tls_key,
            max_running_plans,
            max_waiting_plans,
        } => {
            if max_running_plans == Some(0) {
                anyhow::bail!("--max-running-plans must be at least 1");
            }
            let running =
                max_running_plans.unwrap_or_else(hexgait_learner::planner::default_running_plans);
            let checkpoint = match checkpoint {
                Some(c) => c,
                None => hexgait::default_policy_dir()?,
            };
            hexgait::service::serve(
                &checkpoint,
                listen,
                token,
                hexgait::service::tls_identity(tls_cert.as_deref(), tls_key.as_deref())?,
                Some((running, max_waiting_plans)),
            )?
        }
        Command::Up {
            actors,
            listen,
            run,
            minutes,
            episodes,
            envs,
            batch,
            tfm_threads,
            tfm_workers,
            token,
        } => {
            positive("actors", actors)?;
            tfm_worker_count(tfm_workers)?;
            positive("envs", envs)?;
            positive("batch", batch)?;
            minutes.map(hexgait::positive_minutes).transpose()?;
            if minutes.is_none() && episodes.is_none() {
                anyhow::bail!("give a budget: --minutes and/or --episodes");
            }
            let budget = hexgait_agents::train::Budget {
                seconds: minutes.map(|m| m * 60.0),
                episodes,
            };
            let run = run.train_args(cli.config.is_some(), budget)?;
            hexgait::service::up(&hexgait::service::UpArgs {
                run,
                config: cli.config.clone(),
                actors,
                listen,
                envs,
                batch,
                tfm_threads,
                tfm_workers,
                token,
            })?
        }
        Command::TfmWorker(args) => hexgait_tfm_worker::cli::run(&args)?,
        Command::Actor {
            learner,
            id,
            envs,
            batch,
            max_unacked,
            spool,
            tfm_threads,
            tfm_workers,
            tfm_group,
            ipc_root,
            spawn_tfm_workers,
            max_transitions,
            stream_salt,
            token,
            tls_ca,
            tls_domain,
        } => {
            hexgait_tfm_worker::ipc::check_group(&tfm_group).map_err(anyhow::Error::msg)?;
            tfm_worker_count(tfm_workers)?;
            positive("envs", envs)?;
            positive("batch", batch)?;
            positive("max-unacked", max_unacked)?;
            if batch > hexgait_proto::wire::MAX_BATCH as usize {
                anyhow::bail!("--batch must be at most {}", hexgait_proto::wire::MAX_BATCH);
            }
            let max_id = hexgait_proto::wire::MAX_ACTOR_ID;
            if id.is_empty() || id.len() > max_id {
                anyhow::bail!("--id must have 1 to {max_id} bytes");
            }
            hexgait::service::actor(
                hexgait_actor::ActorOptions {
                    learner,
                    id,
                    envs,
                    batch,
                    max_unacked,
                    token,
                    spool,
                    tfm_threads,
                    tfm_workers: (tfm_workers > 0).then(|| hexgait_tfm_worker::PoolOptions {
                        ipc_root,
                        ..hexgait_tfm_worker::PoolOptions::new(tfm_group, tfm_workers)
                    }),
                    max_transitions,
                    stream_salt,
                    tls: hexgait::service::client_tls(tls_ca.as_deref(), tls_domain)?,
                },
                spawn_tfm_workers,
            )?
        }
        Command::Learner {
            run,
            listen,
            token,
            max_updates,
            minutes,
            publish_every,
            tls_cert,
            tls_key,
        } => {
            minutes.map(hexgait::positive_minutes).transpose()?;
            let run = run.train_args(
                cli.config.is_some(),
                hexgait_agents::train::Budget::default(),
            )?;
            hexgait::service::learner(
                &cfg,
                &hexgait::service::LearnerArgs {
                    run,
                    listen,
                    token,
                    max_updates,
                    minutes,
                    publish_every,
                    tls: hexgait::service::tls_identity(tls_cert.as_deref(), tls_key.as_deref())?,
                },
            )?
        }
        Command::Dashboard {
            runs,
            listen,
            token,
        } => hexgait::dashboard::serve_folders(&runs, listen, token)?,
        Command::Status {
            server,
            token,
            json,
            tls_ca,
            tls_domain,
        } => hexgait::service::status(
            &server,
            token.as_deref(),
            hexgait::service::client_tls(tls_ca.as_deref(), tls_domain)?.as_ref(),
            json,
        )?,
        Command::Health {
            server,
            service,
            tls_ca,
            tls_domain,
        } => hexgait::service::health(
            &server,
            &service,
            hexgait::service::client_tls(tls_ca.as_deref(), tls_domain)?.as_ref(),
        )?,
        Command::Plan {
            server,
            field,
            start,
            target,
            max_steps,
            policy,
            policy_seed,
            candidates,
            method,
            token,
            json,
            svg,
            tls_ca,
            tls_domain,
        } => hexgait::service::plan(
            &cfg,
            &hexgait::service::PlanArgs {
                server,
                field: field.one_field()?,
                start,
                target,
                max_steps,
                policy,
                policy_seed,
                candidates,
                method,
                token,
                json,
                svg,
                tls: hexgait::service::client_tls(tls_ca.as_deref(), tls_domain)?,
            },
        )?,
        Command::Run {
            field,
            pairs:
                PairArgs {
                    pairs,
                    pair_seed,
                    policy,
                },
            weights,
            candidates,
            minutes,
            actors,
            tfm_workers,
            out,
            dashboard,
            obs: _,
            foothold: _,
            eval_fields,
            eval_field_seed,
            eval_pairs,
            eval_pair_seed,
            table1_fields,
        } => {
            positive("eval-pairs", eval_pairs)?;
            positive("pairs", pairs)?;
            let candidates = match (candidates, policy) {
                (Some(m), _) => m,
                (None, EvalPolicy::Stochastic) => 4,
                (None, EvalPolicy::Deterministic) => 1,
            };
            hexgait::check_candidates(candidates, policy)?;
            hexgait::positive_minutes(minutes)?;
            tfm_worker_count(tfm_workers)?;
            let service = (actors > 0).then(|| hexgait::MainJobService {
                actors,
                tfm_workers,
                config: cli.config.clone(),
            });
            let reports = hexgait::run_main_job(
                &cfg,
                &field.spec()?,
                field.run_seed(),
                pairs,
                pair_seed,
                policy,
                weights,
                candidates,
                minutes,
                &out,
                service.as_ref(),
                dashboard,
                hexgait::HeldOut {
                    fields: eval_fields,
                    first_seed: eval_field_seed,
                    pairs: eval_pairs,
                    pair_seed: eval_pair_seed,
                    table1_fields,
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
        }
    }
    Ok(())
}
