//! Figures in the docs come from committed JSON: generated blocks in Markdown files.
//!
//! A block names the JSON it shows and how:
//!
//! ```text
//! <!-- figures: docs/results/general/eval-fields.json view=summary -->
//! ...Markdown made from that file...
//! <!-- /figures -->
//! ```
//!
//! Paths are relative to the repository root. `hexgait report --docs FILE...` rewrites every
//! block from its JSON ([`update`]); [`check`] says which blocks differ from what their JSON
//! gives, so a test fails when a number in the README's Status or a results table no longer
//! matches the artifact it cites. Views of a [`FieldsEval`] (`hexgait eval --fields`):
//! - `summary`: each planner's ASR (mean ± standard deviation over the fields, the worst field)
//!   and AES, and the learned policy where A*-Free solves at least 95%;
//! - `fields`: one row a field;
//! - `costs`: each planner's plan time and TFM solves over every pair;
//! - `search-targets`: issue 42's targets for the policy alone and `search`;
//! - `sweep`: the block names a folder of them, one setting each, a row a file ([`render_sweep`]);
//! - `demos`: the block names the `demos.json` of `hexgait demos` ([`render_demos`]);
//! - `table1`: the block names a folder of them, one per environment of one policy, shown as
//!   Table 1 on held-out fields ([`render_table1`]).

use std::path::Path;

use anyhow::{bail, Context, Result};

pub mod views;

use crate::fields_eval::record::FieldsEval;
use views::{render_demos, render_fields_eval, render_sweep, render_table1};

const OPEN: &str = "<!-- figures:";
const CLOSE: &str = "<!-- /figures -->";

/// One generated block of a Markdown file.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Block {
    /// The JSON file, relative to the repository root.
    pub source: String,
    /// The view.
    pub view: String,
    /// Byte range of the block's body (between its two comment lines).
    pub body: std::ops::Range<usize>,
}

/// The byte ranges of `text` inside fenced code blocks (between two lines opening with three
/// backticks): a figures comment there is an example, not a block.
fn fenced(text: &str) -> Vec<std::ops::Range<usize>> {
    let mut out = Vec::new();
    let (mut at, mut open) = (0, None);
    for line in text.split_inclusive('\n') {
        if line.trim_start().starts_with("```") {
            match open.take() {
                Some(from) => out.push(from..at),
                None => open = Some(at + line.len()),
            }
        }
        at += line.len();
    }
    if let Some(from) = open {
        out.push(from..text.len());
    }
    out
}

/// The blocks of `text`, in order (none inside fenced code). An opening comment without its
/// close, or a malformed one, is an error naming its line.
pub fn blocks(text: &str) -> Result<Vec<Block>> {
    let mut out = Vec::new();
    let mut at = 0;
    let code = fenced(text);
    while let Some(i) = text[at..].find(OPEN) {
        let start = at + i;
        if code.iter().any(|r| r.contains(&start)) {
            at = start + OPEN.len();
            continue;
        }
        let line = text[..start].lines().count() + 1;
        let end_of_open = text[start..]
            .find("-->")
            .map(|j| start + j + 3)
            .with_context(|| format!("line {line}: an unclosed figures comment"))?;
        let words: Vec<&str> = text[start + OPEN.len()..end_of_open - 3]
            .split_whitespace()
            .collect();
        let (source, view) = match words.as_slice() {
            [source] => (*source, "summary"),
            [source, view] => match view.strip_prefix("view=") {
                Some(v) => (*source, v),
                None => bail!("line {line}: expected `view=NAME`, got {view:?}"),
            },
            _ => bail!("line {line}: a figures comment names one JSON file and an optional view"),
        };
        let body_start = end_of_open + text[end_of_open..].find('\n').map_or(0, |j| j + 1);
        let close = text[body_start..]
            .find(CLOSE)
            .map(|j| body_start + j)
            .with_context(|| format!("line {line}: the figures block has no {CLOSE}"))?;
        out.push(Block {
            source: source.to_string(),
            view: view.to_string(),
            body: body_start..close,
        });
        at = close + CLOSE.len();
    }
    Ok(out)
}

/// The body a block gives from its JSON under `root` (for `view=table1` and `view=sweep`, a
/// folder of them).
pub fn render(root: &Path, b: &Block) -> Result<String> {
    let path = root.join(&b.source);
    if b.view == "table1" {
        return render_table1(&path).with_context(|| format!("rendering {}", b.source));
    }
    if b.view == "sweep" {
        return render_sweep(&path).with_context(|| format!("rendering {}", b.source));
    }
    if b.view == "demos" {
        let m: hexgait_agents::demos::DemosMeta = crate::report::read_json(&path)?;
        return Ok(render_demos(&m));
    }
    let e: FieldsEval = crate::report::read_json(&path)?;
    render_fields_eval(&e, &b.view).with_context(|| format!("rendering {}", b.source))
}

/// `text` with every block's body made anew from its JSON under `root`.
pub fn regenerate(root: &Path, text: &str) -> Result<String> {
    let mut out = String::with_capacity(text.len());
    let mut at = 0;
    for b in blocks(text)? {
        out.push_str(&text[at..b.body.start]);
        out.push_str(&render(root, &b)?);
        at = b.body.end;
    }
    out.push_str(&text[at..]);
    Ok(out)
}

/// The blocks of `file` whose body differs from what their JSON gives, as `FILE: SOURCE (view)`;
/// empty when every figure matches.
pub fn check(root: &Path, file: &Path) -> Result<Vec<String>> {
    let text =
        std::fs::read_to_string(file).with_context(|| format!("reading {}", file.display()))?;
    let mut stale = Vec::new();
    for b in blocks(&text)? {
        if text[b.body.clone()] != render(root, &b)? {
            stale.push(format!(
                "{}: {} (view {})",
                file.display(),
                b.source,
                b.view
            ));
        }
    }
    Ok(stale)
}

/// Rewrites every block of `file` from its JSON under `root`; returns how many blocks it holds.
pub fn update(root: &Path, file: &Path) -> Result<usize> {
    let text =
        std::fs::read_to_string(file).with_context(|| format!("reading {}", file.display()))?;
    let n = blocks(&text)?.len();
    let new = regenerate(root, &text)?;
    if new != text {
        hexgait_agents::durable::write_atomic(file, new.as_bytes())?;
    }
    Ok(n)
}

#[cfg(test)]
mod tests {
    use super::views::*;
    use super::*;

    #[test]
    fn blocks_are_found_with_their_source_view_and_body() {
        let text = "a\n<!-- figures: x.json view=fields -->\nold\n<!-- /figures -->\nb\n<!-- figures: y.json -->\n<!-- /figures -->\n";
        let bs = blocks(text).unwrap();
        assert_eq!(bs.len(), 2);
        assert_eq!(
            (bs[0].source.as_str(), bs[0].view.as_str()),
            ("x.json", "fields")
        );
        assert_eq!(&text[bs[0].body.clone()], "old\n");
        assert_eq!(
            (bs[1].source.as_str(), bs[1].view.as_str()),
            ("y.json", "summary")
        );
        assert_eq!(&text[bs[1].body.clone()], "");
        assert!(blocks("<!-- figures: x.json -->\nno end\n").is_err());
        // An example in fenced code is not a block.
        let fence = "```text\n<!-- figures: x.json -->\n<!-- /figures -->\n```\n<!-- figures: y.json -->\n<!-- /figures -->\n";
        let bs = blocks(fence).unwrap();
        assert_eq!(bs.len(), 1);
        assert_eq!(bs[0].source, "y.json");
        assert!(blocks("<!-- figures: x.json fields -->\n<!-- /figures -->").is_err());
    }

    fn sample() -> FieldsEval {
        use crate::fields_eval::record::{summarise, FieldResult, FIELDS_EVAL_VERSION};
        use hexgait_core::metrics::Summary;
        let s = |asr: f64| Summary {
            aer: None,
            aes: 0.05,
            asr,
            episodes: 10,
        };
        let fields = (0..3)
            .map(|i| FieldResult {
                index: i,
                env: "e3".into(),
                seed: 30_001 + i as u64,
                learned: Summary {
                    aer: Some(1.0),
                    ..s(0.8 + 0.1 * i as f64)
                },
                astar_free: Some(s(0.9 + 0.05 * i as f64)),
                astar_tripod: Some(s(0.5)),
                auto: None,
                refusals: None,
                search: None,
                search_stops: None,
                astar_free_fine: None,
                costs: Vec::new(),
            })
            .collect();
        let blank = FieldsEval {
            version: FIELDS_EVAL_VERSION,
            provenance: None,
            search_params: None,
            search: None,
            astar_fine_grid: None,
            astar_free_fine: None,
            costs: Vec::new(),
            method: "hybrid-masac".into(),
            checkpoint: "run".into(),
            trained_on: "e3/150 seeds 1-1000".into(),
            observation: "local".into(),
            foothold: "reachable".into(),
            trained_episodes: 1,
            trained_updates: 2,
            trained_secs: 60.0,
            family: hexgait_core::terrain::FieldFamily::of_kind(
                hexgait_core::terrain::EnvKind::E3,
                150,
                30_001,
                3,
            ),
            pairs: 10,
            pair_seed: 21,
            policy: hexgait_agents::rollout::EvalPolicy::Stochastic,
            weights: hexgait_agents::rollout::EvalWeights::SlowAveraged,
            candidates: 1,
            held_out: true,
            refusals: None,
            fields: Vec::new(),
            learned: crate::fields_eval::record::PlannerSpread {
                asr: crate::fields_eval::record::Spread::of(&[0.0]).unwrap(),
                aes: crate::fields_eval::record::Spread::of(&[0.0]).unwrap(),
                aer: None,
            },
            astar_free: None,
            astar_tripod: None,
            auto: None,
            where_astar_free_95: None,
            seconds: 0.0,
        };
        summarise(blank, fields, 1.0)
    }

    #[test]
    fn a_number_changed_by_hand_is_caught_and_regenerating_restores_it() {
        let dir = std::env::temp_dir().join(format!("hexgait-figures-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(
            dir.join("e.json"),
            serde_json::to_string(&sample()).unwrap(),
        )
        .unwrap();
        let doc = dir.join("doc.md");
        std::fs::write(
            &doc,
            "# x\n<!-- figures: e.json -->\n<!-- /figures -->\nafter\n<!-- figures: e.json view=fields -->\n<!-- /figures -->\n",
        )
        .unwrap();
        assert_eq!(
            check(&dir, &doc).unwrap().len(),
            2,
            "empty blocks are stale"
        );
        assert_eq!(update(&dir, &doc).unwrap(), 2);
        assert!(check(&dir, &doc).unwrap().is_empty());
        let text = std::fs::read_to_string(&doc).unwrap();
        // The learned mean over the three fields, 80/90/100%: 90.0% ± 10.0%.
        assert!(
            text.contains("| hybrid-masac | 90.0% ± 10.0% | 80.0% |"),
            "{text}"
        );
        assert!(
            text.contains("On the 2 of 3 fields where A*-Free solves at least 95%"),
            "{text}"
        );
        assert!(
            text.contains("| e3 2 | 30003 | 100.0% | 0.050 | 100.0% | 50.0% | - |"),
            "{text}"
        );
        std::fs::write(&doc, text.replace("90.0% ± 10.0%", "91.0% ± 10.0%")).unwrap();
        let stale = check(&dir, &doc).unwrap();
        assert_eq!(stale.len(), 1, "{stale:?}");
        assert!(stale[0].contains("e.json (view summary)"), "{stale:?}");
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn the_table1_view_pools_each_environments_fields_beside_a_star_free_and_marks_trained_layouts()
    {
        let dir = std::env::temp_dir().join(format!("hexgait-table1-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        // E3/150: learned 80/90/100% (mean 90.0%, sd 10.0%), A*-Free 90/95/100% (95.0%);
        // E1/300: the same numbers on fields of a layout the policy trained on.
        let e3 = sample();
        let mut e1 = sample();
        e1.family = hexgait_core::terrain::FieldFamily::of_kind(
            hexgait_core::terrain::EnvKind::E1,
            300,
            1,
            3,
        );
        e1.held_out = false;
        for (name, e) in [("e3-150.json", &e3), ("e1-300.json", &e1)] {
            std::fs::write(dir.join(name), serde_json::to_string(e).unwrap()).unwrap();
        }
        let t = render_table1(&dir).unwrap();
        assert!(
            t.contains("| 150 | ASR | — | — | 83% ± 9% | — | — | 92% ± 5% | 90.0% ± 10.0% (3 fields) | 95.0% | 96% ± 2% |"),
            "{t}"
        );
        assert!(
            t.contains("| 300 | ASR | 90.0% ± 10.0% (3 fields) † | 95.0% |"),
            "{t}"
        );
        assert!(t.contains("| 150 | AER | — | — | 0.504 ± 0.358 |"), "{t}");
        assert!(t.contains("† Some of these fields share a layout"), "{t}");
        // 90% is below the paper's 98% (E1/300) and 96% (E3/150), and below A*-Free's 95%.
        assert!(
            t.contains("at or above the paper's in 0 of 2 environments, at or above A*-Free's on the same pairs in 0 of 2"),
            "{t}"
        );
        // Evaluations of two policies in one folder are refused.
        e1.checkpoint = "another".into();
        std::fs::write(dir.join("e1-300.json"), serde_json::to_string(&e1).unwrap()).unwrap();
        let err = render_table1(&dir).unwrap_err().to_string();
        assert!(err.contains("more than one policy"), "{err}");
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn the_search_targets_view_judges_search_against_the_fine_grid_on_time_solves_and_asr() {
        use crate::fields_eval::record::PairCosts;
        use hexgait_core::metrics::Summary;
        let mut e = sample();
        // Learned 80/90/100% (AES 0.05), A*-Free 20 x 20 90/95/100% (0.05) from the sample;
        // search 99% on every field (AES 0.02), the fine grid 98% (0.05).
        let s = |asr: f64, aes: f64| Summary {
            aer: None,
            aes,
            asr,
            episodes: 10,
        };
        for f in &mut e.fields {
            f.search = Some(s(0.99, 0.02));
            f.astar_free_fine = Some(s(0.98, 0.05));
        }
        e.astar_fine_grid = Some(80);
        let timed = |planner: &str, ms: f64, solves: u64| PairCosts {
            planner: planner.into(),
            ms: vec![ms; 4],
            solves: vec![solves; 4],
            batch: None,
        };
        e.fields[0].costs = vec![
            timed("search", 10.0, 100),
            timed("astar-free-fine", 30.0, 3000),
        ];
        let again = crate::fields_eval::record::summarise(e.clone(), e.fields.clone(), 1.0);
        let t = render_fields_eval(&again, "search-targets").unwrap();
        assert!(
            t.contains("mean ASR at least A*-Free 20 x 20's | 90.0% against 95.0% | **missed**"),
            "{t}"
        );
        assert!(t.contains("| 99.0% against 98.0% | **reached**"), "{t}");
        assert!(t.contains("| 10.0 ms against 30.0 ms | **reached**"), "{t}");
        assert!(t.contains("| 100 against 3000 | **reached**"), "{t}");
        // Sparser fields: the +10 points target alone.
        let mut sparse = again.clone();
        sparse.family.piles = 100;
        let t = render_fields_eval(&sparse, "search-targets").unwrap();
        assert!(
            t.contains("99.0% against 98.0% (+1.0 points) | **missed**"),
            "{t}"
        );
        // Without search the view says what it needs.
        assert!(render_fields_eval(&sample(), "search-targets").is_err());
    }

    #[test]
    fn auto_counts_only_the_fields_where_it_matches_both_the_policy_and_a_star_free() {
        use hexgait_core::metrics::Summary;
        let mut e = sample();
        // Learned 80/90/100%, A*-Free 90/95/100%: auto 90% ties the best, 94% falls short of
        // A*-Free's 95%, 100% ties both.
        for (f, a) in e.fields.iter_mut().zip([0.9, 0.94, 1.0]) {
            f.auto = Some(Summary {
                asr: a,
                ..f.learned
            });
        }
        assert_eq!(auto_at_least_both(&e), (2, 3));
        e.fields[2].auto = None;
        assert_eq!(auto_at_least_both(&e), (1, 2));
    }

    #[test]
    fn the_targets_view_says_reached_or_missed_from_the_figures() {
        // Learned 90% mean against A*-Free's 95%: missed; on the two fields where A*-Free
        // reaches 95% the policy has 95%: short of 96%, missed.
        let e = sample();
        let t = render_fields_eval(&e, "targets").unwrap();
        assert!(
            t.contains("| mean ASR over the fields at least A*-Free's | 90.0% against 95.0% | **missed** |"),
            "{t}"
        );
        assert!(
            t.contains("| at least 96.0% mean over the 2 fields where A*-Free solves 95% | 95.0% | **missed** |"),
            "{t}"
        );
        let mut better = sample();
        better.learned.asr.mean = 0.95;
        let t = render_fields_eval(&better, "targets").unwrap();
        assert!(t.contains("95.0% against 95.0% | **reached** |"), "{t}");
    }
}
