//! `sdvt-train`'s command line: the arguments and one module per subcommand (training with
//! no subcommand, `resume`, `eval`, `init`). `src/main.rs` only parses and calls [`run`].

mod eval;
mod init;
mod resume;
mod train;

use crate::benchmark::pool_for;
use crate::env::EnvPool;
use crate::eval::EvalReport;
use crate::maml::MamlTrainer;
use crate::metaworld::ray::RayPlacement;
use crate::metaworld::PoolOptions;
use crate::pearl::PearlTrainer;
use crate::run::{Learner, RunOptions};
use crate::run_dir::{RunDir, RunInfo};
use crate::train::Trainer;
use clap::{Args, Parser, Subcommand};
use sdvt_core::maml::{self, MamlPolicy};
use sdvt_core::pearl::{self, PearlAgent};
use sdvt_core::SdvtModel;

#[derive(Parser)]
#[command(
    name = "sdvt-train",
    about = "Meta-train SDVT agents and their baselines (SD, SDVT-LW, SD-LW, LDM, VariBAD, RL2, MAML, PEARL)",
    long_about = "Meta-train SDVT agents and their baselines.\n\n\
        Without a subcommand, trains: `sdvt-train --preset sdvt-lw --benchmark native --out runs/NAME`.\n\
        Configuration layers: method preset < size profile < benchmark < --set key=value.\n\
        Keys are the reference implementation's argument names; see core/presets/common.toml.",
    args_conflicts_with_subcommands = true
)]
pub struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
    #[command(flatten)]
    train: train::TrainArgs,
}

#[derive(Subcommand)]
enum Command {
    /// Continue a run exactly from its newest complete checkpoint.
    Resume(resume::ResumeArgs),
    /// Evaluate a checkpoint (paper protocol, or Meta-World v3's); writes JSON, markdown and a heatmap.
    Eval(eval::EvalArgs),
    /// Write an untrained checkpoint of any shape (serving tests and benchmarks).
    Init(init::InitArgs),
    /// A Meta-World worker process (started by the trainer; frames on stdin/stdout).
    #[command(hide = true)]
    MetaworldWorker,
}

pub fn run(cli: Cli) -> anyhow::Result<()> {
    let outcome = match cli.command {
        None => train::run(cli.train),
        Some(Command::Resume(args)) => resume::run(args),
        Some(Command::Eval(args)) => eval::run(args),
        Some(Command::Init(args)) => init::run(args),
        Some(Command::MetaworldWorker) => crate::metaworld::worker::worker_main(),
    };
    crate::metaworld::ray::shutdown();
    outcome
}

// The flags of a training run, given again on resume (a doc comment here would become the
// subcommands' help text).
#[derive(Args, Clone)]
pub struct RunFlags {
    /// libtorch intra-op threads.
    #[arg(long, default_value_t = 1)]
    pub threads: i32,
    /// Device: cpu, or cuda / cuda:N.
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// No progress bar.
    #[arg(long)]
    pub no_progress: bool,
    /// Stop after this many iterations (the run can be resumed).
    #[arg(long)]
    pub max_iterations: Option<u64>,
    /// Variants per task in the periodic evaluations during training.
    #[arg(long, default_value_t = 10)]
    pub interim_eval_variants: u32,
    /// Meta-World worker processes (default: min(slots, 10), the paper's 10).
    #[arg(long)]
    pub workers: Option<usize>,
    #[command(flatten)]
    pub ray: RayFlags,
}

/// Where Meta-World's workers run: local processes, or Ray actors (docs/ray.md).
#[derive(Args, Clone, Debug)]
pub struct RayFlags {
    /// Meta-World workers as Ray actors on this cluster (HOST:PORT, auto, ray://..., or local for a
    /// new one here) instead of local processes; the learner stays in this process.
    #[arg(long)]
    pub ray_address: Option<String>,
    /// Ray: actors, each stepping its environments as one batch per call (default: as --workers).
    #[arg(long, requires = "ray_address", conflicts_with = "envs_per_actor")]
    pub env_actors: Option<usize>,
    /// Ray: environments (slots) per actor instead, so ceil(slots / M) actors.
    #[arg(long, requires = "ray_address")]
    pub envs_per_actor: Option<usize>,
    /// Ray: CPUs each actor asks for.
    #[arg(long, default_value_t = 1.0)]
    pub cpus_per_actor: f64,
}

/// The options every Meta-World pool of this command starts with: `workers` processes, or Ray
/// actors placed as `ray` says.
pub fn pool_options(workers: Option<usize>, ray: &RayFlags) -> PoolOptions {
    let placement = ray.ray_address.clone().map(|address| RayPlacement {
        address,
        actors: ray.env_actors,
        envs_per_actor: ray.envs_per_actor,
        cpus_per_actor: ray.cpus_per_actor,
    });
    PoolOptions { workers, ray: placement, ..Default::default() }
}

impl RunFlags {
    fn pool_options(&self) -> PoolOptions {
        pool_options(self.workers, &self.ray)
    }
}

fn run_options(flags: &RunFlags) -> RunOptions {
    RunOptions {
        progress: !flags.no_progress,
        interim_eval_variants: flags.interim_eval_variants,
        max_iterations: flags.max_iterations,
        final_eval: true,
        pool: flags.pool_options(),
    }
}

/// The learner of a run (MAML's or PEARL's for their presets, the SDVT family's otherwise): its
/// model on the flags' device, and `pool` or else a pool for the run's recorded benchmark.
fn build_trainer(info: &RunInfo, flags: &RunFlags, pool: Option<Box<dyn EnvPool>>) -> anyhow::Result<Box<dyn Learner>> {
    tch::set_num_threads(flags.threads);
    let pool = match pool {
        Some(pool) => pool,
        None => pool_for(&info.benchmark, info.config.num_processes, &flags.pool_options())?,
    };
    let (c, device) = (&info.config, sdvt_core::device::parse_device(&flags.device)?);
    Ok(match info.source.preset.as_str() {
        maml::PRESET => Box::new(MamlTrainer::new(MamlPolicy::new(c, info.dims, device, c.seed), pool)),
        pearl::PRESET => Box::new(PearlTrainer::new(PearlAgent::new(c, info.dims, device, c.seed), pool)),
        _ => Box::new(Trainer::new(SdvtModel::new(c, info.dims, device, c.seed), pool)),
    })
}

/// Print the final evaluation (if the run got there) and where the run's files are.
fn print_outcome(run: &RunDir, report: Option<EvalReport>) {
    if let Some(report) = report {
        println!("{}", report.markdown());
        println!("evaluation:  {}", run.root.join("eval").join("final.md").display());
        let heatmap = run.root.join("eval").join("final-composition.png");
        if heatmap.exists() {
            println!("heatmap:     {}", heatmap.display());
        }
    }
    if let Some(last) = run.complete_iterations().last() {
        println!("checkpoint:  {}", run.checkpoint_dir(*last).display());
    }
    println!("logs:        {} (metrics.jsonl, TensorBoard events)", run.root.display());
}
