//! The MAML baseline (preset `maml`; docs/method.md, "MAML"): MAML-TRPO as garage ran it for
//! the paper's Table 1. One iteration, top to bottom, in [`MamlTrainer::iteration`]:
//! 1. draw `maml_meta_batch_size` train task instances;
//! 2. for each inner step: collect `maml_episodes_per_task` episodes per task with the current
//!    parameters of that task (θ first), fit the baseline and take one policy-gradient step
//!    (α = `maml_inner_lr`) to the task's next parameters;
//! 3. collect the same number of episodes with the adapted parameters θ'_i;
//! 4. one TRPO step on θ through the adaptation ([`trpo`]).
//!
//! Evaluation adapts between the rollouts of a meta-episode ([`eval`]).

pub mod eval;
pub mod trpo;

use crate::env::{EnvPool, TaskInstance};
use crate::eval::mean;
use crate::run_dir::Persist;
use crate::sampler::{collect, BaselineState, Collected};
use sdvt_core::checkpoint::CheckpointInfo;
use sdvt_core::maml::{adapt, detach_leaves, distribution, env_action, InnerBatch, MamlPolicy};
use sdvt_core::noise::NoiseStream;
use sdvt_core::Config;
use std::collections::HashMap;
use std::path::Path;
use tch::Tensor;
use trpo::{trpo_step, TaskBatches, TrpoStats};

/// The figures of one iteration.
#[derive(Debug, Clone, Default)]
pub struct MamlStats {
    /// Mean episode return and success (at any step) before and after adaptation.
    pub pre_return: f64,
    pub pre_success: f64,
    pub post_return: f64,
    pub post_success: f64,
    pub trpo: TrpoStats,
    /// Wall seconds collecting episodes, in the inner steps between the phases, and in TRPO.
    pub collect_s: f64,
    pub adapt_s: f64,
    pub update_s: f64,
}

impl MamlStats {
    pub fn scalars(&self) -> Vec<(String, f64)> {
        [
            ("train/pre_adaptation_return", self.pre_return),
            ("train/pre_adaptation_success", self.pre_success),
            ("train/mean_return", self.post_return),
            ("train/final_success", self.post_success),
            ("maml/loss_before", self.trpo.loss_before),
            ("maml/loss_after", self.trpo.loss_after),
            ("maml/kl", self.trpo.kl_after),
            ("maml/backtracks", self.trpo.backtracks as f64),
            ("maml/accepted", if self.trpo.accepted { 1.0 } else { 0.0 }),
            ("time/collect_s", self.collect_s),
            ("time/adapt_s", self.adapt_s),
            ("time/update_s", self.update_s),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_string(), v))
        .collect()
    }
}

pub struct MamlTrainer {
    pub policy: MamlPolicy,
    pub envs: Box<dyn EnvPool>,
    /// All that resume restores besides θ: TRPO keeps no optimiser state, and the baseline is
    /// refitted on every batch.
    pub state: BaselineState,
    pub rng: NoiseStream,
}

/// What a run directory keeps of MAML: θ as the checkpoint and the counters with the RNG
/// position; no resume tensors (TRPO keeps no optimiser state).
impl Persist for MamlTrainer {
    type State = BaselineState;

    fn saved_progress(&self) -> (u64, u64, f64) {
        self.state.progress()
    }

    fn resume_state(&self) -> &BaselineState {
        &self.state
    }

    fn write_checkpoint(&self, info: &CheckpointInfo, dir: &Path) -> anyhow::Result<String> {
        Ok(sdvt_core::maml::save_checkpoint(&self.policy, info, dir)?)
    }

    fn resume_tensors(&self) -> Option<Vec<(String, Tensor)>> {
        None
    }

    fn load_checkpoint(&mut self, dir: &Path) -> anyhow::Result<()> {
        let (loaded, ..) = sdvt_core::maml::load_checkpoint(dir, self.policy.device())?;
        self.policy.vs.copy(&loaded.vs)?;
        Ok(())
    }

    fn load_resume(&mut self, state: BaselineState, _tensors: &HashMap<String, Tensor>) -> anyhow::Result<()> {
        self.rng = state.stream();
        self.state = state;
        Ok(())
    }
}

/// One episode per task instance, episode j acting with `params[policy_of[j]]`; the rows of a
/// wave that share a parameter set are one forward pass.
pub(crate) fn collect_episodes(
    envs: &mut dyn EnvPool,
    instances: &[TaskInstance],
    policy_of: &[usize],
    params: &[Vec<Tensor>],
    streams: &mut [NoiseStream],
    config: &Config,
    deterministic: bool,
) -> anyhow::Result<Collected> {
    let mut act = |jobs: std::ops::Range<usize>, obs: &Tensor, noise: &Tensor| {
        let mut parts = Vec::new();
        let mut start = jobs.start;
        while start < jobs.end {
            let policy = policy_of[start];
            let end = (start..jobs.end).find(|&j| policy_of[j] != policy).unwrap_or(jobs.end);
            let (first, len) = ((start - jobs.start) as i64, (end - start) as i64);
            parts.push(distribution(&params[policy], &obs.narrow(0, first, len)).sample(&noise.narrow(0, first, len)));
            start = end;
        }
        Tensor::cat(&parts, 0)
    };
    let scale = config.maml.maml_action_scale;
    collect(envs, instances, streams, config.max_episode_steps, deterministic, &mut act, |a| env_action(a, scale))
}

impl MamlTrainer {
    pub fn new(policy: MamlPolicy, envs: Box<dyn EnvPool>) -> Self {
        let rng = NoiseStream::new(policy.config.seed ^ 0x3a31_0000_0000_0001);
        Self { policy, envs, state: BaselineState::start(&rng), rng }
    }

    /// Environment steps per iteration: tasks x episodes x H x (inner steps + 1).
    pub fn frames_per_iteration(&self) -> u64 {
        let c = &self.policy.config;
        (c.maml.maml_meta_batch_size
            * c.maml.maml_episodes_per_task
            * c.max_episode_steps
            * (c.maml.maml_num_grad_updates + 1)) as u64
    }

    pub fn total_iterations(&self) -> u64 {
        (self.policy.config.num_frames / self.frames_per_iteration()).max(1)
    }

    /// One meta-training iteration; see the module documentation for the steps.
    pub fn iteration(&mut self) -> anyhow::Result<MamlStats> {
        let c = self.policy.config.clone();
        let n_train = self.envs.benchmark().record.train_tasks.len();
        let variants = self.envs.benchmark().num_variants as usize;
        let (tasks, episodes) = (c.maml.maml_meta_batch_size, c.maml.maml_episodes_per_task);

        // 1. Task instances.
        let instances: Vec<TaskInstance> = (0..tasks)
            .map(|_| TaskInstance { task: self.rng.below(n_train), variant: self.rng.below(variants) as u32 })
            .collect();
        let jobs: Vec<TaskInstance> = (0..tasks * episodes).map(|j| instances[j / episodes]).collect();
        let policy_of: Vec<usize> = (0..tasks * episodes).map(|j| j / episodes).collect();

        // 2-3. Collect with each task's current parameters; adapt between the phases.
        let (mut collect_s, mut adapt_s) = (0.0, 0.0);
        let theta = self.policy.params();
        let mut acting: Vec<Vec<Tensor>> = (0..tasks).map(|_| detach_leaves(&theta)).collect();
        let mut pre: Vec<Vec<InnerBatch>> = (0..tasks).map(|_| Vec::new()).collect();
        let mut first: Option<Collected> = None;
        let mut collected;
        let mut phase = 0;
        loop {
            let mut streams: Vec<NoiseStream> = jobs.iter().map(|_| NoiseStream::new(self.rng.next_u64())).collect();
            let clock = std::time::Instant::now();
            collected = collect_episodes(self.envs.as_mut(), &jobs, &policy_of, &acting, &mut streams, &c, false)?;
            collect_s += clock.elapsed().as_secs_f64();
            if phase == c.maml.maml_num_grad_updates {
                break;
            }
            let clock = std::time::Instant::now();
            for (task, batches) in pre.iter_mut().enumerate() {
                batches.push(InnerBatch::new(collected.episodes(task * episodes..(task + 1) * episodes), &c));
                // The acting parameters of the next phase: θ adapted on every batch so far.
                let steps: Vec<&InnerBatch> = batches.iter().collect();
                acting[task] = adapt(&detach_leaves(&theta), &steps, c.maml.maml_inner_lr, false);
            }
            adapt_s += clock.elapsed().as_secs_f64();
            first.get_or_insert(collected);
            phase += 1;
        }
        let first = first.as_ref().unwrap_or(&collected);
        let flag = |s: &bool| if *s { 1.0 } else { 0.0 };
        let mut stats = MamlStats {
            pre_return: mean(first.returns.iter().copied()),
            pre_success: mean(first.success.iter().map(flag)),
            post_return: mean(collected.returns.iter().copied()),
            post_success: mean(collected.success.iter().map(flag)),
            collect_s,
            adapt_s,
            ..Default::default()
        };

        // 4. The outer step through the adaptation.
        let clock = std::time::Instant::now();
        let task_batches: Vec<TaskBatches> = pre
            .into_iter()
            .enumerate()
            .map(|(task, pre)| {
                let post = InnerBatch::new(collected.episodes(task * episodes..(task + 1) * episodes), &c);
                TaskBatches::new(pre, post, &acting[task])
            })
            .collect();
        stats.trpo = trpo_step(&theta, &task_batches, &c);
        stats.update_s = clock.elapsed().as_secs_f64();

        self.state.frames += self.frames_per_iteration();
        self.state.iteration += 1;
        self.state.rng = self.rng.position();
        Ok(stats)
    }
}
