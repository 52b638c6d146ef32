//! The acting side of a learned method: the per-agent hybrid policy on its own, as an actor, the
//! planner and an evaluation hold it, with the one seeded way of drawing actions from it.
//!
//! - [`ActingPolicy`] owns its variables (a `VarStore` of the policy network only: no critics, no
//!   targets, no temperatures, no optimiser moments) and a version. It is filled from the bytes a
//!   learner broadcasts ([`ActingPolicy::load_weights`], made by
//!   [`crate::sac::Learner::policy_weights`]) or from a checkpoint's tensor file
//!   ([`ActingPolicy::from_checkpoint`], with the other loaders from disk in [`crate::export`]).
//! - [`PolicyRef`] is a borrowed view of a policy network, held by both the learner (its current
//!   policy) and [`ActingPolicy`]: the rollout ([`crate::rollout::VecEnv::step`]) and
//!   [`crate::rollout::evaluate`] take a `PolicyRef`, never the learner.
//! - [`Draw`]: every stochastic action comes from a ChaCha8 generator the caller seeds; libtorch's
//!   global generator is used only inside the learner's update (the reparameterised samples of
//!   eq. 9), never to act. The same generator state and weights give the same actions, whatever
//!   else uses libtorch meanwhile.
//!
//! Weights on the wire are `Tensor::save_multi_to_stream` bytes (libtorch's own serialisation)
//! of the policy variables named as in the network (`l1.w`, `l1.b`, ...), so a Python client can
//! read them with `torch.jit.load` too.

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use tch::nn::VarStore;
use tch::{Device, Kind, Tensor};

use crate::config::SacConfig;
use crate::error::AgentError;
use crate::nets::{NetShape, Policy};

/// How a policy chooses actions.
#[derive(Debug)]
pub enum Draw<'a> {
    /// A categorical draw of each agent's option and `tanh(mean + std * eps)`, all randomness
    /// from this generator.
    Sample(&'a mut ChaCha8Rng),
    /// The most likely option and `tanh(mean)`.
    Mean,
}

/// A borrowed policy network and the device it lives on.
#[derive(Debug, Clone, Copy)]
pub struct PolicyRef<'a> {
    net: &'a Policy,
    shape: &'a NetShape,
    device: Device,
}

impl<'a> PolicyRef<'a> {
    /// A view of `net`.
    pub fn new(net: &'a Policy, shape: &'a NetShape, device: Device) -> Self {
        Self { net, shape, device }
    }

    /// The network's shape.
    pub fn shape(&self) -> &NetShape {
        self.shape
    }

    /// The device of the network.
    pub fn device(&self) -> Device {
        self.device
    }

    /// Actions for `obs` (`[N, B, obs]`, any device): each agent's option `[N, B]` (int64) and every
    /// option's squashed continuous action `[N, B, C]`, both on the policy's device.
    pub fn act(&self, obs: &Tensor, draw: Draw<'_>) -> Result<(Tensor, Tensor), AgentError> {
        let want = [self.shape.agents, self.shape.obs];
        let size = obs.size();
        if size.len() != 3 || size[0] != want[0] || size[2] != want[1] {
            return Err(AgentError::Batch(format!(
                "observations have shape {size:?}, expected [{}, B, {}]",
                want[0], want[1]
            )));
        }
        tch::no_grad(|| {
            let out = self.net.forward(&obs.to_device(self.device));
            match draw {
                Draw::Mean => Ok((out.logits.argmax(-1, false), out.mean.tanh())),
                Draw::Sample(rng) => {
                    let probs = out.logits.softmax(-1, Kind::Float).to_device(Device::Cpu);
                    let psize = probs.size();
                    let k = psize[2] as usize;
                    let p = Vec::<f32>::try_from(probs.contiguous().view([-1]))?;
                    let options: Vec<i64> = p
                        .chunks(k.max(1))
                        .map(|row| {
                            let u: f32 = rng.random();
                            let mut acc = 0.0;
                            row.iter()
                                .position(|&q| {
                                    acc += q;
                                    u < acc
                                })
                                .unwrap_or(k - 1) as i64
                        })
                        .collect();
                    let msize = out.mean.size();
                    let eps: Vec<f32> = (0..msize.iter().product::<i64>())
                        .map(|_| rng.sample(StandardNormal))
                        .collect();
                    let eps = Tensor::from_slice(&eps)
                        .view(msize.as_slice())
                        .to_device(self.device);
                    let action = (&out.mean + out.log_std.exp() * eps).tanh();
                    let option = Tensor::from_slice(&options)
                        .view([psize[0], psize[1]])
                        .to_device(self.device);
                    Ok((option, action))
                }
            }
        })
    }
}

/// A policy network with its own variables and the version of the weights it holds.
#[derive(Debug)]
pub struct ActingPolicy {
    vs: VarStore,
    net: Policy,
    shape: NetShape,
    version: u64,
}

impl ActingPolicy {
    /// A policy of `shape` with the widths of `cfg`, freshly initialised (version 0) from libtorch's
    /// global seed; load weights before acting on them.
    pub fn new(shape: NetShape, cfg: &SacConfig, device: Device) -> Result<Self, AgentError> {
        cfg.validate()?;
        let mut shape = shape;
        shape.hidden = cfg.hidden;
        shape.features = cfg.features;
        shape.attention = cfg.attention;
        let vs = VarStore::new(device);
        let net = Policy::new(&vs.root(), &shape);
        for (_, t) in vs.variables() {
            let _ = t.set_requires_grad(false);
        }
        Ok(Self {
            vs,
            net,
            shape,
            version: 0,
        })
    }

    /// Another policy with the same network, weights and version, on variables of its own: what
    /// lets a planner plan several requests at once. Its variables are made by copying, but
    /// making them draws their initial values from libtorch's global generator first, as
    /// [`ActingPolicy::new`] does: make copies before anything else in the process depends on
    /// that generator.
    pub fn try_clone(&self) -> Result<Self, AgentError> {
        let vs = VarStore::new(self.vs.device());
        let net = Policy::new(&vs.root(), &self.shape);
        for (_, t) in vs.variables() {
            let _ = t.set_requires_grad(false);
        }
        let mut copy = Self {
            vs,
            net,
            shape: self.shape.clone(),
            version: 0,
        };
        let tensors: Vec<(String, Tensor)> = self.vs.variables().into_iter().collect();
        copy.load_named(self.version, tensors, "")?;
        Ok(copy)
    }

    /// The view the rollout takes.
    pub fn as_ref(&self) -> PolicyRef<'_> {
        PolicyRef::new(&self.net, &self.shape, self.vs.device())
    }

    /// The version of the weights held (0: none loaded).
    pub fn version(&self) -> u64 {
        self.version
    }

    /// The network's shape.
    pub fn shape(&self) -> &NetShape {
        &self.shape
    }

    /// Replaces the weights with `bytes` (from [`crate::sac::Learner::policy_weights`]) and sets
    /// the version. Every variable must be present with its shape and finite; on any error the
    /// policy keeps its previous weights and version.
    pub fn load_weights(&mut self, version: u64, bytes: &[u8]) -> Result<(), AgentError> {
        let tensors = Tensor::load_multi_from_stream(std::io::Cursor::new(bytes))
            .map_err(|e| AgentError::Weights(format!("unreadable weights: {e}")))?;
        self.load_named(version, tensors, "")
    }

    /// Loads the variables of `tensors` named `prefix` + a variable name (every variable, its
    /// shape, finite) and sets the version; on any error nothing changes.
    pub(crate) fn load_named(
        &mut self,
        version: u64,
        tensors: Vec<(String, Tensor)>,
        prefix: &str,
    ) -> Result<(), AgentError> {
        let map: std::collections::HashMap<String, Tensor> = tensors
            .into_iter()
            .filter_map(|(k, t)| k.strip_prefix(prefix).map(|k| (k.to_string(), t)))
            .collect();
        let vars = self.vs.variables();
        // Check everything before copying anything, so a bad message changes nothing.
        for (name, t) in &vars {
            let src = map
                .get(name)
                .ok_or_else(|| AgentError::Weights(format!("variable {name} is missing")))?;
            if src.size() != t.size() {
                return Err(AgentError::Weights(format!(
                    "variable {name} has shape {:?}, expected {:?}",
                    src.size(),
                    t.size()
                )));
            }
            if src.isfinite().logical_not().any().int64_value(&[]) != 0 {
                return Err(AgentError::Weights(format!(
                    "variable {name} holds NaN or infinity"
                )));
            }
        }
        if map.len() != vars.len() {
            let extra: Vec<&String> = map.keys().filter(|k| !vars.contains_key(*k)).collect();
            return Err(AgentError::Weights(format!(
                "unknown variables {extra:?}: the weights are of another network"
            )));
        }
        tch::no_grad(|| {
            for (name, mut t) in vars {
                t.copy_(&map[&name].to_device(t.device()).to_kind(t.kind()));
            }
        });
        self.version = version;
        Ok(())
    }
}

/// Serialises the variables of `net` (named without prefix) for [`ActingPolicy::load_weights`].
pub(crate) fn weights_bytes(named: &[(String, Tensor)]) -> Result<Vec<u8>, AgentError> {
    let mut out = Vec::new();
    let cpu: Vec<(String, Tensor)> = named
        .iter()
        .map(|(k, t)| (k.clone(), t.detach().to_device(Device::Cpu)))
        .collect();
    Tensor::save_multi_to_stream(&cpu, &mut out)?;
    Ok(out)
}
