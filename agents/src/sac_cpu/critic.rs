//! The attention critic on the CPU path (eq. 5-7): its inputs, encodings, attention and head,
//! forward, and backward to its weights (the critic loss) or to the own actions (the policy
//! loss).

use rayon::prelude::*;

use super::buf::{scratch, zeroed, Buf};
use super::*;
use crate::kernels::{matmul, multi_linear, multi_linear_backward, View};
use crate::kernels::{Activation, LayerGrads};

/// One critic's weights.
pub(super) struct CriticWeights<'a> {
    pub(super) gw: &'a [f32],
    pub(super) gb: &'a [f32],
    pub(super) wk: &'a [f32],
    pub(super) wq: &'a [f32],
    pub(super) f1w: &'a [f32],
    pub(super) f1b: &'a [f32],
    pub(super) f2w: &'a [f32],
    pub(super) f2b: &'a [f32],
}

impl<'a> CriticWeights<'a> {
    pub(super) fn read(layout: &Layout, flat: &'a [f32], prefix: &str) -> Self {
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
pub(super) struct CriticGrads<'a> {
    pub(super) gw: &'a mut [f32],
    pub(super) gb: &'a mut [f32],
    pub(super) wk: &'a mut [f32],
    pub(super) wq: &'a mut [f32],
    pub(super) f1w: &'a mut [f32],
    pub(super) f1b: &'a mut [f32],
    pub(super) f2w: &'a mut [f32],
    pub(super) f2b: &'a mut [f32],
}

/// The critic's input `[o_i, onehot(k), a^c_i]` (the action masked to option `k`'s dimensions
/// when `masked`) for `rows` rows of option `opt(row)`.
#[allow(clippy::too_many_arguments)]
pub(super) fn critic_input(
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
pub(super) fn own_inputs(
    d: &Dims,
    obs: &[f32],
    own: &[f32],
    masked: bool,
    dim_option: &[usize],
) -> Buf {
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
pub(super) fn taken_inputs(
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
pub(super) struct Attention {
    /// `[N, K', B, A]`, `[N, B, A]`.
    pub(super) query: Buf,
    pub(super) key: Buf,
    /// `[N, K', B, N]`, zero at `j = i`.
    pub(super) alpha: Buf,
    /// `[N, K', B, E]`.
    pub(super) v: Buf,
}

/// `v_i` for own encodings `g_own` `[N, K', B, E]` over the others' `g_other` `[N, B, E]`.
pub(super) fn attend(
    d: &Dims,
    kk: usize,
    w: &CriticWeights,
    g_own: &[f32],
    g_other: &[f32],
) -> Attention {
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
pub(super) struct CriticForward {
    /// Own options `K'`: `K` (every option) or 1 (the option taken).
    pub(super) kk: usize,
    /// `[N, K' B, I]` and `[N, K' B, E]`.
    pub(super) own_in: Buf,
    pub(super) g_own: Buf,
    /// `[N, B, E]`; `None` when the others are encoded as the own rows (the option taken).
    pub(super) g_other: Option<Buf>,
    pub(super) attention: Option<Attention>,
    /// `[N, K' B, H]`, `[N, K' B]`.
    pub(super) z1: Buf,
    pub(super) q: Buf,
}

impl CriticForward {
    pub(super) fn g_other(&self) -> &[f32] {
        self.g_other.as_deref().unwrap_or(&self.g_own)
    }
}

pub(super) fn encode(d: &Dims, w: &CriticWeights, x: &[f32], rows: usize) -> Buf {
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
pub(super) fn critic_head(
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
pub(super) fn agent_rows(x: &[f32], ag: usize, rows: usize, width: usize) -> View<'_> {
    View::new(&x[ag * rows * width..(ag + 1) * rows * width], rows, width)
}

/// `f_i`'s first layer on `[g_i, v_i]` without the concatenation: `relu(g W_a + v W_b + b)`,
/// `W_a` and `W_b` the first and last `E` rows of the `[2E, H]` weights (`v = 0`, no `W_b`
/// term, with one agent).
pub(super) fn head_f1(
    d: &Dims,
    w: &CriticWeights,
    rows: usize,
    g: &[f32],
    v: Option<&[f32]>,
    z1: &mut [f32],
) {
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
pub(super) fn head_f1_backward(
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
pub(super) fn critic_forward(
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
pub(super) fn critic_forward_taken(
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
pub(super) enum CriticBackward<'a, 'g> {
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
/// encoding. One function, longer than most: the attention's backward pass reads best in one
/// piece, beside the forward pass it undoes.
pub(super) fn critic_backward(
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
