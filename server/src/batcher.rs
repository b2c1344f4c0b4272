//! The libtorch side of the server: two dedicated OS threads own every tensor.
//!
//! The policy (which route, how long to wait, dense or libtorch) is [`crate::batching`]'s; this
//! module executes it.
//!
//! * The inference thread (the batcher) owns the weights of every loaded generation. Steps
//!   (and session creations, which compute the prior belief) arrive on a channel; it gathers
//!   them while [`BatchPolicy::next`] says wait, groups them by model generation and runs ONE
//!   `sdvt_core::protocol::step` per group, on the backend [`BatchPolicy::backend`] picks. It
//!   also loads checkpoints.
//! * At rest ([`batching::at_rest`], and no step queued or running) a step with a dense copy
//!   runs at once on the caller's thread instead. With several sessions busy, steps queue and
//!   are batched (running them inline would serialise them on the transport's threads).
//!   It writes each session's new state back itself, so a client that goes away mid-step never
//!   leaves its session stuck; steps whose client left before their batch ran are dropped.
//! * MAML and PEARL sessions (docs/serving.md, "MAML and PEARL sessions") queue like every
//!   step and are gathered into the same batches, but each runs as its own forward pass
//!   (`sdvt_core::baselines::step` on libtorch): libtorch picks its kernels by shape, so a
//!   row's bits would depend on the rows beside it, and adapted MAML sessions have weights of
//!   their own anyway.
//! * The replay thread runs `sdvt_core::protocol::replay` for posted trajectories (long jobs
//!   that must not stall step batches), on each generation's dense copy on the CPU (a replay
//!   steps one row at a time; the copy is read-only and shared), else on its own copy of the
//!   libtorch weights.
//!
//! Results go back on oneshot channels.

use crate::batching::{self, Backend, BatchPolicy, Gathering, Plan, Recent};
use crate::errors::{ApiError, Code};
use crate::metrics::METRICS;
use crate::models::ModelMeta;
use crate::sessions::{abort_step, complete_step, SessionCell};
use crate::validation::ValidStep;
use sdvt_core::baselines::{self, BaselineContext, BaselineModel};
use sdvt_core::checkpoint::{self, CheckpointError};
use sdvt_core::protocol::{self, AgentState, Belief, DenseModel, StepModel, StepOutcome, StepRecord, StepRequest};
use sdvt_core::SdvtModel;
use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::mpsc::{self, RecvTimeoutError, TryRecvError};
use std::sync::{Arc, Weak};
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

/// Pin the calling thread to one CPU.
fn pin_to_cpu(cpu: usize) -> std::io::Result<()> {
    if cpu >= libc::CPU_SETSIZE as usize {
        return Err(std::io::Error::new(std::io::ErrorKind::InvalidInput, "CPU index out of range"));
    }
    // SAFETY: cpu_set_t is plain data (all-zero is the empty set); CPU_SET writes inside it
    // (the index is checked above); sched_setaffinity(0, ...) reads it for the calling thread.
    let rc = unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        libc::CPU_SET(cpu, &mut set);
        libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set)
    };
    if rc == 0 {
        Ok(())
    } else {
        Err(std::io::Error::last_os_error())
    }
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
    /// A copy of the session's state; the batcher steps it and writes it back.
    pub agent: AgentState,
    pub baseline: Option<BaselineContext>,
    pub step: ValidStep,
    pub seq: u64,
    pub enqueued: Instant,
    pub reply: oneshot::Sender<Result<StepReply, ApiError>>,
}

struct CreateJob {
    model: Arc<ModelMeta>,
    seed: u64,
    deterministic: bool,
    reply: oneshot::Sender<Result<NewAgent, ApiError>>,
}

/// A created session's agent, its context (MAML and PEARL) and its prior belief.
pub type NewAgent = (AgentState, Option<BaselineContext>, Belief);

struct LoadJob {
    id: String,
    path: PathBuf,
    reply: oneshot::Sender<Result<Arc<ModelMeta>, ApiError>>,
}

// Steps are nearly every job; boxing them would cost an allocation per step.
#[allow(clippy::large_enum_variant)]
enum Job {
    Step(StepJob),
    Create(CreateJob),
    Load(LoadJob),
}

struct ComposeJob {
    model: Arc<ModelMeta>,
    records: Vec<StepRecord>,
    seed: u64,
    /// `steps` (gRPC) or `trajectory` (REST): how errors name the offending record.
    field: &'static str,
    reply: oneshot::Sender<Result<Vec<Belief>, ApiError>>,
}

enum ReplayJob {
    Install { meta: Weak<ModelMeta>, key: u64, model: Box<dyn StepModel + Send> },
    Compose(ComposeJob),
}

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
        let batcher = Batcher::new(config, replay_sender, pending.clone(), clock.clone());
        std::thread::Builder::new().name("sdvt-inference".into()).spawn(move || batcher.run(job_rx))?;
        std::thread::Builder::new().name("sdvt-replay".into()).spawn(move || replay_loop(replay_rx, threads))?;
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

/// The prior beliefs of fresh agents: the belief of a first step (h = 0, nothing encoded)
/// taken by copies of them, so that their streams are not consumed. The first step then
/// reports exactly this belief.
fn priors(model: &dyn StepModel, agents: &[AgentState]) -> Result<Vec<Belief>, ApiError> {
    let mut copies = agents.to_vec();
    let obs = vec![0.0; model.shape().obs_dim];
    let requests: Vec<StepRequest> = copies.iter().map(|_| StepRequest::First { obs: &obs }).collect();
    let mut refs: Vec<&mut AgentState> = copies.iter_mut().collect();
    let outcomes = protocol::step(model, &mut refs, &requests, false)
        .map_err(|(_, e)| ApiError::internal(format!("prior belief: {e}")))?;
    Ok(outcomes.into_iter().map(|o| o.belief).collect())
}

/// An independent copy of a model's weights (for the replay thread).
fn copy_model(src: &SdvtModel) -> Result<SdvtModel, ApiError> {
    let mut model = SdvtModel::new(&src.config, src.dims, src.device(), 0);
    model.vs.copy(&src.vs).map_err(|e| ApiError::internal(format!("copying weights: {e}")))?;
    model.policy.set_normalisers(src.policy.normalisers().clone());
    Ok(model)
}

static NEXT_KEY: AtomicU64 = AtomicU64::new(1);

/// What steps a generation's sessions (one per loaded generation: the variants' sizes do not
/// matter).
#[allow(clippy::large_enum_variant)]
enum Weights {
    /// The SDVT family, and its dense copy for small CPU batches (None on other devices or
    /// when disabled).
    Sdvt {
        model: SdvtModel,
        dense: Option<Arc<DenseModel>>,
    },
    Baseline(BaselineModel),
}

/// One loaded generation's weights on the inference thread.
struct Generation {
    meta: Weak<ModelMeta>,
    weights: Weights,
}

struct Batcher {
    config: BatchConfig,
    models: HashMap<u64, Generation>,
    replays: mpsc::Sender<ReplayJob>,
    recent: Recent,
    pending: Arc<AtomicUsize>,
    clock: Arc<StepClock>,
}

impl Batcher {
    fn new(
        config: BatchConfig,
        replays: mpsc::Sender<ReplayJob>,
        pending: Arc<AtomicUsize>,
        clock: Arc<StepClock>,
    ) -> Self {
        Self { config, models: HashMap::new(), replays, recent: Recent::default(), pending, clock }
    }

    /// What a batch of `rows` SDVT steps runs on ([`BatchPolicy::backend`]).
    fn backend<'a>(&self, model: &'a SdvtModel, dense: &'a Option<Arc<DenseModel>>, rows: usize) -> &'a dyn StepModel {
        match (self.config.policy.backend(dense.is_some(), rows), dense) {
            (Backend::Dense, Some(dense)) => dense.as_ref(),
            _ => model,
        }
    }

    fn run(mut self, rx: mpsc::Receiver<Job>) {
        tch::set_num_threads(self.config.torch_threads);
        if let Some(cpu) = self.config.inference_cpu {
            match pin_to_cpu(cpu) {
                Ok(()) => tracing::info!(cpu, "inference thread pinned"),
                Err(e) => tracing::warn!(cpu, error = %e, "cannot pin the inference thread"),
            }
        }
        let max_batch = self.config.policy.max_batch;
        let mut steps = Vec::with_capacity(max_batch);
        let mut creates = Vec::new();
        let mut loads = Vec::new();
        while let Ok(first) = rx.recv() {
            let enqueued = match &first {
                Job::Step(job) => Some(job.enqueued),
                _ => None,
            };
            let deadline = self.config.policy.deadline(enqueued, Instant::now());
            let mut open = true;
            let mut push = |job: Job, steps: &mut Vec<StepJob>| match job {
                Job::Step(job) => steps.push(job),
                Job::Create(job) => creates.push(job),
                Job::Load(job) => loads.push(job),
            };
            push(first, &mut steps);
            let expected = self.recent.largest();
            loop {
                while steps.len() < max_batch {
                    match rx.try_recv() {
                        Ok(job) => push(job, &mut steps),
                        Err(TryRecvError::Empty) => break,
                        Err(TryRecvError::Disconnected) => {
                            open = false;
                            break;
                        }
                    }
                }
                if !open {
                    break;
                }
                let batch = Gathering { steps: steps.len(), deadline, expected };
                let wait = match self.config.policy.next(&batch, Instant::now()) {
                    Plan::Run => break,
                    Plan::Wait(wait) => wait,
                };
                match rx.recv_timeout(wait) {
                    Ok(job) => push(job, &mut steps),
                    Err(RecvTimeoutError::Timeout) => break,
                    Err(RecvTimeoutError::Disconnected) => {
                        open = false;
                        break;
                    }
                }
            }
            for job in loads.drain(..) {
                self.load(job);
            }
            if !creates.is_empty() {
                self.create(std::mem::take(&mut creates));
            }
            if !steps.is_empty() {
                self.recent.record(steps.len());
                self.steps(&mut steps);
            }
            self.models.retain(|_, generation| generation.meta.strong_count() > 0);
            if !open {
                break;
            }
        }
    }

    fn load(&mut self, job: LoadJob) {
        let result = contained("loading a checkpoint", || {
            let cannot = |e: CheckpointError| {
                ApiError::precondition("model", format!("model `{}`: cannot load the checkpoint: {e}", job.id))
            };
            let meta = |sha256, info, config, manifest_json, dims, sizes: [usize; 3], dense, param_lens| {
                let [hidden_size, num_subtasks, latent_dim] = sizes;
                Arc::new(ModelMeta {
                    key: NEXT_KEY.fetch_add(1, Ordering::Relaxed),
                    id: job.id.clone(),
                    path: job.path.clone(),
                    sha256,
                    info,
                    config,
                    manifest_json,
                    dims,
                    hidden_size,
                    num_subtasks,
                    latent_dim,
                    dense,
                    param_lens,
                })
            };
            let (meta, weights) = match checkpoint::load(&job.path, self.config.device) {
                Err(CheckpointError::OtherKind { .. }) => {
                    let (model, manifest, sha256) =
                        BaselineModel::load(&job.path, self.config.device).map_err(cannot)?;
                    let actor = model.actor();
                    let param_lens = match &model {
                        BaselineModel::Maml(policy) => policy.params().iter().map(|p| p.numel()).collect(),
                        BaselineModel::Pearl(_) => Vec::new(),
                    };
                    let json = serde_json::to_string(&manifest).unwrap_or_default();
                    let sizes = [0, 0, actor.z_dim()];
                    let meta =
                        meta(sha256, manifest.info, manifest.config, json, manifest.dims, sizes, None, param_lens);
                    (meta, Weights::Baseline(model))
                }
                loaded => {
                    let loaded = loaded.map_err(cannot)?;
                    let model = loaded.model;
                    let dense =
                        self.config.policy.dense_copy(self.config.device).then(|| Arc::new(DenseModel::new(&model)));
                    let json = serde_json::to_string(&loaded.manifest).unwrap_or_default();
                    let encoder = &model.encoder;
                    let sizes = [encoder.hidden_size, encoder.num_subtasks, encoder.latent_dim];
                    let m = loaded.manifest;
                    let meta =
                        meta(loaded.sha256, m.info, m.config, json, model.dims, sizes, dense.clone(), Vec::new());
                    // A replay steps one row at a time: the dense copy where there is one
                    // (read-only, so shared with this thread); libtorch's tensors need a copy of
                    // their own.
                    let replica: Box<dyn StepModel + Send> = match &dense {
                        Some(dense) => Box::new(dense.clone()),
                        None => Box::new(copy_model(&model)?),
                    };
                    let install = ReplayJob::Install { meta: Arc::downgrade(&meta), key: meta.key, model: replica };
                    self.replays.send(install).map_err(|_| gone())?;
                    (meta, Weights::Sdvt { model, dense })
                }
            };
            self.models.insert(meta.key, Generation { meta: Arc::downgrade(&meta), weights });
            Ok(meta)
        })
        .unwrap_or_else(|()| Err(ApiError::internal(format!("loading model `{}` failed", job.id))));
        let _ = job.reply.send(result);
    }

    fn create(&mut self, jobs: Vec<CreateJob>) {
        for (key, group) in groups(jobs, |job| job.model.key) {
            let Some(generation) = self.models.get(&key) else {
                for job in group {
                    let _ = job.reply.send(Err(ApiError::internal("the model is not loaded")));
                }
                continue;
            };
            let (model, dense) = match &generation.weights {
                Weights::Baseline(model) => {
                    for job in group {
                        let (agent, context) = baselines::new_agent(model.actor(), job.seed, job.deterministic);
                        let _ = job.reply.send(Ok((agent, Some(context), baselines::prior(model.actor()))));
                    }
                    continue;
                }
                Weights::Sdvt { model, dense } => (model, dense),
            };
            let model = self.backend(model, dense, group.len());
            let agents: Vec<AgentState> =
                group.iter().map(|job| AgentState::new(model, job.seed, job.deterministic)).collect();
            let result = contained("computing priors", || priors(model, &agents))
                .unwrap_or_else(|()| Err(ApiError::internal("computing the session's prior failed")));
            for (i, (job, agent)) in group.into_iter().zip(agents).enumerate() {
                let _ = job.reply.send(result.as_ref().map(|p| (agent, None, p[i].clone())).map_err(Clone::clone));
            }
        }
    }

    fn steps(&mut self, jobs: &mut Vec<StepJob>) {
        let count = jobs.len();
        self.steps_of(jobs);
        self.clock.done(0);
        self.pending.fetch_sub(count, Ordering::AcqRel);
    }

    fn steps_of(&mut self, jobs: &mut Vec<StepJob>) {
        let started = Instant::now();
        let mut live = Vec::with_capacity(jobs.len());
        for job in jobs.drain(..) {
            if job.reply.is_closed() {
                // The client went away (deadline, cancellation) before the batch ran.
                abort_step(&job.session);
            } else {
                METRICS.queue_wait.observe_duration(started.saturating_duration_since(job.enqueued));
                live.push(job);
            }
        }
        if live.is_empty() {
            return;
        }
        METRICS.batch_size.observe(live.len() as f64);
        for (key, group) in groups(live, |job| job.model.key) {
            self.step_group(key, group);
        }
    }

    fn step_group(&mut self, key: u64, group: Vec<StepJob>) {
        let Some(generation) = self.models.get(&key) else {
            for job in group {
                abort_step(&job.session);
                let _ = job.reply.send(Err(ApiError::internal("the session's model is not loaded")));
            }
            return;
        };
        let fail_on_obs = self.config.fail_forward_on_obs;
        match &generation.weights {
            Weights::Sdvt { model, dense } => {
                let model = self.backend(model, dense, group.len());
                step_jobs(&|jobs: &mut [StepJob]| run_group(model, jobs), group, fail_on_obs);
            }
            Weights::Baseline(model) => {
                step_jobs(&|jobs: &mut [StepJob]| run_baseline_group(model, jobs), group, fail_on_obs)
            }
        }
    }
}

/// Computes the outcomes of a group's steps, in order, stepping the jobs' copies of their
/// sessions' state; a refused step is given back by its index.
type Forward<'a> = dyn Fn(&mut [StepJob]) -> Result<Vec<StepOutcome>, (usize, ApiError)> + 'a;

/// One forward pass for steps of one model generation; each session's new state is written
/// back and each step answered. A step the core refuses (validation makes this unexpected) is
/// answered alone and the others run without it. A forward pass that panics fails the steps of
/// this group only: each is answered INTERNAL and its session keeps its previous state.
fn step_jobs(run: &Forward, mut group: Vec<StepJob>, fail_on_obs: Option<f32>) {
    // Steps whose client has gone are not computed; their sessions stay as they were.
    group.retain(|job| {
        let gone = job.reply.is_closed();
        if gone {
            abort_step(&job.session);
            METRICS.steps_cancelled_total.fetch_add(1, Ordering::Relaxed);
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
            METRICS.forward_failures_total.fetch_add(1, Ordering::Relaxed);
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
                METRICS.steps_total.fetch_add(outcomes.len() as u64, Ordering::Relaxed);
                for (job, outcome) in group.drain(..).zip(outcomes) {
                    let StepJob { session, agent, baseline, seq, reply, .. } = job;
                    if !(outcome.is_finite() && agent.is_finite()) {
                        // Keep the session's previous state: it can retry or close.
                        abort_step(&session);
                        drop(session);
                        METRICS.steps_non_finite_total.fetch_add(1, Ordering::Relaxed);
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

/// Split items into runs of equal keys (sorted by key, stable within a key).
fn groups<T>(mut items: Vec<T>, key: impl Fn(&T) -> u64) -> Vec<(u64, Vec<T>)> {
    items.sort_by_key(|item| key(item));
    let mut out: Vec<(u64, Vec<T>)> = Vec::new();
    for item in items {
        let k = key(&item);
        match out.last_mut() {
            Some((last, group)) if *last == k => group.push(item),
            _ => out.push((k, vec![item])),
        }
    }
    out
}

/// Runs `work`, turning a panic into an error (logged with what failed) so that the thread
/// running it, and the sessions of other batches, carry on.
fn contained<T>(what: &str, work: impl FnOnce() -> T) -> Result<T, ()> {
    std::panic::catch_unwind(std::panic::AssertUnwindSafe(work)).map_err(|payload| {
        let message = crate::logging::panic_message(payload.as_ref());
        tracing::error!(panic = %message, "{what} failed; its requests get INTERNAL, the server carries on");
    })
}

/// SDVT steps: one `protocol::step` for the whole group.
fn run_group(model: &dyn StepModel, group: &mut [StepJob]) -> Result<Vec<StepOutcome>, (usize, ApiError)> {
    let mut requests = Vec::with_capacity(group.len());
    let mut agents = Vec::with_capacity(group.len());
    for StepJob { step, agent, .. } in group.iter_mut() {
        requests.push(step.request());
        agents.push(agent);
    }
    protocol::step(model, &mut agents, &requests, false).map_err(|(i, e)| (i, ApiError::protocol(&e, "")))
}

/// MAML and PEARL steps: one `baselines::step` per session (see the module's comment).
fn run_baseline_group(model: &BaselineModel, group: &mut [StepJob]) -> Result<Vec<StepOutcome>, (usize, ApiError)> {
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

fn replay_loop(rx: mpsc::Receiver<ReplayJob>, threads: i32) {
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
                        METRICS.compositions_cancelled_total.fetch_add(1, Ordering::Relaxed);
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
