//! Every loss term against an independent computation on small fixed tensors.
mod common;
use common::{model, METAWORLD_DIMS};
use sdvt_core::device::Pass;
use sdvt_core::encoder::gumbel_softmax;
use sdvt_core::losses::*;
use sdvt_core::noise::NoiseStream;
use sdvt_core::policy::PolicyInput;
use sdvt_core::policy_pass::PolicyPass;
use sdvt_core::ParamGroup;
use tch::{Device, Kind, Tensor};

fn t(rows: &[&[f32]]) -> Tensor {
    let flat: Vec<f32> = rows.iter().flat_map(|r| r.iter().copied()).collect();
    Tensor::from_slice(&flat).reshape([rows.len() as i64, rows[0].len() as i64])
}

fn scalar(x: &Tensor) -> f64 {
    x.double_value(&[])
}

fn log_normal_by_hand(x: &[f64], mu: &[f64], var: &[f64]) -> f64 {
    x.iter()
        .zip(mu)
        .zip(var)
        .map(|((x, m), v)| -0.5 * ((2.0 * std::f64::consts::PI).ln() + v.ln() + (x - m).powi(2) / v))
        .sum()
}

#[test]
fn gaussian_kl_to_prior_is_the_single_sample_estimate() {
    let z = [[0.3, -1.2], [2.0, 0.1]];
    let mu = [[0.1, -1.0], [1.5, 0.0]];
    let var = [[0.5, 2.0], [0.2, 1.0]];
    let pmu = [[0.0, 0.5], [-0.3, 0.2]];
    let pvar = [[1.0, 0.7], [3.0, 0.4]];
    let mut expected = 0.0;
    for r in 0..2 {
        let v: Vec<f64> = var[r].iter().map(|v| v + 1e-8).collect();
        let pv: Vec<f64> = pvar[r].iter().map(|v| v + 1e-8).collect();
        expected += log_normal_by_hand(&z[r], &mu[r], &v) - log_normal_by_hand(&z[r], &pmu[r], &pv);
    }
    expected /= 2.0;
    let f = |a: [[f64; 2]; 2]| t(&[&[a[0][0] as f32, a[0][1] as f32], &[a[1][0] as f32, a[1][1] as f32]]);
    let got = scalar(&gaussian_kl_to_prior(&f(z), &f(mu), &f(var), &f(pmu), &f(pvar)));
    assert!((got - expected).abs() < 1e-5, "{got} vs {expected}");
}

#[test]
fn categorical_kl_is_zero_for_uniform_and_log_k_for_one_hot() {
    let k = 5usize;
    // Equal logits: q = uniform, KL = 0.
    assert!(scalar(&categorical_kl_to_uniform(&t(&[&[0.3; 5]]))).abs() < 1e-6);
    // A near one-hot approaches log K.
    let one_hot = scalar(&categorical_kl_to_uniform(&t(&[&[40.0, 0.0, 0.0, 0.0, 0.0]])));
    assert!(((k as f64).ln() - one_hot).abs() < 1e-5, "{one_hot}");
    // Arbitrary logits by hand.
    let logits = [1.0f64, -0.5, 2.0, 0.0, 0.3];
    let norm: f64 = logits.iter().map(|l| l.exp()).sum();
    let expected: f64 = logits.iter().map(|l| l.exp() / norm).map(|p| p * p.ln()).sum::<f64>() + (k as f64).ln();
    let row: Vec<f32> = logits.iter().map(|&l| l as f32).collect();
    let got = scalar(&categorical_kl_to_uniform(&t(&[&row])));
    assert!((got - expected).abs() < 1e-6, "{got} vs {expected}");
    assert!(got >= 0.0);
}

#[test]
fn occupancy_weights_and_loss() {
    let w = Vec::<f32>::try_from(occupancy_weights(5, Device::Cpu)).unwrap();
    let log5 = 5f64.ln();
    for (i, wk) in w.iter().enumerate() {
        let expected = log5 * ((i as f64 + 1.0) - 5.0).exp();
        assert!((*wk as f64 - expected).abs() < 1e-6);
    }
    assert!((w[4] as f64 - log5).abs() < 1e-6);
    let y = t(&[&[0.1, 0.2, 0.3, 0.2, 0.2], &[0.0, 0.0, 0.0, 0.0, 1.0]]);
    let expected = (0.1 * w[0] + 0.2 * w[1] + 0.3 * w[2] + 0.2 * w[3] + 0.2 * w[4] + w[4]) as f64 / 2.0;
    assert!((scalar(&occupancy_loss(&y)) - expected).abs() < 1e-6);
}

#[test]
fn dispersion_target_is_detached() {
    let dispersed = t(&[&[0.5, -1.0, 2.0]]).set_requires_grad(true);
    let hidden = t(&[&[0.0, 1.0, 1.5]]).set_requires_grad(true);
    let loss = dispersion_loss(&dispersed, &hidden);
    let expected = (0.25 + 4.0 + 0.25) / 3.0;
    assert!((scalar(&loss) - expected).abs() < 1e-6);
    loss.backward();
    assert!(dispersed.grad().defined());
    let hidden_grad = hidden.grad();
    assert!(!hidden_grad.defined() || scalar(&hidden_grad.abs().sum(Kind::Float)) == 0.0);
}

#[test]
fn reconstruction_losses_are_means() {
    let pred = t(&[&[1.0, 2.0], &[0.0, 0.0]]);
    let target = t(&[&[0.0, 0.0], &[1.0, 3.0]]);
    assert!((scalar(&reward_reconstruction_loss(&pred, &target)) - 15.0 / 4.0).abs() < 1e-6);
    // Per row: mean over dims (2.5 and 5.0), then mean over rows.
    assert!((scalar(&state_reconstruction_loss(&pred, &target)) - 3.75).abs() < 1e-6);
}

#[test]
fn gaussian_kl_by_hand() {
    let (mu, logvar) = ([0.5f64, -0.2], [-0.3f64, 0.2]);
    let (pmu, plogvar) = ([0.1f64, 0.4], [0.5f64, -1.0]);
    let expected: f64 = (0..2)
        .map(|i| {
            0.5 * (plogvar[i] - logvar[i] - 1.0
                + (logvar[i] - plogvar[i]).exp()
                + (pmu[i] - mu[i]).powi(2) / plogvar[i].exp())
        })
        .sum();
    let f = |a: [f64; 2]| t(&[&[a[0] as f32, a[1] as f32]]);
    let got = gaussian_kl(&f(mu), &f(logvar), &f(pmu), &f(plogvar)).double_value(&[0]);
    assert!((got - expected).abs() < 1e-5, "{got} vs {expected}");
    // Against itself, 0; against N(0, I) from N(0, I), 0.
    assert!(gaussian_kl(&f(mu), &f(logvar), &f(mu), &f(logvar)).double_value(&[0]).abs() < 1e-6);
}

/// The VAE loss evaluates the heads only at the subsampled indices; it must equal the
/// reference's order (heads at every index, then subsample), term by term.
#[test]
fn subsampled_heads_equal_the_full_computation() {
    let small = ["vae_subsample_elbos=6", "vae_subsample_decodes=4", "tbptt_stepsize=4", "dropout_rate=0.0"];
    for preset in ["sdvt", "varibad"] {
        let m = model(preset, "cpu", &small);
        let batch = tiny_batch(9, 3);
        let noise = VaeNoise::draw(&m.config, 9, 3, Device::Cpu, &mut NoiseStream::new(8));
        let terms = vae_loss(&m, &batch, &noise);
        // Full computation: every index, then gather.
        let post = m.encoder.encode_sequence(
            &batch.actions,
            &batch.next_states,
            &batch.rewards,
            &noise.gumbel,
            &noise.latent,
            Some(4),
        );
        let at = |x: &Tensor| {
            let d = x.size()[2];
            x.gather(0, &noise.elbo_index.unsqueeze(-1).expand([6, 3, d], false), false)
        };
        if preset == "sdvt" {
            let rd = m.reward_decoder.as_ref().unwrap();
            let (pm, pv) = rd.prior(&at(&post.y)).unwrap();
            let g = gaussian_kl_to_prior(&at(&post.z), &at(&post.mu), &at(&post.var), &pm, &pv);
            assert!((scalar(&g) - scalar(terms.gaussian_kl.as_ref().unwrap())).abs() < 1e-4);
            let c = categorical_kl_to_uniform(&at(&post.logits));
            assert!((scalar(&c) - scalar(terms.categorical_kl.as_ref().unwrap())).abs() < 1e-5);
        } else {
            // KL(q_t || q_{t-1}) at every t, with q_{-1} = N(0, I), then gathered.
            let zeros = post.mu.narrow(0, 0, 1).zeros_like();
            let prev_mu = Tensor::cat(&[&zeros, &post.mu.narrow(0, 0, 9)], 0);
            let prev_lv = Tensor::cat(&[&zeros, &post.logvar.narrow(0, 0, 9)], 0);
            let kl = gaussian_kl(&post.mu, &post.logvar, &prev_mu, &prev_lv).unsqueeze(-1);
            let expected = at(&kl).squeeze_dim(-1).mean_dim(0, false, Kind::Float).sum(Kind::Float);
            assert!((scalar(&expected) - scalar(terms.kl_previous.as_ref().unwrap())).abs() < 1e-4);
        }
    }
}

#[test]
fn gumbel_softmax_rows_sum_to_one_and_argmax_follows_softmax() {
    let logits_row = [1.5f32, 0.0, -1.0, 0.5];
    let n = 40_000usize;
    let mut stream = NoiseStream::new(11);
    let gumbel: Vec<f32> = (0..n * 4).map(|_| stream.gumbel()).collect();
    let gumbel = Tensor::from_slice(&gumbel).reshape([n as i64, 4]);
    let logits = Tensor::from_slice(&logits_row).reshape([1, 4]).expand([n as i64, 4], false);
    let y = gumbel_softmax(&logits, &gumbel, 1.0);
    let sums = y.sum_dim_intlist(-1, false, Kind::Float);
    assert!(scalar(&(sums - 1.0).abs().max()) < 1e-5);
    let argmax = Vec::<i64>::try_from(y.argmax(-1, false)).unwrap();
    let probs = Vec::<f32>::try_from(Tensor::from_slice(&logits_row).softmax(-1, Kind::Float)).unwrap();
    for (k, p) in probs.iter().enumerate() {
        let freq = argmax.iter().filter(|&&a| a == k as i64).count() as f64 / n as f64;
        // Three standard errors of a binomial proportion.
        let tol = 3.0 * (*p as f64 * (1.0 - *p as f64) / n as f64).sqrt();
        assert!((freq - *p as f64).abs() < tol, "class {k}: frequency {freq}, softmax {p}");
    }
}

fn tiny_batch(steps: i64, batch: i64) -> VaeBatch {
    let s = METAWORLD_DIMS.state_dim() as i64;
    let a = METAWORLD_DIMS.action_dim as i64;
    // A seeded stream of our own, not libtorch's global generator: tests run in parallel
    // threads and would race on it. Seed 4 leaves no decoder ReLU input within float noise of
    // zero; at seeds 3 and 5 libtorch's own gradients move by 1e-3 when the actions move by
    // 1e-6, so no two float orderings can agree there to the tolerances below.
    let mut stream = NoiseStream::new(4);
    VaeBatch {
        prev_states: stream.normal_tensor(&[steps, batch, s]),
        actions: stream.normal_tensor(&[steps, batch, a]),
        next_states: stream.normal_tensor(&[steps, batch, s]),
        rewards: stream.normal_tensor(&[steps, batch, 1]).abs() * 10.0,
    }
}

#[test]
fn vae_loss_has_each_presets_terms_and_weights() {
    let small = ["vae_subsample_elbos=7", "vae_subsample_decodes=5", "tbptt_stepsize=4"];
    for preset in ["sdvt", "sdvt-lw", "sd", "sd-lw", "varibad", "ldm"] {
        let m = model(preset, "cpu", &small);
        let batch = tiny_batch(9, 3);
        let noise = VaeNoise::draw(&m.config, 9, 3, Device::Cpu, &mut NoiseStream::new(5));
        assert_eq!(noise.reward_masks.is_empty(), m.config.vae.dropout_rate == 0.0);
        let terms = vae_loss(&m, &batch, &noise);
        let c = &m.config;
        let mixture = c.vae.vae_mixture;
        assert_eq!(terms.gaussian_kl.is_some(), mixture, "{preset}");
        assert_eq!(terms.categorical_kl.is_some(), mixture, "{preset}");
        assert_eq!(terms.occupancy.is_some(), c.vae.occ_loss_coeff != 0.0, "{preset}");
        assert_eq!(terms.dispersion.is_some(), c.vae.vae_extrapolate, "{preset}");
        assert_eq!(terms.kl_previous.is_some(), !mixture, "{preset}");
        let opt = |x: &Option<Tensor>| x.as_ref().map_or(0.0, scalar);
        let expected = c.vae.rew_loss_coeff * scalar(&terms.reward)
            + c.vae.state_loss_coeff * scalar(&terms.state)
            + c.vae.gauss_loss_coeff * opt(&terms.gaussian_kl)
            + c.vae.cat_loss_coeff * opt(&terms.categorical_kl)
            + c.vae.occ_loss_coeff * opt(&terms.occupancy)
            + c.vae.ext_loss_coeff * opt(&terms.dispersion)
            + c.vae.kl_weight * opt(&terms.kl_previous);
        let total = scalar(&terms.total);
        assert!(total.is_finite());
        assert!((total - expected).abs() < 1e-3 * expected.abs().max(1.0), "{preset}: {total} vs {expected}");
        // The VAE loss trains the encoder and both decoders, never the policy.
        let mut terms = terms;
        terms.backward();
        for group in [ParamGroup::Encoder, ParamGroup::RewardDecoder, ParamGroup::StateDecoder] {
            let grad: f64 = m.variables(group).iter().map(|(_, v)| grad_norm(v)).sum();
            assert!(grad > 0.0, "{preset}: no VAE gradient in {group:?}");
        }
        let policy_grad: f64 = m.variables(ParamGroup::Policy).iter().map(|(_, v)| grad_norm(v)).sum();
        assert_eq!(policy_grad, 0.0, "{preset}");
    }
}

/// Zero every variable's accumulated gradient (where one exists).
fn zero_grads(variables: &[(String, Tensor)]) {
    for (_, v) in variables {
        let mut g = v.grad();
        if g.defined() {
            let _ = g.zero_();
        }
    }
}

/// Each variable's gradient (zeros where none was accumulated), copied.
fn grads_of(variables: &[(String, Tensor)]) -> Vec<(String, Tensor)> {
    variables
        .iter()
        .map(|(name, v)| {
            let g = v.grad();
            (name.clone(), if g.defined() { g.copy() } else { v.zeros_like() })
        })
        .collect()
}

/// Every parameter's gradient of one VAE loss with the given GRU pass (grads zeroed first).
fn vae_gradients(
    m: &sdvt_core::SdvtModel,
    batch: &VaeBatch,
    noise: &VaeNoise,
    pass: Pass,
) -> (f64, Vec<(String, Tensor)>) {
    let variables: Vec<(String, Tensor)> = [ParamGroup::Encoder, ParamGroup::RewardDecoder, ParamGroup::StateDecoder]
        .into_iter()
        .flat_map(|g| m.variables(g))
        .collect();
    zero_grads(&variables);
    let mut terms = vae_loss_with(m, batch, noise, pass);
    terms.backward();
    let grads = grads_of(&variables);
    (scalar(&terms.total), grads)
}

#[test]
fn dense_gru_pass_equals_libtorchs_gru_in_loss_and_every_gradient() {
    // Truncation inside the sequence (T = 23, chunks of 5) and shapes of both profiles.
    let small = ["vae_subsample_elbos=7", "vae_subsample_decodes=5", "tbptt_stepsize=5"];
    for (preset, profile) in [
        ("sdvt-lw", "cpu"),
        ("varibad", "cpu"),
        ("sdvt", "cpu"),
        ("ldm", "cpu"),
        ("sdvt-lw", "paper"),
        ("varibad", "paper"),
    ] {
        let m = model(preset, profile, &small);
        let batch = tiny_batch(23, 4);
        let noise = VaeNoise::draw(&m.config, 23, 4, Device::Cpu, &mut NoiseStream::new(11));
        let (libtorch_loss, libtorch) = vae_gradients(&m, &batch, &noise, Pass::Libtorch);
        let (dense_loss, dense) = vae_gradients(&m, &batch, &noise, Pass::Dense);
        assert!(
            (dense_loss - libtorch_loss).abs() <= 1e-5 * libtorch_loss.abs().max(1.0),
            "{preset}/{profile}: loss {dense_loss} vs {libtorch_loss}"
        );
        for ((name, a), (_, b)) in dense.iter().zip(&libtorch) {
            let scale = scalar(&b.norm()).max(1e-12);
            let error = scalar(&(a - b).norm()) / scale;
            assert!(error <= 1e-5, "{preset}/{profile}: gradient of {name} differs by {error:e} (relative)");
            assert!(scalar(&b.norm()) > 0.0 || name.contains("bias"), "{preset}/{profile}: no gradient in {name}");
        }
    }
}

fn grad_norm(v: &Tensor) -> f64 {
    let g = v.grad();
    if g.defined() {
        scalar(&g.abs().sum(Kind::Float))
    } else {
        0.0
    }
}

/// The policy's inputs for a tiny batch: states, and the belief [mu, logvar] and omega that
/// the encoder (libtorch's graph) computes from it.
fn policy_inputs(m: &sdvt_core::SdvtModel, steps: i64, batch: i64) -> (Tensor, Tensor, Tensor) {
    let data = tiny_batch(steps, batch);
    let noise = VaeNoise::draw(&m.config, steps, batch, Device::Cpu, &mut NoiseStream::new(6));
    let post =
        m.encoder.encode_sequence(&data.actions, &data.next_states, &data.rewards, &noise.gumbel, &noise.latent, None);
    let flat = |x: Tensor| x.flatten(0, 1);
    let states = Tensor::cat(&[data.prev_states.narrow(0, 0, 1), data.next_states], 0);
    (flat(states), flat(Tensor::cat(&[&post.mu, &post.logvar], -1)), flat(post.omega))
}

/// A PPO-shaped loss on both outputs of the policy (log-probs weighted by fixed advantages, a
/// value loss, the entropy bonus) through `policy_pass`, and every gradient it leaves in the
/// policy's and the encoder's parameters (grads zeroed first).
fn policy_gradients(
    m: &sdvt_core::SdvtModel,
    policy_pass: &mut PolicyPass,
    (steps, batch): (i64, i64),
) -> (f64, Vec<(String, Tensor)>) {
    let variables: Vec<(String, Tensor)> =
        [ParamGroup::Policy, ParamGroup::Encoder].into_iter().flat_map(|g| m.variables(g)).collect();
    zero_grads(&variables);
    let (states, latent, omega) = policy_inputs(m, steps, batch);
    let (mean, value) = policy_pass.forward(&m.policy, &PolicyInput { state: &states, latent: &latent, omega: &omega });
    let rows = mean.size()[0];
    // The critic bias's gradient is a mean of value errors of both signs; at some seeds (6) it
    // cancels to where float ordering alone moves it by 5e-5 relative. Seed 5 does not.
    let mut stream = NoiseStream::new(5);
    let actions = stream.normal_tensor(&mean.size());
    let advantages = stream.normal_tensor(&[rows, 1]);
    let returns = stream.normal_tensor(&[rows, 1]) * 3.0;
    let loss = -(m.policy.log_prob(&mean, &actions) * advantages).mean(Kind::Float)
        + value.smooth_l1_loss(&returns, tch::Reduction::Mean, 1.0) * 0.25
        - m.policy.entropy() * 0.01;
    loss.backward();
    policy_pass.backward(&m.policy);
    let grads = grads_of(&variables);
    (scalar(&loss), grads)
}

#[test]
fn dense_policy_pass_equals_libtorchs_in_loss_and_every_gradient() {
    // With omega (SDVT-LW) and without (VariBAD), through the encoder (RL2), both profiles; one
    // dense pass reused for the old log-probs' action means and two minibatch sizes, as PPO
    // reuses it.
    for (preset, profile) in
        [("sdvt-lw", "cpu"), ("varibad", "cpu"), ("rl2", "cpu"), ("sdvt-lw", "paper"), ("rl2", "paper")]
    {
        let mut m = model(preset, profile, &[]);
        let (states, latent, omega) = policy_inputs(&m, 30, 5);
        m.policy.update_normalisers(&PolicyInput { state: &states, latent: &latent, omega: &omega });
        let mut dense_pass = PolicyPass::new(Pass::Dense);
        let input = PolicyInput { state: &states, latent: &latent, omega: &omega };
        let (dense_mean, libtorch_mean) =
            (dense_pass.action_mean(&m.policy, &input), PolicyPass::Libtorch.action_mean(&m.policy, &input));
        let error = scalar(&(&dense_mean - &libtorch_mean).norm()) / scalar(&libtorch_mean.norm());
        assert!(error <= 1e-6, "{preset}/{profile}: action means differ by {error:e} (relative)");
        for shape in [(30, 5), (9, 3)] {
            let (libtorch_loss, libtorch) = policy_gradients(&m, &mut PolicyPass::new(Pass::Libtorch), shape);
            let (dense_loss, dense) = policy_gradients(&m, &mut dense_pass, shape);
            let tag = format!("{preset}/{profile} {shape:?}");
            assert!((dense_loss - libtorch_loss).abs() <= 1e-5 * libtorch_loss.abs().max(1.0), "{tag}: loss");
            for ((name, a), (_, b)) in dense.iter().zip(&libtorch) {
                let scale = scalar(&b.norm());
                let error = scalar(&(a - b).norm()) / scale.max(1e-12);
                assert!(error <= 1e-5, "{tag}: gradient of {name} differs by {error:e} (relative)");
                let reached = name.starts_with("policy") || preset == "rl2";
                assert_eq!(scale > 0.0, reached, "{tag}: gradient of {name} is {scale}");
            }
        }
    }
}

#[test]
fn policy_loss_never_reaches_the_encoder_except_for_rl2() {
    for pass in [Pass::Libtorch, Pass::Dense] {
        for preset in ["sdvt", "sdvt-lw", "sd", "sd-lw", "varibad", "ldm", "rl2"] {
            let m = model(preset, "cpu", &[]);
            let (_, grads) = policy_gradients(&m, &mut PolicyPass::new(pass), (6, 2));
            let norm = |prefix: &str| -> f64 {
                grads
                    .iter()
                    .filter(|(n, _)| n.starts_with(prefix))
                    .map(|(_, g)| scalar(&g.abs().sum(Kind::Float)))
                    .sum()
            };
            assert!(norm("policy") > 0.0, "{preset} {pass:?}");
            if preset == "rl2" {
                assert!(norm("encoder") > 0.0, "{pass:?}: RL2 trains its encoder with the policy loss");
            } else {
                assert_eq!(norm("encoder"), 0.0, "{preset} {pass:?}: the policy loss reached the encoder");
            }
        }
    }
}
