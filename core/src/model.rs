//! The whole agent: encoder, decoders and policy over one VarStore, built from a [`Config`].
//! Variable names are prefixed by their group (`encoder.`, `reward_decoder.`,
//! `state_decoder.`, `policy.`), which is how optimisers and tests select them.

use crate::config::Config;
use crate::decoder::{RewardDecoder, StateDecoder};
use crate::encoder::Encoder;
use crate::policy::Policy;
use tch::{nn, Device, Tensor};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ParamGroup {
    Encoder,
    RewardDecoder,
    StateDecoder,
    Policy,
}

impl ParamGroup {
    pub const ALL: [ParamGroup; 4] =
        [ParamGroup::Encoder, ParamGroup::RewardDecoder, ParamGroup::StateDecoder, ParamGroup::Policy];

    pub fn prefix(self) -> &'static str {
        match self {
            ParamGroup::Encoder => "encoder",
            ParamGroup::RewardDecoder => "reward_decoder",
            ParamGroup::StateDecoder => "state_decoder",
            ParamGroup::Policy => "policy",
        }
    }
}

/// Observation and action sizes as the environment gives them; the networks see
/// `state_dim = obs_dim + 1` (the rollout-end flag is appended by the step protocol).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Dims {
    pub obs_dim: usize,
    pub action_dim: usize,
}

impl Dims {
    pub fn state_dim(&self) -> usize {
        self.obs_dim + 1
    }
}

/// Held while a model seeds libtorch's global generator and draws its initial weights.
pub(crate) fn init_lock() -> std::sync::MutexGuard<'static, ()> {
    static INIT: std::sync::Mutex<()> = std::sync::Mutex::new(());
    INIT.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

#[derive(Debug)]
pub struct SdvtModel {
    pub config: Config,
    pub dims: Dims,
    pub vs: nn::VarStore,
    pub encoder: Encoder,
    /// Absent for RL2 (`disable_decoder`).
    pub reward_decoder: Option<RewardDecoder>,
    pub state_decoder: Option<StateDecoder>,
    pub policy: Policy,
}

impl SdvtModel {
    /// A freshly initialised model; `init_seed` seeds libtorch's generator for the weights.
    /// The generator is global, so construction holds a lock: models built concurrently get
    /// the same weights for the same seed.
    pub fn new(config: &Config, dims: Dims, device: Device, init_seed: u64) -> Self {
        let _guard = init_lock();
        tch::manual_seed(init_seed as i64);
        let vs = nn::VarStore::new(device);
        let root = vs.root();
        let (s, a) = (dims.state_dim(), dims.action_dim);
        let encoder = Encoder::new(&root / ParamGroup::Encoder.prefix(), config, s, a);
        let (reward_decoder, state_decoder) = if config.vae.disable_decoder {
            (None, None)
        } else {
            (
                Some(RewardDecoder::new(&root / ParamGroup::RewardDecoder.prefix(), config, s, a)),
                Some(StateDecoder::new(&root / ParamGroup::StateDecoder.prefix(), config, s, a)),
            )
        };
        let policy = Policy::new(&root / ParamGroup::Policy.prefix(), config, s, a);
        Self { config: config.clone(), dims, vs, encoder, reward_decoder, state_decoder, policy }
    }

    pub fn device(&self) -> Device {
        self.vs.device()
    }

    /// The variables of one group, sorted by name.
    pub fn variables(&self, group: ParamGroup) -> Vec<(String, Tensor)> {
        let prefix = format!("{}.", group.prefix());
        let mut vars: Vec<_> = self.vs.variables().into_iter().filter(|(name, _)| name.starts_with(&prefix)).collect();
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        vars
    }

    pub fn parameter_count(&self, group: ParamGroup) -> i64 {
        self.variables(group).iter().map(|(_, t)| t.numel() as i64).sum()
    }
}
