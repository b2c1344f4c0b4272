//! Every error code of the API on both transports, with the offending field named: bad
//! shapes, NaN and infinity, empty and missing fields, oversized messages (RESOURCE_EXHAUSTED
//! and 413), unknown sessions and models, closed sessions, sequence numbers, unknown JSON
//! fields, and the bearer token.
mod common;

use common::*;
use sdvt_server::proto;
use serde_json::{json, Value};
use tonic::Code;

const LIMIT: usize = 64 * 1024;

fn two_models() -> (tempfile::TempDir, Server) {
    let tmp = tempfile::tempdir().unwrap();
    write_checkpoint(&tmp.path().join("a"), DIMS, 1, SMALL);
    write_checkpoint(&tmp.path().join("b"), DIMS, 2, SMALL);
    let server =
        Server::start(&["--models-dir", tmp.path().to_str().unwrap(), "--max-message-bytes", &LIMIT.to_string()]);
    (tmp, server)
}

async fn started_session(client: &mut Client) -> String {
    let id = client
        .create_session(proto::CreateSessionRequest { model: "a".into(), seed: 1, deterministic: false })
        .await
        .unwrap()
        .into_inner()
        .session_id;
    client.step(first(&id, 1, obs(6, 0))).await.unwrap();
    id
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn grpc_errors_name_their_code_and_field() {
    let (_tmp, server) = two_models();
    let mut c = server.client().await;
    let id = started_session(&mut c).await;
    let stepper = c.clone();
    let step = |r: proto::StepRequest| {
        let mut c = stepper.clone();
        async move { c.step(r).await }
    };
    let ord = |obs: Vec<f32>, reward: f32| ordinary(&id, 1, 1, obs, reward);

    // INVALID_ARGUMENT: shapes, NaN/Inf, empty, missing and unexpected fields.
    expect_error(step(ord(vec![0.0; 5], 0.0)).await, Code::InvalidArgument, Some("obs"));
    expect_error(step(ord(vec![0.0; 7], 0.0)).await, Code::InvalidArgument, Some("obs"));
    expect_error(step(ord(vec![], 0.0)).await, Code::InvalidArgument, Some("obs"));
    let mut nan = obs(6, 1);
    nan[3] = f32::NAN;
    expect_error(step(ord(nan, 0.0)).await, Code::InvalidArgument, Some("obs"));
    let mut inf = obs(6, 1);
    inf[0] = f32::NEG_INFINITY;
    expect_error(step(ord(inf.clone(), 0.0)).await, Code::InvalidArgument, Some("obs"));
    expect_error(step(ord(obs(6, 1), f32::INFINITY)).await, Code::InvalidArgument, Some("reward"));
    expect_error(step(ord(obs(6, 1), f32::NAN)).await, Code::InvalidArgument, Some("reward"));
    expect_error(step(rollout_end(&id, 1, 1, obs(6, 1), 1.0, inf)).await, Code::InvalidArgument, Some("terminal_obs"));
    let mut no_reward = ord(obs(6, 1), 0.0);
    no_reward.reward = None;
    expect_error(step(no_reward).await, Code::InvalidArgument, Some("reward"));
    let mut final_with_obs = final_step(&id, 1, 1, 0.0, obs(6, 2));
    final_with_obs.obs = obs(6, 3);
    expect_error(step(final_with_obs).await, Code::InvalidArgument, Some("obs"));
    expect_error(step(ordinary(&id, 0, 1, obs(6, 1), 0.0)).await, Code::InvalidArgument, Some("epoch"));
    expect_error(step(ordinary("", 1, 1, obs(6, 1), 0.0)).await, Code::InvalidArgument, Some("session_id"));
    let fresh = create_in(&mut c, "b").await;
    let mut no_start = first(&fresh, 1, obs(6, 0));
    no_start.episode_start = false;
    expect_error(step(no_start).await, Code::InvalidArgument, Some("episode_start"));
    let anonymous = proto::CreateSessionRequest { model: String::new(), seed: 0, deterministic: false };
    expect_error(c.create_session(anonymous).await, Code::InvalidArgument, Some("model"));
    let compose =
        |steps: Vec<proto::StepRecord>| proto::ComputeCompositionRequest { model: "a".into(), steps, seed: 0, top: 0 };
    expect_error(c.compute_composition(compose(vec![])).await, Code::InvalidArgument, Some("steps"));
    let good = proto::StepRecord { obs: obs(6, 0), episode_start: true, action: vec![0.0; 2], ..Default::default() };
    let short = proto::StepRecord { obs: vec![1.0], reward: Some(0.0), action: vec![0.0; 2], ..Default::default() };
    let no_action = proto::StepRecord { action: vec![], ..good.clone() };
    expect_error(
        c.compute_composition(compose(vec![good.clone(), short])).await,
        Code::InvalidArgument,
        Some("steps[1].obs"),
    );
    expect_error(c.compute_composition(compose(vec![no_action])).await, Code::InvalidArgument, Some("steps[0].action"));
    let last = proto::StepRecord { reward: Some(0.0), terminal_obs: obs(6, 1), r#final: true, ..Default::default() };
    let more = proto::StepRecord { obs: obs(6, 2), reward: Some(0.0), action: vec![0.0; 2], ..Default::default() };
    let status = expect_error(
        c.compute_composition(compose(vec![good.clone(), last, more])).await,
        Code::InvalidArgument,
        Some("steps[2]"),
    );
    assert!(status.message().contains("after the final"), "{}", status.message());
    let ok = c.compute_composition(compose(vec![good])).await.unwrap().into_inner();
    assert_eq!((ok.beliefs.len(), ok.top_subtasks.len()), (1, 3));

    // NOT_FOUND: unknown sessions and models.
    expect_error(step(ordinary("0123", 1, 1, obs(6, 1), 0.0)).await, Code::NotFound, Some("session_id"));
    let unknown = proto::CreateSessionRequest { model: "zzz".into(), seed: 0, deterministic: false };
    expect_error(c.create_session(unknown).await, Code::NotFound, Some("model"));
    expect_error(c.get_model(proto::GetModelRequest { model: "zzz".into() }).await, Code::NotFound, Some("model"));
    expect_error(
        c.compute_composition(proto::ComputeCompositionRequest { model: "zzz".into(), ..compose(vec![]) }).await,
        Code::NotFound,
        Some("model"),
    );

    // FAILED_PRECONDITION: sequence numbers, closed sessions.
    let status = expect_error(step(ordinary(&id, 1, 0, obs(6, 1), 0.0)).await, Code::FailedPrecondition, Some("seq"));
    assert!(status.message().contains("expects seq 1"), "{status:?}");
    expect_error(step(ordinary(&id, 2, 1, obs(6, 1), 0.0)).await, Code::FailedPrecondition, Some("epoch"));
    c.close_session(proto::CloseSessionRequest { session_id: id.clone() }).await.unwrap();
    expect_error(step(ord(obs(6, 1), 0.0)).await, Code::FailedPrecondition, Some("session_id"));

    // RESOURCE_EXHAUSTED: a message over the limit, unary and streamed.
    let huge = ordinary(&fresh, 1, 0, vec![0.5; LIMIT / 4 + 10], 0.0);
    let status = expect_error(step(huge.clone()).await, Code::ResourceExhausted, None);
    assert!(status.message().contains(&LIMIT.to_string()), "{status:?}");
    let mut stream = c.step_stream(tokio_stream::iter(vec![huge])).await.unwrap().into_inner();
    expect_error(stream.message().await, Code::ResourceExhausted, None);
    // The server is fine afterwards.
    c.step(first(&fresh, 1, obs(6, 0))).await.expect("a good step after the errors");

    let metrics = reqwest::get(server.url("/metrics")).await.unwrap().text().await.unwrap();
    for code in ["INVALID_ARGUMENT", "NOT_FOUND", "FAILED_PRECONDITION", "RESOURCE_EXHAUSTED_SIZE"] {
        let n = metric(&metrics, &format!("sdvt_errors_total{{code=\"{code}\"}}")).unwrap();
        assert!(n >= 1.0, "{code} counted: {metrics}");
    }
}

async fn create_in(client: &mut Client, model: &str) -> String {
    let request = proto::CreateSessionRequest { model: model.into(), seed: 3, deterministic: false };
    client.create_session(request).await.unwrap().into_inner().session_id
}

/// Assert a REST error response: status, code, and the field.
async fn expect_rest(response: reqwest::Response, status: u16, code: &str, field: Option<&str>) -> Value {
    assert_eq!(response.status().as_u16(), status);
    let body: Value = response.json().await.expect("a JSON error body");
    let error = &body["error"];
    assert_eq!(error["code"], code, "{body}");
    assert_eq!(error["field"].as_str(), field, "{body}");
    assert!(error["message"].as_str().is_some_and(|m| !m.is_empty()));
    body
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn rest_errors_map_to_http_statuses_with_json_bodies() {
    let (_tmp, server) = two_models();
    let http = reqwest::Client::new();
    let post = |path: &str, body: Value| http.post(server.url(path)).json(&body).send();
    let created: Value = post("/v1/sessions", json!({"model": "a", "seed": 4})).await.unwrap().json().await.unwrap();
    let id = created["session_id"].as_str().unwrap().to_owned();
    let steps = format!("/v1/sessions/{id}/steps");
    let r = post(&steps, json!({"epoch": 1, "seq": 0, "obs": obs(6, 0), "episode_start": true})).await.unwrap();
    assert_eq!(r.status().as_u16(), 200);

    // 400: unknown and missing fields, shapes, infinity, malformed JSON, bad base64.
    let body = expect_rest(
        post(&steps, json!({"epoch": 1, "seq": 1, "obs": obs(6, 1), "reward": 0.0, "bogus": 1})).await.unwrap(),
        400,
        "INVALID_ARGUMENT",
        Some("bogus"),
    )
    .await;
    assert!(body["error"]["message"].as_str().unwrap().contains("unknown field"));
    expect_rest(
        post(&steps, json!({"seq": 1, "obs": obs(6, 1)})).await.unwrap(),
        400,
        "INVALID_ARGUMENT",
        Some("epoch"),
    )
    .await;
    expect_rest(
        post(&steps, json!({"epoch": 1, "seq": 1, "obs": [1.0, 2.0], "reward": 0.0})).await.unwrap(),
        400,
        "INVALID_ARGUMENT",
        Some("obs"),
    )
    .await;
    expect_rest(
        post(&steps, json!({"epoch": 1, "seq": 1, "obs": [], "reward": 0.0})).await.unwrap(),
        400,
        "INVALID_ARGUMENT",
        Some("obs"),
    )
    .await;
    let inf = http
        .post(server.url(&steps))
        .header("content-type", "application/json")
        .body(format!("{{\"epoch\":1,\"seq\":1,\"obs\":{:?},\"reward\":1e39}}", obs(6, 1)))
        .send()
        .await
        .unwrap();
    expect_rest(inf, 400, "INVALID_ARGUMENT", Some("reward")).await;
    let raw = |body: String| http.post(server.url(&steps)).header("content-type", "application/json").body(body).send();
    let twice = raw(format!("{{\"epoch\":1,\"seq\":1,\"seq\":2,\"obs\":{:?},\"reward\":0}}", obs(6, 1)));
    let body = expect_rest(twice.await.unwrap(), 400, "INVALID_ARGUMENT", Some("seq")).await;
    assert!(body["error"]["message"].as_str().unwrap().contains("duplicate field"), "{body}");
    // A path segment that does not decode to UTF-8 gets the JSON error too.
    let undecodable = http.get(server.url("/v1/sessions/%FF%FE")).send().await.unwrap();
    expect_rest(undecodable, 400, "INVALID_ARGUMENT", Some("path")).await;
    let typed = post(&steps, json!({"epoch": 1, "seq": 1, "obs": [0, 0, "x", 0, 0, 0], "reward": 0})).await.unwrap();
    expect_rest(typed, 400, "INVALID_ARGUMENT", Some("obs[2]")).await;
    let malformed = http.post(server.url(&steps)).body("{\"epoch\": 1,").send().await.unwrap();
    expect_rest(malformed, 400, "INVALID_ARGUMENT", None).await;
    expect_rest(post("/v1/sessions", json!({"modle": "a"})).await.unwrap(), 400, "INVALID_ARGUMENT", Some("modle"))
        .await;
    expect_rest(post("/v1/sessions", json!({})).await.unwrap(), 400, "INVALID_ARGUMENT", Some("model")).await;
    expect_rest(
        post("/v1/sessions:restore", json!({"snapshot": "***"})).await.unwrap(),
        400,
        "INVALID_ARGUMENT",
        Some("snapshot"),
    )
    .await;
    expect_rest(
        post("/v1/sessions:restore", json!({"snapshot": "aGVsbG8="})).await.unwrap(),
        400,
        "INVALID_ARGUMENT",
        Some("snapshot"),
    )
    .await;
    let record = json!({"obs": obs(6, 0), "episode_start": true, "action": [0.0, 0.0], "extra": true});
    expect_rest(
        post("/v1/compositions", json!({"model": "a", "trajectory": [record]})).await.unwrap(),
        400,
        "INVALID_ARGUMENT",
        Some("trajectory[0].extra"),
    )
    .await;
    let good = json!({"obs": obs(6, 0), "episode_start": true, "action": [0.0, 0.0]});
    let short = json!({"obs": [1.0], "reward": 0.0, "action": [0.0, 0.0]});
    expect_rest(
        post("/v1/compositions", json!({"model": "a", "trajectory": [good, short]})).await.unwrap(),
        400,
        "INVALID_ARGUMENT",
        Some("trajectory[1].obs"),
    )
    .await;
    let last = json!({"reward": 0.0, "terminal_obs": obs(6, 1), "final": true});
    let more = json!({"obs": obs(6, 2), "reward": 0.0, "action": [0.0, 0.0]});
    expect_rest(
        post("/v1/compositions", json!({"model": "a", "trajectory": [good, last, more]})).await.unwrap(),
        400,
        "INVALID_ARGUMENT",
        Some("trajectory[2]"),
    )
    .await;

    // 404: unknown sessions, models and endpoints.
    expect_rest(http.get(server.url("/v1/sessions/feed")).send().await.unwrap(), 404, "NOT_FOUND", Some("session_id"))
        .await;
    expect_rest(http.get(server.url("/v1/models/zzz")).send().await.unwrap(), 404, "NOT_FOUND", Some("model")).await;
    expect_rest(http.post(server.url("/v1/models/zzz:reload")).send().await.unwrap(), 404, "NOT_FOUND", Some("model"))
        .await;
    expect_rest(http.post(server.url("/v1/models/a:explode")).send().await.unwrap(), 404, "NOT_FOUND", None).await;
    expect_rest(http.get(server.url("/v2/nothing")).send().await.unwrap(), 404, "NOT_FOUND", None).await;

    // 409: sequence numbers, stale epochs, closed sessions.
    let body = expect_rest(
        post(&steps, json!({"epoch": 1, "seq": 0, "obs": obs(6, 1), "reward": 0.0})).await.unwrap(),
        409,
        "FAILED_PRECONDITION",
        Some("seq"),
    )
    .await;
    assert!(body["error"]["message"].as_str().unwrap().contains("expects seq 1"));
    expect_rest(
        post(&steps, json!({"epoch": 3, "seq": 1, "obs": obs(6, 1), "reward": 0.0})).await.unwrap(),
        409,
        "FAILED_PRECONDITION",
        Some("epoch"),
    )
    .await;
    assert_eq!(http.delete(server.url(&format!("/v1/sessions/{id}"))).send().await.unwrap().status().as_u16(), 200);
    expect_rest(
        post(&steps, json!({"epoch": 1, "seq": 1, "obs": obs(6, 1), "reward": 0.0})).await.unwrap(),
        409,
        "FAILED_PRECONDITION",
        Some("session_id"),
    )
    .await;

    // 413: a body over the limit.
    let big = json!({"model": "a", "trajectory": [{"obs": vec![0.25f32; LIMIT / 4]}]});
    let body = expect_rest(post("/v1/compositions", big).await.unwrap(), 413, "RESOURCE_EXHAUSTED", None).await;
    assert!(body["error"]["message"].as_str().unwrap().contains(&LIMIT.to_string()));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_configured_token_guards_everything_but_health() {
    let (_tmp, ckpt) = small_checkpoint();
    let server = Server::start(&["--model", &format!("m={}", ckpt.display()), "--token", "s3cret"]);
    let channel =
        tonic::transport::Channel::from_shared(format!("http://{}", server.grpc)).unwrap().connect().await.unwrap();

    // gRPC: the health service is open; everything else needs the token.
    let mut health = tonic_health::pb::health_client::HealthClient::new(channel.clone());
    let served = health
        .check(tonic_health::pb::HealthCheckRequest { service: "sdvt.v1.PolicyService".into() })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(served.status, tonic_health::pb::health_check_response::ServingStatus::Serving as i32);
    let mut bare = proto::policy_service_client::PolicyServiceClient::new(channel.clone());
    expect_error(bare.list_models(proto::ListModelsRequest {}).await, Code::Unauthenticated, None);
    let request = |token: &str| {
        let mut r = tonic::Request::new(proto::ListModelsRequest {});
        r.metadata_mut().insert("authorization", format!("Bearer {token}").parse().unwrap());
        r
    };
    expect_error(bare.list_models(request("wrong")).await, Code::Unauthenticated, None);
    let models = bare.list_models(request("s3cret")).await.unwrap().into_inner();
    assert_eq!(models.models.len(), 1);
    let mut create = tonic::Request::new(proto::CreateSessionRequest::default());
    create.metadata_mut().insert("authorization", "Bearer s3cret".parse().unwrap());
    assert!(bare.create_session(create).await.is_ok());
    let mut reload = tonic::Request::new(proto::ReloadModelRequest { model: "m".into() });
    reload.metadata_mut().insert("authorization", "Bearer nope".parse().unwrap());
    expect_error(bare.reload_model(reload).await, Code::Unauthenticated, None);

    // REST: /healthz and /readyz are open; the rest answers 401 without the right token.
    let http = reqwest::Client::new();
    for path in ["/healthz", "/readyz"] {
        assert_eq!(http.get(server.url(path)).send().await.unwrap().status().as_u16(), 200, "{path}");
    }
    for (method, path) in [
        ("GET", "/v1/models"),
        ("GET", "/v1/models/m"),
        ("POST", "/v1/models/m:reload"),
        ("POST", "/v1/sessions"),
        ("GET", "/metrics"),
        ("POST", "/v1/compositions"),
    ] {
        let method = reqwest::Method::from_bytes(method.as_bytes()).unwrap();
        let r = http.request(method.clone(), server.url(path)).send().await.unwrap();
        assert_eq!(r.headers().get("www-authenticate").unwrap(), "Bearer");
        expect_rest(r, 401, "UNAUTHENTICATED", None).await;
        let r = http.request(method, server.url(path)).bearer_auth("wrong").send().await.unwrap();
        expect_rest(r, 401, "UNAUTHENTICATED", None).await;
    }
    let r = http.get(server.url("/v1/models")).bearer_auth("s3cret").send().await.unwrap();
    assert_eq!(r.status().as_u16(), 200);
    let r = http.post(server.url("/v1/models/m:reload")).bearer_auth("s3cret").send().await.unwrap();
    assert_eq!(r.status().as_u16(), 200);
    let text = http.get(server.url("/metrics")).bearer_auth("s3cret").send().await.unwrap().text().await.unwrap();
    assert!(metric(&text, "sdvt_errors_total{code=\"UNAUTHENTICATED\"}").unwrap() >= 15.0, "{text}");
}

/// Settings: a flag beats the environment, which beats the config file.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn flags_beat_environment_beats_the_config_file() {
    let (tmp, ckpt) = small_checkpoint();
    let file = tmp.path().join("server.toml");
    std::fs::write(&file, format!("model = [\"m={}\"]\ntoken = \"from-file\"\nmax_sessions = 1\n", ckpt.display()))
        .unwrap();
    let config = file.to_str().unwrap();
    let http = reqwest::Client::new();
    let status = |server: &Server, token: &'static str| {
        let request = http.get(server.url("/v1/models")).bearer_auth(token).send();
        async move { request.await.unwrap().status().as_u16() }
    };
    let from_file = Server::start(&["--config", config]);
    assert_eq!((status(&from_file, "from-file").await, status(&from_file, "from-env").await), (200, 401));
    let created = http.post(from_file.url("/v1/sessions")).bearer_auth("from-file").body("{}").send().await.unwrap();
    assert_eq!(created.status().as_u16(), 200);
    let capped = http.post(from_file.url("/v1/sessions")).bearer_auth("from-file").body("{}").send().await.unwrap();
    assert_eq!(capped.status().as_u16(), 429, "max_sessions from the file");
    let from_env = Server::start_with_env(&["--config", config], &[("SDVT_TOKEN", "from-env")]);
    assert_eq!((status(&from_env, "from-env").await, status(&from_env, "from-file").await), (200, 401));
    let from_flag =
        Server::start_with_env(&["--config", config, "--token", "from-flag"], &[("SDVT_TOKEN", "from-env")]);
    assert_eq!((status(&from_flag, "from-flag").await, status(&from_flag, "from-env").await), (200, 401));
}
