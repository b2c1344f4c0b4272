//! The gRPC transport (tonic): `sdvt.v1.PolicyService`, the standard health service and
//! server reflection (v1 and v1alpha). Everything but health requires the bearer token when
//! one is configured. Requests over `--max-message-bytes` are refused with RESOURCE_EXHAUSTED.

use crate::auth::Auth;
use crate::connections::Conn;
use crate::errors::{ApiError, Code};
use crate::logging;
use crate::metrics::METRICS;
use crate::pacing::{BodyPace, BodyTooSlow, PacedBody};
use crate::proto::policy_service_server::{PolicyService, PolicyServiceServer};
use crate::proto::{self, StepResponse};
use crate::service::{Service, SESSION_KEY_HEADER};
use crate::validation::Step;
use futures_util::stream::{FuturesUnordered, Stream, StreamExt};
use http::{HeaderValue, Request, Response};
use http_body_util::BodyExt;
use sdvt_core::protocol::StepRecord;
use std::collections::{HashMap, VecDeque};
use std::future::Future;
use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll};
use std::time::Duration;
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::body::Body;
use tonic::service::interceptor::InterceptedService;
use tonic::{Request as GrpcRequest, Response as GrpcResponse, Status, Streaming};

/// How many steps of one session a stream may queue behind the one in flight.
const MAX_QUEUED_PER_SESSION: usize = 1024;

#[derive(Clone)]
pub struct GrpcApi {
    service: Arc<Service>,
    max_message_bytes: usize,
}

fn fail(error: ApiError) -> Status {
    METRICS.error(error.code);
    error.to_status()
}

/// A repeated field, empty meaning absent (proto3 cannot tell the two apart).
fn non_empty(values: Vec<f32>) -> Option<Vec<f32>> {
    (!values.is_empty()).then_some(values)
}

fn record(r: proto::StepRecord) -> StepRecord {
    StepRecord {
        obs: non_empty(r.obs),
        reward: r.reward,
        terminal_obs: non_empty(r.terminal_obs),
        episode_start: r.episode_start,
        final_step: r.r#final,
        act_only: r.act_only,
        terminal_obs_missing: r.terminal_obs_missing,
        action: non_empty(r.action),
    }
}

/// tonic reports an oversized message as OUT_OF_RANGE; the API says RESOURCE_EXHAUSTED.
fn oversized(status: &Status) -> bool {
    status.code() == tonic::Code::OutOfRange && status.message().contains("message length too large")
}

impl GrpcApi {
    async fn step_one(&self, request: proto::StepRequest) -> Result<StepResponse, ApiError> {
        // The message's fields are those of the one step type (REST's body is that type).
        let step = Step {
            epoch: request.epoch,
            seq: request.seq,
            obs: non_empty(request.obs),
            reward: request.reward,
            terminal_obs: non_empty(request.terminal_obs),
            episode_start: request.episode_start,
            final_step: request.r#final,
            act_only: request.act_only,
            terminal_obs_missing: request.terminal_obs_missing,
        };
        Ok(self.service.step(&request.session_id, step).await?.into())
    }
}

type StepStream = Pin<Box<dyn tokio_stream::Stream<Item = Result<StepResponse, Status>> + Send>>;

#[tonic::async_trait]
impl PolicyService for GrpcApi {
    async fn create_session(
        &self,
        request: GrpcRequest<proto::CreateSessionRequest>,
    ) -> Result<GrpcResponse<proto::CreateSessionResponse>, Status> {
        let r = request.into_inner();
        let created = self.service.create_session(&r.model, r.seed, r.deterministic).await.map_err(fail)?;
        Ok(GrpcResponse::new(created.into()))
    }

    async fn step(&self, request: GrpcRequest<proto::StepRequest>) -> Result<GrpcResponse<StepResponse>, Status> {
        Ok(GrpcResponse::new(self.step_one(request.into_inner()).await.map_err(fail)?))
    }

    type StepStreamStream = StepStream;

    /// Steps of any sessions over one stream. Steps of one session run one after another in
    /// request order (a step waits for the previous one of its session); steps of different
    /// sessions run concurrently and so share batches. The first error ends the stream.
    async fn step_stream(
        &self,
        request: GrpcRequest<Streaming<proto::StepRequest>>,
    ) -> Result<GrpcResponse<StepStream>, Status> {
        let mut inbound = request.into_inner();
        let (tx, rx) = mpsc::channel::<Result<StepResponse, Status>>(256);
        let api = self.clone();
        tokio::spawn(async move {
            let mut running = FuturesUnordered::new();
            // Sessions with a step running here, and the steps queued behind it.
            let mut waiting: HashMap<String, VecDeque<proto::StepRequest>> = HashMap::new();
            let mut inbound_open = true;
            let launch = |request: proto::StepRequest| {
                let api = api.clone();
                async move {
                    let id = request.session_id.clone();
                    (id, api.step_one(request).await)
                }
            };
            loop {
                tokio::select! {
                    message = inbound.message(), if inbound_open => match message {
                        Ok(Some(request)) => match waiting.get_mut(&request.session_id) {
                            Some(queue) if queue.len() >= MAX_QUEUED_PER_SESSION => {
                                let e = ApiError::new(Code::ResourceExhausted, format!(
                                    "more than {MAX_QUEUED_PER_SESSION} steps of session `{}` queued on this stream",
                                    request.session_id
                                ));
                                let _ = tx.send(Err(fail(e))).await;
                                return;
                            }
                            Some(queue) => queue.push_back(request),
                            None => {
                                waiting.insert(request.session_id.clone(), VecDeque::new());
                                running.push(launch(request));
                            }
                        },
                        Ok(None) => inbound_open = false,
                        Err(status) => {
                            let status = if oversized(&status) {
                                fail(ApiError::too_large(api.max_message_bytes, None))
                            } else {
                                status
                            };
                            let _ = tx.send(Err(status)).await;
                            return;
                        }
                    },
                    Some((id, result)) = running.next(), if !running.is_empty() => {
                        match result {
                            Ok(response) => {
                                if tx.send(Ok(response)).await.is_err() {
                                    return;
                                }
                            }
                            Err(e) => {
                                let _ = tx.send(Err(fail(e))).await;
                                return;
                            }
                        }
                        match waiting.get_mut(&id).and_then(VecDeque::pop_front) {
                            Some(next) => running.push(launch(next)),
                            None => {
                                waiting.remove(&id);
                            }
                        }
                    },
                    else => return,
                }
            }
        });
        Ok(GrpcResponse::new(Box::pin(ReceiverStream::new(rx))))
    }

    async fn get_session(
        &self,
        request: GrpcRequest<proto::GetSessionRequest>,
    ) -> Result<GrpcResponse<proto::SessionInfo>, Status> {
        Ok(GrpcResponse::new(self.service.get_session(&request.into_inner().session_id).map_err(fail)?.into()))
    }

    async fn snapshot_session(
        &self,
        request: GrpcRequest<proto::SnapshotSessionRequest>,
    ) -> Result<GrpcResponse<proto::SnapshotSessionResponse>, Status> {
        let key = request.metadata().get(SESSION_KEY_HEADER).and_then(|v| v.to_str().ok()).map(str::to_owned);
        let snapshot = self.service.snapshot(&request.into_inner().session_id, key.as_deref()).map_err(fail)?;
        Ok(GrpcResponse::new(snapshot.into()))
    }

    async fn restore_session(
        &self,
        request: GrpcRequest<proto::RestoreSessionRequest>,
    ) -> Result<GrpcResponse<proto::RestoreSessionResponse>, Status> {
        Ok(GrpcResponse::new(self.service.restore(&request.into_inner().snapshot).map_err(fail)?.into()))
    }

    async fn close_session(
        &self,
        request: GrpcRequest<proto::CloseSessionRequest>,
    ) -> Result<GrpcResponse<proto::CloseSessionResponse>, Status> {
        Ok(GrpcResponse::new(self.service.close(&request.into_inner().session_id).map_err(fail)?.into()))
    }

    async fn list_models(
        &self,
        _request: GrpcRequest<proto::ListModelsRequest>,
    ) -> Result<GrpcResponse<proto::ListModelsResponse>, Status> {
        Ok(GrpcResponse::new(self.service.list_models().into()))
    }

    async fn get_model(
        &self,
        request: GrpcRequest<proto::GetModelRequest>,
    ) -> Result<GrpcResponse<proto::ModelInfo>, Status> {
        Ok(GrpcResponse::new(self.service.get_model(&request.into_inner().model).map_err(fail)?.into()))
    }

    async fn reload_model(
        &self,
        request: GrpcRequest<proto::ReloadModelRequest>,
    ) -> Result<GrpcResponse<proto::ModelInfo>, Status> {
        Ok(GrpcResponse::new(self.service.reload_model(&request.into_inner().model).await.map_err(fail)?.into()))
    }

    async fn compute_composition(
        &self,
        request: GrpcRequest<proto::ComputeCompositionRequest>,
    ) -> Result<GrpcResponse<proto::ComputeCompositionResponse>, Status> {
        let r = request.into_inner();
        let records = r.steps.into_iter().map(record).collect();
        let c = self.service.compose(&r.model, records, r.seed, r.top, "steps").await.map_err(fail)?;
        Ok(GrpcResponse::new(c.into()))
    }
}

/// The methods whose requests are streams of messages (held to an idle limit, not a deadline).
const STREAMING_METHODS: [&str; 2] = ["/StepStream", "/ServerReflectionInfo"];

/// Holds every request body to its pace (crate::pacing); one that falls behind ends its call
/// with DEADLINE_EXCEEDED naming the flag.
fn paced(unary: BodyPace, stream: BodyPace) -> impl Fn(Request<Body>) -> Request<Body> + Clone {
    move |request: Request<Body>| {
        let streaming = STREAMING_METHODS.iter().any(|method| request.uri().path().ends_with(method));
        let pace = if streaming { stream } else { unary };
        request.map(|body| {
            Body::new(PacedBody::new(body, pace).map_err(|error| match error.downcast::<BodyTooSlow>() {
                Ok(slow) => Status::deadline_exceeded(slow.0),
                Err(other) => Status::from_error(other),
            }))
        })
    }
}

/// The interceptor that checks the bearer token.
fn interceptor(auth: Auth) -> impl FnMut(GrpcRequest<()>) -> Result<GrpcRequest<()>, Status> + Clone {
    move |request: GrpcRequest<()>| {
        let header = request.metadata().get("authorization").map(|v| v.as_bytes());
        auth.check(header).map_err(fail)?;
        Ok(request)
    }
}

/// Rewrites tonic's OUT_OF_RANGE answer to an oversized unary request (a trailers-only
/// response) as RESOURCE_EXHAUSTED.
#[derive(Clone, Copy)]
struct OversizeLayer {
    limit: usize,
}

impl<S> tower::Layer<S> for OversizeLayer {
    type Service = Oversize<S>;

    fn layer(&self, inner: S) -> Oversize<S> {
        Oversize { inner, limit: self.limit }
    }
}

#[derive(Clone)]
struct Oversize<S> {
    inner: S,
    limit: usize,
}

impl<S, B, RB> tower::Service<Request<B>> for Oversize<S>
where
    S: tower::Service<Request<B>, Response = Response<RB>>,
    S::Future: Send + 'static,
{
    type Response = Response<RB>;
    type Error = S::Error;
    type Future = Pin<Box<dyn Future<Output = Result<Response<RB>, S::Error>> + Send>>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, request: Request<B>) -> Self::Future {
        let future = self.inner.call(request);
        let limit = self.limit;
        Box::pin(async move {
            let mut response = future.await?;
            let headers = response.headers();
            let is_oversize = headers.get("grpc-status").is_some_and(|v| v == "11")
                && headers
                    .get("grpc-message")
                    .and_then(|v| v.to_str().ok())
                    .is_some_and(|m| m.contains("too%20large") || m.contains("too large"));
            if is_oversize {
                let error = ApiError::too_large(limit, None);
                METRICS.error(error.code);
                let headers = response.headers_mut();
                headers.insert("grpc-status", HeaderValue::from_static("8"));
                let message = error.message.replace(' ', "%20");
                if let Ok(value) = HeaderValue::from_str(&message) {
                    headers.insert("grpc-message", value);
                }
            }
            Ok(response)
        })
    }
}

pub struct GrpcOptions {
    pub max_message_bytes: usize,
    pub keepalive: Option<Duration>,
    /// SETTINGS_MAX_CONCURRENT_STREAMS of every connection.
    pub max_concurrent_streams: u32,
    /// The pace of a unary request's body and of a streaming request (crate::pacing).
    pub unary_pace: BodyPace,
    pub stream_pace: BodyPace,
    pub auth: Auth,
}

/// Serve gRPC on `incoming` until `shutdown` completes.
pub async fn serve(
    service: Arc<Service>,
    incoming: impl Stream<Item = std::io::Result<Conn>> + Send + 'static,
    options: GrpcOptions,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> anyhow::Result<()> {
    let (health, health_service) = tonic_health::server::health_reporter();
    health.set_serving::<PolicyServiceServer<GrpcApi>>().await;
    let reflection = || {
        tonic_reflection::server::Builder::configure()
            .register_encoded_file_descriptor_set(proto::FILE_DESCRIPTOR_SET)
            .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
    };
    let reflection_v1 = reflection().build_v1()?;
    let reflection_v1alpha = reflection().build_v1alpha()?;
    let api = GrpcApi { service: service.clone(), max_message_bytes: options.max_message_bytes };
    let policy = PolicyServiceServer::new(api)
        .max_decoding_message_size(options.max_message_bytes)
        .max_encoding_message_size(usize::MAX);
    let check = interceptor(options.auth.clone());
    let mut builder = tonic::transport::Server::builder()
        .http2_keepalive_interval(options.keepalive)
        .http2_keepalive_timeout(options.keepalive.map(|k| k.min(Duration::from_secs(20))))
        .max_concurrent_streams(Some(options.max_concurrent_streams))
        .layer(tower::util::MapRequestLayer::new(paced(options.unary_pace, options.stream_pace)))
        .layer(logging::request_layers("grpc"))
        .layer(OversizeLayer { limit: options.max_message_bytes });
    let health_for_shutdown = health.clone();
    let shutdown = async move {
        shutdown.await;
        health_for_shutdown.set_not_serving::<PolicyServiceServer<GrpcApi>>().await;
    };
    builder
        .add_service(health_service)
        .add_service(InterceptedService::new(reflection_v1, check.clone()))
        .add_service(InterceptedService::new(reflection_v1alpha, check.clone()))
        .add_service(InterceptedService::new(policy, check))
        .serve_with_incoming_shutdown(incoming, shutdown)
        .await?;
    Ok(())
}
