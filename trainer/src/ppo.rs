//! The PPO update (docs/method.md, "PPO update"): normalised advantages, the normaliser update,
//! old log-probs recomputed afterwards, epochs of shuffled minibatches with the clipped
//! surrogate, a clipped Huber value loss and an entropy bonus, gradient-norm clipping.
//!
//! RL2 trains its encoder with this loss: its minibatches are whole meta-episodes, whose
//! beliefs are recomputed through the encoder (truncated BPTT) inside the loss.

use crate::adam::Adam;
use sdvt_core::device::Pass;
use sdvt_core::noise::NoiseStream;
use sdvt_core::policy::PolicyInput;
use sdvt_core::policy_pass::PolicyPass;
use sdvt_core::sequence::{encode_sequence, GruTape};
use sdvt_core::{Config, SdvtModel};
use tch::{Kind, Reduction, Tensor};

/// One iteration's samples, flattened time-major (row = t * P + slot).
pub struct PpoBatch {
    pub states: Tensor,
    pub latents: Tensor,
    pub omegas: Tensor,
    pub actions: Tensor,
    pub values: Tensor,
    pub returns: Tensor,
    pub slots: usize,
    /// RL2 only: the encoder's input sequences [T, P, .] to recompute beliefs from.
    pub sequences: Option<EncoderSequences>,
}

pub struct EncoderSequences {
    pub actions: Tensor,
    pub next_states: Tensor,
    pub rewards: Tensor,
}

#[derive(Debug, Default, Clone, Copy)]
pub struct PpoStats {
    pub value_loss: f64,
    pub action_loss: f64,
    pub entropy: f64,
    pub clip_fraction: f64,
}

/// Advantages A = returns - values, normalised with the unbiased std.
fn normalised_advantages(batch: &PpoBatch) -> Tensor {
    let adv = &batch.returns - &batch.values;
    (&adv - adv.mean(Kind::Float)) / (adv.std(true) + 1e-5)
}

/// Latents for rows `rows`: stored ones, or (RL2) recomputed through the encoder for the
/// meta-episodes of `slots`, with the dense GRU pass's tape when `pass` is dense (its backward
/// follows the loss's).
fn latents_for(
    model: &SdvtModel,
    batch: &PpoBatch,
    rows: &Tensor,
    slots: &[i64],
    config: &Config,
    pass: Pass,
) -> (Tensor, Option<GruTape>) {
    match &batch.sequences {
        None => (batch.latents.index_select(0, rows), None),
        Some(seq) => {
            let slot_index = Tensor::from_slice(slots);
            let pick = |x: &Tensor| x.index_select(1, &slot_index);
            let (steps, b) = (seq.actions.size()[0], slots.len() as i64);
            let (k, l) = (model.encoder.num_subtasks as i64, model.encoder.latent_dim as i64);
            // RL2's belief (mu, logvar) does not depend on the noise; zeros keep it exact.
            let gumbel = Tensor::zeros([steps + 1, b, k], (Kind::Float, seq.actions.device()));
            let noise = Tensor::zeros([steps + 1, b, l], (Kind::Float, seq.actions.device()));
            let (post, tape) = encode_sequence(
                &model.encoder,
                &pick(&seq.actions),
                &pick(&seq.next_states),
                &pick(&seq.rewards),
                &gumbel,
                &noise,
                Some(config.vae.tbptt_stepsize),
                pass,
            );
            let latents = Tensor::cat(&[post.mu.narrow(0, 0, steps), post.logvar.narrow(0, 0, steps)], -1);
            (latents.reshape([steps * b, 2 * l]), tape)
        }
    }
}

/// Minibatches of row indices: random rows, or (RL2) random groups of whole meta-episodes.
fn minibatches(batch: &PpoBatch, count: usize, rng: &mut NoiseStream) -> Vec<(Tensor, Vec<i64>)> {
    let rows = batch.states.size()[0] as usize;
    let shuffle = |n: usize, rng: &mut NoiseStream| {
        let mut v: Vec<i64> = (0..n as i64).collect();
        for i in (1..n).rev() {
            v.swap(i, rng.below(i + 1));
        }
        v
    };
    if batch.sequences.is_some() {
        let order = shuffle(batch.slots, rng);
        let per = (batch.slots / count.min(batch.slots)).max(1);
        let steps = (rows / batch.slots) as i64;
        order
            .chunks_exact(per)
            .map(|group| {
                let mut group = group.to_vec();
                group.sort_unstable();
                let idx: Vec<i64> =
                    (0..steps).flat_map(|t| group.iter().map(move |&p| t * batch.slots as i64 + p)).collect();
                (Tensor::from_slice(&idx), group)
            })
            .collect()
    } else {
        let order = shuffle(rows, rng);
        let per = (rows / count.max(1)).max(1);
        order.chunks_exact(per).map(|c| (Tensor::from_slice(c), Vec::new())).collect()
    }
}

/// PPO's epochs over the batch. `pass` computes the policy and critic on each minibatch and
/// RL2's re-encoding of its meta-episodes (docs/design.md, "Training passes").
pub fn ppo_update(
    model: &mut SdvtModel,
    optimiser: &mut Adam,
    batch: &PpoBatch,
    rng: &mut NoiseStream,
    pass: Pass,
) -> PpoStats {
    let config = model.config.clone();
    let advantages = normalised_advantages(batch);
    let whole = PolicyInput { state: &batch.states, latent: &batch.latents, omega: &batch.omegas };
    model.policy.update_normalisers(&whole);
    let mut policy_pass = PolicyPass::new(pass);
    // Old log-probs with the current weights and the new normaliser statistics (ratio 1 at first).
    let old_log_probs =
        tch::no_grad(|| model.policy.log_prob(&policy_pass.action_mean(&model.policy, &whole), &batch.actions));
    let clip = config.ppo.ppo_clip_param;
    let mut stats = PpoStats::default();
    let mut updates = 0.0;
    for _epoch in 0..config.ppo.ppo_num_epochs {
        for (rows, slots) in minibatches(batch, config.ppo.ppo_num_minibatch, rng) {
            let pick = |x: &Tensor| x.index_select(0, &rows);
            let (latents, gru) = latents_for(model, batch, &rows, &slots, &config, pass);
            let (states, omegas) = (pick(&batch.states), pick(&batch.omegas));
            let input = PolicyInput { state: &states, latent: &latents, omega: &omegas };
            let (mean, value) = policy_pass.forward(&model.policy, &input);
            let log_prob = model.policy.log_prob(&mean, &pick(&batch.actions));
            let ratio = (log_prob - pick(&old_log_probs)).exp();
            let adv = pick(&advantages);
            let surrogate = (&ratio * &adv).min_other(&(ratio.clamp(1.0 - clip, 1.0 + clip) * &adv));
            let action_loss = -surrogate.mean(Kind::Float);
            let (old_value, target) = (pick(&batch.values), pick(&batch.returns));
            let clipped_value = &old_value + (&value - &old_value).clamp(-clip, clip);
            let huber = |v: &Tensor| v.smooth_l1_loss(&target, Reduction::None, 1.0);
            let value_loss = huber(&value).max_other(&huber(&clipped_value)).mean(Kind::Float) * 0.5;
            let entropy = model.policy.entropy();
            let loss = &value_loss * config.ppo.policy_value_loss_coef + &action_loss
                - &entropy * config.ppo.policy_entropy_coef;
            optimiser.zero_grad();
            loss.backward();
            policy_pass.backward(&model.policy);
            if let Some(tape) = gru {
                tape.backward();
            }
            optimiser.clip_grad_norm("", config.ppo.policy_max_grad_norm);
            optimiser.step();
            stats.value_loss += value_loss.double_value(&[]);
            stats.action_loss += action_loss.double_value(&[]);
            stats.entropy += entropy.double_value(&[]);
            stats.clip_fraction += tch::no_grad(|| {
                ((ratio - 1.0).abs().gt(clip)).to_kind(Kind::Float).mean(Kind::Float).double_value(&[])
            });
            updates += 1.0;
        }
    }
    if updates > 0.0 {
        for v in [&mut stats.value_loss, &mut stats.action_loss, &mut stats.entropy, &mut stats.clip_fraction] {
            *v /= updates;
        }
    }
    stats
}
