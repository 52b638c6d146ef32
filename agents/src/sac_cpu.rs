//! The CPU path of [`crate::sac::Learner::update`] (issue 45): the same update, the networks of
//! [`crate::nets`] and the losses of [`crate::sac`], with the forward and backward passes written
//! out by hand on [`crate::kernels`] instead of run through libtorch's autograd.
//!
//! It is an implementation of that one definition, not a second model: it reads the learner's
//! own variables (the optimisers' flat buffers, [`Layout`]), draws its noise from libtorch's
//! generator in the order libtorch's path draws it, and hands its gradients to the same
//! optimisers; the temperatures, the targets' averages and the statistics are the shared code of
//! `sac.rs`. Tests hold it equal to libtorch's path: the gradients of one update, and the losses
//! and weights over a hundred (`tests` below and in `sac.rs`).
//!
//! Layouts are those of `nets.rs`, row-major `f32`: per-agent tensors `[N, rows, width]`, the
//! critics' own encodings option-major (`[N, K, B, E]`). Symbols as in `nets.rs`: `N` agents,
//! `B` rows, `K` options, `C` continuous numbers, `H` hidden, `E` features, `A` attention width.
//!
//! The gradients are those of the exact functions: where libtorch differentiates
//! `z = (u - mean) / exp(log_std)` through `u = mean + exp(log_std) eps` and gets zero up to
//! rounding, this path takes the zero.

use rayon::prelude::*;
use tch::{Kind, Tensor};

use crate::kernels::{matmul, View};
use crate::kernels::{multi_linear, multi_linear_backward, Activation, LayerGrads, LayerShape};
use crate::nets::{NetShape, LOG_STD_RANGE};

/// Where each variable lies in one of the optimisers' flat buffers.
#[derive(Debug, Clone)]
pub(crate) struct Layout {
    entries: Vec<(String, usize, usize)>,
    len: usize,
}

impl Layout {
    /// From the variables' names and sizes in the buffer's order.
    pub(crate) fn new(vars: impl IntoIterator<Item = (String, usize)>) -> Self {
        let mut offset = 0;
        let entries = vars
            .into_iter()
            .map(|(name, n)| {
                let e = (name, offset, n);
                offset += n;
                e
            })
            .collect();
        Self {
            entries,
            len: offset,
        }
    }

    fn range(&self, name: &str) -> std::ops::Range<usize> {
        let (_, o, n) = self
            .entries
            .iter()
            .find(|(k, _, _)| k == name)
            .unwrap_or_else(|| panic!("no variable {name} in the layout"));
        *o..*o + *n
    }

    fn get<'a>(&self, flat: &'a [f32], name: &str) -> &'a [f32] {
        &flat[self.range(name)]
    }

    fn get_mut<'a>(&self, flat: &'a mut [f32], name: &str) -> &'a mut [f32] {
        let r = self.range(name);
        &mut flat[r]
    }

    /// Numbers in the buffer.
    pub(crate) fn len(&self) -> usize {
        self.len
    }
}

/// A flat buffer's numbers on the host.
pub(crate) fn host(t: &Tensor) -> Vec<f32> {
    Vec::<f32>::try_from(t.detach().to_kind(Kind::Float).contiguous().view([-1]))
        .expect("a float tensor on the CPU")
}

thread_local! {
    /// Buffers of this thread's earlier updates.
    static POOL: std::cell::RefCell<Vec<Vec<f32>>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// Buffers a thread's pool keeps at most (an update holds a few dozen at once; a pool full
/// when the batch size changes drops the newcomers).
const MAX_POOLED: usize = 64;

/// A buffer of numbers from this thread's pool: an update allocates the same few dozen sizes
/// each time, and zeroing (or faulting in) their megabytes anew cost about a tenth of the
/// update. Given back when dropped; the pool keeps what one update holds at once.
#[derive(Debug)]
pub(crate) struct Buf(Vec<f32>);

/// A buffer of `len` numbers holding whatever its last user left: for what is written whole
/// before it is read.
fn scratch(len: usize) -> Buf {
    POOL.with_borrow_mut(|pool| match pool.iter().position(|v| v.len() == len) {
        Some(i) => Buf(pool.swap_remove(i)),
        None => Buf(vec![0.0; len]),
    })
}

/// A buffer of `len` zeros, for what is added to.
fn zeroed(len: usize) -> Buf {
    let mut b = scratch(len);
    b.0.fill(0.0);
    b
}

impl Drop for Buf {
    fn drop(&mut self) {
        let v = std::mem::take(&mut self.0);
        if v.len() >= 1024 {
            POOL.with_borrow_mut(|pool| {
                if pool.len() < MAX_POOLED {
                    pool.push(v);
                }
            });
        }
    }
}

impl std::ops::Deref for Buf {
    type Target = [f32];
    fn deref(&self) -> &[f32] {
        &self.0
    }
}

impl std::ops::DerefMut for Buf {
    fn deref_mut(&mut self) -> &mut [f32] {
        &mut self.0
    }
}

/// The sizes of one update.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Dims {
    n: usize,
    b: usize,
    o: usize,
    k: usize,
    c: usize,
    h: usize,
    e: usize,
    a: usize,
}

impl Dims {
    pub(crate) fn new(s: &NetShape, batch: usize) -> Self {
        Self {
            n: s.agents as usize,
            b: batch,
            o: s.obs as usize,
            k: s.options() as usize,
            c: s.continuous() as usize,
            h: s.hidden as usize,
            e: s.features as usize,
            a: s.attention as usize,
        }
    }

    /// Width of the critic's input `[o_i, onehot(k), a^c_i]`.
    fn input(&self) -> usize {
        self.o + self.k + self.c
    }

    /// Width of the policy's three heads side by side: logits, means, log standard deviations.
    fn heads(&self) -> usize {
        self.k + 2 * self.c
    }

    fn layer(&self, rows: usize, inputs: usize, outputs: usize) -> LayerShape {
        LayerShape {
            agents: self.n,
            rows,
            inputs,
            outputs,
        }
    }
}

/// `[C]` the option each continuous dimension belongs to.
fn option_of_dim(s: &NetShape) -> Vec<usize> {
    s.option_dims
        .iter()
        .enumerate()
        .flat_map(|(k, &d)| std::iter::repeat_n(k, d as usize))
        .collect()
}

/// `sum_i x_i y_i` in eight lanes, so that it compiles to vector products (a plain sum is kept
/// in order, one add at a time).
fn dot(x: &[f32], y: &[f32]) -> f32 {
    let mut acc = [0f32; 8];
    let (xc, yc) = (x.chunks_exact(8), y.chunks_exact(8));
    let tail: f32 = xc
        .remainder()
        .iter()
        .zip(yc.remainder())
        .map(|(a, b)| a * b)
        .sum();
    for (a, b) in xc.zip(yc) {
        for l in 0..8 {
            acc[l] += a[l] * b[l];
        }
    }
    acc.iter().sum::<f32>() + tail
}

// ---------------------------------------------------------------------------------------------
// The policy.

/// The policy's weights, the three heads side by side (`[N, H, K + 2C]`).
struct PolicyWeights {
    l1w: Vec<f32>,
    l1b: Vec<f32>,
    l2w: Vec<f32>,
    l2b: Vec<f32>,
    hw: Vec<f32>,
    hb: Vec<f32>,
}

const HEADS: [&str; 3] = ["logits", "mean", "log_std"];

impl PolicyWeights {
    /// From a flat buffer laid out by `layout` (names after `prefix.`).
    fn read(d: &Dims, layout: &Layout, flat: &[f32], prefix: &str) -> Self {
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
struct PolicyForward {
    h1: Buf,
    h2: Buf,
    /// `[N, B, K + 2C]`: logits, means and the log standard deviations before the clamp.
    heads: Buf,
}

fn policy_forward(d: &Dims, w: &PolicyWeights, obs: &[f32]) -> PolicyForward {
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
struct Sample {
    /// `[N, B, K]`.
    log_probs: Vec<f32>,
    probs: Vec<f32>,
    /// `[N, B, C]`: `u = mean + std eps` and `a = tanh(u)`.
    u: Vec<f32>,
    action: Vec<f32>,
    /// `[N, B, K]` `log pi^c(a^c_k | o, k)`.
    log_prob_c: Vec<f32>,
    /// `[N, B]`.
    option: Vec<i64>,
}

fn sample(d: &Dims, f: &PolicyForward, mask: &Tensor) -> Sample {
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

// ---------------------------------------------------------------------------------------------
// The critic.

/// One critic's weights.
struct CriticWeights<'a> {
    gw: &'a [f32],
    gb: &'a [f32],
    wk: &'a [f32],
    wq: &'a [f32],
    f1w: &'a [f32],
    f1b: &'a [f32],
    f2w: &'a [f32],
    f2b: &'a [f32],
}

impl<'a> CriticWeights<'a> {
    fn read(layout: &Layout, flat: &'a [f32], prefix: &str) -> Self {
        let get = |n: &str| layout.get(flat, &format!("{prefix}.{n}"));
        Self {
            gw: get("g.w"),
            gb: get("g.b"),
            wk: get("w_k"),
            wq: get("w_q"),
            f1w: get("f1.w"),
            f1b: get("f1.b"),
            f2w: get("f2.w"),
            f2b: get("f2.b"),
        }
    }
}

/// One critic's gradients, laid out as its weights.
struct CriticGrads<'a> {
    gw: &'a mut [f32],
    gb: &'a mut [f32],
    wk: &'a mut [f32],
    wq: &'a mut [f32],
    f1w: &'a mut [f32],
    f1b: &'a mut [f32],
    f2w: &'a mut [f32],
    f2b: &'a mut [f32],
}

/// The critic's input `[o_i, onehot(k), a^c_i]` (the action masked to option `k`'s dimensions
/// when `masked`) for `rows` rows of option `opt(row)`.
#[allow(clippy::too_many_arguments)]
fn critic_input(
    d: &Dims,
    obs: &[f32],
    action: &[f32],
    masked: bool,
    dim_option: &[usize],
    out: &mut [f32],
    row: usize,
    k: usize,
) {
    let (o, c, w) = (d.o, d.c, d.input());
    let dst = &mut out[..w];
    dst[..o].copy_from_slice(&obs[row * o..(row + 1) * o]);
    for j in 0..d.k {
        dst[o + j] = if j == k { 1.0 } else { 0.0 };
    }
    for j in 0..c {
        let a = action[row * c + j];
        dst[o + d.k + j] = if !masked || dim_option[j] == k {
            a
        } else {
            0.0
        };
    }
}

/// The own encodings' inputs for every option, `[N, K, B, I]`.
fn own_inputs(d: &Dims, obs: &[f32], own: &[f32], masked: bool, dim_option: &[usize]) -> Buf {
    let w = d.input();
    let mut x = scratch(d.n * d.k * d.b * w);
    for a in 0..d.n {
        for k in 0..d.k {
            for r in 0..d.b {
                let at = ((a * d.k + k) * d.b + r) * w;
                critic_input(
                    d,
                    obs,
                    own,
                    masked,
                    dim_option,
                    &mut x[at..at + w],
                    a * d.b + r,
                    k,
                );
            }
        }
    }
    x
}

/// The inputs with the option each agent took, `[N, B, I]`.
fn taken_inputs(
    d: &Dims,
    obs: &[f32],
    action: &[f32],
    option: &[i64],
    masked: bool,
    dim_option: &[usize],
) -> Buf {
    let w = d.input();
    let mut x = scratch(d.n * d.b * w);
    for row in 0..d.n * d.b {
        critic_input(
            d,
            obs,
            action,
            masked,
            dim_option,
            &mut x[row * w..(row + 1) * w],
            row,
            option[row] as usize,
        );
    }
    x
}

/// The attention of eq. 7: what its forward pass keeps.
struct Attention {
    /// `[N, K', B, A]`, `[N, B, A]`.
    query: Buf,
    key: Buf,
    /// `[N, K', B, N]`, zero at `j = i`.
    alpha: Buf,
    /// `[N, K', B, E]`.
    v: Buf,
}

/// `v_i` for own encodings `g_own` `[N, K', B, E]` over the others' `g_other` `[N, B, E]`.
fn attend(d: &Dims, kk: usize, w: &CriticWeights, g_own: &[f32], g_other: &[f32]) -> Attention {
    let (n, b, e, a) = (d.n, d.b, d.e, d.a);
    let mut query = scratch(n * kk * b * a);
    query
        .par_chunks_mut(kk * b * a)
        .zip(g_own.par_chunks(kk * b * e))
        .for_each(|(q, g)| matmul(q, View::new(g, kk * b, e), View::new(w.wk, e, a), false));
    let mut key = scratch(n * b * a);
    key.par_chunks_mut(b * a)
        .zip(g_other.par_chunks(b * e))
        .for_each(|(q, g)| matmul(q, View::new(g, b, e), View::new(w.wq, e, a), false));
    let scale = 1.0 / (a as f32).sqrt();
    let mut alpha = zeroed(n * kk * b * n);
    let mut v = zeroed(n * kk * b * e);
    alpha
        .par_chunks_mut(kk * b * n)
        .zip(v.par_chunks_mut(kk * b * e))
        .enumerate()
        .for_each(|(i, (alpha, v))| {
            let mut beta = vec![0.0f32; n];
            for k in 0..kk {
                for r in 0..b {
                    let row = k * b + r;
                    let q = &query[(i * kk * b + row) * a..][..a];
                    let mut m = f32::NEG_INFINITY;
                    for j in (0..n).filter(|&j| j != i) {
                        let kj = &key[(j * b + r) * a..][..a];
                        beta[j] = dot(q, kj) * scale;
                        m = m.max(beta[j]);
                    }
                    let al = &mut alpha[row * n..(row + 1) * n];
                    let mut sum = 0.0;
                    for j in (0..n).filter(|&j| j != i) {
                        al[j] = (beta[j] - m).exp();
                        sum += al[j];
                    }
                    let vv = &mut v[row * e..(row + 1) * e];
                    for j in (0..n).filter(|&j| j != i) {
                        al[j] /= sum;
                        let gj = &g_other[(j * b + r) * e..][..e];
                        for (x, y) in vv.iter_mut().zip(gj) {
                            *x += al[j] * y;
                        }
                    }
                }
            }
        });
    Attention {
        query,
        key,
        alpha,
        v,
    }
}

/// What a critic's forward pass keeps.
struct CriticForward {
    /// Own options `K'`: `K` (every option) or 1 (the option taken).
    kk: usize,
    /// `[N, K' B, I]` and `[N, K' B, E]`.
    own_in: Buf,
    g_own: Buf,
    /// `[N, B, E]`; `None` when the others are encoded as the own rows (the option taken).
    g_other: Option<Buf>,
    attention: Option<Attention>,
    /// `[N, K' B, H]`, `[N, K' B]`.
    z1: Buf,
    q: Buf,
}

impl CriticForward {
    fn g_other(&self) -> &[f32] {
        self.g_other.as_deref().unwrap_or(&self.g_own)
    }
}

fn encode(d: &Dims, w: &CriticWeights, x: &[f32], rows: usize) -> Buf {
    let mut g = scratch(d.n * rows * d.e);
    multi_linear(
        d.layer(rows, d.input(), d.e),
        x,
        w.gw,
        w.gb,
        Activation::Relu,
        &mut g,
    );
    g
}

/// `f_i(g_i, v_i)` and the attention, given the encodings.
fn critic_head(
    d: &Dims,
    w: &CriticWeights,
    kk: usize,
    own_in: Buf,
    g_own: Buf,
    g_other: Option<Buf>,
) -> CriticForward {
    let (n, rows) = (d.n, kk * d.b);
    let attention = (n > 1).then(|| attend(d, kk, w, &g_own, g_other.as_deref().unwrap_or(&g_own)));
    let mut z1 = scratch(n * rows * d.h);
    head_f1(
        d,
        w,
        rows,
        &g_own,
        attention.as_ref().map(|a| &*a.v),
        &mut z1,
    );
    let mut q = scratch(n * rows);
    multi_linear(
        d.layer(rows, d.h, 1),
        &z1,
        w.f2w,
        w.f2b,
        Activation::Identity,
        &mut q,
    );
    CriticForward {
        kk,
        own_in,
        g_own,
        g_other,
        attention,
        z1,
        q,
    }
}

/// Agent `ag`'s `rows x width` block of `x` (`[N, rows, width]`).
fn agent_rows(x: &[f32], ag: usize, rows: usize, width: usize) -> View<'_> {
    View::new(&x[ag * rows * width..(ag + 1) * rows * width], rows, width)
}

/// `f_i`'s first layer on `[g_i, v_i]` without the concatenation: `relu(g W_a + v W_b + b)`,
/// `W_a` and `W_b` the first and last `E` rows of the `[2E, H]` weights (`v = 0`, no `W_b`
/// term, with one agent).
fn head_f1(d: &Dims, w: &CriticWeights, rows: usize, g: &[f32], v: Option<&[f32]>, z1: &mut [f32]) {
    let (e, h) = (d.e, d.h);
    z1.par_chunks_mut(rows * h).enumerate().for_each(|(ag, z)| {
        let wf = &w.f1w[ag * 2 * e * h..(ag + 1) * 2 * e * h];
        for row in z.chunks_exact_mut(h) {
            row.copy_from_slice(&w.f1b[ag * h..(ag + 1) * h]);
        }
        matmul(
            z,
            agent_rows(g, ag, rows, e),
            View::new(&wf[..e * h], e, h),
            true,
        );
        if let Some(v) = v {
            matmul(
                z,
                agent_rows(v, ag, rows, e),
                View::new(&wf[e * h..], e, h),
                true,
            );
        }
        for x in z.iter_mut() {
            *x = x.max(0.0);
        }
    });
}

/// The backward pass of [`head_f1`] from `dz` (overwritten by the gradient before the ReLU):
/// the gradients of `g` and `v` written, those of the weights added.
#[allow(clippy::too_many_arguments)]
fn head_f1_backward(
    d: &Dims,
    w: &CriticWeights,
    rows: usize,
    g: &[f32],
    v: Option<&[f32]>,
    z1: &[f32],
    dz: &mut [f32],
    dg: &mut [f32],
    dv: &mut [f32],
    grads: Option<(&mut [f32], &mut [f32])>,
) {
    let (e, h) = (d.e, d.h);
    for (x, &z) in dz.iter_mut().zip(z1) {
        *x = if z > 0.0 { *x } else { 0.0 };
    }
    type PerAgent<'a> = Vec<Option<&'a mut [f32]>>;
    let (gw, gb): (PerAgent, PerAgent) = match grads {
        Some((gw, gb)) => (
            gw.chunks_mut(2 * e * h).map(Some).collect(),
            gb.chunks_mut(h).map(Some).collect(),
        ),
        None => (
            (0..d.n).map(|_| None).collect(),
            (0..d.n).map(|_| None).collect(),
        ),
    };
    dz.par_chunks(rows * h)
        .zip(dg.par_chunks_mut(rows * e))
        .zip(dv.par_chunks_mut(rows * e))
        .zip(gw.into_par_iter().zip(gb))
        .enumerate()
        .for_each(|(ag, (((dz, dg), dv), (gw, gb)))| {
            let wf = &w.f1w[ag * 2 * e * h..(ag + 1) * 2 * e * h];
            let dzv = View::new(dz, rows, h);
            matmul(dg, dzv, View::new(&wf[..e * h], e, h).t(), false);
            matmul(dv, dzv, View::new(&wf[e * h..], e, h).t(), false);
            if let Some(gw) = gw {
                let (ga, gbw) = gw.split_at_mut(e * h);
                matmul(ga, agent_rows(g, ag, rows, e).t(), dzv, true);
                if let Some(v) = v {
                    matmul(gbw, agent_rows(v, ag, rows, e).t(), dzv, true);
                }
            }
            if let Some(gb) = gb {
                for row in dz.chunks_exact(h) {
                    for (x, y) in gb.iter_mut().zip(row) {
                        *x += y;
                    }
                }
            }
        });
}

/// `Q_i(o, ., a^c)` for every own option (`Critic::forward`); `q` is `[N, K, B]`.
#[allow(clippy::too_many_arguments)]
fn critic_forward(
    d: &Dims,
    w: &CriticWeights,
    obs: &[f32],
    own: &[f32],
    others: &[f32],
    others_option: &[i64],
    masked: bool,
    dim_option: &[usize],
) -> CriticForward {
    let own_in = own_inputs(d, obs, own, masked, dim_option);
    let g_own = encode(d, w, &own_in, d.k * d.b);
    let g_other = (d.n > 1).then(|| {
        let x = taken_inputs(d, obs, others, others_option, masked, dim_option);
        encode(d, w, &x, d.b)
    });
    critic_head(d, w, d.k, own_in, g_own, g_other)
}

/// `Q_i(o, a^d_i, a^c)` at the option taken (`Critic::forward_taken`); `q` is `[N, B]`.
fn critic_forward_taken(
    d: &Dims,
    w: &CriticWeights,
    obs: &[f32],
    action: &[f32],
    option: &[i64],
    masked: bool,
    dim_option: &[usize],
) -> CriticForward {
    let x = taken_inputs(d, obs, action, option, masked, dim_option);
    let g = encode(d, w, &x, d.b);
    critic_head(d, w, 1, x, g, None)
}

/// What a critic's backward pass computes.
enum CriticBackward<'a, 'g> {
    /// The weights' gradients, added to `grads` (the critic loss).
    Weights(&'a mut CriticGrads<'g>),
    /// The gradient of the own continuous actions `[N, B, C]`, added to it (the policy loss;
    /// the critic frozen, the others' actions held).
    OwnAction {
        d_own: &'a mut [f32],
        masked: bool,
        dim_option: &'a [usize],
    },
}

/// From `dq` (`[N, K' B]`, the gradient of `q`) back through the head, the attention and the
/// encoding.
fn critic_backward(
    d: &Dims,
    w: &CriticWeights,
    f: &CriticForward,
    mut dq: Vec<f32>,
    mut mode: CriticBackward,
) {
    let (n, b, e, a, kk) = (d.n, d.b, d.e, d.a, f.kk);
    let rows = kk * b;
    let want_weights = matches!(mode, CriticBackward::Weights(_));
    let mut grads = match &mut mode {
        CriticBackward::Weights(g) => Some(&mut **g),
        CriticBackward::OwnAction { .. } => None,
    };
    // f2, f1.
    let mut dz1 = scratch(n * rows * d.h);
    let (g2w, g2b) = match grads.as_deref_mut() {
        Some(g) => (Some(&mut *g.f2w), Some(&mut *g.f2b)),
        None => (None, None),
    };
    multi_linear_backward(
        d.layer(rows, d.h, 1),
        &f.z1,
        w.f2w,
        &f.q,
        Activation::Identity,
        &mut dq,
        LayerGrads {
            x: Some(&mut dz1),
            w: g2w,
            b: g2b,
        },
    );
    // f1 on [g_own, v].
    let mut dg_own = scratch(n * rows * e);
    let mut dv = scratch(n * rows * e);
    let f1_grads = grads.as_deref_mut().map(|g| (&mut *g.f1w, &mut *g.f1b));
    head_f1_backward(
        d,
        w,
        rows,
        &f.g_own,
        f.attention.as_ref().map(|a| &*a.v),
        &f.z1,
        &mut dz1,
        &mut dg_own,
        &mut dv,
        f1_grads,
    );
    // The attention: alpha = softmax_j(beta), beta_ij = <query_i, key_j> / sqrt(A),
    // v_i = sum_j alpha_ij g_j.
    let mut dg_other = want_weights.then(|| zeroed(n * b * e));
    if let Some(att) = &f.attention {
        let g_other = f.g_other();
        let scale = 1.0 / (a as f32).sqrt();
        // d beta, and d query = scale sum_j d beta_ij key_j, agent by agent.
        let mut dbeta = zeroed(n * rows * n);
        let mut dquery = zeroed(n * rows * a);
        dbeta
            .par_chunks_mut(rows * n)
            .zip(dquery.par_chunks_mut(rows * a))
            .enumerate()
            .for_each(|(i, (dbeta, dquery))| {
                for row in 0..rows {
                    let r = row % b;
                    let al = &att.alpha[(i * rows + row) * n..][..n];
                    let dvr = &dv[(i * rows + row) * e..][..e];
                    let db = &mut dbeta[row * n..(row + 1) * n];
                    let mut s = 0.0;
                    for j in (0..n).filter(|&j| j != i) {
                        let gj = &g_other[(j * b + r) * e..][..e];
                        db[j] = dot(dvr, gj);
                        s += al[j] * db[j];
                    }
                    let dqr = &mut dquery[row * a..(row + 1) * a];
                    for j in (0..n).filter(|&j| j != i) {
                        db[j] = al[j] * (db[j] - s) * scale;
                        let kj = &att.key[(j * b + r) * a..][..a];
                        for (x, y) in dqr.iter_mut().zip(kj) {
                            *x += db[j] * y;
                        }
                    }
                }
            });
        // d g_own += d query W_k^T.
        dg_own
            .par_chunks_mut(rows * e)
            .zip(dquery.par_chunks(rows * a))
            .for_each(|(dg, dqy)| {
                matmul(dg, View::new(dqy, rows, a), View::new(w.wk, e, a).t(), true)
            });
        if let (Some(g), Some(dgo)) = (grads, dg_other.as_mut()) {
            // The others' side, agent j by agent j: d key_j = sum_i d beta_ij query_i,
            // d g_j = sum_i alpha_ij d v_i + d key_j W_q^T.
            let mut dkey = zeroed(n * b * a);
            dkey.par_chunks_mut(b * a)
                .zip(dgo.par_chunks_mut(b * e))
                .enumerate()
                .for_each(|(j, (dk, dg))| {
                    for i in (0..n).filter(|&i| i != j) {
                        for row in 0..rows {
                            let r = row % b;
                            let w_ij = dbeta[(i * rows + row) * n + j];
                            let al = att.alpha[(i * rows + row) * n + j];
                            let q = &att.query[(i * rows + row) * a..][..a];
                            for (x, y) in dk[r * a..(r + 1) * a].iter_mut().zip(q) {
                                *x += w_ij * y;
                            }
                            let dvr = &dv[(i * rows + row) * e..][..e];
                            for (x, y) in dg[r * e..(r + 1) * e].iter_mut().zip(dvr) {
                                *x += al * y;
                            }
                        }
                    }
                });
            dgo.par_chunks_mut(b * e)
                .zip(dkey.par_chunks(b * a))
                .for_each(|(dg, dk)| {
                    matmul(dg, View::new(dk, b, a), View::new(w.wq, e, a).t(), true)
                });
            // The shared W_k, W_q: every agent's part, added in agent order.
            let part = |x: &[f32], dy: &[f32], rows: usize| {
                let mut out = vec![0.0; e * a];
                matmul(
                    &mut out,
                    View::new(x, rows, e).t(),
                    View::new(dy, rows, a),
                    false,
                );
                out
            };
            let parts_k: Vec<Vec<f32>> = (0..n)
                .into_par_iter()
                .map(|i| {
                    part(
                        &f.g_own[i * rows * e..(i + 1) * rows * e],
                        &dquery[i * rows * a..(i + 1) * rows * a],
                        rows,
                    )
                })
                .collect();
            let parts_q: Vec<Vec<f32>> = (0..n)
                .into_par_iter()
                .map(|j| {
                    part(
                        &g_other[j * b * e..(j + 1) * b * e],
                        &dkey[j * b * a..(j + 1) * b * a],
                        b,
                    )
                })
                .collect();
            for p in &parts_k {
                for (x, y) in g.wk.iter_mut().zip(p) {
                    *x += y;
                }
            }
            for p in &parts_q {
                for (x, y) in g.wq.iter_mut().zip(p) {
                    *x += y;
                }
            }
        }
    }
    match mode {
        CriticBackward::Weights(g) => {
            // forward_taken: the own and the others' encodings are one tensor.
            if let Some(dgo) = dg_other {
                for (x, y) in dg_own.iter_mut().zip(dgo.iter()) {
                    *x += y;
                }
            }
            multi_linear_backward(
                d.layer(rows, d.input(), e),
                &f.own_in,
                w.gw,
                &f.g_own,
                Activation::Relu,
                &mut dg_own,
                LayerGrads {
                    x: None,
                    w: Some(&mut *g.gw),
                    b: Some(&mut *g.gb),
                },
            );
        }
        CriticBackward::OwnAction {
            d_own,
            masked,
            dim_option,
        } => {
            // Only the action's columns of the input need a gradient: the product with the
            // last C rows of W_g alone (C of the input's o + K + C columns).
            let (iw, o, c, k) = (d.input(), d.o, d.c, d.k);
            for (dg, g) in dg_own.iter_mut().zip(f.g_own.iter()) {
                *dg = if *g > 0.0 { *dg } else { 0.0 };
            }
            let mut din = scratch(n * rows * c);
            din.par_chunks_mut(rows * c)
                .zip(dg_own.par_chunks(rows * e))
                .zip(w.gw.par_chunks(iw * e))
                .for_each(|((dx, dg), wg)| {
                    let w_action = View::new(&wg[(o + k) * e..], c, e);
                    matmul(dx, View::new(dg, rows, e), w_action.t(), false)
                });
            for ag in 0..n {
                for opt in 0..kk {
                    for r in 0..b {
                        let src = &din[((ag * kk + opt) * b + r) * c..][..c];
                        let dst = &mut d_own[(ag * b + r) * c..][..c];
                        for j in 0..c {
                            if !masked || dim_option[j] == opt {
                                dst[j] += src[j];
                            }
                        }
                    }
                }
            }
        }
    }
}

// ---------------------------------------------------------------------------------------------
// The update.

/// The layouts of the learner's flat buffers.
#[derive(Debug)]
pub(crate) struct CpuPath {
    /// `[C, K]` [`NetShape::option_mask`].
    pub(crate) mask: Tensor,
    pub(crate) policy: Layout,
    pub(crate) critics: Layout,
    pub(crate) twins: usize,
    pub(crate) masked: bool,
}

/// The inputs of one update on the host.
pub(crate) struct HostBatch {
    obs: Vec<f32>,
    action: Vec<f32>,
    option: Vec<i64>,
    reward: Vec<f32>,
    next_obs: Vec<f32>,
    terminal: Vec<f32>,
}

impl HostBatch {
    pub(crate) fn new(b: &crate::buffer::Batch) -> Self {
        Self {
            obs: host(&b.obs),
            action: host(&b.action),
            option: Vec::<i64>::try_from(b.option.contiguous().view([-1]))
                .expect("the options taken"),
            reward: host(&b.reward),
            next_obs: host(&b.next_obs),
            terminal: host(&b.terminal),
        }
    }
}

/// The temperatures `alpha^d`, `alpha^c` of each agent.
pub(crate) struct Temperatures {
    pub(crate) d: Vec<f32>,
    pub(crate) c: Vec<f32>,
}

/// `min` over the twins with libtorch's gradient: all of it to the smaller, half each on a tie.
fn twin_min(qs: &[Vec<f32>]) -> (Vec<f32>, Vec<Vec<f32>>) {
    let mut q = qs[0].clone();
    let mut share: Vec<Vec<f32>> = vec![vec![1.0; q.len()]];
    for other in &qs[1..] {
        let mut mine = vec![0.0; q.len()];
        for x in 0..q.len() {
            let (a, b) = (q[x], other[x]);
            let (to_old, to_new) = if a < b {
                (1.0, 0.0)
            } else if a > b {
                (0.0, 1.0)
            } else {
                (0.5, 0.5)
            };
            for s in share.iter_mut() {
                s[x] *= to_old;
            }
            mine[x] = to_new;
            q[x] = a.min(b);
        }
        share.push(mine);
    }
    (q, share)
}

/// Rows a rayon task takes through the critics at once: their intermediates (about 1.5 MiB for
/// six agents, two options and the default widths) stay in the core's cache, where the whole
/// batch's would stream through memory.
const ROWS_PER_TASK: usize = 128;

/// `(start, rows)` of each block of the batch's `b` rows.
fn blocks(b: usize) -> Vec<(usize, usize)> {
    (0..b)
        .step_by(ROWS_PER_TASK)
        .map(|start| (start, ROWS_PER_TASK.min(b - start)))
        .collect()
}

/// Rows `start..start + len` of each agent of `v` (`[N, B, width]`), as `[N, len, width]`.
fn rows_of(v: &[f32], d: &Dims, width: usize, start: usize, len: usize) -> Buf {
    let mut out = scratch(d.n * len * width);
    for a in 0..d.n {
        out[a * len * width..(a + 1) * len * width]
            .copy_from_slice(&v[(a * d.b + start) * width..(a * d.b + start + len) * width]);
    }
    out
}

/// The options of rows `start..start + len`, `[N, len]`.
fn options_of(v: &[i64], d: &Dims, start: usize, len: usize) -> Vec<i64> {
    (0..d.n)
        .flat_map(|a| v[a * d.b + start..a * d.b + start + len].iter().copied())
        .collect()
}

/// Writes `part` (`[N, len, width]`) to rows `start..start + len` of `v` (`[N, B, width]`).
fn put_rows(v: &mut [f32], d: &Dims, width: usize, start: usize, len: usize, part: &[f32]) {
    for a in 0..d.n {
        v[(a * d.b + start) * width..(a * d.b + start + len) * width]
            .copy_from_slice(&part[a * len * width..(a + 1) * len * width]);
    }
}

/// `[N, K, B]` (the critic's layout) to `[N, B, K]`.
fn option_last(d: &Dims, q: &[f32]) -> Vec<f32> {
    let mut out = vec![0.0; q.len()];
    for a in 0..d.n {
        for k in 0..d.k {
            for r in 0..d.b {
                out[(a * d.b + r) * d.k + k] = q[(a * d.k + k) * d.b + r];
            }
        }
    }
    out
}

impl CpuPath {
    /// `y = r + gamma^n (1 - done) V-bar(o')` (eq. 8 with eq. 4), `[N, B]`.
    pub(crate) fn target(
        &self,
        s: &NetShape,
        batch: &HostBatch,
        policy_flat: &[f32],
        critics_flat: &[f32],
        t: &Temperatures,
        discount: f32,
    ) -> Vec<f32> {
        let d = Dims::new(s, batch.terminal.len());
        let dim_option = option_of_dim(s);
        let pw = PolicyWeights::read(&d, &self.policy, policy_flat, "policy");
        let pf = policy_forward(&d, &pw, &batch.next_obs);
        let sm = sample(&d, &pf, &self.mask);
        drop(pf);
        let ws: Vec<CriticWeights> = (0..self.twins)
            .map(|i| CriticWeights::read(&self.critics, critics_flat, &format!("q{i}")))
            .collect();
        let (n, k, masked) = (d.n, d.k, self.masked);
        let parts: Vec<Vec<f32>> = blocks(d.b)
            .into_par_iter()
            .map(|(start, len)| {
                let db = Dims { b: len, ..d };
                let rows = |v: &[f32], w: usize| rows_of(v, &d, w, start, len);
                let obs = rows(&batch.next_obs, d.o);
                let action = rows(&sm.action, d.c);
                let option = options_of(&sm.option, &d, start, len);
                let qs: Vec<Vec<f32>> = ws
                    .iter()
                    .map(|w| {
                        let f = critic_forward(
                            &db,
                            w,
                            &obs,
                            &action,
                            &action,
                            &option,
                            masked,
                            &dim_option,
                        );
                        option_last(&db, &f.q)
                    })
                    .collect();
                let (q, _) = twin_min(&qs);
                let (probs, logp, lpc) = (
                    rows(&sm.probs, k),
                    rows(&sm.log_probs, k),
                    rows(&sm.log_prob_c, k),
                );
                let mut y = vec![0.0; n * len];
                for a in 0..n {
                    for r in 0..len {
                        let row = a * len + r;
                        let v: f32 = (0..k)
                            .map(|j| {
                                let x = row * k + j;
                                probs[x] * (q[x] - t.d[a] * logp[x] - t.c[a] * lpc[x])
                            })
                            .sum();
                        let not_done = 1.0 - batch.terminal[start + r];
                        y[row] = batch.reward[a * d.b + start + r] + v * not_done * discount;
                    }
                }
                y
            })
            .collect();
        let mut y = vec![0.0; n * d.b];
        for ((start, len), part) in blocks(d.b).into_iter().zip(&parts) {
            put_rows(&mut y, &d, 1, start, len, part);
        }
        y
    }

    /// `J_Q` (eq. 8) summed over agents and twins, its gradient (laid out as the critics' flat
    /// buffer) and the last critic's mean `Q` of the actions taken.
    pub(crate) fn critic_step(
        &self,
        s: &NetShape,
        batch: &HostBatch,
        critics_flat: &[f32],
        y: &[f32],
    ) -> (f64, Vec<f32>, f64) {
        let d = Dims::new(s, batch.terminal.len());
        let dim_option = option_of_dim(s);
        let ws: Vec<CriticWeights> = (0..self.twins)
            .map(|i| CriticWeights::read(&self.critics, critics_flat, &format!("q{i}")))
            .collect();
        let bf = d.b as f32;
        let (layouts, masked) = (&self.critics, self.masked);
        // Each block of rows: its share of the loss, of the gradient and of the last critic's
        // sum of Q, added up in block order below (the same sum every run).
        let parts: Vec<(f64, Vec<f32>, f64)> = blocks(d.b)
            .into_par_iter()
            .map(|(start, len)| {
                let db = Dims { b: len, ..d };
                let obs = rows_of(&batch.obs, &d, d.o, start, len);
                let action = rows_of(&batch.action, &d, d.c, start, len);
                let option = options_of(&batch.option, &d, start, len);
                let y = rows_of(y, &d, 1, start, len);
                let mut grad = vec![0.0; layouts.len()];
                let (mut loss, mut q_sum) = (0.0f64, 0.0f64);
                for (i, w) in ws.iter().enumerate() {
                    let f =
                        critic_forward_taken(&db, w, &obs, &action, &option, masked, &dim_option);
                    let dq: Vec<f32> =
                        f.q.iter()
                            .zip(y.iter())
                            .map(|(q, y)| (q - y) / bf)
                            .collect();
                    loss +=
                        f.q.iter()
                            .zip(y.iter())
                            .map(|(q, y)| 0.5 * ((q - y) as f64).powi(2))
                            .sum::<f64>()
                            / d.b as f64;
                    q_sum = f.q.iter().map(|&q| q as f64).sum::<f64>();
                    let mut g = Self::critic_grads(layouts, &mut grad, &format!("q{i}"));
                    critic_backward(&db, w, &f, dq, CriticBackward::Weights(&mut g));
                }
                (loss, grad, q_sum)
            })
            .collect();
        let mut grad = vec![0.0; self.critics.len()];
        let (mut loss, mut q_sum) = (0.0, 0.0);
        for (l, g, q) in &parts {
            loss += l;
            q_sum += q;
            for (x, y) in grad.iter_mut().zip(g) {
                *x += y;
            }
        }
        (loss, grad, q_sum / (d.n * d.b) as f64)
    }

    fn critic_grads<'a>(layout: &Layout, grad: &'a mut [f32], p: &str) -> CriticGrads<'a> {
        // Disjoint ranges of one buffer, taken apart in their order in the layout.
        let names = ["g.w", "g.b", "w_k", "w_q", "f1.w", "f1.b", "f2.w", "f2.b"];
        let mut ranges: Vec<(usize, std::ops::Range<usize>)> = names
            .iter()
            .enumerate()
            .map(|(i, n)| (i, layout.range(&format!("{p}.{n}"))))
            .collect();
        ranges.sort_by_key(|(_, r)| r.start);
        let mut parts: Vec<Option<&'a mut [f32]>> = (0..names.len()).map(|_| None).collect();
        let mut rest: &'a mut [f32] = grad;
        let mut at = 0;
        for (i, r) in ranges {
            let (_, tail) = rest.split_at_mut(r.start - at);
            let (mine, tail) = tail.split_at_mut(r.len());
            parts[i] = Some(mine);
            rest = tail;
            at = r.end;
        }
        let mut take = |i: usize| parts[i].take().expect("each range once");
        CriticGrads {
            gw: take(0),
            gb: take(1),
            wk: take(2),
            wq: take(3),
            f1w: take(4),
            f1b: take(5),
            f2w: take(6),
            f2b: take(7),
        }
    }

    /// The backward pass of the policy's ReLU layer `name` (its input, weights and output in
    /// `xwy`), its weight and bias gradients written to their places in `grad`.
    fn policy_layer_backward(
        &self,
        grad: &mut [f32],
        name: &str,
        shape: LayerShape,
        (x, w, y): (&[f32], &[f32], &[f32]),
        dy: &mut [f32],
        dx: Option<&mut [f32]>,
    ) {
        let mut gw = vec![0.0; shape.agents * shape.inputs * shape.outputs];
        let mut gb = vec![0.0; shape.agents * shape.outputs];
        multi_linear_backward(
            shape,
            x,
            w,
            y,
            Activation::Relu,
            dy,
            LayerGrads {
                x: dx,
                w: Some(&mut gw),
                b: Some(&mut gb),
            },
        );
        self.policy
            .get_mut(grad, &format!("policy.{name}.w"))
            .copy_from_slice(&gw);
        self.policy
            .get_mut(grad, &format!("policy.{name}.b"))
            .copy_from_slice(&gb);
    }

    /// `J_pi` (eq. 9) and its gradient (laid out as the policy's flat buffer), with the sample's
    /// `(pi^d, log pi^d, log pi^c)`, each `[N, B, K]`, for the temperatures.
    pub(crate) fn policy_step(
        &self,
        s: &NetShape,
        batch: &HostBatch,
        policy_flat: &[f32],
        critics_flat: &[f32],
        t: &Temperatures,
    ) -> (f64, Vec<f32>, [Vec<f32>; 3]) {
        let d = Dims::new(s, batch.terminal.len());
        let dim_option = option_of_dim(s);
        let pw = PolicyWeights::read(&d, &self.policy, policy_flat, "policy");
        let pf = policy_forward(&d, &pw, &batch.obs);
        let sm = sample(&d, &pf, &self.mask);
        let ws: Vec<CriticWeights> = (0..self.twins)
            .map(|i| CriticWeights::read(&self.critics, critics_flat, &format!("q{i}")))
            .collect();
        let (n, b, k, c, masked) = (d.n, d.b, d.k, d.c, self.masked);
        let bf = b as f32;
        // Each block of rows through both critics and back to its own actions, its
        // intermediates in cache: its loss per agent, and the loss's gradients at the sample's
        // pi^d, log pi^d, log pi^c (each [N, rows, K]) and at the actions ([N, rows, C]).
        let parts: Vec<(Vec<f64>, [Vec<f32>; 4])> = blocks(b)
            .into_par_iter()
            .map(|(start, len)| {
                let db = Dims { b: len, ..d };
                let rows = |v: &[f32], w: usize| rows_of(v, &d, w, start, len);
                let obs = rows(&batch.obs, d.o);
                let action = rows(&sm.action, c);
                let option = options_of(&sm.option, &d, start, len);
                let (probs, logp, lpc) = (
                    rows(&sm.probs, k),
                    rows(&sm.log_probs, k),
                    rows(&sm.log_prob_c, k),
                );
                let fs: Vec<CriticForward> = ws
                    .iter()
                    .map(|w| {
                        critic_forward(&db, w, &obs, &action, &action, &option, masked, &dim_option)
                    })
                    .collect();
                let qs: Vec<Vec<f32>> = fs.iter().map(|f| option_last(&db, &f.q)).collect();
                let (q, share) = twin_min(&qs);
                let mut sums = vec![0.0f64; n];
                let mut d_probs = vec![0.0; n * len * k];
                let mut d_logp = vec![0.0; n * len * k];
                let mut d_lpc = vec![0.0; n * len * k];
                let mut d_q = vec![0.0; n * len * k];
                for a in 0..n {
                    for r in 0..len {
                        for j in 0..k {
                            let x = (a * len + r) * k + j;
                            let inner = t.d[a] * logp[x] + t.c[a] * lpc[x] - q[x];
                            sums[a] += (probs[x] * inner) as f64;
                            d_probs[x] = inner / bf;
                            d_logp[x] = probs[x] * t.d[a] / bf;
                            d_lpc[x] = probs[x] * t.c[a] / bf;
                            d_q[x] = -probs[x] / bf;
                        }
                    }
                }
                // Through the critics to the own actions.
                let mut d_action = vec![0.0; n * len * c];
                for ((w, f), sh) in ws.iter().zip(&fs).zip(&share) {
                    // [N, rows, K] to the critic's [N, K, rows].
                    let mut dq = vec![0.0; n * k * len];
                    for a in 0..n {
                        for r in 0..len {
                            for j in 0..k {
                                let x = (a * len + r) * k + j;
                                dq[(a * k + j) * len + r] = d_q[x] * sh[x];
                            }
                        }
                    }
                    critic_backward(
                        &db,
                        w,
                        f,
                        dq,
                        CriticBackward::OwnAction {
                            d_own: &mut d_action,
                            masked,
                            dim_option: &dim_option,
                        },
                    );
                }
                (sums, [d_probs, d_logp, d_lpc, d_action])
            })
            .collect();
        let mut loss = 0.0f64;
        let mut sums = vec![0.0f64; n];
        let mut d_probs = vec![0.0; n * b * k];
        let mut d_logp = vec![0.0; n * b * k];
        let mut d_lpc = vec![0.0; n * b * k];
        let mut d_action = vec![0.0; n * b * c];
        for ((start, len), (s, [dp, dl, dc, da])) in blocks(b).into_iter().zip(&parts) {
            for (x, y) in sums.iter_mut().zip(s) {
                *x += y;
            }
            put_rows(&mut d_probs, &d, k, start, len, dp);
            put_rows(&mut d_logp, &d, k, start, len, dl);
            put_rows(&mut d_lpc, &d, k, start, len, dc);
            put_rows(&mut d_action, &d, c, start, len, da);
        }
        for s in sums {
            loss += s / b as f64;
        }
        // The sample: probs = exp(log_probs) = softmax(logits); a = tanh(u),
        // u = mean + std eps; log pi^c sums, per option, gauss(z, log_std) - correction(u).
        let hd = d.heads();
        let mut d_heads = scratch(n * b * hd);
        for row in 0..n * b {
            let dh = &mut d_heads[row * hd..(row + 1) * hd];
            let p = &sm.probs[row * k..(row + 1) * k];
            let mut dlp: Vec<f32> = (0..k)
                .map(|j| d_logp[row * k + j] + d_probs[row * k + j] * p[j])
                .collect();
            let total: f32 = dlp.iter().sum();
            // log_softmax's backward: d logits = d log_probs - softmax sum(d log_probs).
            for (g, &pj) in dlp.iter_mut().zip(p) {
                *g -= pj * total;
            }
            dh[..k].copy_from_slice(&dlp);
            let raw = &pf.heads[row * hd..(row + 1) * hd];
            for j in 0..c {
                let x = row * c + j;
                let a = sm.action[x];
                let dl = d_lpc[row * k + dim_option[j]];
                // d log pi / du = 2 tanh(u) (the correction), d log pi / d log_std = -1.
                let du = d_action[x] * (1.0 - a * a) + dl * 2.0 * a;
                dh[k + j] = du;
                // u = mean + exp(log_std) eps: d u / d log_std = u - mean.
                let ls_raw = raw[k + c + j];
                let inside = (LOG_STD_RANGE.0 as f32..=LOG_STD_RANGE.1 as f32).contains(&ls_raw);
                dh[k + c + j] = if inside {
                    du * (sm.u[x] - raw[k + j]) - dl
                } else {
                    0.0
                };
            }
        }
        // The heads, l2, l1.
        let mut grad = vec![0.0; self.policy.len()];
        let mut dhw = vec![0.0; n * d.h * hd];
        let mut dhb = vec![0.0; n * hd];
        let mut dh2 = scratch(n * b * d.h);
        multi_linear_backward(
            d.layer(b, d.h, hd),
            &pf.h2,
            &pw.hw,
            &pf.heads,
            Activation::Identity,
            &mut d_heads,
            LayerGrads {
                x: Some(&mut dh2),
                w: Some(&mut dhw),
                b: Some(&mut dhb),
            },
        );
        let widths = [k, c, c];
        let mut col = 0;
        for (name, &wd) in HEADS.iter().zip(&widths) {
            let gw = self.policy.get_mut(&mut grad, &format!("policy.{name}.w"));
            for a in 0..n {
                for r in 0..d.h {
                    gw[(a * d.h + r) * wd..][..wd]
                        .copy_from_slice(&dhw[(a * d.h + r) * hd + col..][..wd]);
                }
            }
            let gb = self.policy.get_mut(&mut grad, &format!("policy.{name}.b"));
            for a in 0..n {
                gb[a * wd..(a + 1) * wd].copy_from_slice(&dhb[a * hd + col..][..wd]);
            }
            col += wd;
        }
        let mut dh1 = scratch(n * b * d.h);
        let l2 = d.layer(b, d.h, d.h);
        self.policy_layer_backward(
            &mut grad,
            "l2",
            l2,
            (&pf.h1, &pw.l2w, &pf.h2),
            &mut dh2,
            Some(&mut dh1),
        );
        let l1 = d.layer(b, d.o, d.h);
        self.policy_layer_backward(
            &mut grad,
            "l1",
            l1,
            (&batch.obs, &pw.l1w, &pf.h1),
            &mut dh1,
            None,
        );
        (loss, grad, [sm.probs, sm.log_probs, sm.log_prob_c])
    }
}
