//! PEARL under the paper's protocol (docs/method.md, "PEARL"): per task and variant one
//! meta-episode of n_roll rollouts of H steps; at the start of each rollout z is drawn from the
//! posterior of every transition of the meta-episode so far (the prior before the first). Each
//! variant draws its z and action noise from one stream seeded with the session seed.

use super::collect_with_z;
use crate::env::{EnvPool, TaskInstance};
use crate::eval::{evaluate_by_task, EvalReport, EvalSetup, TaskResult};
use crate::sampler::Collected;
use sdvt_core::noise::NoiseStream;
use sdvt_core::pearl::{PearlAgent, Posterior};
use tch::Tensor;

/// How the agent adapts within a meta-episode, as the report's protocol line names it.
pub const PEARL_ADAPTATION: &str = "PEARL drawing z at each rollout start from the posterior of the transitions so far";

/// Variant v's (s, a, r) transitions of the rollouts so far, [1, N, S + A + 1].
fn context_so_far(rollouts: &[Collected], v: usize, horizon: usize) -> Tensor {
    let mut rows = Vec::new();
    for r in rollouts {
        let (s, a) = (r.obs_dim, r.action_dim);
        for t in v * horizon..(v + 1) * horizon {
            rows.extend_from_slice(&r.obs[t * s..(t + 1) * s]);
            rows.extend_from_slice(&r.actions[t * a..(t + 1) * a]);
            rows.push(r.rewards[t]);
        }
    }
    let n = (rollouts.len() * horizon) as i64;
    Tensor::from_slice(&rows).reshape([1, n, -1])
}

/// One task's meta-episodes: every variant's rollouts, z drawn at each rollout start.
fn rollouts(
    agent: &PearlAgent,
    pool: &mut dyn EnvPool,
    jobs: &[TaskInstance],
    streams: &mut [NoiseStream],
    deterministic: bool,
) -> anyhow::Result<Vec<Collected>> {
    let c = &agent.config;
    let (horizon, l) = (c.max_episode_steps, c.pearl_latent_size as i64);
    let mut rollouts: Vec<Collected> = Vec::new();
    for _ in 0..c.max_rollouts_per_task {
        let z: Vec<Tensor> = (0..jobs.len())
            .map(|v| {
                let belief = if rollouts.is_empty() {
                    Posterior::prior(1, l, agent.device())
                } else {
                    tch::no_grad(|| agent.posterior(&context_so_far(&rollouts, v, horizon)))
                };
                let noise = streams[v].normal_tensor(&[1, l]);
                if deterministic {
                    belief.mean
                } else {
                    belief.sample(&noise)
                }
            })
            .collect();
        rollouts.push(collect_with_z(agent, pool, jobs, &Tensor::cat(&z, 0), streams, horizon, deterministic)?);
    }
    Ok(rollouts)
}

/// Evaluate the agent on the setup's splits; `make_pool(slots)` builds a pool with one slot per
/// variant.
pub fn evaluate_pearl(
    agent: &PearlAgent,
    make_pool: &dyn Fn(usize) -> anyhow::Result<Box<dyn EnvPool>>,
    setup: &EvalSetup,
    on_task: &mut dyn FnMut(&TaskResult),
) -> anyhow::Result<EvalReport> {
    let mut play = |pool: &mut dyn EnvPool, jobs: &[TaskInstance], streams: &mut [NoiseStream]| {
        rollouts(agent, pool, jobs, streams, setup.deterministic)
    };
    evaluate_by_task(make_pool, setup, PEARL_ADAPTATION, &agent.config, &mut play, on_task)
}
