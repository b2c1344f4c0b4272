//! sdvt-loadgen: load generator and benchmark of an sdvt.v1 gRPC server (docs/design.md,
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
//! `--target HOST:PORT --pid PID` measures another server instead. `--baseline HOST:PORT`
//! measures a second server (the Python baseline of bench/serving) in the same run: every
//! figure is taken `--rounds` times, alternating between the two servers with each round
//! starting on the other (and the raw forward right after each round at 256 sessions), and a
//! ratio is the median of the rounds' ratios.
//! Before measuring, both servers must give the same first-step omega_y (it carries no noise).
//! `--tls-cert C --tls-key K --tls-ca CA` measures, in the same alternating way, a second
//! sdvt-server started on the same checkpoint with TLS (that certificate), reached over TLS
//! trusting CA: the ratios are then what TLS costs (docs/serving.md, "Running it off
//! loopback"). `--json FILE` writes the figures.
//!
//! `--soak SECONDS` replaces these measurements by steady streaming traffic beside idle
//! sessions (see `soak`).

mod servers;
mod soak;
mod traffic;

use anyhow::{bail, Context};
use clap::Parser;
use sdvt_core::checkpoint;
use sdvt_core::protocol::DenseModel;
use sdvt_server::proto::policy_service_client::PolicyServiceClient;
use sdvt_server::proto::CreateSessionRequest;
use servers::{connect, paper_checkpoint, start_server, tls_connector};
use std::path::{Path, PathBuf};
use tokio_rustls::TlsConnector;
use tonic::transport::Channel;
use traffic::{idle_memory, keyed, latency, percentile, raw_forward, request_of, throughput, Mode};

// Small allocations on the transport path (h2 frames, protobuf messages) are frequent and
// cross threads: with glibc, malloc and free took about 6% of the transport thread at 256
// streaming sessions (an A/B of the whole benchmark stayed within this machine's noise).
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

#[derive(Debug, Parser)]
#[command(name = "sdvt-loadgen", about = "Benchmark an sdvt.v1 server: latency, throughput, idle memory")]
struct Args {
    /// gRPC address of a running server (default: start sdvt-server on a paper checkpoint).
    #[arg(long)]
    target: Option<String>,
    /// Pid of the target server (for its RSS).
    #[arg(long)]
    pid: Option<u32>,
    /// gRPC address of a second server measured in the same run (the Python baseline): each
    /// figure is taken from both servers in alternating rounds, so that the drift of a shared
    /// machine enters both sides of a ratio alike.
    #[arg(long)]
    baseline: Option<String>,
    /// Pid of the baseline server (for its RSS).
    #[arg(long)]
    baseline_pid: Option<u32>,
    #[arg(long, default_value = "python-baseline")]
    baseline_label: String,
    /// Rounds of every measurement: a figure is the median over rounds, a ratio the median of
    /// the rounds' ratios.
    #[arg(long, default_value_t = 3)]
    rounds: usize,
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
    /// The server's --dense-max-batch: raw batches up to this size run on the dense copy, as
    /// there [default: every batch, the server's default].
    #[arg(long)]
    dense_max_batch: Option<usize>,
    /// Worker threads of this load generator's async runtime.
    #[arg(long, default_value_t = 2)]
    client_threads: usize,
    /// Skip the raw forward measurement.
    #[arg(long)]
    skip_raw: bool,
    #[arg(long, default_value = "sdvt-server")]
    label: String,
    /// Write the figures as JSON.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Also start an sdvt-server with TLS on this certificate chain (PEM) and measure it as the
    /// second server, reached over TLS: with --tls-key and --tls-ca.
    #[arg(long, requires_all = ["tls_key", "tls_ca"], conflicts_with_all = ["baseline", "target", "soak"])]
    tls_cert: Option<PathBuf>,
    /// The private key of --tls-cert (PEM).
    #[arg(long, requires = "tls_cert")]
    tls_key: Option<PathBuf>,
    /// The CA the TLS client trusts (PEM).
    #[arg(long, requires = "tls_cert")]
    tls_ca: Option<PathBuf>,
    /// Only soak: --soak-sessions streaming sessions for this many seconds beside
    /// --idle-sessions idle ones; prints steps/s, p50/p99, RSS and errors per interval.
    #[arg(long, value_name = "SECONDS", conflicts_with = "baseline")]
    soak: Option<f64>,
    /// Streaming sessions of the soak.
    #[arg(long, default_value_t = 256)]
    soak_sessions: usize,
    /// Seconds between the soak's reports.
    #[arg(long, default_value_t = 30.0)]
    soak_interval: f64,
}

pub(crate) type Client = PolicyServiceClient<Channel>;

pub(crate) const OBS_DIM: usize = 39;
pub(crate) const ACTION_DIM: usize = 4;
pub(crate) const HORIZON: u64 = 500;

fn write_json(path: Option<&Path>, figures: &serde_json::Value) -> anyhow::Result<()> {
    if let Some(path) = path {
        std::fs::write(path, serde_json::to_string_pretty(figures)?)?;
    }
    Ok(())
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(args.client_threads.max(1))
        .enable_all()
        .build()?
        .block_on(run(args))
}

/// A server under measurement and its figures.
struct Target {
    label: String,
    pid: Option<u32>,
    /// For the latency and idle-memory figures.
    control: Client,
    /// One connection per `--sessions-per-connection` sessions.
    clients: Vec<Client>,
    figures: serde_json::Map<String, serde_json::Value>,
}

impl Target {
    async fn connect(
        label: &str,
        addr: &str,
        pid: Option<u32>,
        connections: usize,
        tls: Option<&TlsConnector>,
    ) -> anyhow::Result<Self> {
        let mut clients = Vec::new();
        for _ in 0..connections {
            clients.push(connect(addr, tls).await?);
        }
        let control = connect(addr, tls).await?;
        Ok(Self { label: label.to_owned(), pid, control, clients, figures: serde_json::Map::new() })
    }

    /// Record the rounds of one figure and their median.
    fn record(&mut self, key: &str, rounds: &[f64]) -> f64 {
        let m = median(rounds);
        self.figures.insert(key.to_owned(), m.into());
        self.figures.insert(format!("{key}_rounds"), rounds.to_vec().into());
        m
    }
}

/// Record the per-round ratios `ours / theirs` under `key` and their median, which it returns.
fn record_ratio(
    ratios: &mut serde_json::Map<String, serde_json::Value>,
    key: &str,
    ours: &[f64],
    theirs: &[f64],
) -> f64 {
    let per_round: Vec<f64> = ours.iter().zip(theirs).map(|(a, b)| a / b).collect();
    let ratio = median(&per_round);
    ratios.insert(key.to_owned(), ratio.into());
    ratios.insert(format!("{key}_rounds"), per_round.into());
    ratio
}

/// The order in which round `round` measures `n` servers: each round starts one server later,
/// since on this machine the first of back-to-back measurements tends to come out faster
/// (docs/design.md, "Budgets").
fn in_turn(round: usize, n: usize) -> impl Iterator<Item = usize> {
    (0..n).map(move |i| (i + round) % n)
}

fn median(values: &[f64]) -> f64 {
    let mut sorted = values.to_vec();
    sorted.sort_by(f64::total_cmp);
    match sorted.len() {
        0 => f64::NAN,
        n if n % 2 == 1 => sorted[n / 2],
        n => 0.5 * (sorted[n / 2 - 1] + sorted[n / 2]),
    }
}

/// The first step's omega_y of a fresh deterministic session.
async fn first_belief(client: &mut Client) -> anyhow::Result<Vec<f32>> {
    let request = CreateSessionRequest { model: String::new(), seed: 7, deterministic: true };
    let id = client.create_session(keyed(request, 7)).await?.into_inner().session_id;
    let response = client.step(keyed(request_of(&id, 0), 7)).await?.into_inner();
    let belief = response.belief.context("a step response without a belief")?;
    Ok(belief.omega_y)
}

/// The two servers must compute the same model. The first step's omega_y carries no noise (z
/// does: its head reads the sampled y).
async fn check_agreement(ours: &mut Target, theirs: &mut Target) -> anyhow::Result<()> {
    let (a, b) = (first_belief(&mut ours.control).await?, first_belief(&mut theirs.control).await?);
    let worst = a.iter().zip(&b).map(|(x, y)| (x - y).abs()).fold(0.0f32, f32::max);
    if a.len() != b.len() || worst > 1e-4 {
        bail!("{} and {} disagree on the first omega_y (largest difference {worst:e})", ours.label, theirs.label);
    }
    println!("agreement: the first omega_y of {} and {} differs by at most {worst:.1e}", ours.label, theirs.label);
    Ok(())
}

async fn run(args: Args) -> anyhow::Result<()> {
    let tmp = std::env::temp_dir().join(format!("sdvt-loadgen-{}", std::process::id()));
    let checkpoint = match &args.checkpoint {
        Some(c) => c.clone(),
        None => {
            std::fs::create_dir_all(&tmp)?;
            paper_checkpoint(&tmp)?
        }
    };
    let mut modes = Vec::new();
    for m in &args.mode {
        modes.push(match m.as_str() {
            "unary" => Mode::Unary,
            "stream" => Mode::Stream,
            "mux" => Mode::Mux,
            other => bail!("--mode {other}: unary, stream or mux"),
        });
    }
    let rounds = args.rounds.max(1);
    let mut server_args = args.server_args.clone();
    if let Some(seconds) = args.soak {
        // The idle sessions must outlive the soak.
        let ttl_ms = ((seconds + 600.0) * 1e3) as u64;
        server_args.extend(["--session-ttl-ms".to_owned(), ttl_ms.to_string()]);
    }
    let mut spawned = None;
    let (addr, pid) = match &args.target {
        Some(t) => (t.clone(), args.pid),
        None => {
            let (server, grpc) = start_server(&checkpoint, &server_args)?;
            let pid = server.child.id();
            spawned = Some(server);
            (grpc, Some(pid))
        }
    };
    let per_connection = args.sessions_per_connection.max(1);
    let most_sessions = args.sessions.iter().copied().chain(args.soak.map(|_| args.soak_sessions)).max();
    let connections = most_sessions.unwrap_or(1).div_ceil(per_connection).max(1);
    let mut targets = vec![Target::connect(&args.label, &addr, pid, connections, None).await?];
    println!("sdvt-loadgen: {} at {addr} (pid {pid:?}), checkpoint {}", args.label, checkpoint.display());
    if let Some(seconds) = args.soak {
        let options = soak::SoakOptions {
            seconds,
            streaming: args.soak_sessions,
            idle: args.idle_sessions,
            interval: args.soak_interval,
        };
        let target = &mut targets[0];
        let figures = soak::soak(&target.clients, &mut target.control, pid, &options).await?;
        write_json(args.json.as_deref(), &figures)?;
        drop(spawned);
        let _ = std::fs::remove_dir_all(&tmp);
        return Ok(());
    }
    let mut spawned_tls = None;
    if let Some(baseline) = &args.baseline {
        targets.push(Target::connect(&args.baseline_label, baseline, args.baseline_pid, connections, None).await?);
        println!("sdvt-loadgen: {} at {baseline} (pid {:?})", args.baseline_label, args.baseline_pid);
    } else if let (Some(cert), Some(key), Some(ca)) = (&args.tls_cert, &args.tls_key, &args.tls_ca) {
        let mut tls_args = server_args.clone();
        tls_args.extend([
            "--tls-cert".into(),
            cert.display().to_string(),
            "--tls-key".into(),
            key.display().to_string(),
        ]);
        let (server, grpc) = start_server(&checkpoint, &tls_args)?;
        let tls_pid = server.child.id();
        spawned_tls = Some(server);
        let label = format!("{}-tls", args.label);
        targets.push(Target::connect(&label, &grpc, Some(tls_pid), connections, Some(&tls_connector(ca)?)).await?);
        println!("sdvt-loadgen: {label} at {grpc} (pid {tls_pid}), over TLS");
    }
    if targets.len() == 2 {
        let (ours, theirs) = targets.split_at_mut(1);
        check_agreement(&mut ours[0], &mut theirs[0]).await?;
    }
    // Memory first, on servers that have only been warmed up by one short session.
    for target in &mut targets {
        latency(&mut target.control, false, 100).await?;
        if let (Some(pid), true) = (target.pid, args.idle_sessions > 0) {
            let mb = idle_memory(&target.clients, pid, args.idle_sessions).await?;
            println!("memory {}: {} idle sessions add {mb:.1} MB RSS", target.label, args.idle_sessions);
            target.figures.insert("idle_sessions".into(), args.idle_sessions.into());
            target.figures.insert("idle_rss_mb".into(), mb.into());
        }
    }
    for &mode in modes.iter().filter(|&&m| m != Mode::Mux) {
        let (name, streaming) = (mode.name(), mode == Mode::Stream);
        let mut p50s = vec![Vec::new(); targets.len()];
        let mut p99s = vec![Vec::new(); targets.len()];
        for round in 0..rounds {
            for k in in_turn(round, targets.len()) {
                let (p50, p99) = latency(&mut targets[k].control, streaming, args.latency_steps).await?;
                p50s[k].push(p50);
                p99s[k].push(p99);
            }
        }
        for (k, target) in targets.iter_mut().enumerate() {
            let p50 = target.record(&format!("latency_{name}_p50_ms"), &p50s[k]);
            let p99 = target.record(&format!("latency_{name}_p99_ms"), &p99s[k]);
            println!(
                "latency {name:6} 1 session, {}: p50 {p50:.3} ms, p99 {p99:.3} ms (median of {rounds} x {} round trips)",
                target.label, args.latency_steps
            );
        }
    }
    // Unset: every batch, as on the server.
    let dense_max_batch = args.dense_max_batch.unwrap_or(usize::MAX);
    let (threads, dense) = (args.torch_threads, |rows| rows <= dense_max_batch);
    // The raw forward's model, loaded once: libtorch with the server's threads, and its dense
    // copy for the batches the server runs on one.
    let raw_model = if args.skip_raw {
        None
    } else {
        tch::set_num_threads(threads);
        let torch = checkpoint::load(&checkpoint, tch::Device::Cpu)?.model;
        let copy = DenseModel::new(&torch);
        Some((torch, copy))
    };
    let raw = |batch: usize, seconds: f64| -> anyhow::Result<f64> {
        let (torch, copy) = raw_model.as_ref().context("the raw forward is skipped")?;
        tokio::task::block_in_place(|| raw_forward(torch, dense(batch).then_some(copy), batch, seconds))
    };
    let mut ratios = serde_json::Map::new();
    for &mode in &modes {
        let name = mode.name();
        for &n in &args.sessions {
            let used = n.div_ceil(per_connection).max(1);
            let with_raw = n == 256 && raw_model.is_some();
            let mut rates = vec![Vec::new(); targets.len()];
            let mut p50s = vec![Vec::new(); targets.len()];
            let mut p99s = vec![Vec::new(); targets.len()];
            let mut raws = Vec::new();
            for round in 0..rounds {
                for k in in_turn(round, targets.len()) {
                    let measured = throughput(&targets[k].clients[..used], n, mode, args.seconds).await?;
                    rates[k].push(measured.rate);
                    if !measured.round_trips_ms.is_empty() {
                        p50s[k].push(percentile(&measured.round_trips_ms, 0.5));
                        p99s[k].push(percentile(&measured.round_trips_ms, 0.99));
                    }
                }
                if with_raw {
                    raws.push(raw(256, args.seconds)?);
                }
            }
            for (k, target) in targets.iter_mut().enumerate() {
                let rate = target.record(&format!("throughput_{name}_{n}"), &rates[k]);
                let mut line = format!("throughput {name:6} {n:4} sessions, {}: {rate:9.0} steps/s", target.label);
                if !p50s[k].is_empty() {
                    let p50 = target.record(&format!("latency_{name}_{n}_p50_ms"), &p50s[k]);
                    let p99 = target.record(&format!("latency_{name}_{n}_p99_ms"), &p99s[k]);
                    line += &format!(", round trip p50 {p50:.2} ms, p99 {p99:.2} ms");
                }
                println!("{line}");
            }
            if let Some(theirs) = rates.get(1) {
                let ratio = record_ratio(&mut ratios, &format!("throughput_{name}_{n}_vs_baseline"), &rates[0], theirs);
                println!("ratio {name} {n} sessions, {} / {}: {ratio:.2}", targets[0].label, targets[1].label);
            }
            if with_raw {
                let ratio = record_ratio(&mut ratios, &format!("ratio_{name}_256_to_raw"), &rates[0], &raws);
                let raw = targets[0].record(&format!("raw_forward_256_{name}"), &raws);
                println!("ratio {name} 256 sessions / raw forward: {ratio:.2} (raw {raw:.0} steps/s)");
            }
        }
    }
    if raw_model.is_some() {
        let single = raw(1, 1.0)?;
        let engine = |rows| match rows {
            1 if dense(1) => "dense copy with its helper thread".to_owned(),
            _ if dense(rows) => "dense copy".to_owned(),
            _ => format!("libtorch, {threads} thread(s)"),
        };
        println!("raw forward of 1 agent ({}): {:.3} ms per step", engine(1), 1e3 / single);
        println!("raw batched forward: core::protocol::step on 256 agents, {}", engine(256));
        targets[0].figures.insert("raw_forward_1_ms".into(), (1e3 / single).into());
    }
    if let Some(path) = &args.json {
        let mut out = serde_json::Map::new();
        out.insert("rounds".into(), rounds.into());
        out.insert("targets".into(), targets.iter().map(|t| t.label.clone()).collect::<Vec<_>>().into());
        for target in &targets {
            out.insert(target.label.clone(), serde_json::Value::Object(target.figures.clone()));
        }
        out.insert("ratios".into(), serde_json::Value::Object(ratios));
        write_json(Some(path), &serde_json::Value::Object(out))?;
    }
    drop((spawned, spawned_tls));
    let _ = std::fs::remove_dir_all(&tmp);
    Ok(())
}
