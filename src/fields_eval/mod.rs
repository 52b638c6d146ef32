//! `hexgait eval --fields K --field-seed S`: a checkpoint on many fields, beside A*.
//!
//! Each field of the family ([`FieldFamily`]) gets the same `P` seeded start/target pairs for
//! every planner ([`evaluation_pairs`] with one pair seed): the learned policy (as
//! [`crate::learn::eval_checkpoint`] plays it), A*-Free and A*-Tripod. The JSON
//! ([`FieldsEval`](record::FieldsEval)) holds each field's AER, AES and ASR for each planner and their mean and
//! standard deviation over the fields, and says whether every field is held out: no field shares
//! a layout (a seed, [`FieldFamily::holds_layout`]) with the fields the policy trained on.
//!
//! With `--search`, the `search` planner ([`hexgait_agents::search`]) plays the same pairs too,
//! and with `--astar-fine-grid N` A*-Free plans them again on an `N x N` grid (the strongest
//! classical planner beside the paper's 20 x 20). Every planner's cost is recorded pair by pair
//! ([`PairCosts`](record::PairCosts): plan time and TFM solves) and summarised over every pair of every field
//! ([`PlanCost`](record::PlanCost)). The planners run one after another, never beside each other, so each time is
//! the machine's alone; A* plans each pair with a cold edge cache (a user's first query on a
//! field, as the `Plan` RPC does). The learned policy plays all of a field's pairs in one batch,
//! so its time per pair is the batch's time over its pairs (no median). The JSON's types and its
//! summary are [`record`]; the evaluation that makes it is here.

use std::path::Path;
use std::sync::Arc;
use std::time::Instant;

use anyhow::{bail, Context, Result};

use hexgait_agents::checkpoint::load_checkpoint;
use hexgait_agents::export::{is_export, read_export};
use hexgait_agents::policy::ActingPolicy;
use hexgait_agents::rollout::{evaluate, EvalPolicy, EvalWeights, Refusals, ThreadedTfm};
use hexgait_agents::search::{search, SearchParams};
use hexgait_core::game::Counted;
use hexgait_core::metrics::{evaluation_pairs, EpisodeRecord, Summary};
use hexgait_core::terrain::{EnvKind, FieldFamily};
use hexgait_core::tfm::GaitMode;

pub mod record;

use record::{
    summarise, BatchCost, FieldResult, FieldsEval, PairCosts, EMPTY, FIELDS_EVAL_VERSION,
};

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
