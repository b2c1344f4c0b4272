//! `sdvt-train`: meta-train an SDVT agent (or a baseline), resume a run, evaluate a
//! checkpoint, or write an untrained checkpoint of any shape.

use anyhow::Context;
use clap::{Args, Parser, Subcommand};
use sdvt_core::checkpoint::{self, BenchmarkRecord, CheckpointInfo};
use sdvt_core::config::{BenchmarkName, BenchmarkSpec, Config, METHOD_PRESETS};
use sdvt_core::{Dims, SdvtModel};
use sdvt_trainer::benchmark::{default_spec, pool_for, recorded_num_variants};
use sdvt_trainer::env::EnvPool;
use sdvt_trainer::eval::v3::{evaluate_v3, V3Options};
use sdvt_trainer::eval::{evaluate, write_eval, write_trace_csv, EvalOptions, EvalSetup, EvalTable};
use sdvt_trainer::logging::Progress;
use sdvt_trainer::metaworld::{self, MetaWorldPool, PoolOptions};
use sdvt_trainer::native::{NativePool, Oracle, Split, World, WorldVersion};
use sdvt_trainer::run::{run_training, RunOptions};
use sdvt_trainer::run_dir::{RunDir, RunInfo};
use sdvt_trainer::train::Trainer;
use std::path::PathBuf;
use tch::Device;

#[derive(Parser)]
#[command(
    name = "sdvt-train",
    about = "Meta-train SDVT agents and their baselines (SD, SDVT-LW, SD-LW, LDM, VariBAD, RL2)",
    long_about = "Meta-train SDVT agents and their baselines.\n\n\
        Without a subcommand, trains: `sdvt-train --preset sdvt-lw --benchmark native --out runs/NAME`.\n\
        Configuration layers: method preset < size profile < benchmark < --set key=value.\n\
        Keys are the reference implementation's argument names; see core/presets/common.toml.",
    args_conflicts_with_subcommands = true
)]
struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
    #[command(flatten)]
    train: TrainArgs,
}

#[derive(Args)]
struct TrainArgs {
    /// Method preset: sdvt, sdvt-lw, sd, sd-lw, ldm, varibad, rl2.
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
    /// native: a split file (train and test task lists, as trainer/data/native/v2/splits/default.toml)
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

#[derive(Args, Clone)]
struct RunFlags {
    /// libtorch intra-op threads.
    #[arg(long, default_value_t = 1)]
    threads: i32,
    /// Device: cpu, or cuda / cuda:N.
    #[arg(long, default_value = "cpu")]
    device: String,
    /// No progress bar.
    #[arg(long)]
    no_progress: bool,
    /// Stop after this many iterations (the run can be resumed).
    #[arg(long)]
    max_iterations: Option<u64>,
    /// Variants per task in the periodic evaluations during training.
    #[arg(long, default_value_t = 10)]
    interim_eval_variants: u32,
    /// Meta-World worker processes (default: min(slots, 10), the paper's 10).
    #[arg(long)]
    workers: Option<usize>,
}

#[derive(Subcommand)]
enum Command {
    /// Continue a run exactly from its newest complete checkpoint.
    Resume {
        run_dir: PathBuf,
        #[command(flatten)]
        run: RunFlags,
    },
    /// Evaluate a checkpoint (paper protocol, or Meta-World v3's); writes JSON, markdown and a heatmap.
    Eval {
        checkpoint: PathBuf,
        /// paper (all variants, n_roll x H, final-rollout success) or metaworld-v3 (adaptation
        /// episodes, then evaluation episodes that end on success).
        #[arg(long, default_value = "paper")]
        protocol: String,
        /// train, test or all (default: all for paper, test for metaworld-v3).
        #[arg(long)]
        split: Option<String>,
        /// metaworld-v3: adaptation episodes per goal.
        #[arg(long, default_value_t = 10)]
        adaptation_episodes: usize,
        /// metaworld-v3: evaluation episodes per goal (they end on success).
        #[arg(long, default_value_t = 3)]
        evaluation_episodes: usize,
        /// Meta-World worker processes (default: min(variants, 10)).
        #[arg(long)]
        workers: Option<usize>,
        /// Act with the policy mean (the belief still uses the seeded streams).
        #[arg(long)]
        deterministic: bool,
        /// Meta-episode index in the session seed (session_seed(benchmark seed, task, variant, N)).
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Variants per task (default: all of the benchmark's).
        #[arg(long)]
        variants: Option<u32>,
        /// Output directory (default: <checkpoint>/../../eval).
        #[arg(long)]
        out: Option<PathBuf>,
        #[arg(long, default_value_t = 1)]
        threads: i32,
        /// paper protocol: also write every step (observation, action, reward, success) as
        /// `<name>-trace.csv`, to see what the policy does.
        #[arg(long)]
        trace: bool,
    },
    /// Write an untrained checkpoint of any shape (serving tests and benchmarks).
    Init {
        #[arg(long)]
        obs_dim: usize,
        #[arg(long)]
        action_dim: usize,
        #[arg(long, default_value = "sdvt-lw")]
        preset: String,
        #[arg(long, default_value = "paper")]
        profile: String,
        /// Benchmark whose defaults apply (K for SDVT/SD, H, n_roll).
        #[arg(long, default_value = "metaworld:ML10")]
        benchmark: String,
        #[arg(long = "set", value_name = "KEY=VALUE")]
        overrides: Vec<String>,
        /// The checkpoint directory to create.
        #[arg(long)]
        out: PathBuf,
    },
    /// A Meta-World worker process (started by the trainer; frames on stdin/stdout).
    #[command(hide = true)]
    MetaworldWorker,
}

fn run_options(flags: &RunFlags) -> RunOptions {
    RunOptions {
        progress: !flags.no_progress,
        interim_eval_variants: flags.interim_eval_variants,
        max_iterations: flags.max_iterations,
        final_eval: true,
    }
}

fn build_trainer(info: &RunInfo, flags: &RunFlags, pool: Option<Box<dyn EnvPool>>) -> anyhow::Result<Trainer> {
    tch::set_num_threads(flags.threads);
    let pool = match pool {
        Some(pool) => pool,
        None => pool_for(&info.benchmark, info.config.num_processes)?,
    };
    let model =
        SdvtModel::new(&info.config, info.dims, sdvt_core::device::parse_device(&flags.device)?, info.config.seed);
    Ok(Trainer::new(model, pool))
}

fn print_outcome(run: &RunDir, report: Option<sdvt_trainer::eval::EvalReport>) {
    if let Some(report) = report {
        println!("{}", report.markdown());
        println!("evaluation:  {}", run.root.join("eval").join("final.md").display());
        println!("heatmap:     {}", run.root.join("eval").join("final-composition.png").display());
    }
    if let Some(last) = run.complete_iterations().last() {
        println!("checkpoint:  {}", run.checkpoint_dir(*last).display());
    }
    println!("logs:        {} (metrics.jsonl, TensorBoard events)", run.root.display());
}

/// Write an evaluation's files, then print its table and where the files are.
fn publish_eval(report: &impl EvalTable, out: &std::path::Path, stem: &str) -> anyhow::Result<()> {
    let files = write_eval(report, out, stem)?;
    println!("{}", report.markdown());
    for f in files {
        println!("wrote {}", f.display());
    }
    Ok(())
}

fn main() -> anyhow::Result<()> {
    // Workers skip argument parsing: they only serve frames.
    if std::env::args().nth(1).as_deref() == Some("metaworld-worker") {
        return metaworld::worker::worker_main();
    }
    let cli = Cli::parse();
    match cli.command {
        None => {
            let args = cli.train;
            let out = args.out.context("--out RUN_DIR is required to train")?;
            anyhow::ensure!(
                METHOD_PRESETS.contains(&args.preset.as_str()),
                "unknown preset `{}` (known: {})",
                args.preset,
                METHOD_PRESETS.join(", ")
            );
            let name: BenchmarkName =
                args.benchmark.parse().with_context(|| format!("--benchmark {}", args.benchmark))?;
            metaworld::set_default_workers(args.run.workers.unwrap_or(0));
            let (config, source, benchmark, prebuilt): (_, _, _, Option<Box<dyn EnvPool>>) = match &name {
                BenchmarkName::MetaWorld(set) => {
                    anyhow::ensure!(
                        args.split_file.is_none(),
                        "--split-file is for the native benchmark; Meta-World's splits are its own"
                    );
                    anyhow::ensure!(args.oracle.is_none(), "--oracle is for the native benchmark");
                    anyhow::ensure!(args.native_world.is_none(), "--native-world is for the native benchmark");
                    let (config, source) =
                        Config::resolve(&args.preset, args.profile.as_deref(), &default_spec(&name)?, &args.overrides)?;
                    anyhow::ensure!(
                        config.max_episode_steps <= metaworld::MAX_PATH_LENGTH,
                        "max_episode_steps = {} but Meta-World v3 episodes end at {} steps",
                        config.max_episode_steps,
                        metaworld::MAX_PATH_LENGTH
                    );
                    let pool = MetaWorldPool::new(set, config.seed, config.num_processes, &PoolOptions::default())?;
                    let benchmark = pool.benchmark().clone();
                    (config, source, benchmark, Some(Box::new(pool)))
                }
                BenchmarkName::Native => {
                    let version = match &args.native_world {
                        Some(name) => WorldVersion::from_name(name)?,
                        None => WorldVersion::DEFAULT,
                    };
                    let split = match &args.split_file {
                        Some(path) => Split::from_file(path)?,
                        None => Split::default_for(version)?,
                    };
                    let oracle = args.oracle.as_deref().map(Oracle::from_cli).transpose()?;
                    let spec = BenchmarkSpec { name: name.to_string(), num_train_tasks: split.train.len() };
                    let (config, source) =
                        Config::resolve(&args.preset, args.profile.as_deref(), &spec, &args.overrides)?;
                    let pool = NativePool::with_observation(World::builtin(version)?, split, config.seed, 1, oracle)?;
                    let benchmark = pool.benchmark().clone();
                    (config, source, benchmark, None)
                }
            };
            let info = RunInfo {
                config,
                source,
                benchmark: benchmark.record.clone(),
                dims: Dims { obs_dim: benchmark.obs_dim, action_dim: benchmark.action_dim },
            };
            let run = RunDir::create(&out, &info)?;
            let mut trainer = build_trainer(&info, &args.run, prebuilt)?;
            eprintln!(
                "training {} on {} ({} profile): {} iterations of {} frames into {}",
                info.source.preset,
                info.source.benchmark,
                info.source.profile,
                trainer.total_iterations(),
                trainer.frames_per_iteration(),
                out.display()
            );
            let report = run_training(&mut trainer, &run, &info, &run_options(&args.run))?;
            print_outcome(&run, report);
        }
        Some(Command::Resume { run_dir, run: flags }) => {
            let (run, info) = RunDir::open(&run_dir)?;
            metaworld::set_default_workers(flags.workers.unwrap_or(0));
            let mut trainer = build_trainer(&info, &flags, None)?;
            let iteration = run.restore(&mut trainer)?;
            eprintln!("resuming {} at iteration {iteration} ({} frames)", run_dir.display(), trainer.state.frames);
            let report = run_training(&mut trainer, &run, &info, &run_options(&flags))?;
            print_outcome(&run, report);
        }
        Some(Command::Eval {
            checkpoint,
            protocol,
            split,
            adaptation_episodes,
            evaluation_episodes,
            workers,
            deterministic,
            seed,
            variants,
            out,
            threads,
            trace,
        }) => {
            tch::set_num_threads(threads);
            metaworld::set_default_workers(workers.unwrap_or(0));
            let loaded = checkpoint::load(&checkpoint, Device::Cpu)?;
            let benchmark = loaded.manifest.info.benchmark.clone();
            anyhow::ensure!(
                protocol == "paper" || protocol == "metaworld-v3",
                "unknown protocol `{protocol}` (paper or metaworld-v3)"
            );
            let split = split.unwrap_or_else(|| if protocol == "paper" { "all" } else { "test" }.into());
            let splits: Vec<&str> = match split.as_str() {
                "all" => vec!["train", "test"],
                "train" => vec!["train"],
                "test" => vec!["test"],
                other => anyhow::bail!("unknown split `{other}` (train, test or all)"),
            };
            let num_variants = recorded_num_variants(&benchmark)?;
            let variants = variants.unwrap_or(num_variants);
            let task_count: usize = splits
                .iter()
                .map(|s| if *s == "train" { benchmark.train_tasks.len() } else { benchmark.test_tasks.len() })
                .sum();
            let progress = Progress::counter(task_count as u64, &format!("evaluating tasks ({protocol} protocol)"));
            let out =
                out.unwrap_or_else(|| checkpoint.parent().and_then(|p| p.parent()).unwrap_or(&checkpoint).join("eval"));
            let mode = if deterministic { "deterministic" } else { "stochastic" };
            let setup = EvalSetup {
                splits: &splits,
                variants,
                deterministic,
                seed,
                preset: loaded.manifest.info.source.preset.clone(),
                frames: loaded.manifest.info.frames,
            };
            let make_pool = |slots| pool_for(&benchmark, slots);
            if protocol == "metaworld-v3" {
                anyhow::ensure!(!trace, "--trace is for the paper protocol");
                let options = V3Options { setup, adaptation_episodes, evaluation_episodes };
                let report = evaluate_v3(&loaded.model, &make_pool, &options, &mut |_| progress.inc(1))?;
                progress.finish();
                return publish_eval(&report, &out, &format!("eval-metaworld-v3-{split}-{mode}-seed{seed}"));
            }
            let options = EvalOptions { setup, trace };
            let report = evaluate(&loaded.model, &make_pool, &options, &mut |_| progress.inc(1))?;
            progress.finish();
            let stem = format!("eval-{split}-{mode}-seed{seed}");
            publish_eval(&report, &out, &stem)?;
            if trace {
                let path = out.join(format!("{stem}-trace.csv"));
                write_trace_csv(&report.trace, &path)?;
                println!("wrote {}", path.display());
            }
        }
        Some(Command::Init { obs_dim, action_dim, preset, profile, benchmark, overrides, out }) => {
            // N_train decides K for SDVT and SD: the benchmark's own split says it.
            let name: BenchmarkName = benchmark.parse().with_context(|| format!("--benchmark {benchmark}"))?;
            let (config, source) = Config::resolve(&preset, Some(&profile), &default_spec(&name)?, &overrides)?;
            anyhow::ensure!(obs_dim > 0 && action_dim > 0, "--obs-dim and --action-dim must be positive");
            let model = SdvtModel::new(&config, Dims { obs_dim, action_dim }, Device::Cpu, config.seed);
            let info = CheckpointInfo {
                source,
                benchmark: BenchmarkRecord { name: benchmark, seed: config.seed, ..Default::default() },
                frames: 0,
                wall_time_s: 0.0,
                git_commit: sdvt_trainer::run_dir::git_commit(),
            };
            let sha = checkpoint::save(&model, &info, &out)?;
            println!("wrote untrained {preset} ({profile}) checkpoint {} (sha256 {sha})", out.display());
        }
        Some(Command::MetaworldWorker) => metaworld::worker::worker_main()?,
    }
    Ok(())
}
