//! Accepting connections within stated bounds, for both listeners: at most `max_connections`
//! open at once, HTTP and gRPC together (one more is closed as soon as it is accepted, so idle
//! clients cannot use up the process's file descriptors), and accept failures (file
//! descriptors exhausted) waited out while the connections already open are served. Beyond the
//! cap, a few HTTP connections are kept for probes (`PROBE_RESERVE`): one request each, to
//! `/health` or `/ready`, so that an orchestrator sees a server whose connections are all taken
//! as alive rather than unreachable. On HTTP, request headers must arrive within
//! `header_timeout` of the connection's opening or of its previous response (so an idle
//! keep-alive connection closes after it too); on `stop` the listener closes and every
//! connection finishes its request in flight, then closes; the caller bounds that wait. On
//! gRPC, the HTTP/2 preface must arrive within `header_timeout`, and a connection on which no
//! byte moves for longer than a call may last (`request_timeout + body_timeout`, which tonic
//! enforces, and `header_timeout` more, so that a call's own deadline always answers first) is
//! closed.

use std::io;
use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll};
use std::time::Duration;

use axum::Router;
use axum::extract::Request;
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use futures_util::Stream;
use hyper::server::conn::http1;
use hyper_util::rt::{TokioIo, TokioTimer};
use hyper_util::server::graceful::GracefulShutdown;
use hyper_util::service::TowerToHyperService;
use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{OwnedSemaphorePermit, Semaphore};
use tokio::time::{Instant, Sleep};
use tokio_util::sync::CancellationToken;
use tonic::transport::server::{Connected, TcpConnectInfo};

use crate::error::Error;
use crate::limits::Limits;

/// Pause after a failed accept: long enough not to spin while descriptors are exhausted,
/// short enough to resume within a request's time once they are back.
const ACCEPT_BACKOFF: Duration = Duration::from_millis(50);

/// HTTP connections kept beyond the cap for `/health` and `/ready`: enough for a few probes
/// at once, too few to matter to the file descriptors.
pub const PROBE_RESERVE: usize = 8;

/// The paths a connection in the probe reserve may ask for.
const PROBES: [&str; 2] = ["/health", "/ready"];

/// The gRPC client's connection preface (RFC 9113, 3.4), which must arrive within the
/// header deadline.
const HTTP2_PREFACE_LEN: usize = 24;

/// The places for open connections, shared by the HTTP and gRPC listeners, and the reserve
/// for probes, which only HTTP takes.
#[derive(Clone)]
pub struct Cap {
    open: Arc<Semaphore>,
    probes: Arc<Semaphore>,
    limit: usize,
}

/// A connection's place: under the cap, or in the probe reserve; held until it closes.
struct Place {
    _permit: OwnedSemaphorePermit,
    probe: bool,
}

impl Cap {
    /// `limits.max_connections` places, and `limits.probe_connections` for probes.
    pub fn new(limits: &Limits) -> Self {
        Cap {
            open: Arc::new(Semaphore::new(limits.max_connections)),
            probes: Arc::new(Semaphore::new(limits.probe_connections)),
            limit: limits.max_connections,
        }
    }

    /// The next connection on `listener` that has a place under the cap (or, with `probes`,
    /// in the probe reserve); the others are closed as they come, and accept failures are
    /// waited out.
    async fn accept(&self, listener: &TcpListener, probes: bool) -> (TcpStream, Place) {
        loop {
            match listener.accept().await {
                Err(e) => {
                    tracing::warn!(error = %e, "accept failed; open connections are still served");
                    tokio::time::sleep(ACCEPT_BACKOFF).await;
                }
                Ok((stream, _)) => {
                    let place = match self.open.clone().try_acquire_owned() {
                        Ok(permit) => Some((permit, false)),
                        Err(_) if probes => {
                            self.probes.clone().try_acquire_owned().ok().zip(Some(true))
                        }
                        Err(_) => None,
                    };
                    match place {
                        Some((permit, probe)) => {
                            // Small answers go out at once rather than waiting for Nagle's timer.
                            let _ = stream.set_nodelay(true);
                            let place = Place {
                                _permit: permit,
                                probe,
                            };
                            return (stream, place);
                        }
                        None => {
                            tracing::debug!(limit = self.limit, "connection refused: at the cap");
                        }
                    }
                }
            }
        }
    }
}

/// What a connection in the probe reserve is answered: the probes, and 503 for the rest.
async fn probes_only(request: Request, next: Next) -> Response {
    if PROBES.contains(&request.uri().path()) {
        next.run(request).await
    } else {
        Error::Overloaded.into_response()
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
    // A probe's connection serves one request.
    let mut probe_builder = builder.clone();
    probe_builder.keep_alive(false);
    let probe_router = router.clone().layer(axum::middleware::from_fn(probes_only));
    loop {
        let (stream, place) = tokio::select! {
            _ = stop.cancelled() => break,
            accepted = cap.accept(&listener, true) => accepted,
        };
        let (http, routes) = if place.probe {
            (&probe_builder, &probe_router)
        } else {
            (&builder, &router)
        };
        let service = TowerToHyperService::new(routes.clone());
        let connection = graceful.watch(http.serve_connection(TokioIo::new(stream), service));
        tokio::spawn(async move {
            // A client that goes away or times out ends its connection; nothing is owed to it.
            let _ = connection.await;
            drop(place);
        });
    }
    drop(listener);
    graceful.shutdown().await;
}

/// The connections of `listener` that have a place under `cap`, as tonic's incoming stream;
/// each must send its HTTP/2 preface within the header deadline, and is closed once no byte
/// has moved either way for as long as a call may last (see the module docs).
pub fn incoming(
    listener: TcpListener,
    cap: Cap,
    limits: Limits,
) -> impl Stream<Item = io::Result<Capped>> {
    let idle = limits.request_timeout() + limits.body_timeout() + limits.header_timeout();
    futures_util::stream::unfold((listener, cap), move |(listener, cap)| async move {
        let (stream, place) = cap.accept(&listener, false).await;
        let capped = Capped {
            stream,
            _place: place,
            deadline: Box::pin(tokio::time::sleep(limits.header_timeout())),
            received: 0,
            idle,
        };
        Some((Ok(capped), (listener, cap)))
    })
}

/// A gRPC TCP connection holding its place under the cap until it closes, and the deadline of
/// its next byte: the preface's within the header deadline, then any within `idle`.
pub struct Capped {
    stream: TcpStream,
    _place: Place,
    deadline: Pin<Box<Sleep>>,
    /// Bytes read so far, up to the preface's length.
    received: usize,
    idle: Duration,
}

impl Capped {
    /// `read` more bytes in, or (0) some out: once the preface is in, the deadline is `idle`
    /// from now.
    fn moved(&mut self, read: usize) {
        self.received = (self.received + read).min(HTTP2_PREFACE_LEN);
        if self.received == HTTP2_PREFACE_LEN {
            self.deadline.as_mut().reset(Instant::now() + self.idle);
        }
    }

    /// An error once the deadline has passed with the connection waiting on the client.
    fn expired(&mut self, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        match self.deadline.as_mut().poll(cx) {
            Poll::Ready(()) => {
                let what = if self.received < HTTP2_PREFACE_LEN {
                    "no HTTP/2 preface within the header deadline"
                } else {
                    "idle for longer than a call may last"
                };
                Poll::Ready(Err(io::Error::new(io::ErrorKind::TimedOut, what)))
            }
            Poll::Pending => Poll::Pending,
        }
    }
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
        let this = self.get_mut();
        let before = buf.filled().len();
        match Pin::new(&mut this.stream).poll_read(cx, buf) {
            Poll::Ready(Ok(())) => {
                this.moved(buf.filled().len() - before);
                Poll::Ready(Ok(()))
            }
            Poll::Pending => this.expired(cx),
            other => other,
        }
    }
}

impl AsyncWrite for Capped {
    fn poll_write(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<io::Result<usize>> {
        let this = self.get_mut();
        let written = Pin::new(&mut this.stream).poll_write(cx, buf);
        if let Poll::Ready(Ok(1..)) = written {
            this.moved(0);
        }
        written
    }

    fn poll_write_vectored(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[io::IoSlice<'_>],
    ) -> Poll<io::Result<usize>> {
        let this = self.get_mut();
        let written = Pin::new(&mut this.stream).poll_write_vectored(cx, bufs);
        if let Poll::Ready(Ok(1..)) = written {
            this.moved(0);
        }
        written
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
