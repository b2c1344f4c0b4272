//! Bare counterparts of the parts of an iteration, for the benchmark commands: the same
//! networks called directly on ready tensors of the same shapes, with none of the trainer's
//! bookkeeping (no step protocol, storage, noise streams, subsampling, optimiser or clipping).
//! A part of the trainer is efficient when it is close to its counterpart.

use sdvt_core::policy::PolicyInput;
use sdvt_core::{Config, SdvtModel};
use std::time::Instant;
use tch::{Kind, Tensor};

#[derive(Debug, Clone, Copy)]
pub struct BareTimings {
    /// One batched forward of every slot (GRU step, latent heads, policy with value), seconds.
    pub inference_per_step_s: f64,
    /// PPO's passes: forward and backward of the policy on every minibatch of every epoch.
    pub ppo_s: f64,
    /// One VAE update's passes: GRU forward + backward over the batch's meta-episodes and the
    /// decoders on the subsampled shapes.
    pub vae_update_s: f64,
}

fn randn(shape: &[i64]) -> Tensor {
    Tensor::randn(shape, (Kind::Float, tch::Device::Cpu))
}

/// The bare counterpart of one rollout step's inference: a batched GRU step, the latent heads
/// and the policy with its value, on ready tensors of `slots` rows.
pub struct BareForward {
    state: Tensor,
    action: Tensor,
    reward: Tensor,
    gumbel: Tensor,
    noise: Tensor,
    hidden: Tensor,
}

impl BareForward {
    pub fn new(model: &SdvtModel, slots: usize) -> Self {
        let p = slots as i64;
        let (s, a) = (model.dims.state_dim() as i64, model.dims.action_dim as i64);
        let (k, l, hd) =
            (model.encoder.num_subtasks as i64, model.encoder.latent_dim as i64, model.encoder.hidden_size as i64);
        Self {
            state: randn(&[p, s]),
            action: randn(&[p, a]),
            reward: randn(&[p, 1]),
            gumbel: randn(&[p, k]),
            noise: randn(&[p, l]),
            hidden: Tensor::zeros([p, hd], (Kind::Float, tch::Device::Cpu)),
        }
    }

    pub fn run(&mut self, model: &SdvtModel) {
        tch::no_grad(|| {
            self.hidden = model.encoder.gru_step(&self.hidden, &self.action, &self.state, &self.reward);
            let post = model.encoder.heads(&self.hidden, &self.gumbel, &self.noise);
            let latent = Tensor::cat(&[&post.mu, &post.logvar], -1);
            let _ = model.policy.forward(&PolicyInput { state: &self.state, latent: &latent, omega: &post.omega });
        });
    }
}

/// Time the counterparts for `slots` parallel meta-episodes of `steps` steps.
pub fn bare_timings(model: &SdvtModel, slots: usize, steps: usize, inference_steps: usize) -> BareTimings {
    let c: &Config = &model.config;
    let (s, a) = (model.dims.state_dim() as i64, model.dims.action_dim as i64);
    let (k, l, hd) =
        (model.encoder.num_subtasks as i64, model.encoder.latent_dim as i64, model.encoder.hidden_size as i64);

    // Rollout inference, back to back (the caches stay warm).
    let mut forward = BareForward::new(model, slots);
    let start = Instant::now();
    for _ in 0..inference_steps {
        forward.run(model);
    }
    let inference_per_step_s = start.elapsed().as_secs_f64() / inference_steps.max(1) as f64;

    // PPO passes.
    let rows = (slots * steps) as i64;
    let per = (rows / c.ppo.ppo_num_minibatch.max(1) as i64).max(1);
    let (states, latents, omegas) = (randn(&[per, s]), randn(&[per, 2 * l]), randn(&[per, k]).softmax(-1, Kind::Float));
    let start = Instant::now();
    for _ in 0..c.ppo.ppo_num_epochs * c.ppo.ppo_num_minibatch {
        let (mean, value) = model.policy.forward(&PolicyInput { state: &states, latent: &latents, omega: &omegas });
        (mean.square().mean(Kind::Float) + value.square().mean(Kind::Float)).backward();
    }
    let ppo_s = start.elapsed().as_secs_f64();

    // One VAE update's passes.
    let (t, b) = (steps as i64, c.vae.vae_batch_num_trajs as i64);
    let (ne, nd) = (c.vae.vae_subsample_elbos as i64, c.vae.vae_subsample_decodes as i64);
    let start = Instant::now();
    let h0 = Tensor::zeros([b, hd], (Kind::Float, tch::Device::Cpu));
    let hs = model.encoder.gru_sequence(&randn(&[t, b, a]), &randn(&[t, b, s]), &randn(&[t, b, 1]), &h0, None);
    let mut loss = hs.square().mean(Kind::Float);
    let elbo_hidden = hs.narrow(0, 0, ne.min(t));
    let post = model.encoder.heads(&elbo_hidden, &randn(&[ne.min(t), b, k]), &randn(&[ne.min(t), b, l]));
    loss += post.z.square().mean(Kind::Float);
    if let (Some(rd), Some(sd)) = (&model.reward_decoder, &model.state_decoder) {
        let z = post.z.unsqueeze(1);
        let shape = |d: i64| randn(&[ne.min(t), nd, b, d]);
        let context = rd.context(&z);
        let none = sdvt_core::decoder::Dropout::Off;
        loss += rd.forward(&context, &shape(s), &shape(s), &shape(a), none).square().mean(Kind::Float);
        loss += sd.forward(&z, &shape(s), &shape(a), none).square().mean(Kind::Float);
    }
    loss.backward();
    let vae_update_s = start.elapsed().as_secs_f64();
    for (_, v) in model.vs.variables() {
        let mut g = v.grad();
        if g.defined() {
            let _ = g.zero_();
        }
    }
    BareTimings { inference_per_step_s, ppo_s, vae_update_s }
}

/// Print each part's time next to its counterpart's and the ratio (goal: at most 1.25).
pub fn print_comparison(parts: &[(&str, f64, f64, &str)]) {
    println!("each part of an iteration next to its bare counterpart (goal: ratio <= 1.25):");
    for (name, ours, bare, what) in parts {
        println!("  {name:<18} {ours:>8.3} s vs {bare:>8.3} s ({what}): {:.2}x", ours / bare.max(1e-9));
    }
}

/// Bare counterparts of MAML's parts: the policy MLP called directly on ready tensors.
#[derive(Debug, Clone, Copy)]
pub struct MamlBareTimings {
    /// One forward of θ on `slots` rows (what every environment step of collection needs).
    pub forward_per_step_s: f64,
    /// One policy-gradient forward and backward over one task's batch of `rows` rows (what an
    /// inner step needs; TRPO's step takes many such passes per task).
    pub gradient_per_task_s: f64,
}

/// Time the bare MAML passes on `policy` (means over repeated calls).
pub fn maml_bare_timings(policy: &sdvt_core::maml::MamlPolicy, slots: usize, rows: usize) -> MamlBareTimings {
    use sdvt_core::maml::distribution;
    let (s, a) = (policy.dims.obs_dim as i64, policy.dims.action_dim as i64);
    let params = policy.params();
    let obs = randn(&[slots as i64, s]);
    let forward_per_step_s = mean_time(200, || {
        let _ = tch::no_grad(|| distribution(&params, &obs).mean);
    });
    let (batch_obs, batch_actions, advantages) =
        (randn(&[rows as i64, s]), randn(&[rows as i64, a]), randn(&[rows as i64]));
    let gradient_per_task_s = mean_time(20, || {
        let loss = -(distribution(&params, &batch_obs).log_prob(&batch_actions) * &advantages).mean(Kind::Float);
        let _ = Tensor::run_backward(&[loss], &params, false, false);
    });
    MamlBareTimings { forward_per_step_s, gradient_per_task_s }
}

/// Bare counterparts of PEARL's parts: its networks called directly on ready tensors.
#[derive(Debug, Clone, Copy)]
pub struct PearlBareTimings {
    /// One policy forward on `slots` rows of (s, z) (every environment step of collection).
    pub forward_per_step_s: f64,
    /// The passes of one gradient step: the posterior of the context batch, the Q, V and policy
    /// losses on the RL batch, and one backward through their sum (no sampling, no optimiser).
    pub gradient_step_s: f64,
}

pub fn pearl_bare_timings(agent: &sdvt_core::pearl::PearlAgent, slots: usize) -> PearlBareTimings {
    let c = &agent.config;
    let (s, a, l) = (agent.dims.obs_dim as i64, agent.dims.action_dim as i64, c.pearl.pearl_latent_size as i64);
    let (t, b, n) = (
        c.pearl.pearl_meta_batch_size as i64,
        c.pearl.pearl_batch_size as i64,
        c.pearl.pearl_embedding_batch_size as i64,
    );
    let (obs, z, noise) = (randn(&[slots as i64, s]), randn(&[slots as i64, l]), randn(&[slots as i64, a]));
    let forward_per_step_s = mean_time(200, || {
        let _ = tch::no_grad(|| agent.act(&obs, &z, &noise).action);
    });
    let context = randn(&[t, n, sdvt_core::pearl::PearlAgent::context_width(agent.dims) as i64]);
    let (batch_obs, actions, next_obs) = (randn(&[t * b, s]), randn(&[t * b, a]).tanh(), randn(&[t * b, s]));
    let (rewards, z_noise, action_noise) = (randn(&[t * b]), randn(&[t, l]), randn(&[t * b, a]));
    let gradient_step_s = mean_time(10, || {
        let posterior = agent.posterior(&context);
        let z = posterior.sample(&z_noise).repeat_interleave_self_int(b, 0, None);
        let new = agent.act(&batch_obs, &z.detach(), &action_noise);
        let (q1, q2) = agent.q_values(&batch_obs, &actions, &z);
        let target = tch::no_grad(|| agent.target_value(&next_obs, &z)) + &rewards;
        let (n1, n2) = agent.q_values(&batch_obs, &new.action, &z.detach());
        let min_q = n1.minimum(&n2);
        let v = agent.value(&batch_obs, &z.detach());
        let loss = posterior.kl_to_prior().sum(Kind::Float)
            + (&q1 - &target).square().mean(Kind::Float)
            + (&q2 - &target).square().mean(Kind::Float)
            + (v - (&min_q - &new.log_prob).detach()).square().mean(Kind::Float)
            + (&new.log_prob - &min_q).mean(Kind::Float);
        loss.backward();
    });
    PearlBareTimings { forward_per_step_s, gradient_step_s }
}

fn mean_time(reps: usize, mut f: impl FnMut()) -> f64 {
    f();
    let start = Instant::now();
    for _ in 0..reps {
        f();
    }
    start.elapsed().as_secs_f64() / reps as f64
}
