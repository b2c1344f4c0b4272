//! The calibration oracles: what an oracle observation appends to the world's own floats
//! (docs/native-benchmark.md, "Calibration oracles"). Oracles are not methods: they calibrate
//! the world.

use crate::env::NativeEnv;
use crate::task::{Subtask, Task};
use crate::world::World;
use crate::NativeError;

/// Which oracle observation a benchmark gives.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Oracle {
    /// The hidden goal and the whole composition (a one-hot of the subtask at each position):
    /// an upper bound on what inferring the task from rewards can reach (the VariBAD paper's
    /// Oracle).
    Full,
    /// The hidden goal and only the subtask due now (a one-hot): trained on the train split
    /// and run on the test split, it shows whether unseen compositions can be solved by
    /// recombining the trained subtasks.
    Current,
}

impl Oracle {
    /// The value a benchmark record keeps under `native_oracle` (`crate::record`).
    pub fn record_value(self) -> &'static str {
        match self {
            Oracle::Full => "goal+subtasks",
            Oracle::Current => "goal+current-subtask",
        }
    }

    /// The oracle a record's value names.
    pub fn from_record_value(value: &str) -> Result<Oracle, NativeError> {
        [Oracle::Full, Oracle::Current]
            .into_iter()
            .find(|o| o.record_value() == value)
            .ok_or_else(|| NativeError::UnknownOracle { name: value.to_string() })
    }

    /// The oracle a command-line value names: `full` or `current`.
    pub fn from_cli(value: &str) -> Result<Oracle, NativeError> {
        match value {
            "full" => Ok(Oracle::Full),
            "current" => Ok(Oracle::Current),
            other => Err(NativeError::UnknownOracle { name: other.to_string() }),
        }
    }
}

/// The observation of a benchmark's environments: the world's floats, then what its oracle
/// tells (nothing without one).
#[derive(Clone, Debug)]
pub struct Observation {
    world_dim: usize,
    oracle: Option<Oracle>,
    /// With the full oracle: per task of the benchmark, what it appends after the goal.
    task_codes: Vec<Vec<f32>>,
    /// The full oracle's positions: the longest task's length.
    positions: usize,
}

/// The full oracle's description of a task: for each position up to `positions`, a one-hot of
/// its subtask (all zero past the task's end), so compositions are told apart by their parts.
fn task_code(task: &Task, positions: usize) -> Vec<f32> {
    let mut code = vec![0.0; positions * Subtask::ALL.len()];
    for (position, subtask) in task.subtasks().iter().enumerate() {
        code[position * Subtask::ALL.len() + subtask.index()] = 1.0;
    }
    code
}

impl Observation {
    /// The observation of `world` for the benchmark's `tasks` (the full oracle's code has a
    /// position for each subtask of the longest).
    pub fn new(world: &World, tasks: &[Task], oracle: Option<Oracle>) -> Self {
        let positions = tasks.iter().map(|t| t.subtasks().len()).max().unwrap_or(0);
        let task_codes = match oracle {
            Some(Oracle::Full) => tasks.iter().map(|t| task_code(t, positions)).collect(),
            _ => Vec::new(),
        };
        Self { world_dim: world.obs_dim(), oracle, task_codes, positions }
    }

    /// Floats per observation.
    pub fn dim(&self) -> usize {
        self.world_dim
            + match self.oracle {
                None => 0,
                Some(Oracle::Full) => 2 + self.positions * Subtask::ALL.len(),
                Some(Oracle::Current) => 2 + Subtask::ALL.len(),
            }
    }

    /// Writes what the oracle appends (the goal, then the task code of task `task` or the
    /// current subtask) after the world's floats of `obs`, which `env` has just written.
    pub fn write_extras(&self, env: &NativeEnv, task: usize, obs: &mut [f32]) {
        let Some(oracle) = self.oracle else { return };
        let extra = &mut obs[self.world_dim..];
        extra[..2].copy_from_slice(&env.goal());
        match oracle {
            Oracle::Full => extra[2..].copy_from_slice(&self.task_codes[task]),
            Oracle::Current => {
                let one_hot = &mut extra[2..2 + Subtask::ALL.len()];
                one_hot.fill(0.0);
                one_hot[env.current_subtask().index()] = 1.0;
            }
        }
    }
}
