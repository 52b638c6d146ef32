//! The Hybrid-MASAC learner (section 3.2, Algorithm 1 lines 19-24): soft value (eq. 4), critic
//! (eq. 8), policy (eq. 9) and temperature (eq. 10-11) updates, and target networks.
//!
//! One [`Learner`] serves every learned method: Hybrid-MASAC is `N = 6` agents with `K = 2`
//! options; MASAC is `N = 6`, `K = 1`; SAC-Free, SAC-Tripod and HFG-DRL are `N = 1`, `K = 1`. With
//! `K = 1` the discrete policy is a point mass, its entropy is zero and its temperature is not
//! trained, so the objectives reduce to those of continuous (MA)SAC.
//!
//! [`Learner::update`] takes a [`Batch`] and does not know where it came from: the single-process
//! trainer samples it from its own [`crate::buffer::ReplayBuffer`], the distributed learner from
//! the buffer it owns.
//!
//! Choices where the paper is silent (all in [`SacConfig`]): twin critics with the minimum in the
//! target and in the policy loss (Fujimoto et al.); the target value of eq. 8 uses the target policy
//! network, as the text under eq. 8 says; the continuous temperature loss (eq. 11) weights each
//! option's log-probability by `pi^d`, the same expectation eq. 4 takes; gradients are clipped to a
//! global norm.

use serde::{Deserialize, Serialize};
use tch::nn::{self, VarStore};
use tch::{Device, Kind, Tensor};

use crate::adam::{flatten, Adam};
use crate::error::AgentError;
use crate::nets::{sample, Critic, NetShape, Policy, PolicySample};
use crate::policy::PolicyRef;
use crate::sac_cpu::{host, CpuPath, HostBatch, Layout, Temperatures};

pub use crate::buffer::Batch;
pub use crate::config::SacConfig;

/// What one update measured.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct UpdateStats {
    /// `J_Q` (eq. 8), summed over agents (and twins).
    pub critic_loss: f64,
    /// `J_pi` (eq. 9), summed over agents.
    pub policy_loss: f64,
    /// Mean `alpha^d` over agents.
    pub alpha_discrete: f64,
    /// Mean `alpha^c` over agents.
    pub alpha_continuous: f64,
    /// Mean entropy of the discrete policies.
    pub entropy_discrete: f64,
    /// Mean `-E[log pi^c]` under `pi^d`.
    pub entropy_continuous: f64,
    /// Mean `Q` of the taken actions.
    pub q_mean: f64,
}

/// `average <- average + rate (source - average)` for each `(source, average)` pair: one
/// in-place op per tensor.
fn polyak(pairs: &mut [(Tensor, Tensor)], rate: f64) {
    tch::no_grad(|| {
        for (a, b) in pairs {
            let _ = b.lerp_(a, rate);
        }
    });
}

/// Name of the slow average's variables in the store and in checkpoints.
const SLOW_POLICY: &str = "slow_policy";

/// Policy, critics, targets, temperatures and their optimisers.
#[derive(Debug)]
pub struct Learner {
    vs: VarStore,
    shape: NetShape,
    cfg: SacConfig,
    policy: Policy,
    critics: Vec<Critic>,
    target_policy: Policy,
    target_critics: Vec<Critic>,
    /// The policy's slow average (`slow_average_tau`), for evaluation only.
    slow_policy: Policy,
    log_alpha_d: Tensor,
    log_alpha_c: Tensor,
    opt_policy: Adam,
    opt_critic: Adam,
    opt_alpha: Adam,
    mask: Tensor,
    /// `(network, target)` flat buffers (the policy's, the critics'), laid out alike, for
    /// [`Learner::soft_update`].
    target_pairs: Vec<(Tensor, Tensor)>,
    /// `(policy, slow average)` flat buffers.
    slow_pairs: Vec<(Tensor, Tensor)>,
    /// The critics' variables, frozen during the policy step.
    critic_params: Vec<Tensor>,
    /// The layouts the CPU path reads the flat buffers with (`sac.cpu_kernels`).
    cpu: CpuPath,
    /// Freeze the critics during the policy step (their weight gradients there were computed and
    /// thrown away); off only to show that it changes no number.
    freeze_critics: bool,
    /// Updates done.
    pub updates: u64,
}

/// `[(critic), (policy)]` gradients, each `(libtorch's, the CPU path's)`
/// ([`Learner::gradients_both_ways`]).
#[doc(hidden)]
pub type PathGradients = [(Vec<f32>, Vec<f32>); 2];

/// What the critic and policy steps hand to the rest of an update: the critic loss (read
/// before any step), the policy loss and the last critic's mean `Q` of the actions taken
/// (scalars), and the policy sample's `pi^d`, `log pi^d` and `log pi^c`, `[N, B, K]`, without
/// gradient, for the temperatures and the entropies.
struct UpdateCore {
    critic_value: f64,
    policy_loss: Tensor,
    q_taken_mean: Tensor,
    probs: Tensor,
    logp_d: Tensor,
    logp_c: Tensor,
}

/// Runs libtorch's intra-op work on the calling thread while it lives.
struct OneTorchThread(i32);

impl OneTorchThread {
    fn new() -> Self {
        let before = tch::get_num_threads();
        if before != 1 {
            tch::set_num_threads(1);
        }
        Self(before)
    }
}

impl Drop for OneTorchThread {
    fn drop(&mut self) {
        if self.0 != 1 {
            tch::set_num_threads(self.0);
        }
    }
}

/// Makes variables not require gradients while it lives.
struct Frozen<'a>(&'a [Tensor]);

impl<'a> Frozen<'a> {
    fn new(params: &'a [Tensor], on: bool) -> Self {
        let params = if on { params } else { &[] };
        for p in params {
            let _ = p.set_requires_grad(false);
        }
        Self(params)
    }
}

impl Drop for Frozen<'_> {
    fn drop(&mut self) {
        for p in self.0 {
            let _ = p.set_requires_grad(true);
        }
    }
}

/// Variables of `vs` whose name starts with `prefix.`, sorted by name (a fixed order).
fn group(vs: &VarStore, prefix: &str) -> Vec<(String, Tensor)> {
    let mut v: Vec<(String, Tensor)> = vs
        .variables()
        .into_iter()
        .filter(|(name, _)| name.starts_with(&format!("{prefix}.")))
        .collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}

impl Learner {
    /// Fresh networks (initialised from torch's global seed: call `tch::manual_seed` first).
    pub fn new(shape: NetShape, cfg: SacConfig, device: Device) -> Result<Self, AgentError> {
        cfg.validate()?;
        if shape.agents < 1 || shape.obs < 1 || shape.option_dims.is_empty() {
            return Err(AgentError::config(
                "shape",
                "needs agents, observations and options",
            ));
        }
        let mut shape = shape;
        shape.hidden = cfg.hidden;
        shape.features = cfg.features;
        shape.attention = cfg.attention;
        let vs = VarStore::new(device);
        let root = vs.root();
        let twins = if cfg.twin_critics { 2 } else { 1 };
        let policy = Policy::new(&(&root / "policy"), &shape);
        let critics: Vec<Critic> = (0..twins)
            .map(|i| Critic::new(&(&root / format!("q{i}")), &shape, cfg.critic_mask))
            .collect();
        let target_policy = Policy::new(&(&root / "target_policy"), &shape);
        let target_critics: Vec<Critic> = (0..twins)
            .map(|i| Critic::new(&(&root / format!("target_q{i}")), &shape, cfg.critic_mask))
            .collect();
        let a0 = cfg.init_alpha.ln();
        let log_alpha_d = (&root / "alpha").var("log_d", &[shape.agents], nn::Init::Const(a0));
        let log_alpha_c = (&root / "alpha").var("log_c", &[shape.agents], nn::Init::Const(a0));
        // Zeroed, then copied from the policy: it draws nothing from libtorch's generator, so
        // every other network starts, and every run goes on, as without it.
        let slow_policy = Policy::zeroed(&(&root / SLOW_POLICY), &shape);
        let clip = (cfg.grad_clip > 0.0).then_some(cfg.grad_clip);
        let params = |prefixes: &[&str]| -> Vec<Tensor> {
            prefixes
                .iter()
                .flat_map(|p| group(&vs, p))
                .map(|(_, t)| t)
                .collect()
        };
        let critic_prefixes: Vec<String> = (0..twins).map(|i| format!("q{i}")).collect();
        let critic_refs: Vec<&str> = critic_prefixes.iter().map(String::as_str).collect();
        let opt_policy = Adam::new(params(&["policy"]), cfg.lr, clip);
        let critic_params = params(&critic_refs);
        let opt_critic = Adam::new(
            critic_params.iter().map(Tensor::shallow_clone).collect(),
            cfg.lr,
            clip,
        );
        let opt_alpha = Adam::new(
            vec![log_alpha_d.shallow_clone(), log_alpha_c.shallow_clone()],
            cfg.lr,
            None,
        );
        let mask = shape.option_mask().to_device(device);
        let layout = |prefixes: &[&str]| {
            Layout::new(
                prefixes
                    .iter()
                    .flat_map(|p| group(&vs, p))
                    .map(|(name, t)| (name, t.numel())),
            )
        };
        let cpu = CpuPath {
            policy: layout(&["policy"]),
            critics: layout(&critic_refs),
            twins: twins as usize,
            masked: cfg.critic_mask,
        };
        // Each average moves towards its source in one operation: the averages are flat
        // buffers laid out as the optimisers' (the same names after the prefix, in order).
        let target_critic_refs: Vec<String> = critic_prefixes
            .iter()
            .map(|p| format!("target_{p}"))
            .collect();
        let target_critic_refs: Vec<&str> = target_critic_refs.iter().map(String::as_str).collect();
        let target_pairs = vec![
            (
                opt_policy.flat().shallow_clone(),
                flatten(&params(&["target_policy"])),
            ),
            (
                opt_critic.flat().shallow_clone(),
                flatten(&params(&target_critic_refs)),
            ),
        ];
        let slow_pairs = vec![(
            opt_policy.flat().shallow_clone(),
            flatten(&params(&[SLOW_POLICY])),
        )];
        let mut sut = Self {
            vs,
            shape,
            cfg,
            policy,
            critics,
            target_policy,
            target_critics,
            slow_policy,
            log_alpha_d,
            log_alpha_c,
            opt_policy,
            opt_critic,
            opt_alpha,
            mask,
            target_pairs,
            slow_pairs,
            critic_params,
            cpu,
            freeze_critics: true,
            updates: 0,
        };
        for (name, t) in sut.vs.variables() {
            if name.starts_with("target_") || name.starts_with(&format!("{SLOW_POLICY}.")) {
                let _ = t.set_requires_grad(false);
            }
        }
        sut.soft_update(1.0);
        polyak(&mut sut.slow_pairs, 1.0);
        Ok(sut)
    }

    /// The network shape.
    pub fn shape(&self) -> &NetShape {
        &self.shape
    }

    /// The hyperparameters.
    pub fn config(&self) -> &SacConfig {
        &self.cfg
    }

    /// Takes the hyperparameters of `cfg` for the updates to come (a fine-tune's agent config):
    /// the learning rate and gradient clip of every optimiser, the discount, `tau`, the entropy
    /// targets, the target policy and `n_step`. The networks' shape (`hidden`, `features`,
    /// `attention`, `twin_critics`, `critic_mask`) cannot change under trained weights, so a
    /// `cfg` that differs there is refused and nothing changes; `init_alpha` has no effect on
    /// trained temperatures.
    pub fn retune(&mut self, cfg: &SacConfig) -> Result<(), AgentError> {
        cfg.validate()?;
        let c = &self.cfg;
        let fixed = [
            ("hidden", c.hidden == cfg.hidden),
            ("features", c.features == cfg.features),
            ("attention", c.attention == cfg.attention),
            ("twin_critics", c.twin_critics == cfg.twin_critics),
            ("critic_mask", c.critic_mask == cfg.critic_mask),
        ];
        if let Some((name, _)) = fixed.iter().find(|(_, same)| !same) {
            return Err(AgentError::config(
                format!("sac.{name}"),
                "is part of the trained networks' shape and must equal the checkpoint's",
            ));
        }
        let clip = (cfg.grad_clip > 0.0).then_some(cfg.grad_clip);
        for opt in [&mut self.opt_policy, &mut self.opt_critic] {
            opt.lr = cfg.lr;
            opt.clip = clip;
        }
        self.opt_alpha.lr = cfg.lr;
        self.cfg = cfg.clone();
        Ok(())
    }

    /// The learning rate of the update after `updates` updates: `lr`, falling linearly to
    /// `lr * lr_final` over `lr_decay_updates` when that is set.
    pub fn scheduled_lr(cfg: &SacConfig, updates: u64) -> f64 {
        if cfg.lr_decay_updates == 0 {
            return cfg.lr;
        }
        let done = (updates as f64 / cfg.lr_decay_updates as f64).min(1.0);
        cfg.lr * (1.0 - (1.0 - cfg.lr_final) * done)
    }

    /// The learning rates the policy, critic and temperature optimisers step with.
    pub fn learning_rates(&self) -> [f64; 3] {
        [self.opt_policy.lr, self.opt_critic.lr, self.opt_alpha.lr]
    }

    /// The device the networks live on.
    pub fn device(&self) -> Device {
        self.vs.device()
    }

    /// `(alpha^d, alpha^c)` per agent.
    pub fn temperatures(&self) -> (Vec<f64>, Vec<f64>) {
        let v = |t: &Tensor| -> Vec<f64> {
            Vec::<f64>::try_from(t.detach().exp().to_kind(Kind::Double)).unwrap_or_default()
        };
        (v(&self.log_alpha_d), v(&self.log_alpha_c))
    }

    /// The current policy, as the rollout and evaluation take it.
    pub fn policy(&self) -> PolicyRef<'_> {
        PolicyRef::new(&self.policy, &self.shape, self.vs.device())
    }

    /// The target policy `phi-bar`: the Polyak average of the policy's weights (`tau` per
    /// update), which the critic's target uses (eq. 8) and which `--weights averaged` evaluates.
    pub fn averaged_policy(&self) -> PolicyRef<'_> {
        PolicyRef::new(&self.target_policy, &self.shape, self.vs.device())
    }

    /// The slow average of the policy's weights (`slow_average_tau` per update), which only
    /// `--weights slow-averaged` plays.
    pub fn slow_averaged_policy(&self) -> PolicyRef<'_> {
        PolicyRef::new(&self.slow_policy, &self.shape, self.vs.device())
    }

    /// The policy whose weights `weights` names.
    pub fn policy_of(&self, weights: crate::rollout::EvalWeights) -> PolicyRef<'_> {
        match weights {
            crate::rollout::EvalWeights::Current => self.policy(),
            crate::rollout::EvalWeights::Averaged => self.averaged_policy(),
            crate::rollout::EvalWeights::SlowAveraged => self.slow_averaged_policy(),
        }
    }

    /// The current policy's variables as bytes for [`crate::policy::ActingPolicy::load_weights`]
    /// (what the learner broadcasts to actors).
    pub fn policy_weights(&self) -> Result<Vec<u8>, AgentError> {
        self.policy_weights_of(crate::rollout::EvalWeights::Current)
    }

    /// The variables of the policy whose weights `weights` names (the current policy, its
    /// Polyak average or its slow average), as bytes for
    /// [`crate::policy::ActingPolicy::load_weights`]: all three share the policy's names.
    pub fn policy_weights_of(
        &self,
        weights: crate::rollout::EvalWeights,
    ) -> Result<Vec<u8>, AgentError> {
        let prefix = match weights {
            crate::rollout::EvalWeights::Current => "policy",
            crate::rollout::EvalWeights::Averaged => "target_policy",
            crate::rollout::EvalWeights::SlowAveraged => SLOW_POLICY,
        };
        let named: Vec<(String, Tensor)> = group(&self.vs, prefix)
            .into_iter()
            .map(|(k, t)| (k[prefix.len() + 1..].to_string(), t))
            .collect();
        // Weights that are not finite are never sent (to actors, planners or an export).
        if let Some((name, _)) = named
            .iter()
            .find(|(_, t)| t.isfinite().logical_not().any().int64_value(&[]) != 0)
        {
            return Err(AgentError::Diverged(format!(
                "after {} updates {prefix}.{name} is not finite",
                self.updates
            )));
        }
        crate::policy::weights_bytes(&named)
    }

    /// `theta-bar <- tau theta + (1 - tau) theta-bar` for the critics and the policy (line 23).
    pub fn soft_update(&mut self, tau: f64) {
        polyak(&mut self.target_pairs, tau);
    }

    fn alphas(&self) -> (Tensor, Tensor) {
        let n = self.shape.agents;
        (
            self.log_alpha_d.exp().view([n, 1, 1]),
            self.log_alpha_c.exp().view([n, 1, 1]),
        )
    }

    /// `min_twins Q(o, ., a)` `[N, B, K]`.
    fn q_min(
        critics: &[Critic],
        obs: &Tensor,
        own: &Tensor,
        others: &Tensor,
        opt: &Tensor,
    ) -> Tensor {
        let mut q = critics[0].forward(obs, own, others, opt).q;
        for c in &critics[1..] {
            q = q.minimum(&c.forward(obs, own, others, opt).q);
        }
        q
    }

    /// Soft value `V(o)` of eq. 4 from a policy sample and `Q(o, ., a^c)`: `[N, B]`.
    fn soft_value(s: &PolicySample, q: &Tensor, ad: &Tensor, ac: &Tensor) -> Tensor {
        (&s.probs * (q - ad * &s.log_probs - ac * &s.log_prob_c)).sum_dim_intlist(
            -1,
            false,
            Kind::Float,
        )
    }

    /// Whether the critics are frozen during the policy step (default: on). Turning it off only
    /// wastes work; it exists so a test can show that the numbers do not change.
    #[doc(hidden)]
    pub fn set_freeze_critics(&mut self, on: bool) {
        self.freeze_critics = on;
    }

    /// Runs the updates to come on the CPU path (`sac.cpu_kernels`) or on libtorch's; for the
    /// bench that times both on one learner.
    #[doc(hidden)]
    pub fn set_cpu_kernels(&mut self, on: bool) {
        self.cfg.cpu_kernels = on;
    }

    /// One gradient step of the critics, the policies and the temperatures, then the targets.
    pub fn update(&mut self, b: &Batch) -> Result<UpdateStats, AgentError> {
        let n = self.shape.agents;
        let expect_obs = [n, b.obs.size().get(1).copied().unwrap_or(0), self.shape.obs];
        if b.obs.size() != expect_obs || b.next_obs.size() != expect_obs {
            return Err(AgentError::Batch(format!(
                "observations have shape {:?}, expected {:?}",
                b.obs.size(),
                expect_obs
            )));
        }
        let bs = expect_obs[1];
        if b.action.size() != [n, bs, self.shape.continuous()]
            || b.option.size() != [n, bs]
            || b.reward.size() != [n, bs]
            || b.terminal.size() != [bs]
        {
            return Err(AgentError::Batch(
                "action, option, reward or terminal has the wrong shape".into(),
            ));
        }
        let k = self.shape.options();
        let lr = Self::scheduled_lr(&self.cfg, self.updates);
        for opt in [
            &mut self.opt_policy,
            &mut self.opt_critic,
            &mut self.opt_alpha,
        ] {
            opt.lr = lr;
        }
        let core = if self.cfg.cpu_kernels && self.device() == Device::Cpu {
            self.update_on_cpu_path(b)?
        } else {
            self.update_on_libtorch(b)?
        };
        let UpdateCore {
            critic_value,
            policy_loss,
            q_taken_mean,
            probs,
            logp_d,
            logp_c,
        } = core;

        // Temperatures (eq. 10, 11).
        let term_d = (&probs * (&logp_d + self.cfg.target_entropy_discrete))
            .sum_dim_intlist(-1, false, Kind::Float)
            .mean_dim(1, false, Kind::Float);
        let term_c = (&probs * (&logp_c + self.cfg.target_entropy_continuous))
            .sum_dim_intlist(-1, false, Kind::Float)
            .mean_dim(1, false, Kind::Float);
        let mut alpha_loss = -(self.log_alpha_c.exp() * term_c).sum(Kind::Float);
        if k > 1 {
            alpha_loss -= (self.log_alpha_d.exp() * term_d).sum(Kind::Float);
        }
        self.opt_alpha.zero_grad();
        alpha_loss.backward();
        self.opt_alpha.step();
        self.soft_update(self.cfg.tau);
        polyak(&mut self.slow_pairs, self.cfg.slow_average_tau);
        self.updates += 1;

        let ent_d = -(&probs * &logp_d)
            .sum_dim_intlist(-1, false, Kind::Float)
            .mean(Kind::Float);
        let ent_c = -(&probs * &logp_c)
            .sum_dim_intlist(-1, false, Kind::Float)
            .mean(Kind::Float);
        // Every statistic in one copy to the host (one synchronisation on a GPU, not one a
        // scalar): the scalars as they were, then the temperatures of each agent.
        let scalars = Tensor::stack(&[policy_loss, ent_d, ent_c, q_taken_mean], 0);
        let alphas = Tensor::cat(&[self.log_alpha_d.detach(), self.log_alpha_c.detach()], 0)
            .exp()
            .to_kind(Kind::Double);
        let host = Vec::<f64>::try_from(
            Tensor::cat(&[scalars.to_kind(Kind::Double), alphas], 0).to_device(Device::Cpu),
        )?;
        let (scalars, alphas) = host.split_at(4);
        let (td, tc) = alphas.split_at(self.shape.agents as usize);
        let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
        let stats = UpdateStats {
            critic_loss: critic_value,
            policy_loss: scalars[0],
            alpha_discrete: mean(td),
            alpha_continuous: mean(tc),
            entropy_discrete: scalars[1],
            entropy_continuous: scalars[2],
            q_mean: scalars[3],
        };
        if !stats.critic_loss.is_finite() || !stats.policy_loss.is_finite() {
            return Err(AgentError::Diverged(format!(
                "update {}: critic loss {}, policy loss {}",
                self.updates, stats.critic_loss, stats.policy_loss
            )));
        }
        Ok(stats)
    }

    /// The refusal of an update whose critic loss is not finite, before any optimiser steps.
    fn refuse_unless_finite(&self, critic_value: f64) -> Result<(), AgentError> {
        if critic_value.is_finite() {
            return Ok(());
        }
        Err(AgentError::UpdateRefused(format!(
            "update {}: critic loss {critic_value}",
            self.updates + 1
        )))
    }

    /// The critic and policy steps on the CPU path ([`crate::sac_cpu`]): the same losses, the
    /// gradients computed by hand, the same optimisers. The noise is drawn from libtorch's
    /// generator in the order [`Learner::update_on_libtorch`] draws it.
    fn update_on_cpu_path(&mut self, b: &Batch) -> Result<UpdateCore, AgentError> {
        // libtorch's few operations here run on this thread alone: its idle workers would
        // otherwise spin beside the kernels' threads on the same cores (what is left of that
        // spinning, from the rest of the loop, is 16% of `update-profile-cpu-path.json`).
        let _one = OneTorchThread::new();
        let n = self.shape.agents;
        let bs = b.obs.size()[1];
        let (batch, temps) = self.cpu_inputs(b)?;
        let y = self.cpu_target(&batch, &temps);
        let critics = host(self.opt_critic.flat());
        let (critic_value, grad, q_mean) = self.cpu.critic_step(&self.shape, &batch, &critics, &y);
        self.refuse_unless_finite(critic_value)?;
        self.opt_critic.step_with(&Tensor::from_slice(&grad));
        let critics = host(self.opt_critic.flat());
        let policy = host(self.opt_policy.flat());
        let (policy_loss, grad, [probs, logp_d, logp_c]) =
            self.cpu
                .policy_step(&self.shape, &batch, &policy, &critics, &temps, &self.mask);
        self.opt_policy.step_with(&Tensor::from_slice(&grad));
        let k = self.shape.options();
        let t = |v: &[f32]| Tensor::from_slice(v).view([n, bs, k]);
        Ok(UpdateCore {
            critic_value,
            policy_loss: Tensor::from(policy_loss as f32),
            q_taken_mean: Tensor::from(q_mean as f32),
            probs: t(&probs),
            logp_d: t(&logp_d),
            logp_c: t(&logp_c),
        })
    }

    /// What the CPU path reads before an update: the batch and the temperatures on the host.
    fn cpu_inputs(&self, b: &Batch) -> Result<(HostBatch, Temperatures), AgentError> {
        let temps = Temperatures {
            d: host(&self.log_alpha_d.exp()),
            c: host(&self.log_alpha_c.exp()),
        };
        Ok((HostBatch::new(b)?, temps))
    }

    /// The CPU path's target `y` (eq. 8), with the target policy (or the policy) and the
    /// target critics.
    fn cpu_target(&self, batch: &HostBatch, temps: &Temperatures) -> Vec<f32> {
        let policy = host(if self.cfg.target_policy {
            &self.target_pairs[0].1
        } else {
            self.opt_policy.flat()
        });
        let discount = self.cfg.gamma.powi(self.cfg.n_step as i32) as f32;
        self.cpu.target(
            &self.shape,
            batch,
            &policy,
            &host(&self.target_pairs[1].1),
            temps,
            discount,
            &self.mask,
        )
    }

    /// One update's critic and policy gradients both ways, from the same weights, batch and
    /// noise (torch's generator seeded with `seed` before each): `[(critic), (policy)]`, each
    /// `(libtorch's, the CPU path's)` laid out as the optimiser's flat buffer. The policy's
    /// gradient is taken against the critics after libtorch's critic step, as both paths take
    /// it. Leaves the learner one update on on libtorch's path. For the tests of
    /// `agents/tests/cpu_path.rs`, which need a process whose generator no other test draws
    /// from.
    #[doc(hidden)]
    pub fn gradients_both_ways(
        &mut self,
        b: &Batch,
        seed: i64,
    ) -> Result<PathGradients, AgentError> {
        let (batch, temps) = self.cpu_inputs(b)?;
        tch::manual_seed(seed);
        let y = self.cpu_target(&batch, &temps);
        let (_, cpu_critic, _) =
            self.cpu
                .critic_step(&self.shape, &batch, &host(self.opt_critic.flat()), &y);
        let policy_before = host(self.opt_policy.flat());
        tch::manual_seed(seed);
        self.update_on_libtorch(b)?;
        let grads = |prefixes: &[String]| -> Vec<f32> {
            prefixes
                .iter()
                .flat_map(|p| group(&self.vs, p))
                .flat_map(|(_, t)| {
                    let g = t.grad();
                    host(&if g.defined() { g } else { t.zeros_like() })
                })
                .collect()
        };
        let critics: Vec<String> = (0..self.cpu.twins).map(|i| format!("q{i}")).collect();
        let torch_critic = grads(&critics);
        let torch_policy = grads(&["policy".to_string()]);
        // The policy step's draws follow the target's.
        tch::manual_seed(seed);
        let _ = self.cpu_target(&batch, &temps);
        let (_, cpu_policy, _) = self.cpu.policy_step(
            &self.shape,
            &batch,
            &policy_before,
            &host(self.opt_critic.flat()),
            &temps,
            &self.mask,
        );
        Ok([(torch_critic, cpu_critic), (torch_policy, cpu_policy)])
    }

    /// The critic and policy steps through libtorch's autograd.
    fn update_on_libtorch(&mut self, b: &Batch) -> Result<UpdateCore, AgentError> {
        let bs = b.obs.size()[1];
        let (ad, ac) = self.alphas();
        let (ad_c, ac_c) = (ad.detach(), ac.detach());

        // Target y = r + gamma (1 - done) V-bar(o') (eq. 8 with eq. 4); with n-step returns r is
        // the n rewards' discounted sum, o' is n steps on and the discount gamma^n.
        let discount = self.cfg.gamma.powi(self.cfg.n_step as i32);
        let y = tch::no_grad(|| {
            let pol = if self.cfg.target_policy {
                &self.target_policy
            } else {
                &self.policy
            };
            let s = sample(&pol.forward(&b.next_obs), &self.mask, false);
            let q = Self::q_min(
                &self.target_critics,
                &b.next_obs,
                &s.action,
                &s.action,
                &s.option,
            );
            let v = Self::soft_value(&s, &q, &ad_c, &ac_c);
            let not_done = (b.terminal.ones_like() - &b.terminal).view([1, bs]);
            &b.reward + v * not_done * discount
        });

        // Critic: J_Q = 1/2 (Q(o, a^d, a^c) - y)^2, summed over agents and twins.
        let mut critic_loss = Tensor::from(0f32).to_device(self.device());
        // The last critic's mean Q of the actions taken (a statistic, read with the others).
        let mut q_taken_mean = Tensor::from(0f32).to_device(self.device());
        for c in &self.critics {
            let q = c.forward_taken(&b.obs, &b.action, &b.option);
            q_taken_mean = q.mean(Kind::Float).detach();
            critic_loss += ((q - &y).square() * 0.5)
                .mean_dim(1, false, Kind::Float)
                .sum(Kind::Float);
        }
        // Checked before any optimiser steps: an update on a minibatch that makes the loss not
        // finite changes nothing.
        let critic_value = critic_loss.double_value(&[]);
        self.refuse_unless_finite(critic_value)?;
        self.opt_critic.zero_grad();
        critic_loss.backward();
        self.opt_critic.step();

        // Policy (eq. 9): others' actions from the current policy without gradient, own with.
        // The critics are frozen meanwhile: the gradient flows through them to the actions, and
        // no weight gradient of theirs is computed.
        let s = sample(&self.policy.forward(&b.obs), &self.mask, false);
        let policy_loss = {
            let _frozen = Frozen::new(&self.critic_params, self.freeze_critics);
            let others = s.action.detach();
            let q = Self::q_min(&self.critics, &b.obs, &s.action, &others, &s.option);
            let policy_loss = (&s.probs * (&ad_c * &s.log_probs + &ac_c * &s.log_prob_c - q))
                .sum_dim_intlist(-1, false, Kind::Float)
                .mean_dim(1, false, Kind::Float)
                .sum(Kind::Float);
            self.opt_policy.zero_grad();
            policy_loss.backward();
            policy_loss
        };
        self.opt_policy.step();
        Ok(UpdateCore {
            critic_value,
            policy_loss: policy_loss.detach(),
            q_taken_mean,
            probs: s.probs.detach(),
            logp_d: s.log_probs.detach(),
            logp_c: s.log_prob_c.detach(),
        })
    }

    /// Every variable and optimiser moment, by name, and the optimiser step counts.
    pub fn state(&self) -> (Vec<(String, Tensor)>, [i64; 3]) {
        let mut out: Vec<(String, Tensor)> = {
            let mut v: Vec<(String, Tensor)> = self
                .vs
                .variables()
                .into_iter()
                .map(|(k, t)| (format!("var.{k}"), t))
                .collect();
            v.sort_by(|a, b| a.0.cmp(&b.0));
            v
        };
        for (name, opt) in [
            ("policy", &self.opt_policy),
            ("critic", &self.opt_critic),
            ("alpha", &self.opt_alpha),
        ] {
            out.extend(
                opt.state()
                    .into_iter()
                    .map(|(k, t)| (format!("adam.{name}.{k}"), t)),
            );
        }
        (
            out,
            [
                self.opt_policy.steps,
                self.opt_critic.steps,
                self.opt_alpha.steps,
            ],
        )
    }

    /// The first tensor of the learner's state holding a value that is not finite, by its name in
    /// [`Learner::state`] (`var.*` a variable, `adam.*` an optimiser's moment): what a checkpoint
    /// save would refuse. One sum of every variable and moment answers the common case with one
    /// read; only a sum that is not finite (a NaN or an infinity somewhere, or finite values
    /// summing past what a double holds) looks at each.
    pub fn first_non_finite(&self) -> Option<String> {
        let total = tch::no_grad(|| {
            let vars = self.vs.variables();
            let moments =
                [&self.opt_policy, &self.opt_critic, &self.opt_alpha].map(|o| o.moments_sum());
            vars.values()
                .map(|t| t.sum(tch::Kind::Double))
                .chain(moments)
                .reduce(|a, b| a + b)
        });
        if total.is_none_or(|t| t.double_value(&[]).is_finite()) {
            return None;
        }
        self.state()
            .0
            .into_iter()
            .find(|(_, t)| t.isfinite().logical_not().any().int64_value(&[]) != 0)
            .map(|(name, _)| name)
    }

    /// Fault injection for tests: fills the critic's optimiser's first moment with NaN, as a
    /// step on a gradient that was not finite would leave it.
    pub fn poison_moments(&mut self) {
        if let Some((_, m)) = self.opt_critic.state().into_iter().next() {
            tch::no_grad(|| {
                let _ = m.shallow_clone().fill_(f64::NAN);
            });
        }
    }

    /// Fault injection for tests: fills the policy's first variable with NaN, as a diverged
    /// update would leave it.
    pub fn poison_weights(&mut self) {
        let mut vars = group(&self.vs, "policy");
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        if let Some((_, t)) = vars.first_mut() {
            tch::no_grad(|| {
                let _ = t.fill_(f64::NAN);
            });
        }
    }

    /// Restores what [`Learner::state`] gave; shapes must match this learner's. A state without
    /// the slow average (a checkpoint from before `slow_average_tau`) starts it from the target
    /// policy, the nearest average it holds.
    pub fn load_state(
        &mut self,
        tensors: Vec<(String, Tensor)>,
        steps: [i64; 3],
        optimiser: bool,
    ) -> Result<(), AgentError> {
        let mut map: std::collections::HashMap<String, Tensor> = tensors.into_iter().collect();
        let bad = |m: String| AgentError::Checkpoint(m);
        let slow_prefix = format!("var.{SLOW_POLICY}.");
        if !map.keys().any(|k| k.starts_with(&slow_prefix)) {
            let from_target: Vec<(String, Tensor)> = map
                .iter()
                .filter_map(|(k, t)| {
                    k.strip_prefix("var.target_policy.")
                        .map(|rest| (format!("{slow_prefix}{rest}"), t.shallow_clone()))
                })
                .collect();
            map.extend(from_target);
        }
        tch::no_grad(|| -> Result<(), AgentError> {
            for (name, mut t) in self.vs.variables() {
                let key = format!("var.{name}");
                let src = map
                    .remove(&key)
                    .ok_or_else(|| bad(format!("variable {name} is missing")))?;
                if src.size() != t.size() {
                    return Err(bad(format!(
                        "variable {name} has shape {:?}, expected {:?}",
                        src.size(),
                        t.size()
                    )));
                }
                if src.isnan().any().int64_value(&[]) != 0 {
                    return Err(bad(format!("variable {name} holds NaN")));
                }
                t.copy_(&src.to_device(t.device()).to_kind(t.kind()));
            }
            Ok(())
        })?;
        if optimiser {
            for (name, opt, st) in [
                ("policy", &mut self.opt_policy, steps[0]),
                ("critic", &mut self.opt_critic, steps[1]),
                ("alpha", &mut self.opt_alpha, steps[2]),
            ] {
                let prefix = format!("adam.{name}.");
                opt.load_state(st, |k| {
                    map.get(&format!("{prefix}{k}")).map(|t| t.shallow_clone())
                })
                .map_err(bad)?;
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tiny(agents: i64, dims: Vec<i64>) -> Learner {
        tch::manual_seed(0);
        let cfg = SacConfig {
            hidden: 16,
            features: 8,
            attention: 4,
            batch_size: 8,
            ..SacConfig::default()
        };
        Learner::new(
            NetShape {
                agents,
                obs: 3,
                option_dims: dims,
                hidden: 0,
                features: 0,
                attention: 0,
            },
            cfg,
            Device::Cpu,
        )
        .unwrap()
    }

    fn batch(n: i64, b: i64, c: i64) -> Batch {
        let f = (Kind::Float, Device::Cpu);
        Batch {
            obs: Tensor::randn([n, b, 3], f),
            option: Tensor::zeros([n, b], (Kind::Int64, Device::Cpu)),
            action: Tensor::rand([n, b, c], f) * 2.0 - 1.0,
            reward: Tensor::randn([n, b], f),
            next_obs: Tensor::randn([n, b, 3], f),
            terminal: Tensor::zeros([b], f),
        }
    }

    #[test]
    fn targets_start_equal_and_move_by_tau() {
        // Every average, matched to its source by name (the flat buffers must line up).
        let mut sut = tiny(2, vec![1, 2]);
        let tau = sut.cfg.tau;
        let slow = sut.cfg.slow_average_tau;
        let averages = [
            ("q0", "target_q0", tau),
            ("q1", "target_q1", tau),
            ("policy", "target_policy", tau),
            ("policy", SLOW_POLICY, slow),
        ];
        let strip = |name: &str, prefix: &str| name[prefix.len() + 1..].to_string();
        let mut before = Vec::new();
        for (src, dst, _) in averages {
            let (p, t) = (group(&sut.vs, src), group(&sut.vs, dst));
            assert_eq!(p.len(), t.len());
            for ((na, a), (nb, b)) in p.iter().zip(&t) {
                assert_eq!(strip(na, src), strip(nb, dst));
                assert!(a.allclose(b, 0.0, 0.0, false), "{nb} starts as {na}");
            }
            before.push(t.iter().map(|(_, x)| x.detach().copy()).collect::<Vec<_>>());
        }
        sut.update(&batch(2, 8, 3)).unwrap();
        for ((src, dst, rate), before) in averages.into_iter().zip(&before) {
            let (p, t) = (group(&sut.vs, src), group(&sut.vs, dst));
            let mut moved = false;
            for (((na, a), (_, b)), old) in p.iter().zip(&t).zip(before) {
                let want = a * rate + old * (1.0 - rate);
                assert!(b.allclose(&want, 1e-6, 1e-7, false), "{dst} of {na}");
                moved |= !a.allclose(old, 0.0, 0.0, false);
            }
            // (Not every tensor: with two agents the attention weights are 1 and w_k, w_q get
            // no gradient.)
            assert!(moved, "{src} did not move");
        }
    }

    #[test]
    fn the_scheduled_learning_rate_falls_linearly_to_its_final_fraction_and_stays_there() {
        let constant = SacConfig::default();
        assert_eq!(Learner::scheduled_lr(&constant, 0), constant.lr);
        assert_eq!(Learner::scheduled_lr(&constant, 1_000_000), constant.lr);
        let cfg = SacConfig {
            lr: 1e-2,
            lr_decay_updates: 100,
            lr_final: 0.1,
            ..SacConfig::default()
        };
        let at = |u| Learner::scheduled_lr(&cfg, u);
        assert!((at(0) - 1e-2).abs() < 1e-15);
        assert!((at(50) - 5.5e-3).abs() < 1e-15);
        assert!((at(100) - 1e-3).abs() < 1e-15);
        assert!((at(10_000) - 1e-3).abs() < 1e-15);
        assert!((1..100).all(|u| at(u) < at(u - 1)), "falls at every update");
    }

    #[test]
    fn updates_step_every_optimiser_with_the_scheduled_learning_rate() {
        let mut sut = tiny(2, vec![1, 2]);
        sut.cfg.lr_decay_updates = 4;
        sut.cfg.lr_final = 0.25;
        let lr = sut.cfg.lr;
        let mut seen = Vec::new();
        for _ in 0..6 {
            sut.update(&batch(2, 8, 3)).unwrap();
            seen.push(sut.learning_rates());
        }
        let want = [1.0, 0.8125, 0.625, 0.4375, 0.25, 0.25].map(|f| f * lr);
        for (got, want) in seen.iter().zip(want) {
            for g in got {
                assert!((g - want).abs() < 1e-12, "{got:?} against {want}");
            }
        }

        // And the step itself has that size: Adam's first step moves each temperature by its
        // learning rate, here the final one.
        let mut late = tiny(2, vec![1, 2]);
        late.cfg.lr_decay_updates = 4;
        late.cfg.lr_final = 0.25;
        late.updates = 10;
        let before = late.log_alpha_c.detach().copy();
        late.update(&batch(2, 8, 3)).unwrap();
        let moved = (late.log_alpha_c.detach() - before).abs();
        let moved = Vec::<f64>::try_from(moved.to_kind(Kind::Double)).unwrap();
        for m in moved {
            assert!((m - 0.25 * lr).abs() < 1e-3 * lr, "moved {m}, lr {lr}");
        }
    }

    #[test]
    fn a_final_learning_rate_fraction_outside_0_1_is_refused() {
        for bad in [0.0, -0.5, 1.5, f64::NAN] {
            let cfg = SacConfig {
                lr_final: bad,
                ..SacConfig::default()
            };
            let err = cfg.validate().unwrap_err().to_string();
            assert!(err.contains("sac.lr_final"), "{err}");
        }
        let ok = SacConfig {
            lr_final: 1.0,
            lr_decay_updates: 10,
            ..SacConfig::default()
        };
        assert!(ok.validate().is_ok());
    }

    #[test]
    fn a_moment_of_adam_that_is_not_finite_is_found_by_the_check_the_learner_runs_after_each_update(
    ) {
        let mut sut = tiny(2, vec![1, 2]);
        assert_eq!(sut.first_non_finite(), None);
        sut.poison_moments();
        let name = sut.first_non_finite().expect("a NaN moment went unseen");
        assert!(name.starts_with("adam.critic."), "{name}");
        // And a variable, by its name in the state.
        let mut sut = tiny(2, vec![1, 2]);
        sut.poison_weights();
        let name = sut.first_non_finite().expect("a NaN variable went unseen");
        assert!(name.starts_with("var.policy"), "{name}");
    }

    #[test]
    fn an_update_whose_critic_loss_is_not_finite_changes_nothing_and_the_next_is_applied() {
        // On libtorch's path and on the CPU path (`sac.cpu_kernels`).
        for cpu_kernels in [false, true] {
            let mut sut = tiny(2, vec![1, 2]);
            sut.cfg.cpu_kernels = cpu_kernels;
            // Copies: the state's tensors are the live variables and moments.
            let snapshot = |sut: &Learner| {
                let (st, steps) = sut.state();
                let st: Vec<(String, Tensor)> =
                    st.into_iter().map(|(k, t)| (k, t.copy())).collect();
                (st, steps)
            };
            let (before, steps) = snapshot(&sut);
            let mut bad = batch(2, 8, 3);
            bad.reward = Tensor::full([2, 8], f64::INFINITY, (Kind::Float, Device::Cpu));
            let err = sut.update(&bad).unwrap_err();
            assert!(matches!(err, AgentError::UpdateRefused(_)), "{err}");
            let (after, steps_after) = snapshot(&sut);
            assert_eq!(steps, steps_after, "no optimiser stepped");
            for ((name, a), (_, b)) in before.iter().zip(&after) {
                assert!(a.equal(b), "{name} changed");
            }
            assert_eq!(sut.updates, 0);
            sut.update(&batch(2, 8, 3)).unwrap();
            assert_eq!(sut.updates, 1);
            // And the applied one moved the variables and the moments (the comparison can fail).
            let (applied, _) = snapshot(&sut);
            for name in [
                "var.policy.l1.w",
                "var.q0.g.w",
                "adam.critic.m.0",
                "adam.policy.v.0",
            ] {
                let find = |st: &[(String, Tensor)]| {
                    st.iter()
                        .find(|(k, _)| k == name)
                        .map(|(_, t)| t.shallow_clone())
                        .unwrap_or_else(|| panic!("{name} in the state"))
                };
                assert!(!find(&before).equal(&find(&applied)), "{name} did not move");
            }
        }
    }

    #[test]
    fn update_rejects_a_batch_of_the_wrong_shape() {
        let mut sut = tiny(2, vec![1, 2]);
        let mut b = batch(2, 8, 3);
        b.action = Tensor::zeros([2, 8, 5], (Kind::Float, Device::Cpu));
        assert!(matches!(sut.update(&b), Err(AgentError::Batch(_))));
    }

    #[test]
    fn an_acting_policy_loaded_from_the_learners_weights_acts_the_same() {
        use crate::policy::{ActingPolicy, Draw};
        let mut l = tiny(2, vec![1, 2]);
        l.update(&batch(2, 8, 3)).unwrap();
        let mut sut = ActingPolicy::new(l.shape().clone(), l.config(), Device::Cpu).unwrap();
        let obs = Tensor::randn([2, 5, 3], (Kind::Float, Device::Cpu));
        let (_, before) = sut.as_ref().act(&obs, Draw::Mean).unwrap();
        let (_, want) = l.policy().act(&obs, Draw::Mean).unwrap();
        assert!(
            !before.allclose(&want, 0.0, 0.0, false),
            "fresh weights differ"
        );
        sut.load_weights(7, &l.policy_weights().unwrap()).unwrap();
        assert_eq!(sut.version(), 7);
        let (_, got) = sut.as_ref().act(&obs, Draw::Mean).unwrap();
        assert!(got.allclose(&want, 0.0, 0.0, false));
    }

    #[test]
    fn bad_weights_leave_an_acting_policy_unchanged() {
        use crate::policy::{ActingPolicy, Draw};
        let l = tiny(2, vec![1, 2]);
        let mut sut = ActingPolicy::new(l.shape().clone(), l.config(), Device::Cpu).unwrap();
        sut.load_weights(1, &l.policy_weights().unwrap()).unwrap();
        let obs = Tensor::randn([2, 5, 3], (Kind::Float, Device::Cpu));
        let (_, before) = sut.as_ref().act(&obs, Draw::Mean).unwrap();
        let other = tiny(3, vec![1, 2]);
        for bad in [
            b"not a tensor file".to_vec(),
            other.policy_weights().unwrap(),
        ] {
            assert!(matches!(
                sut.load_weights(2, &bad),
                Err(AgentError::Weights(_))
            ));
        }
        assert_eq!(sut.version(), 1);
        let (_, after) = sut.as_ref().act(&obs, Draw::Mean).unwrap();
        assert!(after.allclose(&before, 0.0, 0.0, false));
    }

    #[test]
    fn state_round_trips_through_load_state() {
        use crate::policy::Draw;
        let mut a = tiny(2, vec![1, 2]);
        a.update(&batch(2, 8, 3)).unwrap();
        let (st, steps) = a.state();
        let mut b = tiny(2, vec![1, 2]);
        b.load_state(st, steps, true).unwrap();
        let obs = Tensor::randn([2, 4, 3], (Kind::Float, Device::Cpu));
        let (_, xa) = a.policy().act(&obs, Draw::Mean).unwrap();
        let (_, xb) = b.policy().act(&obs, Draw::Mean).unwrap();
        assert!(xa.allclose(&xb, 0.0, 0.0, false));
        assert_eq!(b.opt_critic.steps, 1);
    }

    #[test]
    fn seeded_draws_repeat_and_follow_the_policy() {
        use crate::policy::Draw;
        use rand::SeedableRng;
        use rand_chacha::ChaCha8Rng;
        let sut = tiny(2, vec![1, 2]);
        let obs = Tensor::randn([2, 4000, 3], (Kind::Float, Device::Cpu)) * 0.0 + 0.5;
        let draw = |seed: u64| {
            sut.policy()
                .act(&obs, Draw::Sample(&mut ChaCha8Rng::seed_from_u64(seed)))
                .unwrap()
        };
        let ((oa, aa), (ob, ab), (oc, _)) = (draw(1), draw(1), draw(2));
        assert!(oa.equal(&ob) && aa.allclose(&ab, 0.0, 0.0, false));
        assert!(!oa.equal(&oc), "another seed, other draws");
        assert!(aa.abs().max().double_value(&[]) < 1.0);
        // Every observation is the same, so the share of option 1 estimates pi^d(1 | o).
        let p1 = tch::no_grad(|| {
            sut.policy
                .forward(&obs.narrow(1, 0, 1))
                .logits
                .softmax(-1, Kind::Float)
                .select(-1, 1)
                .view([-1])
        });
        let share = oa.to_kind(Kind::Float).mean_dim(1, false, Kind::Float);
        for i in 0..2 {
            let (want, got) = (p1.double_value(&[i]), share.double_value(&[i]));
            assert!(
                (want - got).abs() < 0.03,
                "agent {i}: pi {want:.3}, drawn {got:.3}"
            );
        }
    }

    #[test]
    fn the_saved_weights_and_state_are_no_larger_than_their_tensors_alone_and_read_back_equal() {
        // The variables and moments are views of flat buffers: libtorch writes a buffer once,
        // with each view's offset, so nothing is saved twice and each tensor reads back whole.
        let mut l = tiny(2, vec![1, 2]);
        l.update(&batch(2, 8, 3)).unwrap();
        let save = |v: &[(String, Tensor)]| {
            let mut out = Vec::new();
            Tensor::save_multi_to_stream(v, &mut out).unwrap();
            out
        };
        let copied = |v: &[(String, Tensor)]| -> Vec<(String, Tensor)> {
            v.iter()
                .map(|(k, t)| (k.clone(), t.detach().copy()))
                .collect()
        };
        let policy: Vec<(String, Tensor)> = group(&l.vs, "policy")
            .into_iter()
            .map(|(k, t)| (k["policy".len() + 1..].to_string(), t))
            .collect();
        let weights = l.policy_weights().unwrap();
        assert!(weights.len() <= save(&copied(&policy)).len());
        let (state, _) = l.state();
        let bytes = save(&state);
        assert!(bytes.len() <= save(&copied(&state)).len());
        let back = Tensor::load_multi_from_stream(std::io::Cursor::new(bytes)).unwrap();
        let back: std::collections::HashMap<String, Tensor> = back.into_iter().collect();
        assert_eq!(back.len(), state.len());
        for (k, t) in &state {
            assert!(back[k].equal(t), "{k} read back otherwise");
        }
    }

    #[test]
    fn load_state_refuses_other_shapes() {
        let a = tiny(2, vec![1, 2]);
        let (st, steps) = a.state();
        let mut b = tiny(3, vec![1, 2]);
        assert!(matches!(
            b.load_state(st, steps, true),
            Err(AgentError::Checkpoint(_))
        ));
    }
}
