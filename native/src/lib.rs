//! The native benchmark: tasks composed of elementary subtasks, in one 2-D arena, at CPU speed.
//!
//! It keeps Meta-World ML's structure (one world and one observation/action space for every
//! task; tasks differ in reward and success functions and in 50 parametric variants each; a
//! hidden goal) while stepping millions of times per second in pure Rust. Its design, both
//! world versions, the Markov property, the default splits and the calibration gates (with
//! every attempt and its figures) are in `docs/native-benchmark.md`.
//!
//! # The world (`native/data/<version>/world.toml`)
//! A point gripper (xy, open or closed), one puck, one button, a home pad and a hidden goal,
//! in the arena [-0.6, 0.6]^2. An action is `[dx, dy, grip]`, each clipped to [-1, 1]; the
//! gripper moves by at most 0.05 per axis per step and `grip > 0` closes it.
//! - Grasp: closing an open gripper within the grasp radius of the puck grasps it; a held
//!   puck sits at the gripper; opening releases it where it is. The grip acts before the move.
//! - Push: an open gripper that moves closer than the contact radius to a free puck pushes it
//!   (v1: out to that radius along the line through both; v2: by the gripper's own move). A
//!   closed gripper passes over a free puck (it is lifted). The contact radius exceeds the
//!   largest step (0.05 * sqrt 2), so the gripper cannot jump through the puck.
//! - Button: pressed once the gripper comes within its radius; it stays pressed for the rest
//!   of the rollout. Home: the gripper within the home radius of the pad.
//! - Observation ([`World::obs_dim`]): gripper xy, gripper closed (0/1), puck xy, button xy,
//!   button pressed (0/1), home xy ([`V1_OBS_DIM`] = 10 floats, all of v1's); v2 adds puck
//!   held (0/1) and a progress bar of 4 lamps, lamp j lit once more than j subtasks are done.
//!   The goal is not in it; the step protocol appends the rollout-end flag.
//!
//! Positions are drawn per variant in [-0.45, 0.45]^2 with every pair of the five objects at
//! least 0.2 apart, so no subtask is done at reset and each leg of a task takes at most 18
//! steps. These numbers live in the world file, not in code.
//!
//! # Tasks and rewards
//! The subtasks ([`Subtask`]): `reach` (gripper at the goal), `grasp` (puck held), `place`
//! (held puck at the goal), `push` (puck at the goal, gripper open), `press` (button pressed),
//! `home` (gripper on the home pad). A [`Task`] is a sequence of them, named by joining their
//! names with '-' (`press-grasp-place`); split files list tasks by name, so any new
//! composition runs by editing data only.
//!
//! Within a rollout the stage `i` is the first subtask not yet done; progress latches (a
//! step may complete several stages at once). The reward is `10 * (i + shaped_i) / n` for `n`
//! subtasks, with `shaped_i` in [0, 1] (the formulas are in the world file's `[shaping]`), so
//! completing a subtask raises the floor for the later ones; once all are done the last
//! one's shaped reward keeps being paid, which makes the reward 10 exactly while it holds. A
//! step succeeds when every subtask has been completed and the last one holds at that step.
//! The trainer applies Meta-World semantics (a rollout succeeds if any step does). In v1 the
//! stage is not observed, so a task is not Markov given the task; v2's progress lamps show it.
//!
//! Variant `v` of a task is fixed by (benchmark seed, task name, `v`): SHA-256 of those seeds
//! a ChaCha8 stream that draws the initial positions of gripper, puck, button, home pad and
//! goal. [`NativeEnv::reset`] always returns that initial state, bit for bit.
//!
//! # Default splits (`native/data/<version>/splits/default.toml`)
//! v2: train `push`, `grasp-place`, `press-reach`, `reach-press`, `reach-push`, `press-home`,
//! `home-push`, `grasp-home`, `grasp-press`; test `press-push`, `reach-home`, `push-home`,
//! `push-press`. Every subtask of a test task is trained at the position it has there. v1: train `reach`, `push`, `grasp-place`, `press`,
//! `press-reach`, `press-grasp-place`, `grasp-place-home`, `reach-press`; test `press-push`,
//! `reach-home`, `push-home`, `press-grasp-place-home`.
//!
//! The calibration tables (scripted and random policies on every task) are printed by the
//! tests in `tests.rs` (`scripted_policy_solves_every_task`, `random_policy_rarely_succeeds`;
//! run with `--nocapture`) and recorded in `docs/native-benchmark.md`. The benchmark binary
//! `native-bench` measures raw steps per second (random actions, one core, all train tasks).
//!
//! This crate has no other part of sdvt in it (no libtorch, no Python), so that both the
//! trainer (`sdvt_trainer::native::NativePool` serves it as an environment pool) and the Python
//! extension module (`native-py/`, the Gymnasium environments) step the same code. A benchmark
//! record's native fields, and how an environment's observation is rebuilt from them
//! (calibration oracles included), are in [`record`] and [`Observation`].

mod env;
mod oracle;
pub mod record;
mod scripted;
mod task;
mod version;
mod world;

#[cfg(test)]
mod tests;

pub use env::NativeEnv;
pub use oracle::{Observation, Oracle};
pub use scripted::scripted_action;
pub use task::{Split, Subtask, Task};
pub use version::WorldVersion;
pub use world::World;

/// Floats per observation in world version 1: gripper xy, gripper closed, puck xy, button xy,
/// button pressed, home xy. Version 2 appends the held flag and the progress lamps
/// ([`World::obs_dim`]).
pub const V1_OBS_DIM: usize = 10;
/// The longest observation any world writes (version 2 with a lamp per possible subtask), for
/// buffers sized before the world is known.
pub const MAX_OBS_DIM: usize = V1_OBS_DIM + 1 + MAX_SUBTASKS;
/// Floats per action: dx, dy, grip.
pub const ACTION_DIM: usize = 3;
/// Parametric variants per task.
pub const NUM_VARIANTS: u32 = 50;
/// Most subtasks in one task.
pub const MAX_SUBTASKS: usize = 8;

/// Errors from parsing world files, task names and split files; each names what is at fault.
#[derive(Debug, thiserror::Error)]
pub enum NativeError {
    /// A world file that is not valid TOML or lacks / misspells a key.
    #[error("{file}: {message}")]
    Toml { file: String, message: String },
    /// A world version name that is not one of [`WorldVersion::ALL`].
    #[error("unknown native world `{name}` (known: v1, v2)")]
    UnknownWorld { name: String },
    /// A world file value out of its allowed range.
    #[error("{file}: key `{key}`: {message}")]
    WorldValue { file: String, key: String, message: String },
    /// A task name with a part that is not one of the six subtasks.
    #[error("task `{task}`: unknown subtask `{subtask}` (the subtasks are reach, grasp, place, push, press, home)")]
    UnknownSubtask { task: String, subtask: String },
    /// An oracle name that is neither a record's value nor a command-line one.
    #[error("unknown native oracle `{name}` (full or current; recorded as goal+subtasks or goal+current-subtask)")]
    UnknownOracle { name: String },
    /// A malformed task name.
    #[error("task `{task}`: {message}")]
    BadTask { task: String, message: String },
    /// A split file that is malformed or breaks the split rules; `key` is `train`, `test` or
    /// `-` for the whole file.
    #[error("split `{split}`: key `{key}`: {message}")]
    Split { split: String, key: String, message: String },
}
