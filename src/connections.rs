//! Accepting connections within stated bounds, for both listeners: at most `max_connections`
//! open at once, HTTP and gRPC together (one more is closed as soon as it is accepted, so idle
//! clients cannot use up the process's file descriptors), and accept failures (file
//! descriptors exhausted) waited out while the connections already open are served. On HTTP,
//! request headers must arrive within `header_timeout` of the connection's opening or of its
//! previous response (so an idle keep-alive connection closes after it too); on `stop` the
//! listener closes and every connection finishes its request in flight, then closes; the
//! caller bounds that wait. gRPC calls are bounded by tonic's per-call timeout instead.

use std::io;
use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll};
use std::time::Duration;

use axum::Router;
use futures_util::Stream;
use hyper::server::conn::http1;
use hyper_util::rt::{TokioIo, TokioTimer};
use hyper_util::server::graceful::GracefulShutdown;
use hyper_util::service::TowerToHyperService;
use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{OwnedSemaphorePermit, Semaphore};
use tokio_util::sync::CancellationToken;
use tonic::transport::server::{Connected, TcpConnectInfo};

use crate::service::Limits;

/// Pause after a failed accept: long enough not to spin while descriptors are exhausted,
/// short enough to resume within a request's time once they are back.
const ACCEPT_BACKOFF: Duration = Duration::from_millis(50);

/// The places for open connections, shared by the HTTP and gRPC listeners.
#[derive(Clone)]
pub struct Cap {
    open: Arc<Semaphore>,
    limit: usize,
}

impl Cap {
    pub fn new(limit: usize) -> Self {
        Cap {
            open: Arc::new(Semaphore::new(limit)),
            limit,
        }
    }

    /// The next connection on `listener` that has a place under the cap; the others are
    /// closed as they come, and accept failures are waited out.
    async fn accept(&self, listener: &TcpListener) -> (TcpStream, OwnedSemaphorePermit) {
        loop {
            match listener.accept().await {
                Err(e) => {
                    tracing::warn!(error = %e, "accept failed; open connections are still served");
                    tokio::time::sleep(ACCEPT_BACKOFF).await;
                }
                Ok((stream, _)) => match self.open.clone().try_acquire_owned() {
                    Ok(place) => {
                        // Small answers go out at once rather than waiting for Nagle's timer.
                        let _ = stream.set_nodelay(true);
                        return (stream, place);
                    }
                    Err(_) => {
                        tracing::debug!(limit = self.limit, "connection refused: at the cap");
                    }
                },
            }
        }
    }
}

/// Serves `router` on `listener` until `stop`, then drains (see the module docs).
pub async fn serve(
    listener: TcpListener,
    router: Router,
    limits: Limits,
    cap: Cap,
    stop: CancellationToken,
) {
    let graceful = GracefulShutdown::new();
    // HTTP/1.1 only (gRPC has its own port): a version sniff before the first request would
    // wait for a silent client without the header deadline.
    let mut builder = http1::Builder::new();
    builder
        .timer(TokioTimer::new())
        .header_read_timeout(limits.header_timeout());
    loop {
        let (stream, place) = tokio::select! {
            _ = stop.cancelled() => break,
            accepted = cap.accept(&listener) => accepted,
        };
        let service = TowerToHyperService::new(router.clone());
        let connection = graceful.watch(builder.serve_connection(TokioIo::new(stream), service));
        tokio::spawn(async move {
            // A client that goes away or times out ends its connection; nothing is owed to it.
            let _ = connection.await;
            drop(place);
        });
    }
    drop(listener);
    graceful.shutdown().await;
}

/// The connections of `listener` that have a place under `cap`, as tonic's incoming stream.
pub fn incoming(listener: TcpListener, cap: Cap) -> impl Stream<Item = io::Result<Capped>> {
    futures_util::stream::unfold((listener, cap), |(listener, cap)| async move {
        let (stream, place) = cap.accept(&listener).await;
        let capped = Capped {
            stream,
            _place: place,
        };
        Some((Ok(capped), (listener, cap)))
    })
}

/// A TCP connection holding its place under the cap until it closes.
pub struct Capped {
    stream: TcpStream,
    _place: OwnedSemaphorePermit,
}

impl Connected for Capped {
    type ConnectInfo = TcpConnectInfo;

    fn connect_info(&self) -> TcpConnectInfo {
        self.stream.connect_info()
    }
}

impl AsyncRead for Capped {
    fn poll_read(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<io::Result<()>> {
        Pin::new(&mut self.get_mut().stream).poll_read(cx, buf)
    }
}

impl AsyncWrite for Capped {
    fn poll_write(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<io::Result<usize>> {
        Pin::new(&mut self.get_mut().stream).poll_write(cx, buf)
    }

    fn poll_write_vectored(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[io::IoSlice<'_>],
    ) -> Poll<io::Result<usize>> {
        Pin::new(&mut self.get_mut().stream).poll_write_vectored(cx, bufs)
    }

    fn is_write_vectored(&self) -> bool {
        self.stream.is_write_vectored()
    }

    fn poll_flush(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.get_mut().stream).poll_flush(cx)
    }

    fn poll_shutdown(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.get_mut().stream).poll_shutdown(cx)
    }
}
