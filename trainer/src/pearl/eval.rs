//! PEARL under the paper's protocol (docs/method.md, "PEARL"): per task and variant one
//! meta-episode of n_roll rollouts of H steps; at the start of each rollout z is drawn from the
//! posterior of every transition of the meta-episode so far (the prior before the first). The
//! agents are stepped by `sdvt_core::baselines`, as served sessions are: each variant draws its
//! z and action noise from one stream seeded with the session seed.

use crate::env::EnvPool;
use crate::eval::{evaluate_baseline, EvalReport, EvalSetup, TaskResult};
use sdvt_core::pearl::PearlAgent;

/// How the agent adapts within a meta-episode, as the report's protocol line names it.
pub const PEARL_ADAPTATION: &str = "PEARL drawing z at each rollout start from the posterior of the transitions so far";

/// Evaluate the agent on the setup's splits; `make_pool(slots)` builds a pool with one slot per
/// variant.
pub fn evaluate_pearl(
    agent: &PearlAgent,
    make_pool: &dyn Fn(usize) -> anyhow::Result<Box<dyn EnvPool>>,
    setup: &EvalSetup,
    on_task: &mut dyn FnMut(&TaskResult),
) -> anyhow::Result<EvalReport> {
    evaluate_baseline(agent, make_pool, setup, PEARL_ADAPTATION, &agent.config, on_task)
}
