//! MAML's policy and its inner loop, written once for the trainer and the server
//! (docs/method.md, "MAML").
//!
//! A Gaussian MLP policy (tanh hidden layers, a state-independent log std) whose parameters
//! are passed explicitly, so that an adapted copy θ' = θ − α ∇θ L_inner(θ) can act, and the
//! outer objective can be differentiated through the adaptation (second-order gradients).
//! The inner loss is plain policy gradient, with advantages from a linear feature baseline
//! fitted on the same episodes, as garage's MAML-TRPO does.

use crate::checkpoint::{self, BaselineManifest, CheckpointError, CheckpointInfo};
use crate::config::Config;
use crate::model::Dims;
use std::path::Path;
use tch::{nn, Device, Kind, Tensor};

/// The method preset whose agents this module holds.
pub const PRESET: &str = crate::config::MAML_PRESET;

/// The VarStore prefix of every MAML parameter.
pub const PREFIX: &str = "maml_policy";

/// 0.5 ln(2π): the Gaussian log-density's constant per dimension.
const HALF_LOG_2PI: f64 = 0.918_938_533_204_672_8;

/// The meta-learned initial parameters θ of the Gaussian MLP policy.
#[derive(Debug)]
pub struct MamlPolicy {
    pub config: Config,
    pub dims: Dims,
    pub vs: nn::VarStore,
    /// Parameter names in the order of [`MamlPolicy::params`]: weight and bias of each layer,
    /// the output layer last, then `log_std`.
    names: Vec<String>,
    /// The VarStore's tensors in that order.
    params: Vec<Tensor>,
}

impl MamlPolicy {
    /// Freshly initialised: Xavier-uniform weights, zero biases, log std = ln(policy_init_std)
    /// (garage's GaussianMLPPolicy). `init_seed` seeds libtorch's generator under the same lock
    /// as [`crate::SdvtModel::new`].
    pub fn new(config: &Config, dims: Dims, device: Device, init_seed: u64) -> Self {
        let _guard = crate::model::init_lock();
        tch::manual_seed(init_seed as i64);
        let vs = nn::VarStore::new(device);
        let path = vs.root() / PREFIX;
        let (mut names, mut params) = (Vec::new(), Vec::new());
        let mut input = dims.obs_dim;
        let widths: Vec<usize> = config.maml.maml_hidden_sizes.iter().copied().chain([dims.action_dim]).collect();
        for (layer, &output) in widths.iter().enumerate() {
            let bound = (6.0 / (input + output) as f64).sqrt();
            let layer_path = &path / format!("l{layer}");
            params.push(layer_path.var(
                "weight",
                &[output as i64, input as i64],
                nn::Init::Uniform { lo: -bound, up: bound },
            ));
            params.push(layer_path.var("bias", &[output as i64], nn::Init::Const(0.0)));
            names.extend([format!("l{layer}.weight"), format!("l{layer}.bias")]);
            input = output;
        }
        params.push(path.var("log_std", &[dims.action_dim as i64], nn::Init::Const(config.policy_init_std.ln())));
        names.push("log_std".into());
        let names = names.into_iter().map(|n| format!("{PREFIX}.{n}")).collect();
        Self { config: config.clone(), dims, vs, names, params }
    }

    /// θ: the VarStore's tensors (they require grad), in [`MamlPolicy::names`] order.
    pub fn params(&self) -> Vec<Tensor> {
        self.params.iter().map(Tensor::shallow_clone).collect()
    }

    pub fn names(&self) -> &[String] {
        &self.names
    }

    pub fn device(&self) -> Device {
        self.vs.device()
    }

    /// θ detached, as leaves that require grad: the start of an adaptation that is not
    /// differentiated through (evaluation, serving).
    pub fn detached_params(&self) -> Vec<Tensor> {
        detach_leaves(&self.params())
    }
}

/// Copies of `params` cut from their graph, each a leaf that requires grad.
pub fn detach_leaves(params: &[Tensor]) -> Vec<Tensor> {
    params.iter().map(|p| p.detach().set_requires_grad(true)).collect()
}

/// The action distribution of a batch of observations: a diagonal Gaussian.
pub struct Gaussian {
    /// [N, A]
    pub mean: Tensor,
    /// [A]
    pub log_std: Tensor,
}

/// π_params(· | obs) for obs [N, S].
pub fn distribution(params: &[Tensor], obs: &Tensor) -> Gaussian {
    let layers = (params.len() - 1) / 2;
    let mut x = obs.shallow_clone();
    for layer in 0..layers {
        x = x.matmul(&params[2 * layer].tr()) + &params[2 * layer + 1];
        if layer + 1 < layers {
            x = x.tanh();
        }
    }
    Gaussian { mean: x, log_std: params[params.len() - 1].shallow_clone() }
}

impl Gaussian {
    /// log π(a | s) per row, [N].
    pub fn log_prob(&self, actions: &Tensor) -> Tensor {
        let z = (actions - &self.mean) * (-&self.log_std).exp();
        (z.square() * -0.5 - &self.log_std - HALF_LOG_2PI).sum_dim_intlist(-1, false, None::<Kind>)
    }

    /// KL(old || self) per row, [N].
    pub fn kl_from(&self, old: &Gaussian) -> Tensor {
        let var_ratio = (&old.log_std * 2.0 - &self.log_std * 2.0).exp();
        let mean_term = (&old.mean - &self.mean).square() * (&self.log_std * -2.0).exp();
        ((&self.log_std - &old.log_std) + (var_ratio + mean_term) * 0.5 - 0.5).sum_dim_intlist(-1, false, None::<Kind>)
    }

    /// a = mean + std * noise (noise [N, A], standard normal).
    pub fn sample(&self, noise: &Tensor) -> Tensor {
        &self.mean + self.log_std.exp() * noise
    }
}

/// What the environment gets for a policy action: clip(a / scale, -1, 1) (garage's
/// `expected_action_scale`).
pub fn env_action(action: f32, scale: f64) -> f32 {
    ((action as f64 / scale) as f32).clamp(-1.0, 1.0)
}

/// Equal-length episodes of one task: obs [E, T, S], actions [E, T, A], rewards [E, T].
pub struct Episodes {
    pub obs: Tensor,
    pub actions: Tensor,
    pub rewards: Tensor,
}

impl Episodes {
    fn flat(&self) -> (Tensor, Tensor) {
        let (s, a) = (self.obs.size()[2], self.actions.size()[2]);
        (self.obs.reshape([-1, s]), self.actions.reshape([-1, a]))
    }
}

/// Reverse discounted sums along the time axis of [E, T]: out_t = x_t + factor * out_{t+1}.
fn discounted(x: &Tensor, factor: f64) -> Tensor {
    let (e, t) = (x.size()[0] as usize, x.size()[1] as usize);
    let values: Vec<f64> = Vec::try_from(x.to_kind(Kind::Double).reshape([-1])).expect("a dense tensor");
    let mut out = vec![0.0f64; values.len()];
    for episode in 0..e {
        let mut acc = 0.0;
        for step in (0..t).rev() {
            acc = values[episode * t + step] + factor * acc;
            out[episode * t + step] = acc;
        }
    }
    Tensor::from_slice(&out).reshape([e as i64, t as i64]).to_kind(x.kind()).to_device(x.device())
}

/// garage's linear feature baseline: least squares (ridge 1e-5, raised tenfold while the
/// solution is not finite) of the returns on [clip(s, ±10), clip(s, ±10)², t, t², t³, 1],
/// t = step / 100, fitted on these episodes and evaluated on them. [E, T].
pub fn linear_baseline(obs: &Tensor, returns: &Tensor) -> Tensor {
    let (e, t) = (obs.size()[0], obs.size()[1]);
    let o = obs.to_kind(Kind::Double).clamp(-10.0, 10.0);
    let time = (Tensor::arange(t, (Kind::Double, obs.device())) / 100.0).reshape([1, t, 1]).expand([e, t, 1], false);
    let ones = Tensor::ones([e, t, 1], (Kind::Double, obs.device()));
    let features = Tensor::cat(
        &[o.shallow_clone(), o.square(), time.shallow_clone(), time.square(), time.pow_tensor_scalar(3), ones],
        -1,
    );
    let x = features.reshape([e * t, -1]);
    let y = returns.to_kind(Kind::Double).reshape([e * t, 1]);
    let (gram, rhs) = (x.tr().matmul(&x), x.tr().matmul(&y));
    let identity = Tensor::eye(gram.size()[0], (Kind::Double, obs.device()));
    let mut ridge = 1e-5;
    let mut weights = Tensor::linalg_solve(&(&gram + &identity * ridge), &rhs, true);
    for _ in 0..4 {
        if bool::try_from(weights.isfinite().all()).unwrap_or(false) {
            break;
        }
        ridge *= 10.0;
        weights = Tensor::linalg_solve(&(&gram + &identity * ridge), &rhs, true);
    }
    x.matmul(&weights).reshape([e, t]).to_kind(returns.kind())
}

/// The inner loop's advantages of `episodes`: GAE(γ, λ) against the linear baseline fitted on
/// their returns; with `maml_center_adv`, (A − mean) / (var + 1e-8) over the batch, as garage
/// writes it (the variance, not the std: docs/method.md, "MAML"). No gradient flows through them.
pub fn advantages(episodes: &Episodes, config: &Config) -> Tensor {
    tch::no_grad(|| {
        let gamma = config.policy_gamma;
        let t = episodes.rewards.size()[1];
        let baseline = linear_baseline(&episodes.obs, &discounted(&episodes.rewards, gamma));
        let next = Tensor::cat(&[baseline.narrow(1, 1, t - 1), baseline.narrow(1, 0, 1).zeros_like()], 1);
        let deltas = &episodes.rewards + next * gamma - &baseline;
        let advantages = discounted(&deltas, gamma * config.policy_tau);
        if config.maml.maml_center_adv {
            (&advantages - advantages.mean(None::<Kind>)) / (advantages.var(false) + 1e-8)
        } else {
            advantages
        }
    })
}

/// L_inner(params) = −mean over steps of log π_params(a | s) · A: plain policy gradient.
pub fn inner_loss(params: &[Tensor], episodes: &Episodes, advantages: &Tensor) -> Tensor {
    let (obs, actions) = episodes.flat();
    let log_prob = distribution(params, &obs).log_prob(&actions);
    -(log_prob * advantages.reshape([-1])).mean(None::<Kind>)
}

/// One batch of the inner loop: episodes and their advantages.
pub struct InnerBatch {
    pub episodes: Episodes,
    pub advantages: Tensor,
}

impl InnerBatch {
    pub fn new(episodes: Episodes, config: &Config) -> Self {
        let advantages = advantages(&episodes, config);
        Self { episodes, advantages }
    }
}

/// θ' after one inner step per batch: θ_{i+1} = θ_i − α ∇ L_inner(θ_i; batch i). With
/// `differentiable` the steps stay in the graph (the outer update differentiates through them);
/// without, θ' is detached (acting, line search, evaluation). `params` must require grad.
pub fn adapt(params: &[Tensor], batches: &[&InnerBatch], inner_lr: f64, differentiable: bool) -> Vec<Tensor> {
    let mut current: Vec<Tensor> = params.iter().map(Tensor::shallow_clone).collect();
    for batch in batches {
        let loss = inner_loss(&current, &batch.episodes, &batch.advantages);
        let grads = Tensor::run_backward(&[loss], &current, differentiable, differentiable);
        current = current.iter().zip(&grads).map(|(p, g)| p - g * inner_lr).collect();
        if !differentiable {
            current = detach_leaves(&current);
        }
    }
    current
}

/// Write θ as a new checkpoint directory (atomically); returns its sha256.
pub fn save_checkpoint(policy: &MamlPolicy, info: &CheckpointInfo, dir: &Path) -> Result<String, CheckpointError> {
    checkpoint::save_baseline(&policy.vs, &policy.config, policy.dims, info, dir)
}

/// Load and verify a MAML checkpoint onto `device`: the policy, its manifest and its sha256.
pub fn load_checkpoint(dir: &Path, device: Device) -> Result<(MamlPolicy, BaselineManifest, String), CheckpointError> {
    let checkpoint::VerifiedBaseline { manifest, contents, sha256 } = checkpoint::read_baseline(dir, PRESET)?;
    let policy = MamlPolicy::new(&manifest.config, manifest.dims, device, 0);
    checkpoint::load_weights(&policy.vs, dir, &contents, PRESET)?;
    Ok((policy, manifest, sha256))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn small_config() -> Config {
        let mut config = Config { policy_init_std: 0.7, ..Config::default() };
        config.maml.maml_hidden_sizes = vec![5];
        config
    }

    fn episodes(seed: i64, e: i64, t: i64, dims: Dims) -> Episodes {
        tch::manual_seed(seed);
        let opts = (Kind::Double, Device::Cpu);
        Episodes {
            obs: Tensor::randn([e, t, dims.obs_dim as i64], opts),
            actions: Tensor::randn([e, t, dims.action_dim as i64], opts),
            rewards: Tensor::rand([e, t], opts),
        }
    }

    /// J(θ) = L_inner(adapt(θ; pre); post): the meta-objective of one task.
    fn meta_objective(params: &[Tensor], pre: &InnerBatch, post: &InnerBatch, differentiable: bool) -> Tensor {
        let adapted = adapt(params, &[pre], 0.3, differentiable);
        inner_loss(&adapted, &post.episodes, &post.advantages)
    }

    #[test]
    fn the_gradient_through_the_adaptation_matches_finite_differences() {
        let config = small_config();
        let dims = Dims { obs_dim: 3, action_dim: 2 };
        let mut policy = MamlPolicy::new(&config, dims, Device::Cpu, 7);
        policy.vs.double();
        let params = policy.params();
        let pre = InnerBatch::new(episodes(1, 4, 6, dims), &config);
        let post = InnerBatch::new(episodes(2, 4, 6, dims), &config);
        let second_order = Tensor::run_backward(&[meta_objective(&params, &pre, &post, true)], &params, false, false);
        // First-order MAML: the post-adaptation gradient taken at θ', as if θ' = θ + const.
        let adapted = adapt(&params, &[&pre], 0.3, false);
        let first_order =
            Tensor::run_backward(&[inner_loss(&adapted, &post.episodes, &post.advantages)], &adapted, false, false);

        let eps = 1e-6;
        let (mut worst, mut first_order_gap, mut scale) = (0.0f64, 0.0f64, 0.0f64);
        for (i, p) in params.iter().enumerate() {
            for j in 0..p.numel() as i64 {
                let flat = p.view([-1]);
                let at = |delta: f64| {
                    tch::no_grad(|| {
                        let _ = flat.get(j).f_add_(&Tensor::from(delta)).unwrap();
                    });
                    let value = f64::try_from(meta_objective(&params, &pre, &post, false)).unwrap();
                    tch::no_grad(|| {
                        let _ = flat.get(j).f_sub_(&Tensor::from(delta)).unwrap();
                    });
                    value
                };
                let numeric = (at(eps) - at(-eps)) / (2.0 * eps);
                let analytic = f64::try_from(second_order[i].view([-1]).get(j)).unwrap();
                let approximate = f64::try_from(first_order[i].view([-1]).get(j)).unwrap();
                worst = worst.max((numeric - analytic).abs());
                first_order_gap = first_order_gap.max((numeric - approximate).abs());
                scale = scale.max(numeric.abs());
            }
        }
        assert!(worst < 1e-7 * scale.max(1.0), "second-order gradient off by {worst} (scale {scale})");
        // The check has teeth: the first-order gradient is measurably wrong here.
        assert!(first_order_gap > 1e3 * worst.max(1e-12), "first-order gap {first_order_gap} vs {worst}");
    }

    #[test]
    fn a_checkpoint_round_trips_and_each_reader_refuses_the_other_kind() {
        let config = small_config();
        let dims = Dims { obs_dim: 3, action_dim: 2 };
        let policy = MamlPolicy::new(&config, dims, Device::Cpu, 11);
        let dir = std::env::temp_dir().join(format!("sdvt-maml-ckpt-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let source = crate::ConfigSource {
            preset: PRESET.into(),
            profile: "cpu".into(),
            benchmark: "native".into(),
            overrides: vec![],
        };
        let info =
            CheckpointInfo { source, benchmark: Default::default(), frames: 5, wall_time_s: 0.0, git_commit: None };
        let sha = save_checkpoint(&policy, &info, &dir.join("maml")).unwrap();
        let (loaded, manifest, loaded_sha) = load_checkpoint(&dir.join("maml"), Device::Cpu).unwrap();
        assert_eq!((sha, manifest.config.maml.maml_hidden_sizes.clone()), (loaded_sha, vec![5]));
        for (a, b) in policy.params().iter().zip(loaded.params()) {
            assert!(a.equal(&b));
        }
        let refused = checkpoint::load(&dir.join("maml"), Device::Cpu).unwrap_err().to_string();
        assert!(refused.contains("holds a `maml` agent"), "{refused}");

        let sdvt = crate::SdvtModel::new(&Config::default(), dims, Device::Cpu, 1);
        let sdvt_info =
            CheckpointInfo { source: crate::ConfigSource { preset: "sdvt".into(), ..info.source.clone() }, ..info };
        checkpoint::save(&sdvt, &sdvt_info, &dir.join("sdvt")).unwrap();
        let refused = load_checkpoint(&dir.join("sdvt"), Device::Cpu).unwrap_err().to_string();
        assert!(refused.contains("holds a `sdvt` agent"), "{refused}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn log_density_and_kl_match_hand_computations() {
        let opts = (Kind::Double, Device::Cpu);
        let new = Gaussian {
            mean: Tensor::from_slice(&[0.5f64, -1.0]).reshape([1, 2]),
            log_std: Tensor::from_slice(&[0.0f64, (2.0f64).ln()]),
        };
        let old = Gaussian { mean: Tensor::zeros([1, 2], opts), log_std: Tensor::zeros([2], opts) };
        let a = Tensor::from_slice(&[1.0f64, 1.0]).reshape([1, 2]);
        // log N(1; 0.5, 1) + log N(1; -1, 2)
        let expected = (-0.125 - HALF_LOG_2PI) + (-0.5 - 2.0f64.ln() - HALF_LOG_2PI);
        assert!((f64::try_from(new.log_prob(&a).get(0)).unwrap() - expected).abs() < 1e-12);
        // KL(N(0,1) || N(0.5,1)) + KL(N(0,1) || N(-1,4)) = 0.125 + (ln 2 + (1 + 1) / 8 - 0.5)
        let kl = 0.125 + (2.0f64.ln() + 0.25 - 0.5);
        assert!((f64::try_from(new.kl_from(&old).get(0)).unwrap() - kl).abs() < 1e-12);
        assert!(f64::try_from(old.kl_from(&old).get(0)).unwrap().abs() < 1e-15);
    }

    #[test]
    fn the_linear_baseline_reproduces_returns_that_are_linear_in_its_features() {
        let opts = (Kind::Double, Device::Cpu);
        tch::manual_seed(3);
        let obs = Tensor::rand([3, 20, 2], opts);
        let t = (Tensor::arange(20, opts) / 100.0).reshape([1, 20]);
        let returns = obs.select(2, 0) * 2.0 - obs.select(2, 1).square() + &t * 3.0 + 1.5;
        let fitted = linear_baseline(&obs, &returns);
        assert!(f64::try_from((fitted - returns).abs().max()).unwrap() < 1e-4);
    }

    #[test]
    fn advantages_with_lambda_one_are_returns_minus_the_baseline() {
        let mut config = Config { policy_tau: 1.0, ..small_config() };
        config.maml.maml_center_adv = false;
        let ep = episodes(4, 3, 8, Dims { obs_dim: 2, action_dim: 1 });
        let returns = discounted(&ep.rewards, config.policy_gamma);
        let expected = &returns - linear_baseline(&ep.obs, &returns);
        let gap = f64::try_from((advantages(&ep, &config) - expected).abs().max()).unwrap();
        assert!(gap < 1e-9, "{gap}");
    }
}
