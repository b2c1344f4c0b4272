//! MAML under the paper's protocol (docs/method.md, "MAML"): per task and variant one
//! meta-episode of n_roll rollouts of H steps; rollout 1 acts with θ, and before rollout k+1
//! θ is adapted on the k rollouts collected so far (`maml_num_grad_updates` policy-gradient
//! steps on that batch, the baseline fitted on it). The agents are stepped by
//! `sdvt_core::baselines`, as served sessions are. Scores and the report are the other
//! presets' (no composition: MAML has no subtasks).

use crate::env::EnvPool;
use crate::eval::{evaluate_baseline, EvalReport, EvalSetup, TaskResult};
use sdvt_core::maml::MamlPolicy;

/// How the agent adapts within a meta-episode, as the report's protocol line names it.
pub const MAML_ADAPTATION: &str = "MAML adapting on the rollouts so far before each next rollout";

/// Evaluate θ on the setup's splits; `make_pool(slots)` builds a pool with one slot per variant.
pub fn evaluate_maml(
    policy: &MamlPolicy,
    make_pool: &dyn Fn(usize) -> anyhow::Result<Box<dyn EnvPool>>,
    setup: &EvalSetup,
    on_task: &mut dyn FnMut(&TaskResult),
) -> anyhow::Result<EvalReport> {
    evaluate_baseline(policy, make_pool, setup, MAML_ADAPTATION, &policy.config, on_task)
}
