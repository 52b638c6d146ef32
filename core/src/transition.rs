//! One transition of the game as the replay buffer stores it and the wire carries it: the one
//! row type of the workspace. An actor borrows it from an experience to encode a batch
//! (`hexgait_proto::wire::encode_batch`), the learner from a decoded batch to insert it
//! (`hexgait_proto::wire::DecodedBatch::row`, `hexgait_agents::buffer::ReplayBuffer::push_row`).

/// One transition borrowed from wherever it lies, `N` agents: observations and actions agent
/// by agent.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Row<'a> {
    /// `o_t`, `N * obs`.
    pub obs: &'a [f32],
    /// Option taken by each agent, `N`.
    pub option: &'a [i64],
    /// Squashed continuous actions of every option, `N * C`.
    pub action: &'a [f32],
    /// `r_i`, `N`.
    pub reward: &'a [f32],
    /// `o_{t+1}`, `N * obs`.
    pub next_obs: &'a [f32],
    /// The episode ended at the target.
    pub terminal: bool,
}
