//! Connection hygiene for both ports (docs/serving.md, "Connections" and "Running it off
//! loopback"). A new connection first passes its handshake: TLS where it is on, then the
//! client's opening (the HTTP/2 preface with its SETTINGS frame, or a whole HTTP/1 request
//! head), all within one deadline. While in its handshake it holds none of the port's
//! connection slots, only a place among the port's handshakes, of which a flood evicts its
//! own oldest; so that sockets that never finish cannot keep honest clients out. Each port
//! has its own slots. A refused, slow or evicted connection is closed, counted in the metrics
//! and logged (at most one line per port every 10 s), and the descriptor limit is raised at
//! start.

use crate::metrics::{Port, METRICS};
use crate::tls::Acceptors;
use std::collections::VecDeque;
use std::io;
use std::pin::Pin;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::task::{Context, Poll};
use std::time::{Duration, Instant};
use tokio::io::{AsyncRead, AsyncReadExt, AsyncWrite, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{mpsc, oneshot, OwnedSemaphorePermit, Semaphore};
use tokio_rustls::TlsAcceptor;
use tokio_stream::wrappers::ReceiverStream;

/// Descriptors kept free of connections: checkpoints, logs, libtorch's own files.
const RESERVED_DESCRIPTORS: u64 = 256;
/// A failing accept (EMFILE, ENFILE) is retried after this pause instead of spinning.
const ACCEPT_ERROR_PAUSE: Duration = Duration::from_millis(50);
/// At most one warning per port and cause in this interval.
const WARNING_INTERVAL: Duration = Duration::from_secs(10);
/// The client's first bytes of an HTTP/2 connection (RFC 9113, section 3.4).
const H2_PREFACE: &[u8] = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n";
/// An HTTP/2 frame header: 3 bytes of length, type, flags, 4 bytes of stream id.
const H2_FRAME_HEADER: usize = 9;
const H2_SETTINGS: u8 = 0x4;
/// An opening longer than this is handed on as it is (hyper then answers 431, h2 a
/// FRAME_SIZE_ERROR) rather than read further.
const MAX_OPENING_BYTES: usize = 64 * 1024;

/// The limits of both ports.
#[derive(Clone)]
pub struct Gate {
    /// Slots of connections that finished their handshake, per port ([`Port::index`]).
    slots: [Arc<Semaphore>; 2],
    handshakes: [Arc<Handshakes>; 2],
    /// TLS, the client's opening: all within this long.
    handshake_timeout: Duration,
    tls: Option<Acceptors>,
    last_warning: Arc<[AtomicU64; 2]>,
    started: Instant,
}

impl Gate {
    pub fn new(
        max_connections: usize,
        max_handshakes: usize,
        handshake_timeout: Duration,
        tls: Option<Acceptors>,
    ) -> Gate {
        Gate {
            slots: [(); 2].map(|_| Arc::new(Semaphore::new(max_connections))),
            handshakes: [(); 2].map(|_| Arc::new(Handshakes::new(max_handshakes))),
            handshake_timeout,
            tls,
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

    fn refuse(&self, port: Port) {
        METRICS.connections_refused_total.inc(port);
        if self.may_warn(port) {
            tracing::warn!(
                port = port.label(),
                "connection refused: the port holds its most open connections (--max-connections)"
            );
        }
    }
}

/// The connections of one port in their handshake, oldest first; a new one beyond the
/// capacity evicts the oldest (its task sees its eviction signal and closes it).
struct Handshakes {
    capacity: usize,
    queue: Mutex<VecDeque<(u64, oneshot::Sender<()>)>>,
    next_id: AtomicU64,
}

impl Handshakes {
    fn new(capacity: usize) -> Handshakes {
        Handshakes { capacity, queue: Mutex::new(VecDeque::new()), next_id: AtomicU64::new(0) }
    }

    /// A place for a new handshake, its eviction signal, and whether an older one was evicted.
    fn join(self: &Arc<Self>) -> (HandshakePlace, oneshot::Receiver<()>, bool) {
        let id = self.next_id.fetch_add(1, Ordering::Relaxed);
        let (evict, evicted) = oneshot::channel();
        let mut queue = self.queue.lock().expect("the handshake queue is never poisoned");
        // Dropping the oldest's sender is its eviction signal.
        let evicting = queue.len() >= self.capacity && queue.pop_front().is_some();
        queue.push_back((id, evict));
        (HandshakePlace { handshakes: self.clone(), id }, evicted, evicting)
    }
}

/// Leaves the queue when the handshake ends, however it ends.
struct HandshakePlace {
    handshakes: Arc<Handshakes>,
    id: u64,
}

impl Drop for HandshakePlace {
    fn drop(&mut self) {
        let mut queue = self.handshakes.queue.lock().expect("the handshake queue is never poisoned");
        if let Some(at) = queue.iter().position(|(id, _)| *id == self.id) {
            queue.remove(at);
        }
    }
}

/// Whether `opening`, the first bytes a client sent, is a whole opening: the HTTP/2 preface
/// and the SETTINGS frame that must follow it, or (anything else) an HTTP/1 request head up to
/// its blank line. An opening that cannot become valid is whole too: the protocol code refuses it.
fn opening_is_whole(opening: &[u8]) -> bool {
    if opening.len() >= MAX_OPENING_BYTES {
        return true;
    }
    if opening.len() < H2_PREFACE.len() && H2_PREFACE.starts_with(opening) {
        return false;
    }
    match opening.strip_prefix(H2_PREFACE) {
        Some(frames) if frames.len() < H2_FRAME_HEADER => false,
        Some(frames) => {
            let length = u32::from_be_bytes([0, frames[0], frames[1], frames[2]]) as usize;
            frames[3] != H2_SETTINGS || frames.len() >= H2_FRAME_HEADER + length
        }
        None => opening.windows(4).any(|w| w == b"\r\n\r\n"),
    }
}

/// Reads from `io` until the client's opening is whole; returns every byte read, to be
/// replayed to the protocol code.
async fn read_opening<R: AsyncRead + Unpin>(io: &mut R) -> io::Result<Vec<u8>> {
    let mut opening = Vec::with_capacity(1024);
    while !opening_is_whole(&opening) {
        if io.read_buf(&mut opening).await? == 0 {
            return Err(io::ErrorKind::UnexpectedEof.into());
        }
    }
    Ok(opening)
}

/// A connection's byte stream, with or without TLS.
enum Transport {
    Plain(TcpStream),
    Tls(Box<tokio_rustls::server::TlsStream<TcpStream>>),
}

/// Why a handshake did not finish.
enum HandshakeError {
    Tls(io::Error),
    Closed,
}

/// TLS (if `tls`) and the client's opening.
async fn handshake(tcp: TcpStream, tls: Option<TlsAcceptor>) -> Result<(Transport, Vec<u8>), HandshakeError> {
    let mut io = match tls {
        Some(acceptor) => Transport::Tls(Box::new(acceptor.accept(tcp).await.map_err(HandshakeError::Tls)?)),
        None => Transport::Plain(tcp),
    };
    let opening = read_opening(&mut io).await.map_err(|_| HandshakeError::Closed)?;
    Ok((io, opening))
}

/// An admitted connection: holds one of its port's slots until it closes, and hands the
/// protocol code the opening read during the handshake before the rest of the stream.
pub struct Conn {
    io: Transport,
    opening: Vec<u8>,
    replayed: usize,
    _slot: OwnedSemaphorePermit,
    _open: OpenGuard,
}

/// Counts the connection in `sdvt_connections_open` while it lives.
struct OpenGuard;

impl OpenGuard {
    fn new() -> OpenGuard {
        METRICS.connections_open.inc();
        OpenGuard
    }
}

impl Drop for OpenGuard {
    fn drop(&mut self) {
        METRICS.connections_open.dec();
    }
}

/// Forwards an I/O call to the transport, whichever it is.
macro_rules! on_transport {
    ($io:expr, $stream:ident => $call:expr) => {
        match $io {
            Transport::Plain($stream) => $call,
            Transport::Tls($stream) => $call,
        }
    };
}

impl AsyncRead for Transport {
    fn poll_read(self: Pin<&mut Self>, cx: &mut Context<'_>, buf: &mut ReadBuf<'_>) -> Poll<io::Result<()>> {
        on_transport!(self.get_mut(), s => Pin::new(s).poll_read(cx, buf))
    }
}

impl AsyncWrite for Transport {
    fn poll_write(self: Pin<&mut Self>, cx: &mut Context<'_>, buf: &[u8]) -> Poll<io::Result<usize>> {
        on_transport!(self.get_mut(), s => Pin::new(s).poll_write(cx, buf))
    }

    fn poll_write_vectored(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[io::IoSlice<'_>],
    ) -> Poll<io::Result<usize>> {
        on_transport!(self.get_mut(), s => Pin::new(s).poll_write_vectored(cx, bufs))
    }

    fn is_write_vectored(&self) -> bool {
        on_transport!(self, s => s.is_write_vectored())
    }

    fn poll_flush(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        on_transport!(self.get_mut(), s => Pin::new(s).poll_flush(cx))
    }

    fn poll_shutdown(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        on_transport!(self.get_mut(), s => Pin::new(s).poll_shutdown(cx))
    }
}

impl AsyncRead for Conn {
    fn poll_read(self: Pin<&mut Self>, cx: &mut Context<'_>, buf: &mut ReadBuf<'_>) -> Poll<io::Result<()>> {
        let conn = self.get_mut();
        if conn.replayed < conn.opening.len() {
            let rest = &conn.opening[conn.replayed..];
            let n = rest.len().min(buf.remaining());
            buf.put_slice(&rest[..n]);
            conn.replayed += n;
            if conn.replayed == conn.opening.len() {
                conn.opening = Vec::new();
                conn.replayed = 0;
            }
            return Poll::Ready(Ok(()));
        }
        Pin::new(&mut conn.io).poll_read(cx, buf)
    }
}

impl AsyncWrite for Conn {
    fn poll_write(mut self: Pin<&mut Self>, cx: &mut Context<'_>, buf: &[u8]) -> Poll<io::Result<usize>> {
        Pin::new(&mut self.io).poll_write(cx, buf)
    }

    fn poll_write_vectored(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[io::IoSlice<'_>],
    ) -> Poll<io::Result<usize>> {
        Pin::new(&mut self.io).poll_write_vectored(cx, bufs)
    }

    fn is_write_vectored(&self) -> bool {
        self.io.is_write_vectored()
    }

    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.io).poll_flush(cx)
    }

    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.io).poll_shutdown(cx)
    }
}

impl tonic::transport::server::Connected for Conn {
    type ConnectInfo = tonic::transport::server::TcpConnectInfo;

    fn connect_info(&self) -> Self::ConnectInfo {
        match &self.io {
            Transport::Plain(tcp) => tcp.connect_info(),
            Transport::Tls(tls) => tls.get_ref().0.connect_info(),
        }
    }
}

/// The connections `listener` accepts that pass the gate: a free slot, and a handshake
/// finished in time. The stream ends when its receiver is dropped (the server stopped).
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
                    METRICS.accept_errors_total.inc(port);
                    if gate.may_warn(port) {
                        tracing::warn!(port = port.label(), error = %e, "accepting a connection failed");
                    }
                    tokio::time::sleep(ACCEPT_ERROR_PAUSE).await;
                    continue;
                }
            };
            // Slots full of connections that finished their handshake: no use starting another.
            if gate.slots[port.index()].available_permits() == 0 {
                gate.refuse(port);
                continue;
            }
            let _ = tcp.set_nodelay(true);
            // The place is taken here, in accept order, not in the spawned task: tasks start in
            // any order, and a flood's later sockets must not evict a client that came after them.
            let (place, evicted, evicting) = gate.handshakes[port.index()].join();
            if evicting {
                METRICS.handshakes_evicted_total.inc(port);
                if gate.may_warn(port) {
                    tracing::warn!(
                        port = port.label(),
                        "oldest unfinished handshake closed for a new connection (--max-handshakes)"
                    );
                }
            }
            let (admitted, gate) = (admitted.clone(), gate.clone());
            tokio::spawn(async move {
                let tls = gate.tls.as_ref().map(|acceptors| acceptors.for_port(port));
                let finished = tokio::select! {
                    finished = tokio::time::timeout(gate.handshake_timeout, handshake(tcp, tls)) => finished,
                    _ = evicted => return,
                };
                drop(place);
                match finished {
                    Ok(Ok((io, opening))) => {
                        let Ok(slot) = gate.slots[port.index()].clone().try_acquire_owned() else {
                            gate.refuse(port);
                            return;
                        };
                        let conn = Conn { io, opening, replayed: 0, _slot: slot, _open: OpenGuard::new() };
                        let _ = admitted.send(Ok(conn)).await;
                    }
                    Ok(Err(HandshakeError::Tls(e))) => {
                        METRICS.tls_failures_total.inc(port);
                        if gate.may_warn(port) {
                            tracing::warn!(port = port.label(), error = %e, "TLS handshake failed");
                        }
                    }
                    // Closed by the client before its opening was whole.
                    Ok(Err(HandshakeError::Closed)) => {}
                    Err(_) => {
                        METRICS.connections_timed_out_total.inc(port);
                        if gate.may_warn(port) {
                            tracing::warn!(
                                port = port.label(),
                                timeout_ms = gate.handshake_timeout.as_millis() as u64,
                                "connection closed: its handshake did not finish in time (--header-timeout-ms)"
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
        let gate = Gate::new(1, 1, Duration::from_secs(1), None);
        assert!(gate.may_warn(Port::Grpc));
        assert!(!gate.may_warn(Port::Grpc), "a second warning within the interval");
        assert!(gate.may_warn(Port::Http), "the other port has its own interval");
    }

    #[test]
    fn an_opening_is_whole_with_the_h2_preface_and_its_settings_frame_or_an_http1_head() {
        let settings = [&[0, 0, 6, H2_SETTINGS, 0, 0, 0, 0, 0][..], &[0, 3, 0, 0, 0, 100]].concat();
        let h2 = [H2_PREFACE, &settings].concat();
        for cut in 0..h2.len() {
            assert!(!opening_is_whole(&h2[..cut]), "{cut} bytes of the preface and SETTINGS");
        }
        assert!(opening_is_whole(&h2));
        let other_frame = [H2_PREFACE, &[0, 0, 4, 0x8, 0, 0, 0, 0, 0]].concat();
        assert!(opening_is_whole(&other_frame), "not SETTINGS: h2 refuses it, nothing to wait for");
        let head = b"POST /v1/sessions HTTP/1.1\r\nHost: sdvt\r\n\r\n{";
        assert!(!opening_is_whole(&head[..20]) && opening_is_whole(head));
        assert!(!opening_is_whole(b"P") && !opening_is_whole(b""), "the preface or a POST: wait");
        assert!(opening_is_whole(&vec![b'x'; MAX_OPENING_BYTES]), "never read without end");
    }

    #[test]
    fn a_full_handshake_queue_evicts_its_oldest_and_leaving_frees_a_place() {
        let handshakes = Arc::new(Handshakes::new(2));
        let (first, mut first_evicted, evicting) = handshakes.join();
        assert!(!evicting);
        let (_second, mut second_evicted, _) = handshakes.join();
        let (_third, _, evicting) = handshakes.join();
        assert!(evicting, "the third evicts the first");
        assert!(first_evicted.try_recv().is_err_and(|e| e == oneshot::error::TryRecvError::Closed));
        assert_eq!(second_evicted.try_recv(), Err(oneshot::error::TryRecvError::Empty), "the second stays");
        drop(first);
        assert_eq!(handshakes.queue.lock().unwrap().len(), 2, "an evicted place was already gone");
    }
}
