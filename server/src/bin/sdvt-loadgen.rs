//! sdvt-loadgen: load generator and benchmark of an sdvt.v1 gRPC server (ARCHITECTURE.md,
//! "Budgets"). Without `--target` it writes an untrained SDVT-LW `paper` checkpoint
//! (obs 39, action 4) and starts `sdvt-server` on it (the binary beside this one). It measures:
//! * the loopback round trip of one session (unary and streaming): p50 and p99;
//! * steps/s at 1, 16, 64 and 256 concurrent sessions, each session a closed loop (streaming:
//!   one StepStream per session; unary: one Step call after another);
//! * the raw batched forward throughput of the same model in this process
//!   (`sdvt_core::protocol::step` on 256 agents, on libtorch), measured while the server is
//!   idle, and the raw forward of 1 agent (on the dense copy, as the server runs it);
//! * the RSS the server gains from 10,000 idle sessions (/proc/<pid>/status VmRSS).
//!
//! `--target HOST:PORT --pid PID` measures another server (the Python baseline of
//! bench/serving) the same way; `--json FILE` writes the figures.

use anyhow::{bail, Context};
use clap::Parser;
use sdvt_core::checkpoint::{self, BenchmarkRecord, CheckpointInfo};
use sdvt_core::protocol::{step, AgentState, DenseModel, StepModel, StepRequest};
use sdvt_core::{BenchmarkSpec, Config, Dims, SdvtModel};
use sdvt_server::proto::policy_service_client::PolicyServiceClient;
use sdvt_server::proto::{self, CreateSessionRequest};
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::transport::Channel;

#[derive(Debug, Parser)]
#[command(name = "sdvt-loadgen", about = "Benchmark an sdvt.v1 server: latency, throughput, idle memory")]
struct Args {
    /// gRPC address of a running server (default: start sdvt-server on a paper checkpoint).
    #[arg(long)]
    target: Option<String>,
    /// Pid of the target server (for its RSS).
    #[arg(long)]
    pid: Option<u32>,
    /// Checkpoint to serve and to run the raw forward on (default: a fresh SDVT-LW paper one).
    #[arg(long)]
    checkpoint: Option<PathBuf>,
    /// Extra arguments for the started sdvt-server.
    #[arg(long = "server-arg", allow_hyphen_values = true)]
    server_args: Vec<String>,
    /// Seconds of each throughput measurement (after 0.5 s of warm-up).
    #[arg(long, default_value_t = 3.0)]
    seconds: f64,
    #[arg(long, value_delimiter = ',', default_value = "1,16,64,256")]
    sessions: Vec<usize>,
    /// Comma-separated: unary, stream (one StepStream per session), mux (the sessions of a
    /// connection on one StepStream).
    #[arg(long, value_delimiter = ',', default_value = "unary,stream,mux")]
    mode: Vec<String>,
    /// Round trips timed for the latency figures.
    #[arg(long, default_value_t = 3000)]
    latency_steps: usize,
    /// Idle sessions for the memory figure (0 skips it).
    #[arg(long, default_value_t = 10_000)]
    idle_sessions: usize,
    /// Sessions per HTTP/2 connection.
    #[arg(long, default_value_t = 16)]
    sessions_per_connection: usize,
    /// libtorch threads of the raw forward (the server's --torch-threads).
    #[arg(long, default_value_t = 1)]
    torch_threads: i32,
    /// The server's --dense-max-batch: raw batches up to this size run on the dense copy, as there.
    #[arg(long, default_value_t = sdvt_server::config::DEFAULT_DENSE_MAX_BATCH)]
    dense_max_batch: usize,
    /// Skip the raw forward measurement.
    #[arg(long)]
    skip_raw: bool,
    #[arg(long, default_value = "sdvt-server")]
    label: String,
    /// Write the figures as JSON.
    #[arg(long)]
    json: Option<PathBuf>,
}

type Client = PolicyServiceClient<Channel>;

const OBS_DIM: usize = 39;
const ACTION_DIM: usize = 4;
const HORIZON: u64 = 500;

fn paper_checkpoint(dir: &Path) -> anyhow::Result<PathBuf> {
    let spec = BenchmarkSpec { name: "metaworld:ML10".into(), num_train_tasks: 10 };
    let (config, source) = Config::resolve("sdvt-lw", Some("paper"), &spec, &[])?;
    let model = SdvtModel::new(&config, Dims { obs_dim: OBS_DIM, action_dim: ACTION_DIM }, tch::Device::Cpu, 0);
    let info = CheckpointInfo {
        source,
        benchmark: BenchmarkRecord { name: spec.name, ..Default::default() },
        frames: 0,
        wall_time_s: 0.0,
        git_commit: None,
    };
    let path = dir.join("sdvt-lw-paper");
    checkpoint::save(&model, &info, &path)?;
    Ok(path)
}

struct Spawned {
    child: Child,
}

impl Drop for Spawned {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn start_server(checkpoint: &Path, extra: &[String]) -> anyhow::Result<(Spawned, String)> {
    let exe = std::env::current_exe()?;
    let bin = exe.with_file_name("sdvt-server");
    let mut child = Command::new(&bin)
        .args(["--grpc-addr", "127.0.0.1:0", "--http-addr", "127.0.0.1:0", "--log", "warn"])
        .arg("--model")
        .arg(format!("paper={}", checkpoint.display()))
        .args(extra)
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .with_context(|| format!("starting {}", bin.display()))?;
    let stdout = child.stdout.take().context("stdout")?;
    let spawned = Spawned { child };
    let mut line = String::new();
    BufReader::new(stdout).read_line(&mut line)?;
    let grpc = line
        .split_whitespace()
        .find_map(|p| p.strip_prefix("grpc="))
        .with_context(|| format!("unexpected first line {line:?}"))?
        .to_owned();
    Ok((spawned, grpc))
}

async fn connect(target: &str) -> anyhow::Result<Client> {
    let channel = Channel::from_shared(format!("http://{target}"))?.tcp_nodelay(true).connect().await?;
    Ok(PolicyServiceClient::new(channel))
}

fn obs_for(t: u64) -> Vec<f32> {
    (0..OBS_DIM).map(|i| (((i as u64 * 13 + t * 7) % 17) as f32 / 17.0) - 0.5).collect()
}

/// Step `t` of an endless meta-episode (a rollout end every HORIZON steps, never final).
fn request(id: &str, t: u64) -> proto::StepRequest {
    let mut r =
        proto::StepRequest { session_id: id.to_owned(), epoch: 1, seq: t, obs: obs_for(t), ..Default::default() };
    if t == 0 {
        r.episode_start = true;
    } else {
        r.reward = Some(0.5);
        if t.is_multiple_of(HORIZON) {
            r.episode_start = true;
            r.terminal_obs = obs_for(t + 1);
        }
    }
    r
}

async fn new_session(client: &mut Client, seed: u64) -> anyhow::Result<String> {
    let request = CreateSessionRequest { model: String::new(), seed, deterministic: false };
    Ok(client.create_session(request).await?.into_inner().session_id)
}

/// One session's closed loop over its own StepStream.
struct Streamer {
    tx: mpsc::Sender<proto::StepRequest>,
    rx: tonic::Streaming<proto::StepResponse>,
    id: String,
    t: u64,
}

impl Streamer {
    /// Open the stream with its first step already queued (a server may send its response
    /// headers only with the first response).
    async fn open(client: &mut Client, seed: u64) -> anyhow::Result<Self> {
        let id = new_session(client, seed).await?;
        let (tx, requests) = mpsc::channel(4);
        tx.send(request(&id, 0)).await.map_err(|_| anyhow::anyhow!("stream closed"))?;
        let rx = client.step_stream(ReceiverStream::new(requests)).await?.into_inner();
        Ok(Self { tx, rx, id, t: 0 })
    }

    async fn step(&mut self) -> anyhow::Result<()> {
        if self.t > 0 {
            self.tx.send(request(&self.id, self.t)).await.map_err(|_| anyhow::anyhow!("stream closed"))?;
        }
        match self.rx.message().await? {
            Some(_) => {
                self.t += 1;
                Ok(())
            }
            None => bail!("the stream ended"),
        }
    }
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    let i = ((sorted.len() as f64 - 1.0) * p).round() as usize;
    sorted[i.min(sorted.len() - 1)]
}

/// (p50, p99) of one session's round trips, in milliseconds.
async fn latency(client: &mut Client, streaming: bool, n: usize) -> anyhow::Result<(f64, f64)> {
    let warmup = 300;
    let mut times = Vec::with_capacity(n);
    if streaming {
        let mut s = Streamer::open(client, 1).await?;
        for i in 0..warmup + n {
            let start = Instant::now();
            s.step().await?;
            if i >= warmup {
                times.push(start.elapsed().as_secs_f64() * 1e3);
            }
        }
    } else {
        let id = new_session(client, 2).await?;
        for t in 0..(warmup + n) as u64 {
            let start = Instant::now();
            client.step(request(&id, t)).await?;
            if t as usize >= warmup {
                times.push(start.elapsed().as_secs_f64() * 1e3);
            }
        }
    }
    times.sort_by(f64::total_cmp);
    Ok((percentile(&times, 0.5), percentile(&times, 0.99)))
}

/// The closed loops of several sessions multiplexed on ONE StepStream: each response of a
/// session sends that session's next step.
async fn mux_loop(
    mut client: Client,
    seeds: Vec<u64>,
    done: Arc<AtomicU64>,
    stop: Arc<AtomicBool>,
) -> anyhow::Result<()> {
    let mut ids = Vec::new();
    for &seed in &seeds {
        ids.push(new_session(&mut client, seed).await?);
    }
    let index: std::collections::HashMap<String, usize> = ids.iter().cloned().zip(0..).collect();
    let mut next = vec![0u64; ids.len()];
    let (tx, requests) = mpsc::channel(2 * ids.len() + 4);
    for id in &ids {
        tx.send(request(id, 0)).await.map_err(|_| anyhow::anyhow!("stream closed"))?;
    }
    let mut responses = client.step_stream(ReceiverStream::new(requests)).await?.into_inner();
    let mut outstanding = ids.len();
    while outstanding > 0 {
        let Some(response) = responses.message().await? else { bail!("the stream ended") };
        done.fetch_add(1, Ordering::Relaxed);
        let i = *index.get(&response.session_id).context("a response of an unknown session")?;
        next[i] += 1;
        if stop.load(Ordering::Relaxed) {
            outstanding -= 1;
        } else {
            tx.send(request(&ids[i], next[i])).await.map_err(|_| anyhow::anyhow!("stream closed"))?;
        }
    }
    Ok(())
}

#[derive(Clone, Copy, PartialEq, Eq)]
enum Mode {
    Unary,
    /// One StepStream per session.
    Stream,
    /// The sessions of each connection multiplexed on one StepStream.
    Mux,
}

impl Mode {
    fn name(self) -> &'static str {
        match self {
            Mode::Unary => "unary",
            Mode::Stream => "stream",
            Mode::Mux => "mux",
        }
    }
}

/// Steps/s of `sessions` concurrent closed-loop sessions.
async fn throughput(clients: &[Client], sessions: usize, mode: Mode, seconds: f64) -> anyhow::Result<f64> {
    let done = Arc::new(AtomicU64::new(0));
    let stop = Arc::new(AtomicBool::new(false));
    let mut tasks = Vec::new();
    if mode == Mode::Mux {
        for (c, client) in clients.iter().enumerate() {
            let seeds: Vec<u64> = (0..sessions as u64).filter(|i| *i as usize % clients.len() == c).collect();
            if !seeds.is_empty() {
                tasks.push(tokio::spawn(mux_loop(client.clone(), seeds, done.clone(), stop.clone())));
            }
        }
    }
    for i in (0..sessions).filter(|_| mode != Mode::Mux) {
        let mut client = clients[i % clients.len()].clone();
        let (done, stop) = (done.clone(), stop.clone());
        let streaming = mode == Mode::Stream;
        tasks.push(tokio::spawn(async move {
            if streaming {
                let mut s = Streamer::open(&mut client, i as u64).await?;
                while !stop.load(Ordering::Relaxed) {
                    s.step().await?;
                    done.fetch_add(1, Ordering::Relaxed);
                }
            } else {
                let id = new_session(&mut client, i as u64).await?;
                let mut t = 0;
                while !stop.load(Ordering::Relaxed) {
                    client.step(request(&id, t)).await?;
                    t += 1;
                    done.fetch_add(1, Ordering::Relaxed);
                }
            }
            anyhow::Ok(())
        }));
    }
    tokio::time::sleep(Duration::from_millis(500)).await;
    let (c0, t0) = (done.load(Ordering::Relaxed), Instant::now());
    tokio::time::sleep(Duration::from_secs_f64(seconds)).await;
    let (c1, elapsed) = (done.load(Ordering::Relaxed), t0.elapsed().as_secs_f64());
    stop.store(true, Ordering::Relaxed);
    for task in tasks {
        task.await??;
    }
    Ok((c1 - c0) as f64 / elapsed)
}

/// Steps/s of core::protocol::step on `batch` agents in this process.
fn raw_forward(checkpoint: &Path, batch: usize, seconds: f64, threads: i32, dense: bool) -> anyhow::Result<f64> {
    tch::set_num_threads(threads);
    let torch = checkpoint::load(checkpoint, tch::Device::Cpu)?.model;
    let dense = dense.then(|| DenseModel::new(&torch));
    let with_helper = dense.as_ref().map(DenseModel::with_helper);
    // One agent: the dense copy with its helper, as the server steps one session at rest.
    let model: &dyn StepModel = match (&dense, &with_helper) {
        (_, Some(helped)) if batch == 1 => helped,
        (Some(dense), _) => dense,
        _ => &torch,
    };
    let mut agents: Vec<AgentState> = (0..batch).map(|i| AgentState::new(model, i as u64, false)).collect();
    let obs: Vec<Vec<f32>> = (0..batch as u64).map(obs_for).collect();
    let first: Vec<StepRequest> = obs.iter().map(|o| StepRequest::First { obs: o }).collect();
    let ordinary: Vec<StepRequest> = obs.iter().map(|o| StepRequest::Ordinary { obs: o, reward: 0.5 }).collect();
    let mut run = |requests: &[StepRequest]| -> anyhow::Result<()> {
        let mut refs: Vec<&mut AgentState> = agents.iter_mut().collect();
        step(model, &mut refs, requests, false).map_err(|(i, e)| anyhow::anyhow!("agent {i}: {e}"))?;
        Ok(())
    };
    run(&first)?;
    for _ in 0..20 {
        run(&ordinary)?;
    }
    let start = Instant::now();
    let mut calls = 0;
    while start.elapsed().as_secs_f64() < seconds {
        run(&ordinary)?;
        calls += 1;
    }
    Ok((calls * batch) as f64 / start.elapsed().as_secs_f64())
}

fn rss_kib(pid: u32) -> anyhow::Result<u64> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status"))?;
    let line = status.lines().find(|l| l.starts_with("VmRSS:")).context("VmRSS")?;
    Ok(line.split_whitespace().nth(1).context("VmRSS value")?.parse()?)
}

/// RSS gained by `n` idle sessions, in MB.
async fn idle_memory(clients: &[Client], pid: u32, n: usize) -> anyhow::Result<f64> {
    let before = rss_kib(pid)?;
    let per_task = n.div_ceil(32);
    let mut tasks = Vec::new();
    for k in 0..32 {
        let mut client = clients[k % clients.len()].clone();
        let count = per_task.min(n.saturating_sub(k * per_task));
        tasks.push(tokio::spawn(async move {
            for i in 0..count {
                new_session(&mut client, (k * per_task + i) as u64 + 1_000_000).await?;
            }
            anyhow::Ok(())
        }));
    }
    for task in tasks {
        task.await??;
    }
    tokio::time::sleep(Duration::from_millis(500)).await;
    let after = rss_kib(pid)?;
    Ok((after as f64 - before as f64) * 1024.0 / 1e6)
}

#[tokio::main(flavor = "multi_thread")]
async fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    let tmp = std::env::temp_dir().join(format!("sdvt-loadgen-{}", std::process::id()));
    let checkpoint = match &args.checkpoint {
        Some(c) => c.clone(),
        None => {
            std::fs::create_dir_all(&tmp)?;
            paper_checkpoint(&tmp)?
        }
    };
    let mut spawned = None;
    let (target, pid) = match &args.target {
        Some(t) => (t.clone(), args.pid),
        None => {
            let (server, grpc) = start_server(&checkpoint, &args.server_args)?;
            let pid = server.child.id();
            spawned = Some(server);
            (grpc, Some(pid))
        }
    };
    println!("sdvt-loadgen: {} at {target} (pid {pid:?}), checkpoint {}", args.label, checkpoint.display());
    let mut figures = serde_json::Map::new();
    figures.insert("label".into(), args.label.clone().into());
    let mut modes = Vec::new();
    for m in &args.mode {
        modes.push(match m.as_str() {
            "unary" => Mode::Unary,
            "stream" => Mode::Stream,
            "mux" => Mode::Mux,
            other => bail!("--mode {other}: unary, stream or mux"),
        });
    }
    let mut client = connect(&target).await?;
    let max_sessions = args.sessions.iter().copied().max().unwrap_or(1);
    let connections = max_sessions.div_ceil(args.sessions_per_connection.max(1)).max(1);
    let mut clients = Vec::new();
    for _ in 0..connections {
        clients.push(connect(&target).await?);
    }
    // Memory first, on a server that has only been warmed up by one short session.
    latency(&mut client, false, 100).await?;
    if let (Some(pid), true) = (pid, args.idle_sessions > 0) {
        let mb = idle_memory(&clients, pid, args.idle_sessions).await?;
        println!("memory: {} idle sessions add {mb:.1} MB RSS", args.idle_sessions);
        figures.insert("idle_sessions".into(), args.idle_sessions.into());
        figures.insert("idle_rss_mb".into(), mb.into());
    }
    for &mode in modes.iter().filter(|&&m| m != Mode::Mux) {
        let (name, streaming) = (mode.name(), mode == Mode::Stream);
        let (p50, p99) = latency(&mut client, streaming, args.latency_steps).await?;
        println!("latency {name:6} 1 session: p50 {p50:.3} ms, p99 {p99:.3} ms ({} round trips)", args.latency_steps);
        figures.insert(format!("latency_{name}_p50_ms"), p50.into());
        figures.insert(format!("latency_{name}_p99_ms"), p99.into());
    }
    for &mode in &modes {
        let name = mode.name();
        for &n in &args.sessions {
            let used = n.div_ceil(args.sessions_per_connection.max(1)).max(1);
            let rate = throughput(&clients[..used], n, mode, args.seconds).await?;
            println!("throughput {name:6} {n:4} sessions: {rate:9.0} steps/s");
            figures.insert(format!("throughput_{name}_{n}"), rate.into());
        }
    }
    if !args.skip_raw {
        let (threads, dense) = (args.torch_threads, |rows| rows <= args.dense_max_batch);
        let raw = tokio::task::block_in_place(|| raw_forward(&checkpoint, 256, args.seconds, threads, dense(256)))?;
        let single = tokio::task::block_in_place(|| raw_forward(&checkpoint, 1, 1.0, threads, dense(1)))?;
        let engine = |rows| match rows {
            1 if dense(1) => "dense copy with its helper thread".to_owned(),
            _ if dense(rows) => "dense copy".to_owned(),
            _ => format!("libtorch, {threads} thread(s)"),
        };
        println!("raw forward of 1 agent ({}): {:.3} ms per step", engine(1), 1e3 / single);
        figures.insert("raw_forward_1_ms".into(), (1e3 / single).into());
        println!("raw batched forward (core::protocol::step, 256 agents, {}): {raw:.0} steps/s", engine(256));
        figures.insert("raw_forward_256".into(), raw.into());
        for &mode in &modes {
            let name = mode.name();
            if let Some(rate) = figures.get(&format!("throughput_{name}_256")).and_then(|v| v.as_f64()) {
                println!("ratio {name} 256 sessions / raw forward: {:.2}", rate / raw);
                figures.insert(format!("ratio_{name}_256_to_raw"), (rate / raw).into());
            }
        }
    }
    if let Some(path) = &args.json {
        std::fs::write(path, serde_json::to_string_pretty(&serde_json::Value::Object(figures))?)?;
    }
    drop(spawned);
    let _ = std::fs::remove_dir_all(&tmp);
    Ok(())
}
