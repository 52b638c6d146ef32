//! What `hexgait eval --fields` writes ([`FieldsEval`], `eval-fields.json`): each field's
//! figures for each planner, their spread over the fields, what each planner cost, and the
//! summary lines; computed from the fields' results by [`summarise`], so a JSON can be read,
//! checked and summarised again without running anything.

use serde::{Deserialize, Serialize};

use hexgait_agents::rollout::{EvalPolicy, EvalWeights, Refusals};
use hexgait_agents::search::SearchParams;
use hexgait_core::metrics::Summary;
use hexgait_core::terrain::FieldFamily;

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

const ZERO: Spread = Spread {
    mean: 0.0,
    std: 0.0,
    min: 0.0,
    max: 0.0,
};

pub(super) const EMPTY: PlannerSpread = PlannerSpread {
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
