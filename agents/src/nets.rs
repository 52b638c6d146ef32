//! The networks of Hybrid-MASAC (section 3.2, Fig. 2): per-agent hybrid policies and the attention
//! critic, written for `N` agents at once.
//!
//! Every per-agent layer is a [`MultiLinear`]: `N` independent weight matrices applied with one
//! batched matrix product, so the six legs' networks cost one kernel call, not six, and each leg
//! still has parameters of its own (`phi_i`, `theta_i`). Tensors are laid out `[N, B, ...]`.
//!
//! # The policy (eq. 1-3)
//! `pi_i(a^d, a^c | o_i) = pi^d_i(a^d | o_i) pi^c_i(a^c | o_i, a^d)`: a categorical over `K` options
//! (K = 2 phases for Hybrid-MASAC; K = 1 for the purely continuous baselines) and, for each option
//! `k`, a diagonal Gaussian over that option's continuous action, squashed by `tanh` into `[-1, 1]`.
//! Option `k` owns the slice `dims(k)` of one continuous vector of `C = sum_k C_k` numbers (swing:
//! `Delta r_F`, 3; support: `<Delta r_B, Delta theta_B>`, 5). One sample draws every option's
//! continuous action; the executed action uses the chosen option's slice.
//!
//! # The critic (eq. 5-7)
//! `Q_i(o, ., a^c) = f_i(g_i(o_i, ., a^c_i), v_i)`, one value per own option `k` (the `.`):
//! - `g_i` one fully connected layer (ReLU) of `[o_i, onehot(k), a^c_i]` to `E` features;
//! - `v_i = sum_{j != i} alpha_ij g_j(o_j, a^d_j, a^c_j)`, the other agents encoded with the option
//!   they took (from the buffer, or sampled from the policy);
//! - `alpha_ij = softmax_{j != i}(beta_ij)`, `beta_ij = (W_k g_i)^T (W_q g_j) / sqrt(A)` (eq. 7; the
//!   `1/sqrt(A)` scale is ours, as in Iqbal and Sha's attention critic);
//! - `f_i` two fully connected layers of `[g_i, v_i]` to a scalar.
//!
//! `W_k`, `W_q` are shared by the agents (as in the attention critic of [29]); `g_i`, `f_i` are per
//! agent. With one agent (SAC-Free, SAC-Tripod, HFG-DRL) `v_i = 0` and the critic is an MLP.

use tch::nn::{self, Init};
use tch::{Kind, Tensor};

/// `log_std` of the Gaussians is clamped to this range.
pub const LOG_STD_RANGE: (f64, f64) = (-5.0, 2.0);

/// `N` independent linear layers applied at once: `y[n] = x[n] W[n] + b[n]`.
#[derive(Debug)]
pub struct MultiLinear {
    /// `[N, in, out]`.
    pub w: Tensor,
    /// `[N, 1, out]`.
    pub b: Tensor,
}

impl MultiLinear {
    /// PyTorch's default initialisation, `U(-1/sqrt(in), 1/sqrt(in))`, per agent.
    pub fn new(p: &nn::Path, n: i64, inputs: i64, outputs: i64) -> Self {
        let bound = 1.0 / (inputs as f64).sqrt();
        let init = Init::Uniform {
            lo: -bound,
            up: bound,
        };
        Self::with_init(p, n, inputs, outputs, init)
    }

    /// The same shapes with every weight and bias zero: draws nothing from libtorch's
    /// generator, for copies that are filled from another network.
    pub fn zeroed(p: &nn::Path, n: i64, inputs: i64, outputs: i64) -> Self {
        Self::with_init(p, n, inputs, outputs, Init::Const(0.0))
    }

    fn with_init(p: &nn::Path, n: i64, inputs: i64, outputs: i64, init: Init) -> Self {
        Self {
            w: p.var("w", &[n, inputs, outputs], init),
            b: p.var("b", &[n, 1, outputs], init),
        }
    }

    /// `x`: `[N, B, in]` to `[N, B, out]`, the bias added inside the batched product
    /// (`baddbmm`: one kernel, no separate add and its temporary). Other ranks broadcast as
    /// `matmul` does.
    pub fn forward(&self, x: &Tensor) -> Tensor {
        if x.dim() == 3 {
            self.b.baddbmm(x, &self.w, 1.0, 1.0)
        } else {
            x.matmul(&self.w) + &self.b
        }
    }
}

/// Shapes shared by the policy and the critic.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct NetShape {
    /// Agents `N`.
    pub agents: i64,
    /// Observation length per agent.
    pub obs: i64,
    /// Continuous length of each option (`C_k`); the number of options is `K`.
    pub option_dims: Vec<i64>,
    /// Hidden width of the policy and of `f_i`.
    pub hidden: i64,
    /// Feature width `E` of `g_i`.
    pub features: i64,
    /// Width `A` of the attention keys and queries.
    pub attention: i64,
}

impl NetShape {
    /// Options `K`.
    pub fn options(&self) -> i64 {
        self.option_dims.len() as i64
    }

    /// Continuous length `C` of all options together.
    pub fn continuous(&self) -> i64 {
        self.option_dims.iter().sum()
    }

    /// `[C, K]` with 1 where dimension `c` belongs to option `k`: `logp_dims.matmul(mask)` gives
    /// each option's log-probability.
    pub fn option_mask(&self) -> Tensor {
        let (c, k) = (self.continuous(), self.options());
        let mut m = vec![0f32; (c * k) as usize];
        let mut start = 0;
        for (opt, &d) in self.option_dims.iter().enumerate() {
            for dim in start..start + d {
                m[(dim * k) as usize + opt] = 1.0;
            }
            start += d;
        }
        Tensor::from_slice(&m).view([c, k])
    }
}

/// What the policy network outputs for a batch of observations.
#[derive(Debug)]
pub struct PolicyOut {
    /// `[N, B, K]` unnormalised log-probabilities of the options.
    pub logits: Tensor,
    /// `[N, B, C]` Gaussian means (before `tanh`).
    pub mean: Tensor,
    /// `[N, B, C]` clamped log standard deviations.
    pub log_std: Tensor,
}

/// Per-agent hybrid policies: `obs -> H -> H -> (logits, mean, log_std)`, ReLU.
#[derive(Debug)]
pub struct Policy {
    l1: MultiLinear,
    l2: MultiLinear,
    logits: MultiLinear,
    mean: MultiLinear,
    log_std: MultiLinear,
}

impl Policy {
    /// Variables under `p`.
    pub fn new(p: &nn::Path, s: &NetShape) -> Self {
        Self::build(p, s, MultiLinear::new)
    }

    /// Variables under `p`, all zero ([`MultiLinear::zeroed`]: no draw from libtorch's
    /// generator, so adding such a copy changes no other network's initialisation).
    pub fn zeroed(p: &nn::Path, s: &NetShape) -> Self {
        Self::build(p, s, MultiLinear::zeroed)
    }

    fn build(
        p: &nn::Path,
        s: &NetShape,
        layer: fn(&nn::Path, i64, i64, i64) -> MultiLinear,
    ) -> Self {
        let (n, h, c) = (s.agents, s.hidden, s.continuous());
        Self {
            l1: layer(&(p / "l1"), n, s.obs, h),
            l2: layer(&(p / "l2"), n, h, h),
            logits: layer(&(p / "logits"), n, h, s.options()),
            mean: layer(&(p / "mean"), n, h, c),
            log_std: layer(&(p / "log_std"), n, h, c),
        }
    }

    /// `obs`: `[N, B, obs]`.
    pub fn forward(&self, obs: &Tensor) -> PolicyOut {
        let h = self.l1.forward(obs).relu();
        let h = self.l2.forward(&h).relu();
        PolicyOut {
            logits: self.logits.forward(&h),
            mean: self.mean.forward(&h),
            log_std: self
                .log_std
                .forward(&h)
                .clamp(LOG_STD_RANGE.0, LOG_STD_RANGE.1),
        }
    }
}

/// A draw from the hybrid policy, with what the losses need.
#[derive(Debug)]
pub struct PolicySample {
    /// `[N, B, K]` `pi^d(k | o)`.
    pub probs: Tensor,
    /// `[N, B, K]` `log pi^d(k | o)`.
    pub log_probs: Tensor,
    /// `[N, B]` (int64) the option drawn (or the most likely one).
    pub option: Tensor,
    /// `[N, B, C]` squashed continuous actions in `(-1, 1)` for every option.
    pub action: Tensor,
    /// `[N, B, K]` `log pi^c(a^c_k | o, k)`, with the `tanh` correction.
    pub log_prob_c: Tensor,
    /// `[N, B, C]` the Gaussian draws before the squash, `action = tanh(u)` (the CPU path's
    /// backward pass reads them).
    pub u: Tensor,
}

/// `log N(u; mean, std)` per dimension, plus the change of variables `a = tanh(u)`:
/// `log pi(a) = log N(u) - log(1 - tanh(u)^2)`, with the stable form
/// `log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u))`.
pub fn squashed_gaussian_log_prob(u: &Tensor, mean: &Tensor, log_std: &Tensor) -> Tensor {
    let z = (u - mean) / log_std.exp();
    let gauss = z.square() * -0.5 - log_std - 0.5 * (2.0 * std::f64::consts::PI).ln();
    let correction = (-u - (u * -2.0).softplus() + std::f64::consts::LN_2) * 2.0;
    gauss - correction
}

/// Draws from the policy. `deterministic`: the most likely option and `tanh(mean)` (evaluation);
/// otherwise a categorical draw and the reparameterised `tanh(mean + std * eps)`, differentiable in
/// the policy parameters through `action` and `log_prob_c` (eq. 9).
pub fn sample(out: &PolicyOut, mask: &Tensor, deterministic: bool) -> PolicySample {
    let log_probs = out.logits.log_softmax(-1, Kind::Float);
    let probs = log_probs.exp();
    let k = probs.size()[2];
    let u = if deterministic {
        out.mean.shallow_clone()
    } else {
        &out.mean + out.log_std.exp() * out.mean.randn_like()
    };
    let action = u.tanh();
    let log_prob_c = squashed_gaussian_log_prob(&u, &out.mean, &out.log_std).matmul(mask);
    let option = if deterministic {
        probs.argmax(-1, false)
    } else {
        let size = probs.size();
        probs
            .detach()
            .view([-1, k])
            .multinomial(1, true)
            .view([size[0], size[1]])
    };
    PolicySample {
        probs,
        log_probs,
        option,
        action,
        log_prob_c,
        u,
    }
}

/// The attention critic of eq. 5-7 for `N` agents.
#[derive(Debug)]
pub struct Critic {
    g: MultiLinear,
    w_k: Tensor,
    w_q: Tensor,
    f1: MultiLinear,
    f2: MultiLinear,
    shape: NetShape,
    /// `[K, C]`: option `k`'s continuous dimensions, when the critic masks the others.
    option_rows: Option<Tensor>,
}

/// The critic's values and, for inspection, its attention weights.
#[derive(Debug)]
pub struct CriticOut {
    /// `[N, B, K]` `Q_i(o, k, a^c)` for each own option `k`.
    pub q: Tensor,
    /// `[N, K, B, N]` `alpha_ij` for each own option (zero on `j = i`); `None` for one agent.
    pub attention: Option<Tensor>,
}

impl Critic {
    /// Variables under `p`. `masked`: an agent's continuous action enters `g_i` only in the
    /// dimensions of the option it takes (own option `k`, or the option the others took).
    pub fn new(p: &nn::Path, s: &NetShape, masked: bool) -> Self {
        let (n, e, a) = (s.agents, s.features, s.attention);
        let input = s.obs + s.options() + s.continuous();
        let bound = 1.0 / (e as f64).sqrt();
        let init = Init::Uniform {
            lo: -bound,
            up: bound,
        };
        Self {
            g: MultiLinear::new(&(p / "g"), n, input, e),
            w_k: p.var("w_k", &[e, a], init),
            w_q: p.var("w_q", &[e, a], init),
            f1: MultiLinear::new(&(p / "f1"), n, 2 * e, s.hidden),
            f2: MultiLinear::new(&(p / "f2"), n, s.hidden, 1),
            shape: s.clone(),
            option_rows: masked.then(|| s.option_mask().to_device(p.device()).tr()),
        }
    }

    /// `Q_i(o, ., a^c)`. `own`: each agent's continuous action as seen by its own `g_i` (the policy
    /// loss passes it with gradients); `others`/`others_option`: the actions the other agents are
    /// encoded with. Shapes `[N, B, obs]`, `[N, B, C]`, `[N, B, C]`, `[N, B]` (int64).
    pub fn forward(
        &self,
        obs: &Tensor,
        own: &Tensor,
        others: &Tensor,
        others_option: &Tensor,
    ) -> CriticOut {
        let s = &self.shape;
        let (n, k, e) = (s.agents, s.options(), s.features);
        let b = obs.size()[1];
        // Own encodings for every option k: [N, K*B, in], option-major.
        let eye = Tensor::eye(k, (Kind::Float, obs.device()));
        let c = s.continuous();
        let own_k = match &self.option_rows {
            Some(rows) => own.unsqueeze(1) * rows.view([1, k, 1, c]),
            None => own.unsqueeze(1).expand([n, k, b, c], false),
        };
        let own_in = Tensor::cat(
            &[
                obs.unsqueeze(1).expand([n, k, b, s.obs], false),
                eye.view([1, k, 1, k]).expand([n, k, b, k], false),
                own_k,
            ],
            -1,
        )
        .reshape([n, k * b, -1]);
        let g_own = self.g.forward(&own_in).relu().view([n, k, b, e]);
        let (v, attention) = if n > 1 {
            let g_other = self.encode_taken(obs, others, others_option);
            let (v, alpha) = self.attend(&g_own, &g_other);
            (v, Some(alpha))
        } else {
            (g_own.zeros_like(), None)
        };
        let q = self.head(&g_own, &v).view([n, k, b]).permute([0, 2, 1]);
        CriticOut { q, attention }
    }

    /// `Q_i(o, a^d_i, a^c)` for the option each agent took only, `[N, B]`: what the critic
    /// loss (eq. 5) needs. Equal to `forward(obs, action, action, option).q` gathered at
    /// `option`, at about half the cost: an agent's own encoding of the option it took is the
    /// encoding the others see of it, so `g` runs once over `B` rows (not `K B + B`) and `f`
    /// over `B` rows (not `K B`).
    pub fn forward_taken(&self, obs: &Tensor, action: &Tensor, option: &Tensor) -> Tensor {
        let s = &self.shape;
        let (n, e) = (s.agents, s.features);
        let b = obs.size()[1];
        let g = self.encode_taken(obs, action, option); // [N, B, E]
        let g_own = g.view([n, 1, b, e]);
        let v = if n > 1 {
            self.attend(&g_own, &g).0
        } else {
            g_own.zeros_like()
        };
        self.head(&g_own, &v).view([n, b])
    }

    /// `g_i(o_i, a^d_i, a^c_i)` with the option each agent took, `[N, B, E]`.
    fn encode_taken(&self, obs: &Tensor, action: &Tensor, option: &Tensor) -> Tensor {
        let onehot = option.one_hot(self.shape.options()).to_kind(Kind::Float);
        let action = match &self.option_rows {
            Some(rows) => action * onehot.matmul(rows),
            None => action.shallow_clone(),
        };
        self.g
            .forward(&Tensor::cat(&[obs, &onehot, &action], -1))
            .relu()
    }

    /// `v_i` for each own encoding `g_own` `[N, K, B, E]` (`K` own options, or 1) over the
    /// others' encodings `g_other` `[N, B, E]`; also `alpha` `[N, K, B, N]`.
    fn attend(&self, g_own: &Tensor, g_other: &Tensor) -> (Tensor, Tensor) {
        let n = self.shape.agents;
        let query = g_own.matmul(&self.w_k); // [N, K, B, A]
        let key = g_other.matmul(&self.w_q); // [N, B, A]
        let beta = Tensor::einsum("ikba,jba->ikbj", &[&query, &key], None::<i64>)
            / (self.shape.attention as f64).sqrt();
        let self_mask = Tensor::eye(n, (Kind::Float, g_own.device())).view([n, 1, 1, n]) * -1e9;
        let alpha = (beta + self_mask).softmax(-1, Kind::Float);
        let v = Tensor::einsum("ikbj,jbe->ikbe", &[&alpha, g_other], None::<i64>);
        (v, alpha)
    }

    /// `f_i(g_i, v_i)`: `[N, K, B, E]` twice to `[N, K B, 1]`.
    fn head(&self, g_own: &Tensor, v: &Tensor) -> Tensor {
        let s = &self.shape;
        let size = g_own.size();
        let h = Tensor::cat(&[g_own, v], -1).view([s.agents, size[1] * size[2], 2 * s.features]);
        self.f2.forward(&self.f1.forward(&h).relu())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    #[test]
    fn multi_linear_applies_each_agents_layer_and_its_bias_gradient_sums_over_the_batch() {
        tch::manual_seed(3);
        let vs = tch::nn::VarStore::new(tch::Device::Cpu);
        let sut = MultiLinear::new(&(vs.root() / "l"), 2, 3, 4);
        let x = Tensor::randn([2, 5, 3], (Kind::Float, tch::Device::Cpu));
        let y = sut.forward(&x);
        for agent in 0..2 {
            let want = x.get(agent).mm(&sut.w.get(agent)) + sut.b.get(agent);
            assert!(y.get(agent).allclose(&want, 1e-5, 1e-6, false));
        }
        y.sum(Kind::Float).backward();
        let db = sut.b.grad();
        assert_eq!(db.size(), vec![2, 1, 4]);
        assert!(db.allclose(
            &Tensor::full([2, 1, 4], 5.0, (Kind::Float, tch::Device::Cpu)),
            0.0,
            0.0,
            false
        ));
    }

    fn shape(n: i64) -> NetShape {
        NetShape {
            agents: n,
            obs: 4,
            option_dims: vec![3, 5],
            hidden: 16,
            features: 8,
            attention: 4,
        }
    }

    #[test]
    fn option_mask_assigns_each_dimension_to_its_option() {
        let m = shape(2).option_mask();
        assert_eq!(m.size(), vec![8, 2]);
        let col0: Vec<f32> = Vec::try_from(m.select(1, 0)).unwrap();
        assert_eq!(col0, vec![1., 1., 1., 0., 0., 0., 0., 0.]);
        let sum: f64 = m.sum(Kind::Float).double_value(&[]);
        assert_relative_eq!(sum, 8.0);
    }

    #[test]
    fn squashed_log_prob_matches_the_closed_form() {
        // One dimension: log N(u; m, s) - log(1 - tanh(u)^2), computed by hand.
        let (u, m, ls) = (0.7f64, 0.2f64, -0.3f64);
        let s = ls.exp();
        let want = -0.5 * ((u - m) / s).powi(2)
            - ls
            - 0.5 * (2.0 * std::f64::consts::PI).ln()
            - (1.0 - u.tanh().powi(2)).ln();
        let t = |v: f64| Tensor::from_slice(&[v]).to_kind(Kind::Double);
        let got = squashed_gaussian_log_prob(&t(u), &t(m), &t(ls)).double_value(&[0]);
        assert_relative_eq!(got, want, epsilon = 1e-10);
    }

    #[test]
    fn squashed_density_integrates_to_one() {
        // Numeric integration of exp(log pi(a)) over a in (-1, 1), by the substitution a = tanh(u).
        let (m, ls) = (0.4f64, -0.5f64);
        let n = 20_001;
        let a: Vec<f64> = (0..n)
            .map(|i| -1.0 + 2.0 * (i as f64 + 0.5) / n as f64)
            .collect();
        let at = Tensor::from_slice(&a);
        let u = at.atanh();
        let lp = squashed_gaussian_log_prob(&u, &u.full_like(m), &u.full_like(ls));
        let integral = lp.exp().sum(Kind::Double).double_value(&[]) * 2.0 / n as f64;
        assert_relative_eq!(integral, 1.0, epsilon = 1e-3);
    }

    #[test]
    fn categorical_log_probs_and_entropy_match_their_definitions() {
        let vs = nn::VarStore::new(tch::Device::Cpu);
        let s = shape(1);
        let logits = Tensor::from_slice(&[0.3f32, -1.1]).view([1, 1, 2]);
        let out = PolicyOut {
            logits,
            mean: Tensor::zeros([1, 1, 8], (Kind::Float, tch::Device::Cpu)),
            log_std: Tensor::zeros([1, 1, 8], (Kind::Float, tch::Device::Cpu)),
        };
        let smp = sample(&out, &s.option_mask(), true);
        let p0 = 1.0 / (1.0 + (-1.4f64).exp());
        let probs: Vec<f32> = Vec::try_from(smp.probs.view([-1])).unwrap();
        assert_relative_eq!(probs[0] as f64, p0, epsilon = 1e-6);
        let entropy = -(&smp.probs * &smp.log_probs)
            .sum(Kind::Float)
            .double_value(&[]);
        let want = -(p0 * p0.ln() + (1.0 - p0) * (1.0 - p0).ln());
        assert_relative_eq!(entropy, want, epsilon = 1e-6);
        assert_eq!(smp.option.int64_value(&[0, 0]), 0);
        drop(vs);
    }

    #[test]
    fn gaussian_entropy_estimate_matches_the_closed_form() {
        // Without the squash, -E[log N] = sum 0.5 ln(2 pi e s^2); check the Monte Carlo estimate of
        // the squashed policy minus its correction term agrees.
        tch::manual_seed(3);
        let ls = -0.7f64;
        let n = 200_000;
        let mean = Tensor::zeros([n], (Kind::Double, tch::Device::Cpu));
        let log_std = mean.full_like(ls);
        let u = &mean + log_std.exp() * mean.randn_like();
        let lp = squashed_gaussian_log_prob(&u, &mean, &log_std);
        let correction = (-&u - (&u * -2.0).softplus() + std::f64::consts::LN_2) * 2.0;
        let gauss_entropy = -(lp + correction).mean(Kind::Double).double_value(&[]);
        let want = 0.5 * (2.0 * std::f64::consts::PI * std::f64::consts::E).ln() + ls;
        assert_relative_eq!(gauss_entropy, want, epsilon = 1e-2);
    }

    #[test]
    fn attention_weights_sum_to_one_over_the_other_agents() {
        tch::manual_seed(1);
        let vs = nn::VarStore::new(tch::Device::Cpu);
        let s = shape(6);
        let sut = Critic::new(&vs.root(), &s, true);
        let obs = Tensor::randn([6, 5, 4], (Kind::Float, tch::Device::Cpu));
        let a = Tensor::rand([6, 5, 8], (Kind::Float, tch::Device::Cpu));
        let d = Tensor::zeros([6, 5], (Kind::Int64, tch::Device::Cpu));
        let out = sut.forward(&obs, &a, &a, &d);
        assert_eq!(out.q.size(), vec![6, 5, 2]);
        let alpha = out.attention.unwrap();
        let sums = alpha.sum_dim_intlist(-1, false, Kind::Float);
        let err = (sums - 1.0).abs().max().double_value(&[]);
        assert!(err < 1e-5, "weights do not sum to one: {err}");
        let diag = alpha.diagonal(0, 0, 3); // [K, B, N] entries alpha_ii
        assert!(diag.abs().max().double_value(&[]) < 1e-6);
    }

    #[test]
    fn a_masked_critic_ignores_the_dimensions_of_options_not_taken() {
        let vs = nn::VarStore::new(tch::Device::Cpu);
        let s = shape(3);
        let masked = Critic::new(&(vs.root() / "m"), &s, true);
        let plain = Critic::new(&(vs.root() / "p"), &s, false);
        let f = (Kind::Float, tch::Device::Cpu);
        let obs = Tensor::randn([3, 5, 4], f);
        let a = Tensor::rand([3, 5, 8], f);
        // Option 0 owns dimensions 0..3, option 1 owns 3..8. Everyone took option 1; change the
        // numbers of option 0 (unused by every agent) and Q for own option 1 must not move.
        let took = Tensor::ones([3, 5], (Kind::Int64, tch::Device::Cpu));
        let b = a.copy();
        b.narrow(2, 0, 3).copy_(&Tensor::rand([3, 5, 3], f));
        let q = |c: &Critic, x: &Tensor| c.forward(&obs, x, x, &took).q.select(2, 1);
        let moved = |c: &Critic| (q(c, &a) - q(c, &b)).abs().max().double_value(&[]);
        assert!(moved(&masked) < 1e-6);
        assert!(
            moved(&plain) > 1e-4,
            "without the mask the unused numbers count"
        );
    }

    #[test]
    fn forward_taken_equals_the_full_forward_at_the_option_taken() {
        tch::manual_seed(5);
        let f = (Kind::Float, tch::Device::Cpu);
        for (agents, masked) in [(6, true), (6, false), (1, true)] {
            let vs = nn::VarStore::new(tch::Device::Cpu);
            let s = shape(agents);
            let sut = Critic::new(&vs.root(), &s, masked);
            let obs = Tensor::randn([agents, 7, 4], f);
            let a = Tensor::rand([agents, 7, 8], f) * 2.0 - 1.0;
            let took = Tensor::randint(2, [agents, 7], (Kind::Int64, tch::Device::Cpu));
            let full = sut
                .forward(&obs, &a, &a, &took)
                .q
                .gather(-1, &took.unsqueeze(-1), false)
                .squeeze_dim(-1);
            let got = sut.forward_taken(&obs, &a, &took);
            assert_eq!(got.size(), vec![agents, 7]);
            let err = (&got - &full).abs().max().double_value(&[]);
            assert!(err < 1e-5, "{agents} agents, masked {masked}: {err}");
            // And the gradients of the weights agree.
            let grads = |q: Tensor| {
                vs.variables().values().for_each(|v| {
                    let mut v = v.shallow_clone();
                    v.zero_grad()
                });
                q.sum(Kind::Float).backward();
                let mut g: Vec<(String, Tensor)> = vs
                    .variables()
                    .into_iter()
                    .map(|(k, v)| {
                        let g = v.grad();
                        (
                            k,
                            if g.defined() {
                                g.copy()
                            } else {
                                v.zeros_like()
                            },
                        )
                    })
                    .collect();
                g.sort_by(|x, y| x.0.cmp(&y.0));
                g
            };
            let (gf, gt) = (grads(full), grads(got));
            for ((name, x), (_, y)) in gf.iter().zip(&gt) {
                let err = (x - y).abs().max().double_value(&[]);
                assert!(err < 1e-4, "{agents} agents, gradient of {name}: {err}");
            }
        }
    }

    #[test]
    fn one_agent_critic_has_no_attention() {
        let vs = nn::VarStore::new(tch::Device::Cpu);
        let mut s = shape(1);
        s.option_dims = vec![14];
        let sut = Critic::new(&vs.root(), &s, true);
        let obs = Tensor::randn([1, 3, 4], (Kind::Float, tch::Device::Cpu));
        let a = Tensor::rand([1, 3, 14], (Kind::Float, tch::Device::Cpu));
        let d = Tensor::zeros([1, 3], (Kind::Int64, tch::Device::Cpu));
        let out = sut.forward(&obs, &a, &a, &d);
        assert_eq!(out.q.size(), vec![1, 3, 1]);
        assert!(out.attention.is_none());
    }
}
