//! The models a protocol step runs on: the packed rows of a batch's inputs and outputs (their
//! groups by name), the `StepModel` trait, and its two implementations, libtorch's
//! (`SdvtModel`) and the dense CPU copy (`DenseModel`, docs/design.md, "Dense step").

use crate::dense::{concat_rows, DenseEncoder, DensePolicy};
use crate::model::SdvtModel;
use tch::{Kind, Tensor};

/// Choose per row between two tensors by a flag, skipping the choice when every row agrees.
fn select_rows(flags: &[bool], when_true: impl FnOnce() -> Tensor, when_false: impl FnOnce() -> Tensor) -> Tensor {
    if flags.iter().all(|&f| f) {
        when_true()
    } else if !flags.iter().any(|&f| f) {
        when_false()
    } else {
        let (a, b) = (when_true(), when_false());
        let mask = Tensor::from_slice(flags).reshape([-1, 1]).to(a.device());
        a.where_self(&mask, &b)
    }
}

/// The widths of a model's step inputs and outputs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StepShape {
    pub obs_dim: usize,
    pub action_dim: usize,
    pub hidden_size: usize,
    pub num_subtasks: usize,
    pub latent_dim: usize,
}

/// The groups of a packed input row, in order ([`StepShape::input_widths`]).
pub(super) mod input {
    /// h_t before the step.
    pub const HIDDEN: usize = 0;
    /// a_{t-1}, the action the encoded transition carries.
    pub const LAST_ACTION: usize = 1;
    /// The encoded state with its rollout-end flag.
    pub const ENCODED_STATE: usize = 2;
    pub const REWARD: usize = 3;
    /// Gumbel noise for y.
    pub const GUMBEL: usize = 4;
    /// Normal noise for z.
    pub const LATENT_NOISE: usize = 5;
    /// Normal noise for the action.
    pub const ACTION_NOISE: usize = 6;
    /// The state the policy acts on (flag 0).
    pub const ACTED_STATE: usize = 7;
}

/// The groups of a packed output row, in order ([`StepShape::output_widths`]).
pub(super) mod output {
    pub const HIDDEN: usize = 0;
    pub const OMEGA: usize = 1;
    pub const MU: usize = 2;
    pub const LOGVAR: usize = 3;
    pub const ACTION: usize = 4;
    pub const ACTION_CLIPPED: usize = 5;
    /// V(s, b), present when asked for.
    pub const VALUE: usize = 6;
}

impl StepShape {
    /// An input row: [h | a_{t-1} | encoded s (with its flag) | r | Gumbel | eps_z | eps_a | acted s]
    /// (the indices in [`input`]).
    pub(super) fn input_widths(&self) -> [usize; 8] {
        let (a, s) = (self.action_dim, self.obs_dim + 1);
        [self.hidden_size, a, s, 1, self.num_subtasks, self.latent_dim, a, s]
    }

    /// An output row: [h' | omega | mu | logvar | raw action | clipped action | value (if asked)]
    /// (the indices in [`output`]).
    pub(super) fn output_widths(&self, with_value: bool) -> [usize; 7] {
        let (k, l, a) = (self.num_subtasks, self.latent_dim, self.action_dim);
        [self.hidden_size, k, l, l, a, a, usize::from(with_value)]
    }
}

/// One batch of step inputs, packed row after row (layout: [`StepShape::input_widths`]).
#[derive(Debug)]
pub struct PackedRows {
    pub(super) shape: StepShape,
    pub(super) data: Vec<f32>,
    pub(super) rows: usize,
    /// Rows that encode a transition (every step but the first).
    pub(super) encodes: Vec<bool>,
    /// Rows that act with the policy mean.
    pub(super) deterministic: Vec<bool>,
    pub(super) with_value: bool,
}

impl PackedRows {
    /// Input group `g` of the rows that `keep` selects, concatenated.
    fn group(&self, g: usize, keep: impl Fn(usize) -> bool) -> Vec<f32> {
        let widths = self.shape.input_widths();
        let (width, start) = (widths.iter().sum::<usize>(), widths[..g].iter().sum::<usize>());
        (0..self.rows)
            .filter(|&r| keep(r))
            .flat_map(|r| &self.data[r * width + start..][..widths[g]])
            .copied()
            .collect()
    }
}

/// What the step protocol runs on: the libtorch [`SdvtModel`] (any device, any batch) or its
/// [`DenseModel`] copy (CPU, a few rows).
pub trait StepModel {
    fn shape(&self) -> StepShape;
    /// The packed output rows (layout: [`StepShape::output_widths`]) of packed input rows.
    fn forward_rows(&self, input: &PackedRows) -> Vec<f32>;
}

impl StepModel for SdvtModel {
    fn shape(&self) -> StepShape {
        StepShape {
            obs_dim: self.dims.obs_dim,
            action_dim: self.dims.action_dim,
            hidden_size: self.encoder.hidden_size,
            num_subtasks: self.encoder.num_subtasks,
            latent_dim: self.encoder.latent_dim,
        }
    }

    /// The rows go in as one tensor and come out as one: at small batches a step is bound by
    /// a hundred small libtorch calls besides the matrix products, so each call saved counts.
    fn forward_rows(&self, input: &PackedRows) -> Vec<f32> {
        let device = self.device();
        tch::no_grad(|| {
            let packed = Tensor::from_slice(&input.data).reshape([input.rows as i64, -1]).to(device);
            let sizes: Vec<i64> = input.shape.input_widths().iter().map(|&w| w as i64).collect();
            let groups = packed.split_with_sizes(sizes.as_slice(), 1);
            let group = |g: usize| &groups[g];
            let hidden = select_rows(
                &input.encodes,
                || {
                    let (last_action, state) = (group(input::LAST_ACTION), group(input::ENCODED_STATE));
                    self.encoder.gru_step(group(input::HIDDEN), last_action, state, group(input::REWARD))
                },
                || group(input::HIDDEN).shallow_clone(),
            );
            let posterior = self.encoder.heads(&hidden, group(input::GUMBEL), group(input::LATENT_NOISE));
            let latent = Tensor::cat(&[&posterior.mu, &posterior.logvar], -1);
            let act_state = group(input::ACTED_STATE);
            let policy_input =
                crate::policy::PolicyInput { state: act_state, latent: &latent, omega: &posterior.omega };
            let (mean, value) = if input.with_value {
                let (mean, value) = self.policy.forward(&policy_input);
                (mean, Some(value))
            } else {
                (self.policy.action_mean(&policy_input), None)
            };
            let action = select_rows(
                &input.deterministic,
                || mean.shallow_clone(),
                || &mean + self.policy.std() * group(input::ACTION_NOISE),
            );
            let mut outputs = vec![
                hidden,
                posterior.omega,
                posterior.mu,
                posterior.logvar,
                action.shallow_clone(),
                action.clamp(-1.0, 1.0),
            ];
            outputs.extend(value);
            let out = Tensor::cat(&outputs, 1).to_kind(Kind::Float).to_device(tch::Device::Cpu).contiguous();
            Vec::<f32>::try_from(out.flatten(0, -1)).expect("a float tensor")
        })
    }
}

/// A shared model steps as the model itself.
impl<M: StepModel + ?Sized> StepModel for std::sync::Arc<M> {
    fn shape(&self) -> StepShape {
        (**self).shape()
    }

    fn forward_rows(&self, input: &PackedRows) -> Vec<f32> {
        (**self).forward_rows(input)
    }
}

/// The acting part of a model (encoder and policy) copied out of libtorch, for CPU batches of
/// a few rows. There a libtorch step costs a hundred calls of about 3 µs of overhead each,
/// more than its arithmetic; this copy computes the same values (to float rounding) in plain
/// loops. Build it once per set of weights (a loaded checkpoint); it does not follow later
/// changes to the model.
#[derive(Debug, Clone)]
pub struct DenseModel {
    shape: StepShape,
    encoder: DenseEncoder,
    policy: DensePolicy,
}

impl DenseModel {
    pub fn new(model: &SdvtModel) -> Self {
        Self {
            shape: model.shape(),
            encoder: DenseEncoder::new(&model.encoder),
            policy: DensePolicy::new(&model.policy),
        }
    }

    /// This copy with a helper thread taking a share of each large product: for a step while
    /// another CPU is idle (the helper spins for the length of the forward). The results are
    /// the same bit for bit.
    pub fn with_helper(&self) -> WithHelper<'_> {
        WithHelper(self)
    }
}

/// See [`DenseModel::with_helper`].
pub struct WithHelper<'a>(&'a DenseModel);

impl StepModel for WithHelper<'_> {
    fn shape(&self) -> StepShape {
        self.0.shape
    }

    fn forward_rows(&self, input: &PackedRows) -> Vec<f32> {
        let _helper = crate::dense::engage();
        self.0.forward_rows(input)
    }
}

impl StepModel for DenseModel {
    fn shape(&self) -> StepShape {
        self.shape
    }

    fn forward_rows(&self, input: &PackedRows) -> Vec<f32> {
        let (n, shape) = (input.rows, self.shape);
        let (hd, a) = (shape.hidden_size, shape.action_dim);
        let all = |_| true;
        let mut hidden = input.group(input::HIDDEN, all);
        let encoding = |r: usize| input.encodes[r];
        if input.encodes.iter().any(|&e| e) {
            let [h, action, state, reward] = [input::HIDDEN, input::LAST_ACTION, input::ENCODED_STATE, input::REWARD]
                .map(|g| input.group(g, encoding));
            let next = self.encoder.gru_step(&h, &action, &state, &reward);
            let rows = (0..n).filter(|&r| encoding(r));
            for (r, h) in rows.zip(next.chunks_exact(hd)) {
                hidden[r * hd..(r + 1) * hd].copy_from_slice(h);
            }
        }
        let belief = self.encoder.heads(&hidden, &input.group(input::GUMBEL, all));
        let latent = concat_rows(n, &[&belief.mu, &belief.logvar]);
        let (mean, value) =
            self.policy.forward(n, &input.group(input::ACTED_STATE, all), &latent, &belief.omega, input.with_value);
        let action_noise = input.group(input::ACTION_NOISE, all);
        let mut out = Vec::with_capacity(n * shape.output_widths(input.with_value).iter().sum::<usize>());
        let (k, l) = (shape.num_subtasks, shape.latent_dim);
        for r in 0..n {
            out.extend_from_slice(&hidden[r * hd..][..hd]);
            out.extend_from_slice(&belief.omega[r * k..][..k]);
            out.extend_from_slice(&belief.mu[r * l..][..l]);
            out.extend_from_slice(&belief.logvar[r * l..][..l]);
            let mean = &mean[r * a..][..a];
            let action: Vec<f32> = if input.deterministic[r] {
                mean.to_vec()
            } else {
                mean.iter()
                    .zip(self.policy.std())
                    .zip(&action_noise[r * a..][..a])
                    .map(|((m, s), e)| m + s * e)
                    .collect()
            };
            out.extend_from_slice(&action);
            out.extend(action.iter().map(|v| v.clamp(-1.0, 1.0)));
            if let Some(value) = &value {
                out.push(value[r]);
            }
        }
        out
    }
}
