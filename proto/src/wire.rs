//! What both ends of `PushTransitions` share: a [`pb::TransitionBatch`] encoded from plain
//! slices ([`encode_batch`]), checked against the run's shape ([`validate_batch`]) and decoded
//! back ([`DecodedBatch`]), with the limits of the wire.
//!
//! A batch holds `count` transitions of `agents` leg agents: `obs` and `next_obs` are
//! `count x agents x obs_dim` little-endian f32, `action` `count x agents x action_dim`, `reward`
//! `count x agents`, `option` one byte a leg (the discrete action), `terminal` one byte a
//! transition.

use crate::v1 as pb;
use hexgait_core::transition::Row;

/// Largest gRPC message accepted or sent by any hexgait server or client [bytes].
pub const MAX_MESSAGE_BYTES: usize = 64 << 20;
/// The largest HTTP/2 frame a peer may send to a hexgait server (the protocol's default is
/// 16 KiB): a batch of transitions then travels in a few frames rather than dozens. With the
/// windows below, ingest over loopback went from 45 000 to 101 000 transitions/s
/// (`docs/results/benchmarks/ingest-ab-http2.json`).
pub const HTTP2_MAX_FRAME_BYTES: u32 = 1 << 20;
/// How much one stream may send before its receiver acknowledges it (HTTP/2 flow control), in
/// each direction: batches to the learner, weights to the actors.
pub const HTTP2_STREAM_WINDOW_BYTES: u32 = 8 << 20;
/// The same for all the streams of one connection together: the most a connection holds in
/// flight, whatever its number of streams.
pub const HTTP2_CONNECTION_WINDOW_BYTES: u32 = 16 << 20;
/// Most transitions in one batch.
pub const MAX_BATCH: u32 = 65_536;
/// Longest actor id [bytes].
pub const MAX_ACTOR_ID: usize = 128;

/// Little-endian bytes of f32 values (the batch's array encoding).
pub fn f32_bytes(v: &[f32]) -> Vec<u8> {
    let mut out = Vec::with_capacity(4 * v.len());
    for x in v {
        out.extend_from_slice(&x.to_le_bytes());
    }
    out
}

/// The f32 values of little-endian bytes (a trailing partial value is ignored; lengths are
/// validated before).
pub fn f32s(b: &[u8]) -> Vec<f32> {
    b.chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect()
}

/// The shape of a run's transitions: what a batch must match.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BatchShape<'a> {
    /// The method's name (`hybrid-masac`, ...).
    pub method: &'a str,
    /// Leg agents per transition.
    pub agents: usize,
    /// Observation length of one agent.
    pub obs: usize,
    /// Continuous action length of one agent.
    pub action: usize,
    /// Discrete options of one agent (an option byte is below it).
    pub options: usize,
    /// Largest magnitude of an observation value (`obs`, `next_obs`).
    pub obs_abs_max: f32,
    /// Largest magnitude of a reward.
    pub reward_abs_max: f32,
    /// Most steps of an episode (`EpisodeSummary.steps`).
    pub max_steps: u32,
    /// The game's target radius [mm] ([`BatchShape::with_target_radius_mm`]; `f32::MAX`: not
    /// checked).
    pub target_radius_mm: f32,
}

impl<'a> BatchShape<'a> {
    /// Bytes one transition takes in a batch: `obs` and `next_obs`, the actions and the rewards
    /// as f32 (4 bytes each), an option byte a leg and a terminal byte.
    pub fn transition_bytes(&self) -> usize {
        self.agents * (2 * self.obs + self.action + 1) * 4 + self.agents + 1
    }

    /// The most transitions a batch of this shape may carry and still fit in one message of
    /// [`MAX_MESSAGE_BYTES`] (its episode summaries, at most one a transition, and the header
    /// included), and at most [`MAX_BATCH`].
    pub fn max_batch(&self) -> usize {
        // An episode summary is at most about 60 bytes; the header (ids, run id) under 1 KiB.
        let per = self.transition_bytes() + 64;
        ((MAX_MESSAGE_BYTES - 1024) / per).min(MAX_BATCH as usize)
    }

    /// `method`'s batches: `agents` leg agents of `obs` observations, `action` continuous
    /// actions and `options` options each; any finite value ([`BatchShape::with_bounds`]
    /// bounds them).
    pub fn new(method: &'a str, agents: usize, obs: usize, action: usize, options: usize) -> Self {
        Self {
            method,
            agents,
            obs,
            action,
            options,
            obs_abs_max: f32::MAX,
            reward_abs_max: f32::MAX,
            max_steps: u32::MAX,
            target_radius_mm: f32::MAX,
        }
    }

    /// Episodes end on success within `radius_mm` of their target, or at the step limit
    /// ([`Self::with_bounds`]): a summary that says otherwise (a success far from the target, a
    /// failure before the limit) is refused, so a client cannot forge the training ASR.
    pub fn with_target_radius_mm(self, radius_mm: f32) -> Self {
        Self {
            target_radius_mm: radius_mm,
            ..self
        }
    }

    /// Observations at most `obs`, rewards at most `reward` in magnitude, episodes of at most
    /// `max_steps` steps (the game's bounds: a batch beyond them is refused whole).
    pub fn with_bounds(self, obs: f32, reward: f32, max_steps: u32) -> Self {
        Self {
            obs_abs_max: obs,
            reward_abs_max: reward,
            max_steps,
            ..self
        }
    }
}

/// Longest `run_id` a batch may carry (a run's id is 16 hexadecimal digits).
pub const MAX_RUN_ID: usize = 64;

/// The batch of `rows` for `PushTransitions` (what an actor sends): `rows` must have the
/// lengths of `shape` (the learner checks them, [`validate_batch`]).
pub fn encode_batch<'r>(
    actor_id: &str,
    sequence: u64,
    shape: BatchShape<'_>,
    policy_version: u64,
    rows: impl ExactSizeIterator<Item = Row<'r>>,
    episodes: Vec<pb::EpisodeSummary>,
) -> pb::TransitionBatch {
    let s = shape;
    let n = rows.len();
    let (mut obs, mut next_obs, mut action, mut reward) = (
        Vec::with_capacity(4 * n * s.agents * s.obs),
        Vec::with_capacity(4 * n * s.agents * s.obs),
        Vec::with_capacity(4 * n * s.agents * s.action),
        Vec::with_capacity(4 * n * s.agents),
    );
    let (mut option, mut terminal) = (Vec::with_capacity(n * s.agents), Vec::with_capacity(n));
    for r in rows {
        for (to, from) in [
            (&mut obs, r.obs),
            (&mut next_obs, r.next_obs),
            (&mut action, r.action),
            (&mut reward, r.reward),
        ] {
            for x in from {
                to.extend_from_slice(&x.to_le_bytes());
            }
        }
        option.extend(r.option.iter().map(|&o| o.clamp(0, 255) as u8));
        terminal.push(u8::from(r.terminal));
    }
    pb::TransitionBatch {
        actor_id: actor_id.into(),
        sequence,
        method: s.method.into(),
        count: n as u32,
        agents: s.agents as u32,
        obs_dim: s.obs as u32,
        action_dim: s.action as u32,
        obs: obs.into(),
        option: option.into(),
        action: action.into(),
        reward: reward.into(),
        next_obs: next_obs.into(),
        terminal: terminal.into(),
        episodes,
        policy_version,
        // Stamped by the sender that knows them (the actor: its spool's incarnation, the run).
        incarnation: 0,
        run_id: String::new(),
    }
}

/// A batch's arrays decoded (one allocation per array, not per transition); row `i` of agent
/// `a` of `obs` is at `(i * agents + a) * obs_dim`.
#[derive(Debug, Clone, PartialEq)]
pub struct DecodedBatch {
    /// Agents a transition.
    pub agents: usize,
    /// Observation width of an agent.
    pub obs_dim: usize,
    /// Action width of an agent.
    pub action_dim: usize,
    /// Observations.
    pub obs: Vec<f32>,
    /// Next observations.
    pub next_obs: Vec<f32>,
    /// Continuous actions.
    pub action: Vec<f32>,
    /// Rewards.
    pub reward: Vec<f32>,
    /// Options.
    pub option: Vec<i64>,
    /// Ends of episodes.
    pub terminal: Vec<bool>,
}

impl DecodedBatch {
    /// The arrays of `b` (validated before: [`validate_batch`]).
    pub fn of(b: &pb::TransitionBatch) -> Self {
        Self {
            agents: b.agents as usize,
            obs_dim: b.obs_dim as usize,
            action_dim: b.action_dim as usize,
            obs: f32s(&b.obs),
            next_obs: f32s(&b.next_obs),
            action: f32s(&b.action),
            reward: f32s(&b.reward),
            option: b.option.iter().map(|&o| i64::from(o)).collect(),
            terminal: b.terminal.iter().map(|&t| t != 0).collect(),
        }
    }

    /// Transitions in the batch.
    pub fn count(&self) -> usize {
        self.terminal.len()
    }

    /// Transition `t` as the replay takes it.
    pub fn row(&self, t: usize) -> Row<'_> {
        let (n, o, c) = (self.agents, self.obs_dim, self.action_dim);
        Row {
            obs: &self.obs[t * n * o..(t + 1) * n * o],
            option: &self.option[t * n..(t + 1) * n],
            action: &self.action[t * n * c..(t + 1) * n * c],
            reward: &self.reward[t * n..(t + 1) * n],
            next_obs: &self.next_obs[t * n * o..(t + 1) * n * o],
            terminal: self.terminal[t],
        }
    }
}

/// Checks a batch against the run's shape: ids, counts, lengths, values. The message says what
/// is wrong.
pub fn validate_batch(b: &pb::TransitionBatch, shape: BatchShape<'_>) -> Result<(), String> {
    if b.actor_id.is_empty() || b.actor_id.len() > MAX_ACTOR_ID {
        return Err(format!(
            "actor_id must have 1..={MAX_ACTOR_ID} bytes, has {}",
            b.actor_id.len()
        ));
    }
    let s = shape;
    if b.method != s.method {
        return Err(format!(
            "batch of method {:?}, this learner trains {}",
            b.method, s.method
        ));
    }
    if (b.agents as usize, b.obs_dim as usize, b.action_dim as usize) != (s.agents, s.obs, s.action)
    {
        return Err(format!(
            "shape agents {} x obs {} x action {}, {} needs {} x {} x {}",
            b.agents, b.obs_dim, b.action_dim, s.method, s.agents, s.obs, s.action
        ));
    }
    if b.count == 0 || b.count > MAX_BATCH {
        return Err(format!("count must be in 1..={MAX_BATCH}, is {}", b.count));
    }
    let t = b.count as usize;
    let want = [
        ("obs", b.obs.len(), 4 * t * s.agents * s.obs),
        ("next_obs", b.next_obs.len(), 4 * t * s.agents * s.obs),
        ("action", b.action.len(), 4 * t * s.agents * s.action),
        ("option", b.option.len(), t * s.agents),
        ("reward", b.reward.len(), 4 * t * s.agents),
        ("terminal", b.terminal.len(), t),
    ];
    for (name, got, need) in want {
        if got != need {
            return Err(format!(
                "{name} has {got} bytes, {t} transitions need {need}"
            ));
        }
    }
    for (name, v, max) in [
        ("obs", &b.obs, s.obs_abs_max),
        ("next_obs", &b.next_obs, s.obs_abs_max),
        ("reward", &b.reward, s.reward_abs_max),
    ] {
        // NaN is in no range.
        if let Some((i, x)) = v
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .enumerate()
            .find(|(_, x)| !(-max..=max).contains(x))
        {
            return Err(if x.is_finite() {
                format!("{name}[{i}] = {x:e} is outside the game's bound ±{max}")
            } else {
                format!("{name}[{i}] is not finite")
            });
        }
    }
    if let Some((i, x)) = b
        .action
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .enumerate()
        .find(|(_, x)| !(x.is_finite() && x.abs() <= 1.0 + 1e-5))
    {
        return Err(format!("action[{i}] = {x} is not in [-1, 1]"));
    }
    let k = s.options.min(256);
    if let Some(i) = b.option.iter().position(|&o| usize::from(o) >= k) {
        return Err(format!("option[{i}] = {} is not in 0..{k}", b.option[i]));
    }
    if let Some(i) = b.terminal.iter().position(|&x| x > 1) {
        return Err(format!("terminal[{i}] = {} is not 0 or 1", b.terminal[i]));
    }
    if b.run_id.len() > MAX_RUN_ID {
        return Err(format!(
            "run_id has {} bytes, at most {MAX_RUN_ID}",
            b.run_id.len()
        ));
    }
    // Every episode ends with a transition of its batch.
    if b.episodes.len() > b.count as usize {
        return Err(format!(
            "{} episode summaries for {} transitions: an episode ends with a transition of its batch",
            b.episodes.len(),
            b.count
        ));
    }
    // An episode's distances are at most the field's extent a step (1 000 mm a metre), its
    // reward at most every leg's bound every step.
    let steps = f64::from(s.max_steps.min(1 << 20));
    let mm = 1000.0 * f64::from(s.obs_abs_max);
    let reward = f64::from(s.reward_abs_max) * steps * b.agents.max(1) as f64;
    for (i, e) in b.episodes.iter().enumerate() {
        if e.steps == 0 || e.steps > s.max_steps {
            return Err(format!(
                "episodes[{i}].steps = {} is not in 1..={}",
                e.steps, s.max_steps
            ));
        }
        for (field, v, lo, hi) in [
            ("distance_mm", e.distance_mm, -mm * steps, mm * steps),
            ("total_reward", e.total_reward, -reward, reward),
            ("remaining_mm", e.remaining_mm, 0.0, mm),
            ("feasible_share", e.feasible_share, 0.0, 1.0),
        ] {
            if !(lo..=hi).contains(&v) {
                return Err(format!(
                    "episodes[{i}].{field} = {v} is not in [{lo}, {hi}]"
                ));
            }
        }
        // (After the range checks: remaining_mm is finite here.)
        if s.target_radius_mm < f32::MAX {
            // The game's end: success within the target radius (a millimetre of slack for the
            // rounding between the game and the summary), or the step limit.
            let radius = f64::from(s.target_radius_mm);
            if e.success && e.remaining_mm > radius + 1.0 {
                return Err(format!(
                    "episodes[{i}] says success with remaining_mm = {} beyond the target radius \
                     of {radius} mm",
                    e.remaining_mm
                ));
            }
            if !e.success && s.max_steps < u32::MAX && e.steps < s.max_steps {
                return Err(format!(
                    "episodes[{i}] failed after {} steps, before the step limit of {}: an \
                     episode ends on success or at the limit",
                    e.steps, s.max_steps
                ));
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Two agents of 3 observations, 1 action and 2 options; observations within ±10,
    /// rewards within ±5, episodes of at most 100 steps.
    fn shape() -> BatchShape<'static> {
        BatchShape::new("hybrid-masac", 2, 3, 1, 2).with_bounds(10.0, 5.0, 100)
    }

    fn batch() -> pb::TransitionBatch {
        let (obs, next_obs) = ([0.1, 0.2, 0.3, 0.4, 0.5, 0.6], [1.0; 6]);
        let rows = (0..2).map(|i| Row {
            obs: &obs,
            next_obs: &next_obs,
            action: &[0.5, -0.5],
            reward: &[1.0, 2.0],
            option: &[0, 1],
            terminal: i == 1,
        });
        encode_batch(
            "a",
            7,
            shape(),
            3,
            rows,
            vec![pb::EpisodeSummary {
                steps: 40,
                distance_mm: 300.0,
                total_reward: -12.0,
                success: false,
                remaining_mm: 200.0,
                feasible_share: 0.5,
            }],
        )
    }

    #[test]
    fn the_largest_batch_of_a_shape_fits_one_message() {
        use prost::Message;
        // A wide shape: 6 agents of 400 observations.
        let s = BatchShape::new("hybrid-masac", 6, 400, 3, 2);
        let n = s.max_batch();
        assert!(n < MAX_BATCH as usize, "{n}");
        let (obs, act) = (vec![0.5f32; 6 * 400], vec![0.1f32; 6 * 3]);
        let rows = (0..n).map(|_| Row {
            obs: &obs,
            next_obs: &obs,
            action: &act,
            reward: &[1.0; 6],
            option: &[1; 6],
            terminal: false,
        });
        let summary = pb::EpisodeSummary {
            steps: 100,
            distance_mm: 500.0,
            total_reward: -1.0,
            success: false,
            remaining_mm: 300.0,
            feasible_share: 0.5,
        };
        let b = encode_batch(
            &"a".repeat(64),
            u64::MAX,
            s,
            u64::MAX,
            rows,
            vec![summary; n],
        );
        assert!(
            b.encoded_len() <= MAX_MESSAGE_BYTES,
            "{} bytes",
            b.encoded_len()
        );
        // The paper's shape takes the whole MAX_BATCH.
        assert_eq!(shape().max_batch(), MAX_BATCH as usize);
    }

    #[test]
    fn an_encoded_batch_is_valid_and_decodes_to_its_rows() {
        let b = batch();
        validate_batch(&b, shape()).unwrap();
        assert_eq!((b.count, b.sequence, b.policy_version), (2, 7, 3));
        let d = DecodedBatch::of(&b);
        assert_eq!(&d.obs[..6], &[0.1, 0.2, 0.3, 0.4, 0.5, 0.6]);
        assert_eq!(d.action, [0.5, -0.5, 0.5, -0.5]);
        assert_eq!(d.reward, [1.0, 2.0, 1.0, 2.0]);
        assert_eq!(d.option, [0, 1, 0, 1]);
        assert_eq!(d.terminal, [false, true]);
        assert_eq!(f32s(&f32_bytes(&[1.5, -2.0])), [1.5, -2.0]);
    }

    #[test]
    fn a_batch_of_another_shape_method_or_with_bad_values_is_refused_naming_the_field() {
        let refused = |f: &dyn Fn(&mut pb::TransitionBatch)| {
            let mut b = batch();
            f(&mut b);
            validate_batch(&b, shape()).unwrap_err()
        };
        assert!(refused(&|b| b.method = "masac".into()).contains("method"));
        assert!(refused(&|b| b.obs_dim = 4).contains("shape"));
        assert!(refused(&|b| b.actor_id.clear()).contains("actor_id"));
        assert!(refused(&|b| b.count = 3).contains("obs has"));
        assert!(
            refused(&|b| b.reward = f32_bytes(&[f32::NAN, 0.0, 0.0, 0.0]).into())
                .contains("reward[0] is not finite")
        );
        assert!(
            refused(&|b| b.action = f32_bytes(&[0.0, 2.0, 0.0, 0.0]).into())
                .contains("action[1] = 2")
        );
        assert!(refused(&|b| b.option = vec![0, 2, 0, 0].into()).contains("option[1] = 2"));
        assert!(refused(&|b| b.terminal = vec![0, 2].into()).contains("terminal[1]"));
        // Finite but beyond what the game can produce: the 3e38 reward, the 1e30 observation.
        let big = refused(&|b| b.reward = f32_bytes(&[0.0, 3e38, 0.0, 0.0]).into());
        assert!(
            big.contains("reward[1]") && big.contains("outside the game's bound ±5"),
            "{big}"
        );
        let far = refused(&|b| b.next_obs = f32_bytes(&[1e30; 12]).into());
        assert!(far.contains("next_obs[0]"), "{far}");
        assert!(refused(&|b| b.episodes[0].steps = 101).contains("episodes[0].steps = 101"));
        assert!(refused(&|b| b.run_id = "r".repeat(65)).contains("run_id has 65 bytes"));
        assert!(refused(&|b| {
            let e = b.episodes[0];
            b.episodes = vec![e; b.count as usize + 1];
        })
        .contains("episode summaries for"));
        assert!(refused(&|b| b.episodes[0].steps = 0).contains("episodes[0].steps = 0"));
        assert!(refused(&|b| b.episodes[0].total_reward = 3e38).contains("total_reward"));
        assert!(refused(&|b| b.episodes[0].feasible_share = 1.5).contains("feasible_share"));
        assert!(refused(&|b| b.episodes[0].remaining_mm = -1.0).contains("remaining_mm"));
        // With the game's target radius, a summary must end as the game ends an episode.
        let game = shape().with_target_radius_mm(150.0);
        let check = |f: &dyn Fn(&mut pb::EpisodeSummary)| {
            let mut b = batch();
            f(&mut b.episodes[0]);
            validate_batch(&b, game)
        };
        let forged = check(&|e| {
            e.steps = 100;
            e.success = true;
        })
        .unwrap_err();
        assert!(
            forged.contains("says success with remaining_mm = 200"),
            "{forged}"
        );
        let early = check(&|e| e.steps = 40).unwrap_err();
        assert!(early.contains("before the step limit of 100"), "{early}");
        check(&|e| {
            e.success = true;
            e.remaining_mm = 120.0;
        })
        .unwrap();
        check(&|e| e.steps = 100).unwrap();
        // At the bound is in.
        let mut edge = batch();
        edge.reward = f32_bytes(&[5.0, -5.0, 5.0, -5.0]).into();
        validate_batch(&edge, shape()).unwrap();
    }
}
