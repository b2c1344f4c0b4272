//! The training run around the iteration: progress bar, scalars (TensorBoard and
//! metrics.jsonl), periodic checkpoints and evaluations, and the final evaluation.

use crate::benchmark::pool_for;
use crate::env::TaskSet;
use crate::eval::{evaluate, write_eval, EvalOptions, EvalReport, EvalSetup, TaskResult};
use crate::logging::{EventWriter, MetricsLog, Progress};
use crate::run_dir::{RunDir, RunInfo};
use crate::train::{IterationStats, Trainer};
use std::time::Instant;

pub struct RunOptions {
    pub progress: bool,
    /// Variants per task in the periodic evaluations (the final one uses all).
    pub interim_eval_variants: u32,
    /// Stop after this many iterations in this invocation (tests, budgets); None = to the end.
    pub max_iterations: Option<u64>,
    /// Evaluate at the end (train and test splits, all variants).
    pub final_eval: bool,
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

/// The evaluations during and after training: both splits, `variants` per task, stochastic
/// actions, session seed index 0.
fn evaluate_run(
    trainer: &Trainer,
    info: &RunInfo,
    variants: u32,
    on_task: &mut dyn FnMut(&TaskResult),
) -> anyhow::Result<EvalReport> {
    let setup = EvalSetup {
        splits: &TaskSet::BOTH,
        variants,
        deterministic: false,
        seed: 0,
        preset: info.source.preset.clone(),
        frames: trainer.state.frames,
    };
    let make_pool = |slots| pool_for(&info.benchmark, slots);
    evaluate(&trainer.model, &make_pool, &EvalOptions { setup, trace: false }, on_task)
}

pub fn run_training(
    trainer: &mut Trainer,
    run: &RunDir,
    info: &RunInfo,
    options: &RunOptions,
) -> anyhow::Result<Option<EvalReport>> {
    let c = trainer.model.config.clone();
    let total = trainer.total_iterations();
    let mut events = EventWriter::create(&run.root)?;
    let mut metrics = MetricsLog::open(&run.root)?;
    let progress = Progress::new(total * trainer.frames_per_iteration(), trainer.state.frames, options.progress);
    let started = Instant::now();
    let wall_before = trainer.state.wall_time_s;
    let mut done_here = 0;
    while trainer.state.iteration < total && options.max_iterations.is_none_or(|m| done_here < m) {
        let stats = trainer.iteration()?;
        done_here += 1;
        trainer.state.wall_time_s = wall_before + started.elapsed().as_secs_f64();
        let step = trainer.state.frames as i64;
        let mut scalars = iteration_scalars(&stats);
        let iteration = trainer.state.iteration;
        let finished = iteration == total;
        // An interval of 0 never fires: iterations here start at 1.
        if iteration.is_multiple_of(c.eval_interval as u64) && !finished {
            let report = evaluate_run(trainer, info, options.interim_eval_variants, &mut |_| {})?;
            scalars.extend(eval_scalars(&report));
        }
        let pairs: Vec<(&str, f64)> = scalars.iter().map(|(k, v)| (k.as_str(), *v)).collect();
        events.scalars(step, &pairs)?;
        let mut record = serde_json::Map::new();
        record.insert("iteration".into(), iteration.into());
        record.insert("frames".into(), trainer.state.frames.into());
        record.insert("wall_time_s".into(), trainer.state.wall_time_s.into());
        for (k, v) in &scalars {
            record.insert(k.clone(), (*v).into());
        }
        metrics.append(&serde_json::Value::Object(record))?;
        progress.update(trainer.state.frames, Some(stats.mean_return), Some(stats.final_success));
        let stopping = options.max_iterations.is_some_and(|m| done_here == m);
        // A run stopped early (--max-iterations) is saved too, so that it can be resumed.
        if finished || stopping || iteration.is_multiple_of(c.save_interval as u64) {
            run.save(trainer, info)?;
        }
    }
    progress.finish();
    if trainer.state.iteration < total || !options.final_eval {
        return Ok(None);
    }
    let eval_progress = Progress::counter(
        (info.benchmark.train_tasks.len() + info.benchmark.test_tasks.len()) as u64,
        "final evaluation (tasks)",
    );
    let variants = trainer.envs.benchmark().num_variants;
    let report = evaluate_run(trainer, info, variants, &mut |_| eval_progress.inc(1))?;
    eval_progress.finish();
    events.scalars(
        trainer.state.frames as i64,
        &eval_scalars(&report).iter().map(|(k, v)| (k.as_str(), *v)).collect::<Vec<_>>(),
    )?;
    write_eval(&report, &run.root.join("eval"), "final")?;
    Ok(Some(report))
}
