//! Request validation that happens before anything is queued, so one bad request never
//! reaches (or delays) a batch: the session's epoch, in-flight flag and sequence number, then
//! the step's fields through the core's `StepRequest::from_fields` and `AgentState::check`,
//! then their ranges (docs/serving.md, "Numeric ranges"). A step that passes becomes a
//! [`ValidStep`], which the engine runs without checking it again. A step arrives as a
//! [`Step`], the one type gRPC, REST and this check share (with [`integer`], how request bodies
//! read their integer fields).

use crate::errors::ApiError;
use crate::sessions::Session;
use sdvt_core::protocol::{OwnedStep, ProtocolError, StepFields, StepRecord, StepRequest};
use serde::Deserialize;

/// The largest magnitudes a step may carry. Far above any simulator's observations and
/// rewards, and far enough below `f32::MAX` that the networks' first layers (a few hundred
/// inputs of weights below 1) cannot overflow to infinity (docs/serving.md, "Numeric ranges").
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct InputLimits {
    pub max_abs_obs: f32,
    pub max_abs_reward: f32,
    /// Most step records in one composition request.
    pub max_trajectory_steps: usize,
}

impl InputLimits {
    pub const DEFAULT_MAX_ABS: f32 = 1e6;
    /// A meta-episode of the paper's protocol has at most n_roll x H = 10 x 500 = 5,000 records;
    /// 20,000 leave room for longer ones while bounding the replay thread's work per request.
    pub const DEFAULT_MAX_TRAJECTORY_STEPS: usize = 20_000;

    /// Each observation value and the reward within their bounds; `prefix` locates a record
    /// (`trajectory[3].`), empty for steps. Errors name the field and the index.
    pub fn check(
        &self,
        obs: Option<&[f32]>,
        reward: Option<f32>,
        terminal_obs: Option<&[f32]>,
        prefix: &str,
    ) -> Result<(), ApiError> {
        for (field, values) in [("obs", obs), ("terminal_obs", terminal_obs)] {
            let outside = values.and_then(|v| v.iter().position(|x| x.abs() > self.max_abs_obs));
            if let Some(i) = outside {
                let value = values.map_or(0.0, |v| v[i]);
                return Err(ApiError::invalid(
                    format!("{prefix}{field}[{i}]"),
                    format!(
                        "{prefix}{field}[{i}] = {value:e} is outside [-{m:e}, {m:e}] (the server's --max-abs-obs)",
                        m = self.max_abs_obs
                    ),
                ));
            }
        }
        match reward {
            Some(r) if r.abs() > self.max_abs_reward => Err(ApiError::invalid(
                format!("{prefix}reward"),
                format!(
                    "{prefix}reward = {r:e} is outside [-{m:e}, {m:e}] (the server's --max-abs-reward)",
                    m = self.max_abs_reward
                ),
            )),
            _ => Ok(()),
        }
    }

    /// The trajectory's length, then [`Self::check`] for every record (`field` names the list).
    pub fn check_records(&self, records: &[StepRecord], field: &str) -> Result<(), ApiError> {
        if records.len() > self.max_trajectory_steps {
            return Err(ApiError::invalid(
                field,
                format!(
                    "`{field}` holds {} step records, more than the server's --max-trajectory-steps ({})",
                    records.len(),
                    self.max_trajectory_steps
                ),
            ));
        }
        for (i, r) in records.iter().enumerate() {
            self.check(r.obs.as_deref(), r.reward, r.terminal_obs.as_deref(), &format!("{field}[{i}]."))?;
        }
        Ok(())
    }
}

impl Default for InputLimits {
    fn default() -> Self {
        Self {
            max_abs_obs: Self::DEFAULT_MAX_ABS,
            max_abs_reward: Self::DEFAULT_MAX_ABS,
            max_trajectory_steps: Self::DEFAULT_MAX_TRAJECTORY_STEPS,
        }
    }
}

/// One step as a transport received it, the one type of both: gRPC builds it from a
/// `StepRequest` (an empty repeated field is absent), REST deserialises its JSON body into it
/// (`openapi.yaml`, `StepRequest`), and [`check_step`] turns it into a [`ValidStep`].
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Step {
    #[serde(deserialize_with = "integer")]
    pub epoch: u64,
    #[serde(deserialize_with = "integer")]
    pub seq: u64,
    pub obs: Option<Vec<f32>>,
    pub reward: Option<f32>,
    pub terminal_obs: Option<Vec<f32>>,
    #[serde(default)]
    pub episode_start: bool,
    #[serde(default, rename = "final")]
    pub final_step: bool,
    #[serde(default)]
    pub act_only: bool,
    #[serde(default)]
    pub terminal_obs_missing: bool,
}

impl Step {
    /// The protocol's fields of this step.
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

/// A non-negative integer field of a JSON body. JSON Schema counts `7.0` as an integer
/// (openapi.yaml says `type: integer`), so an integral number written with a fraction is taken
/// too.
pub fn integer<'de, D: serde::Deserializer<'de>, T: TryFrom<u64>>(deserializer: D) -> Result<T, D::Error> {
    use serde::de::Error;
    let number = serde_json::Number::deserialize(deserializer)?;
    let value = match (number.as_u64(), number.as_f64()) {
        (Some(value), _) => Some(value),
        // 2^64 is the first float above u64::MAX.
        (None, Some(f)) if f >= 0.0 && f.fract() == 0.0 && f < 18_446_744_073_709_551_616.0 => Some(f as u64),
        _ => None,
    };
    value
        .and_then(|v| T::try_from(v).ok())
        .ok_or_else(|| D::Error::custom(format!("expected a non-negative integer in range, got {number}")))
}

/// A step [`check_step`] accepted for its session's agent: classified, its vectors of the
/// model's width, its values finite and in range. Only `check_step` makes one, and the session
/// is in flight until the step ends, so the agent it was checked against is the one it steps.
#[derive(Debug, Clone, PartialEq)]
pub struct ValidStep(OwnedStep);

impl ValidStep {
    /// The core's request for this step, borrowed for one forward pass.
    pub fn request(&self) -> StepRequest<'_> {
        self.0.as_request()
    }

    /// The first value of the observation acted on (the forward-failure test hook keys on it).
    pub fn first_obs(&self) -> Option<f32> {
        self.request().acted_on().and_then(|obs| obs.first().copied())
    }
}

/// Check a step against its session. Order: epoch, a step in flight, sequence number, a
/// finished meta-episode, then the fields, then their ranges.
pub fn check_step(session: &Session, step: Step, limits: &InputLimits) -> Result<ValidStep, ApiError> {
    let (id, epoch, seq) = (&session.id, step.epoch, step.seq);
    if epoch == 0 {
        return Err(ApiError::invalid(
            "epoch",
            "`epoch` is required (CreateSession and RestoreSession return it; sessions start at 1)",
        ));
    }
    if epoch < session.epoch {
        return Err(ApiError::precondition(
            "epoch",
            format!("stale epoch {epoch}: session `{id}` was restored and is at epoch {}", session.epoch),
        ));
    }
    if epoch > session.epoch {
        return Err(ApiError::precondition(
            "epoch",
            format!("epoch {epoch} is ahead of session `{id}`, which is at epoch {}", session.epoch),
        ));
    }
    if session.in_flight {
        return Err(ApiError::precondition(
            "seq",
            format!(
                "another step of session `{id}` (seq {}) is in flight; send seq {} after its response",
                session.next_seq,
                session.next_seq.saturating_add(1)
            ),
        ));
    }
    if seq != session.next_seq {
        let what = if seq < session.next_seq { "a duplicate" } else { "out of order" };
        return Err(ApiError::precondition(
            "seq",
            format!("seq {seq} is {what}: session `{id}` expects seq {}", session.next_seq),
        ));
    }
    if session.agent.finished {
        return Err(ApiError::protocol(&ProtocolError::Finished, ""));
    }
    let request = StepRequest::from_fields(step.fields(), session.agent.started, session.model.meta.dims.obs_dim)
        .map_err(|e| ApiError::protocol(&e, ""))?;
    session.agent.check(&request).map_err(|e| ApiError::protocol(&e, ""))?;
    if let Some(context) = &session.baseline {
        context.check(&request).map_err(|e| ApiError::protocol(&e, ""))?;
    }
    limits.check(step.obs.as_deref(), step.reward, step.terminal_obs.as_deref(), "")?;
    Ok(ValidStep(request.to_owned_step()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn values() -> impl Strategy<Value = Option<Vec<f32>>> {
        proptest::option::of(proptest::collection::vec(-2e6f32..2e6f32, 0..8))
    }

    proptest! {
        // Refused exactly when a value is beyond its bound, naming the first such value in the
        // order obs, terminal_obs, reward.
        #[test]
        fn ranges_refuse_exactly_the_values_beyond_them_and_name_the_first(
            obs in values(),
            terminal_obs in values(),
            reward in proptest::option::of(-2e6f32..2e6f32),
            bound in 1f32..1.5e6,
        ) {
            let limits = InputLimits { max_abs_obs: bound, max_abs_reward: bound, ..InputLimits::default() };
            let first_outside = |field: &str, values: &Option<Vec<f32>>| {
                values.as_ref()?.iter().position(|x| x.abs() > bound).map(|i| format!("{field}[{i}]"))
            };
            let expected = first_outside("obs", &obs)
                .or_else(|| first_outside("terminal_obs", &terminal_obs))
                .or_else(|| reward.filter(|r| r.abs() > bound).map(|_| "reward".to_string()));
            let result = limits.check(obs.as_deref(), reward, terminal_obs.as_deref(), "");
            prop_assert_eq!(result.err().and_then(|e| e.field), expected);
        }
    }
}
