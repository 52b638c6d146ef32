//! A run's statistics as it goes: the learning curve and the window of the last episodes
//! ([`EpisodeStats`]), and the scalar log other tools read ([`ScalarLog`]).

use std::collections::VecDeque;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use hexgait_core::metrics::{EpisodeRecord, Summary};

use crate::checkpoint::{Counters, CurvePoint};
use crate::error::AgentError;
use crate::rollout::EpisodeEnd;
use crate::sac::UpdateStats;

/// Most points a learning curve keeps (a run of more episodes keeps a thinned curve of its older
/// half, [`EpisodeStats::finish`]): 100 000 points, about 20 MB of checkpoint JSON.
pub const MAX_CURVE_POINTS: usize = 100_000;

/// Drops every other point of the older half of `curve` (the first and the newest half kept).
fn decimate_older_half<T>(curve: &mut Vec<T>) {
    let half = curve.len() / 2;
    let mut i = 0;
    curve.retain(|_| {
        let keep = i >= half || i % 2 == 0;
        i += 1;
        keep
    });
}

/// The learning curve and the moving window of the last episodes (section 4.1's ASR over 200).
#[derive(Debug, Clone, Default)]
pub struct EpisodeStats {
    window: usize,
    recent: VecDeque<EpisodeRecord>,
    curve: Vec<CurvePoint>,
}

impl EpisodeStats {
    /// Statistics that go on from a saved curve.
    pub fn from_curve(curve: Vec<CurvePoint>, window: usize) -> Self {
        let recent = curve
            .iter()
            .rev()
            .take(window)
            .rev()
            .map(|p| EpisodeRecord {
                steps: p.steps,
                distance_mm: p.steps as f64 / p.steps_per_mm.max(1e-12),
                total_reward: Some(p.reward_per_step * p.steps as f64),
                success: p.success,
            })
            .collect();
        Self {
            window,
            recent,
            curve,
        }
    }

    /// Records a finished episode; `counters` already count it.
    pub fn finish(
        &mut self,
        counters: &Counters,
        r: EpisodeRecord,
        end: Option<EpisodeEnd>,
        secs: f64,
    ) {
        self.recent.push_back(r);
        while self.recent.len() > self.window {
            self.recent.pop_front();
        }
        self.curve.push(CurvePoint {
            episode: counters.episodes,
            transitions: counters.transitions,
            updates: counters.updates,
            secs,
            steps: r.steps,
            reward_per_step: r.total_reward.unwrap_or(0.0) / r.steps.max(1) as f64,
            steps_per_mm: r.steps as f64 / r.distance_mm.max(1e-9),
            success: r.success,
            remaining_mm: end.map_or(0.0, |e| e.remaining_mm),
            feasible_share: end.map_or(0.0, |e| e.feasible_share),
        });
        self.bound_curve();
    }

    /// Keeps the curve at most [`MAX_CURVE_POINTS`] long: past it, every other point of its older
    /// half is dropped (the newest half, and so the window, stay whole).
    fn bound_curve(&mut self) {
        if self.curve.len() > MAX_CURVE_POINTS {
            decimate_older_half(&mut self.curve);
        }
    }

    /// AER/AES/ASR over the window.
    pub fn summary(&self) -> Summary {
        Summary::of(&self.recent.iter().copied().collect::<Vec<_>>())
    }

    /// The curve, one point per finished episode.
    pub fn curve(&self) -> &[CurvePoint] {
        &self.curve
    }

    /// Mean of `f` over the window's curve points.
    fn tail_mean(&self, f: fn(&CurvePoint) -> f64) -> f64 {
        let tail: Vec<&CurvePoint> = self.curve.iter().rev().take(self.window).collect();
        tail.iter().map(|p| f(p)).sum::<f64>() / tail.len().max(1) as f64
    }

    /// Mean share of feasible steps over the window.
    pub fn feasible_share(&self) -> f64 {
        self.tail_mean(|p| p.feasible_share)
    }

    /// Mean distance left at the end over the window [mm].
    pub fn remaining_mm(&self) -> f64 {
        self.tail_mean(|p| p.remaining_mm)
    }
}

/// Name of the learner's scalar log in a run folder.
pub const SCALARS_FILE: &str = "scalars.jsonl";

/// Updates between two lines of [`SCALARS_FILE`].
pub const SCALARS_EVERY: u64 = 10;

/// One line of [`SCALARS_FILE`]: the learner's state after `updates` updates. Schema in
/// `docs/cli.md`; every number is finite or the line is not written.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ScalarRecord {
    /// Training seconds so far (over all invocations).
    pub secs: f64,
    /// Updates so far.
    pub updates: u64,
    /// Transitions so far.
    pub transitions: u64,
    /// Finished episodes so far.
    pub episodes: u64,
    /// Success rate over the last window of episodes, in `[0, 1]`.
    pub train_asr: f64,
    /// Average episode reward per step over the window (0 before any).
    pub train_aer: f64,
    /// Average steps per millimetre over the window.
    pub train_aes: f64,
    /// The last update's statistics (losses, temperatures, entropies, mean Q).
    #[serde(flatten)]
    pub last: UpdateStats,
}

/// Appends a [`ScalarRecord`] every `every` updates to `DIR/scalars.jsonl`, so other tools can
/// read a run as it goes. Opening for a resumed run drops the lines past the checkpoint's update
/// count (a run killed after its last checkpoint wrote them; the resumed run writes them again),
/// so each update count appears once. Each line is flushed as it is written (a live view reads
/// the file as it grows).
#[derive(Debug)]
pub struct ScalarLog {
    out: std::io::BufWriter<std::fs::File>,
    path: PathBuf,
    every: u64,
    last: u64,
}

impl ScalarLog {
    /// Opens (or creates) the log of the run in `dir`, keeping the lines up to `updates`.
    pub fn open(dir: &Path, updates: u64, every: u64) -> Result<Self, AgentError> {
        let path = dir.join(SCALARS_FILE);
        let err = |e: std::io::Error| AgentError::Checkpoint(format!("{}: {e}", path.display()));
        let kept: String = match std::fs::read_to_string(&path) {
            Ok(text) => text
                .lines()
                .filter(|l| {
                    serde_json::from_str::<ScalarRecord>(l).is_ok_and(|r| r.updates <= updates)
                })
                .map(|l| format!("{l}\n"))
                .collect(),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => String::new(),
            Err(e) => return Err(err(e)),
        };
        // Rewritten whole through a rename, so a crash here leaves the old file.
        crate::durable::replace_file(&path, kept.as_bytes())?;
        let file = std::fs::OpenOptions::new()
            .append(true)
            .open(&path)
            .map_err(err)?;
        Ok(Self {
            out: std::io::BufWriter::new(file),
            path,
            every: every.max(1),
            last: updates,
        })
    }

    /// Writes a line when `every` updates have passed since the last one; `recent` (the window's
    /// summary) is computed only then.
    pub fn record(
        &mut self,
        counters: &Counters,
        recent: impl FnOnce() -> Summary,
        last: &UpdateStats,
    ) -> Result<(), AgentError> {
        if counters.updates < self.last + self.every {
            return Ok(());
        }
        self.last = counters.updates;
        let recent = recent();
        let r = ScalarRecord {
            secs: counters.train_secs,
            updates: counters.updates,
            transitions: counters.transitions,
            episodes: counters.episodes,
            train_asr: recent.asr,
            train_aer: recent.aer.unwrap_or(0.0),
            train_aes: recent.aes,
            last: *last,
        };
        let l = &r.last;
        let finite = [
            r.secs,
            r.train_asr,
            r.train_aer,
            r.train_aes,
            l.critic_loss,
            l.policy_loss,
            l.alpha_discrete,
            l.alpha_continuous,
            l.entropy_discrete,
            l.entropy_continuous,
            l.q_mean,
        ]
        .iter()
        .all(|v| v.is_finite());
        // A non-finite number has no JSON form; the update itself reports it.
        let line = match serde_json::to_string(&r) {
            Ok(line) if finite => line,
            _ => return Ok(()),
        };
        use std::io::Write;
        writeln!(self.out, "{line}")
            .map_err(|e| AgentError::Checkpoint(format!("{}: {e}", self.path.display())))?;
        // Every line reaches the file (one every 10 updates: cheap), so a live view sees it.
        self.flush()
    }

    /// Writes what is buffered to the file.
    pub fn flush(&mut self) -> Result<(), AgentError> {
        use std::io::Write;
        self.out
            .flush()
            .map_err(|e| AgentError::Checkpoint(format!("{}: {e}", self.path.display())))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_curve_past_its_bound_thins_its_older_half_and_keeps_the_newest_whole() {
        let mut c: Vec<u32> = (0..10).collect();
        decimate_older_half(&mut c);
        assert_eq!(c, [0, 2, 4, 5, 6, 7, 8, 9]);
        // Bounded however long it runs, the newest points all there.
        let mut c: Vec<u32> = Vec::new();
        for i in 0..1000 {
            c.push(i);
            if c.len() > 100 {
                decimate_older_half(&mut c);
            }
        }
        assert!(c.len() <= 100);
        assert_eq!(c[c.len() - 40..], (960..1000).collect::<Vec<_>>()[..]);
        assert_eq!(c[0], 0);
    }

    #[test]
    fn episode_stats_keep_the_window_and_go_on_from_a_saved_curve() {
        let mut sut = EpisodeStats::from_curve(Vec::new(), 2);
        let mut c = Counters::default();
        for (i, success) in [false, true, true].into_iter().enumerate() {
            c.episodes += 1;
            let r = EpisodeRecord {
                steps: 10 + i,
                distance_mm: 400.0,
                total_reward: Some(1.0),
                success,
            };
            sut.finish(&c, r, None, i as f64);
        }
        assert_eq!(sut.curve().len(), 3);
        assert_eq!(sut.summary().asr, 1.0, "the window holds the last two");
        let again = EpisodeStats::from_curve(sut.curve().to_vec(), 2);
        assert_eq!(again.summary().asr, 1.0);
        assert_eq!(again.summary().episodes, 2);
    }
}
