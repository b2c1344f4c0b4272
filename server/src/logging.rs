//! JSON logs on stderr (tracing), and the tower-http layers that give every HTTP request (REST
//! and gRPC alike) a request id: the client's `x-request-id` if it sent a sane one, else a new
//! one. The id is echoed in the response's `x-request-id` and is a field of every log line
//! written while the request is handled.

use http::{HeaderValue, Request, Response};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::LazyLock;
use std::time::Duration;
use tower::layer::util::{Identity, Stack};
use tower::util::MapRequestLayer;
use tower::ServiceBuilder;
use tower_http::classify::{ServerErrorsAsFailures, SharedClassifier};
use tower_http::request_id::{MakeRequestId, PropagateRequestIdLayer, RequestId, SetRequestIdLayer};
use tower_http::trace::{DefaultOnBodyChunk, MakeSpan, OnResponse, TraceLayer};
use tracing::Span;

pub const REQUEST_ID: &str = "x-request-id";

pub fn init(filter: &str) -> anyhow::Result<()> {
    let filter =
        tracing_subscriber::EnvFilter::try_new(filter).map_err(|e| anyhow::anyhow!("--log `{filter}`: {e}"))?;
    tracing_subscriber::fmt()
        .json()
        .with_current_span(true)
        .with_span_list(false)
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .try_init()
        .map_err(|e| anyhow::anyhow!("logging: {e}"))?;
    // A panic is one JSON log line like every other, not free text in the middle of them.
    std::panic::set_hook(Box::new(|info| {
        let location = info.location().map(|l| format!("{}:{}", l.file(), l.line())).unwrap_or_default();
        tracing::error!(panic = %panic_message(info.payload()), %location, "panic");
    }));
    Ok(())
}

/// The message a panic was raised with (`panic!` gives a `&str` or a `String`).
pub fn panic_message(payload: &(dyn std::any::Any + Send)) -> String {
    payload
        .downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| payload.downcast_ref::<String>().cloned())
        .unwrap_or_default()
}

static PREFIX: LazyLock<u32> = LazyLock::new(rand::random);
static COUNTER: AtomicU64 = AtomicU64::new(0);

/// New request ids: a random prefix per process, then a counter.
#[derive(Clone, Copy, Debug, Default)]
pub struct NewRequestId;

impl MakeRequestId for NewRequestId {
    fn make_request_id<B>(&mut self, _: &Request<B>) -> Option<RequestId> {
        let id = format!("{:08x}-{:010x}", *PREFIX, COUNTER.fetch_add(1, Ordering::Relaxed));
        Some(RequestId::new(HeaderValue::from_str(&id).expect("request ids are visible ASCII")))
    }
}

fn sane(value: &HeaderValue) -> bool {
    let s = value.as_bytes();
    !s.is_empty() && s.len() <= 128 && s.iter().all(|b| b.is_ascii_graphic())
}

/// Keeps the client's first `x-request-id` if it is sane (1 to 128 visible ASCII characters),
/// else none, so that tower-http gives the request a new one.
fn sane_request_id<B>(mut request: Request<B>) -> Request<B> {
    let headers = request.headers_mut();
    let first = headers.get(REQUEST_ID).cloned();
    headers.remove(REQUEST_ID);
    if let Some(id) = first.filter(sane) {
        headers.insert(REQUEST_ID, id);
    }
    request
}

/// The span of a request: every log line written while it is handled carries its id.
#[derive(Clone, Copy, Debug)]
pub struct RequestSpan {
    transport: &'static str,
}

impl<B> MakeSpan<B> for RequestSpan {
    fn make_span(&mut self, request: &Request<B>) -> Span {
        let id = request.headers().get(REQUEST_ID).and_then(|v| v.to_str().ok()).unwrap_or_default();
        tracing::info_span!(
            "request",
            request_id = %id,
            transport = self.transport,
            method = %request.method(),
            path = %request.uri().path()
        )
    }
}

/// One log line per request: INFO when it failed (HTTP 400 and above, or a gRPC status in the
/// headers other than OK), else DEBUG.
#[derive(Clone, Copy, Debug, Default)]
pub struct LogResponse;

impl<B> OnResponse<B> for LogResponse {
    fn on_response(self, response: &Response<B>, latency: Duration, _: &Span) {
        let status = response.status().as_u16();
        let grpc_status = response.headers().get("grpc-status").and_then(|v| v.to_str().ok()).unwrap_or("");
        let latency_us = latency.as_micros() as u64;
        if status >= 400 || !(grpc_status.is_empty() || grpc_status == "0") {
            tracing::info!(status, grpc_status, latency_us, "request failed");
        } else {
            tracing::debug!(status, latency_us, "request done");
        }
    }
}

type Trace =
    TraceLayer<SharedClassifier<ServerErrorsAsFailures>, RequestSpan, (), LogResponse, DefaultOnBodyChunk, (), ()>;

/// The request-id and tracing layers of a transport, outermost first: keep a sane client id,
/// set a new one otherwise, open the request's span (and log its end), echo the id.
pub type RequestLayers<B> = Stack<
    PropagateRequestIdLayer,
    Stack<
        Trace,
        Stack<SetRequestIdLayer<NewRequestId>, Stack<MapRequestLayer<fn(Request<B>) -> Request<B>>, Identity>>,
    >,
>;

pub fn request_layers<B>(transport: &'static str) -> RequestLayers<B> {
    let trace = TraceLayer::new_for_http()
        .make_span_with(RequestSpan { transport })
        .on_request(())
        .on_response(LogResponse)
        .on_eos(())
        .on_failure(());
    ServiceBuilder::new()
        .layer(MapRequestLayer::new(sane_request_id::<B> as fn(Request<B>) -> Request<B>))
        .layer(SetRequestIdLayer::x_request_id(NewRequestId))
        .layer(trace)
        .layer(PropagateRequestIdLayer::x_request_id())
        .into_inner()
}
