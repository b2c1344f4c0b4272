//! Request validation that happens before anything is queued, so one bad request never
//! reaches (or delays) a batch: the session's epoch, in-flight flag and sequence number, then
//! the step's fields through the core's `StepRequest::from_fields` and `AgentState::check`.

use crate::errors::ApiError;
use crate::sessions::Session;
use sdvt_core::protocol::{ProtocolError, StepRequest};

/// The fields of one step, owned (they travel to the inference thread).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct StepInput {
    pub obs: Option<Vec<f32>>,
    pub reward: Option<f32>,
    pub terminal_obs: Option<Vec<f32>>,
    pub episode_start: bool,
    pub final_step: bool,
}

impl StepInput {
    /// Classify and check the fields for an agent that has (or has not) started.
    pub fn request(&self, started: bool, obs_dim: usize) -> Result<StepRequest<'_>, ProtocolError> {
        StepRequest::from_fields(
            self.obs.as_deref(),
            self.reward,
            self.terminal_obs.as_deref(),
            self.episode_start,
            self.final_step,
            started,
            obs_dim,
        )
    }
}

/// Check a step against its session. Order: epoch, a step in flight, sequence number, a
/// finished meta-episode, then the fields.
pub fn check_step(session: &Session, epoch: u64, seq: u64, input: &StepInput) -> Result<(), ApiError> {
    let id = &session.id;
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
    let request = input
        .request(session.agent.started, session.model.meta.dims.obs_dim)
        .map_err(|e| ApiError::protocol(&e, ""))?;
    session.agent.check(&request).map_err(|e| ApiError::protocol(&e, ""))
}
