//! The native benchmark: tasks composed of elementary subtasks, in one 2-D arena, at CPU speed.
//!
//! It keeps Meta-World ML's structure (one world and one observation/action space for every
//! task; tasks differ in reward and success functions and in 50 parametric variants each; a
//! hidden goal) while stepping millions of times per second in pure Rust. The requirements
//! are in `shared/design/native-benchmark.md`.
//!
//! # The world (`trainer/data/native/world.toml`)
//! A point gripper (xy, open or closed), one puck, one button, a home pad and a hidden goal,
//! in the arena [-0.6, 0.6]^2. An action is `[dx, dy, grip]`, each clipped to [-1, 1]; the
//! gripper moves by at most 0.05 per axis per step and `grip > 0` closes it.
//! - Grasp: closing an open gripper within 0.10 of the puck grasps it; a held puck sits at
//!   the gripper; opening releases it where it is. The grip acts before the move.
//! - Push: an open gripper that moves closer than 0.08 to a free puck pushes it out to 0.08
//!   along the line through both. A closed gripper passes over a free puck (it is lifted), so
//!   moving with the gripper closed never disturbs the puck. 0.08 exceeds the largest step
//!   (0.05 * sqrt 2), so the gripper cannot jump through the puck.
//! - Button: pressed once the gripper comes within 0.05 of it; it stays pressed for the rest
//!   of the rollout. Home: the gripper within 0.06 of the home pad.
//! - Observation ([`OBS_DIM`] = 10): gripper xy, gripper closed (0/1), puck xy, button xy,
//!   button pressed (0/1), home xy. The goal is not in it; the step protocol appends the
//!   rollout-end flag.
//!
//! Positions are drawn per variant in [-0.45, 0.45]^2 with every pair of the five objects at
//! least 0.2 apart, so no subtask is done at reset and each leg of a task takes at most 18
//! steps: four subtasks fit in H = 100 with room to spare, while a random walk seldom hits a
//! 0.05 target. The margin to the walls keeps the push approach point behind the puck inside
//! the arena. These numbers live in the world file, not in code.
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
//! The trainer applies Meta-World semantics (a rollout succeeds if any step does).
//!
//! Variant `v` of a task is fixed by (benchmark seed, task name, `v`): SHA-256 of those seeds
//! a ChaCha8 stream that draws the initial positions of gripper, puck, button, home pad and
//! goal. [`NativeEnv::reset`] always returns that initial state, bit for bit.
//!
//! # The default split (`trainer/data/native/splits/default.toml`)
//! Train: `reach`, `push`, `grasp-place`, `press`, `press-reach`, `press-grasp-place`,
//! `grasp-place-home`, `reach-press`. Test: `press-push`, `reach-home`, `push-home`,
//! `press-grasp-place-home`.
//!
//! This is the suggested split, kept because it tests the right things: every subtask is
//! trained, each test task recombines trained subtasks in an order never trained (press then
//! push, reach or push then home, and a four-subtask chain longer than any trained one), and
//! training holds both `press-reach` and `reach-press`, so the order of subtasks has to be
//! inferred from rewards rather than assumed. Tasks are told apart from rewards alone: the reward
//! scale 10 / n reveals the number of subtasks at the first step, and the shaped terms differ
//! by which object distance they follow (checked by a test on shared layouts).
//!
//! # Difficulty calibration (H = 100, benchmark seed 0, all 50 variants)
//! Measured by the tests in `tests.rs` (`scripted_policy_solves_every_task`,
//! `random_policy_rarely_succeeds`; run with `--nocapture` to print the table). Random: 4
//! rollouts per variant of uniform actions in [-1, 1]^3.
//!
//! | task                     | split | scripted success | first success: mean (max) | random success |
//! |--------------------------|-------|------------------|---------------------------|----------------|
//! | `reach`                  | train | 100%             |  9.0 (17)                 | 7.5%           |
//! | `push`                   | train | 100%             | 23.0 (36)                 | 0.5%           |
//! | `grasp-place`            | train | 100%             | 17.5 (26)                 | 0.0%           |
//! | `press`                  | train | 100%             |  8.5 (17)                 | 7.0%           |
//! | `press-reach`            | train | 100%             | 17.6 (29)                 | 0.5%           |
//! | `press-grasp-place`      | train | 100%             | 26.9 (43)                 | 0.0%           |
//! | `grasp-place-home`       | train | 100%             | 25.3 (43)                 | 0.0%           |
//! | `reach-press`            | train | 100%             | 17.1 (29)                 | 1.0%           |
//! | `press-push`             | test  | 100%             | 31.5 (50)                 | 0.0%           |
//! | `reach-home`             | test  | 100%             | 17.1 (27)                 | 0.0%           |
//! | `push-home`              | test  | 100%             | 30.5 (51)                 | 0.0%           |
//! | `press-grasp-place-home` | test  | 100%             | 35.5 (48)                 | 0.0%           |
//!
//! Random success averages 1.4% over the twelve tasks (single-subtask tasks 0.5-7.5%,
//! compositions at most 1%). The scripted policy also solves every variant of every task for
//! benchmark seeds 1-20 within 75 steps (`scripted_policy_solves_every_task_for_other_seeds_too`),
//! so even the slowest variant leaves a learner 25 steps of slack, and no task's mean first
//! success comes later than step 36.
//!
//! The benchmark binary `native-bench` measures raw steps per second (random actions, one
//! core, all train tasks).

mod env;
mod scripted;
mod task;
mod world;

#[cfg(test)]
mod tests;

pub use env::NativeEnv;
pub use scripted::scripted_action;
pub use task::{Split, Subtask, Task};
pub use world::{World, WorldVersion};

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
    /// A malformed task name.
    #[error("task `{task}`: {message}")]
    BadTask { task: String, message: String },
    /// A split file that is malformed or breaks the split rules; `key` is `train`, `test` or
    /// `-` for the whole file.
    #[error("split `{split}`: key `{key}`: {message}")]
    Split { split: String, key: String, message: String },
}
