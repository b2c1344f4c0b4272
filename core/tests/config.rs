//! Presets, profiles and overrides: precedence, typed values, and errors that name the key.
use sdvt_core::config::{BenchmarkSpec, Config, ConfigError, VirtualDist, METHOD_PRESETS};

fn bench(name: &str, n_train: usize) -> BenchmarkSpec {
    BenchmarkSpec { name: name.into(), num_train_tasks: n_train }
}

fn resolve(preset: &str, profile: Option<&str>, benchmark: &str, sets: &[&str]) -> Result<Config, ConfigError> {
    let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
    Config::resolve(preset, profile, &bench(benchmark, 10), &sets).map(|(c, _)| c)
}

#[test]
fn every_preset_resolves_on_every_benchmark_and_profile() {
    for preset in METHOD_PRESETS {
        for benchmark in ["native", "metaworld:ML10", "metaworld:ML45", "metaworld:ML1/reach"] {
            for profile in [None, Some("paper"), Some("cpu")] {
                resolve(preset, profile, benchmark, &[])
                    .unwrap_or_else(|e| panic!("{preset} {benchmark} {profile:?}: {e}"));
            }
        }
    }
}

#[test]
fn presets_carry_table_3_and_section_4_7_values() {
    let c = resolve("sdvt", None, "metaworld:ML10", &[]).unwrap();
    assert_eq!(
        (c.vae.vae_mixture_num, c.vae.cat_loss_coeff, c.vae.occ_loss_coeff, c.vae.ext_loss_coeff, c.vae.dropout_rate),
        (10, 1.0, 1.0, 10.0, 0.7)
    );
    assert_eq!((c.max_episode_steps, c.max_rollouts_per_task, c.policy_num_steps()), (500, 10, 5000));
    assert_eq!(
        (c.ppo.lr_policy, c.ppo.policy_eps, c.ppo.ppo_clip_param, c.policy_tau, c.vae.lr_vae),
        (7e-4, 1e-8, 0.1, 0.9, 1e-3)
    );
    assert_eq!((c.num_frames, c.num_processes, c.vae.virtual_ratio_increment), (250_000_000, 10, 0.05));
    let lw = resolve("sdvt-lw", None, "metaworld:ML10", &[]).unwrap();
    assert_eq!((lw.vae.vae_mixture_num, lw.vae.cat_loss_coeff, lw.vae.occ_loss_coeff), (5, 0.5, 0.0));
    let sd = resolve("sd", None, "metaworld:ML10", &[]).unwrap();
    assert_eq!(
        (
            sd.vae.vae_extrapolate,
            sd.vae.ext_loss_coeff,
            sd.vae.virtual_ratio,
            sd.vae.virtual_ratio_increment,
            sd.vae.dropout_rate
        ),
        (false, 0.0, 0.0, 0.0, 0.7)
    );
    let vb = resolve("varibad", None, "metaworld:ML10", &[]).unwrap();
    assert_eq!(
        (vb.vae.vae_mixture, vb.vae.vae_mixture_num, vb.vae.kl_weight, vb.vae.dropout_rate),
        (false, 1, 0.1, 0.0)
    );
    assert_eq!(vb.policy_num_steps(), 5000, "VariBAD uses SDVT's policy_num_steps (fairness)");
    let ldm = resolve("ldm", None, "metaworld:ML10", &[]).unwrap();
    assert_eq!((ldm.vae.dropout_rate, ldm.vae.virtual_ratio, ldm.vae.virtual_dist), (0.7, 0.1, VirtualDist::Ldm));
    let rl2 = resolve("rl2", None, "metaworld:ML10", &[]).unwrap();
    assert!(rl2.vae.disable_decoder && rl2.vae.rlloss_through_encoder);
}

#[test]
fn precedence_is_preset_then_profile_then_benchmark_then_set() {
    // ML45 sets K = N_train for SDVT (benchmark over preset) and latent_dim 10 (benchmark over profile).
    let c = Config::resolve("sdvt", Some("cpu"), &bench("metaworld:ML45", 45), &[]).unwrap().0;
    assert_eq!(
        (c.vae.vae_mixture_num, c.vae.latent_dim, c.vae.num_vae_updates, c.vae.virtual_ratio_increment),
        (45, 10, 20, 0.025)
    );
    // ... but not for the -LW variant, whose K stays 5.
    let lw = Config::resolve("sdvt-lw", Some("paper"), &bench("metaworld:ML45", 45), &[]).unwrap().0;
    assert_eq!(lw.vae.vae_mixture_num, 5);
    // The native benchmark's K for SDVT is its number of training tasks; its default profile is cpu.
    let (n, source) = Config::resolve("sdvt", None, &bench("native", 7), &[]).unwrap();
    assert_eq!((n.vae.vae_mixture_num, n.max_episode_steps, n.max_rollouts_per_task), (7, 100, 4));
    assert_eq!(source.profile, "cpu");
    // `--set key=num_train_tasks` means N_train there too.
    let lw =
        Config::resolve("sdvt-lw", None, &bench("native", 7), &["vae_mixture_num=num_train_tasks".into()]).unwrap();
    assert_eq!(lw.0.vae.vae_mixture_num, 7);
    // The profile overrides the preset's defaults; --set overrides everything.
    let c = resolve(
        "sdvt",
        Some("cpu"),
        "metaworld:ML10",
        &["latent_dim=3", "max_episode_steps=20", "encoder_mixture_layers=[32, 16]", "virtual_dist=none", "lr_vae=1"],
    )
    .unwrap();
    assert_eq!((c.vae.latent_dim, c.max_episode_steps, c.policy_num_steps()), (3, 20, 200));
    assert_eq!(c.vae.encoder_mixture_layers, vec![32, 16]);
    assert_eq!(c.vae.virtual_dist, VirtualDist::None);
    assert_eq!(c.vae.lr_vae, 1.0);
    assert_eq!(c.vae.encoder_gru_hidden_size, 64, "from the cpu profile");
}

#[test]
fn errors_name_the_key() {
    let err = resolve("sdvt", None, "native", &["no_such_key=1"]).unwrap_err();
    assert!(err.to_string().contains("`no_such_key`"), "{err}");
    let err = resolve("sdvt", None, "native", &["latent_dim=five"]).unwrap_err();
    assert!(matches!(&err, ConfigError::WrongType { key, .. } if key == "latent_dim"), "{err}");
    assert!(err.to_string().contains("`latent_dim`"));
    let err = resolve("sdvt", None, "native", &["virtual_dist=\"gauss\""]).unwrap_err();
    assert!(err.to_string().contains("`virtual_dist`") && err.to_string().contains("rms"), "{err}");
    let err = resolve("sdvt", None, "native", &["num_vae_updates=-3"]).unwrap_err();
    assert!(err.to_string().contains("`num_vae_updates`"), "{err}");
    let err = resolve("sdvt", None, "native", &["vae_extrapolate=1"]).unwrap_err();
    assert!(err.to_string().contains("`vae_extrapolate`"), "{err}");
    let err = resolve("sdvt", None, "native", &["policy_num_steps=500"]).unwrap_err();
    assert_eq!(err, ConfigError::DerivedKey);
    let text = err.to_string();
    assert!(
        text.contains("policy_num_steps")
            && text.contains("max_episode_steps")
            && text.contains("max_rollouts_per_task"),
        "{text}"
    );
    let err = resolve("sdvt", None, "native", &["latent_dim"]).unwrap_err();
    assert!(matches!(err, ConfigError::MalformedOverride(_)));
    let err = resolve("sdvt", None, "native", &["dropout_rate=1.5"]).unwrap_err();
    assert!(err.to_string().contains("`dropout_rate`"), "{err}");
    assert_eq!(resolve("sdvtt", None, "native", &[]).unwrap_err(), ConfigError::UnknownPreset("sdvtt".into()));
    assert_eq!(resolve("sdvt", Some("gpu"), "native", &[]).unwrap_err(), ConfigError::UnknownProfile("gpu".into()));
    assert!(matches!(resolve("sdvt", None, "mujoco", &[]).unwrap_err(), ConfigError::UnknownBenchmark(_)));
}

#[test]
fn preset_files_only_use_known_keys_and_document_each_key() {
    // Every key of common.toml has a comment beside it (the paper's symbol and meaning).
    let common = include_str!("../presets/common.toml");
    for line in common.lines().filter(|l| !l.trim_start().starts_with('#') && l.contains('=')) {
        assert!(line.contains('#'), "undocumented key: {line}");
    }
}

#[test]
fn benchmark_names_parse_into_their_kind_and_print_back() {
    use sdvt_core::config::{BenchmarkName, MetaWorldSet};
    let ml1 = BenchmarkName::MetaWorld(MetaWorldSet::Ml1("reach-v3".into()));
    for (text, name) in [
        ("native", BenchmarkName::Native),
        ("metaworld:ML10", BenchmarkName::MetaWorld(MetaWorldSet::Ml10)),
        ("metaworld:ML45", BenchmarkName::MetaWorld(MetaWorldSet::Ml45)),
        ("metaworld:ML1/reach-v3", ml1),
    ] {
        assert_eq!(text.parse::<BenchmarkName>(), Ok(name.clone()));
        assert_eq!(name.to_string(), text);
    }
    for bad in ["atari", "metaworld:ML1/", "metaworld:ML5", "Native", "metaworld:"] {
        assert_eq!(bad.parse::<BenchmarkName>(), Err(ConfigError::UnknownBenchmark(bad.into())), "{bad}");
    }
}

#[test]
fn the_maml_preset_carries_garages_maml_trpo_values() {
    for benchmark in ["native", "metaworld:ML10", "metaworld:ML1/reach"] {
        let c = resolve("maml", None, benchmark, &[]).unwrap();
        assert_eq!(c.maml.maml_hidden_sizes, vec![100, 100], "{benchmark}");
        assert_eq!(
            (c.maml.maml_meta_batch_size, c.maml.maml_episodes_per_task, c.maml.maml_num_grad_updates),
            (20, 10, 1)
        );
        assert_eq!((c.maml.maml_inner_lr, c.maml.maml_max_kl, c.policy_gamma, c.policy_tau), (0.1, 0.01, 0.99, 1.0));
        assert_eq!((c.maml.maml_cg_iters, c.maml.maml_max_backtracks, c.maml.maml_backtrack_ratio), (10, 15, 0.8));
        assert_eq!((c.maml.maml_cg_damping, c.maml.maml_action_scale, c.maml.maml_center_adv), (1e-5, 10.0, true));
        assert_eq!(c.vae.virtual_dist, VirtualDist::None);
    }
    let err = resolve("maml", None, "native", &["maml_backtrack_ratio=1.0"]).unwrap_err();
    assert_eq!(err.to_string(), "`maml_backtrack_ratio`: must be in (0, 1)");
}

#[derive(serde::Deserialize)]
struct Stored {
    #[serde(deserialize_with = "Config::deserialize_stored")]
    config: Config,
}

#[test]
fn a_stored_configuration_without_newer_keys_takes_their_defaults_and_unknown_keys_are_refused() {
    let mut stored = serde_json::to_value(resolve("sdvt-lw", None, "native", &[]).unwrap()).unwrap();
    let map = stored.as_object_mut().unwrap();
    map.retain(|k, _| !k.starts_with("maml_") && k != "imagined_reward_max");
    let read: Stored = serde_json::from_value(serde_json::json!({ "config": stored.clone() })).unwrap();
    assert_eq!(read.config.maml.maml_hidden_sizes, Config::default().maml.maml_hidden_sizes);
    assert_eq!(read.config.vae.imagined_reward_max, 10.0);
    assert_eq!(read.config.vae.vae_mixture_num, 5, "stored keys win");
    stored.as_object_mut().unwrap().insert("no_such_key".into(), 1.into());
    let refused = serde_json::from_value::<Stored>(serde_json::json!({ "config": stored })).err().unwrap();
    assert!(refused.to_string().contains("no_such_key"), "{refused}");
}

#[test]
fn a_stored_configuration_holds_the_common_keys_and_only_the_sections_its_algorithm_reads() {
    let keys = |c: &Config| c.to_table().into_keys().collect::<std::collections::BTreeSet<_>>();
    let read_back = |value: serde_json::Value| -> Config {
        serde_json::from_value::<Stored>(serde_json::json!({ "config": value })).unwrap().config
    };
    let every_key = keys(&Config::default());
    let common = ["seed", "max_episode_steps", "policy_gamma", "policy_tau", "num_processes", "num_frames"];
    for preset in sdvt_core::config::METHOD_PRESETS {
        let resolved = resolve(preset, None, "native", &[]).unwrap();
        let stored = keys(&resolved);
        let sdvt_family = !["maml", "pearl"].contains(&preset);
        assert!(common.iter().all(|k| stored.contains(*k)), "{preset}: {stored:?}");
        assert_eq!(stored.contains("latent_dim") && stored.contains("virtual_ratio"), sdvt_family, "{preset}: vae");
        assert_eq!(stored.contains("lr_policy") && stored.contains("policy_layers"), sdvt_family, "{preset}: ppo");
        assert_eq!(stored.iter().any(|k| k.starts_with("maml_")), preset == "maml", "{preset}: maml");
        assert_eq!(stored.iter().any(|k| k.starts_with("pearl_")), preset == "pearl", "{preset}: pearl");
        assert!(stored.is_subset(&every_key));
        let again = read_back(serde_json::to_value(&resolved).unwrap());
        assert_eq!(again, resolved, "{preset}: the stored form reads back as the same configuration");

        // The same run's configuration as files were written before the sections: every key.
        let mut old = serde_json::to_value(Config::default()).unwrap();
        for (key, value) in resolved.to_table() {
            old[key] = value;
        }
        let from_old = read_back(old);
        assert_eq!(keys(&from_old), every_key, "{preset}: an old file reads as reading everything");
        assert_eq!(
            from_old.to_table().into_iter().filter(|(k, _)| stored.contains(k)).collect::<Vec<_>>(),
            resolved.to_table().into_iter().collect::<Vec<_>>(),
            "{preset}: same values"
        );
    }
}

#[test]
fn the_pearl_preset_carries_garages_values_and_the_cpu_profile_shrinks_them() {
    let c = resolve("pearl", Some("paper"), "metaworld:ML10", &[]).unwrap();
    assert_eq!((c.pearl.pearl_latent_size, c.pearl.pearl_num_train_tasks, c.pearl.pearl_meta_batch_size), (7, 10, 16));
    assert_eq!(
        (c.pearl.pearl_encoder_hidden_sizes.clone(), c.pearl.pearl_net_hidden_sizes.clone()),
        (vec![200; 3], vec![300; 3])
    );
    assert_eq!(
        (c.pearl.pearl_num_initial_steps, c.pearl.pearl_num_tasks_sample, c.pearl.pearl_num_steps_prior),
        (4000, 15, 750)
    );
    assert_eq!((c.pearl.pearl_num_extra_rl_steps_posterior, c.pearl.pearl_num_steps_per_epoch), (750, 4000));
    assert_eq!(
        (c.pearl.pearl_batch_size, c.pearl.pearl_embedding_batch_size, c.pearl.pearl_reward_scale),
        (256, 64, 10.0)
    );
    assert_eq!(
        (c.pearl.pearl_lr, c.pearl.pearl_kl_lambda, c.pearl.pearl_soft_target_tau, c.policy_gamma),
        (3e-4, 0.1, 0.005, 0.99)
    );
    assert_eq!(resolve("pearl", Some("paper"), "metaworld:ML45", &[]).unwrap().pearl.pearl_num_train_tasks, 45);
    assert_eq!(resolve("pearl", Some("paper"), "metaworld:ML1/reach", &[]).unwrap().pearl.pearl_num_train_tasks, 50);
    let cpu = resolve("pearl", None, "native", &[]).unwrap();
    assert_eq!((cpu.pearl.pearl_net_hidden_sizes.clone(), cpu.pearl.pearl_num_steps_per_epoch), (vec![128, 128], 200));
}
