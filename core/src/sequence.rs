//! The encoder over whole training sequences (the VAE loss, RL2's PPO update) by either pass:
//! libtorch's GRU, or the hand-written CPU pass whose backward runs after the loss's
//! (docs/design.md, "Training passes").

use crate::dense::gru_forward;
pub use crate::dense::GruTape;
use crate::device::Pass;
use crate::encoder::{Encoder, Posterior};
use tch::Tensor;

/// The GRU's hidden state after each step, [T, B, Hd], over transitions [T, B, .] from h = 0
/// with truncation every `tbptt` steps; and, for the dense pass, the tape whose
/// [`GruTape::backward`] must follow the loss's backward.
pub fn gru_states(
    encoder: &Encoder,
    actions: &Tensor,
    next_states: &Tensor,
    rewards: &Tensor,
    tbptt: Option<usize>,
    pass: Pass,
) -> (Tensor, Option<GruTape>) {
    match pass {
        Pass::Libtorch => {
            let batch = actions.size()[1];
            let h0 = Tensor::zeros([batch, encoder.hidden_size as i64], (actions.kind(), actions.device()));
            (encoder.gru_sequence(actions, next_states, rewards, &h0, tbptt), None)
        }
        Pass::Dense => {
            let tape = gru_forward(encoder, &encoder.embed(actions, next_states, rewards), tbptt);
            (tape.hidden.shallow_clone(), Some(tape))
        }
    }
}

/// [`Encoder::encode_sequence`] by the given pass, with the dense pass's tape.
#[allow(clippy::too_many_arguments)]
pub fn encode_sequence(
    encoder: &Encoder,
    actions: &Tensor,
    next_states: &Tensor,
    rewards: &Tensor,
    gumbel: &Tensor,
    latent_noise: &Tensor,
    tbptt: Option<usize>,
    pass: Pass,
) -> (Posterior, Option<GruTape>) {
    let (hs, tape) = gru_states(encoder, actions, next_states, rewards, tbptt, pass);
    (encoder.heads_from_prior(&hs, gumbel, latent_noise), tape)
}
