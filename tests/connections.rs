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
    // Both are accepted and held; the third is closed as soon as it is accepted.
    tokio::time::sleep(Duration::from_millis(200)).await;
    let mut third = TcpStream::connect(addr).await.unwrap();
    until_closed(&mut third, Duration::from_secs(5)).await;
    // The open ones are still served.
    first
        .write_all(b"GET /health HTTP/1.1\r\nhost: x\r\nconnection: close\r\n\r\n")
        .await
        .unwrap();
    let mut answer = Vec::new();
    first.read_to_end(&mut answer).await.unwrap();
    assert!(String::from_utf8_lossy(&answer).starts_with("HTTP/1.1 200"));
    // With one of them gone, a new client gets in.
    drop(second);
    tokio::time::sleep(Duration::from_millis(200)).await;
    assert!(health(addr).await.contains("200"));
    server.shutdown().await.unwrap();
}
