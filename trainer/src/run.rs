//! The training run around the iteration: progress bar, scalars (TensorBoard and
//! metrics.jsonl), periodic checkpoints and evaluations, and the final evaluation. The loop
//! drives any [`Learner`]: the SDVT family's [`Trainer`], MAML's [`MamlTrainer`] or PEARL's
//! [`PearlTrainer`].

use crate::benchmark::pool_for;
use crate::env::TaskSet;
use crate::eval::{evaluate, write_eval, EvalOptions, EvalReport, EvalSetup, TaskResult};
use crate::logging::{EventWriter, MetricsLog, Progress};
use crate::maml::eval::evaluate_maml;
use crate::maml::MamlTrainer;
use crate::metaworld::PoolOptions;
use crate::pearl::eval::evaluate_pearl;
use crate::pearl::PearlTrainer;
use crate::run_dir::{Persist, RunDir, RunInfo};
use crate::train::{IterationStats, Trainer};
use sdvt_core::Config;
use std::path::PathBuf;
use std::time::Instant;

/// What one iteration reports to the loop: its scalars, and the mean return and final success
/// shown on the progress bar.
pub struct IterationSummary {
    pub scalars: Vec<(String, f64)>,
    pub mean_return: f64,
    pub final_success: f64,
}

/// The [`Learner`] methods every trainer answers the same way: its configuration (in the named
/// model field), its counters, sizes and pool's variants, and saving and restoring through its
/// [`Persist`] implementation.
macro_rules! learner_counters {
    ($trainer:ident, $model:ident) => {
        fn config(&self) -> &Config {
            &self.$model.config
        }
        fn counters(&self) -> (u64, u64, f64) {
            Persist::saved_progress(self)
        }
        fn set_wall_time_s(&mut self, seconds: f64) {
            self.state.wall_time_s = seconds;
        }
        fn frames_per_iteration(&self) -> u64 {
            $trainer::frames_per_iteration(self)
        }
        fn total_iterations(&self) -> u64 {
            $trainer::total_iterations(self)
        }
        fn num_variants(&self) -> u32 {
            self.envs.benchmark().num_variants
        }
        fn save(&self, run: &RunDir, info: &RunInfo) -> anyhow::Result<PathBuf> {
            run.save(self, info)
        }
        fn restore(&mut self, run: &RunDir) -> anyhow::Result<u64> {
            run.restore(self)
        }
    };
}

/// Builds an environment pool with this many slots.
pub type MakePool<'a> = dyn Fn(usize) -> anyhow::Result<Box<dyn crate::env::EnvPool>> + 'a;

/// A meta-learner as the run loop sees it.
pub trait Learner {
    fn config(&self) -> &Config;
    /// Iterations done, frames done, and wall seconds so far (all runs of it together).
    fn counters(&self) -> (u64, u64, f64);
    fn set_wall_time_s(&mut self, seconds: f64);
    fn frames_per_iteration(&self) -> u64;
    fn total_iterations(&self) -> u64;
    /// Variants per task of its benchmark (the final evaluation uses all).
    fn num_variants(&self) -> u32;
    fn run_iteration(&mut self) -> anyhow::Result<IterationSummary>;
    /// The paper protocol on pools from `make_pool(slots)`.
    fn evaluate(
        &self,
        setup: &EvalSetup,
        make_pool: &MakePool,
        on_task: &mut dyn FnMut(&TaskResult),
    ) -> anyhow::Result<EvalReport>;
    fn save(&self, run: &RunDir, info: &RunInfo) -> anyhow::Result<PathBuf>;
    /// Continue from the run's newest complete iteration; returns it.
    fn restore(&mut self, run: &RunDir) -> anyhow::Result<u64>;
}

impl Learner for PearlTrainer {
    learner_counters!(PearlTrainer, agent);
    fn run_iteration(&mut self) -> anyhow::Result<IterationSummary> {
        let stats = self.iteration()?;
        Ok(IterationSummary {
            scalars: stats.scalars(),
            mean_return: stats.posterior_return,
            final_success: stats.posterior_success,
        })
    }
    fn evaluate(
        &self,
        setup: &EvalSetup,
        make_pool: &MakePool,
        on_task: &mut dyn FnMut(&TaskResult),
    ) -> anyhow::Result<EvalReport> {
        evaluate_pearl(&self.agent, make_pool, setup, on_task)
    }
}

/// The evaluations during and after training: both splits, `variants` per task, stochastic
/// actions, session seed index 0.
fn eval_setup(info: &RunInfo, variants: u32, frames: u64) -> EvalSetup<'static> {
    EvalSetup {
        splits: &TaskSet::BOTH,
        variants,
        deterministic: false,
        seed: 0,
        preset: info.source.preset.clone(),
        frames,
    }
}

impl Learner for Trainer {
    learner_counters!(Trainer, model);
    fn run_iteration(&mut self) -> anyhow::Result<IterationSummary> {
        let stats = self.iteration()?;
        Ok(IterationSummary {
            scalars: iteration_scalars(&stats),
            mean_return: stats.mean_return,
            final_success: stats.final_success,
        })
    }
    fn evaluate(
        &self,
        setup: &EvalSetup,
        make_pool: &MakePool,
        on_task: &mut dyn FnMut(&TaskResult),
    ) -> anyhow::Result<EvalReport> {
        let options = EvalOptions { setup: setup.clone(), trace: false };
        evaluate(&self.model, make_pool, &options, on_task)
    }
}

impl Learner for MamlTrainer {
    learner_counters!(MamlTrainer, policy);
    fn run_iteration(&mut self) -> anyhow::Result<IterationSummary> {
        let stats = self.iteration()?;
        Ok(IterationSummary {
            scalars: stats.scalars(),
            mean_return: stats.post_return,
            final_success: stats.post_success,
        })
    }
    fn evaluate(
        &self,
        setup: &EvalSetup,
        make_pool: &MakePool,
        on_task: &mut dyn FnMut(&TaskResult),
    ) -> anyhow::Result<EvalReport> {
        evaluate_maml(&self.policy, make_pool, setup, on_task)
    }
}

pub struct RunOptions {
    pub progress: bool,
    /// Variants per task in the periodic evaluations (the final one uses all).
    pub interim_eval_variants: u32,
    /// Stop after this many iterations in this invocation (tests, budgets); None = to the end.
    pub max_iterations: Option<u64>,
    /// Evaluate at the end (train and test splits, all variants).
    pub final_eval: bool,
    /// Where the evaluations' Meta-World workers run (the training pool is the learner's own).
    pub pool: PoolOptions,
}

fn iteration_scalars(stats: &IterationStats) -> Vec<(String, f64)> {
    let mut out = vec![
        ("train/mean_return".to_string(), stats.mean_return),
        ("train/final_success".to_string(), stats.final_success),
        ("train/virtual".to_string(), if stats.is_virtual { 1.0 } else { 0.0 }),
        ("train/virtual_ratio".to_string(), stats.virtual_ratio),
        ("time/collect_s".to_string(), stats.collect_s),
        ("time/ppo_s".to_string(), stats.ppo_s),
        ("time/vae_s".to_string(), stats.vae_s),
    ];
    if stats.updated {
        out.push(("policy/value_loss".into(), stats.ppo.value_loss));
        out.push(("policy/action_loss".into(), stats.ppo.action_loss));
        out.push(("policy/entropy".into(), stats.ppo.entropy));
        out.push(("policy/clip_fraction".into(), stats.ppo.clip_fraction));
        out.extend(stats.vae.iter().map(|(k, v)| (k.clone(), *v)));
    }
    out
}

fn eval_scalars(report: &EvalReport) -> Vec<(String, f64)> {
    let mut out = Vec::new();
    for (split, s) in &report.split_means {
        out.push((format!("eval/{split}_final_success"), s.final_success));
        out.push((format!("eval/{split}_mean_success"), s.mean_success));
        out.push((format!("eval/{split}_mean_return"), s.mean_return));
    }
    out
}

pub fn run_training(
    learner: &mut dyn Learner,
    run: &RunDir,
    info: &RunInfo,
    options: &RunOptions,
) -> anyhow::Result<Option<EvalReport>> {
    let c = learner.config().clone();
    let total = learner.total_iterations();
    let make_pool = |slots| pool_for(&info.benchmark, slots, &options.pool);
    let mut events = EventWriter::create(&run.root)?;
    let mut metrics = MetricsLog::open(&run.root)?;
    metrics.forget_after(learner.counters().0)?;
    let (_, frames_before, wall_before) = learner.counters();
    let progress = Progress::new(total * learner.frames_per_iteration(), frames_before, options.progress);
    let started = Instant::now();
    let mut done_here = 0;
    while learner.counters().0 < total && options.max_iterations.is_none_or(|m| done_here < m) {
        let summary = learner.run_iteration()?;
        done_here += 1;
        learner.set_wall_time_s(wall_before + started.elapsed().as_secs_f64());
        let (iteration, frames, wall_time_s) = learner.counters();
        let mut scalars = summary.scalars;
        let finished = iteration == total;
        // An interval of 0 never fires: iterations here start at 1.
        if iteration.is_multiple_of(c.eval_interval as u64) && !finished {
            let setup = eval_setup(info, options.interim_eval_variants, frames);
            let report = learner.evaluate(&setup, &make_pool, &mut |_| {})?;
            scalars.extend(eval_scalars(&report));
        }
        let pairs: Vec<(&str, f64)> = scalars.iter().map(|(k, v)| (k.as_str(), *v)).collect();
        events.scalars(frames as i64, &pairs)?;
        let mut record = serde_json::Map::new();
        record.insert("iteration".into(), iteration.into());
        record.insert("frames".into(), frames.into());
        record.insert("wall_time_s".into(), wall_time_s.into());
        for (k, v) in &scalars {
            record.insert(k.clone(), (*v).into());
        }
        metrics.append(&serde_json::Value::Object(record))?;
        progress.update(frames, Some(summary.mean_return), Some(summary.final_success));
        let stopping = options.max_iterations.is_some_and(|m| done_here == m);
        // A run stopped early (--max-iterations) is saved too, so that it can be resumed.
        if finished || stopping || iteration.is_multiple_of(c.save_interval as u64) {
            learner.save(run, info)?;
        }
    }
    progress.finish();
    if learner.counters().0 < total || !options.final_eval {
        return Ok(None);
    }
    let eval_progress = Progress::counter(
        (info.benchmark.train_tasks.len() + info.benchmark.test_tasks.len()) as u64,
        "final evaluation (tasks)",
    );
    let setup = eval_setup(info, learner.num_variants(), learner.counters().1);
    let report = learner.evaluate(&setup, &make_pool, &mut |_| eval_progress.inc(1))?;
    eval_progress.finish();
    events.scalars(
        learner.counters().1 as i64,
        &eval_scalars(&report).iter().map(|(k, v)| (k.as_str(), *v)).collect::<Vec<_>>(),
    )?;
    write_eval(&report, &run.root.join("eval"), "final")?;
    Ok(Some(report))
}
