//! Running P meta-episodes in lockstep through the core's step protocol: H steps per rollout,
//! n_roll rollouts, the environment reset between rollouts with the hidden state kept, one
//! batched forward per environment step. Training and evaluation observe the same loop.

use crate::env::EnvPool;
use sdvt_core::protocol::{step, AgentState, StepModel, StepOutcome, StepRequest};
use sdvt_core::SdvtModel;

/// What an observer sees of one environment step of every slot (flat, slot-major rows).
pub struct Transition<'a> {
    /// Step index within the meta-episode, 0..T.
    pub t: usize,
    /// s_t with flag 0 (what the policy acted on), [P * S].
    pub prev_states: &'a [f32],
    /// Raw actions a_t, [P * A].
    pub actions: &'a [f32],
    /// s_{t+1} with the rollout-end flag, [P * S].
    pub next_states: &'a [f32],
    /// The environment's raw rewards r_{t+1} and per-step success, [P].
    pub env_rewards: &'a [f32],
    pub success: &'a [bool],
    pub rollout_end: bool,
    pub last: bool,
}

pub trait Observer {
    /// The first belief and action of every slot (t = 0).
    fn start(&mut self, _model: &SdvtModel, _agents: &[AgentState], _states: &[f32], _outcomes: &[StepOutcome]) {}
    /// After the environment step, before encoding: may replace the rewards the encoder
    /// consumes (virtual training), which start as the environment's.
    fn transition(&mut self, _model: &SdvtModel, _transition: &Transition, _encoded_rewards: &mut [f32]) {}
    /// After the protocol step: the new beliefs, and the next actions unless `transition.last`.
    /// `acted_states` holds the states the new actions were taken on (flag 0).
    fn stepped(
        &mut self,
        _model: &SdvtModel,
        _transition: &Transition,
        _agents: &[AgentState],
        _acted_states: &[f32],
        _outcomes: &[StepOutcome],
    ) {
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

/// Run one meta-episode in every slot (the slots' tasks must be set). `agents` are fresh.
/// `acting` computes the protocol's steps: `model` itself, or a copy of its acting networks
/// (the dense CPU copy in training); observers see `model`.
#[allow(clippy::too_many_arguments)]
pub fn run_meta_episodes(
    model: &SdvtModel,
    acting: &dyn StepModel,
    envs: &mut dyn EnvPool,
    agents: &mut [AgentState],
    horizon: usize,
    rollouts: usize,
    with_value: bool,
    observer: &mut dyn Observer,
) -> anyhow::Result<()> {
    let slots = envs.num_slots();
    anyhow::ensure!(agents.len() == slots, "one agent per environment slot");
    let obs_dim = envs.benchmark().obs_dim;
    let mut obs = vec![0.0f32; slots * obs_dim];
    envs.reset_all(&mut obs)?;
    let protocol = |agents: &mut [AgentState], requests: &[StepRequest]| {
        let mut refs: Vec<&mut AgentState> = agents.iter_mut().collect();
        step(acting, &mut refs, requests, with_value).map_err(|(i, e)| anyhow::anyhow!("slot {i}: {e}"))
    };
    let requests: Vec<StepRequest> = obs.chunks(obs_dim).map(|o| StepRequest::First { obs: o }).collect();
    let mut outcomes = protocol(agents, &requests)?;
    let mut acted = with_flag(&obs, obs_dim, 0.0);
    observer.start(model, agents, &acted, &outcomes);

    let total = horizon * rollouts;
    let (mut next_obs, mut rewards, mut success) =
        (vec![0.0f32; slots * obs_dim], vec![0.0f32; slots], vec![false; slots]);
    let mut reset_obs = vec![0.0f32; slots * obs_dim];
    for t in 0..total {
        let actions = flat_actions(&outcomes, false);
        envs.step(&flat_actions(&outcomes, true), &mut next_obs, &mut rewards, &mut success)?;
        let rollout_end = (t + 1) % horizon == 0;
        let last = t + 1 == total;
        let next_states = with_flag(&next_obs, obs_dim, if rollout_end { 1.0 } else { 0.0 });
        let transition = Transition {
            t,
            prev_states: &acted,
            actions: &actions,
            next_states: &next_states,
            env_rewards: &rewards,
            success: &success,
            rollout_end,
            last,
        };
        let mut encoded_rewards = rewards.clone();
        observer.transition(model, &transition, &mut encoded_rewards);
        if rollout_end && !last {
            envs.reset_all(&mut reset_obs)?;
        }
        let requests: Vec<StepRequest> = (0..slots)
            .map(|i| {
                let (s, r) = (&next_obs[i * obs_dim..(i + 1) * obs_dim], encoded_rewards[i]);
                match (last, rollout_end) {
                    (true, _) => StepRequest::Final { reward: r, terminal_obs: s },
                    (false, true) => StepRequest::RolloutEnd {
                        obs: &reset_obs[i * obs_dim..(i + 1) * obs_dim],
                        reward: r,
                        terminal_obs: s,
                    },
                    (false, false) => StepRequest::Ordinary { obs: s, reward: r },
                }
            })
            .collect();
        outcomes = protocol(agents, &requests)?;
        let new_acted =
            if rollout_end { with_flag(&reset_obs, obs_dim, 0.0) } else { with_flag(&next_obs, obs_dim, 0.0) };
        observer.stepped(model, &transition, agents, &new_acted, &outcomes);
        acted = new_acted;
    }
    Ok(())
}
