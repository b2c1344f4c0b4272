//! Virtual training (docs/method.md, "Virtual training"; paper section 3.2): imaginary tasks
//! whose rewards the reward decoder generates from a latent drawn for a composition the agent
//! has not necessarily met.
//!
//! * SDVT ("rms"): y~ ~ Dirichlet(y_bar) per slot, drawn when the virtual meta-episode starts
//!   from the current composition mean (uniform while y_bar is all zero; docs/method.md,
//!   "Departures from the reference implementation", 3);
//!   z~_t ~ q(z | h_t, y~) after every step, and r~_{t+1} = clamp(D_R(z~_t; s_{t+1}, a_t, s_t), 0, 10)
//!   with the decoder's dropout active (masks from the slot's own stream).
//! * LDM ("ldm"): the virtual latent is a Dirichlet(1) mixture of latents of earlier real
//!   meta-episodes, fixed for the meta-episode (the reference discards this mixture;
//!   docs/method.md, "Departures from the reference implementation", 6).

use crate::rollout::Transition;
use sdvt_core::decoder::Dropout;
use sdvt_core::noise::NoiseStream;
use sdvt_core::SdvtModel;
use tch::Tensor;

/// Dirichlet(alpha) by normalised Gamma(alpha_k, 1) draws (correct for alpha_k < 1). An
/// all-zero alpha, or draws that all underflow, give the uniform composition.
pub fn dirichlet(alpha: &[f64], rng: &mut NoiseStream) -> Vec<f32> {
    let k = alpha.len();
    let uniform = vec![1.0 / k as f32; k];
    if alpha.iter().all(|&a| a <= 0.0) {
        return uniform;
    }
    let draws: Vec<f64> = alpha
        .iter()
        .map(|&a| if a > 0.0 { rng.sample(rand_distr::Gamma::new(a, 1.0).expect("positive shape")) } else { 0.0 })
        .collect();
    let total: f64 = draws.iter().sum();
    if !(total > 0.0 && total.is_finite()) {
        return uniform;
    }
    draws.iter().map(|d| (d / total) as f32).collect()
}

/// The imaginary task of every slot in a virtual meta-episode.
pub struct VirtualTasks {
    /// SDVT: y~ per slot [P, K]; None for LDM.
    compositions: Option<Tensor>,
    /// z~_t per slot [P, L].
    latents: Tensor,
    /// One stream per slot for the decoder's dropout masks and z~ noise.
    streams: Vec<NoiseStream>,
}

fn normals(streams: &mut [NoiseStream], width: usize) -> Tensor {
    let flat: Vec<f32> = streams.iter_mut().flat_map(|s| (0..width).map(|_| s.normal()).collect::<Vec<_>>()).collect();
    Tensor::from_slice(&flat).reshape([streams.len() as i64, width as i64])
}

impl VirtualTasks {
    /// SDVT: draw y~ from Dirichlet(y_bar) and z~_0 ~ q(z | h = 0, y~).
    pub fn compositions(model: &SdvtModel, composition_mean: &[f64], seeds: &[u64]) -> Self {
        let mut streams: Vec<NoiseStream> = seeds.iter().map(|&s| NoiseStream::new(s)).collect();
        let k = composition_mean.len();
        let flat: Vec<f32> = streams.iter_mut().flat_map(|s| dirichlet(composition_mean, s)).collect();
        let y = Tensor::from_slice(&flat).reshape([seeds.len() as i64, k as i64]);
        let hidden =
            Tensor::zeros([seeds.len() as i64, model.encoder.hidden_size as i64], (tch::Kind::Float, model.device()));
        let mut tasks = Self { compositions: Some(y), latents: Tensor::new(), streams };
        tasks.advance(model, &hidden);
        tasks
    }

    /// LDM: per slot a Dirichlet(1) mixture of the given earlier latents [N, L].
    pub fn mixtures(earlier_latents: &Tensor, seeds: &[u64]) -> Self {
        let mut streams: Vec<NoiseStream> = seeds.iter().map(|&s| NoiseStream::new(s)).collect();
        let n = earlier_latents.size()[0] as usize;
        let weights: Vec<f32> = streams.iter_mut().flat_map(|s| dirichlet(&vec![1.0; n], s)).collect();
        let w = Tensor::from_slice(&weights).reshape([seeds.len() as i64, n as i64]);
        Self { compositions: None, latents: w.matmul(earlier_latents), streams }
    }

    /// After the encoder has consumed a step: z~_{t+1} ~ q(z | h_{t+1}, y~) (SDVT; LDM keeps its latent).
    pub fn advance(&mut self, model: &SdvtModel, hidden: &Tensor) {
        if let Some(y) = &self.compositions {
            let noise = normals(&mut self.streams, model.encoder.latent_dim);
            self.latents = tch::no_grad(|| model.encoder.gaussian_given_y(hidden, y, &noise).2);
        }
    }

    /// r~_{t+1} for every slot of an environment step, raw scale, clamped to [0, 10], from the
    /// rows (s_t, a_t, s_{t+1}) of the transition.
    pub fn imagined_rewards(&mut self, model: &SdvtModel, tr: &Transition) -> Vec<f32> {
        let rows = |values: &[f32]| Tensor::from_slice(values).reshape([tr.env_rewards.len() as i64, -1]);
        let (prev_states, actions, next_states) = (rows(&tr.prev_states), rows(&tr.actions), rows(&tr.next_states));
        let decoder = model.reward_decoder.as_ref().expect("virtual training needs the reward decoder");
        let c = &model.config;
        let widths = [c.vae.state_embedding_size, c.vae.action_embedding_size, c.vae.state_embedding_size];
        let masks: Vec<Tensor> = widths
            .iter()
            .map(|&w| {
                let flat: Vec<f32> =
                    self.streams.iter_mut().flat_map(|s| s.dropout_mask(w, c.vae.dropout_rate)).collect();
                Tensor::from_slice(&flat).reshape([self.streams.len() as i64, w as i64])
            })
            .collect();
        let r = tch::no_grad(|| {
            let context = decoder.context(&self.latents);
            let rewards = decoder.forward(&context, &next_states, &prev_states, &actions, Dropout::Masks(&masks));
            rewards.clamp(0.0, c.vae.imagined_reward_max)
        });
        Vec::<f32>::try_from(r.flatten(0, -1)).unwrap_or_default()
    }
}
