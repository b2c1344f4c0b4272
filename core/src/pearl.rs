//! PEARL's networks, written once for the trainer and the server (docs/method.md, "PEARL"):
//! a probabilistic context encoder whose per-transition Gaussian factors multiply into the
//! posterior q(z | c), and a SAC agent conditioned on z (a tanh-Gaussian policy, two Q
//! functions, a V function and its slowly tracking target).

use crate::checkpoint::{self, BaselineManifest, CheckpointError, CheckpointInfo};
use crate::config::Config;
use crate::model::Dims;
use crate::nets::{linear, Activation, Mlp};
use std::path::Path;
use tch::nn::{self, Module};
use tch::{Device, Kind, Tensor};

/// The method preset whose agents this module holds.
pub const PRESET: &str = crate::config::PEARL_PRESET;

/// Bounds of the policy's log std (as rlkit and garage clamp it).
const LOG_STD_MIN: f64 = -20.0;
const LOG_STD_MAX: f64 = 2.0;
/// The smallest variance of a context factor.
const MIN_VARIANCE: f64 = 1e-7;

/// The VarStore groups, by prefix.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum PearlGroup {
    Encoder,
    Policy,
    Q1,
    Q2,
    V,
    TargetV,
}

impl PearlGroup {
    pub const ALL: [PearlGroup; 6] =
        [PearlGroup::Encoder, PearlGroup::Policy, PearlGroup::Q1, PearlGroup::Q2, PearlGroup::V, PearlGroup::TargetV];

    pub fn prefix(self) -> &'static str {
        match self {
            PearlGroup::Encoder => "pearl_encoder",
            PearlGroup::Policy => "pearl_policy",
            PearlGroup::Q1 => "pearl_q1",
            PearlGroup::Q2 => "pearl_q2",
            PearlGroup::V => "pearl_v",
            PearlGroup::TargetV => "pearl_target_v",
        }
    }
}

/// An MLP with ReLU hidden layers and a linear output; Xavier-uniform weights and zero biases
/// (garage's MLP modules).
#[derive(Debug)]
struct Head {
    hidden: Mlp,
    out: nn::Linear,
}

/// Xavier-uniform weights for `fan_out` outputs per head (the policy's mean and log-std heads
/// share one layer here, each initialised as garage's own head), zero biases.
fn xavier_(layer: &nn::Linear, fan_out: i64) {
    tch::no_grad(|| {
        let fan_in = layer.ws.size()[1];
        let bound = (6.0 / (fan_in + fan_out) as f64).sqrt();
        let _ = layer.ws.shallow_clone().uniform_(-bound, bound);
        if let Some(bs) = &layer.bs {
            let _ = bs.shallow_clone().zero_();
        }
    });
}

impl Head {
    fn new(path: nn::Path, input: usize, hidden: &[usize], output: usize, heads: usize) -> Self {
        let body = Mlp::new(&path / "hidden", input, hidden, Activation::Relu);
        let width = body.output_width(input);
        let out = linear(&path / "out", width, output);
        for layer in &body.layers {
            xavier_(layer, layer.ws.size()[0]);
        }
        xavier_(&out, (output / heads) as i64);
        Self { hidden: body, out }
    }

    fn forward(&self, x: &Tensor) -> Tensor {
        self.out.forward(&self.hidden.forward(x))
    }
}

/// q(z | c) for a batch of tasks: mean and variance, [T, L].
pub struct Posterior {
    pub mean: Tensor,
    pub variance: Tensor,
}

impl Posterior {
    /// The prior N(0, I) for `tasks` tasks.
    pub fn prior(tasks: i64, latent: i64, device: Device) -> Self {
        Self {
            mean: Tensor::zeros([tasks, latent], (Kind::Float, device)),
            variance: Tensor::ones([tasks, latent], (Kind::Float, device)),
        }
    }

    /// z = mean + sqrt(variance) * noise (noise [T, L], standard normal).
    pub fn sample(&self, noise: &Tensor) -> Tensor {
        &self.mean + self.variance.sqrt() * noise
    }

    /// KL(q || N(0, I)) per task, [T].
    pub fn kl_to_prior(&self) -> Tensor {
        ((&self.variance + self.mean.square() - 1.0 - self.variance.log()) * 0.5).sum_dim_intlist(
            -1,
            false,
            None::<Kind>,
        )
    }
}

/// What the policy gives for a batch of (s, z) rows.
pub struct PolicyOutput {
    /// tanh(pre_tanh): the action, [N, A].
    pub action: Tensor,
    /// log π(a | s, z) with the tanh correction, [N].
    pub log_prob: Tensor,
    pub mean: Tensor,
    pub log_std: Tensor,
    pub pre_tanh: Tensor,
}

#[derive(Debug)]
pub struct PearlAgent {
    pub config: Config,
    pub dims: Dims,
    pub vs: nn::VarStore,
    encoder: Head,
    policy: Head,
    q1: Head,
    q2: Head,
    v: Head,
    target_v: Head,
}

impl PearlAgent {
    /// Freshly initialised (the target V starts equal to V).
    pub fn new(config: &Config, dims: Dims, device: Device, init_seed: u64) -> Self {
        let _guard = crate::model::init_lock();
        tch::manual_seed(init_seed as i64);
        let vs = nn::VarStore::new(device);
        let root = vs.root();
        let (s, a, l) = (dims.obs_dim, dims.action_dim, config.pearl.pearl_latent_size);
        let (enc, net) = (&config.pearl.pearl_encoder_hidden_sizes, &config.pearl.pearl_net_hidden_sizes);
        let head = |group: PearlGroup, input, hidden: &[usize], output, heads| {
            Head::new(&root / group.prefix(), input, hidden, output, heads)
        };
        let agent = Self {
            encoder: head(PearlGroup::Encoder, Self::context_width(dims), enc, 2 * l, 1),
            policy: head(PearlGroup::Policy, s + l, net, 2 * a, 2),
            q1: head(PearlGroup::Q1, s + a + l, net, 1, 1),
            q2: head(PearlGroup::Q2, s + a + l, net, 1, 1),
            v: head(PearlGroup::V, s + l, net, 1, 1),
            target_v: head(PearlGroup::TargetV, s + l, net, 1, 1),
            config: config.clone(),
            dims,
            vs,
        };
        agent.soft_update_target(1.0);
        agent
    }

    /// A context transition is (s, a, r): garage's default (next observations left out).
    pub fn context_width(dims: Dims) -> usize {
        dims.obs_dim + dims.action_dim + 1
    }

    pub fn device(&self) -> Device {
        self.vs.device()
    }

    /// The variables of one group, sorted by name.
    pub fn variables(&self, group: PearlGroup) -> Vec<(String, Tensor)> {
        let prefix = format!("{}.", group.prefix());
        let mut vars: Vec<_> = self.vs.variables().into_iter().filter(|(n, _)| n.starts_with(&prefix)).collect();
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        vars
    }

    /// q(z | c) from contexts [T, N, C]: the product of the N per-transition Gaussians
    /// N(mu_n, sigma_n^2) (sigma_n^2 = softplus, at least 1e-7):
    /// sigma^2 = 1 / sum_n 1/sigma_n^2, mu = sigma^2 sum_n mu_n / sigma_n^2. The prior factor is
    /// not included, as in PEARL. N = 0 gives the prior.
    pub fn posterior(&self, context: &Tensor) -> Posterior {
        let (tasks, n) = (context.size()[0], context.size()[1]);
        let l = self.config.pearl.pearl_latent_size as i64;
        if n == 0 {
            return Posterior::prior(tasks, l, context.device());
        }
        let out = self.encoder.forward(context);
        let mu = out.narrow(-1, 0, l);
        let variance = out.narrow(-1, l, l).softplus().clamp_min(MIN_VARIANCE);
        product_of_gaussians(&mu, &variance)
    }

    /// π(· | s, z) sampled with `noise` [N, A] (zeros: the mean action).
    pub fn act(&self, obs: &Tensor, z: &Tensor, noise: &Tensor) -> PolicyOutput {
        let a = self.dims.action_dim as i64;
        let out = self.policy.forward(&Tensor::cat(&[obs, z], -1));
        let mean = out.narrow(-1, 0, a);
        let log_std = out.narrow(-1, a, a).clamp(LOG_STD_MIN, LOG_STD_MAX);
        let std = log_std.exp();
        let pre_tanh = &mean + &std * noise;
        let action = pre_tanh.tanh();
        let gaussian =
            (noise.square() * -0.5 - &log_std - 0.918_938_533_204_672_8).sum_dim_intlist(-1, false, None::<Kind>);
        let squash = (action.square() * -1.0 + 1.0 + 1e-6).log().sum_dim_intlist(-1, false, None::<Kind>);
        PolicyOutput { log_prob: gaussian - squash, action, mean, log_std, pre_tanh }
    }

    /// min(Q1, Q2)(s, a, z), and each, [N].
    pub fn q_values(&self, obs: &Tensor, action: &Tensor, z: &Tensor) -> (Tensor, Tensor) {
        let input = Tensor::cat(&[obs, action, z], -1);
        (self.q1.forward(&input).squeeze_dim(-1), self.q2.forward(&input).squeeze_dim(-1))
    }

    pub fn value(&self, obs: &Tensor, z: &Tensor) -> Tensor {
        self.v.forward(&Tensor::cat(&[obs, z], -1)).squeeze_dim(-1)
    }

    pub fn target_value(&self, obs: &Tensor, z: &Tensor) -> Tensor {
        self.target_v.forward(&Tensor::cat(&[obs, z], -1)).squeeze_dim(-1)
    }

    /// target ← tau V + (1 − tau) target.
    pub fn soft_update_target(&self, tau: f64) {
        tch::no_grad(|| {
            for ((_, src), (_, dst)) in self.variables(PearlGroup::V).iter().zip(self.variables(PearlGroup::TargetV)) {
                dst.shallow_clone().copy_(&(src * tau + &dst * (1.0 - tau)));
            }
        });
    }
}

/// Write the agent (every network, the target V included) as a new checkpoint directory.
pub fn save_checkpoint(agent: &PearlAgent, info: &CheckpointInfo, dir: &Path) -> Result<String, CheckpointError> {
    checkpoint::save_baseline(&agent.vs, &agent.config, agent.dims, info, dir)
}

/// Load and verify a PEARL checkpoint onto `device`: the agent, its manifest and its sha256.
pub fn load_checkpoint(dir: &Path, device: Device) -> Result<(PearlAgent, BaselineManifest, String), CheckpointError> {
    let checkpoint::VerifiedBaseline { manifest, contents, sha256 } = checkpoint::read_baseline(dir, PRESET)?;
    let agent = PearlAgent::new(&manifest.config, manifest.dims, device, 0);
    checkpoint::load_weights(&agent.vs, dir, &contents, PRESET)?;
    Ok((agent, manifest, sha256))
}

/// The product of Gaussian factors along dim 1 of [T, N, L] means and variances.
pub fn product_of_gaussians(mu: &Tensor, variance: &Tensor) -> Posterior {
    let precision = variance.reciprocal();
    let total = precision.sum_dim_intlist(1, false, None::<Kind>);
    let variance = total.reciprocal();
    let mean = &variance * (mu * &precision).sum_dim_intlist(1, false, None::<Kind>);
    Posterior { mean, variance }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_product_of_gaussians_matches_a_hand_computation() {
        // Two factors per latent dimension: N(1, 1) x N(3, 3) = N((1 + 1) / (4/3), 3/4) = N(1.5, 0.75);
        // N(0, 0.5) x N(2, 0.5) = N(1, 0.25).
        let mu = Tensor::from_slice(&[1.0f32, 0.0, 3.0, 2.0]).reshape([1, 2, 2]);
        let var = Tensor::from_slice(&[1.0f32, 0.5, 3.0, 0.5]).reshape([1, 2, 2]);
        let q = product_of_gaussians(&mu, &var);
        let mean: Vec<f32> = Vec::try_from(q.mean.reshape([-1])).unwrap();
        let variance: Vec<f32> = Vec::try_from(q.variance.reshape([-1])).unwrap();
        for (got, want) in mean.iter().chain(&variance).zip([1.5f32, 1.0, 0.75, 0.25]) {
            assert!((got - want).abs() < 1e-6, "{got} vs {want}");
        }
        // KL(N(1.5, 0.75) || N(0, 1)) + KL(N(1, 0.25) || N(0, 1)), by hand.
        let kl = 0.5 * (0.75 + 2.25 - 1.0 - 0.75f64.ln()) + 0.5 * (0.25 + 1.0 - 1.0 - 0.25f64.ln());
        assert!((f64::try_from(q.kl_to_prior().get(0)).unwrap() - kl).abs() < 1e-6);
    }

    #[test]
    fn one_factor_is_its_own_posterior_and_none_is_the_prior() {
        let mut config = Config::default();
        (config.pearl.pearl_encoder_hidden_sizes, config.pearl.pearl_net_hidden_sizes) = (vec![8], vec![8]);
        let dims = Dims { obs_dim: 3, action_dim: 2 };
        let agent = PearlAgent::new(&config, dims, Device::Cpu, 3);
        let l = config.pearl.pearl_latent_size as i64;
        let context = Tensor::randn([2, 1, PearlAgent::context_width(dims) as i64], (Kind::Float, Device::Cpu));
        let q = agent.posterior(&context);
        let raw = agent.encoder.forward(&context).squeeze_dim(1);
        assert!(q.mean.allclose(&raw.narrow(-1, 0, l), 1e-6, 1e-6, false));
        assert!(q.variance.allclose(&raw.narrow(-1, l, l).softplus().clamp_min(MIN_VARIANCE), 1e-5, 1e-6, false));
        let prior = agent.posterior(&context.narrow(1, 0, 0));
        assert_eq!(f64::try_from(prior.kl_to_prior().abs().max()).unwrap(), 0.0);
    }

    #[test]
    fn the_tanh_gaussian_log_density_matches_its_change_of_variables() {
        let mut config = Config::default();
        config.pearl.pearl_net_hidden_sizes = vec![8];
        let dims = Dims { obs_dim: 2, action_dim: 1 };
        let agent = PearlAgent::new(&config, dims, Device::Cpu, 4);
        let (obs, z) = (
            Tensor::randn([1, 2], (Kind::Float, Device::Cpu)),
            Tensor::randn([1, config.pearl.pearl_latent_size as i64], (Kind::Float, Device::Cpu)),
        );
        let out = agent.act(&obs, &z, &Tensor::from_slice(&[0.3f32]).reshape([1, 1]));
        let (m, ls, u) = (
            f64::try_from(out.mean.get(0).get(0)).unwrap(),
            f64::try_from(out.log_std.get(0).get(0)).unwrap(),
            f64::try_from(out.pre_tanh.get(0).get(0)).unwrap(),
        );
        let sd = ls.exp();
        let gaussian = -0.5 * ((u - m) / sd).powi(2) - ls - 0.5 * (2.0 * std::f64::consts::PI).ln();
        let expected = gaussian - (1.0 - u.tanh().powi(2) + 1e-6).ln();
        assert!((f64::try_from(out.log_prob.get(0)).unwrap() - expected).abs() < 1e-5);
        assert!(
            agent.target_value(&obs, &z).allclose(&agent.value(&obs, &z), 0.0, 0.0, false),
            "the target starts as V"
        );
    }
}
