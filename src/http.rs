//! HTTP adapter (axum): content negotiation, the operational endpoints, and the one
//! conversion of [`Error`] into a response. `/register` speaks JSON and, for clients that
//! already have the gRPC messages, `application/x-protobuf`.

use std::sync::Arc;
use std::time::Instant;

use axum::body::{Body, Bytes};
use axum::extract::{MatchedPath, Request, State};
use axum::http::{HeaderMap, HeaderValue, StatusCode, Uri, header};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use http_body_util::BodyExt;
use prost::Message;
use serde_json::json;
use tower_http::trace::{DefaultMakeSpan, DefaultOnFailure, DefaultOnResponse, TraceLayer};
use tracing::Level;

use crate::api::{self, ErrorBody, TimingMs};
use crate::error::{Error, Result};
use crate::service::metrics::Stage;
use crate::service::{Engine, Limits};

const PROTOBUF: &str = "application/x-protobuf";
/// The OpenAPI description of this router, checked against real responses by the tests.
pub const OPENAPI: &str = include_str!("openapi.json");

pub fn router(engine: Arc<Engine>) -> Router {
    Router::new()
        .route("/register", post(register))
        .route("/health", get(health))
        .route("/ready", get(ready))
        .route("/info", get(info))
        .route("/metrics", get(metrics))
        .route("/openapi.json", get(openapi))
        .route_layer(middleware::from_fn_with_state(engine.clone(), count))
        .fallback(not_found)
        // Per-request access lines at DEBUG (`RUST_LOG=tower_http=debug`): under overload the
        // server answers thousands of 503s a second, and logging each one took the CPU the
        // admitted requests needed. Counts by route and status are in /metrics.
        .layer(
            TraceLayer::new_for_http()
                .make_span_with(DefaultMakeSpan::new().level(Level::DEBUG))
                .on_response(DefaultOnResponse::new().level(Level::DEBUG))
                .on_failure(DefaultOnFailure::new().level(Level::DEBUG)),
        )
        .with_state(engine)
}

impl IntoResponse for Error {
    fn into_response(self) -> Response {
        let mut response = (self.http_status(), Json(ErrorBody::from(&self))).into_response();
        if let Some(secs) = self.retry_after_secs() {
            response
                .headers_mut()
                .insert(header::RETRY_AFTER, HeaderValue::from(secs));
        }
        response
    }
}

async fn count(
    State(engine): State<Arc<Engine>>,
    path: MatchedPath,
    request: Request,
    next: Next,
) -> Response {
    let response = next.run(request).await;
    engine
        .metrics()
        .request("http", path.as_str(), response.status().as_str());
    response
}

async fn not_found(uri: Uri) -> Error {
    Error::RouteNotFound(uri.path().to_owned())
}

/// The media type of a header, without parameters, lower-cased.
fn media_type(headers: &HeaderMap, name: header::HeaderName) -> Option<String> {
    let value = headers.get(name)?.to_str().ok()?;
    Some(value.split(';').next()?.trim().to_ascii_lowercase())
}

/// The whole body, within the byte limit and the body deadline. The deadline covers the
/// whole body, not each read: a client trickling a byte at a time would otherwise hold its
/// connection and buffer for as long as it likes. A body over the limit is read to its end
/// and dropped (within the same deadline) before the 413, so that a client that sends it
/// whole, without waiting for `100 Continue`, reads the answer rather than a broken pipe.
async fn read_body(body: Body, limits: &Limits) -> Result<Bytes> {
    read_keeping(body, limits.max_body_bytes, limits).await
}

/// `read_body` keeping at most `keep` bytes: beyond them the rest is read and dropped, and
/// the answer is 413 (`max_body_bytes` is the limit reported).
async fn read_keeping(body: Body, keep: usize, limits: &Limits) -> Result<Bytes> {
    let mut body = body;
    let read = async {
        let mut kept = Vec::new();
        let mut over = false;
        while let Some(frame) = body.frame().await {
            let frame = frame.map_err(|e| Error::Malformed(format!("reading the body: {e}")))?;
            if let Ok(data) = frame.into_data() {
                over |= kept.len() + data.len() > keep;
                if !over {
                    kept.extend_from_slice(&data);
                }
            }
        }
        if over {
            return Err(Error::BodyTooLarge {
                limit: limits.max_body_bytes,
            });
        }
        Ok(Bytes::from(kept))
    };
    match tokio::time::timeout(limits.body_timeout(), read).await {
        Err(_) => Err(Error::BodyTimeout(limits.body_timeout_ms)),
        Ok(result) => result,
    }
}

/// `refusal`, once a body declared too large has been read to its end and dropped, none of it
/// kept, since it holds no room in the body budget (see `read_body`); any other refusal at
/// once, the body unread.
async fn refuse(body: Body, refusal: Error, limits: &Limits) -> Error {
    if matches!(refusal, Error::BodyTooLarge { .. })
        && let Err(e @ Error::BodyTimeout(_)) = read_keeping(body, 0, limits).await
    {
        return e;
    }
    refusal
}

async fn register(
    State(engine): State<Arc<Engine>>,
    headers: HeaderMap,
    body: Body,
) -> Result<Response> {
    let declared = headers
        .get(header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.parse::<u64>().ok());
    // The body's room in the budget is taken before it is read and held until it is decoded.
    let reservation = match engine.reserve_body(declared) {
        Ok(reservation) => reservation,
        Err(e) => return Err(refuse(body, e, engine.limits()).await),
    };
    let body = read_body(body, engine.limits()).await?;
    let started = Instant::now();
    // Before decoding: shedding must stay cheap for the server to recover from overload.
    let admission = engine.try_admit(1)?;
    let content_type = media_type(&headers, header::CONTENT_TYPE).unwrap_or_default();
    let decoded = match content_type.as_str() {
        "application/json" => api::decode_json(&body, engine.limits())?,
        PROTOBUF | "application/protobuf" => api::decode_protobuf(&body, engine.limits())?,
        other => return Err(Error::UnsupportedMediaType(other.to_owned())),
    };
    drop(reservation);
    let wants_protobuf = headers
        .get(header::ACCEPT)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| v.contains(PROTOBUF));
    let decode_time = started.elapsed();
    let metrics = engine.metrics();
    metrics.stage(Stage::Decode, decode_time);

    let registered = engine
        .register(admission, decoded.model.as_deref(), decoded.pairs)
        .await?
        .pop()
        .ok_or(Error::Internal)?;
    let total = started.elapsed();
    metrics.stage(Stage::Total, total);
    let timing = TimingMs::new(&registered, decode_time, total);
    let server_timing = format!(
        "decode;dur={:.3}, queue;dur={:.3}, inference;dur={:.3}, solve;dur={:.3}, total;dur={:.3}",
        timing.decode, timing.queue, timing.inference, timing.solve, timing.total
    );
    let mut response = if wants_protobuf {
        let message = api::to_pb(registered, timing, decoded.return_logits);
        ([(header::CONTENT_TYPE, PROTOBUF)], message.encode_to_vec()).into_response()
    } else {
        Json(api::to_json(registered, timing, decoded.return_logits)).into_response()
    };
    if let Ok(value) = HeaderValue::from_str(&server_timing) {
        response.headers_mut().insert("server-timing", value);
    }
    Ok(response)
}

async fn health() -> Json<serde_json::Value> {
    Json(json!({"status": "ok"}))
}

async fn ready(State(engine): State<Arc<Engine>>) -> (StatusCode, Json<serde_json::Value>) {
    let ready = engine.is_ready();
    let status = if ready {
        StatusCode::OK
    } else {
        StatusCode::SERVICE_UNAVAILABLE
    };
    (status, Json(json!({"ready": ready})))
}

async fn info(State(engine): State<Arc<Engine>>) -> Json<serde_json::Value> {
    let models: Vec<_> = engine
        .models()
        .iter()
        .map(|m| {
            json!({
                "name": m.name,
                "version": m.version,
                "input_centering": m.centering,
                "opset": m.opset,
                "card": m.raw,
            })
        })
        .collect();
    Json(json!({
        "service": "detarnet",
        "version": env!("CARGO_PKG_VERSION"),
        "default_model": engine.default_model().name,
        "models": models,
        "limits": engine.limits(),
    }))
}

async fn metrics(State(engine): State<Arc<Engine>>) -> impl IntoResponse {
    (
        [(header::CONTENT_TYPE, "text/plain; version=0.0.4")],
        engine.metrics().render(),
    )
}

async fn openapi() -> impl IntoResponse {
    ([(header::CONTENT_TYPE, "application/json")], OPENAPI)
}
