//! HTTP adapter (axum): content negotiation, the operational endpoints, and the one
//! conversion of [`Error`] into a response. `/register` and `/register/clouds` speak JSON and,
//! for clients that already have the gRPC messages, `application/x-protobuf`;
//! `/register/clouds` also takes a `multipart/form-data` form of scan files.

use std::sync::Arc;
use std::time::{Duration, Instant};

use axum::body::{Body, Bytes};
use axum::extract::{DefaultBodyLimit, FromRequest, MatchedPath, Multipart, Request, State};
use axum::http::{HeaderMap, HeaderValue, StatusCode, Uri, header};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use futures_util::FutureExt;
use http_body_util::BodyExt;
use prost::Message;
use serde_json::json;
use tower_http::trace::{DefaultMakeSpan, DefaultOnFailure, DefaultOnResponse, TraceLayer};
use tracing::Level;

use crate::api::{self, DecodedClouds, ErrorBody, FormPart, TimingMs};
use crate::error::{Error, Result};
use crate::limits::Limits;
use crate::service::metrics::Stage;
use crate::service::{Admission, BodyMeter, Engine};

const PROTOBUF: &str = "application/x-protobuf";
/// The OpenAPI description of this router, checked against real responses by the tests.
pub const OPENAPI: &str = include_str!("openapi.json");

pub fn router(engine: Arc<Engine>) -> Router {
    Router::new()
        .route("/register", post(register))
        // The body is read within this route's own limit before the form is parsed, so axum's
        // default limit on extracted forms does not apply.
        .route(
            "/register/clouds",
            post(register_clouds).layer(DefaultBodyLimit::disable()),
        )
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

/// The whole body, within the route's byte limit (`limit`) and the body deadline, and its room
/// in the body budget, taken as its bytes arrive (`BodyMeter`) and held until the meter is
/// dropped: a client that declares a large body and sends little holds no more than it sent.
/// The deadline covers the whole body, not each read: a client trickling a byte at a time
/// would otherwise hold its connection and buffer for as long as it likes.
///
/// A body declared over the limit is refused before any of it is read. A client that waits
/// for `100 Continue` gets the 413 at once (and never the `100`, since the body is not read);
/// one that does not is likely sending it already, so its body is read to its end and dropped
/// (within the same deadline, holding no room in the budget) before the 413, so that it reads
/// the answer rather than a broken pipe.
async fn receive(
    engine: &Engine,
    headers: &HeaderMap,
    body: Body,
    limit: usize,
) -> Result<(Bytes, BodyMeter)> {
    let declared = headers
        .get(header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.parse::<u64>().ok());
    let limits = engine.limits();
    if declared.is_some_and(|n| n > limit as u64) {
        let refusal = Error::BodyTooLarge { limit };
        let waits_for_continue = headers
            .get(header::EXPECT)
            .is_some_and(|v| v.as_bytes().eq_ignore_ascii_case(b"100-continue"));
        if waits_for_continue {
            return Err(refusal);
        }
        return match read_body(body, limit, None, limits).await {
            Err(e @ Error::BodyTimeout(_)) => Err(e),
            _ => Err(refusal),
        };
    }
    let mut meter = engine.meter_body();
    let body = read_body(body, limit, Some(&mut meter), limits).await?;
    Ok((body, meter))
}

/// The body within the body deadline, at most `limit` bytes of it kept, each counted in
/// `meter` as it arrives; beyond `limit`, or without a meter, the rest is read and dropped, and
/// the answer is 413. A full budget refuses the body (503) at the first bytes it has no room
/// for.
async fn read_body(
    mut body: Body,
    limit: usize,
    mut meter: Option<&mut BodyMeter>,
    limits: &Limits,
) -> Result<Bytes> {
    let read = async {
        let mut kept = Vec::new();
        let mut over = meter.is_none();
        while let Some(frame) = body.frame().await {
            let frame = frame.map_err(|e| Error::Malformed(format!("reading the body: {e}")))?;
            if let Ok(data) = frame.into_data() {
                over |= kept.len() + data.len() > limit;
                if let Some(meter) = meter.as_deref_mut().filter(|_| !over) {
                    meter.count(data.len())?;
                    kept.extend_from_slice(&data);
                }
            }
        }
        if over {
            return Err(Error::BodyTooLarge { limit });
        }
        Ok(Bytes::from(kept))
    };
    match tokio::time::timeout(limits.body_timeout(), read).await {
        Err(_) => Err(Error::BodyTimeout(limits.body_timeout_ms)),
        Ok(result) => result,
    }
}

/// Whether the client asks for a protobuf answer.
fn wants_protobuf(headers: &HeaderMap) -> bool {
    headers
        .get(header::ACCEPT)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| v.contains(PROTOBUF))
}

fn protobuf(message: impl Message) -> Response {
    ([(header::CONTENT_TYPE, PROTOBUF)], message.encode_to_vec()).into_response()
}

fn with_server_timing(mut response: Response, timing: &TimingMs) -> Response {
    if let Ok(value) = HeaderValue::from_str(&timing.server_timing()) {
        response.headers_mut().insert("server-timing", value);
    }
    response
}

/// A registration request's body received within `limit`, admitted, and decoded by `decode`
/// from its media type: what both routes do before their work, with the decode stage timed.
struct Admitted<T> {
    request: T,
    admission: Admission,
    /// When the body had been read: the start of the stages the server reports.
    started: Instant,
    decode_time: Duration,
}

async fn admit_and_decode<T: Send + 'static>(
    engine: &Engine,
    head: http::request::Parts,
    body: Body,
    limit: usize,
    decode: impl FnOnce(&str, http::request::Parts, Bytes) -> Result<T> + Send + 'static,
) -> Result<Admitted<T>> {
    let (body, meter) = receive(engine, &head.headers, body, limit).await?;
    let started = Instant::now();
    // Before decoding: shedding must stay cheap for the server to recover from overload.
    let admission = engine.try_admit(1)?;
    let content_type = media_type(&head.headers, header::CONTENT_TYPE).unwrap_or_default();
    // Decoding takes CPU in proportion to the body (a scan file's parsing, tens of MiB of
    // JSON), so it runs on a blocking thread: no body may hold up the runtime's other
    // connections, `/health` among them. At most `max_in_flight` run at once, since only
    // admitted requests decode, and each within the request's deadline. The body's room in
    // the budget goes with it, and is given back when the decoder is done with the bytes.
    let decoding = tokio::task::spawn_blocking(move || {
        let decoded = decode(&content_type, head, body);
        drop(meter);
        decoded
    });
    let limits = engine.limits();
    let request = match tokio::time::timeout(limits.request_timeout(), decoding).await {
        Err(_) => return Err(Error::DeadlineExceeded(limits.request_timeout_ms)),
        Ok(Err(e)) => {
            tracing::error!(error = %e, "decoding a request body panicked");
            return Err(Error::Internal);
        }
        Ok(Ok(decoded)) => decoded?,
    };
    let decode_time = started.elapsed();
    engine.metrics().stage(Stage::Decode, decode_time);
    Ok(Admitted {
        request,
        admission,
        started,
        decode_time,
    })
}

async fn register(State(engine): State<Arc<Engine>>, request: Request) -> Result<Response> {
    let (head, body) = request.into_parts();
    let answer_in_protobuf = wants_protobuf(&head.headers);
    let limits = *engine.limits();
    let decode = move |media: &str, _, body: Bytes| match media {
        "application/json" => api::decode_json(&body, &limits),
        PROTOBUF | "application/protobuf" => api::decode_protobuf(&body, &limits),
        other => Err(Error::UnsupportedMediaType(other.to_owned())),
    };
    let admitted = admit_and_decode(&engine, head, body, limits.max_body_bytes, decode).await?;
    let request = admitted.request;
    let registered = engine
        .register(admitted.admission, request.model.as_deref(), request.pairs)
        .await?
        .pop()
        .ok_or(Error::Internal)?;
    let total = admitted.started.elapsed();
    engine.metrics().stage(Stage::Total, total);
    let timing = TimingMs::new(&registered, admitted.decode_time, total);
    let response = if answer_in_protobuf {
        protobuf(api::to_pb(registered, timing, request.return_logits))
    } else {
        Json(api::to_json(registered, timing, request.return_logits)).into_response()
    };
    Ok(with_server_timing(response, &timing))
}

async fn register_clouds(State(engine): State<Arc<Engine>>, request: Request) -> Result<Response> {
    let (head, body) = request.into_parts();
    let answer_in_protobuf = wants_protobuf(&head.headers);
    let limits = *engine.limits();
    let decode = move |media: &str, head: http::request::Parts, body: Bytes| match media {
        "application/json" => api::decode_clouds_json(&body, &limits),
        "multipart/form-data" => decode_form(head, body, &limits),
        PROTOBUF | "application/protobuf" => api::decode_clouds_protobuf(&body, &limits),
        other => Err(Error::UnsupportedMediaType(other.to_owned())),
    };
    let limit = limits.max_cloud_body_bytes;
    let admitted = admit_and_decode(&engine, head, body, limit, decode).await?;
    let request = admitted.request.request;
    let registered = engine
        .register_clouds(
            admitted.admission,
            admitted.request.model.as_deref(),
            request.clone(),
        )
        .await?;
    let total = admitted.started.elapsed();
    engine.metrics().stage(Stage::Total, total);
    let (result, model) = (registered.result, registered.model);
    let timing = TimingMs::clouds(&result, admitted.decode_time, registered.queue_time, total);
    let response = if answer_in_protobuf {
        protobuf(api::clouds_pb(&request, result, &model, timing))
    } else {
        Json(api::clouds_json(&request, result, &model, timing)).into_response()
    };
    Ok(with_server_timing(response, &timing))
}

/// A `/register/clouds` `multipart/form-data` body read whole, with `content_type` (the
/// header's value, which names the boundary) as its one header: `decode_form`, for the fuzz
/// targets (`fuzz/targets.rs`), which hold it to the decoders' contract. Without the route's
/// `DefaultBodyLimit::disable()`, axum's default limit on an extracted body (2 MiB) applies,
/// far above the fuzz inputs.
pub fn decode_clouds_multipart(
    content_type: &str,
    body: impl Into<Bytes>,
    limits: &Limits,
) -> Result<DecodedClouds> {
    let (head, ()) = Request::builder()
        .header(header::CONTENT_TYPE, content_type)
        .body(())
        .map_err(|e| Error::Malformed(format!("form: {e}")))?
        .into_parts();
    decode_form(head, body.into(), limits)
}

/// A `multipart/form-data` body read whole: its parts (`form_parts`), then the form
/// (`api::decode_clouds_form`).
fn decode_form(head: http::request::Parts, body: Bytes, limits: &Limits) -> Result<DecodedClouds> {
    // The body is in memory, so splitting it into parts never waits.
    let parts = form_parts(head, body, limits.max_form_parts)
        .now_or_never()
        .ok_or(Error::Internal)??;
    api::decode_clouds_form(parts, limits)
}

/// The parts of a `multipart/form-data` body already read whole; a form of more than
/// `max_parts` is refused at the first part beyond them.
async fn form_parts(
    head: http::request::Parts,
    body: Bytes,
    max_parts: usize,
) -> Result<Vec<FormPart>> {
    let malformed = |e: String| Error::Malformed(format!("form: {e}"));
    let request = Request::from_parts(head, Body::from(body));
    let mut form = Multipart::from_request(request, &())
        .await
        .map_err(|e| malformed(e.body_text()))?;
    let mut parts = Vec::new();
    while let Some(field) = form
        .next_field()
        .await
        .map_err(|e| malformed(e.body_text()))?
    {
        if parts.len() == max_parts {
            return Err(api::too_many_form_parts(max_parts));
        }
        let name = field.name().map(str::to_owned);
        let file_name = field.file_name().map(str::to_owned);
        let data = field.bytes().await.map_err(|e| malformed(e.body_text()))?;
        parts.push(FormPart {
            name,
            file_name,
            data,
        });
    }
    Ok(parts)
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

#[cfg(test)]
mod tests {
    use super::OPENAPI;
    use crate::core::solver::Invalid;

    #[test]
    fn the_schema_lists_every_reason_an_answer_can_give() {
        let schema: serde_json::Value = serde_json::from_str(OPENAPI).unwrap();
        let listed =
            &schema["components"]["schemas"]["Registration"]["properties"]["reason"]["enum"];
        let mut every = vec![serde_json::Value::Null];
        every.extend(Invalid::ALL.iter().map(|r| r.as_str().into()));
        assert_eq!(listed, &serde_json::Value::Array(every));
    }
}
