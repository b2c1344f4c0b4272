#![allow(dead_code)]
//! What the trainer's test files share.

use sdvt_trainer::run::{run_training, Learner, RunOptions};
use sdvt_trainer::run_dir::{RunDir, RunInfo};
use std::path::Path;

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

/// Exact resume's two runs under `dir`: `first + then` iterations straight; and `first`
/// iterations, then the run directory reopened, restored into a fresh learner (the run loop's
/// own `Learner::restore`) and `then` more. Returns (straight, resumed, the reopened directory).
pub fn straight_and_resumed<L: Learner>(
    dir: &Path,
    info: &RunInfo,
    (first, then): (u64, u64),
    make: impl Fn(&RunInfo) -> L,
) -> (L, L, RunDir) {
    let options = |n| RunOptions {
        progress: false,
        interim_eval_variants: 2,
        max_iterations: Some(n),
        final_eval: false,
        pool: Default::default(),
    };
    let straight_dir = RunDir::create(&dir.join("straight"), info).unwrap();
    let mut straight = make(info);
    run_training(&mut straight, &straight_dir, info, &options(first + then)).unwrap();
    let split_dir = RunDir::create(&dir.join("split"), info).unwrap();
    let mut head = make(info);
    run_training(&mut head, &split_dir, info, &options(first)).unwrap();
    drop(head);
    let (reopened, reopened_info) = RunDir::open(&dir.join("split")).unwrap();
    let mut resumed = make(&reopened_info);
    assert_eq!(resumed.restore(&reopened).unwrap(), first, "resumed after the last complete iteration");
    run_training(&mut resumed, &reopened, &reopened_info, &options(then)).unwrap();
    (straight, resumed, reopened)
}
