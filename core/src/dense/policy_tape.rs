//! The policy and critic over a PPO minibatch on the CPU, forward and backward by hand
//! (docs/design.md, "Training passes").
//!
//! Why: at PPO's shapes (thousands of rows, 128- or 256-unit trunks) libtorch's matrix
//! products already run near the core's peak, but around each product autograd adds the bias,
//! MKL's tanh (about 3 ns a value, as much as the product of a 128-unit layer), the tanh
//! backward, the bias gradient's reduction and a fresh buffer for each, about a third of the
//! update. Here the products are still libtorch's, computed straight into buffers that are kept
//! from one minibatch to the next; bias and tanh are one vectorised pass, the tanh backward and
//! the bias gradient another; and, as in [`super::GruTape`], the gradients are handed to
//! autograd once, as a weighted sum whose gradient is exactly those gradients.

use super::kernels::tanh_slice;
use super::linear::to_vec;
use crate::nets::{Activation, Mlp};
use crate::policy::{Policy, PolicyInput};
use std::marker::PhantomData;
use std::ops::{Deref, DerefMut};
use tch::nn;
use tch::{Device, Kind, Tensor};

/// A row-major [rows, cols] matrix whose memory libtorch's products read and write in place.
#[derive(Debug, Default)]
struct Matrix {
    data: Vec<f32>,
    rows: usize,
    cols: usize,
}

/// A libtorch tensor over a [`Matrix`]'s memory, which it borrows for as long as it lives.
struct View<'a> {
    tensor: Tensor,
    _memory: PhantomData<&'a mut [f32]>,
}

impl Deref for View<'_> {
    type Target = Tensor;
    fn deref(&self) -> &Tensor {
        &self.tensor
    }
}

impl DerefMut for View<'_> {
    fn deref_mut(&mut self) -> &mut Tensor {
        &mut self.tensor
    }
}

impl Matrix {
    /// Reshape to [rows, cols], keeping the allocation when it is large enough.
    fn reshape(&mut self, rows: usize, cols: usize) {
        self.data.resize(rows * cols, 0.0);
        (self.rows, self.cols) = (rows, cols);
    }

    fn tensor_over(&self, ptr: *const f32) -> Tensor {
        let (rows, cols) = (self.rows as i64, self.cols as i64);
        // SAFETY: `ptr` is this matrix's buffer of rows * cols floats; the returned View borrows
        // the matrix, so the buffer is neither moved nor freed while libtorch can reach it.
        unsafe { Tensor::from_blob(ptr.cast(), &[rows, cols], &[cols, 1], Kind::Float, Device::Cpu) }
    }

    /// Read-only view (libtorch never writes through it).
    fn view(&self) -> View<'_> {
        View { tensor: self.tensor_over(self.data.as_ptr()), _memory: PhantomData }
    }

    fn view_mut(&mut self) -> View<'_> {
        let ptr = self.data.as_mut_ptr();
        View { tensor: self.tensor_over(ptr), _memory: PhantomData }
    }

    /// self = a @ b, computed into this matrix's memory.
    fn product(&mut self, a: &Tensor, b: &Tensor) {
        self.reshape(a.size()[0] as usize, b.size()[1] as usize);
        let ptr = self.data.as_ptr();
        let out = self.view_mut();
        let written = a.mm_out(&out, b);
        assert_eq!(written.data_ptr() as *const f32, ptr, "the product is written in place");
    }

    /// self += a @ b (same shape).
    fn add_product(&mut self, a: &Tensor, b: &Tensor) {
        let _ = self.view_mut().addmm_(a, b);
    }

    fn row(&self, r: usize) -> &[f32] {
        &self.data[r * self.cols..(r + 1) * self.cols]
    }
}

/// h = tanh(h + bias) in place, row by row.
fn add_bias_tanh(h: &mut Matrix, bias: &[f32]) {
    for row in h.data.chunks_exact_mut(h.cols) {
        row.iter_mut().zip(bias).for_each(|(v, b)| *v += b);
    }
    tanh_slice(&mut h.data);
}

/// out[r] = grad[r][columns] * (1 - h[r][columns]^2), the gradient before a tanh layer, for
/// `columns` of `grad` and `h` (whole rows in the trunks, one block of the features in the
/// embeddings). Returns out's column sums, the bias's gradient: sums of blocks of
/// [`SUM_BLOCK`] rows in f32 (vectorised), added up in f64.
fn through_tanh(out: &mut Matrix, grad: &Matrix, h: &Matrix, columns: std::ops::Range<usize>) -> Vec<f32> {
    let width = columns.len();
    out.reshape(grad.rows, width);
    let (mut sums, mut block) = (vec![0.0f64; width], vec![0.0f32; width]);
    for r in 0..grad.rows {
        let (g, y) = (&grad.row(r)[columns.clone()], &h.row(r)[columns.clone()]);
        let o = &mut out.data[r * width..(r + 1) * width];
        for j in 0..width {
            o[j] = g[j] * (1.0 - y[j] * y[j]);
            block[j] += o[j];
        }
        if (r + 1) % SUM_BLOCK == 0 || r + 1 == grad.rows {
            sums.iter_mut().zip(&mut block).for_each(|(s, b)| *s += std::mem::take(b) as f64);
        }
    }
    sums.into_iter().map(|s| s as f32).collect()
}

/// Rows whose values a bias gradient adds in f32 before carrying the sum in f64: short enough
/// that the f32 sums stay exact to a few units of rounding.
const SUM_BLOCK: usize = 64;

fn bias_of(layer: &nn::Linear) -> &Tensor {
    layer.bs.as_ref().expect("policy layers have a bias")
}

/// One input group (state, latent or omega) as its embedding saw it.
#[derive(Debug, Default)]
struct Group {
    /// (x - mean) / std, the embedding's input.
    normalised: Matrix,
    inv_std: Vec<f32>,
    /// The input itself when the policy loss trains what computed it (RL2's latent).
    trains_input: Option<Tensor>,
}

/// What one minibatch's forward keeps for its backward, and the buffers the next minibatch
/// reuses.
#[derive(Debug, Default)]
pub struct PolicyTape {
    groups: Vec<Group>,
    /// The embeddings' outputs side by side, the trunks' input.
    features: Matrix,
    /// Each trunk layer's output, actor then critic.
    actor: Vec<Matrix>,
    critic: Vec<Matrix>,
    /// The outputs the loss reads: leaves whose grads the backward starts from.
    mean: Tensor,
    value: Tensor,
    /// The backward's scratch: the gradient at a layer's output and before its tanh, and at
    /// the features.
    grad_out: Matrix,
    grad_pre: Matrix,
    grad_features: Matrix,
}

impl PolicyTape {
    /// (action mean [N, A], value [N, 1]) as [`Policy::forward`] computes them, as leaves that
    /// require grad; [`PolicyTape::backward`] carries their gradients on after the loss's backward.
    pub fn forward(&mut self, policy: &Policy, input: &PolicyInput) -> (Tensor, Tensor) {
        tch::no_grad(|| {
            self.features(policy, input);
            let mean = trunk_forward(&policy.actor, &policy.mean_head, &self.features, &mut self.actor);
            let value = trunk_forward(&policy.critic, &policy.critic_head, &self.features, &mut self.critic);
            self.mean = mean.set_requires_grad(true);
            self.value = value.set_requires_grad(true);
        });
        (self.mean.shallow_clone(), self.value.shallow_clone())
    }

    /// [`Policy::action_mean`] without a gradient (PPO's old log-probs): the actor alone.
    pub fn action_mean(&mut self, policy: &Policy, input: &PolicyInput) -> Tensor {
        tch::no_grad(|| {
            self.features(policy, input);
            trunk_forward(&policy.actor, &policy.mean_head, &self.features, &mut self.actor)
        })
    }

    /// The embeddings' outputs side by side into `features` (Policy::features), keeping each
    /// group's normalised input.
    fn features(&mut self, policy: &Policy, input: &PolicyInput) {
        assert_eq!(input.state.device(), Device::Cpu, "the dense policy pass runs on the CPU");
        let rows = input.state.size()[0] as usize;
        let embeddings = policy.embeddings();
        let width: usize = embeddings.iter().map(|e| e.linear.ws.size()[0] as usize).sum();
        self.features.reshape(rows, width);
        self.groups.resize_with(embeddings.len(), Group::default);
        let inputs = [input.state, input.latent, input.omega];
        let mut offset = 0;
        for (g, ((embedding, normaliser), x)) in embeddings.iter().zip(&policy.cached).zip(inputs).enumerate() {
            let group = &mut self.groups[g];
            let (mean, inv_std) = (to_vec(&normaliser.mean), to_vec(&normaliser.inv_std));
            let dim = mean.len();
            group.normalised.reshape(rows, dim);
            for (i, (n, v)) in group.normalised.data.iter_mut().zip(to_vec(x)).enumerate() {
                *n = (v - mean[i % dim]) * inv_std[i % dim];
            }
            // The state never needs a gradient; the belief does only where the loss trains
            // the encoder (Policy::features).
            group.trains_input = (g > 0 && policy.trains_encoder() && x.requires_grad()).then(|| x.shallow_clone());
            group.inv_std = inv_std;
            // The embedding's output goes through grad_out, then into its block of features.
            self.grad_out.product(&group.normalised.view(), &embedding.linear.ws.tr());
            add_bias_tanh(&mut self.grad_out, &to_vec(bias_of(&embedding.linear)));
            let block = self.grad_out.cols;
            for r in 0..rows {
                self.features.data[r * width + offset..][..block].copy_from_slice(self.grad_out.row(r));
            }
            offset += block;
        }
    }

    /// After the loss's backward: the gradients of every weight of the embeddings, trunks and
    /// heads (and of RL2's latent), handed to autograd. Nothing when the loss read neither output.
    pub fn backward(&mut self, policy: &Policy) {
        let (d_mean, d_value) = (self.mean.grad(), self.value.grad());
        if !d_mean.defined() && !d_value.defined() {
            return;
        }
        let handed = tch::no_grad(|| {
            let mut handed = Vec::new();
            let mut first = true;
            for (trunk, head, outputs, d_head) in [
                (&policy.actor, &policy.mean_head, &self.actor, d_mean),
                (&policy.critic, &policy.critic_head, &self.critic, d_value),
            ] {
                if !d_head.defined() {
                    continue;
                }
                let scratch = (&mut self.grad_out, &mut self.grad_pre, &mut self.grad_features);
                trunk_backward(trunk, head, &d_head, &self.features, outputs, scratch, first, &mut handed);
                first = false;
            }
            let mut offset = 0;
            for (group, embedding) in self.groups.iter().zip(policy.embeddings()) {
                let block = embedding.linear.ws.size()[0] as usize;
                let columns = offset..offset + block;
                let bias_grad = through_tanh(&mut self.grad_pre, &self.grad_features, &self.features, columns);
                offset += block;
                let grad = self.grad_pre.view();
                handed.push((embedding.linear.ws.shallow_clone(), grad.tr().mm(&group.normalised.view())));
                handed.push((bias_of(&embedding.linear).shallow_clone(), Tensor::from_slice(&bias_grad)));
                if let Some(x) = &group.trains_input {
                    let inv_std = Tensor::from_slice(&group.inv_std);
                    handed.push((x.shallow_clone(), grad.mm(&embedding.linear.ws) * inv_std));
                }
            }
            handed
        });
        // d/dp of sum(p * g) is g: one backward hands every gradient to autograd.
        let total = handed.iter().map(|(p, g)| (p * g).sum(Kind::Float)).reduce(|a, b| a + b);
        if let Some(total) = total {
            total.backward();
        }
    }
}

/// A tanh trunk and its linear head on `features`: keeps each layer's output in `outputs` and
/// returns the head's output (a fresh tensor).
fn trunk_forward(trunk: &Mlp, head: &nn::Linear, features: &Matrix, outputs: &mut Vec<Matrix>) -> Tensor {
    assert_eq!(trunk.activation, Activation::Tanh, "the policy's trunks are tanh MLPs");
    outputs.resize_with(trunk.layers.len(), Matrix::default);
    for (i, layer) in trunk.layers.iter().enumerate() {
        let (before, rest) = outputs.split_at_mut(i);
        let input = before.last().unwrap_or(features);
        rest[0].product(&input.view(), &layer.ws.tr());
        add_bias_tanh(&mut rest[0], &to_vec(bias_of(layer)));
    }
    let last = outputs.last().unwrap_or(features);
    last.view().mm(&head.ws.tr()) + bias_of(head)
}

/// The backward of [`trunk_forward`] from the gradient at the head's output: pushes each
/// weight's gradient onto `handed` and writes (`first`) or adds the gradient at the features
/// into the third scratch matrix.
#[allow(clippy::too_many_arguments)]
fn trunk_backward(
    trunk: &Mlp,
    head: &nn::Linear,
    d_head: &Tensor,
    features: &Matrix,
    outputs: &[Matrix],
    (grad_out, grad_pre, grad_features): (&mut Matrix, &mut Matrix, &mut Matrix),
    first: bool,
    handed: &mut Vec<(Tensor, Tensor)>,
) {
    let last = outputs.last().unwrap_or(features);
    handed.push((head.ws.shallow_clone(), d_head.tr().mm(&last.view())));
    handed.push((bias_of(head).shallow_clone(), d_head.sum_dim_intlist(0, false, Kind::Float)));
    grad_out.product(d_head, &head.ws);
    for (i, layer) in trunk.layers.iter().enumerate().rev() {
        let input = if i == 0 { features } else { &outputs[i - 1] };
        let bias_grad = through_tanh(grad_pre, grad_out, &outputs[i], 0..outputs[i].cols);
        let pre = grad_pre.view();
        handed.push((layer.ws.shallow_clone(), pre.tr().mm(&input.view())));
        handed.push((bias_of(layer).shallow_clone(), Tensor::from_slice(&bias_grad)));
        if i > 0 {
            grad_out.product(&pre, &layer.ws);
        } else if first {
            grad_features.product(&pre, &layer.ws);
        } else {
            grad_features.add_product(&pre, &layer.ws);
        }
    }
}
