//! Evaluation under the paper's protocol (its section 5.1, "Evaluation metric"): every task of a split x its
//! variants, one meta-episode of n_roll rollouts of H steps each from the prior belief, no early
//! termination, stochastic actions unless `deterministic`. Per task, averaged over variants:
//! SF (success of the last rollout, what the paper reports), S (mean rollout success), R (mean
//! rollout return), RF (last rollout's return), and the terminal omega (composition heatmap).
//! Agents are seeded with `session_seed(benchmark seed, task, variant, seed)`, as the server and
//! the Python client do, so the same checkpoint and seed give the same episodes everywhere.
//!
//! Meta-World v3's own protocol is in [`v3`]; both reports share their header and are written
//! as JSON, markdown and a composition heatmap by [`write_eval`].

pub mod v3;

use crate::env::{Benchmark, EnvPool, TaskInstance, TaskSet};
use crate::rollout::{MetaEpisodes, RolloutTally, Transition};
use sdvt_core::baselines::{self, BaselineActor, BaselineContext};
use sdvt_core::noise::session_seed;
use sdvt_core::protocol::{AgentState, StepRequest};
use sdvt_core::SdvtModel;
use serde::{Deserialize, Serialize};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

pub const PAPER_PROTOCOL: &str =
    "paper (section 5.1 of the SDVT paper: all variants, n_roll x H steps, no early termination, final-rollout success)";

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeResult {
    pub variant: u32,
    pub rollout_returns: Vec<f64>,
    pub rollout_success: Vec<bool>,
    /// omega after the last transition.
    pub final_omega: Vec<f32>,
}

#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Scores {
    /// Success of the final rollout (the paper's SF).
    pub final_success: f64,
    /// Mean success over rollouts (S).
    pub mean_success: f64,
    /// Mean return per rollout (R).
    pub mean_return: f64,
    /// Return of the final rollout (RF).
    pub final_return: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TaskResult {
    pub task: String,
    pub split: TaskSet,
    pub scores: Scores,
    /// Terminal omega averaged over variants.
    pub composition: Vec<f64>,
    pub episodes: Vec<EpisodeResult>,
}

/// What every evaluation report names first: the protocol, benchmark, agent and frame budget
/// that produced it (flattened into the report's JSON).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ReportHeader {
    pub protocol: String,
    pub benchmark: String,
    pub benchmark_seed: u64,
    pub versions: std::collections::BTreeMap<String, String>,
    pub preset: String,
    pub frames: u64,
    pub deterministic: bool,
    pub seed: u64,
    pub max_episode_steps: usize,
}

impl ReportHeader {
    pub fn new(
        protocol: &str,
        benchmark: &sdvt_core::checkpoint::BenchmarkRecord,
        setup: &EvalSetup,
        max_episode_steps: usize,
    ) -> Self {
        Self {
            protocol: protocol.into(),
            benchmark: benchmark.name.clone(),
            benchmark_seed: benchmark.seed,
            versions: benchmark.versions.clone(),
            preset: setup.preset.clone(),
            frames: setup.frames,
            deterministic: setup.deterministic,
            seed: setup.seed,
            max_episode_steps,
        }
    }

    /// The report's first markdown line.
    pub fn title(&self) -> String {
        format!(
            "Evaluation of a {} agent after {} frames on {} (seed {}).",
            self.preset, self.frames, self.benchmark, self.benchmark_seed
        )
    }

    pub fn actions(&self) -> &'static str {
        if self.deterministic {
            "deterministic"
        } else {
            "stochastic"
        }
    }

    /// The title of the report's composition heatmap; `protocol_note` names a protocol other
    /// than the paper's.
    pub fn heatmap_title(&self, protocol_note: &str) -> String {
        format!("terminal omega per task{protocol_note}, {} after {} frames", self.preset, self.frames)
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalReport {
    #[serde(flatten)]
    pub header: ReportHeader,
    pub max_rollouts_per_task: usize,
    pub tasks: Vec<TaskResult>,
    /// Means over the tasks of each split.
    pub split_means: Vec<(TaskSet, Scores)>,
    /// Every step, when [`EvalOptions::trace`] asked for it (written apart, as CSV).
    #[serde(skip)]
    pub trace: Vec<TraceStep>,
}

/// What both protocols are asked: which tasks and variants, how the agents act and are seeded,
/// and which agent the report names.
#[derive(Clone)]
pub struct EvalSetup<'a> {
    pub splits: &'a [TaskSet],
    /// Variants per task, one pool slot each.
    pub variants: u32,
    pub deterministic: bool,
    /// The meta-episode index in every agent's session seed.
    pub seed: u64,
    pub preset: String,
    pub frames: u64,
}

/// The paper protocol's options.
pub struct EvalOptions<'a> {
    pub setup: EvalSetup<'a>,
    /// Keep every step in [`EvalReport::trace`].
    pub trace: bool,
}

/// One environment step of an evaluation, for looking at what a policy does.
#[derive(Debug, Clone, PartialEq)]
pub struct TraceStep {
    pub task: String,
    pub variant: u32,
    pub rollout: usize,
    /// Step within the rollout, 0..H.
    pub step: usize,
    /// The observation acted on (what the policy saw, oracle features included).
    pub obs: Vec<f32>,
    /// The sampled action before clipping.
    pub action: Vec<f32>,
    pub reward: f32,
    pub success: bool,
}

/// The trace rows of one environment step of `task`'s variants (slot v is variant v).
fn trace_steps<'a>(task: &'a str, tr: &'a Transition, horizon: usize) -> impl Iterator<Item = TraceStep> + 'a {
    let slots = tr.env_rewards.len();
    let (state_dim, action_dim) = (tr.prev_states.len() / slots, tr.actions.len() / slots);
    (0..slots).map(move |i| TraceStep {
        task: task.to_string(),
        variant: i as u32,
        rollout: tr.t / horizon,
        step: tr.t % horizon,
        // The states carry the rollout-end flag as their last column: not part of the observation.
        obs: tr.prev_states[i * state_dim..(i + 1) * state_dim - 1].to_vec(),
        action: tr.actions[i * action_dim..(i + 1) * action_dim].to_vec(),
        reward: tr.env_rewards[i],
        success: tr.success[i],
    })
}

pub(crate) fn mean(values: impl Iterator<Item = f64>) -> f64 {
    let (sum, n) = values.fold((0.0, 0usize), |(s, n), v| (s + v, n + 1));
    if n == 0 {
        0.0
    } else {
        sum / n as f64
    }
}

fn scores_of(episodes: &[EpisodeResult]) -> Scores {
    let flag = |b: bool| if b { 1.0 } else { 0.0 };
    Scores {
        final_success: mean(episodes.iter().map(|e| flag(*e.rollout_success.last().unwrap_or(&false)))),
        mean_success: mean(episodes.iter().map(|e| mean(e.rollout_success.iter().map(|&s| flag(s))))),
        mean_return: mean(episodes.iter().map(|e| mean(e.rollout_returns.iter().copied()))),
        final_return: mean(episodes.iter().map(|e| *e.rollout_returns.last().unwrap_or(&0.0))),
    }
}

/// The means of the tasks' scores (a split's row of the report).
fn split_scores(tasks: &[TaskResult]) -> Scores {
    let avg = |f: fn(&Scores) -> f64| mean(tasks.iter().map(|t| f(&t.scores)));
    Scores {
        final_success: avg(|s| s.final_success),
        mean_success: avg(|s| s.mean_success),
        mean_return: avg(|s| s.mean_return),
        final_return: avg(|s| s.final_return),
    }
}

/// The pool an evaluation runs on, one slot per variant, and its benchmark.
fn open_pool(
    make_pool: &dyn Fn(usize) -> anyhow::Result<Box<dyn EnvPool>>,
    setup: &EvalSetup,
) -> anyhow::Result<(Box<dyn EnvPool>, Benchmark)> {
    let pool = make_pool(setup.variants as usize)?;
    let benchmark = pool.benchmark().clone();
    anyhow::ensure!(
        setup.variants >= 1 && setup.variants <= benchmark.num_variants,
        "--variants must be in 1..={}",
        benchmark.num_variants
    );
    Ok((pool, benchmark))
}

/// Gives slot v variant v of `task` and returns a fresh agent per variant, seeded with
/// `session_seed(benchmark seed, task name, variant, setup.seed)`.
fn agents_for_task(
    model: &SdvtModel,
    pool: &mut dyn EnvPool,
    task: usize,
    setup: &EvalSetup,
) -> anyhow::Result<Vec<AgentState>> {
    let (seed, name) = (pool.benchmark().record.seed, pool.benchmark().task_names()[task].clone());
    (0..setup.variants)
        .map(|variant| {
            pool.set_task(variant as usize, TaskInstance { task, variant })?;
            Ok(AgentState::new(model, session_seed(seed, &name, variant, setup.seed), setup.deterministic))
        })
        .collect()
}

/// Evaluate `model` on the splits; `make_pool(slots)` builds an environment pool with one slot
/// per variant. `on_task` is called after each task (progress).
pub fn evaluate(
    model: &SdvtModel,
    make_pool: &dyn Fn(usize) -> anyhow::Result<Box<dyn EnvPool>>,
    options: &EvalOptions,
    on_task: &mut dyn FnMut(&TaskResult),
) -> anyhow::Result<EvalReport> {
    let setup = &options.setup;
    let (mut pool, benchmark) = open_pool(make_pool, setup)?;
    let names = benchmark.task_names();
    let c = &model.config;
    let mut tasks = Vec::new();
    let mut split_means = Vec::new();
    let mut trace = Vec::new();
    for &split in setup.splits {
        let first = tasks.len();
        for task in benchmark.split_indices(split) {
            let mut agents = agents_for_task(model, pool.as_mut(), task, setup)?;
            let (h, n) = (c.max_episode_steps, setup.variants as usize);
            let mut episodes =
                MetaEpisodes::start(model, pool.as_mut(), &mut agents, h, c.max_rollouts_per_task, false)?;
            let mut tally = RolloutTally::new(n);
            while !episodes.done() {
                let tr = episodes.env_step()?;
                tally.observe(&tr);
                if options.trace {
                    trace.extend(trace_steps(&names[task], &tr, h));
                }
                episodes.encode(&tr.env_rewards)?;
            }
            let final_omega: Vec<Vec<f32>> = episodes.outcomes().iter().map(|o| o.belief.omega.clone()).collect();
            let episodes: Vec<EpisodeResult> = (0..n)
                .map(|i| EpisodeResult {
                    variant: i as u32,
                    rollout_returns: tally.returns[i].clone(),
                    rollout_success: tally.success[i].clone(),
                    final_omega: final_omega[i].clone(),
                })
                .collect();
            let k = model.encoder.num_subtasks;
            let composition = (0..k).map(|j| mean(episodes.iter().map(|e| e.final_omega[j] as f64))).collect();
            let result =
                TaskResult { task: names[task].clone(), split, scores: scores_of(&episodes), composition, episodes };
            on_task(&result);
            tasks.push(result);
        }
        split_means.push((split, split_scores(&tasks[first..])));
    }
    Ok(EvalReport {
        header: ReportHeader::new(PAPER_PROTOCOL, &benchmark.record, setup, c.max_episode_steps),
        max_rollouts_per_task: c.max_rollouts_per_task,
        tasks,
        split_means,
        trace,
    })
}

/// One task's meta-episodes of a MAML or PEARL agent, one per variant (job v is variant v in
/// slot v, `seeds[v]` its session seed), stepped through `sdvt_core::baselines::step` exactly
/// as a server session steps it. Every rollout starts with `set_task` and a reset of every
/// slot, as the trainer's collection does.
fn play_baseline(
    actor: &dyn BaselineActor,
    pool: &mut dyn EnvPool,
    jobs: &[TaskInstance],
    seeds: &[u64],
    deterministic: bool,
    config: &sdvt_core::Config,
) -> anyhow::Result<Vec<EpisodeResult>> {
    let (obs_dim, action_dim) = (pool.benchmark().obs_dim, pool.benchmark().action_dim);
    let (slots, horizon, rollouts) = (jobs.len(), config.max_episode_steps, config.max_rollouts_per_task);
    let mut agents: Vec<_> = seeds.iter().map(|&seed| baselines::new_agent(actor, seed, deterministic)).collect();
    let mut episodes: Vec<EpisodeResult> = (0..slots)
        .map(|v| EpisodeResult {
            variant: v as u32,
            rollout_returns: Vec::new(),
            rollout_success: Vec::new(),
            final_omega: Vec::new(),
        })
        .collect();
    let (mut obs, mut next_obs) = (vec![0.0f32; slots * obs_dim], vec![0.0f32; slots * obs_dim]);
    let (mut rewards, mut success) = (vec![0.0f32; slots], vec![false; slots]);
    let mut actions = vec![0.0f32; slots * action_dim];
    let act = |slot: usize, request: StepRequest, agents: &mut [(AgentState, BaselineContext)], actions: &mut [f32]| {
        let (agent, context) = &mut agents[slot];
        let outcome =
            baselines::step(actor, agent, context, &request).map_err(|e| anyhow::anyhow!("slot {slot}: {e}"))?;
        if let Some(clipped) = outcome.action_clipped {
            actions[slot * action_dim..(slot + 1) * action_dim].copy_from_slice(&clipped);
        }
        anyhow::Ok(())
    };
    let mut last = vec![(0.0f32, Vec::new()); slots];
    for k in 0..rollouts {
        for (slot, &job) in jobs.iter().enumerate() {
            pool.set_task(slot, job)?;
        }
        pool.reset_all(&mut obs)?;
        for slot in 0..slots {
            let s = &obs[slot * obs_dim..(slot + 1) * obs_dim];
            let request = match k {
                0 => StepRequest::First { obs: s },
                _ => StepRequest::RolloutEnd { obs: s, reward: last[slot].0, terminal_obs: &last[slot].1 },
            };
            act(slot, request, &mut agents, &mut actions)?;
            episodes[slot].rollout_returns.push(0.0);
            episodes[slot].rollout_success.push(false);
        }
        for t in 0..horizon {
            pool.step(&actions, &mut next_obs, &mut rewards, &mut success)?;
            for slot in 0..slots {
                let episode = &mut episodes[slot];
                *episode.rollout_returns.last_mut().expect("a rollout") += rewards[slot] as f64;
                *episode.rollout_success.last_mut().expect("a rollout") |= success[slot];
                let s = &next_obs[slot * obs_dim..(slot + 1) * obs_dim];
                if t + 1 < horizon {
                    act(slot, StepRequest::Ordinary { obs: s, reward: rewards[slot] }, &mut agents, &mut actions)?;
                } else {
                    last[slot] = (rewards[slot], s.to_vec());
                }
            }
            std::mem::swap(&mut obs, &mut next_obs);
        }
    }
    for (slot, (reward, terminal)) in last.iter().enumerate() {
        act(slot, StepRequest::Final { reward: *reward, terminal_obs: terminal }, &mut agents, &mut actions)?;
    }
    Ok(episodes)
}

/// The paper protocol's report for an agent without subtasks (MAML, PEARL), its protocol line
/// naming how the agent adapts (`adaptation`): every task of the splits, its variants'
/// meta-episodes played by [`play_baseline`] with agents seeded like every agent
/// (`session_seed`).
pub fn evaluate_baseline(
    actor: &dyn BaselineActor,
    make_pool: &dyn Fn(usize) -> anyhow::Result<Box<dyn EnvPool>>,
    setup: &EvalSetup,
    adaptation: &str,
    config: &sdvt_core::Config,
    on_task: &mut dyn FnMut(&TaskResult),
) -> anyhow::Result<EvalReport> {
    let (mut pool, benchmark) = open_pool(make_pool, setup)?;
    let names = benchmark.task_names();
    let (mut tasks, mut split_means) = (Vec::new(), Vec::new());
    for &split in setup.splits {
        let first = tasks.len();
        for task in benchmark.split_indices(split) {
            let jobs: Vec<TaskInstance> = (0..setup.variants).map(|variant| TaskInstance { task, variant }).collect();
            let seeds: Vec<u64> =
                (0..setup.variants).map(|v| session_seed(benchmark.record.seed, &names[task], v, setup.seed)).collect();
            let episodes = play_baseline(actor, pool.as_mut(), &jobs, &seeds, setup.deterministic, config)?;
            let scores = scores_of(&episodes);
            let result = TaskResult { task: names[task].clone(), split, scores, composition: Vec::new(), episodes };
            on_task(&result);
            tasks.push(result);
        }
        split_means.push((split, split_scores(&tasks[first..])));
    }
    Ok(EvalReport {
        header: ReportHeader::new(
            &format!("{PAPER_PROTOCOL}; {adaptation}"),
            &benchmark.record,
            setup,
            config.max_episode_steps,
        ),
        max_rollouts_per_task: config.max_rollouts_per_task,
        tasks,
        split_means,
        trace: Vec::new(),
    })
}

/// What an evaluation report gives its files: a markdown table, heatmap rows and a title.
pub trait EvalTable: serde::Serialize {
    fn markdown(&self) -> String;
    /// Row labels, terminal omega per row, and how many leading rows are train tasks.
    fn composition_rows(&self) -> (Vec<String>, Vec<Vec<f64>>, usize);
    fn heatmap_title(&self) -> String;
}

impl EvalTable for EvalReport {
    fn markdown(&self) -> String {
        EvalReport::markdown(self)
    }

    fn composition_rows(&self) -> (Vec<String>, Vec<Vec<f64>>, usize) {
        composition_rows(self.tasks.iter().map(|t| (&t.task, t.split, &t.composition)))
    }

    fn heatmap_title(&self) -> String {
        self.header.heatmap_title("")
    }
}

/// Heatmap rows of (task, split, terminal omega) triples, train tasks first.
pub fn composition_rows<'a>(
    tasks: impl Iterator<Item = (&'a String, TaskSet, &'a Vec<f64>)>,
) -> (Vec<String>, Vec<Vec<f64>>, usize) {
    let (mut names, mut values, mut train) = (Vec::new(), Vec::new(), 0);
    for (task, split, composition) in tasks {
        names.push(format!("{task} ({split})"));
        values.push(composition.clone());
        train += usize::from(split == TaskSet::Train);
    }
    (names, values, train)
}

/// Write an evaluation's JSON, markdown table and composition heatmap into `dir`.
pub fn write_eval(report: &impl EvalTable, dir: &Path, stem: &str) -> anyhow::Result<Vec<PathBuf>> {
    std::fs::create_dir_all(dir)?;
    let json = dir.join(format!("{stem}.json"));
    let md = dir.join(format!("{stem}.md"));
    let png = dir.join(format!("{stem}-composition.png"));
    std::fs::write(&json, serde_json::to_vec_pretty(report)?)?;
    std::fs::write(&md, report.markdown())?;
    let (names, values, train_count) = report.composition_rows();
    // MAML has no subtasks, so no composition to draw.
    if values.iter().all(Vec::is_empty) {
        return Ok(vec![json, md]);
    }
    crate::plots::composition_heatmap(&png, &report.heatmap_title(), &names, &values, train_count)?;
    Ok(vec![json, md, png])
}

/// Writes `steps` as CSV, one row per step: task, variant, rollout, step, obs_0.., action_0..,
/// reward, success (0/1). pandas reads it with `pd.read_csv(path)`.
pub fn write_trace_csv(steps: &[TraceStep], path: &std::path::Path) -> anyhow::Result<()> {
    let mut out = csv::Writer::from_path(path)?;
    let (obs_dim, action_dim) = steps.first().map_or((0, 0), |s| (s.obs.len(), s.action.len()));
    let mut header: Vec<String> = ["task", "variant", "rollout", "step"].map(String::from).into();
    header.extend((0..obs_dim).map(|j| format!("obs_{j}")));
    header.extend((0..action_dim).map(|j| format!("action_{j}")));
    header.extend(["reward", "success"].map(String::from));
    out.write_record(&header)?;
    for s in steps {
        let mut row = vec![s.task.clone(), s.variant.to_string(), s.rollout.to_string(), s.step.to_string()];
        row.extend(s.obs.iter().chain(&s.action).map(f32::to_string));
        row.extend([s.reward.to_string(), u8::from(s.success).to_string()]);
        out.write_record(&row)?;
    }
    out.flush()?;
    Ok(())
}

impl EvalReport {
    /// The results as a markdown table (per task SF, S, R, RF; split means), with a header that
    /// says which protocol, benchmark and frame budget produced them.
    pub fn markdown(&self) -> String {
        let h = &self.header;
        let mut out = String::new();
        let _ = writeln!(out, "{}", h.title());
        let _ = writeln!(
            out,
            "Protocol: {}; {} rollouts x {} steps; {} actions; session seed index {}.",
            h.protocol,
            self.max_rollouts_per_task,
            h.max_episode_steps,
            h.actions(),
            h.seed
        );
        if !h.versions.is_empty() {
            let versions: Vec<String> = h.versions.iter().map(|(k, v)| format!("{k} {v}")).collect();
            let _ = writeln!(out, "Versions: {}.", versions.join(", "));
        }
        let _ = writeln!(
            out,
            "\n| task | split | SF (final success) | S (mean success) | R (mean return) | RF (final return) |"
        );
        let _ = writeln!(out, "|---|---|---|---|---|---|");
        for t in &self.tasks {
            let s = &t.scores;
            let _ = writeln!(
                out,
                "| {} | {} | {:.2} | {:.2} | {:.1} | {:.1} |",
                t.task, t.split, s.final_success, s.mean_success, s.mean_return, s.final_return
            );
        }
        for (split, s) in &self.split_means {
            let _ = writeln!(
                out,
                "| **{split} mean** | | **{:.2}** | {:.2} | {:.1} | {:.1} |",
                s.final_success, s.mean_success, s.mean_return, s.final_return
            );
        }
        out
    }
}
