//! The report's tables: Table 1 on held-out fields, Table 2, Table 5, the runs, each beside the
//! paper's numbers; and the variants that keep runs of different settings apart.

use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::Result;
use serde_json::Value;

use hexgait_agents::checkpoint::CheckpointMeta;
use hexgait_agents::rollout::EvalWeights;
use hexgait_agents::Method;
use hexgait_core::game::{FootholdRule, GameParams};

use super::{read_json, running_asr, secs_to_final_asr, Inputs, Run, TABLE1_DIR};
use crate::fields_eval::record::FieldsEval;
use crate::learn::EvalReport;

/// The variant of the paper's protocol: its observation (eq. 12) and the trained weights.
pub(crate) const PAPER_VARIANT: &str = "paper";

/// What, beyond the method and the field, made an evaluation's figures ([`variant_label`]).
/// Figures of different variants are never pooled into one cell.
pub(crate) fn variant(meta: &CheckpointMeta, e: &EvalReport) -> String {
    variant_label(&meta.model.game, e.weights, e.candidates)
}

/// The run's observation mode; `reachable footholds` when its game lands swing feet by
/// `game.foothold: reachable`; `averaged` or `slow-averaged` when the evaluation played one of the
/// Polyak averages of the policy; and the candidate steps tried per step when more than the
/// paper's one.
pub(crate) fn variant_label(game: &GameParams, weights: EvalWeights, candidates: usize) -> String {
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

pub(crate) fn mean_std(v: &[f64]) -> (f64, f64) {
    let n = v.len() as f64;
    let m = v.iter().sum::<f64>() / n.max(1.0);
    let var = if v.len() > 1 {
        v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1.0)
    } else {
        0.0
    };
    (m, var.sqrt())
}

pub(crate) fn cell(v: &[f64], pct: bool) -> String {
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
                let fields: Vec<&crate::fields_eval::record::FieldResult> =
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

/// The title, what a cell is, and what a variant is.
pub(super) fn intro() -> String {
    let mut s =
        String::from("# hexgait: Hybrid-MASAC and baselines, our numbers beside the paper's\n\n");
    s.push_str("Table 1: each cell ours as the mean ± standard deviation over held-out fields of its environment (fields and pairs that chose nothing, docs/results/protocol.md), A*-Free on the same pairs and the paper's number beside it. Tables 2 and 5: ours as the mean ± standard deviation over runs (n = runs, one seed each), evaluated on 100 seeded start/target pairs of the run's own field (with a family, field 0 of it: a training field) or the transfer's; the paper's number beside it. Runs listed at the end.\n\n");
    s.push_str(&format!("Variant: the observation mode (`{PAPER_VARIANT}` is eq. 12, `local` adds the piles nearest each foot, `sectors` the nearest pile in each direction from it), `reachable footholds` where a swing foot lands on the nearest pile inside its workspace (`game.foothold`; the paper: the nearest pile) and, where it is not the trained policy, the weights the evaluation played (`averaged`: their Polyak average, `slow-averaged`: a slower one), and `M candidates` where each step tried M draws of the policy and played the first the TFM accepted (beyond the paper; the paper's game tries one); docs/decisions.md. Runs of different variants are never pooled.\n\n"));
    s
}

/// Table 1, one a variant: held-out fields of each environment (docs/results/protocol.md),
/// and the variants that have none yet.
pub(super) fn table1(x: &Inputs) -> String {
    let scratch = &x.scratch;
    let mut s = String::new();
    let mut t1: BTreeMap<String, Vec<&FieldsEval>> = BTreeMap::new();
    for r in scratch {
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
    s
}

/// Table 2: every method in E3 with 150 piles, a row a variant, A* from the `astar` files.
pub(super) fn table2(x: &Inputs, astar: &[PathBuf]) -> Result<String> {
    let groups = &x.groups;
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
    let mut s = String::new();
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
    Ok(s)
}

/// Table 5, one a variant: the source's observation mode and the transfer's weights; direct
/// transfer and fine-tuning for 100 and 500 episodes.
pub(super) fn table5(x: &Inputs) -> String {
    let (runs, sources) = (x.runs, &x.sources);
    let mut s = String::new();
    let mut t5_variants = vec![PAPER_VARIANT.to_string()];
    let mut seen = |v: String| {
        if !t5_variants.contains(&v) {
            t5_variants.push(v);
        }
    };
    for r in sources {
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
    s
}

/// The runs, a row each: what they are, how long they trained, how they evaluate.
pub(super) fn runs(runs: &[Run]) -> String {
    let mut s = String::new();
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
    s
}

/// The commands that made the report, when given.
pub(super) fn commands(commands: &str) -> String {
    let mut s = String::new();
    if !commands.is_empty() {
        s.push_str(&format!(
            "\n## Commands\n\n```sh\n{}\n```\n",
            commands.trim_end()
        ));
    }
    s
}
