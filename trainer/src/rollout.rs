//! P meta-episodes in lockstep through the core's step protocol, as a stepper the caller drives
//! (docs/method.md, "One iteration"): H steps per rollout, n_roll rollouts, the environment
//! reset between rollouts with the hidden state kept, one batched forward per environment step.
//! Training's step 3 and evaluation are both loops over [`MetaEpisodes::env_step`] and
//! [`MetaEpisodes::encode`]; what the rewards the encoder consumes are is the caller's choice.

use crate::env::EnvPool;
use sdvt_core::protocol::{step, AgentState, StepModel, StepOutcome, StepRequest};

/// One environment step of every slot (flat, slot-major rows).
pub struct Transition {
    /// Step index within the meta-episode, 0..T.
    pub t: usize,
    /// s_t with flag 0 (what the policy acted on), [P * S].
    pub prev_states: Vec<f32>,
    /// Raw actions a_t, [P * A].
    pub actions: Vec<f32>,
    /// s_{t+1} with the rollout-end flag, [P * S].
    pub next_states: Vec<f32>,
    /// The environment's raw rewards r_{t+1} and per-step success, [P].
    pub env_rewards: Vec<f32>,
    pub success: Vec<bool>,
    pub rollout_end: bool,
    pub last: bool,
}

impl Transition {
    /// Appends slot `slot`'s VAE row (s_t, a_t, s_{t+1}, r_{t+1}) with the real reward.
    pub fn push_vae_row(&self, slot: usize, row: &mut Vec<f32>) {
        let slots = self.env_rewards.len();
        let (s, a) = (self.prev_states.len() / slots, self.actions.len() / slots);
        row.extend_from_slice(&self.prev_states[slot * s..(slot + 1) * s]);
        row.extend_from_slice(&self.actions[slot * a..(slot + 1) * a]);
        row.extend_from_slice(&self.next_states[slot * s..(slot + 1) * s]);
        row.push(self.env_rewards[slot]);
    }
}

fn with_flag(obs: &[f32], obs_dim: usize, flag: f32) -> Vec<f32> {
    obs.chunks(obs_dim).flat_map(|o| o.iter().copied().chain(std::iter::once(flag))).collect()
}

fn flat_actions(outcomes: &[StepOutcome], clipped: bool) -> Vec<f32> {
    outcomes
        .iter()
        .flat_map(|o| if clipped { o.action_clipped.clone() } else { o.action.clone() }.unwrap_or_default())
        .collect()
}

/// One meta-episode in every slot of a pool, stepped by the caller: `env_step` sends the
/// latest actions to the environments, `encode` hands the step to the agents (and resets the
/// environments at a rollout's end), until `done`.
pub struct MetaEpisodes<'a> {
    /// Computes the protocol's steps: the model itself, or a copy of its acting networks.
    acting: &'a dyn StepModel,
    envs: &'a mut dyn EnvPool,
    agents: &'a mut [AgentState],
    horizon: usize,
    total: usize,
    with_value: bool,
    obs_dim: usize,
    /// Environment steps taken so far.
    t: usize,
    /// Whether the environments moved past the agents (an `env_step` awaits its `encode`).
    pending: bool,
    /// The states the latest actions were taken on (flag 0), [P * S].
    acted: Vec<f32>,
    outcomes: Vec<StepOutcome>,
    next_obs: Vec<f32>,
    reset_obs: Vec<f32>,
}

impl<'a> MetaEpisodes<'a> {
    /// Resets every slot's environment (their tasks must be set) and takes the protocol's first
    /// step: the prior belief and the first action. `agents` are fresh, one per slot.
    pub fn start(
        acting: &'a dyn StepModel,
        envs: &'a mut dyn EnvPool,
        agents: &'a mut [AgentState],
        horizon: usize,
        rollouts: usize,
        with_value: bool,
    ) -> anyhow::Result<Self> {
        let slots = envs.num_slots();
        anyhow::ensure!(agents.len() == slots, "one agent per environment slot");
        let obs_dim = envs.benchmark().obs_dim;
        let mut obs = vec![0.0f32; slots * obs_dim];
        envs.reset_all(&mut obs)?;
        let mut episodes = Self {
            acting,
            envs,
            agents,
            horizon,
            total: horizon * rollouts,
            with_value,
            obs_dim,
            t: 0,
            pending: false,
            acted: with_flag(&obs, obs_dim, 0.0),
            outcomes: Vec::new(),
            next_obs: vec![0.0f32; slots * obs_dim],
            reset_obs: vec![0.0f32; slots * obs_dim],
        };
        let requests: Vec<StepRequest> = obs.chunks(obs_dim).map(|o| StepRequest::First { obs: o }).collect();
        episodes.outcomes = episodes.protocol(&requests)?;
        Ok(episodes)
    }

    fn protocol(&mut self, requests: &[StepRequest]) -> anyhow::Result<Vec<StepOutcome>> {
        let mut refs: Vec<&mut AgentState> = self.agents.iter_mut().collect();
        step(self.acting, &mut refs, requests, self.with_value).map_err(|(i, e)| anyhow::anyhow!("slot {i}: {e}"))
    }

    /// Whether the step under way (t) ends a rollout, and whether it ends the meta-episode.
    fn step_ends(&self) -> (bool, bool) {
        ((self.t + 1).is_multiple_of(self.horizon), self.t + 1 == self.total)
    }

    /// Whether all H x n_roll steps were taken and encoded.
    pub fn done(&self) -> bool {
        self.t == self.total && !self.pending
    }

    /// The latest protocol step's outcomes: beliefs, and the next actions unless the
    /// meta-episode is over.
    pub fn outcomes(&self) -> &[StepOutcome] {
        &self.outcomes
    }

    /// The states the latest actions were taken on (flag 0), [P * S].
    pub fn acted_states(&self) -> &[f32] {
        &self.acted
    }

    pub fn agents(&self) -> &[AgentState] {
        self.agents
    }

    /// Sends the latest actions (clipped) to the environments and returns what happened.
    pub fn env_step(&mut self) -> anyhow::Result<Transition> {
        assert!(!self.pending && self.t < self.total, "env_step follows encode, within the meta-episode");
        let slots = self.agents.len();
        let (mut rewards, mut success) = (vec![0.0f32; slots], vec![false; slots]);
        self.envs.step(&flat_actions(&self.outcomes, true), &mut self.next_obs, &mut rewards, &mut success)?;
        let (rollout_end, last) = self.step_ends();
        self.pending = true;
        Ok(Transition {
            t: self.t,
            prev_states: self.acted.clone(),
            actions: flat_actions(&self.outcomes, false),
            next_states: with_flag(&self.next_obs, self.obs_dim, if rollout_end { 1.0 } else { 0.0 }),
            env_rewards: rewards,
            success,
            rollout_end,
            last,
        })
    }

    /// Hands the last environment step to the agents with `rewards` (the environment's, or
    /// imagined ones) as r_{t+1}; at a rollout's end the environments are reset first and the
    /// agents act on the new first observation.
    pub fn encode(&mut self, rewards: &[f32]) -> anyhow::Result<()> {
        assert!(self.pending, "encode follows env_step");
        let (slots, d) = (self.agents.len(), self.obs_dim);
        anyhow::ensure!(rewards.len() == slots, "one reward per slot");
        let (rollout_end, last) = self.step_ends();
        if rollout_end && !last {
            self.envs.reset_all(&mut self.reset_obs)?;
        }
        let (next_obs, reset_obs) = (std::mem::take(&mut self.next_obs), std::mem::take(&mut self.reset_obs));
        let requests: Vec<StepRequest> = (0..slots)
            .map(|i| {
                let (s, r) = (&next_obs[i * d..(i + 1) * d], rewards[i]);
                match (last, rollout_end) {
                    (true, _) => StepRequest::Final { reward: r, terminal_obs: s },
                    (false, true) => {
                        StepRequest::RolloutEnd { obs: &reset_obs[i * d..(i + 1) * d], reward: r, terminal_obs: s }
                    }
                    (false, false) => StepRequest::Ordinary { obs: s, reward: r },
                }
            })
            .collect();
        let outcomes = self.protocol(&requests);
        self.acted = with_flag(if rollout_end { &reset_obs } else { &next_obs }, d, 0.0);
        (self.next_obs, self.reset_obs) = (next_obs, reset_obs);
        self.outcomes = outcomes?;
        self.t += 1;
        self.pending = false;
        Ok(())
    }
}

/// Each slot's return and success per finished rollout of a meta-episode.
pub struct RolloutTally {
    /// Per slot, the raw return of each finished rollout.
    pub returns: Vec<Vec<f64>>,
    /// Per slot, whether each finished rollout succeeded at some step.
    pub success: Vec<Vec<bool>>,
    current_return: Vec<f64>,
    current_success: Vec<bool>,
}

impl RolloutTally {
    pub fn new(slots: usize) -> Self {
        Self {
            returns: vec![Vec::new(); slots],
            success: vec![Vec::new(); slots],
            current_return: vec![0.0; slots],
            current_success: vec![false; slots],
        }
    }

    pub fn observe(&mut self, tr: &Transition) {
        for (i, (&r, &s)) in tr.env_rewards.iter().zip(&tr.success).enumerate() {
            self.current_return[i] += r as f64;
            self.current_success[i] |= s;
            if tr.rollout_end {
                self.returns[i].push(std::mem::take(&mut self.current_return[i]));
                self.success[i].push(std::mem::take(&mut self.current_success[i]));
            }
        }
    }

    /// The mean return of a rollout over every slot and finished rollout.
    pub fn mean_return(&self) -> f64 {
        let rollouts = self.returns.first().map_or(0, Vec::len);
        // Rollout by rollout, as the training log has always summed them.
        let all: Vec<f64> = (0..rollouts).flat_map(|r| self.returns.iter().map(move |slot| slot[r])).collect();
        if all.is_empty() {
            0.0
        } else {
            all.iter().sum::<f64>() / all.len() as f64
        }
    }

    /// The fraction of slots whose last finished rollout succeeded.
    pub fn final_success(&self) -> f64 {
        let finals: Vec<bool> = self.success.iter().filter_map(|s| s.last().copied()).collect();
        if finals.is_empty() {
            0.0
        } else {
            finals.iter().filter(|&&s| s).count() as f64 / finals.len() as f64
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn transition(t: usize, rewards: [f32; 2], success: [bool; 2], horizon: usize, total: usize) -> Transition {
        Transition {
            t,
            prev_states: vec![0.0; 4],
            actions: vec![0.0; 2],
            next_states: vec![0.0; 4],
            env_rewards: rewards.to_vec(),
            success: success.to_vec(),
            rollout_end: (t + 1).is_multiple_of(horizon),
            last: t + 1 == total,
        }
    }

    /// Two slots, two rollouts of two steps: returns and success per rollout, a success at any
    /// step counts for its rollout, and the summaries read the last rollout for final success.
    #[test]
    fn the_tally_splits_returns_and_success_by_rollout() {
        let mut tally = RolloutTally::new(2);
        let steps = [
            ([1.0, 0.5], [false, true]),
            ([2.0, 0.5], [false, false]),
            ([3.0, 1.0], [true, false]),
            ([0.0, 1.0], [false, false]),
        ];
        for (t, (rewards, success)) in steps.into_iter().enumerate() {
            tally.observe(&transition(t, rewards, success, 2, 4));
        }
        assert_eq!(tally.returns, vec![vec![3.0, 3.0], vec![1.0, 2.0]]);
        assert_eq!(tally.success, vec![vec![false, true], vec![true, false]]);
        assert_eq!(tally.mean_return(), 9.0 / 4.0);
        assert_eq!(tally.final_success(), 0.5);
        assert_eq!(RolloutTally::new(3).final_success(), 0.0, "no finished rollout yet");
    }

    #[test]
    fn a_vae_row_is_state_action_next_state_reward() {
        let tr = Transition {
            t: 0,
            prev_states: vec![1.0, 2.0, 3.0, 4.0],
            actions: vec![5.0, 6.0],
            next_states: vec![7.0, 8.0, 9.0, 10.0],
            env_rewards: vec![0.25, 0.75],
            success: vec![false, false],
            rollout_end: false,
            last: false,
        };
        let mut row = Vec::new();
        tr.push_vae_row(1, &mut row);
        assert_eq!(row, vec![3.0, 4.0, 6.0, 9.0, 10.0, 0.75]);
    }
}
