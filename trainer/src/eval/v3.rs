//! Meta-World v3's own meta-learning evaluation (`metaworld/evaluation.py:
//! metalearning_evaluation`), run on any [`EnvPool`]: for every held-out goal (the benchmark's
//! test variants) the agent first plays A adaptation episodes of H steps (no early
//! termination), then E evaluation episodes that end on success (or after H steps). The belief
//! is kept across all A + E episodes: v3's `agent.reset` marks an episode boundary, and a
//! belief agent keeps what it has learnt. An evaluation episode succeeds if
//! `info["success"]` was 1 at any of its steps.
//!
//! Successes are counted per environment instance (task, variant): every instance contributes
//! exactly E evaluation episodes; a task's rate is the mean over its instances, a split's the
//! mean over its tasks. v3's built-in evaluator keys its tally by task name and keeps the
//! first E episodes to finish per name, which collides when several envs share a task (and
//! favours short, successful episodes); [`V3TaskResult::builtin_tally_success_rate`]
//! reproduces that count for comparison.

use super::{agents_for_task, composition_rows, mean, open_pool, EvalSetup, EvalTable, ReportHeader};
use crate::env::{EnvPool, TaskSet};
use sdvt_core::protocol::{step, AgentState, StepRequest};
use sdvt_core::SdvtModel;
use serde::{Deserialize, Serialize};
use std::fmt::Write as _;

pub const V3_PROTOCOL: &str = "metaworld-v3 (metalearning_evaluation: held-out goals, adaptation episodes, then \
    evaluation episodes that end on success; tallied per environment instance)";

/// The v3 protocol's options; its goal variants per task are `setup.variants` (v3's reference
/// baselines use 40 of the 50).
pub struct V3Options<'a> {
    pub setup: EvalSetup<'a>,
    pub adaptation_episodes: usize,
    pub evaluation_episodes: usize,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct V3Instance {
    pub variant: u32,
    pub adaptation_returns: Vec<f64>,
    pub adaptation_success: Vec<bool>,
    pub evaluation_returns: Vec<f64>,
    pub evaluation_success: Vec<bool>,
    pub evaluation_lengths: Vec<usize>,
    /// The pool step at which each evaluation episode ended (for the name-keyed tally).
    pub evaluation_end_steps: Vec<usize>,
    /// Successful evaluation episodes / E.
    pub success_rate: f64,
    pub final_omega: Vec<f32>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct V3TaskResult {
    pub task: String,
    pub split: TaskSet,
    /// Mean over instances of their success rates.
    pub success_rate: f64,
    /// Mean return of the evaluation episodes.
    pub evaluation_return: f64,
    /// Mean return of the adaptation episodes.
    pub adaptation_return: f64,
    /// What v3's built-in evaluator would count: the first E evaluation episodes to end
    /// among all instances of this task name.
    pub builtin_tally_success_rate: f64,
    pub composition: Vec<f64>,
    pub instances: Vec<V3Instance>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct V3Report {
    #[serde(flatten)]
    pub header: ReportHeader,
    pub adaptation_episodes: usize,
    pub evaluation_episodes: usize,
    pub variants: u32,
    pub tasks: Vec<V3TaskResult>,
    /// (split, success rate, evaluation return): means over the split's tasks.
    pub split_means: Vec<(TaskSet, f64, f64)>,
}

#[derive(Default, Clone)]
struct SlotState {
    episode: usize,
    t: usize,
    ret: f64,
    success: bool,
    done: bool,
    idle_t: usize,
}

/// Run the A + E episodes of every slot (tasks set, agents fresh) and fill `instances`.
fn run_task(
    model: &SdvtModel,
    pool: &mut dyn EnvPool,
    agents: &mut [AgentState],
    horizon: usize,
    options: &V3Options,
    instances: &mut [V3Instance],
) -> anyhow::Result<()> {
    let n = pool.num_slots();
    let (s_dim, a_dim) = (pool.benchmark().obs_dim, pool.benchmark().action_dim);
    let (adapt, total) = (options.adaptation_episodes, options.adaptation_episodes + options.evaluation_episodes);
    let mut obs = vec![0.0f32; n * s_dim];
    for slot in 0..n {
        pool.reset(slot, &mut obs[slot * s_dim..(slot + 1) * s_dim])?;
    }
    let protocol = |agents: &mut [&mut AgentState], requests: &[StepRequest]| {
        step(model, agents, requests, false).map_err(|(i, e)| anyhow::anyhow!("agent {i}: {e}"))
    };
    let requests: Vec<StepRequest> =
        (0..n).map(|i| StepRequest::First { obs: &obs[i * s_dim..(i + 1) * s_dim] }).collect();
    let mut refs: Vec<&mut AgentState> = agents.iter_mut().collect();
    let outcomes = protocol(&mut refs, &requests)?;
    let mut actions: Vec<Vec<f32>> = outcomes.into_iter().map(|o| o.action_clipped.unwrap_or_default()).collect();
    let mut state = vec![SlotState::default(); n];
    let (mut next_obs, mut rewards, mut success) = (vec![0.0f32; n * s_dim], vec![0.0f32; n], vec![false; n]);
    let mut reset_obs = vec![0.0f32; n * s_dim];
    let mut flat = vec![0.0f32; n * a_dim];
    let mut pool_step = 0;
    while state.iter().any(|s| !s.done) {
        for (i, a) in actions.iter().enumerate() {
            let dst = &mut flat[i * a_dim..(i + 1) * a_dim];
            if state[i].done || a.is_empty() {
                dst.fill(0.0);
            } else {
                dst.copy_from_slice(a);
            }
        }
        pool.step(&flat, &mut next_obs, &mut rewards, &mut success)?;
        pool_step += 1;
        // (slot, ended, last) for the slots that were playing.
        let mut playing = Vec::new();
        for i in 0..n {
            let st = &mut state[i];
            if st.done {
                st.idle_t += 1;
                if st.idle_t == horizon {
                    pool.reset(i, &mut reset_obs[i * s_dim..(i + 1) * s_dim])?;
                    st.idle_t = 0;
                }
                continue;
            }
            st.t += 1;
            st.ret += rewards[i] as f64;
            st.success |= success[i];
            let evaluating = st.episode >= adapt;
            let ended = st.t == horizon || (evaluating && success[i]);
            let mut last = false;
            if ended {
                let inst = &mut instances[i];
                if evaluating {
                    inst.evaluation_returns.push(st.ret);
                    inst.evaluation_success.push(st.success);
                    inst.evaluation_lengths.push(st.t);
                    inst.evaluation_end_steps.push(pool_step);
                } else {
                    inst.adaptation_returns.push(st.ret);
                    inst.adaptation_success.push(st.success);
                }
                st.episode += 1;
                (st.t, st.ret, st.success) = (0, 0.0, false);
                last = st.episode == total;
                // The env restarts either for the next episode or to idle until the others finish.
                pool.reset(i, &mut reset_obs[i * s_dim..(i + 1) * s_dim])?;
                if last {
                    st.done = true;
                    st.idle_t = 0;
                }
            }
            playing.push((i, ended, last));
        }
        let requests: Vec<StepRequest> = playing
            .iter()
            .map(|&(i, ended, last)| {
                let (s, r) = (&next_obs[i * s_dim..(i + 1) * s_dim], rewards[i]);
                match (ended, last) {
                    (true, true) => StepRequest::Final { reward: r, terminal_obs: s },
                    (true, false) => StepRequest::RolloutEnd {
                        obs: &reset_obs[i * s_dim..(i + 1) * s_dim],
                        reward: r,
                        terminal_obs: s,
                    },
                    _ => StepRequest::Ordinary { obs: s, reward: r },
                }
            })
            .collect();
        let mut refs: Vec<&mut AgentState> = Vec::with_capacity(playing.len());
        let mut wanted = playing.iter().map(|p| p.0).peekable();
        for (i, agent) in agents.iter_mut().enumerate() {
            if wanted.peek() == Some(&i) {
                wanted.next();
                refs.push(agent);
            }
        }
        let outcomes = protocol(&mut refs, &requests)?;
        for (&(i, _, last), outcome) in playing.iter().zip(outcomes) {
            if last {
                instances[i].final_omega = outcome.belief.omega.clone();
                actions[i].clear();
            } else {
                actions[i] = outcome.action_clipped.unwrap_or_default();
            }
        }
    }
    Ok(())
}

/// v3's name-keyed count: the first `e` evaluation episodes to end among all instances.
fn builtin_tally(instances: &[V3Instance], e: usize) -> f64 {
    let mut ends: Vec<(usize, usize, bool)> = instances
        .iter()
        .enumerate()
        .flat_map(|(slot, inst)| {
            inst.evaluation_end_steps.iter().zip(&inst.evaluation_success).map(move |(&t, &s)| (t, slot, s))
        })
        .collect();
    ends.sort();
    ends.iter().take(e).filter(|x| x.2).count() as f64 / e.max(1) as f64
}

/// Evaluate `model` under Meta-World v3's protocol; `make_pool(slots)` builds a pool with one
/// slot per variant; `on_task` is called after each task (progress).
pub fn evaluate_v3(
    model: &SdvtModel,
    make_pool: &dyn Fn(usize) -> anyhow::Result<Box<dyn EnvPool>>,
    options: &V3Options,
    on_task: &mut dyn FnMut(&V3TaskResult),
) -> anyhow::Result<V3Report> {
    anyhow::ensure!(options.evaluation_episodes >= 1, "at least one evaluation episode");
    let setup = &options.setup;
    let (mut pool, benchmark) = open_pool(make_pool, setup)?;
    let names = benchmark.task_names();
    let horizon = model.config.max_episode_steps;
    let mut tasks = Vec::new();
    let mut split_means = Vec::new();
    for &split in setup.splits {
        let first = tasks.len();
        for task in benchmark.split_indices(split) {
            let mut agents = agents_for_task(model, pool.as_mut(), task, setup)?;
            let mut instances: Vec<V3Instance> = (0..setup.variants)
                .map(|variant| V3Instance {
                    variant,
                    adaptation_returns: Vec::new(),
                    adaptation_success: Vec::new(),
                    evaluation_returns: Vec::new(),
                    evaluation_success: Vec::new(),
                    evaluation_lengths: Vec::new(),
                    evaluation_end_steps: Vec::new(),
                    success_rate: 0.0,
                    final_omega: Vec::new(),
                })
                .collect();
            run_task(model, pool.as_mut(), &mut agents, horizon, options, &mut instances)?;
            for inst in &mut instances {
                let hits = inst.evaluation_success.iter().filter(|&&s| s).count();
                inst.success_rate = hits as f64 / options.evaluation_episodes as f64;
            }
            let k = model.encoder.num_subtasks;
            let composition = (0..k)
                .map(|j| mean(instances.iter().map(|e| e.final_omega.get(j).copied().unwrap_or(0.0) as f64)))
                .collect();
            let result = V3TaskResult {
                task: names[task].clone(),
                split,
                success_rate: mean(instances.iter().map(|i| i.success_rate)),
                evaluation_return: mean(instances.iter().flat_map(|i| i.evaluation_returns.iter().copied())),
                adaptation_return: mean(instances.iter().flat_map(|i| i.adaptation_returns.iter().copied())),
                builtin_tally_success_rate: builtin_tally(&instances, options.evaluation_episodes),
                composition,
                instances,
            };
            on_task(&result);
            tasks.push(result);
        }
        let split_tasks = &tasks[first..];
        split_means.push((
            split,
            mean(split_tasks.iter().map(|t| t.success_rate)),
            mean(split_tasks.iter().map(|t| t.evaluation_return)),
        ));
    }
    Ok(V3Report {
        header: ReportHeader::new(V3_PROTOCOL, &benchmark.record, setup, horizon),
        adaptation_episodes: options.adaptation_episodes,
        evaluation_episodes: options.evaluation_episodes,
        variants: setup.variants,
        tasks,
        split_means,
    })
}

impl V3Report {
    /// A markdown table that names the protocol, versions and frame budget.
    pub fn markdown(&self) -> String {
        let h = &self.header;
        let mut out = String::new();
        let _ = writeln!(out, "{}", h.title());
        let _ = writeln!(
            out,
            "Protocol: {}; {} goal variants per task; {} adaptation episodes then {} evaluation episodes of at most {} \
             steps; {} actions; session seed index {}.",
            h.protocol,
            self.variants,
            self.adaptation_episodes,
            self.evaluation_episodes,
            h.max_episode_steps,
            h.actions(),
            h.seed
        );
        let get = |k: &str| h.versions.get(k).map_or("?", String::as_str);
        let _ = writeln!(
            out,
            "Meta-World {}, MuJoCo {}, reward version {}.",
            get("metaworld"),
            get("mujoco"),
            get("metaworld_reward_version")
        );
        let _ = writeln!(
            out,
            "\n| task | split | success (per instance) | v3 built-in tally (by name) | eval return | adaptation return |"
        );
        let _ = writeln!(out, "|---|---|---|---|---|---|");
        for t in &self.tasks {
            let _ = writeln!(
                out,
                "| {} | {} | {:.3} | {:.3} | {:.1} | {:.1} |",
                t.task, t.split, t.success_rate, t.builtin_tally_success_rate, t.evaluation_return, t.adaptation_return
            );
        }
        for (split, success, ret) in &self.split_means {
            let _ = writeln!(out, "| **{split} mean** | | **{success:.3}** | | {ret:.1} | |");
        }
        out
    }
}

impl EvalTable for V3Report {
    fn markdown(&self) -> String {
        V3Report::markdown(self)
    }

    fn composition_rows(&self) -> (Vec<String>, Vec<Vec<f64>>, usize) {
        composition_rows(self.tasks.iter().map(|t| (&t.task, t.split, &t.composition)))
    }

    fn heatmap_title(&self) -> String {
        self.header.heatmap_title(" (metaworld-v3 protocol)")
    }
}
