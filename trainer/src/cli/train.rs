//! `sdvt-train` without a subcommand: start a run directory and meta-train in it.

use super::{build_trainer, print_outcome, run_options, RunFlags};
use crate::benchmark::default_spec;
use crate::env::{Benchmark, EnvPool};
use crate::metaworld::{self, MetaWorldPool};
use crate::native::{NativePool, Oracle, Split, World, WorldVersion};
use crate::run::run_training;
use crate::run_dir::{RunDir, RunInfo};
use anyhow::Context;
use clap::Args;
use sdvt_core::config::{BenchmarkName, BenchmarkSpec, Config, ConfigSource, MetaWorldSet, METHOD_PRESETS};
use sdvt_core::Dims;
use std::path::PathBuf;

#[derive(Args)]
pub struct TrainArgs {
    /// Method preset: sdvt, sdvt-lw, sd, sd-lw, ldm, varibad, rl2, maml, pearl.
    #[arg(long, default_value = "sdvt-lw")]
    preset: String,
    /// Benchmark: native, metaworld:ML1/<task> (e.g. metaworld:ML1/reach-v3), metaworld:ML10, metaworld:ML45.
    #[arg(long, default_value = "native")]
    benchmark: String,
    /// Size profile: paper or cpu (default: cpu for native, paper for Meta-World).
    #[arg(long)]
    profile: Option<String>,
    /// Override a configuration key (repeatable): --set latent_dim=10.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    overrides: Vec<String>,
    /// The new run directory.
    #[arg(long)]
    out: Option<PathBuf>,
    /// native: a split file (train and test task lists, as native/data/v2/splits/default.toml)
    /// instead of the default split. Recorded in the run and its checkpoints, so resume and eval
    /// use the same tasks.
    #[arg(long, value_name = "FILE")]
    split_file: Option<PathBuf>,
    /// native: the world version, v1 or v2 (docs/native-benchmark.md). Its default split is
    /// used unless --split-file names another. Recorded in the run and its checkpoints.
    #[arg(long, value_name = "VERSION")]
    native_world: Option<String>,
    /// native, calibration only: the observation also holds the hidden goal and either the
    /// task's subtasks in order (`full`, a one-hot per position; the default when no value is
    /// given) or only the subtask due now (`current`). Not methods: they calibrate the world
    /// (docs/native-benchmark.md). Recorded like the split.
    #[arg(long, value_name = "MODE", num_args = 0..=1, default_missing_value = "full")]
    oracle: Option<String>,
    #[command(flatten)]
    run: RunFlags,
}

/// A run's configuration and benchmark, and the pool already started for it (Meta-World's
/// workers take seconds to start, so the pool that read the benchmark is kept for training).
struct Setup {
    config: Config,
    source: ConfigSource,
    benchmark: Benchmark,
    pool: Option<Box<dyn EnvPool>>,
}

pub fn run(args: TrainArgs) -> anyhow::Result<()> {
    let out = args.out.clone().context("--out RUN_DIR is required to train")?;
    anyhow::ensure!(
        METHOD_PRESETS.contains(&args.preset.as_str()),
        "unknown preset `{}` (known: {})",
        args.preset,
        METHOD_PRESETS.join(", ")
    );
    let name: BenchmarkName = args.benchmark.parse().with_context(|| format!("--benchmark {}", args.benchmark))?;
    let setup = match &name {
        BenchmarkName::MetaWorld(set) => metaworld_setup(&args, &name, set)?,
        BenchmarkName::Native => native_setup(&args)?,
    };
    let info = RunInfo {
        config: setup.config,
        source: setup.source,
        benchmark: setup.benchmark.record.clone(),
        dims: Dims { obs_dim: setup.benchmark.obs_dim, action_dim: setup.benchmark.action_dim },
    };
    let run = RunDir::create(&out, &info)?;
    let mut trainer = build_trainer(&info, &args.run, setup.pool)?;
    eprintln!(
        "training {} on {} ({} profile): {} iterations of {} frames into {}",
        info.source.preset,
        info.source.benchmark,
        info.source.profile,
        trainer.total_iterations(),
        trainer.frames_per_iteration(),
        out.display()
    );
    let report = run_training(trainer.as_mut(), &run, &info, &run_options(&args.run))?;
    print_outcome(&run, report);
    Ok(())
}

fn resolve(args: &TrainArgs, spec: &BenchmarkSpec) -> anyhow::Result<(Config, ConfigSource)> {
    Ok(Config::resolve(&args.preset, args.profile.as_deref(), spec, &args.overrides)?)
}

fn metaworld_setup(args: &TrainArgs, name: &BenchmarkName, set: &MetaWorldSet) -> anyhow::Result<Setup> {
    anyhow::ensure!(
        args.split_file.is_none(),
        "--split-file is for the native benchmark; Meta-World's splits are its own"
    );
    anyhow::ensure!(args.oracle.is_none(), "--oracle is for the native benchmark");
    anyhow::ensure!(args.native_world.is_none(), "--native-world is for the native benchmark");
    let (config, source) = resolve(args, &default_spec(name)?)?;
    anyhow::ensure!(
        config.max_episode_steps <= metaworld::MAX_PATH_LENGTH,
        "max_episode_steps = {} but Meta-World v3 episodes end at {} steps",
        config.max_episode_steps,
        metaworld::MAX_PATH_LENGTH
    );
    let pool = MetaWorldPool::new(set, config.seed, config.num_processes, &args.run.pool_options())?;
    let benchmark = pool.benchmark().clone();
    Ok(Setup { config, source, benchmark, pool: Some(Box::new(pool)) })
}

/// The native benchmark of the chosen world version and split (N_train from the split), with
/// the oracle observation if one is asked for. Its pool is rebuilt for training from the record.
fn native_setup(args: &TrainArgs) -> anyhow::Result<Setup> {
    let version = match &args.native_world {
        Some(name) => WorldVersion::from_name(name)?,
        None => WorldVersion::DEFAULT,
    };
    let split = match &args.split_file {
        Some(path) => Split::from_file(path)?,
        None => Split::default_for(version)?,
    };
    let oracle = args
        .oracle
        .as_deref()
        .map(|v| Oracle::from_cli(v).map_err(|_| anyhow::anyhow!("unknown --oracle `{v}` (full or current)")))
        .transpose()?;
    let spec = BenchmarkSpec { name: BenchmarkName::Native.to_string(), num_train_tasks: split.train.len() };
    let (config, source) = resolve(args, &spec)?;
    let pool = NativePool::with_observation(World::builtin(version)?, split, config.seed, 1, oracle)?;
    Ok(Setup { config, source, benchmark: pool.benchmark().clone(), pool: None })
}
