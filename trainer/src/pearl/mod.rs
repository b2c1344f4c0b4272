//! The PEARL baseline (preset `pearl`; docs/method.md, "PEARL"): off-policy SAC on a latent z
//! inferred from context, as garage ran it for the paper's Table 1. Train task instances
//! (task, variant), `pearl_num_train_tasks` of them, are fixed at the start; each has an RL
//! buffer and a context buffer. One iteration, top to bottom, in [`PearlTrainer::iteration`]:
//! 1. (first iteration only) `pearl_num_initial_steps` per instance with z from the prior, into
//!    both buffers;
//! 2. `pearl_num_tasks_sample` instances: clear their context buffers, collect
//!    `pearl_num_steps_prior` steps with z from the prior (both buffers), then
//!    `pearl_num_extra_rl_steps_posterior` steps with z from the posterior of their context
//!    buffer (RL buffer only; the first of those episodes still uses the prior);
//! 3. `pearl_num_steps_per_epoch` gradient steps ([`PearlTrainer::gradient_step`]).
//!
//! Steps are collected in whole episodes of H; every episode draws its own z.

pub mod buffer;
pub mod eval;

use crate::adam::Adam;
use crate::env::{EnvPool, TaskInstance};
use crate::run_dir::Persist;
use crate::sampler::{collect, BaselineState, Collected};
use buffer::TransitionBuffer;
use sdvt_core::checkpoint::CheckpointInfo;
use sdvt_core::noise::NoiseStream;
use sdvt_core::pearl::{PearlAgent, PearlGroup, Posterior};
use std::collections::HashMap;
use std::path::Path;
use tch::{Kind, Tensor};

/// The figures of one iteration (losses are means over its gradient steps).
#[derive(Debug, Clone, Default)]
pub struct PearlStats {
    /// Mean episode return and success (at any step) of the RL-only phase (z from the posterior
    /// but in its first episode), and the mean return of the prior phase.
    pub posterior_return: f64,
    pub posterior_success: f64,
    pub prior_return: f64,
    pub q_loss: f64,
    pub v_loss: f64,
    pub policy_loss: f64,
    pub kl: f64,
    pub collect_s: f64,
    pub update_s: f64,
}

impl PearlStats {
    pub fn scalars(&self) -> Vec<(String, f64)> {
        [
            ("train/mean_return", self.posterior_return),
            ("train/final_success", self.posterior_success),
            ("train/prior_return", self.prior_return),
            ("pearl/q_loss", self.q_loss),
            ("pearl/v_loss", self.v_loss),
            ("pearl/policy_loss", self.policy_loss),
            ("pearl/kl", self.kl),
            ("time/collect_s", self.collect_s),
            ("time/update_s", self.update_s),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_string(), v))
        .collect()
    }
}

/// One episode per job, each job acting with its own z.
pub(crate) fn collect_with_z(
    agent: &PearlAgent,
    envs: &mut dyn EnvPool,
    jobs: &[TaskInstance],
    z: &Tensor,
    streams: &mut [NoiseStream],
    horizon: usize,
    deterministic: bool,
) -> anyhow::Result<Collected> {
    let mut act = |rows: std::ops::Range<usize>, obs: &Tensor, noise: &Tensor| {
        let z_rows = z.narrow(0, rows.start as i64, rows.len() as i64);
        agent.act(obs, &z_rows, noise).action
    };
    collect(envs, jobs, streams, horizon, deterministic, &mut act, |a| a)
}

pub struct PearlTrainer {
    pub agent: PearlAgent,
    pub envs: Box<dyn EnvPool>,
    pub state: BaselineState,
    pub rng: NoiseStream,
    /// The train instances, fixed by the seed.
    pub instances: Vec<TaskInstance>,
    pub replay: Vec<TransitionBuffer>,
    pub context: Vec<TransitionBuffer>,
    pub optimisers: Vec<(PearlGroup, Adam)>,
}

/// What a run directory keeps of PEARL: the agent as the checkpoint; the optimisers' moments
/// and every buffer as resume tensors, for the newest iteration only (the buffers are large).
impl Persist for PearlTrainer {
    type State = BaselineState;
    const NEWEST_RESUME_ONLY: bool = true;

    fn saved_progress(&self) -> (u64, u64, f64) {
        self.state.progress()
    }

    fn resume_state(&self) -> &BaselineState {
        &self.state
    }

    fn write_checkpoint(&self, info: &CheckpointInfo, dir: &Path) -> anyhow::Result<String> {
        Ok(sdvt_core::pearl::save_checkpoint(&self.agent, info, dir)?)
    }

    fn resume_tensors(&self) -> Option<Vec<(String, Tensor)>> {
        Some(PearlTrainer::resume_tensors(self))
    }

    fn load_checkpoint(&mut self, dir: &Path) -> anyhow::Result<()> {
        let (loaded, ..) = sdvt_core::pearl::load_checkpoint(dir, self.agent.device())?;
        self.agent.vs.copy(&loaded.vs)?;
        Ok(())
    }

    fn load_resume(&mut self, state: BaselineState, tensors: &HashMap<String, Tensor>) -> anyhow::Result<()> {
        self.load_resume_tensors(tensors)?;
        self.rng = state.stream();
        self.state = state;
        Ok(())
    }
}

/// The groups with an optimiser of their own (the two Q functions share one: Adam is per
/// parameter, so this equals one optimiser each).
const TRAINED: [&[PearlGroup]; 4] =
    [&[PearlGroup::Encoder], &[PearlGroup::Policy], &[PearlGroup::Q1, PearlGroup::Q2], &[PearlGroup::V]];

impl PearlTrainer {
    pub fn new(agent: PearlAgent, envs: Box<dyn EnvPool>) -> Self {
        let c = agent.config.clone();
        let mut rng = NoiseStream::new(c.seed ^ 0x9ea1_0000_0000_0001);
        let n_train = envs.benchmark().record.train_tasks.len();
        let variants = envs.benchmark().num_variants as usize;
        // Instances cycle through the train tasks, each with a variant drawn from the seed.
        let instances = (0..c.pearl.pearl_num_train_tasks)
            .map(|i| TaskInstance { task: i % n_train, variant: rng.below(variants) as u32 })
            .collect();
        let width = Self::row_width_of(agent.dims);
        let buffers = || {
            (0..c.pearl.pearl_num_train_tasks)
                .map(|_| TransitionBuffer::new(width, c.pearl.pearl_replay_buffer_size))
                .collect()
        };
        let optimisers = TRAINED
            .iter()
            .map(|groups| {
                let vars = groups.iter().flat_map(|&g| agent.variables(g)).collect();
                (groups[0], Adam::new(vars, c.pearl.pearl_lr, 1e-8))
            })
            .collect();
        let state = BaselineState::start(&rng);
        Self { agent, envs, state, rng, instances, replay: buffers(), context: buffers(), optimisers }
    }

    fn horizon(&self) -> usize {
        self.agent.config.max_episode_steps
    }

    /// Episodes needed for `steps` steps (whole episodes, as garage's sampler collects them).
    fn episodes_for(&self, steps: usize) -> usize {
        steps.div_ceil(self.horizon())
    }

    /// Environment steps of an iteration after the first.
    pub fn frames_per_iteration(&self) -> u64 {
        let c = &self.agent.config;
        let episodes = self.episodes_for(c.pearl.pearl_num_steps_prior)
            + self.episodes_for(c.pearl.pearl_num_extra_rl_steps_posterior);
        (c.pearl.pearl_num_tasks_sample.min(c.pearl.pearl_num_train_tasks) * episodes * self.horizon()) as u64
    }

    /// The first iteration's extra steps.
    fn initial_frames(&self) -> u64 {
        let c = &self.agent.config;
        (c.pearl.pearl_num_train_tasks * self.episodes_for(c.pearl.pearl_num_initial_steps) * self.horizon()) as u64
    }

    pub fn total_iterations(&self) -> u64 {
        (self.agent.config.num_frames.saturating_sub(self.initial_frames()) / self.frames_per_iteration()).max(1)
    }

    /// z for each of `instances`: a prior draw, or a draw from the posterior of
    /// `pearl_embedding_batch_size` transitions of its context buffer.
    fn draw_z(&mut self, instances: &[usize], posterior: bool) -> Tensor {
        let c = &self.agent.config;
        let l = c.pearl.pearl_latent_size as i64;
        let noise = self.rng.normal_tensor(&[instances.len() as i64, l]);
        let belief = if posterior {
            let context = self.context_batch(instances);
            tch::no_grad(|| self.agent.posterior(&context))
        } else {
            Posterior::prior(instances.len() as i64, l, self.agent.device())
        };
        belief.sample(&noise)
    }

    /// [T, N, S + A + 1] context transitions of the instances' context buffers.
    fn context_batch(&mut self, instances: &[usize]) -> Tensor {
        let (n, width) = (self.agent.config.pearl.pearl_embedding_batch_size, self.context_width());
        let mut rows = Vec::with_capacity(instances.len() * n * width);
        for &i in instances {
            let mut sampled = Vec::with_capacity(n * self.row_width());
            self.context[i].sample_into(n, &mut self.rng, &mut sampled);
            rows.extend(sampled.chunks(self.row_width()).flat_map(|r| r[..width].iter().copied()));
        }
        Tensor::from_slice(&rows).reshape([instances.len() as i64, n as i64, width as i64])
    }

    /// A buffer row: (s, a, r, s').
    fn row_width_of(dims: sdvt_core::Dims) -> usize {
        2 * dims.obs_dim + dims.action_dim + 1
    }

    fn row_width(&self) -> usize {
        Self::row_width_of(self.agent.dims)
    }

    fn context_width(&self) -> usize {
        PearlAgent::context_width(self.agent.dims)
    }

    /// One round: an episode per instance with the given z; rows into the RL buffer, and into
    /// the context buffer too when `to_context`.
    fn round(&mut self, instances: &[usize], z: &Tensor, to_context: bool) -> anyhow::Result<Collected> {
        let jobs: Vec<TaskInstance> = instances.iter().map(|&i| self.instances[i]).collect();
        let mut streams: Vec<NoiseStream> = jobs.iter().map(|_| NoiseStream::new(self.rng.next_u64())).collect();
        let horizon = self.horizon();
        let collected = collect_with_z(&self.agent, self.envs.as_mut(), &jobs, z, &mut streams, horizon, false)?;
        let (s, a) = (self.agent.dims.obs_dim, self.agent.dims.action_dim);
        for (j, &i) in instances.iter().enumerate() {
            for t in 0..horizon {
                let at = j * horizon + t;
                let row: Vec<f32> = collected.obs[at * s..(at + 1) * s]
                    .iter()
                    .chain(&collected.actions[at * a..(at + 1) * a])
                    .chain(std::iter::once(&collected.rewards[at]))
                    .chain(&collected.next_obs[at * s..(at + 1) * s])
                    .copied()
                    .collect();
                self.replay[i].push(&row);
                if to_context {
                    self.context[i].push(&row);
                }
            }
        }
        self.state.frames += (instances.len() * horizon) as u64;
        Ok(collected)
    }

    /// One meta-training iteration; see the module documentation for the steps.
    pub fn iteration(&mut self) -> anyhow::Result<PearlStats> {
        let c = self.agent.config.clone();
        let clock = std::time::Instant::now();
        let mut stats = PearlStats::default();
        // 1. The initial data, with z from the prior.
        if self.state.iteration == 0 {
            let all: Vec<usize> = (0..self.instances.len()).collect();
            for _ in 0..self.episodes_for(c.pearl.pearl_num_initial_steps) {
                let z = self.draw_z(&all, false);
                self.round(&all, &z, true)?;
            }
        }
        // 2. Sampled instances (distinct), prior then posterior episodes.
        let mut pool: Vec<usize> = (0..self.instances.len()).collect();
        let sampled: Vec<usize> = (0..c.pearl.pearl_num_tasks_sample.min(pool.len()))
            .map(|_| pool.swap_remove(self.rng.below(pool.len())))
            .collect();
        for &i in &sampled {
            self.context[i].clear();
        }
        let (mut prior_returns, mut posterior_returns, mut posterior_success) = (Vec::new(), Vec::new(), Vec::new());
        for _ in 0..self.episodes_for(c.pearl.pearl_num_steps_prior) {
            let z = self.draw_z(&sampled, false);
            prior_returns.extend(self.round(&sampled, &z, true)?.returns);
        }
        for episode in 0..self.episodes_for(c.pearl.pearl_num_extra_rl_steps_posterior) {
            let z = self.draw_z(&sampled, episode > 0);
            let collected = self.round(&sampled, &z, false)?;
            posterior_returns.extend(collected.returns);
            posterior_success.extend(collected.success.iter().map(|&s| if s { 1.0 } else { 0.0 }));
        }
        stats.collect_s = clock.elapsed().as_secs_f64();
        let mean = |v: &[f64]| crate::eval::mean(v.iter().copied());
        (stats.prior_return, stats.posterior_return, stats.posterior_success) =
            (mean(&prior_returns), mean(&posterior_returns), mean(&posterior_success));

        // 3. Gradient steps.
        let clock = std::time::Instant::now();
        let steps = c.pearl.pearl_num_steps_per_epoch.max(1) as f64;
        for _ in 0..c.pearl.pearl_num_steps_per_epoch {
            let losses = self.gradient_step();
            stats.q_loss += losses[0] / steps;
            stats.v_loss += losses[1] / steps;
            stats.policy_loss += losses[2] / steps;
            stats.kl += losses[3] / steps;
        }
        stats.update_s = clock.elapsed().as_secs_f64();
        self.state.iteration += 1;
        self.state.rng = self.rng.position();
        Ok(stats)
    }

    fn optimiser(&mut self, group: PearlGroup) -> &mut Adam {
        &mut self.optimisers.iter_mut().find(|(g, _)| *g == group).expect("every trained group has one").1
    }

    /// One SAC step on `pearl_meta_batch_size` instances (drawn with replacement), in garage's
    /// order: the KL and Q losses update Q and the encoder, then V against min Q of fresh
    /// actions (then the target V tracks V), then the policy. z reaches the encoder only
    /// through the Q loss and the KL. Returns [Q loss, V loss, policy loss, KL].
    pub fn gradient_step(&mut self) -> [f64; 4] {
        let c = self.agent.config.clone();
        let (t, b) = (c.pearl.pearl_meta_batch_size, c.pearl.pearl_batch_size);
        let (s, a, l) =
            (self.agent.dims.obs_dim as i64, self.agent.dims.action_dim as i64, c.pearl.pearl_latent_size as i64);
        let tasks: Vec<usize> = (0..t).map(|_| self.rng.below(self.instances.len())).collect();
        let context = self.context_batch(&tasks);
        let mut rows = Vec::with_capacity(t * b * self.row_width());
        for &i in &tasks {
            self.replay[i].sample_into(b, &mut self.rng, &mut rows);
        }
        let rows = Tensor::from_slice(&rows).reshape([(t * b) as i64, -1]);
        let (obs, actions) = (rows.narrow(1, 0, s), rows.narrow(1, s, a));
        let (rewards, next_obs) = (rows.narrow(1, s + a, 1).squeeze_dim(1), rows.narrow(1, s + a + 1, s));
        let z_noise = self.rng.normal_tensor(&[t as i64, l]);
        let action_noise = self.rng.normal_tensor(&[(t * b) as i64, a]);

        let posterior = self.agent.posterior(&context);
        let z = posterior.sample(&z_noise).repeat_interleave_self_int(b as i64, 0, None);
        let z_fixed = z.detach();
        let new = self.agent.act(&obs, &z_fixed, &action_noise);
        let (q1, q2) = self.agent.q_values(&obs, &actions, &z);
        let v = self.agent.value(&obs, &z_fixed);
        let target_v = tch::no_grad(|| self.agent.target_value(&next_obs, &z));

        // The encoder's KL and the Q losses.
        let kl = posterior.kl_to_prior().sum(Kind::Float);
        let q_target = &rewards * c.pearl.pearl_reward_scale + target_v * c.policy_gamma;
        let q_loss = (&q1 - &q_target).square().mean(Kind::Float) + (&q2 - &q_target).square().mean(Kind::Float);
        for group in [PearlGroup::Encoder, PearlGroup::Q1] {
            self.optimiser(group).zero_grad();
        }
        (&kl * c.pearl.pearl_kl_lambda + &q_loss).backward();
        for group in [PearlGroup::Q1, PearlGroup::Encoder] {
            self.optimiser(group).step();
        }

        // V against min Q of the fresh actions (with the updated Q functions).
        let (q1_new, q2_new) = self.agent.q_values(&obs, &new.action, &z_fixed);
        let min_q = q1_new.minimum(&q2_new);
        let v_loss = (&v - (&min_q - &new.log_prob).detach()).square().mean(Kind::Float);
        self.optimiser(PearlGroup::V).zero_grad();
        v_loss.backward();
        self.optimiser(PearlGroup::V).step();
        self.agent.soft_update_target(c.pearl.pearl_soft_target_tau);

        // The policy.
        let policy_loss = (&new.log_prob - &min_q).mean(Kind::Float);
        self.optimiser(PearlGroup::Policy).zero_grad();
        policy_loss.backward();
        self.optimiser(PearlGroup::Policy).step();
        [&q_loss, &v_loss, &policy_loss, &kl].map(|x| f64::try_from(x).expect("a scalar"))
    }

    /// The optimisers' moments and both buffers of every instance, for the resume state.
    pub fn resume_tensors(&self) -> Vec<(String, Tensor)> {
        let mut tensors: Vec<(String, Tensor)> =
            self.optimisers.iter().flat_map(|(g, adam)| adam.state(&format!("optimiser.{}", g.prefix()))).collect();
        for (i, (replay, context)) in self.replay.iter().zip(&self.context).enumerate() {
            tensors.extend(replay.state(&format!("replay.{i}")));
            tensors.extend(context.state(&format!("context.{i}")));
        }
        tensors
    }

    pub fn load_resume_tensors(&mut self, tensors: &HashMap<String, Tensor>) -> anyhow::Result<()> {
        for (g, adam) in &mut self.optimisers {
            adam.load_state(&format!("optimiser.{}", g.prefix()), tensors)?;
        }
        for (i, (replay, context)) in self.replay.iter_mut().zip(&mut self.context).enumerate() {
            replay.load_state(&format!("replay.{i}"), tensors)?;
            context.load_state(&format!("context.{i}"), tensors)?;
        }
        Ok(())
    }
}
