//! JSON logs on stderr (tracing), and a tower layer that gives every HTTP request (REST and
//! gRPC alike) a request id: the client's `x-request-id` if it sent a sane one, else a new one.
//! The id is echoed in the response's `x-request-id` and is a field of every log line written
//! while the request is handled.

use http::{HeaderValue, Request, Response};
use std::future::Future;
use std::pin::Pin;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::LazyLock;
use std::task::{Context, Poll};
use std::time::Instant;
use tracing::Instrument;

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

fn new_request_id() -> String {
    format!("{:08x}-{:010x}", *PREFIX, COUNTER.fetch_add(1, Ordering::Relaxed))
}

fn client_request_id(value: &HeaderValue) -> Option<String> {
    let s = value.to_str().ok()?;
    (!s.is_empty() && s.len() <= 128 && s.bytes().all(|b| b.is_ascii_graphic())).then(|| s.to_owned())
}

#[derive(Clone, Copy, Debug)]
pub struct RequestIdLayer {
    pub transport: &'static str,
}

impl<S> tower::Layer<S> for RequestIdLayer {
    type Service = RequestIdService<S>;

    fn layer(&self, inner: S) -> Self::Service {
        RequestIdService { inner, transport: self.transport }
    }
}

#[derive(Clone, Debug)]
pub struct RequestIdService<S> {
    inner: S,
    transport: &'static str,
}

impl<S, B, RB> tower::Service<Request<B>> for RequestIdService<S>
where
    S: tower::Service<Request<B>, Response = Response<RB>>,
    S::Future: Send + 'static,
    S::Error: 'static,
{
    type Response = Response<RB>;
    type Error = S::Error;
    type Future = Pin<Box<dyn Future<Output = Result<Response<RB>, S::Error>> + Send>>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, mut request: Request<B>) -> Self::Future {
        let id = request.headers().get(REQUEST_ID).and_then(client_request_id).unwrap_or_else(new_request_id);
        let header = HeaderValue::from_str(&id).expect("request ids are visible ASCII");
        request.headers_mut().insert(REQUEST_ID, header.clone());
        let span = tracing::info_span!(
            "request",
            request_id = %id,
            transport = self.transport,
            method = %request.method(),
            path = %request.uri().path()
        );
        let started = Instant::now();
        let future = span.in_scope(|| self.inner.call(request));
        Box::pin(
            async move {
                let mut response = future.await?;
                response.headers_mut().insert(REQUEST_ID, header);
                let status = response.status().as_u16();
                let grpc_status = response.headers().get("grpc-status").and_then(|v| v.to_str().ok()).unwrap_or("");
                let latency_us = started.elapsed().as_micros() as u64;
                if status >= 400 || !(grpc_status.is_empty() || grpc_status == "0") {
                    tracing::info!(status, grpc_status, latency_us, "request failed");
                } else {
                    tracing::debug!(status, latency_us, "request done");
                }
                Ok(response)
            }
            .instrument(span),
        )
    }
}
