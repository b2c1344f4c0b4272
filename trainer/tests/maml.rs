//! The MAML baseline on the native benchmark with real libtorch: what each phase of an
//! iteration changes, exact resume, the evaluation protocol's adaptation, and the command line.
mod common;
use sdvt_core::config::{BenchmarkSpec, Config};
use sdvt_core::maml::{self, MamlPolicy};
use sdvt_core::Dims;
use sdvt_trainer::env::{EnvPool, TaskSet};
use sdvt_trainer::eval::EvalSetup;
use sdvt_trainer::maml::eval::evaluate_maml;
use sdvt_trainer::maml::MamlTrainer;
use sdvt_trainer::native::NativePool;
use sdvt_trainer::run::Learner;
use sdvt_trainer::run_dir::RunInfo;
use std::process::Command;
use tch::{Device, Tensor};

/// Four tasks of three episodes of 8 steps per phase, a 16-unit policy: 192 frames an iteration.
const SMALL: &[&str] = &[
    "num_processes=5",
    "max_episode_steps=8",
    "max_rollouts_per_task=3",
    "maml_meta_batch_size=4",
    "maml_episodes_per_task=3",
    "maml_hidden_sizes=[16]",
    "num_frames=960",
    "eval_interval=0",
    "save_interval=1",
];

fn info(extra: &[&str]) -> RunInfo {
    let split = sdvt_trainer::native::Split::default_split().unwrap();
    let spec = BenchmarkSpec { name: "native".into(), num_train_tasks: split.train.len() };
    let sets: Vec<String> = SMALL.iter().chain(extra).map(|s| s.to_string()).collect();
    let (config, source) = Config::resolve(maml::PRESET, Some("cpu"), &spec, &sets).unwrap();
    let pool = NativePool::default_benchmark(config.seed, 1).unwrap();
    let b = pool.benchmark().clone();
    RunInfo { config, source, benchmark: b.record, dims: Dims { obs_dim: b.obs_dim, action_dim: b.action_dim } }
}

fn trainer(info: &RunInfo) -> MamlTrainer {
    tch::set_num_threads(1);
    let pool = NativePool::default_benchmark(info.benchmark.seed, info.config.num_processes).unwrap();
    MamlTrainer::new(MamlPolicy::new(&info.config, info.dims, Device::Cpu, info.config.seed), Box::new(pool))
}

fn weights(policy: &MamlPolicy) -> Vec<Tensor> {
    policy.params().iter().map(|p| p.detach().copy()).collect()
}

#[test]
fn only_the_outer_step_changes_theta_and_it_changes_every_tensor() {
    let info = info(&[]);
    let mut t = trainer(&info);
    assert_eq!(t.frames_per_iteration(), 4 * 3 * 8 * 2);
    let names: Vec<String> = t.policy.names().to_vec();
    assert_eq!(names.len(), 5, "two layers of weight and bias, and log_std: {names:?}");
    assert_eq!(t.policy.vs.variables().len(), names.len(), "θ is every variable there is");
    let before = weights(&t.policy);
    let stats = t.iteration().unwrap();
    let after = weights(&t.policy);
    assert!(stats.trpo.accepted, "{:?}", stats.trpo);
    for ((name, a), b) in names.iter().zip(&before).zip(&after) {
        assert!(!a.equal(b), "{name} unchanged by an accepted TRPO step");
    }
    assert!(stats.trpo.kl_after <= info.config.maml.maml_max_kl);
    assert!(stats.trpo.loss_after < stats.trpo.loss_before);
    // Collection and the inner steps alone (no outer step) leave θ alone: run the phases
    // through evaluation, which adapts between rollouts.
    let before = weights(&t.policy);
    let setup = EvalSetup {
        splits: &[TaskSet::Train],
        variants: 2,
        deterministic: false,
        seed: 0,
        preset: "maml".into(),
        frames: 0,
    };
    let make_pool = |slots| -> anyhow::Result<Box<dyn EnvPool>> {
        Ok(Box::new(NativePool::default_benchmark(info.benchmark.seed, slots)?))
    };
    evaluate_maml(&t.policy, &make_pool, &setup, &mut |_| {}).unwrap();
    assert!(before.iter().zip(&weights(&t.policy)).all(|(a, b)| a.equal(b)));
}

#[test]
fn evaluation_adapts_between_rollouts_and_is_reproducible() {
    let info = info(&[]);
    let t = trainer(&info);
    let setup = |seed| EvalSetup {
        splits: &[TaskSet::Test],
        variants: 3,
        deterministic: false,
        seed,
        preset: "maml".into(),
        frames: 0,
    };
    let make_pool = |slots| -> anyhow::Result<Box<dyn EnvPool>> {
        Ok(Box::new(NativePool::default_benchmark(info.benchmark.seed, slots)?))
    };
    let run = |policy: &MamlPolicy, seed| evaluate_maml(policy, &make_pool, &setup(seed), &mut |_| {}).unwrap();
    let (a, b) = (run(&t.policy, 0), run(&t.policy, 0));
    assert_eq!(a.tasks, b.tasks, "same checkpoint and seed, same episodes");
    assert_ne!(a.tasks, run(&t.policy, 1).tasks, "another session seed index, other episodes");

    // The same θ without inner steps: the first rollout is the same, later ones differ.
    let mut frozen_config = info.config.clone();
    frozen_config.maml.maml_num_grad_updates = 0;
    let frozen = MamlPolicy::new(&frozen_config, info.dims, Device::Cpu, 0);
    tch::no_grad(|| {
        for (dst, src) in frozen.params().iter().zip(t.policy.params()) {
            dst.shallow_clone().copy_(&src);
        }
    });
    let unadapted = run(&frozen, 0);
    let mut later_rollouts_differ = false;
    for (adapted, fixed) in a.tasks.iter().zip(&unadapted.tasks) {
        for (x, y) in adapted.episodes.iter().zip(&fixed.episodes) {
            assert_eq!(x.rollout_returns[0], y.rollout_returns[0], "{}: rollout 1 acts with θ", adapted.task);
            later_rollouts_differ |= x.rollout_returns[1..] != y.rollout_returns[1..];
        }
    }
    assert!(later_rollouts_differ, "the adapted rollouts act with θ', not θ");
}

#[test]
fn resume_continues_exactly() {
    let dir = tempfile::tempdir().unwrap();
    let (straight, resumed, reopened) = common::straight_and_resumed(dir.path(), &info(&[]), (2, 2), trainer);

    assert_eq!((straight.state.iteration, straight.state.frames), (resumed.state.iteration, resumed.state.frames));
    assert_eq!(straight.state.rng, resumed.state.rng);
    for (name, (a, b)) in
        straight.policy.names().iter().zip(weights(&straight.policy).iter().zip(&weights(&resumed.policy)))
    {
        assert!(a.equal(b), "{name} differs after resume");
    }

    // A resume state that names another checkpoint is refused before any weight moves.
    let newest = *reopened.complete_iterations().last().unwrap();
    let state_path = reopened.root.join("resume").join(format!("iter-{newest:06}")).join("state.json");
    let mut state: serde_json::Value = serde_json::from_slice(&std::fs::read(&state_path).unwrap()).unwrap();
    state["checkpoint_sha256"] = "0".repeat(64).into();
    std::fs::write(&state_path, serde_json::to_vec(&state).unwrap()).unwrap();
    let mut fresh = trainer(&info(&[]));
    let before = weights(&fresh.policy);
    let refused = fresh.restore(&reopened).unwrap_err();
    assert!(refused.to_string().contains("belongs to another checkpoint"), "{refused}");
    assert!(before.iter().zip(weights(&fresh.policy)).all(|(a, b)| a.equal(&b)), "the refused restore moved weights");
}

#[test]
fn the_command_line_trains_resumes_and_evaluates_maml() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run");
    let sets: Vec<String> = SMALL.iter().flat_map(|s| ["--set".to_string(), s.to_string()]).collect();
    let bin = env!("CARGO_BIN_EXE_sdvt-train");
    let status = Command::new(bin)
        .args(["--preset", "maml", "--benchmark", "native", "--no-progress", "--max-iterations", "2", "--out"])
        .arg(&out)
        .args(&sets)
        .status()
        .unwrap();
    assert!(status.success());
    let resumed =
        Command::new(bin).args(["resume", "--no-progress", "--interim-eval-variants", "2"]).arg(&out).output().unwrap();
    assert!(resumed.status.success(), "{}", String::from_utf8_lossy(&resumed.stderr));
    let final_md = std::fs::read_to_string(out.join("eval").join("final.md")).unwrap();
    assert!(final_md.contains("MAML adapting on the rollouts so far"), "{final_md}");
    assert!(final_md.contains("**test mean**"));

    let checkpoint = out.join("checkpoints").join("iter-000005");
    // run.json and the manifest hold the common keys and MAML's, none of the SDVT family's.
    for (file, pointer) in [(out.join("run.json"), "/config"), (checkpoint.join("manifest.json"), "/config")] {
        let stored: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&file).unwrap()).unwrap();
        let config = stored.pointer(pointer).and_then(|c| c.as_object()).unwrap();
        assert!(config.contains_key("maml_inner_lr") && config.contains_key("policy_tau"), "{file:?}");
        assert!(!config.keys().any(|k| k == "latent_dim" || k == "lr_policy" || k.starts_with("pearl_")), "{file:?}");
    }
    let eval = Command::new(bin)
        .args(["eval", "--variants", "2", "--split", "test", "--out"])
        .arg(dir.path().join("eval"))
        .arg(&checkpoint)
        .output()
        .unwrap();
    assert!(eval.status.success(), "{}", String::from_utf8_lossy(&eval.stderr));
    assert!(dir.path().join("eval").join("eval-test-stochastic-seed0.json").exists());
    // The SDVT reader names the right one instead of failing on a tensor name.
    let refused = Command::new(bin).args(["eval", "--protocol", "metaworld-v3"]).arg(&checkpoint).output().unwrap();
    assert!(!refused.status.success());
    assert!(String::from_utf8_lossy(&refused.stderr).contains("--protocol paper only"));
}
