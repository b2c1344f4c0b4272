//! Tasks (compositions of elementary subtasks, parsed from their names) and splits (the train
//! and test task lists of a split file).

use std::fmt;

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::version::WorldVersion;
use crate::{NativeError, MAX_SUBTASKS};

/// The default split of each world version, compiled in.
const DEFAULT_SPLIT_V1: &str = include_str!("../data/v1/splits/default.toml");
const DEFAULT_SPLIT_V2: &str = include_str!("../data/v2/splits/default.toml");

/// The six elementary subtasks. Their names and meanings are fixed by the benchmark's
/// definition, so splits stay comparable; only the world around them is tunable (in data).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Subtask {
    /// The gripper at the hidden goal.
    Reach,
    /// The puck held by the gripper.
    Grasp,
    /// The held puck at the hidden goal.
    Place,
    /// The puck at the hidden goal with the gripper open.
    Push,
    /// The button pressed (it latches for the rest of the rollout).
    Press,
    /// The gripper on the home pad.
    Home,
}

impl Subtask {
    /// Every subtask, in a fixed order.
    pub const ALL: [Subtask; 6] =
        [Subtask::Reach, Subtask::Grasp, Subtask::Place, Subtask::Push, Subtask::Press, Subtask::Home];

    /// The position in [`Subtask::ALL`] (the variants are declared in that order).
    pub fn index(self) -> usize {
        self as usize
    }

    /// The name used in task names and split files.
    pub fn name(self) -> &'static str {
        match self {
            Subtask::Reach => "reach",
            Subtask::Grasp => "grasp",
            Subtask::Place => "place",
            Subtask::Push => "push",
            Subtask::Press => "press",
            Subtask::Home => "home",
        }
    }

    /// The subtask with this exact (lower-case) name.
    pub fn from_name(name: &str) -> Option<Subtask> {
        Subtask::ALL.into_iter().find(|s| s.name() == name)
    }
}

impl fmt::Display for Subtask {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// A task: a sequence of subtasks to complete in order, named by their names joined with '-'
/// (`press-grasp-place`). Any sequence of up to [`MAX_SUBTASKS`] subtasks is a task; none is
/// special-cased in code.
#[derive(Clone, Debug, PartialEq, Eq, Hash)]
pub struct Task {
    pub name: String,
    subtasks: Vec<Subtask>,
}

impl Task {
    /// Parses a task name. Errors name the task and the offending part.
    pub fn parse(name: &str) -> Result<Task, NativeError> {
        let bad = |message: String| NativeError::BadTask { task: name.to_string(), message };
        if name.is_empty() {
            return Err(bad("the task name is empty".to_string()));
        }
        let mut subtasks = Vec::new();
        for part in name.split('-') {
            if part.is_empty() {
                return Err(bad("empty subtask name (leading, trailing or doubled '-')".to_string()));
            }
            let subtask = Subtask::from_name(part)
                .ok_or_else(|| NativeError::UnknownSubtask { task: name.to_string(), subtask: part.to_string() })?;
            subtasks.push(subtask);
        }
        if subtasks.len() > MAX_SUBTASKS {
            return Err(bad(format!("{} subtasks, at most {MAX_SUBTASKS} are allowed", subtasks.len())));
        }
        Ok(Task { name: name.to_string(), subtasks })
    }

    /// The subtasks, in the order they must be completed (never empty).
    pub fn subtasks(&self) -> &[Subtask] {
        &self.subtasks
    }
}

impl fmt::Display for Task {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.name)
    }
}

/// A split: the tasks meta-training samples from and the held-out tasks evaluated on.
///
/// Every split file must satisfy what the benchmark asks of the default one: test tasks are
/// compositions absent from training, made only of subtasks some train task uses.
/// [`Split::from_toml`] rejects files that break this, naming the task.
#[derive(Clone, Debug)]
pub struct Split {
    pub name: String,
    pub train: Vec<Task>,
    pub test: Vec<Task>,
    text: String,
}

#[derive(Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
struct RawSplit {
    train: Vec<String>,
    test: Vec<String>,
}

impl Split {
    /// The default split of the default world version.
    pub fn default_split() -> Result<Split, NativeError> {
        Split::default_for(WorldVersion::DEFAULT)
    }

    /// The default split of `version`, compiled into the binary
    /// (`native/data/<version>/splits/default.toml`).
    pub fn default_for(version: WorldVersion) -> Result<Split, NativeError> {
        let text = match version {
            WorldVersion::V1 => DEFAULT_SPLIT_V1,
            WorldVersion::V2 => DEFAULT_SPLIT_V2,
        };
        Split::from_toml("default", text)
    }

    /// Reads and validates a split file; the split is named by the file's stem.
    pub fn from_file(path: &std::path::Path) -> Result<Split, NativeError> {
        let name = path.file_stem().map_or_else(|| "split".into(), |s| s.to_string_lossy().into_owned());
        let text = std::fs::read_to_string(path).map_err(|e| NativeError::Split {
            split: path.display().to_string(),
            key: "-".into(),
            message: format!("cannot read the split file: {e}"),
        })?;
        Split::from_toml(&name, &text)
    }

    /// The split whose task lists a benchmark record holds (as a split file would list them).
    pub fn from_lists(name: &str, train: &[String], test: &[String]) -> Result<Split, NativeError> {
        let text = toml::to_string(&RawSplit { train: train.to_vec(), test: test.to_vec() })
            .map_err(|e| NativeError::Split { split: name.into(), key: "-".into(), message: e.to_string() })?;
        Split::from_toml(name, &text)
    }

    /// Parses and validates a split file; `name` labels the split (and its errors).
    pub fn from_toml(name: &str, text: &str) -> Result<Split, NativeError> {
        let bad =
            |key: &str, message: String| NativeError::Split { split: name.to_string(), key: key.to_string(), message };
        let raw: RawSplit = toml::from_str(text).map_err(|e| bad("-", format!("not a valid split file: {e}")))?;
        let parse_list = |key: &str, names: &[String]| -> Result<Vec<Task>, NativeError> {
            if names.is_empty() {
                return Err(bad(key, "lists no tasks".to_string()));
            }
            let mut tasks: Vec<Task> = Vec::with_capacity(names.len());
            for task_name in names {
                let task = Task::parse(task_name).map_err(|e| bad(key, e.to_string()))?;
                if tasks.iter().any(|t| t.name == task.name) {
                    return Err(bad(key, format!("task `{task_name}` is listed twice")));
                }
                tasks.push(task);
            }
            Ok(tasks)
        };
        let train = parse_list("train", &raw.train)?;
        let test = parse_list("test", &raw.test)?;
        for task in &test {
            if train.iter().any(|t| t.name == task.name) {
                return Err(bad(
                    "test",
                    format!("task `{}` is also a train task; test tasks must be unseen compositions", task.name),
                ));
            }
            if let Some(s) = task.subtasks().iter().find(|s| !train.iter().any(|t| t.subtasks().contains(s))) {
                return Err(bad("test", format!("task `{}` uses subtask `{s}`, which no train task uses", task.name)));
            }
        }
        Ok(Split { name: name.to_string(), train, test, text: text.to_string() })
    }

    /// Hex SHA-256 of the split file's text, to record with a study.
    pub fn sha256(&self) -> String {
        hex::encode(Sha256::digest(self.text.as_bytes()))
    }

    /// The split file's text, exactly as parsed.
    pub fn text(&self) -> &str {
        &self.text
    }
}
