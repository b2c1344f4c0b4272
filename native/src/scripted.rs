//! A scripted policy that is told the task: it reads the hidden goal and the current stage and
//! drives the gripper through the subtasks in order. It exists to show every task is solvable
//! within the horizon (the difficulty calibration in the module docs), never to train on.

use crate::env::NativeEnv;
use crate::env::{dist, State};
use crate::task::Subtask;
use crate::world::{GraspRule, Params};

const OPEN: f32 = -1.0;
const CLOSE: f32 = 1.0;

/// The scripted action for `env`'s current state: `[dx, dy, grip]`.
///
/// - reach, press, home: move straight to the goal, button or home pad with the gripper
///   closed (a closed gripper passes over a free puck without touching it).
/// - grasp: move to the puck open; within the grasp radius, close (opening first if closed).
///   Where a closed gripper grasps (v2), move to the puck closed.
/// - place: grasp if the puck is not held, else carry it to the goal.
/// - push: travel closed to a point just behind the puck on the goal's far side, open, then
///   push towards the goal, re-aligning whenever the puck drifts off the line. Where a closed
///   gripper grasps (v2), carry the puck to the goal and open there.
///
/// Once every subtask is done it keeps doing the last one, so the success keeps holding.
pub fn scripted_action(env: &NativeEnv) -> [f32; 3] {
    let p = env.params();
    let s = env.state();
    let subtasks = env.task().subtasks();
    let current = subtasks[s.stage.min(subtasks.len() - 1)];
    match current {
        Subtask::Reach => travel(p, s.gripper, s.goal, CLOSE),
        Subtask::Press => travel(p, s.gripper, s.button, CLOSE),
        Subtask::Home => travel(p, s.gripper, s.home, CLOSE),
        Subtask::Grasp => grasp(p, s),
        Subtask::Place if s.held => travel(p, s.gripper, s.goal, CLOSE),
        Subtask::Place => grasp(p, s),
        Subtask::Push => push(p, s),
    }
}

/// The move towards `to`, as far as one step allows, keeping the direction.
fn toward(p: &Params, from: [f32; 2], to: [f32; 2]) -> [f32; 2] {
    let ax = (to[0] - from[0]) / p.max_step;
    let ay = (to[1] - from[1]) / p.max_step;
    let m = ax.abs().max(ay.abs());
    if m > 1.0 {
        [ax / m, ay / m]
    } else {
        [ax, ay]
    }
}

fn travel(p: &Params, from: [f32; 2], to: [f32; 2], grip: f32) -> [f32; 3] {
    let [dx, dy] = toward(p, from, to);
    [dx, dy, grip]
}

fn grasp(p: &Params, s: &State) -> [f32; 3] {
    if s.held {
        return [0.0, 0.0, CLOSE];
    }
    if p.grasp == GraspRule::Closed {
        // A closed gripper picks the puck up as soon as it is within the grasp radius.
        return travel(p, s.gripper, s.puck, CLOSE);
    }
    if dist(s.gripper, s.puck) <= p.r_grasp {
        // The grip acts before the move: close from open to grasp, else open first.
        return [0.0, 0.0, if s.closed { OPEN } else { CLOSE }];
    }
    // Open, so the last approach stops at the contact radius, inside the grasp radius.
    travel(p, s.gripper, s.puck, OPEN)
}

fn push(p: &Params, s: &State) -> [f32; 3] {
    if p.grasp == GraspRule::Closed {
        // Travelling closed over the puck would pick it up, so carry it instead: to the goal,
        // then let go (the puck stays where it is released).
        if !s.held {
            return grasp(p, s);
        }
        if dist(s.puck, s.goal) <= 0.5 * p.r_goal {
            return [0.0, 0.0, OPEN];
        }
        return travel(p, s.gripper, s.goal, CLOSE);
    }
    if s.held {
        return [0.0, 0.0, OPEN];
    }
    let to_goal = [s.goal[0] - s.puck[0], s.goal[1] - s.puck[1]];
    let remaining = dist(s.goal, s.puck);
    if remaining <= 0.25 * p.r_goal {
        return [0.0, 0.0, OPEN];
    }
    let u = [to_goal[0] / remaining, to_goal[1] / remaining];
    let d = dist(s.gripper, s.puck);
    // Cosine between the gripper-to-puck direction and the puck-to-goal direction.
    let cos = if d > 1e-6 { ((s.puck[0] - s.gripper[0]) * u[0] + (s.puck[1] - s.gripper[1]) * u[1]) / d } else { -1.0 };
    // Stand-off behind the puck: beyond contact (no push yet), within grasp.
    let standoff = 0.5 * (p.r_contact + p.r_grasp);
    if !s.closed && d <= standoff + 0.01 && cos >= 0.9 {
        // Aligned: aim the gripper at where it stands once the puck has moved along u by
        // one step (at most the remaining distance); the contact pushes the puck there.
        let advance = remaining.min(0.9 * p.max_step);
        let target = [s.puck[0] + u[0] * (advance - p.r_contact), s.puck[1] + u[1] * (advance - p.r_contact)];
        return travel(p, s.gripper, target, OPEN);
    }
    if !s.closed && d <= p.r_grasp {
        // Misaligned but close enough that closing would grasp: back away radially, open
        // (moving away never pushes).
        let away =
            if d > 1e-6 { [(s.gripper[0] - s.puck[0]) / d, (s.gripper[1] - s.puck[1]) / d] } else { [-u[0], -u[1]] };
        return [away[0], away[1], OPEN];
    }
    let behind = [s.puck[0] - u[0] * standoff, s.puck[1] - u[1] * standoff];
    if dist(s.gripper, behind) <= 0.005 {
        // Arrived (closed): open in place.
        return [0.0, 0.0, OPEN];
    }
    // Travel closed, passing over the puck if it is in the way.
    travel(p, s.gripper, behind, CLOSE)
}
