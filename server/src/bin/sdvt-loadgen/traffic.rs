//! The traffic sdvt-loadgen sends and what it measures of it: an endless meta-episode's steps,
//! closed-loop sessions (unary, one stream each, or multiplexed on one stream), their round
//! trips and steps/s, the raw forward in this process, and the memory of idle sessions.

use crate::{Client, HORIZON, OBS_DIM};
use anyhow::{bail, Context};
use sdvt_core::protocol::{step, AgentState, DenseModel, StepModel, StepRequest};
use sdvt_core::SdvtModel;
use sdvt_server::proto::{self, CreateSessionRequest};
use sdvt_server::service::SESSION_KEY_HEADER;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;

pub(crate) fn obs_for(t: u64) -> Vec<f32> {
    (0..OBS_DIM).map(|i| (((i as u64 * 13 + t * 7) % 17) as f32 / 17.0) - 0.5).collect()
}

/// Step `t` of an endless meta-episode (a rollout end every HORIZON steps, never final).
pub(crate) fn request_of(id: &str, t: u64) -> proto::StepRequest {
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

/// `message` with the routing key of the session of `seed`: a proxy in front of replicas sends
/// every call of a session to the same replica by this key (docs/replicas.md, "Routing"). The
/// mux mode shares one stream among sessions and so cannot be routed by session.
pub(crate) fn keyed<T>(message: T, seed: u64) -> tonic::Request<T> {
    let mut request = tonic::Request::new(message);
    let key = format!("loadgen-{seed}").parse().expect("an ASCII key");
    request.metadata_mut().insert(SESSION_KEY_HEADER, key);
    request
}

pub(crate) async fn new_session(client: &mut Client, seed: u64) -> anyhow::Result<String> {
    let request = CreateSessionRequest { model: String::new(), seed, deterministic: false };
    Ok(client.create_session(keyed(request, seed)).await?.into_inner().session_id)
}

/// One session's closed loop over its own StepStream.
pub(crate) struct Streamer {
    tx: mpsc::Sender<proto::StepRequest>,
    rx: tonic::Streaming<proto::StepResponse>,
    id: String,
    t: u64,
}

impl Streamer {
    /// Open the stream with its first step already queued (a server may send its response
    /// headers only with the first response).
    pub(crate) async fn open(client: &mut Client, seed: u64) -> anyhow::Result<Self> {
        let id = new_session(client, seed).await?;
        let (tx, requests) = mpsc::channel(4);
        tx.send(request_of(&id, 0)).await.map_err(|_| anyhow::anyhow!("stream closed"))?;
        let rx = client.step_stream(keyed(ReceiverStream::new(requests), seed)).await?.into_inner();
        Ok(Self { tx, rx, id, t: 0 })
    }

    pub(crate) async fn step(&mut self) -> anyhow::Result<()> {
        if self.t > 0 {
            self.tx.send(request_of(&self.id, self.t)).await.map_err(|_| anyhow::anyhow!("stream closed"))?;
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

pub(crate) fn percentile(sorted: &[f64], p: f64) -> f64 {
    let i = ((sorted.len() as f64 - 1.0) * p).round() as usize;
    sorted[i.min(sorted.len() - 1)]
}

/// (p50, p99) of one session's round trips, in milliseconds.
pub(crate) async fn latency(client: &mut Client, streaming: bool, n: usize) -> anyhow::Result<(f64, f64)> {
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
            client.step(keyed(request_of(&id, t), 2)).await?;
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
pub(crate) async fn mux_loop(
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
        tx.send(request_of(id, 0)).await.map_err(|_| anyhow::anyhow!("stream closed"))?;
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
            tx.send(request_of(&ids[i], next[i])).await.map_err(|_| anyhow::anyhow!("stream closed"))?;
        }
    }
    Ok(())
}

#[derive(Clone, Copy, PartialEq, Eq)]
pub(crate) enum Mode {
    Unary,
    /// One StepStream per session.
    Stream,
    /// The sessions of each connection multiplexed on one StepStream.
    Mux,
}

impl Mode {
    pub(crate) fn name(self) -> &'static str {
        match self {
            Mode::Unary => "unary",
            Mode::Stream => "stream",
            Mode::Mux => "mux",
        }
    }
}

/// What one throughput measurement gives: steps/s, and the round trips of the steps taken
/// within the measured window (none in mux mode), in milliseconds.
pub(crate) struct Throughput {
    pub(crate) rate: f64,
    pub(crate) round_trips_ms: Vec<f64>,
}

/// Steps/s of `sessions` concurrent closed-loop sessions.
pub(crate) async fn throughput(
    clients: &[Client],
    sessions: usize,
    mode: Mode,
    seconds: f64,
) -> anyhow::Result<Throughput> {
    let done = Arc::new(AtomicU64::new(0));
    let stop = Arc::new(AtomicBool::new(false));
    let measuring = Arc::new(AtomicBool::new(false));
    let mut tasks = Vec::new();
    if mode == Mode::Mux {
        for (c, client) in clients.iter().enumerate() {
            let seeds: Vec<u64> = (0..sessions as u64).filter(|i| *i as usize % clients.len() == c).collect();
            if !seeds.is_empty() {
                let (done, stop) = (done.clone(), stop.clone());
                let client = client.clone();
                tasks.push(tokio::spawn(async move { mux_loop(client, seeds, done, stop).await.map(|()| Vec::new()) }));
            }
        }
    }
    for i in (0..sessions).filter(|_| mode != Mode::Mux) {
        let mut client = clients[i % clients.len()].clone();
        let (done, stop, measuring) = (done.clone(), stop.clone(), measuring.clone());
        let streaming = mode == Mode::Stream;
        tasks.push(tokio::spawn(async move {
            let mut round_trips = Vec::new();
            let mut timed = |start: Instant| {
                done.fetch_add(1, Ordering::Relaxed);
                if measuring.load(Ordering::Relaxed) {
                    round_trips.push(start.elapsed().as_secs_f64() * 1e3);
                }
            };
            if streaming {
                let mut s = Streamer::open(&mut client, i as u64).await?;
                while !stop.load(Ordering::Relaxed) {
                    let start = Instant::now();
                    s.step().await?;
                    timed(start);
                }
            } else {
                let id = new_session(&mut client, i as u64).await?;
                let mut t = 0;
                while !stop.load(Ordering::Relaxed) {
                    let start = Instant::now();
                    client.step(keyed(request_of(&id, t), i as u64)).await?;
                    t += 1;
                    timed(start);
                }
            }
            anyhow::Ok(round_trips)
        }));
    }
    tokio::time::sleep(Duration::from_millis(500)).await;
    measuring.store(true, Ordering::Relaxed);
    let (c0, t0) = (done.load(Ordering::Relaxed), Instant::now());
    tokio::time::sleep(Duration::from_secs_f64(seconds)).await;
    let (c1, elapsed) = (done.load(Ordering::Relaxed), t0.elapsed().as_secs_f64());
    measuring.store(false, Ordering::Relaxed);
    stop.store(true, Ordering::Relaxed);
    let mut round_trips_ms = Vec::new();
    for task in tasks {
        round_trips_ms.extend(task.await??);
    }
    round_trips_ms.sort_by(f64::total_cmp);
    Ok(Throughput { rate: (c1 - c0) as f64 / elapsed, round_trips_ms })
}

/// Steps/s of core::protocol::step on `batch` agents in this process.
pub(crate) fn raw_forward(
    torch: &SdvtModel,
    dense: Option<&DenseModel>,
    batch: usize,
    seconds: f64,
) -> anyhow::Result<f64> {
    let with_helper = dense.map(DenseModel::with_helper);
    // One agent: the dense copy with its helper, as the server steps one session at rest.
    let model: &dyn StepModel = match (dense, &with_helper) {
        (_, Some(helped)) if batch == 1 => helped,
        (Some(dense), _) => dense,
        _ => torch,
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

pub(crate) fn rss_kib(pid: u32) -> anyhow::Result<u64> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status"))?;
    let line = status.lines().find(|l| l.starts_with("VmRSS:")).context("VmRSS")?;
    Ok(line.split_whitespace().nth(1).context("VmRSS value")?.parse()?)
}

/// Open `n` idle sessions (32 tasks creating them over `clients`); their ids.
pub(crate) async fn open_idle_sessions(clients: &[Client], n: usize) -> anyhow::Result<Vec<String>> {
    let per_task = n.div_ceil(32);
    let mut tasks = Vec::new();
    for k in 0..32 {
        let mut client = clients[k % clients.len()].clone();
        let count = per_task.min(n.saturating_sub(k * per_task));
        tasks.push(tokio::spawn(async move {
            let mut ids = Vec::with_capacity(count);
            for i in 0..count {
                ids.push(new_session(&mut client, (k * per_task + i) as u64 + 1_000_000).await?);
            }
            anyhow::Ok(ids)
        }));
    }
    let mut ids = Vec::with_capacity(n);
    for task in tasks {
        ids.extend(task.await??);
    }
    Ok(ids)
}

/// RSS gained by `n` idle sessions, in MB.
pub(crate) async fn idle_memory(clients: &[Client], pid: u32, n: usize) -> anyhow::Result<f64> {
    let before = rss_kib(pid)?;
    open_idle_sessions(clients, n).await?;
    tokio::time::sleep(Duration::from_millis(500)).await;
    let after = rss_kib(pid)?;
    Ok((after as f64 - before as f64) * 1024.0 / 1e6)
}
