//! Meta-World workers as Ray actors (`--ray-address`; docs/ray.md). The trainer process joins
//! the cluster as a Ray driver through the embedded module `trainer/python/sdvt_ray_actors.py`
//! and each [`RayActor`] answers the same frames ([`super::frame`]) as a worker process, one
//! actor call per request. Requests are submitted before any answer is awaited, so the actors
//! simulate in parallel, as the processes do.
//!
//! An actor that is lost (its process or its node died) is replaced on a live node: the new one
//! gets the same `Init`, then every request since the slots were last given their tasks, and
//! each answer must equal, byte for byte, the one the lost actor gave (Meta-World steps are
//! deterministic given the seed, the task and the actions). Then the requests in flight are
//! sent again. The affected meta-episodes are simulated again and the run goes on with the
//! same frames; an answer that differs stops the run with an error.

use super::frame::{Op, Status};
use super::worker::{embedded_module, use_build_python_home};
use anyhow::{bail, Context};
use pyo3::prelude::*;
use pyo3::types::PyBytes;
use std::collections::VecDeque;
use std::sync::OnceLock;

const MODULE: &str = include_str!("../../python/sdvt_ray_actors.py");
const WORKER_MODULE: &str = include_str!("../../python/sdvt_metaworld_worker.py");
/// The status `sdvt_ray_actors.wait` answers for a lost actor (besides `Status`).
const LOST: u8 = 2;
/// Replacements of one actor before the run gives up.
const MAX_REPLACEMENTS: usize = 3;

/// Where the workers go: a Ray cluster, and how many actors (the slots are split among them
/// as among worker processes).
#[derive(Debug, Clone, PartialEq)]
pub struct RayPlacement {
    /// `ray.init` address of a running cluster (`ray://`, `HOST:PORT`, `auto`), or `local`.
    pub address: String,
    /// Actors (default: as worker processes, min(slots, 10)).
    pub actors: Option<usize>,
    /// Or slots per actor: ceil(slots / this) actors.
    pub envs_per_actor: Option<usize>,
    /// CPUs each actor asks Ray for.
    pub cpus_per_actor: f64,
}

impl RayPlacement {
    /// The number of actors for `slots` slots, if the placement says.
    pub fn actors_for(&self, slots: usize) -> Option<usize> {
        self.actors.or(self.envs_per_actor.map(|m| slots.div_ceil(m.max(1))))
    }
}

fn module(py: Python<'_>) -> anyhow::Result<&Bound<'_, PyModule>> {
    static MODULE_REF: OnceLock<Py<PyModule>> = OnceLock::new();
    if MODULE_REF.get().is_none() {
        let loaded = embedded_module(py, MODULE, c"sdvt_ray_actors.py", c"sdvt_ray_actors")
            .map_err(|message| anyhow::anyhow!(message))?;
        let _ = MODULE_REF.set(loaded.unbind());
    }
    Ok(MODULE_REF.get().expect("set above").bind(py))
}

fn py_error(py: Python<'_>, doing: &str, e: PyErr) -> anyhow::Error {
    let tb = e.traceback(py).and_then(|tb| tb.format().ok()).unwrap_or_default();
    anyhow::anyhow!("{doing}: {tb}{e}")
}

static CONNECTED: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

/// Join the cluster (once per process); returns its GCS address.
pub fn connect(address: &str) -> anyhow::Result<String> {
    use_build_python_home();
    CONNECTED.store(true, std::sync::atomic::Ordering::Relaxed);
    Python::with_gil(|py| {
        let python = env!("SDVT_PYTHON");
        let gcs = module(py)?.call_method1("connect", (address, python));
        gcs.and_then(|g| g.extract::<String>())
            .map_err(|e| py_error(py, &format!("joining the Ray cluster at `{address}` (docs/ray.md)"), e))
    })
}

/// Leave the cluster if this process joined one (call before exiting, after the pools are
/// dropped).
pub fn shutdown() {
    if CONNECTED.swap(false, std::sync::atomic::Ordering::Relaxed) {
        Python::with_gil(|py| {
            if let Ok(m) = module(py) {
                if let Err(e) = m.call_method0("shutdown") {
                    eprintln!("{}", py_error(py, "leaving the Ray cluster", e));
                }
            }
        });
    }
}

/// The requests an actor answered since its slots were last given their tasks (and its
/// `Init`): what a replacement must be sent to reach the same state.
#[derive(Default)]
struct Journal {
    /// The `Init` payload, with the benchmark's task lists (so a replacement need not build it).
    init: Vec<u8>,
    /// (op, payload, answer) since the first `SetTask` after a step or reset.
    since_tasks: Vec<(Op, Vec<u8>, Vec<u8>)>,
    tasking: bool,
}

impl Journal {
    fn record(&mut self, op: Op, payload: &[u8], answer: &[u8]) {
        match op {
            Op::Init => self.init = init_with_task_lists(payload, answer),
            Op::SetTask => {
                if !self.tasking {
                    self.since_tasks.clear();
                    self.tasking = true;
                }
                self.since_tasks.push((op, payload.to_vec(), answer.to_vec()));
            }
            _ => {
                self.tasking = false;
                self.since_tasks.push((op, payload.to_vec(), answer.to_vec()));
            }
        }
    }
}

/// An `Init` request is [json length][json][task lists]; the first worker gets no task lists
/// and answers [info length][info][task lists]: a replacement gets them in its request.
fn init_with_task_lists(payload: &[u8], answer: &[u8]) -> Vec<u8> {
    let length = |b: &[u8]| b.get(..4).map_or(0, |n| u32::from_le_bytes(n.try_into().unwrap()) as usize);
    let request_head = 4 + length(payload);
    if payload.len() > request_head {
        return payload.to_vec();
    }
    let answer_head = (4 + length(answer)).min(answer.len());
    [&payload[..request_head.min(payload.len())], &answer[answer_head..]].concat()
}

/// The versions part of an `Init` answer ([length][info json]...), for comparing actors.
fn versions_of(answer: &[u8]) -> Option<serde_json::Value> {
    let n = u32::from_le_bytes(answer.get(..4)?.try_into().ok()?) as usize;
    let info: serde_json::Value = serde_json::from_slice(answer.get(4..4 + n)?).ok()?;
    info.get("versions").cloned()
}

/// One worker's slots in a Ray actor.
pub struct RayActor {
    index: usize,
    cpus: f64,
    actor: Py<PyAny>,
    in_flight: VecDeque<(Op, Vec<u8>, Py<PyAny>)>,
    journal: Journal,
    versions: Option<serde_json::Value>,
    replacements: usize,
}

impl RayActor {
    pub fn start(index: usize, cpus: f64) -> anyhow::Result<Self> {
        let actor = Self::new_actor(cpus).with_context(|| format!("starting Meta-World actor {index}"))?;
        Ok(Self {
            index,
            cpus,
            actor,
            in_flight: VecDeque::new(),
            journal: Journal::default(),
            versions: None,
            replacements: 0,
        })
    }

    fn new_actor(cpus: f64) -> anyhow::Result<Py<PyAny>> {
        Python::with_gil(|py| {
            let actor = module(py)?.call_method1("start", (WORKER_MODULE, cpus));
            actor.map(Bound::unbind).map_err(|e| py_error(py, "starting a Ray actor", e))
        })
    }

    fn submit(&self, op: Op, payload: &[u8]) -> anyhow::Result<Py<PyAny>> {
        Python::with_gil(|py| {
            let args = (self.actor.bind(py), op as u8, PyBytes::new(py, payload));
            let r = module(py)?.call_method1("submit", args);
            r.map(Bound::unbind).map_err(|e| py_error(py, "submitting to a Ray actor", e))
        })
    }

    fn wait(reference: &Py<PyAny>, buf: &mut Vec<u8>) -> anyhow::Result<u8> {
        Python::with_gil(|py| {
            let answer = module(py)?.call_method1("wait", (reference.bind(py),));
            let (status, bytes) = answer
                .and_then(|a| a.extract::<(u8, Vec<u8>)>())
                .map_err(|e| py_error(py, "waiting for a Ray actor", e))?;
            *buf = bytes;
            Ok(status)
        })
    }

    pub fn send(&mut self, op: Op, parts: &[&[u8]]) -> anyhow::Result<()> {
        let payload = parts.concat();
        let reference = self.submit(op, &payload)?;
        self.in_flight.push_back((op, payload, reference));
        Ok(())
    }

    /// The answer to the oldest request in flight; a lost actor is replaced and the request
    /// answered by its replacement.
    pub fn recv(&mut self, buf: &mut Vec<u8>) -> anyhow::Result<()> {
        let status = loop {
            let (_, _, reference) = self.in_flight.front().context("no request in flight")?;
            match Self::wait(reference, buf)? {
                LOST => self.replace(&String::from_utf8_lossy(buf))?,
                status => break status,
            }
        };
        let (op, payload, _) = self.in_flight.pop_front().expect("checked above");
        if status != Status::Ok as u8 {
            bail!("Meta-World actor {} raised:\n{}", self.index, String::from_utf8_lossy(buf).trim_end());
        }
        if op == Op::Init {
            self.check_versions(buf)?;
        }
        self.journal.record(op, &payload, buf);
        Ok(())
    }

    /// Every actor must run the versions the first one reported (they are the run's record).
    fn check_versions(&mut self, answer: &[u8]) -> anyhow::Result<()> {
        let versions = versions_of(answer).context("an Init answer without versions")?;
        match &self.versions {
            Some(first) if *first != versions => bail!(
                "the replacement of Meta-World actor {} runs other versions ({versions}) than the actor it \
                 replaces ({first}): every node needs the same packages (docs/ray.md)",
                self.index
            ),
            _ => self.versions = Some(versions),
        }
        Ok(())
    }

    /// Start a new actor and bring it to the lost one's state; then resubmit what was in flight.
    fn replace(&mut self, cause: &str) -> anyhow::Result<()> {
        self.replacements += 1;
        if self.replacements > MAX_REPLACEMENTS {
            bail!("Meta-World actor {} was lost {} times; the last time: {cause}", self.index, self.replacements);
        }
        let replayed = self.journal.since_tasks.len();
        eprintln!(
            "Meta-World actor {} lost ({}); starting a replacement and replaying {replayed} requests",
            self.index,
            cause.lines().next().unwrap_or("no reason given")
        );
        self.actor = Self::new_actor(self.cpus)?;
        let mut buf = Vec::new();
        let init = self.submit(Op::Init, &self.journal.init)?;
        let references: Vec<Py<PyAny>> = std::iter::once(Ok(init))
            .chain(self.journal.since_tasks.iter().map(|(op, payload, _)| self.submit(*op, payload)))
            .collect::<anyhow::Result<_>>()?;
        for (k, reference) in references.iter().enumerate() {
            let status = Self::wait(reference, &mut buf)?;
            if status == LOST {
                return self.replace(&String::from_utf8_lossy(&buf));
            }
            anyhow::ensure!(
                status == Status::Ok as u8,
                "the replacement of Meta-World actor {} raised while replaying:\n{}",
                self.index,
                String::from_utf8_lossy(&buf).trim_end()
            );
            if k == 0 {
                self.check_versions(&buf)?;
            } else {
                let (op, _, expected) = &self.journal.since_tasks[k - 1];
                anyhow::ensure!(
                    buf == *expected,
                    "the replacement of Meta-World actor {} answered replayed request {k} ({op:?}) differently \
                     than the lost actor: the frames cannot be reproduced (docs/ray.md)",
                    self.index
                );
            }
        }
        let in_flight: Vec<(Op, Vec<u8>)> = self.in_flight.drain(..).map(|(op, payload, _)| (op, payload)).collect();
        for (op, payload) in in_flight {
            let reference = self.submit(op, &payload)?;
            self.in_flight.push_back((op, payload, reference));
        }
        Ok(())
    }

    /// Kill the actor (tests: a lost actor).
    pub fn kill(&mut self) -> anyhow::Result<()> {
        Python::with_gil(|py| {
            let r = module(py)?.call_method1("kill", (self.actor.bind(py),));
            r.map(drop).map_err(|e| py_error(py, "killing a Ray actor", e))
        })
    }
}

impl Drop for RayActor {
    fn drop(&mut self) {
        let _ = self.kill();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_replacement_init_carries_the_task_lists_the_first_worker_answered() {
        let json = br#"{"slots":2}"#;
        let request = [&(json.len() as u32).to_le_bytes()[..], json].concat();
        let info = br#"{"versions":{"metaworld":"3.1.1"}}"#;
        let answer = [&(info.len() as u32).to_le_bytes()[..], info, b"LISTS"].concat();
        assert_eq!(init_with_task_lists(&request, &answer), [&request[..], b"LISTS"].concat());
        // A worker that was sent the lists keeps its request as it was.
        let with_lists = [&request[..], b"SENT"].concat();
        assert_eq!(init_with_task_lists(&with_lists, &answer[..4 + info.len()]), with_lists);
        assert_eq!(versions_of(&answer), Some(serde_json::json!({"metaworld": "3.1.1"})));
    }

    #[test]
    fn the_journal_restarts_when_the_slots_get_new_tasks() {
        let mut journal = Journal::default();
        journal.record(Op::SetTask, b"t0", b"");
        journal.record(Op::Reset, b"r0", b"o0");
        journal.record(Op::Step, b"a", b"o1");
        assert_eq!(journal.since_tasks.len(), 3);
        journal.record(Op::SetTask, b"t1", b"");
        journal.record(Op::SetTask, b"t2", b"");
        journal.record(Op::Reset, b"r1", b"o2");
        let ops: Vec<Op> = journal.since_tasks.iter().map(|(op, _, _)| *op).collect();
        assert_eq!(ops, [Op::SetTask, Op::SetTask, Op::Reset]);
    }
}
