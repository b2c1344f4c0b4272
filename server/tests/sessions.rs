//! Sessions over gRPC on real servers: the lifecycle with rollout boundaries, counters, expiry,
//! tombstones, the cap, snapshots restored on a second server, sequence numbers and concurrent
//! steps, reloads while sessions are open, StepStream over many sessions, batching, shutdown.
mod common;

use common::*;
use sdvt_core::checkpoint;
use sdvt_core::protocol::{step, AgentState, StepRequest};
use sdvt_server::proto;
use std::time::Duration;
use tonic::Code;

const H: u64 = 4;
const N_ROLL: u64 = 3;

async fn session_info(client: &mut Client, id: &str) -> Result<proto::SessionInfo, tonic::Status> {
    client.get_session(proto::GetSessionRequest { session_id: id.into() }).await.map(|r| r.into_inner())
}

async fn run_steps(client: &mut Client, id: &str, epoch: u64, from: u64, to: u64) -> Vec<proto::StepResponse> {
    let mut out = Vec::new();
    for t in from..to {
        let request = scripted_step(id, epoch, t, H, N_ROLL, DIMS.obs_dim);
        out.push(client.step(request).await.unwrap_or_else(|e| panic!("step {t}: {e:?}")).into_inner());
    }
    out
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn lifecycle_with_rollout_boundaries_counters_and_close() {
    let (_tmp, ckpt) = small_checkpoint();
    let server = Server::start(&["--model", &format!("m={}", ckpt.display())]);
    let mut client = server.client().await;
    let created = create(&mut client, 42, false).await;
    assert_eq!(created.epoch, 1);
    assert_eq!(created.session_id.len(), 32);
    let model = created.model.as_ref().unwrap();
    assert_eq!((model.id.as_str(), model.obs_dim, model.action_dim, model.open_sessions), ("m", 6, 2, 1));
    let id = created.session_id.clone();

    let info = session_info(&mut client, &id).await.unwrap();
    assert_eq!(
        (info.next_seq, info.steps, info.rollouts, info.finished, info.belief.is_none()),
        (0, 0, 0, false, true)
    );

    // First step: nothing encoded, an action from the prior.
    let r = run_steps(&mut client, &id, 1, 0, 1).await.remove(0);
    assert_eq!((r.seq, r.steps, r.rollouts, r.finished, r.action.len()), (0, 0, 0, false, 2));
    assert_belief(r.belief.as_ref().unwrap(), created.prior.as_ref().unwrap(), 1e-6, "prior");
    // Ordinary steps and the first rollout end.
    let rs = run_steps(&mut client, &id, 1, 1, H + 1).await;
    assert_eq!(rs.iter().map(|r| (r.steps, r.rollouts)).collect::<Vec<_>>(), vec![(1, 0), (2, 0), (3, 0), (4, 1)]);
    assert!(rs.iter().all(|r| r.action.iter().all(|a| (-1.0..=1.0).contains(a))), "clipped actions");
    let info = session_info(&mut client, &id).await.unwrap();
    assert_eq!((info.next_seq, info.steps, info.rollouts), (H + 1, H, 1));
    assert!(info.belief.is_some());
    // The rest of the meta-episode, ending with the final step (no action).
    let rs = run_steps(&mut client, &id, 1, H + 1, H * N_ROLL + 1).await;
    let last = rs.last().unwrap();
    assert_eq!((last.steps, last.rollouts, last.finished), (H * N_ROLL, N_ROLL, true));
    assert!(last.action.is_empty() && last.action_raw.is_empty());
    assert!(last.belief.is_some());
    // Nothing after the final step.
    let after = ordinary(&id, 1, H * N_ROLL + 1, obs(6, 0), 0.0);
    expect_error(client.step(after).await, Code::FailedPrecondition, None);

    let closed =
        client.close_session(proto::CloseSessionRequest { session_id: id.clone() }).await.unwrap().into_inner();
    assert_eq!((closed.steps, closed.rollouts), (H * N_ROLL, N_ROLL));
    let models = client.list_models(proto::ListModelsRequest {}).await.unwrap().into_inner();
    assert_eq!(models.models[0].open_sessions, 0);
    expect_error(session_info(&mut client, &id).await, Code::FailedPrecondition, Some("session_id"));
    expect_error(
        client.close_session(proto::CloseSessionRequest { session_id: id.clone() }).await,
        Code::FailedPrecondition,
        Some("session_id"),
    );
    assert!(server.terminate().success(), "a clean exit on SIGTERM");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn idle_sessions_expire_and_tombstones_last_one_ttl() {
    let (_tmp, ckpt) = small_checkpoint();
    let server = Server::start(&["--model", &format!("m={}", ckpt.display()), "--session-ttl-ms", "400"]);
    let mut client = server.client().await;
    let idle = create(&mut client, 1, false).await.session_id;
    let closed = create(&mut client, 2, false).await.session_id;
    let busy = create(&mut client, 3, false).await.session_id;
    client.close_session(proto::CloseSessionRequest { session_id: closed.clone() }).await.unwrap();
    expect_error(session_info(&mut client, &closed).await, Code::FailedPrecondition, Some("session_id"));

    // `busy` steps every 100 ms for 1 s (over two TTLs) and stays alive.
    let started = std::time::Instant::now();
    let mut t = 0;
    while started.elapsed() < Duration::from_millis(1000) {
        client.step(scripted_step(&busy, 1, t, 100, 1, 6)).await.expect("an active session does not expire");
        t += 1;
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    expect_error(session_info(&mut client, &idle).await, Code::NotFound, Some("session_id"));
    expect_error(client.step(first(&idle, 1, obs(6, 0))).await, Code::NotFound, Some("session_id"));
    expect_error(session_info(&mut client, &closed).await, Code::NotFound, Some("session_id"));
    assert!(session_info(&mut client, &busy).await.is_ok());
    let metrics = reqwest::get(server.url("/metrics")).await.unwrap().text().await.unwrap();
    assert_eq!(metric(&metrics, "sdvt_sessions_expired_total"), Some(1.0), "{metrics}");
    assert_eq!(metric(&metrics, "sdvt_active_sessions"), Some(1.0));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_session_cap_is_enforced() {
    let (_tmp, ckpt) = small_checkpoint();
    let server = Server::start(&["--model", &format!("m={}", ckpt.display()), "--max-sessions", "3"]);
    let mut client = server.client().await;
    let mut ids = Vec::new();
    for seed in 0..3 {
        ids.push(create(&mut client, seed, false).await.session_id);
    }
    let request = proto::CreateSessionRequest { model: "m".into(), seed: 9, deterministic: false };
    let status = expect_error(client.create_session(request.clone()).await, Code::ResourceExhausted, None);
    assert!(status.message().contains("maximum of 3 sessions"), "{status:?}");
    let rest = reqwest::Client::new().post(server.url("/v1/sessions")).body("{}").send().await.unwrap();
    assert_eq!(rest.status().as_u16(), 429);
    client.close_session(proto::CloseSessionRequest { session_id: ids.pop().unwrap() }).await.unwrap();
    client.create_session(request).await.expect("room again after a close");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn snapshots_restore_on_a_second_server_and_stale_epochs_are_refused() {
    let (_tmp, ckpt) = small_checkpoint();
    // Servers that share a snapshot key accept each other's snapshots.
    let key = ["--snapshot-key", "a key the test servers share"];
    let args = ["--model".to_string(), format!("m={}", ckpt.display()), key[0].into(), key[1].into()];
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    let (one, two) = (Server::start(&args), Server::start(&args));
    let (mut a, mut b) = (one.client().await, two.client().await);
    let created = create(&mut a, 77, false).await;
    let id = created.session_id.clone();
    run_steps(&mut a, &id, 1, 0, 6).await;
    let snap = a.snapshot_session(proto::SnapshotSessionRequest { session_id: id.clone() }).await.unwrap().into_inner();
    assert_eq!(snap.epoch, 1);
    assert!(snap.snapshot.starts_with(b"SDVTSNAP"));
    // The reference: the rest of the meta-episode on the first server.
    let reference = run_steps(&mut a, &id, 1, 6, H * N_ROLL + 1).await;

    let restored =
        b.restore_session(proto::RestoreSessionRequest { snapshot: snap.snapshot.clone() }).await.unwrap().into_inner();
    assert_eq!((restored.session_id.as_str(), restored.epoch, restored.next_seq), (id.as_str(), 2, 6));
    // A client still on epoch 1 is refused.
    let stale = scripted_step(&id, 1, 6, H, N_ROLL, 6);
    let status = expect_error(b.step(stale).await, Code::FailedPrecondition, Some("epoch"));
    assert!(status.message().contains("stale epoch 1"), "{status:?}");
    let continued = run_steps(&mut b, &id, 2, 6, H * N_ROLL + 1).await;
    for (x, y) in continued.iter().zip(&reference) {
        assert_eq!(x.action_raw, y.action_raw, "restored sessions continue identically");
        assert_eq!(x.belief, y.belief);
        assert_eq!((x.steps, x.rollouts, x.finished), (y.steps, y.rollouts, y.finished));
    }
    let info = session_info(&mut b, &id).await.unwrap();
    assert_eq!((info.epoch, info.next_seq, info.finished), (2, H * N_ROLL + 1, true));

    // Restoring over the open session on the first server bumps its epoch past it.
    let again =
        a.restore_session(proto::RestoreSessionRequest { snapshot: snap.snapshot.clone() }).await.unwrap().into_inner();
    assert_eq!(again.epoch, 2);
    expect_error(a.step(scripted_step(&id, 1, 6, H, N_ROLL, 6)).await, Code::FailedPrecondition, Some("epoch"));
    a.step(scripted_step(&id, 2, 6, H, N_ROLL, 6)).await.expect("the new epoch works");

    // Corrupt bytes, and a snapshot of a checkpoint this server does not have.
    let mut corrupt = snap.snapshot.clone();
    let middle = corrupt.len() / 2;
    corrupt[middle] ^= 0x20;
    expect_error(
        a.restore_session(proto::RestoreSessionRequest { snapshot: corrupt }).await,
        Code::InvalidArgument,
        Some("snapshot"),
    );
    let tmp = tempfile::tempdir().unwrap();
    write_checkpoint(&tmp.path().join("m"), DIMS, 2, SMALL);
    let other = Server::start(&[&["--model", &format!("m={}", tmp.path().join("m").display())][..], &key].concat());
    let mut c = other.client().await;
    expect_error(
        c.restore_session(proto::RestoreSessionRequest { snapshot: snap.snapshot.clone() }).await,
        Code::FailedPrecondition,
        Some("snapshot"),
    );
    let renamed = Server::start(&[&["--model", &format!("n={}", ckpt.display())][..], &key].concat());
    let mut d = renamed.client().await;
    expect_error(
        d.restore_session(proto::RestoreSessionRequest { snapshot: snap.snapshot }).await,
        Code::NotFound,
        Some("snapshot"),
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn overlapping_restores_of_one_session_each_get_their_own_epoch() {
    let (_tmp, ckpt) = small_checkpoint();
    let server = Server::start(&["--model", &format!("m={}", ckpt.display())]);
    let mut client = server.client().await;
    let id = create(&mut client, 5, false).await.session_id;
    let snapshot = client.snapshot_session(proto::SnapshotSessionRequest { session_id: id.clone() }).await.unwrap();
    let snapshot = snapshot.into_inner().snapshot;
    let restores = (0..32).map(|_| {
        let (mut client, snapshot) = (client.clone(), snapshot.clone());
        tokio::spawn(async move { client.restore_session(proto::RestoreSessionRequest { snapshot }).await })
    });
    let mut epochs: Vec<u64> = Vec::new();
    for restore in restores {
        epochs.push(restore.await.unwrap().expect("restored").into_inner().epoch);
    }
    epochs.sort_unstable();
    assert_eq!(epochs, (2..34).collect::<Vec<u64>>(), "32 restores, 32 epochs after the first");
    assert_eq!(session_info(&mut client, &id).await.unwrap().epoch, 33, "the last restore holds the session");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn duplicate_out_of_order_and_concurrent_steps_are_refused() {
    let (_tmp, ckpt) = small_checkpoint();
    // Every batch waits 300 ms, so a second step arrives while the first is in flight. Without
    // the dense copy no step runs at once on the caller's thread.
    let server = Server::start(&[
        "--model",
        &format!("m={}", ckpt.display()),
        "--adaptive-wait",
        "false",
        "--max-wait-us",
        "300000",
        "--dense-max-batch",
        "0",
    ]);
    let mut client = server.client().await;
    let id = create(&mut client, 5, false).await.session_id;
    let r0 = run_steps(&mut client, &id, 1, 0, 1).await.remove(0);

    let status =
        expect_error(client.step(scripted_step(&id, 1, 0, H, N_ROLL, 6)).await, Code::FailedPrecondition, Some("seq"));
    assert!(status.message().contains("duplicate") && status.message().contains("expects seq 1"), "{status:?}");
    let status =
        expect_error(client.step(scripted_step(&id, 1, 3, H, N_ROLL, 6)).await, Code::FailedPrecondition, Some("seq"));
    assert!(status.message().contains("out of order") && status.message().contains("expects seq 1"), "{status:?}");

    let (mut c1, mut c2) = (client.clone(), client.clone());
    let request = scripted_step(&id, 1, 1, H, N_ROLL, 6);
    let (req1, req2) = (request.clone(), request);
    let one = tokio::spawn(async move { c1.step(req1).await });
    tokio::time::sleep(Duration::from_millis(100)).await;
    let two = tokio::spawn(async move { c2.step(req2).await });
    let (one, two) = (one.await.unwrap(), two.await.unwrap());
    let r1 = one.expect("the first step runs");
    let status = expect_error(two, Code::FailedPrecondition, Some("seq"));
    assert!(status.message().contains("in flight"), "{status:?}");
    assert_eq!(r1.into_inner().seq, 1);
    // The refused duplicates changed nothing: the meta-episode goes on at seq 2.
    let r2 = run_steps(&mut client, &id, 1, 2, 3).await.remove(0);
    assert_eq!((r2.seq, r2.steps), (2, 2));
    assert_ne!(r0.action_raw, r2.action_raw);
}

/// The first action of a fresh deterministic agent and the next, computed in-process.
fn expected_actions(dir: &std::path::Path, seed: u64) -> Vec<Vec<f32>> {
    let model = checkpoint::load(dir, tch::Device::Cpu).unwrap().model;
    let mut agent = AgentState::new(&model, seed, true);
    let (o0, o1) = (obs(6, 0), obs(6, 1));
    let requests = [StepRequest::First { obs: &o0 }, StepRequest::Ordinary { obs: &o1, reward: 0.5 }];
    requests.iter().map(|r| step(&model, &mut [&mut agent], &[*r], false).unwrap()[0].action.clone().unwrap()).collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn reload_keeps_old_weights_for_open_sessions() {
    let tmp = tempfile::tempdir().unwrap();
    let (dir, other_dir) = (tmp.path().join("m"), tmp.path().join("other"));
    let sha_a = write_checkpoint(&dir, DIMS, 1, SMALL);
    write_checkpoint(&other_dir, DIMS, 1, SMALL);
    let server = Server::start(&[
        "--model",
        &format!("m={}", dir.display()),
        "--model",
        &format!("other={}", other_dir.display()),
    ]);
    let mut client = server.client().await;
    let expected_a = expected_actions(&dir, 9);
    let new = |model: &str| proto::CreateSessionRequest { model: model.into(), seed: 9, deterministic: true };
    let old = client.create_session(new("m")).await.unwrap().into_inner().session_id;
    let bystander = client.create_session(new("other")).await.unwrap().into_inner().session_id;
    for id in [&old, &bystander] {
        let r = client.step(first(id, 1, obs(6, 0))).await.unwrap().into_inner();
        assert_close(&r.action_raw, &expected_a[0], 1e-5, "first action");
    }

    // Replace the checkpoint directory's contents with another model's, then reload.
    let staged = tmp.path().join("staged");
    let sha_b = write_checkpoint(&staged, DIMS, 2, SMALL);
    assert_ne!(sha_a, sha_b);
    std::fs::remove_dir_all(&dir).unwrap();
    std::fs::rename(&staged, &dir).unwrap();
    let expected_b = expected_actions(&dir, 9);
    assert!(max_abs_diff(&expected_a[0], &expected_b[0]) > 1e-3, "the two models act differently");
    let reloaded = client.reload_model(proto::ReloadModelRequest { model: "m".into() }).await.unwrap().into_inner();
    assert_eq!(reloaded.checkpoint_sha256, sha_b);
    assert_eq!(reloaded.open_sessions, 1);

    let r = client.step(ordinary(&old, 1, 1, obs(6, 1), 0.5)).await.unwrap().into_inner();
    assert_close(&r.action_raw, &expected_a[1], 1e-5, "an open session keeps the old weights");
    assert_eq!(session_info(&mut client, &old).await.unwrap().checkpoint_sha256, sha_a);
    let fresh = client.create_session(new("m")).await.unwrap().into_inner();
    assert_eq!(fresh.model.unwrap().checkpoint_sha256, sha_b);
    let r = client.step(first(&fresh.session_id, 1, obs(6, 0))).await.unwrap().into_inner();
    assert_close(&r.action_raw, &expected_b[0], 1e-5, "a new session gets the new weights");
    let r = client.step(ordinary(&bystander, 1, 1, obs(6, 1), 0.5)).await.unwrap().into_inner();
    assert_close(&r.action_raw, &expected_a[1], 1e-5, "another model's sessions are undisturbed");

    // A snapshot of the old-weights session still restores while that generation is in use.
    let snap = client.snapshot_session(proto::SnapshotSessionRequest { session_id: old.clone() }).await.unwrap();
    let restored = client.restore_session(proto::RestoreSessionRequest { snapshot: snap.into_inner().snapshot }).await;
    assert_eq!(restored.unwrap().into_inner().epoch, 2);

    // A broken checkpoint is refused and the model keeps serving the last good one.
    std::fs::write(dir.join("model.safetensors"), b"garbage").unwrap();
    let status = expect_error(
        client.reload_model(proto::ReloadModelRequest { model: "m".into() }).await,
        Code::FailedPrecondition,
        Some("model"),
    );
    assert!(status.message().contains("model.safetensors"), "{status:?}");
    let info = client.get_model(proto::GetModelRequest { model: "m".into() }).await.unwrap().into_inner();
    assert_eq!(info.checkpoint_sha256, sha_b);
    expect_error(
        client.reload_model(proto::ReloadModelRequest { model: "nope".into() }).await,
        Code::NotFound,
        Some("model"),
    );
}

/// Steps of `sessions` sessions, pipelined on ONE stream without waiting for responses, give
/// the same results as the same sessions stepped one unary call at a time.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn step_stream_over_many_sessions_matches_unary_steps() {
    let (_tmp, ckpt) = small_checkpoint();
    let server = Server::start(&["--model", &format!("m={}", ckpt.display())]);
    let mut client = server.client().await;
    let sessions = 24u64;
    let total = H * N_ROLL + 1;
    let mut unary = Vec::new();
    for seed in 0..sessions {
        let id = create(&mut client, seed, seed % 2 == 0).await.session_id;
        unary.push(run_steps(&mut client, &id, 1, 0, total).await);
    }
    let mut ids = Vec::new();
    for seed in 0..sessions {
        ids.push(create(&mut client, seed, seed % 2 == 0).await.session_id);
    }
    let mut requests = Vec::new();
    for t in 0..total {
        for id in &ids {
            requests.push(scripted_step(id, 1, t, H, N_ROLL, 6));
        }
    }
    let mut stream = client.step_stream(tokio_stream::iter(requests)).await.unwrap().into_inner();
    let mut got: Vec<Vec<proto::StepResponse>> = vec![Vec::new(); sessions as usize];
    while let Some(response) = stream.message().await.unwrap() {
        let i = ids.iter().position(|id| *id == response.session_id).unwrap();
        got[i].push(response);
    }
    for (i, (streamed, reference)) in got.iter().zip(&unary).enumerate() {
        assert_eq!(streamed.len(), total as usize, "session {i}");
        for (t, (s, u)) in streamed.iter().zip(reference).enumerate() {
            assert_eq!(s.seq, t as u64, "responses in request order per session");
            assert_close(&s.action_raw, &u.action_raw, 1e-5, &format!("session {i} step {t}"));
            assert_belief(
                s.belief.as_ref().unwrap(),
                u.belief.as_ref().unwrap(),
                1e-5,
                &format!("session {i} step {t}"),
            );
        }
    }

    // A bad step ends its stream with the error.
    let id = create(&mut client, 99, false).await.session_id;
    let bad = vec![first(&id, 1, obs(6, 0)), ordinary(&id, 1, 1, vec![f32::NAN; 6], 0.0)];
    let mut stream = client.step_stream(tokio_stream::iter(bad)).await.unwrap().into_inner();
    assert_eq!(stream.message().await.unwrap().unwrap().seq, 0);
    expect_error(stream.message().await, Code::InvalidArgument, Some("obs"));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn steps_of_concurrent_sessions_share_batches() {
    let (_tmp, ckpt) = small_checkpoint();
    // A fixed wait far longer than a step gathers the queued steps whatever the machine's load.
    let model = format!("m={}", ckpt.display());
    let server = Server::start(&["--model", &model, "--max-wait-us", "20000", "--adaptive-wait", "false"]);
    let client = server.client().await;
    let mut tasks = Vec::new();
    for seed in 0..32u64 {
        let mut c = client.clone();
        tasks.push(tokio::spawn(async move {
            let id = create(&mut c, seed, false).await.session_id;
            for t in 0..H * N_ROLL + 1 {
                c.step(scripted_step(&id, 1, t, H, N_ROLL, 6)).await.expect("step");
            }
        }));
    }
    for t in tasks {
        t.await.unwrap();
    }
    let text = reqwest::get(server.url("/metrics")).await.unwrap().text().await.unwrap();
    let batches = metric(&text, "sdvt_batch_size_count").unwrap();
    let steps = metric(&text, "sdvt_batch_size_sum").unwrap();
    let singles = metric(&text, "sdvt_batch_size_bucket{le=\"1.0\"}").unwrap();
    assert_eq!(steps, (32 * (H * N_ROLL + 1)) as f64);
    assert_eq!(metric(&text, "sdvt_steps_total"), Some(steps));
    assert!(batches < steps && singles < batches, "batches of more than one step: {batches} batches, {steps} steps");
    assert!(steps / batches > 2.0, "mean batch size {}", steps / batches);
}
