//! `hexgait report`: Tables 1, 2 and 5 and Figures 4b, 5, 7, 8 and 9 from recorded runs, side by
//! side with the paper's numbers.
//!
//! Inputs: run folders written by `hexgait train` (each with `checkpoint.json`, `curve.json`,
//! `eval.json`, and optionally `transfer-*.json` written by `hexgait eval --out`), found up to two
//! levels below each `--runs` folder; and A* results (`hexgait astar --json` output or the
//! `astar.json` of `hexgait run`). Runs are grouped by method, field kind, pile count and
//! variant (the observation mode, and the evaluation's weights when they are one of the averages:
//! [`variant`]); a group's cell is the mean ± standard deviation (n - 1) over its runs (seeds),
//! with `n` shown. Each variant gets its own Table 1 and Table 5 and its own rows of Table 2.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use serde_json::Value;

use hexgait_agents::checkpoint::{CheckpointMeta, CurvePoint, CHECKPOINT_FILE, CURVE_FILE};
use hexgait_agents::rollout::EvalWeights;
use hexgait_agents::Method;
use hexgait_core::game::{FootholdRule, GameParams};
use hexgait_core::robot::{LegId, Robot, LEGS};
use hexgait_core::terrain::Terrain;

use crate::charts::{heat_map, line_chart, palette, stacked_bars, Line};
use crate::fields_eval::FieldsEval;
use crate::learn::{EvalReport, EVAL_FILE};

/// File-name prefix of a run's own-field evaluations with candidate steps:
/// `eval-candidates-M.json`.
pub const CANDIDATES_PREFIX: &str = "eval-candidates-";

/// Folder of a run's held-out evaluations for Table 1, one `ENV-PILES.json` an environment.
pub const TABLE1_DIR: &str = "table1";

/// The environments of the paper's Table 1, as `(kind, piles)`.
pub const TABLE1_ENVS: [(hexgait_core::terrain::EnvKind, usize); 9] = {
    use hexgait_core::terrain::EnvKind::{E1, E2, E3};
    [
        (E1, 300),
        (E2, 300),
        (E3, 300),
        (E1, 200),
        (E2, 200),
        (E3, 200),
        (E1, 150),
        (E2, 150),
        (E3, 150),
    ]
};

/// The `PREFIX*.json` files in `dir`, sorted by name.
pub fn prefixed_json(dir: &Path, prefix: &str) -> Result<Vec<PathBuf>> {
    let mut names: Vec<PathBuf> = std::fs::read_dir(dir)
        .with_context(|| format!("listing {}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with(prefix) && n.ends_with(".json"))
        })
        .collect();
    names.sort();
    Ok(names)
}

/// One recorded run.
#[derive(Debug)]
pub struct Run {
    /// Folder.
    pub dir: PathBuf,
    /// Its checkpoint description.
    pub meta: CheckpointMeta,
    /// Its evaluation on its own field.
    pub eval: Option<EvalReport>,
    /// Evaluations on its own field with candidate steps (`eval-candidates-M.json`, written by
    /// `hexgait run --candidates M`), a variant of their own in Table 1.
    pub with_candidates: Vec<EvalReport>,
    /// Evaluations on other fields.
    pub transfers: Vec<EvalReport>,
    /// Its held-out evaluations for Table 1 (`RUN/table1/*.json`, written by `hexgait run
    /// --table1-fields K`): K reporting fields of each of the nine environments.
    pub table1: Vec<FieldsEval>,
    /// Learning curve.
    pub curve: Vec<CurvePoint>,
}

/// Training ASR over the last `window` episodes after each episode of a curve.
pub fn running_asr(curve: &[CurvePoint], window: usize) -> Vec<f64> {
    let window = window.max(1);
    let mut hits = 0usize;
    curve
        .iter()
        .enumerate()
        .map(|(i, p)| {
            hits += usize::from(p.success);
            if i >= window {
                hits -= usize::from(curve[i - window].success);
            }
            hits as f64 / (i + 1).min(window) as f64
        })
        .collect()
}

/// Training seconds until the running ASR (last `window` episodes) first reached the value it
/// ends with; `None` when it ends at 0.
pub fn secs_to_final_asr(curve: &[CurvePoint], window: usize) -> Option<f64> {
    let asr = running_asr(curve, window);
    let last = *asr.last()?;
    if last <= 0.0 {
        return None;
    }
    asr.iter()
        .position(|&a| a >= last - 1e-12)
        .map(|i| curve[i].secs)
}

/// Reads and parses a JSON file, naming it in the error.
pub(crate) fn read_json<T: serde::de::DeserializeOwned>(p: &Path) -> Result<T> {
    let text = std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
    serde_json::from_str(&text).with_context(|| format!("parsing {}", p.display()))
}

fn load_run(dir: &Path) -> Result<Run> {
    let meta: CheckpointMeta = read_json(&dir.join(CHECKPOINT_FILE))?;
    let eval = dir.join(EVAL_FILE);
    let eval = if eval.exists() {
        Some(read_json(&eval)?)
    } else {
        None
    };
    let curve = dir.join(CURVE_FILE);
    let curve = if curve.exists() {
        read_json(&curve)?
    } else {
        Vec::new()
    };
    let files = |prefix: &str| -> Result<Vec<EvalReport>> {
        prefixed_json(dir, prefix)?
            .iter()
            .map(|p| read_json(p))
            .collect()
    };
    let t1 = dir.join(TABLE1_DIR);
    let table1 = if t1.is_dir() {
        prefixed_json(&t1, "")?
            .iter()
            .map(|p| read_json(p))
            .collect::<Result<_>>()?
    } else {
        Vec::new()
    };
    Ok(Run {
        dir: dir.to_path_buf(),
        meta,
        eval,
        with_candidates: files(CANDIDATES_PREFIX)?,
        transfers: files("transfer-")?,
        table1,
        curve,
    })
}

/// Finds run folders at `roots` and up to two levels below them, sorted by path.
pub fn collect_runs(roots: &[PathBuf]) -> Result<Vec<Run>> {
    let mut dirs = Vec::new();
    for r in roots {
        let mut stack = vec![(r.clone(), 0)];
        while let Some((d, depth)) = stack.pop() {
            if d.join(CHECKPOINT_FILE).exists() {
                dirs.push(d);
                continue;
            }
            if depth < 2 {
                if let Ok(rd) = std::fs::read_dir(&d) {
                    for e in rd.flatten() {
                        if e.path().is_dir() {
                            stack.push((e.path(), depth + 1));
                        }
                    }
                }
            }
        }
        if !r.exists() {
            anyhow::bail!("{} does not exist", r.display());
        }
    }
    dirs.sort();
    dirs.dedup();
    dirs.iter()
        .map(|d| load_run(d).with_context(|| format!("run {}", d.display())))
        .collect()
}

/// The variant of the paper's protocol: its observation (eq. 12) and the trained weights.
const PAPER_VARIANT: &str = "paper";

/// What, beyond the method and the field, made an evaluation's figures ([`variant_label`]).
/// Figures of different variants are never pooled into one cell.
fn variant(meta: &CheckpointMeta, e: &EvalReport) -> String {
    variant_label(&meta.model.game, e.weights, e.candidates)
}

/// The run's observation mode; `reachable footholds` when its game lands swing feet by
/// `game.foothold: reachable`; `averaged` or `slow-averaged` when the evaluation played one of the
/// Polyak averages of the policy; and the candidate steps tried per step when more than the
/// paper's one.
fn variant_label(game: &GameParams, weights: EvalWeights, candidates: usize) -> String {
    let mut v = game.observation.name().to_string();
    if game.foothold != FootholdRule::Nearest {
        v.push_str(&format!(", {} footholds", game.foothold.name()));
    }
    match weights {
        EvalWeights::Current => {}
        EvalWeights::Averaged => v.push_str(", averaged"),
        EvalWeights::SlowAveraged => v.push_str(", slow-averaged"),
    }
    if candidates > 1 {
        format!("{v}, {candidates} candidates")
    } else {
        v
    }
}

fn mean_std(v: &[f64]) -> (f64, f64) {
    let n = v.len() as f64;
    let m = v.iter().sum::<f64>() / n.max(1.0);
    let var = if v.len() > 1 {
        v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1.0)
    } else {
        0.0
    };
    (m, var.sqrt())
}

fn cell(v: &[f64], pct: bool) -> String {
    if v.is_empty() {
        return "—".into();
    }
    let (m, s) = mean_std(v);
    if pct {
        format!("{:.0}% ± {:.0}% (n={})", 100.0 * m, 100.0 * s, v.len())
    } else {
        format!("{m:.3} ± {s:.3} (n={})", v.len())
    }
}

/// Paper Table 1: `(piles, env) -> (AER, AES, ASR)`.
fn paper_table1(piles: usize, env: &str) -> [&'static str; 3] {
    match (piles, env) {
        (300, "e1") => ["1.196 ± 0.460", "0.071 ± 0.022", "98% ± 1%"],
        (300, "e2") => ["2.575 ± 0.514", "0.057 ± 0.012", "100% ± 0%"],
        (300, "e3") => ["4.131 ± 0.469", "0.042 ± 0.017", "100% ± 0%"],
        (200, "e1") => ["1.798 ± 0.329", "0.079 ± 0.025", "97% ± 2%"],
        (200, "e2") => ["2.311 ± 0.513", "0.063 ± 0.021", "99% ± 1%"],
        (200, "e3") => ["2.628 ± 0.290", "0.057 ± 0.016", "99% ± 1%"],
        (150, "e1") => ["0.504 ± 0.358", "0.133 ± 0.058", "83% ± 9%"],
        (150, "e2") => ["1.805 ± 0.412", "0.091 ± 0.021", "92% ± 5%"],
        _ => ["1.867 ± 0.422", "0.085 ± 0.014", "96% ± 2%"],
    }
}

/// Table 1 on held-out fields: for each environment (kind and pile count) the policy's metric as
/// the mean ± standard deviation over the fields of `evals` of that environment (pooled when
/// several evaluations hold one), A*-Free's mean on the same pairs beside it, and the paper's
/// figure. A cell whose fields include a layout the policy trained on is marked `†` with a line
/// below saying so; an environment without fields is `—`.
pub fn held_out_table1(evals: &[&FieldsEval]) -> String {
    let mut s = String::from(
        "| N_p | metric | E1 ours | E1 A*-Free | E1 paper | E2 ours | E2 A*-Free | E2 paper | E3 ours | E3 A*-Free | E3 paper |\n|---|---|---|---|---|---|---|---|---|---|---|\n",
    );
    let mut not_held_out = false;
    // Environments with fields; of them, where our mean ASR is at or above the paper's, and
    // at or above A*-Free's.
    let (mut measured, mut above_paper, mut with_free, mut above_free) = (0, 0, 0, 0);
    for piles in [300, 200, 150] {
        for (k, name) in ["AER", "AES", "ASR"].iter().enumerate() {
            s.push_str(&format!("| {piles} | {name} |"));
            for env in ["e1", "e2", "e3"] {
                let of_cell: Vec<&&FieldsEval> = evals
                    .iter()
                    .filter(|e| {
                        e.family.piles == piles
                            && e.family.kinds.len() == 1
                            && e.family.kinds[0].to_string() == env
                    })
                    .collect();
                let fields: Vec<&crate::fields_eval::FieldResult> =
                    of_cell.iter().flat_map(|e| &e.fields).collect();
                let pick = |m: &hexgait_core::metrics::Summary| match k {
                    0 => m.aer,
                    1 => Some(m.aes),
                    _ => Some(m.asr),
                };
                let ours: Vec<f64> = fields.iter().filter_map(|f| pick(&f.learned)).collect();
                let free: Vec<f64> = fields
                    .iter()
                    .filter_map(|f| f.astar_free.as_ref().and_then(pick))
                    .collect();
                let mark = if of_cell.iter().any(|e| !e.held_out) {
                    not_held_out = true;
                    " †"
                } else {
                    ""
                };
                if k == 2 && !ours.is_empty() {
                    let m = mean_std(&ours).0;
                    measured += 1;
                    let paper: f64 = paper_table1(piles, env)[2]
                        .split('%')
                        .next()
                        .and_then(|p| p.trim().parse().ok())
                        .unwrap_or(f64::INFINITY);
                    above_paper += usize::from(100.0 * m + 1e-9 >= paper);
                    if !free.is_empty() {
                        with_free += 1;
                        above_free += usize::from(m + 1e-12 >= mean_std(&free).0);
                    }
                }
                let (ours, free) = if ours.is_empty() {
                    ("—".to_string(), "—".to_string())
                } else {
                    let (m, sd) = mean_std(&ours);
                    let free_mean = (!free.is_empty()).then(|| mean_std(&free).0);
                    match k {
                        2 => (
                            format!(
                                "{:.1}% ± {:.1}% ({} field{}){mark}",
                                100.0 * m,
                                100.0 * sd,
                                ours.len(),
                                if ours.len() == 1 { "" } else { "s" }
                            ),
                            free_mean.map_or("—".into(), |f| format!("{:.1}%", 100.0 * f)),
                        ),
                        _ => (
                            format!("{m:.3} ± {sd:.3}{mark}"),
                            free_mean.map_or("—".into(), |f| format!("{f:.3}")),
                        ),
                    }
                };
                s.push_str(&format!(
                    " {ours} | {free} | {} |",
                    paper_table1(piles, env)[k]
                ));
            }
            s.push('\n');
        }
    }
    if measured > 0 {
        s.push_str(&format!("\nMean ASR at or above the paper's in {above_paper} of {measured} environments, at or above A*-Free's on the same pairs in {above_free} of {with_free}.\n"));
    }
    if not_held_out {
        s.push_str("\n† Some of these fields share a layout with the fields the policy trained on: not held out.\n");
    }
    s.push_str("\nA*-Free has no reward (AER —). Our AER is not on the paper's scale: the paper does not give its reward constants (ours: docs/decisions.md).\n");
    s
}

/// Paper Table 2 rows: `(label, AER, AES, ASR)`.
const PAPER_TABLE2: [(&str, &str, &str, &str); 7] = [
    ("A*-Tripod", "-", "0.257 ± 0.021", "21% ± 5%"),
    ("A*-Free", "-", "0.189 ± 0.018", "42% ± 3%"),
    ("MASAC", "-0.696 ± 0.223", "0.215 ± 0.013", "46% ± 5%"),
    ("SAC-Free", "-0.911 ± 0.180", "0.231 ± 0.019", "32% ± 9%"),
    ("SAC-Tripod", "1.652 ± 0.385", "0.122 ± 0.018", "90% ± 4%"),
    ("HFG-DRL", "0.355 ± 0.266", "0.202 ± 0.015", "58% ± 5%"),
    (
        "Hybrid-MASAC (ours)",
        "1.867 ± 0.422",
        "0.085 ± 0.014",
        "96% ± 2%",
    ),
];

/// Paper Table 5: env -> (direct, 100 episodes, 500 episodes).
fn paper_table5(env: &str) -> [&'static str; 3] {
    match env {
        "e1" => ["6% ± 1%", "26% ± 5%", "58% ± 4%"],
        "e2" => ["4% ± 1%", "33% ± 6%", "65% ± 3%"],
        _ => ["62% ± 3%", "84% ± 2%", "90% ± 2%"],
    }
}

/// Moving average of the last `w` values.
fn moving(v: &[(f64, f64)], w: usize) -> Vec<(f64, f64)> {
    let mut out = Vec::with_capacity(v.len());
    let mut sum = 0.0;
    for i in 0..v.len() {
        sum += v[i].1;
        if i >= w {
            sum -= v[i - w].1;
        }
        out.push((v[i].0, sum / (i + 1).min(w) as f64));
    }
    out
}

fn coxa_angles(robot: &Robot, plan: &hexgait_core::astar::Plan) -> Vec<Vec<(f64, f64)>> {
    (0..LEGS)
        .map(|i| {
            plan.stances
                .iter()
                .enumerate()
                .filter_map(|(k, s)| {
                    let leg = LegId(i as u8);
                    let q = robot.ik_body(leg, &s.pose.to_body(&s.feet[i])).ok()?;
                    Some((k as f64, q.coxa.to_degrees()))
                })
                .collect()
        })
        .collect()
}

fn passable(evals: &[&EvalReport], size: f64, n: usize) -> Vec<Vec<f64>> {
    let mut grid = vec![vec![0.0; n]; n];
    for e in evals {
        for p in e.pairs.iter().filter(|p| p.record.success) {
            let mut seen = vec![vec![false; n]; n];
            for s in &p.plan.stances {
                let c = ((s.pose.position.x / size) * n as f64)
                    .floor()
                    .clamp(0.0, (n - 1) as f64) as usize;
                let r = ((s.pose.position.y / size) * n as f64)
                    .floor()
                    .clamp(0.0, (n - 1) as f64) as usize;
                if !seen[r][c] {
                    seen[r][c] = true;
                    grid[r][c] += 1.0;
                }
            }
        }
    }
    let max = grid.iter().flatten().copied().fold(0.0, f64::max);
    if max > 0.0 {
        for row in &mut grid {
            for v in row {
                *v /= max;
            }
        }
    }
    grid
}

/// Writes `out` (Markdown) and its figures next to it.
pub fn write_report(runs: &[Run], astar: &[PathBuf], out: &Path, commands: &str) -> Result<()> {
    let dir = out
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let mut s =
        String::from("# hexgait: Hybrid-MASAC and baselines, our numbers beside the paper's\n\n");
    s.push_str("Table 1: each cell ours as the mean ± standard deviation over held-out fields of its environment (fields and pairs that chose nothing, docs/results/protocol.md), A*-Free on the same pairs and the paper's number beside it. Tables 2 and 5: ours as the mean ± standard deviation over runs (n = runs, one seed each), evaluated on 100 seeded start/target pairs of the run's own field (with a family, field 0 of it: a training field) or the transfer's; the paper's number beside it. Runs listed at the end.\n\n");
    // Group own-field evaluations of runs trained from scratch, by method, field and variant.
    let scratch: Vec<&Run> = runs.iter().filter(|r| r.meta.init_from.is_none()).collect();
    let mut groups: BTreeMap<(String, String, usize, String), Vec<&EvalReport>> = BTreeMap::new();
    for r in &scratch {
        for e in r.eval.iter().chain(&r.with_candidates) {
            groups
                .entry((
                    r.meta.method.name().to_string(),
                    r.meta.field.env.clone(),
                    r.meta.field.piles,
                    variant(&r.meta, e),
                ))
                .or_default()
                .push(e);
        }
    }
    // The variants a method has runs in, the paper's first (always there, empty or not).
    let variants_of = |m: &str| -> Vec<String> {
        let mut v = vec![PAPER_VARIANT.to_string()];
        for k in groups.keys().filter(|k| k.0 == m) {
            if !v.contains(&k.3) {
                v.push(k.3.clone());
            }
        }
        v[1..].sort();
        v
    };
    let metric = |v: &[&EvalReport], k: usize| -> Vec<f64> {
        v.iter()
            .filter_map(|e| match k {
                0 => e.summary.aer,
                1 => Some(e.summary.aes),
                _ => Some(e.summary.asr),
            })
            .collect()
    };
    s.push_str(&format!("Variant: the observation mode (`{PAPER_VARIANT}` is eq. 12, `local` adds the piles nearest each foot, `sectors` the nearest pile in each direction from it), `reachable footholds` where a swing foot lands on the nearest pile inside its workspace (`game.foothold`; the paper: the nearest pile) and, where it is not the trained policy, the weights the evaluation played (`averaged`: their Polyak average, `slow-averaged`: a slower one), and `M candidates` where each step tried M draws of the policy and played the first the TFM accepted (beyond the paper; the paper's game tries one); docs/decisions.md. Runs of different variants are never pooled.\n\n"));
    // Table 1, one per variant: held-out fields of each environment (docs/results/protocol.md).
    let mut t1: BTreeMap<String, Vec<&FieldsEval>> = BTreeMap::new();
    for r in &scratch {
        for e in &r.table1 {
            t1.entry(variant_label(&r.meta.model.game, e.weights, e.candidates))
                .or_default()
                .push(e);
        }
    }
    let mut t1_variants = vec![PAPER_VARIANT.to_string()];
    for v in t1.keys() {
        if !t1_variants.contains(v) {
            t1_variants.push(v.clone());
        }
    }
    t1_variants[1..].sort();
    let mut missing = Vec::new();
    for var in t1_variants {
        let evals = t1.get(&var).cloned().unwrap_or_default();
        s.push_str(&format!(
            "## Table 1: Hybrid-MASAC in 9 environments (variant: {var})\n\n"
        ));
        if evals.is_empty() {
            missing.push(var);
            continue;
        }
        s.push_str(&format!("Held-out fields (the reporting set, docs/results/protocol.md): each cell the mean ± standard deviation over the fields of its environment, with A*-Free's mean on the same pairs beside it; runs: {}. The paper trains a policy in each environment; ours are the runs' policies, trained on {}.\n\n",
            evals.iter().map(|e| e.checkpoint.as_str()).collect::<std::collections::BTreeSet<_>>().into_iter().collect::<Vec<_>>().join(", "),
            evals.iter().map(|e| e.trained_on.as_str()).collect::<std::collections::BTreeSet<_>>().into_iter().collect::<Vec<_>>().join("; ")));
        s.push_str(&held_out_table1(&evals));
        s.push('\n');
    }
    if !missing.is_empty() {
        s.push_str(&format!(
            "No held-out Table 1 evaluation (`hexgait run --table1-fields K`, `RUN/{TABLE1_DIR}/`) yet for the variants: {}.\n\n",
            missing.join("; ")
        ));
    }
    // Table 2.
    s.push_str("## Table 2: all methods in E3 with 150 piles\n\n| method | variant | AER ours | AER paper | AES ours | AES paper | ASR ours | ASR paper |\n|---|---|---|---|---|---|---|---|\n");
    let mut astar_rows: BTreeMap<String, (Vec<f64>, Vec<f64>)> = BTreeMap::new();
    for p in astar {
        let v: Value = read_json(p)?;
        let items = match v {
            Value::Array(a) => a,
            other => vec![other],
        };
        for it in items {
            let (Some(m), Some(aes), Some(asr)) = (
                it["method"].as_str(),
                it["aes"].as_f64(),
                it["asr"].as_f64(),
            ) else {
                anyhow::bail!("{}: not an A* result (method, aes, asr)", p.display());
            };
            if it["env"].as_str() == Some("e3") && it["piles"].as_u64() == Some(150) {
                let e = astar_rows.entry(m.to_string()).or_default();
                e.0.push(aes);
                e.1.push(asr);
            }
        }
    }
    for (label, aer_p, aes_p, asr_p) in PAPER_TABLE2 {
        let rows: Vec<(String, String, String, String)> = match label {
            "A*-Tripod" | "A*-Free" => {
                let key = if label == "A*-Tripod" {
                    "a*-tripod"
                } else {
                    "a*-free"
                };
                let (a, b) = astar_rows.get(key).cloned().unwrap_or_default();
                vec![(
                    "-".to_string(),
                    "-".to_string(),
                    cell(&a, false),
                    cell(&b, true),
                )]
            }
            _ => {
                let m = Method::ALL
                    .into_iter()
                    .find(|m| m.label() == label)
                    .unwrap_or(Method::HybridMasac);
                variants_of(m.name())
                    .into_iter()
                    .map(|var| {
                        let g = groups
                            .get(&(m.name().into(), "e3".into(), 150, var.clone()))
                            .cloned()
                            .unwrap_or_default();
                        (
                            var,
                            cell(&metric(&g, 0), false),
                            cell(&metric(&g, 1), false),
                            cell(&metric(&g, 2), true),
                        )
                    })
                    .collect()
            }
        };
        for (var, aer, aes, asr) in rows {
            s.push_str(&format!(
                "| {label} | {var} | {aer} | {aer_p} | {aes} | {aes_p} | {asr} | {asr_p} |\n"
            ));
        }
    }
    // Table 5, one per variant: the source's observation mode and the transfer's weights.
    let sources: Vec<&Run> = scratch
        .iter()
        .copied()
        .filter(|r| {
            r.meta.method == Method::HybridMasac
                && r.meta.field.env == "e3"
                && r.meta.field.piles == 150
        })
        .collect();
    let mut t5_variants = vec![PAPER_VARIANT.to_string()];
    let mut seen = |v: String| {
        if !t5_variants.contains(&v) {
            t5_variants.push(v);
        }
    };
    for r in &sources {
        for t in &r.transfers {
            seen(variant(&r.meta, t));
        }
    }
    for r in runs.iter().filter(|r| r.meta.init_from.is_some()) {
        if let Some(e) = &r.eval {
            seen(variant(&r.meta, e));
        }
    }
    t5_variants[1..].sort();
    for var in &t5_variants {
        s.push_str(&format!("\n## Table 5: Hybrid-MASAC trained in E3 (150 piles), transferred (variant: {var})\n\n| to | direct ours | direct paper | fine-tune 100 ep. ours | paper | fine-tune 500 ep. ours | paper |\n|---|---|---|---|---|---|---|\n"));
        for env in ["e1", "e2", "e3"] {
            let direct: Vec<f64> = sources
                .iter()
                .flat_map(|r| r.transfers.iter().map(move |t| (r, t)))
                .filter(|(r, t)| t.env == env && !t.same_field && variant(&r.meta, t) == *var)
                .map(|(_, t)| t.summary.asr)
                .collect();
            let ft = |eps: u64| -> Vec<f64> {
                runs.iter()
                    .filter(|r| {
                        r.meta.init_from.is_some()
                            && r.meta.method == Method::HybridMasac
                            && r.meta.field.env == env
                    })
                    .filter(|r| {
                        let e = r.meta.counters.episodes;
                        if eps == 100 {
                            e < 300
                        } else {
                            e >= 300
                        }
                    })
                    .filter_map(|r| r.eval.as_ref().map(|e| (r, e)))
                    .filter(|(r, e)| variant(&r.meta, e) == *var)
                    .map(|(_, e)| e.summary.asr)
                    .collect()
            };
            let p = paper_table5(env);
            s.push_str(&format!(
                "| {} | {} | {} | {} | {} | {} | {} |\n",
                env.to_uppercase(),
                cell(&direct, true),
                p[0],
                cell(&ft(100), true),
                p[1],
                cell(&ft(500), true),
                p[2]
            ));
        }
    }
    s.push_str("\n\"E3\" in Table 5 is another random E3 field (another seed).\n\n## Figures\n\n");
    // Fig. 5: learning curves in E3/150.
    let e3: Vec<&Run> = sources.clone();
    if !e3.is_empty() {
        for (name, file, fixed, minutes) in [
            ("AER", "fig5-aer.svg", None, false),
            ("AES", "fig5-aes.svg", None, false),
            ("ASR", "fig5-asr.svg", Some((0.0, 1.0)), false),
            ("ASR", "fig5-asr-minutes.svg", Some((0.0, 1.0)), true),
        ] {
            let lines: Vec<Line> = e3
                .iter()
                .enumerate()
                .map(|(i, r)| {
                    let raw: Vec<(f64, f64)> = r
                        .curve
                        .iter()
                        .map(|p| {
                            (
                                if minutes {
                                    p.secs / 60.0
                                } else {
                                    p.episode as f64
                                },
                                match name {
                                    "AER" => p.reward_per_step,
                                    "AES" => p.steps_per_mm,
                                    _ => f64::from(u8::from(p.success)),
                                },
                            )
                        })
                        .collect();
                    Line {
                        points: moving(&raw, 200),
                        colour: palette(i),
                        label: format!(
                            "seed {} ({})",
                            r.meta.seed,
                            r.meta.model.game.observation.name()
                        ),
                    }
                })
                .collect();
            line_chart(
                &dir.join(file),
                &format!(
                    "Fig. 5: {name} while training, E3, 150 piles (mean of last 200 episodes)"
                ),
                if minutes {
                    "training minutes"
                } else {
                    "episode"
                },
                name,
                &lines,
                fixed,
            )?;
            s.push_str(&format!("![Fig. 5 {name}]({file})\n"));
        }
        s.push_str("\nTraining ASR (last 200 episodes) against training minutes:\n\n| run | observation | 5 min | 10 min | 15 min | 20 min | 25 min | 30 min | end |\n|---|---|---|---|---|---|---|---|---|\n");
        for r in &e3 {
            let asr = running_asr(&r.curve, r.meta.agent.train.window);
            let at = |mins: f64| -> String {
                let n = r.curve.iter().take_while(|p| p.secs <= 60.0 * mins).count();
                match (n, r.curve.last()) {
                    (0, _) => "—".into(),
                    (_, Some(last)) if last.secs < 60.0 * mins - 30.0 => "—".into(),
                    _ => format!("{:.0}%", 100.0 * asr[n - 1]),
                }
            };
            s.push_str(&format!(
                "| {} | {} | {} | {} | {} | {} | {} | {} | {} |\n",
                r.dir.display(),
                r.meta.model.game.observation.name(),
                at(5.0),
                at(10.0),
                at(15.0),
                at(20.0),
                at(25.0),
                at(30.0),
                asr.last()
                    .map_or("—".into(), |a| format!("{:.0}%", 100.0 * a)),
            ));
        }
        s.push('\n');
    }
    // Fig. 4b and Fig. 8: a trained plan.
    if let Some((run, e)) = e3.iter().find_map(|r| r.eval.as_ref().map(|e| (r, e))) {
        let terrain = Terrain::from_data(run.meta.terrain.clone())?;
        let robot = Robot::new(run.meta.model.robot.clone())?;
        let pick = e
            .pairs
            .iter()
            .position(|p| p.record.success)
            .or(if e.pairs.is_empty() { None } else { Some(0) });
        if let Some(i) = pick {
            let p = &e.pairs[i];
            hexgait_cli::draw::plan_svg(
                &terrain,
                &robot,
                &p.plan,
                &p.start,
                run.meta.model.game.target_radius,
                &dir.join("fig4b-plan.svg"),
            )?;
            s.push_str(&format!("Fig. 4b: pair {i} of the evaluation of {} ({}; {} steps): ![Fig. 4b](fig4b-plan.svg)\n\n", run.dir.display(), if p.record.success { "reached the target" } else { "did not reach the target" }, p.record.steps));
            let lines: Vec<Line> = coxa_angles(&robot, &p.plan)
                .into_iter()
                .enumerate()
                .map(|(l, pts)| Line {
                    points: pts,
                    colour: palette(l),
                    label: LegId(l as u8).name().to_string(),
                })
                .collect();
            line_chart(
                &dir.join("fig8-coxa.svg"),
                "Fig. 8: coxa angles along the plan of Fig. 4b (limits ±45°)",
                "step",
                "coxa angle [deg]",
                &lines,
                Some((-50.0, 50.0)),
            )?;
            s.push_str("![Fig. 8](fig8-coxa.svg)\n\n");
        }
    }
    // Fig. 7: gait types.
    let mut bars = Vec::new();
    for piles in [300, 200, 150] {
        for env in ["e1", "e2", "e3"] {
            if let Some(g) = groups.get(&(
                "hybrid-masac".into(),
                env.into(),
                piles,
                PAPER_VARIANT.to_string(),
            )) {
                let n = g.len() as f64;
                let avg = |f: fn(&EvalReport) -> f64| g.iter().map(|e| f(e)).sum::<f64>() / n;
                bars.push((
                    format!("{}/{piles}", env.to_uppercase()),
                    vec![
                        avg(|e| e.gaits.tripod),
                        avg(|e| e.gaits.quadruped),
                        avg(|e| e.gaits.wave),
                        avg(|e| e.gaits.other),
                    ],
                ));
            }
        }
    }
    if !bars.is_empty() {
        stacked_bars(
            &dir.join("fig7-gaits.svg"),
            "Fig. 7: gait types of Hybrid-MASAC plans (share of steps; variant paper)",
            &bars,
            &["tripod", "quadruped", "wave", "other"],
        )?;
        s.push_str("![Fig. 7](fig7-gaits.svg)\n\n");
        s.push_str("| field | tripod | quadruped | wave | other |\n|---|---|---|---|---|\n");
        for (name, v) in &bars {
            s.push_str(&format!(
                "| {name} | {:.0}% | {:.0}% | {:.0}% | {:.0}% |\n",
                100.0 * v[0],
                100.0 * v[1],
                100.0 * v[2],
                100.0 * v[3]
            ));
        }
        s.push('\n');
    }
    // Fig. 9: passable areas, free (Hybrid-MASAC) versus tripod (SAC-Tripod).
    for (m, file, title) in [
        (
            Method::HybridMasac,
            "fig9-free.svg",
            "Fig. 9a: COM cells passed by successful plans, free gait (Hybrid-MASAC)",
        ),
        (
            Method::SacTripod,
            "fig9-tripod.svg",
            "Fig. 9b: the same, tripod gait (SAC-Tripod)",
        ),
    ] {
        let evals: Vec<&EvalReport> = scratch
            .iter()
            .filter(|r| r.meta.method == m && r.meta.field.env == "e3" && r.meta.field.piles == 150)
            .filter_map(|r| r.eval.as_ref())
            .collect();
        if let Some(first) = scratch
            .iter()
            .find(|r| r.meta.method == m && r.meta.field.env == "e3" && r.meta.field.piles == 150)
        {
            heat_map(
                &dir.join(file),
                title,
                &passable(&evals, first.meta.terrain.size, 20),
                first.meta.terrain.size,
            )?;
            s.push_str(&format!("![{title}]({file})\n"));
        }
    }
    s.push_str("\n## Runs\n\n| folder | method | observation | field (field seed) | run seed | episodes | updates | train time | training ASR (last window) | time to reach it | eval policy | eval weights | eval AER | AES | ASR |\n|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n");
    for r in runs {
        let c = r.meta.counters;
        let (policy, weights, aer, aes, asr) = r
            .eval
            .as_ref()
            .map(|e| {
                (
                    e.policy.name().to_string(),
                    e.weights.name().to_string(),
                    e.summary.aer.map(|v| format!("{v:.3}")).unwrap_or_default(),
                    format!("{:.3}", e.summary.aes),
                    format!("{:.0}%", 100.0 * e.summary.asr),
                )
            })
            .unwrap_or_default();
        s.push_str(&format!(
            "| {} | {} | {} | {}/{} ({}) | {} | {} | {} | {:.1} min | {} | {} | {policy} | {weights} | {aer} | {aes} | {asr} |\n",
            r.dir.display(),
            r.meta.method,
            r.meta.model.game.observation.name(),
            r.meta.field.env,
            r.meta.field.piles,
            r.meta.field.seed.map_or("file".to_string(), |s| s.to_string()),
            r.meta.seed,
            c.episodes,
            c.updates,
            c.train_secs / 60.0,
            running_asr(&r.curve, r.meta.agent.train.window)
                .last()
                .map(|a| format!("{:.0}%", 100.0 * a))
                .unwrap_or_default(),
            secs_to_final_asr(&r.curve, r.meta.agent.train.window)
                .map(|t| format!("{:.1} min", t / 60.0))
                .unwrap_or_else(|| "-".into()),
        ));
    }
    if !commands.is_empty() {
        s.push_str(&format!(
            "\n## Commands\n\n```sh\n{}\n```\n",
            commands.trim_end()
        ));
    }
    Ok(hexgait_agents::checkpoint::write_atomic(out, s.as_bytes())?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use hexgait_core::game::ObservationMode;

    fn curve(successes: &[bool]) -> Vec<CurvePoint> {
        successes
            .iter()
            .enumerate()
            .map(|(i, &success)| CurvePoint {
                episode: i as u64 + 1,
                transitions: 0,
                updates: 0,
                secs: 10.0 * (i as f64 + 1.0),
                steps: 1,
                reward_per_step: 0.0,
                steps_per_mm: 0.0,
                success,
                remaining_mm: 0.0,
                feasible_share: 1.0,
            })
            .collect()
    }

    #[test]
    fn a_variant_names_the_observation_a_foothold_rule_other_than_the_papers_the_weights_and_candidates(
    ) {
        let mut game = GameParams::default();
        assert_eq!(variant_label(&game, EvalWeights::Current, 1), PAPER_VARIANT);
        game.observation = ObservationMode::Local;
        assert_eq!(
            variant_label(&game, EvalWeights::SlowAveraged, 4),
            "local, slow-averaged, 4 candidates"
        );
        game.foothold = FootholdRule::Reachable;
        assert_eq!(
            variant_label(&game, EvalWeights::Current, 1),
            "local, reachable footholds"
        );
        assert_eq!(
            variant_label(&game, EvalWeights::Averaged, 2),
            "local, reachable footholds, averaged, 2 candidates"
        );
    }

    #[test]
    fn the_running_asr_slides_over_the_window_and_the_time_to_it_is_its_first_reach() {
        let c = curve(&[false, true, true, false, true, true]);
        let asr = running_asr(&c, 2);
        assert_eq!(asr, vec![0.0, 0.5, 1.0, 0.5, 0.5, 1.0]);
        // Ends at 1.0, first reached after episode 3 (30 s).
        assert_eq!(secs_to_final_asr(&c, 2), Some(30.0));
        assert_eq!(secs_to_final_asr(&curve(&[false, false]), 2), None);
        assert_eq!(secs_to_final_asr(&[], 2), None);
    }
}
