//! The replay thread: the beliefs of posted trajectories (`sdvt_core::protocol::replay`), on
//! each generation's dense copy on the CPU (a replay steps one row at a time; the copy is
//! read-only and shared), else on its own copy of the libtorch weights.

use super::forward::contained;
use crate::errors::{ApiError, Code};
use crate::metrics::METRICS;
use crate::models::ModelMeta;
use sdvt_core::protocol::{self, Belief, StepModel, StepRecord};
use sdvt_core::SdvtModel;
use std::collections::HashMap;
use std::sync::mpsc;
use std::sync::{Arc, Weak};
use tokio::sync::oneshot;

pub(super) struct ComposeJob {
    pub(super) model: Arc<ModelMeta>,
    pub(super) records: Vec<StepRecord>,
    pub(super) seed: u64,
    /// `steps` (gRPC) or `trajectory` (REST): how errors name the offending record.
    pub(super) field: &'static str,
    pub(super) reply: oneshot::Sender<Result<Vec<Belief>, ApiError>>,
}

pub(super) enum ReplayJob {
    Install { meta: Weak<ModelMeta>, key: u64, model: Box<dyn StepModel + Send> },
    Compose(ComposeJob),
}

/// An independent copy of a model's weights (for the replay thread).
pub(super) fn copy_model(src: &SdvtModel) -> Result<SdvtModel, ApiError> {
    let mut model = SdvtModel::new(&src.config, src.dims, src.device(), 0);
    model.vs.copy(&src.vs).map_err(|e| ApiError::internal(format!("copying weights: {e}")))?;
    model.policy.set_normalisers(src.policy.normalisers().clone());
    Ok(model)
}

/// Records replayed between two checks that the client of a composition still waits.
const COMPOSE_CHUNK: usize = 256;

/// The beliefs of a composition, or an error naming the first record whose belief is not finite.
fn finite_beliefs(beliefs: Vec<Belief>, field: &str) -> Result<Vec<Belief>, ApiError> {
    match beliefs.iter().position(|b| !b.is_finite()) {
        Some(i) => Err(ApiError::internal(format!("the model's belief after {field}[{i}] is not finite"))
            .with_field(format!("{field}[{i}]"))),
        None => Ok(beliefs),
    }
}

pub(super) fn replay_loop(rx: mpsc::Receiver<ReplayJob>, threads: i32) {
    tch::set_num_threads(threads);
    let mut models: HashMap<u64, (Weak<ModelMeta>, Box<dyn StepModel + Send>)> = HashMap::new();
    while let Ok(job) = rx.recv() {
        models.retain(|_, (meta, _)| meta.strong_count() > 0);
        match job {
            ReplayJob::Install { meta, key, model } => {
                models.insert(key, (meta, model));
            }
            ReplayJob::Compose(job) => {
                // A request whose client has gone (cancelled, past its deadline) is not
                // computed, and one that goes mid-way stops at the next chunk, so abandoned
                // work never holds up the compositions queued behind it.
                let client_waits = |i: usize| !i.is_multiple_of(COMPOSE_CHUNK) || !job.reply.is_closed();
                let result = match models.get(&job.model.key) {
                    None => Err(ApiError::new(Code::Internal, "the model's replay copy is missing")),
                    Some((_, model)) => contained("a composition", || {
                        protocol::replay_while(model.as_ref(), &job.records, job.seed, client_waits)
                            .map_err(|(i, e)| ApiError::protocol(&e, &format!("{}[{i}]", job.field)))
                    })
                    .unwrap_or_else(|()| Err(ApiError::internal("computing the composition failed"))),
                };
                match result {
                    Ok(None) => {
                        METRICS.compositions_cancelled_total.inc();
                    }
                    Ok(Some(beliefs)) => {
                        let _ = job.reply.send(finite_beliefs(beliefs, job.field));
                    }
                    Err(e) => {
                        let _ = job.reply.send(Err(e));
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn belief(value: f32) -> Belief {
        Belief { mu: vec![value], logvar: vec![0.0], omega: vec![1.0] }
    }

    #[test]
    fn a_non_finite_belief_is_refused_naming_its_record() {
        assert_eq!(finite_beliefs(vec![belief(0.5), belief(1.0)], "steps").unwrap().len(), 2);
        let err = finite_beliefs(vec![belief(0.5), belief(f32::NAN), belief(f32::INFINITY)], "trajectory").unwrap_err();
        assert_eq!(err.field.as_deref(), Some("trajectory[1]"), "{err:?}");
        assert!(err.message.contains("after trajectory[1]"), "{err:?}");
    }
}
