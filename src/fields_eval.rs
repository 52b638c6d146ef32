//! `hexgait eval --fields K --field-seed S`: a checkpoint on many fields, beside A*.
//!
//! Each field of the family ([`FieldFamily`]) gets the same `P` seeded start/target pairs for
//! every planner ([`evaluation_pairs`] with one pair seed): the learned policy (as
//! [`crate::learn::eval_checkpoint`] plays it), A*-Free and A*-Tripod. The JSON
//! ([`FieldsEval`]) holds each field's AER, AES and ASR for each planner and their mean and
//! standard deviation over the fields, and says whether every field is held out: no field shares
//! a layout (a seed, [`FieldFamily::holds_layout`]) with the fields the policy trained on.
//!
//! With `--search`, the `search` planner ([`hexgait_agents::search`]) plays the same pairs too,
//! and with `--astar-fine-grid N` A*-Free plans them again on an `N x N` grid (the strongest
//! classical planner beside the paper's 20 x 20). Every planner's cost is recorded pair by pair
//! ([`PairCosts`]: plan time and TFM solves) and summarised over every pair of every field
//! ([`PlanCost`]). The planners run one after another, never beside each other, so each time is
//! the machine's alone; A* plans each pair with a cold edge cache (a user's first query on a
//! field, as the `Plan` RPC does). The learned policy plays all of a field's pairs in one batch,
//! so its time per pair is the batch's time over its pairs (no median).

use std::path::Path;
use std::sync::Arc;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};

use hexgait_agents::checkpoint::load_checkpoint;
use hexgait_agents::export::{is_export, read_export};
use hexgait_agents::policy::ActingPolicy;
use hexgait_agents::rollout::{evaluate, EvalPolicy, EvalWeights, Refusals, ThreadedTfm};
use hexgait_agents::search::{search, SearchParams};
use hexgait_core::game::Counted;
use hexgait_core::metrics::{evaluation_pairs, EpisodeRecord, Summary};
use hexgait_core::terrain::{EnvKind, FieldFamily};
use hexgait_core::tfm::GaitMode;

/// Format version of [`FieldsEval`].
pub const FIELDS_EVAL_VERSION: u32 = 1;

/// Mean, sample standard deviation (n - 1; 0 for one field), least and greatest of one metric
/// over fields.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Spread {
    /// Mean over fields.
    pub mean: f64,
    /// Sample standard deviation over fields.
    pub std: f64,
    /// Least field.
    pub min: f64,
    /// Greatest field.
    pub max: f64,
}

impl Spread {
    /// Over `xs`; `None` when empty.
    pub fn of(xs: &[f64]) -> Option<Self> {
        if xs.is_empty() {
            return None;
        }
        let n = xs.len() as f64;
        let mean = xs.iter().sum::<f64>() / n;
        let var = if xs.len() > 1 {
            xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0)
        } else {
            0.0
        };
        Some(Self {
            mean,
            std: var.sqrt(),
            min: xs.iter().copied().fold(f64::INFINITY, f64::min),
            max: xs.iter().copied().fold(f64::NEG_INFINITY, f64::max),
        })
    }
}

/// One planner's metrics over the fields.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PlannerSpread {
    /// ASR over fields.
    pub asr: Spread,
    /// AES over fields.
    pub aes: Spread,
    /// AER over fields (`None` for A*, which has no reward).
    pub aer: Option<Spread>,
}

impl PlannerSpread {
    fn of<'a>(summaries: impl Iterator<Item = &'a Summary> + Clone) -> Option<Self> {
        let asr: Vec<f64> = summaries.clone().map(|s| s.asr).collect();
        let aes: Vec<f64> = summaries.clone().map(|s| s.aes).collect();
        let aer: Vec<f64> = summaries.filter_map(|s| s.aer).collect();
        Some(Self {
            asr: Spread::of(&asr)?,
            aes: Spread::of(&aes)?,
            aer: Spread::of(&aer),
        })
    }
}

/// One field of the evaluation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FieldResult {
    /// Index in the family.
    pub index: usize,
    /// Kind.
    pub env: String,
    /// Field seed.
    pub seed: u64,
    /// The learned policy on the pairs.
    pub learned: Summary,
    /// A*-Free on the same pairs.
    pub astar_free: Option<Summary>,
    /// A*-Tripod on the same pairs.
    pub astar_tripod: Option<Summary>,
    /// With `search` and A*: what `Plan`'s `method: auto` gives on the pairs, the search's
    /// plan where it reaches the target, else A*-Free's where that does, else the search's.
    /// (Before issue 42, `auto` was the policy with candidate steps, then A*-Free.)
    #[serde(default)]
    pub auto: Option<Summary>,
    /// Why the learned policy's refused steps on the pairs were refused.
    #[serde(default)]
    pub refusals: Option<Refusals>,
    /// `search` on the same pairs (with `--search`).
    #[serde(default)]
    pub search: Option<Summary>,
    /// Why each of its searches stopped: `reached`, `exhausted`, `budget`, `deadline`, counted.
    #[serde(default)]
    pub search_stops: Option<std::collections::BTreeMap<String, usize>>,
    /// A*-Free on the finer grid (with `--astar-fine-grid`) on the same pairs.
    #[serde(default)]
    pub astar_free_fine: Option<Summary>,
    /// What each planner's plans cost, pair by pair.
    #[serde(default)]
    pub costs: Vec<PairCosts>,
}

/// One planner's costs on one field's pairs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PairCosts {
    /// `learned`, `search`, `astar-free`, `astar-tripod`, `astar-free-fine`.
    pub planner: String,
    /// Each pair's plan time [ms] (empty for a planner that plays the pairs in one batch).
    pub ms: Vec<f64>,
    /// Each pair's TFM solves (empty for a batch).
    pub solves: Vec<u64>,
    /// For a planner that plays the pairs in one batch: the batch's cost.
    #[serde(default)]
    pub batch: Option<BatchCost>,
}

/// What one batch of pairs cost.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct BatchCost {
    /// Pairs in it.
    pub pairs: usize,
    /// Its time [ms].
    pub ms: f64,
    /// Its TFM solves.
    pub solves: u64,
}

/// One planner's costs over every pair of every field.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlanCost {
    /// As [`PairCosts::planner`].
    pub planner: String,
    /// Pairs counted.
    pub pairs: usize,
    /// Median plan time [ms] (`None` for a batch).
    pub median_ms: Option<f64>,
    /// 95th percentile (nearest rank) [ms] (`None` for a batch).
    pub p95_ms: Option<f64>,
    /// Mean plan time [ms] (a batch: its time over its pairs).
    pub mean_ms: f64,
    /// Median TFM solves a plan (`None` for a batch).
    pub median_solves: Option<f64>,
    /// Mean TFM solves a plan.
    pub mean_solves: f64,
}

impl PlanCost {
    /// Over the costs of `planner` in `fields`; `None` when no field has them.
    pub fn of(planner: &str, fields: &[FieldResult]) -> Option<Self> {
        let all: Vec<&PairCosts> = fields
            .iter()
            .flat_map(|f| f.costs.iter())
            .filter(|c| c.planner == planner)
            .collect();
        if all.is_empty() {
            return None;
        }
        let mut ms: Vec<f64> = all.iter().flat_map(|c| c.ms.iter().copied()).collect();
        let mut solves: Vec<f64> = all
            .iter()
            .flat_map(|c| c.solves.iter().map(|&x| x as f64))
            .collect();
        let (batch_ms, batch_solves, batch_pairs) = all
            .iter()
            .filter_map(|c| c.batch)
            .fold((0.0, 0u64, 0usize), |(t, n, p), b| {
                (t + b.ms, n + b.solves, p + b.pairs)
            });
        ms.sort_by(f64::total_cmp);
        solves.sort_by(f64::total_cmp);
        let rank = |v: &[f64], q: f64| {
            (!v.is_empty()).then(|| v[((q * v.len() as f64).ceil() as usize).clamp(1, v.len()) - 1])
        };
        let pairs = ms.len() + batch_pairs;
        let n = pairs.max(1) as f64;
        Some(Self {
            planner: planner.into(),
            pairs,
            median_ms: rank(&ms, 0.5),
            p95_ms: rank(&ms, 0.95),
            mean_ms: (ms.iter().sum::<f64>() + batch_ms) / n,
            median_solves: rank(&solves, 0.5),
            mean_solves: (solves.iter().sum::<f64>() + batch_solves as f64) / n,
        })
    }
}

/// The fields where A*-Free reaches a threshold: how the learned policy does there.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct WhereAstarSolves {
    /// A*-Free's ASR at least this.
    pub threshold: f64,
    /// Fields that reach it.
    pub fields: usize,
    /// The learned policy's mean ASR over them.
    pub learned_asr: f64,
    /// A*-Free's mean ASR over them.
    pub astar_free_asr: f64,
}

/// What `hexgait eval --fields` writes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FieldsEval {
    /// [`FIELDS_EVAL_VERSION`].
    pub version: u32,
    /// The commit and command that made it.
    #[serde(default)]
    pub provenance: Option<hexgait_cli::Provenance>,
    /// Method of the checkpoint.
    pub method: String,
    /// Checkpoint folder as given.
    pub checkpoint: String,
    /// The fields the policy trained on (`e3/150 seeds 1-64`, or one field).
    pub trained_on: String,
    /// Observation of the policy (`paper`, `local`, `sectors`).
    pub observation: String,
    /// Foothold rule of the game (`nearest`, `reachable`).
    pub foothold: String,
    /// Training episodes, updates and seconds behind the policy.
    pub trained_episodes: u64,
    /// Updates behind the policy.
    pub trained_updates: u64,
    /// Seconds behind the policy.
    pub trained_secs: f64,
    /// The fields evaluated on.
    pub family: FieldFamily,
    /// Pairs per field.
    pub pairs: usize,
    /// Seed of the pairs (the same on every field) and of the policy's draws.
    pub pair_seed: u64,
    /// The policy played.
    pub policy: EvalPolicy,
    /// The weights played.
    pub weights: EvalWeights,
    /// Candidate steps a step (1: the paper's game; more: refused draws cost no step, so AES and
    /// AER are not comparable with the paper's).
    pub candidates: usize,
    /// No evaluated field shares a layout with a training field.
    pub held_out: bool,
    /// Every field.
    pub fields: Vec<FieldResult>,
    /// The learned policy over the fields.
    pub learned: PlannerSpread,
    /// A*-Free over the fields.
    pub astar_free: Option<PlannerSpread>,
    /// A*-Tripod over the fields.
    pub astar_tripod: Option<PlannerSpread>,
    /// `auto` over the fields (with `search` and A* only).
    #[serde(default)]
    pub auto: Option<PlannerSpread>,
    /// The fields where A*-Free solves at least 95% of the pairs.
    pub where_astar_free_95: Option<WhereAstarSolves>,
    /// Why the learned policy's refused steps were refused, over every field.
    #[serde(default)]
    pub refusals: Option<Refusals>,
    /// `search`'s settings (with `--search`).
    #[serde(default)]
    pub search_params: Option<SearchParams>,
    /// `search` over the fields.
    #[serde(default)]
    pub search: Option<PlannerSpread>,
    /// The finer grid of A*-Free (with `--astar-fine-grid`).
    #[serde(default)]
    pub astar_fine_grid: Option<usize>,
    /// A*-Free on the finer grid over the fields.
    #[serde(default)]
    pub astar_free_fine: Option<PlannerSpread>,
    /// Every planner's costs over every pair of every field.
    #[serde(default)]
    pub costs: Vec<PlanCost>,
    /// Wall time of the whole evaluation [s].
    pub seconds: f64,
}

/// Options of a many-field evaluation.
#[derive(Debug, Clone)]
pub struct FieldsEvalArgs {
    /// The fields.
    pub family: FieldFamily,
    /// Pairs per field.
    pub pairs: usize,
    /// Their seed.
    pub pair_seed: u64,
    /// The policy played.
    pub policy: EvalPolicy,
    /// Candidate steps a step.
    pub candidates: usize,
    /// Weights (`None`: the run's `train.eval_weights`).
    pub weights: Option<EvalWeights>,
    /// Run A*-Free and A*-Tripod on the same pairs.
    pub astar: bool,
    /// Run `search` on the same pairs with these settings.
    pub search: Option<SearchParams>,
    /// Run A*-Free again on an `N x N` grid.
    pub astar_fine_grid: Option<usize>,
    /// A line per field on stderr.
    pub progress: bool,
}

/// What a many-field evaluation plays: a checkpoint's weights (any of its three) or an export's
/// (the one set it holds).
struct Evaluee {
    policy: Playing,
    method: hexgait_agents::Method,
    model: hexgait_core::ModelConfig,
    weights: EvalWeights,
    trained_on: String,
    counters: hexgait_agents::checkpoint::Counters,
    family: Option<FieldFamily>,
    field_seed: Option<u64>,
    tfm_threads: usize,
}

enum Playing {
    Checkpoint(Box<hexgait_agents::checkpoint::Loaded>),
    Export(ActingPolicy),
}

impl Evaluee {
    /// The checkpoint or export in `dir`; `weights` (`None`: the checkpoint's
    /// `train.eval_weights`, or the export's own) must be the export's when `dir` is one.
    fn load(dir: &Path, weights: Option<EvalWeights>) -> Result<Self> {
        let device = hexgait_agents::device::device();
        if is_export(dir) {
            let e =
                read_export(dir).with_context(|| format!("reading export {}", dir.display()))?;
            if let Some(w) = weights.filter(|w| *w != e.weights) {
                bail!(
                    "{} is an export of the {} weights alone; --weights {} needs the run's checkpoint",
                    dir.display(),
                    e.weights.name(),
                    w.name()
                );
            }
            let field_seed = e
                .field
                .as_ref()
                .and_then(|f| f.seed)
                .filter(|_| e.family.is_none());
            let policy = ActingPolicy::from_export(dir, device)
                .with_context(|| format!("loading export {}", dir.display()))?;
            return Ok(Self {
                policy: Playing::Export(policy),
                method: e.method,
                model: e.model,
                weights: e.weights,
                trained_on: e.trained_on,
                counters: e.counters,
                family: e.family,
                field_seed,
                tfm_threads: hexgait_agents::config::TrainConfig::default().tfm_threads,
            });
        }
        let l = load_checkpoint(dir, device)
            .with_context(|| format!("loading checkpoint {}", dir.display()))?;
        Ok(Self {
            method: l.meta.method,
            model: l.meta.model.clone(),
            weights: weights.unwrap_or(l.meta.agent.train.eval_weights),
            trained_on: l.meta.trained_on(),
            counters: l.meta.counters,
            family: l.meta.family.clone(),
            field_seed: l.meta.field.seed,
            tfm_threads: l.meta.agent.train.tfm_threads,
            policy: Playing::Checkpoint(Box::new(l)),
        })
    }

    fn policy(&self) -> hexgait_agents::policy::PolicyRef<'_> {
        match &self.policy {
            Playing::Checkpoint(l) => l.learner.policy_of(self.weights),
            Playing::Export(p) => p.as_ref(),
        }
    }

    /// As [`hexgait_agents::checkpoint::CheckpointMeta::trains_on_layout`].
    fn trains_on_layout(&self, seed: u64) -> bool {
        hexgait_agents::checkpoint::trains_on_layout(self.family.as_ref(), self.field_seed, seed)
    }
}

/// The kind and pile count a checkpoint or export in `dir` trained on (its family's first kind,
/// or its one field's): the default fields of `hexgait eval --fields`.
pub fn trained_kind(dir: &Path) -> Result<(EnvKind, usize)> {
    if is_export(dir) {
        let e = read_export(dir).with_context(|| format!("reading export {}", dir.display()))?;
        return match (e.family, e.field) {
            (Some(f), _) if f.kinds.len() == 1 => Ok((f.kinds[0], f.piles)),
            (None, Some(f)) => Ok((f.env.parse().map_err(anyhow::Error::msg)?, f.piles)),
            _ => bail!(
                "{}: the export trained on more than one kind of field, or does not say which; give --env and --piles",
                dir.display()
            ),
        };
    }
    let meta = hexgait_agents::checkpoint::read_checkpoint_meta(dir)
        .with_context(|| format!("loading checkpoint {}", dir.display()))?;
    let env = meta.field.env.parse().map_err(anyhow::Error::msg)?;
    Ok((env, meta.field.piles))
}

/// Evaluates the checkpoint or policy export in `dir` on every field of `a.family`, with A* beside it.
pub fn eval_fields(dir: &Path, a: &FieldsEvalArgs) -> Result<FieldsEval> {
    a.family.validate()?;
    if a.pairs == 0 {
        bail!("--pairs must be at least 1");
    }
    hexgait_agents::rollout::check_candidates(a.candidates, a.policy)?;
    let t_all = Instant::now();
    // Taken before the work: the tree as it was when the evaluation began.
    let provenance = hexgait_cli::Provenance::here();
    let l = Evaluee::load(dir, a.weights)?;
    let weights = l.weights;
    let m = l.method;
    let model = &l.model;
    let held_out = !a.family.seeds().any(|s| l.trains_on_layout(s));
    let free = model.build_tfm(GaitMode::Free)?;
    let mut oracle = ThreadedTfm::new(model.build_tfm(m.gait())?, l.tfm_threads);
    let mut fields = Vec::with_capacity(a.family.count);
    for i in 0..a.family.count {
        fields.push(eval_field(&l, a, i, &free, &mut oracle)?);
    }
    Ok(summarise(
        FieldsEval {
            version: FIELDS_EVAL_VERSION,
            provenance: Some(provenance),
            method: m.name().into(),
            checkpoint: dir.display().to_string(),
            trained_on: l.trained_on.clone(),
            observation: model.game.observation.name().into(),
            foothold: model.game.foothold.name().into(),
            trained_episodes: l.counters.episodes,
            trained_updates: l.counters.updates,
            trained_secs: l.counters.train_secs,
            family: a.family.clone(),
            pairs: a.pairs,
            pair_seed: a.pair_seed,
            policy: a.policy,
            weights,
            candidates: a.candidates,
            held_out,
            learned: EMPTY,
            astar_free: None,
            astar_tripod: None,
            auto: None,
            where_astar_free_95: None,
            refusals: None,
            search_params: a.search,
            search: None,
            astar_fine_grid: a.astar_fine_grid,
            astar_free_fine: None,
            costs: Vec::new(),
            fields: Vec::new(),
            seconds: 0.0,
        },
        fields,
        t_all.elapsed().as_secs_f64(),
    ))
}

/// Field `i` of `a.family`: the learned policy on every pair in one batch, `search` (when asked)
/// one pair at a time, A*-Free and A*-Tripod (and A*-Free on the fine grid) on the same pairs,
/// `auto` from `search` and A*-Free; what each cost; a progress line.
fn eval_field(
    l: &Evaluee,
    a: &FieldsEvalArgs,
    i: usize,
    free: &hexgait_core::tfm::Tfm,
    oracle: &mut ThreadedTfm,
) -> Result<FieldResult> {
    let m = l.method;
    let model = &l.model;
    let (kind, seed) = a.family.member(i);
    let t0 = Instant::now();
    let terrain = Arc::new(
        a.family
            .generate(i, &model.terrain)
            .with_context(|| format!("generating field {i} of {}", a.family.label()))?,
    );
    let starts = evaluation_pairs(free, &terrain, &model.game, a.pairs, a.pair_seed)?;
    let mut costs = Vec::new();
    // The learned policy: every pair in one batch.
    let t_learned = Instant::now();
    let mut counted = Counted::new(&mut *oracle);
    let done = evaluate(
        l.policy(),
        m,
        model,
        terrain.clone(),
        &starts,
        a.policy,
        a.candidates,
        a.pair_seed,
        &mut counted,
    )?;
    costs.push(PairCosts {
        planner: "learned".into(),
        ms: Vec::new(),
        solves: Vec::new(),
        batch: Some(BatchCost {
            pairs: starts.len(),
            ms: 1000.0 * t_learned.elapsed().as_secs_f64(),
            solves: counted.submitted,
        }),
    });
    let learned: Vec<EpisodeRecord> = done.iter().map(|e| e.record).collect();
    let refusals = done.iter().fold(Refusals::default(), |t, e| t + e.refusals);
    // `search`: one pair at a time, as the Plan RPC plans.
    let searched = match &a.search {
        Some(params) => Some(search_pairs(
            l, a, &terrain, &starts, params, oracle, &mut costs,
        )?),
        None => None,
    };
    let mut astar_run = |model: &hexgait_core::ModelConfig, mode: GaitMode, name: &str| {
        let r = hexgait_cli::run_astar(
            model,
            &terrain,
            mode,
            a.pairs,
            a.pair_seed,
            hexgait_cli::ProgressView::Silent,
            hexgait_cli::EdgeCache::Cold,
        )?;
        costs.push(PairCosts {
            planner: name.into(),
            ms: r.plan_seconds.iter().map(|s| 1000.0 * s).collect(),
            solves: r.results.iter().map(|x| x.tfm_solves).collect(),
            batch: None,
        });
        anyhow::Ok(r)
    };
    let astar = if a.astar {
        let f = astar_run(model, GaitMode::Free, "astar-free")?;
        let t = astar_run(model, GaitMode::Tripod, "astar-tripod")?;
        Some((f, t.summary))
    } else {
        None
    };
    let fine = match a.astar_fine_grid {
        Some(grid) => {
            let mut fine_model = model.clone();
            fine_model.astar.grid = grid;
            fine_model.validate()?;
            Some(astar_run(&fine_model, GaitMode::Free, "astar-free-fine")?.summary)
        }
        None => None,
    };
    let auto = match (&astar, &searched) {
        (Some((free, _)), Some((search, _))) => {
            Some(Summary::of(&auto_records(search, &free.results)?))
        }
        _ => None,
    };
    let r = FieldResult {
        index: i,
        env: kind.to_string(),
        seed,
        learned: Summary::of(&learned),
        astar_free: astar.as_ref().map(|x| x.0.summary),
        astar_tripod: astar.as_ref().map(|x| x.1),
        auto,
        refusals: Some(refusals),
        search: searched.as_ref().map(|x| Summary::of(&x.0)),
        search_stops: searched.map(|x| x.1),
        astar_free_fine: fine,
        costs,
    };
    if a.progress {
        progress_line(a, &r, m, t0);
    }
    Ok(r)
}

/// `search` on each of `starts`, one pair at a time as the Plan RPC plans: the records and why
/// each search stopped; its costs pushed to `costs`.
fn search_pairs(
    l: &Evaluee,
    a: &FieldsEvalArgs,
    terrain: &Arc<hexgait_core::terrain::Terrain>,
    starts: &[hexgait_core::game::EpisodeStart],
    params: &SearchParams,
    oracle: &mut ThreadedTfm,
    costs: &mut Vec<PairCosts>,
) -> Result<(
    Vec<EpisodeRecord>,
    std::collections::BTreeMap<String, usize>,
)> {
    let (m, model) = (l.method, &l.model);
    let mut c = PairCosts {
        planner: "search".into(),
        ms: Vec::with_capacity(starts.len()),
        solves: Vec::with_capacity(starts.len()),
        batch: None,
    };
    let mut records = Vec::with_capacity(starts.len());
    let mut stops = std::collections::BTreeMap::new();
    for (j, start) in starts.iter().enumerate() {
        let t = Instant::now();
        let mut counted = Counted::new(&mut *oracle);
        let r = search(
            l.policy(),
            m,
            model,
            terrain.clone(),
            start,
            params,
            a.pair_seed.wrapping_add(j as u64),
            None,
            &mut counted,
        )?;
        c.ms.push(1000.0 * t.elapsed().as_secs_f64());
        c.solves.push(counted.submitted);
        records.push(r.record);
        *stops.entry(r.stop.name().to_string()).or_insert(0) += 1;
    }
    costs.push(c);
    Ok((records, stops))
}

/// The line a field's evaluation prints when `a.progress`.
fn progress_line(a: &FieldsEvalArgs, r: &FieldResult, m: hexgait_agents::Method, t0: Instant) {
    let (i, kind, seed) = (r.index, &r.env, r.seed);
    let pct = |s: Option<Summary>| s.map_or("-".to_string(), |s| format!("{:.0}%", 100.0 * s.asr));
    eprintln!(
        "field {}/{} ({kind}, seed {seed}): {} {:.0}% | search {}{} | A*-Free {} | A*-Free fine {} | A*-Tripod {} ({:.0} s)",
        i + 1,
        a.family.count,
        m.name(),
        100.0 * r.learned.asr,
        pct(r.search),
        r.search_stops
            .as_ref()
            .map_or(String::new(), |s| format!(" {s:?}")),
        pct(r.astar_free),
        pct(r.astar_free_fine),
        pct(r.astar_tripod),
        t0.elapsed().as_secs_f64()
    );
}

/// `auto` on each pair: the first planner's record (`search`'s) where it reached the target,
/// else A*-Free's where that did, else the first's (the planner's `method: auto`, pair for
/// pair).
pub fn auto_records(
    learned: &[EpisodeRecord],
    free: &[hexgait_core::astar::PairResult],
) -> Result<Vec<EpisodeRecord>> {
    if learned.len() != free.len() {
        bail!(
            "{} learned pairs against {} of A*-Free",
            learned.len(),
            free.len()
        );
    }
    Ok(learned
        .iter()
        .zip(free)
        .map(|(l, f)| {
            if l.success || !f.success {
                *l
            } else {
                f.record()
            }
        })
        .collect())
}

const ZERO: Spread = Spread {
    mean: 0.0,
    std: 0.0,
    min: 0.0,
    max: 0.0,
};

const EMPTY: PlannerSpread = PlannerSpread {
    asr: ZERO,
    aes: ZERO,
    aer: None,
};

/// The planners a many-field evaluation may run, in the order of its tables.
pub const PLANNERS: [&str; 5] = [
    "learned",
    "search",
    "astar-free",
    "astar-free-fine",
    "astar-tripod",
];

/// Fills the spreads of `e` from `fields` (what the JSON's summaries derive from).
pub fn summarise(mut e: FieldsEval, fields: Vec<FieldResult>, seconds: f64) -> FieldsEval {
    e.learned = PlannerSpread::of(fields.iter().map(|f| &f.learned)).unwrap_or(EMPTY);
    let frees: Vec<Summary> = fields.iter().filter_map(|f| f.astar_free).collect();
    let tripods: Vec<Summary> = fields.iter().filter_map(|f| f.astar_tripod).collect();
    e.astar_free = PlannerSpread::of(frees.iter());
    e.astar_tripod = PlannerSpread::of(tripods.iter());
    let autos: Vec<Summary> = fields.iter().filter_map(|f| f.auto).collect();
    e.auto = PlannerSpread::of(autos.iter());
    let solved: Vec<&FieldResult> = fields
        .iter()
        .filter(|f| f.astar_free.is_some_and(|s| s.asr >= 0.95))
        .collect();
    e.where_astar_free_95 = (frees.len() == fields.len() && !fields.is_empty()).then(|| {
        let n = solved.len().max(1) as f64;
        WhereAstarSolves {
            threshold: 0.95,
            fields: solved.len(),
            learned_asr: solved.iter().map(|f| f.learned.asr).sum::<f64>() / n,
            astar_free_asr: solved
                .iter()
                .filter_map(|f| f.astar_free.map(|s| s.asr))
                .sum::<f64>()
                / n,
        }
    });
    let searches: Vec<Summary> = fields.iter().filter_map(|f| f.search).collect();
    e.search = PlannerSpread::of(searches.iter());
    let fines: Vec<Summary> = fields.iter().filter_map(|f| f.astar_free_fine).collect();
    e.astar_free_fine = PlannerSpread::of(fines.iter());
    e.costs = PLANNERS
        .iter()
        .filter_map(|p| PlanCost::of(p, &fields))
        .collect();
    e.refusals = fields
        .iter()
        .map(|f| f.refusals)
        .collect::<Option<Vec<_>>>()
        .map(|r| r.iter().fold(Refusals::default(), |t, x| t + *x));
    e.fields = fields;
    e.seconds = seconds;
    e
}

/// The one-line summary of a many-field evaluation.
pub fn fields_eval_line(e: &FieldsEval) -> String {
    let pm = |s: &Spread| format!("{:.1}% ± {:.1}%", 100.0 * s.mean, 100.0 * s.std);
    let mut line = format!(
        "{} on {} ({} pairs each, pair seed {}{}): ASR {} (worst {:.0}%), AES {:.3}",
        e.method,
        e.family.label(),
        e.pairs,
        e.pair_seed,
        if e.held_out {
            ", held out"
        } else {
            ", NOT held out"
        },
        pm(&e.learned.asr),
        100.0 * e.learned.asr.min,
        e.learned.aes.mean,
    );
    if let Some(f) = &e.astar_free {
        line += &format!("; A*-Free {}", pm(&f.asr));
    }
    if let Some(t) = &e.astar_tripod {
        line += &format!("; A*-Tripod {}", pm(&t.asr));
    }
    if let Some(t) = &e.auto {
        line += &format!("; auto {}", pm(&t.asr));
    }
    if let Some(t) = &e.search {
        line += &format!("; search {} AES {:.3}", pm(&t.asr), t.aes.mean);
    }
    if let (Some(t), Some(g)) = (&e.astar_free_fine, e.astar_fine_grid) {
        line += &format!("; A*-Free {g}x{g} {} AES {:.3}", pm(&t.asr), t.aes.mean);
    }
    for c in &e.costs {
        line += &format!(
            "; {} {} ms median, {:.0} solves mean",
            c.planner,
            c.median_ms
                .map_or_else(|| format!("{:.1} mean", c.mean_ms), |x| format!("{x:.1}")),
            c.mean_solves
        );
    }
    if let Some(w) = &e.where_astar_free_95 {
        if w.fields == 0 {
            line += "; no field where A*-Free >= 95%";
        } else {
            line += &format!(
                "; on the {} fields where A*-Free >= 95%: {:.1}%",
                w.fields,
                100.0 * w.learned_asr
            );
        }
    }
    if let Some(r) = &e.refusals {
        line += &format!("; {}", refusals_line(r));
    }
    line
}

/// What share of the steps played were refused, and why (shares of the refused steps).
pub fn refusals_line(r: &Refusals) -> String {
    let of = |n: u64, d: u64| 100.0 * n as f64 / d.max(1) as f64;
    format!(
        "{:.1}% of {} steps refused: phase {:.1}%, kinematics {:.1}% (start {:.1}%, path {:.1}%, \
         end {:.1}%), dynamics {:.1}%; {:.1}% knowable without the TFM",
        of(r.refused, r.steps),
        r.steps,
        of(r.phase, r.refused),
        of(
            r.kinematics_start + r.kinematics_path + r.kinematics_end,
            r.refused
        ),
        of(r.kinematics_start, r.refused),
        of(r.kinematics_path, r.refused),
        of(r.kinematics_end, r.refused),
        of(r.dynamics, r.refused),
        of(r.known_without_tfm, r.refused)
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_refusal_line_gives_shares_of_the_refused_steps() {
        let r = Refusals {
            steps: 200,
            refused: 50,
            phase: 10,
            kinematics_start: 0,
            kinematics_path: 5,
            kinematics_end: 25,
            dynamics: 10,
            known_without_tfm: 30,
        };
        assert_eq!(
            refusals_line(&r),
            "25.0% of 200 steps refused: phase 20.0%, kinematics 60.0% (start 0.0%, path 10.0%, \
             end 50.0%), dynamics 20.0%; 60.0% knowable without the TFM"
        );
        // No refusal: shares of nothing are 0, not NaN.
        assert!(!refusals_line(&Refusals::default()).contains("NaN"));
    }

    #[test]
    fn plan_costs_pool_every_pair_of_every_field_and_a_batch_counts_its_pairs() {
        let field = |costs: Vec<PairCosts>| FieldResult {
            index: 0,
            env: "e3".into(),
            seed: 1,
            learned: Summary::of(&[]),
            astar_free: None,
            astar_tripod: None,
            auto: None,
            refusals: None,
            search: None,
            search_stops: None,
            astar_free_fine: None,
            costs,
        };
        let timed = |ms: Vec<f64>, solves: Vec<u64>| PairCosts {
            planner: "search".into(),
            ms,
            solves,
            batch: None,
        };
        let batch = |pairs, ms, solves| PairCosts {
            planner: "learned".into(),
            ms: Vec::new(),
            solves: Vec::new(),
            batch: Some(BatchCost { pairs, ms, solves }),
        };
        let fields = vec![
            field(vec![
                timed(vec![1.0, 2.0, 3.0], vec![10, 20, 30]),
                batch(3, 30.0, 300),
            ]),
            field(vec![
                timed((4..=20).map(f64::from).collect(), vec![40; 17]),
                batch(1, 10.0, 100),
            ]),
        ];
        let s = PlanCost::of("search", &fields).unwrap();
        // 1..=20 ms over 20 pairs: the median (nearest rank) 10, the 95th 19, the mean 10.5.
        assert_eq!(s.pairs, 20);
        assert_eq!((s.median_ms, s.p95_ms), (Some(10.0), Some(19.0)));
        assert!((s.mean_ms - 10.5).abs() < 1e-12);
        assert_eq!(s.median_solves, Some(40.0));
        assert!((s.mean_solves - (60.0 + 17.0 * 40.0) / 20.0).abs() < 1e-12);
        // A batch: its time and solves over its pairs, no median.
        let l = PlanCost::of("learned", &fields).unwrap();
        assert_eq!((l.pairs, l.median_ms, l.p95_ms), (4, None, None));
        assert!((l.mean_ms - 10.0).abs() < 1e-12 && (l.mean_solves - 100.0).abs() < 1e-12);
        assert!(PlanCost::of("astar-free", &fields).is_none());
    }

    #[test]
    fn spread_is_mean_and_sample_deviation() {
        let s = Spread::of(&[0.9, 1.0, 0.8]).unwrap();
        assert!((s.mean - 0.9).abs() < 1e-12);
        assert!((s.std - 0.1).abs() < 1e-12);
        assert_eq!((s.min, s.max), (0.8, 1.0));
        assert_eq!(Spread::of(&[0.5]).unwrap().std, 0.0);
        assert!(Spread::of(&[]).is_none());
    }
}
