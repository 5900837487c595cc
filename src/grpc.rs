//! gRPC adapter: `detarnet.v1.Registration` over tonic. Decoding and encoding only; limits,
//! scheduling and the error mapping are shared with HTTP.

use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll, ready};
use std::time::Instant;

use axum::body::Bytes;
use http_body::{Frame, SizeHint};
use tonic::body::Body;
use tonic::{Request, Response, Status};

use crate::api::{self, Decoded, TimingMs, pb};
use crate::error::{Error, Result};
use crate::service::metrics::Stage;
use crate::service::{BodyMeter, Engine, Limits};

pub struct GrpcService {
    engine: Arc<Engine>,
}

/// The registration service with message limits matching the HTTP body limit.
pub fn service(engine: Arc<Engine>) -> pb::registration_server::RegistrationServer<GrpcService> {
    let limit = engine.limits().max_body_bytes;
    pb::registration_server::RegistrationServer::new(GrpcService { engine })
        .max_decoding_message_size(limit)
        .max_encoding_message_size(usize::MAX)
}

/// Every gRPC request body, counted against the engine's body budget as it arrives (HTTP/2
/// declares no length up front): stalled uploads can hold no more than the budget over both
/// transports, and a call that finds no room ends `RESOURCE_EXHAUSTED`.
pub fn meter_bodies(
    engine: Arc<Engine>,
) -> impl Fn(http::Request<Body>) -> http::Request<Body> + Clone {
    move |request| {
        let meter = engine.meter_body();
        request.map(|inner| Body::new(Metered { inner, meter }))
    }
}

struct Metered {
    inner: Body,
    meter: BodyMeter,
}

impl http_body::Body for Metered {
    type Data = Bytes;
    type Error = Status;

    fn poll_frame(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<std::result::Result<Frame<Bytes>, Status>>> {
        let this = self.get_mut();
        let frame = ready!(Pin::new(&mut this.inner).poll_frame(cx));
        if let Some(Ok(f)) = &frame
            && let Some(data) = f.data_ref()
            && let Err(e) = this.meter.count(data.len())
        {
            return Poll::Ready(Some(Err(e.into())));
        }
        Poll::Ready(frame)
    }

    fn is_end_stream(&self) -> bool {
        self.inner.is_end_stream()
    }

    fn size_hint(&self) -> SizeHint {
        self.inner.size_hint()
    }
}

impl GrpcService {
    /// Admits `pairs`, validates them with `decode`, and registers them.
    async fn run(
        &self,
        method: &str,
        pairs: usize,
        decode: impl FnOnce(&Limits) -> Result<Decoded>,
    ) -> std::result::Result<Vec<pb::RegisterResponse>, Status> {
        let started = Instant::now();
        let outcome = async {
            let admission = self.engine.try_admit(pairs)?;
            let decoded = decode(self.engine.limits())?;
            let decode_time = started.elapsed();
            let metrics = self.engine.metrics();
            metrics.stage(Stage::Decode, decode_time);
            let registered = self
                .engine
                .register(admission, decoded.model.as_deref(), decoded.pairs)
                .await?;
            let total = started.elapsed();
            metrics.stage(Stage::Total, total);
            Ok(registered
                .into_iter()
                .map(|r| {
                    let timing = TimingMs::new(&r, decode_time, total);
                    api::to_pb(r, timing, decoded.return_logits)
                })
                .collect())
        }
        .await;
        let status: std::result::Result<Vec<pb::RegisterResponse>, Status> =
            outcome.map_err(|e: Error| {
                tracing::debug!(method, error = %e, "request failed");
                e.into()
            });
        let code = match &status {
            Ok(_) => tonic::Code::Ok,
            Err(s) => s.code(),
        };
        self.engine
            .metrics()
            .request("grpc", method, &format!("{code:?}"));
        status
    }
}

#[tonic::async_trait]
impl pb::registration_server::Registration for GrpcService {
    async fn register(
        &self,
        request: Request<pb::RegisterRequest>,
    ) -> std::result::Result<Response<pb::RegisterResponse>, Status> {
        let request = request.into_inner();
        let mut results = self
            .run("Register", 1, |limits| api::decode_pb(request, limits))
            .await?;
        let result = results.pop().ok_or(Error::Internal)?;
        Ok(Response::new(result))
    }

    async fn register_batch(
        &self,
        request: Request<pb::RegisterBatchRequest>,
    ) -> std::result::Result<Response<pb::RegisterBatchResponse>, Status> {
        let request = request.into_inner();
        let pairs = request.pairs.len();
        let results = self
            .run("RegisterBatch", pairs, |limits| {
                api::decode_pb_batch(request, limits)
            })
            .await?;
        Ok(Response::new(pb::RegisterBatchResponse { results }))
    }
}
