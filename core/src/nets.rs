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
        self.forward_rest(x.shallow_clone(), 0)
    }

    /// `forward` of the concatenation of `parts` along the feature axis, without building it:
    /// the first layer's product is a sum of one product per part (each with its own columns of
    /// the weight), and a part that broadcasts over leading axes (a latent shared by every
    /// decoded transition) is multiplied once, before the broadcast. Equal to `forward(cat)` up
    /// to float rounding (docs/design.md, "Training passes").
    pub fn forward_concat(&self, parts: &[&Tensor]) -> Tensor {
        let Some(first) = self.layers.first() else {
            return concat_broadcast(parts);
        };
        let mut column = 0;
        let mut pre: Option<Tensor> = None;
        for part in parts {
            let width = *part.size().last().expect("feature axis");
            let product = part.linear::<&Tensor>(&first.ws.narrow(1, column, width), None);
            column += width;
            pre = Some(match pre {
                None => product,
                Some(sum) => sum + product,
            });
        }
        assert_eq!(column, first.ws.size()[1], "the parts' widths add up to the first layer's input");
        let mut pre = pre.expect("at least one part");
        if let Some(bias) = &first.bs {
            pre += bias;
        }
        self.forward_rest(self.activation.apply(&pre), 1)
    }

    fn forward_rest(&self, mut out: Tensor, from: usize) -> Tensor {
        for layer in &self.layers[from..] {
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

/// `parts` concatenated along the feature axis, each first broadcast over the leading axes of
/// all of them (parts of equal rank).
fn concat_broadcast(parts: &[&Tensor]) -> Tensor {
    let mut leading = parts[0].size();
    leading.pop();
    for part in &parts[1..] {
        for (axis, &n) in part.size()[..leading.len()].iter().enumerate() {
            leading[axis] = leading[axis].max(n);
        }
    }
    let expanded: Vec<Tensor> = parts
        .iter()
        .map(|part| {
            let mut shape = leading.clone();
            shape.push(*part.size().last().expect("feature axis"));
            part.expand(shape.as_slice(), false)
        })
        .collect();
    Tensor::cat(&expanded, -1)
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

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{Device, Kind};

    /// The split first layer against `forward` of the materialised concatenation: outputs and
    /// every weight's gradient agree to float rounding, with a part that broadcasts.
    #[test]
    fn forward_concat_equals_forward_of_the_concatenation() {
        tch::manual_seed(3);
        let vs = nn::VarStore::new(Device::Cpu);
        let mlp = Mlp::new(vs.root() / "mlp", 7 + 5 + 3, &[16, 8], Activation::Relu);
        let opts = (Kind::Float, Device::Cpu);
        let latent = Tensor::randn([4, 1, 6, 7], opts);
        let (s, a) = (Tensor::randn([4, 9, 6, 5], opts), Tensor::randn([4, 9, 6, 3], opts));
        let gradients = |out: Tensor| {
            for mut v in vs.trainable_variables() {
                v.zero_grad();
            }
            (out.square() * Tensor::arange(8, opts)).sum(Kind::Float).backward();
            vs.trainable_variables().iter().map(|v| v.grad().copy()).collect::<Vec<_>>()
        };
        let split = mlp.forward_concat(&[&latent, &s, &a]);
        let cat =
            mlp.forward(&Tensor::cat(&[latent.expand([4, 9, 6, 7], false), s.shallow_clone(), a.shallow_clone()], -1));
        assert!(split.allclose(&cat, 1e-6, 1e-6, false));
        for (g_split, g_cat) in gradients(split).iter().zip(gradients(cat)) {
            let scale = g_cat.abs().max().double_value(&[]).max(1e-12);
            assert!((g_split - &g_cat).abs().max().double_value(&[]) < 1e-5 * scale);
        }
        let bare = Mlp::new(vs.root() / "bare", 0, &[], Activation::Relu);
        let joined = bare.forward_concat(&[&latent, &s]);
        assert_eq!(joined.size(), [4, 9, 6, 12]);
        assert!(joined.narrow(-1, 0, 7).equal(&latent.expand([4, 9, 6, 7], false)));
    }
}
