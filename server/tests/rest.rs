//! The REST API with a real HTTP/1.1 client: every endpoint, request ids, and agreement with
//! gRPC (the same session seed gives the same actions on both transports).
mod common;

use base64::Engine as _;
use common::*;
use serde_json::{json, Value};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_rest_endpoint_works_over_http1() {
    let (_tmp, ckpt) = small_checkpoint();
    let server = Server::start(&["--model", &format!("m={}", ckpt.display())]);
    let http = reqwest::Client::builder().http1_only().build().unwrap();
    let get = |path: &str| http.get(server.url(path)).send();
    let post = |path: &str, body: Value| http.post(server.url(path)).json(&body).send();

    let health = get("/healthz").await.unwrap();
    assert_eq!(health.version(), reqwest::Version::HTTP_11);
    assert!(health.headers().contains_key("x-request-id"));
    assert_eq!(health.json::<Value>().await.unwrap(), json!({"status": "ok"}));
    let ready: Value = get("/readyz").await.unwrap().json().await.unwrap();
    assert_eq!((ready["status"].as_str(), ready["models"].as_u64()), (Some("ready"), Some(1)));
    let echoed = http.get(server.url("/healthz")).header("x-request-id", "abc-123").send().await.unwrap();
    assert_eq!(echoed.headers()["x-request-id"], "abc-123");
    // An id that is not 1 to 128 visible ASCII characters is replaced by the server's own.
    let long = "a".repeat(129);
    let replaced = http.get(server.url("/healthz")).header("x-request-id", &long).send().await.unwrap();
    let id = replaced.headers()["x-request-id"].to_str().unwrap();
    assert!(id != long && !id.is_empty(), "{id}");

    let models: Value = get("/v1/models").await.unwrap().json().await.unwrap();
    let model = &models["models"][0];
    assert_eq!(
        (model["id"].as_str(), model["obs_dim"].as_u64(), model["action_dim"].as_u64()),
        (Some("m"), Some(6), Some(2))
    );
    assert_eq!(model["manifest"]["dims"]["obs_dim"], 6);
    let sha = model["checkpoint_sha256"].as_str().unwrap().to_owned();
    let one: Value = get("/v1/models/m").await.unwrap().json().await.unwrap();
    assert_eq!(one["checkpoint_sha256"], sha);
    let reloaded: Value = http.post(server.url("/v1/models/m:reload")).send().await.unwrap().json().await.unwrap();
    assert_eq!(reloaded["checkpoint_sha256"], sha, "the same checkpoint reloaded");

    // A session over REST, and the same seed over gRPC, act identically.
    let created: Value = post("/v1/sessions", json!({"model": "m", "seed": 21, "deterministic": false}))
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    let id = created["session_id"].as_str().unwrap().to_owned();
    assert_eq!(created["epoch"], 1);
    assert_eq!(created["prior"]["omega_y"].as_array().unwrap().len(), 5);
    let mut grpc = server.client().await;
    let twin = create(&mut grpc, 21, false).await.session_id;
    let steps_path = format!("/v1/sessions/{id}/steps");
    let (h, n) = (3u64, 2u64);
    let mut rest_actions = Vec::new();
    for t in 0..=4 {
        let r = scripted_step(&id, 1, t, h, n, 6);
        let mut body = json!({"epoch": 1, "seq": t});
        if !r.obs.is_empty() {
            body["obs"] = json!(r.obs);
        }
        if let Some(reward) = r.reward {
            body["reward"] = json!(reward);
        }
        if !r.terminal_obs.is_empty() {
            body["terminal_obs"] = json!(r.terminal_obs);
        }
        body["episode_start"] = json!(r.episode_start);
        let response = post(&steps_path, body).await.unwrap();
        assert_eq!(response.status().as_u16(), 200);
        let v: Value = response.json().await.unwrap();
        assert_eq!(v["seq"], t);
        let twin_step = grpc.step(scripted_step(&twin, 1, t, h, n, 6)).await.unwrap().into_inner();
        let raw: Vec<f32> = serde_json::from_value(v["action_raw"].clone()).unwrap();
        assert_close(&raw, &twin_step.action_raw, 1e-6, &format!("REST vs gRPC step {t}"));
        rest_actions.push(raw);
    }
    let info: Value = get(&format!("/v1/sessions/{id}")).await.unwrap().json().await.unwrap();
    assert_eq!(
        (info["next_seq"].as_u64(), info["steps"].as_u64(), info["rollouts"].as_u64()),
        (Some(5), Some(4), Some(1))
    );
    assert!(info["idle_seconds"].as_f64().unwrap() >= 0.0);

    // Snapshot and restore over REST (base64), then continue with the new epoch.
    let snap: Value = post(&format!("/v1/sessions/{id}/snapshot"), json!({})).await.unwrap().json().await.unwrap();
    let bytes = base64::engine::general_purpose::STANDARD.decode(snap["snapshot"].as_str().unwrap()).unwrap();
    assert!(bytes.starts_with(b"SDVTSNAP"));
    let restored: Value =
        post("/v1/sessions:restore", json!({"snapshot": snap["snapshot"]})).await.unwrap().json().await.unwrap();
    assert_eq!(
        (restored["session_id"].as_str(), restored["epoch"].as_u64(), restored["next_seq"].as_u64()),
        (Some(id.as_str()), Some(2), Some(5))
    );
    let last =
        post(&steps_path, json!({"epoch": 2, "seq": 5, "reward": 0.5, "terminal_obs": obs(6, 99), "final": true}))
            .await
            .unwrap();
    let last: Value = last.json().await.unwrap();
    assert_eq!((last["finished"].as_bool(), last["action"].as_array().map(Vec::len)), (Some(true), Some(0)));
    let closed: Value =
        http.delete(server.url(&format!("/v1/sessions/{id}"))).send().await.unwrap().json().await.unwrap();
    assert_eq!(closed, json!({"steps": 5, "rollouts": 2}));

    // Compositions of the recorded trajectory.
    let mut trajectory = Vec::new();
    for (t, action) in rest_actions.iter().enumerate() {
        let r = scripted_step("", 1, t as u64, h, n, 6);
        let mut record = json!({"action": action, "episode_start": r.episode_start});
        if !r.obs.is_empty() {
            record["obs"] = json!(r.obs);
        }
        if let Some(reward) = r.reward {
            record["reward"] = json!(reward);
        }
        if !r.terminal_obs.is_empty() {
            record["terminal_obs"] = json!(r.terminal_obs);
        }
        trajectory.push(record);
    }
    let composition: Value = post("/v1/compositions", json!({"trajectory": trajectory, "seed": 21, "top": 2}))
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(composition["beliefs"].as_array().unwrap().len(), 5);
    assert_eq!(composition["composition"].as_array().unwrap().len(), 5);
    assert_eq!(composition["top_subtasks"].as_array().unwrap().len(), 2);
    let sum: f64 = composition["composition"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).sum();
    assert!((sum - 1.0).abs() < 1e-4, "omega is a distribution: {sum}");

    let metrics = get("/metrics").await.unwrap();
    assert!(metrics.headers()["content-type"].to_str().unwrap().starts_with("application/openmetrics-text"));
    let text = metrics.text().await.unwrap();
    for name in [
        "sdvt_active_sessions",
        "sdvt_steps_total",
        "sdvt_batch_size_count",
        "sdvt_queue_wait_seconds_count",
        "sdvt_step_latency_seconds_count",
    ] {
        assert!(metric(&text, name).is_some(), "{name} in {text}");
    }
    assert_eq!(metric(&text, "sdvt_steps_total"), Some(11.0));
}
