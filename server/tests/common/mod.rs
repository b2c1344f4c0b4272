//! Shared test support: checkpoints written in-process, real `sdvt-server` processes on free
//! loopback ports (killed when the guard drops), gRPC clients and request builders.
#![allow(dead_code)]

use sdvt_core::checkpoint::{self, BenchmarkRecord, CheckpointInfo};
use sdvt_core::{BenchmarkSpec, Config, Dims, SdvtModel};
use sdvt_server::proto;
use sdvt_server::proto::policy_service_client::PolicyServiceClient;
use std::io::{BufRead, BufReader, Read};
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::Duration;
use tonic::transport::Channel;

pub type Client = PolicyServiceClient<Channel>;

/// A small SDVT-LW model (fast to step on CPU) of the given sizes.
pub const SMALL: &[&str] =
    &["encoder_gru_hidden_size=16", "encoder_mixture_layers=[16]", "dispersion_layers=[16]", "policy_layers=[16]"];

pub fn config(preset: &str, profile: &str, benchmark: &str, overrides: &[&str]) -> Config {
    let spec = BenchmarkSpec { name: benchmark.into(), num_train_tasks: 8 };
    let overrides: Vec<String> = overrides.iter().map(|s| s.to_string()).collect();
    Config::resolve(preset, Some(profile), &spec, &overrides).expect("config resolves").0
}

/// Write a checkpoint of a freshly initialised model (weights from `init_seed`).
pub fn write_checkpoint(dir: &Path, dims: Dims, init_seed: u64, overrides: &[&str]) -> String {
    write_checkpoint_with(dir, &config("sdvt-lw", "cpu", "metaworld:ML10", overrides), dims, init_seed)
}

pub fn write_checkpoint_with(dir: &Path, config: &Config, dims: Dims, init_seed: u64) -> String {
    let model = SdvtModel::new(config, dims, tch::Device::Cpu, init_seed);
    let info = CheckpointInfo {
        source: sdvt_core::ConfigSource {
            preset: "sdvt-lw".into(),
            profile: "cpu".into(),
            benchmark: "metaworld:ML10".into(),
            overrides: vec![],
        },
        benchmark: BenchmarkRecord { name: "metaworld:ML10".into(), seed: 3, ..Default::default() },
        frames: 0,
        wall_time_s: 0.0,
        git_commit: None,
    };
    checkpoint::save(&model, &info, dir).expect("checkpoint saved")
}

pub const DIMS: Dims = Dims { obs_dim: 6, action_dim: 2 };

/// A temporary directory with one small checkpoint `<tmp>/m`.
pub fn small_checkpoint() -> (tempfile::TempDir, PathBuf) {
    let tmp = tempfile::tempdir().expect("tempdir");
    let path = tmp.path().join("m");
    write_checkpoint(&path, DIMS, 1, SMALL);
    (tmp, path)
}

/// A running server; killed (and reaped) on drop.
pub struct Server {
    child: Child,
    pub grpc: SocketAddr,
    pub http: SocketAddr,
    stderr: std::sync::Arc<std::sync::Mutex<String>>,
}

impl Server {
    /// Start `sdvt-server` with these arguments (plus free loopback ports) and wait for its
    /// `listening` line.
    pub fn start(args: &[&str]) -> Server {
        Self::start_with_env(args, &[])
    }

    /// As [`Server::start`], with these environment variables (other `SDVT_*` ones removed).
    pub fn start_with_env(args: &[&str], env: &[(&str, &str)]) -> Server {
        let mut command = Command::new(env!("CARGO_BIN_EXE_sdvt-server"));
        for (key, _) in std::env::vars().filter(|(k, _)| k.starts_with("SDVT_")) {
            command.env_remove(key);
        }
        let mut child = command
            .args(["--grpc-addr", "127.0.0.1:0", "--http-addr", "127.0.0.1:0"])
            .args(args)
            .envs(env.iter().copied())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .expect("sdvt-server starts");
        let stderr = std::sync::Arc::new(std::sync::Mutex::new(String::new()));
        let mut err_pipe = child.stderr.take().expect("stderr");
        let sink = stderr.clone();
        std::thread::spawn(move || {
            let mut buf = [0u8; 8192];
            while let Ok(n) = err_pipe.read(&mut buf) {
                if n == 0 {
                    break;
                }
                sink.lock().unwrap().push_str(&String::from_utf8_lossy(&buf[..n]));
            }
        });
        let stdout = child.stdout.take().expect("stdout");
        let (tx, rx) = mpsc::channel();
        std::thread::spawn(move || {
            let mut lines = BufReader::new(stdout).lines();
            if let Some(Ok(line)) = lines.next() {
                let _ = tx.send(line);
            }
            for _ in lines {}
        });
        let line = match rx.recv_timeout(Duration::from_secs(60)) {
            Ok(line) => line,
            Err(_) => {
                let _ = child.kill();
                let _ = child.wait();
                panic!("sdvt-server did not start: {}", stderr.lock().unwrap());
            }
        };
        let (grpc, http) = parse_listening(&line).unwrap_or_else(|| panic!("unexpected first line {line:?}"));
        Server { child, grpc, http, stderr }
    }

    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    pub fn stderr(&self) -> String {
        self.stderr.lock().unwrap().clone()
    }

    pub async fn client(&self) -> Client {
        let channel = Channel::from_shared(format!("http://{}", self.grpc)).unwrap().connect().await.expect("connect");
        PolicyServiceClient::new(channel).max_decoding_message_size(64 << 20).max_encoding_message_size(64 << 20)
    }

    pub fn url(&self, path: &str) -> String {
        format!("http://{}{path}", self.http)
    }

    /// Send SIGTERM and wait for the exit status.
    pub fn terminate(mut self) -> std::process::ExitStatus {
        // SAFETY: kill(2) on our own child's pid.
        unsafe { libc::kill(self.child.id() as i32, libc::SIGTERM) };
        let deadline = std::time::Instant::now() + Duration::from_secs(20);
        loop {
            if let Some(status) = self.child.try_wait().expect("wait") {
                return status;
            }
            assert!(std::time::Instant::now() < deadline, "the server did not stop on SIGTERM");
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

pub fn parse_listening(line: &str) -> Option<(SocketAddr, SocketAddr)> {
    let rest = line.strip_prefix("sdvt-server listening ")?;
    let mut grpc = None;
    let mut http = None;
    for part in rest.split_whitespace() {
        if let Some(a) = part.strip_prefix("grpc=") {
            grpc = a.parse().ok();
        } else if let Some(a) = part.strip_prefix("http=") {
            http = a.parse().ok();
        }
    }
    Some((grpc?, http?))
}

pub fn obs(n: usize, t: usize) -> Vec<f32> {
    (0..n).map(|i| ((i * 7 + t * 3) % 11) as f32 / 11.0 - 0.5).collect()
}

pub fn first(id: &str, epoch: u64, obs: Vec<f32>) -> proto::StepRequest {
    proto::StepRequest { session_id: id.into(), epoch, seq: 0, obs, episode_start: true, ..Default::default() }
}

pub fn ordinary(id: &str, epoch: u64, seq: u64, obs: Vec<f32>, reward: f32) -> proto::StepRequest {
    proto::StepRequest { session_id: id.into(), epoch, seq, obs, reward: Some(reward), ..Default::default() }
}

pub fn rollout_end(
    id: &str,
    epoch: u64,
    seq: u64,
    obs: Vec<f32>,
    reward: f32,
    terminal: Vec<f32>,
) -> proto::StepRequest {
    proto::StepRequest {
        session_id: id.into(),
        epoch,
        seq,
        obs,
        reward: Some(reward),
        terminal_obs: terminal,
        episode_start: true,
        ..Default::default()
    }
}

pub fn final_step(id: &str, epoch: u64, seq: u64, reward: f32, terminal: Vec<f32>) -> proto::StepRequest {
    proto::StepRequest {
        session_id: id.into(),
        epoch,
        seq,
        reward: Some(reward),
        terminal_obs: terminal,
        r#final: true,
        ..Default::default()
    }
}

/// The request of step `t` of a meta-episode of rollouts of `horizon` steps (t = 0 is the first
/// step; the step after the last transition of a rollout is a rollout end, the very last is final).
pub fn scripted_step(id: &str, epoch: u64, t: u64, horizon: u64, rollouts: u64, obs_dim: usize) -> proto::StepRequest {
    let o = |k: u64| obs(obs_dim, k as usize);
    let r = (t % 5) as f32 * 0.5;
    if t == 0 {
        first(id, epoch, o(0))
    } else if t == horizon * rollouts {
        final_step(id, epoch, t, r, o(t + 1000))
    } else if t.is_multiple_of(horizon) {
        rollout_end(id, epoch, t, o(t), r, o(t + 1000))
    } else {
        ordinary(id, epoch, t, o(t), r)
    }
}

pub async fn create(client: &mut Client, seed: u64, deterministic: bool) -> proto::CreateSessionResponse {
    client
        .create_session(proto::CreateSessionRequest { model: String::new(), seed, deterministic })
        .await
        .expect("session created")
        .into_inner()
}

pub fn field(status: &tonic::Status) -> Option<String> {
    status.metadata().get(sdvt_server::errors::FIELD_METADATA_KEY).and_then(|v| v.to_str().ok()).map(str::to_owned)
}

/// Assert a gRPC error's code, that it names `field` (metadata and message), and return it.
#[track_caller]
pub fn expect_error<T: std::fmt::Debug>(
    result: Result<T, tonic::Status>,
    code: tonic::Code,
    field_name: Option<&str>,
) -> tonic::Status {
    let status = result.expect_err("the call must fail");
    assert_eq!(status.code(), code, "{status:?}");
    assert_eq!(field(&status).as_deref(), field_name, "{status:?}");
    if let Some(name) = field_name {
        let bare = name.rsplit('.').next().unwrap_or(name);
        assert!(status.message().contains(bare), "the message names `{bare}`: {}", status.message());
    }
    status
}

pub fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len(), "lengths differ: {a:?} vs {b:?}");
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
}

pub fn assert_close(a: &[f32], b: &[f32], tol: f32, what: &str) {
    let d = max_abs_diff(a, b);
    assert!(d <= tol, "{what}: differ by {d} ({a:?} vs {b:?})");
}

pub fn assert_belief(a: &proto::Belief, b: &proto::Belief, tol: f32, what: &str) {
    assert_close(&a.omega_y, &b.omega_y, tol, &format!("{what} omega"));
    assert_close(&a.mu_z, &b.mu_z, tol, &format!("{what} mu"));
    assert_close(&a.logvar_z, &b.logvar_z, tol, &format!("{what} logvar"));
}

/// A value of a metric line `name value` (or `name{labels} value`) from /metrics text.
pub fn metric(text: &str, name: &str) -> Option<f64> {
    text.lines().filter(|l| !l.starts_with('#')).find_map(|l| {
        let (key, value) = l.rsplit_once(' ')?;
        (key == name).then(|| value.parse().ok()).flatten()
    })
}

pub fn read_all(path: &Path) -> String {
    std::fs::read_to_string(path).unwrap_or_default()
}
