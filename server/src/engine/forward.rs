//! One forward pass for a group of steps of one model generation, with a panicking pass
//! contained to its group (docs/serving.md, "Failures inside a forward pass").

use super::{StepJob, StepReply};
use crate::errors::ApiError;
use crate::metrics::{ObserveDuration, METRICS};
use crate::sessions::{abort_step, complete_step};
use sdvt_core::baselines::{self, BaselineModel};
use sdvt_core::protocol::{self, StepModel, StepOutcome};
use std::time::Instant;

/// Computes the outcomes of a group's steps, in order, stepping the jobs' copies of their
/// sessions' state; a refused step is given back by its index.
pub(super) type Forward<'a> = dyn Fn(&mut [StepJob]) -> Result<Vec<StepOutcome>, (usize, ApiError)> + 'a;

/// One forward pass for steps of one model generation; each session's new state is written
/// back and each step answered. A step the core refuses (validation makes this unexpected) is
/// answered alone and the others run without it. A forward pass that panics fails the steps of
/// this group only: each is answered INTERNAL and its session keeps its previous state.
pub(super) fn step_jobs(run: &Forward, mut group: Vec<StepJob>, fail_on_obs: Option<f32>) {
    // Steps whose client has gone are not computed; their sessions stay as they were.
    group.retain(|job| {
        let gone = job.reply.is_closed();
        if gone {
            abort_step(&job.session);
            METRICS.steps_cancelled_total.inc();
        }
        !gone
    });
    while !group.is_empty() {
        let forward = Instant::now();
        let result = contained("a forward pass", || {
            if let Some(value) = fail_on_obs {
                assert!(
                    !group.iter().any(|job| job.step.first_obs() == Some(value)),
                    "injected failure (--test-fail-forward-on-obs)"
                );
            }
            run(&mut group)
        });
        let Ok(result) = result else {
            METRICS.forward_failures_total.inc();
            for job in group.drain(..) {
                abort_step(&job.session);
                let _ = job.reply.send(Err(ApiError::internal(format!(
                    "the forward pass of step seq {} failed; the session keeps its previous state",
                    job.seq
                ))));
            }
            return;
        };
        match result {
            Ok(outcomes) => {
                METRICS.forward.observe_duration(forward.elapsed());
                METRICS.steps_total.inc_by(outcomes.len() as u64);
                for (job, outcome) in group.drain(..).zip(outcomes) {
                    let StepJob { session, agent, baseline, seq, reply, .. } = job;
                    if !(outcome.is_finite() && agent.is_finite()) {
                        // Keep the session's previous state: it can retry or close.
                        abort_step(&session);
                        drop(session);
                        METRICS.steps_non_finite_total.inc();
                        let _ = reply.send(Err(ApiError::non_finite(seq)));
                        continue;
                    }
                    let answer = StepReply {
                        outcome,
                        seq,
                        steps: agent.steps,
                        rollouts: agent.rollouts,
                        finished: agent.finished,
                    };
                    complete_step(&session, agent, baseline);
                    // Let go of the session before answering: a client that closes it
                    // right after must find nothing else holding it.
                    drop(session);
                    let _ = reply.send(Ok(answer));
                }
            }
            Err((i, error)) => {
                let job = group.remove(i);
                abort_step(&job.session);
                let _ = job.reply.send(Err(error));
            }
        }
    }
}

/// Runs `work`, turning a panic into an error (logged with what failed) so that the thread
/// running it, and the sessions of other batches, carry on.
pub(super) fn contained<T>(what: &str, work: impl FnOnce() -> T) -> Result<T, ()> {
    std::panic::catch_unwind(std::panic::AssertUnwindSafe(work)).map_err(|payload| {
        let message = crate::logging::panic_message(payload.as_ref());
        tracing::error!(panic = %message, "{what} failed; its requests get INTERNAL, the server carries on");
    })
}

/// SDVT steps: one `protocol::step` for the whole group.
pub(super) fn run_group(model: &dyn StepModel, group: &mut [StepJob]) -> Result<Vec<StepOutcome>, (usize, ApiError)> {
    let mut requests = Vec::with_capacity(group.len());
    let mut agents = Vec::with_capacity(group.len());
    for StepJob { step, agent, .. } in group.iter_mut() {
        requests.push(step.request());
        agents.push(agent);
    }
    protocol::step(model, &mut agents, &requests, false).map_err(|(i, e)| (i, ApiError::protocol(&e, "")))
}

/// MAML and PEARL steps: one `baselines::step` per session (see the module's comment).
pub(super) fn run_baseline_group(
    model: &BaselineModel,
    group: &mut [StepJob],
) -> Result<Vec<StepOutcome>, (usize, ApiError)> {
    // Every step is checked before any runs: a refused one is answered alone and the group
    // runs again without it, so none may have been stepped yet.
    for (i, job) in group.iter().enumerate() {
        let context =
            job.baseline.as_ref().ok_or_else(|| (i, ApiError::internal("the session has no MAML or PEARL state")))?;
        baselines::check(model.actor(), &job.agent, context, &job.step.request())
            .map_err(|e| (i, ApiError::protocol(&e, "")))?;
    }
    let mut outcomes = Vec::with_capacity(group.len());
    for (i, job) in group.iter_mut().enumerate() {
        let context = job.baseline.as_mut().expect("checked above");
        let outcome = baselines::step(model.actor(), &mut job.agent, context, &job.step.request())
            .map_err(|e| (i, ApiError::protocol(&e, "")))?;
        outcomes.push(outcome);
    }
    Ok(outcomes)
}
