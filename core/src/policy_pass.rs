//! The policy and critic over a PPO minibatch by either pass: libtorch's autograd graph, or the
//! hand-written CPU pass whose backward runs after the loss's (docs/design.md, "Training
//! passes").

pub use crate::dense::PolicyTape;
use crate::device::Pass;
use crate::policy::{Policy, PolicyInput};
use tch::Tensor;

/// How PPO's minibatches run the policy; the dense pass keeps its buffers from one minibatch
/// to the next.
#[derive(Debug)]
pub enum PolicyPass {
    Libtorch,
    Dense(Box<PolicyTape>),
}

impl PolicyPass {
    pub fn new(pass: Pass) -> Self {
        match pass {
            Pass::Libtorch => Self::Libtorch,
            Pass::Dense => Self::Dense(Box::default()),
        }
    }

    /// (action mean [N, A], value [N, 1]), as [`Policy::forward`] computes them.
    pub fn forward(&mut self, policy: &Policy, input: &PolicyInput) -> (Tensor, Tensor) {
        match self {
            Self::Libtorch => policy.forward(input),
            Self::Dense(tape) => tape.forward(policy, input),
        }
    }

    /// [`Policy::action_mean`] without a gradient.
    pub fn action_mean(&mut self, policy: &Policy, input: &PolicyInput) -> Tensor {
        match self {
            Self::Libtorch => tch::no_grad(|| policy.action_mean(input)),
            Self::Dense(tape) => tape.action_mean(policy, input),
        }
    }

    /// After the loss's backward: the dense pass hands the gradients of the policy's weights
    /// (and of RL2's belief) to autograd; libtorch's graph has already carried them.
    pub fn backward(&mut self, policy: &Policy) {
        if let Self::Dense(tape) = self {
            tape.backward(policy);
        }
    }
}
