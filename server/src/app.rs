//! Startup and shutdown: load the models, bind both ports, print the one machine-readable
//! line `sdvt-server listening grpc=IP:PORT http=IP:PORT` on stdout, serve until SIGINT or
//! SIGTERM, then stop accepting, let requests in progress finish (at most 10 s) and exit.

use crate::auth::Auth;
use crate::batching::BatchPolicy;
use crate::config::Settings;
use crate::connections::{self, Gate};
use crate::engine::{BatchConfig, Engine};
use crate::metrics::Port;
use crate::models::Registry;
use crate::pacing::BodyPace;
use crate::service::{reaper, Service};
use crate::sessions::SessionStore;
use crate::snapshot::SnapshotKey;
use crate::{grpc, rest, tls};
use anyhow::Context;
use std::io::Write;
use std::sync::Arc;
use std::time::Duration;

async fn terminated() {
    let ctrl_c = tokio::signal::ctrl_c();
    match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
        Ok(mut term) => {
            tokio::select! {
                _ = ctrl_c => {}
                _ = term.recv() => {}
            }
        }
        Err(_) => {
            let _ = ctrl_c.await;
        }
    }
}

pub async fn run(settings: Settings) -> anyhow::Result<()> {
    for warning in settings.warnings() {
        tracing::warn!("{warning}");
    }
    // Each port holds up to its connections and its handshakes.
    let max_connections = match connections::raise_descriptor_limit() {
        Ok(room) if (room as usize) / 2 < settings.max_connections + settings.max_handshakes => {
            let lowered = ((room as usize) / 2).saturating_sub(settings.max_handshakes).max(1);
            tracing::warn!(
                max_connections = lowered,
                configured = settings.max_connections,
                "--max-connections lowered to what the descriptor limit leaves room for"
            );
            lowered
        }
        Ok(_) => settings.max_connections,
        Err(e) => {
            tracing::warn!(error = %e, "cannot read the descriptor limit");
            settings.max_connections
        }
    };
    let device = sdvt_core::device::parse_device(&settings.device).context("--device")?;
    tch::set_num_threads(settings.torch_threads);
    // docs/serving.md, "Determinism": only the dense copy gives a row the same bits in any batch.
    if device != tch::Device::Cpu {
        tracing::info!("steps run on libtorch on {device:?}: a session's outputs may depend on the batches it shares");
    } else if let Some(dense_max_batch) = settings.dense_max_batch.filter(|&d| d < settings.max_batch) {
        tracing::warn!(
            dense_max_batch,
            "batches larger than --dense-max-batch run on libtorch: a session's outputs then depend on the load"
        );
    }
    let engine = Engine::start(BatchConfig {
        policy: BatchPolicy {
            max_batch: settings.max_batch,
            max_wait: Duration::from_micros(settings.max_wait_us),
            adaptive_wait: settings.adaptive_wait,
            dense_max_batch: settings.dense_max_batch.unwrap_or(usize::MAX),
        },
        torch_threads: settings.torch_threads,
        device,
        inference_cpu: settings.inference_cpu,
        fail_forward_on_obs: settings.test_fail_forward_on_obs,
    })
    .context("starting the inference threads")?;
    let mut models = Vec::new();
    for spec in &settings.models {
        let meta = engine.load(&spec.name, spec.path.clone()).await.map_err(|e| anyhow::anyhow!("{}", e.message))?;
        tracing::info!(model = %meta.id, path = %meta.path.display(), sha256 = %meta.sha256, "model loaded");
        models.push(meta);
    }
    let service = Arc::new(Service::new(
        Registry::new(models),
        SessionStore::new(Duration::from_millis(settings.session_ttl_ms), settings.max_sessions),
        engine,
        settings.limits(),
        SnapshotKey::new(settings.snapshot_key.as_deref()),
    ));
    if service.snapshot_key.generated {
        tracing::info!(
            "no --snapshot-key: snapshots are signed with a key drawn at start and restore only on this process"
        );
    }

    let grpc_listener = tokio::net::TcpListener::bind(settings.grpc_addr)
        .await
        .with_context(|| format!("--grpc-addr {}", settings.grpc_addr))?;
    let grpc_addr = grpc_listener.local_addr()?;
    let http_listener = tokio::net::TcpListener::bind(settings.http_addr)
        .await
        .with_context(|| format!("--http-addr {}", settings.http_addr))?;
    let http_addr = http_listener.local_addr()?;
    let header_timeout = Duration::from_millis(settings.header_timeout_ms);
    let tls = match (&settings.tls_cert, &settings.tls_key) {
        (Some(cert), Some(key)) => {
            let files = tls::TlsFiles { cert, key, client_ca: settings.tls_client_ca.as_deref() };
            Some(tls::acceptors(&files)?)
        }
        _ => None,
    };
    let gate = Gate::new(max_connections, settings.max_handshakes, header_timeout, tls);

    let (stop, stopped) = tokio::sync::watch::channel(false);
    let until_stopped = |mut rx: tokio::sync::watch::Receiver<bool>| async move {
        let _ = rx.wait_for(|&s| s).await;
    };
    let auth = Auth::new(settings.token.as_deref());
    let body_pace = BodyPace::Whole {
        deadline: Duration::from_millis(settings.body_deadline_ms),
        min_rate: settings.min_body_rate,
    };
    let options = grpc::GrpcOptions {
        max_message_bytes: settings.max_message_bytes,
        keepalive: settings.keepalive(),
        max_concurrent_streams: settings.max_concurrent_streams,
        unary_pace: body_pace,
        // A stream silent for longer than its session lives has nothing left to step.
        stream_pace: BodyPace::Idle(Duration::from_millis(settings.session_ttl_ms)),
        auth: auth.clone(),
    };
    let grpc_incoming = connections::admit(grpc_listener, gate.clone(), Port::Grpc);
    let mut grpc_task =
        tokio::spawn(grpc::serve(service.clone(), grpc_incoming, options, until_stopped(stopped.clone())));
    let state = rest::AppState {
        service: service.clone(),
        auth,
        max_body_bytes: settings.max_message_bytes,
        body_timeout: Duration::from_millis(settings.body_timeout_ms),
        body_pace,
    };
    let http = rest::HttpOptions {
        header_timeout,
        keepalive: settings.keepalive(),
        max_concurrent_streams: settings.max_concurrent_streams,
    };
    let http_incoming = connections::admit(http_listener, gate, Port::Http);
    let mut rest_task = tokio::spawn(rest::serve(state, http_incoming, http, until_stopped(stopped.clone())));
    let reaper_task = tokio::spawn(reaper(service.clone()));

    println!("sdvt-server listening grpc={grpc_addr} http={http_addr}");
    std::io::stdout().flush()?;
    let tls = settings.tls_cert.is_some();
    let mutual = settings.tls_client_ca.is_some();
    tracing::info!(%grpc_addr, %http_addr, token = settings.token.is_some(), tls, mutual_tls = mutual, "serving");

    let early = tokio::select! {
        _ = terminated() => None,
        r = &mut grpc_task => Some(format!("the gRPC server stopped: {r:?}")),
        r = &mut rest_task => Some(format!("the REST server stopped: {r:?}")),
    };
    if let Some(reason) = early {
        anyhow::bail!(reason);
    }
    tracing::info!("shutting down");
    service.set_ready(false);
    let _ = stop.send(true);
    let drained = tokio::time::timeout(Duration::from_secs(10), async {
        let _ = (&mut grpc_task).await;
        let _ = (&mut rest_task).await;
    })
    .await;
    if drained.is_err() {
        tracing::warn!("requests still open after 10 s; exiting anyway");
    }
    reaper_task.abort();
    tracing::info!("stopped");
    Ok(())
}
