//! MAML and PEARL sessions (docs/serving.md, "MAML and PEARL sessions") on a real server: a
//! meta-episode played on the native benchmark through the server, stepping the environment
//! with the served actions, gives exactly the per-rollout returns and successes of the
//! trainer's evaluation of the same checkpoint, task, variant and seed, in stochastic and
//! deterministic mode, and again when the session is snapshotted and restored mid-way. What
//! the baselines lack (a subtask composition) and MAML's rule of equal rollout lengths are
//! refused with clear errors that leave the session usable.
mod common;

use common::{expect_error, Client, Server};
use sdvt_core::checkpoint::CheckpointInfo;
use sdvt_core::maml::{self, MamlPolicy};
use sdvt_core::noise::session_seed;
use sdvt_core::pearl::{self, PearlAgent};
use sdvt_core::{BenchmarkSpec, Config, Dims};
use sdvt_server::proto;
use sdvt_trainer::env::{Benchmark, EnvPool, TaskInstance, TaskSet};
use sdvt_trainer::eval::{EpisodeResult, EvalReport, EvalSetup};
use sdvt_trainer::maml::eval::evaluate_maml;
use sdvt_trainer::native::NativePool;
use sdvt_trainer::pearl::eval::evaluate_pearl;
use std::path::Path;
use tonic::Code;

const SMALL: &[&str] = &[
    "max_episode_steps=10",
    "max_rollouts_per_task=3",
    "maml_hidden_sizes=[16]",
    "pearl_latent_size=3",
    "pearl_encoder_hidden_sizes=[16]",
    "pearl_net_hidden_sizes=[16]",
];
const VARIANTS: u32 = 2;

fn benchmark() -> Benchmark {
    NativePool::default_benchmark(0, 1).expect("native benchmark").benchmark().clone()
}

fn resolve(preset: &str, benchmark: &Benchmark) -> (Config, CheckpointInfo) {
    let spec = BenchmarkSpec { name: "native".into(), num_train_tasks: benchmark.record.train_tasks.len() };
    let sets: Vec<String> = SMALL.iter().map(|s| s.to_string()).collect();
    let (config, source) = Config::resolve(preset, Some("cpu"), &spec, &sets).expect("config");
    let info =
        CheckpointInfo { source, benchmark: benchmark.record.clone(), frames: 0, wall_time_s: 0.0, git_commit: None };
    (config, info)
}

fn make_pool(seed: u64) -> impl Fn(usize) -> anyhow::Result<Box<dyn EnvPool>> {
    move |slots| Ok(Box::new(NativePool::default_benchmark(seed, slots)?) as Box<dyn EnvPool>)
}

fn setup(deterministic: bool, preset: &str) -> EvalSetup<'static> {
    EvalSetup {
        splits: &[TaskSet::Train, TaskSet::Test],
        variants: VARIANTS,
        deterministic,
        seed: 0,
        preset: preset.into(),
        frames: 0,
    }
}

/// Write both checkpoints; returns the trainer's evaluations of each, stochastic and
/// deterministic, keyed by model id.
fn checkpoints(dir: &Path, benchmark: &Benchmark) -> Vec<(&'static str, bool, EvalReport)> {
    // The server's libtorch runs one thread (its default): the same bits need the same
    // reductions here.
    tch::set_num_threads(1);
    let dims = Dims { obs_dim: benchmark.obs_dim, action_dim: benchmark.action_dim };
    let seed = benchmark.record.seed;
    let mut reports = Vec::new();
    let (config, info) = resolve(maml::PRESET, benchmark);
    let policy = MamlPolicy::new(&config, dims, tch::Device::Cpu, 3);
    maml::save_checkpoint(&policy, &info, &dir.join("maml")).expect("maml checkpoint");
    let (config, info) = resolve(pearl::PRESET, benchmark);
    let agent = PearlAgent::new(&config, dims, tch::Device::Cpu, 4);
    pearl::save_checkpoint(&agent, &info, &dir.join("pearl")).expect("pearl checkpoint");
    for deterministic in [false, true] {
        let report = evaluate_maml(&policy, &make_pool(seed), &setup(deterministic, "maml"), &mut |_| {}).unwrap();
        reports.push(("maml", deterministic, report));
        let report = evaluate_pearl(&agent, &make_pool(seed), &setup(deterministic, "pearl"), &mut |_| {}).unwrap();
        reports.push(("pearl", deterministic, report));
    }
    reports
}

/// A session's ids and the next sequence number.
struct Session {
    id: String,
    epoch: u64,
    seq: u64,
}

impl Session {
    async fn step(&mut self, client: &mut Client, mut request: proto::StepRequest) -> proto::StepResponse {
        request.session_id.clone_from(&self.id);
        (request.epoch, request.seq) = (self.epoch, self.seq);
        let response = client.step(request).await.expect("step").into_inner();
        self.seq += 1;
        response
    }

    /// Snapshot the session and restore it under a new epoch.
    async fn snapshot_and_restore(&mut self, client: &mut Client) {
        let request = proto::SnapshotSessionRequest { session_id: self.id.clone() };
        let snapshot = client.snapshot_session(request).await.expect("snapshot").into_inner().snapshot;
        let restored = client.restore_session(proto::RestoreSessionRequest { snapshot }).await.expect("restore");
        let restored = restored.into_inner();
        assert_eq!((restored.session_id.as_str(), restored.next_seq), (self.id.as_str(), self.seq));
        assert!(restored.epoch > self.epoch);
        self.epoch = restored.epoch;
    }
}

/// Play one meta-episode of the checkpoint's H and n_roll through the server (every rollout
/// starts with `set_task` and a reset, as the trainer's evaluation does), snapshotting and
/// restoring the session after step `restore_at` if given.
async fn play(
    client: &mut Client,
    model: &str,
    instance: TaskInstance,
    seed: u64,
    deterministic: bool,
    restore_at: Option<u64>,
) -> EpisodeResult {
    let info = client.get_model(proto::GetModelRequest { model: model.into() }).await.unwrap().into_inner();
    let (horizon, rollouts) = (info.max_episode_steps as usize, info.max_rollouts_per_task as usize);
    let request = proto::CreateSessionRequest { model: model.into(), seed, deterministic };
    let created = client.create_session(request).await.expect("create").into_inner();
    let prior = created.prior.expect("prior");
    assert!(prior.omega_y.is_empty(), "{model} has no subtask composition");
    assert_eq!(prior.mu_z, vec![0.0; info.latent_dim as usize], "{model}: the prior over z is N(0, I)");
    let mut session = Session { id: created.session_id, epoch: created.epoch, seq: 0 };
    let mut pool = NativePool::default_benchmark(info.benchmark_seed, 1).unwrap();
    let (mut obs, mut next_obs) = (vec![0.0; info.obs_dim as usize], vec![0.0; info.obs_dim as usize]);
    let (mut reward, mut success) = ([0.0f32], [false]);
    let mut episode = EpisodeResult {
        variant: instance.variant,
        rollout_returns: Vec::new(),
        rollout_success: Vec::new(),
        final_omega: Vec::new(),
    };
    let mut terminal: Option<(f32, Vec<f32>)> = None;
    for _ in 0..rollouts {
        pool.set_task(0, instance).unwrap();
        pool.reset_all(&mut obs).unwrap();
        let mut request = proto::StepRequest { obs: obs.clone(), episode_start: true, ..Default::default() };
        if let Some((r, s)) = terminal.take() {
            (request.reward, request.terminal_obs) = (Some(r), s);
        }
        let mut response = session.step(client, request).await;
        let (mut ret, mut solved) = (0.0f64, false);
        for t in 0..horizon {
            pool.step(&response.action, &mut next_obs, &mut reward, &mut success).unwrap();
            ret += reward[0] as f64;
            solved |= success[0];
            if t + 1 == horizon {
                terminal = Some((reward[0], next_obs.clone()));
                break;
            }
            if restore_at == Some(session.seq) {
                session.snapshot_and_restore(client).await;
            }
            let request = proto::StepRequest { obs: next_obs.clone(), reward: Some(reward[0]), ..Default::default() };
            response = session.step(client, request).await;
        }
        episode.rollout_returns.push(ret);
        episode.rollout_success.push(solved);
    }
    let (r, s) = terminal.expect("a last transition");
    let request = proto::StepRequest { reward: Some(r), terminal_obs: s, r#final: true, ..Default::default() };
    let last = session.step(client, request).await;
    assert!(last.finished && last.action.is_empty());
    assert_eq!((last.steps, last.rollouts), ((horizon * rollouts) as u64, rollouts as u64));
    let belief = last.belief.expect("final belief");
    assert_eq!(belief.mu_z.len(), info.latent_dim as usize);
    client.close_session(proto::CloseSessionRequest { session_id: session.id }).await.expect("close");
    episode
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn served_maml_and_pearl_meta_episodes_equal_the_trainers_evaluation() {
    let benchmark = benchmark();
    let tmp = tempfile::tempdir().unwrap();
    let reports = checkpoints(tmp.path(), &benchmark);
    let models = ["maml", "pearl"].map(|m| format!("{m}={}", tmp.path().join(m).display()));
    let server = Server::start(&["--model", &models[0], "--model", &models[1]]);
    let mut client = server.client().await;
    let names = benchmark.task_names();
    // One train and one test task, every variant; the stochastic runs also through a snapshot
    // and restore in the second rollout.
    let tasks = [0, benchmark.split_indices(TaskSet::Test).start];
    for (model, deterministic, report) in &reports {
        for &task in &tasks {
            let expected = report.tasks.iter().find(|t| t.task == names[task]).expect("task evaluated");
            for variant in 0..VARIANTS {
                let seed = session_seed(benchmark.record.seed, &names[task], variant, 0);
                let instance = TaskInstance { task, variant };
                let restore_at = (!deterministic).then_some(14);
                let served = play(&mut client, model, instance, seed, *deterministic, restore_at).await;
                let trained = &expected.episodes[variant as usize];
                let what = format!("{model} deterministic={deterministic} task {} variant {variant}", names[task]);
                let bits = |r: &[f64]| r.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                assert_eq!(bits(&served.rollout_returns), bits(&trained.rollout_returns), "{what}: returns");
                assert_eq!(served.rollout_success, trained.rollout_success, "{what}: success");
            }
        }
    }
    // The same seed in both modes gives other actions: the comparison above is not vacuous.
    let returns = |model: &str, deterministic: bool| {
        let (_, _, report) = reports.iter().find(|(m, d, _)| *m == model && *d == deterministic).unwrap();
        report.tasks[0].episodes[0].rollout_returns.clone()
    };
    for model in ["maml", "pearl"] {
        assert_ne!(returns(model, false), returns(model, true), "{model}: stochastic and mean actions differ");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn what_baselines_lack_and_unequal_maml_rollouts_are_refused_clearly() {
    let benchmark = benchmark();
    let tmp = tempfile::tempdir().unwrap();
    let dims = Dims { obs_dim: benchmark.obs_dim, action_dim: benchmark.action_dim };
    let (config, info) = resolve(maml::PRESET, &benchmark);
    maml::save_checkpoint(&MamlPolicy::new(&config, dims, tch::Device::Cpu, 3), &info, &tmp.path().join("maml"))
        .unwrap();
    let server = Server::start(&["--model", &format!("maml={}", tmp.path().join("maml").display())]);
    let mut client = server.client().await;

    let compose = proto::ComputeCompositionRequest {
        model: "maml".into(),
        steps: vec![proto::StepRecord { obs: vec![0.0; dims.obs_dim], episode_start: true, ..Default::default() }],
        seed: 0,
        top: 1,
    };
    let status = expect_error(client.compute_composition(compose).await, Code::FailedPrecondition, Some("model"));
    assert!(status.message().contains("no subtask composition"), "{}", status.message());

    let created = client
        .create_session(proto::CreateSessionRequest { model: "maml".into(), seed: 1, deterministic: false })
        .await
        .unwrap()
        .into_inner();
    let mut session = Session { id: created.session_id, epoch: created.epoch, seq: 0 };
    // Observations and rewards that vary as an environment's do, in rollouts longer than the
    // baseline's 2 S + 4 features: fewer rows would be fitted exactly, leaving advantages of
    // almost no variance, which garage's centring (A - mean) / (var + 1e-8) blows up.
    let noise = |t: u64, i: u64| ((t * 2654435761 + i * 40503) % 1000) as f32 / 1000.0 - 0.5;
    let obs = |t: u64| (0..dims.obs_dim as u64).map(|i| noise(t, i)).collect::<Vec<f32>>();
    let length = 2 * dims.obs_dim as u64 + 10;
    let start = proto::StepRequest { obs: obs(0), episode_start: true, ..Default::default() };
    session.step(&mut client, start).await;
    let ordinary = |t: u64| proto::StepRequest { obs: obs(t), reward: Some(noise(t, 99)), ..Default::default() };
    for _ in 1..length {
        session.step(&mut client, ordinary(session.seq)).await;
    }
    let end = |t: u64| proto::StepRequest {
        obs: obs(t + 7),
        reward: Some(1.0),
        terminal_obs: obs(t),
        episode_start: true,
        ..Default::default()
    };
    let first_end = session.step(&mut client, end(session.seq)).await;
    assert_eq!((first_end.steps, first_end.rollouts), (length, 1));
    // An act-only step acts with the adapted policy and counts towards no rollout
    // (docs/design.md, "Step protocol"): the rule below still counts ordinary steps only.
    let act_only = proto::StepRequest { obs: obs(5), act_only: true, ..Default::default() };
    let acted = session.step(&mut client, act_only).await;
    assert_eq!((acted.steps, acted.rollouts, acted.action.len()), (length, 1, dims.action_dim));
    // The second rollout must have as many transitions: ending it after 2 is refused, and so
    // is one ordinary step too many; the session is left as it was and goes on.
    session.step(&mut client, ordinary(session.seq)).await;
    let mut early = end(session.seq);
    (early.session_id, early.epoch, early.seq) = (session.id.clone(), session.epoch, session.seq);
    let status = expect_error(client.step(early).await, Code::InvalidArgument, Some("episode_start"));
    let expected = format!("first rollout had {length} steps");
    assert!(status.message().contains(&expected), "{}", status.message());
    for _ in 2..length {
        session.step(&mut client, ordinary(session.seq)).await;
    }
    let mut late = ordinary(session.seq);
    (late.session_id, late.epoch, late.seq) = (session.id.clone(), session.epoch, session.seq);
    expect_error(client.step(late).await, Code::InvalidArgument, Some("episode_start"));
    let second_end = session.step(&mut client, end(session.seq)).await;
    assert_eq!((second_end.steps, second_end.rollouts), (2 * length, 2));
    assert_eq!(second_end.action.len(), dims.action_dim);
}
