//! Hyperparameters: method presets, size profiles and benchmark defaults as TOML files under
//! `core/presets/`, layered as preset < profile < benchmark < `--set key=value`.
//!
//! Keys are the reference implementation's argument names. Every key has a default in
//! `common.toml`; a layer may only override keys that exist there, with a value of the same type.

use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use toml::{Table, Value};

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum ConfigError {
    #[error("unknown method preset `{0}` (known: {known})", known = METHOD_PRESETS.join(", "))]
    UnknownPreset(String),
    #[error("unknown size profile `{0}` (known: paper, cpu)")]
    UnknownProfile(String),
    #[error("unknown benchmark `{0}` (known: native, metaworld:ML1/<task>, metaworld:ML10, metaworld:ML45)")]
    UnknownBenchmark(String),
    #[error("unknown configuration key `{key}` in {source_name}")]
    UnknownKey { key: String, source_name: String },
    #[error("`{key}` in {source_name}: expected {expected}, got `{value}`")]
    WrongType { key: String, source_name: String, expected: String, value: String },
    #[error("`policy_num_steps` is derived (= max_episode_steps x max_rollouts_per_task, one meta-episode per process per iteration); set max_episode_steps or max_rollouts_per_task instead")]
    DerivedKey,
    #[error("malformed override `{0}`: expected key=value")]
    MalformedOverride(String),
    #[error("`{key}`: {reason}")]
    Invalid { key: String, reason: String },
    #[error("preset file {file}: {reason}")]
    PresetFile { file: String, reason: String },
}

pub const METHOD_PRESETS: [&str; 9] = ["sdvt", "sdvt-lw", "sd", "sd-lw", "ldm", "varibad", "rl2", "maml", "pearl"];
/// The baselines outside the SDVT family, with models and checkpoints of their own
/// (`crate::maml`, `crate::pearl`).
pub const MAML_PRESET: &str = "maml";
pub const PEARL_PRESET: &str = "pearl";
pub const BASELINE_PRESETS: [&str; 2] = [MAML_PRESET, PEARL_PRESET];
/// The presets that share SDVT's encoder, decoders and policy (all but MAML and PEARL).
pub const SDVT_FAMILY_PRESETS: [&str; 7] = ["sdvt", "sdvt-lw", "sd", "sd-lw", "ldm", "varibad", "rl2"];
pub const SIZE_PROFILES: [&str; 2] = ["paper", "cpu"];

const COMMON: &str = include_str!("../presets/common.toml");

fn method_file(name: &str) -> Option<&'static str> {
    Some(match name {
        "sdvt" => include_str!("../presets/methods/sdvt.toml"),
        "sdvt-lw" => include_str!("../presets/methods/sdvt-lw.toml"),
        "sd" => include_str!("../presets/methods/sd.toml"),
        "sd-lw" => include_str!("../presets/methods/sd-lw.toml"),
        "ldm" => include_str!("../presets/methods/ldm.toml"),
        "varibad" => include_str!("../presets/methods/varibad.toml"),
        "rl2" => include_str!("../presets/methods/rl2.toml"),
        "maml" => include_str!("../presets/methods/maml.toml"),
        "pearl" => include_str!("../presets/methods/pearl.toml"),
        _ => return None,
    })
}

fn profile_file(name: &str) -> Option<&'static str> {
    Some(match name {
        "paper" => include_str!("../presets/profiles/paper.toml"),
        "cpu" => include_str!("../presets/profiles/cpu.toml"),
        _ => return None,
    })
}

/// A benchmark by name, as the command line and run records spell it: `native`,
/// `metaworld:ML10`, `metaworld:ML45` or `metaworld:ML1/<task>`. This is the only parser of
/// those names; the trainer's registry (`trainer/src/benchmark.rs`) picks the pool from it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum BenchmarkName {
    Native,
    MetaWorld(MetaWorldSet),
}

/// A Meta-World benchmark: one task class (ML1) or the fixed train and test classes of ML10
/// or ML45.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum MetaWorldSet {
    Ml1(String),
    Ml10,
    Ml45,
}

impl MetaWorldSet {
    /// The name without the `metaworld:` prefix, as Meta-World's worker builds it: `ML10`,
    /// `ML45`, `ML1/<task>`.
    pub fn short_name(&self) -> String {
        match self {
            MetaWorldSet::Ml1(task) => format!("ML1/{task}"),
            MetaWorldSet::Ml10 => "ML10".into(),
            MetaWorldSet::Ml45 => "ML45".into(),
        }
    }
}

impl std::str::FromStr for BenchmarkName {
    type Err = ConfigError;

    fn from_str(name: &str) -> Result<Self, ConfigError> {
        let unknown = || ConfigError::UnknownBenchmark(name.into());
        if name == "native" {
            return Ok(BenchmarkName::Native);
        }
        let set = match name.strip_prefix("metaworld:").ok_or_else(unknown)? {
            "ML10" => MetaWorldSet::Ml10,
            "ML45" => MetaWorldSet::Ml45,
            rest => match rest.strip_prefix("ML1/") {
                Some(task) if !task.is_empty() => MetaWorldSet::Ml1(task.into()),
                _ => return Err(unknown()),
            },
        };
        Ok(BenchmarkName::MetaWorld(set))
    }
}

impl std::fmt::Display for BenchmarkName {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            BenchmarkName::Native => f.write_str("native"),
            BenchmarkName::MetaWorld(set) => write!(f, "metaworld:{}", set.short_name()),
        }
    }
}

/// A benchmark as the configuration sees it: its name and the facts its defaults depend on.
#[derive(Debug, Clone, PartialEq)]
pub struct BenchmarkSpec {
    /// A [`BenchmarkName`] as text.
    pub name: String,
    /// N_train, which K takes for SDVT and SD.
    pub num_train_tasks: usize,
}

impl BenchmarkSpec {
    fn file(&self) -> Result<(&'static str, &'static str), ConfigError> {
        Ok(match self.name.parse()? {
            BenchmarkName::Native => ("benchmarks/native.toml", include_str!("../presets/benchmarks/native.toml")),
            BenchmarkName::MetaWorld(MetaWorldSet::Ml10) => {
                ("benchmarks/metaworld-ml10.toml", include_str!("../presets/benchmarks/metaworld-ml10.toml"))
            }
            BenchmarkName::MetaWorld(MetaWorldSet::Ml45) => {
                ("benchmarks/metaworld-ml45.toml", include_str!("../presets/benchmarks/metaworld-ml45.toml"))
            }
            BenchmarkName::MetaWorld(MetaWorldSet::Ml1(_)) => {
                ("benchmarks/metaworld-ml1.toml", include_str!("../presets/benchmarks/metaworld-ml1.toml"))
            }
        })
    }

    /// The size profile used when the user names none (native -> cpu, Meta-World -> paper).
    pub fn default_profile(&self) -> Result<String, ConfigError> {
        let (file, text) = self.file()?;
        let table = parse_table(file, text)?;
        table
            .get("benchmark")
            .and_then(|b| b.get("default_profile"))
            .and_then(Value::as_str)
            .map(str::to_owned)
            .ok_or_else(|| ConfigError::PresetFile {
                file: file.into(),
                reason: "missing [benchmark].default_profile".into(),
            })
    }
}

/// How virtual training draws its imaginary tasks (docs/method.md, "Virtual training"; the
/// preset key `virtual_dist`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum VirtualDist {
    /// SDVT: subtask compositions drawn around the running mean composition.
    Rms,
    /// LDM: mixtures of earlier tasks' latents.
    Ldm,
    /// No virtual training.
    None,
}

/// Every hyperparameter, under the reference's argument name (the TOML files and `--set` name
/// them flat, as the reference does). See `presets/common.toml` for the meaning and the paper's
/// symbol of each key. In code the keys sit in typed sections (docs/design.md, "Configuration"):
/// the common keys at the top, then SDVT's context model, the policy and PPO, MAML and PEARL. A
/// stored configuration (run.json, a checkpoint's manifest) holds the common keys and only the
/// sections its algorithm reads ([`Config::resolve`] marks them); read one with
/// [`Config::deserialize_stored`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Config {
    pub seed: u64,
    pub max_episode_steps: usize,
    pub max_rollouts_per_task: usize,
    pub policy_gamma: f64,
    pub policy_tau: f64,
    pub policy_init_std: f64,
    pub num_processes: usize,
    pub num_frames: u64,
    pub eval_interval: usize,
    pub save_interval: usize,
    pub log_interval: usize,

    #[serde(flatten, skip_serializing_if = "Section::is_unread")]
    pub vae: Section<VaeConfig>,
    #[serde(flatten, skip_serializing_if = "Section::is_unread")]
    pub ppo: Section<PpoConfig>,
    #[serde(flatten, skip_serializing_if = "Section::is_unread")]
    pub maml: Section<MamlConfig>,
    #[serde(flatten, skip_serializing_if = "Section::is_unread")]
    pub pearl: Section<PearlConfig>,
}

/// SDVT's context model and its training: the method switches, the GMVAE / VAE loss and its
/// updates, the encoder's and decoders' sizes, and virtual training. Read by every method of
/// the SDVT family (RL2 reads the encoder's keys and the switches that turn the rest off).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VaeConfig {
    pub vae_mixture: bool,
    pub vae_extrapolate: bool,
    pub disable_decoder: bool,
    pub rlloss_through_encoder: bool,
    pub lr_vae: f64,
    pub vae_subsample_elbos: usize,
    pub vae_subsample_decodes: usize,
    pub size_vae_buffer: usize,
    pub vae_batch_num_trajs: usize,
    pub cat_loss_coeff: f64,
    pub gauss_loss_coeff: f64,
    pub rew_loss_coeff: f64,
    pub state_loss_coeff: f64,
    pub occ_loss_coeff: f64,
    pub ext_loss_coeff: f64,
    pub kl_weight: f64,
    pub gumbel_temperature: f64,
    pub num_vae_updates: usize,
    pub vae_mixture_num: usize,
    pub latent_dim: usize,
    pub dropout_rate: f64,
    pub tbptt_stepsize: usize,
    pub precollect_len: u64,
    pub encoder_gru_hidden_size: usize,
    pub action_embedding_size: usize,
    pub state_embedding_size: usize,
    pub reward_embedding_size: usize,
    pub encoder_mixture_layers: Vec<usize>,
    pub dispersion_layers: Vec<usize>,
    pub reward_decoder_layers: Vec<usize>,
    pub state_decoder_layers: Vec<usize>,
    pub virtual_ratio: f64,
    pub virtual_ratio_increment: f64,
    pub virtual_dist: VirtualDist,
    pub scale_virtual_ratio_to_run: bool,
    pub imagined_reward_max: f64,
}

/// The SDVT family's policy network and its PPO updates (the GAE lambda and the initial action
/// std are common keys: MAML reads them too).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PpoConfig {
    pub pass_prob_to_policy: bool,
    pub policy_state_embedding_dim: usize,
    pub policy_latent_embedding_dim: usize,
    pub policy_prob_embedding_dim: usize,
    pub policy_layers: Vec<usize>,
    pub lr_policy: f64,
    pub policy_eps: f64,
    pub ppo_num_epochs: usize,
    pub ppo_num_minibatch: usize,
    pub ppo_clip_param: f64,
    pub policy_min_std: f64,
    pub policy_max_std: f64,
    pub policy_entropy_coef: f64,
    pub policy_value_loss_coef: f64,
    pub policy_max_grad_norm: f64,
    pub norm_rew_for_policy: bool,
}

/// MAML-TRPO (preset `maml`; docs/method.md, "MAML").
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MamlConfig {
    pub maml_hidden_sizes: Vec<usize>,
    pub maml_meta_batch_size: usize,
    pub maml_episodes_per_task: usize,
    pub maml_inner_lr: f64,
    pub maml_num_grad_updates: usize,
    pub maml_max_kl: f64,
    pub maml_cg_iters: usize,
    pub maml_cg_damping: f64,
    pub maml_backtrack_ratio: f64,
    pub maml_max_backtracks: usize,
    pub maml_center_adv: bool,
    pub maml_action_scale: f64,
}

/// PEARL (preset `pearl`; docs/method.md, "PEARL").
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PearlConfig {
    pub pearl_latent_size: usize,
    pub pearl_encoder_hidden_sizes: Vec<usize>,
    pub pearl_net_hidden_sizes: Vec<usize>,
    pub pearl_num_train_tasks: usize,
    pub pearl_meta_batch_size: usize,
    pub pearl_num_initial_steps: usize,
    pub pearl_num_tasks_sample: usize,
    pub pearl_num_steps_prior: usize,
    pub pearl_num_extra_rl_steps_posterior: usize,
    pub pearl_num_steps_per_epoch: usize,
    pub pearl_batch_size: usize,
    pub pearl_embedding_batch_size: usize,
    pub pearl_reward_scale: f64,
    pub pearl_lr: f64,
    pub pearl_kl_lambda: f64,
    pub pearl_soft_target_tau: f64,
    pub pearl_replay_buffer_size: usize,
}

/// One section of a [`Config`] and whether the run's algorithm reads it. It reads as its keys
/// (`config.vae.latent_dim`); in a stored configuration an unread section is left out, and two
/// unread sections are equal whatever their values.
#[derive(Debug, Clone)]
pub struct Section<T> {
    keys: T,
    read: bool,
}

impl<T> Section<T> {
    fn is_unread(&self) -> bool {
        !self.read
    }
}

impl<T: PartialEq> PartialEq for Section<T> {
    fn eq(&self, other: &Self) -> bool {
        self.read == other.read && (!self.read || self.keys == other.keys)
    }
}

impl<T> std::ops::Deref for Section<T> {
    type Target = T;
    fn deref(&self) -> &T {
        &self.keys
    }
}

impl<T> std::ops::DerefMut for Section<T> {
    fn deref_mut(&mut self) -> &mut T {
        &mut self.keys
    }
}

impl<T: Serialize> Serialize for Section<T> {
    fn serialize<S: serde::Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        self.keys.serialize(serializer)
    }
}

impl<'de, T: Deserialize<'de>> Deserialize<'de> for Section<T> {
    fn deserialize<D: serde::Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        Ok(Section { keys: T::deserialize(deserializer)?, read: true })
    }
}

/// Which sections an algorithm reads, by the preset that names it.
fn sections_read_by(preset: &str) -> [bool; 4] {
    match preset {
        MAML_PRESET => [false, false, true, false],
        PEARL_PRESET => [false, false, false, true],
        _ => [true, true, false, false],
    }
}

impl Default for Config {
    /// `common.toml` as it is: every key's shared default.
    fn default() -> Self {
        let table = parse_table("common.toml", COMMON).expect("common.toml parses");
        Value::Table(table).try_into().expect("common.toml holds every key")
    }
}

/// Where a resolved configuration came from, recorded in checkpoints.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ConfigSource {
    pub preset: String,
    pub profile: String,
    pub benchmark: String,
    pub overrides: Vec<String>,
}

/// The value a benchmark file or `--set` gives an integer key for the benchmark's number of
/// training tasks N_train (SDVT's K = N_train).
const NUM_TRAIN_TASKS: &str = "num_train_tasks";

impl Config {
    /// A stored configuration (a checkpoint manifest, run.json): a key written before it existed
    /// takes its `common.toml` default, and so do the keys of a section the file leaves out (one
    /// its algorithm does not read); an unknown key is still refused. A section counts as read
    /// when the file holds any of its keys, so a file written before the sections existed (every
    /// key) reads as a configuration whose algorithm reads them all. For
    /// `#[serde(deserialize_with)]`.
    pub fn deserialize_stored<'de, D: serde::Deserializer<'de>>(stored: D) -> Result<Config, D::Error> {
        use serde::de::Error;
        let stored = serde_json::Map::<String, serde_json::Value>::deserialize(stored)?;
        let default = Config::default();
        let defaults = default.to_table();
        if let Some(unknown) = stored.keys().find(|key| !defaults.contains_key(*key)) {
            return Err(D::Error::custom(format!("unknown configuration key `{unknown}`")));
        }
        let mut merged: serde_json::Map<_, _> = defaults.into_iter().collect();
        merged.extend(stored.clone());
        let mut config: Config = serde_json::from_value(serde_json::Value::Object(merged)).map_err(D::Error::custom)?;
        let keys = default.section_keys();
        for (read, keys) in config.read_flags().into_iter().zip(keys) {
            *read = keys.iter().any(|key| stored.contains_key(key));
        }
        Ok(config)
    }

    /// The sections' read flags, in declaration order (vae, ppo, maml, pearl).
    fn read_flags(&mut self) -> [&mut bool; 4] {
        [&mut self.vae.read, &mut self.ppo.read, &mut self.maml.read, &mut self.pearl.read]
    }

    /// Each section's keys, in the order of [`Config::read_flags`].
    fn section_keys(&self) -> [Vec<String>; 4] {
        fn keys(section: &impl Serialize) -> Vec<String> {
            match serde_json::to_value(section) {
                Ok(serde_json::Value::Object(map)) => map.into_iter().map(|(key, _)| key).collect(),
                _ => Vec::new(),
            }
        }
        [keys(&*self.vae), keys(&*self.ppo), keys(&*self.maml), keys(&*self.pearl)]
    }

    /// Resolve `preset < profile < benchmark < overrides`. `profile = None` takes the
    /// benchmark's default profile. Overrides are `key=value` strings.
    pub fn resolve(
        preset: &str,
        profile: Option<&str>,
        benchmark: &BenchmarkSpec,
        overrides: &[String],
    ) -> Result<(Config, ConfigSource), ConfigError> {
        let method_text = method_file(preset).ok_or_else(|| ConfigError::UnknownPreset(preset.into()))?;
        let profile = match profile {
            Some(p) => p.to_owned(),
            None => benchmark.default_profile()?,
        };
        let profile_text = profile_file(&profile).ok_or_else(|| ConfigError::UnknownProfile(profile.clone()))?;
        let (bench_file, bench_text) = benchmark.file()?;

        let mut table = parse_table("common.toml", COMMON)?;
        let method_name = format!("methods/{preset}.toml");
        overlay(&mut table, &parse_table(&method_name, method_text)?, &method_name)?;
        let profile_name = format!("profiles/{profile}.toml");
        overlay(&mut table, &parse_table(&profile_name, profile_text)?, &profile_name)?;

        let bench = parse_table(bench_file, bench_text)?;
        let mut bench_layer = bench.get("values").and_then(Value::as_table).cloned().unwrap_or_default();
        if let Some(per_preset) = bench.get("preset").and_then(|p| p.get(preset)).and_then(Value::as_table) {
            bench_layer.extend(per_preset.clone());
        }
        for (_, value) in bench_layer.iter_mut() {
            if value.as_str() == Some(NUM_TRAIN_TASKS) {
                *value = Value::Integer(benchmark.num_train_tasks as i64);
            }
        }
        overlay(&mut table, &bench_layer, bench_file)?;

        for item in overrides {
            let (key, raw) = item.split_once('=').ok_or_else(|| ConfigError::MalformedOverride(item.clone()))?;
            let key = key.trim();
            if key == "policy_num_steps" {
                return Err(ConfigError::DerivedKey);
            }
            let existing = table
                .get(key)
                .ok_or_else(|| ConfigError::UnknownKey { key: key.into(), source_name: "--set".into() })?;
            let value = match raw.trim() {
                NUM_TRAIN_TASKS => Value::Integer(benchmark.num_train_tasks as i64),
                raw => parse_override_value(raw, existing),
            };
            let mut layer = Table::new();
            layer.insert(key.to_owned(), value);
            overlay(&mut table, &layer, "--set")?;
        }

        let mut config = Config::from_table(table)?;
        for (read, reads) in config.read_flags().into_iter().zip(sections_read_by(preset)) {
            *read = reads;
        }
        config.validate()?;
        let source = ConfigSource {
            preset: preset.into(),
            profile,
            benchmark: benchmark.name.clone(),
            overrides: overrides.to_vec(),
        };
        Ok((config, source))
    }

    /// The typed configuration of a resolved table. Each section is read on its own first, so
    /// that a bad value's error names its key (serde loses the key inside a flattened section).
    fn from_table(table: Table) -> Result<Config, ConfigError> {
        let fail = |e: toml::de::Error| ConfigError::PresetFile {
            file: "resolved configuration".into(),
            reason: e.to_string(),
        };
        let value = Value::Table(table);
        VaeConfig::deserialize(value.clone()).map_err(fail)?;
        PpoConfig::deserialize(value.clone()).map_err(fail)?;
        MamlConfig::deserialize(value.clone()).map_err(fail)?;
        PearlConfig::deserialize(value.clone()).map_err(fail)?;
        value.try_into().map_err(fail)
    }

    /// Steps per process per iteration: one meta-episode (H x n_roll).
    pub fn policy_num_steps(&self) -> usize {
        self.max_episode_steps * self.max_rollouts_per_task
    }

    /// Every key its algorithm reads and its value, for logs and manifests.
    pub fn to_table(&self) -> BTreeMap<String, serde_json::Value> {
        match serde_json::to_value(self) {
            Ok(serde_json::Value::Object(map)) => map.into_iter().collect(),
            _ => BTreeMap::new(),
        }
    }

    fn validate(&self) -> Result<(), ConfigError> {
        let invalid = |key: &str, reason: &str| Err(ConfigError::Invalid { key: key.into(), reason: reason.into() });
        if self.vae.vae_mixture_num == 0 {
            return invalid("vae_mixture_num", "must be at least 1");
        }
        if !self.vae.vae_mixture && self.vae.vae_mixture_num != 1 {
            return invalid("vae_mixture_num", "must be 1 without a GMVAE (vae_mixture = false)");
        }
        if self.vae.vae_extrapolate && !self.vae.vae_mixture {
            return invalid("vae_extrapolate", "the dispersion MLP needs the GMVAE (vae_mixture = true)");
        }
        if self.vae.latent_dim == 0 {
            return invalid("latent_dim", "must be at least 1");
        }
        if !(0.0..1.0).contains(&self.vae.dropout_rate) {
            return invalid("dropout_rate", "must be in [0, 1)");
        }
        if self.vae.gumbel_temperature <= 0.0 {
            return invalid("gumbel_temperature", "must be positive");
        }
        if !(self.ppo.policy_min_std > 0.0 && self.ppo.policy_min_std < self.ppo.policy_max_std) {
            return invalid("policy_min_std", "must be positive and below policy_max_std");
        }
        if self.ppo.policy_layers.is_empty() {
            return invalid("policy_layers", "needs at least one hidden layer");
        }
        if self.max_episode_steps == 0 || self.max_rollouts_per_task == 0 {
            return invalid("max_episode_steps", "H and n_roll must be positive");
        }
        if self.vae.tbptt_stepsize == 0 {
            return invalid("tbptt_stepsize", "must be positive");
        }
        if self.maml.maml_hidden_sizes.is_empty() {
            return invalid("maml_hidden_sizes", "needs at least one hidden layer");
        }
        if self.maml.maml_meta_batch_size == 0 || self.maml.maml_episodes_per_task == 0 {
            return invalid("maml_meta_batch_size", "tasks and episodes per task must be positive");
        }
        if self.maml.maml_max_kl.is_nan() || self.maml.maml_max_kl <= 0.0 {
            return invalid("maml_max_kl", "must be positive");
        }
        if !(0.0..1.0).contains(&self.maml.maml_backtrack_ratio) || self.maml.maml_backtrack_ratio == 0.0 {
            return invalid("maml_backtrack_ratio", "must be in (0, 1)");
        }
        if self.pearl.pearl_latent_size == 0 || self.pearl.pearl_net_hidden_sizes.is_empty() {
            return invalid("pearl_latent_size", "z and the SAC networks need a positive size");
        }
        if self.pearl.pearl_num_train_tasks == 0
            || self.pearl.pearl_meta_batch_size == 0
            || self.pearl.pearl_batch_size == 0
        {
            return invalid("pearl_meta_batch_size", "instances and batches must be positive");
        }
        if self.pearl.pearl_embedding_batch_size == 0 || self.pearl.pearl_replay_buffer_size == 0 {
            return invalid("pearl_embedding_batch_size", "context batches and buffers must be positive");
        }
        if self.maml.maml_action_scale.is_nan() || self.maml.maml_action_scale <= 0.0 {
            return invalid("maml_action_scale", "must be positive");
        }
        Ok(())
    }
}

fn parse_table(file: &str, text: &str) -> Result<Table, ConfigError> {
    text.parse::<Table>().map_err(|e| ConfigError::PresetFile { file: file.into(), reason: e.to_string() })
}

/// A `--set` value is read as TOML, except for string keys, which take the text as it is.
fn parse_override_value(raw: &str, existing: &Value) -> Value {
    match format!("v = {raw}").parse::<Table>() {
        Ok(mut t) if !existing.is_str() => t.remove("v").unwrap_or(Value::String(raw.into())),
        // Unparsable (or a string key): keep the text; `overlay` rejects it for a non-string key.
        _ => Value::String(raw.trim_matches('"').into()),
    }
}

/// Write `layer` over `base`; every key must already exist and keep its type (integers are
/// accepted where a float is expected).
fn overlay(base: &mut Table, layer: &Table, source_name: &str) -> Result<(), ConfigError> {
    for (key, value) in layer {
        if key == "policy_num_steps" {
            return Err(ConfigError::DerivedKey);
        }
        let existing = base
            .get(key)
            .ok_or_else(|| ConfigError::UnknownKey { key: key.clone(), source_name: source_name.into() })?;
        let value = coerce(existing, value).ok_or_else(|| ConfigError::WrongType {
            key: key.clone(),
            source_name: source_name.into(),
            expected: type_name(existing).into(),
            value: value.to_string(),
        })?;
        base.insert(key.clone(), value);
    }
    Ok(())
}

fn coerce(existing: &Value, value: &Value) -> Option<Value> {
    match (existing, value) {
        (Value::Float(_), Value::Integer(i)) => Some(Value::Float(*i as f64)),
        (Value::Integer(_), Value::Integer(i)) if *i >= 0 => Some(value.clone()),
        (Value::Integer(_), Value::Float(f)) if f.fract() == 0.0 && *f >= 0.0 && *f < 9.0e15 => {
            Some(Value::Integer(*f as i64))
        }
        (Value::Array(_), Value::Array(items)) if items.iter().all(|v| v.as_integer().is_some_and(|i| i > 0)) => {
            Some(value.clone())
        }
        (Value::Float(_), Value::Float(_))
        | (Value::Boolean(_), Value::Boolean(_))
        | (Value::String(_), Value::String(_)) => Some(value.clone()),
        _ => None,
    }
}

fn type_name(value: &Value) -> &'static str {
    match value {
        Value::Integer(_) => "a non-negative integer",
        Value::Float(_) => "a number",
        Value::Boolean(_) => "true or false",
        Value::String(_) => "a string",
        Value::Array(_) => "a list of positive integers such as [64, 64]",
        _ => "a value",
    }
}
