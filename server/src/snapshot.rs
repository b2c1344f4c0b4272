//! Session snapshots as versioned, authenticated bytes:
//!
//! ```text
//! "SDVTSNAP" | format version (u32 LE) | payload length (u32 LE) | payload | HMAC-SHA256 of all before
//! ```
//!
//! The payload is JSON ([`SnapshotV1`]): the session id, model id and checkpoint sha256, epoch,
//! next sequence number, and the whole agent state (GRU hidden state, last raw action, cached
//! belief, noise stream position, counters and flags), and for MAML and PEARL sessions their
//! rollouts so far, last observation, adapted parameters (MAML) and z (PEARL), in
//! `baseline` (absent for the SDVT family, whose snapshots are unchanged). Floats survive exactly (shortest
//! round-trip formatting). The trailer is an HMAC under the server's snapshot key
//! (docs/serving.md, "Snapshots"), so that only bytes a server with the same key wrote restore:
//! a checksum anyone can recompute would let a client restore any state under any id.
//! Format 1 ended in a plain sha256 and is refused.

use crate::errors::ApiError;
use crate::models::ModelMeta;
use hmac::{Hmac, Mac};
use rand::RngCore;
use sdvt_core::baselines::{BaselineContext, Rollout};
use sdvt_core::noise::{NoiseStream, StreamPosition};
use sdvt_core::protocol::{AgentState, Belief};
use serde::{Deserialize, Serialize};
use sha2::Sha256;
use std::sync::Arc;

pub const MAGIC: &[u8; 8] = b"SDVTSNAP";
pub const FORMAT_VERSION: u32 = 2;
const HEADER: usize = 16;
const TAG: usize = 32;

/// The key that signs and verifies snapshots. Servers that share it accept each other's.
#[derive(Clone)]
pub struct SnapshotKey {
    key: Vec<u8>,
    /// Drawn at start: snapshots then restore only on this process.
    pub generated: bool,
}

impl std::fmt::Debug for SnapshotKey {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SnapshotKey").field("generated", &self.generated).finish_non_exhaustive()
    }
}

impl SnapshotKey {
    /// Shortest configured key, in bytes.
    pub const MIN_BYTES: usize = 16;

    /// The configured key, or 32 random bytes when there is none.
    pub fn new(configured: Option<&str>) -> Self {
        match configured {
            Some(k) => Self { key: k.as_bytes().to_vec(), generated: false },
            None => {
                let mut key = vec![0u8; 32];
                rand::rng().fill_bytes(&mut key);
                Self { key, generated: true }
            }
        }
    }

    fn mac(&self) -> Hmac<Sha256> {
        Hmac::<Sha256>::new_from_slice(&self.key).expect("HMAC takes keys of any length")
    }
}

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
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub baseline: Option<BaselineSnapshot>,
    /// The routing key the snapshot was asked for with (docs/replicas.md, "Routing"): a client
    /// restores under it, so that behind a proxy the restore reaches the replica that holds the
    /// live session. The server itself does not read it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub routing_key: Option<String>,
}

/// A MAML or PEARL session's [`BaselineContext`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BaselineSnapshot {
    pub completed: Vec<Rollout>,
    pub current: Rollout,
    pub last_obs: Vec<f32>,
    pub adapted: Option<Vec<Vec<f32>>>,
    pub z: Vec<f32>,
}

impl BaselineSnapshot {
    fn capture(context: &BaselineContext) -> Self {
        Self {
            completed: context.completed.iter().map(|r| r.as_ref().clone()).collect(),
            current: context.current.clone(),
            last_obs: context.last_obs.clone(),
            adapted: context.adapted.as_ref().map(|a| a.as_ref().clone()),
            z: context.z.clone(),
        }
    }

    /// Check the context against the model and the agent's flags, and rebuild it.
    fn context(&self, model: &ModelMeta, started: bool) -> Result<BaselineContext, String> {
        let equal_rollouts = model.info.source.preset == sdvt_core::config::MAML_PRESET;
        for rollout in self.completed.iter().chain([&self.current]) {
            rollout.check(model.dims)?;
        }
        if equal_rollouts {
            let first = self.completed.first().map(Rollout::len);
            if first.is_some_and(|n| self.completed.iter().any(|r| r.len() != n) || self.current.len() >= n) {
                return Err("MAML's rollouts differ in length".into());
            }
        }
        let fits = |values: &[f32], expected: usize| values.len() == expected && values.iter().all(|v| v.is_finite());
        if !fits(&self.last_obs, if started { model.dims.obs_dim } else { 0 }) {
            return Err("last_obs does not fit the model".into());
        }
        let z_len = if started && !equal_rollouts { model.latent_dim } else { 0 };
        if !fits(&self.z, z_len) {
            return Err("z does not fit the model".into());
        }
        if let Some(adapted) = &self.adapted {
            let shapes_fit = adapted.len() == model.param_lens.len()
                && adapted.iter().zip(&model.param_lens).all(|(values, &n)| fits(values, n));
            if !shapes_fit || self.completed.is_empty() {
                return Err("the adapted parameters do not fit the model".into());
            }
        }
        Ok(BaselineContext {
            completed: self.completed.iter().cloned().map(Arc::new).collect(),
            current: self.current.clone(),
            last_obs: self.last_obs.clone(),
            adapted: self.adapted.clone().map(Arc::new),
            z: self.z.clone(),
            equal_rollouts,
        })
    }
}

impl SnapshotV1 {
    pub fn capture(
        session_id: &str,
        model: &ModelMeta,
        agent: &AgentState,
        baseline: Option<&BaselineContext>,
        epoch: u64,
        next_seq: u64,
        routing_key: Option<&str>,
    ) -> Self {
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
            baseline: baseline.map(BaselineSnapshot::capture),
            routing_key: routing_key.map(str::to_owned),
        }
    }

    pub fn encode(&self, key: &SnapshotKey) -> Vec<u8> {
        let payload = serde_json::to_vec(self).expect("a snapshot always serialises");
        let mut out = Vec::with_capacity(HEADER + payload.len() + TAG);
        out.extend_from_slice(MAGIC);
        out.extend_from_slice(&FORMAT_VERSION.to_le_bytes());
        out.extend_from_slice(&(payload.len() as u32).to_le_bytes());
        out.extend_from_slice(&payload);
        let mut mac = key.mac();
        mac.update(&out);
        out.extend_from_slice(&mac.finalize().into_bytes());
        out
    }

    pub fn decode(bytes: &[u8], key: &SnapshotKey) -> Result<Self, ApiError> {
        let bad = |reason: &str| ApiError::invalid("snapshot", format!("not a valid session snapshot: {reason}"));
        if bytes.len() < HEADER + TAG || &bytes[..8] != MAGIC {
            return Err(bad("it does not start with the SDVTSNAP header"));
        }
        let version = u32::from_le_bytes(bytes[8..12].try_into().expect("4 bytes"));
        if version != FORMAT_VERSION {
            return Err(bad(&format!("format version {version}, this server reads version {FORMAT_VERSION}")));
        }
        let len = u32::from_le_bytes(bytes[12..16].try_into().expect("4 bytes")) as usize;
        if bytes.len() != HEADER + len + TAG {
            return Err(bad("truncated or padded"));
        }
        let (body, tag) = bytes.split_at(HEADER + len);
        let mut mac = key.mac();
        mac.update(body);
        if mac.verify_slice(tag).is_err() {
            return Err(bad(
                "its signature does not verify: it was altered, or written by a server with another --snapshot-key",
            ));
        }
        serde_json::from_slice(&body[HEADER..]).map_err(|e| bad(&e.to_string()))
    }

    /// Check the state against the model it will run on and rebuild the agent (and its MAML or
    /// PEARL context).
    pub fn agent(&self, model: &ModelMeta) -> Result<(AgentState, Option<BaselineContext>), ApiError> {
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
        let baseline = match (&self.baseline, model.is_baseline()) {
            (Some(snapshot), true) => Some(snapshot.context(model, self.started).map_err(bad)?),
            (None, false) => None,
            (Some(_), false) => return Err(bad("it holds MAML or PEARL state".into())),
            (None, true) => return Err(bad("it lacks the MAML or PEARL state".into())),
        };
        let agent = AgentState {
            hidden: self.hidden.clone(),
            last_action: self.last_action.clone(),
            belief: self.belief.clone(),
            steps: self.steps,
            rollouts: self.rollouts,
            started: self.started,
            finished: self.finished,
            deterministic: self.deterministic,
            noise: NoiseStream::from_position(self.noise),
        };
        Ok((agent, baseline))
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
            baseline: None,
            routing_key: Some("k-1".into()),
        }
    }

    fn key() -> SnapshotKey {
        SnapshotKey::new(Some("a key of at least sixteen bytes"))
    }

    #[test]
    fn snapshots_round_trip_exactly() {
        let s = sample();
        assert_eq!(SnapshotV1::decode(&s.encode(&key()), &key()).unwrap(), s);
    }

    #[test]
    fn corrupt_truncated_foreign_and_forged_bytes_are_refused() {
        let bytes = sample().encode(&key());
        let mut flipped = bytes.clone();
        flipped[HEADER + 5] ^= 1;
        for bad in [&bytes[..bytes.len() - 1], &flipped[..], b"hello world, not a snapshot at all..............", &[]] {
            let err = SnapshotV1::decode(bad, &key()).unwrap_err();
            assert_eq!(err.field.as_deref(), Some("snapshot"));
        }
        let mut future = bytes.clone();
        future[8] = 3;
        assert!(SnapshotV1::decode(&future, &key()).unwrap_err().message.contains("version 3"));
        // Another key (another deployment, or a generated one) does not verify.
        let err = SnapshotV1::decode(&bytes, &SnapshotKey::new(None)).unwrap_err();
        assert!(err.message.contains("--snapshot-key"), "{}", err.message);
        // A forged payload with a recomputed plain sha256 (format 1's trailer) does not either.
        let mut forged = sample();
        forged.hidden = vec![9.0; 3];
        let mut bytes = forged.encode(&key());
        let body = bytes.len() - TAG;
        let digest = <Sha256 as sha2::Digest>::digest(&bytes[..body]);
        bytes[body..].copy_from_slice(&digest);
        assert!(SnapshotV1::decode(&bytes, &key()).is_err());
    }

    proptest::proptest! {
        // Whatever bytes arrive, decoding refuses them with INVALID_ARGUMENT on `snapshot`, and
        // never panics; bytes that start like a snapshot get past the header checks too.
        #[test]
        fn arbitrary_bytes_are_refused_cleanly(
            bytes in proptest::collection::vec(proptest::num::u8::ANY, 0..600),
            like_a_snapshot: bool,
        ) {
            let mut bytes = bytes;
            if like_a_snapshot {
                let len = bytes.len().saturating_sub(HEADER + TAG) as u32;
                let head = [&MAGIC[..], &FORMAT_VERSION.to_le_bytes(), &len.to_le_bytes()].concat();
                bytes.splice(0..HEADER.min(bytes.len()), head);
            }
            let error = SnapshotV1::decode(&bytes, &key()).unwrap_err();
            proptest::prop_assert_eq!(error.field.as_deref(), Some("snapshot"));
        }

        // Any state survives encoding bit for bit, and any change of one byte is refused.
        #[test]
        fn states_round_trip_and_any_altered_byte_is_refused(
            hidden in proptest::collection::vec(proptest::num::f32::NORMAL | proptest::num::f32::ZERO, 0..40),
            epoch in 1u64..,
            next_seq: u64,
            flip in proptest::num::usize::ANY,
            bit in 0u8..8,
        ) {
            let state = SnapshotV1 { hidden, epoch, next_seq, ..sample() };
            let bytes = state.encode(&key());
            let decoded = SnapshotV1::decode(&bytes, &key()).unwrap();
            proptest::prop_assert_eq!(
                decoded.hidden.iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
                state.hidden.iter().map(|x| x.to_bits()).collect::<Vec<_>>()
            );
            proptest::prop_assert_eq!(&decoded, &state);
            let mut altered = bytes.clone();
            altered[flip % bytes.len()] ^= 1 << bit;
            proptest::prop_assert!(SnapshotV1::decode(&altered, &key()).is_err());
        }
    }
}
