//! The environment pool every backend implements. A pool holds one environment per slot (P
//! parallel meta-episodes); every slot keeps its task and variant for all rollouts of a
//! meta-episode. The trainer and the evaluator only see this trait; the backends (the native
//! benchmark, Meta-World's worker processes) implement it, and the registry
//! (`crate::benchmark`) picks one by name.

use sdvt_core::checkpoint::BenchmarkRecord;
use serde::{Deserialize, Serialize};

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

    /// Task indices of one half of the split (train tasks come first).
    pub fn split_indices(&self, tasks: TaskSet) -> std::ops::Range<usize> {
        let n_train = self.record.train_tasks.len();
        match tasks {
            TaskSet::Train => 0..n_train,
            TaskSet::Test => n_train..n_train + self.record.test_tasks.len(),
        }
    }
}

/// One half of a benchmark's split: the train tasks or the unseen test tasks (written
/// "train" and "test" in reports).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum TaskSet {
    Train,
    Test,
}

impl TaskSet {
    pub const BOTH: [TaskSet; 2] = [TaskSet::Train, TaskSet::Test];

    pub fn as_str(self) -> &'static str {
        match self {
            TaskSet::Train => "train",
            TaskSet::Test => "test",
        }
    }
}

impl std::fmt::Display for TaskSet {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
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
