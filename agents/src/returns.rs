//! n-step returns (`sac.n_step`): one game's one-step transitions folded into transitions whose
//! reward is the discounted sum of the next `n` rewards and whose next observation is `n` steps
//! on, so the critic's target becomes `y = sum_k gamma^k r_{t+k} + gamma^n (1 - done) V-bar(o_{t+n})`
//! (Sutton & Barto 2018, section 7.1).
//!
//! As in Rainbow (Hessel et al. 2018) and D4PG (Barth-Maron et al. 2018), the sum is taken over the
//! behaviour policy's rewards without an off-policy correction, and (as there) the intermediate
//! steps' entropy bonuses are not added: only the bootstrap state's soft value carries one.
//! `n = 1` is Algorithm 1's one-step target, the default, and gives back every transition as it
//! came.
//!
//! How an episode's end is handled:
//! - **At the target** (terminal): every transition still in the window is given with the rewards
//!   up to the end and `terminal`, so nothing bootstraps past the goal. Exact.
//! - **Cut by the step budget** (not terminal): the last `n - 1` transitions have fewer than `n`
//!   steps after them, and the batch format has no per-transition discount, so they are dropped
//!   (our choice: a bootstrap with `gamma^n` over fewer steps would be biased). With 100-step
//!   episodes and `n = 3` that is 2 of 100 transitions of a cut episode.

use std::collections::VecDeque;

use crate::buffer::Experience;
use crate::error::AgentError;

/// The largest `sac.n_step` accepted.
pub const MAX_N_STEP: usize = 32;

/// One game's window of the last `n` one-step transitions.
#[derive(Debug, Clone)]
pub struct NStepReturns {
    n: usize,
    gamma: f32,
    window: VecDeque<Experience>,
}

impl NStepReturns {
    /// A window of `n` steps with discount `gamma`.
    pub fn new(n: usize, gamma: f64) -> Result<Self, AgentError> {
        if !(1..=MAX_N_STEP).contains(&n) {
            return Err(AgentError::config(
                "sac.n_step",
                format!("must be in 1..={MAX_N_STEP}, got {n}"),
            ));
        }
        if !(0.0..=1.0).contains(&gamma) {
            return Err(AgentError::config("sac.gamma", "must be in [0, 1]"));
        }
        Ok(Self {
            n,
            gamma: gamma as f32,
            window: VecDeque::with_capacity(n),
        })
    }

    /// Takes the game's next one-step transition; `ended` says its episode ended with it. Appends
    /// to `out` the n-step transitions now complete (none, one, or, at the target, the rest of
    /// the window).
    pub fn push(&mut self, e: Experience, ended: bool, out: &mut Vec<Experience>) {
        let terminal = e.terminal;
        self.window.push_back(e);
        if terminal {
            while let Some(first) = self.window.pop_front() {
                out.push(self.fold(first));
            }
        } else if self.window.len() == self.n {
            if let Some(first) = self.window.pop_front() {
                out.push(self.fold(first));
            }
        }
        if ended {
            self.window.clear();
        }
    }

    /// `first`, just taken from the window, folded with the transitions still in it: its
    /// observation and actions, the discounted sum of the rewards, the last's next observation
    /// and end. `first` is moved, so with nothing left in the window (always, for `n = 1`)
    /// nothing is copied.
    fn fold(&self, first: Experience) -> Experience {
        let mut reward = first.reward;
        let mut discount = self.gamma;
        for e in &self.window {
            for (r, x) in reward.iter_mut().zip(&e.reward) {
                *r += discount * x;
            }
            discount *= self.gamma;
        }
        let (next_obs, terminal) = match self.window.back() {
            Some(last) => (last.next_obs.clone(), last.terminal),
            None => (first.next_obs, first.terminal),
        };
        Experience {
            obs: first.obs,
            option: first.option,
            action: first.action,
            reward,
            next_obs,
            terminal,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Step `t` of an episode: observation `t`, next observation `t + 1`, rewards `t` and `-t`.
    fn step(t: usize, terminal: bool) -> Experience {
        let x = t as f32;
        Experience {
            obs: vec![x; 2],
            option: vec![t as i64, 0],
            action: vec![x; 2],
            reward: vec![x, -x],
            next_obs: vec![x + 1.0; 2],
            terminal,
        }
    }

    fn play(sut: &mut NStepReturns, steps: usize, end_terminal: bool) -> Vec<Experience> {
        let mut out = Vec::new();
        for t in 0..steps {
            let last = t + 1 == steps;
            sut.push(step(t, last && end_terminal), last, &mut out);
        }
        out
    }

    #[test]
    fn one_step_returns_give_back_every_transition_unchanged() {
        let mut sut = NStepReturns::new(1, 0.95).unwrap();
        let out = play(&mut sut, 5, false);
        let want: Vec<Experience> = (0..5).map(|t| step(t, false)).collect();
        assert_eq!(out, want);
    }

    #[test]
    fn three_step_return_sums_discounted_rewards_and_looks_three_steps_on() {
        let mut sut = NStepReturns::new(3, 0.5).unwrap();
        let mut out = Vec::new();
        for t in 0..3 {
            sut.push(step(t, false), false, &mut out);
        }
        assert_eq!(out.len(), 1, "complete only after the third step");
        let e = &out[0];
        assert_eq!(e.obs, vec![0.0; 2]);
        assert_eq!(e.option, vec![0, 0]);
        // 0 + 0.5 * 1 + 0.25 * 2
        assert_eq!(e.reward, vec![1.0, -1.0]);
        assert_eq!(e.next_obs, vec![3.0; 2], "o_{{t+3}}");
        assert!(!e.terminal);
    }

    #[test]
    fn reaching_the_target_flushes_the_window_as_terminal_transitions() {
        let mut sut = NStepReturns::new(3, 0.5).unwrap();
        let out = play(&mut sut, 4, true);
        // Steps 0 and 1 complete with three steps; 2 and 3 end at the target with two and one.
        assert_eq!(out.len(), 4);
        assert_eq!(
            out.iter().map(|e| e.obs[0]).collect::<Vec<_>>(),
            vec![0.0, 1.0, 2.0, 3.0]
        );
        assert_eq!(
            out.iter().map(|e| e.terminal).collect::<Vec<_>>(),
            vec![false, true, true, true]
        );
        assert_eq!(out[2].reward[0], 2.0 + 0.5 * 3.0);
        assert_eq!(out[3].reward[0], 3.0);
        assert!(out[1..].iter().all(|e| e.next_obs == vec![4.0; 2]));
    }

    #[test]
    fn a_cut_episode_drops_its_short_tail_and_the_next_episode_starts_clean() {
        let mut sut = NStepReturns::new(3, 0.5).unwrap();
        let first = play(&mut sut, 5, false);
        assert_eq!(
            first.len(),
            3,
            "5 steps give 3 full windows; 2 short ones are dropped"
        );
        let second = play(&mut sut, 2, false);
        assert!(second.is_empty(), "nothing of the first episode leaks in");
        let third = play(&mut sut, 3, false);
        assert_eq!(third.len(), 1);
        assert_eq!(third[0].obs, vec![0.0; 2]);
    }

    #[test]
    fn n_step_outside_its_range_is_refused() {
        assert!(NStepReturns::new(0, 0.95).is_err());
        assert!(NStepReturns::new(MAX_N_STEP + 1, 0.95).is_err());
        assert!(NStepReturns::new(2, 1.5).is_err());
    }
}
