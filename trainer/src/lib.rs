//! The trainer: environments, rollout collection, PPO, the VAE updates, virtual training,
//! the MAML and PEARL baselines ([`maml`], [`pearl`]), evaluation, logging and checkpointing. `sdvt-train` (src/main.rs, its subcommands in
//! [`cli`]) is its command line.

pub mod adam;
pub mod bare;
pub mod benchmark;
pub mod cli;
pub mod env;
pub mod eval;
pub mod logging;
pub mod maml;
pub mod metaworld;
pub mod native;
pub mod pearl;
pub mod plots;
pub mod ppo;
pub mod rollout;
pub mod run;
pub mod run_dir;
pub mod sampler;
pub mod storage;
pub mod train;
pub mod vae_buffer;
pub mod virtual_training;
