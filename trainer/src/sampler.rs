//! What the baselines that act without the step protocol (MAML and PEARL) share: their run
//! state, and collecting single episodes. Each episode has a task instance and its own noise
//! stream, and an actor turns a wave's observations and noise into actions. Episodes run in waves of the pool's slots, all
//! slots stepped together. An episode's actions depend only on the actor, its observations and
//! its stream, not on the wave it landed in.

use crate::env::{EnvPool, TaskInstance};
use sdvt_core::maml::Episodes;
use sdvt_core::noise::{NoiseStream, StreamPosition};
use serde::{Deserialize, Serialize};
use tch::{Kind, Tensor};

/// The counters and stream position of a MAML or PEARL run: what resume restores besides
/// their networks (and PEARL's optimisers and buffers).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct BaselineState {
    pub iteration: u64,
    pub frames: u64,
    pub rng: StreamPosition,
    pub wall_time_s: f64,
}

impl BaselineState {
    /// A run's start, with its trainer's fresh stream.
    pub fn start(rng: &NoiseStream) -> Self {
        Self { iteration: 0, frames: 0, rng: rng.position(), wall_time_s: 0.0 }
    }

    /// The iteration, frames and wall seconds ([`crate::run_dir::Persist::saved_progress`]).
    pub fn progress(&self) -> (u64, u64, f64) {
        (self.iteration, self.frames, self.wall_time_s)
    }

    /// The trainer's stream where this state left it (for resume).
    pub fn stream(&self) -> NoiseStream {
        NoiseStream::from_position(self.rng)
    }
}

/// Gives the actions of episodes `jobs` (a range of job indices, one wave's) from their
/// observations [w, S] and standard-normal noise [w, A]: the actions as the learner records
/// them, [w, A].
pub type Actor<'a> = dyn FnMut(std::ops::Range<usize>, &Tensor, &Tensor) -> Tensor + 'a;

/// Collected episodes, in job order: flat rows, H steps each.
pub struct Collected {
    pub horizon: usize,
    pub obs_dim: usize,
    pub action_dim: usize,
    /// The observations acted on, [E * H * S].
    pub obs: Vec<f32>,
    /// The actions as the actor gave them (before `env_action`), [E * H * A].
    pub actions: Vec<f32>,
    /// [E * H]
    pub rewards: Vec<f32>,
    /// The observations after each step, [E * H * S].
    pub next_obs: Vec<f32>,
    /// Per episode: its return and whether it succeeded at any step.
    pub returns: Vec<f64>,
    pub success: Vec<bool>,
}

impl Collected {
    /// Episodes `range` as one batch of tensors.
    pub fn episodes(&self, range: std::ops::Range<usize>) -> Episodes {
        let (h, s, a) = (self.horizon, self.obs_dim, self.action_dim);
        let e = range.len() as i64;
        let rows =
            |values: &[f32], width: usize| Tensor::from_slice(&values[range.start * h * width..range.end * h * width]);
        Episodes {
            obs: rows(&self.obs, s).reshape([e, h as i64, s as i64]),
            actions: rows(&self.actions, a).reshape([e, h as i64, a as i64]),
            rewards: rows(&self.rewards, 1).reshape([e, h as i64]),
        }
    }
}

/// Run one episode of `horizon` steps per task instance. `streams[j]` draws episode j's action
/// noise (zeros when `deterministic`; the streams still advance, so both modes see the same
/// draws); the environment gets `env_action` of each action component.
pub fn collect(
    envs: &mut dyn EnvPool,
    jobs: &[TaskInstance],
    streams: &mut [NoiseStream],
    horizon: usize,
    deterministic: bool,
    act: &mut Actor,
    env_action: impl Fn(f32) -> f32,
) -> anyhow::Result<Collected> {
    anyhow::ensure!(streams.len() == jobs.len(), "one noise stream per episode");
    let (slots, obs_dim, action_dim) = (envs.num_slots(), envs.benchmark().obs_dim, envs.benchmark().action_dim);
    let episodes = jobs.len();
    let mut out = Collected {
        horizon,
        obs_dim,
        action_dim,
        obs: vec![0.0; episodes * horizon * obs_dim],
        actions: vec![0.0; episodes * horizon * action_dim],
        rewards: vec![0.0; episodes * horizon],
        next_obs: vec![0.0; episodes * horizon * obs_dim],
        returns: vec![0.0; episodes],
        success: vec![false; episodes],
    };
    let (mut obs, mut next_obs) = (vec![0.0f32; slots * obs_dim], vec![0.0f32; slots * obs_dim]);
    let (mut rewards, mut success) = (vec![0.0f32; slots], vec![false; slots]);
    let mut env_actions = vec![0.0f32; slots * action_dim];
    for first in (0..episodes).step_by(slots) {
        let wave = first..(first + slots).min(episodes);
        // Idle slots (a short last wave) repeat the wave's first instance and act with zeros.
        for slot in 0..slots {
            envs.set_task(slot, jobs[wave.start + slot.min(wave.len() - 1)])?;
        }
        envs.reset_all(&mut obs)?;
        env_actions.iter_mut().for_each(|a| *a = 0.0);
        for t in 0..horizon {
            let width = wave.len();
            let wave_obs = Tensor::from_slice(&obs[..width * obs_dim]).reshape([width as i64, obs_dim as i64]);
            let noise: Vec<f32> =
                wave.clone().flat_map(|j| (0..action_dim).map(|_| streams[j].normal()).collect::<Vec<_>>()).collect();
            let noise = Tensor::from_slice(&noise).reshape([width as i64, action_dim as i64])
                * if deterministic { 0.0 } else { 1.0 };
            let actions = tch::no_grad(|| act(wave.clone(), &wave_obs, &noise));
            let actions: Vec<f32> = Vec::try_from(actions.to_kind(Kind::Float).reshape([-1]))?;
            for (slot, j) in wave.clone().enumerate() {
                let acted = &actions[slot * action_dim..(slot + 1) * action_dim];
                let at = j * horizon + t;
                out.obs[at * obs_dim..(at + 1) * obs_dim].copy_from_slice(&obs[slot * obs_dim..(slot + 1) * obs_dim]);
                out.actions[at * action_dim..(at + 1) * action_dim].copy_from_slice(acted);
                for (dst, &a) in env_actions[slot * action_dim..(slot + 1) * action_dim].iter_mut().zip(acted) {
                    *dst = env_action(a);
                }
            }
            envs.step(&env_actions, &mut next_obs, &mut rewards, &mut success)?;
            for (slot, j) in wave.clone().enumerate() {
                let at = j * horizon + t;
                out.next_obs[at * obs_dim..(at + 1) * obs_dim]
                    .copy_from_slice(&next_obs[slot * obs_dim..(slot + 1) * obs_dim]);
                out.rewards[at] = rewards[slot];
                out.returns[j] += rewards[slot] as f64;
                out.success[j] |= success[slot];
            }
            std::mem::swap(&mut obs, &mut next_obs);
        }
    }
    Ok(out)
}
