//! The dense copy of the inference network ([`crate::encoder::Encoder`]): the GRU step and the
//! latent heads on row-major slices.

use super::kernels::{sigmoid_slice, tanh_slice};
use super::linear::{concat_rows, to_vec, DenseEmbedding, DenseLinear, DenseMlp};
use crate::encoder::{Encoder, LatentHead};
use tch::Tensor;

/// The encoder's weights copied out of libtorch; each method computes what its namesake on
/// [`Encoder`] computes, row by row.
#[derive(Debug, Clone)]
pub(crate) struct DenseEncoder {
    action_embedding: DenseEmbedding,
    state_embedding: DenseEmbedding,
    reward_embedding: DenseEmbedding,
    input_gates: DenseLinear,
    hidden_gates: DenseLinear,
    head: DenseHead,
    hidden_size: usize,
}

#[derive(Debug, Clone)]
enum DenseHead {
    Mixture { qy: DenseMlp, logits: DenseLinear, qz: DenseMlp, mu: DenseLinear, var: DenseLinear, temperature: f32 },
    Gaussian { mu: DenseLinear, logvar: DenseLinear },
}

/// (omega, mu, logvar) rows of the latent heads.
pub(crate) struct DenseBelief {
    pub(crate) omega: Vec<f32>,
    pub(crate) mu: Vec<f32>,
    pub(crate) logvar: Vec<f32>,
}

impl DenseEncoder {
    pub(crate) fn new(encoder: &Encoder) -> Self {
        let head = match &encoder.head {
            LatentHead::Mixture { qy, logits, qz, mu, var, temperature } => DenseHead::Mixture {
                qy: DenseMlp::new(qy),
                logits: DenseLinear::new(logits),
                qz: DenseMlp::new(qz),
                mu: DenseLinear::new(mu),
                var: DenseLinear::new(var),
                temperature: *temperature as f32,
            },
            LatentHead::Gaussian { mu, logvar } => {
                DenseHead::Gaussian { mu: DenseLinear::new(mu), logvar: DenseLinear::new(logvar) }
            }
        };
        let gates = |w: &Tensor, b: &Tensor| DenseLinear::from_parts(&to_vec(w), to_vec(b));
        Self {
            action_embedding: DenseEmbedding::new(&encoder.action_embedding),
            state_embedding: DenseEmbedding::new(&encoder.state_embedding),
            reward_embedding: DenseEmbedding::new(&encoder.reward_embedding),
            input_gates: gates(&encoder.weight_ih, &encoder.bias_ih),
            hidden_gates: gates(&encoder.weight_hh, &encoder.bias_hh),
            head,
            hidden_size: encoder.hidden_size,
        }
    }

    /// [`Encoder::gru_step`]: PyTorch's GRU cell (gates r, z, n in that order) on the
    /// embedded transition.
    pub(crate) fn gru_step(&self, hidden: &[f32], action: &[f32], next_state: &[f32], reward: &[f32]) -> Vec<f32> {
        let hd = self.hidden_size;
        let rows = hidden.len() / hd;
        let embedded = [
            self.action_embedding.forward(action),
            self.state_embedding.forward(next_state),
            self.reward_embedding.forward(reward),
        ];
        let x = concat_rows(rows, &embedded.each_ref().map(Vec::as_slice));
        let (gi, gh) = (self.input_gates.forward(&x), self.hidden_gates.forward(hidden));
        let mut next = Vec::with_capacity(rows * hd);
        for ((gi, gh), h) in gi.chunks_exact(3 * hd).zip(gh.chunks_exact(3 * hd)).zip(hidden.chunks_exact(hd)) {
            // [r | z] = sigmoid(gi + gh) over the first two gates at once.
            let mut rz: Vec<f32> = gi[..2 * hd].iter().zip(&gh[..2 * hd]).map(|(a, b)| a + b).collect();
            sigmoid_slice(&mut rz);
            let (r, z) = rz.split_at(hd);
            let mut n: Vec<f32> = (0..hd).map(|j| gi[2 * hd + j] + r[j] * gh[2 * hd + j]).collect();
            tanh_slice(&mut n);
            next.extend((0..hd).map(|j| (1.0 - z[j]) * n[j] + z[j] * h[j]));
        }
        next
    }

    /// [`Encoder::heads`], keeping what acting needs: omega, mu and logvar (not z).
    pub(crate) fn heads(&self, hidden: &[f32], gumbel: &[f32]) -> DenseBelief {
        let rows = hidden.len() / self.hidden_size;
        match &self.head {
            DenseHead::Mixture { qy, logits, qz, mu, var, temperature } => {
                let logits = logits.forward(&qy.forward(hidden));
                let k = logits.len() / rows;
                let mut omega = logits.clone();
                omega.chunks_exact_mut(k).for_each(softmax);
                let mut y: Vec<f32> = logits.iter().zip(gumbel).map(|(l, g)| (l + g) / temperature).collect();
                y.chunks_exact_mut(k).for_each(softmax);
                let q = qz.forward(&concat_rows(rows, &[hidden, &y]));
                let mu = mu.forward(&q);
                let logvar = var.forward(&q).into_iter().map(|v| (softplus(v) + 1e-20).ln()).collect();
                DenseBelief { omega, mu, logvar }
            }
            DenseHead::Gaussian { mu, logvar } => {
                DenseBelief { omega: vec![1.0; rows], mu: mu.forward(hidden), logvar: logvar.forward(hidden) }
            }
        }
    }
}

/// PyTorch's softplus (beta 1, threshold 20).
fn softplus(x: f32) -> f32 {
    if x > 20.0 {
        x
    } else {
        x.exp().ln_1p()
    }
}

/// Softmax in place, shifted by the maximum as PyTorch does.
fn softmax(x: &mut [f32]) {
    let max = x.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let mut sum = 0.0;
    for v in x.iter_mut() {
        *v = (*v - max).exp();
        sum += *v;
    }
    x.iter_mut().for_each(|v| *v /= sum);
}
