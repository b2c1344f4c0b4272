//! Small building blocks shared by the encoder, the decoders and the policy.

use std::sync::atomic::{AtomicUsize, Ordering};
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
    layers: Vec<nn::Linear>,
    activation: Activation,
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
    linear: nn::Linear,
    activation: Activation,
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

/// A Linear layer's weights copied out of libtorch, for the small-batch CPU step
/// ([`crate::protocol::DenseModel`]): at a few rows a step is bound by libtorch's per-call
/// overhead (about 3 µs per op, a hundred ops), not by the arithmetic.
#[derive(Clone)]
pub struct DenseLinear {
    /// Panels of [`PANEL`] outputs (the last padded with zeros), each stored input by input:
    /// output `p * PANEL + j`'s weight of input i is at `(p * input + i) * PANEL + j`, so a
    /// panel's pass reads its weights in one sequential stream.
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

/// Outputs computed together, held in vector registers while every input is added in.
const PANEL: usize = 32;
/// Rows computed together (each weight is read once per this many rows).
const ROWS: usize = 8;

impl DenseLinear {
    pub fn new(layer: &nn::Linear) -> Self {
        let size = layer.ws.size();
        let bias = match &layer.bs {
            Some(bs) => to_vec(bs),
            None => vec![0.0; size[0] as usize],
        };
        Self::from_parts(&to_vec(&layer.ws), bias)
    }

    /// From a row-major [out, in] weight and its bias.
    pub fn from_parts(weight: &[f32], bias: Vec<f32>) -> Self {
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

    pub fn output_width(&self) -> usize {
        self.bias.len()
    }

    /// y = W x + b for the rows stored one after another in `x`.
    pub fn forward(&self, x: &[f32]) -> Vec<f32> {
        let rows = x.len() / self.input.max(1);
        let width = self.output_width();
        let mut padded = vec![0.0; rows * self.padded];
        for start in (0..rows).step_by(ROWS) {
            let end = (start + ROWS).min(rows);
            let block = &x[start * self.input..end * self.input];
            let out = &mut padded[start * self.padded..end * self.padded];
            matmul_panels(&self.panels, block, self.input, self.padded, out);
        }
        let mut out = Vec::with_capacity(rows * width);
        for row in padded.chunks_exact(self.padded) {
            out.extend(row[..width].iter().zip(&self.bias).map(|(y, b)| y + b));
        }
        out
    }

    /// The activation applied in place after the layer.
    pub fn forward_with(&self, x: &[f32], activation: Activation) -> Vec<f32> {
        let mut out = self.forward(x);
        activation.apply_slice(&mut out);
        out
    }
}

/// out[r] = sum_i x[r][i] * column_i for up to [`ROWS`] rows, panel by panel: shared with the
/// helper thread of [`crate::panel_pool`] when it is free and the product is large, else all on
/// the caller's thread.
fn matmul_panels(panels: &[f32], x: &[f32], input: usize, padded: usize, out: &mut [f32]) {
    let job = PanelJob {
        panels,
        x,
        input,
        padded,
        out: out.as_mut_ptr(),
        out_len: out.len(),
        next: AtomicUsize::new(0),
        total: panels.len() / (input * PANEL).max(1),
    };
    crate::panel_pool::share(&job);
}

/// One matrix product whose panels two threads may claim, one at a time.
pub(crate) struct PanelJob<'a> {
    panels: &'a [f32],
    x: &'a [f32],
    input: usize,
    padded: usize,
    /// The output rows (`out_len` floats); each panel's columns are written by whichever
    /// thread claimed the panel, so the writes never overlap.
    out: *mut f32,
    out_len: usize,
    next: AtomicUsize,
    pub(crate) total: usize,
}

// SAFETY: the job is only shared while its owner waits for the helper (see `panel_pool`), and
// every panel's outputs are written by exactly one thread.
unsafe impl Sync for PanelJob<'_> {}

impl PanelJob<'_> {
    /// Claim and compute panels until none is left.
    pub(crate) fn work(&self) {
        loop {
            let p = self.next.fetch_add(1, Ordering::Relaxed);
            if p >= self.total {
                return;
            }
            self.panel(p);
        }
    }

    fn panel(&self, p: usize) {
        #[cfg(target_arch = "x86_64")]
        {
            use std::arch::is_x86_feature_detected as has;
            if has!("avx512f") {
                // SAFETY: the CPU supports the features the function is compiled for.
                return unsafe { self.panel_avx512(p) };
            }
            if has!("avx2") && has!("fma") {
                // SAFETY: as above.
                return unsafe { self.panel_avx2(p) };
            }
        }
        self.panel_rows::<PANEL, false>(p)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f")]
    unsafe fn panel_avx512(&self, p: usize) {
        // 32 registers of 16 floats: 8 rows of a whole panel (two each) stay in registers.
        self.panel_rows::<PANEL, true>(p)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn panel_avx2(&self, p: usize) {
        // 16 registers of 8 floats: a whole panel (4 registers a row) fits for up to 2 rows;
        // more rows would spill, so their panel is computed in tiles of half a panel
        // (measured on an AVX2 EPYC: 10 GMAC/s for 1 row with whole panels, 13 for 8 rows with
        // half panels, against 6 and 8 the other way round).
        if self.x.len() <= 2 * self.input {
            self.panel_rows::<PANEL, true>(p)
        } else {
            self.panel_rows::<{ PANEL / 2 }, true>(p)
        }
    }

    #[inline(always)]
    fn panel_rows<const W: usize, const FMA: bool>(&self, p: usize) {
        match self.x.len() / self.input.max(1) {
            1 => self.panel_of::<1, W, FMA>(p),
            2 => self.panel_of::<2, W, FMA>(p),
            3 => self.panel_of::<3, W, FMA>(p),
            4 => self.panel_of::<4, W, FMA>(p),
            5 => self.panel_of::<5, W, FMA>(p),
            6 => self.panel_of::<6, W, FMA>(p),
            7 => self.panel_of::<7, W, FMA>(p),
            _ => self.panel_of::<ROWS, W, FMA>(p),
        }
    }

    /// Panel `p` for `R` rows, in tiles of `W` outputs whose accumulators stay in registers.
    /// `FMA` fuses each multiply-add (only where the CPU has FMA: elsewhere it would be a libm
    /// call). Every output adds its inputs in the same order whatever `R` and `W` are, so a
    /// row's result does not depend on the rows beside it or on the tile width.
    #[inline(always)]
    fn panel_of<const R: usize, const W: usize, const FMA: bool>(&self, p: usize) {
        let input = self.input;
        let panel = &self.panels[p * input * PANEL..(p + 1) * input * PANEL];
        for tile in (0..PANEL).step_by(W) {
            let mut acc = [[0.0f32; W]; R];
            for (i, column) in panel.chunks_exact(PANEL).enumerate() {
                let column: &[f32; W] = column[tile..tile + W].try_into().expect("a whole tile");
                for (r, acc) in acc.iter_mut().enumerate() {
                    let xi = self.x[r * input + i];
                    for (a, w) in acc.iter_mut().zip(column) {
                        *a = if FMA { w.mul_add(xi, *a) } else { *a + w * xi };
                    }
                }
            }
            for (r, acc) in acc.iter().enumerate() {
                let start = r * self.padded + p * PANEL + tile;
                assert!(start + W <= self.out_len, "tile inside the output");
                // SAFETY: in bounds (checked above); panel p's columns belong to this call alone.
                unsafe { std::ptr::copy_nonoverlapping(acc.as_ptr(), self.out.add(start), W) };
            }
        }
    }
}

impl Activation {
    pub fn apply_slice(self, x: &mut [f32]) {
        match self {
            Activation::Relu => x.iter_mut().for_each(|v| *v = v.max(0.0)),
            Activation::Tanh => tanh_slice(x),
        }
    }
}

/// tanh in place, in vector registers (libm's is one call per value, a fifth of a dense step
/// at 8 rows). Absolute error below 2e-7.
pub fn tanh_slice(x: &mut [f32]) {
    elementwise(x, |v| {
        // tanh |v| = 1 - 2 / (e^{2|v|} + 1): accurate in absolute terms, which is what the
        // next layer sees.
        let t = 1.0 - 2.0 / (exp_approx(2.0 * v.abs()) + 1.0);
        t.copysign(v)
    })
}

/// The logistic sigmoid 1 / (1 + e^-v) in place, in vector registers.
pub fn sigmoid_slice(x: &mut [f32]) {
    elementwise(x, |v| 1.0 / (1.0 + exp_approx(-v)))
}

/// Apply `f` to every value, compiled for AVX-512 or AVX2 where the CPU has them so that the
/// loop is vectorised.
#[inline(always)]
fn elementwise(x: &mut [f32], f: impl Fn(f32) -> f32) {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::is_x86_feature_detected as has;
        #[target_feature(enable = "avx512f")]
        unsafe fn avx512(x: &mut [f32], f: impl Fn(f32) -> f32) {
            x.iter_mut().for_each(|v| *v = f(*v));
        }
        #[target_feature(enable = "avx2,fma")]
        unsafe fn avx2(x: &mut [f32], f: impl Fn(f32) -> f32) {
            x.iter_mut().for_each(|v| *v = f(*v));
        }
        if has!("avx512f") {
            // SAFETY: the CPU supports the features the function is compiled for.
            return unsafe { avx512(x, f) };
        }
        if has!("avx2") && has!("fma") {
            // SAFETY: as above.
            return unsafe { avx2(x, f) };
        }
    }
    x.iter_mut().for_each(|v| *v = f(*v));
}

/// e^v for f32 without a libm call: v = n ln 2 + r with |r| <= ln 2 / 2, e^r by its degree-6
/// Taylor polynomial, times 2^n built in the exponent bits. Relative error about 2e-7; inputs
/// are clamped to the finite range.
#[inline(always)]
fn exp_approx(v: f32) -> f32 {
    let v = v.clamp(-87.0, 88.0);
    let n = (v * std::f32::consts::LOG2_E).round_ties_even();
    // ln 2 in two parts, so that v - n ln 2 stays exact.
    let r = v - n * 0.693_145_75 - n * 1.428_606_8e-6;
    let p = 1.0 + r * (1.0 + r * (0.5 + r * (1.0 / 6.0 + r * (1.0 / 24.0 + r * (1.0 / 120.0 + r * (1.0 / 720.0))))));
    p * f32::from_bits(((n as i32 + 127) as u32) << 23)
}

/// [`Mlp`] with its weights copied out (see [`DenseLinear`]).
#[derive(Debug, Clone)]
pub struct DenseMlp {
    layers: Vec<DenseLinear>,
    activation: Activation,
}

impl DenseMlp {
    pub fn new(mlp: &Mlp) -> Self {
        Self { layers: mlp.layers.iter().map(DenseLinear::new).collect(), activation: mlp.activation }
    }

    pub fn forward(&self, x: &[f32]) -> Vec<f32> {
        let mut out = x.to_vec();
        for layer in &self.layers {
            out = layer.forward_with(&out, self.activation);
        }
        out
    }
}

/// [`Embedding`] with its weights copied out (see [`DenseLinear`]).
#[derive(Debug, Clone)]
pub struct DenseEmbedding {
    linear: DenseLinear,
    activation: Activation,
}

impl DenseEmbedding {
    pub fn new(embedding: &Embedding) -> Self {
        Self { linear: DenseLinear::new(&embedding.linear), activation: embedding.activation }
    }

    pub fn forward(&self, x: &[f32]) -> Vec<f32> {
        self.linear.forward_with(x, self.activation)
    }
}

/// Row-wise concatenation of row-major blocks that all have `rows` rows.
pub fn concat_rows(rows: usize, blocks: &[&[f32]]) -> Vec<f32> {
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
pub fn to_vec(t: &Tensor) -> Vec<f32> {
    let t = t.detach().to_kind(tch::Kind::Float).to_device(tch::Device::Cpu).contiguous();
    Vec::<f32>::try_from(t.flatten(0, -1)).expect("a float tensor")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn vectorised_tanh_and_sigmoid_match_libm() {
        let xs: Vec<f32> = (-40_000..=40_000).map(|i| i as f32 * 5e-4).chain([-100.0, 100.0, 0.0, -0.0]).collect();
        let (mut tanh, mut sigmoid) = (xs.clone(), xs.clone());
        tanh_slice(&mut tanh);
        sigmoid_slice(&mut sigmoid);
        for ((x, t), s) in xs.iter().zip(&tanh).zip(&sigmoid) {
            assert!((t - x.tanh()).abs() < 2e-7, "tanh({x}) = {t}, libm {}", x.tanh());
            let exact = 1.0 / (1.0 + (-x).exp());
            assert!((s - exact).abs() < 2e-7, "sigmoid({x}) = {s}, libm {exact}");
        }
        let mut nan = vec![f32::NAN];
        tanh_slice(&mut nan);
        assert!(nan[0].is_nan());
    }
}
