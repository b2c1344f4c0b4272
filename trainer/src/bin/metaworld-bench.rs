//! `metaworld-bench`: Meta-World v3 speed with P worker processes.
//!
//! 1. Raw: P slots on P workers (ML10 train classes, one per slot), uniform random actions,
//!    a reset every 500 steps; environment steps per second over all slots, and the workers'
//!    resident memory.
//! 2. The trainer end to end: SDVT-LW with the paper profile on ML10 (P = num_processes slots,
//!    H = 500, n_roll = 10), a few iterations, frames per second and the split of one
//!    iteration into env stepping, rollout inference (collection minus stepping), PPO and VAE.
//!
//! 3. With `--ray-address ADDR` (or `local`), instead: the raw stepping of P local worker
//!    processes against P Ray actors (docs/ray.md) in `--rounds` alternating rounds, each
//!    figure the median of its rounds and the ratio the median of the rounds' ratios, and the
//!    step rate per actor.
//!
//! Usage: `metaworld-bench --help`. `--threads` is libtorch's intra-op threads, 1 by default as
//! in `sdvt-train`: with 2, OpenMP's spinning threads take CPU from the workers while they step.

use clap::Parser;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use sdvt_core::config::{BenchmarkName, Config, MetaWorldSet};
use sdvt_core::{Dims, SdvtModel};
use sdvt_trainer::bare::BareForward;
use sdvt_trainer::benchmark::default_spec;
use sdvt_trainer::env::{Benchmark, EnvPool, TaskInstance};
use sdvt_trainer::metaworld::ray::RayPlacement;
use sdvt_trainer::metaworld::{self, MetaWorldPool, PoolOptions};
use sdvt_trainer::train::Trainer;
use std::cell::Cell;
use std::rc::Rc;
use std::time::Instant;

/// Meta-World v3 speed with P worker processes: raw stepping, then the trainer end to end (or,
/// with `--ray-address`, local worker processes against Ray actors).
#[derive(Parser)]
#[command(name = "metaworld-bench")]
struct Args {
    /// Worker processes (P), one slot each.
    #[arg(long, default_value_t = metaworld::DEFAULT_WORKERS)]
    workers: usize,
    /// Seconds of raw stepping (per round with `--ray-address`).
    #[arg(long, default_value_t = 20.0)]
    seconds: f64,
    /// Meta-training iterations of the end-to-end figure.
    #[arg(long, default_value_t = 1)]
    iterations: u64,
    /// libtorch's intra-op threads.
    #[arg(long, default_value_t = 1)]
    threads: i32,
    /// The Meta-World benchmark.
    #[arg(long, default_value = "metaworld:ML10")]
    benchmark: String,
    /// Compare local workers with Ray actors on this cluster (`local` for a local one).
    #[arg(long = "ray-address", value_name = "ADDR")]
    ray_address: Option<String>,
    /// Alternating rounds of the Ray comparison.
    #[arg(long, default_value_t = 3)]
    rounds: usize,
    /// Env slots per worker in the Ray comparison.
    #[arg(long = "envs-per-worker", default_value_t = 1)]
    envs_per_worker: usize,
}

fn rss_mib(pid: u32) -> f64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap_or_default();
    let kib: f64 = status
        .lines()
        .find(|l| l.starts_with("VmRSS:"))
        .and_then(|l| l.split_whitespace().nth(1))
        .and_then(|v| v.parse().ok())
        .unwrap_or(0.0);
    kib / 1024.0
}

/// Times the env calls of the pool it wraps.
struct Timed {
    inner: MetaWorldPool,
    seconds: Rc<Cell<f64>>,
}

impl EnvPool for Timed {
    fn benchmark(&self) -> &Benchmark {
        self.inner.benchmark()
    }
    fn num_slots(&self) -> usize {
        self.inner.num_slots()
    }
    fn set_task(&mut self, slot: usize, instance: TaskInstance) -> anyhow::Result<()> {
        let t = Instant::now();
        let r = self.inner.set_task(slot, instance);
        self.seconds.set(self.seconds.get() + t.elapsed().as_secs_f64());
        r
    }
    fn reset(&mut self, slot: usize, obs: &mut [f32]) -> anyhow::Result<()> {
        let t = Instant::now();
        let r = self.inner.reset(slot, obs);
        self.seconds.set(self.seconds.get() + t.elapsed().as_secs_f64());
        r
    }
    fn reset_all(&mut self, obs: &mut [f32]) -> anyhow::Result<()> {
        let t = Instant::now();
        let r = self.inner.reset_all(obs);
        self.seconds.set(self.seconds.get() + t.elapsed().as_secs_f64());
        r
    }
    fn step(&mut self, a: &[f32], o: &mut [f32], r: &mut [f32], s: &mut [bool]) -> anyhow::Result<()> {
        let t = Instant::now();
        let out = self.inner.step(a, o, r, s);
        self.seconds.set(self.seconds.get() + t.elapsed().as_secs_f64());
        out
    }
}

/// Reset `pool`, then step it for `seconds` with `actions` (500 steps of them; a reset after
/// the 500th), calling `between` after every step; returns (env steps over all slots, seconds
/// in the env).
fn step_for(
    pool: &mut MetaWorldPool,
    actions: &[f32],
    seconds: f64,
    mut between: impl FnMut(),
) -> anyhow::Result<(u64, f64)> {
    let slots = pool.num_slots();
    let mut obs = vec![0.0f32; slots * metaworld::OBS_DIM];
    let (mut rewards, mut success) = (vec![0.0f32; slots], vec![false; slots]);
    pool.reset_all(&mut obs)?;
    let (clock, mut steps, mut t, mut env_s) = (Instant::now(), 0u64, 0usize, 0.0);
    while clock.elapsed().as_secs_f64() < seconds {
        let a = &actions[t * slots * metaworld::ACTION_DIM..(t + 1) * slots * metaworld::ACTION_DIM];
        let step_clock = Instant::now();
        pool.step(a, &mut obs, &mut rewards, &mut success)?;
        t += 1;
        if t == 500 {
            pool.reset_all(&mut obs)?;
            t = 0;
        }
        env_s += step_clock.elapsed().as_secs_f64();
        between();
        steps += slots as u64;
    }
    Ok((steps, env_s))
}

/// `slots` slots over the workers `options` asks for, each slot on its own ML10 train class.
fn ready_pool(set: &MetaWorldSet, slots: usize, options: &PoolOptions) -> anyhow::Result<MetaWorldPool> {
    let mut pool = MetaWorldPool::new(set, 0, slots, options)?;
    let n_train = pool.benchmark().record.train_tasks.len();
    for slot in 0..slots {
        pool.set_task(slot, TaskInstance { task: slot % n_train, variant: slot as u32 })?;
    }
    Ok(pool)
}

fn median(values: &[f64]) -> f64 {
    let mut sorted = values.to_vec();
    sorted.sort_by(f64::total_cmp);
    let n = sorted.len();
    if n % 2 == 1 {
        sorted[n / 2]
    } else {
        0.5 * (sorted[n / 2 - 1] + sorted[n / 2])
    }
}

/// Local worker processes against Ray actors, the same number of each and `--envs-per-worker`
/// slots in each, in alternating rounds.
fn compare_with_ray(set: &MetaWorldSet, args: &Args, address: &str) -> anyhow::Result<()> {
    let Args { workers, seconds, rounds, envs_per_worker, .. } = *args;
    let slots = workers * envs_per_worker;
    let local = PoolOptions { workers: Some(workers), ..Default::default() };
    let placement =
        RayPlacement { address: address.into(), actors: Some(workers), envs_per_actor: None, cpus_per_actor: 1.0 };
    let on_ray = PoolOptions { ray: Some(placement), ..Default::default() };
    let mut pools = [ready_pool(set, slots, &local)?, ready_pool(set, slots, &on_ray)?];
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let actions: Vec<f32> = (0..slots * metaworld::ACTION_DIM * 500).map(|_| rng.random_range(-1.0..1.0)).collect();
    let (mut rates, mut ratios) = ([Vec::new(), Vec::new()], Vec::new());
    for round in 0..rounds {
        for (k, pool) in pools.iter_mut().enumerate() {
            let (steps, _) = step_for(pool, &actions, seconds, || {})?;
            rates[k].push(steps as f64 / seconds);
        }
        ratios.push(rates[0][round] / rates[1][round]);
        println!("round {round}: local {:.0} env steps/s, Ray {:.0} env steps/s", rates[0][round], rates[1][round]);
    }
    let (local_rate, ray_rate) = (median(&rates[0]), median(&rates[1]));
    println!(
        "raw Meta-World v3 stepping, {workers} workers x {envs_per_worker} envs, median of {rounds} rounds of {seconds} s: local processes \
         {local_rate:.0} env steps/s, Ray actors {ray_rate:.0} env steps/s; local / Ray = {:.3} (median of the \
         rounds' ratios); per actor {:.0} env steps/s",
        median(&ratios),
        ray_rate / workers as f64
    );
    Ok(())
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    let (workers, seconds, iterations, threads) = (args.workers, args.seconds, args.iterations, args.threads);
    tch::set_num_threads(threads);
    let name: BenchmarkName = args.benchmark.parse()?;
    let BenchmarkName::MetaWorld(set) = &name else { anyhow::bail!("--benchmark {name} is not Meta-World") };
    if let Some(address) = &args.ray_address {
        let outcome = compare_with_ray(set, &args, address);
        metaworld::ray::shutdown();
        return outcome;
    }
    let options = PoolOptions { workers: Some(workers), ..Default::default() };
    let started = Instant::now();
    let mut pool = ready_pool(set, workers, &options)?;
    println!("{name}: {workers} workers started in {:.1} s", started.elapsed().as_secs_f64());
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let actions: Vec<f32> = (0..workers * metaworld::ACTION_DIM * 500).map(|_| rng.random_range(-1.0..1.0)).collect();
    let spec = default_spec(&name)?;
    let sets = vec![format!("num_processes={workers}"), "precollect_len=0".to_string()];
    let (config, _) = Config::resolve("sdvt-lw", Some("paper"), &spec, &sets)?;
    let model = SdvtModel::new(&config, Dims { obs_dim: 39, action_dim: 4 }, tch::Device::Cpu, 0);
    // Raw stepping, with a bare batched forward after every step as in a rollout: the
    // simulator's processes evict the forward's weights from the caches between steps, and the
    // trainer's rollout inference pays for that too.
    let mut forward = BareForward::new(&model, workers);
    let mut forward_s = 0.0;
    let (steps, env_s) = step_for(&mut pool, &actions, seconds, || {
        let forward_clock = Instant::now();
        forward.run(&model);
        forward_s += forward_clock.elapsed().as_secs_f64();
    })?;
    let forward_between_steps_s = forward_s / (steps / workers as u64).max(1) as f64;
    let rss: Vec<f64> = pool.worker_pids().iter().map(|&p| rss_mib(p)).collect();
    let raw_steps_per_s = steps as f64 / env_s;
    println!(
        "raw Meta-World v3: {:.0} env steps/s over {workers} processes ({} cores); worker RSS {:.0} MiB each \
         (max), {:.0} MiB in all",
        raw_steps_per_s,
        std::thread::available_parallelism().map_or(0, |n| n.get()),
        rss.iter().cloned().fold(0.0, f64::max),
        rss.iter().sum::<f64>()
    );
    if iterations == 0 {
        return Ok(());
    }
    let env_seconds = Rc::new(Cell::new(0.0));
    let timed = Timed { inner: pool, seconds: env_seconds.clone() };
    let mut trainer = Trainer::new(model, Box::new(timed));
    let frames = trainer.frames_per_iteration();
    let (mut collect, mut env, mut ppo, mut vae, mut wall) = (0.0, 0.0, 0.0, 0.0, 0.0);
    for i in 0..=iterations {
        env_seconds.set(0.0);
        let clock = Instant::now();
        let stats = trainer.iteration()?;
        // Iteration 0 only collects; the timed ones are 1..=N.
        if i > 0 {
            wall += clock.elapsed().as_secs_f64();
            collect += stats.collect_s;
            env += env_seconds.get();
            ppo += stats.ppo_s;
            vae += stats.vae_s;
        }
    }
    let n = iterations as f64;
    println!(
        "trainer end to end (sdvt-lw, paper profile, {name}, P = {workers}, {threads} libtorch thread(s), H = {}, n_roll = {}): {:.0} frames/s; \
         per iteration ({frames} frames): {:.1} s = env stepping {:.1} s + rollout inference {:.1} s + PPO {:.1} s + \
         VAE {:.1} s",
        config.max_episode_steps,
        config.max_rollouts_per_task,
        frames as f64 * n / wall,
        wall / n,
        env / n,
        (collect - env) / n,
        ppo / n,
        vae / n
    );
    let bare = sdvt_trainer::bare::bare_timings(&trainer.model, workers, config.policy_num_steps(), 200);
    let steps_per_iteration = config.policy_num_steps() as f64;
    sdvt_trainer::bare::print_comparison(&[
        ("env stepping", env / n, frames as f64 / raw_steps_per_s, "raw env steps with the same P"),
        (
            "rollout inference",
            (collect - env) / n,
            forward_between_steps_s * steps_per_iteration,
            &format!(
                "bare batched forwards between raw env steps; back to back {:.3} s",
                bare.inference_per_step_s * steps_per_iteration
            ),
        ),
        ("PPO", ppo / n, bare.ppo_s, "bare policy forward+backward passes"),
        ("VAE", vae / n, bare.vae_update_s * config.vae.num_vae_updates as f64, "bare GRU and decoder passes"),
    ]);
    Ok(())
}
