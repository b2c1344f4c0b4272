//! The recurrent inference network q(y, z | tau_{:t}) (docs/method.md, "Inference network";
//! paper section 3.1).
//!
//! Transition embeddings [a (16), s' (32), r (16)] (ReLU) -> one GRU layer (orthogonal init,
//! zero biases) -> a latent head:
//! * GMVAE (SDVT, SD and their -LW variants): logits = MLP_y(h), omega = softmax(logits),
//!   y = softmax((logits + g) / tau) (soft Gumbel sample), (mu, var) = MLP_z([h, y]) with a
//!   softplus variance, z = mu + sqrt(var + 1e-10) * eps.
//! * Gaussian (VariBAD, LDM, RL2): mu, logvar = Linear(h); z = mu + exp(logvar / 2) * eps; K = 1.

use crate::config::Config;
use crate::nets::{linear, Activation, Embedding, Mlp};
use tch::nn::{self, Module};
use tch::{Kind, Tensor};

/// Encoder outputs at one or many indices; every tensor has the same leading shape.
#[derive(Debug)]
pub struct Posterior {
    /// GRU hidden state h.
    pub hidden: Tensor,
    /// Categorical logits (zeros for a Gaussian head), [.., K].
    pub logits: Tensor,
    /// omega = softmax(logits), [.., K].
    pub omega: Tensor,
    /// Soft Gumbel-softmax sample y (ones for a Gaussian head), [.., K].
    pub y: Tensor,
    pub mu: Tensor,
    /// Variance sigma^2 of q(z | h, y).
    pub var: Tensor,
    /// log(var + 1e-20): what the policy sees.
    pub logvar: Tensor,
    /// Reparameterised sample z.
    pub z: Tensor,
}

/// The soft Gumbel-softmax sample y = softmax((logits + g) / tau), g ~ Gumbel(0, 1).
pub fn gumbel_softmax(logits: &Tensor, gumbel: &Tensor, temperature: f64) -> Tensor {
    ((logits + gumbel) / temperature).softmax(-1, Kind::Float)
}

#[derive(Debug)]
pub(crate) enum LatentHead {
    Mixture { qy: Mlp, logits: nn::Linear, qz: Mlp, mu: nn::Linear, var: nn::Linear, temperature: f64 },
    Gaussian { mu: nn::Linear, logvar: nn::Linear },
}

#[derive(Debug)]
pub struct Encoder {
    pub(crate) action_embedding: Embedding,
    pub(crate) state_embedding: Embedding,
    pub(crate) reward_embedding: Embedding,
    pub(crate) weight_ih: Tensor,
    pub(crate) weight_hh: Tensor,
    pub(crate) bias_ih: Tensor,
    pub(crate) bias_hh: Tensor,
    pub(crate) head: LatentHead,
    pub hidden_size: usize,
    pub num_subtasks: usize,
    pub latent_dim: usize,
}

impl Encoder {
    pub fn new(path: nn::Path, config: &Config, state_dim: usize, action_dim: usize) -> Self {
        let hd = config.vae.encoder_gru_hidden_size;
        let input =
            config.vae.action_embedding_size + config.vae.state_embedding_size + config.vae.reward_embedding_size;
        let gru = &path / "gru";
        let orthogonal = nn::Init::Orthogonal { gain: 1.0 };
        let weight_ih = gru.var("weight_ih_l0", &[3 * hd as i64, input as i64], orthogonal);
        let weight_hh = gru.var("weight_hh_l0", &[3 * hd as i64, hd as i64], orthogonal);
        let bias_ih = gru.zeros("bias_ih_l0", &[3 * hd as i64]);
        let bias_hh = gru.zeros("bias_hh_l0", &[3 * hd as i64]);
        let (k, l) = (config.vae.vae_mixture_num, config.vae.latent_dim);
        let head = if config.vae.vae_mixture {
            let layers = &config.vae.encoder_mixture_layers;
            let qy = Mlp::new(&path / "qy", hd, layers, Activation::Relu);
            let qy_width = qy.output_width(hd);
            let qz = Mlp::new(&path / "qz", hd + k, layers, Activation::Relu);
            let qz_width = qz.output_width(hd + k);
            LatentHead::Mixture {
                logits: linear(&path / "qy_logits", qy_width, k),
                qy,
                mu: linear(&path / "qz_mu", qz_width, l),
                var: linear(&path / "qz_var", qz_width, l),
                qz,
                temperature: config.vae.gumbel_temperature,
            }
        } else {
            LatentHead::Gaussian { mu: linear(&path / "fc_mu", hd, l), logvar: linear(&path / "fc_logvar", hd, l) }
        };
        Self {
            action_embedding: Embedding::new(
                &path / "action_embedding",
                action_dim,
                config.vae.action_embedding_size,
                Activation::Relu,
            ),
            state_embedding: Embedding::new(
                &path / "state_embedding",
                state_dim,
                config.vae.state_embedding_size,
                Activation::Relu,
            ),
            reward_embedding: Embedding::new(
                &path / "reward_embedding",
                1,
                config.vae.reward_embedding_size,
                Activation::Relu,
            ),
            weight_ih,
            weight_hh,
            bias_ih,
            bias_hh,
            head,
            hidden_size: hd,
            num_subtasks: k,
            latent_dim: l,
        }
    }

    pub fn is_mixture(&self) -> bool {
        matches!(self.head, LatentHead::Mixture { .. })
    }

    /// GRU input [a_emb, s'_emb, r_emb] of transitions with shapes [.., A], [.., S], [.., 1].
    pub(crate) fn embed(&self, action: &Tensor, next_state: &Tensor, reward: &Tensor) -> Tensor {
        Tensor::cat(
            &[
                self.action_embedding.forward(action),
                self.state_embedding.forward(next_state),
                self.reward_embedding.forward(reward),
            ],
            -1,
        )
    }

    /// One GRU step for a batch: h [B, Hd] -> h' [B, Hd].
    pub fn gru_step(&self, hidden: &Tensor, action: &Tensor, next_state: &Tensor, reward: &Tensor) -> Tensor {
        let x = self.embed(action, next_state, reward);
        x.gru_cell(hidden, &self.weight_ih, &self.weight_hh, Some(&self.bias_ih), Some(&self.bias_hh))
    }

    /// The GRU over whole sequences [T, B, .] from h0 [B, Hd], with the hidden state detached
    /// every `tbptt` steps (truncated BPTT). Returns the hidden states after each step, [T, B, Hd].
    pub fn gru_sequence(
        &self,
        actions: &Tensor,
        next_states: &Tensor,
        rewards: &Tensor,
        h0: &Tensor,
        tbptt: Option<usize>,
    ) -> Tensor {
        let x = self.embed(actions, next_states, rewards);
        let steps = x.size()[0];
        let chunk = tbptt.map_or(steps, |c| c as i64).max(1);
        let params = [&self.weight_ih, &self.weight_hh, &self.bias_ih, &self.bias_hh];
        let mut h = h0.unsqueeze(0);
        let mut outputs = Vec::new();
        let mut start = 0;
        while start < steps {
            let len = chunk.min(steps - start);
            let (out, h_last) = x.narrow(0, start, len).gru(&h, &params, true, 1, 0.0, false, false, false);
            outputs.push(out);
            h = if tbptt.is_some() { h_last.detach() } else { h_last };
            start += len;
        }
        if outputs.is_empty() {
            return Tensor::zeros([0, h0.size()[0], self.hidden_size as i64], (h0.kind(), h0.device()));
        }
        Tensor::cat(&outputs, 0)
    }

    /// The latent heads on hidden states h [.., Hd] with the given noise: Gumbel [.., K]
    /// (ignored by a Gaussian head) and N(0, 1) [.., L].
    pub fn heads(&self, hidden: &Tensor, gumbel: &Tensor, latent_noise: &Tensor) -> Posterior {
        match &self.head {
            LatentHead::Mixture { qy, logits, temperature, .. } => {
                let logits = logits.forward(&qy.forward(hidden));
                let omega = logits.softmax(-1, Kind::Float);
                let y = gumbel_softmax(&logits, gumbel, *temperature);
                let (mu, var, z) = self.gaussian_given_y(hidden, &y, latent_noise);
                let logvar = (&var + 1e-20).log();
                Posterior { hidden: hidden.shallow_clone(), logits, omega, y, mu, var, logvar, z }
            }
            LatentHead::Gaussian { mu, logvar } => {
                let mu = mu.forward(hidden);
                let logvar = logvar.forward(hidden);
                let var = logvar.exp();
                let z = &mu + (&logvar * 0.5).exp() * latent_noise;
                let mut shape = hidden.size();
                *shape.last_mut().expect("hidden has a feature axis") = 1;
                let options = (hidden.kind(), hidden.device());
                Posterior {
                    hidden: hidden.shallow_clone(),
                    logits: Tensor::zeros(shape.as_slice(), options),
                    omega: Tensor::ones(shape.as_slice(), options),
                    y: Tensor::ones(shape.as_slice(), options),
                    mu,
                    var,
                    logvar,
                    z,
                }
            }
        }
    }

    /// q(z | h, y) for a given composition y (virtual training substitutes y~ here).
    /// Returns (mu, var, z). For a Gaussian head y is ignored.
    pub fn gaussian_given_y(&self, hidden: &Tensor, y: &Tensor, latent_noise: &Tensor) -> (Tensor, Tensor, Tensor) {
        match &self.head {
            LatentHead::Mixture { qz, mu, var, .. } => {
                let q = qz.forward(&Tensor::cat(&[hidden, y], -1));
                let mu = mu.forward(&q);
                let var = var.forward(&q).softplus();
                let z = &mu + (&var + 1e-10).sqrt() * latent_noise;
                (mu, var, z)
            }
            LatentHead::Gaussian { .. } => {
                let p = self.heads(hidden, y, latent_noise);
                (p.mu, p.var, p.z)
            }
        }
    }

    /// Sequence API for training: encode whole meta-episodes ([T, B, .] actions, next states
    /// with the rollout-end flag, raw rewards) from h = 0, prepending the prior at index 0.
    /// Noise: Gumbel [T+1, B, K] and N(0, 1) [T+1, B, L]. Outputs have T+1 indices.
    pub fn encode_sequence(
        &self,
        actions: &Tensor,
        next_states: &Tensor,
        rewards: &Tensor,
        gumbel: &Tensor,
        latent_noise: &Tensor,
        tbptt: Option<usize>,
    ) -> Posterior {
        let batch = actions.size()[1];
        let h0 = Tensor::zeros([batch, self.hidden_size as i64], (actions.kind(), actions.device()));
        let hs = self.gru_sequence(actions, next_states, rewards, &h0, tbptt);
        self.heads_from_prior(&hs, gumbel, latent_noise)
    }

    /// The latent heads on the prior (h = 0, index 0) followed by the hidden states `hs`
    /// [T, B, Hd] of a sequence run from it: outputs have T+1 indices.
    pub fn heads_from_prior(&self, hs: &Tensor, gumbel: &Tensor, latent_noise: &Tensor) -> Posterior {
        let h0 = hs.get(0).zeros_like().unsqueeze(0);
        self.heads(&Tensor::cat(&[h0, hs.shallow_clone()], 0), gumbel, latent_noise)
    }
}
