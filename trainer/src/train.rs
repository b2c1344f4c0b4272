//! One meta-training iteration (docs/method.md, "One iteration"; paper Algorithm 1), top to bottom in
//! [`Trainer::iteration`]:
//! 1. draw whether the iteration is virtual (all P meta-episodes together, probability p_v);
//! 2. give every slot a task instance and a fresh agent (prior belief, h = 0);
//! 3. collect one meta-episode per slot (H x n_roll steps) through the step protocol, with the
//!    hidden state carried across rollouts; real transitions are recorded for the VAE, and in a
//!    virtual iteration the encoder and the policy see rewards imagined by the decoder;
//! 4. put the real meta-episodes into the VAE buffer;
//! 5. from iteration 1 on: returns by GAE, the PPO update, then num_vae_updates VAE steps;
//! 6. advance the virtual-ratio schedule.

use crate::adam::Adam;
use crate::env::{EnvPool, TaskInstance};
use crate::ppo::{ppo_update, EncoderSequences, PpoBatch, PpoStats};
use crate::rollout::{MetaEpisodes, RolloutTally};
use crate::run_dir::Persist;
use crate::storage::{gae_returns, RolloutStorage};
use crate::vae_buffer::VaeBuffer;
use crate::virtual_training::VirtualTasks;
use sdvt_core::checkpoint::{self, CheckpointInfo};
use sdvt_core::config::VirtualDist;
use sdvt_core::device::Pass;
use sdvt_core::losses::{vae_loss_with, VaeNoise};
use sdvt_core::noise::NoiseStream;
use sdvt_core::normaliser::RunningMeanStd;
use sdvt_core::protocol::{AgentState, DenseModel, StepModel};
use sdvt_core::{ParamGroup, SdvtModel};
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, HashMap};
use std::path::Path;
use tch::Tensor;

/// The reference's VecNormalize for rewards: a running discounted return per slot (reset at
/// meta-episode ends) whose variance (population, f64) scales the rewards the policy sees.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ReturnNormaliser {
    pub stats: RunningMeanStd,
    #[serde(skip)]
    returns: Vec<f64>,
}

impl ReturnNormaliser {
    pub fn new() -> Self {
        Self { stats: RunningMeanStd::new(1), returns: Vec::new() }
    }

    /// Update with the real rewards of one step of every slot.
    pub fn observe(&mut self, rewards: &[f32], gamma: f64, meta_episode_end: bool) {
        self.returns.resize(rewards.len(), 0.0);
        for (ret, r) in self.returns.iter_mut().zip(rewards) {
            *ret = *ret * gamma + *r as f64;
        }
        let n = self.returns.len() as f64;
        let mean = self.returns.iter().sum::<f64>() / n;
        let var = self.returns.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / n;
        self.stats.update_from_moments(&[mean], &[var], n);
        if meta_episode_end {
            self.returns.iter_mut().for_each(|r| *r = 0.0);
        }
    }

    /// clip(r / sqrt(var + 1e-8), -10, 10): the mean is not subtracted.
    pub fn normalise(&self, reward: f32) -> f32 {
        (reward as f64 / (self.stats.var[0] + 1e-8).sqrt()).clamp(-10.0, 10.0) as f32
    }
}

impl Default for ReturnNormaliser {
    fn default() -> Self {
        Self::new()
    }
}

/// Everything besides weights, normalisers and optimisers that resume must restore.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TrainState {
    pub iteration: u64,
    pub frames: u64,
    /// p_v: the probability that an iteration is virtual.
    pub virtual_ratio: f64,
    pub rng: sdvt_core::noise::StreamPosition,
    pub return_normaliser: ReturnNormaliser,
    /// LDM: the final posterior means (belief mu) of the last real iteration, [P * L].
    pub ldm_latents: Option<Vec<f32>>,
    pub wall_time_s: f64,
}

/// Per-iteration figures for logs.
#[derive(Debug, Clone, Default)]
pub struct IterationStats {
    pub iteration: u64,
    pub frames: u64,
    pub is_virtual: bool,
    pub updated: bool,
    /// Mean raw return per rollout and final-rollout success of the real environment.
    pub mean_return: f64,
    pub final_success: f64,
    pub ppo: PpoStats,
    pub vae: BTreeMap<String, f64>,
    pub virtual_ratio: f64,
    /// The raw rewards the policy trained on (imaginary in a virtual iteration) and the
    /// environment's, step-major [T * P].
    pub policy_rewards: Vec<f32>,
    pub env_rewards: Vec<f32>,
    /// Wall seconds spent collecting (env + rollout inference), in PPO and in the VAE steps.
    pub collect_s: f64,
    pub ppo_s: f64,
    pub vae_s: f64,
}

pub struct Trainer {
    pub model: SdvtModel,
    pub envs: Box<dyn EnvPool>,
    pub state: TrainState,
    pub rng: NoiseStream,
    pub policy_optimiser: Adam,
    pub vae_optimiser: Option<Adam>,
    pub vae_buffer: VaeBuffer,
    /// libtorch's ops or the hand-written CPU passes (collection and the VAE's GRU); the
    /// device's default, set apart only by the tests that compare the two.
    pub pass: Pass,
}

fn flat_variables(model: &SdvtModel, groups: &[ParamGroup]) -> Vec<(String, Tensor)> {
    groups.iter().flat_map(|&g| model.variables(g)).collect()
}

impl Trainer {
    pub fn new(model: SdvtModel, envs: Box<dyn EnvPool>) -> Self {
        let c = model.config.clone();
        let policy_groups: &[ParamGroup] = if c.vae.rlloss_through_encoder {
            &[ParamGroup::Policy, ParamGroup::Encoder]
        } else {
            &[ParamGroup::Policy]
        };
        let policy_optimiser = Adam::new(flat_variables(&model, policy_groups), c.ppo.lr_policy, c.ppo.policy_eps);
        let vae_optimiser = (!c.vae.disable_decoder).then(|| {
            let groups = [ParamGroup::Encoder, ParamGroup::RewardDecoder, ParamGroup::StateDecoder];
            Adam::new(flat_variables(&model, &groups), c.vae.lr_vae, 1e-8)
        });
        let vae_buffer = VaeBuffer::new(c.vae.size_vae_buffer, model.dims.state_dim(), model.dims.action_dim);
        let rng = NoiseStream::new(c.seed ^ 0x5d17_7a11_0000_0001);
        let state = TrainState {
            iteration: 0,
            frames: 0,
            virtual_ratio: c.vae.virtual_ratio,
            rng: rng.position(),
            return_normaliser: ReturnNormaliser::new(),
            ldm_latents: None,
            wall_time_s: 0.0,
        };
        let pass = Pass::for_device(model.device());
        Self { model, envs, state, rng, policy_optimiser, vae_optimiser, vae_buffer, pass }
    }

    pub fn frames_per_iteration(&self) -> u64 {
        (self.envs.num_slots() * self.model.config.policy_num_steps()) as u64
    }

    pub fn total_iterations(&self) -> u64 {
        (self.model.config.num_frames / self.frames_per_iteration()).max(1)
    }

    /// The virtual-ratio increment per frame. The reference adds `virtual_ratio_increment`
    /// per 1e8 frames; the `cpu` profile scales it so p_v reaches the value the paper's run
    /// reaches at 2.5e8 frames at this run's last frame.
    fn virtual_ratio_per_frame(&self) -> f64 {
        let c = &self.model.config;
        if c.vae.scale_virtual_ratio_to_run {
            c.vae.virtual_ratio_increment * 2.5 / c.num_frames as f64
        } else {
            c.vae.virtual_ratio_increment / 1e8
        }
    }

    /// One meta-training iteration; see the module documentation for the steps.
    pub fn iteration(&mut self) -> anyhow::Result<IterationStats> {
        let c = self.model.config.clone();
        let slots = self.envs.num_slots();
        let n_train = self.envs.benchmark().record.train_tasks.len();
        let variants = self.envs.benchmark().num_variants as usize;

        // 1. Virtual or real: one draw for the whole iteration (the reference's flag).
        let wants_virtual =
            c.vae.virtual_dist != VirtualDist::None && self.rng.uniform() < self.state.virtual_ratio as f32;
        let mut virtual_tasks = match (wants_virtual, c.vae.virtual_dist, &self.state.ldm_latents) {
            (true, VirtualDist::Rms, _) => {
                let seeds: Vec<u64> = (0..slots).map(|_| self.rng.next_u64()).collect();
                let composition_mean = self.composition_mean();
                Some(VirtualTasks::compositions(&self.model, &composition_mean, &seeds))
            }
            (true, VirtualDist::Ldm, Some(latents)) => {
                let seeds: Vec<u64> = (0..slots).map(|_| self.rng.next_u64()).collect();
                let earlier = Tensor::from_slice(latents).reshape([-1, c.vae.latent_dim as i64]);
                Some(VirtualTasks::mixtures(&earlier, &seeds))
            }
            _ => None,
        };

        // 2. A train task instance and a fresh agent per slot.
        let mut agents = Vec::with_capacity(slots);
        for slot in 0..slots {
            let instance = TaskInstance { task: self.rng.below(n_train), variant: self.rng.below(variants) as u32 };
            self.envs.set_task(slot, instance)?;
            agents.push(AgentState::new(&self.model, self.rng.next_u64(), false));
        }

        // 3. Collect one meta-episode per slot (Algorithm 1's inner loop over t).
        let clock = std::time::Instant::now();
        let (h, n_roll) = (c.max_episode_steps, c.max_rollouts_per_task);
        // On the CPU the protocol's forwards run on a dense copy of the acting networks
        // (docs/design.md, "Dense step"): no gradient is needed while collecting, and at P rows
        // libtorch's per-op cost dominates.
        let dense = (self.pass == Pass::Dense).then(|| DenseModel::new(&self.model));
        let acting: &dyn StepModel = match &dense {
            Some(dense) => dense,
            None => &self.model,
        };
        let mut storage = RolloutStorage::new(slots);
        let mut vae_rows = vec![Vec::new(); slots];
        let mut tally = RolloutTally::new(slots);
        let mut env_rewards = Vec::new();
        let normaliser = &mut self.state.return_normaliser;
        let mut episodes = MetaEpisodes::start(acting, self.envs.as_mut(), &mut agents, h, n_roll, true)?;
        storage.record_policy_inputs(episodes.acted_states(), episodes.outcomes());
        while !episodes.done() {
            // Act on b_t (the last protocol step's actions) and step the environments.
            let tr = episodes.env_step()?;
            // In a virtual iteration the encoder and the policy see r~_{t+1} from the decoder.
            let rewards = match virtual_tasks.as_mut() {
                Some(tasks) => tasks.imagined_rewards(&self.model, &tr),
                None => tr.env_rewards.clone(),
            };
            // Store. The return statistics follow the real rewards, also in virtual iterations;
            // the VAE learns from real transitions only.
            normaliser.observe(&tr.env_rewards, c.policy_gamma, tr.last);
            let seen: Vec<f32> =
                rewards.iter().map(|&r| if c.ppo.norm_rew_for_policy { normaliser.normalise(r) } else { r }).collect();
            storage.record_rewards(&rewards, &seen, tr.rollout_end, tr.last);
            for (slot, rows) in vae_rows.iter_mut().enumerate() {
                tr.push_vae_row(slot, rows);
            }
            tally.observe(&tr);
            env_rewards.extend_from_slice(&tr.env_rewards);
            // Encode: b_{t+1} from (a_t, r_{t+1}, s_{t+1}), and a_{t+1} unless the meta-episode ended.
            episodes.encode(&rewards)?;
            // z~ follows the encoder's new hidden state.
            if let Some(tasks) = virtual_tasks.as_mut() {
                tasks.advance(&self.model, &hidden_rows(episodes.agents()));
            }
            if tr.last {
                storage.close();
            } else {
                storage.record_policy_inputs(episodes.acted_states(), episodes.outcomes());
            }
        }
        drop(episodes);
        let collect_s = clock.elapsed().as_secs_f64();
        let is_virtual = virtual_tasks.is_some();
        let steps = storage.steps();
        let (state_dim, action_dim) = (self.model.dims.state_dim(), self.model.dims.action_dim);
        let width = 2 * state_dim + action_dim + 1;
        let episodes: Vec<Tensor> =
            vae_rows.iter().map(|rows| Tensor::from_slice(rows).reshape([steps as i64, width as i64])).collect();

        // 4. Real meta-episodes feed the VAE buffer (and LDM's pool of earlier latents).
        if !is_virtual {
            for episode in &episodes {
                self.vae_buffer.insert(episode.shallow_clone());
            }
            if c.vae.virtual_dist == VirtualDist::Ldm {
                let latents: Vec<f32> =
                    agents.iter().flat_map(|a| a.belief.as_ref().map(|b| b.mu.clone()).unwrap_or_default()).collect();
                self.state.ldm_latents = Some(latents);
            }
        }

        // 5. PPO, then the VAE steps, once there is something to learn from.
        let frames_after = self.state.frames + self.frames_per_iteration();
        let mut stats = IterationStats { iteration: self.state.iteration, is_virtual, ..Default::default() };
        if self.state.iteration > 0 && frames_after >= c.vae.precollect_len {
            let rewards = if c.ppo.norm_rew_for_policy { &storage.rewards_normalised } else { &storage.rewards_raw };
            let returns = gae_returns(
                rewards,
                &storage.values,
                &storage.masks,
                &storage.bad_masks,
                slots,
                c.policy_gamma,
                c.policy_tau,
            );
            let (k, l) = (self.model.encoder.num_subtasks, self.model.encoder.latent_dim);
            let sequences = c.vae.rlloss_through_encoder.then(|| {
                let rows = Tensor::stack(&episodes, 1);
                EncoderSequences {
                    actions: rows.narrow(-1, state_dim as i64, action_dim as i64),
                    next_states: rows.narrow(-1, (state_dim + action_dim) as i64, state_dim as i64),
                    rewards: rows.narrow(-1, (2 * state_dim + action_dim) as i64, 1),
                }
            });
            let batch = PpoBatch {
                states: RolloutStorage::tensor(&storage.states, state_dim),
                latents: RolloutStorage::tensor(&storage.latents, 2 * l),
                omegas: RolloutStorage::tensor(&storage.omegas, k),
                actions: RolloutStorage::tensor(&storage.actions, action_dim),
                values: RolloutStorage::tensor(&storage.values[..steps * slots], 1),
                returns: RolloutStorage::tensor(&returns, 1),
                slots,
                sequences,
            };
            let clock = std::time::Instant::now();
            stats.ppo = ppo_update(&mut self.model, &mut self.policy_optimiser, &batch, &mut self.rng, self.pass);
            stats.ppo_s = clock.elapsed().as_secs_f64();
            let clock = std::time::Instant::now();
            stats.vae = self.vae_updates();
            stats.vae_s = clock.elapsed().as_secs_f64();
            stats.updated = true;
        }
        stats.collect_s = collect_s;
        stats.policy_rewards = storage.rewards_raw.clone();
        stats.env_rewards = env_rewards;
        stats.mean_return = tally.mean_return();
        stats.final_success = tally.final_success();

        // 6. Frames (virtual ones count) and the virtual-ratio schedule.
        self.state.frames = frames_after;
        self.state.iteration += 1;
        self.state.virtual_ratio += self.virtual_ratio_per_frame() * self.frames_per_iteration() as f64;
        self.state.rng = self.rng.position();
        stats.frames = self.state.frames;
        stats.virtual_ratio = self.state.virtual_ratio;
        Ok(stats)
    }

    /// y_bar: the running mean of omega kept by the policy's input normaliser (all zero before
    /// the first update, so the first imaginary composition is uniform).
    pub fn composition_mean(&self) -> Vec<f64> {
        let k = self.model.encoder.num_subtasks;
        match &self.model.policy.normalisers().prob {
            Some(p) if p.count > 1.0 => p.mean.clone(),
            _ => vec![0.0; k],
        }
    }

    /// num_vae_updates steps on batches of real meta-episodes; returns the mean of each term.
    fn vae_updates(&mut self) -> BTreeMap<String, f64> {
        let mut sums: BTreeMap<String, f64> = BTreeMap::new();
        let Some(optimiser) = self.vae_optimiser.as_mut() else { return sums };
        let c = self.model.config.clone();
        if self.vae_buffer.is_empty() || c.vae.num_vae_updates == 0 {
            return sums;
        }
        for _ in 0..c.vae.num_vae_updates {
            let batch = self.vae_buffer.sample(c.vae.vae_batch_num_trajs, &mut self.rng);
            let (steps, count) = (batch.actions.size()[0], batch.actions.size()[1]);
            // Gumbel and z noise, subsampling indices and dropout masks, from the trainer's stream.
            let noise = VaeNoise::draw(&c, steps, count, self.model.device(), &mut self.rng);
            let mut terms = vae_loss_with(&self.model, &batch, &noise, self.pass);
            optimiser.zero_grad();
            terms.backward();
            for group in [ParamGroup::Encoder, ParamGroup::RewardDecoder, ParamGroup::StateDecoder] {
                optimiser.clip_grad_norm(&format!("{}.", group.prefix()), 1.0);
            }
            optimiser.step();
            for (name, value) in terms.scalars() {
                *sums.entry(name.to_string()).or_default() += value / c.vae.num_vae_updates as f64;
            }
        }
        sums
    }
}

/// What a run directory keeps of the SDVT family's learner: the model (with its normalisers) as
/// the checkpoint; both optimisers' moments and the VAE buffer as resume tensors.
impl Persist for Trainer {
    type State = TrainState;

    fn saved_progress(&self) -> (u64, u64, f64) {
        (self.state.iteration, self.state.frames, self.state.wall_time_s)
    }

    fn resume_state(&self) -> &TrainState {
        &self.state
    }

    fn write_checkpoint(&self, info: &CheckpointInfo, dir: &Path) -> anyhow::Result<String> {
        Ok(checkpoint::save(&self.model, info, dir)?)
    }

    fn resume_tensors(&self) -> Option<Vec<(String, Tensor)>> {
        let mut tensors = self.policy_optimiser.state("policy_optimiser");
        if let Some(vae) = &self.vae_optimiser {
            tensors.extend(vae.state("vae_optimiser"));
        }
        tensors.extend(self.vae_buffer.state());
        Some(tensors)
    }

    fn load_checkpoint(&mut self, dir: &Path) -> anyhow::Result<()> {
        let loaded = checkpoint::load(dir, self.model.device())?;
        tch::no_grad(|| -> anyhow::Result<()> {
            let target = self.model.vs.variables();
            for (name, var) in loaded.model.vs.variables() {
                let mut dst = target
                    .get(&name)
                    .ok_or_else(|| anyhow::anyhow!("checkpoint tensor {name} unknown"))?
                    .shallow_clone();
                dst.copy_(&var);
            }
            Ok(())
        })?;
        self.model.policy.set_normalisers(loaded.manifest.normalisers.clone());
        Ok(())
    }

    fn load_resume(&mut self, state: TrainState, tensors: &HashMap<String, Tensor>) -> anyhow::Result<()> {
        self.policy_optimiser.load_state("policy_optimiser", tensors)?;
        if let Some(vae) = self.vae_optimiser.as_mut() {
            vae.load_state("vae_optimiser", tensors)?;
        }
        self.vae_buffer.load_state(tensors)?;
        self.rng = NoiseStream::from_position(state.rng);
        self.state = state;
        Ok(())
    }
}

/// The encoder's hidden state of every agent as rows [P, hidden].
fn hidden_rows(agents: &[AgentState]) -> Tensor {
    let flat: Vec<f32> = agents.iter().flat_map(|a| a.hidden.iter().copied()).collect();
    Tensor::from_slice(&flat).reshape([agents.len() as i64, -1])
}
