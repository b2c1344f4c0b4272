//! The serving API, independent of the transport: both gRPC and REST call these methods. The
//! answers are the transport-free shapes of `replies.rs`, which REST serialises and gRPC
//! converts into its messages.

use crate::engine::{Engine, StepJob};
use crate::errors::{quoted, ApiError};
use crate::metrics::{ObserveDuration, METRICS};
use crate::models::{model_info, Registry, SessionModel};
use crate::replies::{
    BeliefReply, Composition, ModelReply, ModelsReply, SessionClosed, SessionCreated, SessionRestored, SessionState,
    SnapshotTaken, StepTaken, SubtaskWeight,
};
use crate::sessions::{abort_step, lock, new_session_id, Session, SessionStore};
use crate::snapshot::{SnapshotKey, SnapshotV1};
use crate::validation::{check_step, InputLimits, Step};
use sdvt_core::protocol::StepRecord;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Instant;
use tokio::sync::oneshot;

pub const DEFAULT_TOP: u32 = 3;
/// The metadata (HTTP header) that carries a session's routing key (docs/replicas.md, "Routing").
pub const SESSION_KEY_HEADER: &str = "x-sdvt-session-key";
/// The longest routing key a snapshot carries (a proxy's stick table holds 128 bytes).
pub const MAX_ROUTING_KEY_BYTES: usize = 128;

pub struct Service {
    pub registry: Registry,
    pub sessions: SessionStore,
    pub engine: Engine,
    pub limits: InputLimits,
    pub snapshot_key: SnapshotKey,
    ready: AtomicBool,
}

impl Service {
    pub fn new(
        registry: Registry,
        sessions: SessionStore,
        engine: Engine,
        limits: InputLimits,
        snapshot_key: SnapshotKey,
    ) -> Self {
        Self { registry, sessions, engine, limits, snapshot_key, ready: AtomicBool::new(true) }
    }

    pub fn ready(&self) -> bool {
        self.ready.load(Ordering::Relaxed)
    }

    pub fn set_ready(&self, ready: bool) {
        self.ready.store(ready, Ordering::Relaxed);
    }

    pub async fn create_session(
        &self,
        model: &str,
        seed: u64,
        deterministic: bool,
    ) -> Result<SessionCreated, ApiError> {
        let entry = self.registry.get(model, "model")?;
        if !self.sessions.has_room() {
            return Err(self.sessions.full());
        }
        let meta = entry.current();
        let (agent, baseline, prior) = self.engine.create(meta.clone(), seed, deterministic).await?;
        let info = model_info(&meta, entry.open_sessions() + 1);
        let session = Session {
            id: new_session_id(),
            model: SessionModel::new(entry, meta),
            agent,
            baseline,
            epoch: 1,
            next_seq: 0,
            in_flight: false,
            last_active: Instant::now(),
        };
        let id = session.id.clone();
        self.sessions.insert(session)?;
        METRICS.sessions_created_total.inc();
        Ok(SessionCreated { session_id: id, epoch: 1, prior: BeliefReply::from(&prior), model: info })
    }

    pub async fn step(&self, session_id: &str, step: Step) -> Result<StepTaken, ApiError> {
        let received = Instant::now();
        let cell = self.sessions.get(session_id)?;
        let (reply, rx) = oneshot::channel();
        let job = {
            let mut session = lock(&cell);
            let seq = step.seq;
            let step = check_step(&session, step, &self.limits)?;
            session.in_flight = true;
            session.last_active = received;
            StepJob {
                session: cell.clone(),
                model: session.model.meta.clone(),
                agent: session.agent.clone(),
                baseline: session.baseline.clone(),
                step,
                seq,
                enqueued: received,
                reply,
            }
        };
        if let Err(job) = self.engine.submit(job) {
            abort_step(&job.session);
            return Err(ApiError::unavailable());
        }
        let reply = rx.await.map_err(|_| ApiError::unavailable())??;
        METRICS.step_latency.observe_duration(received.elapsed());
        let outcome = reply.outcome;
        Ok(StepTaken {
            session_id: session_id.to_owned(),
            seq: reply.seq,
            action: outcome.action_clipped.unwrap_or_default(),
            action_raw: outcome.action.unwrap_or_default(),
            belief: BeliefReply::from(&outcome.belief),
            steps: reply.steps,
            rollouts: reply.rollouts,
            finished: reply.finished,
        })
    }

    pub fn get_session(&self, session_id: &str) -> Result<SessionState, ApiError> {
        let cell = self.sessions.get(session_id)?;
        let s = lock(&cell);
        Ok(SessionState {
            session_id: s.id.clone(),
            model: s.model.meta.id.clone(),
            checkpoint_sha256: s.model.meta.sha256.clone(),
            epoch: s.epoch,
            next_seq: s.next_seq,
            steps: s.agent.steps,
            rollouts: s.agent.rollouts,
            finished: s.agent.finished,
            deterministic: s.agent.deterministic,
            belief: s.agent.belief.as_ref().map(BeliefReply::from),
            idle_seconds: s.last_active.elapsed().as_secs_f64(),
        })
    }

    /// The session's state after its last completed step (a step in flight is not in it, and
    /// the snapshot's next_seq says so).
    /// The session's snapshot, carrying `routing_key` (the caller's, for its restore).
    pub fn snapshot(&self, session_id: &str, routing_key: Option<&str>) -> Result<SnapshotTaken, ApiError> {
        if routing_key.is_some_and(|key| key.len() > MAX_ROUTING_KEY_BYTES) {
            let message = format!("the routing key is longer than {MAX_ROUTING_KEY_BYTES} bytes");
            return Err(ApiError::invalid(SESSION_KEY_HEADER, message));
        }
        let cell = self.sessions.get(session_id)?;
        let s = lock(&cell);
        let (agent, baseline) = (&s.agent, s.baseline.as_ref());
        let snapshot = SnapshotV1::capture(&s.id, &s.model.meta, agent, baseline, s.epoch, s.next_seq, routing_key);
        Ok(SnapshotTaken { snapshot: snapshot.encode(&self.snapshot_key), epoch: s.epoch })
    }

    /// Recreate a session from a snapshot under its id, at an epoch above both the snapshot's
    /// and that of any open session with the id (whose clients are then stale).
    pub fn restore(&self, bytes: &[u8]) -> Result<SessionRestored, ApiError> {
        let snap = SnapshotV1::decode(bytes, &self.snapshot_key)?;
        if snap.session_id.is_empty() || snap.session_id.len() > 128 {
            return Err(ApiError::invalid("snapshot", "the snapshot's session id is malformed"));
        }
        let entry = self.registry.get(&snap.model, "snapshot").map_err(|e| {
            if e.code == crate::errors::Code::InvalidArgument {
                ApiError::invalid("snapshot", "the snapshot names no model")
            } else {
                ApiError::not_found(
                    "snapshot",
                    format!("the snapshot's model `{}` is not served here", quoted(&snap.model)),
                )
            }
        })?;
        let meta = entry.find(&snap.checkpoint_sha256).ok_or_else(|| {
            ApiError::precondition(
                "snapshot",
                format!(
                    "the snapshot was taken with checkpoint {} of model `{}`; this server has {}",
                    quoted(&snap.checkpoint_sha256),
                    quoted(&snap.model),
                    entry.current().sha256
                ),
            )
        })?;
        let (agent, baseline) = snap.agent(&meta)?;
        let session = Session {
            id: snap.session_id.clone(),
            model: SessionModel::new(entry, meta),
            agent,
            baseline,
            epoch: snap.epoch,
            next_seq: snap.next_seq,
            in_flight: false,
            last_active: Instant::now(),
        };
        let epoch = self.sessions.restore(session)?;
        METRICS.sessions_restored_total.inc();
        Ok(SessionRestored { session_id: snap.session_id, epoch, next_seq: snap.next_seq })
    }

    pub fn close(&self, session_id: &str) -> Result<SessionClosed, ApiError> {
        let (steps, rollouts) = self.sessions.close(session_id)?;
        METRICS.sessions_closed_total.inc();
        Ok(SessionClosed { steps, rollouts })
    }

    pub fn list_models(&self) -> ModelsReply {
        ModelsReply { models: self.registry.entries().map(|e| e.info()).collect() }
    }

    pub fn get_model(&self, id: &str) -> Result<ModelReply, ApiError> {
        Ok(self.registry.get(id, "model")?.info())
    }

    /// Reload one model's checkpoint from its directory. Its open sessions keep their weights.
    pub async fn reload_model(&self, id: &str) -> Result<ModelReply, ApiError> {
        let entry = self.registry.get(id, "model")?;
        let _guard = entry.reload_lock.lock().await;
        let meta = self.engine.load(&entry.id, entry.path.clone()).await?;
        tracing::info!(model = %entry.id, sha256 = %meta.sha256, "model reloaded");
        entry.swap(meta);
        METRICS.model_reloads_total.inc();
        Ok(entry.info())
    }

    /// Per-step beliefs of a recorded trajectory (`field` names the list in errors).
    pub async fn compose(
        &self,
        model: &str,
        records: Vec<StepRecord>,
        seed: u64,
        top: u32,
        field: &'static str,
    ) -> Result<Composition, ApiError> {
        let entry = self.registry.get(model, "model")?;
        if records.is_empty() {
            return Err(ApiError::invalid(field, format!("`{field}` holds no step records")));
        }
        self.limits.check_records(&records, field)?;
        let generation = entry.current();
        if generation.is_baseline() {
            return Err(ApiError::precondition(
                "model",
                format!(
                    "model `{}` is a {} checkpoint: it has no subtask composition to compute",
                    entry.id, generation.info.source.preset
                ),
            ));
        }
        let checkpoint_sha256 = generation.sha256.clone();
        let beliefs = self.engine.compose(generation, records, seed, field).await?;
        let composition = beliefs.last().map(|b| b.omega.clone()).unwrap_or_default();
        let mut top_subtasks: Vec<SubtaskWeight> =
            composition.iter().enumerate().map(|(i, &weight)| SubtaskWeight { index: i as u32, weight }).collect();
        top_subtasks.sort_by(|a, b| b.weight.total_cmp(&a.weight).then(a.index.cmp(&b.index)));
        top_subtasks.truncate(if top == 0 { DEFAULT_TOP } else { top } as usize);
        let beliefs = beliefs.iter().map(BeliefReply::from).collect();
        Ok(Composition { beliefs, composition, top_subtasks, checkpoint_sha256 })
    }

    /// The exposition text of /metrics.
    pub fn metrics_text(&self) -> String {
        let models: Vec<(String, String, u64)> =
            self.registry.entries().map(|e| (e.id.clone(), e.current().sha256.clone(), e.open_sessions())).collect();
        METRICS.render(self.sessions.live(), &models)
    }
}

/// Periodically remove expired sessions and old tombstones.
pub async fn reaper(service: Arc<Service>) {
    let period =
        (service.sessions.ttl() / 4).clamp(std::time::Duration::from_millis(5), std::time::Duration::from_secs(1));
    let mut interval = tokio::time::interval(period);
    interval.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    loop {
        interval.tick().await;
        let expired = service.sessions.reap();
        if expired > 0 {
            tracing::debug!(expired, "idle sessions expired");
        }
    }
}
