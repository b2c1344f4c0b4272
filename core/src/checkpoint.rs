//! Self-describing checkpoints (docs/design.md, "Checkpoints").
//!
//! A checkpoint is a directory written atomically (temporary directory + rename):
//! * `model.safetensors`: every weight, by VarStore name;
//! * `manifest.json`: format version, where the configuration came from and every
//!   hyperparameter, dims, K, L, the benchmark with its seed, tasks and versions, the policy's
//!   normaliser statistics, the composition mean ȳ, frames, wall time, git commit, and the
//!   sha256 and size of every other file;
//! * `manifest.sha256`: the sha256 of manifest.json ("the checkpoint's sha256").
//!
//! Loading verifies both levels and refuses anything corrupt, truncated or mismatched with an
//! error naming the file and the reason.

use crate::config::{Config, ConfigSource};
use crate::model::{Dims, SdvtModel};
use crate::policy::PolicyNormalisers;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::collections::{BTreeMap, HashMap};
use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};
use tch::{nn, Device, Tensor};

pub const FORMAT_VERSION: u32 = 1;
pub const WEIGHTS_FILE: &str = "model.safetensors";
pub const MANIFEST_FILE: &str = "manifest.json";
pub const MANIFEST_HASH_FILE: &str = "manifest.sha256";

#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    #[error("{}: {source}", file.display())]
    Io { file: PathBuf, source: std::io::Error },
    #[error("{}: missing from the checkpoint", file.display())]
    Missing { file: PathBuf },
    #[error("{}: sha256 mismatch (manifest says {expected}, file has {actual}): the file is corrupt or was changed", file.display())]
    HashMismatch { file: PathBuf, expected: String, actual: String },
    #[error("{}: {actual} bytes, the manifest says {expected}: the file is truncated or was changed", file.display())]
    SizeMismatch { file: PathBuf, expected: u64, actual: u64 },
    #[error("{}: malformed: {reason}", file.display())]
    Malformed { file: PathBuf, reason: String },
    #[error("{}: checkpoint format version {found}, this build reads version {FORMAT_VERSION}", file.display())]
    UnsupportedVersion { file: PathBuf, found: u32 },
    #[error("{}: holds a `{preset}` agent; {reader}", file.display())]
    OtherKind { file: PathBuf, preset: String, reader: &'static str },
    #[error("{}: already exists; checkpoints are never overwritten", dir.display())]
    Exists { dir: PathBuf },
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FileRecord {
    pub sha256: String,
    pub bytes: u64,
}

/// The benchmark a model was trained for: enough for any evaluator to use the same variants.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct BenchmarkRecord {
    pub name: String,
    /// The seed that fixes tasks and variants (Meta-World's benchmark seed, the native world's).
    pub seed: u64,
    pub train_tasks: Vec<String>,
    pub test_tasks: Vec<String>,
    /// Package versions where used (metaworld, mujoco, reward version, ...).
    #[serde(default)]
    pub versions: BTreeMap<String, String>,
}

/// What the caller knows about a checkpoint beyond the model itself.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CheckpointInfo {
    pub source: ConfigSource,
    pub benchmark: BenchmarkRecord,
    pub frames: u64,
    pub wall_time_s: f64,
    pub git_commit: Option<String>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    pub format_version: u32,
    #[serde(flatten)]
    pub info: CheckpointInfo,
    #[serde(deserialize_with = "Config::deserialize_stored")]
    pub config: Config,
    pub dims: Dims,
    /// K and L, for readers (they equal config.vae.vae_mixture_num and config.vae.latent_dim).
    pub num_subtasks: usize,
    pub latent_dim: usize,
    pub normalisers: PolicyNormalisers,
    /// ȳ, the running mean of omega (the prob normaliser's mean), for readers.
    pub composition_mean: Option<Vec<f64>>,
    pub files: BTreeMap<String, FileRecord>,
}

/// A verified, loaded checkpoint.
#[derive(Debug)]
pub struct Checkpoint {
    pub model: SdvtModel,
    pub manifest: Manifest,
    /// sha256 of manifest.json.
    pub sha256: String,
}

fn io_err(file: &Path) -> impl FnOnce(std::io::Error) -> CheckpointError + '_ {
    move |source| CheckpointError::Io { file: file.to_path_buf(), source }
}

fn sha256_hex(bytes: &[u8]) -> String {
    hex::encode(Sha256::digest(bytes))
}

fn write_synced(path: &Path, bytes: &[u8]) -> Result<(), CheckpointError> {
    let mut file = fs::File::create(path).map_err(io_err(path))?;
    file.write_all(bytes).map_err(io_err(path))?;
    file.sync_all().map_err(io_err(path))
}

/// Serialise a VarStore's weights, sorted by name, as safetensors bytes.
fn weights_bytes(vs: &nn::VarStore, scratch: &Path) -> Result<Vec<u8>, CheckpointError> {
    let mut named: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
    named.sort_by(|a, b| a.0.cmp(&b.0));
    let named: Vec<(String, Tensor)> = named.into_iter().map(|(n, t)| (n, t.detach().to_device(Device::Cpu))).collect();
    Tensor::write_safetensors(&named, scratch)
        .map_err(|e| CheckpointError::Malformed { file: scratch.to_path_buf(), reason: e.to_string() })?;
    fs::read(scratch).map_err(io_err(scratch))
}

/// Write `model` as a new checkpoint directory `dir` (atomically). Returns the checkpoint's
/// sha256 (of manifest.json).
pub fn save(model: &SdvtModel, info: &CheckpointInfo, dir: &Path) -> Result<String, CheckpointError> {
    write_dir(&model.vs, dir, |files| {
        let normalisers = model.policy.normalisers().clone();
        serde_json::to_vec_pretty(&Manifest {
            format_version: FORMAT_VERSION,
            info: info.clone(),
            config: model.config.clone(),
            dims: model.dims,
            num_subtasks: model.config.vae.vae_mixture_num,
            latent_dim: model.config.vae.latent_dim,
            composition_mean: normalisers.prob.as_ref().map(|p| p.mean.clone()),
            normalisers,
            files,
        })
    })
}

/// Write a checkpoint directory (atomically): the VarStore's weights, then the manifest that
/// `manifest(files)` serialises around their records, then its hash. Returns the sha256 of
/// manifest.json. Every model kind's `save` goes through here.
pub(crate) fn write_dir(
    vs: &nn::VarStore,
    dir: &Path,
    manifest: impl FnOnce(BTreeMap<String, FileRecord>) -> serde_json::Result<Vec<u8>>,
) -> Result<String, CheckpointError> {
    if dir.exists() {
        return Err(CheckpointError::Exists { dir: dir.to_path_buf() });
    }
    let parent = dir.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    fs::create_dir_all(parent).map_err(io_err(parent))?;
    let name = dir.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_else(|| "checkpoint".into());
    let tmp = parent.join(format!(".{name}.tmp-{}", std::process::id()));
    if tmp.exists() {
        fs::remove_dir_all(&tmp).map_err(io_err(&tmp))?;
    }
    fs::create_dir(&tmp).map_err(io_err(&tmp))?;

    let weights_path = tmp.join(WEIGHTS_FILE);
    let weights = weights_bytes(vs, &weights_path)?;
    write_synced(&weights_path, &weights)?;
    let mut files = BTreeMap::new();
    files.insert(WEIGHTS_FILE.to_owned(), FileRecord { sha256: sha256_hex(&weights), bytes: weights.len() as u64 });

    let manifest_bytes = manifest(files)
        .map_err(|e| CheckpointError::Malformed { file: tmp.join(MANIFEST_FILE), reason: e.to_string() })?;
    write_synced(&tmp.join(MANIFEST_FILE), &manifest_bytes)?;
    let sha = sha256_hex(&manifest_bytes);
    write_synced(&tmp.join(MANIFEST_HASH_FILE), format!("{sha}  {MANIFEST_FILE}\n").as_bytes())?;
    crate::test_hooks::pause_if_requested("checkpoint-before-rename");
    fs::File::open(&tmp).and_then(|d| d.sync_all()).map_err(io_err(&tmp))?;
    fs::rename(&tmp, dir).map_err(io_err(dir))?;
    fs::File::open(parent).and_then(|d| d.sync_all()).map_err(io_err(parent))?;
    Ok(sha)
}

/// A checkpoint directory whose every file has been checked against the manifest.
#[derive(Debug)]
pub struct Verified {
    pub manifest: Manifest,
    /// sha256 of manifest.json.
    pub sha256: String,
    /// The verified contents of every file the manifest lists.
    pub contents: HashMap<String, Vec<u8>>,
}

/// What every manifest holds, whatever its model: read first, to verify the files and to
/// send the manifest to the reader of its kind.
#[derive(Deserialize)]
pub(crate) struct Envelope {
    format_version: u32,
    pub source: ConfigSource,
    files: BTreeMap<String, FileRecord>,
}

/// A verified directory before its manifest is read as a particular kind.
pub(crate) struct VerifiedFiles {
    pub envelope: Envelope,
    pub manifest_bytes: Vec<u8>,
    pub sha256: String,
    pub contents: HashMap<String, Vec<u8>>,
}

/// The sha256 that `hash_path` (a manifest.sha256) records, one line `<sha256>  manifest.json`.
fn parse_hash_file(hash_path: &Path, bytes: Vec<u8>) -> Result<String, CheckpointError> {
    let malformed = |reason: String| CheckpointError::Malformed { file: hash_path.to_path_buf(), reason };
    let text = String::from_utf8(bytes).map_err(|_| malformed("not UTF-8".into()))?;
    text.strip_suffix('\n')
        .and_then(|line| line.strip_suffix(&format!("  {MANIFEST_FILE}")))
        .filter(|h| h.len() == 64 && h.bytes().all(|b| b.is_ascii_hexdigit() && !b.is_ascii_uppercase()))
        .map(str::to_owned)
        .ok_or_else(|| malformed(format!("expected one line `<sha256>  {MANIFEST_FILE}`")))
}

/// The sha256 the checkpoint in `dir` records for itself, read without verifying anything
/// else (loading verifies it against the manifest).
pub fn recorded_sha256(dir: &Path) -> Result<String, CheckpointError> {
    let hash_path = dir.join(MANIFEST_HASH_FILE);
    parse_hash_file(&hash_path, read_file(&hash_path)?)
}

/// A checkpoint file's bytes; a missing file is `Missing`, any other failure `Io`.
fn read_file(path: &Path) -> Result<Vec<u8>, CheckpointError> {
    fs::read(path).map_err(|e| match e.kind() {
        std::io::ErrorKind::NotFound => CheckpointError::Missing { file: path.to_path_buf() },
        _ => CheckpointError::Io { file: path.to_path_buf(), source: e },
    })
}

/// Read and verify manifest.sha256 and manifest.json, and the hash and size of every file the
/// manifest lists.
pub(crate) fn verify_files(dir: &Path) -> Result<VerifiedFiles, CheckpointError> {
    let hash_path = dir.join(MANIFEST_HASH_FILE);
    let manifest_path = dir.join(MANIFEST_FILE);
    let expected = parse_hash_file(&hash_path, read_file(&hash_path)?)?;
    let manifest_bytes = read_file(&manifest_path)?;
    let actual = sha256_hex(&manifest_bytes);
    if actual != expected {
        return Err(CheckpointError::HashMismatch { file: manifest_path, expected, actual });
    }
    let envelope: Envelope = serde_json::from_slice(&manifest_bytes)
        .map_err(|e| CheckpointError::Malformed { file: manifest_path.clone(), reason: e.to_string() })?;
    if envelope.format_version != FORMAT_VERSION {
        return Err(CheckpointError::UnsupportedVersion { file: manifest_path, found: envelope.format_version });
    }
    let mut contents = HashMap::new();
    for (name, record) in &envelope.files {
        let path = dir.join(name);
        let bytes = read_file(&path)?;
        if bytes.len() as u64 != record.bytes {
            return Err(CheckpointError::SizeMismatch {
                file: path,
                expected: record.bytes,
                actual: bytes.len() as u64,
            });
        }
        let actual = sha256_hex(&bytes);
        if actual != record.sha256 {
            return Err(CheckpointError::HashMismatch { file: path, expected: record.sha256.clone(), actual });
        }
        contents.insert(name.clone(), bytes);
    }
    Ok(VerifiedFiles { envelope, manifest_bytes, sha256: expected, contents })
}

/// The method preset of a verified checkpoint, to pick its reader.
pub fn preset_of(dir: &Path) -> Result<String, CheckpointError> {
    Ok(verify_files(dir)?.envelope.source.preset)
}

pub use crate::config::BASELINE_PRESETS;

/// The manifest of a baseline outside the SDVT family (MAML, PEARL): the shared directory
/// format with the model's variables as its weights and no normalisers or subtask fields.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BaselineManifest {
    pub format_version: u32,
    #[serde(flatten)]
    pub info: CheckpointInfo,
    #[serde(deserialize_with = "Config::deserialize_stored")]
    pub config: Config,
    pub dims: Dims,
    pub files: BTreeMap<String, FileRecord>,
}

/// Write a baseline's variables as a new checkpoint directory (atomically); returns its sha256.
pub(crate) fn save_baseline(
    vs: &nn::VarStore,
    config: &Config,
    dims: Dims,
    info: &CheckpointInfo,
    dir: &Path,
) -> Result<String, CheckpointError> {
    write_dir(vs, dir, |files| {
        serde_json::to_vec_pretty(&BaselineManifest {
            format_version: FORMAT_VERSION,
            info: info.clone(),
            config: config.clone(),
            dims,
            files,
        })
    })
}

/// A verified baseline checkpoint: its manifest, sha256 and file contents.
pub(crate) struct VerifiedBaseline {
    pub manifest: BaselineManifest,
    pub contents: HashMap<String, Vec<u8>>,
    pub sha256: String,
}

/// Verify a checkpoint of baseline `preset` and read its manifest; the caller builds the model
/// and loads the weights from the verified contents.
pub(crate) fn read_baseline(dir: &Path, preset: &str) -> Result<VerifiedBaseline, CheckpointError> {
    let verified = verify_files(dir)?;
    let manifest_path = dir.join(MANIFEST_FILE);
    if verified.envelope.source.preset != preset {
        return Err(CheckpointError::OtherKind {
            file: manifest_path,
            preset: verified.envelope.source.preset,
            reader: "this reader is for another preset's checkpoints",
        });
    }
    let manifest: BaselineManifest = serde_json::from_slice(&verified.manifest_bytes)
        .map_err(|e| CheckpointError::Malformed { file: manifest_path, reason: e.to_string() })?;
    Ok(VerifiedBaseline { manifest, contents: verified.contents, sha256: verified.sha256 })
}

/// Read and verify an SDVT-family checkpoint (every preset but the [`BASELINE_PRESETS`], whose
/// checkpoints the `maml` and `pearl` modules read).
pub fn verify(dir: &Path) -> Result<Verified, CheckpointError> {
    let VerifiedFiles { envelope, manifest_bytes, sha256, contents } = verify_files(dir)?;
    let manifest_path = dir.join(MANIFEST_FILE);
    if BASELINE_PRESETS.contains(&envelope.source.preset.as_str()) {
        return Err(CheckpointError::OtherKind {
            file: manifest_path,
            preset: envelope.source.preset,
            reader: "MAML and PEARL checkpoints have readers of their own (sdvt_core::baselines::BaselineModel::load)",
        });
    }
    let manifest: Manifest = serde_json::from_slice(&manifest_bytes)
        .map_err(|e| CheckpointError::Malformed { file: manifest_path, reason: e.to_string() })?;
    Ok(Verified { manifest, sha256, contents })
}

/// Copy the verified weights file into `vs`: every stored tensor must be one of its variables,
/// of the same shape and kind, and every variable must be stored.
pub(crate) fn load_weights(
    vs: &nn::VarStore,
    dir: &Path,
    contents: &HashMap<String, Vec<u8>>,
    preset: &str,
) -> Result<(), CheckpointError> {
    let weights_path = dir.join(WEIGHTS_FILE);
    let weights = contents.get(WEIGHTS_FILE).ok_or_else(|| CheckpointError::Missing { file: weights_path.clone() })?;
    let malformed = |reason: String| CheckpointError::Malformed { file: weights_path.clone(), reason };
    let stored = safetensors::SafeTensors::deserialize(weights).map_err(|e| malformed(e.to_string()))?;
    let variables = vs.variables();
    let stored_names: Vec<String> = stored.names().into_iter().cloned().collect();
    if let Some(extra) = stored_names.iter().find(|n| !variables.contains_key(n.as_str())) {
        return Err(malformed(format!("tensor `{extra}` does not belong to a {preset} model")));
    }
    for (name, var) in &variables {
        let view = stored.tensor(name).map_err(|_| malformed(format!("tensor `{name}` is missing")))?;
        let tensor = Tensor::try_from(view).map_err(|e| malformed(format!("tensor `{name}`: {e}")))?;
        if tensor.size() != var.size() || tensor.kind() != var.kind() {
            return Err(malformed(format!(
                "tensor `{name}` has shape {:?} ({:?}), the manifest's model needs {:?} ({:?})",
                tensor.size(),
                tensor.kind(),
                var.size(),
                var.kind()
            )));
        }
        tch::no_grad(|| var.shallow_clone().copy_(&tensor));
    }
    Ok(())
}

/// Load and verify a checkpoint onto `device`.
pub fn load(dir: &Path, device: Device) -> Result<Checkpoint, CheckpointError> {
    let Verified { manifest, sha256, contents } = verify(dir)?;
    let mut model = SdvtModel::new(&manifest.config, manifest.dims, device, 0);
    load_weights(&model.vs, dir, &contents, &manifest.info.source.preset)?;
    let normalisers = manifest.normalisers.clone();
    let expected = model.policy.normalisers();
    let dims_match = normalisers.state.dim() == expected.state.dim()
        && normalisers.latent.dim() == expected.latent.dim()
        && normalisers.prob.as_ref().map(|p| p.dim()) == expected.prob.as_ref().map(|p| p.dim());
    if !dims_match {
        return Err(CheckpointError::Malformed {
            file: dir.join(MANIFEST_FILE),
            reason: "normaliser dimensions do not match the model".into(),
        });
    }
    model.policy.set_normalisers(normalisers);
    Ok(Checkpoint { model, manifest, sha256 })
}
