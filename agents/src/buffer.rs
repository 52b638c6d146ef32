//! The replay buffer `D` of Algorithm 1: a ring of fixed capacity over plain `f32` arrays.
//!
//! It knows nothing of the networks: [`Experience`] is plain data (what an actor process would
//! send to the learner) and [`ReplayBuffer::sample`] makes a [`Batch`] of tensors for
//! [`crate::sac::Learner::update`].

use rand::Rng;
use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Tensor};

use crate::error::AgentError;
use hexgait_core::transition::Row;

/// A minibatch, `N` agents by `B` transitions.
#[derive(Debug)]
pub struct Batch {
    /// `[N, B, obs]`.
    pub obs: Tensor,
    /// `[N, B]` int64, the option each agent took.
    pub option: Tensor,
    /// `[N, B, C]` squashed continuous actions of every option.
    pub action: Tensor,
    /// `[N, B]` `r_i`.
    pub reward: Tensor,
    /// `[N, B, obs]`.
    pub next_obs: Tensor,
    /// `[B]` 1 where the episode ended at the target (no bootstrap), else 0.
    pub terminal: Tensor,
}

/// One transition of all agents, agent-major (`obs[i * obs_dim + ..]` is agent `i`'s).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Experience {
    /// `o_t`, `N * obs`.
    pub obs: Vec<f32>,
    /// Option taken by each agent, `N`.
    pub option: Vec<i64>,
    /// Squashed continuous actions of every option, `N * C`.
    pub action: Vec<f32>,
    /// `r_i`, `N`.
    pub reward: Vec<f32>,
    /// `o_{t+1}`, `N * obs`.
    pub next_obs: Vec<f32>,
    /// The episode ended at the target (a step-budget cut is not terminal).
    pub terminal: bool,
}

impl Experience {
    /// A random experience of `shape` inside every bound a run sets: observations and actions
    /// in [-1, 1], options below the shape's count, rewards in [-1, 0], not terminal. For
    /// benches and tests that need valid transitions of a method's size.
    pub fn random(shape: ExperienceShape, rng: &mut impl Rng) -> Self {
        let (a, o, c) = (shape.agents, shape.obs, shape.action);
        let options = shape.options.max(1) as i64;
        Self {
            obs: (0..a * o).map(|_| rng.random_range(-1.0..1.0)).collect(),
            option: (0..a).map(|_| rng.random_range(0..options)).collect(),
            action: (0..a * c).map(|_| rng.random_range(-1.0..1.0)).collect(),
            reward: (0..a).map(|_| rng.random_range(-1.0..0.0)).collect(),
            next_obs: (0..a * o).map(|_| rng.random_range(-1.0..1.0)).collect(),
            terminal: false,
        }
    }

    /// The experience as a borrowed row.
    pub fn row(&self) -> Row<'_> {
        Row {
            obs: &self.obs,
            option: &self.option,
            action: &self.action,
            reward: &self.reward,
            next_obs: &self.next_obs,
            terminal: self.terminal,
        }
    }
}

/// How large an experience's values may be in a run: the game's bounds
/// ([`hexgait_core::game::GameParams::value_bounds`]) on its field, the reward summed over
/// `n_step` steps (an n-step return, `gamma` at most 1). What the actor checks its batches
/// against before they enter its spool, and the learner every batch it is sent.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ExperienceBounds {
    /// Largest observation magnitude.
    pub obs: f32,
    /// Largest reward magnitude of one experience.
    pub reward: f32,
    /// Most steps of an episode.
    pub max_steps: u32,
    /// The target radius [mm]: an episode that succeeded ends within it of its target.
    pub target_radius_mm: f32,
}

impl ExperienceBounds {
    /// The bounds of a run of `game` on `terrain` (with a family, any of its fields: they share
    /// the terrain parameters) with `n_step` returns. The field's extent is twice the largest
    /// coordinate of a pile or its nominal size, whichever is larger.
    pub fn of(
        game: &hexgait_core::game::GameParams,
        terrain: &hexgait_core::terrain::Terrain,
        n_step: usize,
    ) -> Self {
        let far = terrain
            .piles()
            .iter()
            .map(|p| p.top.coords.amax())
            .fold(terrain.size(), f64::max);
        let b = game.value_bounds(2.0 * far);
        Self {
            obs: b.observation as f32,
            reward: (b.reward * n_step.max(1) as f64) as f32,
            max_steps: b.max_steps,
            target_radius_mm: (1000.0 * game.target_radius) as f32,
        }
    }
}

/// Sizes of one [`Experience`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct ExperienceShape {
    /// Agents `N`.
    pub agents: usize,
    /// Observation length per agent.
    pub obs: usize,
    /// Continuous action length per agent `C`.
    pub action: usize,
    /// Options per agent `K`.
    pub options: usize,
}

impl ExperienceShape {
    /// The shape of `method`'s transitions under the game's observation mode.
    pub fn of(method: crate::Method, game: &hexgait_core::game::GameParams) -> Self {
        Self {
            agents: method.agents(),
            obs: method.obs_dim(game),
            action: method.action_dim(),
            options: method.option_dims().len(),
        }
    }

    /// Checks an experience against the shape: lengths, finiteness, option range.
    pub fn check(&self, e: &Experience) -> Result<(), AgentError> {
        self.check_row(&e.row())
    }

    /// [`ExperienceShape::check`] of a borrowed row.
    pub fn check_row(&self, e: &Row<'_>) -> Result<(), AgentError> {
        let n = self.agents;
        let bad = |what: &str, got: usize, want: usize| {
            Err(AgentError::Batch(format!(
                "{what} has {got} values, expected {want}"
            )))
        };
        if e.obs.len() != n * self.obs {
            return bad("obs", e.obs.len(), n * self.obs);
        }
        if e.next_obs.len() != n * self.obs {
            return bad("next_obs", e.next_obs.len(), n * self.obs);
        }
        if e.action.len() != n * self.action {
            return bad("action", e.action.len(), n * self.action);
        }
        if e.option.len() != n {
            return bad("option", e.option.len(), n);
        }
        if e.reward.len() != n {
            return bad("reward", e.reward.len(), n);
        }
        let finite = |v: &[f32]| v.iter().all(|x| x.is_finite());
        if !finite(e.obs) || !finite(e.next_obs) || !finite(e.action) || !finite(e.reward) {
            return Err(AgentError::Batch("experience holds NaN or infinity".into()));
        }
        if e.option
            .iter()
            .any(|&o| o < 0 || o as usize >= self.options)
        {
            return Err(AgentError::Batch(format!(
                "option outside 0..{}",
                self.options
            )));
        }
        Ok(())
    }
}

/// A ring buffer of experiences.
#[derive(Debug, Clone)]
pub struct ReplayBuffer {
    shape: ExperienceShape,
    capacity: usize,
    len: usize,
    next: usize,
    obs: Vec<f32>,
    next_obs: Vec<f32>,
    action: Vec<f32>,
    option: Vec<i64>,
    reward: Vec<f32>,
    terminal: Vec<f32>,
}

impl ReplayBuffer {
    /// An empty buffer; memory grows with use up to `capacity` experiences. The storage is
    /// reserved at once where the system grants it (address space only: pages are touched, and
    /// resident, as experiences arrive), so filling it never copies it to grow; where it does
    /// not, the vectors grow as they fill.
    pub fn new(shape: ExperienceShape, capacity: usize) -> Result<Self, AgentError> {
        if capacity == 0 {
            return Err(AgentError::config("train.buffer_size", "must be positive"));
        }
        fn reserved<T>(n: usize) -> Vec<T> {
            let mut v = Vec::new();
            let _ = v.try_reserve_exact(n);
            v
        }
        let (n, o, a) = (shape.agents, shape.obs, shape.action);
        Ok(Self {
            shape,
            capacity,
            len: 0,
            next: 0,
            obs: reserved(capacity.saturating_mul(n * o)),
            next_obs: reserved(capacity.saturating_mul(n * o)),
            action: reserved(capacity.saturating_mul(n * a)),
            option: reserved(capacity.saturating_mul(n)),
            reward: reserved(capacity.saturating_mul(n)),
            terminal: reserved(capacity),
        })
    }

    /// Experiences held.
    pub fn len(&self) -> usize {
        self.len
    }

    /// Whether empty.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// The capacity.
    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// The shape of an experience.
    pub fn shape(&self) -> ExperienceShape {
        self.shape
    }

    /// Adds one experience, dropping the oldest when full. A malformed one is refused and the
    /// buffer is left as it was.
    pub fn push(&mut self, e: &Experience) -> Result<(), AgentError> {
        self.push_row(&e.row())
    }

    /// [`ReplayBuffer::push`] of a borrowed row (no allocation per transition).
    pub fn push_row(&mut self, e: &Row<'_>) -> Result<(), AgentError> {
        self.shape.check_row(e)?;
        let s = self.shape;
        let (o, a, n) = (s.agents * s.obs, s.agents * s.action, s.agents);
        if self.len < self.capacity {
            self.obs.extend_from_slice(e.obs);
            self.next_obs.extend_from_slice(e.next_obs);
            self.action.extend_from_slice(e.action);
            self.option.extend_from_slice(e.option);
            self.reward.extend_from_slice(e.reward);
            self.terminal.push(f32::from(u8::from(e.terminal)));
            self.len += 1;
        } else {
            let i = self.next;
            self.obs[i * o..(i + 1) * o].copy_from_slice(e.obs);
            self.next_obs[i * o..(i + 1) * o].copy_from_slice(e.next_obs);
            self.action[i * a..(i + 1) * a].copy_from_slice(e.action);
            self.option[i * n..(i + 1) * n].copy_from_slice(e.option);
            self.reward[i * n..(i + 1) * n].copy_from_slice(e.reward);
            self.terminal[i] = f32::from(u8::from(e.terminal));
        }
        self.next = (self.next + 1) % self.capacity;
        Ok(())
    }

    /// Memory of the storage at full capacity [bytes] (it grows to this as it fills).
    pub fn memory_bytes(&self) -> u64 {
        let s = self.shape;
        let f32s = 2 * s.agents * s.obs + s.agents * s.action + s.agents + 1;
        (self.capacity * (4 * f32s + 8 * s.agents)) as u64
    }

    /// The experience at `i` (0 is the oldest held).
    pub fn get(&self, i: usize) -> Option<Experience> {
        if i >= self.len {
            return None;
        }
        let j = if self.len < self.capacity {
            i
        } else {
            (self.next + i) % self.capacity
        };
        let s = self.shape;
        let (o, a, n) = (s.agents * s.obs, s.agents * s.action, s.agents);
        Some(Experience {
            obs: self.obs[j * o..(j + 1) * o].to_vec(),
            option: self.option[j * n..(j + 1) * n].to_vec(),
            action: self.action[j * a..(j + 1) * a].to_vec(),
            reward: self.reward[j * n..(j + 1) * n].to_vec(),
            next_obs: self.next_obs[j * o..(j + 1) * o].to_vec(),
            terminal: self.terminal[j] > 0.5,
        })
    }

    /// `size` experiences drawn uniformly with replacement, as tensors `[N, B, ...]`.
    pub fn sample(
        &self,
        rng: &mut impl Rng,
        size: usize,
        device: Device,
    ) -> Result<Batch, AgentError> {
        if self.len == 0 {
            return Err(AgentError::Batch("the replay buffer is empty".into()));
        }
        let idx: Vec<usize> = (0..size).map(|_| rng.random_range(0..self.len)).collect();
        Ok(self.gather(&idx, device))
    }

    /// `size` experiences, `share` of them (rounded, at least one and at most `size - 1` when
    /// `0 < share < 1`) drawn uniformly from `prior` and the rest from `self`, each part with
    /// replacement, `prior`'s rows last: the symmetric sampling of RLPD (Ball et al. 2023, half
    /// of each batch from prior data). The two buffers must share a shape.
    pub fn sample_mixed(
        &self,
        prior: &ReplayBuffer,
        share: f64,
        rng: &mut impl Rng,
        size: usize,
        device: Device,
    ) -> Result<Batch, AgentError> {
        if prior.shape != self.shape {
            return Err(AgentError::Batch(format!(
                "the prior data have shape {:?}, the replay buffer {:?}",
                prior.shape, self.shape
            )));
        }
        let k = if share <= 0.0 || size < 2 {
            0
        } else if share >= 1.0 {
            size
        } else {
            ((share * size as f64).round() as usize).clamp(1, size - 1)
        };
        if k == 0 {
            return self.sample(rng, size, device);
        }
        if k == size {
            return prior.sample(rng, size, device);
        }
        let ours = self.sample(rng, size - k, device)?;
        let theirs = prior.sample(rng, k, device)?;
        let cat = |a: &Tensor, b: &Tensor, dim: i64| Tensor::cat(&[a, b], dim);
        Ok(Batch {
            obs: cat(&ours.obs, &theirs.obs, 1),
            option: cat(&ours.option, &theirs.option, 1),
            action: cat(&ours.action, &theirs.action, 1),
            reward: cat(&ours.reward, &theirs.reward, 1),
            next_obs: cat(&ours.next_obs, &theirs.next_obs, 1),
            terminal: cat(&ours.terminal, &theirs.terminal, 0),
        })
    }

    fn gather(&self, idx: &[usize], device: Device) -> Batch {
        let s = self.shape;
        let (n, b) = (s.agents as i64, idx.len() as i64);
        let rows = |src: &[f32], width: usize| -> Vec<f32> {
            let mut out = Vec::with_capacity(idx.len() * width);
            for &i in idx {
                out.extend_from_slice(&src[i * width..(i + 1) * width]);
            }
            out
        };
        // [B, N, x] -> [N, B, x]
        let t3 = |v: Vec<f32>, x: usize| {
            Tensor::from_slice(&v)
                .view([b, n, x as i64])
                .permute([1, 0, 2])
                .contiguous()
                .to_device(device)
        };
        let t2 = |v: Tensor| {
            v.view([b, n])
                .permute([1, 0])
                .contiguous()
                .to_device(device)
        };
        let mut option = Vec::with_capacity(idx.len() * s.agents);
        for &i in idx {
            option.extend_from_slice(&self.option[i * s.agents..(i + 1) * s.agents]);
        }
        Batch {
            obs: t3(rows(&self.obs, s.agents * s.obs), s.obs),
            next_obs: t3(rows(&self.next_obs, s.agents * s.obs), s.obs),
            action: t3(rows(&self.action, s.agents * s.action), s.action),
            option: t2(Tensor::from_slice(&option)),
            reward: t2(Tensor::from_slice(&rows(&self.reward, s.agents))),
            terminal: Tensor::from_slice(&rows(&self.terminal, 1))
                .to_kind(Kind::Float)
                .to_device(device),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn shape() -> ExperienceShape {
        ExperienceShape {
            agents: 2,
            obs: 3,
            action: 2,
            options: 2,
        }
    }

    fn exp(x: f32) -> Experience {
        Experience {
            obs: vec![x; 6],
            option: vec![1, 0],
            action: vec![x; 4],
            reward: vec![x, -x],
            next_obs: vec![x + 1.0; 6],
            terminal: x > 2.0,
        }
    }

    #[test]
    fn replay_buffer_drops_oldest_when_full() {
        let mut sut = ReplayBuffer::new(shape(), 3).unwrap();
        for x in 0..5 {
            sut.push(&exp(x as f32)).unwrap();
        }
        assert_eq!(sut.len(), 3);
        assert_eq!(sut.get(0).unwrap().obs[0], 2.0);
        assert_eq!(sut.get(2).unwrap().obs[0], 4.0);
        assert!(sut.get(3).is_none());
    }

    #[test]
    fn malformed_experience_is_refused_and_the_buffer_kept() {
        let mut sut = ReplayBuffer::new(shape(), 3).unwrap();
        sut.push(&exp(1.0)).unwrap();
        let mut e = exp(2.0);
        e.action.pop();
        assert!(sut.push(&e).is_err());
        let mut e = exp(2.0);
        e.reward[0] = f32::NAN;
        assert!(sut.push(&e).is_err());
        let mut e = exp(2.0);
        e.option[0] = 2;
        assert!(sut.push(&e).is_err());
        assert_eq!(sut.len(), 1);
        assert_eq!(sut.get(0).unwrap(), exp(1.0));
    }

    #[test]
    fn a_mixed_sample_takes_its_share_from_the_prior_data_and_the_rest_from_the_buffer() {
        let mut ours = ReplayBuffer::new(shape(), 10).unwrap();
        let mut prior = ReplayBuffer::new(shape(), 10).unwrap();
        for _ in 0..4 {
            ours.push(&exp(1.0)).unwrap();
            prior.push(&exp(2.0)).unwrap();
        }
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        let from_prior = |b: &Batch| {
            let r: Vec<f32> = Vec::try_from(b.reward.get(0)).unwrap();
            r.iter().filter(|&&x| x == 2.0).count()
        };
        for (share, want) in [
            (0.0, 0),
            (0.5, 5),
            (0.25, 3),
            (0.01, 1),
            (0.99, 9),
            (1.0, 10),
        ] {
            let b = ours
                .sample_mixed(&prior, share, &mut rng, 10, Device::Cpu)
                .unwrap();
            assert_eq!(b.obs.size(), vec![2, 10, 3], "share {share}");
            assert_eq!(b.terminal.size(), vec![10], "share {share}");
            assert_eq!(from_prior(&b), want, "share {share}");
        }
        // Prior data of another shape are refused.
        let other = ReplayBuffer::new(ExperienceShape { obs: 4, ..shape() }, 10).unwrap();
        assert!(ours
            .sample_mixed(&other, 0.5, &mut rng, 10, Device::Cpu)
            .is_err());
    }

    #[test]
    fn samples_are_agent_major_tensors() {
        let mut sut = ReplayBuffer::new(shape(), 10).unwrap();
        for x in 0..4 {
            sut.push(&exp(x as f32)).unwrap();
        }
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        let b = sut.sample(&mut rng, 5, Device::Cpu).unwrap();
        assert_eq!(b.obs.size(), vec![2, 5, 3]);
        assert_eq!(b.action.size(), vec![2, 5, 2]);
        assert_eq!(b.option.size(), vec![2, 5]);
        assert_eq!(b.reward.size(), vec![2, 5]);
        assert_eq!(b.terminal.size(), vec![5]);
        // Agent 1's reward is minus agent 0's; options are (1, 0) in every row.
        let r0: Vec<f32> = Vec::try_from(b.reward.get(0)).unwrap();
        let r1: Vec<f32> = Vec::try_from(b.reward.get(1)).unwrap();
        assert!(r0.iter().zip(&r1).all(|(a, b)| (a + b).abs() < 1e-6));
        assert_eq!(b.option.get(0).sum(Kind::Int64).int64_value(&[]), 5);
        assert_eq!(b.option.get(1).sum(Kind::Int64).int64_value(&[]), 0);
    }
}
