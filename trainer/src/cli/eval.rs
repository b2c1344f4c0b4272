//! `sdvt-train eval CHECKPOINT`: the paper protocol or Meta-World v3's on the checkpoint's
//! recorded benchmark; writes JSON, markdown and a composition heatmap (and with `--trace`
//! every step as CSV).

use super::pool_options;
use crate::benchmark::{pool_for, recorded_num_variants};
use crate::env::TaskSet;
use crate::eval::v3::{evaluate_v3, V3Options};
use crate::eval::{evaluate, write_eval, write_trace_csv, EvalOptions, EvalSetup, EvalTable};
use crate::logging::Progress;
use crate::maml::eval::evaluate_maml;
use crate::pearl::eval::evaluate_pearl;
use clap::{Args, ValueEnum};
use sdvt_core::baselines::BaselineModel;
use sdvt_core::checkpoint;
use std::path::{Path, PathBuf};
use tch::Device;

#[derive(Args)]
pub struct EvalArgs {
    checkpoint: PathBuf,
    /// paper (all variants, n_roll x H, final-rollout success) or metaworld-v3 (adaptation
    /// episodes, then evaluation episodes that end on success).
    #[arg(long, value_enum, default_value_t = Protocol::Paper)]
    protocol: Protocol,
    /// train, test or all (default: all for paper, test for metaworld-v3).
    #[arg(long, value_enum)]
    split: Option<SplitArg>,
    /// metaworld-v3: adaptation episodes per goal.
    #[arg(long, default_value_t = 10)]
    adaptation_episodes: usize,
    /// metaworld-v3: evaluation episodes per goal (they end on success).
    #[arg(long, default_value_t = 3)]
    evaluation_episodes: usize,
    /// Meta-World worker processes (default: min(variants, 10)).
    #[arg(long)]
    workers: Option<usize>,
    #[command(flatten)]
    ray: super::RayFlags,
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
}

/// The evaluation protocols (docs/method.md, "Evaluation protocol").
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
enum Protocol {
    Paper,
    MetaworldV3,
}

impl std::fmt::Display for Protocol {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.to_possible_value().expect("no skipped variants").get_name())
    }
}

/// `--split`: one half of the benchmark's split, or both.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
enum SplitArg {
    Train,
    Test,
    All,
}

impl std::fmt::Display for SplitArg {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.to_possible_value().expect("no skipped variants").get_name())
    }
}

pub fn run(args: EvalArgs) -> anyhow::Result<()> {
    let EvalArgs {
        checkpoint,
        protocol,
        split,
        adaptation_episodes,
        evaluation_episodes,
        workers,
        ray,
        deterministic,
        seed,
        variants,
        out,
        threads,
        trace,
    } = args;
    tch::set_num_threads(threads);
    let pool_options = pool_options(workers, &ray);
    let preset = checkpoint::preset_of(&checkpoint)?;
    if checkpoint::BASELINE_PRESETS.contains(&preset.as_str()) {
        anyhow::ensure!(
            protocol == Protocol::Paper,
            "MAML and PEARL checkpoints are evaluated with --protocol paper only"
        );
        anyhow::ensure!(!trace, "--trace is for the SDVT family's checkpoints");
    }
    let (agent, info) = if checkpoint::BASELINE_PRESETS.contains(&preset.as_str()) {
        let (model, manifest, _) = BaselineModel::load(&checkpoint, Device::Cpu)?;
        (Agent::Baseline(Box::new(model)), manifest.info)
    } else {
        let loaded = checkpoint::load(&checkpoint, Device::Cpu)?;
        (Agent::Sdvt(Box::new(loaded.model)), loaded.manifest.info)
    };
    let benchmark = info.benchmark.clone();
    let split = split.unwrap_or(match protocol {
        Protocol::Paper => SplitArg::All,
        Protocol::MetaworldV3 => SplitArg::Test,
    });
    let splits: Vec<TaskSet> = match split {
        SplitArg::All => TaskSet::BOTH.to_vec(),
        SplitArg::Train => vec![TaskSet::Train],
        SplitArg::Test => vec![TaskSet::Test],
    };
    let num_variants = recorded_num_variants(&benchmark)?;
    let variants = variants.unwrap_or(num_variants);
    let task_count: usize = splits
        .iter()
        .map(|s| match s {
            TaskSet::Train => benchmark.train_tasks.len(),
            TaskSet::Test => benchmark.test_tasks.len(),
        })
        .sum();
    let progress = Progress::counter(task_count as u64, &format!("evaluating tasks ({protocol} protocol)"));
    let out = out.unwrap_or_else(|| checkpoint.parent().and_then(|p| p.parent()).unwrap_or(&checkpoint).join("eval"));
    let mode = if deterministic { "deterministic" } else { "stochastic" };
    let setup = EvalSetup {
        splits: &splits,
        variants,
        deterministic,
        seed,
        preset: info.source.preset.clone(),
        frames: info.frames,
    };
    let make_pool = |slots| pool_for(&benchmark, slots, &pool_options);
    let model = match agent {
        Agent::Baseline(model) => {
            let report = match model.as_ref() {
                BaselineModel::Maml(policy) => evaluate_maml(policy, &make_pool, &setup, &mut |_| progress.inc(1))?,
                BaselineModel::Pearl(agent) => evaluate_pearl(agent, &make_pool, &setup, &mut |_| progress.inc(1))?,
            };
            progress.finish();
            return publish_eval(&report, &out, &format!("eval-{split}-{mode}-seed{seed}"));
        }
        Agent::Sdvt(model) => model,
    };
    if protocol == Protocol::MetaworldV3 {
        anyhow::ensure!(!trace, "--trace is for the paper protocol");
        let options = V3Options { setup, adaptation_episodes, evaluation_episodes };
        let report = evaluate_v3(&model, &make_pool, &options, &mut |_| progress.inc(1))?;
        progress.finish();
        return publish_eval(&report, &out, &format!("eval-metaworld-v3-{split}-{mode}-seed{seed}"));
    }
    let options = EvalOptions { setup, trace };
    let report = evaluate(&model, &make_pool, &options, &mut |_| progress.inc(1))?;
    progress.finish();
    let stem = format!("eval-{split}-{mode}-seed{seed}");
    publish_eval(&report, &out, &stem)?;
    if trace {
        let path = out.join(format!("{stem}-trace.csv"));
        write_trace_csv(&report.trace, &path)?;
        println!("wrote {}", path.display());
    }
    Ok(())
}

/// A checkpoint's agent, by the reader its preset needs.
enum Agent {
    Sdvt(Box<sdvt_core::SdvtModel>),
    Baseline(Box<BaselineModel>),
}

/// Write an evaluation's files, then print its table and where the files are.
fn publish_eval(report: &impl EvalTable, out: &Path, stem: &str) -> anyhow::Result<()> {
    let files = write_eval(report, out, stem)?;
    println!("{}", report.markdown());
    for f in files {
        println!("wrote {}", f.display());
    }
    Ok(())
}
