//! Wire formats shared by both transports: the protobuf messages from `proto/`, the JSON body
//! of `POST /register`, and the one mapping of each to and from the core's types. HTTP takes
//! protobuf bodies too, so neither adapter owns a format.

use std::time::Duration;

use prost::Message;
use serde::{Deserialize, Serialize};

use crate::core::PairRequest;
use crate::core::solver::{Estimator, INLIER_THRESHOLD_RANGE, SolveOptions};
use crate::error::{Error, Result};
use crate::service::{Limits, Registered};

/// Generated from `proto/detarnet.proto`.
pub mod pb {
    tonic::include_proto!("detarnet.v1");

    /// Encoded descriptors of `proto/`, served by gRPC reflection.
    pub const FILE_DESCRIPTOR_SET: &[u8] =
        tonic::include_file_descriptor_set!("detarnet_descriptor");
}

/// A decoded registration request, whichever format it came in.
#[derive(Debug)]
pub struct Decoded {
    pub model: Option<String>,
    pub pairs: Vec<PairRequest>,
    pub return_logits: bool,
}

/// `POST /register` JSON body (docs/design.md#contracts, `src/openapi.json`).
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct JsonRegisterRequest {
    pub correspondences: Vec<[f32; 6]>,
    pub model: Option<String>,
    pub inlier_threshold: Option<f32>,
    #[serde(default)]
    pub refine: bool,
    /// `consensus` (default) or `network`.
    pub estimator: Option<String>,
    #[serde(default)]
    pub return_logits: bool,
}

fn options(inlier_threshold: Option<f32>, refine: bool, estimator: &str) -> Result<SolveOptions> {
    if let Some(t) = inlier_threshold
        && !INLIER_THRESHOLD_RANGE.contains(&t)
    {
        return Err(Error::InvalidInput(format!(
            "inlier_threshold must be between {} and {} metres, got {t}",
            INLIER_THRESHOLD_RANGE.start(),
            INLIER_THRESHOLD_RANGE.end()
        )));
    }
    let estimator = match estimator {
        "" => Estimator::default(),
        name => Estimator::parse(name).ok_or_else(|| {
            Error::InvalidInput(format!(
                "estimator must be \"consensus\" or \"network\", got {name:?}"
            ))
        })?,
    };
    Ok(SolveOptions {
        inlier_threshold,
        refine,
        estimator,
        ..SolveOptions::default()
    })
}

/// Parses and validates a JSON body. JSON has no NaN; numbers too large for f32 (`1e39`)
/// become infinite and are rejected like NaN, numbers beyond f64 fail to parse.
pub fn decode_json(body: &[u8], limits: &Limits) -> Result<Decoded> {
    let request: JsonRegisterRequest =
        serde_json::from_slice(body).map_err(|e| Error::Malformed(e.to_string()))?;
    let values = request.correspondences.into_iter().flatten().collect();
    let pair = PairRequest {
        pair: limits.check_pair(values)?,
        options: options(
            request.inlier_threshold,
            request.refine,
            request.estimator.as_deref().unwrap_or_default(),
        )?,
    };
    Ok(Decoded {
        model: request.model,
        pairs: vec![pair],
        return_logits: request.return_logits,
    })
}

fn pair_from_pb(request: pb::RegisterRequest, limits: &Limits) -> Result<PairRequest> {
    Ok(PairRequest {
        pair: limits.check_pair(request.correspondences)?,
        options: options(request.inlier_threshold, request.refine, &request.estimator)?,
    })
}

/// Parses and validates a protobuf `RegisterRequest` body (HTTP with a protobuf content type).
pub fn decode_protobuf(body: &[u8], limits: &Limits) -> Result<Decoded> {
    let request = pb::RegisterRequest::decode(body).map_err(|e| Error::Malformed(e.to_string()))?;
    decode_pb(request, limits)
}

pub fn decode_pb(request: pb::RegisterRequest, limits: &Limits) -> Result<Decoded> {
    let (model, return_logits) = (request.model.clone(), request.return_logits);
    Ok(Decoded {
        model: Some(model),
        pairs: vec![pair_from_pb(request, limits)?],
        return_logits,
    })
}

/// All pairs of a batch must share one model and the logits choice: they run as one request.
pub fn decode_pb_batch(request: pb::RegisterBatchRequest, limits: &Limits) -> Result<Decoded> {
    let first = request
        .pairs
        .first()
        .ok_or_else(|| Error::InvalidInput("pairs are empty".into()))?;
    let (model, return_logits) = (first.model.clone(), first.return_logits);
    let pairs = request
        .pairs
        .into_iter()
        .enumerate()
        .map(|(i, pair)| {
            if pair.model != model || pair.return_logits != return_logits {
                return Err(Error::InvalidInput(format!(
                    "pairs[{i}]: all pairs of a batch must name the same model and return_logits"
                )));
            }
            pair_from_pb(pair, limits).map_err(|e| match e {
                Error::InvalidInput(m) => Error::InvalidInput(format!("pairs[{i}]: {m}")),
                other => other,
            })
        })
        .collect::<Result<_>>()?;
    Ok(Decoded {
        model: Some(model),
        pairs,
        return_logits,
    })
}

/// Milliseconds per stage, as in the response and the `server-timing` header.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct TimingMs {
    pub decode: f64,
    pub queue: f64,
    pub inference: f64,
    pub solve: f64,
    pub total: f64,
}

impl TimingMs {
    pub fn new(registered: &Registered, decode: Duration, total: Duration) -> Self {
        let ms = |d: Duration| d.as_secs_f64() * 1e3;
        TimingMs {
            decode: ms(decode),
            queue: ms(registered.queue_time),
            inference: ms(registered.inference_time),
            solve: ms(registered.result.solve_time),
            total: ms(total),
        }
    }
}

#[derive(Debug, Serialize)]
pub struct ModelRef {
    pub name: String,
    pub version: String,
}

/// `POST /register` JSON answer (docs/design.md#contracts, `src/openapi.json`).
#[derive(Debug, Serialize)]
pub struct JsonRegisterResponse {
    pub rotation: [[f64; 3]; 3],
    pub translation: [f64; 3],
    pub transform: [[f64; 4]; 4],
    pub inlier_probability: Vec<f32>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub logits: Option<Vec<f32>>,
    pub inliers: Vec<u32>,
    pub num_inliers: usize,
    pub inlier_ratio: f64,
    pub rmse: Option<f64>,
    pub valid: bool,
    pub reason: Option<&'static str>,
    /// `network` or `consensus`: the hypothesis the answer came from.
    pub source: &'static str,
    pub model: ModelRef,
    pub timing_ms: TimingMs,
}

/// `[R t; 0 0 0 1]`, row-major.
fn transform(registered: &Registered) -> [[f64; 4]; 4] {
    let (r, t) = (
        &registered.result.solution.rotation,
        &registered.result.solution.translation,
    );
    let mut m = [[0.0; 4]; 4];
    for (i, row) in m.iter_mut().take(3).enumerate() {
        *row = [r[(i, 0)], r[(i, 1)], r[(i, 2)], t[i]];
    }
    m[3][3] = 1.0;
    m
}

fn inlier_ratio(registered: &Registered) -> f64 {
    registered.result.solution.inliers.len() as f64 / registered.result.correspondences as f64
}

pub fn to_json(
    registered: Registered,
    timing: TimingMs,
    return_logits: bool,
) -> JsonRegisterResponse {
    let m = transform(&registered);
    let inlier_ratio = inlier_ratio(&registered);
    let Registered { result, model, .. } = registered;
    let s = result.solution;
    JsonRegisterResponse {
        rotation: [0, 1, 2].map(|i| [m[i][0], m[i][1], m[i][2]]),
        translation: [m[0][3], m[1][3], m[2][3]],
        transform: m,
        inlier_probability: result.inlier_probability,
        logits: return_logits.then_some(result.logits),
        num_inliers: s.inliers.len(),
        inliers: s.inliers,
        inlier_ratio,
        rmse: s.rmse,
        valid: s.invalid.is_none(),
        reason: s.invalid.map(|r| r.as_str()),
        source: s.source.as_str(),
        model: ModelRef {
            name: model.name.clone(),
            version: model.version.clone(),
        },
        timing_ms: timing,
    }
}

pub fn to_pb(
    registered: Registered,
    timing: TimingMs,
    return_logits: bool,
) -> pb::RegisterResponse {
    let m = transform(&registered);
    let inlier_ratio = inlier_ratio(&registered);
    let Registered { result, model, .. } = registered;
    let s = result.solution;
    pb::RegisterResponse {
        rotation: m[..3].iter().flat_map(|row| row[..3].to_vec()).collect(),
        translation: m[..3].iter().map(|row| row[3]).collect(),
        transform: m.iter().flatten().copied().collect(),
        inlier_probability: result.inlier_probability,
        num_inliers: s.inliers.len() as u32,
        inliers: s.inliers,
        inlier_ratio,
        rmse: s.rmse,
        valid: s.invalid.is_none(),
        reason: s.invalid.map(|r| r.as_str().to_owned()).unwrap_or_default(),
        source: s.source.as_str().to_owned(),
        model: Some(pb::ModelRef {
            name: model.name.clone(),
            version: model.version.clone(),
        }),
        timing_ms: Some(pb::Timing {
            decode: timing.decode,
            queue: timing.queue,
            inference: timing.inference,
            solve: timing.solve,
            total: timing.total,
        }),
        logits: if return_logits {
            result.logits
        } else {
            Vec::new()
        },
    }
}

/// The error body of every HTTP failure.
#[derive(Debug, Serialize, Deserialize)]
pub struct ErrorBody {
    pub error: String,
    pub error_type: String,
}

impl From<&Error> for ErrorBody {
    fn from(e: &Error) -> Self {
        ErrorBody {
            error: e.to_string(),
            error_type: e.error_type().to_owned(),
        }
    }
}
