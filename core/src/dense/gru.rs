//! The encoder's GRU over whole training sequences on the CPU, with its truncated backward
//! written by hand (docs/design.md, "Training passes").
//!
//! Why: libtorch's CPU GRU records about a dozen autograd ops per step, and at the VAE update's
//! shapes (16 sequences of 400 steps, 64 units) that per-op cost, not the arithmetic, is the
//! update's largest part. Here only the input gates gi = W_ih x + b_ih (one product over every
//! step, in libtorch) stay in autograd's graph. The recurrence runs in one pass over the
//! sequence on packed W_hh ([`DenseLinear`]), keeping what the backward needs; the loss reads
//! the hidden states from a leaf tensor; and [`GruTape::backward`] runs the truncated backward
//! through time and hands the gradients to autograd once, as a weighted sum whose gradient is
//! exactly those gradients.

use super::kernels::{sigmoid_slice, tanh_slice};
use super::linear::{to_vec, DenseLinear};
use crate::encoder::Encoder;
use tch::{Kind, Tensor};

/// What one forward pass keeps for its backward.
#[derive(Debug)]
pub struct GruTape {
    /// The hidden state after each step, [T, B, H]: a leaf that requires grad, which the
    /// loss reads in place of libtorch's GRU output.
    pub hidden: Tensor,
    /// gi = W_ih x + b_ih, [T, B, 3H], still in autograd's graph (embeddings, W_ih, b_ih).
    input_gates: Tensor,
    weight_hh: Tensor,
    bias_hh: Tensor,
    /// W_hh^T packed: the product dgh -> dh of the backward.
    hidden_gates_transposed: DenseLinear,
    /// Per step and row: r, z, n and W_hn h + b_hn, [T, B, 4H].
    gates: Vec<f32>,
    /// The hidden state each step started from, [T, B, H].
    previous: Vec<f32>,
    steps: usize,
    batch: usize,
    hidden_size: usize,
    /// Truncation length: no gradient flows into the state a chunk starts from.
    chunk: usize,
}

/// Forward: what [`Encoder::gru_sequence`] computes for inputs x [T, B, I] (already embedded)
/// from h0 = 0, with truncation every `tbptt` steps (None: none).
pub fn gru_forward(encoder: &Encoder, x: &Tensor, tbptt: Option<usize>) -> GruTape {
    let size = x.size();
    let (steps, batch, h) = (size[0] as usize, size[1] as usize, encoder.hidden_size);
    let input_gates = x.matmul(&encoder.weight_ih.tr()) + &encoder.bias_ih;
    let gi = to_vec(&input_gates);
    let hidden_gates = DenseLinear::from_parts(&to_vec(&encoder.weight_hh), to_vec(&encoder.bias_hh));
    let mut gates = vec![0.0f32; steps * batch * 4 * h];
    let mut previous = vec![0.0f32; steps * batch * h];
    let mut outputs = vec![0.0f32; steps * batch * h];
    let mut state = vec![0.0f32; batch * h];
    let mut rz = vec![0.0f32; 2 * h];
    let mut n = vec![0.0f32; h];
    for t in 0..steps {
        previous[t * batch * h..(t + 1) * batch * h].copy_from_slice(&state);
        let gh = hidden_gates.forward(&state);
        for b in 0..batch {
            let row = t * batch + b;
            let (gi, gh) = (&gi[row * 3 * h..(row + 1) * 3 * h], &gh[b * 3 * h..(b + 1) * 3 * h]);
            rz.iter_mut().zip(gi.iter().zip(gh)).for_each(|(v, (a, c))| *v = a + c);
            sigmoid_slice(&mut rz);
            let (r, z) = rz.split_at(h);
            n.iter_mut().enumerate().for_each(|(j, v)| *v = gi[2 * h + j] + r[j] * gh[2 * h + j]);
            tanh_slice(&mut n);
            let kept = &mut gates[row * 4 * h..(row + 1) * 4 * h];
            kept[..2 * h].copy_from_slice(&rz);
            kept[2 * h..3 * h].copy_from_slice(&n);
            kept[3 * h..].copy_from_slice(&gh[2 * h..]);
            let state = &mut state[b * h..(b + 1) * h];
            for j in 0..h {
                state[j] = (1.0 - z[j]) * n[j] + z[j] * state[j];
            }
        }
        outputs[t * batch * h..(t + 1) * batch * h].copy_from_slice(&state);
    }
    let hidden = Tensor::from_slice(&outputs)
        .reshape([steps as i64, batch as i64, h as i64])
        .to_device(x.device())
        .set_requires_grad(true);
    let weight_hh_t = to_vec(&encoder.weight_hh.tr());
    GruTape {
        hidden,
        input_gates,
        weight_hh: encoder.weight_hh.shallow_clone(),
        bias_hh: encoder.bias_hh.shallow_clone(),
        hidden_gates_transposed: DenseLinear::from_parts(&weight_hh_t, vec![0.0; h]),
        gates,
        previous,
        steps,
        batch,
        hidden_size: h,
        chunk: tbptt.unwrap_or(steps).max(1),
    }
}

impl GruTape {
    /// Backward through the recurrence, after the loss's own backward has left dL/dh in
    /// `hidden`'s grad: accumulates the gradients of W_hh, b_hh and (through gi's graph) of
    /// W_ih, b_ih and the embeddings, as libtorch's GRU would. Nothing when the loss did not
    /// read `hidden`.
    pub fn backward(self) {
        let grad = self.hidden.grad();
        if !grad.defined() {
            return;
        }
        let (h, batch) = (self.hidden_size, self.batch);
        let output_grad = to_vec(&grad);
        let mut input_gates_grad = vec![0.0f32; self.steps * batch * 3 * h];
        let mut hidden_gates_grad = vec![0.0f32; self.steps * batch * 3 * h];
        let mut carried = vec![0.0f32; batch * h];
        for t in (0..self.steps).rev() {
            let rows = t * batch..(t + 1) * batch;
            for (b, row) in rows.clone().enumerate() {
                let gates = &self.gates[row * 4 * h..(row + 1) * 4 * h];
                let (r, z, n, hn) = (&gates[..h], &gates[h..2 * h], &gates[2 * h..3 * h], &gates[3 * h..]);
                let previous = &self.previous[row * h..(row + 1) * h];
                let dh_out = &output_grad[row * h..(row + 1) * h];
                let dgi = &mut input_gates_grad[row * 3 * h..(row + 1) * 3 * h];
                let dgh = &mut hidden_gates_grad[row * 3 * h..(row + 1) * 3 * h];
                let carried = &mut carried[b * h..(b + 1) * h];
                for j in 0..h {
                    let dh = carried[j] + dh_out[j];
                    // h' = (1 - z) n + z h; n = tanh(gi_n + r hn); r, z = sigmoid(gi + gh).
                    let dn = dh * (1.0 - z[j]) * (1.0 - n[j] * n[j]);
                    let dz = dh * (previous[j] - n[j]) * z[j] * (1.0 - z[j]);
                    let dr = dn * hn[j] * r[j] * (1.0 - r[j]);
                    dgi[j] = dr;
                    dgi[h + j] = dz;
                    dgi[2 * h + j] = dn;
                    dgh[j] = dr;
                    dgh[h + j] = dz;
                    dgh[2 * h + j] = dn * r[j];
                    carried[j] = dh * z[j];
                }
            }
            if t % self.chunk == 0 {
                // The chunk started from a detached state: nothing flows further back.
                carried.iter_mut().for_each(|v| *v = 0.0);
            } else {
                let through =
                    self.hidden_gates_transposed.forward(&hidden_gates_grad[rows.start * 3 * h..rows.end * 3 * h]);
                carried.iter_mut().zip(through).for_each(|(c, d)| *c += d);
            }
        }
        let device = self.input_gates.device();
        let tensor = |values: &[f32], shape: &[i64]| Tensor::from_slice(values).reshape(shape).to_device(device);
        let rows = (self.steps * batch) as i64;
        let dgh = tensor(&hidden_gates_grad, &[rows, 3 * h as i64]);
        let previous = tensor(&self.previous, &[rows, h as i64]);
        let weight_hh_grad = dgh.tr().matmul(&previous);
        let bias_hh_grad = dgh.sum_dim_intlist(0, false, Kind::Float);
        let dgi = tensor(&input_gates_grad, &self.input_gates.size());
        // d/dp of sum(p * g) is g: one backward hands every gradient to autograd.
        let handed = (&self.input_gates * dgi).sum(Kind::Float)
            + (&self.weight_hh * weight_hh_grad).sum(Kind::Float)
            + (&self.bias_hh * bias_hh_grad).sum(Kind::Float);
        handed.backward();
    }
}
