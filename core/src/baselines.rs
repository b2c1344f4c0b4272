//! MAML and PEARL agents stepped by the step protocol (docs/design.md, "Step protocol"): one
//! call per environment step, as a server session steps them, with exactly the computation
//! and noise of the trainer's evaluation of them (docs/method.md, "MAML" and "PEARL"):
//!
//! * MAML: a rollout acts with θ, or with θ adapted on the rollouts so far
//!   (`maml_num_grad_updates` policy-gradient steps, the baseline fitted on them), adapted at
//!   each rollout end; rollouts must have one length (the inner loop's batch is [k, H, ·]).
//! * PEARL: at each rollout start z is drawn from the posterior of every (s, a, r) transition
//!   of the meta-episode so far (the prior before the first): L normals from the agent's
//!   stream, before the step's action noise.
//!
//! Each acting step draws A normals from the agent's stream (zeroed when deterministic, as the
//! trainer's sampler does). The agent's counters, flags, last action and stream are an
//! [`AgentState`] without hidden state; what the method adds is a [`BaselineContext`].

use crate::checkpoint::{self, BaselineManifest, CheckpointError};
use crate::config::{Config, MAML_PRESET};
use crate::maml::{adapt, distribution, env_action, Episodes, InnerBatch, MamlPolicy};
use crate::model::Dims;
use crate::noise::StepNoise;
use crate::pearl::{PearlAgent, Posterior};
use crate::protocol::{check_vector, AgentState, Belief, ProtocolError, StepOutcome, StepRequest};
use std::path::Path;
use std::sync::Arc;
use tch::{Device, Kind, Tensor};

/// A loaded MAML or PEARL checkpoint (one per loaded generation, so the variants' sizes do
/// not matter).
#[derive(Debug)]
#[allow(clippy::large_enum_variant)]
pub enum BaselineModel {
    Maml(MamlPolicy),
    Pearl(PearlAgent),
}

/// The (s_t, a_t, r_{t+1}) transitions of one rollout, row after row.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Rollout {
    pub obs: Vec<f32>,
    pub actions: Vec<f32>,
    pub rewards: Vec<f32>,
}

impl Rollout {
    pub fn len(&self) -> usize {
        self.rewards.len()
    }

    pub fn is_empty(&self) -> bool {
        self.rewards.is_empty()
    }

    /// Widths and values fit `dims`, every value finite (a snapshot's rollouts).
    pub fn check(&self, dims: Dims) -> Result<(), String> {
        let n = self.len();
        if self.obs.len() != n * dims.obs_dim || self.actions.len() != n * dims.action_dim {
            return Err(format!(
                "a rollout of {n} rewards has {} obs and {} action values",
                self.obs.len(),
                self.actions.len()
            ));
        }
        let finite = |v: &[f32]| v.iter().all(|x| x.is_finite());
        if !(finite(&self.obs) && finite(&self.actions) && finite(&self.rewards)) {
            return Err("a rollout holds NaN or infinity".into());
        }
        Ok(())
    }
}

/// What a MAML or PEARL agent carries besides its [`AgentState`].
#[derive(Debug, Clone, Default, PartialEq)]
pub struct BaselineContext {
    /// The meta-episode's finished rollouts (shared, so copying a context is cheap but for
    /// the rollout under way).
    pub completed: Vec<Arc<Rollout>>,
    pub current: Rollout,
    /// The observation the last action was taken on.
    pub last_obs: Vec<f32>,
    /// MAML: the adapted parameters in θ's order, flat (None: act with θ).
    pub adapted: Option<Arc<Vec<Vec<f32>>>>,
    /// PEARL: the z of the rollout under way (empty for MAML and before the first step).
    pub z: Vec<f32>,
    /// Rollouts must all have the first one's length (MAML).
    pub equal_rollouts: bool,
}

impl BaselineContext {
    /// Check a step against the rollout lengths (the agent's own checks come first).
    pub fn check(&self, request: &StepRequest) -> Result<(), ProtocolError> {
        let Some(expected) = self.completed.first().map(|r| r.len()).filter(|_| self.equal_rollouts) else {
            return Ok(());
        };
        rollout_length_rule(expected, self.current.len() + 1, request)
    }

    /// Every transition of the meta-episode, finished rollouts first.
    fn rollouts(&self) -> impl Iterator<Item = &Rollout> {
        self.completed.iter().map(Arc::as_ref).chain(std::iter::once(&self.current))
    }
}

/// With every rollout `expected` transitions long, a step that brings the rollout under way
/// to `got` must end it exactly when `got == expected`.
fn rollout_length_rule(expected: usize, got: usize, request: &StepRequest) -> Result<(), ProtocolError> {
    let field = match request {
        StepRequest::First { .. } | StepRequest::Act { .. } => return Ok(()),
        StepRequest::Ordinary { .. } if got < expected => return Ok(()),
        StepRequest::RolloutEnd { .. } | StepRequest::Final { .. } if got == expected => return Ok(()),
        StepRequest::Ordinary { .. } | StepRequest::RolloutEnd { .. } => "episode_start",
        StepRequest::Final { .. } => "final",
    };
    Err(ProtocolError::RolloutLength { field, expected, got })
}

/// What the step protocol needs of a MAML or PEARL agent.
pub trait BaselineActor {
    fn dims(&self) -> Dims;
    /// The width of z, and of the belief's mu and logvar: PEARL's posterior over z; MAML has none.
    fn z_dim(&self) -> usize;
    /// Rollouts must all have the first one's length (MAML's inner batch).
    fn equal_rollouts(&self) -> bool;
    /// Set up the rollout that starts now; returns the latent noise drawn for it.
    fn start_rollout(&self, agent: &mut AgentState, context: &mut BaselineContext) -> Vec<f32>;
    /// The raw action (as the learner records it) and the environment's action for `obs`
    /// [1, S] with standard-normal noise [1, A] (zeros: the mean action).
    fn act(&self, context: &BaselineContext, obs: &Tensor, noise: &Tensor) -> (Vec<f32>, Vec<f32>);
    /// The belief reported after the final step (None: keep the last one).
    fn final_belief(&self, context: &BaselineContext) -> Option<Belief>;
}

/// The belief a fresh agent reports: PEARL's prior N(0, I); MAML's is empty.
pub fn prior(actor: &dyn BaselineActor) -> Belief {
    let l = actor.z_dim();
    Belief { omega: Vec::new(), mu: vec![0.0; l], logvar: vec![0.0; l] }
}

/// A fresh agent and its context, acting from the stream seeded with `seed`.
pub fn new_agent(actor: &dyn BaselineActor, seed: u64, deterministic: bool) -> (AgentState, BaselineContext) {
    let context = BaselineContext { equal_rollouts: actor.equal_rollouts(), ..Default::default() };
    (AgentState::fresh(0, actor.dims().action_dim, seed, deterministic), context)
}

/// Whether [`step`] would take this step (it changes nothing).
pub fn check(
    actor: &dyn BaselineActor,
    agent: &AgentState,
    context: &BaselineContext,
    request: &StepRequest,
) -> Result<(), ProtocolError> {
    agent.check(request)?;
    context.check(request)?;
    for (field, values) in [("obs", request.acted_on()), ("terminal_obs", request.encoded().map(|e| e.0))] {
        if let Some(values) = values {
            check_vector(field, values, actor.dims().obs_dim)?;
        }
    }
    Ok(())
}

/// One protocol step of one agent. Refused steps leave the agent and its context as they were.
pub fn step(
    actor: &dyn BaselineActor,
    agent: &mut AgentState,
    context: &mut BaselineContext,
    request: &StepRequest,
) -> Result<StepOutcome, ProtocolError> {
    check(actor, agent, context, request)?;
    if let Some((_, _, reward)) = request.encoded() {
        let current = &mut context.current;
        current.obs.extend_from_slice(&context.last_obs);
        current.actions.extend_from_slice(&agent.last_action);
        current.rewards.push(reward);
        agent.steps += 1;
    }
    if request.ends_rollout() {
        agent.rollouts += 1;
        let finished = std::mem::take(&mut context.current);
        context.completed.push(Arc::new(finished));
    }
    let mut latent_noise = Vec::new();
    match request {
        StepRequest::First { .. } | StepRequest::RolloutEnd { .. } => {
            agent.started = true;
            latent_noise = actor.start_rollout(agent, context);
        }
        StepRequest::Ordinary { .. } | StepRequest::Act { .. } => {}
        StepRequest::Final { .. } => {
            agent.finished = true;
            if let Some(belief) = actor.final_belief(context) {
                agent.belief = Some(belief);
            }
        }
    }
    let belief = agent.belief.clone().unwrap_or_else(|| prior(actor));
    let Some(obs) = request.acted_on() else {
        let noise = StepNoise { gumbel: Vec::new(), latent: latent_noise, action: Vec::new() };
        return Ok(StepOutcome { action: None, action_clipped: None, belief, value: None, noise });
    };
    let (raw, clipped, action_noise) = act_on(actor, agent, context, obs);
    // An act-only step acts with the rollout's policy; only the noise stream moves.
    if !request.acts_only() {
        context.last_obs = obs.to_vec();
        agent.last_action.clone_from(&raw);
    }
    let noise = StepNoise { gumbel: Vec::new(), latent: latent_noise, action: action_noise };
    Ok(StepOutcome { action: Some(raw), action_clipped: Some(clipped), belief, value: None, noise })
}

/// The raw and the environment's action for `obs`, drawing A normals from the agent's stream
/// (returned with them).
fn act_on(
    actor: &dyn BaselineActor,
    agent: &mut AgentState,
    context: &BaselineContext,
    obs: &[f32],
) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let dims = actor.dims();
    let action_noise: Vec<f32> = (0..dims.action_dim).map(|_| agent.noise.normal()).collect();
    // As the trainer's sampler scales it: the stream advances in both modes.
    let noise_row = Tensor::from_slice(&action_noise).reshape([1, dims.action_dim as i64])
        * if agent.deterministic { 0.0 } else { 1.0 };
    let obs_row = Tensor::from_slice(obs).reshape([1, dims.obs_dim as i64]);
    let (raw, clipped) = tch::no_grad(|| actor.act(context, &obs_row, &noise_row));
    (raw, clipped, action_noise)
}

impl BaselineActor for MamlPolicy {
    fn dims(&self) -> Dims {
        self.dims
    }

    fn z_dim(&self) -> usize {
        0
    }

    fn equal_rollouts(&self) -> bool {
        true
    }

    /// θ adapted on the rollouts so far (θ itself at the first).
    fn start_rollout(&self, agent: &mut AgentState, context: &mut BaselineContext) -> Vec<f32> {
        if !context.completed.is_empty() {
            let c = &self.config;
            let batch = InnerBatch::new(episodes_of(&context.completed, self), c);
            let adapted = adapt(
                &self.detached_params(),
                &vec![&batch; c.maml.maml_num_grad_updates],
                c.maml.maml_inner_lr,
                false,
            );
            context.adapted = Some(Arc::new(adapted.iter().map(floats).collect()));
        }
        agent.belief = Some(prior(self));
        Vec::new()
    }

    fn act(&self, context: &BaselineContext, obs: &Tensor, noise: &Tensor) -> (Vec<f32>, Vec<f32>) {
        let device = self.device();
        let params = acting_params(self, context);
        let raw = floats(&distribution(&params, &obs.to_device(device)).sample(&noise.to_device(device)));
        let clipped = raw.iter().map(|&a| env_action(a, self.config.maml.maml_action_scale)).collect();
        (raw, clipped)
    }

    fn final_belief(&self, _context: &BaselineContext) -> Option<Belief> {
        None
    }
}

impl BaselineActor for PearlAgent {
    fn dims(&self) -> Dims {
        self.dims
    }

    fn z_dim(&self) -> usize {
        self.config.pearl.pearl_latent_size
    }

    fn equal_rollouts(&self) -> bool {
        false
    }

    /// z drawn from the posterior of the transitions so far: L normals from the stream.
    fn start_rollout(&self, agent: &mut AgentState, context: &mut BaselineContext) -> Vec<f32> {
        let l = self.config.pearl.pearl_latent_size;
        let posterior = tch::no_grad(|| posterior_of(self, context));
        let noise: Vec<f32> = (0..l).map(|_| agent.noise.normal()).collect();
        let z = if agent.deterministic {
            posterior.mean.shallow_clone()
        } else {
            posterior.sample(&Tensor::from_slice(&noise).reshape([1, l as i64]).to_device(self.device()))
        };
        context.z = floats(&z);
        agent.belief = Some(belief_of(&posterior));
        noise
    }

    fn act(&self, context: &BaselineContext, obs: &Tensor, noise: &Tensor) -> (Vec<f32>, Vec<f32>) {
        let device = self.device();
        let z = Tensor::from_slice(&context.z).reshape([1, -1]).to_device(device);
        let action = floats(&self.act(&obs.to_device(device), &z, &noise.to_device(device)).action);
        (action.clone(), action)
    }

    /// The posterior of the whole meta-episode.
    fn final_belief(&self, context: &BaselineContext) -> Option<Belief> {
        Some(belief_of(&tch::no_grad(|| posterior_of(self, context))))
    }
}

impl BaselineModel {
    /// Load and verify a checkpoint of preset `maml` or `pearl`.
    pub fn load(dir: &Path, device: Device) -> Result<(Self, BaselineManifest, String), CheckpointError> {
        match checkpoint::preset_of(dir)?.as_str() {
            MAML_PRESET => crate::maml::load_checkpoint(dir, device).map(|(p, m, s)| (Self::Maml(p), m, s)),
            _ => crate::pearl::load_checkpoint(dir, device).map(|(a, m, s)| (Self::Pearl(a), m, s)),
        }
    }

    pub fn actor(&self) -> &dyn BaselineActor {
        match self {
            Self::Maml(p) => p,
            Self::Pearl(a) => a,
        }
    }

    pub fn config(&self) -> &Config {
        match self {
            Self::Maml(p) => &p.config,
            Self::Pearl(a) => &a.config,
        }
    }
}

/// The parameters a MAML rollout acts with: the adapted ones, or θ.
fn acting_params(policy: &MamlPolicy, context: &BaselineContext) -> Vec<Tensor> {
    let theta = policy.params();
    match &context.adapted {
        None => theta.iter().map(Tensor::detach).collect(),
        Some(adapted) => theta
            .iter()
            .zip(adapted.iter())
            .map(|(p, values)| Tensor::from_slice(values).reshape(p.size()).to_device(policy.device()))
            .collect(),
    }
}

/// The finished rollouts as one batch of equal-length episodes [k, H, ·].
fn episodes_of(rollouts: &[Arc<Rollout>], policy: &MamlPolicy) -> Episodes {
    let (k, h) = (rollouts.len() as i64, rollouts[0].len() as i64);
    let (s, a) = (policy.dims.obs_dim as i64, policy.dims.action_dim as i64);
    let cat = |part: fn(&Rollout) -> &Vec<f32>| -> Vec<f32> {
        rollouts.iter().flat_map(|r| part(r).iter().copied()).collect()
    };
    let device = policy.device();
    Episodes {
        obs: Tensor::from_slice(&cat(|r| &r.obs)).reshape([k, h, s]).to_device(device),
        actions: Tensor::from_slice(&cat(|r| &r.actions)).reshape([k, h, a]).to_device(device),
        rewards: Tensor::from_slice(&cat(|r| &r.rewards)).reshape([k, h]).to_device(device),
    }
}

/// q(z | c) of every transition so far, [1, L] (the prior when there is none).
fn posterior_of(pearl: &PearlAgent, context: &BaselineContext) -> Posterior {
    let mut rows = Vec::new();
    for rollout in context.rollouts() {
        let (s, a) = (pearl.dims.obs_dim, pearl.dims.action_dim);
        for t in 0..rollout.len() {
            rows.extend_from_slice(&rollout.obs[t * s..(t + 1) * s]);
            rows.extend_from_slice(&rollout.actions[t * a..(t + 1) * a]);
            rows.push(rollout.rewards[t]);
        }
    }
    let l = pearl.config.pearl.pearl_latent_size as i64;
    if rows.is_empty() {
        return Posterior::prior(1, l, pearl.device());
    }
    let width = PearlAgent::context_width(pearl.dims) as i64;
    pearl.posterior(&Tensor::from_slice(&rows).reshape([1, -1, width]).to_device(pearl.device()))
}

/// The belief a PEARL agent reports: the posterior's mean and log variance.
fn belief_of(posterior: &Posterior) -> Belief {
    Belief { omega: Vec::new(), mu: floats(&posterior.mean), logvar: floats(&posterior.variance.log()) }
}

fn floats(t: &Tensor) -> Vec<f32> {
    Vec::try_from(t.detach().to_device(Device::Cpu).to_kind(Kind::Float).reshape([-1])).expect("a dense float tensor")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn equal_rollouts_end_exactly_at_the_first_rollouts_length() {
        let (obs, t) = ([0.0f32], [0.0f32]);
        let ordinary = StepRequest::Ordinary { obs: &obs, reward: 0.0 };
        let end = StepRequest::RolloutEnd { obs: &obs, reward: 0.0, terminal_obs: &t };
        let last = StepRequest::Final { reward: 0.0, terminal_obs: &t };
        assert!(rollout_length_rule(3, 2, &ordinary).is_ok());
        assert!(rollout_length_rule(3, 3, &end).is_ok());
        assert!(rollout_length_rule(3, 3, &last).is_ok());
        let field = |r| match r {
            Err(ProtocolError::RolloutLength { field, expected: 3, .. }) => field,
            other => panic!("{other:?}"),
        };
        assert_eq!(field(rollout_length_rule(3, 3, &ordinary)), "episode_start");
        assert_eq!(field(rollout_length_rule(3, 2, &end)), "episode_start");
        assert_eq!(field(rollout_length_rule(3, 4, &last)), "final");
        assert!(rollout_length_rule(3, 1, &StepRequest::First { obs: &obs }).is_ok());
    }
}
