//! Adam (Kingma and Ba) over a fixed list of tensors, with its state in plain tensors so that a
//! checkpoint can hold it (tch's optimiser does not expose its moments).

use tch::{Kind, Tensor};

/// One Adam optimiser over a group of parameters.
#[derive(Debug)]
pub struct Adam {
    params: Vec<Tensor>,
    m: Vec<Tensor>,
    v: Vec<Tensor>,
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
    /// An optimiser for `params` (shallow clones of the variables it updates).
    pub fn new(params: Vec<Tensor>, lr: f64, clip: Option<f64>) -> Self {
        let m = params.iter().map(|p| p.zeros_like()).collect();
        let v = params.iter().map(|p| p.zeros_like()).collect();
        Self {
            params,
            m,
            v,
            steps: 0,
            lr,
            betas: (0.9, 0.999),
            eps: 1e-8,
            clip,
        }
    }

    /// Clears the gradients of the parameters.
    pub fn zero_grad(&mut self) {
        for p in &mut self.params {
            p.zero_grad();
        }
    }

    /// One step on the current gradients; returns the gradient norm before clipping.
    pub fn step(&mut self) -> f64 {
        tch::no_grad(|| {
            let grads: Vec<Tensor> = self
                .params
                .iter()
                .map(|p| {
                    let g = p.grad();
                    if g.defined() {
                        g
                    } else {
                        p.zeros_like()
                    }
                })
                .collect();
            let norm = grads
                .iter()
                .map(|g| g.square().sum(Kind::Float))
                .fold(Tensor::from(0f32), |a, b| a + b)
                .sqrt()
                .double_value(&[]);
            let scale = match self.clip {
                Some(c) if norm > c => c / (norm + 1e-12),
                _ => 1.0,
            };
            self.steps += 1;
            let (b1, b2) = self.betas;
            let c1 = 1.0 - b1.powi(self.steps as i32);
            let c2 = 1.0 - b2.powi(self.steps as i32);
            for i in 0..self.params.len() {
                let g = &grads[i] * scale;
                let m = &self.m[i] * b1 + &g * (1.0 - b1);
                let v = &self.v[i] * b2 + g.square() * (1.0 - b2);
                let update = (&m / c1) / ((&v / c2).sqrt() + self.eps) * self.lr;
                let p = &self.params[i] - update;
                self.params[i].copy_(&p);
                self.m[i].copy_(&m);
                self.v[i].copy_(&v);
            }
            norm
        })
    }

    /// The moments as named tensors (`m.<i>`, `v.<i>`), for a checkpoint.
    pub fn state(&self) -> Vec<(String, Tensor)> {
        let mut out = Vec::with_capacity(2 * self.m.len());
        for (i, (m, v)) in self.m.iter().zip(&self.v).enumerate() {
            out.push((format!("m.{i}"), m.shallow_clone()));
            out.push((format!("v.{i}"), v.shallow_clone()));
        }
        out
    }

    /// Restores the moments saved by [`Adam::state`]; `get` looks a name up.
    pub fn load_state(
        &mut self,
        steps: i64,
        mut get: impl FnMut(&str) -> Option<Tensor>,
    ) -> Result<(), String> {
        for i in 0..self.m.len() {
            for (name, dst) in [("m", &mut self.m[i]), ("v", &mut self.v[i])] {
                let key = format!("{name}.{i}");
                let src = get(&key).ok_or_else(|| format!("optimiser state {key} is missing"))?;
                if src.size() != dst.size() {
                    return Err(format!(
                        "optimiser state {key} has shape {:?}, expected {:?}",
                        src.size(),
                        dst.size()
                    ));
                }
                tch::no_grad(|| dst.copy_(&src));
            }
        }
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
