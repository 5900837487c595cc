//! gRPC adapter: `detarnet.v1.Registration` over tonic. Decoding and encoding only; limits,
//! scheduling and the error mapping are shared with HTTP.

use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll, ready};
use std::time::Instant;

use axum::body::Bytes;
use http_body::{Frame, SizeHint};
use prost::Message;
use tonic::body::Body;
use tonic::{Request, Response, Status};

use crate::api::{self, Decoded, TimingMs, pb};
use crate::error::{Error, Result};
use crate::limits::Limits;
use crate::service::metrics::Stage;
use crate::service::{BodyMeter, Engine};

pub struct GrpcService {
    engine: Arc<Engine>,
}

/// The registration service with message limits matching the HTTP body limits. tonic has one
/// decoding limit for all of a service's methods, the larger of the two; `Register` and
/// `RegisterBatch` messages are held to `max_body_bytes` once decoded (`within`), so that both
/// transports answer one limit per route.
pub fn service(engine: Arc<Engine>) -> pb::registration_server::RegistrationServer<GrpcService> {
    let limits = engine.limits();
    let limit = limits.max_body_bytes.max(limits.max_cloud_body_bytes);
    pb::registration_server::RegistrationServer::new(GrpcService { engine })
        .max_decoding_message_size(limit)
        .max_encoding_message_size(usize::MAX)
}

/// `message`, refused as the HTTP body would be when it is over `limit` bytes.
fn within<M: Message>(message: M, limit: usize) -> Result<M> {
    if message.encoded_len() > limit {
        return Err(Error::BodyTooLarge { limit });
    }
    Ok(message)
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
    /// `work`'s answer as the call's, its failure as a status; either way counted by method.
    async fn call<T>(
        &self,
        method: &str,
        work: impl Future<Output = Result<T>>,
    ) -> std::result::Result<Response<T>, Status> {
        let status = work.await.map(Response::new).map_err(|e| {
            tracing::debug!(method, error = %e, "request failed");
            Status::from(e)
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

    /// Admits `pairs`, validates them with `decode`, and registers them.
    async fn register_pairs(
        &self,
        pairs: usize,
        decode: impl FnOnce(&Limits) -> Result<Decoded>,
    ) -> Result<Vec<pb::RegisterResponse>> {
        let started = Instant::now();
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

    async fn register_scans(
        &self,
        request: pb::RegisterCloudsRequest,
    ) -> Result<pb::RegisterCloudsResponse> {
        let started = Instant::now();
        let admission = self.engine.try_admit(1)?;
        let decoded = api::decode_clouds_pb(request, self.engine.limits())?;
        let decode_time = started.elapsed();
        let metrics = self.engine.metrics();
        metrics.stage(Stage::Decode, decode_time);
        let registered = self
            .engine
            .register_clouds(admission, decoded.model.as_deref(), decoded.request.clone())
            .await?;
        let total = started.elapsed();
        metrics.stage(Stage::Total, total);
        let timing = TimingMs::clouds(
            &registered.result,
            decode_time,
            registered.queue_time,
            total,
        );
        Ok(api::clouds_pb(
            &decoded.request,
            registered.result,
            &registered.model,
            timing,
        ))
    }
}

#[tonic::async_trait]
impl pb::registration_server::Registration for GrpcService {
    async fn register(
        &self,
        request: Request<pb::RegisterRequest>,
    ) -> std::result::Result<Response<pb::RegisterResponse>, Status> {
        let limit = self.engine.limits().max_body_bytes;
        let work = async {
            let request = within(request.into_inner(), limit)?;
            let mut results = self
                .register_pairs(1, |limits| api::decode_pb(request, limits))
                .await?;
            results.pop().ok_or(Error::Internal)
        };
        self.call("Register", work).await
    }

    async fn register_batch(
        &self,
        request: Request<pb::RegisterBatchRequest>,
    ) -> std::result::Result<Response<pb::RegisterBatchResponse>, Status> {
        let limit = self.engine.limits().max_body_bytes;
        let work = async {
            let request = within(request.into_inner(), limit)?;
            let pairs = request.pairs.len();
            let results = self
                .register_pairs(pairs, |limits| api::decode_pb_batch(request, limits))
                .await?;
            Ok(pb::RegisterBatchResponse { results })
        };
        self.call("RegisterBatch", work).await
    }

    async fn register_clouds(
        &self,
        request: Request<pb::RegisterCloudsRequest>,
    ) -> std::result::Result<Response<pb::RegisterCloudsResponse>, Status> {
        let limit = self.engine.limits().max_cloud_body_bytes;
        let work = async {
            let request = within(request.into_inner(), limit)?;
            self.register_scans(request).await
        };
        self.call("RegisterClouds", work).await
    }
}
