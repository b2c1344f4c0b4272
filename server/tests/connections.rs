//! Connection hygiene on both ports (docs/serving.md, "Connections"), tried with raw sockets
//! as a slow or hostile client would: silent connections, half a request head, an idle
//! kept-alive connection, a body that stops arriving, and more connections than the limit.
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
    assert!(server.stderr().contains("nothing received in time"), "a log line says why");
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

#[test]
fn connections_beyond_the_limit_are_closed_counted_and_logged_and_room_comes_back() {
    let (_tmp, server) = serve(&["--max-connections", "3"]);
    // Three kept-alive connections, one of them gRPC: the limit covers both ports.
    let mut held: Vec<TcpStream> = Vec::new();
    for addr in [server.http, server.http] {
        let mut tcp = connect(addr);
        tcp.write_all(b"GET /healthz HTTP/1.1\r\nHost: sdvt\r\n\r\n").unwrap();
        let mut buf = [0u8; 1024];
        let n = tcp.read(&mut buf).unwrap();
        assert!(String::from_utf8_lossy(&buf[..n]).starts_with("HTTP/1.1 200"));
        held.push(tcp);
    }
    let mut grpc = connect(server.grpc);
    grpc.write_all(b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n").unwrap();
    // The server's SETTINGS frame shows the connection was admitted.
    let mut buf = [0u8; 64];
    assert!(grpc.read(&mut buf).unwrap() > 0);
    held.push(grpc);

    for addr in [server.http, server.grpc] {
        let mut extra = connect(addr);
        let _ = extra.write_all(b"GET /healthz HTTP/1.1\r\nHost: sdvt\r\n\r\n");
        let (received, waited) = read_until_closed(&mut extra);
        assert!(received.is_empty(), "refused without an answer: {}", String::from_utf8_lossy(&received));
        assert!(waited < Duration::from_secs(2), "closed at once, not after {waited:?}");
    }
    drop(held.pop());
    drop(held.pop());
    // Room again (the metrics request itself needs a connection).
    let deadline = Instant::now() + READ_LIMIT;
    let text = loop {
        match reqwest::blocking::get(server.url("/metrics")) {
            Ok(response) => break response.text().unwrap(),
            Err(e) => assert!(Instant::now() < deadline, "no room after closing two: {e}"),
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
