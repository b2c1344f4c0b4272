//! sdvt-core: the SDVT model written once and shared by the trainer and the server.
//!
//! * [`config`]: presets, size profiles, benchmark defaults and `--set` overrides;
//! * [`encoder`], [`decoder`], [`policy`] and [`model`]: the networks;
//! * [`losses`]: every ELBO term and the combined VAE loss;
//! * [`sequence`] and [`policy_pass`]: the encoder over training sequences and the policy over
//!   PPO minibatches, by libtorch's graph or by the hand-written CPU passes;
//! * [`protocol`]: the step protocol (batched single-step API) used for acting, on the libtorch
//!   model or on its dense CPU copy (`dense`: packed weights, kernels, the helper thread);
//! * [`maml`]: MAML's Gaussian MLP policy and inner-loop adaptation (the baseline preset `maml`);
//! * [`pearl`]: PEARL's context encoder and SAC networks (the baseline preset `pearl`);
//! * [`baselines`]: MAML and PEARL agents stepped by the step protocol (evaluation, serving);
//! * [`noise`]: the seeded random streams and the session-seed function;
//! * [`checkpoint`]: the self-describing, verified checkpoint format.

pub mod baselines;
pub mod checkpoint;
pub mod config;
pub mod decoder;
mod dense;
pub mod device;
pub mod encoder;
pub mod losses;
pub mod maml;
pub mod model;
pub mod nets;
pub mod noise;
pub mod normaliser;
pub mod pearl;
pub mod policy;
pub mod policy_pass;
pub mod protocol;
pub mod sequence;
pub mod test_hooks;

pub use config::{BenchmarkSpec, Config, ConfigError, ConfigSource};
pub use model::{Dims, ParamGroup, SdvtModel};
