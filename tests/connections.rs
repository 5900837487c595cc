//! HTTP connections within their stated bounds, on a real server: headers that do not arrive
//! within `--header-timeout-ms` (trickled or never sent) lose the connection, and beyond
//! `--max-connections` a connection is closed at once while those already open are served.

mod common;

use std::time::{Duration, Instant};

use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;

/// Reads until the server closes the connection (or resets it); how long that took.
async fn until_closed(stream: &mut TcpStream, within: Duration) -> Duration {
    let started = Instant::now();
    let mut buffer = [0u8; 1024];
    loop {
        match tokio::time::timeout(within, stream.read(&mut buffer)).await {
            Err(_) => panic!("connection still open after {within:?}"),
            Ok(Ok(0)) | Ok(Err(_)) => return started.elapsed(),
            Ok(Ok(_)) => {}
        }
    }
}

/// `GET /health` on a fresh connection: the status line.
async fn health(addr: std::net::SocketAddr) -> String {
    let mut stream = TcpStream::connect(addr).await.unwrap();
    stream
        .write_all(b"GET /health HTTP/1.1\r\nhost: x\r\nconnection: close\r\n\r\n")
        .await
        .unwrap();
    let mut answer = Vec::new();
    stream.read_to_end(&mut answer).await.unwrap();
    String::from_utf8_lossy(&answer)
        .lines()
        .next()
        .unwrap_or_default()
        .to_owned()
}

#[tokio::test]
async fn headers_slower_than_the_header_timeout_lose_the_connection() {
    let server = common::start(&["--header-timeout-ms", "400"]).await;
    // One byte every 100 ms, for much longer than the deadline.
    let mut trickle = TcpStream::connect(server.http_addr).await.unwrap();
    let started = Instant::now();
    let mut buffer = [0u8; 256];
    let line = b"POST /register HTTP/1.1\r\nhost: x\r\ncontent-type: application/json\r\n";
    let mut closed = None;
    for byte in line {
        if trickle.write_all(&[*byte]).await.is_err() {
            closed = Some(started.elapsed());
            break;
        }
        match tokio::time::timeout(Duration::from_millis(100), trickle.read(&mut buffer)).await {
            Err(_) => {}
            Ok(_) => {
                closed = Some(started.elapsed());
                break;
            }
        }
    }
    let closed = closed.expect("a client trickling its headers stayed connected");
    assert!(
        closed >= Duration::from_millis(300),
        "cut off early: {closed:?}"
    );
    // A connection that never sends a byte is closed too, and so is one left idle after a
    // response (keep-alive).
    let mut silent = TcpStream::connect(server.http_addr).await.unwrap();
    until_closed(&mut silent, Duration::from_secs(5)).await;
    let mut idle = TcpStream::connect(server.http_addr).await.unwrap();
    idle.write_all(b"GET /health HTTP/1.1\r\nhost: x\r\n\r\n")
        .await
        .unwrap();
    until_closed(&mut idle, Duration::from_secs(5)).await;
    assert!(health(server.http_addr).await.contains("200"));
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn beyond_the_connection_cap_a_connection_is_closed_and_open_ones_are_served() {
    let server = common::start(&["--max-connections", "2", "--header-timeout-ms", "60000"]).await;
    let addr = server.http_addr;
    let mut first = TcpStream::connect(addr).await.unwrap();
    let second = TcpStream::connect(addr).await.unwrap();
    // Both are accepted and held; a third is closed as soon as it is accepted (on the gRPC
    // port, which shares the cap: on HTTP it would take a probe's place).
    tokio::time::sleep(Duration::from_millis(200)).await;
    let mut third = TcpStream::connect(server.grpc_addr).await.unwrap();
    until_closed(&mut third, Duration::from_secs(5)).await;
    // The open ones are still served.
    first
        .write_all(b"GET /health HTTP/1.1\r\nhost: x\r\nconnection: close\r\n\r\n")
        .await
        .unwrap();
    let mut answer = Vec::new();
    first.read_to_end(&mut answer).await.unwrap();
    assert!(String::from_utf8_lossy(&answer).starts_with("HTTP/1.1 200"));
    // With one of them gone, a new client gets in, to more than the probes.
    drop(second);
    tokio::time::sleep(Duration::from_millis(200)).await;
    let mut fourth = TcpStream::connect(addr).await.unwrap();
    fourth
        .write_all(b"GET /info HTTP/1.1\r\nhost: x\r\nconnection: close\r\n\r\n")
        .await
        .unwrap();
    let mut answer = Vec::new();
    fourth.read_to_end(&mut answer).await.unwrap();
    assert!(String::from_utf8_lossy(&answer).starts_with("HTTP/1.1 200"));
    server.shutdown().await.unwrap();
}

/// gRPC connections that never send their HTTP/2 preface lose it after the header deadline,
/// and so does one that sends the preface and then nothing for as long as a call may last.
#[tokio::test]
async fn silent_and_idle_grpc_connections_are_closed() {
    let server = common::start(&[
        "--header-timeout-ms",
        "400",
        "--request-timeout-ms",
        "300",
        "--body-timeout-ms",
        "300",
    ])
    .await;
    let mut silent = TcpStream::connect(server.grpc_addr).await.unwrap();
    let closed = until_closed(&mut silent, Duration::from_secs(5)).await;
    assert!(
        closed >= Duration::from_millis(300),
        "cut off early: {closed:?}"
    );
    let mut idle = TcpStream::connect(server.grpc_addr).await.unwrap();
    idle.write_all(b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n")
        .await
        .unwrap();
    until_closed(&mut idle, Duration::from_secs(5)).await;
    // A real client is served all the same.
    let mut client = common::grpc_client(&server).await;
    let request = detarnet::api::pb::RegisterRequest {
        correspondences: common::synthetic(64).into_iter().flatten().collect(),
        ..Default::default()
    };
    assert!(client.register(request).await.is_ok());
    server.shutdown().await.unwrap();
}

/// With every connection under the cap held by silent gRPC clients, `/health` and `/ready`
/// still answer on connections of their own, and anything else is shed with a 503.
#[tokio::test]
async fn probes_are_answered_while_the_connections_are_all_taken() {
    let server = common::start(&["--max-connections", "4", "--header-timeout-ms", "60000"]).await;
    let mut held = Vec::new();
    for _ in 0..4 {
        held.push(TcpStream::connect(server.grpc_addr).await.unwrap());
    }
    tokio::time::sleep(Duration::from_millis(200)).await;
    let mut extra = TcpStream::connect(server.grpc_addr).await.unwrap();
    until_closed(&mut extra, Duration::from_secs(5)).await;
    assert!(health(server.http_addr).await.contains("200"));
    let mut ready = TcpStream::connect(server.http_addr).await.unwrap();
    ready
        .write_all(b"GET /ready HTTP/1.1\r\nhost: x\r\n\r\n")
        .await
        .unwrap();
    // A probe's connection serves one request and closes.
    let mut answer = Vec::new();
    let read = tokio::time::timeout(Duration::from_secs(5), ready.read_to_end(&mut answer));
    read.await.expect("a probe's connection closes").unwrap();
    assert!(String::from_utf8_lossy(&answer).starts_with("HTTP/1.1 200"));
    let mut other = TcpStream::connect(server.http_addr).await.unwrap();
    other
        .write_all(b"GET /info HTTP/1.1\r\nhost: x\r\nconnection: close\r\n\r\n")
        .await
        .unwrap();
    let mut answer = Vec::new();
    other.read_to_end(&mut answer).await.unwrap();
    assert!(String::from_utf8_lossy(&answer).starts_with("HTTP/1.1 503"));
    drop(held);
    server.shutdown().await.unwrap();
}
