//! `sdvt-train init`: an untrained checkpoint of any shape and preset (MAML and PEARL included),
//! for serving tests and benchmarks.

use crate::benchmark::default_spec;
use anyhow::Context;
use clap::Args;
use sdvt_core::checkpoint::{self, BenchmarkRecord, CheckpointInfo};
use sdvt_core::config::{BenchmarkName, Config};
use sdvt_core::maml::{self, MamlPolicy};
use sdvt_core::pearl::{self, PearlAgent};
use sdvt_core::{Dims, SdvtModel};
use std::path::PathBuf;
use tch::Device;

#[derive(Args)]
pub struct InitArgs {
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
}

pub fn run(args: InitArgs) -> anyhow::Result<()> {
    let InitArgs { obs_dim, action_dim, preset, profile, benchmark, overrides, out } = args;
    // N_train decides K for SDVT and SD: the benchmark's own split says it.
    let name: BenchmarkName = benchmark.parse().with_context(|| format!("--benchmark {benchmark}"))?;
    let (config, source) = Config::resolve(&preset, Some(&profile), &default_spec(&name)?, &overrides)?;
    anyhow::ensure!(obs_dim > 0 && action_dim > 0, "--obs-dim and --action-dim must be positive");
    let dims = Dims { obs_dim, action_dim };
    let info = CheckpointInfo {
        source,
        benchmark: BenchmarkRecord { name: benchmark, seed: config.seed, ..Default::default() },
        frames: 0,
        wall_time_s: 0.0,
        git_commit: crate::run_dir::git_commit(),
    };
    let sha = match preset.as_str() {
        maml::PRESET => maml::save_checkpoint(&MamlPolicy::new(&config, dims, Device::Cpu, config.seed), &info, &out)?,
        pearl::PRESET => {
            pearl::save_checkpoint(&PearlAgent::new(&config, dims, Device::Cpu, config.seed), &info, &out)?
        }
        _ => checkpoint::save(&SdvtModel::new(&config, dims, Device::Cpu, config.seed), &info, &out)?,
    };
    println!("wrote untrained {preset} ({profile}) checkpoint {} (sha256 {sha})", out.display());
    Ok(())
}
