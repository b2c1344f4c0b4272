//! The REST transport (axum, HTTP/1.1 and HTTP/2): `/v1` mirrors the gRPC API (described in
//! `openapi.yaml`), plus `/healthz`, `/readyz` and `/metrics`. JSON bodies refuse unknown
//! fields (400 naming the field); bodies over `--max-message-bytes` get 413. Errors are
//! `{"error": {"code", "message", "field"}}`.

use crate::auth::Auth;
use crate::connections::Conn;
use crate::errors::{quoted, ApiError, Code};
use crate::logging;
use crate::metrics::{Port, METRICS};
use crate::pacing::{BodyPace, BodyTooSlow, PacedBody};
use crate::replies::{
    Composition, ModelReply, ModelsReply, SessionClosed, SessionCreated, SessionRestored, SessionState, SnapshotTaken,
    StepTaken,
};
use crate::service::{Service, SESSION_KEY_HEADER};
use crate::validation::{integer, Step};
use axum::body::{Body, Bytes};
use axum::extract::{DefaultBodyLimit, FromRequest, FromRequestParts, Path, Request, State};
use axum::http::request::Parts;
use axum::http::{header, HeaderMap, HeaderValue, Method, StatusCode, Uri};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use base64::Engine as _;
use futures_util::{Stream, StreamExt};
use hyper_util::rt::{TokioExecutor, TokioIo, TokioTimer};
use hyper_util::server::conn::auto;
use hyper_util::server::graceful::GracefulShutdown;
use hyper_util::service::TowerToHyperService;
use sdvt_core::protocol::StepRecord;
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use std::future::Future;
use std::sync::Arc;
use std::time::Duration;
use tower_http::timeout::{RequestBodyTimeoutLayer, TimeoutError};

#[derive(Clone)]
pub struct AppState {
    pub service: Arc<Service>,
    pub auth: Auth,
    pub max_body_bytes: usize,
    /// The longest pause between two pieces of a request body (HTTP 408 beyond it).
    pub body_timeout: Duration,
    /// The whole body's deadline and minimum rate (HTTP 408 when it falls behind).
    pub body_pace: BodyPace,
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        METRICS.error(self.code);
        let mut response = (self.code.http(), Json(self.body())).into_response();
        if self.code == Code::Unauthenticated {
            response.headers_mut().insert(header::WWW_AUTHENTICATE, HeaderValue::from_static("Bearer"));
        }
        response
    }
}

/// A JSON body: size-limited, unknown fields refused, errors naming the field.
pub struct JsonBody<T>(pub T);

/// The text between the first pair of backticks after `marker` in a serde message.
fn backticked<'a>(message: &'a str, marker: &str) -> Option<&'a str> {
    let rest = &message[message.find(marker)? + marker.len()..];
    rest.split('`').next()
}

fn json_error(error: serde_path_to_error::Error<serde_json::Error>) -> ApiError {
    let path = error.path().to_string();
    let inner = error.into_inner();
    let message = inner.to_string();
    if !inner.is_data() {
        let error = ApiError::new(Code::InvalidArgument, format!("the body is not valid JSON: {message}"));
        return if inner.is_eof() || path == "." { error } else { error.with_field(path) };
    }
    let named =
        ["unknown field `", "missing field `", "duplicate field `"].into_iter().find_map(|m| backticked(&message, m));
    let field = match named {
        Some(name) if path == "." => name.to_owned(),
        Some(name) if path == name || path.ends_with(&format!(".{name}")) => path,
        Some(name) => format!("{path}.{name}"),
        None => path,
    };
    ApiError::invalid(field, message)
}

/// One path segment (a session or model id), percent-decoded. One that does not decode (to
/// UTF-8) is a JSON 400 naming `path`, as every other error is (axum's own answer is plain text).
pub struct Segment(pub String);

impl<S: Send + Sync> FromRequestParts<S> for Segment {
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut Parts, state: &S) -> Result<Self, ApiError> {
        match Path::<String>::from_request_parts(parts, state).await {
            Ok(Path(segment)) => Ok(Segment(segment)),
            Err(rejection) => {
                Err(ApiError::invalid("path", format!("the path does not decode: {}", rejection.body_text())))
            }
        }
    }
}

/// The first cause of `error` of type `E`.
fn cause<'a, E: std::error::Error + 'static>(error: &'a (dyn std::error::Error + 'static)) -> Option<&'a E> {
    std::iter::successors(Some(error), |e| e.source()).find_map(|e| e.downcast_ref::<E>())
}

impl<T: DeserializeOwned> FromRequest<AppState> for JsonBody<T> {
    type Rejection = ApiError;

    async fn from_request(request: Request, state: &AppState) -> Result<Self, ApiError> {
        let bytes = Bytes::from_request(request, state).await.map_err(|rejection| {
            if rejection.status() == StatusCode::PAYLOAD_TOO_LARGE {
                ApiError::too_large(state.max_body_bytes, None)
            } else if cause::<TimeoutError>(&rejection).is_some() {
                ApiError::new(
                    Code::RequestTimeout,
                    format!("the body stopped arriving for {} ms (--body-timeout-ms)", state.body_timeout.as_millis()),
                )
            } else if let Some(slow) = cause::<BodyTooSlow>(&rejection) {
                ApiError::new(Code::RequestTimeout, slow.to_string())
            } else {
                ApiError::new(Code::InvalidArgument, format!("cannot read the body: {}", rejection.body_text()))
            }
        })?;
        let bytes: &[u8] = if bytes.iter().all(u8::is_ascii_whitespace) { b"{}" } else { &bytes };
        let mut deserializer = serde_json::Deserializer::from_slice(bytes);
        let value = serde_path_to_error::deserialize(&mut deserializer).map_err(json_error)?;
        deserializer
            .end()
            .map_err(|e| ApiError::new(Code::InvalidArgument, format!("the body is not valid JSON: {e}")))?;
        Ok(JsonBody(value))
    }
}

// ---- request bodies ----

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CreateSessionBody {
    #[serde(default)]
    pub model: String,
    #[serde(default, deserialize_with = "integer")]
    pub seed: u64,
    #[serde(default)]
    pub deterministic: bool,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RestoreBody {
    pub snapshot: String,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CompositionBody {
    #[serde(default)]
    pub model: String,
    pub trajectory: Vec<StepRecord>,
    #[serde(default, deserialize_with = "integer")]
    pub seed: u64,
    #[serde(default, deserialize_with = "integer")]
    pub top: u32,
}

// ---- response bodies ----

#[derive(Debug, Serialize)]
pub struct StatusJson {
    pub status: &'static str,
}

#[derive(Debug, Serialize)]
pub struct ReadyJson {
    pub status: &'static str,
    pub models: usize,
    pub sessions: usize,
}

// ---- handlers ----

type ApiResult<T> = Result<Json<T>, ApiError>;

async fn healthz() -> Json<StatusJson> {
    Json(StatusJson { status: "ok" })
}

async fn readyz(State(state): State<AppState>) -> Response {
    let service = &state.service;
    let ready = service.ready();
    let body = ReadyJson {
        status: if ready { "ready" } else { "not ready" },
        models: service.registry.entries().count(),
        sessions: service.sessions.live(),
    };
    let code = if ready { StatusCode::OK } else { StatusCode::SERVICE_UNAVAILABLE };
    (code, Json(body)).into_response()
}

async fn metrics(State(state): State<AppState>) -> Response {
    let text = state.service.metrics_text();
    ([(header::CONTENT_TYPE, crate::metrics::CONTENT_TYPE)], text).into_response()
}

async fn list_models(State(state): State<AppState>) -> Json<ModelsReply> {
    Json(state.service.list_models())
}

/// The 405 error: `method` is not taken on `path`; `hint` says what is.
fn wrong_method(method: &Method, path: &str, hint: &str) -> ApiError {
    ApiError::new(Code::MethodNotAllowed, format!("{method} is not allowed on {}; {hint}", quoted(path)))
}

/// A 405 in the JSON error format, with the methods the path does allow.
fn method_not_allowed(method: &Method, path: &str, allow: &'static str) -> Response {
    let mut response = wrong_method(method, path, &format!("allowed: {allow}")).into_response();
    response.headers_mut().insert(header::ALLOW, HeaderValue::from_static(allow));
    response
}

/// The methods a `/v1/models/{segment}` path allows: its `:reload` action takes POST, a model
/// itself GET and HEAD. The one rule behind every 405 on that route.
fn model_segment_allows(segment: &str) -> &'static str {
    if segment.ends_with(":reload") {
        "POST"
    } else {
        "GET,HEAD"
    }
}

/// `GET /v1/models/{id}`; `{id}:reload` is an action, for POST only.
async fn get_model(
    State(state): State<AppState>,
    Segment(id): Segment,
    uri: Uri,
) -> Result<Json<ModelReply>, Response> {
    if model_segment_allows(&id) == "POST" {
        return Err(method_not_allowed(&Method::GET, uri.path(), "POST"));
    }
    Ok(Json(state.service.get_model(&id).map_err(IntoResponse::into_response)?))
}

/// `POST /v1/models/{id}:reload` (the `:reload` suffix is part of the path segment).
async fn model_action(
    State(state): State<AppState>,
    Segment(segment): Segment,
    uri: Uri,
) -> Result<Json<ModelReply>, Response> {
    match segment.rsplit_once(':') {
        Some((id, "reload")) => Ok(Json(state.service.reload_model(id).await.map_err(IntoResponse::into_response)?)),
        // A model itself takes only GET.
        None => Err(method_not_allowed(&Method::POST, uri.path(), model_segment_allows(&segment))),
        Some(_) => Err(ApiError::new(
            Code::NotFound,
            format!("no endpoint POST /v1/models/{}; use POST /v1/models/{{id}}:reload", quoted(&segment)),
        )
        .into_response()),
    }
}

/// Any other method on a path that exists. axum adds the route's Allow header, except where
/// the route's one segment holds two resources: a model (GET) and its `:reload` action (POST).
async fn other_method(method: Method, uri: Uri) -> Response {
    match uri.path().strip_prefix("/v1/models/") {
        Some(segment) => method_not_allowed(&method, uri.path(), model_segment_allows(segment)),
        None => wrong_method(&method, uri.path(), "the Allow header lists what is").into_response(),
    }
}

async fn compositions(
    State(state): State<AppState>,
    JsonBody(body): JsonBody<CompositionBody>,
) -> ApiResult<Composition> {
    Ok(Json(state.service.compose(&body.model, body.trajectory, body.seed, body.top, "trajectory").await?))
}

async fn create_session(
    State(state): State<AppState>,
    JsonBody(body): JsonBody<CreateSessionBody>,
) -> ApiResult<SessionCreated> {
    Ok(Json(state.service.create_session(&body.model, body.seed, body.deterministic).await?))
}

async fn step(
    State(state): State<AppState>,
    Segment(id): Segment,
    JsonBody(step): JsonBody<Step>,
) -> ApiResult<StepTaken> {
    Ok(Json(state.service.step(&id, step).await?))
}

async fn get_session(State(state): State<AppState>, Segment(id): Segment) -> ApiResult<SessionState> {
    Ok(Json(state.service.get_session(&id)?))
}

async fn snapshot(State(state): State<AppState>, headers: HeaderMap, Segment(id): Segment) -> ApiResult<SnapshotTaken> {
    let key = headers.get(SESSION_KEY_HEADER).and_then(|v| v.to_str().ok());
    Ok(Json(state.service.snapshot(&id, key)?))
}

async fn restore(State(state): State<AppState>, JsonBody(body): JsonBody<RestoreBody>) -> ApiResult<SessionRestored> {
    let bytes = base64::engine::general_purpose::STANDARD
        .decode(body.snapshot.trim())
        .map_err(|e| ApiError::invalid("snapshot", format!("`snapshot` is not base64: {e}")))?;
    Ok(Json(state.service.restore(&bytes)?))
}

async fn close_session(State(state): State<AppState>, Segment(id): Segment) -> ApiResult<SessionClosed> {
    Ok(Json(state.service.close(&id)?))
}

async fn not_found(request: Request) -> ApiError {
    ApiError::new(Code::NotFound, format!("no endpoint {} {}", request.method(), quoted(request.uri().path())))
}

/// Holds every request body to the pace (crate::pacing); refuses a declared length over the
/// limit at once, before reading any of it. An answer given before its body was read (413,
/// 408) closes the HTTP/1 connection and says so, so that a pooled client does not send its
/// next request on a connection about to close.
async fn pace_bodies(State(state): State<AppState>, request: Request, next: Next) -> Response {
    let declared = request.headers().get(header::CONTENT_LENGTH).and_then(|v| v.to_str().ok()?.parse::<u64>().ok());
    let mut response = if declared.is_some_and(|length| length > state.max_body_bytes as u64) {
        ApiError::too_large(state.max_body_bytes, None).into_response()
    } else {
        next.run(request.map(|body| Body::new(PacedBody::new(body, state.body_pace)))).await
    };
    if matches!(response.status(), StatusCode::PAYLOAD_TOO_LARGE | StatusCode::REQUEST_TIMEOUT) {
        response.headers_mut().insert(header::CONNECTION, HeaderValue::from_static("close"));
    }
    response
}

async fn require_token(State(state): State<AppState>, request: Request, next: Next) -> Response {
    let header = request.headers().get(header::AUTHORIZATION).map(HeaderValue::as_bytes);
    match state.auth.check(header) {
        Ok(()) => next.run(request).await,
        Err(e) => e.into_response(),
    }
}

pub fn router(state: AppState) -> Router {
    let protected = Router::new()
        .route("/metrics", get(metrics))
        .route("/v1/models", get(list_models))
        .route("/v1/models/{id}", get(get_model).post(model_action))
        .route("/v1/compositions", post(compositions))
        .route("/v1/sessions", post(create_session))
        .route("/v1/sessions:restore", post(restore))
        .route("/v1/sessions/{id}", get(get_session).delete(close_session))
        .route("/v1/sessions/{id}/steps", post(step))
        .route("/v1/sessions/{id}/snapshot", post(snapshot))
        .route_layer(middleware::from_fn_with_state(state.clone(), require_token));
    Router::new()
        .route("/healthz", get(healthz))
        .route("/readyz", get(readyz))
        .merge(protected)
        .fallback(not_found)
        .method_not_allowed_fallback(other_method)
        .layer(DefaultBodyLimit::max(state.max_body_bytes))
        .layer(middleware::from_fn_with_state(state.clone(), pace_bodies))
        .layer(RequestBodyTimeoutLayer::new(state.body_timeout))
        .layer(logging::request_layers("rest"))
        .with_state(state)
}

/// Connection settings of the REST port (docs/serving.md, "Connections").
pub struct HttpOptions {
    /// A request head (the first, or the next on a kept-alive connection) must arrive within it.
    pub header_timeout: Duration,
    /// HTTP/2 keepalive ping interval.
    pub keepalive: Option<Duration>,
    /// SETTINGS_MAX_CONCURRENT_STREAMS of an HTTP/2 connection.
    pub max_concurrent_streams: u32,
}

/// Serve REST on the admitted connections of `incoming` until `shutdown` completes, then let
/// the requests in progress finish.
pub async fn serve(
    state: AppState,
    incoming: impl Stream<Item = std::io::Result<Conn>>,
    options: HttpOptions,
    shutdown: impl Future<Output = ()>,
) -> std::io::Result<()> {
    let mut builder = auto::Builder::new(TokioExecutor::new());
    builder.http1().timer(TokioTimer::new()).header_read_timeout(options.header_timeout);
    builder
        .http2()
        .timer(TokioTimer::new())
        .keep_alive_interval(options.keepalive)
        .max_concurrent_streams(options.max_concurrent_streams);
    let service = TowerToHyperService::new(router(state));
    let graceful = GracefulShutdown::new();
    let mut incoming = std::pin::pin!(incoming);
    let mut shutdown = std::pin::pin!(shutdown);
    loop {
        let conn = tokio::select! {
            next = incoming.next() => match next {
                Some(Ok(conn)) => conn,
                Some(Err(_)) => continue,
                None => break,
            },
            _ = &mut shutdown => break,
        };
        let connection = graceful.watch(builder.serve_connection(TokioIo::new(conn), service.clone()).into_owned());
        tokio::spawn(async move {
            if let Err(error) = connection.await {
                if error.downcast_ref::<hyper::Error>().is_some_and(hyper::Error::is_timeout) {
                    METRICS.connections_timed_out_total.inc(Port::Http);
                }
            }
        });
    }
    graceful.shutdown().await;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::model_segment_allows;

    #[test]
    fn a_models_reload_action_takes_post_and_the_model_get_and_head() {
        assert_eq!(model_segment_allows("ml10:reload"), "POST");
        assert_eq!(model_segment_allows("ml10"), "GET,HEAD");
        assert_eq!(model_segment_allows("a:b"), "GET,HEAD");
    }
}
