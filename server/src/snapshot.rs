//! Session snapshots as versioned bytes:
//!
//! ```text
//! "SDVTSNAP" | format version (u32 LE) | payload length (u32 LE) | payload | sha256 of all before
//! ```
//!
//! Version 1's payload is JSON ([`SnapshotV1`]): the session id, model id and checkpoint
//! sha256, epoch, next sequence number, and the whole agent state (GRU hidden state, last raw
//! action, cached belief, noise stream position, counters and flags). Floats survive exactly
//! (shortest round-trip formatting). The trailing hash makes corruption an INVALID_ARGUMENT
//! instead of a silently different session.

use crate::errors::ApiError;
use crate::models::ModelMeta;
use sdvt_core::noise::{NoiseStream, StreamPosition};
use sdvt_core::protocol::{AgentState, Belief};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

pub const MAGIC: &[u8; 8] = b"SDVTSNAP";
pub const FORMAT_VERSION: u32 = 1;
const HEADER: usize = 16;
const HASH: usize = 32;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SnapshotV1 {
    pub session_id: String,
    pub model: String,
    pub checkpoint_sha256: String,
    pub epoch: u64,
    pub next_seq: u64,
    pub hidden: Vec<f32>,
    pub last_action: Vec<f32>,
    pub belief: Option<Belief>,
    pub noise: StreamPosition,
    pub steps: u64,
    pub rollouts: u64,
    pub started: bool,
    pub finished: bool,
    pub deterministic: bool,
}

impl SnapshotV1 {
    pub fn capture(session_id: &str, model: &ModelMeta, agent: &AgentState, epoch: u64, next_seq: u64) -> Self {
        Self {
            session_id: session_id.to_owned(),
            model: model.id.clone(),
            checkpoint_sha256: model.sha256.clone(),
            epoch,
            next_seq,
            hidden: agent.hidden.clone(),
            last_action: agent.last_action.clone(),
            belief: agent.belief.clone(),
            noise: agent.noise.position(),
            steps: agent.steps,
            rollouts: agent.rollouts,
            started: agent.started,
            finished: agent.finished,
            deterministic: agent.deterministic,
        }
    }

    pub fn encode(&self) -> Vec<u8> {
        let payload = serde_json::to_vec(self).expect("a snapshot always serialises");
        let mut out = Vec::with_capacity(HEADER + payload.len() + HASH);
        out.extend_from_slice(MAGIC);
        out.extend_from_slice(&FORMAT_VERSION.to_le_bytes());
        out.extend_from_slice(&(payload.len() as u32).to_le_bytes());
        out.extend_from_slice(&payload);
        let hash = Sha256::digest(&out);
        out.extend_from_slice(&hash);
        out
    }

    pub fn decode(bytes: &[u8]) -> Result<Self, ApiError> {
        let bad = |reason: &str| ApiError::invalid("snapshot", format!("not a valid session snapshot: {reason}"));
        if bytes.len() < HEADER + HASH || &bytes[..8] != MAGIC {
            return Err(bad("it does not start with the SDVTSNAP header"));
        }
        let version = u32::from_le_bytes(bytes[8..12].try_into().expect("4 bytes"));
        if version != FORMAT_VERSION {
            return Err(bad(&format!("format version {version}, this server reads version {FORMAT_VERSION}")));
        }
        let len = u32::from_le_bytes(bytes[12..16].try_into().expect("4 bytes")) as usize;
        if bytes.len() != HEADER + len + HASH {
            return Err(bad("truncated or padded"));
        }
        let (body, hash) = bytes.split_at(HEADER + len);
        if Sha256::digest(body).as_slice() != hash {
            return Err(bad("checksum mismatch (corrupted)"));
        }
        serde_json::from_slice(&body[HEADER..]).map_err(|e| bad(&e.to_string()))
    }

    /// Check the state against the model it will run on and rebuild the agent.
    pub fn agent(&self, model: &ModelMeta) -> Result<AgentState, ApiError> {
        let bad = |reason: String| {
            ApiError::invalid("snapshot", format!("snapshot does not fit model `{}`: {reason}", model.id))
        };
        let check = |what: &str, values: &[f32], expected: usize| {
            if values.len() != expected {
                return Err(bad(format!("{what} has {} values, the model has {expected}", values.len())));
            }
            if values.iter().any(|v| !v.is_finite()) {
                return Err(bad(format!("{what} contains NaN or infinity")));
            }
            Ok(())
        };
        check("hidden", &self.hidden, model.hidden_size)?;
        check("last_action", &self.last_action, model.dims.action_dim)?;
        if let Some(b) = &self.belief {
            check("belief.omega", &b.omega, model.num_subtasks)?;
            check("belief.mu", &b.mu, model.latent_dim)?;
            check("belief.logvar", &b.logvar, model.latent_dim)?;
        }
        const COUNTER_LIMIT: u64 = 1 << 48;
        let counters = [self.epoch, self.next_seq, self.steps, self.rollouts];
        if self.epoch == 0
            || counters.iter().any(|&c| c > COUNTER_LIMIT)
            || (self.started != self.belief.is_some())
            || (self.finished && !self.started)
        {
            return Err(bad("inconsistent counters or flags".into()));
        }
        Ok(AgentState {
            hidden: self.hidden.clone(),
            last_action: self.last_action.clone(),
            belief: self.belief.clone(),
            steps: self.steps,
            rollouts: self.rollouts,
            started: self.started,
            finished: self.finished,
            deterministic: self.deterministic,
            noise: NoiseStream::from_position(self.noise),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> SnapshotV1 {
        let mut noise = NoiseStream::new(7);
        noise.normal();
        SnapshotV1 {
            session_id: "ab".into(),
            model: "m".into(),
            checkpoint_sha256: "00".repeat(32),
            epoch: 3,
            next_seq: 12,
            hidden: vec![0.1, -2.5e-8, 3.0],
            last_action: vec![1.0 / 3.0],
            belief: Some(Belief { omega: vec![0.25, 0.75], mu: vec![f32::MIN_POSITIVE], logvar: vec![-1.0] }),
            noise: noise.position(),
            steps: 11,
            rollouts: 2,
            started: true,
            finished: false,
            deterministic: true,
        }
    }

    #[test]
    fn snapshots_round_trip_exactly() {
        let s = sample();
        assert_eq!(SnapshotV1::decode(&s.encode()).unwrap(), s);
    }

    #[test]
    fn corrupt_truncated_and_foreign_bytes_are_refused() {
        let bytes = sample().encode();
        let mut flipped = bytes.clone();
        flipped[HEADER + 5] ^= 1;
        for bad in [&bytes[..bytes.len() - 1], &flipped[..], b"hello world, not a snapshot at all..............", &[]] {
            let err = SnapshotV1::decode(bad).unwrap_err();
            assert_eq!(err.field.as_deref(), Some("snapshot"));
        }
        let mut future = bytes.clone();
        future[8] = 2;
        assert!(SnapshotV1::decode(&future).unwrap_err().message.contains("version 2"));
    }
}
