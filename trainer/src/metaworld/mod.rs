//! Meta-World v3 (metaworld 3.1.1, MuJoCo 3.3.0) through worker processes.
//!
//! The GIL would serialise environments stepped from threads, so a [`MetaWorldPool`] starts W
//! copies of this program (`sdvt-train metaworld-worker`, a hidden subcommand) that embed
//! Python through pyo3 ([`worker`]) and each host a contiguous block of slots. Parent and
//! worker talk in frames over the child's stdin/stdout ([`frame`]). A step sends every worker
//! its slots' clipped actions before reading any answer, so the workers simulate in parallel.
//!
//! Seeding goes through the benchmark: `metaworld.ML10(seed)` (ML45, ML1) draws the 50 goal
//! variants per class from its seed; `env.reset(seed=...)` would not fix them. The first
//! worker builds the benchmark (about 11 s for ML10, 40 s for ML45 on one core) and the other
//! workers (and later pools of this process) receive its pickled task lists. Environments are
//! created when a slot first needs their class and kept in a small per-worker LRU cache, so an
//! ML45 worker does not hold 45 environments. Goals are hidden (`partially_observable`, and the
//! worker checks that dims 36..39 are zero after every reset and step); the raw environment
//! class is used, so nothing ends an episode on success; v3 refuses to step past 500, and the
//! rollout loop resets explicitly after every rollout.
//!
//! With `--ray-address` the workers are Ray actors instead, spread over a cluster's nodes and
//! answering the same frames ([`ray`]); a lost actor is replaced without stopping the run.
//!
//! A worker that raises is reported with its Python traceback, one that dies with its exit
//! status. The run then stops with an error: the periodic checkpoints are written atomically,
//! so the last one stays intact and `sdvt-train resume` continues from it.

pub mod frame;
pub mod ray;
pub mod worker;

use crate::env::{Benchmark, EnvPool, TaskInstance};
use anyhow::{anyhow, bail, Context};
use frame::{read_frame, write_frame, Op, Status};
use sdvt_core::checkpoint::BenchmarkRecord;
use sdvt_core::config::{BenchmarkName, MetaWorldSet};
use std::collections::{BTreeMap, HashMap};
use std::io::{BufReader, BufWriter};
use std::path::PathBuf;
use std::process::{Child, ChildStdin, ChildStdout, Command, Stdio};
use std::sync::{Arc, Mutex, OnceLock};
use std::time::{Duration, Instant};

pub const OBS_DIM: usize = 39;
pub const ACTION_DIM: usize = 4;
pub const NUM_VARIANTS: u32 = 50;
/// Meta-World v3 raises when stepped past this many steps without a reset.
pub const MAX_PATH_LENGTH: usize = 500;
/// The reward version used unless a checkpoint records another (v3 has v1 and v2).
pub const DEFAULT_REWARD_VERSION: &str = "v2";
/// The versions this build is tested with; others work but are warned about.
pub const EXPECTED_METAWORLD: &str = "3.1.1";
pub const EXPECTED_MUJOCO: &str = "3.3.0";
/// The paper's number of worker processes.
pub const DEFAULT_WORKERS: usize = 10;

/// N_train of a Meta-World benchmark (for K); an ML1 task must be spelt as v3 names its tasks.
pub fn num_train_tasks(set: &MetaWorldSet) -> anyhow::Result<usize> {
    match set {
        MetaWorldSet::Ml10 => Ok(10),
        MetaWorldSet::Ml45 => Ok(45),
        MetaWorldSet::Ml1(task) => {
            anyhow::ensure!(
                *task == task.to_lowercase() && task.ends_with("-v3"),
                "Meta-World task names are lower-case and end in -v3 (e.g. metaworld:ML1/reach-v3), not `{task}`"
            );
            Ok(1)
        }
    }
}

/// How a pool starts its workers: a value the command line builds and hands down to every pool
/// it starts (training, interim and final evaluations).
#[derive(Debug, Clone, Default)]
pub struct PoolOptions {
    /// Worker processes, or Ray actors when the placement does not say (default: min(slots, 10)).
    pub workers: Option<usize>,
    /// The `sdvt-train` binary to start (default: this executable, or `$SDVT_TRAIN_BIN`).
    pub exe: Option<PathBuf>,
    /// Idle environments a worker keeps (default: its slots + 2).
    pub env_cache: Option<usize>,
    /// v1 or v2 (default v2).
    pub reward_version: Option<String>,
    /// Ray actors instead of processes (default: local processes).
    pub ray: Option<ray::RayPlacement>,
}

fn worker_exe(options: &PoolOptions) -> anyhow::Result<PathBuf> {
    if let Some(exe) = &options.exe {
        return Ok(exe.clone());
    }
    if let Some(exe) = std::env::var_os("SDVT_TRAIN_BIN") {
        return Ok(exe.into());
    }
    let me = std::env::current_exe().context("finding this executable to start Meta-World workers")?;
    let name = me.file_stem().map(|s| s.to_string_lossy().to_string()).unwrap_or_default();
    // Other binaries of the build (metaworld-bench) use the sdvt-train beside them.
    let sibling = me.with_file_name("sdvt-train");
    if name != "sdvt-train" && sibling.is_file() {
        return Ok(sibling);
    }
    anyhow::ensure!(
        name == "sdvt-train",
        "Meta-World workers are `sdvt-train metaworld-worker` processes; set SDVT_TRAIN_BIN to the sdvt-train binary \
         (this executable is {})",
        me.display()
    );
    Ok(me)
}

/// Pickled task lists per (benchmark, seed), built once per process by the first worker.
type TaskListCache = Mutex<HashMap<(String, u64), Arc<Vec<u8>>>>;

fn task_list_cache() -> &'static TaskListCache {
    static CACHE: OnceLock<TaskListCache> = OnceLock::new();
    CACHE.get_or_init(Default::default)
}

/// A worker and the slots it hosts.
struct Worker {
    link: Link,
    first_slot: usize,
    slots: usize,
}

/// How the pool talks to a worker.
enum Link {
    Process(WorkerProc),
    Ray(ray::RayActor),
}

impl Worker {
    fn send(&mut self, op: Op, parts: &[&[u8]]) -> anyhow::Result<()> {
        match &mut self.link {
            Link::Process(p) => p.send(op, parts),
            Link::Ray(a) => a.send(op, parts),
        }
    }

    fn recv(&mut self, buf: &mut Vec<u8>) -> anyhow::Result<()> {
        match &mut self.link {
            Link::Process(p) => p.recv(buf),
            Link::Ray(a) => a.recv(buf),
        }
    }

    fn call(&mut self, op: Op, parts: &[&[u8]], buf: &mut Vec<u8>) -> anyhow::Result<()> {
        self.send(op, parts)?;
        self.recv(buf)
    }
}

struct WorkerProc {
    index: usize,
    child: Child,
    stdin: Option<BufWriter<ChildStdin>>,
    stdout: BufReader<ChildStdout>,
}

impl WorkerProc {
    fn spawn(exe: &PathBuf, index: usize) -> anyhow::Result<Self> {
        let mut child = Command::new(exe)
            .arg("metaworld-worker")
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .with_context(|| format!("starting Meta-World worker {index} ({} metaworld-worker)", exe.display()))?;
        let stdin = Some(BufWriter::new(child.stdin.take().expect("piped stdin")));
        let stdout = BufReader::new(child.stdout.take().expect("piped stdout"));
        Ok(Self { index, child, stdin, stdout })
    }

    fn pid(&self) -> u32 {
        self.child.id()
    }

    /// Why talking to the worker failed: its exit status if it died.
    fn broken(&mut self, doing: &str, e: std::io::Error) -> anyhow::Error {
        let deadline = Instant::now() + Duration::from_secs(2);
        let status = loop {
            match self.child.try_wait() {
                Ok(Some(status)) => break Some(status),
                Ok(None) if Instant::now() < deadline => std::thread::sleep(Duration::from_millis(20)),
                _ => break None,
            }
        };
        match status {
            Some(status) => anyhow!(
                "Meta-World worker {} (pid {}) died while {doing}: {status} (its stderr is above)",
                self.index,
                self.pid()
            ),
            None => anyhow!("Meta-World worker {} (pid {}): pipe error while {doing}: {e}", self.index, self.pid()),
        }
    }

    fn send(&mut self, op: Op, parts: &[&[u8]]) -> anyhow::Result<()> {
        let stdin = self.stdin.as_mut().expect("stdin is open until drop");
        write_frame(stdin, op as u8, parts).map_err(|e| self.broken("receiving a request", e))
    }

    /// Read one answer into `buf`; a Python exception becomes an error with its traceback.
    fn recv(&mut self, buf: &mut Vec<u8>) -> anyhow::Result<()> {
        let status = read_frame(&mut self.stdout, buf)
            .and_then(|tag| tag.ok_or_else(|| std::io::ErrorKind::UnexpectedEof.into()))
            .map_err(|e| self.broken("answering", e))?;
        if status != Status::Ok as u8 {
            bail!(
                "Meta-World worker {} (pid {}) raised:\n{}",
                self.index,
                self.pid(),
                String::from_utf8_lossy(buf).trim_end()
            );
        }
        Ok(())
    }
}

impl Drop for WorkerProc {
    fn drop(&mut self) {
        // Closing stdin ends the worker's loop; kill it if it does not exit soon.
        drop(self.stdin.take());
        let deadline = Instant::now() + Duration::from_secs(3);
        loop {
            match self.child.try_wait() {
                Ok(Some(_)) | Err(_) => return,
                Ok(None) if Instant::now() < deadline => std::thread::sleep(Duration::from_millis(10)),
                Ok(None) => {
                    let _ = self.child.kill();
                    let _ = self.child.wait();
                    return;
                }
            }
        }
    }
}

#[derive(serde::Deserialize)]
struct InitInfo {
    train_tasks: Vec<String>,
    test_tasks: Vec<String>,
    obs_dim: usize,
    action_dim: usize,
    num_variants: u32,
    versions: BTreeMap<String, String>,
}

/// Meta-World v3 environments in worker processes; one slot per parallel meta-episode.
pub struct MetaWorldPool {
    benchmark: Benchmark,
    workers: Vec<Worker>,
    /// slot -> (worker, local slot).
    owner: Vec<(usize, usize)>,
    buf: Vec<u8>,
    action_bytes: Vec<u8>,
    /// Seconds spent in `step` (sending, simulating, receiving): the env share of collection.
    pub step_seconds: f64,
}

fn f32s_from(bytes: &[u8], out: &mut [f32]) {
    for (o, c) in out.iter_mut().zip(bytes.chunks_exact(4)) {
        *o = f32::from_le_bytes(c.try_into().unwrap());
    }
}

impl MetaWorldPool {
    /// Start workers for the benchmark `set` with benchmark seed `seed`.
    pub fn new(set: &MetaWorldSet, seed: u64, slots: usize, options: &PoolOptions) -> anyhow::Result<Self> {
        // A task name v3 does not use is refused before any worker starts.
        num_train_tasks(set)?;
        let bench = set.short_name();
        anyhow::ensure!(slots >= 1, "a Meta-World pool needs at least one slot");
        let placement = options.ray.clone();
        let requested =
            placement.as_ref().and_then(|p| p.actors_for(slots)).or(options.workers).unwrap_or(DEFAULT_WORKERS);
        let count = requested.clamp(1, slots);
        let exe = if placement.is_none() { Some(worker_exe(options)?) } else { None };
        if let Some(p) = &placement {
            ray::connect(&p.address)?;
        }
        let reward_version = options.reward_version.clone().unwrap_or_else(|| DEFAULT_REWARD_VERSION.into());
        let mut workers = Vec::with_capacity(count);
        let mut owner = Vec::with_capacity(slots);
        let mut first = 0;
        for w in 0..count {
            let n = slots / count + usize::from(w < slots % count);
            let link = match (&placement, &exe) {
                (Some(p), _) => Link::Ray(ray::RayActor::start(w, p.cpus_per_actor)?),
                (None, Some(exe)) => Link::Process(WorkerProc::spawn(exe, w)?),
                (None, None) => unreachable!("processes have their executable"),
            };
            workers.push(Worker { link, first_slot: first, slots: n });
            owner.extend((0..n).map(|local| (w, local)));
            first += n;
        }
        let request = |n: usize| {
            let mut json = serde_json::json!({
                "benchmark": &bench, "seed": seed, "slots": n, "reward_version": reward_version,
            });
            if let Some(cache) = options.env_cache {
                json["cache"] = cache.into();
            }
            json.to_string().into_bytes()
        };
        let key = (bench.clone(), seed);
        let cached = task_list_cache().lock().unwrap().get(&key).cloned();
        let mut buf = Vec::new();
        let parse = |buf: &[u8]| -> anyhow::Result<(InitInfo, Vec<u8>)> {
            anyhow::ensure!(buf.len() >= 4, "short answer to init");
            let n = u32::from_le_bytes(buf[..4].try_into().unwrap()) as usize;
            let info: InitInfo = serde_json::from_slice(&buf[4..4 + n]).context("the worker's init answer")?;
            Ok((info, buf[4 + n..].to_vec()))
        };
        let mut first_info = None;
        let task_lists = match cached {
            Some(t) => t,
            None => {
                // The first worker builds the benchmark from its seed; the others get its tasks.
                let json = request(workers[0].slots);
                workers[0].call(Op::Init, &[&(json.len() as u32).to_le_bytes(), &json, &[]], &mut buf)?;
                let (info, lists) = parse(&buf)?;
                anyhow::ensure!(!lists.is_empty(), "the first worker sent no task lists");
                first_info = Some(info);
                let lists = Arc::new(lists);
                task_list_cache().lock().unwrap().insert(key, lists.clone());
                lists
            }
        };
        let start = usize::from(first_info.is_some());
        for w in workers.iter_mut().skip(start) {
            let json = request(w.slots);
            w.send(Op::Init, &[&(json.len() as u32).to_le_bytes(), &json, &task_lists])?;
        }
        let mut info = first_info;
        for (w, worker) in workers.iter_mut().enumerate().skip(start) {
            worker.recv(&mut buf)?;
            let (i, _) = parse(&buf)?;
            // Every worker (on whichever node) must run the versions the run records.
            if let Some(first) = &info {
                anyhow::ensure!(
                    first.versions == i.versions,
                    "Meta-World worker {w} runs {:?}, worker 0 runs {:?}: every node needs the same packages",
                    i.versions,
                    first.versions
                );
            }
            info.get_or_insert(i);
        }
        let info = info.expect("at least one worker");
        anyhow::ensure!(
            info.obs_dim == OBS_DIM && info.action_dim == ACTION_DIM,
            "Meta-World reports obs {} / action {} dims, expected {OBS_DIM} / {ACTION_DIM}",
            info.obs_dim,
            info.action_dim
        );
        let mut versions = info.versions;
        versions.insert("metaworld_max_path_length".into(), MAX_PATH_LENGTH.to_string());
        let record = BenchmarkRecord {
            name: BenchmarkName::MetaWorld(set.clone()).to_string(),
            seed,
            train_tasks: info.train_tasks,
            test_tasks: info.test_tasks,
            versions,
        };
        let benchmark = Benchmark { record, obs_dim: OBS_DIM, action_dim: ACTION_DIM, num_variants: info.num_variants };
        Ok(Self { benchmark, workers, owner, buf, action_bytes: Vec::new(), step_seconds: 0.0 })
    }

    /// A pool for a recorded benchmark (run.json or a checkpoint manifest): same seed and
    /// reward version; warns loudly when the installed versions differ from the recorded ones.
    pub fn for_record(
        set: &MetaWorldSet,
        record: &BenchmarkRecord,
        slots: usize,
        options: &PoolOptions,
    ) -> anyhow::Result<Self> {
        let options =
            PoolOptions { reward_version: record.versions.get("metaworld_reward_version").cloned(), ..options.clone() };
        let pool = Self::new(set, record.seed, slots, &options)?;
        let ours = &pool.benchmark.record;
        anyhow::ensure!(
            ours.train_tasks == record.train_tasks && ours.test_tasks == record.test_tasks,
            "Meta-World's {} tasks differ from the recorded ones ({:?} / {:?})",
            record.name,
            record.train_tasks,
            record.test_tasks
        );
        for warning in version_warnings(record, ours) {
            eprintln!("{warning}");
        }
        Ok(pool)
    }

    /// Process ids of the worker processes (memory measurements; none for Ray actors).
    pub fn worker_pids(&self) -> Vec<u32> {
        let pid = |w: &Worker| match &w.link {
            Link::Process(p) => Some(p.pid()),
            Link::Ray(_) => None,
        };
        self.workers.iter().filter_map(pid).collect()
    }

    pub fn num_workers(&self) -> usize {
        self.workers.len()
    }

    /// Make worker `w` raise a Python exception at its next request (tests).
    pub fn crash_worker(&mut self, w: usize) -> anyhow::Result<()> {
        let mut buf = Vec::new();
        self.workers[w].call(Op::Crash, &[], &mut buf)
    }

    /// Kill worker `w`'s process or actor (tests).
    pub fn kill_worker(&mut self, w: usize) -> anyhow::Result<()> {
        match &mut self.workers[w].link {
            Link::Process(p) => {
                p.child.kill()?;
                let _ = p.child.wait();
                Ok(())
            }
            Link::Ray(a) => a.kill(),
        }
    }
}

/// Loud warnings for every package version (and the reward version) that differs between a
/// recorded benchmark and the installed one, naming both.
pub fn version_warnings(recorded: &BenchmarkRecord, installed: &BenchmarkRecord) -> Vec<String> {
    let mut out = Vec::new();
    for key in ["metaworld", "mujoco", "metaworld_reward_version"] {
        let (a, b) = (recorded.versions.get(key), installed.versions.get(key));
        if a != b {
            out.push(format!(
                "WARNING: {key} differs: the model was trained with {} and this evaluation uses {}; \
                 results are not comparable bit for bit",
                a.map_or("(not recorded)", String::as_str),
                b.map_or("(none)", String::as_str)
            ));
        }
    }
    out
}

impl EnvPool for MetaWorldPool {
    fn benchmark(&self) -> &Benchmark {
        &self.benchmark
    }

    fn num_slots(&self) -> usize {
        self.owner.len()
    }

    fn set_task(&mut self, slot: usize, instance: TaskInstance) -> anyhow::Result<()> {
        let n_tasks = self.benchmark.record.train_tasks.len() + self.benchmark.record.test_tasks.len();
        anyhow::ensure!(instance.task < n_tasks, "no task {}", instance.task);
        anyhow::ensure!(instance.variant < self.benchmark.num_variants, "variant {} out of range", instance.variant);
        let (w, local) = self.owner[slot];
        let mut payload = [0u8; 12];
        payload[..4].copy_from_slice(&(local as u32).to_le_bytes());
        payload[4..8].copy_from_slice(&(instance.task as u32).to_le_bytes());
        payload[8..].copy_from_slice(&instance.variant.to_le_bytes());
        self.workers[w].call(Op::SetTask, &[&payload], &mut self.buf)
    }

    fn reset(&mut self, slot: usize, obs: &mut [f32]) -> anyhow::Result<()> {
        let (w, local) = self.owner[slot];
        self.workers[w].call(Op::Reset, &[&(local as u32).to_le_bytes()], &mut self.buf)?;
        anyhow::ensure!(self.buf.len() == OBS_DIM * 4, "reset answer of {} bytes", self.buf.len());
        f32s_from(&self.buf, obs);
        Ok(())
    }

    /// Every request is sent before any answer is read, so the workers reset in parallel.
    fn reset_all(&mut self, obs: &mut [f32]) -> anyhow::Result<()> {
        for w in self.workers.iter_mut() {
            for local in 0..w.slots {
                w.send(Op::Reset, &[&(local as u32).to_le_bytes()])?;
            }
        }
        for w in self.workers.iter_mut() {
            for local in 0..w.slots {
                w.recv(&mut self.buf)?;
                anyhow::ensure!(self.buf.len() == OBS_DIM * 4, "reset answer of {} bytes", self.buf.len());
                let slot = w.first_slot + local;
                f32s_from(&self.buf, &mut obs[slot * OBS_DIM..(slot + 1) * OBS_DIM]);
            }
        }
        Ok(())
    }

    fn step(
        &mut self,
        actions: &[f32],
        obs: &mut [f32],
        rewards: &mut [f32],
        success: &mut [bool],
    ) -> anyhow::Result<()> {
        let clock = Instant::now();
        for w in self.workers.iter_mut() {
            let range = w.first_slot * ACTION_DIM..(w.first_slot + w.slots) * ACTION_DIM;
            self.action_bytes.clear();
            self.action_bytes.extend(actions[range].iter().flat_map(|a| a.to_le_bytes()));
            w.send(Op::Step, &[&self.action_bytes])?;
        }
        let mut flags = Vec::new();
        for w in self.workers.iter_mut() {
            w.recv(&mut self.buf)?;
            let (first, n) = (w.first_slot, w.slots);
            anyhow::ensure!(self.buf.len() == n * (OBS_DIM + 2) * 4, "step answer of {} bytes", self.buf.len());
            let (o, rest) = self.buf.split_at(n * OBS_DIM * 4);
            let (r, s) = rest.split_at(n * 4);
            f32s_from(o, &mut obs[first * OBS_DIM..(first + n) * OBS_DIM]);
            f32s_from(r, &mut rewards[first..first + n]);
            flags.resize(n, 0.0);
            f32s_from(s, &mut flags);
            for (dst, f) in success[first..first + n].iter_mut().zip(&flags) {
                *dst = *f > 0.5;
            }
        }
        self.step_seconds += clock.elapsed().as_secs_f64();
        Ok(())
    }
}
