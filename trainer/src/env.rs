//! Environment backends. A pool holds one environment per slot (P parallel meta-episodes);
//! every slot keeps its task and variant for all rollouts of a meta-episode. The trainer and
//! the evaluator only see this trait; Meta-World (pyo3 worker processes, `crate::metaworld`)
//! plugs in beside the native benchmark.

use crate::native::{self, NativeEnv, Split, Task, World};
use sdvt_core::checkpoint::BenchmarkRecord;

/// One task instance: an index into the benchmark's task list (train tasks first, then test)
/// and a parametric variant.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TaskInstance {
    pub task: usize,
    pub variant: u32,
}

/// What a benchmark is: its tasks and split, its seed, and its sizes.
#[derive(Debug, Clone)]
pub struct Benchmark {
    pub record: BenchmarkRecord,
    pub obs_dim: usize,
    pub action_dim: usize,
    pub num_variants: u32,
}

impl Benchmark {
    pub fn task_names(&self) -> Vec<String> {
        self.record.train_tasks.iter().chain(&self.record.test_tasks).cloned().collect()
    }

    /// Task indices of a split ("train" or "test").
    pub fn split_indices(&self, split: &str) -> anyhow::Result<std::ops::Range<usize>> {
        let n_train = self.record.train_tasks.len();
        match split {
            "train" => Ok(0..n_train),
            "test" => Ok(n_train..n_train + self.record.test_tasks.len()),
            other => anyhow::bail!("unknown split `{other}` (train or test)"),
        }
    }
}

pub trait EnvPool {
    fn benchmark(&self) -> &Benchmark;
    fn num_slots(&self) -> usize;
    /// Give slot `slot` a task instance; it takes effect at the next reset of that slot.
    fn set_task(&mut self, slot: usize, instance: TaskInstance) -> anyhow::Result<()>;
    /// Reset one slot to its task's initial state, writing obs_dim floats.
    fn reset(&mut self, slot: usize, obs: &mut [f32]) -> anyhow::Result<()>;
    /// Reset every slot, writing [slots * obs_dim] floats (pools with workers do it in parallel).
    fn reset_all(&mut self, obs: &mut [f32]) -> anyhow::Result<()> {
        let obs_dim = self.benchmark().obs_dim;
        for (slot, obs) in obs.chunks_mut(obs_dim).enumerate() {
            self.reset(slot, obs)?;
        }
        Ok(())
    }
    /// Step every slot with its (clipped) action: actions [slots * A] -> obs [slots * S],
    /// raw rewards and per-step success.
    fn step(
        &mut self,
        actions: &[f32],
        obs: &mut [f32],
        rewards: &mut [f32],
        success: &mut [bool],
    ) -> anyhow::Result<()>;
}

/// The native benchmark of composed subtasks (pure Rust, in-process).
pub struct NativePool {
    benchmark: Benchmark,
    world: World,
    tasks: Vec<Task>,
    envs: Vec<NativeEnv>,
}

impl NativePool {
    pub fn new(world: World, split: Split, seed: u64, slots: usize) -> anyhow::Result<Self> {
        let record = BenchmarkRecord {
            name: "native".into(),
            seed,
            train_tasks: split.train.iter().map(|t| t.name.clone()).collect(),
            test_tasks: split.test.iter().map(|t| t.name.clone()).collect(),
            versions: [
                ("native_world_sha256".to_string(), world.sha256()),
                ("native_split".to_string(), split.name.clone()),
                ("native_split_sha256".to_string(), split.sha256()),
            ]
            .into(),
        };
        let tasks: Vec<Task> = split.train.into_iter().chain(split.test).collect();
        anyhow::ensure!(!tasks.is_empty(), "the split has no tasks");
        let envs = (0..slots).map(|_| NativeEnv::new(&world, &tasks[0], 0, seed)).collect();
        let benchmark = Benchmark {
            record,
            obs_dim: native::OBS_DIM,
            action_dim: native::ACTION_DIM,
            num_variants: native::NUM_VARIANTS,
        };
        Ok(Self { benchmark, world, tasks, envs })
    }

    /// The default world and split.
    pub fn default_benchmark(seed: u64, slots: usize) -> anyhow::Result<Self> {
        Self::new(World::default_world()?, Split::default_split()?, seed, slots)
    }

    /// The default world with the tasks a benchmark record lists (the split a run was trained
    /// with, default or not); the record is kept as it is, split name and hash included.
    pub fn for_record(record: &BenchmarkRecord, slots: usize) -> anyhow::Result<Self> {
        let split_name = record.versions.get("native_split").map_or("recorded", String::as_str);
        let split = Split::from_lists(split_name, &record.train_tasks, &record.test_tasks)?;
        let mut pool = Self::new(World::default_world()?, split, record.seed, slots)?;
        if pool.benchmark.record.versions.get("native_world_sha256") != record.versions.get("native_world_sha256") {
            eprintln!("warning: the native world file differs from the one this model was trained on");
        }
        pool.benchmark.record = record.clone();
        Ok(pool)
    }
}

impl EnvPool for NativePool {
    fn benchmark(&self) -> &Benchmark {
        &self.benchmark
    }

    fn num_slots(&self) -> usize {
        self.envs.len()
    }

    fn set_task(&mut self, slot: usize, instance: TaskInstance) -> anyhow::Result<()> {
        let task = self.tasks.get(instance.task).ok_or_else(|| anyhow::anyhow!("no task {}", instance.task))?;
        anyhow::ensure!(instance.variant < native::NUM_VARIANTS, "variant {} out of range", instance.variant);
        self.envs[slot] = NativeEnv::new(&self.world, task, instance.variant, self.benchmark.record.seed);
        Ok(())
    }

    fn reset(&mut self, slot: usize, obs: &mut [f32]) -> anyhow::Result<()> {
        self.envs[slot].reset(obs);
        Ok(())
    }

    fn step(
        &mut self,
        actions: &[f32],
        obs: &mut [f32],
        rewards: &mut [f32],
        success: &mut [bool],
    ) -> anyhow::Result<()> {
        let (s, a) = (native::OBS_DIM, native::ACTION_DIM);
        for (i, env) in self.envs.iter_mut().enumerate() {
            let (r, ok) = env.step(&actions[i * a..(i + 1) * a], &mut obs[i * s..(i + 1) * s]);
            rewards[i] = r;
            success[i] = ok;
        }
        Ok(())
    }
}

/// A pool of `slots` environments for a recorded benchmark (as in run.json or a checkpoint
/// manifest), so evaluation uses exactly the tasks and variants the model was trained on.
pub fn pool_for(benchmark: &BenchmarkRecord, slots: usize) -> anyhow::Result<Box<dyn EnvPool>> {
    match benchmark.name.as_str() {
        "native" => Ok(Box::new(NativePool::for_record(benchmark, slots)?)),
        name if crate::metaworld::parse_name(name).is_some() => {
            Ok(Box::new(crate::metaworld::MetaWorldPool::for_record(benchmark, slots)?))
        }
        other => anyhow::bail!(
            "benchmark `{other}` is not available in this build (available: native, metaworld:ML1/<task>, \
             metaworld:ML10, metaworld:ML45)"
        ),
    }
}

/// The number of variants per task of a recorded benchmark, without starting its environments.
pub fn recorded_num_variants(benchmark: &BenchmarkRecord) -> anyhow::Result<u32> {
    if crate::metaworld::parse_name(&benchmark.name).is_some() {
        return Ok(crate::metaworld::NUM_VARIANTS);
    }
    Ok(pool_for(benchmark, 1)?.benchmark().num_variants)
}
