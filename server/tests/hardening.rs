//! Inputs an outside client may send to break a session or the server (docs/serving.md,
//! "Numeric ranges" and "Error messages"): values beyond the documented ranges, a result that
//! is not finite, client strings of any length echoed in errors, and an empty token.
mod common;

use common::*;
use sdvt_server::proto;
use serde_json::{json, Value};
use tonic::Code;

fn serve(extra: &[&str]) -> (tempfile::TempDir, Server) {
    let (tmp, ckpt) = small_checkpoint();
    let model = format!("m={}", ckpt.display());
    let mut args = vec!["--model", model.as_str()];
    args.extend(extra);
    let server = Server::start(&args);
    (tmp, server)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn values_beyond_the_ranges_are_refused_naming_field_and_index() {
    let (_tmp, server) = serve(&["--max-abs-reward", "100"]);
    let mut c = server.client().await;
    let id = create(&mut c, 1, false).await.session_id;
    let mut huge = obs(6, 0);
    huge[4] = 1e38;
    expect_error(c.step(first(&id, 1, huge.clone())).await, Code::InvalidArgument, Some("obs[4]"));
    c.step(first(&id, 1, obs(6, 0))).await.expect("the session is usable after the refusal");
    let status =
        expect_error(c.step(ordinary(&id, 1, 1, obs(6, 1), 3.4e38)).await, Code::InvalidArgument, Some("reward"));
    assert!(status.message().contains("--max-abs-reward"), "{status:?}");
    // The configured bound, not the default: 101 is refused, 100 taken.
    expect_error(c.step(ordinary(&id, 1, 1, obs(6, 1), -101.0)).await, Code::InvalidArgument, Some("reward"));
    let ok = c.step(ordinary(&id, 1, 1, obs(6, 1), 100.0)).await.unwrap().into_inner();
    assert!(ok.action.iter().all(|a| a.is_finite()));
    expect_error(
        c.step(rollout_end(&id, 1, 2, obs(6, 2), 0.0, huge.clone())).await,
        Code::InvalidArgument,
        Some("terminal_obs[4]"),
    );

    // A recorded trajectory: the record and the value are named.
    let good = proto::StepRecord { obs: obs(6, 0), episode_start: true, action: vec![0.0; 2], ..Default::default() };
    let far = proto::StepRecord { obs: huge.clone(), reward: Some(0.0), action: vec![0.0; 2], ..Default::default() };
    let request = proto::ComputeCompositionRequest { model: "m".into(), steps: vec![good, far], seed: 0, top: 0 };
    expect_error(c.compute_composition(request).await, Code::InvalidArgument, Some("steps[1].obs[4]"));

    // REST says the same in its JSON error body.
    let http = reqwest::Client::new();
    let created: Value =
        http.post(server.url("/v1/sessions")).json(&json!({"seed": 2})).send().await.unwrap().json().await.unwrap();
    let steps = format!("/v1/sessions/{}/steps", created["session_id"].as_str().unwrap());
    let r = http
        .post(server.url(&steps))
        .json(&json!({"epoch": 1, "seq": 0, "obs": huge, "episode_start": true}))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 400);
    let body: Value = r.json().await.unwrap();
    assert_eq!(body["error"]["field"], "obs[4]", "{body}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_result_that_is_not_finite_leaves_the_session_as_it_was() {
    // Bounds as wide as f32 allows, so that the networks overflow.
    let (_tmp, server) = serve(&["--max-abs-obs", "3e38", "--max-abs-reward", "3e38"]);
    let mut c = server.client().await;
    let (id, twin) = (create(&mut c, 7, false).await.session_id, create(&mut c, 7, false).await.session_id);
    for session in [&id, &twin] {
        c.step(first(session, 1, obs(6, 0))).await.unwrap();
    }
    let status = expect_error(c.step(ordinary(&id, 1, 1, vec![3e38; 6], 0.0)).await, Code::Internal, None);
    assert!(status.message().contains("not finite") && status.message().contains("seq 1"), "{status:?}");
    expect_error(c.step(ordinary(&id, 1, 1, obs(6, 1), 3e38)).await, Code::Internal, None);
    // The refused steps changed nothing: the session goes on exactly as its twin.
    for t in 1..5u64 {
        let a = c.step(ordinary(&id, 1, t, obs(6, t as usize), 0.5)).await.unwrap().into_inner();
        let b = c.step(ordinary(&twin, 1, t, obs(6, t as usize), 0.5)).await.unwrap().into_inner();
        assert_eq!((a.action_raw, a.belief, a.steps), (b.action_raw, b.belief, b.steps), "step {t}");
    }
    let snapshot = c
        .snapshot_session(proto::SnapshotSessionRequest { session_id: id.clone() })
        .await
        .unwrap()
        .into_inner()
        .snapshot;
    c.restore_session(proto::RestoreSessionRequest { snapshot }).await.expect("its snapshot restores");
    let metrics = reqwest::get(server.url("/metrics")).await.unwrap().text().await.unwrap();
    assert_eq!(metric(&metrics, "sdvt_steps_non_finite_total"), Some(2.0), "{metrics}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_forward_pass_that_fails_fails_its_steps_only() {
    const POISON: f32 = 12345.0;
    // At rest on the caller's thread with the dense copy, then on the inference thread with
    // libtorch (no dense copy): both paths contain the failure.
    for path in [
        &["--test-fail-forward-on-obs", "12345"][..],
        &["--test-fail-forward-on-obs", "12345", "--dense-max-batch", "0"],
    ] {
        let (_tmp, server) = serve(path);
        let mut c = server.client().await;
        let (id, twin, other) = (
            create(&mut c, 7, false).await.session_id,
            create(&mut c, 7, false).await.session_id,
            create(&mut c, 8, false).await.session_id,
        );
        for session in [&id, &twin, &other] {
            c.step(first(session, 1, obs(6, 0))).await.unwrap();
        }
        let mut poisoned = obs(6, 1);
        poisoned[0] = POISON;
        let status = expect_error(c.step(ordinary(&id, 1, 1, poisoned, 0.5)).await, Code::Internal, None);
        assert!(status.message().contains("keeps its previous state"), "{path:?}: {status:?}");
        // The failed session goes on exactly as its twin; the other session and new ones work.
        for t in 1..4u64 {
            let a = c.step(ordinary(&id, 1, t, obs(6, t as usize), 0.5)).await.unwrap().into_inner();
            let b = c.step(ordinary(&twin, 1, t, obs(6, t as usize), 0.5)).await.unwrap().into_inner();
            assert_eq!((a.action_raw, a.belief, a.steps), (b.action_raw, b.belief, b.steps), "{path:?} step {t}");
            c.step(ordinary(&other, 1, t, obs(6, t as usize), 0.5)).await.unwrap();
        }
        let fresh = create(&mut c, 9, false).await.session_id;
        c.step(first(&fresh, 1, obs(6, 0))).await.expect("the server still steps new sessions");
        c.close_session(proto::CloseSessionRequest { session_id: id.clone() }).await.expect("closes cleanly");
        let metrics = reqwest::get(server.url("/metrics")).await.unwrap().text().await.unwrap();
        assert_eq!(metric(&metrics, "sdvt_forward_failures_total"), Some(1.0), "{path:?}");
        let log = server.stderr();
        assert!(log.contains("injected failure") && log.contains("a forward pass failed"), "{log}");
        assert!(log.lines().all(|line| line.starts_with('{')), "every log line is JSON: {log}");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn errors_quote_client_strings_briefly() {
    let (_tmp, server) = serve(&[]);
    let mut c = server.client().await;
    let long = "q".repeat(100_000);
    // A name of 100 KB: refused as a name, not as an oversized status.
    let request = proto::CreateSessionRequest { model: long.clone(), seed: 0, deterministic: false };
    let status = expect_error(c.create_session(request).await, Code::InvalidArgument, Some("model"));
    assert!(status.message().len() < 300 && status.message().contains("(100000 bytes)"), "{status:?}");
    let status = expect_error(c.step(ordinary(&long, 1, 1, obs(6, 1), 0.0)).await, Code::NotFound, Some("session_id"));
    assert!(status.message().len() < 300, "{}", status.message().len());
    let status = expect_error(
        c.get_model(proto::GetModelRequest { model: "no/such model".into() }).await,
        Code::InvalidArgument,
        Some("model"),
    );
    assert!(status.message().contains("no/such model"), "{status:?}");
    // URLs are shorter (clients refuse 64 KB), but still far beyond what a message quotes.
    let r = reqwest::get(server.url(&format!("/v1/sessions/{}", &long[..2000]))).await.unwrap();
    assert_eq!(r.status().as_u16(), 404);
    let body: Value = r.json().await.unwrap();
    assert!(body["error"]["message"].as_str().unwrap().len() < 300, "{body}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn snapshots_restore_only_where_the_key_is_shared() {
    let (tmp, ckpt) = small_checkpoint();
    let model = format!("m={}", ckpt.display());
    let keyed = |key: &str| Server::start(&["--model", &model, "--snapshot-key", key]);
    let (one, same, other) =
        (keyed("sixteen or more bytes"), keyed("sixteen or more bytes"), keyed("another key, 16+ bytes"));
    let unkeyed = Server::start(&["--model", &model]);
    let logged = |s: &Server| s.stderr().contains("restore only on this process");
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(10);
    while !logged(&unkeyed) && std::time::Instant::now() < deadline {
        tokio::time::sleep(std::time::Duration::from_millis(20)).await;
    }
    assert!(logged(&unkeyed), "{}", unkeyed.stderr());
    assert!(!logged(&one), "a configured key is not announced as drawn");
    let mut a = one.client().await;
    let id = create(&mut a, 5, false).await.session_id;
    a.step(first(&id, 1, obs(6, 0))).await.unwrap();
    let snapshot = a
        .snapshot_session(proto::SnapshotSessionRequest { session_id: id.clone() })
        .await
        .unwrap()
        .into_inner()
        .snapshot;
    let restore = |server: &Server, snapshot: Vec<u8>| {
        let grpc = server.grpc;
        async move {
            let channel =
                tonic::transport::Channel::from_shared(format!("http://{grpc}")).unwrap().connect().await.unwrap();
            let mut c = proto::policy_service_client::PolicyServiceClient::new(channel);
            c.restore_session(proto::RestoreSessionRequest { snapshot }).await
        }
    };
    restore(&same, snapshot.clone()).await.expect("the same key restores");
    for server in [&other, &unkeyed] {
        let status = expect_error(restore(server, snapshot.clone()).await, Code::InvalidArgument, Some("snapshot"));
        assert!(status.message().contains("--snapshot-key"), "{status:?}");
    }
    // A snapshot edited to another session id and re-hashed (anyone can compute a sha256)
    // does not restore: the trailer is a keyed MAC.
    let text = String::from_utf8_lossy(&snapshot).replace(&id, &"0".repeat(32)).into_bytes();
    let mut forged = text[..text.len() - 32].to_vec();
    let digest = <sha2::Sha256 as sha2::Digest>::digest(&forged);
    forged.extend_from_slice(&digest);
    expect_error(restore(&same, forged).await, Code::InvalidArgument, Some("snapshot"));
    let err = std::process::Command::new(env!("CARGO_BIN_EXE_sdvt-server"))
        .args(["--model", &model, "--snapshot-key", "short"])
        .output()
        .unwrap();
    assert!(String::from_utf8_lossy(&err.stderr).contains("at least 16 bytes"));
    drop(tmp);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_wrong_method_is_a_json_405_with_a_true_allow_header() {
    let (_tmp, server) = serve(&[]);
    let http = reqwest::Client::new();
    for (method, path, allow) in [
        ("PUT", "/v1/sessions", "POST"),
        ("DELETE", "/v1/compositions", "POST"),
        ("POST", "/v1/models", "GET,HEAD"),
        ("PATCH", "/v1/sessions/0123/steps", "POST"),
        // The model path takes GET only; its `:reload` action takes POST only.
        ("POST", "/v1/models/m", "GET,HEAD"),
        ("GET", "/v1/models/m:reload", "POST"),
        // Methods neither route takes: the same, not the router's union of both.
        ("OPTIONS", "/v1/models/m", "GET,HEAD"),
        ("DELETE", "/v1/models/m:reload", "POST"),
    ] {
        let method = reqwest::Method::from_bytes(method.as_bytes()).unwrap();
        let r = http.request(method.clone(), server.url(path)).send().await.unwrap();
        assert_eq!(r.status().as_u16(), 405, "{method} {path}");
        assert_eq!(r.headers().get("allow").unwrap(), allow, "{method} {path}");
        let body: Value = r.json().await.unwrap_or_else(|e| panic!("{method} {path}: not JSON: {e}"));
        assert_eq!(body["error"]["code"], "UNIMPLEMENTED", "{body}");
        assert!(body["error"]["message"].as_str().unwrap().contains(method.as_str()), "{body}");
    }
    // The methods an Allow header names do work.
    let r = http.get(server.url("/v1/models/m")).send().await.unwrap();
    assert_eq!(r.status().as_u16(), 200);
    let r = http.post(server.url("/v1/models/m:reload")).send().await.unwrap();
    assert_eq!(r.status().as_u16(), 200);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn integer_fields_take_integral_numbers_written_with_a_fraction() {
    // JSON Schema (and so openapi.yaml's `type: integer`) counts 7.0 as an integer.
    let (_tmp, server) = serve(&[]);
    let http = reqwest::Client::new();
    let post = |path: &str, body: Value| http.post(server.url(path)).json(&body).send();
    let created: Value = post("/v1/sessions", json!({"seed": 7.0})).await.unwrap().json().await.unwrap();
    let twin: Value = post("/v1/sessions", json!({"seed": 7})).await.unwrap().json().await.unwrap();
    assert_eq!(created["prior"], twin["prior"], "seed 7.0 is seed 7");
    for (seed, what) in [(json!(7.5), "a fraction"), (json!(-1), "negative"), (json!(1e20), "beyond u64")] {
        let r = post("/v1/sessions", json!({"seed": seed})).await.unwrap();
        assert_eq!(r.status().as_u16(), 400, "{what}");
        let body: Value = r.json().await.unwrap();
        assert_eq!(body["error"]["field"], "seed", "{what}: {body}");
    }
    let steps = format!("/v1/sessions/{}/steps", created["session_id"].as_str().unwrap());
    let first = json!({"epoch": 1.0, "seq": 0.0, "obs": obs(6, 0), "episode_start": true});
    assert_eq!(post(&steps, first).await.unwrap().status().as_u16(), 200);
}

/// A trajectory of `n` records (a first step, then ordinary ones).
fn trajectory(n: usize) -> Vec<proto::StepRecord> {
    (0..n)
        .map(|t| proto::StepRecord {
            obs: obs(6, t),
            reward: (t > 0).then_some(0.1),
            episode_start: t == 0,
            action: vec![0.1, -0.1],
            ..Default::default()
        })
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn compositions_whose_client_has_gone_are_not_computed() {
    let (_tmp, server) = serve(&["--max-trajectory-steps", "20000"]);
    let mut c = server.client().await;
    let compose = |steps| proto::ComputeCompositionRequest { model: "m".into(), steps, seed: 0, top: 0 };
    expect_error(c.compute_composition(compose(trajectory(20_001))).await, Code::InvalidArgument, Some("steps"));
    // Six long requests abandoned at once, then a short one. Each has a quarter of the time one
    // takes here and now (on the dense copy, from about 0.1 s on an idle 2-core machine to
    // about 1 s on a loaded one), so that it is past its deadline on any machine.
    let started = std::time::Instant::now();
    c.compute_composition(compose(trajectory(20_000))).await.unwrap();
    let deadline = started.elapsed() / 4;
    let mut abandoned = Vec::new();
    for _ in 0..6 {
        let mut client = c.clone();
        let mut request = tonic::Request::new(compose(trajectory(20_000)));
        request.set_timeout(deadline);
        abandoned.push(tokio::spawn(async move { client.compute_composition(request).await }));
    }
    for task in abandoned {
        let status = task.await.unwrap().expect_err("past its deadline");
        assert!(matches!(status.code(), Code::DeadlineExceeded | Code::Cancelled), "{status:?}");
    }
    let short = c.compute_composition(compose(trajectory(2))).await.unwrap().into_inner();
    assert_eq!(short.beliefs.len(), 2);
    // Those that reached the replay thread before their deadline were skipped or stopped there
    // (the others were dropped before they were queued): the short one, queued behind them, was
    // answered once the thread had passed them all.
    let metrics = reqwest::get(server.url("/metrics")).await.unwrap().text().await.unwrap();
    let cancelled = metric(&metrics, "sdvt_compositions_cancelled_total").unwrap();
    assert!((1.0..=6.0).contains(&cancelled), "{metrics}");
}

#[test]
fn an_empty_token_is_refused_at_start() {
    let (_tmp, ckpt) = small_checkpoint();
    for env in [vec![], vec![("SDVT_TOKEN", "")]] {
        let mut command = std::process::Command::new(env!("CARGO_BIN_EXE_sdvt-server"));
        command.args(["--model", &format!("m={}", ckpt.display()), "--grpc-addr", "127.0.0.1:0"]);
        command.args(["--http-addr", "127.0.0.1:0"]);
        if env.is_empty() {
            command.args(["--token", ""]);
        }
        let out = command.envs(env).output().unwrap();
        assert!(!out.status.success());
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(stderr.contains("is empty"), "{stderr}");
    }
}
