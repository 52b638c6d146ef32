//! Adam (Kingma and Ba) over a fixed list of tensors, with its state in plain tensors so that a
//! checkpoint can hold it (tch's optimiser does not expose its moments).
//!
//! The parameters are moved into one flat buffer ([`flatten`]: each variable becomes a view of
//! it), and the moments are flat too, so a step is about ten operations on three long tensors
//! whatever the number of parameters, not some twenty per parameter (on the CPU each libtorch
//! operation costs a dispatch and a fork and join of its threads). The clipping scale stays on
//! the device, so a step reads nothing back to the host. On the CPU the update's time did not
//! change measurably (`docs/results/benchmarks/update-flat-adam.json`).

use tch::{Kind, Tensor};

/// Moves `vars` into one new flat buffer and returns it: afterwards each variable is a view of
/// its slice (`set_data`, so every handle to it, the var store's included, sees the buffer), in
/// the order given. An in-place operation on the buffer changes them all at once.
pub fn flatten(vars: &[Tensor]) -> Tensor {
    tch::no_grad(|| {
        let Some(first) = vars.first() else {
            return Tensor::zeros([0], (Kind::Float, tch::Device::Cpu));
        };
        let flat = Tensor::cat(
            &vars
                .iter()
                .map(|v| v.detach().reshape([-1]))
                .collect::<Vec<_>>(),
            0,
        )
        .to_kind(first.kind());
        for (v, slice) in vars.iter().zip(views(&flat, vars)) {
            v.shallow_clone().set_data(&slice);
        }
        flat
    })
}

/// Each of `like`'s slices of `flat` (laid out as [`flatten`] lays them), as views shaped as
/// the tensors of `like`.
fn views(flat: &Tensor, like: &[Tensor]) -> Vec<Tensor> {
    let mut offset = 0;
    like.iter()
        .map(|p| {
            let n = p.numel() as i64;
            let v = flat.narrow(0, offset, n).view(p.size().as_slice());
            offset += n;
            v
        })
        .collect()
}

/// One Adam optimiser over a group of parameters.
#[derive(Debug)]
pub struct Adam {
    /// The parameters, views of `flat`.
    params: Vec<Tensor>,
    /// Every parameter's values, one after another.
    flat: Tensor,
    /// The moments, laid out as `flat`.
    m: Tensor,
    v: Tensor,
    /// Steps taken.
    pub steps: i64,
    /// Learning rate.
    pub lr: f64,
    /// `beta_1`, `beta_2`.
    pub betas: (f64, f64),
    /// `epsilon`.
    pub eps: f64,
    /// Global gradient-norm clip (`None`: no clipping).
    pub clip: Option<f64>,
}

impl Adam {
    /// An optimiser for `params` (shallow clones of the variables it updates); moves them into
    /// one flat buffer ([`flatten`]).
    pub fn new(params: Vec<Tensor>, lr: f64, clip: Option<f64>) -> Self {
        let flat = flatten(&params);
        Self {
            m: flat.zeros_like(),
            v: flat.zeros_like(),
            params,
            flat,
            steps: 0,
            lr,
            betas: (0.9, 0.999),
            eps: 1e-8,
            clip,
        }
    }

    /// The parameters' flat buffer (each parameter is a view of it), in the order they were
    /// given: what the target networks' averages move towards.
    pub fn flat(&self) -> &Tensor {
        &self.flat
    }

    /// Clears the gradients of the parameters.
    pub fn zero_grad(&mut self) {
        for p in &mut self.params {
            p.zero_grad();
        }
    }

    /// One step on the current gradients: `m <- b1 m + (1 - b1) g`, `v <- b2 v + (1 - b2) g^2`,
    /// `p <- p - lr (m / c1) / (sqrt(v / c2) + eps)` with the bias corrections `c1`, `c2`, on the
    /// gradient scaled by `min(1, clip / |g|)` where a clip is set. Reads nothing back to the
    /// host.
    pub fn step(&mut self) {
        tch::no_grad(|| {
            let grads: Vec<Tensor> = self
                .params
                .iter()
                .map(|p| {
                    let g = p.grad();
                    if g.defined() {
                        g.reshape([-1])
                    } else {
                        p.zeros_like().reshape([-1])
                    }
                })
                .collect();
            self.apply(Tensor::cat(&grads, 0));
        })
    }

    /// One step with `grad`, the gradient of every parameter laid out as the flat buffer (what
    /// [`Adam::step`] gathers from the parameters' `.grad`): the CPU path of the update
    /// computes its gradients itself.
    ///
    /// # Panics
    /// If `grad` is not a vector of the buffer's length.
    pub fn step_with(&mut self, grad: &Tensor) {
        assert_eq!(
            grad.size(),
            self.flat.size(),
            "a gradient laid out as the parameters' flat buffer"
        );
        self.apply(grad.to_kind(self.flat.kind()))
    }

    /// Clipping, the moments and the step, from the flat gradient `g`.
    fn apply(&mut self, mut g: Tensor) {
        tch::no_grad(|| {
            if let Some(c) = self.clip {
                let norm = g.square().sum(Kind::Float).sqrt();
                let scale = (norm + 1e-12).reciprocal().g_mul_scalar(c).clamp_max(1.0);
                g *= scale;
            }
            self.steps += 1;
            let (b1, b2) = self.betas;
            let c1 = 1.0 - b1.powi(self.steps as i32);
            let c2 = 1.0 - b2.powi(self.steps as i32);
            let _ = self.m.lerp_(&g, 1.0 - b1);
            let _ = self
                .v
                .g_mul_scalar_(b2)
                .addcmul_(&g, &g.g_mul_scalar(1.0 - b2));
            let denom = self
                .v
                .sqrt()
                .g_div_scalar_(c2.sqrt())
                .g_add_scalar_(self.eps);
            let _ = self
                .flat
                .addcdiv_(&self.m.g_mul_scalar(-self.lr / c1), &denom);
        })
    }

    /// The moments as named tensors (`m.<i>`, `v.<i>`, one per parameter), for a checkpoint.
    pub fn state(&self) -> Vec<(String, Tensor)> {
        let mut out = Vec::with_capacity(2 * self.params.len());
        for (i, (m, v)) in views(&self.m, &self.params)
            .into_iter()
            .zip(views(&self.v, &self.params))
            .enumerate()
        {
            out.push((format!("m.{i}"), m));
            out.push((format!("v.{i}"), v));
        }
        out
    }

    /// The sum of every moment, one value: not finite when one of them is not (or when they sum
    /// past what a double holds).
    pub fn moments_sum(&self) -> Tensor {
        self.m.sum(tch::Kind::Double) + self.v.sum(tch::Kind::Double)
    }

    /// Restores the moments saved by [`Adam::state`]; `get` looks a name up.
    pub fn load_state(
        &mut self,
        steps: i64,
        mut get: impl FnMut(&str) -> Option<Tensor>,
    ) -> Result<(), String> {
        // Every name and shape is checked before anything is written.
        let mut srcs = Vec::with_capacity(2 * self.params.len());
        for (i, p) in self.params.iter().enumerate() {
            for name in ["m", "v"] {
                let key = format!("{name}.{i}");
                let src = get(&key).ok_or_else(|| format!("optimiser state {key} is missing"))?;
                if src.size() != p.size() {
                    return Err(format!(
                        "optimiser state {key} has shape {:?}, expected {:?}",
                        src.size(),
                        p.size()
                    ));
                }
                srcs.push(src);
            }
        }
        let dsts: Vec<Tensor> = views(&self.m, &self.params)
            .into_iter()
            .zip(views(&self.v, &self.params))
            .flat_map(|(m, v)| [m, v])
            .collect();
        tch::no_grad(|| {
            for (mut dst, src) in dsts.into_iter().zip(&srcs) {
                dst.copy_(src);
            }
        });
        self.steps = steps;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn adam_minimises_a_quadratic() {
        let x = Tensor::from_slice(&[3.0f32, -2.0]).set_requires_grad(true);
        let mut sut = Adam::new(vec![x.shallow_clone()], 0.1, None);
        for _ in 0..300 {
            sut.zero_grad();
            let loss = (&x - Tensor::from_slice(&[1.0f32, 0.5]))
                .square()
                .sum(Kind::Float);
            loss.backward();
            sut.step();
        }
        let got: Vec<f32> = Vec::try_from(x.detach()).unwrap();
        assert!(
            (got[0] - 1.0).abs() < 1e-2 && (got[1] - 0.5).abs() < 1e-2,
            "{got:?}"
        );
    }

    #[test]
    fn first_adam_step_moves_each_parameter_by_the_learning_rate() {
        // With bias correction the first step is lr * g / |g| per coordinate.
        let x = Tensor::from_slice(&[1.0f32, 1.0]).set_requires_grad(true);
        let mut sut = Adam::new(vec![x.shallow_clone()], 0.01, None);
        sut.zero_grad();
        (&x * Tensor::from_slice(&[5.0f32, -0.1]))
            .sum(Kind::Float)
            .backward();
        sut.step();
        let got: Vec<f32> = Vec::try_from(x.detach()).unwrap();
        assert!(
            (got[0] - 0.99).abs() < 1e-5 && (got[1] - 1.01).abs() < 1e-5,
            "{got:?}"
        );
    }
}
