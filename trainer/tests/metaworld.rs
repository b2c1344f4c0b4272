//! The Meta-World v3 backend against real metaworld 3.1.1 / MuJoCo 3.3.0: short runs, parity
//! with a direct Python loop, seeding, worker failures, and both evaluation protocols. Budgets
//! are tiny (H = 20, two rollouts, a few slots) so the tests fit 2 cores.
mod common;
use sdvt_core::config::{BenchmarkSpec, Config, MetaWorldSet};
use sdvt_core::{Dims, SdvtModel};
use sdvt_trainer::env::{Benchmark, EnvPool, TaskInstance, TaskSet};
use sdvt_trainer::eval::v3::{evaluate_v3, V3Options};
use sdvt_trainer::eval::{evaluate, EvalOptions, EvalSetup};
use sdvt_trainer::metaworld::{MetaWorldPool, PoolOptions};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use tch::Device;

const ML1: &str = "metaworld:ML1/reach-v3";

fn ml1() -> MetaWorldSet {
    MetaWorldSet::Ml1("reach-v3".into())
}
/// The shared tiny configuration with rollouts of 20 steps.
const EXTRA: &[&str] = &["max_episode_steps=20", "num_vae_updates=1", "ppo_num_epochs=1", "num_frames=100000"];

fn exe() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_sdvt-train"))
}

fn options(workers: usize) -> PoolOptions {
    PoolOptions { workers: Some(workers), exe: Some(exe()), ..Default::default() }
}

fn train(out: &Path, extra_env: &[(&str, &str)], args: &[&str]) -> Output {
    let mut cmd = Command::new(exe());
    // No venv activation: the binary finds its Python packages itself.
    cmd.env_remove("VIRTUAL_ENV").env_remove("PYTHONPATH").env("PATH", "/usr/bin:/bin");
    for (k, v) in extra_env {
        cmd.env(k, v);
    }
    cmd.args(args).arg("--out").arg(out).args(["--no-progress", "--workers", "2"]);
    cmd.output().unwrap()
}

fn train_args() -> Vec<String> {
    let mut args: Vec<String> =
        ["--preset", "sdvt-lw", "--benchmark", ML1, "--profile", "cpu"].map(String::from).to_vec();
    args.extend(common::tiny_args(EXTRA));
    args.push("--max-iterations".into());
    args.push("2".into());
    args
}

fn stderr(out: &Output) -> String {
    String::from_utf8_lossy(&out.stderr).to_string()
}

fn returns_of(run: &Path) -> Vec<(u64, f64)> {
    std::fs::read_to_string(run.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| {
            let v: serde_json::Value = serde_json::from_str(l).unwrap();
            (v["iteration"].as_u64().unwrap(), v["train/mean_return"].as_f64().unwrap())
        })
        .collect()
}

fn tiny_model(benchmark: &str, num_train_tasks: usize, dims: Dims) -> SdvtModel {
    let spec = BenchmarkSpec { name: benchmark.into(), num_train_tasks };
    let sets: Vec<String> = common::tiny(EXTRA);
    let (config, _) = Config::resolve("sdvt-lw", Some("cpu"), &spec, &sets).unwrap();
    SdvtModel::new(&config, dims, Device::Cpu, 3)
}

/// An untrained sdvt-lw agent's evaluation of `variants` per task of `splits`, seed index 0.
fn setup(splits: &[TaskSet], variants: u32, deterministic: bool) -> EvalSetup<'_> {
    EvalSetup { splits, variants, deterministic, seed: 0, preset: "sdvt-lw".into(), frames: 0 }
}

/// A short ML1 run writes checkpoints that the core loads, with the benchmark's seed and
/// versions; a second run with the same seed sees the same tasks and goals (equal returns);
/// a worker that raises stops the resumed run with its traceback and leaves the checkpoint intact.
#[test]
fn ml1_run_checkpoints_reproducibility_and_worker_failure() {
    let dir = tempfile::tempdir().unwrap();
    let args = train_args();
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    let (a, b) = (dir.path().join("a"), dir.path().join("b"));
    for run in [&a, &b] {
        let out = train(run, &[], &args);
        assert!(out.status.success(), "{}", stderr(&out));
    }
    let ckpt = a.join("checkpoints").join("iter-000002");
    let loaded = sdvt_core::checkpoint::load(&ckpt, Device::Cpu).unwrap();
    let bench = &loaded.manifest.info.benchmark;
    assert_eq!(bench.name, ML1);
    assert_eq!(bench.train_tasks, vec!["reach-v3".to_string()]);
    assert_eq!(bench.versions.get("metaworld").map(String::as_str), Some("3.1.1"));
    assert_eq!(bench.versions.get("mujoco").map(String::as_str), Some("3.3.0"));
    assert_eq!(bench.versions.get("metaworld_reward_version").map(String::as_str), Some("v2"));
    assert_eq!(loaded.manifest.dims.obs_dim, 39);
    let (ra, rb) = (returns_of(&a), returns_of(&b));
    assert_eq!(ra.len(), 2);
    assert_eq!(ra, rb, "same seed, same tasks, goals and returns");

    let out = Command::new(exe())
        .env("SDVT_METAWORLD_CRASH_AFTER", "5")
        .args(["resume", a.to_str().unwrap(), "--no-progress", "--workers", "2", "--max-iterations", "1"])
        .output()
        .unwrap();
    let err = stderr(&out);
    assert!(!out.status.success());
    assert!(err.contains("Traceback") && err.contains("simulated failure") && err.contains("raised"), "{err}");
    sdvt_core::checkpoint::load(&ckpt, Device::Cpu).unwrap();
    assert!(!a.join("checkpoints").join("iter-000003").exists());
}

fn python_loop(task_split: &str, variant: u32, seed: u64, actions: &[Vec<f32>]) -> serde_json::Value {
    let script = r#"
import json, sys
import numpy as np
import metaworld
split, variant, seed, actions = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), json.loads(sys.argv[4])
bench = metaworld.ML1("reach-v3", seed=seed)
tasks = bench.train_tasks if split == "train" else bench.test_tasks
env = bench.train_classes["reach-v3"]()
env.set_task([t for t in tasks if t.env_name == "reach-v3"][variant])
obs, _ = env.reset()
out = {"reset": np.asarray(obs, dtype=np.float32).tolist(), "obs": [], "rewards": [], "success": []}
for a in actions:
    o, r, _, _, info = env.step(np.asarray(a, dtype=np.float32))
    out["obs"].append(np.asarray(o, dtype=np.float32).tolist())
    out["rewards"].append(float(np.float32(r)))
    out["success"].append(bool(info["success"]))
print(json.dumps(out))
"#;
    let out = Command::new(env!("SDVT_PYTHON"))
        .args(["-c", script, task_split, &variant.to_string(), &seed.to_string()])
        .arg(serde_json::to_string(actions).unwrap())
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", stderr(&out));
    serde_json::from_slice(&out.stdout).unwrap()
}

fn f32s(v: &serde_json::Value) -> Vec<f32> {
    v.as_array().unwrap().iter().map(|x| x.as_f64().unwrap() as f32).collect()
}

/// Observations, rewards and success seen through the pool equal a direct Python loop over
/// the same env, variant, seed and actions for 50 steps (a train and a test variant, on two
/// workers); the goal dims are zero.
#[test]
fn pool_matches_a_direct_python_loop() {
    let seed = 7;
    let mut pool = MetaWorldPool::new(&ml1(), seed, 2, &options(2)).unwrap();
    assert_eq!(pool.num_workers(), 2);
    pool.set_task(0, TaskInstance { task: 0, variant: 3 }).unwrap();
    pool.set_task(1, TaskInstance { task: 1, variant: 5 }).unwrap();
    // The pipelined reset of every slot (the per-slot one is used by the next test).
    let mut reset = vec![0.0f32; 2 * 39];
    pool.reset_all(&mut reset).unwrap();
    let actions: Vec<Vec<f32>> = (0..50)
        .map(|t| (0..4).map(|j| (((t * 7 + j * 3) % 11) as f32 / 5.0 - 1.0).clamp(-1.0, 1.0)).collect())
        .collect();
    let (mut obs, mut rewards, mut success) = (vec![0.0f32; 78], vec![0.0f32; 2], vec![false; 2]);
    let mut seen = vec![(Vec::new(), Vec::new(), Vec::new()); 2];
    for a in &actions {
        let both: Vec<f32> = a.iter().chain(a.iter()).copied().collect();
        pool.step(&both, &mut obs, &mut rewards, &mut success).unwrap();
        for slot in 0..2 {
            seen[slot].0.push(obs[slot * 39..(slot + 1) * 39].to_vec());
            seen[slot].1.push(rewards[slot]);
            seen[slot].2.push(success[slot]);
        }
    }
    for (slot, (split, variant)) in [("train", 3), ("test", 5)].into_iter().enumerate() {
        let direct = python_loop(split, variant, seed, &actions);
        assert_eq!(f32s(&direct["reset"]), reset[slot * 39..(slot + 1) * 39].to_vec(), "{split} reset");
        for t in 0..50 {
            assert_eq!(f32s(&direct["obs"][t]), seen[slot].0[t], "{split} obs at step {t}");
            assert_eq!(direct["rewards"][t].as_f64().unwrap() as f32, seen[slot].1[t], "{split} reward at {t}");
            assert_eq!(direct["success"][t].as_bool().unwrap(), seen[slot].2[t], "{split} success at {t}");
            assert!(seen[slot].0[t][36..39].iter().all(|&g| g == 0.0), "goal hidden");
        }
    }
}

/// One seed gives the same goals in two pools (same start states and rewards for the same
/// actions); another seed gives different ones. A killed worker is reported as dead.
#[test]
fn seeding_goes_through_the_benchmark_and_dead_workers_are_reported() {
    let trace = |seed: u64| {
        let mut pool = MetaWorldPool::new(&ml1(), seed, 2, &options(1)).unwrap();
        let mut out = Vec::new();
        for variant in [0, 17, 49] {
            for slot in 0..2 {
                pool.set_task(slot, TaskInstance { task: slot, variant }).unwrap();
                let mut o = vec![0.0f32; 39];
                pool.reset(slot, &mut o).unwrap();
                out.extend(o);
            }
            let (mut obs, mut r, mut s) = (vec![0.0f32; 78], vec![0.0f32; 2], vec![false; 2]);
            pool.step(&[0.5, -0.2, 0.1, 0.0, 0.5, -0.2, 0.1, 0.0], &mut obs, &mut r, &mut s).unwrap();
            out.extend(r);
        }
        (out, pool)
    };
    let (a, _) = trace(5);
    let (b, mut pool) = trace(5);
    let (c, _) = trace(6);
    assert_eq!(a, b);
    assert_ne!(a, c);
    pool.kill_worker(0).unwrap();
    let err = pool.step(&[0.0; 8], &mut [0.0; 78], &mut [0.0; 2], &mut [false; 2]).unwrap_err().to_string();
    assert!(err.contains("died") || err.contains("pipe"), "{err}");
    let mut pool = MetaWorldPool::new(&ml1(), 5, 1, &options(1)).unwrap();
    let err = pool.crash_worker(0).unwrap_err().to_string();
    assert!(err.contains("Traceback") && err.contains("test hook"), "{err}");
}

/// Both protocols on a tiny budget: the paper's gives every variant n_roll rollouts; v3's
/// gives every instance A adaptation episodes of H steps and exactly E evaluation episodes,
/// which are shorter than H only when they succeeded.
#[test]
fn both_protocols_count_episodes_per_task_and_variant() {
    let model = tiny_model(ML1, 1, Dims { obs_dim: 39, action_dim: 4 });
    let make = |slots: usize| -> anyhow::Result<Box<dyn EnvPool>> {
        Ok(Box::new(MetaWorldPool::new(&ml1(), 9, slots, &options(2))?))
    };
    let paper =
        evaluate(&model, &make, &EvalOptions { setup: setup(&TaskSet::BOTH, 3, false), trace: false }, &mut |_| {})
            .unwrap();
    assert_eq!(paper.tasks.len(), 2);
    for t in &paper.tasks {
        assert_eq!(t.episodes.len(), 3);
        assert!(t.episodes.iter().all(|e| e.rollout_returns.len() == 2 && e.rollout_success.len() == 2));
    }
    assert!(paper.markdown().contains("metaworld 3.1.1") && paper.markdown().contains("metaworld_reward_version v2"));
    let v3 = evaluate_v3(
        &model,
        &make,
        &V3Options { setup: setup(&[TaskSet::Test], 3, false), adaptation_episodes: 2, evaluation_episodes: 3 },
        &mut |_| {},
    )
    .unwrap();
    assert_eq!(v3.tasks.len(), 1);
    let task = &v3.tasks[0];
    assert_eq!(task.instances.len(), 3);
    for inst in &task.instances {
        assert_eq!(inst.adaptation_returns.len(), 2);
        assert_eq!(inst.evaluation_success.len(), 3);
        for (&len, &ok) in inst.evaluation_lengths.iter().zip(&inst.evaluation_success) {
            assert!(len <= 20 && (len == 20 || ok));
        }
        let hits = inst.evaluation_success.iter().filter(|&&s| s).count() as f64;
        assert_eq!(inst.success_rate, hits / 3.0);
    }
    let md = v3.markdown();
    assert!(md.contains("metaworld-v3") && md.contains("Meta-World 3.1.1") && md.contains("reward version v2"));
}

/// A scripted pool where slot 0 succeeds on the first step of every episode and slot 1 never
/// does; both are the same task. Per instance: 1.0 and 0.0, task 0.5. v3's name-keyed tally
/// counts slot 0's three quick episodes only and reports 1.0.
struct Scripted {
    benchmark: Benchmark,
    t: Vec<usize>,
}

impl EnvPool for Scripted {
    fn benchmark(&self) -> &Benchmark {
        &self.benchmark
    }
    fn num_slots(&self) -> usize {
        self.t.len()
    }
    fn set_task(&mut self, _slot: usize, _instance: TaskInstance) -> anyhow::Result<()> {
        Ok(())
    }
    fn reset(&mut self, slot: usize, obs: &mut [f32]) -> anyhow::Result<()> {
        self.t[slot] = 0;
        obs.fill(0.0);
        Ok(())
    }
    fn step(&mut self, _a: &[f32], obs: &mut [f32], rewards: &mut [f32], success: &mut [bool]) -> anyhow::Result<()> {
        for slot in 0..self.t.len() {
            self.t[slot] += 1;
            assert!(self.t[slot] <= 5, "stepped past the horizon without a reset");
            rewards[slot] = 1.0;
            success[slot] = slot == 0;
        }
        obs.fill(0.0);
        Ok(())
    }
}

#[test]
fn v3_tally_is_per_environment_instance() {
    let mut model = tiny_model("metaworld:ML1/reach-v3", 1, Dims { obs_dim: 3, action_dim: 2 });
    model.config.max_episode_steps = 5;
    let make = |slots: usize| -> anyhow::Result<Box<dyn EnvPool>> {
        let record = sdvt_core::checkpoint::BenchmarkRecord {
            name: "scripted".into(),
            seed: 1,
            train_tasks: vec!["same-name".into()],
            test_tasks: vec!["same-name".into()],
            ..Default::default()
        };
        Ok(Box::new(Scripted {
            benchmark: Benchmark { record, obs_dim: 3, action_dim: 2, num_variants: 2 },
            t: vec![0; slots],
        }))
    };
    let report = evaluate_v3(
        &model,
        &make,
        &V3Options { setup: setup(&[TaskSet::Test], 2, true), adaptation_episodes: 2, evaluation_episodes: 3 },
        &mut |_| {},
    )
    .unwrap();
    let task = &report.tasks[0];
    assert_eq!(task.instances[0].evaluation_lengths, vec![1, 1, 1]);
    assert_eq!(task.instances[1].evaluation_lengths, vec![5, 5, 5]);
    assert_eq!(task.instances[0].adaptation_returns, vec![5.0, 5.0]);
    assert_eq!((task.instances[0].success_rate, task.instances[1].success_rate), (1.0, 0.0));
    assert_eq!(task.success_rate, 0.5);
    assert_eq!(task.builtin_tally_success_rate, 1.0);
    assert_eq!(report.split_means[0].1, 0.5);
}
