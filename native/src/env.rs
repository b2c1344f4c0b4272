//! The environment: one (task, variant) of the arena, stepped without allocating.

use sha2::{Digest, Sha256};

use crate::task::{Subtask, Task};
use crate::version::WorldVersion;
use crate::world::World;
use crate::world::{GraspRule, Params, PushApproach, PushDone, PushRule, BUTTON, GOAL, GRIPPER, HOME, PUCK};
use crate::{ACTION_DIM, NUM_VARIANTS, V1_OBS_DIM};

/// Everything that changes within a rollout, plus the hidden goal. `Copy`, so `reset` is a
/// plain assignment of the variant's initial state.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct State {
    pub gripper: [f32; 2],
    pub closed: bool,
    pub held: bool,
    pub puck: [f32; 2],
    pub button: [f32; 2],
    pub pressed: bool,
    pub home: [f32; 2],
    pub goal: [f32; 2],
    /// Index of the first subtask not yet completed (`n` once all are); only ever grows.
    pub stage: usize,
}

/// One variant of one task. Create one per meta-episode with [`NativeEnv::new`]; every
/// [`NativeEnv::reset`] returns it to the same initial state.
#[derive(Clone, Debug)]
pub struct NativeEnv {
    params: Params,
    task: Task,
    variant: u32,
    init: State,
    state: State,
}

/// The 32-byte seed of a variant's layout: SHA-256 over the benchmark seed, the task name
/// (length-prefixed) and the variant index, so variants of different tasks are independent.
fn variant_seed(benchmark_seed: u64, task: &str, variant: u32) -> [u8; 32] {
    let mut h = Sha256::new();
    h.update(b"sdvt-native-variant\0");
    h.update(benchmark_seed.to_le_bytes());
    h.update((task.len() as u64).to_le_bytes());
    h.update(task.as_bytes());
    h.update(variant.to_le_bytes());
    h.finalize().into()
}

#[inline]
fn clip(a: f32) -> f32 {
    // NaN counts as 0 (no move, gripper open).
    if a.is_nan() {
        0.0
    } else {
        a.clamp(-1.0, 1.0)
    }
}

#[inline]
pub(crate) fn dist(a: [f32; 2], b: [f32; 2]) -> f32 {
    let dx = a[0] - b[0];
    let dy = a[1] - b[1];
    (dx * dx + dy * dy).sqrt()
}

/// 1 within `r`, then decaying as 1 / (1 + (d - r) / scale).
#[inline]
fn tolerance(d: f32, r: f32, scale: f32) -> f32 {
    if d <= r {
        1.0
    } else {
        1.0 / (1.0 + (d - r) / scale)
    }
}

/// Whether `subtask` holds in state `s`.
#[inline]
pub(crate) fn done(p: &Params, s: &State, subtask: Subtask) -> bool {
    match subtask {
        Subtask::Reach => dist(s.gripper, s.goal) <= p.r_goal,
        Subtask::Grasp => s.held,
        Subtask::Place => s.held && dist(s.puck, s.goal) <= p.r_goal,
        Subtask::Push => {
            let grip_allows = match p.push_done {
                PushDone::Open => !s.closed,
                PushDone::OnGoal => true,
            };
            grip_allows && dist(s.puck, s.goal) <= p.r_goal
        }
        Subtask::Press => s.pressed,
        Subtask::Home => dist(s.gripper, s.home) <= p.r_home,
    }
}

/// The shaped reward of `subtask` in state `s`, in [0, 1]; 1 whenever it is done.
#[inline]
fn shaped(p: &Params, s: &State, subtask: Subtask) -> f32 {
    let k = p.distance_scale;
    let grasp_shaped =
        |s: &State| if s.held { 1.0 } else { p.grasp_approach * tolerance(dist(s.gripper, s.puck), p.r_grasp, k) };
    match subtask {
        Subtask::Reach => tolerance(dist(s.gripper, s.goal), p.r_goal, k),
        Subtask::Grasp => grasp_shaped(s),
        Subtask::Place => {
            if s.held {
                p.place_hold + (1.0 - p.place_hold) * tolerance(dist(s.puck, s.goal), p.r_goal, k)
            } else {
                p.place_hold * grasp_shaped(s)
            }
        }
        Subtask::Push => {
            if done(p, s, Subtask::Push) {
                1.0
            } else {
                let target = match p.push_approach_to {
                    PushApproach::Puck => s.puck,
                    PushApproach::Behind => behind_puck(p, s),
                };
                let approach = tolerance(dist(s.gripper, target), p.r_contact, k);
                let progress = tolerance(dist(s.puck, s.goal), p.r_goal, k);
                let value = p.push_approach * approach + (1.0 - p.push_approach) * progress;
                if s.closed {
                    value * p.push_closed
                } else {
                    value
                }
            }
        }
        Subtask::Press => {
            if s.pressed {
                1.0
            } else {
                tolerance(dist(s.gripper, s.button), p.r_button, k)
            }
        }
        Subtask::Home => tolerance(dist(s.gripper, s.home), p.r_home, k),
    }
}

/// The point one contact radius behind the puck on the far side from the goal (the puck itself
/// when it sits on the goal).
#[inline]
fn behind_puck(p: &Params, s: &State) -> [f32; 2] {
    let d = dist(s.goal, s.puck);
    if d < 1e-6 {
        return s.puck;
    }
    let k = p.r_contact / d;
    [s.puck[0] - (s.goal[0] - s.puck[0]) * k, s.puck[1] - (s.goal[1] - s.puck[1]) * k]
}

/// The radial push: the puck out to the contact radius along the line from the gripper through
/// it. The contact radius exceeds the largest step, so a gripper coming from outside cannot have
/// passed the puck's centre. Landing exactly on it (only possible from inside, after a
/// release), push along the move instead.
fn push_out(p: &Params, s: &mut State, from: [f32; 2], after: f32) {
    let h = p.half_extent;
    let (ux, uy) = if after > 1e-6 {
        ((s.puck[0] - s.gripper[0]) / after, (s.puck[1] - s.gripper[1]) / after)
    } else {
        let (mx, my) = (s.gripper[0] - from[0], s.gripper[1] - from[1]);
        let m = (mx * mx + my * my).sqrt();
        (mx / m, my / m)
    };
    s.puck[0] = (s.gripper[0] + ux * p.r_contact).clamp(-h, h);
    s.puck[1] = (s.gripper[1] + uy * p.r_contact).clamp(-h, h);
}

impl NativeEnv {
    /// Variant `variant` (< [`NUM_VARIANTS`]) of `task` in `world`, for `benchmark_seed`. Its
    /// initial positions depend only on (seed, task name, variant). Allocates only the clone
    /// of `task`.
    ///
    /// # Panics
    /// If `variant >= NUM_VARIANTS`, or if `world` cannot show the task's stages
    /// ([`World::check_task`], which pools call first to report it as an error).
    pub fn new(world: &World, task: &Task, variant: u32, benchmark_seed: u64) -> NativeEnv {
        assert!(variant < NUM_VARIANTS, "native benchmark variant {variant} out of range 0..{NUM_VARIANTS}");
        if let Err(e) = world.check_task(task) {
            panic!("{e}");
        }
        let params = world.params;
        let layout = params.sample_layout(variant_seed(benchmark_seed, &task.name, variant));
        let init = State {
            gripper: layout[GRIPPER],
            closed: false,
            held: false,
            puck: layout[PUCK],
            button: layout[BUTTON],
            pressed: false,
            home: layout[HOME],
            goal: layout[GOAL],
            stage: 0,
        };
        NativeEnv { params, task: task.clone(), variant, init, state: init }
    }

    /// Returns to the variant's initial state and writes its observation
    /// ([`World::obs_dim`] floats).
    pub fn reset(&mut self, obs: &mut [f32]) {
        self.state = self.init;
        self.write_obs(obs);
    }

    /// Applies `action` (`ACTION_DIM` floats: dx, dy, grip; each clipped to [-1, 1], NaN read
    /// as 0; with a grip hysteresis `h`, a grip within [-h, h] keeps the gripper as it is),
    /// writes the next observation, and returns the stage-structured reward in [0, 10]
    /// and whether the task is succeeded at this step.
    ///
    /// Order within a step: the grip acts first at the current position (closing within the
    /// grasp radius grasps the puck: in v1 only from open, in v2 also when already closed;
    /// opening releases it), then the
    /// gripper moves (clamped to the arena), a held puck follows it, and an open gripper that
    /// moved closer to a free puck than the contact radius pushes it by the world's push rule
    /// (out to that radius in v1, along the gripper's move in v2).
    pub fn step(&mut self, action: &[f32], obs: &mut [f32]) -> (f32, bool) {
        let action = &action[..ACTION_DIM];
        let p = &self.params;
        let s = &mut self.state;

        let grip = clip(action[2]);
        let closing = if p.grip_hysteresis == 0.0 {
            grip > 0.0
        } else if s.closed {
            grip >= -p.grip_hysteresis
        } else {
            grip > p.grip_hysteresis
        };
        if !closing {
            s.held = false;
        } else if (p.grasp == GraspRule::Closed || !s.closed) && dist(s.gripper, s.puck) <= p.r_grasp {
            s.held = true;
        }
        s.closed = closing;

        let h = p.half_extent;
        let from = s.gripper;
        let before = dist(from, s.puck);
        s.gripper[0] = (s.gripper[0] + clip(action[0]) * p.max_step).clamp(-h, h);
        s.gripper[1] = (s.gripper[1] + clip(action[1]) * p.max_step).clamp(-h, h);
        if s.held {
            s.puck = s.gripper;
        } else if !s.closed {
            let after = dist(s.gripper, s.puck);
            if after < p.r_contact && after < before {
                match p.push {
                    PushRule::Radial => push_out(p, s, from, after),
                    PushRule::AlongMove => {
                        // The puck moves with the gripper, so their distance stays what it
                        // was before the move (at least the contact radius, unless a wall
                        // stops the puck).
                        s.puck[0] = (s.puck[0] + s.gripper[0] - from[0]).clamp(-h, h);
                        s.puck[1] = (s.puck[1] + s.gripper[1] - from[1]).clamp(-h, h);
                    }
                }
            }
        }
        if !s.pressed && dist(s.gripper, s.button) <= p.r_button {
            s.pressed = true;
        }

        let subtasks = self.task.subtasks();
        let n = subtasks.len();
        while s.stage < n && done(p, s, subtasks[s.stage]) {
            s.stage += 1;
        }
        // Once every subtask is done, the last one's shaped reward keeps being paid, so the
        // reward is 10 exactly while it holds.
        let current = s.stage.min(n - 1);
        let reward = 10.0 * (current as f32 + shaped(p, s, subtasks[current])) / n as f32;
        let success = s.stage == n && done(p, s, subtasks[n - 1]);
        self.write_obs(obs);
        (reward, success)
    }

    /// The task this environment rewards.
    pub fn task(&self) -> &Task {
        &self.task
    }

    /// The variant index.
    pub fn variant(&self) -> u32 {
        self.variant
    }

    /// The hidden goal position. Not part of the observation: for oracles and diagnostics.
    pub fn goal(&self) -> [f32; 2] {
        self.state.goal
    }

    /// Index of the first subtask not yet completed in this rollout (the number of subtasks
    /// once all are). For oracles and diagnostics.
    pub fn stage(&self) -> usize {
        self.state.stage
    }

    /// The subtask due now: the first not yet completed, or the last once all are (it must
    /// keep holding). For the current-subtask oracle and diagnostics.
    pub fn current_subtask(&self) -> Subtask {
        let subtasks = self.task.subtasks();
        subtasks[self.state.stage.min(subtasks.len() - 1)]
    }

    pub(crate) fn params(&self) -> &Params {
        &self.params
    }

    pub(crate) fn state(&self) -> &State {
        &self.state
    }

    /// Gripper xy, gripper closed (0/1), puck xy, button xy, button pressed (0/1), home xy;
    /// from version 2 also puck held (0/1) and the progress lamps (lamp j is 1 once more than
    /// j subtasks are done), so that the reward is a function of what is observed and the
    /// hidden task (docs/native-benchmark.md, "The Markov property").
    #[inline]
    fn write_obs(&self, obs: &mut [f32]) {
        let s = &self.state;
        if self.params.version != WorldVersion::V1 {
            let extra = &mut obs[V1_OBS_DIM..V1_OBS_DIM + 1 + self.params.progress_lamps];
            extra[0] = if s.held { 1.0 } else { 0.0 };
            for (j, lamp) in extra[1..].iter_mut().enumerate() {
                *lamp = if s.stage > j { 1.0 } else { 0.0 };
            }
        }
        let obs = &mut obs[..V1_OBS_DIM];
        obs[0] = s.gripper[0];
        obs[1] = s.gripper[1];
        obs[2] = if s.closed { 1.0 } else { 0.0 };
        obs[3] = s.puck[0];
        obs[4] = s.puck[1];
        obs[5] = s.button[0];
        obs[6] = s.button[1];
        obs[7] = if s.pressed { 1.0 } else { 0.0 };
        obs[8] = s.home[0];
        obs[9] = s.home[1];
    }

    /// Test hook: the same variant layout under another task.
    #[cfg(test)]
    pub(crate) fn with_task(&self, task: &Task) -> NativeEnv {
        let mut env = self.clone();
        env.task = task.clone();
        env.state.stage = 0;
        env.init.stage = 0;
        env
    }

    /// Test hook: move the hidden goal (of the current and the initial state).
    #[cfg(test)]
    pub(crate) fn set_goal(&mut self, goal: [f32; 2]) {
        self.state.goal = goal;
        self.init.goal = goal;
    }

    /// Test hook: direct access to the state.
    #[cfg(test)]
    pub(crate) fn state_mut(&mut self) -> &mut State {
        &mut self.state
    }
}
