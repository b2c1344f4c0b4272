//! The session store: one meta-episode per session, sharded maps of live sessions and
//! tombstones. Idle sessions expire after the TTL (NOT_FOUND); a closed session leaves a
//! tombstone for one TTL (FAILED_PRECONDITION), then NOT_FOUND. Lock order: a shard, then a
//! session, never the other way round.

use crate::errors::{quoted, ApiError, Code};
use crate::metrics::METRICS;
use crate::models::SessionModel;
use rand::Rng;
use sdvt_core::baselines::BaselineContext;
use sdvt_core::protocol::AgentState;
use std::collections::HashMap;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

/// Everything the server keeps of one session.
#[derive(Debug)]
pub struct Session {
    pub id: String,
    pub model: SessionModel,
    /// GRU hidden state, last raw action, cached belief, noise stream, counters, flags.
    pub agent: AgentState,
    /// A MAML or PEARL session's rollouts so far and what its rollout acts with (None for the
    /// SDVT family).
    pub baseline: Option<BaselineContext>,
    pub epoch: u64,
    /// The sequence number the next step must carry.
    pub next_seq: u64,
    /// A step of this session is queued or running.
    pub in_flight: bool,
    /// The last creation, restore or step.
    pub last_active: Instant,
}

pub type SessionCell = Mutex<Session>;

pub fn lock(cell: &SessionCell) -> MutexGuard<'_, Session> {
    cell.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

/// The inference thread finished this session's step: keep its new state.
pub fn complete_step(cell: &SessionCell, agent: AgentState, baseline: Option<BaselineContext>) {
    let mut session = lock(cell);
    session.agent = agent;
    session.baseline = baseline;
    session.next_seq = session.next_seq.saturating_add(1);
    session.in_flight = false;
    session.last_active = Instant::now();
}

/// The step was dropped before it ran (its client went away) or refused: nothing changed.
pub fn abort_step(cell: &SessionCell) {
    lock(cell).in_flight = false;
}

/// A new random 128-bit session id, as 32 lowercase hex digits.
pub fn new_session_id() -> String {
    format!("{:032x}", rand::rng().random::<u128>())
}

enum Slot {
    Live(Arc<SessionCell>),
    Closed { at: Instant },
}

const SHARDS: usize = 32;

pub struct SessionStore {
    shards: Vec<Mutex<HashMap<String, Slot>>>,
    live: AtomicUsize,
    ttl: Duration,
    cap: usize,
}

fn shard_index(id: &str) -> usize {
    // Ids are random hex, but clients may send anything: hash the bytes.
    let h = id.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| (h ^ b as u64).wrapping_mul(0x1000_0000_01b3));
    (h % SHARDS as u64) as usize
}

fn not_found(id: &str) -> ApiError {
    ApiError::not_found(
        "session_id",
        format!("unknown session_id `{}` (never created here, expired, or closed over one TTL ago)", quoted(id)),
    )
}

impl SessionStore {
    pub fn new(ttl: Duration, cap: usize) -> Self {
        Self { shards: (0..SHARDS).map(|_| Mutex::new(HashMap::new())).collect(), live: AtomicUsize::new(0), ttl, cap }
    }

    pub fn ttl(&self) -> Duration {
        self.ttl
    }

    pub fn live(&self) -> usize {
        self.live.load(Ordering::Relaxed)
    }

    fn shard(&self, id: &str) -> MutexGuard<'_, HashMap<String, Slot>> {
        self.shards[shard_index(id)].lock().unwrap_or_else(|poisoned| poisoned.into_inner())
    }

    fn expired(&self, session: &Session, now: Instant) -> bool {
        !session.in_flight && now.saturating_duration_since(session.last_active) > self.ttl
    }

    /// Whether one more session fits (a cheap check before the work of creating one).
    pub fn has_room(&self) -> bool {
        self.live() < self.cap
    }

    fn reserve(&self) -> Result<(), ApiError> {
        let previous = self.live.fetch_add(1, Ordering::Relaxed);
        if previous >= self.cap {
            self.live.fetch_sub(1, Ordering::Relaxed);
            return Err(self.full());
        }
        Ok(())
    }

    pub fn full(&self) -> ApiError {
        ApiError::new(
            Code::ResourceExhausted,
            format!("the server holds its maximum of {} sessions; close some or retry later", self.cap),
        )
    }

    /// Admit a new session (the session cap applies).
    pub fn insert(&self, session: Session) -> Result<Arc<SessionCell>, ApiError> {
        self.reserve()?;
        let id = session.id.clone();
        let cell = Arc::new(Mutex::new(session));
        let replaced = self.shard(&id).insert(id, Slot::Live(cell.clone()));
        if matches!(replaced, Some(Slot::Live(_))) {
            // A 128-bit id collision: practically impossible, but keep the count right.
            self.live.fetch_sub(1, Ordering::Relaxed);
        }
        Ok(cell)
    }

    /// Put a restored session (its `epoch` the snapshot's) in place of any session or
    /// tombstone with its id, at an epoch above the snapshot's and the open session's, and
    /// return that epoch. Reading the open epoch and inserting happen under one shard lock, so
    /// that two overlapping restores never share an epoch. The cap applies unless it replaces
    /// an open session.
    pub fn restore(&self, mut session: Session) -> Result<u64, ApiError> {
        let id = session.id.clone();
        let mut shard = self.shard(&id);
        let open_epoch = match shard.get(&id) {
            Some(Slot::Live(cell)) => Some(lock(cell).epoch),
            _ => None,
        };
        if open_epoch.is_none() {
            self.reserve()?;
        }
        session.epoch = session.epoch.max(open_epoch.unwrap_or(0)) + 1;
        let epoch = session.epoch;
        shard.insert(id, Slot::Live(Arc::new(Mutex::new(session))));
        Ok(epoch)
    }

    /// A live session. Expired sessions are removed here as well as by [`Self::reap`].
    pub fn get(&self, id: &str) -> Result<Arc<SessionCell>, ApiError> {
        if id.is_empty() {
            return Err(ApiError::invalid("session_id", "`session_id` is required"));
        }
        let now = Instant::now();
        let mut shard = self.shard(id);
        match shard.get(id) {
            None => Err(not_found(id)),
            Some(Slot::Closed { at }) => {
                if now.saturating_duration_since(*at) > self.ttl {
                    shard.remove(id);
                    Err(not_found(id))
                } else {
                    Err(ApiError::precondition(
                        "session_id",
                        format!("session_id `{}` names a closed session", quoted(id)),
                    ))
                }
            }
            Some(Slot::Live(cell)) => {
                let expired = self.expired(&lock(cell), now);
                if expired {
                    shard.remove(id);
                    self.live.fetch_sub(1, Ordering::Relaxed);
                    METRICS.sessions_expired_total.inc();
                    Err(not_found(id))
                } else {
                    Ok(cell.clone())
                }
            }
        }
    }

    /// Close a session: it leaves a tombstone for one TTL. Returns its counters.
    pub fn close(&self, id: &str) -> Result<(u64, u64), ApiError> {
        let cell = self.get(id)?;
        let mut shard = self.shard(id);
        match shard.get(id) {
            Some(Slot::Live(current)) if Arc::ptr_eq(current, &cell) => {
                shard.insert(id.to_owned(), Slot::Closed { at: Instant::now() });
                self.live.fetch_sub(1, Ordering::Relaxed);
            }
            // Closed, expired or restored in between: report what is there now.
            _ => {
                drop(shard);
                return self.close(id);
            }
        }
        drop(shard);
        let session = lock(&cell);
        Ok((session.agent.steps, session.agent.rollouts))
    }

    /// Remove expired sessions and tombstones older than one TTL. Returns how many sessions
    /// expired.
    pub fn reap(&self) -> usize {
        let now = Instant::now();
        let mut expired = 0;
        for shard in &self.shards {
            let mut shard = shard.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
            shard.retain(|_, slot| match slot {
                Slot::Closed { at } => now.saturating_duration_since(*at) <= self.ttl,
                Slot::Live(cell) => {
                    let keep = !self.expired(&lock(cell), now);
                    if !keep {
                        expired += 1;
                    }
                    keep
                }
            });
        }
        if expired > 0 {
            self.live.fetch_sub(expired, Ordering::Relaxed);
            METRICS.sessions_expired_total.inc_by(expired as u64);
        }
        expired
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ids_are_128_bit_hex_and_shards_cover_every_index() {
        let a = new_session_id();
        assert_eq!(a.len(), 32);
        assert!(a.bytes().all(|b| b.is_ascii_hexdigit()));
        assert_ne!(a, new_session_id());
        let mut seen = [false; SHARDS];
        for i in 0..2000 {
            seen[shard_index(&format!("{i:x}"))] = true;
        }
        assert!(seen.iter().all(|&s| s));
    }
}
