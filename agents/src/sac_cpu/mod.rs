//! The CPU path of [`crate::sac::Learner::update`] (issue 45): the same update, the networks of
//! [`crate::nets`] and the losses of [`crate::sac`], with the forward and backward passes written
//! out by hand on [`crate::kernels`] instead of run through libtorch's autograd.
//!
//! It is an implementation of that one definition, not a second model: it reads the learner's
//! own variables (the optimisers' flat buffers, [`Layout`]), draws its noise from libtorch's
//! generator in the order libtorch's path draws it, and hands its gradients to the same
//! optimisers; the temperatures, the targets' averages and the statistics are the shared code of
//! `sac.rs`. `agents/tests/cpu_path.rs` holds it equal to libtorch's path: the gradients of one
//! update, and the losses and weights over a hundred.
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

use crate::kernels::{multi_linear_backward, Activation, LayerGrads, LayerShape};
use crate::nets::{NetShape, LOG_STD_RANGE};

mod buf;
mod critic;
mod policy;

use buf::{scratch, Buf};
use critic::*;
use policy::*;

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
// The update.

/// The layouts of the learner's flat buffers.
#[derive(Debug)]
pub(crate) struct CpuPath {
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
    /// The batch's numbers; a batch whose tensors are not numbers on the CPU (options not
    /// integers) is an error, not a panic.
    pub(crate) fn new(b: &crate::buffer::Batch) -> Result<Self, crate::error::AgentError> {
        let floats = |t: &Tensor, what: &str| {
            Vec::<f32>::try_from(t.to_kind(Kind::Float).contiguous().view([-1])).map_err(|e| {
                crate::error::AgentError::Batch(format!("the batch's {what} on the host: {e}"))
            })
        };
        if b.option.kind() != Kind::Int64 {
            return Err(crate::error::AgentError::Batch(format!(
                "the batch's options are {:?}, not int64",
                b.option.kind()
            )));
        }
        Ok(Self {
            obs: floats(&b.obs, "observations")?,
            action: floats(&b.action, "actions")?,
            option: Vec::<i64>::try_from(b.option.contiguous().view([-1])).map_err(|e| {
                crate::error::AgentError::Batch(format!("the batch's options on the host: {e}"))
            })?,
            reward: floats(&b.reward, "rewards")?,
            next_obs: floats(&b.next_obs, "next observations")?,
            terminal: floats(&b.terminal, "terminals")?,
        })
    }
}

/// Rows `start..start + len` of the batch through every critic, each agent's own and the
/// others' actions (and options) the policy's draw `sm`: the block's sizes, the critics'
/// forward passes and their `Q`, `[N, len, K]` (the target and the policy step).
#[allow(clippy::too_many_arguments)]
fn critics_at_draw(
    d: &Dims,
    ws: &[CriticWeights],
    obs: &[f32],
    sm: &Sample,
    masked: bool,
    dim_option: &[usize],
    start: usize,
    len: usize,
) -> (Dims, Vec<CriticForward>, Vec<Vec<f32>>) {
    let db = Dims { b: len, ..*d };
    let obs = rows_of(obs, d, d.o, start, len);
    let action = rows_of(&sm.action, d, d.c, start, len);
    let option = options_of(&sm.option, d, start, len);
    let fs: Vec<CriticForward> = ws
        .iter()
        .map(|w| critic_forward(&db, w, &obs, &action, &action, &option, masked, dim_option))
        .collect();
    let qs = fs.iter().map(|f| option_last(&db, &f.q)).collect();
    (db, fs, qs)
}

/// The draw's `pi^d`, `log pi^d` and `log pi^c` of rows `start..start + len`, each
/// `[N, len, K]`.
fn draw_rows(d: &Dims, sm: &Sample, start: usize, len: usize) -> [Buf; 3] {
    [&sm.probs, &sm.log_probs, &sm.log_prob_c].map(|v| rows_of(v, d, d.k, start, len))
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
    /// `y = r + gamma^n (1 - done) V-bar(o')` (eq. 8 with eq. 4), `[N, B]`; `mask` is
    /// [`NetShape::option_mask`] (the learner's, for `nets::sample`).
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn target(
        &self,
        s: &NetShape,
        batch: &HostBatch,
        policy_flat: &[f32],
        critics_flat: &[f32],
        t: &Temperatures,
        discount: f32,
        mask: &Tensor,
    ) -> Vec<f32> {
        let d = Dims::new(s, batch.terminal.len());
        let dim_option = option_of_dim(s);
        let pw = PolicyWeights::read(&d, &self.policy, policy_flat, "policy");
        let pf = policy_forward(&d, &pw, &batch.next_obs);
        let sm = sample(&d, &pf, mask);
        drop(pf);
        let ws: Vec<CriticWeights> = (0..self.twins)
            .map(|i| CriticWeights::read(&self.critics, critics_flat, &format!("q{i}")))
            .collect();
        let (n, k, masked) = (d.n, d.k, self.masked);
        let parts: Vec<Vec<f32>> = blocks(d.b)
            .into_par_iter()
            .map(|(start, len)| {
                let (_, _, qs) = critics_at_draw(
                    &d,
                    &ws,
                    &batch.next_obs,
                    &sm,
                    masked,
                    &dim_option,
                    start,
                    len,
                );
                let (q, _) = twin_min(&qs);
                let [probs, logp, lpc] = draw_rows(&d, &sm, start, len);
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
    /// `(pi^d, log pi^d, log pi^c)`, each `[N, B, K]`, for the temperatures. One function,
    /// longer than most: the loss, its gradient at the sample and the policy's backward pass
    /// read in the order of eq. 9.
    pub(crate) fn policy_step(
        &self,
        s: &NetShape,
        batch: &HostBatch,
        policy_flat: &[f32],
        critics_flat: &[f32],
        t: &Temperatures,
        mask: &Tensor,
    ) -> (f64, Vec<f32>, [Vec<f32>; 3]) {
        let d = Dims::new(s, batch.terminal.len());
        let dim_option = option_of_dim(s);
        let pw = PolicyWeights::read(&d, &self.policy, policy_flat, "policy");
        let pf = policy_forward(&d, &pw, &batch.obs);
        let sm = sample(&d, &pf, mask);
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
                let (db, fs, qs) =
                    critics_at_draw(&d, &ws, &batch.obs, &sm, masked, &dim_option, start, len);
                let [probs, logp, lpc] = draw_rows(&d, &sm, start, len);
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
