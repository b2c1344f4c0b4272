//! Connection hygiene for both ports (docs/serving.md, "Connections"): one limit on open
//! connections shared by the gRPC and REST ports, a deadline for a new connection's first
//! bytes, and the descriptor limit raised at start. A refused or silent connection is closed,
//! counted in the metrics and logged (at most one line per port every 10 s), so that a flood
//! of idle sockets cannot exhaust descriptors and make both ports unreachable unnoticed.

use crate::metrics::{Port, METRICS};
use std::io;
use std::pin::Pin;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::task::{Context, Poll};
use std::time::{Duration, Instant};
use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{mpsc, OwnedSemaphorePermit, Semaphore};
use tokio_stream::wrappers::ReceiverStream;

/// Descriptors kept free of connections: checkpoints, logs, libtorch's own files.
const RESERVED_DESCRIPTORS: u64 = 256;
/// A failing accept (EMFILE, ENFILE) is retried after this pause instead of spinning.
const ACCEPT_ERROR_PAUSE: Duration = Duration::from_millis(50);
/// At most one warning per port and cause in this interval.
const WARNING_INTERVAL: Duration = Duration::from_secs(10);

/// The limits both ports share.
#[derive(Clone)]
pub struct Gate {
    permits: Arc<Semaphore>,
    /// A new connection that sends nothing for this long is closed.
    first_bytes_timeout: Duration,
    last_warning: Arc<[AtomicU64; 2]>,
    started: Instant,
}

impl Gate {
    pub fn new(max_connections: usize, first_bytes_timeout: Duration) -> Gate {
        Gate {
            permits: Arc::new(Semaphore::new(max_connections)),
            first_bytes_timeout,
            last_warning: Arc::new([AtomicU64::new(0), AtomicU64::new(0)]),
            started: Instant::now(),
        }
    }

    /// Whether a warning about `port` may be logged now (rate limit shared by its causes).
    fn may_warn(&self, port: Port) -> bool {
        let now = self.started.elapsed().as_millis() as u64 + WARNING_INTERVAL.as_millis() as u64;
        let last = &self.last_warning[port.index()];
        let previous = last.load(Ordering::Relaxed);
        now >= previous + WARNING_INTERVAL.as_millis() as u64
            && last.compare_exchange(previous, now, Ordering::Relaxed, Ordering::Relaxed).is_ok()
    }
}

/// An admitted connection: holds one of the gate's permits until it closes.
pub struct Conn {
    tcp: TcpStream,
    _permit: OwnedSemaphorePermit,
    _open: OpenGuard,
}

/// Counts the connection in `sdvt_connections_open` while it lives.
struct OpenGuard;

impl OpenGuard {
    fn new() -> OpenGuard {
        METRICS.connections_open.fetch_add(1, Ordering::Relaxed);
        OpenGuard
    }
}

impl Drop for OpenGuard {
    fn drop(&mut self) {
        METRICS.connections_open.fetch_sub(1, Ordering::Relaxed);
    }
}

impl AsyncRead for Conn {
    fn poll_read(mut self: Pin<&mut Self>, cx: &mut Context<'_>, buf: &mut ReadBuf<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.tcp).poll_read(cx, buf)
    }
}

impl AsyncWrite for Conn {
    fn poll_write(mut self: Pin<&mut Self>, cx: &mut Context<'_>, buf: &[u8]) -> Poll<io::Result<usize>> {
        Pin::new(&mut self.tcp).poll_write(cx, buf)
    }

    fn poll_write_vectored(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[io::IoSlice<'_>],
    ) -> Poll<io::Result<usize>> {
        Pin::new(&mut self.tcp).poll_write_vectored(cx, bufs)
    }

    fn is_write_vectored(&self) -> bool {
        self.tcp.is_write_vectored()
    }

    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.tcp).poll_flush(cx)
    }

    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.tcp).poll_shutdown(cx)
    }
}

impl tonic::transport::server::Connected for Conn {
    type ConnectInfo = tonic::transport::server::TcpConnectInfo;

    fn connect_info(&self) -> Self::ConnectInfo {
        self.tcp.connect_info()
    }
}

/// The connections `listener` accepts that pass the gate: within the limit, and sending their
/// first bytes in time. The stream ends when its receiver is dropped (the server stopped).
pub fn admit(listener: TcpListener, gate: Gate, port: Port) -> ReceiverStream<io::Result<Conn>> {
    let (admitted, stream) = mpsc::channel(64);
    tokio::spawn(async move {
        loop {
            let accepted = tokio::select! {
                accepted = listener.accept() => accepted,
                _ = admitted.closed() => return,
            };
            let tcp = match accepted {
                Ok((tcp, _)) => tcp,
                Err(e) => {
                    METRICS.accept_errors_total[port.index()].fetch_add(1, Ordering::Relaxed);
                    if gate.may_warn(port) {
                        tracing::warn!(port = port.label(), error = %e, "accepting a connection failed");
                    }
                    tokio::time::sleep(ACCEPT_ERROR_PAUSE).await;
                    continue;
                }
            };
            let Ok(permit) = gate.permits.clone().try_acquire_owned() else {
                METRICS.connections_refused_total[port.index()].fetch_add(1, Ordering::Relaxed);
                if gate.may_warn(port) {
                    tracing::warn!(
                        port = port.label(),
                        "connection refused: the server holds its most open connections (--max-connections)"
                    );
                }
                continue;
            };
            let _ = tcp.set_nodelay(true);
            let (admitted, gate) = (admitted.clone(), gate.clone());
            tokio::spawn(async move {
                let mut first = [0u8; 1];
                match tokio::time::timeout(gate.first_bytes_timeout, tcp.peek(&mut first)).await {
                    Ok(Ok(n)) if n > 0 => {
                        let _ = admitted.send(Ok(Conn { tcp, _permit: permit, _open: OpenGuard::new() })).await;
                    }
                    // Closed, or failed, before sending anything.
                    Ok(_) => {}
                    Err(_) => {
                        METRICS.connections_timed_out_total[port.index()].fetch_add(1, Ordering::Relaxed);
                        if gate.may_warn(port) {
                            tracing::warn!(
                                port = port.label(),
                                timeout_ms = gate.first_bytes_timeout.as_millis() as u64,
                                "connection closed: nothing received in time (--header-timeout-ms)"
                            );
                        }
                    }
                }
            });
        }
    });
    ReceiverStream::new(stream)
}

/// Raises the soft descriptor limit to the hard one and returns how many connections it leaves
/// room for (the limit less a reserve for files), so that `--max-connections` can be capped.
pub fn raise_descriptor_limit() -> io::Result<u64> {
    let mut limit = libc::rlimit { rlim_cur: 0, rlim_max: 0 };
    // SAFETY: getrlimit and setrlimit only read and write the struct passed to them.
    if unsafe { libc::getrlimit(libc::RLIMIT_NOFILE, &mut limit) } != 0 {
        return Err(io::Error::last_os_error());
    }
    if limit.rlim_cur < limit.rlim_max {
        let previous = limit.rlim_cur;
        let raised = libc::rlimit { rlim_cur: limit.rlim_max, rlim_max: limit.rlim_max };
        // SAFETY: as above.
        if unsafe { libc::setrlimit(libc::RLIMIT_NOFILE, &raised) } == 0 {
            tracing::info!(from = previous, to = limit.rlim_max, "descriptor limit raised to the hard limit");
            limit = raised;
        } else {
            tracing::warn!(
                limit = previous,
                error = %io::Error::last_os_error(),
                "could not raise the descriptor limit"
            );
        }
    }
    Ok(limit.rlim_cur.saturating_sub(RESERVED_DESCRIPTORS))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn warnings_are_rate_limited_per_port() {
        let gate = Gate::new(1, Duration::from_secs(1));
        assert!(gate.may_warn(Port::Grpc));
        assert!(!gate.may_warn(Port::Grpc), "a second warning within the interval");
        assert!(gate.may_warn(Port::Http), "the other port has its own interval");
    }
}
