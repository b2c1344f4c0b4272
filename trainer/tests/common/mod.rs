#![allow(dead_code)]
//! What the trainer's test files share.

/// The smallest configuration that still runs every part of an iteration: two slots of two
/// rollouts and tiny networks. Each test file adds its horizon and budgets (later `--set`
/// values win).
pub const TINY: &[&str] = &[
    "num_processes=2",
    "max_rollouts_per_task=2",
    "vae_subsample_elbos=4",
    "vae_subsample_decodes=4",
    "vae_batch_num_trajs=2",
    "ppo_num_minibatch=2",
    "encoder_gru_hidden_size=16",
    "encoder_mixture_layers=[16]",
    "dispersion_layers=[16]",
    "policy_layers=[16]",
    "reward_decoder_layers=[8]",
    "state_decoder_layers=[8]",
    "tbptt_stepsize=5",
    "precollect_len=0",
    "eval_interval=0",
    "save_interval=1",
];

/// [`TINY`] followed by `extra`, as `key=value` settings.
pub fn tiny(extra: &[&str]) -> Vec<String> {
    TINY.iter().chain(extra).map(|s| s.to_string()).collect()
}

/// The same as `--set key=value` command-line arguments.
pub fn tiny_args(extra: &[&str]) -> Vec<String> {
    tiny(extra).into_iter().flat_map(|s| ["--set".to_owned(), s]).collect()
}
