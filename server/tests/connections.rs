//! Connection hygiene on both ports (docs/serving.md, "Connections" and "Running it off
//! loopback"), tried with raw sockets and raw HTTP/2 frames as a slow or hostile client would:
//! silent connections, half a request head, part of the HTTP/2 preface, an idle kept-alive
//! connection, a body that stops arriving, more connections than the limit, as many slow
//! sockets as slots, and a thousand unfinished streams on one connection.
mod common;

use common::*;
use serde_json::Value;
use std::io::{Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::time::{Duration, Instant};

/// Every wait on a socket ends within this, so that a server that never closes fails the test
/// instead of hanging it.
const READ_LIMIT: Duration = Duration::from_secs(10);

fn serve(extra: &[&str]) -> (tempfile::TempDir, Server) {
    let (tmp, ckpt) = small_checkpoint();
    let model = format!("m={}", ckpt.display());
    let mut args = vec!["--model", model.as_str()];
    args.extend(extra);
    (tmp, Server::start(&args))
}

fn connect(addr: SocketAddr) -> TcpStream {
    let tcp = TcpStream::connect(addr).expect("connect");
    tcp.set_read_timeout(Some(READ_LIMIT)).unwrap();
    tcp
}

/// Reads until the server closes the connection; panics if it is still open after READ_LIMIT.
/// Returns what was read and how long it took.
fn read_until_closed(tcp: &mut TcpStream) -> (Vec<u8>, Duration) {
    let started = Instant::now();
    let mut received = Vec::new();
    let mut buf = [0u8; 4096];
    loop {
        match tcp.read(&mut buf) {
            Ok(0) => return (received, started.elapsed()),
            Ok(n) => received.extend_from_slice(&buf[..n]),
            Err(e) if e.kind() == std::io::ErrorKind::ConnectionReset => return (received, started.elapsed()),
            Err(e) => panic!("the server kept the connection open for {:?}: {e}", started.elapsed()),
        }
    }
}

fn metrics(server: &Server) -> String {
    reqwest::blocking::get(server.url("/metrics")).expect("metrics").text().unwrap()
}

fn counter(text: &str, name: &str, port: &str) -> f64 {
    metric(text, &format!("{name}{{port=\"{port}\"}}")).unwrap_or_else(|| panic!("{name}{{port={port}}} missing"))
}

#[test]
fn silent_connections_and_half_request_heads_are_closed_on_both_ports() {
    let (_tmp, server) = serve(&["--header-timeout-ms", "300"]);
    let mut grpc = connect(server.grpc);
    let mut http = connect(server.http);
    let mut half = connect(server.http);
    half.write_all(b"GET /healthz HT").unwrap();
    for (what, tcp) in [("grpc, silent", &mut grpc), ("http, silent", &mut http), ("http, half a head", &mut half)] {
        let (_, waited) = read_until_closed(tcp);
        assert!(waited < READ_LIMIT, "{what}: closed after {waited:?}");
    }
    let text = metrics(&server);
    assert_eq!(counter(&text, "sdvt_connections_timed_out_total", "grpc"), 1.0, "{text}");
    assert_eq!(counter(&text, "sdvt_connections_timed_out_total", "http"), 2.0, "{text}");
    assert!(server.stderr().contains("handshake did not finish in time"), "a log line says why");
}

#[test]
fn an_idle_kept_alive_connection_is_closed_after_the_header_timeout() {
    let (_tmp, server) = serve(&["--header-timeout-ms", "300"]);
    let mut tcp = connect(server.http);
    tcp.write_all(b"GET /healthz HTTP/1.1\r\nHost: sdvt\r\n\r\n").unwrap();
    let (received, waited) = read_until_closed(&mut tcp);
    let text = String::from_utf8_lossy(&received);
    assert!(text.starts_with("HTTP/1.1 200"), "the request was answered first: {text}");
    assert!(waited >= Duration::from_millis(250), "kept alive for the timeout, closed after {waited:?}");
}

#[test]
fn a_body_that_stops_arriving_gets_408_in_the_error_format() {
    let (_tmp, server) = serve(&["--body-timeout-ms", "300"]);
    let mut tcp = connect(server.http);
    tcp.write_all(b"POST /v1/sessions HTTP/1.1\r\nHost: sdvt\r\nContent-Type: application/json\r\nContent-Length: 100000\r\n\r\n{\"")
        .unwrap();
    let started = Instant::now();
    let mut received = Vec::new();
    let mut buf = [0u8; 4096];
    // The answer comes while the connection is still open, so read until its body is complete.
    while !received.ends_with(b"}}") {
        let n = tcp.read(&mut buf).expect("an answer before READ_LIMIT");
        assert!(n > 0, "closed without an answer: {}", String::from_utf8_lossy(&received));
        received.extend_from_slice(&buf[..n]);
    }
    let text = String::from_utf8_lossy(&received);
    assert!(text.starts_with("HTTP/1.1 408"), "{text}");
    let body: Value = serde_json::from_str(text.split("\r\n\r\n").nth(1).unwrap()).unwrap();
    assert_eq!(body["error"]["code"], "DEADLINE_EXCEEDED", "{body}");
    assert!(body["error"]["message"].as_str().unwrap().contains("--body-timeout-ms"), "{body}");
    assert!(started.elapsed() < READ_LIMIT);
    // The server serves others as before.
    assert!(reqwest::blocking::get(server.url("/healthz")).unwrap().status().is_success());
}

/// Sends a request head declaring a 100-byte body, then one byte of it every `every`, until
/// the server answers; returns the answer (read until the server closed) and when it came.
fn trickle(addr: SocketAddr, every: Duration) -> (String, Duration) {
    let mut tcp = connect(addr);
    tcp.write_all(
        b"POST /v1/sessions HTTP/1.1\r\nHost: sdvt\r\nContent-Type: application/json\r\nContent-Length: 100\r\n\r\n",
    )
    .unwrap();
    let started = Instant::now();
    tcp.set_nonblocking(true).unwrap();
    let mut received = Vec::new();
    let mut buf = [0u8; 4096];
    loop {
        match tcp.read(&mut buf) {
            Ok(0) => break,
            Ok(n) => received.extend_from_slice(&buf[..n]),
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                assert!(started.elapsed() < READ_LIMIT, "no answer to a trickled body");
                let _ = tcp.write_all(b" ");
                std::thread::sleep(every);
            }
            Err(_) => break,
        }
    }
    (String::from_utf8_lossy(&received).into_owned(), started.elapsed())
}

#[test]
fn a_trickled_body_gets_408_at_its_deadline_or_below_the_minimum_rate_and_the_connection_closes() {
    let (_tmp, server) = serve(&["--body-deadline-ms", "1500", "--min-body-rate", "1000"]);
    let http = server.http;
    let below_rate = std::thread::spawn(move || trickle(http, Duration::from_millis(1500)));
    let (answer, waited) = trickle(server.http, Duration::from_millis(100));
    assert!(answer.starts_with("HTTP/1.1 408") && answer.contains("--body-deadline-ms"), "{answer}");
    assert!(answer.to_ascii_lowercase().contains("connection: close"), "{answer}");
    assert!(waited >= Duration::from_millis(1400) && waited < Duration::from_secs(4), "{waited:?}");
    // Its answer is read before the server stops: either trickle may be the first to start.
    let (answer, _) = below_rate.join().unwrap();
    assert!(
        answer.starts_with("HTTP/1.1 408") && answer.contains("--body-deadline-ms"),
        "the deadline came first: {answer}"
    );
    drop(server);
    let (_tmp, server) = serve(&["--min-body-rate", "1000"]);
    let (answer, waited) = trickle(server.http, Duration::from_millis(1500));
    assert!(answer.starts_with("HTTP/1.1 408") && answer.contains("--min-body-rate"), "{answer}");
    assert!(waited >= Duration::from_secs(5) && waited < Duration::from_secs(8), "a byte every 1.5 s: {waited:?}");
}

#[test]
fn a_declared_length_over_the_limit_gets_413_at_once_and_a_pooled_client_goes_on() {
    let (_tmp, server) = serve(&["--max-message-bytes", "2048"]);
    let mut tcp = connect(server.http);
    tcp.write_all(
        b"POST /v1/sessions HTTP/1.1\r\nHost: sdvt\r\nContent-Type: application/json\r\nContent-Length: 100000\r\n\r\n",
    )
    .unwrap();
    let (received, waited) = read_until_closed(&mut tcp);
    let answer = String::from_utf8_lossy(&received);
    assert!(answer.starts_with("HTTP/1.1 413"), "{answer}");
    assert!(answer.to_ascii_lowercase().contains("connection: close"), "{answer}");
    assert!(waited < Duration::from_secs(2), "at once, before any body: {waited:?}");
    let pooled = reqwest::blocking::Client::new();
    for attempt in 0..20 {
        let refused = pooled.post(server.url("/v1/sessions")).body(vec![b' '; 4096]).send().expect("answered");
        assert_eq!(refused.status(), 413, "attempt {attempt}");
        let next = pooled.get(server.url("/healthz")).send().unwrap_or_else(|e| panic!("attempt {attempt}: {e}"));
        assert!(next.status().is_success(), "attempt {attempt}");
    }
}

/// An HTTP/1.1 request on a kept-alive connection, answered with 200.
fn kept_alive(addr: SocketAddr) -> TcpStream {
    let mut tcp = connect(addr);
    tcp.write_all(b"GET /healthz HTTP/1.1\r\nHost: sdvt\r\n\r\n").unwrap();
    let mut buf = [0u8; 1024];
    let n = tcp.read(&mut buf).unwrap();
    assert!(String::from_utf8_lossy(&buf[..n]).starts_with("HTTP/1.1 200"));
    tcp
}

/// The client's HTTP/2 opening: the preface and an empty SETTINGS frame.
const H2_OPENING: &[u8] = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n\0\0\0\x04\0\0\0\0\0";

/// A gRPC connection that finished its opening (the server's SETTINGS frame came back).
fn h2_connection(addr: SocketAddr) -> TcpStream {
    let mut tcp = connect(addr);
    tcp.write_all(H2_OPENING).unwrap();
    let mut buf = [0u8; 64];
    assert!(tcp.read(&mut buf).unwrap() > 0, "the server's SETTINGS");
    tcp
}

#[test]
fn connections_beyond_a_ports_limit_are_closed_counted_and_logged_and_room_comes_back() {
    let (_tmp, server) = serve(&["--max-connections", "2"]);
    // Each port has its own slots: two REST connections leave the gRPC port's free.
    let mut held = vec![kept_alive(server.http), kept_alive(server.http), h2_connection(server.grpc)];
    held.push(h2_connection(server.grpc));
    for addr in [server.http, server.grpc] {
        let mut extra = connect(addr);
        let _ = extra.write_all(b"GET /healthz HTTP/1.1\r\nHost: sdvt\r\n\r\n");
        let (received, waited) = read_until_closed(&mut extra);
        assert!(received.is_empty(), "refused without an answer: {}", String::from_utf8_lossy(&received));
        assert!(waited < Duration::from_secs(2), "closed at once, not after {waited:?}");
    }
    held.swap_remove(0);
    // Room again (the metrics request itself needs a connection).
    let deadline = Instant::now() + READ_LIMIT;
    let text = loop {
        match reqwest::blocking::get(server.url("/metrics")) {
            Ok(response) => break response.text().unwrap(),
            Err(e) => assert!(Instant::now() < deadline, "no room after closing one: {e}"),
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    assert!(counter(&text, "sdvt_connections_refused_total", "http") >= 1.0, "{text}");
    assert!(counter(&text, "sdvt_connections_refused_total", "grpc") >= 1.0, "{text}");
    // The log is read by another thread: wait for the line rather than race it.
    while !server.stderr().contains("--max-connections") {
        assert!(Instant::now() < deadline, "a log line says why: {}", server.stderr());
        std::thread::sleep(Duration::from_millis(20));
    }
}

#[test]
fn part_of_the_http2_preface_or_a_preface_without_settings_is_closed_in_time() {
    let (_tmp, server) = serve(&["--header-timeout-ms", "400"]);
    let mut half_preface = connect(server.grpc);
    half_preface.write_all(&H2_OPENING[..10]).unwrap();
    let mut no_settings = connect(server.grpc);
    no_settings.write_all(&H2_OPENING[..24]).unwrap();
    let mut half_settings = connect(server.http);
    half_settings.write_all(&H2_OPENING[..30]).unwrap();
    let started = Instant::now();
    for (what, tcp) in [
        ("a partial preface", &mut half_preface),
        ("no SETTINGS", &mut no_settings),
        ("half a frame", &mut half_settings),
    ] {
        let (received, _) = read_until_closed(tcp);
        let waited = started.elapsed();
        assert!(received.is_empty(), "{what}: nothing answered before the opening was whole");
        assert!(waited >= Duration::from_millis(350) && waited < Duration::from_secs(3), "{what}: {waited:?}");
    }
    let text = metrics(&server);
    assert_eq!(counter(&text, "sdvt_connections_timed_out_total", "grpc"), 2.0, "{text}");
    assert_eq!(counter(&text, "sdvt_connections_timed_out_total", "http"), 1.0, "{text}");
}

/// A gRPC ListModels call on a fresh connection, within READ_LIMIT.
fn list_models(server: &Server) -> usize {
    let runtime = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
    runtime.block_on(async {
        tokio::time::timeout(READ_LIMIT, async {
            let mut client = server.client().await;
            client.list_models(sdvt_server::proto::ListModelsRequest {}).await.expect("ListModels").into_inner()
        })
        .await
        .expect("answered in time")
        .models
        .len()
    })
}

#[test]
fn as_many_slow_sockets_as_slots_keep_no_honest_client_out() {
    let (_tmp, server) = serve(&["--max-connections", "8", "--max-handshakes", "16"]);
    // Every slot's worth of sockets on each port that send a byte and stall (no deadline fires
    // during the test: the default is 10 s), then twice the handshake budget on gRPC.
    let mut slow: Vec<TcpStream> = Vec::new();
    for addr in [server.grpc, server.http] {
        for _ in 0..8 {
            let mut tcp = connect(addr);
            tcp.write_all(b"P").unwrap();
            slow.push(tcp);
        }
    }
    std::thread::sleep(Duration::from_millis(200));
    let started = Instant::now();
    assert_eq!(list_models(&server), 1, "gRPC");
    for path in ["/healthz", "/metrics", "/v1/models"] {
        let response = reqwest::blocking::get(server.url(path)).expect(path);
        assert!(response.status().is_success(), "{path}: {}", response.status());
    }
    assert!(started.elapsed() < Duration::from_secs(5), "served at once, not after {:?}", started.elapsed());
    for _ in 0..32 {
        let mut tcp = connect(server.grpc);
        tcp.write_all(b"P").unwrap();
        slow.push(tcp);
    }
    // The oldest eight gRPC sockets were evicted for newer ones: closed, without an answer.
    let (received, waited) = read_until_closed(&mut slow[0]);
    assert!(received.is_empty() && waited < Duration::from_secs(2), "evicted at once: {waited:?}");
    assert_eq!(list_models(&server), 1, "gRPC with a full handshake queue");
    let text = metrics(&server);
    assert!(counter(&text, "sdvt_handshakes_evicted_total", "grpc") >= 24.0, "{text}");
    assert_eq!(counter(&text, "sdvt_connections_refused_total", "grpc"), 0.0, "{text}");
}

/// Reads HTTP/2 frames from `tcp` until `done` says so (or READ_LIMIT): (type, flags, stream,
/// payload) each.
fn read_frames(
    tcp: &mut TcpStream,
    mut done: impl FnMut(&[(u8, u8, u32, Vec<u8>)]) -> bool,
) -> Vec<(u8, u8, u32, Vec<u8>)> {
    let mut frames = Vec::new();
    let mut pending = Vec::new();
    let mut buf = [0u8; 65536];
    while !done(&frames) {
        let n = tcp.read(&mut buf).expect("frames before READ_LIMIT");
        assert!(n > 0, "closed after {} frames", frames.len());
        pending.extend_from_slice(&buf[..n]);
        while pending.len() >= 9 {
            let length = u32::from_be_bytes([0, pending[0], pending[1], pending[2]]) as usize;
            if pending.len() < 9 + length {
                break;
            }
            let stream = u32::from_be_bytes([pending[5], pending[6], pending[7], pending[8]]) & 0x7fff_ffff;
            frames.push((pending[3], pending[4], stream, pending[9..9 + length].to_vec()));
            pending.drain(..9 + length);
        }
    }
    frames
}

/// The HPACK block of a call of `method` whose body never comes: :method POST (static 3),
/// :scheme http (6), then :path, :authority and content-type as literals with indexed names.
fn call_headers(method: &str) -> Vec<u8> {
    let literal = |index: u8, value: &str| [&[index, value.len() as u8][..], value.as_bytes()].concat();
    [
        &[0x83, 0x86][..],
        &literal(0x04, &format!("/sdvt.v1.PolicyService/{method}")),
        &literal(0x01, "sdvt"),
        &[&[0x0f, 0x10][..], &[16], b"application/grpc"].concat(),
    ]
    .concat()
}

#[test]
fn a_grpc_request_whose_body_never_comes_ends_at_its_deadline_and_a_silent_stream_at_its_idle_limit() {
    const HEADERS: u8 = 0x1;
    const RST_STREAM: u8 = 0x3;
    let (_tmp, server) = serve(&["--body-deadline-ms", "600", "--session-ttl-ms", "1500"]);
    for (method, limit) in [("ListModels", Duration::from_millis(600)), ("StepStream", Duration::from_millis(1500))] {
        let mut tcp = connect(server.grpc);
        tcp.write_all(H2_OPENING).unwrap();
        let block = call_headers(method);
        let mut out = b"\0\0\0\x04\x01\0\0\0\0".to_vec();
        out.extend_from_slice(&(block.len() as u32).to_be_bytes()[1..]);
        out.extend_from_slice(&[HEADERS, 0x4, 0, 0, 0, 1]);
        out.extend_from_slice(&block);
        tcp.write_all(&out).unwrap();
        let started = Instant::now();
        // The call ends: trailers (HEADERS with END_STREAM) or a reset of stream 1.
        read_frames(&mut tcp, |frames| {
            frames.iter().any(|(kind, flags, stream, _)| {
                *stream == 1 && ((*kind == HEADERS && flags & 0x1 != 0) || *kind == RST_STREAM)
            })
        });
        let waited = started.elapsed();
        assert!(waited >= limit - Duration::from_millis(100) && waited < limit * 3, "{method}: ended after {waited:?}");
    }
    assert_eq!(list_models(&server), 1, "others are served");
}

#[test]
fn a_thousand_unfinished_streams_on_one_connection_are_refused_beyond_its_limit() {
    const HEADERS: u8 = 0x1;
    const RST_STREAM: u8 = 0x3;
    const SETTINGS: u8 = 0x4;
    const REFUSED_STREAM: u32 = 0x7;
    let (_tmp, server) = serve(&["--max-concurrent-streams", "100"]);
    let mut tcp = connect(server.grpc);
    tcp.write_all(H2_OPENING).unwrap();
    let frames = read_frames(&mut tcp, |f| f.iter().any(|(kind, flags, ..)| *kind == SETTINGS && flags & 1 == 0));
    let (.., settings) = frames.iter().find(|(kind, flags, ..)| *kind == SETTINGS && flags & 1 == 0).unwrap();
    let advertised: Vec<(u16, u32)> = settings
        .chunks(6)
        .map(|c| (u16::from_be_bytes([c[0], c[1]]), u32::from_be_bytes([c[2], c[3], c[4], c[5]])))
        .collect();
    assert!(advertised.contains(&(0x3, 100)), "SETTINGS_MAX_CONCURRENT_STREAMS = 100: {advertised:?}");
    let block = call_headers("ListModels");
    // The server's SETTINGS acknowledged, then 1,000 streams opened and left unfinished.
    let mut out = b"\0\0\0\x04\x01\0\0\0\0".to_vec();
    for stream in (1u32..2000).step_by(2) {
        out.extend_from_slice(&(block.len() as u32).to_be_bytes()[1..]);
        out.extend_from_slice(&[HEADERS, 0x4]);
        out.extend_from_slice(&stream.to_be_bytes());
        out.extend_from_slice(&block);
    }
    tcp.write_all(&out).unwrap();
    let refused = |frames: &[(u8, u8, u32, Vec<u8>)]| {
        frames
            .iter()
            .filter(|(kind, _, _, payload)| *kind == RST_STREAM && payload[..] == REFUSED_STREAM.to_be_bytes())
            .count()
    };
    let frames = read_frames(&mut tcp, |f| refused(f) >= 900);
    assert_eq!(refused(&frames), 900, "every stream beyond the first 100 is refused");
    // A well-behaved client is served meanwhile.
    assert_eq!(list_models(&server), 1);
}

#[test]
fn a_non_loopback_address_without_authentication_is_refused_at_start() {
    let (_tmp, ckpt) = small_checkpoint();
    let output = std::process::Command::new(env!("CARGO_BIN_EXE_sdvt-server"))
        .args(["--model", &format!("m={}", ckpt.display()), "--grpc-addr", "0.0.0.0:0"])
        .env_remove("SDVT_TOKEN")
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert_eq!(output.status.code(), Some(2), "{stderr}");
    for flag in ["--token", "--tls-client-ca", "--allow-unauthenticated"] {
        assert!(stderr.contains(flag), "names {flag}: {stderr}");
    }
}
