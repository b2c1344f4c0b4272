//! Settings (docs/serving.md, "Settings"): one typed struct, [`Settings`], whose `Default`
//! states every default once, in three layers: the defaults, then an optional TOML file
//! (`--config`; keys are the flag names with `_` for `-`, relative paths relative to the file),
//! then `SDVT_*` environment variables and flags, which clap reads into [`Cli`] (a flag beats
//! its variable). The help shows each default, taken from `Settings::default()`.

use crate::models::valid_model_name;
use crate::snapshot::SnapshotKey;
use crate::validation::InputLimits;
use anyhow::{bail, Context};
use clap::{CommandFactory, Parser};
use serde::de::Error as _;
use serde::{Deserialize, Deserializer, Serialize, Serializer};
use serde_value::Value;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::str::FromStr;
use std::time::Duration;

/// sdvt-server: serves SDVT checkpoints with server-side belief sessions over gRPC (sdvt.v1)
/// and REST (/v1).
///
/// The override layer: every setting of [`Settings`] as an `Option` (absent: not given), named
/// as there; [`Settings::resolve`] lays the given ones over the file's.
#[derive(Debug, Clone, Parser, Serialize)]
#[command(name = "sdvt-server", version, about, long_about = None)]
pub struct Cli {
    /// A TOML file with any of the settings below (keys: flag names with `_`).
    #[arg(long, env = "SDVT_CONFIG", value_name = "FILE")]
    #[serde(skip)]
    pub config: Option<PathBuf>,
    /// gRPC listen address (port 0: any free port)
    #[arg(long, env = "SDVT_GRPC_ADDR", value_name = "IP:PORT")]
    pub grpc_addr: Option<SocketAddr>,
    /// REST listen address (port 0: any free port)
    #[arg(long, env = "SDVT_HTTP_ADDR", value_name = "IP:PORT")]
    pub http_addr: Option<SocketAddr>,
    /// A model to serve, as NAME=CHECKPOINT_DIR (repeatable; SDVT_MODEL is comma-separated).
    #[arg(long = "model", env = "SDVT_MODEL", value_name = "NAME=PATH", value_delimiter = ',')]
    #[serde(rename = "model")]
    pub models: Vec<String>,
    /// Serve every checkpoint directory inside DIR, named by its directory name.
    #[arg(long, env = "SDVT_MODELS_DIR", value_name = "DIR")]
    pub models_dir: Option<PathBuf>,
    /// Device the models run on: cpu, cuda or cuda:N
    #[arg(long, env = "SDVT_DEVICE")]
    pub device: Option<String>,
    /// Most steps in one forward pass
    #[arg(long, env = "SDVT_MAX_BATCH")]
    pub max_batch: Option<usize>,
    /// Longest wait for more steps after the first of a batch, in microseconds
    #[arg(long, env = "SDVT_MAX_WAIT_US")]
    pub max_wait_us: Option<u64>,
    /// Stop waiting early once a batch is as large as the recent ones (true|false)
    #[arg(long, env = "SDVT_ADAPTIVE_WAIT", value_name = "BOOL")]
    pub adaptive_wait: Option<bool>,
    /// libtorch intra-op threads of the batches libtorch runs (1 leaves the other CPUs to the
    /// transport)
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
    /// FAILED_PRECONDITION for as long
    #[arg(long, env = "SDVT_SESSION_TTL_MS")]
    pub session_ttl_ms: Option<u64>,
    /// Most open sessions
    #[arg(long, env = "SDVT_MAX_SESSIONS")]
    pub max_sessions: Option<usize>,
    /// Largest request message (gRPC) or body (REST), in bytes
    #[arg(long, env = "SDVT_MAX_MESSAGE_BYTES")]
    pub max_message_bytes: Option<usize>,
    /// Require `authorization: Bearer TOKEN` on everything except the health endpoints
    /// (prefer SDVT_TOKEN to the flag: a command line is visible to every user of the host).
    #[arg(long, env = "SDVT_TOKEN", hide_env_values = true)]
    pub token: Option<String>,
    /// Serve TLS on both ports with this PEM certificate chain (with --tls-key)
    /// [default: plain text]
    #[arg(long, env = "SDVT_TLS_CERT", value_name = "FILE")]
    pub tls_cert: Option<PathBuf>,
    /// The PEM private key of --tls-cert
    #[arg(long, env = "SDVT_TLS_KEY", value_name = "FILE")]
    pub tls_key: Option<PathBuf>,
    /// Require a client certificate signed by one of these PEM CAs (mutual TLS; needs
    /// --tls-cert) [default: no client certificate asked for]
    #[arg(long, env = "SDVT_TLS_CLIENT_CA", value_name = "FILE")]
    pub tls_client_ca: Option<PathBuf>,
    /// Serve a non-loopback address although neither --token nor --tls-client-ca
    /// authenticates clients (logged as a warning at start)
    #[arg(long, env = "SDVT_ALLOW_UNAUTHENTICATED", value_name = "BOOL", num_args = 0..=1, default_missing_value = "true")]
    pub allow_unauthenticated: Option<bool>,
    /// Log filter (tracing EnvFilter syntax), JSON lines on stderr
    #[arg(long, env = "SDVT_LOG")]
    pub log: Option<String>,
    /// HTTP/2 keepalive ping interval in seconds (both ports; 0 disables)
    #[arg(long, env = "SDVT_KEEPALIVE_S")]
    pub keepalive_s: Option<u64>,
    /// Most open connections per port that completed their handshake; more are closed at once
    /// (capped by the descriptor limit)
    #[arg(long, env = "SDVT_MAX_CONNECTIONS")]
    pub max_connections: Option<usize>,
    /// Most connections per port still in their handshake (TLS, the HTTP/2 preface and
    /// SETTINGS, or the first request head); a new one beyond it closes the oldest
    #[arg(long, env = "SDVT_MAX_HANDSHAKES")]
    pub max_handshakes: Option<usize>,
    /// Most concurrent HTTP/2 streams (calls in progress) on one connection, both ports
    #[arg(long, env = "SDVT_MAX_CONCURRENT_STREAMS")]
    pub max_concurrent_streams: Option<u32>,
    /// A new connection must finish its handshake, and a REST request send its head (also the
    /// next one on a kept-alive connection), within this many milliseconds
    #[arg(long, env = "SDVT_HEADER_TIMEOUT_MS")]
    pub header_timeout_ms: Option<u64>,
    /// A REST request body may pause at most this many milliseconds between two pieces;
    /// beyond it, HTTP 408
    #[arg(long, env = "SDVT_BODY_TIMEOUT_MS")]
    pub body_timeout_ms: Option<u64>,
    /// A REST request body must be whole within this many milliseconds of the request's
    /// arrival; beyond it, HTTP 408
    #[arg(long, env = "SDVT_BODY_DEADLINE_MS")]
    pub body_deadline_ms: Option<u64>,
    /// After its first 5 s a REST request body must have arrived at this many bytes per second
    /// on average; below it, HTTP 408
    #[arg(long, env = "SDVT_MIN_BODY_RATE", value_name = "BYTES_PER_S")]
    pub min_body_rate: Option<u64>,
    /// Largest magnitude of an observation value a step or trajectory may carry; beyond it,
    /// INVALID_ARGUMENT naming the field and index
    #[arg(long, env = "SDVT_MAX_ABS_OBS")]
    pub max_abs_obs: Option<f32>,
    /// Largest magnitude of a reward
    #[arg(long, env = "SDVT_MAX_ABS_REWARD")]
    pub max_abs_reward: Option<f32>,
    /// Most step records in one ComputeComposition / POST /v1/compositions request
    #[arg(long, env = "SDVT_MAX_TRAJECTORY_STEPS")]
    pub max_trajectory_steps: Option<usize>,
    /// The key that signs session snapshots (at least 16 bytes); servers that share it restore
    /// each other's snapshots [default: drawn at start, so snapshots restore only on this process]
    #[arg(long, env = "SDVT_SNAPSHOT_KEY", hide_env_values = true)]
    pub snapshot_key: Option<String>,
    /// Test hook, not for deployments (docs/serving.md, "Failures inside a forward pass"): a
    /// forward pass with a step whose first observation value is exactly this one panics.
    #[arg(long, hide = true)]
    #[serde(skip)]
    pub test_fail_forward_on_obs: Option<f32>,
}

/// The command line: [`Cli`]'s, each setting's help ending in its default from
/// `Settings::default()` (settings without one say in words what their absence means).
pub fn command() -> clap::Command {
    let defaults = serde_json::to_value(Settings::default()).expect("the defaults serialise");
    Cli::command().mut_args(|arg| {
        let default = arg.get_long().and_then(|long| shown(&defaults[long.replace('-', "_")]));
        match (default, arg.get_help()) {
            (Some(default), Some(help)) => {
                let help = format!("{help} [default: {default}]");
                arg.help(help)
            }
            _ => arg,
        }
    })
}

/// A default as the help writes it (JSON's text of it, strings unquoted); None where there is
/// none to write.
fn shown(value: &serde_json::Value) -> Option<String> {
    match value {
        serde_json::Value::Null => None,
        serde_json::Value::Array(items) if items.is_empty() => None,
        serde_json::Value::String(text) => Some(text.clone()),
        other => Some(other.to_string()),
    }
}

/// One model to serve, written NAME=PATH.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ModelSpec {
    pub name: String,
    pub path: PathBuf,
}

impl FromStr for ModelSpec {
    type Err = anyhow::Error;

    fn from_str(spec: &str) -> anyhow::Result<ModelSpec> {
        let (name, path) = spec.split_once('=').with_context(|| format!("model `{spec}`: expected NAME=PATH"))?;
        let name = name.trim();
        if !valid_model_name(name) {
            bail!("model name `{name}`: use letters, digits, `.`, `_` and `-`");
        }
        Ok(ModelSpec { name: name.to_owned(), path: PathBuf::from(path.trim()) })
    }
}

impl Serialize for ModelSpec {
    fn serialize<S: Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        use serde::ser::Error;
        let path = self
            .path
            .to_str()
            .ok_or_else(|| S::Error::custom(format!("model `{}`: the path is not UTF-8", self.name)))?;
        serializer.serialize_str(&format!("{}={path}", self.name))
    }
}

/// The `model` list; an empty entry (`SDVT_MODEL="a=x,"`) names nothing.
fn model_specs<'de, D: Deserializer<'de>>(deserializer: D) -> Result<Vec<ModelSpec>, D::Error> {
    let specs = Vec::<String>::deserialize(deserializer)?;
    specs.iter().filter(|s| !s.trim().is_empty()).map(|s| s.parse().map_err(D::Error::custom)).collect()
}

fn is_checkpoint(dir: &Path) -> bool {
    dir.join(sdvt_core::checkpoint::MANIFEST_FILE).is_file()
}

/// The checkpoint directory a model path names: the path itself when it is one, else the only
/// checkpoint directly inside it (a shipped model folder such as `models/ml10-sdvt-lw` keeps
/// its `checkpoint/` beside its evaluation and provenance). None when it holds none; an error
/// naming them when it holds several.
fn checkpoint_in(path: &Path) -> anyhow::Result<Option<PathBuf>> {
    if is_checkpoint(path) {
        return Ok(Some(path.to_path_buf()));
    }
    if !path.is_dir() {
        return Ok(None);
    }
    let mut inside: Vec<PathBuf> = std::fs::read_dir(path)
        .with_context(|| path.display().to_string())?
        .filter_map(|entry| Some(entry.ok()?.path()))
        .filter(|child| is_checkpoint(child))
        .collect();
    inside.sort();
    match inside.len() {
        0 => Ok(None),
        1 => Ok(inside.pop()),
        _ => {
            let names: Vec<String> = inside.iter().map(|p| p.display().to_string()).collect();
            bail!("{} holds several checkpoints ({}): name one", path.display(), names.join(", "))
        }
    }
}

/// Every checkpoint directory inside `dir` (one holding manifest.json, or a folder holding one
/// such directory), named by its directory name and sorted by it.
fn scan_models_dir(dir: &Path) -> anyhow::Result<Vec<ModelSpec>> {
    let entries = std::fs::read_dir(dir).with_context(|| format!("--models-dir {}", dir.display()))?;
    let mut specs = Vec::new();
    for entry in entries {
        let entry = entry.with_context(|| format!("--models-dir {}", dir.display()))?;
        let name = entry.file_name().to_string_lossy().into_owned();
        if name.starts_with('.') {
            continue;
        }
        let Some(path) = checkpoint_in(&entry.path()).with_context(|| format!("--models-dir {}", dir.display()))?
        else {
            continue;
        };
        if !valid_model_name(&name) {
            bail!("--models-dir: `{name}` is not a valid model name (letters, digits, `.`, `_`, `-`)");
        }
        specs.push(ModelSpec { name, path });
    }
    specs.sort_by(|a, b| a.name.cmp(&b.name));
    Ok(specs)
}

/// The settings, each named and measured as its flag (see [`Cli`] for what it does); the TOML
/// file is this struct, any field left out.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Settings {
    pub grpc_addr: SocketAddr,
    pub http_addr: SocketAddr,
    /// After [`Settings::resolve`], also every model found in `models_dir`.
    #[serde(rename = "model", deserialize_with = "model_specs")]
    pub models: Vec<ModelSpec>,
    pub models_dir: Option<PathBuf>,
    pub device: String,
    pub max_batch: usize,
    pub max_wait_us: u64,
    pub adaptive_wait: bool,
    pub torch_threads: i32,
    /// None: every batch.
    pub dense_max_batch: Option<usize>,
    pub inference_cpu: Option<usize>,
    /// None: one per CPU but one (the inference thread's).
    pub io_threads: Option<usize>,
    pub session_ttl_ms: u64,
    pub max_sessions: usize,
    pub max_message_bytes: usize,
    pub token: Option<String>,
    pub tls_cert: Option<PathBuf>,
    pub tls_key: Option<PathBuf>,
    pub tls_client_ca: Option<PathBuf>,
    pub allow_unauthenticated: bool,
    pub log: String,
    pub keepalive_s: u64,
    pub max_connections: usize,
    pub max_handshakes: usize,
    pub max_concurrent_streams: u32,
    pub header_timeout_ms: u64,
    pub body_timeout_ms: u64,
    pub body_deadline_ms: u64,
    pub min_body_rate: u64,
    pub max_abs_obs: f32,
    pub max_abs_reward: f32,
    pub max_trajectory_steps: usize,
    pub snapshot_key: Option<String>,
    /// A flag only, never in the file.
    #[serde(skip)]
    pub test_fail_forward_on_obs: Option<f32>,
}

impl Default for Settings {
    fn default() -> Self {
        Settings {
            grpc_addr: SocketAddr::from(([127, 0, 0, 1], 50051)),
            http_addr: SocketAddr::from(([127, 0, 0, 1], 8080)),
            models: Vec::new(),
            models_dir: None,
            device: "cpu".into(),
            max_batch: 256,
            max_wait_us: 200,
            adaptive_wait: true,
            // The other CPUs are the transport's.
            torch_threads: 1,
            // Every CPU batch runs on the model's dense copy, so that a session's outputs do
            // not depend on the batches its steps land in (docs/serving.md, "Determinism").
            dense_max_batch: None,
            inference_cpu: None,
            io_threads: None,
            session_ttl_ms: 600_000,
            max_sessions: 100_000,
            max_message_bytes: 4 * 1024 * 1024,
            token: None,
            tls_cert: None,
            tls_key: None,
            tls_client_ca: None,
            allow_unauthenticated: false,
            log: "info".into(),
            keepalive_s: 30,
            max_connections: 10_000,
            // docs/serving.md, "Running it off loopback": enough for a burst of honest clients
            // connecting at once; a flood of slow handshakes evicts its own oldest.
            max_handshakes: 1_000,
            // A client steps its sessions over a few streams; 200 leaves room for a thousand
            // unary calls in flight per connection while bounding what one connection holds.
            max_concurrent_streams: 200,
            header_timeout_ms: 10_000,
            body_timeout_ms: 30_000,
            // A 4 MiB body (--max-message-bytes) at 100 kB/s; the rate floor is far below any
            // working link and far above a byte-at-a-time trickle.
            body_deadline_ms: 60_000,
            min_body_rate: 1_024,
            max_abs_obs: InputLimits::DEFAULT_MAX_ABS,
            max_abs_reward: InputLimits::DEFAULT_MAX_ABS,
            max_trajectory_steps: InputLimits::DEFAULT_MAX_TRAJECTORY_STEPS,
            snapshot_key: None,
            test_fail_forward_on_obs: None,
        }
    }
}

impl Settings {
    /// The defaults, the file's settings over them, the given flags and variables over those;
    /// then the models found in `models_dir` are added and the whole is checked.
    pub fn resolve(cli: Cli) -> anyhow::Result<Settings> {
        let file = match &cli.config {
            Some(path) => Settings::from_file(path)?,
            None => Settings::default(),
        };
        let mut settings = file.overlaid(&cli)?;
        settings.test_fail_forward_on_obs = cli.test_fail_forward_on_obs;
        for spec in &mut settings.models {
            if let Some(checkpoint) = checkpoint_in(&spec.path).with_context(|| format!("model `{}`", spec.name))? {
                spec.path = checkpoint;
            }
        }
        if let Some(dir) = &settings.models_dir {
            let found = scan_models_dir(dir)?;
            settings.models.extend(found);
        }
        if settings.models.is_empty() {
            bail!("no model to serve: give --model NAME=PATH or --models-dir DIR");
        }
        let mut names: Vec<&str> = settings.models.iter().map(|m| m.name.as_str()).collect();
        names.sort_unstable();
        if let Some(pair) = names.windows(2).find(|w| w[0] == w[1]) {
            bail!("model `{}` is given twice", pair[0]);
        }
        settings.validate()?;
        Ok(settings)
    }

    /// The defaults with the file's settings over them, its relative paths made relative to it.
    fn from_file(path: &Path) -> anyhow::Result<Settings> {
        let context = || format!("--config {}", path.display());
        let text = std::fs::read_to_string(path).with_context(context)?;
        let mut file: Settings = toml::from_str(&text).with_context(context)?;
        let base = path.parent().unwrap_or(Path::new(""));
        for spec in &mut file.models {
            spec.path = base.join(&spec.path);
        }
        file.models_dir = file.models_dir.map(|dir| base.join(dir));
        for path in [&mut file.tls_cert, &mut file.tls_key, &mut file.tls_client_ca].into_iter().flatten() {
            *path = base.join(&*path);
        }
        Ok(file)
    }

    /// These settings with the ones `cli` was given in place of theirs, key by key (both
    /// structs name each setting alike), so that a setting is added in two places, not three.
    fn overlaid(&self, cli: &Cli) -> anyhow::Result<Settings> {
        // serde-value, not JSON or TOML: it keeps u64 beyond i64 and non-finite floats, so a
        // flag's value reaches `validate` as given. Paths pass as text.
        let text = "the settings' paths must be UTF-8";
        let (Value::Map(mut merged), Value::Map(given)) =
            (serde_value::to_value(self).context(text)?, serde_value::to_value(cli).context(text)?)
        else {
            unreachable!("structs serialise to maps");
        };
        for (key, value) in given {
            match value {
                Value::Option(Some(value)) => {
                    merged.insert(key, *value);
                }
                Value::Seq(values) if !values.is_empty() => {
                    merged.insert(key, Value::Seq(values));
                }
                _ => {}
            }
        }
        Ok(Value::Map(merged).deserialize_into()?)
    }

    /// The bounds on what steps and trajectories carry.
    pub fn limits(&self) -> InputLimits {
        InputLimits {
            max_abs_obs: self.max_abs_obs,
            max_abs_reward: self.max_abs_reward,
            max_trajectory_steps: self.max_trajectory_steps,
        }
    }

    /// The HTTP/2 keepalive ping interval; None: no pings.
    pub fn keepalive(&self) -> Option<Duration> {
        Some(self.keepalive_s).filter(|&s| s > 0).map(Duration::from_secs)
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
        if self.session_ttl_ms == 0 {
            bail!("--session-ttl-ms must be at least 1");
        }
        if self.max_sessions == 0 {
            bail!("--max-sessions must be at least 1");
        }
        if self.max_connections == 0 || self.max_handshakes == 0 || self.max_concurrent_streams == 0 {
            bail!("--max-connections, --max-handshakes and --max-concurrent-streams must be at least 1");
        }
        if [self.header_timeout_ms, self.body_timeout_ms, self.body_deadline_ms, self.min_body_rate].contains(&0) {
            bail!("--header-timeout-ms, --body-timeout-ms, --body-deadline-ms and --min-body-rate must be at least 1");
        }
        if self.max_message_bytes < 1024 {
            bail!("--max-message-bytes must be at least 1024");
        }
        for (flag, bound) in [("--max-abs-obs", self.max_abs_obs), ("--max-abs-reward", self.max_abs_reward)] {
            if !(bound > 0.0 && bound.is_finite()) {
                bail!("{flag} must be a positive finite number (got {bound})");
            }
        }
        if self.max_trajectory_steps == 0 {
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
        match (&self.tls_cert, &self.tls_key) {
            (Some(_), None) | (None, Some(_)) => bail!("--tls-cert and --tls-key go together"),
            _ => {}
        }
        if self.tls_client_ca.is_some() && self.tls_cert.is_none() {
            bail!("--tls-client-ca asks for client certificates over TLS: give --tls-cert and --tls-key too");
        }
        if let Some(addr) = self.exposed_addr() {
            if !self.authenticates() && !self.allow_unauthenticated {
                bail!(
                    "{addr} is not a loopback address, and nothing authenticates clients: give --token \
                     (best by SDVT_TOKEN) with --tls-cert and --tls-key, or --tls-client-ca for mutual \
                     TLS; or --allow-unauthenticated to serve it to anyone who can reach it"
                );
            }
        }
        Ok(())
    }

    /// The first listen address other hosts may reach (not loopback), if any.
    pub fn exposed_addr(&self) -> Option<SocketAddr> {
        [self.grpc_addr, self.http_addr].into_iter().find(|addr| !addr.ip().is_loopback())
    }

    /// Whether clients must prove who they are (a bearer token or a client certificate).
    fn authenticates(&self) -> bool {
        self.token.is_some() || self.tls_client_ca.is_some()
    }

    /// What start-up logs as warnings about these settings (docs/serving.md, "Running it off
    /// loopback"): serving other hosts without authentication, or a token in clear text.
    pub fn warnings(&self) -> Vec<String> {
        let Some(addr) = self.exposed_addr() else { return Vec::new() };
        let mut warnings = Vec::new();
        if !self.authenticates() {
            warnings.push(format!(
                "{addr} is served to any host that can reach it without authentication (--allow-unauthenticated)"
            ));
        }
        if self.token.is_some() && self.tls_cert.is_none() {
            warnings.push(format!(
                "{addr} is not loopback and there is no --tls-cert: the bearer token crosses the network in clear text"
            ));
        }
        warnings
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::FromArgMatches;
    use std::collections::BTreeSet;

    fn cli(args: &[&str]) -> Cli {
        let matches = command().try_get_matches_from(std::iter::once("sdvt-server").chain(args.iter().copied()));
        Cli::from_arg_matches(&matches.expect("parses")).expect("parses")
    }

    #[test]
    fn flags_override_the_file_and_the_file_overrides_defaults() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("server.toml");
        let text =
            "model = [\"m=ckpt\"]\nmax_batch = 8\nmax_wait_us = 50\ntoken = \"file-token\"\nmodels_dir = \"none\"\n";
        std::fs::write(&file, text).unwrap();
        let err = Settings::resolve(cli(&["--config", file.to_str().unwrap()])).unwrap_err();
        assert!(format!("{err:#}").contains(&dir.path().join("none").display().to_string()), "relative to the file");
        let empty = dir.path().to_str().unwrap();
        let s =
            Settings::resolve(cli(&["--config", file.to_str().unwrap(), "--max-batch", "32", "--models-dir", empty]))
                .unwrap();
        assert_eq!(s.max_batch, 32);
        assert_eq!(s.max_wait_us, 50);
        assert_eq!(s.token.as_deref(), Some("file-token"));
        assert_eq!(s.models, vec![ModelSpec { name: "m".into(), path: dir.path().join("ckpt") }]);
        assert_eq!(s.grpc_addr, Settings::default().grpc_addr);
        assert_eq!(s.session_ttl_ms, 600_000);
        assert_eq!((s.torch_threads, s.dense_max_batch), (1, None));
        let s = Settings::resolve(cli(&["--model", "a=x", "--model", "b=y", "--dense-max-batch", "0"])).unwrap();
        assert_eq!(s.dense_max_batch, Some(0), "0 turns the dense copy off");
        assert_eq!(s.models.iter().map(|m| m.path.to_str().unwrap()).collect::<Vec<_>>(), ["x", "y"]);
    }

    #[test]
    fn bad_settings_are_refused() {
        assert!(Settings::resolve(cli(&[])).is_err(), "no model");
        let err = Settings::resolve(cli(&["--model", "bad name=x"])).unwrap_err();
        assert!(format!("{err:#}").contains("model name `bad name`"), "{err:#}");
        assert!(Settings::resolve(cli(&["--model", "a=x", "--model", "a=y"])).is_err());
        assert!(Settings::resolve(cli(&["--model", "a=x", "--max-batch", "0"])).is_err());
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("s.toml");
        std::fs::write(&file, "model = [\"a=x\"]\nunknown_key = 1\n").unwrap();
        let err = Settings::resolve(cli(&["--config", file.to_str().unwrap()])).unwrap_err();
        assert!(format!("{err:#}").contains("unknown_key"), "{err:#}");
        std::fs::write(&file, "model = [\"a=x\"]\ntest_fail_forward_on_obs = 1.0\n").unwrap();
        assert!(Settings::resolve(cli(&["--config", file.to_str().unwrap()])).is_err(), "a flag only");
        std::fs::write(&file, "model = [\"a=x\"]\nmax_batch = \"many\"\n").unwrap();
        let err = Settings::resolve(cli(&["--config", file.to_str().unwrap()])).unwrap_err();
        assert!(format!("{err:#}").contains("max_batch"), "{err:#}");
        let err = Settings::resolve(cli(&["--model", "a=x", "--token", ""])).unwrap_err();
        assert!(format!("{err:#}").contains("is empty"), "{err:#}");
        assert!(Settings::resolve(cli(&["--model", "a=x", "--max-abs-obs", "0"])).is_err());
        let err = Settings::resolve(cli(&["--model", "a=x", "--max-abs-reward", "inf"])).unwrap_err();
        assert!(format!("{err:#}").contains("--max-abs-reward must be a positive finite number"), "{err:#}");
        let s = Settings::resolve(cli(&["--model", "a=x", "--max-abs-reward", "20"])).unwrap();
        assert_eq!(s.limits(), InputLimits { max_abs_reward: 20.0, ..InputLimits::default() });
        assert!(Settings::resolve(cli(&["--model", "a=x", "--max-trajectory-steps", "0"])).is_err());
        assert!(Settings::resolve(cli(&["--model", "a=x", "--tls-cert", "c.pem"])).is_err(), "a key too");
        let err = Settings::resolve(cli(&["--model", "a=x", "--tls-client-ca", "ca.pem"])).unwrap_err();
        assert!(format!("{err:#}").contains("--tls-cert"), "{err:#}");
        let pinned = ["--model", "a=x", "--inference-cpu", "0", "--torch-threads", "2"];
        let err = Settings::resolve(cli(&pinned)).unwrap_err();
        assert!(format!("{err:#}").contains("--torch-threads 1"), "{err:#}");
    }

    #[test]
    fn a_non_loopback_address_needs_authentication_or_the_explicit_override() {
        let open = ["--model", "a=x", "--grpc-addr", "0.0.0.0:0"];
        let err = Settings::resolve(cli(&open)).unwrap_err();
        let message = format!("{err:#}");
        for flag in ["0.0.0.0:0", "--token", "SDVT_TOKEN", "--tls-client-ca", "--allow-unauthenticated"] {
            assert!(message.contains(flag), "the refusal names {flag}: {message}");
        }
        let loopback = Settings::resolve(cli(&["--model", "a=x", "--http-addr", "[::1]:0"])).unwrap();
        assert!(loopback.warnings().is_empty(), "loopback needs nothing");
        let overridden = Settings::resolve(cli(&[&open[..], &["--allow-unauthenticated"]].concat())).unwrap();
        assert!(overridden.allow_unauthenticated);
        assert!(overridden.warnings()[0].contains("without authentication"), "{:?}", overridden.warnings());
        let token = Settings::resolve(cli(&[&open[..], &["--token", "secret-token"]].concat())).unwrap();
        let warnings = token.warnings().join("\n");
        assert!(warnings.contains("clear text") && !warnings.contains("secret-token"), "{warnings}");
        let tls = ["--tls-cert", "c.pem", "--tls-key", "k.pem", "--tls-client-ca", "ca.pem"];
        let mutual = Settings::resolve(cli(&[&open[..], &tls[..]].concat())).unwrap();
        assert!(mutual.warnings().is_empty(), "{:?}", mutual.warnings());
    }

    #[test]
    fn a_model_folder_holding_one_checkpoint_names_it() {
        let dir = tempfile::tempdir().unwrap();
        let checkpoint = |path: &Path| {
            std::fs::create_dir_all(path).unwrap();
            std::fs::write(path.join(sdvt_core::checkpoint::MANIFEST_FILE), "{}").unwrap();
        };
        let shipped = dir.path().join("models").join("agent");
        checkpoint(&shipped.join("checkpoint"));
        std::fs::create_dir_all(shipped.join("eval")).unwrap();
        checkpoint(&dir.path().join("models").join("bare"));
        let given = format!("a={}", shipped.display());
        let s = Settings::resolve(cli(&["--model", &given])).unwrap();
        assert_eq!(s.models[0].path, shipped.join("checkpoint"));
        let s = Settings::resolve(cli(&["--models-dir", dir.path().join("models").to_str().unwrap()])).unwrap();
        let found: Vec<(&str, PathBuf)> = s.models.iter().map(|m| (m.name.as_str(), m.path.clone())).collect();
        assert_eq!(found, [("agent", shipped.join("checkpoint")), ("bare", dir.path().join("models").join("bare"))]);
        checkpoint(&shipped.join("another"));
        let err = Settings::resolve(cli(&["--model", &given])).unwrap_err();
        assert!(format!("{err:#}").contains("several checkpoints"), "{err:#}");
    }

    /// Every setting has its flag and every flag (but `--config` and the hidden test hook) its
    /// setting; the help states each default once, as `Settings::default()` has it.
    #[test]
    fn the_help_states_each_default_as_settings_default_has_it() {
        let defaults = serde_json::to_value(Settings::default()).unwrap();
        let keys: BTreeSet<String> = defaults.as_object().unwrap().keys().cloned().collect();
        let command = command();
        let settings = command.get_arguments().filter(|a| !a.is_hide_set() && a.get_long() != Some("config"));
        let flags: BTreeSet<String> = settings.filter_map(|a| a.get_long()).map(|l| l.replace('-', "_")).collect();
        assert_eq!(flags, keys);
        for arg in command.get_arguments().filter(|a| a.get_long().is_some_and(|l| l != "config")) {
            let long = arg.get_long().unwrap();
            let help = arg.get_help().map(ToString::to_string).unwrap_or_default();
            let stated: Vec<&str> = help.match_indices("[default: ").map(|(i, _)| &help[i..]).collect();
            match shown(&defaults[long.replace('-', "_")]) {
                Some(default) => assert_eq!(stated, [format!("[default: {default}]")], "--{long}: {help}"),
                None => assert!(stated.len() <= 1, "--{long}: {help}"),
            }
        }
        let help = command.clone().render_help().to_string();
        assert!(help.contains("[default: 127.0.0.1:50051]") && help.contains("[default: 256]"), "{help}");
    }
}
