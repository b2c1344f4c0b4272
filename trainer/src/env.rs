//! Environment backends. A pool holds one environment per slot (P parallel meta-episodes);
//! every slot keeps its task and variant for all rollouts of a meta-episode. The trainer and
//! the evaluator only see this trait; Meta-World (pyo3 worker processes, `crate::metaworld`)
//! plugs in beside the native benchmark.

use crate::native::{self, NativeEnv, Split, Subtask, Task, World};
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

/// The key of a benchmark record's `versions` that marks an oracle observation, and its value.
const ORACLE_KEY: &str = "native_oracle";
const ORACLE_VALUE: &str = "goal+subtasks";

/// The native benchmark of composed subtasks (pure Rust, in-process).
pub struct NativePool {
    benchmark: Benchmark,
    world: World,
    tasks: Vec<Task>,
    envs: Vec<NativeEnv>,
    /// With an oracle observation: per task, what it appends after the goal ([`task_code`]).
    oracle_codes: Option<Vec<Vec<f32>>>,
    /// The task index each slot runs.
    slot_tasks: Vec<usize>,
}

/// The oracle's description of a task: for each position up to `positions`, a one-hot of its
/// subtask (all zero past the task's end), so compositions are told apart by their parts.
fn task_code(task: &Task, positions: usize) -> Vec<f32> {
    let mut code = vec![0.0; positions * Subtask::ALL.len()];
    for (position, subtask) in task.subtasks().iter().enumerate() {
        code[position * Subtask::ALL.len() + subtask.index()] = 1.0;
    }
    code
}

impl NativePool {
    pub fn new(world: World, split: Split, seed: u64, slots: usize) -> anyhow::Result<Self> {
        Self::with_observation(world, split, seed, slots, false)
    }

    /// As [`NativePool::new`]; with `oracle`, every observation also holds the hidden goal and
    /// the task's subtasks in order ([`task_code`]). That is an upper bound for the methods,
    /// which must infer both from rewards (the Oracle of the VariBAD paper); recorded in the
    /// benchmark record, so resume and eval rebuild the same observation.
    pub fn with_observation(world: World, split: Split, seed: u64, slots: usize, oracle: bool) -> anyhow::Result<Self> {
        let mut record = BenchmarkRecord {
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
        let oracle_codes = oracle.then(|| {
            record.versions.insert(ORACLE_KEY.to_string(), ORACLE_VALUE.to_string());
            let positions = tasks.iter().map(|t| t.subtasks().len()).max().unwrap_or(0);
            tasks.iter().map(|t| task_code(t, positions)).collect::<Vec<_>>()
        });
        let oracle_dim = oracle_codes.as_ref().map_or(0, |codes| 2 + codes[0].len());
        let envs = (0..slots).map(|_| NativeEnv::new(&world, &tasks[0], 0, seed)).collect();
        let benchmark = Benchmark {
            record,
            obs_dim: native::OBS_DIM + oracle_dim,
            action_dim: native::ACTION_DIM,
            num_variants: native::NUM_VARIANTS,
        };
        Ok(Self { benchmark, world, tasks, envs, oracle_codes, slot_tasks: vec![0; slots] })
    }

    /// Writes what an oracle observation appends (the goal, then the task code) after the
    /// environment's own `OBS_DIM` floats; nothing without an oracle.
    fn write_oracle(&self, slot: usize, obs: &mut [f32]) {
        if let Some(codes) = &self.oracle_codes {
            let extra = &mut obs[native::OBS_DIM..];
            extra[..2].copy_from_slice(&self.envs[slot].goal());
            extra[2..].copy_from_slice(&codes[self.slot_tasks[slot]]);
        }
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
        let oracle = match record.versions.get(ORACLE_KEY).map(String::as_str) {
            None => false,
            Some(ORACLE_VALUE) => true,
            Some(other) => anyhow::bail!("unknown native oracle observation `{other}` (known: {ORACLE_VALUE})"),
        };
        let mut pool = Self::with_observation(World::default_world()?, split, record.seed, slots, oracle)?;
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
        self.slot_tasks[slot] = instance.task;
        Ok(())
    }

    fn reset(&mut self, slot: usize, obs: &mut [f32]) -> anyhow::Result<()> {
        self.envs[slot].reset(obs);
        self.write_oracle(slot, obs);
        Ok(())
    }

    fn step(
        &mut self,
        actions: &[f32],
        obs: &mut [f32],
        rewards: &mut [f32],
        success: &mut [bool],
    ) -> anyhow::Result<()> {
        let (s, a) = (self.benchmark.obs_dim, native::ACTION_DIM);
        for i in 0..self.envs.len() {
            let obs = &mut obs[i * s..(i + 1) * s];
            let (r, ok) = self.envs[i].step(&actions[i * a..(i + 1) * a], obs);
            self.write_oracle(i, obs);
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_oracle_observation_appends_the_goal_and_the_subtasks_to_the_same_steps() {
        let pool = |oracle| {
            NativePool::with_observation(World::default_world().unwrap(), Split::default_split().unwrap(), 3, 2, oracle)
                .unwrap()
        };
        let (mut plain, mut oracle) = (pool(false), pool(true));
        // Four positions (the longest default task has four subtasks) of six subtasks each.
        let d = native::OBS_DIM + 2 + 4 * 6;
        assert_eq!((plain.benchmark().obs_dim, oracle.benchmark().obs_dim), (native::OBS_DIM, d));
        let names = oracle.benchmark().task_names();
        let task = names.iter().position(|n| n == "press-reach").unwrap();
        for p in [&mut plain as &mut dyn EnvPool, &mut oracle] {
            p.set_task(1, TaskInstance { task, variant: 7 }).unwrap();
        }
        let (mut po, mut oo) = (vec![0.0; 2 * native::OBS_DIM], vec![0.0; 2 * d]);
        plain.reset_all(&mut po).unwrap();
        oracle.reset_all(&mut oo).unwrap();
        let actions = [0.3, -0.7, 1.0, -1.0, 0.5, -0.2];
        let (mut pr, mut or, mut ps, mut os) = ([0.0; 2], [0.0; 2], [false; 2], [false; 2]);
        for _ in 0..3 {
            plain.step(&actions, &mut po, &mut pr, &mut ps).unwrap();
            oracle.step(&actions, &mut oo, &mut or, &mut os).unwrap();
            assert_eq!((pr, ps), (or, os));
            for slot in 0..2 {
                let o = &oo[slot * d..(slot + 1) * d];
                assert_eq!(&o[..native::OBS_DIM], &po[slot * native::OBS_DIM..(slot + 1) * native::OBS_DIM]);
                assert_eq!(o[native::OBS_DIM..native::OBS_DIM + 2], oracle.envs[slot].goal());
            }
        }
        // Slot 1 runs press-reach: press at position 0, reach at position 1, nothing after.
        let code = &oo[d + native::OBS_DIM + 2..2 * d];
        let hot: Vec<usize> = (0..code.len()).filter(|&i| code[i] == 1.0).collect();
        let at = |position: usize, subtask: Subtask| position * 6 + subtask.index();
        assert_eq!(hot, [at(0, Subtask::Press), at(1, Subtask::Reach)]);
        assert_eq!(code.iter().sum::<f32>(), 2.0);

        // A record keeps the oracle; an unknown oracle value is refused by name.
        let record = oracle.benchmark().record.clone();
        assert_eq!(NativePool::for_record(&record, 1).unwrap().benchmark().obs_dim, d);
        let mut bad = record;
        bad.versions.insert(ORACLE_KEY.into(), "goal".into());
        let err = NativePool::for_record(&bad, 1).err().unwrap().to_string();
        assert!(err.contains("unknown native oracle observation `goal`"), "{err}");
    }
}
