//! The policy pi(a | s, b) and value V(s, b) on the belief b = (mu, logvar, omega)
//! (docs/method.md, "Policy on the belief").
//!
//! Each input group (state, [mu, logvar], omega) is normalised by its own running mean/var,
//! then embedded (Linear + tanh, 64 units); actor and critic are separate tanh MLPs with normc
//! init (gain 5/3); the critic head has PyTorch's default init, the mean head normc gain 1, no
//! tanh. std = exp(softclip(logstd)) in (policy_min_std, policy_max_std), state-independent.

use crate::config::Config;
use crate::nets::{linear, normc_, Activation, Embedding, Mlp};
use crate::normaliser::RunningMeanStd;
use serde::{Deserialize, Serialize};
use tch::nn::{self, Module};
use tch::{Device, Tensor};

/// Gain of the normc init of the actor/critic trunks: calculate_gain('tanh').
const TANH_GAIN: f64 = 5.0 / 3.0;

/// Running statistics of the three input groups. ȳ (the composition mean of virtual
/// training) is `prob.mean`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PolicyNormalisers {
    pub state: RunningMeanStd,
    pub latent: RunningMeanStd,
    /// Absent when the policy does not see omega (VariBAD, LDM, RL2).
    pub prob: Option<RunningMeanStd>,
}

/// One batch of policy inputs: state [N, S] (flag 0), latent [N, 2L] = [mu, logvar], omega [N, K].
#[derive(Debug)]
pub struct PolicyInput<'a> {
    pub state: &'a Tensor,
    pub latent: &'a Tensor,
    pub omega: &'a Tensor,
}

#[derive(Debug)]
pub(crate) struct Normalised {
    pub(crate) mean: Tensor,
    pub(crate) inv_std: Tensor,
}

#[derive(Debug)]
pub struct Policy {
    pub(crate) state_features: Embedding,
    pub(crate) latent_features: Embedding,
    pub(crate) prob_features: Option<Embedding>,
    pub(crate) actor: Mlp,
    pub(crate) critic: Mlp,
    pub(crate) critic_head: nn::Linear,
    pub(crate) mean_head: nn::Linear,
    logstd: Tensor,
    min_std: f64,
    max_std: f64,
    through_encoder: bool,
    normalisers: PolicyNormalisers,
    pub(crate) cached: Vec<Normalised>,
    device: Device,
}

impl Policy {
    pub fn new(path: nn::Path, config: &Config, state_dim: usize, action_dim: usize) -> Self {
        let (k, l) = (config.vae.vae_mixture_num, config.vae.latent_dim);
        let sees_prob = config.ppo.pass_prob_to_policy && config.vae.vae_mixture && k > 1;
        let state_features = Embedding::new(
            &path / "state_features",
            state_dim,
            config.ppo.policy_state_embedding_dim,
            Activation::Tanh,
        );
        let latent_features =
            Embedding::new(&path / "latent_features", 2 * l, config.ppo.policy_latent_embedding_dim, Activation::Tanh);
        let prob_features = sees_prob.then(|| {
            Embedding::new(&path / "prob_features", k, config.ppo.policy_prob_embedding_dim, Activation::Tanh)
        });
        let input = config.ppo.policy_state_embedding_dim
            + config.ppo.policy_latent_embedding_dim
            + if sees_prob { config.ppo.policy_prob_embedding_dim } else { 0 };
        let actor = Mlp::new(&path / "actor", input, &config.ppo.policy_layers, Activation::Tanh);
        let critic = Mlp::new(&path / "critic", input, &config.ppo.policy_layers, Activation::Tanh);
        actor.normc_(TANH_GAIN);
        critic.normc_(TANH_GAIN);
        let width = actor.output_width(input);
        let critic_head = linear(&path / "critic_head", width, 1);
        let mean_head = linear(&path / "mean_head", width, action_dim);
        normc_(&mean_head, 1.0);
        let logstd = path.var("logstd", &[action_dim as i64], nn::Init::Const(config.policy_init_std.ln()));
        let normalisers = PolicyNormalisers {
            state: RunningMeanStd::new(state_dim),
            latent: RunningMeanStd::new(2 * l),
            prob: sees_prob.then(|| RunningMeanStd::new(k)),
        };
        let mut policy = Self {
            state_features,
            latent_features,
            prob_features,
            actor,
            critic,
            critic_head,
            mean_head,
            logstd,
            min_std: config.ppo.policy_min_std,
            max_std: config.ppo.policy_max_std,
            through_encoder: config.vae.rlloss_through_encoder,
            normalisers: normalisers.clone(),
            cached: Vec::new(),
            device: path.device(),
        };
        policy.set_normalisers(normalisers);
        policy
    }

    pub fn sees_prob(&self) -> bool {
        self.prob_features.is_some()
    }

    pub fn normalisers(&self) -> &PolicyNormalisers {
        &self.normalisers
    }

    /// The embeddings of the state, the latent and (if seen) omega, in the features' order;
    /// `cached` holds their normalisers in the same order.
    pub(crate) fn embeddings(&self) -> Vec<&Embedding> {
        [Some(&self.state_features), Some(&self.latent_features), self.prob_features.as_ref()]
            .into_iter()
            .flatten()
            .collect()
    }

    /// Whether the policy loss trains the encoder through the belief (RL2 only).
    pub(crate) fn trains_encoder(&self) -> bool {
        self.through_encoder
    }

    /// Replace the running statistics (checkpoint load, resume). Dimensions must match.
    pub fn set_normalisers(&mut self, normalisers: PolicyNormalisers) {
        let groups = [Some(&normalisers.state), Some(&normalisers.latent), normalisers.prob.as_ref()];
        self.cached = groups
            .into_iter()
            .flatten()
            .map(|rms| {
                let (mean, inv_std) = rms.tensors(self.device);
                Normalised { mean, inv_std }
            })
            .collect();
        self.normalisers = normalisers;
    }

    /// Update the input normalisers with one PPO batch (once per update, before the epochs).
    pub fn update_normalisers(&mut self, input: &PolicyInput) {
        let mut normalisers = self.normalisers.clone();
        normalisers.state.update(input.state);
        normalisers.latent.update(input.latent);
        if let Some(prob) = normalisers.prob.as_mut() {
            prob.update(input.omega);
        }
        self.set_normalisers(normalisers);
    }

    /// The 192-d (128-d without omega) feature vector of a batch.
    fn features(&self, input: &PolicyInput) -> Tensor {
        // Gradient isolation: only RL2 lets the policy loss reach the encoder.
        let (latent, omega) = if self.through_encoder {
            (input.latent.shallow_clone(), input.omega.shallow_clone())
        } else {
            (input.latent.detach(), input.omega.detach())
        };
        let norm = |x: &Tensor, n: &Normalised| (x - &n.mean) * &n.inv_std;
        let parts: Vec<Tensor> = self
            .embeddings()
            .into_iter()
            .zip(&self.cached)
            .zip([input.state, &latent, &omega])
            .map(|((embedding, n), x)| embedding.forward(&norm(x, n)))
            .collect();
        Tensor::cat(&parts, -1)
    }

    /// Action mean [N, A].
    pub fn action_mean(&self, input: &PolicyInput) -> Tensor {
        self.mean_head.forward(&self.actor.forward(&self.features(input)))
    }

    /// (action mean [N, A], value [N, 1]) sharing one feature computation.
    pub fn forward(&self, input: &PolicyInput) -> (Tensor, Tensor) {
        let features = self.features(input);
        let mean = self.mean_head.forward(&self.actor.forward(&features));
        let value = self.critic_head.forward(&self.critic.forward(&features));
        (mean, value)
    }

    pub fn value(&self, input: &PolicyInput) -> Tensor {
        self.critic_head.forward(&self.critic.forward(&self.features(input)))
    }

    /// std = exp(softclip(logstd)), softclip(x) = tanh((x - c) * 2 / (hi - lo)) * (hi - lo) / 2 + c
    /// with lo = ln(min_std), hi = ln(max_std), c = (lo + hi) / 2.
    pub fn std(&self) -> Tensor {
        let (lo, hi) = (self.min_std.ln(), self.max_std.ln());
        let c = (lo + hi) / 2.0;
        let half_range = (hi - lo) / 2.0;
        (((&self.logstd - c) / half_range).tanh() * half_range + c).exp()
    }

    /// log pi(a) of the diagonal Gaussian, summed over action dims: [N, 1].
    pub fn log_prob(&self, mean: &Tensor, action: &Tensor) -> Tensor {
        let std = self.std();
        let z = (action - mean) / &std;
        let per_dim = z.square() * -0.5 - std.log() - 0.5 * (2.0 * std::f64::consts::PI).ln();
        per_dim.sum_dim_intlist(-1, true, None)
    }

    /// Entropy of the action distribution, summed over action dims (a scalar: std is state-independent).
    pub fn entropy(&self) -> Tensor {
        (self.std().log() + 0.5 + 0.5 * (2.0 * std::f64::consts::PI).ln()).sum(None)
    }
}
