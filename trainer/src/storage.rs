//! What one iteration collects: the policy's rollout storage and GAE with the reference's
//! "proper time limits" masks (docs/method.md, "Rollout storage and GAE").

use sdvt_core::protocol::StepOutcome;
use tch::Tensor;

/// Returns of one iteration by GAE, time-major over `slots` columns:
/// delta_t = r_t + gamma V_{t+1} m_{t+1} - V_t; G = delta_t + gamma lambda m_{t+1} G;
/// G = G * bm_{t+1}; return_t = G + V_t. `m` = 1 - meta-episode end, `bm` = 0 at every rollout
/// end, so the advantage chain is cut there and a rollout's last step returns its own value.
/// Shapes: rewards [T * slots], values, masks, bad_masks [(T + 1) * slots].
pub fn gae_returns(
    rewards: &[f32],
    values: &[f32],
    masks: &[f32],
    bad_masks: &[f32],
    slots: usize,
    gamma: f64,
    lambda: f64,
) -> Vec<f32> {
    let steps = rewards.len() / slots;
    let mut returns = vec![0.0f32; rewards.len()];
    for slot in 0..slots {
        let mut gae = 0.0f64;
        for t in (0..steps).rev() {
            let (now, next) = (t * slots + slot, (t + 1) * slots + slot);
            let (m, bm) = (masks[next] as f64, bad_masks[next] as f64);
            let delta = rewards[now] as f64 + gamma * values[next] as f64 * m - values[now] as f64;
            gae = (delta + gamma * lambda * m * gae) * bm;
            returns[now] = (gae + values[now] as f64) as f32;
        }
    }
    returns
}

/// The policy storage of one iteration, time-major [T, P, .], filled step by step.
#[derive(Debug, Default)]
pub struct RolloutStorage {
    pub slots: usize,
    /// The states the policy acted on (rollout-end flag 0), [T, P, S].
    pub states: Vec<f32>,
    /// Beliefs [mu, logvar] at acting time, [T, P, 2L].
    pub latents: Vec<f32>,
    /// omega at acting time, [T, P, K].
    pub omegas: Vec<f32>,
    /// Raw (unclipped) actions, [T, P, A].
    pub actions: Vec<f32>,
    /// V(s_t, b_t), [T + 1, P] (the last row is the masked bootstrap).
    pub values: Vec<f32>,
    /// Rewards the policy trains on (imaginary in virtual iterations), raw and normalised, [T, P].
    pub rewards_raw: Vec<f32>,
    pub rewards_normalised: Vec<f32>,
    /// m_{t} and bm_{t} for t = 0..T (row 0 is unused and 1), [T + 1, P].
    pub masks: Vec<f32>,
    pub bad_masks: Vec<f32>,
}

impl RolloutStorage {
    pub fn new(slots: usize) -> Self {
        Self { slots, masks: vec![1.0; slots], bad_masks: vec![1.0; slots], ..Default::default() }
    }

    pub fn steps(&self) -> usize {
        self.rewards_raw.len() / self.slots
    }

    /// The policy's inputs at acting time: states (flag 0), beliefs, omegas, raw actions, values.
    pub fn record_policy_inputs(&mut self, states: &[f32], outcomes: &[StepOutcome]) {
        self.states.extend_from_slice(states);
        for o in outcomes {
            self.latents.extend(o.belief.mu.iter().chain(&o.belief.logvar));
            self.omegas.extend_from_slice(&o.belief.omega);
            self.actions.extend(o.action.as_deref().unwrap_or_default());
            self.values.push(o.value.unwrap_or(0.0));
        }
    }

    /// One step's rewards, raw and as the policy sees them, with its masks m and bm.
    pub fn record_rewards(&mut self, raw: &[f32], normalised: &[f32], rollout_end: bool, last: bool) {
        self.rewards_raw.extend_from_slice(raw);
        self.rewards_normalised.extend_from_slice(normalised);
        self.masks.extend(std::iter::repeat_n(if last { 0.0 } else { 1.0 }, self.slots));
        self.bad_masks.extend(std::iter::repeat_n(if rollout_end { 0.0 } else { 1.0 }, self.slots));
    }

    /// After the last step: the bootstrap row of values (masked by m = 0 anyway).
    pub fn close(&mut self) {
        self.values.extend(std::iter::repeat_n(0.0, self.slots));
    }

    /// Rows of a flat buffer as a [N, width] tensor.
    pub fn tensor(values: &[f32], width: usize) -> Tensor {
        Tensor::from_slice(values).reshape([-1, width as i64])
    }
}

#[cfg(test)]
mod tests {
    use super::gae_returns;

    /// Two slots, T = 4, rollouts of H = 2 (rollout ends after steps 1 and 3; the meta-episode
    /// ends after step 3), computed by hand from the recursion.
    #[test]
    fn gae_is_cut_at_rollout_ends() {
        let (gamma, lambda) = (0.9, 0.5);
        let rewards = [1.0, 0.0, 2.0, 1.0, 3.0, 0.5, 4.0, 2.0];
        let values = [0.5, 1.0, 0.2, 0.4, 0.1, 0.3, 0.6, 0.7, 9.0, 9.0];
        let masks = [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.0, 0.0];
        let bad_masks = [1.0, 1.0, 1.0, 1.0, 0.0, 0.0, 1.0, 1.0, 0.0, 0.0];
        let got = gae_returns(&rewards, &values, &masks, &bad_masks, 2, gamma, lambda);
        // Slot 0: steps 3 and 1 end rollouts, so their G is cut to 0 and return = own value.
        let r3 = 0.6; // bm_4 = 0
        let d2 = 3.0 + gamma * 0.6 - 0.1;
        let r2 = d2 + 0.1; // G_2 = d2 (G_3 cut), return = G + V
        let r1 = 0.2; // bm_2 = 0
        let d0 = 1.0 + gamma * 0.2 - 0.5;
        let r0 = d0 + 0.5;
        // Slot 1.
        let s3 = 0.7;
        let d2b = 0.5 + gamma * 0.7 - 0.3;
        let s2 = d2b + 0.3;
        let s1 = 0.4;
        let d0b = 0.0 + gamma * 0.4 - 1.0;
        let s0 = d0b + 1.0;
        let expected = [r0, s0, r1, s1, r2, s2, r3, s3];
        for (g, e) in got.iter().zip(expected) {
            assert!((*g as f64 - e).abs() < 1e-6, "{got:?} vs {expected:?}");
        }
        // Without the rollout cuts the chain runs through: step 0 sees step 1's advantage.
        let uncut = gae_returns(&rewards, &values, &masks, &[1.0; 10], 2, gamma, lambda);
        let d1 = 2.0 + gamma * 0.1 - 0.2;
        let d3 = 4.0 + gamma * 9.0 * 0.0 - 0.6;
        let g2 = d2 + gamma * lambda * d3;
        let g1 = d1 + gamma * lambda * g2;
        let g0 = d0 + gamma * lambda * g1;
        assert!((uncut[0] as f64 - (g0 + 0.5)).abs() < 1e-5);
    }
}
