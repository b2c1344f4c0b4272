//! The step protocol (docs/design.md, "Step protocol"), one definition used by the trainer and the server.
//!
//! One call per environment step, no wasted action:
//! 1. First: `obs = s_0, episode_start`: nothing is encoded; act on the prior belief at [s_0, 0].
//! 2. Ordinary: `obs = s_t, reward = r_t`: encode (a_{t-1}, [s_t, 0], r_t), act on [s_t, 0].
//! 3. Rollout end: `obs = s'_0, reward = r_H, terminal_obs = s_H, episode_start`: encode
//!    (a_{H-1}, [s_H, 1], r_H), keep the hidden state, act on [s'_0, 0].
//! 4. Final: `reward = r_H, terminal_obs = s_H, final`: encode the last transition, return the
//!    final belief and no action.
//! 5. Act only: `obs = s, act_only`: encode nothing and keep every state but the noise stream;
//!    act on [s, 0] from the current hidden state (harnesses that give no reward while acting).
//!
//! A rollout end may say `terminal_obs_missing` instead of carrying s_H (environments whose
//! autoreset drops it): s'_0 is encoded in its place, with the rollout-end flag.
//!
//! Every step consumes the same amount of noise from the agent's own stream (K Gumbel, L and A
//! normals), so a row's result never depends on the rest of its batch.

mod models;

use models::output;
pub use models::{DenseModel, PackedRows, StepModel, StepShape, WithHelper};

use crate::noise::{NoiseStream, StepNoise};
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ProtocolError {
    #[error("`{field}` is required on {kind} steps")]
    MissingField { field: &'static str, kind: &'static str },
    #[error("`{field}` must not be set on {kind} steps")]
    UnexpectedField { field: &'static str, kind: &'static str },
    #[error("`{field}` has {got} values, the model expects {expected}")]
    WrongLength { field: &'static str, expected: usize, got: usize },
    #[error("`{field}` contains NaN or infinity")]
    NonFinite { field: &'static str },
    #[error("the meta-episode already ended with a final step")]
    Finished,
    #[error(
        "an act-only step needs a started meta-episode: send the first step (`episode_start`, obs = s_0) before it"
    )]
    ActBeforeStart,
    #[error("MAML adapts on rollouts of one length: this session's first rollout had {expected} steps, so `{field}` must be set on the step that brings this one to {expected} (it would have {got})")]
    RolloutLength { field: &'static str, expected: usize, got: usize },
}

impl ProtocolError {
    /// The request field the error is about (REST error bodies name it).
    pub fn field(&self) -> Option<&'static str> {
        match self {
            ProtocolError::MissingField { field, .. }
            | ProtocolError::UnexpectedField { field, .. }
            | ProtocolError::WrongLength { field, .. }
            | ProtocolError::NonFinite { field }
            | ProtocolError::RolloutLength { field, .. } => Some(field),
            ProtocolError::ActBeforeStart => Some("act_only"),
            ProtocolError::Finished => None,
        }
    }
}

/// One stored or posted step (MCAP files, `POST /v1/compositions`): what the client sent and
/// the raw action it took.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StepRecord {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub obs: Option<Vec<f32>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reward: Option<f32>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub terminal_obs: Option<Vec<f32>>,
    #[serde(default)]
    pub episode_start: bool,
    #[serde(default, rename = "final")]
    pub final_step: bool,
    /// An act-only step (encodes nothing).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub act_only: bool,
    /// A rollout end without s_H (s'_0 encoded in its place).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub terminal_obs_missing: bool,
    /// The unclipped action taken after this step (absent on the final step).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub action: Option<Vec<f32>>,
}

impl StepRecord {
    /// The step's fields, as a live step would carry them.
    pub fn fields(&self) -> StepFields<'_> {
        StepFields {
            obs: self.obs.as_deref(),
            reward: self.reward,
            terminal_obs: self.terminal_obs.as_deref(),
            episode_start: self.episode_start,
            final_step: self.final_step,
            act_only: self.act_only,
            terminal_obs_missing: self.terminal_obs_missing,
        }
    }
}

/// The fields of a step as a client sends them (gRPC, REST, a stored record), before
/// [`StepRequest::from_fields`] classifies and checks them.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct StepFields<'a> {
    pub obs: Option<&'a [f32]>,
    pub reward: Option<f32>,
    pub terminal_obs: Option<&'a [f32]>,
    pub episode_start: bool,
    pub final_step: bool,
    pub act_only: bool,
    pub terminal_obs_missing: bool,
}

/// A validated step of one of the five kinds (docs/design.md, "Step protocol"), holding its
/// vectors as `V`: [`StepRequest`] borrows them for one forward pass, [`OwnedStep`] owns them
/// while the step waits for its batch. A rollout end whose terminal observation was missing
/// carries s'_0 as `terminal_obs`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Step<V> {
    First { obs: V },
    Ordinary { obs: V, reward: f32 },
    RolloutEnd { obs: V, reward: f32, terminal_obs: V },
    Final { reward: f32, terminal_obs: V },
    Act { obs: V },
}

/// A validated step borrowing its vectors.
pub type StepRequest<'a> = Step<&'a [f32]>;

/// A validated step owning its vectors.
pub type OwnedStep = Step<Vec<f32>>;

impl OwnedStep {
    /// The step, borrowed for a forward pass.
    pub fn as_request(&self) -> StepRequest<'_> {
        match self {
            Step::First { obs } => Step::First { obs },
            Step::Ordinary { obs, reward } => Step::Ordinary { obs, reward: *reward },
            Step::RolloutEnd { obs, reward, terminal_obs } => Step::RolloutEnd { obs, reward: *reward, terminal_obs },
            Step::Final { reward, terminal_obs } => Step::Final { reward: *reward, terminal_obs },
            Step::Act { obs } => Step::Act { obs },
        }
    }
}

/// The five kinds, while a step's flags are being classified.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum StepKind {
    First,
    Ordinary,
    RolloutEnd,
    Final,
    Act,
}

impl StepKind {
    /// The kind a step's flags say, for an agent that has (or has not yet) started.
    fn of(started: bool, fields: &StepFields) -> Self {
        match (fields.act_only, started, fields.final_step, fields.episode_start) {
            (true, ..) => StepKind::Act,
            (false, false, _, _) => StepKind::First,
            (false, true, true, _) => StepKind::Final,
            (false, true, false, true) => StepKind::RolloutEnd,
            (false, true, false, false) => StepKind::Ordinary,
        }
    }

    /// Its name in error messages.
    fn name(self) -> &'static str {
        match self {
            StepKind::First => "first",
            StepKind::Ordinary => "ordinary",
            StepKind::RolloutEnd => "rollout-end",
            StepKind::Final => "final",
            StepKind::Act => "act-only",
        }
    }
}

impl<'a> StepRequest<'a> {
    /// Classify and validate the fields of a step for an agent that has (or has not yet) started.
    pub fn from_fields(fields: StepFields<'a>, started: bool, obs_dim: usize) -> Result<Self, ProtocolError> {
        let StepFields { obs, reward, terminal_obs, episode_start, final_step, act_only: _, terminal_obs_missing } =
            fields;
        let step_kind = StepKind::of(started, &fields);
        let kind = step_kind.name();
        let require =
            |present: bool, field| if present { Ok(()) } else { Err(ProtocolError::MissingField { field, kind }) };
        let forbid =
            |present: bool, field| if present { Err(ProtocolError::UnexpectedField { field, kind }) } else { Ok(()) };
        if step_kind != StepKind::RolloutEnd {
            forbid(terminal_obs_missing, "terminal_obs_missing")?;
        }
        match step_kind {
            StepKind::First => {
                require(episode_start, "episode_start")?;
                forbid(final_step, "final")?;
                forbid(reward.is_some(), "reward")?;
                forbid(terminal_obs.is_some(), "terminal_obs")?;
            }
            StepKind::Final => {
                forbid(episode_start, "episode_start")?;
                forbid(obs.is_some(), "obs")?;
                require(reward.is_some(), "reward")?;
                require(terminal_obs.is_some(), "terminal_obs")?;
            }
            StepKind::RolloutEnd => {
                require(reward.is_some(), "reward")?;
                if terminal_obs_missing {
                    forbid(terminal_obs.is_some(), "terminal_obs")?;
                } else {
                    require(terminal_obs.is_some(), "terminal_obs")?;
                }
            }
            StepKind::Ordinary => {
                require(reward.is_some(), "reward")?;
                forbid(terminal_obs.is_some(), "terminal_obs")?;
            }
            StepKind::Act => {
                forbid(episode_start, "episode_start")?;
                forbid(final_step, "final")?;
                forbid(reward.is_some(), "reward")?;
                forbid(terminal_obs.is_some(), "terminal_obs")?;
            }
        }
        if step_kind != StepKind::Final {
            require(obs.is_some(), "obs")?;
        }
        for (field, values) in [("obs", obs), ("terminal_obs", terminal_obs)] {
            if let Some(values) = values {
                check_vector(field, values, obs_dim)?;
            }
        }
        if reward.is_some_and(|r| !r.is_finite()) {
            return Err(ProtocolError::NonFinite { field: "reward" });
        }
        let (reward, obs_or_empty) = (reward.unwrap_or(0.0), obs.unwrap_or(&[]));
        // A missing s_H is replaced by s'_0 (docs/design.md, "Step protocol").
        let terminal = if terminal_obs_missing { obs_or_empty } else { terminal_obs.unwrap_or(&[]) };
        Ok(Self::of_kind(step_kind, obs_or_empty, reward, terminal))
    }

    /// The step of `kind` from its parts (those the kind has none of are ignored).
    fn of_kind(kind: StepKind, obs: &'a [f32], reward: f32, terminal_obs: &'a [f32]) -> Self {
        match kind {
            StepKind::First => StepRequest::First { obs },
            StepKind::Ordinary => StepRequest::Ordinary { obs, reward },
            StepKind::RolloutEnd => StepRequest::RolloutEnd { obs, reward, terminal_obs },
            StepKind::Final => StepRequest::Final { reward, terminal_obs },
            StepKind::Act => StepRequest::Act { obs },
        }
    }

    /// The step with its vectors copied, to keep past this borrow.
    pub fn to_owned_step(&self) -> OwnedStep {
        match *self {
            Step::First { obs } => Step::First { obs: obs.to_vec() },
            Step::Ordinary { obs, reward } => Step::Ordinary { obs: obs.to_vec(), reward },
            Step::RolloutEnd { obs, reward, terminal_obs } => {
                Step::RolloutEnd { obs: obs.to_vec(), reward, terminal_obs: terminal_obs.to_vec() }
            }
            Step::Final { reward, terminal_obs } => Step::Final { reward, terminal_obs: terminal_obs.to_vec() },
            Step::Act { obs } => Step::Act { obs: obs.to_vec() },
        }
    }

    pub fn from_record(record: &'a StepRecord, started: bool, obs_dim: usize) -> Result<Self, ProtocolError> {
        Self::from_fields(record.fields(), started, obs_dim)
    }

    /// Whether the step only acts (advancing nothing but the noise stream).
    pub fn acts_only(&self) -> bool {
        matches!(self, StepRequest::Act { .. })
    }

    /// Whether the step ends a rollout (rollout-end and final steps).
    pub fn ends_rollout(&self) -> bool {
        matches!(self, StepRequest::RolloutEnd { .. } | StepRequest::Final { .. })
    }

    /// The transition this step encodes: (observation, rollout-end flag, reward), if any.
    pub(crate) fn encoded(&self) -> Option<(&'a [f32], f32, f32)> {
        match *self {
            StepRequest::First { .. } | StepRequest::Act { .. } => None,
            StepRequest::Ordinary { obs, reward } => Some((obs, 0.0, reward)),
            StepRequest::RolloutEnd { reward, terminal_obs, .. } | StepRequest::Final { reward, terminal_obs } => {
                Some((terminal_obs, 1.0, reward))
            }
        }
    }

    /// The observation the policy acts on, if it acts.
    pub fn acted_on(&self) -> Option<&'a [f32]> {
        match *self {
            StepRequest::First { obs }
            | StepRequest::Ordinary { obs, .. }
            | StepRequest::RolloutEnd { obs, .. }
            | StepRequest::Act { obs } => Some(obs),
            StepRequest::Final { .. } => None,
        }
    }
}

/// Check a vector's length and that it is finite.
pub fn check_vector(field: &'static str, values: &[f32], expected: usize) -> Result<(), ProtocolError> {
    if values.len() != expected {
        return Err(ProtocolError::WrongLength { field, expected, got: values.len() });
    }
    if values.iter().any(|v| !v.is_finite()) {
        return Err(ProtocolError::NonFinite { field });
    }
    Ok(())
}

/// The belief handed to the policy and to clients: omega (K), mu (L), logvar (L).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Belief {
    pub omega: Vec<f32>,
    pub mu: Vec<f32>,
    pub logvar: Vec<f32>,
}

impl Belief {
    /// Every value is finite.
    pub fn is_finite(&self) -> bool {
        all_finite(&self.omega) && all_finite(&self.mu) && all_finite(&self.logvar)
    }
}

fn all_finite(values: &[f32]) -> bool {
    values.iter().all(|v| v.is_finite())
}

/// Everything one agent (a session, or an environment slot of the trainer) carries between steps.
#[derive(Debug, Clone)]
pub struct AgentState {
    pub hidden: Vec<f32>,
    /// The last raw (unclipped) action, encoded with the next transition.
    pub last_action: Vec<f32>,
    /// The cached belief of the last step (recomputing it would draw new noise).
    pub belief: Option<Belief>,
    /// Transitions encoded so far.
    pub steps: u64,
    /// Rollout ends seen so far (rollout-end and final steps).
    pub rollouts: u64,
    pub started: bool,
    pub finished: bool,
    /// Act with the policy mean instead of sampling (the belief still uses the stream).
    pub deterministic: bool,
    pub noise: NoiseStream,
}

impl AgentState {
    /// The hidden state, the last action and the cached belief are finite: what a server
    /// checks before keeping a step's new state.
    pub fn is_finite(&self) -> bool {
        all_finite(&self.hidden) && all_finite(&self.last_action) && self.belief.as_ref().is_none_or(Belief::is_finite)
    }

    pub fn new<M: StepModel + ?Sized>(model: &M, seed: u64, deterministic: bool) -> Self {
        let shape = model.shape();
        Self::fresh(shape.hidden_size, shape.action_dim, seed, deterministic)
    }

    /// A fresh agent of these widths (MAML and PEARL agents have no hidden state: width 0).
    pub fn fresh(hidden_size: usize, action_dim: usize, seed: u64, deterministic: bool) -> Self {
        Self {
            hidden: vec![0.0; hidden_size],
            last_action: vec![0.0; action_dim],
            belief: None,
            steps: 0,
            rollouts: 0,
            started: false,
            finished: false,
            deterministic,
            noise: NoiseStream::new(seed),
        }
    }

    /// Validate a step for this agent without changing it.
    pub fn check(&self, request: &StepRequest) -> Result<(), ProtocolError> {
        if self.finished {
            return Err(ProtocolError::Finished);
        }
        let first = matches!(request, StepRequest::First { .. });
        match (self.started, first) {
            (false, false) if request.acts_only() => Err(ProtocolError::ActBeforeStart),
            (false, false) => Err(ProtocolError::MissingField { field: "episode_start", kind: "first" }),
            (true, true) => Err(ProtocolError::MissingField { field: "terminal_obs", kind: "rollout-end" }),
            _ => Ok(()),
        }
    }
}

/// What one step returns to its caller.
#[derive(Debug, Clone, PartialEq)]
pub struct StepOutcome {
    /// The raw action a_t (None on the final step).
    pub action: Option<Vec<f32>>,
    /// The action clipped to [-1, 1], to send to the environment.
    pub action_clipped: Option<Vec<f32>>,
    pub belief: Belief,
    /// V(s_t, b_t), when asked for.
    pub value: Option<f32>,
    /// The noise this step consumed (replays and tests).
    pub noise: StepNoise,
}

impl StepOutcome {
    /// The actions, the belief and the value (when present) are finite.
    pub fn is_finite(&self) -> bool {
        self.action.as_deref().is_none_or(all_finite)
            && self.action_clipped.as_deref().is_none_or(all_finite)
            && self.belief.is_finite()
            && self.value.is_none_or(f32::is_finite)
    }

    /// The raw action (if any) and the belief as bits: what two runs of a step must agree on
    /// to be the same replay (docs/serving.md, "Determinism").
    pub fn value_bits(&self) -> Vec<u32> {
        let b = &self.belief;
        let values = self.action.iter().flatten().chain(&b.omega).chain(&b.mu).chain(&b.logvar);
        values.map(|v| v.to_bits()).collect()
    }
}

/// Run one protocol step for a batch of agents in one forward pass. All requests are checked
/// first; on an error nothing changes. `with_value` also computes V(s_t, b_t) (training).
pub fn step<M: StepModel + ?Sized>(
    model: &M,
    agents: &mut [&mut AgentState],
    requests: &[StepRequest],
    with_value: bool,
) -> Result<Vec<StepOutcome>, (usize, ProtocolError)> {
    assert_eq!(agents.len(), requests.len(), "one request per agent");
    for (i, (agent, request)) in agents.iter().zip(requests).enumerate() {
        agent.check(request).map_err(|e| (i, e))?;
    }
    if agents.is_empty() {
        return Ok(Vec::new());
    }
    let shape = model.shape();
    let (k, l, a) = (shape.num_subtasks, shape.latent_dim, shape.action_dim);
    let noise: Vec<StepNoise> = agents.iter_mut().map(|agent| agent.noise.step_noise(k, l, a)).collect();

    let n = agents.len();
    let mut data = Vec::with_capacity(n * shape.input_widths().iter().sum::<usize>());
    let push_state = |data: &mut Vec<f32>, state: Option<(&[f32], f32)>| match state {
        Some((obs, flag)) => {
            data.extend_from_slice(obs);
            data.push(flag);
        }
        None => data.extend(std::iter::repeat_n(0.0, shape.obs_dim + 1)),
    };
    for ((agent, request), noise) in agents.iter().zip(requests).zip(&noise) {
        let encoded = request.encoded();
        data.extend_from_slice(&agent.hidden);
        data.extend_from_slice(&agent.last_action);
        push_state(&mut data, encoded.map(|(obs, flag, _)| (obs, flag)));
        data.push(encoded.map_or(0.0, |e| e.2));
        data.extend_from_slice(&noise.gumbel);
        data.extend_from_slice(&noise.latent);
        data.extend_from_slice(&noise.action);
        push_state(&mut data, request.acted_on().map(|obs| (obs, 0.0)));
    }
    let input = PackedRows {
        shape,
        data,
        rows: n,
        encodes: requests.iter().map(|r| r.encoded().is_some()).collect(),
        deterministic: agents.iter().map(|agent| agent.deterministic).collect(),
        with_value,
    };
    let flat = model.forward_rows(&input);

    // Row i's outputs, split into the groups of `output_widths`.
    let output_widths = shape.output_widths(with_value);
    let row_width: usize = output_widths.iter().sum();
    let group = |i: usize, g: usize| {
        let start = i * row_width + output_widths[..g].iter().sum::<usize>();
        &flat[start..start + output_widths[g]]
    };

    let mut results = Vec::with_capacity(agents.len());
    for (i, ((agent, request), noise)) in agents.iter_mut().zip(requests).zip(noise).enumerate() {
        let belief = Belief {
            omega: group(i, output::OMEGA).to_vec(),
            mu: group(i, output::MU).to_vec(),
            logvar: group(i, output::LOGVAR).to_vec(),
        };
        let acts = request.acted_on().is_some();
        // An act-only step has drawn its noise; nothing else of the agent moves.
        if !request.acts_only() {
            agent.hidden.copy_from_slice(group(i, output::HIDDEN));
            agent.belief = Some(belief.clone());
            agent.started = true;
            if request.encoded().is_some() {
                agent.steps += 1;
            }
            if request.ends_rollout() {
                agent.rollouts += 1;
            }
            if acts {
                agent.last_action.copy_from_slice(group(i, output::ACTION));
            } else {
                agent.finished = true;
            }
        }
        results.push(StepOutcome {
            action: acts.then(|| group(i, output::ACTION).to_vec()),
            action_clipped: acts.then(|| group(i, output::ACTION_CLIPPED).to_vec()),
            belief,
            value: with_value.then(|| group(i, output::VALUE)[0]),
            noise,
        });
    }
    Ok(results)
}

/// Recompute the beliefs of a recorded trajectory (one meta-episode), with the recorded raw
/// actions in place of the policy's own. Returns one belief per record.
pub fn replay<M: StepModel + ?Sized>(
    model: &M,
    records: &[StepRecord],
    seed: u64,
) -> Result<Vec<Belief>, (usize, ProtocolError)> {
    replay_while(model, records, seed, |_| true).map(|beliefs| beliefs.expect("never stopped"))
}

/// [`replay`], asking `go_on(i)` before record `i`; `Ok(None)` once it says no (a server
/// stops the work of a request whose client has gone).
pub fn replay_while<M: StepModel + ?Sized>(
    model: &M,
    records: &[StepRecord],
    seed: u64,
    mut go_on: impl FnMut(usize) -> bool,
) -> Result<Option<Vec<Belief>>, (usize, ProtocolError)> {
    let shape = model.shape();
    let mut agent = AgentState::new(model, seed, true);
    let mut beliefs = Vec::with_capacity(records.len());
    for (i, record) in records.iter().enumerate() {
        if !go_on(i) {
            return Ok(None);
        }
        let request = StepRequest::from_record(record, agent.started, shape.obs_dim).map_err(|e| (i, e))?;
        let acts = request.acted_on().is_some();
        match (&record.action, acts) {
            (Some(action), true) => check_vector("action", action, shape.action_dim).map_err(|e| (i, e))?,
            (None, true) => return Err((i, ProtocolError::MissingField { field: "action", kind: "recorded" })),
            (Some(_), false) => return Err((i, ProtocolError::UnexpectedField { field: "action", kind: "final" })),
            (None, false) => {}
        }
        let outcome = step(model, &mut [&mut agent], &[request], false).map_err(|(_, e)| (i, e))?;
        // The recorded action is the one encoded next, unless the step only acted.
        if let (Some(action), false) = (&record.action, request.acts_only()) {
            agent.last_action.clone_from(action);
        }
        beliefs.extend(outcome.into_iter().map(|o| o.belief));
    }
    Ok(Some(beliefs))
}
