//! The world file: its version, arena, radii, spawn boxes, reward shaping constants and (from
//! version 2) the progress display, parsed from TOML into [`World`] and checked so that every
//! variant it can produce is well posed.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Deserialize;
use sha2::{Digest, Sha256};

use crate::task::Task;
use crate::version::WorldVersion;
use crate::NativeError;

/// The world files compiled into the binary, one per version.
const WORLD_V1: &str = include_str!("../data/v1/world.toml");
const WORLD_V2: &str = include_str!("../data/v2/world.toml");

/// Draws per variant before the sampler gives up on `min_separation` and keeps the last draw.
/// [`World::from_toml`] rejects worlds where that could plausibly happen (see `check_spawn`).
const MAX_SPAWN_TRIES: usize = 1000;

/// Index of each object in [`Params::spawn`] and in a sampled layout.
pub(crate) const GRIPPER: usize = 0;
pub(crate) const PUCK: usize = 1;
pub(crate) const BUTTON: usize = 2;
pub(crate) const HOME: usize = 3;
pub(crate) const GOAL: usize = 4;
const OBJECT_KEYS: [&str; 5] = ["gripper", "puck", "button", "home", "goal"];

/// A parsed and validated world file. Cheap to clone; environments copy its parameters.
#[derive(Clone, Debug)]
pub struct World {
    text: String,
    pub(crate) params: Params,
}

/// An axis-aligned box positions are drawn from: `x = [lo, hi]`, `y = [lo, hi]`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct SpawnBox {
    pub x: [f32; 2],
    pub y: [f32; 2],
}

/// The numbers the simulation uses, in `f32` and all `Copy`, so an environment holds its own.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct Params {
    pub version: WorldVersion,
    /// Lamps of the progress bar (0 in version 1, which has none).
    pub progress_lamps: usize,
    pub half_extent: f32,
    pub max_step: f32,
    pub push: PushRule,
    pub grasp: GraspRule,
    pub push_done: PushDone,
    /// 0: `grip > 0` closes, else opens (v1). Above 0: `grip > h` closes, `grip < -h` opens,
    /// anything between keeps the gripper as it is.
    pub grip_hysteresis: f32,
    pub r_goal: f32,
    pub r_grasp: f32,
    pub r_contact: f32,
    pub r_button: f32,
    pub r_home: f32,
    pub min_separation: f32,
    /// Indexed by [`GRIPPER`], [`PUCK`], [`BUTTON`], [`HOME`], [`GOAL`].
    pub spawn: [SpawnBox; 5],
    pub distance_scale: f32,
    pub grasp_approach: f32,
    pub place_hold: f32,
    pub push_approach: f32,
    pub push_approach_to: PushApproach,
    pub push_closed: f32,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawWorld {
    /// Absent in version 1's file.
    version: Option<u32>,
    arena: RawArena,
    radii: RawRadii,
    spawn: RawSpawn,
    shaping: RawShaping,
    /// Version 2 and later.
    progress: Option<RawProgress>,
    /// Absent in version 1's file (a push is done with the gripper open).
    success: Option<RawSuccess>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawSuccess {
    push: Option<String>,
}

/// When `push` is done.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum PushDone {
    /// The puck on the goal with the gripper open (v1): a puck carried there must be let go.
    Open,
    /// The puck on the goal, held or not (v2 from calibration attempt 9): the push is about
    /// where the puck ends up, so carrying it there counts.
    OnGoal,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawProgress {
    lamps: u32,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawArena {
    half_extent: f64,
    max_step: f64,
    /// Absent in version 1's file (radial).
    push: Option<String>,
    /// Absent in version 1's file (closing).
    grasp: Option<String>,
    /// Absent in version 1's file (0).
    grip_hysteresis: Option<f64>,
}

/// When a gripper within the grasp radius of a free puck takes hold of it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum GraspRule {
    /// Only on closing, from open (v1): a grasp is an open-then-close at the right moment, and a
    /// closed gripper passes over a free puck.
    Closing,
    /// Whenever it is closed there (v2): a closed gripper that comes to the puck picks it up.
    Closed,
}

/// What the approach term of the push reward measures the gripper's distance to.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum PushApproach {
    /// The puck (v1): being next to the puck on any side pays the same.
    Puck,
    /// The point behind the puck, one contact radius from its centre on the far side from the
    /// goal (v2): where a push towards the goal starts.
    Behind,
}

/// How an open gripper that moves into contact with a free puck moves it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum PushRule {
    /// Out to the contact radius along the line from the gripper through the puck (v1): the
    /// puck goes where the contact point sends it, so pushing straight needs alignment.
    Radial,
    /// By the gripper's own displacement, as a flat paddle would: the puck goes the way the
    /// gripper moves (v2).
    AlongMove,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawRadii {
    goal: f64,
    grasp: f64,
    contact: f64,
    button: f64,
    home: f64,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawSpawn {
    min_separation: f64,
    gripper: RawBox,
    puck: RawBox,
    button: RawBox,
    home: RawBox,
    goal: RawBox,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawBox {
    x: [f64; 2],
    y: [f64; 2],
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawShaping {
    distance_scale: f64,
    grasp_approach: f64,
    place_hold: f64,
    push_approach: f64,
    /// Absent in version 1's file (the puck).
    push_approach_to: Option<String>,
    push_closed: f64,
}

impl World {
    /// The world of the default version ([`WorldVersion::DEFAULT`]).
    pub fn default_world() -> Result<World, NativeError> {
        World::builtin(WorldVersion::DEFAULT)
    }

    /// The world file of `version` compiled into the binary
    /// (`native/data/<version>/world.toml`).
    pub fn builtin(version: WorldVersion) -> Result<World, NativeError> {
        let text = match version {
            WorldVersion::V1 => WORLD_V1,
            WorldVersion::V2 => WORLD_V2,
        };
        let label = format!("world file native/data/{}/world.toml", version.name());
        let world = World::parse_labeled(text, &label)?;
        debug_assert_eq!(world.version(), version);
        Ok(world)
    }

    /// The version this world file declares.
    pub fn version(&self) -> WorldVersion {
        self.params.version
    }

    /// Floats per observation in this world (before any oracle extension): 10 in version 1;
    /// version 2 adds the held flag and the progress lamps.
    pub fn obs_dim(&self) -> usize {
        match self.params.version {
            WorldVersion::V1 => crate::V1_OBS_DIM,
            WorldVersion::V2 => crate::V1_OBS_DIM + 1 + self.params.progress_lamps,
        }
    }

    /// The most subtasks a task may have in this world: version 2's progress bar must be able
    /// to show every stage.
    pub fn max_subtasks(&self) -> usize {
        match self.params.version {
            WorldVersion::V1 => crate::MAX_SUBTASKS,
            WorldVersion::V2 => self.params.progress_lamps,
        }
    }

    /// Refuses a task this world cannot run (more subtasks than its progress bar shows).
    pub fn check_task(&self, task: &Task) -> Result<(), NativeError> {
        let n = task.subtasks().len();
        if n > self.max_subtasks() {
            return Err(NativeError::BadTask {
                task: task.name.clone(),
                message: format!(
                    "{n} subtasks, but world {} shows at most {} (progress.lamps)",
                    self.version(),
                    self.max_subtasks()
                ),
            });
        }
        Ok(())
    }

    /// Parses and validates a world file's text.
    pub fn from_toml(text: &str) -> Result<World, NativeError> {
        World::parse_labeled(text, "world file")
    }

    /// Hex SHA-256 of the world file's text, to record with a study.
    pub fn sha256(&self) -> String {
        hex::encode(Sha256::digest(self.text.as_bytes()))
    }

    /// The world file's text, exactly as parsed.
    pub fn text(&self) -> &str {
        &self.text
    }

    fn parse_labeled(text: &str, label: &str) -> Result<World, NativeError> {
        let raw: RawWorld =
            toml::from_str(text).map_err(|e| NativeError::Toml { file: label.to_string(), message: e.to_string() })?;
        let params = Params::from_raw(&raw, label)?;
        Ok(World { text: text.to_string(), params })
    }
}

fn bad(label: &str, key: &str, message: String) -> NativeError {
    NativeError::WorldValue { file: label.to_string(), key: key.to_string(), message }
}

/// `value` as a finite `f32` strictly above `min`.
fn above(label: &str, key: &str, value: f64, min: f64, what: &str) -> Result<f32, NativeError> {
    if !value.is_finite() || value <= min {
        return Err(bad(label, key, format!("must be a finite number greater than {what}, got {value}")));
    }
    Ok(value as f32)
}

/// `value` as a finite `f32` in [0, 1].
fn unit(label: &str, key: &str, value: f64) -> Result<f32, NativeError> {
    if !value.is_finite() || !(0.0..=1.0).contains(&value) {
        return Err(bad(label, key, format!("must be in [0, 1], got {value}")));
    }
    Ok(value as f32)
}

impl Params {
    fn from_raw(raw: &RawWorld, label: &str) -> Result<Params, NativeError> {
        let version = match raw.version {
            None | Some(1) => WorldVersion::V1,
            Some(2) => WorldVersion::V2,
            Some(other) => return Err(bad(label, "version", format!("unknown world version {other} (known: 1, 2)"))),
        };
        let progress_lamps = match (version, &raw.progress) {
            (WorldVersion::V1, None) => 0,
            (WorldVersion::V1, Some(_)) => {
                return Err(bad(label, "progress", "version 1 has no progress display (set version = 2)".into()))
            }
            (_, None) => {
                return Err(bad(
                    label,
                    "progress",
                    format!("missing: version {} needs [progress] lamps", version.number()),
                ))
            }
            (_, Some(p)) if !(1..=crate::MAX_SUBTASKS as u32).contains(&p.lamps) => {
                return Err(bad(
                    label,
                    "progress.lamps",
                    format!("must be in 1..={}, got {}", crate::MAX_SUBTASKS, p.lamps),
                ))
            }
            (_, Some(p)) => p.lamps as usize,
        };
        let half_extent = above(label, "arena.half_extent", raw.arena.half_extent, 0.0, "0")?;
        let max_step = above(label, "arena.max_step", raw.arena.max_step, 0.0, "0")?;
        if max_step >= half_extent {
            return Err(bad(label, "arena.max_step", format!("must be below arena.half_extent ({half_extent})")));
        }
        let push = match raw.arena.push.as_deref() {
            None | Some("radial") => PushRule::Radial,
            Some("along-move") => PushRule::AlongMove,
            Some(other) => {
                return Err(bad(label, "arena.push", format!("must be \"radial\" or \"along-move\", got \"{other}\"")))
            }
        };
        let grasp = match raw.arena.grasp.as_deref() {
            None | Some("closing") => GraspRule::Closing,
            Some("closed") => GraspRule::Closed,
            Some(other) => {
                return Err(bad(label, "arena.grasp", format!("must be \"closing\" or \"closed\", got \"{other}\"")))
            }
        };
        let push_done = match raw.success.as_ref().and_then(|s| s.push.as_deref()) {
            None | Some("open") => PushDone::Open,
            Some("on-goal") => PushDone::OnGoal,
            Some(other) => {
                return Err(bad(label, "success.push", format!("must be \"open\" or \"on-goal\", got \"{other}\"")))
            }
        };
        let r = &raw.radii;
        let r_goal = above(label, "radii.goal", r.goal, 0.0, "0")?;
        let r_button = above(label, "radii.button", r.button, 0.0, "0")?;
        let r_home = above(label, "radii.home", r.home, 0.0, "0")?;
        // A diagonal step is max_step * sqrt 2 long; a contact radius above that means an open
        // gripper approaching the puck always ends a step on the near side of its centre.
        let diagonal = raw.arena.max_step * std::f64::consts::SQRT_2;
        let r_contact = above(
            label,
            "radii.contact",
            r.contact,
            diagonal,
            &format!("the largest step, arena.max_step * sqrt 2 = {diagonal:.4} (else the gripper can jump through the puck)"),
        )?;
        let r_grasp = above(
            label,
            "radii.grasp",
            r.grasp,
            r.contact,
            &format!("radii.contact = {} (else an open gripper can never get close enough to grasp)", r.contact),
        )?;

        let s = &raw.spawn;
        let largest_radius = [r.goal, r.grasp, r.button, r.home].into_iter().fold(0.0, f64::max);
        let min_separation = above(
            label,
            "spawn.min_separation",
            s.min_separation,
            largest_radius,
            &format!("every radius except contact (largest {largest_radius}), so that no subtask is done at reset"),
        )?;
        let boxes = [&s.gripper, &s.puck, &s.button, &s.home, &s.goal];
        let mut spawn = [SpawnBox { x: [0.0; 2], y: [0.0; 2] }; 5];
        for (k, raw_box) in boxes.iter().enumerate() {
            for (axis, range) in [("x", raw_box.x), ("y", raw_box.y)] {
                let key = format!("spawn.{}.{axis}", OBJECT_KEYS[k]);
                let [lo, hi] = range;
                if !lo.is_finite() || !hi.is_finite() || lo > hi {
                    return Err(bad(label, &key, format!("must be [lo, hi] with finite lo <= hi, got [{lo}, {hi}]")));
                }
                let h = raw.arena.half_extent;
                if lo < -h || hi > h {
                    return Err(bad(label, &key, format!("[{lo}, {hi}] leaves the arena [-{h}, {h}]")));
                }
                let pair = [lo as f32, hi as f32];
                if axis == "x" {
                    spawn[k].x = pair;
                } else {
                    spawn[k].y = pair;
                }
            }
        }

        let sh = &raw.shaping;
        let params = Params {
            version,
            progress_lamps,
            half_extent,
            max_step,
            push,
            grasp,
            push_done,
            grip_hysteresis: match raw.arena.grip_hysteresis {
                None => 0.0,
                Some(h) if h.is_finite() && (0.0..1.0).contains(&h) => h as f32,
                Some(h) => return Err(bad(label, "arena.grip_hysteresis", format!("must be in [0, 1), got {h}"))),
            },
            r_goal,
            r_grasp,
            r_contact,
            r_button,
            r_home,
            min_separation,
            spawn,
            distance_scale: above(label, "shaping.distance_scale", sh.distance_scale, 0.0, "0")?,
            grasp_approach: unit(label, "shaping.grasp_approach", sh.grasp_approach)?,
            place_hold: unit(label, "shaping.place_hold", sh.place_hold)?,
            push_approach: unit(label, "shaping.push_approach", sh.push_approach)?,
            push_approach_to: match sh.push_approach_to.as_deref() {
                None | Some("puck") => PushApproach::Puck,
                Some("behind") => PushApproach::Behind,
                Some(other) => {
                    return Err(bad(
                        label,
                        "shaping.push_approach_to",
                        format!("must be \"puck\" or \"behind\", got \"{other}\""),
                    ))
                }
            },
            push_closed: unit(label, "shaping.push_closed", sh.push_closed)?,
        };
        params.check_spawn(label)?;
        Ok(params)
    }

    /// Rejects spawn boxes too small for `min_separation`: probes a fixed set of seeds and
    /// requires each to find a separated layout well within the sampler's budget.
    fn check_spawn(&self, label: &str) -> Result<(), NativeError> {
        for probe in 0u8..32 {
            let mut seed = [0u8; 32];
            seed[0] = probe;
            seed[31] = 0xA5;
            if self.sample_layout_within(seed, MAX_SPAWN_TRIES / 10).is_none() {
                return Err(bad(
                    label,
                    "spawn.min_separation",
                    format!(
                        "{} is too large for the spawn boxes: no layout with every pair of objects that far apart \
                         was found in {} draws",
                        self.min_separation,
                        MAX_SPAWN_TRIES / 10
                    ),
                ));
            }
        }
        Ok(())
    }

    /// The five initial positions of a variant, from its 32-byte seed: uniform in each spawn
    /// box, redrawn until every pair is `min_separation` apart (after [`MAX_SPAWN_TRIES`]
    /// draws the last one is kept; `check_spawn` makes that practically unreachable).
    pub(crate) fn sample_layout(&self, seed: [u8; 32]) -> [[f32; 2]; 5] {
        match self.sample_layout_within(seed, MAX_SPAWN_TRIES) {
            Some(layout) => layout,
            None => self.draw(&mut ChaCha8Rng::from_seed(seed)),
        }
    }

    fn sample_layout_within(&self, seed: [u8; 32], tries: usize) -> Option<[[f32; 2]; 5]> {
        let mut rng = ChaCha8Rng::from_seed(seed);
        (0..tries).map(|_| self.draw(&mut rng)).find(|layout| separated(layout, self.min_separation))
    }

    fn draw(&self, rng: &mut ChaCha8Rng) -> [[f32; 2]; 5] {
        let mut layout = [[0.0f32; 2]; 5];
        for (point, b) in layout.iter_mut().zip(&self.spawn) {
            let u: f32 = rng.random();
            let v: f32 = rng.random();
            *point = [b.x[0] + (b.x[1] - b.x[0]) * u, b.y[0] + (b.y[1] - b.y[0]) * v];
        }
        layout
    }
}

fn separated(layout: &[[f32; 2]; 5], min_separation: f32) -> bool {
    let min2 = min_separation * min_separation;
    (0..5).all(|i| {
        (i + 1..5).all(|j| {
            let dx = layout[i][0] - layout[j][0];
            let dy = layout[i][1] - layout[j][1];
            dx * dx + dy * dy >= min2
        })
    })
}
