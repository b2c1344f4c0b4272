//! The VAE objective (docs/method.md, "ELBO and VAE loss"; paper eq. 3 to 5 and 7): every ELBO
//! term as its own function, and `vae_loss`, which subsamples ELBO and decode indices and
//! combines the terms with the preset's coefficients. All reductions are means, as in the
//! reference, except VariBAD's KL, which is averaged over ELBOs and summed over trajectories
//! (docs/method.md, "ELBO and VAE loss", the VariBAD / LDM term).

use crate::config::Config;
use crate::decoder::Dropout;
use crate::device::Pass;
use crate::model::SdvtModel;
use crate::noise::NoiseStream;
use crate::sequence::{gru_states, GruTape};
use tch::{Device, Kind, Tensor};

const LOG_2PI: f64 = 1.837_877_066_409_345_3;

/// log N(x; mu, var) summed over the last axis.
pub fn log_normal(x: &Tensor, mu: &Tensor, var: &Tensor) -> Tensor {
    ((x - mu).square() / var + var.log() + LOG_2PI).sum_dim_intlist(-1, false, None) * -0.5
}

/// Single-sample Monte Carlo KL(q(z|h,y) || p(z|y)) at the encoder's z sample:
/// mean over rows of [log N(z; mu, var + 1e-8) - log N(z; mu_p, var_p + 1e-8)].
pub fn gaussian_kl_to_prior(z: &Tensor, mu: &Tensor, var: &Tensor, prior_mu: &Tensor, prior_var: &Tensor) -> Tensor {
    (log_normal(z, mu, &(var + 1e-8)) - log_normal(z, prior_mu, &(prior_var + 1e-8))).mean(Kind::Float)
}

/// Analytic KL(q(y|h) || Uniform(K)) = sum_k omega_k log omega_k + log K, mean over rows.
pub fn categorical_kl_to_uniform(logits: &Tensor) -> Tensor {
    let k = *logits.size().last().expect("logits have a K axis") as f64;
    let log_omega = logits.log_softmax(-1, Kind::Float);
    ((log_omega.exp() * &log_omega).sum_dim_intlist(-1, false, None) + k.ln()).mean(Kind::Float)
}

/// Occupancy weights w_k = log K * exp(k - K), k = 1..K (paper Eq. 7, 'exp' type).
pub fn occupancy_weights(k: usize, device: Device) -> Tensor {
    let log_k = (k as f64).ln();
    let weights: Vec<f32> = (1..=k).map(|i| (log_k * (i as f64 - k as f64).exp()) as f32).collect();
    Tensor::from_slice(&weights).to(device)
}

/// Occupancy regularisation on the soft Gumbel samples y: mean over rows of sum_k w_k y_k.
pub fn occupancy_loss(y: &Tensor) -> Tensor {
    let k = *y.size().last().expect("y has a K axis") as usize;
    (y * occupancy_weights(k, y.device())).sum_dim_intlist(-1, false, None).mean(Kind::Float)
}

/// Latent context dispersion: mean of (h_hat - stopgrad(h))^2 over rows and dims.
pub fn dispersion_loss(dispersed: &Tensor, hidden: &Tensor) -> Tensor {
    (dispersed - hidden.detach()).square().mean(Kind::Float)
}

/// Reward reconstruction: mean squared error.
pub fn reward_reconstruction_loss(predicted: &Tensor, target: &Tensor) -> Tensor {
    (predicted - target).square().mean(Kind::Float)
}

/// State reconstruction: MSE averaged over the state dims, then over rows.
pub fn state_reconstruction_loss(predicted: &Tensor, target: &Tensor) -> Tensor {
    (predicted - target).square().mean_dim(-1, false, Kind::Float).mean(Kind::Float)
}

/// Analytic KL(N(mu, exp(logvar)) || N(prior_mu, exp(prior_logvar))) of diagonal Gaussians,
/// summed over the last axis.
pub fn gaussian_kl(mu: &Tensor, logvar: &Tensor, prior_mu: &Tensor, prior_logvar: &Tensor) -> Tensor {
    let l = *mu.size().last().expect("latent axis") as f64;
    let ratio = (logvar - prior_logvar).exp();
    let mahalanobis = (prior_mu - mu).square() / prior_logvar.exp();
    ((prior_logvar - logvar).sum_dim_intlist(-1, false, None) - l
        + ratio.sum_dim_intlist(-1, false, None)
        + mahalanobis.sum_dim_intlist(-1, false, None))
        * 0.5
}

/// A batch of real meta-episodes from the VAE buffer, time-major: [T, B, .].
#[derive(Debug)]
pub struct VaeBatch {
    pub prev_states: Tensor,
    pub actions: Tensor,
    pub next_states: Tensor,
    /// Raw rewards r_{t+1}, [T, B, 1].
    pub rewards: Tensor,
}

/// The randomness of one VAE update, drawn up front as tensors.
#[derive(Debug)]
pub struct VaeNoise {
    /// Gumbel noise of the encoder's y samples, [T+1, B, K].
    pub gumbel: Tensor,
    /// N(0, 1) of the encoder's z samples (used by the KL term), [T+1, B, L].
    pub latent: Tensor,
    /// N(0, 1) of the independent reconstruction sample z_hat, [T+1, B, L].
    pub reconstruction: Tensor,
    /// ELBO indices j in {0..T} (prior included), [N_e, B].
    pub elbo_index: Tensor,
    /// Decode time indices t in {0..T-1}, [N_e, N_d, B].
    pub decode_index: Tensor,
    /// Dropout keep-masks of the reward decoder's embeddings [emb(s'), emb(a), emb(s)] and of
    /// the state decoder's [emb(s), emb(a)], each [N_e, N_d, B, width]; empty without dropout.
    pub reward_masks: Vec<Tensor>,
    pub state_masks: Vec<Tensor>,
}

impl VaeNoise {
    /// Draw everything from a project stream, so an update is reproducible and independent
    /// of anything else running in the process.
    pub fn draw(config: &Config, steps: i64, batch: i64, device: Device, stream: &mut NoiseStream) -> Self {
        let (k, l) = (config.vae.vae_mixture_num as i64, config.vae.latent_dim as i64);
        let (ne, nd) = (config.vae.vae_subsample_elbos as i64, config.vae.vae_subsample_decodes as i64);
        let (s_emb, a_emb) = (config.vae.state_embedding_size as i64, config.vae.action_embedding_size as i64);
        let rate = config.vae.dropout_rate;
        let mut masks = |widths: &[i64]| -> Vec<Tensor> {
            if rate == 0.0 {
                return Vec::new();
            }
            widths.iter().map(|&w| stream.dropout_tensor(&[ne, nd, batch, w], rate).to(device)).collect()
        };
        let reward_masks = masks(&[s_emb, a_emb, s_emb]);
        let state_masks = masks(&[s_emb, a_emb]);
        Self {
            gumbel: stream.gumbel_tensor(&[steps + 1, batch, k]).to(device),
            latent: stream.normal_tensor(&[steps + 1, batch, l]).to(device),
            reconstruction: stream.normal_tensor(&[steps + 1, batch, l]).to(device),
            elbo_index: stream.index_tensor(steps as usize + 1, &[ne, batch]).to(device),
            decode_index: stream.index_tensor(steps as usize, &[ne, nd, batch]).to(device),
            reward_masks,
            state_masks,
        }
    }

    fn dropout<'a>(masks: &'a [Tensor]) -> Dropout<'a> {
        if masks.is_empty() {
            Dropout::Off
        } else {
            Dropout::Masks(masks)
        }
    }
}

/// Every term of one VAE loss evaluation (unweighted; None where the preset has no such term)
/// and the weighted total.
#[derive(Debug)]
pub struct VaeLossTerms {
    pub reward: Tensor,
    pub state: Tensor,
    pub gaussian_kl: Option<Tensor>,
    pub categorical_kl: Option<Tensor>,
    pub occupancy: Option<Tensor>,
    pub dispersion: Option<Tensor>,
    pub kl_previous: Option<Tensor>,
    pub total: Tensor,
    /// The hand-written GRU pass's tape (Pass::Dense), whose backward follows the loss's.
    gru: Option<GruTape>,
}

impl VaeLossTerms {
    /// Gradients of `total` into every parameter it depends on (accumulated in their grads).
    pub fn backward(&mut self) {
        self.total.backward();
        if let Some(tape) = self.gru.take() {
            tape.backward();
        }
    }

    /// (name, value) of every term present, for logs.
    pub fn scalars(&self) -> Vec<(&'static str, f64)> {
        let mut out = vec![("vae/reward", self.reward.double_value(&[])), ("vae/state", self.state.double_value(&[]))];
        for (name, term) in [
            ("vae/gaussian_kl", &self.gaussian_kl),
            ("vae/categorical_kl", &self.categorical_kl),
            ("vae/occupancy", &self.occupancy),
            ("vae/dispersion", &self.dispersion),
            ("vae/kl_previous", &self.kl_previous),
        ] {
            if let Some(t) = term {
                out.push((name, t.double_value(&[])));
            }
        }
        out.push(("vae/total", self.total.double_value(&[])));
        out
    }
}

/// Rows of `x` [T', B, D] at time indices `index` [.., B] -> [.., B, D].
fn gather_time(x: &Tensor, index: &Tensor) -> Tensor {
    let d = *x.size().last().expect("feature axis");
    let shape = index.size();
    let flat = index.reshape([-1, *shape.last().expect("batch axis")]);
    let gathered = x.gather(0, &flat.unsqueeze(-1).expand([flat.size()[0], flat.size()[1], d], false), false);
    let mut out_shape = shape.clone();
    out_shape.push(d);
    gathered.reshape(out_shape.as_slice())
}

/// The VAE loss of one batch (docs/method.md, "ELBO and VAE loss"), with the GRU pass of the
/// batch's device. Needs the decoders (not RL2). Differentiate it with
/// [`VaeLossTerms::backward`].
///
/// The GRU runs over the whole meta-episodes; the latent heads are evaluated only at the
/// subsampled ELBO indices (and, for VariBAD's KL, the index before each), with the noise of
/// those indices. The terms equal the reference's, which evaluates every index and then
/// subsamples, at a fraction of the cost.
pub fn vae_loss(model: &SdvtModel, batch: &VaeBatch, noise: &VaeNoise) -> VaeLossTerms {
    vae_loss_with(model, batch, noise, Pass::for_device(batch.actions.device()))
}

/// [`vae_loss`] with the given pass for the GRU (the tests compare the two).
pub fn vae_loss_with(model: &SdvtModel, batch: &VaeBatch, noise: &VaeNoise, pass: Pass) -> VaeLossTerms {
    let config = &model.config;
    let reward_decoder = model.reward_decoder.as_ref().expect("vae_loss needs the decoders (not RL2)");
    let state_decoder = model.state_decoder.as_ref().expect("vae_loss needs the decoders (not RL2)");
    let encoder = &model.encoder;
    let b = batch.actions.size()[1];
    let h0 = Tensor::zeros([b, encoder.hidden_size as i64], (batch.actions.kind(), batch.actions.device()));
    let tbptt = Some(config.vae.tbptt_stepsize);
    let (hs, gru) = gru_states(encoder, &batch.actions, &batch.next_states, &batch.rewards, tbptt, pass);
    let hidden = Tensor::cat(&[h0.unsqueeze(0), hs], 0); // [T+1, B, Hd], index 0 = prior
    let at_elbo = |x: &Tensor| gather_time(x, &noise.elbo_index);
    let post = encoder.heads(&at_elbo(&hidden), &at_elbo(&noise.gumbel), &at_elbo(&noise.latent));
    let mixture = encoder.is_mixture();

    // The GMVAE decodes an independent sample z_hat; VariBAD/LDM decode the encoder's z.
    let z_hat = if mixture {
        &post.mu + (&post.logvar * 0.5).exp() * at_elbo(&noise.reconstruction)
    } else {
        post.z.shallow_clone()
    };
    let at_decode = |x: &Tensor| gather_time(x, &noise.decode_index);
    let (prev, action, next, reward) = (
        at_decode(&batch.prev_states),
        at_decode(&batch.actions),
        at_decode(&batch.next_states),
        at_decode(&batch.rewards),
    );

    let context = reward_decoder.context(&z_hat);
    let predicted_reward =
        reward_decoder.forward(&context.unsqueeze(1), &next, &prev, &action, VaeNoise::dropout(&noise.reward_masks));
    let reward_loss = reward_reconstruction_loss(&predicted_reward, &reward);
    let predicted_state =
        state_decoder.forward(&z_hat.unsqueeze(1), &prev, &action, VaeNoise::dropout(&noise.state_masks));
    let state_loss = state_reconstruction_loss(&predicted_state, &next);
    let mut total = &reward_loss * config.vae.rew_loss_coeff + &state_loss * config.vae.state_loss_coeff;

    let (mut gaussian_kl_term, mut categorical_kl, mut occupancy, mut dispersion, mut kl_previous) =
        (None, None, None, None, None);
    if mixture {
        let (prior_mu, prior_var) = reward_decoder.prior(&post.y).expect("the GMVAE has a learned prior");
        let g = gaussian_kl_to_prior(&post.z, &post.mu, &post.var, &prior_mu, &prior_var);
        let c = categorical_kl_to_uniform(&post.logits);
        total += &g * config.vae.gauss_loss_coeff + &c * config.vae.cat_loss_coeff;
        if config.vae.occ_loss_coeff != 0.0 {
            let o = occupancy_loss(&post.y);
            total += &o * config.vae.occ_loss_coeff;
            occupancy = Some(o);
        }
        if reward_decoder.has_dispersion() {
            let d = dispersion_loss(&context, &post.hidden);
            total += &d * config.vae.ext_loss_coeff;
            dispersion = Some(d);
        }
        gaussian_kl_term = Some(g);
        categorical_kl = Some(c);
    } else {
        // KL(q_j || q_{j-1}) with q_{-1} = N(0, I), at each ELBO index j.
        let previous_index = (&noise.elbo_index - 1).clamp_min(0);
        let at_previous = |x: &Tensor| gather_time(x, &previous_index);
        let previous = encoder.heads(&at_previous(&hidden), &at_previous(&noise.gumbel), &at_previous(&noise.latent));
        let first = noise.elbo_index.eq(0).unsqueeze(-1);
        let prior_mu = previous.mu.zeros_like().where_self(&first, &previous.mu);
        let prior_logvar = previous.logvar.zeros_like().where_self(&first, &previous.logvar);
        let kl = gaussian_kl(&post.mu, &post.logvar, &prior_mu, &prior_logvar);
        let k = kl.mean_dim(0, false, Kind::Float).sum(Kind::Float);
        total += &k * config.vae.kl_weight;
        kl_previous = Some(k);
    }
    VaeLossTerms {
        reward: reward_loss,
        state: state_loss,
        gaussian_kl: gaussian_kl_term,
        categorical_kl,
        occupancy,
        dispersion,
        kl_previous,
        total,
        gru,
    }
}
