//! Settings: command-line flags, `SDVT_*` environment variables and an optional TOML file
//! (`--config`). Precedence: flag > environment > file > built-in default. File keys are the
//! flag names with `_` for `-`; relative paths in the file are relative to the file.

use crate::snapshot::SnapshotKey;
use crate::validation::InputLimits;
use anyhow::{bail, Context};
use clap::Parser;
use serde::Deserialize;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::time::Duration;

pub const DEFAULT_GRPC_ADDR: &str = "127.0.0.1:50051";
pub const DEFAULT_HTTP_ADDR: &str = "127.0.0.1:8080";
pub const DEFAULT_MAX_MESSAGE_BYTES: usize = 4 * 1024 * 1024;
/// Every CPU batch runs on the model's dense copy, so that a session's outputs do not depend
/// on the batches its steps land in (docs/serving.md, "Determinism"; see `--dense-max-batch`).
pub const DEFAULT_DENSE_MAX_BATCH: usize = usize::MAX;

/// sdvt-server: serves SDVT checkpoints with server-side belief sessions over gRPC (sdvt.v1)
/// and REST (/v1).
#[derive(Debug, Clone, Default, Parser)]
#[command(name = "sdvt-server", version, about)]
pub struct Cli {
    /// A TOML file with any of the settings below (keys: flag names with `_`).
    #[arg(long, env = "SDVT_CONFIG", value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// gRPC listen address (port 0: any free port) [default: 127.0.0.1:50051]
    #[arg(long, env = "SDVT_GRPC_ADDR", value_name = "IP:PORT")]
    pub grpc_addr: Option<SocketAddr>,
    /// REST listen address (port 0: any free port) [default: 127.0.0.1:8080]
    #[arg(long, env = "SDVT_HTTP_ADDR", value_name = "IP:PORT")]
    pub http_addr: Option<SocketAddr>,
    /// A model to serve, as NAME=CHECKPOINT_DIR (repeatable; SDVT_MODEL is comma-separated).
    #[arg(long = "model", env = "SDVT_MODEL", value_name = "NAME=PATH", value_delimiter = ',')]
    pub models: Vec<String>,
    /// Serve every checkpoint directory inside DIR, named by its directory name.
    #[arg(long, env = "SDVT_MODELS_DIR", value_name = "DIR")]
    pub models_dir: Option<PathBuf>,
    /// Device the models run on: cpu, cuda or cuda:N [default: cpu]
    #[arg(long, env = "SDVT_DEVICE")]
    pub device: Option<String>,
    /// Most steps in one forward pass [default: 256]
    #[arg(long, env = "SDVT_MAX_BATCH")]
    pub max_batch: Option<usize>,
    /// Longest wait for more steps after the first of a batch, in microseconds [default: 200]
    #[arg(long, env = "SDVT_MAX_WAIT_US")]
    pub max_wait_us: Option<u64>,
    /// Stop waiting early once a batch is as large as the recent ones (true|false) [default: true]
    #[arg(long, env = "SDVT_ADAPTIVE_WAIT", value_name = "BOOL")]
    pub adaptive_wait: Option<bool>,
    /// libtorch intra-op threads of the batches libtorch runs [default: 1, leaving the other
    /// CPUs to the transport]
    #[arg(long, env = "SDVT_TORCH_THREADS")]
    pub torch_threads: Option<i32>,
    /// On the CPU, batches of at most this many steps run on a dense copy of the acting
    /// weights in plain loops on the inference thread; larger ones run on libtorch, which may
    /// be faster with several --torch-threads but rounds differently, so that a session's
    /// outputs then depend on the load (docs/serving.md, "Determinism"). 0: always libtorch
    /// [default: every batch]
    #[arg(long, env = "SDVT_DENSE_MAX_BATCH")]
    pub dense_max_batch: Option<usize>,
    /// Pin the inference thread to this CPU index (default: not pinned; needs --torch-threads 1).
    #[arg(long, env = "SDVT_INFERENCE_CPU", value_name = "CPU")]
    pub inference_cpu: Option<usize>,
    /// Threads of the async runtime serving both ports [default: the number of CPUs - 1]
    #[arg(long, env = "SDVT_IO_THREADS")]
    pub io_threads: Option<usize>,
    /// Idle sessions expire after this many milliseconds; closed ones answer
    /// FAILED_PRECONDITION for as long [default: 600000]
    #[arg(long, env = "SDVT_SESSION_TTL_MS")]
    pub session_ttl_ms: Option<u64>,
    /// Most open sessions [default: 100000]
    #[arg(long, env = "SDVT_MAX_SESSIONS")]
    pub max_sessions: Option<usize>,
    /// Largest request message (gRPC) or body (REST), in bytes [default: 4194304]
    #[arg(long, env = "SDVT_MAX_MESSAGE_BYTES")]
    pub max_message_bytes: Option<usize>,
    /// Require `authorization: Bearer TOKEN` on everything except the health endpoints.
    #[arg(long, env = "SDVT_TOKEN", hide_env_values = true)]
    pub token: Option<String>,
    /// Log filter (tracing EnvFilter syntax), JSON lines on stderr [default: info]
    #[arg(long, env = "SDVT_LOG")]
    pub log: Option<String>,
    /// HTTP/2 keepalive ping interval in seconds (both ports; 0 disables) [default: 30]
    #[arg(long, env = "SDVT_KEEPALIVE_S")]
    pub keepalive_s: Option<u64>,
    /// Most open connections, both ports together; more are closed at once (capped by the
    /// descriptor limit) [default: 10000]
    #[arg(long, env = "SDVT_MAX_CONNECTIONS")]
    pub max_connections: Option<usize>,
    /// A new connection must send its first bytes, and a REST request its head (also the next
    /// one on a kept-alive connection), within this many milliseconds [default: 10000]
    #[arg(long, env = "SDVT_HEADER_TIMEOUT_MS")]
    pub header_timeout_ms: Option<u64>,
    /// A REST request body may pause at most this many milliseconds between two pieces;
    /// beyond it, HTTP 408 [default: 30000]
    #[arg(long, env = "SDVT_BODY_TIMEOUT_MS")]
    pub body_timeout_ms: Option<u64>,
    /// Largest magnitude of an observation value a step or trajectory may carry; beyond it,
    /// INVALID_ARGUMENT naming the field and index [default: 1e6]
    #[arg(long, env = "SDVT_MAX_ABS_OBS")]
    pub max_abs_obs: Option<f32>,
    /// Largest magnitude of a reward [default: 1e6]
    #[arg(long, env = "SDVT_MAX_ABS_REWARD")]
    pub max_abs_reward: Option<f32>,
    /// Most step records in one ComputeComposition / POST /v1/compositions request
    /// [default: 20000]
    #[arg(long, env = "SDVT_MAX_TRAJECTORY_STEPS")]
    pub max_trajectory_steps: Option<usize>,
    /// The key that signs session snapshots (at least 16 bytes); servers that share it restore
    /// each other's snapshots [default: drawn at start, so snapshots restore only on this process]
    #[arg(long, env = "SDVT_SNAPSHOT_KEY", hide_env_values = true)]
    pub snapshot_key: Option<String>,
    /// Test hook, not for deployments (docs/serving.md, "Failures inside a forward pass"): a
    /// forward pass with a step whose first observation value is exactly this one panics.
    #[arg(long, hide = true)]
    pub test_fail_forward_on_obs: Option<f32>,
}

/// The TOML configuration file.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FileConfig {
    pub grpc_addr: Option<SocketAddr>,
    pub http_addr: Option<SocketAddr>,
    #[serde(default)]
    pub model: Vec<String>,
    pub models_dir: Option<PathBuf>,
    pub device: Option<String>,
    pub max_batch: Option<usize>,
    pub max_wait_us: Option<u64>,
    pub adaptive_wait: Option<bool>,
    pub torch_threads: Option<i32>,
    pub dense_max_batch: Option<usize>,
    pub inference_cpu: Option<usize>,
    pub io_threads: Option<usize>,
    pub session_ttl_ms: Option<u64>,
    pub max_sessions: Option<usize>,
    pub max_message_bytes: Option<usize>,
    pub token: Option<String>,
    pub log: Option<String>,
    pub keepalive_s: Option<u64>,
    pub max_connections: Option<usize>,
    pub header_timeout_ms: Option<u64>,
    pub body_timeout_ms: Option<u64>,
    pub max_abs_obs: Option<f32>,
    pub max_abs_reward: Option<f32>,
    pub max_trajectory_steps: Option<usize>,
    pub snapshot_key: Option<String>,
}

/// One model to serve.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ModelSpec {
    pub name: String,
    pub path: PathBuf,
}

/// The resolved settings.
#[derive(Debug, Clone)]
pub struct Settings {
    pub grpc_addr: SocketAddr,
    pub http_addr: SocketAddr,
    pub models: Vec<ModelSpec>,
    pub device: String,
    pub max_batch: usize,
    pub max_wait: Duration,
    pub adaptive_wait: bool,
    pub torch_threads: i32,
    pub dense_max_batch: usize,
    pub inference_cpu: Option<usize>,
    /// None: one per CPU but one (the inference thread's).
    pub io_threads: Option<usize>,
    pub session_ttl: Duration,
    pub max_sessions: usize,
    pub max_message_bytes: usize,
    pub token: Option<String>,
    pub log: String,
    pub keepalive: Option<Duration>,
    pub max_connections: usize,
    pub header_timeout: Duration,
    pub body_timeout: Duration,
    pub limits: InputLimits,
    pub snapshot_key: Option<String>,
    pub fail_forward_on_obs: Option<f32>,
}

/// Model names appear in URLs: letters, digits, `.`, `_` and `-`.
pub fn valid_model_name(name: &str) -> bool {
    !name.is_empty() && name.len() <= 128 && name.bytes().all(|b| b.is_ascii_alphanumeric() || b"._-".contains(&b))
}

fn parse_model_spec(spec: &str, base: Option<&Path>) -> anyhow::Result<ModelSpec> {
    let (name, path) = spec.split_once('=').with_context(|| format!("model `{spec}`: expected NAME=PATH"))?;
    let name = name.trim();
    if !valid_model_name(name) {
        bail!("model name `{name}`: use letters, digits, `.`, `_` and `-`");
    }
    let path = PathBuf::from(path.trim());
    let path = match base {
        Some(base) if path.is_relative() => base.join(path),
        _ => path,
    };
    Ok(ModelSpec { name: name.to_owned(), path })
}

/// Every checkpoint directory (one holding manifest.json) inside `dir`, sorted by name.
fn scan_models_dir(dir: &Path) -> anyhow::Result<Vec<ModelSpec>> {
    let entries = std::fs::read_dir(dir).with_context(|| format!("--models-dir {}", dir.display()))?;
    let mut specs = Vec::new();
    for entry in entries {
        let entry = entry.with_context(|| format!("--models-dir {}", dir.display()))?;
        let path = entry.path();
        let name = entry.file_name().to_string_lossy().into_owned();
        if name.starts_with('.') || !path.join(sdvt_core::checkpoint::MANIFEST_FILE).is_file() {
            continue;
        }
        if !valid_model_name(&name) {
            bail!("--models-dir: `{name}` is not a valid model name (letters, digits, `.`, `_`, `-`)");
        }
        specs.push(ModelSpec { name, path });
    }
    specs.sort_by(|a, b| a.name.cmp(&b.name));
    Ok(specs)
}

impl Settings {
    /// Resolve flags and environment (already merged by clap) over the file and the defaults.
    pub fn resolve(cli: Cli) -> anyhow::Result<Settings> {
        let (file, base) = match &cli.config {
            Some(path) => {
                let text = std::fs::read_to_string(path).with_context(|| format!("--config {}", path.display()))?;
                let file: FileConfig = toml::from_str(&text).with_context(|| format!("--config {}", path.display()))?;
                (file, path.parent().map(Path::to_path_buf))
            }
            None => (FileConfig::default(), None),
        };
        let mut models = Vec::new();
        let (model_specs, spec_base) =
            if cli.models.is_empty() { (file.model.clone(), base.as_deref()) } else { (cli.models.clone(), None) };
        for spec in model_specs.iter().filter(|s| !s.trim().is_empty()) {
            models.push(parse_model_spec(spec, spec_base)?);
        }
        let models_dir = match (&cli.models_dir, &file.models_dir, &base) {
            (Some(dir), _, _) => Some(dir.clone()),
            (None, Some(dir), Some(base)) if dir.is_relative() => Some(base.join(dir)),
            (None, dir, _) => dir.clone(),
        };
        if let Some(dir) = &models_dir {
            models.extend(scan_models_dir(dir)?);
        }
        if models.is_empty() {
            bail!("no model to serve: give --model NAME=PATH or --models-dir DIR");
        }
        let mut names: Vec<&str> = models.iter().map(|m| m.name.as_str()).collect();
        names.sort_unstable();
        if let Some(pair) = names.windows(2).find(|w| w[0] == w[1]) {
            bail!("model `{}` is given twice", pair[0]);
        }
        let settings = Settings {
            grpc_addr: cli.grpc_addr.or(file.grpc_addr).unwrap_or_else(|| DEFAULT_GRPC_ADDR.parse().expect("valid")),
            http_addr: cli.http_addr.or(file.http_addr).unwrap_or_else(|| DEFAULT_HTTP_ADDR.parse().expect("valid")),
            models,
            device: cli.device.or(file.device).unwrap_or_else(|| "cpu".into()),
            max_batch: cli.max_batch.or(file.max_batch).unwrap_or(256),
            max_wait: Duration::from_micros(cli.max_wait_us.or(file.max_wait_us).unwrap_or(200)),
            adaptive_wait: cli.adaptive_wait.or(file.adaptive_wait).unwrap_or(true),
            torch_threads: cli.torch_threads.or(file.torch_threads).unwrap_or(1),
            dense_max_batch: cli.dense_max_batch.or(file.dense_max_batch).unwrap_or(DEFAULT_DENSE_MAX_BATCH),
            inference_cpu: cli.inference_cpu.or(file.inference_cpu),
            io_threads: cli.io_threads.or(file.io_threads),
            session_ttl: Duration::from_millis(cli.session_ttl_ms.or(file.session_ttl_ms).unwrap_or(600_000)),
            max_sessions: cli.max_sessions.or(file.max_sessions).unwrap_or(100_000),
            max_message_bytes: cli.max_message_bytes.or(file.max_message_bytes).unwrap_or(DEFAULT_MAX_MESSAGE_BYTES),
            token: cli.token.or(file.token),
            log: cli.log.or(file.log).unwrap_or_else(|| "info".into()),
            keepalive: Some(cli.keepalive_s.or(file.keepalive_s).unwrap_or(30))
                .filter(|&s| s > 0)
                .map(Duration::from_secs),
            max_connections: cli.max_connections.or(file.max_connections).unwrap_or(10_000),
            header_timeout: Duration::from_millis(cli.header_timeout_ms.or(file.header_timeout_ms).unwrap_or(10_000)),
            body_timeout: Duration::from_millis(cli.body_timeout_ms.or(file.body_timeout_ms).unwrap_or(30_000)),
            limits: InputLimits {
                max_abs_obs: cli.max_abs_obs.or(file.max_abs_obs).unwrap_or(InputLimits::DEFAULT_MAX_ABS),
                max_abs_reward: cli.max_abs_reward.or(file.max_abs_reward).unwrap_or(InputLimits::DEFAULT_MAX_ABS),
                max_trajectory_steps: cli
                    .max_trajectory_steps
                    .or(file.max_trajectory_steps)
                    .unwrap_or(InputLimits::DEFAULT_MAX_TRAJECTORY_STEPS),
            },
            snapshot_key: cli.snapshot_key.or(file.snapshot_key),
            fail_forward_on_obs: cli.test_fail_forward_on_obs,
        };
        settings.validate()?;
        Ok(settings)
    }

    fn validate(&self) -> anyhow::Result<()> {
        if self.inference_cpu.is_some() && self.torch_threads > 1 {
            bail!("--inference-cpu pins libtorch's threads to one CPU too: use it with --torch-threads 1");
        }
        if self.max_batch == 0 {
            bail!("--max-batch must be at least 1");
        }
        if self.torch_threads < 1 {
            bail!("--torch-threads must be at least 1");
        }
        if self.io_threads == Some(0) {
            bail!("--io-threads must be at least 1");
        }
        if self.session_ttl.is_zero() {
            bail!("--session-ttl-ms must be at least 1");
        }
        if self.max_sessions == 0 {
            bail!("--max-sessions must be at least 1");
        }
        if self.max_connections == 0 {
            bail!("--max-connections must be at least 1");
        }
        if self.header_timeout.is_zero() || self.body_timeout.is_zero() {
            bail!("--header-timeout-ms and --body-timeout-ms must be at least 1");
        }
        if self.max_message_bytes < 1024 {
            bail!("--max-message-bytes must be at least 1024");
        }
        for (flag, bound) in
            [("--max-abs-obs", self.limits.max_abs_obs), ("--max-abs-reward", self.limits.max_abs_reward)]
        {
            if !(bound > 0.0 && bound.is_finite()) {
                bail!("{flag} must be a positive finite number (got {bound})");
            }
        }
        if self.limits.max_trajectory_steps == 0 {
            bail!("--max-trajectory-steps must be at least 1");
        }
        if self.snapshot_key.as_ref().is_some_and(|k| k.len() < SnapshotKey::MIN_BYTES) {
            bail!("--snapshot-key must be at least {} bytes", SnapshotKey::MIN_BYTES);
        }
        if let Some(token) = &self.token {
            if token.is_empty() {
                bail!("--token (or SDVT_TOKEN, or the file's `token`) is empty: give a token, or leave it out to serve without authentication");
            }
            if !token.bytes().all(|b| b.is_ascii_graphic()) {
                bail!("--token must be printable ASCII without spaces");
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cli(args: &[&str]) -> Cli {
        Cli::try_parse_from(std::iter::once("sdvt-server").chain(args.iter().copied())).expect("parses")
    }

    #[test]
    fn flags_override_the_file_and_the_file_overrides_defaults() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("server.toml");
        std::fs::write(&file, "model = [\"m=ckpt\"]\nmax_batch = 8\nmax_wait_us = 50\ntoken = \"file-token\"\n")
            .unwrap();
        let s = Settings::resolve(cli(&["--config", file.to_str().unwrap(), "--max-batch", "32"])).unwrap();
        assert_eq!(s.max_batch, 32);
        assert_eq!(s.max_wait, Duration::from_micros(50));
        assert_eq!(s.token.as_deref(), Some("file-token"));
        assert_eq!(s.models, vec![ModelSpec { name: "m".into(), path: dir.path().join("ckpt") }]);
        assert_eq!(s.grpc_addr.to_string(), DEFAULT_GRPC_ADDR);
        assert_eq!(s.session_ttl, Duration::from_secs(600));
        assert_eq!((s.torch_threads, s.dense_max_batch), (1, DEFAULT_DENSE_MAX_BATCH));
        let s = Settings::resolve(cli(&["--model", "a=x", "--dense-max-batch", "0"])).unwrap();
        assert_eq!(s.dense_max_batch, 0, "0 turns the dense copy off");
    }

    #[test]
    fn bad_settings_are_refused() {
        assert!(Settings::resolve(cli(&[])).is_err(), "no model");
        assert!(Settings::resolve(cli(&["--model", "bad name=x"])).is_err());
        assert!(Settings::resolve(cli(&["--model", "a=x", "--model", "a=y"])).is_err());
        assert!(Settings::resolve(cli(&["--model", "a=x", "--max-batch", "0"])).is_err());
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("s.toml");
        std::fs::write(&file, "model = [\"a=x\"]\nunknown_key = 1\n").unwrap();
        let err = Settings::resolve(cli(&["--config", file.to_str().unwrap()])).unwrap_err();
        assert!(format!("{err:#}").contains("unknown_key"), "{err:#}");
        let err = Settings::resolve(cli(&["--model", "a=x", "--token", ""])).unwrap_err();
        assert!(format!("{err:#}").contains("is empty"), "{err:#}");
        assert!(Settings::resolve(cli(&["--model", "a=x", "--max-abs-obs", "0"])).is_err());
        assert!(Settings::resolve(cli(&["--model", "a=x", "--max-abs-reward", "inf"])).is_err());
        let s = Settings::resolve(cli(&["--model", "a=x", "--max-abs-reward", "20"])).unwrap();
        assert_eq!(s.limits, InputLimits { max_abs_reward: 20.0, ..InputLimits::default() });
        assert!(Settings::resolve(cli(&["--model", "a=x", "--max-trajectory-steps", "0"])).is_err());
        let pinned = ["--model", "a=x", "--inference-cpu", "0", "--torch-threads", "2"];
        let err = Settings::resolve(cli(&pinned)).unwrap_err();
        assert!(format!("{err:#}").contains("--torch-threads 1"), "{err:#}");
    }
}
