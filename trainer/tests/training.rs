//! Meta-training on the native benchmark with real libtorch: which parameters each phase
//! changes, virtual iterations, and exact resume.
mod common;
use sdvt_core::config::{BenchmarkSpec, Config, SDVT_FAMILY_PRESETS};
use sdvt_core::{Dims, ParamGroup, SdvtModel};
use sdvt_trainer::env::EnvPool;
use sdvt_trainer::native::NativePool;
use sdvt_trainer::run_dir::RunInfo;
use sdvt_trainer::train::Trainer;
use std::collections::HashMap;
use tch::{Device, Tensor};

/// The shared tiny configuration with rollouts of 8 steps.
const EXTRA: &[&str] = &["max_episode_steps=8", "num_vae_updates=2", "ppo_num_epochs=2", "num_frames=160"];

fn info(preset: &str, extra: &[&str]) -> RunInfo {
    let split = sdvt_trainer::native::Split::default_split().unwrap();
    let spec = BenchmarkSpec { name: "native".into(), num_train_tasks: split.train.len() };
    let sets: Vec<String> = common::tiny(&[EXTRA, extra].concat());
    let (config, source) = Config::resolve(preset, Some("cpu"), &spec, &sets).unwrap();
    let pool = NativePool::default_benchmark(config.seed, 1).unwrap();
    let b = pool.benchmark().clone();
    RunInfo { config, source, benchmark: b.record, dims: Dims { obs_dim: b.obs_dim, action_dim: b.action_dim } }
}

fn trainer(info: &RunInfo) -> Trainer {
    tch::set_num_threads(1);
    let pool = NativePool::default_benchmark(info.benchmark.seed, info.config.num_processes).unwrap();
    let model = SdvtModel::new(&info.config, info.dims, Device::Cpu, info.config.seed);
    Trainer::new(model, Box::new(pool))
}

fn snapshot(t: &Trainer) -> HashMap<ParamGroup, Vec<Tensor>> {
    ParamGroup::ALL
        .iter()
        .map(|&g| (g, t.model.variables(g).into_iter().map(|(_, v)| v.detach().copy()).collect()))
        .collect()
}

fn changed(before: &HashMap<ParamGroup, Vec<Tensor>>, t: &Trainer, group: ParamGroup) -> bool {
    let now: Vec<Tensor> = t.model.variables(group).into_iter().map(|(_, v)| v).collect();
    before[&group].iter().zip(&now).any(|(a, b)| !a.equal(b))
}

#[test]
fn each_phase_trains_its_own_parameters_for_every_preset() {
    for preset in SDVT_FAMILY_PRESETS {
        for vae_updates in ["num_vae_updates=2", "num_vae_updates=0"] {
            let info = info(preset, &[vae_updates, "virtual_ratio=0.0"]);
            let mut t = trainer(&info);
            let before = snapshot(&t);
            let stats = t.iteration().unwrap();
            assert!(!stats.updated, "{preset}: iteration 0 only collects");
            for group in ParamGroup::ALL {
                assert!(!changed(&before, &t, group), "{preset}: iteration 0 changed {group:?}");
            }
            let before = snapshot(&t);
            let stats = t.iteration().unwrap();
            assert!(stats.updated);
            assert!(changed(&before, &t, ParamGroup::Policy), "{preset}: PPO did not change the policy");
            let vae = vae_updates.ends_with('2') && preset != "rl2";
            let rl2 = preset == "rl2";
            assert_eq!(changed(&before, &t, ParamGroup::Encoder), vae || rl2, "{preset} {vae_updates}: encoder");
            for decoder in [ParamGroup::RewardDecoder, ParamGroup::StateDecoder] {
                assert_eq!(changed(&before, &t, decoder), vae, "{preset} {vae_updates}: {decoder:?}");
            }
            if vae {
                assert!(
                    stats.vae.contains_key("vae/total") && stats.vae.contains_key("vae/reward"),
                    "{preset}: {:?}",
                    stats.vae
                );
            }
            assert!(stats.ppo.value_loss.is_finite() && stats.ppo.action_loss.is_finite());
        }
    }
}

#[test]
fn a_virtual_iteration_adds_nothing_to_the_vae_buffer_and_trains_on_decoder_rewards() {
    for preset in ["sdvt", "sdvt-lw", "ldm"] {
        let info = info(preset, &["virtual_ratio=0.0"]);
        let mut t = trainer(&info);
        t.iteration().unwrap(); // real: fills the buffer (and LDM's latent pool)
        assert_eq!(t.vae_buffer.len(), 2);
        t.state.virtual_ratio = 1.0;
        let stats = t.iteration().unwrap();
        assert!(stats.is_virtual, "{preset}");
        assert_eq!(t.vae_buffer.len(), 2, "{preset}: a virtual iteration entered the VAE buffer");
        assert!(stats.updated);
        // The policy trained on rewards that the decoder imagined, not on the environment's.
        let (policy, env) = (stats.policy_rewards, stats.env_rewards);
        assert_eq!(policy.len(), env.len());
        assert!(policy.iter().all(|r| (0.0..=10.0).contains(r)), "{preset}: imaginary rewards are clamped to [0, 10]");
        assert_ne!(policy, env, "{preset}");
        // A real iteration trains on the environment's rewards.
        t.state.virtual_ratio = 0.0;
        let stats = t.iteration().unwrap();
        assert!(!stats.is_virtual);
        assert_eq!(stats.policy_rewards, stats.env_rewards);
    }
}

fn all_weights(t: &Trainer) -> Vec<(String, Tensor)> {
    let mut v: Vec<_> = t.model.vs.variables().into_iter().collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}

#[test]
fn resume_continues_exactly() {
    for preset in ["sdvt", "rl2"] {
        let dir = tempfile::tempdir().unwrap();
        let info = info(preset, &["virtual_ratio=0.3"]);
        let (straight, resumed, _) = common::straight_and_resumed(dir.path(), &info, (3, 2), trainer);

        assert_eq!(straight.state.frames, resumed.state.frames);
        assert_eq!(straight.state.iteration, resumed.state.iteration);
        assert_eq!(straight.state.virtual_ratio, resumed.state.virtual_ratio);
        assert_eq!(straight.vae_buffer.len(), resumed.vae_buffer.len());
        assert_eq!(straight.model.policy.normalisers(), resumed.model.policy.normalisers());
        for ((na, a), (nb, b)) in all_weights(&straight).iter().zip(&all_weights(&resumed)) {
            assert_eq!(na, nb);
            let diff = (a - b).abs().max().double_value(&[]);
            assert!(diff <= 1e-6, "{preset}: {na} differs by {diff} after resume");
        }
    }
}

#[test]
fn dense_passes_train_as_libtorchs_do() {
    // Collection on the dense acting copy, the VAE's hand-written GRU and PPO's hand-written
    // policy pass against libtorch's ops everywhere: the same rewards collected and, after the first update, the same weights
    // to float rounding (docs/design.md, "Training passes"). Adam's first steps divide by
    // sqrt(v) + 1e-8, so a weight whose gradient is about 1e-8 moves by a different fraction of
    // the learning rate under rounding alone: one such weight in a thousand may stray.
    for preset in ["sdvt-lw", "varibad", "rl2"] {
        let info = info(preset, &["virtual_ratio=0.0"]);
        let (mut dense, mut libtorch) = (trainer(&info), trainer(&info));
        assert_eq!(dense.pass, sdvt_core::device::Pass::Dense);
        libtorch.pass = sdvt_core::device::Pass::Libtorch;
        for iteration in 0..2 {
            let (a, b) = (dense.iteration().unwrap(), libtorch.iteration().unwrap());
            for (x, y) in a.env_rewards.iter().zip(&b.env_rewards) {
                assert!((x - y).abs() <= 1e-4 * y.abs().max(1.0), "{preset}, iteration {iteration}: reward {x} vs {y}");
            }
        }
        for ((name, a), (_, b)) in all_weights(&dense).iter().zip(&all_weights(&libtorch)) {
            let difference = (a - b).abs();
            let tolerance = 1e-5 * b.abs().max().double_value(&[]).max(1e-3);
            let strays = difference.gt(tolerance).sum(tch::Kind::Int64).int64_value(&[]);
            let allowed = (b.numel() as i64 / 1000).max(1);
            assert!(strays <= allowed, "{preset}: {strays} weights of {name} differ by more than {tolerance:e}");
            let error = (a - b).norm().double_value(&[]) / b.norm().double_value(&[]).max(1e-12);
            assert!(error <= 1e-4, "{preset}: {name} differs by {error:e} (relative) after the first update");
        }
    }
}
