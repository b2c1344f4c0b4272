//! MAML under the paper's protocol (docs/method.md, "MAML"): per task and variant one
//! meta-episode of n_roll rollouts of H steps; rollout 1 acts with θ, and before rollout k+1
//! θ is adapted on the k rollouts collected so far (`maml_num_grad_updates` policy-gradient
//! steps on that batch, the baseline fitted on it). Each variant draws its action noise from
//! one stream seeded with the session seed, as the other presets' agents do. Scores and the
//! report are the other presets' (no composition: MAML has no subtasks).

use super::collect_episodes;
use crate::env::{EnvPool, TaskInstance};
use crate::eval::{evaluate_by_task, EvalReport, EvalSetup, TaskResult};
use crate::sampler::Collected;
use sdvt_core::maml::{adapt, detach_leaves, InnerBatch, MamlPolicy};
use sdvt_core::noise::NoiseStream;
use tch::Tensor;

/// How the agent adapts within a meta-episode, as the report's protocol line names it.
pub const MAML_ADAPTATION: &str = "MAML adapting on the rollouts so far before each next rollout";

/// One task's meta-episodes: every variant's rollouts, adapting between them.
fn rollouts(
    policy: &MamlPolicy,
    pool: &mut dyn EnvPool,
    jobs: &[TaskInstance],
    streams: &mut [NoiseStream],
    deterministic: bool,
) -> anyhow::Result<Vec<Collected>> {
    let c = &policy.config;
    let variants = jobs.len();
    let policy_of: Vec<usize> = (0..variants).collect();
    let theta = policy.detached_params();
    let mut acting: Vec<Vec<Tensor>> = (0..variants).map(|_| detach_leaves(&theta)).collect();
    let mut rollouts: Vec<Collected> = Vec::new();
    for k in 0..c.max_rollouts_per_task {
        rollouts.push(collect_episodes(pool, jobs, &policy_of, &acting, streams, c, deterministic)?);
        if k + 1 == c.max_rollouts_per_task {
            break;
        }
        for (v, params) in acting.iter_mut().enumerate() {
            let batch = InnerBatch::new(episodes_so_far(&rollouts, v), c);
            *params = adapt(&theta, &vec![&batch; c.maml_num_grad_updates], c.maml_inner_lr, false);
        }
    }
    Ok(rollouts)
}

/// Variant v's rollouts so far as one batch of episodes.
fn episodes_so_far(rollouts: &[Collected], v: usize) -> sdvt_core::maml::Episodes {
    let parts: Vec<_> = rollouts.iter().map(|r| r.episodes(v..v + 1)).collect();
    let cat = |f: fn(&sdvt_core::maml::Episodes) -> &Tensor| Tensor::cat(&parts.iter().map(f).collect::<Vec<_>>(), 0);
    sdvt_core::maml::Episodes { obs: cat(|e| &e.obs), actions: cat(|e| &e.actions), rewards: cat(|e| &e.rewards) }
}

/// Evaluate θ on the setup's splits; `make_pool(slots)` builds a pool with one slot per variant.
pub fn evaluate_maml(
    policy: &MamlPolicy,
    make_pool: &dyn Fn(usize) -> anyhow::Result<Box<dyn EnvPool>>,
    setup: &EvalSetup,
    on_task: &mut dyn FnMut(&TaskResult),
) -> anyhow::Result<EvalReport> {
    let mut play = |pool: &mut dyn EnvPool, jobs: &[TaskInstance], streams: &mut [NoiseStream]| {
        rollouts(policy, pool, jobs, streams, setup.deterministic)
    };
    evaluate_by_task(make_pool, setup, MAML_ADAPTATION, &policy.config, &mut play, on_task)
}
