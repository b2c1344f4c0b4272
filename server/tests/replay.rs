//! Replay equivalence: a meta-episode recorded by the trainer's own rollout loop (native
//! benchmark, one slot) replayed step by step through a real server gives the same actions and
//! beliefs, in stochastic and deterministic mode; the posted trajectory's composition gives the
//! same beliefs too; the prior returned by CreateSession is the first step's belief.
mod common;

use common::{assert_belief, assert_close, Server};
use sdvt_core::checkpoint;
use sdvt_core::noise::session_seed;
use sdvt_core::protocol::{AgentState, Belief, StepOutcome};
use sdvt_core::{BenchmarkSpec, Config, Dims, SdvtModel};
use sdvt_server::proto;
use sdvt_server::replies::BeliefReply;
use sdvt_trainer::env::{EnvPool, TaskInstance};
use sdvt_trainer::native::NativePool;
use sdvt_trainer::rollout::MetaEpisodes;

/// The gRPC message of a belief, as the server sends it.
fn belief(b: &Belief) -> proto::Belief {
    BeliefReply::from(b).into()
}

/// One recorded step: what the client would send, and what the trainer's agent answered.
struct Recorded {
    request: proto::StepRequest,
    outcome: StepOutcome,
}

const HORIZON: usize = 12;
const ROLLOUTS: usize = 3;

/// Record one meta-episode of the trainer's rollout loop with the checkpoint's model: each
/// step as the client would send it, with what the trainer's agent answered.
fn record(model: &SdvtModel, pool: &mut NativePool, seed: u64, deterministic: bool) -> Vec<Recorded> {
    let obs_dim = pool.benchmark().obs_dim;
    let mut agents = vec![AgentState::new(model, seed, deterministic)];
    let mut episodes = MetaEpisodes::start(model, pool, &mut agents, HORIZON, ROLLOUTS, false).expect("first step");
    let first = proto::StepRequest {
        obs: episodes.acted_states()[..obs_dim].to_vec(),
        episode_start: true,
        ..Default::default()
    };
    let mut steps = vec![Recorded { request: first, outcome: episodes.outcomes()[0].clone() }];
    while !episodes.done() {
        let tr = episodes.env_step().expect("environment step");
        episodes.encode(&tr.env_rewards).expect("protocol step");
        let (next, reward) = (tr.next_states[..obs_dim].to_vec(), Some(tr.env_rewards[0]));
        let request = if tr.last {
            proto::StepRequest { reward, terminal_obs: next, r#final: true, ..Default::default() }
        } else if tr.rollout_end {
            proto::StepRequest {
                obs: episodes.acted_states()[..obs_dim].to_vec(),
                reward,
                terminal_obs: next,
                episode_start: true,
                ..Default::default()
            }
        } else {
            proto::StepRequest { obs: next, reward, ..Default::default() }
        };
        steps.push(Recorded { request, outcome: episodes.outcomes()[0].clone() });
    }
    drop(episodes);
    assert!(agents[0].finished);
    steps
}

fn check_outcome(response: &proto::StepResponse, expected: &StepOutcome, what: &str) {
    let expected_belief = belief(&expected.belief);
    assert_belief(response.belief.as_ref().expect("belief"), &expected_belief, 1e-5, what);
    match (&expected.action, &expected.action_clipped) {
        (Some(raw), Some(clipped)) => {
            assert_close(&response.action_raw, raw, 1e-5, &format!("{what} raw action"));
            assert_close(&response.action, clipped, 1e-5, &format!("{what} action"));
        }
        _ => {
            assert!(response.action.is_empty() && response.action_raw.is_empty(), "{what}: no action");
            assert!(response.finished, "{what}: the final step finishes the session");
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn trainer_meta_episodes_replay_identically_through_the_server() {
    let mut pool = NativePool::default_benchmark(11, 1).expect("native benchmark");
    let benchmark = pool.benchmark().clone();
    let dims = Dims { obs_dim: benchmark.obs_dim, action_dim: benchmark.action_dim };
    let spec = BenchmarkSpec { name: "native".into(), num_train_tasks: benchmark.record.train_tasks.len() };
    let (config, source) = Config::resolve("sdvt-lw", Some("cpu"), &spec, &[]).expect("config");
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("native");
    let info = checkpoint::CheckpointInfo {
        source,
        benchmark: benchmark.record.clone(),
        frames: 0,
        wall_time_s: 0.0,
        git_commit: None,
    };
    checkpoint::save(&SdvtModel::new(&config, dims, tch::Device::Cpu, 5), &info, &dir).expect("saved");
    let model = checkpoint::load(&dir, tch::Device::Cpu).expect("loaded").model;

    let server = Server::start(&["--model", &format!("native={}", dir.display())]);
    let mut client = server.client().await;
    let task_names = benchmark.task_names();

    for (variant, deterministic) in [(3u32, false), (7, true)] {
        let task = 2;
        pool.set_task(0, TaskInstance { task, variant }).unwrap();
        let seed = session_seed(benchmark.record.seed, &task_names[task], variant, 0);
        let recorded = record(&model, &mut pool, seed, deterministic);
        assert_eq!(recorded.len(), HORIZON * ROLLOUTS + 1);

        let created = client
            .create_session(proto::CreateSessionRequest { model: "native".into(), seed, deterministic })
            .await
            .unwrap()
            .into_inner();
        let prior = created.prior.as_ref().expect("prior");
        assert_belief(prior, &belief(&recorded[0].outcome.belief), 1e-6, "prior = first step's belief");

        let mut trajectory = Vec::new();
        for (seq, step) in recorded.iter().enumerate() {
            let mut request = step.request.clone();
            request.session_id = created.session_id.clone();
            request.epoch = created.epoch;
            request.seq = seq as u64;
            let response = client.step(request.clone()).await.unwrap().into_inner();
            let what = format!("deterministic={deterministic} step {seq}");
            check_outcome(&response, &step.outcome, &what);
            trajectory.push(proto::StepRecord {
                obs: request.obs,
                reward: request.reward,
                terminal_obs: request.terminal_obs,
                episode_start: request.episode_start,
                r#final: request.r#final,
                action: response.action_raw,
                ..Default::default()
            });
        }
        let info = client
            .get_session(proto::GetSessionRequest { session_id: created.session_id.clone() })
            .await
            .unwrap()
            .into_inner();
        assert_eq!((info.steps, info.rollouts, info.finished), ((HORIZON * ROLLOUTS) as u64, ROLLOUTS as u64, true));

        // The recorded trajectory's beliefs, recomputed by the server (core::protocol::replay).
        let composition = client
            .compute_composition(proto::ComputeCompositionRequest {
                model: "native".into(),
                steps: trajectory,
                seed,
                top: 2,
            })
            .await
            .unwrap()
            .into_inner();
        assert_eq!(composition.beliefs.len(), recorded.len());
        for (i, (b, step)) in composition.beliefs.iter().zip(&recorded).enumerate() {
            assert_belief(b, &belief(&step.outcome.belief), 1e-5, &format!("composition step {i}"));
        }
        let last = &recorded.last().unwrap().outcome.belief.omega;
        assert_close(&composition.composition, last, 1e-5, "final composition");
        assert_eq!(composition.top_subtasks.len(), 2);
        assert!(composition.top_subtasks[0].weight >= composition.top_subtasks[1].weight);
        let heaviest = last.iter().cloned().fold(f32::MIN, f32::max);
        assert!((composition.top_subtasks[0].weight - heaviest).abs() < 1e-5);
    }
}
