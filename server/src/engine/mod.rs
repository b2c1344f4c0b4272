//! The libtorch side of the server: two dedicated OS threads own every tensor, and the
//! handle the transports submit to (docs/design.md, "Session protocol").
//!
//! The policy (which route, how long to wait, dense or libtorch) is [`crate::batching`]'s; the
//! engine executes it, in rooms:
//!
//! * [`Engine`] (here): the handle. At rest ([`batching::at_rest`], and no step queued or
//!   running) a step with a dense copy runs at once on the caller's thread; with several
//!   sessions busy, steps queue for the inference thread and are batched (running them inline
//!   would serialise them on the transport's threads).
//! * `actor`: the inference thread. It owns the weights of every loaded generation, loads
//!   checkpoints, computes the prior of new sessions, gathers steps while
//!   [`batching::BatchPolicy::next`] says wait, and groups them by model generation.
//! * `forward`: one forward pass per group on the backend the policy picks, with a panicking
//!   pass contained to its group. It writes each session's new state back itself, so a client
//!   that goes away mid-step never leaves its session stuck; steps whose client left before
//!   their batch ran are dropped. MAML and PEARL sessions (docs/serving.md, "MAML and PEARL
//!   sessions") are gathered into the same batches but each runs as its own pass.
//! * `replay`: the replay thread, which runs `sdvt_core::protocol::replay` for posted
//!   trajectories (long jobs that must not stall step batches).
//!
//! Results go back on oneshot channels.

mod actor;
mod forward;
mod replay;

use crate::batching::{self, BatchPolicy};
use crate::errors::ApiError;
use crate::metrics::{ObserveDuration, METRICS};
use crate::models::ModelMeta;
use crate::sessions::SessionCell;
use crate::validation::ValidStep;
use actor::{CreateJob, Job, LoadJob};
use forward::{run_group, step_jobs};
use replay::{ComposeJob, ReplayJob};
use sdvt_core::baselines::BaselineContext;
use sdvt_core::protocol::{AgentState, Belief, StepOutcome, StepRecord};
use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::mpsc;
use std::sync::Arc;
use std::time::{Duration, Instant};
use tokio::sync::oneshot;

#[derive(Debug, Clone)]
pub struct BatchConfig {
    pub policy: BatchPolicy,
    /// libtorch's intra-op threads.
    pub torch_threads: i32,
    pub device: tch::Device,
    /// Pin the inference thread to this CPU (keeps the weights in its caches).
    pub inference_cpu: Option<usize>,
    /// Test hook (docs/serving.md, "Failures inside a forward pass"): a forward pass with a
    /// step whose first observation value is exactly this panics, as a failing kernel would.
    pub fail_forward_on_obs: Option<f32>,
}

/// What a step returns to its caller.
#[derive(Debug, Clone)]
pub struct StepReply {
    pub outcome: StepOutcome,
    pub seq: u64,
    pub steps: u64,
    pub rollouts: u64,
    pub finished: bool,
}

pub struct StepJob {
    pub session: Arc<SessionCell>,
    pub model: Arc<ModelMeta>,
    /// A copy of the session's state; the inference thread steps it and writes it back.
    pub agent: AgentState,
    pub baseline: Option<BaselineContext>,
    pub step: ValidStep,
    pub seq: u64,
    pub enqueued: Instant,
    pub reply: oneshot::Sender<Result<StepReply, ApiError>>,
}

/// A created session's agent, its context (MAML and PEARL) and its prior belief.
pub type NewAgent = (AgentState, Option<BaselineContext>, Belief);

/// The handle the transports use; cloning it is cheap.
#[derive(Clone)]
pub struct Engine {
    jobs: mpsc::Sender<Job>,
    replays: mpsc::Sender<ReplayJob>,
    /// Steps queued or running (on the inference thread or a caller's).
    pending: Arc<AtomicUsize>,
    /// When the last step finished.
    clock: Arc<StepClock>,
    fail_forward_on_obs: Option<f32>,
}

/// When the last step finished and whose it was.
struct StepClock {
    start: Instant,
    /// Nanoseconds since `start`.
    last_done: AtomicU64,
    /// The session of that step (its cell's address), 0 after a batch.
    last_session: AtomicUsize,
}

impl StepClock {
    fn new() -> Self {
        Self { start: Instant::now(), last_done: AtomicU64::new(0), last_session: AtomicUsize::new(0) }
    }

    fn now(&self) -> u64 {
        self.start.elapsed().as_nanos() as u64
    }

    fn done(&self, session: usize) {
        self.last_session.store(session, Ordering::Release);
        self.last_done.store(self.now(), Ordering::Release);
    }

    fn resting_for(&self, session: usize) -> bool {
        let last_session = self.last_session.load(Ordering::Acquire);
        let last_done = Duration::from_nanos(self.last_done.load(Ordering::Acquire));
        batching::at_rest(last_session, last_done, Duration::from_nanos(self.now()), session)
    }
}

fn session_key(session: &Arc<SessionCell>) -> usize {
    Arc::as_ptr(session) as usize
}

/// The answer when an engine thread is gone (the server is stopping).
fn gone() -> ApiError {
    ApiError::unavailable()
}

impl Engine {
    /// Start the inference and replay threads.
    pub fn start(config: BatchConfig) -> std::io::Result<Engine> {
        let (jobs, job_rx) = mpsc::channel();
        let (replays, replay_rx) = mpsc::channel();
        let (threads, fail_forward_on_obs) = (config.torch_threads, config.fail_forward_on_obs);
        let replay_sender = replays.clone();
        let (pending, clock) = (Arc::new(AtomicUsize::new(0)), Arc::new(StepClock::new()));
        let batcher = actor::Batcher::new(config, replay_sender, pending.clone(), clock.clone());
        std::thread::Builder::new().name("sdvt-inference".into()).spawn(move || batcher.run(job_rx))?;
        std::thread::Builder::new()
            .name("sdvt-replay".into())
            .spawn(move || replay::replay_loop(replay_rx, threads))?;
        Ok(Engine { jobs, replays, pending, clock, fail_forward_on_obs })
    }

    /// Load and verify a checkpoint as a new generation of model `id`.
    pub async fn load(&self, id: &str, path: PathBuf) -> Result<Arc<ModelMeta>, ApiError> {
        let (reply, rx) = oneshot::channel();
        self.jobs.send(Job::Load(LoadJob { id: id.to_owned(), path, reply })).map_err(|_| gone())?;
        rx.await.map_err(|_| gone())?
    }

    /// A fresh agent for a session and its prior belief: exactly the belief its first step
    /// will report (the heads at h = 0 with the noise the first step will draw, read from a
    /// copy of the session's stream, so the stream itself is not consumed).
    pub async fn create(&self, model: Arc<ModelMeta>, seed: u64, deterministic: bool) -> Result<NewAgent, ApiError> {
        let (reply, rx) = oneshot::channel();
        self.jobs.send(Job::Create(CreateJob { model, seed, deterministic, reply })).map_err(|_| gone())?;
        rx.await.map_err(|_| gone())?
    }

    /// Run or queue a validated step; its answer goes to the job's reply channel. At rest a
    /// step with a dense copy runs here, on the caller's thread (for about a step's forward).
    /// Gives the job back if the inference thread is gone.
    pub fn submit(&self, job: StepJob) -> Result<(), Box<StepJob>> {
        if let Some(dense) = job.model.dense.clone() {
            let session = session_key(&job.session);
            if self.clock.resting_for(session)
                && self.pending.compare_exchange(0, 1, Ordering::AcqRel, Ordering::Acquire).is_ok()
            {
                METRICS.queue_wait.observe_duration(job.enqueued.elapsed());
                METRICS.batch_size.observe(1.0);
                // The other CPUs are idle at rest: a helper thread takes half of the products.
                let model = dense.with_helper();
                step_jobs(&|jobs: &mut [StepJob]| run_group(&model, jobs), vec![job], self.fail_forward_on_obs);
                self.clock.done(session);
                self.pending.fetch_sub(1, Ordering::AcqRel);
                return Ok(());
            }
        }
        self.pending.fetch_add(1, Ordering::AcqRel);
        self.jobs.send(Job::Step(job)).map_err(|e| {
            self.pending.fetch_sub(1, Ordering::AcqRel);
            match e.0 {
                Job::Step(job) => Box::new(job),
                _ => unreachable!("sent a step"),
            }
        })
    }

    /// The beliefs of a recorded trajectory (core::protocol::replay), one per record.
    pub async fn compose(
        &self,
        model: Arc<ModelMeta>,
        records: Vec<StepRecord>,
        seed: u64,
        field: &'static str,
    ) -> Result<Vec<Belief>, ApiError> {
        let (reply, rx) = oneshot::channel();
        self.replays.send(ReplayJob::Compose(ComposeJob { model, records, seed, field, reply })).map_err(|_| gone())?;
        rx.await.map_err(|_| gone())?
    }
}
