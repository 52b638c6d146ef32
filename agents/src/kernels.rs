//! The update's per-agent layers on the CPU on the `gemm` crate, outside libtorch: the
//! building block of issue 45's CPU path (`crate::sac_cpu`, `sac.cpu_kernels`).
//!
//! Why: at the update's shapes (a few thousand rows by 29 to 64 columns, six agents) libtorch's
//! update ran at 4.45x its floating-point limit (`docs/results/benchmarks/update-limit-before.json`):
//! libtorch's batched product loops over the agents with a fork and join of both threads each,
//! and MKL's small products are slow on this AMD host. Here each agent's product runs on one
//! thread, the agents share the threads as tasks (rayon), and the bias and the activation are
//! applied to each block of rows while it is still in cache: over one update's layers 1.96x
//! libtorch's (`docs/results/benchmarks/products.json`).
//!
//! The layer is [`crate::nets::MultiLinear`] followed by an activation, with the same layout:
//! inputs `[N, rows, in]`, weights `[N, in, out]`, biases `[N, out]`, outputs `[N, rows, out]`,
//! all row-major `f32`. [`multi_linear`] is the forward pass; [`multi_linear_backward`] the
//! backward pass from the output's gradient to the input's, the weights' and the biases'.
//! Both are held equal to libtorch's (`tests` below).

// The `gemm` crate's one entry point takes raw pointers and strides: `matmul` checks every
// bound it relies on, and this is the only `unsafe` of the workspace's own code.
#![allow(unsafe_code)]

use gemm::{gemm, Parallelism};
use rayon::prelude::*;

/// Rows of one block: the bias, the product and the activation of a block run back to back, so
/// the block (`ROWS_PER_BLOCK x out` floats, 64 KiB at 64 columns) stays in the core's cache.
const ROWS_PER_BLOCK: usize = 256;

/// A matrix in a slice: `rows x cols`, element `(r, c)` at `r * rs + c * cs`.
#[derive(Debug, Clone, Copy)]
pub struct View<'a> {
    data: &'a [f32],
    rows: usize,
    cols: usize,
    rs: usize,
    cs: usize,
}

impl<'a> View<'a> {
    /// The row-major `rows x cols` matrix of `data`.
    ///
    /// # Panics
    /// If `data` does not hold exactly `rows * cols` numbers.
    pub fn new(data: &'a [f32], rows: usize, cols: usize) -> Self {
        assert_eq!(data.len(), rows * cols, "a {rows} x {cols} matrix");
        Self {
            data,
            rows,
            cols,
            rs: cols,
            cs: 1,
        }
    }

    /// The transpose, without a copy.
    pub fn t(self) -> Self {
        Self {
            rows: self.cols,
            cols: self.rows,
            rs: self.cs,
            cs: self.rs,
            ..self
        }
    }

    /// Rows `start..start + n`.
    fn rows(self, start: usize, n: usize) -> Self {
        assert!(start + n <= self.rows);
        Self {
            data: &self.data[(start * self.rs).min(self.data.len())..],
            rows: n,
            ..self
        }
    }

    /// Whether every element lies in the slice.
    fn in_bounds(&self) -> bool {
        self.rows == 0
            || self.cols == 0
            || (self.rows - 1) * self.rs + (self.cols - 1) * self.cs < self.data.len()
    }
}

/// `dst <- a b` (or `dst <- dst + a b` with `accumulate`), `dst` row-major `a.rows x b.cols`.
///
/// # Panics
/// If the shapes do not agree.
pub fn matmul(dst: &mut [f32], a: View, b: View, accumulate: bool) {
    let (m, k, n) = (a.rows, a.cols, b.cols);
    assert_eq!(b.rows, k, "inner dimensions");
    assert_eq!(dst.len(), m * n, "destination of {m} x {n}");
    assert!(a.in_bounds() && b.in_bounds());
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        if !accumulate {
            dst.fill(0.0);
        }
        return;
    }
    // SAFETY: every index gemm reads or writes is `(r, c)` of one of the three matrices, with
    // `r` and `c` within their shapes, and `in_bounds` (and the length of `dst`) put each such
    // element inside its slice; `dst` is borrowed mutably, so it overlaps neither input.
    unsafe {
        gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            n as isize,
            accumulate,
            a.data.as_ptr(),
            a.cs as isize,
            a.rs as isize,
            b.data.as_ptr(),
            b.cs as isize,
            b.rs as isize,
            if accumulate { 1.0 } else { 0.0 },
            1.0,
            false,
            false,
            false,
            Parallelism::None,
        );
    }
}

/// What follows the product.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Activation {
    /// Nothing: `y = x w + b`.
    Identity,
    /// `y = max(x w + b, 0)`.
    Relu,
}

/// The sizes of `N` layers applied at once.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LayerShape {
    /// Agents `N`: independent layers.
    pub agents: usize,
    /// Rows of each agent's input.
    pub rows: usize,
    /// Input width.
    pub inputs: usize,
    /// Output width.
    pub outputs: usize,
}

impl LayerShape {
    fn check(&self, x: usize, w: usize, b: usize, y: usize) {
        let LayerShape {
            agents: n,
            rows: r,
            inputs: i,
            outputs: o,
        } = *self;
        assert_eq!(x, n * r * i, "input of {self:?}");
        assert_eq!(w, n * i * o, "weights of {self:?}");
        assert_eq!(b, n * o, "biases of {self:?}");
        assert_eq!(y, n * r * o, "output of {self:?}");
    }
}

/// One agent's layer: `y = act(x w + b)`, block by block of rows.
fn linear(x: View, w: View, b: &[f32], act: Activation, y: &mut [f32]) {
    let out = w.cols;
    for (block, y) in y.chunks_mut(ROWS_PER_BLOCK * out).enumerate() {
        let rows = y.len() / out;
        for row in y.chunks_exact_mut(out) {
            row.copy_from_slice(b);
        }
        matmul(y, x.rows(block * ROWS_PER_BLOCK, rows), w, true);
        if act == Activation::Relu {
            for v in y.iter_mut() {
                *v = v.max(0.0);
            }
        }
    }
}

/// `y = act(x w + b)` for each of `N` agents, the agents as parallel tasks (the layout of
/// [`crate::nets::MultiLinear`]; biases `[N, out]`).
///
/// # Panics
/// If a slice's length does not match `shape`.
pub fn multi_linear(
    shape: LayerShape,
    x: &[f32],
    w: &[f32],
    b: &[f32],
    act: Activation,
    y: &mut [f32],
) {
    shape.check(x.len(), w.len(), b.len(), y.len());
    let LayerShape {
        rows,
        inputs,
        outputs,
        ..
    } = shape;
    y.par_chunks_mut((rows * outputs).max(1))
        .zip(x.par_chunks((rows * inputs).max(1)))
        .zip(w.par_chunks((inputs * outputs).max(1)))
        .zip(b.par_chunks(outputs.max(1)))
        .for_each(|(((y, x), w), b)| {
            linear(
                View::new(x, rows, inputs),
                View::new(w, inputs, outputs),
                b,
                act,
                y,
            )
        });
}

/// Where [`multi_linear_backward`] writes the gradients, each `None` when not wanted. The
/// weights' and biases' gradients are added to what the slices hold (as libtorch accumulates
/// `.grad`); the input's gradient is written over.
#[derive(Debug)]
pub struct LayerGrads<'a> {
    /// `[N, rows, in]`.
    pub x: Option<&'a mut [f32]>,
    /// `[N, in, out]`.
    pub w: Option<&'a mut [f32]>,
    /// `[N, out]`.
    pub b: Option<&'a mut [f32]>,
}

/// The backward pass of [`multi_linear`]: from `dy` (the gradient of the output `y` it
/// returned) to the gradients of `x`, `w` and `b`. `dy` is overwritten by the gradient before
/// the activation (`dy * act'(y)`).
///
/// # Panics
/// If a slice's length does not match `shape`.
pub fn multi_linear_backward(
    shape: LayerShape,
    x: &[f32],
    w: &[f32],
    y: &[f32],
    act: Activation,
    dy: &mut [f32],
    grads: LayerGrads,
) {
    shape.check(x.len(), w.len(), shape.agents * shape.outputs, y.len());
    assert_eq!(dy.len(), y.len(), "gradient of the output of {shape:?}");
    let LayerShape {
        agents,
        rows,
        inputs,
        outputs,
    } = shape;
    let (sx, sw, sy) = (
        (rows * inputs).max(1),
        (inputs * outputs).max(1),
        (rows * outputs).max(1),
    );
    // Each agent's gradients as optional disjoint chunks.
    fn split(v: Option<&mut [f32]>, each: usize, agents: usize) -> Vec<Option<&mut [f32]>> {
        match v {
            Some(v) => v.chunks_mut(each).map(Some).collect(),
            None => (0..agents).map(|_| None).collect(),
        }
    }
    if let Some(g) = &grads.x {
        assert_eq!(g.len(), x.len(), "gradient of the input of {shape:?}");
    }
    if let Some(g) = &grads.w {
        assert_eq!(g.len(), w.len(), "gradient of the weights of {shape:?}");
    }
    if let Some(g) = &grads.b {
        assert_eq!(
            g.len(),
            agents * outputs,
            "gradient of the biases of {shape:?}"
        );
    }
    let gx = split(grads.x, sx, agents);
    let gw = split(grads.w, sw, agents);
    let gb = split(grads.b, outputs.max(1), agents);
    dy.par_chunks_mut(sy)
        .zip(y.par_chunks(sy))
        .zip(x.par_chunks(sx))
        .zip(w.par_chunks(sw))
        .zip(gx.into_par_iter().zip(gw).zip(gb))
        .for_each(|((((dy, y), x), w), ((gx, gw), gb))| {
            if act == Activation::Relu {
                // A select, not a branch: the signs of a layer's outputs are a coin toss.
                for (d, &v) in dy.iter_mut().zip(y) {
                    *d = if v > 0.0 { *d } else { 0.0 };
                }
            }
            let dz = View::new(dy, rows, outputs);
            let x = View::new(x, rows, inputs);
            if let Some(gw) = gw {
                matmul(gw, x.t(), dz, true);
            }
            if let Some(gb) = gb {
                for row in dy.chunks_exact(outputs) {
                    for (g, d) in gb.iter_mut().zip(row) {
                        *g += d;
                    }
                }
            }
            if let Some(gx) = gx {
                matmul(gx, dz, View::new(w, inputs, outputs).t(), false);
            }
        });
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{nn, Device, Kind, Tensor};

    fn vec(t: &Tensor) -> Vec<f32> {
        Vec::<f32>::try_from(t.contiguous().view([-1])).unwrap()
    }

    fn max_diff(a: &[f32], b: &[f32]) -> f32 {
        assert_eq!(a.len(), b.len());
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f32::max)
    }

    #[test]
    fn matmul_of_transposed_views_equals_the_product_of_the_transposes() {
        // a: 2 x 3, b: 2 x 4; a^T b is 3 x 4.
        let a = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0];
        let b = [1.0, 0.0, -1.0, 2.0, 0.5, 1.0, 1.0, 0.0];
        let mut got = vec![1.0; 12];
        matmul(
            &mut got,
            View::new(&a, 2, 3).t(),
            View::new(&b, 2, 4),
            false,
        );
        let want = Tensor::from_slice(&a)
            .view([2, 3])
            .tr()
            .mm(&Tensor::from_slice(&b).view([2, 4]));
        assert_eq!(got, vec(&want));
        // Accumulating adds the product again.
        matmul(&mut got, View::new(&a, 2, 3).t(), View::new(&b, 2, 4), true);
        assert_eq!(got, vec(&(want * 2.0)));
    }

    #[test]
    #[should_panic(expected = "inner dimensions")]
    fn matmul_refuses_shapes_that_do_not_agree() {
        let mut dst = vec![0.0; 4];
        matmul(
            &mut dst,
            View::new(&[0.0; 6], 2, 3),
            View::new(&[0.0; 4], 2, 2),
            false,
        );
    }

    /// The layer and its gradients against libtorch's MultiLinear and activation, at shapes
    /// that cross a block of rows and at the update's narrow outputs.
    #[test]
    fn multi_linear_and_its_backward_equal_libtorchs_values_and_gradients() {
        tch::manual_seed(7);
        for (rows, inputs, outputs, act) in [
            (300, 29, 64, Activation::Relu),
            (600, 64, 64, Activation::Relu),
            (513, 64, 1, Activation::Identity),
            (5, 39, 8, Activation::Identity),
        ] {
            let n = 6;
            let vs = nn::VarStore::new(Device::Cpu);
            let layer = crate::nets::MultiLinear::new(&vs.root(), n, inputs, outputs);
            let x = Tensor::randn([n, rows, inputs], (Kind::Float, Device::Cpu))
                .set_requires_grad(true);
            let z = layer.forward(&x);
            let want = match act {
                Activation::Relu => z.relu(),
                Activation::Identity => z,
            };
            let dy = Tensor::randn([n, rows, outputs], (Kind::Float, Device::Cpu));
            // The output's gradient is `dy`.
            (&want * &dy).sum(Kind::Float).backward();

            let shape = LayerShape {
                agents: n as usize,
                rows: rows as usize,
                inputs: inputs as usize,
                outputs: outputs as usize,
            };
            let (xs, ws, bs) = (vec(&x), vec(&layer.w), vec(&layer.b));
            let mut y = vec![f32::NAN; shape.agents * shape.rows * shape.outputs];
            multi_linear(shape, &xs, &ws, &bs, act, &mut y);
            let tag = format!("{shape:?}");
            assert!(max_diff(&y, &vec(&want)) < 1e-4, "{tag}: outputs");

            let mut d = vec(&dy);
            let mut gx = vec![f32::NAN; xs.len()];
            // The weights' and biases' gradients accumulate: start them at one, as libtorch would
            // add to a gradient already there.
            let mut gw = vec![1.0; ws.len()];
            let mut gb = vec![1.0; bs.len()];
            multi_linear_backward(
                shape,
                &xs,
                &ws,
                &y,
                act,
                &mut d,
                LayerGrads {
                    x: Some(&mut gx),
                    w: Some(&mut gw),
                    b: Some(&mut gb),
                },
            );
            assert!(
                max_diff(&gx, &vec(&x.grad())) < 1e-4,
                "{tag}: input gradient"
            );
            assert!(
                max_diff(&gw, &vec(&(layer.w.grad() + 1.0))) < 1e-3,
                "{tag}: weight gradient"
            );
            assert!(
                max_diff(&gb, &vec(&(layer.b.grad() + 1.0))) < 1e-3,
                "{tag}: bias gradient"
            );
        }
    }

    #[test]
    fn the_backward_computes_only_the_gradients_asked_for() {
        let shape = LayerShape {
            agents: 2,
            rows: 3,
            inputs: 2,
            outputs: 2,
        };
        let x = [
            1.0, -1.0, 0.5, 2.0, -3.0, 1.0, 1.0, 1.0, 0.0, 2.0, -1.0, 0.5,
        ];
        let w = [0.5, -0.5, 1.0, 0.25, -1.0, 2.0, 0.5, 0.5];
        let mut y = vec![0.0; 12];
        multi_linear(shape, &x, &w, &[0.0; 4], Activation::Relu, &mut y);
        let mut dy = vec![1.0; 12];
        let mut gb = vec![0.0; 4];
        multi_linear_backward(
            shape,
            &x,
            &w,
            &y,
            Activation::Relu,
            &mut dy,
            LayerGrads {
                x: None,
                w: None,
                b: Some(&mut gb),
            },
        );
        // The bias gradient counts the rows whose output was positive, per agent and column.
        let positive = |agent: usize, col: usize| {
            (0..3).filter(|r| y[agent * 6 + r * 2 + col] > 0.0).count() as f32
        };
        assert_eq!(
            gb,
            vec![
                positive(0, 0),
                positive(0, 1),
                positive(1, 0),
                positive(1, 1)
            ]
        );
        assert!(gb.iter().any(|&g| g < 3.0), "the ReLU masked some rows");
    }
}
