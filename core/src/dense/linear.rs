//! Weights copied out of libtorch and packed for [`super::kernels`]: a Linear layer
//! ([`DenseLinear`]), an MLP and an embedding, and the row-major slice helpers.

use super::helper;
use super::kernels::{activate, PanelJob, PANEL, ROWS};
use crate::nets::{Activation, Embedding, Mlp};
use tch::nn;
use tch::Tensor;

/// A Linear layer's weights, packed so that each panel of outputs reads its weights in one
/// sequential stream.
#[derive(Clone)]
pub(super) struct DenseLinear {
    /// Panels of [`PANEL`] outputs (the last padded with zeros), each stored input by input:
    /// output `p * PANEL + j`'s weight of input i is at `(p * input + i) * PANEL + j`.
    panels: Vec<f32>,
    bias: Vec<f32>,
    input: usize,
    padded: usize,
}

/// Its shape, not its thousands of weights.
impl std::fmt::Debug for DenseLinear {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "DenseLinear({} -> {})", self.input, self.output_width())
    }
}

impl DenseLinear {
    pub(super) fn new(layer: &nn::Linear) -> Self {
        let size = layer.ws.size();
        let bias = match &layer.bs {
            Some(bs) => to_vec(bs),
            None => vec![0.0; size[0] as usize],
        };
        Self::from_parts(&to_vec(&layer.ws), bias)
    }

    /// From a row-major [out, in] weight and its bias.
    pub(super) fn from_parts(weight: &[f32], bias: Vec<f32>) -> Self {
        let (out, input) = (bias.len(), weight.len() / bias.len().max(1));
        assert_eq!(weight.len(), out * input, "weight is [out, in]");
        let padded = out.div_ceil(PANEL) * PANEL;
        let mut panels = vec![0.0; input * padded];
        for (o, row) in weight.chunks_exact(input).enumerate() {
            let (p, j) = (o / PANEL, o % PANEL);
            for (i, w) in row.iter().enumerate() {
                panels[(p * input + i) * PANEL + j] = *w;
            }
        }
        Self { panels, bias, input, padded }
    }

    pub(super) fn output_width(&self) -> usize {
        self.bias.len()
    }

    /// y = W x + b for the rows stored one after another in `x`.
    pub(super) fn forward(&self, x: &[f32]) -> Vec<f32> {
        let rows = x.len() / self.input.max(1);
        let width = self.output_width();
        let mut padded = vec![0.0; rows * self.padded];
        for start in (0..rows).step_by(ROWS) {
            let end = (start + ROWS).min(rows);
            let block = &x[start * self.input..end * self.input];
            let out = &mut padded[start * self.padded..end * self.padded];
            helper::compute(&PanelJob::new(&self.panels, block, self.input, self.padded, out));
        }
        let mut out = Vec::with_capacity(rows * width);
        for row in padded.chunks_exact(self.padded) {
            out.extend(row[..width].iter().zip(&self.bias).map(|(y, b)| y + b));
        }
        out
    }

    /// The activation applied in place after the layer.
    fn forward_with(&self, x: &[f32], activation: Activation) -> Vec<f32> {
        let mut out = self.forward(x);
        activate(activation, &mut out);
        out
    }
}

/// [`Mlp`] with its weights copied out (see [`DenseLinear`]).
#[derive(Debug, Clone)]
pub(super) struct DenseMlp {
    layers: Vec<DenseLinear>,
    activation: Activation,
}

impl DenseMlp {
    pub(super) fn new(mlp: &Mlp) -> Self {
        Self { layers: mlp.layers.iter().map(DenseLinear::new).collect(), activation: mlp.activation }
    }

    pub(super) fn forward(&self, x: &[f32]) -> Vec<f32> {
        let mut out = x.to_vec();
        for layer in &self.layers {
            out = layer.forward_with(&out, self.activation);
        }
        out
    }
}

/// [`Embedding`] with its weights copied out (see [`DenseLinear`]).
#[derive(Debug, Clone)]
pub(super) struct DenseEmbedding {
    linear: DenseLinear,
    activation: Activation,
}

impl DenseEmbedding {
    pub(super) fn new(embedding: &Embedding) -> Self {
        Self { linear: DenseLinear::new(&embedding.linear), activation: embedding.activation }
    }

    pub(super) fn forward(&self, x: &[f32]) -> Vec<f32> {
        self.linear.forward_with(x, self.activation)
    }
}

/// Row-wise concatenation of row-major blocks that all have `rows` rows.
pub(crate) fn concat_rows(rows: usize, blocks: &[&[f32]]) -> Vec<f32> {
    let widths: Vec<usize> = blocks.iter().map(|b| b.len() / rows.max(1)).collect();
    let mut out = Vec::with_capacity(blocks.iter().map(|b| b.len()).sum());
    for r in 0..rows {
        for (block, &w) in blocks.iter().zip(&widths) {
            out.extend_from_slice(&block[r * w..(r + 1) * w]);
        }
    }
    out
}

/// A float tensor's values, row-major.
pub(super) fn to_vec(t: &Tensor) -> Vec<f32> {
    let t = t.detach().to_kind(tch::Kind::Float).to_device(tch::Device::Cpu).contiguous();
    Vec::<f32>::try_from(t.flatten(0, -1)).expect("a float tensor")
}
