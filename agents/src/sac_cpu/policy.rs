//! The policy on the CPU path: its forward pass (the three heads as one product) and its draw
//! through [`crate::nets::sample`].

use tch::Tensor;

use super::buf::{scratch, Buf};
use super::*;
use crate::kernels::{multi_linear, Activation};

/// The policy's weights, the three heads side by side (`[N, H, K + 2C]`).
pub(super) struct PolicyWeights {
    pub(super) l1w: Vec<f32>,
    pub(super) l1b: Vec<f32>,
    pub(super) l2w: Vec<f32>,
    pub(super) l2b: Vec<f32>,
    pub(super) hw: Vec<f32>,
    pub(super) hb: Vec<f32>,
}

pub(super) const HEADS: [&str; 3] = ["logits", "mean", "log_std"];

impl PolicyWeights {
    /// From a flat buffer laid out by `layout` (names after `prefix.`).
    pub(super) fn read(d: &Dims, layout: &Layout, flat: &[f32], prefix: &str) -> Self {
        let get = |n: &str| layout.get(flat, &format!("{prefix}.{n}")).to_vec();
        let widths = [d.k, d.c, d.c];
        let hd = d.heads();
        let mut hw = vec![0.0; d.n * d.h * hd];
        let mut hb = vec![0.0; d.n * hd];
        let mut col = 0;
        for (name, &w) in HEADS.iter().zip(&widths) {
            let wv = layout.get(flat, &format!("{prefix}.{name}.w"));
            let bv = layout.get(flat, &format!("{prefix}.{name}.b"));
            for a in 0..d.n {
                for r in 0..d.h {
                    let src = &wv[(a * d.h + r) * w..(a * d.h + r + 1) * w];
                    hw[(a * d.h + r) * hd + col..][..w].copy_from_slice(src);
                }
                hb[a * hd + col..][..w].copy_from_slice(&bv[a * w..(a + 1) * w]);
            }
            col += w;
        }
        Self {
            l1w: get("l1.w"),
            l1b: get("l1.b"),
            l2w: get("l2.w"),
            l2b: get("l2.b"),
            hw,
            hb,
        }
    }
}

/// What the policy's forward pass keeps for its backward pass.
pub(super) struct PolicyForward {
    pub(super) h1: Buf,
    pub(super) h2: Buf,
    /// `[N, B, K + 2C]`: logits, means and the log standard deviations before the clamp.
    pub(super) heads: Buf,
}

pub(super) fn policy_forward(d: &Dims, w: &PolicyWeights, obs: &[f32]) -> PolicyForward {
    let mut h1 = scratch(d.n * d.b * d.h);
    multi_linear(
        d.layer(d.b, d.o, d.h),
        obs,
        &w.l1w,
        &w.l1b,
        Activation::Relu,
        &mut h1,
    );
    let mut h2 = scratch(d.n * d.b * d.h);
    multi_linear(
        d.layer(d.b, d.h, d.h),
        &h1,
        &w.l2w,
        &w.l2b,
        Activation::Relu,
        &mut h2,
    );
    let mut heads = scratch(d.n * d.b * d.heads());
    multi_linear(
        d.layer(d.b, d.h, d.heads()),
        &h2,
        &w.hw,
        &w.hb,
        Activation::Identity,
        &mut heads,
    );
    PolicyForward { h1, h2, heads }
}

/// A draw from the hybrid policy, on the host: [`crate::nets::sample`] itself (libtorch's
/// vectorised elementwise kernels, the same draws from its generator), run on the heads this
/// path computed.
pub(super) struct Sample {
    /// `[N, B, K]`.
    pub(super) log_probs: Vec<f32>,
    pub(super) probs: Vec<f32>,
    /// `[N, B, C]`: `u = mean + std eps` and `a = tanh(u)`.
    pub(super) u: Vec<f32>,
    pub(super) action: Vec<f32>,
    /// `[N, B, K]` `log pi^c(a^c_k | o, k)`.
    pub(super) log_prob_c: Vec<f32>,
    /// `[N, B]`.
    pub(super) option: Vec<i64>,
}

pub(super) fn sample(d: &Dims, f: &PolicyForward, mask: &Tensor) -> Sample {
    let (n, b, k, c) = (d.n as i64, d.b as i64, d.k as i64, d.c as i64);
    let heads = Tensor::from_slice(&f.heads).view([n, b, k + 2 * c]);
    let out = crate::nets::PolicyOut {
        logits: heads.narrow(2, 0, k),
        mean: heads.narrow(2, k, c),
        log_std: heads
            .narrow(2, k + c, c)
            .clamp(LOG_STD_RANGE.0, LOG_STD_RANGE.1),
    };
    let s = tch::no_grad(|| crate::nets::sample(&out, mask, false));
    Sample {
        log_probs: host(&s.log_probs),
        probs: host(&s.probs),
        u: host(&s.u),
        action: host(&s.action),
        log_prob_c: host(&s.log_prob_c),
        option: Vec::<i64>::try_from(s.option.contiguous().view([-1])).expect("the options drawn"),
    }
}
