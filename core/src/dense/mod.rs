//! The dense CPU path: the acting networks (encoder and policy) copied out of libtorch and
//! computed in plain loops, for CPU batches of a few rows (docs/design.md, "Dense step").
//!
//! Why: at a few rows a libtorch step is bound by its per-call overhead (about 3 µs per op, a
//! hundred ops), not by the arithmetic. What: [`DenseEncoder`] and [`DensePolicy`] compute
//! what [`crate::encoder::Encoder`] and [`crate::policy::Policy`] compute, on row-major
//! slices; `protocol::DenseModel` runs the step protocol on them. It stays in `protocol/models.rs`,
//! beside the libtorch [`crate::protocol::StepModel`], because both write the same packed rows.
//!
//! * `linear`: the packed weights (a Linear layer, an MLP, an embedding) and slice helpers;
//! * `kernels`: the panels of a matrix product (AVX-512, AVX2 or plain) and the activations;
//! * `helper`: the helper thread that shares the panels of large products, and the hand-off
//!   protocol with its safety argument and model check;
//! * `encoder`, `policy`: the dense copies of the two networks;
//! * `gru`: the encoder's GRU over training sequences with its truncated backward by hand, for
//!   the VAE update, and `policy_tape`: the policy and critic over a PPO minibatch with their
//!   backward by hand (docs/design.md, "Training passes").
//!
//! The copies are built from the libtorch networks, so this module depends on `nets`,
//! `encoder` and `policy`, never the reverse. Every output adds its inputs in the same order
//! whatever the batch, the row block and the thread that computes its panel, so a row's
//! result is the same bits in any batch, with or without the helper.

mod encoder;
mod gru;
mod helper;
mod kernels;
mod linear;
mod policy;
mod policy_tape;

pub(crate) use encoder::DenseEncoder;
pub(crate) use gru::gru_forward;
pub use gru::GruTape;
pub(crate) use helper::engage;
pub(crate) use linear::concat_rows;
pub(crate) use policy::DensePolicy;
pub use policy_tape::PolicyTape;
