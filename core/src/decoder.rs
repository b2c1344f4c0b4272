//! Generative networks (docs/method.md, "Decoders"; paper sections 3.1 and 3.2): the state
//! (transition) decoder, the reward decoder with the optional latent context dispersion MLP, and
//! the learned prior p(z | y).
//!
//! Inputs are embedded (Linear + ReLU) and dropout goes on those embeddings. The decoders are
//! never in eval mode in the reference, so callers choose the dropout explicitly.

use crate::config::Config;
use crate::nets::{linear, Activation, Embedding, Mlp};
use tch::nn::{self, Module};
use tch::Tensor;

/// How dropout is applied to the decoder input embeddings.
#[derive(Debug, Clone, Copy)]
pub enum Dropout<'a> {
    /// No dropout (evaluation of the decoders, or a dropout rate of 0).
    Off,
    /// Given keep-masks (already scaled by 1 / (1 - p)), one per embedding in input order,
    /// drawn from the project's streams.
    Masks(&'a [Tensor]),
}

impl Dropout<'_> {
    fn apply(&self, x: Tensor, index: usize) -> Tensor {
        match self {
            Dropout::Off => x,
            Dropout::Masks(masks) => x * &masks[index],
        }
    }
}

/// p_theta_T(s_{t+1} | z, s_t, a_t): [z, emb(s_t), emb(a_t)] -> MLP -> s_{t+1} (absolute).
#[derive(Debug)]
pub struct StateDecoder {
    state_embedding: Embedding,
    action_embedding: Embedding,
    trunk: Mlp,
    output: nn::Linear,
}

impl StateDecoder {
    pub fn new(path: nn::Path, config: &Config, state_dim: usize, action_dim: usize) -> Self {
        let input = config.vae.latent_dim + config.vae.state_embedding_size + config.vae.action_embedding_size;
        let trunk = Mlp::new(&path / "fc", input, &config.vae.state_decoder_layers, Activation::Relu);
        let width = trunk.output_width(input);
        Self {
            state_embedding: Embedding::new(
                &path / "state_embedding",
                state_dim,
                config.vae.state_embedding_size,
                Activation::Relu,
            ),
            action_embedding: Embedding::new(
                &path / "action_embedding",
                action_dim,
                config.vae.action_embedding_size,
                Activation::Relu,
            ),
            trunk,
            output: linear(&path / "output", width, state_dim),
        }
    }

    /// Dropout masks (if given) in the order [state embedding, action embedding].
    pub fn forward(&self, latent: &Tensor, state: &Tensor, action: &Tensor, dropout: Dropout) -> Tensor {
        let s = dropout.apply(self.state_embedding.forward(state), 0);
        let a = dropout.apply(self.action_embedding.forward(action), 1);
        self.output.forward(&self.trunk.forward_concat(&[latent, &s, &a]))
    }
}

/// p_theta_R(r_{t+1} | c, s_{t+1}, a_t, s_t) where the context c is the dispersed h_hat = D(z)
/// (SDVT, SDVT-LW) or z itself. Holds the learned prior p(z | y) of the GMVAE.
#[derive(Debug)]
pub struct RewardDecoder {
    state_embedding: Embedding,
    action_embedding: Embedding,
    dispersion: Option<(Mlp, nn::Linear)>,
    prior: Option<(nn::Linear, nn::Linear)>,
    trunk: Mlp,
    output: nn::Linear,
}

impl RewardDecoder {
    pub fn new(path: nn::Path, config: &Config, state_dim: usize, action_dim: usize) -> Self {
        let (k, l, hd) = (config.vae.vae_mixture_num, config.vae.latent_dim, config.vae.encoder_gru_hidden_size);
        let dispersion = config.vae.vae_extrapolate.then(|| {
            let mlp = Mlp::new(&path / "dispersion", l, &config.vae.dispersion_layers, Activation::Relu);
            let width = mlp.output_width(l);
            (mlp, linear(&path / "dispersion_output", width, hd))
        });
        let prior = config.vae.vae_mixture.then(|| (linear(&path / "pzy_mu", k, l), linear(&path / "pzy_var", k, l)));
        let context = if dispersion.is_some() { hd } else { l };
        let input = context + 2 * config.vae.state_embedding_size + config.vae.action_embedding_size;
        let trunk = Mlp::new(&path / "fc", input, &config.vae.reward_decoder_layers, Activation::Relu);
        let width = trunk.output_width(input);
        Self {
            state_embedding: Embedding::new(
                &path / "state_embedding",
                state_dim,
                config.vae.state_embedding_size,
                Activation::Relu,
            ),
            action_embedding: Embedding::new(
                &path / "action_embedding",
                action_dim,
                config.vae.action_embedding_size,
                Activation::Relu,
            ),
            dispersion,
            prior,
            trunk,
            output: linear(&path / "output", width, 1),
        }
    }

    pub fn has_dispersion(&self) -> bool {
        self.dispersion.is_some()
    }

    /// The decoding context: h_hat = D(z) with the dispersion MLP, else z.
    pub fn context(&self, latent: &Tensor) -> Tensor {
        match &self.dispersion {
            Some((mlp, out)) => out.forward(&mlp.forward(latent)),
            None => latent.shallow_clone(),
        }
    }

    /// Predicted raw reward [.., 1]. Dropout masks in the order
    /// [emb(s_{t+1}), emb(a_t), emb(s_t)]; the context is broadcast over extra leading axes.
    pub fn forward(
        &self,
        context: &Tensor,
        next_state: &Tensor,
        prev_state: &Tensor,
        action: &Tensor,
        dropout: Dropout,
    ) -> Tensor {
        let sn = dropout.apply(self.state_embedding.forward(next_state), 0);
        let a = dropout.apply(self.action_embedding.forward(action), 1);
        let sp = dropout.apply(self.state_embedding.forward(prev_state), 2);
        self.output.forward(&self.trunk.forward_concat(&[context, &sn, &a, &sp]))
    }

    /// The learned prior p(z | y) = N(mu_p(y), softplus(.)): (mu_p, var_p). GMVAE only.
    pub fn prior(&self, y: &Tensor) -> Option<(Tensor, Tensor)> {
        self.prior.as_ref().map(|(mu, var)| (mu.forward(y), var.forward(y).softplus()))
    }
}
