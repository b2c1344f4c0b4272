//! The inference thread (see the engine's module comment): the weights of every loaded
//! generation, checkpoint loading, session priors, and the gathering of steps into batches as
//! [`BatchPolicy`] says.

use super::forward::{contained, run_baseline_group, run_group, step_jobs};
use super::replay::{copy_model, ReplayJob};
use super::{gone, BatchConfig, NewAgent, StepClock, StepJob};
use crate::batching::{groups, Backend, Gathering, Plan, Recent};
use crate::errors::ApiError;
use crate::metrics::{ObserveDuration, METRICS};
use crate::models::ModelMeta;
use crate::sessions::abort_step;
use sdvt_core::baselines::{self, BaselineModel};
use sdvt_core::checkpoint::{self, CheckpointError};
use sdvt_core::protocol::{self, AgentState, Belief, DenseModel, StepModel, StepRequest};
use sdvt_core::SdvtModel;
use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::mpsc::{self, RecvTimeoutError, TryRecvError};
use std::sync::{Arc, Weak};
use std::time::Instant;
use tokio::sync::oneshot;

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

pub(super) struct CreateJob {
    pub(super) model: Arc<ModelMeta>,
    pub(super) seed: u64,
    pub(super) deterministic: bool,
    pub(super) reply: oneshot::Sender<Result<NewAgent, ApiError>>,
}

pub(super) struct LoadJob {
    pub(super) id: String,
    pub(super) path: PathBuf,
    pub(super) reply: oneshot::Sender<Result<Arc<ModelMeta>, ApiError>>,
}

// Steps are nearly every job; boxing them would cost an allocation per step.
#[allow(clippy::large_enum_variant)]
pub(super) enum Job {
    Step(StepJob),
    Create(CreateJob),
    Load(LoadJob),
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

pub(super) struct Batcher {
    config: BatchConfig,
    models: HashMap<u64, Generation>,
    replays: mpsc::Sender<ReplayJob>,
    recent: Recent,
    pending: Arc<AtomicUsize>,
    clock: Arc<StepClock>,
}

impl Batcher {
    pub(super) fn new(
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

    pub(super) fn run(mut self, rx: mpsc::Receiver<Job>) {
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
            let (meta, weights) = match checkpoint::load(&job.path, self.config.device) {
                Err(CheckpointError::OtherKind { .. }) => {
                    let (model, manifest, sha256) =
                        BaselineModel::load(&job.path, self.config.device).map_err(cannot)?;
                    (ModelMeta::baseline(&job.id, &job.path, &model, &manifest, sha256), Weights::Baseline(model))
                }
                loaded => {
                    let loaded = loaded.map_err(cannot)?;
                    let dense = self
                        .config
                        .policy
                        .dense_copy(self.config.device)
                        .then(|| Arc::new(DenseModel::new(&loaded.model)));
                    let meta = ModelMeta::sdvt(&job.id, &job.path, &loaded, dense.clone());
                    // A replay steps one row at a time: the dense copy where there is one
                    // (read-only, so shared with this thread); libtorch's tensors need a copy of
                    // their own.
                    let replica: Box<dyn StepModel + Send> = match &dense {
                        Some(dense) => Box::new(dense.clone()),
                        None => Box::new(copy_model(&loaded.model)?),
                    };
                    let install = ReplayJob::Install { meta: Arc::downgrade(&meta), key: meta.key, model: replica };
                    self.replays.send(install).map_err(|_| gone())?;
                    (meta, Weights::Sdvt { model: loaded.model, dense })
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
