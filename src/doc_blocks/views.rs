//! The views a block can ask of its JSON: of a [`FieldsEval`] (`summary`, `costs`,
//! `search-targets`, `targets` and the rest of [`render_fields_eval`]), of a folder of Table 1
//! evaluations (`table1`), of a sweep (`sweep`), of demonstrations (`demos`).

use std::path::Path;

use anyhow::{bail, Result};

use crate::fields_eval::record::{FieldsEval, PlannerSpread};

fn pct(x: f64) -> String {
    format!("{:.1}%", 100.0 * x)
}

fn pm(s: &crate::fields_eval::record::Spread) -> String {
    format!("{:.1}% ± {:.1}%", 100.0 * s.mean, 100.0 * s.std)
}

fn planner_row(name: &str, p: &PlannerSpread) -> String {
    format!(
        "| {name} | {} | {} | {:.3} ± {:.3} |\n",
        pm(&p.asr),
        pct(p.asr.min),
        p.aes.mean,
        p.aes.std
    )
}

/// Of the fields with an `auto` figure, how many it solves at least as many pairs of as both
/// `search` and A*-Free (issue 31's target for `auto`), and how many there are.
pub fn auto_at_least_both(e: &FieldsEval) -> (usize, usize) {
    let with: Vec<_> = e.fields.iter().filter(|f| f.auto.is_some()).collect();
    let at_least = with
        .iter()
        .filter(|f| {
            let auto = f.auto.map_or(0.0, |a| a.asr);
            let free = f.astar_free.map_or(0.0, |a| a.asr);
            let first = f.search.map_or(f.learned.asr, |a| a.asr);
            auto + 1e-12 >= first.max(free)
        })
        .count();
    (at_least, with.len())
}

/// The name of A*-Free on the finer grid of `e`.
fn fine_name(e: &FieldsEval) -> String {
    e.astar_fine_grid.map_or("A*-Free (fine grid)".into(), |g| {
        format!("A*-Free {g} x {g}")
    })
}

/// The `search-targets` view: issue 42's targets for the policy alone and `search` against what
/// `e` measured (all planners on its pairs): on the reporting set's E3/150 the policy alone at
/// A*-Free 20 x 20's ASR with at most 1.25 times its AES, and `search` at the fine grid's ASR at
/// half its median time and half its solves with A*-Free 20 x 20's AES at most; on sparser fields
/// (fewer than 150 piles) `search` 10 points above the fine grid.
fn render_search_targets(e: &FieldsEval) -> Result<String> {
    let (Some(free), Some(fine_spread), Some(search)) =
        (&e.astar_free, &e.astar_free_fine, &e.search)
    else {
        bail!("the search-targets view needs A*-Free, the fine grid and search in one evaluation");
    };
    let cost = |p: &str| e.costs.iter().find(|c| c.planner == p);
    let (Some(sc), Some(fc)) = (cost("search"), cost("astar-free-fine")) else {
        bail!("the search-targets view needs the costs of search and the fine grid");
    };
    let fine = fine_name(e);
    let mut s = format!(
        "Issue 42's targets on {} ({} pairs each, pair seed {}):\n\n| target | measured | |\n|---|---|---|\n",
        e.family.label(),
        e.pairs,
        e.pair_seed
    );
    let mut row = |what: String, measured: String, ok: bool| {
        s += &format!("| {what} | {measured} | {} |\n", verdict(ok));
    };
    let eps = 1e-12;
    if e.family.piles >= 150 {
        row(
            format!(
                "{} alone, one try a step: mean ASR at least A*-Free 20 x 20's",
                e.method
            ),
            format!("{} against {}", pct(e.learned.asr.mean), pct(free.asr.mean)),
            e.learned.asr.mean + eps >= free.asr.mean,
        );
        row(
            format!(
                "{} alone: AES at most 1.25 times A*-Free 20 x 20's",
                e.method
            ),
            format!(
                "{:.3} against {:.3} (x{:.2})",
                e.learned.aes.mean,
                free.aes.mean,
                e.learned.aes.mean / free.aes.mean
            ),
            e.learned.aes.mean <= 1.25 * free.aes.mean + eps,
        );
        row(
            format!("`search`: mean ASR at least {fine}'s"),
            format!(
                "{} against {}",
                pct(search.asr.mean),
                pct(fine_spread.asr.mean)
            ),
            search.asr.mean + eps >= fine_spread.asr.mean,
        );
        if let (Some(a), Some(b)) = (sc.median_ms, fc.median_ms) {
            row(
                format!("`search`: median plan time at most half {fine}'s (cold)"),
                format!("{a:.1} ms against {b:.1} ms"),
                a <= 0.5 * b + eps,
            );
        }
        row(
            format!("`search`: mean TFM solves a plan at most half {fine}'s"),
            format!("{:.0} against {:.0}", sc.mean_solves, fc.mean_solves),
            sc.mean_solves <= 0.5 * fc.mean_solves + eps,
        );
        row(
            "`search`: AES at most A*-Free 20 x 20's".into(),
            format!("{:.3} against {:.3}", search.aes.mean, free.aes.mean),
            search.aes.mean <= free.aes.mean + eps,
        );
    } else {
        row(
            format!("`search`: mean ASR at least {fine}'s + 10 points"),
            format!(
                "{} against {} ({:+.1} points)",
                pct(search.asr.mean),
                pct(fine_spread.asr.mean),
                100.0 * (search.asr.mean - fine_spread.asr.mean)
            ),
            search.asr.mean + eps >= fine_spread.asr.mean + 0.10,
        );
    }
    Ok(s)
}

/// The `costs` view: each planner's plan time and TFM solves over every pair.
fn render_costs(e: &FieldsEval) -> Result<String> {
    if e.costs.is_empty() {
        bail!("the evaluation has no costs (made before they were recorded)");
    }
    let mut s = String::from(
        "| planner | median plan [ms] | p95 [ms] | mean [ms] | median TFM solves | mean TFM solves |\n|---|---|---|---|---|---|\n",
    );
    let ms = |x: Option<f64>| x.map_or("-".into(), |x| format!("{x:.1}"));
    for c in &e.costs {
        let name = match c.planner.as_str() {
            "learned" => format!("{} alone (all pairs in one batch)", e.method),
            "search" => "search".into(),
            "astar-free" => "A*-Free 20 x 20, cold".into(),
            "astar-free-fine" => format!("{}, cold", fine_name(e)),
            "astar-tripod" => "A*-Tripod 20 x 20, cold".into(),
            other => other.into(),
        };
        s += &format!(
            "| {name} | {} | {} | {:.1} | {} | {:.0} |\n",
            ms(c.median_ms),
            ms(c.p95_ms),
            c.mean_ms,
            c.median_solves.map_or("-".into(), |x| format!("{x:.0}")),
            c.mean_solves
        );
    }
    Ok(s)
}

fn verdict(reached: bool) -> &'static str {
    if reached {
        "**reached**"
    } else {
        "**missed**"
    }
}

/// Issue 31's targets for a general E3/150 policy on held-out fields, against what `e` measured:
/// with one try a step, the mean ASR at least A*-Free's and at least 96% over the fields where
/// A*-Free solves 95%; with candidate steps, 99% there; `auto` at or above both the policy and
/// A*-Free on every field.
fn render_targets(e: &FieldsEval) -> String {
    let mut s = format!(
        "Targets for {} {} ({}):\n\n| target | measured | |\n|---|---|---|\n",
        e.method,
        if e.candidates > 1 {
            format!("with {} candidate steps", e.candidates)
        } else {
            "with one try a step".to_string()
        },
        e.family.label()
    );
    if e.candidates <= 1 {
        if let Some(f) = &e.astar_free {
            s += &format!(
                "| mean ASR over the fields at least A*-Free's | {} against {} | {} |\n",
                pct(e.learned.asr.mean),
                pct(f.asr.mean),
                verdict(e.learned.asr.mean + 1e-12 >= f.asr.mean)
            );
        }
    }
    let want = if e.candidates > 1 { 0.99 } else { 0.96 };
    if let Some(w) = &e.where_astar_free_95 {
        s += &format!(
            "| at least {} mean over the {} fields where A*-Free solves 95% | {} | {} |\n",
            pct(want),
            w.fields,
            pct(w.learned_asr),
            verdict(w.learned_asr + 1e-12 >= want)
        );
    }
    if e.auto.is_some() {
        let (at_least, of) = auto_at_least_both(e);
        s += &format!(
            "| `auto` at or above both {} and A*-Free on every field (by construction here: pair for pair {}'s plan, else A*-Free's) | {at_least} of {of} fields | {} |\n",
            if e.search.is_some() { "`search`" } else { "the policy" },
            if e.search.is_some() { "the search" } else { "the policy" },
            verdict(at_least == of)
        );
    }
    s
}

/// The Markdown a view of `e` gives.
pub fn render_fields_eval(e: &FieldsEval, view: &str) -> Result<String> {
    let tries = if e.candidates > 1 {
        format!(
            "{} candidate steps a step (refused draws cost no step: AES is not comparable with the paper's)",
            e.candidates
        )
    } else {
        "one try a step (the paper's game)".to_string()
    };
    let head = format!(
        "{} trained on {} ({} updates, {:.0} min; observation `{}`, foothold `{}`), {} weights, {tries}; \
         on {} {}, {} pairs each, pair seed {}:\n\n",
        e.method,
        e.trained_on,
        e.trained_updates,
        e.trained_secs / 60.0,
        e.observation,
        e.foothold,
        e.weights.name(),
        e.family.label(),
        if e.held_out {
            "(held out: layouts the policy never saw)"
        } else {
            "(NOT held out: the policy trained on some of these layouts)"
        },
        e.pairs,
        e.pair_seed,
    );
    match view {
        "summary" => {
            let mut s = head;
            s += "| planner | ASR (mean ± sd over fields) | worst field | AES |\n|---|---|---|---|\n";
            s += &planner_row(&e.method, &e.learned);
            if let Some(f) = &e.astar_free {
                s += &planner_row("A*-Free", f);
            }
            if let Some(t) = &e.astar_tripod {
                s += &planner_row("A*-Tripod", t);
            }
            if let Some(t) = &e.search {
                s += &planner_row("search (the policy's steps, searched)", t);
            }
            if let Some(t) = &e.astar_free_fine {
                s += &planner_row(&fine_name(e), t);
            }
            // An evaluation from before `search` computed `auto` from the policy with candidates.
            let (first, first_s) = if e.search.is_some() {
                ("search", "`search`")
            } else {
                ("the policy", "the policy")
            };
            if let Some(t) = &e.auto {
                s += &planner_row(&format!("auto ({first}, then A*-Free)"), t);
            }
            if e.auto.is_some() {
                let (at_least, of) = auto_at_least_both(e);
                s += &format!(
                    "\n`auto` solves at least as many pairs as both {first_s} and A*-Free on {at_least} of {of} fields (pair for pair it is {}'s plan, else A*-Free's, so it cannot do worse; what it measures is the level it reaches).\n",
                    if e.search.is_some() { "the search" } else { "the policy" }
                );
            }
            if let Some(w) = e.where_astar_free_95.as_ref().filter(|w| w.fields == 0) {
                s += &format!(
                    "\nOn none of the {} fields does A*-Free solve at least {} of the pairs.\n",
                    e.fields.len(),
                    pct(w.threshold)
                );
            } else if let Some(w) = &e.where_astar_free_95 {
                s += &format!(
                    "\nOn the {} of {} fields where A*-Free solves at least 95% of the pairs: {} {}, A*-Free {}.\n",
                    w.fields,
                    e.fields.len(),
                    e.method,
                    pct(w.learned_asr),
                    pct(w.astar_free_asr)
                );
            }
            Ok(s)
        }
        "fields" => {
            let mut s = head;
            let searched = e.search.is_some() || e.astar_free_fine.is_some();
            s += "| field | seed | learned ASR | AES | A*-Free ASR | A*-Tripod ASR | auto ASR |";
            if searched {
                s += &format!(" search ASR | {} ASR |", fine_name(e));
            }
            s += "\n|---|---|---|---|---|---|---|";
            if searched {
                s += "---|---|";
            }
            s += "\n";
            let opt =
                |x: Option<hexgait_core::metrics::Summary>| x.map_or("-".into(), |x| pct(x.asr));
            for f in &e.fields {
                s += &format!(
                    "| {} {} | {} | {} | {:.3} | {} | {} | {} |",
                    f.env,
                    f.index,
                    f.seed,
                    pct(f.learned.asr),
                    f.learned.aes,
                    opt(f.astar_free),
                    opt(f.astar_tripod),
                    opt(f.auto)
                );
                if searched {
                    s += &format!(" {} | {} |", opt(f.search), opt(f.astar_free_fine));
                }
                s += "\n";
            }
            Ok(s)
        }
        "targets" => Ok(render_targets(e)),
        "costs" => render_costs(e),
        "search-targets" => render_search_targets(e),
        other => {
            bail!("unknown view {other:?} of a many-field evaluation: summary, fields, targets, costs, search-targets (or table1, of a folder)")
        }
    }
}

/// The `table1` view: the many-field evaluations of one policy in `dir` (one an environment),
/// as Table 1 on held-out fields ([`crate::report::tables::held_out_table1`]).
pub fn render_table1(dir: &Path) -> Result<String> {
    let evals: Vec<FieldsEval> = crate::report::prefixed_json(dir, "")?
        .iter()
        .map(|p| crate::report::read_json(p))
        .collect::<Result<_>>()?;
    let Some(first) = evals.first() else {
        bail!(
            "{}: no evaluation (`hexgait eval --fields`) in the folder",
            dir.display()
        );
    };
    for e in &evals[1..] {
        if (&e.checkpoint, e.weights, e.candidates, e.trained_updates)
            != (
                &first.checkpoint,
                first.weights,
                first.candidates,
                first.trained_updates,
            )
        {
            bail!(
                "{}: the evaluations are of more than one policy ({} and {})",
                dir.display(),
                first.checkpoint,
                e.checkpoint
            );
        }
    }
    let counts: std::collections::BTreeSet<usize> = evals.iter().map(|e| e.fields.len()).collect();
    let seeds: std::collections::BTreeSet<(u64, usize, u64)> = evals
        .iter()
        .map(|e| (e.family.first_seed, e.pairs, e.pair_seed))
        .collect();
    let mut s = format!(
        "{} trained on {} ({} updates, {:.0} min; observation `{}`, foothold `{}`), {} weights, one try a step{}; each cell the mean ± sd over {} fields of its environment ({}), A*-Free on the same pairs beside it; the paper's figure is of a policy trained in that environment:\n\n",
        first.method,
        first.trained_on,
        first.trained_updates,
        first.trained_secs / 60.0,
        first.observation,
        first.foothold,
        first.weights.name(),
        if first.candidates > 1 {
            format!(" ({} candidate steps)", first.candidates)
        } else {
            String::new()
        },
        counts
            .iter()
            .map(|c| c.to_string())
            .collect::<Vec<_>>()
            .join(" or "),
        seeds
            .iter()
            .map(|(f, p, ps)| format!("field seeds from {f}, {p} pairs each, pair seed {ps}"))
            .collect::<Vec<_>>()
            .join("; "),
    );
    let refs: Vec<&FieldsEval> = evals.iter().collect();
    s += &crate::report::tables::held_out_table1(&refs);
    Ok(s)
}

/// The `sweep` view: a folder of many-field evaluations of one setting each (a tuning sweep),
/// a row a file and planner: its fields, ASR, AES, median plan time and mean TFM solves, and for
/// `search` its settings and why its searches stopped.
pub fn render_sweep(dir: &Path) -> Result<String> {
    let files = crate::report::prefixed_json(dir, "")?;
    if files.is_empty() {
        bail!("{}: no evaluation in the folder", dir.display());
    }
    let mut s = String::from(
        "| file | fields | planner | settings | ASR (mean ± sd over fields) | AES | median plan [ms] | mean TFM solves | searches stopped |\n|---|---|---|---|---|---|---|---|---|\n",
    );
    for p in &files {
        let e: FieldsEval = crate::report::read_json(p)?;
        let name = p.file_name().and_then(|n| n.to_str()).unwrap_or("?");
        let fields = format!("{}, {} pairs each", e.family.label(), e.pairs);
        let cost = |planner: &str| e.costs.iter().find(|c| c.planner == planner);
        let mut rows: Vec<(String, String, &PlannerSpread, &str, String)> = Vec::new();
        if let Some(t) = &e.search {
            let settings = e.search_params.map_or(String::new(), |q| {
                format!(
                    "samples {}, weight {}, visits {}, {} expansions{}",
                    q.samples,
                    q.weight,
                    q.visits,
                    q.max_expansions,
                    if q.prefilter { "" } else { ", no prefilter" }
                )
            });
            let mut stops = std::collections::BTreeMap::new();
            for f in &e.fields {
                for (k, v) in f.search_stops.iter().flatten() {
                    *stops.entry(k.clone()).or_insert(0usize) += v;
                }
            }
            let stops: Vec<String> = stops.iter().map(|(k, v)| format!("{k} {v}")).collect();
            rows.push(("search".into(), settings, t, "search", stops.join(", ")));
        }
        if let Some(t) = &e.astar_free {
            rows.push((
                "A*-Free 20 x 20".into(),
                String::new(),
                t,
                "astar-free",
                String::new(),
            ));
        }
        if let Some(t) = &e.astar_free_fine {
            rows.push((
                fine_name(&e),
                String::new(),
                t,
                "astar-free-fine",
                String::new(),
            ));
        }
        for (planner, settings, t, key, stops) in rows {
            let c = cost(key);
            s += &format!(
                "| `{name}` | {fields} | {planner} | {settings} | {} | {:.3} | {} | {} | {stops} |\n",
                pm(&t.asr),
                t.aes.mean,
                c.and_then(|c| c.median_ms)
                    .map_or("-".into(), |x| format!("{x:.1}")),
                c.map_or("-".into(), |c| format!("{:.0}", c.mean_solves)),
            );
        }
    }
    Ok(s)
}

/// The `demos` view of a demonstrations folder's metadata (`hexgait demos`): how many of
/// A*-Free's plan steps became the policy's actions, and why the rest did not.
pub fn render_demos(m: &hexgait_agents::demos::DemosMeta) -> String {
    let c = &m.expressed;
    let pct = |n: u64, d: u64| format!("{:.1}%", 100.0 * n as f64 / d.max(1) as f64);
    let mut s = format!(
        "A*-Free {g} x {g}{} on {} ({} pairs each, pair seed {}; observation `{}`, foothold `{}`): reached {} of {} pairs; {} of {} plan steps expressed as {} actions ({}), {} of {} plans whole ({}).\n\n| a plan stopped at its first step of | plans |\n|---|---|\n",
        if m.model.astar.action_bounds {
            " held to the action bounds"
        } else {
            ""
        },
        m.family.label(),
        m.pairs,
        m.pair_seed,
        m.model.game.observation.name(),
        m.model.game.foothold.name(),
        m.reached,
        m.pairs * m.family.count,
        c.expressed,
        c.steps,
        m.method,
        pct(c.expressed, c.steps),
        c.whole,
        c.plans,
        pct(c.whole, c.plans),
        g = m.grid,
    );
    for (name, n) in hexgait_agents::demos::reasons(c) {
        s += &format!("| {name} | {n} |\n");
    }
    s
}
