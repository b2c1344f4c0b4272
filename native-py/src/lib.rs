//! `sdvt_native._native`: the trainer's native environment (`sdvt-native`) for Python, one
//! (task, variant) per object. The Gymnasium class around it is `sdvt_native.NativeTaskEnv`;
//! what it promises is in docs/native-benchmark.md ("From Python").

use std::collections::BTreeMap;

use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use sdvt_native::{record, NativeEnv, NativeError, Observation, Oracle, Split, Task, World, WorldVersion, ACTION_DIM};

fn value_error(error: NativeError) -> PyErr {
    PyValueError::new_err(error.to_string())
}

/// One variant of one task, observed as the trainer's pool observes it (the world's floats,
/// then an oracle's where the benchmark has one).
#[pyclass(module = "sdvt_native._native")]
struct Env {
    env: NativeEnv,
    observation: Observation,
    /// The task's index in `observation`'s task list.
    task_index: usize,
    world: World,
    obs: Vec<f32>,
}

impl Env {
    fn build(
        world: World,
        split: Split,
        oracle: Option<Oracle>,
        task: &str,
        variant: u32,
        seed: u64,
    ) -> PyResult<Self> {
        let task = Task::parse(task).map_err(value_error)?;
        world.check_task(&task).map_err(value_error)?;
        if variant >= sdvt_native::NUM_VARIANTS {
            return Err(PyValueError::new_err(format!(
                "variant must be in 0..{}, got {variant}",
                sdvt_native::NUM_VARIANTS - 1
            )));
        }
        let mut tasks: Vec<Task> = split.train.into_iter().chain(split.test).collect();
        let task_index = match tasks.iter().position(|t| t.name == task.name) {
            Some(i) => i,
            None => {
                tasks.push(task.clone());
                tasks.len() - 1
            }
        };
        let observation = Observation::new(&world, &tasks, oracle);
        let env = NativeEnv::new(&world, &task, variant, seed);
        let obs = vec![0.0; observation.dim()];
        Ok(Env { env, observation, task_index, world, obs })
    }

    fn observe(&mut self) -> Vec<f32> {
        self.observation.write_extras(&self.env, self.task_index, &mut self.obs);
        self.obs.clone()
    }
}

#[pymethods]
impl Env {
    /// Variant `variant` of `task` in the built-in world `world` for benchmark seed `seed`;
    /// with an oracle (`full` or `current`), its observation as the calibration runs had it,
    /// the split (`train_tasks`, `test_tasks`; default: the world's default split) fixing the
    /// full oracle's task code.
    #[new]
    #[pyo3(signature = (task, variant, seed, world = "v2", train_tasks = None, test_tasks = None, oracle = None))]
    fn new(
        task: &str,
        variant: u32,
        seed: u64,
        world: &str,
        train_tasks: Option<Vec<String>>,
        test_tasks: Option<Vec<String>>,
        oracle: Option<&str>,
    ) -> PyResult<Self> {
        let version = WorldVersion::from_name(world).map_err(value_error)?;
        let split = match (train_tasks, test_tasks) {
            (None, None) => Split::default_for(version).map_err(value_error)?,
            (train, test) => Split::from_lists("given", &train.unwrap_or_default(), &test.unwrap_or_default())
                .map_err(value_error)?,
        };
        let oracle = oracle.map(Oracle::from_cli).transpose().map_err(value_error)?;
        Self::build(World::builtin(version).map_err(value_error)?, split, oracle, task, variant, seed)
    }

    /// The environment a trained model's benchmark record describes (its seed, task lists
    /// and `versions`, as `sdvt_client.ModelInfo` reports them): the same world, split and
    /// observation as the trainer's evaluation. Returns (env, whether the built-in world file
    /// is the one the model was trained on).
    #[staticmethod]
    fn for_record(
        task: &str,
        variant: u32,
        seed: u64,
        train_tasks: Vec<String>,
        test_tasks: Vec<String>,
        versions: BTreeMap<String, String>,
    ) -> PyResult<(Self, bool)> {
        let world = World::builtin(record::world_version(&versions).map_err(value_error)?).map_err(value_error)?;
        let same_world = record::same_world(&world, &versions);
        let split = record::split(&train_tasks, &test_tasks, &versions).map_err(value_error)?;
        let oracle = record::oracle(&versions).map_err(value_error)?;
        Ok((Self::build(world, split, oracle, task, variant, seed)?, same_world))
    }

    /// Returns to the variant's initial state (the same every time) and its observation.
    fn reset(&mut self) -> Vec<f32> {
        self.env.reset(&mut self.obs);
        self.observe()
    }

    /// Applies `action` ([dx, dy, grip], each clipped to [-1, 1]); returns (observation,
    /// reward, success at this step).
    fn step(&mut self, action: Vec<f32>) -> PyResult<(Vec<f32>, f32, bool)> {
        if action.len() != ACTION_DIM {
            return Err(PyValueError::new_err(format!(
                "action must have {ACTION_DIM} floats (dx, dy, grip), got {}",
                action.len()
            )));
        }
        let (reward, success) = self.env.step(&action, &mut self.obs);
        Ok((self.observe(), reward, success))
    }

    /// The scripted calibration policy's action for the current state (it solves every task).
    fn scripted_action(&self) -> Vec<f32> {
        sdvt_native::scripted_action(&self.env).to_vec()
    }

    #[getter]
    fn obs_dim(&self) -> usize {
        self.observation.dim()
    }

    /// Floats of the observation that are the world's own (before an oracle's).
    #[getter]
    fn world_obs_dim(&self) -> usize {
        self.world.obs_dim()
    }

    #[getter]
    fn action_dim(&self) -> usize {
        ACTION_DIM
    }

    #[getter]
    fn task(&self) -> String {
        self.env.task().name.clone()
    }

    #[getter]
    fn subtasks(&self) -> Vec<&'static str> {
        self.env.task().subtasks().iter().map(|s| s.name()).collect()
    }

    #[getter]
    fn variant(&self) -> u32 {
        self.env.variant()
    }

    /// The first subtask not yet completed in this rollout (the number of subtasks once all are).
    #[getter]
    fn stage(&self) -> usize {
        self.env.stage()
    }

    /// The hidden goal (not in the observation).
    #[getter]
    fn goal(&self) -> [f32; 2] {
        self.env.goal()
    }

    #[getter]
    fn world(&self) -> &'static str {
        self.world.version().name()
    }

    #[getter]
    fn world_sha256(&self) -> String {
        self.world.sha256()
    }
}

/// The subtask names, in the order of the composition heatmaps and the oracle one-hots.
#[pyfunction]
fn subtask_names() -> Vec<&'static str> {
    sdvt_native::Subtask::ALL.iter().map(|s| s.name()).collect()
}

#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<Env>()?;
    m.add_function(wrap_pyfunction!(subtask_names, m)?)?;
    m.add("NUM_VARIANTS", sdvt_native::NUM_VARIANTS)?;
    Ok(())
}
