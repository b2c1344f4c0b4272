//! Tests of the native benchmark: calibration (scripted and random policies), reward bounds
//! and stage structure, determinism, the hidden goal, physics, and data-file errors.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::env::dist;
use super::*;

const H: usize = 100;
const SEED: u64 = 0;

fn world() -> World {
    World::default_world().expect("the default world parses")
}

fn split() -> Split {
    Split::default_split().expect("the default split parses")
}

/// Every task of the default split with its part ("train" or "test").
fn all_tasks() -> Vec<(Task, &'static str)> {
    tasks_of(WorldVersion::DEFAULT)
}

/// Every task of a version's default split with its part ("train" or "test").
fn tasks_of(version: WorldVersion) -> Vec<(Task, &'static str)> {
    let split = Split::default_for(version).expect("the default split parses");
    let mut tasks: Vec<(Task, &'static str)> = split.train.into_iter().map(|t| (t, "train")).collect();
    tasks.extend(split.test.into_iter().map(|t| (t, "test")));
    tasks
}

/// One scripted rollout of H steps from reset, checking on the way that rewards lie in
/// [0, 10], that the stage never decreases and that the reward never drops below the floor
/// of the completed stages. Returns the first step (1-based) that succeeds.
fn scripted_rollout(env: &mut NativeEnv) -> Option<usize> {
    let mut obs = [0.0f32; MAX_OBS_DIM];
    env.reset(&mut obs);
    let n = env.task().subtasks().len() as f32;
    let mut first = None;
    let mut last_stage = 0;
    for t in 1..=H {
        let action = scripted_action(env);
        let (reward, success) = env.step(&action, &mut obs);
        assert!((0.0..=10.0).contains(&reward), "{}: reward {reward} out of [0, 10]", env.task());
        assert!(env.stage() >= last_stage, "{}: stage went back", env.task());
        last_stage = env.stage();
        let floor = 10.0 * env.stage().min(env.task().subtasks().len() - 1) as f32 / n;
        assert!(reward >= floor - 1e-4, "{}: reward {reward} below the floor {floor}", env.task());
        if success {
            assert!(env.stage() == env.task().subtasks().len(), "{}: success before the last stage", env.task());
            assert!((reward - 10.0).abs() < 1e-4, "{}: success with reward {reward}", env.task());
            first.get_or_insert(t);
        }
    }
    first
}

fn random_action(rng: &mut ChaCha8Rng) -> [f32; 3] {
    [rng.random_range(-1.0..=1.0), rng.random_range(-1.0..=1.0), rng.random_range(-1.0..=1.0)]
}

/// Success rate of uniform random actions over `rollouts` rollouts of each variant.
fn random_success_rate(world: &World, task: &Task, rollouts: usize, rng: &mut ChaCha8Rng) -> f64 {
    let mut obs = [0.0f32; MAX_OBS_DIM];
    let mut successes = 0;
    for v in 0..NUM_VARIANTS {
        let mut env = NativeEnv::new(world, task, v, SEED);
        for _ in 0..rollouts {
            env.reset(&mut obs);
            let mut any = false;
            for _ in 0..H {
                any |= env.step(&random_action(rng), &mut obs).1;
            }
            successes += any as usize;
        }
    }
    successes as f64 / (rollouts * NUM_VARIANTS as usize) as f64
}

#[test]
fn scripted_policy_solves_every_task() {
    for version in WorldVersion::ALL {
        let world = World::builtin(version).unwrap();
        println!("world {version} ({}):", world.sha256());
        println!("| task | split | scripted success | mean first-success step |");
        for (task, part) in tasks_of(version) {
            let mut steps = Vec::new();
            for v in 0..NUM_VARIANTS {
                let mut env = NativeEnv::new(&world, &task, v, SEED);
                match scripted_rollout(&mut env) {
                    Some(t) => steps.push(t),
                    None => panic!("{version}: scripted policy fails {task} variant {v} within {H} steps"),
                }
            }
            let mean = steps.iter().sum::<usize>() as f64 / steps.len() as f64;
            let max = steps.iter().max().unwrap();
            println!("| {task} | {part} | {:.0}% | {mean:.1} (max {max}) |", 100.0 * steps.len() as f64 / 50.0);
            assert!(*max <= 75, "{version} {task}: the scripted policy needs {max} of {H} steps, too tight a horizon");
        }
    }
}

#[test]
fn scripted_policy_solves_every_task_for_other_seeds_too() {
    let world = world();
    for seed in 1..=20 {
        for (task, _) in all_tasks() {
            for v in 0..NUM_VARIANTS {
                let mut env = NativeEnv::new(&world, &task, v, seed);
                let first = scripted_rollout(&mut env);
                assert!(first.is_some_and(|t| t <= 75), "seed {seed}: {task} variant {v}: first success {first:?}");
            }
        }
    }
}

#[test]
fn random_policy_rarely_succeeds() {
    let world = world();
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let mut total = 0.0;
    let tasks = all_tasks();
    for (task, part) in &tasks {
        let rate = random_success_rate(&world, task, 4, &mut rng);
        println!("| {task} | {part} | random success {:.1}% |", 100.0 * rate);
        let bound = if task.subtasks().len() == 1 { 0.25 } else { 0.05 };
        assert!(rate <= bound, "{task}: random actions succeed in {:.1}% of rollouts", 100.0 * rate);
        total += rate;
    }
    let mean = total / tasks.len() as f64;
    println!("mean random success {:.2}%", 100.0 * mean);
    assert!(mean <= 0.05);
}

#[test]
fn rewards_stay_in_range_for_any_actions() {
    let world = world();
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let mut obs = [0.0f32; MAX_OBS_DIM];
    let odd = [f32::NAN, f32::INFINITY, f32::NEG_INFINITY, 5.0, -7.0, 0.0, 1e30];
    for (task, _) in all_tasks() {
        for v in 0..NUM_VARIANTS {
            let mut env = NativeEnv::new(&world, &task, v, SEED);
            env.reset(&mut obs);
            for t in 0..H {
                let mut action = random_action(&mut rng);
                if t % 7 == 6 {
                    action[t % 3] = odd[rng.random_range(0..odd.len())];
                }
                if t % 3 == 2 {
                    // Pick-ups and pushes happen more often with a policy biased to the puck.
                    action = scripted_action(&env);
                }
                let (reward, _) = env.step(&action, &mut obs);
                assert!((0.0..=10.0).contains(&reward), "{task} v{v}: reward {reward}");
                let positions = [0, 1, 3, 4, 5, 6, 8, 9];
                assert!(positions.iter().all(|&i| obs[i].abs() <= 0.6), "{task}: obs {obs:?}");
                assert!(obs[2] == 0.0 || obs[2] == 1.0, "{task}: gripper flag {}", obs[2]);
                assert!(obs[7] == 0.0 || obs[7] == 1.0, "{task}: button flag {}", obs[7]);
            }
        }
    }
}

#[test]
fn same_seed_task_variant_and_actions_give_identical_episodes() {
    let world = world();
    let task = Task::parse("press-grasp-place-home").unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let actions: Vec<[f32; 3]> = (0..H).map(|_| random_action(&mut rng)).collect();
    let run = |env: &mut NativeEnv| -> Vec<u32> {
        let mut obs = [0.0f32; MAX_OBS_DIM];
        env.reset(&mut obs);
        let mut trace: Vec<u32> = obs.iter().map(|x| x.to_bits()).collect();
        for a in &actions {
            let (r, s) = env.step(a, &mut obs);
            trace.extend(obs.iter().map(|x| x.to_bits()));
            trace.push(r.to_bits());
            trace.push(s as u32);
        }
        trace
    };
    for v in [0, 17, 49] {
        let mut a = NativeEnv::new(&world, &task, v, 42);
        let mut b = NativeEnv::new(&world, &task, v, 42);
        let first = run(&mut a);
        assert_eq!(first, run(&mut b), "two envs of one variant differ");
        assert_eq!(first, run(&mut a), "a second rollout after reset differs from the first");
        let mut c = a.clone();
        assert_eq!(first, run(&mut c), "a clone differs");
    }
}

#[test]
fn variants_seeds_and_tasks_change_the_layout() {
    let world = world();
    let task = Task::parse("reach").unwrap();
    let initial = |task: &Task, v: u32, seed: u64| {
        let mut env = NativeEnv::new(&world, task, v, seed);
        let mut obs = [0.0f32; MAX_OBS_DIM];
        env.reset(&mut obs);
        (obs, env.goal())
    };
    let layouts: Vec<_> = (0..NUM_VARIANTS).map(|v| initial(&task, v, SEED)).collect();
    for i in 0..layouts.len() {
        for j in i + 1..layouts.len() {
            assert_ne!(layouts[i].0, layouts[j].0, "variants {i} and {j} start alike");
            assert_ne!(layouts[i].1, layouts[j].1, "variants {i} and {j} share a goal");
        }
    }
    assert_ne!(initial(&task, 0, SEED), initial(&task, 0, SEED + 1), "the seed does not matter");
    // "press" has the length of "reach", so only the name's bytes tell them apart.
    let other = Task::parse("press").unwrap();
    assert_ne!(initial(&task, 0, SEED), initial(&other, 0, SEED), "the task name does not matter");
    // Every variant respects the spawn boxes and separations of the world file.
    let p = world.params;
    for (obs, goal) in &layouts {
        let points = [[obs[0], obs[1]], [obs[3], obs[4]], [obs[5], obs[6]], [obs[8], obs[9]], *goal];
        for (k, pt) in points.iter().enumerate() {
            let b = p.spawn[k];
            assert!(pt[0] >= b.x[0] && pt[0] <= b.x[1] && pt[1] >= b.y[0] && pt[1] <= b.y[1]);
            for q in &points[k + 1..] {
                assert!(env::dist(*pt, *q) >= p.min_separation);
            }
        }
    }
}

#[test]
#[should_panic(expected = "out of range")]
fn variant_out_of_range_panics() {
    NativeEnv::new(&world(), &Task::parse("reach").unwrap(), NUM_VARIANTS, SEED);
}

#[test]
fn goal_is_not_in_the_observation() {
    let world = world();
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    for name in ["reach", "push", "grasp-place", "press-reach"] {
        let task = Task::parse(name).unwrap();
        let mut a = NativeEnv::new(&world, &task, 3, SEED);
        let mut b = a.clone();
        let g = a.goal();
        b.set_goal([-g[0], g[1] + 0.1]);
        let (mut oa, mut ob) = ([0.0f32; MAX_OBS_DIM], [0.0f32; MAX_OBS_DIM]);
        a.reset(&mut oa);
        b.reset(&mut ob);
        assert_eq!(oa, ob);
        let mut rewards_differ = false;
        // The physical part (everything but the progress lamps) never depends on the goal;
        // the lamps show the stage, which differs only once one run has completed a subtask
        // the other has not (as its reward says too).
        let physical = V1_OBS_DIM + 1;
        for _ in 0..H {
            // Drive with a's scripted policy so the gripper and puck move about.
            let action = if rng.random_bool(0.5) { scripted_action(&a) } else { random_action(&mut rng) };
            let (ra, _) = a.step(&action, &mut oa);
            let (rb, _) = b.step(&action, &mut ob);
            assert_eq!(oa[..physical], ob[..physical], "{name}: the observation depends on the goal");
            assert_eq!(oa[physical..] == ob[physical..], a.stage() == b.stage(), "{name}: lamps and stages disagree");
            rewards_differ |= ra != rb;
        }
        assert!(rewards_differ, "{name}: the reward does not depend on the goal");
    }
}

#[test]
fn success_needs_the_last_subtask_to_hold() {
    let world = world();
    let task = Task::parse("press-reach").unwrap();
    let mut env = NativeEnv::new(&world, &task, 8, SEED);
    let mut obs = [0.0f32; MAX_OBS_DIM];
    env.reset(&mut obs);
    let mut succeeded = false;
    for _ in 0..H {
        let action = scripted_action(&env);
        if env.step(&action, &mut obs).1 {
            succeeded = true;
            break;
        }
    }
    assert!(succeeded);
    // Settle on the goal, then leave it: both stages stay completed, but from 0.1 away the
    // step no longer succeeds and the reward falls towards the floor of 5.
    for _ in 0..3 {
        let action = scripted_action(&env);
        assert!(env.step(&action, &mut obs).1);
    }
    assert_eq!([obs[0], obs[1]], env.goal());
    let away = if env.goal()[0] > 0.0 { -1.0 } else { 1.0 };
    env.step(&[away, 0.0, 1.0], &mut obs);
    let (reward, success) = env.step(&[away, 0.0, 1.0], &mut obs);
    let (reward2, success2) = env.step(&[away, 0.0, 1.0], &mut obs);
    assert_eq!(env.stage(), 2);
    assert!(!success && !success2);
    assert!(reward < 10.0 && reward2 < reward && reward2 >= 5.0, "rewards {reward} {reward2}");
}

#[test]
fn a_step_can_complete_several_stages() {
    let world = world();
    let mut env = NativeEnv::new(&world, &Task::parse("reach-press").unwrap(), 0, SEED);
    let mut obs = [0.0f32; MAX_OBS_DIM];
    env.reset(&mut obs);
    // Press first (out of order): stage 0 (reach) is still pending.
    let button = env.state().button;
    env.state_mut().gripper = button;
    let (_, success) = env.step(&[0.0, 0.0, 1.0], &mut obs);
    assert!(!success && env.stage() == 0 && obs[7] == 1.0);
    // Reaching the goal now completes reach and the latched press in the same step.
    let goal = env.goal();
    env.state_mut().gripper = goal;
    let (reward, success) = env.step(&[0.0, 0.0, 1.0], &mut obs);
    assert!(success && env.stage() == 2 && reward == 10.0);
}

#[test]
fn grasp_needs_an_open_gripper_closing_near_the_puck() {
    // v1's grasp rule (v2's is checked in a_closed_gripper_picks_up_the_puck_in_v2_only).
    let world = World::builtin(WorldVersion::V1).unwrap();
    let p = world.params;
    let mut env = NativeEnv::new(&world, &Task::parse("grasp").unwrap(), 1, SEED);
    let mut obs = [0.0f32; MAX_OBS_DIM];
    env.reset(&mut obs);
    let puck = env.state().puck;
    // Closed and then moved within range: no grasp (already closed).
    env.step(&[0.0, 0.0, 1.0], &mut obs);
    env.state_mut().gripper = [puck[0] + 0.5 * p.r_grasp, puck[1]];
    let (_, success) = env.step(&[0.0, 0.0, 1.0], &mut obs);
    assert!(!success && !env.state().held);
    // Open, then close within range: grasped.
    env.step(&[0.0, 0.0, -1.0], &mut obs);
    assert!(!env.state().held);
    let (reward, success) = env.step(&[0.0, 0.0, 1.0], &mut obs);
    assert!(success && env.state().held && reward == 10.0);
    // A held puck follows the gripper, and stays where it is released.
    env.step(&[1.0, -1.0, 1.0], &mut obs);
    assert_eq!([obs[3], obs[4]], [obs[0], obs[1]]);
    let (_, success) = env.step(&[0.0, 0.0, -1.0], &mut obs);
    assert!(!success && !env.state().held);
    let released = [obs[3], obs[4]];
    env.step(&[1.0, 0.0, -1.0], &mut obs);
    assert_eq!([obs[3], obs[4]], released, "moving away from a released puck moved it");
    // Closing out of range grasps nothing.
    env.state_mut().gripper = [released[0] + 1.5 * p.r_grasp, released[1]];
    env.step(&[0.0, 0.0, -1.0], &mut obs);
    env.step(&[0.0, 0.0, 1.0], &mut obs);
    assert!(!env.state().held);
}

#[test]
fn open_gripper_pushes_and_closed_gripper_passes_over() {
    // v1's radial push rule (v2's is checked in a_push_follows_the_line_of_centres_...).
    let world = World::builtin(WorldVersion::V1).unwrap();
    let p = world.params;
    let mut env = NativeEnv::new(&world, &Task::parse("push").unwrap(), 2, SEED);
    let mut obs = [0.0f32; MAX_OBS_DIM];
    env.reset(&mut obs);
    env.state_mut().puck = [0.0, 0.0];
    env.state_mut().gripper = [-0.2, 0.0];
    // Open, moving +x: once in contact the puck moves ahead at the contact radius.
    for _ in 0..6 {
        env.step(&[1.0, 0.0, -1.0], &mut obs);
    }
    let (g, puck) = (env.state().gripper, env.state().puck);
    assert!((g[0] - 0.1).abs() < 1e-5);
    assert!((puck[0] - (g[0] + p.r_contact)).abs() < 1e-5 && puck[1] == 0.0, "puck {puck:?} gripper {g:?}");
    // Closed (and the grip acts before the move, so no grasp from far): passes through.
    env.state_mut().gripper = [puck[0] - p.r_grasp - 0.05, 0.0];
    for _ in 0..6 {
        env.step(&[1.0, 0.0, 1.0], &mut obs);
    }
    assert_eq!(env.state().puck, puck);
    assert!(!env.state().held && env.state().gripper[0] > puck[0]);
    // Pushing into a wall clamps the puck to the arena.
    env.state_mut().puck = [0.55, 0.0];
    env.state_mut().gripper = [0.4, 0.0];
    for _ in 0..10 {
        env.step(&[1.0, 0.0, -1.0], &mut obs);
    }
    assert!(env.state().puck[0] <= p.half_extent && env.state().gripper[0] <= p.half_extent);
}

#[test]
fn a_push_follows_the_line_of_centres_in_v1_and_the_gripper_in_v2() {
    let task = Task::parse("push").unwrap();
    for version in WorldVersion::ALL {
        let world = World::builtin(version).unwrap();
        let mut env = NativeEnv::new(&world, &task, 0, SEED);
        let mut obs = [0.0f32; MAX_OBS_DIM];
        env.reset(&mut obs);
        let p = *env.params();
        // An open gripper below and to the left of the puck moves straight up into it.
        env.state_mut().puck = [0.0, 0.0];
        env.state_mut().gripper = [-0.04, -p.r_contact - 0.01];
        env.step(&[0.0, 1.0, -1.0], &mut obs);
        let (g, puck) = (env.state().gripper, env.state().puck);
        match version {
            // Radial: out along the line from the gripper through the puck, to the right.
            WorldVersion::V1 => {
                assert!((dist(g, puck) - p.r_contact).abs() < 1e-5 && puck[0] > 0.0, "{puck:?}");
            }
            // Along the move: straight up by the gripper's displacement.
            WorldVersion::V2 => assert_eq!(puck, [0.0, p.max_step]),
        }
        // Moving away never drags the puck.
        env.step(&[0.0, -1.0, -1.0], &mut obs);
        assert_eq!(env.state().puck, puck, "{version}");
    }
}

#[test]
fn a_full_shaped_reward_means_the_subtask_is_done() {
    // On random states of both worlds: no subtask pays its full shaped reward (1) unless it is
    // done, so that completing it is always worth more than hovering short of it.
    let mut rng = ChaCha8Rng::seed_from_u64(23);
    for version in WorldVersion::ALL {
        let world = World::builtin(version).unwrap();
        for subtask in Subtask::ALL {
            let task = Task::parse(subtask.name()).unwrap();
            let mut env = NativeEnv::new(&world, &task, 0, SEED);
            let mut obs = [0.0f32; MAX_OBS_DIM];
            let mut full = 0;
            for _ in 0..20_000 {
                env.reset(&mut obs);
                let near = |rng: &mut ChaCha8Rng, to: [f32; 2]| {
                    [to[0] + rng.random_range(-0.2..0.2), to[1] + rng.random_range(-0.2..0.2)]
                };
                let goal = env.goal();
                let s = env.state_mut();
                s.puck = near(&mut rng, goal);
                let targets = [s.puck, s.button, s.home, goal];
                let target = targets[rng.random_range(0..targets.len())];
                s.gripper = near(&mut rng, target);
                s.closed = rng.random_bool(0.5);
                s.held = s.closed && rng.random_bool(0.5);
                if s.held {
                    s.puck = s.gripper;
                }
                // Keep the grip as it is and do not move.
                let grip = if env.state().closed { 1.0 } else { -1.0 };
                let (reward, success) = env.step(&[0.0, 0.0, grip], &mut obs);
                if reward == 10.0 {
                    full += 1;
                    assert!(success, "{version} {subtask}: reward 10 without success in {:?}", env.state());
                }
            }
            assert!(full > 0, "{version} {subtask}: no sampled state completed it");
        }
    }
}

#[test]
fn a_grip_within_the_dead_band_keeps_the_gripper_in_v2() {
    let task = Task::parse("reach").unwrap();
    for version in WorldVersion::ALL {
        let world = World::builtin(version).unwrap();
        let mut env = NativeEnv::new(&world, &task, 0, SEED);
        let mut obs = [0.0f32; MAX_OBS_DIM];
        env.reset(&mut obs);
        let closed_after = |env: &mut NativeEnv, grip: f32, obs: &mut [f32]| {
            env.step(&[0.0, 0.0, grip], obs);
            env.state().closed
        };
        // From open: +0.3 closes in v1 only, +0.6 closes in both.
        assert_eq!(closed_after(&mut env, 0.3, &mut obs), version == WorldVersion::V1);
        assert!(closed_after(&mut env, 0.6, &mut obs));
        // From closed: -0.3 opens in v1 only (v2 keeps it closed), -0.6 opens in both.
        assert_eq!(closed_after(&mut env, -0.3, &mut obs), version == WorldVersion::V2);
        assert!(!closed_after(&mut env, -0.6, &mut obs));
        // NaN reads as 0: open in v1, kept (open here) in v2.
        assert!(!closed_after(&mut env, f32::NAN, &mut obs));
    }
}

#[test]
fn a_closed_gripper_picks_up_the_puck_in_v2_only() {
    let task = Task::parse("grasp").unwrap();
    for version in WorldVersion::ALL {
        let world = World::builtin(version).unwrap();
        let mut env = NativeEnv::new(&world, &task, 0, SEED);
        let mut obs = [0.0f32; MAX_OBS_DIM];
        env.reset(&mut obs);
        let r_grasp = env.params().r_grasp;
        // A closed gripper just outside the grasp radius moves onto the puck, then stays
        // closed there.
        env.state_mut().puck = [0.0, 0.0];
        env.state_mut().gripper = [-r_grasp - 0.01, 0.0];
        env.step(&[1.0, 0.0, 1.0], &mut obs);
        env.step(&[0.0, 0.0, 1.0], &mut obs);
        assert_eq!(env.state().held, version == WorldVersion::V2, "{version}");
        if version == WorldVersion::V2 {
            assert_eq!(obs[V1_OBS_DIM], 1.0, "the held flag");
            // Held, the puck follows the gripper; opening lets go where it is.
            env.step(&[0.0, 1.0, 1.0], &mut obs);
            assert_eq!(env.state().puck, env.state().gripper);
            env.step(&[0.0, 0.0, -1.0], &mut obs);
            assert!(!env.state().held && obs[V1_OBS_DIM] == 0.0);
        }
    }
}

/// A `push` environment of `version` with its goal at (0.4, 0), reset.
fn push_env(version: WorldVersion) -> (NativeEnv, [f32; MAX_OBS_DIM]) {
    let world = World::builtin(version).unwrap();
    let mut env = NativeEnv::new(&world, &Task::parse("push").unwrap(), 0, SEED);
    env.set_goal([0.4, 0.0]);
    let mut obs = [0.0f32; MAX_OBS_DIM];
    env.reset(&mut obs);
    (env, obs)
}

#[test]
fn the_push_reward_leads_behind_the_puck_in_v2() {
    for version in WorldVersion::ALL {
        let (mut env, mut obs) = push_env(version);
        // The gripper 0.2 from the puck, behind it (away from the goal) or in front of it,
        // and open; a null action keeps every position.
        let reward_with_gripper_at = |env: &mut NativeEnv, x: f32, obs: &mut [f32]| {
            env.state_mut().puck = [0.0, 0.0];
            env.state_mut().gripper = [x, 0.0];
            env.step(&[0.0, 0.0, -1.0], obs).0
        };
        let behind = reward_with_gripper_at(&mut env, -0.2, &mut obs);
        let in_front = reward_with_gripper_at(&mut env, 0.2, &mut obs);
        match version {
            WorldVersion::V1 => assert_eq!(behind, in_front),
            WorldVersion::V2 => assert!(behind > in_front + 0.1, "behind {behind}, in front {in_front}"),
        }
        // A closed gripper is paid half in v1 (where holding the puck on the goal is not a
        // push) and the same in v2 (where it is: a_carried_puck_on_the_goal_is_a_push_in_v2_only).
        env.state_mut().gripper = [-0.2, 0.0];
        let closed = env.step(&[0.0, 0.0, 1.0], &mut obs).0;
        let factor = if version == WorldVersion::V1 { 0.5 } else { 1.0 };
        assert!((closed - factor * behind).abs() < 1e-5, "{version}: closed {closed}, open {behind}");
    }
}

#[test]
fn a_carried_puck_on_the_goal_is_a_push_in_v2_only() {
    for version in WorldVersion::ALL {
        let (mut env, mut obs) = push_env(version);
        // The gripper closed on the puck, one step (0.05) away from the goal's centre, moves
        // onto it (within both versions' goal radius).
        let state = env.state_mut();
        (state.gripper, state.puck, state.closed, state.held) = ([0.35, 0.0], [0.35, 0.0], true, true);
        let (reward, success) = env.step(&[1.0, 0.0, 1.0], &mut obs);
        assert!(env.state().held, "{version}: the puck is still held");
        assert_eq!(success, version == WorldVersion::V2, "{version}: reward {reward}");
        // Letting go on the goal is a push in both.
        let (_, success) = env.step(&[0.0, 0.0, -1.0], &mut obs);
        assert!(success, "{version}: released on the goal");
    }
}

#[test]
fn button_press_latches_for_the_rollout() {
    let world = world();
    let task = Task::parse("press").unwrap();
    let mut env = NativeEnv::new(&world, &task, 4, SEED);
    let mut obs = [0.0f32; MAX_OBS_DIM];
    env.reset(&mut obs);
    assert_eq!(obs[7], 0.0);
    let button = env.state().button;
    env.state_mut().gripper = [button[0] + 0.04, button[1]];
    env.step(&[0.0, 0.0, 1.0], &mut obs);
    assert_eq!(obs[7], 1.0);
    env.step(&[-1.0, -1.0, 1.0], &mut obs);
    let (reward, success) = env.step(&[-1.0, -1.0, 1.0], &mut obs);
    assert!(obs[7] == 1.0 && success && reward == 10.0);
    env.reset(&mut obs);
    assert_eq!(obs[7], 0.0, "reset keeps the press");
}

#[test]
fn tasks_are_distinguishable_from_rewards() {
    let world = world();
    let tasks = all_tasks();
    for v in 0..5 {
        for (a, _) in &tasks {
            let base = NativeEnv::new(&world, a, v, SEED);
            for (b, _) in &tasks {
                if a == b {
                    continue;
                }
                // Same layout, same actions (a's scripted policy), different reward functions.
                let mut ea = base.clone();
                let mut eb = base.with_task(b);
                let (mut oa, mut ob) = ([0.0f32; MAX_OBS_DIM], [0.0f32; MAX_OBS_DIM]);
                ea.reset(&mut oa);
                eb.reset(&mut ob);
                let mut first_differ = None;
                for t in 0..H {
                    let action = scripted_action(&ea);
                    let (ra, _) = ea.step(&action, &mut oa);
                    let (rb, _) = eb.step(&action, &mut ob);
                    if (ra - rb).abs() > 1e-3 {
                        first_differ = Some(t);
                        break;
                    }
                }
                assert!(first_differ.is_some(), "{a} and {b} (variant {v}): identical rewards for {H} steps");
            }
        }
    }
}

#[test]
fn default_split_tests_unseen_compositions_of_trained_subtasks() {
    let split = split();
    assert_eq!(split.name, "default");
    assert!((8..=10).contains(&split.train.len()) && (4..=5).contains(&split.test.len()), "about ML10's shape");
    for t in &split.test {
        assert!(!split.train.contains(t), "{t} is in both");
        // Each subtask of a test task is trained at the same position (the number of subtasks
        // done before it, which the progress lamps show), so a test task is a new combination
        // of (subtask, position) pairs that training covers (docs/native-benchmark.md).
        for (position, s) in t.subtasks().iter().enumerate() {
            assert!(
                split.train.iter().any(|tr| tr.subtasks().get(position) == Some(s)),
                "{t}: {s} is never trained at position {position}"
            );
        }
    }
    for s in Subtask::ALL {
        assert!(split.train.iter().any(|t| t.subtasks().contains(&s)), "{s} never trained");
    }
    let names = |tasks: &[Task]| tasks.iter().map(|t| t.name.clone()).collect::<Vec<_>>();
    assert_eq!(
        names(&split.train),
        [
            "push",
            "grasp-place",
            "press-reach",
            "reach-press",
            "reach-push",
            "press-home",
            "home-push",
            "grasp-home",
            "grasp-press",
        ]
    );
    assert_eq!(names(&split.test), ["press-push", "reach-home", "push-home", "push-press"]);
    // Version 1's split is unchanged, so its archived results stay reproducible.
    let v1 = Split::default_for(WorldVersion::V1).unwrap();
    assert_eq!(v1.sha256(), "b26c29b2999070a97d5b51fe663f92713ac4c78bd60d84b1cdd8962e1ff948c4");
    assert_eq!(
        World::builtin(WorldVersion::V1).unwrap().sha256(),
        "e8cb3fecc03cbea13a9eb6a527ce6dd8c731baecf6654aea0dba8ab69a1c9f1c"
    );
}

/// Quantised to 1e-5, so that positions reached along different paths of the same lattice
/// moves (which differ in their last bits) group together.
fn key_of(values: &[f32]) -> impl Iterator<Item = i64> + '_ {
    values.iter().map(|v| (*v as f64 * 1e5).round() as i64)
}

/// Whether some distance a done predicate or a contact compares with its radius is within
/// 1e-4 of it (ten times the quantisation of [`key_of`]).
fn near_a_boundary(env: &NativeEnv) -> bool {
    let (p, s) = (env.params(), env.state());
    [
        (dist(s.gripper, s.goal), p.r_goal),
        (dist(s.puck, s.goal), p.r_goal),
        (dist(s.gripper, s.puck), p.r_grasp),
        (dist(s.gripper, s.puck), p.r_contact),
        (dist(s.gripper, s.button), p.r_button),
        (dist(s.gripper, s.home), p.r_home),
    ]
    .iter()
    .any(|(d, r)| (d - r).abs() < 1e-4)
}

/// Checks the Markov property of every task of `version`'s default split on random histories:
/// per variant, rollouts that follow the scripted policy (told the task) for a number of steps
/// and then take random lattice actions ({-1, 0, 1}^2 moves, grip open or closed), so that
/// different histories meet in the same observations. Transitions are grouped by (task,
/// goal, observation before, action, observation after); returns the number of groups met
/// more than once and the descriptions of groups with more than one reward (beyond 1e-2: the
/// quantisation moves a shaped reward by far less, a stage by at least 10 / 4) or success.
fn markov_check(version: WorldVersion) -> (usize, Vec<String>) {
    use std::collections::HashMap;
    let world = World::builtin(version).unwrap();
    let d = world.obs_dim();
    let mut rng = ChaCha8Rng::seed_from_u64(17);
    let mut repeated = 0;
    let mut violations = Vec::new();
    for (task, _) in tasks_of(version) {
        let mut seen: HashMap<Vec<i64>, (f32, bool, u32)> = HashMap::new();
        for v in 0..3 {
            let mut env = NativeEnv::new(&world, &task, v, SEED);
            let (mut before, mut after) = ([0.0f32; MAX_OBS_DIM], [0.0f32; MAX_OBS_DIM]);
            for prefix in [0, 8, 16, 24, 32, 40] {
                for _ in 0..30 {
                    env.reset(&mut before);
                    for t in 0..H {
                        let action = if t < prefix {
                            scripted_action(&env)
                        } else {
                            let step = |rng: &mut ChaCha8Rng| rng.random_range(-1..=1) as f32;
                            [step(&mut rng), step(&mut rng), if rng.random_bool(0.5) { 1.0 } else { -1.0 }]
                        };
                        let near_before = near_a_boundary(&env);
                        let (reward, success) = env.step(&action, &mut after);
                        if near_before || near_a_boundary(&env) {
                            // Within the quantisation of a radius, two members of one group
                            // can lie on both sides of it: not a hidden variable.
                            before = after;
                            continue;
                        }
                        let key: Vec<i64> = key_of(&env.goal())
                            .chain(key_of(&before[..d]))
                            .chain(key_of(&action))
                            .chain(key_of(&after[..d]))
                            .collect();
                        let entry = seen.entry(key).or_insert((reward, success, 0));
                        entry.2 += 1;
                        if entry.2 == 2 {
                            repeated += 1;
                        }
                        if (entry.0 - reward).abs() > 1e-2 || entry.1 != success {
                            if violations.len() < 5 || !violations.iter().any(|m: &String| m.starts_with(&task.name)) {
                                violations.push(format!(
                                    "{task} variant {v}: the same transition gave reward {} (success {}) and {reward} \
                                     (success {success})",
                                    entry.0, entry.1
                                ));
                            }
                            entry.0 = reward;
                            entry.1 = success;
                        }
                        before = after;
                    }
                }
            }
        }
    }
    (repeated, violations)
}

#[test]
fn every_task_is_markov_given_the_task_in_v2_and_not_in_v1() {
    let (repeated, violations) = markov_check(WorldVersion::V2);
    println!("v2: {repeated} transitions met more than once, {} violations", violations.len());
    assert!(repeated > 10_000, "too few repeated transitions ({repeated}) for the check to mean anything");
    assert!(violations.is_empty(), "v2 is not Markov given the task:\n{}", violations.join("\n"));
    // Version 1 hides the stage (and whether the puck is held): the same check must catch it.
    let (repeated, violations) = markov_check(WorldVersion::V1);
    println!("v1: {repeated} repeated, violations:\n{}", violations.join("\n"));
    assert!(repeated > 10_000);
    assert!(
        violations.iter().any(|m| m.starts_with("reach-press ")),
        "v1's hidden stage went unnoticed: {violations:?}"
    );
}

#[test]
fn new_compositions_run_from_data_alone() {
    let text = r#"
        train = ["home-press", "push-reach", "grasp-place"]
        test = ["reach-grasp-place", "press-home-push"]
    "#;
    let split = Split::from_toml("custom", text).unwrap();
    let world = world();
    for task in split.train.iter().chain(&split.test) {
        for v in 0..NUM_VARIANTS {
            let mut env = NativeEnv::new(&world, task, v, 9);
            assert!(scripted_rollout(&mut env).is_some(), "{task} variant {v} unsolved");
        }
    }
    assert_eq!(split.test[1].subtasks(), [Subtask::Press, Subtask::Home, Subtask::Push]);
}

#[test]
fn task_names_parse_strictly() {
    let t = Task::parse("press-grasp-place").unwrap();
    assert_eq!(t.name, "press-grasp-place");
    assert_eq!(t.subtasks(), [Subtask::Press, Subtask::Grasp, Subtask::Place]);
    for (i, s) in Subtask::ALL.into_iter().enumerate() {
        assert_eq!(Task::parse(s.name()).unwrap().subtasks(), [s]);
        assert_eq!(s.index(), i, "{s} is declared out of ALL's order");
    }
    let err = Task::parse("press-jump-place").unwrap_err().to_string();
    assert!(err.contains("`press-jump-place`") && err.contains("unknown subtask `jump`"), "{err}");
    let err = Task::parse("Reach").unwrap_err().to_string();
    assert!(err.contains("unknown subtask `Reach`"), "{err}");
    for bad in ["", "reach--press", "-reach", "reach-"] {
        let err = Task::parse(bad).unwrap_err().to_string();
        assert!(err.contains(&format!("task `{bad}`")) && err.contains("empty"), "{bad}: {err}");
    }
    let long = ["reach"; MAX_SUBTASKS + 1].join("-");
    assert!(Task::parse(&long).unwrap_err().to_string().contains("at most"));
}

#[test]
fn malformed_split_files_are_rejected_with_the_reason() {
    let cases: [(&str, &[&str]); 8] = [
        ("train = [\"reach\"]\ntest = [\"reach-jump\"]", &["split `s`", "key `test`", "unknown subtask `jump`"]),
        ("train = [\"reach\"]", &["split `s`", "missing field `test`"]),
        ("train = [\"reach\", \"press\"]\ntest = [\"press\"]", &["key `test`", "`press` is also a train task"]),
        ("train = [\"reach\"]\ntest = [\"reach-home\"]", &["key `test`", "`reach-home` uses subtask `home`"]),
        ("train = [\"reach\", \"reach\"]\ntest = [\"reach-reach\"]", &["key `train`", "`reach` is listed twice"]),
        ("train = []\ntest = [\"reach\"]", &["key `train`", "lists no tasks"]),
        ("train = [\"reach\"]\ntest = [\"reach-reach\"]\nval = []", &["unknown field `val`"]),
        ("train = [\"reach\"\ntest = ", &["split `s`", "not a valid split file"]),
    ];
    for (text, expected) in cases {
        let err = Split::from_toml("s", text).unwrap_err().to_string();
        for e in expected {
            assert!(err.contains(e), "{text:?}: expected {e:?} in {err:?}");
        }
    }
}

#[test]
fn malformed_world_files_are_rejected_with_the_key() {
    let good = World::builtin(WorldVersion::V1).unwrap().text().to_string();
    assert!(World::from_toml(&good).is_ok());
    let cases: [(&str, &str, &[&str]); 8] = [
        ("contact = 0.08", "contact = 0.06", &["key `radii.contact`", "jump through the puck"]),
        ("grasp = 0.10", "grasp = 0.07", &["key `radii.grasp`", "radii.contact"]),
        ("max_step = 0.05", "max_step = -0.05", &["key `arena.max_step`"]),
        ("min_separation = 0.2", "min_separation = 0.9", &["key `spawn.min_separation`", "too large"]),
        ("min_separation = 0.2", "min_separation = 0.08", &["key `spawn.min_separation`", "no subtask is done"]),
        ("puck = { x = [-0.45, 0.45]", "puck = { x = [-0.45, 0.75]", &["key `spawn.puck.x`", "leaves the arena"]),
        ("place_hold = 0.5", "place_hold = 1.5", &["key `shaping.place_hold`", "[0, 1]"]),
        ("home = 0.06", "home_radius = 0.06", &["world file", "home_radius"]),
    ];
    for (from, to, expected) in cases {
        assert!(good.contains(from), "{from:?} not in the world file");
        let err = World::from_toml(&good.replacen(from, to, 1)).unwrap_err().to_string();
        for e in expected {
            assert!(err.contains(e), "{to:?}: expected {e:?} in {err:?}");
        }
    }
    let err = World::from_toml("[arena\nhalf_extent = 0.6").unwrap_err().to_string();
    assert!(err.starts_with("world file"), "{err}");
    // The version and the progress display.
    let v2 = world().text().to_string();
    assert_eq!(World::from_toml(&v2).unwrap().version(), WorldVersion::V2);
    let cases: [(&str, &str, &[&str]); 4] = [
        ("version = 2", "version = 3", &["key `version`", "unknown world version 3"]),
        ("lamps = 4", "lamps = 0", &["key `progress.lamps`", "1..=8"]),
        ("[progress]", "[unused]", &["world file", "unknown field `unused`"]),
        ("version = 2", "version = 1", &["key `progress`", "version 1 has no progress display"]),
    ];
    for (from, to, expected) in cases {
        let cut = v2.find(from).unwrap_or_else(|| panic!("{from:?} not in the v2 world file"));
        let edited = format!("{}{to}{}", &v2[..cut], &v2[cut + from.len()..]);
        let err = World::from_toml(&edited).unwrap_err().to_string();
        for e in expected {
            assert!(err.contains(e), "{to:?}: expected {e:?} in {err:?}");
        }
    }
}

#[test]
fn hashes_follow_the_file_text() {
    let w = world();
    assert_eq!(w.sha256(), hex::encode(<sha2::Sha256 as sha2::Digest>::digest(w.text().as_bytes())));
    assert_eq!(w.sha256().len(), 64);
    let edited = World::from_toml(&format!("{}\n# edited\n", w.text())).unwrap();
    assert_ne!(w.sha256(), edited.sha256());
    let s = split();
    let again = Split::from_toml("other-name", s.text()).unwrap();
    assert_eq!(s.sha256(), again.sha256());
    assert_ne!(s.sha256(), w.sha256());
}
