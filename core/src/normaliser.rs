//! Running mean and variance (Chan's parallel update), as the reference's `RunningMeanStd`:
//! mean 0, var 1, count 1e-4 at start; batches contribute their unbiased variance. Kept in
//! f64 so that checkpoints (JSON) round-trip it exactly.

use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Tensor};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunningMeanStd {
    pub mean: Vec<f64>,
    pub var: Vec<f64>,
    pub count: f64,
}

impl RunningMeanStd {
    pub fn new(dim: usize) -> Self {
        Self { mean: vec![0.0; dim], var: vec![1.0; dim], count: 1e-4 }
    }

    pub fn dim(&self) -> usize {
        self.mean.len()
    }

    /// Merge a batch given by its mean, variance and size.
    pub fn update_from_moments(&mut self, batch_mean: &[f64], batch_var: &[f64], batch_count: f64) {
        let total = self.count + batch_count;
        for i in 0..self.mean.len() {
            let delta = batch_mean[i] - self.mean[i];
            let m2 = self.var[i] * self.count
                + batch_var[i] * batch_count
                + delta * delta * self.count * batch_count / total;
            self.mean[i] += delta * batch_count / total;
            self.var[i] = m2 / total;
        }
        self.count = total;
    }

    /// Merge a batch of rows [N, D] (unbiased batch variance, as torch.var).
    pub fn update(&mut self, batch: &Tensor) {
        let batch = batch.detach().to_kind(Kind::Double).reshape([-1, self.dim() as i64]);
        let n = batch.size()[0];
        if n == 0 {
            return;
        }
        let mean = Vec::<f64>::try_from(batch.mean_dim(0, false, Kind::Double)).unwrap_or_default();
        let var = if n > 1 {
            Vec::<f64>::try_from(batch.var_dim(0, true, false)).unwrap_or_default()
        } else {
            vec![0.0; self.dim()]
        };
        self.update_from_moments(&mean, &var, n as f64);
    }

    /// (mean, 1 / sqrt(var + 1e-8)) as f32 tensors for normalising inputs.
    pub fn tensors(&self, device: Device) -> (Tensor, Tensor) {
        let mean: Vec<f32> = self.mean.iter().map(|&m| m as f32).collect();
        let inv_std: Vec<f32> = self.var.iter().map(|&v| (1.0 / (v + 1e-8).sqrt()) as f32).collect();
        (Tensor::from_slice(&mean).to(device), Tensor::from_slice(&inv_std).to(device))
    }
}
