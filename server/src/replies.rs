//! What the service answers, independent of the transport: REST serialises these as they are
//! (the response bodies of `openapi.yaml`), and gRPC converts each into its message of
//! `proto/sdvt/v1/policy.proto` here. One shape per answer, so the transports cannot drift.

use crate::proto;
use base64::Engine as _;
use sdvt_core::protocol::Belief;
use serde::{Serialize, Serializer};
use std::collections::BTreeMap;

/// A belief as the API names it: omega (the composition y), and z's mean and log-variance.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct BeliefReply {
    pub omega_y: Vec<f32>,
    pub mu_z: Vec<f32>,
    pub logvar_z: Vec<f32>,
}

impl From<&Belief> for BeliefReply {
    fn from(b: &Belief) -> Self {
        Self { omega_y: b.omega.clone(), mu_z: b.mu.clone(), logvar_z: b.logvar.clone() }
    }
}

/// A served model: its checkpoint, what it was trained on, and its open sessions.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ModelReply {
    pub id: String,
    pub checkpoint_path: String,
    pub checkpoint_sha256: String,
    pub preset: String,
    pub profile: String,
    pub obs_dim: u32,
    pub action_dim: u32,
    pub num_subtasks: u32,
    pub latent_dim: u32,
    pub benchmark: String,
    pub benchmark_seed: u64,
    pub train_tasks: Vec<String>,
    pub test_tasks: Vec<String>,
    pub versions: BTreeMap<String, String>,
    pub frames: u64,
    pub max_episode_steps: u32,
    pub max_rollouts_per_task: u32,
    /// The checkpoint's manifest.json as its text (gRPC) and as JSON (REST).
    #[serde(rename = "manifest", serialize_with = "as_json")]
    pub manifest_json: String,
    pub open_sessions: u64,
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ModelsReply {
    pub models: Vec<ModelReply>,
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SessionCreated {
    pub session_id: String,
    pub epoch: u64,
    pub prior: BeliefReply,
    pub model: ModelReply,
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct StepTaken {
    pub session_id: String,
    pub seq: u64,
    /// The action for the environment (clipped to [-1, 1]); empty after the final step.
    pub action: Vec<f32>,
    pub action_raw: Vec<f32>,
    pub belief: BeliefReply,
    pub steps: u64,
    pub rollouts: u64,
    pub finished: bool,
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SessionState {
    pub session_id: String,
    pub model: String,
    pub checkpoint_sha256: String,
    pub epoch: u64,
    pub next_seq: u64,
    pub steps: u64,
    pub rollouts: u64,
    pub finished: bool,
    pub deterministic: bool,
    /// Absent before the first step.
    pub belief: Option<BeliefReply>,
    pub idle_seconds: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SnapshotTaken {
    /// The sealed snapshot; REST carries it as base64 (standard alphabet, padded).
    #[serde(serialize_with = "as_base64")]
    pub snapshot: Vec<u8>,
    pub epoch: u64,
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SessionRestored {
    pub session_id: String,
    pub epoch: u64,
    pub next_seq: u64,
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SessionClosed {
    pub steps: u64,
    pub rollouts: u64,
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SubtaskWeight {
    pub index: u32,
    pub weight: f32,
}

/// A composition computed from a recorded trajectory.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Composition {
    /// The belief after each step.
    pub beliefs: Vec<BeliefReply>,
    /// The last belief's omega.
    pub composition: Vec<f32>,
    /// The heaviest subtasks, heaviest first.
    pub top_subtasks: Vec<SubtaskWeight>,
    /// The checkpoint whose weights computed it, so that a client can check it is the one
    /// that played the trajectory.
    pub checkpoint_sha256: String,
}

fn as_json<S: Serializer>(text: &str, serializer: S) -> Result<S::Ok, S::Error> {
    serde_json::from_str::<serde_json::Value>(text).unwrap_or(serde_json::Value::Null).serialize(serializer)
}

fn as_base64<S: Serializer>(bytes: &[u8], serializer: S) -> Result<S::Ok, S::Error> {
    serializer.serialize_str(&base64::engine::general_purpose::STANDARD.encode(bytes))
}

// ---- the gRPC messages ----

impl From<BeliefReply> for proto::Belief {
    fn from(b: BeliefReply) -> Self {
        Self { omega_y: b.omega_y, mu_z: b.mu_z, logvar_z: b.logvar_z }
    }
}

impl From<ModelReply> for proto::ModelInfo {
    fn from(m: ModelReply) -> Self {
        Self {
            id: m.id,
            checkpoint_path: m.checkpoint_path,
            checkpoint_sha256: m.checkpoint_sha256,
            preset: m.preset,
            profile: m.profile,
            obs_dim: m.obs_dim,
            action_dim: m.action_dim,
            num_subtasks: m.num_subtasks,
            latent_dim: m.latent_dim,
            benchmark: m.benchmark,
            benchmark_seed: m.benchmark_seed,
            train_tasks: m.train_tasks,
            test_tasks: m.test_tasks,
            versions: m.versions.into_iter().collect(),
            frames: m.frames,
            max_episode_steps: m.max_episode_steps,
            max_rollouts_per_task: m.max_rollouts_per_task,
            manifest_json: m.manifest_json,
            open_sessions: m.open_sessions,
        }
    }
}

impl From<ModelsReply> for proto::ListModelsResponse {
    fn from(m: ModelsReply) -> Self {
        Self { models: m.models.into_iter().map(Into::into).collect() }
    }
}

impl From<SessionCreated> for proto::CreateSessionResponse {
    fn from(c: SessionCreated) -> Self {
        Self { session_id: c.session_id, epoch: c.epoch, prior: Some(c.prior.into()), model: Some(c.model.into()) }
    }
}

impl From<StepTaken> for proto::StepResponse {
    fn from(s: StepTaken) -> Self {
        Self {
            session_id: s.session_id,
            seq: s.seq,
            action: s.action,
            action_raw: s.action_raw,
            belief: Some(s.belief.into()),
            steps: s.steps,
            rollouts: s.rollouts,
            finished: s.finished,
        }
    }
}

impl From<SessionState> for proto::SessionInfo {
    fn from(s: SessionState) -> Self {
        Self {
            session_id: s.session_id,
            model: s.model,
            checkpoint_sha256: s.checkpoint_sha256,
            epoch: s.epoch,
            next_seq: s.next_seq,
            steps: s.steps,
            rollouts: s.rollouts,
            finished: s.finished,
            deterministic: s.deterministic,
            belief: s.belief.map(Into::into),
            idle_seconds: s.idle_seconds,
        }
    }
}

impl From<SnapshotTaken> for proto::SnapshotSessionResponse {
    fn from(s: SnapshotTaken) -> Self {
        Self { snapshot: s.snapshot, epoch: s.epoch }
    }
}

impl From<SessionRestored> for proto::RestoreSessionResponse {
    fn from(r: SessionRestored) -> Self {
        Self { session_id: r.session_id, epoch: r.epoch, next_seq: r.next_seq }
    }
}

impl From<SessionClosed> for proto::CloseSessionResponse {
    fn from(c: SessionClosed) -> Self {
        Self { steps: c.steps, rollouts: c.rollouts }
    }
}

impl From<Composition> for proto::ComputeCompositionResponse {
    fn from(c: Composition) -> Self {
        Self {
            beliefs: c.beliefs.into_iter().map(Into::into).collect(),
            composition: c.composition,
            top_subtasks: c
                .top_subtasks
                .into_iter()
                .map(|SubtaskWeight { index, weight }| proto::SubtaskWeight { index, weight })
                .collect(),
            checkpoint_sha256: c.checkpoint_sha256,
        }
    }
}
