//! Adam (PyTorch's update rule, no weight decay) over an explicit list of parameters, with a
//! state that can be saved and restored exactly, since resume must continue bit for bit.

use std::collections::HashMap;
use tch::{Kind, Tensor};

pub struct Adam {
    names: Vec<String>,
    params: Vec<Tensor>,
    exp_avg: Vec<Tensor>,
    exp_avg_sq: Vec<Tensor>,
    step: i64,
    lr: f64,
    eps: f64,
    betas: (f64, f64),
}

impl Adam {
    pub fn new(named_params: Vec<(String, Tensor)>, lr: f64, eps: f64) -> Self {
        let (names, params): (Vec<_>, Vec<_>) = named_params.into_iter().unzip();
        let zeros = |p: &Tensor| p.zeros_like().detach();
        Self {
            exp_avg: params.iter().map(zeros).collect(),
            exp_avg_sq: params.iter().map(zeros).collect(),
            names,
            params,
            step: 0,
            lr,
            eps,
            betas: (0.9, 0.999),
        }
    }

    pub fn zero_grad(&mut self) {
        for p in &self.params {
            let mut grad = p.grad();
            if grad.defined() {
                let _ = grad.zero_();
            }
        }
    }

    /// Clip the gradient norm of a subset of the parameters (those whose name starts with
    /// `prefix`; "" for all) to `max_norm`; returns the norm before clipping.
    pub fn clip_grad_norm(&self, prefix: &str, max_norm: f64) -> f64 {
        let grads: Vec<Tensor> = self
            .names
            .iter()
            .zip(&self.params)
            .filter(|(n, _)| n.starts_with(prefix))
            .map(|(_, p)| p.grad())
            .filter(Tensor::defined)
            .collect();
        if grads.is_empty() {
            return 0.0;
        }
        let total = tch::no_grad(|| {
            let squares: Vec<Tensor> = grads.iter().map(|g| g.square().sum(Kind::Float)).collect();
            Tensor::stack(&squares, 0).sum(Kind::Float).sqrt().double_value(&[])
        });
        let scale = max_norm / (total + 1e-6);
        if scale < 1.0 {
            tch::no_grad(|| {
                for g in &grads {
                    let _ = g.shallow_clone().g_mul_scalar_(scale);
                }
            });
        }
        total
    }

    pub fn step(&mut self) {
        self.step += 1;
        let (b1, b2) = self.betas;
        let bias1 = 1.0 - b1.powi(self.step as i32);
        let bias2 = 1.0 - b2.powi(self.step as i32);
        tch::no_grad(|| {
            for ((p, m), v) in self.params.iter().zip(&mut self.exp_avg).zip(&mut self.exp_avg_sq) {
                let grad = p.grad();
                if !grad.defined() {
                    continue;
                }
                let _ = m.g_mul_scalar_(b1).g_add_(&(&grad * (1.0 - b1)));
                let _ = v.g_mul_scalar_(b2).g_add_(&(grad.square() * (1.0 - b2)));
                let denom = (v.sqrt() / bias2.sqrt()) + self.eps;
                let update = m.shallow_clone() / denom * (self.lr / bias1);
                let _ = p.shallow_clone().g_sub_(&update);
            }
        });
    }

    /// Named state tensors (moments and the step count) for saving.
    pub fn state(&self, prefix: &str) -> Vec<(String, Tensor)> {
        let mut out = vec![(format!("{prefix}.step"), Tensor::from_slice(&[self.step]))];
        for (i, name) in self.names.iter().enumerate() {
            out.push((format!("{prefix}.exp_avg.{name}"), self.exp_avg[i].shallow_clone()));
            out.push((format!("{prefix}.exp_avg_sq.{name}"), self.exp_avg_sq[i].shallow_clone()));
        }
        out
    }

    /// Restore the state saved by [`Adam::state`]; every tensor must be present with its shape.
    pub fn load_state(&mut self, prefix: &str, tensors: &HashMap<String, Tensor>) -> anyhow::Result<()> {
        let get = |key: String| tensors.get(&key).ok_or_else(|| anyhow::anyhow!("optimiser state lacks `{key}`"));
        self.step = get(format!("{prefix}.step"))?.int64_value(&[0]);
        for i in 0..self.names.len() {
            let name = &self.names[i];
            for (key, slot) in [("exp_avg", &mut self.exp_avg[i]), ("exp_avg_sq", &mut self.exp_avg_sq[i])] {
                let saved = get(format!("{prefix}.{key}.{name}"))?;
                anyhow::ensure!(
                    saved.size() == slot.size(),
                    "optimiser state `{prefix}.{key}.{name}` has the wrong shape"
                );
                tch::no_grad(|| slot.copy_(saved));
            }
        }
        Ok(())
    }
}
