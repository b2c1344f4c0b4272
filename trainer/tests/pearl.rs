//! The PEARL baseline on the native benchmark with real libtorch: what each part of a gradient
//! step changes, the buffers, exact resume, the evaluation protocol, and the command line.
mod common;
use sdvt_core::config::{BenchmarkSpec, Config};
use sdvt_core::pearl::{self, PearlAgent, PearlGroup};
use sdvt_core::Dims;
use sdvt_trainer::env::{EnvPool, TaskSet};
use sdvt_trainer::eval::EvalSetup;
use sdvt_trainer::native::NativePool;
use sdvt_trainer::pearl::eval::evaluate_pearl;
use sdvt_trainer::pearl::PearlTrainer;
use sdvt_trainer::run_dir::{RunDir, RunInfo};
use std::collections::HashMap;
use std::process::Command;
use tch::{Device, Tensor};

/// Six instances, three sampled per iteration, episodes of 8 steps, 16-unit networks.
const SMALL: &[&str] = &[
    "num_processes=4",
    "max_episode_steps=8",
    "max_rollouts_per_task=3",
    "pearl_num_train_tasks=6",
    "pearl_num_tasks_sample=3",
    "pearl_num_initial_steps=16",
    "pearl_num_steps_prior=8",
    "pearl_num_extra_rl_steps_posterior=16",
    "pearl_num_steps_per_epoch=3",
    "pearl_meta_batch_size=4",
    "pearl_batch_size=8",
    "pearl_embedding_batch_size=5",
    "pearl_encoder_hidden_sizes=[16]",
    "pearl_net_hidden_sizes=[16]",
    "num_frames=1500",
    "eval_interval=0",
    "save_interval=1",
];

fn info() -> RunInfo {
    let split = sdvt_trainer::native::Split::default_split().unwrap();
    let spec = BenchmarkSpec { name: "native".into(), num_train_tasks: split.train.len() };
    let sets: Vec<String> = SMALL.iter().map(|s| s.to_string()).collect();
    let (config, source) = Config::resolve(pearl::PRESET, Some("cpu"), &spec, &sets).unwrap();
    let pool = NativePool::default_benchmark(config.seed, 1).unwrap();
    let b = pool.benchmark().clone();
    RunInfo { config, source, benchmark: b.record, dims: Dims { obs_dim: b.obs_dim, action_dim: b.action_dim } }
}

fn trainer(info: &RunInfo) -> PearlTrainer {
    tch::set_num_threads(1);
    let pool = NativePool::default_benchmark(info.benchmark.seed, info.config.num_processes).unwrap();
    PearlTrainer::new(PearlAgent::new(&info.config, info.dims, Device::Cpu, info.config.seed), Box::new(pool))
}

fn snapshot(agent: &PearlAgent) -> HashMap<PearlGroup, Vec<Tensor>> {
    PearlGroup::ALL
        .iter()
        .map(|&g| (g, agent.variables(g).into_iter().map(|(_, v)| v.detach().copy()).collect()))
        .collect()
}

fn changed(before: &HashMap<PearlGroup, Vec<Tensor>>, agent: &PearlAgent, group: PearlGroup) -> bool {
    before[&group].iter().zip(agent.variables(group)).any(|(a, (_, b))| !a.equal(&b))
}

#[test]
fn the_first_iteration_fills_every_buffer_and_a_gradient_step_trains_every_network() {
    let info = info();
    let mut t = trainer(&info);
    // 6 instances x 2 initial episodes, then 3 x (1 prior + 2 posterior) episodes, of 8 steps.
    assert_eq!(t.frames_per_iteration(), 3 * 3 * 8);
    let before = snapshot(&t.agent);
    let stats = t.iteration().unwrap();
    assert_eq!(t.state.frames, 6 * 2 * 8 + 3 * 3 * 8);
    assert!(t.replay.iter().all(|b| b.len() >= 16), "initial steps reach every RL buffer");
    let refilled = t.context.iter().filter(|b| b.len() == 8).count();
    assert_eq!(refilled, 3, "the sampled instances' context holds only their prior episode");
    assert!(t.context.iter().all(|b| b.len() == 8 || b.len() == 16));
    assert!(stats.q_loss.is_finite() && stats.kl > 0.0);
    for group in PearlGroup::ALL {
        assert!(changed(&before, &t.agent, group), "{group:?} unchanged by three gradient steps");
    }

    // One gradient step: the target moves by tau towards V, nothing else than the networks.
    let before = snapshot(&t.agent);
    let v_before: Vec<Tensor> = t.agent.variables(PearlGroup::V).into_iter().map(|(_, v)| v.detach().copy()).collect();
    let buffers_before: Vec<usize> = t.replay.iter().map(|b| b.len()).collect();
    t.gradient_step();
    let tau = info.config.pearl.pearl_soft_target_tau;
    for ((old_target, (_, target)), (old_v, (_, v))) in before[&PearlGroup::TargetV]
        .iter()
        .zip(t.agent.variables(PearlGroup::TargetV))
        .zip(v_before.iter().zip(t.agent.variables(PearlGroup::V)))
    {
        let expected = &v * tau + old_target * (1.0 - tau);
        assert!(target.allclose(&expected, 1e-6, 1e-7, false));
        assert!(!old_v.equal(&v));
    }
    assert_eq!(buffers_before, t.replay.iter().map(|b| b.len()).collect::<Vec<_>>());
}

#[test]
fn evaluation_draws_z_from_the_context_so_far_and_is_reproducible() {
    let info = info();
    let mut t = trainer(&info);
    t.iteration().unwrap();
    let setup = |seed| EvalSetup {
        splits: &[TaskSet::Test],
        variants: 2,
        deterministic: false,
        seed,
        preset: "pearl".into(),
        frames: 0,
    };
    let make_pool = |slots| -> anyhow::Result<Box<dyn EnvPool>> {
        Ok(Box::new(NativePool::default_benchmark(info.benchmark.seed, slots)?))
    };
    let run = |seed| evaluate_pearl(&t.agent, &make_pool, &setup(seed), &mut |_| {}).unwrap();
    let (a, b) = (run(0), run(0));
    assert_eq!(a.tasks, b.tasks, "same agent and seed, same episodes");
    assert_ne!(a.tasks, run(1).tasks);
    assert!(a.tasks.iter().all(|t| t.episodes.iter().all(|e| e.rollout_returns.len() == 3)));
}

#[test]
fn resume_continues_exactly() {
    let dir = tempfile::tempdir().unwrap();
    let (straight, resumed, reopened) = common::straight_and_resumed(dir.path(), &info(), (2, 2), trainer);
    assert_eq!(reopened.complete_iterations(), vec![4], "only the newest resume state is kept");

    assert_eq!((straight.state.iteration, straight.state.frames), (resumed.state.iteration, resumed.state.frames));
    assert_eq!(straight.state.rng, resumed.state.rng);
    for group in PearlGroup::ALL {
        for ((name, a), (_, b)) in straight.agent.variables(group).iter().zip(resumed.agent.variables(group)) {
            assert!(a.equal(&b), "{name} differs after resume");
        }
    }
    for (a, b) in straight.replay.iter().zip(&resumed.replay) {
        assert_eq!(a.columns(3), b.columns(3));
    }
}

#[test]
fn the_command_line_trains_and_evaluates_pearl() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run");
    let sets: Vec<String> = SMALL.iter().flat_map(|s| ["--set".to_string(), s.to_string()]).collect();
    let bin = env!("CARGO_BIN_EXE_sdvt-train");
    let trained = Command::new(bin)
        .args(["--preset", "pearl", "--benchmark", "native", "--no-progress", "--out"])
        .arg(&out)
        .args(&sets)
        .output()
        .unwrap();
    assert!(trained.status.success(), "{}", String::from_utf8_lossy(&trained.stderr));
    let final_md = std::fs::read_to_string(out.join("eval").join("final.md")).unwrap();
    assert!(final_md.contains("PEARL drawing z at each rollout start"), "{final_md}");
    let newest = RunDir::open(&out).unwrap().0.complete_iterations();
    let checkpoint = out.join("checkpoints").join(format!("iter-{:06}", newest[0]));
    let eval = Command::new(bin)
        .args(["eval", "--variants", "2", "--split", "train", "--deterministic", "--out"])
        .arg(dir.path().join("eval"))
        .arg(&checkpoint)
        .output()
        .unwrap();
    assert!(eval.status.success(), "{}", String::from_utf8_lossy(&eval.stderr));
    assert!(dir.path().join("eval").join("eval-train-deterministic-seed0.json").exists());
    let refused = sdvt_core::maml::load_checkpoint(&checkpoint, Device::Cpu).unwrap_err().to_string();
    assert!(refused.contains("holds a `pearl` agent"), "{refused}");
}
