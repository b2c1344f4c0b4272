//! The libtorch building blocks shared by the encoder, the decoders and the policy (their
//! dense CPU copies are in `dense`).

use tch::nn::{self, Module};
use tch::Tensor;

#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Activation {
    Relu,
    Tanh,
}

impl Activation {
    pub fn apply(self, x: &Tensor) -> Tensor {
        match self {
            Activation::Relu => x.relu(),
            Activation::Tanh => x.tanh(),
        }
    }
}

/// A stack of Linear layers, each followed by the same activation (PyTorch default init).
#[derive(Debug)]
pub struct Mlp {
    pub(crate) layers: Vec<nn::Linear>,
    pub(crate) activation: Activation,
}

impl Mlp {
    pub fn new(path: nn::Path, input: usize, sizes: &[usize], activation: Activation) -> Self {
        let mut layers = Vec::with_capacity(sizes.len());
        let mut width = input;
        for (i, &size) in sizes.iter().enumerate() {
            layers.push(nn::linear(&path / i, width as i64, size as i64, Default::default()));
            width = size;
        }
        Self { layers, activation }
    }

    /// Width of the output (the input width when there are no layers).
    pub fn output_width(&self, input: usize) -> usize {
        self.layers.last().map_or(input, |l| l.ws.size()[0] as usize)
    }

    pub fn forward(&self, x: &Tensor) -> Tensor {
        let mut out = x.shallow_clone();
        for layer in &self.layers {
            out = self.activation.apply(&layer.forward(&out));
        }
        out
    }

    /// Re-initialise every layer with normc (see [`normc_`]), biases 0.
    pub fn normc_(&self, gain: f64) {
        for layer in &self.layers {
            normc_(layer, gain);
        }
    }
}

/// A Linear followed by an activation: the embeddings of the encoder, decoders and policy.
#[derive(Debug)]
pub struct Embedding {
    pub(crate) linear: nn::Linear,
    pub(crate) activation: Activation,
}

impl Embedding {
    pub fn new(path: nn::Path, input: usize, output: usize, activation: Activation) -> Self {
        Self { linear: nn::linear(path, input as i64, output as i64, Default::default()), activation }
    }

    pub fn forward(&self, x: &Tensor) -> Tensor {
        self.activation.apply(&self.linear.forward(x))
    }
}

pub fn linear(path: nn::Path, input: usize, output: usize) -> nn::Linear {
    nn::linear(path, input as i64, output as i64, Default::default())
}

/// normc init of the reference policy: weights ~ N(0, 1), then every output row rescaled to
/// L2 norm `gain`; bias 0.
pub fn normc_(layer: &nn::Linear, gain: f64) {
    tch::no_grad(|| {
        let w = Tensor::randn(layer.ws.size(), (layer.ws.kind(), layer.ws.device()));
        let norms = w.square().sum_dim_intlist(1, true, None).sqrt();
        let mut ws = layer.ws.shallow_clone();
        ws.copy_(&(w / norms * gain));
        if let Some(bs) = &layer.bs {
            let mut bs = bs.shallow_clone();
            let _ = bs.zero_();
        }
    });
}
