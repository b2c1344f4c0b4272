//! `native-bench`: raw steps per second of the native benchmark on one core.
//!
//! Steps every train task of the default split with uniform random actions, as the trainer
//! would: one environment per meta-episode (every variant of every task in turn), 4 rollouts
//! of H = 100 steps each. Actions are drawn before timing so the figure is the
//! environment's alone. A counting allocator checks that stepping allocates nothing.
//!
//! Then the trainer end to end: SDVT-LW with the `cpu` profile on one libtorch thread, a few
//! meta-training iterations (collection, PPO, VAE updates), in frames per second with the
//! share of each part.
//!
//! Usage: `native-bench --help` (`cargo run --release -p sdvt-trainer --bin native-bench -- --help`).

use std::alloc::{GlobalAlloc, Layout, System};
use std::hint::black_box;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use clap::Parser;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use sdvt_trainer::native::{NativeEnv, Split, Task, World, WorldVersion, ACTION_DIM, MAX_OBS_DIM, NUM_VARIANTS};

/// The system allocator, counting allocations.
struct Counting;

static ALLOCATIONS: AtomicU64 = AtomicU64::new(0);

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        // SAFETY: forwarded unchanged; the caller upholds `GlobalAlloc::alloc`'s contract.
        unsafe { System.alloc(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: `ptr` came from `System` through this allocator, with this layout.
        unsafe { System.dealloc(ptr, layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        // SAFETY: as for `dealloc`, and `new_size` is the caller's valid request.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

const H: usize = 100;
const ROLLOUTS: usize = 4;
/// Pre-drawn actions, cycled through (a power of two, so the index is a mask).
const ACTION_POOL: usize = 1 << 16;

struct Pass {
    steps: u64,
    elapsed: Duration,
    successes: u64,
    checksum: f64,
}

/// One meta-episode (ROLLOUTS rollouts of H steps) on every variant of `task`, creating
/// the environment with `NativeEnv::new` each time.
fn pass(world: &World, task: &Task, actions: &[f32], cursor: &mut usize) -> Pass {
    let mut obs = [0.0f32; MAX_OBS_DIM];
    let mut steps = 0u64;
    let mut successes = 0u64;
    let mut checksum = 0.0f64;
    let start = Instant::now();
    for variant in 0..NUM_VARIANTS {
        let mut env = NativeEnv::new(world, task, variant, 0);
        for _ in 0..ROLLOUTS {
            env.reset(&mut obs);
            for _ in 0..H {
                let at = *cursor & (ACTION_POOL - 1);
                *cursor = cursor.wrapping_add(1);
                let action = &actions[at * ACTION_DIM..(at + 1) * ACTION_DIM];
                let (reward, success) = env.step(black_box(action), &mut obs);
                checksum += reward as f64 + obs[0] as f64;
                successes += success as u64;
            }
            steps += H as u64;
        }
        black_box(&obs);
    }
    Pass { steps, elapsed: start.elapsed(), successes, checksum }
}

/// Raw native-benchmark steps per second on one core, then the SDVT trainer end to end with
/// each part of an iteration beside its bare counterpart.
#[derive(Parser)]
#[command(name = "native-bench")]
struct Args {
    /// Seconds of raw stepping.
    #[arg(long, default_value_t = 3.0)]
    seconds: f64,
    /// Meta-training iterations of the end-to-end figure.
    #[arg(long, default_value_t = 8)]
    iterations: u64,
    /// The native world: v1 or v2.
    #[arg(long = "native-world", value_name = "VERSION", default_value = WorldVersion::DEFAULT.name(),
          value_parser = |name: &str| WorldVersion::from_name(name).map_err(|e| e.to_string()))]
    native_world: WorldVersion,
    /// A `cpu`-profile override for the trainer, as in `sdvt-train --set` (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    sets: Vec<String>,
}

fn main() -> anyhow::Result<()> {
    let Args { seconds, iterations, native_world: version, sets } = Args::parse();
    let world = World::builtin(version)?;
    let split = Split::default_for(version)?;
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let actions: Vec<f32> = (0..ACTION_POOL * ACTION_DIM).map(|_| rng.random_range(-1.0f32..=1.0)).collect();
    println!(
        "native benchmark: world {} {}, split {} {}",
        world.version(),
        &world.sha256()[..12],
        split.name,
        &split.sha256()[..12]
    );
    println!(
        "{} train tasks x {NUM_VARIANTS} variants x {ROLLOUTS} rollouts x H = {H}, random actions, one thread",
        split.train.len()
    );

    let mut cursor = 0usize;
    // Warm up caches and branch predictors.
    for task in &split.train {
        black_box(pass(&world, task, &actions, &mut cursor).checksum);
    }

    let mut per_task: Vec<(u64, Duration, u64)> = vec![(0, Duration::ZERO, 0); split.train.len()];
    let mut checksum = 0.0;
    let wall = Instant::now();
    let allocations_before = ALLOCATIONS.load(Ordering::Relaxed);
    while wall.elapsed().as_secs_f64() < seconds {
        for (k, task) in split.train.iter().enumerate() {
            let p = pass(&world, task, &actions, &mut cursor);
            per_task[k].0 += p.steps;
            per_task[k].1 += p.elapsed;
            per_task[k].2 += p.successes;
            checksum += p.checksum;
        }
    }
    let allocations = ALLOCATIONS.load(Ordering::Relaxed) - allocations_before;
    let total_steps: u64 = per_task.iter().map(|t| t.0).sum();
    let total_time: f64 = per_task.iter().map(|t| t.1.as_secs_f64()).sum();

    println!("{:<26} {:>14} {:>20}", "task", "steps/s", "success % of steps");
    for (task, (steps, time, successes)) in split.train.iter().zip(&per_task) {
        let rate = *steps as f64 / time.as_secs_f64();
        let frac = *successes as f64 / *steps as f64;
        println!("{:<26} {:>14.0} {:>19.3}%", task.name, rate, 100.0 * frac);
    }
    let meta_episodes = total_steps / (ROLLOUTS * H) as u64;
    println!(
        "allocations: {allocations} in {total_steps} steps and {meta_episodes} env creations \
         ({:.3} per creation, the task's name and subtask list)",
        allocations as f64 / meta_episodes as f64
    );
    println!("(checksum {checksum:.3})");
    println!(
        "all train tasks: {:.0} env steps/s on one core ({total_steps} steps in {total_time:.2} s)",
        total_steps as f64 / total_time
    );

    // Stepping alone: one environment, no creations in the window, must allocate nothing.
    let mut env = NativeEnv::new(&world, &split.train[0], 0, 0);
    let mut obs = [0.0f32; MAX_OBS_DIM];
    let before = ALLOCATIONS.load(Ordering::Relaxed);
    for rollout in 0..10_000usize {
        env.reset(&mut obs);
        for t in 0..H {
            let at = (rollout * H + t) & (ACTION_POOL - 1);
            black_box(env.step(&actions[at * ACTION_DIM..(at + 1) * ACTION_DIM], &mut obs));
        }
    }
    let stepping_allocations = ALLOCATIONS.load(Ordering::Relaxed) - before;
    println!("allocations in 1,000,000 steps and 10,000 resets: {stepping_allocations}");
    anyhow::ensure!(stepping_allocations == 0, "stepping allocated");
    let raw_steps_per_s = total_steps as f64 / total_time;
    trainer_end_to_end(version, iterations, raw_steps_per_s, &sets)?;
    maml_end_to_end(version, iterations.div_ceil(4), raw_steps_per_s)?;
    pearl_end_to_end(version, iterations, raw_steps_per_s)
}

/// Meta-training iterations of PEARL (`cpu` profile) on one thread after the first (which also
/// collects the initial steps), each part against its bare counterpart.
fn pearl_end_to_end(version: WorldVersion, iterations: u64, raw_steps_per_s: f64) -> anyhow::Result<()> {
    use sdvt_core::config::{BenchmarkName, BenchmarkSpec, Config};
    use sdvt_trainer::env::EnvPool;
    use sdvt_trainer::native::NativePool;
    let split = Split::default_for(version)?;
    let spec = BenchmarkSpec { name: BenchmarkName::Native.to_string(), num_train_tasks: split.train.len() };
    let (c, _) = Config::resolve(sdvt_core::pearl::PRESET, Some("cpu"), &spec, &[])?;
    let pool = NativePool::new(World::builtin(version)?, split, c.seed, c.num_processes)?;
    let dims = sdvt_core::Dims { obs_dim: pool.benchmark().obs_dim, action_dim: pool.benchmark().action_dim };
    let agent = sdvt_core::pearl::PearlAgent::new(&c, dims, tch::Device::Cpu, c.seed);
    let mut trainer = sdvt_trainer::pearl::PearlTrainer::new(agent, Box::new(pool));
    trainer.iteration()?;
    let (mut collect, mut update) = (0.0, 0.0);
    let start = Instant::now();
    for _ in 0..iterations {
        let stats = trainer.iteration()?;
        (collect, update) = (collect + stats.collect_s, update + stats.update_s);
    }
    let (wall, n, frames) = (start.elapsed().as_secs_f64(), iterations as f64, trainer.frames_per_iteration() as f64);
    println!(
        "PEARL end to end (cpu profile, {} instances sampled, {} gradient steps, one thread): {:.0} frames/s over \
         {iterations} iterations",
        c.pearl.pearl_num_tasks_sample,
        c.pearl.pearl_num_steps_per_epoch,
        frames * n / wall
    );
    let bare = sdvt_trainer::bare::pearl_bare_timings(&trainer.agent, c.num_processes);
    let steps_per_episode_round = (frames / c.max_episode_steps as f64 / c.pearl.pearl_num_tasks_sample as f64).round();
    sdvt_trainer::bare::print_comparison(&[
        (
            "collection",
            collect / n,
            frames / raw_steps_per_s + bare.forward_per_step_s * steps_per_episode_round * c.max_episode_steps as f64,
            "raw env + one bare forward per step of each round",
        ),
        (
            "gradient steps",
            update / n,
            bare.gradient_step_s * c.pearl.pearl_num_steps_per_epoch as f64,
            "bare forward and backward passes",
        ),
    ]);
    Ok(())
}

/// Meta-training iterations of MAML (`cpu` profile) on one thread, each part against its bare
/// counterpart.
fn maml_end_to_end(version: WorldVersion, iterations: u64, raw_steps_per_s: f64) -> anyhow::Result<()> {
    use sdvt_core::config::{BenchmarkName, BenchmarkSpec, Config};
    use sdvt_trainer::env::EnvPool;
    use sdvt_trainer::native::NativePool;
    let split = Split::default_for(version)?;
    let spec = BenchmarkSpec { name: BenchmarkName::Native.to_string(), num_train_tasks: split.train.len() };
    let (c, _) = Config::resolve(sdvt_core::maml::PRESET, Some("cpu"), &spec, &[])?;
    let pool = NativePool::new(World::builtin(version)?, split, c.seed, c.num_processes)?;
    let dims = sdvt_core::Dims { obs_dim: pool.benchmark().obs_dim, action_dim: pool.benchmark().action_dim };
    let policy = sdvt_core::maml::MamlPolicy::new(&c, dims, tch::Device::Cpu, c.seed);
    let mut trainer = sdvt_trainer::maml::MamlTrainer::new(policy, Box::new(pool));
    let (mut collect, mut adapt, mut update) = (0.0, 0.0, 0.0);
    let start = Instant::now();
    for _ in 0..iterations {
        let stats = trainer.iteration()?;
        (collect, adapt, update) = (collect + stats.collect_s, adapt + stats.adapt_s, update + stats.update_s);
    }
    let wall = start.elapsed().as_secs_f64();
    let n = iterations as f64;
    let frames = trainer.frames_per_iteration() as f64;
    println!(
        "MAML end to end (cpu profile, {} tasks x {} episodes per phase, {} slots, one thread): {:.0} frames/s over \
         {iterations} iterations",
        c.maml.maml_meta_batch_size,
        c.maml.maml_episodes_per_task,
        c.num_processes,
        frames * n / wall
    );
    let rows = c.maml.maml_episodes_per_task * c.max_episode_steps;
    let bare = sdvt_trainer::bare::maml_bare_timings(&trainer.policy, c.num_processes, rows);
    let env_steps_per_phase =
        (c.maml.maml_meta_batch_size * c.maml.maml_episodes_per_task) as f64 / c.num_processes as f64;
    let waves = env_steps_per_phase.ceil() * c.max_episode_steps as f64 * (c.maml.maml_num_grad_updates + 1) as f64;
    let inner_steps = (c.maml.maml_meta_batch_size * c.maml.maml_num_grad_updates) as f64;
    sdvt_trainer::bare::print_comparison(&[
        (
            "collection",
            collect / n,
            frames / raw_steps_per_s + bare.forward_per_step_s * waves,
            "raw env + one bare forward per wave step",
        ),
        ("inner steps", adapt / n, bare.gradient_per_task_s * inner_steps, "one bare gradient per task"),
        (
            "TRPO step",
            update / n,
            bare.gradient_per_task_s * c.maml.maml_meta_batch_size as f64,
            "one bare gradient per task",
        ),
    ]);
    Ok(())
}

/// Meta-training iterations of SDVT-LW (`cpu` profile) on one thread, after one warm-up
/// iteration (which only collects).
fn trainer_end_to_end(
    version: WorldVersion,
    iterations: u64,
    raw_steps_per_s: f64,
    sets: &[String],
) -> anyhow::Result<()> {
    use sdvt_core::config::{BenchmarkName, BenchmarkSpec, Config};
    use sdvt_trainer::env::EnvPool;
    use sdvt_trainer::native::NativePool;
    tch::set_num_threads(1);
    let split = Split::default_for(version)?;
    let spec = BenchmarkSpec { name: BenchmarkName::Native.to_string(), num_train_tasks: split.train.len() };
    let (config, _) = Config::resolve("sdvt-lw", Some("cpu"), &spec, sets)?;
    let pool = NativePool::new(World::builtin(version)?, split, config.seed, config.num_processes)?;
    let dims = sdvt_core::Dims { obs_dim: pool.benchmark().obs_dim, action_dim: pool.benchmark().action_dim };
    let model = sdvt_core::SdvtModel::new(&config, dims, tch::Device::Cpu, config.seed);
    let mut trainer = sdvt_trainer::train::Trainer::new(model, Box::new(pool));
    trainer.iteration()?;
    let (mut collect, mut ppo, mut vae) = (0.0, 0.0, 0.0);
    let start = Instant::now();
    for _ in 0..iterations {
        let stats = trainer.iteration()?;
        (collect, ppo, vae) = (collect + stats.collect_s, ppo + stats.ppo_s, vae + stats.vae_s);
    }
    let wall = start.elapsed().as_secs_f64();
    let frames = (iterations * trainer.frames_per_iteration()) as f64;
    println!(
        "trainer end to end (sdvt-lw, cpu profile, {} slots, one thread): {:.0} frames/s over {iterations} iterations",
        config.num_processes,
        frames / wall
    );
    println!(
        "  per iteration: collection {:.3} s ({:.0} frames/s), PPO {:.3} s, VAE updates {:.3} s, other {:.3} s",
        collect / iterations as f64,
        frames / collect,
        ppo / iterations as f64,
        vae / iterations as f64,
        (wall - collect - ppo - vae) / iterations as f64
    );
    let n = iterations as f64;
    let steps = config.policy_num_steps();
    let bare = sdvt_trainer::bare::bare_timings(&trainer.model, config.num_processes, steps, steps);
    sdvt_trainer::bare::print_comparison(&[
        (
            "rollout (all)",
            collect / n,
            frames / n / raw_steps_per_s + bare.inference_per_step_s * steps as f64,
            "raw env + bare forwards",
        ),
        ("PPO", ppo / n, bare.ppo_s, "bare policy forward+backward passes"),
        ("VAE", vae / n, bare.vae_update_s * config.vae.num_vae_updates as f64, "bare GRU and decoder passes"),
    ]);
    Ok(())
}
