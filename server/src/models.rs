//! The model registry. libtorch weights live on the inference thread (its tensors are not
//! `Sync`); everywhere else a loaded checkpoint is an `Arc<ModelMeta>`: its id, sha256, manifest,
//! sizes and the dense copy of its acting weights. A model is an SDVT-family checkpoint or a
//! MAML or PEARL one (docs/serving.md, "MAML and PEARL sessions"). A session holds the `Arc` of the generation
//! it started with, and the inference thread keeps a generation's weights while any `Arc` to it
//! lives, so reloading a model swaps the registry's `Arc` and never disturbs open sessions (of
//! that model or any other).

use crate::errors::{quoted, ApiError};
use crate::replies::ModelReply;
use sdvt_core::baselines::BaselineModel;
use sdvt_core::checkpoint::{BaselineManifest, Checkpoint, CheckpointInfo, BASELINE_PRESETS};
use sdvt_core::protocol::DenseModel;
use sdvt_core::{Config, Dims};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, RwLock, Weak};

/// Model names appear in URLs: letters, digits, `.`, `_` and `-`.
pub fn valid_model_name(name: &str) -> bool {
    !name.is_empty() && name.len() <= 128 && name.bytes().all(|b| b.is_ascii_alphanumeric() || b"._-".contains(&b))
}

/// One loaded checkpoint (one generation of a model).
#[derive(Debug)]
pub struct ModelMeta {
    /// Unique per load in this process: the inference thread's key for the weights.
    pub key: u64,
    pub id: String,
    pub path: PathBuf,
    /// sha256 of manifest.json.
    pub sha256: String,
    pub info: CheckpointInfo,
    pub config: Config,
    /// The checkpoint's manifest, as compact JSON.
    pub manifest_json: String,
    pub dims: Dims,
    pub hidden_size: usize,
    pub num_subtasks: usize,
    pub latent_dim: usize,
    /// The acting weights for small CPU batches (None on other devices or when disabled);
    /// shared with the inference thread, and used on the caller's thread at rest.
    pub dense: Option<Arc<DenseModel>>,
    /// MAML: the length of each parameter tensor of θ, in order (a snapshot's adapted
    /// parameters must match them); empty for other models.
    pub param_lens: Vec<usize>,
}

/// Keys of loaded generations, unique in this process.
static NEXT_KEY: AtomicU64 = AtomicU64::new(1);

impl ModelMeta {
    /// An SDVT-family checkpoint as loaded as model `id` from `path`, with the dense copy of
    /// its acting weights where the inference thread keeps one.
    pub fn sdvt(id: &str, path: &Path, loaded: &Checkpoint, dense: Option<Arc<DenseModel>>) -> Arc<ModelMeta> {
        let (manifest, encoder) = (&loaded.manifest, &loaded.model.encoder);
        Arc::new(ModelMeta {
            key: NEXT_KEY.fetch_add(1, Ordering::Relaxed),
            id: id.to_owned(),
            path: path.to_owned(),
            sha256: loaded.sha256.clone(),
            info: manifest.info.clone(),
            config: manifest.config.clone(),
            manifest_json: serde_json::to_string(manifest).unwrap_or_default(),
            dims: loaded.model.dims,
            hidden_size: encoder.hidden_size,
            num_subtasks: encoder.num_subtasks,
            latent_dim: encoder.latent_dim,
            dense,
            param_lens: Vec::new(),
        })
    }

    /// A MAML or PEARL checkpoint as loaded as model `id` from `path` (no GRU, no subtasks;
    /// MAML's θ lengths are kept to check snapshots against).
    pub fn baseline(
        id: &str,
        path: &Path,
        model: &BaselineModel,
        manifest: &BaselineManifest,
        sha256: String,
    ) -> Arc<ModelMeta> {
        let param_lens = match model {
            BaselineModel::Maml(policy) => policy.params().iter().map(|p| p.numel()).collect(),
            BaselineModel::Pearl(_) => Vec::new(),
        };
        Arc::new(ModelMeta {
            key: NEXT_KEY.fetch_add(1, Ordering::Relaxed),
            id: id.to_owned(),
            path: path.to_owned(),
            sha256,
            info: manifest.info.clone(),
            config: manifest.config.clone(),
            manifest_json: serde_json::to_string(manifest).unwrap_or_default(),
            dims: manifest.dims,
            hidden_size: 0,
            num_subtasks: 0,
            latent_dim: model.actor().z_dim(),
            dense: None,
            param_lens,
        })
    }

    /// A MAML or PEARL checkpoint: its sessions are stepped by `sdvt_core::baselines`.
    pub fn is_baseline(&self) -> bool {
        BASELINE_PRESETS.contains(&self.info.source.preset.as_str())
    }
}

/// One served model: its checkpoint directory and the generation new sessions get.
#[derive(Debug)]
pub struct ModelEntry {
    pub id: String,
    pub path: PathBuf,
    current: RwLock<Arc<ModelMeta>>,
    /// Earlier generations still used by open sessions (restores of their snapshots need them).
    previous: Mutex<Vec<Weak<ModelMeta>>>,
    open_sessions: AtomicU64,
    /// Serialises reloads of this model.
    pub reload_lock: tokio::sync::Mutex<()>,
}

fn read<T>(lock: &RwLock<T>) -> std::sync::RwLockReadGuard<'_, T> {
    lock.read().unwrap_or_else(|poisoned| poisoned.into_inner())
}

impl ModelEntry {
    pub fn new(meta: Arc<ModelMeta>) -> Self {
        Self {
            id: meta.id.clone(),
            path: meta.path.clone(),
            current: RwLock::new(meta),
            previous: Mutex::new(Vec::new()),
            open_sessions: AtomicU64::new(0),
            reload_lock: tokio::sync::Mutex::new(()),
        }
    }

    pub fn current(&self) -> Arc<ModelMeta> {
        read(&self.current).clone()
    }

    /// Make `meta` the generation new sessions get.
    pub fn swap(&self, meta: Arc<ModelMeta>) {
        let old = {
            let mut current = self.current.write().unwrap_or_else(|poisoned| poisoned.into_inner());
            std::mem::replace(&mut *current, meta)
        };
        let mut previous = self.previous.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
        previous.retain(|w| w.strong_count() > 0);
        previous.push(Arc::downgrade(&old));
    }

    /// The generation with this checkpoint sha256, if it is current or still used.
    pub fn find(&self, sha256: &str) -> Option<Arc<ModelMeta>> {
        let current = self.current();
        if current.sha256 == sha256 {
            return Some(current);
        }
        let previous = self.previous.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
        previous.iter().filter_map(Weak::upgrade).find(|m| m.sha256 == sha256)
    }

    pub fn open_sessions(&self) -> u64 {
        self.open_sessions.load(Ordering::Relaxed)
    }

    pub fn info(&self) -> ModelReply {
        model_info(&self.current(), self.open_sessions())
    }
}

/// What a session holds of its model: the generation it uses, counted as an open session of
/// the model while it lives.
#[derive(Debug)]
pub struct SessionModel {
    pub meta: Arc<ModelMeta>,
    entry: Arc<ModelEntry>,
}

impl SessionModel {
    pub fn new(entry: Arc<ModelEntry>, meta: Arc<ModelMeta>) -> Self {
        entry.open_sessions.fetch_add(1, Ordering::Relaxed);
        Self { meta, entry }
    }
}

impl Drop for SessionModel {
    fn drop(&mut self) {
        self.entry.open_sessions.fetch_sub(1, Ordering::Relaxed);
    }
}

/// The served models by id (fixed at startup; each can be reloaded).
#[derive(Debug, Default)]
pub struct Registry {
    entries: BTreeMap<String, Arc<ModelEntry>>,
}

impl Registry {
    pub fn new(models: Vec<Arc<ModelMeta>>) -> Self {
        Self { entries: models.into_iter().map(|m| (m.id.clone(), Arc::new(ModelEntry::new(m)))).collect() }
    }

    pub fn entries(&self) -> impl Iterator<Item = &Arc<ModelEntry>> {
        self.entries.values()
    }

    /// A model by id; an empty id names the only model when there is one.
    pub fn get(&self, id: &str, field: &str) -> Result<Arc<ModelEntry>, ApiError> {
        if id.is_empty() {
            return match self.entries.len() {
                1 => Ok(self.entries.values().next().cloned().expect("one entry")),
                n => Err(ApiError::invalid(field, format!("`{field}` is required: this server serves {n} models"))),
            };
        }
        if !valid_model_name(id) {
            return Err(ApiError::invalid(
                field,
                format!("`{field}` must be 1-128 letters, digits, `.`, `_` or `-`; got `{}`", quoted(id)),
            ));
        }
        self.entries.get(id).cloned().ok_or_else(|| {
            let known: Vec<&str> = self.entries.keys().map(String::as_str).collect();
            ApiError::not_found(field, format!("unknown model `{}` (served: {})", quoted(id), known.join(", ")))
        })
    }
}

pub fn model_info(meta: &ModelMeta, open_sessions: u64) -> ModelReply {
    let (source, benchmark) = (&meta.info.source, &meta.info.benchmark);
    ModelReply {
        id: meta.id.clone(),
        checkpoint_path: meta.path.display().to_string(),
        checkpoint_sha256: meta.sha256.clone(),
        preset: source.preset.clone(),
        profile: source.profile.clone(),
        obs_dim: meta.dims.obs_dim as u32,
        action_dim: meta.dims.action_dim as u32,
        num_subtasks: meta.num_subtasks as u32,
        latent_dim: meta.latent_dim as u32,
        benchmark: benchmark.name.clone(),
        benchmark_seed: benchmark.seed,
        train_tasks: benchmark.train_tasks.clone(),
        test_tasks: benchmark.test_tasks.clone(),
        versions: benchmark.versions.iter().map(|(k, v)| (k.clone(), v.clone())).collect(),
        frames: meta.info.frames,
        max_episode_steps: meta.config.max_episode_steps as u32,
        max_rollouts_per_task: meta.config.max_rollouts_per_task as u32,
        manifest_json: meta.manifest_json.clone(),
        open_sessions,
    }
}
