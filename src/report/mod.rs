//! `hexgait report`: Tables 1, 2 and 5 and Figures 4b, 5, 7, 8 and 9 from recorded runs, side by
//! side with the paper's numbers.
//!
//! Inputs: run folders written by `hexgait train` (each with `checkpoint.json`, `curve.json`,
//! `eval.json`, and optionally `transfer-*.json` written by `hexgait eval --out`), found up to two
//! levels below each `--runs` folder; and A* results (`hexgait astar --json` output or the
//! `astar.json` of `hexgait run`). Runs are grouped by method, field kind, pile count and
//! variant (the observation mode, and the evaluation's weights when they are one of the averages:
//! `tables::variant`); a group's cell is the mean ± standard deviation (n - 1) over its runs (seeds),
//! with `n` shown. Each variant gets its own Table 1 and Table 5 and its own rows of Table 2.
//!
//! One function a table or figure: the tables in [`tables`], the figures in `plots`; this
//! module finds and reads the runs and puts the parts in their order ([`write_report`]).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};

use hexgait_agents::checkpoint::{CheckpointMeta, CurvePoint, CHECKPOINT_FILE, CURVE_FILE};
use hexgait_agents::Method;

use crate::fields_eval::record::FieldsEval;
use crate::learn::{EvalReport, EVAL_FILE};

mod plots;
pub mod tables;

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

/// Own-field evaluations of runs trained from scratch, by method, field kind, pile count and
/// variant.
pub(crate) type Groups<'a> = BTreeMap<(String, String, usize, String), Vec<&'a EvalReport>>;

/// What the report's parts read: every run; those trained from scratch and their own-field
/// evaluations grouped; the Hybrid-MASAC runs of E3 with 150 piles among them (Table 5's
/// sources and the figures' runs); and the folder the figures go to.
pub(crate) struct Inputs<'a> {
    pub runs: &'a [Run],
    pub scratch: Vec<&'a Run>,
    pub groups: Groups<'a>,
    pub sources: Vec<&'a Run>,
    pub dir: &'a Path,
}

impl<'a> Inputs<'a> {
    fn new(runs: &'a [Run], dir: &'a Path) -> Self {
        let scratch: Vec<&Run> = runs.iter().filter(|r| r.meta.init_from.is_none()).collect();
        let mut groups: Groups<'a> = BTreeMap::new();
        for r in &scratch {
            for e in r.eval.iter().chain(&r.with_candidates) {
                groups
                    .entry((
                        r.meta.method.name().to_string(),
                        r.meta.field.env.clone(),
                        r.meta.field.piles,
                        tables::variant(&r.meta, e),
                    ))
                    .or_default()
                    .push(e);
            }
        }
        let sources: Vec<&Run> = scratch
            .iter()
            .copied()
            .filter(|r| {
                r.meta.method == Method::HybridMasac
                    && r.meta.field.env == "e3"
                    && r.meta.field.piles == 150
            })
            .collect();
        Self {
            runs,
            scratch,
            groups,
            sources,
            dir,
        }
    }
}

/// Writes `out` (Markdown) and its figures next to it.
pub fn write_report(runs: &[Run], astar: &[PathBuf], out: &Path, commands: &str) -> Result<()> {
    let dir = out
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let x = Inputs::new(runs, dir);
    let mut s = tables::intro();
    s += &tables::table1(&x);
    s += &tables::table2(&x, astar)?;
    s += &tables::table5(&x);
    s += "\n\"E3\" in Table 5 is another random E3 field (another seed).\n\n## Figures\n\n";
    s += &plots::fig5(&x)?;
    s += &plots::fig4b_fig8(&x)?;
    s += &plots::fig7(&x)?;
    s += &plots::fig9(&x)?;
    s += &tables::runs(runs);
    s += &tables::commands(commands);
    Ok(hexgait_agents::durable::write_atomic(out, s.as_bytes())?)
}

#[cfg(test)]
mod tests {
    use super::tables::{variant_label, PAPER_VARIANT};
    use super::*;
    use hexgait_agents::rollout::EvalWeights;
    use hexgait_core::game::{FootholdRule, GameParams, ObservationMode};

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
